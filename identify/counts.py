"""The counts likelihood: θ fitted to what the scanner counted, voxel by voxel (``fit.loss = "counts"``).

What it computes
----------------
For a log-parameter vector ``z = [log θ (4), log (T_max, R_p, C), log blood, log background,
c (K), (log FWHM)]`` the beat of :class:`identify.observe.CycleModel` gives the wall's positions
at every save ``x_t (T, N, 3)`` (heart frame), mapped to the scanner's world by the study's LV
axis; :class:`identify.projector.Projector` turns each into expected counts, and each gate's
expectation is the mean of its window's images (the window weights of
:func:`heartfem.stepping.window_weights`, exact for the piecewise-linear trajectory)::

    μ_g = Σ_t W[g, t] · P(x_t; a),     a = (uptake u_e = exp(B_e · c), blood, background, FWHM)

The wall's uptake is a smooth field with a few coefficients: ``log u_e = B_e · c`` with ``B``
(:func:`uptake_basis`) "uniform" (one level) or "linear" (1, the height along the axis, cos φ,
sin φ of the tet's rest centroid: 4 coefficients).

The loss is the Poisson deviance of the observed counts ``y`` (McCullagh & Nelder 1989, §6.2)::

    D = Σ 2 (y log(y/μ) − (y − μ)),     r = sign(y − μ) √(2 (y log(y/μ) − (y − μ)))

``½‖r‖² = ½ D`` = the negative log-likelihood up to a constant, so Levenberg–Marquardt on the
deviance residuals (:func:`deviance_residuals`; smooth through y = μ, and ``−√(2μ)`` at y = 0) is
Fisher scoring, and the Laplace intervals come from the Fisher information with unit dispersion —
no correlation inflation: voxel counts are independent given μ. The deviance per degree of freedom
is reported: ≈ 1 when the model explains the counts to their noise, larger when it does not (the
mesh from the reconstructed surfaces, the model's own bias).

Only the voxels within ``margin`` of the end-diastolic heart are compared (:func:`identify.projector.crop_grid`:
the rest hold the background only, which the compared voxels fix as well).

The Jacobian
------------
The activity does not move the wall, so the residual Jacobian is taken in two parts
(:attr:`CountsModel.rj`): the beat's tangents for the mechanical parameters only (``jax.jacfwd``,
7 tangents for the active beat), then one ``jax.jvp`` of the projector per column — the mechanical
columns along the beat's position tangents, the activity columns along their own unit vectors.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from heartfem.laws import Params

from .estimate import NUISANCE_SD, beat_statements, pressure_scale_sd, prior_statements
from .fit import NAMES, FitResult, Problem, Uncertainty, laplace, levenberg_marquardt
from .observe import CycleModel
from .projector import Activity, Projector, crop_grid
from .spect import Study, StudyError
from .surfaces import LVAxis

__all__ = ["UPTAKE_BASES", "WALL", "CountsData", "CountsModel", "CountsFit", "deviance_residuals", "uptake_basis",
           "wall_offset_basis", "fit_counts"]

#: the wall's uptake fields (:func:`uptake_basis`)
UPTAKE_BASES = ("uniform", "linear")
#: the end-diastolic wall's correction [mm] (:func:`wall_offset_basis`)
WALL = ("endo_offset", "epi_offset")


def uptake_basis(mesh, kind: str = "linear") -> np.ndarray:
    """``B (E, K)``: the log-uptake basis at the rest centroids of ``mesh``'s tets (heart frame: the
    axis along z, the base at z ≈ 0, the apex below). "uniform": K = 1 (ones); "linear": K = 4
    (ones, the height ``z / depth + ½``, cos φ, sin φ with φ = atan2(y, x)), so that
    ``log u = B @ c`` is smooth, and ``c = (0, 0, 0, 0)`` a uniform uptake of 1."""
    if kind not in UPTAKE_BASES:
        raise ValueError(f"uptake basis must be one of {UPTAKE_BASES}, got {kind!r}")
    P = np.asarray(mesh.points, np.float64)
    c = P[np.asarray(mesh.tets)[:, :4]].mean(axis=1)
    ones = np.ones((len(c), 1))
    if kind == "uniform":
        return ones
    depth = max(float(np.ptp(P[:, 2])), 1e-9)
    phi = np.arctan2(c[:, 1], c[:, 0])
    return np.column_stack([ones[:, 0], (c[:, 2] - P[:, 2].max()) / depth + 0.5, np.cos(phi), np.sin(phi)])


def wall_offset_basis(mesh, fixed=(), taper: float = 0.25) -> np.ndarray:
    """``B (N, 3, 2)``: the end-diastolic wall's correction ``δ = B @ (e, p)`` [mm] — ENDO moved by e,
    EPI by p along the wall's outward direction (positive: away from the cavity), the nodes between
    them by the linear blend in their transmural position ``t = d_endo / (d_endo + d_epi)``
    (distances to the nearest node of each surface), tapered to 0 toward the base over ``taper`` of
    the LV's length and 0 on the ``fixed`` nodes (the held base), so a corrected wall keeps its
    constraints. The direction at a node blends the two surfaces' area-weighted vertex normals."""
    from scipy.spatial import cKDTree

    P = np.asarray(mesh.points, np.float64)
    centre = P.mean(axis=0)
    out = []
    for name in ("ENDO", "EPI"):
        faces = np.asarray(mesh.face_set_quadratic(name))
        tri = np.asarray(mesh.face_set(name))[:, :3]
        fn = np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]])  # 2 × area × unit normal
        acc = np.zeros_like(P)
        for k in range(faces.shape[1]):
            np.add.at(acc, faces[:, k], fn)
        nodes = np.unique(faces)
        n = acc[nodes] / np.maximum(np.linalg.norm(acc[nodes], axis=1, keepdims=True), 1e-300)
        radial = P[nodes] - centre
        radial[:, 2] = 0.0
        if np.sum(n * radial) < 0:  # outward from the cavity, whichever way the set's faces turn
            n = -n
        out.append((nodes, n))
    (ne, nrm_e), (np_, nrm_p) = out
    de, ie = cKDTree(P[ne]).query(P)
    dp, ip = cKDTree(P[np_]).query(P)
    t = de / np.maximum(de + dp, 1e-300)
    d = (1.0 - t)[:, None] * nrm_e[ie] + t[:, None] * nrm_p[ip]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    top, depth = P[:, 2].max(), max(float(np.ptp(P[:, 2])), 1e-9)
    w = np.clip((top - P[:, 2]) / (taper * depth), 0.0, 1.0)
    B = np.stack([(w * (1.0 - t))[:, None] * d, (w * t)[:, None] * d], axis=-1)
    B[np.asarray(fixed, np.int64)] = 0.0
    return B


def _q(s):
    """``2 (s − log(1 + s)) / s²`` for s > −1 (1 at s = 0), with a series where the quotient loses digits."""
    small = jnp.abs(s) < 1e-3
    ss = jnp.where(small, 0.5, s)
    exact = 2.0 * (ss - jnp.log1p(ss)) / ss**2
    series = 1.0 - 2.0 * s / 3.0 + s**2 / 2.0 - 2.0 * s**3 / 5.0
    return jnp.where(small, series, exact)


def deviance_residuals(y, mu):
    """Signed square roots of the Poisson deviance (module docstring): ``r² = 2 (y log(y/μ) − (y − μ))``,
    ``sign r = sign(y − μ)``; y ≥ 0 counts, μ > 0 their expectations (same shape).

    Written as ``(y − μ) √(q(μ/y − 1) / y)`` with q smooth (:func:`_q`), so the residual and its
    derivatives are finite at y = μ; at y = 0 it is ``−√(2μ)``."""
    pos = y > 0
    yy = jnp.where(pos, y, 1.0)
    s = jnp.where(pos, mu / yy - 1.0, 0.0)
    r_pos = (y - mu) * jnp.sqrt(_q(s) / yy)
    r_zero = -jnp.sqrt(2.0 * jnp.where(pos, 1.0, mu))
    return jnp.where(pos, r_pos, r_zero)


class CountsData(NamedTuple):
    """The traced data of the counts loss: ``counts (G, X, Y, Z)`` the compared gates' voxels (the
    cropped grid), and ``prior = (mean, weight)``: Gaussian priors on the beat's log nuisances as
    the rows ``weight · (z_k − mean)`` (weight = 1 / prior sd: the deviance has unit dispersion)."""

    counts: jax.Array
    prior: tuple


def _gate_support(W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(index (G, S), weight (G, S))``: the saves each gate's row of ``W (G, T)`` weights (padded
    with weight 0), so that a gate's image is the sum of S sub-gate images."""
    rows = [np.flatnonzero(np.abs(w) > 0) for w in W]
    S = max(len(r) for r in rows)
    idx = np.zeros((len(W), S), np.int32)
    wt = np.zeros((len(W), S))
    for g, r in enumerate(rows):
        idx[g, :len(r)] = r
        wt[g, :len(r)] = W[g, r]
    return idx, wt


@dataclasses.dataclass
class CountsModel:
    """The counts predicted by a cycle model (module docstring).

    Args:
        model: the beat (its mesh in the heart frame of ``axis``).
        study: the gated study (its grid; ``counts_per_ml`` and ``fwhm_mm`` from its meta when given).
        axis: the heart frame (world = ``axis.to_world(local)``).
        uptake: the uptake basis kind (:func:`uptake_basis`).
        fwhm: the PSF FWHM [mm] (default: the study's ``fwhm_mm``, else 10); ``fit_fwhm``: fitted too.
        margin: [mm] around the rest heart of the compared voxels.
        gate_average: each gate the mean of its window's images (else the image of the mean positions).
        frames: the compared gates (default all).
        wall: fit the ED wall's offsets too (:func:`wall_offset_basis`).

    Attributes: ``grid`` the compared (cropped) grid and ``crop`` its index slices into the study's
    images; ``projector``; ``names`` z's parameters; ``n_mech`` how many of them move the wall.
    """

    model: CycleModel
    study: Study
    axis: LVAxis
    uptake: str = "linear"
    fwhm: float | None = None
    fit_fwhm: bool = False
    margin: float = 25.0
    gate_average: bool = True
    frames: tuple | None = None
    wall: bool = False

    def __post_init__(self):
        spec = self.model.spec
        if spec.unloaded:
            raise StudyError("fit.loss = 'counts' does not take the unloaded reference yet (its host solve "
                             "and the projector's Jacobian are not joined): use forward.unloaded = false")
        meta = self.study.meta or {}
        F = int(self.study.images.shape[0])
        if F != spec.frames:
            raise StudyError(f"{self.study.source}: the study has {F} gates, the beat {spec.frames}")
        self.frames = tuple(range(F)) if self.frames is None else tuple(int(g) for g in self.frames)
        if any(not 0 <= g < F for g in self.frames):
            raise StudyError(f"{self.study.source}: gate indices must lie in 0..{F - 1}, got {self.frames}")
        self.fwhm = float(self.fwhm or meta.get("fwhm_mm") or 10.0)
        self.counts_per_ml = float(meta.get("counts_per_ml") or 1000.0)
        mesh = self.model.mesh
        self._R, self._c = np.asarray(self.axis.R, np.float64), np.asarray(self.axis.center, np.float64)
        world = self.axis.to_world(mesh.points)
        self.grid, self.crop = crop_grid(self.study.grid, world, self.margin)
        self.projector = Projector(mesh, self.grid, fwhm=self.fwhm)
        self.basis = uptake_basis(mesh, self.uptake)
        fixed = mesh.node_set("BASE") if "BASE" in mesh.node_sets else mesh.face_set_nodes("BASE")
        self._offsets = wall_offset_basis(mesh, fixed) if self.wall else None
        self.names = (NAMES + spec.nuisance_names + (WALL if self.wall else ()) + ("blood", "background")
                      + tuple(f"uptake_{k}" for k in range(self.basis.shape[1])) + (("fwhm",) if self.fit_fwhm else ()))
        self.n_mech = 4 + len(spec.nuisance_names) + (len(WALL) if self.wall else 0)
        #: the components of z that are values, not logs (the wall offsets [mm], the uptake's shape)
        self.linear = tuple(k for k, nm in enumerate(self.names) if nm in WALL)
        # each gate the mean of its window's saved images, or one image of the gate's mean positions
        self._sub_gates = bool(self.gate_average and self.model.weights is not None)
        W = np.asarray(self.model.weights, np.float64) if self._sub_gates else np.eye(spec.frames)
        self._support = _gate_support(W[list(self.frames)])
        self.rj = jax.jit(self._rj)
        self.residual = jax.jit(self._residual)
        self.residual.rj = self.rj  # the fit's Problem takes both compiled as they are

    # ---- data and starts ------------------------------------------------------------------------

    def data(self, prior_mean=None, prior_sd=None) -> CountsData:
        """The study's compared voxels (float64; finite and ≥ 0: :class:`~identify.spect.Study`
        checks them) and the nuisance priors (default: none)."""
        y = np.asarray(self.study.images, np.float64)[list(self.frames)][(slice(None), *self.crop)]
        n = len(self.model.spec.nuisance_names)
        mean = np.zeros(n) if prior_mean is None else np.log(np.asarray(prior_mean, np.float64))
        weight = np.zeros(n) if prior_sd is None else 1.0 / np.asarray(prior_sd, np.float64)
        return CountsData(jnp.asarray(y), (jnp.asarray(mean), jnp.asarray(weight)))

    def activity_start(self, data: CountsData) -> np.ndarray:
        """A start for the activity part of z from the compared counts alone: the background from the
        darkest voxels, the wall's level from the brightest (over a blur's loss of peak), the blood
        pool between them; uptake's other coefficients 0; the nominal FWHM."""
        y = np.asarray(data.counts, np.float64).mean(axis=0)
        k = self.counts_per_ml * self.grid.voxel_volume / 1000.0
        bg = max(float(np.percentile(y, 5)) / k, 1e-6)
        wall = max(float(np.percentile(y, 99.9)) / k / 0.6, 10 * bg)
        c = np.zeros(self.basis.shape[1])
        c[0] = math.log(wall)
        out = [math.log(1.5 * bg), math.log(bg), *c]
        return np.array(out + ([math.log(self.fwhm)] if self.fit_fwhm else []))

    # ---- the model ---------------------------------------------------------------------------------

    def activity(self, za) -> Activity:
        """The projector's :class:`Activity` of the activity part ``za`` of z."""
        K = self.basis.shape[1]
        dt = za.dtype
        u = jnp.exp(jnp.asarray(self.basis, dt) @ za[2:2 + K])
        fwhm = jnp.exp(za[2 + K]) if self.fit_fwhm else jnp.asarray(self.fwhm, dt)
        return Activity(u, jnp.exp(za[0]), jnp.exp(za[1]), fwhm, jnp.asarray(self.counts_per_ml, dt))

    def saves(self, zm):
        """``(T, N, 3)`` heart-frame positions at the beat's saves for the mechanical part ``zm`` of z;
        NaN when the beat failed."""
        n = len(self.model.spec.nuisance_names)
        theta = jnp.exp(zm[:4 + n])
        nuis = tuple(theta[4:]) if n else None
        res = self.model.run(Params(*theta[:4]), nuis, rest=self.rest(zm))
        return jnp.where(res.first_bad < 0, res.x, jnp.nan)

    def rest(self, zm):
        """The corrected end-diastolic positions ``(N, 3)`` [mm] of the mechanical part ``zm`` of z
        (``wall``; None without the correction)."""
        if self._offsets is None:
            return None
        n = 4 + len(self.model.spec.nuisance_names)
        X0 = jnp.asarray(self.model.mesh.points, zm.dtype)
        return X0 + jnp.einsum("nij,j->ni", jnp.asarray(self._offsets, zm.dtype), zm[n:n + len(WALL)])

    def expected(self, xs, za):
        """``(G, X, Y, Z)`` expected counts of the compared gates from the saves ``xs (T, N, 3)``."""
        pr = self.projector
        act = self.activity(za)
        if not self._sub_gates:
            xs = self.model.frames_of(xs)
        xw = xs @ jnp.asarray(self._R.T, xs.dtype) + jnp.asarray(self._c, xs.dtype)[None, None, :]
        idx, wt = (jnp.asarray(a) for a in self._support)

        def gate(iw):
            ii, ww = iw

            def add(fine, s):
                return fine + ww[s] * pr.splat(*pr.masses(xw[ii[s]], act)), None

            fine, _ = jax.lax.scan(add, jnp.zeros(pr.fine_shape, xw.dtype), jnp.arange(ii.shape[0]))
            return pr.blur_bin(fine, act)

        return jax.lax.map(gate, (idx, wt.astype(xw.dtype)))

    def values(self, z) -> np.ndarray:
        """The parameters of z in their own units: exp of the log components, the offsets [mm] as they are."""
        z = np.asarray(z, np.float64)
        v = np.exp(z)
        v[list(self.linear)] = z[list(self.linear)]
        return v

    def _split(self, z):
        return z[:self.n_mech], z[self.n_mech:]

    def _counts_residuals(self, xs, za, data: CountsData):
        return deviance_residuals(data.counts, self.expected(xs, za)).reshape(-1)

    def _residual(self, z, data: CountsData):
        zm, za = self._split(z)
        mean, weight = data.prior
        r = self._counts_residuals(self.saves(zm), za, data)
        return jnp.concatenate([r, weight * (zm[4:4 + mean.shape[0]] - mean)])

    def _rj(self, z, data: CountsData):
        zm, za = self._split(z)
        pm, pa = zm.shape[0], za.shape[0]
        # the beat's tangents for the mechanical parameters only
        xs, dxs = jax.vmap(lambda t: jax.jvp(self.saves, (zm,), (t,)), out_axes=(None, -1))(jnp.eye(pm, dtype=z.dtype))
        tx = jnp.concatenate([dxs, jnp.zeros(xs.shape + (pa,), xs.dtype)], axis=-1)
        ta = jnp.concatenate([jnp.zeros((pa, pm), z.dtype), jnp.eye(pa, dtype=z.dtype)], axis=1)

        def counts_r(x, a):
            return self._counts_residuals(x, a, data)

        r, J = jax.vmap(lambda u, v: jax.jvp(counts_r, (xs, za), (u, v)), in_axes=(-1, -1), out_axes=(None, -1))(tx, ta)
        mean, weight = data.prior
        n = mean.shape[0]
        rp = weight * (zm[4:4 + n] - mean)
        Jp = jnp.zeros((n, pm + pa), z.dtype).at[:, 4:4 + n].set(jnp.diag(weight))
        return jnp.concatenate([r, rp]), jnp.concatenate([J, Jp])

    def problem(self, data: CountsData) -> Problem:
        """An :class:`identify.fit.Problem` of these residuals (its Jacobian by :attr:`rj`)."""
        return Problem(self.residual_function(), data)

    def residual_function(self):
        """``fn(z, data) → r`` with ``fn.rj(z, data) → (r, J)`` (the two-part Jacobian of the module
        docstring): :attr:`residual` itself, compiled once per model and shared by its problems."""
        return self.residual


@dataclasses.dataclass
class CountsFit:
    """``best`` the estimate (its ``r`` ends with the prior rows), ``unc`` its Laplace
    :class:`~identify.fit.Uncertainty` (unit dispersion), ``names``, ``n_data`` the compared voxels,
    ``dispersion`` the deviance per degree of freedom, ``evaluations`` of (r, J)."""

    best: FitResult
    unc: Uncertainty
    names: tuple
    n_data: int
    dispersion: float
    evaluations: int


def fit_counts(cm: CountsModel, theta0, nuisance0=None, *, nuisance_sd: dict | None = None, max_iter: int = 30,
               max_step: float | None = 0.3, z0=None, progress=None) -> CountsFit:
    """Fit θ, the beat's nuisances and the activity to the study's counts (module docstring).

    ``theta0`` (λ, μ, φ, ψ) and ``nuisance0`` (the spec's by default: the priors' centres too) start
    the mechanics; the activity starts from :meth:`CountsModel.activity_start`; ``z0`` overrides the
    whole start.  ``nuisance_sd``: the nuisances' log prior sd (default T_max 1.0, R_p and C 0.5)."""
    spec = cm.model.spec
    sd = {**NUISANCE_SD, **(nuisance_sd or {})}
    nuis = spec.nuisance if nuisance0 is None else tuple(nuisance0)
    prior_sd = [sd[k] for k in spec.nuisance_names]
    data = cm.data(nuis if spec.nuisance_names else None, prior_sd if spec.nuisance_names else None)
    if z0 is None:
        z0 = np.concatenate([np.log(np.asarray(theta0, np.float64)), np.log(np.asarray(nuis, np.float64)),
                             np.zeros(len(WALL) if cm.wall else 0), cm.activity_start(data)])
    problem = cm.problem(data)
    best = levenberg_marquardt(problem, z0, max_iter=max_iter, max_step=max_step,
                               progress=None if progress is None else (lambda it, loss, z: progress(0, it, loss, z)))
    if best.r is None:
        raise FloatingPointError(f"fit.loss = 'counts': {best.reason} (θ, nuisances = "
                                 f"{np.round(cm.values(z0[:cm.n_mech]), 6).tolist()}); start elsewhere (fit.initial)")
    n_prior = len(spec.nuisance_names)
    n_data = int(best.r.size - n_prior)
    dispersion = float(best.r[:n_data] @ best.r[:n_data] / max(n_data - best.z.size, 1))
    unc = laplace(best.z, best.r, best.J, names=cm.names, sigma=1.0, scale_sd=pressure_scale_sd(spec))
    for k in cm.linear:  # a value [mm], not a log: its interval is z ± 1.96 se
        unc.ci95[cm.names[k]] = (float(best.z[k] - 1.96 * unc.se[k]), float(best.z[k] + 1.96 * unc.se[k]))
    unc.statements.extend(prior_statements(unc, spec.nuisance_names, prior_sd, best.z, np.log(nuis)))
    unc.statements.extend(beat_statements(spec))
    unc.statements.append(
        f"The intervals come from the counts' Fisher information (Poisson, unit dispersion); the deviance per "
        f"degree of freedom is {dispersion:.3g} (1 when the model explains the counts to their noise"
        + ("" if dispersion < 1.2 else "; above it, the model misses the images by more than their noise and the "
           "intervals are too narrow by about its square root") + ").")
    return CountsFit(best, unc, cm.names, n_data, dispersion, problem.evaluations)
