"""Faults of `ngorgano turing`: only verified homogeneous steady states, rates near the
floating-point range without a raw warning, and a case without diffusion said plainly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ngorgano.cli import main

BOX = """
name = "{name}"
[geometry]
kind = "box"
min = [0, 0, 0]
max = [1, 1, 1]
maxh = 0.6
[species.u]
D = 1
initial = {initial}
[reactions]
u = "{rate}"
[time]
t_end = 1
"""


def turing(tmp_path: Path, capsys, *args: str) -> tuple[int, str, str]:
    """``ngorgano turing ARGS --out tmp_path/tu`` in-process: exit code, stdout, stderr."""
    code = main(["turing", *args, "--out", str(tmp_path / "tu"), "--modes", "2"])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, out, err


def one_species(tmp_path: Path, rate: str, initial: float = 0.1, name: str = "cubic") -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(BOX.format(name=name, rate=rate, initial=initial))
    return str(path)


def test_cubic_rate_has_the_one_degenerate_steady_state(tmp_path: Path, capsys) -> None:
    # u' = u³: the only steady state is u = 0, where J = 0 (the linearization cannot decide);
    # Newton approaches it linearly, and the iterates near 1e-4 were reported as 11 states
    case = one_species(tmp_path, "u^3")
    code, out, err = turing(tmp_path, capsys, case)
    assert (code, err) == (0, "")
    lines = out.splitlines()
    assert "tissue tissue: homogeneous steady state u = 0" in lines
    assert "homogeneous steady states" not in out  # no note of others
    verdict = next(line for line in lines if line.startswith("  without diffusion:"))
    assert "UNSTABLE" not in verdict and "marginal" in verdict and "degenerate" in verdict
    assert "unstable band k^2" not in out
    assert "  no unstable band: perturbations with k^2 > 0 decay; k = 0 is marginal" in lines
    assert "0 growing" in out
    code, out, err = turing(tmp_path, capsys, case, "--json")
    data = json.loads(out)
    assert (code, err) == (0, "")
    [state] = data["steady_states"]
    assert state["values"] == {"u": 0.0}
    assert (state["stability"], state["degenerate"], state["bands"]) == ("marginal", True, [])
    assert data["stable_without_diffusion"] is False and data["band"] is None


def test_triple_root_away_from_zero_is_one_state(tmp_path: Path, capsys) -> None:
    # (1 - u)³ written out: Newton's iterates stop at different places near u = 1, each
    # zero to rounding; they are one steady state
    case = one_species(tmp_path, "1 - 3*u + 3*u^2 - u^3", initial=0.5, name="triple")
    code, out, err = turing(tmp_path, capsys, case, "--json")
    assert (code, err) == (0, "")
    data = json.loads(out)
    [state] = data["steady_states"]
    assert state["values"]["u"] == pytest.approx(1.0, abs=1e-3)
    assert state["stability"] == "marginal" and state["bands"] == []
    assert not any("homogeneous steady states" in n for n in data["notes"])


def test_distinct_steady_states_are_all_kept(tmp_path: Path, capsys) -> None:
    # u(1 - u)(u - 0.5): three simple roots, the verification keeps each of them
    case = one_species(tmp_path, "u*(1 - u)*(u - 0.5)", initial=0.9, name="bistable")
    code, out, err = turing(tmp_path, capsys, case)
    assert (code, err) == (0, "")
    assert "tissue tissue: homogeneous steady state u = 1" in out.splitlines()
    assert "tissue tissue: 3 homogeneous steady states" in out
    assert "u = 0.5" in out and "u = 0;" not in out  # the others listed: 0.5 and 0
    assert "  without diffusion: stable (eigenvalues -0.5)" in out.splitlines()


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_rates_near_the_floating_point_range(tmp_path: Path, capsys) -> None:
    # γ = 1e300: J² overflows, J does not; the analysis scales by a power of two and finds
    # the steady state and band of every γ (k² = q γ / D_R, q in [0.0740, 0.6760])
    code, out, err = turing(
        tmp_path, capsys, "turing_sphere", "--set", "parameters.gamma=1e300", "--set", "geometry.maxh=0.5"
    )
    assert (code, err) == (0, "")
    lines = out.splitlines()
    assert "tissue tissue: homogeneous steady state R = 1, L = 0.9" in lines
    assert any(line.startswith("  without diffusion: stable") for line in lines)
    assert "  Turing: activator R, inhibitor L; critical ratio D_L/D_R = 8.56763 (this case: 20)" in lines
    band = next(line for line in lines if line.startswith("  unstable band k^2 in ["))
    lo, hi = (float(v) for v in band.split("[")[1].split("]")[0].split(", "))
    assert lo == pytest.approx(0.07396e300 / 0.15, rel=1e-3)
    assert hi == pytest.approx(0.67604e300 / 0.15, rel=1e-3)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_rates_beyond_the_floating_point_range(tmp_path: Path, capsys) -> None:
    # γ = 1e308: the rates' terms overflow; said in words, no raw warning
    code, out, err = turing(
        tmp_path, capsys, "turing_sphere", "--set", "parameters.gamma=1e308", "--set", "geometry.maxh=0.5"
    )
    assert (code, err) == (0, "")
    note = next(line for line in out.splitlines() if line.startswith("note: tissue tissue (R, L)"))
    assert "no homogeneous steady state of the kinetics was found" in note
    assert "overflow the floating-point range" in note
    assert "the modes on the mesh are not computed" in out


def test_case_without_diffusion(tmp_path: Path, capsys) -> None:
    # every D = 0 (D_L = d·D_R): σ(k²) = σ(0) everywhere; the ratio line printed "this case: inf"
    args = ("turing_sphere", "--set", "parameters.D_R=0", "--set", "geometry.maxh=0.5")
    code, out, err = turing(tmp_path, capsys, *args)
    assert (code, err) == (0, "")
    assert "inf" not in out
    lines = out.splitlines()
    assert (
        "  Turing: activator R, inhibitor L; critical ratio D_L/D_R = 8.56763 (this case: no diffusion)"
        in lines
    )
    assert any(
        line.startswith("  no diffusion:") and "without diffusion there is no Turing instability" in line
        for line in lines
    )
    code, out, err = turing(tmp_path, capsys, *args, "--json")
    assert (code, err) == (0, "")
    data = json.loads(out)
    assert data["diffusion"] is False and data["steady_states"][0]["diffusion"] is False
    assert data["band"] is None and data["fastest"] is None and data["steady_states"][0]["bands"] == []
    assert any("without diffusion there is no Turing instability" in n for n in data["notes"])
