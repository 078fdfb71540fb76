"""Grow the lung bud (built-in case ``lung_growth``) and measure where it bulged.

The epithelium moves along its normal at a speed proportional to the signalling complex
R²L. After the run, this script compares the normal displacement of the epithelial
surface where R²L is high (its top decile, the pattern's peaks) with where it is low
(the bottom decile, the troughs), prints both, and renders the grown bud.

Usage::

    python scripts/lung_growth.py                       # writes runs/lung_growth/
    python scripts/lung_growth.py --set geometry.maxh=30 --png bud.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import ngorgano


class Keep(ngorgano.Observer):
    """Keep the simulation object to inspect the final state."""

    def start(self, sim):
        self.sim = sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=Path("runs/lung_growth"))
    ap.add_argument("--png", type=Path, default=Path(__file__).parent / "figures" / "lung_growth.png")
    args = ap.parse_args()

    keep = Keep()
    case = ngorgano.load_case("lung_growth", args.overrides)
    result = ngorgano.run(case, args.out, observers=[keep])
    sim = keep.sim
    g = sim.growth
    moving = g.moving
    R, L = sim.field("R"), sim.field("L")
    signal = (R**2 * L)[moving]
    # outward normal displacement of each epithelial-surface vertex since t = 0
    from ngorgano.growth import _vertex_normals

    n0 = _vertex_normals(g.reference, g.tris, sim.disc.nv, g.tri_sign)[moving]
    disp = np.einsum("ij,ij->i", sim.disc.points[moving] - g.reference[moving], n0)
    hi = signal >= np.quantile(signal, 0.9)
    lo = signal <= np.quantile(signal, 0.1)
    print(
        f"t = {result.t:g}: {result.steps_accepted} steps, wall {result.wall_time:.1f} s, "
        f"worst quality {sim.min_quality:.3f}"
    )
    print(f"epithelium volume {sim.disc.domain_mass['epithelium'].sum():.4g} µm³")
    print(
        f"normal displacement: peaks of R²L (top 10%) {disp[hi].mean():.2f} µm, "
        f"troughs (bottom 10%) {disp[lo].mean():.2f} µm, ratio {disp[hi].mean() / disp[lo].mean():.1f}"
    )
    render(args.out, args.png)
    print(f"wrote {args.png}")


def render(run: Path, png: Path) -> None:
    import pyvista as pv

    pv.OFF_SCREEN = True
    from ngorgano.io import read_frame, region_cells

    mesh = read_frame(run)
    epi = region_cells(mesh, "epithelium").extract_surface(algorithm="dataset_surface")
    epi["R²L"] = epi["R"] ** 2 * epi["L"]
    p = pv.Plotter(off_screen=True, window_size=(900, 700))
    p.add_mesh(epi, scalars="R²L", cmap="magma", scalar_bar_args={"title": "signal R²L"})
    p.add_mesh(mesh.extract_surface(algorithm="dataset_surface"), color="white", opacity=0.12)
    p.view_vector((1.0, 0.7, 0.35))
    p.camera.zoom(1.3)
    png.parent.mkdir(parents=True, exist_ok=True)
    p.screenshot(str(png))


if __name__ == "__main__":
    main()
