"""Regional tissue parameters: θ per element from a few region values, fitted by reverse mode.

Where the regions come from in a SPECT study: a perfusion defect is where the wall takes up less
tracer. :func:`element_uptake` reads the wall uptake ``A`` that the PSF-aware profile fit of
:mod:`identify.surfaces` estimates on every ray (frame-averaged along each meridian), relative
to its median, and carries it to each tet of the wall mesh (inverse-distance weights of the
nearest mid-wall ray points); :func:`uptake_regions` thresholds it. The ridge weight is a
Gaussian prior: ``α = σ² f / sd²`` (σ the residual standard deviation, f the correlation
inflation, sd the prior standard deviation of each ``s``) makes ``½‖r‖² + ½α‖s‖²`` the negative
log posterior in units of σ² f, so the Laplace covariance of the extended residual
``(r, √α s)`` is the posterior's.

A region map ``regions (E,)`` (0 = the reference tissue, 1 … R the regions, e.g. the tets under a
perfusion defect) and the log-parameter vector ``z = (log λ, log μ, log φ, log ψ, s_1 … s_R)`` give
per-element parameters ``μ_e = μ · exp(s_{regions[e]})`` (``s_0 = 0``; ``field`` picks which
parameter varies). The loss is ``½‖r‖² + ½ α ‖s‖²`` — the ridge pulls each region towards the
reference tissue so that a region the data cannot see stays there — and its gradient comes from
``jax.grad`` through the implicit steps (heartfem.stepping.implicit: the transposed solves), with
``simulate(checkpoint=True)`` keeping memory to one state per gate. Reverse mode costs a few
forward simulations whatever the number of regions, which is what makes per-region (or
per-element) fields affordable.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from heartfem import Params

from .fit import NAMES, SYMBOLS, Problem, laplace, levenberg_marquardt, optax_minimize
from .observe import CycleModel, correlation_inflation, residuals, with_host_reference

__all__ = ["regional_params", "regional_loss", "regional_residual_function", "fit_regional", "region_map",
           "element_uptake", "uptake_regions", "prior_weight", "true_regions", "fit_defect"]


def region_map(mesh, masks) -> np.ndarray:
    """(E,) region index from a list of boolean (E,) masks (later masks win; 0 elsewhere)."""
    out = np.zeros(mesh.n_tets, np.int32)
    for k, m in enumerate(masks, start=1):
        out[np.asarray(m, bool)] = k
    return out


def regional_params(z, regions, field: str = "mu") -> Params:
    """Per-element :class:`Params` of ``z = (log θ (4), s (R))`` (module docstring)."""
    j = NAMES.index(field)
    s = jnp.concatenate([jnp.zeros(1, z.dtype), z[4:]])
    theta = [jnp.exp(z[i]) for i in range(4)]
    theta[j] = theta[j] * jnp.exp(s[jnp.asarray(regions)])
    return Params(*theta)


def regional_residual_function(model: CycleModel, regions, field: str = "mu", huber: float | None = None,
                               nuisance=None):
    """``fn(z, (obs, α)) → (r, √α s)``: the residuals of :func:`regional_params` against the
    observation ``obs`` with the ridge rows appended — the form :class:`identify.fit.Problem`
    takes (its ``jax.jacfwd`` Jacobian has 4 + R columns); α is data, so a new weight does not
    recompile; nor does asking again for the same model, regions, field and huber (one cached
    function, so :class:`identify.fit.Problem`'s compilation is reused)."""
    regions = np.asarray(regions, np.int32)
    nuisance = None if nuisance is None else tuple(float(v) for v in nuisance)  # the beat's, held at the homogeneous fit's
    key = (id(model), regions.tobytes(), field, huber, nuisance)
    hit = _RESIDUAL_FNS.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]

    def traced(z, data, reference=None):
        obs, alpha = data
        x = model.positions(regional_params(z, regions, field), nuisance, reference=reference)
        return jnp.concatenate([residuals(x, model, obs, huber), jnp.sqrt(alpha) * z[4:]])

    # an unloaded beat solves the reference of the regional θ on the host (identify.observe)
    fn = with_host_reference(model, traced, lambda z: regional_params(z, regions, field))
    if len(_RESIDUAL_FNS) >= 8:
        _RESIDUAL_FNS.pop(next(iter(_RESIDUAL_FNS)))
    _RESIDUAL_FNS[key] = (model, fn)
    return fn


_RESIDUAL_FNS: dict = {}


def regional_loss(model: CycleModel, regions, obs, alpha: float = 1.0, field: str = "mu",
                  huber: float | None = None, nuisance=None):
    """``loss(z)`` = ½‖r‖² + ½ α ‖s‖² [mm²] (module docstring), differentiable in reverse mode."""
    fn = regional_residual_function(model, regions, field, huber, nuisance)
    data = (obs, jnp.asarray(alpha, jnp.float64))

    def loss(z):
        return 0.5 * jnp.sum(fn(z, data) ** 2)

    return loss


def prior_weight(sigma: float, prior_sd: float, inflation: float = 1.0) -> float:
    """Ridge weight ``α = σ² f / sd²`` [mm²] of a Gaussian prior of standard deviation ``prior_sd``
    on each log-ratio s, for residuals of standard deviation ``sigma`` [mm] and inflation ``f``."""
    return float(sigma) ** 2 * float(inflation) / float(prior_sd) ** 2


def _per_vertex(grid: np.ndarray) -> np.ndarray:
    """A ray-grid field (rows + 1, n_phi) → one value per surface vertex (apex first)."""
    return np.concatenate([grid[:1, 0], grid[1:].ravel()])


def element_uptake(rec, axis, mesh, k: int = 4) -> np.ndarray:
    """(E,) relative wall uptake of each tet of ``mesh`` (module docstring).

    ``rec``: :class:`identify.surfaces.Reconstruction`; ``axis``: the heart frame of ``mesh``
    (:func:`identify.observe.heart_frame`); ``mesh`` in that frame's coordinates [mm]. The ray
    amplitudes ``A`` of every frame are resampled along each meridian onto frame 0's rows (by
    arc-length fraction from the apex: the rows of a frame span apex to valve plane), averaged
    over frames, divided by their median over the wall, and interpolated to the tet centroids
    from the ``k`` nearest frame-0 mid-wall ray points (inverse distance).
    """
    from scipy.spatial import cKDTree

    g0 = rec.frames[0].rays["A"]
    s0 = np.linspace(0.0, 1.0, g0.shape[0])
    acc = np.zeros_like(g0, dtype=np.float64)
    for fr in rec.frames:
        g = np.asarray(fr.rays["A"], np.float64)
        if g.shape[1] != g0.shape[1]:
            raise ValueError(f"frame rays have {g.shape[1]} meridians, frame 0 has {g0.shape[1]}")
        s = np.linspace(0.0, 1.0, g.shape[0])
        acc += np.stack([np.interp(s0, s, g[:, m]) for m in range(g.shape[1])], axis=1)
    a = _per_vertex(acc / len(rec.frames))
    med = float(np.median(a))
    if not med > 0:
        raise ValueError("the reconstruction's wall uptake has a non-positive median")
    f0 = rec.frames[0]
    mid = 0.5 * (np.asarray(f0.endo.vertices) + np.asarray(f0.epi.vertices))
    cw = axis.to_world(np.asarray(mesh.points)[np.asarray(mesh.tets)].mean(axis=1))
    d, i = cKDTree(mid).query(cw, k=k)
    w = 1.0 / np.maximum(d, 1e-9)
    return (a[i] * w).sum(axis=1) / w.sum(axis=1) / med


def uptake_regions(uptake, threshold: float = 0.8) -> np.ndarray:
    """(E,) region map from relative uptake: 1 (the defect) below ``threshold``, else 0."""
    u = np.asarray(uptake, np.float64)
    if not np.isfinite(u).all():
        raise ValueError("relative uptake holds non-finite values")
    return (u < threshold).astype(np.int32)


def fit_regional(model: CycleModel, regions, obs, z0, *, alpha: float = 1.0, field: str = "mu",
                 huber: float | None = None, max_iter: int = 100, gtol: float = 1e-6, ftol: float = 1e-12,
                 progress=None, nuisance=None):
    """Minimise :func:`regional_loss` with optax L-BFGS (zoom line search) on reverse-mode
    gradients (stopping rules of :func:`identify.fit.optax_minimize`); returns (z, loss,
    iterations, reason)."""
    import optax

    if model.spec.unloaded:
        raise ValueError("fit_regional: reverse mode under optax's jit cannot run the unloaded reference's host "
                         "solve; fit the regions by Levenberg–Marquardt (fit_defect(method='lm'))")
    loss = regional_loss(model, regions, obs, alpha, field, huber, nuisance)
    opt = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=20))
    z, value, it, reason, _, _ = optax_minimize(loss, z0, opt, max_iter=max_iter, gtol=gtol, linesearch=True,
                                                ftol=ftol, progress=progress)
    return (np.asarray(z0) if z is None else z), value, it, reason


def true_regions(truth, axis, mesh, field: str = "mu"):
    """The ground truth on the fit mesh: ((E,) bool, the defect's true ratio) from a synthetic
    study's :class:`~identify.spect.GroundTruth` — each tet takes the region of the truth's tet
    with the nearest rest centroid (world frame). The ratio is the defect's ``field`` over the
    healthy value (1 when the truth is homogeneous)."""
    from scipy.spatial import cKDTree

    j = NAMES.index(field)
    tc = np.asarray(truth.points)[np.asarray(truth.tets)].mean(axis=1)
    cw = axis.to_world(np.asarray(mesh.points)[np.asarray(mesh.tets)].mean(axis=1))
    nearest = cKDTree(tc).query(cw)[1]
    defect = np.asarray(truth.uptake) < 1.0
    ratio = 1.0
    if truth.element_params is not None:
        ep = np.asarray(truth.element_params)[:, j]
        healthy = float(np.asarray(truth.params)[j])
        if defect.any():
            ratio = float(np.median(ep[defect]) / healthy)
        defect = defect | ~np.isclose(ep, healthy, rtol=1e-12)
    return defect[nearest], ratio


def fit_defect(model: CycleModel, rec, axis, obs, z_hom, *, sigma: float, inflation: float = 1.0,
               threshold: float = 0.8, field: str = "mu", prior_sd: float = 1.0, method: str = "lm",
               huber: float | None = None, max_iter: int = 60, truth=None, regions=None, progress=None,
               nuisance=None) -> dict:
    """The defect's ``field`` ratio ``exp(s)`` from the study (module docstring): region from the
    images; a first ridge weight from the homogeneous fit (``z_hom`` (4,), its residual sd
    ``sigma`` [mm] and correlation ``inflation``); fitted from ``(z_hom, 0)`` by ``method`` —
    "lm" (jacfwd, 4 + 1 tangents) or "lbfgs" (reverse-mode gradients; give a
    ``CycleModel(checkpoint=True)``); the weight then re-set from the regional fit's own residual
    sd and correlation, Levenberg–Marquardt to that posterior's mode, and its Laplace covariance.
    Returns a JSON-able dict (the summary's ``regional`` entry); with ``truth`` it adds the true
    ratio and the region's Dice overlap.
    ``regions`` (E,) overrides the image-derived region map (e.g. the true one, as a reference)."""
    tic = time.perf_counter()
    if regions is None and rec is None:
        raise ValueError("fit_defect needs the reconstruction (for the uptake) or a region map")
    u = element_uptake(rec, axis, model.mesh) if rec is not None else None
    regions = uptake_regions(u, threshold) if regions is None else np.asarray(regions, np.int32)
    if regions.shape != (model.mesh.n_tets,) or regions.min() < 0 or regions.max() > 1:
        raise ValueError(f"regions must be (E,) = ({model.mesh.n_tets},) of 0 (healthy) and 1 (defect), got shape "
                         f"{regions.shape}")
    n_def = int(regions.sum())
    out = {"field": field, "threshold": threshold, "prior_sd": prior_sd, "method": method,
           "tets": {"defect": n_def, "total": int(regions.size)}}
    if u is not None:
        out["uptake"] = {"defect_mean": float(u[regions == 1].mean()) if n_def else None,
                         "healthy_mean": float(u[regions == 0].mean()) if n_def < regions.size else None}
    if truth is not None:
        true_def, true_ratio = true_regions(truth, axis, model.mesh, field)
        inter = float(np.sum(true_def & (regions == 1)))
        out["true_ratio"] = true_ratio
        out["true_regions"] = true_def.astype(int).tolist()
        out["dice"] = 2.0 * inter / max(float(true_def.sum() + n_def), 1.0)
    if n_def == 0 or n_def == regions.size:
        out["statements"] = [f"No defect region: {'no' if n_def == 0 else 'every'} tet has relative uptake below "
                             f"{threshold:g}; the tissue is fitted as homogeneous."]
        return out
    alpha = prior_weight(sigma, prior_sd, inflation)
    z0 = np.r_[np.asarray(z_hom, np.float64), 0.0]
    fn = regional_residual_function(model, regions, field, huber, nuisance)
    weight = lambda a: (obs, jnp.asarray(a, jnp.float64))  # noqa: E731
    if method == "lbfgs":
        z, _, it, reason = fit_regional(model, regions, obs, z0, alpha=alpha, field=field, huber=huber,
                                        max_iter=max_iter, ftol=1e-6, progress=progress, nuisance=nuisance)  # LM polishes
        r_ext = Problem(fn, weight(alpha)).residual_and_jacobian(z)[0]
    elif method == "lm":
        res = levenberg_marquardt(Problem(fn, weight(alpha)), z0, max_iter=max_iter)
        z, it, reason, r_ext = res.z, res.iterations, res.reason, res.r
    else:
        raise ValueError(f"method must be 'lbfgs' or 'lm', got {method!r}")
    # the prior's weight from the regional fit's own residuals (the homogeneous fit's include the
    # defect's misfit), then Levenberg–Marquardt from there: the posterior mode and its Laplace
    # covariance for that weight (jacfwd, 5 tangents; α is data: no recompilation)
    n_frames = int(np.asarray(obs.weights).size)
    r_data = np.asarray(r_ext)[:-1]
    infl1, corr_info = correlation_inflation(r_data, model, n_frames)
    sigma1 = float(np.sqrt(r_data @ r_data / max(r_data.size - 5, 1)))
    alpha1 = prior_weight(sigma1, prior_sd, infl1)
    res = levenberg_marquardt(Problem(fn, weight(alpha1)), z, max_iter=max_iter)
    z, value = res.z, res.loss
    name = f"{field}_ratio"
    unc = laplace(z, res.r, res.J, names=NAMES + (name,), inflation=infl1)
    out["polish"] = {"iterations": int(res.iterations), "reason": res.reason, "alpha": alpha1,
                     "alpha_first": alpha, "residual_correlation": corr_info}
    theta = np.exp(np.asarray(z, np.float64))
    out.update(estimate=dict(zip(NAMES + (name,), theta.tolist())), ci95={k: list(v) for k, v in unc.ci95.items()},
               loss=float(value), iterations=int(it), reason=reason, uncertainty=unc.as_dict(),
               seconds=time.perf_counter() - tic, regions=regions.tolist(),
               element_uptake=None if u is None else u.tolist(),
               centroids=np.asarray(model.mesh.points)[np.asarray(model.mesh.tets)].mean(axis=1).round(3).tolist())
    lo, hi = unc.ci95[name]
    sym = SYMBOLS[field]
    where = f"relative uptake below {threshold:g}" if u is not None else "a given region map"
    out["statements"] = [f"The defect ({n_def} of {regions.size} tets, {where}) has "
                         f"{sym} × {theta[4]:.3g} [{lo:.3g}, {hi:.3g}] of the healthy wall's (95 % posterior interval, "
                         f"prior sd {prior_sd:g} in log)."] + unc.statements
    return out
