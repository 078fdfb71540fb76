r"""Will it pattern? Linear stability analysis of a case, by hand and on its own mesh.

Three levels, each in the case's own units:

1. **Kinetics alone**, per tissue: the homogeneous steady states :math:`f(u^*) = 0` (Newton's
   method from the initial values and from several other starts), the Jacobian
   :math:`J = \partial f/\partial u` there and its eigenvalues (stable without diffusion
   when all have negative real parts). Boundary fluxes are not part of this level.
2. **Dispersion relation** of each steady state:
   :math:`\sigma(k^2) = \max\operatorname{Re}\lambda(J - k^2 D)`; the unstable band (the
   :math:`k^2 > 0` with :math:`\sigma > 0`), the fastest wavenumber :math:`k_*^2`, its
   wavelength :math:`2\pi/k_*` and growth time :math:`1/\sigma_{\max}`. For two species with
   one self-activating (:math:`J_{aa} > 0 > J_{ii}`) the Turing condition
   :math:`D_a J_{ii} + D_i J_{aa} > 2\sqrt{D_a D_i \det J}` gives the critical ratio

   .. math:: \Big(\frac{D_i}{D_a}\Big)_c = \Big(\frac{\sqrt{\det J} + \sqrt{\det J - J_{aa}J_{ii}}}{J_{aa}}\Big)^2 .

3. **On the mesh**: the steady state of the semi-discrete system
   :math:`\dot u = -M_L^{-1}DKu + f(u)` (uniform where the kinetics allow, otherwise found by
   pseudo-transient Newton iteration), the linearized operator
   :math:`A = J_{\mathrm{vertex}} - D\,M_L^{-1}K` with the case's tissues, restricted species and
   boundary fluxes, and its eigenvalues of largest real part by shift-invert Arnoldi
   (ARPACK). These are exactly the growth rates the simulation will show in its linear phase,
   and the eigenvectors show where the pattern will appear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .spec.case import Case

#: names that make kinetics depend on position or time (no homogeneous steady state)
_PLACE = frozenset({"x", "y", "z", "X0", "Y0", "Z0", "t"})


@dataclass
class SteadyState:
    """A homogeneous steady state of the kinetics in one tissue, and its linear stability."""

    tissue: str
    values: dict[str, float]
    jacobian: np.ndarray
    eigenvalues: np.ndarray
    D: np.ndarray
    dispersion: Dispersion

    @property
    def stable_without_diffusion(self) -> bool:
        return bool((self.eigenvalues.real < 0).all())


@dataclass
class Dispersion:
    r"""σ(k²) of one steady state: the sampled relation, the unstable band and the fastest mode."""

    k2: np.ndarray
    sigma: np.ndarray
    bands: list[tuple[float, float]]
    fastest_k2: float | None
    fastest_sigma: float
    critical_ratio: float | None = None
    activator: str | None = None
    inhibitor: str | None = None

    @property
    def band(self) -> tuple[float, float] | None:
        """The widest unstable interval of k² > 0 (``None`` if there is none)."""
        return max(self.bands, key=lambda b: b[1] - b[0]) if self.bands else None

    @property
    def wavelength(self) -> float | None:
        if self.fastest_k2 is None or self.fastest_k2 <= 0:
            return None
        return 2 * math.pi / math.sqrt(self.fastest_k2)


@dataclass
class Mode:
    """An eigenpair of the linearized semi-discrete system on the mesh."""

    sigma: complex
    vector: np.ndarray  # (ns, nv), NaN where a species does not live


@dataclass
class TuringReport:
    """Everything :func:`turing` found; :meth:`as_dict` is what ``--json`` prints."""

    case: Case
    species: tuple[str, ...]
    states: list[SteadyState]
    notes: list[str]
    modes: list[Mode] = field(default_factory=list)
    mesh_state: np.ndarray | None = None  # (ns, nv) the discrete steady state
    points: np.ndarray | None = None
    n_vertices: int = 0
    files: dict[str, Path] = field(default_factory=dict)
    mesh: object = None

    @property
    def primary(self) -> SteadyState | None:
        """The steady state that decides (the first tissue's, or the only one)."""
        return self.states[0] if self.states else None

    def as_dict(self) -> dict:
        p = self.primary
        disp = p.dispersion if p else None
        fastest = None
        if disp is not None and disp.fastest_k2 is not None:
            fastest = {"k2": disp.fastest_k2, "sigma": disp.fastest_sigma, "wavelength": disp.wavelength}
        return {
            "case": self.case.name,
            "species": list(self.species),
            "steady_state": None if p is None else p.values,
            "tissue": None if p is None else p.tissue,
            "steady_states": [
                {
                    "tissue": s.tissue,
                    "values": s.values,
                    "stable_without_diffusion": s.stable_without_diffusion,
                    "eigenvalues": [[float(e.real), float(e.imag)] for e in s.eigenvalues],
                    "band": None if s.dispersion.band is None else list(s.dispersion.band),
                    "bands": [list(b) for b in s.dispersion.bands],
                }
                for s in self.states
            ],
            "stable_without_diffusion": None if p is None else p.stable_without_diffusion,
            "critical_ratio": None if disp is None else disp.critical_ratio,
            "activator": None if disp is None else disp.activator,
            "inhibitor": None if disp is None else disp.inhibitor,
            "band": None if disp is None or disp.band is None else list(disp.band),
            "fastest": fastest,
            "modes": [{"sigma": float(m.sigma.real), "omega": float(m.sigma.imag)} for m in self.modes],
            "n_vertices": self.n_vertices,
            "notes": list(self.notes),
            "files": {k: str(v) for k, v in self.files.items()},
        }


# ---------------------------------------------------------------------------- kinetics


def dispersion(jac: np.ndarray, D: np.ndarray, names: tuple[str, ...] = ()) -> Dispersion:
    r"""σ(k²) = max Re λ(J − k²D), its unstable band(s) and fastest mode.

    Parameters
    ----------
    jac
        (n, n) Jacobian of the kinetics at a steady state.
    D
        (n,) diffusivities.
    names
        Species names (for the activator and inhibitor of a two-species system).
    """
    from .numerics.stability import growth_rates

    n = len(D)
    scale = float(np.abs(jac).sum(axis=1).max()) if n else 1.0
    dpos = D[D > 0]
    # beyond k2_hi every diffusing species is damped faster than any reaction can grow
    k2_hi = 10.0 * max(scale, 1e-300) / float(dpos.min()) if len(dpos) else 1.0
    k2 = np.concatenate([[0.0], np.geomspace(k2_hi * 1e-9, k2_hi, 4000)])

    def sig(q: np.ndarray) -> np.ndarray:
        return growth_rates(jac[None], D, np.atleast_1d(q))[0]

    s = sig(k2)
    bands: list[tuple[float, float]] = []
    pos = s[1:] > 0
    q = k2[1:]
    if pos.any():
        edges = np.flatnonzero(np.diff(pos.astype(int)))
        starts = [0] if pos[0] else []
        starts += [e + 1 for e in edges if not pos[e]]
        ends = [e for e in edges if pos[e]]
        if pos[-1]:
            ends.append(len(q) - 1)
        for a, b in zip(starts, ends, strict=True):
            lo = q[a] if a == 0 else _bisect(sig, q[a - 1], q[a])
            hi = q[b] if b == len(q) - 1 else _bisect(sig, q[b], q[b + 1])
            bands.append((float(lo), float(hi)))
    fastest_k2: float | None = None
    fastest_sigma = float(s[0])
    if len(q):
        k = int(np.argmax(s[1:]))
        if s[1 + k] > s[0] or not pos.any():
            lo, hi = q[max(k - 1, 0)], q[min(k + 1, len(q) - 1)]
            fastest_k2, fastest_sigma = _golden_max(sig, lo, hi)
    if fastest_k2 is not None and fastest_sigma <= float(s[0]):
        fastest_k2, fastest_sigma = 0.0, float(s[0])
    out = Dispersion(k2, s, bands, fastest_k2, fastest_sigma)
    if n == 2:
        out.critical_ratio, out.activator, out.inhibitor = _critical_ratio(jac, names)
    return out


def _bisect(f, a: float, b: float, iterations: int = 80) -> float:
    """The sign change of ``f`` in [a, b] (geometric bisection)."""
    fa = f(a)[0]
    for _ in range(iterations):
        m = math.sqrt(a * b) if a > 0 else 0.5 * (a + b)
        fm = f(m)[0]
        if (fm > 0) == (fa > 0):
            a, fa = m, fm
        else:
            b = m
    return 0.5 * (a + b)


def _golden_max(f, a: float, b: float, iterations: int = 100) -> tuple[float, float]:
    """Maximum of a unimodal ``f`` on [a, b]."""
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c)[0], f(d)[0]
    for _ in range(iterations):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)[0]
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)[0]
    x = 0.5 * (a + b)
    return float(x), float(f(x)[0])


def _critical_ratio(jac: np.ndarray, names: tuple[str, ...]) -> tuple[float | None, str | None, str | None]:
    """(D_inhibitor/D_activator)_c of a two-species system, or Nones when no ratio can make
    it Turing-unstable (no self-activating species, or unstable without diffusion)."""
    det = float(np.linalg.det(jac))
    tr = float(np.trace(jac))
    a, i = (0, 1) if jac[0, 0] > 0 else (1, 0)
    if not (jac[a, a] > 0 > jac[i, i]) or tr >= 0 or det <= 0:
        return None, None, None
    root = (math.sqrt(det) + math.sqrt(det - jac[a, a] * jac[i, i])) / jac[a, a]
    label = (names[a], names[i]) if len(names) == 2 else (None, None)
    return root * root, label[0], label[1]


def _damped_newton(f, solve, x0: np.ndarray, tol, final: float, lam_min: float, iterations: int):
    """A root of ``f`` from ``x0`` by Newton steps ``solve(x, r)`` with a backtracking line
    search (halving down to ``lam_min``), or ``None``. ``tol(x)`` is the residual accepted
    at any iterate, ``final`` the one accepted after the last iteration."""
    x = x0.copy()
    r = f(x)
    for _ in range(iterations):
        if not np.all(np.isfinite(r)):
            return None
        if float(np.abs(r).max()) <= tol(x):
            return x
        step = solve(x, r)
        if step is None:
            return None
        lam, norm = 1.0, float(np.linalg.norm(r))
        while lam > lam_min:
            trial = x + lam * step
            rt = f(trial)
            if np.all(np.isfinite(rt)) and np.linalg.norm(rt) < norm * (1 - 1e-4 * lam):
                break
            lam /= 2
        else:
            return None
        x, r = trial, rt
    return x if float(np.abs(r).max()) <= final else None


def _newton(f, jac, u0: np.ndarray, iterations: int = 60) -> np.ndarray | None:
    """A root of ``f`` from ``u0`` (damped Newton; least squares where J is singular)."""
    scale = 1.0 + float(np.abs(u0).max())
    return _damped_newton(
        f,
        lambda u, r: np.linalg.lstsq(jac(u), -r, rcond=None)[0],
        u0,
        lambda u: 1e-12 * scale * (1.0 + float(np.abs(jac(u)).max())),
        1e-8 * scale,
        1e-6,
        iterations,
    )


def homogeneous_states(sim, notes: list[str]) -> list[SteadyState]:
    """Homogeneous steady states of the kinetics, one per tissue whose kinetics allow one."""
    # Long on purpose: the per-tissue steady-state search (multistart Newton, deduplication,
    # stability and the notes) is one sequence that shares its tables.
    model, disc = sim.model, sim.disc
    names = model.names
    tissues = disc.domains
    out: list[SteadyState] = []
    place = [sp.name for sp in model.species if sp.reaction is not None and sp.reaction.names & _PLACE]
    if place:
        notes.append(
            f"the kinetics of {', '.join(place)} depend on position or time: no homogeneous steady state "
            "(the analysis on the mesh below still holds)"
        )
        return out
    for tissue in tissues:
        live = [i for i, sp in enumerate(model.species) if sp.region in (None, tissue)]
        if not live:
            continue
        regions = {d: np.array([1.0 if d == tissue else 0.0]) for d in tissues}
        exprs = [model.species[i].reaction for i in live]
        derivs = [[None if e is None else e.derivative(names[j]) for j in live] for e in exprs]

        def env(v, live=live):
            e = {n: np.zeros(1) for n in names}
            e.update({n: np.zeros(1) for n in _PLACE})
            for k, i in enumerate(live):
                e[names[i]] = np.array([v[k]])
            return e

        def f(v, exprs=exprs, env=env, regions=regions):
            ev = env(v)
            return np.array(
                [0.0 if e is None else float(np.asarray(e.numpy(ev, regions)).ravel()[0]) for e in exprs]
            )

        def jac(v, derivs=derivs, env=env, regions=regions):
            ev = env(v)
            return np.array(
                [
                    [0.0 if d is None else float(np.asarray(d.numpy(ev, regions)).ravel()[0]) for d in row]
                    for row in derivs
                ]
            )

        m = disc.domain_mass[tissue]
        u0 = np.array([float(m @ sim.u[i] / m.sum()) for i in live])
        found: list[np.ndarray] = []
        rng = np.random.default_rng(0)
        starts = [u0] + [u0 * c for c in (0.5, 2.0, 0.1, 10.0)]
        starts += [
            np.abs(u0) * rng.lognormal(0.0, 1.5, len(u0)) + 1e-3 * rng.random(len(u0)) for _ in range(6)
        ]
        with np.errstate(all="ignore"):
            for start in starts:
                root = _newton(f, jac, start)
                if root is None or (
                    sim.case.solver.positive and (root < -1e-9 * (1 + np.abs(root).max())).any()
                ):
                    continue
                if not any(np.allclose(root, r, rtol=1e-6, atol=1e-9) for r in found):
                    found.append(root)
        label = ", ".join(names[i] for i in live)
        if not found:
            notes.append(f"tissue {tissue} ({label}): the kinetics have no homogeneous steady state there")
            continue
        found.sort(key=lambda r: float(np.abs(np.log(np.abs(r) + 1e-12) - np.log(np.abs(u0) + 1e-12)).sum()))
        if len(found) > 1:
            others = "; ".join(
                ", ".join(f"{names[i]} = {v:.6g}" for i, v in zip(live, r, strict=True)) for r in found[1:]
            )
            notes.append(
                f"tissue {tissue}: {len(found)} homogeneous steady states; analysed the one nearest the initial values (others: {others})"
            )
        root = found[0]
        root[np.abs(root) < 1e-12 * (1.0 + np.abs(root).max())] = 0.0
        J = jac(root)
        D = np.array([model.species[i].D for i in live])
        out.append(
            SteadyState(
                tissue=tissue,
                values={names[i]: float(v) for i, v in zip(live, root, strict=True)},
                jacobian=J,
                eigenvalues=np.linalg.eigvals(J),
                D=D,
                dispersion=dispersion(J, D, tuple(names[i] for i in live)),
            )
        )
    return out


# ---------------------------------------------------------------------------- on the mesh


class _Linearization:
    """The semi-discrete system's unknowns (active, non-Dirichlet vertices of each species)
    and its sparse Jacobian."""

    def __init__(self, sim):
        import scipy.sparse as sp

        self.sp = sp
        self.sim = sim
        disc = sim.disc
        ns, nv = len(sim.names), disc.nv
        self.ns, self.nv = ns, nv
        self.free = []
        for i in range(ns):
            keep = np.ones(nv, bool)
            keep[disc.inactive[i]] = False
            keep[disc.dirichlet[i][0]] = False
            self.free.append(np.flatnonzero(keep))
        self.offsets = np.concatenate([[0], np.cumsum([len(f) for f in self.free])])
        self.uniform_start = False  # the start state is the steady state (set by turing())
        self.n = int(self.offsets[-1])
        self._diffusion = []
        for i, spc in enumerate(sim.model.species):
            if spc.D <= 0:
                self._diffusion.append(None)
                continue
            k = stiffness_matrix(disc, disc.regions[i])
            m = disc.species_mass[i]
            inv_m = np.divide(1.0, m, out=np.zeros_like(m), where=m > 0)
            f = self.free[i]
            self._diffusion.append((-spc.D * sp.diags(inv_m) @ k)[f][:, f])

    def pack(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate([u[i, f] for i, f in enumerate(self.free)])

    def unpack(self, x: np.ndarray, base: np.ndarray) -> np.ndarray:
        u = base.copy()
        for i, f in enumerate(self.free):
            u[i, f] = x[self.offsets[i] : self.offsets[i + 1]]
        return u

    def matrix(self, u: np.ndarray, scale: float = 1.0):
        """A = ∂F/∂u at ``u`` on the unknowns (CSC), diffusivities scaled by ``scale``."""
        sp = self.sp
        jac = self.sim.scheme.kinetics.jacobian(0.0, u)  # (nv, ns, ns)
        rows, cols, vals = [], [], []
        index = []
        for f in self.free:
            full = -np.ones(self.nv, np.int64)
            full[f] = np.arange(len(f))
            index.append(full)
        for i in range(self.ns):
            for j in range(self.ns):
                both = self.free[i][index[j][self.free[i]] >= 0]
                v = jac[both, i, j]
                nz = v != 0
                rows.append(self.offsets[i] + index[i][both[nz]])
                cols.append(self.offsets[j] + index[j][both[nz]])
                vals.append(v[nz])
        a = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(self.n, self.n)
        )
        diff = sp.block_diag(
            [
                d if d is not None else sp.csr_matrix((len(f), len(f)))
                for d, f in zip(self._diffusion, self.free, strict=True)
            ]
        )
        return (a + scale * diff).tocsc()

    def residual(self, u: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """F(u) = f(u) - s·D M_L^{-1} K u on the unknowns (s scales every diffusivity)."""
        scheme = self.sim.scheme
        reactions = scheme.kinetics.rates(0.0, u)
        out = reactions + scale * (scheme.rhs(0.0, u) - reactions)
        return self.pack(out)


def _newton_mesh(lin: _Linearization, u: np.ndarray, scale: float, iterations: int = 30) -> np.ndarray | None:
    """Newton's method with a line search on F_s(u) = f(u) + s·(diffusion), or ``None``."""
    from scipy.sparse.linalg import splu

    # round-off of F is about eps·|A|·|u|: ask for a thousand times that
    size = float(abs(lin.matrix(u, scale)).max())
    tol = 1e-12 * (1.0 + float(np.abs(lin.pack(u)).max())) * max(1.0, size)

    def solve(x, r):
        with np.errstate(all="ignore"):
            try:
                return splu(-lin.matrix(lin.unpack(x, u), scale)).solve(r)
            except RuntimeError:  # singular
                return None

    root = _damped_newton(
        lambda x: lin.residual(lin.unpack(x, u), scale),
        solve,
        lin.pack(u),
        lambda x: tol,
        tol,
        1e-3,
        iterations,
    )
    return None if root is None else lin.unpack(root, u)


def mesh_steady_state(lin: _Linearization, u0: np.ndarray) -> np.ndarray | None:
    r"""The unpatterned steady state of the semi-discrete system, or ``None``.

    On one tissue with a homogeneous steady state that is ``u0`` itself. Otherwise Newton's
    method from ``u0``; then a continuation in the diffusivities (scaled by
    :math:`s = 10^4 \to 1`, each step solved by Newton from the last), which follows the
    well-mixed state towards the unpatterned one. A Turing-unstable state is a saddle with
    many modes crossing zero along the way, so this may fail: the caller says so.
    """
    if lin.uniform_start:
        return u0
    root = _newton_mesh(lin, u0, 1.0)
    if root is not None:
        return root
    u = u0
    for scale in np.geomspace(1e4, 1.0, 17):
        u = _newton_mesh(lin, u, float(scale))
        if u is None:
            return None
    return u


def leading_modes(lin: _Linearization, u: np.ndarray, k: int, shift: float, oscillations=()) -> list[Mode]:
    """The ``k`` eigenpairs of A(u) of largest real part, fastest first.

    Shift-invert Arnoldi finds the eigenvalues nearest its shift, so besides the real shift
    (above the fastest growth) it is also run at ``shift + i·ω`` for each oscillation
    ``(re, ω)`` of the kinetics whose real part could still rank among the ``k`` found:
    oscillatory modes (e.g. the homogeneous -10 ± 99.5i of the ligand–receptor kinetics)
    lie far from the real axis and would be missed.
    """
    from scipy.sparse.linalg import eigs

    a = lin.matrix(u)
    k = max(1, min(k, lin.n - 2))
    found: list[tuple[complex, np.ndarray]] = []
    waves = sorted({(round(re, 12), round(abs(w), 12)) for re, w in oscillations if abs(w) > 1e-9})
    for sigma in [shift, *(shift + 1j * w for _, w in waves)]:
        if sigma != shift:
            re = next(r for r, w in waves if shift + 1j * w == sigma)
            ranked = sorted((f[0].real for f in found), reverse=True)
            if len(ranked) >= k and ranked[k - 1] >= re:
                continue  # k modes at least as fast as this oscillation can be
        vals, vecs = eigs(a, k=k, sigma=sigma, which="LM", tol=1e-10, maxiter=5000)
        for val, vec in zip(vals, vecs.T, strict=True):
            if val.imag < 0:  # one of each conjugate pair
                val, vec = val.conjugate(), vec.conjugate()
            scale = max(1.0, abs(val))
            if not any(abs(val - f[0]) <= 1e-8 * scale for f in found):
                found.append((complex(val), vec))
    found.sort(key=lambda f: -f[0].real)
    modes = []
    for val, x in found[:k]:
        x = x / x[np.argmax(np.abs(x))]  # real where it can be, largest entry 1
        vec = np.full((lin.ns, lin.nv), np.nan)
        real = lin.unpack(x.real, np.zeros((lin.ns, lin.nv)))
        for i in range(lin.ns):
            vec[i, lin.free[i]] = real[i, lin.free[i]]
            vec[i, lin.sim.disc.dirichlet[i][0]] = 0.0
        modes.append(Mode(val, vec))
    return modes


def turing(
    case: Case | str | Path,
    overrides=(),
    *,
    n_modes: int = 6,
    out: str | Path | None = None,
    mesh=None,
) -> TuringReport:
    """Linear stability analysis of a case (see the module): kinetics, dispersion relation
    and the leading modes of the discretized system on the case's mesh.

    Parameters
    ----------
    case
        A :class:`Case`, a case file or a built-in name.
    overrides
        ``key=value`` strings as in ``ngorgano run --set``.
    n_modes
        How many eigenpairs of the discrete system to compute (0: skip the mesh level).
    out
        Directory for ``turing.json``, ``dispersion.csv``, ``dispersion.png``,
        ``modes.vtu`` and ``modes.png``; ``None`` writes nothing.
    mesh
        A prebuilt NGSolve mesh (default: built from the case).
    """
    from .runs.simulation import Simulation, located
    from .spec.case import load_case

    if not isinstance(case, Case):
        case = load_case(case, overrides)
    with located(case):
        sim = Simulation(case, mesh=mesh)
    notes: list[str] = []
    if sim.growth is not None:
        notes.append("the domain grows in this case: the analysis is of the initial shape")
    states = homogeneous_states(sim, notes)
    shared = [sp.name for sp in sim.model.species if sp.region is None] if len(sim.disc.domains) > 1 else []
    if shared and len(states) > 1 or (shared and any(sp.region for sp in sim.model.species)):
        notes.append(
            f"{', '.join(shared)} move{'s' if len(shared) == 1 else ''} between the tissues "
            f"({', '.join(sim.disc.domains)}): each tissue's homogeneous state ignores that exchange; "
            "only the analysis on the mesh includes it"
        )
    report = TuringReport(case=case, species=sim.names, states=states, notes=notes, mesh=sim.mesh)
    report.points = sim.disc.points
    report.n_vertices = sim.disc.nv
    if n_modes > 0:
        lin = _Linearization(sim)
        u0 = _start_state(sim, states)
        lin.uniform_start = _uniform(lin, u0, states)
        u_star = mesh_steady_state(lin, u0)
        if u_star is None:
            notes.append(
                "no unpatterned steady state of the discrete system was found (Newton's method from the "
                "initial means, then continuation in the diffusivities): the modes on the mesh are not computed"
            )
            if out is not None:
                write_report(report, Path(out))
            return report
        report.mesh_state = u_star
        from .numerics.stability import ModeLimiter

        local = ModeLimiter(sim.scheme, case.time)
        local.analyse(0.0, u_star)
        top = max(local.sigma_max, max((s.dispersion.fastest_sigma for s in states), default=-math.inf))
        if not math.isfinite(top):
            top = 0.0
        shift = top + 0.05 * abs(top) + 1e-8 * (1.0 + float(np.abs(lin.matrix(u_star)).max()))
        waves = [(e.real, e.imag) for st in states for e in st.eigenvalues]
        report.modes = leading_modes(lin, u_star, n_modes, shift, waves)
    if out is not None:
        write_report(report, Path(out))
    return report


def _uniform(lin: _Linearization, u0: np.ndarray, states: list[SteadyState]) -> bool:
    """Is the homogeneous steady state a steady state of the discrete system as it is (one
    steady state for every tissue, no boundary fluxes or position-dependent terms)?"""
    if not states or any(s.values != states[0].values for s in states):
        return False
    r = lin.residual(u0)
    size = float(abs(lin.matrix(u0)).max())
    return float(np.abs(r).max()) <= 1e-10 * (1.0 + float(np.abs(u0).max())) * max(1.0, size)


def _start_state(sim, states: list[SteadyState]) -> np.ndarray:
    """The homogeneous steady state where every tissue has the same one; otherwise (tissues
    exchange species, so that no tissue's own steady state holds) the mean initial value of
    each species over its domain, the noise averaged out."""
    disc = sim.disc
    u = np.zeros_like(sim.u)
    for i in range(len(sim.names)):
        m = disc.species_mass[i]
        u[i] = float(m @ sim.u[i] / m.sum()) if m.sum() > 0 else 0.0
        u[i, disc.inactive[i]] = 0.0
    if states and all(s.values == states[0].values for s in states):  # one homogeneous state
        for name, value in states[0].values.items():
            u[sim.names.index(name)] = value
            u[sim.names.index(name), disc.inactive[sim.names.index(name)]] = 0.0
    for i in range(len(sim.names)):
        dofs = disc.dirichlet[i][0]
        if len(dofs):
            u[i, dofs] = disc.dirichlet_values(i, 0.0)
    return u


def stiffness_matrix(disc, region: str | None = None):
    """The P1 stiffness matrix K of a :class:`~ngorgano.numerics.discretization.Discretization` (over
    one domain if ``region`` is given) as a scipy CSR matrix."""
    import scipy.sparse as sp

    _, cols, rowptr = disc.stiffness.CSR()
    return sp.csr_matrix(
        (disc.stiffness_values(region), np.asarray(cols), np.asarray(rowptr)), shape=(disc.nv, disc.nv)
    )


def laplacian_eigenvalues(mesh, k: int = 10, region: str | None = None) -> np.ndarray:
    r"""The ``k`` smallest eigenvalues of the P1 Neumann Laplacian with lumped mass,
    :math:`K\phi = q\,M_L\phi` (over one domain if ``region`` is given): the squared
    wavenumbers :math:`q = k^2` the mesh carries. The first is 0 (the constant)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    from .numerics.discretization import Discretization
    from .numerics.model import Model

    disc = Discretization(mesh, Model(species=(), parameters={}, boundaries=(), domains=()))
    kmat = stiffness_matrix(disc, region)
    m = disc.mass if region is None else disc.domain_mass[region]
    keep = np.flatnonzero(m > 0)
    kmat = kmat[keep][:, keep]
    mmat = sp.diags(m[keep])
    shift = -1e-3 * float(kmat.diagonal().max() / m[keep].max())
    vals = eigsh(
        kmat.tocsc(),
        k=min(k, len(keep) - 1),
        M=mmat.tocsc(),
        sigma=shift,
        which="LM",
        return_eigenvectors=False,
    )
    out = np.sort(vals)
    out[0] = max(out[0], 0.0) if abs(out[0]) < 1e-8 * max(1.0, out[-1]) else out[0]
    return out


# ---------------------------------------------------------------------------- files


def write_report(report: TuringReport, out: Path) -> None:
    """``turing.json``, ``dispersion.csv`` and ``.png``, ``modes.vtu`` and ``modes.png``."""
    import json

    from .io import atomic_write_text, write_vtu
    from .shapes.geometry import cell_arrays

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    if report.states:
        rows = ["tissue,k2,sigma"]
        for s in report.states:
            d = s.dispersion
            rows += [f"{s.tissue},{q:.10g},{v:.10g}" for q, v in zip(d.k2, d.sigma, strict=True)]
        files["dispersion_csv"] = out / "dispersion.csv"
        atomic_write_text(files["dispersion_csv"], "\n".join(rows) + "\n")
        files["dispersion_png"] = out / "dispersion.png"
        _plot_dispersion(report, files["dispersion_png"])
    if report.modes:
        tets, cells, names = cell_arrays(report.mesh, report.points)
        fields = {}
        for k, m in enumerate(report.modes, 1):
            for i, name in enumerate(report.species):
                fields[f"mode{k}_{name}"] = m.vector[i]
        if report.mesh_state is not None:
            for i, name in enumerate(report.species):
                fields[f"steady_{name}"] = report.mesh_state[i]
        files["modes_vtu"] = out / "modes.vtu"
        write_vtu(files["modes_vtu"], report.points, tets, fields, cells, names)
        files["modes_png"] = out / "modes.png"
        _render_mode(report, files["modes_png"])
    report.files = files
    files["json"] = out / "turing.json"
    atomic_write_text(files["json"], json.dumps(report.as_dict(), indent=2) + "\n")


def _plot_dispersion(report: TuringReport, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for s in report.states:
        d = s.dispersion
        hi = d.band[1] * 2 if d.band else (d.k2[-1] if d.fastest_k2 in (None, 0.0) else 4 * d.fastest_k2)
        sel = d.k2 <= hi
        ax.plot(d.k2[sel], d.sigma[sel], label=f"{s.tissue}")
        if d.band:
            ax.axvspan(*d.band, alpha=0.15)
        if d.fastest_k2:
            ax.plot([d.fastest_k2], [d.fastest_sigma], "o")
    for k, m in enumerate(report.modes[:3], 1):
        ax.axhline(m.sigma.real, ls=":", lw=0.8, color="k", label="mesh modes" if k == 1 else None)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("k² (1/length²)")
    ax.set_ylabel("growth rate σ (1/time)")
    ax.set_title(f"{report.case.name}: dispersion relation")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def _render_mode(report: TuringReport, path: Path) -> None:
    import pyvista as pv

    from .io import tet_grid
    from .shapes.geometry import cell_arrays

    tets, _, _ = cell_arrays(report.mesh, report.points)
    grid = tet_grid(report.points, tets)
    mode = report.modes[0]
    # the species with the largest share of the mode
    share = [np.nanmax(np.abs(v)) if np.isfinite(v).any() else 0.0 for v in mode.vector]
    i = int(np.argmax(share))
    grid.point_data["mode"] = mode.vector[i]
    # the tissue where that species lives (NaN elsewhere), seen from outside
    inside = grid.threshold(value=(-np.inf, np.inf), scalars="mode", all_scalars=True)
    surface = inside.extract_surface(algorithm="dataset_surface")
    with pv.vtk_verbosity("off"):
        plotter = pv.Plotter(off_screen=True, window_size=(700, 600))
        plotter.add_mesh(surface, scalars="mode", cmap="coolwarm")
        plotter.add_text(
            f"{report.case.name}: fastest mode, {report.species[i]}, sigma = {mode.sigma.real:.4g}",
            font_size=10,
        )
        tmp = path.with_name(f".{path.stem}.tmp.png")
        plotter.screenshot(str(tmp))
        plotter.close()
    tmp.replace(path)
