"""masfdi cosim: a built network or an SSP archive run as it is, in either engine."""
import json

import numpy as np
import pytest

from masfdi.build_fmus.ssp import export_ssp
from masfdi.cli import main
from masfdi.cosim import cosimulate, parse_assignment
from masfdi.errors import InputError, NetworkError

THRESHOLDS = {1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104}  # calibrated by masfdi run (README)


@pytest.fixture(scope="module")
def network_with_thresholds(built_network):
    return built_network("actuator", THRESHOLDS)


def test_a_network_folder_with_thresholds_isolates_as_built(network_with_thresholds, tmp_path):
    run = cosimulate(network_with_thresholds, tmp_path / "o", stop_time=25.0, parameters={})
    assert json.loads((tmp_path / "o" / "status.json").read_text()) == {"state": "complete"}
    decisions = json.loads((tmp_path / "o" / "decisions.json").read_text())
    assert decisions == run.decisions and set(decisions) == {f"agent{i}_observer" for i in (1, 2, 3, 4)}
    for spans in decisions.values():   # f1 on [10, 20): every observer names agent 1, and only then
        assert [s["names"] for s in spans] == [1]
        assert 10.0 < spans[0]["start"] < 11.0 and 20.0 < spans[0]["stop"] < 25.0
    header = (tmp_path / "o" / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and len(header) == 112


def test_an_archive_runs_the_same_in_both_engines_and_set_overrides_a_binding(network_with_thresholds, tmp_path):
    ssp = export_ssp(network_with_thresholds, tmp_path / "net.ssp", parameters={"agent1_plant": {"noise_seed": 3}})
    record = ["agent1_observer.J[1]", "agent4_observer.decision"]
    a = cosimulate(ssp, tmp_path / "a", stop_time=12.0, record=record, engine="fmpy")
    b = cosimulate(ssp, tmp_path / "b", stop_time=12.0, record=record, engine="libcosim")
    assert sorted(a.results.signals) == sorted(record)
    for name in record:
        assert np.array_equal(a.results.signals[name], b.results.signals[name]), name
    c = cosimulate(ssp, tmp_path / "c", stop_time=12.0, record=record, parameters={"agent1_plant": {"noise_seed": 4}})
    assert not np.array_equal(a.results.signals["agent1_observer.J[1]"], c.results.signals["agent1_observer.J[1]"])


@pytest.mark.parametrize("text, words", [("agent1_observer.J_th", "expected instance.variable=value"),
                                         ("J_th=0.1", "expected instance.variable=value"),
                                         ("agent1_observer.J_th=high", "'high' is not a number")])
def test_bad_assignments(text, words):
    with pytest.raises(InputError, match=words):
        parse_assignment(text)


def test_assignments_parse_numbers_and_booleans():
    assert parse_assignment("agent1_plant.noise_seed=7") == ("agent1_plant", "noise_seed", 7)
    assert parse_assignment("agent1_observer.J_th = 0.05") == ("agent1_observer", "J_th", 0.05)
    assert parse_assignment("agent1_plant.internal_noise=false") == ("agent1_plant", "internal_noise", False)


def test_cli_cosim_errors_are_one_line(network_with_thresholds, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    for argv, words in [(["cosim", "notes.txt", "--out", "o"], "notes.txt: (source): is neither a network folder"),
                        (["cosim", "missing", "--out", "o"], "missing: (source): no such file or folder"),
                        (["cosim", str(network_with_thresholds), "--record", "agent1_observer.nope", "--out", "o"],
                         "record: agent1_observer has no output 'nope'"),
                        (["cosim", str(network_with_thresholds), "--set", "agent9_plant.noise_seed=1", "--out", "o"],
                         "parameters: agent9_plant: no component of that name")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    with pytest.raises(NetworkError):
        cosimulate(network_with_thresholds, tmp_path / "x", record=["nope.x"])
