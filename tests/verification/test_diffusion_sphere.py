"""Diffusion into the unit ball from a fixed surface value, against the series solution.

u_t = Δu in the unit ball, u = 0 at t = 0, u = 1 on the surface (Crank, *The
Mathematics of Diffusion*, §6.3):

    u(r, t) = 1 + 2/(π r) Σ (-1)^n / n sin(nπr) exp(-n²π²t),   u(0, t) = 1 + 2 Σ (-1)^n exp(-n²π²t)
    M(t)    = V (1 - 6/π² Σ exp(-n²π²t) / n²),                  V = 4π/3.

Geometry of the P1 mesh
-----------------------
The mesh is the inscribed polyhedron: its volume V_h is below V by O(h²), and the
missing caps lie at the surface, where u ≈ 1 as soon as t > 0. So the mass held by the
polyhedron is M(t) - (V - V_h) + O(h²·√t), *not* V_h (1 - 6/π² Σ ...): the latter
rescales the empty part V - M by V_h / V as well, which is wrong by (V - V_h)·S(t)
(≈ 4e-3 at h = 0.1, t = 0.1) and does not converge (it stalls at about -1.7e-3 for
h = 0.1 and 0.07). We compare with M(t) - (V - V_h).

The vertex nearest the origin is not at the origin (|x| ≈ 0.07 for maxh = 0.1), and u
varies by ~1e-2 over that distance at t = 0.05; we therefore compare the vertex value
with the series at that vertex's radius (which is the centre formula when r → 0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ngorgano
from ngorgano import Case, Snapshots

TIMES = (0.05, 0.1)
V_BALL = 4.0 * math.pi / 3.0
N_TERMS = 4000  # exp(-n²π²·0.05) underflows long before n = 4000


def u_exact(r: float, t: float) -> float:
    n = np.arange(1, N_TERMS + 1, dtype=float)
    decay = np.exp(-(n**2) * math.pi**2 * t)
    if r < 1e-12:
        return float(1.0 + 2.0 * np.sum((-1.0) ** n * decay))
    return float(1.0 + 2.0 / (math.pi * r) * np.sum((-1.0) ** n / n * np.sin(n * math.pi * r) * decay))


def empty_fraction(t: float) -> float:
    """S(t) = 6/π² Σ exp(-n²π²t)/n², so that M(t) = V (1 - S(t))."""
    n = np.arange(1, N_TERMS + 1, dtype=float)
    return float(6.0 / math.pi**2 * np.sum(np.exp(-(n**2) * math.pi**2 * t) / n**2))


def _run(maxh: float):
    case = Case.from_dict(
        {
            "name": "ball_uptake",
            "geometry": {"kind": "sphere", "radius": 1.0, "center": [0, 0, 0], "maxh": maxh},
            "species": {"u": {"D": 1.0, "initial": 0, "boundary": {"surface": {"value": 1}}}},
            # rtol 1e-5: time error in u and M measured below 1e-4 (same run with rtol 1e-7),
            # two orders below the spatial error we test for.
            "time": {"t_end": TIMES[-1], "dt": 1e-4, "rtol": 1e-5, "atol": 1e-6},
            "output": {"every": TIMES[0]},
        }
    )
    frames = Snapshots()
    result = ngorgano.run(case, observers=[frames])
    disc = result.simulation.disc
    radius = np.linalg.norm(disc.points, axis=1)
    i0 = int(np.argmin(radius))
    v_h = float(disc.mass.sum())
    errors = {}
    for t in TIMES:
        k = int(np.argmin(np.abs(np.asarray(frames.t) - t)))
        assert abs(frames.t[k] - t) < 1e-12
        centre = frames.u[k][0, i0] - u_exact(radius[i0], t)
        m_exact = V_BALL * (1.0 - empty_fraction(t)) - (V_BALL - v_h)
        j = int(np.argmin(np.abs(result.history["t"] - t)))
        mass = (result.history["mass_u"][j] - m_exact) / m_exact
        errors[t] = (centre, mass)
    return {
        "result": result,
        "r0": float(radius[i0]),
        "v_h": v_h,
        "ne": result.simulation.mesh.ne,
        "errors": errors,
    }


@pytest.fixture(scope="module")
def runs():
    return {maxh: _run(maxh) for maxh in (0.2, 0.1)}


def test_reference_series_is_consistent():
    # the r -> 0 limit of the radial series is the centre formula; M(0) = 0 (Σ 1/n² = π²/6,
    # truncated at 1/N), M(∞) = V, and the short-time expansion M/V = 6√(t/π) - 3t
    for t in TIMES:
        assert u_exact(1e-7, t) == pytest.approx(u_exact(0.0, t), abs=1e-10)
    assert empty_fraction(0.0) == pytest.approx(1.0, abs=1.0 / N_TERMS)
    assert 1.0 - empty_fraction(1e-4) == pytest.approx(6.0 * math.sqrt(1e-4 / math.pi) - 3e-4, rel=1e-6)
    assert empty_fraction(5.0) < 1e-20
    assert u_exact(0.0, 0.1) == pytest.approx(0.2929, abs=1e-4)


def test_mesh_is_the_inscribed_polyhedron(runs):
    for maxh, run in runs.items():
        pts = run["result"].simulation.disc.points
        assert np.linalg.norm(pts, axis=1).max() == pytest.approx(1.0, abs=1e-9)
        # volume deficit of an inscribed polyhedron: O(h²), about h²/8·area/V·... < h²
        assert 0.0 < (V_BALL - run["v_h"]) / V_BALL < maxh**2
        assert run["r0"] < maxh


@pytest.mark.parametrize("t", TIMES)
def test_centre_value_and_mass(runs, t):
    # Expected error at maxh = 0.1: O(h²) from P1 + mass lumping (the uptake front has
    # width √t ≈ 0.22-0.32, i.e. 2-3 elements: (h/ℓ)²/12 ≈ 2e-2 relative to the front
    # height) plus the polyhedral boundary (h²/8 inside the sphere: |∂u(0)/∂R|·h²/8 ≈
    # 1.5e-3 at t = 0.1). Measured: centre 8.7e-3 / 3.5e-3, mass 8e-3 / 6e-4 relative at
    # t = 0.05 / 0.1; the ratio err/h² is stable (0.8-0.9 centre, ~2 mass) over maxh =
    # 0.07-0.2. Tolerance 1.5·h² = 1.5e-2 for both (absolute on a unit-scale centre value,
    # relative for the mass).
    run = runs[0.1]
    centre, mass = run["errors"][t]
    tol = 1.5 * 0.1**2
    assert abs(centre) < tol, f"centre error {centre:.3e} at t={t}"
    assert abs(mass) < tol, f"relative mass error {mass:.3e} at t={t}"


@pytest.mark.parametrize("t", TIMES)
def test_error_drops_on_refinement(runs, t):
    coarse, fine = runs[0.2], runs[0.1]
    # element count ratio 8.6 -> h ratio 2.05: second order predicts an error ratio of 4.2.
    # Require > 3 (observed order > 1.5): rejects first order (ratio 2) while allowing for
    # the pre-asymptotic coarse mesh. Measured ratios: centre 4.0 / 3.8, mass 4.2 / 11.
    h_ratio = (fine["ne"] / coarse["ne"]) ** (1.0 / 3.0)
    assert 1.8 < h_ratio < 2.3
    for k, what in enumerate(("centre value", "mass")):
        e_c, e_f = abs(coarse["errors"][t][k]), abs(fine["errors"][t][k])
        assert e_c / e_f > 3.0, f"{what}: error {e_c:.3e} -> {e_f:.3e} (ratio {e_c / e_f:.2f})"


def test_dirichlet_value_is_held(runs):
    result = runs[0.1]["result"]
    disc = result.simulation.disc
    surface = disc.boundary_vertices("surface")
    assert len(surface) > 100
    np.testing.assert_array_equal(result.field("u")[surface], 1.0)
    # maximum principle of the continuous problem, 0 <= u <= 1; P1 on Netgen meshes is not
    # exactly monotone, so allow an O(h²) overshoot but nothing larger
    assert result.field("u").max() <= 1.0 + 1e-2
