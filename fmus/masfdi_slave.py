"""``MasfdiSlave``: what every masfdi FMU does alike. Copied into every FMU's resources next to its script.

A subclass (one per FMU kind, ``class MasfdiPlant(MasfdiSlave)``; pythonfmu >= 0.6.9 instantiates the
most derived ``Fmi2Slave`` subclass of the script) sets ``role`` and ``constant_step``, registers its
variables in ``__init__`` with ``_parameter`` / ``_inputs`` / ``_outputs``, and implements

* ``_initialise()``: check the parameters and inputs, set the initial state and outputs; raise
  ``ValueError`` with the reason if they cannot be used;
* ``_start_stepping(h)`` (constant-step kinds): the first step size is known; return a reason to
  refuse it, or None;
* ``_step(t, h)``: advance [t, t + h); return a reason to refuse the step, or None.

The base class owns the FMI call sequence (phases), the clock check t = t0 + k h for constant-step
kinds, resource loading and error handling. A Python exception in a pythonfmu 0.7 callback is
fmi2Fatal and, worse, the wrapper then releases the slave objects twice (``handle_py_exception`` and
the destructor both run ``cleanPyObject``), which corrupts the host interpreter. So every failure is
logged with status fmi2Error (category ``logStatusError``) and the call returns as a failure: doStep
gives fmi2Discard (the strongest status a pythonfmu slave can return without raising), a refused set
(a bad value reference or type, a fixed parameter after initialisation, a parameter that is NaN or
infinite) is logged at that call, naming the variable and the value, and returns False, which masfdi's
build of the wrapper turns into fmi2Error from that call (pythonfmu's own answers fmi2OK), and so does a
call out of the FMI sequence (a second enterInitializationMode, terminate before initialisation); a get with
a bad value reference or type returns fmi2OK with the reason logged. The instance stays in error
(every later doStep is refused) until fmi2Reset.

What the builder reads from an instance: ``modelName``, ``guid``, ``description``,
``default_experiment``, ``fmi_options`` (capability flags for the XML), ``units`` (variable name ->
unit, added to the XML), ``minimum`` (variable name -> its declared min, added to the XML) and pythonfmu's ``vars`` / ``to_xml()``.
"""
import json
import math
import os

import masfdi_contract
import numpy as np
from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status


class MasfdiSlave(Fmi2Slave):
    role = None             # "stimulus", "plant" or "observer": names the resource file and the model
    constant_step = True    # the model is discretised for one step size: refuse another one

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._phase = "instantiated"
        self._error = None  # the first failure; None while healthy
        self._refused = False  # whether the set being served was refused
        self._t0 = 0.0
        self._h = None      # the step size, once the first doStep has fixed it
        self._k = 0         # steps done
        self.units = {}
        self.minimum = {}  # variable name -> the min its model description declares
        self._input_at = {}    # value reference -> (array, index): where a set writes the input
        self._output_at = {}   # value reference -> (type, current, index): what a get reads
        self._read_plans = {}  # (type, value references) of a get -> its runs, () for pythonfmu's path
        self._write_plans = {}  # value references of a set -> its runs, () for pythonfmu's path
        self.fmi_options = {"canHandleVariableCommunicationStepSize": not self.constant_step}
        self.data = self._load_resource()

    def _load_resource(self):
        """``resources/<role>.json`` (written by the builder): GUID, agent, default experiment, model data."""
        path = os.path.join(self.resources, f"{self.role}.json")
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
        if data.get("format") != masfdi_contract.RESOURCE_FORMAT:
            raise ValueError(f"{path}: format: expected {masfdi_contract.RESOURCE_FORMAT!r} (this FMU's slave), "
                             f"found {data.get('format')!r}")
        self.guid = data["guid"]
        self.agent = int(data["agent"])
        self.modelName = masfdi_contract.component(self.agent, self.role)
        exp = data["experiment"]
        self.default_experiment = DefaultExperiment(start_time=exp["start_time"], stop_time=exp["stop_time"],
                                                    step_size=exp["step"])
        return data

    # ------------------------------------------------------------------ variables
    def _parameter(self, cls, name, description, getter, setter, unit=None, tunable=False, minimum=None):
        """A parameter; a fixed one refuses (and logs) a new value once the instance runs. ``minimum`` is
        declared in the model description (``min``) and refused at the set, as a NaN or infinite Real is:
        no model can use them, and a host learns it from the call that was wrong, not from a later doStep."""
        def guarded(v):
            if self._phase == "running" and not tunable:
                self._fail(f"fixed parameter {name} set after initialisation")
                return
            if cls is Real and not math.isfinite(v):
                self._fail(f"{name} = {v!r} refused: not a finite number")
                return
            if minimum is not None and v < minimum:
                self._fail(f"{name} = {v!r} refused: below its minimum {minimum}")
                return
            setter(v)
        self.register_variable(cls(name, causality=Fmi2Causality.parameter,
                                   variability=Fmi2Variability.tunable if tunable else Fmi2Variability.fixed,
                                   description=description, getter=getter, setter=guarded))
        if unit:
            self.units[name] = unit
        if minimum is not None:
            self.minimum[name] = minimum

    def _inputs(self, name, store, description, discrete=False, buffer=None):
        """Real inputs ``name[1..len(store)]`` read into ``store`` (a list or array, indexed in place);
        ``description(k)`` describes entry k (0-based). When ``store`` is a slice of the 1-d array ``buffer``
        that holds other inputs too, say so: a batched fmi2SetReal then writes ``buffer`` in one go."""
        start = 0
        if buffer is not None:
            start, rest = divmod(store.ctypes.data - buffer.ctypes.data, buffer.itemsize)
            assert rest == 0 and 0 <= start <= buffer.size - len(store) and store.strides == buffer.strides
        for k in range(len(store)):
            var = Real(masfdi_contract.element(name, k + 1), causality=Fmi2Causality.input, start=0.0, description=description(k),
                       variability=Fmi2Variability.discrete if discrete else Fmi2Variability.continuous,
                       getter=lambda k=k: store[k], setter=lambda v, k=k: store.__setitem__(k, v))
            self.register_variable(var)
            self._input_at[var.value_reference] = (store, k) if buffer is None else (buffer, start + k)

    def _outputs(self, cls, name, size, current, description, discrete=False):
        """Outputs ``name[1..size]`` (or the scalar ``name`` when size is None) with ``initial="exact"``;
        ``current()`` is the output now (a sequence of ``size`` entries, or the scalar), ``description(k)``
        describes entry k."""
        for k in ([None] if size is None else range(size)):
            var = cls(name if k is None else masfdi_contract.element(name, k + 1), causality=Fmi2Causality.output,
                      initial=Fmi2Initial.exact,
                      variability=Fmi2Variability.discrete if discrete else Fmi2Variability.continuous,
                      description=description(k), getter=current if k is None else lambda k=k: current()[k])
            self.register_variable(var)
            self._output_at[var.value_reference] = (cls, current, k)

    # ------------------------------------------------------------------ batched get/set
    # pythonfmu's get_real/set_real walk the value references one by one (a dict lookup, a type check
    # and a getter or setter closure each); a master asks for the same value references every step.
    # So a request of inputs or outputs only is turned, once per distinct request, into a plan of
    # runs (one slice of one array each) and served with a slice per run. A request the plan does not
    # cover (parameters, a bad value reference or type) goes to pythonfmu's own path, which says what
    # is wrong. The values are the same Python floats and ints either way.
    def _read_plan(self, vrs, cls):
        runs = []   # [current, first, last + 1, scalar]
        for vr in vrs:
            at = self._output_at.get(vr)
            if at is None or at[0] is not cls:
                return None
            _, current, k = at
            if runs and runs[-1][0] is current and k is not None and runs[-1][2] == k:
                runs[-1][2] = k + 1
            else:
                runs.append([current, k or 0, (k or 0) + 1, k is None])
        return tuple((current, None if scalar else slice(a, b)) for current, a, b, scalar in runs)

    def _write_plan(self, vrs):
        runs = []   # [store, first, last + 1, first entry of values, last + 1]
        for n, vr in enumerate(vrs):
            at = self._input_at.get(vr)
            if at is None:
                return None
            store, k = at
            if runs and runs[-1][0] is store and runs[-1][2] == k:
                runs[-1][2], runs[-1][4] = k + 1, n + 1
            else:
                runs.append([store, k, k + 1, n, n + 1])
        return tuple((store, slice(a, b), slice(m, e)) for store, a, b, m, e in runs)

    def _batched_get(self, vrs, cls, convert, fallback):
        key = (cls, tuple(vrs))
        plan = self._read_plans.get(key)
        if plan is None:
            plan = self._read_plans[key] = self._read_plan(key[1], cls) or ()
        if not plan:
            return fallback(vrs)
        values = []
        for current, index in plan:
            value = current()
            if index is None:
                values.append(convert(value))
            elif isinstance(value, np.ndarray):
                values += value[index].tolist()
            else:
                values += map(convert, value[index])
        return values

    def _batched_set(self, vrs, values, fallback):
        key = tuple(vrs)
        plan = self._write_plans.get(key)
        if plan is None:
            plan = self._write_plans[key] = self._write_plan(key) or ()
        if not plan:
            return fallback(vrs, values)
        for store, index, part in plan:
            store[index] = values[part]
        return None

    # ------------------------------------------------------------------ errors
    def _fail(self, message):
        self._refused = True
        if self._error is None:
            self._error = message
        self.log(f"{self.instance_name}: {message}", Fmi2Status.error, "logStatusError")
        return False

    def _guard(self, what, call, vrs, *args, fallback=None):
        try:
            return call(vrs, *args)
        except Exception as exc:
            self._fail(f"{what}: {exc!r}")
            return None if fallback is None else [fallback] * len(vrs)

    def get_real(self, vrs):
        return self._guard("fmi2GetReal", self._batched_get, vrs, Real, float, super().get_real,
                           fallback=float("nan"))

    def get_integer(self, vrs):
        return self._guard("fmi2GetInteger", self._batched_get, vrs, Integer, int, super().get_integer, fallback=0)

    def get_boolean(self, vrs):
        return self._guard("fmi2GetBoolean", super().get_boolean, vrs, fallback=False)

    def get_string(self, vrs):
        return self._guard("fmi2GetString", super().get_string, vrs, fallback="")

    # A set returns False when it was refused (and logged why): masfdi's build of pythonfmu's wrapper
    # (build_fmus/export_library.py) then returns fmi2Error from that call; pythonfmu's own ignores it.
    def set_real(self, vrs, values):
        self._refused = False
        self._guard("fmi2SetReal", self._batched_set, vrs, values, super().set_real)
        return not self._refused

    def set_integer(self, vrs, values):
        self._refused = False
        self._guard("fmi2SetInteger", super().set_integer, vrs, values)
        return not self._refused

    def set_boolean(self, vrs, values):
        self._refused = False
        self._guard("fmi2SetBoolean", super().set_boolean, vrs, values)
        return not self._refused

    def set_string(self, vrs, values):
        self._refused = False
        self._guard("fmi2SetString", super().set_string, vrs, values)
        return not self._refused

    # canGetAndSetFMUstate is false: pythonfmu's copy of the variables is no state of these models. masfdi's
    # wrapper answers fmi2Error without calling these; under pythonfmu's own they say so in the log.
    def _get_fmu_state(self):
        self.log(f"{self.instance_name}: fmi2GetFMUstate is not supported by this FMU (canGetAndSetFMUstate "
                 "is false): the state it returns restores nothing", Fmi2Status.error, "logStatusError")
        return {}

    def _set_fmu_state(self, state):
        self.log(f"{self.instance_name}: fmi2SetFMUstate is not supported by this FMU (canGetAndSetFMUstate "
                 "is false): nothing was restored", Fmi2Status.error, "logStatusError")

    # ------------------------------------------------------------------ the call sequence
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._t0 = float(start_time)

    # A call out of the FMI sequence returns False (logged why): masfdi's build of the wrapper answers
    # fmi2Error from it, as the native FMUs do; pythonfmu's own answers fmi2OK whatever these return.
    def enter_initialization_mode(self):
        if self._phase != "instantiated":
            return self._fail("enterInitializationMode called twice (reset the instance first)")
        self._phase = "initializing"

    def exit_initialization_mode(self):
        if self._phase != "initializing":
            return self._fail("exitInitializationMode called without enterInitializationMode")
        self._phase = "running"
        try:
            if not math.isfinite(self._t0):
                raise ValueError(f"the start time is NaN or infinite ({self._t0!r})")
            self._h, self._k = None, 0
            self._initialise()
        except ValueError as exc:
            self._fail(str(exc))
        except Exception as exc:  # never let an exception become fmi2Fatal
            self._fail(f"internal error in exitInitializationMode: {exc!r}")

    def terminate(self):
        if self._phase in ("instantiated", "initializing"):
            return self._fail("terminate called before exitInitializationMode (FMI 2.0 allows it once the "
                              "instance is initialised)")
        self._phase = "terminated"

    def do_step(self, current_time, step_size):
        try:
            refusal = self._step_refusal(step_size)
            if refusal is None and self.constant_step:
                if self._h is None:
                    refusal = self._start_stepping(float(step_size))
                    if refusal is None:
                        self._h = float(step_size)
                if refusal is None:
                    refusal = self._clock_refusal(current_time, step_size)
            if refusal is None:
                refusal = self._step(current_time, step_size)
            if refusal is not None:
                return self._fail(refusal)
            if self.constant_step:
                self._k += 1
            return True
        except Exception as exc:  # never let an exception become fmi2Fatal
            return self._fail(f"internal error in doStep: {exc!r}")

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
        """Why this doStep does not continue t = t0 + k h with the constant step h, or None."""
        if abs(step_size - self._h) > 1e-9 * self._h:
            return (f"step size changed from {self._h!r} to {step_size!r}; "
                    "this FMU needs a constant communication step")
        expected = self._t0 + self._k * self._h
        if not (abs(current_time - expected) <= 1e-6 * self._h + 1e-12 * max(1.0, abs(expected))):
            return f"doStep at t = {current_time!r}, expected t = {expected!r} (step {self._k})"
        return None

    # ------------------------------------------------------------------ what a kind implements
    def _initialise(self):
        raise NotImplementedError

    def _start_stepping(self, h):
        return None

    def _step(self, t, h):
        raise NotImplementedError
