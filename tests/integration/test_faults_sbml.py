"""Faults of `ngorgano import-sbml`: compartments that are not volumes, stoichiometries that
say constant="false", recursive definitions and libSBML's messages."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from ngorgano.cli import main

libsbml = pytest.importorskip("libsbml")


def _set(obj, **attributes):
    for name, value in attributes.items():
        code = getattr(obj, "set" + name)(value)
        assert code == libsbml.LIBSBML_OPERATION_SUCCESS, f"set{name}({value!r})"
    return obj


def _math(formula: str):
    ast = libsbml.parseL3Formula(formula)
    assert ast is not None, formula
    return ast


def model_doc(law: str = "k*A*c", dims: float = 3.0, stoichiometry: float = 1.0, constant: bool = True):
    """A -> n B (reaction R1, n = ``stoichiometry``) in compartment ``c`` of ``dims`` dimensions,
    SBML Level 3 Version 2; the product's reference has the id ``sB``."""
    doc = libsbml.SBMLDocument(3, 2)
    m = _set(doc.createModel(), Id="m")
    _set(m.createCompartment(), Id="c", Size=1.0, SpatialDimensions=dims, Constant=True)
    for sid, c0 in (("A", 1.0), ("B", 0.0)):
        s = _set(
            m.createSpecies(),
            Id=sid,
            Compartment="c",
            HasOnlySubstanceUnits=False,
            BoundaryCondition=False,
            Constant=False,
        )
        _set(s, InitialConcentration=c0)
    _set(m.createParameter(), Id="k", Value=0.5, Constant=True)
    r = _set(m.createReaction(), Id="R1", Reversible=False)
    _set(r.createReactant(), Species="A", Stoichiometry=1.0, Constant=True)
    _set(r.createProduct(), Id="sB", Species="B", Stoichiometry=stoichiometry, Constant=constant)
    _set(r.createKineticLaw(), Math=_math(law))
    return doc, m


def write(doc, path: Path) -> Path:
    assert libsbml.writeSBMLToFile(doc, str(path)) == 1
    return path


def import_sbml(tmp_path: Path, capsys, xml: Path) -> tuple[int, str, str]:
    """``ngorgano import-sbml XML --out tmp_path/case.toml`` in-process: exit code, stdout and
    the one line of stderr (asserted to be one line, without traceback)."""
    code = main(["import-sbml", str(xml), "--out", str(tmp_path / "case.toml")])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    assert len(err.splitlines()) == (0 if code == 0 else 1), err
    return code, out, err.strip()


def imported_reactions(tmp_path: Path) -> dict[str, str]:
    return tomllib.loads((tmp_path / "case.toml").read_text())["reactions"]


# ----------------------------------------------------------------- compartments


@pytest.mark.parametrize(("dims", "shape"), [(0.0, "a point"), (1.0, "a line")])
def test_point_and_line_compartments_are_refused(tmp_path: Path, capsys, dims, shape) -> None:
    xml = write(model_doc(dims=dims)[0], tmp_path / "model.xml")
    code, _, err = import_sbml(tmp_path, capsys, xml)
    assert code == 2
    assert f"compartment 'c' with spatialDimensions {int(dims)} ({shape})" in err
    assert "species live in 3-D tissues" in err and "(it holds A, B)" in err
    assert not (tmp_path / "case.toml").exists()


def test_surface_compartment_with_species_is_refused_with_what_to_do(tmp_path: Path, capsys) -> None:
    xml = write(model_doc(dims=2.0)[0], tmp_path / "model.xml")
    code, _, err = import_sbml(tmp_path, capsys, xml)
    assert code == 2
    assert "compartment 'c' with spatialDimensions 2 (a surface) holding species A, B" in err
    assert "a case has no surface species" in err
    assert "move them to a 3-D compartment" in err and 'spatialDimensions="3"' in err
    assert not (tmp_path / "case.toml").exists()


def test_surface_compartment_without_species_is_an_area_with_a_note(tmp_path: Path, capsys) -> None:
    doc, m = model_doc(law="k*A*c*mem")
    _set(m.createCompartment(), Id="mem", Size=4.0, SpatialDimensions=2.0, Constant=True)
    code, out, err = import_sbml(tmp_path, capsys, write(doc, tmp_path / "model.xml"))
    assert (code, err) == (0, "")
    assert "compartment 'mem' is a surface (spatialDimensions 2) without species" in out
    assert "its size, an area, enters the math (as the parameter 'mem')" in out
    assert tomllib.loads((tmp_path / "case.toml").read_text())["parameters"]["mem"] == 4


# ----------------------------------------------------------------- stoichiometry


def test_constant_false_stoichiometry_nothing_changes_is_accepted(tmp_path: Path, capsys) -> None:
    # Level 3 exports of genetic-circuit tools write constant="false" routinely
    xml = write(model_doc(stoichiometry=2.0, constant=False)[0], tmp_path / "model.xml")
    code, out, err = import_sbml(tmp_path, capsys, xml)
    assert (code, err) == (0, "")
    assert out.startswith(f"wrote {tmp_path / 'case.toml'}: 2 species, 2 rates")
    rates = imported_reactions(tmp_path)
    assert rates["B"] == "2*(k*A*c)/c" and rates["A"] == "-(k*A*c/c)"


def test_constant_false_stoichiometry_with_an_initial_assignment_takes_its_value(
    tmp_path: Path, capsys
) -> None:
    doc, m = model_doc(constant=False)
    _set(m.createInitialAssignment(), Symbol="sB", Math=_math("3"))
    code, _, err = import_sbml(tmp_path, capsys, write(doc, tmp_path / "model.xml"))
    assert (code, err) == (0, "")
    assert imported_reactions(tmp_path)["B"] == "3*(k*A*c)/c"


@pytest.mark.parametrize(
    ("change", "by"),
    [("assignment", "an assignment rule"), ("rate", "a rate rule"), ("event", "an event")],
)
def test_a_stoichiometry_that_something_changes_is_refused(tmp_path: Path, capsys, change, by) -> None:
    doc, m = model_doc(constant=False)
    if change == "assignment":
        _set(m.createAssignmentRule(), Variable="sB", Math=_math("1 + time"))
    elif change == "rate":
        _set(m.createRateRule(), Variable="sB", Math=_math("0.1"))
    else:
        event = _set(m.createEvent(), Id="E1", UseValuesFromTriggerTime=True)
        _set(event.createTrigger(), InitialValue=False, Persistent=True, Math=_math("time > 1"))
        _set(event.createEventAssignment(), Variable="sB", Math=_math("2"))
    code, _, err = import_sbml(tmp_path, capsys, write(doc, tmp_path / "model.xml"))
    assert code == 2
    assert f"variable stoichiometry of 'B' in reaction 'R1' ('sB', set by {by})" in err
    assert not (tmp_path / "case.toml").exists()


# ----------------------------------------------------------------- recursion


def _function(m, fid: str, formula: str) -> None:
    _set(m.createFunctionDefinition(), Id=fid, Math=_math(formula))


@pytest.mark.parametrize(
    ("functions", "message"),
    [
        ({"f": "lambda(x, f(x))"}, "function 'f' calls itself (f -> f)"),
        ({"f": "lambda(x, 1 + g(x))", "g": "lambda(y, f(y)*2)"}, "function 'f' calls itself (f -> g -> f)"),
    ],
    ids=["direct", "through another"],
)
def test_recursive_function_definitions_are_refused(tmp_path: Path, capsys, functions, message) -> None:
    doc, m = model_doc(law="k*f(A)*c")
    for fid, formula in functions.items():
        _function(m, fid, formula)
    code, _, err = import_sbml(tmp_path, capsys, write(doc, tmp_path / "model.xml"))
    assert code == 2
    assert message in err and "a recursive definition has no form in the case language" in err


def test_a_kinetic_law_that_uses_its_own_rate_is_refused(tmp_path: Path, capsys) -> None:
    xml = write(model_doc(law="k*A*c + 0*R1")[0], tmp_path / "model.xml")
    code, _, err = import_sbml(tmp_path, capsys, xml)
    assert code == 2
    assert "reaction 'R1' has a kinetic law that uses its own rate (R1 -> R1)" in err


# ----------------------------------------------------------------- libSBML's messages


def test_an_invalid_document_is_one_short_line(tmp_path: Path, capsys) -> None:
    xml = write(model_doc()[0], tmp_path / "model.xml")
    secret = "Q" * 300
    text = xml.read_text().replace('<species id="A"', f'<species {secret}="1" id="A"', 1)
    xml.write_text(text)
    code, _, err = import_sbml(tmp_path, capsys, xml)
    assert code == 2
    assert err.startswith(f"error: {xml}: not valid SBML: line ")
    assert "Invalid attribute found on Species object" in err
    assert "\\n" not in err and "Reference:" not in err  # libSBML's line breaks and rule text
    assert "may have the optional attributes" not in err  # the long description of the rule
    assert secret not in err and len(err) < len(str(xml)) + 300  # a short excerpt at most


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_an_sbml_file_that_is_not_a_regular_file_is_refused(tmp_path: Path, capsys, kind: str) -> None:
    """``[kinetics] sbml`` and ``import-sbml`` read only a regular file: a named pipe (which
    would block the reader) or a directory is refused by name, before anything opens it."""
    import os

    xml = tmp_path / "model.xml"
    os.mkfifo(xml) if kind == "fifo" else xml.mkdir()
    what = "a named pipe (FIFO)" if kind == "fifo" else "a directory"
    code, _, line = import_sbml(tmp_path, capsys, xml)
    assert (code, line) == (
        2,
        f"error: kinetics.sbml: {xml}: is {what}, expected an SBML file (a regular file)",
    )
    (tmp_path / "case.toml").write_text('[kinetics]\nsbml = "model.xml"\n[time]\nt_end = 1.0\n')
    assert main(["check", str(tmp_path / "case.toml")]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == f"error: {tmp_path / 'case.toml'}: kinetics.sbml: {xml}: is {what}, expected an SBML file (a regular file)\n"
    )
