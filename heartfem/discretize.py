"""Quadrature groups and lumped masses: the data the force kernel runs on (DESIGN.md decision 1).

Every internal force in heartfem comes from quadrature points.  A group holds, per point q,

* ``support (Q, K)``: indices of the K nodes whose shape functions are non-zero at q,
* ``grad (Q, K, 3)``: rest gradients ``∇N_k`` of those shape functions [1/length],
* ``weight (Q,)``: the rest volume the point integrates [length³].

A linear tet is one point with K = 4 (``∇N_a`` = first three entries of row a of β, MODEL.md §1);
a quadratic (10-node) tet is a few points with K = 10 (:func:`p2_group`); an EFG patch is a group
with K = its largest support, padded with zero gradients.  The deformation gradient at a point is
``F = Σ_k x_k ⊗ ∇N_k`` whatever the group came from.

Quadratic tets: quadrature and masses
-------------------------------------
With P2 shape functions on a straight tet, F is linear in X, the Green strain E quadratic, the
SVK energy density W = μ E:E + (λ/2)(tr E)² quartic and the internal-force integrand
``P : ∇N_a`` (P = F S cubic, ∇N_a linear) of degree 4; the rest tangent (linear elasticity,
``∇N_a · C ∇N_b``) and the viscous force linearised at rest are of degree 2; the consistent mass
``ρ N_a N_b`` is of degree 4.  The default rule is the symmetric **4-point rule of degree 2**
(``quadrature_degree=2``, :func:`heartfem.elements.tet_rule`), the rule of the usual 10-node
tets of explicit codes (e.g. Abaqus C3D10):

* exact for the rest tangent, so the linear problem is the exactly integrated P2 Galerkin
  method (tested: equal to scikit-fem's ``ElementTetP2`` stiffness), and a degree-2k−2 rule
  keeps P2's optimal orders (O(h³) in L2, O(h²) in energy);
* not exact for the finite-strain force and energy (degree 4), whose quadrature error is of the
  same order as the discretization error; 4 points × 6 strain components = 24 = 30 − 6 rigid
  modes, so the stiffness has no spurious zero-energy mode;
* 4 points a tet (vs 27 for the degree-4/5 conical product, whose weights are all positive — the
  11-point Keast rule of degree 4 has a negative weight, which an explicit scheme cannot have),
  which is what makes P2 affordable per step.

``quadrature_degree=4`` (or more) integrates the SVK force of straight tets exactly, for
reference.  Curved tets (mid nodes on a true surface) have a non-polynomial ∇N; the rule is then
an approximation at every degree.

Lumped masses of P2 by row sums are negative at the vertices (∫ N_vertex = −V/20); the HRZ
lumping (Hinton, Rock & Zienkiewicz 1976) takes the diagonal of the consistent element mass and
scales it to the element's mass: ``m_a = ρ V_e M_aa / Σ_b M_bb`` — V_e/36 per vertex, 4V_e/27 per
mid node on a straight tet — always positive, with the exact total ρ V.
:func:`consistent_mass` gives the sparse consistent mass for implicit schemes.

:class:`Discretization` stacks the groups for the kernel and precomputes the *gather assembly*:
every node lists the (point, slot) pairs it appears in (CSR), so nodal
forces are a gather + sum (used by the native CPU kernel, :mod:`heartfem._native`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import anp
from .elements import p2_jacobians, p2_shape, p2_shape_grad, tet_rule
from .laws import SVK
from .rows import sparse_rows

__all__ = [
    "QuadratureGroup",
    "Discretization",
    "tet_group",
    "tet_gradients",
    "p2_group",
    "p2_gradients",
    "quadrature_points",
    "lumped_masses",
    "consistent_mass",
    "element_masses",
    "discretize",
    "from_mesh",
    "NativeTets",
    "NativeGroup",
    "NativeP2",
    "SurfacePoints",
]


@dataclasses.dataclass(frozen=True)
class QuadratureGroup:
    """Host-side (numpy) quadrature group: ``support (Q,K)``, ``grad (Q,K,3)``, ``weight (Q,)``."""

    support: np.ndarray
    grad: np.ndarray
    weight: np.ndarray
    name: str = "tets"

    def __post_init__(self):
        support = np.asarray(self.support, dtype=np.int32)
        grad = np.asarray(self.grad, dtype=np.float64)
        weight = np.asarray(self.weight, dtype=np.float64)
        if support.ndim != 2 or grad.shape != support.shape + (3,) or weight.shape != support.shape[:1]:
            raise ValueError(
                f"quadrature group {self.name!r}: expected support (Q,K), grad (Q,K,3), weight (Q,); "
                f"got {support.shape}, {grad.shape}, {weight.shape}"
            )
        object.__setattr__(self, "support", support)
        object.__setattr__(self, "grad", grad)
        object.__setattr__(self, "weight", weight)

    @property
    def n_points(self) -> int:
        return self.support.shape[0]

    @property
    def support_size(self) -> int:
        return self.support.shape[1]


def tet_gradients(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest shape-function gradients and volumes of linear tets.

    ``points (N,3)``, ``tets (E,4)`` → ``grad (E,4,3)`` with ``grad[e,a] = ∇N_a`` (the first three
    entries of row a of ``β = [[m1 m2 m3 m4],[1 1 1 1]]⁻¹``, MODEL.md §1), and signed volumes (E,).
    """
    X = np.asarray(points, dtype=np.float64)[np.asarray(tets)]  # (E,4,3)
    Dm = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)  # columns x_a - x_0, (E,3,3)
    det = np.linalg.det(Dm)
    if np.any(det == 0):
        bad = int(np.flatnonzero(det == 0)[0])
        raise ValueError(f"tet {bad} is degenerate (zero volume): vertices {np.asarray(tets)[bad].tolist()}")
    inv = np.linalg.inv(Dm)  # rows: ∇N_1..∇N_3
    grad = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)
    return grad, det / 6.0


def tet_group(points: np.ndarray, tets: np.ndarray) -> QuadratureGroup:
    """One-point quadrature group of linear tets (exact for P1: F is constant per element)."""
    grad, vol = tet_gradients(points, tets)
    if np.any(vol <= 0):
        bad = int(np.flatnonzero(vol <= 0)[0])
        raise ValueError(f"tet {bad} has non-positive volume {vol[bad]:.3e}; orient the mesh first")
    return QuadratureGroup(np.asarray(tets), grad, vol, name="tets")


def p2_gradients(points: np.ndarray, tets: np.ndarray, degree: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Rest gradients and weights of quadratic tets at the points of a rule of ``degree``.

    ``points (N,3)``, ``tets (E,10)`` (``tetra10`` order) → ``grad (E, n, 10, 3)`` with
    ``grad[e,q,k] = ∇_X N_k = J⁻ᵀ ∂N_k/∂ξ`` at point q of element e (isoparametric: the map X(ξ)
    uses the same shape functions, so curved tets are exact), and ``weight (E, n)`` the rest volume
    each point integrates, ``w_q det J / 6`` [length³].  Raises naming the element where det J ≤ 0.
    """
    tets = np.asarray(tets)
    bary, w = tet_rule(degree)
    J = p2_jacobians(points, tets, bary)  # (E,n,3,3)
    det = np.linalg.det(J)
    if np.any(~(det > 0)):
        e = int(np.flatnonzero(~(det > 0).all(axis=1))[0])
        raise ValueError(f"quadratic tet {e} has det J = {det[e].min():.3e} <= 0 at a quadrature point "
                         f"(nodes {tets[e].tolist()}): orient or straighten it")
    dN = p2_shape_grad(bary)  # (n,10,3)
    grad = np.einsum("enji,nkj->enki", np.linalg.inv(J), dN)  # ∇N = J⁻ᵀ dN/dξ
    return grad, w[None, :] * det / 6.0


def p2_group(points: np.ndarray, tets: np.ndarray, degree: int = 2) -> QuadratureGroup:
    """Quadrature group of quadratic tets: ``n`` points per tet with K = 10 (module docstring for
    the rule; default the 4-point rule of degree 2).  Point ``e·n + q`` is point q of tet e."""
    tets = np.asarray(tets)
    grad, w = p2_gradients(points, tets, degree)
    E, n = w.shape
    support = np.repeat(tets[:, None, :], n, axis=1).reshape(E * n, 10)
    return QuadratureGroup(support, grad.reshape(E * n, 10, 3), w.reshape(-1), name="p2_tets")


def quadrature_points(mesh, degree: int | None = None) -> np.ndarray:
    """``(Q, 3)`` rest positions of the quadrature points of :func:`from_mesh`'s group for ``mesh``,
    in group order (tet centroids for linear tets) — where per-point data (fibres) are evaluated."""
    tets = np.asarray(mesh.tets)
    pts = np.asarray(mesh.points, np.float64)
    if tets.shape[1] == 4:
        return pts[tets].mean(axis=1)
    bary, _ = tet_rule(2 if degree is None else degree)
    return np.einsum("qk,eki->eqi", p2_shape(bary), pts[tets]).reshape(-1, 3)


def _p2_element_mass(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E, 10, 10) consistent element mass matrices ``∫ N_a N_b dV`` (ρ = 1) of quadratic tets,
    exact for straight tets (degree-7 rule: N_a N_b det J is of degree 4 + 3 on curved ones)."""
    bary, w = tet_rule(7)
    N = p2_shape(bary)  # (n,10)
    det = np.linalg.det(p2_jacobians(points, tets, bary))  # (E,n)
    return np.einsum("qa,qb,eq->eab", N, N, det * w[None, :] / 6.0)


def lumped_masses(points: np.ndarray, tets: np.ndarray, density: float) -> np.ndarray:
    """Lumped nodal masses, shape (N,): ``m_a = ρ Σ_{e∋a} V_e / 4`` for linear tets (MODEL.md §4);
    for quadratic tets ``tets (E,10)`` the HRZ lumping (module docstring), positive, total ρ V."""
    tets = np.asarray(tets)
    m = np.zeros(len(points))
    if tets.shape[1] == 10:
        Me = _p2_element_mass(points, tets)
        diag = np.einsum("eaa->ea", Me)
        vol = Me.sum(axis=(1, 2))
        np.add.at(m, tets, density * diag * (vol / diag.sum(axis=1))[:, None])
        return m
    _, vol = tet_gradients(points, tets)
    np.add.at(m, tets, np.repeat(density * vol[:, None] / 4.0, 4, axis=1))
    return m


def element_masses(mesh, density: float = 1.0) -> np.ndarray:
    """Consistent element masses ``(E, K, K)``, ``ρ ∫_e N_a N_b dV`` in the order of ``mesh.tets``:
    ``ρ V_e (1 + δ_ab) / 20`` for linear tets, :func:`_p2_element_mass` for quadratic ones."""
    tets = np.asarray(mesh.tets)
    pts = np.asarray(mesh.points, np.float64)
    if tets.shape[1] == 10:
        return density * _p2_element_mass(pts, tets)
    _, vol = tet_gradients(pts, tets)
    return density * vol[:, None, None] * (np.ones((4, 4)) + np.eye(4))[None] / 20.0


def consistent_mass(mesh, density: float = 1.0, *, vector: bool = False):
    """The consistent mass matrix ``M_ab = ρ ∫ N_a N_b dV`` as ``scipy.sparse`` CSR, (N, N); with
    ``vector=True`` the (3N, 3N) node-major ``M ⊗ I₃`` (dofs x0, y0, z0, x1, …) the force
    Jacobians use.  Linear tets: ``ρ V_e (1 + δ_ab) / 20``; quadratic: :func:`_p2_element_mass`."""
    import scipy.sparse as sp

    tets = np.asarray(mesh.tets)
    pts = np.asarray(mesh.points, np.float64)
    Me = element_masses(mesh, density)
    K = tets.shape[1]
    rows = np.broadcast_to(tets[:, :, None], (len(tets), K, K)).reshape(-1)
    cols = np.broadcast_to(tets[:, None, :], (len(tets), K, K)).reshape(-1)
    n = len(pts)
    M = sp.coo_matrix((Me.reshape(-1), (rows, cols)), shape=(n, n)).tocsr()
    return sp.kron(M, sp.identity(3), format="csr") if vector else M


def _slot_incidence(support: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR incidence of a group's slots in the native kernels' slot-major numbering (K = 4: the
    linear-tet kernel's points; K = 10: the P2 element kernel's tets).

    Node a's entries are ``idx[ptr[a]:ptr[a+1]]``, each ``k*Q + q`` for a point q whose slot k
    holds node a.  CSR, not a padded table: an LV apex node sits in hundreds of tets while the
    typical node sits in ~20.
    """
    Q, K = support.shape
    rows = (np.arange(K)[:, None] * Q + np.arange(Q)[None, :]).reshape(-1)
    nodes = support.T.reshape(-1)
    order = np.argsort(nodes, kind="stable")
    counts = np.bincount(nodes, minlength=n_nodes)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return ptr, rows[order].astype(np.int32)


def _ragged_live(support: np.ndarray, grad: np.ndarray, weight: np.ndarray):
    """The live slots of a K-slot group, point by point: ``(offsets (Q+1,), support (Q·K,),
    grad (Q·K, 3))`` with point q's slots at ``offsets[q]:offsets[q+1]`` and zeros past
    ``offsets[Q]`` (the length stays Q·K, so a moved patch keeps the shapes).  A slot is live when
    its gradient is non-zero and its point has non-zero weight; the others (MLS support padding,
    removed FE nodes, capacity padding) add exactly zero to every sum."""
    Q, K = support.shape
    live = (weight[:, None] != 0) & np.any(grad != 0, axis=-1)  # (Q,K)
    offsets = np.concatenate([[0], np.cumsum(live.sum(axis=1))]).astype(np.int32)
    sup = np.zeros(Q * K, np.int32)
    g = np.zeros((Q * K, 3))
    n = int(offsets[-1])
    sup[:n] = support[live]
    g[:n] = grad[live]
    return offsets, sup, g


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NativeGroup:
    """A K-slot group (e.g. EFG points) for the native group kernel, ragged: ``offsets (Q+1,)``
    int32, ``slot_support (Q·K,)`` int32 and ``slot_grad (Q·K, 3)`` = ∂N/∂X of the live slots,
    point q's at ``offsets[q]:offsets[q+1]`` (:func:`_ragged_live`), so the kernel reads only the
    support in use; ``weight (Q,)``.  ``support (Q,K)`` and ``grad (Q,K,3)``: the padded layout
    the pure-JAX formula (derivatives, non-CPU backends) runs on."""

    support: jax.Array
    grad: jax.Array
    weight: jax.Array
    offsets: jax.Array
    slot_support: jax.Array
    slot_grad: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NativeP2:
    """A quadratic-tet group (``n`` consecutive points per 10-node tet, :func:`p2_group`) for the
    native element kernel, which gathers a tet's nodes once for all its points.

    ``tets (10, E)`` int32 slot-major (tetra10 order); ``jinv (n, 9, E)``: ``(J⁻¹)_jm`` of the
    isoparametric map ``J = ∂X/∂ξ`` at point q of tet e in row ``3j + m`` (from it and the rule's
    ``bary (n, 4)`` the kernel forms ``∇N_k = J⁻ᵀ ∂N_k/∂ξ``: 9 values a point instead of 30);
    ``wt (n, E)`` the points' rest volumes; slot-major CSR incidence ``inc_ptr (N+1,)``,
    ``inc_idx (10E,)`` (entries ``k·E + e``, the nodal gather).  ``support (Q,10)``, ``grad (Q,10,3)``,
    ``weight (Q,)``: the group as the pure-JAX formula (derivatives, non-CPU backends) runs it.
    ``assembly`` (static): ``"scatter"`` (the element forces added straight into the nodal forces;
    threads add into private copies summed in a fixed order) or ``"gather"`` (element forces to
    slot planes, then the CSR node gather, node ranges split across threads).  Scatter is the
    default: measured 0.7–1.0× the gather's time (experiments/bench_p2.py, docs/step_cost.md) — it
    skips the pass through 30 slot planes, and the nodal forces of a P2 mesh stay in cache."""

    support: jax.Array
    grad: jax.Array
    weight: jax.Array
    tets: jax.Array
    jinv: jax.Array
    wt: jax.Array
    bary: jax.Array
    inc_ptr: jax.Array
    inc_idx: jax.Array
    assembly: str = dataclasses.field(default="scatter", metadata=dict(static=True))

    def astype(self, dtype) -> "NativeP2":
        return dataclasses.replace(self, grad=self.grad.astype(dtype), weight=self.weight.astype(dtype),
                                   jinv=self.jinv.astype(dtype), wt=self.wt.astype(dtype), bary=self.bary.astype(dtype))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SurfacePoints:
    """Contact evaluation points of a refined surface (an EFG patch), padded to a capacity S.

    The world position of point s is the coupled FE–MLS interpolation at its rest position,
    ``x_s = Σ_k values[s,k] x[nodes[s,k]]`` (the kept FE nodes of its cell with their barycentric
    weights, then the particles of its MLS support with their corrected MLS functions), and a
    force ``f_s`` on it acts on the nodes with the same weights (virtual work; the weights sum to
    1, so the total is ``f_s``).  Sparse rows padded with zero weights, evaluated by
    :func:`heartfem.rows.sparse_rows` (a native loop on the CPU).

    ``nodes (S,K)`` int32, ``values (S,K)`` with each row's non-zero entries first, ``length (S,)``
    int32 how many, ``valid (S,1)`` 1/0 (padding points).
    """

    nodes: jax.Array
    values: jax.Array
    valid: jax.Array
    length: jax.Array

    def positions(self, x):
        """``(S,3)`` world positions of the points for nodal positions ``x (N,3)``."""
        return sparse_rows("interpolate", x, self.nodes, self.values, length=self.length)

    def spread(self, fs, n_nodes: int):
        """Nodal forces ``(n_nodes,3)`` of point forces ``fs (S,3)`` (padding points dropped)."""
        return sparse_rows("spread", fs * self.valid, self.nodes, self.values, n_nodes, length=self.length)

    def dense(self, n_nodes: int) -> np.ndarray:
        """Host ``(S, n_nodes)`` interpolation matrix (padding rows zero)."""
        S, K = self.nodes.shape
        B = np.zeros((S, n_nodes))
        np.add.at(B, (np.repeat(np.arange(S), K), np.asarray(self.nodes).reshape(-1)), np.asarray(self.values).reshape(-1))
        return B * np.asarray(self.valid)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NativeTets:
    """The first tet group in the native kernel's layout: ``tets (4,Q)``, ``grad (12,Q)`` with row
    ``3k+j`` = ∂N_k/∂u_j, ``weight (Q,)``, slot-major CSR incidence ``inc_ptr (N+1,)``,
    ``inc_idx (4Q,)``."""

    tets: jax.Array
    grad: jax.Array
    weight: jax.Array
    inc_ptr: jax.Array
    inc_idx: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Discretization:
    """Kernel-ready device arrays of a list of quadrature groups (a pytree).

    ``supports[g] (Q_g, K_g)`` int32, ``grads[g] (Q_g, K_g, 3)``, ``weights[g] (Q_g,)``;
    ``mass (N,)`` lumped nodal masses; ``native``: group 0 again in the native CPU kernel's layout
    when it is a linear-tet group (else None); ``native_groups``: the native layout of each
    following group — groups 1, 2, … after a linear-tet group 0, else groups 0, 1, … —
    :class:`NativeP2` for a quadratic-tet group (the element kernel), else :class:`NativeGroup`
    (the K-slot kernel, e.g. EFG points).  ``n_nodes`` is static.

    Scenes with an EFG patch (:mod:`heartfem.efg`) also carry ``active (N,1)`` — 1 for nodes that
    move, 0 for FE nodes under the patch and unused particle slots, which are frozen — and
    ``rest (N,3)``, the rest positions of all nodes including particles, and ``surface``, the
    patch's contact points (:class:`SurfacePoints`).  All are None otherwise.  Because they live
    in the (traced) discretization, a moved patch brings its own.

    ``law`` (static): the elastic law evaluated at every point (:mod:`heartfem.laws`; default
    St Venant–Kirchhoff).  :meth:`with_law` sets it; a law the native kernels do not implement
    drops ``native`` and ``native_groups``, so the force runs the pure-JAX kernel.  ``frames``:
    the fibre frames ``(Q_g, 3, 3)`` per group an anisotropic law reads (:meth:`with_frames`).
    """

    supports: tuple
    grads: tuple
    weights: tuple
    mass: jax.Array
    native: NativeTets | None
    n_nodes: int = dataclasses.field(metadata=dict(static=True))
    active: jax.Array | None = None
    rest: jax.Array | None = None
    native_groups: tuple = ()
    surface: SurfacePoints | None = None
    law: object = dataclasses.field(default=SVK, metadata=dict(static=True))
    frames: tuple = ()
    nodal: object = None  # heartfem.anp.NodalAverage: the locking-free linear tet (formulation "anp")

    @property
    def dtype(self):
        return self.mass.dtype

    def frame(self, g: int):
        """``(Q_g, 3, 3)`` fibre frames of group ``g`` (rows f₀, s₀, n₀), or None without fibres."""
        return self.frames[g] if g < len(self.frames) else None

    def with_frames(self, frames) -> "Discretization":
        """The same discretization with fibre frames ``frames[g] (Q_g, 3, 3)`` per group (for an
        anisotropic law; :mod:`heartfem.fibres`, whose ``check_frames`` makes sure each frame's rows
        are orthonormal — here only the shapes are checked)."""
        frames = tuple(jnp.asarray(f, self.dtype) for f in frames)
        for g, f in enumerate(frames):
            if f.shape != (self.weights[g].shape[0], 3, 3):
                raise ValueError(f"fibre frames of group {g}: expected shape {(self.weights[g].shape[0], 3, 3)}, "
                                 f"got {tuple(f.shape)}")
        return dataclasses.replace(self, frames=frames)

    def with_law(self, law) -> "Discretization":
        """The same discretization evaluating the elastic ``law`` (an instance, e.g. ``SVK``)."""
        if law.native:
            return dataclasses.replace(self, law=law)
        return dataclasses.replace(self, law=law, native=None, native_groups=())

    def astype(self, dtype) -> "Discretization":
        nat = self.native
        if nat is not None:
            nat = dataclasses.replace(nat, grad=nat.grad.astype(dtype), weight=nat.weight.astype(dtype))
        cast = lambda a: None if a is None else a.astype(dtype)  # noqa: E731
        ngs = tuple(g.astype(dtype) if isinstance(g, NativeP2) else
                    dataclasses.replace(g, grad=g.grad.astype(dtype), weight=g.weight.astype(dtype),
                                        slot_grad=g.slot_grad.astype(dtype)) for g in self.native_groups)
        return dataclasses.replace(
            self,
            grads=tuple(g.astype(dtype) for g in self.grads),
            weights=tuple(w.astype(dtype) for w in self.weights),
            mass=self.mass.astype(dtype),
            native=nat,
            native_groups=ngs,
            surface=None if self.surface is None else dataclasses.replace(
                self.surface, values=self.surface.values.astype(dtype), valid=self.surface.valid.astype(dtype)),
            active=cast(self.active),
            rest=cast(self.rest),
            frames=tuple(f.astype(dtype) for f in self.frames),
            nodal=None if self.nodal is None else self.nodal.astype(dtype),
        )


def _p2_rule_of(g: QuadratureGroup):
    """``(bary (n,4), jinv (E,n,3,3))`` when ``g`` is a quadratic-tet group of :func:`p2_group` —
    n consecutive points per tet sharing one support of 10 nodes, whose gradients are
    ``∇N_k = J⁻ᵀ ∂N_k/∂ξ(λ_q)`` at the points of a :func:`~heartfem.elements.tet_rule` — else None.
    ``J⁻¹`` is recovered from the gradients by least squares (∂N/∂ξ has rank 3) and the group is
    taken only when that reproduces every gradient to 1e-10."""
    Q, K = g.support.shape
    if K != 10 or Q == 0 or np.any(g.support < 0):
        return None
    for degree in (2, 1, 3, 5, 7):
        bary, _ = tet_rule(degree)
        n = len(bary)
        if Q % n:
            continue
        E = Q // n
        sup = g.support.reshape(E, n, 10)
        if not np.all(sup == sup[:, :1]):
            continue
        dN = p2_shape_grad(bary)  # (n,10,3)
        grad = g.grad.reshape(E, n, 10, 3)
        jinv = np.einsum("qjk,eqkm->eqjm", np.linalg.pinv(dN), grad)
        err = np.abs(np.einsum("qkj,eqjm->eqkm", dN, jinv) - grad).max()
        if err <= 1e-10 * max(np.abs(grad).max(), 1e-300):
            return bary, jinv
    return None


def _native_p2(g: QuadratureGroup, n_nodes: int, dtype) -> NativeP2 | None:
    """The :class:`NativeP2` layout of a quadratic-tet group, or None for any other group."""
    rule = _p2_rule_of(g)
    if rule is None:
        return None
    bary, jinv = rule
    E, n = jinv.shape[:2]
    tets = g.support[::n]  # (E,10)
    ptr, idx = _slot_incidence(tets, n_nodes)
    return NativeP2(
        support=jnp.asarray(g.support, jnp.int32),
        grad=jnp.asarray(g.grad, dtype),
        weight=jnp.asarray(g.weight, dtype),
        tets=jnp.asarray(tets.T, jnp.int32),
        jinv=jnp.asarray(jinv.reshape(E, n, 9).transpose(1, 2, 0), dtype),
        wt=jnp.asarray(g.weight.reshape(E, n).T, dtype),
        bary=jnp.asarray(bary, dtype),
        inc_ptr=jnp.asarray(ptr),
        inc_idx=jnp.asarray(idx),
    )


def discretize(groups: Sequence[QuadratureGroup], mass: np.ndarray, dtype=jnp.float32, *, active=None,
               rest=None, surface=None, p2_kernel: str = "element") -> Discretization:
    """Stack host groups and masses into a :class:`Discretization` of ``dtype``.

    ``active (N,)``, ``rest (N,3)`` and ``surface`` (host ``(nodes (S,K), values (S,K), valid (S,))``,
    see :class:`SurfacePoints`): optional, for scenes with an EFG patch.  ``p2_kernel``: the native
    kernel of a quadratic-tet group — ``"element"`` (:class:`NativeP2`, the default) or ``"slots"``
    (the K-slot group kernel, point by point; kept for comparison, docs/step_cost.md)."""
    if p2_kernel not in ("element", "slots"):
        raise ValueError(f"p2_kernel must be 'element' or 'slots', got {p2_kernel!r}")
    mass = np.asarray(mass, dtype=np.float64)
    n_nodes = int(len(mass))
    for g in groups:
        if g.support.max(initial=-1) >= n_nodes:
            raise ValueError(f"group {g.name!r} references node {g.support.max()} but there are {n_nodes} nodes")
    if active is not None:
        mass = np.where(np.asarray(active) > 0, mass, np.where(mass > 0, mass, 1.0))
    if np.any(mass <= 0):
        bad = int(np.flatnonzero(mass <= 0)[0])
        raise ValueError(f"node {bad} has non-positive mass {mass[bad]}: is it used by any element?")
    native = None
    g0 = groups[0]
    if g0.support_size == 4 and np.all(g0.support >= 0):
        ptr, idx = _slot_incidence(g0.support, n_nodes)
        native = NativeTets(
            tets=jnp.asarray(g0.support.T, jnp.int32),
            grad=jnp.asarray(g0.grad.reshape(g0.n_points, 12).T, dtype),
            weight=jnp.asarray(g0.weight, dtype),
            inc_ptr=jnp.asarray(ptr),
            inc_idx=jnp.asarray(idx),
        )
    native_groups = []
    for g in (groups[1:] if native is not None else groups):
        p2 = _native_p2(g, n_nodes, dtype) if p2_kernel == "element" else None
        if p2 is not None:
            native_groups.append(p2)
            continue
        sup = np.maximum(g.support, 0)
        off, slot_sup, slot_grad = _ragged_live(sup, g.grad, g.weight)
        native_groups.append(NativeGroup(
            support=jnp.asarray(sup, jnp.int32),
            grad=jnp.asarray(g.grad, dtype),
            weight=jnp.asarray(g.weight, dtype),
            offsets=jnp.asarray(off),
            slot_support=jnp.asarray(slot_sup),
            slot_grad=jnp.asarray(slot_grad, dtype),
        ))
    return Discretization(
        supports=tuple(jnp.asarray(np.maximum(g.support, 0), jnp.int32) for g in groups),
        grads=tuple(jnp.asarray(g.grad, dtype) for g in groups),
        weights=tuple(jnp.asarray(g.weight, dtype) for g in groups),
        mass=jnp.asarray(mass, dtype),
        native=native,
        n_nodes=n_nodes,
        active=None if active is None else jnp.asarray(np.asarray(active, np.float64)[:, None], dtype),
        rest=None if rest is None else jnp.asarray(rest, dtype),
        native_groups=tuple(native_groups),
        surface=None if surface is None else _surface_points(surface, dtype),
    )


def _surface_points(surface, dtype) -> SurfacePoints:
    """:class:`SurfacePoints` of host ``(nodes (S,K), values (S,K), valid (S,))``, each row's
    non-zero entries moved first (a stable sort: the order of the sum is kept) and counted."""
    nodes, values, valid = (np.asarray(a) for a in surface)
    order = np.argsort(values == 0, axis=1, kind="stable")
    return SurfacePoints(nodes=jnp.asarray(np.take_along_axis(nodes, order, axis=1), jnp.int32),
                         values=jnp.asarray(np.take_along_axis(values, order, axis=1), dtype),
                         valid=jnp.asarray(np.asarray(valid, np.float64)[:, None], dtype),
                         length=jnp.asarray((values != 0).sum(axis=1), jnp.int32))


def from_mesh(mesh, density: float = 1.0, dtype=jnp.float32, *, quadrature_degree: int = 2,
              formulation: str = "standard") -> Discretization:
    """The discretization of a :class:`~heartfem.mesh.TetMesh`: linear tets (one point each, rest
    volumes, β) or quadratic tets (:func:`p2_group` with a rule of ``quadrature_degree``, HRZ
    masses; module docstring), with lumped masses.  ``formulation="anp"``: linear tets whose
    volumetric energy is averaged at the nodes (locking-free, :mod:`heartfem.anp`; pure-JAX force)."""
    if not np.isfinite(density) or density <= 0:
        raise ValueError(f"density must be a positive number, got {density!r}")
    if formulation not in anp.FORMULATIONS:
        raise ValueError(f"unknown formulation {formulation!r}; choose one of {list(anp.FORMULATIONS)}")
    tets = np.asarray(mesh.tets)
    group = p2_group(mesh.points, tets, quadrature_degree) if tets.shape[1] == 10 else tet_group(mesh.points, tets)
    disc = discretize([group], lumped_masses(mesh.points, tets, density), dtype)
    if formulation == "anp":
        disc = dataclasses.replace(disc, native=None, native_groups=(),
                                   nodal=anp.build(tets, group.weight, mesh.n_nodes, dtype))
    return disc
