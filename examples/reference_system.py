"""The system that docs/from-your-system.md walks through ``masfdi augment``, made for you to augment yourself.

    python examples/reference_system.py DIR
    masfdi augment DIR/plants.ssp --out DIR/plants-fdi

It writes ``DIR/plants.ssp``: the paper's four plants as Modelica Reference ``StateSpace`` FMUs (FMI 3.0),
each in a loop with a controller that is a ``StateSpace`` FMU too, wired and bound in an SSP archive written
by hand, not by masfdi; and ``DIR/plants.toml`` beside it, which names the agents' plant components, the
neighbour graph and three actuator faults. ``StateSpace.fmu`` is compiled from the Reference FMUs' sources
vendored in ``tests/reference_fmus/`` (BSD-2-Clause) with a C compiler ($CC, cc or gcc), with the one patch
that lets its structural parameters be bound (``tests/reference_fmus/README.md`` says why). It needs the
source checkout: the archive and the FMU are the tests' own (``tests/user_system.py``).
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "reference_fmus")]

import build as refbuild  # noqa: E402  (tests/reference_fmus/build.py)
import user_system  # noqa: E402

PATCH = "StateSpace-set-structural-parameters.patch"


def write(folder: Path) -> Path:
    """``folder/plants.ssp`` and ``folder/plants.toml``; the archive's path."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="masfdi_refsys_") as tmp:
        fmu = refbuild.build_fmu(ROOT / "tests" / "reference_fmus" / "StateSpace", 3, Path(tmp) / "StateSpace.fmu",
                                 (PATCH,), framework=ROOT / "tests" / "reference_fmus")
        ssp = user_system.write_system(fmu, folder / "plants.ssp")
    (folder / "plants.toml").write_text(user_system.AUGMENT_TOML, encoding="utf-8")
    return ssp


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0].startswith("-"):
        print(__doc__)
        return 0 if argv in (["-h"], ["--help"]) else 2
    if refbuild.compiler() is None:
        print("reference_system.py: no C compiler ($CC, cc or gcc) to build StateSpace.fmu", file=sys.stderr)
        return 1
    ssp = write(Path(argv[0]))
    print(f"wrote {ssp} and {ssp.with_suffix('.toml')}; next: masfdi augment {ssp} --out {ssp.parent / 'plants-fdi'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
