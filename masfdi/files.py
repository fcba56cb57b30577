"""Writing files so that a reader never sees half of one, and archives that are the same bytes
for the same content."""
from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path

from .errors import InputError

ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip entry can hold: no build time in the archive


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``.

    The file gets the permissions a plain ``open(path, "w")`` would give (mkstemp's are 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def write_json(path: str | Path, data) -> Path:
    """``data`` as indented JSON, atomically; NaN and infinity are refused (they are not JSON)."""
    return atomic_write(path, json.dumps(data, indent=1, allow_nan=False))


def json_bytes(data) -> bytes:
    """``data`` as JSON with sorted keys: the same data gives the same bytes (hashed into GUIDs)."""
    return (json.dumps(data, indent=1, sort_keys=True) + "\n").encode("utf-8")


def zip_bytes(members: list[tuple[str, bytes]]) -> bytes:
    """A zip archive of ``(name, content)`` in the given order, with fixed dates and permissions,
    so equal content gives equal bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, blob in members:
            info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            info.create_system = 3
            zf.writestr(info, blob, compresslevel=6)
    return buf.getvalue()


def zip_damage(path: str | Path) -> str | None:
    """Why the zip archive at ``path`` cannot be read whole (a truncated or damaged file: no
    directory, a member whose data is cut short or fails its CRC), or None. Every member is read,
    so a damaged one is found here and not halfway through the work that needs it."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        return f"is a damaged or truncated zip archive ({exc.strerror if isinstance(exc, OSError) and exc.strerror else exc})"
    if bad is not None:
        return f"is a damaged zip archive (member {bad} fails its CRC check)"
    return None


def process_alive(pid_text: str) -> bool:
    """Whether the process of this pid (as written in a file name) may still run: a leftover of a
    dead one can be removed. A text that is no pid is never called dead."""
    if not pid_text.isdigit():
        return True
    try:
        os.kill(int(pid_text), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _probe(folder: Path) -> str | None:
    """Why nothing can be created in the existing ``folder``, or None."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".masfdi-probe.", dir=folder))
    except OSError as exc:
        return f"cannot create anything in {folder} ({exc.strerror or exc})"
    return None


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_folder(path: str | Path, option: str) -> Path:
    """``path`` as a folder to write results into, checked before any work is done: it is a folder,
    or can be made one. Raises :class:`~masfdi.errors.InputError` (``path: option: problem``)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(path, option, "exists and is not a folder")
    return _creatable_under(path, option, path.absolute(), "cannot be a folder")


def check_output_file(path: str | Path, option: str) -> Path:
    """``path`` as a file to write, checked before any work is done (see :func:`check_output_folder`)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, option, "is a folder; give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(path, option, "exists and cannot be overwritten (no write permission)")
    return _creatable_under(path, option, path.absolute().parent, "cannot be written")


def _creatable_under(path: Path, option: str, start: Path, what: str) -> Path:
    """``path`` if something can be created where ``start`` is (or would be made), else InputError."""
    base = _nearest_existing(start)
    if not base.is_dir():
        raise InputError(path, option, f"{what}: {base} is a file")
    problem = _probe(base)
    if problem:
        raise InputError(path, option, problem)
    return path


def read_json(path: str | Path, error: type[InputError], what: str, missing_hint: str = ""):
    """The JSON content of ``path``; a missing or unreadable file raises ``error`` naming it (``what``
    says what the file should have been, ``missing_hint`` what to do when it does not exist)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(path, "(file)", "no such file" + (f"; {missing_hint}" if missing_hint else "")) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(path, "(file)", f"is not a readable {what}: {exc}") from None
