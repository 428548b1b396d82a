"""Deterministic numerics: every liplab process runs its BLAS on one thread.

Multi-threaded OpenBLAS does not give the same last bits from run to run: some routines (the
Cholesky and eigen solves of the ridge sweep among them) split their reductions by whichever
thread is free, so on a loaded machine the same call with 2 threads returns different digits
(measured: the per-frame errors of a model trained in-process differed from the 1-/2-worker run
in the 9th digit whenever another process kept one core busy). With one BLAS thread per process,
the in-process run, every Dask worker (already single-threaded) and every load give identical
bits. Parallelism comes from processes instead (``--workers N``, :mod:`liplab.parallel`).

``LIPLAB_BLAS_THREADS=N`` opts out (N threads; results may then differ in the last bits).
:func:`pin_blas_threads` is called when :mod:`liplab` is imported: it sets the thread variables
that a BLAS library reads when it loads (for libraries loaded later, e.g. SciPy's) and limits the
libraries that are already loaded.
"""

from __future__ import annotations

import os
import sys

#: variables that BLAS libraries read when they are loaded
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def blas_threads() -> int:
    """The BLAS thread count liplab runs with: 1 unless ``LIPLAB_BLAS_THREADS`` says otherwise."""
    raw = os.environ.get("LIPLAB_BLAS_THREADS", "1").strip() or "1"
    try:
        n = int(raw)
    except ValueError:
        n = 1
    return max(1, n)


def pin_blas_threads() -> int:
    """Run BLAS on :func:`blas_threads` threads in this process (and in the processes it starts)."""
    n = blas_threads()
    for k in BLAS_THREAD_VARIABLES:
        os.environ[k] = str(n)
    if "numpy" in sys.modules or "scipy" in sys.modules:    # already loaded: its thread count is set at load
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
            return n
        threadpool_limits(limits=n, user_api="blas")
    return n
