"""`ngorgano turing CASE --at RUN:T`: the linear analysis about the state of a run's frame.

About a homogeneous steady state (a run that starts there stays there) the leading rates are
those of the plain analysis; on `lung_turing`, whose patterns form as the ligand builds up, the
difference between a noisy and the noise-free run near the onset lies in the span of the
growing modes that the analysis about the noise-free run's state finds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ngorgano.cli import main
from ngorgano.linearization import frame_simulation, turing
from ngorgano.spec.case import load_case

# the ligand-receptor kinetics at their steady state R = 1, L = 0.9, Turing-unstable at d = 20
CASE = """
name = "lr"
[parameters]
a = 0.1
b = 0.9
g = 1.0
d = 20.0
D_R = 0.01
[geometry]
kind = "box"
min = [0, 0, 0]
max = [1, 1, 0.3]
maxh = 0.15
[species.R]
D = "D_R"
initial = "a + b"
[species.L]
D = "d*D_R"
initial = "b/(a + b)^2"
[reactions]
R = "g*(a - R + R^2*L)"
L = "g*(b - R^2*L)"
[time]
t_end = 0.2
[output]
every = 0.1
"""


@pytest.fixture(scope="module")
def lr_run(tmp_path_factory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("turing_at")
    case = folder / "lr.toml"
    case.write_text(CASE)
    assert main(["run", str(case), "--out", str(folder / "run"), "--quiet"]) == 0
    return case, folder / "run"


def test_about_a_steady_state_the_rates_are_the_plain_analysis(lr_run, capsys) -> None:
    case, run = lr_run
    capsys.readouterr()
    assert main(["turing", str(case), "--at", f"{run}:0.13", "--json", "--modes", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["at"] == pytest.approx(0.1)  # the frame nearest 0.13
    assert report["frame"].endswith("frame_00001.vtu")
    plain = turing(case, n_modes=4)
    expected = [m.sigma.real for m in plain.modes]
    found = [m["sigma"] for m in report["modes"]]
    assert expected[0] > 0  # growing modes: the comparison is of something that matters
    assert found == pytest.approx(expected, rel=1e-6)
    assert all(m["omega"] == 0.0 for m in report["modes"])


def test_the_frame_mesh_is_the_runs_mesh(lr_run) -> None:
    """Vertex masses and every named boundary's lumped boundary mass as on the case's mesh."""
    from ngorgano.runs.simulation import Simulation

    case, run = lr_run
    loaded = load_case(case, timeless=True)
    sim, t, path = frame_simulation(loaded, run, 0.2)
    assert (t, path.name) == (0.2, "frame_00002.vtu")
    reference = Simulation(loaded)
    assert np.allclose(sim.disc.mass, reference.disc.mass, rtol=1e-12, atol=0)
    assert sorted(sim.mesh.GetBoundaries()) == sorted(reference.mesh.GetBoundaries())
    for name in dict.fromkeys(reference.mesh.GetBoundaries()):
        assert np.allclose(sim.disc.boundary_mass_of(name), reference.disc.boundary_mass_of(name), atol=1e-14)
    assert np.allclose(sim.u, [[1.0], [0.9]], rtol=1e-9)


def test_text_report_and_files(lr_run, tmp_path, capsys) -> None:
    case, run = lr_run
    capsys.readouterr()
    out = tmp_path / "at"
    assert main(["turing", str(case), "--at", f"{run}:0.2", "--modes", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"about the state of {run} at t = 0.2 (frame_00002.vtu)" in text
    assert "the 3 leading modes, 3 growing" in text
    assert "mode 1: sigma = 0.25" in text
    for name in ("modes.vtu", "modes.png", "turing.json"):
        assert (out / name).is_file()
    assert json.loads((out / "turing.json").read_text())["at"] == 0.2
    import pyvista as pv

    grid = pv.read(out / "modes.vtu")
    assert {"mode1_R", "mode3_L", "state_R", "state_L"} <= set(grid.point_data.keys())


@pytest.mark.parametrize(
    ("at", "words"),
    [
        ("{tmp}:1", "is not a run directory (no result.pvd)"),
        ("{tmp}/none:1", "is not a run directory (it does not exist)"),
        ("{run}:nan", "expected a finite time T, found nan"),
        ("{run}:inf", "expected a finite time T, found inf"),
        ("{run}:5", "t = 5 is outside the run's frames (t = 0 to 0.2)"),
        ("{run}:-1", "t = -1 is outside the run's frames (t = 0 to 0.2)"),
        ("{run}", "--at: expected RUN:T (a run directory and a model time), found"),
        ("{run}:soon", "--at: expected RUN:T"),
    ],
)
def test_errors(lr_run, tmp_path, capsys, at, words) -> None:
    case, run = lr_run
    capsys.readouterr()
    code = main(["turing", str(case), "--at", at.format(run=run, tmp=tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert words in err
    assert "Traceback" not in err


def test_a_case_that_is_not_the_runs(lr_run, capsys) -> None:
    case, run = lr_run
    capsys.readouterr()
    code = main(["turing", str(case), "--set", "parameters.d=30", "--at", f"{run}:0.1"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"the case differs from the run's ({run / 'run.json'}) at 'parameters.d'" in err
    assert "expected 20.0, found 30.0" in err
    # what does not enter the analysis may differ: the time stepping and the initial values
    same = ["--set", "time.t_end=7", "--set", "species.R.initial=2", "--modes", "1"]
    assert main(["turing", str(case), *same, "--at", f"{run}:0.1"]) == 0


# ---------------------------------------------------------------- lung_turing (issue 38, acceptance 6)

#: coarse enough for minutes: the lung bud at maxh 25 µm (1,693 vertices instead of the
#: preset's default), run to t = 52 only (the case's t_end is 100), frames every 4
COARSE = ["geometry.maxh=25", "time.t_end=52", "output.every=4"]
NOISE_FREE = ["species.R.initial=a + b", "species.L.initial=b/(a + b)^2"]


@pytest.mark.slow
def test_lung_turing_noise_grows_in_the_modes_about_the_runs_state(tmp_path, capsys) -> None:
    """The patterns of lung_turing form during a slow passage through the onset (about
    t = 50 at this mesh: no mode grows at t = 48, three at t = 50, eleven at t = 52). The
    difference between the noisy and the noise-free run at t = 52 keeps at least 90% of its
    mass-weighted L2 norm in the span of the growing modes about the noise-free run's state
    there (measured: 0.9999 with these settings; 0.956 at t = 52 and 0.948 at t = 50 from runs
    with frames every 2 to t = 60, whose steps differ)."""
    noisy, free = tmp_path / "noisy", tmp_path / "free"
    set_coarse = [a for key in COARSE for a in ("--set", key)]
    set_free = [a for key in NOISE_FREE for a in ("--set", key)]
    assert main(["run", "lung_turing", *set_coarse, "--out", str(noisy), "--quiet"]) == 0
    assert main(["run", "lung_turing", *set_coarse, *set_free, "--out", str(free), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "modes"
    args = ["turing", "lung_turing", *set_coarse, *set_free, "--at", f"{free}:52", "--modes", "16"]
    assert main([*args, "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["at"] == 52.0
    sigma = np.array([m["sigma"] for m in report["modes"]])
    growing = np.flatnonzero(sigma > 0)
    assert 0 < len(growing) < len(sigma)  # every growing mode is among those found
    import pyvista as pv

    modes = pv.read(out / "modes.vtu")
    species = report["species"]
    base_case = load_case("lung_turing", [*COARSE, *NOISE_FREE], timeless=True)
    base, _, _ = frame_simulation(base_case, free, 52.0)
    # the receptor's modes are defined in the epithelium only (NaN outside, as in the frames)
    outside = base.disc.inactive[species.index("R")]
    assert len(outside) and np.isnan(modes.point_data["mode1_R"][outside]).all()
    assert np.isfinite(np.delete(modes.point_data["mode1_R"], outside)).all()
    other, _, _ = frame_simulation(load_case("lung_turing", COARSE, timeless=True), noisy, 52.0)
    weight = np.sqrt(base.disc.species_mass).ravel()  # the runs' lumped vertex masses
    basis = np.array(
        [
            np.nan_to_num(np.concatenate([modes.point_data[f"mode{k + 1}_{name}"] for name in species]))
            * weight
            for k in growing
        ]
    ).T
    difference = (other.u - base.u).ravel() * weight
    q, _ = np.linalg.qr(basis)
    kept = float(np.linalg.norm(q.T @ difference) / np.linalg.norm(difference))
    assert kept >= 0.9, f"{kept:.3f} of the difference in the span of {len(growing)} growing modes"
