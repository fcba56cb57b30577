"""Detection and isolation when the plants are not the design model: plant FMUs with parameter errors and
actuator saturation, against the exact-model case, side by side.

    python benchmarks/model_error.py [--seeds 5] [--scenarios actuator,sensor] [--rows exact,ss,2,10,30,sat120,sat90]
                                     [--workers 2] [--json rows.json] [--stop SECONDS] [--robust]
                                     [--absorb none,offset,adaptive,both] [--operating constant,step]
                                     [--step-level 1.5] [--step-time 50]

The paper network; the observers are always designed for the spec's matrices (the design model).
What runs as each agent's plant differs per row:

* ``exact``: masfdi's own generated plant FMUs (the design model, exact zero-order hold);
* ``ss``: the Modelica Reference FMUs' StateSpace (FMI 3.0, built from tests/reference_fmus with its
  one patch) with the same matrices: the design model up to the FMU's forward Euler at 1 ms;
* ``2``, ``10``, ``30``: StateSpace with every non-zero entry of A, B (with B_d) and C multiplied by
  1 + e s, e = 2 %, 10 %, 30 %, s = ±1 drawn per entry (seeded per agent; a draw that makes A
  unstable is redrawn), and D as the scenario's design model;
* ``sat120``, ``sat90``: the SatPlant test plant (FMI 2.0, tests/plant_models) with the exact matrices
  and its actuator saturating at 1.2 or 0.9 times |u_i| (the control input's step amplitude): at 1.2
  the operating point is inside the limit and only an actuator fault that pushes beyond it is clipped
  (agent 1's -0.25 on u = 0.1); at 0.9 the operating point itself is clipped, a static 10 % actuator
  error at all times.

Every row is a ``masfdi campaign`` (fmpy engine): thresholds calibrated by the spec's rule (1.2 x sup of J
over ``--seeds`` fault-free runs after t_skip, on the plants of that row), then ``--seeds`` fault-free
runs (false-alarm rate: share of (run, agent) pairs with any alarm after t_skip) and every fault at its
listed amplitude x ``--seeds`` seeds (isolated: share of (case, agent) pairs isolating the fault by the
report's rule), each with its 95 % Clopper-Pearson interval. The plant check runs first (its tolerance
raised to accept every row; its largest relative mismatch over the agents is a column), and the last
column is the largest ratio over the agents of the measured fault-free sup of J to the design model's
prediction of it (masfdi.design.auto_choice.noise_sup). Prints one markdown table per scenario, then for the
rows with a planned error (ROW_ERROR) the prediction before any run of which (case, agent) pairs are isolated
(masfdi.design.uncertainty: worst case and typical over the row's relative bound, and from the plant check's
measurements of the row's plants, ``[agents.uncertainty] from = "plant check"``, which every row on plant FMUs
sets) and its agreement with the measured outcome. ``--robust``
adds a row per parameter-error and saturation row: the same plants against design.isolation = "robust"
(docs/model-error.md).

Residuals that absorb model error (masfdi.evaluation.absorb), each row once per ``--absorb`` method:
``none`` (the thresholds above), ``offset`` (``[evaluation] residual_offset = "affine"``: the offset model
calibrated on the row's plants and removed in the observers), ``adaptive`` (``adaptive_threshold = true``)
and ``both``; and once per ``--operating`` input: ``constant`` (the paper's) or ``step`` (every agent's u
steps to ``--step-level`` x u at ``--step-time`` s, between the faults; the fault-free validation runs
step too, so the false-alarm column says whether a fault-free step alarms). Those two are the last
columns; with an absorbing method the thresholds column compares the base J_th (without the adaptive
part) and the sup-J column is left out (its J is the raw residual's).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "reference_fmus"))

import build as refbuild  # noqa: E402  (tests/reference_fmus/build.py)

from masfdi.campaign.runner import run_campaign  # noqa: E402
from masfdi.design.synthesis import design_network  # noqa: E402
from masfdi.model.spec import default_spec, dumps_toml, load_spec, spec_to_dict  # noqa: E402
from masfdi.design.auto_choice import noise_sup  # noqa: E402
from masfdi.design.uncertainty import measured_report, uncertainty_report  # noqa: E402
from masfdi.jobs.workflow import measured_plants  # noqa: E402

ROWS = {"exact": "exact model (masfdi's plant FMUs)", "ss": "Reference StateSpace, exact matrices",
        "2": "StateSpace, 2 % parameter error", "10": "StateSpace, 10 % parameter error",
        "30": "StateSpace, 30 % parameter error",
        "sat120": "SatPlant, actuator limit 1.2 x the control input", "sat90": "SatPlant, actuator limit 0.9 x the control input"}
TOLERANCE = 100.0   # the plant check refuses nothing here: the rows are model error on purpose


def perturbed(matrix: np.ndarray, error: float, rng) -> np.ndarray:
    return matrix * (1.0 + error * rng.choice([-1.0, 1.0], size=matrix.shape))


def statespace_plant(a: dict, fmu: str, error: float, agent: int) -> dict:
    A, B, C, Bd, Dd = (np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd"))
    rng = np.random.default_rng([agent, int(round(1000 * error))])
    while True:
        Ap = perturbed(A, error, rng)
        if np.linalg.eigvals(Ap).real.max() < 0:
            break
    Bp, Bdp, Cp = perturbed(B, error, rng), perturbed(Bd, error, rng), perturbed(C, error, rng)
    n = A.shape[0]
    return {"fmu": fmu, "u": ["u[1]"], "d": ["u[2]"], "y": "y", "tolerance": TOLERANCE, "warn": TOLERANCE,
            "start": {"m": 2, "n": n, "r": 2, "A": Ap.tolist(), "B": np.hstack([Bp, Bdp]).tolist(), "C": Cp.tolist(),
                      "D": np.zeros((2, 2)).tolist()},
            "sensor": {"f": ["u[3]", "u[4]"],
                       "start": {"m": 4, "B": np.hstack([Bp, Bdp, np.zeros((n, 2))]).tolist(),
                                 "D": np.hstack([np.zeros((2, 1)), Dd, np.eye(2)]).tolist()}}}


def sat_plant(a: dict, fmu: str, limit: float) -> dict:
    A, B, C, Bd, Dd = (np.array(a[k]) for k in ("A", "B", "C", "Bd", "Dd"))
    n = A.shape[0]
    start = {f"A[{i + 1},{j + 1}]": float(A[i, j]) for i in range(n) for j in range(n)}
    start.update({f"B[{i + 1}]": float(B[i, 0]) for i in range(n)})
    start.update({f"Bd[{i + 1}]": float(Bd[i, 0]) for i in range(n)})
    start.update({f"C[{i + 1},{j + 1}]": float(C[i, j]) for i in range(2) for j in range(n)})
    start.update({f"x[{i + 1}]": float(a["x0"][i]) for i in range(n)})
    start["u_max"] = limit * abs(a["u"][0])
    return {"fmu": fmu, "u": "u", "d": "d", "y": ["y[1]", "y[2]"], "tolerance": TOLERANCE, "warn": TOLERANCE,
            "start": start, "sensor": {"f": ["fs[1]", "fs[2]"], "start": {f"Dd[{i + 1}]": float(Dd[i, 0]) for i in range(2)}}}


# "none" is stated: the default "auto" would remove an offset model on these plant FMUs
ABSORB = {"none": {"residual_offset": "none"}, "offset": {"residual_offset": "affine"},
          "adaptive": {"residual_offset": "none", "adaptive_threshold": True},
          "both": {"residual_offset": "affine", "adaptive_threshold": True}}


def row_spec(row: str, folder: Path, fmus: dict[str, Path], stop: float | None = None, absorb: str = "none",
             step: tuple[float, float] | None = None) -> Path:
    data = spec_to_dict(default_spec())
    data.pop("name")
    data["evaluation"].update(ABSORB[absorb])
    if stop is not None:   # a shorter run keeps the faults that start in it (the smoke mode of the tests)
        data["simulation"]["stop_time"] = stop
        data["faults"] = [f for f in data["faults"] if f["start"] < stop]
    for a in data["agents"]:
        # StateSpace ignores x0 (tests/reference_fmus/README.md): every row starts at rest, so they compare alike
        a["x0"] = [0.0] * len(a["x0"])
        if row in ("ss", "2", "10", "30"):
            a["plant"] = statespace_plant(a, str(fmus["StateSpace"]), 0.0 if row == "ss" else float(row) / 100, a["id"])
        elif row.startswith("sat"):
            a["plant"] = sat_plant(a, str(fmus["SatPlant"]), float(row[3:]) / 100)
        if "plant" in a:   # the plant check measures what the prediction from the measured plants takes
            a["uncertainty"] = {"from": "plant check"}
        if step is not None:
            a["u_step"] = {"time": step[1], "u": [step[0] * v for v in a["u"]]}
    path = folder / f"{row}_{absorb}_{'step' if step else 'constant'}.toml"
    path.write_text(dumps_toml(data), encoding="utf-8")
    return path


def ratio_to_prediction(design, campaign_dir: Path, seeds: int) -> float:
    """Largest (measured fault-free sup J) / (design model's prediction) over the agents."""
    spec = design.spec
    cal = json.loads((campaign_dir / "calibration.json").read_text())
    ev, sim, dist = spec.evaluation, spec.simulation, spec.disturbance
    out = 0.0
    for ad in design.agents:
        i = ad.model.agent
        measured = cal["thresholds"][str(i)] / ev.threshold_margin  # the margin rule: J_th = margin x sup
        predicted = noise_sup(ad.model, ad.L, step=sim.step, window=ev.window, t_skip=ev.t_skip,
                              run_length=sim.stop_time - ev.t_skip, power=dist.power,
                              correlation_time=dist.correlation_time, runs=seeds)
        out = max(out, measured / predicted)
    return out


# the relative bound each row plans for; sat90 clips the operating point to 0.9 u, a static 10 % actuator error
ROW_ERROR = {"exact": 0.0, "ss": 0.0, "2": 0.02, "10": 0.10, "30": 0.30, "sat90": 0.10}
# --robust: the relative bound the robust design of each row plans for (a limit at 0.9 |u| is a 10 % actuator error)
ROBUST_ERROR = {"2": 0.02, "10": 0.10, "30": 0.30, "sat120": 0.10, "sat90": 0.10}


def prediction(design, error: float, measured: dict) -> dict:
    """The prediction before any run (masfdi.design.uncertainty) of which (fault, agent) pairs are isolated with
    every agent's ``[agents.uncertainty] relative = error``, worst case and typical, against the ``measured``
    per-fault shares: the agreement counts (case, agent) pairs, a pair agreeing when the measured outcome of
    that case is the predicted one."""
    spec = replace(design.spec, agents=tuple(replace(a, uncertainty=error) for a in design.spec.agents))
    out = {"error": error}
    rep = uncertainty_report(replace(design, spec=spec))
    label = {a: f"f{n + 1}" for n, a in enumerate(f.agent for f in spec.faults)}
    for kind in ("worst", "typical"):
        agree = of = predicted = 0
        for p in rep["pairs"]:
            share = measured.get(label[p["fault_agent"]], {}).get(str(p["agent"]))
            if share is None:   # out of reach of Algorithm 1: not a pair of the isolated share
                continue
            inside = p[kind]["in_range"]
            hit = share["count"] if inside else share["of"] - share["count"]
            agree, of, predicted = agree + hit, of + share["of"], predicted + inside * share["of"]
        out[kind] = {"predicted_isolated": predicted / of if of else None, "agreement": agree / of if of else None,
                     "pairs": of, "floor": {i: a[kind]["threshold_floor"] for i, a in rep["agents"].items()}}
    return out


def measured_prediction(design, plant_check: dict, measured: dict, seeds: int) -> dict:
    """The prediction from the plant check's measurements (masfdi.design.uncertainty.measured_report; no plant
    FMU: the design model) against the ``measured`` per-fault shares, counted as :func:`prediction` does."""
    rep = measured_report(design, measured_plants(plant_check), runs=seeds)
    label = {a: f"f{n + 1}" for n, a in enumerate(f.agent for f in design.spec.faults)}
    agree = of = predicted = 0
    for p in rep["pairs"]:
        share = measured.get(label[p["fault_agent"]], {}).get(str(p["agent"]))
        if share is None:
            continue
        inside = p["measured"]["in_range"]
        hit = share["count"] if inside else share["of"] - share["count"]
        agree, of, predicted = agree + hit, of + share["of"], predicted + inside * share["of"]
    return {"predicted_isolated": predicted / of if of else None, "agreement": agree / of if of else None,
            "pairs": of, "floor": {i: a["measured"]["threshold_floor"] for i, a in rep["agents"].items()},
            "per_pair": {f"f{p['fault_agent']}@{p['agent']}": p["measured"]["in_range"] for p in rep["pairs"]}}


def robust_design(folder: Path, fmus: dict, stop: float | None, scenario: str, error: float):
    """The multi-model robust design (masfdi.design.robust) of the paper network with every agent's
    [agents.uncertainty] relative = ``error``: its model set is drawn from its own seeds, not from the rows' plants."""
    data = tomllib.loads(row_spec("exact", folder, fmus, stop).read_text(encoding="utf-8"))
    data["design"]["isolation"] = "robust"
    for a in data["agents"]:
        a["uncertainty"] = {"relative": error}
    path = folder / f"robust_{error:g}.toml"
    path.write_text(dumps_toml(data), encoding="utf-8")
    return design_network(load_spec(path).for_scenario(scenario))


def _ci(rate: dict) -> str:
    lo, hi = rate["ci95"]
    return f"{100 * rate['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] ({rate['count']}/{rate['of']})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--scenarios", default="actuator,sensor")
    p.add_argument("--rows", default=",".join(ROWS))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", help="write the rows as JSON")
    p.add_argument("--robust", action="store_true",
                   help="add, per parameter-error and saturation row, the same plants run against the multi-model "
                        "robust design (design.isolation = robust for [agents.uncertainty] relative = the row's error; "
                        "0.1 for the saturation rows)")
    p.add_argument("--stop", type=float, help="shorten every run to this many seconds (keeps the faults that start "
                   "before it; default: the paper's 80 s)")
    p.add_argument("--absorb", default="none", help=f"residual methods, comma-separated, of {', '.join(ABSORB)}")
    p.add_argument("--operating", default="constant", help="operating inputs, comma-separated: constant, step")
    p.add_argument("--step-level", type=float, default=1.5, help="the step's u as a multiple of the spec's u")
    p.add_argument("--step-time", type=float, default=50.0, help="the step's time in s")
    args = p.parse_args()
    methods = [m for m in args.absorb.split(",") if m]
    operating = [o for o in args.operating.split(",") if o]
    if [m for m in methods if m not in ABSORB] or [o for o in operating if o not in ("constant", "step")]:
        p.error(f"--absorb takes {', '.join(ABSORB)}; --operating takes constant, step")
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"unknown rows {unknown}; expected some of {', '.join(ROWS)}")
    if refbuild.compiler() is None:
        sys.exit("model_error.py: no C compiler ($CC, cc or gcc) to build the plant FMUs")
    results = []
    with tempfile.TemporaryDirectory(prefix="masfdi_model_error_") as tmp:
        tmp = Path(tmp)
        fmus = {"StateSpace": refbuild.build_fmu(ROOT / "tests/reference_fmus/StateSpace", 3, tmp / "StateSpace.fmu",
                                                 ("StateSpace-set-structural-parameters.patch",)),
                "SatPlant": refbuild.build_fmu(ROOT / "tests/plant_models/SatPlant", 2, tmp / "SatPlant.fmu",
                                               framework=ROOT / "tests/reference_fmus")}
        for scenario in args.scenarios.split(","):
            # One design per scenario: the design model is the same in every row, only the plants differ.
            base = design_network(load_spec(row_spec("exact", tmp, fmus, args.stop)).for_scenario(scenario))
            # the robust design runs the plain residual at the constant input only
            runs = [(row, None, m, o) for row in rows for o in operating for m in methods]
            if args.robust:
                runs += [(row, robust_design(tmp, fmus, args.stop, scenario, ROBUST_ERROR[row]), "none", "constant")
                         for row in rows if row in ROBUST_ERROR]
            for row, robust, method, op in runs:
                started = time.monotonic()
                step = (args.step_level, args.step_time) if op == "step" else None
                spec = load_spec(row_spec(row, tmp, fmus, args.stop, method, step))
                design = replace(base if robust is None else robust, spec=spec.for_scenario(scenario))
                out = tmp / f"{scenario}_{row}_{method}_{op}{'' if robust is None else '_robust'}"
                res = run_campaign(spec, out, scenario=scenario, seeds=args.seeds, amplitudes=(1.0,), engine="fmpy",
                                   workers=args.workers, plots=False, design=design)
                s = res.summary
                largest = max((c["largest_mismatch"] for c in s.get("plant_check", {}).values()), default=0.0)
                results.append({"scenario": scenario, "row": row if robust is None else f"{row}-robust",
                                "label": ROWS[row] if robust is None else f"{ROWS[row]}, robust design",
                                "plant_check_largest_mismatch": largest if s.get("plant_check") else None,
                                "thresholds": s["thresholds"], "false_alarm": s["false_alarm"]["overall"],
                                "isolated": s["isolated"]["overall"],
                                "isolated_per_fault": {f: {i: v for i, v in d.items() if not i.startswith("mean")}
                                                       for f, d in s["isolated"]["per_fault"].items()},
                                "sup_J_over_prediction": (ratio_to_prediction(design, out, args.seeds)
                                                          if method == "none" else None),
                                "failed_cases": s["cases"]["failed"], "seconds": time.monotonic() - started,
                                "absorb": method, "operating": op, "threshold_slopes": s.get("threshold_slopes")})
                if row in ROW_ERROR and method == "none" and op == "constant":
                    results[-1]["prediction"] = prediction(design, ROW_ERROR[row], s["isolated"]["per_fault"])
                    results[-1]["prediction"]["plant_check"] = measured_prediction(
                        design, s.get("plant_check", {}), s["isolated"]["per_fault"], args.seeds)
                print(f"{scenario} {row}{'' if robust is None else ' robust'} {method} {op}: "
                      f"{time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)
                if args.json:   # after every row: a long run stopped early keeps what it measured
                    Path(args.json).write_text(json.dumps(results, indent=1))
    for scenario in args.scenarios.split(","):
        mine = [r for r in results if r["scenario"] == scenario]
        exact = next((r for r in mine if r["row"] == "exact" and r["absorb"] == "none"), None) or \
            next((r for r in mine if r["row"] == "exact"), None)
        print(f"\n{scenario} scenario, {args.seeds} seeds (calibration, fault-free validation, and per fault)\n")
        print("| plants | plant check: largest mismatch | J_th / exact-model J_th (mean) | fault-free sup J / "
              "prediction (largest) | false-alarm rate [95 % CI] | isolated [95 % CI] | residual method | "
              "operating input |")
        print("|---|---|---|---|---|---|---|---|")
        for r in mine:
            ratio = (np.mean([r["thresholds"][i] / exact["thresholds"][i] for i in r["thresholds"]])
                     if exact else float("nan"))
            pc = "-" if r["plant_check_largest_mismatch"] is None else f"{r['plant_check_largest_mismatch']:.3g}"
            sup = "-" if r["sup_J_over_prediction"] is None else f"{r['sup_J_over_prediction']:.2f}"
            op = r["operating"] if r["operating"] == "constant" else f"step to {args.step_level:g} x u at {args.step_time:g} s"
            print(f"| {r['label']} | {pc} | {ratio:.2f} | {sup} | {_ci(r['false_alarm'])} | "
                  f"{_ci(r['isolated'])} | {r['absorb']} | {op} |")
        predicted = [r for r in mine if "prediction" in r]
        if predicted:
            print(f"\n{scenario} scenario: predicted before any run from [agents.uncertainty] relative = the row's "
                  "error (masfdi.design.uncertainty), against the measured isolated share; agreement over (case, agent) "
                  "pairs\n")
            print("| plants | relative bound | isolated, measured | predicted: worst case | agreement | "
                  "predicted: typical | agreement | predicted: plant check | agreement |")
            print("|---|---|---|---|---|---|---|---|---|")
            for r in predicted:
                p = r["prediction"]
                cells = [f"{100 * q['predicted_isolated']:.1f} % | {100 * q['agreement']:.1f} %"
                         for q in (p["worst"], p["typical"], p["plant_check"])]
                print(f"| {r['label']} | {p['error']:g} | {100 * r['isolated']['rate']:.1f} % | {' | '.join(cells)} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
