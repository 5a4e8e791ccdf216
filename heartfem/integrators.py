"""Time integrators as small plug-in classes behind one driver (MODEL.md §4, STYLE.md).

Each integrator has ``prepare(model, params, dt) → aux`` (work done once per (θ, Δt), e.g. the
filter matrices) and ``step(model, state, params, dt, t, aux) → state``; Δt is always a traced
argument, so ``vmap`` over Δt and new values of Δt never recompile.

* :class:`ForwardEuler` — x and v both from the old state.  Unconditionally unstable for an
  undamped oscillator; here because the paper's "simple Euler explicit scheme" may mean it.
* :class:`SymplecticEuler` — ``v⁺ = v + Δt f(x,v)/m``, ``x⁺ = x + Δt v⁺``; stable up to
  ``Δt ω_max < 2``.
* :class:`SemiImplicit` — the paper's velocity filter (eq 11, Debunne et al. 2001):
  ``ṽ = vⁿ + Δt fⁿ/m``, ``vⁿ⁺¹ = (I − (Δt²/m) J)⁻¹ ṽ`` per node, ``xⁿ⁺¹ = xⁿ + Δt vⁿ⁺¹``, with J
  each node's own 3×3 block of ∂f/∂x at rest (``jax.jacfwd``, neighbours fixed), kept constant.
  ``damping_jacobian=True`` adds ``(Δt/m) ∂f_a/∂v_a`` to the filter.

:func:`courant_dt` is eq 10's bound ``Δt < l sqrt(ρ/(λ+2μ))``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .material import Params

__all__ = [
    "State",
    "Integrator",
    "ForwardEuler",
    "SymplecticEuler",
    "SemiImplicit",
    "courant_dt",
    "omega_max",
    "get_integrator",
    "INTEGRATORS",
]


class State(NamedTuple):
    """Simulation state: world positions ``x (N,3)`` and velocities ``v (N,3)``."""

    x: jnp.ndarray
    v: jnp.ndarray


def omega_max(mesh, params: Params, mass: np.ndarray, fixed: np.ndarray | None = None, K=None) -> float:
    """``sqrt(λ_max(M⁻¹K))`` at rest over free dofs: K = −∂f/∂x from :func:`force_jacobian`
    (or the given sparse K), M the lumped masses (N,), ``fixed`` an optional (N,3) mask of held
    components."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from .jacobian import force_jacobian

    if K is None:
        K = -force_jacobian(mesh, Params(params.lam, params.mu, 0.0, 0.0))
    m = np.repeat(np.asarray(mass, np.float64), 3)
    free = np.ones(m.size, bool) if fixed is None else ~np.asarray(fixed).reshape(-1)
    s = sp.diags(1.0 / np.sqrt(m[free]))
    A = (s @ K[free][:, free] @ s).tocsr()
    if A.shape[0] <= 3:
        lam_max = float(np.linalg.eigvalsh(A.toarray()).max())
    else:
        lam_max = float(spla.eigsh(A, k=1, which="LA", return_eigenvectors=False, tol=1e-6)[0])
    return float(np.sqrt(max(lam_max, 0.0)))


def courant_dt(mesh, params: Params, density: float = 1.0) -> float:
    """Eq 10's Courant bound ``l · sqrt(ρ / (λ + 2μ))``, l the smallest edge length of the mesh."""
    lam, mu = float(params.lam), float(params.mu)
    if not lam + 2 * mu > 0:
        raise ValueError(f"courant_dt needs λ + 2μ > 0, got λ={lam}, μ={mu}")
    return float(mesh.min_edge_length()) * float(np.sqrt(density / (lam + 2 * mu)))


class Integrator:
    """Abstract integrator; see the module docstring."""

    name: str = "abstract"
    #: multiple of the Courant Δt this scheme is expected to tolerate (used by the Δt check)
    courant_factor: float = 1.0

    def prepare(self, model, params, dt):
        return ()

    def step(self, model, state, params, dt, t, aux):  # pragma: no cover - abstract
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class ForwardEuler(Integrator):
    name: str = "forward_euler"

    def step(self, model, state, params, dt, t, aux):
        a = model.acceleration(state.x, state.v, params, t)
        return model.constrain(State(state.x + dt * state.v, state.v + dt * a), t + dt)


@dataclasses.dataclass(frozen=True)
class SymplecticEuler(Integrator):
    name: str = "symplectic"

    def step(self, model, state, params, dt, t, aux):
        v = state.v + dt * model.acceleration(state.x, state.v, params, t)
        return model.constrain(State(state.x + dt * v, v), t + dt)


def _solve3_filter(Minv, v):
    """``Minv (N,3,3) @ v (N,3)`` written out (nine fused multiply-adds per node)."""
    return jnp.stack([sum(Minv[:, i, j] * v[:, j] for j in range(3)) for i in range(3)], axis=-1)


@dataclasses.dataclass(frozen=True)
class SemiImplicit(Integrator):
    name: str = "semi_implicit"
    damping_jacobian: bool = False
    courant_factor: float = 2.0

    def prepare(self, model, params, dt):
        J = model.rest_blocks(params)  # (N,3,3) ∂f_a/∂x_a at rest
        m = model.disc.mass[:, None, None]
        A = jnp.eye(3, dtype=J.dtype)[None] - (dt * dt / m) * J
        if self.damping_jacobian and model.damping:
            A = A - (dt / m) * model.rest_blocks(params, wrt="v")
        return jnp.linalg.inv(A)

    def step(self, model, state, params, dt, t, aux):
        if aux is None or (isinstance(aux, tuple) and not aux):
            aux = self.prepare(model, params, dt)
        vt = state.v + dt * model.acceleration(state.x, state.v, params, t)
        v = _solve3_filter(aux, vt)
        return model.constrain(State(state.x + dt * v, v), t + dt)


INTEGRATORS = {
    "forward_euler": ForwardEuler,
    "symplectic": SymplecticEuler,
    "semi_implicit": SemiImplicit,
}


def get_integrator(spec) -> Integrator:
    """An integrator from an instance or a name in :data:`INTEGRATORS`."""
    if isinstance(spec, Integrator):
        return spec
    try:
        return INTEGRATORS[spec]()
    except KeyError:
        raise ValueError(f"unknown integrator {spec!r}; choose one of {sorted(INTEGRATORS)}") from None
