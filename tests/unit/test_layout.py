"""The package's import graph (module-level imports between its modules) has no cycles."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "ngorgano"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def top_level_imports(path: Path) -> set[str]:
    """Modules of the package imported at module level (function-level imports are lazy)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    me = module_name(path)
    base = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
    out = set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level:
            pkg = base[: len(base) - node.level + 1]
            target = ".".join([*pkg, node.module] if node.module else pkg)
            names = [a.name for a in node.names]
            for n in names:  # `from . import organs` imports a module
                if (PACKAGE.parent / Path(*f"{target}.{n}".split("."))).with_suffix(".py").exists():
                    out.add(f"{target}.{n}")
            if node.module:
                out.add(target)
    return {m for m in out if m != me}


def test_no_import_cycles() -> None:
    graph = {module_name(p): top_level_imports(p) for p in PACKAGE.rglob("*.py")}
    graph.pop("ngorgano", None)  # the package's door imports everything, nothing imports it
    seen: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        seen[m] = 1
        for n in sorted(graph.get(m, ())):
            if n not in graph:
                continue
            if seen.get(n) == 1:
                cycles.append([*stack[stack.index(n) :], n])
            elif n not in seen:
                visit(n, [*stack, n])
        seen[m] = 2

    for m in sorted(graph):
        if m not in seen:
            visit(m, [m])
    assert not cycles, cycles
