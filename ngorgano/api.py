"""The public entry point: run a case and get a :class:`Result` (the CLI calls this too)."""

from __future__ import annotations

import time as _clock
from collections.abc import Callable, Iterable
from pathlib import Path

from .case import Case, load_case
from .errors import NgorganoError
from .observers import History, Progress, ProgressInfo, RunDirectory
from .simulation import Observer, Result, Simulation, located
from .threads import set_threads


def run(
    case: Case | str | Path,
    out: str | Path | None = None,
    *,
    overrides: Iterable[str] = (),
    progress: Callable[[ProgressInfo], None] | None = None,
    observers: Iterable[Observer] = (),
    threads: int | None = None,
    mesh=None,
) -> Result:
    """Run a case to its ``t_end``.

    Parameters
    ----------
    case
        A :class:`Case`, a path to a TOML file, or a built-in case name.
    out
        Run directory (frames, ``result.pvd``, ``history.csv``, ``run.json``); ``None``
        writes nothing and only returns the result.
    overrides
        ``key.path=value`` strings (only when ``case`` is a file or name).
    progress
        Called with a :class:`ProgressInfo` about twice a second.
    threads
        NGSolve threads (default 1).

    Returns
    -------
    Result
        Final state, history arrays and paths. A numerical failure raises
        :class:`~ngorgano.errors.NumericalError` after the run directory records it.
    """
    if not isinstance(case, Case):
        case = load_case(case, overrides)
    set_threads(threads)
    history = History()
    obs: list[Observer] = [history]
    if out is not None:
        obs.append(RunDirectory(out, history))
    if progress is not None:
        obs.append(Progress(progress))
    obs.extend(observers)
    start = _clock.time()
    with located(case):
        sim = Simulation(case, mesh=mesh, observers=obs)
    status, message = "completed", None
    try:
        sim.run()
    except NgorganoError as exc:
        status, message = "failed", str(exc)
        raise
    finally:
        result = Result(
            case=case,
            status=status,
            message=message,
            t=sim.t,
            names=sim.names,
            u=sim.u,
            history=history.arrays(),
            directory=Path(out) if out is not None else None,
            steps_accepted=sim.stats.accepted,
            steps_rejected=sim.stats.rejected,
            wall_time=_clock.time() - start,
            simulation=sim,
            remesh_events=tuple(sim.remesh_events),
        )
    return result
