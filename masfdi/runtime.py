"""Numerics shared by the FMUs and the in-process reference simulation.

This file is copied verbatim into the resources of every FMU, where it runs in
whatever Python the importing tool provides: it may use numpy only (no scipy,
no masfdi, no relative imports). Keeping one copy of these few functions is
what makes the FMUs and the reference agree to rounding.
"""
import math

import numpy as np

_PADE6 = (1.0, 1.0 / 2, 5.0 / 44, 1.0 / 66, 1.0 / 792, 1.0 / 15840, 1.0 / 665280)


def expm(M):
    """Matrix exponential by scaling and squaring with a [6/6] Padé approximant.

    With ||M/2^s||_1 <= 1/2 the Padé truncation error is below 1e-18, so the
    result agrees with scipy.linalg.expm to rounding for the well-scaled
    matrices of a communication step.
    """
    M = np.asarray(M, dtype=float)
    norm = np.linalg.norm(M, 1) if M.size else 0.0
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    X = M / 2.0 ** s
    eye = np.eye(M.shape[0])
    power, num, den = eye, _PADE6[0] * eye, _PADE6[0] * eye
    for k, c in enumerate(_PADE6[1:], start=1):
        power = power @ X
        num = num + c * power
        den = den + ((-1) ** k) * c * power
    E = np.linalg.solve(den, num)
    for _ in range(s):
        E = E @ E
    return E


def zoh(A, B, h):
    """Exact discretisation with inputs held over [t, t+h): x+ = Phi x + Gamma u."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * h)
    return E[:n, :n].copy(), E[:n, n:].copy()


def steps_per(duration, h, what):
    """Whole number of steps of size h in duration; ValueError if it is not one."""
    ratio = duration / h
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"{what} ({duration:g} s) is not a whole multiple of the step size ({h:g} s)")
    return k


GRID_TOLERANCE = 1e-9  # relative: a time this close to a grid point k*h is on it


def first_step(t0, h):
    """The first step k >= 0 whose time k*h has reached t0 (k*h >= t0, a time within
    GRID_TOLERANCE of k*h counting as k*h). The one rule for every "from t0 on" of a run
    (t_skip, a fault's start and stop, an episode's window), so that the reference, the
    pythonfmu FMUs and the native FMUs switch at the same step whether or not t0 is on the
    grid; the native C (masfdi_first_step) does the same operations in the same order."""
    ratio = t0 / h
    k = math.ceil(ratio - GRID_TOLERANCE * max(1.0, abs(ratio)))
    return max(0, int(k))


def window_samples(window, h):
    """Samples of the windowed RMS for a window of ``window`` seconds: the nearest whole number of
    steps (round half to even, as C's nearbyint), 0 if the window is shorter than half a step."""
    return int(round(window / h))


class BandLimitedNoise:
    """Band-limited white noise as Simulink defines it: each sample is held for one
    correlation time t_c and has variance power / t_c. Sample n covers
    [n t_c, (n+1) t_c); samples are drawn in order, so the sequence depends only
    on (seed, agent), never on the step size."""

    def __init__(self, power, correlation_time, seed, agent, size):
        if not (math.isfinite(power) and power >= 0):
            raise ValueError(f"noise_power must be finite and >= 0, got {power!r}")
        if not (math.isfinite(correlation_time) and correlation_time > 0):
            raise ValueError(f"noise_correlation_time must be finite and > 0, got {correlation_time!r}")
        self.scale = float(np.sqrt(power / correlation_time))
        self.correlation_time = float(correlation_time)
        self.size = int(size)
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(agent)])))
        self._index = -1
        self._value = np.zeros(self.size)

    def sample(self, n):
        """Sample n (n never decreases between calls)."""
        if n < self._index:
            raise ValueError("noise samples are drawn forward in time only")
        while self._index < n:
            self._value = self.scale * self._rng.standard_normal(self.size)
            self._index += 1
        return self._value

    def take(self, count):
        """The next ``count`` samples as a (count, size) array, in one draw: the same values as ``count``
        successive calls of :meth:`sample` (PCG64 fills an array in order, one normal after another)."""
        block = self.scale * self._rng.standard_normal((int(count), self.size))
        if count:
            self._index += int(count)
            self._value = block[-1].copy()
        return block


class WindowedRMS:
    """J(t) = sqrt(1/L * sum over the last L seconds of r^2), per component (eq. 17a).

    The window holds ``samples`` = L/h values; before it is full the missing
    samples count as zero, as the sum of (17a) over an empty past does.
    """

    def __init__(self, samples, size):
        self.samples = int(samples)
        self._squares = np.zeros((self.samples, int(size)))
        self._next = 0

    def push(self, r):
        self._squares[self._next] = np.square(r)
        self._next = (self._next + 1) % self.samples
        return np.sqrt(self._squares.sum(axis=0) / self.samples)


def block_pattern(flags, ny):
    """Per residual block: has any channel of the block fired?"""
    return np.asarray(flags, dtype=float).reshape(-1, ny).max(axis=1) > 0.5


def predicted_pattern(members, faulty):
    """Blocks of agent members[0] that a fault of agent ``faulty`` lights: all of them if it
    is the agent itself, the neighbour's own block if it is a neighbour, none otherwise."""
    own, neighbors = members[0], members[1:]
    return np.array([faulty == own or faulty == j for j in neighbors], dtype=bool)


def mismatches(patterns):
    """(candidates, counts): every agent that appears in ``patterns`` (sorted) as a single-fault
    hypothesis, and for each the number of blocks, over all the patterns, whose fired state differs
    from what that hypothesis predicts. ``patterns`` as in :func:`decide`."""
    candidates = np.array(sorted({k for members, _ in patterns.values() for k in members}))
    counts = np.zeros(candidates.size, dtype=int)
    for members, fired in patterns.values():
        own, neighbors = members[0], np.asarray(members[1:])
        predicted = (candidates[:, None] == own) | (candidates[:, None] == neighbors[None, :])
        counts += np.count_nonzero(predicted != np.asarray(fired, dtype=bool)[None, :], axis=1)
    return candidates, counts


def decide(patterns, max_mismatched_blocks=0, margins=None):
    """Algorithm 1, distributed: the agent named faulty from the patterns one agent sees.

    ``patterns`` maps the agents whose fault pattern this agent has (itself and
    its neighbours) to ``(members, fired_blocks)``. Each agent k that appears in
    them is a single-fault hypothesis; the one whose predictions differ from the
    fired blocks in the fewest blocks is named, if no other hypothesis is as near
    and it differs in at most ``max_mismatched_blocks`` blocks. With 0 (the
    paper's rule, "exact") a hypothesis must predict every pattern exactly; the
    rules of Algorithm 1 are cases of that test: all blocks of the own pattern
    fired names the agent itself, one block names that neighbour, and with a
    single neighbour (where both read alike) the neighbour's pattern decides.
    With 1 or more ("nearest"), one neighbour whose pattern is partly wrong (a
    block missed or leaked) no longer silences the decision. Returns the agent
    id, or 0 when nothing fired or the hypotheses do not single one out.
    """
    if not any(np.any(fired) for _, fired in patterns.values()):
        return 0
    candidates, counts = mismatches(patterns)
    best = int(counts.min())
    if best > max_mismatched_blocks or np.count_nonzero(counts == best) != 1:
        return 0
    return int(candidates[int(np.argmin(counts))])


MARGIN_LIMIT = 1e12  # a block's J/J_th is clamped to [1/limit, limit]: log stays finite for J = 0 or J_th = 0


def block_margins(J, J_th, ny):
    """Per block of an agent's own pattern: log of its largest J over J_th (> 0 iff the block is over its
    threshold), the evidence :func:`explain` breaks ties by. ``math.log`` (the C library's log) and one
    division per block, in the order the native observer (masfdi_observer.c) does them."""
    out = []
    for block in np.asarray(J, dtype=float).reshape(-1, ny):
        peak = float(block.max())
        ratio = peak / J_th if J_th > 0 else (MARGIN_LIMIT if peak > 0 else 1.0)
        out.append(math.log(min(max(ratio, 1.0 / MARGIN_LIMIT), MARGIN_LIMIT)))
    return out


LIT_COST = 2  # explain: a fired block the hypothesis does not predict costs this many silent ones


def explain(patterns, max_mismatched_blocks=0, margins=None, lit_cost=LIT_COST):
    """The explaining rule: a silent block does not exonerate a hypothesis, an unexplained fired one does.

    Per single-fault hypothesis k (as in :func:`decide`): lit = fired blocks k does not predict,
    missing = blocks k predicts that stayed silent; cost = lit_cost * lit + missing. The cheapest
    hypothesis that predicts at least one fired block is named; among equally cheap ones, the one the
    evidence favours: ``margins`` (agent -> :func:`block_margins` of its pattern; the observers have their
    own only, the neighbours send their blocks' states) summed, + where k predicts the block, - where it
    does not. A tie in evidence too names nobody, as does nothing fired. ``max_mismatched_blocks`` is
    not read.
    """
    if not any(np.any(fired) for _, fired in patterns.values()):
        return 0
    candidates = sorted({k for members, _ in patterns.values() for k in members})
    best, named, evidence, tied = None, 0, 0.0, False
    for k in candidates:
        lit = missing = explained = 0
        for members, fired in patterns.values():
            for b, on in enumerate(np.asarray(fired, dtype=bool)):
                predicted = k == members[0] or k == members[b + 1]
                lit += bool(on and not predicted)
                missing += bool(predicted and not on)
                explained += bool(on and predicted)
        if not explained:
            continue
        cost = lit_cost * lit + missing
        if best is not None and cost > best:
            continue
        e = 0.0
        for agent, blocks in (margins or {}).items():
            members = patterns[agent][0]
            for b, m in enumerate(blocks):
                e += m if (k == members[0] or k == members[b + 1]) else -m
        if best is None or cost < best or e > evidence:
            best, named, evidence, tied = cost, k, e, False
        elif e == evidence:
            tied = True
    return 0 if tied else int(named)


# The observers' Integer parameter decision_rule is an index into this tuple (masfdi.model.decision_rules
# names each registered rule's function): every rule is called as f(patterns, max_mismatched_blocks, margins).
RULE_FUNCTIONS = ("decide", "explain")


def rule_function(code):
    """The decision function the observers' ``decision_rule`` parameter selects; ValueError if none."""
    if not 0 <= int(code) < len(RULE_FUNCTIONS):
        raise ValueError(f"decision_rule must be one of 0..{len(RULE_FUNCTIONS) - 1}, got {code}")
    return globals()[RULE_FUNCTIONS[int(code)]]


class Confirmation:
    """Holds a decision until a new one has persisted for ``steps`` consecutive steps.

    At the onset and the end of a fault, the flags of different blocks cross
    their threshold a few steps apart; for those few steps a pattern can single
    out the wrong agent. Requiring persistence filters such transients at the
    cost of ``steps`` steps of isolation delay.
    """

    def __init__(self, steps):
        self.steps = max(1, int(steps))
        self.value = 0
        self._candidate = 0
        self._count = 0

    def update(self, candidate):
        if candidate == self.value:
            self._count = 0
            return self.value
        if candidate != self._candidate:
            self._candidate, self._count = candidate, 0
        self._count += 1
        if self._count >= self.steps:
            self.value, self._count = candidate, 0
        return self.value


def operating_input(k, h, base, u, step_time, u_step):
    """The control input at step k (t = base + k h) of a stimulus that holds ``u`` from t = 0 and, when
    ``step_time`` > 0, ``u_step`` from ``step_time`` on: the one rule of the stimuli and of the offset fit."""
    if k < first_step(-base, h):
        return [0.0] * len(u)
    if step_time > 0 and k >= first_step(step_time - base, h):
        return list(u_step)
    return list(u)


class Absorber:
    """What an observer removes of and allows for the fault-free residual that model error leaves.

    Offset model: r_off,k = K [x_m,k; u_k; 1], where x_m is the design model's relative state driven by
    the members' control inputs alone (x_m+ = Phi_m x_m + Gamma_m u, exact ZOH, from x_m = 0): a
    function of the operating input only, so no fault can be absorbed into it. Adaptive threshold
    (Ding's): J_th,k = J_th + slope * q_k, q_k the windowed RMS of |u_k| (the members' inputs stacked)
    over the residual's own window. ``K`` is nz x (n + nu + 1), row-major; zero K and slope leave the
    residual and the threshold as they are.
    """

    def __init__(self, A, Bu, K, slope, samples, h):
        A, Bu = np.asarray(A, dtype=float), np.asarray(Bu, dtype=float)
        n, nu = A.shape[0], Bu.shape[1]
        self.K = np.asarray(K, dtype=float).reshape(-1, n + nu + 1)
        self.slope = float(slope)
        self.offsets = bool(np.any(self.K != 0.0))
        self._Phi, self._Gamma = zoh(A, Bu, h)
        self._x = np.zeros(n)
        self._rms = WindowedRMS(samples, 1)

    def offset(self, u):
        """r_off at this step (from the state before it); advances x_m with u held over the step."""
        r = self.K @ np.concatenate([self._x, u, [1.0]])
        self._x = self._Phi @ self._x + self._Gamma @ u
        return r

    def threshold(self, J_th, u):
        """J_th + slope * (windowed RMS of |u|) at this step."""
        q = float(self._rms.push(np.array([math.sqrt(float(np.dot(u, u)))]))[0])
        return J_th + self.slope * q
