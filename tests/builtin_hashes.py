"""Bit-identity of the built-in cases: SHA-256 of every frame's arrays and of history.csv.

Record before a refactor that must not change numbers, compare after::

    python tests/builtin_hashes.py record tests/builtin_hashes.json   # ~10 min on 2 cores
    python tests/builtin_hashes.py compare tests/builtin_hashes.json

The hashes depend on the versions of NGSolve, Netgen and numpy (the file records them);
compare on the machine and environment that recorded them. The mesh cache is off, so every
case meshes. ``limb_network`` (15 species, ~15 min) is left out; its slow test checks it.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ["NGORGANO_MESH_CACHE"] = "off"

import numpy as np  # noqa: E402
import pyvista as pv  # noqa: E402

import ngorgano  # noqa: E402
from ngorgano.runs.observers import package_versions  # noqa: E402


def digest(run: Path) -> dict:
    out = {"history.csv": hashlib.sha256((run / "history.csv").read_bytes()).hexdigest()}
    for f in sorted((run / "frames").glob("frame_*.vtu")):
        grid = pv.read(f)
        h = hashlib.sha256(np.ascontiguousarray(grid.points).tobytes())
        h.update(np.ascontiguousarray(grid.cells).tobytes())
        for name in sorted(grid.point_data):
            h.update(name.encode() + np.ascontiguousarray(grid.point_data[name]).tobytes())
        for name in sorted(grid.cell_data):
            h.update(name.encode() + np.ascontiguousarray(grid.cell_data[name]).tobytes())
        out[f.name] = h.hexdigest()
    return out


#: built-in cases too long to run for every comparison
LONG = {"limb_network"}


def record_all() -> dict:
    cases = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in sorted(set(ngorgano.builtin_cases()) - LONG):
            print(f"running {name} ...", flush=True)
            ngorgano.run(name, Path(tmp) / name)
            cases[name] = digest(Path(tmp) / name)
    return {"versions": package_versions(), "cases": cases}


def main() -> int:
    if len(sys.argv) != 3 or sys.argv[1] not in ("record", "compare"):
        print(__doc__)
        return 2
    path = Path(sys.argv[2])
    now = record_all()
    if sys.argv[1] == "record":
        path.write_text(json.dumps(now, indent=1) + "\n")
        print(f"wrote {path}")
        return 0
    before = json.loads(path.read_text())
    if before["versions"] != now["versions"]:
        print(f"versions differ: recorded {before['versions']}, now {now['versions']}")
    bad = [
        f"{case}/{file}"
        for case, files in before["cases"].items()
        for file, h in files.items()
        if now["cases"].get(case, {}).get(file) != h
    ]
    cases = {}
    for name in bad:
        cases[name.split("/")[0]] = cases.get(name.split("/")[0], 0) + 1
    per_case = ", ".join(f"{c}: {n}" for c, n in cases.items())
    print("bit-identical" if not bad else f"{len(bad)} files differ ({per_case}): {', '.join(bad[:10])}")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
