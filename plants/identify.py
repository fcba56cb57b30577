"""An agent's linear model from experiments on a co-simulation FMU (FMI 2.0 or 3.0): subspace identification.

An FMU without model exchange (the usual export of Simulink and of many vendor tools) has no states or
derivatives to differentiate, but it can be run. :func:`identify` runs it through fmpy, as masfdi's master
does, from the operating point (its start values, the inputs at their start values or the ones given):

* the **operating-point run**, the inputs held there;
* per mapped FMU input (the distinct inputs of u, f and d), an **identification run**: the operating
  point plus, on that input alone, ``a`` times a unit step over the first quarter of the run and a
  seeded random ±1 sequence (held ``hold`` steps) over the rest;
* per mapped input, a **held-out run**: another seeded ±1 sequence, held twice as long, never used to fit.

The responses are the differences to the operating-point run, so they start from rest whatever the
operating point does. From the identification runs, the PO-MOESP subspace method (Verhaegen) gives the
extended observability matrix; its order is the largest gap of its singular values (stated, or
``order`` given), A and C follow from its shift structure, B and D from linear least squares. The
co-simulation outputs after step k hold the input of step k, so the sampled model is
z_k = C' x_k + D' w_k with C' = C Φ, D' = C Γ + D; masfdi's continuous model is A, B from the matrix
logarithm of the sampled (Φ, Γ) at the step h (so that the zero-order hold at h gives them back) and
C = C' Φ⁻¹, D = D' − C Γ. masfdi's model has no feedthrough of u into y: a D_u above 1 % of the
response is refused, a smaller one is dropped and stated. The initial state, in the identified
model's state basis, is the least-squares fit of the operating-point run.

Every (input, output) pair's error on the held-out runs is reported: ``|Δy_FMU − Δy_model| / |Δy_FMU|``
(2-norms over the run; over the output's scale where the FMU's output does not react), the same
measure as the plant check's mismatch, and the fit ``100 (1 − |e| / |Δy_FMU − mean|)`` %.

numpy, not the ``nfoursid`` package: that takes one experiment in a pandas frame, where masfdi fits
several experiments from one operating point, and its data are noise free.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg

from masfdi.errors import CosimError, IdentifyError, LinearizeError, NetworkError, shown
from masfdi.model.spec import dumps_toml
from masfdi.orchestrator.fmi import Description, DescriptionError, describe, parse_value, range_problem
from masfdi.orchestrator.master import drive_fmu
from masfdi.plants.linearize import _check_start, _mapping, plant_table

DURATION = 10.0          # s of each experiment, by default
MAX_ORDER = 10
MIN_STEPS_PER_BLOCK = 10  # an experiment has at least this many steps per block row of the Hankel matrices
SILENT = 1e-9            # a response below this share of the output's scale counts as none
FEEDTHROUGH = 1e-2       # a u feedthrough above this share of the response is refused
HELD_OUT_WARN = 1e-2     # a held-out error above this is said (the plant check's default warn)
SEED = 0x6964


@dataclass
class PairFit:
    input: str            # "u[1]", "f[2]", "d[1]": the agent's channel
    fmu_input: str
    output: str           # "y[1]"
    fmu_output: str
    error: float          # held out: |Δy_FMU - Δy_model| / |Δy_FMU| (over the output's scale where silent)
    fit: float | None     # held out: 100 (1 - |e| / |Δy_FMU - mean|) %, None where the FMU does not react
    reacts: bool


@dataclass
class Identification:
    fmu: Path
    fmi: int
    mapping: dict[str, list[str]]          # "u", "f", "d", "y" -> FMU element names
    step: float
    steps: int                             # per experiment
    hold: int
    amplitudes: dict[str, float]           # per distinct mapped FMU input
    inputs: dict[str, float]               # the operating point
    order: int
    singular_values: np.ndarray
    order_chosen: str                      # how: "largest gap ..." or "given"
    matrices: dict[str, np.ndarray]        # A, B, C, Bf, Bd, Df, Dd
    x0: np.ndarray
    pairs: list[PairFit]
    operating_error: dict[str, float]      # per output: the operating-point run against the model
    notes: list[str] = field(default_factory=list)

    @property
    def largest_error(self) -> float:
        return max([p.error for p in self.pairs] + list(self.operating_error.values()), default=0.0)

    @property
    def method(self) -> str:
        sv = ", ".join(f"{v:.3g}" for v in self.singular_values[:self.order + 2])
        return (f"subspace identification (PO-MOESP) from co-simulation: {len(self.amplitudes)} input(s) x (a step "
                f"and a ±1 sequence held {self.hold} steps; a held-out ±1 sequence), {self.steps} steps of {self.step:g} s "
                f"each; order {self.order} ({self.order_chosen}; singular values {sv}, ...)")

    def summary(self) -> str:
        """The held-out error per pair, one line."""
        pairs = ", ".join(f"{p.input}->{p.output} {p.error:.2g}" + (f" (fit {p.fit:.1f} %)" if p.fit is not None else
                                                                   " (no response)") for p in self.pairs)
        op = ", ".join(f"{o} {e:.2g}" for o, e in self.operating_error.items())
        return f"held-out relative error {pairs}; operating point {op}"

    def to_json(self) -> dict:
        return {"method": self.method, "order": self.order, "singular_values": self.singular_values.tolist(),
                "step": self.step, "steps": self.steps, "amplitudes": self.amplitudes,
                "held_out": [vars(p) for p in self.pairs], "operating_point_error": self.operating_error,
                "largest_error": self.largest_error, "notes": self.notes}

    def toml(self, start: dict | None = None) -> str:
        """The identified agent as a spec's ``[[agents]]`` table (id and neighbours left to the user) with an
        ``[agents.plant]`` table mapping the FMU; how it was identified and its held-out fit as comments."""
        head = [f"# masfdi identify: a linear model of {self.fmu.name} (FMI {self.fmi}.0, co-simulation)",
                "# operating point: inputs " + (", ".join(f"{k} = {v:.6g}" for k, v in self.inputs.items()) or "none"),
                f"# method: {self.method}",
                "# held-out relative error per (input, output) pair, |dy_FMU - dy_model| / |dy_FMU|:"]
        head += [f"#   {p.input} ({p.fmu_input}) -> {p.output} ({p.fmu_output}): {p.error:.3g}"
                 + (f", fit {p.fit:.2f} %" if p.fit is not None else ", the FMU does not react") for p in self.pairs]
        head.append("# operating-point run against the model (x0 fitted): "
                    + ", ".join(f"{o} {e:.3g}" for o, e in self.operating_error.items()))
        head += [f"# note: {n}" for n in self.notes]
        head += ["# the states are the identified model's own (not the FMU's); x0 is in their basis",
                 "# values rounded to 10 significant digits", "# add id and neighbors, and paste this table into the spec"]

        def rounded(m):
            return np.vectorize(lambda v: float(f"{v:.10g}"))(np.atleast_1d(m)).tolist()
        agent = {k: rounded(self.matrices[k]) for k in ("A", "B", "C", "Bf", "Bd", "Df", "Dd")}
        agent["x0"] = rounded(self.x0)
        agent["plant"] = plant_table(self.fmu, self.mapping, start)
        return "\n".join(head) + "\n" + dumps_toml({"agents": [agent]})


def identify(fmu: str | Path, *, u=None, f=(), d=(), y=None, start: dict | None = None,
             inputs: dict[str, float] | None = None, step: float = 0.01, duration: float = DURATION,
             amplitude: float = 1.0, amplitudes: dict[str, float] | None = None, order: int | None = None, max_order: int = MAX_ORDER,
             hold: int | None = None, seed: int = 0) -> Identification:
    """A linear model of the co-simulation FMU ``fmu`` (FMI 2.0 or 3.0) from experiments on it.

    Per mapped input, a step and a ±1 sequence from the operating point identify the model (PO-MOESP
    subspace identification, the order from the singular values unless ``order`` is given), another
    ±1 sequence is held out and gives each (input, output) pair's error. The module
    masfdi.plants.identify says more.

    Parameters
    ----------
    fmu : str or Path
        The FMU file; it needs a co-simulation interface and a binary for this platform.
    u, f, d : list of str, optional
        FMU inputs of the control, fault and disturbance channels (u default: every real input).
    y : list of str, optional
        FMU outputs taken as y (default: every real output).
    start : dict, optional
        Start values and parameters set before initialisation (structural parameters included).
    inputs : dict, optional
        Values of mapped inputs at the operating point (default: their start values).
    step : float
        The communication step h, s: the model is exact for inputs held over steps of h.
    duration : float
        Seconds of each experiment.
    amplitude : float
        The test signals' amplitude on every mapped input (default 1)...
    amplitudes : dict, optional
        ... except those given here, per FMU input element.
    order : int, optional
        The model order (default: the largest gap of the singular values, at most ``max_order``).
    max_order : int
        The largest order considered; the Hankel matrices have ``max_order + 1`` block rows.
    hold : int, optional
        Steps each value of the ±1 sequence is held (default: steps / 200, at least 1).
    seed : int
        Seed of the ±1 sequences.

    Returns
    -------
    Identification
        The matrices, x0, the order and singular values, the held-out error per pair; ``toml()`` gives
        them as a spec's ``[[agents]]`` table.

    Raises
    ------
    IdentifyError
        A bad setting (step, duration, amplitude, order); an FMU that cannot be read, has no
        co-simulation interface, no binary for this platform or no real input; an unknown or out-of-range
        start value or input; a mapping that names no such input or output; an FMU that fails in an
        experiment (quoting what it logged); outputs that react to no input; a sampled model with no
        continuous-time counterpart at this step; outputs that depend directly on u.
    """
    start = dict(start or {})
    desc = _open(fmu)
    try:
        _check_start(desc, start)
        sizes = desc.sizes(start)
        mapping = _mapping(desc, u, f, d, y, sizes)
    except LinearizeError as exc:
        raise IdentifyError(exc.source, exc.field, exc.problem) from None
    if not mapping["u"]:
        real = [v.name for v in desc.variables.values() if v.causality == "input" and v.kind == "float"]
        raise IdentifyError(desc.path, "u", f"{desc.path.name} " + ("has no real input: there is nothing to excite, "
                            "so no model can be identified from it (and it cannot stand for an agent's plant, which "
                            "masfdi drives through its u inputs)" if not real else "has no input mapped to u"))
    names = list(dict.fromkeys(mapping["u"] + mapping["f"] + mapping["d"]))
    N, hold = _check_settings(step, duration, order, max_order, hold)
    amps = _amplitudes(names, amplitude, amplitudes or {})
    w0 = _operating_point(desc, sizes, names, inputs)
    runs = [{k: np.full(N, w0[k]) for k in names}]
    signals = [_signals(N, hold, [seed, j, SEED]) for j in range(len(names))]
    for which in (0, 1):
        for j, name in enumerate(names):
            run = {k: np.full(N, w0[k]) for k in names}
            run[name] = run[name] + amps[name] * signals[j][which]
            runs.append(run)
    try:
        driven = drive_fmu(desc.path, runs, mapping["y"], step=step, parameters=start, name="identify")
    except CosimError as exc:
        raise IdentifyError(desc.path, "(FMU)", f"failed in an experiment: {exc}") from None
    except NetworkError as exc:   # a start value the FMU cannot take as given (its size, its type)
        where = f"start.{exc.field.split('.', 1)[1]}" if exc.source == "parameters" else exc.field
        raise IdentifyError(desc.path, where, exc.problem) from None
    z = [r[1:] for r in driven]
    if not all(np.all(np.isfinite(r)) for r in z):
        raise IdentifyError(desc.path, "(FMU)", "its outputs are not finite in an experiment: identify at an operating "
                            "point where the model is defined, with smaller --amplitude")
    m, l = len(names), len(mapping["y"])
    W_id = [np.outer(amps[names[j]] * signals[j][0], np.eye(m)[j]) for j in range(m)]
    W_out = [np.outer(amps[names[j]] * signals[j][1], np.eye(m)[j]) for j in range(m)]
    Z_id = [z[1 + j] - z[0] for j in range(m)]
    Z_out = [z[1 + m + j] - z[0] for j in range(m)]
    scale_y = np.array([max(float(np.max(np.abs(r[:, o]))) for r in Z_id) for o in range(l)])
    out_scale = max(1.0, float(np.max(np.abs(z[0]))))
    if np.max(scale_y) <= 1e-12 * out_scale:
        raise IdentifyError(desc.path, "y", f"no output ({', '.join(mapping['y'])}) reacts to any mapped input "
                            f"({', '.join(names)}): the experiments fix no model; map the outputs the inputs drive")
    block = max_order + 1
    Ad, Bd, Cp, Dp, sv, n, how, suggested = _subspace(W_id, Z_id, np.array([amps[k] for k in names]),
                                           np.where(scale_y > 1e-12 * out_scale, scale_y, 1.0), block, order, max_order)
    A, B, C, D = _continuous(desc, Ad, Bd, Cp, Dp, step)
    T, Tinv = _balancing(A, B, C)
    A, B, C, Ad, Bd, Cp = T @ A @ Tinv, T @ B, C @ Tinv, T @ Ad @ Tinv, T @ Bd, Cp @ Tinv
    notes = []
    if n > suggested and how.startswith("given; the largest gap"):
        notes.append(f"order {n} given where the singular values' gap says {suggested}: the states beyond those "
                     "are fitted to what the data do not fix (their modes mean nothing)")
    if "no clear gap" in how:
        notes.append(f"the singular values show no clear gap (order {n} taken at the largest ratio): the FMU may be "
                     "nonlinear or of higher order than --max-order; read the held-out errors")
    col = {k: j for j, k in enumerate(names)}
    Du = D[:, [col[e] for e in mapping["u"]]]
    # the scale of a feedthrough: the largest output response per unit of a u input in its experiment
    response = max([float(np.max(np.abs(Z_id[col[e]]))) / amps[e] for e in mapping["u"]] + [1e-300])
    if np.max(np.abs(Du)) > FEEDTHROUGH * response:
        shown_du = "[" + ", ".join("[" + ", ".join(f"{v:.4g}" for v in row) + "]" for row in Du) + "]"
        raise IdentifyError(desc.path, "y", f"the outputs depend directly on u (identified feedthrough {shown_du}, "
                            f"largest output response {response:.4g}): masfdi's agent model y = C x + D_f f + D_d d "
                            "has no feedthrough of u; take other outputs (or, for a nonlinear FMU, a smaller amplitude: "
                            "a nonlinear response fitted with a linear model can show as feedthrough)")
    if np.max(np.abs(Du)) > SILENT * response:
        notes.append(f"identified feedthrough of u into y, largest {np.max(np.abs(Du)):.2g} "
                     f"({np.max(np.abs(Du)) / response:.1e} of the response), dropped: masfdi's model has none")
    for e, j in ((e, col[e]) for e in mapping["u"]):
        D[:, j] = 0.0
    D[np.abs(D) <= SILENT * response] = 0.0   # rounding noise of a feedthrough the FMU does not have
    Dp_used = D + C @ Bd
    norms = np.array([max(float(np.linalg.norm(r[:, o])) for r in Z_id) for o in range(l)])
    x0, op_error = _initial_state(Ad, Bd, Cp, Dp_used, z[0], np.array([w0[k] for k in names]), norms)
    pairs = _held_out(Ad, Bd, Cp, Dp_used, W_out, Z_out, names, mapping, scale_y)
    matrices = _channels(A, B, C, D, mapping, col, l)
    worst = max(pairs, key=lambda p: p.error)
    if worst.error > HELD_OUT_WARN:
        notes.append(f"on held-out data the model misses the FMU's response by up to {worst.error:.2g} (relative; "
                     f"{worst.input} -> {worst.output}): the FMU is not linear at this amplitude, or not of this order")
    return Identification(desc.path, desc.fmi, mapping, float(step), N, hold, amps, w0, n, sv, how, matrices, x0,
                          pairs, {f"y[{o + 1}]": float(op_error[o]) for o in range(l)}, notes)


def _open(fmu) -> Description:
    try:
        desc = describe(fmu)
    except DescriptionError as exc:
        raise IdentifyError(fmu, "(FMU)", str(exc)) from None
    if desc.cs is None:
        raise IdentifyError(desc.path, "(FMU)", f"{desc.path.name} has no co-simulation interface (model exchange only): "
                            "masfdi identifies a model by running the FMU; take its matrices with masfdi linearize")
    if not desc.runs_here:
        raise IdentifyError(desc.path, "(FMU)", f"no binary for this platform ({desc.platform}); it has: "
                            f"{', '.join(desc.platforms) or 'none'}")
    return desc


def _check_settings(step, duration, order, max_order, hold) -> tuple[int, int]:
    if not (math.isfinite(step) and step > 0):
        raise IdentifyError("--step", f"{step:g}", "must be a positive number of seconds, e.g. 0.01")
    if not (math.isfinite(duration) and duration > 0):
        raise IdentifyError("--duration", f"{duration:g}", "must be a positive number of seconds")
    if not (isinstance(max_order, int) and 1 <= max_order <= 50):
        raise IdentifyError("--max-order", shown(max_order), "must be a whole number from 1 to 50")
    if order is not None and not (isinstance(order, int) and 1 <= order <= max_order):
        raise IdentifyError("--order", shown(order), f"must be a whole number from 1 to --max-order ({max_order})")
    N = int(round(duration / step))
    need = MIN_STEPS_PER_BLOCK * 2 * (max_order + 1)
    if N < need:
        raise IdentifyError("--duration", f"{duration:g}", f"is {N} steps of {step:g} s; identifying up to order "
                            f"{max_order} needs at least {need} steps per experiment ({MIN_STEPS_PER_BLOCK} x the "
                            f"{2 * (max_order + 1)} block rows of the Hankel matrices): longer experiments, a "
                            "smaller step or a smaller largest order")
    hold = max(1, N // 200) if hold is None else hold
    if not (isinstance(hold, int) and 1 <= hold <= N // 20):
        raise IdentifyError("--hold", shown(hold), f"must be a whole number of steps from 1 to {N // 20} (a twentieth "
                            "of the experiment): a sequence held longer is no richer than a few steps")
    return N, hold


def _amplitudes(names: list[str], amplitude, amplitudes: dict) -> dict[str, float]:
    given = {**{k: amplitude for k in names}, **amplitudes}
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise IdentifyError("--amplitude", unknown[0], f"is not one of the mapped FMU inputs ({', '.join(names)})")
    out = {}
    for k in names:
        a = given[k]
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not (math.isfinite(a) and a > 0):
            raise IdentifyError("--amplitude", f"{k}={a:g}" if isinstance(a, (int, float)) else f"{k}={shown(a)}", "must be a positive number: an input not moved "
                                "fixes nothing of the model")
        out[k] = float(a)
    return out


def _operating_point(desc: Description, sizes, names: list[str], inputs) -> dict[str, float]:
    w0 = {}
    for name in names:
        (var, k), = desc.resolve(name, sizes)
        # as an array's start fills it: one value for every element, else element by element, then zeros
        tokens = var.start
        index = 0 if k is None or len(tokens) == 1 else k
        value = parse_value(var, tokens[index]) if index < len(tokens) else 0.0
        w0[name] = float(value)
    for name, value in (inputs or {}).items():
        if name not in w0:
            raise IdentifyError(desc.path, f"inputs.{name}", f"is not one of the mapped FMU inputs ({', '.join(names)})")
        problem = range_problem(desc.resolve(name, sizes)[0][0], value)
        if problem:
            raise IdentifyError(desc.path, f"inputs.{name}", problem)
        w0[name] = float(value)
    return w0


def _signals(N: int, hold: int, seed: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The identification signal (a unit step over the first quarter, then ±1 held ``hold`` steps) and the
    held-out one (another ±1 sequence, held 2 ``hold`` steps)."""
    rng = np.random.default_rng(seed)
    quarter = N // 4
    ident = np.ones(N)
    ident[quarter:] = np.repeat(rng.choice([-1.0, 1.0], size=(N - quarter) // hold + 1), hold)[:N - quarter]
    held = np.repeat(rng.choice([-1.0, 1.0], size=N // (2 * hold) + 1), 2 * hold)[:N]
    return ident, held


def _hankel(x: np.ndarray, first: int, rows: int, cols: int) -> np.ndarray:
    return np.vstack([x[first + r:first + r + cols].T for r in range(rows)])


def _subspace(W: list[np.ndarray], Z: list[np.ndarray], u_scale, y_scale, i: int, order, max_order):
    """PO-MOESP over several experiments (each from rest): the sampled (Φ, Γ, C', D'), the singular values,
    the order and how it was chosen."""
    m, l = W[0].shape[1], Z[0].shape[1]
    blocks = {"Uf": [], "Wp": [], "Yf": []}
    for w, zz in zip(W, Z):
        ws, zs = w / u_scale, zz / y_scale
        cols = w.shape[0] - 2 * i + 1
        blocks["Uf"].append(_hankel(ws, i, i, cols))
        blocks["Wp"].append(np.vstack([_hankel(ws, 0, i, cols), _hankel(zs, 0, i, cols)]))
        blocks["Yf"].append(_hankel(zs, i, i, cols))
    H = np.vstack([np.hstack(blocks[k]) for k in ("Uf", "Wp", "Yf")])
    R = np.linalg.qr(H.T, mode="r").T
    a, b = i * m, i * m + i * (m + l)
    U, sv, _ = np.linalg.svd(R[b:, a:b])
    sv = sv[:max(1, min(len(sv), i * l))]
    top = min(max_order, len(sv) - 1) if len(sv) > 1 else 1
    floor = np.finfo(float).eps * sv[0]
    ratios = [sv[k - 1] / max(sv[k], floor) for k in range(1, top + 1)] if len(sv) > 1 else [np.inf]
    n = int(np.argmax(ratios)) + 1
    gap = ratios[n - 1]
    how = (f"largest gap of the singular values, x{gap:.2g} after the {n}{_th(n)}" if gap >= 10 else
           f"no clear gap: the largest ratio x{gap:.2g}, after the {n}{_th(n)}")
    suggested = n
    if order is not None:
        how = "given" + (f"; the {how}" if order != n else "")
        n = order
    G = np.diag(np.tile(y_scale, i)) @ U[:, :n]           # the extended observability matrix, in the data's units
    C = G[:l]
    A = np.linalg.lstsq(G[:-l], G[l:], rcond=None)[0]
    B, D = _input_matrices(A, C, W, Z)
    return A, B, C, D, sv, n, how, suggested


def _balancing(A, B, C):
    """(T, T⁻¹) to the balanced basis of the continuous model (equal, diagonal Gramians; each state's sign
    making the largest entry of its C column positive) where it is stable and minimal, else the identity.
    The subspace basis scales the states by the data's singular vectors (entries of A from 1e-2 to 1e2 for a
    well-scaled plant); the balanced one is the standard well-conditioned choice."""
    n = A.shape[0]
    try:
        if np.max(np.linalg.eigvals(A).real) >= 0:
            return np.eye(n), np.eye(n)
        Wc = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
        Wo = scipy.linalg.solve_continuous_lyapunov(A.T, -C.T @ C)
        Lc = np.linalg.cholesky((Wc + Wc.T) / 2)
        U, s2, _ = np.linalg.svd(Lc.T @ Wo @ Lc)
    except (np.linalg.LinAlgError, ValueError):
        return np.eye(n), np.eye(n)
    if s2[-1] <= 1e-12 * s2[0]:
        return np.eye(n), np.eye(n)
    s = np.sqrt(np.sqrt(s2))
    Tinv = Lc @ U / s
    T = (U.T * s[:, None]) @ np.linalg.inv(Lc)
    Cb = C @ Tinv
    sign = np.sign(Cb[np.argmax(np.abs(Cb), axis=0), np.arange(n)])
    sign[sign == 0] = 1.0
    return T * sign[:, None], Tinv * sign


def _th(n: int) -> str:
    return "st" if n % 10 == 1 and n != 11 else "nd" if n % 10 == 2 and n != 12 else "rd" if n % 10 == 3 and n != 13 else "th"


def _input_matrices(A, C, W, Z):
    """B and D of z_k = C x_k + D w_k, x from rest, by least squares over every experiment."""
    n, m, l = A.shape[0], W[0].shape[1], C.shape[0]
    rows, rhs = [], []
    for w, zz in zip(W, Z):
        N = w.shape[0]
        # the response of z to B = e_q e_p^T: x_{k+1} = A x_k + e_q w_{k,p}, for every (q, p) at once
        X = np.zeros((n, n * m))
        reg = np.empty((N, l, n * m + l * m))
        for k in range(N):
            reg[k, :, :n * m] = C @ X
            reg[k, :, n * m:] = np.kron(w[k], np.eye(l))
            X = A @ X + np.kron(w[k], np.eye(n))
        rows.append(reg.reshape(N * l, -1))
        rhs.append(zz.reshape(-1))
    theta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    B = theta[:n * m].reshape(m, n).T
    D = theta[n * m:].reshape(m, l).T
    return B, D


def _continuous(desc: Description, Ad, Bd, Cp, Dp, h):
    """masfdi's continuous-time (A, B, C, D) whose zero-order hold at h is the sampled model."""
    n, m = Bd.shape
    eig = np.linalg.eigvals(Ad)
    bad = [e for e in eig if abs(e.imag) <= 1e-9 * max(1.0, abs(e)) and e.real <= 0]
    if bad:
        raise IdentifyError(desc.path, "(model)", f"the sampled model has the eigenvalue {bad[0].real:.3g} at step "
                            f"{h:g} s, which no continuous-time model has (a mode faster than the step, or an order "
                            "the data do not fix): take a smaller --step or give --order")
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:], M[n:, n:] = Ad, Bd, np.eye(m)
    L = scipy.linalg.logm(M) / h
    if np.max(np.abs(np.imag(L))) > 1e-8 * max(1.0, float(np.max(np.abs(L)))):
        raise IdentifyError(desc.path, "(model)", f"the sampled model has no real continuous-time counterpart at step "
                            f"{h:g} s: take a smaller --step or give --order")
    L = np.real(L)
    C = Cp @ np.linalg.inv(Ad)
    return L[:n, :n], L[:n, n:], C, Dp - C @ Bd


def _simulate(Ad, Bd, Cp, Dp, w: np.ndarray, x0=None) -> np.ndarray:
    x = np.zeros(Ad.shape[0]) if x0 is None else x0.copy()
    out = np.empty((w.shape[0], Cp.shape[0]))
    for k in range(w.shape[0]):
        out[k] = Cp @ x + Dp @ w[k]
        x = Ad @ x + Bd @ w[k]
    return out


def _initial_state(Ad, Bd, Cp, Dp, z_op, w0, norms):
    """x0 fitting the operating-point run (in the identified basis), and that run's error per output over the
    output's scale (the larger of that run's norm and the largest response's), as the plant check measures it."""
    N, n = z_op.shape[0], Ad.shape[0]
    forced = _simulate(Ad, Bd, Cp, Dp, np.tile(w0, (N, 1)))
    O = np.empty((N, z_op.shape[1], n))
    P = np.eye(n)
    for k in range(N):
        O[k] = Cp @ P
        P = Ad @ P
    x0 = np.linalg.lstsq(O.reshape(-1, n), (z_op - forced).reshape(-1), rcond=None)[0]
    free = np.einsum("kon,n->ko", O, x0)
    scale = np.maximum(np.maximum(np.linalg.norm(z_op, axis=0), norms), 1e-300)
    if np.all(np.linalg.norm(free, axis=0) <= SILENT * scale):
        x0, free = np.zeros(n), np.zeros_like(free)   # a run from rest: the fit's x0 is rounding noise
    model = forced + free
    return x0, np.linalg.norm(z_op - model, axis=0) / scale


def _held_out(Ad, Bd, Cp, Dp, W, Z, names, mapping, scale_y) -> list[PairFit]:
    out = []
    groups = [(g, k, e) for g in ("u", "f", "d") for k, e in enumerate(mapping[g])]
    col = {k: j for j, k in enumerate(names)}
    responses = {name: (_simulate(Ad, Bd, Cp, Dp, W[col[name]]), Z[col[name]]) for name in names}
    scale = np.array([max(np.linalg.norm(z[:, o]) for _, z in responses.values()) for o in range(len(scale_y))])
    for g, k, e in groups:
        model, fmu = responses[e]
        for o, yname in enumerate(mapping["y"]):
            nf = float(np.linalg.norm(fmu[:, o]))
            err = float(np.linalg.norm(fmu[:, o] - model[:, o]))
            reacts = nf > SILENT * max(scale[o], 1e-300)
            spread = float(np.linalg.norm(fmu[:, o] - fmu[:, o].mean()))
            out.append(PairFit(f"{g}[{k + 1}]", e, f"y[{o + 1}]", yname,
                               err / nf if reacts else err / max(scale[o], 1e-300),
                               100.0 * (1.0 - err / spread) if reacts and spread > 0 else None, bool(reacts)))
    return out


def _channels(A, B, C, D, mapping, col, l) -> dict[str, np.ndarray]:
    n = A.shape[0]

    def cols(M, group, rows):
        idx = [col[e] for e in mapping[group]]
        return M[:, idx] if idx else np.zeros((rows, 1))
    return {"A": A, "B": cols(B, "u", n), "C": C, "Bf": cols(B, "f", n), "Bd": cols(B, "d", n),
            "Df": cols(D, "f", l), "Dd": cols(D, "d", l)}


def spec_identifier(source: str, plant, x0, u, scenario: str | None = None, *, simulation, disturbance) -> dict:
    """The matrices of an agent whose plant table says ``identify = true``, for
    :func:`masfdi.model.spec.parse_spec`: identified at the spec's step from the operating point (the control
    inputs at ``u``, default their start values; f and d at 0) with the plant's start values and mapping, the
    general ones or (``scenario``) those of that scenario's table. The test signals have the plant check's sizes:
    |u_i| on the u inputs (1 where it is 0), the noise's standard deviation on d (1 without noise), 1 on f; each
    experiment lasts 10 s or the run, whichever is shorter. ``x0`` is always None (the spec refuses one)."""
    from masfdi.errors import SpecError
    from masfdi.plants.linearize import _elements, operating_inputs
    where = f"{plant.where}.identify" if scenario is None else f"{plant.where}.{scenario}"
    what = f"cannot identify {Path(plant.fmu).name}" + (f" with scenario {scenario}'s start values" if scenario else "")
    try:
        desc = describe(plant.fmu)
        sizes = desc.sizes(plant.start_values)
        elements = {g: _elements(desc, getattr(plant, g) or (), "input", sizes, g) for g in ("u", "f", "d")}
    except (DescriptionError, LinearizeError, KeyError) as exc:
        raise SpecError(source, where, f"{what}: {exc}") from None
    if u is not None and len(u) != len(elements["u"]):
        raise SpecError(source, f"{plant.where.removesuffix('.plant')}.u",
                        f"has {len(u)} entries but the plant maps {len(elements['u'])} u channels")
    noise = math.sqrt(disturbance.power / disturbance.correlation_time)
    amplitude = {e: 1.0 for e in elements["f"]}
    amplitude.update({e: noise if noise > 0 else 1.0 for e in elements["d"]})
    for k, e in enumerate(elements["u"]):
        amplitude[e] = abs(float(u[k])) if u is not None and u[k] != 0 else 1.0
    try:
        idn = identify(plant.fmu, u=plant.u, f=plant.f or (), d=plant.d or (), y=plant.y, start=plant.start_values,
                       inputs=operating_inputs(plant, u), step=simulation.step,
                       duration=min(DURATION, simulation.stop_time), amplitudes=amplitude)
    except IdentifyError as exc:
        if exc.source.startswith("--"):   # a setting the spec chose: say it in the spec's terms
            said = (f"with experiments of {min(DURATION, simulation.stop_time):g} s (the shorter of {DURATION:g} s and "
                    f"simulation.stop_time) at simulation.step: {exc.problem}")
        else:
            said = exc.problem if exc.field == "(FMU)" else f"{exc.field}: {exc.problem}"
        raise SpecError(source, where, f"{what}: {said}") from None
    under = f" with scenario {scenario}'s start values" if scenario else ""
    note = (f"identified{under} from the operating point, inputs "
            f"{', '.join(f'{k} = {v:g}' for k, v in idn.inputs.items())}; {idn.method}; {idn.summary()}"
            + "".join(f"; {n}" for n in idn.notes))
    return {**{k: v.tolist() for k, v in idn.matrices.items()}, "x0": idn.x0.tolist(),
            "u": [idn.inputs[e] for e in idn.mapping["u"]], "note": note, "identification": idn.to_json()}
