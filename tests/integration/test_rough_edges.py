"""The rough edges a new user hit: each as it was reported, and what the program does now."""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from clitools import ngorgano

from ngorgano import cli
from ngorgano.runs.observers import SETTLED_STEPS, Progress

SETS = ["--set", "geometry.maxh=0.3", "--set", "time.t_end=0.05", "--set", "output.every=0.01"]

NO_T_END = """\
[geometry]
kind = "sphere"
maxh = 0.5
[species.u]
D = 1.0
initial = "1"
[reactions]
u = "-u"
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("edges") / "run"
    assert cli.main(["run", "turing_sphere", "--out", str(out), "--quiet", *SETS]) == 0
    return out


def test_every_history_plot_is_titled_with_the_case_name(run: Path, tmp_path: Path, monkeypatch) -> None:
    from matplotlib.figure import Figure

    titles = []
    real = Figure.suptitle
    monkeypatch.setattr(Figure, "suptitle", lambda self, t, **kw: titles.append(t) or real(self, t, **kw))
    assert cli.main(["plot", str(run), "--out", str(tmp_path / "h.png")]) == 0
    assert titles == ["turing_sphere: history (6 output times, 0 remeshes)"]


def test_pictures_of_one_run_share_its_colour_range(run: Path, tmp_path: Path, capsys) -> None:
    import pyvista as pv

    values = [pv.read(f)["R"] for f in sorted((run / "frames").glob("*.vtu"))]
    lo, hi = min(v.min() for v in values), max(v.max() for v in values)
    assert values[0].max() - values[0].min() < 0.5 * (hi - lo)  # the first frame's own range is narrower
    lines = []
    for time in ("0", "0.05"):
        assert cli.main(["render", str(run), "--time", time, "--out", str(tmp_path / f"{time}.png")]) == 0
        lines.append(capsys.readouterr().out.strip())
    assert lines == [
        f"wrote {tmp_path / t}.png (R, t = {t}, colour range {lo:.4g} to {hi:.4g})" for t in ("0", "0.05")
    ]
    assert (
        cli.main(
            ["render", str(run), "--time", "0", "--range", "0.9", "1.1", "--out", str(tmp_path / "r.png")]
        )
        == 0
    )
    assert capsys.readouterr().out.strip().endswith("(R, t = 0, colour range 0.9 to 1.1)")
    assert cli.main(["render", str(run), "--range", "1", "1", "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err == "error: --range 1 1: expected two finite numbers LO < HI\n"


def test_the_time_label_is_not_clipped_at_the_left_edge(run: Path, tmp_path: Path) -> None:
    import imageio.v2 as imageio

    assert cli.main(["render", str(run), "--out", str(tmp_path / "p.png"), "--size", "640x480"]) == 0
    image = np.asarray(imageio.imread(tmp_path / "p.png"))[..., :3].astype(int)
    dark = image.sum(axis=2) < 200  # the black label on the white background
    corner = dark[:60, :200]
    assert corner.sum() > 50  # the label is there
    columns = np.flatnonzero(corner.any(axis=0))
    assert columns.min() >= 8  # and a margin from the edge keeps its first character whole


def test_a_successful_render_prints_nothing_of_vtk(run: Path, tmp_path: Path) -> None:
    env_display = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    assert "DISPLAY" not in env_display
    proc = ngorgano("render", str(run), "--out", str(tmp_path / "p.png"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # no 'bad X server connection' warning with colour codes
    assert proc.stdout.startswith("wrote ")


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("time.t_end=abc", "error: --set time.t_end=abc: time.t_end: expected a number, got str 'abc'"),
        ("species.R.D=-1", "error: --set species.R.D=-1: species.R.D: must be >= 0, got -1"),
    ],
)
def test_an_invalid_set_value_names_set(capsys, value: str, expected: str) -> None:
    assert cli.main(["check", "turing_sphere", "--set", value]) == 2
    assert capsys.readouterr().err.strip() == expected


def test_an_invalid_case_leaves_no_run_directory(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    args = [
        "run",
        "turing_sphere",
        "--out",
        str(out),
        "--quiet",
        *SETS,
        "--set",
        "species.R.region='nowhere'",
    ]
    assert cli.main(args) == 2
    assert "unknown region 'nowhere'" in capsys.readouterr().err
    assert not out.exists()  # not even the lock file


def test_turing_needs_no_t_end(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "decay.toml").write_text(NO_T_END)
    assert cli.main(["turing", "decay.toml", "--modes", "0"]) == 0
    assert "homogeneous steady state u = 0" in capsys.readouterr().out
    assert cli.main(["check", "decay.toml"]) == 0
    assert cli.main(["run", "decay.toml"]) == 2  # a run does need it
    assert "time.t_end: required" in capsys.readouterr().err


def test_turing_with_set_keeps_the_default_analysis(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "decay.toml").write_text(
        NO_T_END.replace('"-u"', '"-k*u"').replace("[geometry]", "[parameters]\nk = 1.0\n[geometry]")
    )
    assert cli.main(["turing", "decay.toml", "--modes", "0", "--json"]) == 0
    default = (tmp_path / "runs" / "decay" / "turing" / "turing.json").read_bytes()
    assert cli.main(["turing", "decay.toml", "--modes", "0", "--json", "--set", "parameters.k=2"]) == 0
    assert (tmp_path / "runs" / "decay" / "turing" / "turing.json").read_bytes() == default
    other = json.loads((tmp_path / "runs" / "decay" / "turing_parameters.k=2" / "turing.json").read_text())
    assert other["steady_states"][0]["eigenvalues"][0][0] == pytest.approx(-2.0)


def test_the_first_steps_of_a_healthy_run_name_no_limit() -> None:
    """The progress line's 'step limited by' waits until the step control has settled."""
    seen = []
    progress = Progress(seen.append)

    def sim(accepted: int):
        return SimpleNamespace(
            t=1e-4, dt=1e-6, case=SimpleNamespace(time=SimpleNamespace(t_end=1.0), output_every=0.05),
            stats=SimpleNamespace(wall_start=0.0, accepted=accepted, remeshes=0),
            mesh=SimpleNamespace(ne=10), diagnosis=SimpleNamespace(limiting=("u", "near (0, 0, 0)")),
        )  # fmt: skip

    assert progress._info(sim(1)).limiting is None
    assert progress._info(sim(SETTLED_STEPS)).limiting == "u near (0, 0, 0)"


SWEEP = """\
base = "turing_sphere"
[vary]
"parameters.d" = [5.0, 6.0]
"""
SWEEP_SETS = ["--set", "geometry.maxh=0.5", "--set", "time.t_end=0.01", "--set", "output.every=0.01"]


def test_a_sweep_without_dask_says_which_extra_to_install(tmp_path, monkeypatch, capsys) -> None:
    import sys

    class Missing:  # as if the sweep extra were not installed
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("dask", "distributed"):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name.split(".")[0])

    for name in [m for m in sys.modules if m.split(".")[0] in ("dask", "distributed")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [Missing(), *sys.meta_path])
    (tmp_path / "sweep.toml").write_text(SWEEP)
    args = ["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "out"), "--workers", "1"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [
        'error: sweep: needs Dask (dask is not installed): pip install "ngorgano[sweep]"'
    ], err


def test_the_sweep_progress_in_a_log_is_lines_without_carriage_returns(tmp_path) -> None:
    (tmp_path / "sweep.toml").write_text(SWEEP)
    proc = ngorgano("sweep", "sweep.toml", "--out", "out", "--workers", "1", *SWEEP_SETS, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[-1].startswith("  2 of 2 done (0 from before), 0 running, 0 failed, ")
    assert proc.stdout.startswith("sweep: 2 of 2 members completed; table in out/results.csv")


def test_run_quiet_keeps_the_summary_line(tmp_path, capsys) -> None:
    args = ["run", "turing_sphere", "--out", str(tmp_path / "run"), "--quiet", *SETS]
    assert cli.main(args) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("completed: turing_sphere to t = 0.05 in ")
    assert captured.err == ""
