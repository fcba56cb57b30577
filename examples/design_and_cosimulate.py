"""Design the paper's network for actuator faults and co-simulate it once, with ``import masfdi`` alone.

    python examples/design_and_cosimulate.py [--stop SECONDS] [--seed N]

It loads the embedded paper spec, applies the actuator scenario, designs every agent's
observer gain and prints each agent's certified H2 norm and H- index. Then it runs the
network once in process (the numpy engine: no FMUs to build) and prints, for each fault
that starts before the stop time, which agents each observer names while the fault is on.
The default 45 s cover the first two faults: f1 (agent 1, [10, 20) s) and f4 (agent 4,
[30, 40) s).
"""
import argparse

import masfdi

# J_th of each agent's observer in the actuator scenario, as `masfdi run` calibrates them (README).
THRESHOLDS = {1: 0.0221, 2: 0.0200, 3: 0.0223, 4: 0.0104}


def named_during(results, agent: int, start: float, stop: float) -> list[int]:
    """The agents the observer of ``agent`` names (its nonzero decisions) in the steps of [start, stop)."""
    during = (results.time >= start) & (results.time < stop)
    decisions = results.signals[f"agent{agent}_observer.decision"][during]
    return sorted({int(d) for d in decisions} - {0})


def main(stop_time: float, seed: int) -> None:
    spec = masfdi.load_spec(None).for_scenario("actuator")
    design = masfdi.design_network(spec)
    print(f"scenario {spec.scenario}: certified gains")
    for entry in masfdi.design_summary(design)["agents"]:
        print(f"  agent {entry['agent']}: H2 norm {entry['h2_norm']:.4f}, H- index {entry['hminus_index']:.4f}")

    parameters = masfdi.run_parameters(design, seed=seed, thresholds=THRESHOLDS)
    results = masfdi.cosimulate("numpy", design=design, parameters=parameters, stop_time=stop_time)
    print(f"one run, noise seed {seed}, {results.time[-1]:g} s:")
    for fault in spec.faults:
        if fault.start >= stop_time:
            continue   # the run ends before this fault begins
        stop = min(fault.stop, stop_time)
        print(f"  f{fault.agent} on [{fault.start:g}, {stop:g}) s:")
        for agent in spec.ids:
            named = named_during(results, agent, fault.start, stop)
            print(f"    agent {agent}'s observer names {', '.join(f'agent {n}' for n in named) or 'nobody'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stop", type=float, default=45.0, help="stop time of the run in s (default: 45)")
    parser.add_argument("--seed", type=int, default=1, help="noise seed of the run (default: 1)")
    args = parser.parse_args()
    main(args.stop, args.seed)
