"""Tetrahedral meshes (linear and quadratic): validated rest geometry, named sets, topology, quality.

A :class:`TetMesh` is the host-side (numpy) description of a body at rest (MODEL.md §1):

- ``points`` (N, 3) float64 rest positions (same length unit as the file or shape, e.g. mm);
- ``tets`` (E, 4) int64 node indices, every tet with a positive signed volume
  ``det[m2 − m1, m3 − m1, m4 − m1] / 6 > 0`` — or, for quadratic (10-node) tets, (E, 10) in
  meshio/VTK ``tetra10`` order: the 4 vertices, then the mid-edge nodes of the edges 01, 12, 02,
  03, 13, 23 (:mod:`heartfem.elements`); the vertex tet has positive volume, every edge's mid node
  is shared by all tets on that edge, and the (possibly curved) element map has ``det J > 0`` at
  its vertices, centroid and quadrature points.  :attr:`TetMesh.order` is 1 or 2;
  :meth:`TetMesh.to_quadratic` adds the mid-edge nodes to a linear mesh;
- ``node_sets`` name → sorted unique int64 node indices (boundary conditions, observations);
- ``face_sets`` name → (F, 3) int64 boundary triangles oriented so that the right-hand-rule
  normal ``(b − a) × (c − a)`` points out of the body (pressure loads, cavity volumes).

Invariants checked on every construction (``__post_init__``): shapes, dtypes (coerced), indices in
range, no repeated vertex, positive volumes, no face shared by more than two tets, node-set
indices in range, and every face-set face a boundary face with outward orientation. Face sets are
stored canonically (each face as the mesh's own outward boundary triangle, in boundary-face order,
without duplicates), so two meshes with the same sets compare equal array by array. Every face set
implies a node set of the same name (the nodes of its faces) unless one is given.

Use :meth:`TetMesh.from_arrays` for raw data: it also re-orients inverted tets and face sets given
with either orientation, and refuses degenerate tets. Files are read and written by
:mod:`heartfem.meshio_io` (``read_mesh`` / ``write_mesh`` through meshio: gmsh ``.msh`` v2/v4,
``.vtu``, ``.xdmf``; its docstring gives the file conventions for sets); ``read_mesh`` removes
points used by no tet, while :meth:`TetMesh.from_arrays` keeps points as given (see
:meth:`TetMesh.unused_nodes`, :meth:`TetMesh.compact`), but such points would get zero lumped mass.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from ._compat import moved_names
from .elements import P2_EDGES, TRI6_EDGES, p2_jacobians, tet_rule, tri6_shape, tri6_shape_grad, triangle_rule

__all__ = [
    "MeshError",
    "TetMesh",
    "MeshQuality",
    "cavity_volume",
    "cavity_volume_function",
]

# Local faces of a positively oriented tet (v0, v1, v2, v3): face k is opposite vertex k and its
# right-hand-rule normal points away from vertex k, i.e. out of the tet.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
# Pairs of local faces (k, l) meeting along a tet edge (all six pairs).
_FACE_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)

_MAX_LISTED = 5  # how many offending elements an error or warning names
# orientation repair of a tetra10: swapping vertices 1 and 2 swaps the mid-nodes of 01↔02, 13↔23
_P2_SWAP12 = np.array([0, 2, 1, 3, 6, 5, 4, 7, 9, 8], dtype=np.int64)


class MeshError(ValueError):
    """Bad mesh input; the message names the element, face, set or file that is wrong."""


# --------------------------------------------------------------------------------------------
# small geometric helpers (vectorised over elements)
# --------------------------------------------------------------------------------------------


def _signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) signed volumes ``det[p1 − p0, p2 − p0, p3 − p0] / 6`` of tets (E, 4) on points (N,3)."""
    p = points[tets]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0


def _face_normals(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E, 4, 3) outward normals, of length 2 × face area, of the 4 faces of each tet."""
    p = points[tets[:, TET_FACES]]  # (E, 4, 3 vertices, 3 coords)
    return np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0])


def lookup_rows(table: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each row of ``query`` (Q, k) in ``table`` (T, k; rows unique), −1 when absent."""
    if len(query) == 0:
        return np.zeros(0, dtype=np.int64)
    both = np.concatenate([table, query])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    where = np.full(inv.max() + 1, -1, dtype=np.int64)
    where[inv[: len(table)]] = np.arange(len(table))
    return where[inv[len(table) :]]


def format_list(values, limit: int = _MAX_LISTED) -> str:
    values = list(values)
    text = ", ".join(str(v) for v in values[:limit])
    return text + (f", … ({len(values)} in all)" if len(values) > limit else "")


# --------------------------------------------------------------------------------------------
# input coercion and checks shared by the constructor and from_arrays
# --------------------------------------------------------------------------------------------


def _as_points(points) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MeshError(f"points must have shape (N, 3), got {pts.shape}")
    if len(pts) < 4:
        raise MeshError(f"points: a tet mesh needs at least 4 points, got {len(pts)}")
    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if len(bad):
        raise MeshError(f"points: non-finite coordinates at node(s) {format_list(bad)}")
    return pts


def _as_index_array(values, what: str, ncols: int | None) -> np.ndarray:
    arr = np.asarray(values)
    if arr.size == 0:
        arr = arr.reshape((0,) if ncols is None else (0, ncols))
    if ncols is None and arr.ndim != 1:
        raise MeshError(f"{what} must be a 1-D array of node indices, got shape {arr.shape}")
    if ncols is not None and (arr.ndim != 2 or arr.shape[1] != ncols):
        raise MeshError(f"{what} must have shape (M, {ncols}), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(arr == np.round(arr))):
            raise MeshError(f"{what} must hold integer node indices, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _as_tets(values) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim == 2 and arr.shape[1] == 10:
        return _as_index_array(arr, "tets", 10)
    return _as_index_array(arr, "tets", 4)


def _p2_min_det(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) smallest det J of the P2 maps at the vertices, centroid and degree-2/3 rule points."""
    checks = np.concatenate([np.eye(4), np.full((1, 4), 0.25), tet_rule(2)[0], tet_rule(3)[0]])
    return np.linalg.det(p2_jacobians(points, tets, checks)).min(axis=1)


# Poisson ratio of the pseudo-elastic solid that carries the curved boundary into the interior:
# the smallest min/mean det J per tet was highest with 0.45 (of 0.3, 0.45 and a scalar Laplacian)
# on the coarse shells and LVs of docs/p2_meshing.md
_CURVE_NU = 0.45


def _mid_stiffness(points: np.ndarray, tets: np.ndarray, n_vertices: int):
    """Linear-elastic (E = 1, ν = :data:`_CURVE_NU`) stiffness of the straight-sided P2 mesh
    ``points`` (N, 3), ``tets`` (E, 10), restricted to the mid-edge nodes: (3M, 3M) CSR over the
    dofs ``3 (node − n_vertices) + component`` (the vertices are held, so their rows are not needed).
    Degree-2 rule: exact for the quadratic-gradient products of a straight P2 tet."""
    import scipy.sparse as sp

    from .elements import p2_shape_grad

    nu = _CURVE_NU
    lam, mu = nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), 0.5 / (1.0 + nu)
    bary, w = tet_rule(2)
    dN = p2_shape_grad(bary)[:, 4:, :]  # (q, 6, 3): the mid-node functions only
    J = p2_jacobians(points, tets, bary)  # (E, q, 3, 3), constant on a straight tet
    G = np.einsum("qkj,eqji->eqki", dN, np.linalg.inv(J))  # (E, q, 6, 3) ∇N [1/length]
    wq = np.abs(np.linalg.det(J)) * w / 6.0  # (E, q) volume weights
    E = len(tets)
    Gw = (G * wq[:, :, None, None]).reshape(E, len(w), 18)
    M = np.einsum("eqa,eqb->eab", Gw, G.reshape(E, len(w), 18)).reshape(E, 6, 3, 6, 3)  # Σ w G_ai G_bj
    lap = np.einsum("eakbk->eab", M)
    # K_(ai)(bj) = λ ∂_i N_a ∂_j N_b + μ ∂_j N_a ∂_i N_b + μ δ_ij ∇N_a·∇N_b
    Ke = lam * M + mu * M.transpose(0, 1, 4, 3, 2) + mu * lap[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]
    dof = (3 * (tets[:, 4:, None] - n_vertices) + np.arange(3)).reshape(E, 18)
    n = 3 * (len(points) - n_vertices)
    rows, cols = np.repeat(dof, 18, axis=1).ravel(), np.tile(dof, (1, 18)).ravel()
    return sp.csr_matrix((Ke.reshape(E, 324).ravel(), (rows, cols)), shape=(n, n))


def _pcg(A, b: np.ndarray, precond, rtol: float = 1e-10, maxiter: int | None = None) -> np.ndarray:
    """Preconditioned conjugate gradients for SPD ``A`` from x = 0, to ``|r| ≤ rtol |b|``.

    Inner products by einsum, not BLAS: on the shared, oversubscribed VM, BLAS ``dot``'s worker
    threads spun against the loop's own arithmetic (13 ms per 24k-long dot product)."""

    def dot(u, v):
        return float(np.einsum("i,i->", u, v))

    x = np.zeros_like(b)
    r = b.copy()
    tol2 = rtol**2 * dot(b, b)
    if tol2 == 0.0:
        return x
    z = precond(r)
    d = z.copy()
    rz = dot(r, z)
    for _ in range(maxiter or 10 * len(b)):
        Ad = A @ d
        alpha = rz / dot(d, Ad)
        x += alpha * d
        r -= alpha * Ad
        if dot(r, r) <= tol2:
            break
        z = precond(r)
        rz, rz_old = dot(r, z), rz
        d = z + (rz / rz_old) * d
    return x


def _interior_response(points: np.ndarray, tets: np.ndarray, n_vertices: int, fixed: np.ndarray):
    """``solve(D (F, 3)) → (M − F, 3)``: the displacements of the free mid nodes (every mid node
    not in ``fixed``, in increasing order) of the pseudo-elastic solid of :func:`_mid_stiffness`
    whose fixed mid nodes ``fixed`` (F,) (indices among the mid nodes) move by ``D`` and whose
    vertices stay; and the free mid-node indices.  Conjugate gradients preconditioned by the
    inverse 3×3 node blocks (a sparse LU of the 3D system fills badly: 254 s for 27k tets on the
    loaded 2-core VM, where this takes 7 s with the assembly)."""
    K = _mid_stiffness(points, tets, n_vertices)
    m = K.shape[0] // 3
    is_fixed = np.zeros(m, dtype=bool)
    is_fixed[fixed] = True
    free = np.flatnonzero(~is_fixed)
    if len(free) == 0:
        return (lambda D: np.zeros((0, 3))), free
    fd = (3 * free[:, None] + np.arange(3)).ravel()
    bd = (3 * np.asarray(fixed)[:, None] + np.arange(3)).ravel()
    Kff = K[fd][:, fd].tocsr()
    Kfb = K[fd][:, bd].tocsr()
    blocks = np.stack([np.stack([Kff[fd_i::3][:, fd_j::3].diagonal() for fd_j in range(3)], axis=-1)
                       for fd_i in range(3)], axis=1)  # (M − F, 3, 3) diagonal node blocks
    inv = np.linalg.inv(blocks)

    def precond(r):
        return np.einsum("nij,nj->ni", inv, r.reshape(-1, 3)).ravel()

    return (lambda D: _pcg(Kff, -(Kfb @ np.asarray(D).ravel()), precond).reshape(-1, 3)), free


def _check_quadratic(points: np.ndarray, tets: np.ndarray) -> dict:
    """Check a (E, 10) mesh's mid-edge nodes; return the edge → mid-node map and curved volumes.

    Every edge (vertex pair) must carry one mid node, the same in every tet on it; a mid node
    must not be a vertex of any tet nor sit on two edges; the element map must have det J > 0 at
    the vertices, the centroid and the degree-2 and degree-3 quadrature points.
    """
    local = np.sort(tets[:, P2_EDGES], axis=2).reshape(-1, 2)  # (6E, 2) vertex pairs
    mids = tets[:, 4:].reshape(-1)
    edges, eid = np.unique(local, axis=0, return_inverse=True)
    eid = eid.reshape(-1)
    edge_mid = np.full(len(edges), -1, dtype=np.int64)
    edge_mid[eid] = mids
    bad = np.flatnonzero(edge_mid[eid] != mids)
    if len(bad):
        e, k = divmod(int(bad[0]), 6)
        a, b = local[bad[0]]
        raise MeshError(
            f"tet {e}: the mid node {mids[bad[0]]} of edge ({a}, {b}) differs from the mid node "
            f"{edge_mid[eid[bad[0]]]} another tet gives that edge; neighbouring quadratic tets must "
            f"share mid-edge nodes (tets with such edges: {format_list(np.unique(bad // 6))})"
        )
    if len(np.unique(edge_mid)) != len(edge_mid):
        u, c = np.unique(edge_mid, return_counts=True)
        raise MeshError(f"quadratic tets: mid node {u[c > 1][0]} lies on more than one edge")
    clash = np.intersect1d(edge_mid, tets[:, :4])
    if len(clash):
        raise MeshError(f"quadratic tets: node {clash[0]} is a mid-edge node and a vertex")
    det = _p2_min_det(points, tets)
    bad = np.flatnonzero(~(det > 0))
    if len(bad):
        e = bad[0]
        raise MeshError(
            f"quadratic tet {e} (nodes {tets[e].tolist()}) folds: det J = {det[e]:.6g} <= 0 inside "
            f"it (curved tets that fold: {format_list(bad)}); move its mid-edge nodes closer to the chords"
        )
    bary, w = tet_rule(3)  # det J is cubic in λ: exact
    vol = np.linalg.det(p2_jacobians(points, tets, bary)) @ w / 6.0
    return {"edges": edges, "edge_mid": edge_mid, "volumes": vol}


def _check_range(idx: np.ndarray, n_nodes: int, what: str, item: str) -> None:
    """Raise naming the first row of ``idx`` (M, k) or (M,) with an index outside [0, n_nodes)."""
    bad = (idx < 0) | (idx >= n_nodes)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(idx), -1).any(axis=1))
        r = rows[0]
        raise MeshError(
            f"{what}: {item} {r} has node index out of range [0, {n_nodes}): "
            f"{idx[r].tolist()} ({len(rows)} bad {item}(s) in all)"
        )


def _check_repeated_vertices(tets: np.ndarray) -> None:
    s = np.sort(tets, axis=1)
    rep = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
    if len(rep):
        e = rep[0]
        raise MeshError(
            f"tet {e} is degenerate: repeated vertex in nodes {tets[e].tolist()}, volume 0 "
            f"(degenerate tets: {format_list(rep)})"
        )


def _face_topology(tets: np.ndarray) -> dict:
    """Faces of all tets, which of them are on the boundary, and a check that none is shared by 3+.

    Returns a dict with ``boundary_faces`` (B, 3) outward triangles in (tet, local face) order,
    ``boundary_tets`` (B,) owning tet of each, ``boundary_keys`` (B, 3) sorted vertex triples,
    ``n_interior`` the number of faces shared by two tets.
    """
    faces = tets[:, TET_FACES].reshape(-1, 3)
    keys = np.sort(faces, axis=1)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    per_face = counts[inv]
    if (per_face > 2).any():
        f = np.flatnonzero(per_face > 2)[0]
        owners = np.flatnonzero(inv == inv[f]) // 4
        raise MeshError(
            f"face {keys[f].tolist()} is shared by {per_face[f]} tets ({format_list(owners)}); "
            "a conforming mesh shares each interior face between exactly two tets"
        )
    b = np.flatnonzero(per_face == 1)
    return {
        "boundary_faces": faces[b],
        "boundary_tets": b // 4,
        "boundary_keys": keys[b],
        "n_interior": int(np.count_nonzero(counts == 2)),
    }


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------------------------
# the mesh
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MeshQuality:
    """Summary of a mesh's size and element quality (see :meth:`TetMesh.quality`).

    ``aspect_ratio`` is the normalised radius ratio R / (3 r) (1 for a regular tet, ≥ 1);
    angles are in degrees; lengths and volume in the mesh's length unit.
    """

    n_nodes: int
    n_tets: int
    volume: float
    min_aspect_ratio: float
    median_aspect_ratio: float
    max_aspect_ratio: float
    min_dihedral_angle: float
    max_dihedral_angle: float
    min_edge_length: float
    max_edge_length: float

    def __str__(self) -> str:
        return (
            f"{self.n_nodes} nodes, {self.n_tets} tets, volume {self.volume:.6g}; "
            f"aspect ratio R/3r min {self.min_aspect_ratio:.3f} median "
            f"{self.median_aspect_ratio:.3f} max {self.max_aspect_ratio:.3f}; dihedral angle "
            f"min {self.min_dihedral_angle:.2f}° max {self.max_dihedral_angle:.2f}°; edge length "
            f"min {self.min_edge_length:.4g} max {self.max_edge_length:.4g}"
        )


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A linear tetrahedral mesh at rest with named node and face sets (module docstring).

    Attributes:
        points: (N, 3) float64 rest positions [length unit of the source, e.g. mm].
        tets: (E, 4) int64 node indices; every tet has positive signed volume — or (E, 10) for
            quadratic tets (vertices, then mid-edge nodes of edges 01, 12, 02, 03, 13, 23).
        node_sets: read-only mapping name → sorted unique (n,) int64 node indices.
        face_sets: read-only mapping name → (F, 3) int64 boundary triangles, normal pointing out
            of the body (right-hand rule), in the mesh's boundary-face order.  For quadratic
            tets these are the vertex triangles; :meth:`face_set_quadratic` gives the 6-node
            faces, and a face set's implied node set holds its mid-edge nodes too.

    The constructor validates and coerces (arrays become read-only) but never repairs: use
    :meth:`from_arrays` to fix orientations. Meshes compare and hash by identity, so a mesh can
    be a static (hashable) argument; derived topology (boundary faces, edges) is cached.
    """

    points: np.ndarray
    tets: np.ndarray
    node_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    face_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # ---------------------------------------------------------------- construction

    def __post_init__(self) -> None:
        pts = _as_points(self.points)
        tets = _as_tets(self.tets)
        if len(tets) == 0:
            raise MeshError("tets: the mesh has no tets")
        _check_range(tets, len(pts), "tets", "tet")
        _check_repeated_vertices(tets)
        vol = _signed_volumes(pts, tets[:, :4])
        bad = np.flatnonzero(~(vol > 0))
        if len(bad):
            e = bad[0]
            raise MeshError(
                f"tet {e} (nodes {tets[e].tolist()}) has non-positive volume {vol[e]:.6g} "
                f"(tets with volume <= 0: {format_list(bad)}); build the mesh with "
                "TetMesh.from_arrays(..., fix_orientation=True) to re-orient inverted tets"
            )
        set_ = object.__setattr__
        set_(self, "points", _readonly(pts))
        set_(self, "tets", _readonly(tets))
        self._cache["vertex_volumes"] = _readonly(vol)
        if tets.shape[1] == 10:
            quad = _check_quadratic(pts, tets)
            self._cache["edges"] = _readonly(quad["edges"])
            self._cache["edge_mid"] = _readonly(quad["edge_mid"])
            self._cache["volumes"] = _readonly(quad["volumes"])
        else:
            self._cache["volumes"] = self._cache["vertex_volumes"]
        topo = _face_topology(tets[:, :4])
        self._cache["topology"] = topo

        face_sets = {}
        for name, faces in dict(self.face_sets or {}).items():
            idx = self._boundary_index(name, faces, reorient=False)
            face_sets[str(name)] = _readonly(topo["boundary_faces"][idx])
        node_sets = {}
        for name, nodes in dict(self.node_sets or {}).items():
            what = f"node set {name!r}"
            arr = _as_index_array(nodes, what, None)
            _check_range(arr, len(pts), what, "entry")
            node_sets[str(name)] = _readonly(np.unique(arr))
        for name, faces in face_sets.items():
            if name not in node_sets:
                node_sets[name] = _readonly(np.unique(self._quadratic_faces(faces)))
        set_(self, "face_sets", MappingProxyType(face_sets))
        set_(self, "node_sets", MappingProxyType(node_sets))

    @classmethod
    def from_arrays(
        cls,
        points,
        tets,
        node_sets: Mapping[str, object] | None = None,
        face_sets: Mapping[str, object] | None = None,
        *,
        fix_orientation: bool = True,
        min_volume_ratio: float = 1e-12,
    ) -> TetMesh:
        """Build a mesh from raw arrays, repairing orientation where that is safe.

        Args:
            points: (N, 3) rest positions.
            tets: (E, 4) node indices (any integer dtype, any vertex orientation), or (E, 10)
                quadratic tets in ``tetra10`` order (re-oriented with their mid-edge nodes).
            node_sets: name → node indices (any order, duplicates allowed).
            face_sets: name → (F, 3) boundary triangles in either orientation; re-oriented so the
                normal points out of the body (away from the 4th vertex of the owning tet).
            fix_orientation: swap two vertices of each negative-volume tet (with a warning naming
                the first few); if False, an inverted tet raises :class:`MeshError`.
            min_volume_ratio: a tet with |volume| ≤ min_volume_ratio × mean |volume| (or with a
                repeated vertex) is degenerate and always raises :class:`MeshError`.

        Raises:
            MeshError: naming the element (index, nodes, volume), the set and face, or the array.
        """
        pts = _as_points(points)
        t = _as_tets(tets)
        if len(t) == 0:
            raise MeshError("tets: the mesh has no tets")
        _check_range(t, len(pts), "tets", "tet")
        _check_repeated_vertices(t)
        vol = _signed_volumes(pts, t[:, :4])
        limit = min_volume_ratio * np.mean(np.abs(vol))
        degenerate = np.flatnonzero(np.abs(vol) <= limit)
        if len(degenerate):
            e = degenerate[0]
            raise MeshError(
                f"tet {e} (nodes {t[e].tolist()}) is degenerate: |volume| {abs(vol[e]):.6g} <= "
                f"{min_volume_ratio:g} x mean |volume| {np.mean(np.abs(vol)):.6g} "
                f"(degenerate tets: {format_list(degenerate)})"
            )
        inverted = np.flatnonzero(vol < 0)
        if len(inverted):
            if not fix_orientation:
                e = inverted[0]
                raise MeshError(
                    f"tet {e} (nodes {t[e].tolist()}) is inverted: volume {vol[e]:.6g} < 0 "
                    f"(inverted tets: {format_list(inverted)}); pass "
                    "fix_orientation=True to swap two vertices of each"
                )
            t = t.copy()
            if t.shape[1] == 10:
                t[inverted] = t[inverted][:, _P2_SWAP12]
            else:
                t[inverted, 1], t[inverted, 2] = t[inverted, 2], t[inverted, 1].copy()
            warnings.warn(
                f"re-oriented {len(inverted)} of {len(t)} tets with negative volume "
                f"(tets {format_list(inverted)})",
                stacklevel=2,
            )
        bare = cls(pts, t)
        return bare.with_sets(node_sets, face_sets)

    def with_sets(
        self,
        node_sets: Mapping[str, object] | None = None,
        face_sets: Mapping[str, object] | None = None,
    ) -> TetMesh:
        """A new mesh with the same geometry and extra (or replaced) sets.

        Face sets may be given in either orientation (re-oriented outward). A set whose name
        already exists is replaced; replacing a face set also replaces the node set of the same
        name by the new faces' nodes unless ``node_sets`` gives one.
        """
        node_sets = dict(node_sets or {})
        face_sets = dict(face_sets or {})
        new_nodes = dict(self.node_sets)
        new_faces = dict(self.face_sets)
        topo = self._topology()
        for name, faces in face_sets.items():
            idx = self._boundary_index(name, faces, reorient=True)
            new_faces[name] = topo["boundary_faces"][idx]
            if name not in node_sets:
                new_nodes.pop(name, None)
        new_nodes.update(node_sets)
        return type(self)(self.points, self.tets, new_nodes, new_faces)

    def _boundary_index(self, name, faces, *, reorient: bool) -> np.ndarray:
        """Sorted unique indices into :meth:`boundary_faces` of the faces of set ``name``."""
        what = f"face set {name!r}"
        f = _as_index_array(faces, what, 3)
        _check_range(f, len(self.points), what, "face")
        topo = self._topology()
        idx = lookup_rows(topo["boundary_keys"], np.sort(f, axis=1))
        missing = np.flatnonzero(idx < 0)
        if len(missing):
            k = missing[0]
            raise MeshError(
                f"{what}: face {k} (nodes {f[k].tolist()}) is not a boundary face of the mesh "
                f"(faces of the set not on the boundary: {format_list(missing)})"
            )
        if not reorient and len(f):
            b = topo["boundary_faces"][idx]
            # same orientation <=> f is a cyclic rotation of b
            pos = np.argmax(b == f[:, :1], axis=1)
            same = b[np.arange(len(f)), (pos + 1) % 3] == f[:, 1]
            inward = np.flatnonzero(~same)
            if len(inward):
                k = inward[0]
                raise MeshError(
                    f"{what}: face {k} (nodes {f[k].tolist()}) points into the body "
                    f"(inward faces: {format_list(inward)}); use TetMesh.from_arrays or with_sets to "
                    "re-orient face sets"
                )
        return np.unique(idx)

    def _topology(self) -> dict:
        return self._cache["topology"]

    def __reduce__(self):
        # mapping proxies do not pickle; rebuild (and re-validate) from plain dicts
        return (type(self), (self.points, self.tets, dict(self.node_sets), dict(self.face_sets)))

    # ---------------------------------------------------------------- sizes and sets

    @property
    def order(self) -> int:
        """Polynomial order of the elements: 1 (4-node tets) or 2 (10-node tets)."""
        return 1 if self.tets.shape[1] == 4 else 2

    @property
    def vertex_tets(self) -> np.ndarray:
        """(E, 4) the vertices of each tet (all of :attr:`tets` for a linear mesh)."""
        return self.tets[:, :4]

    def _quadratic_faces(self, faces: np.ndarray) -> np.ndarray:
        """(F, 6) faces a, b, c, mid(ab), mid(bc), mid(ca) of vertex triangles (F, 3); (F, 3) as
        given for a linear mesh."""
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if self.tets.shape[1] == 4:
            return faces
        pairs = np.sort(faces[:, TRI6_EDGES], axis=2).reshape(-1, 2)
        idx = lookup_rows(self._cache["edges"], pairs)
        return np.concatenate([faces, self._cache["edge_mid"][idx].reshape(-1, 3)], axis=1)

    def face_set_quadratic(self, name: str) -> np.ndarray:
        """(F, 6) outward ``triangle6`` faces of set ``name`` (vertices, then mid-nodes of ab, bc,
        ca); the (F, 3) triangles for a linear mesh."""
        return self._quadratic_faces(self.face_set(name))

    def boundary_faces_quadratic(self) -> np.ndarray:
        """(B, 6) :meth:`boundary_faces` with their mid-edge nodes ((B, 3) for a linear mesh)."""
        return self._quadratic_faces(self.boundary_faces())

    def face_set_nodes(self, name: str) -> np.ndarray:
        """Sorted nodes of the faces of set ``name``, mid-edge nodes included."""
        return np.unique(self.face_set_quadratic(name))

    def edge_nodes(self) -> np.ndarray:
        """(M,) the mid node of each row of :meth:`edges` (quadratic meshes only)."""
        if self.order != 2:
            raise MeshError("edge_nodes: a linear mesh has no mid-edge nodes (see to_quadratic)")
        return self._cache["edge_mid"]

    def vertex_nodes(self) -> np.ndarray:
        """Sorted indices of the nodes that are tet vertices (all used nodes of a linear mesh)."""
        return np.unique(self.vertex_tets)

    # ---------------------------------------------------------------- order conversion

    def to_quadratic(self, project=None, *, interior: str | None = "elastic", mid_nodes=None) -> TetMesh:
        """The same mesh with 10-node tets: a mid node on every edge, shared by its tets.

        New nodes are numbered after the existing ones, in the order of :meth:`edges`; mid nodes
        sit at the chord midpoints unless ``project`` moves those of boundary edges:
        ``project(mid (M, 3), a (M, 3), b (M, 3)) → (M, 3)`` gets, for every edge of a boundary
        face, the chord midpoint and the two end positions and returns the new positions (e.g. on
        the true curved surface the ends lie on; unchanged rows stay on the chord).

        ``interior="elastic"`` (default) carries the boundary's curving into the body, as curved-mesh
        generators do (Persson & Peraire 2009; Xie et al. 2013): the interior mid nodes move as a
        linear-elastic solid (ν = 0.45, on the straight-sided P2 mesh, every vertex held) whose
        boundary mid nodes are displaced from their chords to the projected positions — one sparse
        LU solve.  A projected surface edge then no longer folds the thin tets under it (on an
        8×4×1 LV and a 72-tet sphere shell no boundary mid node has to give up its surface; the
        smallest det J / mean det J per tet rises, docs/p2_meshing.md).  ``interior=None`` keeps
        the interior mid nodes on their chords.  Only where a curved tet would still fold (det J ≤ 0
        at a vertex, the centroid or a degree-2/3 rule point: a mesh too coarse for its surface's
        curvature), as a last resort, the projected mid nodes of the folding tets are moved back
        toward their chords in steps of 1/8 (the interior re-solved) until none folds, with a
        warning naming how many moved.  Without ``project`` (or when it moves nothing) every mid
        node is a chord midpoint.

        ``mid_nodes``: (M, 3) positions of every mid node, in :meth:`edges` order, instead (a map
        known everywhere, e.g. an isoparametric wall); ``project`` must then be None, nothing is
        moved back, and a fold is an error.

        Sets: face sets keep their triangles (their implied node sets gain the faces' mid nodes);
        any other node set gains the mid nodes of the edges with both ends in the set, except
        chords through the body (interior edges between two boundary nodes).

        Raises:
            MeshError: for a mesh that is already quadratic, a ``project`` result or ``mid_nodes``
                of the wrong shape or non-finite, both given, an unknown ``interior``, or curved
                tets that fold (det J ≤ 0).
        """
        if self.order == 2:
            raise MeshError("to_quadratic: the mesh is already quadratic")
        if interior not in ("elastic", None):
            raise MeshError(f"to_quadratic: interior must be 'elastic' or None, got {interior!r}")
        edges = self.edges()
        p = self.points
        mid = 0.5 * (p[edges[:, 0]] + p[edges[:, 1]])
        if mid_nodes is not None:
            given = np.asarray(mid_nodes, dtype=np.float64)
            if project is not None:
                raise MeshError("to_quadratic: give project or mid_nodes, not both")
            if given.shape != mid.shape or not np.isfinite(given).all():
                raise MeshError(f"to_quadratic: mid_nodes must be finite positions of shape {mid.shape}, got "
                                f"{given.shape}{'' if np.isfinite(given).all() else ' with non-finite entries'}")
            mid = given
        bf = self.boundary_faces()
        bedges = np.unique(np.sort(bf[:, TRI6_EDGES].reshape(-1, 2), axis=1), axis=0)
        bidx = lookup_rows(edges, bedges)
        if project is not None and len(bidx):
            new = np.asarray(project(mid[bidx].copy(), p[bedges[:, 0]], p[bedges[:, 1]]), dtype=np.float64)
            if new.shape != (len(bidx), 3) or not np.isfinite(new).all():
                raise MeshError(
                    f"to_quadratic: project must return finite positions of shape {(len(bidx), 3)}, got "
                    f"{new.shape}{'' if np.isfinite(new).all() else ' with non-finite entries'}"
                )
        n = self.n_nodes
        local = np.sort(self.tets[:, P2_EDGES], axis=2).reshape(-1, 2)
        eid = lookup_rows(edges, local).reshape(-1, 6)
        tets = np.concatenate([self.tets, n + eid], axis=1)
        if project is not None and len(bidx) and np.any(new != mid[bidx]):
            chord = mid.copy()
            disp = new - chord[bidx]
            solve = None
            if interior == "elastic":
                solve, free = _interior_response(np.concatenate([p, chord]), tets, n, bidx)
            beta = np.ones(len(bidx))
            where = np.full(len(edges), -1, dtype=np.int64)
            where[bidx[np.any(disp != 0.0, axis=1)]] = np.flatnonzero(np.any(disp != 0.0, axis=1))  # moved ones
            for _ in range(9):
                mid = chord.copy()
                mid[bidx] += beta[:, None] * disp
                if solve is not None:
                    mid[free] += solve(beta[:, None] * disp)
                bad = np.flatnonzero(~(_p2_min_det(np.concatenate([p, mid]), tets) > 0))
                if len(bad) == 0:
                    break
                rows = where[eid[bad].ravel()]
                beta[np.unique(rows[rows >= 0])] -= 0.125
                beta = np.maximum(beta, 0.0)
            moved = int(np.count_nonzero(beta < 1))
            if moved:
                warnings.warn(
                    f"to_quadratic: {moved} of {len(bidx)} projected mid-edge nodes were moved back toward "
                    "their chords so that no curved tet folds (the mesh is coarse for its surface's curvature)",
                    stacklevel=2,
                )
        on_boundary = np.zeros(n, dtype=bool)
        on_boundary[bf] = True
        is_bedge = np.zeros(len(edges), dtype=bool)
        is_bedge[bidx] = True
        node_sets = {}
        for name, nodes in self.node_sets.items():
            if name in self.face_sets and np.array_equal(nodes, np.unique(self.face_sets[name])):
                continue  # implied by the face set: re-implied with the mid nodes
            inside = np.zeros(n, dtype=bool)
            inside[nodes] = True
            both = inside[edges[:, 0]] & inside[edges[:, 1]]
            chord = ~is_bedge & on_boundary[edges[:, 0]] & on_boundary[edges[:, 1]]
            node_sets[name] = np.concatenate([nodes, n + np.flatnonzero(both & ~chord)])
        return type(self)(np.concatenate([p, mid]), tets, node_sets, dict(self.face_sets))

    def to_linear(self) -> TetMesh:
        """The vertex mesh of a quadratic mesh (mid-edge nodes dropped, nodes renumbered, sets
        restricted to the vertices); a linear mesh is returned as is."""
        if self.order == 1:
            return self
        keep = np.zeros(self.n_nodes, dtype=bool)
        keep[self.vertex_tets] = True
        new_index = np.cumsum(keep) - 1
        node_sets = {k: new_index[v[keep[v]]] for k, v in self.node_sets.items()}
        face_sets = {k: new_index[v] for k, v in self.face_sets.items()}
        return type(self)(self.points[keep], new_index[self.vertex_tets], node_sets, face_sets)

    @property
    def n_nodes(self) -> int:
        """N, the number of points."""
        return len(self.points)

    @property
    def n_tets(self) -> int:
        """E, the number of tets."""
        return len(self.tets)

    def node_set(self, name: str) -> np.ndarray:
        """(n,) sorted node indices of set ``name``; MeshError listing the names if missing."""
        try:
            return self.node_sets[name]
        except KeyError:
            raise MeshError(
                f"no node set {name!r}; available node sets: {sorted(self.node_sets) or 'none'}"
            ) from None

    def face_set(self, name: str) -> np.ndarray:
        """(F, 3) outward triangles of set ``name``; MeshError listing the names if missing."""
        try:
            return self.face_sets[name]
        except KeyError:
            raise MeshError(
                f"no face set {name!r}; available face sets: {sorted(self.face_sets) or 'none'}"
            ) from None

    def face_set_index(self, name: str) -> np.ndarray:
        """Sorted indices into :meth:`boundary_faces` of the faces of face set ``name``."""
        return self._boundary_index(name, self.face_set(name), reorient=False)

    # ---------------------------------------------------------------- geometry and topology

    def volumes(self) -> np.ndarray:
        """(E,) rest volumes V_e > 0 [length³]; of the curved elements (∫ det J, exact) when
        quadratic."""
        return self._cache["volumes"]

    def vertex_volumes(self) -> np.ndarray:
        """(E,) volumes of the straight tets on the vertices (= :meth:`volumes` when linear)."""
        return self._cache["vertex_volumes"]

    def total_volume(self) -> float:
        """Σ_e V_e [length³]."""
        return float(np.sum(self.volumes()))

    def boundary_faces(self) -> np.ndarray:
        """(B, 3) boundary triangles (faces of exactly one tet), normals pointing out of the body.

        Order: by owning tet, then local face (the face opposite vertex 0, 1, 2, 3).
        """
        return self._topology()["boundary_faces"]

    def boundary_face_tets(self) -> np.ndarray:
        """(B,) index of the tet owning each row of :meth:`boundary_faces`."""
        return self._topology()["boundary_tets"]

    def n_interior_faces(self) -> int:
        """Number of faces shared by two tets."""
        return self._topology()["n_interior"]

    def edges(self) -> np.ndarray:
        """(M, 2) unique edges, each as (i, j) with i < j, sorted lexicographically (the vertex
        pairs of the tets; a quadratic mesh's mid node of row m is ``edge_nodes()[m]``)."""
        if "edges" not in self._cache:
            e = np.sort(self.tets[:, _TET_EDGES].reshape(-1, 2), axis=1)
            self._cache["edges"] = _readonly(np.unique(e, axis=0))
        return self._cache["edges"]

    def edge_lengths(self) -> np.ndarray:
        """(M,) rest lengths of :meth:`edges` [length]."""
        e = self.edges()
        return np.linalg.norm(self.points[e[:, 1]] - self.points[e[:, 0]], axis=1)

    def min_edge_length(self) -> float:
        """Smallest rest length of an edge (vertex to vertex); for linear tets the smallest
        distance between a node and a neighbour, the ``l`` of MODEL.md eq 10 (see
        :meth:`min_node_spacing` for quadratic tets)."""
        return float(np.min(self.edge_lengths()))

    def min_node_spacing(self) -> float:
        """Smallest rest distance between two nodes of one element (the ``l`` of eq 10 for any
        order: :meth:`min_edge_length` for linear tets, about half of it for quadratic ones)."""
        if self.order == 1:
            return self.min_edge_length()
        i, j = np.triu_indices(10, 1)
        p = self.points[self.tets]
        return float(np.sqrt(np.min(np.sum((p[:, i] - p[:, j]) ** 2, axis=2))))

    def node_valence(self) -> np.ndarray:
        """(N,) number of edge neighbours of each node (0 for a point used by no tet; vertex
        edges only, so 0 for mid-edge nodes too)."""
        return np.bincount(self.edges().ravel(), minlength=self.n_nodes)

    def unused_nodes(self) -> np.ndarray:
        """Sorted indices of points that belong to no tet."""
        used = np.zeros(self.n_nodes, dtype=bool)
        used[self.tets.ravel()] = True
        return np.flatnonzero(~used)

    def compact(self) -> TetMesh:
        """The mesh without unused points; tets and sets renumbered (unused set entries dropped)."""
        unused = self.unused_nodes()
        if len(unused) == 0:
            return self
        keep = np.ones(self.n_nodes, dtype=bool)
        keep[unused] = False
        new_index = np.cumsum(keep) - 1
        node_sets = {k: new_index[v[keep[v]]] for k, v in self.node_sets.items()}
        face_sets = {k: new_index[v] for k, v in self.face_sets.items()}
        return type(self)(self.points[keep], new_index[self.tets], node_sets, face_sets)

    # ---------------------------------------------------------------- element quality

    def aspect_ratio(self) -> np.ndarray:
        """(E,) normalised radius ratio ρ = R / (3 r) ≥ 1 (1 for a regular tet); of the vertex
        tets for quadratic meshes.

        R is the circumradius, r = 3 V / Σ(face areas) the inradius. ρ grows without bound for
        slivers, needles, caps and wedges alike, so it flags every kind of bad tet.
        """
        p = self.points[self.vertex_tets]
        a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
        six_v = 6.0 * self.vertex_volumes()
        num = (
            np.sum(a * a, axis=1)[:, None] * np.cross(b, c)
            + np.sum(b * b, axis=1)[:, None] * np.cross(c, a)
            + np.sum(c * c, axis=1)[:, None] * np.cross(a, b)
        )
        circumradius = np.linalg.norm(num, axis=1) / (2.0 * six_v)
        area = 0.5 * np.linalg.norm(_face_normals(self.points, self.vertex_tets), axis=2).sum(axis=1)
        inradius = 3.0 * self.vertex_volumes() / area
        return circumradius / (3.0 * inradius)

    def dihedral_angles(self) -> np.ndarray:
        """(E, 6) interior dihedral angles at the six edges of each tet [degrees]."""
        n = _face_normals(self.points, self.vertex_tets)
        n /= np.linalg.norm(n, axis=2, keepdims=True)
        cos = -np.einsum("ekj,ekj->ek", n[:, _FACE_PAIRS[:, 0]], n[:, _FACE_PAIRS[:, 1]])
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    def min_dihedral_angle(self) -> np.ndarray:
        """(E,) smallest dihedral angle of each tet [degrees]; arccos(1/3) ≈ 70.53° if regular."""
        return self.dihedral_angles().min(axis=1)

    def quality(self) -> MeshQuality:
        """Size and quality summary (counts, volume, aspect ratios, dihedral angles, edges)."""
        rho = self.aspect_ratio()
        dih = self.dihedral_angles()
        lengths = self.edge_lengths()
        return MeshQuality(
            n_nodes=self.n_nodes,
            n_tets=self.n_tets,
            volume=self.total_volume(),
            min_aspect_ratio=float(rho.min()),
            median_aspect_ratio=float(np.median(rho)),
            max_aspect_ratio=float(rho.max()),
            min_dihedral_angle=float(dih.min()),
            max_dihedral_angle=float(dih.max()),
            min_edge_length=float(lengths.min()),
            max_edge_length=float(lengths.max()),
        )

    def __repr__(self) -> str:
        return (
            f"TetMesh(n_nodes={self.n_nodes}, n_tets={self.n_tets}, "
            + ("order=2, " if self.order == 2 else "")
            + f"node_sets={sorted(self.node_sets)}, face_sets={sorted(self.face_sets)})"
        )


# --------------------------------------------------------------------------------------------
# cavity volume
# --------------------------------------------------------------------------------------------


def cavity_volume(mesh: TetMesh, endo: str = "ENDO", points=None) -> float:
    """Volume of the cavity bounded by face set ``endo`` and a cap over its open boundary.

    The cap is the fan of triangles from the centroid ``c`` of the open-boundary nodes (edges used
    by one face of the set) to each open-boundary edge; for a planar loop such as the LV base
    ring this is the flat base cap. By the divergence theorem the enclosed volume is
    ``V = −Σ_f det(a − c, b − c, d − c) / 6`` over the set's triangles (a, b, d); the cap
    triangles contain ``c`` and contribute nothing. The minus sign is because the set's normals
    point out of the body, i.e. into the cavity. For a face set on the outer surface (e.g. "EPI")
    the result is minus the volume it encloses. With several open loops the fan from the common
    centroid closes them all (a flat cap only if they are coplanar). A closed set needs no cap.

    Args:
        mesh: the mesh holding face set ``endo``.
        endo: name of the cavity surface's face set.
        points: optional (N, 3) deformed positions; defaults to the rest positions.

    Returns:
        The cavity volume [length³] (positive for a cavity surface with the mesh's orientation).
    """
    faces = mesh.face_set(endo)
    x = mesh.points if points is None else np.asarray(points, dtype=np.float64)
    if x.shape != mesh.points.shape:
        raise MeshError(
            f"cavity_volume: points must have shape {mesh.points.shape}, got {x.shape}"
        )
    if len(faces) == 0:
        return 0.0
    return float(_enclosed_volume(np, x, *_cavity_parts(mesh, endo)))


def _cavity_parts(mesh: TetMesh, endo: str):
    """``(faces, rim, faces6)`` of :func:`cavity_volume`: the set's corner triangles, its open
    boundary's nodes (the cap's fan centre is their mean) and, on a quadratic mesh, its 6-node faces."""
    faces = np.asarray(mesh.face_set(endo))
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    rim = np.unique(uniq[counts == 1])
    if not len(rim):
        rim = np.unique(faces)
    return faces, rim, (np.asarray(mesh.face_set_quadratic(endo)) if mesh.order == 2 else None)


def _enclosed_volume(xp, x, faces, rim, faces6):
    """The divergence-theorem volume of :func:`cavity_volume` with the array module ``xp`` (numpy,
    or jax.numpy: then differentiable in ``x``)."""
    c = x[rim].mean(axis=0)
    if faces6 is not None:
        bary, w = triangle_rule(4)
        xf = x[faces6] - c[None, None, :]  # (F, 6, 3)
        pos = xp.einsum("qk,fki->fqi", tri6_shape(bary), xf)
        d = xp.einsum("qkp,fki->fqpi", tri6_shape_grad(bary), xf)  # (F, q, 2, 3)
        integrand = xp.einsum("fqi,fqi->fq", pos, xp.cross(d[:, :, 0], d[:, :, 1]))
        return -xp.sum(integrand @ w) / 6.0  # ½ (reference area) × ⅓
    a, b, d = (x[faces[:, k]] - c[None, :] for k in range(3))
    return -xp.sum(xp.einsum("ij,ij->i", a, xp.cross(b, d))) / 6.0


def cavity_volume_function(mesh: TetMesh, endo: str = "ENDO"):
    """``V(x)``: :func:`cavity_volume` as a JAX function of positions ``x (N, 3)`` (or ``(..., N, 3)``
    frames mapped with ``jax.vmap``) — differentiable, for pressure–volume loops and 0D couplings."""
    import jax.numpy as jnp

    faces, rim, faces6 = _cavity_parts(mesh, endo)
    if len(faces) == 0:
        raise MeshError(f"cavity_volume_function: the face set {endo!r} is empty")
    return lambda x: _enclosed_volume(jnp, x, faces, rim, faces6)


# read_mesh / write_mesh moved to heartfem.meshio_io (issue 16); the old path works one release.
__getattr__ = moved_names(__name__, {"read_mesh": "heartfem.meshio_io", "write_mesh": "heartfem.meshio_io"})
