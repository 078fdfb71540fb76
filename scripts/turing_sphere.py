"""Ligand–receptor Turing pattern in a ball, built from Python objects.

Equations (receptor R, ligand L; Schnakenberg-type kinetics of the Iber-group models)::

    dR/dt = D_R ΔR + γ (a − R + R² L)
    dL/dt = d D_R ΔL + γ (b − R² L)        zero flux on the surface

With a = 0.1, b = 0.9 the uniform state R = 1, L = 0.9 is stable without diffusion and
turns unstable for d > 8.5676; the fastest mode has wavelength 2π √(D_R / (q* γ)).

Run::

    python scripts/turing_sphere.py [--d 20] [--out runs/turing_script]

What you should see: the script prints the predicted wavelength, then the spread of R
(max − min) at each output time: it stays at the noise level (~0.02) at first, grows
exponentially, and saturates near 4 once the spots have formed (by t ≈ 0.3 for d = 20). Open
``runs/turing_script/result.pvd`` in ParaView and colour by R.
"""

import argparse
import math

import numpy as np

import ngorgano
from ngorgano import Case, Geometry, OutputSettings, Species, TimeSettings

# --- parameters ----------------------------------------------------------------------
cli = argparse.ArgumentParser(description="Turing spots in a ball")
cli.add_argument("--d", type=float, default=20.0, help="diffusivity ratio D_L/D_R")
cli.add_argument("--t-end", type=float, default=1.5)
cli.add_argument("--out", default="runs/turing_script")
args = cli.parse_args()
params = {"a": 0.1, "b": 0.9, "gamma": 100.0, "D_R": 0.15, "d": args.d}

# linear stability: growth rate of mode k² = qγ/D_R is the top eigenvalue of γ(J − q diag(1, d))
J = np.array([[0.8, 1.0], [-1.8, -1.0]])  # Jacobian / γ at R = 1, L = 0.9
q = np.linspace(1e-3, 1.0, 2000)
sigma = np.array([np.linalg.eigvals(J - qi * np.diag([1.0, args.d])).real.max() for qi in q])
q_star = q[sigma.argmax()]
wavelength = 2 * math.pi * math.sqrt(params["D_R"] / (q_star * params["gamma"]))
print(f"d = {args.d:g}: growth rate {params['gamma'] * sigma.max():.1f}, fastest wavelength {wavelength:.2f}")

# --- geometry ------------------------------------------------------------------------
geometry = Geometry(kind="sphere", maxh=0.1, options={"radius": 1.0})

# --- model ---------------------------------------------------------------------------
noise = "0.01*noise(0.1)"  # steady state ± 1% random (values in (-1, 1), correlation length 0.1)
species = {
    "R": Species(D="D_R", initial=f"(a + b)*(1 + {noise})"),
    "L": Species(D="d*D_R", initial="b/(a + b)^2"),
}
reactions = {"R": "gamma*(a - R + R^2*L)", "L": "gamma*(b - R^2*L)"}

# --- simulation ----------------------------------------------------------------------
case = Case(
    name="turing_script",
    parameters=params,
    geometry=geometry,
    species=species,
    reactions=reactions,
    time=TimeSettings(t_end=args.t_end, dt=1e-3),  # the default step control follows the growth
    output=OutputSettings(every=args.t_end / 10),
)


class Spread(ngorgano.Observer):
    """Print the pattern amplitude at every output time."""

    def frame(self, sim):
        r = sim.field("R")
        print(f"  t = {sim.t:6.3f}   R spread = {r.max() - r.min():.4f}")


result = ngorgano.run(case, out=args.out, observers=[Spread()], overwrite=True)

# --- output --------------------------------------------------------------------------
print(f"{result.steps_accepted} steps, {result.wall_time:.1f} s; frames in {args.out}/result.pvd")
