"""The FMUs in a non-Python host: tests/c_host/host.c (plain C99, dlopen + the fmi2 calls) runs the
paper network with Jacobi coupling and must give the fmpy master's J and exit 0.

The host runs in exactly the environment docs/non-python-hosts.md ("What a non-Python host needs") states:
LD_PRELOAD of libpython and PYTHONPATH with numpy, nothing else of Python's.
"""
from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from native_support import need_compiler

import fmpy
from masfdi.network import run_parameters
from masfdi.orchestrator.master import run_network

C_HOST = Path(__file__).resolve().parent / "c_host"
_spec = importlib.util.spec_from_file_location("c_host_plan", C_HOST / "plan.py")
_plan = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_plan)
write_plan = _plan.write_plan

HOST_SOURCE = C_HOST / "host.c"
STOP = 3.0  # 300 steps of the paper network: seconds of wall time
PYTHON_VARIABLES = ("PYTHONPATH", "PYTHONHOME", "PYTHONMALLOC", "PYTHONSTARTUP", "LD_PRELOAD")


def host_environment() -> dict[str, str]:
    """The documented environment: LD_PRELOAD=libpython, PYTHONPATH=the site-packages holding numpy."""
    libpython = Path(sysconfig.get_config_var("LIBDIR") or "") / (sysconfig.get_config_var("INSTSONAME") or "")
    if not libpython.is_file() or libpython.suffix == ".a":
        pytest.skip(f"this Python has no shared libpython ({libpython} is missing): it was built without "
                    f"--enable-shared, and no non-Python host can load pythonfmu FMUs with it")
    env = {k: v for k, v in os.environ.items() if k not in PYTHON_VARIABLES}
    env["LD_PRELOAD"] = str(libpython)
    env["PYTHONPATH"] = str(Path(np.__file__).resolve().parents[1])
    return env


@pytest.fixture(scope="module")
def host(tmp_path_factory) -> Path:
    cc = need_compiler()
    exe = tmp_path_factory.mktemp("c_host") / "host"
    headers = Path(fmpy.__file__).resolve().parent / "c-code"
    done = subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{headers}", str(HOST_SOURCE),
                           "-o", str(exe), "-ldl", "-lm"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return exe


def read_csv(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    data = np.array([[float(x) for x in row] for row in rows[1:]])
    return data[:, 0], {name: data[:, k + 1] for k, name in enumerate(rows[0][1:])}


@pytest.mark.slow
def test_c_host_gives_the_fmpy_masters_J_and_exits_0(host, built_network, paper_design, tmp_path):
    net = built_network("actuator")
    params = run_parameters(paper_design("actuator"), seed=7, thresholds={1: 0.1, 2: 0.11, 3: 0.11, 4: 0.075})
    plan, out = tmp_path / "plan.txt", tmp_path / "J.csv"
    columns = write_plan(net, tmp_path / "fmus", plan, stop_time=STOP, parameters=params)
    done = subprocess.run([str(host), str(plan), str(out)], env=host_environment(), capture_output=True,
                          text=True, timeout=300)
    assert "corrupted" not in done.stderr
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-2000:]}"
    assert done.stderr == ""

    reference = run_network(net, stop_time=STOP, parameters=params)
    time, signals = read_csv(out)
    np.testing.assert_array_equal(time, reference.time)
    assert list(signals) == columns and len(columns) == 16  # J of all four observers (6 + 4 + 4 + 2)
    for name in columns:
        assert np.max(np.abs(signals[name])) > 0, f"{name} is zero: the comparison would say nothing"
        np.testing.assert_allclose(signals[name], reference.signals[name], rtol=0, atol=1e-12, err_msg=name)


def test_c_host_names_the_line_it_cannot_read(host, tmp_path):
    plan = tmp_path / "plan.txt"
    plan.write_text("step 0.01\nstop 1\nconect 0 R 1 -> 1 2\n")
    done = subprocess.run([str(host), str(plan), str(tmp_path / "out.csv")], capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr == f"host: {plan}:3: cannot read 'conect 0 R 1 -> 1 2'\n"
