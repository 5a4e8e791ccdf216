"""Structured tet meshes of the paper's test bodies: column, idealised left ventricle, hollow shell.

Every shape is a structured grid of hexahedra in parameter space (i, j, k), each split into six
tets by the Kuhn (Freudenthal) subdivision: the tets are the monotone paths from corner (0,0,0) to
(1,1,1), one per ordering of the three axes. The split is conforming across neighbouring hexes
(each shared quad is cut along the same diagonal). On a body of revolution the circumferential
axis k is periodic and the nodes of a pole row are merged into one node on the axis; the Kuhn
tets that then have a repeated vertex (those stepping in k before leaving the pole row) are
dropped, so a hex touching a pole becomes a prism of three tets. Before dropping, vertices are
ordered so that every tet has the orientation of the parameter map; a tet of the wrong sign
would mean the map folds, and raises.

All generators are deterministic (no randomness, fixed node and tet order) and return a
:class:`~heartfem.mesh.TetMesh` with the node and face sets documented per function.

``order=2`` gives quadratic (10-node) tets: the linear mesh's nodes keep their numbers and a mid
node is added on every edge (:meth:`TetMesh.to_quadratic`).  The LV walls
(:func:`truncated_ellipsoid_wall`, :func:`lv_ellipsoid`) are isoparametric: every mid node, interior
ones too, sits at the parameter map's image of its edge's mean (α, u, s), so the boundary mid nodes
lie on the true ellipsoids and the curved tets bend through the wall with them (none folds, however
coarse).  :func:`ellipsoid_shell` puts only the mid nodes of curved-boundary edges on the true
ellipsoid, at the mean ellipsoidal coordinates (polar angle t, azimuth s) of the edge's ends
(:func:`ellipsoid_projector`), interior edges straight.
"""

from __future__ import annotations

import itertools
from types import MappingProxyType

import numpy as np

from .mesh import MeshError, TetMesh
from .resources import BYTES_PER_TET, check_memory

__all__ = [
    "column",
    "lv_ellipsoid",
    "truncated_ellipsoid_wall",
    "base_graded_levels",
    "ellipsoid_shell",
    "ellipsoid_shell_volume",
    "truncated_ellipsoid_volume",
    "LV_ENDO",
    "LV_EPI",
    "LV_BASE_Z",
    "LV_WALL_VOLUME",
    "LV_CAVITY_VOLUME",
    "LV_35K",
    "ellipsoid_projector",
]

LV_ENDO = (7.0, 17.0)
"""Endocardial ellipsoid (r_s, r_l) [mm] of the Land et al. 2015 benchmark LV (MODEL.md §8)."""
LV_EPI = (10.0, 20.0)
"""Epicardial ellipsoid (r_s, r_l) [mm]."""
LV_BASE_Z = 5.0
"""Base plane z [mm]; the apex points to negative z."""
LV_WALL_VOLUME = 3234.73
"""Benchmark wall volume [mm³] (the exact value is ``truncated_ellipsoid_volume`` difference)."""
LV_CAVITY_VOLUME = 2492.13
"""Benchmark cavity volume [mm³] enclosed by the endocardium and the base plane."""
LV_35K = MappingProxyType({"n_circ": 48, "n_long": 31, "n_trans": 4})
"""``lv_ellipsoid(**LV_35K)``: 35,136 tets (7445 nodes), typical edges 0.75–1.5 mm, for
convergence runs; the shortest edges (0.10 mm) are on the first ring around the apex."""


# --------------------------------------------------------------------------------------------
# structured Kuhn grids
# --------------------------------------------------------------------------------------------


def _kuhn_paths() -> tuple[np.ndarray, np.ndarray]:
    """(6, 4, 3) corner offsets of the six Kuhn tets of the unit cube, (6,) permutation signs."""
    paths, signs = [], []
    for perm in itertools.permutations(range(3)):
        corner = np.zeros(3, dtype=np.int64)
        path = [corner.copy()]
        for axis in perm:
            corner[axis] = 1
            path.append(corner.copy())
        paths.append(path)
        # sign of the permutation = sign of det[e_p0, e_p1, e_p2], the tet's volume sign
        signs.append(round(np.linalg.det(np.eye(3)[list(perm)])))
    return np.array(paths), np.array(signs)


def _grid_tets(node_id: np.ndarray, periodic: bool) -> np.ndarray:
    """Kuhn tets of a structured grid of hexes, positively oriented in parameter space.

    Args:
        node_id: (n0+1, n1+1, n2+1) node index of each grid vertex (i, j, k), or
            (n0+1, n1+1, n2) when ``periodic`` (k wraps around). Merged vertices share an index.
        periodic: whether the last axis is periodic.

    Returns:
        (T, 4) tets, six per hex in C order of the hexes minus those with a repeated vertex, each
        ordered so that its parameter-space volume is positive.
    """
    n0, n1 = node_id.shape[0] - 1, node_id.shape[1] - 1
    n2 = node_id.shape[2] if periodic else node_id.shape[2] - 1
    i, j, k = np.meshgrid(np.arange(n0), np.arange(n1), np.arange(n2), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    paths, signs = _kuhn_paths()
    tets = np.empty((len(i), 6, 4), dtype=np.int64)
    for t, (path, sign) in enumerate(zip(paths, signs)):
        order = [0, 1, 2, 3] if sign > 0 else [0, 2, 1, 3]  # odd path: swap two vertices
        for v, corner in enumerate(path[order]):
            kk = k + corner[2]
            if periodic:
                kk = kk % n2
            tets[:, t, v] = node_id[i + corner[0], j + corner[1], kk]
    tets = tets.reshape(-1, 4)
    s = np.sort(tets, axis=1)
    return tets[(s[:, 1:] != s[:, :-1]).all(axis=1)]


def _orient(points: np.ndarray, tets: np.ndarray, shape: str) -> np.ndarray:
    """Give all tets positive volume by one global swap; raise if the parameter map folds."""
    p = points[tets]
    vol = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
    if (vol < 0).all():
        return tets[:, [0, 2, 1, 3]]
    if not (vol > 0).all():
        bad = np.flatnonzero(vol <= 0 if vol.sum() > 0 else vol >= 0)
        raise MeshError(f"{shape}: the parameter map folds; tets {bad[:5].tolist()} are inverted")
    return tets


def _classify_faces(faces: np.ndarray, predicates: dict, shape: str) -> dict:
    """Split boundary faces (B, 3) into named sets: a face is in set k when all its nodes satisfy
    the (N,) bool predicate k. Raises unless every face lands in exactly one set."""
    member = {name: pred[faces].all(axis=1) for name, pred in predicates.items()}
    count = sum(m.astype(int) for m in member.values())
    if not (count == 1).all():
        f = int(np.argmax(count != 1))
        raise MeshError(f"{shape}: boundary face {f} (nodes {faces[f].tolist()}) belongs to "
                        f"{count[f]} of the sets {list(predicates)}")
    return {name: faces[m] for name, m in member.items()}


def _check_fits(shape: str, n_tets: int, options: str) -> None:
    """Refuse, before any array is allocated, a mesh this machine could not hold."""
    check_memory(float(n_tets) * BYTES_PER_TET, f"{shape}({options}): {n_tets:,} tets",
                 "choose smaller counts")


def ellipsoid_projector(semi_axes, polar_axis: int = 2, *, tol: float = 1e-9):
    """A ``project`` callable for :meth:`TetMesh.to_quadratic`: mid-edge nodes onto ellipsoids.

    ``semi_axes``: a sequence of (A, B, C) semi-axes of origin-centred, axis-aligned ellipsoids
    ``(x/A)² + (y/B)² + (z/C)² = 1``; ``polar_axis``: the axis through their poles (2 = z for the
    LV, 0 = x for :func:`ellipsoid_shell`).  An edge whose two ends lie on the same ellipsoid
    (``|(x/A)² + (y/B)² + (z/C)² − 1| ≤ tol``) gets its mid node at that ellipsoid's point
    ``q(t, s) · (A, B, C)`` with q on the unit sphere and (t, s) the mean polar angle and azimuth
    of the ends (the azimuth's mean taken the short way round; an end on the polar axis has no
    azimuth and takes the other end's).  Other edges keep the chord midpoint.
    """
    axes_list = [np.asarray(a, dtype=np.float64) for a in semi_axes]
    k = int(polar_axis)
    i, j = [a for a in range(3) if a != k]

    def angles(q):
        t = np.arccos(np.clip(q[:, k], -1.0, 1.0))
        return t, np.arctan2(q[:, j], q[:, i]), np.hypot(q[:, i], q[:, j]) < 1e-12

    def project(mid, a, b):
        out = np.array(mid, dtype=np.float64)
        for ax in axes_list:
            qa, qb = a / ax, b / ax
            on = (np.abs(np.sum(qa**2, axis=1) - 1.0) <= tol) & (np.abs(np.sum(qb**2, axis=1) - 1.0) <= tol)
            if not on.any():
                continue
            qa, qb = qa[on] / np.linalg.norm(qa[on], axis=1, keepdims=True), qb[on] / np.linalg.norm(qb[on], axis=1,
                                                                                                       keepdims=True)
            ta, sa, pa = angles(qa)
            tb, sb, pb = angles(qb)
            sa, sb = np.where(pa, sb, sa), np.where(pb, sa, sb)
            t = 0.5 * (ta + tb)
            s = sa + 0.5 * np.angle(np.exp(1j * (sb - sa)))
            q = np.zeros((len(t), 3))
            q[:, k], q[:, i], q[:, j] = np.cos(t), np.sin(t) * np.cos(s), np.sin(t) * np.sin(s)
            rows = np.flatnonzero(on)
            keep = pa & pb  # both on the axis: no surface direction, keep the chord
            out[rows[~keep]] = (q * ax)[~keep]
        return out

    return project


def _check_order(order) -> int:
    if order not in (1, 2):
        raise ValueError(f"order must be 1 (linear tets) or 2 (quadratic tets), got {order!r}")
    return int(order)


def _check_count(name: str, value, minimum: int) -> int:
    if int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------------------------
# column
# --------------------------------------------------------------------------------------------


def column(n: int = 1, size: tuple[float, float, float] = (1.0, 1.0, 4.0), *, order: int = 1) -> TetMesh:
    """The paper's Table 1 column: a box [0, sx] × [0, sy] × [0, sz] of Kuhn-split cubes.

    The cell size is h = min(size) / n and the box has round(size_i / h) cells along axis i, so
    the default 1 × 1 × 4 box has n × n × 4n cubes and 24 n³ tets (24 for n = 1, MODEL.md §5).

    Args:
        n: cells per unit of the shortest side (≥ 1).
        size: box extents (sx, sy, sz) [length]; the column axis is z.
        order: 1 (linear tets) or 2 (10-node tets, straight: mid nodes at the edge midpoints).

    Returns:
        A mesh with nodes numbered x fastest, then y, then z. Sets:
        node sets "bottom" (z = 0) and "top" (z = sz); face sets "bottom", "top", "sides" (the
        four lateral faces) and "surface" (every boundary face), each with the implied node set.
    """
    n = _check_count("n", n, 1)
    order = _check_order(order)
    size = np.asarray(size, dtype=np.float64)
    if size.shape != (3,) or not (size > 0).all():
        raise ValueError(f"size must be three positive extents, got {size.tolist()}")
    h = size.min() / n
    cells = np.maximum(1, np.round(size / h).astype(np.int64))
    nx, ny, nz = cells
    _check_fits("column", 6 * int(nx) * int(ny) * int(nz), f"n={n}")
    axes = [np.linspace(0.0, size[a], cells[a] + 1) for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    points = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    node_id = np.arange(len(points)).reshape(nz + 1, ny + 1, nx + 1).transpose(2, 1, 0)
    tets = _orient(points, _grid_tets(node_id, periodic=False), "column")
    iz = np.repeat(np.arange(nz + 1), (nx + 1) * (ny + 1))  # z layer of each node
    bottom, top = iz == 0, iz == nz
    bf = TetMesh(points, tets).boundary_faces()
    on_bottom, on_top = bottom[bf].all(axis=1), top[bf].all(axis=1)
    face_sets = {
        "bottom": bf[on_bottom],
        "top": bf[on_top],
        "sides": bf[~on_bottom & ~on_top],
        "surface": bf,
    }
    node_sets = {"bottom": np.flatnonzero(bottom), "top": np.flatnonzero(top)}
    mesh = TetMesh(points, tets, node_sets, face_sets)
    return mesh if order == 1 else mesh.to_quadratic()


# --------------------------------------------------------------------------------------------
# surfaces of revolution
# --------------------------------------------------------------------------------------------


def _meridian_arc_spacing(r_s: np.ndarray, r_l: np.ndarray, t0, t1, u: np.ndarray) -> np.ndarray:
    """Angles t(u) on meridians (r_s sin t, r_l cos t) equally spaced in arc length between t0, t1.

    Args:
        r_s, r_l: (L,) semi-axes of L meridian ellipses; t0, t1: (L,) end angles.
        u: (M,) fractions in [0, 1].

    Returns:
        (L, M) angles; u = 0 gives t0 and u = 1 gives t1 exactly.
    """
    tau = np.linspace(0.0, 1.0, 2049)
    out = np.empty((len(r_s), len(u)))
    for a in range(len(r_s)):
        t = t0[a] + (t1[a] - t0[a]) * tau
        speed = np.hypot(r_s[a] * np.cos(t), r_l[a] * np.sin(t))
        steps = 0.5 * (speed[1:] + speed[:-1]) * np.abs(np.diff(t))  # trapezoid rule
        arc = np.concatenate([[0.0], np.cumsum(steps)])
        out[a] = np.interp(u * arc[-1], arc, t)
        out[a, 0], out[a, -1] = t0[a], t1[a]
    return out


def truncated_ellipsoid_volume(r_s: float, r_l: float, z_cut: float) -> float:
    """Volume [length³] of {(x² + y²)/r_s² + z²/r_l² ≤ 1, z ≤ z_cut}, exact.

    ``π r_s² ∫_{−r_l}^{z_cut} (1 − z²/r_l²) dz``. The LV benchmark values are
    ``truncated_ellipsoid_volume(*LV_ENDO, LV_BASE_Z)`` (cavity, 2492.13 mm³) and the epicardial
    minus endocardial volume (wall, 3234.73 mm³).
    """
    zc = min(max(z_cut, -r_l), r_l)
    return float(np.pi * r_s**2 * ((zc + r_l) - (zc**3 + r_l**3) / (3.0 * r_l**2)))


def lv_ellipsoid(
    n_circ: int = 13,
    n_long: int = 9,
    n_trans: int = 2,
    *,
    level: int | None = None,
    order: int = 1,
) -> TetMesh:
    """Idealised left ventricle of the Land et al. 2015 benchmark (MODEL.md §8), in mm.

    :func:`truncated_ellipsoid_wall` with endocardium (r_s, r_l) = (7, 17), epicardium (10, 20)
    and base plane z = 5 (:data:`LV_ENDO`, :data:`LV_EPI`, :data:`LV_BASE_Z`), apex at negative z.

    Tet count: n_trans · n_circ · (6 (n_long − 1) + 3) (the apex hexes are 3-tet prisms); the
    default is 1326 tets, near the paper's 1352. ``LV_35K`` gives 35,136 tets.

    Args:
        n_circ, n_long, n_trans, order: as :func:`truncated_ellipsoid_wall`.
        level: refinement shortcut: multiplies all three counts by 2**level, so
            ``lv_ellipsoid(level=k)`` has (13, 9, 2) · 2^k cells (1326, 10,920, 88,608 tets for
            k = 0, 1, 2) and ``lv_ellipsoid(n_trans=1, level=k)`` refines a one-layer wall.

    Returns:
        :func:`truncated_ellipsoid_wall`'s mesh. ``cavity_volume(mesh, "ENDO")`` converges to
        2492.13 mm³ and the wall volume to 3234.73.
    """
    if level is not None:
        f = 2 ** _check_count("level", level, 0)
        n_circ, n_long, n_trans = (_check_count(k, v, m) * f for k, v, m in
                                   (("n_circ", n_circ, 3), ("n_long", n_long, 1), ("n_trans", n_trans, 1)))
    return truncated_ellipsoid_wall(LV_ENDO, LV_EPI, LV_BASE_Z, n_circ, n_long, n_trans, order=order,
                                    name="lv_ellipsoid")


def base_graded_levels(n_long: int, grading: float) -> np.ndarray:
    """(n_long + 1,) ring fractions u_k = 1 − expm1(g (1 − k/n)) / expm1(g) from the apex (0) to the
    base (1), geometrically finer toward the base: successive cells shrink by e^(−g/n), the last is
    e^(−g) times the first (g = 0: uniform).  A clamped base is where a pressurised wall's strain
    concentrates (a corner of the boundary conditions); refining there is what makes the wall's
    motion converge (docs/beat_convergence.md)."""
    n_long = _check_count("n_long", n_long, 1)
    g = float(grading)
    if not np.isfinite(g) or g < 0:
        raise ValueError(f"grading must be finite and >= 0, got {grading!r}")
    v = np.arange(n_long + 1) / n_long
    u = v if g == 0 else 1.0 - np.expm1(g * (1.0 - v)) / np.expm1(g)
    u[0], u[-1] = 0.0, 1.0
    return u


def truncated_ellipsoid_wall(
    endo,
    epi,
    base_z: float,
    n_circ: int,
    n_long: int,
    n_trans: int,
    *,
    order: int = 1,
    u_levels=None,
    name: str = "truncated_ellipsoid_wall",
) -> TetMesh:
    """A left-ventricle wall between two truncated prolate ellipsoids [mm], structured.

    The wall ``x = r_s sin t cos s, y = r_s sin t sin s, z = r_l cos t`` with the endocardium
    (r_s, r_l) = ``endo`` and the epicardium ``epi``, cut by the base plane z = ``base_z``
    (|base_z| < endo r_l), apex at negative z. Structured in (α, u, s): α ∈ [0, 1] transmural,
    (r_s, r_l)(α) linear between endo and epi; u ∈ [0, 1] from the apex (t = π) to the base
    (t_base(α) = arccos(base_z / r_l(α))); s = 2πk / n_circ. The u levels are equally spaced in
    arc length along each meridian (not in t), which makes the longitudinal edges uniform from
    apex to base: uniform t would shrink them near the apex by the ratio of the meridian speeds
    r_s/r_l there (for ``LV_35K`` the worst aspect ratio is 3.9 with arc-length spacing, 5.7 with
    uniform t). Endo and epi nodes lie on their ellipsoids to round-off, base nodes have z =
    base_z exactly, apex nodes lie on the z axis. The apex prisms meet at the axis edge with a
    dihedral angle of 360°/n_circ, which bounds the smallest dihedral angle (7.5° for ``LV_35K``).

    ``order=2`` places every mid-edge node — interior ones too — at the map's image of the mean
    (α, u, s) of the edge's ends (the azimuth's mean the short way round; an apex end takes the
    other end's azimuth): the quadratic tets are the isoparametric interpolation of the smooth
    wall map, so ENDO and EPI mid nodes lie on the true ellipsoids, BASE mid nodes on the plane,
    and the curved tets follow the wall's curvature through its thickness instead of folding where
    only their boundary edges bend (the wall volume converges at O(h⁴)).

    Args:
        endo, epi: (r_s, r_l) of the two ellipsoids, 0 < endo < epi componentwise.
        base_z: the base plane.
        n_circ: circumferential cells (≥ 3); n_long: apex to base (≥ 1); n_trans: transmural (≥ 1).
        order: 1 (4-node tets) or 2 (10-node tets, above).
        u_levels: (n_long + 1,) increasing fractions of the meridian arc from 0 (apex) to 1 (base)
            for the rings (default: uniform), e.g. finer toward a clamped base.

    Returns:
        A mesh whose nodes are numbered by α level, each level starting with its apex node then
        rings from apex to base (the mid nodes of ``order=2`` follow, in :meth:`TetMesh.edges`
        order). Sets: face sets and node sets "ENDO" (α = 0), "EPI" (α = 1), "BASE" (z = base_z);
        node set "APEX" (the n_trans + 1 apex nodes, on the z axis).

    Raises:
        ValueError: for counts below their minimum, an order other than 1 or 2, or radii that do
            not nest.
    """
    n_circ = _check_count("n_circ", n_circ, 3)
    n_long = _check_count("n_long", n_long, 1)
    n_trans = _check_count("n_trans", n_trans, 1)
    order = _check_order(order)
    (rs0, rl0), (rs1, rl1) = (tuple(map(float, endo)), tuple(map(float, epi)))
    if not (0 < rs0 < rs1 and 0 < rl0 < rl1 and abs(base_z) < rl0):
        raise ValueError(f"{name}: need 0 < endo < epi radii and |base_z| < endo r_l; got endo={endo}, "
                         f"epi={epi}, base_z={base_z}")
    _check_fits(name, n_trans * n_circ * (6 * (n_long - 1) + 3),
                f"n_circ={n_circ}, n_long={n_long}, n_trans={n_trans}")

    def wall(al, uu, ss):  # (M,) parameters → (M, 3) points of the wall map
        r_s, r_l = rs0 + (rs1 - rs0) * al, rl0 + (rl1 - rl0) * al
        t = np.empty_like(uu)
        for a in np.unique(al):  # the meridian's arc-length spacing of its own level
            on = al == a
            i = np.flatnonzero(on)
            ra, la = r_s[i[0]], r_l[i[0]]
            grid = np.concatenate([[0.0, 1.0], uu[on]])  # the spacing pins its first and last entries
            t[on] = _meridian_arc_spacing(np.array([ra]), np.array([la]), np.array([np.pi]),
                                          np.array([np.arccos(base_z / la)]), grid)[0, 2:]
        p = np.stack([r_s * np.sin(t) * np.cos(ss), r_s * np.sin(t) * np.sin(ss), r_l * np.cos(t)], axis=-1)
        p[uu == 1.0, 2] = base_z  # the base: exactly on the plane
        p[uu == 0.0, :2] = 0.0  # the apex: exactly on the axis
        return p

    alpha = np.linspace(0.0, 1.0, n_trans + 1)
    if u_levels is None:
        u = np.linspace(0.0, 1.0, n_long + 1)
    else:
        u = np.asarray(u_levels, np.float64)
        if u.shape != (n_long + 1,) or u[0] != 0.0 or u[-1] != 1.0 or not (np.diff(u) > 0).all():
            raise ValueError(f"{name}: u_levels must be {n_long + 1} increasing values from 0 to 1, got {u.tolist()}")
    s = 2.0 * np.pi * np.arange(n_circ) / n_circ
    per_level = 1 + n_long * n_circ
    node_id = np.empty((n_trans + 1, n_long + 1, n_circ), dtype=np.int64)
    par = np.empty(((n_trans + 1) * per_level, 3))  # (α, u, s) of every node
    for a in range(n_trans + 1):
        base = a * per_level
        node_id[a, 0, :] = base
        node_id[a, 1:, :] = base + 1 + np.arange(n_long * n_circ).reshape(n_long, n_circ)
        par[base] = (alpha[a], 0.0, 0.0)
        uu, ss = np.meshgrid(u[1:], s, indexing="ij")
        par[base + 1 : base + per_level] = np.column_stack([np.full(uu.size, alpha[a]), uu.ravel(), ss.ravel()])
    points = wall(par[:, 0], par[:, 1], par[:, 2])

    tets = _orient(points, _grid_tets(node_id, periodic=True), name)
    level_of = np.repeat(np.arange(n_trans + 1), per_level)
    ring_of = np.concatenate([[0], np.repeat(np.arange(1, n_long + 1), n_circ)])
    ring_of = np.tile(ring_of, n_trans + 1)
    bare = TetMesh(points, tets)
    face_sets = _classify_faces(
        bare.boundary_faces(),
        {"ENDO": level_of == 0, "EPI": level_of == n_trans, "BASE": ring_of == n_long},
        name,
    )
    node_sets = {"APEX": node_id[:, 0, 0].copy()}
    mesh = TetMesh(points, tets, node_sets, face_sets)
    if order == 1:
        return mesh
    edges = mesh.edges()
    pa, pb = par[edges[:, 0]], par[edges[:, 1]]
    sa = np.where(pa[:, 1] == 0.0, pb[:, 2], pa[:, 2])  # an apex end has no azimuth: the other end's
    sb = np.where(pb[:, 1] == 0.0, pa[:, 2], pb[:, 2])
    mid = wall(0.5 * (pa[:, 0] + pb[:, 0]), 0.5 * (pa[:, 1] + pb[:, 1]), sa + 0.5 * np.angle(np.exp(1j * (sb - sa))))
    return mesh.to_quadratic(mid_nodes=mid)


def ellipsoid_shell_volume(outer=(1.5, 1.0, 1.0), inner_ratio: float = 0.6) -> float:
    """Exact wall volume 4/3 π a b c (1 − inner_ratio³) of :func:`ellipsoid_shell` [length³]"""
    a, b, c = outer
    return float(4.0 / 3.0 * np.pi * a * b * c * (1.0 - inner_ratio**3))


def ellipsoid_shell(
    level: int = 0,
    outer: tuple[float, float, float] = (1.5, 1.0, 1.0),
    inner_ratio: float = 0.6,
    *,
    n_circ: int = 6,
    n_long: int = 3,
    n_trans: int = 1,
    order: int = 1,
) -> TetMesh:
    """Hollow shell between two concentric, similar ellipsoids (the paper's 74-tet model).

    Outer semi-axes (a, b, c) along (x, y, z); the inner ellipsoid is ``inner_ratio`` times
    smaller and its cavity is not meshed. Structured in (α, t, s): semi-axes scale by
    ρ(α) = inner_ratio + (1 − inner_ratio) α, and ``x = ρa cos t, y = ρb sin t cos s,
    z = ρc sin t sin s`` with the poles on the x axis (t = 0 and π, both collapsed to one node per
    α level), t equally spaced in arc length along each meridian (see :func:`lv_ellipsoid`),
    s = 2πk / n_circ.

    Tet count: n_trans · n_circ · (6 (n_long − 2) + 6); level 0 has 72 tets (paper: 74), each
    level doubles every count (72, 720, 6336, 52,992 tets for levels 0–3).

    Args:
        level: refinement level (≥ 0); counts are (n_circ, n_long, n_trans) · 2**level.
        outer: outer semi-axes (a, b, c) [length].
        inner_ratio: inner/outer scale in (0, 1).
        n_circ, n_long, n_trans: level-0 counts (circumferential ≥ 3, pole to pole ≥ 2,
            transmural ≥ 1).
        order: 1, or 2 for 10-node tets with the INNER and OUTER mid-edge nodes on the true
            ellipsoids (module docstring).

    Returns:
        A mesh with face and node sets "INNER" (α = 0) and "OUTER" (α = 1); volume converges at
        O(h²) to :func:`ellipsoid_shell_volume` (O(h⁴) with ``order=2``).
    """
    f = 2 ** _check_count("level", level, 0)
    order = _check_order(order)
    n_circ = _check_count("n_circ", n_circ, 3) * f
    n_long = _check_count("n_long", n_long, 2) * f
    n_trans = _check_count("n_trans", n_trans, 1) * f
    _check_fits("ellipsoid_shell", n_trans * n_circ * (6 * (n_long - 2) + 6),
                f"n_circ={n_circ}, n_long={n_long}, n_trans={n_trans}")
    axes = np.asarray(outer, dtype=np.float64)
    if axes.shape != (3,) or not (axes > 0).all():
        raise ValueError(f"outer must be three positive semi-axes, got {axes.tolist()}")
    if not 0.0 < inner_ratio < 1.0:
        raise ValueError(f"inner_ratio must lie in (0, 1), got {inner_ratio!r}")

    rho = inner_ratio + (1.0 - inner_ratio) * np.linspace(0.0, 1.0, n_trans + 1)
    n = len(rho)
    # meridian in the (x, y) plane: (b sin t, a cos t); the arc spacing uses that ellipse
    t = _meridian_arc_spacing(rho * axes[1], rho * axes[0], np.zeros(n), np.full(n, np.pi),
                              np.linspace(0.0, 1.0, n_long + 1))
    s = 2.0 * np.pi * np.arange(n_circ) / n_circ

    per_level = 2 + (n_long - 1) * n_circ
    node_id = np.empty((n, n_long + 1, n_circ), dtype=np.int64)
    points = np.empty((n * per_level, 3))
    for a in range(n):
        base = a * per_level
        node_id[a, 0, :] = base
        rings = np.arange((n_long - 1) * n_circ).reshape(n_long - 1, n_circ)
        node_id[a, 1:-1, :] = base + 1 + rings
        node_id[a, -1, :] = base + per_level - 1
        ra, rb, rc = rho[a] * axes
        tt, ss = t[a, 1:-1, None], s[None, :]
        ring = np.stack(
            np.broadcast_arrays(ra * np.cos(tt), rb * np.sin(tt) * np.cos(ss),
                                rc * np.sin(tt) * np.sin(ss)), axis=-1,
        ).reshape(-1, 3)
        points[base] = (ra, 0.0, 0.0)
        points[base + 1 : base + per_level - 1] = ring
        points[base + per_level - 1] = (-ra, 0.0, 0.0)

    tets = _orient(points, _grid_tets(node_id, periodic=True), "ellipsoid_shell")
    level_of = np.repeat(np.arange(n), per_level)
    bare = TetMesh(points, tets)
    face_sets = _classify_faces(
        bare.boundary_faces(),
        {"INNER": level_of == 0, "OUTER": level_of == n - 1},
        "ellipsoid_shell",
    )
    mesh = TetMesh(points, tets, {}, face_sets)
    if order == 1:
        return mesh
    return mesh.to_quadratic(ellipsoid_projector([inner_ratio * axes, axes], polar_axis=0))
from .surface_mesh import from_surfaces  # noqa: E402,F401  (advancing-front mesh of the LV wall)
