"""VTU frames (pyvista) and the ``.pvd`` collection that lists them.

Every file is written under a temporary name in the same directory and renamed, so a
killed run never leaves a half-written frame, and the collection only ever lists
frames that are complete.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and an atomic rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def tet_grid(points: np.ndarray, tets: np.ndarray):
    """A pyvista unstructured grid of tetrahedra (0-based vertex indices)."""
    import pyvista as pv

    ne = len(tets)
    cells = np.hstack([np.full((ne, 1), 4, dtype=np.int64), tets.astype(np.int64)]).ravel()
    return pv.UnstructuredGrid(
        cells, np.full(ne, pv.CellType.TETRA, dtype=np.uint8), np.asarray(points, float)
    )


def write_vtu(
    path: Path,
    points: np.ndarray,
    tets: np.ndarray,
    point_data: Mapping[str, np.ndarray],
    cell_data: Mapping[str, np.ndarray],
    field_data: Mapping[str, Sequence[str]] | None = None,
) -> None:
    """Write a tetrahedral unstructured grid as binary VTU, atomically.

    Parameters
    ----------
    points
        (nv, 3) vertex coordinates.
    tets
        (ne, 4) 0-based vertex indices.
    point_data, cell_data
        Arrays of length nv and ne.
    field_data
        Lists of strings stored with the grid (e.g. region names).
    """
    grid = tet_grid(points, tets)
    for name, values in point_data.items():
        grid.point_data[name] = np.asarray(values)
    for name, values in cell_data.items():
        grid.cell_data[name] = np.asarray(values)
    for name, values in (field_data or {}).items():
        grid.field_data[name] = np.array(list(values))
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    grid.save(tmp, binary=True)
    os.replace(tmp, path)


def write_pvd(path: Path, entries: Sequence[tuple[float, str]]) -> None:
    """Write a ParaView collection listing ``(time, relative file)`` entries, atomically."""
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
        "  <Collection>",
    ]
    for t, file in entries:
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(file)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    atomic_write_text(path, "\n".join(lines))


def read_frame(run: str | Path, index: int = -1):
    """One frame of a run directory as a pyvista grid (default: the last).

    The grid has the species as point arrays and ``region`` / ``quality`` as cell arrays;
    ``grid.field_data["region_names"]`` names the region indices.
    """
    import pyvista as pv

    reader = pv.get_reader(str(Path(run) / "result.pvd"))
    reader.set_active_time_point(range(len(reader.time_values))[index])
    data = reader.read()
    return data[0] if isinstance(data, pv.MultiBlock) else data


def region_cells(grid, name: str):
    """The cells of one named region of a frame (see :func:`read_frame`)."""
    names = [str(n) for n in grid.field_data["region_names"]]
    k = names.index(name)
    return grid.threshold([k - 0.5, k + 0.5], scalars="region")
