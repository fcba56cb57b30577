"""Shared fixtures: the paper network's designs and its FMUs, built once per test session.

``paper_design(scenario)`` -> masfdi Design of the embedded paper example (cached).
``built_network(scenario, thresholds=None)`` -> directory with ``agent{i}_{role}.fmu`` and
``network.json`` written by ``masfdi.build_fmus.builder.build_network`` (cached per scenario and thresholds;
treat the directory as read-only, copy it if a test must change it).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

# One BLAS thread per test process, set before anything imports numpy (and inherited by the CLI
# subprocesses and Dask workers the tests start): pytest-xdist already runs one process per core, and
# OpenBLAS's own threads on top of them spin against each other (a QR of the identification took 2.8 s
# instead of 28 ms on the loaded 2-core machine).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest

# tools/package_layout.py: the installed package's layout (the layering and error-walk tests)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

_EXIT_STATUS = {}


def pytest_configure(config):
    """Designs are cached for the session and its subprocesses (masfdi.design.synthesis: $MASFDI_DESIGN_CACHE, keyed
    by the spec and masfdi's own code), in pytest's cache folder: a CLI test that designs the paper
    network again loads it in half a second instead of designing for ten. The design itself is tested
    where it is computed (the first time for each spec). Set MASFDI_DESIGN_CACHE="" to design every time."""
    import tempfile
    if "MASFDI_DESIGN_CACHE" not in os.environ:
        base = config.cache.mkdir("masfdi-designs") if getattr(config, "cache", None) is not None \
            else Path(tempfile.mkdtemp(prefix="masfdi-designs-"))
        os.environ["MASFDI_DESIGN_CACHE"] = str(base)
    # the same for the native backend's compiled binaries (masfdi.build_fmus.native.CACHE_VARIABLE): the
    # suite builds the same FMUs many times, 5 s of compiler per network; tests/test_native.py checks
    # that a cached binary is the compiled one byte for byte
    # every map in the test process itself unless a test asks for workers: the suite already runs one test
    # process per core, so a LocalCluster per calibration (4 s to start and close) only adds time; the tests
    # of the executors and of the signals name their workers
    os.environ.setdefault("MASFDI_WORKERS", "1")
    if "MASFDI_NATIVE_CACHE" not in os.environ:
        base = config.cache.mkdir("masfdi-native") if getattr(config, "cache", None) is not None \
            else Path(tempfile.mkdtemp(prefix="masfdi-native-"))
        os.environ["MASFDI_NATIVE_CACHE"] = str(base)


# Seconds each module's tests took (summed per test, the whole suite on 2 cores with warm caches, 2026-12-24):
# only an ordering hint, so a stale or missing entry costs time, never a result.
MODULE_SECONDS = {
    "test_external_plants.py": 74, "test_benchmarks.py": 67, "test_controllers.py": 71, "test_absorb.py": 49,
    "test_campaign.py": 43, "test_batch.py": 39, "test_campaign_batch.py": 34, "test_native.py": 32,
    "test_one_path.py": 30, "test_embedding.py": 24, "test_found_late.py": 23, "test_decisions.py": 22,
    "test_signals.py": 21, "test_end_to_end.py": 20, "test_augment.py": 23, "test_nothing_lost.py": 18,
    "test_identify.py": 15, "test_design.py": 14, "test_conformance.py": 12, "test_libcosim.py": 11,
    "test_install.py": 11, "test_auto_isolation.py": 11, "test_fmus.py": 11, "test_thresholds.py": 11,
    "test_cli.py": 10, "test_cosim.py": 8,
}


def pytest_collection_modifyitems(session, config, items):
    """The longest modules first, each module's tests kept together and in their order (so its module
    fixtures are made once): pytest-xdist deals the list out in order and an idle process takes tests
    over from the end of a busy one's, so the long tests start at once and the suite ends on short ones."""
    order = {}
    for item in items:
        order.setdefault(item.path.name, len(order))
    items.sort(key=lambda item: (-MODULE_SECONDS.get(item.path.name, 0), order[item.path.name]))


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """Leave without native teardown once pytest has reported (see masfdi.cli.console_main):
    pythonfmu's export library can abort the process in its static destructors at exit,
    which would turn a green run red after the summary."""
    if "code" in _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS["code"])


@pytest.fixture
def no_design_cache(monkeypatch):
    """For the tests of the design itself (what it computes, that it is deterministic, how it fails):
    every ``design_network`` in the test designs, none loads a cached design."""
    from masfdi.design.synthesis import CACHE_VARIABLE
    monkeypatch.setenv(CACHE_VARIABLE, "")


@pytest.fixture(scope="session")
def paper_design():
    from masfdi.design.synthesis import design_network
    from masfdi.model.spec import default_spec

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

    from masfdi.design.synthesis import design_network
    from masfdi.model.spec import default_spec

    cache = {}

    def get(scenario: str = "actuator"):
        if scenario not in cache:
            spec = default_spec()
            spec = replace(spec, design=replace(spec.design, isolation="structured"))
            cache[scenario] = design_network(spec.for_scenario(scenario))
        return cache[scenario]

    return get


# Plant FMUs that masfdi did not build: the vendored Reference FMUs (tests/reference_fmus/, BSD-2-Clause)
# and test plants written on their framework (tests/plant_models/), compiled once per source content.
PLANT_FMUS = {
    # name: (model folder, FMI version, patches)
    "StateSpace": ("reference_fmus/StateSpace", 3, ("StateSpace-set-structural-parameters.patch",)),
    "StateSpace-upstream": ("reference_fmus/StateSpace", 3, ()),
    "VanDerPol2": ("reference_fmus/VanDerPol", 2, ()),
    "VanDerPol3": ("reference_fmus/VanDerPol", 3, ()),
    "SatPlant": ("plant_models/SatPlant", 2, ()),
}


@pytest.fixture(scope="session")
def plant_fmu(request):
    """``plant_fmu(name)`` -> path of the FMU ``name`` of :data:`PLANT_FMUS`, built with the system C
    compiler into the pytest cache (rebuilt when a source, a patch or the build script changes).
    Without a C compiler the test is skipped, and says why."""
    import hashlib

    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here / "reference_fmus"))
    try:
        import build as refbuild
    finally:
        sys.path.pop(0)
    cc = refbuild.compiler()
    cache = Path(request.config.cache.mkdir("masfdi-plant-fmus"))

    def get(name: str) -> Path:
        if cc is None:
            pytest.skip(f"cannot build the third-party plant FMU {name} (tests/reference_fmus): no C compiler "
                        "($CC, cc or gcc); install gcc to run the external-plant tests")
        folder, version, patches = PLANT_FMUS[name]
        digest = hashlib.sha256(cc.encode())
        sources = sorted((here / "reference_fmus").rglob("*.[ch]")) + sorted((here / folder).iterdir()) + \
            [here / "reference_fmus" / "build.py"] + [here / "reference_fmus" / "patches" / p for p in patches]
        for f in sources:
            digest.update(f.name.encode() + f.read_bytes())
        out = cache / f"{name}-{digest.hexdigest()[:16]}.fmu"
        if not out.is_file():
            refbuild.build_fmu(here / folder, version, out, patches, framework=here / "reference_fmus")
        return out

    return get
