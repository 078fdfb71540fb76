"""Reversible mass-action binding m X + n Y ⇌ C on a coarse ball.

With r = k⁺ X^m Y^n - k⁻ C the rates are X' = -m r, Y' = -n r, C' = r, so X + mC and
Y + nC are conserved pointwise by the kinetics and, with zero flux, their integrals are
conserved by any diffusion. The discretization keeps them exactly: the kinetics are
vertex-local with c·f = 0 for c = (1, 0, m) and (0, 1, n), the lumped P1 diffusion
conserves Σ m_v u_v of each species, and every scheme is built from these two pieces
(ROS2: cᵀ(I - γhJ_f)⁻¹ = cᵀ because cᵀJ_f = 0), so the totals are constant to round-off.

For uniform initial data the diffusion term vanishes and each vertex follows the ODE to
the equilibrium k⁺ X^m Y^n = k⁻ C on the conservation line, computed here by bisection.
"""

from __future__ import annotations

import numpy as np
import pytest

import ngorgano
from ngorgano import Case, Observer

STOICHIOMETRY = [(1, 1), (2, 1)]
RATES = {"mild": (1.0, 0.5), "stiff": (2e4, 1.0)}
UNIFORM = (1.0, 0.8, 0.1)  # X, Y, C at t = 0
NONUNIFORM_X = "1 + 0.9*cos(pi*x)*cos(pi*y)"


def equilibrium(m: int, n: int, kp: float, km: float, x0: float, y0: float, c0: float):
    """(X, Y, C) with kp X^m Y^n = km C, X + mC = x0 + m c0, Y + nC = y0 + n c0."""
    tx, ty = x0 + m * c0, y0 + n * c0
    lo, hi = 0.0, min(tx / m, ty / n)  # g(lo) > 0 > g(hi), g decreasing in C
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if kp * (tx - m * mid) ** m * (ty - n * mid) ** n - km * mid > 0:
            lo = mid
        else:
            hi = mid
    c = 0.5 * (lo + hi)
    return np.array([tx - m * c, ty - n * c, c])


class Extremes(Observer):
    """Smallest value seen after any accepted step (and at the output times)."""

    def __init__(self):
        self.min = np.inf

    def frame(self, sim) -> None:
        self.min = min(self.min, float(sim.u.min()))

    def step(self, sim) -> None:
        self.min = min(self.min, float(sim.u.min()))


def raw_minimum(result, extremes: Extremes) -> float:
    """The most negative value the scheme produced, also if the run clipped it afterwards."""
    clipped = getattr(result.simulation.stats, "clipped", 0.0)
    return min(extremes.min, -clipped)


def make_case(m, n, rates, *, initial=UNIFORM, D=(0.0, 0.0, 0.0), time=None):
    kp, km = RATES[rates]
    r = f"kp*X^{m}*Y^{n} - km*C"
    time = time or {"t_end": 30.0 if rates == "mild" else 2.0}
    return Case.from_dict(
        {
            "name": f"binding_{m}{n}_{rates}",
            "parameters": {"kp": kp, "km": km},
            "geometry": {"kind": "sphere", "radius": 1.0, "maxh": 0.4},
            "species": {
                "X": {"D": D[0], "initial": initial[0]},
                "Y": {"D": D[1], "initial": initial[1]},
                "C": {"D": D[2], "initial": initial[2]},
            },
            "reactions": {"X": f"-{m}*({r})", "Y": f"-{n}*({r})", "C": r},
            "time": time,
            "output": {"every": time["t_end"] / 10},
        }
    )


def run(case):
    extremes = Extremes()
    result = ngorgano.run(case, observers=[extremes])
    return result, raw_minimum(result, extremes)


def totals(result, m, n):
    h = result.history
    return h["mass_X"] + m * h["mass_C"], h["mass_Y"] + n * h["mass_C"]


def assert_conserved(result, m, n):
    # round-off only: ~1e-16 per vertex operation; measured <= 1.5e-14 in these runs and
    # 6e-13 with dt = 0.1 (stiff Jacobians amplify round-off by ~h·k⁺). 1e-10 allows for
    # that without hiding any real leak (a discretization leak would be O(h²) or O(dt))
    assert len(result.history["t"]) == 11
    for total in totals(result, m, n):
        np.testing.assert_allclose(total, total[0], rtol=1e-10, atol=0)


UNIFORM_RUNS: dict = {}


def uniform_run(m, n, rates, fixed_dt=None):
    key = (m, n, rates, fixed_dt)
    if key not in UNIFORM_RUNS:
        time = None
        if fixed_dt is not None:
            time = {"t_end": 2.0, "dt": fixed_dt, "adaptive": False}
        UNIFORM_RUNS[key] = run(make_case(m, n, rates, time=time))
    return UNIFORM_RUNS[key]


@pytest.mark.parametrize("rates", list(RATES))
@pytest.mark.parametrize(("m", "n"), STOICHIOMETRY, ids=["X+Y", "2X+Y"])
def test_equilibrium(m, n, rates):
    # relaxation rate >= k⁻ = 0.5 (mild, 30 time units: e^{-15}) or ~1e3 (stiff): the
    # exact solution is at the equilibrium to < 1e-6; ROS2's fixed point is f = 0 exactly
    result, _ = uniform_run(m, n, rates)
    kp, km = RATES[rates]
    expected = equilibrium(m, n, kp, km, *UNIFORM)
    x, y, c = expected
    assert np.all(expected > 0)
    assert kp * x**m * y**n == pytest.approx(km * c, rel=1e-12)
    assert (x + m * c, y + n * c) == pytest.approx((UNIFORM[0] + m * UNIFORM[2], UNIFORM[1] + n * UNIFORM[2]))
    np.testing.assert_allclose(result.u, np.repeat(expected[:, None], result.u.shape[1], 1), rtol=1e-6)


@pytest.mark.parametrize("rates", list(RATES))
@pytest.mark.parametrize(("m", "n"), STOICHIOMETRY, ids=["X+Y", "2X+Y"])
def test_conserved_totals_uniform(m, n, rates):
    result, _ = uniform_run(m, n, rates)
    assert_conserved(result, m, n)


@pytest.mark.parametrize("fixed_dt", [None, 0.01], ids=["adaptive", "dt=0.01"])
@pytest.mark.parametrize(("m", "n"), STOICHIOMETRY, ids=["X+Y", "2X+Y"])
def test_stiff_uniform_positive_and_at_equilibrium(m, n, fixed_dt):
    # For uniform data each vertex is the kinetics ODE; the linearized ROS2 stability
    # function R(z) = (1 + (1-2γ)z)/(1-γz)² is positive on z < 0, so the stiff binding
    # (h·k⁺·(X+Y) ~ 200 for dt = 0.01) must neither oscillate nor cross zero.
    result, lowest = uniform_run(m, n, "stiff", fixed_dt)
    assert lowest >= -1e-12
    expected = equilibrium(m, n, *RATES["stiff"], *UNIFORM)
    np.testing.assert_allclose(result.u, np.repeat(expected[:, None], result.u.shape[1], 1), rtol=1e-6)
    assert_conserved(result, m, n)


NONUNIFORM_D = (1.0, 0.5, 0.1)
NONUNIFORM_RUNS: dict = {}


def nonuniform_case(m, n, rates, time=None):
    return make_case(m, n, rates, initial=(NONUNIFORM_X, UNIFORM[1], UNIFORM[2]), D=NONUNIFORM_D, time=time)


def nonuniform_run(m, n, rates):
    key = (m, n, rates)
    if key not in NONUNIFORM_RUNS:
        t_end = 5.0 if rates == "mild" else 1.0
        NONUNIFORM_RUNS[key] = run(nonuniform_case(m, n, rates, {"t_end": t_end}))
    return NONUNIFORM_RUNS[key]


@pytest.mark.parametrize("rates", list(RATES))
@pytest.mark.parametrize(("m", "n"), STOICHIOMETRY, ids=["X+Y", "2X+Y"])
def test_conserved_totals_with_diffusion(m, n, rates):
    result, _ = nonuniform_run(m, n, rates)
    # the data really are non-uniform and diffusing at the end
    assert np.ptp(result.field("C")) > 1e-3
    assert_conserved(result, m, n)


@pytest.mark.parametrize(("m", "n"), STOICHIOMETRY, ids=["X+Y", "2X+Y"])
def test_stiff_with_diffusion_fixed_dt_stays_accurate(m, n):
    # The default scheme is documented as L-stable, so a fixed dt = 0.01 (100 steps to
    # t = 1) must give a bounded solution near the adaptive one (which is within 5e-4
    # of a rtol = 1e-6 reference). Expected error, computed separately in numpy on this
    # very semi-discrete system (same mesh, D = (1, 0.5, 0.1)): ROS2 with the exact
    # W = I - γhJ stays within 7.9e-3 (X+Y) / 1.9e-2 (2X+Y) of the adaptive run at t = 1
    # and never drops below -9.5e-3 (it is not positivity preserving for nonlinear
    # systems); implicit Euler (scheme "newton") at dt = 0.01 is within 2.1e-3.
    # Tolerances: 5e-2 at t = 1, totals conserved as always. The factored W of ngorgano's
    # ROS2 undershoots more than the exact W: its raw minimum before the positivity fix
    # is -7.3e-2 (X+Y) / -6.3e-2 (2X+Y) at dt = 0.01 (with the other factor order it blew
    # up); bound -1e-1. After the fix every output is non-negative.
    reference, _ = nonuniform_run(m, n, "stiff")
    case = nonuniform_case(m, n, "stiff", {"t_end": 1.0, "dt": 0.01, "adaptive": False})
    result, lowest = run(case)
    assert lowest >= -1e-1
    assert result.u.min() >= 0.0
    assert np.abs(result.u - reference.u).max() < 5e-2
    assert_conserved(result, m, n)
