"""A locking-free linear tetrahedron: the volumetric energy averaged at the nodes (ANP).

Linear tets lock near incompressibility: one volume constraint per element (~5.5 per node)
against three degrees of freedom per node.  The average-nodal-pressure tet (Bonet & Burton 1998;
the explicit surgical-simulation codes' variant, Joldes, Wittek & Miller 2009) evaluates the
volumetric part of the energy once per *node*, from the volume-weighted average of the elements
around it, leaving one constraint per node.  Every law here splits as
``W = W_dev(F) + W_vol(m(F))`` (:meth:`~heartfem.laws.StVenantKirchhoff.volumetric_measure`):
St Venant–Kirchhoff ``m = tr E``, ``W_vol = (λ/2) m²``; the energy laws ``m = J``, ``W_vol = U(J)``.
With tets e (rest volume ``V_e``) and nodes a (``V_a = Σ_{e∋a} V_e/4``):

    Π(x) = Σ_e V_e W_dev(F_e) + Σ_a V_a W_vol(m_a),   m_a = Σ_{e∋a} ¼ V_e m(F_e) / V_a

and the paper's viscous stress likewise: the dissipation ``D = Σ_e V_e ψ Ė:Ė + Σ_a V_a (φ/2) ṫ_a²``
with ``ṫ_a`` the same average of ``tr Ė``, so ``S_v = φ tr Ė I + 2ψ Ė`` (eq 4) for a uniform rate.
Forces are ``f = −∂Π/∂x − ∂D/∂v`` (tested against ``jax.grad`` of Π).  A uniform strain has
``m_a = m_e``: the element passes the patch test and *is* the standard tet whenever the volume
change is uniform.  Per-element θ (regional fits) enter W_vol through their nodal averages.

Locality.  With the nodal pressures frozen, ``p̄_e = ¼ Σ_{a∈e} W_vol'(m_a)`` and
``q̄_e = ¼ Σ_{a∈e} φ ṫ_a``, the force is local to each tet:

    f_e = −∇_{x_e} V_e [W_dev(F_e) + p̄_e m_e] − ∇_{v_e} V_e [ψ Ė_e:Ė_e + q̄_e tr Ė_e]

(:func:`element_force`), so the tangent is that local 12×12 block plus, for each node a, a
rank-two block on its star (the nodes of the tets around a):

    ∂f/∂x ⊃ −Σ_a [W_vol''(m_a)/V_a · u_a ⊗ u_a + φ/V_a · s_a ⊗ t_a],
    u_a = Σ_{e∋a} ¼ ∇_x(V_e m_e),  s_a = Σ_{e∋a} ¼ ∇_v(V_e tr Ė_e),  t_a = Σ_{e∋a} ¼ d_x(V_e tr Ė_e)

(``d_x``: the total derivative with v tied to x, e.g. BDF2's ``v = (αx + h)/Δt``) — every piece
by ``jax.grad``/``jax.jacfwd`` of the local functions (:func:`tangent_blocks`), none by hand.  The
star makes the stencil wider than the standard tet's (neighbours of neighbours).
The force runs the pure-JAX path (no native kernel).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .laws import Params, params_like

__all__ = ["NodalAverage", "build", "element_force", "internal_force", "energy", "tangent_blocks", "FORMULATIONS"]

FORMULATIONS = ("standard", "anp")
"""``"standard"``: one point per linear tet (or the P2 rule); ``"anp"``: this module (linear tets)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NodalAverage:
    """The nodal-averaging tables of a linear-tet mesh (a pytree of device arrays).

    ``tets (E, 4)`` int32; ``node_volume (N,)`` ``V_a = Σ_{e∋a} V_e/4`` [length³]; for the tangent:
    ``star (N, S)`` each node's star (itself first, padded with itself), ``inc (N, I)`` the tets
    around each node (padding: tet 0 with ``inc_on (N, I)`` = 0) and ``slot (N, I, 4)`` where each
    of those tets' nodes sits in the star.
    """

    tets: jax.Array
    node_volume: jax.Array
    star: jax.Array
    inc: jax.Array
    inc_on: jax.Array
    slot: jax.Array

    def astype(self, dtype) -> "NodalAverage":
        return dataclasses.replace(self, node_volume=self.node_volume.astype(dtype), inc_on=self.inc_on.astype(dtype))


def build(tets: np.ndarray, volume: np.ndarray, n_nodes: int, dtype=jnp.float32) -> NodalAverage:
    """:class:`NodalAverage` tables of linear tets ``tets (E, 4)`` with rest volumes ``volume (E,)``."""
    tets = np.asarray(tets, np.int64)
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError("formulation 'anp' (nodal-averaged volumetric energy) is for linear tets: this mesh has "
                         f"{tets.shape[1] if tets.ndim == 2 else '?'}-node elements, not 4")
    volume = np.asarray(volume, np.float64)
    E = tets.shape[0]
    node_volume = np.zeros(n_nodes)
    np.add.at(node_volume, tets.reshape(-1), np.repeat(volume / 4.0, 4))
    if np.any(node_volume <= 0):
        bad = int(np.flatnonzero(node_volume <= 0)[0])
        raise ValueError(f"formulation 'anp': node {bad} belongs to no tet (zero nodal volume)")
    flat_node, flat_tet = tets.reshape(-1), np.repeat(np.arange(E), 4)
    order = np.argsort(flat_node, kind="stable")
    counts = np.bincount(flat_node, minlength=n_nodes)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    inc = np.zeros((n_nodes, int(counts.max())), np.int64)
    inc_on = np.zeros(inc.shape)
    rank = np.arange(flat_node.size) - ptr[flat_node[order]]
    inc[flat_node[order], rank] = flat_tet[order]
    inc_on[flat_node[order], rank] = 1.0
    stars = []
    for a in range(n_nodes):
        nb = np.unique(tets[inc[a, :counts[a]]])
        stars.append(np.concatenate([[a], nb[nb != a]]))
    S = max(len(s) for s in stars)
    star = np.array([np.pad(s, (0, S - len(s)), constant_values=s[0]) for s in stars], np.int64)
    slot = np.zeros(inc.shape + (4,), np.int64)
    for a in range(n_nodes):
        where = {int(n): i for i, n in enumerate(stars[a])}
        for i in range(counts[a]):
            slot[a, i] = [where[int(n)] for n in tets[inc[a, i]]]
    return NodalAverage(tets=jnp.asarray(tets, jnp.int32), node_volume=jnp.asarray(node_volume, dtype),
                        star=jnp.asarray(star, jnp.int32), inc=jnp.asarray(inc, jnp.int32),
                        inc_on=jnp.asarray(inc_on, dtype), slot=jnp.asarray(slot, jnp.int32))


def _strain_rate_trace(F, Fd):
    """``tr Ė = F : Ḟ`` (Ė = sym(FᵀḞ))."""
    return jnp.sum(F * Fd, axis=(-2, -1))


def _green(F):
    return 0.5 * (jnp.swapaxes(F, -1, -2) @ F - jnp.eye(3, dtype=F.dtype))


def _deviatoric_density(law, F, params, frame):
    m = law.volumetric_measure(F)
    W = law.energy_density(F, params, frame) if getattr(law, "energy_law", False) else law.energy_density(F, params)
    return W - law.volumetric_density(m, params)


def _check_law(law):
    if not hasattr(law, "volumetric_measure"):
        raise ValueError(f"formulation 'anp' needs a law with a volumetric split (W = W_dev + W_vol(m)); "
                         f"the {law.name!r} law has none (use 'svk' or an energy law)")


def element_force(xe: Float[Array, "4 3"], ve, grad: Float[Array, "4 3"], weight, pbar, qbar, params, damping: bool,
                  law, frame=None) -> Float[Array, "4 3"]:
    """One tet's force at frozen nodal pressures (module docstring):
    ``−∇_x w[W_dev(F) + p̄ m(F)] − ∇_v w[ψ Ė:Ė + q̄ tr Ė]`` [force], ``(4, 3)``."""

    def potential(xl):
        F = xl.T @ grad
        return weight * (_deviatoric_density(law, F, params, frame) + pbar * law.volumetric_measure(F))

    f = -jax.grad(potential)(xe)
    if damping:
        def dissipation(vl):
            F, Fd = xe.T @ grad, vl.T @ grad
            Ed = 0.5 * (F.T @ Fd + Fd.T @ F)
            return weight * (params.psi * jnp.sum(Ed * Ed) + qbar * _strain_rate_trace(F, Fd))

        f = f - jax.grad(dissipation)(ve)
    return f


def _nodal(avg: NodalAverage, weight, per_tet, n_nodes):
    """``Σ_{e∋a} ¼ V_e q_e / V_a`` per node (N,)."""
    shares = jnp.repeat(weight * per_tet / 4.0, 4)
    return jax.ops.segment_sum(shares, avg.tets.reshape(-1), num_segments=n_nodes) / avg.node_volume


def _nodal_params(avg, weight, params, n_nodes):
    """θ per node: scalars as they are, per-tet arrays (regional θ) volume-averaged to the nodes."""
    if all(jnp.ndim(q) == 0 for q in params):
        return params
    return params_like(params, (q if jnp.ndim(q) == 0 else _nodal(avg, weight, jnp.broadcast_to(q, weight.shape), n_nodes)
                                for q in params))


def _pressures(disc, x, v, params, damping):
    """Per tet: F, Ḟ, the frozen nodal pressures (p̄, q̄), and per node: m_a, θ_a (module docstring)."""
    law, avg, n = disc.law, disc.nodal, disc.n_nodes
    sup, grad, w = disc.supports[0], disc.grads[0], disc.weights[0]
    F = jnp.einsum("eki,ekj->eij", x[sup], grad)
    m_a = _nodal(avg, w, law.volumetric_measure(F), n)
    pa = _nodal_params(avg, w, params, n)
    dW = jax.grad(lambda m: jnp.sum(law.volumetric_density(m, pa)))(m_a)
    pbar = jnp.mean(dW[sup], axis=1)
    if damping:
        Fd = jnp.einsum("eki,ekj->eij", v[sup], grad)
        rate_a = _nodal(avg, w, _strain_rate_trace(F, Fd), n)
        qbar = jnp.mean((jnp.broadcast_to(pa.phi, rate_a.shape) * rate_a)[sup], axis=1)
    else:
        qbar = jnp.zeros_like(pbar)
    return pbar, qbar, m_a, pa


def _map_tets(fn, disc, params, *arrays):
    """vmap ``fn(*per_tet_arrays, θ_e, frame_e)`` over the tets (per-tet θ mapped too)."""
    w = disc.weights[0]
    scalar = all(jnp.ndim(q) == 0 for q in params)
    pq = params if scalar else params_like(params, (jnp.broadcast_to(q, w.shape) for q in params))
    frame = disc.frame(0)
    axes = (0,) * len(arrays) + (None if scalar else 0, None if frame is None else 0)
    return jax.vmap(fn, in_axes=axes)(*arrays, pq, frame)


def _check(disc):
    if len(disc.supports) != 1 or disc.supports[0].shape[1] != 4:
        raise ValueError("formulation 'anp' has one group of linear tets (no EFG patch, no quadratic tets)")
    _check_law(disc.law)


def internal_force(x: Float[Array, "N 3"], v, params, disc, damping: bool = True) -> Float[Array, "N 3"]:
    """Internal nodal forces ``(N, 3)`` of the ANP tets of ``disc`` (``disc.nodal`` set)."""
    _check(disc)
    v = jnp.zeros_like(x) if v is None else v
    pbar, qbar, _, _ = _pressures(disc, x, v, params, damping)
    sup = disc.supports[0]
    fe = _map_tets(lambda xe, ve, g, w, pb, qb, p, fr: element_force(xe, ve, g, w, pb, qb, p, damping, disc.law, fr),
                   disc, params, x[sup], v[sup], disc.grads[0], disc.weights[0], pbar, qbar)
    return jnp.zeros((disc.n_nodes, 3), fe.dtype).at[sup].add(fe)


def energy(x: Float[Array, "N 3"], params, disc) -> Float[Array, ""]:
    """``Π = Σ_e V_e W_dev(F_e) + Σ_a V_a W_vol(m_a)`` [energy] (module docstring)."""
    _check(disc)
    law, avg = disc.law, disc.nodal
    sup, grad, w = disc.supports[0], disc.grads[0], disc.weights[0]
    F = jnp.einsum("eki,ekj->eij", x[sup], grad)
    Wd = _deviatoric_density(law, F, params, disc.frame(0))
    m_a = _nodal(avg, w, law.volumetric_measure(F), disc.n_nodes)
    pa = _nodal_params(avg, w, params, disc.n_nodes)
    return jnp.sum(w * Wd) + jnp.sum(avg.node_volume * law.volumetric_density(m_a, pa))


def tangent_blocks(x, params, disc, damping: bool, tie=None):
    """``∂f/∂x`` of the ANP force as local blocks (module docstring), with ``v = (a x + h)/Δt``.

    ``tie = (h (N, 3), a, Δt)``: how the velocities follow the positions (BDF2: a = α); None for
    statics (v = 0, no viscous stress).  Returns ``[(tets (E, 4), (E, 12, 12)), (star (N, S),
    (N, 3S, 3S))]``: blocks of the force Jacobian (not of a residual), to be summed.
    """
    _check(disc)
    law, avg = disc.law, disc.nodal
    sup, grad, w = disc.supports[0], disc.grads[0], disc.weights[0]
    damping = damping and tie is not None
    if damping:
        hist, a, dt = tie
        v = (a * x + hist) / dt
        he_all = hist[sup]
        vel = lambda xl, he: (a * xl + he) / dt  # noqa: E731
    else:
        v, he_all = jnp.zeros_like(x), jnp.zeros_like(x[sup])
        vel = lambda xl, he: jnp.zeros_like(xl)  # noqa: E731
    pbar, qbar, m_a, pa = _pressures(disc, x, v, params, damping)

    def local(xe, he, g, we, pb, qb, p, fr):
        def f_of(xl):
            return element_force(xl, vel(xl, he), g, we, pb, qb, p, damping, law, fr).reshape(-1)

        K = jax.jacfwd(f_of)(xe).reshape(12, 12)
        u = jax.grad(lambda xl: we * law.volumetric_measure(xl.T @ g))(xe).reshape(12)
        if not damping:
            return K, u, jnp.zeros_like(u), jnp.zeros_like(u)
        ve = vel(xe, he)
        s = jax.grad(lambda vl: we * _strain_rate_trace(xe.T @ g, vl.T @ g))(ve).reshape(12)
        t = jax.grad(lambda xl: we * _strain_rate_trace(xl.T @ g, vel(xl, he).T @ g))(xe).reshape(12)
        return K, u, s, t

    K, u, s, t = _map_tets(local, disc, params, x[sup], he_all, grad, w, pbar, qbar)
    d2W = jax.vmap(jax.grad(jax.grad(lambda m, *q: law.volumetric_density(m, params_like(pa, q)))),
                   in_axes=(0,) + tuple(None if jnp.ndim(q) == 0 else 0 for q in pa))(m_a, *pa)
    phi_a = jnp.broadcast_to(pa.phi, m_a.shape)
    S = avg.star.shape[1]

    def node(inc, on, slot, Va, c_el, c_v):
        def spread(vec):  # (I, 12) ¼-shares → (3S,)
            vals = 0.25 * on[:, None, None] * vec.reshape(-1, 4, 3)
            return jnp.zeros((S, 3), vec.dtype).at[slot].add(vals).reshape(-1)

        ua = spread(u[inc])
        block = -(c_el / Va) * jnp.outer(ua, ua)
        if damping:
            block = block - (c_v / Va) * jnp.outer(spread(s[inc]), spread(t[inc]))
        return block

    nodal = jax.vmap(node)(avg.inc, avg.inc_on, avg.slot, avg.node_volume, d2W, phi_a)
    return [(sup, K), (avg.star, nodal)]
