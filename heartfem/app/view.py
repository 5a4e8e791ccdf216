"""``heartfem view``: the surgery scene in the browser — drag a sphere tool into the heart.

    heartfem view [CONFIG.toml] [--host 127.0.0.1] [--port 8080] [--no-patch] [--speed 1] ...

Two layers, so the physics can be measured without a browser (experiments/bench_view.py):

* :class:`Session` — the interactive physics: a run config's scene (default the Table 1 heart,
  configs/table1_heart.toml) with its prescribed tool path replaced by a *user-driven* sphere
  tool whose centre is a traced argument of the compiled step, an EFG refinement patch placed
  under the tool and moved with it (:meth:`heartfem.scene.Model.place_patch`: same array shapes,
  the same executable), and θ = (λ, μ, φ, ψ) and Δt traced too, so sliders never recompile
  (DESIGN.md decision 2).  After every chunk of steps the health monitor
  (:meth:`heartfem.scene.Model.health`) checks the state; a bad state is never shown: the session
  stops on the last good one with the reason (:data:`heartfem.stepping.REASONS`).
* :class:`ViewApp` — a local web app on viser (a Python library serving a bundled three.js
  client over a websocket; nothing is fetched from the network): the epicardial/endocardial
  surface as a shaded mesh, its nodes coloured by displacement, the tool a sphere with a drag
  gizmo, and a panel (physics rate, real-time factor, contact force, patch on/off, sliders,
  pause, reset).  The physics runs in its own thread at real time (``speed`` simulated time units
  per wall second; 1 = real time); the browser gets at most ``fps`` surface updates per second.

The tool: the config's :class:`heartfem.effects.SphereTool` (its radius, stiffness and node set)
replaced by an :class:`heartfem.effects.InteractiveTool` — the same penalty contact
``f_a = k (R − d) (x_a − c)/d`` on the tool nodes (and on the patch's surface points when a patch
is active, through :meth:`heartfem.scene.Model.external_force`), with ``c`` the user's centre as a
traced input (interpolated linearly across each chunk so a jump of the mouse is not an impulse).
Reaction on the tool: ``−Σ f_a``.

Compilations are counted (``jax.monitoring`` backend-compile events; :attr:`Session.compilations`)
so a test can prove that moving the patch, or a new θ or Δt, compiles nothing.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import efg
from ..effects import InteractiveTool, SphereTool, ToolBound, resolve_nodes
from ..scene import Scene
from ..stepping import BDF2, OK, REASONS, State

__all__ = ["ViewError", "ViewOptions", "Session", "ViewApp", "compile_count", "serve", "free_port", "require_viser",
           "warn_if_exposed", "start_server", "wait_until_stopped", "add_server_arguments", "check_server_arguments"]


class ViewError(ValueError):
    """A view option or config that cannot make an interactive scene (named, no traceback)."""


# ------------------------------------------------------------------------------ compile counting
_COMPILES: dict[str, int] = {}
_COUNTING = [False]
_COUNT_LOCK = threading.Lock()
PLACER_THREAD = "heartfem-patch"


def _on_event(event: str, duration: float, **_kw) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        name = threading.current_thread().name
        with _COUNT_LOCK:
            _COMPILES[name] = _COMPILES.get(name, 0) + 1


def compile_count(exclude: tuple = ()) -> int:
    """XLA backend compilations in this process since the view first counted (jax.monitoring),
    less those made by the threads named in ``exclude`` (e.g. :data:`PLACER_THREAD`, whose first
    placement at the session's capacities compiles :func:`heartfem.efg.build_patch`'s padded MLS
    kernels, once)."""
    if not _COUNTING[0]:
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        _COUNTING[0] = True
    with _COUNT_LOCK:
        return sum(v for k, v in _COMPILES.items() if k not in exclude)


# ------------------------------------------------------------------------------ options
@dataclasses.dataclass(frozen=True)
class ViewOptions:
    """What the view adds to a run config.

    ``patch``: an EFG refinement under the tool (``patch_radius``, ``patch_spacing`` [length],
    HRZ lumping, ``patch_subdivisions``/``patch_gauss`` background quadrature — the defaults of
    configs/bench_effects.toml); ``patch_slack``: capacity factor over the largest of the trial
    placements, so the patch can go anywhere on the tool nodes with the same shapes.
    ``tool_radius``/``tool_stiffness``: used when the config has no tool effect (else the
    config's).  ``tool_speed``: the most the tool's centre moves per unit of simulated time
    [length/time] towards where the user put it — a hand cannot jump, and this soft tissue
    (Table 1, ρ = 1: shear-wave speed sqrt(μ/ρ) = 0.04 mm per time unit) inverts an element
    when a 1 mm jump of the tool hits it within a couple of time units.  ``dtype``: "float32" (the real-time precision, DESIGN.md decision 5) or "float64".
    ``speed``: simulated time per wall second (1 = real time).  ``chunk_max``: most steps in one
    compiled call.  ``fps``: most surface updates per second sent to the browser."""

    patch: bool = True
    patch_radius: float = 4.0
    patch_spacing: float = 1.5
    patch_subdivisions: int = 1
    patch_gauss: int = 1
    patch_slack: float = 1.3
    patch_trials: int = 4
    tool_radius: float = 3.0
    tool_stiffness: float = 1.0
    tool_speed: float = 0.02
    dtype: str = "float32"
    speed: float = 1.0
    chunk_max: int = 2000
    fps: float = 60.0

    def check(self) -> None:
        for key in ("patch_radius", "patch_spacing", "tool_radius", "tool_stiffness", "tool_speed", "speed", "fps",
                    "patch_slack"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ViewError(f"--{key.replace('_', '-')} must be a positive number, got {v!r}")
        if self.dtype not in ("float32", "float64"):
            raise ViewError(f"--dtype must be float32 or float64, got {self.dtype!r}")
        if self.chunk_max < 1:
            raise ViewError(f"chunk_max must be ≥ 1, got {self.chunk_max}")


# ------------------------------------------------------------------------------ traced pieces
def _maps_ns(maps, n_fe, capacity):
    """A stand-in :class:`heartfem.efg.Patch` for :func:`efg.activate` / :func:`efg.release` built
    from traced arrays (the Patch dataclass is not a pytree)."""
    return types.SimpleNamespace(
        n_fe=n_fe, interp_nodes=maps["interp_nodes"], interp_bary=maps["interp_bary"], removed=maps["removed"],
        release_nbr=maps["release_nbr"], release_phi=maps["release_phi"],
        disc=types.SimpleNamespace(active=maps["active"], rest=maps["rest"]),
        refinement=types.SimpleNamespace(particle_capacity=capacity))


def _maps_of(patch) -> dict:
    return {"interp_nodes": patch.interp_nodes, "interp_bary": patch.interp_bary, "removed": patch.removed,
            "release_nbr": patch.release_nbr, "release_phi": patch.release_phi,
            "active": patch.disc.active, "rest": patch.disc.rest}


# ------------------------------------------------------------------------------ the session
class Session:
    """The interactive physics of one scene (no browser): see the module docstring.

    ``cfg``: a :class:`heartfem.app.config.RunConfig`.  Thread-safe for one stepping thread plus
    any number of threads calling the setters (``set_tool``, ``set_params``, ``set_dt``,
    ``set_patch_enabled``, ``reset``) and :meth:`snapshot`.
    """

    def __init__(self, cfg, options: ViewOptions = ViewOptions()):
        options.check()
        self.cfg, self.options = cfg, options
        compile_count()
        self._lock = threading.RLock()
        mesh = cfg.build_mesh()
        if mesh.order != 1 and options.patch:
            raise ViewError("the EFG patch couples to linear tets only; this mesh is quadratic: use --no-patch")
        effects = list(cfg.build_effects(mesh))
        tools = [e for e in effects if isinstance(e, SphereTool)]
        others = tuple(e for e in effects if not isinstance(e, SphereTool))
        if len(tools) > 1:
            raise ViewError(f"{cfg.source}: the view drives one tool; the config has {len(tools)} tool effects")
        tool = tools[0] if tools else None
        self.tool_radius = float(tool.radius) if tool else float(options.tool_radius)
        self.tool_stiffness = float(tool.stiffness) if tool else float(options.tool_stiffness)
        spec = tool.nodes if tool else "surface"
        idx = resolve_nodes(mesh, spec, "InteractiveTool")  # the node-spec rules of every effect
        if idx.size == 0:
            raise ViewError(f"{cfg.source}: the tool's node set {spec!r} is empty")
        self.tool_nodes = np.asarray(idx)
        X = np.asarray(mesh.points, np.float64)
        if tool is not None:
            start = np.asarray(tool.centers[0], np.float64)
        else:  # outside the surface, on the +x side at mid-height
            c = X.mean(0)
            start = c + np.array([X[:, 0].max() - c[0] + self.tool_radius, 0.0, 0.0])
        self.start_centre = start
        self.mesh, self.X0 = mesh, X
        self.faces = np.asarray(mesh.boundary_faces(), np.int64)
        self.surface_nodes = np.unique(self.faces)
        dtype = options.dtype
        if dtype == "float64" and not jax.config.jax_enable_x64:
            raise ViewError('--dtype float64 needs jax_enable_x64 (heartfem view enables it for float64)')
        self.dtype = jnp.dtype(dtype)
        # the config's tool path replaced by the user-driven tool: its centre a traced input of the step
        others = others + (InteractiveTool(self.tool_radius, self.tool_stiffness, tuple(start), spec),)
        base = Scene(mesh, others, density=cfg.material.density, damping=cfg.material.damping, dtype=dtype,
                     law=cfg.material.elastic_law(), formulation=cfg.material.formulation)
        self.refinement = None
        if options.patch and isinstance(cfg.time.build_integrator(), BDF2):
            raise ViewError(f"the {cfg.time.integrator} integrator steps FE scenes only; the moving "
                            "patch needs an explicit scheme (semi_implicit, symplectic): use --no-patch")
        if options.patch:
            self.refinement = self._size_refinement(base)
            scene = dataclasses.replace(base, refinement=self.refinement, refinement_centre=tuple(self._trial[0]))
        else:
            scene = base
        self.model = scene.compile(cfg.time.build_integrator())
        self.integrator_name = cfg.time.integrator
        self._tool = next(b for b in self.model.bound if isinstance(b, ToolBound))
        self.n_fe = mesh.n_nodes
        if self.model.patch is not None:
            self._inactive = efg.inactive_patch(mesh, self.model.patch.refinement, density=cfg.material.density,
                                                dtype=self.dtype).with_law(self.model.law)
            P = self.model.patch.refinement.particle_capacity
            self._capacity = P
            off = _maps_of(self.model.patch)
            off = {**off, "removed": jnp.full_like(off["removed"], -1),
                   "active": self._inactive.active, "rest": self._inactive.rest}
            self._off_maps = off
        self.patch_enabled = self.model.patch is not None
        #: traces of each compiled function (a new trace = a new compilation of the step)
        self.traces = {"prepare": 0, "chunk": 0, "swap": 0, "shown": 0}
        self._placer = _Placer(self.model) if self.model.patch is not None else None
        self._build_functions()
        self.params = cfg.params()  # θ of the config's law (Params(λ, μ, φ, ψ) for the paper's SVK)
        self.dt = float(cfg.time.dt)
        self.reset()
        self.warm_up()

    # -------------------------------------------------------------- set-up
    def _size_refinement(self, base_scene):
        """A Refinement whose capacities fit a patch placed at any of ``patch_trials`` tool nodes."""
        o = self.options
        ref = efg.Refinement(radius=o.patch_radius, spacing=o.patch_spacing, lumping="hrz",
                             subdivisions=o.patch_subdivisions, gauss=o.patch_gauss)
        X = self.X0
        first = self.tool_nodes[np.argmin(np.linalg.norm(X[self.tool_nodes] - self.start_centre, axis=1))]
        rng = np.random.default_rng(0)
        others = rng.choice(self.tool_nodes, size=min(o.patch_trials, self.tool_nodes.size), replace=False)
        trial = [X[first]] + [X[i] for i in others if i != first]
        keep = np.zeros(self.mesh.n_nodes, bool)
        for e in base_scene.effects:
            b = e.for_scene(base_scene).bind(self.mesh, np.ones(self.mesh.n_nodes), self.dtype)
            if b.fixed is not None:
                keep |= b.fixed.any(axis=1)
        sizes, ok = [], []
        for c in trial:
            try:
                p = efg.build_patch(self.mesh, ref, c, density=self.cfg.material.density, dtype=jnp.float32, keep=keep)
            except efg.EFGError:
                continue
            r = p.refinement
            sizes.append((r.particle_capacity, r.cell_capacity, r.support_capacity, r.surface_capacity))
            ok.append(c)
        if not sizes:
            raise ViewError(f"no EFG patch of radius {o.patch_radius} and spacing {o.patch_spacing} fits on the "
                            "tool's nodes (try --patch-radius / --patch-spacing, or --no-patch)")
        s = np.max(np.asarray(sizes, float), axis=0) * o.patch_slack
        self._trial = ok
        return dataclasses.replace(ref, particle_capacity=int(s[0]), cell_capacity=int(s[1]),
                                   support_capacity=int(s[2]), surface_capacity=int(s[3]))

    def _build_functions(self):
        model, tool = self.model, self._tool
        N = self.n_fe
        integ = model.integrator

        traces = self.traces

        def prepare(disc, params, dt, x, v, t):
            traces["prepare"] += 1  # (outside a driven block the tool is at its start, off the wall)
            return integ.init(model.with_disc(disc), State(x, v), params, dt, t)

        def chunk(x, v, solver, params, dt, t, n, c0, c1, disc):
            """``n`` (traced) steps with the tool going from c0 to c1; then the health check and the
            tool's reaction (at c1)."""
            traces["chunk"] += 1
            view = model.with_disc(disc)

            def body(i, carry):
                x, v, t = carry
                s = (i + 1).astype(model.dtype) / jnp.maximum(n, 1).astype(model.dtype)
                with tool.driven(c0 + s * (c1 - c0)):  # the core effect, its centre traced
                    st, _, _ = integ.step(view, State(x, v), solver, params, dt, t)
                return st.x, st.v, t + dt

            x, v, t = jax.lax.fori_loop(0, n, body, (x, v, t))
            reason, elem = view.health(State(x, v))
            with tool.driven(c1):  # the reaction on the tool, −Σ f over its nodes and the patch's surface points
                f = tool.force(x[:N], None, t)
                if model.patch is not None:
                    surf = disc.surface
                    f = f * disc.active[:N]
                    reaction = -(jnp.sum(f, axis=0) + jnp.sum(tool.contact(surf.positions(x)) * surf.valid, axis=0))
                else:
                    reaction = -jnp.sum(f, axis=0)
            return x, v, t, reason, elem, reaction

        self._prepare = jax.jit(prepare)
        self._chunk = jax.jit(chunk)
        if model.patch is not None:
            cap = self._capacity

            def swap(x, v, old, new):
                traces["swap"] += 1
                st = efg.release(State(x, v), _maps_ns(old, N, cap))
                st = efg.activate(st, _maps_ns(new, N, cap))
                return st.x, st.v

            def shown(x, maps):
                traces["shown"] += 1
                return efg.release(State(x, jnp.zeros_like(x)), _maps_ns(maps, N, cap)).x[:N]

            self._swap = jax.jit(swap)
            self._shown = jax.jit(shown)

    def warm_up(self) -> None:
        """Compile everything the session calls (one chunk, the patch swap, the display map), then
        return to the initial state: later calls with new θ, Δt, tool centre or patch compile nothing."""
        with self._lock:
            st = (self.x, self.v)
            self.step(1)
            if self.model.patch is not None:
                self._swap(self.x, self.v, self._maps, self._maps)
                self._shown(self.x, self._maps)
            self.x, self.v = st
            self.reset()

    # -------------------------------------------------------------- state
    def reset(self) -> None:
        """Back to rest, tool at its start, patch released, running."""
        with self._lock:
            if self.model.patch is not None:  # the patch released: plain FE, particles at rest
                self.disc, self._maps, self.patch_centre = self._inactive, self._off_maps, None
                st = self.model.initial_state(x=self._inactive.rest)
                self.x, self.v = st.x, st.v
            else:
                st = self.model.initial_state()
                self.disc, self._maps, self.patch_centre = self.model.disc, None, None
                self.x, self.v = st.x, st.v
            self.t = 0.0
            self.tool = self.start_centre.copy()  # where the user wants the tool
            self.tool_at = self.tool.copy()  # where it is (moves towards self.tool at tool_speed)
            if not hasattr(self, "tool_speed"):
                self.tool_speed = float(self.options.tool_speed)
            self.reason, self.element, self.message = OK, -1, ""
            self.reaction = np.zeros(3)
            self.steps = 0
            self.patch_moves = 0
            self._solver = None
            self._shown_x = self.X0.copy()

    def set_tool(self, centre) -> None:
        c = np.asarray(centre, np.float64).reshape(3)
        if not np.all(np.isfinite(c)):
            return
        with self._lock:
            self.tool = c

    def set_params(self, **values) -> None:
        """New components of θ by name (``lam=…, mu=…`` for :class:`~heartfem.laws.Params`)."""
        with self._lock:
            bad = sorted(set(values) - set(self.params._fields))
            if bad:
                raise ViewError(f"θ of this law has {self.params._fields}, not {bad}")
            self.params = self.params._replace(**{k: float(v) for k, v in values.items() if v is not None})
            self._solver = None

    def set_dt(self, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ViewError(f"Δt must be positive, got {dt}")
        with self._lock:
            self.dt = float(dt)
            self._solver = None

    def set_patch_enabled(self, on: bool) -> None:
        with self._lock:
            if self.model.patch is None:
                return
            self.patch_enabled = bool(on)
            if not on:
                self._swap_to(None)

    @property
    def stopped(self) -> bool:
        return self.reason != OK

    @property
    def compilations(self) -> int:
        return compile_count()

    # -------------------------------------------------------------- the patch under the tool
    def _swap_to(self, patch) -> None:
        """Swap the discretization: release the old patch (FE nodes take the particles' field),
        activate ``patch`` (None: plain FE).  Same shapes: no compilation."""
        if patch is None:
            if self.patch_centre is None:
                return
            disc, maps = self._inactive, self._off_maps
        else:
            disc, maps = patch.disc, _maps_of(patch)
        self.x, self.v = self._swap(self.x, self.v, self._maps, maps)
        self.disc, self._maps = disc, maps
        self.patch_centre = None if patch is None else np.asarray(patch.centre)
        self._solver = None
        self.patch_moves += 1

    def _follow(self) -> None:
        """Patch policy: on while the tool is within R + h of a tool node's current position,
        centred at that node's rest position; moved when that node is farther than half the patch
        radius from the centre; released when the tool is beyond R + 2h.  A placement
        (:func:`heartfem.efg.build_patch`, host work) runs in a worker thread; the physics goes on
        and the swap happens at the first chunk boundary after it is ready."""
        if self.model.patch is None:
            return
        done = self._placer.result()
        if done is not None:
            centre, patch, error = done
            if error is not None:  # does not fit here (capacity): keep the patch where it is
                self.message = f"patch not moved: {error}"
            elif self.patch_enabled:
                self._swap_to(patch)
        if not self.patch_enabled:
            return
        xs = np.asarray(self._shown_x)[self.tool_nodes]
        d = np.linalg.norm(xs - self.tool_at, axis=1)
        j = int(np.argmin(d))
        R, h = self.tool_radius, self.options.patch_spacing
        rest = self.X0[self.tool_nodes[j]]
        if self.patch_centre is None:
            if d[j] < R + h:
                self._placer.request(rest)
        elif d[j] > R + 2 * h:
            self._swap_to(None)
        elif np.linalg.norm(rest - self.patch_centre) > 0.5 * self.options.patch_radius:
            self._placer.request(rest)

    def wait_for_patch(self, timeout: float = 60.0) -> bool:
        """Block until no placement is pending (for tests and benchmarks); True if none is."""
        return self._placer is None or self._placer.idle(timeout)

    # -------------------------------------------------------------- stepping
    def step(self, n: int) -> None:
        """Advance ``n`` steps of Δt (in chunks of at most ``chunk_max``) unless stopped."""
        with self._lock:
            if self.stopped or n <= 0:
                return
            self._follow()
            if self._solver is None:
                self._solver = self._prepare(self.disc, self.model.params(self.params), jnp.asarray(self.dt, self.dtype),
                                             self.x, self.v, jnp.asarray(self.t, self.dtype))
            n = min(n, self.options.chunk_max)
            gap = self.tool - self.tool_at
            reach = self.tool_speed * n * self.dt
            dist = float(np.linalg.norm(gap))
            tool_to = self.tool.copy() if dist <= reach else self.tool_at + gap * (reach / dist)
            c0 = jnp.asarray(self.tool_at, self.dtype)
            c1 = jnp.asarray(tool_to, self.dtype)
            x, v, t, reason, elem, reaction = self._chunk(
                self.x, self.v, self._solver, self.model.params(self.params), jnp.asarray(self.dt, self.dtype),
                jnp.asarray(self.t, self.dtype), jnp.asarray(n, jnp.int32), c0, c1, self.disc)
            reason = int(reason)
            if reason != OK:  # never show a bad state: stop on the last good one, say why
                self.reason, self.element = reason, int(elem)
                where = f" (element {int(elem)})" if int(elem) >= 0 else ""
                self.message = (f"stopped at t = {self.t:.4g}: {REASONS.get(reason, 'unknown')}{where}; "
                                f"Δt = {self.dt:g} — lower Δt or stiffen the tissue, then reset")
                return
            self.x, self.v, self.t = x, v, float(t)
            self.steps += n
            self.reaction = np.asarray(reaction, np.float64)
            self.tool_at = tool_to
            if self.patch_centre is not None:
                self._shown_x = np.asarray(self._shown(self.x, self._maps), np.float64)
            else:
                self._shown_x = np.asarray(self.x, np.float64)[: self.n_fe]

    def snapshot(self) -> dict:
        """What the screen shows: FE positions (the patch's field under it), time, tool, force."""
        with self._lock:
            return {"x": self._shown_x, "t": self.t, "tool": self.tool_at.copy(), "target": self.tool.copy(),
                    "reaction": self.reaction.copy(),
                    "steps": self.steps, "reason": self.reason, "message": self.message,
                    "patch": self.patch_centre is not None, "dt": self.dt, "params": self.params}


class _Placer:
    """One worker thread placing patches (:meth:`Model.place_patch`); the latest request wins."""

    def __init__(self, model):
        self.model = model
        self._cv = threading.Condition()
        self._want = None
        self._busy = False
        self._done = None
        self._thread = threading.Thread(target=self._run, name=PLACER_THREAD, daemon=True)
        self._thread.start()

    def request(self, centre) -> None:
        with self._cv:
            self._want = np.asarray(centre, np.float64)
            self._cv.notify_all()

    def result(self):
        with self._cv:
            done, self._done = self._done, None
            return done

    def idle(self, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._want is None and not self._busy, timeout)

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._want is not None)
                centre, self._want, self._busy = self._want, None, True
            try:
                out = (centre, self.model.place_patch(centre), None)
            except efg.EFGError as exc:
                out = (centre, None, exc)
            with self._cv:
                self._done, self._busy = out, False
                self._cv.notify_all()


# ------------------------------------------------------------------------------ the physics thread
class PhysicsLoop:
    """Steps a :class:`Session` in its own thread so simulated time keeps pace with wall time ×
    ``speed`` (``speed`` None: as fast as it can).  Measures steps/s and the real-time factor over
    the last second."""

    def __init__(self, session: Session, speed: float | None = 1.0, tick: float = 1 / 120):
        self.session, self.speed, self.tick = session, speed, tick
        self.paused = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartfem-physics", daemon=True)
        self.rate = 0.0  # steps per wall second
        self.rtf = 0.0  # simulated time per wall second
        self.error: BaseException | None = None

    def start(self):
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        s = self.session
        last = time.perf_counter()
        owed = 0.0  # simulated time the loop owes the wall clock
        window = []  # (wall, steps, sim time)
        try:
            while not self._stop.is_set():
                now = time.perf_counter()
                wall, last = now - last, now
                if self.paused or s.stopped:
                    owed = 0.0
                    window.clear()
                    self.rate = self.rtf = 0.0
                    self._stop.wait(self.tick)
                    last = time.perf_counter()
                    continue
                if self.speed is None:
                    n = s.options.chunk_max // 4
                else:
                    owed = min(owed + wall * self.speed, 0.25 * self.speed)  # never run to catch up > 0.25 s
                    n = int(owed / s.dt)
                if n < 1:
                    self._stop.wait(max(0.0, self.tick - (time.perf_counter() - now)))
                    continue
                steps0, t0 = s.steps, s.t
                s.step(n)
                done = s.steps - steps0
                owed = max(0.0, owed - done * s.dt) if self.speed is not None else 0.0
                window.append((time.perf_counter(), done, s.t - t0))
                while len(window) > 2 and window[-1][0] - window[0][0] > 1.0:
                    window.pop(0)
                span = window[-1][0] - window[0][0] if len(window) > 1 else 0.0
                if span > 0:
                    self.rate = sum(w[1] for w in window[1:]) / span
                    self.rtf = sum(w[2] for w in window[1:]) / span
                elapsed = time.perf_counter() - now
                if self.speed is not None and elapsed < self.tick:
                    self._stop.wait(self.tick - elapsed)
        except BaseException as exc:  # shown on the panel; the app keeps serving
            self.error = exc
            s.reason, s.message = -1, f"physics thread failed: {type(exc).__name__}: {exc}"


# ------------------------------------------------------------------------------ the web app
def _colours(u: np.ndarray, scale: float) -> np.ndarray:
    """``(n, 3)`` uint8: displacement magnitudes ``u`` on a blue → white → red ramp up to ``scale``."""
    s = np.clip(u / max(scale, 1e-12), 0.0, 1.0)[:, None]
    blue, white, red = np.array([40, 90, 220.0]), np.array([235, 235, 235.0]), np.array([220, 40, 30.0])
    c = np.where(s < 0.5, blue + (white - blue) * (2 * s), white + (red - white) * (2 * s - 1))
    return c.astype(np.uint8)


_LABELS = {"lam": "λ", "mu": "μ", "phi": "φ", "psi": "ψ"}


class ViewApp:
    """The browser view of a :class:`Session`: a viser server, the physics thread and a publisher
    thread that sends at most ``options.fps`` surface updates per second.

    ``host``/``port``: where viser listens (port 0: a free port; :attr:`port` says which);
    :attr:`url` the address to open.  :meth:`stop` ends both threads and the server.
    """

    def __init__(self, session: Session, host: str = "127.0.0.1", port: int = 8080, speed: float | None = None):
        self.session = s = session
        self.server, self.port, self.url = start_server(host, port)
        self.host = host
        self.loop = PhysicsLoop(s, speed=s.options.speed if speed is None else speed)
        self.updates = 0  # surface updates sent
        self.publish_log: list[tuple[float, int, float]] = []  # (wall time, steps, sim t) of each update
        self._build_scene()
        self._build_panel()
        self._stop = threading.Event()
        self._publisher = threading.Thread(target=self._publish, name="heartfem-publish", daemon=True)

    # -------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        s, sc = self.session, self.server.scene
        nodes = s.surface_nodes
        self._vnodes = nodes
        remap = np.full(s.n_fe, -1, np.int64)
        remap[nodes] = np.arange(nodes.size)
        faces = remap[s.faces]
        X = s.X0[nodes]
        lo, hi = s.X0.min(0), s.X0.max(0)
        self._size = float(np.linalg.norm(hi - lo))
        centre = 0.5 * (lo + hi)
        self.server.scene.set_up_direction("+z")
        self._mesh = sc.add_mesh_simple("/heart", X.astype(np.float32), faces.astype(np.uint32),
                                        color=(200, 80, 80), side="double", flat_shading=False)
        self._points = sc.add_point_cloud("/heart_u", points=X.astype(np.float32), colors=_colours(np.zeros(len(X)), 1.0),
                                          point_size=0.008 * self._size, point_shape="circle", precision="float32")
        self._gizmo = sc.add_transform_controls("/tool", scale=0.3 * self._size, position=tuple(s.tool),
                                                disable_rotations=True, depth_test=False)
        sc.add_icosphere("/tool/target", radius=0.08 * s.tool_radius, color=(60, 160, 255))
        self._sphere = sc.add_icosphere("/tool_sphere", radius=s.tool_radius, color=(60, 160, 255), opacity=0.6,
                                        position=tuple(s.tool_at))

        @self._gizmo.on_update
        def _(handle) -> None:
            s.set_tool(np.asarray(handle.position))
            self._tool_input.value = tuple(float(v) for v in handle.position)

        @self.server.on_client_connect
        def _(client) -> None:
            client.camera.position = tuple(centre + np.array([1.0, -0.8, 0.35]) * self._size)
            client.camera.look_at = tuple(centre)

    # -------------------------------------------------------------- panel
    def _build_panel(self) -> None:
        s, gui = self.session, self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        self._status = gui.add_markdown("**physics** starting…")
        self._message = gui.add_markdown("")
        self._pause = gui.add_checkbox("Pause", False)
        self._reset = gui.add_button("Reset")
        self._patch = gui.add_checkbox("EFG patch under the tool", s.patch_enabled, disabled=s.model.patch is None)
        gui.add_markdown(f"integrator: `{s.integrator_name}` (the config's; Δt and θ are traced)")
        self._tool_input = gui.add_vector3("Tool centre", tuple(float(v) for v in s.tool), step=0.05)
        with gui.add_folder("Tissue θ (log₁₀ sliders)"):
            self._theta = {}
            for key in s.params._fields:
                label = _LABELS.get(key, key)
                v0 = float(getattr(s.params, key))
                lv = math.log10(v0) if v0 > 0 else -8.0
                self._theta[key] = gui.add_slider(f"log₁₀ {label}", min=round(lv - 2, 2), max=round(lv + 2, 2),
                                                  step=0.01, initial_value=round(lv, 2))
        ldt = math.log10(s.dt)
        self._dt = gui.add_slider("log₁₀ Δt", min=round(ldt - 2, 2), max=round(ldt + 3.5, 2), step=0.01,
                                  initial_value=round(ldt, 2))
        lsp = math.log10(self.loop.speed) if self.loop.speed else 0.0
        self._speed = gui.add_slider("log₁₀ speed (sim time / wall s)", min=-1.0, max=3.0, step=0.05,
                                     initial_value=round(lsp, 2))
        lts = math.log10(s.tool_speed)
        self._tool_speed = gui.add_slider("log₁₀ tool speed (length / sim time)", min=round(lts - 2, 2),
                                          max=round(lts + 2, 2), step=0.05, initial_value=round(lts, 2))

        @self._pause.on_update
        def _(_) -> None:
            self.loop.paused = bool(self._pause.value)

        @self._reset.on_click
        def _(_) -> None:
            s.reset()
            self._gizmo.position = tuple(s.tool)
            self._tool_input.value = tuple(float(v) for v in s.tool)

        @self._patch.on_update
        def _(_) -> None:
            s.set_patch_enabled(bool(self._patch.value))

        @self._tool_input.on_update
        def _(_) -> None:
            c = np.asarray(self._tool_input.value, np.float64)
            s.set_tool(c)
            self._gizmo.position = tuple(c)

        for key, handle in self._theta.items():
            handle.on_update(lambda _e, key=key, handle=handle: s.set_params(**{key: 10.0 ** handle.value}))
        self._dt.on_update(lambda _e: s.set_dt(10.0 ** self._dt.value))
        self._speed.on_update(lambda _e: setattr(self.loop, "speed", 10.0 ** self._speed.value))
        self._tool_speed.on_update(lambda _e: setattr(s, "tool_speed", 10.0 ** self._tool_speed.value))

    # -------------------------------------------------------------- streaming
    def _publish(self) -> None:
        s = self.session
        period = 1.0 / s.options.fps
        last_steps, last_status = -1, 0.0
        mesh = self._mesh
        while not self._stop.is_set():
            t0 = time.perf_counter()
            snap = s.snapshot()
            if snap["steps"] != last_steps:
                last_steps = snap["steps"]
                xs = snap["x"][self._vnodes].astype(np.float32)
                u = np.linalg.norm(snap["x"] - s.X0, axis=1)[self._vnodes]
                with self.server.atomic():
                    mesh.vertices = xs
                    self._points.points = xs
                    self._points.colors = _colours(u, max(0.05, float(u.max())))
                    self._sphere.position = tuple(float(c) for c in snap["tool"])
                self.updates += 1
                self.publish_log.append((time.perf_counter(), snap["steps"], snap["t"]))
                if len(self.publish_log) > 4096:
                    del self.publish_log[:2048]
            if t0 - last_status > 0.2:
                last_status = t0
                self._show_status(snap)
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def _show_status(self, snap) -> None:
        s, loop = self.session, self.loop
        F = snap["reaction"]
        p = snap["params"]
        theta = ", ".join(f"{k} {float(getattr(p, k)):.3g}" for k in p._fields)
        state = "paused" if loop.paused else ("**stopped**" if s.stopped else "running")
        patch = ("on at " + ", ".join(f"{v:.2f}" for v in s.patch_centre)) if snap["patch"] else "off"
        self._status.content = (
            f"**{loop.rate:,.0f} steps/s** · real-time factor **{loop.rtf:.2f}** · {state}  \n"
            f"t = {snap['t']:.3f} · Δt = {snap['dt']:.3g} · {snap['steps']:,} steps  \n"
            f"contact force |F| = **{np.linalg.norm(F):.4g}** ({F[0]:.3g}, {F[1]:.3g}, {F[2]:.3g})  \n"
            f"tool at ({snap['tool'][0]:.2f}, {snap['tool'][1]:.2f}, {snap['tool'][2]:.2f}) → target "
            f"({snap['target'][0]:.2f}, {snap['target'][1]:.2f}, {snap['target'][2]:.2f})  \n"
            f"patch {patch} ({s.patch_moves} moves) · θ: {theta}  \n"
            f"mesh updates sent: {self.updates} · step traces: {s.traces['chunk']}")
        msg = snap["message"]
        self._message.content = (f"⚠ **{msg}** — press Reset" if s.stopped else (msg or ""))

    # -------------------------------------------------------------- life cycle
    def start(self) -> "ViewApp":
        self.loop.start()
        self._publisher.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.loop.stop()
        if self._publisher.is_alive():
            self._publisher.join(5.0)
        self.server.stop()


# ------------------------------------------------------------------------------ server helpers
# shared by every browser view (heartfem view, identify view): one way to start, expose and stop
def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (what ``--port 0`` asks for)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host if host not in ("", "0.0.0.0") else "127.0.0.1", 0))
        return sock.getsockname()[1]


def require_viser(command: str, extra: str = "heartfem[view]") -> None:
    """Raise :class:`ViewError` (exit 2 at the command line) unless the optional viser is installed."""
    try:
        import viser  # noqa: F401
    except ImportError as exc:
        raise ViewError(f"{command} needs viser ({exc}); install it with: pip install '{extra}'") from None


def warn_if_exposed(host: str, command: str) -> None:
    """A warning when ``host`` lets other machines reach the app (anything but the loopback)."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        warnings.warn(f"{command} is listening on {host}: anyone who can reach this machine can drive it",
                      stacklevel=3)


def start_server(host: str = "127.0.0.1", port: int = 8080):
    """A viser server on ``host:port`` (``port`` 0: a free one) → ``(server, port, url)``; viser
    serves its bundled client itself, nothing is fetched from the network."""
    import viser  # the optional [view] extra

    if not (0 <= int(port) < 65536):
        raise ViewError(f"--port must be in 0..65535, got {port}")
    server = viser.ViserServer(host=host, port=free_port(host) if port == 0 else int(port), verbose=False)
    port = server.get_port()
    return server, port, f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}/"


def wait_until_stopped(duration: float | None = None) -> None:
    """Block until Ctrl-C, or for ``duration`` seconds (None: until Ctrl-C), then return."""
    try:
        end = None if duration is None else time.perf_counter() + duration
        while end is None or time.perf_counter() < end:
            time.sleep(0.2 if end is None else max(0.0, min(0.2, end - time.perf_counter())))
    except KeyboardInterrupt:
        pass


# ------------------------------------------------------------------------------ the command
def serve(config=None, *, host: str = "127.0.0.1", port: int = 8080, options: ViewOptions = ViewOptions(),
          duration: float | None = None, out=print) -> int:
    """``heartfem view``: build the session, start the app, print its URL, serve until Ctrl-C (or
    ``duration`` seconds).  Bad input raises before anything is served (ConfigError, ViewError)."""
    from .config import load_config
    from .defaults import default_config
    from .schema import x64

    options.check()
    require_viser("heartfem view")
    cfg = load_config(config) if config else default_config()
    warn_if_exposed(host, "heartfem view")
    with x64(options.dtype == "float64"):
        out(f"heartfem view: compiling {cfg.name} ({cfg.source}) …")
        session = Session(cfg, options)
        app = ViewApp(session, host=host, port=port).start()
        out(f"heartfem view: open {app.url}  (Ctrl-C to stop)")
        try:
            wait_until_stopped(duration)
        finally:
            app.stop()
    out("heartfem view: stopped")
    return 0


def add_view_parser(sub, epilog: str = "") -> None:
    """Register ``heartfem view`` on the ``heartfem`` sub-command parsers."""
    v = sub.add_parser("view", help="drag a sphere tool into the heart in the browser (local web app)",
                       description="Start a local web app (viser) where a sphere tool is dragged into a scene "
                                   "— default the Table 1 heart — with the physics at real time, an EFG patch "
                                   "under the tool and θ, Δt sliders that never recompile.", epilog=epilog)
    v.add_argument("config", nargs="?", metavar="CONFIG.toml", help="run config (default: configs/table1_heart.toml)")
    add_server_arguments(v)
    v.add_argument("--no-patch", action="store_true", help="plain FE: no EFG refinement under the tool")
    v.add_argument("--patch-radius", type=float, default=ViewOptions.patch_radius)
    v.add_argument("--patch-spacing", type=float, default=ViewOptions.patch_spacing)
    v.add_argument("--dtype", default="float32", choices=("float32", "float64"),
                   help="precision of the state (default float32, the real-time precision)")
    v.add_argument("--speed", type=float, default=1.0, help="simulated time per wall second (default 1: real time)")
    v.add_argument("--tool-speed", type=float, default=ViewOptions.tool_speed,
                   help="most the tool moves per unit of simulated time (default %(default)s)")
    v.set_defaults(func=_cmd_view)


def add_server_arguments(parser) -> None:
    """The options every browser view has: ``--host``, ``--port``, ``--duration``."""
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8080, help="port (default 8080; 0: a free one)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (default: at Ctrl-C)")


def check_server_arguments(args, error=ViewError) -> None:
    """Refuse a ``--port`` outside 0..65535 or a ``--duration`` that is not positive (``error``: the
    command's bad-input exception)."""
    if not (0 <= args.port < 65536):
        raise error(f"--port must be in 0..65535, got {args.port}")
    if args.duration is not None and not args.duration > 0:
        raise error(f"--duration must be positive, got {args.duration}")


def _cmd_view(args) -> int:
    check_server_arguments(args)
    opts = ViewOptions(patch=not args.no_patch, patch_radius=args.patch_radius, patch_spacing=args.patch_spacing,
                       dtype=args.dtype, speed=args.speed, tool_speed=args.tool_speed)
    return serve(args.config, host=args.host, port=args.port, options=opts, duration=args.duration,
                 out=lambda m: print(m, flush=True))
