"""mkdocs hooks (mkdocs.yml ``hooks``): the API reference reads the package as installed.

mkdocstrings reads the code statically from the first ``masfdi`` on sys.path. In the repository that
is masfdi/ without the folders pyproject.toml maps into it (build_fmus/, orchestrator/, ...), so the
package's layout is copied to a temporary folder, the Python handler's search path for the build.
"""
from __future__ import annotations

import atexit
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from package_layout import package_tree  # noqa: E402


def on_config(config):
    tree = Path(tempfile.mkdtemp(prefix="masfdi-docs-tree-"))
    atexit.register(shutil.rmtree, tree, True)
    package_tree(tree)
    plugin = config.plugins["mkdocstrings"]
    plugin.config.handlers.setdefault("python", {})["paths"] = [str(tree)]
    # mkdocstrings makes its Python handler in its own on_config, before this hook: make it again with these paths
    plugin._handlers._handlers.pop("python", None)
    return config
