"""Derived fields (``[fields]``): named expressions of the species written like species.

A derived field must equal its expression of the written species at every vertex of every
frame, its ``history.csv`` column ``mass_<name>`` must be its integral (the P1 integral with
the lumped mass, computed here from the frame's own tetrahedra), and wherever a case may use
a species it may use a field, with the same meaning as the expression written out.
"""

from __future__ import annotations

import numpy as np
import pytest
from clitools import error_line, ngorgano, read_history

from ngorgano.errors import CaseError
from ngorgano.spec.case import Case, GrowthSettings, OutputSettings, Species, TimeSettings

CASE = """
name = "derived"

[parameters]
k = 0.7
D_u = 0.05

[geometry]
kind = "box"
max = [1.0, 0.6, 0.4]
maxh = 0.2

[species.u]
D = "D_u"
initial = "1 + x + 0.5*sin(3*y)"

[species.v]
D = 0.01
initial = "0.5"

[reactions]
u = "-k*signal"
v = "signal - v"

[fields]
signal = "u^2*v*(1 + t)"
# a field of a field, a comparison and a coordinate
front = "piecewise(signal, x < 0.5, 0)"
ratio = "signal/(u + v)"

[time]
t_end = 0.4

[output]
every = 0.1
"""


def signal(u, v, t):
    return u**2 * v * (1 + t)


def lumped_integral(points: np.ndarray, tets: np.ndarray, values: np.ndarray) -> float:
    """∑ over tetrahedra of |T|/4 ∑ of its vertex values (the P1 integral, lumped)."""
    e = points[tets[:, 1:]] - points[tets[:, :1]]
    volume = np.abs(np.linalg.det(e)) / 6.0
    return float((volume / 4.0) @ values[tets].sum(axis=1))


@pytest.mark.parametrize("settings", ["default", "tight"])
def test_a_derived_field_is_its_expression_at_every_vertex_of_every_frame(tmp_path, settings):
    import pyvista as pv

    (tmp_path / "derived.toml").write_text(CASE)
    extra = ["--set", "time.rtol=1e-6"] if settings == "tight" else []
    proc = ngorgano("run", "derived.toml", "--out", "run", "--quiet", *extra, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    _, history = read_history(tmp_path / "run" / "history.csv")
    reader = pv.get_reader(str(tmp_path / "run" / "result.pvd"))
    times = list(reader.time_values)
    assert times == pytest.approx(history["t"], abs=1e-12)
    assert len(times) == 5
    for k, t in enumerate(times):
        reader.set_active_time_point(k)
        grid = reader.read()[0]
        u, v = grid.point_data["u"], grid.point_data["v"]
        x = grid.points[:, 0]
        s = signal(u, v, t)
        expected = {"signal": s, "front": np.where(x < 0.5, s, 0.0), "ratio": s / (u + v)}
        tets = grid.cells_dict[pv.CellType.TETRA]
        for name, want in expected.items():
            got = grid.point_data[name]
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14, err_msg=f"{name} at t = {t}")
            integral = lumped_integral(grid.points, tets, want)
            assert history[f"mass_{name}"][k] == pytest.approx(integral, rel=1e-12), (name, t)
    # the field changes with the species: the check above is not of a constant
    assert history["mass_signal"][-1] != pytest.approx(history["mass_signal"][0], rel=1e-2)


def base(**kw) -> Case:
    args = {
        "parameters": {"k": 2.0},
        "species": {"u": Species(D=0.1, initial=1.0), "v": Species(D=0.1, initial=0.5)},
        "reactions": {"u": "-k*s", "v": "s - v"},
        "fields": {"s": "q^2", "q": "u*v + x"},
        "time": TimeSettings(t_end=1.0),
    }
    args.update(kw)
    return Case(**args)


def test_a_field_means_its_expression_written_out_in_reactions_fluxes_and_growth():
    from ngorgano.spec.case import BoundaryCondition

    species = {
        "u": Species(D=0.1, initial=1.0, boundary={"surface": BoundaryCondition(flux="0.1*s")}),
        "v": Species(D=0.1, initial=0.5),
    }
    growth = GrowthSettings(kind="normal", boundary="surface", speed="k*s")
    case = base(species=species, growth=growth)
    written = base(
        species={
            "u": Species(D=0.1, initial=1.0, boundary={"surface": BoundaryCondition(flux="0.1*(u*v + x)^2")}),
            "v": Species(D=0.1, initial=0.5),
        },
        reactions={"u": "-k*(u*v + x)^2", "v": "(u*v + x)^2 - v"},
        fields={},
        growth=GrowthSettings(kind="normal", boundary="surface", speed="k*(u*v + x)^2"),
    )
    assert case.reactions == written.reactions
    assert case.flux == written.flux
    assert case.growth_speed == written.growth_speed
    assert str(case.derived["s"]) == "(u*v + x)^2"
    # the file's own text is kept (run.json records what the user wrote)
    assert case.reactions["u"].text == "-k*s"
    assert case.to_dict()["fields"] == {"s": "q^2", "q": "u*v + x"}
    # derived fields are written by default, after the species
    assert case.output_fields == ("u", "v", "s", "q")


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (
            {"fields": {"a": "b", "b": "c + u", "c": "a"}},
            "fields.a: the fields refer to each other in a cycle: a -> b -> c -> a",
        ),
        (
            {"fields": {"u": "2*v"}},
            "fields.u: the name is already used by a parameter or species or is reserved",
        ),
        (
            {"fields": {"k": "2*v"}},
            "fields.k: the name is already used by a parameter or species or is reserved",
        ),
        (
            {"fields": {"x": "2*v"}},
            "fields.x: the name is already used by a parameter or species or is reserved",
        ),
        ({"fields": {"s": "2*w"}, "reactions": {"u": "-k*s"}}, "fields.s: unknown name 'w' in '2*w'"),
        ({"fields": {"1s": "u"}}, "fields.1s: expected a name (letters, digits, '_'), got '1s'"),
        (
            {"output": OutputSettings(fields=("u", "qq"))},
            "output.fields: unknown field 'qq'; did you mean 'q'? (species and derived fields: u, v, s, q)",
        ),
    ],
)
def test_field_errors_name_the_field(kw, message):
    with pytest.raises(CaseError) as info:
        base(**kw)
    assert str(info.value).startswith(message)


def test_a_field_error_from_the_command_line_is_one_line(tmp_path):
    (tmp_path / "derived.toml").write_text(CASE)
    proc = ngorgano(
        "run", "derived.toml", "--out", "run", "--set", "fields.ratio=signal/(u + w)", cwd=tmp_path
    )
    line = error_line(proc, 2)
    assert line.startswith(
        "error: --set fields.ratio=signal/(u + w): fields.ratio: unknown name 'w' in 'signal/(u + w)'"
    )
