"""The executor seam: per-take (or per-chunk) stage tasks in-process or on a Dask cluster.

Stages are pure functions of inputs on the dataset layer that write their outputs atomically to
the shared dataset root and return a small summary; the coordinator never holds the data.

* default (``workers=None``): tasks run in this process, one after the other (no Dask import);
* ``workers=N``: a ``distributed.LocalCluster`` of N single-threaded worker processes, with
  BLAS/OpenMP/Open3D threads set to 1 per worker;
* ``scheduler="tcp://host:port"``: an existing Dask cluster.

A failing task is retried (``retries``) and, if it still fails, reported with its label (take,
frame range) after the other tasks have finished. A worker that dies mid-task has its task re-run
elsewhere by the scheduler; atomic writes mean no half-written file is ever left under a final
name (stale temporary files of a killed worker are removed by :func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from liplab.errors import LiplabError
from liplab.log import log, progress

SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "NUMEXPR_NUM_THREADS": "1", "LIPLAB_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2"}


@dataclass
class Task:
    """One unit of work: ``fn(*args)``; ``label`` names it in progress and errors (e.g. "S1/test_01 0-49")."""

    fn: Callable
    args: tuple
    label: str


class TaskFailures(LiplabError):
    """Some tasks failed after their retries; the message lists them (one line)."""


class Executor:
    def __init__(self, workers: int | None = None, scheduler: str | None = None, *, retries: int = 2):
        if workers is not None and workers < 1:
            raise LiplabError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.scheduler = scheduler
        self.retries = retries
        self._client = None
        self._cluster = None

    @property
    def distributed(self) -> bool:
        return self.workers is not None or self.scheduler is not None

    def __enter__(self):
        if self.distributed:
            from distributed import Client, LocalCluster

            if self.scheduler:
                self._client = Client(self.scheduler)
            else:
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                             env=dict(SINGLE_THREAD_ENV), dashboard_address=":0",
                                             silence_logs=40)
                self._client = Client(self._cluster)
            link = getattr(self._client, "dashboard_link", None)
            log(f"Dask cluster with {len(self._client.scheduler_info().get('workers', {}))} worker(s); "
                f"dashboard: {link}")
        return self

    def __exit__(self, *exc):
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None

    def run(self, tasks: list[Task], *, desc: str) -> list[Any]:
        """Results in task order; raises :class:`TaskFailures` naming every failed task at the end."""
        results: list[Any] = [None] * len(tasks)
        failed: list[str] = []
        if not self.distributed:
            for i, t in enumerate(progress(tasks, desc=desc, total=len(tasks), unit="task")):
                try:
                    results[i] = _with_retries(t, self.retries)
                except LiplabError as err:
                    failed.append(f"{t.label}: {err}")
        else:
            from distributed import as_completed

            futures = {}
            for i, t in enumerate(tasks):
                f = self._client.submit(t.fn, *t.args, retries=self.retries, pure=False,
                                        key=f"{_safe(t.label)}-{i}-{os.getpid()}")
                futures[f] = i
            bar = progress(as_completed(list(futures)), desc=desc, total=len(tasks), unit="task")
            for f in bar:
                i = futures[f]
                try:
                    results[i] = f.result()
                except Exception as err:  # noqa: BLE001 - reported with the task's label
                    failed.append(f"{tasks[i].label}: {type(err).__name__}: {' '.join(str(err).split())}")
        if failed:
            raise TaskFailures(f"{len(failed)} of {len(tasks)} {desc} task(s) failed: " + "; ".join(failed))
        return results


def _with_retries(t: Task, retries: int):
    last = None
    for _ in range(retries + 1):
        try:
            return t.fn(*t.args)
        except LiplabError:
            raise                      # bad input: retrying cannot help
        except Exception as err:  # noqa: BLE001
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
