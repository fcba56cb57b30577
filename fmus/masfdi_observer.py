"""Observer / residual-evaluator FMU of one agent i (Luenberger observer of the relative model (2)).

Data: ``resources/observer.json`` (written by masfdi.build_fmus.builder: members (i, N_i), A, B_u, C̄, the designed
gain L, and the members of every neighbour for the isolation decision); numerics: ``masfdi_runtime``.

The input stage forms the relative measurements ``z[b*ny + k + 1] = y{i}[k+1] - y{j_b}[k+1]``.
In ``doStep(t_k, h)`` with the inputs held at ``t_k``: ``r_k = z_k - C̄ x̂_k``; windowed RMS ``J_k``
(``W = round(window/h)`` samples); ``flag_k = J_k > J_th`` (0 before ``t_skip``); ``decision_k`` from
Algorithm 1 (the function of masfdi_runtime.RULE_FUNCTIONS that ``decision_rule`` selects: 0
masfdi_runtime.decide, naming the nearest single-fault hypothesis within ``max_mismatched_blocks``
blocks, 0 blocks being the paper's exact rule; 1 masfdi_runtime.explain, which also reads the own blocks'
margins log(J/J_th)) with the own flags and the neighbours' ``flags{j}`` inputs, held by
masfdi_runtime.Confirmation until a new decision has persisted for ``confirm_time``; then
``x̂_{k+1} = Φ x̂_k + Γ [u_k; z_k]``, the exact ZOH of ``x̂' = (A - L C̄) x̂ + B_u u + L z``.
Outputs after the step: ``xhat = x̂_{k+1}``; ``r, J, flag, decision`` at ``t_k``.
With ``offset_gain`` (K) not all zero, ``r_k`` has the offset model ``K [x_m; u_k; 1]`` removed, and with
``threshold_slope`` > 0 the flag compares J with ``J_th + slope q_k``, q the windowed RMS of ``|u|``
(masfdi_runtime.Absorber: what masfdi.evaluation.absorb calibrates on the plants).
Errors return fmi2Discard with an fmi2Error message on the FMI logger (see masfdi_plant.py).
"""
import math

import numpy as np
from pythonfmu import Fmi2Causality, Integer, Real
from pythonfmu.enums import Fmi2Status

import masfdi_contract
import masfdi_runtime
from masfdi_slave import MasfdiSlave


class MasfdiObserver(MasfdiSlave):
    """Observer, residual evaluator, flags and isolation decision of one agent."""

    role = "observer"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = self.data
        self.description = (f"Observer, residual evaluator and fault isolation of agent {self.agent} "
                            f"(relative model over agents {tuple(data['members'])}) (masfdi)")
        self._no_threshold = float(data["no_threshold"])
        if float(data["J_th"]) >= self._no_threshold:
            self.description += f"; no threshold built in (J_th = {data['J_th']:g}): it never alarms until J_th is set"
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
        self.max_mismatched_blocks = int(data["max_mismatched_blocks"])
        self.decision_rule = int(data["decision_rule"])
        self.xhat0 = [float(v) for v in data["xhat0"]]
        self._A, self._Bu = A, Bu
        self.offset_gain = [float(v) for v in data.get("offset_gain", [0.0] * (self.nz * (self.n + self.nu + 1)))]
        self.threshold_slope = float(data.get("threshold_slope", 0.0))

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

        self._Phi = self._Gamma = None
        self._rms = None
        self._confirmation = None
        self._absorber = None

        # J >= 0, so a negative J_th would flag every step: refused, as no one could mean it
        self._parameter(Real, "J_th", "threshold of the residual evaluation J (flag = J > J_th), the same for every component",
                        lambda: self.J_th, lambda v: setattr(self, "J_th", float(v)), tunable=True, minimum=0.0)
        self._parameter(Real, "window", "length L of the RMS window of eq. (17a) (a whole number of steps)",
                        lambda: self.window, lambda v: setattr(self, "window", float(v)), unit="s")
        self._parameter(Real, "t_skip", "initial transient: flags and decision are held at 0 while t < t_skip",
                        lambda: self.t_skip, lambda v: setattr(self, "t_skip", float(v)), unit="s", minimum=0.0)
        self._parameter(Real, "confirm_time", "a new isolation decision is announced once it has persisted this long "
                        "(a whole number of steps)",
                        lambda: self.confirm_time, lambda v: setattr(self, "confirm_time", float(v)), unit="s")
        self._parameter(Integer, "max_mismatched_blocks", "isolation rule: the agent named is the single-fault "
                        "hypothesis nearest to the patterns read, if unique and off in at most this many residual "
                        "blocks (0: every pattern exactly, the paper's Algorithm 1)",
                        lambda: self.max_mismatched_blocks,
                        lambda v: setattr(self, "max_mismatched_blocks", int(v)), minimum=0)
        self._parameter(Integer, "decision_rule", "isolation rule's function: 0 the nearest hypothesis within "
                        "max_mismatched_blocks blocks, 1 the hypothesis that explains the fired blocks best (a "
                        "fired block it does not predict costs two silent ones, ties to the own blocks' log(J/J_th))",
                        lambda: self.decision_rule, lambda v: setattr(self, "decision_rule", int(v)), minimum=0)
        self._parameter(Real, "threshold_slope", "adaptive threshold: the flag is J > J_th + threshold_slope x (windowed "
                        "RMS of the members' stacked control inputs) (0: J_th alone)",
                        lambda: self.threshold_slope, lambda v: setattr(self, "threshold_slope", float(v)), minimum=0.0)
        width = self.n + self.nu + 1
        for k in range(len(self.offset_gain)):
            self._parameter(Real, masfdi_contract.element("offset_gain", k + 1),
                            f"offset model of the fault-free residual: entry ({k // width + 1}, {k % width + 1}) of K in "
                            "r_off = K [x_m; u; 1], subtracted from the residual (x_m: the design model driven by u)",
                            lambda k=k: self.offset_gain[k], lambda v, k=k: self.offset_gain.__setitem__(k, float(v)))
        for k in range(self.n):
            self._parameter(Real, masfdi_contract.element("xhat0", k + 1), f"initial estimate of the relative-model state {k + 1}",
                            lambda k=k: self.xhat0[k], lambda v, k=k: self.xhat0.__setitem__(k, float(v)))
        for j in self.members:
            who = "own" if j == self.agent else f"neighbour {j}'s"
            self._inputs(masfdi_contract.member("y", j), self.y_in[j], lambda k, who=who, j=j: f"{who} absolute output y{k + 1} (agent {j})",
                         buffer=self._in)
        for j in self.members:
            who = "own" if j == self.agent else f"neighbour {j}'s"
            self._inputs(masfdi_contract.member("u", j), self.u_in[j], lambda k, who=who, j=j: f"{who} control input u{k + 1} (agent {j})",
                         buffer=self._in)
        for j in self.neighbors:
            self._inputs(masfdi_contract.member("flags", j), self.flags_in[j], lambda m, j=j: f"flag {m + 1} of neighbour {j}'s observer (0/1)",
                         discrete=True, buffer=self._in)
        # registered in the order of the input buffer, so entry k of self._in is input k
        self._in_names = [v.name for v in self.vars.values() if v.causality == Fmi2Causality.input]
        self._outputs(Real, "xhat", self.n, lambda: self.xhat,
                      lambda k: f"estimate of the relative-model state {k + 1} (x_Ni)")
        self._outputs(Real, "r", self.nz, lambda: self.r,
                      lambda m: f"residual {m + 1} (block of neighbour {self.neighbors[m // self.ny]}, "
                                f"channel {m % self.ny + 1})")
        self._outputs(Real, "J", self.nz, lambda: self.J, lambda m: f"windowed RMS evaluation of residual {m + 1}")
        self._outputs(Real, "flag", self.nz, lambda: self.flag,
                      lambda m: f"alarm of residual {m + 1}: 1 if J > J_th (and t >= t_skip)", discrete=True)
        self._outputs(Integer, "decision", None, lambda: self.decision,
                      lambda _: "agent named faulty by Algorithm 1 (0 = none)", discrete=True)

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

    def _initialise(self):
        values = [self.window, self.t_skip, self.confirm_time, self.threshold_slope] + list(self.xhat0) + self.offset_gain
        if not all(math.isfinite(v) for v in values):
            raise ValueError("a parameter (window, t_skip, confirm_time, threshold_slope, xhat0, offset_gain) is NaN "
                             "or infinite")
        if not self.window > 0:
            raise ValueError(f"window must be > 0, got {self.window!r}")
        if self.max_mismatched_blocks < 0:
            raise ValueError(f"max_mismatched_blocks must be >= 0, got {self.max_mismatched_blocks}")
        self._decide = masfdi_runtime.rule_function(self.decision_rule)
        self.xhat = np.array(self.xhat0, dtype=float)
        self.r, self.J, self.flag, self.decision = np.zeros(self.nz), np.zeros(self.nz), np.zeros(self.nz), 0
        if self.J_th >= self._no_threshold and self._phase == "running":
            self.log(f"{self.instance_name}: no threshold set (J_th = {self.J_th:g}): this observer never alarms",
                     Fmi2Status.warning, "logStatusWarning")

    def _start_stepping(self, h):
        samples = masfdi_runtime.window_samples(self.window, h)
        if samples < 1:
            return f"window ({self.window:g} s) is shorter than one step ({h:g} s)"
        try:
            confirm = masfdi_runtime.steps_per(self.confirm_time, h, "confirm_time")
        except ValueError as exc:
            return str(exc)
        self._confirmation = masfdi_runtime.Confirmation(confirm)
        self._Phi, self._Gamma = masfdi_runtime.zoh(self._Aobs, self._Bobs, h)
        self._rms = masfdi_runtime.WindowedRMS(samples, self.nz)
        self._absorber = None
        if self.threshold_slope > 0 or any(self.offset_gain):
            self._absorber = masfdi_runtime.Absorber(self._A, self._Bu, self.offset_gain, self.threshold_slope,
                                                     samples, h)
        self._armed_from = masfdi_runtime.first_step(self.t_skip - self._t0, h)
        return None

    def _step(self, t, h):
        problem = self._check_inputs()
        if problem:
            return problem
        z = self.z()
        u = self._u_all
        r = z - self.C @ self.xhat
        J_th = self.J_th
        if self._absorber is not None:
            if self._absorber.offsets:
                r = r - self._absorber.offset(u)
            J_th = self._absorber.threshold(J_th, u) if self._absorber.slope > 0 else J_th
        J = self._rms.push(r)
        armed = self._k >= self._armed_from
        flag = (J > J_th).astype(float) if armed else np.zeros(self.nz)
        if (flag > 0.5).any() or (self._flags_all > 0.5).any():
            patterns = {self.agent: (self.members, masfdi_runtime.block_pattern(flag, self.ny))}
            for j in self.neighbors:
                patterns[j] = (self.neighbor_members[j], masfdi_runtime.block_pattern(self.flags_in[j], self.ny))
            margins = {self.agent: masfdi_runtime.block_margins(J, J_th, self.ny)} if self.decision_rule else None
            candidate = int(self._decide(patterns, self.max_mismatched_blocks, margins))
        else:
            candidate = 0  # what decide() returns when no block has fired, without building the patterns
        decision = int(self._confirmation.update(candidate))
        self.xhat = self._Phi @ self.xhat + self._Gamma @ np.concatenate([u, z])
        self.r, self.J, self.flag, self.decision = r, J, flag, decision
        return None
