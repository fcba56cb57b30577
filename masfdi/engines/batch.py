"""Many runs of one network at once: the numpy reference (masfdi.engines.reference) with a run axis.

R runs of one design that differ by noise seed, fault pulses and stop time are stepped together:
every state is an (n, R) array (a column per run), the noise of each run comes from the generator
the FMUs use (:class:`masfdi.runtime.BandLimitedNoise`, numpy's PCG64 seeded with (seed, agent),
drawn many samples per call, which gives the same stream), and the windowed RMS, the flags and
Algorithm 1's decisions (:func:`masfdi.runtime.decide` once per distinct pattern,
:class:`masfdi.runtime.Confirmation`'s rule on arrays) are evaluated per run. What is kept is what statistics read: per run and agent the
largest J in the steps in which a flag can be raised (masfdi.evaluation.isolation.armed_maxima), and the steps at which the any-flag alarm and the decision change (from
which :meth:`BatchResult.alarms` and :meth:`BatchResult.decisions` rebuild the recorded signals);
with ``trace=True`` also J, flags and decisions at every step (for tests: O(R · steps) memory).

Why blocks. Stepping R runs with one numpy call per matrix product per step costs a few
microseconds of interpreter per call whatever R is, and a run has some 50 of them per step. The
network is linear up to the windowed RMS, so T steps of it are one affine map: the residuals of a
block and the states at its end are one product of [states at its start, the block's noise
samples, 1] with a lifted matrix built once (per observer, with its members' plants composed in,
so no z is formed; the plants separately). The noise is held for ``ps`` steps, so a block of
T steps has only T / ps noise samples per agent and the lifted product costs about what T
single-step products do, in one call. Faults enter by superposition: a pulse adds
amplitude x (G[k - k1] - G[k - k2]) to the residuals, G being the response to a unit fault step,
computed once per chunk with the same lifted matrices. Everything else (squares, windowed sums,
thresholds, decisions) is elementwise over (R, T) arrays.

Agreement. The lifted products sum the same terms as the step-by-step reference in another order,
so a run's J agrees with :func:`masfdi.engines.reference.simulate` to rounding (tests: below 1e-12 on the
paper's and a generated network, both scenarios, with identical flags and decisions). Results are
deterministic: the same runs in the same chunk give bit-identical values; BLAS may sum a row in
another order when the chunk has another size, so across chunkings runs agree to rounding only.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from masfdi.design.synthesis import Design
from masfdi.errors import SpecError
from masfdi.model.decision_rules import DECISION_RULES
from masfdi.runtime import BandLimitedNoise, RULE_FUNCTIONS, block_margins, first_step, rule_function, steps_per, \
    window_samples, zoh
from masfdi.model.spec import Fault

BLOCK = 100          # steps per lifted block (rounded to a multiple or divisor of the noise's hold)
NOISE_BYTES = 1 << 21  # noise samples drawn ahead per agent: at most this many bytes for all runs
GROUPS = 16          # pulse timings up to which each timing's response is formed once (else gathered per pulse)


@dataclass(frozen=True)
class Run:
    """One run of a batch: its noise seed, the fault pulses switched on in it, its length.

    ``faults`` are the pulses as they act in this run (amplitudes already scaled); ``stop_time``
    None is the spec's.
    """

    seed: int
    faults: tuple[Fault, ...] = ()
    stop_time: float | None = None


# ---------------------------------------------------------------------------- building blocks

def squared_threshold(J_th: float, samples: int) -> float:
    """The largest S with sqrt(S / samples) <= J_th in floating point: J > J_th exactly when S > it.

    J = sqrt(S / samples) is monotone in S (both operations are correctly rounded), so the flag of the
    reference, ``sqrt(S / samples) > J_th``, is one comparison of the windowed sum S. Found by
    bisection over the non-negative doubles in their bit order.
    """
    if not J_th < math.inf:
        return math.inf
    if not math.sqrt(0.0 / samples) <= J_th:
        return -math.inf  # J_th < 0 (or NaN): every S flags, as J >= 0 > J_th
    lo = 0  # bit pattern of 0.0: its J is <= J_th
    hi = np.array(math.inf).view(np.int64).item()
    while hi - lo > 1:  # invariant: J(lo) <= J_th < J(hi)
        mid = (lo + hi) // 2
        S = np.array(mid, dtype=np.int64).view(np.float64).item()
        if math.sqrt(S / samples) <= J_th:
            lo = mid
        else:
            hi = mid
    return np.array(lo, dtype=np.int64).view(np.float64).item()


def unsupported(design: Design) -> str | None:
    """Why the batched engine cannot run ``design``'s network, or None if it can."""
    if design.spec.external:
        return (f"agents {list(design.spec.external)} run on plant FMUs, which the batched engine cannot run "
                "(it simulates the spec's matrices)")
    if design.spec.controlled:
        return (f"agents {list(design.spec.controlled)} have a controller FMU in the loop, which the batched engine "
                "cannot run (it simulates the spec's matrices)")
    ev = design.spec.evaluation
    if design.offsets or design.slopes or design.spec.offset_model != "none" or ev.adaptive_threshold:
        return ("the batched engine has no offset model of the residual and no adaptive threshold "
                "(evaluation.residual_offset, evaluation.adaptive_threshold)")
    stepped = [a.id for a in design.spec.agents if a.u_step is not None]
    if stepped:
        return f"agents {stepped} have an operating-input step (u_step), which the batched engine does not take"
    models = {ad.model.agent: ad.model for ad in design.agents}
    for i in models:
        try:
            Decider(models, i)
        except ValueError as exc:
            return str(exc)
    return None


def _block_length(per_sample: int, window: int, steps: int, requested: int | None) -> tuple[int, int]:
    """(T, q): T steps per block, a multiple or a divisor of the noise hold ``per_sample`` so that every
    block uses the same pattern of q noise samples; by default about :data:`BLOCK`, the window's length
    if that is near (a block that is one window needs no copies in :class:`_Window`)."""
    target = requested or (window if BLOCK // 2 <= window <= 2 * BLOCK else BLOCK)
    target = max(1, min(target, steps))
    if per_sample <= target:
        T = per_sample * max(1, round(target / per_sample))
        return T, T // per_sample
    T = max(d for d in range(1, target + 1) if per_sample % d == 0)
    return T, 1


class _Layout:
    """Columns of the per-block input g = [x of every plant, y of every plant, noise samples, faults, 1]."""

    def __init__(self, agents, q: int):
        pos = 0
        self.x, self.y, self.d, self.f = {}, {}, {}, {}
        for a in agents:
            self.x[a.id] = np.arange(pos, pos + a.n)
            pos += a.n
        for a in agents:
            self.y[a.id] = np.arange(pos, pos + a.ny)
            pos += a.ny
        for a in agents:  # per agent q samples of nd, sample-major: one contiguous slice per agent
            self.d[a.id] = np.arange(pos, pos + q * a.nd)
            pos += q * a.nd
        for a in agents:
            self.f[a.id] = np.arange(pos, pos + a.nf)
            pos += a.nf
        self.one = pos
        self.size = pos + 1

    def plant_columns(self, a) -> np.ndarray:
        return np.concatenate([self.x[a.id], self.y[a.id], self.d[a.id], self.f[a.id], [self.one]])


def _lift_plant(a, Phi, Gam, T: int, q: int, per_sample: int):
    """Affine maps over plant-local columns [x, y, d_0..d_{q-1}, f, 1]: y at the block's steps 0..T-1
    (y_0 is the state) and the state (x, y) after T steps."""
    n, ny, nd, nf, nu = a.n, a.ny, a.nd, a.nf, a.nu
    cols = n + ny + q * nd + nf + 1
    Gu, Gf, Gd = Gam[:, :nu], Gam[:, nu:nu + nf], Gam[:, nu + nf:]
    X = np.zeros((n, cols))
    X[:, :n] = np.eye(n)
    Y = np.zeros((ny, cols))
    Y[:, n:n + ny] = np.eye(ny)
    F = np.zeros((nf, cols))
    F[:, n + ny + q * nd:n + ny + q * nd + nf] = np.eye(nf)
    one = np.zeros(cols)
    one[-1] = 1.0
    ys = []
    for j in range(T):
        ys.append(Y)
        s = j // per_sample if q > 1 else 0
        D = np.zeros((nd, cols))
        D[:, n + ny + s * nd:n + ny + (s + 1) * nd] = np.eye(nd)
        X = Phi @ X + np.outer(Gu @ a.u, one) + Gf @ F + Gd @ D
        Y = a.C @ X + a.Df @ F + a.Dd @ D
    return ys, np.vstack([X, Y])


class Decider:
    """Algorithm 1 of observer i for arrays of flag patterns: the rule's function of :mod:`masfdi.runtime`
    itself (``rule``: its index in RULE_FUNCTIONS), once per distinct pattern (a run's patterns repeat: few
    distinct ones occur), looked up for the rest. A rule that reads the own blocks' margins (the explaining
    rule) reads them only where the pattern alone leaves a tie (its decision without margins is nobody
    although a block fired), step by step there, from the same J as the trace records.

    A pattern is coded as an integer whose bits are i's own fired blocks, then each neighbour's
    (``layout``: [(agent, blocks)]), at most 62 bits.
    """

    BITS = 62

    def __init__(self, models: dict, i: int, budget: int = 0, rule: int = 0):
        m = models[i]
        self.models = models
        self.budget = int(budget)  # decide's max_mismatched_blocks: 0 is the paper's exact rule
        self.rule = rule_function(rule)
        self.reads_margins = RULE_FUNCTIONS[rule] != "decide"
        self.layout = [(i, len(m.neighbors))] + [(j, len(models[j].neighbors)) for j in m.neighbors]
        self.bits = sum(nb for _, nb in self.layout)
        if self.bits > self.BITS:
            raise ValueError(f"agent {i} reads {self.bits} pattern blocks (its own and its neighbours'); "
                             f"the batched engine codes at most {self.BITS}")
        self.keys = np.zeros(0, np.int64)
        self.values = np.zeros(0, np.int64)

    def patterns(self, code: int) -> dict:
        """The argument of :func:`masfdi.runtime.decide` that ``code`` stands for."""
        out, pos = {}, 0
        for agent, nb in self.layout:
            out[agent] = (self.models[agent].members, np.array([(code >> (pos + b)) & 1 for b in range(nb)], bool))
            pos += nb
        return out

    def codes(self, fired: dict, fired_last: dict) -> np.ndarray:
        """Codes of a block from the agents' fired blocks (T, blocks, R): i's own at each step, its
        neighbours' one step earlier (``fired_last``: their last step of the block before)."""
        i = self.layout[0][0]
        T, _, R = fired[i].shape
        codes = np.zeros((T, R), np.int64)
        bit = 0
        for agent, nb in self.layout:
            B = fired[agent] if agent == i else np.concatenate([fired_last[agent][None], fired[agent][:-1]], axis=0)
            for blk in range(nb):
                codes |= B[:, blk].astype(np.int64) << bit
                bit += 1
        return codes

    def __call__(self, codes: np.ndarray, J=None, J_th: float = math.inf) -> np.ndarray:
        """The agent the rule names for each code (0 for code 0: nothing fired); ``J`` (T, nz, R) at the same
        steps as ``codes`` (T, R): the own windowed RMS, read by a rule that breaks ties by the margins."""
        out = np.zeros(codes.shape, dtype=np.int64)
        where = np.flatnonzero(codes)
        if not where.size:
            return out
        c = codes.ravel()[where]
        new = np.setdiff1d(np.unique(c), self.keys)
        if new.size:
            keys = np.concatenate([self.keys, new])
            values = np.concatenate([self.values, [self.rule(self.patterns(int(v)), self.budget, None) for v in new]])
            order = np.argsort(keys)
            self.keys, self.values = keys[order], values[order].astype(np.int64)
        out.ravel()[where] = self.values[np.searchsorted(self.keys, c)]
        if self.reads_margins and J is not None:
            i, ny = self.layout[0][0], self.models[self.layout[0][0]].ny
            for t, r in np.argwhere((out == 0) & (codes != 0)):
                margins = {i: block_margins(J[t, :, r], J_th, ny)}
                out[t, r] = self.rule(self.patterns(int(codes[t, r])), self.budget, margins)
        return out


class _Lazy:
    """J = sqrt(S / W) at one (step, run) when read (as the trace records it): the margins are needed at ties
    only."""

    def __init__(self, S: np.ndarray, W: int):
        self.S, self.W = S, W

    def __getitem__(self, index):
        return np.sqrt(self.S[index] / self.W)


class _Confirm:
    """:class:`masfdi.runtime.Confirmation` for R runs at once (the same update, as arrays)."""

    def __init__(self, runs: int, steps: int):
        self.steps = max(1, int(steps))
        self.value = np.zeros(runs, dtype=np.int64)
        self.candidate = np.zeros(runs, dtype=np.int64)
        self.count = np.zeros(runs, dtype=np.int64)

    def update(self, c: np.ndarray) -> np.ndarray:
        """Decisions for the candidates c (T, R) of one block."""
        out = np.repeat(self.value[None, :], c.shape[0], axis=0)
        still = ~(c != self.value[None, :]).any(axis=0)
        self.count[still] = 0  # c == value throughout: the first step resets the count, nothing else moves
        moving = np.flatnonzero(~still)
        if not moving.size:
            return out
        v, cand, n = self.value[moving], self.candidate[moving], self.count[moving]
        cm = c[:, moving]
        for j in range(c.shape[0]):
            cj = cm[j]
            same = cj == v
            new = ~same & (cj != cand)
            cand = np.where(new, cj, cand)
            n = np.where(same, 0, np.where(new, 0, n) + 1)
            fire = ~same & (n >= self.steps)
            v = np.where(fire, cj, v)
            n = np.where(fire, 0, n)
            out[j, moving] = v
        self.value[moving], self.candidate[moving], self.count[moving] = v, cand, n
        return out


def _running_sums(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix and suffix sums along axis 1, one vector addition per position (numpy's cumsum along an
    axis that is not the last runs strided and is several times slower; the sums are the same)."""
    prefix, suffix = np.empty_like(E), np.empty_like(E)
    W = E.shape[1]
    prefix[:, 0], suffix[:, W - 1] = E[:, 0], E[:, W - 1]
    for p in range(1, W):
        np.add(prefix[:, p - 1], E[:, p], out=prefix[:, p])
        np.add(suffix[:, W - p], E[:, W - 1 - p], out=suffix[:, W - 1 - p])
    return prefix, suffix


class _Window:
    """Sums of the last W squares per step, without cancellation: time is cut into aligned chunks of W
    steps and the window ending at position p of chunk c is the suffix of chunk c-1 after p plus the
    prefix of chunk c up to p, two sums of non-negative terms (a running sum that adds the new square
    and subtracts the old would carry the rounding of every square since the start). Arrays are
    (time, channel, run)."""

    def __init__(self, runs: int, W: int, nz: int):
        self.W = W
        self.pending = np.zeros((0, nz, runs))     # squares of the current chunk so far
        self.suffix = np.zeros((W, nz, runs))      # suffix sums of the last complete chunk

    def push(self, Q: np.ndarray) -> np.ndarray:
        """Window sums at the T steps of Q (T, nz, R), the squares that follow the ones pushed before."""
        T, nz, R = Q.shape
        W = self.W
        p0 = self.pending.shape[0]
        if p0 == 0 and T == W:  # a block is a chunk (the default layout): no copies
            S, suffix = _running_sums(Q[None])
            S, suffix = S[0], suffix[0]
            S[:W - 1] += self.suffix[1:]
            self.suffix = suffix
            return S
        E = np.concatenate([self.pending, Q], axis=0) if p0 else Q
        L = p0 + T
        chunks = -(-L // W)
        if chunks * W > L:
            E = np.concatenate([E, np.zeros((chunks * W - L, nz, R))], axis=0)
        E = E.reshape(chunks, W, nz, R)
        prefix, suffix = _running_sums(E)
        before = np.zeros_like(E)  # suffix of the previous chunk after each position
        before[0, :W - 1] = self.suffix[1:]
        before[1:, :W - 1] = suffix[:-1, 1:]
        S = (prefix + before).reshape(chunks * W, nz, R)[p0:L]
        full = L // W
        if full:
            self.suffix = suffix[full - 1].copy()
        self.pending = E.reshape(chunks * W, nz, R)[full * W:L].copy()
        return S


# ---------------------------------------------------------------------------- the network, lifted

class Network:
    """A design's network prepared for batches: the lifted block matrices, thresholds and decision tables.

    ``thresholds`` maps agent -> J_th (missing agents never flag, as in the reference).
    ``max_mismatched_blocks``: agent -> the decision rule's block budget, ``decision_rule``: agent -> its
    function's index in masfdi.runtime.RULE_FUNCTIONS (default: the spec's rule, as in
    :func:`masfdi.engines.reference.simulate`). ``block``: steps per block (default :data:`BLOCK`, rounded to the
    noise hold). A network with plant FMUs of the user's is refused (SpecError): its plants are not the
    spec's matrices.
    """

    def __init__(self, design: Design, thresholds: dict[int, float] | None = None, *, block: int | None = None,
                 max_mismatched_blocks: dict[int, int] | None = None, decision_rule: dict[int, int] | None = None):
        spec = design.spec
        if spec.external or spec.controlled:
            first = next(a for a in spec.agents if a.plant is not None or a.controller is not None)
            where = first.plant.where if first.plant is not None else first.controller.where
            raise SpecError(spec.source, f"{where}.fmu", unsupported(design) + ": co-simulate them "
                            "with the fmpy master (or libcosim)")
        self.design = design
        self.h = h = spec.simulation.step
        self.per_sample = steps_per(spec.disturbance.correlation_time, h, "disturbance.correlation_time")
        self.window = window_samples(spec.evaluation.window, h)
        if self.window < 1:
            raise ValueError(f"evaluation.window ({spec.evaluation.window:g} s) is shorter than one step ({h:g} s)")
        self.confirm = steps_per(spec.evaluation.confirm_time, h, "evaluation.confirm_time")
        self.armed_from = first_step(spec.evaluation.t_skip, h)  # the first step whose flags count
        self.T, self.q = _block_length(self.per_sample, self.window, int(round(spec.simulation.stop_time / h)),
                                       block)
        self.agents = spec.agents
        self.ids = spec.ids
        thresholds = thresholds or {}
        self.J_th = {i: float(thresholds.get(i, math.inf)) for i in self.ids}
        self.S_th = {i: squared_threshold(v, self.window) for i, v in self.J_th.items()}
        self.layout = lay = _Layout(spec.agents, self.q)
        T, q = self.T, self.q

        # Plants: per agent the y it shows at each step of a block (plant-local columns) and its state map.
        self.plants = {}
        plant_y = {}
        for a in spec.agents:
            Phi, Gam = zoh(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
            ys, M = _lift_plant(a, Phi, Gam, T, q, self.per_sample)
            cols = lay.plant_columns(a)
            self.plants[a.id] = {"agent": a, "cols": cols, "map": M, "fmap": M}
            plant_y[a.id] = (cols, ys)

        # Observers: residuals of the block's T steps and the state after it, over [xhat, the members' columns].
        self.models = {ad.model.agent: ad.model for ad in design.agents}
        self.observers = {}
        for ad in design.agents:
            m = ad.model
            Phi, Gam = zoh(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
            nu = m.Bu.shape[1]
            uN = np.concatenate([spec.agent(j).u for j in m.members])
            cols = np.unique(np.concatenate([plant_y[j][0] for j in m.members]))
            where = {c: k for k, c in enumerate(cols)}
            width = m.n + cols.size

            def embed(member, j):
                pc, ys = plant_y[member]
                E = np.zeros((ys[j].shape[0], width))
                E[:, [m.n + where[c] for c in pc]] = ys[j]
                return E

            one = np.zeros(width)
            one[m.n + where[lay.one]] = 1.0
            Xh = np.zeros((m.n, width))
            Xh[:, :m.n] = np.eye(m.n)
            rows = []
            for j in range(T):
                own = embed(m.agent, j)
                z = np.vstack([own - embed(nb, j) for nb in m.neighbors])
                rows.append(z - m.C @ Xh)
                Xh = Phi @ Xh + np.outer(Gam[:, :nu] @ uN, one) + Gam[:, nu:] @ z
            O = np.vstack([Xh] + rows)  # xhat first: out[:n] is the next state, out[n:] the residuals
            self.observers[m.agent] = {"model": m, "cols": cols, "fmap": O}
        budget = {i: spec.evaluation.block_budget for i in spec.ids}
        budget.update(max_mismatched_blocks or {})
        code = {i: DECISION_RULES[spec.evaluation.decision_rule].code for i in spec.ids}
        code.update(decision_rule or {})
        self.deciders = {i: Decider(self.models, i, budget[i], code[i]) for i in self.observers}

        # Runs without fault columns: drop them from the maps (the faults enter by superposition).
        fcols = np.concatenate([lay.f[a.id] for a in spec.agents])
        self._no_f = np.setdiff1d(np.arange(lay.size), fcols)
        for p in self.plants.values():
            keep = ~np.isin(p["cols"], fcols)
            p["map"], p["ncols"] = np.ascontiguousarray(p["fmap"][:, keep]), p["cols"][keep]
        for o in self.observers.values():
            keep = np.concatenate([np.ones(o["model"].n, bool), ~np.isin(o["cols"], fcols)])
            o["map"], o["ncols"] = np.ascontiguousarray(o["fmap"][:, keep]), o["cols"][~np.isin(o["cols"], fcols)]
        self._responses: dict = {}

    # ------------------------------------------------------------------ unit fault responses

    def fault_responses(self, steps: int) -> dict[tuple[int, int], np.ndarray]:
        """(observer i, agent a) -> G (steps + 1, nz_i, nf_a): i's residual at step m of a run in which agent
        a's fault channels are 1 from step 0 on (entering the step-0 update, not y_0), everything else 0."""
        if self._responses.get("steps", -1) >= steps:
            return self._responses["G"]
        lay, T = self.layout, self.T
        channels = [(a.id, c) for a in self.agents for c in range(a.nf)]
        runs = len(channels)
        g = np.zeros((lay.size, runs))
        for r, (a, c) in enumerate(channels):
            g[lay.f[a][c], r] = 1.0
        xhat = {i: np.zeros((o["model"].n, runs)) for i, o in self.observers.items()}
        blocks = -(-(steps + 1) // T)
        res = {i: np.empty((blocks * T, o["model"].nz, runs)) for i, o in self.observers.items()}
        for b in range(blocks):
            for i, o in self.observers.items():
                n = o["model"].n
                out = o["fmap"] @ np.concatenate([xhat[i], g[o["cols"]]], axis=0)
                xhat[i] = out[:n]
                res[i][b * T:(b + 1) * T] = out[n:].reshape(T, -1, runs)
            new = {j: p["fmap"] @ g[p["cols"]] for j, p in self.plants.items()}
            for j, v in new.items():
                a = self.plants[j]["agent"]
                g[lay.x[j]], g[lay.y[j]] = v[:a.n], v[a.n:]
        G = {}
        for i, o in self.observers.items():
            for a in o["model"].members:
                rows = [r for r, (b, _) in enumerate(channels) if b == a]
                G[(i, a)] = np.ascontiguousarray(res[i][:steps + 1][:, :, rows])
        self._responses = {"steps": steps, "G": G}
        return G

    # ------------------------------------------------------------------ a batch

    def run(self, runs, *, trace: bool = False) -> "BatchResult":
        """Simulate ``runs`` (a sequence of :class:`Run`) together. Arrays inside are (time, channel, run)."""
        runs = tuple(runs)
        if not runs:
            raise ValueError("need at least one run")
        self._check_fault_agents(runs)
        spec, h, T, W = self.design.spec, self.h, self.T, self.window
        stops = np.array([int(round((spec.simulation.stop_time if r.stop_time is None else r.stop_time) / h))
                          for r in runs])
        steps = int(stops.max())
        noise = _NoiseBuffer(self.agents, spec.disturbance, runs, self.q)
        pulses, f0 = self._fault_pulses(runs)
        G = self.fault_responses(-(-steps // T) * T) if pulses else {}   # every block adds all of its T steps
        g = self._initial_inputs(len(runs), f0, noise.buf)
        maxS, bad, events, rec = self._step_blocks(g, noise, pulses, G, stops, trace)
        # sqrt(max S / W) is the max of sqrt(S / W): both operations are monotone. NaN: no step counted.
        maxima = {i: np.where(v == -np.inf, np.nan, np.sqrt(np.where(v == -np.inf, 0.0, v) / W))
                  for i, v in maxS.items()}
        trace_out = None
        if trace:
            trace_out = {i: {"J": t["J"][:steps + 1].transpose(2, 0, 1), "flag": t["flag"][:steps + 1].transpose(2, 0, 1),
                             "decision": t["decision"][:steps + 1].T} for i, t in rec.items()}
        obs = self.observers
        return BatchResult(runs, h, stops, {i: obs[i]["model"].nz for i in obs}, maxima,
                           {i: {key: _collect(v, len(runs)) for key, v in e.items()} for i, e in events.items()},
                           {i: v for i, v in bad.items()}, trace_out)

    def _check_fault_agents(self, runs: tuple[Run, ...]) -> None:
        ids = {a.id for a in self.agents}
        for r in runs:
            for f in r.faults:
                if f.agent not in ids:
                    raise ValueError(f"a fault of run seed {r.seed} names agent {f.agent}, not in the network")

    def _fault_pulses(self, runs: tuple[Run, ...]) -> tuple[dict[int, "_Pulses"], dict[int, np.ndarray]]:
        """(agent -> its pulses in the batch, agent -> f at t = 0 per run): a pulse's start and stop step; f at
        t = 0 enters y_0 (the reference's initial output)."""
        spec, h = self.design.spec, self.h
        pulses = {}  # agent -> (run index, k1, k2, vector) arrays
        f0 = {a.id: np.zeros((a.nf, len(runs))) for a in self.agents}
        for r, run in enumerate(runs):
            for f in run.faults:
                a = spec.agent(f.agent)
                k1, k2 = first_step(f.start, h), first_step(f.stop, h)
                if k2 <= k1:
                    continue
                v = f.vector(a.nf)
                pulses.setdefault(a.id, []).append((r, k1, k2, v))
                if k1 == 0:
                    f0[a.id][:, r] = f0[a.id][:, r] + v
        return {a: _Pulses(ps) for a, ps in pulses.items()}, f0

    def _initial_inputs(self, R: int, f0: dict[int, np.ndarray], noise: dict[int, np.ndarray]) -> np.ndarray:
        """The per-run input of the first block without fault columns: the states x0, y_0 and the constant 1."""
        lay = self.layout
        g = np.zeros((lay.size, R))
        g[lay.one] = 1.0
        for a in self.agents:
            x0 = np.repeat(a.x0[:, None], R, axis=1)
            g[lay.x[a.id]] = x0
            g[lay.y[a.id]] = a.C @ x0 + a.Df @ f0[a.id] + a.Dd @ noise[a.id][0]
        return g[self._no_f]

    def _input_columns(self):
        """Rows of the per-run input without fault columns: each observer's, each plant's, and per agent its x, y
        and d."""
        lay = self.layout
        col = np.full(lay.size, -1)
        col[self._no_f] = np.arange(self._no_f.size)
        return ({i: col[o["ncols"]] for i, o in self.observers.items()},
                {j: col[p["ncols"]] for j, p in self.plants.items()},
                {a.id: col[lay.x[a.id]] for a in self.agents},
                {a.id: col[lay.y[a.id]] for a in self.agents},
                {a.id: col[lay.d[a.id]] for a in self.agents})

    def _step_blocks(self, g: np.ndarray, noise: "_NoiseBuffer", pulses: dict, G: dict, stops: np.ndarray,
                     trace: bool):
        """Step the batch block by block: (per observer the largest S counted, the first non-finite step, the
        alarm and decision changes, and with ``trace`` J, flags and decisions at every step)."""
        T, q, R, W = self.T, self.q, stops.size, self.window
        steps = int(stops.max())
        blocks = -(-steps // T)
        same_length = bool((stops == steps).all())
        cols, pcols, xcol, ycol, dcol = self._input_columns()
        obs = self.observers
        xhat = {i: np.zeros((o["model"].n, R)) for i, o in obs.items()}
        windows = {i: _Window(R, W, o["model"].nz) for i, o in obs.items()}
        confirm = {i: _Confirm(R, self.confirm) for i in obs}
        deciders = self.deciders
        fired_last = {i: np.zeros((len(o["model"].neighbors), R), bool) for i, o in obs.items()}
        alarm_last = {i: np.zeros(R, bool) for i in obs}
        decision_last = {i: np.zeros(R, np.int64) for i in obs}
        maxS = {i: np.full(R, -np.inf) for i in obs}
        bad = {i: np.full(R, -1) for i in obs}
        events = {i: {"alarm": [], "decision": []} for i in obs}
        rec = self._trace_buffers(blocks * T + 1, R) if trace else None
        zero_c = np.zeros((T, R), np.int64)
        for b in range(blocks):
            k0 = b * T
            k = k0 + np.arange(T)
            o0 = noise.offset(k0 // self.per_sample)
            for a in self.agents:
                g[dcol[a.id]] = noise.buf[a.id][o0:o0 + q].reshape(-1, R)
            flag_on = k >= self.armed_from   # the steps whose flags count; the maxima are over them too
            counted = flag_on.copy()
            if same_length:
                counted &= k < steps
            else:
                counted = counted[:, None] & (k[:, None] < stops[None, :])

            fired, alarms, sums = {}, {}, {}
            for i, o in obs.items():
                m = o["model"]
                out = o["map"] @ np.concatenate([xhat[i], g[cols[i]]], axis=0)
                xhat[i] = out[:m.n]
                r = out[m.n:].reshape(T, m.nz, R)
                for a in m.members:
                    if a in pulses:
                        pulses[a].add(r, G[(i, a)], k)
                S = sums[i] = windows[i].push(np.square(r, out=r))
                Smax = S.max(axis=1)                                 # (T, R)
                if same_length:
                    if counted.any():
                        maxS[i] = np.maximum(maxS[i], Smax[counted].max(axis=0))
                else:
                    maxS[i] = np.maximum(maxS[i], np.where(counted, Smax, -np.inf).max(axis=0))
                if not np.isfinite(Smax).all():
                    nf = ~np.isfinite(Smax) & (k[:, None] < stops[None, :])
                    hit = nf.any(axis=0) & (bad[i] < 0)
                    bad[i][hit] = k0 + 1 + nf[:, hit].argmax(axis=0)
                F = S > self.S_th[i]
                F[~flag_on] = False
                fired[i] = F.reshape(T, len(m.neighbors), m.ny, R).any(axis=2)   # (T, blocks, R)
                alarms[i] = fired[i].any(axis=1)                                   # (T, R)
                if trace:
                    rec[i]["J"][k0 + 1:k0 + T + 1] = np.sqrt(S / W)
                    rec[i]["flag"][k0 + 1:k0 + T + 1] = F
            for i, o in obs.items():
                c = zero_c
                dec = deciders[i]
                if fired[i].any() or any(fired_last[j].any() or fired[j].any() for j, _ in dec.layout[1:]):
                    c = dec(dec.codes(fired, fired_last), _Lazy(sums[i], W) if dec.reads_margins else None,
                            self.J_th[i])
                d = confirm[i].update(c)
                _changes(events[i]["alarm"], alarm_last[i], alarms[i], k0 + 1)
                _changes(events[i]["decision"], decision_last[i], d, k0 + 1)
                alarm_last[i], decision_last[i] = alarms[i][-1], d[-1]
                if trace:
                    rec[i]["decision"][k0 + 1:k0 + T + 1] = d
            for i in obs:
                fired_last[i] = fired[i][-1]
            new = {j: p["map"] @ g[pcols[j]] for j, p in self.plants.items()}
            for j, v in new.items():
                n = self.plants[j]["agent"].n
                g[xcol[j]], g[ycol[j]] = v[:n], v[n:]
        return maxS, bad, events, rec

    def _trace_buffers(self, rows: int, R: int) -> dict[int, dict[str, np.ndarray]]:
        return {i: {"J": np.zeros((rows, o["model"].nz, R)), "flag": np.zeros((rows, o["model"].nz, R), bool),
                    "decision": np.zeros((rows, R), np.int64)} for i, o in self.observers.items()}


class _NoiseBuffer:
    """Each run's own noise generators (the FMUs'), drawn many samples per call into a buffer per agent:
    ``buf[agent]`` (span samples, nd, R), from sample ``first`` on."""

    def __init__(self, agents, disturbance, runs: tuple[Run, ...], q: int):
        self.agents, self.q = agents, q
        self.generators = {a.id: [BandLimitedNoise(disturbance.power, disturbance.correlation_time, r.seed, a.id, a.nd)
                                  for r in runs] for a in agents}
        self.span = max(q, (NOISE_BYTES // (8 * len(runs) * max(a.nd for a in agents))) // q * q)
        self.buf: dict[int, np.ndarray] = {}
        self._fill(0)

    def _fill(self, sample: int) -> None:
        self.first = sample
        for a in self.agents:
            self.buf[a.id] = np.stack([gen.take(self.span) for gen in self.generators[a.id]], axis=2)

    def offset(self, sample: int) -> int:
        """Where the q samples from ``sample`` on are in ``buf`` (drawing the next span first if they are past it)."""
        if sample + self.q > self.first + self.span:
            self._fill(self.first + self.span)
        return sample - self.first


class _Pulses:
    """The fault pulses of one agent in a batch, and their effect on an observer's residuals by superposition."""

    def __init__(self, pulses: list[tuple[int, int, int, np.ndarray]]):
        self.rows = np.array([p[0] for p in pulses])
        self.k1 = np.array([p[1] for p in pulses])
        self.k2 = np.array([p[2] for p in pulses])
        self.v = np.array([p[3] for p in pulses]).reshape(len(pulses), -1)
        timing, self.group = np.unique(np.column_stack([self.k1, self.k2]), axis=0, return_inverse=True)
        self.group = self.group.ravel()
        self.timings = [tuple(int(x) for x in t) for t in timing]
        self.unique_rows = np.unique(self.rows).size == self.rows.size

    def add(self, r: np.ndarray, G: np.ndarray, k: np.ndarray) -> None:
        """Add v (G[k - k1] - G[k - k2]) to the residuals r (T, nz, R) of the block of steps k, from the step
        after each pulse starts (before it the reference's fault input is 0, not 0 x v, which a NaN
        amplitude would tell apart). G[0] = 0 exactly: at lag 0 no input has reached r yet."""
        L = G.shape[0] - 1
        if len(self.timings) <= GROUPS:  # pulses that share their timing share the response: one product each
            for g, (k1, k2) in enumerate(self.timings):
                if k1 >= k[-1]:
                    continue
                members = np.flatnonzero(self.group == g)
                resp = G[np.clip(k - k1, 0, L)] - G[np.clip(k - k2, 0, L)]            # (T, nz, nf)
                T, nz, nf = resp.shape
                add = (resp.reshape(T * nz, nf) @ self.v[members].T).reshape(T, nz, members.size)
                add[:max(0, k1 + 1 - k[0])] = 0.0
                self._into(r, self.rows[members], add)
            return
        live = self.k1 < k[-1]
        if not live.any():
            return
        rows, k1, k2, v = self.rows[live], self.k1[live], self.k2[live], self.v[live]
        lag1 = k[:, None] - k1[None, :]                         # (T, P)
        resp = G[np.clip(lag1, 0, L)] - G[np.clip(k[:, None] - k2[None, :], 0, L)]   # (T, P, nz, nf)
        add = np.einsum("tpzf,pf->tzp", resp, v)
        before_t, before_p = np.nonzero(lag1 <= 0)
        add[before_t, :, before_p] = 0.0
        self._into(r, rows, add)

    def _into(self, r, rows, add):
        if self.unique_rows:
            r[:, :, rows] += add
        else:  # a run with two pulses of this agent
            for n, row in enumerate(rows):
                r[:, :, row] += add[:, :, n]


def _changes(store: list, last: np.ndarray, values: np.ndarray, start: int) -> None:
    """Append (run, recorded index, new value) wherever ``values`` (T, R) differs from the step before."""
    prev = np.concatenate([last[None], values[:-1]], axis=0)
    steps, runs = np.nonzero(values != prev)
    if runs.size:
        store.append((runs, start + steps, values[steps, runs]))


def _collect(store: list, R: int):
    if not store:
        empty = np.zeros(0, np.int64)
        return np.zeros(R + 1, np.int64), empty, empty
    runs = np.concatenate([s[0] for s in store])
    steps = np.concatenate([s[1] for s in store])
    values = np.concatenate([s[2] for s in store]).astype(np.int64)
    order = np.lexsort((steps, runs))
    runs, steps, values = runs[order], steps[order], values[order]
    return np.searchsorted(runs, np.arange(R + 1)), steps, values


@dataclass
class BatchResult:
    """What a batch keeps per run (index n of ``runs``); recorded samples 0..``steps[n]`` as in the reference.

    ``maxima[i][n]``: max_m J_i[m] over the steps in which a flag can be raised (those from
    runtime.first_step(t_skip)), NaN if J was not finite there.
    ``nonfinite[i][n]``: the first recorded index with a non-finite J of agent i, -1 if none.
    """

    runs: tuple[Run, ...]
    step: float
    steps: np.ndarray
    sizes: dict[int, int]
    maxima: dict[int, np.ndarray]
    events: dict[int, dict]
    nonfinite: dict[int, np.ndarray]
    trace: dict | None = field(default=None, repr=False)

    def time(self, n: int) -> np.ndarray:
        return np.arange(int(self.steps[n]) + 1) * self.step

    def _signal(self, n: int, agent: int, key: str) -> np.ndarray:
        offsets, steps, values = self.events[agent][key]
        at, to = steps[offsets[n]:offsets[n + 1]], values[offsets[n]:offsets[n + 1]]
        last = int(self.steps[n]) + 1
        keep = at < last
        edges = np.concatenate([[0], at[keep], [last]])
        return np.repeat(np.concatenate([[0], to[keep]]), np.diff(edges))

    def alarms(self, n: int, agent: int) -> np.ndarray:
        """Any flag of ``agent`` at every recorded step of run n."""
        return self._signal(n, agent, "alarm").astype(bool)

    def decisions(self, n: int, agent: int) -> np.ndarray:
        """The agent ``agent`` names at every recorded step of run n (0: nobody)."""
        return self._signal(n, agent, "decision")

    def failure(self, n: int, from_row: int = 0) -> str | None:
        """Why run n is not a result (a J that is not finite in its recorded rows from ``from_row`` on), as the
        campaign and the calibration report it; None if it is. (A non-finite J stays so: it feeds back.)"""
        for i, first in self.nonfinite.items():
            if first[n] >= 0:
                return f"agent{i}_observer: J is not finite from t = {float(max(first[n], from_row) * self.step):.6g} s"
        return None


def simulate_batch(design: Design, runs, *, thresholds: dict[int, float] | None = None, trace: bool = False,
                   block: int | None = None, max_mismatched_blocks: dict[int, int] | None = None,
                   decision_rule: dict[int, int] | None = None) -> BatchResult:
    """:class:`Network` (design, thresholds, ...) run on ``runs``."""
    return Network(design, thresholds, block=block, max_mismatched_blocks=max_mismatched_blocks,
                   decision_rule=decision_rule).run(runs, trace=trace)


CHUNK = 500  # runs per batch where many are run: ~50 MB of arrays for the paper network


def chunks(items: list, size: int = CHUNK) -> list[list]:
    """``items`` cut into consecutive pieces of at most ``size``, as evenly as that allows (a fixed function of
    the list: which runs share a chunk must not depend on how many workers there are)."""
    if size < 1:
        raise ValueError(f"chunk size must be >= 1, got {size}")
    count = -(-len(items) // size)
    bounds = np.linspace(0, len(items), count + 1).round().astype(int) if count else [0]
    return [items[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _maxima_job(job) -> dict[int, np.ndarray]:
    design, seeds, stop_time = job
    res = simulate_batch(design, [Run(s, (), stop_time) for s in seeds])
    armed_row = first_step(design.spec.evaluation.t_skip, design.spec.simulation.step) + 1
    for n in range(len(seeds)):
        why = res.failure(n, armed_row)
        if why:
            raise ValueError(why)
    return res.maxima


def fault_free_maxima(design: Design, seeds, *, stop_time: float | None = None, executor=None,
                      workers: int | None = None, progress=None, chunk: int | None = None) -> dict[int, np.ndarray]:
    """Per agent, one value per seed: the largest J of a fault-free run in the steps in which a flag can be
    raised (what :func:`masfdi.evaluation.isolation.armed_maxima` reads off a co-simulation; ValueError if it is not
    finite, as there), in chunks of ``chunk`` (default :data:`CHUNK`) runs through ``executor`` or
    ``workers`` processes (:func:`masfdi.executor.run_jobs`; default: one per core and chunk, so a single
    chunk runs in this process)."""
    from masfdi.executor import run_jobs
    seeds = [int(s) for s in seeds]
    if not seeds:
        return {i: np.zeros(0) for i in design.spec.ids}
    jobs = [(design, part, stop_time) for part in chunks(seeds, chunk or CHUNK)]
    parts = run_jobs(_maxima_job, jobs, executor=executor, workers=workers or min(len(jobs), os.cpu_count() or 1),
                     progress=progress, name="batch-maxima")
    return {i: np.concatenate([p[i] for p in parts]) for i in design.spec.ids}


__all__ = ["Run", "Network", "BatchResult", "simulate_batch", "fault_free_maxima", "chunks", "squared_threshold",
           "unsupported", "Decider", "BLOCK", "CHUNK"]
