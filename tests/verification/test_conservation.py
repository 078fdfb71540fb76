"""Exact discrete mass balance of pure diffusion with zero flux, for every scheme.

With the lumped mass M_L and the P1 stiffness K (symmetric, K·1 = 0), every scheme
updates each species by solves with M_L + cK and products with K, so Σ_v m_v u_v is
invariant up to round-off: 1ᵀ(M_L + cK) = 1ᵀM_L. A uniform field is a fixed point of
every scheme (K·1 = 0), again up to round-off.
"""

from __future__ import annotations

import numpy as np
import pytest

import ngorgano
from ngorgano import Case, Observer
from ngorgano.numerics.steppers import SCHEMES

POSITIVE = {"X": "1 + 0.5*sin(3*x + 1)*cos(2*y) + 0.3*cos(5*z)", "Y": "2 + cos(4*x)*sin(2*z + 0.3) + 0.5*y"}
SIGNED = {"X": "sin(3*x + 1)*cos(2*y) + 0.5*cos(5*z)", "Y": "cos(4*x)*sin(2*z + 0.3) - 0.1*y"}
TIMINGS = {
    "dt=0.01": {"t_end": 0.5, "dt": 0.01, "adaptive": False},
    "adaptive": {"t_end": 0.5, "dt": 1e-3},
}
# (scheme, linear solver): newton factorizes its own coupled matrix and ignores `linear`
COMBINATIONS = [(s, "direct") for s in SCHEMES] + [(s, "cg") for s in SCHEMES if s != "newton"]


class Initial(Observer):
    """The state at the first output time (t = 0)."""

    u: np.ndarray | None = None

    def frame(self, sim) -> None:
        if self.u is None:
            self.u = sim.u.copy()


def run(case):
    initial = Initial()
    result = ngorgano.run(case, observers=[initial])
    return result, initial.u


def make_case(initial, scheme, linear, timing, positive=True):
    return Case.from_dict(
        {
            "name": "pure_diffusion",
            "geometry": {"kind": "sphere", "radius": 1.0, "maxh": 0.3},
            "species": {"X": {"D": 1.0, "initial": initial["X"]}, "Y": {"D": 0.05, "initial": initial["Y"]}},
            "time": dict(TIMINGS[timing]),
            "output": {"every": 0.05},
            "solver": {"scheme": scheme, "linear": linear, "positive": positive},
        }
    )


def mass_deviation(result) -> dict[str, float]:
    h = result.history
    assert len(h["t"]) == 11
    return {s: float(np.abs(h[f"mass_{s}"] - h[f"mass_{s}"][0]).max() / abs(h[f"mass_{s}"][0])) for s in "XY"}


# Round-off: with a direct solver ~1e-16 per vertex operation; measured <= 1e-14 over 50
# steps (1.2e-13 for the signed Y, whose mass is 3% of ∫|Y|, with clipping disabled); 1e-12. CG stops at a relative residual of 1e-12 (ngorgano's setting), and the
# mass defect of one solve is bounded by that residual: 50 steps x 1e-12 -> 1e-10.
TOLERANCE = {"direct": 1e-12, "cg": 1e-10}


@pytest.mark.parametrize("timing", list(TIMINGS))
@pytest.mark.parametrize(("scheme", "linear"), COMBINATIONS)
def test_mass_is_conserved(scheme, linear, timing):
    result, initial = run(make_case(POSITIVE, scheme, linear, timing))
    for species, dev in mass_deviation(result).items():
        assert dev <= TOLERANCE[linear], f"{species}: relative mass change {dev:.2e}"
    # and the fields did diffuse (X with D = 1: the slowest mode decays like e^{-4.3t})
    assert np.ptp(result.field("X")) < 0.2 * np.ptp(initial[0])


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_mass_is_conserved_for_signed_data(scheme):
    # Diffusion is linear: nothing about conservation depends on the sign of the data.
    # (Y has a small negative mean, X a positive one.) Signed fields are not
    # concentrations, so the positivity clip is off, as the README tells users to do.
    result, initial = run(make_case(SIGNED, scheme, "direct", "dt=0.01", positive=False))
    assert (initial < 0).any(axis=1).all() and (initial > 0).any(axis=1).all()
    for species, dev in mass_deviation(result).items():
        assert dev <= TOLERANCE["direct"], f"{species}: relative mass change {dev:.2e}"


@pytest.mark.parametrize("timing", list(TIMINGS))
@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_uniform_field_stays_uniform(scheme, timing):
    # ROS2 and Newton only ever see F(1) ~ 1e-16 (measured deviation <= 2e-16); IMEX
    # re-solves the whole state with M_L + hDK, cond ~ 1 + hDρ(M⁻¹K) ≈ 5: measured 7e-14
    # after 50 steps. Tolerance 1e-12 (absolute, values 0.7).
    result = ngorgano.run(make_case({"X": 0.7, "Y": 0.7}, scheme, "direct", timing))
    assert np.abs(result.u - 0.7).max() <= 1e-12
    for dev in mass_deviation(result).values():
        assert dev <= 1e-12
