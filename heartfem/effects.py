"""Effects a scene can contain (DESIGN.md decision 3): each adds forces or constraints.

An :class:`Effect` is a small frozen description (hashable, config-friendly: set *names* or
index lists, numbers, waveform tables).  :meth:`Effect.bind` resolves it against a mesh into a
:class:`Bound` effect holding device arrays, which the compiled step calls:

* ``force(x, v, t) → (N,3)`` external force [force], or None when the effect has none;
* ``constrain(x, v, t) → (x, v)`` projection applied after each update (fixed nodes);
* ``local_terms()`` → ``[(support (M,K), fn(x_local (K,3), t, *data_e) → (K,3), data)]``, the force
  as a sum of local terms, so the implicit and static solvers get its tangent from ``jax.jacfwd``
  term by term; ``data``: per-term arrays ``(M, ...)`` mapped with the terms (e.g. the active
  stress's rest gradients and fibres), ``()`` for most effects;
* ``potential(x)`` for energy accounting (gravity).

Time dependence uses piecewise-linear waveforms ``(times, values)``, held constant outside the
table: a load ramped up and released is ``times=(0, 0.5, 0.5001), values=(0, 1, 0)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from typing import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from .discretize import p2_group, quadrature_points, tet_group
from .elements import tri6_shape, tri6_shape_grad, triangle_rule
from .fibres import frames_from_spec

__all__ = [
    "Effect",
    "Bound",
    "Gravity",
    "FixedNodes",
    "NodalLoad",
    "Pressure",
    "SphereTool",
    "InteractiveTool",
    "ToolBound",
    "sphere_contact",
    "ActiveStress",
    "RobinSupport",
    "face_mass",
    "twitch",
    "waveform",
]

NodeSpec = str | Sequence[int]


def waveform(times, values, dtype) -> Callable:
    """Piecewise-linear ``w(t)`` through ``(times[i], values[i])``; values may be (T,) or (T,D)."""
    ts = np.asarray(times, dtype=np.float64).reshape(-1)
    vs = np.asarray(values, dtype=np.float64)
    if vs.shape[0] != ts.size or ts.size == 0:
        raise ValueError(f"waveform: {ts.size} times but {vs.shape[0]} values")
    if np.any(np.diff(ts) < 0):
        raise ValueError(f"waveform: times must be non-decreasing, got {ts.tolist()}")
    tj, vj = jnp.asarray(ts, dtype), jnp.asarray(vs, dtype)
    if ts.size == 1:
        return lambda t: vj[0]

    def w(t):
        # jnp.interp's formula (clamped ends; a repeated time is a jump), but the interval found by
        # counting knots ≤ t — one fused comparison instead of searchsorted's while loop, which
        # costs a few µs in every step of a time loop (T is a handful of key times)
        i = jnp.clip(jnp.sum(tj <= t), 1, ts.size - 1)
        t0, t1, v0, v1 = tj[i - 1], tj[i], vj[i - 1], vj[i]
        dt = t1 - t0
        s = jnp.where(dt > 0, jnp.clip((t - t0) / jnp.where(dt > 0, dt, 1), 0, 1), (t >= t1).astype(tj.dtype))
        return v0 + s * (v1 - v0)

    return w


def resolve_nodes(mesh, spec: NodeSpec, what: str) -> np.ndarray:
    if isinstance(spec, str):
        if spec == "surface":
            return np.unique(mesh.boundary_faces_quadratic())  # mid-edge nodes too, on a quadratic mesh
        return np.asarray(mesh.node_set(spec))
    idx = np.unique(np.asarray(spec, dtype=np.int64))
    if idx.size and (idx.min() < 0 or idx.max() >= mesh.n_nodes):
        raise ValueError(f"{what}: node indices must lie in [0, {mesh.n_nodes}), got {idx.min()}..{idx.max()}")
    return idx


@dataclasses.dataclass
class Bound:
    """An effect resolved on a mesh; the compiled step calls these (all optional)."""

    name: str
    force: Callable | None = None
    constrain: Callable | None = None
    potential: Callable | None = None
    terms: list = dataclasses.field(default_factory=list)
    fixed: np.ndarray | None = None  # (N,3) bool mask of held components (for the static solver)
    penalty_omega: float = 0.0  # max sqrt(k/m) of a penalty contact (for the Δt limit)
    penalty_k: float = 0.0  # the penalty stiffness k itself
    rate_terms: list = dataclasses.field(default_factory=list)  # [(support, fn(xl, vl, t, *data), data)]: v-dependent

    def local_terms(self):
        """``[(support, fn, data)]``: ``terms`` with ``data = ()`` where an entry gives none."""
        return [t if len(t) == 3 else (t[0], t[1], ()) for t in self.terms]


class Effect:
    """Abstract effect; subclasses are frozen dataclasses and implement :meth:`bind`.

    ``bind(mesh, mass, dtype)`` gets the lumped nodal masses; a ``body_force`` (gravity) gets the
    masses its integrator's mass matrix implies (the row sums ρ ∫ N_a of a consistent one)."""

    body_force = False

    def bind(self, mesh, mass: np.ndarray, dtype) -> Bound:  # pragma: no cover - abstract
        raise NotImplementedError

    def for_scene(self, scene) -> "Effect":
        """This effect as ``scene`` binds it (an effect that takes a default from its scene, e.g.
        :class:`ActiveStress`'s fibres, returns a copy with it filled in)."""
        return self


def _scatter(support, n_nodes, fn, data=()):
    """Nodal forces ``(n_nodes,3)`` of local terms ``fn(x[support] (M,K,3), t) → (M,K,3)``, summed.

    One-node terms (K = 1: loads, the tool) are evaluated at every node and weighted by how often
    each node is a term: the same sum without a gather and a scatter in every step (fn must then
    be finite at the other nodes too)."""
    support = np.asarray(support)
    if support.shape[1] == 1:
        count = np.zeros((n_nodes, 1))
        np.add.at(count, support[:, 0], 1.0)

        def force(x, v, t):
            return fn(x[:, None, :], t)[:, 0, :] * jnp.asarray(count, x.dtype)

        return force
    sup = jnp.asarray(support, jnp.int32)

    def force(x, v, t):
        fl = fn(x[sup], t, *data)
        return jnp.zeros((n_nodes, 3), x.dtype).at[sup].add(fl)

    return force


@dataclasses.dataclass(frozen=True)
class Gravity(Effect):
    """Body force ``f_a = m_a g`` (g [length/time²])."""

    g: tuple[float, float, float] = (0.0, 0.0, -9.81)

    body_force = True

    def bind(self, mesh, mass, dtype):
        mg = jnp.asarray(np.asarray(mass)[:, None] * np.asarray(self.g)[None, :], dtype)
        return Bound(
            "gravity",
            force=lambda x, v, t: mg,
            potential=lambda x: -jnp.sum(mg * x),
            terms=[(np.arange(mesh.n_nodes)[:, None], None)],  # constant: no tangent
        )


@dataclasses.dataclass(frozen=True)
class FixedNodes(Effect):
    """Homogeneous Dirichlet condition: the nodes keep their rest positions, zero velocity.

    ``components``: which of x, y, z (0, 1, 2) are held; a subset gives a sliding condition
    (e.g. a base held only in z slides in its plane).
    """

    nodes: NodeSpec = "bottom"
    components: tuple[int, ...] = (0, 1, 2)

    def bind(self, mesh, mass, dtype):
        idx = resolve_nodes(mesh, self.nodes, "FixedNodes")
        if idx.size == 0:
            raise ValueError(f"FixedNodes({self.nodes!r}) selects no node")
        comps = sorted(set(int(c) for c in self.components))
        if not comps or comps[0] < 0 or comps[-1] > 2:
            raise ValueError(f"FixedNodes.components must be a non-empty subset of (0, 1, 2), got {self.components}")
        free = np.ones((mesh.n_nodes, 3))
        free[np.ix_(idx, comps)] = 0.0
        freej = jnp.asarray(free, dtype)
        X = jnp.asarray(mesh.points, dtype)

        def constrain(x, v, t):
            return X + freej * (x - X), freej * v

        return Bound(f"fixed[{self.nodes}]" if isinstance(self.nodes, str) else "fixed", constrain=constrain,
                     fixed=free == 0.0)


@dataclasses.dataclass(frozen=True)
class NodalLoad(Effect):
    """A time-varying force on a node set: total ``force · w(t)``, shared equally by its nodes.

    ``force``: (3,) total force [force]; ``times``/``values``: waveform w(t) (dimensionless).
    """

    nodes: NodeSpec
    force: tuple[float, float, float]
    times: tuple[float, ...] = (0.0,)
    values: tuple[float, ...] = (1.0,)

    def bind(self, mesh, mass, dtype):
        idx = resolve_nodes(mesh, self.nodes, "NodalLoad")
        if idx.size == 0:
            raise ValueError(f"NodalLoad({self.nodes!r}) selects no node")
        w = waveform(self.times, self.values, dtype)
        per = jnp.asarray(np.asarray(self.force, np.float64) / idx.size, dtype)

        def fn(xl, t):
            return jnp.broadcast_to(per * w(t), xl.shape)

        return Bound("load", force=_scatter(idx[:, None], mesh.n_nodes, fn), terms=[(idx[:, None], None)])


def _pressure_face_forces(xf, p):
    """Follower pressure on triangles ``xf (..., 3, 3)``: each vertex gets ``−p A n / 3``.

    ``A n = ½ (x1 − x0) × (x2 − x0)`` from the deformed surface, n the outward normal of the
    body, so positive p pushes the surface inward (a cavity pressure on ENDO inflates the wall).
    """
    an = 0.5 * jnp.cross(xf[..., 1, :] - xf[..., 0, :], xf[..., 2, :] - xf[..., 0, :])
    f = -(p / 3.0)[..., None] * an if jnp.ndim(p) else -(p / 3.0) * an
    return jnp.broadcast_to(f[..., None, :], xf.shape)


#: the quadratic triangle's follower-pressure quadrature: N_a (degree 2) × x_u × x_v (degree 2)
_TRI6_BARY, _TRI6_W = triangle_rule(4)
_TRI6_N, _TRI6_DN = tri6_shape(_TRI6_BARY), tri6_shape_grad(_TRI6_BARY)  # (q, 6), (q, 6, 2)


def _pressure_face6_forces(xf, p):
    """Follower pressure on quadratic (6-node) triangles ``xf (..., 6, 3)``: node a gets
    ``f_a = −p ∫ N_a n dA = −p · ½ Σ_q w_q N_a(q) (x_u × x_v)(q)`` (exact: degree-4 rule); the
    3-node formula of :func:`_pressure_face_forces` is this with linear N."""
    N, dN, w = (jnp.asarray(a, xf.dtype) for a in (_TRI6_N, _TRI6_DN, _TRI6_W))
    xu = jnp.einsum("qk,...kd->...qd", dN[..., 0], xf)
    xv = jnp.einsum("qk,...kd->...qd", dN[..., 1], xf)
    an = jnp.cross(xu, xv)  # (..., q, 3)
    f = 0.5 * jnp.einsum("q,qa,...qd->...ad", w, N, an)
    return -(p[..., None, None] if jnp.ndim(p) else p) * f


@dataclasses.dataclass(frozen=True)
class Pressure(Effect):
    """Follower pressure ``p(t)`` [force/length²] on a face set, normals from the deformed surface
    (6-node faces on a quadratic mesh, integrated exactly)."""

    faces: str
    times: tuple[float, ...] = (0.0,)
    values: tuple[float, ...] = (1.0,)

    def bind(self, mesh, mass, dtype):
        tri = np.asarray(mesh.face_set_quadratic(self.faces))
        if tri.size == 0:
            raise ValueError(f"Pressure({self.faces!r}): the face set is empty")
        w = waveform(self.times, self.values, dtype)
        face = _pressure_face6_forces if tri.shape[1] == 6 else _pressure_face_forces
        fn = lambda xl, t: face(xl, w(t))  # noqa: E731
        return Bound(f"pressure[{self.faces}]", force=_scatter(tri, mesh.n_nodes, fn), terms=[(tri, fn)])


def face_mass(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(F, K, K)`` face mass ``∫_f N_a N_b dA`` at rest of 3-node (``A (1 + δ_ab)/12``) or 6-node
    triangles (degree-4 rule on the curved face, exact on a flat one)."""
    X = np.asarray(points, np.float64)[np.asarray(faces)]
    if faces.shape[1] == 3:
        area = 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
        return area[:, None, None] * (np.ones((3, 3)) + np.eye(3))[None] / 12.0
    xu = np.einsum("qk,fkd->fqd", _TRI6_DN[..., 0], X)
    xv = np.einsum("qk,fkd->fqd", _TRI6_DN[..., 1], X)
    dA = 0.5 * np.linalg.norm(np.cross(xu, xv), axis=-1)  # (F, q): ½ |x_u × x_v| per unit rule weight
    return np.einsum("q,fq,qa,qb->fab", _TRI6_W, dA, _TRI6_N, _TRI6_N)


def _rest_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit outward normals ``(F, 3)`` of the faces' corner triangles at rest."""
    X = np.asarray(points, np.float64)[np.asarray(faces)[:, :3]]
    n = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _robin_forces(xl, vl, t, Xl, Mf, n, k, c):
    """``f_a = −Σ_b M_ab [K (x_b − X_b) + C v_b]`` on one face, ``K = k_n n⊗n + k_t (I − n⊗n)`` (and C)."""
    P = n[..., :, None] * n[..., None, :]
    Id = jnp.broadcast_to(jnp.eye(3, dtype=xl.dtype), P.shape)
    Kd = k[0] * P + k[1] * (Id - P)
    out = jnp.einsum("...ab,...ij,...bj->...ai", Mf, Kd, xl - Xl)
    if vl is not None:
        Cd = c[0] * P + c[1] * (Id - P)
        out = out + jnp.einsum("...ab,...ij,...bj->...ai", Mf, Cd, vl)
    return -out


@dataclasses.dataclass(frozen=True)
class RobinSupport(Effect):
    """A spring–damper (Robin) support on a face set: the traction per rest area

        t = −[k_n (n₀·u) n₀ + k_t (u − (n₀·u) n₀)] − [c_n (n₀·v) n₀ + c_t (v − (n₀·v) n₀)],   u = x − X,

    with n₀ the rest normal, integrated with the consistent face mass (:func:`face_mass`).  It
    holds a heart as the pericardium (the epicardium along its normal, k_t = 0) and the great
    vessels (the base in every direction) do — the usual closure of cardiac elastodynamics
    (e.g. Pfaller et al. 2019, Biomech Model Mechanobiol 18:503) in place of clamping.  Units:
    ``stiffness`` k_n, ``tangential_stiffness`` k_t [force/length³], ``damping`` c_n,
    ``tangential_damping`` c_t [force·time/length³].  Linear in (x, v): implicit schemes get its
    exact tangent, with the damper tied to the positions, from ``jax.jacfwd`` of the local term."""

    faces: str
    stiffness: float = 0.0
    tangential_stiffness: float = 0.0
    damping: float = 0.0
    tangential_damping: float = 0.0

    def bind(self, mesh, mass, dtype):
        ks = (self.stiffness, self.tangential_stiffness, self.damping, self.tangential_damping)
        if not all(np.isfinite(q) and q >= 0 for q in ks) or not any(q > 0 for q in ks):
            raise ValueError(f"RobinSupport({self.faces!r}): stiffnesses and dampings must be ≥ 0 and not all "
                             f"zero, got k = ({ks[0]}, {ks[1]}), c = ({ks[2]}, {ks[3]})")
        tri = np.asarray(mesh.face_set_quadratic(self.faces))
        if tri.size == 0:
            raise ValueError(f"RobinSupport({self.faces!r}): the face set is empty")
        pts = np.asarray(mesh.points, np.float64)
        Mf = face_mass(pts, tri)
        k, c = jnp.asarray(ks[:2], dtype), jnp.asarray(ks[2:], dtype)
        data = (jnp.asarray(pts[tri], dtype), jnp.asarray(Mf, dtype), jnp.asarray(_rest_normals(pts, tri), dtype))
        damped = ks[2] > 0 or ks[3] > 0
        fn = lambda xl, vl, t, Xl, M, n: _robin_forces(xl, vl if damped else None, t, Xl, M, n, k, c)  # noqa: E731
        sup = jnp.asarray(tri, jnp.int32)

        def force(x, v, t):
            fl = fn(x[sup], None if v is None else v[sup], t, *data)
            return jnp.zeros((mesh.n_nodes, 3), x.dtype).at[sup].add(fl)

        # explicit Δt: a node's spring k·(its face area) on its mass, and a damper's rate c·area/m
        area = np.zeros(mesh.n_nodes)
        np.add.at(area, tri.reshape(-1), Mf.sum(axis=2).reshape(-1))
        on = area > 0
        m = np.asarray(mass, np.float64)[on]
        w = max(float(np.sqrt(max(ks[:2]) * area[on] / m).max()), float((max(ks[2:]) * area[on] / m).max()))
        return Bound(f"robin[{self.faces}]", force=force, rate_terms=[(tri, fn, data)], penalty_omega=w,
                     penalty_k=float(max(ks[:2]) * area.max()))


@dataclasses.dataclass(frozen=True)
class SphereTool(Effect):
    """A rigid sphere moving along a piecewise-linear path, with penalty contact.

    Node a at distance d from the centre c(t) inside the radius R receives
    ``f_a = k (R − d) (x_a − c)/d`` (k [force/length]); the reaction on the tool is ``−Σ f_a``.
    ``centers``: (T,3) key positions at ``times``; ``nodes``: set the tool can touch.
    """

    radius: float
    stiffness: float
    times: tuple[float, ...]
    centers: tuple[tuple[float, float, float], ...]
    nodes: NodeSpec = "surface"

    def bind(self, mesh, mass, dtype):
        if not (self.radius > 0 and self.stiffness > 0):
            raise ValueError(f"SphereTool: radius and stiffness must be positive, got {self.radius}, {self.stiffness}")
        idx = resolve_nodes(mesh, self.nodes, "SphereTool")
        c = waveform(self.times, np.asarray(self.centers, np.float64).reshape(-1, 3), dtype)
        R, k = self.radius, self.stiffness

        def fn(xl, t):
            d = xl - c(t).reshape((1,) * (xl.ndim - 1) + (3,))
            r = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
            safe = jnp.where(r > 0, r, 1.0)
            return k * jnp.maximum(R - r, 0.0) * d / safe

        w = float(np.sqrt(k / np.asarray(mass)[idx].min())) if idx.size else 0.0
        return Bound("tool", force=_scatter(idx[:, None], mesh.n_nodes, fn), terms=[(idx[:, None], fn)],
                     penalty_omega=w, penalty_k=float(k))

    def center(self, t):
        """Tool centre at time(s) t, (…,3) numpy."""
        cs = np.asarray(self.centers, np.float64).reshape(-1, 3)
        return np.stack([np.interp(t, self.times, cs[:, d]) for d in range(3)], axis=-1)


def sphere_contact(xl, c, R, k):
    """Penalty contact of a rigid sphere (centre ``c (3,)``, radius ``R`` [length], stiffness ``k``
    [force/length]) on points ``xl (..., 3)``: ``f = k (R − d) (x − c)/d`` inside the sphere, 0
    outside (d = |x − c|); returns ``(..., 3)`` forces [force] — :class:`SphereTool`'s law."""
    d = xl - jnp.reshape(c, (1,) * (xl.ndim - 1) + (3,))
    r = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
    safe = jnp.where(r > 0, r, 1.0)
    return k * jnp.maximum(R - r, 0.0) * d / safe


@dataclasses.dataclass(frozen=True)
class InteractiveTool(Effect):
    """A rigid sphere driven at run time: :class:`SphereTool`'s penalty contact whose centre (and,
    if given, radius and stiffness) is a *traced input* of the compiled step instead of a path
    baked into it — a user's hand, a haptic device, a controller.

    ``radius`` R [length], ``stiffness`` k [force/length]: the nominal values (the explicit Δt
    limit reads k); ``centre`` (3,): where the tool is when no input is given; ``nodes``: the set
    it can touch.  :meth:`bind` returns a :class:`ToolBound` named ``"tool"`` (so a scene's EFG
    patch gets the contact on its surface points too).  The input is given around the code that
    *traces* the step, as an ordinary argument of the jitted function::

        tool = next(b for b in model.bound if isinstance(b, ToolBound))

        @jax.jit
        def step(state, params, dt, t, c):          # c: (3,) traced
            with tool.driven(c):
                return model(state, params, dt, t)

    A new ``c`` reuses the executable (DESIGN.md decision 2); ``driven`` holds the input per
    thread and only while the block runs, so no tracer outlives its trace."""

    radius: float
    stiffness: float
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nodes: NodeSpec = "surface"

    def bind(self, mesh, mass, dtype):
        if not (self.radius > 0 and self.stiffness > 0):
            raise ValueError(f"InteractiveTool: radius and stiffness must be positive, got {self.radius}, "
                             f"{self.stiffness}")
        c0 = np.asarray(self.centre, np.float64).reshape(-1)
        if c0.size != 3 or not np.all(np.isfinite(c0)):
            raise ValueError(f"InteractiveTool.centre must be three finite coordinates, got {self.centre}")
        idx = resolve_nodes(mesh, self.nodes, "InteractiveTool")
        bound = ToolBound("tool", penalty_omega=float(np.sqrt(self.stiffness / np.asarray(mass)[idx].min()))
                          if idx.size else 0.0, penalty_k=float(self.stiffness))
        bound.nodes, bound.defaults = idx, (jnp.asarray(c0, dtype), self.radius, self.stiffness)

        def fn(xl, t):
            c, R, k = bound.inputs()
            return sphere_contact(xl, jnp.asarray(c, xl.dtype), R, k)

        bound.force = _scatter(idx[:, None], mesh.n_nodes, fn)
        bound.terms = [(idx[:, None], fn)]
        return bound


@dataclasses.dataclass
class ToolBound(Bound):
    """A bound :class:`InteractiveTool`: ``force``/``terms`` read the tool's inputs given by
    :meth:`driven` (the effect's own values outside it); ``nodes``: the node indices it touches."""

    nodes: np.ndarray | None = None
    defaults: tuple = ()
    _local: threading.local = dataclasses.field(default_factory=threading.local, repr=False)

    def inputs(self) -> tuple:
        """``(centre, radius, stiffness)`` in force now (traced inside a :meth:`driven` block)."""
        stack = getattr(self._local, "stack", None)
        return stack[-1] if stack else self.defaults

    @contextlib.contextmanager
    def driven(self, centre, radius=None, stiffness=None):
        """Within the block the tool is at ``centre (3,)`` (and has ``radius``/``stiffness`` when
        given): arrays, traced when the block runs under ``jax.jit``."""
        c0, R0, k0 = self.defaults
        stack = self._local.__dict__.setdefault("stack", [])
        stack.append((centre, R0 if radius is None else radius, k0 if stiffness is None else stiffness))
        try:
            yield self
        finally:
            stack.pop()

    def contact(self, points):
        """The tool's forces ``(..., 3)`` on world points ``(..., 3)`` with the inputs in force
        (for the reaction on the tool, ``−Σ f``)."""
        c, R, k = self.inputs()
        return sphere_contact(points, jnp.asarray(c, points.dtype), R, k)


def twitch(peak: float, onset: float, duration: float, *, points: int = 33) -> tuple[tuple, tuple]:
    """``(times, values)`` of a single active-tension twitch for :class:`ActiveStress`:
    ``T(t) = peak · sin²(π (t − onset) / duration)`` for ``onset ≤ t ≤ onset + duration``, 0 outside
    — a smooth rise and decay with zero slope at both ends (the shape of a calcium-driven twitch,
    e.g. the activation curves of cardiac benchmark studies), sampled at ``points`` knots of the
    piecewise-linear table (33: within 0.3 % of the curve's peak).  Units: ``peak`` [stress],
    ``onset``, ``duration`` [time]."""
    if not (np.isfinite(peak) and peak >= 0 and np.isfinite(onset) and duration > 0 and points >= 3):
        raise ValueError(f"twitch: need peak ≥ 0, a finite onset, duration > 0 and points ≥ 3, got "
                         f"peak = {peak}, onset = {onset}, duration = {duration}, points = {points}")
    t = onset + duration * np.linspace(0.0, 1.0, int(points))
    v = peak * np.sin(np.pi * (t - onset) / duration) ** 2
    v[0] = v[-1] = 0.0
    return tuple(float(q) for q in t), tuple(float(q) for q in v)


def _active_forces(xl, t, grad, weight, fibre, tension):
    """Active-stress forces at quadrature points, ``xl (..., K, 3)`` each point's support:
    ``f_k = −w P_a ∇N_k`` with ``P_a = T(t) F (f₀ ⊗ f₀)``, i.e. ``−∂/∂x`` of the energy
    ``w · ½ T (I₄f − 1)`` at fixed t."""
    F = jnp.einsum("...ki,...kj->...ij", xl, grad)
    Ff = jnp.einsum("...ij,...j->...i", F, fibre)  # F f₀
    T = tension(t)
    return -(T * weight)[..., None, None] * Ff[..., None, :] * jnp.einsum("...kj,...j->...k", grad, fibre)[..., None]


@dataclasses.dataclass(frozen=True)
class ActiveStress(Effect):
    """Active tension along the fibres: second Piola stress ``S_a = T_a(t) f₀ ⊗ f₀`` (MODEL.md §9), the
    usual driver of systole in place of a suction.  ``times``, ``values``: the tension curve T_a(t)
    [stress], piecewise linear; ``fibres``: the frames per quadrature point — ``"lv"`` (the
    rule-based field of :func:`heartfem.fibres.lv_fibres`), a mapping of its options, or a
    ``(Q, 3, 3)`` array (rows f₀, s₀, n₀; only f₀ acts); None (the default): the Scene's own
    ``fibres`` (those its law reads), or ``"lv"`` when the Scene has none.  The mesh's own quadrature (one point per
    linear tet; the P2 rule of :func:`heartfem.discretize.p2_group` for quadratic tets).  At fixed
    t the force is conservative (energy ½ T (I₄f − 1) per rest volume), so implicit and static
    solvers get its tangent from ``jax.jacfwd`` of the local term."""

    times: tuple[float, ...] = (0.0,)
    values: tuple[float, ...] = (0.0,)
    fibres: object = None

    def for_scene(self, scene) -> "ActiveStress":
        if self.fibres is not None:
            return self
        return dataclasses.replace(self, fibres="lv" if scene.fibres is None else scene.fibres)

    def bind(self, mesh, mass, dtype):
        pts, tets = np.asarray(mesh.points, np.float64), np.asarray(mesh.tets)
        group = tet_group(pts, tets) if tets.shape[1] == 4 else p2_group(pts, tets)
        frames = frames_from_spec(mesh, "lv" if self.fibres is None else self.fibres, "ActiveStress.fibres",
                                  quadrature_points(mesh))
        tension = waveform(self.times, self.values, dtype)
        data = (jnp.asarray(group.grad, dtype), jnp.asarray(group.weight, dtype), jnp.asarray(frames[:, 0], dtype))
        fn = lambda xl, t, g, w, f: _active_forces(xl, t, g, w, f, tension)  # noqa: E731
        sup = np.asarray(group.support)
        return Bound("active_stress", force=_scatter(sup, mesh.n_nodes, fn, data), terms=[(sup, fn, data)])

