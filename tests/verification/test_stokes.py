"""Growth by tissue flow (``growth.kind = "stokes"``): analytic solutions, the pair's
convergence rates, the source balance, symmetry, mass across remeshes, and the errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ngorgano as ng
from ngorgano import Case, CaseError, NumericalError
from ngorgano.runs.simulation import Simulation

ngs = pytest.importorskip("ngsolve")


def case(**sections) -> Case:
    """A flow case: a ball with a uniform source unless ``sections`` replace tables."""
    data = {
        "name": "flow",
        "geometry": {"kind": "sphere", "radius": 1.0, "maxh": 0.3},
        "parameters": {"s0": 0.5},
        "species": {"A": {"D": 0.1, "initial": "1 + 0.5*x"}},
        "growth": {"kind": "stokes", "source": "s0"},
        "remesh": {"enabled": False},
        "time": {"t_end": 2.0},
        "output": {"every": 1.0},
    }
    for key, value in sections.items():
        data[key] = value
    return Case.from_dict(data)


# ----------------------------------------------------------------------------- the free ball


def test_a_free_ball_with_a_uniform_source_dilates_uniformly():
    """s = s0 on a free ball: v = s0 (x - x̄)/3 (the P2 velocity is exact: v is linear;
    no wall, so the rigid motions are fixed by zero mean velocity and rotation) and
    p = 2 mu s0/3 (zero traction)."""
    sim = Simulation(case())
    x = sim.disc.points
    v, p = sim.growth.solve(x, 0.0, sim.u)
    centre = (sim.disc.mass[:, None] * x).sum(axis=0) / sim.disc.mass.sum()
    assert np.abs(v - 0.5 * (x - centre) / 3).max() < 1e-12
    assert np.abs(p - 2 * 0.5 / 3).max() < 1e-8


def test_a_free_ball_grows_exponentially_at_default_settings():
    """V(t) = V0 exp(s0 t): within 1e-3 at t = 1/s0 (here 2), with the default [time]."""
    result = ng.run(case(), out=None)
    volume = result.history["volume"]
    assert result.history["t"][-1] == 2.0
    assert volume[-1] / volume[0] == pytest.approx(math.e, rel=1e-3)
    # R = 0, no flux: the species' mass is kept while the ball grows 2.7-fold
    mass = result.history["mass_A"]
    assert abs(mass[-1] - mass[0]) <= 1e-12 * mass[0]


def test_frames_carry_velocity_and_pressure(tmp_path):
    pv = pytest.importorskip("pyvista")
    ng.run(case(time={"t_end": 0.5}, output={"every": 0.5}), out=tmp_path / "run")
    frame = pv.read(tmp_path / "run" / "frames" / "frame_00001.vtu")
    assert frame.point_data["velocity"].shape == (frame.n_points, 3)
    assert np.abs(frame.point_data["pressure"] - 2 * 0.5 / 3).max() < 1e-8


# ----------------------------------------------------------------------------- convergence

# v = (x² cos πy cos πz, π/2 x² sin πy cos πz, π/2 x² cos πy sin πz), p = 4 x³ cos πy cos πz on
# the unit cube, mu = 1: no slip on xmin, slip on the y and z faces, free (zero traction) on
# xmax; the force and the source are -div(2 eps(v)) + grad p and div v.
MANUFACTURED = {
    "source": "(2*x + pi^2*x^2)*cos(pi*y)*cos(pi*z)",
    "force": [
        "(-4 + 2*pi^2*x^2 - 2*pi^2*x + 12*x^2)*cos(pi*y)*cos(pi*z)",
        "pi*(-1 + 2*x + 2*pi^2*x^2 - 4*x^3)*sin(pi*y)*cos(pi*z)",
        "pi*(-1 + 2*x + 2*pi^2*x^2 - 4*x^3)*cos(pi*y)*sin(pi*z)",
    ],
    "walls": ["xmin"],
    "slip": ["ymin", "ymax", "zmin", "zmax"],
}


def manufactured_errors(maxh: float) -> tuple[float, float, float, float]:
    sim = Simulation(
        case(geometry={"kind": "box", "maxh": maxh}, parameters={}, growth={"kind": "stokes", **MANUFACTURED})
    )
    flow = sim.growth
    flow.solve(sim.disc.points, 0.0, sim.u)
    x, y, z = ngs.x, ngs.y, ngs.z
    pi = math.pi
    cy, cz, sy, sz = ngs.cos(pi * y), ngs.cos(pi * z), ngs.sin(pi * y), ngs.sin(pi * z)
    exact = ngs.CF((x**2 * cy * cz, pi / 2 * x**2 * sy * cz, pi / 2 * x**2 * cy * sz))
    grad = ngs.CF(tuple(exact.Diff(c) for c in (x, y, z)), dims=(3, 3)).trans
    pressure = 4 * x**3 * cy * cz
    vh, ph = flow.gf.components
    mesh = sim.disc.mesh

    def norm(cf) -> float:
        return math.sqrt(ngs.Integrate(ngs.InnerProduct(cf, cf), mesh, order=8))

    h = max(sim.disc.tets.shape[0] ** (-1 / 3), 0.0)  # (1/ne)^(1/3): the mesh size of a unit cube
    return h, norm(vh - exact), norm(ngs.Grad(vh) - grad), norm(ph - pressure)


def test_taylor_hood_converges_at_its_known_rates():
    """P2/P1: velocity O(h³) in L2 and O(h²) in H1, pressure O(h²) in L2 (fitted slopes)."""
    rows = np.array([manufactured_errors(h) for h in (0.5, 0.25, 0.125)])
    logh = np.log(rows[:, 0])
    slopes = [np.polyfit(logh, np.log(rows[:, k]), 1)[0] for k in (1, 2, 3)]
    assert slopes[0] > 2.8  # measured 3.10
    assert slopes[1] > 1.9  # measured 2.00
    assert slopes[2] > 1.9  # measured 2.19
    assert rows[-1, 1] < 1e-3


# ----------------------------------------------------------------------------- the channel


def mirrored_channel(maxh: float):
    """The box [0, 4] × [0, 1] × [0, 1] meshed mirror-symmetric about x = 2 (a half mesh
    and its mirror image), with the box kind's face names; and the mirror map of the
    vertices."""
    import netgen.meshing as nm
    from netgen.occ import Box, OCCGeometry, Pnt, X, Y, Z

    half = Box(Pnt(0, 0, 0), Pnt(2, 1, 1))
    for name, axis in (("x", X), ("y", Y), ("z", Z)):
        half.faces.Min(axis).name = f"{name}min"
        half.faces.Max(axis).name = f"{name}max"
    half.faces.Max(X).name = "mid"
    m = OCCGeometry(half).GenerateMesh(maxh=maxh)
    points = np.array([p.p for p in m.Points()])
    tets = np.array([[v.nr - 1 for v in e.vertices] for e in m.Elements3D()])
    tris = np.array([[v.nr - 1 for v in e.vertices] for e in m.Elements2D()])
    face = np.array([e.index - 1 for e in m.Elements2D()])
    n = len(points)
    mid = np.abs(points[:, 0] - 2) < 1e-12
    image = np.empty(n, np.int64)
    image[mid] = np.flatnonzero(mid)
    image[~mid] = n + np.arange((~mid).sum())
    mirrored = points[~mid].copy()
    mirrored[:, 0] = 4 - mirrored[:, 0]
    out = nm.Mesh(dim=3)
    out.AddPoints(np.vstack([points, mirrored]))
    names = ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"]
    for k, name in enumerate(names):
        out.Add(nm.FaceDescriptor(surfnr=k + 1, domin=1, domout=0, bc=k + 1))
        out.SetBCName(k, name)
    for i in range(m.GetNFaceDescriptors()):
        name, sel = m.GetBCName(i), tris[face == i]
        if name == "mid" or not len(sel):
            continue
        out.AddElements(dim=2, index=names.index(name) + 1, data=sel.astype(np.int32), base=0)
        other = "xmax" if name == "xmin" else name
        flipped = image[sel][:, [1, 0, 2]].astype(np.int32)
        out.AddElements(dim=2, index=names.index(other) + 1, data=flipped, base=0)
    both = np.vstack([tets, image[tets][:, [1, 0, 2, 3]]]).astype(np.int32)
    out.AddElements(dim=3, index=1, data=both, base=0)
    out.SetMaterial(1, "tissue")
    mirror = np.empty(len(points) + len(mirrored), np.int64)
    mirror[np.arange(n)] = image
    mirror[image[~mid]] = np.flatnonzero(~mid)
    return ngs.Mesh(out), mirror


def channel(**growth) -> Case:
    """Tissue between two no-slip walls (ymin, ymax) with slip planes z and a source band
    around x = 2 (material coordinates): it flows out of both free ends."""
    return case(
        geometry={"kind": "box", "min": [0, 0, 0], "max": [4, 1, 1], "maxh": 0.3},
        species={"A": {"D": 0.01, "initial": "1 + (x - 2)^2"}},
        growth={
            "kind": "stokes",
            "source": "s0*(1 - smoothstep(abs(X0 - 2), 0.3, 0.5))",
            "walls": ["ymin", "ymax"],
            "slip": ["zmin", "zmax"],
            **growth,
        },
        remesh={"enabled": False, "min_quality": 0.05},
        time={"t_end": 1.0},
        output={"every": 0.5},
    )


def test_a_channel_balances_its_source_against_the_outflow():
    """∫ s dV (as the solver integrates it) = ∮ v·n ds, to 1e-8; nothing leaves through
    the walls or the slip planes; each end takes half."""
    sim = Simulation(channel())
    flow = sim.growth
    flow.solve(sim.disc.points, 0.0, sim.u)
    mesh = sim.disc.mesh
    vh = flow.gf.components[0]
    normal = ngs.specialcf.normal(3)
    source = -flow.f.vec.FV().NumPy()[3 * flow.vdofs :].sum()  # -(rhs tested with q = 1)
    out = {
        b: ngs.Integrate(vh * normal, mesh, ngs.BND, order=4, definedon=mesh.Boundaries(b))
        for b in ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")
    }
    band = 0.5 * (0.3 + 0.5) * 2  # ∫ of the smoothstep band along x (symmetric ramps), × s0 below
    assert source == pytest.approx(0.5 * band, rel=1e-3)
    assert abs(sum(out.values()) - source) <= 1e-8 * source
    assert max(abs(out[b]) for b in ("ymin", "ymax", "zmin", "zmax")) < 1e-12
    assert out["xmin"] == pytest.approx(source / 2, rel=5e-3)  # an unstructured mesh


def test_a_mirror_symmetric_channel_stays_mirror_symmetric():
    """On a mesh symmetric about x = 2 the velocity, the motion and the species stay
    symmetric to rounding through a run at default settings."""
    mesh, mirror = mirrored_channel(0.3)
    sim = Simulation(channel(), mesh=mesh)
    v = sim.growth.velocity(0.0, sim.u)
    scale = np.abs(v).max()
    assert np.abs(v[mirror, 0] + v[:, 0]).max() < 1e-12 * scale
    assert np.abs(v[mirror, 1:] - v[:, 1:]).max() < 1e-12 * scale
    sim.run()
    x = sim.disc.points
    assert x[:, 0].min() < -0.2  # it did grow out of both ends
    assert np.abs(4 - x[mirror, 0] - x[:, 0]).max() < 1e-12
    assert np.abs(x[mirror, 1:] - x[:, 1:]).max() < 1e-12
    assert np.abs(sim.u[:, mirror] - sim.u).max() < 1e-12


# ----------------------------------------------------------------------------- mass across remeshes


@pytest.mark.slow
def test_species_carried_by_the_flow_keep_their_mass_across_twenty_remeshes():
    """R = 0, no flux: every species' mass is kept to 1e-10 through >= 20 remeshes of a
    sheared channel (quality-triggered and stretch-triggered)."""
    c = channel()
    c = Case.from_dict(
        {
            **c.to_dict(),
            "species": {
                "A": {"D": 0.01, "initial": "1 + (x - 2)^2"},
                "B": {"D": 0.0, "initial": "smoothstep(x, 1, 1.5)"},
            },
            "parameters": {"s0": 2.0},
            "remesh": {"min_quality": 0.3, "max_stretch": 1.02},
            "time": {"t_end": 1.5},
        }
    )
    result = ng.run(c, out=None)
    sim = result.simulation
    assert sim.stats.remeshes >= 20
    for name in ("A", "B"):
        mass = np.array(result.history[f"mass_{name}"])
        assert np.abs(mass - mass[0]).max() <= 1e-10 * mass[0], name
    assert min(result.history["min_quality"]) >= 0.3


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("growth", "message"),
    [
        (
            {"kind": "stokes"},
            "growth.source: required for growth.kind = 'stokes' (the volume source, an expression, "
            'e.g. "rho*hill(C, K, 2)")',
        ),
        (
            {"kind": "stokes", "source": 1, "walls": "surface"},
            "growth.walls: expected a list of boundary names, got 'surface'",
        ),
        (
            {"kind": "stokes", "source": 1, "walls": ["surface"], "slip": ["surface"]},
            "growth.slip: boundary 'surface' is also in growth.walls",
        ),
        (
            {"kind": "stokes", "source": 1, "force": [0, 0, -1]},
            "growth.force: a body force on a tissue with no wall has no steady creeping flow; "
            "give growth.walls (the faces held in place)",
        ),
        (
            {"kind": "stokes", "source": 1, "walls": ["surface"], "force": [0, 0]},
            "growth.force: expected a list of three expressions, got [0, 0]",
        ),
        (
            {"kind": "stokes", "source": 1, "boundary": "surface"},
            "growth.boundary: not for growth.kind = 'stokes' (the flow moves every vertex)",
        ),
        (
            {"kind": "stokes", "source": 1, "fixed": ["surface"]},
            "growth.fixed: not for growth.kind = 'stokes'; no-slip faces are growth.walls",
        ),
        (
            {"kind": "normal", "boundary": "surface", "speed": 1, "source": 1},
            "growth.source: only for growth.kind = 'stokes'",
        ),
        (
            {"kind": "normal", "boundary": "surface", "speed": 1, "viscosity": 2},
            "growth.viscosity: only for growth.kind = 'stokes'",
        ),
        (
            {"kind": "stokes", "source": "s0*Q"},
            "growth.source: unknown name 'Q' in 's0*Q'",
        ),
    ],
)
def test_the_flow_keys_are_checked(growth, message):
    with pytest.raises(CaseError) as err:
        case(growth=growth)
    assert str(err.value).startswith(message)


@pytest.mark.parametrize(
    ("geometry", "growth", "message"),
    [
        (
            {"kind": "sphere", "radius": 1.0, "maxh": 0.4},
            {"kind": "stokes", "source": "s0", "walls": ["surfac"]},
            "growth.walls: unknown boundary 'surfac'; did you mean 'surface'? (boundaries of this geometry: surface)",
        ),
        (
            {"kind": "sphere", "radius": 1.0, "maxh": 0.4},
            {"kind": "stokes", "source": "s0", "slip": ["surface"]},
            "growth.walls, growth.slip: every outer face is a wall or slip face, so the tissue has nowhere "
            "to grow (a source needs an outflow); leave at least one face free",
        ),
        (
            {"kind": "ellipsoid", "maxh": 0.4},
            {"kind": "stokes", "source": "s0", "walls": [], "slip": ["surface"]},
            "growth.walls, growth.slip: every outer face",
        ),
        (
            {"kind": "cylinder", "maxh": 0.4},
            {"kind": "stokes", "source": "s0", "slip": ["side"]},
            "growth.slip: boundary 'side' is not a plane normal to the x, y or z axis (slip is supported on "
            "such planes, e.g. symmetry planes); make it a wall or leave it free",
        ),
    ],
)
def test_the_flow_boundaries_are_checked_against_the_mesh(geometry, growth, message):
    with pytest.raises(CaseError) as err:
        Simulation(case(geometry=geometry, growth=growth))
    assert str(err.value).startswith(message)


def test_a_viscosity_that_turns_negative_stops_the_run():
    c = case(growth={"kind": "stokes", "source": "s0", "viscosity": "1 - 2*t"})
    with pytest.raises(NumericalError) as err:
        ng.run(c, out=None)
    assert "growth.viscosity '1 - 2*t' must be positive and finite, found" in str(err.value)


# ----------------------------------------------------------------------------- the built-in case


@pytest.mark.slow
def test_bone_growth_runs_at_default_settings_through_dozens_of_remeshes(tmp_path):
    """`ngorgano run bone_growth` as a user types it: it completes, remeshes at least 20
    times, every frame's and every fresh mesh's worst element is at or above 0.3 (the
    case's min_quality), the rod elongates (400 µm: measured 1002 µm at t = 72 h) from both
    ends alike, and the label keeps its mass."""
    import json
    import subprocess
    import sys

    from clitools import read_history

    cmd = [sys.executable, "-m", "ngorgano", "run", "bone_growth", "--out", "run", "--quiet"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["status"] == "completed" and record["t"] == 72.0
    assert record["remeshes"] >= 20
    assert min(e["quality_after"] for e in record["remesh_events"]) >= 0.3
    _, history = read_history(tmp_path / "run" / "history.csv")
    assert min(history["min_quality"]) >= 0.3
    label = np.array(history["mass_L"])
    assert np.abs(label - label[0]).max() <= 1e-10 * label[0]
    x = ng.io.read_frame(tmp_path / "run", -1).points
    assert x[:, 0].max() - x[:, 0].min() > 900.0
    assert abs(x[:, 0].max() + x[:, 0].min()) < 0.01 * x[:, 0].max()
