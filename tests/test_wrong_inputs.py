"""Wrong inputs refused through the command line before any work (issue 24): exit 2, one line on
stderr, the output folder as it was. (cosim's own are in test_cosim.py.)"""
import pytest

from masfdi.cli import main
from masfdi.errors import InputError
from masfdi.executor import Executor, check_scheduler


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else None


@pytest.mark.parametrize("address, words", [
    ("notanaddress", "--scheduler: notanaddress: not a Dask scheduler address (missing port number"),
    ("tcp://scheduler:0", "--scheduler: tcp://scheduler:0: not a Dask scheduler address (needs a host and a port"),
    ("http://scheduler:8786", "--scheduler: http://scheduler:8786: not a Dask scheduler address (unknown address "
                              "scheme 'http'"),
])
def test_a_scheduler_address_that_cannot_be_one_is_refused_before_any_work(tmp_path, capsys, address, words):
    for out in (tmp_path / "new", tmp_path / "earlier"):
        if out.name == "earlier":
            (out / "cases").mkdir(parents=True)
            (out / "campaign.json").write_text("{}")
        before = _snapshot(out)
        assert main(["campaign", "--scheduler", address, "--seeds", "1", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
        assert _snapshot(out) == before


def test_the_executor_checks_its_scheduler_too():
    with pytest.raises(InputError, match="not a Dask scheduler address"):
        Executor(scheduler="host-without-port")
    assert check_scheduler("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert check_scheduler(None) is None
