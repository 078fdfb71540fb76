"""File formats: VTK frames and ParaView collections, atomic writes."""

from .vtk import (
    atomic_write_text,
    field_strings,
    positive_tets,
    read_frame,
    read_pvd,
    region_cells,
    tet_grid,
    write_pvd,
    write_vtu,
)

__all__ = [
    "atomic_write_text",
    "field_strings",
    "positive_tets",
    "read_frame",
    "read_pvd",
    "region_cells",
    "tet_grid",
    "write_pvd",
    "write_vtu",
]
