"""The fmpy engine: masfdi's own co-simulation master (masfdi.orchestrator.master) on a built network."""
from __future__ import annotations


def run(*, network_dir, design=None, parameters=None, stop_time=None, step=None, record=None, csv_path=None,
        progress=None):
    from masfdi.orchestrator.master import run_network
    return run_network(network_dir, stop_time=stop_time, step=step, parameters=parameters, record=record,
                       csv_path=csv_path, progress=progress)
