"""A user's system built only from third-party FMUs, as an SSP archive written by hand (not by masfdi):
the paper network's four plants as Modelica Reference StateSpace FMUs, each in a loop with a controller
that is a StateSpace FMU too (no state, y = D u: u_i = -K_i y_i + a constant reference).

Each plant: m = 2 inputs (u[1] the control input, u[2] unused with a zero B column, so that m = r and the
FMU's input indexing defect stays out: tests/reference_fmus/README.md), n = the agent's states, r = 2
outputs, D = 0. Each controller: m = 3 inputs (the plant's y[1], y[2] and u[3], left unconnected at the
FMU's own start value 3, the reference), n = 1 (A = -1, B = C = 0), r = 1, D = [-k1, -k2, ref/3].
Array parameters are bound element by element (``A[1,2]``), as SSP 1.0 has no arrays."""
from __future__ import annotations

import zipfile
from pathlib import Path

PAPER_PLANTS = {
    1: {"A": [[-5.0, 0.05], [0.0, -13.0]], "B": [[1.0], [0.0]], "C": [[3.0, 0.0], [0.01, 0.1]], "u": 0.1},
    2: {"A": [[-2.0, 0.0], [0.0, -10.0]], "B": [[1.0], [0.1]], "C": [[1.0, 0.0], [0.0, 0.1]], "u": 0.5},
    3: {"A": [[-1.0, 0.0, 0.05, 0.0], [0.0, -3.6, 0.0, 0.1], [0.0, 0.0, -2.0, 0.1], [-2.0, -10.0, -13.0, -9.0]],
        "B": [[1.0], [0.0], [1.0], [0.0]], "C": [[0.7, 0.5, 0.0, 0.0], [0.5, 0.1, 0.0, 0.1]], "u": 1.0},
    4: {"A": [[-1.0, 0.0, 0.05], [0.0, -3.6, 0.0], [-2.0, -10.0, -13.0]], "B": [[1.0], [0.0], [1.0]],
        "C": [[0.7, 0.5, 0.1], [0.5, 0.1, 0.1]], "u": -1.0},
}
GAINS = (0.3, 0.2)
HEAD = ('<?xml version="1.0" encoding="UTF-8"?>\n<ssd:SystemStructureDescription '
        'xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
        'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
        'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
        'xmlns:osp="http://opensimulationplatform.com/SSP/OSPAnnotations" name="plants" version="1.0" '
        'generationTool="a user\'s tool">\n')


def _matrix(name: str, rows) -> list[tuple[str, str, object]]:
    return [(f"{name}[{i + 1},{j + 1}]", "Real", v) for i, row in enumerate(rows) for j, v in enumerate(row)]


def plant_bindings(i: int) -> list[tuple[str, str, object]]:
    p = PAPER_PLANTS[i]
    n = len(p["A"])
    B = [[row[0], 0.0] for row in p["B"]]
    return ([("m", "Integer", 2), ("n", "Integer", n), ("r", "Integer", 2)] + _matrix("A", p["A"]) + _matrix("B", B)
            + _matrix("C", p["C"]) + _matrix("D", [[0.0, 0.0], [0.0, 0.0]]) + [(f"x0[{k + 1}]", "Real", 0.0) for k in range(n)])


def controller_bindings(i: int) -> list[tuple[str, str, object]]:
    ref = PAPER_PLANTS[i]["u"]
    return ([("m", "Integer", 3), ("n", "Integer", 1), ("r", "Integer", 1), ("A[1,1]", "Real", -1.0)]
            + _matrix("B", [[0.0, 0.0, 0.0]]) + [("C[1,1]", "Real", 0.0)]
            + _matrix("D", [[-GAINS[0], -GAINS[1], ref / 3.0]]) + [("x0[1]", "Real", 0.0)])


def _component(name: str, connectors, bindings) -> str:
    out = [f'      <ssd:Component name="{name}" type="application/x-fmu-sharedlibrary" source="resources/StateSpace.fmu">',
           "        <ssd:Connectors>"]
    out += [f'          <ssd:Connector name="{c}" kind="{k}"><ssc:Real/></ssd:Connector>' for c, k in connectors]
    out += ["        </ssd:Connectors>", "        <ssd:ParameterBindings>",
            '          <ssd:ParameterBinding type="application/x-ssp-parameter-set">',
            '            <ssd:ParameterValues><ssv:ParameterSet version="1.0" name="user"><ssv:Parameters>']
    out += [f'              <ssv:Parameter name="{n}"><ssv:{t} value="{v!r}"/></ssv:Parameter>' for n, t, v in bindings]
    out += ["            </ssv:Parameters></ssv:ParameterSet></ssd:ParameterValues>",
            "          </ssd:ParameterBinding>", "        </ssd:ParameterBindings>", "      </ssd:Component>"]
    return "\n".join(out)


def system_ssd(agents=(1, 2, 3, 4), stop: float = 15.0, step: float = 0.01) -> str:
    parts = [HEAD, '  <ssd:System name="plants">\n    <ssd:Elements>']
    for i in agents:
        parts.append(_component(f"plant{i}", [("u[1]", "input"), ("y[1]", "output"), ("y[2]", "output")], plant_bindings(i)))
        parts.append(_component(f"controller{i}", [("u[1]", "input"), ("u[2]", "input"), ("y[1]", "output")],
                                controller_bindings(i)))
    parts.append("    </ssd:Elements>\n    <ssd:Connections>")
    for i in agents:
        parts.append(f'      <ssd:Connection startElement="controller{i}" startConnector="y[1]" endElement="plant{i}" endConnector="u[1]"/>')
        for k in (1, 2):
            parts.append(f'      <ssd:Connection startElement="plant{i}" startConnector="y[{k}]" '
                         f'endElement="controller{i}" endConnector="u[{k}]"/>')
    parts.append("    </ssd:Connections>\n  </ssd:System>")
    parts.append(_experiment(stop, step))
    return "\n".join(parts)


def _experiment(stop: float, step: float) -> str:
    """The archive's default experiment (its fixed step as libcosim and Ecos read it) and its end."""
    return (f'  <ssd:DefaultExperiment startTime="0.0" stopTime="{stop!r}"><ssd:Annotations>'
            '<ssc:Annotation type="com.opensimulationplatform"><osp:Algorithm>'
            f'<osp:FixedStepAlgorithm baseStepSize="{step!r}"/></osp:Algorithm></ssc:Annotation>'
            "</ssd:Annotations></ssd:DefaultExperiment>\n</ssd:SystemStructureDescription>\n")


def write_system(statespace_fmu: Path, out: Path, **kw) -> Path:
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("SystemStructure.ssd", system_ssd(**kw))
        zf.write(statespace_fmu, "resources/StateSpace.fmu")
    return out


AUGMENT_TOML = """\
# which components are the agents' plants, and the neighbour graph (the paper's)
[design]
isolation = "structured"

[evaluation]
window = 0.5
t_skip = 2.0
tail = 0.5
confirm_time = 0.1

[[agents]]
id = 1
component = "plant1"
neighbors = [2, 3, 4]

[[agents]]
id = 2
component = "plant2"
neighbors = [1, 3]

[[agents]]
id = 3
component = "plant3"
neighbors = [1, 2]

[[agents]]
id = 4
component = "plant4"
neighbors = [1]

[[faults]]
agent = 1
amplitude = -0.5
start = 3.0
stop = 6.0

[[faults]]
agent = 4
amplitude = 0.5
start = 7.0
stop = 10.0

[[faults]]
agent = 3
amplitude = 0.5
start = 11.0
stop = 14.0
"""


def augment_toml(faults: int = 3, extra: str = "") -> str:
    """AUGMENT_TOML with its first ``faults`` faults only, and ``extra`` (more [[faults]] tables) after them."""
    head, *blocks = AUGMENT_TOML.split("\n[[faults]]")
    return head + "".join("\n[[faults]]" + b for b in blocks[:faults]) + extra

# ---------------------------------------------------------------------------- an FMI 2.0 system
# The same loops from the SatPlant test plant (tests/plant_models/SatPlant: FMI 2.0, scalar variables, written
# on the Reference FMUs' framework; not made by masfdi's builder), for the engines that take FMI 2.0 only.
# Plant: the agent's A, B, C in the top-left of SatPlant's 4 states (its states' start values are not bound:
# masfdi's SSP export, which the libcosim engine runs, binds parameters and inputs only). Controller:
# a SatPlant with B = C = 0 whose y[1] = Dd[1] d = -k y_i[1] (its d input is the plant's y[1]).
FEEDBACK = 0.3


def satplant_bindings(i: int) -> list[tuple[str, str, object]]:
    p = PAPER_PLANTS[i]
    n = len(p["A"])
    A = [[p["A"][r][c] if r < n and c < n else (-1.0 if r == c else 0.0) for c in range(4)] for r in range(4)]
    return (_matrix("A", A) + [(f"B[{r + 1}]", "Real", p["B"][r][0] if r < n else 0.0) for r in range(4)]
            + _matrix("C", [[row[c] if c < n else 0.0 for c in range(4)] for row in p["C"]]))


def satcontroller_bindings(i: int) -> list[tuple[str, str, object]]:
    return [("Dd[1]", "Real", -FEEDBACK), ("Dd[2]", "Real", 0.0)]


def _sat_component(name: str, connectors, bindings) -> str:
    return _component(name, connectors, bindings).replace("resources/StateSpace.fmu", "resources/SatPlant.fmu")


def fmi2_system_ssd(agents=(1, 2, 3, 4), stop: float = 15.0, step: float = 0.01) -> str:
    parts = [HEAD, '  <ssd:System name="plants">\n    <ssd:Elements>']
    for i in agents:
        parts.append(_sat_component(f"plant{i}", [("u", "input"), ("y[1]", "output"), ("y[2]", "output")],
                                    satplant_bindings(i)))
        parts.append(_sat_component(f"controller{i}", [("d", "input"), ("y[1]", "output")], satcontroller_bindings(i)))
    parts.append("    </ssd:Elements>\n    <ssd:Connections>")
    for i in agents:
        parts.append(f'      <ssd:Connection startElement="controller{i}" startConnector="y[1]" endElement="plant{i}" endConnector="u"/>')
        parts.append(f'      <ssd:Connection startElement="plant{i}" startConnector="y[1]" endElement="controller{i}" endConnector="d"/>')
    parts.append("    </ssd:Connections>\n  </ssd:System>")
    parts.append(_experiment(stop, step))
    return "\n".join(parts)


def write_fmi2_system(satplant_fmu: Path, out: Path, **kw) -> Path:
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("SystemStructure.ssd", fmi2_system_ssd(**kw))
        zf.write(satplant_fmu, "resources/SatPlant.fmu")
    return out
