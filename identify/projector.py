"""A differentiable gated-SPECT projector: expected counts of a deformed heart mesh on a voxel grid.

What it computes (MODEL.md §7; the scanner model of :mod:`identify.spect`)
--------------------------------------------------------------------------
For node positions ``x (N, 3)`` [mm] of a tet mesh and the activity parameters
(:class:`Activity`: per-tet relative uptake, blood pool, background, PSF FWHM, sensitivity), the
expected counts per voxel of the study's :class:`~identify.spect.Grid`::

    counts = (cpm / 1000) · ∫_voxel (G_σ ∗ a)(y) dy,        a = bg + Σ_e (u_e − bg) 1_e + (b − bg) 1_cav

the same model as :func:`identify.spect.render_frame` followed by
:func:`~identify.spect.expected_counts`: myocardium at its tet's uptake ``u_e``, the cavity (bounded
by ENDO and the flat cap over the base rim) at the blood level ``b``, background ``bg`` everywhere
else (also above the open valve plane), a Gaussian PSF of the given FWHM, the blurred activity
averaged over each voxel, times ``counts_per_ml`` × the voxel volume in mL.

How, so that it is differentiable in JAX
----------------------------------------
1. *Quadrature masses.* Every wall tet is split into ``subdivision³`` sub-tets of equal volume
   (the Freudenthal refinement), each integrated by the symmetric 4-point rule (exact for
   quadratics, so each cell keeps its second moments): every point carries
   ``(u_e − bg) · V_e / (4 · subdivision³)``. The cavity is the signed fan of tets from the rim
   centroid ``c`` to every ENDO triangle (their signed volumes sum to the cavity volume by the
   divergence theorem, as :func:`heartfem.mesh.cavity_volume` computes it); each fan tet is cut
   into layers of equal thickness along ``c → triangle`` and, per layer, into sub-triangles
   across (cells of about ``cavity_cell`` in both directions), each cell integrated by a
   2 × 3-point degree-2 rule, carrying ``(b − bg)`` × its exact share of the fan tet's volume.
   The masses are linear in the parameters and smooth in ``x`` (positions and volumes are
   polynomials of ``x``).
2. *Splatting.* The masses are spread onto the fine grid (the study's grid ``oversample`` times
   finer, the same fine grid as ``render_frame``) with trilinear weights — continuous in the
   positions, and conserving mass. Trilinear splatting is the box of render_frame's exact voxel
   occupancy convolved with one more box of the fine voxel (variance ``h_f²/12`` per axis), so the
   PSF applied after it has ``σ'² = σ² − h_f²/12``: the two pipelines then blur by the same
   variance.
3. *PSF and voxel integration.* Per index axis, one ``(n, n · oversample)`` matrix = the block
   mean of the output voxel ∘ the sampled, normalised Gaussian on the fine grid (edges as
   ``scipy.ndimage``'s ``mode="nearest"``, like render_frame): the blur and the binning are three
   small tensor contractions, and the matrices are smooth functions of the FWHM.
4. *Gates.* :meth:`Projector.frames` maps one position array per gate; :meth:`Projector.gated`
   averages several sub-gate meshes ``(T, N, 3)`` with weights ``(G, T)`` (e.g.
   :func:`heartfem.stepping.window_weights`, the exact window means of the piecewise-linear
   trajectory) — the image is linear in the masses, so the average is splatted once per gate.

Totals are exact: Σ counts = (cpm/1000) · (bg · grid volume + Σ_e (u_e − bg) V_e + (b − bg) V_cav)
to rounding, when the heart and its blur lie inside the grid (tests/test_projector.py). Agreement
with render_frame, cost and the remaining differences: docs/projector.md.

Quadratic (10-node) meshes are projected through their linear view
(:func:`identify.phantom.linear_view`: 8 flat tets per curved one, over all nodes, ENDO as the 4
sub-triangles of each 6-node face) — what the phantom renders.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from heartfem.mesh import TetMesh
from heartfem.resources import check_memory

from .spect import FWHM_TO_SIGMA, Grid

__all__ = ["ProjectorError", "Activity", "Projector", "crop_grid", "tet_subdivision", "triangle_subdivision"]


class ProjectorError(ValueError):
    """Input the projector cannot use (positions, parameters, grid); the message says what and where."""


# --------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Activity:
    """The activity and scanner parameters, all traced (new values never recompile).

    ``uptake`` (E,) relative myocardial uptake per tet of the projector's mesh (1 healthy);
    ``blood``, ``background`` activity of the cavity and of everything else, relative to healthy
    myocardium; ``fwhm`` PSF full width at half maximum [mm] (> 0); ``counts_per_ml`` expected
    counts per mL of unit activity (the sensitivity × dose × time).
    """

    uptake: jax.Array
    blood: jax.Array
    background: jax.Array
    fwhm: jax.Array
    counts_per_ml: jax.Array

    @classmethod
    def make(cls, uptake, blood=0.15, background=0.1, fwhm=10.0, counts_per_ml=500.0, dtype=None) -> "Activity":
        """Arrays of ``dtype`` (default: float64 when JAX's x64 mode is on, else float32)."""
        dt = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
        return cls(*(jnp.asarray(v, dt) for v in (uptake, blood, background, fwhm, counts_per_ml)))


# --------------------------------------------------------------------------------------------
# static quadrature
# --------------------------------------------------------------------------------------------


def tet_subdivision(n: int, rule: int = 4) -> np.ndarray:
    """(n³ · rule, 4) barycentric quadrature points of the ``n³`` equal-volume sub-tets of the
    Freudenthal refinement of a tet, each point carrying 1/(n³ · rule) of the volume.

    ``rule`` 1: each sub-tet's centroid (exact for linear integrands); 4: the symmetric 4-point
    rule of each sub-tet (exact for quadratics: the sub-tet's second moments are kept, so a point
    mass misses no spread, which is what a blur of width comparable to the sub-tet would see).
    """
    n = int(n)
    if n < 1:
        raise ProjectorError(f"subdivision must be ≥ 1, got {n}")
    if rule not in (1, 4):
        raise ProjectorError(f"rule must be 1 (centroid) or 4 (degree 2), got {rule!r}")
    steps = np.eye(3)
    subs = []
    for cell in itertools.product(range(n), repeat=3):
        for perm in itertools.permutations(range(3)):
            v = [np.asarray(cell, float)]
            for p in perm:
                v.append(v[-1] + steps[p])
            v = np.asarray(v)
            c = v.mean(axis=0)
            # the ordered simplex n ≥ x ≥ y ≥ z ≥ 0 is a union of Freudenthal cells
            if c[0] > c[1] > c[2]:
                subs.append(v / n)
    V = np.asarray(subs)  # (n³, 4, 3) in the ordered simplex
    assert V.shape == (n**3, 4, 3)
    if rule == 1:
        R = np.full((1, 4), 0.25)
    else:
        a, b = (5.0 + 3.0 * math.sqrt(5.0)) / 20.0, (5.0 - math.sqrt(5.0)) / 20.0
        R = np.full((4, 4), b) + np.eye(4) * (a - b)
    c = np.einsum("qk,skd->sqd", R, V).reshape(-1, 3)
    return np.column_stack([1.0 - c[:, 0], c[:, 0] - c[:, 1], c[:, 1] - c[:, 2], c[:, 2]])


def triangle_subdivision(m: int, corners: bool = False) -> np.ndarray:
    """(m², 3) barycentric centroids of the ``m²`` equal-area sub-triangles of a triangle (or,
    with ``corners``, their (m², 3, 3) barycentric corners)."""
    m = int(m)
    if m < 1:
        raise ProjectorError(f"a triangle split must be ≥ 1, got {m}")
    up = [[(i, j), (i + 1, j), (i, j + 1)] for i in range(m) for j in range(m - i)]
    down = [[(i + 1, j), (i + 1, j + 1), (i, j + 1)] for i in range(m) for j in range(m - 1 - i)]
    c = np.asarray(up + down, float) / m  # (m², 3, 2): coordinates of corners 1 and 2
    b = np.concatenate([1.0 - c.sum(axis=-1, keepdims=True), c], axis=-1)
    return b if corners else b.mean(axis=1)


def _fan_rule(layers: int, splits) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of a cone over a triangle from its apex ``c``: points ``c + Σ_j β_qj (x_j − c)``
    with weights ``ω_q`` (Σ ω = 1, fractions of the cone's volume).

    ``layers`` equal-thickness layers along ``t`` ∈ [0, 1] (the density is 3t²), layer k's
    triangle cut into ``splits[k]²`` sub-triangles; per cell the 2-point Gauss rule in ``t`` times
    the 3-point degree-2 rule across (the cell's second moments kept), weights normalised so each
    layer carries exactly ``t₁³ − t₀³``.
    """
    t = np.linspace(0.0, 1.0, int(layers) + 1)
    g = np.array([-1.0, 1.0]) / math.sqrt(3.0)
    tri3 = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    beta, omega = [], []
    for k in range(int(layers)):
        t0, t1 = t[k], t[k + 1]
        tn = 0.5 * (t0 + t1) + 0.5 * (t1 - t0) * g
        wt = tn**2 / np.sum(tn**2) * (t1**3 - t0**3)
        sub = triangle_subdivision(int(splits[k]), corners=True)  # (S, 3 corners, 3)
        lat = np.einsum("qc,scj->sqj", tri3, sub).reshape(-1, 3)  # lateral barycentric points
        for ti, wi in zip(tn, wt):
            beta.append(ti * lat)
            omega.append(np.full(len(lat), wi / len(lat)))
    return np.concatenate(beta), np.concatenate(omega)


def _oversample(grid: Grid, fwhm: float) -> int:
    """render_frame's default: the smallest integer making the fine voxel ≤ σ/1.5."""
    sigma = float(fwhm) * FWHM_TO_SIGMA
    return max(1, int(math.ceil(max(grid.spacing) / (sigma / 1.5))))


def _blur_bin_matrix(n: int, f: int, s, margin: int):
    """(n, n·f): block mean over ``f`` fine voxels ∘ the sampled Gaussian of ``s`` fine voxels
    (normalised over ±(n·f + margin) taps; taps beyond the grid clamp to its edge voxel:
    scipy.ndimage ``mode="nearest"``)."""
    nf = n * f
    K = nf + margin
    k = jnp.arange(-K, K + 1, dtype=s.dtype)
    w = jnp.exp(-0.5 * (k / s) ** 2)
    w = w / jnp.sum(w)
    cw = jnp.cumsum(w)
    a = np.arange(nf)
    G = w[(a[None, :] - a[:, None]) + K]  # G[a, b]: weight of input b in output a (tap b − a)
    left = cw[K - a]  # Σ of taps ≤ −a: all land on input 0
    right = 1.0 - cw[K + nf - 2 - a]  # Σ of taps ≥ nf − 1 − a: all land on input nf − 1
    G = G.at[:, 0].set(left).at[:, nf - 1].set(right)
    B = np.kron(np.eye(n), np.full((1, f), 1.0 / f))
    return jnp.asarray(B, s.dtype) @ G


def crop_grid(grid: Grid, points, margin: float) -> tuple[Grid, tuple[slice, slice, slice]]:
    """The sub-grid of ``grid`` (the same voxels) holding ``points (…, 3)`` [mm] plus ``margin`` [mm]
    on every side, and the index slices that cut a study's images to it (``images[:, *slices]``).

    Projecting on the crop costs less (the fine grid shrinks); with ``margin`` ≳ 2 FWHM the crop
    equals the full grid's counts cut to it to rounding, and the voxels outside hold only the
    background (tests/test_projector.py).
    """
    ij = grid.to_index(np.asarray(points, np.float64).reshape(-1, 3))
    pad = float(margin) / np.asarray(grid.spacing)
    lo = np.maximum(np.floor(ij.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(ij.max(axis=0) + pad).astype(int), np.asarray(grid.shape) - 1)
    if np.any(hi < lo):
        raise ProjectorError(f"crop_grid: the points lie outside the grid {grid.shape}")
    origin = grid.to_world(lo.astype(np.float64))
    sub = Grid(tuple((hi - lo + 1).tolist()), grid.spacing, tuple(origin.tolist()), grid.direction)
    return sub, tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi))


# --------------------------------------------------------------------------------------------
# the projector
# --------------------------------------------------------------------------------------------


class Projector:
    """Expected counts of a deformed mesh on a voxel grid, differentiable (module docstring).

    Args:
        mesh: the rest mesh (order 1 or 2) with the face set ``endo`` (outward from the wall, into
            the cavity); its topology is used, and its rest shape only to orient the tets and size
            the quadrature (positions come with each call).
        grid: the study's voxel grid.
        fwhm: the nominal PSF FWHM [mm]; fixes the fine grid (``oversample``) as render_frame
            does, and the memory estimate. The FWHM used is the traced ``Activity.fwhm``.
        oversample: fine voxels per output voxel along each axis (default: render_frame's rule).
        subdivision: sub-tets per wall tet = ``subdivision³`` (default: sub-tet edges ≲ 4 fine
            voxels for 90 % of the tets, at most 8).
        rule: quadrature points per sub-tet (4: degree 2, the default; 1: centroid).
        cavity_cell: the size [mm] of the cavity's quadrature cells (default: three fine voxels).
        endo: the name of the ENDO face set (empty cavity when the set is absent or empty).

    Attributes:
        n_points: quadrature points (wall, cavity), ``fine_shape``, ``oversample``.
    """

    def __init__(self, mesh: TetMesh, grid: Grid, *, fwhm: float = 10.0, oversample: int | None = None,
                 subdivision: int | None = None, rule: int = 4, cavity_cell: float | None = None,
                 endo: str = "ENDO"):
        from .phantom import linear_view

        if not isinstance(grid, Grid):
            raise ProjectorError(f"grid must be an identify.spect.Grid, got {type(grid).__name__}")
        if not (np.isfinite(fwhm) and fwhm > 0):
            raise ProjectorError(f"fwhm must be a positive number of mm (the PSF's full width at half "
                                 f"maximum), got {fwhm!r}")
        self.mesh = mesh
        self.grid = grid
        self.n_nodes = int(len(mesh.points))
        self.n_tets = int(mesh.n_tets)
        view, per_tet = linear_view(mesh)
        T = np.array(view.tets, np.int64)
        P = np.asarray(view.points, np.float64)
        vol = np.einsum("ij,ij->i", P[T[:, 1]] - P[T[:, 0]], np.cross(P[T[:, 2]] - P[T[:, 0]], P[T[:, 3]] - P[T[:, 0]]))
        T[vol < 0] = T[vol < 0][:, [0, 2, 1, 3]]  # positively oriented at rest
        self._tets = T
        self._owner = np.repeat(np.arange(self.n_tets), per_tet)  # tet of `mesh` owning each view tet
        faces = np.asarray(view.face_sets.get(endo, np.zeros((0, 3), np.int64)), np.int64).reshape(-1, 3)
        self._endo = faces
        if len(faces):
            e = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
            uniq, counts = np.unique(e, axis=0, return_counts=True)
            rim = np.unique(uniq[counts == 1])
            self._rim = rim if len(rim) else np.unique(faces)
        else:
            self._rim = np.zeros(0, np.int64)
        self.oversample = int(oversample) if oversample else _oversample(grid, fwhm)
        self.fine = grid.refined(self.oversample) if self.oversample > 1 else grid
        self.fine_shape = tuple(self.fine.shape)
        hf = float(min(self.fine.spacing))
        if subdivision is None:  # sub-tets ≲ 4 fine voxels: enough with the 4-point rule (docs/projector.md)
            edges = np.linalg.norm(P[T[:, [0, 0, 0, 1, 1, 2]]] - P[T[:, [1, 2, 3, 2, 3, 3]]], axis=-1)
            subdivision = min(8, max(1, int(math.ceil(np.percentile(edges.max(axis=1), 90) / (4.0 * hf)))))
        self.subdivision = int(subdivision)
        self._bary = tet_subdivision(self.subdivision, rule)
        # cavity: fan tets grouped by their static rule (layers along c → triangle, splits across),
        # cells ≲ cavity_cell [mm] everywhere
        self.cavity_cell = float(cavity_cell) if cavity_cell else 3.0 * hf
        # every fan quadrature point: its triangle, coefficients β (3,) and weight ω (flattened
        # over the groups, so one gather serves all rules)
        tri_of, betas, omegas = [np.zeros(0, np.int64)], [np.zeros((0, 3))], [np.zeros(0)]
        if len(faces):
            c = P[self._rim].mean(axis=0)
            L = np.linalg.norm(P[faces] - c[None, None, :], axis=-1).max(axis=1)
            a = np.linalg.norm(P[faces] - P[faces[:, [1, 2, 0]]], axis=-1).max(axis=1)
            K = np.maximum(1, np.ceil(L / self.cavity_cell)).astype(int)
            A = np.maximum(1, np.ceil(a / self.cavity_cell)).astype(int)
            for k, m in sorted(set(zip(K.tolist(), A.tolist()))):
                sel = np.flatnonzero((K == k) & (A == m))
                tb = (np.arange(k) + 0.5) / k
                beta, omega = _fan_rule(k, np.maximum(1, np.ceil(tb * m)).astype(int))
                tri_of.append(np.repeat(sel, len(omega)))
                betas.append(np.tile(beta, (len(sel), 1)))
                omegas.append(np.tile(omega, len(sel)))
        self._fan_tri = np.concatenate(tri_of)
        self._fan_beta = np.concatenate(betas)
        self._fan_omega = np.concatenate(omegas)
        n_cav = len(self._fan_tri)
        self.n_points = (len(T) * len(self._bary), n_cav)
        self._margin = 8 * int(math.ceil(float(fwhm) * FWHM_TO_SIGMA / hf)) + 8
        self.nbytes = self.estimate_bytes(1)
        check_memory(self.nbytes, f"the projector on the {self.fine_shape} fine grid with "
                     f"{sum(self.n_points):,} quadrature points",
                     "use a coarser grid, a smaller oversample or subdivision")
        self._one = jax.jit(self._counts)
        self._gated = jax.jit(self._gated_counts)
        self._frames = jax.jit(self._frame_counts)

    # ---- sizes -------------------------------------------------------------------------------

    def estimate_bytes(self, frames: int = 1) -> float:
        """Bytes one evaluation of ``frames`` gates needs, with a reverse-mode gradient (an estimate:
        the fine image and its cotangent, the 8 splat corners of every point, the output images)."""
        nfine = float(np.prod(self.fine_shape))
        npts = float(sum(self.n_points))
        return 8.0 * (4 * nfine + 8 * 6 * npts + 2 * frames * float(np.prod(self.grid.shape)))

    # ---- the pure functions ------------------------------------------------------------------

    def masses(self, x, act: Activity):
        """Quadrature points (P, 3) in continuous fine-grid indices and their masses (P,)
        [activity · mm³] relative to the background (module docstring, step 1)."""
        dt = x.dtype
        bg = act.background
        T = self._tets
        X = x[T]  # (E', 4, 3)
        d = X[:, 1:] - X[:, :1]
        vol = jnp.einsum("ei,ei->e", d[:, 0], jnp.cross(d[:, 1], d[:, 2])) / 6.0
        pts = jnp.einsum("qk,ekd->eqd", jnp.asarray(self._bary, dt), X).reshape(-1, 3)
        u = act.uptake[self._owner] - bg
        m = jnp.repeat(vol * u / len(self._bary), len(self._bary))
        if len(self._fan_tri):
            c = jnp.mean(x[self._rim], axis=0)
            F = x[self._endo] - c[None, None, :]  # (M, 3, 3)
            fan = -jnp.einsum("mi,mi->m", F[:, 0], jnp.cross(F[:, 1], F[:, 2])) / 6.0  # signed volumes
            cp = c[None, :] + jnp.einsum("pj,pjd->pd", jnp.asarray(self._fan_beta, dt), F[self._fan_tri])
            cm = fan[self._fan_tri] * jnp.asarray(self._fan_omega, dt) * (act.blood - bg)
            pts = jnp.concatenate([pts, cp])
            m = jnp.concatenate([m, cm])
        fg = self.fine
        idx = (pts - jnp.asarray(fg.origin, dt)[None, :]) @ jnp.asarray(fg.D, dt) / jnp.asarray(fg.spacing, dt)[None, :]
        return idx, m

    def splat(self, idx, m):
        """Trilinear splat of masses ``m (P,)`` at fine indices ``idx (P, 3)`` → fine image of
        mass per fine voxel (points within half a fine voxel of the edge lose their outer share)."""
        shape = self.fine_shape
        i0 = jnp.floor(idx)
        fr = idx - i0
        i0 = i0.astype(jnp.int32)
        out = jnp.zeros(int(np.prod(shape)), m.dtype)
        for corner in itertools.product((0, 1), repeat=3):
            w = m
            flat = jnp.zeros(idx.shape[0], jnp.int32)
            ok = jnp.ones(idx.shape[0], bool)
            for a, c in enumerate(corner):
                ia = i0[:, a] + c
                w = w * (fr[:, a] if c else 1.0 - fr[:, a])
                ok = ok & (ia >= 0) & (ia < shape[a])
                flat = flat * shape[a] + jnp.clip(ia, 0, shape[a] - 1)
            out = out.at[flat].add(jnp.where(ok, w, 0.0))
        return out.reshape(shape)

    def blur_bin(self, fine_mass, act: Activity):
        """Fine mass image → counts per output voxel (steps 3–4 of the module docstring)."""
        dt = fine_mass.dtype
        f = self.oversample
        hf = jnp.asarray(self.fine.spacing, dt)
        sigma = act.fwhm * FWHM_TO_SIGMA
        out = fine_mass / (hf[0] * hf[1] * hf[2])  # activity density on the fine grid
        for a, n in enumerate(self.grid.shape):
            s2 = (sigma / hf[a]) ** 2 - 1.0 / 12.0  # minus the trilinear splat's own box
            s = jnp.sqrt(jnp.maximum(s2, 1e-4))
            M = _blur_bin_matrix(n, f, s, self._margin)
            out = jnp.moveaxis(jnp.tensordot(M, out, axes=([1], [a])), 0, a)
        activity = out + act.background
        return activity * act.counts_per_ml * (self.grid.voxel_volume / 1000.0)

    def _counts(self, x, act):
        return self.blur_bin(self.splat(*self.masses(x, act)), act)

    def _gated_counts(self, xs, weights, act):
        def one(xw):
            return self.splat(*self.masses(xw, act))

        fine = jax.lax.map(one, xs)  # (T, *fine)
        g = jnp.tensordot(weights.astype(fine.dtype), fine, axes=1)  # (G, *fine)
        return jax.lax.map(lambda im: self.blur_bin(im, act), g)

    def _frame_counts(self, xs, act):
        return jax.lax.map(lambda xf: self._counts(xf, act), xs)

    # ---- public, checked entry points ----------------------------------------------------------

    def __call__(self, x: Float[Array, "N 3"], act: Activity) -> Float[Array, "X Y Z"]:
        """Expected counts (X, Y, Z) of one gate at positions ``x (N, 3)`` [mm] (jit-compiled;
        differentiable in ``x`` and every field of ``act``; checked when the values are concrete)."""
        x = self._check_positions(x, ndim=2)
        self.check_activity(act)
        return self._one(x, act)

    def frames(self, xs: Float[Array, "F N 3"], act: Activity) -> Float[Array, "F X Y Z"]:
        """(F, X, Y, Z) expected counts of ``xs (F, N, 3)``, one gate per position array."""
        xs = self._check_positions(xs, ndim=3)
        self.check_activity(act)
        check_memory(self.estimate_bytes(xs.shape[0]), f"projecting {xs.shape[0]} gates")
        return self._frames(xs, act)

    def gated(self, xs: Float[Array, "T N 3"], weights: Float[Array, "G T"],
              act: Activity) -> Float[Array, "G X Y Z"]:
        """(G, X, Y, Z) gate means ``Σ_t W[g, t] · counts(xs[t])`` of sub-gate meshes ``xs (T, N, 3)``
        with weights ``W (G, T)`` (rows summing to 1, e.g. heartfem.stepping.window_weights)."""
        xs = self._check_positions(xs, ndim=3)
        self.check_activity(act)
        W = jnp.asarray(weights)
        if W.ndim != 2 or W.shape[1] != xs.shape[0]:
            raise ProjectorError(f"weights must have shape (G, T) = (gates, {xs.shape[0]} sub-gate meshes), "
                                 f"got {W.shape}")
        if not isinstance(W, jax.core.Tracer):
            Wn = np.asarray(W)
            if not np.all(np.isfinite(Wn)):
                raise ProjectorError("weights hold non-finite values")
        check_memory(self.estimate_bytes(W.shape[0]) + 8.0 * xs.shape[0] * np.prod(self.fine_shape),
                     f"averaging {xs.shape[0]} sub-gate meshes into {W.shape[0]} gates")
        return self._gated(xs, W, act)

    def _check_positions(self, x, ndim: int):
        x = jnp.asarray(x)
        want = "(N, 3)" if ndim == 2 else "(T, N, 3)"
        if x.ndim != ndim or x.shape[-2:] != (self.n_nodes, 3):
            raise ProjectorError(f"positions must have shape {want} with N = {self.n_nodes} nodes of the "
                                 f"projector's mesh, got {tuple(x.shape)}")
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ProjectorError(f"positions must be floating point [mm], got dtype {x.dtype}")
        if isinstance(x, jax.core.Tracer):
            return x
        xn = np.asarray(x)
        bad = ~np.isfinite(xn)
        if bad.any():
            first = np.unravel_index(int(np.argmax(bad)), xn.shape)
            where = f"node {first[-2]}" + (f" of mesh {first[0]}" if ndim == 3 else "")
            raise ProjectorError(f"positions hold {int(bad.sum())} non-finite value(s) (NaN or inf), the "
                                 f"first at {where}")
        ij = self.grid.to_index(xn.reshape(-1, 3))
        lo, hi = ij.min(axis=0), ij.max(axis=0)
        if (lo < -0.5).any() or (hi > np.asarray(self.grid.shape) - 0.5).any():
            w = xn.reshape(-1, 3)
            g = self.grid
            raise ProjectorError(
                f"the grid does not contain the heart: nodes span world {np.round(w.min(0), 1).tolist()} to "
                f"{np.round(w.max(0), 1).tolist()} mm, voxel indices {np.round(lo, 1).tolist()} to "
                f"{np.round(hi, 1).tolist()}, but the grid {g.shape} of {list(g.spacing)} mm covers indices "
                f"-0.5 to {[n - 0.5 for n in g.shape]}; use a larger grid (and leave ~2 FWHM around the heart "
                f"for the blur)")
        return x

    def check_activity(self, act: Activity) -> None:
        """Raise :class:`ProjectorError` unless ``act`` fits this mesh (shapes always; values when concrete)."""
        if not isinstance(act, Activity):
            raise ProjectorError(f"parameters must be an identify.projector.Activity, got {type(act).__name__}")
        if jnp.shape(act.uptake) != (self.n_tets,):
            raise ProjectorError(f"Activity.uptake must have one value per tet of the mesh ({self.n_tets},), "
                                 f"got shape {jnp.shape(act.uptake)}")
        for name in ("blood", "background", "fwhm", "counts_per_ml"):
            if jnp.shape(getattr(act, name)) != ():
                raise ProjectorError(f"Activity.{name} must be a scalar, got shape {jnp.shape(getattr(act, name))}")
        for name in ("uptake", "blood", "background", "fwhm", "counts_per_ml"):
            v = getattr(act, name)
            if isinstance(v, jax.core.Tracer):
                continue
            v = np.asarray(v)
            if not np.all(np.isfinite(v)):
                raise ProjectorError(f"Activity.{name} holds non-finite values")
        fw = act.fwhm
        if not isinstance(fw, jax.core.Tracer):
            fw = float(fw)
            hf = max(self.fine.spacing)
            if fw <= 0:
                raise ProjectorError(f"Activity.fwhm must be > 0 mm (the PSF's full width at half maximum), got {fw:g}")
            if (fw * FWHM_TO_SIGMA) ** 2 <= hf**2 / 12.0 * 1.5:
                raise ProjectorError(f"Activity.fwhm = {fw:g} mm is too small for the fine grid ({hf:g} mm "
                                     f"voxels): build the Projector with a larger oversample")
