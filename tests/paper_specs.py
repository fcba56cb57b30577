"""The paper's network as TOML text, whole and shortened, for tests that need a spec file."""
from __future__ import annotations

from pathlib import Path

PAPER_TOML = Path(__file__).resolve().parents[1] / "masfdi" / "data" / "paper.toml"
PAPER = PAPER_TOML.read_text()


def short_paper() -> str:
    """The paper's network with 10 s runs: every fault on [6, 8) s, a 2 s tail."""
    text = PAPER
    for old, new in (("stop_time = 80.0", "stop_time = 10.0"), ("tail = 5.0 ", "tail = 2.0 "),
                     ("start = 10.0\nstop = 20.0", "start = 6.0\nstop = 8.0"),
                     ("start = 30.0\nstop = 40.0", "start = 6.0\nstop = 8.0"),
                     ("start = 60.0\nstop = 70.0", "start = 6.0\nstop = 8.0")):
        assert old in text, f"paper.toml no longer has {old!r}"
        text = text.replace(old, new)
    return text


def short_toml(path: Path) -> Path:
    """:func:`short_paper` written to ``path``."""
    path.write_text(short_paper())
    return path
