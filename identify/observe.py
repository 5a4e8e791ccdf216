"""Observation model: the patient's LV simulated through the cycle, and its distance to the observed surfaces.

Forward model (:class:`CycleModel`)
-----------------------------------
The patient mesh is in the heart frame (z from apex to base, the valve plane at the BASE face
set); the base is clamped (``base="fixed"``) or held along the axis and free to slide in its plane
(``base="sliding"``: the lowest node is also held in x, y and one base node in y, which removes
the in-plane rigid modes). The wall's motion is integrated with :class:`heartfem.stepping.BDF2`,
damper and inertia included (``substeps`` steps per gate interval; a heart's elastic waves are far
faster than the cycle and its damper makes explicit steps microseconds long). Two beats:

* ``load = "active"`` (the default; MODEL.md §9): the wall contracts. Active tension
  ``T(t) = T_max sin²(π (t − onset)/duration)`` acts along rule-based fibres whose helix angle runs
  linearly from ``helix[0]`` at ENDO to ``helix[1]`` at EPI (:func:`heartfem.fibres.lv_fibres`), on a
  compressible neo-Hookean wall whose small-strain Lamé moduli are θ's λ, μ (shear μ, bulk
  κ = λ + 2μ/3; the paper's St Venant–Kirchhoff law softens in compression and its Newton fails in
  isovolumic contraction), with the paper's viscous stress (φ, ψ). The cavity pressure is an
  unknown coupled to the cavity volume (:mod:`heartfem.circulation`): a three-element Windkessel
  aorta (R_p, C, Z_c) behind an aortic valve, an atrium behind a mitral valve — smooth valves that
  open with the pressure across them, so the motion is a smooth function of every parameter.
  Isovolumic contraction, ejection, isovolumic relaxation and filling follow. The beat starts at
  the R wave from the mesh, the end-diastolic frame. By default the mesh is taken as stress-free:
  pressures are gauge pressures above the end-diastolic one (``p_art0`` the aortic pressure at the
  R wave minus EDP), so the atrium sits at 0 and the loop closes at the mesh, and the wall stress
  of the filling pressure is neglected. With ``unloaded`` the mesh is the wall loaded by the
  end-diastolic pressure ``edp``: its stress-free reference X(θ) is found for every θ by
  :func:`heartfem.unload` (inverse elastostatics, Govindjee & Mihalic 1996; the base held as in the
  beat), and the wall's law, damper and fibres are evaluated from X
  (:func:`heartfem.reference_discretization`) while the motion starts at the mesh, in equilibrium
  under EDP; pressures are then absolute (the atrium, the aorta's outflow and the R-wave cavity at
  EDP: the circulation depends on pressure differences only, so its flows are the gauge beat's).
  The active tension stays a second Piola stress on the imaged (ED) fibres, T f ⊗ f per ED volume:
  the tension is measured from the end-diastolic sarcomere length. X(θ) is differentiable in θ
  (implicit-function theorem) but a host solve: the fit runs it outside a jit
  (:func:`residual_function`, :func:`identify.fit.jittable`).
  ``positions(θ, (T_max, R_p, C))`` takes the three as traced nuisances: the model runs at its own
  reference tension ``spec.t_max``, and a beat of tension T is the same motion with every stress
  scaled by k = spec.t_max / T (moduli, dampers, pressures; R × k, C / k) — exact but for inertia
  (a 20 % change of reference moves the surfaces by < 0.05 mm; tests/test_beat.py).
* ``load = "suction"``: the paper's passive wall (St Venant–Kirchhoff with its Kelvin–Voigt damper)
  pulled inward by an ENDO follower pressure ``p(t) = −p_sys · w(t/rr)`` (``w`` the clinical-shaped
  systolic waveform :func:`volume_waveform`, or a user's table). The images then fix only θ / p_sys.

Frames (``average``): a clinical gate sums the counts of its whole window, so by default each
frame is the mean of the state over its gate ``[g, g + 1) · rr / F`` — exact window means of the
piecewise-linear trajectory saved at every step (:func:`heartfem.stepping.window_weights`).
``average = False`` samples the gates' starts instead (gate 0: the rest state).

Units: mm, s, MPa (N/mm²) and t/mm³, so θ = (λ, μ) in MPa and (φ, ψ) in MPa·s; the paper's heart
(λ = 0.04, μ = 1.6e-3) is then a 40 kPa / 1.6 kPa wall, and ρ = 1e-9 t/mm³ is water.

Loss (:func:`residuals`)
------------------------
For each observed frame f and each predicted surface node p (the ENDO and EPI nodes of the mesh,
the mid-edge nodes of a quadratic mesh's faces included)
the residual is the signed distance from p to the observed surface of the same name:
``r = n̂ · (p − q)`` at the closest point q on the nearest of the ``k`` triangles whose centroids
are nearest (exact point-to-triangle, Ericson's regions; differentiable almost everywhere: the
candidate set and the region are locally constant). Each frame's residuals are multiplied by
``sqrt(w_f)``; the robust option replaces r by ``sign(r) √(2 ρ_δ(r))`` with Huber's ρ_δ, so the
sum of squares is the Huber loss. Frame 0 defines the mesh and carries no information about θ;
it is left out by default — but it does measure how far the mesh's own rest surface lies from the
surfaces it was built from, and ``Observation.with_rest_offset`` (the fit job's default,
``fit.rest_offset``) subtracts that per-node rest distance from every frame's residual.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from heartfem import Params
from heartfem.discretize import quadrature_points
from heartfem.circulation import MMHG, Windkessel, initial_solver_state
from heartfem.effects import ActiveStress, FixedNodes, Pressure, twitch
from heartfem.laws import NeoHookeanParams
from heartfem.stepping import BDF2, Trajectory, gate_windows, simulate, window_weights
from heartfem.unloading import UnloadingError, reference_discretization, unload
from heartfem.mesh import TetMesh
from heartfem.scene import Scene

from .geometry import closest_on_triangles
from .spect import StudyError
from .surfaces import LVAxis, Reconstruction

__all__ = ["WAVE_PHASE", "WAVE_VALUE", "LOADS", "NUISANCES", "volume_waveform", "CycleSpec", "CycleModel", "Observation", "signed_distance",
           "TRI6_SPLIT", "surface_triangles",
           "residuals", "residual_function", "with_host_reference", "correlation_inflation", "check_gates", "heart_frame"]

# Normalised systolic load over one R–R interval (phase, w): a clinical LV volume curve turned
# upside down (w = 1 − (V − V_es)/(V_ed − V_es)): ejection to end-systole at 0.35, rapid filling
# to 70 % by 0.55, diastasis, atrial kick from 0.85.
WAVE_PHASE = (0.0, 0.05, 0.12, 0.20, 0.28, 0.35, 0.40, 0.47, 0.55, 0.65, 0.75, 0.85, 0.92, 1.0)
WAVE_VALUE = (0.0, 0.05, 0.30, 0.62, 0.88, 1.00, 0.92, 0.60, 0.30, 0.20, 0.16, 0.14, 0.05, 0.0)

#: the cycle's loads: the contracting, pressurised beat and the paper's passive suction
LOADS = ("active", "suction")
#: the active beat's nuisance parameters (fitted with θ): peak tension [MPa], R_p [MPa·s/mm³], C [mm³/MPa]
NUISANCES = ("t_max", "R_p", "C")


def volume_waveform(phase) -> np.ndarray:
    """Normalised systolic load w ∈ [0, 1] at cycle phase(s) ∈ [0, 1] (piecewise linear, periodic)."""
    return np.interp(np.mod(np.asarray(phase, dtype=np.float64), 1.0), WAVE_PHASE, WAVE_VALUE)


#: the physiological beat's defaults (gauge pressures above the end-diastolic pressure; module docstring)
MMHG_S_PER_ML = MMHG / 1000.0  # 1 mmHg·s/mL in MPa·s/mm³


@dataclasses.dataclass(frozen=True)
class CycleSpec:
    """How the cycle is simulated (module docstring). Lengths mm, times s, stresses MPa.

    ``load``: "active" (the default: the wall contracts along its fibres against a Windkessel
    aorta, neo-Hookean law) or "suction" (the paper's passive wall pulled in by ``p_sys · w(t)``,
    St Venant–Kirchhoff).  ``average``: each frame is the mean of the motion over its gate
    window (a clinical gate), not a sample at the gate's start.

    Suction: ``waveform``, (phase, value) knots of the normalised load w ∈ [0, 1] over one R–R
    (default: the clinical-shaped curve); ``p_sys`` its amplitude.  Active: the twitch
    ``t_max · sin²(π (t − onset)/duration)`` [MPa] along fibres whose helix angle runs linearly
    from ``helix[0]`` (ENDO) to ``helix[1]`` (EPI) [deg]; the three-element Windkessel ``R_p``,
    ``C``, ``Z_c``, the valves' resistances ``R_mitral``, ``R_aortic`` (MPa·s/mm³, mm³/MPa) and
    the pressure ``valve_width`` over which they open (smooth valves:
    :mod:`heartfem.circulation`, so the motion is a smooth function of θ); ``p_art0`` the
    aortic pressure at the R wave; all pressures are gauge pressures above the end-diastolic one
    (the ED frame is the stress-free reference: module docstring).  ``pressure_sd``: the log
    standard deviation of the pressure scale (the cuff), propagated into θ's intervals.
    ``unloaded``: the active beat starts from the stress-free reference of the mesh under the
    end-diastolic pressure ``edp`` [MPa] (:func:`heartfem.unload`, recomputed for every θ and
    differentiable in it; module docstring) instead of taking the mesh as stress-free; the
    pressures are then absolute (gauge + ``edp``).
    ``dynamics``: "viscoelastic" (damper and inertia), "quasistatic" (neither: equilibrium at each
    step, φ and ψ invisible) or "elastic-dynamic" (inertia, no damper).  ``max_iter`` None: 12
    (suction) or 30 (active; the coupled chord-Newton takes 5–13 iterations a step).
    """

    frames: int = 16
    rr: float = 1.0
    p_sys: float = 5.0e-4
    substeps: int = 4
    base: str = "fixed"
    density: float = 1.0e-9
    dynamics: str = "viscoelastic"
    waveform: tuple = (WAVE_PHASE, WAVE_VALUE)
    tol: float = 1e-7
    max_iter: int | None = None
    load: str = "active"
    average: bool = True
    t_max: float = 0.3
    onset: float = 0.0
    duration: float = 0.5
    helix: tuple = (60.0, -60.0)
    R_p: float = 1.0 * MMHG_S_PER_ML
    C: float = 1.5e3 / MMHG
    Z_c: float = 0.05 * MMHG_S_PER_ML
    R_mitral: float = 0.01 * MMHG_S_PER_ML
    R_aortic: float = 0.005 * MMHG_S_PER_ML
    valve_width: float = 0.01 * MMHG
    p_art0: float = 72.0 * MMHG
    pressure_sd: float = 0.1
    unloaded: bool = False
    edp: float = 8.0 * MMHG

    def __post_init__(self):
        if self.base not in ("sliding", "fixed"):
            raise ValueError(f"base must be 'sliding' or 'fixed', got {self.base!r}")
        if self.dynamics not in ("viscoelastic", "quasistatic", "elastic-dynamic"):
            raise ValueError(f"dynamics must be 'viscoelastic', 'quasistatic' or 'elastic-dynamic', got {self.dynamics!r}")
        if self.load not in LOADS:
            raise ValueError(f"load must be one of {LOADS}, got {self.load!r}")
        if self.frames < 2 or self.substeps < 1:
            raise ValueError(f"need frames ≥ 2 and substeps ≥ 1, got {self.frames}, {self.substeps}")
        ph, val = (np.asarray(a, np.float64) for a in self.waveform)
        if ph.shape != val.shape or ph.ndim != 1 or ph.size < 2 or np.any(np.diff(ph) <= 0) or ph[0] < 0 or ph[-1] > 1:
            raise ValueError("waveform must be two equal-length lists (phase increasing in [0, 1], value)")
        for name in ("t_max", "duration", "R_p", "C", "R_mitral", "valve_width"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"CycleSpec.{name} must be positive and finite, got {getattr(self, name)}")
        if self.unloaded and self.load != "active":
            raise ValueError("CycleSpec.unloaded: the unloaded reference is the active beat's (load = 'active'); "
                             f"got load = {self.load!r}")
        for name in ("Z_c", "R_aortic", "pressure_sd", "p_art0", "edp"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"CycleSpec.{name} must be ≥ 0 and finite, got {getattr(self, name)}")
        if len(self.helix) != 2 or not all(np.isfinite(self.helix)):
            raise ValueError(f"CycleSpec.helix must be two finite angles (ENDO, EPI) [deg], got {self.helix}")

    @property
    def dt(self) -> float:
        return self.rr / (self.frames * self.substeps)

    @property
    def gate_times(self) -> np.ndarray:
        return self.rr * np.arange(self.frames) / self.frames

    @property
    def iterations(self) -> int:
        return int(self.max_iter) if self.max_iter is not None else (30 if self.load == "active" else 12)

    @property
    def nuisance_names(self) -> tuple[str, ...]:
        """The beat's parameters fitted beside θ: the peak tension and the Windkessel's R_p and C
        (active); none for the suction, whose amplitude ``p_sys`` is given."""
        return NUISANCES if self.load == "active" else ()

    @property
    def nuisance(self) -> tuple[float, ...]:
        """Their values in this spec (the fit's initial guess; the phantom's truth)."""
        return tuple(float(getattr(self, k)) for k in self.nuisance_names)


def _constraints(mesh: TetMesh, base: str):
    if base == "fixed":
        return (FixedNodes("BASE"),)
    b = mesh.node_set("BASE")
    anchor = int(b[np.argmax(mesh.points[b, 0])])
    if "APEX" in mesh.node_sets:
        apex = tuple(int(i) for i in mesh.node_set("APEX"))
    else:
        apex = (int(np.argmin(mesh.points[:, 2])),)
    return (FixedNodes("BASE", components=(2,)), FixedNodes(apex, components=(0, 1)),
            FixedNodes((anchor,), components=(1,)))


class CycleModel:
    """The patient's LV through one cycle (module docstring); ``mesh`` in the heart frame.

    ``positions(θ)`` → (F, N, 3) at the gates, traced in θ (``jax.jacfwd``/``jax.grad``/``vmap``);
    θ may be per element ((E,) leaves). ``positions(θ, nuisance)``: the active beat's
    ``(t_max, R_p, C)`` traced too (default: the spec's). ``checkpoint``: reverse mode keeps one
    state per save (``simulate(checkpoint=True)``), so ``jax.grad``'s memory does not grow with the
    substeps.
    """

    def __init__(self, mesh: TetMesh, spec: CycleSpec = CycleSpec(), dtype: str = "float64", checkpoint: bool = False,
                 formulation: str | None = None):
        for name in ("ENDO", "EPI", "BASE"):
            if name not in mesh.face_sets and name not in mesh.node_sets:
                raise StudyError(f"the heart mesh has no {name} set (sets: {sorted(mesh.face_sets)})")
        self.mesh, self.spec = mesh, spec
        damping = spec.dynamics == "viscoelastic"
        # ``formulation`` (e.g. "anp", a locking-free linear tet) is passed to the Scene only when given
        extra = {} if formulation is None else {"formulation": formulation}
        integ = dict(inertia=spec.dynamics != "quasistatic", tol=spec.tol, max_iter=spec.iterations)
        if spec.load == "suction":
            ph, val = (np.asarray(a, np.float64) for a in spec.waveform)
            effects = (Pressure("ENDO", times=tuple(spec.rr * ph), values=tuple(-spec.p_sys * val)),)
            self.windkessel = None
        else:
            fib = {"helix_endo": float(spec.helix[0]), "helix_epi": float(spec.helix[1])}
            effects = (ActiveStress(*twitch(spec.t_max, spec.onset, spec.duration), fibres=fib),)
            extra["law"] = "neo_hookean"
            # the beat starts at the R wave, both valves shut, at the end-diastolic pressure: 0 (gauge
            # pressures above EDP, the mesh stress-free) or EDP (the unloaded reference). The circulation
            # depends on pressure differences only, so both are the same flows
            base = spec.edp if spec.unloaded else 0.0
            self.windkessel = Windkessel(R_p=spec.R_p, C=spec.C, Z_c=spec.Z_c, R_mitral=spec.R_mitral,
                                         p_art0=spec.p_art0 + base, p_atrial=base, p_out=base, faces="ENDO", p0=base,
                                         pressure_scale=max(spec.p_art0, 10.0 * MMHG), valves="smooth",
                                         R_aortic=spec.R_aortic, valve_width=spec.valve_width)
            integ["circulation"] = self.windkessel
        self.model = Scene(mesh, effects + _constraints(mesh, spec.base), density=spec.density, damping=damping,
                           dtype=dtype, **extra).compile(BDF2(**integ))
        # the end-diastolic equilibrium the unloaded reference is found from: the wall under EDP alone
        self._ed_scene = None if not spec.unloaded else Scene(
            mesh, (Pressure("ENDO", values=(spec.edp,)),) + _constraints(mesh, spec.base), density=spec.density,
            damping=False, dtype="float64", law="neo_hookean", **{k: v for k, v in extra.items() if k != "law"})
        self.checkpoint = bool(checkpoint)
        self._points_per_tet = len(quadrature_points(mesh)) // mesh.n_tets
        # the predicted surface points: every node of the ENDO / EPI faces, mid-edge nodes included
        # on quadratic meshes (the curved surface passes through them)
        self.endo_nodes = mesh.face_set_nodes("ENDO")
        self.epi_nodes = mesh.face_set_nodes("EPI")
        # the saves and, when frames are gate means, the (F, T) window weights over them
        if spec.average:
            self.n_steps, self.save_every = spec.frames * spec.substeps, 1
            times = spec.dt * np.arange(self.n_steps + 1)
            self.weights = window_weights(times, *gate_windows(spec.rr, spec.frames))
        else:
            self.n_steps, self.save_every = (spec.frames - 1) * spec.substeps, spec.substeps
            self.weights = None

    def _per_point(self, params: Params) -> Params:
        """θ with per-element leaves ((E,)) repeated to the quadrature points of a quadratic mesh
        ((4E,), element-major like :func:`heartfem.discretize.quadrature_points`): heartfem's implicit
        tangent broadcasts θ to the points and refuses (E,) leaves on P2 meshes."""
        E, k = self.mesh.n_tets, self._points_per_tet
        if k == 1:
            return params
        return type(params)(*(jnp.repeat(q, k) if jnp.ndim(q) == 1 and jnp.shape(q)[0] == E else q for q in params))

    def law_params(self, params: Params, scale=1.0):
        """The Scene law's θ for ``params`` = (λ, μ, φ, ψ), every stress × ``scale``: the suction's
        St Venant–Kirchhoff takes them as they are; the active beat's neo-Hookean reads λ, μ as
        its small-strain Lamé moduli (shear μ, bulk κ = λ + 2μ/3)."""
        lam, mu, phi, psi = (scale * jnp.asarray(q) for q in params)
        if self.spec.load == "suction":
            return Params(lam, mu, phi, psi)
        return NeoHookeanParams(mu, lam + 2.0 * mu / 3.0, phi, psi)

    def reference(self, params: Params):
        """The stress-free reference ``X (N, 3)`` [mm] of the mesh under the end-diastolic pressure for
        θ = ``params`` (scalars or (E,) leaves; ``spec.unloaded``; None otherwise): :func:`heartfem.unload` of the passive wall
        (the mesh's law, its base held as in the beat), differentiable in θ (implicit-function
        theorem, a host solve: not jittable).  It does not depend on the nuisances: a tension scale k
        multiplies the moduli and EDP alike."""
        if not self.spec.unloaded:
            return None
        return unload(self._ed_scene, self.law_params(params))

    def run(self, params: Params, nuisance=None, rr=None, reference=None, rest=None) -> Trajectory:
        """The cycle's :class:`~heartfem.stepping.Trajectory` at its saves (every step when frames
        are gate means, else the gates; frame 0: the R wave). ``rr``: this beat's R–R [s] (default
        the spec's; traced Δt, so another R–R does not recompile); the gates stay the same fractions
        of it, and the twitch keeps its duration in seconds.  ``reference``: the unloaded reference
        (``spec.unloaded``; default :meth:`reference` of θ).  ``rest`` (N, 3): the end-diastolic
        positions when they are not the mesh's (a corrected wall, :mod:`identify.counts`; traced,
        equal to the mesh on its constrained nodes): the motion starts there, and the wall is
        stress-free there (the active beat, ``spec.unloaded`` false)."""
        s, m = self.spec, self.model
        dt = s.dt if rr is None else rr / (s.frames * s.substeps)
        params = self._per_point(params)
        if self.windkessel is None:
            if rest is not None:
                raise ValueError("CycleModel.run: rest (a corrected end-diastolic wall) needs the active beat")
            return simulate(m, m.initial_state(), self.law_params(params), dt, self.n_steps, self.save_every,
                            checkpoint=self.checkpoint)
        # the model runs at its own peak tension s.t_max; a beat of tension T is the same motion with every
        # stress × k = s.t_max / T (pressures, moduli, dampers; R × k, C / k) — exact but for inertia
        t_max, R_p, C = (s.t_max, s.R_p, s.C) if nuisance is None else nuisance
        k = s.t_max / jnp.asarray(t_max)
        lp = self.law_params(params, k)
        dtype = m.dtype
        base = s.edp if s.unloaded else 0.0  # the pressure at the R wave (module docstring)
        cp = self.windkessel.params(dtype)._replace(R_p=jnp.asarray(R_p, dtype) * k, C=jnp.asarray(C, dtype) / k,
                                                    Z_c=s.Z_c * k, R_mitral=s.R_mitral * k, R_aortic=s.R_aortic * k,
                                                    valve_width=s.valve_width * k, p_atrial=base * k, p_out=base * k)
        st0 = m.initial_state()  # the mesh: the end-diastolic frame, at rest
        disc = None
        if rest is not None:
            if s.unloaded:
                raise ValueError("CycleModel.run: rest (a corrected end-diastolic wall) is the stress-free reference "
                                 "of a beat without the unloaded reference (spec.unloaded false)")
            st0 = m.initial_state(rest)
            disc = reference_discretization(m, jnp.asarray(rest, dtype))
        if s.unloaded:  # the wall's reference is the unloaded X(θ), its motion starts at the mesh
            X = self.reference(params) if reference is None else reference
            disc = reference_discretization(m, jnp.asarray(X, dtype))
        mv = m if disc is None else m.with_disc(disc)
        s0 = initial_solver_state(mv, st0, lp, dt, 0.0, cp, p0=base * k, p_art0=(s.p_art0 + base) * k)
        return simulate(m, st0, lp, dt, self.n_steps, self.save_every, checkpoint=self.checkpoint,
                        solver_state=s0, disc=disc)

    def frames_of(self, x):
        """(F, ...) frames of saved values ``x (T, ...)``: the gate means, or the saves themselves."""
        return x if self.weights is None else jnp.tensordot(jnp.asarray(self.weights, x.dtype), x, axes=1)

    def positions(self, params: Params, nuisance=None, nan_if_failed: bool = True, reference=None,
                  rest=None) -> jax.Array:
        """(F, N, 3) positions of the gates: their window means (``spec.average``) or the states at
        their starts (gate 0: rest).

        A simulation that failed (a step's Newton did not converge, an element inverted) returns
        NaN positions when ``nan_if_failed`` (the default; an optimiser then rejects the point).
        ``reference``: the unloaded reference (``spec.unloaded``), computed from θ when None;
        ``rest``: a corrected end-diastolic wall (:meth:`run`).
        """
        res = self.run(params, nuisance, reference=reference, rest=rest)
        x = self.frames_of(res.x)
        if not nan_if_failed:
            return x
        return jnp.where(res.first_bad < 0, x, jnp.nan)

    def check(self, result: Trajectory) -> None:
        """Raise :class:`heartfem.stepping.ConvergenceError` (Newton failed) or
        :class:`~heartfem.stepping.StabilityError` (an element inverted) naming the gate and time."""
        result.raise_if_bad(self.spec.dt, "cycle simulation")


# --------------------------------------------------------------------------------------------
# observations
# --------------------------------------------------------------------------------------------


def heart_frame(rec: Reconstruction, frame: int = 0) -> LVAxis:
    """The heart frame of a reconstruction: origin on the valve plane of ``frame``, e3 its normal
    (towards the atria, i.e. apex → base)."""
    f = rec.frames[frame]
    return LVAxis.from_direction(f.base_point, f.base_normal)


def check_gates(times, rr: float | None, source: str) -> tuple[int, float]:
    """Check that ``times`` are the gates ``g · rr / F`` of one R–R interval; returns (F, rr).

    A missing frame shows as a gap (one interval twice as long): refused with the missing gate.
    """
    t = np.asarray(times, np.float64)
    if t.size < 2:
        raise StudyError(f"{source}: a gated study needs at least 2 frames, got {t.size}")
    d = np.diff(t)
    if abs(t[0]) > 1e-6 * max(1.0, abs(d).max()):
        raise StudyError(f"{source}: the first frame must be the R-wave gate (t = 0), got t = {t[0]:g} s")
    step = float(np.median(d))
    bad = np.flatnonzero(np.abs(d - step) > 1e-3 * step)
    if bad.size:
        k = int(bad[0])
        if abs(d[k] - 2 * step) <= 1e-3 * step:
            raise StudyError(f"{source}: frame missing between frame {k} (t = {t[k]:g} s) and frame {k + 1} "
                             f"(t = {t[k + 1]:g} s): the gates are {step:g} s apart")
        raise StudyError(f"{source}: frame times are not equally spaced gates: frames {k} and {k + 1} are "
                         f"{d[k]:g} s apart, the others {step:g} s")
    F = t.size
    if rr is not None and abs(F * step - rr) > 1e-3 * rr:
        raise StudyError(f"{source}: {F} frames {step:g} s apart do not fill the R–R interval of {rr:g} s "
                         f"(expected {rr / step:.3g} frames); is a frame missing at the end?")
    return F, F * step


def _pad(tris: list[np.ndarray]) -> np.ndarray:
    T = max(len(t) for t in tris)
    out = np.empty((len(tris), T, 3, 3))
    for i, t in enumerate(tris):
        out[i, : len(t)] = t
        out[i, len(t):] = t[0]  # repeated triangles do not change a minimum distance
    return out


@functools.partial(jax.tree_util.register_dataclass, data_fields=["endo", "epi", "weights", "offset"],
                   meta_fields=["frames"])
@dataclasses.dataclass(frozen=True)
class Observation:
    """Observed surfaces per used frame, in the heart frame.

    ``frames`` (G,) gate indices (a tuple: static); ``endo``, ``epi`` (G, T, 3, 3) triangle
    vertices [mm] (padded by repetition); ``weights (G,)`` per-frame weights; ``offset``: None, or
    (P,) signed distances [mm] of the model's ENDO then EPI surface nodes at rest to the frame-0
    surfaces, subtracted from every frame's residuals (:meth:`with_rest_offset`). A JAX pytree: the
    arrays are traced, so a compiled residual serves every observation of the same shapes.
    """

    frames: tuple
    endo: np.ndarray
    epi: np.ndarray
    weights: np.ndarray
    offset: np.ndarray | None = None

    def with_rest_offset(self, model: "CycleModel", endo0, epi0, k: int = 6) -> "Observation":
        """This observation with each surface node's rest offset removed: ``endo0``, ``epi0`` (T, 3, 3)
        the frame-0 surfaces the mesh was built from. A mesh only approximates the surfaces it is
        built from (the advancing front's facets, curved P2 faces on a smoothed surface: 0.3–0.6 mm
        RMS here, larger than λ's whole effect on the motion, 0.18 mm per unit of log λ); that static
        offset carries no information about θ, so the residual of a node is its signed distance
        minus the distance it had at rest (docs/identify.md)."""
        X = jnp.asarray(model.mesh.points)
        de = signed_distance(X[model.endo_nodes], jnp.asarray(endo0), k)
        dp = signed_distance(X[model.epi_nodes], jnp.asarray(epi0), k)
        return dataclasses.replace(self, offset=np.asarray(jnp.concatenate([de, dp])))

    @staticmethod
    def from_reconstruction(rec: Reconstruction, axis: LVAxis, frames: Sequence[int] | None = None,
                            weights=None, source: str = "reconstruction") -> "Observation":
        """Frames (default all but 0) of ``rec`` in the frame of ``axis``; refuses non-finite surfaces."""
        recon_frames = list(rec.settings.get("frames", range(len(rec.frames))))
        frames = [g for g in recon_frames if g != 0] if frames is None else list(frames)
        if not frames:
            raise StudyError(f"{source}: no frame to fit")
        endo, epi = [], []
        for g in frames:
            if g not in recon_frames:
                raise StudyError(f"{source}: frame {g} was not reconstructed (frames {recon_frames})")
            fs = rec.frames[recon_frames.index(g)]
            for name, s, out in (("endo", fs.endo, endo), ("epi", fs.epi, epi)):
                v = axis.to_local(s.vertices)
                if not np.all(np.isfinite(v)):
                    raise StudyError(f"{source}: frame {g}: the {name} surface has non-finite vertices")
                out.append(v[np.asarray(s.triangles)])
        w = np.ones(len(frames)) if weights is None else np.asarray(weights, np.float64)
        if w.shape != (len(frames),) or np.any(~np.isfinite(w)) or np.any(w < 0):
            raise StudyError(f"{source}: frame weights must be {len(frames)} finite values ≥ 0, got {w.tolist()}")
        return Observation(tuple(int(g) for g in frames), _pad(endo), _pad(epi), w)

    @staticmethod
    def from_positions(model: CycleModel, x: np.ndarray, frames: Sequence[int] | None = None, weights=None):
        """Observations made by the model itself: the mesh's own ENDO/EPI triangles at positions
        ``x (F, N, 3)`` (noise-free self-consistency tests)."""
        F = x.shape[0]
        frames = list(range(1, F)) if frames is None else list(frames)
        te, tp = surface_triangles(model.mesh, "ENDO"), surface_triangles(model.mesh, "EPI")
        w = np.ones(len(frames)) if weights is None else np.asarray(weights, np.float64)
        return Observation(tuple(int(g) for g in frames), np.stack([x[g][te] for g in frames]),
                           np.stack([x[g][tp] for g in frames]), w)


#: the four corner-and-centre triangles of a 6-node face (a, b, c, ab, bc, ca), each oriented as the face
TRI6_SPLIT = ((0, 3, 5), (3, 1, 4), (5, 4, 2), (3, 4, 5))


def surface_triangles(mesh: TetMesh, name: str) -> np.ndarray:
    """(T, 3) flat triangles of face set ``name`` over all its nodes: the set's own triangles on a
    linear mesh; on a quadratic mesh each 6-node face split into its four sub-triangles through the
    mid-edge nodes (:data:`TRI6_SPLIT`), so an observed surface sampled from a quadratic mesh follows
    the curved face (chord error h²/32 instead of h²/8 for the corner triangle) and every node the
    residuals use lies on it."""
    if mesh.order == 1:
        return np.asarray(mesh.face_set(name))
    f6 = mesh.face_set_quadratic(name)
    return f6[:, np.asarray(TRI6_SPLIT)].reshape(-1, 3)


def _kdtree_query(points, centres, k):
    from scipy.spatial import cKDTree

    points, centres = np.asarray(points), np.asarray(centres)
    points = np.where(np.isfinite(points), points, 0.0)  # a failed simulation: its residuals are NaN anyway
    batch = np.broadcast_shapes(points.shape[:-2], centres.shape[:-2])
    P = np.broadcast_to(points, batch + points.shape[-2:]).reshape((-1,) + points.shape[-2:])
    C = np.broadcast_to(centres, batch + centres.shape[-2:]).reshape((-1,) + centres.shape[-2:])
    out = np.empty(P.shape[:2] + (k,), np.int32)
    for b in range(P.shape[0]):
        out[b] = cKDTree(C[b]).query(P[b], k=k)[1].reshape(P.shape[1], k)
    return out.reshape(batch + out.shape[1:])


def _nearest(points, centres, k: int):
    """Indices (P, k) of the ``k`` centres nearest to each point (scipy's k-d tree on the host;
    constant under differentiation, so callers pass stop-gradient values)."""
    shape = jax.ShapeDtypeStruct(points.shape[:-1] + (k,), jnp.int32)
    return jax.pure_callback(lambda p, c: _kdtree_query(p, c, k), shape, points, centres, vmap_method="expand_dims")


def signed_distance(points, tris, k: int = 6):
    """Signed distance (P,) of ``points (P, 3)`` to the triangle surface ``tris (T, 3, 3)``.

    Exact over the ``k`` triangles with the nearest centroids (a k-d tree query, without gradient); the sign
    is that of the nearest triangle's normal ``(b − a) × (c − a)``.
    """
    cen = tris.mean(axis=1)
    k = min(k, tris.shape[0])
    idx = _nearest(jax.lax.stop_gradient(points), jax.lax.stop_gradient(cen), k)
    cand = tris[idx]  # (P, k, 3, 3)
    p = points[:, None, :]
    q = closest_on_triangles(p, cand[:, :, 0], cand[:, :, 1], cand[:, :, 2], xp=jnp)
    dist2 = jnp.sum((p - q) ** 2, axis=-1)
    j = jnp.argmin(dist2, axis=1)
    best = jnp.take_along_axis(cand, j[:, None, None, None], axis=1)[:, 0]
    qb = jnp.take_along_axis(q, j[:, None, None], axis=1)[:, 0]
    n = jnp.cross(best[:, 1] - best[:, 0], best[:, 2] - best[:, 0])
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    dvec = points - qb
    # |p − q| with the side's sign: continuous where the nearest triangle changes, and equal to
    # n̂·(p − q) when q is inside a face; at p = q the derivative n̂ comes from the linear branch
    dn = jnp.sum(dvec * n, axis=-1)
    d2 = jnp.sum(dvec**2, axis=-1)
    far = d2 > 1e-24
    return jnp.where(far, jnp.sign(dn) * jnp.sqrt(jnp.where(far, d2, 1.0)), dn)


def residual_function(model: CycleModel, huber: float | None = None, k: int = 6):
    """``fn(z, data) → r``: the residuals of ``θ = exp(z)`` against the observation ``data`` (the
    form :class:`identify.fit.Problem` compiles once per model). ``z`` (4,) is log θ, or (4 + 3,)
    with the active beat's log (T_max, R_p, C); ``data`` an :class:`Observation`, or
    ``(obs, (mean, weight))``: a Gaussian prior on the nuisances' logs appended as the rows
    ``weight · (z[4:] − mean)`` (weight = σ / prior sd, σ the residuals' standard deviation [mm],
    so that ½‖r‖²/σ² is the negative log posterior; the weights are data: no recompilation)."""

    def fn(z, data, reference=None):
        theta = jnp.exp(z)
        nuisance = tuple(theta[4:]) if theta.shape[0] > 4 else None  # the active beat's (t_max, R_p, C)
        x = model.positions(Params(*theta[:4]), nuisance, reference=reference)
        if isinstance(data, Observation):
            return residuals(x, model, data, huber, k)
        obs, (mean, weight) = data  # a Gaussian prior on the nuisances' logs: rows weight · (z − mean)
        return jnp.concatenate([residuals(x, model, obs, huber, k), weight * (z[4:] - mean)])

    return with_host_reference(model, fn, lambda z: Params(*jnp.exp(z[:4])))


def with_host_reference(model: CycleModel, fn, theta_of):
    """A residual function ``fn(z, data, reference=None)`` as the fit takes it, ``(z, data) → r``:
    ``fn`` itself when the beat has no unloaded reference, else a function that solves the
    reference of θ = ``theta_of(z)`` on the host (:meth:`CycleModel.reference`: not jittable,
    differentiable) and runs the jitted ``fn`` with it — marked ``jittable = False`` for
    :class:`identify.fit.Problem`.  Where unloading fails the residuals are NaN (a failed
    simulation, which the optimiser rejects)."""
    if not model.spec.unloaded:
        return fn
    traced = jax.jit(fn)

    def unloaded(z, data):
        try:
            X = model.reference(theta_of(z))
        except UnloadingError:
            X = jnp.full(model.mesh.points.shape, jnp.nan)
        return traced(z, data, X)

    unloaded.jittable = False
    return unloaded


def residuals(x_frames, model: CycleModel, obs: Observation, huber: float | None = None, k: int = 6):
    """Residual vector (G · (P_endo + P_epi),) [mm] of positions ``x_frames (F, N, 3)`` (module docstring).

    NaN positions (a failed simulation) give NaN residuals."""
    xe = x_frames[jnp.asarray(obs.frames)][:, model.endo_nodes]
    xp = x_frames[jnp.asarray(obs.frames)][:, model.epi_nodes]
    de = jax.vmap(lambda p, t: signed_distance(p, t, k))(xe, jnp.asarray(obs.endo))
    dp = jax.vmap(lambda p, t: signed_distance(p, t, k))(xp, jnp.asarray(obs.epi))
    r = jnp.concatenate([de, dp], axis=1)
    if obs.offset is not None:
        r = r - jnp.asarray(obs.offset)[None, :]
    r = r * jnp.sqrt(jnp.asarray(obs.weights))[:, None]
    if huber is not None:
        a = jnp.abs(r)
        rho = jnp.where(a <= huber, 0.5 * r**2, huber * a - 0.5 * huber**2)
        r = jnp.sign(r) * jnp.sqrt(2.0 * rho)
    return r.reshape(-1)


def correlation_inflation(r, model: CycleModel, n_frames: int, max_distance: float = 40.0, bin_width: float = 2.5):
    """Variance inflation of least-squares estimates for spatially and temporally correlated residuals.

    ``r`` (G · P,) residuals at the estimate in the layout of :func:`residuals` (G frames of the
    P = ENDO + EPI surface nodes). The correlation of two residuals of one surface in one frame is
    estimated as a function of the nodes' rest distance (bins of ``bin_width`` mm, up to the first
    bin where it is no longer positive or ``max_distance``), and that of one node's residuals
    between frames as a function of the frame lag (likewise). Assuming the two factorise, the
    covariance of a least-squares estimate grows by ``f = (1 + Σ_d ρ_s(d) n(d)) · (1 + 2 Σ_k
    ρ_t(k) (1 − k/G))`` over the independent-residual formula, with n(d) the mean number of
    neighbours at distance d. Returns (f, details).
    """
    r = np.asarray(r, np.float64).reshape(n_frames, -1)
    X = np.asarray(model.mesh.points)
    groups = [np.arange(len(model.endo_nodes)), len(model.endo_nodes) + np.arange(len(model.epi_nodes))]
    nodes = [model.endo_nodes, model.epi_nodes]
    r = r - r.mean(axis=1, keepdims=True)
    var = float(np.mean(r**2))
    if var == 0.0:
        return 1.0, {"spatial": 1.0, "temporal": 1.0}
    edges = np.arange(0.0, max_distance + bin_width, bin_width)
    num = np.zeros(len(edges) - 1)
    cnt = np.zeros(len(edges) - 1)
    n_pts = 0
    for g, nd in zip(groups, nodes):
        d = np.linalg.norm(X[nd][:, None] - X[nd][None], axis=-1)
        iu = np.triu_indices(len(nd), 1)
        b = np.digitize(d[iu], edges) - 1
        ok = b < len(cnt)
        rr = r[:, g]
        prod = (rr[:, iu[0]] * rr[:, iu[1]]).mean(axis=0)
        np.add.at(num, b[ok], prod[ok])
        np.add.at(cnt, b[ok], 1.0)
        n_pts += len(nd)
    rho_s = np.where(cnt > 0, num / np.maximum(cnt, 1) / var, 0.0)
    stop = np.flatnonzero((rho_s <= 0) & (cnt > 0))  # empty bins (closer than any two nodes) skipped
    keep = np.arange(len(rho_s)) < (stop[0] if stop.size else len(rho_s))
    spatial = 1.0 + float(np.sum(rho_s[keep] * 2.0 * cnt[keep] / n_pts))
    G = n_frames
    rho_t = []
    for k in range(1, G):
        c = float(np.mean(r[:-k] * r[k:])) / var
        if c <= 0:
            break
        rho_t.append(c)
    temporal = 1.0 + 2.0 * sum(c * (1 - (k + 1) / G) for k, c in enumerate(rho_t))
    f = max(1.0, spatial * temporal)
    return f, {"spatial": spatial, "temporal": temporal, "rho_space": rho_s[keep].tolist(),
               "bin_mm": bin_width, "rho_time": rho_t}
