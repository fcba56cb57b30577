"""Every write a transaction (issue 33, item 2): ``build``, ``fmu``, ``ssp``, ``linearize --out`` and the
conformance export write beside their target and replace it whole at the end, so a failure or a signal
in the middle leaves the previous output byte for byte as it was (the sha1 of the tree), never a mix."""
from __future__ import annotations

import hashlib
import os
import shutil
import signal
from pathlib import Path

import pytest

from masfdi import cli
from masfdi.errors import Terminated
from masfdi.files import replace_entries


def digest(root: Path) -> str:
    """The sha1 of everything under ``root``: names, kinds, modes and bytes."""
    h = hashlib.sha1()
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        h.update(f"{p.relative_to(root)}\0{st.st_mode:o}\0".encode())
        if p.is_file() and not p.is_symlink():
            h.update(p.read_bytes())
    return h.hexdigest()


def failed(capsys, argv, code: int = 1) -> str:
    """``masfdi argv`` exits ``code`` with one line and no traceback; returns the line."""
    got = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("masfdi: warning")]
    assert got == code, err
    assert "Traceback" not in err and len(lines) == 1, err
    return lines[0]


@pytest.fixture
def sigterm_stops():
    """SIGTERM raises Terminated, as in the masfdi command (cli.console_main)."""
    old = signal.signal(signal.SIGTERM, cli._terminate)
    yield
    signal.signal(signal.SIGTERM, old)


def rename_failing_at(monkeypatch, name: str):
    """os.rename raises OSError the first time it would put something at a path named ``name``."""
    real = os.rename
    failed = []

    def rename(src, dst, *a, **k):
        if Path(dst).name == name and not failed:
            failed.append(dst)
            raise OSError(28, "No space left on device (injected)")
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "rename", rename)


def staged_pair(tmp_path: Path) -> tuple[Path, Path]:
    old, new = tmp_path / "out", tmp_path / ".staged"
    old.mkdir()
    new.mkdir()
    for k, name in enumerate(("a.fmu", "b.fmu", "c.fmu")):
        (old / name).write_text(f"old {k}")
        (new / name).write_text(f"new {k}")
    (old / "stale.fmu").write_text("of a larger network")
    (old / "mine.txt").write_text("not the command's")
    return old, new


def test_a_failed_move_puts_every_previous_entry_back(tmp_path, monkeypatch):
    old, new = staged_pair(tmp_path)
    before, staged = digest(old), digest(new)
    rename_failing_at(monkeypatch, "c.fmu")
    with pytest.raises(OSError, match="injected"):
        replace_entries(new, old, remove=("stale.fmu",))
    assert digest(old) == before and digest(new) == staged


def test_a_signal_during_the_moves_waits_until_all_are_done(tmp_path, monkeypatch, sigterm_stops):
    old, new = staged_pair(tmp_path)
    real = os.rename

    def rename(src, dst, *a, **k):
        os.kill(os.getpid(), signal.SIGTERM)   # arrives between the moves; held until they are done
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(Terminated):
        replace_entries(new, old, remove=("stale.fmu",))
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]   # no staging or aside folder left
    assert {p.name: p.read_text() for p in old.iterdir()} == {
        "a.fmu": "new 0", "b.fmu": "new 1", "c.fmu": "new 2", "mine.txt": "not the command's"}


@pytest.mark.slow
def test_build_failing_in_the_middle_leaves_the_previous_build(tmp_path, capsys, monkeypatch, built_network,
                                                               paper_design):
    """Found: `build --design d.json --out net` with one observer FMU not writable exited 1 with two
    observers already replaced, the folder a mix of two builds."""
    from masfdi.design.synthesis import save_design
    net = Path(shutil.copytree(built_network("actuator"), tmp_path / "net"))
    design = save_design(paper_design("sensor"), tmp_path / "sensor.json")
    before = digest(tmp_path)
    rename_failing_at(monkeypatch, "agent3_observer.fmu")
    line = failed(capsys, ["build", "--design", design, "--out", net])
    assert "No space left on device (injected)" in line
    assert digest(tmp_path) == before


@pytest.mark.slow
def test_fmu_failing_or_stopped_in_the_middle_leaves_the_previous_fmu(tmp_path, capsys, monkeypatch, built_network,
                                                                       sigterm_stops):
    target = tmp_path / "network.fmu"
    target.write_bytes(b"an FMU of an earlier export")
    before = digest(tmp_path)
    real = os.fsync

    def fsync_failing(fd):
        raise OSError(5, "Input/output error (injected)")
    monkeypatch.setattr(os, "fsync", fsync_failing)
    argv = ["fmu", built_network("actuator"), "--out", target, "--no-thresholds"]
    assert "Input/output error (injected)" in failed(capsys, argv)
    assert digest(tmp_path) == before

    def fsync_signalled(fd):
        os.kill(os.getpid(), signal.SIGTERM)
        real(fd)
    monkeypatch.setattr(os, "fsync", fsync_signalled)
    assert failed(capsys, argv, 128 + signal.SIGTERM).startswith("masfdi: terminated (SIGTERM)")
    assert digest(tmp_path) == before


def fail_replacing(monkeypatch, target: Path, errno: int, message: str) -> None:
    """The final rename onto ``target`` fails as a full disk or a permission would; every other rename works."""
    real = os.replace

    def replace_failing(src, dst, *a, **k):
        if Path(dst) == target:
            raise OSError(errno, message)
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "replace", replace_failing)


@pytest.mark.slow
def test_ssp_failing_in_the_middle_leaves_the_previous_archive(tmp_path, capsys, monkeypatch, paper_design):
    from masfdi.design.synthesis import save_design
    design = save_design(paper_design("actuator"), tmp_path / "d.json")
    target = tmp_path / "network.ssp"
    target.write_bytes(b"an archive of an earlier export")
    before = digest(tmp_path)
    fail_replacing(monkeypatch, target, 28, "No space left on device (injected)")
    argv = ["ssp", "--design", design, "--no-thresholds", "--observers-only", "--out", target]
    assert "No space left on device (injected)" in failed(capsys, argv)
    assert digest(tmp_path) == before


@pytest.mark.slow
def test_linearize_failing_in_the_middle_leaves_the_previous_toml(tmp_path, capsys, monkeypatch, plant_fmu):
    fmu = plant_fmu("VanDerPol2")
    target = tmp_path / "plant.toml"
    target.write_text("# an earlier linearization\n")
    before = digest(tmp_path)
    fail_replacing(monkeypatch, target, 13, "Permission denied (injected)")
    assert "Permission denied (injected)" in failed(capsys, ["linearize", fmu, "--out", target])
    assert digest(tmp_path) == before


def test_a_conformance_kit_is_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    from masfdi.conformance.kit import replace_kit
    out, staging = tmp_path / "kit", tmp_path / ".staging"
    folders = (Path("fmus", "2.0", "cs", "linux64", "masfdi", "0.1.0"), Path("ssp", "masfdi", "0.1.0", "network"))
    for root, text in ((out, "old"), (staging, "new")):
        for rel in folders:
            (root / rel).mkdir(parents=True)
            (root / rel / "ReadMe.txt").write_text(text)
    before = digest(out)
    rename_failing_at(monkeypatch, "network")
    with pytest.raises(OSError, match="injected"):
        replace_kit(staging, out, folders)
    assert digest(out) == before
    monkeypatch.undo()
    replace_kit(staging, out, folders)
    assert [(out / rel / "ReadMe.txt").read_text() for rel in folders] == ["new", "new"]
