"""Observer gains L = L0 + ΔL: L0 from the H2 filter Riccati equation (Lemma 1), ΔL from H2/H-.

The printed Theorem 1 is infeasible: its Lyapunov inequality (12)/(15d) needs
F = P(A - ΔL C̄) + (A - ΔL C̄)ᵀ P + C̄ᵀ C̄ < 0 while the H- inequality (5b)/(16f), after
the Schur complement, needs F > 0, and with X = P, as the proof sets, both cannot hold
(:func:`theorem1_literal` solves the LMIs as printed: no solver returns a usable gain).
ΔL comes instead from a sound local iteration that never leaves a certified,
feasible gain:

1. *Analysis* at the current gain L_c: the GKYP analysis LMI (Iwasaki & Hara)
   gives multipliers (P, Q) and β_c² with M(L_c, β_c²) <= 0; Lyapunov solves
   give h2(L_c) and its gradient; the DC fault-to-residual gain T0 = T_rf(0)
   and its derivative dT0 = C̄ A_c⁻¹ ΔL T0.
2. *Synthesis* (convex, cvxpy + Clarabel) over ΔL and t = γ2²::

       maximise   β2 √t - β1 (h2_c + <∇h2, ΔL>)
       subject to M_lin(ΔL, t) <= 0                       (H- >= √t, inner approximation)
                  (A_c - ΔL C̄)ᵀ X_s + X_s (A_c - ΔL C̄) <= -δ I   (stable)
                  ||T0_lin[b, j]|| <= s  off the signature,
                  u_bjᵀ T0_lin[b, j] v_bj >= τ s  on the signature,
                  ||ΔL||_F <= ρ                          (trust region)

   M(L, t) contains -[A_L B_L]ᵀ Q [A_L B_L] (and -[C D]ᵀ[C D] in the dual form),
   concave in L; M_lin replaces it by its tangent at L_c, which lies above it,
   so M_lin <= 0 implies M <= 0: with the multipliers frozen every feasible ΔL
   keeps an H- index >= √t. L_c itself (ΔL = 0, t = β_c²) is feasible.
3. *Certification*: the candidate is certified by :mod:`masfdi.design.norms`
   (independently of the LMIs above) and accepted only if it is stable, its
   objective β2·H- - β1·H2 improves on the current one, and its signature
   margin stays >= τ = SIGNATURE_KEEP × baseline margin (and > 1 wherever the
   baseline's is). Otherwise the step is halved, then the trust region shrinks.

So the design is never worse than its start in the certified objective: at worst
it is the start (also when the GKYP certificate of the improved gain cannot be
obtained). The start depends on ``design.isolation``:

* ``dc-ratio``: L0, with the signature-ratio constraints above;
* ``structured`` / ``threshold``: the isolation-aware start of
  :func:`masfdi.design.structure.choose_start`; every step keeps its sparsity
  pattern exactly (the unknowns are the free entries only) and, for agents
  that correct their own state, bounds on the off-signature DC gains instead
  of the ratio. A structured gain can have a lower objective than L0 (the
  structure costs noise attenuation); its off-signature transfers are zero;
* ``auto`` (default): per agent the structured, the dc-ratio and the L0 gain,
  the one :func:`masfdi.design.auto_choice.choose_auto` picks by their isolation ranges
  for the listed faults at each one's predicted threshold (how far inside its
  range each listed fault lies, summed over the faults); the isolation
  certificate records the candidates' numbers and the reason.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cvxpy as cp
import numpy as np
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov

from masfdi.design import norms
from masfdi.design.auto_choice import AUTO_ORDER, AutoChoice, choose_auto, listed_faults, score_candidate
from masfdi.errors import CertificationError
from masfdi.design.norms import Certificate
from masfdi.model.relative import RelativeModel, relative_model, undetectable_agents, undetectable_modes
from masfdi.errors import DesignFileError, SpecError
from masfdi.files import json_number, read_json, write_json
from masfdi.network import check_run_size
from masfdi.model.spec import Spec, parse_spec, spec_to_dict
from masfdi.design.structure import IsolationCertificate, certify_isolation, choose_start, isolation_from_dict, isolation_summary

DESIGN_FORMAT = "masfdi-design/1"

SIGNATURE_KEEP = 0.9   # the designed signature margin stays >= this fraction of the baseline's
MAX_ITERATIONS = 8     # synthesis steps per agent
TRUST_RADIUS = 0.5     # initial ||ΔL||_F per step, relative to max(||L0||_F, 1)
STABILITY_MARGIN = 1e-3  # δ of the Lyapunov stability constraint (relative to X_s normalisation)


@dataclass(frozen=True)
class AgentDesign:
    model: RelativeModel
    L: np.ndarray   # designed gain, rows = states of x_Ni, columns = entries of z_i
    L0: np.ndarray  # H2 (Kalman) gain of Lemma 1, the baseline
    certificate: Certificate | None = None  # of L
    baseline: Certificate | None = None     # of L0
    isolation: IsolationCertificate | None = None  # off-signature transfers of L (masfdi.design.structure)


@dataclass(frozen=True)
class Design:
    spec: Spec  # with the scenario applied
    agents: tuple[AgentDesign, ...]
    # calibrated on the plants, not designed (masfdi.evaluation.absorb): agent -> the offset model's K
    # (nz x (n + nu + 1), in r_off = K [x_m; u; 1]) and agent -> the adaptive threshold's slope
    offsets: dict = field(default_factory=dict)
    slopes: dict = field(default_factory=dict)

    def agent(self, agent_id: int) -> AgentDesign:
        return next(a for a in self.agents if a.model.agent == agent_id)


# --------------------------------------------------------------------------- L0

def noise_covariance(model: RelativeModel, noise_weight: float) -> np.ndarray:
    """R = D̄_d D̄_dᵀ, plus noise_weight·I where it is singular (D̄_d = 0 in the actuator scenario)."""
    R = model.Dd @ model.Dd.T
    if np.linalg.matrix_rank(R) < R.shape[0]:
        R = R + noise_weight * np.eye(R.shape[0])
    return R


def filter_riccati(model: RelativeModel, noise_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Stabilising Y >= 0 of the filter Riccati equation and L0 (Lemma 1 for any R).

        A Y + Y Aᵀ - (Y C̄ᵀ + S) R⁻¹ (C̄ Y + Sᵀ) + B_d B_dᵀ = 0,   S = B_d D̄_dᵀ,
        L0 = (Y C̄ᵀ + S) R⁻¹,   R = :func:`noise_covariance`.
    """
    R = noise_covariance(model, noise_weight)
    S = model.Bd @ model.Dd.T
    Y = solve_continuous_are(model.A.T, model.C.T, model.Bd @ model.Bd.T, R, s=S)
    return Y, np.linalg.solve(R, (Y @ model.C.T + S).T).T


def h2_gain(model: RelativeModel, noise_weight: float = 1.0) -> np.ndarray:
    """L0 = (Y C̄ᵀ + B_d D̄_dᵀ) R⁻¹ with Y the stabilising solution of the filter Riccati equation."""
    return filter_riccati(model, noise_weight)[1]


# --------------------------------------------------------------------------- ΔL

def _signature_target(baseline_margin: float) -> float:
    if math.isinf(baseline_margin):
        return math.inf
    target = SIGNATURE_KEEP * baseline_margin
    if baseline_margin > 1.0:
        target = max(target, min(baseline_margin, 1.0 + 1e-6))
    return target


def _margin_ok(margin: float, target: float) -> bool:
    return margin >= target if not math.isinf(target) else math.isinf(margin)


def _synthesis_step(model: RelativeModel, Lc: np.ndarray, h2c: float, omega_bar: float,
                    beta1: float, beta2: float, target: float | None, radius: float,
                    mask: np.ndarray | None = None, leak: np.ndarray | None = None) -> np.ndarray | None:
    """One convex synthesis step around Lc (see the module docstring); None if it fails.

    Every constraint is affine in the unknowns (vec ΔL, t, s) and is handed to
    cvxpy as one matrix map (:func:`masfdi.design.norms.affine_lmi`). ``mask`` (n x nz
    bool) restricts ΔL to a sparsity pattern (the unknowns are its free
    entries only, so the pattern holds exactly); ``target`` None drops the
    signature-ratio constraints; ``leak`` bounds the (linearised) DC gain of
    each off-signature entry (b, j) by leak[b, j].
    """
    n, nz = model.n, model.nz
    cl = norms.closed_loop(model, Lc)
    try:
        _, (P, Q, _) = norms.hminus_lmi(model, Lc, omega_bar, return_multipliers=True)
    except CertificationError:
        return None
    _, grad = norms.h2_gradient(model, Lc)
    g_h2 = grad / (2.0 * h2c) if h2c > 1e-12 else np.zeros_like(grad)

    free = np.flatnonzero(np.ones((n, nz), dtype=bool) if mask is None else mask)
    nd = len(free)
    if nd == 0:
        return None
    basis = np.eye(n * nz)[free].reshape(nd, n, nz)  # ΔL = Σ d_k basis_k over the free entries
    zero = np.zeros((1, n, nz))
    if model.C.shape[0] >= model.Bf.shape[1]:
        m = model.Bf.shape[1]
        Psi0 = np.hstack([model.C, model.Df])
        Phi_c, Psi_c = np.hstack([cl.A, cl.Bf]), Psi0

        def phi_psi(D):
            return Phi_c - D @ Psi0, np.broadcast_to(Psi0, D.shape[:1] + Psi0.shape)
    else:  # wide T_rf: the dual system (A_Lᵀ, C̄ᵀ, B_fLᵀ, D̄_fᵀ)
        m = nz
        J = np.hstack([np.eye(n), np.zeros((n, nz))])
        Phi_c = np.hstack([cl.A.T, model.C.T])
        Psi_c = np.hstack([cl.Bf.T, model.Df.T])

        def phi_psi(D):
            Dt = np.swapaxes(D, -1, -2)
            return Phi_c - model.C.T @ Dt @ J, Psi_c - model.Df.T @ Dt @ J

    E = np.vstack([np.eye(n), np.zeros((m, n))])
    W = np.zeros((n + m, n + m))
    W[:n, :n] = omega_bar ** 2 * Q
    const = Phi_c.T @ Q @ Phi_c + Psi_c.T @ Psi_c + W

    def m_lin(D):
        # Tangents of the concave -ΦᵀQΦ and -ΨᵀΨ at ΔL = 0 lie above them: M_lin <= 0 ⇒ M <= 0.
        Phi, Psi = phi_psi(D)
        Phit, Psit = np.swapaxes(Phi, -1, -2), np.swapaxes(Psi, -1, -2)
        return (-Phi_c.T @ Q @ Phi - Phit @ Q @ Phi_c - Psi_c.T @ Psi - Psit @ Psi_c
                + E @ P @ Phi + Phit @ P @ E.T + const)

    M0 = m_lin(zero)[0]
    Et = np.zeros((1, n + m, n + m))
    Et[0, n:, n:] = np.eye(m)
    nvar = nd + 2  # (vec ΔL, t, s)
    x = cp.Variable(nvar)
    d, t, s = x[:nd], x[nd], x[nd + 1]
    M = norms.affine_lmi(np.concatenate([m_lin(basis), M0 + Et, M0[None]]), M0, x)

    Xs = solve_continuous_lyapunov(cl.A.T, -np.eye(n))

    def lyap(D):
        AL = cl.A - D @ model.C
        return np.swapaxes(AL, -1, -2) @ Xs + Xs @ AL

    L0v = lyap(zero)[0]
    lyap_expr = norms.affine_lmi(np.concatenate([lyap(basis), L0v[None], L0v[None]]), L0v, x)
    cons = [M << 0, lyap_expr << -STABILITY_MARGIN * np.eye(n), cp.norm(d, 2) <= radius, t >= 0, s >= 0]

    if target is not None and not math.isinf(target):
        # Tangent model of the DC gain: T0(L_c + ΔL) ≈ T0 + C̄ A_c⁻¹ ΔL T0.
        T0 = norms.dc_gain(model, Lc)
        K = np.linalg.solve(cl.A.T, model.C.T).T
        dT = K @ basis @ T0  # (nd, nz, nf)
        sig = model.signature()
        for b, nb in enumerate(model.neighbors):
            rows = model.block_slice(nb)
            for j, member in enumerate(model.members):
                cols = model.fault_slice(member)
                G = dT[:, rows, cols].reshape(nd, -1).T
                g0 = T0[rows, cols].reshape(-1)
                if sig[b, j]:
                    U, _, Vt = np.linalg.svd(T0[rows, cols])
                    w = np.outer(U[:, 0], Vt[0]).reshape(-1)  # ||X||_2 >= u1ᵀ X v1
                    cons.append(w @ g0 + (w @ G) @ d >= target * s)
                else:
                    cons.append(cp.norm(g0 + G @ d, 2) <= s)

    if leak is not None:
        T0 = norms.dc_gain(model, Lc)
        K = np.linalg.solve(cl.A.T, model.C.T).T
        dT = K @ basis @ T0
        for b, j in zip(*np.nonzero(np.isfinite(leak))):
            rows, cols = model.block_slice(model.neighbors[b]), model.fault_slice(model.members[j])
            G = dT[:, rows, cols].reshape(nd, -1).T
            # Frobenius >= spectral norm: the bound on the tangent model errs on the safe side.
            cons.append(cp.norm(T0[rows, cols].reshape(-1) + G @ d, 2) <= leak[b, j])

    objective = beta2 * cp.sqrt(t) - beta1 * (h2c + g_h2.reshape(-1)[free] @ d)
    problem = cp.Problem(cp.Maximize(objective), cons)
    # An inaccurate step is only a proposal: the certification decides.
    status = norms.solve(problem, accept_inaccurate=True)
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
        return None
    D = np.zeros(n * nz)
    D[free] = x.value[:nd]
    return D.reshape(n, nz)


def _leak_ok(model: RelativeModel, L: np.ndarray, leak: np.ndarray) -> bool:
    g = norms.signature_gains(model, L)
    return bool(np.all(g[np.isfinite(leak)] <= leak[np.isfinite(leak)] * (1 + 1e-9)))


def improve_gain(model: RelativeModel, L0: np.ndarray, *, beta1: float, beta2: float,
                 omega_bar: float, max_iterations: int = MAX_ITERATIONS,
                 mask: np.ndarray | None = None, leak_bound: np.ndarray | None = None) -> np.ndarray:
    """ΔL iteration of the module docstring; returns the best certified gain (L0 if nothing beats it).

    Without ``mask`` and ``leak_bound`` the signature ratio is kept (mode
    dc-ratio). With ``mask`` every step keeps L0's sparsity outside it; with
    ``leak_bound`` the off-signature DC gains of the accepted gains stay below
    max(leak_bound, the start's gain) entry by entry (a violated entry never
    grows), and the ratio constraint is dropped.
    """
    cert0 = norms.certify(model, L0, beta1=beta1, beta2=beta2, omega_bar=omega_bar, lmi=False)
    structured = mask is not None or leak_bound is not None
    target = None if structured else _signature_target(cert0.signature_margin)
    leak = None
    if leak_bound is not None:
        leak = np.where(np.isfinite(leak_bound), np.maximum(leak_bound, norms.signature_gains(model, L0)), np.inf)
    L, cert = L0, cert0
    radius = TRUST_RADIUS * max(float(np.linalg.norm(L0)), 1.0)
    min_radius = 1e-6 * max(float(np.linalg.norm(L0)), 1.0)
    for _ in range(max_iterations):
        if radius < min_radius:
            break
        D = _synthesis_step(model, L, cert.h2_norm, omega_bar, beta1, beta2, target, radius, mask, leak)
        if D is None or not np.all(np.isfinite(D)):
            break
        accepted = None
        for alpha in (1.0, 0.5, 0.25):
            cand = L + alpha * D
            c = norms.certify(model, cand, beta1=beta1, beta2=beta2, omega_bar=omega_bar, lmi=False)
            if c.stable and c.objective > cert.objective + 1e-9 * (1.0 + abs(cert.objective)) \
                    and (target is None or _margin_ok(c.signature_margin, target)) \
                    and (leak is None or _leak_ok(model, cand, leak)):
                accepted = (cand, c, alpha)
                break
        if accepted is None:
            radius /= 4.0
            continue
        gain = accepted[1].objective - cert.objective
        L, cert, alpha = accepted
        step = alpha * float(np.linalg.norm(D))
        radius = 2.0 * radius if alpha == 1.0 and step > 0.9 * radius else max(step, min_radius)
        if gain < 1e-6 * (1.0 + abs(cert.objective)):
            break
    return L


def _start(spec: Spec, m: RelativeModel, L0: np.ndarray, mode: str, kw: dict):
    w = spec.design
    return choose_start(m, L0, spec.faults, mode=mode, headroom=w.headroom, open_loop_rate=w.open_loop_rate,
                        noise_weight=w.noise_weight, power=spec.disturbance.power,
                        correlation_time=spec.disturbance.correlation_time, **kw)


def _improved(spec: Spec, m: RelativeModel, L0: np.ndarray, mode: str, max_iterations: int, kw: dict):
    """(gain, start) of one mode before the LMI certificate; start None for dc-ratio."""
    if mode == "dc-ratio":
        return improve_gain(m, L0, max_iterations=max_iterations, **kw), None
    start = _start(spec, m, L0, mode, kw)
    return improve_gain(m, start.L, max_iterations=max_iterations, mask=start.mask,
                        leak_bound=start.leak_bound, **kw), start


def _certified(m: RelativeModel, L: np.ndarray, L0: np.ndarray, baseline: Certificate, start, kw: dict):
    """(gain, certificate): without its LMI certificate the improved gain is not delivered, the
    certified start is (L0 for dc-ratio; the structured start keeps the isolation structure)."""
    try:
        return L, (baseline if L is L0 else norms.certify(m, L, **kw))
    except CertificationError:
        L = L0 if start is None else start.L
        return L, (baseline if L is L0 else norms.certify(m, L, **kw))


def _mode_gain(spec: Spec, m: RelativeModel, L0: np.ndarray, baseline: Certificate, mode: str,
               max_iterations: int, kw: dict):
    L, start = _improved(spec, m, L0, mode, max_iterations, kw)
    L, cert = _certified(m, L, L0, baseline, start, kw)
    return L, cert, start


def _auto_agent(spec: Spec, m: RelativeModel, L0: np.ndarray, baseline: Certificate, max_iterations: int,
                kw: dict):
    """design.isolation = "auto": the structured, dc-ratio and L0 gains, the one :func:`choose_auto` picks.

    Without a listed fault of the agent or its neighbours there is nothing to
    judge the candidates by: the structured gain (zero leak at any amplitude).
    The chosen gain is certified like any other; if its LMI certificate fails
    the candidate is replaced by its certified start and the choice is redone.
    """
    w = spec.design
    listed = listed_faults(m, spec.faults)
    s_L, s_start = _improved(spec, m, L0, "structured", max_iterations, kw)
    if not listed:
        L, cert = _certified(m, s_L, L0, baseline, s_start, kw)
        iso = certify_isolation(m, L, w.omega_bar, s_start.mode, s_start.leak_bound, s_start.noise_estimate,
                                AutoChoice("structured", "structured: no listed fault of the agent or its "
                                           "neighbours to judge the candidates by", ()))
        return L, cert, iso
    d_L, _ = _improved(spec, m, L0, "dc-ratio", max_iterations, kw)
    cands = {"structured": [s_L, s_start, s_start.mode], "dc-ratio": [d_L, None, "dc-ratio"],
             "L0": [L0, None, "L0"]}
    ev, sim = spec.evaluation, spec.simulation
    score_kw = dict(headroom=w.headroom, omega_bar=w.omega_bar, step=sim.step, window=ev.window,
                    t_skip=ev.t_skip, run_length=sim.stop_time - ev.t_skip, power=spec.disturbance.power,
                    correlation_time=spec.disturbance.correlation_time, margin=ev.threshold_margin)
    while True:
        scores = [score_candidate(m, cands[k][0], k, cands[k][2], listed, **score_kw) for k in AUTO_ORDER]
        choice = choose_auto(scores)
        L, start, gain_mode = cands[choice.chosen]
        Lc, cert = _certified(m, L, L0, baseline, start, kw)
        if Lc is L:
            break
        cands[choice.chosen][0] = Lc  # the certified fallback: judge it again
    leak = start.leak_bound if start is not None else None
    noise = start.noise_estimate if start is not None else None
    return L, cert, certify_isolation(m, L, w.omega_bar, gain_mode, leak, noise, choice)


def _robust_agent(spec: Spec, m: RelativeModel, L0: np.ndarray, baseline: Certificate, max_iterations: int,
                  kw: dict):
    """design.isolation = "robust": the auto gain moved to the worst case over the uncertainty set's sampled models
    (:mod:`masfdi.design.robust`); delivered only with its certificate, else the auto gain is."""
    from masfdi.design.robust import robust_gain
    L, cert, iso = _auto_agent(spec, m, L0, baseline, max_iterations, kw)
    r = robust_gain(spec, m, L)
    if r.L is L:
        return L, cert, iso
    try:
        rcert = norms.certify(m, r.L, **kw)
    except CertificationError:
        return L, cert, iso
    if not rcert.stable:
        return L, cert, iso
    return r.L, rcert, certify_isolation(m, r.L, spec.design.omega_bar, "robust", None, None, iso.choice)


def design_network(spec: Spec, *, max_iterations: int = MAX_ITERATIONS, executor=None) -> Design:
    """L0 and the certified H2/H- gain of every agent of a spec with its scenario applied.

    Per agent: its relative model, the H2 (Kalman) gain L0 of the filter Riccati equation, then the
    designed gain L by the spec's ``design.isolation`` mode, both certified (stability, H2 norm, H-
    index, signature margin) independently of the solver that produced them. The agents' designs are
    independent: with an ``executor`` they run through it, otherwise one after the other here; the
    result is the same, in agent order. With ``$MASFDI_DESIGN_CACHE`` set to a folder, a design of the
    same spec, iteration limit and masfdi code is loaded from there (re-checked like a design file)
    instead of being computed again, and a new one is saved there; a cache file that cannot be read or
    written only costs the time of designing.

    Parameters
    ----------
    spec : Spec
        The network, with a scenario applied (``spec.for_scenario(...)``).
    max_iterations : int, optional
        Synthesis steps per agent (default 8, ``MAX_ITERATIONS``).
    executor : masfdi.executor.Executor, optional
        Runs the agents' designs (e.g. in worker processes); None designs them here, in turn.

    Returns
    -------
    Design
        The spec and one ``AgentDesign`` per agent, in agent order: the relative model, L, L0, the
        certificates of both and the isolation certificate of L.

    Raises
    ------
    SpecError
        Bad input, named by field: no scenario applied; a run too long to record on this machine
        (``simulation.stop_time``); an agent whose relative model is not detectable, whose filter
        Riccati equation has no stabilising solution or whose L0 is not stabilising; a norm or index
        the solver could not certify; a numerical failure in the design.

    Examples
    --------
    >>> spec = masfdi.load_spec(None).for_scenario("actuator")
    >>> design = masfdi.design_network(spec)
    >>> [a.model.agent for a in design.agents]
    [1, 2, 3, 4]
    >>> design.agent(1).L.shape == design.agent(1).L0.shape
    True
    """
    if spec.scenario is None:
        raise SpecError(spec.source, "scenario", "no scenario applied; apply one first: spec.for_scenario(...)")
    check_run_size(spec)   # the certificates simulate the run's length: one too long to run is refused here
    cached = _cache_file(spec, max_iterations)
    if cached is not None and cached.is_file():
        try:
            return Design(spec, load_design(cached, spec.scenario).agents)
        except DesignFileError:
            pass   # unreadable (another version's, or damaged): design again and replace it
    jobs = [(spec, k, max_iterations) for k in range(len(spec.ids))]
    agents = executor.map(_design_agent, jobs, name="design") if executor is not None else map(_design_agent, jobs)
    design = Design(spec, tuple(agents))
    if cached is not None:
        try:
            save_design(design, cached)
        except OSError:
            pass   # a cache that cannot be written only costs the next design its time
    return design


CACHE_VARIABLE = "MASFDI_DESIGN_CACHE"


def _cache_file(spec: Spec, max_iterations: int) -> Path | None:
    """Where ``$MASFDI_DESIGN_CACHE`` keeps the design of ``spec``, or None without that variable.

    The design is a deterministic function of the spec and of this code, so the key is the spec as its
    design file holds it, the iteration limit and the bytes of masfdi's own modules: a change to any of
    them designs again. The agents' plant and controller FMU tables are left out: the design reads the
    matrices only (a linearised or identified plant's are in the spec by then), and those tables name
    files by their absolute path, which would make a spec in a new folder design again. A cached design
    is loaded like a design file (re-certified, then given the caller's spec, so messages still name the
    user's file)."""
    folder = os.environ.get(CACHE_VARIABLE)
    if not folder:
        return None
    package = Path(__file__).resolve().parents[1]
    data = spec_to_dict(spec)
    data["agents"] = [{k: v for k, v in a.items() if k not in ("plant", "controller")} for a in data["agents"]]
    key = hashlib.sha256(json.dumps({"spec": data, "scenario": spec.scenario,
                                     "max_iterations": max_iterations}, sort_keys=True, default=repr).encode())
    for module in sorted(package.rglob("*.py")):
        key.update(module.read_bytes())
    return Path(folder) / f"design_{key.hexdigest()[:24]}.json"


def _design_agent(job: tuple[Spec, int, int]) -> AgentDesign:
    """The design of agent ``spec.agents[k]``: its relative model, L0, the designed L (per
    ``spec.design.isolation``), both certificates and the isolation certificate of L."""
    spec, k, max_iterations = job
    w = spec.design
    i = spec.ids[k]
    field = f"agents[{k}]"
    m = relative_model(spec, i)
    bad = undetectable_modes(m)
    if bad:
        modes = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in bad)
        # blame the agent whose own matrices hold the unseen mode, not the first observer to read it
        culprits = undetectable_agents(spec, m.members)
        if culprits:
            j = min(culprits)
            own = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in culprits[j])
            raise SpecError(spec.source, f"agents[{spec.ids.index(j)}].A", f"agent {j} has an unstable mode its "
                            f"outputs C do not see ({own}), so the relative model of agent {i} is not detectable "
                            f"(modes not seen by z_{i}: {modes})")
        raise SpecError(spec.source, field, f"relative model of agent {i} is not detectable "
                                            f"(modes not seen by z_{i}: {modes})")
    try:
        _, L0 = filter_riccati(m, w.noise_weight)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SpecError(spec.source, field, f"agent {i}: filter Riccati equation has no "
                                            f"stabilising solution ({exc})") from None
    kw = dict(beta1=w.beta1, beta2=w.beta2, omega_bar=w.omega_bar)
    try:
        baseline = norms.certify(m, L0, **kw)
        if not baseline.stable:
            raise SpecError(spec.source, field, f"agent {i}: the Riccati gain L0 is not stabilising")
        if w.isolation == "auto":
            L, cert, iso = _auto_agent(spec, m, L0, baseline, max_iterations, kw)
        elif w.isolation == "robust":
            L, cert, iso = _robust_agent(spec, m, L0, baseline, max_iterations, kw)
        else:
            L, cert, start = _mode_gain(spec, m, L0, baseline, w.isolation, max_iterations, kw)
            iso = certify_isolation(m, L, w.omega_bar, "dc-ratio" if start is None else start.mode,
                                    None if start is None else start.leak_bound,
                                    None if start is None else start.noise_estimate)
    except CertificationError as exc:
        raise SpecError(spec.source, field, f"agent {i}: {exc}") from None
    except np.linalg.LinAlgError as exc:
        raise SpecError(spec.source, field, f"agent {i}: numerical failure in the design ({exc})") from None
    return AgentDesign(m, L, L0, cert, baseline, iso)


# --------------------------------------------------------------------------- literal Theorem 1

@dataclass(frozen=True)
class LiteralResult:
    """Outcome of the printed Theorem 1: a solver status, never a gain."""

    status: str
    feasible: bool
    detail: str


def theorem1_literal(model: RelativeModel, *, noise_weight: float = 1.0, beta1: float = 1.0,
                     beta2: float = 1.0, margin: float = 1e-6) -> LiteralResult:
    """The LMIs of Theorem 1 as printed, strict inequalities with ``margin``.

    Transcribed with the paper's symbols (𝐀 = A - L0 C̄, 𝐁_f = B_f - L0 D̄_f:
    the printed L0 C̄ has the wrong size), the (1,2) block of (5b) transposed
    to fit, and γ1², γ2² as decision variables g1, g2::

        maximise β2 g2 - β1 g1
        [Q Nᵀ; N P] >= 0,  trace(Q) - g1 + trace(C̄ Y C̄ᵀ) <= 0,
        F = 𝐀P - N C̄ + P𝐀ᵀ - C̄ᵀNᵀ + C̄ᵀC̄ < 0,
        [D̄_fᵀD̄_f - g2 I, (P𝐁_f - N D̄_f + C̄ᵀD̄_f)ᵀ; *, F] > 0,   P > 0.

    F < 0 and F > 0 (the (2,2) block of the last inequality) exclude each
    other, so the problem is infeasible; the function reports the solver's
    status and never returns a gain.
    """
    n, nz = model.n, model.nz
    Y, L0 = filter_riccati(model, noise_weight)
    A = model.A - L0 @ model.C
    Bf = model.Bf - L0 @ model.Df
    C, Df = model.C, model.Df
    nf = Bf.shape[1]
    P = cp.Variable((n, n), symmetric=True)
    Q = cp.Variable((nz, nz), symmetric=True)
    N = cp.Variable((n, nz))
    g1, g2 = cp.Variable(), cp.Variable()
    F = A @ P - N @ C + P @ A.T - C.T @ N.T + C.T @ C
    F = 0.5 * (F + F.T)
    off = (P @ Bf - N @ Df + C.T @ Df).T
    H = cp.bmat([[Df.T @ Df - g2 * np.eye(nf), off], [off.T, F]])
    QN = cp.bmat([[Q, N.T], [N, P]])
    cons = [0.5 * (QN + QN.T) >> 0, cp.trace(Q) - g1 + float(np.trace(C @ Y @ C.T)) <= 0,
            F << -margin * np.eye(n), 0.5 * (H + H.T) >> margin * np.eye(n + nf),
            P >> margin * np.eye(n)]
    problem = cp.Problem(cp.Maximize(beta2 * g2 - beta1 * g1), cons)
    status = str(norms.solve(problem))
    feasible = status == cp.OPTIMAL
    detail = ("the printed Theorem 1 has no solution: (12) needs F < 0, the (2,2) block of (5b) needs F > 0"
              if not feasible else "solver reports a solution although F < 0 and F > 0 exclude each other")
    return LiteralResult(status, feasible, detail)


# --------------------------------------------------------------------------- output

def certificate_summary(cert: Certificate) -> dict:
    """The certificate keys of the ``design --json`` object (inf margin -> null)."""
    return {"stable": bool(cert.stable), "spectral_abscissa": json_number(cert.spectral_abscissa),
            "h2_norm": json_number(cert.h2_norm), "hminus_index": json_number(cert.hminus_index),
            "hminus_band": [float(b) for b in cert.hminus_band],
            "objective": json_number(cert.objective), "signature_margin": json_number(cert.signature_margin)}


def _certificate_record(cert: Certificate) -> dict:
    """What the design file stores: the summary plus the LMI value of the H- index."""
    return {**certificate_summary(cert), "hminus_lmi": json_number(cert.hminus_lmi)}


def _certificates(design: Design, a: AgentDesign) -> tuple[Certificate, Certificate]:
    if a.certificate is not None and a.baseline is not None:
        return a.certificate, a.baseline
    w = design.spec.design
    kw = dict(beta1=w.beta1, beta2=w.beta2, omega_bar=w.omega_bar)
    return norms.certify(a.model, a.L, **kw), norms.certify(a.model, a.L0, **kw)


def _isolation(design: Design, a: AgentDesign) -> IsolationCertificate:
    if a.isolation is not None:
        return a.isolation
    # A design file of an earlier version: the mode is unknown, the transfers are recomputed.
    return certify_isolation(a.model, a.L, design.spec.design.omega_bar, "unknown")


def design_summary(design: Design) -> dict:
    """The JSON object of ``masfdi design --json``: each agent's certified figures and gain.

    An agent entry holds ``agent``, ``neighbors``, the certificate of its gain (``stable``,
    ``spectral_abscissa``, ``h2_norm``, ``hminus_index``, ``hminus_band``, ``objective``,
    ``signature_margin``), the gain itself (``gain``, a list of rows), ``isolation`` and
    ``baseline``. ``signature_margin`` is null when it is infinite (the structure matrix has no
    off-signature entry, e.g. an agent with one neighbour); every other number is finite.
    ``isolation`` holds the recomputed off-signature transfers of the gain
    (``masfdi.design.structure.isolation_summary``). ``hminus_index`` is the grid value (the GKYP
    LMI value is in the design file). ``baseline`` has the keys of the agent entry except ``gain``,
    for L0 (its ``isolation`` is L0's, mode ``L0``). An agent whose certificates are not stored in
    the design is certified here.

    Parameters
    ----------
    design : Design
        A design of ``design_network`` or ``load_design``.

    Returns
    -------
    dict
        ``{"scenario": str, "agents": [one entry per agent, in agent order]}``, ready for
        ``json.dumps``.
    """
    agents = []
    for a in design.agents:
        cert, base = _certificates(design, a)
        head = {"agent": a.model.agent, "neighbors": list(a.model.neighbors)}
        agents.append({**head, **certificate_summary(cert), "gain": a.L.tolist(),
                       "isolation": isolation_summary(_isolation(design, a)),
                       "baseline": {**head, **certificate_summary(base),
                                    "isolation": isolation_summary(certify_isolation(
                                        a.model, a.L0, design.spec.design.omega_bar, "L0"))}})
    return {"scenario": design.spec.scenario, "agents": agents}


def design_to_dict(design: Design) -> dict:
    agents = []
    for a in design.agents:
        cert, base = _certificates(design, a)
        agents.append({"agent": a.model.agent, "neighbors": list(a.model.neighbors),
                       "gain": a.L.tolist(), "L0": a.L0.tolist(),
                       "certificate": _certificate_record(cert), "baseline": _certificate_record(base),
                       "isolation": isolation_summary(_isolation(design, a))})
    return {"format": DESIGN_FORMAT, "scenario": design.spec.scenario,
            "spec": spec_to_dict(design.spec), "agents": agents}


def save_design(design: Design, path: str | Path) -> Path:
    """Write the design to a JSON file that ``load_design`` reads back.

    The file holds the format tag ``masfdi-design/1``, the scenario, the spec (TOML-shaped JSON),
    and per agent the gain, L0, both certificates (with the GKYP LMI value of the H- index) and the
    isolation certificate. It is written atomically, through a temporary file in the same folder:
    a reader never sees a half-written file.

    Parameters
    ----------
    design : Design
        The design to save.
    path : str or Path
        The file to write; its folder is created if missing, an existing file is replaced.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    OSError
        The folder cannot be created or the file cannot be written.
    """
    return write_json(path, design_to_dict(design))


def _certificate_from_dict(d: dict) -> Certificate:
    def num(key, missing):
        v = d.get(key)
        return missing if v is None else float(v)
    return Certificate(stable=bool(d["stable"]), spectral_abscissa=float(d["spectral_abscissa"]),
                       h2_norm=num("h2_norm", math.inf), hminus_index=float(d["hminus_index"]),
                       hminus_lmi=num("hminus_lmi", None), hminus_band=tuple(float(b) for b in d["hminus_band"]),
                       objective=num("objective", -math.inf), signature_margin=num("signature_margin", math.inf))


def _gain(path, field: str, value, shape: tuple[int, int]) -> np.ndarray:
    try:
        L = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise DesignFileError(path, field, "must be a matrix of numbers") from None
    if L.shape != shape:
        raise DesignFileError(path, field, f"expected shape {shape[0]}x{shape[1]}, found "
                                           f"{'x'.join(map(str, L.shape)) or 'a scalar'}")
    if not np.all(np.isfinite(L)):
        raise DesignFileError(path, field, "has NaN or infinite entries")
    return L


# How far a recomputed spectral abscissa may be from the one a design file records: the file holds the
# gain and its certificate as exact doubles, so only another LAPACK's rounding separates them.
ABSCISSA_RTOL = 1e-6


def _check_certified(path, where: str, key: str, name: str, model: RelativeModel, gain: np.ndarray,
                     certificate: Certificate | None) -> None:
    """Refuse a gain that is not the one its certificate was made for (a gain edited, or scaled, after the
    design): the certificate's numbers would be reported for another observer. The spectral abscissa of
    A - L C̄ is recomputed (cheap); the file's other figures stand or fall with it."""
    if certificate is None:
        return
    recorded = certificate.spectral_abscissa
    actual = norms.spectral_abscissa(model, gain)
    if not math.isclose(actual, recorded, rel_tol=ABSCISSA_RTOL, abs_tol=1e-12):
        raise DesignFileError(path, f"{where}.{key}", f"is not the gain its {name} certifies: its spectral abscissa "
                              f"is {actual:.6g}, the {name} says {recorded:.6g}; design again (masfdi design --save)")


def require_scenario(design: "Design", scenario: str, source) -> "Design":
    """``design`` if it is for ``scenario``; else the one line that says it is not."""
    if design.spec.scenario != scenario:
        raise DesignFileError(source, "scenario", f"the design is for {design.spec.scenario!r}, not {scenario!r}")
    return design


def load_design(path: str | Path, scenario: str | None = None) -> Design:
    """A design saved by ``save_design``, checked before it is trusted.

    The spec inside it is validated like a spec file, the file must hold one gain and one L0 per
    agent of that spec, and each gain is re-certified for what a wrong number would break
    silently: the observer A - L C̄ must be stable (the file's own certificate is reported, not
    believed).

    Parameters
    ----------
    path : str or Path
        A design file of ``save_design`` (or ``masfdi design --save``).
    scenario : str, optional
        The scenario the design must be for; None takes the file's.

    Returns
    -------
    Design
        The design, its spec with the file's scenario applied.

    Raises
    ------
    DesignFileError
        Naming the file and the field: the file is missing, unreadable or not JSON; its format is
        not ``masfdi-design/1``; ``scenario``, ``spec`` or ``agents`` is missing; the spec inside is
        invalid; the agents differ from the spec's; a gain or L0 has the wrong shape, NaN or infinite
        entries, or makes the observer unstable; a certificate or isolation entry is malformed; or
        the design is not for ``scenario``.
    """
    path = Path(path)
    data = read_json(path, DesignFileError, "design file")
    if not isinstance(data, dict) or data.get("format") != DESIGN_FORMAT:
        raise DesignFileError(path, "format", f"expected {DESIGN_FORMAT!r}")
    for key in ("scenario", "spec", "agents"):
        if key not in data:
            raise DesignFileError(path, key, "missing")
    if not isinstance(data["spec"], dict):
        raise DesignFileError(path, "spec", "must be an object (a spec as TOML-shaped JSON)")
    try:
        spec = parse_spec(data["spec"], str(path)).for_scenario(data["scenario"])
    except SpecError as exc:
        raise DesignFileError(path, f"spec.{exc.field}" if exc.field != "scenario" else "scenario", exc.problem) from None
    entries = data["agents"]
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise DesignFileError(path, "agents", "must be a list of objects, one per agent")
    listed = [e.get("agent") for e in entries]
    if not all(isinstance(a, int) and not isinstance(a, bool) for a in listed) or sorted(listed) != sorted(spec.ids):
        raise DesignFileError(path, "agents", f"has designs for agents {listed}, but its spec has agents {list(spec.ids)}")
    agents = []
    for k, entry in enumerate(entries):
        m = relative_model(spec, entry["agent"])
        for key in ("gain", "L0"):
            if key not in entry:
                raise DesignFileError(path, f"agents[{k}].{key}", "missing")
        L = _gain(path, f"agents[{k}].gain", entry["gain"], (m.n, m.nz))
        L0 = _gain(path, f"agents[{k}].L0", entry["L0"], (m.n, m.nz))
        for key, gain in (("gain", L), ("L0", L0)):
            abscissa = norms.spectral_abscissa(m, gain)
            if not abscissa < 0:
                raise DesignFileError(path, f"agents[{k}].{key}", f"the observer of agent {m.agent} with this gain "
                                                                  f"is unstable (spectral abscissa {abscissa:.3g})")
        try:
            cert = _certificate_from_dict(entry["certificate"]) if "certificate" in entry else None
            base = _certificate_from_dict(entry["baseline"]) if "baseline" in entry else None
        except (KeyError, TypeError, ValueError) as exc:
            raise DesignFileError(path, f"agents[{k}].certificate", f"is malformed: {exc}") from None
        for key, gain, certificate, name in (("gain", L, cert, "certificate"), ("L0", L0, base, "baseline")):
            _check_certified(path, f"agents[{k}]", key, name, m, gain, certificate)
        try:
            iso = isolation_from_dict(entry["isolation"], m) if "isolation" in entry else None
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DesignFileError(path, f"agents[{k}].isolation", f"is malformed: {exc}") from None
        agents.append(AgentDesign(m, L, L0, cert, base, iso))
    design = Design(spec, tuple(agents))
    return design if scenario is None else require_scenario(design, scenario, path)
