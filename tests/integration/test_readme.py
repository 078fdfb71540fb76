"""The README's and the getting-started page's code blocks run as written.

Every ```bash, ```console, ```toml and ```python block of ``README.md`` and
``docs/getting-started.md`` is taken in the order of the text:

- a toml block is written to the file name that the text right before it names (the last
  `*.toml` in backticks since the previous block), or else validated as a case;
- a bash or console block is a list of commands (``$ `` marks them in a console block),
  run in a temporary directory with the installed command (``sys.executable -m ngorgano``);
- a python block is run as a script in that directory.

The two set-up commands (``python3 -m venv .venv && ...``) are not run here: CI runs them
anyway. A run of a built-in case that takes minutes is shortened by appending
``--set time.t_end=...`` (``SHORTER`` below); a case file of the text runs as written.

The fast tests check every block without running a simulation: each toml block is a valid
case, each ``ngorgano`` command line parses with the CLI's own argparse parser and names a
built-in case or a case file of the text, and each python block compiles and uses only
names that ``ngorgano`` has. The slow test runs them all.
"""

from __future__ import annotations

import ast
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import ngorgano
from ngorgano import cli
from ngorgano.spec.case import builtin_cases, load_case

ROOT = Path(__file__).resolve().parents[2]
PAGES = ["README.md", "docs/getting-started.md"]

#: the two set-up commands: the README's first code block, exactly these bytes
SETUP = (
    "python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/ngorgano run turing_sphere\n"
    'python3 -m venv .venv && .venv/bin/pip install ".[test]" && .venv/bin/pytest\n'
)

#: built-in cases whose runs take minutes: the slow test appends ``--set time.t_end=...``
SHORTER = {
    "limb_growth": 5.0,
    "lung_growth": 2.0,
    "bone_growth": 0.5,
    "limb_network": 2.0,
    "turing_sphere": 0.05,
    "lung_turing": 2.0,
    "limb_patterning": 5.0,
    "complex_formation": 0.05,
}

CASE_COMMANDS = {"run", "check", "mesh", "turing"}
TIMEOUT = 900

_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_TOML_NAME = re.compile(r"`([\w./-]+\.toml)`")


@dataclass
class Block:
    lang: str
    code: str
    before: str  # the text between the previous block and this one
    line: int

    @property
    def where(self) -> str:
        return f"line {self.line}"


def blocks(page: str) -> list[Block]:
    text = (ROOT / page).read_text(encoding="utf-8")
    found, end = [], 0
    for m in _FENCE.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        found.append(Block(m.group(1), m.group(2), text[end : m.start()], line))
        end = m.end()
    return found


def toml_target(block: Block) -> str | None:
    names = _TOML_NAME.findall(block.before)
    return names[-1] if names else None


def commands(block: Block) -> list[str]:
    """The command lines of a bash or console block, comments and set-up commands left out."""
    out = []
    for raw in block.code.splitlines():
        line = raw.strip()
        if block.lang == "console":
            if not line.startswith("$ "):
                continue
            line = line[2:].strip()
        if not line or line.startswith("#") or line + "\n" in SETUP:
            continue
        out.append(line)
    return out


def argv(line: str) -> list[str]:
    words = shlex.split(line, comments=True)
    assert words, line
    return words


def parser():
    make = getattr(cli, "parser", None) or cli._parser
    return make()


def _all(lang: set[str]) -> list[tuple[str, Block]]:
    return [(page, b) for page in PAGES for b in blocks(page) if b.lang in lang]


def _id(item: tuple[str, Block]) -> str:
    page, b = item
    return f"{Path(page).name}:{b.line}"


# ---------------------------------------------------------------- fast: the text itself


def test_readme_is_short_and_starts_with_the_setup_commands():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 200
    first = blocks("README.md")[0]
    assert first.lang == "bash" and first.code == SETUP


def test_every_page_has_runnable_blocks():
    for page in PAGES:
        langs = {b.lang for b in blocks(page)}
        assert {"bash", "toml", "python"} <= langs, (page, langs)
        unknown = langs - {"bash", "console", "toml", "python", "text", "json"}
        assert not unknown, (page, unknown)


MY_PAGES = [
    "README.md",
    *(
        f"docs/{n}.md"
        for n in (
            "getting-started case-files geometries growth numerics sweeps sbml benchmarks changelog".split()
        )
    ),
]
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)|<img src=\"([^\"]+)\"")


@pytest.mark.parametrize("page", MY_PAGES)
def test_pictures_and_relative_links_exist(page):
    """Every picture a page shows and every file it links to is in the repository."""
    path = ROOT / page
    text = path.read_text(encoding="utf-8")
    for m in _IMAGE.finditer(text):
        target = m.group(1) or m.group(2)
        assert (path.parent / target).is_file(), f"{page}: picture {target} is missing"
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target or target.startswith("reference/") or "/reference/" in target:
            continue  # the references are generated when the site is built
        assert (path.parent / target).exists(), f"{page}: link to {target} is broken"


@pytest.mark.parametrize("item", _all({"toml"}), ids=_id)
def test_toml_block_is_a_valid_case(item, tmp_path):
    page, block = item
    name = toml_target(block) or "block.toml"
    path = tmp_path / Path(name).name
    path.write_text(block.code, encoding="utf-8")
    case = load_case(path)
    assert case.species, f"{page} {block.where}: no species"


@pytest.mark.parametrize("item", _all({"bash", "console"}), ids=_id)
def test_command_lines_parse_and_name_existing_cases(item):
    page, block = item
    lines = commands(block)
    setup_only = all(line.strip() + "\n" in SETUP for line in block.code.splitlines() if line.strip())
    assert lines or setup_only, f"{page} {block.where}: no command"
    written = {Path(n).name for b in blocks(page) if b.lang == "toml" for n in [toml_target(b)] if n}
    builtins = set(builtin_cases())
    for line in lines:
        words = argv(line)
        assert words[0] == "ngorgano", f"{page} {block.where}: not an ngorgano command: {line}"
        try:
            args = parser().parse_args(words[1:])
        except SystemExit as e:
            pytest.fail(f"{page} {block.where}: {line!r} does not parse (exit {e.code})")
        if args.command in CASE_COMMANDS:
            case = args.case
            if case.endswith(".toml"):
                assert Path(case).name in written or (ROOT / case).is_file(), (
                    f"{page} {block.where}: {case} is neither written by the text nor in the repository"
                )
            else:
                assert case in builtins, f"{page} {block.where}: {case} is not a built-in case"


@pytest.mark.parametrize("item", _all({"python"}), ids=_id)
def test_python_block_compiles_and_uses_existing_names(item):
    page, block = item
    tree = ast.parse(block.code, filename=f"{page}:{block.line}")
    used = {
        node.attr
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id == "ngorgano"
    }
    missing = sorted(n for n in used if not hasattr(ngorgano, n))
    assert not missing, f"{page} {block.where}: ngorgano has no {missing}"


# ---------------------------------------------------------------- slow: run them


def _shorten(words: list[str]) -> list[str]:
    if len(words) > 2 and words[1] == "run" and words[2] in SHORTER:
        return [*words, "--set", f"time.t_end={SHORTER[words[2]]}"]
    return words


def _run(cmd: list[str], cwd: Path, what: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT, env=env)
    assert proc.returncode == 0, (
        f"{what}: exit {proc.returncode}\n--- stdout\n{proc.stdout[-2000:]}\n--- stderr\n{proc.stderr[-2000:]}"
    )
    assert "Traceback" not in proc.stderr, f"{what}\n{proc.stderr[-2000:]}"
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_blocks_run_as_written(page, tmp_path):
    for i, block in enumerate(blocks(page)):
        what = f"{page} {block.where}"
        if block.lang == "toml":
            name = toml_target(block)
            if name:
                (tmp_path / name).write_text(block.code, encoding="utf-8")
            else:
                path = tmp_path / f"block_{i}.toml"
                path.write_text(block.code, encoding="utf-8")
                _run([sys.executable, "-m", "ngorgano", "check", str(path)], tmp_path, what)
        elif block.lang in ("bash", "console"):
            for line in commands(block):
                words = _shorten(argv(line))
                proc = _run([sys.executable, "-m", *words], tmp_path, f"{what}: {line}")
                for wrote in re.findall(r"^wrote (\S+?),?(?: |$)", proc.stdout, re.MULTILINE):
                    assert (tmp_path / wrote).is_file(), f"{what}: {line}: {wrote} is missing"
        elif block.lang == "python":
            script = tmp_path / f"block_{i}.py"
            script.write_text(block.code, encoding="utf-8")
            _run([sys.executable, str(script)], tmp_path, what)
