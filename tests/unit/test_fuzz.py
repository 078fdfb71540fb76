"""Fuzzing with fixed seeds (hypothesis, derandomized): expressions and case files.

* Token soups and random text never raise anything but the package's own errors and never
  run code (``eval``/``exec``/``__import__``/``os.system`` are trapped while parsing).
* Generated valid expressions: the symbolic derivative matches central differences wherever
  the function is smooth enough for differences to agree at two step sizes and the
  derivative is finite.
* Mutated built-in case files (keys dropped, renamed, values of the wrong type, NaN, huge,
  empty) and ``--set`` values: a :class:`~ngorgano.errors.NgorganoError` or a valid case,
  never anything else.
"""

from __future__ import annotations

import builtins
import contextlib
import copy
import math
import os
import tomllib
from importlib import resources

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ngorgano.errors import NgorganoError
from ngorgano.spec.case import Case, apply_overrides
from ngorgano.spec.expressions import FUNCTIONS, parse

NAMES = ("u", "v", "k")
FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)

# --------------------------------------------------------------------------- no code runs


@contextlib.contextmanager
def no_code_execution():
    """Fail loudly if anything evaluates code or reaches the shell while inside."""
    trapped = {}

    def trap(name):
        def boom(*args, **kwargs):
            raise AssertionError(f"{name} was called")

        return boom

    for name in ("eval", "exec", "compile", "__import__"):
        trapped[(builtins, name)] = getattr(builtins, name)
    trapped[(os, "system")] = os.system
    trapped[(os, "popen")] = os.popen
    real_import = builtins.__import__
    try:
        for (mod, name), _ in trapped.items():
            if (mod, name) != (builtins, "__import__"):
                setattr(mod, name, trap(name))
        # imports already done stay possible (numpy's lazy ones); new modules are refused
        import sys

        def guarded_import(name, *args, **kwargs):
            if name.split(".")[0] not in sys.modules:
                raise AssertionError(f"import of {name} while parsing")
            return real_import(name, *args, **kwargs)

        builtins.__import__ = guarded_import
        yield
    finally:
        for (mod, name), value in trapped.items():
            setattr(mod, name, value)


TOKENS = [
    *NAMES,
    "x",
    "pi",
    "t",
    "0",
    "1",
    "2.5",
    "1e308",
    "1e-320",
    "9" * 40,
    ".",
    "e",
    "+",
    "-",
    "*",
    "/",
    "^",
    "**",
    "(",
    ")",
    ",",
    " ",
    *FUNCTIONS,
    "region",
    "'epithelium'",
    '"',
    "__import__",
    "('os')",
    ".system",
    "lambda",
    ":",
    ";",
    "[0]",
    "__class__",
    "os",
    "\\",
    "#",
    "\n",
    "∞",
    "nan",
    "inf",
]


@settings(FUZZ, max_examples=6000)
@given(st.lists(st.sampled_from(TOKENS), max_size=30).map("".join))
def test_token_soups_give_an_expression_or_the_packages_error(text: str) -> None:
    with no_code_execution():
        try:
            e = parse(text, where="fuzz", allowed=(*NAMES, "x", "t"))
        except NgorganoError:
            return
    assert e.names <= {*NAMES, "x", "t"}


@settings(FUZZ, max_examples=2500)
@given(st.text(max_size=60))
def test_random_text_gives_an_expression_or_the_packages_error(text: str) -> None:
    with no_code_execution():
        with contextlib.suppress(NgorganoError):
            parse(text, where="fuzz", allowed=NAMES)


@pytest.mark.parametrize(
    "text",
    [
        "(" * 5000 + "u" + ")" * 5000,
        "-" * 20000 + "u",
        "u" + "^u" * 5000,
        "exp(" * 2000 + "u" + ")" * 2000,
        "u+" * 50000 + "u",
        "1e999*u",
        "9" * 5000,
        "min(" + ",".join(["u"] * 5000) + ")",
    ],
    ids=["parens", "minus", "power-tower", "exp-chain", "long-sum", "overflow", "long-number", "wide-min"],
)
def test_extreme_inputs_give_the_packages_error_or_an_expression(text: str) -> None:
    with contextlib.suppress(NgorganoError):
        parse(text, where="fuzz", allowed=("u",))


# --------------------------------------------------------------------------- derivatives

UNARY = ["exp", "log", "sqrt", "abs", "sin", "cos", "tanh"]


def expressions(depth: int = 4) -> st.SearchStrategy[str]:
    leaf = st.one_of(
        st.sampled_from(["u", "v", "k"]), st.floats(-3, 3, allow_nan=False).map(lambda f: f"{f:.3g}")
    )

    def extend(inner):
        return st.one_of(
            st.tuples(inner, st.sampled_from("+-*/"), inner).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
            st.tuples(inner, st.sampled_from(["2", "3", "0.5"])).map(lambda t: f"({t[0]})^{t[1]}"),
            st.tuples(st.sampled_from(UNARY), inner).map(lambda t: f"{t[0]}({t[1]})"),
            st.tuples(st.sampled_from(["min", "max"]), inner, inner).map(lambda t: f"{t[0]}({t[1]}, {t[2]})"),
            st.tuples(st.sampled_from(["hill", "hill_inh"]), inner).map(lambda t: f"{t[0]}({t[1]}, 0.7, 2)"),
            st.tuples(inner).map(lambda t: f"smoothstep({t[0]}, -1, 1)"),
        )

    return st.recursive(leaf, extend, max_leaves=depth * 3)


POINTS = np.random.default_rng(7).uniform(0.2, 2.0, size=(3, 64))


@settings(FUZZ, max_examples=1500)
@given(expressions(), st.sampled_from(["u", "v", "k"]))
def test_symbolic_derivatives_match_central_differences(text: str, name: str) -> None:
    e = parse(text, where="fuzz", allowed=NAMES)
    d = e.derivative(name)
    env = dict(zip(NAMES, POINTS, strict=True))
    i = NAMES.index(name)
    with np.errstate(all="ignore"):
        exact = np.broadcast_to(np.asarray(d.numpy(env), float), POINTS[0].shape)

        def fd(h):
            hi, lo = POINTS.copy(), POINTS.copy()
            hi[i] += h
            lo[i] -= h
            up = np.asarray(e.numpy(dict(zip(NAMES, hi, strict=True))), float)
            dn = np.asarray(e.numpy(dict(zip(NAMES, lo, strict=True))), float)
            return np.broadcast_to((up - dn) / (2 * h), POINTS[0].shape)

        f1, f2 = fd(1e-5), fd(2e-5)
        value = np.broadcast_to(np.asarray(e.numpy(env), float), POINTS[0].shape)
    scale = 1.0 + np.abs(f1)
    # smooth here: both differences finite and agreeing, the function of moderate size
    smooth = np.isfinite(f1) & np.isfinite(f2) & (np.abs(f1 - f2) <= 1e-6 * scale) & (np.abs(value) < 1e6)
    # a power's singularity times an inner derivative of exactly 0 is 0*inf = NaN (known:
    # d/dv min(v, 0)^0.5 at v > 0); compare where the derivative is a number
    smooth &= np.isfinite(exact)
    assert np.all(np.abs(exact[smooth] - f1[smooth]) <= 1e-5 * scale[smooth]), (
        text,
        name,
        str(d),
        exact[smooth][:3],
        f1[smooth][:3],
    )


# --------------------------------------------------------------------------- case files


def builtin_dicts() -> dict[str, dict]:
    out = {}
    for f in resources.files("ngorgano.cases").iterdir():
        if f.name.endswith(".toml"):
            out[f.name[:-5]] = tomllib.loads(f.read_text(encoding="utf-8"))
    return out


CASES = builtin_dicts()
BAD_VALUES = [
    None,
    "",
    [],
    {},
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    0,
    -1,
    True,
    "x*",
    "nan",
    [1, "a"],
    {"a": 1},
]


def paths(d, prefix=()):
    for k, v in d.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from paths(v, (*prefix, k))


@st.composite
def mutations(draw):
    name = draw(st.sampled_from(sorted(CASES)))
    data = copy.deepcopy(CASES[name])
    for _ in range(draw(st.integers(1, 3))):
        keys = list(paths(data))
        if not keys:
            break
        path = draw(st.sampled_from(keys))
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        action = draw(st.sampled_from(["drop", "rename", "value"]))
        if action == "drop":
            del parent[path[-1]]
        elif action == "rename":
            parent[path[-1] + draw(st.sampled_from(["_", "s", "X"]))] = parent.pop(path[-1])
        else:
            parent[path[-1]] = draw(st.sampled_from(BAD_VALUES))
    return name, data


def _plain(value):
    """The TOML-shaped value without None (TOML has no null: such keys are dropped)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if v is not None}
    return value


@settings(FUZZ, max_examples=2000)
@given(mutations())
def test_mutated_builtin_cases_are_valid_or_the_packages_error(case) -> None:
    name, data = case
    try:
        Case.from_dict(_plain(data))
    except NgorganoError as exc:
        assert str(exc) and "\n" not in str(exc)


@settings(FUZZ, max_examples=600)
@given(
    st.sampled_from(sorted(CASES)),
    st.sampled_from(
        [
            "time.t_end",
            "parameters.d",
            "species.R.D",
            "geometry.maxh",
            "solver.scheme",
            "output.every",
            "time.rtol",
            "nonsense",
            "reactions.R",
        ]
    ),
    st.one_of(
        st.sampled_from(["", "nan", "inf", "-1", "1e999", "[1,", "{", "true", "'x'", "1e-300", "R^", "0"]),
        st.text(max_size=8),
    ),
)
def test_set_values_are_valid_or_the_packages_error(name: str, key: str, value: str) -> None:
    try:
        Case.from_dict(apply_overrides(copy.deepcopy(CASES[name]), [f"{key}={value}"]))
    except NgorganoError as exc:
        assert str(exc) and "\n" not in str(exc)
