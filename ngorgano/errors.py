"""One hierarchy for every error ngorgano raises.

Each class refines the built-in exception a Python user would expect
(``ValueError`` for bad input, ``RuntimeError`` for failures while running), so
``except ValueError`` keeps working for callers that do not know ngorgano.
Messages name the place (file, key or expression), what was expected and what
was found, e.g. ``species.R.D: must be >= 0, got -1.0``.
"""

from __future__ import annotations


class NgorganoError(Exception):
    """Base class of every error raised by ngorgano.

    A message is one line: line breaks and other control characters that a value quoted in
    it may carry (a ``--set`` value, a name read from a file) are written as escapes.
    """

    def __init__(self, message: object = "", *args: object):
        text = str(message)
        if any(ord(c) < 32 for c in text):
            text = "".join(c.encode("unicode_escape").decode() if ord(c) < 32 else c for c in text)
        super().__init__(text, *args)


class CaseError(NgorganoError, ValueError):
    """The case (file, dictionary or Python objects) is invalid."""


class ExpressionError(CaseError):
    """An expression string cannot be parsed or names something unknown."""


class GeometryError(NgorganoError, RuntimeError):
    """A geometry cannot be built or meshed."""


class NumericalError(NgorganoError, RuntimeError):
    """A run failed numerically (non-finite values, step size below ``dt_min``)."""

    def __init__(self, message: str, *, t: float | None = None, species: str | None = None):
        super().__init__(message)
        self.t = t
        self.species = species


class OutputError(NgorganoError, OSError):
    """The run directory could not be written (disk full, permissions, in use by another run)."""


class MeshQualityError(NumericalError):
    """Elements degraded or inverted and the run cannot continue."""
