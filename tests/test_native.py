"""The native backend (build_fmus/native.py, issue 13): generated-C FMUs equal to the pythonfmu ones.

* numpy's SeedSequence -> PCG64 -> standard_normal, transcribed in C, draws numpy's numbers bit for bit;
* the native network's every output equals the pythonfmu network's (same spec, seed, step, thresholds)
  to 1e-12 of the signal's peak, and every isolation decision is identical: both paper scenarios and a
  generated three-agent network;
* the model description has the pythonfmu FMU's variables; fmpy validates each FMU and runs it alone;
* refusals are fmi2Error with the reason on the logger; the binary needs no Python (readelf, and a plain
  C host that dlopens it); builds are byte-identical; no compiler gives one BuildError line.
"""
from __future__ import annotations

import io
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import fmpy  # noqa: E402
from fmpy import simulate_fmu  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402
from native_support import skip_without_compiler  # noqa: E402
from test_fmus import ERROR, Slave  # noqa: E402

from masfdi.build_fmus import native  # noqa: E402
from masfdi.build_fmus.builder import build_network  # noqa: E402
from masfdi.errors import BuildError  # noqa: E402

pytestmark = skip_without_compiler
C_DIR = Path(native.__file__).resolve().parent / "native_c"
STOP = 25.0  # s: covers the paper's first fault episode, [10, 20), and its decay
# thresholds near the calibrated ones of the README, so that flags and decisions happen
PAPER_THRESHOLDS = {"actuator": {1: 0.0147, 2: 0.0084, 3: 0.0092, 4: 0.0094},
                    "sensor": {1: 0.115, 2: 0.128, 3: 0.129, 4: 0.086}}


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def native_network(tmp_path_factory, paper_design):
    cache = {}

    def build(scenario="actuator"):
        if scenario not in cache:
            out = tmp_path_factory.mktemp("native") / "net"
            cache[scenario] = build_network(paper_design(scenario), out, backend="native")
        return cache[scenario]

    return build


def generated_design():
    """Three heterogeneous agents (orders 1, 2, 3) on a triangle; agent 2 faulty on [8, 16) s."""
    from masfdi.design.synthesis import design_network
    from masfdi.model.spec import parse_spec
    rng = np.random.default_rng(4)

    def agent(i, n, neighbors):
        M = rng.standard_normal((n, n))
        A = M - (max(np.linalg.eigvals(M).real.max(), 0.0) + 1.0) * np.eye(n)
        return {"id": i, "neighbors": neighbors, "A": A.tolist(), "B": rng.standard_normal((n, 1)).tolist(),
                "C": rng.standard_normal((2, n)).tolist(), "Bf": rng.standard_normal((n, 1)).tolist(),
                "Bd": (0.3 * rng.standard_normal((n, 1))).tolist(), "Df": [[0.0], [0.0]],
                "Dd": (0.3 * rng.standard_normal((2, 1))).tolist(), "x0": [0.1] * n, "u": [0.5]}

    data = {"name": "gen3", "simulation": {"step": 0.01, "stop_time": 20.0, "seed": 7},
            "agents": [agent(1, 1, [2, 3]), agent(2, 2, [1, 3]), agent(3, 3, [1, 2])],
            "faults": [{"agent": 2, "kind": "actuator", "amplitude": 1.0, "start": 8.0, "stop": 16.0}]}
    return design_network(parse_spec(data, "gen3.toml").for_scenario("actuator"))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    design = generated_design()
    root = tmp_path_factory.mktemp("generated")
    return design, build_network(design, root / "py"), build_network(design, root / "native", backend="native")


def compare(py_dir, native_dir, design, thresholds, stop, seed, extra=None):
    from masfdi.network import run_parameters
    from masfdi.orchestrator.master import run_network
    params = run_parameters(design, seed=seed, thresholds=thresholds)
    for name, values in (extra or {}).items():
        params[name] = {**params.get(name, {}), **values}
    a = run_network(py_dir, stop_time=stop, parameters=params)
    b = run_network(native_dir, stop_time=stop, parameters=params)
    assert list(a.signals) == list(b.signals)
    assert np.array_equal(a.time, b.time)
    for name in a.signals:
        x, y = np.asarray(a.signals[name]), np.asarray(b.signals[name])
        scale = max(float(np.abs(x).max()), 1e-300)
        assert np.abs(x - y).max() <= 1e-12 * scale, f"{name}: differs by {np.abs(x - y).max():.3g} (peak {scale:.3g})"
    for name in a.signals:  # flags and decisions: identical, not just close
        if ".flag[" in name or name.endswith(".decision"):
            assert np.array_equal(a.signals[name], b.signals[name]), name
    return a, b


# --------------------------------------------------------------------------- the noise stream

def test_c_generator_draws_numpys_normals_bit_for_bit(tmp_path):
    driver = tmp_path / "draw.c"
    driver.write_text(r"""
#include <stdio.h>
#include <stdlib.h>
#include "masfdi_rng.h"
int main(int argc, char **argv) {
    uint32_t words[8];
    masfdi_pcg64 rng;
    int n = atoi(argv[3]), k, i;
    (void)argc;
    k = masfdi_int_words(strtoull(argv[1], 0, 10), words);
    k += masfdi_int_words(strtoull(argv[2], 0, 10), words + k);
    masfdi_pcg64_seed(&rng, words, k);
    for (i = 0; i < n; i++) { double x = masfdi_standard_normal(&rng); fwrite(&x, sizeof x, 1, stdout); }
    return 0;
}
""")
    exe = tmp_path / "draw"
    subprocess.run([native.find_compiler(), "-O2", f"-I{C_DIR}", str(driver), str(C_DIR / "masfdi_rng.c"),
                    "-lm", "-o", str(exe)], check=True)
    pairs = [(0, 0), (1, 1), (1001, 4), (2**32 - 1, 7), (2**32 + 5, 3), (2**63 + 11, 2**40 + 1)]
    pairs += [(int(s), a) for s in np.random.default_rng(0).integers(0, 2**31, 40) for a in (1, 4)]
    n, tail = 4000, 0
    for seed, agent in pairs:
        out = np.frombuffer(subprocess.run([str(exe), str(seed), str(agent), str(n)], capture_output=True,
                                           check=True).stdout, dtype=np.float64)
        ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, agent]))).standard_normal(n)
        assert np.array_equal(out.view(np.uint64), ref.view(np.uint64)), (seed, agent)
        tail += int((np.abs(ref) > 3.6541528853610088).sum())
    assert tail > 0  # the ziggurat's tail branch (idx 0, log1p) was exercised too


# --------------------------------------------------------------------------- equivalence

@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_native_network_equals_pythonfmu_network(built_network, native_network, paper_design, scenario):
    design = paper_design(scenario)
    a, _ = compare(built_network(scenario), native_network(scenario), design, PAPER_THRESHOLDS[scenario], STOP,
                   seed=3)
    decisions = {int(np.max(a.signals[f"agent{i}_observer.decision"])) for i in design.spec.ids}
    assert decisions == {1}, decisions  # f1 on [10, 20) was isolated: the comparison covers decisions


@pytest.mark.slow
def test_native_stimulus_makes_a_user_plants_disturbance_as_pythonfmu_does(built_network, tmp_path):
    """Agent 1's plant is an FMU of the user's (masfdi's own plant FMU, internal noise off), so its stimulus
    draws the disturbance and feeds the plant's inputs: the native stimulus gives pythonfmu's d and
    plant_input bit for bit (numpy's stream), the rest of the network agrees as everywhere else."""
    from test_external_plants import PAPER, one_agent, plain

    from masfdi.design.synthesis import design_network
    from masfdi.model.spec import load_spec
    from masfdi.plants.mapping import resolve_plants
    # the plain calibration stated, as on masfdi's own plants: the comparison is of the paper's observers
    path = one_agent(tmp_path, built_network("actuator") / "agent1_plant.fmu",
                     {"u": ["u[1]"], "f": ["f[1]"], "d": ["d[1]"], "y": ["y[1]", "y[2]"],
                      "start": {"internal_noise": False}}, base=plain(PAPER))
    spec = load_spec(path).for_scenario("actuator")
    design, plants = design_network(spec), resolve_plants(spec)
    py = build_network(design, tmp_path / "py", plants=plants)
    nat = build_network(design, tmp_path / "native", plants=plants, backend="native")
    with zipfile.ZipFile(nat / "agent1_stimulus.fmu") as zf:
        assert "sources/masfdi_rng.c" in zf.namelist()
    with zipfile.ZipFile(nat / "agent2_stimulus.fmu") as zf:   # a stimulus that draws nothing carries no generator
        assert "sources/masfdi_rng.c" not in zf.namelist()
    a, b = compare(py, nat, design, PAPER_THRESHOLDS["actuator"], 12.0, seed=5)
    for name in ("agent1_stimulus.d[1]", "agent1_stimulus.plant_input[1]", "agent1_stimulus.plant_input[2]"):
        assert np.array_equal(a.signals[name], b.signals[name]), name
    d = np.asarray(b.signals["agent1_stimulus.d[1]"])
    assert np.unique(d).size > 100   # a new sample every correlation time, not a constant
    np.testing.assert_array_equal(b.signals["agent1_stimulus.plant_input[1]"], b.signals["agent1_stimulus.u[1]"])


@pytest.mark.slow
def test_generated_network_native_equals_pythonfmu(generated):
    from masfdi.engines.reference import simulate
    design, py_dir, native_dir = generated
    # thresholds: 1.5 x the fault-free sup of J after the transient (numpy reference)
    ref = simulate(design, seed=7, stop_time=8.0)
    after = ref.time >= 5.0
    thresholds = {i: 1.5 * max(float(np.max(ref.signals[name][after])) for name in ref.signals
                                if name.startswith(f"agent{i}_observer.J["))
                  for i in design.spec.ids}
    a, _ = compare(py_dir, native_dir, design, thresholds, 20.0, seed=7)
    assert any(np.any(a.signals[f"agent{i}_observer.decision"] == 2) for i in design.spec.ids)


def _rule_everywhere_equal(py_dir, native_dir, design, thresholds, stop, seed, faulty):
    """Under the nearest rule, set through the observers' parameter max_mismatched_blocks in the same run
    parameters for every engine: pythonfmu, native and the numpy reference decide alike, and the rule
    matters here (it names ``faulty`` where the exact one names nobody)."""
    from masfdi.engines.registry import cosimulate
    from masfdi.network import run_parameters
    extra = {f"agent{i}_observer": {"max_mismatched_blocks": 1} for i in design.spec.ids}
    a, _ = compare(py_dir, native_dir, design, thresholds, stop, seed, extra)
    params = run_parameters(design, seed=seed, thresholds=thresholds)
    for name, values in extra.items():
        params[name] = {**params[name], **values}
    ref = cosimulate("numpy", design=design, parameters=params, stop_time=stop)
    exact = cosimulate("numpy", design=design, parameters=run_parameters(design, seed=seed, thresholds=thresholds),
                       stop_time=stop)
    gained = 0
    for i in design.spec.ids:
        name = f"agent{i}_observer.decision"
        assert np.array_equal(a.signals[name], ref.signals[name]), name
        gained += int(np.count_nonzero((ref.signals[name] == faulty) & (exact.signals[name] != faulty)))
        assert not np.any((ref.signals[name] != faulty) & (ref.signals[name] != 0)), name  # no one else named
    assert gained > 0


@pytest.mark.slow
def test_nearest_rule_is_the_same_in_every_backend_paper(built_network, native_network, paper_design):
    # Agent 4's threshold so high that it misses agent 1's fault (0.25 on [10, 20) s): agents 1 and 4, which
    # read agent 4's pattern, name nobody under the exact rule and agent 1 under the nearest one.
    thresholds = {**PAPER_THRESHOLDS["actuator"], 4: 0.1}
    _rule_everywhere_equal(built_network("actuator"), native_network("actuator"), paper_design("actuator"),
                           thresholds, STOP, seed=3, faulty=1)


@pytest.mark.slow
def test_nearest_rule_is_the_same_in_every_backend_generated(generated):
    from masfdi.engines.reference import simulate
    design, py_dir, native_dir = generated
    ref = simulate(design, seed=7, stop_time=8.0)
    after = ref.time >= 5.0
    thresholds = {i: 1.5 * max(float(np.max(ref.signals[name][after])) for name in ref.signals
                                if name.startswith(f"agent{i}_observer.J["))
                  for i in design.spec.ids}
    thresholds[3] *= 1e3  # agent 3 never fires: every agent reads its silent pattern
    _rule_everywhere_equal(py_dir, native_dir, design, thresholds, 20.0, seed=7, faulty=2)


@pytest.mark.slow
def test_explaining_rule_is_the_same_in_every_backend_paper(built_network, native_network, paper_design):
    # Agent 1's threshold so high that its own pattern stays dark for its fault (0.25 on [10, 20) s): the
    # agents that read it name nobody under the exact rule; under the explaining rule (the observers'
    # decision_rule = 1, set as a run parameter) pythonfmu, native C, the numpy reference and the batch engine
    # decide alike, and some agent names agent 1.
    from masfdi.engines.batch import Run, simulate_batch
    from masfdi.engines.registry import cosimulate
    from masfdi.network import run_parameters
    design = paper_design("actuator")
    thresholds = {**PAPER_THRESHOLDS["actuator"], 1: 0.05}
    extra = {f"agent{i}_observer": {"decision_rule": 1} for i in design.spec.ids}
    stop = 22.0
    a, _ = compare(built_network("actuator"), native_network("actuator"), design, thresholds, stop, 3, extra)
    params = run_parameters(design, seed=3, thresholds=thresholds)
    for name, values in extra.items():
        params[name] = {**params[name], **values}
    ref = cosimulate("numpy", design=design, parameters=params, stop_time=stop)
    batch = simulate_batch(design, [Run(3, design.spec.faults, stop)], thresholds=thresholds, trace=True,
                           decision_rule={i: 1 for i in design.spec.ids})
    named = 0
    for i in design.spec.ids:
        name = f"agent{i}_observer.decision"
        assert np.array_equal(a.signals[name], ref.signals[name]), name
        assert np.array_equal(batch.decisions(0, i), np.asarray(ref.signals[name]).astype(int)), name
        named += int(np.count_nonzero(ref.signals[name] == 1))
    assert named > 0


# --------------------------------------------------------------------------- the FMU as a file

def _description(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as zf:
        return ET.fromstring(zf.read("modelDescription.xml"))


def test_model_description_has_the_pythonfmu_variables(built_network, native_network):
    py, nat = built_network("actuator"), native_network("actuator")
    for fmu in sorted(py.glob("*.fmu")):
        a, b = _description(fmu), _description(nat / fmu.name)
        for tag in ("ModelVariables", "ModelStructure", "DefaultExperiment", "UnitDefinitions", "LogCategories"):
            if a.find(tag) is None:
                assert b.find(tag) is None
                continue
            assert ET.tostring(a.find(tag)) == ET.tostring(b.find(tag)), (fmu.name, tag)
        cs = b.find("CoSimulation")
        assert cs.get("needsExecutionTool") == "false"
        assert cs.get("modelIdentifier") == fmu.stem
        assert b.get("guid") != a.get("guid")
        role = fmu.stem.split("_")[1]
        listed = [f.get("name") for f in cs.find("SourceFiles")]
        assert listed == native.sources(role)
        with zipfile.ZipFile(nat / fmu.name) as zf:
            names = set(zf.namelist())
        assert {f"sources/{n}" for n in listed + ["model.h", "buildDescription.xml"]} <= names
        assert f"binaries/linux64/{fmu.stem}.so" in names
        assert not any(n.endswith(".py") for n in names)


@pytest.mark.parametrize("scenario", ["actuator", "sensor"])
def test_every_native_fmu_validates_and_runs_alone(native_network, scenario):
    for fmu in sorted(native_network(scenario).glob("*.fmu")):
        assert validate_fmu(str(fmu)) == [], fmu.name
        ex = fmpy.read_model_description(str(fmu)).defaultExperiment
        # fmpy coarsens the output interval, and with it the step, beyond 1000 points unless told
        result = simulate_fmu(str(fmu), output_interval=float(ex.stepSize))
        assert len(result) > 100 and np.all(np.isfinite(result[list(result.dtype.names)[1]])), fmu.name


def test_binary_needs_no_python_and_runs_from_a_plain_c_host(native_network, tmp_path):
    with zipfile.ZipFile(native_network("actuator") / "agent1_plant.fmu") as zf:
        zf.extractall(tmp_path / "plant")
    so = tmp_path / "plant" / "binaries" / "linux64" / "agent1_plant.so"
    needed = subprocess.run(["readelf", "-d", str(so)], capture_output=True, text=True, check=True).stdout
    libs = sorted(line.split("[")[1].rstrip("]") for line in needed.splitlines() if "(NEEDED)" in line)
    assert libs == ["libc.so.6", "libm.so.6"]
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                             check=True).stdout
    exported = {line.split()[-1] for line in symbols.splitlines() if " T " in line}  # FMI 2.0 CS has 34
    assert len(exported) == 34 and all(name.startswith("fmi2") for name in exported), sorted(exported)
    host = tmp_path / "host.c"
    host.write_text(r"""
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"
static void logger(fmi2ComponentEnvironment e, fmi2String n, fmi2Status s, fmi2String c, fmi2String m, ...) {
    (void)e; (void)n; (void)c; fprintf(stderr, "[%d] %s\n", (int)s, m);
}
int main(int argc, char **argv) {
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2ValueReference y = (fmi2ValueReference)atoi(argv[3]);
    fmi2Real value;
    fmi2Component c;
    int k;
    (void)argc;
    if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
    c = ((fmi2InstantiateTYPE *)dlsym(lib, "fmi2Instantiate"))("p", fmi2CoSimulation, argv[2], "", &cb, 0, 0);
    if (!c) return 3;
    ((fmi2SetupExperimentTYPE *)dlsym(lib, "fmi2SetupExperiment"))(c, 0, 0, 0.0, 0, 0);
    ((fmi2EnterInitializationModeTYPE *)dlsym(lib, "fmi2EnterInitializationMode"))(c);
    ((fmi2ExitInitializationModeTYPE *)dlsym(lib, "fmi2ExitInitializationMode"))(c);
    for (k = 0; k < 500; k++)
        if (((fmi2DoStepTYPE *)dlsym(lib, "fmi2DoStep"))(c, k * 0.01, 0.01, 1) != fmi2OK) return 4;
    ((fmi2GetRealTYPE *)dlsym(lib, "fmi2GetReal"))(c, &y, 1, &value);
    printf("%.17g\n", value);
    if (((fmi2DoStepTYPE *)dlsym(lib, "fmi2DoStep"))(c, 0.0, 0.01, 1) != fmi2Error) return 5;
    ((fmi2FreeInstanceTYPE *)dlsym(lib, "fmi2FreeInstance"))(c);
    return 0;
}
""")
    exe = tmp_path / "host"
    subprocess.run([native.find_compiler(), "-std=c99", f"-I{C_DIR}", str(host), "-ldl", "-o", str(exe)], check=True)
    md = fmpy.read_model_description(str(native_network("actuator") / "agent1_plant.fmu"))
    vr = next(v.valueReference for v in md.modelVariables if v.name == "y[1]")
    proc = subprocess.run([str(exe), str(so), md.guid, str(vr)], capture_output=True, text=True,
                          env={"PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    assert "expected t" in proc.stderr  # the refused out-of-order step was logged
    ref = simulate_fmu(str(native_network("actuator") / "agent1_plant.fmu"), stop_time=5.0, step_size=0.01,
                       output_interval=0.01, output=["y[1]"])
    assert float(proc.stdout) == ref["y[1]"][-1]


@pytest.mark.slow
def test_native_build_is_byte_identical_compiled_or_from_the_compile_cache(generated, tmp_path, monkeypatch):
    design, _, first = generated
    compiled = []
    real = native._compile
    monkeypatch.setattr(native, "_compile", lambda jobs, compiler: compiled.append(len(jobs)) or real(jobs, compiler))
    monkeypatch.setenv(native.CACHE_VARIABLE, "")
    again = build_network(design, tmp_path / "again", backend="native")          # no cache: every FMU compiled
    monkeypatch.setenv(native.CACHE_VARIABLE, str(tmp_path / "cache"))
    build_network(design, tmp_path / "filling", backend="native")                 # an empty cache: compiled, kept
    cached = build_network(design, tmp_path / "cached", backend="native")         # all from the cache
    assert compiled == [len(design.agents) * 3] * 2 + [0]
    assert len(list((tmp_path / "cache").glob("*.so"))) == len(design.agents) * 3
    for f in sorted(first.iterdir()):
        assert (again / f.name).read_bytes() == f.read_bytes(), f.name
        assert (cached / f.name).read_bytes() == f.read_bytes(), f.name
    # another source byte is another binary: a changed design does not take the old one
    changed = replace(design.agents[0], L=design.agents[0].L * 1.5)
    build_network(replace(design, agents=(changed, *design.agents[1:])), tmp_path / "other", backend="native")
    assert compiled[-1] == 1


def test_no_compiler_is_one_build_error(generated, tmp_path, monkeypatch):
    design = generated[0]
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(BuildError, match="no C compiler found"):
        build_network(design, tmp_path / "out", backend="native")
    assert not (tmp_path / "out").exists()
    with pytest.raises(BuildError, match="unknown backend"):
        build_network(design, tmp_path / "out", backend="fortran")


# --------------------------------------------------------------------------- refusals: fmi2Error

@pytest.fixture()
def open_native(native_network, tmp_path):
    opened = []

    def open_(name, tag=None):
        s = Slave(native_network("actuator") / f"{name}.fmu", tmp_path, tag)
        opened.append(s)
        return s

    yield open_
    for s in reversed(opened):
        s.close()


def expect_fmi2_error(slave, call, *words):
    from fmpy.fmi1 import FMICallException
    with pytest.raises(FMICallException) as info:
        call()
    assert info.value.status == ERROR, f"status {info.value.status}, expected fmi2Error"
    text = " ".join(slave.errors()).lower()
    for w in words:
        assert w.lower() in text, f"{w!r} not in the logged messages {slave.errors()}"


def test_refusals_are_fmi2_error_with_a_reason(open_native):
    p = open_native("agent1_plant").init()
    p.fmu.doStep(0.0, 0.01)
    p.set({"u[1]": float("nan")})
    expect_fmi2_error(p, lambda: p.fmu.doStep(0.01, 0.01), "u[1]", "nan")
    expect_fmi2_error(p, lambda: p.fmu.doStep(0.01, 0.01), "error state")
    p.fmu.reset()
    p.init()
    p.fmu.doStep(0.0, 0.01)  # reset: healthy again

    o = open_native("agent2_observer").init()
    o.set({"y3[2]": float("inf")})
    expect_fmi2_error(o, lambda: o.fmu.doStep(0.0, 0.01), "y3[2]", "inf")
    o = open_native("agent2_observer", "jth")   # a parameter no model can use: refused at its own set
    o.fmu.setupExperiment(startTime=0.0)
    o.fmu.enterInitializationMode()
    expect_fmi2_error(o, lambda: o.set({"J_th": float("nan")}), "fmi2SetReal: J_th = nan refused")
    o = open_native("agent2_observer", "budget")
    o.fmu.setupExperiment(startTime=0.0)
    o.fmu.enterInitializationMode()
    o.set({"max_mismatched_blocks": -1})
    expect_fmi2_error(o, o.fmu.exitInitializationMode, "max_mismatched_blocks must be >= 0")
    o = open_native("agent2_observer", "rule")
    o.fmu.setupExperiment(startTime=0.0)
    o.fmu.enterInitializationMode()
    o.set({"decision_rule": 2})
    expect_fmi2_error(o, o.fmu.exitInitializationMode, "decision_rule must be one of 0..1, got 2")
    o = open_native("agent2_observer", "t_skip")
    o.fmu.setupExperiment(startTime=0.0)
    o.fmu.enterInitializationMode()
    o.set({"t_skip": -3.0})
    expect_fmi2_error(o, o.fmu.exitInitializationMode, "t_skip = -3 refused: below its minimum 0")
    o = open_native("agent2_observer", "negative").init()   # J >= 0: a negative J_th would flag every step
    o.set({"J_th": -1.0})
    expect_fmi2_error(o, lambda: o.fmu.doStep(0.0, 0.01), "J_th = -1 refused: below its minimum 0")
    s = open_native("agent1_stimulus", "inf")
    s.fmu.setupExperiment(startTime=0.0)
    s.fmu.enterInitializationMode()
    expect_fmi2_error(s, lambda: s.set({"fault_start[1]": float("inf")}), "fault_start[1] = inf refused")

    for h in (0.0, -0.01, float("nan")):
        s = open_native("agent1_stimulus", f"h{h}").init()
        expect_fmi2_error(s, lambda: s.fmu.doStep(0.0, h), "step size")
    p = open_native("agent1_plant", "other step").init()
    expect_fmi2_error(p, lambda: p.fmu.doStep(0.0, 0.02), "built for the communication step 0.01")
    p = open_native("agent1_plant", "changing").init()
    p.fmu.doStep(0.0, 0.01)
    expect_fmi2_error(p, lambda: p.fmu.doStep(0.01, 0.02), "step size changed")
    p = open_native("agent3_plant", "gap").init()
    p.fmu.doStep(0.0, 0.01)
    expect_fmi2_error(p, lambda: p.fmu.doStep(0.05, 0.01), "expected t")
    s = open_native("agent3_stimulus", "order")
    expect_fmi2_error(s, lambda: s.fmu.doStep(0.0, 0.01), "before exitInitializationMode")
    o = open_native("agent3_observer", "fixed").init()
    expect_fmi2_error(o, lambda: o.set({"window": 2.0}), "fixed parameter window")
    o = open_native("agent3_observer", "tunable").init()
    o.set({"J_th": 0.5})
    o.fmu.doStep(0.0, 0.01)
    assert not o.errors()
    o = open_native("agent3_observer", "output").init()
    expect_fmi2_error(o, lambda: o.set({"J[1]": 0.5}), "output")
    expect_fmi2_error(o, lambda: o.fmu.getReal([10_000]), "unknown value reference")


def test_reset_restarts_a_native_plant_and_observer(open_native):
    p, o = open_native("agent2_plant"), open_native("agent2_observer")

    def run():
        p.init(noise_seed=4)
        o.init(J_th=0.01, t_skip=0.0)
        ys, js = [], []
        for k in range(120):
            y = p.get_vector("y", 2)
            for j in (2, 1, 3):
                o.set_vector(f"y{j}", y * (1.0 + 0.1 * j))
            p.fmu.doStep(k * 0.01, 0.01)
            o.fmu.doStep(k * 0.01, 0.01)
            ys.append(p.get_vector("y", 2))
            js.append(o.get_vector("J", 4))
        return np.array(ys), np.array(js)

    y1, j1 = run()
    p.fmu.reset()
    o.fmu.reset()
    y2, j2 = run()
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(j1, j2)
    assert np.ptp(y1) > 0 and j1.max() > 0


# --------------------------------------------------------------------------- other hosts, the CLI

def test_libcosim_runs_the_native_network_as_fmpy_does(native_network, paper_design):
    from masfdi.network import run_parameters
    from masfdi.orchestrator.libcosim_engine import run_network_libcosim
    from masfdi.orchestrator.master import run_network
    design = paper_design("actuator")
    params = run_parameters(design, seed=5, thresholds=PAPER_THRESHOLDS["actuator"])
    a = run_network(native_network("actuator"), stop_time=12.0, parameters=params)
    b = run_network_libcosim(native_network("actuator"), stop_time=12.0, parameters=params)
    for name in a.signals:
        np.testing.assert_array_equal(np.asarray(a.signals[name]), np.asarray(b.signals[name]), err_msg=name)
    assert np.max(a.signals["agent1_observer.decision"]) == 1


@pytest.mark.slow
def test_cli_builds_native_fmus_and_an_ssp_of_them(generated, tmp_path, monkeypatch):
    from masfdi.build_fmus.ssp import check_ssp
    from masfdi.cli import main
    from masfdi.design.synthesis import save_design
    design = generated[0]
    save_design(design, tmp_path / "d.json")
    monkeypatch.chdir(tmp_path)
    assert main(["build", "--design", "d.json", "--out", "fmus", "--backend", "native"]) == 0
    for fmu in sorted((tmp_path / "fmus").glob("*.fmu")):
        assert (tmp_path / "fmus" / fmu.name).read_bytes() == (generated[2] / fmu.name).read_bytes()
    assert main(["ssp", "--design", "d.json", "--out", "net.ssp", "--backend", "native", "--no-thresholds"]) == 0
    assert check_ssp(tmp_path / "net.ssp") == []
    with zipfile.ZipFile(tmp_path / "net.ssp") as zf:
        inner = [n for n in zf.namelist() if n.endswith("agent1_plant.fmu")]
        assert inner and "binaries/linux64/agent1_plant.so" in zipfile.ZipFile(
            io.BytesIO(zf.read(inner[0]))).namelist()


def test_sources_build_a_working_binary_on_their_own(native_network, tmp_path):
    """What PROPOSED_README tells another platform to do: compile the files of sources/buildDescription.xml."""
    from fmpy.model_description import read_build_description
    fmu = native_network("actuator") / "agent1_observer.fmu"
    config, = read_build_description(str(fmu), validate=True)  # against the FMI 3.0 schema
    files = [f for s in config.sourceFileSets for f in s.sourceFiles]
    assert files == native.sources("observer")
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(tmp_path / "fmu")
    so = tmp_path / "fmu" / "binaries" / "linux64" / "agent1_observer.so"
    so.unlink()
    subprocess.run([native.find_compiler(), "-std=c99", "-O2", "-fPIC", "-shared", "-I.", "-o", str(so), *files, "-lm"],
                   cwd=tmp_path / "fmu" / "sources", check=True)
    inputs = np.zeros(300, dtype=[("time", float), ("y1[1]", float), ("y2[1]", float)])
    inputs["time"] = np.arange(300) * 0.01
    inputs["y1[1]"] = np.sin(inputs["time"])
    inputs["y2[1]"] = 0.3
    kwargs = dict(stop_time=2.9, step_size=0.01, output_interval=0.01, input=inputs, output=["J[1]", "xhat[1]"],
                  start_values={"t_skip": 0.0})
    rebuilt = simulate_fmu(str(tmp_path / "fmu"), **kwargs)
    shipped = simulate_fmu(str(fmu), **kwargs)
    assert np.ptp(shipped["J[1]"]) > 0
    np.testing.assert_array_equal(rebuilt["J[1]"], shipped["J[1]"])
    np.testing.assert_array_equal(rebuilt["xhat[1]"], shipped["xhat[1]"])


def test_fmus_simulated_by_fmpy_after_a_run_log_safely(native_network):
    # fmpy's logger proxy is process-wide: after a masfdi run, an FMU that fmpy simulates on its own and
    # that logs (a native FMU logs whatever loggingOn, here a refused step) must reach fmpy's printer,
    # not the run's freed callback (which crashed the process with an illegal instruction).
    net = native_network("actuator")
    code = (f"import os\nfrom masfdi.orchestrator.master import run_network\n"
            f"run_network({str(net)!r}, stop_time=0.05)\n"
            "from fmpy import simulate_fmu\n"
            "try:\n"
            f"    simulate_fmu({str(net / 'agent1_plant.fmu')!r}, stop_time=1.0, output_interval=0.03)\n"
            "except Exception as exc:\n"
            "    print('refused:', exc, flush=True)\n"
            "os._exit(0)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "refused:" in proc.stdout and "built for the communication step 0.01 s" in proc.stdout, proc.stdout


def test_calls_out_of_the_fmi_sequence_are_fmi2_error(open_native):
    """Found: terminate before initialisation answered fmi2OK."""
    s = open_native("agent1_stimulus", "twice")
    s.fmu.setupExperiment(startTime=0.0)
    s.fmu.enterInitializationMode()
    expect_fmi2_error(s, s.fmu.enterInitializationMode, "enterInitializationMode called twice")
    s = open_native("agent1_stimulus", "early")
    s.fmu.setupExperiment(startTime=0.0)
    expect_fmi2_error(s, s.fmu.terminate, "terminate called before exitInitializationMode")
    o = open_native("agent2_observer", "initialising")
    o.fmu.setupExperiment(startTime=0.0)
    o.fmu.enterInitializationMode()
    expect_fmi2_error(o, o.fmu.terminate, "terminate called before exitInitializationMode")
    p = open_native("agent1_plant", "in order").init()
    p.fmu.doStep(0.0, 0.01)
    p.fmu.terminate()
    assert p.errors() == []
