"""Where a run unpacks its FMUs: ``unpack_dir(fmu_paths)`` makes a fresh folder for them.

Removing an unpacked FMU from a disk costs up to a few milliseconds per file once the kernel has
written the files back (30 s after they were written): a pythonfmu FMU unpacks into some 25 files
and folders, so freeing the 384 FMUs of 128 agents took 6 s after a short run and 20-30 s after a
run longer than half a minute, more than the stepping. So, unless TMPDIR says where temporary files
go, the FMUs are unpacked into /dev/shm (memory) when it exists and has twice their size free, and
into the usual temporary folder otherwise. A folder a killed run left in /dev/shm holds memory
until it is removed: every run removes those of processes that no longer run (the pid is in the name).
"""
from __future__ import annotations

import os
import shutil
import zipfile
from pathlib import Path
from typing import Callable, Iterable

from masfdi.files import remove_dead, scratch_folder

MEMORY_DIR = Path("/dev/shm")
KIND = "run"   # the folders are masfdi_run_<pid>_... (masfdi.files.scratch_folder)


def unpacked_size(fmu_paths: Iterable[Path], include: Callable[[str], bool]) -> int:
    """Bytes the members ``include`` keeps of these FMUs take unpacked (unreadable ones count 0:
    unpacking them says what is wrong)."""
    total = 0
    for path in fmu_paths:
        try:
            with zipfile.ZipFile(path) as z:
                total += sum(i.file_size for i in z.infolist() if include(i.filename))
        except (OSError, zipfile.BadZipFile):
            pass
    return total


def unpack_dir(size: int, memory_dir: Path = MEMORY_DIR) -> Path:
    """A new folder for ``size`` bytes of unpacked FMUs; the caller removes it."""
    if "TMPDIR" not in os.environ and memory_dir.is_dir() and os.access(memory_dir, os.W_OK):
        try:
            remove_dead(memory_dir)
            if shutil.disk_usage(memory_dir).free > 2 * size:
                return scratch_folder(KIND, memory_dir)
        except OSError:
            pass  # the usual temporary folder then
    return scratch_folder(KIND)
