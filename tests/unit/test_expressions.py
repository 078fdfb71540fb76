"""Unit tests for ngorgano.spec.expressions: parsing, errors, derivatives, evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ngorgano.errors import ExpressionError
from ngorgano.spec.expressions import Expression, parse

NAMES = ["L", "R", "a", "gamma", "t", "x", "y", "z", "K", "n"]


def ev(text: str, **env: float) -> float:
    return parse(text, where="test", allowed=NAMES).numpy(env)


def expr(text: str) -> Expression:
    return parse(text, where="test", allowed=NAMES)


# ---------------------------------------------------------------------------
# Precedence, associativity, numbers
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("-2^2", -4.0),
        ("-2**2", -4.0),
        ("(-2)^2", 4.0),
        ("2^3^2", 512.0),
        ("2**3**2", 512.0),
        ("(2^3)^2", 64.0),
        ("2*3+4", 10.0),
        ("2+3*4", 14.0),
        ("1/2/4", 0.125),
        ("8-3-2", 3.0),
        ("2^-1", 0.5),
        ("-3*-2", 6.0),
        ("+4", 4.0),
        ("--4", 4.0),
        ("2*(3+4)", 14.0),
        ("  1 +\t2\n* 3 ", 7.0),
        ("2 ^ 3 * 2", 16.0),
    ],
)
def test_precedence_and_associativity(text: str, expected: float) -> None:
    assert ev(text) == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("12", 12.0),
        ("1.5", 1.5),
        (".5", 0.5),
        ("3.", 3.0),
        ("1e-3", 1e-3),
        ("2.5E+4", 25000.0),
        ("1e3", 1000.0),
        ("pi", math.pi),
        ("2*pi", 2 * math.pi),
    ],
)
def test_number_formats(text: str, expected: float) -> None:
    e = expr(text)
    assert e.is_constant()
    assert e.value() == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize("value", [3, 0, -2, 2.5, 1e-3])
def test_toml_numbers_are_accepted(value: float) -> None:
    e = parse(value, where="species.L.initial", allowed=[])
    assert e.is_constant()
    assert e.value() == value


def test_bool_is_rejected() -> None:
    with pytest.raises(ExpressionError, match="expected an expression string or a number"):
        parse(True, where="w", allowed=[])


# ---------------------------------------------------------------------------
# Function values
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("exp(1)", math.e),
        ("log(10)", math.log(10)),
        ("sqrt(2)", math.sqrt(2)),
        ("abs(-3.5)", 3.5),
        ("min(3, 1, 2)", 1.0),
        ("max(3, 1, 2)", 3.0),
        ("min(4, -1)", -1.0),
        ("sin(0.3)", math.sin(0.3)),
        ("cos(0.3)", math.cos(0.3)),
        ("tanh(0.7)", math.tanh(0.7)),
        ("hill(2, 1, 2)", 0.8),
        ("hill(1, 1, 3)", 0.5),
        ("hill(-1, 1, 2)", 0.0),
        ("hill_inh(2, 1, 2)", 0.2),
        ("hill_inh(-1, 1, 2)", 1.0),
        ("hill(3, 2, 1)", 0.6),
        ("smoothstep(0.5, 0, 1)", 0.5),
        ("smoothstep(0.25, 0, 1)", 0.15625),
        ("smoothstep(-1, 0, 1)", 0.0),
        ("smoothstep(2, 0, 1)", 1.0),
        ("smoothstep(3, 2, 4)", 0.5),
        ("tan(0.3)", math.tan(0.3)),
        ("sinh(0.3)", math.sinh(0.3)),
        ("cosh(0.3)", math.cosh(0.3)),
        ("asin(0.3)", math.asin(0.3)),
        ("acos(0.3)", math.acos(0.3)),
        ("atan(0.3)", math.atan(0.3)),
        ("floor(-1.5)", -2.0),
        ("ceil(-1.5)", -1.0),
        ("pow(2, 10)", 1024.0),
        ("ln(10)", math.log(10)),
        ("(1 < 2) + (2 < 1) + (2 <= 2) + (3 >= 4) + (1 == 1) + (1 != 1) + 10*(3 > 2)", 13.0),
        ("piecewise(5, 1 > 2, 6, 2 > 1, 7)", 6.0),
        ("piecewise(5, 1 > 2, 7)", 7.0),
        ("piecewise(5, 3 > 2, 7)", 5.0),
        ("2*1 < 3 - 1", 0.0),
    ],
)
def test_function_values(text: str, expected: float) -> None:
    assert expr(text).value() == pytest.approx(expected, rel=1e-14)


def test_functions_with_variables() -> None:
    assert ev("piecewise(1, x < a, 2, x < y, 3)", x=0.3, a=0.5, y=1.0) == 1.0
    assert ev("piecewise(1, x < a, 2, x < y, 3)", x=0.7, a=0.5, y=1.0) == 2.0
    assert ev("piecewise(1, x < a, 2, x < y, 3)", x=1.0, a=0.5, y=1.0) == 3.0
    assert ev("(x == y)*2 + (x != y)", x=1.0, y=1.0) == 2.0
    assert ev("hill(x, K, n)", x=2.0, K=1.0, n=2.0) == pytest.approx(0.8)
    assert ev("hill_inh(x, K, n)", x=2.0, K=1.0, n=2.0) == pytest.approx(0.2)
    assert ev("smoothstep(x, a, y)", x=0.75, a=0.5, y=1.0) == pytest.approx(0.5)
    assert ev("smoothstep(x, 0, 1)", x=0.0) == 0.0
    assert ev("smoothstep(x, 0, 1)", x=1.0) == 1.0


# ---------------------------------------------------------------------------
# Derivatives
# ---------------------------------------------------------------------------

POINT = {"x": 0.7, "y": 1.3, "z": 0.4, "L": 1.6, "R": 0.9, "a": 0.2, "K": 0.8, "n": 2.5}

DERIVATIVE_CASES = [
    "x^2*y + 3*x - y/x",
    "exp(-x^2)*sin(y) + cos(x*y)",
    "log(x*y + 1) + sqrt(x + y)",
    "tanh(2*x - y)",
    "abs(x - y)",
    "abs(y - x)^3",
    "min(x, y, z)",
    "max(x, y, z)",
    "max(x*y, L - x)",
    "min(x^2, y)",
    "x^y",
    "y^x",
    "2^x",
    "(x + 1)^(y*z)",
    "x^2.5",
    "x^-2",
    "hill(L, K, n)",
    "hill_inh(L, K, n)",
    "hill(x*L, K, 2)",
    "hill_inh(L - x, K, 3)",
    "hill(L, x, y)",
    "smoothstep(x, 0.2, 1)",
    "smoothstep(x*y, a, L)",
    "smoothstep(L, a + x, y + 1)",
    "gamma*(a - R + R^2*L)",
    "(x - y)/(x + y)^2",
    "-x^3 + 1/sqrt(x)",
    "tan(x) + sinh(L) + cosh(R) + atan(y) + asin(a) + acos(n/10)",
    "piecewise(x^2, x < y, L*R, R > a, 3*x) + floor(L) + ceil(x)*L",
    "pow(x, 3)*(L >= 1) + ln(y)",
]


def central_difference(e: Expression, name: str, env: dict[str, float]) -> float:
    h = 1e-6 * max(1.0, abs(env[name]))
    up, down = dict(env), dict(env)
    up[name] += h
    down[name] -= h
    return (e.numpy(up) - e.numpy(down)) / (2 * h)


@pytest.mark.parametrize("text", DERIVATIVE_CASES)
def test_derivative_matches_finite_differences(text: str) -> None:
    e = expr(text)
    env = {**POINT, "gamma": 1.7}
    for name in sorted(e.names | {"t"}):
        d = e.derivative(name)
        exact = d.numpy(env)
        approx = central_difference(e, name, env) if name in env else 0.0
        assert exact == pytest.approx(approx, rel=1e-6, abs=1e-7), (text, name, str(d))


def test_derivative_of_hill_below_zero_is_zero() -> None:
    d = expr("hill(x, 1, 0.5)").derivative("x")
    assert d.numpy({"x": -0.5}) == 0.0
    assert math.isfinite(d.numpy({"x": 0.3}))


def test_derivative_simplification() -> None:
    assert expr("3*x").derivative("y").is_zero()
    assert expr("3").derivative("x").is_zero()
    assert expr("region('tumor')*2").derivative("x").is_zero()
    assert str(expr("3*x").derivative("x")) == "3"
    assert str(expr("x*y").derivative("x")) == "y"
    assert str(expr("x^2").derivative("x")) == "2*x"
    assert str(expr("a*x + 1").derivative("x")) == "a"
    assert str(expr("exp(2*x)").derivative("x")) == "2*exp(2*x)"
    assert str(expr("-x").derivative("x")) == "-1"
    d = expr("x + y").derivative("x")
    assert d.is_constant() and d.value() == 1.0


def test_derivative_is_cached() -> None:
    e = expr("x^2*y")
    assert e.derivative("x") is e.derivative("x")
    assert e.derivative("y") is not e.derivative("x")


def test_second_derivative() -> None:
    e = expr("x^3 + sin(x)")
    d2 = e.derivative("x").derivative("x")
    assert d2.numpy({"x": 0.5}) == pytest.approx(6 * 0.5 - math.sin(0.5))


# ---------------------------------------------------------------------------
# Simplification, substitution, constants, rendering
# ---------------------------------------------------------------------------


def test_simplification_and_constants() -> None:
    assert expr("0*x").is_zero()
    assert expr("x*1 + 0").names == frozenset({"x"})
    assert str(expr("x*1 + 0")) == "x"
    assert expr("2*3 + 1").value() == 7.0
    assert not expr("x - x + 1").is_zero()
    assert expr("x - x").is_zero()
    assert expr("region('a')").regions == frozenset({"a"})
    assert not expr("region('a')").is_constant()
    assert not expr("x").is_constant()


def test_substitute() -> None:
    e = expr("gamma*(a - R + R^2*L)")
    s = e.substitute({"gamma": 2.0, "a": 0.5})
    assert s.names == frozenset({"R", "L"})
    assert s.numpy({"R": 1.0, "L": 2.0}) == pytest.approx(2.0 * (0.5 - 1.0 + 2.0))
    full = s.substitute({"R": 1.0, "L": 2.0})
    assert full.is_constant()
    assert full.value() == pytest.approx(3.0)
    assert e.substitute({"gamma": 0}).is_zero()


def test_value_of_non_constant_raises() -> None:
    with pytest.raises(ExpressionError, match=r"^test: 'x \+ 1' is not constant \(uses x\)$"):
        expr("x + 1").value()


@pytest.mark.parametrize(
    "text",
    [
        "-x^2",
        "(-x)^2",
        "x^y^z",
        "(x^y)^z",
        "x - (y - z)",
        "x/(y*z)",
        "x/y/z",
        "-(x*y) + z",
        "2^-x",
        "min(x, y, -z)*hill(x, K, n) + smoothstep(x, a, y)",
        "x*1e-10 + 1.5e20*y",
        "piecewise(x, y < z, 2, x >= 1, z) + (x == y)*(x != z)",
        "piecewise(x, y, z) - (x + 1 <= y - 1)",
        "ln(x) + pow(x, y) + floor(x)/ceil(y) + tan(x)",
    ],
)
def test_str_roundtrip(text: str) -> None:
    e = expr(text)
    again = expr(str(e))
    assert again == e
    env = {**POINT, "z": 0.6}
    assert again.numpy(env) == pytest.approx(e.numpy(env), rel=1e-14)


def test_text_and_where() -> None:
    e = parse("gamma*(a - R)", where="reactions.R", allowed=NAMES)
    assert e.text == "gamma*(a - R)"
    assert e.where == "reactions.R"
    assert e.names == frozenset({"gamma", "a", "R"})
    assert hash(e) == hash(expr("gamma * (a-R)"))


# ---------------------------------------------------------------------------
# Error messages
# ---------------------------------------------------------------------------

ALLOWED = ["L", "R", "a", "gamma", "t", "x", "y", "z"]


def message(text: str, allowed: list[str] = ALLOWED) -> str:
    with pytest.raises(ExpressionError) as info:
        parse(text, where="reactions.R", allowed=allowed)
    return str(info.value)


def test_unknown_name_message() -> None:
    assert message("gama*(a - R)") == (
        "reactions.R: unknown name 'gama' in 'gama*(a - R)'; did you mean 'gamma'? "
        "allowed: L, R, a, gamma, t, x, y, z"
    )


def test_unknown_names_message() -> None:
    assert message("gama*qqq + 0*bet", allowed=["gamma", "beta"]) == (
        "reactions.R: unknown names 'bet', 'gama', 'qqq' in 'gama*qqq + 0*bet'; "
        "did you mean 'beta' for 'bet', 'gamma' for 'gama'? allowed: beta, gamma"
    )
    assert message("q", allowed=[]) == "reactions.R: unknown name 'q' in 'q'; allowed: (none)"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "gamma*(a - R",
            "reactions.R: expected ')' at column 12 in 'gamma*(a - R', found end of expression",
        ),
        (
            "1 + * 2",
            (
                "reactions.R: expected a number, name, function call or '(' at column 4 "
                "in '1 + * 2', found '*'"
            ),
        ),
        (
            "x y",
            ("reactions.R: expected an operator or end of expression at column 2 in 'x y', found name 'y'"),
        ),
        (
            "max(x y)",
            "reactions.R: expected ',' or ')' at column 6 in 'max(x y)', found name 'y'",
        ),
        (
            "",
            "reactions.R: expected a number, name, function call or '(' at column 0 in '', found end of expression",
        ),
        (
            "x)",
            "reactions.R: expected an operator or end of expression at column 1 in 'x)', found ')'",
        ),
        ("2x", "reactions.R: malformed number '2x' at column 0 in '2x'"),
        ("1.2.3", "reactions.R: malformed number '1.2.3' at column 0 in '1.2.3'"),
        (
            "exp(x, y)",
            "reactions.R: exp() takes 1 argument, got 2 at column 0 in 'exp(x, y)'",
        ),
        (
            "min(x)",
            "reactions.R: min() takes 2 or more arguments, got 1 at column 0 in 'min(x)'",
        ),
        (
            "hill(x, 1)",
            "reactions.R: hill() takes 3 arguments, got 2 at column 0 in 'hill(x, 1)'",
        ),
        (
            "1 + exp",
            "reactions.R: function 'exp' must be called with arguments at column 4 in '1 + exp'",
        ),
        ("x + 'ab", 'reactions.R: unterminated string at column 4 in "x + \'ab"'),
    ],
)
def test_syntax_error_messages(text: str, expected: str) -> None:
    assert message(text) == expected


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("__import__('os')", r"unknown function '__import__' at column 0"),
        ("__import__('os').system('ls')", r"unknown function '__import__'"),
        (
            "a.b",
            r"unexpected character '\.' at column 1 in 'a\.b' \(attribute access is not allowed\)",
        ),
        ("x.__class__", r"unexpected character '\.'"),
        ("a[0]", r"unexpected character '\[' at column 1 .*indexing is not allowed"),
        (
            "x if y else z",
            r"expected an operator or end of expression at column 2 .* found keyword 'if'",
        ),
        ("lambda: x", r"keyword 'lambda' is not allowed at column 0"),
        ("x < y < z", r"comparisons do not chain: '<' at column 6 .*write min\(a < b, b < c\)"),
        ("x = y", r"unexpected character '=' at column 2 .*assignments are not allowed; compare with =="),
        ("!x", r"unexpected character '!' at column 0 .*write != for 'not equal' and 1 - c for 'not c'"),
        ("piecewise(1, x)", r"piecewise\(\) takes value, condition pairs .* got 2"),
        ("piecewise(1, x, 2, y)", r"piecewise\(\) .*\(3, 5, 7, ... arguments\), got 4"),
        ("pow(x)", r"pow\(\) takes 2 arguments, got 1"),
        ("not x", r"keyword 'not' is not allowed"),
        (
            "qq(x)",
            r"unknown function 'qq' at column 0 in 'qq\(x\)'; allowed functions: abs, acos, asin, atan, ceil, cos, cosh,",
        ),
        ("expp(x)", r"unknown function 'expp' .*; did you mean 'exp'\?"),
        ("x(2)", r"unknown function 'x'"),
        (
            "region(x)",
            r"expected a quoted region name as in region\(\"name\"\) at column 7 .*found name 'x'",
        ),
        ("region('a', 'b')", r"expected '\)' at column 10"),
        ("region('')", r"empty region name"),
        ("region", r"region must be called"),
        ("x + 'a'", r"string 'a' is not allowed at column 4 .*only allowed in region"),
        ("exp('a')", r"string 'a' is not allowed"),
        ("x @ y", r"unexpected character '@'"),
        ("x; y", r"unexpected character ';'"),
        ("1e400", r"number '1e400' is too large"),
        ("x = 1", r"unexpected character '='"),
    ],
)
def test_rejected_inputs(text: str, pattern: str) -> None:
    with pytest.raises(ExpressionError, match=pattern):
        parse(text, where="reactions.R", allowed=ALLOWED)


def test_too_deep_nesting_is_an_expression_error() -> None:
    with pytest.raises(ExpressionError, match="too deeply nested"):
        expr("(" * 400 + "x" + ")" * 400)
    with pytest.raises(ExpressionError, match="too deeply nested"):
        expr("+".join(["x"] * 300))


def test_missing_values_in_numpy() -> None:
    with pytest.raises(ExpressionError, match=r"^test: no value for name 'y' in 'x\*y'$"):
        expr("x*y").numpy({"x": 1.0})
    with pytest.raises(ExpressionError, match=r"no value for region 'tumor'"):
        expr("region('tumor')").numpy({})


# ---------------------------------------------------------------------------
# numpy evaluation
# ---------------------------------------------------------------------------


def test_numpy_scalars_stay_scalars() -> None:
    e = expr("hill(x, K, n) + max(x, y)*abs(y - 2) + smoothstep(x, 0, 1)")
    out = e.numpy({"x": 0.5, "y": 1.0, "K": 1.0, "n": 2.0})
    assert isinstance(out, float)
    assert out == pytest.approx(0.2 + 1.0 + 0.5)
    assert isinstance(expr("3").numpy({}), float)
    assert isinstance(e.derivative("x").numpy({"x": 0.5, "y": 1.0, "K": 1.0, "n": 2.0}), float)


def test_numpy_arrays() -> None:
    x = np.linspace(-1.0, 2.0, 7)
    y = np.full(7, 0.5)
    e = expr("hill(x, 1, 2) + min(x, y) - smoothstep(x, 0, 1)*y + x^2")
    xp = np.maximum(x, 0)
    u = np.clip(x, 0, 1)
    expected = xp**2 / (xp**2 + 1) + np.minimum(x, y) - (3 * u**2 - 2 * u**3) * y + x**2
    np.testing.assert_allclose(e.numpy({"x": x, "y": y}), expected, rtol=1e-14)
    # mixed scalars and arrays, integer arrays, lists
    np.testing.assert_allclose(expr("x*y").numpy({"x": x, "y": 2.0}), 2 * x)
    np.testing.assert_allclose(expr("x^y").numpy({"x": np.array([2, 3]), "y": -1}), [0.5, 1 / 3])
    # constants are broadcast to the shape of the arrays given
    const = expr("2.5").numpy({"x": x})
    assert isinstance(const, np.ndarray) and const.shape == x.shape and np.all(const == 2.5)


def test_numpy_regions() -> None:
    mask = np.array([0.0, 1.0, 1.0, 0.0])
    x = np.arange(4.0)
    e = expr('1 + 2*region("tumor")*x')
    np.testing.assert_allclose(e.numpy({"x": x}, {"tumor": mask}), [1.0, 3.0, 5.0, 1.0])


def test_numpy_invalid_values_become_inf_and_nan() -> None:
    e = expr("1/x + log(y)")
    with np.errstate(all="raise"):  # evaluation must silence numpy itself
        out = e.numpy({"x": np.array([0.0, 1.0]), "y": np.array([1.0, -1.0])})
        assert np.isinf(out[0]) and np.isnan(out[1])
        assert math.isinf(e.numpy({"x": 0.0, "y": 1.0}))
        assert math.isnan(expr("sqrt(x)").numpy({"x": -1.0}))
        assert math.isnan(expr("x^0.5").numpy({"x": -1.0}))
    assert math.isinf(expr("1/0").value())


# ---------------------------------------------------------------------------
# NGSolve coefficient functions agree with numpy
# ---------------------------------------------------------------------------

CF_CASES = [
    "x^2*y + 3*x - y/(z + 1)",
    "exp(-x^2)*sin(y) + cos(x*y) + tanh(3*x - 2)",
    "log(x + 1) + sqrt(y) + abs(x - y)",
    "min(x, y, z) + max(x, y)",
    "hill(x, 0.5, 2) + hill_inh(y, K, n)",
    "smoothstep(x, 0.2, 0.6) + smoothstep(z, y, 0.9)",
    "x^y + 2^z + (x + 1)^-1.5",
    "tanh(40*x) - tanh(-40*y)",
    "2*region('core')*x + 1",
    "3",
    "tan(x) + sinh(y) + cosh(z) + asin(x) + acos(y) + atan(z) + floor(4*x) + ceil(3*y)",
    "piecewise(x, y < 0.5, 2*z, x >= 0.3, -1) + (x > y) + (x <= z) + (x == 0.5) + (y != 0.5)",
]


@pytest.fixture(scope="module")
def mesh():
    ngs = pytest.importorskip("ngsolve")
    return ngs.Mesh(ngs.unit_cube.GenerateMesh(maxh=0.5))


POINTS = [(0.3, 0.4, 0.5), (0.1, 0.9, 0.2), (0.75, 0.25, 0.8), (0.5, 0.5, 0.05)]


@pytest.mark.parametrize("text", CF_CASES)
def test_coefficient_matches_numpy(mesh, text: str) -> None:
    import ngsolve as ngs

    e = expr(text)
    cf_env = {"x": ngs.x, "y": ngs.y, "z": ngs.z, "K": 0.7, "n": 3}
    core = ngs.IfPos(ngs.x - 0.5, 1.0, 0.0)
    exprs = [e] + [e.derivative(name) for name in ("x", "y", "z")]
    for item in exprs:
        cf = item.coefficient(cf_env, {"core": core})
        for px, py, pz in POINTS:
            env = {"x": px, "y": py, "z": pz, "K": 0.7, "n": 3.0}
            reg = {"core": 1.0 if px > 0.5 else 0.0}
            expected = item.numpy(env, reg)
            assert cf(mesh(px, py, pz)) == pytest.approx(expected, rel=1e-12, abs=1e-12), (
                str(item),
                (px, py, pz),
            )


def test_coefficient_with_trial_function(mesh) -> None:
    import ngsolve as ngs

    fes = ngs.H1(mesh, order=1)
    u, v = fes.TnT()
    e = expr("hill(x, 0.5, 2)*exp(-y) + abs(x)*tanh(x)")
    form = ngs.BilinearForm(fes)
    form += e.coefficient({"x": u, "y": ngs.y}) * v * ngs.dx
    form += e.derivative("x").coefficient({"x": u, "y": ngs.y}) * v * ngs.dx
    gf = ngs.GridFunction(fes)
    gf.Set(ngs.x)
    form.AssembleLinearization(gf.vec)
    assert form.mat.nze > 0


@pytest.mark.parametrize(("text", "slope"), [("x^2", 0.0), ("hill(x, 0.5, 2)", 0.0), ("x^3 + 2*x", 2.0)])
def test_the_linearization_of_a_whole_power_at_zero_is_its_derivative(mesh, text: str, slope: float) -> None:
    """NGSolve differentiates pow(u, n) to NaN at u = 0; a whole power is a product instead,
    so the Newton scheme's Jacobian is finite where a species is zero (limb_network's
    coupled matrix was NaN, and its LU failed as singular)."""
    import ngsolve as ngs

    fes = ngs.H1(mesh, order=1)
    u, v = fes.TnT()
    form = ngs.BilinearForm(fes)
    form += expr(text).coefficient({"x": u}) * v * ngs.dx
    gf = ngs.GridFunction(fes)  # the unknown is 0 everywhere
    form.AssembleLinearization(gf.vec)
    mass = ngs.BilinearForm(u * v * ngs.dx).Assemble()
    values = form.mat.AsVector().FV().NumPy()
    assert np.isfinite(values).all()
    assert values == pytest.approx(slope * mass.mat.AsVector().FV().NumPy(), abs=1e-14)


def test_coefficient_missing_name_raises(mesh) -> None:
    with pytest.raises(ExpressionError, match="no value for name 'y'"):
        expr("x + y").coefficient({"x": 1.0})


# ---------------------------------------------------------------------------- noise

COORDS = ("X0", "Y0", "Z0", "x", "L")


def noise_at(text: str, points: np.ndarray, seed: int = 0) -> np.ndarray:
    e = parse(text, where="test", allowed=COORDS).seeded(seed)
    return e.numpy({"X0": points[:, 0], "Y0": points[:, 1], "Z0": points[:, 2]})


def test_noise_is_uniform_in_minus_one_one_with_its_correlation_length():
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 4, (200_000, 3))
    v = noise_at("noise(0.1)", p)
    assert -1 < v.min() and v.max() < 1
    # uniform on (-1, 1): mean 0, standard deviation 1/sqrt(3), flat histogram
    assert abs(v.mean()) < 0.02
    assert v.std() == pytest.approx(1 / math.sqrt(3), rel=0.03)
    hist, _ = np.histogram(v, bins=10, range=(-1, 1))
    assert hist.min() > 0.85 * hist.mean() and hist.max() < 1.15 * hist.mean()
    # correlation of the Gaussian field exp(-r²/2ℓ²) = 0.61 at r = ℓ, 0.011 at r = 3ℓ (of
    # its erf image a little less); one field of 256 random modes adds a sampling error of
    # about 1/sqrt(256) (seeds 0-4: -0.065 to 0.060 at 3ℓ and 5ℓ)
    near = noise_at("noise(0.1)", p + [0.1, 0, 0])
    far = noise_at("noise(0.1)", p + [0, 0.3, 0])
    assert np.corrcoef(v, near)[0, 1] == pytest.approx(0.59, abs=0.05)
    assert abs(np.corrcoef(v, far)[0, 1]) < 0.1


def test_noise_is_reproducible_and_seeded():
    p = np.array([[0.1, 0.2, 0.3], [1.0, -2.0, 0.5]])
    a = noise_at("noise(0.2)", p)
    # the same point gives the same value, alone or among others (any mesh)
    assert noise_at("noise(0.2)", p[1:])[0] == a[1]
    np.testing.assert_array_equal(noise_at("noise(0.2)", p), a)
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 3, (50_000, 3))
    base = noise_at("noise(0.1)", q)
    for other in (noise_at("noise(0.1)", q, seed=1), noise_at("noise(0.1, 1)", q)):
        assert abs(np.corrcoef(base, other)[0, 1]) < 0.1
    # no dependence on species: its derivative is 0, so it costs nothing in Jacobians
    assert (
        parse("L*noise(0.1)", where="t", allowed=COORDS).derivative("L").text
        == "noise(0.1, 0, X0, Y0, Z0, 0)"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("noise()", "expected a number, name, function call or '(' at column 6 in 'noise()', found ')'"),
        ("noise(1, 2, 3)", "noise() takes 1 or 2 arguments (length, stream), got 3"),
    ],
)
def test_noise_call_errors(text: str, message: str) -> None:
    with pytest.raises(ExpressionError) as err:
        parse(text, where="test", allowed=COORDS)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("noise(0)", "noise(length): expected a length > 0, got 0"),
        ("noise(x)", "noise(length, stream): length must be a number or a parameter"),
        ("noise(1, 0.5)", "noise(length, stream): expected a whole number >= 0 as stream, got 0.5"),
    ],
)
def test_noise_argument_errors(text: str, message: str) -> None:
    p = np.zeros((3, 3))
    with pytest.raises(ExpressionError) as err:
        parse(text, where="test", allowed=COORDS).numpy(
            {"X0": p[:, 0], "Y0": p[:, 1], "Z0": p[:, 2], "x": p[:, 0]}
        )
    assert str(err.value) == message
