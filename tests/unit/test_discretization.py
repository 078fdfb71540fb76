"""Lumped mass, stiffness and cached solvers of the P1 discretization."""

import numpy as np
import pytest

from ngorgano import Case
from ngorgano.discretization import Discretization
from ngorgano.geometry import build_mesh
from ngorgano.model import build_model


@pytest.fixture(scope="module")
def disc():
    case = Case.from_dict(
        {
            "geometry": {"kind": "box", "max": [1, 2, 1], "maxh": 0.4},
            "species": {"u": {"D": 1.0, "boundary": {"xmin": {"value": "1 + y"}}}, "w": {"D": 0.0}},
            "time": {"t_end": 1.0},
        }
    )
    mesh = build_mesh(case.geometry)
    return Discretization(mesh, build_model(case, tuple(mesh.GetBoundaries()), tuple(mesh.GetMaterials())))


def test_lumped_mass_sums_to_volume_and_boundary_mass_to_area(disc):
    assert disc.mass.sum() == pytest.approx(2.0, rel=1e-12)
    assert disc.boundary_mass["xmin"].sum() == pytest.approx(2.0, rel=1e-12)
    assert disc.boundary_mass["ymax"].sum() == pytest.approx(1.0, rel=1e-12)


def test_stiffness_annihilates_constants_and_integrates_linear_gradients(disc):
    ones = np.ones(disc.nv)
    assert np.abs(disc.apply_stiffness(ones)).max() < 1e-12
    # u = x: u^T K u = ∫|grad x|^2 = volume
    x = disc.points[:, 0]
    assert x @ disc.apply_stiffness(x) == pytest.approx(2.0, rel=1e-12)


def test_solver_keeps_dirichlet_values_and_solves_the_free_part(disc):
    c = 0.3
    solve = disc.solver(c, 0)
    dofs = disc.dirichlet[0][0]
    g = disc.dirichlet_values(0, 0.0)
    np.testing.assert_allclose(g, 1 + disc.points[dofs, 1])
    b = disc.mass * np.cos(disc.points[:, 1])
    x = solve(b, g)
    np.testing.assert_allclose(x[dofs], g)
    residual = disc.mass * x + c * disc.apply_stiffness(x) - b
    free = np.setdiff1d(np.arange(disc.nv), dofs)
    assert np.abs(residual[free]).max() < 1e-10


def test_factorizations_are_cached(disc):
    before = disc.factorizations
    disc.solver(0.7, 1)
    disc.solver(0.7, 1)
    assert disc.factorizations == before + 1
