"""Certified isolation range: the amplitudes of a fault for which one agent's own pattern is its signature.

:func:`isolation_range` turns a design and calibrated thresholds into the
amplitudes a of a constant fault a·v for which agent i's own residual blocks
show the fault's signature at steady state, noise-free (a_detect, a_leak), and
stay so through the listed pulse's transient (a_leak_pulse, :func:`pulse_leak`):
see its docstring for what exactly it certifies. :mod:`masfdi.design.decision_range`
builds the range of Algorithm 1's decision on these patterns;
:mod:`masfdi.design.auto_choice` judges candidate gains by them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from masfdi.design import norms
from masfdi.files import json_number
from masfdi.model.relative import RelativeModel
from masfdi.runtime import zoh

ZERO_GAIN = 1e-12  # relative to the largest block gain: below it a transfer counts as zero (round-off)
LOCAL_SECONDS = 600.0  # at most this much of a run (noise_sup) or a pulse (pulse_leak) is simulated: the sup
#                        grows only slowly beyond it


def windowed_rms(sq: np.ndarray, w: int, first: int) -> np.ndarray:
    """J after each sample k >= ``first`` of squared residuals ``sq`` (time on axis 0): the RMS of the
    last ``w`` samples, missing ones counting as zero, as :class:`masfdi.runtime.WindowedRMS` keeps it."""
    csum = np.concatenate([np.zeros((1,) + sq.shape[1:]), np.cumsum(sq, axis=0)])
    k = np.arange(first, sq.shape[0]) + 1
    return np.sqrt(np.maximum(csum[k] - csum[np.maximum(k - w, 0)], 0.0) / w)


def pulse_leak(model: RelativeModel, L: np.ndarray, member: int, direction: np.ndarray, *, duration: float,
               step: float, window: float) -> float:
    """Largest windowed RMS, over the pulse [0, duration) and every off-signature channel of agent i, of the
    noise-free residual of a unit fault pulse ``direction`` of ``member`` (per unit amplitude).

    Why not the DC gain alone: a fault of a slow agent, or one that agent i's own-state correction
    spreads, can lift an off-signature block far above its steady-state value for seconds while the
    observer settles; J_r sees that transient. Sampled as the reference simulation samples it (zero-order
    hold at ``step``, window of ``window`` seconds); 0 where the structure makes the transfer zero.
    A pulse longer than :data:`LOCAL_SECONDS` is followed for that long (the steady state beyond it is
    a_leak's, at DC).
    """
    cols = model.fault_slice(member)
    col = model.members.index(member)
    off = np.repeat(~model.signature()[:, col], model.ny)
    if not off.any():
        return 0.0
    cl = norms.closed_loop(model, L)
    Phi, Gam = zoh(cl.A, cl.Bf[:, cols] @ direction[:, None], step)
    Cc, Dc = cl.C[off], cl.Df[off][:, cols] @ direction
    w = max(int(round(window / step)), 1)
    steps = max(int(round(min(duration, LOCAL_SECONDS) / step)), 1)
    e = np.zeros(model.n)
    sq = np.empty((steps, int(off.sum())))
    for k in range(steps):
        sq[k] = np.square(Cc @ e + Dc)
        e = Phi @ e + Gam[:, 0]
    J = windowed_rms(sq, w, 0)
    peak = float(J.max())
    scale = float(np.abs(cl.C @ np.linalg.solve(-cl.A, cl.Bf[:, cols] @ direction)).max()) + abs(Dc).max()
    return 0.0 if peak <= ZERO_GAIN * max(scale, 1e-300) else peak


@dataclass(frozen=True)
class IsolationRange:
    """Amplitudes a of a constant fault a·v of ``fault_agent`` that agent ``agent``'s pattern isolates.

    For a in (a_detect, a_leak): at steady state and without noise, every
    on-signature block of r_agent has a channel with |r_ss| > J_th, and every
    channel of every off-signature block has |r_ss| < J_th. ``*_band``: the same
    for the peak of the steady-state response to a·v·cos(ωt), for every
    |ω| <= ω̄ at once. ``a_leak_pulse``: below it, the windowed RMS J of every
    off-signature channel stays under J_th for the whole listed pulse, its
    transient included (noise-free; inf when no pulse length was given).
    a_leak is inf where the off-signature transfer is zero, a_detect inf where
    an on-signature block does not see the fault. :attr:`in_range` needs both
    leak ends: a block lit during the transient spoils the pattern as a steady
    one does.
    """

    fault_agent: int
    agent: int
    amplitude: float      # the listed fault's amplitude (largest |entry|)
    a_detect: float
    a_leak: float
    a_detect_band: float
    a_leak_band: float
    a_leak_pulse: float = math.inf

    @property
    def upper(self) -> float:
        """The range's upper end: the smaller of the steady-state and the pulse leak limits."""
        return min(self.a_leak, self.a_leak_pulse)

    @property
    def in_range(self) -> bool:
        return self.a_detect < self.amplitude < self.upper

    @property
    def nonempty(self) -> bool:
        return self.a_detect < self.a_leak


def _range_at(G: np.ndarray, v: np.ndarray, model: RelativeModel, member: int, threshold: float
              ) -> tuple[float, float]:
    """(a_detect, a_leak) from one fault-to-residual matrix G (nz x faults of member)."""
    g = np.abs(G @ v)  # |r_c| per unit amplitude
    scale = max(float(g.max()), 1e-300)
    g = np.where(g <= ZERO_GAIN * scale, 0.0, g)
    col = model.members.index(member)
    sig = model.signature()[:, col]
    need, leak = 0.0, 0.0
    for b, nb in enumerate(model.neighbors):
        gb = float(g[model.block_slice(nb)].max())
        if sig[b]:
            need = max(need, threshold / gb if gb > 0 else math.inf)
        else:
            leak = max(leak, gb)
    return need, (threshold / leak if leak > 0 else math.inf)


def isolation_range(model: RelativeModel, L: np.ndarray, threshold: float, fault_agent: int,
                    direction: np.ndarray, omega_bar: float, amplitude: float = math.nan,
                    points: int = norms.GRID_POINTS, pulse: tuple[float, float, float] | None = None
                    ) -> IsolationRange:
    """Certified isolation range of agent ``model.agent`` for faults ``a·v`` of ``fault_agent``.

    ``direction`` v is the fault vector (one entry per fault channel of that
    member) scaled so that its largest |entry| is 1; ``amplitude`` is the listed
    amplitude (for :attr:`IsolationRange.in_range`). What it certifies, given
    J_r = windowed RMS of r: at steady state a constant fault adds r_ss = a T_rf(0) v
    to every window, so J_c ≈ |r_ss,c| on top of the noise. The range compares
    |r_ss,c| with J_th noise-free; with noise an off-signature channel close
    to a_leak can still cross J_th, and an on-signature one just above a_detect
    fires only once the window has filled. The band values use the grid of
    ``points`` frequencies on [0, ω̄] (no refinement: they are reported, the
    DC values decide). ``pulse`` = (duration, step, window) of the listed
    pulse and the evaluation adds a_leak_pulse (:func:`pulse_leak`).
    """
    if fault_agent not in model.members:
        raise ValueError(f"agent {fault_agent} is not agent {model.agent} or one of its neighbours")
    v = np.asarray(direction, dtype=float)
    cols = model.fault_slice(fault_agent)
    if v.shape != (cols.stop - cols.start,):
        raise ValueError(f"direction has shape {v.shape}, expected ({cols.stop - cols.start},)")
    cl = norms.closed_loop(model, L)
    T = norms.frequency_response(cl.A, cl.Bf, cl.C, cl.Df, np.linspace(0.0, omega_bar, points))[:, :, cols]
    per = [_range_at(G, v, model, fault_agent, threshold) for G in T]
    T0 = norms.dc_gain(model, L)[:, cols]
    a_det, a_leak = _range_at(T0, v, model, fault_agent, threshold)
    a_pulse = math.inf
    if pulse is not None:
        duration, step, window = pulse
        peak = pulse_leak(model, L, fault_agent, v, duration=duration, step=step, window=window)
        a_pulse = threshold / peak if peak > 0 else math.inf
    return IsolationRange(fault_agent, model.agent, float(amplitude), a_det, a_leak,
                          max(max(p[0] for p in per), a_det), min(min(p[1] for p in per), a_leak), a_pulse)


def network_ranges(design, thresholds: dict[int, float]) -> list[IsolationRange]:
    """One :class:`IsolationRange` per listed fault of ``design.spec`` and agent that sees it in z_i."""
    spec, w = design.spec, design.spec.design
    out = []
    for f in spec.faults:
        vec = f.vector(spec.agent(f.agent).nf)
        amp = float(np.max(np.abs(vec)))
        if amp == 0.0:
            continue
        for ad in design.agents:
            if f.agent in ad.model.members:
                out.append(isolation_range(ad.model, ad.L, thresholds[ad.model.agent], f.agent, vec / amp,
                                           w.omega_bar, amp, pulse=(f.stop - f.start, spec.simulation.step,
                                                                    spec.evaluation.window)))
    return out


def ranges_to_json(ranges: list[IsolationRange]) -> list[dict]:
    """report.json entries (inf -> null)."""
    return [{"fault_agent": r.fault_agent, "agent": r.agent, "amplitude": r.amplitude,
             "a_detect": json_number(r.a_detect), "a_leak": json_number(r.a_leak),
             "a_detect_band": json_number(r.a_detect_band), "a_leak_band": json_number(r.a_leak_band),
             "a_leak_pulse": json_number(r.a_leak_pulse), "in_range": bool(r.in_range)} for r in ranges]


RANGE_STATEMENT = ("for a constant fault a·v of the listed direction v, a in (a_detect, min(a_leak, a_leak_pulse)): "
                   "at steady state and without noise, every residual block that should fire has a channel with "
                   "|r_ss| > J_th and every other block of the agent stays below J_th, at steady state (a_leak) "
                   "and through the whole listed pulse, transient included (a_leak_pulse); J adds the noise on top")


def range_report(design, thresholds: dict[int, float]) -> dict:
    """The ``isolation_ranges`` object for report.json: what is certified, the ranges, the warnings."""
    ranges = network_ranges(design, thresholds)
    return {"certifies": RANGE_STATEMENT, "ranges": ranges_to_json(ranges), "warnings": range_warnings(ranges)}


def range_warnings(ranges: list[IsolationRange]) -> list[str]:
    """One line per (fault, agent) whose listed amplitude is outside the certified range."""
    lines = []
    for r in ranges:
        if r.in_range:
            continue
        where = f"[{r.a_detect:.3g}, {'inf' if math.isinf(r.upper) else f'{r.upper:.3g}'})"
        if r.amplitude <= r.a_detect:
            why = ("below a_detect: some block that should fire stays under J_th at steady state"
                   if math.isfinite(r.a_detect) else "an on-signature block does not see this fault at all")
        elif r.amplitude >= r.a_leak:
            why = "above a_leak: a block that should stay quiet exceeds J_th at steady state"
        else:
            why = ("above a_leak_pulse: a block that should stay quiet exceeds J_th during the pulse's transient "
                   "(below it at steady state)")
        lines.append(f"fault of agent {r.fault_agent} (amplitude {r.amplitude:g}): agent {r.agent} "
                     f"certifies isolation for amplitudes in {where} only; {why}")
    return lines
