r"""
From SBML to a pattern on the lung bud
======================================

Kinetics written in SBML run in 3D without retyping their reactions. This example writes
the ligand–receptor (Schnakenberg) kinetics as four mass-action reactions in one
compartment ``cell`` with libsbml (:func:`build`: it is how ``examples/ligand_receptor.xml``
was made), imports it into a case file with :func:`ngorgano.import_sbml`, and runs
``examples/lung_pattern.toml``, which keeps the kinetics in the SBML file
(``[kinetics] sbml``) and adds what SBML has no word for: the lung bud, diffusion and the
noise the pattern grows from. The reactions

.. math::

    \varnothing \xrightarrow{\gamma a} R, \qquad R \xrightarrow{\gamma R} \varnothing, \qquad
    2R + L \xrightarrow{\gamma R^2 L} 3R, \qquad \varnothing \xrightarrow{\gamma b} L

give, with :math:`D_R = 60\,\mu\mathrm m^2` and :math:`D_L = 1200\,\mu\mathrm m^2`,

.. math::

    \partial_t R = D_R \Delta R + \gamma (a - R + R^2 L), \qquad
    \partial_t L = D_L \Delta L + \gamma (b - R^2 L).

Run it (``pip install "ngorgano[sbml]"``; about a minute)::

    python examples/plot_sbml_lung.py                  # runs/sbml_lung, t_end = 100

What you should see: the model written to ``runs/sbml_lung.xml`` and imported to
``runs/sbml_lung.toml`` (next to the run directory), its two rates, then the spread
std(R)/mean(R), from 1% noise at t = 0 to about 0.8 at the end: receptor spots through the bud, R from about 0.2
to 3.9. The picture is R at the end:

.. image:: /_static/examples/sbml_lung.png
   :alt: receptor spots of the SBML kinetics on the lung bud
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ngorgano

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
REACTIONS = (  # id, reactants, products, kinetic law (libsbml's L3 syntax)
    ("R_source", {}, {"R": 1}, "gamma*a*cell"),
    ("R_decay", {"R": 1}, {}, "gamma*R*cell"),
    ("binding", {"R": 2, "L": 1}, {"R": 3}, "gamma*R^2*L*cell"),
    ("L_source", {}, {"L": 1}, "gamma*b*cell"),
)


def build():
    """The kinetics as an SBML level 3 document (``libsbml.SBMLDocument``)."""
    import libsbml

    doc = libsbml.SBMLDocument(3, 2)
    model = doc.createModel()
    model.setId("ligand_receptor")
    model.setName("Ligand-receptor (Schnakenberg) kinetics")
    cell = model.createCompartment()
    for setter, value in (("setId", "cell"), ("setSize", 1.0), ("setSpatialDimensions", 3)):
        getattr(cell, setter)(value)
    cell.setConstant(True)
    for sid, c0 in (("R", 1.0), ("L", 0.9)):
        s = model.createSpecies()
        s.setId(sid)
        s.setCompartment("cell")
        s.setInitialConcentration(c0)
        s.setHasOnlySubstanceUnits(False)
        s.setBoundaryCondition(False)
        s.setConstant(False)
    for pid, value in (("a", 0.1), ("b", 0.9), ("gamma", 1.0)):
        p = model.createParameter()
        p.setId(pid)
        p.setValue(value)
        p.setConstant(True)
    for rid, reactants, products, law in REACTIONS:
        r = model.createReaction()
        r.setId(rid)
        r.setReversible(False)
        for create, refs in ((r.createReactant, reactants), (r.createProduct, products)):
            for sid, n in refs.items():
                ref = create()
                ref.setSpecies(sid)
                ref.setStoichiometry(n)
                ref.setConstant(True)
        r.createKineticLaw().setMath(libsbml.parseL3Formula(law))
    return doc


def main(argv: list[str] | None = None) -> ngorgano.Result:
    """Write and import the SBML model, run it on the lung bud and write the picture."""
    import libsbml

    cli = argparse.ArgumentParser(description="From SBML to a pattern on the lung bud")
    cli.add_argument("--out", type=Path, default=Path("runs/sbml_lung"), help="run directory")
    cli.add_argument("--t-end", type=float, default=100.0, help="model time to stop at")
    cli.add_argument("--picture", type=Path, default=REPO / "docs/_static/examples/sbml_lung.png")
    args = cli.parse_args(argv)

    # --- the model: SBML written, then imported as a case file -----------------------------
    args.out.mkdir(parents=True, exist_ok=True)
    xml = args.out.parent / f"{args.out.name}.xml"  # next to the run directory, not inside it
    libsbml.writeSBMLToFile(build(), str(xml))
    ngorgano.import_sbml(xml, xml.with_suffix(".toml"))
    imported = ngorgano.load_case(xml.with_suffix(".toml"))
    for name, rate in imported.reactions.items():
        print(f"d{name}/dt = {rate}")

    # --- geometry, diffusion, noise and time: examples/lung_pattern.toml --------------------
    every = min(10.0, args.t_end / 4)
    case = ngorgano.load_case(
        HERE / "lung_pattern.toml", [f"time.t_end={args.t_end}", f"output.every={every}"]
    )

    # --- simulation ------------------------------------------------------------------------
    result = ngorgano.run(case, out=args.out, overwrite=True)

    # --- output ----------------------------------------------------------------------------
    r = result.field("R")
    print(
        f"t = {result.t:g}: std(R)/mean(R) = {r.std() / r.mean():.3f}, R from {r.min():.3g} to {r.max():.3g}"
    )
    args.picture.parent.mkdir(parents=True, exist_ok=True)
    ngorgano.render(args.out, args.picture, field="R", size=(800, 600))
    print(f"wrote {args.picture}")
    return result


if __name__ == "__main__":
    main()
