"""One output file written safely: under a temporary name next to it, renamed when complete.

An operating-system failure (a folder that is a file or does not exist, a read-only or full
disk, ``/proc``) becomes an :class:`~ngorgano.errors.OutputError` that names the file, and
the temporary file is removed, so a failed write leaves nothing behind.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import NgorganoError, OutputError


def temporary_names(path: Path) -> tuple[Path, Path]:
    """The temporary names the package writes ``path`` under before renaming it:
    ``.name.tmp`` (text files) and ``.stem.tmp.suffix`` (files whose writer picks the
    format by the suffix)."""
    return path.with_name(f".{path.name}.tmp"), path.with_name(f".{path.stem}.tmp{path.suffix}")


def discard_temporaries(path: Path) -> None:
    """Remove what a failed write of ``path`` left under its temporary names, if anything
    (a symbolic link itself, never what it points to)."""
    for tmp in temporary_names(path):
        try:
            if os.path.lexists(tmp):
                tmp.unlink()
        except OSError:
            pass


def cannot_write(path: Path, exc: OSError, option: str | None = "--out") -> OutputError:
    """The :class:`OutputError` for ``path`` that ``exc`` stopped: the file (after
    ``option``, if given) and the reason in words, e.g. ``--out a/x.png: cannot write:
    'a' is not a directory``."""
    path = Path(path)
    reason = exc.strerror or "the file could not be written"
    blocker = next((p for p in path.parents if os.path.lexists(p)), None)
    if blocker is not None and not blocker.is_dir():
        reason = f"'{blocker}' is not a directory"
    elif exc.errno == errno.ENOENT and not path.parent.exists():
        reason = f"the folder '{path.parent}' does not exist"
    where = f"{option} {path}" if option else str(path)
    return OutputError(f"{where}: cannot write: {reason}")


@contextmanager
def output_file(path: Path, option: str | None = "--out", *, make_folder: bool = True) -> Iterator[Path]:
    """The temporary name to write ``path`` to; renamed to ``path`` when the block ends.

    The temporary file is made (empty) on entry, so a path that cannot be written is an
    error before the block does any work.

    Parameters
    ----------
    path
        The file to write.
    option
        The option that named it, for the message (``None``: the file alone).
    make_folder
        Make the missing folders above ``path`` first.

    Raises
    ------
    OutputError
        When the file cannot be written (the temporary file is removed).

    Examples
    --------
    >>> with output_file(Path("out.txt")) as tmp:  # doctest: +SKIP
    ...     tmp.write_text("done")
    """
    tmp = temporary_names(path)[1]
    try:
        if make_folder:
            path.parent.mkdir(parents=True, exist_ok=True)
        if os.path.lexists(tmp):  # left by a killed process: never written through
            tmp.unlink()
        # made empty at once, so a path that cannot be written fails before any work is done
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644))
        yield tmp
        os.replace(tmp, path)
    except NgorganoError:
        raise
    except OSError as exc:
        raise cannot_write(path, exc, option) from None
    finally:
        discard_temporaries(path)
