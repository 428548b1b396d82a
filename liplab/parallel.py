"""The executor seam: per-take (or per-chunk) stage tasks in-process or on a Dask cluster.

Stages are pure functions of inputs on the dataset layer that write their outputs atomically to
the shared dataset root and return a small summary; the coordinator never holds the data.

* default (``workers=None``): tasks run in this process, one after the other (no Dask import);
* ``workers=N``: a ``distributed.LocalCluster`` of N single-threaded worker processes, with
  BLAS/OpenMP/Open3D threads set to 1 per worker;
* ``scheduler="tcp://host:port"``: an existing Dask cluster (its workers need the dataset root at
  the same path, and should run with :data:`SINGLE_THREAD_ENV` set).

A failing task is retried (``retries``) and, if it still fails, reported with its label (take,
frame range) after the other tasks have finished. A worker that dies mid-task has its task re-run
elsewhere by the scheduler; atomic writes mean no half-written file is ever left under a final
name (stale temporary files of a killed worker are removed by :func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import itertools
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from liplab.errors import LiplabError, interrupted
from liplab.log import log, progress

SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "NUMEXPR_NUM_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1", "LIPLAB_NUM_THREADS": "1",
                     "MALLOC_ARENA_MAX": "2",
                     # per-frame bars inside tasks would interleave on the terminal: the coordinator's
                     # bar follows task completion instead
                     "LIPLAB_PROGRESS": "0"}
_RUNS = itertools.count()


@dataclass
class Task:
    """One unit of work: ``fn(*args)``; ``label`` names it in progress and errors (e.g. "S1/test_01 0-49")."""

    fn: Callable
    args: tuple
    label: str


class TaskFailures(LiplabError):
    """Some tasks failed after their retries; the message lists them (one line)."""


class Executor:
    """Runs :class:`Task` lists in-process (default) or on a Dask cluster.

    A context manager; entering it connects to ``scheduler`` or starts a local cluster (in the
    background: the first call that needs it waits for it, so in-process work done first overlaps
    the workers' start-up), and it may be entered
    again while open (nested stages share one cluster; it is closed when the outermost ``with``
    ends). :meth:`run` enters it itself when needed, so ``Executor(2).run(tasks, desc=...)``
    works too (one cluster per call).
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, *, retries: int = 2):
        if workers is not None and workers < 1:
            raise LiplabError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.scheduler = scheduler
        self.retries = retries
        self._client = None
        self._cluster = None
        self._depth = 0
        self._starting = None          # (thread, error box) while a local cluster starts in the background

    @property
    def distributed(self) -> bool:
        return self.workers is not None or self.scheduler is not None

    def __enter__(self):
        self._depth += 1
        if self.distributed and self._client is None and self._starting is None:
            if self.scheduler:          # an address: connect now, so a wrong one fails before any work
                try:
                    self._connect()
                except BaseException:
                    self._depth -= 1
                    self._close()
                    raise
            else:
                # A local cluster takes seconds to start (worker processes import numpy and liplab): start it
                # in the background, so the caller's in-process work overlaps it; the first call that needs
                # the cluster waits for it (:meth:`_ready`) and re-raises what went wrong.
                import threading

                _import_before_threads()
                box: list = []

                def start():
                    try:
                        self._connect()
                    except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
                        box.append(err)

                t = threading.Thread(target=start, name="liplab-cluster-start", daemon=True)
                self._starting = (t, box)
                t.start()
        return self

    def _ready(self) -> None:
        """Wait for a cluster started in the background; raise its start-up error here."""
        if self._starting is None:
            return
        t, box = self._starting
        t.join()
        self._starting = None
        if box:
            self._close()
            raise box[0]

    def _connect(self) -> None:
        from distributed import Client, LocalCluster

        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as err:
                raise LiplabError(f"cannot connect to the Dask scheduler at {self.scheduler} ({err})") from None
        else:
            import dask

            # The thread counts must be in the environment before a worker imports numpy, so they go into
            # the nanny's "pre-spawn" variables. Dask's default MALLOC_TRIM_THRESHOLD_ is dropped: setting
            # it turns off glibc's adaptive mmap threshold, and every large numpy temporary then costs an
            # mmap + page faults (the contour detector ran 1.5-2x slower in a worker).
            pre = {k: SINGLE_THREAD_ENV[k] for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                                     "NUMEXPR_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")}
            saved = {k: os.environ.get(k) for k in (*pre, "MALLOC_TRIM_THRESHOLD_", "PYTHONHASHSEED")}
            try:
                # The active memory manager would drop the extra replicas of scattered inputs (sweep data):
                # keep them, so that a killed worker never takes the only copy with it.
                with dask.config.set({"distributed.nanny.pre-spawn-environ": pre,
                                      "distributed.scheduler.active-memory-manager.start": False}):
                    # loopback only: the scheduler, the workers and the dashboard are not reachable from outside
                    self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                 host="127.0.0.1", env=dict(SINGLE_THREAD_ENV),
                                                 dashboard_address="127.0.0.1:0", silence_logs=40)
            finally:
                # the nanny sets its pre-spawn variables in *this* process's environment: undo that, so that
                # in-process work started later (and its subprocesses) keeps the default threading
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
            self._client = Client(self._cluster)
        n = len(self._client.scheduler_info().get("workers", {}))
        log(f"Dask cluster with {n} worker(s) at {self._client.scheduler.address}; "
            f"dashboard: {getattr(self._client, 'dashboard_link', None)}")

    def __exit__(self, *exc):
        self._depth = max(0, self._depth - 1)
        if self._depth == 0:
            self._close()

    def _close(self) -> None:
        if self._starting is not None:      # never leave a half-started cluster behind
            self._starting[0].join()
            self._starting = None
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None

    @property
    def n_workers(self) -> int:
        """Workers that run the tasks: 1 in-process, else the cluster's current worker count."""
        self._ready()
        if self._client is None:
            return self.workers or 1
        return len(self._client.scheduler_info().get("workers", {})) or 1

    @property
    def client(self):
        """The ``distributed.Client`` while the executor is open on a cluster, else None."""
        self._ready()
        return self._client

    def scatter(self, obj):
        """Ship a large task input to the workers once (a Dask future standing for it); in-process,
        ``obj`` itself. Pass the result in :attr:`Task.args`; call inside ``with executor:``."""
        if not self.distributed:
            return obj
        self._ready()
        if self._client is None:
            raise LiplabError("Executor.scatter needs an open executor (use `with executor:`)")
        return self._client.scatter(obj, broadcast=True, hash=False)

    def run(self, tasks: list[Task], *, desc: str) -> list[Any]:
        """Results in task order; raises :class:`TaskFailures` naming every failed task at the end."""
        results, failed = self.run_collect(tasks, desc=desc)
        if failed:
            raise TaskFailures(f"{len(failed)} of {len(tasks)} {desc} task(s) failed: " + "; ".join(failed))
        return results

    def run_collect(self, tasks: list[Task], *, desc: str) -> tuple[list[Any], list[str]]:
        """Like :meth:`run` but returns ``(results, failures)``: a failed task's result is None and
        ``failures`` has one line per failed task, ``"<label>: <error>"`` (every other task finished)."""
        results: list[Any] = [None] * len(tasks)
        failed: list[str] = []
        if not self.distributed:
            for i, t in enumerate(progress(tasks, desc=desc, total=len(tasks), unit="task")):
                try:
                    results[i] = _with_retries(t, self.retries)
                except LiplabError as err:
                    failed.append(f"{t.label}: {err}")
        else:
            with self:
                self._run_distributed(tasks, desc, results, failed)
        return results, failed

    def _run_distributed(self, tasks: list[Task], desc: str, results: list, failed: list) -> None:
        from distributed import as_completed

        self._ready()
        run = f"{os.getpid()}-{next(_RUNS)}"      # unique keys: a rerun never picks up an older result
        futures = {}
        for i, t in enumerate(tasks):
            f = self._client.submit(t.fn, *t.args, retries=self.retries, pure=False,
                                    key=f"{_safe(t.label)}-{i}-{run}")
            futures[f] = i
        errors = {}
        # the bar advances as tasks complete, in whatever order the cluster finishes them
        for f in progress(as_completed(list(futures)), desc=desc, total=len(tasks), unit="task"):
            i = futures[f]
            try:
                results[i] = f.result()
            except Exception as err:  # noqa: BLE001 - reported with the task's label
                errors[i] = f"{tasks[i].label}: {type(err).__name__}: {' '.join(str(err).split())}"
            f.release()
        failed.extend(errors[i] for i in sorted(errors))   # in task order, like the in-process run


def _with_retries(t: Task, retries: int):
    last = None
    for _ in range(retries + 1):
        try:
            return t.fn(*t.args)
        except LiplabError:
            if interrupted():
                raise KeyboardInterrupt from None
            raise                      # bad input: retrying cannot help
        except Exception as err:  # noqa: BLE001
            if interrupted():          # Ctrl-C / SIGTERM that surfaced as another error: stop, do not retry
                raise KeyboardInterrupt from None
            last = err
    raise LiplabError(f"{type(last).__name__}: {' '.join(str(last).split())}")


def _safe(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)[:60]


_TMP = re.compile(r"^\..+\.tmp(\.[A-Za-z0-9]+)?$")


def remove_stale_temporaries(root: str | os.PathLike) -> int:
    """Delete temporary files left by killed writers (``.<name>.<random>.tmp<suffix>``); returns the count."""
    n = 0
    for p in Path(root).rglob(".*"):
        if p.is_file() and _TMP.match(p.name):
            p.unlink(missing_ok=True)
            n += 1
    return n


def add_arguments(p) -> None:
    """The common --workers/--scheduler options of parallel stages."""
    p.add_argument("--workers", type=int, default=None,
                   help="run tasks on a local Dask cluster with N single-threaded workers (default: in-process)")
    p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (tcp://host:port)")


def _import_before_threads() -> None:
    """Import, in the calling thread, the extension modules that must not load while another thread
    imports: usd-core's libraries run static initializers that drop and retake the GIL while the
    dynamic loader's lock is held (``Tf_SingletonPyGILDropper``). If the cluster-start thread holds
    the GIL and loads any extension module (``dlopen`` waits for that lock) at that moment, neither
    thread can go on — seen as a `liplab evaluate --workers 2` that hung for good with the main
    thread importing ``pxr`` and the cluster thread importing ``_heapq``. With ``pxr`` (and Dask,
    which the thread would import) loaded first, the thread starts no such import."""
    import distributed  # noqa: F401
    from distributed import Client, LocalCluster  # noqa: F401
    from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdShade, UsdSkel, Vt  # noqa: F401

    try:
        from pxr import UsdValidation  # noqa: F401  (newer usd-core only)
    except ImportError:
        pass
