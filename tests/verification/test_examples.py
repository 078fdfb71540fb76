"""The gallery in examples/: every example is documented (fast) and runs, shortened, to a
number measured at that shortened time (slow).

Each slow test calls the example's ``main`` with ``--t-end`` small, ``--out`` and
``--picture`` under ``tmp_path``, and checks one number of its result and that the picture
is a PNG of the example's size.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import struct
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"
PICTURES = REPO / "docs" / "_static" / "examples"
SCRIPTS = sorted(EXAMPLES.glob("plot_*.py"))


def load(name: str):
    """The example ``examples/<name>.py`` as a module (its main is not run)."""
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def png_size(path: Path) -> tuple[int, int]:
    """Width and height of a PNG file (from its IHDR chunk)."""
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    return struct.unpack(">II", data[16:24])


def run(name: str, tmp_path: Path, *args: str):
    """``main`` of an example, shortened by ``args``, writing under ``tmp_path``."""
    picture = tmp_path / "x.png"
    result = load(name).main(["--out", str(tmp_path / "out"), "--picture", str(picture), *args])
    return result, picture


# ---------------------------------------------------------------------------------------
# every example: a title, the equations, a picture that exists, main(argv) and the public API


def test_the_gallery_has_a_header_and_examples():
    header = (EXAMPLES / "README.rst").read_text(encoding="utf-8").splitlines()
    assert header[0] and header[1] == "=" * len(header[0])
    assert {p.stem for p in SCRIPTS} >= {
        "plot_turing_sphere",
        "plot_lung_growth",
        "plot_will_it_pattern",
        "plot_sbml_lung",
        "plot_turing_phase",
    }
    assert not list(EXAMPLES.glob("*.py")) or set(EXAMPLES.glob("*.py")) == set(SCRIPTS)


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.stem)
def test_every_example_has_a_title_equations_and_its_picture(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    doc = ast.get_docstring(tree, clean=True)
    assert doc, f"{path.name}: no module docstring"
    lines = doc.splitlines()
    assert lines[0].strip() and lines[1] == "=" * len(lines[0]), f"{path.name}: no RST title"
    assert ".. math::" in doc, f"{path.name}: no equations"
    images = re.findall(r"^\.\. image:: /_static/examples/(\S+\.png)$", doc, re.MULTILINE)
    assert images, f"{path.name}: no picture"
    for image in images:
        assert (PICTURES / image).is_file(), f"{path.name}: {image} is not in docs/_static/examples"
        assert (PICTURES / image).stat().st_size < 400_000, image
    mains = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"]
    assert mains and [a.arg for a in mains[0].args.args] == ["argv"], f"{path.name}: no main(argv)"
    source = path.read_text(encoding="utf-8")
    for option in ("--out", "--t-end", "--picture"):
        assert f'"{option}"' in source, f"{path.name}: no {option} option"
    imported = [
        n.module if isinstance(n, ast.ImportFrom) else a.name
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in n.names
    ]
    internal = [m for m in imported if m and m.startswith("ngorgano.")]
    assert not internal, f"{path.name}: imports {internal}, not the public API"
    assert "environ" not in source, f"{path.name}: reads the environment"


# ---------------------------------------------------------------------------------------
# every example, shortened
