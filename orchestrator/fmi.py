"""What masfdi reads of any FMU's model description, FMI 2.0 or 3.0: variables, FMI 3.0 array shapes,
element names, interfaces and platforms.

FMI 3.0 arrays are addressed by element as ``y[1]``, ``y[2]``, ... and ``A[1,2]``: 1-based, row-major
(the order of FMI 3.0's serialisation of arrays), the same names FMI 2.0 FMUs use for their
structured scalars. An array whose dimension refers to a structural parameter has the size that
parameter is given (the value set in configuration mode, else its start value).
"""
from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass, field
from math import prod
from pathlib import Path

from fmpy import platform as FMI2_PLATFORM
from fmpy import platform_tuple as FMI3_PLATFORM
from fmpy import read_model_description

from masfdi.errors import DescriptionError

# FMI type -> masfdi's kind of value: "float", "int", "bool" or "other" (strings, binaries, clocks)
KINDS = {"Real": "float", "Float64": "float", "Float32": "float", "Integer": "int", "Enumeration": "int",
         **{f"{s}Int{b}": "int" for s in ("", "U") for b in (8, 16, 32, 64)}, "Boolean": "bool"}
_ELEMENT = re.compile(r"^(.+)\[(\d+(?:,\d+)*)\]$")


@dataclass(frozen=True)
class Variable:
    name: str
    vr: int
    type: str
    causality: str
    variability: str | None
    start: tuple[str, ...]                     # the start value's tokens (an FMI 3.0 array has several)
    dims: tuple[tuple[int | None, int | None], ...] = ()  # per dimension: (fixed size, structural parameter vr)
    initial: str | None = None
    min: str | None = None                     # the declared range, as written (None: not declared)
    max: str | None = None

    @property
    def kind(self) -> str:
        return KINDS.get(self.type, "other")

    @property
    def is_array(self) -> bool:
        return bool(self.dims)


@dataclass
class Description:
    path: Path
    fmi: int                                     # 2 or 3
    guid: str
    model_name: str
    cs: str | None                               # model identifier of the co-simulation interface
    me: str | None                               # ... of model exchange
    platforms: tuple[str, ...]                   # binaries/<platform>/ folders in the archive
    variables: dict[str, Variable]
    states: list[tuple[str, str]]                # (state, derivative) in the model's state order (ME)
    directional_derivatives: bool                # the ME interface provides them
    model: object = field(repr=False, default=None)  # fmpy's ModelDescription

    @property
    def platform(self) -> str:
        """The binaries folder this machine needs."""
        return FMI3_PLATFORM if self.fmi == 3 else FMI2_PLATFORM

    @property
    def runs_here(self) -> bool:
        return self.platform in self.platforms

    def structural(self) -> dict[str, Variable]:
        return {n: v for n, v in self.variables.items() if v.causality == "structuralParameter"}

    def sizes(self, values: dict | None = None) -> dict[int, int]:
        """Each structural parameter's value by value reference: ``values[name]`` where given, else its start."""
        values = values or {}
        out = {}
        for name, v in self.structural().items():
            raw = values.get(name, v.start[0] if v.start else 0)
            try:
                out[v.vr] = int(raw)
            except (TypeError, ValueError):
                out[v.vr] = 0
        return out

    def shape(self, var: Variable, sizes: dict[int, int]) -> tuple[int, ...]:
        return tuple(fixed if fixed is not None else sizes.get(ref, 0) for fixed, ref in var.dims)

    def elements(self, var: Variable, sizes: dict[int, int]) -> list[str]:
        """The element names of ``var``: itself for a scalar, ``name[i]`` / ``name[i,j]`` row-major for an array."""
        if not var.is_array:
            return [var.name]
        import numpy as np
        return [f"{var.name}[{','.join(str(i + 1) for i in idx)}]" for idx in np.ndindex(*self.shape(var, sizes))]

    def resolve(self, ref: str, sizes: dict[int, int]) -> list[tuple[Variable, int | None]]:
        """``ref`` as (variable, flat element index) pairs: a scalar (index None), every element of a
        whole array, or one array element ``name[i,j]``. Raises KeyError with the reason."""
        var = self.variables.get(ref)
        if var is not None:
            if not var.is_array:
                return [(var, None)]
            return [(var, k) for k in range(prod(self.shape(var, sizes)))]
        m = _ELEMENT.match(ref)
        if m and m.group(1) in self.variables and self.variables[m.group(1)].is_array:
            var = self.variables[m.group(1)]
            shape = self.shape(var, sizes)
            index = tuple(int(i) for i in m.group(2).split(","))
            if len(index) != len(shape):
                raise KeyError(f"{var.name} has {len(shape)} dimension(s), {ref!r} gives {len(index)} indices")
            if not all(1 <= i <= s for i, s in zip(index, shape)):
                raise KeyError(f"{ref!r} is outside {var.name}, which has shape {'x'.join(map(str, shape))}")
            flat = 0
            for i, s in zip(index, shape):
                flat = flat * s + (i - 1)
            return [(var, flat)]
        raise KeyError(f"no variable {ref!r}")


def _platforms(path: Path) -> tuple[str, ...]:
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return ()
    found = {n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2 and n.split("/")[2]}
    return tuple(sorted(found))


def _read_xml(path: Path, major: int) -> tuple[bool, dict[str, tuple[str | None, str | None]]]:
    """What fmpy (0.3.32) does not read, from the modelDescription.xml itself: FMI 3.0's
    ``providesDirectionalDerivatives`` (fmpy reads only FMI 2.0's singular attribute, so it reports False for
    every FMI 3.0 FMU) and each variable's declared ``min`` and ``max`` (fmpy has neither for FMI 3.0)."""
    import xml.etree.ElementTree as ET
    try:
        with zipfile.ZipFile(path) as zf:
            root = ET.fromstring(zf.read("modelDescription.xml"))
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return False, {}
    me = root.find("ModelExchange")
    directional = me is not None and me.get(
        "providesDirectionalDerivatives" if major == 3 else "providesDirectionalDerivative", "false").strip() == "true"
    ranges = {}
    for v in root.find("ModelVariables") if root.find("ModelVariables") is not None else ():
        # FMI 3.0: the attributes are on the variable; FMI 2.0: on its type element (<Real min=...>)
        typed = v if major == 3 else next(iter(v), None)
        if typed is not None and (typed.get("min") is not None or typed.get("max") is not None):
            ranges[v.get("name")] = (typed.get("min"), typed.get("max"))
    return directional, ranges


def describe(path: str | Path) -> Description:
    """The model description of the FMU at ``path``."""
    path = Path(path)
    if path.is_dir():
        raise DescriptionError("is a folder, not an FMU file")
    if path.exists() and not path.is_file():   # a named pipe or a device: reading it would block
        raise DescriptionError("is not a regular file (a named pipe or a device), not an FMU file")
    if not path.is_file():
        raise DescriptionError("no such file")
    if not zipfile.is_zipfile(path):
        raise DescriptionError("is not an FMU (not a zip archive)")
    try:
        md = read_model_description(str(path))
    except Exception as exc:  # noqa: BLE001 - fmpy raises plain Exceptions for every schema problem
        raise DescriptionError(f"cannot read its modelDescription.xml: {exc}") from None
    major = int(str(md.fmiVersion).split(".")[0])
    if major not in (2, 3):
        raise DescriptionError(f"is an FMI {md.fmiVersion} FMU; masfdi takes FMI 2.0 and 3.0")
    directional, ranges = _read_xml(path, major)
    variables = {}
    for v in md.modelVariables:
        start = tuple(str(v.start).split()) if v.start is not None and v.type not in ("String",) else \
            ((str(v.start),) if v.start is not None else ())
        dims = tuple((int(d.start) if d.start is not None else None,
                      int(d.valueReference) if d.valueReference is not None else None) for d in v.dimensions)
        variables[v.name] = Variable(v.name, int(v.valueReference), v.type, v.causality, v.variability, start, dims,
                                     v.initial, *ranges.get(v.name, (None, None)))
    states = [(u.variable.derivative.name, u.variable.name) for u in md.derivatives
              if getattr(u.variable, "derivative", None) is not None]
    me = md.modelExchange
    return Description(path=path, fmi=major, guid=md.guid, model_name=md.modelName,
                       cs=md.coSimulation.modelIdentifier if md.coSimulation else None,
                       me=me.modelIdentifier if me else None, platforms=_platforms(path), variables=variables,
                       states=states, directional_derivatives=bool(me) and directional,
                       model=md)


def range_problem(var: Variable, value) -> str | None:
    """Why ``value`` (a number or a nested list) is outside ``var``'s declared min/max, or None: an FMU given
    a value out of its range may refuse it with a bare error status, or take it and misbehave."""
    if var.kind not in ("float", "int") or (var.min is None and var.max is None):
        return None
    import numpy as np
    try:
        lo = parse_value(var, var.min) if var.min is not None else None
        hi = parse_value(var, var.max) if var.max is not None else None
        values = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        return None   # an unreadable range or value: said by the checks of the value's type
    bad = [v for v in values if (lo is not None and v < lo) or (hi is not None and v > hi)]
    if not bad:
        return None
    shown_ = f"{bad[0]:g} is" if len(values) == 1 else f"has {bad[0]:g}, which is"
    span = f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"
    return f"{shown_} outside the range {var.name} declares, {span}"


def parse_value(var: Variable, token: str):
    """One start-value token of ``var`` as a Python value of its kind."""
    if var.kind == "float":
        return float(token)
    if var.kind == "int":
        return int(token)
    if var.kind == "bool":
        return token.lower() in ("true", "1")
    return token
