"""The fault corpus's limit: every probe of a ``test_faults_*`` module (a bad input, a hostile
path, a dead scheduler, a full disk) ends within :data:`PROBE_LIMIT` seconds, on CI's
machine as on a laptop; a probe that runs longer is a hang, and fails as one. Probes that
start a process also bound it with their own timeout (``tests/clitools.py``). A slow
verification run kept beside the probes (a growth run to an inward fold) states its own
limit instead."""

from __future__ import annotations

import time

import pytest

#: seconds a fault probe may take (the slowest measured: the full-disk run, about 20 s, and a
#: silent scheduler, about 6 s)
PROBE_LIMIT = 120.0


@pytest.fixture(autouse=True)
def _probe_limit(request):
    start = time.monotonic()
    yield
    if request.node.module.__name__.startswith("test_faults_") and not request.node.get_closest_marker(
        "slow"
    ):
        took = time.monotonic() - start
        assert took < PROBE_LIMIT, f"the probe took {took:.0f} s, beyond the fault corpus's {PROBE_LIMIT:g} s"
