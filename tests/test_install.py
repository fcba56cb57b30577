"""The installed package stands alone: one top-level name, found by nothing but the install.

A wheel of the repository goes into a fresh virtual environment (its dependencies are borrowed
from this test's environment through a path file, so nothing is downloaded), and ``masfdi build``
runs there under ``python -m`` from a folder that holds its own ``fmus/``, ``orchestrator/`` and
``build_fmus/``, ``plants/`` packages: the current folder comes first on ``sys.path`` then, so any import of
those generic names would pick up the user's folders instead of masfdi's.
"""
from __future__ import annotations

import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path
import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "masfdi", "fmus", "build_fmus", "orchestrator", "plants")


def _wheel(tmp_path: Path) -> Path:
    src = tmp_path / "src"  # a copy, so the build leaves nothing in the checkout
    src.mkdir()
    for name in SOURCES:
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy)(
            ROOT / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")} if (ROOT / name).is_dir() else {}))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path / "dist"), str(src)], check=True, capture_output=True)
    return next((tmp_path / "dist").glob("masfdi-*.whl"))


@pytest.mark.slow
def test_wheel_installs_one_top_level_package(tmp_path):
    with zipfile.ZipFile(_wheel(tmp_path)) as zf:
        tops = {name.split("/")[0] for name in zf.namelist() if not name.split("/")[0].endswith(".dist-info")}
        names = set(zf.namelist())
    assert tops == {"masfdi"}
    for member in ("masfdi/fmus/masfdi_plant.py", "masfdi/fmus/masfdi_slave.py", "masfdi/build_fmus/builder.py",
                   "masfdi/orchestrator/master.py", "masfdi/plants/check.py", "masfdi/data/paper.toml",
                   "masfdi/network.py"):
        assert member in names


@pytest.mark.slow
def test_build_in_fresh_venv_ignores_users_folders(tmp_path):
    wheel = _wheel(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(purelib),
                    str(wheel)], check=True, capture_output=True)
    # Dependencies from this environment. A directory named in a .pth file is appended to sys.path,
    # but the .pth files inside it (this environment's editable masfdi) are not run.
    (purelib / "borrowed-dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    work = tmp_path / "user"
    for decoy in ("fmus", "orchestrator", "build_fmus", "plants"):
        (work / decoy).mkdir(parents=True)
        (work / decoy / "__init__.py").write_text(f"raise ImportError('the user\\'s own {decoy} was imported')\n")
        (work / decoy / "masfdi_plant.py").write_text("raise ImportError('a user script was imported')\n")
    where = subprocess.run([str(python), "-c", "import masfdi.build_fmus.builder as b, masfdi.orchestrator.master as m;"
                            "print(b.__file__); print(m.__file__); print(b.FMU_SCRIPTS)"],
                           cwd=work, check=True, capture_output=True, text=True).stdout.split()
    assert all(Path(p).is_relative_to(purelib) for p in where), where
    proc = subprocess.run([str(python), "-m", "masfdi", "build", "--out", "net"], cwd=work,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(list((work / "net").glob("agent*_*.fmu"))) == 12
    assert (work / "net" / "network.json").is_file()
