r"""
A small sweep: the Turing phase diagram
=======================================

Where does the pattern start? The built-in case ``turing_sphere`` (the ligand–receptor
model with :math:`\gamma = 100`)

.. math::

    \partial_t R = D_R \Delta R + \gamma (a - R + R^2 L), \qquad
    \partial_t L = d D_R \Delta L + \gamma (b - R^2 L),

is run on a 2 × 2 × 1 box for seven diffusivity ratios :math:`d = D_L/D_R` from 5 to 20,
each from the steady state with 1% noise, on a local Dask cluster
(:func:`ngorgano.sweep`; ``pip install "ngorgano[sweep]"``). The sweep file
``examples/turing_phase.toml`` fixes the box, the time and the metrics; each member
reports the spread :math:`\operatorname{std}(R)/\operatorname{mean}(R)` of its final state.
Linear stability puts the threshold at

.. math::

    d_c = \left(\frac{\sqrt{\det J} + \sqrt{\det J - J_{RR} J_{LL}}}{J_{RR}}\right)^2 = 8.5676 ,

with :math:`J` the Jacobian of the kinetics at :math:`R^* = 1`, :math:`L^* = 0.9`.

Run it (about 2 minutes with 2 workers)::

    python examples/plot_turing_phase.py               # runs/turing_phase, t_end = 5
    ngorgano sweep examples/turing_phase.toml --out runs/turing_phase   # the same sweep

What you should see: one row per member; below :math:`d_c` the noise decays (spread below
:math:`10^{-3}`), above it spots grow (spread 0.1 and more). The picture is the sweep's own
plot of the spread over :math:`d`:

.. image:: /_static/examples/turing_phase.png
   :alt: spread of R over the diffusivity ratio d
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import ngorgano

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
D_C = 8.5676  # the critical ratio (``ngorgano turing turing_sphere``)


def main(argv: list[str] | None = None) -> dict[float, float]:
    """Run the sweep; return the spread of R per d and write the picture."""
    cli = argparse.ArgumentParser(description="A small sweep: the Turing phase diagram")
    cli.add_argument("--out", type=Path, default=Path("runs/turing_phase"), help="sweep directory")
    cli.add_argument("--t-end", type=float, default=5.0, help="model time every member stops at")
    cli.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    cli.add_argument("--picture", type=Path, default=REPO / "docs/_static/examples/turing_phase.png")
    args = cli.parse_args(argv)

    # --- parameters, geometry, model and time: the sweep file, shortened if asked -----------
    overrides = (f"time.t_end={args.t_end}", f"output.every={args.t_end / 2}")

    # --- simulation: every member on the local cluster ---------------------------------------
    rows = ngorgano.sweep(HERE / "turing_phase.toml", args.out, workers=args.workers, overrides=overrides)
    rows = rows.to_dict("records") if hasattr(rows, "to_dict") else rows  # a DataFrame with pandas

    # --- output ----------------------------------------------------------------------------
    spread = {float(r["parameters.d"]): float(r["spread_R"]) for r in rows}
    print("     d   spread of R   linear analysis")
    for d, s in sorted(spread.items()):
        print(f"{d:6g}   {s:11.3g}   {'grows' if d > D_C else 'decays'}")
    args.picture.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.out / "plot.png", args.picture)  # the sweep's plot of [plot] metric over x
    print(f"wrote {args.picture}")
    return spread


if __name__ == "__main__":
    main()
