"""Helpers for tests that run the ``ngorgano`` command in a subprocess and read its frames."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

TIMEOUT = 120


def ngorgano(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ngorgano", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )


def error_line(proc: subprocess.CompletedProcess[str], code: int, warnings: bool = False) -> str:
    """Assert the exit code and a one-line stderr without traceback; return that line. With
    ``warnings``, lines the library logged before the failure (``warning: ...``, each saying
    something of its own, such as a remesh that kept a poor mesh) may precede it."""
    report = f"exit {proc.returncode}\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}"
    assert proc.returncode == code, report
    assert "Traceback" not in proc.stderr, report
    lines = proc.stderr.splitlines()
    if warnings:
        lines = [line for line in lines if not line.startswith("warning: ")]
    assert len(lines) == 1, f"stderr must be exactly one line\n{report}"
    return lines[0]


def read_history(path: Path) -> tuple[list[str], dict[str, list[float]]]:
    """The columns of a ``history.csv`` and its values by column."""
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        columns = list(reader.fieldnames or [])
    return columns, {c: [float(r[c]) for r in rows] for c in columns}


def domain_vertices(frame, name: str):
    """Vertices of the cells of one region of a frame (its closure, interfaces included)."""
    import numpy as np
    import pyvista as pv

    from ngorgano.io import field_strings

    names = field_strings(frame.field_data)
    cells = np.flatnonzero(frame.cell_data["region"] == names.index(name))
    return np.unique(frame.cells_dict[pv.CellType.TETRA][cells])


def centroid(frame, field: str):
    """The centroid of a species in a frame, weighted by its vertex values (0 where it does
    not live)."""
    import numpy as np

    c = np.nan_to_num(frame.point_data[field])
    return (frame.points * c[:, None]).sum(axis=0) / c.sum()
