"""What a value set into an FMU variable must be: one parser for every value a user or a file gives
(``cosim --set``, network.json's and an SSP archive's parameter bindings), by the variable's declared
type and range.

A value that the FMI call would change on its way in is refused, never passed on: an FMI 2.0
Integer is a 32-bit int, so 4294967297 would arrive as 1 and 1.5 as 1 (ctypes wraps and ``int()``
truncates); a NaN threshold would reach the FMU and be found at its first doStep.
"""
from __future__ import annotations

import math
import numbers
import re

# Bits and signedness of the integer types (FMI 2.0 Integer is fmi2Integer, an int; FMI 3.0 names them).
_INTS = {"Integer": (32, True), "Enumeration": (32, True), "Int8": (8, True), "UInt8": (8, False),
         "Int16": (16, True), "UInt16": (16, False), "Int32": (32, True), "UInt32": (32, False),
         "Int64": (64, True), "UInt64": (64, False)}
_REALS = {"Real": 64, "Float64": 64, "Float32": 32}
_INTEGER_TEXT = re.compile(r"^[+-]?\d+$")
_FLOAT32_MAX = 3.4028234663852886e38


def settable_problem(causality: str | None, variability: str | None) -> str | None:
    """Why a variable of this causality and variability cannot be given a value, or None (FMI 2.0 and
    3.0: parameters, structural parameters and inputs can; a constant, an output, a calculated
    parameter cannot)."""
    if variability == "constant":
        return "is a constant of the FMU, which cannot be set"
    if causality not in ("parameter", "structuralParameter", "input", "local", None):
        article = "an" if causality[0] in "aeiou" else "a"
        return f"is {article} {causality}, which the FMU computes: it cannot be set"
    return None


def coerce(vtype: str, value, minimum=None, maximum=None):
    """``value`` (a Python bool, int or float, or the text a user typed) as the Python value a variable
    of FMI type ``vtype`` with the declared ``minimum``/``maximum`` (None: undeclared) takes.
    Raises ValueError with the problem in the user's terms (the type, the range, the value)."""
    said = value.strip() if isinstance(value, str) else repr(value)  # the value as the user wrote it
    if vtype not in _REALS and vtype not in _INTS and vtype != "Boolean":
        raise ValueError(f"has type {vtype}, which cannot be set here")
    if isinstance(value, str):
        value = _from_text(vtype, said)
    if vtype in _REALS:
        if _is_bool(value) or not isinstance(value, numbers.Real):
            raise ValueError(f"is a {vtype}: {said} is not a number")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"is a {vtype}: {said} is not a finite number")
        if _REALS[vtype] == 32 and abs(value) > _FLOAT32_MAX:
            raise ValueError(f"is a Float32: {said} is beyond its range (+-{_FLOAT32_MAX:.8g})")
        _check_range(said, value, minimum, maximum)
        return value
    if vtype in _INTS:
        if _is_bool(value) or not isinstance(value, numbers.Real):
            raise ValueError(f"is an {vtype}: {said} is not a whole number")
        if not isinstance(value, numbers.Integral):
            if not (math.isfinite(value) and float(value).is_integer()):
                raise ValueError(f"is an {vtype}: {said} is not a whole number")
        value = int(value)
        bits, signed = _INTS[vtype]
        low, high = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2 ** bits - 1)
        if not low <= value <= high:
            raise ValueError(f"is an {vtype} ({bits}-bit): {said} is outside {low}..{high}")
        _check_range(said, value, minimum, maximum)
        return value
    if vtype == "Boolean":
        if _is_bool(value):
            return bool(value)
        if isinstance(value, numbers.Real) and value in (0, 1):
            return bool(value)
        raise ValueError(f"is a Boolean: {said} is not true or false")


def setting(variable, value):
    """``value`` for ``variable`` (an fmpy model variable of FMI 2.0 or 3.0), checked by :func:`coerce`
    and :func:`settable_problem`; a list (an FMI 3.0 array) element by element."""
    problem = settable_problem(getattr(variable, "causality", None), getattr(variable, "variability", None))
    if problem:
        raise ValueError(problem)
    if isinstance(value, (list, tuple)):
        return [setting(variable, v) for v in value]
    return coerce(variable.type, value, _declared(variable, "min"), _declared(variable, "max"))


def _is_bool(value) -> bool:
    return isinstance(value, bool) or type(value).__name__ in ("bool_", "bool")  # numpy's, without importing numpy


def _declared(variable, which: str):
    text = getattr(variable, which, None)
    if text is None or text == "":
        return None
    try:
        return float(text)
    except (TypeError, ValueError):
        return None  # a bound the FMU declares in a form fmpy leaves as text: not ours to enforce


def _check_range(said: str, value, minimum, maximum) -> None:
    if minimum is not None and value < minimum:
        raise ValueError(f"{said} is below its declared min = {minimum:g}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{said} is above its declared max = {maximum:g}")


def _from_text(vtype: str, text: str):
    low = text.lower()
    if vtype == "Boolean":
        if low in ("true", "1"):
            return True
        if low in ("false", "0"):
            return False
        raise ValueError(f"is a Boolean: {text} is not true or false")
    if vtype in _INTS and _INTEGER_TEXT.match(text):
        return int(text)  # exact: 4294967297 stays itself (float() would round a 64-bit one)
    if low in ("true", "false"):
        return low == "true"  # refused below as not a number, in the variable's terms
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"is a{'n' if vtype[0] in 'AEIOU' else ''} {vtype}: {text} is not a number") from None
