"""The sweep's picture: one metric over one varied key (a line) or two (a coloured grid)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .spec import Plot


def _axis_values(rows: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in rows]


def plot_metric(rows: list[dict], spec: Plot, title: str, path: Path) -> Path:
    """Write ``path`` (PNG): ``spec.metric`` of the completed members over the varied key
    ``spec.x`` (and ``spec.y``); failed members are marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = spec.metric
    ok = [r for r in rows if r.get("status") == "completed"]
    bad = [r for r in rows if r.get("status") != "completed"]
    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    x_log = _logarithmic(rows, spec.x)
    if spec.y is None:
        order = sorted(ok, key=lambda r: float(r[spec.x]))
        ax.plot(_axis_values(order, spec.x), [float(r[metric]) for r in order], "o-", color="C0")
        for r in bad:
            ax.axvline(float(r[spec.x]), color="C3", lw=0.8, ls=":")
        ax.set_ylabel(metric)
    else:
        xs, ys = _axis_values(ok, spec.x), _axis_values(ok, spec.y)
        sc = ax.scatter(xs, ys, c=[float(r[metric]) for r in ok], s=140, marker="s", cmap="viridis")
        fig.colorbar(sc, ax=ax, label=metric)
        if bad:
            ax.scatter(
                _axis_values(bad, spec.x), _axis_values(bad, spec.y), marker="x", color="C3", label="failed"
            )
            ax.legend(loc="best")
        ax.set_ylabel(spec.y)
        if _logarithmic(rows, spec.y):
            ax.set_yscale("log")
    if x_log:
        ax.set_xscale("log")
    ax.set_xlabel(spec.x)
    ax.set_title(f"{metric}: {title}, {len(ok)} of {len(rows)} members")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _logarithmic(rows: list[dict], key: str) -> bool:
    """A key whose positive values span more than a factor of 20 is drawn on a log axis."""
    values = np.array([float(r[key]) for r in rows])
    return bool((values > 0).all() and values.max() / values.min() > 20)


def plot_sweep(directory: Path, path: Path | None = None, **choice: str | None) -> Path:
    """Draw a finished (or partial) sweep directory's table: the sweep file's ``[plot]``, with
    ``metric``, ``x``, ``y`` overriding it. Returns the PNG's path (default DIR/plot.png)."""
    import csv
    import json

    from ..errors import CaseError

    record = json.loads((directory / "sweep.json").read_text(encoding="utf-8"))["sweep"]
    with (directory / "results.csv").open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    given = record.get("plot") or {}
    spec = {k: choice.get(k) or given.get(k) for k in ("metric", "x", "y")}
    keys = list(record["vary"])
    if spec["x"] is None and len(keys) == 1:
        spec["x"] = keys[0]
    if spec["metric"] is None or spec["x"] is None:
        raise CaseError(
            f"{directory}: the sweep has no [plot]; give --metric and --x (varied: {', '.join(keys)})"
        )
    for axis in ("x", "y"):
        if spec[axis] is not None and spec[axis] not in keys:
            raise CaseError(f"--{axis}: {spec[axis]!r} is not a varied key (varied: {', '.join(keys)})")
    if rows and spec["metric"] not in rows[0]:
        raise CaseError(f"--metric: {spec['metric']!r} is not a column of results.csv ({', '.join(rows[0])})")
    return plot_metric(rows, Plot(**spec), record["base"], path or directory / "plot.png")
