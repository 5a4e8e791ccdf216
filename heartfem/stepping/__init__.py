"""Time stepping: one :class:`Integrator` protocol, one :func:`simulate` driver, one :class:`Trajectory`.

Modules (each owns one idea):

* :mod:`~heartfem.stepping.driver` — the protocol, the ``lax.scan`` driver, result codes;
* :mod:`~heartfem.stepping.explicit` — forward and symplectic Euler, the paper's filter (eq 11);
* :mod:`~heartfem.stepping.implicit` — BDF2 / chord-Newton with implicit-function derivatives;
* :mod:`~heartfem.stepping.ode` — the diffrax bridge (adaptive :func:`solve_ode`; fixed-step
  :class:`DiffraxStep` under the driver);
* :mod:`~heartfem.stepping.chunked` — a run in chunks (``heartfem run``), the numbers of one call;
* :mod:`~heartfem.stepping.static` — Newton for static equilibrium (no time);
* :mod:`~heartfem.stepping.sweeps` — batched Δt and θ sweeps (``vmap``, ``shard_map``).

:func:`get_integrator` resolves a scheme by name (:data:`INTEGRATORS`); ``heartfem run`` configs
and the experiments select every scheme that way.
"""

from __future__ import annotations

from .._compat import moved_names
from .driver import (
    EXPLICIT_STEP, INVERTED, NONFINITE, NOT_CONVERGED, OK, REASONS, ConvergenceError, Integrator, StabilityError,
    State, StepInfo, Trajectory, simulate,
)
from .averaging import gate_windows, window_means, window_weights
from .explicit import ForwardEuler, SemiImplicit, SymplecticEuler
from .implicit import BDF2, backward_euler

__all__ = [
    "Integrator", "State", "Trajectory", "simulate", "StabilityError", "ConvergenceError",
    "OK", "NONFINITE", "INVERTED", "NOT_CONVERGED", "REASONS", "StepInfo", "EXPLICIT_STEP",
    "ForwardEuler", "SymplecticEuler", "SemiImplicit", "BDF2", "backward_euler",
    "INTEGRATORS", "DIFFRAX_SCHEMES", "get_integrator",
    "gate_windows", "window_means", "window_weights",
]

#: scheme names → factories (``get_integrator(name)`` calls them with no arguments)
INTEGRATORS = {
    "forward_euler": ForwardEuler,
    "symplectic": SymplecticEuler,
    "semi_implicit": SemiImplicit,
    "bdf2": BDF2,
    "backward_euler": backward_euler,
}

#: fixed-step diffrax schemes, also selectable by name (:class:`heartfem.stepping.ode.DiffraxStep`)
DIFFRAX_SCHEMES = ("tsit5", "dopri5", "heun", "kvaerno5", "implicit_euler")


def get_integrator(spec) -> Integrator:
    """An integrator from an instance, a name in :data:`INTEGRATORS`, or a diffrax scheme name in
    :data:`DIFFRAX_SCHEMES`."""
    if isinstance(spec, Integrator):
        return spec
    if spec in INTEGRATORS:
        return INTEGRATORS[spec]()
    if spec in DIFFRAX_SCHEMES:
        from .ode import DiffraxStep  # diffrax is heavy to import: only for these schemes

        return DiffraxStep(spec)
    raise ValueError(f"unknown integrator {spec!r}; choose one of {sorted(INTEGRATORS) + list(DIFFRAX_SCHEMES)}")


# the Δt knowledge of the old heartfem.integrators lives in heartfem.stability now
__getattr__ = moved_names(__name__, {name: "heartfem.stability" for name in (
    "courant_dt", "top_eigenvalue", "filtered_omega2", "Spectrum", "damping_ratios", "forward_euler_limit",
    "FE_EXACT_MAX_DOFS")})

