"""Tetrahedralise the LV wall between an endocardial and an epicardial surface (MODEL.md §7).

:func:`from_surfaces` is the last step of the paper's SPECT pipeline: two triangulated surfaces
(open cups whose rims lie on the valve plane, e.g. from :mod:`identify.surfaces`) → a closed
boundary (ENDO, EPI and a base annulus zipped between the two rims) → gmsh's 3D **frontal**
(advancing-front) mesher ``Mesh.Algorithm3D = 4`` (gmsh options: 1 Delaunay, 3 initial mesh
only, 4 Frontal, 7 MMG3D, 10 HXT) → a :class:`~heartfem.mesh.TetMesh` with face sets ENDO, EPI,
BASE, ready for a pressure scene.

How
---
1. The closed boundary is checked to be watertight (every edge shared by exactly two triangles,
   consistently oriented, positive enclosed volume) before gmsh sees it.
2. gmsh (Python API, own session; initialised and finalised in ``try/finally``, terminal output
   off) gets it as one discrete surface, splits it into patches along sharp edges
   (``classifySurfaces``: the rims, where wall meets base at ~90°, are the only sharp edges of a
   smooth heart) and reparametrises the patches (``createGeometry``), so that the surfaces can be
   remeshed at any size.
3. A uniform size ``h`` (``Mesh.MeshSizeMin = Mesh.MeshSizeMax = h``) controls the element
   count: the first guess is the regular-tet edge for the enclosed volume and the target count,
   then ``h ← h (N_target / N)^{1/b}`` (b = −3 at first, then the slope of log N against log h
   from the last two tries) until the count is within 5 % of ``n_elements``; the closest mesh is
   accepted if it is within ``tolerance`` (15 % by default).
4. Optimisation: gmsh's tet optimiser and the Netgen optimiser (``Mesh.Optimize``,
   ``Mesh.OptimizeNetgen``); the mesh quality (:meth:`TetMesh.quality`) is reported. A mesh whose
   smallest dihedral angle is below ``min_dihedral`` gets extra Netgen/Relocate3D passes; if it
   is still below, :class:`~heartfem.mesh.MeshError` is raised naming the worst element.
5. Face sets: each remeshed boundary patch is labelled ENDO, EPI or BASE by the input surface its
   nodes lie on (majority of nearest input labels); TetMesh.from_arrays orients the faces outward.

If gmsh is already initialised by the caller, the mesher works in its own model of that session
and restores the options it changed instead of finalising.

gmsh's own output (its messages, and what its Netgen optimiser prints straight to the process's
stdout) is kept out of the terminal: it goes to the file ``log`` (appended) or nowhere, unless
``verbose=True``.  ``progress(try, h, n_tets)`` is called after each meshing try, and a target
count whose mesh would not fit in memory is refused before gmsh starts
(:class:`heartfem.resources.ResourceError`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time

import numpy as np

from .mesh import MeshError, MeshQuality, TetMesh
from .resources import BYTES_PER_TET, check_memory

__all__ = ["from_surfaces", "SurfaceMeshInfo", "closed_wall_surface", "smooth_projector"]


@dataclasses.dataclass(frozen=True)
class SurfaceMeshInfo:
    """What :func:`from_surfaces` did: ``n_target``, ``n_tets``, ``size`` (final h [length]),
    ``tries`` [(h, n_tets)], ``quality`` (:class:`MeshQuality`), ``seconds``, ``wall_volume``
    (enclosed by the input surfaces) and ``improved`` (extra optimisation passes were needed)."""

    n_target: int
    n_tets: int
    size: float
    tries: list
    quality: MeshQuality
    seconds: float
    wall_volume: float
    improved: bool


def _as_surface(surf, name: str):
    if hasattr(surf, "vertices") and hasattr(surf, "triangles"):
        v, t = surf.vertices, surf.triangles
    else:
        try:
            v, t = surf
        except (TypeError, ValueError):
            raise MeshError(f"{name}: expected (vertices, triangles) or an object with .vertices and "
                            ".triangles") from None
    v = np.asarray(v, dtype=np.float64)
    t = np.asarray(t, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
        raise MeshError(f"{name}: vertices must be (V, 3) and triangles (T, 3), got {v.shape} and {t.shape}")
    if len(t) == 0 or t.min() < 0 or t.max() >= len(v):
        raise MeshError(f"{name}: triangle indices must lie in [0, {len(v)})")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{name}: non-finite vertex coordinates")
    used, inv = np.unique(t, return_inverse=True)
    return v[used], inv.reshape(t.shape)


def _open_loop(tri: np.ndarray, name: str) -> np.ndarray:
    """The single open boundary loop of an oriented surface, in the orientation of its triangles."""
    e = tri[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    cnt = cnt[inv.reshape(-1)]
    if (cnt > 2).any():
        raise MeshError(f"{name}: an edge is shared by more than two triangles (non-manifold surface)")
    open_e = e[cnt == 1]
    if len(open_e) == 0:
        raise MeshError(f"{name}: the surface is closed; expected an open cup with a rim at the base")
    nxt = {}
    for a, b in open_e:
        if int(a) in nxt:
            raise MeshError(f"{name}: the rim is not a simple loop (vertex {int(a)} starts two rim edges)")
        nxt[int(a)] = int(b)
    start = int(open_e[0, 0])
    loop = [start]
    while True:
        n = nxt[loop[-1]]
        if n == start:
            break
        loop.append(n)
        if len(loop) > len(open_e):
            raise MeshError(f"{name}: the rim is not a simple loop")
    if len(loop) != len(open_e):
        raise MeshError(f"{name}: the surface has {len(open_e)} rim edges in more than one loop; expected one "
                        "rim (the base)")
    return np.asarray(loop)


def _signed_volume(v, t) -> float:
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _orient(v, t, sign: float) -> np.ndarray:
    """Flip ``t`` so that its fan-capped volume has the given sign (+1: normals out of it)."""
    loop = _open_loop(t, "surface")
    c = v[loop].mean(axis=0)
    vol = _signed_volume(v - c, t)
    return t if vol * sign > 0 else t[:, ::-1]


def _zip(va, la, vb, lb, normal):
    """Triangles joining loop ``la`` (indices into va) and loop ``lb`` (into vb, offset later).

    Both loops are first put in the same rotational sense about ``normal``; the strip advances
    along whichever loop gives the shorter new diagonal. Returns (T, 3) with B indices tagged by
    adding len(va).
    """
    def sense(v, loop):
        p = v[loop] - v[loop].mean(0)
        return np.sign(np.sum(np.cross(p, np.roll(p, -1, axis=0)) @ normal))

    if sense(va, la) != sense(vb, lb):
        lb = lb[::-1]
    # start B at the vertex nearest to A's first vertex
    j0 = int(np.argmin(np.linalg.norm(vb[lb] - va[la[0]], axis=1)))
    lb = np.roll(lb, -j0)
    na, nb = len(la), len(lb)
    off = len(va)
    i = j = 0
    tri = []
    while i < na or j < nb:
        a0, a1 = la[i % na], la[(i + 1) % na]
        b0, b1 = lb[j % nb], lb[(j + 1) % nb]
        adv_a = j >= nb or (i < na and np.linalg.norm(va[a1] - vb[b0]) <= np.linalg.norm(va[a0] - vb[b1]))
        if adv_a:
            tri.append((a0, a1, b0 + off))
            i += 1
        else:
            tri.append((a0, b1 + off, b0 + off))
            j += 1
    return np.asarray(tri, dtype=np.int64)


def closed_wall_surface(endo, epi):
    """The watertight boundary of the wall: ENDO + EPI + a zipped base annulus.

    Returns ``(vertices (V, 3), triangles (T, 3), labels (T,))`` with labels 0 ENDO, 1 EPI, 2 BASE,
    triangles oriented out of the wall, and the enclosed (wall) volume as a fourth item.

    Raises:
        MeshError: a surface without exactly one rim, rims that cannot be zipped, or a result that
            is not watertight.
    """
    ve, te = _as_surface(endo, "endo")
    vp, tp = _as_surface(epi, "epi")
    te = _orient(ve, te, -1.0)  # ENDO normals into the cavity = out of the wall
    tp = _orient(vp, tp, +1.0)
    le, lp = _open_loop(te, "endo"), _open_loop(tp, "epi")
    # the base normal: from the epi rim plane, pointing away from the apex (away from the cup)
    q = vp[lp] - vp[lp].mean(0)
    normal = np.linalg.svd(q, full_matrices=False)[2][2]
    if normal @ (vp.mean(0) - vp[lp].mean(0)) > 0:
        normal = -normal
    zipped = _zip(ve, le, vp, lp, normal)
    V = np.concatenate([ve, vp])
    T = np.concatenate([te, tp + len(ve), zipped])
    lab = np.concatenate([np.zeros(len(te), int), np.ones(len(tp), int), np.full(len(zipped), 2)])
    # orient the annulus consistently with its neighbours: every directed edge exactly once
    base = lab == 2
    e = T[~base][:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    directed = {(int(a), int(b)) for a, b in e}
    zb = T[base]
    votes = 0
    for a, b, c in zb:
        for x, y in ((a, b), (b, c), (c, a)):
            if (int(x), int(y)) in directed:
                votes -= 1
            elif (int(y), int(x)) in directed:
                votes += 1
    if votes < 0:
        T[base] = zb[:, ::-1]
    e = T[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    if not (cnt == 2).all():
        raise MeshError(f"the wall boundary is not watertight: {int((cnt != 2).sum())} edges are not shared by "
                        "exactly two triangles")
    _, dcnt = np.unique(e, axis=0, return_counts=True)
    if (dcnt != 1).any():
        raise MeshError("the wall boundary is not consistently oriented (the endo and epi surfaces overlap or "
                        "the base annulus folds)")
    vol = _signed_volume(V - V.mean(0), T)
    if not vol > 0:
        raise MeshError(f"the wall boundary encloses a non-positive volume ({vol:.6g}); is the endocardium inside "
                        "the epicardium?")
    return V, T, lab, vol


def _flush_std() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()


@contextlib.contextmanager
def _output_to(log):
    """The process's stdout and stderr (file descriptors 1 and 2, where gmsh's C++ code writes)
    sent to the file ``log`` (appended; ``None``: discarded) inside the block; yields a context
    manager that gives the terminal back for a moment (a progress line)."""
    _flush_std()
    target = os.open(os.fspath(log) if log is not None else os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND,
                     0o644)
    saved = []
    try:
        for fd in (1, 2):
            try:
                saved.append((fd, os.dup(fd)))
            except OSError:
                continue
            os.dup2(target, fd)

        @contextlib.contextmanager
        def terminal():
            _flush_std()
            for fd, copy in saved:
                os.dup2(copy, fd)
            try:
                yield
            finally:
                _flush_std()
                for fd, _ in saved:
                    os.dup2(target, fd)

        yield terminal
    finally:
        _flush_std()
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(target)


@contextlib.contextmanager
def _gmsh_session(verbose: bool = False):
    import gmsh

    own = not gmsh.isInitialized()
    changed = {}
    if own:
        gmsh.initialize(readConfigFiles=False, interruptible=False)
        callers_model = None
    else:
        callers_model = gmsh.model.getCurrent()
    name = f"heartfem_from_surfaces_{id(changed)}"
    try:
        def set_number(key, value):
            if key not in changed:
                changed[key] = gmsh.option.getNumber(key)
            gmsh.option.setNumber(key, value)

        set_number("General.Terminal", 1 if verbose else 0)
        gmsh.model.add(name)
        yield gmsh, set_number
    finally:
        if own:
            gmsh.finalize()
        else:
            with contextlib.suppress(Exception):
                gmsh.model.setCurrent(name)
                gmsh.model.remove()
            for key, value in changed.items():
                with contextlib.suppress(Exception):
                    gmsh.option.setNumber(key, value)
            if callers_model:
                with contextlib.suppress(Exception):
                    gmsh.model.setCurrent(callers_model)


def _mesh_once(gmsh, set_number, V, T, lab, h, angle_deg, optimize_passes):
    """Build the model from the closed boundary and mesh it at size h (a fresh gmsh model each
    time: regenerating a cleared mesh of reparametrised discrete surfaces can hang gmsh).
    Returns the TetMesh and the raw tet count."""
    name = f"heartfem_wall_{h:.6g}_{optimize_passes}"
    gmsh.model.add(name)
    try:
        s = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, s, np.arange(1, len(V) + 1), V.reshape(-1))
        gmsh.model.mesh.addElementsByType(s, 2, [], (T + 1).reshape(-1))
        gmsh.model.mesh.classifySurfaces(np.radians(angle_deg), True, True, np.pi)
        gmsh.model.mesh.createGeometry()
        surfaces = [tag for _, tag in gmsh.model.getEntities(2)]
        loop = gmsh.model.geo.addSurfaceLoop(surfaces)
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        set_number("Mesh.MeshSizeMin", h)
        set_number("Mesh.MeshSizeMax", h)
        gmsh.model.mesh.generate(3)
        for _ in range(optimize_passes):
            gmsh.model.mesh.optimize("Netgen")
            gmsh.model.mesh.optimize("Relocate3D")
        types, _, nodes = gmsh.model.mesh.getElements(3)
        tet_nodes = None
        for ty, nd in zip(types, nodes):
            if ty == 4:  # 4-node tetrahedron
                tet_nodes = np.asarray(nd, dtype=np.int64).reshape(-1, 4)
        if tet_nodes is None or len(tet_nodes) == 0:
            raise MeshError("gmsh produced no tetrahedra (the 3D frontal mesher failed on this boundary)")
        return _collect(gmsh, tet_nodes, V, T, lab)
    finally:
        gmsh.model.setCurrent(name)
        gmsh.model.remove()


def _collect(gmsh, tet_nodes, V, T, lab):
    """TetMesh from the current gmsh mesh, faces labelled by the input surface they lie on."""
    from scipy.spatial import cKDTree

    ntags, coords, _ = gmsh.model.mesh.getNodes()
    coords = np.asarray(coords).reshape(-1, 3)
    index = np.full(int(np.max(ntags)) + 1, -1, dtype=np.int64)
    index[np.asarray(ntags, dtype=np.int64)] = np.arange(len(ntags))
    tets = index[tet_nodes]
    # label each input triangle's centroid; a remeshed face takes the label of the nearest input
    # triangles of its patch (majority over the patch)
    cen = V[T].mean(axis=1)
    tree = cKDTree(cen)
    faces = {"ENDO": [], "EPI": [], "BASE": []}
    names = ("ENDO", "EPI", "BASE")
    for dim, tag in gmsh.model.getEntities(2):
        types, _, nodes = gmsh.model.mesh.getElements(dim, tag)
        for ty, nd in zip(types, nodes):
            if ty != 2:
                continue
            tri = index[np.asarray(nd, dtype=np.int64).reshape(-1, 3)]
            fc = coords[tri].mean(axis=1)
            _, near = tree.query(fc, k=3)
            votes = np.bincount(lab[near].ravel(), minlength=3)
            faces[names[int(np.argmax(votes))]].append(tri)
    face_sets = {k: (np.concatenate(v) if v else np.zeros((0, 3), np.int64)) for k, v in faces.items()}
    for k, v in face_sets.items():
        if len(v) == 0:
            raise MeshError(f"from_surfaces: no boundary patch was recognised as {k}")
    mesh = TetMesh.from_arrays(coords, tets, {}, face_sets)
    return mesh.compact()


def from_surfaces(
    endo,
    epi,
    *,
    n_elements: int = 1352,
    tolerance: float = 0.15,
    max_tries: int = 8,
    angle: float = 40.0,
    optimize: bool = True,
    min_dihedral: float = 5.0,
    return_info: bool = False,
    progress=None,
    log=None,
    verbose: bool = False,
    order: int = 1,
    project="smooth",
):
    """Advancing-front tet mesh of the wall between ``endo`` and ``epi`` (module docstring).

    Args:
        endo, epi: the surfaces, each ``(vertices (V, 3), triangles (T, 3))`` or an object with
            ``.vertices`` and ``.triangles`` (e.g. :class:`identify.geometry.TriSurface`): open
            cups with one rim each, the rims on (about) the same base plane; any orientation.
        n_elements: target number of tets (the paper's heart: 1352).
        tolerance: accepted relative deviation of the count from the target.
        max_tries: size iterations (each aims within 5 % of the target); the closest mesh is
            returned when it is within ``tolerance``, otherwise MeshError.
        angle: feature angle [deg] for splitting the boundary into patches (rims are ~90°).
        optimize: gmsh's default and Netgen optimisers (``Mesh.Optimize``, ``Mesh.OptimizeNetgen``).
        min_dihedral: refuse a mesh whose smallest dihedral angle [deg] stays below this after
            extra optimisation passes.
        return_info: also return a :class:`SurfaceMeshInfo`.
        progress: called as ``progress(k, h, n_tets)`` after the k-th meshing try (1-based).
        log: file that receives gmsh's output (appended); default: discarded.
        verbose: gmsh's output on the terminal instead (``log`` unused).
        order: 1, or 2 for 10-node tets by :meth:`TetMesh.to_quadratic` of the linear mesh (not
            gmsh's ``setOrder(2)``: gmsh would put the mid nodes on its reparametrisation of the
            *input triangulation*, piecewise flat, and may move them to untangle; the generic
            conversion is the same code as the structured shapes', deterministic, and lets the
            caller give the true surface).
        project: with ``order=2``, where the boundary mid nodes go: ``"smooth"`` (default) on the
            smooth surface through the *input* ``endo`` and ``epi`` triangulations (their Phong
            surfaces; the rims' mid nodes on the input rims' Phong curves, in the base plane:
            :func:`smooth_projector` with ``surfaces``), None for the chords, or a ``project``
            callable of :meth:`TetMesh.to_quadratic` (e.g. :func:`heartfem.shapes.ellipsoid_projector`
            when the surfaces are known).  The interior mid nodes follow the curved boundary
            (``to_quadratic``'s elastic interior), so a mid node seldom has to leave its surface for
            a tet not to fold (none on a fine input at 400 tets; one rim node of ~350, by 1/8 of its
            move, on coarse 24×12 and 36×18 inputs: docs/p2_meshing.md).

    Returns:
        :class:`TetMesh` with face sets (and node sets) ENDO, EPI, BASE; with ``return_info``, the
        pair ``(mesh, info)``.

    Raises:
        MeshError: bad or non-watertight input, gmsh failure, a count that cannot be reached, or
            elements worse than ``min_dihedral``.
    """
    t0 = time.perf_counter()
    if order not in (1, 2):
        raise MeshError(f"from_surfaces: order must be 1 or 2, got {order!r}")
    if int(n_elements) < 10:
        raise MeshError(f"from_surfaces: n_elements must be ≥ 10, got {n_elements}")
    # gmsh's frontal mesher and optimisers hold several times the mesh: ~4× a built TetMesh
    check_memory(4.0 * BYTES_PER_TET * float(n_elements), f"from_surfaces: a mesh of {int(n_elements):,} tets",
                 "ask for fewer elements")
    quiet = contextlib.nullcontext(contextlib.nullcontext) if verbose else _output_to(log)
    try:
        with quiet as terminal:
            report = None
            if progress is not None:
                def report(*a):
                    with terminal():
                        progress(*a)
            out = _from_surfaces(endo, epi, t0, n_elements, tolerance, max_tries, angle, optimize, min_dihedral,
                                 return_info, report, verbose)
        if order == 1:
            return out
        mesh, info = out if return_info else (out, None)
        if isinstance(project, str) and project == "smooth":
            project = smooth_projector(mesh, surfaces={"ENDO": endo, "EPI": epi})
        mesh = mesh.to_quadratic(project)
        return (mesh, info) if return_info else mesh
    except MeshError as exc:
        if log is not None and not verbose:
            raise MeshError(f"{exc} (gmsh's output: {log})") from None
        raise


def _from_surfaces(endo, epi, t0, n_elements, tolerance, max_tries, angle, optimize, min_dihedral, return_info,
                   progress, verbose):
    V, T, lab, wall_volume = closed_wall_surface(endo, epi)
    # regular tet of edge h has volume h³/(6√2); a frontal mesh has ~1.3× that count per volume
    h = (6.0 * np.sqrt(2.0) * wall_volume * 1.3 / n_elements) ** (1.0 / 3.0)
    tries = []
    best = None
    improved = False
    with _gmsh_session(verbose) as (gmsh, set_number):
        set_number("Mesh.Algorithm", 6)  # 2D Frontal-Delaunay on the reparametrised patches
        set_number("Mesh.Algorithm3D", 4)  # 3D Frontal (advancing front)
        set_number("Mesh.MeshSizeFromCurvature", 0)
        set_number("Mesh.MeshSizeFromPoints", 0)
        set_number("Mesh.MeshSizeExtendFromBoundary", 0)
        set_number("Mesh.Optimize", 1 if optimize else 0)
        set_number("Mesh.OptimizeNetgen", 1 if optimize else 0)
        set_number("Mesh.ElementOrder", 1)

        def attempt(h, passes=0):
            try:
                return _mesh_once(gmsh, set_number, V, T, lab, h, angle, passes)
            except MeshError:
                raise
            except Exception as exc:  # gmsh raises plain Exception with its last error
                raise MeshError(f"from_surfaces: gmsh failed at size h = {h:.4g}: {exc}") from None

        # aim at 5 %, accept `tolerance`; the count scales like h^b with b ≈ −3 (fitted from
        # the last two tries once there are two: surface effects flatten it on coarse meshes)
        for _ in range(max_tries):
            mesh = attempt(h)
            n = mesh.n_tets
            tries.append((float(h), int(n)))
            if progress is not None:
                progress(len(tries), float(h), int(n))
            err = abs(n - n_elements) / n_elements
            if best is None or err < best[0]:
                best = (err, h, mesh)
            if err <= min(0.05, tolerance):
                break
            b = -3.0
            if len(tries) >= 2 and tries[-1][0] != tries[-2][0] and tries[-1][1] != tries[-2][1]:
                b = float(np.clip(np.log(tries[-1][1] / tries[-2][1]) / np.log(tries[-1][0] / tries[-2][0]),
                                  -4.0, -1.5))
            h *= (n_elements / n) ** (1.0 / b)
        err, h, mesh = best
        if err > tolerance:
            raise MeshError(f"from_surfaces: could not reach {n_elements} tets within {tolerance:.0%} "
                            f"(tries h → count: {tries})")
        q = mesh.quality()
        passes = 0
        while q.min_dihedral_angle < min_dihedral and passes < 3:
            passes += 1
            improved = True
            mesh = attempt(h, passes)
            q = mesh.quality()
    if q.min_dihedral_angle < min_dihedral:
        worst = int(np.argmin(mesh.min_dihedral_angle()))
        raise MeshError(f"from_surfaces: tet {worst} has a dihedral angle of {q.min_dihedral_angle:.2f}° "
                        f"(< min_dihedral = {min_dihedral}°) after {passes} extra optimisation passes")
    info = SurfaceMeshInfo(int(n_elements), mesh.n_tets, float(h), tries, q, time.perf_counter() - t0,
                           float(wall_volume), improved)
    return (mesh, info) if return_info else mesh


def _closest_on_triangles(q: np.ndarray, V: np.ndarray, T: np.ndarray, k: int = 16):
    """Closest points of ``q`` (M, 3) on the triangulation (V, T): the triangle index (M,) and the
    barycentric coordinates (M, 3) of the closest point (Ericson's region test on the ``k``
    triangles with the nearest centroids)."""
    from scipy.spatial import cKDTree

    k = min(k, len(T))
    _, cand = cKDTree(V[T].mean(axis=1)).query(q, k=k)
    cand = np.asarray(cand).reshape(len(q), k)
    best_d = np.full(len(q), np.inf)
    best_t = np.zeros(len(q), dtype=np.int64)
    best_u = np.zeros((len(q), 3))
    for j in range(k):
        t = T[cand[:, j]]
        a, b, c = V[t[:, 0]], V[t[:, 1]], V[t[:, 2]]
        u = _closest_bary(q, a, b, c)
        d = np.linalg.norm(q - (u[:, :1] * a + u[:, 1:2] * b + u[:, 2:] * c), axis=1)
        better = d < best_d
        best_d[better], best_t[better], best_u[better] = d[better], cand[better, j], u[better]
    return best_t, best_u


def _closest_bary(p, a, b, c):
    """(M, 3) barycentric coordinates of the points of triangles (a, b, c) closest to ``p``."""
    ab, ac = b - a, c - a
    d1, d2 = np.einsum("ij,ij->i", ab, p - a), np.einsum("ij,ij->i", ac, p - a)
    d3, d4 = np.einsum("ij,ij->i", ab, p - b), np.einsum("ij,ij->i", ac, p - b)
    d5, d6 = np.einsum("ij,ij->i", ab, p - c), np.einsum("ij,ij->i", ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v, w = vb / den, vc / den  # inside the face
        u = np.stack([1.0 - v - w, v, w], axis=1)
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    regions = [  # later regions override earlier ones; the vertex regions last
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), lambda: np.stack([1 - t_ab, t_ab, 0 * t_ab], 1)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), lambda: np.stack([1 - t_ac, 0 * t_ac, t_ac], 1)),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), lambda: np.stack([0 * t_bc, 1 - t_bc, t_bc], 1)),
        ((d1 <= 0) & (d2 <= 0), lambda: np.tile([1.0, 0.0, 0.0], (len(p), 1))),
        ((d3 >= 0) & (d4 <= d3), lambda: np.tile([0.0, 1.0, 0.0], (len(p), 1))),
        ((d6 >= 0) & (d5 <= d6), lambda: np.tile([0.0, 0.0, 1.0], (len(p), 1))),
    ]
    for mask, value in regions:
        if mask.any():
            u[mask] = value()[mask]
    return u


def _vertex_normals(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals of an oriented triangulation by Max's (1999) weights
    ``Σ (e1 × e2) / (|e1|² |e2|²)`` over each vertex's corners (exact for vertices on a sphere)."""
    n = np.zeros_like(V)
    area = np.zeros_like(V)
    for k in range(3):
        i, j, l = T[:, k], T[:, (k + 1) % 3], T[:, (k + 2) % 3]
        e1, e2 = V[j] - V[i], V[l] - V[i]
        c = np.cross(e1, e2)
        w = np.sum(e1**2, 1) * np.sum(e2**2, 1)
        np.add.at(n, i, c / np.where(w > 0, w, np.inf)[:, None])  # a degenerate corner adds nothing
        np.add.at(area, i, c)
    bad = ~(np.linalg.norm(n, axis=1) > 0)
    n[bad] = area[bad]  # area-weighted where Max's weights give nothing
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.finfo(float).tiny)


def _phong(q: np.ndarray, V: np.ndarray, T: np.ndarray, N: np.ndarray) -> np.ndarray:
    """The points of the Phong surface (Boubekeur & Alexa 2008, shape factor ½) of (V, T) with
    vertex normals N at the closest points of ``q`` (M, 3): with ``p = Σ uᵢ Vᵢ`` the closest point
    on the flat triangles, ``p − ½ Σ uᵢ ((p − Vᵢ)·Nᵢ) Nᵢ``.  The shape factor ½ makes it agree with
    a smooth surface to second order (the flat triangles' sagitta removed) when the normals are
    the surface's; it passes through the vertices."""
    t, u = _closest_on_triangles(q, V, T)
    tri = T[t]
    p = np.einsum("mk,mkd->md", u, V[tri])
    h = np.einsum("mkd,mkd->mk", p[:, None, :] - V[tri], N[tri])
    return p - 0.5 * np.einsum("mk,mk,mkd->md", u, h, N[tri])


def _phong_curve(q: np.ndarray, loop_pts: np.ndarray) -> np.ndarray:
    """The points of the Phong curve (shape factor ½) of the closed polyline ``loop_pts`` (L, 3),
    with central-difference tangents, at the closest points of ``q`` (M, 3)."""
    A, B = loop_pts, np.roll(loop_pts, -1, axis=0)
    tang = np.roll(loop_pts, -1, axis=0) - np.roll(loop_pts, 1, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    TA, TB = tang, np.roll(tang, -1, axis=0)
    ab = B - A
    s = np.clip(np.einsum("mld,ld->ml", q[:, None, :] - A[None], ab) / np.sum(ab**2, 1), 0.0, 1.0)  # (M, L)
    p = A[None] + s[..., None] * ab[None]
    j = np.argmin(np.linalg.norm(q[:, None, :] - p, axis=2), axis=1)
    r = np.arange(len(q))
    s, p = s[r, j], p[r, j]
    a, b, ta, tb = A[j], B[j], TA[j], TB[j]
    pa = a + np.einsum("md,md->m", p - a, ta)[:, None] * ta  # p projected on the tangent line at a
    pb = b + np.einsum("md,md->m", p - b, tb)[:, None] * tb
    return p + 0.5 * ((1.0 - s)[:, None] * (pa - p) + s[:, None] * (pb - p))


def smooth_projector(mesh: TetMesh, sets=("ENDO", "EPI"), surfaces=None):
    """A ``project`` callable for :meth:`TetMesh.to_quadratic` that curves the edges of the face
    sets ``sets`` onto a smooth surface.

    ``surfaces`` (a mapping set name → triangulated surface, as :func:`from_surfaces` takes them:
    the surfaces the mesh was built from) puts each mid node on the smooth surface *through the
    input*: the Phong surface (shape factor ½) of the input triangulation with its vertex normals
    (Max's weights), at the point closest to the edge's Hermite midpoint (below); the edges of a
    set's open rim go onto the Phong curve of the input's rim loop (for a planar rim, in its plane:
    the flat base stays flat).  On a finely triangulated true LV this puts the mid nodes within
    ~0.01 mm of the true surfaces, where the vertex-normal estimate below misses by 0.5 mm RMS at
    400 tets (docs/p2_meshing.md).  A set without a surface falls back to the estimate below.

    Without ``surfaces``: each vertex of a set gets the area-weighted normal ``n`` of the set's
    faces around it (the mesh's own, coarse faces); an edge (a, b) of a face of the set gets its mid
    node at the midpoint of the cubic Hermite curve whose tangents at a and b are orthogonal to
    ``n_a`` and ``n_b`` (the edge curve of Vlachos et al.'s curved PN triangles):
    ``(a + b)/2 − (w_ab n_a + w_ba n_b)/8`` with ``w_ab = (b − a)·n_a``.  On a sphere of radius R this
    is the chord midpoint moved out by ``L²/(8R)``, the arc's sagitta to leading order.  Edges on a
    set's open rim (the LV's base ring, where the wall meets the flat base) and edges of other sets
    stay straight.
    """
    pts = np.asarray(mesh.points, np.float64)
    where = {}
    for name in sets:
        faces = mesh.face_set(name)
        if len(faces) == 0:
            continue
        an = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
        normal = np.zeros_like(pts)
        for k in range(3):
            np.add.at(normal, faces[:, k], an)
        edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
        uniq, counts = np.unique(edges, axis=0, return_counts=True)
        rim = np.zeros(len(pts), bool)
        rim[uniq[counts == 1].ravel()] = True
        on_rim = rim[uniq[:, 0]] & rim[uniq[:, 1]]
        i, j = uniq[:, 0], uniq[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        a, b, na, nb = pts[i], pts[j], nrm[i], nrm[j]
        hermite = 0.5 * (a + b) - (np.einsum("md,md->m", b - a, na)[:, None] * na
                                   + np.einsum("md,md->m", a - b, nb)[:, None] * nb) / 8.0
        target = np.where(on_rim[:, None], 0.5 * (a + b), hermite)
        surf = None if surfaces is None else surfaces.get(name)
        if surf is not None:
            V, T = _as_surface(surf, name)
            inner = ~on_rim
            if inner.any():
                target[inner] = _phong(hermite[inner], V, T, _vertex_normals(V, T))
            if on_rim.any():
                target[on_rim] = _phong_curve(0.5 * (a + b)[on_rim], V[_open_loop(T, name)])
        for r in range(len(uniq)):
            if surf is None and on_rim[r]:
                continue
            where[(tuple(a[r]), tuple(b[r]))] = target[r]

    def project(mid, a, b):
        out = np.array(mid, dtype=np.float64)
        for r in range(len(out)):
            key = (tuple(a[r]), tuple(b[r]))
            hit = where.get(key)
            if hit is None:
                hit = where.get((key[1], key[0]))
            if hit is not None:
                out[r] = hit
        return out

    return project
