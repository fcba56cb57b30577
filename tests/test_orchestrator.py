"""The fmpy master: wiring, Jacobi semantics against the numpy reference, recording, failures."""
import csv
import json
import os
import shutil
import tempfile

import numpy as np
import pytest

from masfdi.engines.reference import simulate
from masfdi.network import run_parameters
from masfdi.errors import CosimError, NetworkError
from masfdi.orchestrator.instances import Libraries
from masfdi.orchestrator.master import run_network
from masfdi.orchestrator.unpack import unpack_dir


@pytest.mark.slow
def test_master_equals_numpy_reference_of_the_same_sampled_network(built_network, paper_design):
    """Jacobi coupling of the FMUs is the exact sampled-data system the reference computes."""
    design = paper_design("sensor")
    thresholds = {1: 0.1, 2: 0.11, 3: 0.11, 4: 0.075}
    params = run_parameters(design, seed=7, thresholds=thresholds)
    res = run_network(built_network("sensor"), stop_time=22.0, parameters=params)
    ref = simulate(design, thresholds=thresholds, seed=7, stop_time=22.0)
    np.testing.assert_array_equal(res.time, ref.time)
    for name, values in ref.signals.items():
        assert name in res.signals, name
        np.testing.assert_allclose(res.signals[name], values, rtol=0, atol=1e-10, err_msg=name)
    # The fault of agent 1 starts at 10 s: the observers flag it and agree on who it is.
    at_15s = int(np.searchsorted(res.time, 15.0))
    assert [res.signals[f"agent{i}_observer.decision"][at_15s] for i in (1, 2, 3, 4)] == [1, 1, 1, 1]


def test_csv_has_one_column_per_output_and_round_trips(built_network, tmp_path):
    path = tmp_path / "results.csv"
    res = run_network(built_network("actuator"), stop_time=1.0, csv_path=path)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][0] == "time" and rows[0][1:] == list(res.signals)
    assert "agent4_observer.J[2]" in rows[0] and "agent3_plant.x[4]" in rows[0]
    assert len(rows) == len(res.time) + 1 == 101 + 1
    col = rows[0].index("agent2_plant.y[1]")
    assert [float(r[col]) for r in rows[1:]] == res.signals["agent2_plant.y[1]"].tolist()  # repr is exact


@pytest.mark.slow
def test_results_do_not_depend_on_the_order_of_components_or_connections(built_network, tmp_path):
    net = tmp_path / "net"
    shutil.copytree(built_network("actuator"), net)
    original = run_network(net, stop_time=2.0)
    spec = json.loads((net / "network.json").read_text())
    spec["components"].reverse()
    spec["connections"].reverse()
    (net / "network.json").write_text(json.dumps(spec))
    shuffled = run_network(net, stop_time=2.0)
    for name, values in original.signals.items():
        np.testing.assert_array_equal(shuffled.signals[name], values, err_msg=name)


def test_fmus_with_the_same_binary_share_one_loaded_library(tmp_path):
    from fmpy import platform, sharedLibraryExtension

    def unpacked(name, content):
        lib = tmp_path / name / "binaries" / platform / f"{name}{sharedLibraryExtension}"
        lib.parent.mkdir(parents=True)
        lib.write_bytes(content)
        return str(tmp_path / name), str(lib.resolve())

    libraries = Libraries()
    (a, lib_a), (b, _), (c, lib_c) = unpacked("a", b"same"), unpacked("b", b"same"), unpacked("c", b"other")
    assert [libraries.path(d, n) for d, n in ((a, "a"), (b, "b"), (c, "c"))] == [lib_a, lib_a, lib_c]
    first, second = {"fmi2DoStep": "first"}, {"fmi2DoStep": "second"}
    assert libraries.functions(lib_a, first) is first and libraries.functions(lib_a, second) is first
    missing = str((tmp_path / "d" / "binaries" / platform / f"d{sharedLibraryExtension}").resolve())
    assert libraries.path(str(tmp_path / "d"), "d") == missing  # fmpy then says it is missing


def test_fmus_are_unpacked_into_memory_unless_tmpdir_says_otherwise(tmp_path, monkeypatch):
    memory = tmp_path / "shm"
    memory.mkdir()
    dead, alive = memory / "masfdi_run_999999999_x", memory / f"masfdi_run_{os.getpid()}_y"
    dead.mkdir()
    alive.mkdir()
    monkeypatch.delenv("TMPDIR", raising=False)
    made = unpack_dir(1000, memory)
    assert made.parent == memory and made.name.startswith(f"masfdi_run_{os.getpid()}_")
    assert not dead.exists() and alive.exists()  # a killed run's folder goes, a running one's stays
    elsewhere = unpack_dir(10 ** 18, memory)  # no room in memory
    assert elsewhere.parent != memory
    elsewhere.rmdir()
    monkeypatch.setenv("TMPDIR", str(tmp_path / "t"))
    (tmp_path / "t").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", None)  # tempfile reads TMPDIR once and caches it
    assert unpack_dir(1000, memory).parent == tmp_path / "t"


FAILING_SLAVE = """
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status


class MasfdiTestFailing(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.y = 0.0
        self.register_variable(Real("y", causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                    initial=Fmi2Initial.exact, description="time"))

    def do_step(self, current_time, step_size):
        if current_time >= 0.5 - 1e-9:
            self.log("sensor saturated", Fmi2Status.error, "logStatusError")
            return False
        self.y = current_time + step_size
        return True
"""


def test_fmu_failure_names_instance_time_status_and_keeps_results(built_network, tmp_path):
    from pythonfmu.builder import FmuBuilder
    script = tmp_path / "masfdi_test_failing.py"
    script.write_text(FAILING_SLAVE)
    net = tmp_path / "net"
    shutil.copytree(built_network("actuator"), net)
    FmuBuilder.build_FMU(script, dest=net / "failing.fmu")
    spec = json.loads((net / "network.json").read_text())
    spec["components"].append({"name": "watchdog", "fmu": "failing.fmu"})   # a component of no agent
    (net / "network.json").write_text(json.dumps(spec))
    path = tmp_path / "partial.csv"
    with pytest.raises(CosimError) as err:
        run_network(net, stop_time=2.0, csv_path=path)
    e = err.value
    assert (e.instance, e.function, e.status) == ("watchdog", "fmi2DoStep", "discard")
    assert e.time == pytest.approx(0.5)
    assert "sensor saturated" in str(e) and "watchdog" in str(e) and "0.5" in str(e)
    assert e.results is not None and not e.results.complete
    assert e.results.time[-1] == pytest.approx(0.5)  # everything up to the failure is kept ...
    assert len(path.read_text().splitlines()) == len(e.results.time) + 1  # ... in memory and on disk


@pytest.mark.slow
def test_bad_network_inputs(built_network, tmp_path):
    with pytest.raises(NetworkError, match="network.json: \\(file\\): no such file"):
        run_network(tmp_path)
    net = tmp_path / "net"
    shutil.copytree(built_network("actuator"), net)
    with pytest.raises(NetworkError, match="parameters: agent9_plant: no component of that name"):
        run_network(net, stop_time=0.1, parameters={"agent9_plant": {"noise_seed": 1}})
    with pytest.raises(NetworkError, match=r"parameters: agent1_plant\.gain: no such variable"):
        run_network(net, stop_time=0.1, parameters={"agent1_plant": {"gain": 1}})
    # a value the FMI call would wrap (fmi2Integer is 32 bits) or truncate is refused, not passed on
    with pytest.raises(NetworkError, match=r"agent1_plant\.noise_seed: is an Integer \(32-bit\): 4294967297"):
        run_network(net, stop_time=0.1, parameters={"agent1_plant": {"noise_seed": 2 ** 32 + 1}})
    with pytest.raises(NetworkError, match=r"agent1_plant\.noise_seed: is an Integer: 1.5 is not a whole number"):
        run_network(net, stop_time=0.1, parameters={"agent1_plant": {"noise_seed": 1.5}})
    with pytest.raises(NetworkError, match="stop_time: 12.005 s is not a whole number of steps of 0.01 s"):
        run_network(net, stop_time=12.005)
    with pytest.raises(NetworkError, match="step: must be a positive"):
        run_network(net, step=0.0)
    spec = json.loads((net / "network.json").read_text())
    spec["connections"][0]["to"][1] = "nope[1]"
    (net / "network.json").write_text(json.dumps(spec))
    with pytest.raises(NetworkError, match="has no input 'nope\\[1\\]'"):
        run_network(net, stop_time=0.1)


def test_an_unreadable_fmu_is_named_for_its_own_component(built_network, tmp_path):
    net = tmp_path / "net"
    shutil.copytree(built_network("actuator"), net)
    blob = (net / "agent2_observer.fmu").read_bytes()
    (net / "agent2_observer.fmu").write_bytes(blob[: len(blob) // 3])   # truncated
    with pytest.raises(NetworkError) as err:
        run_network(net, stop_time=0.1)
    assert str(err.value).startswith(f"{net / 'agent2_observer.fmu'}: agent2_observer: is not a readable FMU")


def test_a_failure_that_is_not_the_fmus_keeps_its_type_and_cause(built_network):
    """A bug in the loop or a failing progress callback is not an FMU failure: it is not turned into a
    CosimError, and nothing of it is lost."""
    class Boom(RuntimeError):
        pass

    def progress(t, stop):
        raise Boom(f"progress callback failed at {t:g}")

    with pytest.raises(Boom, match="progress callback failed"):
        run_network(built_network("actuator"), stop_time=1.0, progress=progress)


def test_cosim_error_survives_the_trip_back_from_a_worker_process():
    import pickle
    e = CosimError("agent1_plant", 1.5, "fmi2DoStep", "discard", ["[error] input u[1] is nan"])
    back = pickle.loads(pickle.dumps(e))
    assert (back.instance, back.time, back.status, str(back)) == ("agent1_plant", 1.5, "discard", str(e))


def test_ctrl_c_stops_between_steps_and_keeps_the_results(built_network, tmp_path):
    import os
    import signal

    def press_ctrl_c(t, stop):
        if t >= 1.0:
            os.kill(os.getpid(), signal.SIGINT)

    # A suite started in the background has SIGINT ignored, which the master leaves ignored (as nohup's
    # SIGHUP): Python's own handler here, as in an interactive session.
    outside = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        path = tmp_path / "cut.csv"
        res = run_network(built_network("actuator"), stop_time=5.0, csv_path=path, progress=press_ctrl_c)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, outside)
    assert not res.complete and "interrupted" in res.error
    assert 1.0 <= res.time[-1] < 1.2
    times = [float(line.split(",")[0]) for line in path.read_text().splitlines()[1:]]
    assert times == res.time.tolist()  # every recorded row once, none lost


def test_an_fmus_own_words_reach_the_error_of_the_instance_that_failed(built_network):
    # fmpy's logger proxy is one per process: messages must still go to the instance that logged them,
    # here the first of twelve instances, not the last one created.
    with pytest.raises(CosimError) as err:
        run_network(built_network("actuator"), stop_time=0.1,
                    parameters={"agent1_plant": {"noise_correlation_time": 0.015}})  # not a whole number of steps
    e = err.value
    assert e.instance == "agent1_plant" and e.function == "fmi2DoStep" and e.time == 0.0
    assert any("agent1_plant" in m and "whole multiple" in m.lower() for m in e.messages), e.messages
    assert "it said:" in str(e)



def test_a_binary_that_is_missing_or_does_not_load_is_the_inputs_problem(tmp_path):
    """Told apart by loading it, before fmpy, whose bare Exception says so only in its words."""
    from masfdi.errors import NetworkError
    from masfdi.orchestrator.instances import loads
    fmu = tmp_path / "agent1_plant.fmu"
    with pytest.raises(NetworkError, match=r"agent1_plant: cannot be loaded: it has no binary for this platform"):
        loads(str(tmp_path / "missing.so"), fmu, "agent1_plant")
    garbage = tmp_path / "garbage.so"
    garbage.write_bytes(b"\x7fELF not really" * 64)
    with pytest.raises(NetworkError) as info:
        loads(str(garbage), fmu, "agent1_plant")
    assert str(info.value).startswith(f"{fmu}: agent1_plant: cannot be loaded: ") and "\n" not in str(info.value)
