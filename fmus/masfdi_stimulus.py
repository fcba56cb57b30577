"""Stimulus FMU of one agent: the control inputs u (steps from t = 0) and the fault pulses f.

Data: ``resources/stimulus.json`` (written by build_fmus.builder). Numerics: none.
Outputs after ``doStep(t, h)`` are the values at ``t + h``; at initialisation the values at the start time.
Time is ``t_k = t0 + k h`` from the step counter while the step size stays the same.
Errors (NaN parameters, bad step size, calls out of order) return fmi2Discard (the strongest status a
pythonfmu 0.7 slave can return without fmi2Fatal) with an fmi2Error message on the FMI logger.
"""
import math

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

from masfdi_slave import fmi_guarded, load_resource

_TIME_EPS = 1e-9  # relative: times within this of an episode edge count as on the edge


@fmi_guarded
class MasfdiStimulus(Fmi2Slave):
    """Control inputs and fault pulses of one agent."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        data = load_resource(self, "stimulus")
        self.description = f"Control inputs and fault pulses of agent {self.agent} (masfdi)"
        self.fmi_options = {"canHandleVariableCommunicationStepSize": True}
        self.nu, self.nf = int(data["nu"]), int(data["nf"])
        self.u_amplitude = [float(v) for v in data["u_amplitude"]]
        episodes = data["episodes"]
        self.fault_start = [float(e["start"]) for e in episodes]
        self.fault_stop = [float(e["stop"]) for e in episodes]
        self.fault_amplitude = [[float(v) for v in e["amplitude"]] for e in episodes]
        self.u = [0.0] * self.nu
        self.f = [0.0] * self.nf
        self._phase = "instantiated"
        self._error = None
        self._t0 = 0.0
        self._base, self._h, self._k = 0.0, None, 0

        for k in range(self.nu):
            self._param(f"u_amplitude[{k + 1}]", self.u_amplitude, k, f"step amplitude of control input {k + 1}")
        for e in range(len(episodes)):
            self._param(f"fault_start[{e + 1}]", self.fault_start, e, f"start of fault episode {e + 1}", "s")
            self._param(f"fault_stop[{e + 1}]", self.fault_stop, e, f"end of fault episode {e + 1} (excluded)", "s")
            for k in range(self.nf):
                self._param(f"fault_amplitude[{e + 1},{k + 1}]", self.fault_amplitude[e], k,
                            f"amplitude of fault channel {k + 1} during episode {e + 1}")
        for k in range(self.nu):
            self._output(f"u[{k + 1}]", self.u, k, f"control input {k + 1} of agent {self.agent}")
        for k in range(self.nf):
            self._output(f"f[{k + 1}]", self.f, k, f"fault signal {k + 1} of agent {self.agent}")
        self._evaluate(0.0)

    # ------------------------------------------------------------------ variables
    def _param(self, name, store, k, description, unit=None):
        def setter(v, store=store, k=k, name=name):
            if self._phase == "running":
                self._fail(f"fixed parameter {name} set after initialisation")
            store[k] = float(v)
        self.register_variable(Real(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                                    description=description, getter=lambda store=store, k=k: store[k],
                                    setter=setter))
        if unit:
            self.units[name] = unit

    def _output(self, name, store, k, description):
        self.register_variable(Real(name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                    initial=Fmi2Initial.exact, description=description,
                                    getter=lambda store=store, k=k: store[k]))

    def exit_initialization_mode(self):
        if self._phase != "initializing":
            self._fail("exitInitializationMode called without enterInitializationMode")
            return
        self._phase = "running"
        values = self.u_amplitude + self.fault_start + self.fault_stop + [v for a in self.fault_amplitude for v in a]
        if not all(math.isfinite(v) for v in values) or not math.isfinite(self._t0):
            self._fail("a parameter or the start time is NaN or infinite")
            return
        self._base, self._h, self._k = self._t0, None, 0
        self._evaluate(self._t0)

    def do_step(self, current_time, step_size):
        try:
            refusal = self._step_refusal(step_size)
            if refusal:
                return self._fail(refusal)
            if not math.isfinite(current_time):
                return self._fail(f"current time must be finite, got {current_time!r}")
            expected = self._base + self._k * self._h if self._h is not None else self._base
            if abs(current_time - expected) > 1e-6 * step_size + 1e-12 * max(1.0, abs(expected)):
                return self._fail(f"doStep at t = {current_time!r}, but the previous step ended at {expected!r}")
            if self._h is None or abs(step_size - self._h) > _TIME_EPS * self._h:
                # a new (or the first) step size: a new time base t = base + k h
                self._base, self._h, self._k = expected, float(step_size), 0
            self._k += 1
            self._evaluate(self._base + self._k * self._h)
            return True
        except Exception as exc:  # never let an exception become fmi2Fatal
            return self._fail(f"internal error in doStep: {exc!r}")

    # ------------------------------------------------------------------ model
    def _evaluate(self, t):
        for k in range(self.nu):
            self.u[k] = self.u_amplitude[k] if t >= -_TIME_EPS else 0.0
        f = [0.0] * self.nf
        for start, stop, amp in zip(self.fault_start, self.fault_stop, self.fault_amplitude):
            eps = _TIME_EPS * max(1.0, abs(t))
            if start - eps <= t < stop - eps:
                for k in range(self.nf):
                    f[k] += amp[k]
        self.f[:] = f
