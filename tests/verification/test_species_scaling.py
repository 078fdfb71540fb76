"""Species of very different sizes get a fair error control at default tolerances (issue 14, item 3).

A (about 1.2) relaxes to its steady value; B (about 1.6e-6, 7.5e5 times smaller) is made from A
with a forcing that keeps it changing, and does not act back on A, so B's accuracy rests on its
own error control alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ngorgano as ng
from ngorgano.errors import CaseError

TWO_SCALES = """\
name = "two_scales"

[geometry]
kind = "box"
min = [0, 0, 0]
max = [1, 1, 1]
maxh = 0.4

[species.A]
D = 0.05
initial = "1 + 0.5*cos(3.14159*x)"

[species.B]
D = 0.01
initial = 0

[reactions]
A = "2*(1.2 - A)"
B = "1e-6*(A^2 + 3*sin(5*t)*A) - 0.8*B"

[time]
t_end = 4.0

[output]
every = 0.5
"""


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scales") / "two_scales.toml"
    path.write_text(TWO_SCALES)
    return path


@pytest.fixture(scope="module")
def reference(case: Path) -> ng.Result:
    return ng.run(case, overrides=["time.rtol=1e-7"])


def errors(result: ng.Result, reference: ng.Result, name: str) -> tuple[float, float]:
    """Largest error of the species' mass over the output times and of its final field,
    each relative to the reference's largest value."""
    m, m_ref = result.history[f"mass_{name}"], reference.history[f"mass_{name}"]
    u, u_ref = result.field(name), reference.field(name)
    return float(np.abs(m - m_ref).max() / np.abs(m_ref).max()), float(
        np.abs(u - u_ref).max() / np.abs(u_ref).max()
    )


# the reference at rtol = 1e-7 takes about 40 s: with the long runs, on one worker
@pytest.mark.slow
@pytest.mark.xdist_group("species_scaling")
def test_the_small_species_matches_the_reference_at_default_tolerances(case, reference) -> None:
    assert np.abs(reference.field("A")).max() / np.abs(reference.field("B")).max() > 1e5
    result = ng.run(case)  # default rtol and atol
    mass, field = errors(result, reference, "B")
    assert mass < 0.01 and field < 0.01, (mass, field)  # measured 3.8e-4 and 2.2e-4
    mass, field = errors(result, reference, "A")
    assert mass < 1e-3 and field < 1e-3, (mass, field)


@pytest.mark.slow
@pytest.mark.xdist_group("species_scaling")
def test_a_species_atol_is_its_absolute_tolerance(case, reference) -> None:
    """``[species.B] atol = 1e-6`` is the old fixed absolute tolerance: B is then left to a
    loose control (its size is 1.6e-6) and misses the reference by far more."""
    result = ng.run(case, overrides=["species.B.atol=1e-6"])
    mass, _ = errors(result, reference, "B")
    assert mass > 0.05, mass  # measured 0.26
    assert ng.load_case(case, ["species.B.atol=1e-6"]).to_dict()["species"]["B"]["atol"] == 1e-6


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("0", "species.B.atol: must be > 0, got 0"),
        ("-1e-6", "species.B.atol: must be > 0, got -1e-06"),
        ('"tight"', "species.B.atol: expected a number, got str 'tight'"),
    ],
)
def test_a_species_atol_must_be_a_positive_number(case, value, message) -> None:
    with pytest.raises(CaseError) as raised:
        ng.load_case(case, [f"species.B.atol={value}"])
    assert str(raised.value) == f"--set species.B.atol={value}: {message}"  # the value came from --set
