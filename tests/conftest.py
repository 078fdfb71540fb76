"""Test-session settings: the mesh cache lives in a fresh temporary directory, so the tests
neither read nor fill the user's cache (subprocesses inherit it)."""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_CACHE = tempfile.mkdtemp(prefix="ngorgano-test-meshes-")
os.environ["NGORGANO_MESH_CACHE"] = _CACHE


@pytest.fixture(scope="session", autouse=True)
def _mesh_cache():
    yield
    shutil.rmtree(_CACHE, ignore_errors=True)
