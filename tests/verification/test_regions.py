"""Species restricted to one tissue, sources restricted by ``region()``, interface fluxes.

The domain is a ball of radius b = 1 split at r = a = 0.5 into a ``core`` (the
"epithelium" role) and a ``shell`` (the "mesenchyme" role), conforming at the interface.
"""

import math

import numpy as np
import pytest

from ngorgano import Simulation
from ngorgano.errors import CaseError
from ngorgano.spec.case import BoundaryCondition, Case, Geometry, SolverSettings, Species, TimeSettings

A, B = 0.5, 1.0


def core_shell(maxh: float):
    import ngsolve as ngs
    from netgen import occ

    core = occ.Sphere(occ.Pnt(0, 0, 0), A)
    core.faces.name = "interface"
    core.solids.name = "core"
    ball = occ.Sphere(occ.Pnt(0, 0, 0), B)
    ball.faces.name = "surface"
    shell = ball - core
    shell.solids.name = "shell"
    return ngs.Mesh(occ.OCCGeometry(occ.Glue([shell, core])).GenerateMesh(maxh=maxh))


@pytest.fixture(scope="module")
def mesh():
    return core_shell(0.15)


def case(species, reactions, t_end=0.2, scheme="ros2", parameters=None, w="auto", **time):
    return Case(
        name="regions",
        parameters=parameters or {},
        geometry=Geometry(kind="sphere"),  # replaced by the mesh given to Simulation
        species=species,
        reactions=reactions,
        time=TimeSettings(t_end=t_end, **{"dt": 0.01, **time}),
        solver=SolverSettings(scheme=scheme, w=w),
    )


@pytest.mark.parametrize("scheme", ["ros2", "imex", "newton"])
def test_restricted_species_keeps_its_mass_in_its_domain(mesh, scheme):
    """dM/dt = s·|core| exactly: the species neither leaks into the shell nor loses mass."""
    c = case(
        {"R": Species(D=0.5, initial="1 + x", region="core"), "L": Species(D=1.0, initial="y*y")},
        {"R": "region('core') * s - 0*L", "L": "-L"},
        scheme=scheme,
        parameters={"s": 2.0},
    )
    sim = Simulation(c, mesh=mesh)
    core_volume = sim.disc.domain_mass["core"].sum()
    m0 = sim.masses()["R"]
    sim.run()
    assert sim.masses()["R"] == pytest.approx(m0 + 0.2 * 2.0 * core_volume, rel=1e-12)
    outside = sim.disc.inactive[0]
    assert len(outside) > 0
    assert np.all(sim.u[0, outside] == 0.0)
    written = sim.output_field("R")
    assert np.isnan(written[outside]).all()
    assert np.isfinite(np.delete(written, outside)).all()
    # the species lives on exactly the closure of the core: interior core vertices plus the interface
    r = np.linalg.norm(sim.disc.points, axis=1)
    assert r[outside].min() > A + 1e-6
    active = np.setdiff1d(np.arange(sim.disc.nv), outside)
    assert r[active].max() == pytest.approx(A, rel=1e-6)


def partner_case(scheme="ros2", w="factored", **time):
    """L everywhere (no diffusion: every vertex is its own ODE), bound by a receptor R that
    lives in the core and is made there at rate s. In the shell, where R does not exist,
    L' = -δL exactly."""
    return case(
        {"L": Species(D=0.0, initial=1.0), "R": Species(D=0.5, initial=0.0, region="core")},
        {"L": "-delta*L - k*L*R", "R": "s - k*L*R"},
        t_end=0.5,
        scheme=scheme,
        parameters={"delta": 0.3, "k": 10.0, "s": 10.0},
        w=w,
        **time,
    )


@pytest.mark.parametrize(
    ("scheme", "w"), [("ros2", "factored"), ("ros2", "exact"), ("imex", "auto"), ("newton", "auto")]
)
def test_a_partner_outside_its_tissue_does_not_react(mesh, scheme, w):
    """R's production outside the core is no rate at all: it must not reach L through the
    Jacobian's coupling (it once did in the factored W's reaction solve, consuming L in the
    shell by a receptor that is not there). Default step control."""
    sim = Simulation(partner_case(scheme, w, dt=None), mesh=mesh)
    sim.run()
    shell = sim.disc.inactive[1]
    exact = math.exp(-0.3 * 0.5)
    # the schemes' own time error of a linear decay over the run, at the default rtol
    assert np.abs(sim.u[0, shell] / exact - 1).max() < {"ros2": 1e-4, "imex": 2e-3, "newton": 2e-3}[scheme]
    assert np.all(sim.u[1, shell] == 0.0)


def test_a_step_on_a_still_moving_mesh_equals_the_fixed_mesh_step(mesh):
    """The moving-mesh step (start-of-step rates as amounts) with the mesh where it was is the
    fixed-mesh step, to rounding: with a partner outside its tissue the two once differed by
    an error of first order in h (the factored W)."""
    sim = Simulation(partner_case(), mesh=mesh)
    scheme, u = sim.scheme, sim.u
    for h in (0.01, 0.04):
        scheme.last_rates = [None, None]  # both CG solves start from zero
        fixed = scheme.step(0.0, h, u)
        scheme.last_rates = [None, None]
        moving = scheme.step(0.0, h, u, scheme.before_move(0.0, u))
        assert np.abs(moving.u - fixed.u).max() < 1e-13
        assert np.abs(moving.error - fixed.error).max() < 1e-13


def test_initial_mass_counts_only_the_species_domain(mesh):
    sim = Simulation(case({"R": Species(D=1.0, initial=3.0, region="shell")}, {}), mesh=mesh)
    shell_volume = sim.disc.domain_mass["shell"].sum()
    assert sim.masses()["R"] == pytest.approx(3.0 * shell_volume, rel=1e-12)
    # the P1 shell: a polyhedral ball minus a polyhedral core
    assert shell_volume == pytest.approx(4 / 3 * math.pi * (B**3 - A**3), rel=0.03)


def test_influx_through_the_interface_enters_the_restricted_species(mesh):
    """A flux q = -p on the interface adds p·|interface| per unit time to the core species."""
    c = case(
        {
            "R": Species(
                D=0.3, initial=0.0, region="core", boundary={"interface": BoundaryCondition(flux="-0.7")}
            )
        },
        {},
        t_end=0.5,
    )
    sim = Simulation(c, mesh=mesh)
    area = sim.disc.boundary_mass_of("interface", "core").sum()
    assert area == pytest.approx(4 * math.pi * A**2, rel=0.03)
    sim.run()
    assert sim.masses()["R"] == pytest.approx(0.5 * 0.7 * area, rel=1e-10)


def test_boundary_that_does_not_bound_the_region_is_an_error(mesh):
    c = case(
        {"R": Species(D=1.0, initial=0.0, region="core", boundary={"surface": BoundaryCondition(value=1.0)})},
        {},
    )
    with pytest.raises(CaseError) as err:
        Simulation(c, mesh=mesh)
    assert str(err.value) == (
        "species.R.boundary.surface.value: boundary 'surface' does not bound region 'core' "
        "(its boundaries: interface)"
    )


def test_unknown_region_in_an_expression_is_an_error(mesh):
    c = case({"L": Species(D=1.0, initial=0.0)}, {"L": "region('shel') - L"})
    with pytest.raises(CaseError) as err:
        Simulation(c, mesh=mesh)
    assert str(err.value) == (
        "reactions.L: unknown region 'shel' in region(\"shel\"); did you mean 'shell'? "
        "(domains of this geometry: shell, core)"
    )


def test_material_coordinates_equal_spatial_ones_on_a_fixed_domain(mesh):
    c = case({"u": Species(D=1.0, initial="X0 + 2*Y0 - Z0"), "v": Species(D=1.0, initial="x + 2*y - z")}, {})
    sim = Simulation(c, mesh=mesh)
    np.testing.assert_array_equal(sim.u[0], sim.u[1])


def radial_reference(s: float, k: float, D: float):
    r"""Steady state of :math:`-D\Delta L + kL = s\,\mathbb 1_{a<r<b}`, zero flux at r = b.

    With :math:`\lambda = \sqrt{k/D}`: :math:`L = \alpha\,\sinh(\lambda r)/r` in the core and
    :math:`L = s/k + \beta\,\sinh(\lambda r)/r + \gamma\,\cosh(\lambda r)/r` in the shell;
    L and L' are continuous at r = a and L'(b) = 0.
    """
    lam = math.sqrt(k / D)

    def f(r):  # sinh(λr)/r, cosh(λr)/r and their derivatives
        sh, ch = math.sinh(lam * r), math.cosh(lam * r)
        return (sh / r, ch / r, lam * ch / r - sh / r**2, lam * sh / r - ch / r**2)

    sa, ca, dsa, dca = f(A)
    _, _, dsb, dcb = f(B)
    m = np.array([[sa, -sa, -ca], [dsa, -dsa, -dca], [0.0, dsb, dcb]])
    alpha, beta, gamma = np.linalg.solve(m, [s / k, 0.0, 0.0])

    def L(r):
        r = np.maximum(r, 1e-12)
        core = alpha * np.sinh(lam * r) / r
        shell = s / k + beta * np.sinh(lam * r) / r + gamma * np.cosh(lam * r) / r
        return np.where(r < A, core, shell)

    return L


def steady_error(maxh: float) -> float:
    s, k, D = 1.0, 4.0, 0.5
    c = case(
        {"L": Species(D=D, initial=0.0)},
        {"L": f"{s}*region('shell') - {k}*L"},
        # 32 decay times. The steady state of the L-stable ROS2 step is that of the
        # semi-discrete system whatever the step size, so loose tolerances suffice.
        t_end=8.0,
        rtol=1e-3,
        atol=1e-8,
    )
    mesh = core_shell(maxh)
    sim = Simulation(c, mesh=mesh)
    sim.run()
    ref = radial_reference(s, k, D)(np.linalg.norm(sim.disc.points, axis=1))
    err = sim.u[0] - ref
    # L2 norm of the nodal error with the lumped mass, relative to the reference
    return float(math.sqrt((err**2) @ sim.disc.mass / ((ref**2) @ sim.disc.mass)))


def test_ligand_from_the_shell_diffuses_into_the_core_as_the_radial_solution_says():
    """A source in the shell only: the core is fed by diffusion across the interface.

    The nodal L2 error against the radially symmetric steady state is small and falls
    at about second order when the mesh is refined.
    """
    coarse, fine = steady_error(0.2), steady_error(0.1)  # measured: 0.048 and 0.0048
    assert coarse < 0.06
    assert fine < 0.008
    assert coarse / fine > 3.0  # observed order > 1.6 when maxh halves


def test_epithelial_species_on_the_lung_bud_keeps_its_mass_in_the_epithelium():
    """The organ case: a receptor living in the epithelium with a source there, zero flux."""
    from ngorgano.shapes.geometry import build_mesh

    c = Case(
        name="lung",
        parameters={"s": 0.5},
        geometry=Geometry(preset="lung_bud", maxh=40.0),
        species={
            "R": Species(D=20.0, initial="1 + 0.5*cos(x/20)", region="epithelium"),
            "L": Species(D=100.0, initial=0.0),
        },
        reactions={"R": "s*region('epithelium') - 0*L", "L": "region('mesenchyme') - 0.1*L"},
        time=TimeSettings(t_end=2.0, dt=0.1),
    )
    sim = Simulation(c, mesh=build_mesh(c.geometry))
    epi = sim.disc.domain_mass["epithelium"].sum()
    m0 = sim.masses()["R"]
    sim.run()
    assert sim.masses()["R"] == pytest.approx(m0 + 2.0 * 0.5 * epi, rel=1e-12)
    outside = sim.disc.inactive[0]
    assert np.all(sim.u[0, outside] == 0.0) and np.isnan(sim.output_field("R")[outside]).all()
    # the epithelium's vertices are the closure of its tetrahedra; the rest is mesenchyme
    tets = sim.disc.tets[sim.disc.tet_domain_number == sim.disc.domains.index("epithelium")]
    assert set(np.unique(tets)) == set(range(sim.disc.nv)) - set(outside.tolist())


def test_the_pattern_a_growing_run_weighs_errors_against_is_each_species_range_in_its_tissue(mesh):
    """While modes grow, the step control weighs a species' error against its range over its
    own domain (its zeros outside do not count), at least PATTERN_FLOOR of its largest value
    and at least how far its mean moves in one growth time; when nothing grows, against its value as always (None)."""
    from ngorgano.runs.stepcontrol import PATTERN_FLOOR

    turing = {"R": "100*(0.1 - R + R^2*L)", "L": "100*(0.9 - R^2*L)"}
    seeded = case(
        {"R": Species(D=0.15, initial="1 + 0.05*x", region="core"), "L": Species(D=3.0, initial=0.9)},
        turing,
    )
    sim = Simulation(seeded, mesh=mesh)
    sim.limiter.analyse(0.0, sim.u)
    assert sim.limiter.growing()
    inside = np.delete(sim.u[0], sim.disc.inactive[0])
    later = sim.u.copy()
    later[1] += 1e-3 * sim.disc.points[:, 1]  # L's range: 2e-3 times the extent in y
    h = 1e-3
    pattern = sim._pattern(later, h)
    assert pattern[0] == pytest.approx(np.ptp(inside))  # 0.05 times the core's extent in x
    assert pattern[0] < 0.1 * np.ptp(sim.u[0])  # not from 0 (outside) to 1.05
    assert pattern[1] == pytest.approx(PATTERN_FLOOR * np.abs(later[1]).max())  # 2e-3 < 1% of 0.9
    # a species whose mean moves faster than the pattern grows is weighed by that move in
    # one growth time 1/sigma_max (here more than its level: as if nothing grew)
    bulk = sim.u.copy()
    bulk[1] -= 0.05  # L uniform: its mean moves by 0.05 in this step
    drift = 0.05 / (h * sim.limiter.sigma_max)
    assert drift > np.abs(bulk[1]).max()
    assert sim._pattern(bulk, h)[1] == pytest.approx(drift)
    assert sim._pattern(bulk, h)[0] == pattern[0]
    still = case(
        {"R": Species(D=0.15, initial="1 + 0.01*x"), "L": Species(D=3.0, initial=0.9)}, {"R": "-R", "L": "-L"}
    )
    quiet = Simulation(still, mesh=mesh)
    quiet.limiter.analyse(0.0, quiet.u)
    assert not quiet.limiter.growing() and quiet._pattern(quiet.u, h) is None
