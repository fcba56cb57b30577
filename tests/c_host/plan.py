"""network.json -> the plain-text plan that host.c reads (so the C host needs no JSON or XML parser)."""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

from fmpy import read_model_description

_TYPE = {"Real": "R", "Integer": "I", "Boolean": "B"}


def _value(type_code: str, value) -> str:
    if type_code == "R":
        return repr(float(value))
    return str(int(value))  # Booleans as 0/1


def write_plan(network_dir: Path, unzip_root: Path, plan: Path, *, stop_time: float,
               parameters: dict[str, dict] | None = None, record: tuple[str, ...] = ("J",)) -> list[str]:
    """Unzip every FMU of ``network_dir`` under ``unzip_root`` and write ``plan``.

    Parameters are network.json's, updated by ``parameters`` (as orchestrator.master.run_network merges
    them). Records every Real output whose name starts with one of ``record`` followed by ``[``, of
    observers only. Returns the recorded column names (``instance.variable``), in CSV order.
    """
    network = json.loads((network_dir / "network.json").read_text(encoding="utf-8"))
    params = {name: dict(values) for name, values in network.get("parameters", {}).items()}
    for name, values in (parameters or {}).items():
        params.setdefault(name, {}).update(values)
    lines = [f"step {network['step']!r}", f"stop {float(stop_time)!r}"]
    index, variables, records = {}, {}, []
    for k, comp in enumerate(network["components"]):
        fmu = network_dir / comp["fmu"]
        md = read_model_description(str(fmu))
        target = unzip_root / comp["name"]
        with zipfile.ZipFile(fmu) as zf:
            zf.extractall(target)
        index[comp["name"]] = k
        variables[comp["name"]] = {v.name: v for v in md.modelVariables}
        lines.append(f"fmu {comp['name']} {md.guid} {md.coSimulation.modelIdentifier} {target.resolve()}")
    for name, values in params.items():
        for var, value in values.items():
            v = variables[name][var]
            code = _TYPE[v.type]
            lines.append(f"set {index[name]} {code} {v.valueReference} {_value(code, value)}")
    for c in network["connections"]:
        (src, out), (dst, inp) = c["from"], c["to"]
        vs, vd = variables[src][out], variables[dst][inp]
        lines.append(f"connect {index[src]} {_TYPE[vs.type]} {vs.valueReference} -> {index[dst]} {vd.valueReference}")
    for comp in network["components"]:
        if comp["role"] != "observer":
            continue
        for v in variables[comp["name"]].values():
            if v.causality == "output" and v.type == "Real" and v.name.split("[")[0] in record and "[" in v.name:
                column = f"{comp['name']}.{v.name}"
                lines.append(f"record {index[comp['name']]} {v.valueReference} {column}")
                records.append(column)
    plan.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return records
