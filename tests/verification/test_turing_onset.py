"""Linear (Turing) stability of the Schnakenberg ligand–receptor model.

    R_t = ΔR + γ(a - R + R²L),   L_t = dΔL + γ(b - R²L),   a = 0.1, b = 0.9

has the steady state R* = a + b = 1, L* = b/R*² = 0.9 with Jacobian J = [[0.8, 1],
[-1.8, -1]] (tr J = -0.2 < 0, det J = 1 > 0: stable without diffusion). A perturbation
ε cos(kx) grows like e^{σt}, σ the largest real eigenvalue of γJ - k² diag(1, d);
diffusion-driven instability needs d > d_c = 8.5676, the root of (0.8d - 1)² = 4d.

The P1 operator shifts k²: for the interpolated mode c = cos(kx) the lumped-mass P1
Laplacian acts as k_h² = cᵀKc / cᵀM_Lc (≈ k²(1 - O((kh)²))). We predict σ from k_h²,
which removes the spatial error of the eigenvalue, and also check that k_h² is within
the expected O((kh)²) of k².
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ngorgano
from ngorgano import Case, Snapshots

J = np.array([[0.8, 1.0], [-1.8, -1.0]])
GAMMA = 10.0
LX, WIDTH, MODE = 2.0 * math.pi, 0.25, 4
K = math.pi * MODE / LX  # k = 2: k² = 4 lies in the unstable band (0.74, 6.76) for d = 20
EPS = 1e-4
D_CRITICAL = 8.5676


def sigma(k2: float, d: float) -> float:
    return float(np.linalg.eigvals(GAMMA * J - k2 * np.diag([1.0, d])).real.max())


def test_reference_linear_stability():
    # d_c from (0.8 d - 1)² = 4 d, the larger root of 0.64 d² - 5.6 d + 1 = 0
    d_c = (5.6 + math.sqrt(5.6**2 - 4 * 0.64)) / (2 * 0.64)
    assert d_c == pytest.approx(D_CRITICAL, abs=1e-4)
    assert np.trace(J) < 0 < np.linalg.det(J)
    k2 = np.linspace(1e-3, 40.0, 40001)
    growth = lambda d: max(sigma(q, d) for q in k2[::20])  # noqa: E731
    assert growth(d_c * 1.01) > 0 > growth(d_c * 0.99)
    assert sigma(K**2, 20.0) > 1.0 and sigma(K**2, 5.0) < -1.0


@pytest.fixture(scope="module", params=[20.0, 5.0], ids=lambda d: f"d={d:g}")
def onset(request):
    d = request.param
    case = Case.from_dict(
        {
            "name": "turing_onset",
            "parameters": {"a": 0.1, "b": 0.9, "g": GAMMA, "d": d, "k": K, "eps": EPS},
            "geometry": {"kind": "box", "min": [0, 0, 0], "max": [LX, WIDTH, WIDTH], "maxh": 0.15},
            "species": {"R": {"D": 1.0, "initial": "1 + eps*cos(k*x)"}, "L": {"D": "d", "initial": 0.9}},
            "reactions": {"R": "g*(a - R + R^2*L)", "L": "g*(b - R^2*L)"},
            # Fixed steps: the adaptive control scales with |R| ≈ 1, not with the 1e-4
            # perturbation (rtol 1e-6 gives 2-4% errors in σ). ROS2 with dt = 0.0025:
            # its amplification matrix for this 2x2 mode system gives σ to 1e-4 relative.
            "time": {"t_end": 1.5, "dt": 0.0025, "adaptive": False},
            "output": {"every": 0.25},
        }
    )
    frames = Snapshots()
    result = ngorgano.run(case, observers=[frames])
    disc = result.simulation.disc
    c = np.cos(K * disc.points[:, 0])
    norm = c @ (disc.mass * c)
    k2h = float(c @ disc.apply_stiffness(c) / norm)
    amplitude = np.array([(u[0] - 1.0) @ (disc.mass * c) / norm for u in frames.u])
    return d, np.array(frames.t), amplitude, k2h, result


def test_discrete_wavenumber(onset):
    # P1 on a mesh with h ≈ 0.15: k h ≈ 0.3, expected relative shift ~ (kh)²/12 ≈ 0.75%
    _, _, _, k2h, _ = onset
    assert abs(k2h / K**2 - 1.0) < 2e-2


def test_growth_rate(onset):
    # Measured between t = 0.5 and 1.5 (the second eigenvalue, -88 / -23, has decayed
    # by e^{-40} / e^{-10} relative at t = 0.5; amplitude ≤ 5e-3, so nonlinear terms
    # are ≤ 1e-3 relative). Remaining error: the interpolated cos is not exactly a
    # discrete eigenvector of the unstructured mesh (mode mixing, measured ~1e-3) and
    # the time error (≤ 1e-4). Tolerance 1%.
    d, t, amp, k2h, _ = onset
    i1, i2 = (int(np.argmin(np.abs(t - s))) for s in (0.5, 1.5))
    rate = math.log(amp[i2] / amp[i1]) / (t[i2] - t[i1])
    expected = sigma(k2h, d)
    assert np.sign(rate) == np.sign(expected) == (1 if d > D_CRITICAL else -1)
    assert rate == pytest.approx(expected, rel=1e-2)
    # the rate is the same over every output interval after the transient: exponential
    rates = np.diff(np.log(np.abs(amp[2:]))) / np.diff(t[2:])
    np.testing.assert_allclose(rates, expected, rtol=1e-2)


def test_perturbation_stays_a_cosine(onset):
    # uniform in y, z and proportional to cos(kx): the residual after removing the mode
    # is the mode-mixing error of the unstructured mesh, O((kh)²) of the amplitude:
    # (kh)²/8 ≈ 1.1% for h = 0.15 (measured 1.2%); tolerance 3%
    _, _, amp, _, result = onset
    disc = result.simulation.disc
    c = np.cos(K * disc.points[:, 0])
    residual = result.field("R") - 1.0 - amp[-1] * c
    assert np.abs(residual).max() < 3e-2 * abs(amp[-1])
