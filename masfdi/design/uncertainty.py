"""Model error planned for: what a relative bound on the plants' matrix entries costs each agent, before any run.

An agent's ``[agents.uncertainty] relative = ε`` says that every entry of its plant's A, B, C and B_f may be
off by up to ε of its value (|ΔA_kl| <= ε |A_kl|, ...; B_d, D_f, D_d exact). The observers are designed for
the nominal matrices, so at the operating point (constant u) the plants settle elsewhere than the design
model says, and every residual keeps an offset. At steady state, with z the relative outputs,

    r_ss = T_rz(0) Δz,   T_rz(0) = I + C̄ (A - L C̄)⁻¹ L,   Δz_b = Δy_i - Δy_(j_b),

so the offset of each residual channel is a sum over the members (i, N_i) of a linear functional gᵀ Δy_j
of member j's steady-state output error, and each member's error depends on its own entries only.
:func:`output_error_bound` bounds |gᵀ Δy_j| over the whole box of entries (not a linearisation: the
first-order term exactly, the rest by a componentwise bound on the remainder), so the offset bound holds
for every plant in the set; :func:`agent_offsets` sums them per channel.

From the offsets: the **threshold floor** J_u (the margin times the largest fault-free J the set allows, the
offset and the design model's noise sup :func:`masfdi.design.auto_choice.noise_sup` added in quadrature, as a
zero-mean noise and a constant add in an RMS), and, per listed fault, the block onsets that hold for every
plant in the set (:func:`uncertain_onsets`): an on-signature channel fires for sure once a (g - e) > J_u + off,
an off-signature one stays quiet for sure while a (g + e) < J_u - off (g: the nominal fault gain, e: its
bound under the model error, off: the channel's offset bound). The decision range of Algorithm 1 over those
onsets (:func:`masfdi.design.decision_range.decision_range`) gives the smallest amplitude still detected and
isolated under the uncertainty, at the floor.

``[agents.uncertainty] from = "plant check"`` replaces the box by one measured plant (:func:`measured_report`):
the plant check's steady-state output mismatch of each member at the operating point, taken through the
same maps T_rz(0) S_j, gives agent i's offset exactly (with its sign), and the FMU's measured response to
each listed fault gives the fault's residual; the floor and the onsets follow as above, with signed offsets.
``models = [...]`` gives a finite set of plants per agent (:func:`model_set_report`): the same quantities for
every combination of the members' models, each member's model entering each channel through its own term.

``typical = True`` replaces each worst case by its RMS over independent random signs of the entries' errors
(first order: sqrt of the sum of the squared coefficients): what one plant drawn from the set costs, rather
than the worst plant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from masfdi.design.auto_choice import LOCAL_RUNS, noise_sup
from masfdi.design.decision_range import PatternOnsets, _pulse_block_peaks, decision_range
from masfdi.design.isolation_range import ZERO_GAIN
from masfdi.files import json_number
from masfdi.runtime import predicted_pattern


def output_error_bound(A, B, C, D, u, g, eps: float, *, typical: bool = False) -> float:
    """Bound on |gᵀ (y_p - y)| over every plant with |ΔA| <= ε|A|, |ΔB| <= ε|B|, |ΔC| <= ε|C| entrywise,
    where y = (D - C A⁻¹ B) u is the steady state of the nominal plant and y_p that of the perturbed one
    (D exact). inf when ε is so large that A + ΔA may be singular (the bound's ρ >= 1).

    With x0 = -A⁻¹ B u and w = A⁻ᵀ Cᵀ g, the first-order part is
    -wᵀ ΔB u - wᵀ ΔA x0 + gᵀ ΔC x0, linear in the entries' errors, whose largest value over the box is the
    sum of the coefficients' magnitudes times ε. The state error Δx solves (A + ΔA) Δx = -ΔB u - ΔA x0,
    so Δx = Δx1 - A⁻¹ ΔA Δx with Δx1 the first-order part. Entrywise, with K = ε |A⁻¹| |A| of spectral
    radius < 1, |Δx| <= (I - K)⁻¹ |Δx1| (the componentwise bound of Bauer and Skeel, far sharper than
    norms when A is badly scaled), and the rest, -wᵀ ΔA Δx + gᵀ ΔC Δx, is at most
    ε (|A|ᵀ|w| + |C|ᵀ|g|)ᵀ |Δx|.
    """
    A, B, C = (np.asarray(m, dtype=float) for m in (A, B, C))
    u, g = np.asarray(u, dtype=float), np.asarray(g, dtype=float)
    if eps == 0.0 or not np.any(g):
        return 0.0
    Ainv = np.linalg.inv(A)
    x0 = -Ainv @ (B @ u)
    w = Ainv.T @ (C.T @ g)
    coef = np.concatenate([(np.outer(w, x0) * A).ravel(), (np.outer(w, u) * B).ravel(),
                           (np.outer(g, x0) * C).ravel()])
    if typical:
        return float(eps * np.linalg.norm(coef))
    first = float(eps * np.abs(coef).sum())
    absA = np.abs(A)
    K = eps * np.abs(Ainv) @ absA   # |A⁻¹ ΔA| <= K entrywise
    if float(np.abs(np.linalg.eigvals(K)).max()) >= 1.0:
        return math.inf
    dx1 = eps * np.abs(Ainv) @ (np.abs(B) @ np.abs(u) + absA @ np.abs(x0))   # |Δx1| <= dx1 entrywise
    dx = np.linalg.solve(np.eye(len(dx1)) - K, dx1)                           # |Δx| <= dx entrywise
    rest = eps * float((absA.T @ np.abs(w) + np.abs(C).T @ np.abs(g)) @ dx)
    return first + rest


def steady_output(A, B, C, D, u) -> np.ndarray:
    """y = (D - C A⁻¹ B) u: the steady-state output of x' = A x + B u, y = C x + D u."""
    return (np.asarray(D) - np.asarray(C) @ np.linalg.solve(np.asarray(A), np.asarray(B))) @ np.asarray(u)


def residual_map(model, L: np.ndarray) -> dict[int, np.ndarray]:
    """Per member j of (i, N_i): the matrix that takes j's steady-state output error to r_i's offset,
    T_rz(0) S_j (nz x ny), entries below :data:`ZERO_GAIN` of the largest set to 0 (a structured gain's
    exact zeros stay zeros)."""
    AL = model.A - L @ model.C
    T = np.eye(model.nz) + model.C @ np.linalg.solve(AL, L)
    ny = model.ny
    out = {}
    for k, j in enumerate(model.members):
        S = np.zeros((model.nz, ny))
        for b, nb in enumerate(model.neighbors):
            if k == 0:
                S[b * ny:(b + 1) * ny] = np.eye(ny)
            elif nb == j:
                S[b * ny:(b + 1) * ny] = -np.eye(ny)
        M = T @ S
        out[j] = np.where(np.abs(M) <= ZERO_GAIN * max(float(np.abs(T).max()), 1e-300), 0.0, M)
    return out


def agent_offsets(spec, model, L: np.ndarray, *, typical: bool = False) -> np.ndarray:
    """Per residual channel of agent ``model.agent``: the bound on its fault-free steady-state offset at the
    operating point over every plant of the members' uncertainty sets (0 where no member is uncertain)."""
    off = np.zeros(model.nz)
    for j, M in residual_map(model, L).items():
        a = spec.agent(j)
        eps = a.uncertainty or 0.0
        if eps == 0.0:
            continue
        D = np.zeros((a.ny, a.nu))
        parts = np.array([output_error_bound(a.A, a.B, a.C, D, a.u, M[c], eps, typical=typical)
                          for c in range(model.nz)])
        off = np.sqrt(off ** 2 + parts ** 2) if typical else off + parts
    return off


def fault_gain_error(spec, model, L: np.ndarray, member: int, v: np.ndarray, *, typical: bool = False) -> np.ndarray:
    """Per residual channel: the bound on how far the steady-state residual of a unit fault v of ``member``
    moves from the design model's under ``member``'s uncertainty (its B_f, A, C uncertain; D_f exact)."""
    a = spec.agent(member)
    eps = a.uncertainty or 0.0
    if eps == 0.0:
        return np.zeros(model.nz)
    M = residual_map(model, L)[member]
    return np.array([output_error_bound(a.A, a.Bf, a.C, a.Df, v, M[c], eps, typical=typical)
                     for c in range(model.nz)])


@dataclass(frozen=True)
class AgentBound:
    """Agent i under its neighbourhood's uncertainty: the per-channel offset bound, the design model's noise
    sup, and the threshold floor (margin x sqrt(max offset² + noise sup²))."""

    agent: int
    offsets: np.ndarray
    noise_sup: float
    floor: float

    @property
    def worst_offset(self) -> float:
        return float(self.offsets.max()) if self.offsets.size else 0.0


def agent_bound(design, ad, *, typical: bool = False, runs: int = 4) -> AgentBound:
    """:class:`AgentBound` of one agent design ``ad`` of ``design``."""
    spec = design.spec
    ev, sim, dist = spec.evaluation, spec.simulation, spec.disturbance
    offsets = agent_offsets(spec, ad.model, ad.L, typical=typical)
    noise = noise_sup(ad.model, ad.L, step=sim.step, window=ev.window, t_skip=ev.t_skip,
                      run_length=sim.stop_time - ev.t_skip, power=dist.power,
                      correlation_time=dist.correlation_time, runs=runs)
    margin = ev.threshold_margin if ev.threshold_rule == "margin" else 1.0
    floor = margin * math.sqrt(float(offsets.max()) ** 2 + noise ** 2)
    return AgentBound(ad.model.agent, offsets, noise, floor)


def uncertain_onsets(spec, ad, bound: AgentBound, fault, *, typical: bool = False) -> PatternOnsets:
    """The block onsets of agent ``ad``'s pattern for the listed ``fault`` that hold for every plant of the
    uncertainty sets, at the threshold floor (module docstring); the transient onsets scale the design
    model's pulse peaks by the same widening as the steady-state gains."""
    model, L = ad.model, ad.L
    frame = _fault_frame(spec, ad, fault)
    if frame is None:
        return _unseen(model, fault)
    blocks, ny = len(model.neighbors), model.ny
    signature, peaks = frame.signature, frame.peaks
    steady, transient = np.full(blocks, math.inf), np.full(blocks, math.inf)
    g = np.abs(_fault_gain(residual_map(model, L)[fault.agent], frame.nominal))
    e = fault_gain_error(spec, model, L, fault.agent, frame.v, typical=typical)
    J, off = bound.floor, bound.offsets
    for b in range(blocks):
        rows = slice(b * ny, (b + 1) * ny)
        gb, eb, ob = g[rows], e[rows], off[rows]
        if signature[b]:
            low = gb - eb
            steady[b] = min((float((J + o) / x) for x, o in zip(low, ob) if x > 0), default=math.inf)
        else:
            high = gb + eb
            steady[b] = min((float(max(J - o, 0.0) / x) for x, o in zip(high, ob) if x > 0), default=math.inf)
            if peaks[b] > 0:
                widen = max((float((x + y) / x) for x, y in zip(gb, eb) if x > 0), default=1.0)
                transient[b] = float(max(J - ob.max(), 0.0) / (peaks[b] * widen))
    return PatternOnsets(model.agent, model.members, signature, steady, transient)


def _member(spec, j: int):
    a = spec.agent(j)
    return a.A, a.Bf, a.C, a.Df


TYPICAL = ("the same quantities for one plant drawn from the set, each entry's error of independent random sign: "
           "every worst case replaced by its RMS over the signs (first order)")


def planned(spec) -> bool:
    """Whether any agent of ``spec`` gives an uncertainty (a relative bound, a measured one or a set of models)."""
    return any(a.uncertainty for a in spec.agents) or measured_source(spec) or model_set_source(spec)


def measured_source(spec) -> bool:
    """Whether the agents' model error is the one the plant check measures (``from = "plant check"``)."""
    return any(a.uncertainty_from for a in spec.agents)


def model_set_source(spec) -> bool:
    """Whether the agents give their model error as a set of models (``models = [...]``)."""
    return any(a.uncertainty_models for a in spec.agents)


STATEMENT = ("per agent, over every plant whose A, B, C, B_f entries are within the agents' relative bounds "
             "([agents.uncertainty] relative): the largest steady-state fault-free residual offset at the operating "
             "point (a bound, not a linearisation), the threshold floor margin x sqrt(offset^2 + noise sup^2) (the "
             "noise sup of the design model), and per listed fault the amplitudes for which the agent's decision "
             "names the faulty agent for every such plant at that floor (steady state; the pulse's transient "
             "scaled from the design model)")


def uncertainty_report(design) -> dict:
    """The ``model_error`` object of report.json: per agent the offset bound and the threshold floor, per
    (fault, agent) the decision range under the uncertainty and the smallest amplitude it isolates; each worst
    case (for every plant of the set) and typical (one plant drawn with independent random signs)."""
    spec = design.spec
    by_id = {ad.model.agent: ad for ad in design.agents}
    budget = spec.evaluation.block_budget
    kinds = {"worst": False, "typical": True}
    bounds = {k: {i: agent_bound(design, ad, typical=t) for i, ad in by_id.items()} for k, t in kinds.items()}
    pairs, warnings = [], []
    for f in spec.faults:
        amp = float(np.max(np.abs(f.vector(spec.agent(f.agent).nf))))
        if amp == 0.0:
            continue
        onsets = {k: {i: uncertain_onsets(spec, ad, bounds[k][i], f, typical=t) for i, ad in by_id.items()}
                  for k, t in kinds.items()}
        for i in spec.ids:
            readers = (i, *spec.agent(i).neighbors)
            if not any(f.agent in onsets["worst"][k].members for k in readers):
                continue
            entry = {"fault_agent": f.agent, "agent": i, "amplitude": amp}
            for kind in kinds:
                r = decision_range([onsets[kind][k] for k in readers], f.agent, amp, budget)
                entry[kind] = {"intervals": [[json_number(lo), json_number(hi)] for lo, hi in r.intervals],
                               "smallest_isolated": json_number(r.intervals[0][0] if r.intervals else math.inf),
                               "in_range": bool(r.in_range)}
            pairs.append(entry)
            if not entry["worst"]["in_range"]:
                r = entry["worst"]
                warnings.append(f"fault of agent {f.agent} (amplitude {amp:g}): agent {i}'s decision is not certified "
                                f"under the model error: it names agent {f.agent} for every plant of the set only for "
                                f"amplitudes in {_fmt(r['intervals'])}"
                                + ("" if entry["typical"]["in_range"] else
                                   "; not even for a typical plant of the set"))
    return {"source": "relative bound", "certifies": STATEMENT, "typical": TYPICAL,
            "rule": spec.evaluation.decision_rule,
            "agents": {str(i): {"relative": {str(j): spec.agent(j).uncertainty or 0.0 for j in by_id[i].model.members},
                                "noise_sup": bounds["worst"][i].noise_sup,
                                **{kind: {"largest_offset": bounds[kind][i].worst_offset,
                                          "offsets": [float(x) for x in bounds[kind][i].offsets],
                                          "threshold_floor": bounds[kind][i].floor} for kind in kinds}}
                       for i in by_id},
            "pairs": pairs, "warnings": warnings}


def _fmt(intervals) -> str:
    if not intervals:
        return "no amplitude"
    return " u ".join(f"[{lo:.3g}, {'inf' if hi is None or math.isinf(hi) else f'{hi:.3g}'})" for lo, hi in intervals)


@dataclass(frozen=True)
class MeasuredPlant:
    """One member's plant as measured against its design model at the operating point, at steady state:
    ``offset`` = y_plant - y_model (ny), and per listed fault (its index in the scenario's faults) the
    plant's ``responses`` to that fault at its listed amplitude and sign (the fault run minus the
    operating-point run, ny)."""

    offset: np.ndarray
    responses: dict[int, np.ndarray]


MEASURED = ("per agent, for the plants as the plant check measured them against their design models at the "
            "operating point ([agents.uncertainty] from = \"plant check\"): the steady-state fault-free residual "
            "offset, the design's steady-state maps applied to the measured output mismatches of the neighbourhood "
            "(exact for a linear observer, with its sign); the threshold floor, margin x the sup of J over fault-free "
            "runs of the design model's noise with that offset added (simulated); and per listed fault the amplitudes "
            "for which the agent's decision names the faulty agent, from the plant's measured response to that fault "
            "at its listed amplitude, scaled linearly to other amplitudes (a nonlinear plant is forecast at the "
            "listed amplitude only; steady state, the pulse's transient scaled from the design model)")

MODEL_SET = ("per agent, for every combination of the members' models ([agents.uncertainty] models; an agent without "
             "them is its design model): the largest steady-state fault-free residual offset at the operating point, "
             "channel by channel (exact: each member's model enters a channel through its own term, so the worst "
             "combination is the sum of each member's worst); the threshold floor, margin x the sup of J over "
             "fault-free runs of the design model's noise with those offsets added (simulated); and per listed fault "
             "the amplitudes for which the agent's decision names the faulty agent for every combination at that "
             "floor (steady state; each block's onset the worst over the combinations, channel by channel; the "
             "pulse's transient scaled from the design model)")


def _floor(design, ad, offsets: np.ndarray, runs: int) -> AgentBound:
    """:class:`AgentBound` of agent design ``ad`` whose fault-free residual keeps the signed ``offsets``: the
    offset is known with its sign, so the calibration's sup of J is simulated with it, not bounded."""
    ev, sim, dist = design.spec.evaluation, design.spec.simulation, design.spec.disturbance
    kw = dict(step=sim.step, window=ev.window, t_skip=ev.t_skip, run_length=sim.stop_time - ev.t_skip,
              power=dist.power, correlation_time=dist.correlation_time, runs=runs)
    noise = noise_sup(ad.model, ad.L, **kw)
    margin = ev.threshold_margin if ev.threshold_rule == "margin" else 1.0
    floor = margin * (noise_sup(ad.model, ad.L, offset=offsets, **kw) if np.any(offsets) else noise)
    return AgentBound(ad.model.agent, offsets, noise, floor)


def _fault_direction(spec, fault):
    """(amplitude, unit direction v, the design model's steady-state output response to v) of a listed fault."""
    vec = fault.vector(spec.agent(fault.agent).nf)
    amp = float(np.max(np.abs(vec)))
    v = vec / amp
    return amp, v, steady_output(*_member(spec, fault.agent), v)


@dataclass(frozen=True)
class _FaultFrame:
    """What the block onsets of one agent's pattern for one listed fault start from, whatever the source."""
    signature: np.ndarray   # the blocks the fault lights (predicted_pattern)
    amp: float              # the fault's largest entry: the listed amplitude
    v: np.ndarray           # its direction, the vector over amp
    nominal: np.ndarray     # the design model's steady-state output response to v
    peaks: np.ndarray       # the design model's pulse peak per block (decision_range._pulse_block_peaks)


def _fault_frame(spec, ad, fault) -> _FaultFrame | None:
    """Agent ``ad``'s frame for the listed ``fault``; None where the faulty agent is not in its neighbourhood."""
    model = ad.model
    if fault.agent not in model.members:
        return None
    amp, v, nominal = _fault_direction(spec, fault)
    peaks = _pulse_block_peaks(model, ad.L, fault.agent, v, duration=fault.stop - fault.start,
                               step=spec.simulation.step, window=spec.evaluation.window)
    return _FaultFrame(predicted_pattern(model.members, fault.agent), amp, v, nominal, peaks)


def _unseen(model, fault) -> PatternOnsets:
    """The onsets of a fault outside ``model``'s neighbourhood: no block ever fires."""
    blocks = len(model.neighbors)
    return PatternOnsets(model.agent, model.members, predicted_pattern(model.members, fault.agent),
                         np.full(blocks, math.inf), np.full(blocks, math.inf))


def _fault_gain(M: np.ndarray, response: np.ndarray) -> np.ndarray:
    g = M @ response
    return np.where(np.abs(g) <= ZERO_GAIN * max(float(np.abs(g).max()), 1e-300), 0.0, g)


def _predicted_pairs(design, key: str, bounds: dict[int, AgentBound], onsets_of, warned: str):
    """Per listed fault and agent reading it, the decision range over ``onsets_of(index, fault)`` (agent ->
    :class:`PatternOnsets`) under ``key``, and a warning (``warned``: how the prediction is qualified) for each
    listed amplitude outside it."""
    spec = design.spec
    pairs, warnings = [], []
    for n, f in enumerate(spec.faults):
        amp = float(np.max(np.abs(f.vector(spec.agent(f.agent).nf))))
        if amp == 0.0:
            continue
        onsets = onsets_of(n, f)
        for i in spec.ids:
            readers = (i, *spec.agent(i).neighbors)
            if not any(f.agent in onsets[k].members for k in readers):
                continue
            r = decision_range([onsets[k] for k in readers], f.agent, amp, spec.evaluation.block_budget)
            intervals = [[json_number(lo), json_number(hi)] for lo, hi in r.intervals]
            pairs.append({"fault_agent": f.agent, "agent": i, "amplitude": amp, "index": n,
                          key: {"intervals": intervals,
                                "smallest_isolated": json_number(r.intervals[0][0] if r.intervals else math.inf),
                                "in_range": bool(r.in_range)}})
            if not r.in_range:
                warnings.append(f"fault of agent {f.agent} (amplitude {amp:g}): agent {i}'s decision does not name "
                                f"agent {f.agent} {warned}; it does for amplitudes in {_fmt(intervals)}")
    agents = {str(i): {"noise_sup": b.noise_sup,
                       key: {"largest_offset": float(np.abs(b.offsets).max()), "offsets": [float(x) for x in b.offsets],
                             "threshold_floor": b.floor}} for i, b in bounds.items()}
    return agents, pairs, warnings


def measured_offsets(spec, model, L: np.ndarray, measured: dict[int, MeasuredPlant]) -> np.ndarray:
    """Agent ``model.agent``'s steady-state fault-free residual at the operating point, per channel, signed: the
    members' measured output mismatches through T_rz(0) S_j (a member without a measurement is its model)."""
    off = np.zeros(model.nz)
    for j, M in residual_map(model, L).items():
        if j in measured:
            off = off + M @ measured[j].offset
    return off


def measured_onsets(spec, ad, bound: AgentBound, index: int, measured: dict[int, MeasuredPlant]) -> PatternOnsets:
    """The block onsets of agent ``ad``'s pattern for the listed fault ``spec.faults[index]`` on the measured
    plants, at the floor. Along the fault's direction the residual is off + a g (g: the measured response per
    unit amplitude through T_rz(0)); as the floor exceeds every |off_c|, channel c fires exactly for
    a > (J - sign(g_c) off_c) / |g_c|, and a block at the least of its channels' onsets."""
    fault = spec.faults[index]
    model, L = ad.model, ad.L
    frame = _fault_frame(spec, ad, fault)
    if frame is None:
        return _unseen(model, fault)
    blocks, ny = len(model.neighbors), model.ny
    signature, peaks, nominal = frame.signature, frame.peaks, frame.nominal
    steady, transient = np.full(blocks, math.inf), np.full(blocks, math.inf)
    plant = fault.agent in measured and index in measured[fault.agent].responses
    response = measured[fault.agent].responses[index] / frame.amp if plant else nominal
    g = _fault_gain(residual_map(model, L)[fault.agent], response)
    # the pulse's leak into quiet blocks, scaled from the design model by the size of the plant's answer
    scale = float(np.linalg.norm(response) / np.linalg.norm(nominal)) if np.any(nominal) else 1.0
    J, off = bound.floor, bound.offsets
    for b in range(blocks):
        rows = slice(b * ny, (b + 1) * ny)
        steady[b] = min((float(max(J - np.sign(x) * o, 0.0) / abs(x)) for x, o in zip(g[rows], off[rows]) if x != 0),
                        default=math.inf)
        if not signature[b] and peaks[b] > 0 and scale > 0:
            transient[b] = float(max(J - np.abs(off[rows]).max(), 0.0) / (peaks[b] * scale))
    return PatternOnsets(model.agent, model.members, signature, steady, transient)


def measured_report(design, measured: dict[int, MeasuredPlant], *, runs: int = LOCAL_RUNS) -> dict:
    """The ``model_error`` object of report.json for ``from = "plant check"``: per agent the offset on the measured
    plants and the threshold floor, per (fault, agent) the decision range and the smallest amplitude it isolates,
    under ``measured``; ``runs``: the fault-free runs the calibration takes its sup over."""
    spec = design.spec
    by_id = {ad.model.agent: ad for ad in design.agents}
    bounds = {i: _floor(design, ad, measured_offsets(spec, ad.model, ad.L, measured), runs) for i, ad in by_id.items()}
    agents, pairs, warnings = _predicted_pairs(
        design, "measured", bounds,
        lambda n, _f: {i: measured_onsets(spec, ad, bounds[i], n, measured) for i, ad in by_id.items()},
        "on the measured plants")
    for p in pairs:
        n = p.pop("index")
        p["measured_response"] = p["fault_agent"] in measured and n in measured[p["fault_agent"]].responses
    for i, a in agents.items():
        a["measured_members"] = sorted(set(by_id[int(i)].model.members) & set(measured))
    return {"source": "plant check", "certifies": MEASURED, "rule": spec.evaluation.decision_rule,
            "agents": agents, "pairs": pairs, "warnings": warnings}


def model_set_plants(spec) -> dict[int, list[MeasuredPlant]]:
    """Per agent with ``models``: each model as a :class:`MeasuredPlant`, its steady-state output at the operating
    point minus the design model's, and its steady-state response to each of the agent's listed faults."""
    out = {}
    for a in spec.agents:
        if not a.uncertainty_models:
            continue
        D = np.zeros((a.ny, a.nu))
        nominal = steady_output(a.A, a.B, a.C, D, a.u)
        out[a.id] = [MeasuredPlant(steady_output(m["A"], m["B"], m["C"], D, a.u) - nominal,
                                   {n: steady_output(m["A"], m["Bf"], m["C"], a.Df, f.vector(a.nf))
                                    for n, f in enumerate(spec.faults) if f.agent == a.id})
                     for m in a.uncertainty_models]
    return out


def _terms(model, L, sets: dict[int, list[MeasuredPlant]]) -> dict[int, np.ndarray]:
    """Per member with models: its models' offset terms T_rz(0) S_j Δy_j,k, one row per model (k, nz)."""
    return {j: np.array([M @ p.offset for p in sets[j]]) for j, M in residual_map(model, L).items() if j in sets}


def _range(terms: dict[int, np.ndarray], nz: int) -> tuple[np.ndarray, np.ndarray]:
    """Per channel the least and the largest sum of the members' terms over every combination of their models:
    each member picks its own, so the ends are the sums of each member's ends."""
    return (sum((t.min(axis=0) for t in terms.values()), np.zeros(nz)),
            sum((t.max(axis=0) for t in terms.values()), np.zeros(nz)))


def model_set_report(design, *, runs: int = LOCAL_RUNS) -> dict:
    """The ``model_error`` object of report.json for ``models = [...]``: per agent the worst offset over every
    combination of the members' models and the threshold floor; per (fault, agent) the decision range for every
    combination and the smallest amplitude it isolates."""
    spec = design.spec
    sets = model_set_plants(spec)
    by_id = {ad.model.agent: ad for ad in design.agents}
    terms = {i: _terms(ad.model, ad.L, sets) for i, ad in by_id.items()}
    bounds = {}
    for i, ad in by_id.items():
        low, high = _range(terms[i], ad.model.nz)
        # per channel the end farthest from 0, with its sign: each channel's J depends on its own offset only
        bounds[i] = _floor(design, ad, np.where(high >= -low, high, low), runs)
    agents, pairs, warnings = _predicted_pairs(
        design, "model_set", bounds,
        lambda n, _f: {i: _set_onsets(spec, ad, bounds[i].floor, terms[i], n, sets) for i, ad in by_id.items()},
        "for every combination of the models")
    for p in pairs:
        del p["index"]
    for i, a in agents.items():
        a["models"] = {str(j): len(sets[j]) for j in by_id[int(i)].model.members if j in sets}
    return {"source": "model set", "certifies": MODEL_SET, "rule": spec.evaluation.decision_rule,
            "agents": agents, "pairs": pairs, "warnings": warnings}


def _set_onsets(spec, ad, J: float, terms: dict[int, np.ndarray], index: int,
                sets: dict[int, list[MeasuredPlant]]) -> PatternOnsets:
    """Agent ``ad``'s block onsets for ``spec.faults[index]`` that hold for every combination of the models, at the
    floor J: per model of the faulty member (its fault gain g and its own offset term o), channel c fires for every
    combination of the others once a |g_c| > J - sign(g_c) o_c - (the others' least sum in the sign of g_c), and
    stays quiet below the same with their largest; an on-signature block fires for sure above the largest over the
    faulty member's models of its least channel onset (each channel taken at its own worst: a bound), an
    off-signature block stays quiet below the least."""
    fault = spec.faults[index]
    model, L = ad.model, ad.L
    frame = _fault_frame(spec, ad, fault)
    if frame is None:
        return _unseen(model, fault)
    blocks, ny = len(model.neighbors), model.ny
    signature, peaks, nominal = frame.signature, frame.peaks, frame.nominal
    transient = np.full(blocks, math.inf)
    M = residual_map(model, L)[fault.agent]
    low, high = _range({j: t for j, t in terms.items() if j != fault.agent}, model.nz)
    cases = ([(p.responses[index] / frame.amp, terms[fault.agent][k]) for k, p in enumerate(sets[fault.agent])]
             if fault.agent in sets else [(nominal, np.zeros(model.nz))])
    on, quiet = np.zeros(blocks), np.full(blocks, math.inf)
    for response, mine in cases:
        g = _fault_gain(M, response)
        scale = float(np.linalg.norm(response) / np.linalg.norm(nominal)) if np.any(nominal) else 1.0
        largest = np.maximum(mine + high, -(mine + low))   # per channel the largest |offset| over the others
        for b in range(blocks):
            rows = slice(b * ny, (b + 1) * ny)
            late = [max(J - np.sign(x) * o - (lo if x > 0 else -hi), 0.0) / abs(x)
                    for x, o, hi, lo in zip(g[rows], mine[rows], high[rows], low[rows]) if x != 0]
            early = [max(J - np.sign(x) * o - (hi if x > 0 else -lo), 0.0) / abs(x)
                     for x, o, hi, lo in zip(g[rows], mine[rows], high[rows], low[rows]) if x != 0]
            on[b] = max(on[b], min(late, default=math.inf))
            quiet[b] = min(quiet[b], min(early, default=math.inf))
            if not signature[b] and peaks[b] > 0 and scale > 0:
                transient[b] = min(transient[b], float(max(J - largest[rows].max(), 0.0) / (peaks[b] * scale)))
    return PatternOnsets(model.agent, model.members, signature, np.where(signature, on, quiet), transient)
