"""``ngorgano branches``: tips, tree and branching events of synthetic trees of known
topology, written as fake run directories and read back end to end, and the ``tips`` column
of ``history.csv`` on a short growing run.

A tree is a union of capsules (radius 1) around segments: a trunk along z from below the cut
plane z = 0, and generations of children at +-40 degrees from their parent's direction. It is
filled by a voxel grid split into tetrahedra (epithelium inside, a layer of mesenchyme
around), the interface vertices projected onto the capsules.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from ngorgano.cli import main
from ngorgano.io import write_pvd, write_vtu
from ngorgano.shapes.branches import find_tips, moving_surface, tissue_surface

RADIUS = 1.0
HALF = 40.0  # half the angle between two children
KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _turn(d, axis, degrees) -> np.ndarray:
    """``d`` turned about ``axis`` (Rodrigues)."""
    d, a, phi = _unit(d), _unit(axis), np.radians(degrees)
    return d * np.cos(phi) + np.cross(a, d) * np.sin(phi) + a * (a @ d) * (1 - np.cos(phi))


def tree(lengths: list[float], mode: str = "planar", trunk: float = 5.0) -> list[tuple]:
    """Segments of a trunk and ``len(lengths)`` generations of splitting: each in the plane of
    the first (``planar``) or turned 90 degrees about the parent's direction (``orthogonal``)."""
    segments = [((0, 0, -1), (0, 0, trunk))]
    ends = [(np.array([0.0, 0.0, trunk]), np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))]
    for g, length in enumerate(lengths):
        new = []
        for p, d, n in ends:
            normal = n if mode == "planar" or g == 0 else _unit(np.cross(d, n))
            for sign in (1, -1):
                dc = _turn(d, normal, sign * HALF)
                q = p + length * dc
                segments.append((tuple(p), tuple(q)))
                new.append((q, dc, normal))
        ends = new
    return segments


def tube_mesh(segments, h: float = 0.3):
    """Points, tetrahedra and regions (0 epithelium, 1 mesenchyme) of a union of capsules."""
    seg = np.array(segments, float)
    a, b = seg[:, 0], seg[:, 1]
    ab = b - a

    def nearest(x):
        s = np.einsum("nkj,kj->nk", x[:, None, :] - a[None], ab) / np.einsum("kj,kj->k", ab, ab)
        q = a[None] + np.clip(s, 0, 1)[..., None] * ab[None]
        d = np.linalg.norm(x[:, None, :] - q, axis=2)
        k = np.argmin(d, axis=1)
        i = np.arange(len(x))
        return RADIUS - d[i, k], q[i, k]

    lo = seg.reshape(-1, 3).min(axis=0) - RADIUS - 2 * h
    hi = seg.reshape(-1, 3).max(axis=0) + RADIUS + 2 * h
    lo[2] = 0.0  # the cut plane
    n = np.ceil((hi - lo) / h).astype(int)
    grid = np.stack(np.meshgrid(*[lo[k] + h * np.arange(n[k] + 1) for k in range(3)], indexing="ij"), -1)
    x = grid.reshape(-1, 3)
    index = np.arange(len(x)).reshape(n + 1)
    cubes = np.stack(np.meshgrid(*[np.arange(n[k]) for k in range(3)], indexing="ij"), -1).reshape(-1, 3)
    cubes = cubes[nearest(lo + h * (cubes + 0.5))[0] > -2 * h]
    corners = np.stack(
        [
            index[cubes[:, 0] + i, cubes[:, 1] + j, cubes[:, 2] + k]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ],
        axis=1,
    )
    tets = corners[:, KUHN].reshape(-1, 4)
    region = (nearest(x[tets].mean(axis=1))[0] <= 0).astype(np.int32)
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    points = x[used].copy()
    tris, outside = tissue_surface(tets, region, 0)
    on = np.unique(tris[~outside])
    _, q = nearest(points[on])
    d = points[on] - q
    points[on] = q + RADIUS * d / np.linalg.norm(d, axis=1)[:, None]
    return points, tets, region


def tips_of(segments):
    points, tets, region = tube_mesh(segments)
    return find_tips(points, moving_surface(points, tets, region, 0))


def fake_run(directory, frames, growth=None):
    """A run directory with one frame per tree (``segments`` lists), at t = 0, 1, ..."""
    (directory / "frames").mkdir(parents=True)
    entries = []
    for k, segments in enumerate(frames):
        points, tets, region = tube_mesh(segments)
        name = f"frames/frame_{k:05d}.vtu"
        write_vtu(
            directory / name,
            points,
            tets,
            {},
            {"region": region, "quality": np.ones(len(tets))},
            {"region_names": ["epithelium", "mesenchyme"]},
        )
        entries.append((float(k), name))
    write_pvd(directory / "result.pvd", entries)
    if growth is None:
        growth = {"kind": "normal", "boundary": "epithelium_surface", "speed": "1", "fixed": ["stalk_cut"]}
    (directory / "run.json").write_text(json.dumps({"case": {"name": "synthetic", "growth": growth}}))
    return directory


def branches_json(run, capsys) -> dict:
    assert main(["branches", str(run), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def error(args, capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# ----------------------------------------------------------------------------- one frame


def test_a_single_tube_has_one_tip_at_its_end_and_its_radius():
    tips = tips_of([((0, 0, -1), (0, 0, 6))])
    assert tips.count == 1
    assert tips.radius == pytest.approx(RADIUS, rel=0.08)
    np.testing.assert_allclose(tips.positions[0], [0, 0, 6 + RADIUS], atol=0.35)
    # from the rim: 6 up the side and a quarter circle over the cap
    assert tips.lengths[0] == pytest.approx(6 + np.pi / 2 * RADIUS, rel=0.06)
    assert tips.diameters[0] == pytest.approx(2 * RADIUS, rel=0.1)


def test_a_y_has_two_tips_at_its_arms_ends_and_a_branch_point_between():
    tips = tips_of(tree([3.0]))
    assert tips.count == 2
    ends = [5 * np.array([0, 0, 1.0]) + (3 + RADIUS) * _turn([0, 0, 1], [0, 1, 0], s * HALF) for s in (1, -1)]
    found = sorted(tips.positions.tolist())
    for x, want in zip(found, sorted(e.tolist() for e in ends), strict=True):
        # on the arm's cap: the farthest point along the surface leans to the outer side
        assert np.linalg.norm(np.subtract(x, want)) < 0.75 * RADIUS
    # the crotch: on the axis, where both arms' surfaces meet, 1/sin(40°) above the junction
    crotch = 5 + RADIUS / np.sin(np.radians(HALF))
    np.testing.assert_allclose(tips.branch_points[0], [0, 0, crotch], atol=0.3)
    assert np.all(tips.lengths > 2.0) and np.all(tips.lengths < 3.5)


def test_a_low_bump_is_not_a_tip_but_a_bud_of_a_radius_is():
    stalk = ((0, 0, -1), (0, 0, 8))
    assert tips_of([stalk, ((0, 0, 3), (0.5, 0, 3.1))]).count == 1  # 0.5 above the side
    assert tips_of([stalk, ((0, 0, 3), (3.0, 0, 3.9))]).count == 2


# ----------------------------------------------------------------------------- runs


GROWING_Y = [[((0, 0, -1), (0, 0, 4))], [((0, 0, -1), (0, 0, 5))], tree([2.5]), tree([3.5])]


def test_branches_json_of_a_y(tmp_path, capsys):
    run = fake_run(tmp_path / "y", GROWING_Y)
    d = branches_json(run, capsys)
    assert d["tips"] == 2
    assert d["generations"] == 1
    assert [f["tips"] for f in d["frames"]] == [1, 1, 2, 2]
    assert [f["t"] for f in d["frames"]] == [0.0, 1.0, 2.0, 3.0]
    assert d["events"] == [
        {"t": 2.0, "kind": "bifurcation", "parent": 0, "children": [1, 2], "plane_angle": None, "mode": None}
    ]
    by_id = {b["id"]: b for b in d["branches"]}
    assert by_id[0]["end"] == 2.0 and by_id[0]["origin"] == "root"
    for c in (1, 2):
        assert by_id[c]["parent"] == 0 and by_id[c]["birth"] == 2.0 and by_id[c]["end"] is None
        assert 2.0 < by_id[c]["length"] < 4.0
        assert by_id[c]["diameter"] == pytest.approx(2 * RADIUS, rel=0.25)


@pytest.mark.parametrize(("mode", "low", "high"), [("planar", 0.0, 15.0), ("orthogonal", 75.0, 90.0)])
def test_successive_bifurcations_and_the_angle_between_their_planes(tmp_path, capsys, mode, low, high):
    frames = [*GROWING_Y, tree([3.5, 2.5], mode), tree([3.5, 3.5], mode)]
    d = branches_json(fake_run(tmp_path / mode, frames), capsys)
    assert d["tips"] == 4
    assert d["generations"] == 2
    assert [f["tips"] for f in d["frames"]] == [1, 1, 2, 2, 4, 4]
    first, *second = d["events"]
    assert first["kind"] == "bifurcation" and first["parent"] == 0 and first["plane_angle"] is None
    assert sorted(e["parent"] for e in second) == sorted(first["children"])
    for e in second:
        assert e["kind"] == "bifurcation" and e["t"] == 4.0 and len(e["children"]) == 2
        assert low <= e["plane_angle"] <= high
        assert e["mode"] == mode


def test_a_lateral_branch_sprouts_from_the_stalk(tmp_path, capsys):
    stalk = [((0, 0, -1), (0, 0, length)) for length in (7.0, 8.0, 8.5, 9.0)]
    bud = [None, None, ((0, 0, 3), (2.0, 0, 3.6)), ((0, 0, 3), (3.0, 0, 3.9))]
    frames = [[s] + ([b] if b else []) for s, b in zip(stalk, bud, strict=True)]
    d = branches_json(fake_run(tmp_path / "lateral", frames), capsys)
    assert [f["tips"] for f in d["frames"]] == [1, 1, 1, 2]
    assert d["events"] == [
        {"t": 3.0, "kind": "lateral", "parent": 0, "children": [1], "plane_angle": None, "mode": "domain"}
    ]
    assert d["generations"] == 0
    by_id = {b["id"]: b for b in d["branches"]}
    assert by_id[0]["end"] is None  # the stalk's tip goes on
    assert by_id[1]["tip"][0] > 3.0  # the bud points along +x


def test_the_text_report_and_the_tree_picture(tmp_path, capsys):
    run = fake_run(tmp_path / "y", GROWING_Y)
    out = tmp_path / "pictures" / "tree.png"
    assert main(["branches", str(run), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tips at t = 3: 2; generations of tip splitting: 1" in text
    assert "t = 2: bifurcation of branch 0 into 1, 2" in text
    assert f"wrote {out}" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "expected a .png file" in error(["branches", str(run), "--out", str(tmp_path / "t.gif")], capsys)


def test_branches_refuses_what_is_not_a_growing_run(tmp_path, capsys):
    line = error(["branches", str(tmp_path)], capsys)
    assert "not a run directory (no result.pvd)" in line and str(tmp_path) in line
    fixed = fake_run(tmp_path / "fixed", GROWING_Y[:1], growth={"kind": "velocity"})
    line = error(["branches", str(fixed)], capsys)
    assert "growth.kind is 'velocity'" in line and "growth.kind = 'normal'" in line
    empty = fake_run(tmp_path / "empty", GROWING_Y[:1])
    write_pvd(empty / "result.pvd", [])
    assert "lists no frames" in error(["branches", str(empty)], capsys)


# ----------------------------------------------------------------------------- history.csv


def test_history_has_the_tips_of_a_growing_run(tmp_path, capsys):
    from clitools import read_history

    out = tmp_path / "lung"
    args = ["run", "lung_growth", "--out", str(out), "--quiet"]
    sets = ["time.t_end=2", "output.every=1", "geometry.maxh=40"]
    assert main([*args, *[a for s in sets for a in ("--set", s)]]) == 0
    columns, h = read_history(out / "history.csv")
    assert columns.index("tips") == columns.index("remeshes") + 1
    assert h["tips"] == [1.0, 1.0, 1.0]  # the stalk and its tip
    capsys.readouterr()
    assert [f["tips"] for f in branches_json(out, capsys)["frames"]] == [1, 1, 1]
