"""Static equilibrium by Newton's method on the sparse ``jax.jacfwd`` tangent, with load stepping.

Solves ``r(x) = f_int(x) + s · f_ext(x, t) = 0`` on the free degrees of freedom for load factors
``s = 1/n, 2/n, …, 1`` (the viscous stress vanishes at rest).  The tangent ``∂r/∂x`` is
assembled sparse from element blocks (:func:`heartfem.jacobian.element_jacobians`) and from
each effect's local terms (follower pressure, tool contact) — all by ``jax.jacfwd`` — and each
Newton step is one ``scipy.sparse.linalg.spsolve``.  Used for verification (Lamé sphere) and for
quasi-static frames.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .forces import internal_force
from .jacobian import assemble_sparse, element_jacobians, local_jacobians
from .scene import Model

__all__ = ["StaticResult", "solve_static"]


@dataclasses.dataclass(frozen=True)
class StaticResult:
    """``x (N,3)`` equilibrium positions; per load step, Newton iterations and final residual norms."""

    x: np.ndarray
    converged: bool
    iterations: list
    residuals: list


def solve_static(model: Model, params, *, t: float = 0.0, load_steps: int = 5, tol: float = 1e-9,
                 max_iter: int = 30, x0=None) -> StaticResult:
    """Equilibrium of ``model`` under its effects evaluated at time ``t`` (see module docstring).

    ``tol`` is relative to the norm of the full external load at the rest position.  Raises
    ``RuntimeError`` naming the load step if Newton does not converge there.
    """
    p = model.params(params)
    n = model.disc.n_nodes
    fixed = np.zeros((n, 3), bool)
    for b in model.bound:
        if b.fixed is not None:
            fixed |= b.fixed
    free = np.flatnonzero(~fixed.reshape(-1))
    tj = jnp.asarray(t, model.dtype)
    zeros = jnp.zeros((n, 3), model.dtype)

    @jax.jit
    def residual(x, s):
        r = internal_force(x, zeros, p, model.disc, False)
        ext = model.external_force(x, zeros, tj)
        return r if ext is None else r + s * ext

    terms = [(np.asarray(sup), fn) for b in model.bound for sup, fn in b.local_terms() if fn is not None]

    @jax.jit
    def blocks(x, s):
        out = [element_jacobians(x, None, p, model.disc, 0, damping=False)]
        for sup, fn in terms:
            out.append(s * local_jacobians(lambda xl: fn(xl, tj), x[jnp.asarray(sup)]))
        return out

    def tangent(x, s):
        bl = blocks(x, s)
        K = assemble_sparse(bl[0], model.mesh.tets, n)
        for (sup, _), b in zip(terms, bl[1:]):
            K = K + assemble_sparse(b, sup, n)
        return K.tocsr()[free][:, free]

    x = jnp.asarray(model.X if x0 is None else x0, model.dtype)
    scale = float(np.linalg.norm(np.asarray(residual(model.X, 1.0)).reshape(-1)[free])) or 1.0
    its, res = [], []
    for k in range(1, load_steps + 1):
        s = k / load_steps
        for it in range(max_iter + 1):
            r = np.asarray(residual(x, s), np.float64).reshape(-1)[free]
            rn = float(np.linalg.norm(r))
            if rn <= tol * scale:
                break
            if it == max_iter or not np.isfinite(rn):
                raise RuntimeError(
                    f"static Newton did not converge at load step {k}/{load_steps} (factor {s:.3g}): "
                    f"|r| = {rn:.3e} after {it} iterations (target {tol * scale:.3e}); try more load_steps"
                )
            dx = spla.spsolve(sp.csc_matrix(tangent(x, s)), -r)
            full = np.zeros(3 * n)
            full[free] = dx
            x = x + jnp.asarray(full.reshape(n, 3), model.dtype)
        its.append(it)
        res.append(rn)
    return StaticResult(np.asarray(x), True, its, res)
