"""Plants that masfdi did not build: the user's FMUs standing in for agents' plants.

* :mod:`.mapping`: an agent's ``[agents.plant]`` table checked against the FMU (every problem one
  ``file: field: problem`` line, before any work) and resolved to FMU variables;
* :mod:`.check`: the plant check, the FMU against the agent's linear model under the same inputs;
* :mod:`.linearize`: the agent's matrices from a model-exchange FMU at an operating point;
* :mod:`.identify`: the agent's matrices from experiments on a co-simulation FMU.

Layering: above the orchestrator (it drives FMUs through it) and the math core, below the workflow.
"""
from __future__ import annotations


def load_spec(path):
    """:func:`masfdi.model.spec.load_spec` that can also take an agent's matrices from its plant FMU
    (``[agents.plant] linearize = true`` or ``identify = true``)."""
    from masfdi.model.spec import load_spec as read
    return read(path, linearizer=_from_fmu)


def _from_fmu(source, plant, x0, u, scenario=None, **context):
    if plant.identify:
        from masfdi.plants.identify import spec_identifier
        return spec_identifier(source, plant, x0, u, scenario, **context)
    from masfdi.plants.linearize import spec_linearizer
    return spec_linearizer(source, plant, x0, u, scenario)
