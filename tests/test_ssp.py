"""SSP export (build_fmus.ssp): schema validity, content, determinism, and clear errors
for broken archives. Uses two tiny pythonfmu FMUs built here, so it does not depend on
the real FMUs; the paper network is exported too when the builder is available."""
from __future__ import annotations

import json
import re
import shutil
import textwrap
import zipfile
from pathlib import Path

import pytest

from masfdi.build_fmus.ssp import PARAMETER_SET, SSD_NAME, check_ssp, export_ssp  # noqa: E402
from masfdi.errors import NetworkError, SSPError  # noqa: E402

# Module and class names are unique in the whole project: FMUs run in the host's
# interpreter and share sys.modules (see shared notes on PythonFMU#228).
TOY_SOURCE = '''
import math
from pythonfmu import Fmi2Slave, Fmi2Causality, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Initial


class SspToySource(Fmi2Slave):
    """y(t_{k+1}) = sin(t_{k+1}) after each step; y = 0.5 after initialisation."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.y = 0.0
        self.register_variable(Real("y", causality=Fmi2Causality.output, initial=Fmi2Initial.exact))

    def exit_initialization_mode(self):
        self.y = 0.5

    def do_step(self, t, h):
        self.y = math.sin(t + h)
        return True
'''

TOY_GAIN = '''
from pythonfmu import Fmi2Slave, Fmi2Causality, Fmi2Variability, Real, Integer, Boolean
from pythonfmu.enums import Fmi2Initial, Fmi2Status


class SspToyGain(Fmi2Slave):
    """After step n (1-based): y = k*u + n + seed + 100*flagp + x0[1] + 10*x0[2],
    with u the input held during the step. Raises when u is exactly 13.0."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.u = 0.0
        self.y = 0.0
        self.count = 0.0
        self.k = 1.0
        self.seed = 0
        self.flagp = False
        self.x0 = [0.0, 0.0]
        self.register_variable(Real("u", causality=Fmi2Causality.input))
        self.register_variable(Real("y", causality=Fmi2Causality.output, initial=Fmi2Initial.exact))
        self.register_variable(Real("count", causality=Fmi2Causality.output, initial=Fmi2Initial.exact))
        self.register_variable(Real("k", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.register_variable(Boolean("flagp", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        for i in range(2):
            self.register_variable(Real(f"x0[{i + 1}]", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed,
                                        getter=lambda i=i: self.x0[i],
                                        setter=lambda v, i=i: self.x0.__setitem__(i, v)))

    def do_step(self, t, h):
        if self.u == 13.0:
            # Fail the FMI way: an exception raised in a pythonfmu slave corrupts the host's heap.
            self.log("toy gain: u == 13", Fmi2Status.error, "logStatusError")
            return False
        self.count += 1.0
        self.y = (self.k * self.u + self.count + self.seed + (100.0 if self.flagp else 0.0)
                  + self.x0[0] + 10.0 * self.x0[1])
        return True
'''

TOY_PARAMETERS = {"toy_gain": {"k": 2.0, "seed": 7, "flagp": True, "x0": [0.25, 0.5]}}


def build_toy_network(root: Path) -> Path:
    """A network folder in the builder's format: toy_source.y -> toy_gain.u."""
    from pythonfmu.builder import FmuBuilder

    root.mkdir(parents=True, exist_ok=True)
    src = root / "src"
    src.mkdir(exist_ok=True)
    for name, code in (("masfdi_ssp_toy_source.py", TOY_SOURCE), ("masfdi_ssp_toy_gain.py", TOY_GAIN)):
        (src / name).write_text(textwrap.dedent(code))
    net = root / "net"
    net.mkdir(exist_ok=True)
    built_src = FmuBuilder.build_FMU(src / "masfdi_ssp_toy_source.py", dest=src)
    built_gain = FmuBuilder.build_FMU(src / "masfdi_ssp_toy_gain.py", dest=src)
    shutil.copy(built_src, net / "toy_source.fmu")
    shutil.copy(built_gain, net / "toy_gain.fmu")
    (net / "network.json").write_text(json.dumps({
        "format": "masfdi-network/1", "scenario": "toy", "step": 0.01, "stop_time": 1.0,
        "components": [{"name": "toy_source", "fmu": "toy_source.fmu", "role": "stimulus", "agent": 1},
                       {"name": "toy_gain", "fmu": "toy_gain.fmu", "role": "plant", "agent": 1}],
        "connections": [{"from": ["toy_source", "y"], "to": ["toy_gain", "u"]}],
        "parameters": TOY_PARAMETERS,
    }, indent=1))
    return net


@pytest.fixture(scope="module")
def toy_net(tmp_path_factory) -> Path:
    return build_toy_network(tmp_path_factory.mktemp("ssp_toy"))


@pytest.fixture()
def toy_ssp(toy_net, tmp_path) -> Path:
    return export_ssp(toy_net, tmp_path / "toy.ssp")


def rewrite_archive(src: Path, dst: Path, *, drop=(), replace=None) -> Path:
    """Copy an archive, leaving out members in ``drop`` and rewriting the SSD with ``replace``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename in drop:
                continue
            data = zin.read(info)
            if replace and info.filename == SSD_NAME:
                data = replace(data.decode()).encode()
            zout.writestr(info, data)
    return dst


# --------------------------------------------------------------------------- export

def test_export_is_schema_valid_and_complete(toy_ssp):
    from fmpy.ssp.ssd import read_ssd

    assert check_ssp(toy_ssp) == []
    ssd = read_ssd(str(toy_ssp), validate=True)  # raises on any SSP 1.0 schema violation
    comps = {c.name: c for c in ssd.system.elements}
    assert list(comps) == ["toy_source", "toy_gain"]
    assert comps["toy_gain"].source == "resources/toy_gain.fmu"
    assert comps["toy_gain"].type == "application/x-fmu-sharedlibrary"
    kinds = {c.name: c.kind for c in comps["toy_gain"].connectors}
    assert kinds == {"u": "input", "y": "output", "count": "output", "k": "parameter", "seed": "parameter",
                     "flagp": "parameter", "x0[1]": "parameter", "x0[2]": "parameter"}
    [con] = ssd.system.connections
    assert (con.startElement, con.startConnector, con.endElement, con.endConnector) == ("toy_source", "y", "toy_gain", "u")
    [binding] = comps["toy_gain"].parameterBindings
    [pset] = binding.parameterValues
    values = {p.name: (p.type, p.value) for p in pset.parameters}
    assert values == {"k": ("Real", "2.0"), "seed": ("Integer", "7"), "flagp": ("Boolean", "true"),
                      "x0[1]": ("Real", "0.25"), "x0[2]": ("Real", "0.5")}
    assert comps["toy_source"].parameterBindings == []

    with zipfile.ZipFile(toy_ssp) as zf:
        assert zf.namelist() == [SSD_NAME, "resources/toy_gain.fmu", "resources/toy_source.fmu"]
        text = zf.read(SSD_NAME).decode()
    # libcosim matches prefixed names literally: no default namespace, no other prefixes
    assert set(re.findall(r"<(\w+):", text)) == {"ssd", "ssc", "ssv", "osp"}
    assert 'xmlns="' not in text
    assert "<ssc:Real />" in text or "<ssc:Real/>" in text
    assert re.search(r'<ssd:DefaultExperiment startTime="0.0" stopTime="1.0"', text)
    assert re.search(r'<ssc:Annotation type="com.opensimulationplatform">\s*<osp:Algorithm>\s*'
                     r'<osp:FixedStepAlgorithm baseStepSize="0.01"', text)


def test_export_is_deterministic_and_atomic(toy_net, tmp_path):
    a = export_ssp(toy_net, tmp_path / "a.ssp")
    b = export_ssp(toy_net, tmp_path / "b" / "b.ssp")
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    # overwriting leaves no temporary files behind and replaces the content
    export_ssp(toy_net, a, stop=2.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ssp", "b"]
    assert 'stopTime="2.0"' in zipfile.ZipFile(a).read(SSD_NAME).decode()


def test_export_parameter_overrides_and_experiment(toy_net, tmp_path):
    p = export_ssp(toy_net, tmp_path / "o.ssp", parameters={"toy_gain": {"k": -1.5}, "toy_gain.x0[2]": 3.0},
                   stop=0.5, step=0.001)
    from fmpy.ssp.ssd import read_ssd

    ssd = read_ssd(str(p))
    values = {q.name: q.value for q in ssd.system.elements[1].parameterBindings[0].parameterValues[0].parameters}
    assert values == {"k": "-1.5", "seed": "7", "flagp": "true", "x0[1]": "0.25", "x0[2]": "3.0"}
    text = zipfile.ZipFile(p).read(SSD_NAME).decode()
    assert 'stopTime="0.5"' in text and 'baseStepSize="0.001"' in text
    # a Real written with repr() comes back as the same double
    p = export_ssp(toy_net, tmp_path / "r.ssp", parameters={"toy_gain": {"k": 0.1 + 0.2}})
    assert float(re.search(r'name="k">\s*<ssv:Real value="([^"]+)"', zipfile.ZipFile(p).read(SSD_NAME).decode())[1]) == 0.1 + 0.2


@pytest.mark.parametrize("override, needle", [
    ({"toy_gain": {"nope": 1.0}}, "'toy_gain' has no variable 'nope'"),
    ({"toy_gainx": {"k": 1.0}}, "no component named 'toy_gainx'"),
    ({"toy_gain": {"seed": 1.5}}, "'toy_gain.seed' is an Integer: 1.5 is not a whole number"),
    ({"toy_gain": {"seed": 2 ** 31}}, "'toy_gain.seed' is an Integer (32-bit): 2147483648 is outside"),
    ({"toy_gain": {"y": 1.0}}, "'toy_gain.y' is a continuous output, cannot be bound"),
])
def test_export_rejects_bad_parameters(toy_net, tmp_path, override, needle):
    with pytest.raises(SSPError) as err:
        export_ssp(toy_net, tmp_path / "x.ssp", parameters=override)
    assert needle in str(err.value)
    assert "network.json" in str(err.value)
    assert not (tmp_path / "x.ssp").exists()


def test_export_rejects_bad_network(toy_net, tmp_path):
    bad = tmp_path / "net"
    shutil.copytree(toy_net, bad)
    net = json.loads((bad / "network.json").read_text())
    net["connections"].append({"from": ["toy_gain", "y"], "to": ["toy_source", "y"]})
    net["connections"].append({"from": ["toy_source", "y"], "to": ["toy_gain", "w"]})
    (bad / "network.json").write_text(json.dumps(net))
    with pytest.raises(SSPError) as err:
        export_ssp(bad, tmp_path / "x.ssp")
    msg = str(err.value)
    assert "connections[1] toy_gain.y -> toy_source.y: 'toy_source.y' is a output, not an input" in msg
    assert "connections[2] toy_source.y -> toy_gain.w: 'toy_gain' has no variable 'w'" in msg
    (bad / "toy_gain.fmu").unlink()
    with pytest.raises(NetworkError, match=r"components\[1\]: FMU file 'toy_gain.fmu' of 'toy_gain' not found"):
        export_ssp(bad, tmp_path / "x.ssp")
    with pytest.raises(NetworkError, match=r"network.json: \(file\): no such file"):
        export_ssp(tmp_path / "nowhere", tmp_path / "x.ssp")


# --------------------------------------------------------------------------- check

def test_check_missing_fmu(toy_ssp, tmp_path):
    bad = rewrite_archive(toy_ssp, tmp_path / "missing.ssp", drop={"resources/toy_gain.fmu"})
    problems = check_ssp(bad)
    assert problems == [f"{bad}: {SSD_NAME}: ssd:Component 'toy_gain': source 'resources/toy_gain.fmu' "
                        "not found in the archive"]


def test_check_bad_connection(toy_ssp, tmp_path):
    bad = rewrite_archive(toy_ssp, tmp_path / "badcon.ssp",
                          replace=lambda s: s.replace('endConnector="u"', 'endConnector="nope"'))
    assert check_ssp(bad) == [f"{bad}: {SSD_NAME}: ssd:Connection[0] toy_source.y -> toy_gain.nope: "
                              "component 'toy_gain' has no connector 'nope'"]
    bad = rewrite_archive(toy_ssp, tmp_path / "badel.ssp",
                          replace=lambda s: s.replace('endElement="toy_gain"', 'endElement="ghost"'))
    assert check_ssp(bad) == [f"{bad}: {SSD_NAME}: ssd:Connection[0] toy_source.y -> ghost.u: "
                              "no component named 'ghost'"]
    bad = rewrite_archive(toy_ssp, tmp_path / "reverse.ssp", replace=lambda s: s.replace(
        'startElement="toy_source" startConnector="y" endElement="toy_gain" endConnector="u"',
        'startElement="toy_gain" startConnector="u" endElement="toy_source" endConnector="y"'))
    assert check_ssp(bad) == [
        f"{bad}: {SSD_NAME}: ssd:Connection[0] toy_gain.u -> toy_source.y: 'toy_gain.u' is kind 'input', expected 'output'",
        f"{bad}: {SSD_NAME}: ssd:Connection[0] toy_gain.u -> toy_source.y: 'toy_source.y' is kind 'output', expected 'input'",
    ]


def test_check_connector_and_parameter_against_fmu(toy_ssp, tmp_path):
    bad = rewrite_archive(toy_ssp, tmp_path / "c.ssp", replace=lambda s: s.replace(
        '<ssd:Connector name="count" kind="output">', '<ssd:Connector name="counter" kind="output">').replace(
        '<ssv:Parameter name="seed">\n                    <ssv:Integer value="7" />',
        '<ssv:Parameter name="seed">\n                    <ssv:Real value="7" />'))
    problems = check_ssp(bad)
    assert f"{bad}: {SSD_NAME}: ssd:Component 'toy_gain': ssd:Connector 'counter': no such variable in resources/toy_gain.fmu" in problems
    assert f"{bad}: {SSD_NAME}: ssd:Component 'toy_gain': ssv:Parameter 'seed': typed Real, the FMU says Integer" in problems


def test_check_schema_and_prefix_errors(toy_ssp, tmp_path):
    # an unknown attribute value is a schema violation reported by fmpy's SSP 1.0 validation
    bad = rewrite_archive(toy_ssp, tmp_path / "schema.ssp",
                          replace=lambda s: s.replace('kind="input"', 'kind="sideways"'))
    problems = check_ssp(bad)
    assert problems and all(p.startswith(f"{bad}: ") for p in problems)
    assert any("schema" in p and "sideways" in p for p in problems)
    # valid XML and schema, but a prefix libcosim does not understand
    bad = rewrite_archive(toy_ssp, tmp_path / "prefix.ssp",
                          replace=lambda s: s.replace("ssc:", "common:").replace("xmlns:ssc=", "xmlns:common="))
    problems = check_ssp(bad)
    assert problems and all("uses prefix 'common', expected 'ssc:'" in p for p in problems)
    untyped = rewrite_archive(toy_ssp, tmp_path / "untyped.ssp",
                              replace=lambda s: s.replace("<ssc:Integer />", ""))
    assert f"{untyped}: {SSD_NAME}: ssd:Component 'toy_gain': ssd:Connector 'seed': no type element (<ssc:Real/> ...)" in check_ssp(untyped)


def test_check_not_an_archive(tmp_path):
    assert check_ssp(tmp_path / "none.ssp") == [f"{tmp_path / 'none.ssp'}: not found"]
    (tmp_path / "x.ssp").write_text("hello")
    assert "not a zip archive" in check_ssp(tmp_path / "x.ssp")[0]
    with zipfile.ZipFile(tmp_path / "y.ssp", "w") as zf:
        zf.writestr("other.txt", "")
    assert check_ssp(tmp_path / "y.ssp") == [f"{tmp_path / 'y.ssp'}: {SSD_NAME} missing at the root of the archive"]


# --------------------------------------------------------------------------- paper network

def test_paper_network_exports_valid_ssp(tmp_path, built_network):
    from fmpy.ssp.ssd import read_ssd

    for scenario in ("actuator", "sensor"):
        net_dir = built_network(scenario)
        net = json.loads((net_dir / "network.json").read_text())
        # the default: a closed system, exactly the network's wires (what Ecos and libcosim read)
        ssp = export_ssp(net_dir, tmp_path / f"{scenario}.ssp")
        assert check_ssp(ssp) == []
        ssd = read_ssd(str(ssp))
        assert [c.name for c in ssd.system.elements] == [c["name"] for c in net["components"]]
        wires = [(c.startElement, c.startConnector, c.endElement, c.endConnector) for c in ssd.system.connections]
        assert wires == [(*c["from"], *c["to"]) for c in net["connections"]]
        assert not ssd.system.connectors
        # with the interface: the network's wires first, then those to the system's own connectors
        # (tests/test_embedding.py)
        embedded = export_ssp(net_dir, tmp_path / f"{scenario}-interface.ssp", interface=True)
        assert check_ssp(embedded) == []
        wires = [(c.startElement, c.startConnector, c.endElement, c.endConnector)
                 for c in read_ssd(str(embedded)).system.connections]
        assert wires[:len(net["connections"])] == [(*c["from"], *c["to"]) for c in net["connections"]]
        assert len(wires) > len(net["connections"]) and all(None in (a, b) for a, _, b, _ in wires[len(net["connections"]):])
        bound = {c.name: {p.name for b in c.parameterBindings for ps in b.parameterValues for p in ps.parameters}
                 for c in ssd.system.elements}
        for inst, values in net.get("parameters", {}).items():
            assert set(values) <= bound[inst], inst
        # Ecos applies the bindings of the one set it is told to, by name: every component's set has the same one
        assert {ps.name for c in ssd.system.elements for b in c.parameterBindings for ps in b.parameterValues} \
            == {PARAMETER_SET}


def test_an_input_nothing_feeds_says_why_in_either_form(tmp_path, built_network):
    """The plants' disturbance d: described on its component connector in the closed archive, a system input
    (so FMU Manipulation Toolbox's reader finds every input fed) in the one with the interface."""
    from lxml import etree

    net_dir = built_network("actuator")
    ssd_ns = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
    for interface in (False, True):
        ssp = export_ssp(net_dir, tmp_path / f"{interface}.ssp", interface=interface)
        with zipfile.ZipFile(ssp) as zf:
            root = etree.fromstring(zf.read(SSD_NAME))
        system = root.find(f"{ssd_ns}System")
        plant_d = system.find(f"{ssd_ns}Elements/{ssd_ns}Component[@name='agent3_plant']/{ssd_ns}Connectors/"
                              f"{ssd_ns}Connector[@name='d[1]']")
        boundary = {c.get("name"): c for c in system.iterfind(f"{ssd_ns}Connectors/{ssd_ns}Connector")}
        fed = {(c.get("endElement"), c.get("endConnector")) for c in system.iterfind(f"{ssd_ns}Connections/{ssd_ns}Connection")}
        if interface:
            assert "description" not in plant_d.attrib
            assert "internal_noise" in boundary["agent3.d[1]"].get("description")
            assert ("agent3_plant", "d[1]") in fed
        else:
            assert not boundary and ("agent3_plant", "d[1]") not in fed
            assert "left at its start value" in plant_d.get("description")
