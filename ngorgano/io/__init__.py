"""File formats: VTK frames and ParaView collections, atomic writes."""

from .vtk import (
    atomic_write_text,
    discard_temporary,
    field_strings,
    fresh_temporary,
    path_inside,
    positive_tets,
    pvd_frames,
    read_frame,
    read_grid,
    read_pvd,
    region_cells,
    tet_grid,
    write_pvd,
    write_vtu,
)

__all__ = [
    "atomic_write_text",
    "discard_temporary",
    "field_strings",
    "fresh_temporary",
    "path_inside",
    "positive_tets",
    "pvd_frames",
    "read_frame",
    "read_grid",
    "read_pvd",
    "region_cells",
    "tet_grid",
    "write_pvd",
    "write_vtu",
]
