"""Regional tissue parameters: θ per element from a few region values, fitted by reverse mode.

A region map ``regions (E,)`` (0 = the reference tissue, 1 … R the regions, e.g. the tets under a
perfusion defect) and the log-parameter vector ``z = (log λ, log μ, log φ, log ψ, s_1 … s_R)`` give
per-element parameters ``μ_e = μ · exp(s_{regions[e]})`` (``s_0 = 0``; ``field`` picks which
parameter varies). The loss is ``½‖r‖² + ½ α ‖s‖²`` — the ridge pulls each region towards the
reference tissue so that a region the data cannot see stays there — and its gradient comes from
``jax.grad`` through the implicit steps (heartfem.implicit: the transposed solves), with
``Implicit(checkpoint=True)`` keeping memory to one state per gate. Reverse mode costs a few
forward simulations whatever the number of regions, which is what makes per-region (or
per-element) fields affordable.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from heartfem.material import Params

from .observe import CycleModel, residuals

__all__ = ["regional_params", "regional_loss", "fit_regional", "region_map"]

_FIELDS = ("lam", "mu", "phi", "psi")


def region_map(mesh, masks) -> np.ndarray:
    """(E,) region index from a list of boolean (E,) masks (later masks win; 0 elsewhere)."""
    out = np.zeros(mesh.n_tets, np.int32)
    for k, m in enumerate(masks, start=1):
        out[np.asarray(m, bool)] = k
    return out


def regional_params(z, regions, field: str = "mu") -> Params:
    """Per-element :class:`Params` of ``z = (log θ (4), s (R))`` (module docstring)."""
    j = _FIELDS.index(field)
    s = jnp.concatenate([jnp.zeros(1, z.dtype), z[4:]])
    theta = [jnp.exp(z[i]) for i in range(4)]
    theta[j] = theta[j] * jnp.exp(s[jnp.asarray(regions)])
    return Params(*theta)


def regional_loss(model: CycleModel, regions, obs, alpha: float = 1.0, field: str = "mu"):
    """``loss(z)`` = ½‖r‖² + ½ α ‖s‖² [mm²] (module docstring), differentiable in reverse mode."""

    def loss(z):
        r = residuals(model.positions(regional_params(z, regions, field)), model, obs)
        return 0.5 * jnp.sum(r**2) + 0.5 * alpha * jnp.sum(z[4:] ** 2)

    return loss


def fit_regional(model: CycleModel, regions, obs, z0, *, alpha: float = 1.0, field: str = "mu",
                 max_iter: int = 100, gtol: float = 1e-6, progress=None):
    """Minimise :func:`regional_loss` with optax L-BFGS (zoom line search) on reverse-mode
    gradients; returns (z, loss, iterations, reason)."""
    import optax

    from .fit import optax_minimize

    loss = regional_loss(model, regions, obs, alpha, field)
    opt = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=20))
    z, value, it, reason, _, _ = optax_minimize(loss, z0, opt, max_iter=max_iter, gtol=gtol, linesearch=True,
                                                ftol=1e-12, progress=progress)
    return (np.asarray(z0) if z is None else z), value, it, reason
