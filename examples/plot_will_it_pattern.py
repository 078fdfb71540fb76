r"""
Will it pattern? The linear analysis against a run
==================================================

Before a long run, :func:`ngorgano.turing` says whether noise around the homogeneous state
will grow into a pattern, at which rate and with which wavelength. This example takes the
ligand–receptor model in both tissues of the lung bud,

.. math::

    \partial_t R = D_R \Delta R + \gamma (a - R + R^2 L), \qquad
    \partial_t L = d D_R \Delta L + \gamma (b - R^2 L),

(:math:`a = 0.1`, :math:`b = 0.9`, :math:`d = 20`, :math:`\gamma = 1`,
:math:`D_R = 60\,\mu\mathrm m^2`), computes the dispersion relation
:math:`\sigma(k^2) = \max \operatorname{Re} \lambda(J - k^2 D)` and the leading modes of the
discrete system on the bud's mesh, and then runs the model (default settings) from the
steady state :math:`R^* = 1`, :math:`L^* = 0.9` with 1% noise until the end of its linear
phase. In that phase the deviation grows as :math:`\|R - R^*\| \propto e^{\sigma t}`.

Run it (about a minute)::

    python examples/plot_will_it_pattern.py            # runs/will_it_pattern, t_end = 16

What you should see: the predicted wavelength (100 µm) and growth rate of the fastest
discrete mode (:math:`\sigma \approx 0.263`, as fast as the planar band's peak), then the
growth rate of the RMS deviation measured in the run: a little slower (about 0.22), since
the noise seeds a mixture of the hundreds of modes in the band, not only the fastest.
The picture: left the fastest predicted mode (``modes.png`` of the analysis), right the
simulated :math:`R` at the end of the run: the spots have the predicted spacing.

.. image:: /_static/examples/will_it_pattern.png
   :alt: the predicted leading mode next to the simulated pattern on the lung bud
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import ngorgano

REPO = Path(__file__).resolve().parents[1]
CASE = {
    "name": "will_it_pattern",
    "parameters": {"a": 0.1, "b": 0.9, "g": 1.0, "d": 20.0, "D_R": 60.0},
    "geometry": {"preset": "lung_bud"},
    "species": {
        "R": {"D": "D_R", "initial": "(a + b)*(1 + 0.01*noise(10))"},
        "L": {"D": "d*D_R", "initial": "b/(a + b)^2*(1 + 0.01*noise(10, 1))"},
    },
    "reactions": {"R": "g*(a - R + R^2*L)", "L": "g*(b - R^2*L)"},
}


@dataclass
class Outcome:
    """The prediction and what the run measured."""

    predicted_sigma: float  # the fastest discrete mode's growth rate
    wavelength: float  # the planar fastest wavelength
    measured_sigma: float  # growth rate of the RMS deviation |R - R*| in the run
    deviation: float  # the RMS deviation at the end


def main(argv: list[str] | None = None) -> Outcome:
    """Analyse, run, compare; write the run directory, the analysis and the picture."""
    cli = argparse.ArgumentParser(description="Will it pattern? The linear analysis against a run")
    cli.add_argument("--out", type=Path, default=Path("runs/will_it_pattern"), help="run directory")
    cli.add_argument("--t-end", type=float, default=16.0, help="model time to stop at")
    cli.add_argument("--modes", type=int, default=6, help="leading discrete modes to compute")
    cli.add_argument("--picture", type=Path, default=REPO / "docs/_static/examples/will_it_pattern.png")
    args = cli.parse_args(argv)

    # --- model and geometry; the prediction ------------------------------------------------
    every = min(2.0, args.t_end / 8)
    case = ngorgano.Case.from_dict({**CASE, "time": {"t_end": args.t_end}, "output": {"every": every}})
    mesh = ngorgano.build_mesh(case.geometry)
    report = ngorgano.turing(
        case, n_modes=args.modes, mesh=mesh, out=args.out.with_name(args.out.name + "_turing")
    )
    band = report.states[0].dispersion
    predicted = report.modes[0].sigma.real
    print(f"critical ratio {band.critical_ratio:.4f}; planar peak sigma {band.fastest_sigma:.4f}")
    print(
        f"fastest discrete mode: sigma {predicted:.4f}; wavelength {2 * np.pi / band.fastest_k2**0.5:.1f} µm"
    )

    # --- simulation ------------------------------------------------------------------------
    frames = ngorgano.Snapshots()
    result = ngorgano.run(case, out=args.out, mesh=mesh, observers=[frames], overwrite=True)

    # --- output: the growth rate of the deviation after the first 2 time units ---------------
    t = np.array(frames.t)
    dev = np.array([np.sqrt(np.mean((u[0] - 1.0) ** 2)) for u in frames.u])
    window = t >= min(2.0, t[-1] / 2)
    measured = float(np.polyfit(t[window], np.log(dev[window]), 1)[0])
    print(f"run: {result.steps_accepted} steps; |R - R*| grows at {measured:.4f} (predicted {predicted:.4f})")
    rendered = ngorgano.render(args.out, args.out / "R.png", field="R", size=(700, 600))  # as modes.png
    draw(report.files["modes_png"], rendered.path, args.picture, predicted, measured, t[-1])
    print(f"wrote {args.picture}")
    return Outcome(predicted, 2 * np.pi / band.fastest_k2**0.5, measured, float(dev[-1]))


def draw(mode_png: Path, run_png: Path, picture: Path, predicted: float, measured: float, t: float) -> None:
    """The analysis' picture of the fastest mode next to the run's picture, 1000 x 460 pixels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), dpi=100)
    titles = (
        f"predicted: fastest mode, sigma = {predicted:.3f}",
        f"run: R at t = {t:g}, rate {measured:.3f}",
    )
    for ax, png, title in zip(axes, (mode_png, run_png), titles, strict=True):
        ax.imshow(plt.imread(png))
        ax.set_title(title, fontsize=11)
        ax.axis("off")
    fig.tight_layout()
    picture.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(picture)
    plt.close(fig)


if __name__ == "__main__":
    main()
