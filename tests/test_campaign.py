"""Campaigns: per-case metrics and statistics against hand counts, engines agreeing, and the
reliability of the Dask execution (a killed worker, a failed case, Ctrl-C, resume after a kill)."""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from masfdi.campaign.cases import case_metrics, make_cases
from masfdi.campaign.runner import run_campaign
from masfdi.campaign.stats import aggregate, clopper_pearson
from masfdi.evaluation.isolation import isolated
from masfdi.executor import Executor
from masfdi.model.spec import load_spec
from paper_specs import short_toml

THRESHOLDS = {1: 0.012, 2: 0.0058, 3: 0.0059, 4: 0.0067}   # inputs, near the calibrated ones of the short spec


@pytest.fixture(scope="module")
def short(tmp_path_factory, paper_design):
    """(spec, design) of the short network; the gains are the paper design's (they do not depend on
    the run length or the fault times)."""
    spec = load_spec(short_toml(tmp_path_factory.mktemp("spec") / "short.toml"))
    return spec, replace(paper_design("actuator"), spec=spec.for_scenario("actuator"))


@pytest.fixture(scope="module")
def serial_fmpy(tmp_path_factory, short):
    """The undisturbed reference: fmpy engine, in-process loop, native FMUs (the same runs as pythonfmu's, bit
    for bit: tests/test_native.py; the pythonfmu campaign path runs in tests/test_external_plants.py)."""
    spec, design = short
    out = tmp_path_factory.mktemp("serial_fmpy")
    return run_campaign(spec, out, seeds=1, amplitudes=(1.0, 2.0), engine="fmpy", backend="native", workers=1,
                        thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)


@pytest.fixture(scope="module")
def dask2():
    with Executor(workers=2) as ex:
        yield ex


def _without_engine(summary: dict) -> dict:
    """What two engines (or backends) must agree on: everything but their names."""
    return {k: v for k, v in summary.items() if k not in ("engine", "backend")}


# ---------------------------------------------------------------------------- metrics by hand

def test_case_metrics_and_isolated_verdict_by_hand():
    from masfdi.model.spec import Fault
    t = np.round(np.arange(0, 1000) * 0.01, 10)            # 0 .. 9.99 s
    fault = Fault(agent=2, kind="actuator", amplitude=(1.0,), start=5.0, stop=7.0)
    alarms = {1: (t >= 5.20) & (t < 7.5), 2: np.zeros_like(t, dtype=bool)}
    # agent 1 names nobody until 5.5 s, agent 2 from 5.5 s to the end except 6.5-6.7 s (agent 3)
    named1 = np.where(t >= 5.5, 2, 0)
    named1[(t >= 6.5) & (t < 6.7)] = 3
    # agent 2 names agent 2 only on [6.9, 7.0): a finite delay, but not isolated
    named2 = np.where((t >= 6.9) & (t < 7.0), 2, 0)
    m = case_metrics(t, 0.01, alarms, {1: named1, 2: named2}, fault, t_skip=1.0, tail=1.0)
    a1, a2 = m["1"], m["2"]
    assert a1["alarm"] and a1["detection_delay"] == pytest.approx(0.2)
    assert a1["isolation_delay"] == pytest.approx(0.5)
    # the decisions of the steps in [5, 7) are in the rows at 5.01 .. 7.00: 49 nobody, 20 agent 3, 131 agent 2
    assert (a1["named_right"], a1["named_nobody"], a1["named_other"]) == (0.655, 0.245, 0.1)
    # after the delay, rows 5.5 .. 7.0: 151 steps, 131 right = 86.8 % < 90 %: not isolated
    assert a1["isolated"] is False and a1["verdict"] == "not isolated"
    assert a1["decision"] == 2
    assert not a2["alarm"] and a2["detection_delay"] is None
    assert a2["isolation_delay"] == pytest.approx(1.9) and a2["isolated"] is True  # 100 % of [6.9, 7)
    # the rule itself (the report's): from the first naming, 90 % of the steps is enough
    named = np.full(200, 2)
    named[100:120] = 1                                        # 20 of 200 steps wrong: exactly 90 %
    assert isolated(named, 2)
    named[120] = 1                                            # one step more: 89.5 %
    assert not isolated(named, 2)
    assert not isolated(np.ones(200), 2)                      # never named: never isolated
    free = case_metrics(t, 0.01, {1: t >= 0.5, 2: t >= 3.0}, {1: np.zeros_like(t), 2: np.where(t > 4, 1, 0)},
                        None, t_skip=1.0, tail=1.0)
    assert free["1"] == {"alarm": True, "decision": None} and free["2"] == {"alarm": True, "decision": 1}


def test_clopper_pearson_matches_closed_forms():
    n = 8
    assert clopper_pearson(0, n)[0] == 0.0
    assert clopper_pearson(0, n)[1] == pytest.approx(1 - 0.025 ** (1 / n))
    assert clopper_pearson(n, n) == pytest.approx([0.025 ** (1 / n), 1.0])
    lo, hi = clopper_pearson(3, 10)
    assert lo < 0.3 < hi and clopper_pearson(0, 0) is None


def test_aggregate_rates_and_confusion_on_a_synthetic_campaign(paper_design):
    design = paper_design("actuator")          # faults f1: agent 1, f2: agent 4, f3: agent 3
    cases = make_cases(design.spec, seeds=2, amplitudes=(1.0,))
    assert [c.id for c in cases][:2] == ["nofault_s1", "nofault_s2"] and len(cases) == 8
    assert len({c.noise_seed for c in cases}) == 8   # seeds differ per fault and seed index

    def agent(alarm, decision, det=None, iso=None, ok=False):
        return {"alarm": alarm, "detection_delay": det, "decision": decision, "isolation_delay": iso,
                "named_right": 1.0 if ok else 0.0, "named_nobody": 0.0 if ok else 1.0, "named_other": 0.0,
                "isolated": ok}
    res = {}
    # fault-free: seed 1 agent 2 alarms and names 3; seed 2 quiet
    res["nofault_s1"] = {"status": "ok", "agents": {"1": {"alarm": False, "decision": None},
                                                    "2": {"alarm": True, "decision": 3},
                                                    "3": {"alarm": False, "decision": None},
                                                    "4": {"alarm": False, "decision": None}}}
    res["nofault_s2"] = {"status": "ok", "agents": {str(i): {"alarm": False, "decision": None} for i in (1, 2, 3, 4)}}
    c = {c.id.split("_x")[0] + c.id[-3:]: c.id for c in cases if c.fault_index is not None}
    # f1 (agent 1): seed 1 all right; seed 2 missed by everyone
    res[c["f1-agent1_s1"]] = {"status": "ok", "agents": {str(i): agent(True, 1, 0.1 * i, 0.5 * i, True) for i in (1, 2, 3, 4)}}
    res[c["f1-agent1_s2"]] = {"status": "ok", "agents": {str(i): agent(False, None) for i in (1, 2, 3, 4)}}
    # f2 (agent 4): seed 1 agents 1, 4 name 4, agents 2, 3 name 1; seed 2 failed
    res[c["f2-agent4_s1"]] = {"status": "ok", "agents": {"1": agent(True, 4, 0.2, 0.4, True), "2": agent(False, 1),
                                                          "3": agent(False, 1), "4": agent(True, 4, 0.3, 0.6, True)}}
    res[c["f2-agent4_s2"]] = {"status": "failed", "reason": "agent4_stimulus: fmi2SetReal returned discard"}
    # f3 (agent 3): both seeds: everybody names 3
    for k in (1, 2):
        res[c[f"f3-agent3_s{k}"]] = {"status": "ok", "agents": {str(i): agent(True, 3, 0.1, 0.2, True) for i in (1, 2, 3, 4)}}
    s = aggregate(design, cases, res)
    assert s["cases"] == {"total": 8, "fault_free": 2, "with_fault": 6, "ok": 7, "failed": 1}
    assert s["failed_cases"] == [{"case": c["f2-agent4_s2"], "reason": "agent4_stimulus: fmi2SetReal returned discard"}]
    assert (s["false_alarm"]["overall"]["count"], s["false_alarm"]["overall"]["of"]) == (1, 8)
    assert s["false_alarm"]["per_agent"]["2"]["rate"] == 0.5 and s["false_alarm"]["per_agent"]["1"]["rate"] == 0.0
    f1 = s["missed_detection"]["f1"]["by_factor"]["1.0"]
    assert (f1["network"]["count"], f1["network"]["of"]) == (1, 2)
    assert f1["isolated_all_agents"]["rate"] == 0.5
    assert s["missed_detection"]["f2"]["seen_by"] == [1, 4]        # only agents 1 and 4 have agent 4 in their model
    assert s["missed_detection"]["f2"]["by_factor"]["1.0"]["network"] == {"count": 0, "of": 1, "rate": 0.0,
                                                                       "ci95": clopper_pearson(0, 1)}
    assert s["detection_delay"]["f1"]["network"]["n"] == 1 and s["detection_delay"]["f1"]["network"]["never"] == 1
    assert s["detection_delay"]["f1"]["network"]["p50"] == pytest.approx(0.1)   # first of agents: agent 1
    assert s["isolation_delay"]["f1"]["all_agents"]["max"] == pytest.approx(2.0)  # last agent, 0.5 * 4
    assert s["isolation_delay"]["f2"]["all_agents"]["n"] == 0
    conf = s["confusion"]["counts"]
    assert conf["no fault"] == {"1": 0, "2": 0, "3": 1, "4": 0, "nobody": 7}
    assert conf["1"] == {"1": 4, "2": 0, "3": 0, "4": 0, "nobody": 4}
    assert conf["4"] == {"1": 2, "2": 0, "3": 0, "4": 2, "nobody": 0}
    assert conf["3"] == {"1": 0, "2": 0, "3": 8, "4": 0, "nobody": 0}
    # isolated pairs: f1 s1 4, f2 s1 2, f3 8 of 4 * 5 ok fault cases
    assert (s["isolated"]["overall"]["count"], s["isolated"]["overall"]["of"]) == (14, 20)


# ---------------------------------------------------------------------------- engines and failures

@pytest.mark.slow
def test_numpy_and_fmpy_engines_give_identical_campaigns(tmp_path, short, serial_fmpy):
    spec, design = short
    r = run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0, 2.0), engine="numpy", workers=1,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=True)
    assert r.summary["cases"]["ok"] == 7 and serial_fmpy.summary["cases"]["ok"] == 7
    assert _without_engine(r.summary) == _without_engine(serial_fmpy.summary)
    # the campaign saw something: every fault detected, and someone isolated it
    assert all(m["by_factor"]["1.0"]["network"]["count"] == 0 for m in r.summary["missed_detection"].values())
    assert r.summary["isolated"]["overall"]["count"] > 0
    assert all(p.exists() and p.stat().st_size > 0 for p in r.files)


@pytest.mark.slow
def test_a_failing_case_is_recorded_and_the_campaign_goes_on(tmp_path, short, serial_fmpy):
    spec, design = short
    r = run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0, math.nan), engine="fmpy", backend="native", workers=1,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)
    assert r.summary["cases"]["failed"] == 3 and r.summary["cases"]["ok"] == 4
    reasons = {f["case"]: f["reason"] for f in r.summary["failed_cases"]}
    assert set(reasons) == {c.id for c in r.cases if c.factor is not None and math.isnan(c.factor)}
    assert all(re.search(r"agent\d+_stimulus\.fault_amplitude_\d+\[\d+\]: is a Real: nan is not a finite number", why)
               for why in reasons.values()), reasons
    on_disk = json.loads((tmp_path / "cases" / f"{next(iter(reasons))}.json").read_text())
    assert on_disk["result"]["status"] == "failed"
    # the good cases are those of the undisturbed run
    assert r.summary["missed_detection"]["f1"]["by_factor"]["1.0"] == \
        serial_fmpy.summary["missed_detection"]["f1"]["by_factor"]["1.0"]


# ---------------------------------------------------------------------------- Dask

@pytest.mark.slow
def test_the_default_workers_come_from_masfdi_workers_and_one_job_starts_no_cluster(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("MASFDI_WORKERS", "3")
    assert Executor().workers == 3 and Executor(workers=2).workers == 2
    monkeypatch.delenv("MASFDI_WORKERS")
    assert Executor().workers == (os.cpu_count() or 1)
    with Executor(workers=2) as ex:
        assert ex.map(abs, [-4]) == [4] and ex._client is None   # ran here: no LocalCluster for one job
    from masfdi.cli import main
    monkeypatch.setenv("MASFDI_WORKERS", "two")
    assert main(["campaign", "--seeds", "1", "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["masfdi: error: environment: MASFDI_WORKERS: 'two': must be a whole number >= 1 (the default "
                   "number of local worker processes)"]
    assert not (tmp_path / "never").exists()


def test_dask_executor_keeps_job_order_and_designs_as_serial(dask2, paper_design):
    from masfdi.design.synthesis import design_network
    from masfdi.model.spec import default_spec
    assert dask2.map(abs, [-3, 2, -1]) == [3, 2, 1]
    with Executor(scheduler=dask2.client.scheduler.address) as remote:   # --scheduler ADDRESS
        assert remote.map(abs, [-5, 4]) == [5, 4] and set(remote.worker_pids()) == set(dask2.worker_pids())
    with pytest.raises(ValueError, match="math domain error"):
        dask2.map(math.sqrt, [1.0, -1.0])
    d = design_network(default_spec().for_scenario("actuator"), executor=dask2)
    ref = paper_design("actuator")
    assert [a.model.agent for a in d.agents] == [1, 2, 3, 4]
    for a, b in zip(d.agents, ref.agents):
        assert np.array_equal(a.L, b.L) and np.array_equal(a.L0, b.L0)
        assert a.certificate.hminus_index == b.certificate.hminus_index


def _read_tree(handle) -> dict:
    from masfdi.executor import local_folder
    root = local_folder(handle)
    return {"root": str(root), "files": {f.relative_to(root).as_posix(): f.read_bytes()
                                         for f in sorted(root.rglob("*")) if f.is_file()}}


@pytest.mark.slow
def test_a_remote_scheduler_gets_the_fmus_sent(dask2, tmp_path):
    """Workers of --scheduler need not see this machine's files: the folder is shipped, unpacked once."""
    from masfdi.executor import FolderPayload
    src = tmp_path / "net"
    (src / "sub").mkdir(parents=True)
    (src / "network.json").write_text("{}")
    (src / "sub" / "a.fmu").write_bytes(bytes(range(256)) * 100)
    assert dask2.folder(src) == str(src)   # a LocalCluster shares this machine's files
    with Executor(scheduler=dask2.client.scheduler.address) as remote:
        handle = remote.folder(src)
        assert remote.folder(src) is handle   # the same content is sent once
        payload = FolderPayload.of(src)
        got = remote.map(_read_tree, [handle] * 3)
        for g in got:   # unpacked under the content's hash, not at the source path; the same bytes
            assert g["root"] != str(src) and g["root"].endswith(payload.digest)
            assert g["files"] == {"network.json": b"{}", "sub/a.fmu": bytes(range(256)) * 100}
    assert FolderPayload.of(src) == payload   # deterministic: equal content, equal digest


@pytest.mark.slow
def test_a_campaign_through_a_scheduler_equals_the_local_one(tmp_path, short, serial_fmpy, dask2):
    spec, design = short
    r = run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0, 2.0), engine="fmpy", backend="native",
                     scheduler=dask2.client.scheduler.address, thresholds=THRESHOLDS, thresholds_source="test",
                     design=design, plots=False)
    assert _without_engine(r.summary) == _without_engine(serial_fmpy.summary)


@pytest.mark.slow
def test_a_scheduler_that_does_not_answer_refuses_the_campaign_before_any_run(tmp_path, short, monkeypatch):
    """It was exit 1 with Dask's own words after the design, the build and "calibrating ...": now the
    option, the address and what to do, before any run, and the folder as it was."""
    import socket
    from masfdi import executor
    from masfdi.errors import InputError
    monkeypatch.setattr(executor, "CONNECT_TIMEOUT", 2.0)
    with socket.socket() as s:   # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    spec, design = short
    (tmp_path / "keep.txt").write_text("mine")
    said, closed = [], []
    close = executor.Executor.close
    monkeypatch.setattr(executor.Executor, "close", lambda self: (closed.append(self.scheduler), close(self)))
    with pytest.raises(InputError) as err:
        run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0,), engine="fmpy", backend="native", scheduler=address, design=design,
                     plots=False, log=said.append)
    assert (err.value.source, err.value.field) == ("--scheduler", address)
    assert "no Dask scheduler answered within 2 s" in err.value.problem and "\n" not in str(err.value)
    assert said == [] and sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    assert closed == [address]   # the executor the campaign made was closed (it was left open)


@pytest.mark.slow
def test_killing_a_worker_mid_campaign_changes_nothing(tmp_path, short, serial_fmpy, dask2):
    spec, design = short
    before = dask2.worker_pids()
    assert len(before) == 2
    killed = []

    def progress(done, total, failed):
        if not killed:   # the first case is back: the other worker is busy with a case; kill it
            victim = sorted(before.values())[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    r = run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0, 2.0), engine="fmpy", backend="native", executor=dask2,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False, progress=progress)
    assert killed
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(dask2.worker_pids()) < 2:
        time.sleep(0.5)
    after = dask2.worker_pids()
    assert killed[0] not in after.values() and len(after) == 2   # the nanny started a new worker
    assert _without_engine(r.summary) == _without_engine(serial_fmpy.summary)


def _sigint_default():
    # A suite started in the background (nohup, `&`) has SIGINT ignored, and children inherit that;
    # the Ctrl-C test needs the child to get Python's own handler, as it does from a terminal.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cli(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "masfdi", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_default, **kw)


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        out |= {int(p) for p in (task / "children").read_text().split()}
    return out


def _wait_for_cases(out: Path, n: int, proc, timeout=240.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        have = len(list((out / "cases").glob("*.json"))) if (out / "cases").exists() else 0
        if have >= n:
            return have
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    raise AssertionError("no cases appeared")


def _gone(pids, timeout=20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(Path(f"/proc/{p}").exists() and "zombie" not in Path(f"/proc/{p}/status").read_text().lower()
                   for p in pids):
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_ctrl_c_keeps_finished_cases_and_a_killed_campaign_resumes_identically(tmp_path, short):
    from masfdi.design.synthesis import save_design
    spec, design = short
    design_file = save_design(design, tmp_path / "design.json")
    args = ["campaign", "--design", str(design_file), "--engine", "numpy", "--seeds", "3", "--amplitudes", "1",
            "--workers", "2", "--no-plots"]
    total = 3 + 3 * 3
    out = tmp_path / "run"
    # Ctrl-C: exit 130, finished cases kept, no campaign.json, the workers gone
    proc = _cli([*args, "--out", str(out)])
    have = _wait_for_cases(out, 2, proc)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "run the same command again" in stderr
    kept = len(list((out / "cases").glob("*.json")))
    assert have <= kept < total and not (out / "campaign.json").exists()
    assert workers and _gone(workers)
    # SIGKILL: the workers die with it
    proc = _cli([*args, "--out", str(out)])
    _wait_for_cases(out, kept + 2, proc)
    workers = _children(proc.pid)
    proc.kill()
    proc.communicate(timeout=30)
    assert len(list((out / "cases").glob("*.json"))) < total
    assert workers and _gone(workers)
    # resume: the same campaign.json as an undisturbed run (here, in-process loop)
    proc = _cli([*args, "--out", str(out)])
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert "already in" in stderr
    assert "false alarms" in stdout and "confusion" in stdout
    ref = run_campaign(spec, tmp_path / "ref", seeds=3, amplitudes=(1.0,), engine="numpy", workers=1,
                       design=design, plots=False)
    assert (out / "campaign.json").read_bytes() == ref.files[0].read_bytes()


def test_a_campaign_folder_of_other_settings_is_refused(tmp_path, short, serial_fmpy):
    spec, design = short
    other = {i: 2 * v for i, v in THRESHOLDS.items()}
    import shutil
    shutil.copytree(serial_fmpy.out_dir / "cases", tmp_path / "cases")
    from masfdi.campaign.runner import CampaignError
    with pytest.raises(CampaignError, match="other settings"):
        run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0,), engine="fmpy", backend="native", workers=1, thresholds=other,
                     design=design, plots=False)


def test_recording_a_subset_gives_the_same_signals(built_network):
    from masfdi.errors import NetworkError
    from masfdi.orchestrator.master import run_network
    net = built_network("actuator")
    full = run_network(net, stop_time=1.0)
    pick = [("agent1_observer", "J[2]"), ("agent4_observer", "decision"), ("agent3_plant", "y[1]")]
    part = run_network(net, stop_time=1.0, record=pick)
    assert sorted(part.signals) == sorted(f"{i}.{v}" for i, v in pick)
    assert all(np.array_equal(part.signals[k], full.signals[k]) for k in part.signals)
    assert np.array_equal(part.time, full.time)
    with pytest.raises(NetworkError, match="agent1_observer has no output 'nope'"):
        run_network(net, stop_time=0.1, record=[("agent1_observer", "nope")])


@pytest.mark.slow
def test_the_libcosim_engine_gives_the_same_campaign(tmp_path, short, serial_fmpy):
    spec, design = short
    r = run_campaign(spec, tmp_path, seeds=1, amplitudes=(1.0, 2.0), engine="libcosim", backend="native", workers=1,
                     thresholds=THRESHOLDS, thresholds_source="test", design=design, plots=False)
    assert r.summary["cases"]["ok"] == 7 and r.summary["engine"] == "libcosim"
    assert _without_engine(r.summary) == _without_engine(serial_fmpy.summary)
