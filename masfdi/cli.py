"""Command line: ``masfdi design | build | run | ssp | fmu | cosim | campaign | conformance | linearize | identify``. Parsing and printing only;
the work is done by the library functions each branch imports. The imports are per
branch (as fmpy's CLI does) so that ``--help`` and argument errors answer at once
instead of after loading cvxpy, fmpy and pythonfmu."""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

from masfdi import __version__
from masfdi.errors import STOP_SIGNALS, CosimError, InputError, MasfdiError, Terminated, interruption, signal_name, signal_of
from masfdi.build_fmus.backends import BACKENDS, DEFAULT as DEFAULT_BACKEND, fmi_versions
from masfdi.engines.registry import ENGINES, fmu_engines
from masfdi.files import check_not_input, check_output_file, check_output_folder, scratch
from masfdi.network import NO_THRESHOLD
from masfdi.report.plots import FORMATS
from masfdi.model.spec import MAX_SEEDS, SCENARIOS, load_spec
from masfdi.report.summary import fmt, print_brief, print_summary

PAPER_SCENARIOS = ("actuator", "sensor")


def _spec(path):
    if path is None:
        return load_spec(None)
    from masfdi.plants import load_spec as load_with_plants   # can take matrices from a plant FMU (linearize = true)
    return load_with_plants(path)


def _progress_bar(stream=sys.stderr):
    """Progress of long tasks: on a terminal a one-line bar (drawn once a task has run two seconds);
    otherwise (a log, a CI job) a plain line at every quarter. A task's clock starts at its first
    report, which the library makes at fraction 0 when the work starts."""
    started: dict[str, float] = {}
    quarters: dict[str, int] = {}
    tty = stream.isatty()

    def show(task: str, fraction: float):
        now = time.monotonic()
        t0 = started.setdefault(task, now)
        fraction = min(max(fraction, 0.0), 1.0)
        if not tty:
            quarter = int(fraction * 4)
            if quarter > quarters.get(task, 0):
                quarters[task] = quarter
                stream.write(f"{task}: {100 * fraction:.0f}% after {now - t0:.1f} s\n")
                stream.flush()
            return
        if now - t0 < 2.0 and fraction < 1.0:
            return
        width = 30
        filled = int(round(width * fraction))
        stream.write(f"\r{task:<26} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% {now - t0:6.1f} s")
        if fraction >= 1.0:
            stream.write("\n")
        stream.flush()
    return show


# ---------------------------------------------------------------------------- design

def _inputs(args, spec=None) -> dict:
    """The files a command reads, by the user's name for them: an output must not be one of them. With
    ``spec``, its plant FMUs too; a network folder's network.json and FMUs too (an output inside the folder
    may be new, but never one of those)."""
    from masfdi.model.spec import plant_files
    from masfdi.network import network_files
    named = {"the spec": "spec", "--design": "design", "--thresholds-from": "thresholds_from",
             "the network": "network", "the source": "source"}
    found = {what: getattr(args, attr) for what, attr in named.items() if getattr(args, attr, None)}
    network = getattr(args, "network", None)
    if network and Path(network).is_dir():
        found.update(network_files(network))
    return {**found, **(plant_files(spec) if spec is not None else {})}


def default_design_file(spec, scenario: str) -> str:
    """``design_<spec name>_<scenario>.json``: designs of different specs do not overwrite each other."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", spec.name).strip("._") or "spec"
    return f"design_{name}_{scenario}.json"


def cmd_design(args) -> int:
    from masfdi.design.synthesis import design_network, design_summary, save_design
    spec = _spec(args.spec).for_scenario(args.scenario)
    save = args.save if args.save is not None else default_design_file(spec, args.scenario)
    target = check_output_file(save, "--save", _inputs(args))
    design = design_network(spec)
    path = save_design(design, target)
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
            print(f"{ag:>5} {nb:<10} {label:<8} " + " ".join(f"{fmt(row[c]):>11}" for c in cols))
    print("isolation (off-signature transfers of the designed gain, recomputed):")
    for a in summary["agents"]:
        iso = a["isolation"]
        zero = "zero by structure, " if iso["structural_zero"] else ""
        print(f"  agent {a['agent']}: {iso['mode']}, {zero}largest off-signature gain "
              f"{iso['max_off_signature_dc']:.3g} at DC, {iso['max_off_signature_band']:.3g} over the band")
        if "auto" in iso:
            print(f"    auto chose {iso['auto']['reason']}")
    return 0


# ---------------------------------------------------------------------------- build / ssp

def _design_source(args):
    """(the saved design of --design or None, its spec or the spec to design): read and checked, so that the
    other inputs can be checked against the spec before designing, which takes seconds."""
    from masfdi.design.synthesis import load_design
    if getattr(args, "design", None):
        if args.spec is not None:
            raise InputError(args.spec, "SPEC", f"given with --design {args.design}, whose file holds the spec it "
                             "was designed for: give one of them")
        design = load_design(args.design, args.scenario if args.scenario_given else None)
        return design, design.spec
    return None, _spec(args.spec).for_scenario(args.scenario)


def _design_for(args):
    from masfdi.design.synthesis import design_network
    design, spec = _design_source(args)
    return design or design_network(spec)


def _thresholds(args, spec) -> dict[int, float] | None:
    from masfdi.jobs.workflow import thresholds_from_report
    if not args.thresholds_from:
        return None
    return thresholds_from_report(args.thresholds_from, spec.scenario, spec.ids)


def _no_threshold_warning(what: str) -> None:
    print(f"masfdi: warning: {what} no thresholds (J_th = {NO_THRESHOLD:g}), so the observers never alarm; "
          "give --thresholds-from REPORT (a report.json of masfdi run) to detect faults", file=sys.stderr)


def _plants(spec, *, ssp: bool = False) -> dict:
    """The resolved plant FMUs of the user's of a spec, checked against the export."""
    from masfdi.plants.mapping import resolve_plants, unmapped_disturbance
    from masfdi.jobs.workflow import check_engines
    plants = resolve_plants(spec)
    check_engines(spec, plants, engine="fmpy", ssp=ssp)
    for line in unmapped_disturbance(spec):
        print(line, file=sys.stderr)
    return plants


def cmd_build(args) -> int:
    from masfdi.build_fmus.builder import build_network, replaced_files
    from masfdi.design.synthesis import design_network
    check_output_folder(args.out, "--out", _inputs(args), ("network.json",))
    design, spec = _design_source(args)   # the report and the plant FMUs checked before designing
    check_not_input(args.out, "--out", _inputs(args, spec), replaced_files(args.out, spec.ids))
    thresholds = _thresholds(args, spec)
    plants = _plants(spec)
    design = design or design_network(spec)
    out = build_network(design, Path(args.out), thresholds=thresholds, backend=args.backend,
                        observers_only=args.observers_only, fmi=args.fmi, plants=plants)
    network = json.loads((Path(out) / "network.json").read_text())
    print(f"wrote {len(network['components'])} {'observer ' if args.observers_only else ''}FMUs and network.json "
          f"to {out}" + (f" with the thresholds of {args.thresholds_from}" if thresholds else ""))
    for c in network["components"]:
        print(f"  {c['fmu']}")
    if args.observers_only:
        _print_interface(out)
    if thresholds is None:
        _no_threshold_warning("the FMUs have")
    return 0


def _print_interface(network_dir, observers_only: bool = False) -> None:
    from masfdi.build_fmus.interface import read_interface
    from masfdi.network import observers_only as observers_of, read_network
    ports = read_interface(network_dir, observers_of(read_network(network_dir)) if observers_only else None)
    for kind, what in (("input", "inputs"), ("output", "outputs")):
        names = [p.name for p in ports if p.kind == kind]
        if names:
            shown = ", ".join(names[:4]) + (f", ... ({len(names)} in all)" if len(names) > 4 else "")
            print(f"  system {what}: {shown}")


def cmd_ssp(args) -> int:
    from masfdi.build_fmus.builder import build_network
    from masfdi.design.synthesis import design_network
    from masfdi.build_fmus.ssp import export_ssp
    check_output_file(args.out, "--out", _inputs(args))
    if args.thresholds_from and args.no_thresholds:
        raise InputError("--no-thresholds", "(option)", f"contradicts --thresholds-from {args.thresholds_from}: "
                         "give one of them")
    if not (args.thresholds_from or args.no_thresholds):
        raise InputError("--thresholds-from", "(missing)", "an archive without thresholds never alarms; give "
                         "--thresholds-from REPORT, or --no-thresholds to export it anyway")
    design, spec = _design_source(args)   # the report and the plant FMUs checked before designing
    check_output_file(args.out, "--out", _inputs(args, spec))
    thresholds = _thresholds(args, spec)
    plants = _plants(spec, ssp=True)
    design = design or design_network(spec)
    with scratch("ssp") as tmp:
        network_dir = build_network(design, Path(tmp) / "fmus", thresholds=thresholds, backend=args.backend,
                                    observers_only=args.observers_only, plants=plants)
        interface = args.interface or args.observers_only
        from masfdi.build_fmus.ssp import INTERFACE_NOTE
        path = export_ssp(Path(network_dir), Path(args.out), interface=interface)
        print(f"wrote {path}" + (" (observers only)" if args.observers_only else "")
              + (f" with the thresholds of {args.thresholds_from}" if thresholds else ""))
        if interface:
            _print_interface(network_dir)
            print(f"  note: {INTERFACE_NOTE}")
        else:
            print("  a closed system (no connectors of its own; Ecos, libcosim and masfdi run it as it is): "
                  "--interface writes the system interface for an importer that embeds it")
    if thresholds is None:
        _no_threshold_warning("the archive has")
    return 0


def cmd_fmu(args) -> int:
    from masfdi.build_fmus.container import CONTAINER_NOTE, export_fmu
    from masfdi.build_fmus.ssp import network_from_ssp
    check_output_file(args.out, "--out", _inputs(args))
    source = Path(args.network)
    with scratch("fmu") as tmp:
        network_dir = source
        if source.is_file():
            network_dir = network_from_ssp(source, Path(tmp) / "network")
        path = export_fmu(network_dir, Path(args.out), observers_only=args.observers_only,
                          allow_no_thresholds=args.no_thresholds, source=source if source.is_file() else None)
        print(f"wrote {path}: one FMI 2.0 co-simulation FMU of {source}"
              + (" (observers only)" if args.observers_only else ""))
        _print_interface(network_dir, observers_only=args.observers_only)
        print(f"  note: {CONTAINER_NOTE}")
    if args.no_thresholds:
        _no_threshold_warning("the FMU may have")
    return 0


def cmd_augment(args) -> int:
    from masfdi.jobs.augment import AUGMENT_OUTPUTS, augment, quiet_line

    ssp = Path(args.system)
    config = Path(args.config) if args.config else ssp.with_suffix(".toml")
    check_output_folder(args.out, "--out", {"SYSTEM": ssp, "--config": config}, AUGMENT_OUTPUTS)
    if args.seeds < 1:
        raise InputError("--seeds", "(option)", f"must be at least 1, got {args.seeds}")
    report = augment(ssp, Path(args.out), config=config, injectors=args.injectors, backend=args.backend,
                     seeds=args.seeds, interface=not args.no_interface)
    iso = report["isolated"]
    print(f"isolated: {iso['count']} of {iso['of']} (fault, agent) pairs in reach; "
          "thresholds " + ", ".join(f"J_th,{i} = {v:.4g}" for i, v in report["thresholds"].items()))
    for ep in report["episodes"]:
        missed = [i for i, ok in ep["isolated"].items() if ep["in_reach"][i] and not ok]
        print(f"  {'sensor fault' if ep['kind'] == 'sensor' else 'fault'} of agent {ep['fault_agent']} on "
              f"[{ep['start']:g}, {ep['stop']:g}) s: "
              + (f"NOT isolated by agent(s) {', '.join(missed)}" if missed else "isolated by every agent in reach"))
    print(f"  outside the faults (after t_skip, each fault's tail of {report['tail']:g} s excluded): {quiet_line(report)}")
    if any(ep["kind"] == "sensor" for ep in report["episodes"]):
        print(f"  injection: {report['injection']}")
    for name, what in report["engines"].items():
        print(f"  {name}: {what}")
    print(f"wrote {args.out}: " + ", ".join(report["files"]) + ", report.json, report.html")
    return 0


# ---------------------------------------------------------------------------- run

def cmd_run(args) -> int:
    from masfdi.report.html import PAGE
    from masfdi.jobs.workflow import run_scenarios
    spec = _spec(args.spec)
    scenarios = PAPER_SCENARIOS if args.scenario == "all" else (args.scenario,)
    out = Path(args.out)

    def show(report: dict, folder: Path) -> None:
        if args.verbose:
            print(f"\nreport: {folder / PAGE}")
            print_summary(report)
        else:
            print_brief(report, folder / PAGE)

    started = time.monotonic()
    reports = run_scenarios(spec, scenarios, args.out, seeds=args.seeds, engine=args.engine, backend=args.backend,
                            calibration_engine=args.calibration_engine,
                            plots=False if args.no_plots else args.format,
                            log=lambda msg: print(msg, file=sys.stderr), progress=_progress_bar(), on_report=show)
    if len(reports) > 1:
        from masfdi.report.html import isolation_line, verdict
        print("\n" + "; ".join(f"{r['scenario']}: {isolation_line(verdict(r))}" for r in reports))
    print(f"\nreport: {out / PAGE} (every scenario: verdict, thresholds, isolation ranges, episodes, figures)")
    no_ssp = [r["network_ssp"] for r in reports if r.get("network_ssp", "written") != "written"]
    print(f"wrote {out / 'report.json'}, {out / 'results.csv'}{'' if args.no_plots else ', plots'} and, per "
          f"scenario, the FMUs{'' if no_ssp else ' and SSP archive'} with the calibrated thresholds in "
          f"{time.monotonic() - started:.1f} s" + (f"; network.ssp {no_ssp[0]}" if no_ssp else ""))
    return 0


# ---------------------------------------------------------------------------- cosim

def cmd_cosim(args) -> int:
    from masfdi.jobs.cosim import cosimulate, parse_assignment
    parameters: dict[str, dict] = {}
    for text in args.set or []:
        instance, variable, value = parse_assignment(text)
        if variable in parameters.get(instance, {}):   # which one was meant? not the last by accident
            raise InputError("--set", text, f"sets {instance}.{variable} a second time; give each variable once")
        parameters.setdefault(instance, {})[variable] = value
    record = _items(args.record, "--record") if args.record else None
    bar = _progress_bar()
    run = cosimulate(args.source, args.out, stop_time=args.stop, step=args.step, parameters=parameters or None,
                     record=record, engine=args.engine, progress=(lambda t, stop: bar("co-simulation", t / stop))
                     if bar else None, out_option="--out",
                     options={"stop_time": "--stop", "step": "--step", "parameters": "--set", "record": "--record"})
    res = run.results
    print(f"co-simulated {run.source} with {run.engine}: {len(res.time) - 1} steps to t = {res.time[-1]:g} s, "
          f"{len(res.signals)} outputs recorded in {Path(args.out) / 'results.csv'}")
    for observer, spans in run.decisions.items():
        text = ", ".join(f"agent {s['names']} on [{s['start']:g}, {s['stop']:g}) s" for s in spans) or "nobody"
        print(f"  {observer} named {text}")
    if not run.decisions:
        print("  (no observer decisions were recorded)")
    return 0


# ---------------------------------------------------------------------------- conformance

def _items(text: str, option: str) -> list[str]:
    """The items of a comma-separated option value; an empty one ("1,,2", a trailing comma) is a typo that
    would otherwise drop an item unnoticed."""
    items = [v.strip() for v in text.split(",")]
    if not all(items):
        raise InputError(option, text, "has an empty item; separate the items by single commas")
    return items


def _agent_list(text: str) -> list[int]:
    items = _items(text, "--agents")
    try:
        return [int(a) for a in items]
    except ValueError:
        raise InputError("--agents", text, "must be agent ids separated by commas, e.g. 1,4") from None


def cmd_conformance_export(args) -> int:
    from masfdi.conformance.kit import check_export, export_kit
    from masfdi.design.synthesis import design_network
    agents = _agent_list(args.agents) if args.agents else None
    design, spec = _design_source(args)   # the agents, stop time and folder checked before designing
    check_export(spec, args.out, agents=agents, stop_time=args.stop_time, seeds=args.seeds)
    design = design or design_network(spec)
    kit = export_kit(design, args.out, agents=agents, stop_time=args.stop_time, seeds=args.seeds)
    print(f"wrote the conformance kit of scenario {kit.scenario} to {kit.root} (0 to {kit.stop_time:g} s, "
          f"step {kit.step:g} s)")
    print("thresholds " + ", ".join(f"J_th,{i} = {v:.6g}" for i, v in kit.thresholds.items())
          + f" ({kit.threshold_source})")
    print(f"references from the numpy reference; the fmpy co-simulation equalled it to {kit.proof_deviation:.2g}")
    for m in kit.models:
        extra = ""
        if m.role == "observer":
            named = ", ".join(map(str, m.decisions)) or "nobody"
            extra = f"; first flag at {m.first_alarm:g} s, names {named}"
        print(f"  {m.directory}: {len(m.inputs)} inputs, compare {len(m.outputs)} variables{extra}")
    print(f"  {kit.network_dir}: network.ssp and results.csv (Jacobi)")
    return 0


def cmd_conformance_check(args) -> int:
    from masfdi.conformance.check import check_result
    report = check_result(args.result, args.reference, rtol=args.rtol, atol=args.atol)
    print(f"{report.result} against {report.reference} "
          f"(pass: |result - reference| <= {report.atol:g} + {report.rtol:g} * |reference|)")
    width = max([len("variable")] + [len(v.name) for v in report.variables])
    print(f"{'variable':<{width}}  {'largest deviation':>17}  {'at t [s]':>9}  {'first exceeds at':>16}  status")
    for v in report.variables:
        if v.missing:
            print(f"{v.name:<{width}}  {'-':>17}  {'-':>9}  {'-':>16}  FAIL (missing in the result)")
            continue
        at = f"{v.at_time:g}" if v.at_time is not None and v.max_deviation > 0 else "-"
        first = f"{v.first_exceeded:g} s" if v.first_exceeded is not None else "-"
        print(f"{v.name:<{width}}  {v.max_deviation:>17.3g}  {at:>9}  {first:>16}  {'pass' if v.passed else 'FAIL'}")
    for p in report.problems:
        print(f"FAIL: {p}")
    band = "passed" if report.band_problem is None else f"FAIL: {report.band_problem}"
    print(f"Cross-Check epsilon band (fmpy validate_result): {band}")
    failed = [v.name for v in report.variables if not v.passed]
    if report.passed:
        print(f"PASSED: all {len(report.variables)} variables within the tolerance")
        return 0
    print(f"FAILED: {len(failed)} of {len(report.variables)} variables outside the tolerance"
          + (f" ({', '.join(failed[:8])}{', ...' if len(failed) > 8 else ''})" if failed else "")
          + ("" if not report.problems else f"; {len(report.problems)} other problem(s)"))
    return 1


def _conformance_arguments(q) -> None:
    csub = q.add_subparsers(dest="conformance_command", required=True)
    e = csub.add_parser("export", help="write the kit: fmus/2.0/cs/linux64/masfdi/<version>/<model>/ and "
                        "ssp/masfdi/<version>/network/")
    _spec_arg(e)
    _scenario_arg(e)
    e.add_argument("--design", help="use a saved design file instead of designing")
    e.add_argument("--agents", help="agents whose stimulus, plant and observer to export, e.g. 1,4 (default: all)")
    e.add_argument("--stop-time", type=float, default=None,
                   help="seconds (default: the first fault's start + 2 s; the rules cap each CSV at 1 MB)")
    e.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=5, help="fault-free runs to calibrate the thresholds on (default: 5)")
    e.add_argument("--out", required=True, help="root folder of the kit")
    e.set_defaults(func=cmd_conformance_export)
    c = csub.add_parser("check", help="compare an importer's result CSV with a reference of the kit; "
                        "exit 0 if every variable passes, 1 if any fails, 2 for unusable input")
    c.add_argument("result", help="the importer's result (CSV: time, then one column per variable)")
    c.add_argument("--reference", required=True, help="a model folder of the kit, or its network folder")
    c.add_argument("--rtol", type=float, default=None, help="relative tolerance (default: RelTol of the _ref.opt)")
    c.add_argument("--atol", type=float, default=None, help="absolute tolerance (default: AbsTol of the _ref.opt)")
    c.set_defaults(func=cmd_conformance_check, scenario=None, scenario_default=None)


# ---------------------------------------------------------------------------- linearize

def _assignments(items, option: str) -> dict:
    """``NAME=VALUE`` pairs; VALUE is read as TOML (a number, true/false or a list such as [[1, 0], [0, 1]])."""
    import tomllib
    out = {}
    for text in items or []:
        name, sep, raw = text.partition("=")
        if not (sep and name.strip() and raw.strip()):
            raise InputError(option, text, "expected NAME=VALUE, e.g. m=2 or 'A=[[-1, 0], [0, -2]]'")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise InputError(option, text, f"the value {raw.strip()!r} is not a number, true/false or a list") from None
        if not _finite(value):   # nan, inf, or a number beyond the doubles (1e400)
            raise InputError(option, text, f"the value {raw.strip()!r} is not finite")
        if name.strip() in out:
            raise InputError(option, text, f"sets {name.strip()} a second time; give each variable once")
        out[name.strip()] = value
    return out


def _finite(value) -> bool:
    if isinstance(value, list):
        return all(map(_finite, value))
    return not isinstance(value, float) or math.isfinite(value)


def _list(text, option: str):
    return None if text is None else _items(text, option)


def _plant_source(args, target, verb: str):
    """What linearize and identify work on: the FMU given, or the plant FMU of ``--agent`` in the spec given,
    with the spec's start values, mapping and operating point (the command line's on top). Returns
    (fmu, start, mapping, operating inputs, the spec or None)."""
    source = Path(args.source)
    start = _assignments(args.set, "--set")
    mapping = {"u": _list(args.u, "--u"), "f": _list(args.f, "--f") or [], "d": _list(args.d, "--d") or [],
               "y": _list(args.y, "--y")}
    if source.suffix.lower() != ".toml":
        return source, start, mapping, {}, None
    spec = _spec(source)
    if args.agent is None:
        raise InputError("--agent", "(missing)", f"{source} is a spec: say which agent's plant FMU to {verb}")
    try:
        agent = spec.agent(args.agent)
    except KeyError:
        raise InputError("--agent", str(args.agent), f"no agent {args.agent} in {source}") from None
    if agent.plant is None:
        raise InputError(source, f"agent {args.agent}", "has no [agents.plant] table naming a plant FMU")
    from masfdi.plants.linearize import operating_inputs
    plant = agent.plant.for_scenario(args.scenario)
    if target is not None:
        check_output_file(args.out, "--out", _inputs(args, spec))
    mapping = {"u": list(plant.u), "f": list(plant.f or []), "d": list(plant.d or []), "y": list(plant.y)}
    operating = operating_inputs(plant, agent.u)   # the spec's operating point: u as given, no f, no d
    return plant.fmu, {**plant.start_values, **start}, mapping, operating, spec


def cmd_linearize(args) -> int:
    from masfdi.files import atomic_write
    from masfdi.plants.linearize import linearize
    target = check_output_file(args.out, "--out", _inputs(args)) if args.out is not None else None
    fmu, start, mapping, operating, _ = _plant_source(args, target, "linearize")
    states = None
    if args.states:
        try:
            states = [float(v) for v in args.states.split(",")]
        except ValueError:
            raise InputError("--states", args.states, "expected comma-separated numbers") from None
    inputs = {**operating, **{k: float(v) for k, v in _assignments(args.input, "--input").items()}}
    lin = linearize(fmu, u=mapping["u"], f=mapping["f"], d=mapping["d"], y=mapping["y"], start=start,
                    inputs=inputs, states=states, time=args.time, eps=args.eps,
                    finite_differences=args.finite_differences)
    text = lin.toml(start)
    if target is None:
        sys.stdout.write(text)
    else:
        atomic_write(target, text)
    print(f"linearized {Path(fmu).name} (FMI {lin.fmi}.0): {lin.matrices['A'].shape[0]} states, "
          f"{len(lin.mapping['u'])} u, {len(lin.mapping['f'])} f, {len(lin.mapping['d'])} d, "
          f"{len(lin.mapping['y'])} y; {lin.method}" + (f"; wrote {target}" if target else ""), file=sys.stderr)
    if lin.no_input:
        print(f"masfdi: warning: {fmu}: u: {lin.no_input}", file=sys.stderr)
    for key, off in lin.offsets.items():
        if off.size and abs(off).max() > 0:
            print(f"masfdi: warning: the operating point has a constant term in {key} ({off.tolist()}), which masfdi's "
                  "agent model x' = A x + B u + ..., y = C x + ... cannot hold: linearize at an equilibrium with the "
                  "variables shifted to it", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------- identify

def cmd_identify(args) -> int:
    from masfdi.files import atomic_write
    from masfdi.plants.identify import identify
    target = check_output_file(args.out, "--out", _inputs(args)) if args.out is not None else None
    fmu, start, mapping, operating, spec = _plant_source(args, target, "identify")
    step = args.step if spec is None or args.step is not None else spec.simulation.step
    amplitude, amplitudes = 1.0, _assignments([a for a in args.amplitude or [] if "=" in a], "--amplitude")
    for text in (a for a in args.amplitude or [] if "=" not in a):
        try:
            amplitude = float(text)
        except ValueError:
            raise InputError("--amplitude", text, "expected a number, or NAME=VALUE per FMU input") from None
    inputs = {**operating, **{k: float(v) for k, v in _assignments(args.input, "--input").items()}}
    idn = identify(fmu, u=mapping["u"], f=mapping["f"], d=mapping["d"], y=mapping["y"], start=start, inputs=inputs,
                   step=0.01 if step is None else step, duration=args.duration, amplitude=amplitude,
                   amplitudes=amplitudes, order=args.order,
                   max_order=args.max_order, hold=args.hold, seed=args.seed)
    text = idn.toml(start)
    if target is None:
        sys.stdout.write(text)
    else:
        atomic_write(target, text)
    print(f"identified {Path(fmu).name} (FMI {idn.fmi}.0, co-simulation): order {idn.order}, "
          f"{len(idn.mapping['u'])} u, {len(idn.mapping['f'])} f, {len(idn.mapping['d'])} d, "
          f"{len(idn.mapping['y'])} y; {idn.method}; {idn.summary()}" + (f"; wrote {target}" if target else ""),
          file=sys.stderr)
    for note in idn.notes:
        print(f"masfdi: note: {note}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------- campaign

def cmd_campaign(args) -> int:
    from masfdi.campaign.runner import parse_amplitudes, run_campaign
    from masfdi.campaign.stats import format_tables
    amplitudes = parse_amplitudes(_items(args.amplitudes, "--amplitudes"))
    design = _design_for(args) if args.design else None
    spec = design.spec if design is not None else _spec(args.spec)
    scenario = design.spec.scenario if design is not None else args.scenario
    if args.thresholds_from:
        from masfdi.jobs.workflow import thresholds_from_report
        thresholds = thresholds_from_report(args.thresholds_from, scenario, spec.ids)
    else:
        thresholds = None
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
                          engine=args.engine, backend=args.backend,
                          workers=args.workers, scheduler=args.scheduler,
                          thresholds=thresholds, thresholds_source=args.thresholds_from, design=design,
                          plots=not args.no_plots,
                          progress=progress, log=lambda msg: print(msg, file=sys.stderr))
    print(format_tables(result.summary))
    print(f"\nreport: {Path(args.out) / 'report.html'}")
    print(f"wrote {Path(args.out) / 'campaign.json'}{'' if args.no_plots else ', plots'} and report.html "
          f"in {time.monotonic() - started:.1f} s")
    return 0


# ---------------------------------------------------------------------------- main

class _Help(argparse.HelpFormatter):
    """Every option's help says its default, where it has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """Argument errors in one line, like every other input error (argparse prints the usage too)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"masfdi: error: {self.prog}: {message} (see {self.prog} --help)\n")


def _count(lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo} and {hi}, got {value}")
        return value
    return parse


def _formats(text: str) -> tuple[str, ...]:
    items = [f.strip().lower() for f in text.split(",")]
    chosen = tuple(dict.fromkeys(items))
    unknown = [f for f in chosen if f not in FORMATS]
    if unknown or not all(items):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(FORMATS)}, got {text!r}")
    return chosen


def _spec_arg(q):
    q.add_argument("spec", nargs="?", default=None,
                   help="network spec (TOML); default: the paper's example embedded in the package")


def _backend_arg(q):
    q.add_argument("--backend", choices=tuple(BACKENDS), default=DEFAULT_BACKEND,
                   help="FMU implementation (default: %(default)s): " + "; ".join(
                       f"{b.name}: {b.description}" + (f", {b.speed}" if b.speed else "") for b in BACKENDS.values()))


def _fmi_arg(q):
    versions = fmi_versions()
    q.add_argument("--fmi", type=int, choices=tuple(versions), default=2,
                   help="FMI version of the FMUs (3: co-simulation with array variables); " + "; ".join(
                       f"{v}: the {' or '.join(names)} backend" for v, names in versions.items()))


def _observers_arg(q):
    q.add_argument("--observers-only", action="store_true",
                   help="the observers only: each agent's y and u are the system's inputs, for your own plants")


def _scenario_arg(q, choices=SCENARIOS, default="actuator"):
    # --scenario defaults to None so that main() can tell a scenario given from the command's default
    q.add_argument("--scenario", choices=choices, default=None,
                   help=f"fault preset (default: {default})")
    q.set_defaults(scenario_default=default)


def _design_arguments(q):
    _spec_arg(q)
    _scenario_arg(q)
    q.add_argument("--json", action="store_true", help="print the design as JSON")
    q.add_argument("--save", help="design file to write (default: design_<spec name>_<scenario>.json)")
    q.set_defaults(func=cmd_design)


def _build_arguments(q):
    _spec_arg(q)
    _scenario_arg(q)
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--thresholds-from", metavar="REPORT",
                   help="bake in the thresholds calibrated in a report.json (without: the observers never alarm)")
    _backend_arg(q)
    _fmi_arg(q)
    _observers_arg(q)
    q.set_defaults(func=cmd_build)


def _run_arguments(q):
    _spec_arg(q)
    _scenario_arg(q, SCENARIOS + ("all",), "all")
    q.add_argument("--out", default="masfdi-out", help="output folder: <scenario>/ per scenario, report.json, "
                   "results.csv and status.json")
    q.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=5,
                   help="calibration seeds, and as many validation seeds")
    q.add_argument("--engine", choices=fmu_engines(), default="fmpy", help="co-simulation engine")
    _backend_arg(q)
    q.add_argument("--calibration-engine", choices=("fmus", "batch"), default="fmus",
                   help="the fault-free calibration and validation runs: through the FMUs (--engine), or the "
                        "batched engine (the same maxima to rounding; thousands of runs in seconds, as the "
                        "false-alarm targets' rules need)")
    q.add_argument("--no-plots", action="store_true", help="skip the figures")
    q.add_argument("--format", type=_formats, default=("png",), metavar="FORMATS",
                   help=f"figure formats, comma-separated, of {', '.join(FORMATS)} (default: png; report.html "
                        "embeds the PNG figures)")
    q.add_argument("--verbose", action="store_true", help="print the full summary: the threshold calibration, "
                   "the isolation ranges and why each channel unlike the expected signature differs (all of "
                   "which report.html has)")
    q.set_defaults(func=cmd_run)


def _ssp_arguments(q):
    _spec_arg(q)
    _scenario_arg(q)
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--out", required=True, help="the .ssp file to write")
    q.add_argument("--thresholds-from", metavar="REPORT", help="bind the thresholds calibrated in a report.json")
    q.add_argument("--no-thresholds", action="store_true",
                   help="export without thresholds (the observers never alarm)")
    q.add_argument("--interface", action="store_true",
                   help="give the system its own connectors (decisions, J, flags, the plants' disturbances), for "
                        "an importer that embeds the archive; Ecos 0.7.2 and libcosim 0.0.6 cannot read that form "
                        "(always on with --observers-only)")
    _backend_arg(q)
    _observers_arg(q)
    q.set_defaults(func=cmd_ssp)


def _fmu_arguments(q):
    q.add_argument("network", help="a network folder (masfdi build --thresholds-from REPORT) or an .ssp archive")
    q.add_argument("--out", required=True, help="the .fmu file to write")
    _observers_arg(q)
    q.add_argument("--no-thresholds", action="store_true",
                   help="pack a network without thresholds anyway (its observers never alarm)")
    q.set_defaults(func=cmd_fmu, scenario=None, scenario_default=None)


def _cosim_arguments(q):
    q.add_argument("source", help="a network folder (with network.json) or an .ssp archive")
    q.add_argument("--stop", type=float, help="stop time in s (default: the network's or archive's)")
    q.add_argument("--step", type=float, help="communication step in s (default: the network's or archive's)")
    q.add_argument("--set", action="append", metavar="INSTANCE.VAR=VALUE",
                   help="set a parameter before initialisation (repeatable), e.g. agent1_observer.J_th=0.05")
    q.add_argument("--record", metavar="VARS", help="comma-separated instance.variable outputs to record (default: all)")
    q.add_argument("--engine", choices=fmu_engines(), default="fmpy", help="co-simulation engine")
    q.add_argument("--out", required=True, help="output folder: results.csv, decisions.json, status.json")
    q.set_defaults(func=cmd_cosim, scenario=None, scenario_default=None)


def _augment_arguments(q):
    q.add_argument("system", help="the SSP archive of your system (plant FMUs, controllers, wiring)")
    q.add_argument("--config", help="the TOML naming the agents' plant components, the neighbour graph and the "
                   "faults (default: SYSTEM with the suffix .toml)")
    q.add_argument("--out", required=True, help="output folder: system.ssp, observers.fmu, report.json, report.html")
    q.add_argument("--injectors", action="store_true",
                   help="keep the fault-injection components in system.ssp (they carry the listed faults)")
    q.add_argument("--no-interface", action="store_true",
                   help="no system connectors in system.ssp (Ecos 0.7.2 refuses the connections to them)")
    q.add_argument("--seeds", type=int, default=3, help="fault-free calibration runs with the disturbance (default 3)")
    q.add_argument("--backend", choices=sorted(BACKENDS), default="pythonfmu", help="the observers' FMU backend")
    q.set_defaults(func=cmd_augment, scenario=None, scenario_default=None)


def _linearize_arguments(q):
    q.add_argument("source", help="the FMU (FMI 2.0 or 3.0 with model exchange), or a spec whose --agent names one "
                   "in its [agents.plant] table (its mapping and start values are used, and the operating point's inputs are "
                   "the agent's: u as given, f and d at 0)")
    q.add_argument("--agent", type=int, help="with a spec: the agent whose plant FMU to linearize")
    q.add_argument("--scenario", choices=SCENARIOS, default="as-given",
                   help="with a spec: the scenario whose fault mapping to use (default: as-given)")
    q.add_argument("--u", metavar="NAMES", help="FMU inputs of the control channels, comma-separated "
                   "(default: every real input)")
    q.add_argument("--f", metavar="NAMES", help="FMU inputs of the fault channels (default: none)")
    q.add_argument("--d", metavar="NAMES", help="FMU inputs of the disturbance channels (default: none)")
    q.add_argument("--y", metavar="NAMES", help="FMU outputs taken as y (default: every real output)")
    q.add_argument("--set", action="append", metavar="NAME=VALUE", help="a start value or parameter, set before "
                   "initialisation (repeatable; structural parameters of FMI 3.0 too), e.g. m=2 or 'A=[[-1, 0], [0, -2]]'")
    q.add_argument("--input", action="append", metavar="NAME=VALUE", help="an input's value at the operating point "
                   "(repeatable; default: its start value)")
    q.add_argument("--states", metavar="VALUES", help="the states at the operating point, comma-separated "
                   "(default: the FMU's after initialisation)")
    q.add_argument("--time", type=float, default=0.0, help="the time of the operating point in s")
    q.add_argument("--eps", type=float, default=1e-6, help="relative step of the finite differences")
    q.add_argument("--finite-differences", action="store_true",
                   help="finite differences even where the FMU provides directional derivatives")
    q.add_argument("--out", help="the TOML file to write (default: print it)")
    q.set_defaults(func=cmd_linearize, scenario_default="as-given")


def _identify_arguments(q):
    q.add_argument("source", help="the FMU (FMI 2.0 or 3.0 with co-simulation), or a spec whose --agent names one "
                   "in its [agents.plant] table (its mapping and start values are used, the operating point's inputs are "
                   "the agent's: u as given, f and d at 0, and the step is the spec's)")
    q.add_argument("--agent", type=int, help="with a spec: the agent whose plant FMU to identify")
    q.add_argument("--scenario", choices=SCENARIOS, default="as-given",
                   help="with a spec: the scenario whose fault mapping and start values to use (default: as-given)")
    q.add_argument("--u", metavar="NAMES", help="FMU inputs of the control channels, comma-separated "
                   "(default: every real input)")
    q.add_argument("--f", metavar="NAMES", help="FMU inputs of the fault channels (default: none)")
    q.add_argument("--d", metavar="NAMES", help="FMU inputs of the disturbance channels (default: none)")
    q.add_argument("--y", metavar="NAMES", help="FMU outputs taken as y (default: every real output)")
    q.add_argument("--set", action="append", metavar="NAME=VALUE", help="a start value or parameter, set before "
                   "initialisation (repeatable; structural parameters of FMI 3.0 too), e.g. m=2 or 'A=[[-1, 0], [0, -2]]'")
    q.add_argument("--input", action="append", metavar="NAME=VALUE", help="an input's value at the operating point "
                   "(repeatable; default: its start value)")
    q.add_argument("--step", type=float, default=None, help="the communication step in s (default: the spec's, "
                   "else 0.01): the model holds for inputs held over steps of this size")
    q.add_argument("--duration", type=float, default=10.0, help="seconds of each experiment (default: 10)")
    q.add_argument("--amplitude", action="append", metavar="A|NAME=A", help="the test signals' amplitude, for every "
                   "input or per FMU input (repeatable; default: 1)")
    q.add_argument("--order", type=int, default=None, help="the model order (default: from the singular values)")
    q.add_argument("--max-order", type=int, default=10, help="the largest order considered (default: 10)")
    q.add_argument("--hold", type=int, default=None, help="steps each value of the ±1 test sequence is held "
                   "(default: a 200th of the experiment, at least 1)")
    q.add_argument("--seed", type=int, default=0, help="seed of the ±1 test sequences (default: 0)")
    q.add_argument("--out", help="the TOML file to write (default: print it)")
    q.set_defaults(func=cmd_identify, scenario_default="as-given")


def _campaign_arguments(q):
    _spec_arg(q)
    _scenario_arg(q)
    q.add_argument("--seeds", type=_count(1, MAX_SEEDS), default=5, help="noise seeds per fault and amplitude, and "
                   "fault-free runs; also the calibration seeds (default: 5)")
    q.add_argument("--amplitudes", default="0.5,1,2", help="fault amplitude factors relative to the spec's "
                   "(default: 0.5,1,2)")
    q.add_argument("--engine", choices=tuple(ENGINES), default=None,
                   help="batch: many runs at once in process, the spec's matrices (the default for a spec without "
                        "plant FMUs); fmpy or libcosim: the FMUs (of --backend; fmpy is the default where agents run "
                        "on plant FMUs of the user's); numpy: the per-run in-process reference")
    _backend_arg(q)
    q.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786); "
                   "default: a local cluster of worker processes")
    q.add_argument("--workers", type=_count(1, 1024), default=None, help="local worker processes (default: $MASFDI_WORKERS, else one per core; "
                   "1: no Dask, a plain loop in this process)")
    q.add_argument("--design", help="use a saved design file instead of designing")
    q.add_argument("--thresholds-from", metavar="REPORT", help="take the thresholds of a report.json "
                   "instead of calibrating")
    q.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    q.add_argument("--out", required=True, help="output folder (a campaign restarted on it resumes)")
    q.set_defaults(func=cmd_campaign)


# The sub-commands in the order --help lists them: (name, help, the function that adds their arguments).
_SUBCOMMANDS = (
    ("design", "design the observer gains and print their certified norms", _design_arguments),
    ("build", "write one plant, stimulus and observer FMU per agent", _build_arguments),
    ("run", "calibrate thresholds, co-simulate the faults, detect and isolate them", _run_arguments),
    ("ssp", "export the network as an SSP 1.0 archive", _ssp_arguments),
    ("fmu", "pack a built network (or an SSP archive) into one FMI 2.0 co-simulation FMU "
            "whose inputs and outputs are the network's system interface", _fmu_arguments),
    ("cosim", "co-simulate a built network or an SSP archive as it is (no design, no calibration)", _cosim_arguments),
    ("conformance", "FMUs with reference results in the FMI Cross-Check layout, "
                    "and a check of an importer's result against them", _conformance_arguments),
    ("augment", "your system's SSP archive in, the same system with FDI out: observers designed, "
                "calibrated and wired in, faults run and isolated", _augment_arguments),
    ("linearize", "the agent's A, B, C, Bf, Bd, Df, Dd from a model-exchange FMU at an "
                  "operating point, as a spec's [[agents]] table", _linearize_arguments),
    ("identify", "the agent's A, B, C, Bf, Bd, Df, Dd from experiments on a co-simulation FMU (subspace "
                 "identification), as a spec's [[agents]] table", _identify_arguments),
    ("campaign", "statistics over many runs: false alarms, missed detections, delays, "
                 "isolation confusion (on Dask)", _campaign_arguments),
)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="masfdi", description="H2/H- distributed fault detection and isolation "
                                "for heterogeneous multi-agent systems, as FMI 2.0 co-simulation components. "
                                "Without a SPEC, every command uses the paper's example.")
    p.add_argument("--version", action="version", version=f"masfdi {__version__}")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, help_text, add_arguments in _SUBCOMMANDS:
        add_arguments(sub.add_parser(name, help=help_text))
    return p


def _empty_argument(argv: list[str]) -> str | None:
    """The first option (or argument) given an empty value: no masfdi option means anything by one, and a
    path made of it would be the current folder, or an input silently left out."""
    for k, token in enumerate(argv):
        if token.startswith("--") and token.endswith("=") and "=" not in token[:-1]:
            return token[:-1]
        if not token.strip():
            before = argv[k - 1] if k else ""
            return before if before.startswith("-") and "=" not in before else "an argument"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    empty = _empty_argument(sys.argv[1:] if argv is None else argv)
    if empty:
        parser.exit(2, f"masfdi: error: {empty}: is empty; give a value or leave it out\n")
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
    except KeyboardInterrupt as exc:   # one exit code per signal, whichever part of the work it stopped
        signum = signal_of(exc)
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"masfdi: {what} ({signal_name(signum)}){': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return 128 + signum


def _terminate(signum, frame):
    raise interruption(signum)


def console_main() -> None:
    """Entry point of the ``masfdi`` command: ``main``, then a hard exit.

    pythonfmu 0.7's prebuilt export library tears its Python state down twice at
    exit, which can abort the process with a corrupted heap after the work is
    done (PythonFMU#228). masfdi's FMUs carry a rebuilt library without that bug
    (masfdi.build_fmus.export_library), but FMUs built where it could not be
    compiled still have it; so a process that has loaded FMUs leaves through
    os._exit once everything is flushed, and the exit code is the command's.
    SIGTERM and SIGHUP stop the command like Ctrl-C (:class:`Terminated`).
    """
    import os
    import signal
    for signum in STOP_SIGNALS:   # SIGINT is Python's KeyboardInterrupt already; an ignored one (nohup) stays so
        if signum != signal.SIGINT and signal.getsignal(signum) is not signal.SIG_IGN:
            signal.signal(signum, _terminate)
    try:
        code = main()
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # e.g. `masfdi build ... | head`: the reader has gone, nothing to say
        code = 0
    os._exit(code)


if __name__ == "__main__":
    console_main()
