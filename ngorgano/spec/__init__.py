"""The case: what a modeller writes.

``case``: the TOML case file read, checked and normalised into a :class:`~ngorgano.Case`
(sections, defaults, ``--set`` overrides, built-in cases, error messages that name the key);
``expressions``: the expression language of reactions, fluxes, initial values and growth
speeds (parser, symbolic derivatives, numpy and NGSolve evaluation).

Depends on nothing else in the package but :mod:`ngorgano.errors`.
"""
