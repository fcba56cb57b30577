"""One way to run many independent jobs: in this process, on a local Dask cluster, or on a remote one.

``Executor(workers=1)`` runs the jobs in a plain loop in this process (no Dask at all);
``Executor(workers=N)`` starts a Dask ``LocalCluster`` of N single-threaded worker
processes (``processes=True``, each behind a nanny that restarts it if it dies);
``Executor(scheduler="tcp://host:8786")`` connects to an existing Dask scheduler.
``map`` returns the results in job order whatever order they finish in, and hands each
one to ``on_result`` as soon as it arrives (campaigns write it to disk there).

Why it is safe with the masfdi FMUs:

* A worker runs its tasks in a thread of its own, never in the process's main thread,
  and Python delivers signals (Ctrl-C) to the main thread only: a KeyboardInterrupt can
  never be raised inside a pythonfmu slave's Python code, which would be fatal to the
  worker's heap (see orchestrator.master).
* A worker process that dies (killed, crashed in native code) is restarted by its nanny
  and the scheduler gives its unfinished task to another worker, up to
  ``distributed.scheduler.allowed-failures`` times (default 3) before the task fails
  with ``KilledWorker``. Jobs must therefore be pure functions of their arguments:
  a re-run gives the same result.
* Worker processes of a LocalCluster watch a pipe from this process and exit at once
  when it goes away, so they die with the parent even if it is killed.
* On Ctrl-C in this process, ``map`` cancels the jobs not yet finished and the cluster
  is closed; what ``on_result`` already received stays received.
"""
from __future__ import annotations

import hashlib
import io
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from masfdi.files import scratch_folder

Progress = Callable[[int, int], None]
CONNECT_TIMEOUT = 30.0  # s a remote scheduler has to answer (Dask's own default is 30 s too)
WORKERS_VARIABLE = "MASFDI_WORKERS"  # the default number of local workers, where none is asked for


def default_workers() -> int:
    """Local workers where the caller names none: ``$MASFDI_WORKERS`` if set (a whole number >= 1; 1 keeps
    every map in this process, no Dask), else one per core."""
    value = os.environ.get(WORKERS_VARIABLE, "").strip()
    if not value:
        return os.cpu_count() or 1
    if not value.isdigit() or int(value) < 1:
        from masfdi.errors import InputError
        raise InputError("environment", WORKERS_VARIABLE, f"{value!r}: must be a whole number >= 1 "
                         "(the default number of local worker processes)")
    return int(value)


def check_scheduler(address: str | None, option: str = "--scheduler") -> str | None:
    """``address`` if it can be the address of a Dask scheduler (``tcp://host:8786``), checked before any
    work: Dask itself finds a malformed one only when the client starts, after the design and the build."""
    if address is None:
        return None
    from distributed.comm.addressing import get_address_host_port

    from masfdi.errors import InputError
    try:
        host, port = get_address_host_port(str(address))
    except ValueError as exc:
        raise InputError(option, address, f"not a Dask scheduler address ({exc}); expected e.g. tcp://host:8786") \
            from None
    if not host or not 0 < port < 65536:
        raise InputError(option, address, "not a Dask scheduler address (needs a host and a port 1..65535); "
                                          "expected e.g. tcp://host:8786")
    return address


@contextmanager
def _sigint_ignored():
    """SIGINT and SIGHUP ignored while the local workers are spawned: they inherit it, so a terminal's
    Ctrl-C or hangup (sent to the whole process group) reaches only this process, which stops them
    itself, and the workers print no KeyboardInterrupt tracebacks. (A worker restarted later by its
    nanny has the default handlers again.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class Executor:
    """Runs ``fn(job)`` for many jobs; a context manager (the cluster lives until ``close``).

    workers
        1: a plain loop in this process. N > 1: a LocalCluster of N worker processes.
        None: ``$MASFDI_WORKERS``, else as many as this machine has cores (a remote scheduler decides for
        itself). However many are asked for, a cluster is not started for a single job: it runs here.
    scheduler
        Address of an existing Dask scheduler (``tcp://host:8786``); ``workers`` is then
        ignored. Its workers need not share this machine's files: a folder the jobs read
        (the FMUs) goes to them through :meth:`folder`.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.scheduler = check_scheduler(scheduler)
        self.workers = workers if workers is not None else default_workers()
        self._client = None
        self._cluster = None
        self._scratch = None
        self._sent: dict[str, Any] = {}  # sha256 of a folder's zip -> its scattered future

    # ------------------------------------------------------------------ lifecycle

    @property
    def serial(self) -> bool:
        return self.scheduler is None and self.workers <= 1

    @property
    def client(self):
        """The Dask client, started on first use (None for the in-process loop)."""
        if self.serial:
            return None
        if self._client is None:
            from distributed import Client, LocalCluster
            if self.scheduler is not None:
                try:
                    self._client = Client(self.scheduler, timeout=f"{CONNECT_TIMEOUT}s")
                except OSError as exc:   # Dask's "Timed out trying to connect", a refused connection
                    from masfdi.errors import InputError
                    raise InputError("--scheduler", self.scheduler,
                                     f"no Dask scheduler answered within {CONNECT_TIMEOUT:g} s ({exc}); start one "
                                     "there (dask scheduler) or give the address of one that runs") from None
            else:
                # The workers' temporary files (unpacked FMUs) go into one folder of this process's,
                # removed at close: a worker killed mid-run (Ctrl-C, SIGTERM, SIGHUP, a crash) leaves nothing,
                # and the folder of a process killed outright goes at the next one (masfdi.files.scratch_folder).
                self._scratch = scratch_folder("workers")
                import dask
                # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, which also fixes glibc's mmap
                # threshold at 128 KiB: every array above it is mapped and unmapped at each allocation.
                # Measured on a chunk of batched runs (masfdi.engines.batch): +40 % CPU, all in the kernel.
                unset_trim = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
                # The scheduler's and the workers' own folders (dask-scratch-space, lock files) in it too.
                settings = {**unset_trim, "temporary-directory": self._scratch}
                with _sigint_ignored(), dask.config.set(settings):
                    self._cluster = LocalCluster(env={"TMPDIR": self._scratch},
                        n_workers=self.workers, threads_per_worker=1, processes=True,
                        dashboard_address=None, worker_dashboard_address=None,
                        # The scheduler serves its health routes over HTTP even without a dashboard, by default
                        # on port 8787: on any free port, so another cluster there brings no warning.
                        scheduler_kwargs={"dashboard_address": ":0"},
                        # The co-simulations are small; Dask's memory manager would only pause
                        # workers on a machine whose memory other programs fill.
                        # CRITICAL: a worker torn down mid-run (Ctrl-C, SIGTERM) logs its lost heartbeat
                        # with a traceback at ERROR; the jobs report their own failures.
                        memory_limit=0, silence_logs=logging.CRITICAL,
                        local_directory=self._scratch)
                self._client = Client(self._cluster)
        return self._client

    def folder(self, path: str | Path):
        """A handle on the folder ``path`` for jobs to open with :func:`local_folder`.

        In this process and on a LocalCluster, the path itself (the workers share this machine's
        files). For a remote scheduler, its files zipped and sent to every worker once (Dask's
        scatter with broadcast); each worker unpacks them into its temporary folder, under the
        content's hash, the first time a job opens them. The same content is sent once per executor
        (a campaign's calibration and its cases share one transfer).
        """
        if self.scheduler is None:
            return str(path)
        payload = FolderPayload.of(path)
        if payload.digest not in self._sent:
            self._sent[payload.digest] = self.client.scatter(payload, broadcast=True)
        return self._sent[payload.digest]

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> process id (for tests that kill a worker)."""
        client = self.client
        return {} if client is None else client.run(os.getpid)

    def close(self) -> None:
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        self._sent.clear()  # futures of the closed client
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        if self._scratch is not None:
            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ work

    def map(self, fn: Callable[[Any], Any], jobs: Sequence, *, progress: Progress | None = None,
            on_result: Callable[[int, Any], None] | None = None, name: str = "job") -> list:
        """``[fn(job) for job in jobs]``, in job order; an exception in a job is raised here.

        ``on_result(index, result)`` is called in this process as each job finishes,
        ``progress(done, total)`` after it.
        """
        jobs = list(jobs)
        out: list = [None] * len(jobs)
        total = len(jobs)
        if not jobs:
            return out

        def received(index, result, done):
            out[index] = result
            if on_result is not None:
                on_result(index, result)
            if progress is not None:
                progress(done, total)

        # one job on a cluster not yet started: the seconds of starting it would be all the cluster adds
        if self.serial or (len(jobs) == 1 and self.scheduler is None and self._client is None):
            for n, job in enumerate(jobs):
                received(n, fn(job), n + 1)
            return out

        from distributed import as_completed
        client = self.client
        # pure=False: two equal jobs are still two runs; the key prefix names them in Dask's logs.
        futures = client.map(fn, jobs, pure=False, key=[f"{name}-{n}-{time.monotonic_ns()}" for n in range(total)])
        index = {f.key: n for n, f in enumerate(futures)}
        try:
            for done, future in enumerate(as_completed(futures), start=1):
                received(index[future.key], future.result(), done)
        except BaseException:
            # Ctrl-C or a failed job: nothing more is wanted from the jobs still queued.
            client.cancel(futures)
            raise
        return out


@dataclass(frozen=True)
class FolderPayload:
    """A folder's files as one zip (deterministic, :func:`masfdi.files.zip_bytes`) and its sha256."""

    digest: str
    data: bytes

    @classmethod
    def of(cls, path: str | Path) -> "FolderPayload":
        from masfdi.files import zip_bytes
        root = Path(path)
        data = zip_bytes([(f.relative_to(root).as_posix(), f.read_bytes())
                          for f in sorted(root.rglob("*")) if f.is_file()])
        return cls(hashlib.sha256(data).hexdigest(), data)


def local_folder(handle) -> Path:
    """The folder behind a handle of :meth:`Executor.folder`, on this machine (unpacked here once)."""
    if not isinstance(handle, FolderPayload):
        return Path(handle)
    target = Path(tempfile.gettempdir()) / "masfdi-folders" / handle.digest
    if target.is_dir():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = scratch_folder("unpack", target.parent, hidden=True)
    with zipfile.ZipFile(io.BytesIO(handle.data)) as z:
        z.extractall(staging)
    try:
        staging.rename(target)  # atomic: two jobs of one worker host unpacking at once keep one copy
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
        if not target.is_dir():
            raise
    return target


def run_jobs(fn: Callable[[Any], Any], jobs: Iterable, *, executor: Executor | None = None,
             workers: int | None = None, scheduler: str | None = None, progress: Progress | None = None,
             on_result: Callable[[int, Any], None] | None = None, name: str = "job") -> list:
    """``Executor.map`` on ``executor``, or on a new one (closed afterwards) made from ``workers``/``scheduler``."""
    if executor is not None:
        return executor.map(fn, list(jobs), progress=progress, on_result=on_result, name=name)
    with Executor(workers=workers, scheduler=scheduler) as ex:
        return ex.map(fn, list(jobs), progress=progress, on_result=on_result, name=name)


__all__ = ["Executor", "FolderPayload", "local_folder", "run_jobs"]
