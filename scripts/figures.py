"""Render the README pictures of the built-in organ cases (pyvista, off-screen).

Runs each case through the public API unless its run directory already exists, then
renders the last frame:

* ``lung_turing``: the receptor R on the epithelium (it is not defined in the mesenchyme);
* ``limb_patterning``: AER-FGF, SHH and GREM1 on the dorsal-ventral mid-plane y = 0
  (grey: where a species is not defined, the ectoderm for SHH and GREM1);
* ``limb_growth``: the mid-plane y = 0 with its mesh at t = 0 and at the end (after the
  remeshes), coloured by AER-FGF;
* ``limb_network``: the grown bud at the end, six of its 15 species on the mid-plane
  y = 0 (``limb_network.png``) and on the outer surface of the mesenchyme seen
  from dorsal (``limb_network_surface.png``);
* ``lung_growth``: ``ngorgano.render`` of every frame as a GIF (one colour scale across its
  remeshes) and ``ngorgano.plot_history`` of its history;
* ``bone_growth``: the mid-plane z = 25 µm early and at the end, the mesh with the label
  and the tissue velocity;
* ``sbml_lung_pattern`` (``examples/lung_pattern.toml``, kinetics from SBML): the
  receptor R on the bud's surface and on the mid-plane.

(The examples in ``examples/`` make the gallery's pictures, ``docs/_static/examples/``.)

Usage::

    python scripts/figures.py                 # writes scripts/figures/*.png
    python scripts/figures.py --runs runs     # where the run directories are (or go)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyvista as pv

import ngorgano
from ngorgano.io import read_frame, region_cells

HERE = Path(__file__).resolve().parent


def ensure_run(case: str | Path, runs: Path) -> Path:
    out = runs / Path(case).stem
    if not (out / "result.pvd").is_file():
        print(f"running {case} ...", flush=True)
        ngorgano.run(case, out)
    return out


def lung(run: Path, png: Path) -> None:
    mesh = read_frame(run)
    epi = region_cells(mesh, "epithelium").extract_surface(algorithm="dataset_surface")
    p = pv.Plotter(off_screen=True, window_size=(900, 700))
    p.add_mesh(epi, scalars="R", cmap="viridis", scalar_bar_args={"title": "receptor R"})
    outer = mesh.extract_surface(algorithm="dataset_surface")
    p.add_mesh(outer, color="white", opacity=0.12)
    p.view_vector((1.0, 0.7, 0.35))
    p.camera.zoom(1.3)
    p.screenshot(str(png))


def limb(run: Path, png: Path) -> None:
    mesh = read_frame(run)
    cut = mesh.slice(normal="y", origin=(0.0, 0.0, 0.0))
    p = pv.Plotter(off_screen=True, shape=(1, 3), window_size=(1500, 520))
    for k, (field, title) in enumerate((("F", "AER-FGF"), ("S", "SHH"), ("G", "GREM1"))):
        p.subplot(0, k)
        p.add_mesh(
            cut.copy(), scalars=field, cmap="viridis", nan_color="lightgray", scalar_bar_args={"title": title}
        )
        p.view_xz()
        p.add_text(f"{title}  (posterior to the right)", font_size=10)
    p.screenshot(str(png))


def limb_growth(run: Path, png: Path) -> None:
    first, last = read_frame(run, 0), read_frame(run, -1)
    p = pv.Plotter(off_screen=True, shape=(1, 2), window_size=(1400, 620))
    clim = (0.0, float(last["F"].max()))
    for k, (mesh, title) in enumerate(((first, "t = 0"), (last, "end, after the remeshes"))):
        p.subplot(0, k)
        cut = mesh.slice(normal="y", origin=(0.0, 0.0, 0.0))
        p.add_mesh(
            cut,
            scalars="F",
            cmap="viridis",
            clim=clim,
            show_edges=True,
            edge_color="grey",
            scalar_bar_args={"title": "AER-FGF"},
        )
        p.view_xz()
        p.add_text(title, font_size=10)
    p.link_views()
    p.screenshot(str(png))


NETWORK_FIELDS = (
    ("F", "AER-FGF"),
    ("S", "SHH"),
    ("G", "GREM1"),
    ("B", "free BMP4 (log10)"),
    ("A", "RA"),
    ("H", "5' HOXD"),
)


def _network_panels(mesh: pv.DataSet, png: Path, view) -> None:
    p = pv.Plotter(off_screen=True, shape=(2, 3), window_size=(1500, 980))
    for k, (field, title) in enumerate(NETWORK_FIELDS):
        p.subplot(k // 3, k % 3)
        shown = mesh.copy()
        if field == "B":
            shown["log10 B"] = np.log10(np.maximum(shown["B"], 1e-12))
            field = "log10 B"
        p.add_mesh(
            shown, scalars=field, cmap="viridis", nan_color="lightgray", scalar_bar_args={"title": title}
        )
        view(p)
        p.add_text(f"{title}  (posterior to the right)", font_size=9)
    p.link_views()
    p.screenshot(str(png))


def limb_network(run: Path, png: Path) -> None:
    mesh = read_frame(run)
    cut = mesh.slice(normal="y", origin=(0.0, 0.0, 0.0))
    _network_panels(cut, png, lambda p: p.view_xz())
    mes = region_cells(mesh, "mesenchyme").extract_surface(algorithm="dataset_surface")
    _network_panels(
        mes, png.with_name("limb_network_surface.png"), lambda p: p.view_vector((0.25, -1.0, 0.35))
    )


def lung_growth(run: Path, gif: Path) -> None:
    ngorgano.render(run, gif, field="R", size=(480, 360))
    ngorgano.plot_history(run, gif.with_name("lung_growth_history.png"), size=(900, 600))


def bone_growth(run: Path, png: Path) -> None:
    """The mid-plane z = 25 µm of the first flowing frame and of the last: the mesh with
    the label L (the material), and the flow speed with arrows (each row its own scale)."""
    early, last = read_frame(run, 1), read_frame(run, -1)
    p = pv.Plotter(off_screen=True, shape=(2, 2), window_size=(1600, 700))
    for row, (mesh, when) in enumerate(((early, "t = 4 h"), (last, "t = 72 h"))):
        cut = mesh.slice(normal="z", origin=(0.0, 50.0, 25.0))
        cut["speed"] = np.linalg.norm(cut["velocity"], axis=1)
        vmax = float(cut["speed"].max())
        p.subplot(row, 0)
        p.add_mesh(
            cut.copy(),
            scalars="L",
            cmap="cividis",
            clim=(0, 1),
            show_edges=True,
            edge_color="grey",
            scalar_bar_args={"title": f"label L ({when})"},
        )
        p.add_text(f"{when}: mesh and label", font_size=10)
        p.view_xy()
        p.subplot(row, 1)
        p.add_mesh(
            cut.copy(),
            scalars="speed",
            cmap="viridis",
            clim=(0, vmax),
            scalar_bar_args={"title": f"speed, um/h ({when})"},
        )
        arrows = cut.glyph(orient="velocity", scale="speed", factor=40.0 / vmax, tolerance=0.03)
        p.add_mesh(arrows, color="black")
        p.add_text(f"{when}: tissue velocity", font_size=10)
        p.view_xy()
    p.link_views()
    p.screenshot(str(png))


def sbml_lung(run: Path, png: Path) -> None:
    mesh = read_frame(run)
    p = pv.Plotter(off_screen=True, window_size=(1400, 600), shape=(1, 2))
    bar = {"title": "receptor R"}
    p.add_mesh(
        mesh.extract_surface(algorithm="dataset_surface"), scalars="R", cmap="viridis", scalar_bar_args=bar
    )
    p.add_text("surface", font_size=10)
    p.view_vector((1.0, 0.7, 0.35))
    p.subplot(0, 1)
    center = mesh.center
    p.add_mesh(mesh.slice(normal="y", origin=center), scalars="R", cmap="viridis", scalar_bar_args=bar)
    p.add_mesh(mesh.extract_surface(algorithm="dataset_surface"), color="white", opacity=0.1)
    p.add_text("mid-plane", font_size=10)
    p.view_xz()
    p.screenshot(str(png))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=Path("runs"), help="run directories (default: runs)")
    args = ap.parse_args()
    pv.OFF_SCREEN = True
    for case, render, suffix in (
        ("lung_turing", lung, ".png"),
        ("limb_patterning", limb, ".png"),
        ("limb_growth", limb_growth, ".png"),
        ("limb_network", limb_network, ".png"),
        ("lung_growth", lung_growth, ".gif"),
        ("bone_growth", bone_growth, ".png"),
        (HERE.parent / "examples" / "lung_pattern.toml", sbml_lung, ".png"),
    ):
        png = HERE / "figures" / f"{'sbml_lung_pattern' if isinstance(case, Path) else case}{suffix}"
        render(ensure_run(case, args.runs), png)
        print(f"wrote {png.relative_to(HERE.parent)}")


if __name__ == "__main__":
    main()
