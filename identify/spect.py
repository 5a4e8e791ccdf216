"""The scanner model of gated SPECT: voxel grids, rendering a heart mesh to counts, the study data.

Coordinates and axis order
--------------------------
A :class:`Grid` maps a voxel index ``(i, j, k)`` to the world point
``origin + direction @ ((i, j, k) * spacing)`` [mm]: ``origin`` is the *centre* of voxel (0, 0, 0)
and voxel (i, j, k) covers ``±spacing/2`` about its centre. Images are indexed
**(frame, i, j, k)** — shape (F, X, Y, Z), the index axes in the order of the world axes they
step along (the order nibabel uses, with time first). World coordinates are the file's own
patient frame (NIfTI: RAS+ mm; DICOM: LPS mm; synthetic studies: the scanner frame of the
phantom); nothing is converted.

Synthetic generator (MODEL.md §7)
---------------------------------
:func:`render_frame` turns a (deformed) tet mesh into an expected-activity image:

1. *Occupancy with sub-voxel accuracy.* Each closed, outward-oriented surface (the boundary of
   the tets at one uptake level; the cavity: ENDO reversed and capped by a fan at the base rim)
   is voxelised by signed ray crossings: columns parallel to the k axis, ``supersample²`` per
   voxel, cross each triangle at most once (a top-left tie rule on exactly antisymmetric edge
   functions makes shared edges and vertices count once); each crossing enters (+1) or leaves
   (−1) by the sign of the triangle's normal, and the occupied length of every voxel along the
   column is integrated exactly. The result is each voxel's occupied volume fraction, exact along
   k and sampled ``supersample²`` times across. It works for any mesh whose tets keep positive
   volume (the boundary of such a mesh is a closed oriented surface).
2. *Activity.* Myocardium: the tet's relative uptake (1, or the defect factor); cavity: the
   blood-pool level; everything else (including above the open valve plane, which therefore has
   no myocardial uptake): the background level.
3. *Point-spread function.* The activity is rendered on a grid ``oversample`` times finer, blurred
   with a Gaussian of the given FWHM (``scipy.ndimage.gaussian_filter``), then averaged over each
   output voxel: a voxel's value is the blurred activity integrated over the voxel, as a detector
   bin would integrate it. The effective 1-D blur of an edge along any direction is thus a
   Gaussian of variance ``σ² + h²/12`` (σ = FWHM/√(8 ln 2), h the voxel size) to a good
   approximation, which is what :mod:`identify.surfaces` models.
4. *Counts and noise.* The expected counts are the activity times ``counts_per_ml`` times the voxel
   volume in mL (so the counts per voxel scale with the voxel volume, as for one scanner and dose);
   a noisy study draws ``numpy.random.default_rng(seed).poisson`` frame by frame.

The study's file formats (HDF5, NIfTI + sidecar, DICOM NM) live in :mod:`identify.formats`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from heartfem._compat import moved_names
from heartfem.mesh import TET_FACES, TetMesh, cavity_volume

__all__ = [
    "StudyError",
    "Grid",
    "GroundTruth",
    "Study",
    "FWHM_TO_SIGMA",
    "voxelize",
    "closed_surfaces",
    "render_frame",
    "expected_counts",
    "poisson_counts",
]

FWHM_TO_SIGMA = 1.0 / math.sqrt(8.0 * math.log(2.0))
"""σ = FWHM × FWHM_TO_SIGMA for a Gaussian (≈ 0.4247)."""

_MOVED = {name: "identify.formats" for name in ("read_study", "write_study", "read_hdf5", "write_hdf5", "read_nifti",
                                                "write_nifti", "read_dicom", "write_dicom", "FORMAT", "VERSION")}
__getattr__ = moved_names(__name__, _MOVED)  # the study files moved to identify.formats (kept one release)


class StudyError(ValueError):
    """A study (file or array) that cannot be used; the message names the file, field and problem."""


# --------------------------------------------------------------------------------------------
# grids
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Grid:
    """A voxel grid: ``shape`` (X, Y, Z), ``spacing`` (3,) [mm], ``origin`` (3,) centre of voxel 0
    [mm], ``direction`` (3, 3) orthonormal, columns = world directions of the index axes."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self):
        shape = tuple(int(n) for n in np.asarray(self.shape).reshape(-1))
        spacing = tuple(float(h) for h in np.asarray(self.spacing, dtype=np.float64).reshape(-1))
        origin = tuple(float(o) for o in np.asarray(self.origin, dtype=np.float64).reshape(-1))
        D = np.asarray(self.direction, dtype=np.float64)
        if len(shape) != 3 or min(shape) < 1:
            raise StudyError(f"grid: shape must be three positive sizes, got {self.shape}")
        if len(spacing) != 3 or not all(np.isfinite(spacing)) or min(spacing) <= 0:
            raise StudyError(f"grid: spacing must be three positive finite sizes [mm], got {list(spacing)}")
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise StudyError(f"grid: origin must be three finite coordinates [mm], got {list(origin)}")
        if D.shape != (3, 3) or not np.all(np.isfinite(D)) or np.abs(D.T @ D - np.eye(3)).max() > 1e-5:
            raise StudyError(f"grid: direction must be an orthonormal 3×3 matrix, got {D.tolist()}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "direction", tuple(tuple(map(float, r)) for r in D))

    @classmethod
    def centered(cls, matrix, voxel, center=(0.0, 0.0, 0.0)) -> "Grid":
        """An axis-aligned grid of ``matrix`` voxels (int or 3) of size ``voxel`` (float or 3)
        [mm] whose centre is ``center`` [mm]."""
        shape = np.broadcast_to(np.asarray(matrix, dtype=np.int64), (3,))
        h = np.broadcast_to(np.asarray(voxel, dtype=np.float64), (3,))
        origin = np.asarray(center, dtype=np.float64) - 0.5 * (shape - 1) * h
        return cls(tuple(shape), tuple(h), tuple(origin))

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.direction)

    @property
    def affine(self) -> np.ndarray:
        """(4, 4) voxel index → world [mm]."""
        A = np.eye(4)
        A[:3, :3] = self.D * np.asarray(self.spacing)[None, :]
        A[:3, 3] = self.origin
        return A

    @property
    def voxel_volume(self) -> float:
        """[mm³]"""
        return float(np.prod(self.spacing))

    @property
    def axis_aligned(self) -> bool:
        return bool(np.allclose(self.D, np.eye(3)))

    def to_index(self, world) -> np.ndarray:
        """Continuous voxel indices (…, 3) of world points (…, 3) [mm]."""
        w = np.asarray(world, dtype=np.float64) - np.asarray(self.origin)
        return (w @ self.D) / np.asarray(self.spacing)

    def to_world(self, index) -> np.ndarray:
        """World points (…, 3) [mm] of continuous voxel indices (…, 3)."""
        i = np.asarray(index, dtype=np.float64) * np.asarray(self.spacing)
        return i @ self.D.T + np.asarray(self.origin)

    def refined(self, factor: int) -> "Grid":
        """The grid with each voxel split into ``factor³`` (same extent, same direction)."""
        f = int(factor)
        h = np.asarray(self.spacing)
        corner = np.asarray(self.origin) - self.D @ (0.5 * h)  # world corner of voxel 0
        fine_h = h / f
        origin = corner + self.D @ (0.5 * fine_h)
        return Grid(tuple(np.asarray(self.shape) * f), tuple(fine_h), tuple(origin), self.direction)

    def same_as(self, other: "Grid", tol: float = 1e-6) -> bool:
        return (self.shape == other.shape and np.allclose(self.spacing, other.spacing, atol=tol)
                and np.allclose(self.origin, other.origin, atol=tol) and np.allclose(self.D, other.D, atol=tol))


# --------------------------------------------------------------------------------------------
# voxelisation of closed surfaces
# --------------------------------------------------------------------------------------------


def voxelize(vertices, triangles, grid: Grid, supersample: int = 4, *, chunk: int = 2_000_000) -> np.ndarray:
    """Occupied volume fraction of every voxel inside a closed, outward-oriented triangle surface.

    Signed ray crossings along the k axis (module docstring, step 1): exact along k, with
    ``supersample²`` columns per voxel across. Overlapping or nested closed surfaces add up
    (the result is the winding number integrated over each voxel).

    Args:
        vertices: (V, 3) world positions [mm].
        triangles: (T, 3) vertex indices, right-hand normal pointing out of the enclosed volume.
        grid: the voxel grid.
        supersample: columns per voxel along i and along j (≥ 1).

    Returns:
        (X, Y, Z) float64 fractions (in [0, 1] for one non-self-intersecting closed surface).
    """
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be ≥ 1, got {supersample}")
    nx, ny, nz = grid.shape
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    u = grid.to_index(vertices) + 0.5  # voxel i covers u ∈ [i, i + 1)
    out = np.zeros(nx * ny * (nz + 1))
    if len(tri) == 0:
        return out.reshape(nx, ny, nz + 1)[:, :, :nz]
    V = u[tri]  # (T, 3, 3)
    x, y = V[:, :, 0], V[:, :, 1]
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    lo_a = np.maximum(np.ceil(x.min(axis=1) * s - 0.5), 0).astype(np.int64)
    hi_a = np.minimum(np.floor(x.max(axis=1) * s - 0.5), nx * s - 1).astype(np.int64)
    lo_b = np.maximum(np.ceil(y.min(axis=1) * s - 0.5), 0).astype(np.int64)
    hi_b = np.minimum(np.floor(y.max(axis=1) * s - 0.5), ny * s - 1).astype(np.int64)
    na, nb = hi_a - lo_a + 1, hi_b - lo_b + 1
    count = np.where((area2 != 0) & (na > 0) & (nb > 0), na * nb, 0)
    order = np.flatnonzero(count)
    # chunks of triangles with at most `chunk` candidate columns each
    csum = np.cumsum(count[order])
    starts = np.searchsorted(csum, np.arange(0, csum[-1] if len(csum) else 0, chunk), side="right")
    bounds = list(starts) + [len(order)]
    for c0, c1 in zip(bounds[:-1], bounds[1:]):
        if c1 <= c0:
            continue
        t = order[c0:c1]
        out += _crossings(V[t], tri[t], area2[t], lo_a[t], lo_b[t], nb[t], count[t], s, (nx, ny, nz))
    o = out.reshape(nx, ny, nz + 1)
    # partial coverage sits at k_c, full steps start at k_c + 1 (stored in the same array
    # shifted: see _crossings); integrate the steps along k
    return o[:, :, :nz]


def _crossings(V, tri, area2, lo_a, lo_b, nb, count, s, shape):
    """Accumulated occupancy of the columns crossed by triangles ``V (T, 3, 3)`` (see voxelize)."""
    nx, ny, nz = shape
    T = len(V)
    rep = np.repeat(np.arange(T), count)
    first = np.cumsum(count) - count
    local = np.arange(rep.size) - first[rep]
    a = lo_a[rep] + local // nb[rep]
    b = lo_b[rep] + local % nb[rep]
    rx = (a + 0.5) / s
    ry = (b + 0.5) / s
    sig = np.sign(area2)[rep]
    inside = np.ones(rep.size, dtype=bool)
    E = np.empty((3, rep.size))
    for k in range(3):
        p, q = k, (k + 1) % 3
        swap = tri[:, p] > tri[:, q]  # canonical direction: lower vertex index first
        P = np.where(swap[:, None], V[:, q, :2], V[:, p, :2])[rep]
        Q = np.where(swap[:, None], V[:, p, :2], V[:, q, :2])[rep]
        delta = np.where(swap, -1.0, 1.0)[rep] * sig
        dx, dy = Q[:, 0] - P[:, 0], Q[:, 1] - P[:, 1]
        Ec = dx * (ry - P[:, 1]) - dy * (rx - P[:, 0])
        Ek = delta * Ec  # > 0 on the interior side
        ddx, ddy = delta * dx, delta * dy  # the edge as traversed counter-clockwise
        tie = (ddy < 0) | ((ddy == 0) & (ddx > 0))
        inside &= (Ek > 0) | ((Ek == 0) & tie)
        E[k] = Ek
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return np.zeros(nx * ny * (nz + 1))
    r = rep[idx]
    A = np.abs(area2)[r]
    z = V[r, :, 2]
    # barycentric weight of vertex (k + 2) % 3 is E_k / |area2|
    wz = (E[0, idx] * z[:, 2] + E[1, idx] * z[:, 0] + E[2, idx] * z[:, 1]) / A
    sign = -sig[idx] / (s * s)  # normal up (area2 > 0): leaving the volume going up in k
    col = (a[idx] // s) * ny + (b[idx] // s)
    kc = np.floor(wz).astype(np.int64)
    below = kc < 0
    mid = (~below) & (kc < nz)
    n = nx * ny * (nz + 1)
    partial = np.bincount(col[mid] * (nz + 1) + kc[mid], weights=sign[mid] * (kc[mid] + 1 - wz[mid]),
                          minlength=n)
    steps = np.bincount(col[mid] * (nz + 1) + kc[mid] + 1, weights=sign[mid], minlength=n)
    steps += np.bincount(col[below] * (nz + 1), weights=sign[below], minlength=n)
    steps = np.cumsum(steps.reshape(nx * ny, nz + 1), axis=1).reshape(-1)
    return partial + steps


def _boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Outward boundary triangles (B, 3) of positively oriented tets (E, 4)."""
    faces = tets[:, TET_FACES].reshape(-1, 3)
    keys = np.sort(faces, axis=1)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.reshape(-1)] == 1]


def _cap(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangles closing the open boundary loops of an oriented surface ``faces``.

    Returns (cap triangles using vertex ``n_vertices`` as the fan centre, rim vertex indices).
    Each open edge (a, b) of ``faces`` gets the cap triangle (b, a, centre), so the closed surface
    is consistently oriented.
    """
    e = faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    open_e = e[counts[inv.reshape(-1)] == 1]
    cap = np.column_stack([open_e[:, 1], open_e[:, 0], np.full(len(open_e), n_vertices)])
    return cap, np.unique(open_e)


def closed_surfaces(tets, endo_faces, uptake=None) -> dict:
    """The closed surfaces to voxelise for a mesh (module docstring, step 1).

    Args:
        tets: (E, 4) positively oriented tets.
        endo_faces: (M, 3) ENDO triangles, normal out of the wall (into the cavity).
        uptake: optional (E,) relative uptake per tet (default all 1).

    Returns:
        ``{"levels": [(value, (B, 3) triangles), ...], "cavity": (C, 3) triangles}``; the cavity
        triangles use one extra vertex, index N (the centroid of the base rim, see
        :func:`render_frame`), and its rim vertices under ``"rim"``.
    """
    tets = np.asarray(tets, dtype=np.int64)
    n = int(tets.max()) + 1
    u = np.ones(len(tets)) if uptake is None else np.asarray(uptake, dtype=np.float64)
    if u.shape != (len(tets),):
        raise ValueError(f"uptake must have one value per tet ({len(tets)}), got shape {u.shape}")
    levels = []
    for value in np.unique(u):
        levels.append((float(value), _boundary_faces(tets[u == value])))
    endo = np.asarray(endo_faces, dtype=np.int64)[:, ::-1]  # cavity normal: out of the cavity
    cap, rim = _cap(endo, n)
    return {"levels": levels, "cavity": np.concatenate([endo, cap]), "rim": rim, "n_points": n}


def render_frame(
    tets,
    x,
    endo_faces,
    grid: Grid,
    *,
    uptake=None,
    blood: float = 0.15,
    background: float = 0.1,
    fwhm: float = 10.0,
    oversample: int | None = None,
    supersample: int = 3,
    surfaces: dict | None = None,
) -> np.ndarray:
    """Expected activity image of one frame (module docstring, steps 1–3).

    Args:
        tets: (E, 4) tets (positive volume in ``x``).
        x: (N, 3) world positions of the frame [mm].
        endo_faces: (M, 3) ENDO triangles oriented out of the wall.
        grid: output grid.
        uptake: (E,) relative myocardial uptake per tet (1 healthy, e.g. 0.4 in a defect).
        blood, background: activity of the cavity and of everything else, relative to healthy
            myocardium.
        fwhm: PSF full width at half maximum [mm] (0: no blur).
        oversample: render on a grid this many times finer before blurring and binning; default
            the smallest integer making the fine voxel ≤ σ/1.5 (at least 1).
        supersample: columns per fine voxel along i and j in the occupancy.
        surfaces: precomputed :func:`closed_surfaces` (the topology is the same every frame).

    Returns:
        (X, Y, Z) float64 activity (voxel means of the blurred activity).
    """
    from scipy.ndimage import gaussian_filter

    x = np.asarray(x, dtype=np.float64)
    if surfaces is None:
        surfaces = closed_surfaces(tets, endo_faces, uptake)
    sigma = float(fwhm) * FWHM_TO_SIGMA
    if oversample is None:
        oversample = 1 if sigma == 0 else max(1, int(math.ceil(max(grid.spacing) / (sigma / 1.5))))
    fine = grid.refined(oversample) if oversample > 1 else grid
    act = np.full(fine.shape, float(background))
    for value, faces in surfaces["levels"]:
        act += (value - background) * voxelize(x, faces, fine, supersample)
    if len(surfaces["rim"]):  # a cavity (no ENDO faces: a solid body, no blood pool)
        xc = np.concatenate([x, x[surfaces["rim"]].mean(axis=0)[None]])
        act += (blood - background) * voxelize(xc, surfaces["cavity"], fine, supersample)
    if sigma > 0:
        act = gaussian_filter(act, sigma=[sigma / h for h in fine.spacing], mode="nearest", truncate=4.0)
    if oversample > 1:
        f = oversample
        nx, ny, nz = grid.shape
        act = act.reshape(nx, f, ny, f, nz, f).mean(axis=(1, 3, 5))
    return act


def expected_counts(activity, grid: Grid, counts_per_ml: float) -> np.ndarray:
    """Expected counts per voxel: activity × ``counts_per_ml`` × voxel volume [mL]."""
    return np.asarray(activity, dtype=np.float64) * float(counts_per_ml) * grid.voxel_volume / 1000.0


def poisson_counts(expected, seed) -> np.ndarray:
    """Poisson counts (same shape, float32) drawn frame by frame with ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    lam = np.asarray(expected, dtype=np.float64)
    out = np.empty(lam.shape, dtype=np.float32)
    frames = lam.reshape((-1,) + lam.shape[-3:])
    view = out.reshape(frames.shape)
    for f in range(len(frames)):
        view[f] = rng.poisson(frames[f])
    return out


# --------------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------------


def _finite_check(a: np.ndarray, what: str, source: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        first = np.unravel_index(int(np.argmax(bad)), a.shape)
        raise StudyError(f"{source}: {what} holds {int(bad.sum())} non-finite value(s) (NaN or inf), "
                         f"the first at index {tuple(int(i) for i in first)}")


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """What a synthetic study was made from (all positions in the study's world frame, mm).

    ``points`` (N, 3) rest positions; ``tets`` (E, 4); ``faces`` name → (M, 3) outward triangles
    (ENDO, EPI, BASE); ``x`` (F, N, 3) positions per frame; ``params`` (4,) θ = (λ, μ, φ, ψ);
    ``uptake`` (E,) relative uptake; ``expected`` (F, X, Y, Z) noise-free counts or None;
    ``heart_to_world`` (4, 4) placement of the simulation frame; ``pressure`` (F,) ENDO pressure
    per frame; ``element_params`` (E, 4) θ per tet when the tissue is not homogeneous (e.g. a
    stiffer defect; ``params`` is then the healthy tissue's), else None; ``info`` JSON-able
    description (config, seed, versions).
    """

    points: np.ndarray
    tets: np.ndarray
    faces: Mapping[str, np.ndarray]
    x: np.ndarray
    params: np.ndarray
    uptake: np.ndarray
    expected: np.ndarray | None = None
    heart_to_world: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    pressure: np.ndarray | None = None
    info: Mapping = dataclasses.field(default_factory=dict)
    element_params: np.ndarray | None = None

    def check(self, n_frames: int, shape, source: str) -> None:
        """Raise :class:`StudyError` unless the truth matches ``n_frames`` frames of ``shape``."""
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise StudyError(f"{source}: truth/points must have shape (N, 3), got {pts.shape}")
        n = len(pts)
        tets = np.asarray(self.tets)
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.min() < 0 or tets.max() >= n:
            raise StudyError(f"{source}: truth/tets must be (E, 4) indices into {n} points, got shape "
                             f"{tets.shape}")
        x = np.asarray(self.x)
        if x.shape != (n_frames, n, 3):
            raise StudyError(f"{source}: truth/x has shape {x.shape}, expected ({n_frames}, {n}, 3): "
                             f"one (N, 3) position array per image frame")
        _finite_check(x, "truth/x", source)
        for name in ("ENDO", "EPI"):
            if name not in self.faces:
                raise StudyError(f"{source}: truth/faces/{name} is missing")
        for name, f in self.faces.items():
            f = np.asarray(f)
            if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= n:
                raise StudyError(f"{source}: truth/faces/{name} must be (M, 3) indices into {n} points")
        if np.asarray(self.uptake).shape != (len(tets),):
            raise StudyError(f"{source}: truth/uptake must have one value per tet ({len(tets)}), got "
                             f"shape {np.asarray(self.uptake).shape}")
        if self.expected is not None and np.asarray(self.expected).shape != (n_frames,) + tuple(shape):
            raise StudyError(f"{source}: truth/expected has shape {np.asarray(self.expected).shape}, "
                             f"images have {(n_frames,) + tuple(shape)}")
        if self.pressure is not None and np.asarray(self.pressure).shape != (n_frames,):
            raise StudyError(f"{source}: truth/pressure must have one value per frame ({n_frames})")
        if self.element_params is not None:
            ep = np.asarray(self.element_params)
            if ep.shape != (len(tets), 4):
                raise StudyError(f"{source}: truth/element_params must be (E, 4) = ({len(tets)}, 4), got {ep.shape}")
            _finite_check(ep, "truth/element_params", source)
            if (ep < 0).any() or (ep[:, :2] <= 0).any():
                raise StudyError(f"{source}: truth/element_params must be positive (λ, μ > 0; φ, ψ ≥ 0)")

    def mesh(self):
        """The rest :class:`heartfem.TetMesh` with face sets ENDO, EPI (and BASE) in world mm."""
        return TetMesh(self.points, self.tets, {}, dict(self.faces))

    def cavity_volumes(self) -> np.ndarray:
        """(F,) true cavity volume per frame [mm³] (heartfem.cavity_volume of ENDO)."""
        m = self.mesh()
        return np.array([cavity_volume(m, "ENDO", points=xf) for xf in np.asarray(self.x)])

    def surface(self, name: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V, 3), triangles (M, 3)) of face set ``name`` at ``frame``, compacted."""
        f = np.asarray(self.faces[name])
        used, inv = np.unique(f, return_inverse=True)
        return np.asarray(self.x)[frame][used], inv.reshape(f.shape)


@dataclasses.dataclass(frozen=True, eq=False)
class Study:
    """A gated SPECT study: ``images`` (F, X, Y, Z) counts on ``grid``, ``frame_times`` (F,) [s],
    optional ``truth`` (:class:`GroundTruth`), ``meta`` (JSON-able: description, scanner
    settings), ``source`` (the file it came from, for messages). Validated on construction."""

    images: np.ndarray
    grid: Grid
    frame_times: np.ndarray
    truth: GroundTruth | None = None
    meta: Mapping = dataclasses.field(default_factory=dict)
    source: str = "<study>"

    def __post_init__(self):
        src = self.source
        img = np.asarray(self.images)
        if img.ndim != 4:
            raise StudyError(f"{src}: images must be 4-D (frames, X, Y, Z), got shape {img.shape}")
        if img.shape[0] < 1:
            raise StudyError(f"{src}: images hold no frame")
        if not (np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer)):
            raise StudyError(f"{src}: images must be numeric, got dtype {img.dtype}")
        img = img.astype(np.float32, copy=False) if img.dtype != np.float64 else img
        if tuple(img.shape[1:]) != tuple(self.grid.shape):
            raise StudyError(f"{src}: images have voxel shape {img.shape[1:]} but the grid is {self.grid.shape}")
        for f in range(img.shape[0]):
            _finite_check(img[f], f"images frame {f}", src)
        neg = img < 0
        if neg.any():
            first = np.unravel_index(int(np.argmax(neg)), img.shape)
            raise StudyError(f"{src}: images hold {int(neg.sum())} negative count(s), the first in frame "
                             f"{first[0]} at voxel {tuple(int(i) for i in first[1:])}")
        t = np.asarray(self.frame_times, dtype=np.float64).reshape(-1)
        if t.shape != (img.shape[0],):
            raise StudyError(f"{src}: frame_times has {t.size} entries but images have {img.shape[0]} frames "
                             "(axis 0); give one time per frame")
        _finite_check(t, "frame_times", src)
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise StudyError(f"{src}: frame_times must increase strictly; frame {k + 1} ({t[k + 1]:g} s) "
                             f"is not after frame {k} ({t[k]:g} s)")
        if self.truth is not None:
            self.truth.check(img.shape[0], img.shape[1:], src)
        object.__setattr__(self, "images", img)
        object.__setattr__(self, "frame_times", t)

    @property
    def n_frames(self) -> int:
        return self.images.shape[0]

    def with_images(self, images, **changes) -> "Study":
        """A copy with new images (same grid and times)."""
        return dataclasses.replace(self, images=images, **changes)
