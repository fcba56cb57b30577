"""Command line: ``masfdi design | build | run | ssp``. Parsing and printing only;
the work is done by the library functions each branch imports."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .spec import SCENARIOS

PAPER_SCENARIOS = ("actuator", "sensor")


class UserError(Exception):
    """Anything the user can fix: printed as one line, exit code 2."""


def _spec(path):
    from .spec import load_spec
    return load_spec(path)


def _progress_bar(stream=sys.stderr):
    """A one-line progress bar, drawn only once a task has run for more than two seconds."""
    started: dict[str, float] = {}

    def show(task: str, fraction: float):
        now = time.monotonic()
        t0 = started.setdefault(task, now)
        if now - t0 < 2.0 and fraction < 1.0:
            return
        width = 30
        filled = int(round(width * min(max(fraction, 0.0), 1.0)))
        stream.write(f"\r{task:<26} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% {now - t0:6.1f} s")
        if fraction >= 1.0:
            stream.write("\n")
        stream.flush()
    return show


# ---------------------------------------------------------------------------- design

def _fmt(x) -> str:
    if x is None:
        return "inf"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.4g}"


def cmd_design(args) -> int:
    from .design import design_network, design_summary, save_design
    spec = _spec(args.spec).for_scenario(args.scenario)
    design = design_network(spec)
    path = save_design(design, args.save or f"design_{args.scenario}.json")
    summary = design_summary(design)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"scenario {summary['scenario']}: H- band |w| <= {spec.design.omega_bar:g} rad/s, "
          f"objective = {spec.design.beta2:g}*H- - {spec.design.beta1:g}*H2; design saved to {path}")
    cols = ("stable", "spectral_abscissa", "h2_norm", "hminus_index", "objective", "signature_margin")
    head = ("agent", "neighbours", "gain", "stable", "abscissa", "H2", "H-", "objective", "sig. margin")
    print(f"{head[0]:>5} {head[1]:<10} {head[2]:<8} " + " ".join(f"{h:>11}" for h in head[3:]))
    for a in summary["agents"]:
        for label, row in (("designed", a), ("L0", a["baseline"])):
            nb = ",".join(map(str, a["neighbors"])) if label == "designed" else ""
            ag = str(a["agent"]) if label == "designed" else ""
            print(f"{ag:>5} {nb:<10} {label:<8} " + " ".join(f"{_fmt(row[c]):>11}" for c in cols))
    return 0


# ---------------------------------------------------------------------------- build / ssp

def _design_for(args):
    from .design import design_network, load_design
    if getattr(args, "design", None):
        design = load_design(args.design)
        if args.scenario != design.spec.scenario and args.scenario_given:
            raise UserError(f"{args.design}: scenario: the design is for {design.spec.scenario!r}, "
                            f"not {args.scenario!r}")
        return design
    return design_network(_spec(args.spec).for_scenario(args.scenario))


def cmd_build(args) -> int:
    from build_fmus.builder import build_network
    design = _design_for(args)
    out = build_network(design, Path(args.out))
    network = json.loads((Path(out) / "network.json").read_text())
    print(f"wrote {len(network['components'])} FMUs and network.json to {out}")
    for c in network["components"]:
        print(f"  {c['fmu']}")
    return 0


def _thresholds_from(report_path: str, scenario: str) -> dict[int, float]:
    from .workflow import read_report
    try:
        data = read_report(report_path)
    except (OSError, ValueError) as exc:
        raise UserError(f"{report_path}: (file): cannot be read as a report: {exc}") from None
    for report in data if isinstance(data, list) else [data]:
        if isinstance(report, dict) and report.get("scenario") == scenario:
            return {int(i): float(v) for i, v in report["thresholds"].items()}
    raise UserError(f"{report_path}: scenario: no report for scenario {scenario!r}")


def cmd_ssp(args) -> int:
    import tempfile
    from build_fmus.builder import build_network
    from build_fmus.ssp import export_ssp
    design = _design_for(args)
    thresholds = _thresholds_from(args.thresholds_from, design.spec.scenario) if args.thresholds_from else None
    with tempfile.TemporaryDirectory(prefix="masfdi_ssp_") as tmp:
        network_dir = build_network(design, Path(tmp) / "fmus", thresholds=thresholds)
        path = export_ssp(Path(network_dir), Path(args.out))
    print(f"wrote {path}" + (" with the thresholds of " + args.thresholds_from if thresholds else ""))
    return 0


# ---------------------------------------------------------------------------- run

def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _rate(x) -> str:
    return "-" if x is None else f"{x:.2g}"


def _print_thresholds(report: dict) -> None:
    cal = report["calibration"]
    rule, target = cal["threshold_rule"], report.get("false_alarm_target")
    K, n_val = len(cal["seeds"]), len(cal["validation_seeds"])
    if rule == "margin":
        print(f"thresholds J_th = {cal['threshold_margin']:g} x sup of J over {K} fault-free runs "
              f"(t >= {cal['t_skip']:g} s), rule 'margin' (no false-alarm target set)")
    else:
        print(f"false-alarm target: {target['rate']:g} per agent per {target['period']:g} s at confidence "
              f"{target['confidence']:g} (= {target['per_run']:.3g} per {target['run_length']:g} s run); "
              f"thresholds by rule {rule!r} from {K} fault-free runs (t >= {cal['t_skip']:g} s); the "
              f"distribution-free order-statistic bound needs {target['runs_needed_order_statistic']} runs")
    print(f"  {'agent':>5} {'J_th':>9} {'model':<28} {'predicted per run [interval]':<30} "
          f"measured on {n_val} validation runs [Clopper-Pearson]")
    for i, c in report["threshold_calibration"].items():
        model = c["model"] or {}
        if model.get("distribution") == "gumbel_r":
            desc = f"Gumbel loc {model['loc']:.3g} scale {model['scale']:.2g}"
        elif model.get("distribution") == "genextreme":
            desc = f"GEV shape {model['shape']:.2f} loc {model['loc']:.3g}"
        elif model:
            desc = f"order statistic {model['order']} of {model['runs']}"
        else:
            desc = "-"
        pred = (f"{_rate(c['predicted_per_run'])} [{_rate(c['predicted_interval_per_run'][0])}, "
                f"{_rate(c['predicted_interval_per_run'][1])}]") if c["predicted_interval_per_run"] else "-"
        meas = (f"{c['validation_runs_with_alarm']} of {c['validation_runs']} "
                f"[{_rate(c['measured_interval_per_run'][0])}, {_rate(c['measured_interval_per_run'][1])}]")
        print(f"  {i:>5} {c['threshold']:>9.4g} {desc:<28} {pred:<30} {meas}")
    print(f"false alarms on {n_val} fault-free validation runs: "
          f"{100 * report['false_alarm_rate']:.1f}% of (run, agent) pairs")


def _seconds(per_agent: dict) -> str:
    return ", ".join(f"agent {i} {v:g} s" for i, v in per_agent.items()) or "none"


def _episode_name(ep: dict) -> str:
    return f"f{ep['fault_agent']} on [{ep['start']:g}, {ep['stop']:g}) s"


def _print_summary(report: dict) -> None:
    print(f"\n== scenario {report['scenario']} (engine {report['engine']}) ==")
    _print_thresholds(report)
    for ep in report["episodes"]:
        print(f"\nfault of agent {ep['fault_agent']} ({ep['kind']}) on [{ep['start']:g}, {ep['stop']:g}) s; "
              f"shares of the fault interval")
        print(f"  {'agent':>5}  {'pattern (blocks in neighbour order)':<36} {'signature (paper)':<20} "
              f"{'named f':>7} {'nobody':>6} {'other':>6} {'detected after':>14} {'isolated after':>14}  isolated")
        for i, pattern in ep["patterns"].items():
            got = " ".join("".join(map(str, b)) for b in pattern)
            want = " ".join("".join(map(str, b)) for b in ep["paper_patterns"][i])
            det, iso = ep["detection_delay"][i], ep["isolation_delay"][i]
            print(f"  {i:>5}  {got:<36} {want:<20} {_pct(ep['named_faulty_share'][i]):>7} "
                  f"{_pct(ep['named_nobody_share'][i]):>6} {_pct(ep['named_other_share'][i]):>6} "
                  f"{(f'{det:.2f} s' if det is not None else 'never'):>14} "
                  f"{(f'{iso:.2f} s' if iso is not None else 'never'):>14}  "
                  f"{'yes' if ep['isolated'][i] else 'NO'}")
        for d in ep["differences_from_paper"]:
            print(f"  unlike the paper, r_{d['agent']}{d['neighbor']} channel {d['channel']} "
                  f"{'fired' if d['observed'] else 'stayed silent'}: {d['reason']}")
    outside = report["outside_episodes"]
    named = {i: v for i, v in outside["wrong_naming_time"].items() if v > 0}
    alarms = {i: v for i, v in outside["false_alarm_time"].items() if v > 0}
    print(f"\noutside the fault episodes (after t_skip, with a {outside['tail']:g} s tail): "
          f"false alarm time {_seconds(alarms)}, wrong naming time {_seconds(named)}")
    pairs = sum(len(ep["isolated"]) for ep in report["episodes"])
    print(f"rule: {report['isolation_rule']}")
    if report["all_isolated"]:
        print(f"isolated: {pairs} of {pairs} (agent, episode) pairs")
        return
    print(f"NOT isolated: {len(report['not_isolated'])} of {pairs} (agent, episode) pairs:")
    by_start = {(ep["fault_agent"], ep["start"]): ep for ep in report["episodes"]}
    for miss in report["not_isolated"]:
        ep = by_start[(miss["fault_agent"], miss["start"])]
        i = str(miss["agent"])
        print(f"  NOT isolated: agent {i} in episode {_episode_name(ep)} (named nobody "
              f"{_pct(miss['named_nobody_share'])}, another agent {_pct(miss['named_other_share'])}, "
              f"agent {miss['fault_agent']} {_pct(miss['named_faulty_share'])} of the time)")


def cmd_run(args) -> int:
    from .workflow import run_scenario
    spec = _spec(args.spec)
    scenarios = PAPER_SCENARIOS if args.scenario == "all" else (args.scenario,)
    out = Path(args.out)
    bar = _progress_bar() if sys.stderr.isatty() or args.progress else None
    reports = []
    started = time.monotonic()
    for sc in scenarios:
        target = out if len(scenarios) == 1 else out / sc
        report = run_scenario(spec, sc, target, seeds=args.seeds, engine=args.engine, plots=not args.no_plots,
                              log=lambda msg: print(msg, file=sys.stderr), progress=bar)
        reports.append(report)
        _print_summary(report)
    if len(scenarios) > 1:
        from .workflow import combine_results, write_json
        write_json(out / "report.json", reports)
        combine_results([out / sc / "results.csv" for sc in scenarios], scenarios, out / "results.csv")
    print(f"\nwrote {out / 'report.json'}, {out / 'results.csv'}{'' if args.no_plots else ', plots'} and the "
          f"SSP archive of each scenario in {time.monotonic() - started:.1f} s")
    return 0


# ---------------------------------------------------------------------------- main

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="masfdi", description="H2/H- distributed fault detection and isolation "
                                "for heterogeneous multi-agent systems, as FMI 2.0 co-simulation components. "
                                "Without a SPEC, every command uses the paper's example.")
    sub = p.add_subparsers(dest="command", required=True)

    def spec_arg(q):
        q.add_argument("spec", nargs="?", default=None,
                       help="network spec (TOML); default: the paper's example embedded in the package")

    def scenario_arg(q, choices=SCENARIOS, default="actuator"):
        q.add_argument("--scenario", choices=choices, default=None,
                       help=f"fault preset (default: {default})")
        q.set_defaults(scenario_default=default)

    q = sub.add_parser("design", help="design the observer gains and print their certified norms")
    spec_arg(q)
    scenario_arg(q)
    q.add_argument("--json", action="store_true", help="print the design as JSON")
    q.add_argument("--save", help="design file to write (default: design_<scenario>.json)")
    q.set_defaults(func=cmd_design)

    q = sub.add_parser("build", help="write one plant, stimulus and observer FMU per agent")
    spec_arg(q)
    scenario_arg(q)
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--out", required=True, help="output folder")
    q.set_defaults(func=cmd_build)

    q = sub.add_parser("run", help="calibrate thresholds, co-simulate the faults, detect and isolate them")
    spec_arg(q)
    scenario_arg(q, SCENARIOS + ("all",), "all")
    q.add_argument("--out", default="masfdi-out", help="output folder (default: masfdi-out)")
    q.add_argument("--seeds", type=int, default=5, help="calibration seeds, and as many validation seeds (default: 5)")
    q.add_argument("--engine", choices=("fmpy", "libcosim"), default="fmpy", help="co-simulation engine")
    q.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    q.add_argument("--progress", action="store_true", help="show progress bars even when stderr is not a terminal")
    q.set_defaults(func=cmd_run)

    q = sub.add_parser("ssp", help="export the network as an SSP 1.0 archive")
    spec_arg(q)
    scenario_arg(q)
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--out", required=True, help="the .ssp file to write")
    q.add_argument("--thresholds-from", metavar="REPORT", help="bind the thresholds calibrated in a report.json")
    q.set_defaults(func=cmd_ssp)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.scenario_given = args.scenario is not None
    if args.scenario is None:
        args.scenario = args.scenario_default
    from .spec import SpecError
    try:
        from orchestrator.master import CosimError, NetworkError
    except ImportError:  # pragma: no cover - the orchestrator ships with the package
        CosimError = NetworkError = SpecError
    try:
        return args.func(args)
    except (SpecError, NetworkError, UserError) as exc:
        print(f"masfdi: error: {exc}", file=sys.stderr)
        return 2
    except CosimError as exc:
        print(f"masfdi: co-simulation failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        print(f"masfdi: interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return 130


def console_main() -> None:
    """Entry point of the ``masfdi`` command: ``main``, then a hard exit.

    pythonfmu 0.7's export library tears down its Python state in C++ static
    destructors after the interpreter has finalised, which now and then aborts
    the process with a corrupted heap at exit (the work is done and written by
    then; PythonFMU#228). A process that has loaded its FMUs therefore leaves
    through os._exit once everything is flushed, so the exit code is the
    command's and not that abort.
    """
    import os
    try:
        code = main()
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # e.g. `masfdi build ... | head`: the reader has gone, nothing to say
        code = 0
    os._exit(code)


if __name__ == "__main__":
    console_main()
