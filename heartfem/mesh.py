"""Linear tetrahedral meshes: validated rest geometry, named sets, quality measures, file I/O.

A :class:`TetMesh` is the host-side (numpy) description of a body at rest (MODEL.md §1):

- ``points`` (N, 3) float64 rest positions (same length unit as the file or shape, e.g. mm);
- ``tets`` (E, 4) int64 node indices, every tet with a positive signed volume
  ``det[m2 − m1, m3 − m1, m4 − m1] / 6 > 0``;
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
with either orientation, and refuses degenerate tets. Files go through :func:`read_mesh` and
:func:`write_mesh` (meshio; gmsh ``.msh`` v2/v4, ``.vtu``, ``.xdmf``).

File conventions for sets
-------------------------
- gmsh ``.msh`` (read): 2D physical groups of triangles become face sets named by their physical
  name (``physical_<tag>`` if unnamed) and, implicitly, node sets of the same name; 0D/1D physical
  groups (vertices, lines) become node sets; 3D physical groups are ignored (all tets form the
  body, several tetra blocks are concatenated in file order).
- ``.msh`` (write, gmsh 2.2 format): tets as one block in physical volume 1 (unnamed); one triangle
  block per face set, in a named 2D physical group; one vertex block per node set in a named 0D
  physical group, omitted when it is exactly the implied node set of a same-named face set. A node
  set whose name is also a face set name but whose nodes differ is written as ``<name>:nodes``
  (the suffix is stripped on reading).
- ``.vtu`` / ``.xdmf`` (read and write): node set ``NAME`` is point data ``set:NAME`` (uint8 mask);
  face sets live in one triangle block holding every face of any set, with cell data ``set:NAME``
  (uint8 mask; zeros on the tetra block).

Points used by no tet are removed by :func:`read_mesh` (indices of every set remapped);
:meth:`TetMesh.from_arrays` keeps points as given (see :meth:`TetMesh.unused_nodes`,
:meth:`TetMesh.compact`), but such points would get zero lumped mass.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

__all__ = [
    "MeshError",
    "TetMesh",
    "MeshQuality",
    "read_mesh",
    "write_mesh",
    "cavity_volume",
]

# Local faces of a positively oriented tet (v0, v1, v2, v3): face k is opposite vertex k and its
# right-hand-rule normal points away from vertex k, i.e. out of the tet.
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
# Pairs of local faces (k, l) meeting along a tet edge (all six pairs).
_FACE_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)

_MAX_LISTED = 5  # how many offending elements an error or warning names
_NODES_SUFFIX = ":nodes"  # .msh node-set name when it collides with a face-set name
_SET_PREFIX = "set:"  # .vtu/.xdmf point/cell data name prefix for sets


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
    p = points[tets[:, _TET_FACES]]  # (E, 4, 3 vertices, 3 coords)
    return np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0])


def _lookup_rows(table: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each row of ``query`` (Q, k) in ``table`` (T, k; rows unique), −1 when absent."""
    if len(query) == 0:
        return np.zeros(0, dtype=np.int64)
    both = np.concatenate([table, query])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    where = np.full(inv.max() + 1, -1, dtype=np.int64)
    where[inv[: len(table)]] = np.arange(len(table))
    return where[inv[len(table) :]]


def _fmt_list(values, limit: int = _MAX_LISTED) -> str:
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
        raise MeshError(f"points: non-finite coordinates at node(s) {_fmt_list(bad)}")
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
            f"(degenerate tets: {_fmt_list(rep)})"
        )


def _face_topology(tets: np.ndarray) -> dict:
    """Faces of all tets, which of them are on the boundary, and a check that none is shared by 3+.

    Returns a dict with ``boundary_faces`` (B, 3) outward triangles in (tet, local face) order,
    ``boundary_tets`` (B,) owning tet of each, ``boundary_keys`` (B, 3) sorted vertex triples,
    ``n_interior`` the number of faces shared by two tets.
    """
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    keys = np.sort(faces, axis=1)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    per_face = counts[inv]
    if (per_face > 2).any():
        f = np.flatnonzero(per_face > 2)[0]
        owners = np.flatnonzero(inv == inv[f]) // 4
        raise MeshError(
            f"face {keys[f].tolist()} is shared by {per_face[f]} tets ({_fmt_list(owners)}); "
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
        tets: (E, 4) int64 node indices; every tet has positive signed volume.
        node_sets: read-only mapping name → sorted unique (n,) int64 node indices.
        face_sets: read-only mapping name → (F, 3) int64 boundary triangles, normal pointing out
            of the body (right-hand rule), in the mesh's boundary-face order.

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
        tets = _as_index_array(self.tets, "tets", 4)
        if len(tets) == 0:
            raise MeshError("tets: the mesh has no tets")
        _check_range(tets, len(pts), "tets", "tet")
        _check_repeated_vertices(tets)
        vol = _signed_volumes(pts, tets)
        bad = np.flatnonzero(~(vol > 0))
        if len(bad):
            e = bad[0]
            raise MeshError(
                f"tet {e} (nodes {tets[e].tolist()}) has non-positive volume {vol[e]:.6g} "
                f"(tets with volume <= 0: {_fmt_list(bad)}); build the mesh with "
                "TetMesh.from_arrays(..., fix_orientation=True) to re-orient inverted tets"
            )
        set_ = object.__setattr__
        set_(self, "points", _readonly(pts))
        set_(self, "tets", _readonly(tets))
        self._cache["volumes"] = _readonly(vol)
        topo = _face_topology(tets)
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
            node_sets.setdefault(name, _readonly(np.unique(faces)))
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
            tets: (E, 4) node indices (any integer dtype, any vertex orientation).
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
        t = _as_index_array(tets, "tets", 4)
        if len(t) == 0:
            raise MeshError("tets: the mesh has no tets")
        _check_range(t, len(pts), "tets", "tet")
        _check_repeated_vertices(t)
        vol = _signed_volumes(pts, t)
        limit = min_volume_ratio * np.mean(np.abs(vol))
        degenerate = np.flatnonzero(np.abs(vol) <= limit)
        if len(degenerate):
            e = degenerate[0]
            raise MeshError(
                f"tet {e} (nodes {t[e].tolist()}) is degenerate: |volume| {abs(vol[e]):.6g} <= "
                f"{min_volume_ratio:g} x mean |volume| {np.mean(np.abs(vol)):.6g} "
                f"(degenerate tets: {_fmt_list(degenerate)})"
            )
        inverted = np.flatnonzero(vol < 0)
        if len(inverted):
            if not fix_orientation:
                e = inverted[0]
                raise MeshError(
                    f"tet {e} (nodes {t[e].tolist()}) is inverted: volume {vol[e]:.6g} < 0 "
                    f"(inverted tets: {_fmt_list(inverted)}); pass "
                    "fix_orientation=True to swap two vertices of each"
                )
            t = t.copy()
            t[inverted, 1], t[inverted, 2] = t[inverted, 2], t[inverted, 1].copy()
            warnings.warn(
                f"re-oriented {len(inverted)} of {len(t)} tets with negative volume "
                f"(tets {_fmt_list(inverted)})",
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
        idx = _lookup_rows(topo["boundary_keys"], np.sort(f, axis=1))
        missing = np.flatnonzero(idx < 0)
        if len(missing):
            k = missing[0]
            raise MeshError(
                f"{what}: face {k} (nodes {f[k].tolist()}) is not a boundary face of the mesh "
                f"(faces of the set not on the boundary: {_fmt_list(missing)})"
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
                    f"(inward faces: {_fmt_list(inward)}); use TetMesh.from_arrays or with_sets to "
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

    # ---------------------------------------------------------------- geometry and topology

    def volumes(self) -> np.ndarray:
        """(E,) rest volumes V_e > 0 [length³]."""
        return self._cache["volumes"]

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
        """(M, 2) unique edges, each as (i, j) with i < j, sorted lexicographically."""
        if "edges" not in self._cache:
            e = np.sort(self.tets[:, _TET_EDGES].reshape(-1, 2), axis=1)
            self._cache["edges"] = _readonly(np.unique(e, axis=0))
        return self._cache["edges"]

    def edge_lengths(self) -> np.ndarray:
        """(M,) rest lengths of :meth:`edges` [length]."""
        e = self.edges()
        return np.linalg.norm(self.points[e[:, 1]] - self.points[e[:, 0]], axis=1)

    def min_edge_length(self) -> float:
        """Smallest rest distance between a node and a neighbour, the ``l`` of MODEL.md eq 10."""
        return float(np.min(self.edge_lengths()))

    def node_valence(self) -> np.ndarray:
        """(N,) number of edge neighbours of each node (0 for a point used by no tet)."""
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
        """(E,) normalised radius ratio ρ = R / (3 r) ≥ 1 (1 for a regular tet).

        R is the circumradius, r = 3 V / Σ(face areas) the inradius. ρ grows without bound for
        slivers, needles, caps and wedges alike, so it flags every kind of bad tet.
        """
        p = self.points[self.tets]
        a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
        six_v = 6.0 * self.volumes()
        num = (
            np.sum(a * a, axis=1)[:, None] * np.cross(b, c)
            + np.sum(b * b, axis=1)[:, None] * np.cross(c, a)
            + np.sum(c * c, axis=1)[:, None] * np.cross(a, b)
        )
        circumradius = np.linalg.norm(num, axis=1) / (2.0 * six_v)
        area = 0.5 * np.linalg.norm(_face_normals(self.points, self.tets), axis=2).sum(axis=1)
        inradius = 3.0 * self.volumes() / area
        return circumradius / (3.0 * inradius)

    def dihedral_angles(self) -> np.ndarray:
        """(E, 6) interior dihedral angles at the six edges of each tet [degrees]."""
        n = _face_normals(self.points, self.tets)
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
            f"node_sets={sorted(self.node_sets)}, face_sets={sorted(self.face_sets)})"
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
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    rim = np.unique(uniq[counts == 1])
    c = x[rim].mean(axis=0) if len(rim) else x[np.unique(faces)].mean(axis=0)
    a, b, d = x[faces[:, 0]] - c, x[faces[:, 1]] - c, x[faces[:, 2]] - c
    return float(-np.sum(np.einsum("ij,ij->i", a, np.cross(b, d))) / 6.0)


# --------------------------------------------------------------------------------------------
# file I/O
# --------------------------------------------------------------------------------------------

_CELL_DIM = {"vertex": 0, "line": 1, "triangle": 2, "tetra": 3}
_HIGHER_ORDER_TETS = ("tetra10", "tetra20", "tetra35", "tetra56")


def _gmsh_names(field_data: Mapping) -> dict:
    """(tag, dim) → name from meshio's gmsh ``field_data`` {name: [tag, dim]}."""
    names = {}
    for name, value in field_data.items():
        v = np.asarray(value).ravel()
        if v.size == 2 and np.issubdtype(v.dtype, np.integer):
            names[(int(v[0]), int(v[1]))] = str(name)
    return names


def _add(store: dict, name: str, array: np.ndarray) -> None:
    store.setdefault(name, []).append(array)


def _sets_from_meshio(m) -> tuple[dict, dict]:
    """Node and face sets {name: array} from a meshio Mesh, by the module's conventions."""
    node_parts: dict = {}
    face_parts: dict = {}
    names = _gmsh_names(m.field_data)

    def node_name(name: str) -> str:
        return name[: -len(_NODES_SUFFIX)] if name.endswith(_NODES_SUFFIX) else name

    # gmsh physical groups. msh4 (meshio fills cell_sets per physical name, handling entities in
    # several groups) or msh2 (gmsh:physical per element; gmsh repeats an element per group).
    gmsh_sets = {k: v for k, v in m.cell_sets.items() if k in m.field_data}
    if gmsh_sets:
        for name, per_block in gmsh_sets.items():
            dim = int(np.asarray(m.field_data[name]).ravel()[1])
            for block, idx in zip(m.cells, per_block):
                if idx is None or len(idx) == 0 or _CELL_DIM.get(block.type) != dim:
                    continue
                data = np.asarray(block.data)[np.asarray(idx, dtype=np.int64)]
                if dim == 2:
                    _add(face_parts, name, data)
                elif dim in (0, 1):
                    _add(node_parts, node_name(name), data.ravel())
    elif "gmsh:physical" in m.cell_data and len(m.cell_data["gmsh:physical"]) == len(m.cells):
        for block, tags in zip(m.cells, m.cell_data["gmsh:physical"]):
            dim = _CELL_DIM.get(block.type)
            if dim is None or dim == 3:
                continue
            tags = np.asarray(tags).ravel()
            data = np.asarray(block.data)
            for tag in np.unique(tags):
                if tag == 0:  # gmsh: a zero tag means "no physical group"
                    continue
                name = names.get((int(tag), dim), f"physical_{int(tag)}")
                rows = data[tags == tag]
                if dim == 2:
                    _add(face_parts, name, rows)
                else:
                    _add(node_parts, node_name(name), rows.ravel())
    # physical names without elements still define (empty) sets
    for (_tag, dim), name in names.items():
        if dim == 2:
            face_parts.setdefault(name, [])
        elif dim in (0, 1):
            node_parts.setdefault(node_name(name), [])

    # heartfem's .vtu/.xdmf convention: "set:NAME" masks
    for key, mask in m.point_data.items():
        if key.startswith(_SET_PREFIX):
            _add(node_parts, key[len(_SET_PREFIX) :], np.flatnonzero(np.asarray(mask).ravel()))
    for key, per_block in m.cell_data.items():
        if not key.startswith(_SET_PREFIX):
            continue
        name = key[len(_SET_PREFIX) :]
        face_parts.setdefault(name, [])
        for block, mask in zip(m.cells, per_block):
            if block.type == "triangle":
                _add(face_parts, name, np.asarray(block.data)[np.asarray(mask).ravel() != 0])

    node_sets = {
        k: (np.concatenate(v).astype(np.int64) if v else np.zeros(0, np.int64))
        for k, v in node_parts.items()
    }
    face_sets = {
        k: (np.concatenate(v).astype(np.int64) if v else np.zeros((0, 3), np.int64))
        for k, v in face_parts.items()
    }
    return node_sets, face_sets


def read_mesh(path: str | os.PathLike) -> TetMesh:
    """Read a linear tet mesh and its sets with meshio (conventions in the module docstring).

    Reads gmsh ``.msh`` (v2 ASCII/binary, v4.1), ``.vtu``, ``.xdmf`` and any other format meshio
    reads that holds ``tetra`` cells. All tetra blocks are concatenated in file order; points used
    by no tet are removed (sets renumbered); inverted tets are re-oriented with a warning.

    Raises:
        MeshError: naming the file and the reason (missing, unreadable, no tetra cells, quadratic
            tets, a bad element or a face-set face that is not on the boundary).
    """
    import meshio

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"{path}: no such file")
    m = _meshio_read(path, meshio)
    types = [b.type for b in m.cells]
    higher = sorted(set(types) & set(_HIGHER_ORDER_TETS))
    if higher:
        raise MeshError(
            f"{path}: higher-order tets {higher} are not supported; export linear 'tetra' cells "
            "(gmsh: Mesh.ElementOrder 1)"
        )
    blocks = [np.asarray(b.data) for b in m.cells if b.type == "tetra"]
    if not blocks:
        found = sorted(set(types)) or "none"
        raise MeshError(f"{path}: no tetra cells (cell types found: {found})")
    points = np.asarray(m.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"{path}: points must be 3-D, got shape {points.shape}")
    try:
        node_sets, face_sets = _sets_from_meshio(m)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mesh = TetMesh.from_arrays(points, np.concatenate(blocks), node_sets, face_sets)
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from None
    for w in caught:  # name the file in repair warnings
        warnings.warn(f"{path}: {w.message}", w.category, stacklevel=2)
    return mesh.compact()


def _meshio_read(path: str, meshio):
    """meshio.read with the format chosen from the extension and every failure as MeshError.

    The format's own reader (``meshio.gmsh.read``, ``meshio.vtu.read``, ...) is called directly:
    ``meshio.read`` tries e.g. ANSYS before gmsh for .msh, prints each failure and calls
    ``sys.exit`` when none works.
    """
    ext = os.path.splitext(path)[1].lower()
    formats = ["gmsh"] if ext == ".msh" else meshio.extension_to_filetypes.get(ext)
    if not formats:
        raise MeshError(
            f"{path}: unsupported mesh format {ext or '(no extension)'!r}; use .msh, .vtu or "
            ".xdmf (or another extension meshio reads)"
        )
    reasons = []
    for fmt in formats:
        reader = getattr(getattr(meshio, fmt, None), "read", None)
        if reader is None:
            reasons.append(f"as {fmt}: no meshio reader")
            continue
        try:
            return reader(path)
        except Exception as exc:  # meshio raises ReadError, ValueError, KeyError, ... on bad files
            why = str(exc) or f"not a valid {fmt} file"
            reasons.append(f"as {fmt}: {type(exc).__name__}: {why}")
    raise MeshError(f"{path}: cannot read mesh ({'; '.join(reasons)})")


def write_mesh(path: str | os.PathLike, mesh: TetMesh, *, binary: bool | None = None) -> None:
    """Write ``mesh`` with its sets so that :func:`read_mesh` gives them back exactly.

    ``.msh`` is written in gmsh 2.2 format (ASCII by default, binary with ``binary=True``);
    ``.vtu`` (binary by default, ASCII with ``binary=False``) and ``.xdmf`` (with an ``.h5`` data
    file beside it) use ``set:NAME`` masks. Conventions in the module docstring.

    Raises:
        MeshError: for an extension other than .msh, .vtu, .xdmf, or a failed write.
    """
    import meshio

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".msh":
        m = _to_meshio_gmsh(mesh, meshio)
        kwargs = {"file_format": "gmsh22", "binary": bool(binary)}
    elif ext == ".vtu":
        m = _to_meshio_masks(mesh, meshio)
        kwargs = {"file_format": "vtu", "binary": True if binary is None else bool(binary)}
    elif ext == ".xdmf":
        m = _to_meshio_masks(mesh, meshio)
        kwargs = {"file_format": "xdmf"}
    else:
        raise MeshError(f"{path}: cannot write format {ext!r}; use .msh, .vtu or .xdmf")
    try:
        meshio.write(path, m, **kwargs)
    except Exception as exc:
        raise MeshError(f"{path}: cannot write mesh: {type(exc).__name__}: {exc}") from exc


def _to_meshio_gmsh(mesh: TetMesh, meshio):
    cells = [("tetra", mesh.tets)]
    physical = [np.ones(mesh.n_tets, dtype=np.int32)]
    field_data = {}
    tag = 0
    for name, faces in mesh.face_sets.items():
        tag += 1
        field_data[name] = np.array([tag, 2])
        if len(faces):
            cells.append(("triangle", faces))
            physical.append(np.full(len(faces), tag, dtype=np.int32))
    tag = 0
    for name, nodes in mesh.node_sets.items():
        if name in mesh.face_sets:
            if np.array_equal(nodes, np.unique(mesh.face_sets[name])):
                continue  # implied by the face set on reading
            name = name + _NODES_SUFFIX
        tag += 1
        field_data[name] = np.array([tag, 0])
        if len(nodes):
            cells.append(("vertex", nodes[:, None]))
            physical.append(np.full(len(nodes), tag, dtype=np.int32))
    return meshio.Mesh(
        mesh.points,
        cells,
        cell_data={"gmsh:physical": physical, "gmsh:geometrical": [p.copy() for p in physical]},
        field_data=field_data,
    )


def _to_meshio_masks(mesh: TetMesh, meshio):
    n_b = len(mesh.boundary_faces())
    in_any = np.zeros(n_b, dtype=bool)
    idx = {}
    for name, faces in mesh.face_sets.items():
        idx[name] = mesh._boundary_index(name, faces, reorient=False)
        in_any[idx[name]] = True
    used = np.flatnonzero(in_any)
    position = np.full(n_b, -1, dtype=np.int64)
    position[used] = np.arange(len(used))
    cells = [("tetra", mesh.tets)]
    if len(used):
        cells.append(("triangle", mesh.boundary_faces()[used]))
    cell_data = {}
    for name in mesh.face_sets:
        masks = [np.zeros(mesh.n_tets, dtype=np.uint8)]
        if len(used):
            tri = np.zeros(len(used), dtype=np.uint8)
            tri[position[idx[name]]] = 1
            masks.append(tri)
        cell_data[_SET_PREFIX + name] = masks
    point_data = {}
    for name, nodes in mesh.node_sets.items():
        mask = np.zeros(mesh.n_nodes, dtype=np.uint8)
        mask[nodes] = 1
        point_data[_SET_PREFIX + name] = mask
    return meshio.Mesh(mesh.points, cells, point_data=point_data, cell_data=cell_data)
