"""NGSolve threading: one place decides whether heavy work runs in a TaskManager.

NGSolve's TaskManager workers spin-wait. On a shared or oversubscribed machine that makes
small operations (a CG iteration on a few thousand unknowns) many times slower than one
thread, so ngorgano runs single-threaded unless asked otherwise (``--threads N``,
:func:`set_threads`); with one thread no TaskManager is entered at all.

The BLAS libraries loaded with numpy and NGSolve (OpenBLAS) start one thread per core of
their own. A run holds them to the same number (:func:`blas_threads`, with threadpoolctl):
their extra threads cost CPU time without saving wall time, and on a machine whose cores
run a sweep's other members that CPU is taken from them.
"""

from __future__ import annotations

import contextlib

DEFAULT_THREADS = 1
_threads = DEFAULT_THREADS


def set_threads(threads: int | None) -> int:
    """Use ``threads`` NGSolve threads (None: the default, 1); return the number set."""
    import ngsolve as ngs

    global _threads
    _threads = max(1, DEFAULT_THREADS if threads is None else int(threads))
    ngs.SetNumThreads(_threads)
    return _threads


def blas_threads():
    """A context in which the BLAS libraries use as many threads as NGSolve (:func:`set_threads`);
    on exit each gets its own number back (so the libraries a run uses are loaded first)."""
    import ngsolve  # noqa: F401, PLC0415 - its OpenBLAS
    import scipy.linalg  # noqa: F401, PLC0415 - scipy's OpenBLAS (scipy.sparse alone does not load it)
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=_threads, user_api="blas")


def parallel():
    """``ngsolve.TaskManager()`` when more than one thread is set, else a no-op context."""
    if _threads > 1:
        import ngsolve as ngs

        return ngs.TaskManager()
    return contextlib.nullcontext()
