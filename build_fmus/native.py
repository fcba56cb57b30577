"""Native backend: the same stimulus, plant and observer FMUs with generated C instead of Python.

``write_native_fmus(kit, components, out_dir, staging, step, compiler, describe)`` writes one FMI 2.0
Co-Simulation FMU per component whose ``binaries/linux64/<id>.so`` is compiled here with the system C
compiler (one compiler per CPU at a time) from the sources it carries under ``sources/``:

* ``masfdi_fmi2.c`` (FMI life cycle, get/set, refusals as fmi2Error with the reason on the logger),
  ``masfdi_<role>.c`` (the model, a transcription of ``fmus/masfdi_<role>.py``), ``masfdi_rng.c``
  (numpy's SeedSequence, PCG64 and double ziggurat, so the noise is numpy's stream bit for bit), the
  FMI 2.0 headers and ``model.h``, generated per FMU.
* ``model.h`` holds everything data-dependent as constants: the variables (value reference -> type,
  causality, start value, name) and the matrices. Baking them in rather than reading
  ``resources/*.json`` keeps the C free of a JSON parser and of file I/O (the FMU needs no resource
  location), and the sources under ``sources/`` build the same binary anywhere.
* Φ and Γ (plant and observer) are ``masfdi.runtime.zoh`` of the same matrices, computed here for the
  network's step and written with ``repr`` (exact), the values the pythonfmu FMU computes at its first
  step; so a native plant or observer accepts only that step (the pythonfmu plant takes any constant
  step dividing the noise correlation time).

The model description is the pythonfmu FMU's of the same role and data (same variables, value
references, descriptions, start values, causality, units, default experiment) with its CoSimulation
element replaced (no execution tool needed, ``<SourceFiles>``) and its own GUID.
"""
from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import subprocess
import uuid
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pythonfmu

from masfdi import runtime as _runtime
from masfdi.contract import split_episode
from masfdi.errors import BuildError, shown
from masfdi.files import ZIP_DATE, json_bytes

C_DIR = Path(__file__).resolve().parent / "native_c"
HEADERS = ("masfdi_fmu.h", "fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
# An FMI 3.0 FMU has its own interface layer and headers; the model keeps FMI 2.0's status type (same values).
HEADERS3 = ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")
FMI_VERSIONS = (2, 3)
BINARIES = {2: "binaries/linux64", 3: "binaries/x86_64-linux"}
# numpy's generator and its tables (and their licence) go only into the FMUs that draw noise (draws_noise).
NOISE_FILES = ("masfdi_rng.h", "ziggurat_constants.h", "LICENSE-numpy-random.md")
# -ffile-prefix-map and no -g: nothing of the build directory ends up in the binary.
# Only the fmi2* functions are exported (FMI2_Export) and bound inside the library (-Bsymbolic), so two
# native FMUs in one process never resolve each other's model_do_step.
CFLAGS = ("-std=c99", "-O2", "-Werror=implicit-function-declaration", "-fPIC", "-shared", "-fvisibility=hidden",
          "-Wl,-Bsymbolic", "-ffile-prefix-map=.=.", "-Wl,--build-id=none", "-Wl,-soname,{soname}")
GENERATION_TOOL = f"masfdi native backend (generated C; variables as PythonFMU {pythonfmu.__version__})"


def find_compiler() -> str:
    """The C compiler to use: $CC, else cc, else gcc."""
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
    raise BuildError("native backend", "compiler", "no C compiler found (looked for $CC, cc and gcc); "
                           "install one (e.g. apt-get install gcc) or build with --backend pythonfmu")


def draws_noise(role: str, data: dict) -> bool:
    """Whether the FMU draws numpy's noise: every plant (its internal noise), and the stimulus of an agent
    whose plant is the user's FMU (it makes that plant's disturbance)."""
    return role == "plant" or (role == "stimulus" and "noise" in data)


def sources(role: str, fmi: int = 2, noise: bool | None = None) -> list[str]:
    """The C files of a role's FMU, in compile order (``noise``: :func:`draws_noise`, by default a plant's)."""
    noise = role == "plant" if noise is None else noise
    return [f"masfdi_fmi{fmi}.c", "masfdi_instance.c", *(["masfdi_rng.c"] if noise else []), f"masfdi_{role}.c"]


def _files(role: str, fmi: int = 2, noise: bool | None = None) -> tuple[str, ...]:
    """Every file copied from native_c/ into the FMU's sources/."""
    noise = role == "plant" if noise is None else noise
    return (*sources(role, fmi, noise), *HEADERS, *(HEADERS3 if fmi == 3 else ()), *(NOISE_FILES if noise else ()))


# --------------------------------------------------------------------------- model.h

def _c_double(x: float) -> str:
    x = float(x)
    if not np.isfinite(x):
        raise BuildError("native backend", "constants", f"a constant is {shown(x)}; only finite numbers can be baked in")
    return repr(x)


def _array(ctype: str, name: str, values) -> str:
    values = list(values)
    body = ", ".join(values) if values else "0"
    return f"static const {ctype} {name}[{max(1, len(values))}] = {{{body}}};\n"


def _matrix(name: str, M) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    rows, cols = M.shape
    body = ",\n    ".join("{" + (", ".join(_c_double(v) for v in row) if cols else "0") + "}" for row in M) or "{0}"
    return f"static const double {name}[{max(1, rows)}][{max(1, cols)}] = {{\n    {body}}};\n"


_GROUP = re.compile(r"^([A-Za-z_][A-Za-z_0-9]*)(\[[0-9,]+\])?$")


def _variables(instance) -> list[dict]:
    out = []
    for vr, var in sorted(instance.vars.items()):
        if var.causality == pythonfmu.Fmi2Causality.output:
            caus = "o"
        elif var.causality == pythonfmu.Fmi2Causality.input:
            caus = "i"
        elif var.variability == pythonfmu.Fmi2Variability.tunable:
            caus = "t"
        else:
            caus = "f"
        kind = {"Real": "R", "Integer": "I", "Boolean": "B"}[type(var).__name__]
        out.append({"vr": vr, "name": var.name, "type": kind, "caus": caus, "start": float(var.getter())})
    if [v["vr"] for v in out] != list(range(len(out))):
        raise BuildError("native backend", "value references", "pythonfmu's value references are not 0..n-1")
    return out


def _groups(variables) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for v in variables:
        match = _GROUP.match(v["name"])
        if not match:
            raise BuildError("native backend", "variables", f"variable name {v['name']!r} is not of the form name[i]")
        vector, e = split_episode(match.group(1))
        groups.setdefault(vector if e is not None else match.group(1), []).append(v["vr"])
    return groups


def _plant_constants(data, step, groups) -> str:
    A, B, Bf, Bd = (np.array(data[k], dtype=float) for k in ("A", "B", "Bf", "Bd"))
    Phi, Gamma = _runtime.zoh(A, np.hstack([B, Bf, Bd]), step)
    C, Df, Dd = (np.array(data[k], dtype=float) for k in ("C", "Df", "Dd"))
    n, ny = A.shape[0], C.shape[0]
    return (f"#define NX {n}\n#define NU {B.shape[1]}\n#define NF {Bf.shape[1]}\n#define ND {Bd.shape[1]}\n"
            f"#define NY {ny}\n"
            + _matrix("PLANT_PHI", Phi) + _matrix("PLANT_GAMMA", Gamma.reshape(n, -1))
            + _matrix("PLANT_C", C) + _matrix("PLANT_DF", Df.reshape(ny, -1)) + _matrix("PLANT_DD", Dd.reshape(ny, -1)))


def _stimulus_constants(data, step, groups) -> str:
    feeds = [[groups[g][int(k)] for g, k in p["channels"]] for p in data.get("plant_inputs", [])]
    first = np.cumsum([0] + [len(f) for f in feeds])
    noise = data.get("noise")
    return (f"#define NU {int(data['nu'])}\n#define NF {int(data['nf'])}\n#define NE {len(data['episodes'])}\n"
            f"#define STIMULUS_NOISE {int(bool(noise))}\n#define ND {int(noise['nd']) if noise else 0}\n"
            f"#define STIMULUS_U_INPUT {int(bool(data.get('u_input')))}\n"
            f"#define NPLANT_INPUTS {len(feeds)}\n"
            + _array("int", "PLANT_INPUT_FIRST", map(str, first))
            + _array("unsigned", "PLANT_INPUT_VR", (str(vr) for f in feeds for vr in f)))


def _observer_constants(data, step, groups) -> str:
    A, Bu, C, L = (np.array(data[k], dtype=float) for k in ("A", "Bu", "C", "L"))
    Phi, Gamma = _runtime.zoh(A - L @ C, np.hstack([Bu, L]), step)
    off_Phi, off_Gamma = _runtime.zoh(A, Bu, step)
    members = [int(j) for j in data["members"]]
    own, neighbors = members[0], members[1:]
    nb_members = [[int(m) for m in data["neighbor_members"][str(j)]] for j in neighbors]
    width = max(len(m) for m in nb_members)
    block0 = np.cumsum([0] + [len(m) - 1 for m in nb_members])[:-1]
    candidates = sorted({own, *neighbors, *(k for ms in nb_members for k in ms)})
    y_nb = [vr for j in neighbors for vr in groups[f"y{j}"]]
    u_all = [vr for j in members for vr in groups.get(f"u{j}", [])]
    flags = [vr for j in neighbors for vr in groups.get(f"flags{j}", [])]
    inputs = [vr for j in members for vr in groups[f"y{j}"]] + u_all + flags
    nz = C.shape[0]
    text = (f"#define NX {A.shape[0]}\n#define NZ {nz}\n#define NY {int(data['ny'])}\n#define NUALL {len(u_all)}\n"
            f"#define NFLAGS {len(flags)}\n#define NMEMBERS {len(members)}\n#define NCANDIDATES {len(candidates)}\n"
            f"#define NINPUTS {len(inputs)}\n"
            + _array("int", "MEMBERS", map(str, members))
            + _array("int", "NB_NMEMBERS", (str(len(m)) for m in nb_members))
            + _array("int", "NB_BLOCK0", map(str, block0))
            + f"static const int NB_MEMBERS[{len(nb_members)}][{width}] = {{"
            + ", ".join("{" + ", ".join(str(k) for k in m + [0] * (width - len(m))) + "}" for m in nb_members) + "};\n"
            + _array("int", "CANDIDATES", map(str, candidates))
            + _array("unsigned", "VR_Y_OWN", map(str, groups[f"y{own}"]))
            + _array("unsigned", "VR_Y_NB", map(str, y_nb))
            + _array("unsigned", "VR_U_ALL", map(str, u_all))
            + _array("unsigned", "VR_FLAGS", map(str, flags))
            + _array("unsigned", "VR_INPUTS", map(str, inputs))
            + _matrix("OBS_PHI", Phi) + _matrix("OBS_GAMMA", Gamma) + _matrix("OBS_C", C)
            # the offset model's x_m (masfdi.runtime.Absorber): the design model driven by the members' u alone
            + _matrix("OFF_PHI", off_Phi) + _matrix("OFF_GAMMA", off_Gamma.reshape(A.shape[0], -1)))
    if len(y_nb) != nz:
        raise BuildError("native backend", f"agent {own}", f"the observer has {len(y_nb)} neighbour outputs "
                               f"for {nz} residuals")
    return text


# Variable groups the C of each role uses: declared (possibly empty) even when the FMU has none.
ROLE_GROUPS = {
    "stimulus": ("u_amplitude", "u_step_time", "u_step_amplitude", "fault_start", "fault_stop", "fault_amplitude",
                 "noise_power", "noise_correlation_time", "noise_seed", "u_in", "u", "f", "d", "plant_input"),
    "plant": ("x0", "internal_noise", "noise_power", "noise_correlation_time", "noise_seed", "u", "f", "d", "y", "x"),
    "observer": ("J_th", "window", "t_skip", "confirm_time", "max_mismatched_blocks", "decision_rule", "xhat0",
                 "xhat", "r", "J", "flag", "decision", "offset_gain", "threshold_slope"),
}
ROLE_CONSTANTS = {"stimulus": _stimulus_constants, "plant": _plant_constants, "observer": _observer_constants}


def fmi3_variables(variables: list[dict]) -> list[dict]:
    """The FMI 3.0 variables of an FMU whose FMI 2.0 scalars are ``variables``: every ``name[i]`` /
    ``name[i,j]`` group becomes one array (row-major, dimensions from the largest index), the others
    stay scalars; value references 0, 1, ... in the order of each group's first scalar."""
    groups: dict[str, list] = {}
    for v in variables:
        match = _GROUP.match(v["name"])
        index = tuple(int(i) for i in match.group(2)[1:-1].split(",")) if match.group(2) else ()
        groups.setdefault(match.group(1), []).append((index, v))
    out = []
    for name, members in groups.items():
        members.sort(key=lambda m: m[0])
        dims = tuple(max(m[0][a] for m in members) for a in range(len(members[0][0])))
        if len(members) != int(np.prod(dims)) or any(len(m[0]) != len(dims) for m in members):
            raise BuildError("native backend", "variables", f"{name}: its elements are not a full array")
        first = members[0][1]
        if any((m[1]["type"], m[1]["caus"]) != (first["type"], first["caus"]) for m in members):
            raise BuildError("native backend", "variables", f"{name}: its elements differ in type or causality")
        out.append({"vr": len(out), "name": name, "type": first["type"], "caus": first["caus"], "dims": dims,
                    "scalars": [m[1]["vr"] for m in members], "names": [m[1]["name"] for m in members]})
    return out


def _fmi3_tables(variables: list[dict]) -> str:
    v3 = fmi3_variables(variables)
    offsets = np.cumsum([0] + [len(v["scalars"]) for v in v3])
    return (f"#define NV3 {len(v3)}\n#define VR3_TIME {len(v3)}\n"
            + _array("char", "V3_TYPE", (f"'{v['type']}'" for v in v3))
            + _array("char", "V3_CAUSALITY", (f"'{v['caus']}'" for v in v3))
            + _array("char *const", "V3_NAME", (f'"{v["name"]}"' for v in v3))
            + _array("unsigned", "V3_OFFSET", map(str, offsets))
            + _array("unsigned", "V3_SCALARS", (str(vr) for v in v3 for vr in v["scalars"])))


def model_header(role: str, data: dict, step: float, variables: list[dict], guid: str, fmi: int = 2) -> str:
    groups = _groups(variables)
    name = f"agent{int(data['agent'])}_{role}"
    lines = [f"/* Generated by build_fmus/native.py for {name}: the variables of the FMU (by value",
             " * reference, as in modelDescription.xml) and the model's constants. Do not edit. */",
             "#ifndef MASFDI_MODEL_H", "#define MASFDI_MODEL_H",
             f'#define MODEL_IDENTIFIER "{name}"', f'#define MODEL_GUID "{guid}"',
             f"#define AGENT {int(data['agent'])}", f"#define STEP {_c_double(step)}",
             f"#define NVARS {len(variables)}", ""]
    text = "\n".join(lines)
    text += _array("char", "VAR_TYPE", (f"'{v['type']}'" for v in variables))
    text += _array("char", "VAR_CAUSALITY", (f"'{v['caus']}'" for v in variables))
    text += _array("double", "VAR_START", (_c_double(v["start"]) for v in variables))
    text += _array("char *const", "VAR_NAME", (f'"{v["name"]}"' for v in variables))
    for group in ROLE_GROUPS[role]:
        groups.setdefault(group, [])
    for group, vrs in groups.items():
        text += _array("unsigned", f"VR_{group}", map(str, vrs))
    text += ROLE_CONSTANTS[role](data, step, groups)
    if fmi == 3:
        text += _fmi3_tables(variables)
    return text + "#endif\n"


# --------------------------------------------------------------------------- the FMU

def _guid(role: str, data_bytes: bytes, step: float, fmi: int = 2, noise: bool | None = None) -> str:
    h = hashlib.sha256(b"masfdi-native/1" if fmi == 2 else b"masfdi-native-fmi3/1")
    for name in _files(role, fmi, noise):
        h.update(hashlib.sha256((C_DIR / name).read_bytes()).digest())
    h.update(hashlib.sha256(data_bytes).digest())
    h.update(repr(float(step)).encode())
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def _build_description(model_identifier: str, role: str, fmi: int = 2, noise: bool | None = None) -> bytes:
    root = ET.Element("fmiBuildDescription", fmiVersion="3.0")
    config = ET.SubElement(root, "BuildConfiguration", modelIdentifier=model_identifier)
    files = ET.SubElement(config, "SourceFileSet", language="C99")
    for name in sources(role, fmi, noise):
        ET.SubElement(files, "SourceFile", name=name)
    ET.SubElement(config, "Library", name="m")
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _native_description(xml: bytes, role: str, guid: str, noise: bool | None = None) -> bytes:
    root = ET.fromstring(xml)
    root.set("guid", guid)
    root.set("generationTool", GENERATION_TOOL)
    old = root.find("CoSimulation")
    cs = ET.Element("CoSimulation", {
        "modelIdentifier": old.get("modelIdentifier"),
        "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": old.get("canHandleVariableCommunicationStepSize"),
        "canInterpolateInputs": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "false",
        "canGetAndSetFMUstate": "false",
        "canSerializeFMUstate": "false",
        "providesDirectionalDerivative": "false",
    })
    files = ET.SubElement(cs, "SourceFiles")
    for name in sources(role, 2, noise):
        ET.SubElement(files, "File", name=name)
    root.insert(list(root).index(old), cs)
    root.remove(old)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


_FMI3_TYPES = {"R": "Float64", "I": "Int32", "B": "Boolean"}


def _array_description(texts: list[str]) -> str:
    """One description for an array from its elements': the words that change from the first element to
    the last become i, j (a vector's "state 1" ... "state 9" is "state i")."""
    first, last = texts[0].split(" "), texts[-1].split(" ")
    if len(texts) == 1 or len(first) != len(last):
        return texts[0]
    letters = iter("ijkl")
    return " ".join(a if a == b else next(letters, "n") for a, b in zip(first, last))


def fmi3_description(xml2: bytes, variables: list[dict]) -> bytes:
    """The FMI 3.0 modelDescription.xml of a native FMU from its FMI 2.0 one: the same variables as
    arrays (:func:`fmi3_variables`; Real -> Float64, Integer -> Int32), an independent ``time``, the
    same units, log categories and default experiment; no event mode, no FMU state."""
    root2 = ET.fromstring(xml2)
    scalars = {sv.get("name"): sv for sv in root2.find("ModelVariables")}
    cs2 = root2.find("CoSimulation")
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "3.0", "modelName": root2.get("modelName"), "instantiationToken": root2.get("guid"),
        "description": root2.get("description", ""), "generationTool": root2.get("generationTool"),
        "variableNamingConvention": "structured"})
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": cs2.get("modelIdentifier"), "needsExecutionTool": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canGetAndSetFMUState": "false",
        "canSerializeFMUState": "false", "providesDirectionalDerivatives": "false",
        "providesAdjointDerivatives": "false", "providesPerElementDependencies": "false",
        "canHandleVariableCommunicationStepSize": cs2.get("canHandleVariableCommunicationStepSize"),
        "hasEventMode": "false", "providesIntermediateUpdate": "false", "canReturnEarlyAfterIntermediateUpdate": "false"})
    for tag in ("UnitDefinitions", "LogCategories", "DefaultExperiment"):
        el = root2.find(tag)
        if el is not None:
            root.append(el)
    mv = ET.SubElement(root, "ModelVariables")
    v3 = fmi3_variables(variables)
    ET.SubElement(mv, "Float64", {"name": "time", "valueReference": str(len(v3)), "causality": "independent",
                                  "variability": "continuous", "description": "simulation time"})
    outputs = []
    for v in v3:
        elements = [scalars[n] for n in v["names"]]
        sv = elements[0]
        typed = next(iter(sv))
        attrs = {"name": v["name"], "valueReference": str(v["vr"]),
                 "description": _array_description([e.get("description", "") for e in elements]),
                 "causality": sv.get("causality"), "variability": sv.get("variability")}
        if sv.get("initial"):
            attrs["initial"] = sv.get("initial")
        starts = [next(iter(e)).get("start") for e in elements]
        if all(x is not None for x in starts):
            attrs["start"] = " ".join(starts)
        if typed.get("unit"):
            attrs["unit"] = typed.get("unit")
        var = ET.SubElement(mv, _FMI3_TYPES[v["type"]], attrs)
        for d in v["dims"]:
            ET.SubElement(var, "Dimension", {"start": str(d)})
        if v["caus"] == "o":
            outputs.append(v["vr"])
    ms = ET.SubElement(root, "ModelStructure")
    for vr in outputs:
        ET.SubElement(ms, "Output", {"valueReference": str(vr)})
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _compile_command(role: str, model_identifier: str, compiler: str, fmi: int = 2,
                     noise: bool | None = None) -> list[str]:
    flags = [f.format(soname=f"{model_identifier}.so") for f in CFLAGS]
    return [compiler, *flags, "-I.", "-o", f"{model_identifier}.so", *sources(role, fmi, noise), "-lm"]


# A folder of compiled binaries keyed by what went into them (compiler, flags, every source byte): a
# rebuild of the same FMU (a run's fault network after its calibration network, the test suite's many
# builds of one design) takes its binary from there instead of from the compiler. The builds are
# reproducible (fixed locale, relative paths, no build id), so a cached binary is the byte-identical one
# the compiler would give. Unset or empty: every build compiles.
CACHE_VARIABLE = "MASFDI_NATIVE_CACHE"


@functools.lru_cache(maxsize=None)
def _compiler_identity(compiler: str) -> bytes:
    """What names the compiler in a cache key: its resolved path and its version banner."""
    path = shutil.which(compiler) or compiler
    try:
        banner = subprocess.run([path, "--version"], capture_output=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        banner = b""
    return os.path.realpath(path).encode() + b"\0" + banner


def _cache_key(job: dict, compiler: str) -> str:
    digest = hashlib.sha256(_compiler_identity(compiler))
    for part in _compile_command(job["role"], job["id"], compiler, job["fmi"], job["noise"]):
        digest.update(b"\0" + part.encode())
    for name in sorted(job["files"]):
        digest.update(b"\0" + name.encode() + b"\0" + hashlib.sha256(job["files"][name]).digest())
    return digest.hexdigest()


def _compile_all(jobs: list[dict], compiler: str) -> list[bytes]:
    """The binaries of every job's sources in job order: from the compile cache where it holds them, the
    others compiled (at most one compiler per CPU at a time) and put into it."""
    folder = os.environ.get(CACHE_VARIABLE)
    if not folder:
        return _compile(jobs, compiler)
    cache = Path(folder)
    keys = [_cache_key(job, compiler) for job in jobs]
    binaries = {}
    for key in keys:
        try:
            binaries[key] = (cache / f"{key}.so").read_bytes()
        except OSError:
            pass
    missing = {key: job for key, job in zip(keys, jobs) if key not in binaries}
    for key, blob in zip(missing, _compile(list(missing.values()), compiler)):
        binaries[key] = blob
        try:   # written beside and renamed: a reader never sees half a binary
            cache.mkdir(parents=True, exist_ok=True)
            part = cache / f".{key}.{os.getpid()}.part"
            part.write_bytes(blob)
            os.replace(part, cache / f"{key}.so")
        except OSError:   # a cache that cannot be written only costs the next build its compile
            pass
    return [binaries[key] for key in keys]


def _compile(jobs: list[dict], compiler: str) -> list[bytes]:
    """Compile every job's sources (at most one compiler per CPU at a time); the binaries in job order."""
    if not jobs:
        return []
    # A fixed locale and relative paths: the same sources give the same binary.
    env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "315532800"}
    width = max(1, min(len(jobs), os.cpu_count() or 1))
    pending, running = list(jobs), []
    try:
        while pending or running:
            while pending and len(running) < width:
                job = pending.pop(0)
                running.append((job, subprocess.Popen(
                    _compile_command(job["role"], job["id"], compiler, job["fmi"], job["noise"]), cwd=job["src"], env=env,
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
            job, proc = running.pop(0)
            _, err = proc.communicate()
            if proc.returncode != 0:
                lines = err.strip().splitlines() or ["(no message)"]
                first = next((line for line in lines if "error" in line), lines[0])
                raise BuildError("native backend", job["id"], f"{Path(compiler).name} failed: {first}")
    finally:
        for _, proc in running:  # after a failure: stop the others
            proc.kill()
            proc.wait()
    return [(job["src"] / f"{job['id']}.so").read_bytes() for job in jobs]


def _prepare(kit, role: str, data: dict, staging: Path, step: float, describe, fmi: int = 2) -> dict:
    """Model description and sources of one FMU, written under ``staging/sources``."""
    resource_name = kit.resource_names[role]
    noise = draws_noise(role, data)
    guid = _guid(role, json_bytes(data), step, fmi, noise)
    data = dict(data, guid=guid)
    staging.mkdir(parents=True, exist_ok=True)
    (staging / resource_name).write_bytes(json_bytes(data))
    instance = kit.slave_class(role)(instance_name="masfdi-builder", resources=str(staging))
    files = {name: (C_DIR / name).read_bytes() for name in _files(role, fmi, noise)}
    variables = _variables(instance)
    files["model.h"] = model_header(role, data, step, variables, guid, fmi).encode()
    src = staging / "sources"
    src.mkdir(exist_ok=True)
    for name, blob in files.items():
        (src / name).write_bytes(blob)
    xml = _native_description(describe(instance), role, guid, noise)
    if fmi == 3:
        xml = fmi3_description(xml, variables)
    return {"role": role, "id": instance.modelName, "src": src, "files": files, "description": xml, "fmi": fmi,
            "noise": noise}


def write_native_fmus(kit, components: dict, out_dir: Path, staging: Path, step: float, compiler: str,
                      describe, fmi: int = 2) -> None:
    """``out_dir/<name>.fmu`` for every component ``{name: (role, data)}``. ``kit`` and ``describe`` are the
    builder's (the pythonfmu slave class of a role and its model description), so the variables are the
    pythonfmu FMU's."""
    jobs = [(name, _prepare(kit, role, data, staging / name, step, describe, fmi))
            for name, (role, data) in components.items()]
    binaries = _compile_all([job for _, job in jobs], compiler)
    for (name, job), binary in zip(jobs, binaries):
        members = [("modelDescription.xml", job["description"]), (f"{BINARIES[fmi]}/{job['id']}.so", binary),
                   ("sources/buildDescription.xml", _build_description(job["id"], job["role"], fmi, job["noise"]))]
        members += [(f"sources/{file}", blob) for file, blob in job["files"].items()]
        with zipfile.ZipFile(out_dir / f"{name}.fmu", "w") as zf:
            for arcname, blob in sorted(members):
                info = zipfile.ZipInfo(arcname, date_time=ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = (0o755 if arcname.endswith(".so") else 0o644) << 16
                info.create_system = 3
                zf.writestr(info, blob, compresslevel=6)


def write_network(kit, components: dict, out: Path, staging: Path, *, step: float, fmi: int, prepared,
                  model_description) -> None:
    """The native backend (masfdi.build_fmus.backends): ``prepared`` is :func:`find_compiler`'s compiler."""
    write_native_fmus(kit, components, out, staging, step, prepared, model_description, fmi)
