"""libcosim engine (orchestrator.libcosim_engine): toy runs with known answers, clear errors
for broken archives, and the cross-check of the paper network against the fmpy
orchestrator in Jacobi mode (both scenarios)."""
from __future__ import annotations

import importlib.util
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from masfdi.build_fmus.ssp import export_ssp  # noqa: E402
from masfdi.errors import LibcosimError, SSPError  # noqa: E402
from masfdi.orchestrator.libcosim_engine import run_libcosim, run_network_libcosim  # noqa: E402


def _ssp_helpers():
    spec = importlib.util.spec_from_file_location("masfdi_test_ssp_helpers", Path(__file__).with_name("test_ssp.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


helpers = _ssp_helpers()


@pytest.fixture(scope="module")
def toy_net(tmp_path_factory) -> Path:
    return helpers.build_toy_network(tmp_path_factory.mktemp("lc_toy"))


@pytest.fixture()
def toy_ssp(toy_net, tmp_path) -> Path:
    return export_ssp(toy_net, tmp_path / "toy.ssp")


def expected_gain(t, h, k=2.0, seed=7, flag=True, x0=(0.25, 0.5)):
    """toy_gain.y under Jacobi coupling: step n (from t_{n-1}) uses u = source output at
    t_{n-1}, which is 0.5 after initialisation and sin(t_{n-1}) afterwards."""
    n = len(t) - 1
    u = np.array([0.5] + [math.sin(t[j]) for j in range(1, n)])
    y = np.zeros(n + 1)
    y[1:] = k * u + np.arange(1, n + 1) + seed + (100.0 if flag else 0.0) + x0[0] + 10.0 * x0[1]
    return y


def test_toy_run_applies_bindings_and_is_jacobi(toy_ssp):
    res = run_libcosim(toy_ssp, step=0.01, stop=1.0)
    assert list(res) == ["time", "toy_source.y", "toy_gain.y", "toy_gain.count"]  # SSD order
    t = res["time"]
    assert len(t) == 101 and t[0] == 0.0 and t[-1] == pytest.approx(1.0)
    assert np.array_equal(t, 0.01 * np.arange(101))
    assert res["toy_source.y"][0] == 0.5  # post-initialisation value recorded at step 0
    assert np.array_equal(res["toy_gain.count"], np.arange(101.0))
    # SSP parameter bindings (Real k, Integer seed, Boolean flagp, vector x0) are applied by libcosim
    np.testing.assert_allclose(res["toy_gain.y"], expected_gain(t, 0.01), rtol=0, atol=1e-12)


def test_toy_run_parameter_override_and_record(toy_ssp):
    res = run_libcosim(toy_ssp, step=0.01, stop=0.1, record=[("toy_gain", "y")],
                       parameters={"toy_gain": {"k": 0.0, "flagp": False, "x0": [1.0, 0.0]}, "toy_gain.seed": 3})
    assert list(res) == ["time", "toy_gain.y"]
    np.testing.assert_allclose(res["toy_gain.y"],
                               expected_gain(res["time"], 0.01, k=0.0, seed=3, flag=False, x0=(1.0, 0.0)),
                               rtol=0, atol=1e-12)


def test_run_network_libcosim_exports_and_runs(toy_net, tmp_path):
    seen = []
    res = run_network_libcosim(toy_net, stop_time=0.05, parameters={"toy_gain.k": 3.0}, ssp_out=tmp_path / "k.ssp",
                               csv_path=tmp_path / "k.csv", progress=lambda t, stop: seen.append((t, stop)))
    assert (tmp_path / "k.ssp").is_file()
    assert res.complete and list(res.signals) == ["toy_source.y", "toy_gain.y", "toy_gain.count"]
    np.testing.assert_allclose(res.signals["toy_gain.y"], expected_gain(res.time, 0.01, k=3.0), rtol=0, atol=1e-12)
    assert seen[-1] == (pytest.approx(0.05), 0.05) and len(seen) == 5
    rows = (tmp_path / "k.csv").read_text().splitlines()
    assert rows[0] == "time,toy_source.y,toy_gain.y,toy_gain.count" and len(rows) == 7
    assert [float(v) for v in rows[2].split(",")] == [res.time[1], res.signals["toy_source.y"][1],
                                                     res.signals["toy_gain.y"][1], res.signals["toy_gain.count"][1]]


def test_broken_ssp_missing_fmu(toy_ssp, tmp_path):
    bad = helpers.rewrite_archive(toy_ssp, tmp_path / "missing.ssp", drop={"resources/toy_gain.fmu"})
    with pytest.raises(SSPError) as err:
        run_libcosim(bad, step=0.01, stop=0.1)
    msg = str(err.value)
    assert str(bad) in msg and "ssd:Component 'toy_gain': source 'resources/toy_gain.fmu' not found in the archive" in msg
    # without the pre-check, libcosim's own message comes through
    with pytest.raises(LibcosimError, match=r"libcosim cannot load .*missing\.ssp.*toy_gain\.fmu"):
        run_libcosim(bad, step=0.01, stop=0.1, check=False)


def test_broken_ssp_bad_connection(toy_ssp, tmp_path):
    bad = helpers.rewrite_archive(toy_ssp, tmp_path / "badcon.ssp",
                                  replace=lambda s: s.replace('endConnector="u"', 'endConnector="nope"'))
    with pytest.raises(SSPError, match=r"ssd:Connection\[0\] toy_source.y -> toy_gain.nope: "
                                       r"component 'toy_gain' has no connector 'nope'"):
        run_libcosim(bad, step=0.01, stop=0.1)
    with pytest.raises(LibcosimError, match=r"No connector named: 'nope' in Component 'toy_gain'"):
        run_libcosim(bad, step=0.01, stop=0.1, check=False)


def test_bad_requests_give_clear_errors(toy_ssp, tmp_path):
    with pytest.raises(LibcosimError, match="component 'toy_gain' has no variable 'z'"):
        run_libcosim(toy_ssp, step=0.01, stop=0.1, record=[("toy_gain", "z")])
    with pytest.raises(LibcosimError, match="no component named 'ghost'"):
        run_libcosim(toy_ssp, step=0.01, stop=0.1, record=[("ghost", "y")])
    with pytest.raises(SSPError, match="'toy_gain' has no variable 'kk'"):
        run_libcosim(toy_ssp, step=0.01, stop=0.1, parameters={"toy_gain": {"kk": 1.0}})
    with pytest.raises(ValueError, match="not a positive whole number of steps"):
        run_libcosim(toy_ssp, step=0.01, stop=0.105)
    with pytest.raises(LibcosimError, match="not found"):
        run_libcosim(tmp_path / "nope.ssp", step=0.01, stop=0.1)


def test_model_error_names_the_failing_slave(toy_ssp):
    # the toy gain fails its step (fmi2Discard) when its input is exactly 13: drop the
    # connection and give the unconnected input that start value
    bad = toy_ssp.with_name("raise.ssp")
    helpers.rewrite_archive(toy_ssp, bad, replace=lambda s: re.sub(
        r"\s*<ssd:Connections>.*?</ssd:Connections>", "", s, flags=re.S))
    with pytest.raises(LibcosimError) as err:
        run_libcosim(bad, step=0.01, stop=0.1, parameters={"toy_gain": {"u": 13.0}})
    msg = str(err.value)
    assert "raise.ssp" in msg and "toy_gain: Step not complete" in msg and "t = 0 s" in msg


# --------------------------------------------------------------------------- paper network

STOP_EQUIV = 25.0  # s: covers the first fault episode of the paper scenario


def _signal_class(key: str) -> str | None:
    inst, var = key.split(".", 1)
    m = re.fullmatch(r"(r|J|flag)\[\d+\]", var)
    if inst.endswith("_observer") and m:
        return m[1]
    if inst.endswith("_observer") and var == "decision":
        return "decision"
    return None


@pytest.fixture(scope="module", params=["actuator", "sensor"])
def paper_runs(request, tmp_path_factory):
    from masfdi.orchestrator import master
    from masfdi.model.spec import default_spec

    scenario = request.param
    spec = default_spec().for_scenario(scenario)
    design = request.getfixturevalue("paper_design")(scenario)  # shared fixtures of tests/conftest.py
    net_dir = request.getfixturevalue("built_network")(scenario)  # read-only: nothing is written there
    net = json.loads((net_dir / "network.json").read_text())
    step = float(net["step"])
    stop = min(STOP_EQUIV, float(net["stop_time"]))
    params = _run_parameters(design, spec, stop)

    out = tmp_path_factory.mktemp(f"runs_{scenario}")
    lc = run_network_libcosim(net_dir, stop_time=stop, step=step, parameters=params,
                              ssp_out=out / "paper.ssp", csv_path=out / "libcosim.csv")
    orch = master.run_network(net_dir, stop_time=stop, step=step, parameters=params, csv_path=out / "fmpy.csv")
    return dict(scenario=scenario, lc=lc, orch=orch, step=step, stop=stop, out=out)


def _run_parameters(design, spec, stop: float) -> dict:
    """Same seed and thresholds for both engines. Thresholds make the flags and decisions
    non-trivial: the largest J of a fault-free run of the numpy reference (another seed)."""
    from masfdi.evaluation.isolation import run_maxima
    from masfdi.network import run_parameters
    from masfdi.engines.reference import simulate
    seed = spec.simulation.seed
    ref = simulate(design, faults=False, seed=1000 * seed + 1, stop_time=stop)
    sups = run_maxima([ref], [a.model for a in design.agents], spec.evaluation.t_skip, spec.simulation.step)
    return run_parameters(design, seed=seed, thresholds={i: float(v[0]) for i, v in sups.items()})


def _aligned(paper_runs):
    lc, orch = paper_runs["lc"], paper_runs["orch"]
    t_lc = np.asarray(lc.time)
    t_or = np.asarray(orch.time, dtype=float)
    k_lc = np.rint(t_lc / paper_runs["step"]).astype(np.int64)
    k_or = np.rint(t_or / paper_runs["step"]).astype(np.int64)
    common, i_lc, i_or = np.intersect1d(k_lc, k_or, return_indices=True)
    assert len(common) >= len(k_lc) - 1, (f"time grids differ: libcosim {t_lc[:3]}..{t_lc[-1]}, "
                                          f"orchestrator {t_or[:3]}..{t_or[-1]}")
    return i_lc, i_or


@pytest.mark.slow
def test_libcosim_matches_orchestrator_jacobi(paper_runs):
    lc, orch = paper_runs["lc"], paper_runs["orch"]
    i_lc, i_or = _aligned(paper_runs)
    signals = {k: v for k, v in orch.signals.items()}
    keys = sorted(k for k in lc.signals if _signal_class(k))
    assert any(_signal_class(k) == "r" for k in keys) and any(_signal_class(k) == "J" for k in keys)
    worst: dict[str, float] = {}
    mismatched = []
    for key in keys:
        assert key in signals, f"orchestrator did not record {key}"
        a = np.asarray(lc.signals[key])[i_lc]
        b = np.asarray(signals[key])[i_or]
        cls = _signal_class(key)
        if cls in ("flag", "decision"):
            diff = float(np.max(np.abs(a.astype(float) - b.astype(float))))
            if not np.array_equal(a.astype(float), b.astype(float)):
                first = int(np.argmax(a.astype(float) != b.astype(float)))
                mismatched.append(f"{key}: first differs at t = {lc.time[i_lc][first]:g} s")
        else:
            diff = float(np.max(np.abs(a - b)))
            if not diff <= 1e-9:
                mismatched.append(f"{key}: max |libcosim - orchestrator| = {diff:.3e}")
        worst[cls] = max(worst.get(cls, 0.0), diff)
    print(f"\n[{paper_runs['scenario']}] {paper_runs['stop']} s at h = {paper_runs['step']} s: "
          + ", ".join(f"max|diff| {c} = {d:.3e}" for c, d in sorted(worst.items())))
    assert not mismatched, "\n".join(mismatched)


def test_libcosim_isolation_outcome_matches(paper_runs):
    lc, orch = paper_runs["lc"], paper_runs["orch"]
    i_lc, i_or = _aligned(paper_runs)
    dec = sorted(k for k in lc.signals if _signal_class(k) == "decision")
    assert dec, "no observer decision signal recorded"
    for key in dec:
        a = np.asarray(lc.signals[key])[i_lc].astype(np.int64)
        b = np.asarray(orch.signals[key])[i_or].astype(np.int64)
        assert np.array_equal(a, b), key
    # the faulty agent is named by somebody during the run (the first fault is before STOP_EQUIV)
    assert any(np.any(np.asarray(lc.signals[k]) != 0) for k in dec)


def test_libcosim_csv_is_byte_identical(paper_runs):
    fmpy_csv = paper_runs["out"] / "fmpy.csv"
    assert (paper_runs["out"] / "libcosim.csv").read_bytes() == fmpy_csv.read_bytes()
