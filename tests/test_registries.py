"""Registries that dispatch: an engine, an FMU backend and a decision rule registered from outside
masfdi (here, from the test) are offered by the command line and used by the pipeline, with no other
file touched."""
from __future__ import annotations

import dataclasses

import pytest

from masfdi.build_fmus import backends
from masfdi.build_fmus.builder import build_network, component_data
from masfdi.cli import main
from masfdi.engines import registry
from masfdi.engines.reference import run as reference_run
from masfdi.errors import BuildError
from masfdi.evaluation.calibration import fault_free_maxima
from masfdi.model import decision_rules
from masfdi.model.spec import load_spec, spec_to_dict
from test_spec import GOOD, write

THRESHOLDS = {1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104}


@pytest.fixture
def toy_fmu_engine(monkeypatch):
    """An engine that runs FMUs through the fmpy master and counts its runs."""
    calls = []
    fmpy = registry.ENGINES["fmpy"]

    def run(**keywords):
        calls.append(keywords["network_dir"])
        return fmpy.run(**keywords)

    monkeypatch.setitem(registry.ENGINES, "toy", registry.Engine("toy", "a toy FMU engine", needs_fmus=True,
                                                                 runner=run))
    return calls


def test_a_registered_engine_is_offered_and_runs_cosim(toy_fmu_engine, built_network, tmp_path, capsys):
    for command in ("cosim", "run", "campaign"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "toy" in capsys.readouterr().out.split("--engine", 1)[1].split("\n", 1)[0], command
    net = built_network("actuator", THRESHOLDS)
    assert main(["cosim", str(net), "--engine", "toy", "--stop", "0.5", "--out", str(tmp_path / "o")]) == 0
    assert toy_fmu_engine == [net]
    assert (tmp_path / "o" / "results.csv").stat().st_size > 0


@pytest.mark.slow
def test_a_registered_in_process_engine_calibrates(monkeypatch, paper_design):
    runs = []

    def run(**keywords):
        runs.append(keywords["parameters"])
        return reference_run(**keywords)

    monkeypatch.setitem(registry.ENGINES, "toy-numpy", registry.Engine("toy-numpy", "the reference, counted",
                                                                       needs_fmus=False, runner=run))
    design = paper_design("actuator")
    maxima = fault_free_maxima(design, [1, 2], engine="toy-numpy", workers=1)
    assert len(runs) == 2
    reference = fault_free_maxima(design, [1, 2], engine="numpy", workers=1)
    assert maxima.keys() == reference.keys()
    for i in reference:  # the same runs: the same maxima, bit for bit
        assert maxima[i].tolist() == reference[i].tolist() and len(maxima[i]) == 2
    with pytest.raises(ValueError, match="runs the design's network"):
        registry.cosimulate("toy-numpy", network_dir="x")


def test_an_engine_that_only_batches_is_refused_one_run(monkeypatch):
    monkeypatch.setitem(registry.ENGINES, "many", registry.Engine("many", "many runs only", needs_fmus=False,
                                                                  runner=None, batches=True))
    assert "many" not in registry.fmu_engines()
    with pytest.raises(Exception, match="runs many runs at once"):
        registry.cosimulate("many", design=object())


def test_a_registered_backend_is_offered_and_builds(monkeypatch, paper_design, tmp_path, capsys):
    written = []
    pythonfmu = backends.BACKENDS["pythonfmu"]

    def write(kit, components, out, staging, **keywords):
        written.append(sorted(components))
        return pythonfmu.function("write")(kit, components, out, staging, **keywords)

    monkeypatch.setitem(backends.BACKENDS, "toy", backends.Backend("toy", "pythonfmu, counted", fmi_versions=(2,),
                                                                   write=write))
    with pytest.raises(SystemExit):
        main(["build", "--help"])
    assert "{pythonfmu,native,toy}" in capsys.readouterr().out
    out = build_network(paper_design("actuator"), tmp_path / "net", backend="toy", observers_only=True)
    assert written == [["agent1_observer", "agent2_observer", "agent3_observer", "agent4_observer"]]
    assert sorted(p.name for p in out.glob("*.fmu")) == [f"{n}.fmu" for n in written[0]]
    with pytest.raises(BuildError, match=r"FMI 3\.0 FMUs come from the native backend only \(toy writes FMI 2\.0\)"):
        build_network(paper_design("actuator"), tmp_path / "net3", backend="toy", fmi=3)


def test_a_registered_decision_rule_is_accepted_used_and_named(monkeypatch, tmp_path, paper_design):
    monkeypatch.setitem(decision_rules.DECISION_RULES, "two-off", decision_rules.DecisionRule(
        "two-off", "the nearest hypothesis within two blocks", budget=lambda _: 2, takes_budget=False, c_twin=False))
    spec = load_spec(write(tmp_path, GOOD + '[evaluation]\ndecision_rule = "two-off"\n'))
    assert spec.evaluation.decision_rule == "two-off" and spec.evaluation.block_budget == 2
    assert spec_to_dict(spec)["evaluation"]["decision_rule"] == "two-off"
    assert decision_rules.rule_label("two-off", 2) == "two-off rule"
    # the observers get the rule's budget, as the FMU parameter every engine and FMU decides with
    paper = paper_design("actuator")
    design = dataclasses.replace(paper, spec=dataclasses.replace(
        paper.spec, evaluation=dataclasses.replace(paper.spec.evaluation, decision_rule="two-off")))
    observers = {n: d for n, (role, d) in component_data(design).items() if role == "observer"}
    assert {d["max_mismatched_blocks"] for d in observers.values()} == {2}
    # a rule without a C twin cannot go into the native observers
    with pytest.raises(BuildError, match="the two-off decision rule has no C implementation"):
        build_network(design, tmp_path / "native", backend="native")
    assert not (tmp_path / "native").exists()
