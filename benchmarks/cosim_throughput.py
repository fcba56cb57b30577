"""Wall time of the paper co-simulation through the FMUs against in-process numpy.

    python benchmarks/cosim_throughput.py [--scenario actuator] [--repeat 3] [--stop 80]

Rows (all the same network, the same exact discretisation, the same step and
seed, thresholds set, every output recorded each step):

* numpy floor: the per-step arithmetic of every plant and observer in one
  Python loop, nothing recorded; what any Python implementation has to pay;
* numpy reference: ``masfdi.simulate.simulate``, which also records every
  signal and makes the isolation decisions;
* fmpy master: the FMUs through ``masfdi.orchestrator.master.run_network``;
* libcosim: the same FMUs through libcosim (if libcosimpy is installed);
* the same two with the native FMUs (``build_network(..., backend="native")``, generated C), and a
  breakdown of the master's time with native FMUs: the same loop of ctypes calls with nothing else
  (``fmi2DoStep`` only, and the gets/sets only), to show where the time goes.

Ratios are against the floor, all measured in this one run (the machines are
noisy); the best of ``--repeat`` runs is reported.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from masfdi.design import design_network
from masfdi.runtime import BandLimitedNoise, WindowedRMS, steps_per, zoh
from masfdi.simulate import simulate
from masfdi.spec import default_spec
from masfdi.workflow import run_parameters


def numpy_floor(design, stop: float, seed: int) -> None:
    spec = design.spec
    h = spec.simulation.step
    per_sample = steps_per(spec.disturbance.correlation_time, h, "correlation time")
    window = steps_per(spec.evaluation.window, h, "window")
    plants, observers = [], []
    for a in spec.agents:
        Phi, Gam = zoh(a.A, np.hstack([a.B, a.Bf, a.Bd]), h)
        plants.append((a, Phi, Gam, BandLimitedNoise(spec.disturbance.power, spec.disturbance.correlation_time,
                                                     seed, a.id, a.nd)))
    for ad in design.agents:
        m = ad.model
        Phi, Gam = zoh(m.A - ad.L @ m.C, np.hstack([m.Bu, ad.L]), h)
        observers.append((m, Phi, Gam, WindowedRMS(window, m.nz)))
    index = {a.id: k for k, a in enumerate(spec.agents)}
    x = [a.x0.copy() for a in spec.agents]
    y = [a.C @ a.x0 for a in spec.agents]
    xhat = [np.zeros(m.n) for m, *_ in observers]
    zero_f = [np.zeros(a.nf) for a in spec.agents]
    for k in range(int(round(stop / h))):
        y_next = []
        for p, (a, Phi, Gam, noise) in enumerate(plants):
            d = noise.sample(k // per_sample)
            x[p] = Phi @ x[p] + Gam @ np.concatenate([a.u, zero_f[p], d])
            y_next.append(a.C @ x[p] + a.Dd @ d)
        for o, (m, Phi, Gam, rms) in enumerate(observers):
            z = np.concatenate([y[index[m.agent]] - y[index[j]] for j in m.neighbors])
            rms.push(z - m.C @ xhat[o])
            u = np.concatenate([spec.agents[index[j]].u for j in m.members])
            xhat[o] = Phi @ xhat[o] + Gam @ np.concatenate([u, z])
        y = y_next


def master_breakdown(network_dir: Path, params: dict, stop: float, repeat: int) -> list[tuple[str, float]]:
    """The master's per-step FMI calls alone, on initialised and wired instances of masfdi.orchestrator.master:
    every fmi2DoStep of a step, then the exchange (every output read, every input written), each
    timed over all steps with nothing else in the loop."""
    import json

    from fmpy import extract, read_model_description

    import masfdi.orchestrator.master as master
    network = json.loads((network_dir / "network.json").read_text())
    h = float(network["step"])
    steps = int(round(stop / h))
    with tempfile.TemporaryDirectory(prefix="masfdi_bench_inst_") as work:
        instances = []
        for comp in network["components"]:
            fmu = network_dir / comp["fmu"]
            inst = master._Instance(comp["name"], extract(str(fmu), unzipdir=str(Path(work) / fmu.stem)),
                                    read_model_description(str(fmu)))
            inst.fmu.instantiate(callbacks=inst.callbacks, loggingOn=True)
            instances.append(inst)
        out = np.zeros(sum(len(i.outputs) for i in instances))
        offset, column = 0, {}
        for inst in instances:
            for k, v in enumerate(inst.outputs):
                column[(inst.name, v.name)] = offset + k
            offset = inst.bind(out, offset)
        by_name = {i.name: i for i in instances}
        wiring = {i.name: ([], []) for i in instances}
        for c in network["connections"]:
            (src, o), (dst, i) = c["from"], c["to"]
            wiring[dst][0].append(by_name[dst].inputs[i])
            wiring[dst][1].append(column[(src, o)])
        for inst in instances:
            inst.wire(*wiring[inst.name])
            for var, value in {**network.get("parameters", {}).get(inst.name, {}),
                               **params.get(inst.name, {})}.items():
                inst.set_parameter(var, value)
            inst.fmu.setupExperiment(startTime=0.0, stopTime=10 * stop * repeat)
            inst.fmu.enterInitializationMode()
            inst.fmu.exitInitializationMode()
        clock = {"k": 0}

        def do_steps():  # continues the instances' clocks across repeats
            for _ in range(steps):
                t = clock["k"] * h
                for inst in instances:
                    inst.do_step(inst.c, t, h, 1)
                clock["k"] += 1

        def exchanges():
            for _ in range(steps):
                for inst in instances:
                    inst.read(out)
                for inst in instances:
                    inst.write(out)

        rows = [("fmi2DoStep calls only", best_of(repeat, do_steps)),
                ("exchange only (fmi2Get*/fmi2Set* calls and np.take)", best_of(repeat, exchanges))]
        for inst in instances:
            inst.fmu.fmi2FreeInstance(inst.fmu.component)
    return rows


def paired_ratios(repeat: int, fn, floor_fn) -> list[float]:
    """time(fn) / time(floor_fn) of back-to-back runs, ``repeat`` pairs, sorted: on a shared machine the load
    changes between the rows of the table, far less within one pair."""
    ratios = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        floor_fn()
        t1 = time.perf_counter()
        fn()
        ratios.append((time.perf_counter() - t1) / (t1 - t0))
    return sorted(ratios)


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="actuator", choices=("actuator", "sensor"))
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--stop", type=float, default=80.0)
    args = p.parse_args(argv)

    from masfdi.build_fmus.builder import build_network
    from masfdi.orchestrator.master import run_network

    design = design_network(default_spec().for_scenario(args.scenario))
    seed = design.spec.simulation.seed
    thresholds = {i: 0.1 for i in design.spec.ids}
    params = run_parameters(design, seed=seed, thresholds=thresholds)
    steps = int(round(args.stop / design.spec.simulation.step))
    rows = []
    with tempfile.TemporaryDirectory(prefix="masfdi_bench_") as tmp:
        network_dir = build_network(design, Path(tmp) / "fmus")
        rows.append(("numpy floor (arithmetic only)", best_of(args.repeat, lambda: numpy_floor(design, args.stop, seed))))
        rows.append(("numpy reference (masfdi.simulate)",
                     best_of(args.repeat, lambda: simulate(design, thresholds=thresholds, seed=seed,
                                                            stop_time=args.stop))))
        rows.append(("FMUs, fmpy master (Jacobi)",
                     best_of(args.repeat, lambda: run_network(network_dir, stop_time=args.stop, parameters=params))))
        native_dir = build_network(design, Path(tmp) / "native", backend="native")
        rows.append(("native FMUs, fmpy master (Jacobi)",
                     best_of(args.repeat, lambda: run_network(native_dir, stop_time=args.stop, parameters=params))))
        # One FMU holding the network (masfdi fmu), run by fmpy's own simulate_fmu: its runtime's Jacobi step
        # in C instead of the master's Python loop. The same parameters are bound inside it.
        from fmpy import read_model_description, simulate_fmu

        from masfdi.build_fmus.container import export_fmu
        for label, source in (("FMUs", network_dir), ("native FMUs", native_dir)):
            one = export_fmu(source, Path(tmp) / f"one_{source.name}.fmu", parameters=params)
            outputs = [v.name for v in read_model_description(str(one)).modelVariables if v.causality == "output"]
            rows.append((f"{label}, one FMU (masfdi fmu) in fmpy simulate_fmu",
                         best_of(args.repeat, lambda: simulate_fmu(
                             str(one), step_size=design.spec.simulation.step,
                             output_interval=design.spec.simulation.step, stop_time=args.stop, output=outputs))))
        try:
            breakdown = master_breakdown(native_dir, params, args.stop, args.repeat)
        except (TypeError, AttributeError) as exc:  # it builds master internals by hand
            breakdown, broken = [], f"{type(exc).__name__}: {exc}"
        paired = paired_ratios(max(args.repeat, 5),
                               lambda: run_network(native_dir, stop_time=args.stop, parameters=params),
                               lambda: numpy_floor(design, args.stop, seed))
        try:
            from masfdi.orchestrator.libcosim_engine import run_network_libcosim
            rows.append(("FMUs, libcosim (Jacobi)",
                         best_of(args.repeat, lambda: run_network_libcosim(network_dir, stop_time=args.stop,
                                                                           parameters=params))))
            rows.append(("native FMUs, libcosim (Jacobi)",
                         best_of(args.repeat, lambda: run_network_libcosim(native_dir, stop_time=args.stop,
                                                                           parameters=params))))
        except ImportError:
            pass
    floor = rows[0][1]
    n_fmus = 3 * len(design.agents)
    print(f"paper network, {args.scenario} scenario: {len(design.agents)} agents, {n_fmus} FMUs, "
          f"{steps} steps of {design.spec.simulation.step:g} s, best of {args.repeat}\n")
    print("| engine | wall time [s] | per step [us] | ratio to floor |")
    print("|---|---:|---:|---:|")
    for name, t in rows:
        print(f"| {name} | {t:.2f} | {1e6 * t / steps:.0f} | {t / floor:.2f} |")
    print(f"\nnative FMUs, fmpy master / numpy floor, {len(paired)} back-to-back pairs: median "
          f"{paired[len(paired) // 2]:.2f}, range {paired[0]:.2f}-{paired[-1]:.2f}")
    if not breakdown:
        print(f"\n(the breakdown of the master's time failed: {broken})")
        return
    print("\nwhere the fmpy master's time goes with native FMUs (the same ctypes calls, nothing else):\n")
    print("| part | wall time [s] | per step [us] | ratio to floor |")
    print("|---|---:|---:|---:|")
    for name, t in breakdown:
        print(f"| {name} | {t:.2f} | {1e6 * t / steps:.0f} | {t / floor:.2f} |")


if __name__ == "__main__":
    main()
