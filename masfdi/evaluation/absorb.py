"""Residuals that absorb model error: the offset model of the fault-free residual and the adaptive
threshold, both calibrated on the plants as they are (``[evaluation] residual_offset = "affine"``,
``adaptive_threshold = true``). ``residual_offset = "auto"``, the default, is "affine" on plant FMUs of the
user's where nothing refuses it (:attr:`masfdi.model.spec.Spec.offset_model`).

On a plant that is not the design model, most of an observer's fault-free residual is deterministic: a
linear response to the operating input. The calibration runs step every agent's operating input to
``calibration_level`` x u, one agent after another (so the members' inputs are not collinear), record
the residuals with no offset removed, and fit per agent, by least squares over the armed steps of all
runs, r_k ~ K [x_m,k; u_k; 1], x_m the design model's relative state driven by the members' inputs
alone (masfdi.runtime.Absorber: what the observer subtracts). The residual evaluation is then
recomputed with that offset removed, by the observer's own operations, and the thresholds follow by the
spec's rule. With the adaptive threshold the envelope J0 + beta q_k (q the windowed RMS of |u|) is the
smallest one over the calibration runs' armed maxima of J (a two-variable linear programme, weighted by
the mean q); each run's maximum of J / (J0 + beta q) goes to the rule, which gives a factor c, and
J_th = c J0, slope = c beta: a flag is raised iff J_k > J_th + slope q_k.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.optimize import linprog

from masfdi.evaluation.isolation import output_steps
from masfdi.model.relative import RelativeModel
from masfdi.network import component_name, element
from masfdi.runtime import WindowedRMS, first_step, operating_input, window_samples, zoh


def absorbing(spec) -> bool:
    """The spec asks for an offset model or an adaptive threshold."""
    return spec.offset_model != "none" or spec.evaluation.adaptive_threshold


def offset_resolution(spec) -> dict:
    """report.json's entry of ``residual_offset = "auto"`` on plant FMUs of the user's: what it resolved to
    and, where "none", why; nothing otherwise (the paper network's report is unchanged)."""
    if spec.evaluation.residual_offset != "auto" or not spec.external:
        return {}
    entry = {"setting": "auto", "resolved": spec.offset_model}
    if spec.offset_auto_reason:
        entry["reason"] = spec.offset_auto_reason
    return {"offset_model": entry}


def offset_note(spec) -> str | None:
    """The console's line where "auto" is "none" on plant FMUs of the user's (None elsewhere)."""
    why = spec.offset_auto_reason
    if why is None:
        return None
    return (f"masfdi: note: {spec.source}: evaluation.residual_offset: 'auto' is 'none' here ({why}), so the "
            "thresholds cover the plants' model error instead of removing it")


def calibration_design(design):
    """The design whose spec steps each agent without a step of its own to ``calibration_level`` x u, agent
    p of N at t_skip + (p + 1) (stop - t_skip) / (N + 1): the calibration's second operating point."""
    spec = design.spec
    ev, stop = spec.evaluation, spec.simulation.stop_time
    n = len(spec.agents)
    agents = tuple(a if a.u_step is not None else
                   replace(a, u_step=(ev.t_skip + (p + 1) * (stop - ev.t_skip) / (n + 1), ev.calibration_level * a.u))
                   for p, a in enumerate(spec.agents))
    return replace(design, spec=replace(spec, agents=agents))


def record(models: list[RelativeModel]) -> list[tuple[str, str]]:
    """The signals a calibration run records: every residual."""
    return [(component_name(m.agent, "observer"), element("r", c + 1)) for m in models for c in range(m.nz)]


def residuals(results, models: list[RelativeModel], h: float) -> dict[int, np.ndarray]:
    """Per agent, r at observer steps 0, 1, ... (rows: steps; a record row holds the step before it)."""
    k = output_steps(results.time, h)
    rows = k >= 0
    if not np.array_equal(k[rows], np.arange(rows.sum())):
        raise ValueError("the record does not hold every observer step from 0")
    return {m.agent: results.block(component_name(m.agent, "observer"), "r", m.nz)[rows] for m in models}


def inputs(spec, model: RelativeModel, steps: int) -> np.ndarray:
    """The members' stacked control inputs at steps 0 .. steps-1, as the stimuli give them."""
    h = spec.simulation.step
    per = []
    for j in model.members:
        a = spec.agent(j)
        time, amplitude = a.u_step if a.u_step is not None else (-1.0, a.u)
        per.append(np.array([operating_input(k, h, 0.0, a.u, time, amplitude) for k in range(steps)], dtype=float)
                   .reshape(steps, a.nu))
    return np.hstack(per)


def regressors(model: RelativeModel, u: np.ndarray, h: float) -> np.ndarray:
    """[x_m,k; u_k; 1] per step, x_m from 0 with the observer's ZOH (masfdi.runtime.Absorber)."""
    Phi, Gamma = zoh(model.A, model.Bu, h)
    x = np.zeros(model.n)
    out = np.empty((len(u), model.n + u.shape[1] + 1))
    for k, uk in enumerate(u):
        out[k, :model.n], out[k, model.n:-1], out[k, -1] = x, uk, 1.0
        x = Phi @ x + Gamma @ uk
    return out


def fit_offset(phi: list[np.ndarray], r: list[np.ndarray], armed_from: int) -> np.ndarray:
    """K (nz x regressors) minimising the squared residual over the armed steps of all runs; the columns
    are scaled to unit RMS first and directions the runs do not excite are left out (min-norm)."""
    P = np.vstack([p[armed_from:] for p in phi])
    R = np.vstack([x[armed_from:] for x in r])
    scale = np.sqrt(np.mean(P ** 2, axis=0))
    scale[scale == 0] = 1.0
    X, *_ = np.linalg.lstsq(P / scale, R, rcond=1e-8)
    return (X / scale[:, None]).T


def input_rms(u: np.ndarray, samples: int) -> np.ndarray:
    """q_k: the windowed RMS of |u_k| (masfdi.runtime.Absorber.threshold)."""
    rms = WindowedRMS(samples, 1)
    return np.array([float(rms.push(np.array([math.sqrt(float(np.dot(v, v)))]))[0]) for v in u])


def evaluation(r: np.ndarray, phi: np.ndarray | None, K: np.ndarray | None, samples: int) -> np.ndarray:
    """J_k per step of the residual with the offset K phi removed, by the observer's operations."""
    rms = WindowedRMS(samples, r.shape[1])
    if K is None:
        return np.array([rms.push(x) for x in r])
    return np.array([rms.push(x - K @ p) for x, p in zip(r, phi)])


def envelope(J: list[np.ndarray], q: list[np.ndarray]) -> tuple[float, float]:
    """(J0, beta) >= 0 of the least mean envelope J0 + beta q over all (q_k, J_k)."""
    Jc, qc = np.concatenate(J), np.concatenate(q)
    res = linprog([1.0, float(qc.mean())], A_ub=-np.column_stack([np.ones_like(qc), qc]), b_ub=-Jc,
                  bounds=[(0, None), (0, None)], method="highs")
    if res.status != 0:
        return float(Jc.max()), 0.0
    J0, beta = (float(v) for v in res.x)
    return max(J0, 1e-12 * float(Jc.max())), beta


class Fitted:
    """What the calibration runs give: per agent K, and (J0, beta) of the adaptive threshold."""

    def __init__(self, design, runs: list[dict[int, np.ndarray]]):
        spec = design.spec
        ev, h = spec.evaluation, spec.simulation.step
        self.samples = window_samples(ev.window, h)
        self.armed_from = first_step(ev.t_skip, h)
        self.offsets, self.envelopes, self.held_out = {}, {}, {}
        for ad in design.agents:
            m = ad.model
            steps = len(runs[0][m.agent])
            u = inputs(spec, m, steps)
            phi = regressors(m, u, h)
            rs = [r[m.agent] for r in runs]
            if spec.offset_model == "affine":
                self.offsets[m.agent] = fit_offset([phi] * len(runs), rs, self.armed_from)
                # a fit absorbs some of its own runs' noise: each calibration run is judged by the fit on the
                # others (when there are others), so its maximum is one an unseen run can reach
                self.held_out[m.agent] = ([fit_offset([phi] * (len(runs) - 1), rs[:j] + rs[j + 1:], self.armed_from)
                                           for j in range(len(runs))] if len(runs) > 1
                                          else [self.offsets[m.agent]])
            if ev.adaptive_threshold:
                q = input_rms(u, self.samples)[self.armed_from:]
                Js = [evaluation(r, phi, self._K(m.agent, j, True), self.samples)[self.armed_from:].max(axis=1)
                      for j, r in enumerate(rs)]
                self.envelopes[m.agent] = envelope(Js, [q] * len(runs))

    def _K(self, agent: int, run: int, held_out: bool):
        if agent not in self.offsets:
            return None
        return self.held_out[agent][run] if held_out else self.offsets[agent]

    def maxima(self, design, runs: list[dict[int, np.ndarray]], held_out: bool = False) -> dict[int, np.ndarray]:
        """Per agent, per run (of ``design``'s schedule): the armed maximum of J with the offset removed, over
        the envelope where the threshold adapts; ``held_out``: the runs are the calibration's own, each judged
        by the offset model fitted on the others."""
        spec = design.spec
        h = spec.simulation.step
        out = {}
        for ad in design.agents:
            m = ad.model
            values = []
            for j, r in enumerate(runs):
                u = inputs(spec, m, len(r[m.agent]))
                phi = regressors(m, u, h)
                J = evaluation(r[m.agent], phi, self._K(m.agent, j, held_out), self.samples)[self.armed_from:].max(axis=1)
                if m.agent in self.envelopes:
                    J0, beta = self.envelopes[m.agent]
                    J = J / (J0 + beta * input_rms(u, self.samples)[self.armed_from:])
                values.append(float(J.max()))
            out[m.agent] = np.array(values)
        return out

    def thresholds(self, factors: dict[int, float]) -> tuple[dict[int, float], dict[int, float]]:
        """(J_th, slope) per agent from the rule's threshold on the maxima: J_th = c J0 and slope = c beta where
        the threshold adapts, J_th = c otherwise."""
        J_th, slopes = {}, {}
        for i, c in factors.items():
            if i in self.envelopes:
                J0, beta = self.envelopes[i]
                J_th[i], slopes[i] = c * J0, c * beta
            else:
                J_th[i] = c
        return J_th, slopes


def operating_thresholds(design, thresholds: dict[int, float]) -> dict[int, float]:
    """The thresholds the observers apply at the spec's operating input (J_th + slope |u|, the windowed RMS of a
    constant u being |u|): what the isolation ranges and the explanations of a run compare with."""
    spec = design.spec
    out = dict(thresholds)
    for i, slope in design.slopes.items():
        u = np.concatenate([spec.agent(j).u for j in design.agent(i).model.members])
        out[i] = thresholds[i] + slope * float(np.linalg.norm(u))
    return out


def absorbed_report(design, calibration) -> dict:
    """report.json's entries of an absorbing calibration: the offset models, the slopes, the calibration runs'
    schedule; none without one."""
    ev = design.spec.evaluation
    if not absorbing(design.spec):
        return {}
    return {"absorb": {
        "residual_offset": design.spec.offset_model, "adaptive_threshold": ev.adaptive_threshold,
        "calibration_level": ev.calibration_level,
        "offset_gain": {str(i): np.asarray(K).tolist() for i, K in sorted(design.offsets.items())},
        "threshold_slope": {str(i): float(design.slopes.get(i, 0.0)) for i in design.spec.ids},
        "thresholds_at_operating_input": operating_thresholds(design, calibration.thresholds),
        "note": "thresholds are J_th; a flag is raised when J of the residual with r_off = K [x_m; u; 1] removed "
                "exceeds J_th + threshold_slope x the windowed RMS of |u|; calibration.sup_J and run_maxima are of "
                "that J (each calibration run's with the offset model fitted on the other runs), over the envelope "
                "J0 + beta q where the threshold adapts"}}
