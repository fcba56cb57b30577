"""One error hierarchy: what the CLI maps to which exit code, and errors that cross process boundaries."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from masfdi import errors
from masfdi.cli import main
from package_layout import module_names, package_tree


_WALK = """
import importlib, json, sys
found = {}
for name in sys.argv[1:]:
    module = importlib.import_module(name)
    for attr, obj in vars(module).items():
        if isinstance(obj, type) and issubclass(obj, BaseException) and obj.__module__ == name:
            found[f"{name}.{attr}"] = obj.__name__
print(json.dumps(found))
"""


def exception_classes(tree: Path) -> dict[str, str]:
    """Every exception class defined in a module of the package laid out in ``tree`` (the installed
    layout, mapped folders included), imported in a fresh interpreter that sees that tree alone."""
    names = [n for n in module_names(tree) if not n.startswith("masfdi.fmus.masfdi_")  # run inside FMUs
             and n != "masfdi.__main__"]
    env = dict(os.environ, PYTHONPATH=str(tree))
    done = subprocess.run([sys.executable, "-c", _WALK, *names], cwd=tree, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.slow
def test_every_exception_class_of_the_package_lives_in_errors(tmp_path):
    """Found by walking every module, the mapped folders' too: an exception class defined anywhere but
    errors.py is one the CLI's error mapping and the one hierarchy do not know."""
    found = exception_classes(package_tree(tmp_path))
    assert found, "no exception class found at all: the walk is broken"
    outside = sorted(name for name in found if not name.startswith("masfdi.errors."))
    assert outside == []
    assert sorted(found.values()) == sorted(errors.__all__)


@pytest.mark.slow
def test_the_walk_finds_a_stray_class_in_a_mapped_folder(tmp_path):
    tree = package_tree(tmp_path)
    (tree / "masfdi/orchestrator/stray.py").write_text("class StrayError(RuntimeError):\n    pass\n")
    assert "masfdi.orchestrator.stray.StrayError" in exception_classes(tree)


def test_every_error_is_a_masfdi_error_and_input_errors_are_value_errors():
    for name in errors.__all__:
        if name != "Terminated":  # SIGTERM: an interruption like Ctrl-C, not a failure
            assert issubclass(getattr(errors, name), errors.MasfdiError), name
    assert issubclass(errors.Terminated, KeyboardInterrupt)
    assert issubclass(errors.DescriptionError, ValueError) and issubclass(errors.ExportLibraryError, RuntimeError)
    for cls in (errors.SpecError, errors.DesignFileError, errors.ReportError, errors.BuildError,
                errors.NetworkError, errors.SSPError):
        assert issubclass(cls, errors.InputError) and issubclass(cls, ValueError)
    assert issubclass(errors.LibcosimError, errors.CosimError)
    assert issubclass(errors.CertificationError, errors.DesignError)
    assert not issubclass(errors.CosimError, ValueError)


def test_input_error_names_source_field_problem_and_collects():
    e = errors.SpecError("net.toml", "agents[0].A", "must be square, found 1x2")
    assert (e.source, e.field, e.problem) == ("net.toml", "agents[0].A", "must be square, found 1x2")
    assert str(e) == "net.toml: agents[0].A: must be square, found 1x2"
    many = errors.NetworkError.collected(["n/network.json: step: must be > 0", "n/network.json: components: missing"])
    assert (many.source, many.field, many.problem) == ("n/network.json", "step", "must be > 0")
    assert str(many).splitlines() == many.problems and len(many.problems) == 2
    back = pickle.loads(pickle.dumps(many))
    assert type(back) is errors.NetworkError and back.problems == many.problems


def test_cosim_errors_pickle_whole():
    e = errors.CosimError("agent1_plant", 1.5, "fmi2DoStep", "discard", ["[error] input u[1] is nan"])
    back = pickle.loads(pickle.dumps(e))
    assert (back.instance, back.time, back.status, back.messages, str(back)) == \
        ("agent1_plant", 1.5, "discard", ["[error] input u[1] is nan"], str(e))
    lib = pickle.loads(pickle.dumps(errors.LibcosimError("libcosimpy is not installed")))
    assert isinstance(lib, errors.CosimError) and str(lib) == "libcosimpy is not installed"


@pytest.mark.parametrize("error, code, words", [
    (errors.SSPError.collected(["a.ssp: x: bad", "a.ssp: y: worse"]), 2, ["masfdi: error: a.ssp: x: bad",
                                                                         "masfdi: error: a.ssp: y: worse"]),
    (errors.CosimError("agent2_observer", 3.0, "fmi2DoStep", "discard", ["[error] J_th must be finite"]), 1,
     ["masfdi: co-simulation failed: agent2_observer: fmi2DoStep at t = 3 s returned discard; "
      "it said: [error] J_th must be finite"]),
    (errors.DesignError("no certificate"), 1, ["masfdi: error: no certificate"]),
    (PermissionError(13, "Permission denied", "/root/x"), 1, ["masfdi: error: [Errno 13] Permission denied: '/root/x'"]),
])
def test_cli_maps_errors_to_one_line_each_and_an_exit_code(monkeypatch, capsys, error, code, words):
    import masfdi.cli as cli

    def fail(args):
        raise error
    monkeypatch.setattr(cli, "cmd_design", fail)
    assert main(["design"]) == code
    assert capsys.readouterr().err.splitlines() == words
