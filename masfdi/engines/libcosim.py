"""The libcosim engine: a built network run by libcosim (libcosimpy) from its SSP archive."""
from __future__ import annotations


def run(*, network_dir, design=None, parameters=None, stop_time=None, step=None, record=None, csv_path=None,
        progress=None):
    from masfdi.orchestrator.libcosim_engine import run_network_libcosim
    return run_network_libcosim(network_dir, stop_time=stop_time, step=step, parameters=parameters, record=record,
                                csv_path=csv_path, progress=progress)
