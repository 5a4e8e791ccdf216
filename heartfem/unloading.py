"""The unloaded (stress-free) reference of a loaded geometry — the inverse elastostatic problem.

An imaged heart is never stress-free: at end-diastole the wall is stretched by the filling
pressure.  Given the *loaded* positions x (the mesh's points) and the loads that act on them,
:func:`unload` finds the reference X from which the model's equilibrium under those loads is x:

    R(X) = f_int(x; X, θ) + f_ext(x, t) = 0      on the free degrees of freedom (held ones: X = x),

the inverse-motion formulation of Govindjee & Mihalic (1996, Comput Methods Appl Mech Eng 136:47)
solved directly for the reference nodes (as in Rausch et al. 2017, Biomech Model Mechanobiol
16:1447); fibre frames are given on the loaded geometry and pulled back (``f₀ ∝ F⁻¹ f``) — not the backward-displacement fixed point (Bols et al. 2013), which needs one forward
solve per iteration.  The internal force is the model's own (:func:`heartfem.forces.point_forces`,
any law of :mod:`heartfem.laws`), its shape-function gradients and weights recomputed from X
(isoparametric linear or quadratic tets); follower pressures and nodal loads act on x and do not
depend on X.  Newton on X with the sparse ``jax.jacfwd`` tangent ``∂R/∂X`` (element blocks), the
loads ramped in ``load_steps``.

Derivatives: ``X*(θ)`` is a ``jax.custom_jvp`` — the implicit-function theorem
``dX* = −(∂R/∂X)⁻¹ ∂R/∂θ dθ``, one sparse solve per tangent (the factorisation of the converged
Newton tangent; the transposed solve for reverse mode) — so θ's gradient through a beat that
starts from the unloaded reference sees it.  The solve runs on the host (SciPy SuperLU):
:func:`unload` is not jittable, but jvp, jacfwd and grad work through it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .elements import p2_shape_grad, tet_rule
from .forces import point_forces
from .jacobian import assemble_sparse, local_jacobians
from .laws import params_like
from .stepping.static import BandedSolver

__all__ = ["unload", "UnloadingError", "reference_force", "reference_discretization", "pulled_back_frames"]

_LOADS = ("Pressure", "NodalLoad", "FixedNodes")


class UnloadingError(RuntimeError):
    """Newton on the reference did not converge (names the load step and the residual)."""


def _reference_rule(mesh):
    """``(dN (n, K, 3), w (n,))``: shape-function derivatives ∂N/∂ξ and rule weights of the mesh's
    elements (linear tets: one point, unit weight; quadratic: the 4-point rule of degree 2)."""
    if mesh.tets.shape[1] == 4:
        dN = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])[None]
        return dN, np.ones(1)
    bary, w = tet_rule(2)
    return p2_shape_grad(bary), np.asarray(w, np.float64)


def _element_force(xe, Xe, dN, wq, params, law, frame):
    """Forces ``(K, 3)`` of one element at positions ``xe`` from the reference ``Xe`` (K, 3):
    ``J = Σ X_k ⊗ ∂N_k/∂ξ``, ``∇N = J⁻ᵀ ∂N/∂ξ``, weights ``w_q det J / 6``, summed over the points."""
    J = jnp.einsum("ki,nkj->nij", Xe, dN)
    grad = jnp.einsum("nji,nkj->nki", jnp.linalg.inv(J), dN)
    w = wq * jnp.linalg.det(J) / 6.0
    xg = jnp.broadcast_to(xe, (dN.shape[0],) + xe.shape)
    fr = () if frame is None else (_pull_back(jnp.einsum("ki,nkj->nij", xe, grad), frame),)
    return jnp.sum(point_forces(xg, None, grad, w, params, False, law, *fr), axis=0)


def _pull_back(F, frame):
    """Frames given on the loaded geometry, carried to the reference: ``f₀ ∝ F⁻¹ f``, ``s₀ ∝ F⁻¹ s``
    made orthogonal to f₀, ``n₀ = f₀ × s₀`` (``F (..., 3, 3)``, ``frame (..., 3, 3)`` rows f, s, n)."""
    xp = jnp if isinstance(F, jax.Array) or isinstance(frame, jax.Array) else np
    Finv = xp.linalg.inv(F)
    f = xp.einsum("...ij,...j->...i", Finv, frame[..., 0, :])
    f = f / xp.linalg.norm(f, axis=-1, keepdims=True)
    sv = xp.einsum("...ij,...j->...i", Finv, frame[..., 1, :])
    sv = sv - xp.sum(sv * f, axis=-1, keepdims=True) * f
    sv = sv / xp.linalg.norm(sv, axis=-1, keepdims=True)
    return xp.stack([f, sv, xp.cross(f, sv)], axis=-2)


def _per_element(params, n_tets: int):
    """θ with every leaf as one value per element ``(E,)``: scalars broadcast, ``(E,)`` leaves (a
    regional θ) kept; anything else refused."""
    leaves = []
    for q in params:
        q = jnp.asarray(q)
        if q.ndim not in (0, 1) or (q.ndim == 1 and q.shape[0] != n_tets):
            raise ValueError(f"unload: θ's leaves must be scalars or one value per element ({n_tets},), got shape "
                             f"{tuple(q.shape)}")
        leaves.append(jnp.broadcast_to(q, (n_tets,)))
    return params_like(params, leaves)


def reference_force(model, x, X, params):
    """Internal force ``(N, 3)`` of ``model``'s law at positions ``x`` with reference ``X`` (both
    (N, 3)); equal to :func:`heartfem.forces.internal_force` when ``X`` is the mesh's rest state.
    θ: scalars, or ``(E,)`` leaves (one value per element)."""
    tets = jnp.asarray(model.mesh.tets, jnp.int32)
    dN, wq = (jnp.asarray(a, x.dtype) for a in _reference_rule(model.mesh))
    frames = _element_frames(model)
    pe = _per_element(params, model.mesh.n_tets)
    fe = jax.vmap(lambda xe, Xe, p, *fr: _element_force(xe, Xe, dN, wq, p, model.disc.law, *(fr or (None,))))(
        x[tets], X[tets], pe, *(() if frames is None else (frames,)))
    return jnp.zeros_like(x).at[tets].add(fe)


def _reference_gradients(X, tets, dN):
    """``(∇_X N (E, n, K, 3), det J (E, n))`` of the elements ``tets`` at the reference ``X (N, 3)``
    (NumPy or JAX): ``J = Σ_k X_k ⊗ ∂N_k/∂ξ``, ``∇N = J⁻ᵀ ∂N/∂ξ`` at the rule's points ``dN (n, K, 3)``."""
    xp = jnp if isinstance(X, jax.Array) else np
    J = xp.einsum("eki,nkj->enij", X[tets], dN)  # ∂X/∂ξ
    return xp.einsum("enji,nkj->enki", xp.linalg.inv(J), dN), xp.linalg.det(J)


def _frames_at(x, grad, tets, frames):
    """``frames (Q, 3, 3)`` given on the positions ``x`` pulled back to the reference whose gradients
    are ``grad (E, n, K, 3)``: through ``F = Σ_k x_k ⊗ ∇_X N_k`` per point (:func:`_pull_back`)."""
    xp = jnp if isinstance(grad, jax.Array) else np
    F = xp.einsum("eki,enkj->enij", x[tets], grad).reshape(-1, 3, 3)
    return _pull_back(F, frames)


def reference_discretization(model, X):
    """``model``'s discretization with the reference geometry ``X (N, 3)`` [length] in place of its
    mesh's points — traced (``X`` may be a tracer: the unloaded reference of θ), the connectivity,
    quadrature rule, mass and effects unchanged.  Shape-function gradients ``∇N = J⁻ᵀ ∂N/∂ξ`` and
    weights ``w_q det J / 6`` from ``J = Σ_k X_k ⊗ ∂N_k/∂ξ`` (isoparametric linear or quadratic tets,
    the rule of the compiled model); the fibre frames, given on the mesh (the loaded geometry),
    pulled back through ``F = ∂x/∂X`` (``f₀ ∝ F⁻¹ f``, as :func:`pulled_back_frames`).  Pass it as
    ``simulate(model, ..., disc=)`` to run the model from that reference (BDF2 and the explicit
    schemes read the discretization they are given).  FE scenes of the standard formulation only.
    """
    _check_formulation(model, "reference_discretization")
    disc = model.disc
    tets = np.asarray(model.mesh.tets)
    dN, wq = _reference_rule(model.mesh)
    n = dN.shape[0]
    if len(disc.supports) != 1 or disc.weights[0].shape[0] != n * len(tets):
        raise ValueError("reference_discretization: expected one quadrature group of the mesh's tets")
    X = jnp.asarray(X)
    grad, det = _reference_gradients(X, tets, jnp.asarray(dN, X.dtype))
    w = (jnp.asarray(wq, X.dtype)[None, :] * det / 6.0).reshape(-1)
    frames = disc.frames
    if frames:
        x = jnp.asarray(model.mesh.points, X.dtype)
        frames = (_frames_at(x, grad, tets, jnp.asarray(frames[0], X.dtype)),)
    dt = disc.dtype
    grad = grad.reshape(-1, tets.shape[1], 3)
    return dataclasses.replace(disc, grads=(grad.astype(dt),), weights=(w.astype(dt),), native=None, native_groups=(),
                               frames=tuple(f.astype(dt) for f in frames))


def _element_frames(model):
    f = model.disc.frame(0)
    if f is None:
        return None
    n = _reference_rule(model.mesh)[0].shape[0]
    return jnp.asarray(f).reshape(model.mesh.n_tets, n, 3, 3)


def _check_formulation(model, what="unload"):
    if model.patch is not None or model.disc.nodal is not None:
        raise ValueError(f"{what}: FE scenes of the standard formulation only (no EFG patch, no 'anp')")


def _check(model):
    _check_formulation(model)
    bad = [type(e).__name__ for e in model.scene.effects if type(e).__name__ not in _LOADS]
    if bad:
        raise ValueError(f"unload: the loads must not depend on the reference; supported effects are "
                         f"{', '.join(_LOADS)}, this scene has {', '.join(sorted(set(bad)))}")


class _Problem:
    """The residual, its sparse tangent in X and the free dofs of one (model, θ)."""

    def __init__(self, model, t):
        _check(model)
        self.model, self.t = model, t
        self.free = np.flatnonzero(~model.held().reshape(-1))
        self.x = jnp.asarray(model.mesh.points, jnp.float64)
        tets = np.asarray(model.mesh.tets)
        self.tets = tets
        dN, wq = (jnp.asarray(a) for a in _reference_rule(model.mesh))
        frames = _element_frames(model)
        law = model.disc.law
        zero = jnp.zeros_like(self.x)

        def residual(X, s, p):
            ext = model.external_force(self.x, zero, jnp.asarray(t, jnp.float64))
            r = reference_force(model, self.x, X, p)
            return r if ext is None else r + s * ext

        def blocks(X, p):
            xt, Xt = self.x[tets], X[tets]
            fr = () if frames is None else (frames,)
            fn = lambda Xe, xe, pe, *f: _element_force(xe, Xe, dN, wq, pe, law, *(f or (None,)))  # noqa: E731
            return local_jacobians(fn, Xt, xt, _per_element(p, len(tets)), *fr)

        self.residual = jax.jit(residual)
        self.blocks = jax.jit(blocks)

    def r_free(self, X, s, p):
        return np.asarray(self.residual(X, s, p), np.float64).reshape(-1)[self.free]

    def tangent(self, X, p) -> sp.csc_matrix:
        K = assemble_sparse(self.blocks(X, p), self.tets, self.model.mesh.n_nodes)
        return sp.csc_matrix(K.tocsr()[self.free][:, self.free])


def _solve(prob: _Problem, p, load_steps: int, tol: float, max_iter: int):
    X = prob.x
    scale = float(np.linalg.norm(prob.r_free(prob.x, 1.0, p) - prob.r_free(prob.x, 0.0, p))) or 1.0
    size = float(np.ptp(np.asarray(prob.x), axis=0).max())
    banded = BandedSolver()
    for k in range(1, load_steps + 1):
        s = k / load_steps
        r = prob.r_free(X, s, p)
        for it in range(max_iter + 1):
            rn = float(np.linalg.norm(r))
            if not np.isfinite(rn):
                raise UnloadingError(f"unload: the residual is not finite at load step {k}/{load_steps} "
                                     "(an element of the reference inverted): use more load_steps")
            if rn <= tol * scale:
                break
            if it == max_iter:
                raise UnloadingError(f"unload: Newton did not converge at load step {k}/{load_steps}: |r| = {rn:.3e} "
                                     f"after {it} iterations (target {tol * scale:.3e}); use more load_steps")
            dx = banded(prob.tangent(X, p), -r)
            full = np.zeros(X.size)
            full[prob.free] = dx
            X = X + jnp.asarray(full.reshape(X.shape))
            r = prob.r_free(X, s, p)
            if np.max(np.abs(dx)) <= 1e-12 * size:
                break
    return X


def pulled_back_frames(scene, X) -> np.ndarray:
    """The scene's fibre frames carried to the reference ``X``: ``f₀ ∝ F⁻¹ f``, ``s₀ ∝ F⁻¹ s``
    (fibres and sheets are material directions, ``f = F f₀ / |F f₀|``), made orthonormal keeping
    f₀ (Gram–Schmidt), ``n₀ = f₀ × s₀`` — ``(Q, 3, 3)`` per quadrature point, F the deformation from
    X to the scene's (loaded) mesh.  A Scene on the reference mesh with these frames reloads to the
    loaded geometry; recomputing a rule-based field on the reference would not (a fibre field is
    defined on the imaged heart)."""
    model = scene.compile("symplectic")
    frames = model.disc.frame(0)
    if frames is None:
        raise ValueError("pulled_back_frames: the scene has no fibre frames (Scene(fibres=...))")
    mesh = model.mesh
    tets = np.asarray(mesh.tets)
    grad, _ = _reference_gradients(np.asarray(X, np.float64), tets, _reference_rule(mesh)[0])
    return np.asarray(_frames_at(np.asarray(mesh.points, np.float64), grad, tets, np.asarray(frames, np.float64)))


def unload(scene, params, *, t: float = 0.0, load_steps: int = 4, tol: float = 1e-9, max_iter: int = 25):
    """The stress-free reference ``X (N, 3)`` [length] of ``scene``, whose mesh holds the *loaded*
    positions, under its loads at time ``t`` (module docstring).

    ``scene``: a :class:`heartfem.Scene` (float64 is used whatever its dtype) with Pressure,
    NodalLoad and FixedNodes effects; held components keep their positions.  ``params``: θ of its
    law, scalars or one value per element (``(E,)`` leaves: a regional θ).  An anisotropic law's fibre frames are the scene's, given on the loaded mesh (as a
    rule-based or imaged field is): the law reads them pulled back through the deformation
    (``f₀ ∝ F⁻¹ f``), and a scene on the reference should use :func:`pulled_back_frames`.  Differentiable in θ (custom_jvp; jvp,
    jacfwd and grad); not jittable.  Raises :class:`UnloadingError` naming the load step where
    Newton fails.
    """
    from .scene import Scene

    if not isinstance(scene, Scene):
        raise TypeError(f"unload: expected a heartfem.Scene, got {type(scene).__name__}")
    key = (id(scene), float(t))
    hit = _PROBLEMS.get(key)
    if hit is None or hit[0] is not scene:
        model = dataclasses.replace(scene, dtype="float64").compile("symplectic")
        hit = (scene, _Problem(model, t))  # the scene is kept: its id stays its own while cached
        _PROBLEMS[key] = hit
        while len(_PROBLEMS) > 4:
            _PROBLEMS.pop(next(iter(_PROBLEMS)))
    prob = hit[1]
    p = prob.model.params(params)
    p = params_like(p, (jnp.asarray(q, jnp.float64) for q in p))
    return _unload(prob, load_steps, tol, max_iter, p)


_PROBLEMS: dict = {}  # (id(scene), t) → (scene, compiled problem): repeated calls (θ sweeps, FD) compile once


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def _unload(prob, load_steps, tol, max_iter, p):
    return _solve(prob, p, load_steps, tol, max_iter)


@_unload.defjvp
def _unload_jvp(prob, load_steps, tol, max_iter, primals, tangents):
    (p,), (dp,) = primals, tangents
    X = _solve(prob, p, load_steps, tol, max_iter)
    K = prob.tangent(X, p)  # ∂R/∂X on the free dofs, at X*
    lu = spla.splu(K)
    n = K.shape[0]
    Kc = K.tocsr()
    rows = jnp.asarray(np.repeat(np.arange(n), np.diff(Kc.indptr)), jnp.int32)
    cols, vals = jnp.asarray(Kc.indices, jnp.int32), jnp.asarray(Kc.data)
    free = jnp.asarray(prob.free)

    _, dr = jax.jvp(lambda q: prob.residual(X, 1.0, q).reshape(-1)[free], (p,), (dp,))

    def host(trans, b):
        b = np.asarray(b, np.float64)
        flat = b.reshape(-1, n)
        return lu.solve(flat.T, trans="T" if trans else "N").T.reshape(b.shape).astype(b.dtype)

    def solve(trans):
        def run(_, b):
            return jax.pure_callback(functools.partial(host, trans), jax.ShapeDtypeStruct(b.shape, b.dtype), b,
                                     vmap_method="expand_dims")
        return run

    matvec = lambda u: jax.ops.segment_sum(vals * u[cols], rows, num_segments=n)  # noqa: E731
    du = jax.lax.custom_linear_solve(matvec, -dr, solve=solve(False), transpose_solve=solve(True))
    dX = jnp.zeros(X.size, du.dtype).at[free].set(du, unique_indices=True).reshape(X.shape)
    return X, dX
