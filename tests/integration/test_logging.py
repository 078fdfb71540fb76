"""The package's log: what a library user may want to see, and what the command shows of it.

The library logs under ``ngorgano.*`` and never configures a handler; ``ngorgano`` shows
warnings and above on stderr (``warning: ...``), ``--verbose`` INFO, ``-vv`` DEBUG, and a
failing command still prints exactly one line.
"""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

import meshio
import numpy as np
import pyvista as pv

import ngorgano
import ngorgano.cli
from ngorgano import Simulation
from ngorgano.cli import main
from ngorgano.shapes.surfaces import load_surface
from ngorgano.spec.case import Case

PACKAGE = Path(ngorgano.__file__).resolve().parent

#: a coarse sphere growing outwards; max_stretch = 1.005 makes the first accepted step (the
#: radius grows by 1%) trigger a remesh
GROWING = {
    "name": "growing",
    "geometry": {"kind": "sphere", "radius": 1.0, "maxh": 0.5},
    "species": {"A": {"D": 0.01, "initial": "1 + x"}},
    "growth": {"kind": "normal", "boundary": "surface", "speed": "1"},
    "remesh": {"min_quality": 0.1, "max_stretch": 1.005},
    "time": {"t_end": 0.01, "dt": 0.01, "adaptive": False},
    "output": {"every": 0.02},
}

FIXED = """\
name = "fixed"
[geometry]
kind = "sphere"
maxh = 0.6
[species.A]
D = 0.1
initial = "1 + x"
[time]
t_end = 0.01
dt = 0.005
[output]
every = 0.01
"""


def _records(caplog, name: str, level: int) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == name and r.levelno == level]


def _sphere_stl(path: Path, duplicate: int = 0, hole: int = 0) -> Path:
    """A closed UV sphere, with its first ``duplicate`` triangles written twice and its
    first ``hole`` triangles left out."""
    s = pv.Sphere(radius=1.0, theta_resolution=12, phi_resolution=12).triangulate()
    tris = s.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    tris = np.concatenate([tris[hole:], tris[hole : hole + duplicate]])
    meshio.write(path, meshio.Mesh(np.asarray(s.points, np.float64), [("triangle", tris)]), binary=True)
    return path


# ----------------------------------------------------------------------------- the library


def test_a_remesh_logs_its_trigger_quality_and_sizes_at_info(caplog):
    caplog.set_level(logging.INFO, logger="ngorgano")
    sim = Simulation(Case.from_dict(GROWING))
    sim.run()
    assert sim.stats.remeshes == 1
    (event,) = sim.remesh_events
    infos = _records(caplog, "ngorgano.moving.remesh", logging.INFO)
    assert len(infos) == sim.stats.remeshes
    text = infos[0].getMessage()
    assert text.startswith(
        "t = 0.01: remeshed (a boundary's edges stretched 1.01 times, beyond remesh.max_stretch = 1.005): "
    )
    assert f"worst quality {event.quality_before:.3g} -> {event.quality_after:.3g}" in text
    assert f"{event.elements_before} -> {event.elements_after} elements" in text
    assert f"{event.vertices_before} -> {event.vertices_after} vertices" in text
    assert not _records(caplog, "ngorgano.moving.remesh", logging.WARNING)  # no retry


def test_a_meshing_retry_logs_a_warning(caplog, monkeypatch):
    import ngorgano.moving.remesh as rm

    real, calls = rm.volume_mesh, []

    def flaky(mesh, surface, maxh):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("Netgen: Meshing failed")
        return real(mesh, surface, maxh)

    monkeypatch.setattr(rm, "volume_mesh", flaky)
    caplog.set_level(logging.INFO, logger="ngorgano")
    sim = Simulation(Case.from_dict(GROWING))
    sim.run()
    (warning,) = _records(caplog, "ngorgano.moving.remesh", logging.WARNING)
    assert warning.getMessage().startswith(
        "t = 0.01: meshing retried (volume meshing failed (Netgen: Meshing failed); retrying with 0.7 x "
        "the size near the worst elements); kept a mesh of worst quality"
    )


def test_a_surface_repair_logs_a_warning_naming_what_changed(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="ngorgano")
    path = _sphere_stl(tmp_path / "doubled.stl", duplicate=3)
    s = load_surface(path, repair=True)
    assert s.repairs == ("removed 3 duplicate triangles",)
    (warning,) = _records(caplog, "ngorgano.shapes.surfaces", logging.WARNING)
    assert (
        warning.getMessage() == f"{path}: geometry.repair changed the surface: removed 3 duplicate triangles"
    )
    caplog.clear()
    clean = _sphere_stl(tmp_path / "clean.stl")
    load_surface(clean, repair=True)
    assert not _records(caplog, "ngorgano.shapes.surfaces", logging.WARNING)
    (info,) = _records(caplog, "ngorgano.shapes.surfaces", logging.INFO)
    assert info.getMessage() == f"{clean}: geometry.repair found nothing to change"


def test_a_clip_beyond_the_tolerance_warns_once_per_species(caplog):
    """``1 + 2x`` is negative for x < -1/2: the first step clips it by far more than atol."""
    caplog.set_level(logging.DEBUG, logger="ngorgano")
    case = Case.from_dict(
        {
            "name": "clipped",
            "geometry": {"kind": "sphere", "maxh": 0.6},
            "species": {"A": {"D": 0.001, "initial": "1 + 2*x"}},
            "time": {"t_end": 0.03, "dt": 0.01, "adaptive": False},
            "output": {"every": 0.03},
        }
    )
    sim = Simulation(case)
    sim.run()
    assert sim.stats.clips >= 2 and sim.stats.clipped > 0.1
    (warning,) = _records(caplog, "ngorgano.runs.simulation", logging.WARNING)
    assert re.match(
        r"t = 0\.01: species A went negative \(down to -0\.\d+, beyond its atol [0-9.e-]+\) and was clipped "
        r"to 0, its mass kept",
        warning.getMessage(),
    ), warning.getMessage()
    debug = [r.getMessage() for r in _records(caplog, "ngorgano.runs.simulation", logging.DEBUG)]
    assert len(debug) == sim.stats.clips - 1 and all(" clipped A from -" in m for m in debug)


def test_the_package_adds_only_a_null_handler():
    handlers = logging.getLogger("ngorgano").handlers
    assert [type(h) for h in handlers] == [logging.NullHandler]


# ----------------------------------------------------------------------------- the command


def test_verbose_shows_info_lines_and_a_quiet_success_prints_nothing_on_stderr(tmp_path, capsys):
    case = tmp_path / "fixed.toml"
    case.write_text(FIXED, encoding="utf-8")
    assert main(["run", str(case), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["run", str(case), "--out", str(tmp_path / "b")]) == 0
    plain = capsys.readouterr()
    assert plain.err == ""
    assert plain.out.startswith("completed: fixed to t = 0.01 in 2 steps")
    assert main(["run", str(case), "--out", str(tmp_path / "c"), "--verbose"]) == 0
    verbose = capsys.readouterr()
    lines = verbose.err.splitlines()
    assert lines and all(line.startswith("info: ") for line in lines), verbose.err
    assert any(line.startswith("info: mesh cache hit: ") for line in lines), verbose.err
    assert verbose.out.split(", wall")[0] == plain.out.split(", wall")[0]
    assert main(["run", str(case), "--out", str(tmp_path / "d"), "-vv"]) == 0
    err = capsys.readouterr().err
    assert "debug: t = 0.01: checkpoint written to " in err
    # main takes its handler away again: a library call after it logs nothing on stderr
    logger = logging.getLogger("ngorgano")
    assert [type(h) for h in logger.handlers] == [logging.NullHandler] and logger.propagate


def test_every_command_takes_verbose_and_counts_it():
    parser = ngorgano.cli._parser()
    (subs,) = [a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(subs) == len(ngorgano.cli.COMMANDS)
    for name, sub in subs.items():
        flags = {f for a in sub._actions if a.dest == "verbose" for f in a.option_strings}
        assert flags == {"-v", "--verbose"}, name
    assert parser.parse_args(["list"]).verbose == 0
    assert parser.parse_args(["run", "case.toml", "-v", "--verbose"]).verbose == 2
    assert parser.parse_args(["check", "case.toml", "-vv"]).verbose == 2


def test_a_failed_remesh_prints_one_line_without_the_retries_as_warnings(tmp_path, capsys, monkeypatch):
    import ngorgano.moving.remesh as rm

    def failing(mesh, surface, maxh):
        raise RuntimeError("Netgen: Meshing failed")

    monkeypatch.setattr(rm, "volume_mesh", failing)
    case = tmp_path / "growing.toml"
    case.write_text(
        """\
name = "growing"
[geometry]
kind = "sphere"
maxh = 0.5
[species.A]
D = 0.01
initial = "1 + x"
[growth]
kind = "normal"
boundary = "surface"
speed = "1"
[remesh]
max_stretch = 1.005
[time]
t_end = 0.01
dt = 0.01
adaptive = false
""",
        encoding="utf-8",
    )
    assert main(["run", str(case), "--out", str(tmp_path / "run"), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1, err
    assert re.match(
        r"failed: t = [0-9.e-]+: remeshing failed after 3 attempts: volume meshing failed", err
    ), err


def test_a_repair_that_leaves_a_hole_prints_one_line(tmp_path, capsys):
    """The error says what repair changed; no warning repeats it."""
    _sphere_stl(tmp_path / "open.stl", duplicate=2, hole=30)
    case = tmp_path / "open.toml"
    case.write_text(
        '[geometry]\nkind = "surface"\nfile = "open.stl"\nrepair = true\n[species.A]\nD = 1\ninitial = "1"\n'
        "[time]\nt_end = 0.01\n",
        encoding="utf-8",
    )
    assert main(["check", str(case), "--verbose"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "left after geometry.repair (removed 2 duplicate triangles;" in err


def test_a_bad_set_value_prints_one_line_with_verbose(tmp_path, capsys):
    assert main(["check", "turing_sphere", "--set", "time.dt=-1", "-v"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("error: --set"), err


# ----------------------------------------------------------------------------- the docstrings


def test_no_docstring_or_comment_cites_a_document_outside_the_repository():
    """No "SPEC", "§" or "issue <number>" in the package's sources and built-in cases."""
    pattern = re.compile(r"\bSPEC\b|§|\b[Ii]ssues? #?\d+")
    found = []
    for path in sorted([*PACKAGE.rglob("*.py"), *PACKAGE.rglob("*.toml")]):
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if pattern.search(line):
                found.append(f"{path.relative_to(PACKAGE)}:{number}: {line.strip()}")
    assert found == []
