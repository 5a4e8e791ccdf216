"""Fitting θ = (λ, μ, φ, ψ) to observed surfaces, and the uncertainty of the estimate.

Parametrisation: z = log θ (positivity; the four parameters span four decades, and a step in z
is a relative change). Every path minimises ``L(z) = ½ ‖r(z)‖²`` with r the residual vector of
:func:`identify.observe.residuals`.

* :func:`levenberg_marquardt` — the default. The residual Jacobian ``J = ∂r/∂z`` comes from
  ``jax.jacfwd`` (four tangents through the implicit steps, no stored trajectory); each trial
  point costs one evaluation of (r, J). Marquardt's scaling ``diag(JᵀJ)``, Nielsen's damping
  update; a trial whose simulation fails (no convergence, inverted element) is rejected and
  the damping raised.
* :func:`lbfgs` — optax L-BFGS with its zoom (strong-Wolfe) line search; :func:`adam` — optax
  Adam. Their gradient ``Jᵀr`` is the same forward-mode product (a ``custom_vjp`` on the loss).
* :func:`multistart` — runs a method from a spread of initial guesses and keeps the best.
* :func:`laplace` — the Laplace approximation at the optimum: ``Cov(z) = s² (JᵀJ)⁻¹`` with
  ``s² = ‖r‖² / (n − 4)``, standard errors, 95 % intervals (in z, mapped to θ: asymmetric),
  correlations, the condition number of the scaled ``JᵀJ``, its weakest direction, and plain
  statements of what the data determine. Its assumption — independent residuals of equal
  variance — is optimistic for surfaces reconstructed from a blurred image (neighbouring
  residuals share the reconstruction's errors); ``inflation`` scales the covariance for that
  (:func:`identify.observe.correlation_inflation` measures it from the residuals), and
  experiments/identify_coverage.py measures how often the intervals cover the truth. No
  interval here includes the bias of the model itself (mesh, time step, surfaces).

Every optimiser returns a :class:`FitResult` with the reason it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

NAMES = ("lam", "mu", "phi", "psi")
SYMBOLS = {"lam": "λ", "mu": "μ", "phi": "φ", "psi": "ψ", "t_max": "T_max", "R_p": "R_p", "C": "C"}
#: how each parameter scales with the pressures (stress: +1, compliance: −1): a pressure scale
#: off by a factor s moves the best fit of log θ by ``SCALING[name] · log s`` (identify.observe.CycleModel)
SCALING = {"lam": 1.0, "mu": 1.0, "phi": 1.0, "psi": 1.0, "t_max": 1.0, "R_p": 1.0, "C": -1.0}

__all__ = ["NAMES", "SYMBOLS", "SCALING", "Problem", "jittable", "FitResult", "Uncertainty", "levenberg_marquardt", "lbfgs", "adam", "multistart",
           "laplace", "spread_starts", "fit_cohort", "stack_data", "optax_minimize"]


class Problem:
    """Residuals of a log-parameter vector z (p,): ``residual(z)``, ``residual_and_jacobian(z)``
    (jitted) and the scalar ``loss(z)`` whose reverse-mode gradient is the forward-mode ``Jᵀr``.

    ``fn(z, data) → r`` is a traced residual function (with ``fn.rj(z, data) → (r, J)`` when it
    has its own Jacobian; else ``J`` by forward mode over every component of z); ``data`` (a pytree of arrays, e.g. an
    :class:`identify.observe.Observation`) is a traced argument, so problems that differ only in
    their data values share one compiled function.
    """

    def __init__(self, fn: Callable, data=None):
        self.fn, self.data = fn, data
        jr, jrj = _jit_r(fn), _jit_rj(fn)
        self.residual = lambda z: jr(jnp.asarray(z), data)
        self.residual_and_jacobian = lambda z: jrj(jnp.asarray(z), data)

        @jax.custom_vjp
        def loss(z):
            r = jr(z, data)
            return 0.5 * jnp.sum(r**2)

        def loss_fwd(z):
            r, J = jrj(z, data)
            return 0.5 * jnp.sum(r**2), J.T @ r

        loss.defvjp(loss_fwd, lambda g, gr: (g * gr,))
        self.loss = loss
        self.evaluations = 0

    def rj(self, z):
        """(r, J) as float64 numpy arrays; (None, None) when the simulation failed."""
        self.evaluations += 1
        r, J = self.residual_and_jacobian(z)
        r, J = np.asarray(r, np.float64), np.asarray(J, np.float64)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return None, None
        return r, J


def jittable(fn) -> bool:
    """Whether a residual function may be traced whole under ``jax.jit`` (``fn.jittable``, default
    True): one that solves on the host inside (the unloaded reference of
    :class:`identify.observe.CycleModel`) is differentiated by ``jax.jvp`` outside a jit, its traced
    parts jitted by itself."""
    return bool(getattr(fn, "jittable", True))


def _refuse_host(fn, what: str):
    if not jittable(fn):
        raise ValueError(f"{what}: this residual function solves on the host (an unloaded reference) and "
                         "cannot be batched or jitted whole; use levenberg_marquardt")


def _jitted(fn) -> bool:
    """Whether ``fn`` is a ``jax.jit`` function already (jitting it again would compile it again)."""
    return callable(getattr(fn, "lower", None))


@functools.lru_cache(maxsize=4)  # a compiled cycle holds its mesh: keep a few
def _jit_r(fn):
    if _jitted(fn):  # compiled already (identify.counts): its executables are shared, not compiled again
        return fn
    r = lambda z, data: fn(z, data=data)  # noqa: E731
    return jax.jit(r) if jittable(fn) else r


@functools.lru_cache(maxsize=4)  # a compiled cycle holds its mesh: keep a few
def _jit_rj(fn):
    own = getattr(fn, "rj", None)  # a residual function that knows a cheaper Jacobian (identify.counts)
    if own is not None:
        return jax.jit(own) if jittable(fn) and not _jitted(own) else own

    def rj(z, data):
        push = lambda t: jax.jvp(lambda y: fn(y, data=data), (z,), (t,))  # noqa: E731
        return jax.vmap(push, out_axes=(None, -1))(jnp.eye(z.shape[0], dtype=z.dtype))

    return jax.jit(rj) if jittable(fn) else rj


@dataclasses.dataclass
class FitResult:
    """``z`` the estimate (log θ), ``loss`` ½‖r‖², ``reason`` why it stopped, ``iterations``,
    ``history`` (loss after each iteration), ``start`` (initial z), ``r``/``J`` at the estimate,
    ``seconds``, ``method``, and for multi-start the other runs in ``runs``."""

    z: np.ndarray
    loss: float
    reason: str
    iterations: int
    history: list
    start: np.ndarray
    r: np.ndarray | None
    J: np.ndarray | None
    seconds: float
    method: str
    converged: bool = True
    runs: list = dataclasses.field(default_factory=list)

    @property
    def theta(self) -> np.ndarray:
        return np.exp(self.z)


def levenberg_marquardt(problem: Problem, z0, *, max_iter: int = 30, gtol: float = 1e-9, xtol: float = 1e-6,
                        ftol: float = 1e-10, stat_tol: float | None = 0.05, damping: float = 1e-3,
                        max_step: float | None = None, progress=None) -> FitResult:
    """Levenberg–Marquardt in z (module docstring).

    Stops when the scaled gradient ``max |Jᵀr| / (‖r‖ ‖J_k‖)`` ≤ gtol ("gradient"), the step
    ``max |Δz|`` ≤ xtol ("step": a relative change of θ below xtol), every component of the
    Gauss–Newton step from an accepted point is below ``stat_tol`` times its standard error ``s √((JᵀJ)⁻¹)_kk`` with
    ``s² = ‖r‖²/(n − p)`` ("step below stat_tol of the standard errors": further iterations
    would move θ by a negligible fraction of its uncertainty; None: off), the relative decrease of
    the loss over an accepted step ≤ ftol ("loss"), or after ``max_iter`` iterations ("max_iter").
    ``max_step``: a trial step longer than this in any component (a factor e^max_step of a
    parameter) is shortened to it — a trust region in log space, so one step cannot carry a weakly
    seen parameter (a Windkessel's R or C) into a regime where the model degenerates.
    """
    tic = time.perf_counter()
    z = np.asarray(z0, np.float64)
    r, J = problem.rj(z)
    if r is None:
        return FitResult(z, math.inf, "the simulation fails at the initial guess", 0, [], z.copy(), None, None,
                         time.perf_counter() - tic, "lm", converged=False)
    loss = 0.5 * float(r @ r)
    history = [loss]
    mu, nu = None, 2.0
    reason, converged, it = "max_iter", False, 0
    for it in range(1, max_iter + 1):
        A, g = J.T @ J, J.T @ r
        D = np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-300))
        if mu is None:
            mu = damping * D.max()
        scale = np.linalg.norm(r) * np.sqrt(D) + 1e-300
        if np.max(np.abs(g) / scale) <= gtol:
            reason, converged = "gradient", True
            break
        while True:
            dz = np.linalg.solve(A + mu * np.diag(D), -g)
            if max_step is not None and np.max(np.abs(dz)) > max_step:
                dz = dz * (max_step / np.max(np.abs(dz)))
            z_new = z + dz
            r_new, J_new = problem.rj(z_new)
            loss_new = math.inf if r_new is None else 0.5 * float(r_new @ r_new)
            predicted = -(g @ dz) - 0.5 * dz @ A @ dz
            rho = (loss - loss_new) / predicted if predicted > 0 else -1.0
            if np.isfinite(loss_new) and rho > 0:
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            mu *= nu
            nu *= 2.0
            if np.max(np.abs(dz)) <= xtol or mu > 1e20:
                break
        if not np.isfinite(loss_new) or rho <= 0:
            reason, converged = ("step" if np.max(np.abs(dz)) <= xtol else "no decrease possible"), \
                np.max(np.abs(dz)) <= xtol
            break
        rel = (loss - loss_new) / max(loss, 1e-300)
        z, r, J, loss = z_new, r_new, J_new, loss_new
        history.append(loss)
        if progress is not None:
            progress(it, loss, z)
        if np.max(np.abs(dz)) <= xtol:
            reason, converged = "step", True
            break
        if stat_tol is not None:
            # the distance to the optimum is the undamped Gauss–Newton step from here (a damped or
            # capped step is short because of the damping, not because the optimum is near)
            s2 = float(r @ r) / max(r.size - z.size, 1)
            live = np.abs(J).max(axis=0) > 0  # parameters the residuals do not see cannot stop it
            Ai = np.linalg.pinv(J[:, live].T @ J[:, live])
            se = np.sqrt(np.maximum(np.diag(Ai) * s2, 0.0))
            gn = -Ai @ (J[:, live].T @ r)
            if live.any() and np.all(np.abs(gn) <= stat_tol * se):
                reason, converged = f"step below {stat_tol:g} of the standard errors", True
                break
        if rel <= ftol:
            reason, converged = "loss", True
            break
    return FitResult(z, loss, reason, it, history, np.asarray(z0, np.float64), r, J, time.perf_counter() - tic, "lm",
                     converged=converged)


def optax_minimize(loss: Callable, z0, opt, *, max_iter: int, gtol: float, linesearch: bool,
                   ftol: float | None = None, progress=None):
    """Minimise a scalar ``loss(z)`` with an optax transformation (``linesearch``: it takes the
    value, gradient and ``value_fn`` — optax's zoom line search); gradients by ``jax.grad``.

    Stops on ``max |∇L| ≤ gtol · L`` ("gradient"), a relative change of L ≤ ``ftol`` ("loss"), a
    non-finite trial ("the simulation failed at a trial point") or ``max_iter``. Returns
    ``(z, loss, iterations, reason, converged, history)``; ``z`` is None when L(z0) is not finite.
    """
    import optax

    z = jnp.asarray(z0, jnp.float64)
    state = opt.init(z)
    vg = jax.jit(jax.value_and_grad(loss))

    @jax.jit
    def update(z, state, value, grad):
        if linesearch:
            upd, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=loss)
        else:
            upd, state = opt.update(grad, state, z)
        return optax.apply_updates(z, upd), state

    value, grad = vg(z)
    if not np.isfinite(float(value)):
        return None, math.inf, 0, "the simulation fails at the initial guess", False, []
    history = [float(value)]
    reason, converged, it = "max_iter", False, 0
    for it in range(1, max_iter + 1):
        if np.max(np.abs(np.asarray(grad))) <= gtol * max(float(value), 1e-300):
            reason, converged = "gradient", True
            break
        z_new, state = update(z, state, value, grad)
        v_new, g_new = vg(z_new)
        if not np.isfinite(float(v_new)):
            reason = "the simulation failed at a trial point"
            break
        small = ftol is not None and abs(float(value) - float(v_new)) <= ftol * max(float(value), 1e-300)
        z, value, grad = z_new, v_new, g_new
        history.append(float(value))
        if progress is not None:
            progress(it, float(value), np.asarray(z))
        if small:
            reason, converged = "loss", True
            break
    return np.asarray(z, np.float64), float(value), it, reason, converged, history


def _optax_loop(problem, z0, opt, max_iter, gtol, use_linesearch, name, progress):
    _refuse_host(problem.fn, name)
    tic = time.perf_counter()
    z, value, it, reason, converged, history = optax_minimize(problem.loss, z0, opt, max_iter=max_iter, gtol=gtol,
                                                              linesearch=use_linesearch, progress=progress)
    if z is None:
        return FitResult(np.asarray(z0), math.inf, reason, 0, [], np.asarray(z0), None, None,
                         time.perf_counter() - tic, name, converged=False)
    r, J = problem.rj(z)
    return FitResult(z, value, reason, it, history, np.asarray(z0, np.float64), r, J, time.perf_counter() - tic, name,
                     converged=converged)


def lbfgs(problem: Problem, z0, *, max_iter: int = 60, gtol: float = 1e-7, memory: int = 10, progress=None) -> FitResult:
    """optax L-BFGS with the zoom line search; stops on ``max |∇L| ≤ gtol · L`` or ``max_iter``."""
    import optax

    opt = optax.lbfgs(memory_size=memory, linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=20))
    return _optax_loop(problem, z0, opt, max_iter, gtol, True, "lbfgs", progress)


def adam(problem: Problem, z0, *, learning_rate: float = 0.05, max_iter: int = 200, gtol: float = 1e-7,
         progress=None) -> FitResult:
    """optax Adam on z (a step of ``learning_rate`` is a ~5 % change of θ)."""
    import optax

    return _optax_loop(problem, z0, optax.adam(learning_rate), max_iter, gtol, False, "adam", progress)


METHODS = {"lm": levenberg_marquardt, "lbfgs": lbfgs, "adam": adam}


def spread_starts(z0, n: int, factor: float = 3.0) -> np.ndarray:
    """``n`` initial guesses: ``z0`` and points of a scrambled two-level design at ``log factor``
    from it (each parameter off by ``factor`` up or down), deterministic."""
    z0 = np.asarray(z0, np.float64)
    pts = [z0]
    signs = np.array([[1, -1, 1, -1], [-1, 1, -1, 1], [1, 1, -1, -1], [-1, -1, 1, 1], [1, -1, -1, 1],
                      [-1, 1, 1, -1], [1, 1, 1, 1], [-1, -1, -1, -1]], float)[:, : z0.size]
    for k in range(n - 1):
        pts.append(z0 + math.log(factor) * signs[k % len(signs)] * (1.0 if k < len(signs) else 0.5))
    return np.stack(pts)


def multistart(problem: Problem, starts: Sequence, method: str = "lm", progress=None, on_start=None,
               **options) -> FitResult:
    """Run ``method`` from each start; the lowest loss wins, the others are kept in ``runs``.
    ``on_start(k, z0)`` is called before start k (0-based), ``progress(k, it, loss, z)`` after each
    of its iterations."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
    runs = []
    for k, z0 in enumerate(starts):
        if on_start is not None:
            on_start(k, np.asarray(z0))
        cb = (lambda it, loss, z, k=k: progress(k, it, loss, z)) if progress is not None else None
        runs.append(METHODS[method](problem, z0, progress=cb, **options))
    ok = [r for r in runs if np.isfinite(r.loss)]
    if not ok:
        raise RuntimeError("every start failed: " + "; ".join(r.reason for r in runs))
    best = min(ok, key=lambda r: r.loss)
    best = dataclasses.replace(best, runs=runs)
    return best


# --------------------------------------------------------------------------------------------
# uncertainty
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Uncertainty:
    """Laplace approximation at the estimate (module docstring); all in z = log θ unless named θ.

    ``se`` (4,) standard errors of z, ``ci95`` {name: (lo, hi)} in θ (NaN bounds for an
    unidentified parameter), ``corr`` (4, 4), ``cond`` condition number of the scaled JᵀJ,
    ``weakest`` (4,) its weakest unit direction, ``sigma`` residual standard deviation [mm],
    ``inflation`` covariance factor for correlated residuals, ``identifiable`` {name: bool},
    ``statements`` plain-language findings."""

    se: np.ndarray
    ci95: dict
    corr: np.ndarray
    cond: float
    weakest: np.ndarray
    sigma: float
    inflation: float
    identifiable: dict
    statements: list
    names: tuple = NAMES

    def as_dict(self) -> dict:
        names = self.names
        return {"names": list(names), "se_log": dict(zip(names, self.se.tolist())),
                "ci95": {k: list(v) for k, v in self.ci95.items()}, "corr": self.corr.tolist(), "cond": self.cond,
                "weakest_direction": dict(zip(names, self.weakest.tolist())),
                "sigma_mm": self.sigma, "inflation": self.inflation, "identifiable": self.identifiable,
                "statements": self.statements}


def laplace(z, r, J, *, names: Sequence[str] = NAMES, inflation: float = 1.0, max_se: float = math.log(10.0) / 1.96,
            sigma: float | None = None, scale_sd: float = 0.0) -> Uncertainty:
    """Laplace approximation from the residuals ``r (n,)`` and Jacobian ``J (n, p)`` at ``z`` (p,).

    Args:
        inflation: covariance factor (≥ 1) for residuals that are not independent (e.g. the
            number of residuals per independent patch of a reconstructed surface).
        max_se: a parameter whose standard error in log space exceeds this (default: a 95 %
            interval wider than a factor 10 either way) is reported as not identified.
        sigma: the residual standard deviation if known; default the estimate ‖r‖ / √(n − p).
        scale_sd: the log standard deviation of the pressure scale the model was given (a cuff
            pressure): every stress of the model scales with it, so the images fix only θ / p and
            its uncertainty adds ``scale_sd² v vᵀ`` to Cov(z), v = :data:`SCALING` of ``names``.
    """
    z, r, J = (np.asarray(a, np.float64) for a in (z, r, J))
    n, p = J.shape
    s = float(np.sqrt(r @ r / max(n - p, 1))) if sigma is None else float(sigma)
    A = J.T @ J
    d = np.sqrt(np.maximum(np.diag(A), 0.0))
    dead = d <= 1e-12 * max(d.max(), 1e-300)
    ds = np.where(dead, 1.0, d)
    As = A / np.outer(ds, ds)
    w, V = np.linalg.eigh(As)
    cond = float(w[-1] / w[0]) if w[0] > 0 else math.inf
    weakest = V[:, 0] * np.sign(V[np.argmax(np.abs(V[:, 0])), 0])
    # covariance by the pseudo-inverse in scaled coordinates (dead directions: infinite)
    keep = w > 1e-14 * w[-1]
    cov_s = (V[:, keep] / w[keep]) @ V[:, keep].T
    cov = s**2 * inflation * cov_s / np.outer(ds, ds)
    if scale_sd > 0:
        v = np.array([SCALING.get(nm, 0.0) for nm in names])
        cov = cov + scale_sd**2 * np.outer(v, v)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if (~keep).any():  # a direction the data do not see: the parameters in it are unbounded
        for j in range(p):
            if np.abs(V[j, ~keep]).max() > 1e-3:
                se[j] = math.inf
    se[dead] = math.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)
    ident = {nm: bool(np.isfinite(se[j]) and se[j] <= max_se) for j, nm in enumerate(names)}
    ci = {}
    for j, nm in enumerate(names):
        if np.isfinite(se[j]):
            ci[nm] = (float(np.exp(z[j] - 1.96 * se[j])), float(np.exp(z[j] + 1.96 * se[j])))
        else:
            ci[nm] = (float("nan"), float("nan"))
    statements = []
    sym = [SYMBOLS.get(nm, nm) for nm in names]
    for j, nm in enumerate(names):
        if dead[j]:
            statements.append(f"{sym[j]} is not identifiable: the predicted motion does not depend on it.")
        elif not ident[nm]:
            statements.append(f"{sym[j]} is not identified by these data: its 95 % interval spans more than a factor "
                              f"{math.exp(1.96 * min(se[j], 50)):.3g} either way.")
    for i in range(p):
        for j in range(i + 1, p):
            c = corr[i, j]
            if np.isfinite(c) and abs(c) >= 0.9 and not (dead[i] or dead[j]):
                what = "their ratio" if c > 0 else "their product"
                other = "product" if c > 0 else "ratio"
                statements.append(f"{sym[i]} and {sym[j]} are correlated at {c:.2f}: {what} is determined better "
                                  f"than their {other}.")
    main = [f"{'+' if v > 0 else '−'}{abs(v):.2f} log {sym[k]}" for k, v in enumerate(weakest) if abs(v) >= 0.2]
    statements.append(f"Condition number of the scaled information matrix: {cond:.3g}; the least determined "
                      f"combination is {' '.join(main)}.")
    if all(ident.values()):
        count = "All four" if p == 4 else f"All {p}"
        statements.append(f"{count} parameters are identified (95 % intervals within a factor 10).")
    return Uncertainty(se, ci, corr, cond, weakest, s, float(inflation), ident, statements, tuple(names))


# --------------------------------------------------------------------------------------------
# cohorts: many studies of one mesh at once (vmap), sharded over devices (jax.sharding)
# --------------------------------------------------------------------------------------------


def stack_data(datas):
    """Stack same-shaped data pytrees (e.g. Observations) along a new leading axis."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *datas)


@functools.lru_cache(maxsize=4)
def _batched_rj(fn, mesh):
    _refuse_host(fn, "fit_cohort")

    def one(z, data):
        push = lambda t: jax.jvp(lambda y: fn(y, data=data), (z,), (t,))  # noqa: E731
        return jax.vmap(push, out_axes=(None, -1))(jnp.eye(z.shape[0], dtype=z.dtype))

    batched = jax.vmap(one)
    if mesh is None:
        return jax.jit(batched)
    spec = PartitionSpec(mesh.axis_names[0])
    # check_vma off: the chord matrix carried through the Newton loop starts replicated (a NaN
    # placeholder) and becomes per-shard, which the varying-axis type check would refuse
    return jax.jit(jax.shard_map(batched, mesh=mesh, in_specs=(spec, spec), out_specs=(spec, spec), check_vma=False))


def fit_cohort(fn: Callable, datas, z0, *, max_iter: int = 30, xtol: float = 1e-6, ftol: float = 1e-10,
               stat_tol: float | None = 0.05, damping: float = 1e-3, mesh=None) -> list[FitResult]:
    """Levenberg–Marquardt for a cohort: ``datas`` (a list of same-shaped data pytrees, e.g. the
    observations of many studies on one mesh), every member fitted at once.

    Each iteration evaluates (r, J) of all members in one ``vmap``-ped call — or, with ``mesh`` (a
    ``jax.sharding.Mesh`` with one batch axis), in one call sharded over its devices by
    ``jax.shard_map`` (the batch is padded to a multiple of the device count). Each member keeps
    its own damping and stopping rule (as :func:`levenberg_marquardt`, one trial per iteration);
    a member that has stopped is carried along unchanged. ``z0`` (p,) or (B, p) initial guesses.
    """
    tic = time.perf_counter()
    B = len(datas)
    data = stack_data(datas)
    z = np.broadcast_to(np.asarray(z0, np.float64), (B, np.shape(z0)[-1])).copy()
    pad = 0
    if mesh is not None:
        n_dev = mesh.devices.size
        pad = (-B) % n_dev
        if pad:
            data = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]), data)
    f = _batched_rj(fn, mesh)

    def evaluate(zb):
        zz = np.concatenate([zb, np.repeat(zb[-1:], pad, axis=0)]) if pad else zb
        r, J = f(jnp.asarray(zz), data)
        return np.array(r, np.float64)[:B], np.array(J, np.float64)[:B]

    r, J = evaluate(z)
    loss = 0.5 * np.einsum("bi,bi->b", r, r)
    ok = np.isfinite(loss)
    mu = np.full(B, np.nan)
    nu = np.full(B, 2.0)
    done = ~ok
    reason = ["the simulation fails at the initial guess" if not o else "max_iter" for o in ok]
    history = [[float(v)] if o else [] for v, o in zip(loss, ok)]
    iters = np.zeros(B, int)
    start = z.copy()
    for _ in range(max_iter):
        if done.all():
            break
        dz = np.zeros_like(z)
        pred = np.zeros(B)
        for b in np.flatnonzero(~done):
            A, g = J[b].T @ J[b], J[b].T @ r[b]
            D = np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-300))
            if np.isnan(mu[b]):
                mu[b] = damping * D.max()
            dz[b] = np.linalg.solve(A + mu[b] * np.diag(D), -g)
            pred[b] = -(g @ dz[b]) - 0.5 * dz[b] @ A @ dz[b]
        r_new, J_new = evaluate(z + dz)
        loss_new = 0.5 * np.einsum("bi,bi->b", r_new, r_new)
        for b in np.flatnonzero(~done):
            rho = (loss[b] - loss_new[b]) / pred[b] if pred[b] > 0 and np.isfinite(loss_new[b]) else -1.0
            step = float(np.max(np.abs(dz[b])))
            if rho > 0:
                rel = (loss[b] - loss_new[b]) / max(loss[b], 1e-300)
                z[b], r[b], J[b], loss[b] = z[b] + dz[b], r_new[b], J_new[b], loss_new[b]
                mu[b] *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu[b] = 2.0
                iters[b] += 1
                history[b].append(float(loss[b]))
                se = None
                if stat_tol is not None:
                    live = np.abs(J[b]).max(axis=0) > 0
                    s2 = float(r[b] @ r[b]) / max(r.shape[1] - z.shape[1], 1)
                    se = np.sqrt(np.maximum(np.diag(np.linalg.pinv(J[b][:, live].T @ J[b][:, live])) * s2, 0.0))
                if step <= xtol:
                    done[b], reason[b] = True, "step"
                elif se is not None and np.all(np.abs(dz[b][live]) <= stat_tol * se):
                    done[b], reason[b] = True, f"step below {stat_tol:g} of the standard errors"
                elif rel <= ftol:
                    done[b], reason[b] = True, "loss"
            else:
                mu[b] *= nu[b]
                nu[b] *= 2.0
                if step <= xtol or mu[b] > 1e20:
                    done[b], reason[b] = True, "step" if step <= xtol else "no decrease possible"
    seconds = time.perf_counter() - tic
    return [FitResult(z[b].copy(), float(loss[b]), reason[b], int(iters[b]), history[b], start[b], r[b], J[b], seconds,
                      "lm-cohort", converged=reason[b] not in ("max_iter", "no decrease possible")
                      and np.isfinite(loss[b])) for b in range(B)]
