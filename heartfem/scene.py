"""Scenes: a mesh, a material density, a list of effects and an integrator → one compiled Model.

``Scene(mesh, effects, ...).compile(integrator)`` returns a :class:`Model`.  Compiling composes
exactly the listed effects at trace time (DESIGN.md decision 3): no damping → the viscous stress
is never traced; no tool → no contact code.  The model owns the physics — forces, constraints,
energies, health — and the placement of an EFG patch; its integrator (bound to it) steps it under
the one driver, :func:`heartfem.stepping.simulate` (DESIGN.md decision 2: θ and Δt traced), and
:mod:`heartfem.stability` says which Δt it tolerates.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import warnings
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from . import stability
from ._compat import moved_names
from .discretize import Discretization, consistent_mass, from_mesh, quadrature_points
from .effects import Bound, Effect
from .efg import build_patch
from .fibres import frames_from_spec
from .forces import elastic_energy, internal_force
from .jacobian import nodal_blocks
from .laws import Params, get_law, params_like
from .stepping import INVERTED, NONFINITE, OK, Integrator, State, get_integrator

__all__ = ["Scene", "Model"]

#: Model methods that became functions of heartfem.stability (deprecated on Model for one release)
_STABILITY_METHODS = ("courant_dt", "rest_stiffness", "omega_max", "damping_rate", "modes", "spectrum",
                      "penalty_omega", "stable_dt", "dt_limit", "check_dt")


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """What to simulate: ``mesh`` (TetMesh), ``effects``, rest ``density`` [mass/length³],
    whether the viscous stress is present (``damping``), and the ``dtype`` of the state.

    ``law``: the elastic law — ``"svk"`` (St Venant–Kirchhoff, eq 2, the default; native CPU
    kernel), ``"clamped_svk"`` (inversion-safe clamped principal stretches), a mapping
    ``{"name": "clamped_svk", "clamp": 0.3}``, an energy law (``"neo_hookean"``, ``"guccione"``,
    ``"holzapfel_ogden"``, whose θ is ``law.Params``) or a law instance (:func:`heartfem.laws.get_law`).

    ``fibres``: the fibre frames an anisotropic law reads, one per quadrature point (per tet for
    linear tets, :func:`heartfem.discretize.quadrature_points` for quadratic ones) — a ``(Q, 3, 3)``
    array (rows f₀, s₀, n₀), ``"lv"`` for the rule-based LV field of :func:`heartfem.fibres.lv_fibres`
    (ENDO/EPI face sets, +60° → −60°), or a mapping of its options (``{"helix_endo": 50, ...}``).

    ``formulation``: ``"standard"`` (one point per linear tet, or the P2 rule), or ``"anp"`` — linear
    tets whose volumetric energy is averaged at the nodes, locking-free near incompressibility
    (:mod:`heartfem.anp`; pure-JAX force, FE scenes without a refinement patch).
    """

    mesh: object
    effects: Sequence[Effect] = ()
    density: float = 1.0
    damping: bool = True
    dtype: str = "float32"
    refinement: object = None  # heartfem.efg.Refinement: an EFG patch (None: plain FE, no EFG code)
    refinement_centre: tuple | None = None
    law: object = "svk"
    fibres: object = None
    formulation: str = "standard"

    def compile(self, integrator="symplectic") -> "Model":
        """A :class:`Model` stepped by ``integrator`` (an :class:`~heartfem.stepping.Integrator` or a
        name in :data:`heartfem.stepping.INTEGRATORS`)."""
        return Model(self, get_integrator(integrator))


class Model:
    """A compiled scene; hashable by identity so it can be a static ``jit`` argument."""

    def __init__(self, scene: Scene, integrator: Integrator):
        self.scene = scene
        self.integrator = integrator
        self.dtype = jnp.dtype(scene.dtype)
        self.damping = bool(scene.damping)
        self.law = get_law(scene.law)
        mesh = scene.mesh
        self.mesh = mesh
        self.n_fe = mesh.n_nodes
        if scene.formulation != "standard" and scene.refinement is not None:
            raise ValueError(f"formulation {scene.formulation!r} is for FE scenes: this scene has an EFG refinement")
        fe_disc = from_mesh(mesh, scene.density, self.dtype, formulation=scene.formulation).with_law(self.law)
        if scene.fibres is not None:
            fe_disc = fe_disc.with_frames((frames_from_spec(mesh, scene.fibres, "Scene.fibres",
                                                            quadrature_points(mesh)),))
        elif getattr(self.law, "anisotropic", False):
            raise ValueError(f"the {self.law.name!r} law is anisotropic: give the Scene fibres "
                             "(\"lv\" for the rule-based LV field, or a (Q, 3, 3) array of frames, one per quadrature point)")
        mass = np.asarray(fe_disc.mass, np.float64)
        body = mass  # what a body force (gravity) loads with: the consistent ρ ∫ N_a for a consistent mass matrix
        if getattr(integrator, "mass_matrix", "lumped") == "consistent":
            body = np.asarray(consistent_mass(mesh, scene.density).sum(axis=1), np.float64).reshape(-1)
        self.bound: list[Bound] = [e.for_scene(scene).bind(mesh, body if e.body_force else mass, self.dtype)
                                   for e in scene.effects]
        self._forces = [b.force for b in self.bound if b.force is not None]
        self._constraints = [b.constrain for b in self.bound if b.constrain is not None]
        self.patch = None
        self._particle_forces = []
        if scene.refinement is not None:
            if fe_disc.frames:
                raise ValueError("fibre frames are for FE scenes only (the EFG points of a refinement carry none yet)")
            if scene.refinement_centre is None:
                raise ValueError("a Scene with a refinement needs refinement_centre")
            keep = np.zeros(mesh.n_nodes, bool)
            for b in self.bound:
                if b.fixed is not None:
                    keep |= b.fixed.any(axis=1)
            self._keep = keep
            self.patch = self._with_law(build_patch(mesh, scene.refinement, scene.refinement_centre,
                                                    density=scene.density, dtype=self.dtype, keep=keep))
            # penalty contact acts on the patch's surface points too (x_s = Σ N x, force spread by N)
            self._particle_forces = [fn for b in self.bound if b.name == "tool" for _, fn in b.terms]
            self._use(self.patch.disc)
        else:
            self._use(fe_disc)
        self.integrator = integrator.bind(self)

    def _use(self, disc: Discretization) -> None:
        self.disc = disc
        self.X = disc.rest if disc.rest is not None else jnp.asarray(self.mesh.points, self.dtype)
        inv = (1.0 / disc.mass)[:, None]
        self._inv_mass = inv if disc.active is None else inv * disc.active

    #: whether :attr:`disc` is another discretization than the compiled one (:meth:`with_disc`)
    other_disc = False

    def with_disc(self, disc: Discretization, other: bool = True) -> "Model":
        """A view of this model running on another (traced) discretization of the same shapes —
        how a moved EFG patch reuses the compiled step, and how BDF2 runs another reference
        geometry.  ``other`` False: ``disc`` is this model's own, passed as a traced argument."""
        view = copy.copy(self)
        view._use(disc)
        view.other_disc = bool(other)
        return view

    def place_patch(self, centre):
        """A new :class:`~heartfem.efg.Patch` of this scene's refinement at ``centre`` (same shapes)."""
        if self.patch is None:
            raise ValueError("this scene has no refinement")
        return self._with_law(build_patch(self.mesh, self.patch.refinement, centre, density=self.scene.density,
                                          dtype=self.dtype, keep=self._keep))

    def _with_law(self, patch):
        return dataclasses.replace(patch, disc=patch.disc.with_law(self.law))

    # -------------------------------------------------------------- physics pieces
    def initial_state(self, x=None, v=None) -> State:
        x = self.X if x is None else jnp.asarray(x, self.dtype)
        v = jnp.zeros_like(x) if v is None else jnp.asarray(v, self.dtype)
        return State(x, v)

    def params(self, params: Params) -> Params:
        """θ as arrays of the model dtype (the same pytree type: :class:`Params`, or an energy law's)."""
        want = getattr(self.law, "Params", None) if getattr(self.law, "energy_law", False) else Params
        if want is not None and hasattr(params, "_fields") and not isinstance(params, want):
            raise TypeError(f"the {self.law.name!r} law takes θ = {want.__name__}{want._fields}, got "
                            f"{type(params).__name__}{params._fields}")
        return params_like(params, (jnp.asarray(p, self.dtype) for p in params))

    def external_force(self, x, v, t):
        N = self.n_fe
        xf, vf = (x, v) if self.patch is None else (x[:N], v[:N])
        f = None
        for fn in self._forces:
            g = fn(xf, vf, t)
            f = g if f is None else f + g
        if self.patch is None or f is None:
            return f
        f = f * self.disc.active[:N]  # nodes under the patch are frozen: no load on them
        f = jnp.concatenate([f, jnp.zeros_like(x[N:])])
        surf = self.disc.surface  # of the discretization in use: a moved patch brings its own
        if self._particle_forces and surf is not None:
            xs = surf.positions(x)
            fs = sum(fn(xs[:, None, :], t)[:, 0, :] for fn in self._particle_forces)
            f = f + surf.spread(fs, x.shape[0])
        return f

    def force(self, x, v, params, t):
        """Total nodal force (N,3): internal (eq 8) plus every effect's."""
        f = internal_force(x, v, params, self.disc, self.damping)
        ext = self.external_force(x, v, t)
        return f if ext is None else f + ext

    def acceleration(self, x, v, params, t):
        return self.force(x, v, params, t) * self._inv_mass

    def constrain(self, state: State, t) -> State:
        x, v = state
        if self.patch is None:
            for c in self._constraints:
                x, v = c(x, v, t)
            return State(x, v)
        N = self.n_fe
        xf, vf = x[:N], v[:N]
        for c in self._constraints:
            xf, vf = c(xf, vf, t)
        return State(jnp.concatenate([xf, x[N:]]), jnp.concatenate([vf, v[N:]]) * self.disc.active)

    def rest_blocks(self, params, wrt: str = "x"):
        """Each node's 3×3 block of ∂f/∂x (or ∂f/∂v) at rest, by ``jax.jacfwd`` (eq 11's J)."""
        return nodal_blocks(self.X, params, self.disc, damping=self.damping and wrt == "v", wrt=wrt)

    def min_det_f(self, x):
        """Smallest ``det F`` over the active quadrature points and where it occurs: the tet index,
        or ``n_tets + point`` for an EFG point (for inversion)."""
        Js = []
        for sup, grad, w in zip(self.disc.supports, self.disc.grads, self.disc.weights):
            J = jnp.linalg.det(jnp.einsum("qki,qkj->qij", x[sup], grad))
            Js.append(J if self.patch is None else jnp.where(w > 0, J, jnp.inf))
        J = jnp.concatenate(Js) if len(Js) > 1 else Js[0]
        k = jnp.argmin(J)
        return J[k], k.astype(jnp.int32)

    def health(self, state: State):
        """``(reason, element)`` of a state: 0 ok, 1 non-finite, 2 inverted element."""
        finite = jnp.all(jnp.isfinite(state.x)) & jnp.all(jnp.isfinite(state.v))
        jmin, k = self.min_det_f(state.x)
        reason = jnp.where(~finite, NONFINITE, jnp.where(jmin <= 0, INVERTED, OK)).astype(jnp.int32)
        return reason, jnp.where(reason == INVERTED, k, -1).astype(jnp.int32)

    def energy(self, state: State, params) -> dict:
        """Kinetic, elastic (the scene's law, default St Venant–Kirchhoff) and effect energies."""
        kin = 0.5 * jnp.sum(self.disc.mass[:, None] * state.v**2)
        out = {"kinetic": kin, "elastic": elastic_energy(state.x, params, self.disc)}
        for b in self.bound:
            if b.potential is not None:
                out[b.name] = b.potential(state.x)
        out["total"] = sum(out.values())
        return out

    @property
    def contact_on_patch(self) -> bool:
        """Whether a penalty tool also acts on the EFG patch's surface points."""
        return bool(self._particle_forces)

    def held(self) -> np.ndarray:
        """``(n, 3)`` bool: components held by an effect (FixedNodes) or frozen by a patch (the FE
        nodes under it and the unused particle slots) — the degrees of freedom that do not move."""
        fixed = np.zeros((self.mesh.n_nodes, 3), bool)
        for b in self.bound:
            if b.fixed is not None:
                fixed |= b.fixed
        if self.patch is None:
            return fixed
        frozen = np.asarray(self.disc.active)[:, 0] == 0
        return np.concatenate([fixed, np.zeros((self.disc.n_nodes - self.n_fe, 3), bool)]) | frozen[:, None]

    # -------------------------------------------------------------- stepping
    def prepare(self, params, dt):
        """The integrator's solver state for (θ, Δt) from rest (:meth:`Integrator.init`)."""
        return self.integrator.init(self, self.initial_state(), self.params(params), dt, 0.0)

    def __call__(self, state: State, params, dt, t, aux=None) -> State:
        """One step of the integrator from ``t`` (a convenience for explicit schemes; runs are
        :func:`heartfem.simulate`'s): ``aux`` the solver state of :meth:`prepare` (computed if None)."""
        if aux is None:
            aux = self.prepare(params, dt)
        return self.integrator.step(self, state, aux, params, dt, t)[0]

    def __getattr__(self, name):
        if name in _STABILITY_METHODS:
            warnings.warn(f"Model.{name} moved to heartfem.stability.{name}(model, ...); call it from there "
                          "(the method is removed in the next release)", DeprecationWarning, stacklevel=2)
            return functools.partial(getattr(stability, name), self)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def rhs(self, t, y, params):
        """ODE right-hand side ``d(x, v)/dt = (v, f/m)`` with constraints, for diffrax."""
        x, v = y
        x, v = self.constrain(State(x, v), t)
        a = self.acceleration(x, v, params, t)
        _, a = self.constrain(State(x, a), t)  # fixed nodes: zero acceleration
        _, vv = self.constrain(State(x, v), t)
        return (vv, a)


__getattr__ = moved_names(__name__, {
    "simulate": "heartfem.stepping", "Trajectory": "heartfem.stepping", "StabilityError": "heartfem.stepping",
    "OK": "heartfem.stepping", "NONFINITE": "heartfem.stepping", "INVERTED": "heartfem.stepping",
    "REASONS": "heartfem.stepping", "DtLimit": "heartfem.stability", "Modes": "heartfem.stability",
})
