"""A growth law that creases the surface onto itself: a ball whose surface moves fastest at
(1, 0, 0) buds a second ball, and its neck folds. The run stops with exit 3 and says where
the surface folds, instead of Netgen's "boundary mesh is overlapping" three times."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from clitools import error_line, ngorgano

FOLD = """\
name = "fold"
[geometry]
kind = "sphere"
radius = 1.0
maxh = 0.2
[species.u]
D = 0.1
initial = "1"
[growth]
kind = "normal"
boundary = "surface"
speed = "3*exp(-((X0-1)^2+Y0^2+Z0^2)/0.08)"
contact = 0                     # the fold check itself: contact would hold the neck apart
[time]
t_end = 1.0
[output]
every = 0.05
"""


@pytest.mark.slow
def test_a_folding_surface_is_reported_where_it_folds(tmp_path: Path) -> None:
    (tmp_path / "fold.toml").write_text(FOLD)
    line = error_line(ngorgano("run", "fold.toml", "--out", "run", "--quiet", cwd=tmp_path), 3)
    m = re.fullmatch(
        r"failed: t = ([0-9.]+): the surface folds onto itself near \(([-0-9.e]+), ([-0-9.e]+), ([-0-9.e]+)\): "
        r"(\d+) pairs of its triangles cross, so no mesh can fill it \(the growth creases the surface there; "
        r"the frames so far are kept\)",
        line,
    )
    assert m, line
    t, x, y, z = (float(g) for g in m.groups()[:4])
    assert 0.5 < t < 0.8
    # the neck: between the ball and the bud, about half a radius off the axis of growth
    assert 0.6 < x < 1.1 and 0.3 < math.hypot(y, z) < 0.8
    assert "overlapping" not in line
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["status"] == "failed" and record["message"] == line.removeprefix("failed: ")
    frames = sorted((tmp_path / "run" / "frames").glob("frame_*.vtu"))
    assert len(frames) == math.floor(t / 0.05) + 1  # every frame before the fold is kept
    assert (tmp_path / "run" / "result.pvd").read_text().count("<DataSet") == len(frames)
