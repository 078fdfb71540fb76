"""Scheduling of output times and the scheme registry."""

import pytest

from ngorgano.errors import CaseError
from ngorgano.simulation import output_times
from ngorgano.steppers import SCHEMES, get_scheme


def test_output_times_are_exact_decimals_and_end_at_t_end():
    assert output_times(0.1, 0.025) == [0.0, 0.025, 0.05, 0.075, 0.1]
    assert output_times(1.0, 0.3) == [0.0, 0.3, 0.6, 0.9, 1.0]
    assert output_times(0.5, 1.0) == [0.0, 0.5]


def test_registry_lists_schemes_and_rejects_unknown_names():
    assert {"ros2", "imex", "newton"} <= set(SCHEMES)
    assert get_scheme("ros2").order == 2
    with pytest.raises(
        CaseError, match=r"unknown scheme 'ros3'; did you mean 'ros2'\? \(available: ros2, imex, newton\)"
    ):
        get_scheme("ros3")
