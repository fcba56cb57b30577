"""The default SSP archive in engines that are not masfdi's (docs/fmi-tools.md): Ecos (ecospy, in this
process and its command line) and FMU Manipulation Toolbox's container (masfdi fmu on the archive), each
compared with the masfdi master at every step.

Four simulated seconds: the thresholds, the transient skipped and the first fault episode are moved
into them by parameter bindings, which also shows that each engine applies the archive's bindings."""
from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import numpy as np
import pytest

from masfdi.build_fmus.ssp import PARAMETER_SET, SSD_NAME, export_ssp
from masfdi.orchestrator.master import run_network

STOP, STEP = 4.0, 0.01
STEPS = round(STOP / STEP)
THRESHOLDS = {1: 0.05, 2: 0.05, 3: 0.05, 4: 0.05}
AGENTS = (1, 2, 3, 4)
pytestmark = pytest.mark.slow   # an engine run in a subprocess per test


def _ecos_lib() -> Path:
    """The folder of the tbb libraries ecospy's binaries link against (pip's tbb puts them in the
    environment's lib/)."""
    return Path(sys.prefix) / "lib"


def _ecospy():
    """ecospy, with libtbb loaded first (its library finds it on no search path of its own)."""
    tbb = _ecos_lib() / "libtbb.so.12"
    if not tbb.is_file():
        pytest.skip(f"Ecos needs tbb ({tbb} missing): pip install tbb (in the test extra)")
    ctypes.CDLL(str(tbb), mode=ctypes.RTLD_GLOBAL)
    try:
        import ecospy
    except ImportError as exc:
        pytest.skip(f"ecospy (Ecos) is not installed: pip install ecospy ({exc})")
    return ecospy


@pytest.fixture(scope="module")
def parameters():
    """Bindings that bring a detection into 4 s: agent 1's first fault on [1.5, 3.5) s, no transient skipped
    after 1 s (the FMUs' own start values say t_skip = 5 s and a fault at 10 s)."""
    params = {f"agent{i}_observer": {"t_skip": 1.0} for i in AGENTS}
    params["agent1_stimulus"] = {"fault_start[1]": 1.5, "fault_stop[1]": 3.5}
    return params


@pytest.fixture(scope="module")
def archive(built_network, parameters, tmp_path_factory):
    """The default archive (masfdi ssp / masfdi run writes this form) with the bindings above."""
    return export_ssp(built_network("actuator", THRESHOLDS), tmp_path_factory.mktemp("ecos") / "network.ssp",
                      parameters=parameters, stop=STOP)


@pytest.fixture(scope="module")
def master(built_network, parameters):
    run = run_network(built_network("actuator", THRESHOLDS), stop_time=STOP, parameters=parameters)
    decisions = np.array([run.signals[f"agent{i}_observer.decision"] for i in AGENTS])
    assert len(run.time) == STEPS + 1 and np.any(decisions != 0), "nobody named in 4 s: the comparison proves little"
    return run


def _observer_outputs(run) -> list[str]:
    return [k for k in run.signals if "_observer." in k and k.split(".", 1)[1].split("[")[0] in ("J", "flag", "decision")]


def test_ecos_runs_the_default_archive_as_the_master_does(archive, master):
    ecospy = _ecospy()
    keys = _observer_outputs(master)
    sim = ecospy.EcosSimulation(step_size=STEP, ssp_path=str(archive))
    try:
        # Ecos applies the bindings of the set it is told to only (masfdi names every component's the same)
        assert sim.init(parameter_set=PARAMETER_SET)
        assert sim.get_real("agent1_stimulus::fault_start[1]") == 1.5
        got = {k: np.empty(STEPS + 1) for k in keys}
        for step in range(STEPS + 1):
            if step:
                sim.step()
            for k in keys:
                inst, var = k.split(".", 1)
                read = sim.get_integer if var == "decision" else sim.get_real
                got[k][step] = read(f"{inst}::{var}")
    finally:
        sim.terminate()
    for k in keys:  # every J, flag and decision at every step, bit for bit
        assert np.array_equal(got[k], master.signals[k]), k


def _ecos_command(tmp_path: Path) -> tuple[list[str], dict]:
    """The ecos executable (pip installs it without its executable bit: a copy that has it) and the
    environment a non-Python host of pythonfmu FMUs needs (docs/fmi-tools.md)."""
    ecospy = _ecospy()
    binary = Path(ecospy.__file__).parent / "binaries" / "ecos"
    if not binary.is_file():
        pytest.skip(f"ecospy has no ecos executable for this platform ({binary})")
    exe = tmp_path / "ecos"
    shutil.copyfile(binary, exe)
    exe.chmod(0o755)
    import numpy

    env = dict(os.environ, LD_LIBRARY_PATH=str(_ecos_lib()),
               LD_PRELOAD=os.path.join(sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("INSTSONAME")),
               PYTHONPATH=os.path.dirname(os.path.dirname(numpy.__file__)))
    return [str(exe)], env


def test_ecos_command_line_runs_the_default_archive_and_its_csv_header_splits(archive, master, built_network, tmp_path):
    command, env = _ecos_command(tmp_path)
    run = subprocess.run(command + ["simulate", "--path", str(archive), "--stopTime", str(STOP), "--stepSize", str(STEP),
                                    "--parameterSet", PARAMETER_SET, "--noParallel"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    lines = (tmp_path / "network.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == STEPS + 2 and all(len(line.split(",")) == len(header) for line in lines[1:])
    columns = [h.strip() for h in header]
    # no variable name of a masfdi FMU has a comma (fault_amplitude_e[k], not fault_amplitude[e,k])
    assert "agent1_stimulus::fault_amplitude_1[1][REAL]" in columns
    # Ecos writes 6 significant digits: the decisions, integers, are exact
    for i in AGENTS:
        column = np.array([float(line.split(",")[columns.index(f"agent{i}_observer::decision[INT]")]) for line in lines[1:]])
        assert np.array_equal(column, master.signals[f"agent{i}_observer.decision"]), i

    # the archive with the system's interface: what Ecos 0.7.2 refuses, and why it is not the default
    embedded = export_ssp(built_network("actuator", THRESHOLDS), tmp_path / "embedded.ssp", interface=True)
    assert b'<ssd:Connection startConnector="agent1.d[1]" endElement="agent1_plant"' in \
        zipfile.ZipFile(embedded).read(SSD_NAME)
    refused = subprocess.run(command + ["simulate", "--path", str(embedded), "--stopTime", str(STOP),
                                        "--stepSize", str(STEP), "--noCsv"],
                             cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert refused.returncode == 1 and "No element named" in refused.stdout + refused.stderr


def test_masfdi_fmu_of_the_default_archive_decides_as_the_master(archive, master, tmp_path):
    """FMU Manipulation Toolbox's container built by masfdi fmu from the archive (its bindings inside as
    start values), run by fmpy's simulate_fmu."""
    from fmpy import read_model_description, simulate_fmu

    from masfdi.cli import main

    pytest.importorskip("fmu_manipulation_toolbox", reason="masfdi fmu needs fmu_manipulation_toolbox (the fmu extra)")
    assert main(["fmu", str(archive), "--out", str(tmp_path / "network.fmu")]) == 0
    md = read_model_description(str(tmp_path / "network.fmu"))
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    result = simulate_fmu(str(tmp_path / "network.fmu"), step_size=STEP, output_interval=STEP, stop_time=STOP,
                          output=outputs)
    assert np.array_equal(result["time"], master.time)
    for i in AGENTS:
        assert np.array_equal(result[f"agent{i}.decision"], master.signals[f"agent{i}_observer.decision"]), i
        assert np.array_equal(result[f"agent{i}.neighbor{_first_neighbour(md, i)}.J[1]"],
                              master.signals[f"agent{i}_observer.J[1]"]), i


def _first_neighbour(md, agent: int) -> int:
    names = [v.name for v in md.modelVariables if v.name.startswith(f"agent{agent}.neighbor") and v.name.endswith(".J[1]")]
    return int(names[0].split(".")[1][len("neighbor"):])
