"""Who owns an output directory: one lock per directory, no earlier run overwritten by
accident, nothing written through a symbolic link.

A run directory (and a sweep directory) belongs to the process that holds its lock file,
``.ngorgano.lock`` (``flock``): the kernel releases the lock when the process that took it
ends, however it ends. A child process forked while the lock is held (the mesher of a
remesh) closes its copy at once, so a ``--resume`` right after a ``kill -9`` of the run is
accepted even while that child still finishes its mesh.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import weakref
from pathlib import Path
from typing import IO

from ..errors import CaseError

LOCK = ".ngorgano.lock"
#: what a run leaves in its directory: the sign that a directory holds a run
RUN_FILES = ("run.json", "result.pvd", "history.csv", "frames", "checkpoint")


#: the lock files this process holds: a forked child closes its copies (see :func:`_forked`)
_HELD: weakref.WeakSet[IO[str]] = weakref.WeakSet()


def _forked() -> None:
    """In a forked child: close the inherited lock files, so the lock ends with the parent."""
    for f in list(_HELD):
        with contextlib.suppress(OSError):
            f.close()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forked)


def lock(directory: Path, what: str = "run directory", option: str = "--out", by: str = "run") -> IO[str]:
    """Take the lock of ``directory`` (made if missing) for this process.

    Returns the open lock file; closing it releases the lock.

    Raises
    ------
    CaseError
        When another run (``by``) holds the lock (its process id is named), or the lock file is
        a symbolic link or not a regular file.
    OSError
        When the directory or its lock file cannot be made or written.
    """
    import fcntl

    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise CaseError(
            f"{option}: '{path}' is {'a symbolic link' if path.is_symlink() else 'not a regular file'}; "
            f"a {what} writes nothing through it: remove it, or give another {option}"
        )
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    f = os.fdopen(fd, "r+", encoding="utf-8")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read(32).strip() or "unknown"
        f.close()
        raise CaseError(
            f"{option}: the {what} '{directory}' is in use by another {by} (process {holder}); "
            f"wait for it, or give another {option}"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    _HELD.add(f)
    return f


def links(directory: Path, names: tuple[str, ...] = RUN_FILES) -> list[Path]:
    """The entries of ``directory`` among ``names`` that are symbolic links, and the
    entries one level inside those of them that are real directories."""
    found = []
    for name in names:
        path = directory / name
        if path.is_symlink():
            found.append(path)
        elif path.is_dir():
            found.extend(p for p in path.iterdir() if p.is_symlink())
    return found


def refuse_links(directory: Path, option: str = "--out", names: tuple[str, ...] = RUN_FILES) -> None:
    """A :class:`CaseError` if a file the run would write in ``directory`` is a symbolic link."""
    found = links(directory, names)
    if found:
        where = ", ".join(f"'{p.relative_to(directory)}'" for p in found[:3])
        raise CaseError(
            f"{option}: {where} in '{directory}' {'is a symbolic link' if len(found) == 1 else 'are symbolic links'}; "
            f"nothing is written through a link: remove {'it' if len(found) == 1 else 'them'}, or give another {option}"
        )


def holds_run(directory: Path) -> bool:
    """Whether ``directory`` holds the files of an earlier run."""
    return any(os.path.lexists(directory / name) for name in RUN_FILES)


def claim(directory: Path, *, resume: bool, overwrite: bool, option: str = "--out") -> None:
    """Check that a fresh run may write in ``directory``: refuse one that holds an earlier
    run unless ``overwrite`` (whose files this then removes) or ``resume``."""
    refuse_links(directory, option)
    if resume or not holds_run(directory):
        return
    if not overwrite:
        raise CaseError(
            f"{option}: '{directory}' holds an earlier run; continue it with --resume, replace it with "
            f"--overwrite, or give another {option}"
        )
    for name in RUN_FILES:
        path = directory / name
        if path.is_dir():
            shutil.rmtree(path)
        elif os.path.lexists(path):
            path.unlink()
