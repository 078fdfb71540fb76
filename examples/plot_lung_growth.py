r"""
A growing lung bud
==================

The built-in case ``lung_growth``: a lung bud (epithelium inside mesenchyme) whose
epithelium grows out where ligand–receptor signalling is strong. The receptor :math:`R`
lives in the epithelium, the ligand :math:`L` is made in the mesenchyme and diffuses
everywhere:

.. math::

    \partial_t R + \nabla\cdot(\mathbf u R) &= D_R \Delta R + \gamma (a - R + R^2 L)
    \quad \text{in the epithelium},\\
    \partial_t L + \nabla\cdot(\mathbf u L) &= d D_R \Delta L
    + \gamma (b_\mathrm{mes} \chi_\mathrm{mes} - R^2 L),

with :math:`a = 0.1`, :math:`b_\mathrm{mes} = 0.045`, :math:`d = 20`, :math:`\gamma = 1`,
:math:`D_R = 60\,\mu\mathrm m^2`. The epithelium's surface moves along its outward normal
at the speed :math:`v_n = \delta R^2 L` (:math:`\delta = 0.02`), the outer surface and the
cut faces stay put, and the interior follows by elastic mesh motion. Whenever an element's
quality falls below 0.2 the whole domain is remeshed from its current shape and the fields
are carried over.

Run it (5 to 8 minutes on a workstation)::

    python examples/plot_lung_growth.py                 # runs/lung_growth, t_end = 160
    python examples/plot_lung_growth.py --t-end 40      # the patterning phase only

What you should see: the script prints, per output time, the remeshes so far, the area of
the boundaries (the epithelium's surface grows, the outer surface stays put), the lowest
element quality and the mass of :math:`R`. Receptor spots form during the first ~60 time
units and the buds grow out; at t ≈ 106 the first element falls below quality 0.2 and the
mesh is rebuilt, nine times by t = 160. The picture is the receptor at the end, on the
epithelium seen through the mesenchyme:

.. image:: /_static/examples/lung_growth.png
   :alt: receptor R on the grown lung bud
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ngorgano

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> ngorgano.Result:
    """Run the grown lung bud; write the run directory and the picture."""
    cli = argparse.ArgumentParser(description="A growing lung bud (built-in case lung_growth)")
    cli.add_argument("--out", type=Path, default=Path("runs/lung_growth"), help="run directory")
    cli.add_argument("--t-end", type=float, default=160.0, help="model time to stop at")
    cli.add_argument("--picture", type=Path, default=REPO / "docs/_static/examples/lung_growth.png")
    args = cli.parse_args(argv)

    # --- parameters, geometry and model: the built-in case, shortened if asked -------------
    every = min(10.0, args.t_end / 4)
    case = ngorgano.load_case("lung_growth", [f"time.t_end={args.t_end}", f"output.every={every}"])

    # --- simulation --------------------------------------------------------------------------
    result = ngorgano.run(case, out=args.out, overwrite=True)

    # --- output ------------------------------------------------------------------------------
    h = result.history
    print(f"t = {result.t:g}: {result.steps_accepted} steps, {len(result.remesh_events)} remeshes")
    print("     t  remeshes  area (µm²)  min quality  mass of R")
    for k, t in enumerate(h["t"]):
        print(
            f"{t:6.1f}  {int(h['remeshes'][k]):8d}  {h['area'][k]:10.6g}  {h['min_quality'][k]:11.3f}"
            f"  {h['mass_R'][k]:9.4g}"
        )
    for e in result.remesh_events:
        print(f"remesh at t = {e.t:.2f}: quality {e.quality_before:.3f} -> {e.quality_after:.3f}")
    args.picture.parent.mkdir(parents=True, exist_ok=True)
    ngorgano.render(args.out, args.picture, field="R", size=(800, 600))
    print(f"wrote {args.picture}")
    return result


if __name__ == "__main__":
    main()
