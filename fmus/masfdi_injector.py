"""Fault-injection FMU of one agent (``masfdi augment``): it sits on the wire from the user's controller
to the agent's plant and adds the actuator fault pulses to the control input it passes on.

Inputs ``u_in[k]`` (what the controller sends), outputs ``u_out[k] = u_in[k] + f[k]`` (to the plant) and
``u_pass[k] = u_in[k]`` (to the observers: the control input without the fault, with the same timing as
``u_out``). Under Jacobi coupling the component adds one communication step between controller and
plant (its outputs after ``doStep(t_k, h)`` are the inputs held over the step plus the pulses at
t_{k+1}); ``u_pass`` has that step too, so the observers see the u the plant was sent, minus the fault.

As a sensor injector (``masfdi augment`` with sensor faults; data ``"outputs": ny``) the same component
sits on the agent's plant outputs and control inputs at once: ``u_in`` is ``[y; u]`` (y from the plant,
u as the plant receives it), ``u_out`` is ``[y + f_s; u]`` one communication step later, to the user's
components that read y (where the agent has sensor faults) and to the observers. The observers then
see every (u, y) pair of a step together, one step late, so their estimate stays exact.

Data: ``resources/injector.json``; parameters ``fault_start[e]``, ``fault_stop[e]``,
``fault_amplitude_e[k]`` as the stimulus FMU's (one vector per episode), and ``noise_power``,
``noise_correlation_time``, ``noise_seed``: a band-limited disturbance added to ``u_out`` only (the
observers do not know it), the generator and conventions of the masfdi plant's noise
(docs/architecture.md "Noise"; power 0: none). It stands for the process noise the design assumes,
which a user's deterministic system does not have: without it the thresholds would be calibrated on
the plants' numerical error alone.
"""
import math

import masfdi_contract
import masfdi_runtime
from pythonfmu import Integer, Real

from masfdi_slave import MasfdiSlave


class MasfdiInjector(MasfdiSlave):
    """Actuator fault pulses added to a control input on its way to the plant."""

    role = "injector"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = self.data
        self.nu = int(data["nu"])
        ny = int(data.get("outputs", 0))
        self.description = (f"Actuator fault injection of agent {self.agent} (masfdi)" if not ny else
                            f"Sensor fault injection of agent {self.agent}: its {ny} measured outputs plus the "
                            f"sensor faults and its {self.nu - ny} control inputs, one communication step later (masfdi)")

        def channel(k):
            return (f"measured output {k + 1}" if k < ny else f"control input {k - ny + 1}") + f" of agent {self.agent}"
        episodes = data["episodes"]
        self.fault_start = [float(e["start"]) for e in episodes]
        self.fault_stop = [float(e["stop"]) for e in episodes]
        self.fault_amplitude = [[float(v) for v in e["amplitude"]] for e in episodes]
        self.u_in = [0.0] * self.nu
        self.u_out = [0.0] * self.nu
        self.u_pass = [0.0] * self.nu
        noise = data["noise"]
        self.noise_power = float(noise["power"])
        self.noise_correlation_time = float(noise["correlation_time"])
        self.noise_seed = int(noise["seed"])
        self._noise = None
        for e in range(len(episodes)):
            self._stored_parameter(masfdi_contract.element("fault_start", e + 1), self.fault_start, e,
                                   f"start of fault episode {e + 1}", "s")
            self._stored_parameter(masfdi_contract.element("fault_stop", e + 1), self.fault_stop, e,
                                   f"end of fault episode {e + 1} (excluded)", "s")
            for k in range(self.nu):
                self._stored_parameter(masfdi_contract.element(masfdi_contract.episode("fault_amplitude", e + 1), k + 1),
                                       self.fault_amplitude[e], k, f"fault added to {channel(k)} during episode {e + 1}")
        self._parameter(Real, "noise_power", "power of the disturbance added to u_out (variance = power / correlation time)",
                        lambda: self.noise_power, lambda v: setattr(self, "noise_power", float(v)), minimum=0)
        self._parameter(Real, "noise_correlation_time", "disturbance correlation time: one sample is held for it",
                        lambda: self.noise_correlation_time,
                        lambda v: setattr(self, "noise_correlation_time", float(v)), unit="s")
        self._parameter(Integer, "noise_seed", "base seed of the disturbance generator (the agent id is the second key)",
                        lambda: self.noise_seed, lambda v: setattr(self, "noise_seed", int(v)), minimum=0)
        if not ny:
            self._inputs("u_in", self.u_in, lambda k: f"control input {k + 1} of agent {self.agent}, as the controller sends it")
            self._outputs(Real, "u_out", self.nu, lambda: self.u_out, lambda k: f"control input {k + 1} plus the fault, to the plant")
            self._outputs(Real, "u_pass", self.nu, lambda: self.u_pass, lambda k: f"control input {k + 1} without the fault, to the observers")
        else:
            self._inputs("u_in", self.u_in, lambda k: f"{channel(k)}, as the plant gives it" if k < ny else
                         f"{channel(k)}, as the plant receives it")
            self._outputs(Real, "u_out", self.nu, lambda: self.u_out, lambda k: f"{channel(k)} plus the sensor fault, one "
                          "step later, to its readers and the observers" if k < ny else f"{channel(k)}, one step later, "
                          "to the observers")
            self._outputs(Real, "u_pass", self.nu, lambda: self.u_pass, lambda k: f"{channel(k)} without the fault, one "
                          "step later")

    def _stored_parameter(self, name, store, k, description, unit=None):
        self._parameter(Real, name, description, lambda: store[k], lambda v: store.__setitem__(k, float(v)), unit)

    def _initialise(self):
        values = self.fault_start + self.fault_stop + [v for a in self.fault_amplitude for v in a] + list(self.u_in)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("a parameter or an input is NaN or infinite")
        self._noise = masfdi_runtime.BandLimitedNoise(self.noise_power, self.noise_correlation_time,
                                                      self.noise_seed, self.agent, self.nu)
        self._evaluate(0, 1.0)

    def _step(self, t, h):
        if not all(math.isfinite(v) for v in self.u_in):
            return "an input u_in is NaN or infinite"
        self._evaluate(self._k + 1, h)
        return None

    def _evaluate(self, k, h):
        """The outputs at t0 + k h from the inputs held now."""
        f = [0.0] * self.nu
        for start, stop, amp in zip(self.fault_start, self.fault_stop, self.fault_amplitude):
            if masfdi_runtime.first_step(start - self._t0, h) <= k < masfdi_runtime.first_step(stop - self._t0, h):
                for n in range(self.nu):
                    f[n] += amp[n]
        d = [0.0] * self.nu
        if self._noise is not None and self.noise_power > 0:
            sample = int(math.floor(k * h / self.noise_correlation_time + masfdi_runtime.GRID_TOLERANCE))
            d = self._noise.sample(sample).tolist()
        for n in range(self.nu):
            self.u_pass[n] = self.u_in[n]
            self.u_out[n] = self.u_in[n] + f[n] + d[n]
