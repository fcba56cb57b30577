"""The user guide (docs/, mkdocs.yml) builds with ``mkdocs build --strict``: no warning, no broken
internal link or anchor; the README's own links lead to files and anchors that exist; and the
check itself catches a broken anchor (so a green build means something)."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mkdocs_build(config: Path, site: Path) -> subprocess.CompletedProcess:
    pytest.importorskip("mkdocs", reason="mkdocs is not installed: pip install -e '.[docs]' (or '.[test]')")
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(config),
                           "--site-dir", str(site)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    proc = _mkdocs_build(ROOT / "mkdocs.yml", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "WARNING" not in proc.stderr and "ERROR" not in proc.stderr, proc.stderr
    return out


def _ids(html_file: Path) -> set[str]:
    return set(re.findall(r'\bid="([^"]+)"', html_file.read_text(encoding="utf-8")))


@pytest.mark.slow
def test_the_guide_builds_strictly_and_every_docs_page_is_in_it(site):
    pages = sorted(p.relative_to(ROOT / "docs").with_suffix("") for p in (ROOT / "docs").glob("*.md"))
    for page in pages:
        html = site / ("index.html" if page.name == "index" else f"{page}/index.html")
        assert html.is_file(), f"docs/{page}.md has no page in the site"


def test_readme_links_lead_to_files_and_anchors_that_exist(site):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links, "the README links to nothing"
    for link in links:
        if re.match(r"[a-z]+:", link):
            continue
        target, _, anchor = link.partition("#")
        assert not target.startswith("../") and "shared/" not in target, f"the repository must stand alone: {link}"
        path = (ROOT / target).resolve()
        assert path.exists(), f"README links to {link}, which does not exist"
        if anchor:
            assert path.parent == ROOT / "docs" and path.suffix == ".md", f"anchor into a non-guide file: {link}"
            html = site / ("index.html" if path.stem == "index" else f"{path.stem}/index.html")
            assert anchor in _ids(html), f"README links to {link}: no such anchor in {path.name}"


@pytest.mark.slow
def test_a_broken_anchor_fails_the_strict_build(tmp_path):
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    (tmp_path / "mkdocs.yml").write_text((ROOT / "mkdocs.yml").read_text(encoding="utf-8").replace(
        "tools/docs_hooks.py", str(ROOT / "tools" / "docs_hooks.py")), encoding="utf-8")
    with open(tmp_path / "docs" / "index.md", "a", encoding="utf-8") as fh:
        fh.write("\nSee [nothing](results.md#no-such-section).\n")
    proc = _mkdocs_build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert proc.returncode != 0 and "no-such-section" in proc.stdout + proc.stderr


def test_no_tracked_text_file_holds_a_merge_conflict():
    """A merge left conflict markers in docs/architecture.md once; mkdocs renders them without a warning."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if files.returncode != 0:
        pytest.skip("not a git checkout")
    marker = re.compile(r"^(<{7} |={7}$|>{7} )", re.M)
    hits = []
    for name in files.stdout.split():
        path = ROOT / name
        if path.suffix in {".md", ".py", ".toml", ".c", ".h", ".txt", ".yml", ".cfg", ".ssd", ".xml", ""} and path.is_file():
            try:
                text = path.read_text(encoding="utf-8")
            except (UnicodeDecodeError, OSError):
                continue
            hits += [f"{name}:{text.count(chr(10), 0, m.start()) + 1}" for m in marker.finditer(text)]
    assert not hits, f"merge conflict markers at {', '.join(hits)}"
