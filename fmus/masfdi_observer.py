"""Observer / residual-evaluator FMU of one agent i (Luenberger observer of the relative model (2)).

Data: ``resources/observer.json`` (written by build_fmus.builder: members (i, N_i), A, B_u, C̄, the designed
gain L, and the members of every neighbour for the isolation decision); numerics: ``masfdi_runtime``.

The input stage forms the relative measurements ``z[b*ny + k + 1] = y{i}[k+1] - y{j_b}[k+1]``.
In ``doStep(t_k, h)`` with the inputs held at ``t_k``: ``r_k = z_k - C̄ x̂_k``; windowed RMS ``J_k``
(``W = round(window/h)`` samples); ``flag_k = J_k > J_th`` (0 before ``t_skip``); ``decision_k`` from
Algorithm 1 (masfdi_runtime.decide) with the own flags and the neighbours' ``flags{j}`` inputs, held by
masfdi_runtime.Confirmation until a new decision has persisted for ``confirm_time``; then
``x̂_{k+1} = Φ x̂_k + Γ [u_k; z_k]``, the exact ZOH of ``x̂' = (A - L C̄) x̂ + B_u u + L z``.
Outputs after the step: ``xhat = x̂_{k+1}``; ``r, J, flag, decision`` at ``t_k``.
Errors return fmi2Discard with an fmi2Error message on the FMI logger (see masfdi_plant.py).
"""
import math

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real

import masfdi_runtime
from masfdi_slave import fmi_guarded, load_resource


@fmi_guarded
class MasfdiObserver(Fmi2Slave):
    """Observer, residual evaluator, flags and isolation decision of one agent."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = load_resource(self, "observer")
        self.description = (f"Observer, residual evaluator and fault isolation of agent {self.agent} "
                            f"(relative model over agents {tuple(data['members'])}) (masfdi)")
        self.fmi_options = {"canHandleVariableCommunicationStepSize": False}
        self.members = tuple(int(j) for j in data["members"])
        self.neighbors = self.members[1:]
        self.ny = int(data["ny"])
        self.input_sizes = [int(s) for s in data["input_sizes"]]
        self.neighbor_members = {int(j): tuple(int(m) for m in ms) for j, ms in data["neighbor_members"].items()}
        A, Bu, C, L = (np.array(data[k], dtype=float) for k in ("A", "Bu", "C", "L"))
        self.C = C
        self._Aobs = A - L @ C
        self._Bobs = np.hstack([Bu, L])
        self.n, self.nz = A.shape[0], C.shape[0]
        self.nu = Bu.shape[1]

        self.J_th = float(data["J_th"])
        self.window = float(data["window"])
        self.t_skip = float(data["t_skip"])
        self.confirm_time = float(data["confirm_time"])
        self.xhat0 = [float(v) for v in data["xhat0"]]

        # all inputs live in one flat buffer [y of the members | u of the members | flags of the neighbours];
        # y_in[j], u_in[j], flags_in[j] are views into it (one finiteness check per step)
        flag_sizes = [(len(self.neighbor_members[j]) - 1) * self.ny for j in self.neighbors]
        ny_all, nu_all = len(self.members) * self.ny, sum(self.input_sizes)
        self._in = np.zeros(ny_all + nu_all + sum(flag_sizes))
        self._in_names = []
        self._y_all = self._in[:ny_all].reshape(len(self.members), self.ny)
        self._u_all = self._in[ny_all:ny_all + nu_all]
        self._flags_all = self._in[ny_all + nu_all:]
        self.y_in = {j: self._y_all[b] for b, j in enumerate(self.members)}
        offsets = np.cumsum([0] + self.input_sizes)
        self.u_in = {j: self._u_all[offsets[b]:offsets[b + 1]] for b, j in enumerate(self.members)}
        offsets = np.cumsum([0] + flag_sizes)
        self.flags_in = {j: self._flags_all[offsets[b]:offsets[b + 1]] for b, j in enumerate(self.neighbors)}
        self.xhat = np.array(self.xhat0)
        self.r = np.zeros(self.nz)
        self.J = np.zeros(self.nz)
        self.flag = np.zeros(self.nz)
        self.decision = 0

        self._phase = "instantiated"
        self._error = None
        self._t0 = 0.0
        self._h = None
        self._k = 0
        self._Phi = self._Gamma = None
        self._rms = None
        self._confirmation = None

        self._param("J_th", "threshold of the residual evaluation J (flag = J > J_th), the same for every component",
                    lambda: self.J_th, lambda v: setattr(self, "J_th", float(v)), tunable=True)
        self._param("window", "length L of the RMS window of eq. (17a) (a whole number of steps)",
                    lambda: self.window, lambda v: setattr(self, "window", float(v)), unit="s")
        self._param("t_skip", "initial transient: flags and decision are held at 0 while t < t_skip",
                    lambda: self.t_skip, lambda v: setattr(self, "t_skip", float(v)), unit="s")
        self._param("confirm_time", "a new isolation decision is announced once it has persisted this long "
                    "(a whole number of steps)",
                    lambda: self.confirm_time, lambda v: setattr(self, "confirm_time", float(v)), unit="s")
        for k in range(self.n):
            self._param(f"xhat0[{k + 1}]", f"initial estimate of the relative-model state {k + 1}",
                        lambda k=k: self.xhat0[k], lambda v, k=k: self.xhat0.__setitem__(k, float(v)))
        for j in self.members:
            who = "own" if j == self.agent else f"neighbour {j}'s"
            for k in range(self.ny):
                self._input(f"y{j}[{k + 1}]", self.y_in[j], k, f"{who} absolute output y{k + 1} (agent {j})")
        for j, s in zip(self.members, self.input_sizes):
            who = "own" if j == self.agent else f"neighbour {j}'s"
            for k in range(s):
                self._input(f"u{j}[{k + 1}]", self.u_in[j], k, f"{who} control input u{k + 1} (agent {j})")
        for j in self.neighbors:
            for m in range(len(self.flags_in[j])):
                self._input(f"flags{j}[{m + 1}]", self.flags_in[j], m,
                            f"flag {m + 1} of neighbour {j}'s observer (0/1)", discrete=True)
        for k in range(self.n):
            self._output(Real, f"xhat[{k + 1}]", f"estimate of the relative-model state {k + 1} (x_Ni)",
                         lambda k=k: self.xhat[k])
        for m in range(self.nz):
            b, c = divmod(m, self.ny)
            what = f"block of neighbour {self.neighbors[b]}, channel {c + 1}"
            self._output(Real, f"r[{m + 1}]", f"residual {m + 1} ({what})", lambda m=m: self.r[m])
        for m in range(self.nz):
            self._output(Real, f"J[{m + 1}]", f"windowed RMS evaluation of residual {m + 1}", lambda m=m: self.J[m])
        for m in range(self.nz):
            self._output(Real, f"flag[{m + 1}]", f"alarm of residual {m + 1}: 1 if J > J_th (and t >= t_skip)",
                         lambda m=m: self.flag[m], discrete=True)
        self._output(Integer, "decision", "agent named faulty by Algorithm 1 (0 = none)",
                     lambda: self.decision, discrete=True)

    # ------------------------------------------------------------------ helpers
    def _param(self, name, description, getter, setter, unit=None, tunable=False):
        def guarded(v, name=name, setter=setter):
            if self._phase == "running" and not tunable:
                self._fail(f"fixed parameter {name} set after initialisation")
                return
            setter(v)
        self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.tunable if tunable else Fmi2Variability.fixed,
                                    description=description, getter=getter, setter=guarded))
        if unit:
            self.units[name] = unit

    def _input(self, name, store, k, description, discrete=False):
        self._in_names.append(name)
        self.register_variable(Real(name, causality=Fmi2Causality.input, start=0.0, description=description,
                                    variability=Fmi2Variability.discrete if discrete else Fmi2Variability.continuous,
                                    getter=lambda s=store, k=k: s[k],
                                    setter=lambda v, s=store, k=k: s.__setitem__(k, v)))

    def _output(self, cls, name, description, getter, discrete=False):
        self.register_variable(cls(name, causality=Fmi2Causality.output, initial=Fmi2Initial.exact,
                                   variability=Fmi2Variability.discrete if discrete else Fmi2Variability.continuous,
                                   description=description, getter=getter))

    def _check_inputs(self):
        if not np.isfinite(self._in).all():
            k = int(np.flatnonzero(~np.isfinite(self._in))[0])
            return f"input {self._in_names[k]} is {float(self._in[k])!r} (NaN or infinite)"
        if not math.isfinite(self.J_th):
            return f"J_th must be finite, got {self.J_th!r}"
        return None

    def z(self):
        """The relative measurements z_i = (y_i - y_j) stacked over the neighbours."""
        return (self._y_all[0] - self._y_all[1:]).ravel()

    def exit_initialization_mode(self):
        if self._phase != "initializing":
            self._fail("exitInitializationMode called without enterInitializationMode")
            return
        self._phase = "running"
        values = [self.window, self.t_skip, self.confirm_time, self._t0] + list(self.xhat0)
        if not all(math.isfinite(v) for v in values):
            self._fail("a parameter (window, t_skip, confirm_time, xhat0) or the start time is NaN or infinite")
            return
        if not self.window > 0:
            self._fail(f"window must be > 0, got {self.window!r}")
            return
        self.xhat = np.array(self.xhat0, dtype=float)
        self.r, self.J, self.flag, self.decision = np.zeros(self.nz), np.zeros(self.nz), np.zeros(self.nz), 0
        self._h, self._k = None, 0

    def do_step(self, current_time, step_size):
        try:
            refusal = self._step_refusal(step_size)
            if refusal:
                return self._fail(refusal)
            if self._h is None:
                samples = int(round(self.window / step_size))
                if samples < 1:
                    return self._fail(f"window ({self.window:g} s) is shorter than one step ({step_size:g} s)")
                try:
                    confirm = masfdi_runtime.steps_per(self.confirm_time, step_size, "confirm_time")
                except ValueError as exc:
                    return self._fail(str(exc))
                self._confirmation = masfdi_runtime.Confirmation(confirm)
                self._h = float(step_size)
                self._Phi, self._Gamma = masfdi_runtime.zoh(self._Aobs, self._Bobs, self._h)
                self._rms = masfdi_runtime.WindowedRMS(samples, self.nz)
            refusal = self._clock_refusal(current_time, step_size)
            if refusal:
                return self._fail(refusal)
            t = self._t0 + self._k * self._h
            problem = self._check_inputs()
            if problem:
                return self._fail(problem)
            z = self.z()
            u = self._u_all
            r = z - self.C @ self.xhat
            J = self._rms.push(r)
            armed = t >= self.t_skip - 1e-9 * self._h
            flag = (J > self.J_th).astype(float) if armed else np.zeros(self.nz)
            if (flag > 0.5).any() or (self._flags_all > 0.5).any():
                patterns = {self.agent: (self.members, masfdi_runtime.block_pattern(flag, self.ny))}
                for j in self.neighbors:
                    patterns[j] = (self.neighbor_members[j], masfdi_runtime.block_pattern(self.flags_in[j], self.ny))
                candidate = int(masfdi_runtime.decide(patterns))
            else:
                candidate = 0  # what decide() returns when no block has fired, without building the patterns
            decision = int(self._confirmation.update(candidate))
            self.xhat = self._Phi @ self.xhat + self._Gamma @ np.concatenate([u, z])
            self.r, self.J, self.flag, self.decision = r, J, flag, decision
            self._k += 1
            return True
        except Exception as exc:  # never let an exception become fmi2Fatal
            return self._fail(f"internal error in doStep: {exc!r}")
