"""Grow the lung bud (built-in case ``lung_growth``) through several remeshes.

The epithelium moves along its normal at a speed proportional to the signalling complex
R²L (receptor R in the epithelium, ligand L made in the mesenchyme, Turing kinetics);
when elements degrade or the surface has stretched, the mesh is rebuilt from the current
shape and the run goes on. After the run this script reads the frames back and prints,
per output time: the remeshes so far, the epithelium's volume, how many separate R²L
spots (connected patches of the surface in the signal's top decile) the epithelium has,
and the normal speed at the spots against the rest. It renders the epithelium before and
after the first remesh (with the mesh edges) and at the end.

Usage::

    python scripts/lung_growth.py                        # writes runs/lung_growth/
    python scripts/lung_growth.py --set time.t_end=150 --figures out/
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import ngorgano
from ngorgano.io import read_frame, region_cells


def epithelium(run: Path, index: int):
    """The epithelium's outer surface in one frame, with R²L and the normal speed."""
    grid = read_frame(run, index)
    surf = region_cells(grid, "epithelium").extract_surface(algorithm="dataset_surface")
    surf = surf.compute_normals(point_normals=True, cell_normals=False, auto_orient_normals=True)
    surf["R2L"] = surf["R"] ** 2 * surf["L"]
    surf["speed"] = np.einsum("ij,ij->i", surf["velocity"], surf["Normals"])
    return grid, surf


def spots(surf) -> int:
    """Connected patches of the surface where R²L is in its top decile."""
    high = surf.threshold(float(np.quantile(surf["R2L"], 0.9)), scalars="R2L")
    return 0 if high.n_cells == 0 else len(np.unique(high.connectivity()["RegionId"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=Path("runs/lung_growth"))
    ap.add_argument("--figures", type=Path, default=Path(__file__).parent / "figures")
    args = ap.parse_args()

    case = ngorgano.load_case("lung_growth", args.overrides)
    result = ngorgano.run(case, args.out, overwrite=True)
    h = result.history
    print(
        f"t = {result.t:g}: {result.steps_accepted} steps, {len(result.remesh_events)} remeshes, wall {result.wall_time:.0f} s"
    )
    for e in result.remesh_events:
        print(
            f"  remesh at t = {e.t:7.2f} ({e.reason}): quality {e.quality_before:.3f} -> {e.quality_after:.3f}, "
            f"{e.elements_before} -> {e.elements_after} tets, {e.wall_seconds:.1f} s"
        )
    print("   t  remeshes  epithelium µm³  spots  speed at spots / elsewhere (µm per unit time)")
    for k, t in enumerate(h["t"]):
        grid, surf = epithelium(args.out, k)
        volume = abs(region_cells(grid, "epithelium").volume)
        top = surf["R2L"] >= np.quantile(surf["R2L"], 0.9)
        print(
            f"{t:5.0f}  {int(h['remeshes'][k]):8d}  {volume:14.4g}  {spots(surf):5d}  "
            f"{surf['speed'][top].mean():.3f} / {surf['speed'][~top].mean():.3f}"
        )
    first = next((k for k, n in enumerate(h["remeshes"]) if n > 0), None)
    args.figures.mkdir(parents=True, exist_ok=True)
    if first is not None:
        pair = [first - 1, first]
        render(pair, h["t"][pair], args.out, args.figures / "lung_growth_remesh.png", edges=True)
    render([-1], h["t"][-1:], args.out, args.figures / "lung_growth.png", edges=False)
    print(f"wrote figures to {args.figures}")


def render(indices: list[int], times, run: Path, png: Path, edges: bool) -> None:
    import pyvista as pv

    pv.OFF_SCREEN = True
    p = pv.Plotter(off_screen=True, shape=(1, len(indices)), window_size=(700 * len(indices), 800))
    shown = [epithelium(run, k) for k in indices]
    clim = (0.0, max(float(np.quantile(surf["R2L"], 0.99)) for _, surf in shown))
    for j, (grid, surf) in enumerate(shown):
        p.subplot(0, j)
        p.add_mesh(
            surf,
            scalars="R2L",
            cmap="magma",
            clim=clim,
            show_edges=edges,
            edge_color="grey",
            scalar_bar_args={"title": "signal R²L"},
        )
        if not edges:
            p.add_mesh(grid.extract_surface(algorithm="dataset_surface"), color="white", opacity=0.12)
        p.add_text(f"t = {times[j]:g}", font_size=12)
        p.view_vector((1.0, 0.7, 0.35))
        p.reset_camera()
        p.camera.zoom(1.1 if edges else 2.0)
    p.screenshot(str(png))


if __name__ == "__main__":
    main()
