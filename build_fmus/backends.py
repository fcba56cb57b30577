"""The FMU backends, in one registry: the builder, ``run``, ``campaign`` and the command line's
``--backend`` choices all read it.

A backend writes the masfdi FMUs (stimulus, plant, observer) of a network. A new backend is one
module with a ``write`` function and one entry in :data:`BACKENDS`; its functions are named by
``"module:function"`` and imported only when a build needs them.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from masfdi.errors import BuildError


@dataclass(frozen=True)
class Backend:
    """An FMU backend and what it can build.

    ``write(kit, components, out, staging, *, step, fmi, prepared, model_description)`` writes one FMU
    per component into ``out``; ``prepare()``, if given, runs before anything is written (a missing
    tool is refused then) and its value is passed as ``prepared``. ``decides_in_c``: its observers
    decide in C, so only the decision rules with a C twin build. ``speed``: what a user choosing a
    backend for a host should know."""

    name: str
    description: str
    fmi_versions: tuple[int, ...]
    write: str | Callable
    prepare: str | Callable | None = None
    decides_in_c: bool = False
    speed: str = ""

    def function(self, which: str) -> Callable | None:
        target = getattr(self, which)
        if isinstance(target, str):
            module, _, name = target.partition(":")
            target = getattr(importlib.import_module(module), name)
        return target


DEFAULT = "pythonfmu"
BACKENDS: dict[str, Backend] = {}


def register(backend: Backend) -> Backend:
    BACKENDS[backend.name] = backend
    return backend


register(Backend(
    "pythonfmu", "Python slaves exported with pythonfmu (FMI 2.0; the host needs a Python 3 shared library)",
    fmi_versions=(2,), write="masfdi.build_fmus.builder:write_pythonfmu",
    speed="in C hosts 4-6x slower per step than native (every call crosses the Python interpreter's lock)"))
register(Backend(
    "native", "the same models as generated C, compiled with the system C compiler (FMI 2.0 or 3.0, no Python)",
    fmi_versions=(2, 3), write="masfdi.build_fmus.native:write_network",
    prepare="masfdi.build_fmus.native:find_compiler", decides_in_c=True))


def fmi_versions() -> dict[int, list[str]]:
    """Every FMI version some backend writes -> the backends that write it, in version order."""
    versions = sorted({v for b in BACKENDS.values() for v in b.fmi_versions})
    return {v: [b.name for b in BACKENDS.values() if v in b.fmi_versions] for v in versions}


def check_backend(name: str, *, option: str = "backend", fmi: int = 2) -> Backend:
    """The backend called ``name``, if registered and able to write FMI ``fmi`` FMUs."""
    if name not in BACKENDS:
        raise BuildError(option, repr(name), f"unknown backend; expected one of {', '.join(BACKENDS)}")
    backend = BACKENDS[name]
    if fmi not in backend.fmi_versions:
        able = [b.name for b in BACKENDS.values() if fmi in b.fmi_versions]
        raise BuildError("fmi", str(fmi), f"FMI {fmi}.0 FMUs come from the {' or '.join(able)} backend only "
                         f"({name} writes FMI {', '.join(f'{v}.0' for v in backend.fmi_versions)}); "
                         f"give --backend {able[0]}" if able else f"no backend writes FMI {fmi}.0 FMUs")
    return backend


__all__ = ["Backend", "BACKENDS", "DEFAULT", "register", "fmi_versions", "check_backend"]
