"""Fault corpus: run directories. A case's name never becomes a path, an earlier run is never
replaced without --overwrite, nothing is written through a symbolic link, the lock ends with
the process that took it, and every failure ends in one line, a final run.json and no
temporary files."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from clitools import error_line, ngorgano

from ngorgano import cli
from ngorgano.runs import ownership

CASE = ["geometry.maxh=0.3", "time.t_end=0.05", "output.every=0.01"]
SETS = [a for o in CASE for a in ("--set", o)]

DECAY = """\
name = "{name}"
[geometry]
kind = "sphere"
maxh = 0.6
[species.u]
D = 1.0
initial = "1 + 0.1*x"
[reactions]
u = "{reaction}"
[time]
t_end = 0.05
[output]
every = 0.025
"""


def snapshot(root: Path) -> dict[str, str]:
    """Every file under ``root`` (links as their targets' names) with its content's digest."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = "-> " + os.readlink(path)
        elif path.is_file():
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


def one_line(capsys, code: int, args: list[str]) -> str:
    assert cli.main(args) == code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


@pytest.fixture(scope="module")
def earlier(tmp_path_factory) -> Path:
    """A completed run's directory: frames, checkpoint, record."""
    run = tmp_path_factory.mktemp("earlier") / "run"
    assert cli.main(["run", "turing_sphere", "--out", str(run), "--quiet", *SETS]) == 0
    return run


@pytest.mark.parametrize("name", ["/abs/dir", "../../x", "a/b", "..", "tab\there", "x" * 101])
def test_a_case_name_is_never_a_path(tmp_path: Path, monkeypatch, capsys, name: str) -> None:
    work = tmp_path / "deep" / "work"
    work.mkdir(parents=True)
    (work / "case.toml").write_text(DECAY.format(name=name.replace("\t", "\\t"), reaction="-u"))
    monkeypatch.chdir(work)
    before = snapshot(tmp_path)
    line = one_line(capsys, 2, ["run", "case.toml", "--quiet"])
    assert line.startswith("error: case.toml: name: expected a plain name of at most 100 characters"), line
    assert snapshot(tmp_path) == before  # nothing written anywhere: not runs/, not where name points
    assert not Path("/abs").exists()


def test_an_earlier_run_is_refused_without_overwrite(earlier: Path, capsys) -> None:
    before = snapshot(earlier)
    line = one_line(capsys, 2, ["run", "turing_sphere", "--out", str(earlier), "--quiet", *SETS])
    assert line == (
        f"error: --out: '{earlier}' holds an earlier run; continue it with --resume, replace it with "
        "--overwrite, or give another --out"
    )
    assert snapshot(earlier) == before  # frames, checkpoint and record byte-identical


def test_overwrite_replaces_an_earlier_run(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert cli.main(["run", "turing_sphere", "--out", str(run), "--quiet", *SETS]) == 0
    (run / "frames" / "frame_00099.vtu").write_text("left by the earlier run")
    args = ["run", "turing_sphere", "--out", str(run), "--quiet", "--overwrite", *SETS]
    args[-1] = "output.every=0.025"  # fewer frames than before
    assert cli.main(args) == 0
    assert sorted(p.name for p in (run / "frames").iterdir()) == [f"frame_{k:05d}.vtu" for k in range(3)]
    assert json.loads((run / "run.json").read_text())["status"] == "completed"


def test_two_cases_with_one_name_do_not_share_a_directory(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    for k in (1, 2):
        (tmp_path / f"case{k}.toml").write_text(DECAY.format(name="same", reaction=f"-{k}*u"))
    assert cli.main(["run", "case1.toml", "--quiet"]) == 0
    before = snapshot(tmp_path / "runs" / "same")
    line = one_line(capsys, 2, ["run", "case2.toml", "--quiet"])
    assert "holds an earlier run" in line
    assert snapshot(tmp_path / "runs" / "same") == before


@pytest.mark.parametrize(
    "link", [".ngorgano.lock", "frames", "checkpoint", "run.json", "history.csv", "frames/frame_00000.vtu"]
)
@pytest.mark.parametrize("mode", ["fresh", "overwrite", "resume"])
def test_nothing_is_written_through_a_symbolic_link(
    earlier: Path, tmp_path: Path, capsys, link: str, mode: str
) -> None:
    run = tmp_path / "run"
    subprocess.run(["cp", "-a", str(earlier), str(run)], check=True)
    if mode == "fresh":
        for name in ownership.RUN_FILES:
            subprocess.run(["rm", "-rf", str(run / name)], check=True)
        (run / "frames").mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("a user's file\n")
    (outside / "frame_00000.vtu").write_text("not a frame\n")
    (outside / "state.npz").write_text("not a checkpoint\n")
    target = run / link
    if os.path.lexists(target):
        subprocess.run(["rm", "-rf", str(target)], check=True)
    is_dir = link in ("frames", "checkpoint")
    os.symlink(outside if is_dir else outside / "precious.txt", target)
    before, inside = snapshot(outside), snapshot(run)
    extra = {"fresh": [], "overwrite": ["--overwrite"], "resume": ["--resume"]}[mode]
    line = one_line(capsys, 2, ["run", "turing_sphere", "--out", str(run), "--quiet", *extra, *SETS])
    assert "symbolic link" in line and "--out" in line, line
    assert snapshot(outside) == before
    assert snapshot(run) == inside


def test_a_second_run_in_another_process_is_refused(earlier: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run), "0"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        line = error_line(ngorgano("run", "turing_sphere", "--out", str(run), *SETS, cwd=tmp_path), 2)
        assert line == (
            f"error: --out: the run directory '{run}' is in use by another run (process {holder.pid}); "
            "wait for it, or give another --out"
        )
    finally:
        holder.kill()
        holder.wait()


#: a process that takes a run directory's lock, optionally forks a child that outlives it
#: (the mesher of a remesh), says so and waits to be killed
HOLD = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from ngorgano.runs import ownership
    f = ownership.lock(Path(sys.argv[1]))
    if sys.argv[2] == "1":
        if os.fork() == 0:
            time.sleep(60)
            os._exit(0)
    print("locked", flush=True)
    time.sleep(60)
    """
)


def test_the_lock_ends_with_the_process_not_with_its_forked_child(tmp_path: Path) -> None:
    run = tmp_path / "run"
    parent = subprocess.Popen([sys.executable, "-c", HOLD, str(run), "1"], stdout=subprocess.PIPE, text=True)
    assert parent.stdout.readline().strip() == "locked"
    children = subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True, text=True).stdout.split()
    assert len(children) == 1
    os.kill(parent.pid, signal.SIGKILL)  # kill -9 during a remesh: the mesher child lives on
    parent.wait()
    try:
        assert os.kill(int(children[0]), 0) is None  # still alive
        lock = ownership.lock(run)  # and yet the directory is free at once
        lock.close()
    finally:
        os.kill(int(children[0]), signal.SIGKILL)


def test_a_reaction_that_turns_nan_is_exit_3_with_a_final_record(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "case.toml").write_text(DECAY.format(name="nan", reaction="sqrt(-u)"))
    line = one_line(capsys, 3, ["run", "case.toml", "--out", "run", "--quiet"])
    assert line.startswith("failed: t = 0: the rate of species 'u' is nan near ("), line
    assert "its reaction or boundary flux is undefined there" in line
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["status"] == "failed" and record["message"] == line.removeprefix("failed: ")
    assert not [p for p in (tmp_path / "run").rglob(".*") if p.name != ownership.LOCK]


def test_a_tolerance_below_rounding_is_refused_up_front(capsys) -> None:
    line = one_line(capsys, 2, ["check", "turing_sphere", "--set", "time.rtol=1e-30"])
    assert line == (
        "error: --set time.rtol=1e-30: time.rtol: must be >= 1e-10 (below it a step's error is rounding in "
        "double precision and the steps shrink without end), got 1e-30"
    )


def test_toml_nested_too_deeply_is_an_invalid_case(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "deep.toml").write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    line = one_line(capsys, 2, ["check", "deep.toml"])
    assert line == "error: deep.toml: invalid TOML: arrays or tables nested too deeply"


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_case_file_that_is_not_a_regular_file(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "case.toml"
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    what = "a named pipe (FIFO)" if kind == "fifo" else "a directory"
    line = error_line(ngorgano("check", "case.toml", cwd=tmp_path), 2)
    assert line == f"error: case.toml: expected a case file (.toml), got {what}"


def test_resume_with_a_damaged_checkpoint(earlier: Path, tmp_path: Path, capsys) -> None:
    import numpy as np

    for damage in ("array", "mesh missing", "mesh garbage"):
        run = tmp_path / damage.replace(" ", "_")
        subprocess.run(["cp", "-a", str(earlier), str(run)], check=True)
        ck = run / "checkpoint"
        if damage == "array":
            with np.load(ck / "state.npz") as data:
                arrays = {k: data[k] for k in data.files if k != "material"}
            np.savez(ck / "state.npz", **arrays)
            expected = "the checkpoint is incomplete: missing 'material'"
        else:
            mesh = next(ck.glob("mesh_*.vol"))
            mesh.unlink() if damage == "mesh missing" else mesh.write_text("garbage\n")
            expected = "expected the checkpoint's mesh file" if damage == "mesh missing" else "expected"
        before = snapshot(run)
        args = ["run", "turing_sphere", "--out", str(run), "--resume", "--quiet", *SETS]
        args += ["--set", "time.t_end=0.1"]
        line = one_line(capsys, 2, args)
        assert expected in line and "--resume" in line, line
        assert snapshot(run) == before


@pytest.mark.skipif(os.geteuid() != 0 or sys.platform != "linux", reason="mounting a small tmpfs needs root")
def test_a_full_disk_leaves_a_final_record_and_no_temporary_files(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True
    )
    assert mounted.returncode == 0, mounted.stderr
    try:
        start = time.monotonic()
        proc = ngorgano(
            "run", "turing_sphere", "--out", str(disk / "run"), "--set", "geometry.maxh=0.3",
            "--set", "time.t_end=0.2", "--set", "output.every=0.005", cwd=tmp_path,
        )  # fmt: skip
        line = error_line(proc, 4)
        assert time.monotonic() - start < 100
        assert line.startswith("failed: --out: cannot write ") and "No space left on device" in line, line
        record = json.loads((disk / "run" / "run.json").read_text())
        assert record["status"] == "failed" and record["message"] == line.removeprefix("failed: ")
        leftovers = [p.name for p in (disk / "run").rglob(".*") if p.name != ownership.LOCK]
        assert leftovers == []
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=True)
