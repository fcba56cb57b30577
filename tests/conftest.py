"""Shared fixtures: the paper network's designs and its FMUs, built once per test session.

``paper_design(scenario)`` -> masfdi Design of the embedded paper example (cached).
``built_network(scenario, thresholds=None)`` -> directory with ``agent{i}_{role}.fmu`` and
``network.json`` written by ``masfdi.build_fmus.builder.build_network`` (cached per scenario and thresholds;
treat the directory as read-only, copy it if a test must change it).
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

_EXIT_STATUS = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """Leave without native teardown once pytest has reported (see masfdi.cli.console_main):
    pythonfmu's export library can abort the process in its static destructors at exit,
    which would turn a green run red after the summary."""
    import os
    if "code" in _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS["code"])


@pytest.fixture(scope="session")
def paper_design():
    from masfdi.design import design_network
    from masfdi.spec import default_spec

    cache = {}

    def get(scenario: str = "actuator"):
        if scenario not in cache:
            cache[scenario] = design_network(default_spec().for_scenario(scenario))
        return cache[scenario]

    return get


@pytest.fixture(scope="session")
def built_network(tmp_path_factory, paper_design):
    from masfdi.build_fmus.builder import build_network

    cache = {}

    def build(scenario: str = "actuator", thresholds: dict[int, float] | None = None) -> Path:
        key = (scenario, tuple(sorted(thresholds.items())) if thresholds else None)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"built_{scenario}") / "net"
            cache[key] = build_network(paper_design(scenario), out, thresholds=thresholds)
        return cache[key]

    return build


@pytest.fixture(scope="session")
def structured_design():
    """Designs of the paper example with ``[design] isolation = "structured"`` (cached), for the
    tests of that mode; the default ``auto`` mixes it with dc-ratio and L0 gains."""
    from dataclasses import replace

    from masfdi.design import design_network
    from masfdi.spec import default_spec

    cache = {}

    def get(scenario: str = "actuator"):
        if scenario not in cache:
            spec = default_spec()
            spec = replace(spec, design=replace(spec.design, isolation="structured"))
            cache[scenario] = design_network(spec.for_scenario(scenario))
        return cache[scenario]

    return get
