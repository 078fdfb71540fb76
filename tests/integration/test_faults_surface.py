"""Fault corpus of the ``surface`` geometry kind and of folding growth: each probe is the bad
input, the exit code and the one line the user reads.

Surface files that are not regular files (a named pipe hung ``check``), parse errors that
quote only a short excerpt of the file, repair of pinched holes and of duplicate triangles,
and an inward fold of a growing surface, which is caught with its place instead of Netgen's
"boundary mesh is overlapping".
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from clitools import error_line, ngorgano

from ngorgano.cli import main

CASE = """\
name = "probe"
[geometry]
kind = "surface"
file = "{file}"
{extra}
[species.u]
D = 0.1
initial = "1"
[time]
t_end = 0.1
"""


def write_case(directory: Path, file: str, extra: str = "") -> Path:
    case = directory / "case.toml"
    case.write_text(CASE.format(file=file, extra=extra))
    return case


def check_error(capsys, case: Path, code: int = 2) -> str:
    """Run ``ngorgano check`` in-process; assert the exit code and one stderr line; return it."""
    assert main(["check", str(case)]) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------- what the file is


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes are POSIX")
def test_a_named_pipe_as_the_surface_file_is_refused_without_reading_it(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "s.stl")
    write_case(tmp_path, "s.stl")
    line = error_line(ngorgano("check", "case.toml", cwd=tmp_path), 2)  # it hung before
    assert line == (
        f"error: case.toml: geometry.file: {tmp_path / 's.stl'}: is a named pipe (FIFO), "
        "expected a surface file (a regular file)"
    )


def test_a_directory_as_the_surface_file_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "shape.stl").mkdir()
    case = write_case(tmp_path, "shape.stl")
    line = check_error(capsys, case)
    assert line == (
        f"error: {case}: geometry.file: {tmp_path / 'shape.stl'}: is a directory, "
        "expected a surface file (a regular file)"
    )


def test_a_device_as_the_surface_file_is_refused(tmp_path: Path, capsys) -> None:
    if not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero")
    case = write_case(tmp_path, "/dev/zero")  # endless zeros: a reader would never finish
    line = check_error(capsys, case)
    assert (
        line
        == f"error: {case}: geometry.file: /dev/zero: is a character device, expected a surface file (a regular file)"
    )


SECRET = "SECRET" * 2000  # one long line of content that must not be echoed


@pytest.mark.parametrize(
    ("name", "text", "said"),
    [
        ("vertex.obj", f"v 1 {SECRET}\n", "line 1: a vertex needs three numbers, got 'v 1 SECRET"),
        ("face.obj", f"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 {SECRET}\n", "line 4: a face needs vertex numbers"),
        ("header.ply", f"ply\nformat ascii 1.0\n{SECRET}\n", "cannot read as a surface: Expected"),
    ],
)
def test_a_failed_parse_quotes_only_a_short_excerpt(tmp_path: Path, capsys, name, text, said) -> None:
    (tmp_path / name).write_text(text)
    line = check_error(capsys, write_case(tmp_path, name))
    assert f"geometry.file: {tmp_path / name}: " in line and said in line
    assert line.count("SECRET") <= 10  # at most 60 characters of the file
    assert len(line) < len(str(tmp_path / name)) + 250
