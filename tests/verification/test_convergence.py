"""Orders of convergence: second order in space (P1, L2) and each scheme's order in time."""

from __future__ import annotations

import math

import ngsolve as ngs
import numpy as np
import pytest

import ngorgano
from ngorgano import Case
from ngorgano.numerics.steppers import SCHEMES

# --------------------------------------------------------------------------- space

D, DECAY, T_SPACE = 0.1, 1.0, 0.2
MAXH = (0.4, 0.2, 0.1)


def spatial_case(maxh: float, shift: float, dt: float = 2e-3) -> Case:
    """u_t = DΔu - δu on the unit box, zero flux; exact solution
    u = e^{-δt} (s + cos πx cos πy cos πz e^{-3π²Dt})."""
    return Case.from_dict(
        {
            "name": "decaying_mode",
            "parameters": {"D": D, "delta": DECAY, "s": shift},
            "geometry": {"kind": "box", "min": [0, 0, 0], "max": [1, 1, 1], "maxh": maxh},
            "species": {"u": {"D": "D", "initial": "s + cos(pi*x)*cos(pi*y)*cos(pi*z)"}},
            "reactions": {"u": "-delta*u"},
            # fixed steps: ROS2 with dt = 2e-3 (hλ = 8e-3 for the mode) has a time error
            # of ~1e-5 in L2, 0.3% of the spatial error at maxh = 0.1 (adaptive ROS2 with
            # rtol 1e-7 gives the same L2 errors to 0.3%)
            "time": {"t_end": T_SPACE, "dt": dt, "adaptive": False},
            "output": {"every": T_SPACE},
            # a signed field is not a concentration: no positivity clip (shift = 0)
            "solver": {"positive": shift > 0},
        }
    )


def l2_error(result, shift: float) -> float:
    mesh = result.simulation.mesh
    gf = ngs.GridFunction(ngs.H1(mesh, order=1))
    gf.vec.FV().NumPy()[:] = result.field("u")  # order-1 H1 dofs are the vertices
    mode = ngs.cos(ngs.pi * ngs.x) * ngs.cos(ngs.pi * ngs.y) * ngs.cos(ngs.pi * ngs.z)
    exact = math.exp(-DECAY * T_SPACE) * (shift + mode * math.exp(-3 * math.pi**2 * D * T_SPACE))
    # order 5: the integrand (u_h - u)² is smooth per element; the quadrature error is
    # O(h^6), far below the O(h^4) squared discretization error
    return math.sqrt(ngs.Integrate((gf - exact) ** 2, mesh, order=5))


@pytest.fixture(scope="module", params=[1.0, 0.0], ids=["positive", "signed"])
def spatial(request):
    # s = 0: the mode alone, which changes sign (a legitimate solution of a linear PDE);
    # s = 1: the same mode on a constant background, a non-negative "concentration"
    shift = request.param
    out = []
    for maxh in MAXH:
        result = ngorgano.run(spatial_case(maxh, shift))
        out.append((result.simulation.mesh.ne, l2_error(result, shift), result))
    return shift, out


def test_element_counts(spatial):
    # halving maxh multiplies the tetrahedra by ~8 (measured 80, 648, 4785)
    _, out = spatial
    ne = [o[0] for o in out]
    assert ne[0] >= 40
    ratios = np.array(ne[1:]) / np.array(ne[:-1])
    assert np.all((ratios > 5.0) & (ratios < 11.0)), f"element counts {ne}"


def test_spatial_order_two(spatial):
    # u is smooth and the time error negligible: lumped P1 is O(h²) in L2. Fitted slope
    # with h ∝ n_elements^(-1/3): measured 2.09 (local 2.16, 2.01) for the positive data.
    shift, out = spatial
    h = np.array([o[0] for o in out], dtype=float) ** (-1.0 / 3.0)
    err = np.array([o[1] for o in out])
    slope = np.polyfit(np.log(h), np.log(err), 1)[0]
    assert 1.8 <= slope <= 2.3, f"L2 errors {err} for h {h}: slope {slope:.3f}"
    # size: the L2 error of the nodal interpolant of the mode (amplitude 0.45) on the
    # maxh = 0.1 mesh is 4.9e-3; the solution error is of that size (measured 3.7e-3)
    assert err[-1] < 1e-2


def test_time_error_is_negligible_in_the_spatial_study():
    # halving dt on the middle mesh changes u (L2) by less than 1% of the finest spatial
    # error (3.7e-3), which moves the fitted slope by < 0.01 (measured: 1.0e-5)
    a = ngorgano.run(spatial_case(0.2, 1.0, dt=2e-3))
    b = ngorgano.run(spatial_case(0.2, 1.0, dt=1e-3))
    m = a.simulation.disc.mass
    diff = a.field("u") - b.field("u")
    assert math.sqrt(float(diff**2 @ m)) < 1e-2 * 3.7e-3


# --------------------------------------------------------------------------- time

T_TIME = 1.0
DTS = (0.05, 0.025, 0.0125, 0.00625)
DT_REFERENCE = 2.5e-4


def temporal_case(scheme: str, dt: float) -> Case:
    """Logistic growth with diffusion and a nonlinear outflow on one face: every term
    of the semi-discrete system (diffusion, reaction, boundary flux) is exercised."""
    return Case.from_dict(
        {
            "name": "logistic",
            "geometry": {"kind": "box", "min": [0, 0, 0], "max": [1, 1, 1], "maxh": 0.4},
            "species": {
                "u": {
                    "D": 0.1,
                    "initial": "0.2 + 0.1*cos(pi*x)*cos(pi*y) + 0.05*sin(pi*z)",
                    "boundary": {"xmax": {"flux": "0.3*u^2"}},
                }
            },
            # growth rate f'(u) = 1 - 2u <= 0.6: h·λ <= 0.03, far from ROS2's pole at 1/γ
            "reactions": {"u": "u*(1 - u)"},
            "time": {"t_end": T_TIME, "dt": dt, "adaptive": False},
            "output": {"every": T_TIME},
            "solver": {"scheme": scheme},
        }
    )


@pytest.fixture(scope="module")
def time_reference():
    # ROS2 at dt = 2.5e-4: its own error is (2.5e-4/6.25e-3)² = 1.6e-3 times the
    # smallest ROS2 error below, and smaller still against the first-order schemes
    return ngorgano.run(temporal_case("ros2", DT_REFERENCE))


@pytest.mark.parametrize("name", list(SCHEMES))
def test_temporal_order(name, time_reference):
    # All schemes discretize the same semi-discrete system (same vertex quadrature for
    # reactions and fluxes), so the reference from ROS2 serves every scheme; a scheme
    # that solved a different system would show a plateau. Measured slopes: ros2 1.92
    # (1.89 -> 1.95 -> 1.97 as dt -> 0: pre-asymptotic), imex 1.00, newton 0.99.
    order = SCHEMES[name].order
    m = time_reference.simulation.disc.mass
    errors = []
    for dt in DTS:
        result = ngorgano.run(temporal_case(name, dt))
        assert result.t == pytest.approx(T_TIME, abs=1e-12)
        assert result.steps_accepted == round(T_TIME / dt)
        e = result.u - time_reference.u
        errors.append(math.sqrt(float(((e**2) @ m).sum()) / m.sum()))
    slope = np.polyfit(np.log(DTS), np.log(errors), 1)[0]
    assert abs(slope - order) <= 0.25, f"{name}: errors {errors}, slope {slope:.3f}, order {order}"
