"""Campaigns on the batched engine (masfdi.campaign.batched) and on native FMUs, against the fmpy campaign."""
from __future__ import annotations

import zipfile
from dataclasses import replace

import pytest

from masfdi.engines import batch
from masfdi.campaign.runner import CampaignError, run_campaign
from masfdi.model.spec import load_spec

from paper_specs import short_toml
from test_campaign import THRESHOLDS, _without_engine


@pytest.fixture(scope="module")
def short(tmp_path_factory, paper_design):
    spec = load_spec(short_toml(tmp_path_factory.mktemp("spec") / "short.toml"))
    return spec, replace(paper_design("actuator"), spec=spec.for_scenario("actuator"))


@pytest.fixture(scope="module")
def fmpy_campaign(tmp_path_factory, short):
    spec, design = short
    return run_campaign(spec, tmp_path_factory.mktemp("fmpy"), seeds=2, amplitudes=(0.5, 1.0), engine="fmpy",
                        workers=1, thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)


@pytest.mark.slow
def test_batch_engine_gives_the_fmpy_campaign(tmp_path, short, fmpy_campaign, monkeypatch):
    spec, design = short
    monkeypatch.setattr(batch, "CHUNK", 3)  # several chunks per fault: the chunking must not show
    r = run_campaign(spec, tmp_path, seeds=2, amplitudes=(0.5, 1.0), engine="batch", workers=1,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)
    assert r.summary["engine"] == "batch" and r.summary["cases"]["ok"] == 2 + 3 * 2 * 2
    assert _without_engine(r.summary) == _without_engine(fmpy_campaign.summary)
    assert not (tmp_path / "fmus").exists()  # no FMUs built
    assert r.summary["isolated"]["overall"]["count"] > 0 and r.summary["false_alarm"]["overall"]["of"] == 8


@pytest.mark.slow
def test_batch_calibration_is_the_numpy_calibration(tmp_path, short):
    spec, design = short
    kw = dict(seeds=3, amplitudes=(1.0,), workers=1, design=design, plots=False)
    b = run_campaign(spec, tmp_path / "b", engine="batch", **kw).summary
    n = run_campaign(spec, tmp_path / "n", engine="numpy", **kw).summary
    for i, v in n["thresholds"].items():
        assert abs(b["thresholds"][i] - v) <= 1e-12 * v
    assert b["thresholds_from"] == n["thresholds_from"].replace("(numpy)", "(batch)") != n["thresholds_from"]
    strip = {"engine", "thresholds", "thresholds_from"}
    assert {k: v for k, v in b.items() if k not in strip} == {k: v for k, v in n.items() if k not in strip}


def test_a_resumed_batch_campaign_is_identical(tmp_path, short, monkeypatch):
    spec, design = short
    monkeypatch.setattr(batch, "CHUNK", 2)
    kw = dict(seeds=3, amplitudes=(1.0, 2.0), engine="batch", workers=1, design=design, plots=False)
    first = run_campaign(spec, tmp_path, **kw)
    whole = (tmp_path / "campaign.json").read_bytes()
    cases = sorted((tmp_path / "cases").glob("*.json"))
    assert len(cases) == 3 + 3 * 2 * 3
    for path in cases[::4]:   # as if killed: some cases of some chunks missing
        path.unlink()
    (tmp_path / "campaign.json").unlink()
    said = []
    again = run_campaign(spec, tmp_path, log=said.append, **kw)
    assert any("already in" in m and f"{len(cases[::4])} to run" in m for m in said)
    assert (tmp_path / "campaign.json").read_bytes() == whole and again.results == first.results


@pytest.mark.slow
def test_native_fmus_give_the_same_campaign(tmp_path, short, fmpy_campaign):
    spec, design = short
    r = run_campaign(spec, tmp_path, seeds=2, amplitudes=(0.5, 1.0), engine="fmpy", backend="native", workers=1,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)
    assert r.summary["backend"] == "native"
    with zipfile.ZipFile(tmp_path / "fmus" / "agent1_observer.fmu") as z:
        assert "sources/masfdi_fmi2.c" in z.namelist()  # the generated C, not a Python slave
    assert {k: v for k, v in r.summary.items() if k not in ("engine", "backend")} == \
        _without_engine(fmpy_campaign.summary)


def test_backend_without_fmus_is_refused(tmp_path, short):
    spec, design = short
    with pytest.raises(CampaignError, match="the batch engine builds no FMUs; --backend native needs an FMU"):
        run_campaign(spec, tmp_path, engine="batch", backend="native", design=design)
    with pytest.raises(CampaignError, match="unknown backend 'c'"):
        run_campaign(spec, tmp_path, engine="fmpy", backend="c", design=design)
    assert not any(tmp_path.iterdir())  # refused before anything was written


@pytest.mark.slow
def test_run_calibrates_on_the_batched_engine_as_on_the_fmus(tmp_path, short):
    from masfdi.jobs.workflow import run_scenario
    spec, _ = short
    b = run_scenario(spec, "actuator", tmp_path / "b", seeds=3, calibration_engine="batch", plots=False)
    f = run_scenario(spec, "actuator", tmp_path / "f", seeds=3, plots=False)
    assert b["calibration"]["engine"] == "batch" and f["calibration"]["engine"] == "fmpy"
    assert b["engine"] == f["engine"] == "fmpy"  # the fault run's, through the FMUs in both
    for i, v in f["thresholds"].items():
        assert abs(b["thresholds"][i] - v) <= 1e-12 * v
        assert b["calibration"]["run_maxima"][i] == pytest.approx(f["calibration"]["run_maxima"][i], rel=1e-12)
    assert b["false_alarm_runs"] == f["false_alarm_runs"] and b["episodes"] == f["episodes"]
    with pytest.raises(Exception, match="unknown calibration engine 'gpu'"):
        run_scenario(spec, "actuator", tmp_path / "x", seeds=3, calibration_engine="gpu", plots=False)
    assert not (tmp_path / "x").exists()
