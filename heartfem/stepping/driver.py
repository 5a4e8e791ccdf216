"""The one time-stepping driver: the :class:`Integrator` protocol, :func:`simulate`, :class:`Trajectory`.

Every scheme — forward and symplectic Euler, the paper's filter (eq 11), BDF2 / chord-Newton,
a fixed-step diffrax solver — is an :class:`Integrator` (after diffrax's solvers sharing
``init``/``step`` under one ``diffeqsolve``):

* ``bind(model) → integrator``: once per compiled model (per-model set-up, e.g. BDF2's sparsity
  pattern); the explicit schemes return themselves;
* ``init(model, state0, θ, Δt, t0) → solver_state``: once per run (the filter's 3×3 inverses,
  BDF2's history and chord matrix);
* ``step(model, state, solver_state, θ, Δt, t) → (state, solver_state, info)``: one step from t
  to t + Δt; ``info`` a :class:`StepInfo` — its result code (:data:`OK` or :data:`NOT_CONVERGED`)
  and how many solver iterations the step took (:data:`EXPLICIT_STEP` for the explicit schemes);
* ``damped_limit(spectrum)``, ``courant_factor``, ``damped_formula``, ``spectrum_needs``: what
  :mod:`heartfem.stability` needs to bound Δt for this scheme.

:func:`simulate` runs any of them under ``lax.scan`` with θ, Δt and t0 traced, and returns one
:class:`Trajectory` whose ``reason`` is a result code (:data:`REASONS` gives its message):
failure is a status inside ``jit``, an exception only at the edge (:meth:`Trajectory.raise_if_bad`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..resources import check_memory, format_bytes
from ..stability import StabilityError, check_params, check_step

__all__ = [
    "State", "Trajectory", "Integrator", "simulate", "StabilityError", "ConvergenceError",
    "OK", "NONFINITE", "INVERTED", "NOT_CONVERGED", "REASONS", "StepInfo", "EXPLICIT_STEP",
]


class State(NamedTuple):
    """Simulation state: world positions ``x (N,3)`` and velocities ``v (N,3)``."""

    x: jnp.ndarray
    v: jnp.ndarray


class ConvergenceError(StabilityError):
    """An implicit step's Newton iteration did not converge (a :class:`StabilityError`)."""


#: result codes of a step and of a :class:`Trajectory` (diffrax's ``RESULTS`` pattern)
OK, NONFINITE, INVERTED, NOT_CONVERGED = 0, 1, 2, 3
REASONS = {OK: "ok", NONFINITE: "the state is not finite", INVERTED: "an element inverted (det F <= 0)",
           NOT_CONVERGED: "Newton did not converge in a step (shorten the step or soften the load)"}


class StepInfo(NamedTuple):
    """What a step reports besides the state: ``status`` an int32 result code, ``iterations`` the
    int32 number of solver iterations it took (Newton's, for an implicit scheme)."""

    status: jax.Array
    iterations: jax.Array


#: the report of an explicit step: ok, one evaluation
EXPLICIT_STEP = StepInfo(np.int32(OK), np.int32(1))


class Trajectory(NamedTuple):
    """Saved frames: ``t (S,)``, ``x (S,N,3)``, ``v (S,N,3)``; frame 0 is the initial state.

    ``first_bad``: index of the first saved frame that failed, or −1.  ``reason``: a result code —
    0 ok, 1 non-finite state, 2 an inverted element (``bad_element`` names it), 3 a step's Newton
    iteration did not converge (:data:`REASONS`; :attr:`message`).  After a failure
    :func:`simulate` stops stepping: later frames repeat the failed one.  ``iterations (S,)``: the
    most solver iterations a step took since the previous frame (1 for explicit schemes, 0 at
    frame 0 and for frames not stepped).  ``extra``: what the integrator records per frame
    (:meth:`Integrator.record`, leaves (S, ...)), or None — e.g. BDF2 with a circulation gives a
    :class:`heartfem.circulation.CirculationRecord` (cavity pressure, volume, arterial pressure, phase).
    """

    t: jax.Array
    x: jax.Array
    v: jax.Array
    first_bad: jax.Array
    reason: jax.Array = np.int32(0)
    bad_element: jax.Array = np.int32(-1)
    iterations: jax.Array | None = None
    extra: object = None

    @property
    def final(self) -> State:
        return State(self.x[-1], self.v[-1])

    @property
    def ok(self) -> bool:
        return int(self.first_bad) < 0

    @property
    def message(self) -> str:
        """The result in words: "ok", or what failed and where (as :meth:`raise_if_bad` says it)."""
        return "ok" if self.ok else self._failure()

    def _failure(self, dt=None, what: str = "simulation") -> str:
        k = int(self.first_bad)
        t = float(np.asarray(self.t)[k])
        step = f", step ≈ {int(round((t - float(np.asarray(self.t)[0])) / float(dt)))}" if dt else ""
        elem = f", element {int(self.bad_element)}" if int(self.reason) == INVERTED else ""
        return f"{what} failed at saved frame {k} (t = {t:.6g}{step}{elem}): {REASONS.get(int(self.reason), 'unknown')}"

    def raise_if_bad(self, dt=None, what: str = "simulation") -> None:
        """Raise :class:`StabilityError` (:class:`ConvergenceError` for a Newton failure) naming
        the frame, time (and step, given Δt), element and reason."""
        if self.ok:
            return
        err = ConvergenceError if int(self.reason) == NOT_CONVERGED else StabilityError
        raise err(self._failure(dt, what))


class Integrator:
    """Abstract time integrator (module docstring)."""

    name: str = "abstract"
    #: multiple of min(Courant Δt, 2/ω) this scheme is expected to tolerate undamped (the elastic
    #: part of the Δt check; :meth:`damped_limit` is the other part)
    courant_factor: float = 1.0
    #: the damped limit's formula, for error messages
    damped_formula: str = ""
    #: optional parts of :class:`heartfem.stability.Spectrum` this scheme's limit needs
    spectrum_needs: frozenset = frozenset()
    #: whether the solver state evolves from step to step (BDF2's history, an FSAL stage): a run
    #: continued in pieces must then carry it (``simulate(solver_state=…)``); else ``init`` of
    #: (θ, Δt) gives it again
    carries_state: bool = False

    def record(self, solver_state):
        """What a saved frame keeps of the solver state (a pytree of arrays; ``Trajectory.extra``),
        or None (the default: nothing)."""
        return None

    def bind(self, model) -> "Integrator":
        """This scheme set up for one compiled model (default: itself)."""
        return self

    def init(self, model, state0: State, params, dt, t0):
        """The solver state carried from step to step (default: none)."""
        return ()

    def step(self, model, state: State, solver_state, params, dt, t):  # pragma: no cover - abstract
        """One step from ``t`` to ``t + dt``: ``(state, solver_state, StepInfo)``."""
        raise NotImplementedError

    def damped_limit(self, spec) -> float:  # pragma: no cover - abstract
        """This scheme's Δt limit with damping, from :class:`heartfem.stability.Spectrum`."""
        raise NotImplementedError


def simulate(model, state0: State, params, dt, n_steps: int, save_every: int = 1, t0=0.0,
             checkpoint: bool = False, monitor: bool = True, disc=None, *, solver_state=None,
             return_solver_state: bool = False):
    """Run ``n_steps`` steps of Δt of the model's integrator under ``lax.scan``, saving every
    ``save_every`` steps.

    Returns a :class:`Trajectory` with ``n_steps // save_every + 1`` frames (frame 0 = state0).
    ``checkpoint=True`` rematerialises each block of ``save_every`` steps in reverse mode, so
    ``jax.grad`` memory grows with the number of saves, not of steps.  θ, Δt and t0 are traced.

    ``monitor``: at every save, check the state (finite, no inverted element) and the steps'
    result codes; after the first failure stop stepping and report it
    (:attr:`Trajectory.first_bad`, ``reason``, ``bad_element``; :meth:`Trajectory.raise_if_bad`),
    so a blow-up never runs on to NaN silently.

    ``disc``: run on this discretization instead of the model's own (traced; same shapes), e.g. a
    moved EFG patch (:meth:`Model.place_patch`) — no recompilation — or another reference geometry
    of the mesh (:func:`heartfem.reference_discretization`; BDF2 refuses other supports or another
    mass by name).

    ``solver_state``: start from this solver state (the one a previous run handed back) instead of
    the integrator's ``init``; ``return_solver_state=True`` returns ``(trajectory, solver_state)``
    — how a run continued in pieces stays one run for schemes that carry state (BDF2).

    Refused before compiling (``ValueError`` naming the number): a concrete Δt ≤ 0 or not finite,
    a concrete θ no tissue can have (:func:`heartfem.stability.check_params`), and saved frames
    that would not fit in memory (:class:`heartfem.resources.ResourceError`).  Traced Δt and θ
    (under ``jit``, ``vmap``, ``grad``, ``jacfwd``) are not checked.
    """
    if n_steps < 1 or save_every < 1 or n_steps % save_every:
        raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of save_every ({save_every})")
    check_step(dt, "simulate")
    check_params(params, "simulate")
    check_trajectory_memory(n_steps // save_every + 1, np.shape(state0.x)[0], model.dtype, "simulate")
    # θ, Δt and t0 as arrays of the model dtype before the jit: Python floats and NumPy scalars
    # then share one executable
    params, dt, t0 = model.params(params), jnp.asarray(dt, model.dtype), jnp.asarray(t0, model.dtype)
    # another discretization than the model's own, for an integrator bound to its own (BDF2), decided
    # here: inside the jit every disc is traced. The explicit schemes read whichever they are given,
    # and a moved EFG patch must not recompile
    other = disc is not None and disc is not model.disc and hasattr(model.integrator, "check_disc")
    if other:
        model.integrator.check_disc(disc)
    traj, solver = _simulate(model, state0, params, dt, n_steps, save_every, t0, checkpoint, monitor,
                             model.disc if disc is None else disc, solver_state, return_solver_state, other)
    return (traj, solver) if return_solver_state else traj


@functools.partial(jax.jit, static_argnames=("model", "n_steps", "save_every", "checkpoint", "monitor",
                                             "return_solver_state", "other"))
def _simulate(model, state0, params, dt, n_steps, save_every=1, t0=0.0, checkpoint=False, monitor=True, disc=None,
              solver_state=None, return_solver_state=False, other=False):
    # the discretization is an argument, not a constant folded into the program: XLA compiles
    # much faster, and a moved EFG patch (same shapes) hits the cache. ``other``: it is not the
    # model's own (another reference geometry), which an integrator bound to its model's
    # discretization (BDF2) then reads instead of its own
    model = model.with_disc(disc, other=other)
    integ = model.integrator
    dt = jnp.asarray(dt, model.dtype)
    params = model.params(params)
    t0 = jnp.asarray(t0, model.dtype)
    state0 = State(jnp.asarray(state0.x, model.dtype), jnp.asarray(state0.v, model.dtype))
    solver0 = integ.init(model, state0, params, dt, t0) if solver_state is None else solver_state
    ok = jnp.int32(OK)
    none = StepInfo(ok, jnp.int32(0))
    record = getattr(integ, "record", None) or (lambda s: None)
    rec0 = record(solver0)

    def one(carry, _):
        state, solver, t, info = carry
        state, solver, s = integ.step(model, state, solver, params, dt, t)
        return (state, solver, t + dt, jax.tree.map(jnp.maximum, info, StepInfo(*s))), None

    def advance(carry):
        return jax.lax.scan(one, (*carry, none), None, length=save_every)[0]

    if checkpoint:
        advance = jax.checkpoint(advance)

    def block(carry, _):
        st, solver, t, reason, elem = carry
        if monitor:
            st, solver, t, info = jax.lax.cond(reason == OK, advance, lambda c: (*c, none), (st, solver, t))
            r, e = model.health(st)
            r = jnp.where(info.status != OK, info.status, r)
            e = jnp.where(info.status != OK, -1, e)
            elem = jnp.where(reason == OK, e, elem)
            reason = jnp.where(reason == OK, r, reason)
        else:  # no health check: the frames' result codes are the steps' own (NOT_CONVERGED)
            st, solver, t, info = advance((st, solver, t))
            reason = info.status
        return (st, solver, t, reason, elem), (t, st.x, st.v, reason, info.iterations, record(solver))

    r0, e0 = model.health(state0) if monitor else (ok, jnp.int32(-1))
    init = (state0, solver0, t0, r0, e0)
    (_, solver, _, reason, elem), (ts, xs, vs, rs, its, recs) = jax.lax.scan(block, init, None,
                                                                              length=n_steps // save_every)
    extra = None if rec0 is None else jax.tree.map(lambda a, b: jnp.concatenate([jnp.asarray(a)[None], b]), rec0, recs)
    ts = jnp.concatenate([t0[None], ts])
    xs = jnp.concatenate([state0.x[None], xs])
    vs = jnp.concatenate([state0.v[None], vs])
    its = jnp.concatenate([jnp.zeros(1, jnp.int32), its])
    if monitor:
        bad = jnp.concatenate([r0[None], rs]) != OK
    else:  # a non-finite state, else a step's own result code
        finite = jnp.all(jnp.isfinite(xs), axis=(1, 2)) & jnp.all(jnp.isfinite(vs), axis=(1, 2))
        codes = jnp.where(finite, jnp.concatenate([jnp.int32(OK)[None], rs]), NONFINITE).astype(jnp.int32)
        bad = codes != OK
        reason = jnp.where(jnp.any(bad), codes[jnp.argmax(bad)], OK).astype(jnp.int32)
    first_bad = jnp.where(jnp.any(bad), jnp.argmax(bad), -1)
    return Trajectory(ts, xs, vs, first_bad, reason, elem, its, extra), (solver if return_solver_state else None)


def check_trajectory_memory(n_frames: int, n_nodes: int, dtype, where: str = "simulate",
                            copies: float = 1.0, hint: str = "save fewer frames (a larger save_every) or "
                                                             "run fewer steps") -> None:
    """Refuse saved frames (``x`` and ``v``, (frames, nodes, 3) each, ``copies`` times) that would
    not fit in this machine's memory (:func:`heartfem.resources.check_memory`)."""
    nbytes = float(n_frames) * n_nodes * 3 * 2 * np.dtype(dtype).itemsize * copies
    if nbytes < 2 ** 28:  # 256 MiB: not worth a look at /proc/meminfo
        return
    check_memory(nbytes, f"{where}: the saved trajectory ({n_frames:,} frames × {n_nodes:,} nodes × x, v of "
                         f"{np.dtype(dtype).name}, {format_bytes(nbytes / copies)}"
                         + (f", held {copies:g}× while it is gathered and written)" if copies != 1 else ")"),
                 hint)


def _lower(model, state0, params, dt, n_steps, save_every=1, t0=0.0, checkpoint=False, monitor=True, disc=None, *,
           solver_state=None, return_solver_state=False):
    """``simulate.lower(...)``: ahead-of-time lowering; the compiled callable takes
    ``(state0, params, dt, t0=..., disc=..., solver_state=...)`` and returns ``(trajectory,
    solver_state or None)``."""
    return _simulate.lower(model, state0, params, dt, n_steps=n_steps, save_every=save_every, t0=t0,
                           checkpoint=checkpoint, monitor=monitor, disc=model.disc if disc is None else disc,
                           solver_state=solver_state, return_solver_state=return_solver_state)


simulate.lower = _lower
simulate._cache_size = _simulate._cache_size
