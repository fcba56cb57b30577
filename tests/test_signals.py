"""Signals through the command line: one exit code per signal (128 + its number: 130 SIGINT, 143 SIGTERM,
129 SIGHUP) whichever part of the work it stops, status.json "interrupted" with the signal's name, one
line on stderr, and no scratch left in TMPDIR (a SIGKILLed run's is removed by the next one)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from masfdi.files import remove_dead, scratch_folder
from paper_specs import short_toml


def _default_signals() -> None:
    """In the child: the signals as a terminal session has them. A suite started in the background has SIGINT
    ignored, one started with nohup SIGHUP, and masfdi leaves an ignored signal ignored."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


def _start(args, tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "masfdi", *args], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(scratch)},
                            preexec_fn=_default_signals)
    return proc, scratch


def _read_until(proc: subprocess.Popen, text: str) -> list[str]:
    """stderr lines up to and with the first that contains ``text`` (the process is still at that point)."""
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"{text!r} never came: {''.join(lines)}{proc.stdout.read()}")


def _wait_for(condition, proc: subprocess.Popen, what: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        assert proc.poll() is None, f"ended before {what}: {proc.communicate()}"
        time.sleep(0.1)
    raise AssertionError(f"no {what} within {timeout} s")


def _workers_busy(scratch: Path) -> bool:
    """A Dask worker of the command has unpacked FMUs into its scratch folder: the runs are under way."""
    return any(run.is_dir() for folder in scratch.glob("masfdi_workers_*") for run in folder.glob("masfdi_run_*"))


def _finish(proc: subprocess.Popen, before: list[str]) -> tuple[str, list[str]]:
    out, err = proc.communicate(timeout=180)
    lines = [line for line in (''.join(before) + err).splitlines() if line.strip()]
    return out, lines


def _one_error_line(lines: list[str], start: str) -> None:
    said = [line for line in lines if line.startswith("masfdi: ")]
    assert len(said) == 1 and said[0] == lines[-1] and said[0].startswith(start), lines
    assert not any("Traceback" in line for line in lines), lines


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(k) for k in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += list(kids - out)
            out |= kids
    return out


def _gone(pids, timeout=30.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = []
        for p in pids:
            try:
                alive.append("zombie" not in Path(f"/proc/{p}/status").read_text().lower())
            except OSError:
                pass
        if not any(alive):
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_sigterm_in_the_fault_run_exits_143_as_in_calibration(tmp_path):
    """The issue's example: SIGTERM while the fault run steps (the master turns it into a flag) exited 130."""
    proc, scratch = _start(["run", "--scenario", "actuator", "--seeds", "1", "--calibration-engine", "batch",
                            "--no-plots", "--out", "o"], tmp_path)
    before = _read_until(proc, "actuator: fault run: 25%")
    proc.send_signal(signal.SIGTERM)
    _, lines = _finish(proc, before)
    assert proc.returncode == 143, lines
    _one_error_line(lines, "masfdi: terminated (SIGTERM): interrupted at t = ")
    for status in (tmp_path / "o" / "status.json", tmp_path / "o" / "actuator" / "status.json"):
        state = json.loads(status.read_text())
        assert state["state"] == "interrupted" and state["signal"] == "SIGTERM", state
    assert not (tmp_path / "o" / "actuator" / "report.json").exists()
    assert list(scratch.iterdir()) == []


@pytest.mark.slow
def test_sighup_in_the_calibration_stops_like_sigterm_and_leaves_no_worker_scratch(tmp_path):
    """SIGHUP killed the process outright: status.json stayed at "running" and the workers' scratch stayed."""
    proc, scratch = _start(["run", "--scenario", "actuator", "--seeds", "2", "--no-plots", "--out", "o"], tmp_path)
    _wait_for(lambda: _workers_busy(scratch), proc, "calibration run on a worker")
    workers = _descendants(proc.pid)
    proc.send_signal(signal.SIGHUP)
    _, lines = _finish(proc, [])
    assert proc.returncode == 129, lines
    _one_error_line(lines, "masfdi: terminated (SIGHUP)")
    state = json.loads((tmp_path / "o" / "actuator" / "status.json").read_text())
    assert state["state"] == "interrupted" and state["signal"] == "SIGHUP", state
    assert workers and _gone(workers)
    assert list(scratch.iterdir()) == []


@pytest.mark.slow
def test_sigterm_in_a_campaign_exits_143_not_130(tmp_path):
    """The campaign re-raised every interruption as a plain KeyboardInterrupt: SIGTERM exited 130."""
    spec = short_toml(tmp_path / "short.toml")
    proc, scratch = _start(["campaign", str(spec), "--engine", "numpy", "--workers", "1", "--seeds", "3",
                            "--amplitudes", "1", "--no-plots", "--out", "c"], tmp_path)
    _wait_for(lambda: len(list((tmp_path / "c" / "cases").glob("*.json"))) >= 1, proc, "finished case")
    proc.send_signal(signal.SIGTERM)
    _, lines = _finish(proc, [])
    assert proc.returncode == 143, lines
    _one_error_line(lines, "masfdi: terminated (SIGTERM): ")
    assert "run the same command again to finish" in lines[-1]
    assert not (tmp_path / "c" / "campaign.json").exists()
    assert list(scratch.iterdir()) == []


@pytest.mark.slow
def test_the_scratch_of_a_sigkilled_run_is_removed_by_the_next_command(tmp_path):
    proc, scratch = _start(["run", "--scenario", "actuator", "--seeds", "2", "--no-plots", "--out", "o"], tmp_path)
    _wait_for(lambda: _workers_busy(scratch), proc, "calibration run on a worker")
    workers = _descendants(proc.pid)
    proc.kill()
    proc.communicate(timeout=60)
    assert workers and _gone(workers)   # they watch this process and leave with it
    left = sorted(p.name for p in scratch.iterdir())
    assert left and all(name.startswith(f"masfdi_workers_{proc.pid}_") for name in left), left
    # any later command that makes a scratch folder there removes it (here: an SSP export's build folder)
    done = subprocess.run([sys.executable, "-m", "masfdi", "ssp", "--no-thresholds", "--out", "n.ssp"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600, env={**os.environ, "TMPDIR": str(scratch)})
    assert done.returncode == 0, done.stderr
    assert list(scratch.iterdir()) == []


def test_remove_dead_keeps_folders_of_running_processes_and_names_that_are_not_scratch(tmp_path):
    dead = 2 ** 22 + 12345   # above the kernel's pid_max ceiling: no process has it
    made = [tmp_path / f"masfdi_run_{dead}_a", tmp_path / f".masfdi_conformance_{dead}_b",
            tmp_path / f"masfdi_run_{os.getpid()}_c", tmp_path / "masfdi_run_notapid_d", tmp_path / f"other_{dead}_e"]
    for path in made:
        path.mkdir()
    (made[0] / "file").write_text("x")
    remove_dead(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in made[2:])
    fresh = scratch_folder("workers", tmp_path)
    assert fresh.name.startswith(f"masfdi_workers_{os.getpid()}_") and fresh.is_dir()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_one_exit_code_per_signal(signum):
    from masfdi.errors import interruption, signal_of
    exc = interruption(signum, "why")
    assert isinstance(exc, KeyboardInterrupt) and signal_of(exc) == signum and str(exc) == "why"
