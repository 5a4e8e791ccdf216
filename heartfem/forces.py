"""The internal-force kernel (MODEL.md §3, eq 8), one code path for FE and EFG groups.

At every quadrature point (rest volume ``w``, support nodes k with rest gradients ``∇N_k``):

    F = Σ_k x_k ⊗ ∇N_k,   Ḟ = Σ_k v_k ⊗ ∇N_k                      (MODEL.md §1)
    ε = FᵀF − I,  σ = λ tr(ε) I + 2μ ε  [+ φ tr(ν) I + 2ψ ν,  ν = FᵀḞ + ḞᵀF]
    f_k = −(w/2) F σ ∇N_k                                           (eq 8)

Two implementations of the same formula:

* :func:`point_forces` — pure JAX, written component by component so XLA fuses the point
  computation into one loop; it is the reference, works for any group and any backend, and is
  what every derivative (``jax.grad``, ``jax.jacfwd``) goes through.
* the native CPU kernels (:mod:`heartfem._native`) for the linear-tet group, for quadratic tets
  (element by element, :class:`~heartfem.discretize.NativeP2`) and for K-slot groups (EFG
  points), used for the primal value on CPU; their ``custom_jvp`` rules differentiate the JAX
  reference, so derivatives are exactly those of :func:`point_forces`.

``damping`` is a static switch: without it the viscous stress is never traced (DESIGN.md
decision 3).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _native, anp
from .discretize import Discretization, NativeGroup, NativeP2, NativeTets
from .rows import use_native
from .laws import Params

__all__ = ["point_forces", "internal_force", "elastic_energy", "use_native"]

_NATIVE_MIN_PARALLEL = 6000  # points per call above which the native kernel uses 2+ threads


@jax.custom_jvp
def _fused(outs):
    """Identity on a list of equal-shape arrays that makes XLA compute them in ONE loop.

    A concatenation (or separate outputs) of a deep elementwise expression makes XLA re-emit the
    shared expression once per output; a variadic reduce over a dummy axis of two
    (value, 0) entries evaluates all outputs from one shared per-element computation.
    """
    ops = [jnp.stack([c, jnp.zeros_like(c)]) for c in outs]
    inits = [jnp.zeros((), c.dtype) for c in outs]
    return list(jax.lax.reduce(ops, inits, lambda a, b: tuple(p + q for p, q in zip(a, b)), (0,)))


@_fused.defjvp
def _fused_jvp(primals, tangents):
    return _fused(primals[0]), list(tangents[0])


def _grad_outer(xg, grad):
    """``A_ij = Σ_k xg[..., k, i] grad[..., k, j]`` as a 3×3 nested list of (...) arrays."""
    K = xg.shape[-2]
    if K <= 8:  # unrolled: pure elementwise work
        return [[sum(xg[..., k, i] * grad[..., k, j] for k in range(K)) for j in range(3)] for i in range(3)]
    return [[jnp.sum(xg[..., :, i] * grad[..., :, j], axis=-1) for j in range(3)] for i in range(3)]


def _isotropic_sym(T, a, b):
    """``a tr(T) I + 2 b T`` for a symmetric nested-list 3×3 T."""
    tr = T[0][0] + T[1][1] + T[2][2]
    return [[(a * tr if i == j else 0.0) + 2.0 * b * T[i][j] for j in range(3)] for i in range(3)]


def point_forces(
    xg: Float[Array, "... K 3"],
    vg: Float[Array, "... K 3"] | None,
    grad: Float[Array, "... K 3"],
    weight: Float[Array, "..."],
    params: Params,
    damping: bool = True,
    law=None,
    frame=None,
) -> Float[Array, "... K 3"]:
    """Slot forces ``f_k = −(w/2) F σ ∇N_k`` at quadrature points (eq 8), pure JAX.

    ``xg``, ``vg``: gathered world positions / velocities of each point's support [length,
    length/time]; ``grad``: rest gradients [1/length]; ``weight``: rest volumes [length³].
    Leading axes broadcast (a single element is ``(K, 3)``).  Returns forces [force].
    ``law`` (static): another elastic law than St Venant–Kirchhoff adds its ``piola_correction``
    ``ΔP`` to SVK's ``½ F σᵉ`` (``f_k −= w ΔP ∇N_k``); None or SVK traces nothing more.  An energy
    law (:class:`heartfem.laws.EnergyLaw`) replaces SVK's stress by ``P = ∂W/∂F`` (``jax.grad``;
    θ is then that law's pytree); ``frame (..., 3, 3)``: its fibre frame per point (f₀, s₀, n₀ rows).
    The viscous stress (φ, ψ, eq 4) adds the same way to every law.
    """
    F = _grad_outer(xg, grad)
    energy = law is not None and getattr(law, "energy_law", False)
    if energy:
        sig = [[0.0] * 3 for _ in range(3)]
    else:
        eps = [[sum(F[m][i] * F[m][j] for m in range(3)) - (1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
        sig = _isotropic_sym(eps, params.lam, params.mu)
    if damping:
        Fd = _grad_outer(vg, grad)
        A = [[sum(F[m][i] * Fd[m][j] for m in range(3)) for j in range(3)] for i in range(3)]
        nu = [[A[i][j] + A[j][i] for j in range(3)] for i in range(3)]
        sv = _isotropic_sym(nu, params.phi, params.psi)
        sig = [[sig[i][j] + sv[i][j] for j in range(3)] for i in range(3)]
    h = -0.5 * weight
    P = [[h * sum(F[i][m] * sig[m][j] for m in range(3)) for j in range(3)] for i in range(3)]
    if energy:  # P = ∂W/∂F of the law's energy (MODEL.md §9), by jax.grad
        Pe = law.piola(jnp.stack([jnp.stack(row, axis=-1) for row in F], axis=-2), params, frame)
        P = [[P[i][j] - weight * Pe[..., i, j] for j in range(3)] for i in range(3)]
    elif law is not None and not law.native:  # e.g. clamped stretches (heartfem.laws)
        dP = law.piola_correction(jnp.stack([jnp.stack(row, axis=-1) for row in F], axis=-2), params)
        P = [[P[i][j] - weight * dP[..., i, j] for j in range(3)] for i in range(3)]
    K = grad.shape[-2]
    if K > 8:  # large (EFG) supports: one broadcast contraction instead of 3K unrolled outputs
        Pm = jnp.stack([jnp.stack(row, axis=-1) for row in P], axis=-2)  # (..., 3, 3)
        return jnp.einsum("...ij,...kj->...ki", Pm, grad)
    flat = [sum(P[i][j] * grad[..., k, j] for j in range(3)) for k in range(K) for i in range(3)]
    flat = [jnp.broadcast_to(c, jnp.shape(weight)) for c in flat]
    flat = _fused(flat)
    return jnp.stack(flat, axis=-1).reshape(*jnp.shape(weight), K, 3)


def _group_force_xla(x, v, params, support, grad, weight, n_nodes, damping, law=None, frame=None):
    fk = point_forces(x[support], v[support] if damping else None, grad, weight, params, damping, law, frame)
    return jnp.zeros((n_nodes, 3), fk.dtype).at[support].add(fk)


_P2_ASSEMBLY = {"gather": 0, "scatter": 1}


def _native_primal(x, v, p, nat: NativeTets | NativeP2 | NativeGroup, damping: bool):
    """The native kernel of ``nat``'s layout: linear tets, quadratic tets, or a K-slot group."""
    dt = jnp.dtype(x.dtype).name
    attrs = dict(damping=damping, min_parallel=_NATIVE_MIN_PARALLEL)
    if isinstance(nat, NativeTets):
        name, args = _native.TARGETS[dt], (x, v, nat.tets, nat.grad, nat.weight, p, nat.inc_ptr, nat.inc_idx)
    elif isinstance(nat, NativeP2):
        name = _native.P2_TARGETS[dt]
        args = (x, v, nat.tets, nat.jinv, nat.wt, nat.bary, p, nat.inc_ptr, nat.inc_idx)
        attrs["assembly"] = _P2_ASSEMBLY[nat.assembly]
    else:
        name, args = _native.GROUP_TARGETS[dt], (x, v, nat.offsets, nat.slot_support, nat.slot_grad, nat.weight, p)
    call = jax.ffi.ffi_call(name, jax.ShapeDtypeStruct(x.shape, x.dtype), vmap_method="sequential")
    return call(*args, **attrs)


def _native_reference(x, v, p, nat: NativeTets | NativeP2 | NativeGroup, damping: bool):
    """The XLA formula on the native layout (for derivatives and non-CPU backends)."""
    if isinstance(nat, NativeTets):
        support, grad = nat.tets.T, nat.grad.T.reshape(nat.weight.shape[0], 4, 3)
    else:
        support, grad = nat.support, nat.grad
    return _group_force_xla(x, v, Params(*p), support, grad, nat.weight, x.shape[0], damping)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _native_force(x, v, p, nat, damping):
    return jax.lax.platform_dependent(
        x, v, p, nat, damping,
        cpu=lambda *a: _native_primal(*a[:4], damping),
        default=lambda *a: _native_reference(*a[:4], damping),
    )


@_native_force.defjvp
def _native_force_jvp(damping, primals, tangents):
    out = _native_force(*primals, damping)
    ref = lambda x, v, p, nat: _native_reference(x, v, p, nat, damping)  # noqa: E731
    _, dout = jax.jvp(ref, primals, tangents)
    return out, dout


def internal_force(
    x: Float[Array, "N 3"],
    v: Float[Array, "N 3"] | None,
    params: Params,
    disc: Discretization,
    damping: bool = True,
) -> Float[Array, "N 3"]:
    """Internal (elastic + viscous) nodal forces ``(N, 3)`` of all groups of ``disc`` (eq 8).

    ``x``: (N,3) world positions; ``v``: (N,3) velocities (ignored when ``damping`` is False).
    ``params``: scalars, or arrays of one value per quadrature point of group 0 (regional θ: a
    single-group discretization, e.g. FE tets).
    """
    if damping and v is None:
        raise ValueError("damping=True needs velocities v")
    if disc.nodal is not None:  # the locking-free linear tet (heartfem.anp)
        return anp.internal_force(x, v, params, disc, damping)
    total = None
    groups = list(zip(disc.supports, disc.grads, disc.weights))
    scalar = all(jnp.ndim(q) == 0 for q in params)  # per-element θ (arrays over group 0) take the XLA path
    native = disc.native is not None or len(disc.native_groups) > 0
    if native and use_native() and x.dtype in (jnp.float32, jnp.float64) and scalar:
        p = jnp.stack([jnp.asarray(q, x.dtype) for q in params])
        if disc.native is not None:
            total = _native_force(x, v if damping else x, p, disc.native, damping)
        for nat in disc.native_groups:  # quadratic tets (element kernel), K-slot groups (EFG points)
            f = _native_force(x, v if damping else x, p, nat, damping)
            total = f if total is None else total + f
        groups = groups[(disc.native is not None) + len(disc.native_groups):]
    first = len(disc.supports) - len(groups)
    for g, (sup, grad, w) in enumerate(groups, start=first):
        f = _group_force_xla(x, v, params, sup, grad, w, disc.n_nodes, damping, disc.law, disc.frame(g))
        total = f if total is None else total + f
    return total


def elastic_energy(x: Float[Array, "N 3"], params: Params, disc: Discretization) -> Float[Array, ""]:
    """Total elastic energy ``Σ_q w_q W(F_q)`` [energy] of ``disc.law`` (default St Venant–Kirchhoff,
    MODEL.md §2); of :mod:`heartfem.anp` for its formulation."""
    if disc.nodal is not None:
        return anp.energy(x, params, disc)
    total = 0.0
    for g, (sup, grad, w) in enumerate(zip(disc.supports, disc.grads, disc.weights)):
        F = jnp.einsum("qki,qkj->qij", x[sup], grad)
        W = disc.law.energy_density(F, params, disc.frame(g)) if getattr(disc.law, "energy_law", False) \
            else disc.law.energy_density(F, params)
        total = total + jnp.sum(w * W)
    return total
