"""An agent's linear model from a model-exchange FMU (FMI 2.0 or 3.0) at an operating point.

With the FMU's states x, the inputs it gets from masfdi's channels (u, f, d) and the outputs taken as
y, the model exchange interface gives x' = F(x, w) and y = G(x, w). :func:`linearize` returns

    A = dF/dx,  B = dF/du,  B_f = dF/df,  B_d = dF/dd,  C = dG/dx,  D_f = dG/df,  D_d = dG/dd

at the operating point (x_op, w_op): the states after initialisation (or the ones given) and the
inputs at their start values (or the ones given). Central finite differences with the step
``eps * max(1, |v|)`` per variable are always taken; where the FMU provides directional derivatives
(FMI 2.0 ``providesDirectionalDerivative``, FMI 3.0 ``providesDirectionalDerivatives``) they are used
instead if the two agree to 1e-5 (relative), and refused, saying where, if not: the Reference FMUs'
VanDerPol returns 0 for the derivative of its outputs (its states) with respect to its states. masfdi's agent
model has no feedthrough of u into y and no constant term, so dG/du ≠ 0 is refused, and an operating
point where F(x_op, w_op) ≠ A x_op + B w_op (or G ≠ C x_op + D w_op) is stated (the offsets), not hidden.
An FMU without model exchange, or without states, exposes nothing to differentiate: the matrices
must then be given by hand (the plant check compares them with the FMU).
"""
from __future__ import annotations

import ctypes
import functools
import math
import shutil
from dataclasses import dataclass, field
from math import prod
from pathlib import Path

import numpy as np
from fmpy import extract

from masfdi.errors import LinearizeError, shown
from masfdi.files import scratch_folder
from masfdi.orchestrator.fmi import Description, DescriptionError, describe, parse_value, range_problem
from masfdi.orchestrator.instances import STATUS, LogRouter
from masfdi.model.spec import dumps_toml

GROUPS = ("u", "f", "d")
EPS = 1e-6
SIMPLE = 1e-9   # relative: feedthrough or offset entries below this of the largest entry count as zero
DIRECTIONAL_AGREEMENT = 1e-5  # relative: an FMU's directional derivatives are used where finite differences agree


@dataclass
class Linearization:
    fmu: Path
    fmi: int
    mapping: dict[str, list[str]]          # "u", "f", "d", "y" -> FMU element names
    states: list[str]
    time: float
    x: np.ndarray
    inputs: dict[str, float]               # every FMU input element mapped, at the operating point
    matrices: dict[str, np.ndarray]        # A, B, C, Bf, Bd, Df, Dd
    Du: np.ndarray
    offsets: dict[str, np.ndarray]         # "x'": F - (A x + B w), "y": G - (C x + D w)
    method: str
    eps: float | None
    notes: list[str] = field(default_factory=list)
    real_inputs: int = 0                   # the FMU's real inputs, mapped or not

    def toml(self, start: dict | None = None) -> str:
        """The agent's matrices as a spec's ``[[agents]]`` table (id and neighbours left to the user), with a
        ``[agents.plant]`` table mapping the FMU, and the operating point and method as comments."""
        def fmt(values):
            return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"
        head = [f"# masfdi linearize: the linear model of {self.fmu.name} (FMI {self.fmi}.0, model exchange)",
                f"# operating point: t = {self.time:g} s, states {', '.join(self.states)} = {fmt(self.x)}",
                "# inputs: " + (", ".join(f"{k} = {v:.6g}" for k, v in self.inputs.items()) or "none"),
                f"# method: {self.method}"]
        for key, off in self.offsets.items():
            if off.size and np.max(np.abs(off)) > 0:
                head.append(f"# constant term at this point (not in masfdi's model): {key} offset {fmt(off)}")
        head += [f"# note: {n}" for n in self.notes]
        if self.no_input:
            head.append(f"# {self.no_input}")
        if self.eps is not None:
            head.append("# values rounded to 10 significant digits")
        head.append("# add id and neighbors, and paste this table into the spec")
        def rounded(m):
            return np.vectorize(lambda v: float(f"{v:.10g}"))(m).tolist() if self.eps is not None else m.tolist()
        agent = {k: rounded(self.matrices[k]) for k in ("A", "B", "C", "Bf", "Bd", "Df", "Dd")}
        agent["x0"] = self.x.tolist()
        if not self.no_input:
            agent["plant"] = plant_table(self.fmu, self.mapping, start)
        return "\n".join(head) + "\n" + dumps_toml({"agents": [agent]})

    @property
    def no_input(self) -> str | None:
        """Why the table has no ``[agents.plant]``, or None: a plant FMU is driven through its u inputs, so one
        without any would be refused by every command that runs it (``agents[k].plant.u: missing``)."""
        if self.mapping["u"]:
            return None
        why = "has no real input" if not self.real_inputs else "has no input mapped to u"
        return (f"{self.fmu.name} {why}, so it cannot stand for an agent's plant (masfdi drives "
                "each control channel into an FMU input): the table has no [agents.plant], B = 0, and masfdi builds "
                "this agent's plant from the matrices")


def _elements(desc: Description, refs, causality: str, sizes, where: str) -> list[str]:
    out = []
    for ref in refs:
        try:
            pairs = desc.resolve(ref, sizes)
        except KeyError as exc:
            raise LinearizeError(desc.path, where, f"{exc.args[0]} in {desc.path.name}") from None
        var = pairs[0][0]
        if var.causality != causality or var.kind != "float":
            raise LinearizeError(desc.path, where, f"{ref!r} is a {var.type} {var.causality}, not a real {causality}")
        names = desc.elements(var, sizes)
        out += [names[k] if k is not None else var.name for _, k in pairs]
    return out


def _fmu_calls(method):
    """The FMU's failure, said as the input's: fmpy raises plain exceptions (or FMICallException) from a
    failed FMI call, so only the methods that call the FMU are wrapped, never masfdi's own numerics."""
    @functools.wraps(method)
    def calling(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except LinearizeError:
            raise
        except Exception as exc:  # noqa: BLE001 - fmpy's failed calls have no narrower class
            raise LinearizeError(self.desc.path, "(FMU)", f"failed while evaluating the model ({exc})"
                                 f"{_said(self.messages)}") from None
    return calling


class _Model:
    """A model-exchange instance in continuous-time mode, evaluated at given states and inputs."""

    def __init__(self, desc: Description, unzipdir: str, start: dict, time: float, log, messages):
        self.desc, self.time, self.messages = desc, time, messages
        self.sizes = desc.sizes(start)
        md = desc.model
        if desc.fmi == 2:
            from fmpy.fmi2 import FMU2Model
            self.fmu = FMU2Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=desc.me, instanceName="linearize")
            self.fmu.instantiate(callbacks=log.callbacks, loggingOn=True)
            for name, value in start.items():
                self._set(name, value)
            self.fmu.setupExperiment(startTime=time)
            self.fmu.enterInitializationMode()
            self.fmu.exitInitializationMode()
            while True:
                if not self.fmu.newDiscreteStates()[0]:
                    break
        else:
            from fmpy.fmi3 import FMU3Model
            self.fmu = FMU3Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=desc.me, instanceName="linearize")
            self.fmu.instantiate(loggingOn=True, logMessage=lambda env, status, cat, msg: messages.append(
                f"[{STATUS[status] if 0 <= status < len(STATUS) else status}] {msg.decode('utf-8', 'replace')}"))
            structural = {k: v for k, v in start.items() if k in desc.structural()}
            if structural:
                self.fmu.enterConfigurationMode()
                for name, value in structural.items():
                    self._set(name, value)
                self.fmu.exitConfigurationMode()
            for name, value in start.items():
                if name not in structural:
                    self._set(name, value)
            self.fmu.enterInitializationMode(startTime=time)
            self.fmu.exitInitializationMode()
            while True:
                if not self.fmu.updateDiscreteStates()[0]:
                    break
        self.fmu.enterContinuousTimeMode()
        self.fmu.setTime(time)
        self.nx = sum(prod(desc.shape(desc.variables[s], self.sizes)) if desc.variables[s].is_array else 1
                      for s, _ in desc.states)
        self._values: dict[int, np.ndarray] = {}

    def _set(self, name: str, value) -> None:
        var = self.desc.variables[name]
        values = np.asarray(value).ravel().tolist() if isinstance(value, (list, tuple, np.ndarray)) else [value]
        kind = {"float": float, "int": int, "bool": bool}.get(var.kind, str)
        values = [kind(v) for v in values]
        if self.desc.fmi == 2:
            setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "Enumeration": self.fmu.setInteger,
                      "Boolean": self.fmu.setBoolean, "String": self.fmu.setString}[var.type]
        else:
            setter = getattr(self.fmu, f"set{'Int64' if var.type == 'Enumeration' else var.type}")
        setter([var.vr], values)

    @_fmu_calls
    def states(self) -> np.ndarray:
        x = (ctypes.c_double * self.nx)()
        self.fmu.getContinuousStates(x, self.nx)
        return np.array(x[:])

    def _array(self, var) -> np.ndarray:
        """The current values of ``var`` (an input array is set whole, so its other elements are kept)."""
        if var.vr not in self._values:
            size = prod(self.desc.shape(var, self.sizes)) if var.is_array else 1
            start = [parse_value(var, t) for t in var.start]
            buf = np.zeros(size)
            if len(start) == 1:
                buf[:] = start[0]
            elif start:
                buf[:min(size, len(start))] = start[:size]
            self._values[var.vr] = buf
        return self._values[var.vr]

    @_fmu_calls
    def set_inputs(self, values: dict[str, float]) -> None:
        touched = {}
        for name, value in values.items():
            (var, k), = self.desc.resolve(name, self.sizes)
            buf = self._array(var)
            buf[0 if k is None else k] = value
            touched[var.vr] = (var, buf)
        for var, buf in touched.values():
            if self.desc.fmi == 2:
                self.fmu.setReal([var.vr], buf.tolist())
            else:
                getattr(self.fmu, f"set{var.type}")([var.vr], buf.tolist())

    @_fmu_calls
    def evaluate(self, x: np.ndarray, inputs: dict[str, float], outputs: list[str]) -> tuple[np.ndarray, np.ndarray]:
        xs = (ctypes.c_double * self.nx)(*x)
        self.fmu.setContinuousStates(xs, self.nx)
        self.set_inputs(inputs)
        dx = (ctypes.c_double * self.nx)()
        if self.desc.fmi == 2:
            self.fmu.getDerivatives(dx, self.nx)
        else:
            self.fmu.getContinuousStateDerivatives(dx, self.nx)
        return np.array(dx[:]), self.read(outputs)

    @_fmu_calls
    def read(self, names: list[str]) -> np.ndarray:
        out = []
        for name in names:
            (var, k), = self.desc.resolve(name, self.sizes)
            if self.desc.fmi == 2:
                out.append(self.fmu.getReal([var.vr])[0])
            else:
                size = prod(self.desc.shape(var, self.sizes)) if var.is_array else 1
                out.append(getattr(self.fmu, f"get{var.type}")([var.vr], size)[0 if k is None else k])
        return np.array(out)

    @_fmu_calls
    def directional(self, unknowns: list[str], knowns: list[str]) -> np.ndarray:
        """d(unknowns)/d(knowns) from the FMU's directional derivatives (element names, scalars or arrays)."""
        def layout(names):
            vrs, base, total = [], {}, 0
            for name in names:
                (var, _k), = self.desc.resolve(name, self.sizes)
                if var.vr not in base:
                    base[var.vr] = total
                    vrs.append(var.vr)
                    total += prod(self.desc.shape(var, self.sizes)) if var.is_array else 1
            pos = []
            for name in names:
                (var, k), = self.desc.resolve(name, self.sizes)
                pos.append(base[var.vr] + (0 if k is None else k))
            return vrs, total, pos
        uvrs, utotal, upos = layout(unknowns)
        kvrs, ktotal, kpos = layout(knowns)
        J = np.zeros((len(unknowns), len(knowns)))
        for j, p in enumerate(kpos):
            seed = np.zeros(ktotal)
            seed[p] = 1.0
            if self.desc.fmi == 2:
                sens = self.fmu.getDirectionalDerivative(uvrs, kvrs, seed.tolist())
            else:
                sens = self.fmu.getDirectionalDerivative(uvrs, kvrs, seed.tolist(), utotal)
            J[:, j] = np.asarray(sens)[upos]
        return J

    def free(self) -> None:
        try:
            self.fmu.terminate()
        finally:
            self.fmu.freeInstance()


def linearize(fmu: str | Path, *, u=None, f=(), d=(), y=None, start: dict | None = None,
              inputs: dict[str, float] | None = None, states=None, time: float = 0.0, eps: float = EPS,
              finite_differences: bool = False) -> Linearization:
    """The agent's matrices from the model-exchange FMU ``fmu`` (FMI 2.0 or 3.0) at an operating point.

    With the FMU's states x, its inputs w on masfdi's channels (u, f, d) and the outputs taken as y,
    model exchange gives x' = F(x, w) and y = G(x, w); the result is A = dF/dx, B = dF/du,
    B_f = dF/df, B_d = dF/dd, C = dG/dx, D_f = dG/df, D_d = dG/dd at the operating point. Central
    finite differences with the step ``eps * max(1, |v|)`` per variable are always taken; where the
    FMU provides directional derivatives they are used instead if the two agree to 1e-5 (relative),
    and the method says why not otherwise. masfdi's agent model has no feedthrough of u into y, so
    dG/du ≠ 0 is refused; offsets of the operating point (F ≠ A x + B w, G ≠ C x + D w) are stated,
    not hidden. The module masfdi.plants.linearize says more.

    Parameters
    ----------
    fmu : str or Path
        The FMU file; it needs a model-exchange interface, continuous states and a binary for this
        platform.
    u : list of str, optional
        FMU inputs of the control channels u, names as in a spec's ``[agents.plant]`` (default:
        every real input).
    f : list of str, optional
        FMU inputs of the fault channels f (default: none).
    d : list of str, optional
        FMU inputs of the disturbance channels d (default: none).
    y : list of str, optional
        FMU outputs taken as y (default: every real output).
    start : dict, optional
        Values set before initialisation, by variable name.
    inputs : dict of str to float, optional
        Input values at the operating point (default: their start values).
    states : array_like, optional
        The state vector at the operating point (default: the states after initialisation).
    time : float, optional
        Time of the operating point in s (default 0).
    eps : float, optional
        Relative finite-difference step, between 0 and 1 (default 1e-6).
    finite_differences : bool, optional
        Use finite differences even where the FMU provides directional derivatives.

    Returns
    -------
    Linearization
        The matrices (``matrices``: A, B, C, Bf, Bd, Df, Dd), the mapping of FMU elements to u, f, d
        and y, the operating point (``x``, ``inputs``, ``time``), the offsets, the method used and
        notes (e.g. a channel group with no input, written as zeros); ``toml()`` gives them as a
        spec's ``[[agents]]`` table.

    Raises
    ------
    LinearizeError
        A bad ``eps``, ``time`` or ``states``; an FMU that cannot be read, has no model exchange, no
        binary for this platform or no continuous states; an unknown ``start`` or ``inputs``
        variable, or a value outside the min/max its variable declares; a mapping that names no
        such input or output (or an output twice); an FMU that cannot be instantiated or fails
        while evaluated (quoting the last error it logged); derivatives that are not finite; outputs
        that depend directly on u.
    """
    start = dict(start or {})
    _check_arguments(eps, time, states)
    desc = _open(fmu)
    _check_start(desc, start)
    sizes = desc.sizes(start)
    mapping = _mapping(desc, u, f, d, y, sizes)
    names = _Names(desc, sizes, mapping)
    log = LogRouter.get()
    messages = log.register("linearize")
    tmp = scratch_folder("linearize")
    model = None
    try:
        unzipdir = extract(str(desc.path), unzipdir=str(tmp / "fmu"))
        try:
            model = _Model(desc, unzipdir, start, time, log, messages)
        except Exception as exc:  # noqa: BLE001 - fmpy raises plain exceptions for failed calls
            raise LinearizeError(desc.path, "(FMU)", f"cannot be instantiated and initialised ({exc})"
                                 f"{_said(messages)}") from None
        x0, w0 = _operating_point(model, desc, names, states, inputs)
        F0, G0 = model.evaluate(x0, w0, mapping["y"])
        J = _finite_differences(model, names, x0, w0, eps)
        model.evaluate(x0, w0, mapping["y"])
        J, method, step = _prefer_directional(model, desc, names, J, eps, finite_differences)
    finally:
        if model is not None:
            try:
                model.free()
            except Exception:  # noqa: BLE001 - nothing more to learn from a failing free
                pass
        log.release(["linearize"])
        shutil.rmtree(tmp, ignore_errors=True)
    matrices, Du, offsets, notes = _assemble(desc, names, J, x0, w0, F0, G0)
    real_inputs = sum(v.causality == "input" and v.kind == "float" for v in desc.variables.values())
    return Linearization(desc.path, desc.fmi, mapping, names.states, time, x0, w0, matrices, Du, offsets, method, step,
                         notes, real_inputs)


def _check_arguments(eps: float, time: float, states) -> None:
    if not (math.isfinite(eps) and 0 < eps < 1):
        raise LinearizeError("--eps", shown(eps), "must be a relative step between 0 and 1, e.g. 1e-6")
    if not math.isfinite(time):
        raise LinearizeError("--time", shown(time), "must be a finite number of seconds")
    if states is not None and not np.all(np.isfinite(np.asarray(states, dtype=float))):
        raise LinearizeError("--states", ",".join(map(shown, states)), "must be finite numbers")


def _open(fmu) -> Description:
    """The FMU's description, refused unless it has something to differentiate that runs here."""
    try:
        desc = describe(fmu)
    except DescriptionError as exc:
        raise LinearizeError(fmu, "(FMU)", str(exc)) from None
    if desc.me is None:
        raise LinearizeError(desc.path, "(FMU)", f"{desc.path.name} has no model-exchange interface (co-simulation only): "
                             "it exposes no states to differentiate; take a model from experiments on it with masfdi identify, "
                             "or give the agent's matrices by hand (A, B, C, Bf, Bd, Df, Dd in the spec) and let the "
                             "plant check compare them with the FMU")
    if not desc.runs_here:
        raise LinearizeError(desc.path, "(FMU)", f"no binary for this platform ({desc.platform}); it has: "
                             f"{', '.join(desc.platforms) or 'none'}")
    if not desc.states:
        raise LinearizeError(desc.path, "(FMU)", f"{desc.path.name} exposes no continuous states: give the agent's "
                             "matrices by hand (the plant check compares them with the FMU)")
    return desc


def plant_table(fmu, mapping: dict[str, list[str]], start: dict | None) -> dict:
    """The ``[agents.plant]`` table of a model taken from ``fmu`` (linearized or identified): its file, the
    mapping of its u, f, d and y, and the start values it was taken with."""
    plant = {"fmu": str(fmu), "u": mapping["u"], "y": mapping["y"]}
    for g in ("f", "d"):
        if mapping[g]:
            plant[g] = mapping[g]
    if start:
        plant["start"] = dict(start)
    return plant


def _check_start(desc: Description, start: dict) -> None:
    unknown = sorted(set(start) - set(desc.variables))
    if unknown:
        raise LinearizeError(desc.path, f"start.{unknown[0]}", f"no variable {unknown[0]!r} in {desc.path.name}")
    for name, value in start.items():
        var = desc.variables[name]
        if isinstance(value, list) and not var.is_array:   # else the FMU's own set call says "(invalid index)"
            raise LinearizeError(desc.path, f"start.{name}", f"is a scalar {var.type}, got a list of {len(value)}")
        problem = range_problem(var, value)
        if problem:
            raise LinearizeError(desc.path, f"start.{name}", problem)


def _mapping(desc: Description, u, f, d, y, sizes) -> dict[str, list[str]]:
    """The FMU elements of each channel group; u and y default to every real input and output."""
    if u is None:
        u = [v.name for v in desc.variables.values() if v.causality == "input" and v.kind == "float"]
    if y is None:
        y = [v.name for v in desc.variables.values() if v.causality == "output" and v.kind == "float"]
    mapping = {"u": _elements(desc, u, "input", sizes, "u"), "f": _elements(desc, f, "input", sizes, "f"),
               "d": _elements(desc, d, "input", sizes, "d"), "y": _elements(desc, y, "output", sizes, "y")}
    if not mapping["y"]:
        raise LinearizeError(desc.path, "y", "no FMU output to take as y")
    twice = sorted({e for e in mapping["y"] if mapping["y"].count(e) > 1})
    if twice:
        raise LinearizeError(desc.path, "y", f"{twice[0]} is taken twice: each output of the FMU is one entry of y")
    return mapping


class _Names:
    """The rows and columns of the Jacobian: the state derivatives and y by the states and the inputs w
    (the distinct FMU inputs of u, f and d, in that order)."""

    def __init__(self, desc: Description, sizes, mapping):
        self.states = [e for s, _ in desc.states for e in desc.elements(desc.variables[s], sizes)]
        self.derivatives = [e for _, dv in desc.states for e in desc.elements(desc.variables[dv], sizes)]
        self.w = list(dict.fromkeys(mapping["u"] + mapping["f"] + mapping["d"]))
        self.y = mapping["y"]
        self.mapping = mapping

    @property
    def rows(self) -> list[str]:
        return self.derivatives + self.y

    @property
    def cols(self) -> list[str]:
        return self.states + self.w


def _said(messages) -> str:
    """The FMU's last logged error (else its last message), as ``masfdi run`` quotes it."""
    errors = [m for m in messages if m.startswith(("[error]", "[fatal]"))]
    last = errors[-1] if errors else (messages[-1] if messages else None)
    return f"; it said: {last}" if last else ""


def _operating_point(model: "_Model", desc: Description, names: _Names, states, inputs) -> tuple[np.ndarray, dict]:
    x0 = model.states() if states is None else np.asarray(states, dtype=float)
    if x0.shape != (model.nx,):
        raise LinearizeError(desc.path, "states", f"the FMU has {model.nx} states ({', '.join(names.states)}), "
                             f"got {x0.size} values")
    w0 = {}
    for name in names.w:
        (var, k), = desc.resolve(name, model.sizes)
        w0[name] = float(model._array(var)[0 if k is None else k])
    for name, value in (inputs or {}).items():
        if name not in w0:
            raise LinearizeError(desc.path, f"inputs.{name}", "is not one of the mapped FMU inputs "
                                 f"({', '.join(names.w)})")
        problem = range_problem(desc.resolve(name, model.sizes)[0][0], value)
        if problem:
            raise LinearizeError(desc.path, f"inputs.{name}", problem)
        w0[name] = float(value)
    return x0, w0


def _finite_differences(model: "_Model", names: _Names, x0: np.ndarray, w0: dict, eps: float) -> np.ndarray:
    """Central differences of (F, G) in every state and input, each with its own step ``eps * max(1, |v|)``."""
    n, nw = model.nx, len(names.w)
    J = np.zeros((n + len(names.y), n + nw))
    base = np.concatenate([x0, [w0[k] for k in names.w]])
    for j in range(n + nw):
        delta = eps * max(1.0, abs(base[j]))
        cols = []
        for sign in (1.0, -1.0):
            v = base.copy()
            v[j] += sign * delta
            Fv, Gv = model.evaluate(v[:n], dict(zip(names.w, v[n:])), names.y)
            cols.append(np.concatenate([Fv, Gv]))
        with np.errstate(all="ignore"):   # a model undefined there: refused in _assemble, by name
            J[:, j] = (cols[0] - cols[1]) / (2 * delta)
    return J


def _prefer_directional(model: "_Model", desc: Description, names: _Names, J: np.ndarray, eps: float,
                        finite_differences: bool) -> tuple[np.ndarray, str, float | None]:
    """The FMU's own derivatives where it provides them, trusted only where finite differences confirm them:
    (the Jacobian, the method as said, the step used or None)."""
    method = f"central finite differences, step {eps:g} x max(1, |value|) per variable"
    if not desc.directional_derivatives:
        return J, method + " (the FMU provides no directional derivatives)", eps
    if finite_differences:
        return J, method, eps
    Jd = model.directional(names.rows, names.cols)
    gap = np.abs(Jd - J) / np.maximum(1.0, np.abs(J))
    r, c = np.unravel_index(int(np.argmax(gap)), gap.shape)
    if gap[r, c] <= DIRECTIONAL_AGREEMENT:
        return Jd, f"the FMU's directional derivatives (central finite differences agree to {gap[r, c]:.1e}, relative)", None
    return J, method + (f"; the FMU's directional derivatives disagree with them (d {names.rows[r]} / d {names.cols[c]}: "
                        f"{Jd[r, c]:.6g} against {J[r, c]:.6g}), so they were not used"), eps


def _assemble(desc: Description, names: _Names, J: np.ndarray, x0: np.ndarray, w0: dict, F0: np.ndarray,
              G0: np.ndarray):
    """The agent's matrices from the Jacobian, with what masfdi's model cannot hold refused (no finite
    derivatives, feedthrough of u) or stated (a constant term, a group with no input)."""
    mapping = names.mapping
    if not np.all(np.isfinite(J)):
        r, c = np.argwhere(~np.isfinite(J))[0]
        raise LinearizeError(desc.path, "(FMU)", f"its derivatives at the operating point are not finite (d "
                             f"{names.rows[r]} / d {names.cols[c]} = {shown(J[r, c])}): linearize at an operating point "
                             "where the model is defined (--states, --input, --set)")
    n = len(names.states)
    col = {name: n + k for k, name in enumerate(names.w)}

    def cols(group, rows):
        idx = [col[name] for name in mapping[group]]
        return J[rows][:, idx] if idx else np.zeros((len(range(*rows.indices(J.shape[0]))), 1))

    fx, gy = slice(0, n), slice(n, n + len(names.y))
    m = {"A": J[fx][:, :n], "B": cols("u", fx), "C": J[gy][:, :n], "Bf": cols("f", fx), "Bd": cols("d", fx),
         "Df": cols("f", gy), "Dd": cols("d", gy)}
    Du = cols("u", gy)
    notes = []   # no u: said by Linearization.no_input
    for g in ("f", "d"):
        if not mapping[g]:
            notes.append(f"no FMU input mapped to {g}: B_{g} and D_{g} are written as zeros"
                         + (" (the scenario presets replace the fault matrices)" if g == "f" else ""))
    scale = max(1.0, float(np.max(np.abs(J))) if J.size else 1.0)
    if np.max(np.abs(Du)) > SIMPLE * scale:
        raise LinearizeError(desc.path, "y", "the outputs depend directly on u (dG/du = "
                             f"{np.array2string(Du, precision=4)}): masfdi's agent model y = C x + D_f f + D_d d has no "
                             "feedthrough of u; take other outputs, or give the matrices by hand")
    W = np.array([w0[k] for k in names.w])
    Jw = J[:, n:]
    offsets = {"x'": F0 - (m["A"] @ x0 + Jw[fx] @ W), "y": G0 - (m["C"] @ x0 + Jw[gy] @ W)}
    for off in offsets.values():
        off[np.abs(off) <= SIMPLE * max(1.0, float(np.max(np.abs(np.concatenate([F0, G0])))))] = 0.0
    return m, Du, offsets, notes


def operating_inputs(plant, u) -> dict[str, float]:
    """The FMU inputs of an agent's operating point: f and d at 0, the u channels at ``u`` (None: their
    start values), for a plant table of a spec (:class:`masfdi.model.spec.PlantFMU`)."""
    desc = describe(plant.fmu)
    sizes = desc.sizes(plant.start_values)
    u_elements = _elements(desc, plant.u, "input", sizes, "u")
    zero = _elements(desc, plant.f or (), "input", sizes, "f") + _elements(desc, plant.d or (), "input", sizes, "d")
    inputs = {e: 0.0 for e in zero if e not in u_elements}   # no fault, no disturbance
    if u is not None:
        inputs.update(zip(u_elements, map(float, u)))
    return inputs


def spec_linearizer(source: str, plant, x0, u, scenario: str | None = None) -> dict:
    """The matrices of an agent whose plant table says ``linearize = true``, for
    :func:`masfdi.model.spec.parse_spec`: at the states ``x0`` (default: the FMU's after initialisation) and the
    control inputs ``u`` on the u channels (default: their start values), f and d at 0, with the plant's
    start values and mapping: the general ones, or (``scenario``) those of that scenario's table, which
    ``plant`` then has applied (``PlantFMU.for_scenario``)."""
    from masfdi.errors import SpecError
    where = f"{plant.where}.linearize" if scenario is None else f"{plant.where}.{scenario}"
    what = f"cannot linearize {Path(plant.fmu).name}" + (f" with scenario {scenario}'s start values" if scenario else "")
    try:
        desc = describe(plant.fmu)
        sizes = desc.sizes(plant.start_values)
        u_elements = _elements(desc, plant.u, "input", sizes, "u")
    except (DescriptionError, LinearizeError, KeyError) as exc:
        raise SpecError(source, where, f"{what}: {exc}") from None
    if u is not None and len(u) != len(u_elements):
        raise SpecError(source, f"{plant.where.removesuffix('.plant')}.u",
                        f"has {len(u)} entries but the plant maps {len(u_elements)} u channels")
    try:
        inputs = operating_inputs(plant, u)
        lin = linearize(plant.fmu, u=plant.u, f=plant.f or (), d=plant.d or (), y=plant.y, start=plant.start_values,
                        inputs=inputs, states=None if x0 is None else list(x0))
    except LinearizeError as exc:
        raise SpecError(source, where, f"{what}: {exc.field}: {exc.problem}" if exc.field != "(FMU)"
                        else f"{what}: {exc.problem}") from None
    offsets = "; ".join(f"{k} offset {v.tolist()}" for k, v in lin.offsets.items() if v.size and abs(v).max() > 0)
    under = f" with scenario {scenario}'s start values" if scenario else ""
    note = (f"linearized at t = 0{under}, states {', '.join(lin.states)} = {lin.x.tolist()}, inputs "
            f"{', '.join(f'{k} = {v:g}' for k, v in lin.inputs.items()) or 'none'}; {lin.method}"
            + (f"; constant terms masfdi's model does not have: {offsets}" if offsets else ""))
    return {**{k: v.tolist() for k, v in lin.matrices.items()}, "x0": lin.x.tolist(),
            "u": [lin.inputs[e] for e in lin.mapping["u"]] if lin.mapping["u"] else [0.0], "note": note}
