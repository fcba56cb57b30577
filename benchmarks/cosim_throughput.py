"""Wall time of the paper co-simulation through the FMUs against in-process numpy.

    python benchmarks/cosim_throughput.py [--scenario actuator] [--repeat 3] [--stop 80]

Rows (all the same network, the same exact discretisation, the same step and
seed, thresholds set, every output recorded each step):

* numpy floor: the per-step arithmetic of every plant and observer in one
  Python loop, nothing recorded; what any Python implementation has to pay;
* numpy reference: ``masfdi.engines.reference.simulate``, which also records every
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

from masfdi.design.synthesis import design_network
from masfdi.runtime import BandLimitedNoise, WindowedRMS, steps_per, zoh
from masfdi.engines.reference import simulate
from masfdi.model.spec import default_spec
from masfdi.network import run_parameters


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


def fmi_call_breakdown(network_dir: Path, params: dict, stop: float, repeat: int) -> list[tuple[str, float]]:
    """The FMI calls of a co-simulation step alone, made through fmpy's FMU2Slave on instances set up as
    the master sets them up: every fmi2DoStep of a step, then the exchange (one fmi2GetReal of all Real
    outputs and one fmi2SetReal of all connected Real inputs per FMU), each timed over all steps with
    nothing else in the loop. What the master's own loop adds on top is the difference to its row."""
    import ctypes
    import json

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    network = json.loads((network_dir / "network.json").read_text())
    h = float(network["step"])
    steps = int(round(stop / h))
    connected = {tuple(c["to"]) for c in network["connections"]}
    with tempfile.TemporaryDirectory(prefix="masfdi_bench_inst_") as work:
        instances = []
        for comp in network["components"]:
            fmu = network_dir / comp["fmu"]
            md = read_model_description(str(fmu))
            slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), unzipdir=str(Path(work) / comp["name"])),
                              modelIdentifier=md.coSimulation.modelIdentifier, instanceName=comp["name"])
            slave.instantiate()
            by_name = {v.name: v for v in md.modelVariables}
            for var, value in {**network.get("parameters", {}).get(comp["name"], {}),
                               **params.get(comp["name"], {})}.items():
                v = by_name[var]
                {"Real": slave.setReal, "Integer": slave.setInteger,
                 "Boolean": slave.setBoolean}[v.type]([v.valueReference], [value])
            slave.setupExperiment(startTime=0.0, stopTime=10 * stop * repeat)
            slave.enterInitializationMode()
            slave.exitInitializationMode()
            outs = np.array([v.valueReference for v in md.modelVariables if v.causality == "output"
                             and v.type == "Real"], dtype=np.uint32)
            ins = np.array([v.valueReference for v in md.modelVariables if v.causality == "input"
                            and v.type == "Real" and (comp["name"], v.name) in connected], dtype=np.uint32)
            instances.append((slave, outs, np.zeros(outs.size), ins, np.zeros(ins.size)))
        clock = {"k": 0}

        def do_steps():  # continues the instances' clocks across repeats
            for _ in range(steps):
                t = clock["k"] * h
                for slave, *_ in instances:
                    slave.fmi2DoStep(slave.component, t, h, 1)
                clock["k"] += 1

        def exchanges():
            for _ in range(steps):
                for slave, outs, out_buf, ins, in_buf in instances:
                    slave.fmi2GetReal(slave.component, outs.ctypes.data_as(ctypes.POINTER(ctypes.c_uint)), outs.size,
                                      out_buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
                    slave.fmi2SetReal(slave.component, ins.ctypes.data_as(ctypes.POINTER(ctypes.c_uint)), ins.size,
                                      in_buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))

        rows = [("fmi2DoStep calls only", best_of(repeat, do_steps)),
                ("exchange only (one fmi2GetReal and one fmi2SetReal per FMU)", best_of(repeat, exchanges))]
        for slave, *_ in instances:
            slave.fmi2FreeInstance(slave.component)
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
        rows.append(("numpy reference (masfdi.engines.reference)",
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
        breakdown = fmi_call_breakdown(native_dir, params, args.stop, args.repeat)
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
    print("\nwhere the fmpy master's time goes with native FMUs (the same FMI calls through fmpy, nothing else):\n")
    print("| part | wall time [s] | per step [us] | ratio to floor |")
    print("|---|---:|---:|---:|")
    for name, t in breakdown:
        print(f"| {name} | {t:.2f} | {1e6 * t / steps:.0f} | {t / floor:.2f} |")


if __name__ == "__main__":
    main()
