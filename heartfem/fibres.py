"""Fibre, sheet and sheet-normal fields of the left ventricle, one frame per quadrature point (MODEL.md §9).

A frame is a ``(3, 3)`` matrix whose rows are the unit fibre f₀, sheet s₀ and sheet-normal n₀
directions at rest; an anisotropic law (:class:`heartfem.laws.Guccione`,
:class:`heartfem.laws.HolzapfelOgden`) reads one per point from ``Discretization.frames``.

:func:`lv_fibres` is the usual rule-based field (e.g. Bayer et al. 2012 in its simplest form):

* a transmural coordinate ``t = d_endo / (d_endo + d_epi)`` ∈ [0, 1] at each point, from its
  distances to the ENDO and EPI surfaces (0 on the endocardium, 1 on the epicardium), and the
  transmural direction ``e_t`` from the nearest endocardial to the nearest epicardial point;
* the local basis ``e_c = normalize(e_z × e_t)`` (circumferential, right-handed about the long
  axis e_z, which points from the apex to the base) and ``e_l = e_t × e_c`` (longitudinal, the long
  axis projected on the wall's tangent plane, towards the base);
* the helix angle ``α(t) = α_endo + t (α_epi − α_endo)`` (default +60° → −60°) and
  ``f₀ = cos α e_c + sin α e_l``, ``s₀ = e_t``, ``n₀ = f₀ × s₀``.

Sign convention: a positive helix angle turns the fibre from circumferential towards the base
(+e_l), seen from outside the wall; at the apex, where e_z ∥ e_t, e_c falls back to any direction
normal to e_t.  :func:`check_frames` refuses frames that are not unit and orthogonal.

:func:`read_fibres` reads the fields from files instead (FEniCS-style XDMF/HDF5 or mesh point/cell
data, :func:`heartfem.xdmf_io.read_field`): a vector per node, per cell or per quadrature point,
each checked unit and the fibre and sheet orthogonal, then put on the quadrature points — nodal
values interpolated with the element's shape functions and re-orthonormalised (Gram–Schmidt,
keeping the file's handedness), cell values repeated at the cell's points, point values as given
(in the order of :func:`heartfem.discretize.quadrature_points`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["lv_fibres", "helix_angles", "check_frames", "frames_from_spec", "read_fibres"]


def _surface_samples(mesh, name: str) -> np.ndarray:
    """Points of face set ``name``: its nodes and its faces' centroids (for nearest distances)."""
    faces = np.asarray(mesh.face_set(name))
    pts = np.asarray(mesh.points, np.float64)
    return np.concatenate([pts[np.unique(faces)], pts[faces].mean(axis=1)])


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _basis(points, mesh, endo: str, epi: str, axis):
    """``(t, e_t, e_c, e_l)`` at ``points (Q, 3)`` (module docstring)."""
    se, sp = _surface_samples(mesh, endo), _surface_samples(mesh, epi)
    de, ie = cKDTree(se).query(points)
    dp, ip = cKDTree(sp).query(points)
    t = de / np.maximum(de + dp, 1e-300)
    e_t = _unit(sp[ip] - se[ie])
    ez = _unit(np.asarray(axis, np.float64))
    c = np.cross(ez, e_t)
    weak = np.linalg.norm(c, axis=-1) < 1e-8  # apex: the long axis is transmural there
    if np.any(weak):
        other = np.where(np.abs(e_t[weak, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        c[weak] = np.cross(other, e_t[weak])
    e_c = _unit(c)
    e_l = np.cross(e_t, e_c)
    return t, e_t, e_c, e_l


def lv_fibres(mesh, *, helix_endo: float = 60.0, helix_epi: float = -60.0, axis=(0.0, 0.0, 1.0),
              endo: str = "ENDO", epi: str = "EPI", points=None) -> np.ndarray:
    """Rule-based LV fibre frames ``(Q, 3, 3)`` (rows f₀, s₀, n₀; module docstring).

    ``points (Q, 3)``: where [length] (default: the tet centroids — the quadrature point of a linear
    tet); ``helix_endo``, ``helix_epi``: the helix angle on the ENDO and EPI surfaces [degrees];
    ``axis``: the long axis, apex → base; ``endo``, ``epi``: the face sets of the two surfaces.
    """
    for name in (endo, epi):
        if name not in mesh.face_sets:
            raise ValueError(f"lv_fibres: the mesh has no {name!r} face set (face sets: {sorted(mesh.face_sets)})")
    if points is None:
        points = np.asarray(mesh.points, np.float64)[np.asarray(mesh.tets)].mean(axis=1)
    t, e_t, e_c, e_l = _basis(np.asarray(points, np.float64), mesh, endo, epi, axis)
    alpha = np.deg2rad(helix_endo + t * (helix_epi - helix_endo))[:, None]
    f = np.cos(alpha) * e_c + np.sin(alpha) * e_l
    n = np.cross(f, e_t)
    return check_frames(np.stack([f, e_t, n], axis=1), "lv_fibres")


def helix_angles(frames: np.ndarray, mesh, *, axis=(0.0, 0.0, 1.0), endo: str = "ENDO", epi: str = "EPI",
                 points=None) -> tuple[np.ndarray, np.ndarray]:
    """``(t, α)``: the transmural coordinate and the helix angle [degrees] of each frame's fibre in
    the local basis of :func:`lv_fibres` — how a fibre field (rule-based or read) is inspected."""
    if points is None:
        points = np.asarray(mesh.points, np.float64)[np.asarray(mesh.tets)].mean(axis=1)
    t, _, e_c, e_l = _basis(np.asarray(points, np.float64), mesh, endo, epi, axis)
    f = np.asarray(frames)[:, 0]
    return t, np.rad2deg(np.arctan2(np.sum(f * e_l, -1), np.sum(f * e_c, -1)))


def check_frames(frames, where: str = "fibre frames", tol: float = 1e-6) -> np.ndarray:
    """``frames (Q, 3, 3)`` as float64 if every one is orthonormal (rows unit and orthogonal, to
    ``tol``); a ValueError naming the first bad point and what is wrong otherwise."""
    R = np.asarray(frames, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{where}: expected (Q, 3, 3) frames (rows f, s, n), got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        q = int(np.flatnonzero(~np.all(np.isfinite(R), axis=(1, 2)))[0])
        raise ValueError(f"{where}: frame {q} is not finite")
    G = R @ np.swapaxes(R, 1, 2)
    err = np.abs(G - np.eye(3)).max(axis=(1, 2))
    if np.any(err > tol):
        q = int(np.argmax(err))
        norms = np.linalg.norm(R[q], axis=1)
        raise ValueError(f"{where}: frame {q} is not orthonormal (row lengths {np.round(norms, 6).tolist()}, "
                         f"largest |RRᵀ − I| = {err[q]:.3g}); fibre, sheet and normal must be unit and orthogonal")
    return R


def frames_from_spec(mesh, spec, where: str = "fibres", points=None) -> np.ndarray:
    """``(Q, 3, 3)`` frames, one per quadrature point at ``points (Q, 3)`` (default: one per tet, at
    its centroid), from a scene's or an effect's ``fibres``: ``"lv"`` (the rule-based
    :func:`lv_fibres`), a mapping of its options, a mapping with a ``"fibre"`` key (the arguments
    of :func:`read_fibres`: fields read from files, on the default quadrature points), or an
    array of frames (checked)."""
    n = mesh.n_tets if points is None else len(points)
    if isinstance(spec, str):
        if spec != "lv":
            raise ValueError(f"{where}: unknown rule {spec!r}; give \"lv\", a mapping of lv_fibres options or "
                             f"a ({n}, 3, 3) array")
        return lv_fibres(mesh, points=points)
    if isinstance(spec, dict) and "fibre" in spec:  # fields read from files (read_fibres)
        known = ("fibre", "sheet", "normal", "center", "tol", "degree")
        unknown = [k for k in spec if k not in known]
        if unknown or "sheet" not in spec:
            raise ValueError(f"{where}: fibres read from files take fibre and sheet (and optionally "
                             f"{', '.join(known[2:])}); " + (f"unknown key {unknown[0]!r}" if unknown else "sheet is missing"))
        frames = read_fibres(mesh, **spec)
        if frames.shape[0] != n:
            raise ValueError(f"{where}: the fibres read give {frames.shape[0]} frames for {n} quadrature points")
        return frames
    if isinstance(spec, dict):
        return lv_fibres(mesh, **{"points": points, **spec})
    frames = check_frames(spec, where)
    if frames.shape[0] != n:
        raise ValueError(f"{where}: {frames.shape[0]} frames for {n} quadrature points; give one per point "
                         f"({'one per tet' if points is None else 'heartfem.discretize.quadrature_points'})")
    return frames



# --------------------------------------------------------------------------------------------
# fields read from files
# --------------------------------------------------------------------------------------------


def _field(spec, label: str, mesh=None):
    """``(values (n, 3), center or None, where)`` of one field: a file spec or an array."""
    if isinstance(spec, (str, bytes)) or hasattr(spec, "__fspath__"):
        from .xdmf_io import read_field

        values, center = read_field(str(spec), mesh)
        where = f"{label} field {spec}"
    else:
        values, center, where = np.asarray(spec, np.float64), None, f"{label} field"
    values = np.asarray(values, np.float64)
    if values.ndim == 1 and values.size % 3 == 0:
        values = values.reshape(-1, 3)
    if values.ndim != 2 or values.shape[1] != 3:
        raise ValueError(f"{where}: expected one 3-vector per row, got shape {values.shape}")
    return values, center, where


def _place(mesh, values, center, where, counts) -> tuple[str, np.ndarray]:
    """Which entity ``values`` belong to (node, cell, point), from ``center`` or the length."""
    n_nodes, n_tets, n_points = counts
    by_center = {"node": "node", "cell": "cell", "other": "point", "point": "point"}
    kind = by_center.get(str(center).lower()) if center is not None else None
    if kind is None:
        fits = [k for k, c in (("node", n_nodes), ("cell", n_tets), ("point", n_points)) if c == len(values)]
        if fits[:2] == ["node", "cell"]:
            raise ValueError(f"{where}: {len(values)} vectors, as many as the mesh has nodes and tets; say which "
                             "with center = \"node\" or \"cell\"")
        kind = fits[0] if fits else None
    expected = {"node": n_nodes, "cell": n_tets, "point": n_points}
    if kind is None or len(values) != expected[kind]:
        got = f"{len(values)} vectors" + (f" on {center!r} centres" if center else "")
        raise ValueError(f"{where}: {got}; the mesh needs one per node ({n_nodes}), per tet ({n_tets}) or per "
                         f"quadrature point ({n_points}, in heartfem.discretize.quadrature_points order)")
    return kind, values


def _check_unit(values, where, kind, tol):
    norm = np.linalg.norm(values, axis=1)
    bad = np.flatnonzero(~(np.abs(norm - 1.0) <= tol))
    if len(bad):
        i = int(bad[0])
        raise ValueError(f"{where}: the vector of {kind} {i} has length {norm[i]:.6g}, not 1 (to {tol:g}; "
                         f"{len(bad)} of {len(values)} {kind}s are not unit); fibre, sheet and normal fields "
                         "must be unit vectors")


def read_fibres(mesh, fibre, sheet, normal=None, *, center: str | None = None, tol: float = 1e-5,
                degree: int | None = None) -> np.ndarray:
    """Fibre frames ``(Q, 3, 3)`` (rows f₀, s₀, n₀) on the quadrature points of ``mesh`` from fields
    read from files (module docstring).

    ``fibre``, ``sheet``, ``normal``: each a field spec — ``"FILE.xdmf:NAME"`` (an XDMF vector
    attribute; the attribute's ``Center`` says node or cell), ``"FILE.h5:/DATASET"`` (an array, or
    a legacy dolfin ``HDF5File.write(Function)`` group of a DG0 or CG1 vector function),
    ``"FILE.vtu:NAME"`` (meshio point or cell data) — or an ``(n, 3)`` array; ``normal`` defaults
    to f₀ × s₀.  Each field has one vector per node, per tet, or per quadrature point of
    :func:`heartfem.discretize.quadrature_points` (``degree`` as there), told apart by the file's
    centre or ``center`` ("node", "cell", "point") or else by its length.  Every vector must have
    unit length and the three fields must be mutually orthogonal (to ``tol``) where they are given.

    Raises:
        ValueError: naming the field, its file and the first bad row (wrong length, not unit, not
            orthogonal), or a MeshError for a missing file or field.
    """
    from .discretize import quadrature_points
    from .elements import p2_shape, tet_rule

    tets = np.asarray(mesh.tets)
    if tets.shape[1] == 4:
        shape = np.full((1, 4), 0.25)
    else:
        shape = p2_shape(tet_rule(2 if degree is None else degree)[0])
    nq = shape.shape[0]
    counts = (mesh.n_nodes, mesh.n_tets, len(quadrature_points(mesh, degree)))
    fields = {}
    for label, spec in (("fibre", fibre), ("sheet", sheet), ("normal", normal)):
        if spec is None:
            continue
        values, c, where = _field(spec, label, mesh)
        kind, values = _place(mesh, values, center if center is not None else c, where, counts)
        _check_unit(values, where, kind, tol)
        fields[label] = (kind, values, where)
    for a, b in (("fibre", "sheet"), ("fibre", "normal"), ("sheet", "normal")):
        if a in fields and b in fields and fields[a][0] == fields[b][0]:
            dot = np.abs(np.sum(fields[a][1] * fields[b][1], axis=1))
            bad = np.flatnonzero(~(dot <= tol))
            if len(bad):
                i = int(bad[0])
                raise ValueError(f"{fields[a][2]} and {fields[b][2]}: not orthogonal at {fields[a][0]} {i} "
                                 f"(|{a} · {b}| = {dot[i]:.3g} > {tol:g}; {len(bad)} such {fields[a][0]}s)")

    def at_points(kind, values):
        if kind == "node":
            return np.einsum("qk,ekc->eqc", shape, values[tets]).reshape(-1, 3)
        if kind == "cell":
            return np.repeat(values, nq, axis=0)
        return values

    f = at_points(*fields["fibre"][:2])
    s = at_points(*fields["sheet"][:2])
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    s = s - np.sum(s * f, axis=1, keepdims=True) * f
    s_norm = np.linalg.norm(s, axis=1, keepdims=True)
    if np.any(s_norm < 1e-8):
        q = int(np.flatnonzero(s_norm[:, 0] < 1e-8)[0])
        raise ValueError(f"{fields['sheet'][2]}: at quadrature point {q} the interpolated sheet is parallel to the "
                         "fibre (the nodal fields turn too fast across an element)")
    s = s / s_norm
    n = np.cross(f, s)
    if "normal" in fields:
        n = n * np.where(np.sum(n * at_points(*fields["normal"][:2]), axis=1) < 0, -1.0, 1.0)[:, None]
    return check_frames(np.stack([f, s, n], axis=1), "read_fibres")
