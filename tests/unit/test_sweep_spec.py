"""The sweep file, its members and its metrics (no cluster needed)."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from ngorgano.errors import CaseError
from ngorgano.sweeps.metrics import State, evaluate, parse_metric, spot_count
from ngorgano.sweeps.spec import load_sweep

HEAD = """\
base = "turing_sphere"
[set]
geometry = {kind = "box", max = [1, 1, 1], maxh = 0.5}
"time.t_end" = 0.01
"""


def write(tmp_path, body: str):
    """A sweep file: the body's top-level keys (before its first table) go above HEAD's [set]."""
    body = textwrap.dedent(body)
    cut = body.find("[")
    top, tables = (body, "") if cut < 0 else (body[:cut], body[cut:])
    path = tmp_path / "sweep.toml"
    path.write_text(top + HEAD + tables, encoding="utf-8")
    return path


def test_a_grid_varies_the_first_key_slowest_and_names_its_members(tmp_path):
    sw = load_sweep(write(tmp_path, '[vary]\n"parameters.d" = [5, 10, 20]\n"parameters.gamma" = [50, 100]\n'))
    assert [m.values for m in sw.members] == [
        {"parameters.d": d, "parameters.gamma": g} for d in (5, 10, 20) for g in (50, 100)
    ]
    assert [m.name for m in sw.members][:2] == ["0000-d=5,gamma=50", "0001-d=5,gamma=100"]
    assert sw.members[3].overrides[-2:] == ("parameters.d=10", "parameters.gamma=100")
    assert [c.parameters["d"] for c in sw.cases] == [5, 5, 10, 10, 20, 20]
    assert sw.cases[0].geometry.kind == "box"  # the [set] table replaced the base's geometry


def test_ranges_zip_and_a_latin_hypercube(tmp_path):
    sw = load_sweep(
        write(tmp_path, '[vary]\n"parameters.d" = {start = 1, stop = 100, num = 3, scale = "log"}\n')
    )
    assert [m.values["parameters.d"] for m in sw.members] == pytest.approx([1, 10, 100])
    sw = load_sweep(
        write(tmp_path, 'mode = "zip"\n[vary]\n"parameters.d" = [5, 9]\n"parameters.a" = [0.1, 0.2]\n')
    )
    assert [tuple(m.values.values()) for m in sw.members] == [(5, 0.1), (9, 0.2)]
    body = 'mode = "sample"\nsamples = 8\nseed = 4\n[vary]\n"parameters.d" = {start = 5, stop = 21}\n'
    sw = load_sweep(write(tmp_path, body))
    d = np.sort([m.values["parameters.d"] for m in sw.members])
    # one point in each eighth of [5, 21]
    np.testing.assert_array_equal(np.floor((d - 5) / 2), np.arange(8))
    again = load_sweep(write(tmp_path, body))
    assert [m.values for m in again.members] == [m.values for m in sw.members]


@pytest.mark.parametrize(
    "body, message",
    [
        (
            '[vary]\n"parameters.dd" = [1, 2]\n',
            "vary.parameters.dd: the base case has no 'parameters.dd'; did you mean 'd'?",
        ),
        ('[vary]\n"parameters.d" = []\n', "vary.parameters.d: empty list of values"),
        (
            'mode = "zip"\n[vary]\n"parameters.d" = [1, 2]\n"parameters.a" = [1]\n',
            "vary: mode = 'zip' needs lists of one length, got parameters.d has 2, parameters.a has 1",
        ),
        (
            '[vary]\n"parameters.d" = [10]\n[metrics]\nspread = "std(Q)/mean(R)"\n',
            "metrics.spread: unknown name 'Q'",
        ),
        (
            '[vary]\n"parameters.d" = [10]\n[metrics]\npeak = "R + 1"\n',
            "metrics.peak: 'R + 1' reduces nothing",
        ),
        ('[vary]\n"parameters.d" = [-1]\n', "member 0000-d=-1 (turing_sphere.toml): "),
        (
            'mode = "grd"\n[vary]\n"parameters.d" = [1]\n',
            "mode: expected one of grid, zip, sample, got 'grd'",
        ),
        (
            '[vary]\n"parameters.d" = [1]\n[metrics]\nmass_R = "max(R)"\n',
            "metrics.mass_R: the name of a built-in column",
        ),
    ],
)
def test_bad_sweep_files_say_what_is_wrong_in_one_line(tmp_path, body, message):
    path = write(tmp_path, body)
    with pytest.raises(CaseError) as info:
        load_sweep(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ")
    assert message in text
    assert "\n" not in text


def _state():
    """Four vertices: masses 1, 1, 2, 0 (the last in no tissue of 'a'), two tissues."""
    mass = np.array([1.0, 1.0, 2.0, 4.0])
    values = {"R": np.array([1.0, 3.0, 2.0, 0.0]), "x": np.array([0.0, 1.0, 2.0, 3.0])}
    return State(
        values,
        mass,
        {"a": np.array([1.0, 1.0, 0.0, 0.0]), "b": np.array([0.0, 0.0, 2.0, 4.0])},
        {"k": 2.0},
        np.zeros((0, 3), np.int64),
        np.zeros(0, np.int64),
        (),
    )


@pytest.mark.parametrize(
    "text, value",
    [
        ("integral(R)", 1 + 3 + 4 + 0),
        ("mean(R)", 8 / 8),
        ("std(R)/mean(R)", math.sqrt((0 + 4 + 2 * 1 + 4 * 1) / 8)),
        ("max(R) - min(R)", 3.0),
        ("mean(x, where=R>1.5)", (1 * 1 + 2 * 2) / 3),
        ("integral(R, region='a')", 4.0),
        ("k*max(R^2, region='b')", 8.0),
        ("mean(R, where=R>=3)", 3.0),
        ("mean(R, where=R>5)", math.nan),
    ],
)
def test_metrics_reduce_with_the_lumped_masses(text, value):
    metric = parse_metric(text, where="metrics.m", species=("R",), parameters=("k",))
    got = evaluate(metric, _state())
    assert got == pytest.approx(value, rel=1e-14, nan_ok=True)


def test_spots_are_connected_patches_above_the_threshold():
    # a strip of 8 vertices in two rows, triangles between them; high at columns 0-1 and 3
    top, bottom = np.arange(4), np.arange(4, 8)
    tris = np.array(
        [[top[i], bottom[i], top[i + 1]] for i in range(3)]
        + [[bottom[i], bottom[i + 1], top[i + 1]] for i in range(3)]
    )
    u = np.array([1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0])
    state = State({"R": u}, np.ones(8), {}, {}, tris, np.zeros(len(tris), np.int64), ("surface",))
    assert spot_count(state, "R") == 2
    assert spot_count(state, "R", "surface", threshold=2.0) == 0
    with pytest.raises(CaseError, match=r"spots.boundary: unknown boundary 'top' \(boundaries: surface\)"):
        spot_count(state, "R", "top")


def test_metrics_may_reduce_derived_fields(tmp_path):
    import ngorgano
    from ngorgano.sweeps.metrics import State, evaluate

    body = '[vary]\n"parameters.d" = [5]\n[metrics]\nmean_signal = "mean(signal)"\n'
    path = write(tmp_path, body)
    path.write_text(path.read_text().replace("[set]\n", '[set]\n"fields.signal" = "R^2*L"\n'))
    sw = load_sweep(path)
    assert "signal" in sw.cases[0].derived
    sim = ngorgano.Simulation(sw.cases[0])
    state = State.of(sim)
    u = dict(zip(sim.names, sim.u, strict=True))
    signal = u["R"] ** 2 * u["L"]
    np.testing.assert_array_equal(state.values["signal"], signal)
    assert evaluate(sw.metrics["mean_signal"], state) == pytest.approx(
        (signal @ sim.disc.mass) / sim.disc.mass.sum()
    )
