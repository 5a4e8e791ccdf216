"""The fit of a cycle model to an observation: θ and the beat's nuisances, then their uncertainty.

One function, :func:`fit_cycle`, does what ``identify fit`` and the coverage study both need:

1. **The estimate.** ``z = log (λ, μ, φ, ψ)``, with the active beat's ``log (T_max, R_p, C)``
   appended (:attr:`identify.observe.CycleSpec.nuisance_names`), minimises ``½‖r‖²`` with r the
   surface residuals of :func:`identify.observe.residual_function` — and, for the nuisances, the
   rows of log-normal priors ``σ (z_k − m_k)/sd_k`` about the spec's values ``m`` (population values;
   they are also the start), so that ``½‖r‖²/σ²`` is the negative log posterior. The Windkessel's R
   and C are seen only weakly through the wall's motion (0.1 mm per e-fold on a small LV, against
   1–3 mm for θ and T_max), and without a prior a Levenberg–Marquardt step carries them to a
   vanishing afterload where the pressure no longer anchors the scale and every stress drifts
   together. The first pass weights the priors with ``prior_sigma``; the second re-weights them with
   the residuals' own standard deviation and correlation inflation and polishes to that posterior's
   mode (one compiled function: the weights are data).
2. **The uncertainty.** :func:`identify.fit.laplace` at the mode, the covariance widened for the
   residuals' measured correlation (:func:`identify.observe.correlation_inflation`), and, for the
   active beat, the pressure scale's log variance ``pressure_sd²`` added along
   :data:`identify.fit.SCALING` — every stress of the model scales with the given pressures, so the
   images fix θ / p and only the pressure fixes the scale. Plain statements say which nuisances
   are set by their priors and what the images determine.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from heartfem.circulation import MMHG

from .fit import NAMES, SYMBOLS, FitResult, Problem, Uncertainty, laplace, levenberg_marquardt, multistart, spread_starts
from .observe import CycleModel, Observation, correlation_inflation, residual_function

__all__ = ["CycleFit", "NUISANCE_SD", "beat_statements", "prior_statements", "pressure_scale_sd", "fit_cycle", "nuisance_of"]


#: the log sd of the beat's nuisance priors when the caller gives none (T_max, then the Windkessel's R_p, C)
NUISANCE_SD = {"t_max": 1.0, "R_p": 0.5, "C": 0.5}


def pressure_scale_sd(spec) -> float:
    """The log sd of the pressure scale every stress of ``spec``'s beat is relative to: the active
    beat's ``pressure_sd``; 0 for the suction (its amplitude is given)."""
    return spec.pressure_sd if spec.load == "active" else 0.0


def nuisance_of(z) -> tuple | None:
    """The beat's fitted nuisances ``exp(z[4:])`` (the active beat's T_max, R_p, C) of a log-parameter
    vector, or None when z holds θ only (the suction)."""
    return tuple(float(v) for v in np.exp(np.asarray(z, np.float64)[4:])) or None


@dataclasses.dataclass
class CycleFit:
    """``best`` the estimate (:class:`identify.fit.FitResult`; its ``r`` ends with the prior rows),
    ``unc`` its :class:`~identify.fit.Uncertainty`, ``names`` z's parameters, ``inflation`` and
    ``correlation`` (the residuals' measured correlation), ``n_data`` the number of surface
    residuals, ``polished`` whether the re-weighted second pass ran, ``evaluations`` the (r, J)
    evaluations of both passes."""

    best: FitResult
    unc: Uncertainty
    names: tuple
    inflation: float
    correlation: dict
    n_data: int
    polished: bool
    evaluations: int


def prior_statements(unc: Uncertainty, names, prior_sd, z=None, centre=None, first: int = 4) -> list[str]:
    """Statements on the nuisances ``names`` (z components from ``first``): one whose estimate lies
    more than 3 prior sd from its prior's ``centre`` (log) was pulled there by the images against
    the prior — a sign that the model misses them, not a measurement; else one whose posterior sd
    is more than 0.7 of its prior's ``prior_sd``: the images say little about it."""
    out = []
    for j, k in enumerate(names):
        far = None if z is None else (float(z[first + j]) - float(centre[j])) / prior_sd[j]
        if far is not None and abs(far) > 3.0:
            out.append(f"{SYMBOLS[k]} lies {abs(far):.1f} prior sd {'above' if far > 0 else 'below'} its prior's centre "
                       f"(×{math.exp(far * prior_sd[j]):.3g}): the images pull it there against the prior, which "
                       "signals a model that misses them (mesh, fibres, circulation) — read every estimate of this "
                       "fit with that in mind.")
            continue
        ratio = unc.se[first + j] / prior_sd[j]
        if ratio > 0.7:
            out.append(f"{SYMBOLS[k]} is set mostly by its prior (posterior sd {ratio:.2f} of the prior's "
                       f"{prior_sd[j]:.2g} in log): the images say little about it.")
    return out


def beat_statements(spec) -> list[str]:
    """Plain words on what a fit of the beat ``spec`` (:class:`identify.observe.CycleSpec`) can know
    from images alone: the pressure scale (active beat) or the given suction, and whether the
    end-diastolic mesh was taken as stress-free or unloaded."""
    scale_sd = pressure_scale_sd(spec)
    if spec.load != "active":
        return ["What the images determine: θ / p_sys (the suction's amplitude is given, not measured); every "
                "stiffness printed is scaled by it."]
    out = ["What the images determine: the motion fixes every stress relative to the cavity pressure (θ, T_max and "
           "R_p over p, C times p); the pressure alone sets their absolute scale, and its uncertainty "
           f"({100 * scale_sd:.0f} % log-sd, forward.pressure_sd) is in every interval."]
    if spec.unloaded:
        out.append(f"The end-diastolic mesh is the wall loaded by EDP = {spec.edp / MMHG:.3g} mmHg (forward.edp): its "
                   "stress-free reference is recomputed for every θ.")
    else:
        out.append("The end-diastolic mesh is taken as stress-free (forward.unloaded = false): the wall stress of the "
                   "filling pressure is neglected (on the built-in patient it moves the gated surfaces 0.46 mm RMS, "
                   "docs/identify.md).")
    return out


def fit_cycle(model: CycleModel, obs: Observation, theta0, *, method: str = "lm", starts: int = 1,
              spread: float = 2.0, max_iter: int = 30, max_step: float | None = 0.3, huber: float | None = None,
              correlated: bool = True, nuisance_sd: dict | None = None, prior_sigma: float = 8.0,
              nuisance0=None, progress=None, on_start=None, on_stage=None) -> CycleFit:
    """Fit ``model`` to ``obs`` from ``theta0`` = (λ, μ, φ, ψ) (module docstring).

    ``nuisance0``: the nuisances' start and prior centres (default: the spec's values).
    ``nuisance_sd``: the log sd of each nuisance's prior (default T_max 1.0, R_p and C 0.5);
    ``progress(k, it, loss, z)``, ``on_start(k, z0)``: multistart's callbacks; ``on_stage(name)``
    after each pass ("fit", "polish").
    """
    spec = model.spec
    names = NAMES + spec.nuisance_names
    sd = {**NUISANCE_SD, **(nuisance_sd or {})}
    z0 = np.log([*np.asarray(theta0, np.float64), *(spec.nuisance if nuisance0 is None else nuisance0)])
    fn = residual_function(model, huber)
    n_prior = len(spec.nuisance_names)
    prior_sd = np.array([sd[k] for k in spec.nuisance_names])

    def data(sigma):  # the observation, with the nuisances' priors weighted for a residual sd σ [mm]
        return obs if not n_prior else (obs, (jnp.asarray(z0[4:]), jnp.asarray(sigma / prior_sd)))

    lm_options = {"max_step": max_step} if method == "lm" else {}
    first = Problem(fn, data(prior_sigma))
    best = multistart(first, spread_starts(z0, starts, spread), method, progress=progress,
                      on_start=on_start, max_iter=max_iter, **lm_options)
    evaluations = first.evaluations
    if on_stage is not None:
        on_stage("fit")

    def spread_of(res):  # the surface residuals' sd and correlation inflation
        r = res.r[:res.r.size - n_prior]
        s = float(np.sqrt(r @ r / max(r.size - res.z.size, 1)))
        return (s, *(correlation_inflation(r, model, len(obs.frames)) if correlated else (1.0, {})))

    sigma, infl, corr = spread_of(best)
    if n_prior:
        second = Problem(fn, data(sigma * math.sqrt(infl)))
        polish = levenberg_marquardt(second, best.z, max_iter=max_iter, **lm_options)
        evaluations += second.evaluations
        best = dataclasses.replace(polish, runs=best.runs, history=best.history + polish.history[1:],
                                   iterations=best.iterations + polish.iterations, start=best.start)
        sigma, infl, corr = spread_of(best)
        if on_stage is not None:
            on_stage("polish")
    unc = laplace(best.z, best.r, best.J, names=names, inflation=infl, scale_sd=pressure_scale_sd(spec), sigma=sigma)
    unc.statements.extend(prior_statements(unc, spec.nuisance_names, prior_sd, best.z, z0[4:]))
    unc.statements.extend(beat_statements(spec))
    unc.statements.append(
        f"The intervals are statistical: the residuals' measured correlation widens them ×{math.sqrt(infl):.2g}; "
        "they do not include the bias of the model itself (mesh resolution, time step, reconstructed surfaces).")
    return CycleFit(best, unc, names, float(infl), corr, int(best.r.size - n_prior), bool(n_prior), evaluations)
