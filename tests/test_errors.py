"""One error hierarchy: what the CLI maps to which exit code, and errors that cross process boundaries."""
import pickle

import pytest

from masfdi import errors
from masfdi.cli import main


def _package_modules():
    """Every module of the installed package, fmus/, build_fmus/ and orchestrator/ included."""
    import importlib
    import pkgutil

    import masfdi
    for info in pkgutil.walk_packages(masfdi.__path__, "masfdi."):
        if info.name.startswith("masfdi.fmus.masfdi_") or info.name == "masfdi.__main__":  # run, not imported
            continue
        yield importlib.import_module(info.name)


def test_every_exception_class_of_the_package_lives_in_errors():
    """Found by walking every module: an exception class defined anywhere but errors.py is one the CLI's
    error mapping and the one hierarchy do not know."""
    found = {}
    for module in _package_modules():
        for name, obj in vars(module).items():
            if isinstance(obj, type) and issubclass(obj, BaseException) and obj.__module__ == module.__name__:
                found[f"{module.__name__}.{name}"] = obj
    assert found, "no exception class found at all: the walk is broken"
    outside = sorted(name for name in found if not name.startswith("masfdi.errors."))
    assert outside == []
    assert sorted(cls.__name__ for cls in found.values()) == sorted(errors.__all__)


def test_every_error_is_a_masfdi_error_and_input_errors_are_value_errors():
    for name in errors.__all__:
        if name != "Terminated":  # SIGTERM: an interruption like Ctrl-C, not a failure
            assert issubclass(getattr(errors, name), errors.MasfdiError), name
    assert issubclass(errors.Terminated, KeyboardInterrupt)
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
