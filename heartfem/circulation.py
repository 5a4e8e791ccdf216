"""The 0D closure of a cavity: valves as phases and a Windkessel aorta, coupled to the cavity volume.

The cavity pressure ``p`` is an unknown of BDF2's Newton (:class:`heartfem.stepping.BDF2` with
``circulation=Windkessel(...)``), coupled to the cavity volume ``V(x)`` (the ENDO surface closed by
its base cap, :func:`heartfem.cavity_volume_function`) by one scalar equation ``s(x, p) = 0`` per
step, chosen by the phase of the valves (docs/circulation.md):

* **filling** (mitral open, aortic closed): blood enters from the atrium through the mitral
  resistance, ``dV/dt = (p_atrial − p) / R_mitral``, i.e. ``s = p − p_atrial + R_mitral dV/dt``
  (``R_mitral = 0``: the atrial pressure is the cavity's);
* **isovolumic contraction** and **isovolumic relaxation** (both closed): ``s = V(x) − V_closed``,
  the volume when the last valve closed;
* **ejection** (aortic open): the outflow ``q = −dV/dt`` loads a three-element Windkessel,
  ``p_art = p − Z_c q`` and ``C dp_art/dt = q − (p_art − p_out)/R_p`` (``Z_c = 0``: the two-element
  one, ``p = p_art``).

Outside ejection the aorta drains alone, ``C dp_art/dt = −(p_art − p_out)/R_p``.  Every time
derivative is BDF2's (backward Euler on a first step), the one of the structure.  The valves are
ideal diodes, switched once per step from the state at the step's start, and the phase is held
through the step's Newton iterations (no discontinuity inside Newton):

* filling → isovolumic contraction when the mitral flow reverses (``dV/dt < 0`` or ``p > p_atrial``);
* isovolumic contraction → ejection when ``p > p_art``;
* ejection → isovolumic relaxation when the aortic flow reverses (``dV/dt > 0``);
* isovolumic relaxation → filling when ``p < p_atrial``.

**Smooth valves** (``Windkessel(valves="smooth")``): the valves are resistances that open
with the pressure difference across them, not phases switched once a step — the flows are
continuous (indeed smooth) functions of the state, so a beat's motion is a smooth function of θ,
R and C (a fit's Jacobian sees no jump when a valve event moves by a step), and no valve closes a
step late.  With the BDF2 aorta ``C (α p_art + h_pa)/Δt + (p_art − p_out)/R_p = q_ao``, let
``a = C α/Δt + 1/R_p`` and ``p_c = (p_out/R_p − C h_pa/Δt)/a`` (the draining aorta's pressure);
the aortic valve (``R_s = R_aortic + Z_c``, in series) gives the open-branch excess
``δ = (p − p_c)/(1 + a R_s)``, and

    p_art = p_c + ε softplus(δ/ε),     q_ao = a (p_art − p_c),
    q_mi = ε softplus((p_atrial − p)/ε) / R_mitral,
    s = R_mitral (dV/dt + q_ao) − ε softplus((p_atrial − p)/ε)      (dV/dt = q_mi − q_ao),

with ``ε = valve_width`` [stress] (ε → 0: ideal resistive valves; the Windkessel's BDF2 balance
holds exactly with q_ao).  The isovolumic phases are the stretches where both flows vanish
(p_atrial < p < p_art), held by BDF2's dV/dt = 0 (the volume drifts by the history's
extrapolation, well inside 1 % at clinical steps).  The record's ``phase`` is then read from the
pressures: filling while p < p_atrial, ejection while p > p_art, else isovolumic (contraction
while p rises).

The parameters (:class:`CirculationParams`) are arrays in the solver state, so a new R or C does
not recompile and ``jax.jacfwd`` reaches them (:func:`initial_solver_state`).  Units are the
scene's: with lengths in mm, times in s and stresses in MPa, a resistance is MPa·s/mm³, a
compliance mm³/MPa (1 mmHg = 1.3332e-4 MPa, 1 mL = 1000 mm³).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Windkessel", "CirculationParams", "CirculationState", "CirculationRecord",
    "FILLING", "ISOVOLUMIC_CONTRACTION", "EJECTION", "ISOVOLUMIC_RELAXATION", "PHASES", "SMOOTH_VALVES",
    "MMHG", "mitral_flow", "smooth_phase", "initial_solver_state", "phase_residual", "arterial_pressure", "switch_valves", "pv_loop",
]

#: the phases of the valves, in the order a beat visits them
FILLING, ISOVOLUMIC_CONTRACTION, EJECTION, ISOVOLUMIC_RELAXATION = 0, 1, 2, 3
PHASES = ("filling", "isovolumic contraction", "ejection", "isovolumic relaxation")
#: the solver state's phase when the valves are smooth resistances (no switching; module docstring)
SMOOTH_VALVES = 4

#: one mmHg in MPa (the scene units mm, s, MPa)
MMHG = 133.322e-6


class CirculationParams(NamedTuple):
    """The circulation's parameters (traced arrays): ``R_p`` peripheral resistance and ``C``
    arterial compliance of the Windkessel, ``Z_c`` its characteristic impedance (0: two-element),
    ``p_out`` the pressure it drains to, ``p_atrial`` the preload, ``R_mitral`` the mitral
    resistance; with smooth valves ``R_aortic`` the aortic valve's resistance and ``valve_width``
    ε the pressure over which a valve opens.  Units: resistances [stress·time/length³], C
    [length³/stress], pressures [stress]."""

    R_p: jnp.ndarray
    C: jnp.ndarray
    Z_c: jnp.ndarray
    p_out: jnp.ndarray
    p_atrial: jnp.ndarray
    R_mitral: jnp.ndarray
    R_aortic: jnp.ndarray
    valve_width: jnp.ndarray


class CirculationState(NamedTuple):
    """The 0D part of BDF2's solver state (scalars): ``phase`` (int32, :data:`PHASES`); the cavity
    pressure ``p`` and ``p_prev`` at tₙ, tₙ₋₁; the arterial pressure ``p_art``, ``p_art_prev``; the
    cavity volume ``V``, ``V_prev``; ``V_closed`` the volume held in an isovolumic phase; ``dVdt``
    BDF2's dV/dt of the last step; ``params`` (:class:`CirculationParams`)."""

    phase: jnp.ndarray
    p: jnp.ndarray
    p_prev: jnp.ndarray
    p_art: jnp.ndarray
    p_art_prev: jnp.ndarray
    V: jnp.ndarray
    V_prev: jnp.ndarray
    V_closed: jnp.ndarray
    dVdt: jnp.ndarray
    params: CirculationParams


class CirculationRecord(NamedTuple):
    """One saved frame's 0D values (``Trajectory.extra`` of a BDF2 run with a circulation; each
    ``(S,)``): cavity pressure ``p``, cavity volume ``V``, arterial pressure ``p_art``, ``phase``
    (int32) of the step that ended at the frame, and the valve flows of that step, ``q_mitral``
    (into the cavity, filling) and ``q_aortic`` (out of it, ejection) [length³/time]."""

    p: jnp.ndarray
    V: jnp.ndarray
    p_art: jnp.ndarray
    phase: jnp.ndarray
    q_mitral: jnp.ndarray
    q_aortic: jnp.ndarray


def _phase_index(phase) -> int:
    if isinstance(phase, str):
        key = phase.replace("_", " ").strip().lower()
        if key in PHASES:
            return PHASES.index(key)
    elif isinstance(phase, (int, np.integer)) and 0 <= int(phase) <= SMOOTH_VALVES:
        return int(phase)
    raise ValueError(f"Windkessel.phase: {phase!r} is not a phase; choose one of {list(PHASES)} (or 0..3)")


@dataclasses.dataclass(frozen=True)
class Windkessel:
    """A cavity closed by valves and a (two- or three-element) Windkessel aorta, for
    ``BDF2(circulation=..., max_iter=25)`` (module docstring for the equations; the chord-Newton on
    (x, p) takes 5–13 iterations a step on an LV beat, more than BDF2's default 12; docs/circulation.md).

    Args:
        R_p: peripheral resistance [stress·time/length³], > 0.
        C: arterial compliance [length³/stress], > 0.
        p_art0: the arterial pressure at the start [stress].
        p_atrial: the atrial (preload) pressure [stress].
        R_mitral: the mitral resistance [stress·time/length³], ≥ 0.
        Z_c: characteristic impedance [stress·time/length³], ≥ 0 (0: two-element Windkessel).
        p_out: the pressure the periphery drains to [stress].
        faces: the cavity's face set (its ENDO surface): the pressure acts on it, and its volume
            is closed by the cap over its open rim (:func:`heartfem.cavity_volume_function`).
        phase: the phase at the start (a name in :data:`PHASES`, or its index).
        p0: the cavity pressure at the start (None: ``p_atrial``).
        pressure_scale: Newton's pressure tolerance is BDF2's ``tol`` × this (None: the largest of
            |p_art0|, |p_atrial|, |p0|).
        valves: "ideal" (diodes switched once a step: the phases) or "smooth" (resistances that
            open with the pressure across them: module docstring; needs R_mitral > 0).
        R_aortic: the aortic valve's resistance (smooth valves) [stress·time/length³], ≥ 0.
        valve_width: ε of the smooth valves [stress], > 0 (None: 1e-3 × the pressure scale).
    """

    R_p: float
    C: float
    p_art0: float
    p_atrial: float
    R_mitral: float = 0.0
    Z_c: float = 0.0
    p_out: float = 0.0
    faces: str = "ENDO"
    phase: str | int = "filling"
    p0: float | None = None
    pressure_scale: float | None = None
    valves: str = "ideal"
    R_aortic: float = 0.0
    valve_width: float | None = None

    def __post_init__(self):
        _phase_index(self.phase)
        if self.valves not in ("ideal", "smooth"):
            raise ValueError(f"Windkessel.valves must be 'ideal' or 'smooth', got {self.valves!r}")
        if self.valves == "smooth" and not self.R_mitral > 0:
            raise ValueError(f"Windkessel: smooth valves need R_mitral > 0 (the mitral valve's resistance), "
                             f"got {self.R_mitral}")
        if self.valve_width is not None and not (np.isfinite(self.valve_width) and self.valve_width > 0):
            raise ValueError(f"Windkessel.valve_width must be > 0 and finite, got {self.valve_width}")
        for name, low, strict in (("R_p", 0.0, True), ("C", 0.0, True), ("R_mitral", 0.0, False),
                                  ("Z_c", 0.0, False), ("R_aortic", 0.0, False)):
            v = getattr(self, name)
            if not np.isfinite(v) or (v <= low if strict else v < low):
                raise ValueError(f"Windkessel.{name} must be {'>' if strict else '≥'} 0 and finite, got {v}")
        for name in ("p_art0", "p_atrial", "p_out"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Windkessel.{name} must be finite, got {getattr(self, name)}")

    @property
    def phase_index(self) -> int:
        return SMOOTH_VALVES if self.valves == "smooth" else _phase_index(self.phase)

    @property
    def tolerance_scale(self) -> float:
        if self.pressure_scale is not None:
            return float(self.pressure_scale)
        p0 = self.p_atrial if self.p0 is None else self.p0
        return max(abs(self.p_art0), abs(self.p_atrial), abs(p0), 1e-300)

    def params(self, dtype=jnp.float64) -> CirculationParams:
        """The parameters as arrays of ``dtype``."""
        width = 1e-3 * self.tolerance_scale if self.valve_width is None else self.valve_width
        values = {k: getattr(self, k) for k in CirculationParams._fields if k != "valve_width"}
        return CirculationParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()},
                                 valve_width=jnp.asarray(width, dtype))


def switch_valves(cs: CirculationState) -> CirculationState:
    """The phase of the next step from the state at its start (module docstring), and the volume
    an isovolumic phase holds (the volume when its valve closed)."""
    ph, prm = cs.phase, cs.params
    close_mitral = (ph == FILLING) & ((cs.dVdt < 0) | (cs.p > prm.p_atrial))
    open_aortic = (ph == ISOVOLUMIC_CONTRACTION) & (cs.p > cs.p_art)
    close_aortic = (ph == EJECTION) & (cs.dVdt > 0)
    open_mitral = (ph == ISOVOLUMIC_RELAXATION) & (cs.p < prm.p_atrial)
    new = jnp.where(close_mitral, ISOVOLUMIC_CONTRACTION,
                    jnp.where(open_aortic, EJECTION,
                              jnp.where(close_aortic, ISOVOLUMIC_RELAXATION,
                                        jnp.where(open_mitral, FILLING, ph)))).astype(jnp.int32)
    closing = close_mitral | close_aortic
    return cs._replace(phase=new, V_closed=jnp.where(closing, cs.V, cs.V_closed))


def _rate(y, h, alpha, dt):
    """BDF2's derivative ``(α y + h)/Δt`` (h the history: −yₙ for backward Euler, −2yₙ + ½yₙ₋₁)."""
    return (alpha * y + h) / dt


def phase_residual(V, p, phase, prm: CirculationParams, hV, hpa, V_closed, alpha, dt):
    """The scalar equation ``s(V, p)`` of one step in ``phase`` (module docstring), with BDF2's
    ``dV/dt = (α V + hV)/Δt`` and ``dp_art/dt = (α p_art + hpa)/Δt``: in pressure units for filling
    and ejection, in volume units for the isovolumic phases (the bordered Newton step does not
    depend on the row's scale)."""
    dVdt = _rate(V, hV, alpha, dt)
    fill = p - prm.p_atrial + prm.R_mitral * dVdt
    q = -dVdt
    pa = p - prm.Z_c * q
    # C dp_art/dt = q − (p_art − p_out)/R_p, divided by (C α/Δt + 1/R_p) to read as a pressure
    scale = prm.C * alpha / dt + 1.0 / prm.R_p
    eject = (prm.C * _rate(pa, hpa, alpha, dt) - q + (pa - prm.p_out) / prm.R_p) / scale
    iso = V - V_closed
    smooth = prm.R_mitral * (dVdt + _smooth_aortic(p, prm, hpa, alpha, dt)[1]) - _soft(prm.p_atrial - p, prm.valve_width)
    return jnp.where(phase == SMOOTH_VALVES, smooth,
                     jnp.where(phase == FILLING, fill, jnp.where(phase == EJECTION, eject, iso)))


def _soft(u, eps):
    """``ε softplus(u/ε)``: max(u, 0) smoothed over ε (stable for large |u|/ε)."""
    return eps * jnp.logaddexp(0.0, u / eps)


def _smooth_aortic(p, prm: CirculationParams, hpa, alpha, dt):
    """(p_art, q_ao) of a step with smooth valves (module docstring)."""
    a = prm.C * alpha / dt + 1.0 / prm.R_p
    pc = (prm.p_out / prm.R_p - prm.C * hpa / dt) / a
    delta = (p - pc) / (1.0 + a * (prm.R_aortic + prm.Z_c))
    excess = _soft(delta, prm.valve_width)
    return pc + excess, a * excess


def mitral_flow(p, prm: CirculationParams):
    """The smooth mitral valve's flow into the cavity, ``ε softplus((p_atrial − p)/ε) / R_mitral``."""
    return _soft(prm.p_atrial - p, prm.valve_width) / prm.R_mitral


def smooth_phase(p, p_prev, p_art, prm: CirculationParams):
    """The phase a smooth-valve beat is in, read from its pressures (module docstring)."""
    rising = p >= p_prev
    return jnp.where(p < prm.p_atrial, FILLING,
                     jnp.where(p > p_art, EJECTION,
                               jnp.where(rising, ISOVOLUMIC_CONTRACTION, ISOVOLUMIC_RELAXATION))).astype(jnp.int32)


def arterial_pressure(phase, p, dVdt, prm: CirculationParams, hpa, alpha, dt):
    """``p_art`` at the step's end: ``p − Z_c q`` in ejection (q = −dV/dt), else the draining
    Windkessel's BDF2 step ``C (α p_art + hpa)/Δt = −(p_art − p_out)/R_p`` solved for p_art."""
    drained = (prm.p_out / prm.R_p - prm.C * hpa / dt) / (prm.C * alpha / dt + 1.0 / prm.R_p)
    smooth = _smooth_aortic(p, prm, hpa, alpha, dt)[0]
    return jnp.where(phase == SMOOTH_VALVES, smooth, jnp.where(phase == EJECTION, p + prm.Z_c * dVdt, drained))


def initial_solver_state(model, state0, params, dt, t0=0.0, circulation: CirculationParams | None = None, *,
                         p0=None, p_art0=None, phase=None):
    """BDF2's solver state at the start of a run with traced circulation parameters and initial
    values (pass it as ``simulate(..., solver_state=...)``): ``circulation`` replaces the
    :class:`Windkessel`'s parameters, ``p0``, ``p_art0`` and ``phase`` (a name, or an int array, traced
    too) its initial values — so a new
    R or C runs without recompiling and ``jax.jacfwd`` differentiates through them."""
    integ = model.integrator
    if getattr(integ, "circulation", None) is None:
        raise ValueError("initial_solver_state: this model's integrator has no circulation "
                         "(compile the scene with BDF2(circulation=Windkessel(...)))")
    s = integ.init(model, state0, model.params(params), dt, t0, circulation=circulation)
    cs = s[-1]
    dtype = cs.p.dtype
    if p0 is not None:
        cs = cs._replace(p=jnp.asarray(p0, dtype), p_prev=jnp.asarray(p0, dtype))
    if p_art0 is not None:
        cs = cs._replace(p_art=jnp.asarray(p_art0, dtype), p_art_prev=jnp.asarray(p_art0, dtype))
    if phase is not None:  # a name, an index, or a traced int array
        index = _phase_index(phase) if isinstance(phase, (str, int, np.integer)) else phase
        cs = cs._replace(phase=jnp.asarray(index, jnp.int32))
    return s[:-1] + (cs,)


def pv_loop(record: CirculationRecord, *, times=None) -> dict:
    """Summary of a beat's pressure–volume loop from a :class:`CirculationRecord` (NumPy):
    end-diastolic volume ``EDV`` (the volume when the mitral valve closed: the first isovolumic-
    contraction frame), end-systolic volume ``ESV`` (when the aortic valve closed), stroke volume
    ``SV``, ejection fraction ``EF``, peak cavity pressure ``p_max``, the phases in the order
    visited (``phases``, runs collapsed), and the largest relative volume change within an
    isovolumic run, ``iso_drift`` (a run's frames against the frame before it, when the valve closed)."""
    ph = np.asarray(record.phase)
    V = np.asarray(record.V, np.float64)
    p = np.asarray(record.p, np.float64)
    runs = [int(ph[0])] + [int(b) for a, b in zip(ph[:-1], ph[1:]) if a != b]
    ivc = np.flatnonzero(ph == ISOVOLUMIC_CONTRACTION)
    ivr = np.flatnonzero(ph == ISOVOLUMIC_RELAXATION)
    edv = float(V[ivc[0]]) if ivc.size else float("nan")
    esv = float(V[ivr[0]]) if ivr.size else float("nan")
    drift = 0.0
    for sel in (ph == ISOVOLUMIC_CONTRACTION, ph == ISOVOLUMIC_RELAXATION):
        idx = np.flatnonzero(sel)
        if idx.size:
            starts = np.concatenate([[0], np.flatnonzero(np.diff(idx) > 1) + 1])
            for a, b in zip(starts, np.concatenate([starts[1:], [idx.size]])):
                ref = V[idx[a] - 1] if idx[a] > 0 else V[idx[a]]  # the volume when the valve closed
                drift = max(drift, float(np.abs(V[idx[a:b]] - ref).max() / abs(ref)))
    out = {"EDV": edv, "ESV": esv, "SV": edv - esv, "EF": (edv - esv) / edv, "p_max": float(p.max()),
           "phases": [PHASES[k] for k in runs], "iso_drift": drift}
    if times is not None:
        out["t_p_max"] = float(np.asarray(times)[int(np.argmax(p))])
    return out
