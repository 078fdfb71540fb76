"""A cache of initial meshes, keyed by the geometry section, so a mesh is built once.

``ngorgano check`` and then ``ngorgano run`` of the same case, a sweep over parameters, or a
run started again: all mesh the same geometry. The first builds it and stores it; the others
load it in a fraction of a second. The key is a SHA-256 of everything the mesh depends on:
the geometry kind, every key with its default filled in, ``maxh``, the content of a surface
file, the versions of ngorgano, NGSolve and Netgen. The mesh is stored as NGSolve's own
pickle, which restores it exactly (a Netgen ``.vol`` file rounds the coordinates), so a run
from the cache gives bit for bit the result of a run that meshes.

The cache lives in ``$NGORGANO_MESH_CACHE`` if set (``off`` turns it off), else in
``$XDG_CACHE_HOME/ngorgano/meshes`` or ``~/.cache/ngorgano/meshes``. Delete the directory to
empty it. Only meshes this package wrote are read back: the files are pickles.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
from dataclasses import dataclass
from pathlib import Path

ENV = "NGORGANO_MESH_CACHE"
#: part of every key: raise it when the meshes this package builds change
GENERATION = 2


@dataclass(frozen=True)
class MeshSource:
    """Where a run's first mesh came from: ``"built"`` or ``"cache"``, and how long it took."""

    source: str
    seconds: float
    key: str | None = None

    def describe(self) -> str:
        return (
            f"mesh from the cache in {self.seconds:.2g} s"
            if self.source == "cache"
            else f"meshed in {self.seconds:.3g} s"
        )


def cache_dir() -> Path | None:
    """The cache directory, or ``None`` when the cache is off."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "off", "0", "false", "no") else Path(value)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ngorgano" / "meshes"


def key(kind: str, maxh: float, options: dict) -> str:
    """The cache key of a resolved geometry (kind, full options, maxh)."""
    from importlib.metadata import PackageNotFoundError, version

    data: dict = {"kind": kind, "maxh": repr(float(maxh)), "options": options, "generation": GENERATION}
    file = options.get("file")
    if isinstance(file, str) and file and Path(file).is_file():
        data["file_sha256"] = hashlib.sha256(Path(file).read_bytes()).hexdigest()
    versions = {}
    for pkg in ("ngorgano", "ngsolve", "netgen-mesher"):
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover - an installed package knows its version
            versions[pkg] = "unknown"
    data["versions"] = versions
    text = json.dumps(data, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def load(k: str):
    """The cached mesh of key ``k``, or ``None``."""
    where = cache_dir()
    path = None if where is None else where / f"{k}.pickle"
    if path is None or not path.is_file():
        return None
    try:
        with path.open("rb") as f:
            return pickle.load(f)  # noqa: S301 - files of our own cache
    except Exception:  # a truncated or foreign file: mesh again and replace it
        return None


def store(k: str, mesh) -> None:
    """Keep ``mesh`` under key ``k`` (quietly not, if the directory cannot be written)."""
    where = cache_dir()
    if where is None:
        return
    try:
        where.mkdir(parents=True, exist_ok=True)
        tmp = where / f".{k}.{os.getpid()}.tmp"
        with tmp.open("wb") as f:
            pickle.dump(mesh, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, where / f"{k}.pickle")
    except OSError:
        pass


def timed(build, k: str | None):
    """``build()`` through the cache: the mesh and its :class:`MeshSource`."""
    start = time.perf_counter()
    if k is not None:
        mesh = load(k)
        if mesh is not None:
            return mesh, MeshSource("cache", time.perf_counter() - start, k)
    mesh = build()
    seconds = time.perf_counter() - start
    if k is not None:
        store(k, mesh)
    return mesh, MeshSource("built", seconds, k)
