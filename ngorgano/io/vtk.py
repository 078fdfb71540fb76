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
    tmp = fresh_temporary(path.with_name(f".{path.name}.tmp"))
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        discard_temporary(tmp)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        discard_temporary(tmp)
        raise


def fresh_temporary(tmp: Path) -> Path:
    """``tmp`` with nothing at it: a file or symbolic link a killed run left there is removed
    (the link itself, never what it points to), so no write goes through a link."""
    if os.path.lexists(tmp):
        tmp.unlink()
    return tmp


def discard_temporary(tmp: Path) -> None:
    """Remove a temporary file a failed write left behind, if any."""
    try:
        if os.path.lexists(tmp):
            tmp.unlink()
    except OSError:
        pass


def positive_tets(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    r"""``tets`` with every tetrahedron ordered to positive volume in VTK's convention.

    VTK's tetrahedron (0, 1, 2, 3) is positive when
    :math:`(x_1 - x_0)\cdot((x_2 - x_0)\times(x_3 - x_0)) > 0`; Netgen orders its elements the
    other way. Swapping vertices 1 and 2 of a negative one flips its sign.
    """
    from ..shapes.geometry import tet_determinants

    tets = np.asarray(tets, np.int64)
    det = tet_determinants(points, tets)
    out = tets.copy()
    neg = det < 0
    out[neg, 1], out[neg, 2] = tets[neg, 2], tets[neg, 1]
    return out


def tet_grid(points: np.ndarray, tets: np.ndarray):
    """A pyvista unstructured grid of tetrahedra (0-based vertex indices), each of positive
    volume (see :func:`positive_tets`)."""
    import pyvista as pv

    ne = len(tets)
    tets = positive_tets(points, tets)
    cells = np.hstack([np.full((ne, 1), 4, dtype=np.int64), tets]).ravel()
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
        Lists of strings stored with the grid (e.g. region names), each as one ``uint8``
        array of its UTF-8 text, one string per line: VTK's string arrays are not read by
        meshio (see :func:`field_strings`).
    """
    grid = tet_grid(points, tets)
    for name, values in point_data.items():
        grid.point_data[name] = np.asarray(values)
    for name, values in cell_data.items():
        grid.cell_data[name] = np.asarray(values)
    for name, values in (field_data or {}).items():
        grid.field_data[name] = np.frombuffer("\n".join(values).encode(), np.uint8)
    tmp = fresh_temporary(path.with_name(f".{path.stem}.tmp{path.suffix}"))
    try:
        grid.save(tmp, binary=True)
        os.replace(tmp, path)
    except BaseException:
        discard_temporary(tmp)
        raise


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


def read_pvd(path: Path) -> list[tuple[float, str]]:
    """The ``(time, relative file)`` entries of a collection written by :func:`write_pvd`."""
    import xml.etree.ElementTree as ET

    return [(float(d.get("timestep")), d.get("file")) for d in ET.parse(path).iter("DataSet")]


def field_strings(field_data: Mapping, name: str = "region_names") -> list[str]:
    """The strings stored by :func:`write_vtu` under ``name`` in a grid's field data.

    Works with pyvista's ``grid.field_data`` and meshio's ``mesh.field_data`` alike.
    """
    values = np.asarray(field_data[name])
    if values.dtype.kind in "US" or values.dtype == object:  # a string array
        return [str(v) for v in values.ravel()]
    text = values.astype(np.uint8).tobytes().decode()
    return text.split("\n") if text else []


def read_frame(run: str | Path, index: int = -1):
    """One frame of a run directory as a pyvista grid (default: the last).

    The grid has the species as point arrays and ``region`` / ``quality`` as cell arrays;
    ``field_strings(grid.field_data)`` names the region indices.
    """
    import pyvista as pv

    reader = pv.get_reader(str(Path(run) / "result.pvd"))
    reader.set_active_time_point(range(len(reader.time_values))[index])
    data = reader.read()
    return data[0] if isinstance(data, pv.MultiBlock) else data


def region_cells(grid, name: str):
    """The cells of one named region of a frame (see :func:`read_frame`)."""
    names = field_strings(grid.field_data)
    k = names.index(name)
    return grid.threshold([k - 0.5, k + 0.5], scalars="region")
