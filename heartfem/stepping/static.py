"""Static equilibrium by Newton's method on the sparse ``jax.jacfwd`` tangent, with load stepping.

Solves ``r(x) = f_int(x) + s · f_ext(x, t) = 0`` on the free degrees of freedom for load factors
``s = 1/n, 2/n, …, 1`` (``ramp="load"``), or ``r(x) = f_int(x) + f_ext(x, t_k) = 0`` along the
effects' own time path ``t_k = t_0 + (t − t_0) k/n`` (``ramp="time"``: a tool moved in steps,
the natural continuation for contact, where scaling the penalty force is a poor one); the
viscous stress vanishes at rest.  The tangent ``∂r/∂x`` is assembled sparse from the quadrature
groups' point blocks (:func:`heartfem.jacobian.disc_force_jacobian`: FE tets and an EFG patch
alike), from each effect's local terms (follower pressure, tool contact) and, with a patch, from
the tool's contact at the patch's surface points (``Σ_s N_sᵀ (∂f/∂x_s) N_s``) — all by
``jax.jacfwd`` — and each Newton step is one ``scipy.sparse.linalg.spsolve`` (a dense solve for a
coarse mesh with a patch, whose tangent is dense: :func:`equilibrium_equations`), damped by a
backtracking line search on ``|r|`` (:func:`_backtrack`).  The free degrees
of freedom exclude held components and, with a patch, its frozen FE nodes and unused particle
slots.  Used for verification (Lamé sphere), quasi-static frames and static indentation studies.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..forces import internal_force
from ..jacobian import assemble_sparse, dense_force_jacobian, disc_force_jacobian, element_jacobians, local_jacobians

__all__ = ["StaticResult", "equilibrium_equations", "solve_static"]


@dataclasses.dataclass(frozen=True)
class StaticResult:
    """``x (N,3)`` equilibrium positions; per load step, Newton iterations and final residual norms."""

    x: np.ndarray
    converged: bool
    iterations: list
    residuals: list


def equilibrium_equations(model, params, *, dense_limit: int = 4000):
    """``(residual, tangent, free)`` of ``model``'s static equilibrium (see module docstring).

    ``residual(x, s, t)`` → ``(n, 3)``: internal force plus ``s`` × the effects' force at time
    ``t`` (jitted); ``tangent(x, s, t)`` → ``∂r/∂x`` restricted to the free degrees of freedom
    (node-major: x0, y0, z0, x1, …), ``scipy.sparse`` CSR or, for a patch, a dense ndarray;
    ``free``: those dofs' flat indices.
    With a patch and at most ``dense_limit`` nodes (FE nodes and particle slots) the point blocks
    are added into a dense matrix (:func:`heartfem.jacobian.dense_force_jacobian`: a coarse mesh
    with a patch couples a quarter of its dofs to each other, too dense for a sparse LU);
    otherwise they are summed sparse.
    """
    p = model.params(params)
    n = model.disc.n_nodes
    free = np.flatnonzero(~model.held().reshape(-1))
    zeros = jnp.zeros((n, 3), model.dtype)

    robin = [b for b in model.bound if b.rate_terms]  # Robin supports hold at every load factor

    @jax.jit
    def residual(x, s, t):
        r = internal_force(x, zeros, p, model.disc, False)
        ext = model.external_force(x, zeros, t)
        if ext is None:
            return r
        held = sum(b.force(x, zeros, t) for b in robin) if robin else 0.0
        return r + held + s * (ext - held)

    terms = [(np.asarray(sup), fn, data) for b in model.bound for sup, fn, data in b.local_terms() if fn is not None]
    rate = [(np.asarray(sup), fn, data) for b in robin for sup, fn, data in b.rate_terms]
    surf = model.disc.surface if model.patch is not None else None
    contact = model._particle_forces if surf is not None else []

    @jax.jit
    def blocks(x, s, t):
        out = [s * local_jacobians(lambda xl, *d: fn(xl, t, *d), x[jnp.asarray(sup)], *data) for sup, fn, data in terms]
        out += [local_jacobians(lambda xl, *d, fn=fn: fn(xl, jnp.zeros_like(xl), t, *d), x[jnp.asarray(sup)], *data)
                for sup, fn, data in rate]
        if contact:  # f_a = Σ_s N_sa f(x_s), x_s = Σ_b N_sb x_b  →  ∂f_a/∂x_b = Σ_s N_sa N_sb ∂f/∂x_s
            xs = surf.positions(x)[:, None, :]
            J = sum(local_jacobians(lambda xl: fn(xl, t), xs) for fn in contact)  # (S,3,3)
            vals = surf.values * surf.valid
            S, K = vals.shape
            out.append(s * jnp.einsum("sa,sb,sij->saibj", vals, vals, J).reshape(S, 3 * K, 3 * K))
        return out

    fe_blocks = jax.jit(lambda x: element_jacobians(x, None, p, model.disc, 0, damping=False))
    supports = [sup for sup, _, _ in terms] + [sup for sup, _, _ in rate] + ([np.asarray(surf.nodes)] if contact else [])

    def tangent(x, s, t):
        ext = sp.csr_matrix((3 * n, 3 * n))
        for sup, b in zip(supports, blocks(x, s, t)):
            ext = ext + assemble_sparse(b, sup, n)
        if model.patch is not None and n <= dense_limit:
            # a patch's points couple K² node pairs each (K ≈ 30–70 particles): added into a dense
            # matrix in XLA, not summed as scipy matrices chunk by chunk
            K = np.asarray(dense_force_jacobian(model.disc, x, p)) + ext.toarray()
            return K[np.ix_(free, free)]
        if model.disc.nodal is not None:  # the locking-free tet (heartfem.anp): local + star blocks
            K = disc_force_jacobian(model.disc, x, p)
        else:
            K = assemble_sparse(fe_blocks(x), model.disc.supports[0], n) if model.patch is None else \
                disc_force_jacobian(model.disc, x, p)
        return (K + ext).tocsr()[free][:, free]

    return residual, tangent, free


class BandedSolver:
    """``K⁻¹ b`` by SuperLU on the reverse Cuthill–McKee ordering of a tangent whose pattern is
    fixed (found on the first call and reused).  SciPy's ``spsolve`` (COLAMD) fills a quadratic-tet
    tangent ~4× more and is ~12× slower (8 820 dofs: 14.5 M factor entries, 8.7 s, against 4.0 M and
    0.7 s banded; measured on the project's 2-core VM).  An exactly singular matrix gives NaNs."""

    def __init__(self):
        self.order = None

    def __call__(self, K, b):
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        K = sp.csr_matrix(K)
        if self.order is None or self.order.size != K.shape[0]:
            self.order = reverse_cuthill_mckee(K, symmetric_mode=False)
        p = self.order
        y = np.empty_like(np.asarray(b, np.float64))
        try:
            y[p] = spla.splu(K[p][:, p].tocsc(), permc_spec="NATURAL").solve(np.asarray(b, np.float64)[p])
        except RuntimeError:  # exactly singular
            y[:] = np.nan
        return y


def solve_static(model, params, *, t: float = 0.0, load_steps: int = 5, tol: float = 1e-9,
                 max_iter: int = 30, x0=None, ramp: str = "load", t_start: float = 0.0) -> StaticResult:
    """Equilibrium of ``model`` under its effects evaluated at time ``t`` (see module docstring).

    ``tol`` is relative to the norm of the full external load at the rest position; a step also
    ends when Newton's increment falls below ``1e-10`` × the largest displacement (the round-off
    floor of a near-incompressible tangent, whose residual cannot reach ``tol``); ``ramp``
    "load" (scale the load at ``t``) or "time" (step the effects from ``t_start`` to ``t``).
    Raises ``RuntimeError`` naming the load step if Newton does not converge there.
    """
    if ramp not in ("load", "time"):
        raise ValueError(f"ramp must be 'load' or 'time', got {ramp!r}")
    residual, tangent, free = equilibrium_equations(model, params)
    n = model.disc.n_nodes
    steps = [((k / load_steps, t) if ramp == "load" else (1.0, t_start + (t - t_start) * k / load_steps))
             for k in range(1, load_steps + 1)]
    x = jnp.asarray(model.X if x0 is None else x0, model.dtype)
    tj = lambda q: jnp.asarray(q, model.dtype)  # noqa: E731
    scale = float(np.linalg.norm(np.asarray(residual(model.X, 1.0, tj(t))).reshape(-1)[free])) or 1.0
    its, res = [], []
    banded = BandedSolver()
    for k, (s, tk) in enumerate(steps, start=1):
        r_free = lambda y: np.asarray(residual(y, s, tj(tk)), np.float64).reshape(-1)[free]  # noqa: E731
        r = r_free(x)
        last = np.inf
        for it in range(max_iter + 1):
            rn = float(np.linalg.norm(r))
            moved = float(np.max(np.abs(np.asarray(x) - np.asarray(model.X)), initial=0.0))
            if rn <= tol * scale or (np.isfinite(rn) and last <= 1e-10 * moved):
                break
            if it == max_iter or not np.isfinite(rn):
                raise RuntimeError(
                    f"static Newton did not converge at load step {k}/{load_steps} (factor {s:.3g}, t = {tk:.6g}): "
                    f"|r| = {rn:.3e} after {it} iterations (target {tol * scale:.3e}); try more load_steps"
                )
            J = tangent(x, s, tj(tk))
            dx = np.linalg.solve(J, -r) if isinstance(J, np.ndarray) else banded(J, -r)
            full = np.zeros(3 * n)
            full[free] = dx
            last = float(np.max(np.abs(dx), initial=0.0))
            x, r = _backtrack(r_free, x, jnp.asarray(full.reshape(n, 3), model.dtype), rn)
        its.append(it)
        res.append(rn)
    return StaticResult(np.asarray(x), True, its, res)


def _backtrack(resid, x, step, rn: float, *, c: float = 1e-4, halvings: int = 6):
    """``(y, resid(y))`` for ``y = x + α·step`` at the first ``α = 1, ½, ¼, …`` with
    ``|r| ≤ (1 − c α)|r₀|`` (Armijo on |r|; ``rn = |r₀|``), so Newton's next iteration reuses the
    residual.

    The Newton step is a descent direction for ``½|r|²``, so a small enough ``α`` decreases
    ``|r|``; the full step is taken whenever it does (quadratic convergence near the solution is
    kept).  Contact needs it: a full step far from equilibrium can drive surface nodes deep into
    the tool, where the penalty force overshoots and Newton diverges.  If no ``α`` down to
    ``2⁻ʰᵃˡᵛⁱⁿᵍˢ`` decreases ``|r|`` the one with the smallest ``|r|`` is taken (Newton's
    iteration limit then reports the failure).
    """
    best, best_norm, alpha = None, np.inf, 1.0
    for _ in range(halvings + 1):
        y = x + alpha * step
        ry = resid(y)
        ny = float(np.linalg.norm(ry))
        if ny <= (1.0 - c * alpha) * rn:
            return y, ry
        if ny < best_norm:  # NaN compares False: never kept
            best, best_norm = (y, ry), ny
        alpha *= 0.5
    return (y, ry) if best is None else best  # every |r| NaN: the shortest step, whose NaN Newton reports
