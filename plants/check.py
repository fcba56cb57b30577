"""The plant check: does the agent's linear model describe the plant FMU it stands for?

Before design and calibration, every external plant and its model (the spec's A, B, C, B_f, B_d, D_f,
D_d, zero-order hold at the spec's step, masfdi's output convention) are driven with the same inputs:

* the **operating point**: x0 and the control inputs at their step amplitudes, no fault, no noise;
* per mapped channel (every u, f and d channel): the operating point plus a test signal on that
  channel alone, ``a * s(t)``: a unit step over the first half of the horizon, then a random
  ±1 sequence held for one noise correlation time (deterministic: seeded by agent and channel).
  ``a`` is the channel's own scale: the control input's step amplitude (1 where it is 0), the largest
  listed fault amplitude of the agent (1 where none), the noise's standard deviation sqrt(power / t_c)
  (1 where the power is 0).

The horizon is 10 times the model's slowest time constant, at least 200 steps and 20 correlation
times, at most the run (``simulation.stop_time``). For each (channel, output) pair the responses are
the differences to the operating-point run, and the **relative mismatch** is
``|Δy_FMU - Δy_model| / |Δy_model|`` (2-norms over the horizon); where the model says the output
does not react (|Δy_model| below 1e-9 of the output's scale, the largest model response of that
output), it is ``|Δy_FMU|`` over that scale. The operating-point row compares the two runs
themselves, over the same scale. A pair is refused above the plant's ``tolerance``, and also when
the model reacts and the FMU does not (|Δy_FMU| < 1e-3 |Δy_model|): an ignored input, or a mapping
to the wrong variable; it warns above ``warn``.

With ``[agents.uncertainty] from = "plant check"`` the check also measures what the prediction of the model
error needs (:func:`steady_state`): the FMU's steady-state output mismatch at the operating point, and per
listed fault of the agent one more run, the operating point plus that fault held at its listed amplitude and
sign over the horizon (a nonlinear plant, e.g. a clipped actuator, answers the fault as it will in the run).

Before that, the FMU is initialised once with its start values and its states (where its model
description names them) are read back (:func:`start_findings`): a start value it ignores (the Reference
StateSpace's x0) is a warning naming the variable, and goes with the refusal where the check refuses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from masfdi.errors import CosimError, PlantCheckError
from masfdi.orchestrator.master import drive_fmu, initial_values
from masfdi.runtime import zoh
from masfdi.model.spec import Agent, Spec

NO_REACTION = 1e-3     # |Δy_FMU| below this share of |Δy_model|: the FMU does not react
MODEL_SILENT = 1e-9    # |Δy_model| below this share of the output's scale: the model says no reaction
HORIZON_TIME_CONSTANTS = 10.0
MIN_STEPS = 200


@dataclass
class Pair:
    input: str           # the agent's channel, e.g. "u[1]"
    fmu_input: str
    amplitude: float
    output: str          # "y[1]"
    fmu_output: str
    model_response: float
    fmu_response: float
    mismatch: float
    verdict: str         # "ok", "warn", "refuse"
    reason: str


@dataclass
class AgentCheck:
    agent: int
    fmu: str
    fmi: int
    where: str
    horizon: float
    step: float
    tolerance: float
    warn: float
    operating_point: dict
    pairs: list[Pair] = field(default_factory=list)
    unchecked: list[str] = field(default_factory=list)
    start_findings: list[str] = field(default_factory=list)   # start values the FMU ignored or overrode
    steady: dict | None = None   # [agents.uncertainty] from = "plant check": :func:`steady_state`

    @property
    def largest_mismatch(self) -> float:
        values = [p.mismatch for p in self.pairs] + list(self.operating_point["mismatch"].values())
        return max(values) if values else 0.0

    @property
    def refused(self) -> list[str]:
        out = [f"operating point: {o} differs by {m:.3g} (relative; tolerance {self.tolerance:g})"
               for o, m in self.operating_point["mismatch"].items() if m > self.tolerance]
        return out + [p.reason for p in self.pairs if p.verdict == "refuse"]

    @property
    def warnings(self) -> list[str]:
        out = [f"operating point: {o} differs by {m:.3g} (relative; above {self.warn:g})"
               for o, m in self.operating_point["mismatch"].items() if self.warn < m <= self.tolerance]
        return self.start_findings + out + [p.reason for p in self.pairs if p.verdict == "warn"]

    @property
    def verdict(self) -> str:
        return "refused" if self.refused else ("warn" if self.warnings else "ok")

    def to_json(self) -> dict:
        return {"fmu": self.fmu, "fmi": f"{self.fmi}.0", "horizon": self.horizon, "step": self.step,
                "tolerance": self.tolerance, "warn": self.warn, "operating_point": self.operating_point,
                "pairs": [vars(p) for p in self.pairs], "unchecked": self.unchecked,
                "start_findings": self.start_findings,
                "largest_mismatch": self.largest_mismatch, "verdict": self.verdict,
                "refused": self.refused, "warnings": self.warnings,
                **({"steady_state": self.steady} if self.steady is not None else {})}


def horizon(spec: Spec, agent: Agent) -> float:
    h = spec.simulation.step
    real = np.linalg.eigvals(agent.A).real
    stable = -real[real < 0]
    slowest = 1.0 / stable.min() if stable.size else spec.simulation.stop_time
    t = max(HORIZON_TIME_CONSTANTS * slowest, MIN_STEPS * h, 20 * spec.disturbance.correlation_time)
    return min(t, spec.simulation.stop_time)


def _amplitudes(spec: Spec, agent: Agent) -> dict[str, np.ndarray]:
    faults = [f.vector(agent.nf) for f in spec.faults if f.agent == agent.id]
    fa = np.max(np.abs(faults), axis=0) if faults else np.zeros(agent.nf)
    noise = math.sqrt(spec.disturbance.power / spec.disturbance.correlation_time)
    return {"u": np.where(agent.u != 0, np.abs(agent.u), 1.0), "f": np.where(fa != 0, fa, 1.0),
            "d": np.full(agent.nd, noise if noise > 0 else 1.0)}


def _signal(steps: int, per: int, seed: list[int]) -> np.ndarray:
    s = np.ones(steps)
    half = steps // 2
    rng = np.random.default_rng(seed)
    signs = rng.choice([-1.0, 1.0], size=(steps - half) // per + 1)
    s[half:] = np.repeat(signs, per)[:steps - half]
    return s


def _model(agent: Agent, h: float, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Outputs after each step (rows 1..N) of the agent's model under held inputs (each (N, n_group))."""
    Ball = np.hstack([agent.B, agent.Bf, agent.Bd])
    Phi, Gam = zoh(agent.A, Ball, h)
    w = np.hstack([inputs["u"], inputs["f"], inputs["d"]])
    x = agent.x0.astype(float).copy()
    ys = np.empty((w.shape[0], agent.ny))
    for k in range(w.shape[0]):
        x = Phi @ x + Gam @ w[k]
        ys[k] = agent.C @ x + agent.Df @ inputs["f"][k] + agent.Dd @ inputs["d"][k]
    return ys


def check_agent(spec: Spec, agent: Agent, plant) -> AgentCheck:
    """The plant check of one agent against its resolved plant mapping ``plant``
    (:class:`masfdi.plants.mapping.PlantMap`)."""
    h = spec.simulation.step
    T = horizon(spec, agent)
    N = int(round(T / h))
    per = max(int(round(spec.disturbance.correlation_time / h)), 1)
    amps = _amplitudes(spec, agent)
    sizes = {"u": agent.nu, "f": agent.nf, "d": agent.nd}
    base = {"u": np.tile(agent.u, (N, 1)), "f": np.zeros((N, agent.nf)), "d": np.zeros((N, agent.nd))}
    cases = [("operating point", None, None)]
    for g in ("u", "f", "d"):
        if g in plant.channels:
            cases += [(f"{g}[{k + 1}]", g, k) for k in range(sizes[g])]
    listed = [(n, f) for n, f in enumerate(spec.faults) if f.agent == agent.id] if agent.uncertainty_from else []
    cases += [(f"fault {n}", "fault", n) for n, _ in listed]
    unchecked = [f"{g}: no FMU input mapped" + (" (the FMU makes its own disturbance)" if g == "d" else "")
                 for g in ("f", "d") if g not in plant.channels and sizes[g]]

    model_runs, fmu_runs = [], []
    for label, g, k in cases:
        inputs = {key: value.copy() for key, value in base.items()}
        if g == "fault":
            inputs["f"] += spec.faults[k].vector(agent.nf)
        elif g is not None:
            inputs[g][:, k] += amps[g][k] * _signal(N, per, [agent.id, "ufd".index(g), k, 0x706C6E74])
        model_runs.append(_model(agent, h, inputs))
        fmu_in = {}
        for name, feed in zip(plant.inputs, plant.feeds):
            fmu_in[name] = sum(inputs[gg][:, kk] for gg, kk in feed)
        fmu_runs.append(fmu_in)
    try:
        driven = drive_fmu(plant.path, fmu_runs, plant.outputs, step=h, parameters=plant.start,
                           name=f"agent{agent.id}_plant")
    except CosimError as exc:
        raise PlantCheckError(spec.source, plant.where, f"{_named(spec)}: the FMU failed: {exc}") from None
    findings = start_findings(spec, agent, plant)
    fmu_y = [r[1:] for r in driven]
    steady = None
    if agent.uncertainty_from:   # an agent without listed faults still has its offset, which its neighbours see
        first = len(cases) - len(listed)
        steady = steady_state(listed, model_runs[0], fmu_y[0], model_runs[first:], fmu_y[first:], N * h)
        model_runs, fmu_y, cases = model_runs[:first], fmu_y[:first], cases[:first]
    ym0, yf0 = model_runs[0], fmu_y[0]
    dm = [m - ym0 for m in model_runs[1:]]
    df = [f - yf0 for f in fmu_y[1:]]
    scale = np.array([max([np.linalg.norm(ym0[:, o])] + [np.linalg.norm(d[:, o]) for d in dm]) for o in range(agent.ny)])
    scale = np.where(scale > 0, scale, 1.0)
    op = {f"y[{o + 1}]": float(np.linalg.norm(yf0[:, o] - ym0[:, o]) / scale[o]) for o in range(agent.ny)}
    check = AgentCheck(agent.id, str(plant.path), plant.fmi, plant.where, N * h, h, plant.tolerance, plant.warn,
                       {"x0": agent.x0.tolist(), "u": agent.u.tolist(), "mismatch": op}, unchecked=unchecked,
                       start_findings=findings, steady=steady)
    for (label, g, k), m, f in zip(cases[1:], dm, df):
        fmu_input = plant.channels[g][k]
        for o in range(agent.ny):
            nm, nf, ne = (float(np.linalg.norm(v)) for v in (m[:, o], f[:, o], f[:, o] - m[:, o]))
            silent = nm < MODEL_SILENT * scale[o]
            mismatch = (nf / scale[o]) if silent else ne / nm
            pair = f"{label} (FMU input {fmu_input}) -> y[{o + 1}] (FMU output {plant.outputs[o]})"
            if not silent and nf < NO_REACTION * nm:
                verdict, reason = "refuse", (f"{pair}: the FMU does not react (response {nf:.3g}, the model's "
                                             f"{nm:.3g}): an input the FMU ignores, or a mapping to the wrong variable")
            elif mismatch > plant.tolerance:
                verdict, reason = "refuse", (f"{pair}: relative mismatch {mismatch:.3g} > tolerance {plant.tolerance:g} "
                                             f"(FMU response {nf:.3g}, model {nm:.3g}"
                                             f"{', which says it does not react' if silent else ''})")
            elif mismatch > plant.warn:
                verdict, reason = "warn", f"{pair}: relative mismatch {mismatch:.3g} (above {plant.warn:g})"
            else:
                verdict, reason = "ok", ""
            check.pairs.append(Pair(label, fmu_input, float(amps[g][k]), f"y[{o + 1}]", plant.outputs[o], nm, nf,
                                    float(mismatch), verdict, reason))
    return check


SETTLED_SAMPLES = 10   # the steady state: the mean of the horizon's last samples (10 time constants in)


def steady_state(listed, model_op, fmu_op, model_faults, fmu_faults, horizon: float) -> dict:
    """What the prediction of the model error (masfdi.design.uncertainty.measured_report) takes from the check:
    ``output_offset``, y_FMU - y_model at the operating point, and per listed fault (by its index in the
    scenario's faults) the FMU's and the model's ``response``, the fault run minus the operating-point run,
    all at the end of the horizon."""
    end = slice(-SETTLED_SAMPLES, None)

    def last(y):
        return y[end].mean(axis=0)
    return {"at": horizon, "output_offset": (last(fmu_op) - last(model_op)).tolist(),
            "faults": [{"fault": n, "amplitude": list(f.amplitude),
                        "response": (last(fy) - last(fmu_op)).tolist(),
                        "model_response": (last(my) - last(model_op)).tolist()}
                       for (n, f), my, fy in zip(listed, model_faults, fmu_faults)]}


def _vector(values) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


def start_findings(spec: Spec, agent: Agent, plant) -> list[str]:
    """The start values the FMU does not keep, from its states (those its model description names) read back
    after initialisation: a state given a start value that holds another one, and a start value equal to
    the agent's x0 while the states are elsewhere (the Reference StateSpace keeps its x0 parameter but
    starts every run at x = 0). Said plainly, because the operating-point row only shows the consequence,
    and only where it exceeds the tolerance. Parameters are not read back: a getter may be wrong where the
    model is right (StateSpace's B comes back transposed)."""
    desc = plant.description
    states = [s for s, _ in desc.states if desc.variables[s].kind == "float"]
    if not states:
        return []
    try:
        got = initial_values(plant.path, states, parameters=plant.start, name=f"agent{agent.id}_plant")
    except CosimError as exc:
        raise PlantCheckError(spec.source, plant.where, f"{_named(spec)}: the FMU failed: {exc}") from None
    given = {name: np.asarray(value, dtype=float).ravel() for name, value in plant.start.items()
             if desc.variables[name].kind in ("float", "int")}
    out = []
    for name in states:
        want, back = given.get(name), np.asarray(got[name])
        if want is not None and (back.shape != want.shape or not np.allclose(back, want, rtol=1e-6, atol=1e-12)):
            out.append(f"start.{name} = {_vector(want)} is ignored: the FMU's state {name} is {_vector(back)} after "
                       "initialisation")
    x = np.concatenate([np.asarray(got[s], dtype=float) for s in states])
    x0 = agent.x0.astype(float)
    if x.shape == x0.shape and not np.allclose(x, x0, rtol=1e-6, atol=1e-12):
        state_names = ", ".join(states)
        meant = [name for name, want in given.items() if name not in states and want.shape == x0.shape
                 and np.allclose(want, x0)]
        for name in meant:
            out.append(f"start.{name} = {_vector(x0)} is ignored: the FMU's states ({state_names}) are {_vector(x)} "
                       "after initialisation, not these values, so it does not start where the design model does "
                       f"(x0 = {_vector(x0)})")
        if not meant and not any(s in given for s in states):
            out.append(f"the FMU's states ({state_names}) are {_vector(x)} after initialisation, the design model's x0 "
                       f"is {_vector(x0)}: if they are the same states, give the FMU its initial state in "
                       "[agents.plant.start]")
    return out


def _named(spec: Spec) -> str:
    # A plant is configured per scenario (its start values, its f mapping): a refusal must say which one.
    return f"plant check (scenario {spec.scenario})"


def plant_check(spec: Spec, plants: dict) -> dict[int, AgentCheck]:
    """Every external plant's check; raises :class:`PlantCheckError` listing every refused pair
    (``file: agents[k].plant: plant check (scenario s): agent i: ...``)."""
    checks = {i: check_agent(spec, spec.agent(i), plants[i]) for i in sorted(plants)}
    # A refused agent's start findings go with its refusal: they say why its operating point is off.
    lines = [f"{spec.source}: {c.where}: {_named(spec)}: agent {i}: {why}" for i, c in checks.items() if c.refused
             for why in c.start_findings + c.refused]
    if lines:
        raise PlantCheckError.collected(lines, checks)
    return checks
