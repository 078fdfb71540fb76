"""NGSolve threading: one place decides whether heavy work runs in a TaskManager.

NGSolve's TaskManager workers spin-wait. On a shared or oversubscribed machine that makes
small operations (a CG iteration on a few thousand unknowns) many times slower than one
thread, so ngorgano runs single-threaded unless asked otherwise (``--threads N``,
:func:`set_threads`); with one thread no TaskManager is entered at all.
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


def parallel():
    """``ngsolve.TaskManager()`` when more than one thread is set, else a no-op context."""
    if _threads > 1:
        import ngsolve as ngs

        return ngs.TaskManager()
    return contextlib.nullcontext()
