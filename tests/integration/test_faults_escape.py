"""Property: no input file of any command makes the program write outside its output path.

Each example lays out a fresh sandbox (``work/``, the current directory, with the inputs;
``outside/`` with a user's files) and runs one command whose input carries a hostile path
or name drawn by hypothesis: a case's ``name``, a surface file, a sweep's ``base``, a
``result.pvd`` entry, an SBML model's id. The command may succeed or refuse (exit 2, 3 or
4 with one line, never a traceback), but afterwards every file of the sandbox outside the
command's ``--out`` is byte-identical, and no Python-level write (an ``open`` for writing,
a rename, a removal, a new directory or link: audit events) touched a path outside it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ngorgano import cli

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=12,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

#: pieces of hostile paths; ROOT is the sandbox's absolute path
PIECES = ["..", "outside", "x", "ROOT/outside", "ROOT/outside/victim.txt", ".", "", "frames", "~", "runs"]


def hostile(draw_root: str):
    piece = st.sampled_from(PIECES).map(lambda p: p.replace("ROOT", draw_root))
    return st.lists(piece, min_size=1, max_size=5).map("/".join) | st.sampled_from(
        [f"{draw_root}/outside", f"{draw_root}/outside/victim.txt", "../outside/victim.txt", "../../x", "/"]
    )


#: every write-like audit event and the position of its path argument(s)
WRITES = {
    "os.remove": (0,),
    "os.rmdir": (0,),
    "os.mkdir": (0,),
    "os.rename": (0, 1),
    "os.replace": (0, 1),
    "os.symlink": (1,),
    "os.truncate": (0,),
    "shutil.rmtree": (0,),
    "shutil.move": (0, 1),
    "shutil.copyfile": (1,),
}
WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND


class Writes:
    """Python-level writes under ``root`` but outside ``allowed`` while :attr:`active`."""

    def __init__(self):
        self.root: Path | None = None
        self.allowed: Path | None = None
        self.found: list[tuple[str, str]] = []
        sys.addaudithook(self._hook)

    def _outside(self, path) -> bool:
        if self.root is None or not isinstance(path, str | bytes | os.PathLike):
            return False
        p = Path(os.fsdecode(path))
        p = p if p.is_absolute() else Path.cwd() / p
        p = Path(os.path.normpath(p))
        return p.is_relative_to(self.root) and not p.is_relative_to(self.allowed)

    def _hook(self, event: str, args) -> None:
        if self.root is None:
            return
        if event == "open":
            path, mode, flags = args
            writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                isinstance(flags, int) and flags & WRITE_FLAGS
            )
            if writing and self._outside(path):
                self.found.append((event, str(path)))
        elif event in WRITES:
            for k in WRITES[event]:
                if k < len(args) and self._outside(args[k]):
                    self.found.append((event, str(args[k])))


WATCH = Writes()


def snapshot(root: Path, skip: Path) -> dict[str, str]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if here.is_relative_to(skip):
            continue
        for name in [*dirnames, *filenames]:
            p = here / name
            if p.is_relative_to(skip):
                continue
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = "dir"
    return out


CASE = """\
name = {name}
[geometry]
kind = "sphere"
maxh = 0.6
[species.u]
D = 1.0
initial = "1"
[reactions]
u = "-u"
[time]
t_end = 0.02
[output]
every = 0.01
"""


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("escape")


@pytest.fixture(scope="module")
def finished_run(sandbox: Path) -> Path:
    run = sandbox / "template-run"
    (sandbox / "t.toml").write_text(CASE.format(name='"t"'))
    assert cli.main(["run", str(sandbox / "t.toml"), "--out", str(run), "--quiet"]) == 0
    return run


def fresh(sandbox: Path) -> tuple[Path, Path]:
    """A new ``work/`` and ``outside/`` in the sandbox; returns both."""
    root = sandbox / "box"
    shutil.rmtree(root, ignore_errors=True)
    (root / "work").mkdir(parents=True)
    (root / "outside").mkdir()
    (root / "outside" / "victim.txt").write_text("a user's file\n")
    (root / "outside" / "frames").mkdir()
    (root / "outside" / "frames" / "frame_00000.vtu").write_text("a user's file\n")
    return root, root / "work"


def check(root: Path, work: Path, out: Path, args: list[str], capsys, monkeypatch) -> None:
    """Run ``args`` in ``work``; nothing outside ``out`` changes, the exit is one of ours."""
    monkeypatch.chdir(work)
    before = snapshot(root, out)
    WATCH.root, WATCH.allowed, WATCH.found = root, out, []
    try:
        code = cli.main(args)
    finally:
        WATCH.root = None
    captured = capsys.readouterr()
    assert code in (0, 2, 3, 4), captured.err
    assert "Traceback" not in captured.err
    assert code == 0 or len(captured.err.splitlines()) == 1, captured.err
    assert WATCH.found == [], WATCH.found
    assert snapshot(root, out) == before


def test_the_watch_sees_a_write_outside(sandbox: Path, capsys, monkeypatch) -> None:
    """The property can fail: a run whose --out points outside is seen both ways."""
    root, work = fresh(sandbox)
    (work / "case.toml").write_text(CASE.format(name='"x"'))
    with pytest.raises(AssertionError, match="os.mkdir|open"):
        check(
            root,
            work,
            work / "out",
            ["run", "case.toml", "--out", "../outside/run", "--quiet"],
            capsys,
            monkeypatch,
        )
    WATCH.found = []
    assert (root / "outside" / "run" / "run.json").is_file()


@given(data=st.data())
@FUZZ
def test_a_case_name_writes_nowhere_else(sandbox: Path, capsys, monkeypatch, data) -> None:
    root, work = fresh(sandbox)
    name = data.draw(hostile(str(root)))
    (work / "case.toml").write_text(CASE.format(name=f'"{name}"'))
    check(root, work, work / "runs", ["run", "case.toml", "--quiet"], capsys, monkeypatch)


@given(data=st.data())
@FUZZ
def test_a_surface_file_path_writes_nowhere_else(sandbox: Path, capsys, monkeypatch, data) -> None:
    root, work = fresh(sandbox)
    file = data.draw(hostile(str(root)))
    text = CASE.format(name='"s"').replace('kind = "sphere"', f'kind = "surface"\nfile = "{file}"')
    (work / "case.toml").write_text(text)
    check(root, work, work / "out", ["run", "case.toml", "--out", "out", "--quiet"], capsys, monkeypatch)


@given(data=st.data())
@FUZZ
def test_a_pvd_entry_writes_nowhere_else(
    sandbox: Path, finished_run: Path, capsys, monkeypatch, data
) -> None:
    root, work = fresh(sandbox)
    entry = data.draw(hostile(str(root)))
    run = work / "run"
    shutil.copytree(finished_run, run)
    pvd = (run / "result.pvd").read_text().replace('file="frames/frame_00001.vtu"', f'file="{entry}"')
    (run / "result.pvd").write_text(pvd)
    before = snapshot(run, work / "pictures")
    for args in (
        ["render", "run", "--out", "pictures/p.png"],
        ["render", "run", "--all", "--out", "pictures/a.gif"],
    ):
        check(root, work, work / "pictures", args, capsys, monkeypatch)
    assert snapshot(run, work / "pictures") == before


@given(data=st.data())
@FUZZ
def test_a_sweep_base_writes_nowhere_else(sandbox: Path, capsys, monkeypatch, data) -> None:
    root, work = fresh(sandbox)
    base = data.draw(hostile(str(root)))
    (work / "sweep.toml").write_text(f'base = "{base}"\n\n[vary]\n"parameters.k" = [1.0]\n')
    args = ["sweep", "sweep.toml", "--out", "out", "--workers", "1", "--quiet"]
    check(root, work, work / "out", args, capsys, monkeypatch)


SBML = """<?xml version="1.0" encoding="UTF-8"?>
<sbml xmlns="http://www.sbml.org/sbml/level3/version1/core" level="3" version="1">
  <model id="m" name="{id}">
    <listOfCompartments>
      <compartment id="c" spatialDimensions="3" size="1" constant="true"/>
    </listOfCompartments>
    <listOfSpecies>
      <species id="A" compartment="c" initialConcentration="1" hasOnlySubstanceUnits="false"
               boundaryCondition="false" constant="false"/>
    </listOfSpecies>
  </model>
</sbml>
"""


@given(data=st.data())
@FUZZ
def test_an_sbml_model_id_writes_nowhere_else(sandbox: Path, capsys, monkeypatch, data) -> None:
    pytest.importorskip("libsbml")
    root, work = fresh(sandbox)
    model_id = data.draw(hostile(str(root)))
    (work / "model.xml").write_text(SBML.format(id=model_id))
    args = ["import-sbml", "model.xml", "--out", "out/case.toml"]
    (work / "out").mkdir()
    check(root, work, work / "out", args, capsys, monkeypatch)
    if (work / "out" / "case.toml").exists():  # and the case it wrote runs only into its --out
        check(
            root,
            work,
            work / "out",
            ["run", "out/case.toml", "--out", "out/run", "--quiet"],
            capsys,
            monkeypatch,
        )
