"""Build FMUs from the vendored Reference FMU sources (and the test plants written on their framework).

``build_fmu(model_dir, fmi_version, out, patches=())`` compiles ``<model_dir>/model.c`` with the
framework's ``src/fmi{2,3}Functions.c`` and ``src/cosimulation.c`` into a shared library and zips it
with ``<model_dir>/FMI{2,3}.xml`` as ``modelDescription.xml`` into the FMU ``out``. ``patches`` are
files of ``patches/`` applied to a copy of the sources first (see README.md for each and why).

The compiler is $CC, else cc, else gcc; :func:`compiler` returns None when there is none (the tests
then skip, saying so). The compile flags are those of the upstream CMakeLists.txt for GCC (GNU C, not
-std=c99: the framework calls strdup, which strict C99 does not declare, and a pointer returned as an
implicit int is truncated), without -Werror, plus -O2.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PATCHES = HERE / "patches"
PLATFORM = {2: "linux64", 3: "x86_64-linux"}


def compiler() -> str | None:
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
    return None


def apply_patch(root: Path, patch: Path) -> None:
    """Apply a unified diff whose hunks carry no line numbers: each hunk's old text (context and
    removed lines) must occur exactly once in the file, and is replaced by its new text."""
    target = None
    hunks: list[list[str]] = []
    for line in patch.read_text(encoding="utf-8").splitlines():
        if line.startswith("+++ "):
            target = root / line[4:].split("/", 1)[1]
        elif line.startswith("@@"):
            hunks.append([])
        elif hunks and line[:1] in (" ", "-", "+"):
            hunks[-1].append(line)
        elif hunks and line == "":
            hunks[-1].append(" ")
    if target is None or not hunks:
        raise ValueError(f"{patch}: no file or no hunk")
    text = target.read_text(encoding="utf-8")
    for hunk in hunks:
        old = "".join(line[1:] + "\n" for line in hunk if line[0] in " -")
        new = "".join(line[1:] + "\n" for line in hunk if line[0] in " +")
        if text.count(old) != 1:
            raise ValueError(f"{patch}: a hunk's old text occurs {text.count(old)} times in {target.name}, not once")
        text = text.replace(old, new)
    target.write_text(text, encoding="utf-8")


def build_fmu(model_dir: Path, fmi_version: int, out: Path, patches: tuple[str, ...] = (),
              framework: Path = HERE) -> Path:
    """Compile the model in ``model_dir`` for FMI ``fmi_version`` (2 or 3) and write the FMU ``out``."""
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler ($CC, cc or gcc)")
    model_dir = Path(model_dir)
    xml = model_dir / f"FMI{fmi_version}.xml"
    identifier = model_dir.name
    with tempfile.TemporaryDirectory(prefix="refmu_") as tmp:
        src = Path(tmp) / "src"
        shutil.copytree(framework / "include", src / "include")
        shutil.copytree(framework / "src", src / "src")
        shutil.copytree(model_dir, src / identifier)
        for name in patches:
            apply_patch(src, PATCHES / name)
        lib_dir = Path(tmp) / "fmu" / "binaries" / PLATFORM[fmi_version]
        lib_dir.mkdir(parents=True)
        cmd = [cc, "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra",
               f"-DFMI_VERSION={fmi_version}", "-DDISABLE_PREFIX",
               "-I", str(src / "include"), "-I", str(src / identifier),
               str(src / identifier / "model.c"), str(src / "src" / f"fmi{fmi_version}Functions.c"),
               str(src / "src" / "cosimulation.c"), "-o", str(lib_dir / f"{identifier}.so"), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"compiling {identifier} (FMI {fmi_version}) failed:\n{done.stderr}")
        shutil.copy(xml, Path(tmp) / "fmu" / "modelDescription.xml")
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        partial = out.with_name(f".{out.name}.{os.getpid()}.part")  # two test processes may build the same FMU
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as zf:
            for f in sorted((Path(tmp) / "fmu").rglob("*")):
                if f.is_file():
                    zf.write(f, f.relative_to(Path(tmp) / "fmu").as_posix())
        os.replace(partial, out)
    return out
