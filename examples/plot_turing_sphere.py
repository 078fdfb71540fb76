r"""
Turing spots on a ball
======================

A ligand–receptor model of Schnakenberg type in a ball of radius 1, built from Python
objects (no case file). The receptor :math:`R` and the ligand :math:`L` react and diffuse
with zero flux on the surface:

.. math::

    \partial_t R &= D_R \Delta R + \gamma (a - R + R^2 L),\\
    \partial_t L &= d D_R \Delta L + \gamma (b - R^2 L).

With :math:`a = 0.1`, :math:`b = 0.9` the uniform state :math:`R^* = 1`,
:math:`L^* = 0.9` is stable without diffusion and turns unstable for
:math:`d > d_c = 8.5676`. A mode :math:`e^{\sigma t} \cos(\mathbf k\cdot\mathbf x)` grows at the
largest real part of the eigenvalues of :math:`\gamma (J - q\,\mathrm{diag}(1, d))`, where
:math:`q = D_R |\mathbf k|^2/\gamma` and :math:`J` is the Jacobian of the kinetics over
:math:`\gamma`; the fastest one has the wavelength :math:`2\pi\sqrt{D_R/(q^*\gamma)}`.

Run it (about a minute)::

    python examples/plot_turing_sphere.py               # d = 20, runs/turing_sphere
    python examples/plot_turing_sphere.py --d 7         # below d_c: the noise decays

What you should see: the predicted wavelength (about 0.5), then the spread of :math:`R`
(max − min) at each output time: it stays at the noise level (~0.02) at first, grows
exponentially and saturates near 4 once the spots have formed (by t ≈ 0.3). The picture is
:math:`R` on the ball's surface at the end:

.. image:: /_static/examples/turing_sphere.png
   :alt: receptor spots on a ball
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import ngorgano
from ngorgano import Case, Geometry, OutputSettings, Species, TimeSettings

REPO = Path(__file__).resolve().parents[1]


class Spread(ngorgano.Observer):
    """Records and prints the pattern's amplitude, max(R) − min(R), at every output time."""

    def __init__(self):
        self.values: list[tuple[float, float]] = []

    def frame(self, sim):
        r = sim.field("R")
        self.values.append((sim.t, float(r.max() - r.min())))
        print(f"  t = {sim.t:6.3f}   R spread = {self.values[-1][1]:.4f}")


def main(argv: list[str] | None = None) -> tuple[ngorgano.Result, Spread]:
    """Run the ball; write the run directory and the picture."""
    cli = argparse.ArgumentParser(description="Turing spots on a ball")
    cli.add_argument("--d", type=float, default=20.0, help="diffusivity ratio D_L/D_R")
    cli.add_argument("--out", type=Path, default=Path("runs/turing_sphere"), help="run directory")
    cli.add_argument("--t-end", type=float, default=1.5, help="model time to stop at")
    cli.add_argument("--picture", type=Path, default=REPO / "docs/_static/examples/turing_sphere.png")
    args = cli.parse_args(argv)

    # --- parameters, and the linear prediction ---------------------------------------------
    params = {"a": 0.1, "b": 0.9, "gamma": 100.0, "D_R": 0.15, "d": args.d}
    jac = np.array([[0.8, 1.0], [-1.8, -1.0]])  # Jacobian over γ at R = 1, L = 0.9
    q = np.linspace(1e-3, 1.0, 2000)
    sigma = np.array([np.linalg.eigvals(jac - qi * np.diag([1.0, args.d])).real.max() for qi in q])
    wavelength = 2 * math.pi * math.sqrt(params["D_R"] / (q[sigma.argmax()] * params["gamma"]))
    print(f"d = {args.d:g}: growth rate {params['gamma'] * sigma.max():.1f}, wavelength {wavelength:.2f}")

    # --- geometry ------------------------------------------------------------------------
    geometry = Geometry(kind="sphere", maxh=0.1, options={"radius": 1.0})

    # --- model: the steady state, R with ± 1% noise of correlation length 0.1 --------------
    species = {
        "R": Species(D="D_R", initial="(a + b)*(1 + 0.01*noise(0.1))"),
        "L": Species(D="d*D_R", initial="b/(a + b)^2"),
    }
    reactions = {"R": "gamma*(a - R + R^2*L)", "L": "gamma*(b - R^2*L)"}

    # --- simulation ------------------------------------------------------------------------
    case = Case(
        name="turing_sphere",
        parameters=params,
        geometry=geometry,
        species=species,
        reactions=reactions,
        time=TimeSettings(t_end=args.t_end, dt=1e-3),  # the default step control follows the modes
        output=OutputSettings(every=args.t_end / 10),
    )
    spread = Spread()
    result = ngorgano.run(case, out=args.out, observers=[spread], overwrite=True)

    # --- output ----------------------------------------------------------------------------
    print(f"{result.steps_accepted} steps, {result.wall_time:.1f} s; frames in {args.out}/result.pvd")
    args.picture.parent.mkdir(parents=True, exist_ok=True)
    ngorgano.render(args.out, args.picture, field="R", size=(800, 600))
    print(f"wrote {args.picture}")
    return result, spread


if __name__ == "__main__":
    main()
