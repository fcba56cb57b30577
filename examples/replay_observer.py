"""Drive one observer FMU with fmpy.simulate_fmu from measurements recorded in a CSV file.

    python examples/replay_observer.py RESULTS.csv FMU_DIR [AGENT] [J_TH]

RESULTS.csv is a results file of one scenario of `masfdi run` and FMU_DIR the
folder with its FMUs (e.g. masfdi-out/actuator/results.csv and
masfdi-out/actuator/fmus); the combined masfdi-out/results.csv (with a
`scenario` column) is refused, since its rows of both scenarios would be read
as one run. Without J_TH the FMU's own threshold is used. The observer of AGENT (default 4) gets, at every
communication point, what it would get in a real deployment: the outputs y of
itself and its neighbours, their control inputs u, and its neighbours' flags.
It prints the largest evaluation J and the decisions it reached.
"""
import argparse
import json
from pathlib import Path

import numpy as np
from fmpy import read_model_description, simulate_fmu


def replay(results_csv, fmu_dir, agent=4, threshold=None):
    with open(results_csv, encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
    if header[0] != "time":
        raise SystemExit(f"{results_csv}: the first column is {header[0]!r}, not 'time': give the results.csv of "
                         "one scenario (e.g. masfdi-out/actuator/results.csv), not the combined one")
    fmu = Path(fmu_dir) / f"agent{agent}_observer.fmu"
    network = json.loads((Path(fmu_dir) / "network.json").read_text())
    # Where each observer input comes from in the network (plain output-to-input connections).
    sources = {c["to"][1]: f"{c['from'][0]}.{c['from'][1]}" for c in network["connections"]
               if c["to"][0] == f"agent{agent}_observer"}
    table = np.genfromtxt(results_csv, delimiter=",", names=True, deletechars="", dtype=float)
    inputs = [v.name for v in read_model_description(str(fmu)).modelVariables if v.causality == "input"]
    signals = np.zeros(len(table), dtype=[("time", float)] + [(name, float) for name in inputs])
    signals["time"] = table["time"]
    for name in inputs:
        signals[name] = table[sources[name]]
    start = {} if threshold is None else {"J_th": threshold}
    h = float(table["time"][1] - table["time"][0])
    return simulate_fmu(str(fmu), start_time=0.0, stop_time=float(table["time"][-1]), step_size=h,
                        output_interval=h, input=signals, start_values=start,
                        output=[v.name for v in read_model_description(str(fmu)).modelVariables
                                if v.causality == "output"])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results_csv", help="results.csv of one scenario of masfdi run")
    parser.add_argument("fmu_dir", help="the folder of its FMUs and network.json")
    parser.add_argument("agent", nargs="?", type=int, default=4, help="the observer to replay (default: 4)")
    parser.add_argument("threshold", nargs="?", type=float, default=None,
                        help="J_th for the observer (default: the FMU's own)")
    args = parser.parse_args()
    agent = args.agent
    out = replay(args.results_csv, args.fmu_dir, agent, args.threshold)
    J = np.column_stack([out[n] for n in out.dtype.names if n.startswith("J[")])
    print(f"agent {agent}: max J = {J.max():.4g}; decisions reached: "
          f"{sorted(set(int(d) for d in out['decision']) - {0}) or 'none'}")
