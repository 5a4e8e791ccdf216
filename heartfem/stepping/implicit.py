"""Implicit time integration (BDF2) with Newton on the sparse ``jax.jacfwd`` tangent — differentiable.

Stiff slow problems — a beating heart whose elastic waves are ~100× faster than the cardiac cycle,
with a Kelvin–Voigt damper whose explicit limit ``Δt < 2/(ω² τ)`` is microseconds — are integrated
here with steps set by accuracy, not stability. Each step solves, for the free degrees of freedom,

    R(x) = M a(x) − f_int(x, v(x); θ) − f_ext(x, t_{n+1}) = 0,
    v(x) = (α x + h_x) / Δt,    a(x) = (α v(x) + h_v) / Δt,

with BDF2 (α = 3/2, h_x = −2 xₙ + ½ xₙ₋₁, h_v = −2 vₙ + ½ vₙ₋₁; the first step is backward Euler,
α = 1, h_x = −xₙ, h_v = −vₙ). ``inertia=False`` drops ``M a``: the quasi-static viscoelastic
limit. Newton's tangent ``∂R/∂x = (α/Δt)² M − K − (α/Δt) C − K_ext`` is assembled sparse from
``jax.jacfwd`` element blocks (of the element force with v tied to x) and of each effect's local
terms (follower pressure, tool), and each linear solve is SuperLU (scipy) through
``jax.pure_callback``.

Derivatives. A step is a ``jax.custom_jvp``: its tangent is the implicit-function theorem
``dx* = −(∂R/∂x)⁻¹ (∂R/∂(history, θ, t, Δt) · d(…))`` — one more factorisation at x* and one solve
per tangent, no differentiation through the Newton iterations. So ``jax.jacfwd`` of anything
computed from a trajectory with respect to four parameters costs about one extra Newton iteration
per step, and stores no trajectory. The solve is a ``lax.custom_linear_solve`` whose transpose
is the SuperLU solve with ``trans="T"``, so reverse mode (``jax.grad``) works too.  That tangent
at x* is assembled by one more pass of the Newton loop (the loop's own jacfwd blocks, not a second
copy of them), and the solve's matvec is its CSR product, not a jvp of R (which would put R's whole
graph into every derivative twice more): identify's residual Jacobian went from 18.4 k to 7.9 k
HLO lines and from 19 to 8 s of XLA compile.

The 0D closure. ``BDF2(circulation=Windkessel(...))`` (:mod:`heartfem.circulation`) makes the
cavity pressure p one more unknown of each step: ``R(x) − p g(x) = 0`` with g the unit follower
pressure on the cavity's faces, and one scalar row ``s(V(x), p) = 0`` chosen by the valves' phase
(switched once per step, before Newton).  Newton solves the bordered system ``[K −g; cᵀ d]`` by
block elimination with the one chord factorisation (two right-hand sides); the derivative rule
solves the same bordered system at (x*, p*) (docs/circulation.md).

Use. :class:`BDF2` is an integrator of the one driver (:mod:`heartfem.stepping.driver`):
``scene.compile(BDF2(inertia=True))`` (or ``"bdf2"``, ``"backward_euler"``), then
:func:`heartfem.simulate`.  Failure is a status, not an exception, inside jit (STYLE.md, after
diffrax): a step whose Newton iteration did not converge reports ``NOT_CONVERGED``, the driver's
monitor stops there and :meth:`Trajectory.raise_if_bad` raises :class:`ConvergenceError` naming the
frame and the time.  (Until this release, ``Implicit(model).run(...)`` returned an
``ImplicitResult`` without the initial frame; that class is gone.)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .. import anp
from .. import circulation as circ
from ..discretize import consistent_mass, element_masses
from ..effects import Pressure
from ..forces import internal_force, point_forces
from ..jacobian import local_jacobians
from ..laws import Params, params_like
from ..mesh import cavity_volume_function
from .driver import NOT_CONVERGED, OK, ConvergenceError, Integrator, State, StepInfo

__all__ = ["BDF2", "ConvergenceError"]


@dataclasses.dataclass(frozen=True)
class _Pattern:
    """The CSR pattern of the free–free tangent and where each block entry lands in it."""

    indptr: np.ndarray
    indices: np.ndarray
    slots: np.ndarray  # (n_entries,) position in data, nnz for entries touching a held dof
    nnz: int
    n: int


def _pattern(supports, n_nodes: int, free: np.ndarray) -> _Pattern:
    """``supports``: list of (M, K) node tables whose (3K × 3K) blocks are assembled (row 3k + i)."""
    index = -np.ones(3 * n_nodes, np.int64)
    index[free] = np.arange(free.size)
    rows, cols = [], []
    for sup in supports:
        sup = np.asarray(sup, np.int64)
        dof = (3 * sup[:, :, None] + np.arange(3)).reshape(sup.shape[0], -1)  # (M, 3K)
        rows.append(np.repeat(dof, dof.shape[1], axis=1).reshape(-1))
        cols.append(np.tile(dof, (1, dof.shape[1])).reshape(-1))
    r, c = index[np.concatenate(rows)], index[np.concatenate(cols)]
    ok = (r >= 0) & (c >= 0)
    n = free.size
    key = r[ok] * n + c[ok]
    uniq, inv = np.unique(key, return_inverse=True)
    slots = np.full(r.size, uniq.size, np.int64)
    slots[ok] = inv
    urow = uniq // n
    indptr = np.searchsorted(urow, np.arange(n + 1)).astype(np.int64)
    return _Pattern(indptr, (uniq % n).astype(np.int64), slots, int(uniq.size), n)


class _Factors:
    """A small memo of SuperLU factorisations keyed by random projections of the matrix values
    (so the solve stays a pure function of its inputs, safe behind ``jax.pure_callback``): the
    chord iterations, the refinement of the tangent solves and the transposed solves of reverse
    mode reuse one factorisation instead of repeating it.

    Every factorisation is made, used and freed on one worker thread: SciPy's SuperLU keeps its
    allocations in a per-thread list, and a factorisation freed on another thread than the one
    that made it is never released (measured: 550 kB lost per factorisation of a 366-dof tangent
    when XLA's callback threads evicted them — gigabytes over an L-BFGS fit).
    """

    def __init__(self, size: int = 16):
        from concurrent.futures import ThreadPoolExecutor

        self.size = size
        self.store: dict = {}
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="heartfem-superlu")

    def _get(self, pattern: _Pattern, data: np.ndarray, key: np.ndarray):
        key = (id(pattern), np.ascontiguousarray(key).tobytes())
        lu = self.store.pop(key, None)
        if lu is None:
            lu = False
            if np.all(np.isfinite(data)):
                try:
                    lu = spla.splu(sp.csc_matrix((data, pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n)),
                                   permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
                except RuntimeError:  # singular
                    lu = False
        self.store[key] = lu
        while len(self.store) > self.size:
            self.store.pop(next(iter(self.store)))
        return lu

    def solve(self, pattern: _Pattern, data, key, rhs: np.ndarray, trans: bool):
        """``A⁻¹ rhs`` (or ``A⁻ᵀ``; ``rhs`` (n, k)) with A the CSR (pattern, data), or None when A
        is singular or not finite — on the worker thread."""

        def work():
            lu = self._get(pattern, data, key)
            return None if lu is False else lu.solve(rhs, trans="N" if trans else "T")

        return self._worker.submit(work).result()


_FACTORS = _Factors()


def _host_solve(pattern: _Pattern, trans: bool, vals, key, b):
    """Solve A y = b (or Aᵀ y = b) with A the CSR (pattern, vals); batched over leading axes.

    A CSR matrix is the CSC of its transpose, so SuperLU factors Aᵀ and ``trans`` flips. A
    singular or non-finite matrix gives NaNs (the caller's status sees them).
    """
    vals = np.asarray(vals, np.float64)
    key = np.asarray(key, np.float64)
    b = np.asarray(b)
    out_dtype = b.dtype
    batch = np.broadcast_shapes(vals.shape[:-1], b.shape[:-1])
    V = np.broadcast_to(vals, batch + vals.shape[-1:]).reshape(-1, vals.shape[-1])
    Kk = np.broadcast_to(key, batch + key.shape[-1:]).reshape(-1, key.shape[-1])
    B = np.broadcast_to(b, batch + b.shape[-1:]).reshape(-1, b.shape[-1]).astype(np.float64)
    # one factorisation for all right-hand sides when the matrix is not batched (jacfwd tangents)
    groups = [(V[0], Kk[0], slice(None))] if int(np.prod(vals.shape[:-1], dtype=np.int64)) == 1 else \
        [(V[k], Kk[k], slice(k, k + 1)) for k in range(V.shape[0])]
    out = np.full_like(B, np.nan)
    for data, k, rows in groups:
        y = _FACTORS.solve(pattern, data, k, np.ascontiguousarray(B[rows].T), trans)
        if y is not None:
            out[rows] = y.T
    return out.reshape(batch + b.shape[-1:]).astype(out_dtype)


@dataclasses.dataclass(frozen=True)
class BDF2(Integrator):
    """BDF2 / chord-Newton on the sparse jacfwd tangent, differentiable (module docstring).

    Args:
        inertia: keep ``M a`` (the dynamics); False gives the quasi-static viscoelastic problem.
        order: 2 (BDF2, first step backward Euler) or 1 (backward Euler throughout).
        tol: Newton stops when the largest increment is below ``tol`` × the mesh size (default
            1e-9 in float64, 2e-5 in float32).
        max_iter: Newton iterations per step (more: the step reports ``NOT_CONVERGED``).
        exact_tangent: factorise ∂R/∂x at x* for the derivative solves (else refine with the chord).
        reverse: allow reverse mode (the transposed solve is traced).
        mass_matrix: ``"lumped"`` (the scene's lumped masses; HRZ for quadratic tets) or
            ``"consistent"`` (``M_ab = ρ ∫ N_a N_b``, :func:`heartfem.discretize.element_masses`, in
            the residual and the tangent; the model's effects then load with its row sums, the
            consistent body force, so a free body under gravity falls rigidly).
        circulation: a :class:`heartfem.circulation.Windkessel`: the pressure in the cavity its
            ``faces`` bound becomes an unknown of each step, coupled to the cavity volume through
            the valves' phase (the bordered Newton system of :meth:`_BoundBDF2._general_newton`); the run's
            ``Trajectory.extra`` is then a :class:`heartfem.circulation.CirculationRecord` (p, V,
            p_art, phase, valve flows per frame).  None (the default): no 0D closure.
        line_search: backtrack each Newton step (halve it, up to ``max_halvings`` times) until the
            residual's norm falls (:meth:`_BoundBDF2._general_newton`); None (the default): on
            with a circulation, off without (the plain loop, unchanged).  With ``max_iter=30`` it
            converges issue 21's static column (``column(8)``), where the plain loop stops.
        max_halvings: the line search's most halvings of one step.

    The compiled model's held components (``FixedNodes``) stay at their rest positions; its
    damping flag decides whether φ, ψ act.  FE scenes only (no refinement patch).  Stable at any
    Δt (A-stable): :mod:`heartfem.stability` bounds it by accuracy's Courant scale only.
    """

    inertia: bool = True
    order: int = 2
    tol: float | None = None
    max_iter: int = 12
    exact_tangent: bool = True
    reverse: bool = True
    mass_matrix: str = "lumped"
    circulation: circ.Windkessel | None = None
    line_search: bool | None = None
    max_halvings: int = 8
    name: ClassVar[str] = "bdf2"
    damped_formula: ClassVar[str] = "none (A-stable)"

    def __post_init__(self):
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 (backward Euler) or 2 (BDF2), got {self.order}")
        if self.mass_matrix not in ("lumped", "consistent"):
            raise ValueError(f"mass_matrix must be 'lumped' or 'consistent', got {self.mass_matrix!r}")
        if self.circulation is not None and not isinstance(self.circulation, circ.Windkessel):
            raise TypeError(f"BDF2.circulation must be a heartfem.circulation.Windkessel or None, "
                            f"got {type(self.circulation).__name__}")

    @property
    def courant_factor(self) -> float:  # an implicit step is not bounded by the explicit limit
        return math.inf

    def damped_limit(self, spec) -> float:
        return math.inf

    def bind(self, model) -> "_BoundBDF2":
        return _BoundBDF2(self, model)


def backward_euler(**options) -> BDF2:
    """Backward Euler throughout: :class:`BDF2` with ``order=1``."""
    return BDF2(order=1, **options)


class _Reference(NamedTuple):
    """θ with another reference geometry's gradients, weights and fibre frames per group."""

    params: object
    grads: tuple
    weights: tuple
    frames: tuple


class _BoundBDF2(Integrator):
    """:class:`BDF2` set up for one compiled model: free dofs, the tangent's sparsity pattern,
    the effects' local terms; the :class:`~heartfem.stepping.driver.Integrator` steps."""

    carries_state = True  # the BDF2 history and the chord matrix

    def __init__(self, spec: BDF2, model):
        if model.patch is not None:
            raise ValueError("BDF2 integrates FE scenes only (this scene has an EFG refinement)")
        self.spec, self.model = spec, model
        self.name = "backward_euler" if spec.order == 1 else spec.name
        self.courant_factor, self.damped_formula = spec.courant_factor, spec.damped_formula
        self.inertia, self.order, self.max_iter = spec.inertia, spec.order, int(spec.max_iter)
        self.exact_tangent, self.reverse = spec.exact_tangent, spec.reverse
        self.line_search = bool(spec.circulation is not None if spec.line_search is None else spec.line_search)
        self.max_halvings = int(spec.max_halvings)
        dtype = model.dtype
        tol = spec.tol
        if tol is None:
            tol = 1e-9 if dtype == jnp.float64 else 2e-5
        n = model.disc.n_nodes
        fixed = model.held()  # the FixedNodes components (an FE scene has no frozen dofs)
        self.fixed = fixed
        self.free = np.flatnonzero(~fixed.reshape(-1))
        self.terms = [(np.asarray(s), fn, d) for b in model.bound for s, fn, d in b.local_terms() if fn is not None]
        # velocity-dependent local terms (a Robin damper): their tangent ties v = (α x + h)/Δt
        self.rate_terms = [(np.asarray(s), fn, d) for b in model.bound for s, fn, d in b.rate_terms]
        sup0 = [np.asarray(model.disc.supports[0])]
        if model.disc.nodal is not None:  # the locking-free tet couples each node's star (heartfem.anp)
            sup0.append(np.asarray(model.disc.nodal.star))
        self.consistent = spec.mass_matrix == "consistent" and spec.inertia
        if self.consistent:  # element mass blocks M_e ⊗ I₃ on the mesh's elements
            tets = np.asarray(model.mesh.tets)
            Me = element_masses(model.mesh, model.scene.density)
            self._mass_support = tets
            self._mass_blocks = jnp.asarray(np.einsum("eab,ij->eaibj", Me, np.eye(3)).reshape(
                len(tets), 3 * tets.shape[1], 3 * tets.shape[1]), model.dtype)
            M = consistent_mass(model.mesh, model.scene.density).tocoo()
            self._mass_coo = (jnp.asarray(M.row, jnp.int32), jnp.asarray(M.col, jnp.int32), jnp.asarray(M.data, model.dtype))
        else:
            self._mass_support = np.arange(n)[:, None]
        self.circulation = spec.circulation
        cavity_support = []
        if self.circulation is not None:  # the cavity pressure's unit force on its faces and the closed volume
            faces = self.circulation.faces
            unit = Pressure(faces).bind(model.mesh, np.asarray(model.disc.mass), dtype)  # p = 1: ∂f/∂p
            (self._cavity_faces, self._cavity_fn), = unit.terms
            self._cavity_force = unit.force
            self._volume = cavity_volume_function(model.mesh, faces)
            cavity_support = [np.asarray(self._cavity_faces)]
        self.pattern = _pattern(sup0 + [s for s, _, _ in self.terms] + [s for s, _, _ in self.rate_terms]
                                + [self._mass_support] + cavity_support, n, self.free)
        self._csr_rows = np.repeat(np.arange(self.pattern.n), np.diff(self.pattern.indptr)).astype(np.int32)
        pts = np.asarray(model.mesh.points)
        self.xtol = float(tol) * float(np.linalg.norm(pts.max(0) - pts.min(0)))
        self._mass = jnp.asarray(np.repeat(np.asarray(model.disc.mass, np.float64), 3).reshape(n, 3), dtype)
        self._free = jnp.asarray(self.free, jnp.int32)
        self.contraction, self.refine_tol, self.max_refine = 0.25, 1e-12 if dtype == jnp.float64 else 1e-6, 40
        self._proj = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (2, self.pattern.nnz)), dtype)
        self._solve = jax.custom_jvp(self._newton)
        self._solve.defjvp(self._newton_jvp)
        if self.circulation is not None:
            self.ptol = float(tol) * self.circulation.tolerance_scale
            self._solve_c = jax.custom_jvp(self._newton_c)
            self._solve_c.defjvp(self._newton_c_jvp)

    def damped_limit(self, spec) -> float:
        return math.inf

    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other

    # ------------------------------------------------------------------ residual and tangent
    def _with_reference(self, model, params):
        """θ, or θ with the (traced) reference geometry of ``model``'s discretization when it is not
        the bound one (another reference of the same mesh: :func:`heartfem.reference_discretization`)
        — carried with θ through the solves, so their implicit derivatives reach it."""
        disc = model.disc
        if disc is self.model.disc or not model.other_disc:
            return params
        return _Reference(params, tuple(disc.grads), tuple(disc.weights), tuple(disc.frames))

    def check_disc(self, disc) -> None:
        """Refuse (``ValueError``) a discretization this BDF2 cannot step in place of its own: other
        supports or formulation, or another mass (its mass matrix and tangent blocks are bound)."""
        own = self.model.disc
        if [np.shape(a) for a in disc.supports] != [np.shape(a) for a in own.supports] or disc.nodal is not None:
            raise ValueError("BDF2: another discretization must have the bound one's supports (another reference "
                             "of the same mesh)")
        if disc.mass is not own.mass:
            raise ValueError("BDF2: another discretization must keep the bound one's mass (the same array: "
                             "heartfem.reference_discretization changes the reference geometry only)")

    def _split(self, p):
        """``(θ, discretization)`` of a solve's parameters (:meth:`_with_reference`)."""
        if not isinstance(p, _Reference):
            return p, self.model.disc
        disc = dataclasses.replace(self.model.disc, grads=p.grads, weights=p.weights, frames=p.frames, native=None,
                                   native_groups=())
        return p.params, disc

    def _velocity(self, x, hx, alpha, dt):
        return (alpha * x + hx) / dt

    def residual(self, x, hx, hv, p: Params, t, dt, alpha):
        """``R(x)`` (N, 3) of one step (module docstring); zero where components are held."""
        m = self.model
        p, disc = self._split(p)
        v = self._velocity(x, hx, alpha, dt)
        f = internal_force(x, v, p, disc, m.damping)
        ext = m.external_force(x, v, t)
        r = -f if ext is None else -(f + ext)
        if self.inertia:
            r = r + self._mass_times((alpha * v + hv) / dt)
        return r

    def _mass_times(self, a):
        """``M a`` (N, 3): lumped, or the consistent ``Σ_b M_ab a_b``."""
        if not self.consistent:
            return self._mass * a
        rows, cols, vals = self._mass_coo
        return jax.ops.segment_sum(vals[:, None] * a[cols], rows, num_segments=a.shape[0])

    def _free_vec(self, y):
        return y.reshape(-1)[self._free]

    def _embed(self, x0, y_free):
        return x0.reshape(-1).at[self._free].set(y_free, unique_indices=True).reshape(x0.shape)

    def tangent_values(self, x, hx, p: Params, t, dt, alpha, cavity_pressure=None):
        """CSR data (nnz,) of ``∂R/∂x`` on the free dofs, from ``jax.jacfwd`` blocks; with a
        circulation, ``cavity_pressure`` p adds the follower-pressure stiffness ``−p ∂g/∂x``."""
        m = self.model
        p, disc = self._split(p)
        sup, grad, w = disc.supports[0], disc.grads[0], disc.weights[0]

        frame = disc.frame(0)
        fr = () if frame is None else (frame,)  # an anisotropic law's fibre frames, mapped with the elements
        if disc.nodal is not None:  # the locking-free tet: local and star blocks of ∂f/∂x, v tied to x
            blocks = [-b.reshape(-1) for _, b in anp.tangent_blocks(x, p, disc, m.damping, tie=(hx, alpha, dt))]
        elif all(jnp.ndim(q) == 0 for q in p):
            def elem(xe, he, g, we, *f):
                return point_forces(xe, (alpha * xe + he) / dt, g, we, p, m.damping, disc.law, *f)

            blocks = [-local_jacobians(elem, x[sup], hx[sup], grad, w, *fr).reshape(-1)]
        else:  # regional θ: one value per element, mapped with it
            def elem(xe, he, g, we, pe, *f):
                return point_forces(xe, (alpha * xe + he) / dt, g, we, pe, m.damping, disc.law, *f)

            pq = params_like(p, (jnp.broadcast_to(q, w.shape) for q in p))
            blocks = [-local_jacobians(elem, x[sup], hx[sup], grad, w, pq, *fr).reshape(-1)]
        for s, fn, d in self.terms:
            blocks.append(-local_jacobians(lambda xl, *de: fn(xl, t, *de), x[jnp.asarray(s)], *d).reshape(-1))
        for s, fn, d in self.rate_terms:
            tied = lambda xl, hl, *de, fn=fn: fn(xl, (alpha * xl + hl) / dt, t, *de)  # noqa: E731
            blocks.append(-local_jacobians(tied, x[jnp.asarray(s)], hx[jnp.asarray(s)], *d).reshape(-1))
        if self.consistent:
            blocks.append((((alpha / dt) ** 2) * self._mass_blocks).reshape(-1))
        elif self.inertia:
            blocks.append(jnp.broadcast_to(((alpha / dt) ** 2) * self._mass[:, :, None] * jnp.eye(3, dtype=x.dtype)[None],
                                           (x.shape[0], 3, 3)).reshape(-1))
        else:
            blocks.append(jnp.zeros(9 * x.shape[0], x.dtype))
        if cavity_pressure is not None:
            unit = lambda xl: self._cavity_fn(xl, t)  # noqa: E731
            blocks.append(-(cavity_pressure * local_jacobians(unit, x[jnp.asarray(self._cavity_faces)])).reshape(-1))
        data = jnp.concatenate(blocks)
        return jnp.zeros(self.pattern.nnz + 1, x.dtype).at[jnp.asarray(self.pattern.slots)].add(data)[:-1]

    def factor(self, vals):
        """A chord matrix: the CSR data (nnz,) with a key (2,) for the host's factorisation memo
        (two random projections of the data: equal keys mean equal matrices)."""
        return vals, jnp.stack([jnp.dot(vals, self._proj[0]), jnp.dot(vals, self._proj[1])])

    def _linear_solve(self, mat, b, trans=False):
        vals, key = mat
        shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
        return jax.pure_callback(functools.partial(_host_solve, self.pattern, trans), shape, vals, key, b,
                                 vmap_method="expand_dims")

    def _refined_solve(self, mat, op, b, trans: bool):
        """Solve ``op(y) = b`` (op: the exact tangent, or its transpose) by iterative refinement
        preconditioned with the chord factorisation ``mat`` (one solve per iteration); to a
        relative residual of ``refine_tol`` within ``max_refine`` iterations."""
        solve = lambda c: self._linear_solve(mat, c, trans=trans)  # noqa: E731
        bn = jnp.max(jnp.abs(b))
        tol = self.refine_tol * bn

        def cond(c):
            _, res, k = c
            return (k == 0) | ((k <= self.max_refine) & (jnp.max(jnp.abs(res)) > tol))

        def body(c):  # the first pass is the plain solve y = A⁻¹b: op is traced once
            y, res, k = c
            y = y + solve(res)
            return y, b - op(y), k + 1

        y, _, _ = jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, jnp.asarray(0, jnp.int32)))
        return y

    # ------------------------------------------------------------------ one step
    def _newton(self, guess, mat, hx, hv, p, t, dt, alpha):
        """Chord–Newton from ``guess`` with the chord matrix ``mat`` (see :meth:`factor`).

        Returns (x*, iterations as a float — ``max_iter + 1`` if not converged —, the chord matrix
        last used). The matrix is re-assembled at the current iterate when an iteration fails to
        shrink the increment by half (or at the first iteration when ``mat`` holds no matrix yet):
        within a step, and from one step to the next, the tangent changes little, so most
        iterations cost one residual and one solve with a memoised factorisation.
        """
        return self._chord_newton(guess, mat, hx, hv, p, t, dt, alpha, tangent_at_end=False)

    def _chord_newton(self, guess, mat, hx, hv, p, t, dt, alpha, *, tangent_at_end: bool):
        """:meth:`_newton`; with ``tangent_at_end`` one more pass of the loop assembles (and
        factorises) ∂R/∂x at x* and returns it as the matrix, x and the iteration count unchanged —
        the derivative's exact tangent from the loop's own assembly, so the graph holds one copy
        of the jacfwd blocks, not two.  With ``line_search``, :meth:`_general_newton`'s loop."""
        if self.line_search:
            x, _, it, m = self._general_newton(guess, jnp.zeros((), guess.dtype), mat, hx, hv, p, t, dt, alpha, None,
                                               tangent_at_end=tangent_at_end)
            return x, it, m

        def going(it, step):
            return (it < self.max_iter) & (step > self.xtol)

        def cond(c):
            _, _, it, step, _, ended = c
            return going(it, step) | (tangent_at_end & ~ended)

        def body(c):
            x, m, it, step_prev, slow, _ = c
            ending = ~going(it, step_prev)  # only reached with tangent_at_end: assemble at x*, do not step
            m = jax.lax.cond(slow | ending, lambda: self.factor(self.tangent_values(x, hx, p, t, dt, alpha)), lambda: m)

            def newton_step():
                return self._linear_solve(m, -self._free_vec(self.residual(x, hx, hv, p, t, dt, alpha)))

            dx = jax.lax.cond(ending, lambda: jnp.zeros(self.free.size, x.dtype), newton_step) if tangent_at_end \
                else newton_step()
            step = jnp.max(jnp.abs(dx))
            step = jnp.where(jnp.isfinite(step), step, 0.0)  # a NaN ends the loop; the caller sees it
            x_new = self._embed(x, self._free_vec(x) + dx)
            return (jnp.where(ending, x, x_new), m, jnp.where(ending, it, it + 1), jnp.where(ending, step_prev, step),
                    step > self.contraction * step_prev, ending)

        inf = jnp.asarray(jnp.inf, guess.dtype)
        fresh = ~jnp.all(jnp.isfinite(mat[0]))
        init = (guess, mat, jnp.asarray(0, jnp.int32), inf, fresh, jnp.asarray(False))
        x, m, it, step, _, _ = jax.lax.while_loop(cond, body, init)
        bad = (step > self.xtol) | ~jnp.all(jnp.isfinite(x))
        return x, jnp.where(bad, self.max_iter + 1, it).astype(x.dtype), m

    def _newton_jvp(self, primals, tangents):
        guess, mat, hx, hv, p, t, dt, alpha = primals  # guess, chord matrix and α carry no tangent
        _, _, dhx, dhv, dp, dt_t, ddt, _ = tangents
        x, it, m = self._chord_newton(*primals, tangent_at_end=self.exact_tangent)
        xf = self._free_vec(x)

        def r_in(hx, hv, p, t, dt):
            return self._free_vec(self.residual(x, hx, hv, p, t, dt, alpha))

        _, dr = jax.jvp(r_in, (hx, hv, p, t, dt), (dhx, dhv, dp, dt_t, ddt))
        if self.exact_tangent:  # m is ∂R/∂x at x* itself: the refinement then ends at once,
            vals = m[0]  # and its matvec is the CSR product
            rows, cols = jnp.asarray(self._csr_rows), jnp.asarray(self.pattern.indices, jnp.int32)

            def matvec(u):  # = the jvp of R in x (the same jacfwd blocks), a few ops instead of R's graph
                return jax.ops.segment_sum(vals * u[cols], rows, num_segments=self.pattern.n,
                                           indices_are_sorted=True)
        else:
            def matvec(u):
                return jax.jvp(lambda y: self._free_vec(self.residual(self._embed(x, y), hx, hv, p, t, dt, alpha)),
                               (xf,), (u,))[1]

        du = jax.lax.custom_linear_solve(
            matvec, -dr,
            solve=lambda op, b: self._refined_solve(m, op, b, False),
            transpose_solve=(lambda op, b: self._refined_solve(m, op, b, True)) if self.reverse else None,
        )
        dx = jnp.zeros_like(x).reshape(-1).at[self._free].set(du, unique_indices=True).reshape(x.shape)
        zero_m = (jnp.zeros_like(m[0]), jnp.zeros_like(m[1]))
        return (x, it, m), (dx, jnp.zeros_like(it), zero_m)

    # ------------------------------------------------------------------ the 0D closure: the cavity pressure
    def _residual_c(self, x, pc, hx, hv, p, t, dt, alpha):
        """``R(x) − p g(x)`` (N, 3): the step's residual with the cavity pressure ``pc`` on the
        cavity's faces (``g`` the unit-pressure force, ∂f/∂p)."""
        return self.residual(x, hx, hv, p, t, dt, alpha) - pc * self._cavity_force(x, None, t)

    def _cavity_terms(self, x, pc, t, cin, alpha, dt):
        """The border of the Newton matrix at (x, p): ``g`` (free) the unit-pressure force, ``c``
        (free) = ∂s/∂x = (∂s/∂V) ∇V(x), ``d`` = ∂s/∂p, and the phase's row ``s`` itself."""
        phase, prm, hV, hpa, Vc = cin
        g = self._free_vec(self._cavity_force(x, None, t))
        V, dV = jax.value_and_grad(self._volume)(x)

        def row(V_, p_):
            return circ.phase_residual(V_, p_, phase, prm, hV, hpa, Vc, alpha, dt)

        sV, sp = jax.grad(row, argnums=(0, 1))(V, pc)
        return g, sV * self._free_vec(dV), sp, row(V, pc)

    def _newton_c(self, guess, pguess, mat, hx, hv, p, t, dt, alpha, cin):
        """Chord–Newton on (x, p) for a step with the 0D closure (:meth:`_general_newton` with ``cin``)."""
        return self._general_newton(guess, pguess, mat, hx, hv, p, t, dt, alpha, cin, tangent_at_end=False)

    def _general_newton(self, guess, pguess, mat, hx, hv, p, t, dt, alpha, cin, *, tangent_at_end: bool):
        """The chord–Newton loop of :meth:`_chord_newton`, with the cavity pressure p as one more
        unknown when ``cin`` is not None — each iteration then solves the bordered system

            [K  −g] [Δx]     [r]
            [cᵀ  d] [Δp] = − [s]

        by block elimination with the one (chord) factorisation of K: a = −K⁻¹r and b = K⁻¹g in one
        solve of two right-hand sides, then ``Δp = −(s + cᵀa)/(d + cᵀb)``, ``Δx = a + Δp b``; it stops
        when the largest Δx is below ``xtol`` and |Δp| below ``ptol`` — and with a backtracking line
        search when ``line_search``:
        the step ``λ (Δx, Δp)`` is halved (λ = 1, ½, … 2⁻ᵏ, k ≤ ``max_halvings``) until the
        residual's 2-norm falls, ``|R(x + λΔx)| ≤ (1 − 10⁻⁴ λ) |R(x)|`` (a non-finite residual
        fails; with a cavity the merit adds the row, ``(|g| s / (d + cᵀK⁻¹g))²`` — the pressure step
        the row alone asks for, as a force — to |R|²), except near convergence (max |Δx| ≤ 100 xtol, where rounding rules ‖R‖); a
        shortened step re-assembles the tangent at the point it reaches.  Convergence is judged
        on the full increment (Δx, Δp), never on the shortened one.  Returns (x*, p* — 0 without
        a cavity —, iterations as a float, chord matrix)."""
        cavity = cin is not None
        scale = self.xtol / self.ptol if cavity else 0.0  # |Δp| measured in xtol's units

        def resid(x, pc):
            if cavity:
                return self._free_vec(self._residual_c(x, pc, hx, hv, p, t, dt, alpha))
            return self._free_vec(self.residual(x, hx, hv, p, t, dt, alpha))

        def going(it, step):
            return (it < self.max_iter) & (step > self.xtol)

        def cond(c):
            *_, it, step, _, ended, _ = c
            return going(it, step) | (tangent_at_end & ~ended)

        def body(c):
            x, pc, m, it, step_prev, slow, _, r = c
            ending = ~going(it, step_prev)
            m = jax.lax.cond(slow | ending, lambda: self.factor(self.tangent_values(x, hx, p, t, dt, alpha,
                                                                                    pc if cavity else None)),
                             lambda: m)

            def newton_step():
                if cavity:
                    g, c_row, d, s = self._cavity_terms(x, pc, t, cin, alpha, dt)
                    # one callback, one factorisation, two right-hand sides (the matrix with a batch axis of 1)
                    ab = self._linear_solve((m[0][None], m[1][None]), jnp.stack([-r, g]))
                    a, b = ab[0], ab[1]
                    schur = d + jnp.dot(c_row, b)
                    dp = -(s + jnp.dot(c_row, a)) / schur
                    dx = a + dp * b
                    # the row's share of the merit, in force units: the pressure change it asks for
                    # alone (s / Schur) times |g|
                    w = jnp.linalg.norm(g) / jnp.abs(schur)
                    _, _, hV, hpa, Vc = cin

                    def merit(xt, pt, rt):
                        st = circ.phase_residual(self._volume(xt), pt, cin[0], cin[1], hV, hpa, Vc, alpha, dt)
                        return jnp.sqrt(jnp.sum(rt * rt) + (w * st) ** 2)

                    m0 = jnp.sqrt(jnp.sum(r * r) + (w * s) ** 2)
                else:
                    dx, dp = self._linear_solve(m, -r), jnp.zeros((), x.dtype)

                    def merit(xt, pt, rt):
                        return jnp.linalg.norm(rt)

                    m0 = jnp.linalg.norm(r)

                def trial(lam):
                    xt = self._embed(x, self._free_vec(x) + lam * dx)
                    return xt, pc + lam * dp, resid(xt, pc + lam * dp)

                one = jnp.ones((), x.dtype)
                xt, pt, rt = trial(one)
                if self.line_search:
                    near = jnp.max(jnp.abs(dx)) <= 100.0 * self.xtol

                    def worse(lam, xt, pt, rt):
                        return ~near & ~(merit(xt, pt, rt) <= (1.0 - 1e-4 * lam) * m0)

                    def ls_cond(st):
                        lam, k, xt, pt, rt = st
                        return worse(lam, xt, pt, rt) & (k < self.max_halvings)

                    def ls_body(st):
                        lam, k, *_ = st
                        return (0.5 * lam, k + 1, *trial(0.5 * lam))

                    lam, _, xt, pt, rt = jax.lax.while_loop(ls_cond, ls_body, (one, jnp.asarray(0, jnp.int32), xt, pt, rt))
                else:
                    lam = one
                return dx, dp, lam, xt, pt, rt

            def no_step():
                z = jnp.zeros((), x.dtype)
                return jnp.zeros(self.free.size, x.dtype), z, z + 1.0, x, pc, r

            dx, dp, lam, xt, pt, rt = jax.lax.cond(ending, no_step, newton_step) if tangent_at_end else newton_step()
            step = jnp.maximum(jnp.max(jnp.abs(dx)), scale * jnp.abs(dp))
            step = jnp.where(jnp.isfinite(step), step, 0.0)  # a NaN ends the loop; the caller sees it
            return (jnp.where(ending, x, xt), jnp.where(ending, pc, pt), m, jnp.where(ending, it, it + 1),
                    jnp.where(ending, step_prev, step), (step > self.contraction * step_prev) | (lam < 1.0), ending,
                    jnp.where(ending, r, rt))

        inf = jnp.asarray(jnp.inf, guess.dtype)
        fresh = ~jnp.all(jnp.isfinite(mat[0]))
        init = (guess, pguess, mat, jnp.asarray(0, jnp.int32), inf, fresh, jnp.asarray(False), resid(guess, pguess))
        x, pc, m, it, step, _, _, _ = jax.lax.while_loop(cond, body, init)
        bad = (step > self.xtol) | ~jnp.all(jnp.isfinite(x)) | ~jnp.isfinite(pc)
        return x, pc, jnp.where(bad, self.max_iter + 1, it).astype(x.dtype), m

    def _newton_c_jvp(self, primals, tangents):
        """The implicit-function derivative of (x*, p*) through the same bordered system as
        Newton's: ``[K −g; cᵀ d] [dx; dp] = −[∂R · d(hx, hv, θ, t, Δt); ∂s · d(params, hV, hpa,
        V_closed, Δt)]`` at (x*, p*), K the exact tangent there; solved by block elimination (two
        refined K solves), and transposed (two Kᵀ solves) for reverse mode."""
        guess, pguess, mat, hx, hv, p, t, dt, alpha, cin = primals
        _, _, _, dhx, dhv, dp, dt_t, ddt, _, dcin = tangents
        phase, prm, hV, hpa, Vc = cin
        _, dprm, dhV, dhpa, dVc = dcin
        x, pc, it, m = self._general_newton(*primals, tangent_at_end=self.exact_tangent)
        xf = self._free_vec(x)

        def r_in(hx, hv, p, t, dt):
            return self._free_vec(self._residual_c(x, pc, hx, hv, p, t, dt, alpha))

        _, dr = jax.jvp(r_in, (hx, hv, p, t, dt), (dhx, dhv, dp, dt_t, ddt))
        V = self._volume(x)

        def s_in(prm, hV, hpa, Vc, dt):
            return circ.phase_residual(V, pc, phase, prm, hV, hpa, Vc, alpha, dt)

        _, ds = jax.jvp(s_in, (prm, hV, hpa, Vc, dt), (dprm, dhV, dhpa, dVc, ddt))
        g, c_row, d, _ = self._cavity_terms(x, pc, t, cin, alpha, dt)
        if self.exact_tangent:
            vals = m[0]
            rows, cols = jnp.asarray(self._csr_rows), jnp.asarray(self.pattern.indices, jnp.int32)

            def kmv(u):
                return jax.ops.segment_sum(vals * u[cols], rows, num_segments=self.pattern.n, indices_are_sorted=True)
        else:
            def kmv(u):
                return jax.jvp(lambda y: self._free_vec(self._residual_c(self._embed(x, y), pc, hx, hv, p, t, dt, alpha)),
                               (xf,), (u,))[1]

        def matvec(u):
            ux, up = u
            return kmv(ux) - g * up, jnp.dot(c_row, ux) + d * up

        def solve(op, b):
            bx, bs = b
            K = lambda y: op((y, jnp.zeros((), y.dtype)))[0]  # noqa: E731
            y1, y2 = self._refined_solve(m, K, bx, False), self._refined_solve(m, K, g, False)
            pi = (bs - jnp.dot(c_row, y1)) / (d + jnp.dot(c_row, y2))
            return y1 + pi * y2, pi

        def transpose_solve(op_t, b):  # [Kᵀ c; −gᵀ d] [y; η] = [bx; bs]
            bx, bs = b
            KT = lambda y: op_t((y, jnp.zeros((), y.dtype)))[0]  # noqa: E731
            z1, z2 = self._refined_solve(m, KT, bx, True), self._refined_solve(m, KT, c_row, True)
            eta = (bs + jnp.dot(g, z1)) / (d + jnp.dot(g, z2))
            return z1 - eta * z2, eta

        du, dpc = jax.lax.custom_linear_solve(matvec, (-dr, -ds), solve=solve,
                                              transpose_solve=transpose_solve if self.reverse else None)
        dx = jnp.zeros_like(x).reshape(-1).at[self._free].set(du, unique_indices=True).reshape(x.shape)
        zero_m = (jnp.zeros_like(m[0]), jnp.zeros_like(m[1]))
        return (x, pc, it, m), (dx, dpc, jnp.zeros_like(it), zero_m)

    def _step_c(self, state, solver_state, params, dt, t):
        """One step with the 0D closure: the valves switch from the state at t (once, before
        Newton), then (x, p) solve the structure and the phase's row together; V, dV/dt and the
        arterial pressure follow from the solution (:mod:`heartfem.circulation`)."""
        xp, vp, mat, first, dt_hist, cs = solver_state
        first = first | (jnp.asarray(dt, dt_hist.dtype) != dt_hist)
        cs = circ.switch_valves(cs)
        x, v = state.x, state.v
        bdf1 = first | (self.order == 1)
        alpha = jnp.where(bdf1, 1.0, 1.5).astype(x.dtype)
        hx = jnp.where(bdf1, -x, -2.0 * x + 0.5 * xp)
        hv = jnp.where(bdf1, -v, -2.0 * v + 0.5 * vp)
        hV = jnp.where(bdf1, -cs.V, -2.0 * cs.V + 0.5 * cs.V_prev)
        hpa = jnp.where(bdf1, -cs.p_art, -2.0 * cs.p_art + 0.5 * cs.p_art_prev)
        guess = jnp.where(first, x + dt * v, 2.0 * x - xp)
        pguess = jnp.where(first, cs.p, 2.0 * cs.p - cs.p_prev)
        mat = jax.tree.map(jax.lax.stop_gradient, mat)
        cin = (cs.phase, cs.params, hV, hpa, cs.V_closed)
        xn, pn, it, mat = self._solve_c(jax.lax.stop_gradient(guess), jax.lax.stop_gradient(pguess), mat, hx, hv,
                                        params, t + dt, dt, alpha, cin)
        vn = self._velocity(xn, hx, alpha, dt)
        Vn = self._volume(xn)
        dVdt = (alpha * Vn + hV) / dt
        pa = circ.arterial_pressure(cs.phase, pn, dVdt, cs.params, hpa, alpha, dt)
        cs = cs._replace(p=pn, p_prev=cs.p, p_art=pa, p_art_prev=cs.p_art, V=Vn, V_prev=cs.V, dVdt=dVdt)
        it = jax.lax.stop_gradient(it).astype(jnp.int32)
        status = jnp.where(it > self.max_iter, NOT_CONVERGED, OK).astype(jnp.int32)
        return State(xn, vn), (x, v, mat, jnp.asarray(False), jnp.asarray(dt, dt_hist.dtype), cs), StepInfo(status, it)

    def record(self, solver_state):
        """With a circulation, the frame's :class:`heartfem.circulation.CirculationRecord`; else None."""
        if self.circulation is None:
            return None
        cs = solver_state[-1]
        zero = jnp.zeros_like(cs.dVdt)
        if self.circulation.valves == "smooth":  # the flows from the valve laws, the phase from the pressures
            prm = cs.params
            q_mi = circ.mitral_flow(cs.p, prm)
            return circ.CirculationRecord(cs.p, cs.V, cs.p_art, circ.smooth_phase(cs.p, cs.p_prev, cs.p_art, prm),
                                          q_mi, q_mi - cs.dVdt)
        return circ.CirculationRecord(cs.p, cs.V, cs.p_art, cs.phase, jnp.where(cs.phase == circ.FILLING, cs.dVdt, zero),
                                      jnp.where(cs.phase == circ.EJECTION, -cs.dVdt, zero))

    def newton_step(self, x, x_prev, v, v_prev, mat, p: Params, t_next, dt, first):
        """One step from (xₙ, xₙ₋₁, vₙ, vₙ₋₁) to (xₙ₊₁, vₙ₊₁) at ``t_next`` with the chord matrix
        ``mat``; returns (x, v, iterations, chord matrix).

        ``first`` (a traced bool) selects backward Euler (no history yet) over BDF2.
        """
        bdf1 = first | (self.order == 1)
        alpha = jnp.where(bdf1, 1.0, 1.5).astype(x.dtype)
        hx = jnp.where(bdf1, -x, -2.0 * x + 0.5 * x_prev)
        hv = jnp.where(bdf1, -v, -2.0 * v + 0.5 * v_prev)
        guess = jnp.where(first, x + dt * v, 2.0 * x - x_prev)
        mat = jax.tree.map(jax.lax.stop_gradient, mat)
        xn, it, mat = self._solve(jax.lax.stop_gradient(guess), mat, hx, hv, p, t_next, dt, alpha)
        return xn, self._velocity(xn, hx, alpha, dt), jax.lax.stop_gradient(it).astype(jnp.int32), mat

    # ------------------------------------------------------------------ the driver's protocol
    def init(self, model, state0, params, dt, t0, circulation=None):
        """``(x_prev, v_prev, chord matrix, first, Δt of the history)``: no history yet, and no chord
        matrix (NaN data makes the first iteration assemble one).  With a circulation, a sixth entry,
        its :class:`heartfem.circulation.CirculationState` at the start; ``circulation`` (a
        :class:`heartfem.circulation.CirculationParams`, traced) replaces the Windkessel's values
        (:func:`heartfem.circulation.initial_solver_state`)."""
        x0 = state0.x
        mat0 = (jnp.full(self.pattern.nnz, jnp.nan, x0.dtype), jnp.zeros(2, x0.dtype))
        base = (x0, state0.v, mat0, jnp.asarray(True), jnp.asarray(dt, x0.dtype))
        if self.circulation is None:
            if circulation is not None:
                raise ValueError("BDF2.init: circulation parameters given, but this BDF2 has no circulation")
            return base
        w, dtype = self.circulation, x0.dtype
        prm = w.params(dtype) if circulation is None else circ.CirculationParams(
            *(jnp.asarray(q, dtype) for q in circulation))
        V0 = self._volume(x0)
        p0 = prm.p_atrial if w.p0 is None else jnp.asarray(w.p0, dtype)
        pa0 = jnp.asarray(w.p_art0, dtype)
        cs = circ.CirculationState(jnp.asarray(w.phase_index, jnp.int32), p0, p0, pa0, pa0, V0, V0, V0,
                                   jnp.zeros((), dtype), prm)
        return base + (cs,)

    def step(self, model, state, solver_state, params, dt, t):
        """One step; a history made with another Δt (a run continued with a new step) restarts
        with backward Euler — the fixed-step BDF2 formula would be wrong there."""
        params = self._with_reference(model, params)
        if self.circulation is not None:
            return self._step_c(state, solver_state, params, dt, t)
        xp, vp, mat, first, dt_hist = solver_state
        first = first | (jnp.asarray(dt, dt_hist.dtype) != dt_hist)
        xn, vn, it, mat = self.newton_step(state.x, xp, state.v, vp, mat, params, t + dt, dt, first)
        status = jnp.where(it > self.max_iter, NOT_CONVERGED, OK).astype(jnp.int32)
        return (State(xn, vn), (state.x, state.v, mat, jnp.asarray(False), jnp.asarray(dt, dt_hist.dtype)),
                StepInfo(status, it))
