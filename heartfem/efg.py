"""Element-Free Galerkin: MLS shape functions and refinement patches coupled to the FE mesh.

MLS (MODEL.md §6), linear basis shifted and scaled about the evaluation point x̄ with length s:
``p(y) = [1, (y − x̄)/s]``, ``A(x) = Σ_I w_I(x) p_I p_Iᵀ``, ``A γ = b``, ``φ_I = w_I p_Iᵀ γ`` and
``∇γ = A⁻¹(∇b − ∇A γ)``, ``∇φ_I = ∇w_I p_Iᵀγ + w_I p_Iᵀ∇γ``.  Plain MLS has ``b = p(x)``.  The
shift makes A well conditioned; MLS functions do not depend on it, so x̄ is held fixed when
differentiating (the derivative formula is exact, checked against ``jax.jacfwd``).

Coupling — Huerta & Fernández-Méndez (2000), chosen over Belytschko's ramp because it keeps
*linear consistency everywhere* (the coupled patch test passes exactly, with no blending
function to tune), and because the particle functions vanish by themselves in complete FE
elements, so the patch is confined to the elements it replaces.  The FE nodes inside the zone
are *removed*; in every element touching a removed node (an "EFG cell") the displacement is
``Σ_kept N_j x_j + Σ_I φ_I x_I`` with the corrected MLS right-hand side
``b(x) = Σ_removed N_j(x) p(x_j)`` (so ``Σ_kept N_j p_j + Σ_I φ_I p_I = p`` exactly).

A :class:`Refinement` is static (capacities, spacing, weights); :func:`build_patch` places it at
a centre and returns fixed-shape arrays — a :class:`~heartfem.discretize.Discretization` with
one more quadrature group — so moving the patch reuses the compiled step.  Masses are row sums
of the consistent mass (``m_a = ρ Σ_q w_q N_a(x_q)``), or HRZ / Shepard lumps (:class:`Refinement`).

Contact: MLS parameters are not displacements, so a tool does not act on particles but on the
patch's *surface points* — a lattice of spacing ≈ h on the boundary faces of the EFG cells — at
their interpolated positions ``x_s = Σ_kept N_j x_j + Σ_I φ_I x_I``, and the penalty force goes
back to the nodes with the same weights (:class:`~heartfem.discretize.SurfacePoints`, carried by
the discretization so that a moved patch brings its own).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .discretize import QuadratureGroup, discretize, tet_gradients
from .stepping.driver import State

__all__ = [
    "weight_function",
    "mls_shape",
    "mls_shapes",
    "neighbours",
    "EFGError",
]


class EFGError(ValueError):
    """A support with too few (or coplanar) particles, an overflowing capacity, a bad patch."""


def weight_function(r, kind: str = "cubic"):
    """MLS weight ``w(r)`` and ``dw/dr`` for ``r = |x − x_I| / d_I`` (zero for r ≥ 1).

    cubic spline: ``2/3 − 4r² + 4r³`` (r ≤ ½), ``4/3 − 4r + 4r² − (4/3)r³`` (½ < r ≤ 1);
    quartic: ``1 − 6r² + 8r³ − 3r⁴``.
    """
    r = jnp.asarray(r)
    inside = r < 1.0
    if kind == "cubic":
        near = r <= 0.5
        w = jnp.where(near, 2 / 3 - 4 * r**2 + 4 * r**3, 4 / 3 - 4 * r + 4 * r**2 - (4 / 3) * r**3)
        dw = jnp.where(near, -8 * r + 12 * r**2, -4 + 8 * r - 4 * r**2)
    elif kind == "quartic":
        w = 1 - 6 * r**2 + 8 * r**3 - 3 * r**4
        dw = -12 * r + 24 * r**2 - 12 * r**3
    else:
        raise ValueError(f"unknown MLS weight {kind!r}; choose 'cubic' or 'quartic'")
    return jnp.where(inside, w, 0.0), jnp.where(inside, dw, 0.0)


def _weight_host(r: np.ndarray, kind: str = "cubic") -> np.ndarray:
    """:func:`weight_function`'s ``w(r)`` in numpy, for the host-side set-up of a patch (a jnp
    call there compiles a new small XLA program for every new array shape: a placement's point
    and neighbour counts differ each time)."""
    r = np.asarray(r, np.float64)
    if kind == "cubic":
        w = np.where(r <= 0.5, 2 / 3 - 4 * r**2 + 4 * r**3, 4 / 3 - 4 * r + 4 * r**2 - (4 / 3) * r**3)
    elif kind == "quartic":
        w = 1 - 6 * r**2 + 8 * r**3 - 3 * r**4
    else:
        raise ValueError(f"unknown MLS weight {kind!r}; choose 'cubic' or 'quartic'")
    return np.where(r < 1.0, w, 0.0)


def _basis(y, center, scale):
    """``p(y) = [1, (y − x̄)/s]`` for y (..., 3) → (..., 4)."""
    one = jnp.ones(y.shape[:-1] + (1,), y.dtype)
    c = jnp.reshape(center, (1,) * (y.ndim - 1) + (3,))
    return jnp.concatenate([one, (y - c) / scale], axis=-1)


def mls_shape(x, xi, di, valid, *, scale, center=None, b=None, db=None, kind: str = "cubic"):
    """MLS shape functions and gradients at one point.

    ``x (3,)`` evaluation point; ``xi (K,3)`` particle positions, ``di (K,)`` support radii,
    ``valid (K,)`` bool (padding slots False); ``scale`` the basis length; ``center`` the basis
    shift (default: x itself, held constant); ``b (4,)``, ``db (4,3)`` the right-hand side and
    its gradient in that basis (default: plain MLS, ``b = p(x)``).
    Returns ``phi (K,)``, ``dphi (K,3)`` and the moment matrix ``A (4,4)`` (its conditioning is
    checked on the host: a batched LAPACK eigensolver inside XLA's two-thread CPU pool can
    deadlock against another parallel kernel).
    """
    center = jax.lax.stop_gradient(x) if center is None else center
    d = x[None, :] - xi  # (K,3)
    dist = jnp.sqrt(jnp.sum(d * d, axis=-1))
    r = dist / di
    w, dwdr = weight_function(r, kind)
    w = jnp.where(valid, w, 0.0)
    safe = jnp.where(dist > 0, dist, 1.0)
    dw = jnp.where((valid & (dist > 0))[:, None], (dwdr / (di * safe))[:, None] * d, 0.0)  # (K,3)
    P = _basis(xi, center, scale)  # (K,4)
    A = jnp.einsum("k,ka,kb->ab", w, P, P)
    dA = jnp.einsum("kc,ka,kb->abc", dw, P, P)  # (4,4,3)
    if b is None:
        b = _basis(x[None], center, scale)[0]
        db = jnp.concatenate([jnp.zeros((1, 3), x.dtype), jnp.eye(3, dtype=x.dtype) / scale], axis=0)
    gamma = jnp.linalg.solve(A, b)
    dgamma = jnp.linalg.solve(A, db - jnp.einsum("abc,b->ac", dA, gamma))  # (4,3)
    pg = P @ gamma  # (K,)
    phi = w * pg
    dphi = dw * pg[:, None] + w[:, None] * (P @ dgamma)
    return phi, dphi, A


def mls_shapes(points, particles, radii, nbr, *, scale, kind="cubic", b=None, db=None):
    """:func:`mls_shape` vmapped over M points with neighbour lists ``nbr (M,K)`` (−1 = padding).

    Returns ``phi (M,K)``, ``dphi (M,K,3)``, ``min_eig (M,)`` (numpy: the smallest eigenvalue of
    each moment matrix, computed on the host).
    """
    phi, dphi, A = _mls_shapes(points, particles, radii, nbr, scale=scale, kind=kind, b=b, db=db)
    return phi, dphi, np.linalg.eigvalsh(np.asarray(A))[:, 0]


@functools.partial(jax.jit, static_argnames=("kind",))
def _mls_shapes(points, particles, radii, nbr, *, scale, kind="cubic", b=None, db=None):
    valid = nbr >= 0
    idx = jnp.maximum(nbr, 0)
    xi, di = particles[idx], radii[idx]
    if b is None:
        f = lambda x, xi_, di_, v: mls_shape(x, xi_, di_, v, scale=scale, kind=kind)  # noqa: E731
        return jax.vmap(f)(points, xi, di, valid)
    f = lambda x, xi_, di_, v, b_, db_: mls_shape(x, xi_, di_, v, scale=scale, kind=kind, b=b_, db=db_)  # noqa
    return jax.vmap(f)(points, xi, di, valid, b, db)


def neighbours(points: np.ndarray, particles: np.ndarray, radii: np.ndarray, capacity: int) -> np.ndarray:
    """Fixed-capacity neighbour lists ``(M, capacity)`` (−1 padded): particles I with
    ``|x − x_I| < d_I``.  Raises :class:`EFGError` naming the point when a support overflows the
    capacity or holds fewer than 4 particles."""
    tree = cKDTree(particles)
    M = len(points)
    rows, cand = _flat_lists(tree.query_ball_point(points, float(np.max(radii))))
    inside = np.linalg.norm(points[rows] - particles[cand], axis=1) < radii[cand]
    rows, cand = rows[inside], cand[inside]
    counts = np.bincount(rows, minlength=M)
    bad = np.flatnonzero((counts < 4) | (counts > capacity))
    if bad.size:
        m, n = int(bad[0]), int(counts[bad[0]])
        if n < 4:
            raise EFGError(f"MLS support of point {m} at {np.round(points[m], 6).tolist()} holds {n} "
                           "particles; at least 4 non-coplanar are needed (increase d_max or the particle density)")
        raise EFGError(f"MLS support of point {m} holds {n} particles, more than the capacity "
                       f"{capacity}; raise Refinement.support_capacity")
    order = np.lexsort((cand, rows))  # by point, then by particle index
    rows, cand = rows[order], cand[order]
    out = np.full((M, capacity), -1, dtype=np.int32)
    out[rows, _slots(counts)] = cand
    return out


def _flat_lists(lists) -> tuple[np.ndarray, np.ndarray]:
    """``(row, item)`` pairs of a list of index lists (a KD-tree's ball query), as two arrays."""
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    items = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    return np.repeat(np.arange(len(lists)), counts), items


def _slots(counts: np.ndarray) -> np.ndarray:
    """The position of each item within its row, for items grouped by row with ``counts`` per row."""
    starts = np.cumsum(counts) - counts
    return np.arange(int(counts.sum())) - np.repeat(starts, counts)


# --------------------------------------------------------------------------- quadrature
_GAUSS4 = (np.array([[0.5854101966249685] + [0.1381966011250105] * 3]), 0.25)


@lru_cache(maxsize=None)
def _reference_rule(subdivisions: int, gauss: int) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric points ``(M,4)`` and weights ``(M,)`` (sum 1) of a tet split ``subdivisions``
    times into 8 by edge midpoints, with a 1- or 4-point Gauss rule (degree 1 / 2) per sub-tet."""
    tets = [np.eye(4)]  # each sub-tet: 4 barycentric vertices (rows)
    for _ in range(subdivisions):
        new = []
        for T in tets:
            m = {(i, j): 0.5 * (T[i] + T[j]) for i in range(4) for j in range(i + 1, 4)}
            v = lambda i, j: T[i] if i == j else m[(min(i, j), max(i, j))]  # noqa: E731
            new += [np.stack([v(0, 0), v(0, 1), v(0, 2), v(0, 3)]), np.stack([v(0, 1), v(1, 1), v(1, 2), v(1, 3)]),
                    np.stack([v(0, 2), v(1, 2), v(2, 2), v(2, 3)]), np.stack([v(0, 3), v(1, 3), v(2, 3), v(3, 3)]),
                    np.stack([v(0, 1), v(0, 2), v(0, 3), v(1, 3)]), np.stack([v(0, 1), v(0, 2), v(1, 2), v(1, 3)]),
                    np.stack([v(0, 2), v(0, 3), v(1, 3), v(2, 3)]), np.stack([v(0, 2), v(1, 2), v(1, 3), v(2, 3)])]
        tets = new
    if gauss == 1:
        lam = np.full((1, 4), 0.25)
    elif gauss == 4:
        a, b = 0.5854101966249685, 0.1381966011250105
        lam = np.full((4, 4), b) + np.eye(4) * (a - b)
    else:
        raise ValueError(f"gauss must be 1 or 4 points per sub-tet, got {gauss}")
    pts = np.concatenate([lam @ T for T in tets])
    return pts, np.full(len(pts), 1.0 / len(pts))


# --------------------------------------------------------------------------- patches
@dataclasses.dataclass(frozen=True)
class Refinement:
    """A refinement zone's static description (hashable): what :func:`build_patch` places.

    ``radius``: FE nodes within it of the centre are replaced by particles [length];
    ``spacing``: particle lattice spacing h [length]; ``d_max``: support radius ``d_max · h``;
    ``weight``: "cubic" | "quartic"; ``subdivisions``/``gauss``: background quadrature of each
    EFG cell (8^s sub-tets × 1 or 4 Gauss points); ``*_capacity``: fixed sizes, so a patch placed
    anywhere has the same array shapes (None: sized from the first placement with 50 % slack);
    ``min_removed_share``: lattice particles are seeded only where the removed FE nodes carry at
    least this share of the FE interpolation (deeper in the transition the corrected MLS gives
    particles negative row-sum masses); ``min_neighbours``: supports are widened so that every
    quadrature point sees at least this many particles; ``lumping``: "row_sum" (MODEL.md §6;
    corrected MLS functions can make a row sum non-positive, which is refused) or "hrz" (the
    consistent mass's diagonal scaled to the zone's mass: positive by construction) or "shepard"
    (kept FE nodes their barycentric row sums, particles the removed nodes' share ``Σ_removed N_j``
    split by Shepard functions ``w_I/Σ w``: positive, total mass exact, and no near-zero masses
    for particles whose ``Σ φ_I²`` is small — those set the penalty-contact Δt under HRZ);
    ``node_support``: support radius of the particles placed at removed FE nodes, ``node_support ·
    h`` (None: ``d_max · H``, H the node's longest FE edge — supports that span the whole zone and
    make every point's support, hence the kernel's K, large); quadrature and surface points are
    covered either way by the ``min_neighbours`` widening.  ``surface_capacity``: contact points
    of the patch surface (see :func:`build_patch`).  ``lattice_offset``: the particle lattice
    starts this many spacings inside the EFG cells' bounding box (0.5: off its faces; 0: on them,
    so a box-shaped body's surface near the tool carries particles at spacing h).
    """

    radius: float
    spacing: float
    d_max: float = 2.2
    weight: str = "cubic"
    subdivisions: int = 1
    gauss: int = 4
    particle_capacity: int | None = None
    cell_capacity: int | None = None
    support_capacity: int | None = None
    surface_capacity: int | None = None
    min_removed_share: float = 0.5
    min_neighbours: int = 8
    lumping: str = "row_sum"
    node_support: float | None = None
    lattice_offset: float = 0.5

    def with_capacities(self, n_particles: int, n_cells: int, support: int, n_surface: int = 0,
                        slack: float = 1.5) -> "Refinement":
        return dataclasses.replace(
            self,
            particle_capacity=self.particle_capacity or int(np.ceil(slack * n_particles)),
            cell_capacity=self.cell_capacity or int(np.ceil(slack * n_cells)),
            support_capacity=self.support_capacity or int(np.ceil(1.25 * support)),
            surface_capacity=self.surface_capacity or max(1, int(np.ceil(slack * n_surface))),
        )


@dataclasses.dataclass(frozen=True)
class Patch:
    """A placed refinement: the coupled :class:`~heartfem.discretize.Discretization` and the maps
    between FE and particle fields (device arrays; shapes fixed by the refinement's capacities).

    ``disc``: groups [FE tets with the EFG cells' weights zeroed, EFG points]; ``n_fe`` FE nodes
    followed by ``particle_capacity`` particle slots.  ``interp_nodes (P,4)``/``interp_bary (P,4)``:
    each particle's host tet and barycentric coordinates (FE → particles); ``removed (R,)`` FE
    nodes under the patch (−1 padded) and ``release_nbr (R,K)``/``release_phi (R,K)`` their MLS
    weights (particles → FE).
    """

    disc: object
    n_fe: int
    centre: np.ndarray
    n_particles: int
    n_cells: int
    interp_nodes: jax.Array
    interp_bary: jax.Array
    removed: jax.Array
    release_nbr: jax.Array
    release_phi: jax.Array
    refinement: Refinement
    surface: object = None  # heartfem.discretize.SurfacePoints: the contact points (also disc.surface)


def _lattice_in_cells(X, tets, cells, h, offset=0.5):
    """Points of the lattice of spacing h inside the union of the given tets (closed: points on
    their faces count), with their host tet and barycentric coordinates.  The lattice starts
    ``offset · h`` inside the cells' bounding box: 0.5 keeps particles off the box faces, 0 puts
    them on the body's surface where that is a box face."""
    P = X[tets[cells]]  # (C,4,3)
    lo, hi = P.min(axis=(0, 1)), P.max(axis=(0, 1))
    start = offset * h * 0.999 if offset > 0 else 0.0
    axes = [np.arange(lo[d] + start, hi[d] + 1e-9 * h, h) for d in range(3)]
    if any(a.size == 0 for a in axes):
        return np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 4))
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    Dm = np.swapaxes(P[:, 1:] - P[:, :1], 1, 2)
    inv = np.linalg.inv(Dm)
    tree = cKDTree(P.mean(axis=1))
    reach = float(np.max(np.linalg.norm(P - P.mean(axis=1, keepdims=True), axis=2)))
    # every (lattice point, candidate cell) pair at once; a point's host is its first candidate
    # (in the tree's sorted order) that contains it
    lists = tree.query_ball_point(grid, reach)
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    gi = np.repeat(np.arange(len(grid)), counts)
    cand = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    lam = np.einsum("pij,pj->pi", inv[cand], grid[gi] - P[cand, 0])
    l4 = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
    hit = np.flatnonzero(l4.min(axis=1) >= -1e-12)
    first = hit[np.unique(gi[hit], return_index=True)[1]]
    return grid[gi[first]].reshape(-1, 3), cells[cand[first]].astype(int), l4[first].reshape(-1, 4)


def _surface_lattice(mesh, X, cells, removed_mask, h):
    """Contact points of the refined zone: a barycentric lattice of spacing ≈ h on every boundary
    face owned by an EFG cell (``n = round(shortest edge / h)`` divisions per face, so on the
    column's faces it is the surface node set of the uniform mesh of spacing h).

    Points at kept FE nodes are left out (the FE contact already acts there).  Returns points
    (S,3), host cell (S,), barycentric coordinates in the host (S,4).
    """
    faces, owner = mesh.boundary_faces(), mesh.boundary_face_tets()
    in_zone = np.isin(owner, cells)
    tets = np.asarray(mesh.tets)
    pts, host, bary, seen = [], [], [], set()
    for f, t in zip(faces[in_zone], owner[in_zone]):
        L = np.linalg.norm(X[f] - X[np.roll(f, 1)], axis=1).min()
        n = max(1, int(round(L / h)))
        slot = [int(np.flatnonzero(tets[t] == a)[0]) for a in f]
        for i in range(n + 1):
            for j in range(n + 1 - i):
                lam3 = np.array([i, j, n - i - j], np.float64) / n
                y = lam3 @ X[f]
                key = tuple(np.round(y / h * 1e6).astype(np.int64))
                corner = int(np.argmax(lam3))
                if key in seen or (lam3[corner] == 1.0 and not removed_mask[f[corner]]):
                    continue
                seen.add(key)
                l4 = np.zeros(4)
                l4[slot] = lam3
                pts.append(y), host.append(t), bary.append(l4)
    return np.asarray(pts).reshape(-1, 3), np.asarray(host, int), np.asarray(bary).reshape(-1, 4)


def _moment_conditioning(points, parts, radii, h, kind, tree=None):
    """``1/cond(A)`` of the MLS moment matrix ``A = Σ_I w_I p_I p_Iᵀ`` (basis scaled by h) at
    each of ``points (M,3)`` (0 where fewer than 4 particles cover it), on the host; ``tree``: a
    ``cKDTree`` of ``parts`` to reuse."""
    tree = cKDTree(parts) if tree is None else tree
    rows, items = _flat_lists(tree.query_ball_point(points, float(radii.max())))
    counts = np.bincount(rows, minlength=len(points))
    K = max(1, int(counts.max(initial=0)))
    nbr = np.zeros((len(points), K), np.int64)
    ok = np.zeros((len(points), K), bool)
    cols = _slots(counts)
    nbr[rows, cols], ok[rows, cols] = items, True
    d = points[:, None, :] - parts[nbr]
    r = np.linalg.norm(d, axis=-1) / radii[nbr]
    w = np.where(ok, _weight_host(r, kind), 0.0)
    P = np.concatenate([np.ones(d.shape[:2] + (1,)), -d / h], axis=-1)
    ev = np.linalg.eigvalsh(np.einsum("mk,mka,mkb->mab", w, P, P))
    return np.where(ev[:, -1] > 0, ev[:, 0] / np.where(ev[:, -1] > 0, ev[:, -1], 1.0), 0.0)


def _condition_supports(points, parts, radii, h, kind, k, rcond=1e-4, rounds=8, tree=None):
    """Widen supports until every one of ``points`` has a well-conditioned moment matrix.

    Near the patch edge a point's k nearest particles can be (nearly) coplanar — a layer of
    particles at removed FE nodes on a surface, with the lattice only on one side — so covering
    k particles is not enough at fine spacings.  Each round takes the points with ``1/cond(A) <
    rcond`` and stretches the supports of their next 4 nearest particles to reach them (×1.05),
    so only supports near trouble grow.  Returns the new radii (a copy)."""
    radii = radii.copy()
    tree = cKDTree(parts) if tree is None else tree
    for _ in range(rounds):
        bad = np.flatnonzero(_moment_conditioning(points, parts, radii, h, kind, tree) < rcond)
        if bad.size == 0:
            break
        k = min(k + 4, len(parts))
        dist, near = tree.query(points[bad], k=k)
        np.maximum.at(radii, near.reshape(-1), 1.05 * dist.reshape(-1))
    return radii


def _padded_mls(points, parts, radii, nbr, h, kind, P_cap, M_cap, b=None, db=None):
    """:func:`mls_shapes` on inputs padded to capacities (one compilation per refinement)."""
    M, P = len(points), len(parts)
    pad = lambda a, n, fill: np.concatenate([a, np.broadcast_to(fill, (n - len(a),) + a.shape[1:])])  # noqa: E731
    pts = pad(points, M_cap, points[0])
    prt = pad(parts, P_cap, parts[0] + 1e3 * h)
    rad = pad(radii, P_cap, h)
    nb = pad(nbr, M_cap, nbr[0])
    args = dict(scale=h, kind=kind)
    if b is not None:
        args.update(b=jnp.asarray(pad(b, M_cap, b[0])), db=jnp.asarray(pad(db, M_cap, db[0])))
    out = mls_shapes(jnp.asarray(pts), jnp.asarray(prt), jnp.asarray(rad), jnp.asarray(nb), **args)
    return tuple(np.asarray(o)[:M] for o in out)


def build_patch(mesh, refinement: Refinement, centre, *, density: float = 1.0, dtype=jnp.float32,
                keep: np.ndarray | None = None) -> Patch:
    """Place ``refinement`` at ``centre`` on ``mesh`` (see the module docstring).

    ``keep (N,)``: FE nodes that may not be removed (e.g. held by a FixedNodes effect).
    Raises :class:`EFGError` naming what does not fit: no node in the zone, a capacity overflow,
    a support with too few particles, a particle with non-positive lumped mass.
    """
    ref = refinement
    X, tets = np.asarray(mesh.points, np.float64), np.asarray(mesh.tets)
    if tets.shape[1] != 4:
        raise EFGError(f"an EFG patch couples to linear tets only; this mesh has {tets.shape[1]}-node tets "
                       "(use mesh.to_linear(), or refine the quadratic mesh instead)")
    N = len(X)
    c = np.asarray(centre, np.float64).reshape(3)
    h = float(ref.spacing)
    removed_mask = np.linalg.norm(X - c, axis=1) < ref.radius
    if keep is not None:
        removed_mask &= ~np.asarray(keep, bool)
    removed = np.flatnonzero(removed_mask)
    if removed.size == 0:
        raise EFGError(f"refinement zone at {c.tolist()} with radius {ref.radius} contains no (free) FE node")
    cells = np.flatnonzero(removed_mask[tets].any(axis=1))
    # particles: the removed nodes' positions plus the lattice inside the EFG cells
    lat, lat_host, lat_bary = _lattice_in_cells(X, tets, cells, h, ref.lattice_offset)
    far = cKDTree(X[removed]).query(lat)[0] > 0.4 * h if len(lat) else np.zeros(0, bool)
    # only where the removed nodes dominate the FE interpolation: particles deep in the transition
    # (Σ_removed N_j small) get negative row-sum masses from the corrected MLS
    inner = (lat_bary * removed_mask[tets[lat_host]]).sum(axis=1) >= ref.min_removed_share if len(lat) else far
    lat, lat_host, lat_bary = lat[far & inner], lat_host[far & inner], lat_bary[far & inner]
    node_host = np.array([np.flatnonzero((tets[cells] == j).any(axis=1))[0] for j in removed])
    node_host = cells[node_host]
    node_bary = (tets[node_host] == removed[:, None]).astype(np.float64)
    parts = np.concatenate([X[removed], lat])
    host = np.concatenate([node_host, lat_host])
    bary = np.concatenate([node_bary, lat_bary])
    n_p = len(parts)
    # supports: lattice particles d_max·h; particles at removed FE nodes d_max·H, H their longest
    # FE edge, so that every point of the transition cells sees ≥ 4 non-coplanar particles
    edges = mesh.edges()
    elen = np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1)
    H = np.zeros(N)
    np.maximum.at(H, edges[:, 0], elen)
    np.maximum.at(H, edges[:, 1], elen)
    r_nodes = ref.d_max * np.maximum(H[removed], h) if ref.node_support is None else np.full(removed.size, ref.node_support * h)
    radii = np.concatenate([r_nodes, np.full(len(lat), ref.d_max * h)])
    lam_ref, w_ref = _reference_rule(ref.subdivisions, ref.gauss)
    M = len(w_ref)
    grad_fe, vol = tet_gradients(X, tets)
    qx = np.einsum("mk,ckd->cmd", lam_ref, X[tets[cells]]).reshape(-1, 3)  # (C*M,3)
    qw = (w_ref[None, :] * vol[cells, None]).reshape(-1)
    qlam = np.broadcast_to(lam_ref, (len(cells), M, 4)).reshape(-1, 4)
    qcell = np.repeat(cells, M)
    # contact points on the patch surface; those with a removed FE node in their cell need particles
    sx, s_host, s_bary = _surface_lattice(mesh, X, cells, removed_mask, h)
    s_rem = (s_bary * removed_mask[tets[s_host]]).sum(axis=1) > 0
    # every quadrature (and such surface) point must see its k nearest particles: widen their supports
    tree = cKDTree(parts)
    k = min(ref.min_neighbours, n_p)
    cover = np.concatenate([qx, sx[s_rem]])
    dist, near = tree.query(cover, k=k)
    dist, near = dist.reshape(len(cover), k), near.reshape(len(cover), k)
    np.maximum.at(radii, near.reshape(-1), 1.05 * dist.reshape(-1))
    radii = _condition_supports(cover, parts, radii, h, ref.weight, k, tree=tree)
    counts = (np.linalg.norm(qx[:, None, :] - parts[None, :, :], axis=2) < radii[None, :]).sum(axis=1)
    if s_rem.any():
        s_counts = (np.linalg.norm(sx[s_rem, None, :] - parts[None], axis=2) < radii[None, :]).sum(axis=1)
        counts = np.concatenate([counts, s_counts])
    ref = ref.with_capacities(n_p, len(cells), int(counts.max(initial=4)), len(sx))
    P_cap, C_cap, Kp = ref.particle_capacity, ref.cell_capacity, ref.support_capacity
    S_cap = ref.surface_capacity
    if n_p > P_cap or len(cells) > C_cap or len(sx) > S_cap:
        raise EFGError(f"patch at {c.tolist()} needs {n_p} particles, {len(cells)} cells and {len(sx)} surface "
                       f"points; capacities are {P_cap}, {C_cap} and {S_cap} (raise Refinement.particle_capacity "
                       "/ cell_capacity / surface_capacity)")
    nbr = neighbours(qx, parts, radii, Kp)
    # corrected MLS right-hand side b = Σ_removed N_j p(x_j) about x̄ = x_q
    qnodes = tets[qcell]  # (Q,4)
    rem_slot = removed_mask[qnodes]  # (Q,4)
    pj = np.concatenate([np.ones(qnodes.shape + (1,)), (X[qnodes] - qx[:, None, :]) / h], axis=-1)  # (Q,4,4)
    lam_rem = np.where(rem_slot, qlam, 0.0)
    b = np.einsum("qj,qja->qa", lam_rem, pj)
    db = np.einsum("qja,qjc->qac", pj, np.where(rem_slot[..., None], grad_fe[qcell], 0.0))
    Q, Q_cap = len(qx), C_cap * M
    phi, dphi, mineig = _padded_mls(qx, parts, radii, nbr, h, ref.weight, P_cap, Q_cap, b, db)
    if np.any(mineig < 1e-10):
        m = int(np.argmin(mineig))
        raise EFGError(f"MLS moment matrix at quadrature point {m} ({np.round(qx[m], 6).tolist()}) is singular "
                       f"(smallest eigenvalue {mineig[m]:.2e}): its particles are (nearly) coplanar")
    # the EFG group, padded to capacity: 4 FE slots (kept nodes) + Kp particle slots
    sup = np.zeros((Q_cap, 4 + Kp), np.int64)
    grad = np.zeros((Q_cap, 4 + Kp, 3))
    val = np.zeros((Q_cap, 4 + Kp))
    wq = np.zeros(Q_cap)
    sup[:Q, :4] = np.where(rem_slot, 0, qnodes)
    grad[:Q, :4] = np.where(rem_slot[..., None], 0.0, grad_fe[qcell])
    val[:Q, :4] = np.where(rem_slot, 0.0, qlam)
    valid = nbr >= 0
    sup[:Q, 4:] = np.where(valid, N + np.maximum(nbr, 0), 0)
    grad[:Q, 4:] = np.where(valid[..., None], dphi, 0.0)
    val[:Q, 4:] = np.where(valid, phi, 0.0)
    wq[:Q] = qw
    # FE group with the EFG cells switched off
    w_fe = vol.copy()
    w_fe[cells] = 0.0
    groups = [QuadratureGroup(tets, grad_fe, w_fe, name="tets"), QuadratureGroup(sup, grad, wq, name="efg")]
    # row-sum lumped masses over both groups
    n_all = N + P_cap
    mass = np.zeros(n_all)
    np.add.at(mass, tets, density * (w_fe / 4.0)[:, None] * np.ones((1, 4)))
    if ref.lumping == "row_sum":
        np.add.at(mass, sup, density * wq[:, None] * val)
    elif ref.lumping == "hrz":  # diagonal of the consistent mass, scaled to the zone's mass
        diag = np.zeros(n_all)
        np.add.at(diag, sup, wq[:, None] * val**2)
        mass += density * wq.sum() * diag / diag.sum()
    elif ref.lumping == "shepard":  # particle share R = Σ_removed N_j split by Shepard functions
        wI = np.where(valid, _weight_host(np.linalg.norm(qx[:, None, :] - parts[np.maximum(nbr, 0)], axis=-1)
                                          / radii[np.maximum(nbr, 0)], ref.weight), 0.0)
        share = (qlam * rem_slot).sum(axis=1)  # (Q,)
        shep = wI / wI.sum(axis=1, keepdims=True)
        np.add.at(mass, sup[:Q, :4], density * qw[:, None] * val[:Q, :4])
        np.add.at(mass, sup[:Q, 4:], density * (qw * share)[:, None] * shep)
    else:
        raise ValueError(f"unknown lumping {ref.lumping!r}; choose 'row_sum', 'hrz' or 'shepard'")
    bad = np.flatnonzero(mass[N:N + n_p] <= 1e-3 * density * h**3)
    if bad.size:
        raise EFGError(f"particle {int(bad[0])} at {np.round(parts[bad[0]], 6).tolist()} gets lumped mass "
                       f"{mass[N + bad[0]]:.3e} ({ref.lumping} of the corrected MLS functions); "
                       "use Refinement(lumping='hrz') or move/enlarge the patch")
    fe_mass_full = np.zeros(N)
    np.add.at(fe_mass_full, tets, density * (vol / 4.0)[:, None] * np.ones((1, 4)))
    mass[:N][removed] = fe_mass_full[removed]  # frozen, kept positive
    active = np.ones(n_all)
    active[removed] = 0.0
    active[N + n_p:] = 0.0
    rest = np.concatenate([X, parts, np.broadcast_to(c, (P_cap - n_p, 3))])
    surface = _surface_interpolation(sx, s_host, s_bary, s_rem, X, tets, removed_mask, grad_fe, parts, radii, h,
                                     ref, N, P_cap, S_cap)
    disc = discretize(groups, mass, dtype, active=active, rest=rest, surface=surface)
    # maps: FE → particles (barycentric in the host tet), particles → removed FE nodes (plain MLS)
    interp_nodes = np.zeros((P_cap, 4), np.int64)
    interp_bary = np.zeros((P_cap, 4))
    interp_nodes[:n_p], interp_bary[:n_p] = tets[host], bary
    R_cap = P_cap  # removed nodes ≤ particles (each removed node is a particle)
    rnbr = neighbours(X[removed], parts, radii, Kp)
    rphi = _padded_mls(X[removed], parts, radii, rnbr, h, ref.weight, P_cap, R_cap)[0]
    rem_pad = np.full(R_cap, -1, np.int64)
    rem_pad[: removed.size] = removed
    rn = np.zeros((R_cap, Kp), np.int64)
    rp = np.zeros((R_cap, Kp))
    rn[: removed.size] = np.maximum(rnbr, 0)
    rp[: removed.size] = np.where(rnbr >= 0, rphi, 0.0)
    return Patch(disc=disc, n_fe=N, centre=c, n_particles=n_p, n_cells=len(cells), surface=disc.surface,
                 interp_nodes=jnp.asarray(interp_nodes, jnp.int32), interp_bary=jnp.asarray(interp_bary, dtype),
                 removed=jnp.asarray(rem_pad, jnp.int32), release_nbr=jnp.asarray(rn, jnp.int32),
                 release_phi=jnp.asarray(rp, dtype), refinement=ref)


def _surface_interpolation(sx, host, bary, reach, X, tets, removed_mask, grad_fe, parts, radii, h, ref, N, P_cap,
                           S_cap):
    """Host sparse rows ``(nodes (S_cap, 4+Kp), values (S_cap, 4+Kp), valid (S_cap,))`` of the
    coupled interpolation at the contact points: the kept FE nodes of the host cell with their
    barycentric weights (slots 0–3), then the particles of the point's MLS support (global node
    ``N + I``) with the corrected MLS ``φ_I`` (b = Σ_removed N_j p(x_j), as in the EFG group), so
    ``x_s = Σ_kept N_j x_j + Σ_I φ_I x_I`` reproduces linear fields exactly.  Padding: weight 0."""
    Kp = ref.support_capacity
    S = len(sx)
    nodes_out = np.zeros((S_cap, 4 + Kp), np.int64)
    vals = np.zeros((S_cap, 4 + Kp))
    valid = np.zeros(S_cap)
    if S == 0:
        return nodes_out, vals, valid
    nodes = tets[host]
    rem = removed_mask[nodes]
    nodes_out[:S, :4] = np.where(rem, 0, nodes)
    vals[:S, :4] = np.where(rem, 0.0, bary)
    valid[:S] = 1.0
    idx = np.flatnonzero(reach)
    if idx.size:
        y = sx[idx]
        nbr = neighbours(y, parts, radii, Kp)
        pj = np.concatenate([np.ones(nodes[idx].shape + (1,)), (X[nodes[idx]] - y[:, None, :]) / h], axis=-1)
        lam_rem = np.where(rem[idx], bary[idx], 0.0)
        b = np.einsum("qj,qja->qa", lam_rem, pj)
        db = np.einsum("qja,qjc->qac", pj, np.where(rem[idx][..., None], grad_fe[host[idx]], 0.0))
        phi, _, mineig = _padded_mls(y, parts, radii, nbr, h, ref.weight, P_cap, S_cap, b, db)
        if np.any(mineig < 1e-10):
            m = int(np.argmin(mineig))
            raise EFGError(f"MLS moment matrix at surface point {np.round(y[m], 6).tolist()} is singular: its "
                           "particles are (nearly) coplanar (increase d_max)")
        ok = nbr >= 0
        nodes_out[idx, 4:] = np.where(ok, N + np.maximum(nbr, 0), 0)
        vals[idx, 4:] = np.where(ok, phi, 0.0)
    return nodes_out, vals, valid


def inactive_patch(mesh, refinement: Refinement, *, density: float = 1.0, dtype=jnp.float32):
    """The same array shapes as a placed patch with no zone: plain FE, all particles frozen.

    ``refinement`` must have its capacities set (e.g. from a placed patch's ``refinement``).
    """
    ref = refinement
    if None in (ref.particle_capacity, ref.cell_capacity, ref.support_capacity):
        raise EFGError("inactive_patch needs a refinement with capacities (use patch.refinement)")
    X, tets = np.asarray(mesh.points, np.float64), np.asarray(mesh.tets)
    N, P_cap, Kp = len(X), ref.particle_capacity, ref.support_capacity
    Q_cap = ref.cell_capacity * len(_reference_rule(ref.subdivisions, ref.gauss)[1])
    grad_fe, vol = tet_gradients(X, tets)
    groups = [QuadratureGroup(tets, grad_fe, vol, name="tets"),
              QuadratureGroup(np.zeros((Q_cap, 4 + Kp), np.int64), np.zeros((Q_cap, 4 + Kp, 3)), np.zeros(Q_cap),
                              name="efg")]
    mass = np.ones(N + P_cap)
    mass[:N] = 0.0
    np.add.at(mass, tets, density * (vol / 4.0)[:, None] * np.ones((1, 4)))
    active = np.concatenate([np.ones(N), np.zeros(P_cap)])
    rest = np.concatenate([X, np.broadcast_to(X.mean(0), (P_cap, 3))])
    S_cap = ref.surface_capacity or 1
    surface = (np.zeros((S_cap, 4 + Kp), np.int64), np.zeros((S_cap, 4 + Kp)), np.zeros(S_cap))
    return discretize(groups, mass, dtype, active=active, rest=rest, surface=surface)


def activate(state, patch: Patch):
    """Start a patch: particles take the FE field interpolated at their rest positions; the FE
    nodes under the patch stop (zero velocity).  ``state`` has N + particle_capacity rows."""

    N = patch.n_fe
    x, v = state
    xp = jnp.einsum("pk,pkd->pd", patch.interp_bary, x[patch.interp_nodes])
    vp = jnp.einsum("pk,pkd->pd", patch.interp_bary, v[patch.interp_nodes])
    act = patch.disc.active
    x = jnp.concatenate([x[:N], jnp.where(act[N:] > 0, xp, patch.disc.rest[N:])])
    v = jnp.concatenate([v[:N], vp]) * act
    return State(x, v)


def release(state, patch: Patch):
    """End a patch: the FE nodes under it take the particles' field back (MLS at their rest
    positions); particle slots are reset to rest with zero velocity."""

    N = patch.n_fe
    x, v = state
    ok = patch.removed >= 0
    idx = jnp.where(ok, patch.removed, N + patch.refinement.particle_capacity)  # out of range → dropped
    xr = jnp.einsum("rk,rkd->rd", patch.release_phi, x[N + patch.release_nbr])
    vr = jnp.einsum("rk,rkd->rd", patch.release_phi, v[N + patch.release_nbr])
    x = x.at[idx].set(xr, mode="drop")
    v = v.at[idx].set(vr, mode="drop")
    rest = patch.disc.rest
    return State(jnp.concatenate([x[:N], rest[N:]]), jnp.concatenate([v[:N], jnp.zeros_like(v[N:])]))
