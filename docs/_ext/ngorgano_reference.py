"""Reference pages written from the code at build time, so they cannot drift from it.

* ``reference/case-keys.md``: every key the case parser accepts, read from
  :data:`ngorgano.spec.case.SECTION_KEYS` (the tables the parser checks keys against), with
  the type and default of the dataclass field behind it and its meaning from the ``#:``
  comment above that field; the geometry kinds' keys and defaults from the registered
  builders.
* ``reference/cli.md``: every sub-command of ``ngorgano.cli._parser()`` with its usage,
  arguments, help and defaults.
* ``reference/api.md``: one autodoc entry per name in ``ngorgano.__all__``.

The generators are plain functions (no Sphinx needed), so a test can call them; ``setup``
connects them to Sphinx's ``builder-inited`` event. A key without a meaning, or a public
name without a docstring, is a warning, and the documented build turns warnings into errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import re
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

HEADER = "<!-- generated from the code by docs/_ext/ngorgano_reference.py at build time; do not edit -->\n"

# --------------------------------------------------------------------------- case keys


def field_comments(cls: type) -> dict[str, str]:
    """The ``#:`` comment lines above each field of a dataclass, joined: field -> meaning."""
    out: dict[str, str] = {}
    pending: list[str] = []
    lines = inspect.getsource(cls).splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("class "))
    indent = None
    for line in lines[start + 1 :]:
        stripped = line.strip()
        if not stripped:
            pending = []
            continue
        here = len(line) - len(line.lstrip())
        if indent is None:
            indent = here
        if here != indent:
            continue  # inside a docstring, a method or a continuation line
        if stripped.startswith("#:"):
            pending.append(stripped[2:].strip())
            continue
        match = re.match(r"([A-Za-z_]\w*)\s*:", stripped)
        if match and pending:
            out[match.group(1)] = " ".join(pending)
        pending = []
    return out


#: the words a case file's reader uses for the fields' Python types
_TYPE_WORDS = {
    "float": "number",
    "int": "integer",
    "bool": "boolean",
    "str": "string",
    "str | float": "number or expression",
    "tuple[str, ...]": "list of names",
    "tuple[str | float, ...]": "list of 3 numbers or expressions",
    "Mapping[str, float]": "table of numbers",
    "Mapping[str, Species]": "table of species tables",
    "Mapping[str, BoundaryCondition]": "table of boundary tables",
    "Mapping[str, str | float | Expression]": "table of expressions",
    "Mapping[str, str | float]": "table of expressions",
}


def toml_type(annotation: Any) -> str:
    """A field's annotation in a case file's words (``float | None`` -> ``number``)."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    text = re.sub(r"\s*\|\s*None$", "", text.strip())
    return _TYPE_WORDS.get(text, text)


def toml_value(value: Any) -> str:
    """A default as it would be written in TOML, in backticks; unset values are a dash."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = f'"{value}"'
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(toml_value(v).strip("`") for v in value) + "]"
    elif isinstance(value, dict):
        if not value:
            return "—"
        text = "{" + ", ".join(f"{k} = {toml_value(v).strip('`')}" for k, v in value.items()) + "}"
    elif isinstance(value, float):
        text = repr(value)
    else:
        text = str(value)
    return f"`{text}`"


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
        return None if dataclasses.is_dataclass(value) else value
    return None


def _cell(text: str) -> str:
    """One table cell: one line, RST's double backticks as Markdown's, ``|`` escaped."""
    text = re.sub(r"``([^`]+)``", r"`\1`", " ".join(text.split()))
    return text.replace("|", "\\|")


#: [kinetics] has no dataclass: it is read into parameters, species, reactions and fields
KINETICS_KEYS = {
    "sbml": (
        "string",
        None,
        "path of an SBML model (relative to the case file) whose parameters, species, reactions "
        "and assignment rules become the case's; the case's own tables override them key by key",
    ),
    "compartments": (
        "table of names",
        None,
        'SBML compartment id -> the tissue region its species live in (`"all"`: the whole domain)',
    ),
}

#: (section in SECTION_KEYS, heading, dotted prefix of its keys, dataclass name in ngorgano.spec.case)
_SECTIONS = (
    ("", "Top level", "", "Case"),
    ("species", "`[species.NAME]`", "species.NAME.", "Species"),
    (
        "boundary",
        "`[species.NAME.boundary.BOUNDARY]`",
        "species.NAME.boundary.BOUNDARY.",
        "BoundaryCondition",
    ),
    ("time", "`[time]`", "time.", "TimeSettings"),
    ("output", "`[output]`", "output.", "OutputSettings"),
    ("solver", "`[solver]`", "solver.", "SolverSettings"),
    ("growth", "`[growth]`", "growth.", "GrowthSettings"),
    ("remesh", "`[remesh]`", "remesh.", "RemeshSettings"),
    ("random", "`[random]`", "random.", "RandomSettings"),
    ("kinetics", "`[kinetics]`", "kinetics.", None),
)


def _table(rows: Iterable[tuple[str, str, str, str]]) -> list[str]:
    lines = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    lines += [f"| {' | '.join(_cell(c) for c in row)} |" for row in rows]
    return [*lines, ""]


def case_keys_markdown(missing: list[str] | None = None) -> str:
    """The case-key reference page; keys without a meaning are appended to ``missing``."""
    from ngorgano.shapes import geometry as geo
    from ngorgano.spec import case as spec

    missing = [] if missing is None else missing
    out = [
        HEADER,
        "# Case-file keys",
        "",
        "Every key that `ngorgano run`, `check` and the Python API accept in a case file, with its",
        "type, default and meaning. This page is generated from the tables the case parser checks",
        "keys against (`ngorgano.spec.case.SECTION_KEYS`), the fields and comments of the",
        "dataclasses behind them and the registered geometry builders, so it lists exactly what the",
        "program accepts. A key not listed is an error that names it. A default of — means the key",
        "is unset unless given (its meaning says what is used then). *Expression* is a string in",
        "the case's expression language (or a plain number). For the prose, see",
        "[Case files](../case-files.md).",
        "",
    ]
    for section, heading, prefix, cls_name in _SECTIONS:
        if section not in spec.SECTION_KEYS:
            continue
        keys = spec.SECTION_KEYS[section]
        rows = []
        if cls_name is None:
            for key in keys:
                kind, default, meaning = KINETICS_KEYS.get(key, ("", None, ""))
                if not meaning:
                    missing.append(f"{prefix}{key}")
                rows.append((f"`{prefix}{key}`", kind, toml_value(default), meaning))
        else:
            cls = getattr(spec, cls_name)
            by_name = {f.name: f for f in dataclasses.fields(cls)}
            comments = field_comments(cls)
            for key in keys:
                if key == "kinetics" and key not in by_name:
                    rows.append(("`kinetics`", "table", "—", "kinetics from an SBML model: see `[kinetics]`"))
                    continue
                f = by_name.get(key)
                meaning = comments.get(key, "")
                if f is None or not meaning:
                    missing.append(f"{prefix}{key}")
                kind = toml_type(f.type) if f is not None else ""
                default = _default(f) if f is not None else None
                if f is not None and dataclasses.is_dataclass(cls) and _is_section(f):
                    kind, default = "table", None
                rows.append((f"`{prefix}{key}`", kind, toml_value(default), meaning))
        doc = inspect.getdoc(getattr(spec, cls_name)) if cls_name else ""
        out += [f"## {heading}", ""]
        if doc and section:
            out += [_first_paragraph(doc), ""]
        out += _table(rows)
        if section == "":
            out += _geometry_section(spec, geo, missing)
    return "\n".join(out).rstrip() + "\n"


def _is_section(f: dataclasses.Field) -> bool:
    return f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory())


def _first_paragraph(doc: str) -> str:
    """A docstring's first paragraph, with RST's double backticks as Markdown's single ones."""
    return re.sub(r"``([^`]+)``", r"`\1`", doc.split("\n\n")[0])


def _geometry_section(spec: Any, geo: Any, missing: list[str]) -> list[str]:
    """``[geometry]``: the fixed keys from the Geometry dataclass, then each builder's keys."""
    comments = field_comments(spec.Geometry)
    rows = []
    for f in dataclasses.fields(spec.Geometry):
        if f.name == "options":
            continue
        meaning = comments.get(f.name, "")
        if not meaning:
            missing.append(f"geometry.{f.name}")
        rows.append((f"`geometry.{f.name}`", toml_type(f.type), toml_value(_default(f)), meaning))
    out = ["## `[geometry]`", "", _first_paragraph(inspect.getdoc(spec.Geometry)), ""]
    out += _table(rows)
    out += [
        "Each kind has its own keys (`ngorgano list` shows them too); a preset is a TOML file of",
        "such keys under `geometries/`, and keys given beside it override its values.",
        "",
    ]
    for kind, b in geo.BUILDERS.items():
        doc = " ".join(_first_paragraph(b.doc).split()) if b.doc else ""
        if not doc:
            missing.append(f"geometry kind {kind}")
        out += [f'### `kind = "{kind}"`', "", doc, ""]
        out += ["| key | default |", "| --- | --- |"]
        out += [f"| `geometry.{k}` | {toml_value(v)} |" for k, v in b.defaults.items()]
        out.append("")
    presets = geo.presets()
    if presets:
        out += ['### Presets (`preset = "NAME"`)', "", "| preset | shape |", "| --- | --- |"]
        out += [f"| `{name}` | {_cell(text)} |" for name, text in presets.items()]
        out.append("")
    return out


# --------------------------------------------------------------------------- command line


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, help, parser) of each sub-command, in the order they were added."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            out += [(name, helps.get(name, ""), sp) for name, sp in action.choices.items()]
    return out


def _argument_rows(parser: argparse.ArgumentParser) -> list[tuple[str, str, str]]:
    rows = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction | argparse._SubParsersAction):
            continue
        # as argparse's help shows it: "--out OUT", "--range LO HI", "-h, --help", "case"
        name = argparse.HelpFormatter(parser.prog)._format_action_invocation(a)
        notes = []
        if a.required and a.option_strings:
            notes.append("required")
        if isinstance(a, argparse._AppendAction):
            notes.append("repeatable")
        if a.choices:
            notes.append("one of " + ", ".join(f"`{c}`" for c in a.choices))
        default = a.default
        shown = (
            "—" if default in (None, False, [], argparse.SUPPRESS) or not a.option_strings else f"`{default}`"
        )
        help_text = (a.help or "").replace("%(default)s", str(default)).replace("%%", "%")
        if not help_text:
            help_text = ""
        if notes:
            help_text = f"{help_text} ({'; '.join(notes)})" if help_text else "; ".join(notes)
        rows.append((", ".join(f"`{part}`" for part in name.split(", ")), shown, help_text))
    return rows


def _usage(parser: argparse.ArgumentParser) -> str:
    """The usage line wrapped at 90 columns, whatever the terminal is."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "90"
    try:
        first, *rest = parser.format_usage().strip().removeprefix("usage: ").splitlines()
        return "\n".join([first, *(line.removeprefix(" " * len("usage: ")) for line in rest)])
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def cli_markdown(parser_factory: Callable[[], argparse.ArgumentParser] | None = None) -> str:
    """The command-line reference page, from ``ngorgano.cli._parser()`` (or ``parser_factory``)."""
    if parser_factory is None:
        from ngorgano import cli

        parser_factory = cli._parser
    parser = parser_factory()
    commands = _subcommands(parser)
    out = [
        HEADER,
        "# Command line",
        "",
        "Generated from the program's own argument parser (`ngorgano.cli._parser()`), so every",
        "sub-command, argument, default and help text here is what `ngorgano` accepts.",
        f"{parser.description or ''} Exit codes: 0 success, 2 invalid input, 3 numerical failure,",
        "4 an output that cannot be written (a sweep: some members failed), 1 an internal error.",
        "Errors are one line on stderr; `--debug` adds the traceback.",
        "",
        "```text",
        _usage(parser),
        "```",
        "",
        "| command | does |",
        "| --- | --- |",
    ]
    out += [f"| [`{name}`](#ngorgano-{name}) | {_cell(text)} |" for name, text, _ in commands]
    out.append("")
    rows = _argument_rows(parser)
    if rows:
        out += [
            "Options of `ngorgano` itself:",
            "",
            "| argument | default | meaning |",
            "| --- | --- | --- |",
        ]
        out += [f"| {' | '.join(_cell(c) for c in row)} |" for row in rows]
        out.append("")
    for name, text, sp in commands:
        out += [
            f"(ngorgano-{name})=",
            f"## `ngorgano {name}`",
            "",
            _cell(text),
            "",
            "```text",
            _usage(sp),
            "```",
            "",
        ]
        rows = _argument_rows(sp)
        if rows:
            out += ["| argument | default | meaning |", "| --- | --- | --- |"]
            out += [f"| {' | '.join(_cell(c) for c in row)} |" for row in rows]
            out.append("")
    return "\n".join(out).rstrip() + "\n"


# --------------------------------------------------------------------------- Python API


def own_docstring(obj: Any) -> str:
    """The object's own docstring: not a base class's, nor the signature a dataclass makes up."""
    doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else getattr(obj, "__doc__", None)
    doc = (doc or "").strip()
    if inspect.isclass(obj) and dataclasses.is_dataclass(obj) and doc.startswith(f"{obj.__name__}("):
        return ""
    return doc


def undocumented() -> list[str]:
    """Public names without a docstring: those in ``ngorgano.__all__`` and their public members."""
    import ngorgano

    missing = []
    for name in ngorgano.__all__:
        obj = getattr(ngorgano, name)
        if not own_docstring(obj):
            missing.append(f"ngorgano.{name}")
        if not inspect.isclass(obj):
            continue
        for member, value in vars(obj).items():
            if member.startswith("_") or not (
                inspect.isfunction(value) or isinstance(value, property | classmethod | staticmethod)
            ):
                continue
            target = value.__func__ if isinstance(value, classmethod | staticmethod) else value
            if not (getattr(target, "__doc__", None) or "").strip():
                missing.append(f"ngorgano.{name}.{member}")
    return missing


def api_markdown() -> str:
    """The API page: the module's docstring, then an autodoc entry per public name."""
    import ngorgano

    groups: dict[str, list[str]] = {"Functions": [], "Classes": [], "Exceptions": []}
    for name in ngorgano.__all__:
        obj = getattr(ngorgano, name)
        if inspect.isclass(obj) and issubclass(obj, BaseException):
            groups["Exceptions"].append(name)
        elif inspect.isclass(obj):
            groups["Classes"].append(name)
        else:
            groups["Functions"].append(name)
    out = [
        HEADER,
        "# Python API",
        "",
        "Everything `import ngorgano` offers (`ngorgano.__all__`), from the docstrings. The",
        "case-file keys behind `Case`'s sections are listed in the [case-key reference](case-keys.md).",
        "",
        "```{eval-rst}",
        ".. automodule:: ngorgano",
        "   :no-members:",
        "```",
        "",
    ]
    directive = {"Functions": "autofunction", "Classes": "autoclass", "Exceptions": "autoexception"}
    for group, names in groups.items():
        if not names:
            continue
        out += [f"## {group}", ""]
        for name in names:
            out += ["```{eval-rst}", f".. {directive[group]}:: ngorgano.{name}"]
            if group == "Classes":
                out += ["   :members:"]
            out += ["```", ""]
    out += [
        "## Modules",
        "",
        "The modules behind these names, for a library user who goes further (the names above are",
        "documented once, under `ngorgano`):",
        "",
        "```{toctree}",
        ":maxdepth: 1",
        "",
        *(f"modules/{module}" for module in public_modules()),
        "```",
    ]
    return "\n".join(out).rstrip() + "\n"


def module_markdown(module: str) -> str:
    """One module's page: its docstring and its documented members, less ``ngorgano.__all__``."""
    import ngorgano

    exclude = [n for n in ngorgano.__all__ if getattr(getattr(ngorgano, n), "__module__", "") == module]
    out = [HEADER, f"# `{module}`", "", "```{eval-rst}", f".. automodule:: {module}", "   :members:"]
    if exclude:
        out.append(f"   :exclude-members: {', '.join(exclude)}")
    out += ["```", ""]
    return "\n".join(out)


#: modules a user does not import: the command line has its own page
_NOT_API = ("ngorgano.cli", "ngorgano.__main__")


def public_modules() -> list[str]:
    """Every module of the package whose name has no leading underscore, in import order."""
    import pkgutil

    import ngorgano

    names = [
        m.name
        for m in pkgutil.walk_packages(ngorgano.__path__, "ngorgano.")
        if not any(part.startswith("_") for part in m.name.split("."))
    ]
    return [n for n in sorted(names) if n not in _NOT_API]


# --------------------------------------------------------------------------- writing and Sphinx


def _write(path: Path, text: str) -> None:
    """Write only when the text changed, so an unchanged page is not rebuilt."""
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def write_reference(srcdir: Path) -> list[str]:
    """Write the generated pages under ``srcdir/reference``; return what lacks a meaning."""
    missing: list[str] = []
    ref = Path(srcdir) / "reference"
    _write(ref / "case-keys.md", case_keys_markdown(missing))
    _write(ref / "cli.md", cli_markdown())
    _write(ref / "api.md", api_markdown())
    modules = public_modules()
    for module in modules:
        _write(ref / "modules" / f"{module}.md", module_markdown(module))
    for page in (ref / "modules").glob("*.md"):
        if page.stem not in modules:
            page.unlink()  # a module that is gone
    return [f"case key {m}: no meaning (a '#:' comment above its dataclass field)" for m in missing] + [
        f"{m}: no docstring" for m in undocumented()
    ]


def _generate(app: Any) -> None:
    from sphinx.util import logging

    log = logging.getLogger(__name__)
    for problem in write_reference(Path(app.srcdir)):
        log.warning(problem, type="ngorgano", subtype="reference")


# --------------------------------------------------------------------------- gallery pictures


def _example_pictures(app: Any) -> None:
    """Each example's thumbnail is the PNG its docstring shows, if that example has been run."""
    gallery = Path(app.srcdir) / "gallery"
    static = Path(app.srcdir) / "_static" / "examples"
    for page in sorted(gallery.glob("*.rst")):
        picture = _picture_of(page.read_text(encoding="utf-8"), static)
        thumb = gallery / "images" / "thumb" / f"sphx_glr_{page.stem}_thumb.png"
        if picture is not None and thumb.parent.is_dir():
            if not thumb.exists() or thumb.read_bytes() != picture.read_bytes():
                shutil.copyfile(picture, thumb)


_IMAGE = re.compile(
    r"^(?P<indent>[ \t]*)\.\. image:: /_static/examples/(?P<name>[\w.-]+\.png)[ \t]*\n"
    r"(?:(?P=indent)[ \t]+:\w+:.*\n)*",
    re.MULTILINE,
)


def _picture_of(text: str, static: Path) -> Path | None:
    for match in _IMAGE.finditer(text):
        if (static / match.group("name")).is_file():
            return static / match.group("name")
    return None


def _hide_missing_pictures(app: Any, docname: str, source: list[str]) -> None:
    """A gallery page's picture of an example not yet run is left out, not a broken image."""
    if not docname.startswith("gallery/"):
        return
    static = Path(app.srcdir) / "_static" / "examples"
    source[0] = _IMAGE.sub(lambda m: m.group(0) if (static / m.group("name")).is_file() else "", source[0])


def _public_alias(app: Any, env: Any, node: Any, contnode: Any) -> Any:
    """``ngorgano.spec.case.Case`` (a signature's annotation, a docstring's reference) links to
    ``ngorgano.Case``, where the names of ``ngorgano.__all__`` are documented."""
    import importlib

    import ngorgano

    target = node.get("reftarget", "")
    if node.get("refdomain") != "py" or not target.startswith("ngorgano."):
        return None
    module, _, name = target.rpartition(".")
    if name not in ngorgano.__all__ or module == "ngorgano":
        return None
    try:
        same = getattr(importlib.import_module(module), name, None) is getattr(ngorgano, name)
    except ImportError:
        return None
    if not same:
        return None
    domain = env.get_domain("py")
    return domain.resolve_xref(
        env, node["refdoc"], app.builder, node["reftype"], f"ngorgano.{name}", node, contnode
    )


def setup(app: Any) -> dict[str, Any]:
    app.connect("missing-reference", _public_alias)
    app.connect("builder-inited", _generate)
    app.connect("builder-inited", _example_pictures, priority=900)  # after sphinx-gallery's
    app.connect("source-read", _hide_missing_pictures)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
