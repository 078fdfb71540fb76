"""Lumped mass, stiffness and cached solvers of the P1 discretization."""

import numpy as np
import pytest

from ngorgano import Case
from ngorgano.numerics.discretization import Discretization
from ngorgano.numerics.model import build_model
from ngorgano.shapes.geometry import build_mesh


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


def test_long_lived_systems_are_factorized_once_and_agree_with_cg(disc):
    from ngorgano.numerics.discretization import CG_ALWAYS_UNTIL, LAZY_USES

    c = 0.7
    assert 1 + c * disc.stiffness_bound > CG_ALWAYS_UNTIL  # a system that will factorize
    before = disc.factorizations
    b = disc.mass * np.sin(2 * disc.points[:, 0])
    first = disc.solver(c, 1)(b)  # CG
    for _ in range(LAZY_USES):
        last = disc.solver(c, 1)(b)  # the last of these is the direct solve
    assert disc.factorizations == before + 1
    # CG stops at a relative residual of 1e-14 and cond(M_L + cK) < 1e3: agreement to 1e-12
    np.testing.assert_allclose(first, last, rtol=0, atol=1e-12)
    disc.solver(c, 1)(b)
    assert disc.factorizations == before + 1


def test_nearly_diagonal_systems_never_factorize(disc):
    c = 0.5 / disc.stiffness_bound
    before = disc.factorizations
    b = disc.mass * np.cos(disc.points[:, 1])
    for _ in range(40):
        x = disc.solver(c, 1)(b)
    assert disc.factorizations == before
    residual = disc.mass * x + c * disc.apply_stiffness(x) - b
    assert np.abs(residual).max() < 1e-13 * np.abs(b).max()


@pytest.fixture(scope="module")
def two_tissues():
    """A ball split into a core and a shell, with a species restricted to the core."""
    import ngsolve as ngs
    from netgen import occ

    core = occ.Sphere(occ.Pnt(0, 0, 0), 0.5)
    core.faces.name = "interface"
    core.solids.name = "core"
    ball = occ.Sphere(occ.Pnt(0, 0, 0), 1.0)
    ball.faces.name = "surface"
    shell = ball - core
    shell.solids.name = "shell"
    mesh = ngs.Mesh(occ.OCCGeometry(occ.Glue([shell, core])).GenerateMesh(maxh=0.3))
    case = Case.from_dict(
        {
            "geometry": {"kind": "sphere"},
            "species": {"R": {"region": "core"}, "L": {}},
            "time": {"t_end": 1.0},
        }
    )
    model = build_model(case, tuple(mesh.GetBoundaries()), tuple(mesh.GetMaterials()))
    return mesh, Discretization(mesh, model)


def _assembled(mesh, region=None):
    """K and the vertex-quadrature mass assembled by NGSolve (over one domain if given)."""
    import ngsolve as ngs

    from ngorgano.numerics.discretization import vertex_intrules

    fes = ngs.H1(mesh, order=1)
    u, v = fes.TnT()
    chi = 1.0 if region is None else mesh.MaterialCF({region: 1.0}, default=0.0)
    k = ngs.BilinearForm(chi * ngs.grad(u) * ngs.grad(v) * ngs.dx, symmetric=True).Assemble()
    m = ngs.BilinearForm(chi * u * v * ngs.dx(intrules=vertex_intrules(ngs)), symmetric=True).Assemble()
    return k.mat.AsVector().FV().NumPy().copy(), m.mat.AsVector().FV().NumPy().copy()


@pytest.mark.parametrize("region", [None, "core"])
def test_numpy_matrices_equal_ngsolve_assembly(two_tissues, region):
    mesh, disc = two_tissues
    k_ref, m_ref = _assembled(mesh, region)
    k, m = disc.operator_values(region)
    assert np.abs(k - k_ref).max() <= 1e-13 * np.abs(k_ref).max()
    assert np.abs(m - m_ref).max() <= 1e-13 * m_ref.max()


def test_moved_vertices_give_the_matrices_of_the_moved_mesh(two_tissues):
    """set_points on scaled coordinates: K scales with s (3D), M_L with s³."""
    mesh, disc = two_tissues
    k0, m0 = (a.copy() for a in disc.operator_values(None))
    core0 = disc.domain_mass["core"].sum()
    points = disc.points.copy()
    try:
        disc.set_points(points * 1.5)
        k, m = disc.operator_values(None)
        assert np.abs(k - 1.5 * k0).max() <= 1e-13 * np.abs(k0).max()
        assert np.abs(m - 1.5**3 * m0).max() <= 1e-13 * m0.max()
        assert disc.domain_mass["core"].sum() == pytest.approx(1.5**3 * core0, rel=1e-13)
        assert disc.mass.sum() == pytest.approx(1.5**3 * m0.sum(), rel=1e-13)
    finally:
        disc.set_points(points)


def test_restricted_species_has_unknowns_on_its_domain_closure_only(two_tissues):
    _, disc = two_tissues
    r = np.linalg.norm(disc.points, axis=1)
    inactive = disc.inactive[disc.model.index("R")]
    assert len(disc.inactive[disc.model.index("L")]) == 0
    assert r[inactive].min() > 0.5 + 1e-9
    active = np.setdiff1d(np.arange(disc.nv), inactive)
    assert r[active].max() == pytest.approx(0.5, rel=1e-9)
    # the restricted species' mass is the core's lumped mass; the others' the whole ball's
    assert disc.species_mass[disc.model.index("R")].sum() == pytest.approx(disc.domain_mass["core"].sum())
    assert disc.species_mass[disc.model.index("L")].sum() == pytest.approx(disc.mass.sum())


def test_a_cg_solve_at_its_iteration_limit_falls_back_to_a_direct_solve(monkeypatch, tmp_path):
    import json

    import ngorgano
    from ngorgano.numerics import discretization

    monkeypatch.setattr(discretization, "CG_MAXITER", 2)
    case = [
        "geometry.maxh=0.3",
        "time.t_end=0.01",
        "output.every=0.01",
        "time.dt=1e-3",
        "time.adaptive=false",
    ]
    result = ngorgano.run("complex_formation", tmp_path / "run", overrides=case)
    fallbacks = json.loads((tmp_path / "run" / "run.json").read_text())["linear_fallbacks"]
    assert fallbacks, "the two-iteration CG cannot converge"
    assert {f["solved"] for f in fallbacks} == {"direct"}
    assert {f["iterations"] for f in fallbacks} == {2}
    assert all(f["relative_residual"] > 1e-14 for f in fallbacks)
    monkeypatch.setattr(discretization, "CG_MAXITER", 5000)
    reference = ngorgano.run("complex_formation", overrides=case)
    np.testing.assert_allclose(result.u, reference.u, rtol=1e-10, atol=1e-12)  # the same solution


def test_a_cg_solve_at_its_iteration_limit_is_an_error_with_linear_cg(monkeypatch):
    import ngorgano
    from ngorgano.errors import NumericalError
    from ngorgano.numerics import discretization

    monkeypatch.setattr(discretization, "CG_MAXITER", 2)
    case = [
        "geometry.maxh=0.3",
        "time.t_end=0.01",
        "solver.linear='cg'",
        "time.dt=1e-3",
        "time.adaptive=false",
    ]
    with pytest.raises(NumericalError) as info:
        ngorgano.run("complex_formation", overrides=case)
    message = str(info.value)
    assert message.startswith("t = 0: the CG solve of M_L + ")
    assert "did not converge in 2 iterations (relative residual " in message
    assert message.endswith("> 1e-12); try solver.linear = 'direct'")
    assert info.value.t == 0.0 and info.value.species in ("L", "R", "C")
