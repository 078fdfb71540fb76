"""Write ``ligand_receptor.xml``: the ligand–receptor (Schnakenberg) kinetics as SBML.

Four mass-action reactions in one compartment ``cell`` (size 1), with the rates of
``turing_sphere``::

    R_source:  0 -> R        gamma*a*cell
    R_decay:   R -> 0        gamma*R*cell
    binding:   2R + L -> 3R  gamma*R^2*L*cell
    L_source:  0 -> L        gamma*b*cell

so that dR/dt = gamma (a - R + R²L) and dL/dt = gamma (b - R²L). The file is the input of
the README's worked example (``import-sbml`` and ``lung_pattern.toml``); run this script
(``pip install "ngorgano[sbml]"``) to write it again.
"""

from pathlib import Path

import libsbml

HERE = Path(__file__).resolve().parent


def build() -> libsbml.SBMLDocument:
    doc = libsbml.SBMLDocument(3, 2)
    model = doc.createModel()
    model.setId("ligand_receptor")
    model.setName("Ligand-receptor (Schnakenberg) kinetics")
    cell = model.createCompartment()
    cell.setId("cell")
    cell.setSize(1.0)
    cell.setSpatialDimensions(3)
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
    reactions = (
        ("R_source", {}, {"R": 1}, "gamma*a*cell"),
        ("R_decay", {"R": 1}, {}, "gamma*R*cell"),
        ("binding", {"R": 2, "L": 1}, {"R": 3}, "gamma*R^2*L*cell"),
        ("L_source", {}, {"L": 1}, "gamma*b*cell"),
    )
    for rid, reactants, products, law in reactions:
        r = model.createReaction()
        r.setId(rid)
        r.setReversible(False)
        for sid, n in reactants.items():
            ref = r.createReactant()
            ref.setSpecies(sid)
            ref.setStoichiometry(n)
            ref.setConstant(True)
        for sid, n in products.items():
            ref = r.createProduct()
            ref.setSpecies(sid)
            ref.setStoichiometry(n)
            ref.setConstant(True)
        r.createKineticLaw().setMath(libsbml.parseL3Formula(law))
    return doc


if __name__ == "__main__":
    out = HERE / "ligand_receptor.xml"
    libsbml.writeSBMLToFile(build(), str(out))
    print(f"wrote {out}")
