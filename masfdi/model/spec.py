"""Network specification: a TOML file of heterogeneous agents, their graph and a scenario.

``load_spec(path)`` reads and validates a file, ``default_spec()`` returns the
paper's example that ships with the package, and ``Spec.for_scenario`` applies
one of the fault presets of Section IV:

``actuator``  B_f = B_u, D_f = 0, D_d = 0 (faults enter like the control input)
``sensor``    B_f = 0, D_f = I (one additive fault per output channel)
``as-given``  the matrices as written in the file

An agent may name a plant FMU that masfdi did not build (``[agents.plant]``, :class:`PlantFMU`): the
matrices are then the *design model* of that plant. This module reads the table as data (names and
values); whether the FMU has those variables is checked against the FMU by :mod:`masfdi.plants`.

Every problem is reported as a :class:`SpecError` that names the file, the
field and what is wrong, so that the CLI can print one line and exit.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from masfdi.errors import SpecError, shown
from masfdi.files import read_text, user_path
from masfdi.model.decision_rules import DECISION_RULES, DEFAULT as DEFAULT_DECISION_RULE
from masfdi.network import grid_problem
from masfdi.runtime import steps_per

SCENARIOS = ("actuator", "sensor", "as-given")
THRESHOLD_RULES = ("margin", "order-statistic", "gumbel", "gev")  # masfdi.evaluation.thresholds computes them
ISOLATION_MODES = ("structured", "threshold", "dc-ratio", "auto", "robust")  # see masfdi.design.structure,
#                                                    masfdi.design.auto_choice, masfdi.design.robust
FAULT_KINDS = ("actuator", "sensor")
EMBEDDED_NAME = "<embedded paper example>"


PLANT_CHECK_TOLERANCE = 0.1   # plant check: a relative mismatch above this refuses the plant
PLANT_CHECK_WARN = 0.01       # ... above this, a warning


@dataclass(frozen=True)
class PlantFMU:
    """An agent's plant as an FMU of the user's: where it is and how its variables map onto the agent.

    ``u``, ``f``, ``d``: per channel group, the FMU inputs that receive it (each entry an input, an
    element ``name[i]`` of an FMI 3.0 array, or a whole array standing for as many channels as it has
    elements); channels mapped to the same input are added. ``f`` None: the scenario's default (the
    actuator preset adds the faults to the control inputs, f = u; elsewhere no fault can be injected).
    ``d`` None: the FMU makes its own disturbance (masfdi feeds none). ``y``: the FMU outputs that are
    the agent's outputs. ``start``: values set before initialisation (structural parameters of
    FMI 3.0 included, in configuration mode). ``scenarios``: per scenario, ``f`` and ``start``
    entries that replace the general ones (:meth:`for_scenario` applies them). ``tolerance`` and
    ``warn``: the plant check's relative mismatch that refuses the plant and the one that warns.
    ``linearize``: the agent's A, B, C, B_f, B_d, D_f, D_d are not in the spec but taken from the FMU's
    model exchange interface when the spec is read (at x0, or the FMU's initial states, and u), once
    with the general start values and once per scenario table with that scenario's
    (``scenario_models``: scenario -> its matrices, x0, u and how they were taken), because a scenario's
    start values configure another plant. ``identify``: the same, from experiments on the FMU's
    co-simulation interface (masfdi.plants.identify), x0 included (in the identified model's state basis).
    """

    fmu: str
    where: str                                  # the spec field, e.g. "agents[0].plant", for messages
    u: tuple[str, ...]
    y: tuple[str, ...]
    f: tuple[str, ...] | None = None
    d: tuple[str, ...] | None = None
    start: tuple[tuple[str, object], ...] = ()
    scenarios: tuple[tuple[str, tuple[str, ...] | None, tuple[tuple[str, object], ...]], ...] = ()
    tolerance: float = PLANT_CHECK_TOLERANCE
    warn: float = PLANT_CHECK_WARN
    linearize: bool = False                     # the agent's matrices come from the FMU (masfdi.plants.linearize)
    identify: bool = False                      # ... from experiments on it (masfdi.plants.identify)
    identification: dict | None = None          # identify: order, held-out error per pair (Identification.to_json)
    linearized: str | None = None               # how they were taken: the operating point and the method
    scenario_models: tuple[tuple[str, dict], ...] = ()   # linearize: per scenario table, {A, ..., Dd, x0, u, note}
    resolved: bool = False                      # for_scenario applied

    @property
    def start_values(self) -> dict:
        return dict(self.start)

    def for_scenario(self, scenario: str) -> "PlantFMU":
        f, start = self.f, dict(self.start)
        for name, sf, sstart in self.scenarios:
            if name == scenario:
                f = sf if sf is not None else f
                start.update(dict(sstart))
        if f is None and scenario == "actuator":
            f = self.u
        model = dict(self.scenario_models).get(scenario, {})
        return replace(self, f=f, start=tuple(start.items()), scenarios=(), scenario_models=(),
                       linearized=model.get("note", self.linearized),
                       identification=model.get("identification", self.identification), resolved=True)

    def scenario_model(self, scenario: str) -> dict | None:
        """The matrices linearized with ``scenario``'s start values and mapping (None: the general ones hold)."""
        return dict(self.scenario_models).get(scenario)


@dataclass(frozen=True)
class ControllerFMU:
    """An agent's controller as an FMU of the user's, in the loop: ``inputs`` pairs each controller input
    with the agent's output channel it reads (1-based), ``u`` names per control channel the controller
    output that drives it (the plant's u and the observers' u both come from it, so the observers get the
    u the plant really receives); ``start``: values set before initialisation."""

    fmu: str
    where: str
    inputs: tuple[tuple[str, int], ...]
    u: tuple[str, ...]
    start: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class Agent:
    """One agent: x' = A x + B u + Bf f + Bd d,  y = C x + Df f + Dd d."""

    id: int
    neighbors: tuple[int, ...]
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Bf: np.ndarray
    Bd: np.ndarray
    Df: np.ndarray
    Dd: np.ndarray
    x0: np.ndarray
    u: np.ndarray  # step amplitude of each control input
    plant: PlantFMU | None = None  # the user's plant FMU; None: masfdi builds the plant from the matrices
    controller: ControllerFMU | None = None  # the user's controller FMU; None: u is the step amplitude u
    uncertainty: float | None = None  # [agents.uncertainty] relative: bound on the relative error of each
    #                                   entry of A, B, C, Bf that the design plans for (masfdi.design.uncertainty)
    u_step: tuple[float, np.ndarray] | None = None  # (time, u): the operating input steps to u at that time
    uncertainty_from: str | None = None  # [agents.uncertainty] from = "plant check": the model error is the one the
    #                                      plant check measures on the agent's plant FMU (masfdi.design.uncertainty)
    uncertainty_models: tuple[dict[str, np.ndarray], ...] = ()  # [agents.uncertainty] models: the plant is one of
    #                                      these (A, B, C, Bf each; a matrix not given is the design model's)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        return self.C.shape[0]

    @property
    def nf(self) -> int:
        return self.Bf.shape[1]

    @property
    def nd(self) -> int:
        return self.Bd.shape[1]


@dataclass(frozen=True)
class Fault:
    """A rectangular fault pulse of agent ``agent`` on [start, stop)."""

    agent: int
    kind: str
    amplitude: tuple[float, ...]  # one value for every fault channel, or one per channel
    start: float
    stop: float

    def vector(self, nf: int) -> np.ndarray:
        if len(self.amplitude) == 1:
            return np.full(nf, self.amplitude[0])
        return np.array(self.amplitude, dtype=float)


@dataclass(frozen=True)
class Simulation:
    step: float = 0.01
    stop_time: float = 80.0
    seed: int = 1


@dataclass(frozen=True)
class Disturbance:
    power: float = 0.001
    correlation_time: float = 0.1


@dataclass(frozen=True)
class Evaluation:
    window: float = 1.0        # s, L of eq. (17a)
    t_skip: float = 5.0        # s, initial transient: no thresholds calibrated, no alarms raised before
    confirm_time: float = 0.2  # s, a new isolation decision must persist this long
    tail: float = 5.0          # s, after a fault stops, alarms still belong to it while J_r decays
    threshold_margin: float = 1.2  # J_th = margin * sup over the calibration runs (1 = eq. 17 as printed)
    threshold_rule: str = "margin"  # or a rule that meets false_alarm_rate (masfdi.evaluation.thresholds.RULES)
    false_alarm_rate: float | None = None    # target P(an agent raises any false alarm in false_alarm_period)
    false_alarm_period: float | None = None  # s; None: one run (simulation.stop_time - t_skip)
    false_alarm_confidence: float = 0.95     # the target holds with this confidence
    decision_rule: str = "exact"   # Algorithm 1 as printed, "nearest" or "explain" (masfdi.model.decision_rules)
    max_mismatched_blocks: int = 1  # "nearest": the named hypothesis may miss this many blocks
    residual_offset: str = "auto"   # "affine": an offset model of the fault-free residual, calibrated and removed;
    #                                   "auto": affine where it runs on plant FMUs of the user's (Spec.offset_model)
    adaptive_threshold: bool = False  # J_th grows with the windowed RMS of the operating input (calibrated)
    calibration_level: float = 0.5  # those calibrations: the operating input steps to this x u mid-run

    @property
    def block_budget(self) -> int:
        """Blocks the named hypothesis may mismatch: 0 under the exact rule."""
        return DECISION_RULES[self.decision_rule].budget(self.max_mismatched_blocks)

    def period(self, stop_time: float) -> float:
        """The target's period in seconds."""
        return self.false_alarm_period if self.false_alarm_period is not None else stop_time - self.t_skip


@dataclass(frozen=True)
class DesignWeights:
    beta1: float = 1.0
    beta2: float = 1.0
    omega_bar: float = 1.0
    noise_weight: float = 1.0
    isolation: str = "auto"  # how the design keeps faults out of off-signature blocks (masfdi.design.structure);
    #                                "auto" chooses per agent among structured, dc-ratio and L0 (masfdi.design.auto_choice)
    headroom: float = 2.0          # amplitudes of interest = headroom x the listed faults' amplitudes
    open_loop_rate: float = math.log(100.0) / 5.0  # 1/s; default ln(100)/t_skip: own state may run open loop


@dataclass(frozen=True)
class Spec:
    """A validated network. ``scenario`` is None until a preset is applied."""

    name: str
    source: str
    agents: tuple[Agent, ...]
    faults: tuple[Fault, ...]
    simulation: Simulation = field(default_factory=Simulation)
    disturbance: Disturbance = field(default_factory=Disturbance)
    evaluation: Evaluation = field(default_factory=Evaluation)
    design: DesignWeights = field(default_factory=DesignWeights)
    scenario: str | None = None

    def agent(self, agent_id: int) -> Agent:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    @property
    def external(self) -> tuple[int, ...]:
        """The agents whose plant is an FMU of the user's."""
        return tuple(a.id for a in self.agents if a.plant is not None)

    @property
    def controlled(self) -> tuple[int, ...]:
        """The agents whose control input comes from a controller FMU of the user's."""
        return tuple(a.id for a in self.agents if a.controller is not None)

    @property
    def offset_auto_reason(self) -> str | None:
        """Why ``residual_offset = "auto"`` is "none" on a spec with plant FMUs of the user's (None: it is not)."""
        if self.evaluation.residual_offset != "auto" or not self.external:
            return None
        if self.controlled:   # the calibration steps the stimuli's u, which a controlled plant never reads
            return f"controllers in the loop (agents {list(self.controlled)})"
        return None

    @property
    def offset_model(self) -> str:
        """The offset model the run removes: "affine" or "none". "auto" is "affine" where the offset model
        was measured best and runs (plant FMUs of the user's, no controller FMU in the loop); the paper
        network on masfdi's own plants keeps the paper's observer. Engines that cannot run plant FMUs
        refuse such a spec anyway, so the engine does not enter."""
        kind = self.evaluation.residual_offset
        if kind != "auto":
            return kind
        return "affine" if self.external and self.offset_auto_reason is None else "none"

    def for_scenario(self, scenario: str) -> "Spec":
        """The network with the fault matrices of a preset and the faults of that kind."""
        if scenario not in SCENARIOS:
            raise SpecError(self.source, "scenario", f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
        agents = tuple(_apply_preset(_scenario_model(a, scenario), scenario) for a in self.agents)
        agents = tuple(replace(a, plant=a.plant.for_scenario(scenario)) if a.plant is not None else a for a in agents)
        if scenario == "as-given":
            # The printed matrices carry every kind of fault at once: a fault listed for both
            # kinds (same agent, amplitude and interval) is one fault here.
            faults = tuple(f for k, f in enumerate(self.faults)
                           if all((g.agent, g.amplitude, g.start, g.stop) != (f.agent, f.amplitude, f.start, f.stop)
                                  for g in self.faults[:k]))
        else:
            faults = tuple(f for f in self.faults if f.kind == scenario)
        spec = replace(self, agents=agents, faults=faults, scenario=scenario)
        for k, f in enumerate(self.faults):
            if f in faults and len(f.amplitude) not in (1, spec.agent(f.agent).nf):
                raise SpecError(self.source, f"faults[{k}].amplitude",
                                f"has {len(f.amplitude)} entries but agent {f.agent} has "
                                f"{spec.agent(f.agent).nf} fault channels in scenario {scenario!r}")
        return spec


def _scenario_model(a: Agent, scenario: str) -> Agent:
    """The agent with the matrices its plant FMU gave under ``scenario``'s start values (linearize = true);
    the preset then changes them like any spec's."""
    model = a.plant.scenario_model(scenario) if a.plant is not None else None
    if model is None:
        return a
    return replace(a, **{k: np.array(model[k], dtype=float) for k in (*_MATRICES, "x0", "u")})


def _apply_preset(a: Agent, scenario: str) -> Agent:
    if scenario == "actuator":
        return replace(a, Bf=a.B.copy(), Df=np.zeros((a.ny, a.nu)), Dd=np.zeros((a.ny, a.nd)))
    if scenario == "sensor":
        return replace(a, Bf=np.zeros((a.n, a.ny)), Df=np.eye(a.ny))
    return a


# --------------------------------------------------------------------------- reading

def plant_files(spec: Spec) -> dict[str, str]:
    """The plant and controller FMUs of the user's that a command on ``spec`` reads, by the user's name for each: an
    output of the command must not be one of them (masfdi.files.check_not_input)."""
    return {**{f"agent {a.id}'s plant FMU": a.plant.fmu for a in spec.agents if a.plant is not None},
            **{f"agent {a.id}'s controller FMU": a.controller.fmu for a in spec.agents if a.controller is not None}}


def default_spec() -> Spec:
    """The paper's example network (Section IV), shipped inside the package.

    The network is the package's data/paper.toml, validated like any spec file. Messages name its
    source ``<embedded paper example>``, since there is no file of the user's to name.

    Returns
    -------
    Spec
        The validated spec, with no scenario applied yet (``scenario`` is None until
        ``spec.for_scenario(...)``).
    """
    text = resources.files("masfdi").joinpath("data/paper.toml").read_text(encoding="utf-8")
    return parse_spec(tomllib.loads(text), EMBEDDED_NAME)


def load_spec(path: str | Path | None, *, linearizer=None) -> Spec:
    """Read and validate a network spec file (TOML).

    ``None`` gives the embedded default, the paper's example network (``default_spec``). The file is
    read as UTF-8, with or without a byte-order mark, and checked field by field; the first problem
    found is raised, naming the file and the field.

    Parameters
    ----------
    path : str or Path or None
        The spec file, or None for the embedded paper example.
    linearizer : callable, optional
        ``linearizer(source, plant, x0, u)``: the matrices of an agent whose plant table says
        ``linearize = true``, as for ``parse_spec``; ``masfdi.plants.load_spec`` passes the one that
        runs the FMU. Without it such a spec is refused. Not used when ``path`` is None.

    Returns
    -------
    Spec
        The validated spec, with no scenario applied yet (``scenario`` is None until
        ``spec.for_scenario(...)``).

    Raises
    ------
    SpecError
        The file is missing, a folder, unreadable, UTF-16 or not UTF-8 text; it is not valid TOML (a
        JSON design or report file given in its place is named as such); a field is missing, unknown
        or invalid; or an agent's plant says ``linearize = true`` and no ``linearizer`` is given.
        It is an ``InputError``: ``str()`` is the line ``file: field: problem``.

    Examples
    --------
    >>> spec = masfdi.load_spec(None)          # the paper's example network
    >>> [f.agent for f in spec.for_scenario("actuator").faults]
    [1, 4, 3]
    >>> own = masfdi.load_spec("net.toml")     # a network of your own
    """
    if path is None:
        return default_spec()
    path = Path(path)
    text = read_text(path, SpecError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(path, "(file)", _not_toml(text, exc)) from None
    return parse_spec(data, str(path), linearizer=linearizer)


def _not_toml(text: str, exc: Exception) -> str:
    """Why ``text`` is no spec, in the user's terms: a JSON file (a design, a report) given where the
    spec goes is named as such rather than by the TOML parser's first complaint."""
    try:
        data = json.loads(text)
    except ValueError:
        return f"is not valid TOML: {exc}"
    what = "a design file (give it with --design)" if isinstance(data, dict) and \
        str(data.get("format", "")).startswith("masfdi-design/") else "a JSON file"
    return f"is {what}, not a network spec (TOML)"


_TOP_LEVEL = {"name", "simulation", "disturbance", "evaluation", "design", "agents", "faults"}
_AGENT_KEYS = {"id", "neighbors", "A", "B", "C", "Bf", "Bd", "Df", "Dd", "x0", "u", "u_step", "plant", "controller",
               "uncertainty"}
_CONTROLLER_KEYS = {"fmu", "inputs", "u", "start"}
RESIDUAL_OFFSETS = ("auto", "none", "affine")
_PLANT_KEYS = {"fmu", "u", "f", "d", "y", "start", "tolerance", "warn", "linearize", "identify", *SCENARIOS}
_FAULT_KEYS = {"agent", "kind", "amplitude", "start", "stop"}


def _whole_steps(reader: "_Reader", key: str, seconds: float, step: float) -> None:
    """``seconds`` is one or more whole steps (the FMUs' rule, masfdi.runtime.steps_per), or
    ``reader.error`` names ``key``."""
    try:
        steps_per(seconds, step, key)
    except ValueError:
        raise reader.error(key, f"must be a whole multiple of simulation.step ({step:g} s), got {seconds:g} s") \
            from None


INT32 = (-2 ** 31, 2 ** 31 - 1)


class _Reader:
    """Typed access to one TOML table, with errors that name the field."""

    def __init__(self, source: str, table: dict, where: str, allowed: set[str]):
        self.source, self.table, self.where = source, table, where
        if not isinstance(table, dict):
            raise SpecError(source, where or "(top level)", "must be a table")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise SpecError(source, self.name(unknown[0]),
                            f"unknown field; expected one of {', '.join(sorted(allowed))}")

    def name(self, key: str) -> str:
        if not (key and key.isprintable() and key.strip() == key):   # an empty, blank or control-character key
            key = repr(key)
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, problem: str) -> SpecError:
        return SpecError(self.source, self.name(key), problem)

    def has(self, key: str) -> bool:
        return key in self.table

    def raw(self, key: str):
        if key not in self.table:
            raise self.error(key, "missing")
        return self.table[key]

    def number(self, key: str, default: float | None = None, *, positive: bool = False,
               nonnegative: bool = False) -> float:
        if default is not None and key not in self.table:
            return float(default)
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {shown(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.error(key, f"must be > 0, got {value:g}")
        if nonnegative and value < 0:
            raise self.error(key, f"must be >= 0, got {value:g}")
        return value

    def integer(self, key: str, default: int | None = None) -> int:
        if default is not None and key not in self.table:
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {shown(value)}")
        if not INT32[0] <= value <= INT32[1]:
            # every integer of a spec reaches an FMU as an FMI Integer (xs:int): a larger one would be written
            # into a model description no validator accepts, or refused by the FMU after the design and build
            raise self.error(key, f"must fit a 32-bit FMI Integer ({INT32[0]}..{INT32[1]}), got {value}")
        return value

    def matrix(self, key: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
        value = self.raw(key)
        if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
            raise self.error(key, "must be a non-empty list of rows, e.g. [[1.0, 0.0], [0.0, 1.0]]")
        widths = {len(r) for r in value}
        if len(widths) != 1 or 0 in widths:
            raise self.error(key, f"rows have different or zero lengths {sorted(widths)}")
        m = np.array([[self._entry(key, x) for x in r] for r in value], dtype=float)
        expected = (rows if rows is not None else m.shape[0], cols if cols is not None else m.shape[1])
        if m.shape != expected:
            raise self.error(key, f"expected shape {expected[0]}x{expected[1]} but found {m.shape[0]}x{m.shape[1]}")
        return m

    def vector(self, key: str, length: int) -> np.ndarray:
        value = self.raw(key)
        if not isinstance(value, list):
            raise self.error(key, f"must be a list of {length} numbers")
        v = np.array([self._entry(key, x) for x in value], dtype=float)
        if v.shape != (length,):
            raise self.error(key, f"expected {length} entries but found {v.shape[0]}")
        return v

    def _entry(self, key: str, x) -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise self.error(key, f"entries must be finite numbers, got {shown(x)}")
        return float(x)


def _false_alarm_target(r: _Reader) -> dict:
    out = {}
    for key in ("false_alarm_rate", "false_alarm_confidence"):
        if r.has(key):
            value = r.number(key)
            if not 0.0 < value < 1.0:
                raise r.error(key, f"must be a probability strictly between 0 and 1, got {value:g}")
            out[key] = value
    if r.has("false_alarm_period"):
        out["false_alarm_period"] = r.number("false_alarm_period", positive=True)
    rule = r.raw("threshold_rule") if r.has("threshold_rule") else ("gev" if "false_alarm_rate" in out else "margin")
    if not isinstance(rule, str) or rule not in THRESHOLD_RULES:
        raise r.error("threshold_rule", f"unknown rule {rule!r}; expected one of {', '.join(THRESHOLD_RULES)}")
    if rule == "margin" and "false_alarm_rate" in out:
        raise r.error("false_alarm_rate", "a target needs threshold_rule 'gev', 'gumbel' or 'order-statistic'; "
                                          "the margin rule states no rate")
    if rule != "margin" and "false_alarm_rate" not in out:
        raise r.error("false_alarm_rate", f"missing: threshold_rule {rule!r} needs a target rate")
    if rule == "margin":
        for key in ("false_alarm_period", "false_alarm_confidence"):
            if key in out:
                raise r.error(key, "only meaningful with false_alarm_rate")
    if rule != "margin" and r.has("threshold_margin"):
        raise r.error("threshold_margin", f"not used by threshold_rule {rule!r}; remove it or the target")
    out["threshold_rule"] = rule
    return out


def _decision_rule(r: _Reader) -> dict:
    rule = r.raw("decision_rule") if r.has("decision_rule") else DEFAULT_DECISION_RULE
    if not isinstance(rule, str) or rule not in DECISION_RULES:
        raise r.error("decision_rule", f"unknown rule {rule!r}; expected one of {', '.join(DECISION_RULES)}")
    out = {"decision_rule": rule}
    if r.has("max_mismatched_blocks"):
        if not DECISION_RULES[rule].takes_budget:
            takers = " or ".join(repr(n) for n, d in DECISION_RULES.items() if d.takes_budget)
            raise r.error("max_mismatched_blocks", f"only meaningful with decision_rule {takers} "
                                                   f"(the {rule} rule sets its own block budget)")
        budget = r.integer("max_mismatched_blocks")
        if budget < 0:
            raise r.error("max_mismatched_blocks", f"must be >= 0, got {budget}")
        out["max_mismatched_blocks"] = budget
    return out


def _absorption(r: _Reader) -> dict:
    out = {}
    if r.has("residual_offset"):
        kind = r.raw("residual_offset")
        if not isinstance(kind, str) or kind not in RESIDUAL_OFFSETS:
            raise r.error("residual_offset", f"unknown offset model {shown(kind)}; expected one of "
                                             f"{', '.join(RESIDUAL_OFFSETS)}")
        out["residual_offset"] = kind
    if r.has("adaptive_threshold"):
        if not isinstance(r.raw("adaptive_threshold"), bool):
            raise r.error("adaptive_threshold", f"must be true or false, got {shown(r.raw('adaptive_threshold'))}")
        out["adaptive_threshold"] = r.raw("adaptive_threshold")
    if r.has("calibration_level"):
        if out.get("residual_offset") == "none" and not out.get("adaptive_threshold"):
            raise r.error("calibration_level", "only meaningful with residual_offset = 'affine' or "
                                               "adaptive_threshold = true")
        level = r.number("calibration_level", positive=True)
        if level == 1.0:
            raise r.error("calibration_level", "must differ from 1 (the second operating point of the calibration)")
        out["calibration_level"] = level
    if out.get("adaptive_threshold") and r.has("threshold_rule") and r.raw("threshold_rule") != "margin":
        raise r.error("adaptive_threshold", "takes threshold_rule 'margin' only (its slope is fitted to the "
                                            "calibration runs' envelope)")
    return out


def parse_spec(data: dict, source: str, *, linearizer=None) -> Spec:
    """Validate the parsed TOML ``data`` of a spec read from ``source``.

    ``linearizer(source, plant, x0, u)``: the matrices of an agent whose plant table says
    ``linearize = true`` or ``identify = true`` (:func:`masfdi.plants.load_spec` gives the one that runs the
    FMU; for ``identify`` it is also given the spec's ``simulation`` and ``disturbance``); without it such
    a spec is refused."""
    top = _Reader(source, data, "", _TOP_LEVEL)
    name = top.table.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise top.error("name", "must be a string")

    sim_r = _Reader(source, data.get("simulation", {}), "simulation", {"step", "stop_time", "seed"})
    sim = Simulation(step=sim_r.number("step", 0.01, positive=True),
                     stop_time=sim_r.number("stop_time", 80.0, positive=True),
                     seed=sim_r.integer("seed", 1))
    if sim.stop_time < sim.step:
        raise sim_r.error("stop_time", f"must be at least one step ({sim.step:g} s)")
    off_grid = grid_problem(sim.stop_time, sim.step)
    if off_grid:  # every engine runs whole steps: 12.005 s in steps of 0.01 s would silently end at 12 s
        raise sim_r.error("stop_time", off_grid)

    dist_r = _Reader(source, data.get("disturbance", {}), "disturbance", {"power", "correlation_time"})
    dist = Disturbance(power=dist_r.number("power", 0.001, nonnegative=True),
                       correlation_time=dist_r.number("correlation_time", 0.1, positive=True))
    _whole_steps(dist_r, "correlation_time", dist.correlation_time, sim.step)

    ev_r = _Reader(source, data.get("evaluation", {}), "evaluation",
                   {"window", "t_skip", "confirm_time", "tail", "threshold_margin", "threshold_rule",
                    "false_alarm_rate", "false_alarm_period", "false_alarm_confidence", "decision_rule",
                    "max_mismatched_blocks", "residual_offset", "adaptive_threshold", "calibration_level"})
    ev = Evaluation(window=ev_r.number("window", 1.0, positive=True),
                    t_skip=ev_r.number("t_skip", 5.0, nonnegative=True),
                    confirm_time=ev_r.number("confirm_time", 0.2, positive=True),
                    tail=ev_r.number("tail", 5.0, nonnegative=True),
                    threshold_margin=ev_r.number("threshold_margin", 1.2, positive=True),
                    **_false_alarm_target(ev_r), **_decision_rule(ev_r), **_absorption(ev_r))
    for key in ("window", "confirm_time"):
        _whole_steps(ev_r, key, getattr(ev, key), sim.step)
    if ev.t_skip >= sim.stop_time:
        raise ev_r.error("t_skip", f"must be shorter than simulation.stop_time ({sim.stop_time:g} s)")

    des_r = _Reader(source, data.get("design", {}), "design", {"beta1", "beta2", "omega_bar", "noise_weight",
                                                                "isolation", "headroom", "open_loop_rate"})
    isolation = des_r.table.get("isolation", "auto")
    if isolation not in ISOLATION_MODES:
        raise des_r.error("isolation", f"must be one of {', '.join(ISOLATION_MODES)}, got {isolation!r}")
    headroom = des_r.number("headroom", 2.0, positive=True)
    if headroom < 1.0:
        raise des_r.error("headroom", f"must be >= 1 (a factor over the listed amplitudes), got {headroom:g}")
    # An initial estimation error of the own state must have decayed to 1 % when alarms start.
    default_rate = math.log(100.0) / max(ev.t_skip, ev.window)
    des = DesignWeights(beta1=des_r.number("beta1", 1.0, nonnegative=True),
                        beta2=des_r.number("beta2", 1.0, nonnegative=True),
                        omega_bar=des_r.number("omega_bar", 1.0, positive=True),
                        noise_weight=des_r.number("noise_weight", 1.0, positive=True),
                        isolation=isolation, headroom=headroom,
                        open_loop_rate=des_r.number("open_loop_rate", default_rate, nonnegative=True))

    raw_agents = top.raw("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        raise top.error("agents", "must be a non-empty array of tables ([[agents]])")
    # identify = true runs the FMU at the spec's step, with test signals of the spec's noise size
    context = {"simulation": sim, "disturbance": dist}
    agents = tuple(_parse_agent(source, a, k, linearizer, context) for k, a in enumerate(raw_agents))
    _check_graph(source, agents)
    kinds = {}
    for k, a in enumerate(agents):
        kind = ("relative" if a.uncertainty is not None else "from" if a.uncertainty_from is not None else
                "models" if a.uncertainty_models else None)
        if kind is not None:
            kinds.setdefault(kind, k)
    if len(kinds) > 1:
        # the predictions differ in kind (a bound over a box, one measured plant, a set of models): one report
        # cannot mix them
        (first, _), (other, k) = sorted(kinds.items(), key=lambda kv: kv[1])[:2]
        raise SpecError(source, f"agents[{k}].uncertainty.{other}", f"agents[{kinds[first]}] gives {first} and this "
                        f"agent {other}: give every agent's [agents.uncertainty] the same kind")
    if isolation == "robust" and not any(a.uncertainty for a in agents):
        raise des_r.error("isolation", "robust designs for a set of plant models, and no agent gives one: "
                                       "add [agents.uncertainty] relative = ... to the agents whose plants may differ")

    raw_faults = data.get("faults", [])
    if not isinstance(raw_faults, list):
        raise top.error("faults", "must be an array of tables ([[faults]])")
    ids = {a.id for a in agents}
    faults = tuple(_parse_fault(source, f, k, ids, sim.stop_time) for k, f in enumerate(raw_faults))
    spec = Spec(name=name, source=source, agents=agents, faults=faults, simulation=sim,
                disturbance=dist, evaluation=ev, design=des)
    if ev_r.has("calibration_level") and spec.offset_model == "none" and not ev.adaptive_threshold:
        why = spec.offset_auto_reason or "no agent runs on a plant FMU of the user's"
        raise ev_r.error("calibration_level", f"only meaningful with an offset model or adaptive_threshold = true; "
                                              f"residual_offset = 'auto' is 'none' here ({why})")
    _check_meaningful(spec)
    return spec


MAX_SEEDS = 10_000  # calibration seeds per run (`masfdi run --seeds`), and as many validation seeds
# The FMUs take noise seeds as 32-bit FMI Integers, and the calibration seeds derive from the spec's
# seed as 1000 * seed + n, n <= 2 * MAX_SEEDS: the largest spec seed for which they all fit.
MAX_SEED = (2**31 - 1 - 2 * MAX_SEEDS) // 1000
MAX_MAGNITUDE = 1e12  # larger entries overflow the squares of the windowed RMS within a run or two
MAX_GROWTH = 1e12     # an unstable plant may grow this much over the run before its outputs are noise


def _check_meaningful(spec: Spec) -> None:
    """Refuse what parses but makes the results meaningless (or silently wrong)."""
    src, sim, ev = spec.source, spec.simulation, spec.evaluation
    if not 0 <= sim.seed <= MAX_SEED:
        raise SpecError(src, "simulation.seed", f"must be in [0, {MAX_SEED}] (the calibration seeds "
                                                f"1000*seed + n must fit the FMUs' 32-bit Integer), got {sim.seed}")
    if ev.window >= sim.stop_time:
        raise SpecError(src, "evaluation.window", f"{ev.window:g} s is not shorter than the run "
                                                  f"(simulation.stop_time = {sim.stop_time:g} s)")
    scale = math.sqrt(spec.disturbance.power / spec.disturbance.correlation_time)
    if scale > MAX_MAGNITUDE:
        raise SpecError(src, "disturbance.power", f"{spec.disturbance.power:g} gives a disturbance of standard "
                        f"deviation {scale:.3g} (sqrt(power / correlation_time)); it must be at most "
                        f"{MAX_MAGNITUDE:g} (larger values overflow the residual evaluation)")
    if ev.threshold_rule == "margin" and ev.threshold_margin < 1:
        raise SpecError(src, "evaluation.threshold_margin", f"{ev.threshold_margin:g} puts J_th below the largest "
                        "fault-free maximum of J: that calibration run, and runs like it, are false alarms by "
                        "construction; it must be at least 1")
    for k, f in enumerate(spec.faults):
        if f.start < ev.t_skip:
            raise SpecError(src, f"faults[{k}].start", f"{f.start:g} s is before evaluation.t_skip "
                                                       f"({ev.t_skip:g} s), when no alarm can be raised yet")
        if max(abs(a) for a in f.amplitude) > MAX_MAGNITUDE:
            raise SpecError(src, f"faults[{k}].amplitude", f"must be at most {MAX_MAGNITUDE:g} in magnitude "
                                                           "(larger values overflow the residual evaluation)")
    for k, general in enumerate(spec.agents):
        # A scenario's linearized matrices replace the general ones in its runs: they are held to the same rules.
        variants = [(general, f"agents[{k}].{{}}", "")] + [
            (_scenario_model(general, sc), f"agents[{k}].plant.{sc}.start", f" (the matrices linearized with "
                                                                            f"scenario {sc}'s start values)")
            for sc, _model in (general.plant.scenario_models if general.plant is not None else ())]
        for a, where, which in variants:
            for key in ("A", "B", "C", "Bf", "Bd", "Df", "Dd", "x0", "u"):
                if np.abs(getattr(a, key)).max(initial=0.0) > MAX_MAGNITUDE:
                    raise SpecError(src, where.format(key), f"entries must be at most {MAX_MAGNITUDE:g} in magnitude "
                                    f"(larger values overflow the residual evaluation){which}")
            growth = float(np.max(np.linalg.eigvals(a.A).real)) * sim.stop_time
            if growth > math.log(MAX_GROWTH):
                raise SpecError(src, where.format("A"), f"agent {a.id}'s plant is unstable and grows by "
                                f"e^{growth:.3g} over the run (simulation.stop_time = {sim.stop_time:g} s): its outputs "
                                f"would be rounding noise{which}")


def purpose_warnings(spec: Spec, *, one_run: bool = True) -> list[str]:
    """What is legal in ``spec`` but defeats the purpose: said in the summary and the report, each line
    starting with the spec's field. ``one_run``: every fault in one run (``masfdi run``); a campaign runs
    each fault in a case of its own, so faults cannot overlap there."""
    ev = spec.evaluation
    lines = []
    stop_time = spec.simulation.stop_time
    for k, f in enumerate(spec.faults):
        if ev.confirm_time >= f.stop - f.start:
            lines.append(f"evaluation.confirm_time: {ev.confirm_time:g} s is not shorter than faults[{k}] "
                         f"(agent {f.agent}, {f.stop - f.start:g} s long): a decision must persist that long, "
                         "so no agent can name this fault while it lasts")
        if f.stop > stop_time:
            lines.append(f"faults[{k}].stop: {f.stop:g} s is after simulation.stop_time ({stop_time:g} s): the "
                         f"run ends while the fault lasts, so it is judged on [{f.start:g}, {stop_time:g}) s only")
        for j in range(k if one_run else 0):
            g = spec.faults[j]
            lo, hi = max(f.start, g.start), min(f.stop, g.stop, stop_time)
            if lo < hi:
                lines.append(f"faults[{k}]: overlaps faults[{j}] on [{lo:g}, {hi:g}) s (agents {g.agent} and "
                             f"{f.agent}): Algorithm 1 isolates one fault at a time, so there a decision for "
                             "either agent counts as naming another agent in the other's episode")
    return lines


_MATRICES = ("A", "B", "C", "Bf", "Bd", "Df", "Dd")


def _parse_agent(source: str, table, k: int, linearizer=None, context=None) -> Agent:
    r = _Reader(source, table, f"agents[{k}]", _AGENT_KEYS)
    agent_id = r.integer("id")
    if agent_id < 1:
        raise r.error("id", f"must be a positive integer, got {agent_id}")
    nbrs = r.raw("neighbors")
    if not isinstance(nbrs, list) or not all(isinstance(j, int) and not isinstance(j, bool) for j in nbrs):
        raise r.error("neighbors", "must be a list of agent ids")
    if not nbrs:
        raise r.error("neighbors", f"agent {agent_id} is isolated: it needs at least one neighbour")
    if len(set(nbrs)) != len(nbrs):
        raise r.error("neighbors", f"lists a neighbour twice: {nbrs}")
    if agent_id in nbrs:
        raise r.error("neighbors", f"agent {agent_id} lists itself (self-loop)")
    plant = _parse_plant(source, r.raw("plant"), f"agents[{k}].plant") if r.has("plant") else None
    if plant is not None and (plant.linearize or plant.identify):
        how = "identify" if plant.identify else "linearize"
        given = [key for key in _MATRICES if r.has(key)]
        if given:
            raise r.error(given[0], f"given, but plant.{how} = true takes the matrices from the FMU: give one or the other")
        if plant.identify and r.has("x0"):
            raise r.error("x0", "given, but plant.identify = true fits x0 to the FMU's own run, in the identified "
                                "model's state basis (not the FMU's states): leave it out, and set the FMU's initial "
                                "state in [agents.plant.start]")
        if linearizer is None:
            raise SpecError(source, f"{plant.where}.{how}", "needs the FMU: read the spec with "
                                                            "masfdi.plants.load_spec (the command line does)")
        x0, u = (r.vector(key, len(table[key]) if isinstance(table[key], list) else 0) if r.has(key) else None
                 for key in ("x0", "u"))
        extra = dict(context or {}) if plant.identify else {}
        lin = linearizer(source, plant, x0, u, **extra)   # {A, ..., Dd, x0, u, note}: raises SpecError naming the field
        r = _Reader(source, {**table, **{key: lin[key] for key in (*_MATRICES, "x0", "u")}}, f"agents[{k}]",
                    _AGENT_KEYS)
        plant = replace(plant, linearized=lin["note"], identification=lin.get("identification"),
                        scenario_models=_scenario_models(source, plant, lin, x0, u, linearizer, extra))
    A = r.matrix("A")
    if A.shape[0] != A.shape[1]:
        raise r.error("A", f"must be square, found {A.shape[0]}x{A.shape[1]}")
    n = A.shape[0]
    B = r.matrix("B", rows=n)
    C = r.matrix("C", cols=n)
    ny = C.shape[0]
    Bf = r.matrix("Bf", rows=n)
    Bd = r.matrix("Bd", rows=n)
    Df = r.matrix("Df", rows=ny, cols=Bf.shape[1])
    Dd = r.matrix("Dd", rows=ny, cols=Bd.shape[1])
    x0 = r.vector("x0", n) if r.has("x0") else np.zeros(n)
    u = r.vector("u", B.shape[1]) if r.has("u") else np.zeros(B.shape[1])
    controller = None
    if r.has("controller"):
        controller = _parse_controller(source, r.raw("controller"), f"agents[{k}].controller", ny, B.shape[1])
    uncertainty, uncertainty_from, models = (
        _parse_uncertainty(source, r.raw("uncertainty"), r.name("uncertainty"), plant, {"A": A, "B": B, "C": C, "Bf": Bf})
        if r.has("uncertainty") else (None, None, ()))
    u_step = None
    if r.has("u_step"):
        st = _Reader(source, r.raw("u_step"), r.name("u_step"), {"time", "u"})
        u_step = (st.number("time", positive=True), st.vector("u", B.shape[1]))
    if u_step is not None and controller is not None:
        raise r.error("u_step", "the agent's u comes from its controller FMU ([agents.controller]): step the "
                                "controller's reference instead")
    return Agent(agent_id, tuple(nbrs), A, B, C, Bf, Bd, Df, Dd, x0, u, plant, controller, uncertainty, u_step,
                 uncertainty_from, models)


UNCERTAINTY_SOURCES = ("plant check",)


def _parse_uncertainty(source: str, table, where: str, plant, nominal: dict[str, np.ndarray]):
    """(relative, from, models): a relative bound on the entries, the source of a measured model error, or a set
    of models the plant is one of."""
    r = _Reader(source, table, where, {"relative", "from", "models"})
    given = [k for k in ("relative", "from", "models") if r.has(k)]
    if len(given) > 1:
        raise r.error(given[1], f"given with {given[0]}: the model error is a relative bound, measured (from) or a "
                                "set of models: give one of them")
    if r.has("models"):
        return None, None, _parse_models(source, r, nominal)
    if r.has("from"):
        got = r.raw("from")
        if got not in UNCERTAINTY_SOURCES:
            raise r.error("from", f"must be one of {', '.join(map(repr, UNCERTAINTY_SOURCES))}, got {shown(got)}")
        if plant is None:
            raise r.error("from", "the plant check measures the model error on the agent's plant FMU, and the agent "
                                  "has none ([agents.plant]); give relative = ... instead")
        return None, got, ()
    if not r.has("relative"):
        raise r.error("relative", "missing: give relative = (a bound on each matrix entry's relative error), "
                                  "from = \"plant check\" or models = [...]")
    rel = r.number("relative", nonnegative=True)
    if rel >= 1.0:
        # at 100 % an entry may vanish or change sign: the bound no longer describes one plant's neighbourhood
        raise r.error("relative", f"must be < 1 (a relative bound on each matrix entry), got {rel:g}")
    return rel, None, ()


MODEL_MATRICES = ("A", "B", "C", "Bf")


def _parse_models(source: str, r: _Reader, nominal: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], ...]:
    tables = r.raw("models")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise r.error("models", "must be a non-empty array of tables, each with some of A, B, C, Bf")
    out = []
    for k, table in enumerate(tables):
        m = _Reader(source, table, f"{r.name('models')}[{k}]", set(MODEL_MATRICES))
        if not table:
            raise m.error("A", "missing: give at least one of A, B, C, Bf (the others are the design model's)")
        model = {key: (m.matrix(key, *nominal[key].shape) if m.has(key) else nominal[key]) for key in MODEL_MATRICES}
        if np.linalg.eigvals(model["A"]).real.max() >= 0:
            # the prediction is at the model's steady state, which an unstable model does not reach
            raise m.error("A", "is not stable (an eigenvalue with real part >= 0): the prediction is at the "
                               "model's steady state")
        out.append(model)
    return tuple(out)


def _fmu_path(r: _Reader, source: str) -> Path:
    """The table's ``fmu``: a path relative to the spec (to the working folder for the embedded one)."""
    fmu = r.raw("fmu")
    if not isinstance(fmu, str) or not fmu.strip():
        raise r.error("fmu", "must be the path of an FMU file (relative to the spec)")
    base = Path(source).parent if source != EMBEDDED_NAME else Path.cwd()
    try:
        return user_path(fmu, base)
    except ValueError as exc:
        raise r.error("fmu", f"{fmu!r} {exc}") from None


def _parse_controller(source: str, table, where: str, ny: int, nu: int) -> ControllerFMU:
    r = _Reader(source, table, where, _CONTROLLER_KEYS)
    path = _fmu_path(r, source)
    inputs = r.raw("inputs")
    if not isinstance(inputs, dict) or not inputs:
        raise r.error("inputs", "must be a table of controller input = the agent's output channel it reads (1-based)")
    for name, channel in inputs.items():
        if isinstance(channel, bool) or not isinstance(channel, int) or not 1 <= channel <= ny:
            raise SpecError(source, f"{where}.inputs.{name}", f"must be an output channel of the agent, 1 to {ny}, "
                                                              f"got {shown(channel)}")
    u = _names(r, "u")
    if len(u) != nu:
        raise r.error("u", f"names {len(u)} controller output(s) but the agent has {nu} control channel(s)")
    return ControllerFMU(fmu=str(path), where=where, inputs=tuple(inputs.items()), u=u,
                         start=_start_table(r, "start") if r.has("start") else ())


def controller_to_dict(c: ControllerFMU) -> dict:
    return {"fmu": c.fmu, "inputs": dict(c.inputs), "u": list(c.u), **({"start": dict(c.start)} if c.start else {})}


def _scenario_models(source: str, plant: PlantFMU, general: dict, x0, u, linearizer,
                     extra: dict) -> tuple[tuple[str, dict], ...]:
    """Per scenario table of a ``linearize = true`` plant, the matrices under that scenario's start values and
    fault mapping: the FMU the scenario runs is configured by them, so the general matrices need not describe it."""
    out = []
    for scenario, _f, _start in plant.scenarios:
        lin = linearizer(source, plant.for_scenario(scenario), x0, u, scenario=scenario, **extra)
        sizes = {key: np.shape(lin[key]) for key in ("A", "B", "C", "Bd")}
        want = {key: np.shape(general[key]) for key in sizes}
        if sizes != want:
            def said(shapes):
                return (f"{shapes['A'][0]} states, {shapes['B'][1]} u, {shapes['C'][0]} outputs and "
                        f"{shapes['Bd'][1]} d channels")
            raise SpecError(source, f"{plant.where}.{scenario}.start",
                            f"the FMU {'identified' if plant.identify else 'linearized'} with these start values "
                            f"has {said(sizes)}, with the general "
                            f"[agents.plant.start] {said(want)}: a scenario may change the plant's coefficients, "
                            "not its sizes")
        out.append((scenario, lin))
    return tuple(out)


def _names(r: _Reader, key: str) -> tuple[str, ...]:
    """A mapping entry: one FMU variable name, or a list of them."""
    value = r.raw(key)
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v.strip() for v in value):
        raise r.error(key, "must be an FMU variable name or a non-empty list of them, e.g. [\"u[1]\", \"u[2]\"]")
    return tuple(v.strip() for v in value)


def _start_table(r: _Reader, key: str) -> tuple[tuple[str, object], ...]:
    table = r.raw(key)
    if not isinstance(table, dict):
        raise r.error(key, "must be a table of FMU variable = value")
    out = []
    for name, value in table.items():
        ok = isinstance(value, (bool, int, float)) or (isinstance(value, list) and value and _numbers(value))
        if not ok or (isinstance(value, float) and not math.isfinite(value)):
            raise SpecError(r.source, f"{r.name(key)}.{name}",
                            f"must be a finite number, true/false or a (nested) list of numbers, got {shown(value)}")
        out.append((name, value))
    return tuple(out)


def _numbers(value) -> bool:
    if isinstance(value, list):
        return bool(value) and all(_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _parse_plant(source: str, table, where: str) -> PlantFMU:
    r = _Reader(source, table, where, _PLANT_KEYS)
    path = _fmu_path(r, source)
    tolerance = r.number("tolerance", PLANT_CHECK_TOLERANCE, positive=True)
    warn = r.number("warn", PLANT_CHECK_WARN, positive=True)
    if warn > tolerance:
        raise r.error("warn", f"must not exceed tolerance ({tolerance:g}), got {warn:g}")
    scenarios = []
    for scenario in SCENARIOS:
        if r.has(scenario):
            sr = _Reader(source, r.raw(scenario), r.name(scenario), {"f", "start"})
            scenarios.append((scenario, _names(sr, "f") if sr.has("f") else None,
                              _start_table(sr, "start") if sr.has("start") else ()))
    linearize, identify = (r.raw(key) if r.has(key) else False for key in ("linearize", "identify"))
    for key, value in (("linearize", linearize), ("identify", identify)):
        if not isinstance(value, bool):
            raise r.error(key, f"must be true or false, got {value!r}")
    if linearize and identify:
        raise r.error("identify", "true, and so is linearize: the matrices come from one of them (linearize: model "
                                  "exchange at an operating point; identify: experiments on the co-simulation)")
    return PlantFMU(fmu=str(path), where=where, u=_names(r, "u"), y=_names(r, "y"),
                    f=_names(r, "f") if r.has("f") else None, d=_names(r, "d") if r.has("d") else None,
                    start=_start_table(r, "start") if r.has("start") else (), scenarios=tuple(scenarios),
                    tolerance=tolerance, warn=warn, linearize=linearize, identify=identify)


def plant_to_dict(p: PlantFMU) -> dict:
    """The TOML-shaped table of a plant (``_parse_plant`` reads it back to an equal one, except that a
    linearized plant comes back as one whose matrices are the agent's own: ``linearize`` is not written)."""
    out = {"fmu": p.fmu, "u": list(p.u), "y": list(p.y), "tolerance": p.tolerance, "warn": p.warn}
    if p.f is not None:
        out["f"] = list(p.f)
    if p.d is not None:
        out["d"] = list(p.d)
    if p.start:
        out["start"] = dict(p.start)
    for scenario, f, start in p.scenarios:
        out[scenario] = {**({"f": list(f)} if f is not None else {}), **({"start": dict(start)} if start else {})}
    return out


def _check_graph(source: str, agents: tuple[Agent, ...]) -> None:
    index = {}
    for k, a in enumerate(agents):
        if a.id in index:
            raise SpecError(source, f"agents[{k}].id", f"agent id {a.id} is used twice")
        index[a.id] = k
    ny = {a.ny for a in agents}
    if len(ny) != 1:
        raise SpecError(source, "agents", f"all agents need the same number of outputs (rows of C) "
                                          f"for z_ij = y_i - y_j, found {sorted(ny)}")
    for k, a in enumerate(agents):
        for j in a.neighbors:
            if j not in index:
                raise SpecError(source, f"agents[{k}].neighbors", f"neighbour {j} is not an agent")
            if a.id not in agents[index[j]].neighbors:
                raise SpecError(source, f"agents[{k}].neighbors",
                                f"graph is not symmetric: agent {a.id} lists {j} but agent {j} does not list {a.id}")


def _parse_fault(source: str, table, k: int, ids: set[int], stop_time: float) -> Fault:
    r = _Reader(source, table, f"faults[{k}]", _FAULT_KEYS)
    agent = r.integer("agent")
    if agent not in ids:
        raise r.error("agent", f"agent {agent} is not in the network")
    kind = r.raw("kind")
    if kind not in FAULT_KINDS:
        raise r.error("kind", f"must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    raw_amp = r.raw("amplitude")
    if isinstance(raw_amp, list):
        amp = tuple(r.vector("amplitude", len(raw_amp)))
        if not amp:
            raise r.error("amplitude", "must not be empty")
    else:
        amp = (r.number("amplitude"),)
    start = r.number("start", nonnegative=True)
    stop = r.number("stop", positive=True)
    if stop <= start:
        raise r.error("stop", f"must be after start ({start:g} s), got {stop:g} s")
    if start >= stop_time:
        raise r.error("start", f"is after simulation.stop_time ({stop_time:g} s)")
    return Fault(agent, kind, amp, start, stop)


def _evaluation_dict(ev: Evaluation) -> dict:
    """The [evaluation] fields a file would state: those of the other rule are left out."""
    out = {k: v for k, v in vars(ev).items() if v is not None}
    if ev.decision_rule == DEFAULT_DECISION_RULE:  # the default: left out, so specs from before the option keep their keys
        out.pop("decision_rule")
        out.pop("max_mismatched_blocks")
    elif not DECISION_RULES[ev.decision_rule].takes_budget:  # a rule that sets its own budget: not a file's key
        out.pop("max_mismatched_blocks")
    for key in ("residual_offset", "adaptive_threshold", "calibration_level"):   # opt-in: left out when off
        if out[key] == getattr(Evaluation, key):
            out.pop(key)
    if ev.threshold_rule == "margin":
        out.pop("false_alarm_confidence")
    else:
        out.pop("threshold_margin")
    return out


def spec_to_dict(spec: Spec) -> dict:
    """The TOML-shaped dict of ``spec`` (``parse_spec`` reads it back to an equal spec)."""
    return {
        "name": spec.name,
        "simulation": vars(spec.simulation).copy(),
        "disturbance": vars(spec.disturbance).copy(),
        "evaluation": _evaluation_dict(spec.evaluation),
        "design": vars(spec.design).copy(),
        "agents": [{"id": a.id, "neighbors": list(a.neighbors),
                    **{k: getattr(a, k).tolist() for k in ("A", "B", "C", "Bf", "Bd", "Df", "Dd", "x0", "u")},
                    **({"plant": plant_to_dict(a.plant)} if a.plant is not None else {}),
                    **({"controller": controller_to_dict(a.controller)} if a.controller is not None else {}),
                    **({"uncertainty": {"relative": a.uncertainty}} if a.uncertainty is not None else {}),
                    **({"uncertainty": {"from": a.uncertainty_from}} if a.uncertainty_from is not None else {}),
                    **({"uncertainty": {"models": [{k: v.tolist() for k, v in m.items()} for m in a.uncertainty_models]}}
                       if a.uncertainty_models else {}),
                    **({"u_step": {"time": a.u_step[0], "u": a.u_step[1].tolist()}} if a.u_step is not None else {})}
                   for a in spec.agents],
        "faults": [{"agent": f.agent, "kind": f.kind, "amplitude": list(f.amplitude),
                    "start": f.start, "stop": f.stop} for f in spec.faults],
    }


# --------------------------------------------------------------------------- writing

_BARE_KEY = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _toml_key(key: str) -> str:
    import json
    return key if key and set(key) <= _BARE_KEY else json.dumps(key)


def _toml_value(value) -> str:
    import json
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"TOML cannot hold {value!r} here")
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def dumps_toml(data: dict) -> str:
    """``data`` (tables, arrays of tables, numbers, strings, lists) as TOML that ``tomllib`` reads back equal."""
    lines: list[str] = []

    def is_tables(v):
        return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    def table(d: dict, prefix: str):
        for k, v in d.items():
            if not isinstance(v, dict) and not is_tables(v):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                lines.extend(["", f"[{prefix}{_toml_key(k)}]"])
                table(v, f"{prefix}{_toml_key(k)}.")
        for k, v in d.items():
            if is_tables(v):
                for item in v:
                    lines.extend(["", f"[[{prefix}{_toml_key(k)}]]"])
                    table(item, f"{prefix}{_toml_key(k)}.")

    table(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"
