"""What every masfdi slave does alike: report FMI errors without raising, and the first
steps of the FMI 2 call sequence. Copied into every FMU's resources next to the script.

A Python exception in a pythonfmu 0.7 callback is fmi2Fatal and, worse, the wrapper then
releases the slave objects twice (handle_py_exception and the destructor both run
cleanPyObject), which corrupts the host interpreter. So errors are logged with status
fmi2Error and the call returns as a failure (``do_step`` -> False, fmi2Discard), and a bad
value reference or type in get/set is logged the same way instead of raised.

``fmi_guarded`` is a class decorator rather than a base class so that each slave script
still declares exactly one ``class X(Fmi2Slave)``, the form pythonfmu looks for.
"""
import json
import math
import os

from pythonfmu import DefaultExperiment, Fmi2Slave
from pythonfmu.enums import Fmi2Status


def load_resource(slave, role):
    """Read ``resources/<role>.json`` (written by the builder) and set what every masfdi FMU
    takes from it: GUID, agent, model name and default experiment. Returns the data."""
    with open(os.path.join(slave.resources, f"{role}.json"), encoding="utf-8") as fh:
        data = json.load(fh)
    slave.guid = data["guid"]
    slave.agent = int(data["agent"])
    slave.modelName = f"agent{slave.agent}_{role}"
    exp = data["experiment"]
    slave.default_experiment = DefaultExperiment(start_time=exp["start_time"], stop_time=exp["stop_time"],
                                                 step_size=exp["step"])
    slave.units = {}
    return data


def _fail(self, message):
    if self._error is None:
        self._error = message
    self.log(f"{self.instance_name}: {message}", Fmi2Status.error, "logStatusError")
    return False


def _guard(self, what, call, *args, fallback=None):
    try:
        return call(self, *args)
    except Exception as exc:
        self._fail(f"{what}: {exc!r}")
        return None if fallback is None else [fallback] * len(args[0])


def _getter(fmi_name, base, fallback):
    def get(self, vrs):
        return self._guard(fmi_name, base, vrs, fallback=fallback)
    return get


def _setter(fmi_name, base):
    def set_(self, vrs, values):
        self._guard(fmi_name, base, vrs, values)
    return set_


def _step_refusal(self, step_size):
    """Why a doStep must be refused before the model is touched, or None."""
    if self._error is not None:
        return f"instance is in an error state ({self._error}); fmi2Reset it"
    if self._phase == "terminated":
        return "doStep called after fmi2Terminate"
    if self._phase != "running":
        return "doStep called before exitInitializationMode"
    if not (math.isfinite(step_size) and step_size > 0):
        return f"communication step size must be positive and finite, got {step_size!r}"
    return None


def _clock_refusal(self, current_time, step_size):
    """For an FMU that needs a constant step ``self._h``: why this doStep does not continue
    t = t0 + k h (``self._k`` steps done), or None."""
    if abs(step_size - self._h) > 1e-9 * self._h:
        return (f"step size changed from {self._h!r} to {step_size!r}; "
                "this FMU needs a constant communication step")
    expected = self._t0 + self._k * self._h
    if not (abs(current_time - expected) <= 1e-6 * self._h + 1e-12 * max(1.0, abs(expected))):
        return f"doStep at t = {current_time!r}, expected t = {expected!r} (step {self._k})"
    return None


def setup_experiment(self, start_time, stop_time=None, tolerance=None):
    self._t0 = float(start_time)


def enter_initialization_mode(self):
    if self._phase != "instantiated":
        self._fail("enterInitializationMode called twice (reset the instance first)")
        return
    self._phase = "initializing"


def terminate(self):
    self._phase = "terminated"


def fmi_guarded(cls):
    """Give ``cls`` the guarded accessors, ``_fail``, ``_guard``, ``_step_refusal``, ``_clock_refusal``,
    ``setup_experiment``,
    ``enter_initialization_mode`` and ``terminate``. The class keeps ``_error`` (first
    error, None while healthy), ``_phase`` and ``_t0``."""
    members = {
        "_fail": _fail, "_guard": _guard, "_step_refusal": _step_refusal,
        "_clock_refusal": _clock_refusal,
        "get_real": _getter("fmi2GetReal", Fmi2Slave.get_real, float("nan")),
        "get_integer": _getter("fmi2GetInteger", Fmi2Slave.get_integer, 0),
        "get_boolean": _getter("fmi2GetBoolean", Fmi2Slave.get_boolean, False),
        "get_string": _getter("fmi2GetString", Fmi2Slave.get_string, ""),
        "set_real": _setter("fmi2SetReal", Fmi2Slave.set_real),
        "set_integer": _setter("fmi2SetInteger", Fmi2Slave.set_integer),
        "set_boolean": _setter("fmi2SetBoolean", Fmi2Slave.set_boolean),
        "set_string": _setter("fmi2SetString", Fmi2Slave.set_string),
        "setup_experiment": setup_experiment,
        "enter_initialization_mode": enter_initialization_mode,
        "terminate": terminate,
    }
    for name, fn in members.items():
        setattr(cls, name, fn)
    return cls
