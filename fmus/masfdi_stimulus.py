"""Stimulus FMU of one agent: the control inputs u (steps from t = 0) and the fault pulses f.

For an agent whose plant is an FMU of the user's, also the disturbance d (outputs ``d[k]``, with
``noise`` in the data) and the value of every mapped plant input (outputs ``plant_input[m]``, the sum
of the u, f and d channels mapped to it). The disturbance is the masfdi plant's internal noise:
sample ``n`` of ``Generator(PCG64(SeedSequence([noise_seed, agent])))`` held on [n t_c, (n+1) t_c);
the output at time t is sample floor((t - t0) / t_c), so a plant stepping [t_k, t_k + h) with the
value at t_k sees the sample a masfdi plant draws for step k.

For an agent whose user's plant FMU is driven by a user's controller FMU (``u_input`` in the data), u is
not a step but the controller's output: inputs ``u_in[k]``, and after ``doStep(t_k, h)`` the output u
is the ``u_in`` held over that step (0 before the first step, whatever an engine set during
initialisation), so ``plant_input`` carries it with the faults and the disturbance at t_k + h, and the
observers, which read ``u``, get the u the plant receives (one communication step after the controller,
as ``masfdi augment``'s injector).

Data: ``resources/stimulus.json`` (written by masfdi.build_fmus.builder). Numerics: the noise of
``masfdi_runtime``.
Outputs after ``doStep(t, h)`` are the values at ``t + h``; at initialisation the values at the start time.
Time is ``t_k = t0 + k h`` from the step counter while the step size stays the same.
Errors (NaN parameters, bad step size, calls out of order) return fmi2Discard (the strongest status a
pythonfmu 0.7 slave can return without fmi2Fatal) with an fmi2Error message on the FMI logger.
"""
import math

import masfdi_contract
import masfdi_runtime
from pythonfmu import Integer, Real

from masfdi_slave import MasfdiSlave


class MasfdiStimulus(MasfdiSlave):
    """Control inputs and fault pulses of one agent."""

    role = "stimulus"
    constant_step = False  # functions of time (and of u_in, held): any step, as long as the steps follow each other

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = self.data
        self.description = f"Control inputs and fault pulses of agent {self.agent} (masfdi)"
        self.nu, self.nf = int(data["nu"]), int(data["nf"])
        self.u_input = bool(data.get("u_input"))
        self.u_in = [0.0] * self.nu
        self.u_held = [0.0] * self.nu
        self.u_amplitude = [float(v) for v in data["u_amplitude"]]
        step = data.get("u_step") or {"time": -1.0, "amplitude": self.u_amplitude}
        self.u_step_time = float(step["time"])
        self.u_step_amplitude = [float(v) for v in step["amplitude"]]
        episodes = data["episodes"]
        self.fault_start = [float(e["start"]) for e in episodes]
        self.fault_stop = [float(e["stop"]) for e in episodes]
        self.fault_amplitude = [[float(v) for v in e["amplitude"]] for e in episodes]
        self.u = [0.0] * self.nu
        self.f = [0.0] * self.nf
        self._base = 0.0
        noise = data.get("noise")
        self.nd = int(noise["nd"]) if noise else 0
        self.d = [0.0] * self.nd
        self.noise_power = float(noise["power"]) if noise else 0.0
        self.noise_correlation_time = float(noise["correlation_time"]) if noise else 1.0
        self.noise_seed = int(noise["seed"]) if noise else 0
        self._noise = None
        self.plant_inputs = [[(g, int(k)) for g, k in p["channels"]] for p in data.get("plant_inputs", [])]
        self.plant_input = [0.0] * len(self.plant_inputs)

        if not self.u_input:
            for k in range(self.nu):
                self._stored_parameter(masfdi_contract.element("u_amplitude", k + 1), self.u_amplitude, k,
                                       f"step amplitude of control input {k + 1}")
            self._parameter(Real, "u_step_time", "time of the operating input's step to u_step_amplitude (<= 0: no step)",
                            lambda: self.u_step_time, lambda v: setattr(self, "u_step_time", float(v)), "s")
            for k in range(self.nu):
                self._stored_parameter(masfdi_contract.element("u_step_amplitude", k + 1), self.u_step_amplitude, k,
                                       f"control input {k + 1} from u_step_time on")
        for e in range(len(episodes)):
            self._stored_parameter(masfdi_contract.element("fault_start", e + 1), self.fault_start, e, f"start of fault episode {e + 1}", "s")
            self._stored_parameter(masfdi_contract.element("fault_stop", e + 1), self.fault_stop, e,
                                   f"end of fault episode {e + 1} (excluded)", "s")
            for k in range(self.nf):
                self._stored_parameter(masfdi_contract.element(masfdi_contract.episode("fault_amplitude", e + 1), k + 1),
                                       self.fault_amplitude[e], k,
                                       f"amplitude of fault channel {k + 1} during episode {e + 1}")
        if noise:
            self._parameter(Real, "noise_power", "noise power (PSD height); sample variance = power / correlation time",
                            lambda: self.noise_power, lambda v: setattr(self, "noise_power", float(v)), minimum=0)
            self._parameter(Real, "noise_correlation_time", "noise correlation time t_c: one sample is held for t_c",
                            lambda: self.noise_correlation_time,
                            lambda v: setattr(self, "noise_correlation_time", float(v)), unit="s")
            self._parameter(Integer, "noise_seed", "base seed of the noise generator (the agent id is the second key)",
                            lambda: self.noise_seed, lambda v: setattr(self, "noise_seed", int(v)), minimum=0)
        if self.u_input:
            self._inputs("u_in", self.u_in, lambda k: f"control input {k + 1} of agent {self.agent}, as its controller sends it")
        self._outputs(Real, "u", self.nu, lambda: self.u,
                      (lambda k: f"control input {k + 1} of agent {self.agent}, as its plant receives it") if self.u_input
                      else (lambda k: f"control input {k + 1} of agent {self.agent}"))
        self._outputs(Real, "f", self.nf, lambda: self.f, lambda k: f"fault signal {k + 1} of agent {self.agent}")
        if noise:
            self._outputs(Real, "d", self.nd, lambda: self.d, lambda k: f"disturbance {k + 1} of agent {self.agent}")
        if self.plant_inputs:
            names = [p["name"] for p in data["plant_inputs"]]
            self._outputs(Real, "plant_input", len(self.plant_inputs), lambda: self.plant_input,
                          lambda k: f"the plant FMU's input {names[k]} (sum of "
                                    f"{' + '.join(f'{g}[{c + 1}]' for g, c in self.plant_inputs[k])})")
        self._evaluate()

    def _stored_parameter(self, name, store, k, description, unit=None):
        self._parameter(Real, name, description, lambda: store[k], lambda v: store.__setitem__(k, float(v)), unit)

    def _initialise(self):
        values = self.u_amplitude + [self.u_step_time] + self.u_step_amplitude + self.fault_start + self.fault_stop + [v for a in self.fault_amplitude for v in a]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("a parameter is NaN or infinite")
        if self.nd:
            self._noise = masfdi_runtime.BandLimitedNoise(self.noise_power, self.noise_correlation_time,
                                                          self.noise_seed, self.agent, self.nd)
        self._base = self._t0
        self.u_held[:] = [0.0] * self.nu
        self._evaluate()

    def _step(self, current_time, step_size):
        if not math.isfinite(current_time):
            return f"current time must be finite, got {current_time!r}"
        expected = self._base + self._k * self._h if self._h is not None else self._base
        if abs(current_time - expected) > 1e-6 * step_size + 1e-12 * max(1.0, abs(expected)):
            return f"doStep at t = {current_time!r}, but the previous step ended at {expected!r}"
        if self._h is None or abs(step_size - self._h) > masfdi_runtime.GRID_TOLERANCE * self._h:
            # a new (or the first) step size: a new time base t = base + k h
            self._base, self._h, self._k = expected, float(step_size), 0
        if self.u_input:
            if not all(math.isfinite(v) for v in self.u_in):
                return "an input u_in is NaN or infinite"
            self.u_held[:] = self.u_in
        self._k += 1
        self._evaluate()
        return None

    def _evaluate(self):
        """The outputs at t = base + k h: an edge at t0 is passed from step first_step(t0 - base, h) on
        (before the first step, whose size is not known yet, with h = 1 s: only at or before base)."""
        h, k = (self._h, self._k) if self._h is not None else (1.0, 0)
        if self.u_input:
            self.u[:] = self.u_held
        else:
            self.u[:] = masfdi_runtime.operating_input(k, h, self._base, self.u_amplitude, self.u_step_time,
                                                       self.u_step_amplitude)
        f = [0.0] * self.nf
        for start, stop, amp in zip(self.fault_start, self.fault_stop, self.fault_amplitude):
            if masfdi_runtime.first_step(start - self._base, h) <= k < masfdi_runtime.first_step(stop - self._base, h):
                for n in range(self.nf):
                    f[n] += amp[n]
        self.f[:] = f
        if self._noise is not None:
            t = self._base + k * h if self._h is not None else self._base
            n = int(math.floor((t - self._t0) / self.noise_correlation_time + masfdi_runtime.GRID_TOLERANCE))
            self.d[:] = self._noise.sample(max(n, 0)).tolist()
        if self.plant_inputs:
            values = {"u": self.u, "f": self.f, "d": self.d}
            for m, channels in enumerate(self.plant_inputs):
                self.plant_input[m] = sum(values[g][k] for g, k in channels)
