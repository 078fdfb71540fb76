"""Will it pattern? The predicted leading modes on the lung bud next to the simulated early pattern.

The ligand–receptor model (a = 0.1, b = 0.9, d = 20, γ = 1, D_R = 60 µm²) in both tissues of
the `lung_bud` preset, from steady state ± 1% noise. `ngorgano.turing` gives the leading
modes of the discrete system; the run (default settings) is stopped at the end of the
linear phase, when the deviation from the steady state is about 10% of it. Prints the growth rate
measured in the run against the predicted one and how much of the simulated deviation lies
in the span of the predicted growing modes; writes ``scripts/figures/will_it_pattern.png``.

Run::

    python scripts/will_it_pattern.py            # about 2 minutes on 2 cores
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import ngorgano

CASE = {
    "name": "lung_bud_lr",
    "parameters": {"a": 0.1, "b": 0.9, "g": 1.0, "d": 20.0, "D_R": 60.0},
    "geometry": {"preset": "lung_bud"},
    "species": {
        "R": {"D": "D_R", "initial": "(a + b)*(1 + 0.01*noise(10))"},
        "L": {"D": "d*D_R", "initial": "b/(a + b)^2*(1 + 0.01*noise(10, 1))"},
    },
    "reactions": {"R": "g*(a - R + R^2*L)", "L": "g*(b - R^2*L)"},
    "time": {"t_end": 60.0},
    "output": {"every": 2.0},
}
MODES = 12


def rms(v: np.ndarray, m: np.ndarray) -> float:
    return math.sqrt(m @ v**2 / m.sum())


def main() -> None:
    case = ngorgano.Case.from_dict(CASE)
    mesh = ngorgano.build_mesh(case.geometry)
    report = ngorgano.turing(case, n_modes=MODES, mesh=mesh)
    growing = [m for m in report.modes if m.sigma.real > 0]
    print(
        f"{len(growing)} of the {MODES} leading discrete modes grow; fastest sigma = {report.modes[0].sigma.real:.4f} "
        f"(planar band peak {report.primary.dispersion.fastest_sigma:.4f}), wavelength "
        f"{report.primary.dispersion.wavelength:.1f} µm"
    )
    frames = ngorgano.Snapshots()
    result = ngorgano.run(case, mesh=mesh, observers=[frames])
    disc = result.simulation.disc
    m = disc.mass
    star = np.array([1.0, 0.9])
    dev = np.array([rms(u[0] - star[0], m) for u in frames.u])
    t = np.array(frames.t)
    end = int(np.argmax(dev > 0.1)) if (dev > 0.1).any() else len(t) - 1  # end of the linear phase
    window = slice(max(1, end - 8), end)
    slope = np.polyfit(t[window], np.log(dev[window]), 1)[0]
    print(
        f"run: {result.steps_accepted} steps; growth rate of |R - R*| over t = {t[window][0]:g}..{t[window][-1]:g}: {slope:.4f}"
    )
    # projection of the deviation (both species, mass-weighted) onto the span of the growing modes
    x = (frames.u[end] - star[:, None]).ravel()
    w = np.tile(m, 2)
    basis = np.array([np.nan_to_num(g.vector).ravel() for g in growing]).T
    q, _ = np.linalg.qr(basis * np.sqrt(w)[:, None])
    xs = x * np.sqrt(w)
    kept = np.linalg.norm(q @ (q.T @ xs)) / np.linalg.norm(xs)
    print(
        f"at t = {t[end]:g} the deviation keeps {kept:.1%} of its L2 norm in the span of the {len(growing)} growing modes"
    )

    import pyvista as pv

    from ngorgano.io import tet_grid
    from ngorgano.shapes.geometry import cell_arrays

    tets, _, _ = cell_arrays(mesh, disc.points)
    grid = tet_grid(disc.points, tets)
    grid.point_data["mode"] = report.modes[0].vector[0]
    grid.point_data["deviation"] = frames.u[end][0] - star[0]
    surf = grid.extract_surface(algorithm="dataset_surface")
    with pv.vtk_verbosity("off"):
        p = pv.Plotter(off_screen=True, shape=(1, 2), window_size=(1400, 620))
        p.subplot(0, 0)
        p.add_mesh(surf, scalars="mode", cmap="coolwarm", show_scalar_bar=False)
        p.add_text(f"predicted: fastest mode, sigma = {report.modes[0].sigma.real:.3f}", font_size=10)
        p.subplot(0, 1)
        p.add_mesh(surf.copy(), scalars="deviation", cmap="coolwarm", show_scalar_bar=False)
        p.add_text(f"simulated: R - R* at t = {t[end]:g} (rate {slope:.3f})", font_size=10)
        p.link_views()
        p.view_isometric()
        out = Path(__file__).parent / "figures" / "will_it_pattern.png"
        p.screenshot(str(out))
        p.close()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
