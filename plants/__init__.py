"""Plants that masfdi did not build: the user's FMUs standing in for agents' plants.

* :mod:`.mapping`: an agent's ``[agents.plant]`` table checked against the FMU (every problem one
  ``file: field: problem`` line, before any work) and resolved to FMU variables;
* :mod:`.check`: the plant check, the FMU against the agent's linear model under the same inputs;
* :mod:`.linearize`: the agent's matrices from a model-exchange FMU at an operating point.

Layering: above the orchestrator (it drives FMUs through it) and the math core, below the workflow.
"""
from __future__ import annotations


def load_spec(path):
    """:func:`masfdi.model.spec.load_spec` that can also take an agent's matrices from its plant FMU
    (``[agents.plant] linearize = true``)."""
    from masfdi.model.spec import load_spec as read
    from masfdi.plants.linearize import spec_linearizer
    return read(path, linearizer=spec_linearizer)
