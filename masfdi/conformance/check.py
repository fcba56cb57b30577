"""The checker of an importer's results against a conformance kit (:mod:`masfdi.conformance.kit`).

``check_result(result_csv, reference_dir)`` compares an importer's CSV with a reference, variable
by variable at every reference time: pass where |result - reference| <= AbsTol + RelTol * |reference|.
It also runs fmpy's ``validate_result`` (the Cross-Check rules' epsilon band), which is far looser.
"""
from __future__ import annotations

import csv
import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from masfdi.errors import ConformanceError, shown
from masfdi.files import read_text

DEFAULT_RTOL = 1e-6   # a kit's _ref.opt states its own; these apply to one that states none
DEFAULT_ATOL = 1e-9


# --------------------------------------------------------------------------- checking a result

@dataclass
class VariableCheck:
    name: str
    max_deviation: float  # max |result - reference| over the compared times (inf if a value is not finite)
    at_time: float | None
    first_exceeded: float | None  # first reference time where the tolerance is exceeded
    passed: bool
    missing: bool = False


@dataclass
class CheckReport:
    result: Path
    reference: Path
    rtol: float
    atol: float
    variables: list[VariableCheck]
    problems: list[str]  # failures that are not one variable's (e.g. the result stops early)
    band_problem: str | None  # fmpy's validate_result with the Cross-Check epsilon band; None: passed

    @property
    def passed(self) -> bool:
        return not self.problems and self.band_problem is None and all(v.passed for v in self.variables)


def read_csv_table(path) -> tuple[list[str], np.ndarray]:
    """A Cross-Check CSV: header of names (time first), then numbers; time never decreasing.
    Returns (names, array of shape (rows, columns)). Raises ConformanceError naming file, field, problem."""
    path = Path(path)
    text = read_text(path, ConformanceError)
    rows = [r for r in csv.reader(io.StringIO(text)) if r]
    if not rows:
        raise ConformanceError(path, "(file)", "is empty")
    names = [n.strip() for n in rows[0]]
    if len(names) < 2:
        raise ConformanceError(path, "header", "needs a time column and at least one variable")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConformanceError(path, "header", f"repeats the column(s) {', '.join(dupes)}")
    if len(rows) < 2:
        raise ConformanceError(path, "(file)", "has no data rows")
    data = np.empty((len(rows) - 1, len(names)))
    for k, row in enumerate(rows[1:], start=2):
        if len(row) != len(names):
            raise ConformanceError(path, f"line {k}", f"has {len(row)} fields, the header has {len(names)}")
        for c, cell in enumerate(row):
            try:
                data[k - 2, c] = float(cell)
            except ValueError:
                raise ConformanceError(path, f"line {k}", f"column {names[c]!r}: {cell!r} is not a number") from None
    t = data[:, 0]
    if not np.all(np.isfinite(t)):
        raise ConformanceError(path, names[0], "has a time that is not a finite number")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0])
        raise ConformanceError(path, names[0], f"decreases at line {k + 3} ({shown(t[k + 1])} after {shown(t[k])})")
    return names, data


def _read_opt(path: Path) -> dict[str, float]:
    text = read_text(path, ConformanceError)
    opts = {}
    for n, line in enumerate(text.splitlines(), start=1):
        parts = [p.strip() for p in line.split(",")]
        if len(parts) == 2 and parts[0]:
            try:
                opts[parts[0]] = float(parts[1])
            except ValueError:
                raise ConformanceError(path, parts[0], f"{parts[1]!r} is not a number (line {n})") from None
    for key in ("StartTime", "StopTime", "StepSize"):
        if key not in opts:
            raise ConformanceError(path, key, "is missing")
    if not opts["StopTime"] > opts["StartTime"]:
        raise ConformanceError(path, "StopTime", "must be later than StartTime")
    return opts


def find_reference(reference) -> tuple[Path, Path]:
    """(reference CSV, options file) of a kit folder: ``<model>_ref.csv`` or the network's ``results.csv``,
    beside exactly one ``*_ref.opt``."""
    d = Path(reference)
    if not d.is_dir():
        raise ConformanceError(d, "--reference", "is not a folder of the kit (a model folder or the network folder)")
    opts = sorted(d.glob("*_ref.opt"))
    if len(opts) != 1:
        raise ConformanceError(d, "--reference", f"needs exactly one *_ref.opt file, found {len(opts)}")
    model = opts[0].name[:-len("_ref.opt")]
    for candidate in (d / f"{model}_ref.csv", d / "results.csv"):
        if candidate.is_file():
            return candidate, opts[0]
    raise ConformanceError(d, "--reference", f"has neither {model}_ref.csv nor results.csv")


def check_result(result_csv, reference, *, rtol: float | None = None, atol: float | None = None) -> CheckReport:
    """Compare an importer's result CSV with the reference in the kit folder ``reference``."""
    from fmpy.cross_check import validate_result

    ref_csv, opt_path = find_reference(reference)
    opts = _read_opt(opt_path)
    rtol = float(opts.get("RelTol", DEFAULT_RTOL) if rtol is None else rtol)
    atol = float(opts.get("AbsTol", DEFAULT_ATOL) if atol is None else atol)
    for label, v in (("--rtol", rtol), ("--atol", atol)):
        if not (math.isfinite(v) and v >= 0):
            raise ConformanceError(label, str(v), "must be a finite number >= 0")
    ref_names, ref = read_csv_table(ref_csv)
    res_names, res = read_csv_table(result_csv)
    start, stop, step = opts["StartTime"], opts["StopTime"], opts["StepSize"]
    t_ref, t_res = ref[:, 0], res[:, 0]
    keep = (t_ref >= start - 1e-9 * step) & (t_ref <= stop + 1e-9 * step)
    t_ref, ref = t_ref[keep], ref[keep]

    # Match every reference time with the result's sample at that time (the last one, if the result
    # repeats a time); no interpolation, because flags and decisions are discrete.
    tol = 1e-6 * step if step > 0 else 1e-9
    idx = np.searchsorted(t_res, t_ref + tol, side="right") - 1
    found = (idx >= 0) & (np.abs(t_res[np.clip(idx, 0, None)] - t_ref) <= tol)
    problems = []
    if not found.all():
        missing_t = t_ref[~found]
        problems.append(f"{result_csv}: time: no sample at {missing_t.size} of the {t_ref.size} reference times "
                        f"(first t = {missing_t[0]:g} s; the result covers {t_res[0]:g} to {t_res[-1]:g} s)")
    rows = []
    for c, name in enumerate(ref_names[1:], start=1):
        if name not in res_names:
            rows.append(VariableCheck(name, math.inf, None, None, False, missing=True))
            continue
        y_ref = ref[found, c]
        y_res = res[idx[found], res_names.index(name)]
        tt = t_ref[found]
        dev = np.abs(y_res - y_ref)
        dev[~np.isfinite(dev)] = np.inf
        bad = dev > atol + rtol * np.abs(y_ref)
        k = int(np.argmax(dev)) if dev.size else 0
        rows.append(VariableCheck(name, float(dev[k]) if dev.size else 0.0, float(tt[k]) if dev.size else None,
                                  float(tt[np.argmax(bad)]) if bad.any() else None, not bad.any()))
    band = None
    if not any(r.missing for r in rows) and found.any():
        sel = [0] + [res_names.index(n) for n in ref_names[1:]]
        with warnings.catch_warnings():  # fmpy imports a deprecated scipy namespace there
            warnings.simplefilter("ignore", DeprecationWarning)
            band = validate_result(result=_structured(ref_names, res[:, sel]), reference=_structured(ref_names, ref),
                                   t_start=start, t_stop=stop)
    elif any(r.missing for r in rows):
        band = "not applied: variables are missing"
    return CheckReport(Path(result_csv), ref_csv, rtol, atol, rows, problems, band)


def _structured(names: list[str], a: np.ndarray) -> np.ndarray:
    """The structured array fmpy's validate_result takes (first field: time)."""
    out = np.zeros(a.shape[0], dtype=[(n, float) for n in names])
    for k, n in enumerate(names):
        out[n] = a[:, k]
    return out
