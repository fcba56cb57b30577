"""Plant FMU of one agent: x' = A x + B u + Bf f + Bd d,  y = C x + Df f + Dd d.

Data: ``resources/plant.json`` (written by masfdi.build_fmus.builder); numerics: ``masfdi_runtime`` (a copy of
masfdi/runtime.py in the resources). Exact zero-order-hold discretisation per step, cached per step size.
After ``doStep(t_k, h)``: ``x = x(t_{k+1})`` and ``y = C x(t_{k+1}) + Df f_k + Dd d_k``; at initialisation
``y = C x0 + Df f + Dd d_0``. With ``internal_noise`` the disturbance is band-limited white noise, sample
``n = k // (t_c / h)`` of ``Generator(PCG64(SeedSequence([noise_seed, agent])))``; otherwise the input ``d``.
Errors (NaN/inf inputs or parameters, bad or changing step size, calls out of order) return fmi2Discard
with an fmi2Error message on the FMI logger; the instance then stays in error until fmi2Reset.
"""
import math

import numpy as np
from pythonfmu import Boolean, Integer, Real

import masfdi_contract
import masfdi_runtime
from masfdi_slave import MasfdiSlave


class MasfdiPlant(MasfdiSlave):
    """One agent's linear plant with optional internal band-limited noise."""

    role = "plant"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = self.data
        self.description = f"Plant of agent {self.agent}, exact ZOH per communication step (masfdi)"
        m = {k: np.array(data[k], dtype=float) for k in ("A", "B", "Bf", "Bd", "C", "Df", "Dd")}
        self.A, self.B, self.Bf, self.Bd = m["A"], m["B"], m["Bf"], m["Bd"]
        self.C, self.Df, self.Dd = m["C"], m["Df"], m["Dd"]
        self.n, self.nu, self.nf, self.nd = self.A.shape[0], self.B.shape[1], self.Bf.shape[1], self.Bd.shape[1]
        self.ny = self.C.shape[0]
        self._Ball = np.hstack([self.B, self.Bf, self.Bd])

        # parameters (python lists so that setters and getters stay plain)
        self.x0 = [float(v) for v in data["x0"]]
        self.internal_noise = bool(data["internal_noise"])
        self.noise_power = float(data["noise_power"])
        self.noise_correlation_time = float(data["noise_correlation_time"])
        self.noise_seed = int(data["noise_seed"])
        # inputs in one buffer [u | f | d] (one batched set writes u and f at once); u_in, f_in, d_in view it
        self._in = np.zeros(self.nu + self.nf + self.nd)
        self.u_in = self._in[:self.nu]
        self.f_in = self._in[self.nu:self.nu + self.nf]
        self.d_in = self._in[self.nu + self.nf:]
        self.x = np.array(self.x0)
        self.y = np.zeros(self.ny)

        self._zoh = {}
        self._noise = None
        self._noise_steps = None

        for k in range(self.n):
            self._parameter(Real, masfdi_contract.element("x0", k + 1), f"initial state x{k + 1}",
                            lambda k=k: self.x0[k], lambda v, k=k: self.x0.__setitem__(k, float(v)))
        self._parameter(Boolean, "internal_noise",
                        "true: the disturbance d is the internal band-limited white noise; false: the input d",
                        lambda: self.internal_noise, lambda v: setattr(self, "internal_noise", bool(v)))
        self._parameter(Real, "noise_power", "noise power (PSD height); sample variance = power / correlation time",
                        lambda: self.noise_power, lambda v: setattr(self, "noise_power", float(v)), minimum=0)
        self._parameter(Real, "noise_correlation_time",
                        "noise correlation time t_c: one sample is held for t_c (a whole multiple of the step)",
                        lambda: self.noise_correlation_time,
                        lambda v: setattr(self, "noise_correlation_time", float(v)), unit="s")
        self._parameter(Integer, "noise_seed", "base seed of the noise generator (the agent id is the second key)",
                        lambda: self.noise_seed, lambda v: setattr(self, "noise_seed", int(v)), minimum=0)
        self._inputs("u", self.u_in, lambda k: f"control input {k + 1}", buffer=self._in)
        self._inputs("f", self.f_in, lambda k: f"fault input {k + 1}", buffer=self._in)
        self._inputs("d", self.d_in, lambda k: f"disturbance input (used when internal_noise = false) {k + 1}",
                     buffer=self._in)
        self._outputs(Real, "y", self.ny, lambda: self.y, lambda k: f"measured output {k + 1} of agent {self.agent}")
        self._outputs(Real, "x", self.n, lambda: self.x,
                      lambda k: f"state (for plots only; no observer reads it) {k + 1} of agent {self.agent}")
        try:
            self._initialise()
        except ValueError:
            pass  # start values with inconsistent defaults: reported at exitInitializationMode

    def _disturbance(self, k):
        if not self.internal_noise:
            return self.d_in
        if self._noise_steps is None:  # before the first step: sample 0 (held on [0, t_c))
            return self._noise.sample(0)
        return self._noise.sample(k // self._noise_steps)

    def _check_inputs(self):
        for name, store in (("u", self.u_in), ("f", self.f_in)) + ((("d", self.d_in),) if not self.internal_noise else ()):
            bad = [k + 1 for k in range(len(store)) if not math.isfinite(store[k])]
            if bad:
                return f"input {name}[{bad[0]}] is {float(store[bad[0] - 1])!r} (NaN or infinite)"
        return None

    def _initialise(self):
        problem = self._check_inputs()
        if problem:
            raise ValueError(problem)
        x0 = np.array(self.x0, dtype=float)
        if not np.all(np.isfinite(x0)):
            raise ValueError("initial state x0 is NaN or infinite")
        if self.internal_noise:
            self._noise = masfdi_runtime.BandLimitedNoise(self.noise_power, self.noise_correlation_time,
                                                          self.noise_seed, self.agent, self.nd)
        self._noise_steps = None
        self.x = x0
        d = self._disturbance(0)
        self.y = self.C @ self.x + self.Df @ self.f_in + self.Dd @ d

    def _start_stepping(self, h):
        if self.internal_noise:
            try:
                self._noise_steps = masfdi_runtime.steps_per(self.noise_correlation_time, h, "noise_correlation_time")
            except ValueError as exc:
                return str(exc)
        return None

    def _step(self, t, h):
        problem = self._check_inputs()
        if problem:
            return problem
        Phi, Gamma = self._zoh.get(self._h) or self._zoh.setdefault(self._h, masfdi_runtime.zoh(self.A, self._Ball, self._h))
        d = np.array(self._disturbance(self._k), dtype=float)
        self.x = Phi @ self.x + Gamma @ np.concatenate([self.u_in, self.f_in, d])
        self.y = self.C @ self.x + self.Df @ self.f_in + self.Dd @ d
        return None
