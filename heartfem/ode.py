"""Bridge to diffrax: any diffrax solver runs the same scene as the built-in integrators.

The scene's semi-discrete system is ``ẋ = v``, ``v̇ = f(x, v, t)/m`` (MODEL.md §4) with the fixed
nodes' rates zeroed; :func:`solve_ode` hands it to ``diffrax.diffeqsolve`` and returns the same
:class:`~heartfem.scene.Trajectory` as :func:`~heartfem.scene.simulate`, so results compare
frame by frame.  Typical uses:

* a high-accuracy reference: ``diffrax.Tsit5()`` with a tight ``PIDController``;
* a stiff/implicit solver: :func:`implicit_solver` (Kvaerno5 whose Newton iteration solves with
  GMRES, matrix-free through JVPs of the force — no assembled Jacobian).
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import lineax
import optimistix as optx

from .integrators import State
from .scene import Model, Trajectory

__all__ = ["solve_ode", "implicit_solver"]


def implicit_solver(kind: str = "kvaerno5", *, rtol: float = 1e-6, atol: float = 1e-9, gmres_restart: int = 40,
                    max_newton: int = 10):
    """An implicit diffrax solver whose Newton steps use GMRES (an iterative linear solve)."""
    gmres = lineax.GMRES(rtol=rtol, atol=atol, restart=gmres_restart, max_steps=20 * gmres_restart)
    # optimistix.Newton re-linearises each iteration through JVPs (matrix-free with GMRES);
    # diffrax's default VeryChord caches a linearised operator, which lineax's GMRES state
    # cannot hold.
    root = optx.Newton(rtol=rtol, atol=atol, linear_solver=gmres)
    classes = {"kvaerno3": diffrax.Kvaerno3, "kvaerno5": diffrax.Kvaerno5, "implicit_euler": diffrax.ImplicitEuler}
    try:
        cls = classes[kind]
    except KeyError:
        raise ValueError(f"unknown implicit solver {kind!r}; choose one of {sorted(classes)}") from None
    return cls(root_finder=root, root_find_max_steps=max_newton)


def solve_ode(
    model: Model,
    state0: State,
    params,
    t1: float,
    *,
    solver=None,
    t0: float = 0.0,
    ts=None,
    dt0: float | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    max_steps: int = 1_000_000,
    stepsize_controller=None,
) -> Trajectory:
    """Integrate the scene from ``t0`` to ``t1`` with a diffrax solver.

    ``ts``: times to save (default: t0 and t1).  Adaptive by default (``PIDController(rtol,
    atol)``); pass ``stepsize_controller=diffrax.ConstantStepSize()`` and ``dt0`` for fixed steps.
    Returns a :class:`Trajectory`; ``first_bad`` is −1 on success, else the first non-finite or
    unsaved frame (a failed solve is reported, not raised, as diffrax does).
    """
    solver = diffrax.Tsit5() if solver is None else solver
    params = model.params(params)
    ts = jnp.asarray([t0, t1] if ts is None else ts, model.dtype)
    if stepsize_controller is None:
        stepsize_controller = diffrax.PIDController(rtol=rtol, atol=atol)
    if dt0 is None:
        dt0 = 0.1 * model.courant_dt(params)
    term = diffrax.ODETerm(lambda t, y, args: model.rhs(t, y, args))
    y0 = (jnp.asarray(state0.x, model.dtype), jnp.asarray(state0.v, model.dtype))
    sol = diffrax.diffeqsolve(
        term, solver, t0=t0, t1=t1, dt0=dt0, y0=y0, args=params,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=stepsize_controller,
        max_steps=max_steps, throw=False,
    )
    xs, vs = sol.ys
    finite = jnp.all(jnp.isfinite(xs), axis=(1, 2)) & jnp.all(jnp.isfinite(vs), axis=(1, 2))
    ok = finite & (sol.result == diffrax.RESULTS.successful)
    first_bad = jnp.where(jnp.all(ok), -1, jnp.argmin(ok))
    return Trajectory(sol.ts, xs, vs, first_bad)
