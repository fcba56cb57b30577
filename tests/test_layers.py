"""The layering of docs/architecture.md, checked by import-linter over the installed layout
(the mapped folders included), and that the check can fail."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from package_layout import ROOT, module_names, package_dirs, package_tree

LINT = Path(sys.executable).with_name("lint-imports")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    # a test dependency, not an optional tool: without it the layering would go unchecked
    assert LINT.exists(), "import-linter is not installed: pip install -e '.[test]'"
    # import-linter puts its working folder first on sys.path: the tree, not the repository's masfdi/
    return subprocess.run([str(LINT), str(ROOT / "pyproject.toml")], cwd=tree, capture_output=True, text=True,
                          timeout=120)


def test_every_mapped_folder_is_in_the_tree(tmp_path):
    tree = package_tree(tmp_path)
    names = set(module_names(tree))
    for package in package_dirs():
        assert package in names, package
    assert {"masfdi.orchestrator.master", "masfdi.build_fmus.builder", "masfdi.plants.check",
            "masfdi.fmus.masfdi_slave", "masfdi.design.synthesis", "masfdi.engines.registry"} <= names


def test_the_layers_import_only_downward(tmp_path):
    result = _lint(package_tree(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "4 kept, 0 broken" in result.stdout


@pytest.mark.parametrize("module,line,broken", [
    # the math core reaching up to the co-simulation, through a mapped folder
    ("masfdi/model/relative.py", "from masfdi.orchestrator import master", "layers import only downward"),
    # two modules of one package importing each other
    ("masfdi/campaign/cases.py", "from masfdi.campaign import stats", "import cycle"),
    ("masfdi/design/norms.py", "import fmpy", "knows nothing of FMI"),
])
def test_a_planted_violation_is_caught(tmp_path, module, line, broken):
    tree = package_tree(tmp_path)
    target = tree / module
    target.write_text(target.read_text(encoding="utf-8") + f"\n{line}  # planted\n", encoding="utf-8")
    if "cycle" in broken:  # stats already imports cases
        assert "from masfdi.campaign.cases import" in (tree / "masfdi/campaign/stats.py").read_text()
    result = _lint(tree)
    assert result.returncode != 0
    assert "BROKEN" in result.stdout and broken in result.stdout, result.stdout
