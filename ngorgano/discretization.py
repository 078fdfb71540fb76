r"""P1 finite elements with a lumped mass: the semi-discrete system every scheme solves.

With nodal (vertex) quadrature for the mass, the reactions and the boundary fluxes,
the method of lines gives, for each species :math:`i` at each vertex :math:`v`,

.. math::

    m_v \dot u_{i,v} = -D_i (K u_i)_v + m_v R_i(u_v, x_v, t)
                       - \sum_b m^{b}_v\, q_{i,b}(u_v, x_v, t),

where :math:`m_v = \int \varphi_v` is the lumped mass, :math:`K` the P1 stiffness
matrix and :math:`m^b_v = \int_{\Gamma_b} \varphi_v` the lumped boundary mass. Reactions
and fluxes are therefore local to each vertex: their Jacobian is a small
(species × species) block per vertex, which the schemes solve in batches with numpy.
Lumping keeps the spatial error :math:`O(h^2)` in :math:`L^2`, gives exact discrete mass
balance (:math:`\sum_v m_v u_v = \int u_h`), and keeps the diffusion operator monotone.

Linear systems :math:`(M_L + c\,K)` are formed from the stored values of :math:`K` and
:math:`M_L` (same sparsity pattern), factorized once per distinct :math:`c` and cached.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from .geometry import surface_triangles, triangle_areas, vertices
from .model import Model


def _vertex_rule(ngs, element):
    if element == "tet":
        pts = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
        return ngs.IntegrationRule(points=pts, weights=[1 / 24] * 4)
    return ngs.IntegrationRule(points=[(0, 0), (1, 0), (0, 1)], weights=[1 / 6] * 3)


def vertex_intrules(ngs) -> dict:
    """Integration rules with the vertices as points: lumped (nodal) quadrature."""
    return {ngs.TET: _vertex_rule(ngs, "tet"), ngs.TRIG: _vertex_rule(ngs, "trig")}


# Solver choice for M_L + cK in "direct" mode, by the bound 1 + c*rho(M_L^-1 K) of its
# condition number: nearly diagonal systems always use Jacobi-CG (a few iterations); up to
# CG_FIRST_UNTIL a system starts with CG and is factorized after LAZY_USES solves, so step
# sizes that are used a few times (while the step grows) never pay for a factorization.
CG_ALWAYS_UNTIL = 5.0
CG_FIRST_UNTIL = 1e3
LAZY_USES = 16


class Discretization:
    """Spaces, lumped masses, stiffness and cached solvers of one mesh.

    Parameters
    ----------
    mesh
        An NGSolve mesh (P1, not curved).
    model
        The bound model (for the boundary conditions of each species).
    linear
        ``"direct"`` (sparse Cholesky for long-lived systems, CG for nearly diagonal or
        short-lived ones; see ``CG_FIRST_UNTIL``) or ``"cg"``
        (conjugate gradients with a Jacobi preconditioner, no setup).
    """

    def __init__(self, mesh, model: Model, *, linear: str = "direct", cache_size: int = 32):
        import ngsolve as ngs

        self.ngs = ngs
        self.mesh = mesh
        self.model = model
        self.linear = linear
        self.fes = ngs.H1(mesh, order=1)
        u, v = self.fes.TnT()
        self.points = vertices(mesh).copy()
        self.nv = mesh.nv
        ir = vertex_intrules(ngs)
        with ngs.TaskManager():
            self.stiffness = (
                ngs.BilinearForm(ngs.grad(u) * ngs.grad(v) * ngs.dx, symmetric=True).Assemble().mat
            )
            lumped = ngs.BilinearForm(u * v * ngs.dx(intrules=ir), symmetric=True).Assemble().mat
            self.mass = ngs.LinearForm(v * ngs.dx).Assemble().vec.FV().NumPy().copy()
        self._kvals = self.stiffness.AsVector().FV().NumPy().copy()
        self._mvals = lumped.AsVector().FV().NumPy().copy()
        if self._kvals.shape != self._mvals.shape:  # pragma: no cover - NGSolve invariant
            raise RuntimeError("stiffness and lumped mass have different sparsity patterns")
        # Gershgorin bound of the spectrum of M_L^{-1} K; cond(M_L + cK) <= 1 + c*bound
        rows, _, vals = (np.asarray(a) for a in self.stiffness.COO())  # both triangles
        self.stiffness_bound = float((np.bincount(rows, np.abs(vals), self.nv) / self.mass).max())
        self.boundary_mass = self._boundary_masses()
        self.dirichlet = self._dirichlet_dofs()
        self._cache: OrderedDict[tuple, Callable] = OrderedDict()
        self._cache_size = cache_size
        self._vec_in = self.stiffness.CreateColVector()
        self._vec_out = self.stiffness.CreateColVector()
        self.factorizations = 0

    # ------------------------------------------------------------------ geometry facts

    def _boundary_masses(self) -> dict[str, np.ndarray]:
        """Lumped boundary mass m^b_v = ∫_Γb φ_v per boundary name (exact for P1)."""
        tris, index = surface_triangles(self.mesh)
        area = triangle_areas(self.points, tris)
        out: dict[str, np.ndarray] = {}
        names = self.mesh.GetBoundaries()
        for name in self.model.boundaries:
            sel = np.isin(index, [i for i, n in enumerate(names) if n == name])
            mb = np.zeros(self.nv)
            for k in range(3):
                np.add.at(mb, tris[sel, k], area[sel] / 3)
            out[name] = mb
        return out

    def boundary_vertices(self, name: str) -> np.ndarray:
        """Indices of the vertices on a named boundary."""
        return np.flatnonzero(self.boundary_mass[name] > 0)

    def _dirichlet_dofs(self) -> list[tuple[np.ndarray, list]]:
        """Per species: all Dirichlet vertices and a list of (vertices, value expression)."""
        out = []
        for sp in self.model.species:
            parts = [(self.boundary_vertices(b), e) for b, e in sp.value.items()]
            dofs = np.unique(np.concatenate([p[0] for p in parts])) if parts else np.zeros(0, np.int64)
            out.append((dofs, parts))
        return out

    def dirichlet_values(self, i: int, t: float) -> np.ndarray:
        """Dirichlet values of species i at time t on its Dirichlet vertices (sorted as dofs)."""
        dofs, parts = self.dirichlet[i]
        g = np.zeros(self.nv)
        for verts, expr in parts:
            g[verts] = expr.numpy(self.env(t, verts))
        return g[dofs]

    def env(self, t: float, verts: np.ndarray | slice = slice(None)) -> dict:
        """Coordinates and time for evaluating expressions at vertices."""
        x = self.points[verts]
        return {
            "x": x[:, 0],
            "y": x[:, 1],
            "z": x[:, 2],
            "X0": x[:, 0],
            "Y0": x[:, 1],
            "Z0": x[:, 2],
            "t": t,
        }

    def integrate(self, u: np.ndarray) -> np.ndarray:
        """∫ u_h dx for each row of ``u`` (exact for P1 with the lumped mass)."""
        return np.asarray(u) @ self.mass

    # ------------------------------------------------------------------ operators

    def apply_stiffness(self, u: np.ndarray) -> np.ndarray:
        """K u for one vertex vector."""
        self._vec_in.FV().NumPy()[:] = u
        self._vec_out.data = self.stiffness * self._vec_in
        return self._vec_out.FV().NumPy().copy()

    def solver(self, c: float, species: int) -> Callable[[np.ndarray, np.ndarray | None], np.ndarray]:
        r"""A solve with :math:`M_L + c K`, Dirichlet vertices of ``species`` prescribed.

        The returned function maps ``(b, g)`` to ``x`` with :math:`(M_L + cK)x = b` on the
        free vertices and ``x = g`` on the Dirichlet vertices. Systems are cached by
        (c, Dirichlet set). With ``linear = "direct"`` a system is factorized only once it
        has proved long-lived: its first solves use Jacobi-preconditioned CG (to 1e-14, so
        mass stays exact), and systems that are nearly diagonal never factorize.
        """
        dofs = self.dirichlet[species][0]
        key = (float(f"{c:.12g}"), dofs.tobytes())
        if key not in self._cache:
            self._cache[key] = _System(self, key[0], dofs)
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]


class _System:
    """M_L + cK with its Dirichlet vertices, solved by CG or a cached Cholesky factor."""

    def __init__(self, disc: Discretization, c: float, dofs: np.ndarray):
        ngs = disc.ngs
        self.disc, self.dofs = disc, dofs
        self.mat = disc.stiffness.CreateMatrix()
        self.mat.AsVector().FV().NumPy()[:] = disc._mvals + c * disc._kvals
        self.free = ngs.BitArray(disc.nv)
        self.free.Set()
        for d in dofs:
            self.free.Clear(int(d))
        self.cond = 1.0 + c * disc.stiffness_bound  # bound of the condition number
        self.uses = 0
        self.direct = disc.linear == "direct" and self.cond > CG_FIRST_UNTIL
        self.inv = self._factorize() if self.direct else self._cg()
        self.rhs = self.mat.CreateColVector()
        self.sol = self.mat.CreateColVector()

    def _factorize(self):
        with self.disc.ngs.TaskManager():
            inv = self.mat.Inverse(self.free, inverse="sparsecholesky")
        self.disc.factorizations += 1
        return inv

    def _cg(self):
        tol = 1e-12 if self.disc.linear == "cg" else 1e-14
        return self.disc.ngs.la.CGSolver(self.mat, self.mat.CreateSmoother(self.free), tol=tol, maxiter=5000)

    def __call__(self, b: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
        disc, dofs = self.disc, self.dofs
        self.uses += 1
        if (
            not self.direct
            and disc.linear == "direct"
            and self.cond > CG_ALWAYS_UNTIL
            and self.uses > LAZY_USES
        ):
            self.inv, self.direct = self._factorize(), True  # long-lived: factorize now
        x = np.zeros(disc.nv) if g is None or len(dofs) == 0 else _with(dofs, g, disc.nv)
        if len(dofs):
            # move the prescribed part to the right-hand side
            disc._vec_in.FV().NumPy()[:] = x
            self.rhs.data = self.mat * disc._vec_in
            r = b - self.rhs.FV().NumPy()
        else:
            r = b
        self.rhs.FV().NumPy()[:] = r
        with disc.ngs.TaskManager():
            self.sol.data = self.inv * self.rhs
        x[:] += self.sol.FV().NumPy()
        if len(dofs):
            x[dofs] = g if g is not None else 0.0
        return x


def _with(dofs: np.ndarray, g: np.ndarray, n: int) -> np.ndarray:
    x = np.zeros(n)
    x[dofs] = g
    return x


class VertexKinetics:
    """Reactions and boundary fluxes as vertex-local rates, with their Jacobian.

    .. math::

        f_i(u_v) = R_i(u_v) - \\sum_b \\frac{m^b_v}{m_v} q_{i,b}(u_v),
        \\qquad J_{ij} = \\partial f_i / \\partial u_j .

    Parameters are already substituted; the Jacobian's non-zero pattern is found
    symbolically once, so only the entries that can be non-zero are evaluated.
    """

    def __init__(self, disc: Discretization):
        model = disc.model
        self.disc = disc
        self.names = model.names
        ns = len(self.names)
        self.ns = ns
        # terms: list of (row i, expression, weight array or None)
        self.terms: list[tuple[int, object, np.ndarray | None]] = []
        for i, sp in enumerate(model.species):
            if sp.reaction is not None and not sp.reaction.is_zero():
                self.terms.append((i, sp.reaction, None))
            for b, q in sp.flux.items():
                if q.is_zero():
                    continue
                w = -disc.boundary_mass[b] / disc.mass
                self.terms.append((i, q, w))
        self.jac_terms = []
        for i, expr, w in self.terms:
            for j, name in enumerate(self.names):
                d = expr.derivative(name)
                if not d.is_zero():
                    self.jac_terms.append((i, j, d, w))
        self.empty = not self.terms
        self.diagonal = all(i == j for i, j, _, _ in self.jac_terms)
        # Dirichlet vertices of each species: their rates are prescribed, not computed
        self.masks = [d[0] for d in disc.dirichlet]

    def _env(self, t: float, u: np.ndarray) -> dict:
        env = self.disc.env(t)
        env.update(zip(self.names, u, strict=True))
        return env

    def rates(self, t: float, u: np.ndarray) -> np.ndarray:
        """f(u) at every vertex, shape (ns, nv)."""
        out = np.zeros_like(u)
        if self.empty:
            return out
        env = self._env(t, u)
        with np.errstate(all="ignore"):
            for i, expr, w in self.terms:
                val = expr.numpy(env)
                out[i] += val if w is None else w * val
        return out

    def jacobian(self, t: float, u: np.ndarray) -> np.ndarray:
        """∂f/∂u at every vertex, shape (nv, ns, ns); Dirichlet rows are zero."""
        jac = np.zeros((u.shape[1], self.ns, self.ns))
        if self.empty:
            return jac
        env = self._env(t, u)
        with np.errstate(all="ignore"):
            for i, j, d, w in self.jac_terms:
                val = d.numpy(env)
                jac[:, i, j] += val if w is None else w * val
        for i, dofs in enumerate(self.masks):
            if len(dofs):
                jac[dofs, i, :] = 0.0
        return jac
