"""Writing files so that a reader never sees half of one, and archives that are the same bytes
for the same content."""
from __future__ import annotations

import errno
import io
import json
import math
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path

from masfdi.errors import InputError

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


def json_number(x: float | None) -> float | None:
    """``x`` as a JSON value: None where it is None, infinite or NaN (which JSON cannot hold, so
    :func:`write_json` refuses them); an infinite limit or margin is written as null."""
    return float(x) if x is not None and math.isfinite(x) else None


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


# A scratch folder's name: masfdi_<kind>_<pid of the process that made it>_<random> (hidden in an output folder).
_SCRATCH = re.compile(r"^\.?masfdi_[a-z0-9]+_(\d+)_")


def remove_dead(folder: str | Path, names: re.Pattern = _SCRATCH) -> None:
    """Remove the folders in ``folder`` whose name matches ``names`` (group 1: a pid) and whose process no
    longer runs: a process killed outright (SIGKILL) cannot remove its own temporary folders, so the next
    one that makes any removes them."""
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return
    for path in entries:
        match = names.match(path.name)
        if match and not process_alive(match.group(1)) and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)


def scratch_folder(kind: str, folder: str | Path | None = None, hidden: bool = False) -> Path:
    """A new temporary folder in ``folder`` (default: the temporary folder, TMPDIR) that the caller
    removes; the leftovers of dead processes there are removed first (:func:`remove_dead`)."""
    base = Path(folder) if folder is not None else Path(tempfile.gettempdir())
    remove_dead(base)
    return Path(tempfile.mkdtemp(prefix=f"{'.' if hidden else ''}masfdi_{kind}_{os.getpid()}_", dir=base))


@contextmanager
def scratch(kind: str, folder: str | Path | None = None):
    """:func:`scratch_folder` as a context manager (like tempfile.TemporaryDirectory) that removes it at exit."""
    path = scratch_folder(kind, folder)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _probe(folder: Path) -> str | None:
    """Why nothing can be created in the existing ``folder``, or None."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".masfdi-probe.", dir=folder))
    except OSError as exc:
        return f"cannot create anything in {folder} ({exc.strerror or exc})"
    return None


def nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _given(path: str | Path, option: str, what: str) -> Path:
    """``path`` as a Path; an empty one (``--out ""``), which Path would read as the current folder, refused,
    and so is one that no file can ever be written at (:func:`path_problem`)."""
    if not str(path).strip():
        raise InputError(repr(str(path)), option, f"is empty; give a {what} name")
    problem = path_problem(path)
    if problem:
        raise InputError(path, option, f"{problem}; choose another output")
    return Path(path)


LINK_LOOP = "leads into a symbolic link loop (following its links comes back to one of them)"


def path_problem(path: str | Path) -> str | None:
    """Why ``path`` can name no file at all, or None: a NUL byte in it (no system call takes one), or a
    symbolic link loop on the way to it (Path.resolve raises RuntimeError on one, os.stat ELOOP)."""
    if "\0" in str(path):
        return "holds a NUL byte, which no file name can"
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return LINK_LOOP
    return None


def user_path(text: str, base: Path) -> Path:
    """The absolute path a user wrote in a file (``~`` and ``~user`` expanded, relative to ``base``).
    Raises ValueError saying why the text can name no file: ``~nosuchuser``, a NUL byte, a link loop."""
    if "\0" in text:
        raise ValueError("holds a NUL byte, which no file name can")
    try:
        path = Path(text).expanduser()
    except RuntimeError:   # ~user of no user (or no home folder): Path says "Could not determine home directory"
        raise ValueError(f"starts with {text.split('/', 1)[0]}, which names no user's home folder on this "
                         "machine") from None
    path = path if path.is_absolute() else base / path
    problem = path_problem(path)
    if problem:
        raise ValueError(problem)
    try:
        return path.resolve()
    except (RuntimeError, OSError) as exc:   # a loop found while resolving (a race with the check above)
        raise ValueError(f"cannot be resolved: {exc}") from None


def _resolved(path: Path) -> Path:
    """``path.resolve()``, or where it stands (absolute) when it cannot be resolved (a link loop): such a
    path is never the same file as another."""
    try:
        return path.resolve()
    except (RuntimeError, OSError, ValueError):
        return path.absolute()


def check_output_folder(path: str | Path, option: str, inputs: dict | None = None,
                        outputs: tuple[str, ...] = ()) -> Path:
    """``path`` as a folder to write results into, checked before any work is done: it is a folder,
    or can be made one, and none of the ``outputs`` it will hold is one of the command's ``inputs``
    (:func:`check_not_input`). Raises :class:`~masfdi.errors.InputError` (``path: option: problem``)."""
    path = _given(path, option, "folder")
    check_not_input(path, option, inputs or {}, outputs)
    if path.exists() and not path.is_dir():
        raise InputError(path, option, "exists and is not a folder")
    return _creatable_under(path, option, path.absolute(), "cannot be a folder")


def check_output_file(path: str | Path, option: str, inputs: dict | None = None) -> Path:
    """``path`` as a file to write, checked before any work is done (see :func:`check_output_folder`)."""
    path = _given(path, option, "file")
    check_not_input(path, option, inputs or {})
    if path.is_dir():
        raise InputError(path, option, "is a folder; give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(path, option, "exists and cannot be overwritten (no write permission)")
    return _creatable_under(path, option, path.absolute().parent, "cannot be written")


def _creatable_under(path: Path, option: str, start: Path, what: str) -> Path:
    """``path`` if something can be created where ``start`` is (or would be made), else InputError."""
    base = nearest_existing(start)
    if not base.is_dir():
        raise InputError(path, option, f"{what}: {base} is a file")
    problem = _probe(base)
    if problem:
        raise InputError(path, option, problem)
    return path


def read_text(path: str | Path, error: type[InputError], missing_hint: str = "", what: str = "") -> str:
    """The text of a file the user gives: UTF-8, with or without the byte-order mark some editors write
    first. A missing, unreadable or not UTF-8 file raises ``error`` naming it (``missing_hint``: what to do
    when it does not exist; ``what``: what the file should have been)."""
    path = Path(path)
    try:   # a named pipe or a device would block the read, or never end: refused before it is opened
        mode = path.stat().st_mode
    except OSError:
        mode = None   # the read below says why
    if mode is not None and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        kind = "a named pipe" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"
        raise error(path, "(file)", f"is {kind}, not a file")
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise error(path, "(file)", "no such file" + (f"; {missing_hint}" if missing_hint else "")) from None
    except IsADirectoryError:
        raise error(path, "(file)", "is a folder, not a file") from None
    except OSError as exc:
        raise error(path, "(file)", f"cannot be read: {exc.strerror or exc}") from None
    not_a = f"is not a readable {what}: " if what else "is "
    if blob.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise error(path, "(file)", f"{not_a}UTF-16 text; save it as UTF-8")
    try:
        return blob.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = blob[:exc.start].count(b"\n") + 1
        raise error(path, "(file)", f"{not_a}not UTF-8 text (byte 0x{blob[exc.start]:02x} on line {line}); "
                                    "save it as UTF-8") from None


def read_json(path: str | Path, error: type[InputError], what: str, missing_hint: str = ""):
    """The JSON content of ``path`` (:func:`read_text`); a missing or unreadable file raises ``error``
    naming it (``what`` says what the file should have been, ``missing_hint`` what to do when it does
    not exist)."""
    text = read_text(path, error, missing_hint, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(path, "(file)", f"is not a readable {what}: {exc}") from None


def same_path(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name the same file or folder (by any path, links included)."""
    a, b = Path(a), Path(b)
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):  # one of them does not exist (yet): compare where they would be
        return _resolved(a) == _resolved(b)


def check_not_input(path: str | Path, option: str, inputs: dict[str, str | Path | None],
                    outputs: tuple[str, ...] = ()) -> None:
    """Refuse an output that would overwrite one of the command's inputs: ``path`` itself, or (for an output
    folder) one of the ``outputs`` it replaces in it, or anything inside those. ``inputs`` maps the user's
    name for each input (an option or field) to its path; None entries are ignored."""
    path = Path(path)
    problem = path_problem(path)
    if problem:   # checked here too: run checks its scenario folders (out/actuator) with this alone
        raise InputError(path, option, f"{problem}; choose another output")
    targets = [path] + [path / name for name in outputs]
    for what, given in inputs.items():
        if given is None:
            continue
        for target in targets:
            inside = _resolved(Path(given)).is_relative_to(_resolved(target)) and target != path
            if same_path(given, target) or inside:
                where = "is" if target == path else f"would replace {target}, which holds"
                raise InputError(path, option, f"{where} {what} ({given}), an input of this command; "
                                 "choose another output")


@contextmanager
def signals_held():
    """The stop signals (SIGINT, SIGTERM, SIGHUP) held back while the block runs and handled after it, as
    they would have been: a few renames that must all happen or none are never cut in half by Ctrl-C or
    a kill. Held by handlers that note the signal (a signal mask would not do: the process's other
    threads, numpy's among them, would take the signal); only the main thread has handlers to swap."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        handler = signal.getsignal(signum)
        if handler not in (signal.SIG_IGN, None):
            previous[signum] = handler
            signal.signal(signum, lambda got, frame: caught.append(got))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if caught:
            handler = previous[caught[0]]
            if callable(handler):
                handler(caught[0], None)
            else:   # SIG_DFL: the signal's own end of the process
                signal.raise_signal(caught[0])


def replace_entries(staged: str | Path, folder: str | Path, remove: tuple[str, ...] = ()) -> None:
    """Move every entry of ``staged`` (a folder on the same file system) into ``folder``, replacing the
    entries of the same names, and remove the entries ``remove`` of ``folder``: all of it or nothing.

    The old entries are first moved into a hidden folder beside them; if any move fails they are put
    back, so ``folder`` is as it was and ``staged`` holds what it held. Signals wait until the moves are
    done (:func:`signals_held`); then ``staged``, left empty, is removed.
    """
    staged, folder = Path(staged), Path(folder)
    remove_dead(folder)
    names = sorted({p.name for p in staged.iterdir()} | set(remove))
    moved_aside: list[str] = []
    moved_in: list[str] = []
    with signals_held():
        aside = Path(tempfile.mkdtemp(prefix=f".masfdi_aside_{os.getpid()}_", dir=folder))
        try:
            for name in names:
                if (folder / name).exists() or (folder / name).is_symlink():
                    os.rename(folder / name, aside / name)
                    moved_aside.append(name)
                if (staged / name).exists() or (staged / name).is_symlink():
                    os.rename(staged / name, folder / name)
                    moved_in.append(name)
        except BaseException:
            for name in reversed(moved_in):
                os.rename(folder / name, staged / name)
            for name in reversed(moved_aside):
                os.rename(aside / name, folder / name)
            aside.rmdir()
            raise
        shutil.rmtree(aside, ignore_errors=True)   # inside: a signal after the moves leaves no aside folder
        staged.rmdir()


class OutputFolders:
    """The folders a command writes into, as one transaction.

    ``entries``: (folder, names of the outputs the command writes there, files or folders). On entry
    the previous outputs are moved aside into a hidden ``.masfdi-previous.<pid>`` folder, nothing else is
    touched. A refusal (:class:`~masfdi.errors.InputError`, raised by the command however late) removes
    what the command wrote and puts the previous outputs back, so every folder is exactly as it was
    (folders the command made are removed again). Any other end (success, failure, interruption)
    drops the previous outputs: a failed or interrupted rerun leaves its own status, never an earlier
    run's report beside it. A command killed outright (SIGKILL) leaves the hidden folder; the next
    command on the same folder removes it.
    """

    PREFIX = ".masfdi-previous."

    def __init__(self, entries: list[tuple[str | Path, tuple[str, ...]]]):
        self.entries = [(Path(folder), tuple(dict.fromkeys(names))) for folder, names in entries]
        self._made: list[Path] = []
        self._aside: list[tuple[Path, Path]] = []   # (folder, its hidden folder of previous outputs)

    def __enter__(self) -> "OutputFolders":
        try:
            for folder, names in self.entries:
                self._make(folder)
                remove_dead(folder, re.compile(rf"^{re.escape(self.PREFIX)}(\d+)$"))
                aside = folder / f"{self.PREFIX}{os.getpid()}"
                present = [n for n in names if (folder / n).exists() or (folder / n).is_symlink()]
                if present:
                    aside.mkdir()
                    self._aside.append((folder, aside))
                    for name in present:
                        os.rename(folder / name, aside / name)
        except BaseException:
            self._restore()
            raise
        return self

    def _make(self, folder: Path) -> None:
        missing = []
        probe = folder
        while not probe.exists() and probe != probe.parent:
            missing.append(probe)
            probe = probe.parent
        for f in reversed(missing):
            f.mkdir()
            self._made.append(f)

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None and issubclass(exc_type, InputError):
            self.refuse()
        else:
            self.commit()
        return False

    def commit(self) -> None:
        """The command's outputs stand: drop the previous ones."""
        for _folder, aside in self._aside:
            shutil.rmtree(aside, ignore_errors=True)
        self._aside = []

    def refuse(self) -> None:
        """The command was refused: remove what it wrote, put the previous outputs back."""
        self._restore()

    def _restore(self) -> None:
        for folder, names in self.entries:
            if folder.is_dir():
                for name in names:
                    _remove(folder / name)
        for folder, aside in self._aside:
            for old in aside.iterdir():
                os.rename(old, folder / old.name)
            aside.rmdir()
        self._aside = []
        for made in reversed(self._made):
            try:
                made.rmdir()   # only when empty: anything else in it is not the command's to remove
            except OSError:
                pass
        self._made = []


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
