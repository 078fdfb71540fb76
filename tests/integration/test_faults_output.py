"""Faults of the output paths and of the run directories that ``render`` and ``plot`` read.

Every output that cannot be written (a path under a regular file, in ``/proc``, in a folder
that a command does not make) is exit 4 with one line naming the file, and leaves no
temporary file; ``render`` refuses a plane outside the tissue, a frame that is missing or
broken, a malformed ``result.pvd``, an entry of it that leads outside the run directory, an
oversized picture and a non-finite time; ``plot`` refuses a malformed ``history.csv``. Each
is exit 2 with one line and no traceback. The tests run as root, where permissions stop
nothing, so the unwritable paths are ones that no user can write.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from clitools import error_line, ngorgano

import ngorgano as ng
from ngorgano.cli import main
from ngorgano.errors import CaseError
from ngorgano.io import read_frame

CASE = """
name = "tiny"
[geometry]
kind = "sphere"
maxh = 0.5
[species.u]
D = 0.1
initial = "1 + 0.5*x"
[time]
t_end = 0.2
[output]
every = 0.1
"""

SBML = """<?xml version="1.0" encoding="UTF-8"?>
<sbml xmlns="http://www.sbml.org/sbml/level3/version2/core" level="3" version="2">
  <model id="decay">
    <listOfCompartments>
      <compartment id="c" spatialDimensions="3" size="1" constant="true"/>
    </listOfCompartments>
    <listOfSpecies>
      <species id="A" compartment="c" initialConcentration="1" hasOnlySubstanceUnits="false"
               boundaryCondition="false" constant="false"/>
    </listOfSpecies>
    <listOfParameters><parameter id="k" value="0.5" constant="true"/></listOfParameters>
    <listOfReactions>
      <reaction id="r" reversible="false">
        <listOfReactants><speciesReference species="A" stoichiometry="1" constant="true"/></listOfReactants>
        <kineticLaw>
          <math xmlns="http://www.w3.org/1998/Math/MathML">
            <apply><times/><ci>k</ci><ci>A</ci><ci>c</ci></apply>
          </math>
        </kineticLaw>
      </reaction>
    </listOfReactions>
  </model>
</sbml>
"""


@pytest.fixture(autouse=True)
def _off_screen(monkeypatch):
    monkeypatch.setenv("PYVISTA_OFF_SCREEN", "true")


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A folder with the tiny case, an SBML model and a finished run of the case (3 frames)."""
    d = tmp_path_factory.mktemp("faults_output")
    (d / "case.toml").write_text(CASE)
    (d / "model.xml").write_text(SBML)
    ng.run(ng.load_case(d / "case.toml"), out=d / "run")
    return d


@pytest.fixture
def run(source: Path, tmp_path: Path) -> Path:
    """A copy of the run that a test may break."""
    return Path(
        shutil.copytree(source / "run", tmp_path / "run", ignore=shutil.ignore_patterns(".ngorgano.lock"))
    )


def fails(capsys, argv: list[str], code: int) -> str:
    """Run the command in-process; assert the exit code and one stderr line without a
    traceback; return that line."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    report = f"exit {rc}\n--- stdout\n{out}\n--- stderr\n{err}"
    assert rc == code, report
    assert "Traceback" not in err, report
    lines = err.splitlines()
    assert len(lines) == 1, f"stderr must be exactly one line\n{report}"
    return lines[0]


def temporaries(*folders: Path) -> list[Path]:
    """Files under ``folders`` that look like a write's temporary file."""
    return [p for d in folders if d.exists() for p in d.rglob("*") if ".tmp" in p.name]


# --------------------------------------------------------------- outputs that cannot be written


def command(name: str, source: Path, out: Path) -> list:
    suffix = {"render": ".png", "plot": ".png", "mesh": ".vtu", "turing": "", "import-sbml": ".toml"}[name]
    target = out.with_name(out.name + suffix)
    return {
        "render": ["render", source / "run", "--size", "64x48", "--out", target],
        "plot": ["plot", source / "run", "--size", "400x300", "--out", target],
        "mesh": ["mesh", source / "case.toml", "--out", target],
        "turing": ["turing", source / "case.toml", "--modes", "0", "--out", target],
        "import-sbml": ["import-sbml", source / "model.xml", "--out", target],
    }[name]


COMMANDS = ["render", "plot", "mesh", "turing", "import-sbml"]


@pytest.mark.parametrize("name", COMMANDS)
def test_an_output_under_a_regular_file_is_exit_4_naming_it(capsys, source, tmp_path, name) -> None:
    (tmp_path / "afile").write_text("a file, not a folder\n")
    argv = command(name, source, tmp_path / "afile" / "x")
    target = str(argv[-1])
    line = fails(capsys, argv, 4)
    assert line.startswith("failed: ") and target in line, line
    assert f"cannot write: '{tmp_path / 'afile'}' is not a directory" in line, line
    assert (tmp_path / "afile").read_text() == "a file, not a folder\n"
    assert temporaries(tmp_path, source) == []


@pytest.mark.parametrize("name", COMMANDS)
def test_an_output_in_proc_is_exit_4_naming_it(capsys, source, name) -> None:
    argv = command(name, source, Path("/proc/ngorgano-x"))
    line = fails(capsys, argv, 4)
    assert line.startswith("failed: ") and str(argv[-1]) in line and "cannot write" in line, line
    assert temporaries(source) == []


def test_import_sbml_into_a_missing_folder_is_exit_4_naming_it(capsys, source, tmp_path) -> None:
    """import-sbml makes no folders (the others do)."""
    out = tmp_path / "missing" / "case.toml"
    line = fails(capsys, ["import-sbml", source / "model.xml", "--out", out], 4)
    assert line == f"failed: --out {out}: cannot write: the folder '{out.parent}' does not exist"
    assert not out.parent.exists()


def test_import_sbml_onto_a_folder_is_exit_4(capsys, source, tmp_path) -> None:
    line = fails(capsys, ["import-sbml", source / "model.xml", "--out", tmp_path], 4)
    assert line.startswith(f"failed: --out {tmp_path}: cannot write"), line
    assert temporaries(tmp_path.parent) == []


@pytest.mark.parametrize("name", ["render", "plot", "mesh"])
def test_outputs_are_written_under_a_temporary_name_into_made_folders(capsys, source, tmp_path, name) -> None:
    argv = command(name, source, tmp_path / "new" / "folder" / "x")
    assert main([str(a) for a in argv]) == 0, capsys.readouterr().err
    out = Path(argv[-1])
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]  # nothing else left
    assert out.stat().st_size > 0


def test_a_gif_under_a_regular_file_is_exit_4(capsys, source, tmp_path) -> None:
    (tmp_path / "afile").write_text("")
    out = tmp_path / "afile" / "all.gif"
    line = fails(capsys, ["render", source / "run", "--all", "--size", "64x48", "--out", out], 4)
    assert line.startswith(f"failed: --out {out}: cannot write"), line


# ------------------------------------------------------------------------------- render's input


@pytest.mark.parametrize(
    ("option", "words"),
    [
        (["--slice", "x=10"], "--slice x=10: the plane misses the tissue at t = 0.2 (x from"),
        (["--slice", "z=-3"], "--slice z=-3: the plane misses the tissue"),
        (["--clip", "y=5"], "--clip y=5: the plane misses the tissue"),
    ],
)
def test_a_plane_outside_the_mesh_is_exit_2(capsys, source, tmp_path, option, words) -> None:
    out = tmp_path / "p.png"
    line = fails(capsys, ["render", source / "run", *option, "--out", out], 2)
    assert line.startswith(f"error: {words}"), line
    assert not out.exists() and temporaries(tmp_path) == []


def test_a_clip_that_keeps_everything_draws(capsys, source, tmp_path) -> None:
    out = tmp_path / "p.png"
    assert main(["render", str(source / "run"), "--clip", "x=-10", "--size", "64x48", "--out", str(out)]) == 0
    assert out.is_file()


def test_a_listed_frame_that_is_missing_is_exit_2(capsys, run, tmp_path) -> None:
    (run / "frames" / "frame_00001.vtu").unlink()
    line = fails(capsys, ["render", run, "--all", "--out", tmp_path / "a.gif"], 2)
    assert line == (
        f"error: {run / 'result.pvd'}: entry 2 (t = 0.1) lists 'frames/frame_00001.vtu', which is missing"
    )


def test_a_listed_frame_that_is_a_folder_is_exit_2(capsys, run, tmp_path) -> None:
    (run / "frames" / "frame_00002.vtu").unlink()
    (run / "frames" / "frame_00002.vtu").mkdir()
    line = fails(capsys, ["render", run, "--out", tmp_path / "a.png"], 2)
    assert line.endswith("lists 'frames/frame_00002.vtu', which is not a regular file"), line


@pytest.mark.parametrize(
    "content",
    [os.urandom(300), b"", b'<VTKFile type="UnstructuredGrid"><x', None],
    ids=["garbage", "empty", "truncated-xml", "truncated-frame"],
)
def test_a_broken_frame_is_exit_2_naming_it(capsys, run, tmp_path, content) -> None:
    frame = run / "frames" / "frame_00002.vtu"
    frame.write_bytes(frame.read_bytes()[:2000] if content is None else content)
    line = fails(capsys, ["render", run, "--out", tmp_path / "a.png"], 2)
    assert line.startswith(f"error: {frame}: not a"), line


PVD_HEAD = '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
PVD_TAIL = "  </Collection>\n</VTKFile>\n"


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (PVD_HEAD + '    <DataSet timestep="0.0" file="frames/frame_00000.vtu"/>\n  <Coll', "malformed XML"),
        ("\x00\x01binary\xff garbage", "malformed XML"),
        ("", "malformed XML"),
        ('<?xml version="1.0"?>\n<html><body/></html>\n', "not a ParaView collection"),
        (
            PVD_HEAD + '    <DataSet timestep="abc" file="frames/frame_00000.vtu"/>\n' + PVD_TAIL,
            "entry 1: expected a finite timestep, found 'abc'",
        ),
        (
            PVD_HEAD + '    <DataSet timestep="nan" file="frames/frame_00000.vtu"/>\n' + PVD_TAIL,
            "expected a finite timestep",
        ),
        (
            PVD_HEAD + '    <DataSet file="frames/frame_00000.vtu"/>\n' + PVD_TAIL,
            "expected a finite timestep, found none",
        ),
        (PVD_HEAD + '    <DataSet timestep="0.0"/>\n' + PVD_TAIL, "entry 1 (t = 0) names no file"),
        (PVD_HEAD + PVD_TAIL, "lists no frames"),
    ],
    ids=[
        "truncated",
        "binary",
        "empty",
        "other-xml",
        "timestep-text",
        "timestep-nan",
        "no-timestep",
        "no-file",
        "no-entries",
    ],
)
def test_a_malformed_result_pvd_is_exit_2_naming_it(capsys, run, tmp_path, text, words) -> None:
    (run / "result.pvd").write_text(text, encoding="utf-8", errors="surrogateescape")
    line = fails(capsys, ["render", run, "--out", tmp_path / "a.png"], 2)
    assert line.startswith(f"error: {run / 'result.pvd'}: "), line
    assert words in line, line
    assert len(line) < 200, line


def test_an_oversized_picture_is_exit_2_not_an_abort(source) -> None:
    """Before, the renderer ran out of memory and the process aborted (SIGABRT)."""
    proc = ngorgano("render", "run", "--size", "100000x100000", "--out", "big.png", cwd=source)
    line = error_line(proc, 2)
    assert line == "error: --size 100000x100000: at most 8192 pixels wide and high, e.g. 8192x8192"
    assert not (source / "big.png").exists()


@pytest.mark.parametrize("size", ["8193x16", "16x9000"])
def test_a_side_above_8192_pixels_is_exit_2(capsys, source, tmp_path, size) -> None:
    line = fails(capsys, ["render", source / "run", "--size", size, "--out", tmp_path / "a.png"], 2)
    assert line.startswith(f"error: --size {size}: at most 8192 pixels"), line


@pytest.mark.parametrize("time", ["nan", "inf"])
def test_a_non_finite_time_is_exit_2(capsys, source, tmp_path, time) -> None:
    """Before, --time nan drew the frame at t = 0."""
    out = tmp_path / "a.png"
    line = fails(capsys, ["render", source / "run", "--time", time, "--out", out], 2)
    assert line == f"error: --time {float(time)}: expected a finite model time"
    assert not out.exists()


# ----------------------------------------------------------------- pvd entries outside the run


def outside_frame(source: Path, tmp_path: Path) -> Path:
    """A valid frame outside the run directory, so that only the refusal stops the reading."""
    target = tmp_path / "outside" / "frame.vtu"
    target.parent.mkdir()
    shutil.copy(source / "run" / "frames" / "frame_00002.vtu", target)
    return target


def point_last_entry_at(run: Path, entry: str) -> None:
    pvd = run / "result.pvd"
    text = pvd.read_text()
    assert 'file="frames/frame_00002.vtu"' in text
    pvd.write_text(text.replace('file="frames/frame_00002.vtu"', f'file="{entry}"'))


@pytest.mark.parametrize(
    ("entry", "words"),
    [
        ("../outside/frame.vtu", "leads outside the run directory"),
        ("frames/../../outside/frame.vtu", "leads outside the run directory"),
        ("../../../../../../../../etc/passwd", "leads outside the run directory"),
        ("{absolute}", "is an absolute path"),
        ("/etc/passwd", "is an absolute path"),
    ],
    ids=["parent", "through-frames", "etc-passwd", "absolute", "absolute-etc"],
)
def test_a_pvd_entry_outside_the_run_is_refused(capsys, source, run, tmp_path, entry, words) -> None:
    target = outside_frame(source, tmp_path)
    entry = entry.format(absolute=target)
    point_last_entry_at(run, entry)
    line = fails(capsys, ["render", run, "--out", tmp_path / "a.png"], 2)
    assert line.startswith(f"error: {run / 'result.pvd'}: entry 3 (t = 0.2): {entry[:40]!r}"[:-1]), line
    assert words in line and len(line) < 300, line  # the entry quoted in short
    assert not (tmp_path / "a.png").exists()
    with pytest.raises(CaseError, match=words):
        read_frame(run)


def test_a_symlink_in_the_run_that_leads_outside_is_refused(capsys, source, run, tmp_path) -> None:
    target = outside_frame(source, tmp_path)
    link = run / "frames" / "frame_00002.vtu"
    link.unlink()
    link.symlink_to(target)
    line = fails(capsys, ["render", run, "--all", "--out", tmp_path / "a.gif"], 2)
    assert line == (
        f"error: {run / 'result.pvd'}: entry 3 (t = 0.2): 'frames/frame_00002.vtu' "
        f"leads outside the run directory '{run}'"
    )
    with pytest.raises(CaseError, match="leads outside the run directory"):
        read_frame(run, 2)


def test_a_symlinked_frames_folder_that_leads_outside_is_refused(capsys, source, run, tmp_path) -> None:
    elsewhere = tmp_path / "elsewhere"
    shutil.move(run / "frames", elsewhere)
    (run / "frames").symlink_to(elsewhere)
    line = fails(capsys, ["render", run, "--out", tmp_path / "a.png"], 2)
    assert "entry 1 (t = 0): 'frames/frame_00000.vtu' leads outside the run directory" in line, line


def test_a_symlink_that_stays_inside_the_run_is_read(capsys, run, tmp_path) -> None:
    link = run / "frames" / "link.vtu"
    link.symlink_to(run / "frames" / "frame_00002.vtu")
    point_last_entry_at(run, "frames/link.vtu")
    assert main(["render", str(run), "--size", "64x48", "--out", str(tmp_path / "a.png")]) == 0
    assert read_frame(run).n_points > 0


# -------------------------------------------------------------------------- plot's history.csv

HISTORY = "t,dt,n_vertices,n_elements,volume,area,min_quality,remeshes,mass_u\n"
ROW = "0.1,0.02,58,107,3.79,11.9,0.12,0,3.79\n"


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ("t,dt,n_vertices\n0,0,58\n", "no column volume, area, min_quality (found: 't,dt,n_vertices')"),
        (HISTORY + ROW + ROW.replace("0.1,", "abc,", 1), "line 3, column t: expected a number, found 'abc'"),
        (HISTORY + ROW.replace(",3.79\n", ",x" * 400 + "\n"), "line 2 has 408 values, expected 9"),
        (
            HISTORY + ROW.replace("11.9", "y" * 500),
            "line 2, column area: expected a number, found 'yyyyyyyyyyyyyyyyyyyyyyyy...'",
        ),
        (HISTORY + "0.1,0.02\n", "line 2 has 2 values, expected 9"),
        ("", "is empty"),
        (HISTORY, "has no rows"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\xfd", "not UTF-8 text"),
        (b"\x00\x00\x00\x00", "no column t, dt, volume, area, min_quality"),
    ],
    ids=[
        "missing-columns",
        "non-numeric",
        "long-row",
        "long-value",
        "short-row",
        "empty",
        "header-only",
        "binary",
        "nul",
    ],
)
def test_a_malformed_history_is_exit_2_naming_it(capsys, run, tmp_path, content, words) -> None:
    path = run / "history.csv"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    out = tmp_path / "h.png"
    line = fails(capsys, ["plot", run, "--out", out], 2)
    assert line.startswith(f"error: {path}: "), line
    assert words in line, line
    assert len(line) < 200, line  # a short excerpt at most
    assert not out.exists() and temporaries(tmp_path) == []
