"""Force Jacobians by ``jax.jacfwd`` (DESIGN.md decision 4; never hand-derived).

* :func:`element_jacobians` — ``∂f_e/∂x_e`` (or ``∂f_e/∂v_e``), a ``(Q, 3K, 3K)`` block per
  quadrature point, from ``jax.jacfwd`` of the element force :func:`~heartfem.forces.point_forces`.
* :func:`nodal_blocks` — each node's own 3×3 block ``∂f_a/∂x_a`` (neighbours held fixed), the
  ``J`` of the semi-implicit filter (MODEL.md eq 11).
* :func:`force_jacobian` — the global sparse ``∂f/∂x`` as ``scipy.sparse`` (3N×3N, node-major
  ordering x0, y0, z0, x1, …), assembled from the element blocks.  A dense global ``jacfwd`` is
  O(N²) memory and only a test reference.

Everything here is a function of arrays: ``nodal_blocks`` is traced in θ, so the filter can be
rebuilt for new parameters inside ``jit``/``grad``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from . import anp
from .discretize import Discretization, from_mesh
from .forces import point_forces
from .laws import Params, elastic_stress, params_like, strain, strain_rate, viscous_stress

__all__ = ["element_jacobians", "nodal_blocks", "assemble_sparse", "force_jacobian", "local_jacobians",
           "disc_force_jacobian", "dense_force_jacobian"]


def local_jacobians(fn, xl: Float[Array, "M K 3"], *args) -> Float[Array, "M 3K 3K"]:
    """``jax.jacfwd`` of a local force ``fn(xl_m (K,3), *args_m) → (K,3)``, vmapped over M terms."""
    K = xl.shape[1]

    def one(xe, *a):
        return jax.jacfwd(lambda y: fn(y, *a).reshape(-1))(xe).reshape(3 * K, 3 * K)

    return jax.vmap(one)(xl, *args)


def element_jacobians(
    x: Float[Array, "N 3"] | None,
    v: Float[Array, "N 3"] | None,
    params: Params,
    disc: Discretization,
    group: int = 0,
    *,
    damping: bool = False,
    wrt: str = "x",
) -> Float[Array, "Q 3K 3K"]:
    """Per-point Jacobian blocks of group ``group``: ``∂f_q/∂x_q`` (``wrt="x"``) or ``∂f_q/∂v_q``.

    Row/column ``3k + i`` is component i of support slot k.  ``x=None`` means the rest position
    (the discretization does not store it, so pass it for anything but ``wrt="v"`` at rest).
    """
    sup, grad, w = disc.supports[group], disc.grads[group], disc.weights[group]
    if x is None:
        raise ValueError("element_jacobians needs positions x (the rest positions for 'at rest')")
    v = jnp.zeros_like(x) if v is None else v
    xg, vg = x[sup], v[sup]
    frame = disc.frame(group)
    extra = () if frame is None else (frame,)
    if wrt == "x":
        fn = lambda xe, ve, g, we, *fr: point_forces(xe, ve, g, we, params, damping, disc.law, *fr)  # noqa: E731
        return local_jacobians(fn, xg, vg, grad, w, *extra)
    if wrt == "v":
        if not damping:
            K = sup.shape[1]
            return jnp.zeros((sup.shape[0], 3 * K, 3 * K), x.dtype)
        fn = lambda ve, xe, g, we, *fr: point_forces(xe, ve, g, we, params, True, disc.law, *fr)  # noqa: E731
        return local_jacobians(fn, vg, xg, grad, w, *extra)
    raise ValueError(f"wrt must be 'x' or 'v', got {wrt!r}")


def _diag_blocks(blocks, support, n_nodes):
    Q, K = support.shape
    b = blocks.reshape(Q, K, 3, K, 3)
    diag = b[:, jnp.arange(K), :, jnp.arange(K), :]  # (K, Q, 3, 3)
    diag = jnp.swapaxes(diag, 0, 1)
    return jnp.zeros((n_nodes, 3, 3), blocks.dtype).at[support].add(diag)


def _piola(F, Fd, params: Params, damping: bool, law=None, frame=None):
    """``P = ½ F σ`` (so ``f_k = −w P ∇N_k``, eq 8), σ from :mod:`heartfem.laws`, plus the
    elastic ``law``'s correction to SVK (if any); an energy law's ``∂W/∂F`` in place of SVK's."""
    energy = law is not None and getattr(law, "energy_law", False)
    sig = jnp.zeros_like(F) if energy else elastic_stress(strain(F), params)
    if damping:
        sig = sig + viscous_stress(strain_rate(F, Fd), params)
    P = 0.5 * F @ sig
    if energy:
        P = P + law.piola(F, params, frame)
    elif law is not None and not law.native:
        P = P + law.piola_correction(F, params)
    return P


def _diag_blocks_by_tangent(x, v, params, sup, grad, w, n_nodes, damping, wrt, law=None, frame=None):
    """Own-slot blocks ``∂f_k/∂x_k = −w Σ_ab ∂P_ia/∂F_jb g_ka g_kb`` from ``jax.jacfwd`` of P(F)
    (or of P(Ḟ) for ``wrt="v"``): O(K) per point instead of the O(K²) full element Jacobian."""
    F = jnp.einsum("qki,qkj->qij", x[sup], grad)
    Fd = jnp.einsum("qki,qkj->qij", v[sup], grad)
    fr = () if frame is None else (frame,)
    if wrt == "x":
        C = jax.vmap(jax.jacfwd(lambda f, fd, *r: _piola(f, fd, params, damping, law, *r)))(F, Fd, *fr)  # (Q,3,3,3,3)
    else:
        C = jax.vmap(jax.jacfwd(lambda fd, f, *r: _piola(f, fd, params, damping, law, *r)))(Fd, F, *fr)
    blocks = -w[:, None, None, None] * jnp.einsum("qiajb,qka,qkb->qkij", C, grad, grad)
    return jnp.zeros((n_nodes, 3, 3), blocks.dtype).at[sup].add(blocks)


def nodal_blocks(
    x: Float[Array, "N 3"],
    params: Params,
    disc: Discretization,
    *,
    v: Float[Array, "N 3"] | None = None,
    damping: bool = False,
    wrt: str = "x",
) -> Float[Array, "N 3 3"]:
    """Each node's own block ``∂f_a/∂x_a`` (or ``∂f_a/∂v_a``), neighbours fixed, summed over groups.

    Linear tets use the element ``jax.jacfwd`` (12×12); groups with larger supports (EFG) use
    ``jax.jacfwd`` of the stress with respect to F, contracted with each slot's gradient.
    """
    out = jnp.zeros((disc.n_nodes, 3, 3), x.dtype)
    vv = jnp.zeros_like(x) if v is None else v
    if disc.nodal is not None:  # the locking-free tet: the diagonal of its local + star blocks
        return _anp_nodal_blocks(x, vv, params, disc, damping, wrt)
    for g in range(len(disc.supports)):
        if disc.supports[g].shape[1] <= 4:
            blocks = element_jacobians(x, v, params, disc, g, damping=damping, wrt=wrt)
            out = out + _diag_blocks(blocks, disc.supports[g], disc.n_nodes)
        elif wrt == "v" and not damping:
            continue
        else:
            out = out + _diag_blocks_by_tangent(x, vv, params, disc.supports[g], disc.grads[g], disc.weights[g],
                                                disc.n_nodes, damping, wrt, disc.law, disc.frame(g))
    return out


def _anp_nodal_blocks(x, v, params, disc, damping, wrt):
    """Own-node blocks of :func:`heartfem.anp.tangent_blocks`; ``∂f/∂v`` as the difference of the
    tangent with v tied to x (``v = x + (v − x)``) and with v held (``v = 0·x + v``)."""
    def diag(tie, damp):
        return sum(_diag_blocks(b, sup, disc.n_nodes) for sup, b in anp.tangent_blocks(x, params, disc, damp, tie=tie))

    if wrt == "x":
        return diag((v, 0.0, 1.0), damping)
    if wrt != "v":
        raise ValueError(f"wrt must be 'x' or 'v', got {wrt!r}")
    if not damping:
        return jnp.zeros((disc.n_nodes, 3, 3), x.dtype)
    return diag((v - x, 1.0, 1.0), True) - diag((v, 0.0, 1.0), True)


def assemble_sparse(blocks, support, n_nodes: int) -> sp.csr_matrix:
    """Global sparse matrix (3N×3N, node-major) from local ``(M, 3K, 3K)`` blocks on ``support (M,K)``."""
    blocks = np.asarray(blocks, dtype=np.float64)
    support = np.asarray(support)
    M, K = support.shape
    dof = (3 * support[:, :, None] + np.arange(3)).reshape(M, 3 * K)
    rows = np.broadcast_to(dof[:, :, None], blocks.shape).reshape(-1)
    cols = np.broadcast_to(dof[:, None, :], blocks.shape).reshape(-1)
    A = sp.coo_matrix((blocks.reshape(-1), (rows, cols)), shape=(3 * n_nodes, 3 * n_nodes))
    A = A.tocsr()
    A.eliminate_zeros()
    return A


def force_jacobian(mesh, params: Params, density: float = 1.0, x=None, *, v=None, damping: bool = False,
                   wrt: str = "x") -> sp.csr_matrix:
    """Global sparse Jacobian ``∂f/∂x`` of the internal force (3N×3N, node-major), float64.

    ``mesh``: a :class:`~heartfem.mesh.TetMesh`; ``x``: (N,3) positions (rest when None);
    ``density`` only enters the masses (not ∂f/∂x) and is accepted for a uniform signature.
    At rest this is minus the linear-elasticity stiffness with Lamé (λ, μ).
    """
    disc = from_mesh(mesh, density, jnp.float64)
    X = jnp.asarray(mesh.points if x is None else x, jnp.float64)
    V = None if v is None else jnp.asarray(v, jnp.float64)
    p = params_like(params, (jnp.asarray(q, jnp.float64) for q in params))
    blocks = jax.jit(element_jacobians, static_argnames=("group", "damping", "wrt"))(
        X, V, p, disc, 0, damping=damping, wrt=wrt)
    return assemble_sparse(blocks, disc.supports[0], mesh.n_nodes)  # one block per point (P2: 4 per tet)


def disc_force_jacobian(disc: Discretization, x, params: Params, *, chunk: int = 256) -> sp.csr_matrix:
    """Global sparse ``∂f/∂x`` of every quadrature group of ``disc`` (FE and EFG), float64.

    Element blocks come from :func:`element_jacobians` (``jax.jacfwd``; the ANP formulation's
    from :func:`heartfem.anp.tangent_blocks`), ``chunk`` points at a
    time so an EFG group's large supports never sit in memory at once.  Zero-weight points
    (switched-off cells, padding) contribute nothing.
    """
    X = jnp.asarray(x, jnp.float64)
    p = params_like(params, (jnp.asarray(q, jnp.float64) for q in params))
    d64 = disc.astype(jnp.float64)
    if d64.nodal is not None:  # the locking-free tet: its local and star blocks (heartfem.anp)
        blocks = jax.jit(anp.tangent_blocks, static_argnames=("damping",))(X, p, d64, damping=False)
        return sum(assemble_sparse(b, sup, disc.n_nodes) for sup, b in blocks).tocsr()
    fn = jax.jit(lambda xg, g, w, *fr: local_jacobians(
        lambda xe, ge, we, *f: point_forces(xe, None, ge, we, p, False, disc.law, *f), xg, g, w, *fr))
    n = 3 * disc.n_nodes
    A = sp.csr_matrix((n, n))
    for gi, (sup, grad, w) in enumerate(zip(d64.supports, d64.grads, d64.weights)):
        frame = d64.frame(gi)
        on = np.flatnonzero(np.asarray(w) > 0)
        sup_h = np.asarray(sup)
        live_h = np.any(np.asarray(grad) != 0, axis=-1)  # (Q,K): padded slots carry no force
        for s in range(0, on.size, chunk):
            idx = on[s:s + chunk]
            n_real = idx.size
            idx = np.concatenate([idx, np.full(chunk - n_real, idx[0])])  # one compiled shape
            fr = () if frame is None else (frame[idx],)
            blocks = np.asarray(fn(X[sup[idx]], grad[idx], w[idx], *fr))[:n_real]  # (M, 3K, 3K)
            support, live = sup_h[idx[:n_real]], live_h[idx[:n_real]]
            M, K = support.shape
            dof = (3 * support[:, :, None] + np.arange(3)).reshape(M, 3 * K)
            on_dof = np.repeat(live, 3, axis=1)
            keep = on_dof[:, :, None] & on_dof[:, None, :]
            # summed chunk by chunk: the blocks of a large EFG support never all sit in memory
            rows = np.broadcast_to(dof[:, :, None], blocks.shape)[keep]
            cols = np.broadcast_to(dof[:, None, :], blocks.shape)[keep]
            A = A + sp.csr_matrix((blocks[keep], (rows, cols)), shape=(n, n))
    return A


def dense_force_jacobian(disc: Discretization, x, params: Params, *, chunk: int = 512) -> jax.Array:
    """Dense ``∂f/∂x`` ``(3n, 3n)`` (node-major) of every quadrature group of ``disc``, for models
    with few nodes and large supports (a coarse mesh with an EFG patch).

    Per point, ``∂f_k/∂x_l = −w Σ_ab C_iajb g_ka g_lb`` with ``C = ∂P/∂F`` from ``jax.jacfwd`` of
    the Piola stress (9 tangents a point, where the element ``jacfwd`` needs 3K), and the blocks
    added straight into the dense matrix ``chunk`` points at a time (``lax.scan``).  Float64.
    """
    X = jnp.asarray(x, jnp.float64)
    p = params_like(params, (jnp.asarray(q, jnp.float64) for q in params))
    d64 = disc.astype(jnp.float64)
    n = 3 * disc.n_nodes
    return _dense_jacobian(X, p, d64, n, chunk)


@functools.partial(jax.jit, static_argnames=("n", "chunk"))
def _dense_jacobian(X, p, disc, n, chunk):
    A = jnp.zeros((n, n), X.dtype)
    for gi, (sup, grad, w) in enumerate(zip(disc.supports, disc.grads, disc.weights)):
        Q, K = sup.shape
        pad = (-Q) % chunk
        frame = disc.frame(gi)
        frame = jnp.broadcast_to(jnp.eye(3, dtype=X.dtype), (Q, 3, 3)) if frame is None else frame
        sup = jnp.concatenate([sup, jnp.zeros((pad, K), sup.dtype)]).reshape(-1, chunk, K)
        grad = jnp.concatenate([grad, jnp.zeros((pad, K, 3), grad.dtype)]).reshape(-1, chunk, K, 3)
        w = jnp.concatenate([w, jnp.zeros(pad, w.dtype)]).reshape(-1, chunk)
        fr = jnp.concatenate([frame, jnp.broadcast_to(jnp.eye(3, dtype=X.dtype), (pad, 3, 3))]).reshape(-1, chunk, 3, 3)
        with_frame = disc.frame(gi) is not None

        def add(A, blk, with_frame=with_frame):
            s, g, wq, r = blk
            F = jnp.einsum("qki,qkj->qij", X[s], g)
            F = jnp.where((wq > 0)[:, None, None], F, jnp.eye(3, dtype=F.dtype))  # padding: finite (ln J of an energy law)
            C = jax.vmap(jax.jacfwd(lambda f, rr: _piola(f, f, p, False, disc.law, rr if with_frame else None)))(F, r)
            B = -wq[:, None, None, None, None] * jnp.einsum("qiajb,qka,qlb->qkilj", C, g, g)
            dof = (3 * s[:, :, None] + jnp.arange(3)[None, None, :]).reshape(chunk, 3 * K)
            rows = jnp.broadcast_to(dof[:, :, None], (chunk, 3 * K, 3 * K))
            cols = jnp.broadcast_to(dof[:, None, :], (chunk, 3 * K, 3 * K))
            return A.at[rows, cols].add(B.reshape(chunk, 3 * K, 3 * K)), None

        A = jax.lax.scan(add, A, (sup, grad, w, fr))[0]
    return A
