"""Travelling front of the bistable (Nagumo) equation in a long thin box.

u_t = D u_xx + u(1-u)(u-a), 0 < a < 1/2, has the exact travelling wave

    U(x - ct) = 1 / (1 + exp((x - ct)/√(2D))),   c = √(D/2) (1 - 2a),

invading the u = 0 state. With zero flux on all walls the problem is one-dimensional in
x; far from the ends of the box the mass is ∫u = A·(front position) + const, so the front
speed is dM/dt / A with A the cross-section.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ngorgano
from ngorgano import Case

LENGTH, WIDTH, X_FRONT = 24.0, 0.4, 7.0
T1, T2 = 4.0, 14.0
D = 1.0


@pytest.fixture(scope="module", params=[0.25, 0.4], ids=lambda a: f"a={a}")
def front(request):
    a = request.param
    case = Case.from_dict(
        {
            "name": "nagumo_front",
            "parameters": {"a": a, "x0": X_FRONT, "w": math.sqrt(2.0 * D)},
            "geometry": {"kind": "box", "min": [0, 0, 0], "max": [LENGTH, WIDTH, WIDTH], "maxh": 0.2},
            # the exact wave profile, 0.5(1 - tanh(ξ/(2√(2D)))) = 1/(1 + exp(ξ/√(2D)))
            "species": {"u": {"D": D, "initial": "0.5*(1 - tanh((x - x0)/(2*w)))"}},
            "reactions": {"u": "u*(1 - u)*(u - a)"},
            # rtol 1e-5: changing it to 1e-4 moves the measured speed by 3e-5 (relative)
            "time": {"t_end": T2, "dt": 0.01, "rtol": 1e-5, "atol": 1e-6},
            "output": {"every": 2.0},
        }
    )
    result = ngorgano.run(case)
    area = result.simulation.disc.mass.sum() / LENGTH  # the box is meshed exactly
    return a, result, area


def test_cross_section_is_exact(front):
    _, _, area = front
    assert area == pytest.approx(WIDTH**2, rel=1e-12)


def test_front_speed(front):
    # Expected error (relative to c): P1 + lumping on a front of width ℓ = √(2D) = 1.41
    # with h = 0.2: (h/ℓ)²/12 ≈ 2e-3. The wave is truncated at the walls: at x = 0 it
    # misses ∫ f(U) ≈ (1-a)·ℓ·e^{-x0/ℓ} = 2-4% of c, which relaxes like e^{-(1-a)t} and
    # is down to 0.1% (a = 0.25) / 0.4% (a = 0.4) at t = 4; the far wall stays > 12 from
    # the front (< 1e-4). Time error < 1e-4. Tolerance 1%.
    a, result, area = front
    c = math.sqrt(D / 2.0) * (1.0 - 2.0 * a)
    t = result.history["t"]
    m = result.history["mass_u"]
    i1, i2 = (int(np.argmin(np.abs(t - s))) for s in (T1, T2))
    assert (t[i1], t[i2]) == pytest.approx((T1, T2), abs=1e-12)
    speed = (m[i2] - m[i1]) / (area * (t[i2] - t[i1]))
    assert speed == pytest.approx(c, rel=1e-2)


def test_front_moves_steadily(front):
    # the speed over each 2-unit interval after the start-up (same error budget: the
    # wall transient is at most 0.4% from t = 4 on)
    a, result, area = front
    c = math.sqrt(D / 2.0) * (1.0 - 2.0 * a)
    t = result.history["t"]
    m = result.history["mass_u"]
    sel = t >= T1 - 1e-12
    speeds = np.diff(m[sel]) / (area * np.diff(t[sel]))
    assert len(speeds) == 5
    np.testing.assert_allclose(speeds, c, rtol=1e-2)


def test_profile_is_the_travelling_wave(front):
    # the final field against U(x - x_f), x_f from the mass: ∫_0^L U(x - x_f) dx = x_f +
    # √(2D)·[ln(1 + e^{-x_f/√(2D)}) - ln(1 + e^{-(L-x_f)/√(2D)})], the bracket is < 3e-3
    # for x_f >= 8.5, a phase error that moves u by < 1e-3. Nodal P1 error O(h²): (h/ℓ)²/12·max|U''|·ℓ² ≈ 2e-3; tolerance 1e-2.
    a, result, area = front
    w = math.sqrt(2.0 * D)
    x = result.simulation.disc.points[:, 0]
    u = result.field("u")
    x_f = result.history["mass_u"][-1] / area
    exact = 1.0 / (1.0 + np.exp((x - x_f) / w))
    assert np.abs(u - exact).max() < 1e-2
    # monotone profile in x: uniform across the thin cross-section
    order = np.argsort(x)
    assert np.all(np.diff(u[order]) < 2e-3)
