"""build_fmus.builder: network.json per the contract, deterministic bytes, speed, atomic writes, clear errors."""
from __future__ import annotations

import dataclasses
import os
import json
import re
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description  # noqa: E402

from masfdi.build_fmus import builder  # noqa: E402
from masfdi.build_fmus.builder import build_network  # noqa: E402
from masfdi.errors import BuildError  # noqa: E402


def files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_paper_network_builds_in_seconds_and_is_byte_identical(built_network, paper_design, tmp_path):
    first = built_network("actuator")
    t0 = time.perf_counter()
    again = build_network(paper_design("actuator"), tmp_path / "again")
    elapsed = time.perf_counter() - t0
    print(f"paper network (12 FMUs + network.json) built in {elapsed:.2f} s")
    assert elapsed < 10.0, f"{elapsed:.1f} s"  # about 0.3 s on an idle 2-core machine
    assert files(first) == files(again)
    names = sorted(files(first))
    assert names == sorted([f"agent{i}_{r}.fmu" for i in (1, 2, 3, 4) for r in ("stimulus", "plant", "observer")]
                           + ["network.json"])


def test_zip_members_have_fixed_metadata(built_network):
    with zipfile.ZipFile(built_network("actuator") / "agent1_observer.fmu") as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        assert names == sorted(names)
        assert {i.date_time for i in infos} == {(1980, 1, 1, 0, 0, 0)}
        assert "modelDescription.xml" in names
        assert "binaries/linux64/agent1_observer.so" in names
        for member in ("masfdi_runtime.py", "masfdi_contract.py", "masfdi_slave.py", "masfdi_observer.py", "observer.json",
                       "slavemodule.txt"):
            assert f"resources/{member}" in names
        xml = zf.read("modelDescription.xml").decode()
        assert "generationDateAndTime" not in xml
        # the support modules are masfdi/runtime.py and fmus/masfdi_slave.py verbatim
        root = Path(__file__).resolve().parents[1]
        for name, source in (("masfdi_runtime.py", "masfdi/runtime.py"), ("masfdi_contract.py", "masfdi/contract.py"),
                             ("masfdi_slave.py", "fmus/masfdi_slave.py")):
            assert zf.read(f"resources/{name}") == (root / source).read_bytes()


def test_guid_is_a_hash_of_the_content(built_network, paper_design, tmp_path):
    a, b = built_network("actuator"), build_network(paper_design("actuator"), tmp_path / "th", thresholds={2: 0.05})
    guid = {d: {f.name: read_model_description(str(f)).guid for f in d.glob("*.fmu")} for d in (a, b)}
    changed = sorted(n for n in guid[a] if guid[a][n] != guid[b][n])
    assert changed == ["agent2_observer.fmu"]
    assert len(set(guid[a].values())) == 12
    assert all(re.fullmatch(r"\{[0-9a-f-]{36}\}", g) for g in guid[a].values())


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_network_json_follows_the_contract(built_network, paper_design, scenario):
    net_dir = built_network(scenario)
    net = json.loads((net_dir / "network.json").read_text())
    spec = paper_design(scenario).spec
    assert net["format"] == "masfdi-network/1" and net["scenario"] == scenario
    assert net["step"] == spec.simulation.step and net["stop_time"] == spec.simulation.stop_time
    order = [(c["role"], c["agent"]) for c in net["components"]]
    assert order == [(r, i) for r in ("stimulus", "plant", "observer") for i in spec.ids]
    for c in net["components"]:
        assert c["name"] == f"agent{c['agent']}_{c['role']}" and c["fmu"] == c["name"] + ".fmu"

    variables = {c["name"]: {v.name: v for v in read_model_description(str(net_dir / c["fmu"])).modelVariables}
                 for c in net["components"]}
    driven = set()
    for conn in net["connections"]:
        (src, out), (dst, inp) = conn["from"], conn["to"]
        assert variables[src][out].causality == "output", conn
        assert variables[dst][inp].causality == "input", conn
        assert variables[src][out].type == variables[dst][inp].type == "Real", conn
        assert (dst, inp) not in driven, f"input driven twice: {conn}"
        driven.add((dst, inp))
    # every input is connected except the plants' external disturbance d
    for name, vs in variables.items():
        for v in vs.values():
            if v.causality == "input" and not (name.endswith("_plant") and v.name.startswith("d[")):
                assert (name, v.name) in driven, (name, v.name)
    # parameters: existing parameter variables; spec defaults
    for name, params in net["parameters"].items():
        for var in params:
            assert variables[name][var].causality == "parameter", (name, var)
    p1 = net["parameters"]["agent1_plant"]
    assert p1 == {"internal_noise": True, "noise_power": spec.disturbance.power,
                  "noise_correlation_time": spec.disturbance.correlation_time, "noise_seed": spec.simulation.seed}
    o1 = net["parameters"]["agent1_observer"]
    assert o1["window"] == spec.evaluation.window and o1["t_skip"] == spec.evaluation.t_skip
    assert "J_th" not in o1  # no thresholds given


def test_thresholds_become_defaults(paper_design, tmp_path):
    out = build_network(paper_design("actuator"), tmp_path / "net", thresholds={1: 0.03, 4: 0.02})
    net = json.loads((out / "network.json").read_text())
    assert net["parameters"]["agent1_observer"]["J_th"] == 0.03
    assert net["parameters"]["agent4_observer"]["J_th"] == 0.02
    assert "J_th" not in net["parameters"]["agent2_observer"]
    md = read_model_description(str(out / "agent4_observer.fmu"))
    (j_th,) = [v for v in md.modelVariables if v.name == "J_th"]
    assert float(j_th.start) == 0.02 and j_th.variability == "tunable"


def test_rebuild_replaces_and_removes_stale_fmus(paper_design, tmp_path):
    out = tmp_path / "net"
    out.mkdir()
    (out / "agent9_plant.fmu").write_bytes(b"stale")
    (out / "notes.txt").write_text("keep me")
    build_network(paper_design("actuator"), out)
    assert not (out / "agent9_plant.fmu").exists()
    assert (out / "notes.txt").read_text() == "keep me"
    assert (out / "agent1_plant.fmu").stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary directory left behind"


# --------------------------------------------------------------------------- errors

def test_out_dir_that_is_a_file(paper_design, tmp_path):
    f = tmp_path / "net"
    f.write_text("a file")
    with pytest.raises(BuildError, match="not a directory"):
        build_network(paper_design("actuator"), f)
    assert f.read_text() == "a file"


def test_design_mismatch(paper_design, tmp_path):
    act, sen = paper_design("actuator"), paper_design("sensor")
    with pytest.raises(BuildError, match="design: agents: the design has agents"):  # designs of another graph/scenario
        build_network(dataclasses.replace(act, agents=act.agents[:3]), tmp_path / "a")
    ad = act.agents[0]
    bad_L = dataclasses.replace(ad, L=ad.L[:, :-1])
    with pytest.raises(BuildError, match=r"design: agent 1\.gain: L is 11x5, expected 11x6"):
        build_network(dataclasses.replace(act, agents=(bad_L,) + act.agents[1:]), tmp_path / "b")
    other = dataclasses.replace(act.spec, agents=tuple(dataclasses.replace(a, A=a.A * 2) for a in act.spec.agents))
    with pytest.raises(BuildError, match="does not match the spec"):
        build_network(dataclasses.replace(act, spec=other), tmp_path / "c")
    with pytest.raises(BuildError, match="scenario"):
        build_network(dataclasses.replace(sen, spec=dataclasses.replace(sen.spec, scenario=None)), tmp_path / "d")
    nan_L = dataclasses.replace(ad, L=np.full_like(ad.L, np.nan))
    with pytest.raises(BuildError, match="NaN"):
        build_network(dataclasses.replace(act, agents=(nan_L,) + act.agents[1:]), tmp_path / "e")
    with pytest.raises(BuildError, match="Design"):
        build_network(object(), tmp_path / "f")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("thresholds, words", [({7: 0.1}, "not an agent"), ({1: -0.1}, "> 0"),
                                               ({1: float("nan")}, "finite"), ({1: "x"}, "number"),
                                               ([0.1, 0.2], "map")])
def test_bad_thresholds(paper_design, tmp_path, thresholds, words):
    with pytest.raises(BuildError, match=re.escape(words)):
        build_network(paper_design("actuator"), tmp_path / "net", thresholds=thresholds)
    assert not (tmp_path / "net").exists()


def test_failure_midway_leaves_nothing_half_written(paper_design, tmp_path, monkeypatch):
    real = builder._write_fmu
    calls = []

    def flaky(kit, role, data, dest, staging):
        calls.append(dest.name)
        if len(calls) == 6:
            raise OSError("disk full (simulated)")
        real(kit, role, data, dest, staging)

    monkeypatch.setattr(builder, "_write_fmu", flaky)
    with pytest.raises(OSError, match="disk full"):
        build_network(paper_design("actuator"), tmp_path / "new")
    assert list(tmp_path.iterdir()) == []

    old = tmp_path / "old"
    old.mkdir()
    (old / "network.json").write_text("previous")
    calls.clear()
    with pytest.raises(OSError, match="disk full"):
        build_network(paper_design("actuator"), old)
    assert files(old) == {"network.json": b"previous"}
    assert [p.name for p in tmp_path.iterdir()] == ["old"]


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_recorded_outputs_counts_what_the_master_records(built_network, paper_design, scenario):
    from masfdi.network import recorded_outputs
    from masfdi.orchestrator.master import run_network
    res = run_network(built_network(scenario), stop_time=0.02)
    assert recorded_outputs(paper_design(scenario).spec) == len(res.signals)


def test_observers_without_threshold_say_so_in_their_description(built_network, paper_design, tmp_path):
    bare = read_model_description(str(built_network("actuator") / "agent1_observer.fmu")).description
    assert "no threshold built in (J_th = 1e+30): it never alarms until J_th is set" in bare
    net = build_network(paper_design("actuator"), tmp_path / "th", thresholds={1: 0.1, 2: 0.1, 3: 0.1, 4: 0.1})
    assert "no threshold" not in read_model_description(str(net / "agent1_observer.fmu")).description


def test_a_killed_builds_staging_folder_is_removed_by_the_next_build(paper_design, tmp_path):
    import subprocess
    import sys
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()          # a pid that no longer runs
    stale = tmp_path / f".net.{dead}.abc123.tmp"
    (stale / ".staging").mkdir(parents=True)
    (stale / "agent1_plant.fmu").write_bytes(b"half")
    running = tmp_path / f".net.{os.getpid()}.xyz789.tmp"   # a build still running (here: this process)
    running.mkdir()
    other = tmp_path / f".other.{dead}.abc123.tmp"            # another folder's staging is not touched
    other.mkdir()
    build_network(paper_design("actuator"), tmp_path / "net")
    assert not stale.exists() and running.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([running.name, other.name, "net"])


def test_the_builder_checks_the_fmus_it_wrote_against_the_contract(built_network):
    """contract_problems is what build_network runs on every network before it lets it out: clean on a
    real build, and it finds each kind of break."""
    import copy
    import json

    from masfdi.build_fmus.builder import _declared
    from masfdi.network import contract_problems

    net_dir = built_network("actuator")
    network = json.loads((net_dir / "network.json").read_text())
    declared = {c["name"]: _declared(net_dir / c["fmu"]) for c in network["components"]}
    assert contract_problems(network, declared) == []

    wrong_input = copy.deepcopy(network)
    wrong_input["connections"][0]["to"][1] = "u[9]"
    assert any("agent1_plant has no input u[9]" in p for p in contract_problems(wrong_input, declared))
    unfed = copy.deepcopy(network)
    unfed["connections"] = [c for c in network["connections"] if c["to"] != ["agent2_observer", "flags1[1]"]]
    assert contract_problems(unfed, declared) == ["agent2_observer: flags1[1]: an input no connection feeds"]
    twice = copy.deepcopy(network)
    twice["connections"].append(copy.deepcopy(network["connections"][0]))
    assert any("is fed twice" in p for p in contract_problems(twice, declared))
    odd = copy.deepcopy(declared)
    odd["agent1_plant"]["gain"] = ("parameter", "Real")
    odd["agent1_observer"]["decision"] = ("output", "Real")
    assert contract_problems(network, odd) == [
        "agent1_plant: gain: not a variable of the plant contract",
        "agent1_observer: decision: is output Real, the contract says output Integer"]
