"""masfdi: H2/H- distributed fault detection and isolation for heterogeneous multi-agent systems.

The public API is this one import: ``import masfdi``, then ``masfdi.load_spec(...)``,
``masfdi.design_network(...)`` and the other calls of :data:`__all__` (docs/api.md). Each name is
imported from its module on first use, so ``import masfdi`` (and the command line's start-up)
loads none of the numerics, solvers or FMI libraries until a call needs them.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> the module that defines it, in pipeline order: spec -> design -> FMUs -> co-simulation ->
# evaluation -> report
_API = {
    "load_spec": "masfdi.model.spec", "default_spec": "masfdi.model.spec", "Spec": "masfdi.model.spec",
    "design_network": "masfdi.design.synthesis", "design_summary": "masfdi.design.synthesis",
    "save_design": "masfdi.design.synthesis", "load_design": "masfdi.design.synthesis",
    "Design": "masfdi.design.synthesis",
    "build_network": "masfdi.build_fmus.builder", "export_ssp": "masfdi.build_fmus.ssp",
    "export_fmu": "masfdi.build_fmus.container", "linearize": "masfdi.plants.linearize",
    "run_parameters": "masfdi.network", "cosimulate": "masfdi.engines.registry", "simulate": "masfdi.engines.reference",
    "cosim": "masfdi.jobs.cosim", "Results": "masfdi.results",
    "calibrate": "masfdi.evaluation.calibration", "evaluate": "masfdi.evaluation.isolation",
    "run_scenario": "masfdi.jobs.workflow", "run_scenarios": "masfdi.jobs.workflow",
    "read_report": "masfdi.jobs.workflow", "run_campaign": "masfdi.campaign.runner",
    "write_run_page": "masfdi.report.html",
    "MasfdiError": "masfdi.errors", "InputError": "masfdi.errors",
}
_ALIASES = {"cosim": "cosimulate"}  # masfdi.cosim is the `masfdi cosim` job (masfdi.jobs.cosim.cosimulate)

__all__ = list(_API)


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'masfdi' has no attribute {name!r}")
    value = getattr(importlib.import_module(_API[name]), _ALIASES.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
