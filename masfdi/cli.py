"""Command line: ``masfdi design | build | run | ssp | campaign``. Parsing and printing only;
the work is done by the library functions each branch imports. The imports are per
branch (as fmpy's CLI does) so that ``--help`` and argument errors answer at once
instead of after loading cvxpy, fmpy and pythonfmu."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from . import __version__
from .errors import CosimError, InputError, MasfdiError, ReportError
from .spec import SCENARIOS, load_spec

PAPER_SCENARIOS = ("actuator", "sensor")


def _spec(path):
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
            raise InputError(args.design, "scenario", f"the design is for {design.spec.scenario!r}, "
                             f"not {args.scenario!r}")
        return design
    return design_network(_spec(args.spec).for_scenario(args.scenario))


def cmd_build(args) -> int:
    from .build_fmus.builder import build_network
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
        raise ReportError(report_path, "(file)", f"cannot be read as a report: {exc}") from None
    for report in data if isinstance(data, list) else [data]:
        if isinstance(report, dict) and report.get("scenario") == scenario:
            return {int(i): float(v) for i, v in report["thresholds"].items()}
    raise ReportError(report_path, "scenario", f"no report for scenario {scenario!r}")


def cmd_ssp(args) -> int:
    import tempfile
    from .build_fmus.builder import build_network
    from .build_fmus.ssp import export_ssp
    design = _design_for(args)
    thresholds = _thresholds_from(args.thresholds_from, design.spec.scenario) if args.thresholds_from else None
    with tempfile.TemporaryDirectory(prefix="masfdi_ssp_") as tmp:
        network_dir = build_network(design, Path(tmp) / "fmus", thresholds=thresholds)
        path = export_ssp(Path(network_dir), Path(args.out))
    print(f"wrote {path}" + (" with the thresholds of " + args.thresholds_from if thresholds else ""))
    return 0


# ---------------------------------------------------------------------------- run

def _print_summary(report: dict) -> None:
    print(f"\n== scenario {report['scenario']} (engine {report['engine']}) ==")
    th = report["thresholds"]
    cal = report["calibration"]
    print(f"thresholds J_th = {cal['threshold_margin']:g} x sup of J over {len(cal['seeds'])} fault-free runs "
          f"(t >= {cal['t_skip']:g} s): " + ", ".join(f"agent {i}: {v:.4g}" for i, v in th.items()))
    print(f"false alarms on {len(cal['validation_seeds'])} fault-free validation runs: "
          f"{100 * report['false_alarm_rate']:.1f}% of (run, agent) pairs")
    for ep in report["episodes"]:
        print(f"\nfault of agent {ep['fault_agent']} ({ep['kind']}) on [{ep['start']:g}, {ep['stop']:g}) s")
        print(f"  {'agent':>5}  {'pattern (blocks in neighbour order)':<36} {'signature (paper)':<28} {'names':>5} "
              f"{'detected after':>14} {'isolated after':>14}")
        for i, pattern in ep["patterns"].items():
            got = " ".join("".join(map(str, b)) for b in pattern)
            want = " ".join("".join(map(str, b)) for b in ep["paper_patterns"][i])
            dec = ep["decisions"][i]
            det, iso = ep["detection_delay"][i], ep["isolation_delay"][i]
            print(f"  {i:>5}  {got:<36} {want:<28} {dec if dec is not None else '-':>5} "
                  f"{(f'{det:.2f} s' if det is not None else '-'):>14} {(f'{iso:.2f} s' if iso is not None else '-'):>14}")
        for d in ep["differences_from_paper"]:
            print(f"  unlike the paper, r_{d['agent']}{d['neighbor']} channel {d['channel']} "
                  f"{'fired' if d['observed'] else 'stayed silent'}: {d['reason']}")
    outside = report["outside_episodes"]
    named = {i: v for i, v in outside["decision_time"].items() if v > 0}
    alarms = {i: v for i, v in outside["alarm_time"].items() if v > 0}
    print(f"\noutside the fault episodes (after t_skip, with a {outside['tail']:g} s tail): "
          f"alarms {alarms or 'none'}, agents named {named or 'none'}")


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
        from .files import write_json
        from .workflow import combine_results
        write_json(out / "report.json", reports)
        combine_results([out / sc / "results.csv" for sc in scenarios], scenarios, out / "results.csv")
    print(f"\nwrote {out / 'report.json'}, {out / 'results.csv'}{'' if args.no_plots else ', plots'} and the "
          f"SSP archive of each scenario in {time.monotonic() - started:.1f} s")
    return 0


# ---------------------------------------------------------------------------- campaign

def cmd_campaign(args) -> int:
    from .campaign import CampaignError, format_tables, parse_amplitudes, run_campaign
    amplitudes = parse_amplitudes(args.amplitudes)
    for name, value in (("seeds", args.seeds), ("workers", args.workers)):
        if value is not None and value < 1:
            raise CampaignError(f"--{name}", name, f"must be >= 1, got {value}")
    design = _design_for(args) if args.design else None
    spec = design.spec if design is not None else _spec(args.spec)
    scenario = design.spec.scenario if design is not None else args.scenario
    thresholds = _thresholds_from(args.thresholds_from, scenario) if args.thresholds_from else None
    if sys.stderr.isatty():
        bar = _progress_bar()

        def progress(done, total, failed):
            bar(f"campaign ({failed} failed)", done / total)
    else:
        step = {"next": 0.0}

        def progress(done, total, failed):  # a plain line every 10 % for logs
            if done / total >= step["next"] or done == total:
                step["next"] = done / total + 0.1
                print(f"campaign: {done}/{total} cases done, {failed} failed", file=sys.stderr, flush=True)
    started = time.monotonic()
    result = run_campaign(spec, args.out, scenario=scenario, seeds=args.seeds, amplitudes=amplitudes,
                          engine=args.engine, workers=args.workers, scheduler=args.scheduler,
                          thresholds=thresholds, thresholds_source=args.thresholds_from, design=design,
                          plots=not args.no_plots,
                          progress=progress, log=lambda msg: print(msg, file=sys.stderr))
    print(format_tables(result.summary))
    print(f"\nwrote {Path(args.out) / 'campaign.json'}{'' if args.no_plots else ' and plots'} "
          f"in {time.monotonic() - started:.1f} s")
    return 0


# ---------------------------------------------------------------------------- main

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="masfdi", description="H2/H- distributed fault detection and isolation "
                                "for heterogeneous multi-agent systems, as FMI 2.0 co-simulation components. "
                                "Without a SPEC, every command uses the paper's example.")
    p.add_argument("--version", action="version", version=f"masfdi {__version__}")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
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

    q = sub.add_parser("campaign", help="statistics over many runs: false alarms, missed detections, delays, "
                       "isolation confusion (on Dask)")
    spec_arg(q)
    scenario_arg(q)
    q.add_argument("--seeds", type=int, default=5, help="noise seeds per fault and amplitude, and fault-free runs; "
                   "also the calibration seeds (default: 5)")
    q.add_argument("--amplitudes", default="0.5,1,2", help="fault amplitude factors relative to the spec's "
                   "(default: 0.5,1,2)")
    q.add_argument("--engine", choices=("fmpy", "libcosim", "numpy"), default="fmpy",
                   help="FMUs through the fmpy master (default), libcosim, or the in-process numpy reference")
    q.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786); "
                   "default: a local cluster of worker processes")
    q.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core; "
                   "1: no Dask, a plain loop in this process)")
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--thresholds-from", metavar="REPORT", help="take the thresholds of a report.json "
                   "instead of calibrating")
    q.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    q.add_argument("--out", required=True, help="output folder (a campaign restarted on it resumes)")
    q.set_defaults(func=cmd_campaign)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.scenario_given = args.scenario is not None
    if args.scenario is None:
        args.scenario = args.scenario_default
    try:
        return args.func(args)
    except InputError as exc:
        if args.debug:
            raise
        for line in exc.problems:
            print(f"masfdi: error: {line}", file=sys.stderr)
        return 2
    except (MasfdiError, OSError) as exc:
        if args.debug:
            raise
        what = "co-simulation failed" if isinstance(exc, CosimError) else "error"
        print(f"masfdi: {what}: {exc}", file=sys.stderr)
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
