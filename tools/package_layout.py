"""The installed package's layout, mapped folders included, as a tree of files.

pyproject.toml maps fmus/, build_fmus/, orchestrator/ and plants/ into ``masfdi`` (setuptools'
package-dir). Under the editable install ``masfdi.__path__`` is masfdi/ alone, so a walk of it (or
import-linter's graph, which walks the same folder) never sees the mapped folders. ``package_tree``
copies every package's Python files to where the installed package has them.
"""
from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def package_dirs() -> dict[str, Path]:
    """Every package of pyproject.toml's ``packages`` -> the folder it is read from."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    mapped = conf.get("package-dir", {})
    out = {}
    for package in conf["packages"]:
        if package in mapped:
            out[package] = ROOT / mapped[package]
        else:
            parent, _, leaf = package.rpartition(".")
            out[package] = (out[parent] / leaf) if parent else ROOT / package
    return out


def package_tree(dest: Path) -> Path:
    """The package's .py files copied into ``dest`` as the installed layout; returns ``dest``."""
    for package, folder in package_dirs().items():
        target = dest.joinpath(*package.split("."))
        target.mkdir(parents=True, exist_ok=True)
        for source in folder.glob("*.py"):
            shutil.copyfile(source, target / source.name)
    return dest


def module_names(tree: Path, package: str = "masfdi") -> list[str]:
    """Every module of ``package`` under ``tree``, by its dotted name."""
    base = tree / package
    names = []
    for path in sorted(base.rglob("*.py")):
        parts = path.relative_to(tree).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names
