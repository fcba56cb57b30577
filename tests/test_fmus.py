"""Conformance of the FMUs written by build_fmus.builder (issue 3).

* fmpy's validator finds no problem in any FMU; each runs under fmpy.simulate_fmu with its default experiment;
* plant outputs equal an independent numpy/scipy computation (scipy.linalg.expm, the contract's noise) to 1e-12;
* observer residuals, evaluations, flags and estimates equal the same computation fed the same measurements;
* NaN/inf inputs, bad step sizes and calls out of order give an error status plus a logged message, not a crash;
* instances of different agents (and of the same FMU) run side by side; reset restarts an instance.

The error status is fmi2Discard: under pythonfmu 0.7 a slave can only return True (fmi2OK), False (fmi2Discard)
or raise (fmi2Fatal), so the FMUs return False and log the reason with status fmi2Error.
"""
from __future__ import annotations

import math
from ctypes import byref
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import fmpy  # noqa: E402
from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi1 import FMICallException, calloc, free  # noqa: E402
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,  # noqa: E402
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.validation import validate_fmu  # noqa: E402

SCENARIOS = ("actuator", "sensor")
DISCARD, ERROR = 2, 3


# --------------------------------------------------------------------------- a low-level fmpy driver

class Slave:
    """One FMU instance driven through fmpy's FMU2Slave, with the FMI logger captured in ``messages``."""

    def __init__(self, fmu: Path, unzip_root: Path, name: str | None = None, logging: bool = True):
        self.md = read_model_description(str(fmu))
        target = unzip_root / f"{fmu.stem}_{name or 'x'}"
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        self.messages: list[tuple[int, str, str]] = []

        def log(env, instance, status, category, message):
            self.messages.append((status, (category or b"").decode(), (message or b"").decode()))

        self._cb = fmi2CallbackFunctions()
        self._cb.logger = fmi2CallbackLoggerTYPE(log)
        self._cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._log = log
        from fmpy.logging import addLoggerProxy
        addLoggerProxy(byref(self._cb))
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=extract(str(fmu), unzipdir=str(target)),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name or fmu.stem)
        self.fmu.instantiate(callbacks=self._cb, loggingOn=logging)

    def init(self, start: float = 0.0, **values):
        self.fmu.setupExperiment(startTime=start)
        self.fmu.enterInitializationMode()
        self.set(values)
        self.fmu.exitInitializationMode()
        return self

    def set(self, values: dict):
        for name, v in values.items():
            kind = self.types[name]
            if kind == "Real":
                self.fmu.setReal([self.vr[name]], [float(v)])
            elif kind == "Integer":
                self.fmu.setInteger([self.vr[name]], [int(v)])
            else:
                self.fmu.setBoolean([self.vr[name]], [bool(v)])

    def set_vector(self, prefix: str, values):
        self.fmu.setReal([self.vr[f"{prefix}[{k + 1}]"] for k in range(len(values))], [float(v) for v in values])

    def get_vector(self, prefix: str, size: int) -> np.ndarray:
        return np.array(self.fmu.getReal([self.vr[f"{prefix}[{k + 1}]"] for k in range(size)]))

    def size(self, prefix: str) -> int:
        return sum(1 for n in self.vr if n.startswith(prefix + "["))

    def errors(self) -> list[str]:
        return [m for s, _, m in self.messages if s >= ERROR]

    def close(self):
        try:
            self.fmu.terminate()
        except FMICallException:
            pass
        self.fmu.freeInstance()


@pytest.fixture()
def open_slave(tmp_path):
    opened = []

    def open_(fmu, name=None, logging=True):
        s = Slave(Path(fmu), tmp_path, name, logging)
        opened.append(s)
        return s

    yield open_
    for s in reversed(opened):
        s.close()


def expect_error(slave: Slave, call, *words):
    """``call()`` must fail with an error status (not fatal) and a logged message containing ``words``."""
    with pytest.raises(FMICallException) as info:
        call()
    assert info.value.status in (DISCARD, ERROR), f"status {info.value.status}, expected discard/error"
    text = " ".join(slave.errors()).lower()
    for w in words:
        assert w.lower() in text, f"{w!r} not in the logged messages {slave.errors()}"


# --------------------------------------------------------------------------- independent references

def zoh_scipy(A, B, h):
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * h)
    return E[:n, :n], E[:n, n:]


def noise_samples(power, t_c, seed, agent, nd, count):
    """Samples n = 0..count-1 of the contract's band-limited noise."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, agent])))
    return [math.sqrt(power / t_c) * rng.standard_normal(nd) for _ in range(count)]


def windowed_rms(rs: np.ndarray, W: int) -> np.ndarray:
    """J_k = sqrt(sum_{l=k-W+1..k} r_l^2 / W), with r_l = 0 for l < 0."""
    sq = np.vstack([np.zeros((W, rs.shape[1])), rs ** 2])
    c = np.cumsum(sq, axis=0)
    return np.sqrt((c[W:] - c[:-W]) / W)


# --------------------------------------------------------------------------- validation and default runs

@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_fmu_validates(built_network, scenario):
    fmus = sorted(built_network(scenario).glob("*.fmu"))
    assert len(fmus) == 12
    problems = {f.name: validate_fmu(str(f)) for f in fmus}
    assert all(not p for p in problems.values()), problems


def test_every_variable_is_described_and_times_have_units(built_network):
    for f in built_network("actuator").glob("*.fmu"):
        md = read_model_description(str(f))
        assert md.guid and md.defaultExperiment is not None
        for v in md.modelVariables:
            assert v.description, (f.name, v.name)
            base = v.name.split("[")[0]
            if base in ("fault_start", "fault_stop", "noise_correlation_time", "window", "t_skip", "confirm_time"):
                assert v.unit == "s", (f.name, v.name)
        assert md.unitDefinitions or not any(v.unit for v in md.modelVariables)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_fmu_runs_its_default_experiment(built_network, scenario):
    for f in sorted(built_network(scenario).glob("*.fmu")):
        md = read_model_description(str(f))
        ex = md.defaultExperiment
        assert float(ex.stopTime) == 80.0 and float(ex.stepSize) == 0.01   # the network's experiment
        # fmpy coarsens the communication step beyond 1000 output points unless told the interval
        result = fmpy.simulate_fmu(str(f), output_interval=float(ex.stepSize))
        steps = int(round((float(ex.stopTime) - float(ex.startTime)) / float(ex.stepSize)))
        assert len(result) == steps + 1, f.name
        assert result["time"][-1] == pytest.approx(float(ex.stopTime)), f.name
        for name in result.dtype.names:
            assert np.all(np.isfinite(result[name])), (f.name, name)


# --------------------------------------------------------------------------- plant against numpy

@pytest.mark.parametrize("scenario", SCENARIOS)
def test_plant_matches_numpy(built_network, paper_design, open_slave, scenario):
    spec = paper_design(scenario).spec
    h, power, t_c, seed = spec.simulation.step, spec.disturbance.power, spec.disturbance.correlation_time, 7
    steps, per = 250, int(round(t_c / h))
    rng = np.random.default_rng(3)
    for a in spec.agents:
        p = open_slave(built_network(scenario) / f"agent{a.id}_plant.fmu")
        u = rng.normal(size=(steps + 1, a.nu))
        f = (rng.random((steps + 1, a.nf)) < 0.3) * rng.normal(size=(steps + 1, a.nf))
        p.fmu.setupExperiment(startTime=0.0)
        p.fmu.enterInitializationMode()
        p.set({"noise_seed": seed})
        p.set_vector("u", u[0])
        p.set_vector("f", f[0])
        p.fmu.exitInitializationMode()
        Phi, Gam = zoh_scipy(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
        d = noise_samples(power, t_c, seed, a.id, a.nd, steps // per + 2)
        x = a.x0.copy()
        y = a.C @ x + a.Df @ f[0] + a.Dd @ d[0]
        np.testing.assert_allclose(p.get_vector("y", a.ny), y, rtol=0, atol=1e-12)
        for k in range(steps):
            p.set_vector("u", u[k])
            p.set_vector("f", f[k])
            p.fmu.doStep(k * h, h)
            dk = d[k // per]
            x = Phi @ x + Gam @ np.concatenate([u[k], f[k], dk])
            y = a.C @ x + a.Df @ f[k] + a.Dd @ dk
            np.testing.assert_allclose(p.get_vector("x", a.n), x, rtol=0, atol=1e-12)
            np.testing.assert_allclose(p.get_vector("y", a.ny), y, rtol=0, atol=1e-12)


def test_plant_with_external_disturbance(built_network, paper_design, open_slave):
    spec = paper_design("actuator").spec
    a, h, steps = spec.agent(3), spec.simulation.step, 100
    rng = np.random.default_rng(5)
    d = rng.normal(size=(steps + 1, a.nd))
    p = open_slave(built_network("actuator") / "agent3_plant.fmu")
    p.fmu.setupExperiment(startTime=0.0)
    p.fmu.enterInitializationMode()
    p.set({"internal_noise": False, **{f"x0[{k + 1}]": v for k, v in enumerate([1.0, -1.0, 0.5, 0.0])}})
    p.set_vector("d", d[0])
    p.fmu.exitInitializationMode()
    x = np.array([1.0, -1.0, 0.5, 0.0])
    np.testing.assert_allclose(p.get_vector("y", a.ny), a.C @ x + a.Dd @ d[0], rtol=0, atol=1e-12)
    for hh in (h, 2 * h):  # without internal noise a different (constant) step is fine too
        Phi, Gam = zoh_scipy(a.A, np.hstack([a.B, a.Bf, a.Bd]), hh)
        if hh != h:
            p.fmu.reset()
            p.fmu.setupExperiment(startTime=0.0)
            p.fmu.enterInitializationMode()
            p.set({"internal_noise": False})
            p.fmu.exitInitializationMode()
            x = a.x0.copy()
        for k in range(steps):
            p.set_vector("d", d[k])
            p.fmu.doStep(k * hh, hh)
            x = Phi @ x + Gam @ np.concatenate([np.zeros(a.nu), np.zeros(a.nf), d[k]])
            np.testing.assert_allclose(p.get_vector("y", a.ny), a.C @ x + a.Dd @ d[k], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- observer against numpy

def observer_inputs(model, members_of, ny, steps, rng):
    """Measurements y_j (smooth plus noise), inputs u_j and neighbour flags for one observer."""
    t = np.arange(steps)[:, None] * 0.01
    y = {j: np.sin(t * (1 + j) + np.arange(ny)) * 0.3 + 0.01 * rng.normal(size=(steps, ny)) for j in model.members}
    u = {j: np.cos(t * j) * np.ones((steps, s)) for j, s in zip(model.members, model.input_sizes)}
    flags = {j: (rng.random((steps, (len(members_of[j]) - 1) * ny)) < 0.2).astype(float) for j in model.neighbors}
    return y, u, flags


def drive_observer(obs: Slave, model, y, u, flags, steps, h):
    out = {"r": [], "J": [], "flag": [], "xhat": [], "decision": []}
    for k in range(steps):
        for j in model.members:
            obs.set_vector(f"y{j}", y[j][k])
            obs.set_vector(f"u{j}", u[j][k])
        for j in model.neighbors:
            obs.set_vector(f"flags{j}", flags[j][k])
        obs.fmu.doStep(k * h, h)
        for key, size in (("r", model.nz), ("J", model.nz), ("flag", model.nz), ("xhat", model.n)):
            out[key].append(obs.get_vector(key, size))
        out["decision"].append(obs.fmu.getInteger([obs.vr["decision"]])[0])
    return {k: np.array(v) for k, v in out.items()}


def reference_observer(ad, y, u, h, steps, J_th, t_skip, window):
    m = ad.model
    Phi, Gam = zoh_scipy(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
    xhat = np.zeros(m.n)
    rs, xs = [], []
    for k in range(steps):
        z = np.concatenate([y[m.agent][k] - y[j][k] for j in m.neighbors])
        rs.append(z - m.C @ xhat)
        xhat = Phi @ xhat + Gam @ np.concatenate([np.concatenate([u[j][k] for j in m.members]), z])
        xs.append(xhat)
    rs = np.array(rs)
    J = windowed_rms(rs, int(round(window / h)))
    t = np.arange(steps) * h
    flag = ((J > J_th) & (t[:, None] >= t_skip)).astype(float)
    return {"r": rs, "J": J, "flag": flag, "xhat": np.array(xs)}


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_observer_matches_numpy(built_network, paper_design, open_slave, scenario):
    design = paper_design(scenario)
    spec = design.spec
    h, steps, J_th, t_skip, window = spec.simulation.step, 300, 0.25, 0.5, 0.4
    members_of = {ad.model.agent: ad.model.members for ad in design.agents}
    rng = np.random.default_rng(11)
    for ad in design.agents:
        m = ad.model
        obs = open_slave(built_network(scenario) / f"agent{m.agent}_observer.fmu")
        obs.init(J_th=J_th, t_skip=t_skip, window=window)
        y, u, flags = observer_inputs(m, members_of, m.ny, steps, rng)
        got = drive_observer(obs, m, y, u, flags, steps, h)
        want = reference_observer(ad, y, u, h, steps, J_th, t_skip, window)
        for key in ("r", "J", "xhat"):
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-12, err_msg=f"agent {m.agent} {key}")
        np.testing.assert_array_equal(got["flag"], want["flag"])
        assert want["flag"].any() and not want["flag"].all(), "the test should exercise both flag values"
        assert set(got["decision"]) <= {0, *m.members}


def test_two_observers_of_different_agents_side_by_side(built_network, paper_design, open_slave):
    """agent1 (11 states, 3 neighbours) and agent4 (5 states, 1 neighbour) in one process, interleaved,
    plus a second instance of agent1's observer with another threshold."""
    design = paper_design("actuator")
    h, steps, window = design.spec.simulation.step, 200, 1.0
    net = built_network("actuator")
    members_of = {ad.model.agent: ad.model.members for ad in design.agents}
    rng = np.random.default_rng(2)
    runs = []
    for agent, J_th, name in ((1, 0.2, "o1"), (4, 0.2, "o4"), (1, 0.4, "o1b")):
        ad = design.agent(agent)
        obs = open_slave(net / f"agent{agent}_observer.fmu", name=name).init(J_th=J_th, t_skip=0.0)
        assert obs.size("xhat") == ad.model.n
        runs.append((obs, ad, J_th, observer_inputs(ad.model, members_of, ad.model.ny, steps, rng)))
    got = {id(o): {"r": [], "flag": []} for o, *_ in runs}
    for k in range(steps):  # interleave the instances step by step
        for obs, ad, _, (y, u, flags) in runs:
            m = ad.model
            for j in m.members:
                obs.set_vector(f"y{j}", y[j][k])
                obs.set_vector(f"u{j}", u[j][k])
            for j in m.neighbors:
                obs.set_vector(f"flags{j}", flags[j][k])
            obs.fmu.doStep(k * h, h)
            got[id(obs)]["r"].append(obs.get_vector("r", m.nz))
            got[id(obs)]["flag"].append(obs.get_vector("flag", m.nz))
    for obs, ad, J_th, (y, u, _) in runs:
        want = reference_observer(ad, y, u, h, steps, J_th, 0.0, window)
        np.testing.assert_allclose(np.array(got[id(obs)]["r"]), want["r"], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.array(got[id(obs)]["flag"]), want["flag"])


def test_batched_gets_and_sets_equal_one_variable_at_a_time(built_network, paper_design, open_slave):
    """A slave serves a request of many inputs or outputs (what a master sends every step) from slices of
    its arrays; in any order, with repeats, or mixed with parameters (pythonfmu's own path) the values are
    the ones a call per variable gives, bit for bit."""
    h = paper_design("actuator").spec.simulation.step
    net = built_network("actuator")
    a = open_slave(net / "agent1_observer.fmu", name="batched").init(J_th=0.2, t_skip=0.0)
    b = open_slave(net / "agent1_observer.fmu", name="single").init(J_th=0.2, t_skip=0.0)
    inputs = [v.name for v in a.md.modelVariables if v.causality == "input"]
    outputs = [v.name for v in a.md.modelVariables if v.causality == "output" and v.type == "Real"]
    parameters = [v.name for v in a.md.modelVariables if v.causality == "parameter" and v.type == "Real"]
    rng = np.random.default_rng(5)
    fired = 0
    for k in range(60):
        values = rng.standard_normal(len(inputs))  # neighbours' flags above 0.5 too: the isolation logic runs
        order = rng.permutation(len(inputs))
        a.fmu.setReal([a.vr[inputs[i]] for i in order], [float(values[i]) for i in order])
        for name, v in zip(inputs, values):
            b.fmu.setReal([b.vr[name]], [float(v)])
        a.fmu.doStep(k * h, h)
        b.fmu.doStep(k * h, h)
        for ask in ([outputs[i] for i in rng.permutation(len(outputs))] + outputs[:3],
                    outputs[::-1] + parameters, inputs):
            assert a.fmu.getReal([a.vr[n] for n in ask]) == [b.fmu.getReal([b.vr[n]])[0] for n in ask]
        assert a.fmu.getInteger([a.vr["decision"]]) == b.fmu.getInteger([b.vr["decision"]])
        fired += sum(a.get_vector("flag", a.size("flag")))
    assert fired > 0, "the test should exercise the flags"
    assert a.errors() == [] and b.errors() == []
    # a request with a variable of another type goes to pythonfmu's path, which names the problem (in the
    # record of the slave opened last: fmpy has one logger proxy per process)
    assert all(math.isnan(v) for v in a.fmu.getReal([a.vr["r[1]"], a.vr["decision"]]))
    assert "batched: fmi2GetReal: TypeError" in " ".join(b.errors())


# --------------------------------------------------------------------------- stimulus

def test_stimulus_outputs_steps_and_fault_pulses(built_network, paper_design, open_slave):
    spec = paper_design("actuator").spec
    h = spec.simulation.step
    s = open_slave(built_network("actuator") / "agent4_stimulus.fmu").init()
    a = spec.agent(4)
    (fault,) = [f for f in spec.faults if f.agent == 4]
    assert list(s.get_vector("f", a.nf)) == [0.0]
    for k in range(int(round(45.0 / h))):
        s.fmu.doStep(k * h, h)
        t = (k + 1) * h
        want = fault.vector(a.nf) if fault.start <= t < fault.stop else np.zeros(a.nf)
        assert np.array_equal(s.get_vector("f", a.nf), want), t
        assert np.array_equal(s.get_vector("u", a.nu), a.u)


# --------------------------------------------------------------------------- bad input, bad calls, reset

def test_nan_input_gives_error_not_crash(built_network, open_slave):
    net = built_network("actuator")
    p = open_slave(net / "agent1_plant.fmu").init()
    p.fmu.doStep(0.0, 0.01)
    p.set({"u[1]": float("nan")})
    expect_error(p, lambda: p.fmu.doStep(0.01, 0.01), "u[1]", "nan")
    # the instance stays in error until reset, and says so
    expect_error(p, lambda: p.fmu.doStep(0.01, 0.01), "error state")
    p.fmu.reset()
    p.init()
    p.fmu.doStep(0.0, 0.01)

    o = open_slave(net / "agent2_observer.fmu").init()
    o.set({"y3[2]": float("inf")})
    expect_error(o, lambda: o.fmu.doStep(0.0, 0.01), "y3[2]", "inf")
    o2 = open_slave(net / "agent2_observer.fmu", name="flags").init()
    o2.set({"flags1[1]": float("nan")})
    expect_error(o2, lambda: o2.fmu.doStep(0.0, 0.01), "flags1[1]")


def expect_refused_call(slave: Slave, call, category, *words):
    """``call()`` itself returns fmi2Error (not OK, not fatal), and the message logged during that very
    call has ``category`` and names ``words`` (the variable and the value): a host that checks each call
    knows which one was wrong."""
    before = len(slave.messages)
    with pytest.raises(FMICallException) as info:
        call()
    assert info.value.status == ERROR, f"status {info.value.status}, expected fmi2Error"
    said = [(s, c, m) for s, c, m in slave.messages[before:] if s == ERROR]
    assert said, "nothing logged at the refused call"
    assert any(c == category and all(w in m for w in words) for _, c, m in said), said


def initialising(slave: Slave) -> Slave:
    slave.fmu.setupExperiment(startTime=0.0)
    slave.fmu.enterInitializationMode()
    return slave


def test_a_nan_parameter_is_refused_at_its_own_set(built_network, open_slave):
    net = built_network("actuator")
    p = initialising(open_slave(net / "agent2_plant.fmu"))
    expect_refused_call(p, lambda: p.set({"x0[1]": float("nan")}), "logStatusError", "x0[1] = nan refused")
    o = initialising(open_slave(net / "agent2_observer.fmu"))
    expect_refused_call(o, lambda: o.set({"J_th": float("nan")}), "logStatusError", "J_th = nan refused")
    s = initialising(open_slave(net / "agent1_stimulus.fmu"))
    expect_refused_call(s, lambda: s.set({"fault_start[1]": float("inf")}), "logStatusError",
                        "fault_start[1] = inf refused")
    # the value was not taken, and the instance stays in error until reset
    s.fmu.exitInitializationMode()
    expect_error(s, lambda: s.fmu.doStep(0.0, 0.01), "error state")
    # a finite value is taken, with fmi2OK
    o2 = initialising(open_slave(net / "agent2_observer.fmu", name="ok"))
    o2.set({"J_th": 0.25})
    assert o2.fmu.getReal([o2.vr["J_th"]]) == [0.25] and not o2.errors()
    # (opened last: fmpy's logger proxy, one per process, goes to the instance opened last)
    p2 = initialising(open_slave(net / "agent2_plant.fmu", name="seed"))   # below the declared min="0"
    assert {v.name: v.min for v in p2.md.modelVariables}["noise_seed"] == "0"
    expect_refused_call(p2, lambda: p2.set({"noise_seed": -1}), "logStatusError", "noise_seed = -1 refused: below")


def test_fmu_state_is_refused_as_declared(built_network, open_slave):
    """canGetAndSetFMUstate is false: fmi2GetFMUstate (and the other state functions) return fmi2Error
    with the reason logged, as pythonfmu's own wrapper did not (fmi2OK and a copy of the variables)."""
    from ctypes import c_size_t, c_void_p
    net = built_network("actuator")
    for role in ("stimulus", "plant", "observer"):
        s = open_slave(net / f"agent1_{role}.fmu").init()
        flags = s.md.coSimulation
        assert not flags.canGetAndSetFMUstate and not flags.canSerializeFMUstate
        state = c_void_p()
        expect_refused_call(s, lambda: s.fmu.fmi2GetFMUstate(s.fmu.component, byref(state)), "logStatusError",
                            "fmi2GetFMUstate is not supported", "canGetAndSetFMUstate=false")
        expect_refused_call(s, lambda: s.fmu.fmi2SetFMUstate(s.fmu.component, state), "logStatusError",
                            "fmi2SetFMUstate is not supported")
        size = c_size_t()
        expect_refused_call(s, lambda: s.fmu.fmi2SerializedFMUstateSize(s.fmu.component, state, byref(size)),
                            "logStatusError", "fmi2SerializedFMUstateSize is not supported")
        s.fmu.doStep(0.0, 0.01)  # refusing a state call is no failure of the model: it still steps


@pytest.mark.parametrize("h", [0.0, -0.01, float("nan")])
def test_non_positive_step_size_gives_error(built_network, open_slave, h):
    for role in ("stimulus", "plant", "observer"):
        s = open_slave(built_network("actuator") / f"agent1_{role}.fmu").init()
        expect_error(s, lambda: s.fmu.doStep(0.0, h), "step size")


def test_inconsistent_step_size_gives_error(built_network, open_slave):
    net = built_network("actuator")
    p = open_slave(net / "agent1_plant.fmu").init()
    expect_error(p, lambda: p.fmu.doStep(0.0, 0.03), "noise_correlation_time", "multiple")
    p2 = open_slave(net / "agent1_plant.fmu", name="changing").init()
    p2.fmu.doStep(0.0, 0.01)
    expect_error(p2, lambda: p2.fmu.doStep(0.01, 0.02), "step size changed")
    o = open_slave(net / "agent1_observer.fmu").init()
    o.fmu.doStep(0.0, 0.01)
    expect_error(o, lambda: o.fmu.doStep(0.01, 0.005), "constant")
    o2 = open_slave(net / "agent1_observer.fmu", name="window").init(window=0.001)
    expect_error(o2, lambda: o2.fmu.doStep(0.0, 0.01), "window")
    o3 = open_slave(net / "agent1_observer.fmu", name="confirm").init(confirm_time=0.015)
    expect_error(o3, lambda: o3.fmu.doStep(0.0, 0.01), "confirm_time")
    o4 = initialising(open_slave(net / "agent1_observer.fmu", name="budget"))   # below its declared min="0"
    expect_refused_call(o4, lambda: o4.set({"max_mismatched_blocks": -1}), "logStatusError",
                        "max_mismatched_blocks = -1 refused: below its minimum 0")
    o6 = open_slave(net / "agent1_observer.fmu", name="rule").init(decision_rule=2)  # no such decision function
    expect_error(o6, lambda: o6.fmu.doStep(0.0, 0.01), "decision_rule must be one of 0..1, got 2")
    o5 = open_slave(net / "agent1_observer.fmu", name="negative").init()   # J >= 0: every step would flag
    expect_refused_call(o5, lambda: o5.set({"J_th": -1.0}), "logStatusError", "J_th = -1.0 refused: below its minimum 0")


def test_calls_out_of_order_give_error(built_network, open_slave):
    net = built_network("actuator")
    for role in ("stimulus", "plant", "observer"):
        s = open_slave(net / f"agent3_{role}.fmu")
        expect_error(s, lambda: s.fmu.doStep(0.0, 0.01), "before exitInitializationMode")
    # a step that does not start where the last one ended
    p = open_slave(net / "agent3_plant.fmu", name="gap").init()
    p.fmu.doStep(0.0, 0.01)
    expect_error(p, lambda: p.fmu.doStep(0.05, 0.01), "expected t")
    s = open_slave(net / "agent3_stimulus.fmu", name="gap").init()
    s.fmu.doStep(0.0, 0.01)
    expect_error(s, lambda: s.fmu.doStep(0.0, 0.01), "previous step ended")
    # a fixed parameter changed while running
    o = open_slave(net / "agent3_observer.fmu", name="fixed").init()
    expect_refused_call(o, lambda: o.set({"window": 2.0}), "logStatusError", "fixed parameter window")
    expect_error(o, lambda: o.fmu.doStep(0.0, 0.01), "fixed parameter window")
    # J_th is tunable: changing it while running is fine
    o2 = open_slave(net / "agent3_observer.fmu", name="tunable").init()
    o2.set({"J_th": 0.5})
    o2.fmu.doStep(0.0, 0.01)
    assert not o2.errors()


def test_messages_need_logging_on(built_network, open_slave):
    """pythonfmu forwards slave messages only with loggingOn (or fmi2SetDebugLogging); the status still says it."""
    p = open_slave(built_network("actuator") / "agent1_plant.fmu", logging=False).init()
    with pytest.raises(FMICallException) as info:
        p.fmu.doStep(0.0, -1.0)
    assert info.value.status == DISCARD


def test_reset_restarts_from_the_parameters(built_network, open_slave):
    net = built_network("actuator")
    p = open_slave(net / "agent2_plant.fmu")
    o = open_slave(net / "agent2_observer.fmu")

    def run():
        p.init(noise_seed=4)
        o.init(J_th=0.01, t_skip=0.0)
        ys, rs = [], []
        for k in range(120):
            y = p.get_vector("y", 2)
            for j in (2, 1, 3):
                o.set_vector(f"y{j}", y * (1.0 + 0.1 * j))
            p.fmu.doStep(k * 0.01, 0.01)
            o.fmu.doStep(k * 0.01, 0.01)
            ys.append(p.get_vector("y", 2))
            rs.append(o.get_vector("J", 4))
        return np.array(ys), np.array(rs)

    y1, r1 = run()
    p.fmu.reset()
    o.fmu.reset()
    y2, r2 = run()
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(r1, r2)
    assert np.ptp(y1) > 0 and r1.max() > 0


def test_do_step_after_terminate_gives_error(built_network, open_slave):
    p = open_slave(built_network("actuator") / "agent4_plant.fmu").init()
    p.fmu.doStep(0.0, 0.01)
    p.fmu.terminate()
    expect_error(p, lambda: p.fmu.doStep(0.01, 0.01), "after fmi2Terminate")
    p.fmu.reset()
    p.init()
    p.fmu.doStep(0.0, 0.01)


def test_bad_value_reference_or_type_is_an_error_not_a_fatal(built_network, open_slave):
    """A raising pythonfmu slave is fmi2Fatal and corrupts the host (pythonfmu 0.7 releases the slave twice),
    so the FMUs turn a wrong value reference or type into a logged error (fmi2Error from a set) and a
    failing next doStep."""
    net = built_network("actuator")
    p = open_slave(net / "agent1_plant.fmu").init()
    expect_refused_call(p, lambda: p.fmu.setInteger([p.vr["u[1]"]], [3]), "logStatusError",  # Integer on a Real
                        "fmi2SetInteger")
    assert math.isnan(p.fmu.getReal([99999])[0])  # an unknown value reference
    expect_error(p, lambda: p.fmu.doStep(0.0, 0.01), "error state")
    o = open_slave(net / "agent1_observer.fmu").init()
    o.fmu.getBoolean([o.vr["decision"]])
    expect_error(o, lambda: o.fmu.doStep(0.0, 0.01), "fmi2GetBoolean")


def test_calls_out_of_the_fmi_sequence_are_fmi2_error_with_the_logged_reason(built_network, open_slave):
    """Found: a second enterInitializationMode, or terminate before initialisation, answered fmi2OK while
    logging an error (masfdi's build of pythonfmu's wrapper now forwards the slave's refusal)."""
    net = built_network("actuator")
    for call, words in (("enterInitializationMode", "enterInitializationMode called twice"),
                        ("terminate", "terminate called before exitInitializationMode")):
        p = open_slave(net / "agent1_plant.fmu", call)
        p.fmu.setupExperiment(startTime=0.0)
        if call == "enterInitializationMode":
            p.fmu.enterInitializationMode()
        with pytest.raises(FMICallException) as info:
            getattr(p.fmu, call)()
        assert info.value.status == ERROR and any(words in m for m in p.errors()), p.errors()
    p = open_slave(net / "agent1_plant.fmu", "in order").init()   # the sequence in order stays fmi2OK
    p.fmu.doStep(0.0, 0.01)
    p.fmu.terminate()
    assert p.errors() == []
