"""pythonfmu's export library (the FMU binary), compiled here from its source with a teardown fix.

pythonfmu 0.7's prebuilt ``libpythonfmu-export.so`` corrupts the heap when the process exits: on
Linux ``PySlaveInstance.cpp`` tears its interpreter state down twice. The global
``std::shared_ptr<PyState> pyState`` is destroyed by its C++ static destructor (an exit handler,
registered with ``__cxa_atexit``), which finalizes Python and frees the shared_ptr's control block;
then the ELF destructor ``onLibraryUnload`` (run later, by ``_dl_fini``) assigns ``nullptr`` to that
destroyed shared_ptr and so decrements the use count inside the freed block. That write lands on
glibc's free-list pointer when the block sits in an unsorted bin (after the many frees of
finalizing numpy, it does): the next ``free`` aborts with "free(): corrupted unsorted chunks".
The fix drops the ELF destructor on Linux, which leaves one teardown, the static destructor's.
(The library is never unloaded before exit anyway: its STB_GNU_UNIQUE symbols make it
RTLD_NODELETE, so dlclose does not run its destructors.)

Two more patches make the FMI surface say what the FMUs do: a set the slave refused (it returns False,
having logged why) returns fmi2Error from that call instead of fmi2OK, and the FMU-state functions,
which every masfdi FMU declares unsupported (canGetAndSetFMUstate=false), return fmi2Error instead of
fmi2OK with a copy of the Python variables. Where this library cannot be compiled, pythonfmu's own
answers fmi2OK there, and the slaves still log the refusal at the call.

The sources under ``pythonfmu_export/`` are PythonFMU's native sources (MIT licence, see
``pythonfmu_export/LICENSE``) as of NTNU-IHB/PythonFMU commit 6e6f489 (2025-07-03, version 0.7.0),
unmodified; :data:`PATCHES` is applied at build time. The result is cached by a hash of sources,
patches, flags, compiler and Python headers, so a build compiles once per machine.
"""
from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import warnings
from pathlib import Path

from masfdi.errors import ExportLibraryError
from masfdi.files import scratch

SOURCE_DIR = Path(__file__).resolve().parent / "pythonfmu_export"
LIBRARY_NAME = "libpythonfmu-export.so"
SOURCES = ("pythonfmu/fmi2.cpp", "pythonfmu/PySlaveInstance.cpp")
# As upstream's CMake build with the stable ABI (Py_LIMITED_API); relative paths, so the build
# directory leaves no trace in the binary and the same inputs give the same bytes.
FLAGS = ("-std=c++17", "-O2", "-fPIC", "-shared", "-pthread", "-DPy_LIMITED_API", "-I.")

# The end of every pythonfmu FMI function after its one call into the slave.
_HANDLERS = ("        return fmi2OK;\n"
             "    } catch (const pythonfmu::fatal_error& e) {\n"
             "        component->logger->log(fmi2Fatal, e.what());\n"
             "        return fmi2Fatal;\n"
             "    } catch (const std::exception& e) {\n"
             "        component->logger->log(fmi2Error, e.what());\n"
             "        return fmi2Error;\n"
             "    }\n")

def _refused(label: str, function: str) -> tuple[str, str, str]:
    """The patch that makes ``function`` answer fmi2Error when the slave's method returns False
    (see _REFUSED in :data:`PATCHES`); ``label``: the call's name in pythonfmu's error text."""
    upstream = (f"                handle_py_exception(\"[{label}] PyObject_CallMethod\", gilState);\n"
                "            }\n"
                "            Py_DECREF(f);\n"
                "            clearLogBuffer();\n")
    return ("pythonfmu/PySlaveInstance.cpp", upstream,
            upstream.replace("            Py_DECREF(f);\n",
                             "            const bool refused = f == Py_False;  // masfdi patch: see _REFUSED\n"
                             "            Py_DECREF(f);\n")
            + "            if (refused) {\n"
              "                PyGILState_Release(gilState);\n"
              f"                throw std::runtime_error(\"{function} refused\");\n"
              "            }\n")


# (file, exact upstream text, replacement): each must match exactly once.
PATCHES = (
    ("pythonfmu/PySlaveInstance.cpp",
     "#elif defined(__linux__)\n"
     "__attribute__((destructor)) void onLibraryUnload()\n"
     "{\n"
     "    finalizePythonInterpreter();\n"
     "}\n",
     "#elif defined(__linux__)\n"
     "// masfdi patch: no ELF destructor on Linux. The static destructor of pyState (an exit handler)\n"
     "// already finalizes Python and frees the shared_ptr's control block; onLibraryUnload ran after\n"
     "// it, from _dl_fini, and its `pyState = nullptr` decremented the use count inside that freed\n"
     "// block, corrupting the heap (\"free(): corrupted unsorted chunks\" at exit, PythonFMU#228).\n"),
) + (
    # _REFUSED: pythonfmu ignores what a slave's set_real/..., enter_initialization_mode,
    # exit_initialization_mode and terminate return and answers fmi2OK unless it raises, and a raised
    # exception is fmi2Fatal and corrupts the host (fmus/masfdi_slave.py). A masfdi slave returns False
    # from a call it refused (having logged why: a set naming the variable and the value, a call out of
    # the FMI sequence): the patched wrapper forwards that message and returns fmi2Error from that call.
    *(_refused(label, function) for label, function in (
        ("setReal", "fmi2SetReal"), ("setInteger", "fmi2SetInteger"), ("setBoolean", "fmi2SetBoolean"),
        ("setString", "fmi2SetString"), ("enterInitializationMode", "fmi2EnterInitializationMode"),
        ("exitInitializationMode", "fmi2ExitInitializationMode"), ("terminate", "fmi2Terminate"))),
    # _NO_STATE: pythonfmu's state functions answer fmi2OK with a copy of the Python variables although
    # every masfdi FMU declares canGetAndSetFMUstate=false (and could not restore its model state from
    # them): a host must get fmi2Error, as from the native FMUs (native_c/masfdi_fmi2.c).
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        component->slave->GetFMUstate(*state);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2GetFMUstate is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        component->slave->SetFMUstate(state);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2SetFMUstate is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        component->slave->FreeFMUstate(*state);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2FreeFMUstate is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        *size = component->slave->SerializedFMUstateSize(state);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2SerializedFMUstateSize is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        component->slave->SerializeFMUstate(state, bytes, size);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2SerializeFMUstate is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
    ("pythonfmu/fmi2.cpp",
     "    try {\n"
     "        component->slave->DeSerializeFMUstate(bytes, size, *state);\n" + _HANDLERS,
     "    // masfdi patch: see _NO_STATE\n"
     "    component->logger->log(fmi2Error, \"logStatusError\", \"fmi2DeSerializeFMUstate is not supported by this FMU \"\n"
     "        \"(its model description says canGetAndSetFMUstate=false)\");\n"
     "    return fmi2Error;\n"),
)


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "masfdi" / "pythonfmu-export"


def patched_sources() -> dict[str, bytes]:
    """``{relative path: content}`` of the sources to compile, with :data:`PATCHES` applied."""
    files = {p.relative_to(SOURCE_DIR).as_posix(): p.read_bytes()
             for p in sorted(SOURCE_DIR.rglob("*")) if p.is_file() and p.suffix in (".cpp", ".hpp", ".h")}
    for name, old, new in PATCHES:
        text = files[name].decode("utf-8")
        if text.count(old) != 1:
            raise ExportLibraryError(f"{SOURCE_DIR / name}: the patch does not match the vendored source")
        files[name] = text.replace(old, new).encode("utf-8")
    return files


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx:
        raise ExportLibraryError("no C++ compiler (c++ or g++ on PATH, or CXX)")
    return cxx


def _python_include() -> Path:
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").is_file():
        raise ExportLibraryError(f"no Python headers ({include / 'Python.h'} is missing)")
    return include


def _key(files: dict[str, bytes], cxx: str, include: Path) -> str:
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise ExportLibraryError(f"{cxx} --version failed: {exc}") from None
    h = hashlib.sha256()
    for part in (*(n.encode() + b"\0" + blob for n, blob in sorted(files.items())), "\0".join(FLAGS).encode(),
                 cxx.encode(), version, str(include).encode(), (include / "patchlevel.h").read_bytes()):
        h.update(hashlib.sha256(part).digest())
    return h.hexdigest()[:20]


def _compile(files: dict[str, bytes], cxx: str, include: Path, dest: Path) -> None:
    with scratch("export") as tmp:
        for name, blob in files.items():
            (Path(tmp) / name).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / name).write_bytes(blob)
        cmd = [cxx, *FLAGS, f"-I{include}", *SOURCES, "-o", LIBRARY_NAME]
        try:
            done = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as exc:
            raise ExportLibraryError(f"{cxx} failed to run: {exc}") from None
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise ExportLibraryError(f"{cxx} exited with {done.returncode}: {last}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        staged = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
        shutil.copyfile(Path(tmp) / LIBRARY_NAME, staged)
        os.replace(staged, dest)  # atomic: a concurrent build sees the whole file or none


def build(cache_dir: Path | None = None) -> Path:
    """Path of the patched ``libpythonfmu-export.so``, compiled into the cache unless already there.

    Raises :class:`ExportLibraryError` when this is not Linux x86_64 or the compiler, the Python
    headers or the compilation fail.
    """
    if not (sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")):
        raise ExportLibraryError(f"built only for linux64, this is {sys.platform} {platform.machine()}")
    files = patched_sources()
    cxx, include = _compiler(), _python_include()
    dest = (cache_dir or _cache_root()) / _key(files, cxx, include) / LIBRARY_NAME
    if not dest.is_file():
        try:
            _compile(files, cxx, include, dest)
        except OSError as exc:
            raise ExportLibraryError(f"cannot write {dest}: {exc}") from None
    return dest


def linux64_binary() -> bytes | None:
    """The patched library's bytes, or None (with a one-line warning) when it cannot be built here."""
    try:
        return build().read_bytes()
    except (ExportLibraryError, OSError) as exc:
        warnings.warn(f"pythonfmu's export library with the exit fix cannot be built ({exc}); the FMUs get "
                      f"pythonfmu's prebuilt binary, which can abort non-Python hosts at exit", RuntimeWarning,
                      stacklevel=2)
        return None
