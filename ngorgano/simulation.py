"""The time loop: scheduling, step-size control, failures; observers do all output.

Step-size control
-----------------
A scheme returns a local error estimate :math:`e`; the step is accepted when

.. math:: \\|e\\| = \\Big(\\frac{1}{N}\\sum_{i,v}
          \\Big(\\frac{e_{i,v}}{\\mathrm{atol} + \\mathrm{rtol}\\,\\max(|u_{i,v}|, |\\hat u_{i,v}|)}\\Big)^2\\Big)^{1/2} \\le 1

and the next step is :math:`h\\,\\min(5, \\max(0.2, 0.9\\|e\\|^{-1/2}))`. Step sizes are
kept on a geometric ladder (ratio :math:`2^{1/4}`) and grow only by at least 25%, and each
output interval is split into equal steps, so the step lands exactly on every output
time and the same few step sizes recur: factorized matrices are reused instead of
rebuilt after every small change. Model time is computed as ``t_start + j*h`` inside an
interval, never accumulated over the whole run.
"""

from __future__ import annotations

import math
import time as _clock
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from . import remesh as _remesh
from .case import Case
from .discretization import Discretization
from .errors import CaseError, GeometryError, MeshQualityError, NgorganoError, NumericalError
from .geometry import build_mesh, build_mesh_timed, element_quality, mesh_size, summarize, triangle_areas
from .growth import Growth, make_growth
from .meshcache import MeshSource
from .model import Model, build_model
from .stability import ModeLimiter
from .steppers import Scheme, StepResult, get_scheme
from .threads import parallel

LADDER = 2.0**0.25


#: a fresh mesh whose worst element is already below ``remesh.min_quality`` is remeshed
#: again only when it falls below this fraction of its quality at creation
FRESH_MARGIN = 0.8


def _ladder_floor(h: float) -> float:
    return LADDER ** math.floor(math.log(h, LADDER) + 1e-9)


def output_times(t_end: float, every: float) -> list[float]:
    """0, every, 2*every, ... and t_end, each the decimal k*every (3*0.025 is 0.075)."""
    n = int(math.floor(t_end / every * (1 + 1e-12)))
    step = Fraction(repr(every))
    times = [float(k * step) for k in range(n + 1)]
    if t_end - times[-1] > 1e-9 * every:
        times.append(t_end)
    else:
        times[-1] = t_end
    return times


@dataclass
class Stats:
    """Counters of one run."""

    accepted: int = 0
    rejected: int = 0
    remeshes: int = 0
    clips: int = 0  # accepted steps in which a species had negative values clipped
    clipped: float = 0.0  # largest negative value clipped
    mode_limited: int = 0  # accepted steps shortened to resolve growing modes
    wall_start: float = field(default_factory=_clock.time)


class Observer:
    """Base class of everything that watches a run (files, progress). Never changes state."""

    def start(self, sim: Simulation) -> None:
        """Before the first step."""

    def frame(self, sim: Simulation) -> None:
        """At every output time, including t = 0 and t_end."""

    def step(self, sim: Simulation) -> None:
        """After every accepted step."""

    def finish(self, sim: Simulation, status: str, message: str | None) -> None:
        """At the end, with ``status`` ``completed`` or ``failed``."""


class Simulation:
    """A case on its mesh, advanced in time by a registered scheme.

    Parameters
    ----------
    case
        The validated case.
    mesh
        Optional prebuilt NGSolve mesh; by default it is built from ``case.geometry``.
    observers
        Called at start, at output times, after steps and at the end.

    Examples
    --------
    >>> from ngorgano import load_case, Simulation
    >>> sim = Simulation(load_case("turing_sphere", ["time.t_end=0.01"]))  # doctest: +SKIP
    >>> sim.run()                                                          # doctest: +SKIP
    """

    def __init__(self, case: Case, mesh=None, observers: Iterable[Observer] = ()):
        self.case = case
        supplied = mesh
        #: where the first mesh came from (None: the caller's)
        self.mesh_source: MeshSource | None = None
        if mesh is None:
            mesh, self.mesh_source = build_mesh_timed(case.geometry)
        elif case.growth.kind is not None:  # the run moves its mesh: leave the caller's alone
            import ngsolve as ngs

            mesh = ngs.Mesh(mesh.ngmesh.Copy())
        self.mesh = mesh
        self.model: Model = build_model(
            case, tuple(self.mesh.GetBoundaries()), tuple(self.mesh.GetMaterials())
        )
        self.observers = list(observers)
        self.names = self.model.names
        self.t = 0.0
        self.dt = 0.0
        self.stats = Stats()
        self.remesh_events: list[_remesh.RemeshEvent] = []
        self._setup(case)
        self.u = self.initial_state()
        # mesh (= tissue) velocity: at t = 0 that of the growth law, then that of the last step
        self.velocity = (
            np.zeros((self.disc.nv, 3)) if self.growth is None else self.growth.velocity(0.0, self.u)
        )
        self._segment = (0.0, 0.0, 0)  # (start, h, steps) of the current run of equal steps
        self._h_target: float | None = None  # the step-size controller's next step
        self._resumed = False  # continues from a checkpoint: its frame is already written
        self._measure()
        r = case.remesh
        # remeshing: the size cap, the boundary resolution to restore (each mesh's own
        # edges as made), the quality that triggers it
        self._remesh_on = self.growth is not None and r.enabled
        self.threshold = r.min_quality
        if self.growth is not None:
            if case.geometry.maxh is not None or supplied is None:
                self._maxh = mesh_size(case.geometry)
            else:  # a mesh from the caller: its own boundary sizes
                self._maxh = float(_remesh.boundary_sizes(self.mesh, np.inf).max())
            self._sizes = np.full(self.mesh.ngmesh.GetNFaceDescriptors(), self._maxh)
            self._base_sizes = self._made_sizes()
            self._folds = _remesh.has_folds(self.mesh)
        self._due = False

    def _setup(self, case: Case) -> None:
        """Discretization, scheme and growth law on the current mesh."""
        scheme_cls = get_scheme(case.solver.scheme)
        self.disc = Discretization(self.mesh, self.model, linear=case.solver.linear)
        self.scheme: Scheme = scheme_cls(self.disc)
        self.growth: Growth | None = make_growth(case, self.disc)
        tt = case.time
        resolve = tt.adaptive and tt.resolve_instabilities
        self.limiter = ModeLimiter(self.scheme, tt) if resolve else None
        if self.growth is not None and not self.scheme.moving:
            raise CaseError(
                f"solver.scheme: '{case.solver.scheme}' cannot run on a growing domain "
                f"(growth.kind = '{case.growth.kind}'); use ros2 or imex"
            )
        self._slope: np.ndarray | None = None  # du/dt of the last step, to extrapolate the species
        self._orientation = np.sign(self.disc.signed_volumes)
        # each boundary's area as made (for remesh.max_stretch)
        self._areas_made = self._boundary_areas(self.disc.points)
        self._active_count = np.array([self.disc.nv - len(x) for x in self.disc.inactive], float)

    def _measure(self, quality: np.ndarray | None = None) -> None:
        """Volume, boundary area and worst element quality of the current mesh."""
        self.volume = float(self.disc.mass.sum())
        self.area = float(sum(summarize_boundary_area(self.disc).values()))
        if quality is None:
            quality = element_quality(self.disc.points, self.disc.tets)
        self.min_quality = float(quality.min())

    def initial_state(self) -> np.ndarray:
        """Initial vertex values (ns, nv) from the case's expressions and Dirichlet data."""
        env = self.disc.env(0.0)
        u = np.empty((len(self.names), self.disc.nv))
        for i, sp in enumerate(self.model.species):
            with np.errstate(all="ignore"):
                regions = self.disc.region_weights(i) if sp.initial.regions else None
                u[i] = sp.initial.numpy(env, regions)
            if len(self.disc.dirichlet[i][0]):
                u[i, self.disc.dirichlet[i][0]] = self.disc.dirichlet_values(i, 0.0)
            if not np.all(np.isfinite(u[i])):
                raise CaseError(
                    f"{self.case.source or 'case'}: species.{sp.name}.initial: expected finite values, "
                    f"got NaN or inf at some vertices from '{self.case.initial[sp.name].text}'"
                )
        return u

    # ------------------------------------------------------------------ queries

    def field(self, name: str) -> np.ndarray:
        """Current vertex values of a species (0 outside the domain of a restricted species)."""
        return self.u[self.names.index(name)]

    def output_field(self, name: str) -> np.ndarray:
        """Vertex values as written to frames: NaN where a restricted species is undefined."""
        i = self.names.index(name)
        inactive = self.disc.inactive[i]
        if len(inactive) == 0:
            return self.u[i]
        out = self.u[i].copy()
        out[inactive] = np.nan
        return out

    def masses(self) -> dict[str, float]:
        """∫ X dx of every species."""
        return dict(zip(self.names, (float(m) for m in self.disc.integrate(self.u)), strict=True))

    # ------------------------------------------------------------------ loop

    def _error_norm(self, err: np.ndarray, u: np.ndarray, u_new: np.ndarray) -> tuple[float, int]:
        tt = self.case.time
        scale = tt.atol + tt.rtol * np.maximum(np.abs(u), np.abs(u_new))
        ratio2 = (err / scale) ** 2
        # mean over the vertices where each species lives
        per_species = ratio2.sum(axis=1) / self._active_count
        return float(math.sqrt(per_species.mean())), int(np.argmax(per_species))

    def _clip_negative(self, u: np.ndarray) -> None:
        r"""Set negative values to 0 and rescale the species to its mass before the clip.

        Neither the schemes nor P1 diffusion on meshes with obtuse dihedral angles are
        positivity preserving for nonlinear stiff kinetics: with binding at k⁺ = 2·10⁴ and
        dt = 0.01 a ROS2 step can undershoot zero by a few percent of the complex's range
        (P1 diffusion alone, by about 10⁻⁵). The fix keeps :math:`\int X_i\,dx` of every
        species, hence every conserved linear combination, exactly; it changes nothing
        while the solution is non-negative. A species whose mass is not positive is left
        alone (it is not a concentration: set ``[solver] positive = false`` for signed
        fields).
        """
        for i in np.flatnonzero((u < 0).any(axis=1)):
            fixed = self.disc.dirichlet[i][0]
            row = u[i]
            neg = row < 0
            neg[fixed] = False
            if not neg.any():
                continue
            m = self.disc.species_mass[i]
            free = np.ones(len(row), bool)
            free[fixed] = False
            before = float(m[free] @ row[free])
            if before <= 0:
                continue
            self.stats.clipped = max(self.stats.clipped, float(-row[neg].min()))
            row[neg] = 0.0
            row[free] *= before / float(m[free] @ row[free])
            self.stats.clips += 1

    def run(self) -> None:
        """Advance to ``t_end``, calling the observers; raise :class:`NumericalError` on failure."""
        for obs in self.observers:
            obs.start(self)
        try:
            self._loop()
        except NgorganoError as exc:
            for obs in self.observers:
                obs.finish(self, "failed", str(exc))
            raise
        except KeyboardInterrupt as exc:  # Ctrl-C, or a signal the caller turned into one
            why = f" ({exc})" if str(exc) else ""
            for obs in self.observers:
                obs.finish(self, "failed", f"interrupted{why} at t = {self.t:.6g}")
            raise
        for obs in self.observers:
            obs.finish(self, "completed", None)

    def _loop(self) -> None:
        # Long on purpose: the time loop: step-size control, the growing-mode limit, acceptance and
        # rejection share their state, and splitting it would pass that state around.
        tt = self.case.time
        every = self.case.output_every
        times = output_times(tt.t_end, every)
        dt_max = tt.dt_max if tt.dt_max is not None else every
        dt_min = tt.dt_min if tt.dt_min is not None else 1e-10 * tt.t_end
        h_target = self._h_target
        if h_target is None:
            h_target = tt.dt if tt.dt is not None else min(every, tt.t_end) / 100
            if tt.adaptive:
                h_target = min(_ladder_floor(h_target), dt_max)
        if not self._resumed:
            for obs in self.observers:
                obs.frame(self)
        for t_out in times[1:]:
            if t_out <= self.t + 1e-12 * max(1.0, abs(t_out)):  # written before a resume
                continue
            while True:
                self._h_target = h_target
                remaining = t_out - self.t
                if remaining <= 1e-12 * max(1.0, abs(t_out)):
                    break
                h_try, self.scheme.variant = h_target, 0
                if self.limiter is not None:  # resolve the growing modes of the state
                    h_try, self.scheme.variant = self.limiter.limit(self.t, self.u, h_target, LADDER)
                n = max(1, math.ceil(remaining / h_try * (1 - 1e-9)))
                h = remaining / n
                x_old = self.disc.points
                try:
                    with parallel(), np.errstate(all="ignore"):  # non-finite values are checked below
                        result, geo_norm = self._attempt(h)
                except np.linalg.LinAlgError:  # a singular stage matrix: the step is too large
                    result, geo_norm = StepResult(self.u, None, converged=False), 0.0
                except NumericalError as exc:  # e.g. a linear solve that did not converge: say when
                    if exc.t is not None:
                        raise
                    raise NumericalError(f"t = {self.t:.6g}: {exc}", t=self.t, species=exc.species) from None
                finite = np.isfinite(result.u).all(axis=1)
                bad = None if finite.all() else self.names[int(np.argmin(finite))]
                if not tt.adaptive:
                    if bad is not None or not result.converged:
                        raise NumericalError(
                            f"t = {self.t:.6g}: {_failure(bad)} with the fixed step dt = {h:.3g}; "
                            "try a smaller time.dt or time.adaptive = true",
                            t=self.t,
                            species=bad,
                        )
                    self._accept(h, result.u, t_out if n == 1 else None, x_old)
                    continue
                if bad is not None or not result.converged:
                    norm, worst = math.inf, self.names.index(bad) if bad else 0
                elif result.error is None:
                    norm, worst = max(0.5, geo_norm), 0
                else:
                    norm, worst = self._error_norm(result.error, self.u, result.u)
                    norm = max(norm, geo_norm)
                if norm <= 1.0:
                    self.stats.mode_limited += h_try < h_target
                    self._accept(h, result.u, t_out if n == 1 else None, x_old)
                    fac = 5.0 if norm == 0 else min(5.0, 0.9 * norm**-0.5)
                    proposal = min(h * fac, dt_max)
                    if proposal >= 1.25 * h_target or proposal < h:
                        h_target = min(_ladder_floor(proposal), dt_max)
                    continue
                self.stats.rejected += 1
                if self.growth is not None:
                    self._move_to(x_old)
                fac = 0.25 if not math.isfinite(norm) else max(0.2, 0.9 * norm**-0.5)
                h_target = _ladder_floor(h * fac)
                if h_target < dt_min:
                    why = (
                        _failure(bad)
                        if bad or not result.converged
                        else f"the local error is dominated by species '{self.names[worst]}'"
                    )
                    raise NumericalError(
                        f"t = {self.t:.6g}: step size fell below dt_min = {dt_min:.3g}; {why}",
                        t=self.t,
                        species=self.names[worst] if not bad else bad,
                    )
            self.t = t_out
            for obs in self.observers:
                obs.frame(self)

    def _attempt(self, h: float) -> tuple[StepResult, float]:
        """One step; on a growing domain the mesh moves first. Returns the result and the
        position error relative to its tolerance (``rtol`` times the domain's diameter)."""
        if self.growth is None:
            return self.scheme.step(self.t, h, self.u), 0.0
        moved = self.scheme.before_move(self.t, self.u)
        u_end = self.u if self._slope is None else self.u + h * self._slope
        x_new, err_x = self.growth.advance(self.t, h, self.u, u_end)
        if not np.isfinite(x_new).all():
            return StepResult(self.u, None, converged=False), math.inf
        self._move_to(x_new)
        if np.any(np.sign(self.disc.signed_volumes) != self._orientation):  # an element inverted
            return StepResult(self.u, None, converged=False), math.inf
        geo = float(np.abs(err_x).max()) / (self.case.time.rtol * self.growth.length)
        return self.scheme.step(self.t, h, self.u, moved), geo

    def _move_to(self, points: np.ndarray) -> None:
        self.disc.set_points(points)
        self.scheme.kinetics.refresh()

    def _accept(self, h: float, u_new: np.ndarray, t_land: float | None, x_old: np.ndarray) -> None:
        if self.growth is not None:
            self._accept_geometry(h, u_new, x_old)
        self.scheme.accepted(self.t, h, self.u, u_new)
        if self.case.solver.positive:
            self._clip_negative(u_new)
        self.u = u_new
        t0, h0, j = self._segment
        if h != h0:  # a new run of equal steps starts here
            t0, h0, j = self.t, h, 0
        j += 1
        self._segment = (t0, h0, j)
        self.t = t_land if t_land is not None else t0 + j * h0
        self.dt = h
        self.stats.accepted += 1
        if self._due:
            self.remesh()
        for obs in self.observers:
            obs.step(self)

    def _accept_geometry(self, h: float, u_new: np.ndarray, x_old: np.ndarray) -> None:
        """Book-keeping of an accepted step on a growing domain; flag a remesh when an
        element degrades below the threshold (or stop if remeshing is off)."""
        x = self.disc.points
        quality = element_quality(x, self.disc.tets)
        worst = float(quality.min())
        if worst < self.threshold and not self._remesh_on:
            self._move_to(x_old)
            raise MeshQualityError(
                f"t = {self.t + h:.6g}: the worst element quality fell to {worst:.3g}, below "
                f"remesh.min_quality = {self.threshold:g} (element {int(quality.argmin())}) and "
                "remesh.enabled = false: enable remeshing, stop earlier (time.t_end) or grow more slowly",
                t=self.t + h,
                species=None,
            )
        self._due = self._remesh_on and (worst < self.threshold or self._stretched(x))
        self.velocity = (x - x_old) / h
        self._slope = (u_new - self.u) / h
        coords = self.mesh.ngmesh.Coordinates()
        coords[:] = x
        self.mesh.ngmesh.Update()
        self._measure(quality)

    def _made_sizes(self) -> np.ndarray:
        """Per vertex, the mean length of its boundary edges (inf off the boundary). Taken
        from the first mesh and carried with the tissue's surface through every remesh, it
        is the resolution each remesh restores."""
        nv, tris, x = self.disc.nv, self.disc.tris, self.disc.points
        edges = np.unique(np.sort(np.concatenate([tris[:, :2], tris[:, 1:], tris[:, ::2]]), axis=1), axis=0)
        lengths = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
        ends = edges.ravel()
        total = np.bincount(ends, np.repeat(lengths, 2), nv)
        count = np.bincount(ends, minlength=nv)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, total / count, np.inf)

    def _stretched(self, x: np.ndarray) -> bool:
        """Has some boundary's area grown beyond ``remesh.max_stretch``² times its area
        when the mesh was made (its edges, on average, beyond ``max_stretch`` times)?"""
        limit = self.case.remesh.max_stretch
        if not limit:
            return False
        areas = self._boundary_areas(x)
        return bool((areas > limit**2 * self._areas_made).any())

    def _boundary_areas(self, x: np.ndarray) -> np.ndarray:
        d = self.disc
        n = self.mesh.ngmesh.GetNFaceDescriptors()
        return np.bincount(d.tri_boundary, triangle_areas(x, d.tris), n)

    def remesh(self) -> None:
        """Rebuild the mesh from the current shape and carry every field over to it.

        The run calls this itself (see ``[remesh]``); calling it directly forces a remesh.
        """
        if self.growth is None:
            raise CaseError(
                f"{self.case.source or 'case'}: remeshing needs a growing domain (growth.kind = 'none')"
            )
        start = _clock.perf_counter()
        old_mesh, old_disc = self.mesh, self.disc
        event = _remesh.RemeshEvent(
            t=self.t,
            reason=(
                "quality"
                if self.min_quality < self.threshold
                else "stretch"
                if self._stretched(self.disc.points)
                else "requested"
            ),
            quality_before=self.min_quality,
            elements_before=old_mesh.ne,
            vertices_before=old_disc.nv,
            volume_before=self.volume,
            mass_before=self.masses(),
        )
        new_mesh, fresh, self._base_sizes = _remesh.rebuild(
            old_mesh, self._sizes, self._maxh, event=event, vertex_sizes=self._base_sizes, folds=self._folds
        )
        t0 = _clock.perf_counter()
        carry = _remesh.Transfer(
            old_mesh, old_disc, np.array(new_mesh.ngmesh.Coordinates()), self.u, self._slope
        )
        self.mesh = new_mesh
        t1 = _clock.perf_counter()
        self._setup(self.case)
        event.setup_seconds = _clock.perf_counter() - t1
        self.disc.fallbacks = old_disc.fallbacks  # the run's record, across meshes
        self.disc.material = carry.material
        disc = self.disc
        self.u, self._slope = carry.species(disc, self.t, self.case.remesh.conservative)
        self.velocity = self.growth.velocity(self.t, self.u)
        event.transfer_seconds = _clock.perf_counter() - t0 - event.setup_seconds
        self._measure()
        # the trigger judges a fresh mesh against the quality it was made with, so that a
        # sliver Netgen could not remove never triggers another remesh straight away
        self.threshold = min(self.case.remesh.min_quality, FRESH_MARGIN * fresh)
        event.quality_after = self.min_quality
        event.threshold_after = self.threshold
        event.elements_after = new_mesh.ne
        event.vertices_after = disc.nv
        event.volume_after = self.volume
        event.mass_after = self.masses()
        event.wall_seconds = _clock.perf_counter() - start
        self.remesh_events.append(event)
        self.stats.remeshes += 1
        self._due = False

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """Everything the rest of the run depends on, as plain data and arrays.

        With the mesh's topology and labels (:mod:`ngorgano.checkpoint` stores both) this
        is what :meth:`restore` needs to continue as if the run had not stopped: the
        species, the vertex positions now and as the mesh was made, the material
        coordinates, the step-size controller, the scheme's and the mesh motion's memory,
        the remesh trigger and the counters.
        """
        st = self.stats
        meta = {
            "t": self.t,
            "dt": self.dt,
            "segment": list(self._segment),
            "h_target": self._h_target,
            "stats": {
                "accepted": st.accepted,
                "rejected": st.rejected,
                "remeshes": st.remeshes,
                "clips": st.clips,
                "clipped": st.clipped,
                "mode_limited": st.mode_limited,
                "elapsed": _clock.time() - st.wall_start,
            },
            "remesh_events": [e.as_dict() for e in self.remesh_events],
            "threshold": self.threshold,
            "min_quality": self.case.remesh.min_quality,
            "factorizations": self.disc.factorizations,
        }
        reference = self.disc.points if self.growth is None else self.growth.reference
        arrays = {
            "u": self.u,
            "points": self.disc.points,
            "reference": reference,
            "material": self.disc.material,
            "velocity": self.velocity,
        }
        if self._slope is not None:
            arrays["slope"] = self._slope
        if self.growth is not None:
            meta.update(maxh=self._maxh, folds=self._folds)
            arrays.update(sizes=self._sizes, base_sizes=self._base_sizes)
            arrays.update({f"growth.{k}": v for k, v in self.growth.state().items()})
        arrays.update({f"scheme.{k}": v for k, v in self.scheme.state().items()})
        if self.limiter is not None:
            arrays.update({f"limiter.{k}": v for k, v in self.limiter.state().items()})
        arrays.update({f"disc.{k}": v for k, v in self.disc.state().items()})
        return meta, arrays

    def restore(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        """Continue from what :meth:`state` returned. The simulation must have been built
        on the same mesh, with its vertices where they were when that mesh was made."""
        expected = (len(self.names), self.disc.nv)
        if arrays["u"].shape != expected or not np.array_equal(arrays["reference"], self.disc.points):
            raise CaseError(
                f"checkpoint: expected the state of {expected[0]} species on the checkpoint's mesh "
                f"of {expected[1]} vertices, found {arrays['u'].shape[0]} × {arrays['u'].shape[1]} values "
                "or other vertex positions"
            )
        self.t, self.dt = float(meta["t"]), float(meta["dt"])
        t0, h0, j = meta["segment"]
        self._segment = (float(t0), float(h0), int(j))
        self._h_target = meta["h_target"]
        st = meta["stats"]
        self.stats = Stats(
            accepted=st["accepted"],
            rejected=st["rejected"],
            remeshes=st["remeshes"],
            clips=st["clips"],
            clipped=st["clipped"],
            mode_limited=st.get("mode_limited", 0),
            wall_start=_clock.time() - st["elapsed"],
        )
        self.remesh_events = [_remesh.RemeshEvent(**e) for e in meta["remesh_events"]]
        self.threshold = float(meta["threshold"])
        min_quality = self.case.remesh.min_quality
        if min_quality != meta["min_quality"]:  # resumed with another remesh.min_quality
            last = self.remesh_events[-1] if self.remesh_events else None
            self.threshold = (
                min_quality if last is None else min(min_quality, FRESH_MARGIN * last.quality_after)
            )
        if self.growth is not None:
            self._maxh, self._folds = float(meta["maxh"]), bool(meta["folds"])
            self._sizes, self._base_sizes = np.array(arrays["sizes"]), np.array(arrays["base_sizes"])
            x = np.array(arrays["points"])
            self._move_to(x)
            coords = self.mesh.ngmesh.Coordinates()
            coords[:] = x
            self.mesh.ngmesh.Update()
            self.growth.restore(_part(arrays, "growth."))
        self.scheme.restore(_part(arrays, "scheme."))
        if self.limiter is not None:
            self.limiter.restore(_part(arrays, "limiter."))
        self.disc.restore(_part(arrays, "disc."))
        self.disc.factorizations = int(meta["factorizations"])
        self.disc.material = np.array(arrays["material"])
        self.u = np.array(arrays["u"])
        self._slope = np.array(arrays["slope"]) if "slope" in arrays else None
        self.velocity = np.array(arrays["velocity"])
        self._measure()
        self._due = False
        self._resumed = True


def _part(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """The arrays whose names start with ``prefix``, without it."""
    return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}


def _failure(bad: str | None) -> str:
    """Why a step failed, for messages: a non-finite species or a failed stage solve."""
    if bad:
        return f"species '{bad}' became non-finite (NaN or inf)"
    return "the step's solve failed (singular stage matrix or Newton iteration not converged)"


def summarize_boundary_area(disc: Discretization) -> dict[str, float]:
    """Area of each named boundary."""
    return {name: float(mb.sum()) for name, mb in disc.boundary_mass.items()}


@dataclass
class Result:
    """What a run produced: the final state, the history and the files written."""

    case: Case
    status: str
    message: str | None
    t: float
    names: tuple[str, ...]
    u: np.ndarray
    history: dict[str, np.ndarray]
    directory: Path | None
    steps_accepted: int
    steps_rejected: int
    wall_time: float
    simulation: Simulation | None = None
    remesh_events: tuple = ()  # one RemeshEvent per remesh, in order
    resumed_from: float | None = None  # the checkpoint's model time, if the run was resumed

    def field(self, name: str) -> np.ndarray:
        """Final vertex values of a species."""
        return self.u[self.names.index(name)]


@contextmanager
def located(case: Case):
    """Prefix case errors found after loading (mesh, regions, scheme) with the case file."""
    try:
        yield
    except (CaseError, GeometryError) as exc:
        prefix = f"{case.source}: "
        if case.source is None or str(exc).startswith(prefix):
            raise
        raise type(exc)(prefix + str(exc)) from None


def mesh_summary(case: Case):
    """Check everything but time stepping: scheme, mesh, regions, growth law.

    Returns the mesh, its :class:`~ngorgano.geometry.MeshSummary` and the (unrun)
    :class:`Simulation`.
    """
    with located(case):
        mesh = build_mesh(case.geometry)
        summary = summarize(mesh)
        sim = Simulation(case, mesh=mesh)  # binds the model, the scheme and the growth law
    return mesh, summary, sim
