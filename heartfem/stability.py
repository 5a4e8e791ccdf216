"""Stability of a compiled model: Δt limits, spectra and natural modes (MODEL.md §4, eq 10).

Functions of a compiled :class:`~heartfem.scene.Model` and θ; the model keeps the physics and the
patch placement, this module what they imply for a time step:

* :func:`courant_dt` (eq 10), :func:`stable_dt` (``2/ω``), :func:`omega_max`, :func:`damping_rate`,
  :func:`penalty_omega`, :func:`spectrum` → :func:`dt_limit` and :func:`check_dt` (the bound a
  scheme's step must respect, naming the bound that bites);
* :func:`rest_stiffness` and :func:`modes` (the lowest natural modes at rest);
* matrix-free and exact-linear cross-checks: :func:`omega_max_matrix_free`, :func:`step_matrix`,
  :func:`spectral_radius`, :func:`linear_stability_limit`;
* the building blocks on sparse matrices: :func:`top_eigenvalue`, :func:`filtered_omega2`,
  :func:`forward_euler_limit`, :func:`damping_ratios`, :func:`symplectic_bound`.

Results that cost an eigen-solve are cached per model and (λ, μ) (a weak map: a dropped model
frees its cache).

Stability limits with a Kelvin–Voigt damper (linearised at rest)
------------------------------------------------------------------
K = −∂f/∂x, C = −∂f/∂v (at rest C is K with (λ, μ) → (φ, ψ)), M the lumped masses.  K and C
need not share modes, but every eigenvalue of a step's linearisation solves the *scalar* step
equation of ``ü + c u̇ + ω² u = 0`` with ``ω² = u*Ku/u*Mu``, ``c = u*Cu/u*Mu`` for its own
eigenvector u (take the Rayleigh quotient of the step's eigen-equation).  A scheme is therefore
stable if its scalar condition holds over the joint range of (ω², c): ω² ≤ ω_max², c ≤ c_max,
``τ_min ≤ c/ω² ≤ τ_max`` with (Loewner bounds of the isotropic forms ``(3a+2b)(tr ε)²/3 +
2b|dev ε|²``) ``τ_min/max = min/max((3φ+2ψ)/(3λ+2μ), ψ/μ)``.  Jury's conditions of each scalar
recursion give (:class:`Spectrum`, :meth:`Integrator.damped_limit`):

* symplectic Euler — characteristic ``z² − (2 − cΔt − ω²Δt²) z + (1 − cΔt)``: stable iff
  ``ω²Δt² + 2cΔt ≤ 4``, increasing in ω and c, so the worst corner (ω_max, c_max) gives
  ``Δt ≤ (−c + sqrt(c² + 4ω²))/ω²`` (→ 2/ω undamped, → 2/c when damping dominates);
* forward Euler — ``z = 1 + Δtλ``, ``λ² + cλ + ω² = 0``: ``|z| ≤ 1`` iff ``Δt ≤ c/ω²`` for an
  underdamped pair (c ≤ 2ω) and ``Δt ≤ 4/(c + sqrt(c² − 4ω²))`` for an overdamped one.  c/ω² ≥
  τ_min over the range, and the overdamped value is smallest at (c_max, ω² = c_max/τ_max):
  ``Δt ≤ min(τ_min, 4/(c + sqrt(c² − 4c/τ_max)))``; zero without damping.  The limit is set by
  the *least* damped strain mode, not the stiffest one.  The bound is conservative by ~35 % on
  the column and the LV (no mode is purely volumetric), so up to :data:`FE_EXACT_MAX_DOFS` free
  dofs the limit is computed exactly, ``min −2 Re λ/|λ|²`` over the eigenvalues of the linearised
  first-order system (:func:`forward_euler_limit`);
* the eq 11 filter — ``(M + Δt²D) v⁺ = Mv + Δt f`` with D the nodal 3×3 blocks of K: the scalar
  recursion ``(1+Δt²δ)z² − (2 + Δt²δ − cΔt − ω²Δt²)z + (1 − cΔt)`` (δ = u*Du/u*Mu) is stable iff
  ``Δt²(ω² − 2δ) + 2cΔt ≤ 4``: symplectic's bound with ω_f² = λ_max(M⁻¹(K − 2D)) in place of
  ω_max² (2/c when ω_f² ≤ 0).  The filter softens the stiff modes, not the damping.
"""

from __future__ import annotations

import math
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .jacobian import disc_force_jacobian, force_jacobian
from .laws import SVK, Params

__all__ = [
    "DtLimit", "Modes", "Spectrum",
    "courant_dt", "stable_dt", "omega_max", "damping_rate", "penalty_omega", "spectrum",
    "dt_limit", "check_dt", "check_step", "check_params", "rest_stiffness", "modes",
    "omega_max_matrix_free", "step_matrix", "spectral_radius", "linear_stability_limit",
    "top_eigenvalue", "filtered_omega2", "forward_euler_limit", "damping_ratios", "symplectic_bound",
    "FE_EXACT_MAX_DOFS",
]


class StabilityError(ValueError):
    """Δt beyond a scheme's stability bound, or a state that blew up."""


# --------------------------------------------------------------------------------------------
# numbers refused before any work: Δt ≤ 0 or not finite, θ negative or not finite
# --------------------------------------------------------------------------------------------

_PARAM_NAMES = ("lam", "mu", "phi", "psi")
_SYMBOL = {"lam": "λ", "mu": "μ", "phi": "φ", "psi": "ψ", "kappa": "κ"}


def _concrete(x):
    """``x`` as a NumPy array, or None while it is traced (inside jit, vmap, grad, jacfwd): a
    traced value has no number to check, and checking must never break a transformation."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        return None


def _first(mask: np.ndarray, a: np.ndarray) -> str:
    """``"-1"`` for a scalar, ``"-1 at index (3,)"`` for the first flagged entry of an array."""
    if a.ndim == 0:
        return f"{float(a):g}"
    idx = tuple(int(i) for i in np.argwhere(mask)[0])
    return f"{float(a[idx]):g} at index {idx} (of {int(mask.sum())} such entries)"


def check_step(dt, where: str = "simulate") -> None:
    """Raise ``ValueError`` unless Δt is positive and finite (a traced Δt is not checked).

    Δt < 0 would integrate backwards in time and Δt = 0 never advance; NaN or ∞ poison the state.
    """
    a = _concrete(dt)
    if a is None or a.dtype.kind not in "fiub":
        return
    bad = ~(np.isfinite(a) & (a > 0))
    if bad.any():
        raise ValueError(f"{where}: Δt must be positive and finite, got Δt = {_first(bad, a)}")


def check_params(params, where: str = "simulate") -> None:
    """Raise ``ValueError`` naming the component of θ = (λ, μ, φ, ψ) that no tissue can have.

    Refused: a non-finite component; μ < 0 (the element inverts), φ < 0 or ψ < 0 (anti-damping:
    the energy grows); λ < 0 unless the bulk modulus λ + 2μ/3 stays > 0.  A law's own θ (a
    NamedTuple such as ``NeoHookeanParams``) is checked by its field names: every one finite and,
    being a modulus, an exponent or a damper, ≥ 0.  Leaves may be batched
    arrays (every entry is checked, the first bad one named); traced leaves are skipped, so this
    is free under ``jit``, ``vmap``, ``grad`` and ``jacfwd``.
    """
    try:
        values = list(params)
    except TypeError:
        return
    # a law's own θ (NeoHookeanParams, GuccioneParams, …) names its fields; a plain tuple is (λ, μ, φ, ψ)
    names = getattr(params, "_fields", _PARAM_NAMES)
    arrays = {}
    for name, v in zip(names, values):
        a = _concrete(v)
        if a is None or a.dtype.kind not in "fiu":
            continue
        arrays[name] = a
        sym = _SYMBOL.get(name, name)
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(f"{where}: θ.{name} ({sym}) must be finite, got {sym} = {_first(bad, a)}")
        if name != "lam":
            bad = a < 0
            if bad.any():
                why = {"mu": "an element inverts", "phi": "the motion is anti-damped: its energy grows",
                       "psi": "the motion is anti-damped: its energy grows"}.get(name, "a modulus or exponent")
                raise ValueError(f"{where}: θ.{name} ({sym}) must be ≥ 0 ({why}), got {sym} = {_first(bad, a)}")
    lam, mu = arrays.get("lam"), arrays.get("mu")
    if lam is not None and (lam < 0).any():
        try:
            bulk = lam + 2.0 * (mu if mu is not None else 0.0) / 3.0
        except ValueError:  # shapes that do not broadcast: the force kernel will say so
            return
        bad = (lam < 0) & ~(bulk > 0)
        if bad.any():
            b = np.broadcast_to(lam, bad.shape)
            m = np.broadcast_to(mu if mu is not None else 0.0, bad.shape)
            idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
            at = f" at index {idx}" if idx else ""
            raise ValueError(f"{where}: θ.lam (λ) may be negative only while the bulk modulus λ + 2μ/3 > 0; "
                             f"got λ = {float(b[idx]):g}, μ = {float(m[idx]):g}{at}")


class DtLimit(NamedTuple):
    """:meth:`Model.dt_limit`: ``limit`` = min(elastic, damped) [time]; ``courant`` (eq 10) and
    ``stable`` (2/ω) make up the elastic part; ``damped`` the integrator's viscous bound;
    ``binding``: "elastic" or "viscous", whichever is smaller."""

    limit: float
    courant: float
    stable: float
    damped: float
    binding: str


class Modes(NamedTuple):
    """:meth:`Model.modes`: the ``k`` lowest undamped natural modes at rest, ascending.

    ``omega (k,)`` angular frequencies [1/time]; ``shapes (k, n, 3)`` mode shapes over the model's
    nodes (FE nodes, then particle slots with a patch; zero on held and frozen dofs), mass-normalised
    (``φᵀ M φ = 1``, M the lumped mass)."""

    omega: np.ndarray
    shapes: np.ndarray

    @property
    def periods(self) -> np.ndarray:
        """``2π/ω (k,)`` [time]."""
        return 2 * np.pi / self.omega



def _omega_max(K, mass: np.ndarray, fixed: np.ndarray | None = None) -> float:
    """``sqrt(λ_max(M⁻¹K))`` over free dofs: K a sparse stiffness, M the lumped masses (N,),
    ``fixed`` an optional (N,3) mask of held components."""
    return float(np.sqrt(max(top_eigenvalue(_mass_scaled(K, mass, fixed)), 0.0)))


def _mass_scaled(K, mass, fixed):
    """``M^{-1/2} K M^{-1/2}`` on the free dofs (sparse), M the lumped masses (N,) repeated ×3."""
    m = np.repeat(np.asarray(mass, np.float64), 3)
    free = np.ones(m.size, bool) if fixed is None else ~np.asarray(fixed).reshape(-1)
    s = sp.diags(1.0 / np.sqrt(m[free]))
    return (s @ K[free][:, free] @ s).tocsr()


def top_eigenvalue(A, tol: float = 1e-10) -> float:
    """Largest eigenvalue of a symmetric ``A`` (scipy sparse matrix or LinearOperator, n×n).

    Lanczos (``eigsh``) from a fixed pseudo-random start (seed 0) — ARPACK's default start is
    random, which made repeated calls differ in their last digits; a symmetric start such as
    ``v0 = 1`` is orthogonal to the antisymmetric modes of a symmetric mesh and can miss the top
    eigenvalue (it did: 1.5 % low on the column) — or dense for n ≤ 3.
    """
    n = A.shape[0]
    if n == 0:
        return 0.0
    if n <= 3:
        dense = A.toarray() if hasattr(A, "toarray") else np.stack([A.matvec(e) for e in np.eye(n)], axis=1)
        return float(np.linalg.eigvalsh(0.5 * (dense + dense.T))[-1])
    v0 = np.random.default_rng(0).standard_normal(n)
    return float(spla.eigsh(A, k=1, which="LA", tol=tol, v0=v0, return_eigenvectors=False)[0])


def filtered_omega2(K, mass, fixed=None) -> float:
    """``λ_max(M⁻¹(K − 2D))`` on the free dofs, D the nodal 3×3 diagonal blocks of K: the eq 11
    filter's effective ω² (module docstring; may be ≤ 0: then the elastic part never limits)."""
    Kc = sp.coo_matrix(K)
    same = (Kc.row // 3) == (Kc.col // 3)
    D = sp.coo_matrix((Kc.data[same], (Kc.row[same], Kc.col[same])), shape=K.shape).tocsr()
    return top_eigenvalue(_mass_scaled((K - 2.0 * D).tocsr(), mass, fixed))


class Spectrum(NamedTuple):
    """What the damped stability limits need, at rest (module docstring, "Stability limits").

    ``omega``: ω_max [1/time] incl. a penalty tool; ``damping_rate``: c_max = λ_max(M⁻¹C)
    [1/time]; ``tau_min``, ``tau_max``: bounds of c/ω² over strain modes [time];
    ``omega_filtered2``: λ_max(M⁻¹(K − 2D)) [1/time²] (eq 11's filter; None if not computed).
    """

    omega: float
    damping_rate: float
    tau_min: float
    tau_max: float
    omega_filtered2: float | None = None
    forward_euler_exact: float | None = None


#: free dofs up to which :func:`forward_euler_limit` is computed exactly (dense eigenvalues)
FE_EXACT_MAX_DOFS = 1500


def forward_euler_limit(K, C, mass, fixed=None) -> float | None:
    """Forward Euler's exact linear limit ``min_λ −2 Re λ / |λ|²`` over the eigenvalues λ ≠ 0 of
    ``[[0, I], [−M⁻¹K, −M⁻¹C]]`` on the free dofs (``|1 + Δtλ| ≤ 1``), dense; None above
    :data:`FE_EXACT_MAX_DOFS` free dofs.  0 when some mode is undamped (Re λ = 0)."""
    m = np.repeat(np.asarray(mass, np.float64), 3)
    free = np.ones(m.size, bool) if fixed is None else ~np.asarray(fixed).reshape(-1)
    n = int(free.sum())
    if n > FE_EXACT_MAX_DOFS:
        return None
    Kf = K[free][:, free].toarray() / m[free][:, None]
    Cf = C[free][:, free].toarray() / m[free][:, None]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Kf, -Cf]])
    lam = np.linalg.eigvals(A)
    scale = max(1.0, float(np.abs(lam).max()))
    lam = lam[np.abs(lam) > 1e-12 * scale]
    return float(max(0.0, np.min(-2.0 * lam.real / np.abs(lam) ** 2))) if lam.size else math.inf


def damping_ratios(params: Params) -> tuple[float, float]:
    """``(τ_min, τ_max)``: the range of ``(u*Cu)/(u*Ku)`` for the isotropic forms of (φ, ψ) and
    (λ, μ): min/max of ``(3φ+2ψ)/(3λ+2μ)`` (volumetric) and ``ψ/μ`` (deviatoric) [time]."""
    lam, mu, phi, psi = (float(p) for p in params)
    r = ((3 * phi + 2 * psi) / (3 * lam + 2 * mu), psi / mu)
    return min(r), max(r)


def symplectic_bound(omega2: float, c: float) -> float:
    """Largest Δt with ``ω²Δt² + 2cΔt ≤ 4``: ``(−c + sqrt(c² + 4ω²))/ω²`` (2/c for ω² ≤ 0)."""
    if omega2 <= 0:
        return 2.0 / c if c > 0 else math.inf
    return 4.0 / (c + math.sqrt(c * c + 4.0 * omega2))  # = (−c + sqrt(c² + 4ω²))/ω², no cancellation


def _mesh_courant_dt(mesh, params: Params, density: float) -> float:
    lam, mu = float(params.lam), float(params.mu)
    if not lam + 2 * mu > 0:
        raise ValueError(f"courant_dt needs λ + 2μ > 0, got λ={lam}, μ={mu}")
    # eq 10's l: the smallest distance between a node and its neighbours (about half an edge for
    # quadratic tets, whose mid-edge nodes are neighbours too)
    return float(mesh.min_node_spacing()) * float(np.sqrt(density / (lam + 2 * mu)))


def _surface_lambda_max(surf, mass) -> float:
    """``λ_max(M^-½ (Σ_s N_s N_sᵀ) M^-½)`` of the surface points ``surf`` (per unit stiffness)."""
    B = sp.csr_matrix(surf.dense(len(mass))) @ sp.diags(1.0 / np.sqrt(mass))
    G = (B @ B.T).toarray()  # S×S: the same non-zero spectrum as M^-½ BᵀB M^-½
    return float(np.linalg.eigvalsh(G).max()) if G.size else 0.0



# --------------------------------------------------------------------------------------------
# limits of a compiled model
# --------------------------------------------------------------------------------------------

_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _cached(model, key, compute):
    store = _CACHE.setdefault(model, {})
    key = (*key, id(model.disc))
    if key not in store:
        store[key] = compute()
    return store[key]


def _energy_law(model) -> bool:
    return bool(getattr(model.disc.law, "energy_law", False))


def _lame(model, params) -> Params:
    """θ as (λ, μ, φ, ψ): itself for the SVK laws; for an energy law its small-strain bound
    (``law.small_strain_lame``: λ + 2μ ≥ its P-wave modulus, μ ≥ its largest shear modulus)."""
    if model is not None and _energy_law(model):
        lam, mu = model.disc.law.small_strain_lame(params)
        return Params(lam, mu, params.phi, params.psi)
    return params


def courant_dt(mesh_or_model, params: Params, density: float | None = None) -> float:
    """Eq 10's Courant bound ``l · sqrt(ρ / (λ + 2μ))``.

    Of a mesh (``density`` ρ, default 1): l is its shortest edge.  Of a compiled model (its scene's
    density): the same, or with an EFG patch the shortest distance between active particles and
    nodes if that is smaller; an energy law's θ enters through its small-strain bound (:func:`_lame`)."""
    model = mesh_or_model if hasattr(mesh_or_model, "integrator") else None
    if model is None:
        return _mesh_courant_dt(mesh_or_model, params, 1.0 if density is None else density)
    params = _lame(model, params)
    rho = model.scene.density if density is None else density
    dt = _mesh_courant_dt(model.mesh, params, rho)
    if model.patch is None:
        return dt
    act = np.asarray(model.disc.active)[:, 0] > 0
    pts = np.asarray(model.X)[act]
    d = cKDTree(pts).query(pts, k=2)[0][:, 1].min()
    return min(dt, float(d) * float(np.sqrt(rho / (float(params.lam) + 2 * float(params.mu)))))


def _elastic_key(model, params) -> tuple:
    """The elastic part of θ (the damper's φ, ψ zeroed) as a hashable key of the rest stiffness."""
    if _energy_law(model):
        return (type(params), *(0.0 if n in ("phi", "psi") else float(v) for n, v in zip(params._fields, params)))
    return ("lame", float(params.lam), float(params.mu))


def _stiffness(model, key: tuple):
    """``(K, held)``: the sparse ``−∂f/∂x`` at rest of the internal force with the elastic θ of
    ``key`` (:func:`_elastic_key`; ``("lame", a, b)``: the SVK law with Lamé (a, b) — also the
    viscous tangent's form with (φ, ψ))."""
    def compute():
        X = model.X
        if key[0] == "lame":
            th = Params(key[1], key[2], 0.0, 0.0)
            if model.patch is None and model.disc.nodal is None:
                K = -force_jacobian(model.mesh, th)
            else:
                disc = model.disc if not _energy_law(model) else model.disc.with_law(SVK)
                K = -disc_force_jacobian(disc, X, th)
        else:  # an energy law's own θ: its jacfwd tangent, through the model's discretization
            K = -disc_force_jacobian(model.disc, X, key[0](*key[1:]))
        return K, model.held()

    return _cached(model, ("K", *key), compute)


def rest_stiffness(model, params):
    """``(K, held)``: the sparse ``(3n, 3n)`` stiffness ``K = −∂f/∂x`` of the internal force at
    rest (jacfwd point blocks, float64, node-major) and the ``(n, 3)`` mask of held or frozen
    components (:meth:`~heartfem.scene.Model.held`); cached per elastic θ."""
    return _stiffness(model, _elastic_key(model, params))


def _top(model, kind: str, key: tuple) -> float:
    def compute():
        K, fixed = _stiffness(model, key)
        mass = np.asarray(model.disc.mass, np.float64)
        return _omega_max(K, mass, fixed) if kind == "omega" else filtered_omega2(K, mass, fixed)

    return _cached(model, (kind, *key), compute)


def omega_max(model, params) -> float:
    """Largest angular frequency ω_max = sqrt(λ_max(M⁻¹K)) at rest over free dofs, K = −∂f/∂x
    of the internal force (Lanczos from a fixed start on the sparse jacfwd stiffness, float64);
    cached per elastic θ."""
    return _top(model, "omega", _elastic_key(model, params))


def damping_rate(model, params) -> float:
    """c_max = λ_max(M⁻¹C) at rest, C = −∂f/∂v: at rest the viscous tangent is SVK's elastic one
    with (λ, μ) → (φ, ψ), whatever the elastic law, so c_max = ω_max(φ, ψ)² (0 without damping)."""
    if not model.damping or (float(params.phi) == 0.0 and float(params.psi) == 0.0):
        return 0.0
    return _top(model, "omega", ("lame", float(params.phi), float(params.psi))) ** 2


def modes(model, params, k: int = 6) -> Modes:
    """The ``k`` lowest natural modes of ``K φ = ω² M φ`` at rest over the free dofs (held and
    frozen ones excluded): K = −∂f/∂x of the internal force (the sparse jacfwd stiffness, with a
    patch its point blocks), M the lumped mass; shift-invert Lanczos about 0 (``eigsh``, one
    sparse LU), float64.  Effects add no stiffness here (a tool at rest is not in contact).
    Without enough held dofs the rigid motions are the lowest modes (ω ≈ 0)."""
    K, fixed = rest_stiffness(model, params)
    free = np.flatnonzero(~fixed.reshape(-1))
    if not 0 < k < len(free):
        raise ValueError(f"modes: k must be between 1 and {len(free) - 1} (free dofs), got {k}")
    m = np.repeat(np.asarray(model.disc.mass, np.float64), 3)[free]
    Kf = sp.csc_matrix(K)[free][:, free]
    v0 = np.random.default_rng(0).standard_normal(len(free))  # ARPACK's default start is random
    w2, V = spla.eigsh(Kf, k=k, M=sp.diags(m).tocsc(), sigma=0.0, which="LM", v0=v0)
    order = np.argsort(w2)
    shapes = np.zeros((k, 3 * model.disc.n_nodes))
    shapes[:, free] = (V[:, order] / np.sqrt((m[:, None] * V[:, order] ** 2).sum(0))).T
    return Modes(np.sqrt(np.clip(w2[order], 0.0, None)), shapes.reshape(k, -1, 3))


def spectrum(model, params) -> Spectrum:
    """:class:`Spectrum` of this scene at rest (what :func:`dt_limit` uses); the parts only some
    schemes need (``Integrator.spectrum_needs``) are computed only for them."""
    w = float(np.hypot(omega_max(model, params), penalty_omega(model)))
    tau = damping_ratios(_lame(model, params)) if model.damping else (0.0, 0.0)
    needs = getattr(model.integrator, "spectrum_needs", frozenset())
    key = _elastic_key(model, params)
    wf = None
    if "filtered" in needs:
        wf = _top(model, "filtered", key) + penalty_omega(model) ** 2
    fe = None
    if "forward_euler_exact" in needs:
        def compute():
            K, fixed = _stiffness(model, key)
            C = _stiffness(model, ("lame", float(params.phi), float(params.psi)))[0] * (1.0 if model.damping else 0.0)
            pen = penalty_omega(model)  # a tool adds undamped stiffness: keep the bound's share
            exact = forward_euler_limit(K, C, np.asarray(model.disc.mass, np.float64), fixed)
            return None if exact is None or pen > 0 else exact

        fe = _cached(model, ("fe", *(float(q) for q in params), model.damping), compute)
    return Spectrum(w, damping_rate(model, params), tau[0], tau[1], wf, fe)


def penalty_omega(model) -> float:
    """``max sqrt(k/m_a)`` over the nodes a penalty tool can touch (0 without a tool).

    With a patch, the surface points add a contact stiffness ``K_c = k Σ_s N_s N_sᵀ`` (N_s the
    point's interpolation weights); their share is ``sqrt(λ_max(M^-½ K_c M^-½))`` with every
    point in contact (the worst case)."""
    w = max((b.penalty_omega for b in model.bound if b.penalty_omega), default=0.0)
    surf = model.disc.surface
    if model.patch is not None and model.contact_on_patch and surf is not None:
        k = max(b.penalty_k for b in model.bound)
        w = max(w, float(np.sqrt(k * _surface_lambda_max(surf, np.asarray(model.disc.mass, np.float64)))))
    return w


def stable_dt(model, params) -> float:
    """``2/ω``, ω² = ω_max² + max k/m: the undamped explicit (symplectic Euler) limit at rest,
    including a penalty tool's contact stiffness where the scene has one."""
    return 2.0 / np.hypot(omega_max(model, params), penalty_omega(model))


def dt_limit(model, params) -> DtLimit:
    """:class:`DtLimit`: ``limit = min(elastic, damped)`` with the elastic part
    ``courant_factor × min(courant, stable)`` (eq 10's Courant Δt, :func:`stable_dt`) and the
    damped part the integrator's ``damped_limit`` of :func:`spectrum` (the viscous limit; module
    docstring, "Stability limits")."""
    courant, stable = courant_dt(model, params), stable_dt(model, params)
    elastic = model.integrator.courant_factor * min(courant, stable)
    damped = float(model.integrator.damped_limit(spectrum(model, params)))
    binding = "viscous" if damped < elastic else "elastic"
    return DtLimit(min(elastic, damped), courant, stable, damped, binding)


def _theta_text(params) -> str:
    """θ in words for a message: ``λ=…, μ=…, φ=…, ψ=…`` (an energy law's own field names)."""
    return ", ".join(f"{_SYMBOL.get(n, n)}={float(v):g}" for n, v in zip(params._fields, params))


def check_dt(model, dt: float, params) -> None:
    """Raise :class:`StabilityError` if Δt exceeds :func:`dt_limit`, naming the bound that bites.

    Eq 10 with the shortest edge can overestimate the stable step of tets (by 1.6× on the
    column), hence the minimum with ``2/ω``; a stiff or light damper (large ψ, small ρ, needle
    elements) caps Δt further through the viscous bound.

    A Δt ≤ 0 or not finite, or a θ no tissue can have (:func:`check_params`), is a ``ValueError``
    naming it, raised before any spectrum is computed.
    """
    check_step(dt, "check_dt")
    check_params(params, "check_dt")
    lim = dt_limit(model, params)
    if float(dt) > lim.limit:
        it = model.integrator
        spec = spectrum(model, params)
        elastic = (f"elastic bound {it.courant_factor:g} × min(Courant Δt {lim.courant:.4g} (eq 10), "
                   f"2/ω {lim.stable:.4g})")
        viscous = (f"viscous bound {lim.damped:.4g} = {it.damped_formula} with c_max = {spec.damping_rate:.4g}, "
                   f"ω = {spec.omega:.4g}, τ_min = {spec.tau_min:.3g}")
        first, second = (viscous, elastic) if lim.binding == "viscous" else (elastic, viscous)
        raise StabilityError(
            f"Δt = {float(dt):.4g} exceeds the {it.name} limit {lim.limit:.4g}, set by the {first}; "
            f"(the {second}); {_theta_text(params)}, ρ={model.scene.density:g}; use a smaller Δt"
        )


# --------------------------------------------------------------------------------------------
# cross-checks: matrix-free ω_max, the exact linear limit of a scheme
# --------------------------------------------------------------------------------------------


def _jit_on_model(fn):
    return jax.jit(fn, static_argnames=("model",))


def _fixed_mask(model) -> np.ndarray:
    """(3 n,) held components of the state's n nodes (FE nodes, then any EFG particles: free)."""
    fixed = np.zeros((int(model.X.shape[0]), 3), bool)
    for b in model.bound:
        if b.fixed is not None:
            fixed[: b.fixed.shape[0]] |= b.fixed
    return fixed.reshape(-1)


def omega_max_matrix_free(model, params, *, tol: float = 1e-10, t: float = 0.0) -> dict:
    """``{"omega_max", "stable_dt", "damping_rate", "damped_stable_dt"}`` of the scene at rest.

    ω_max² is the largest eigenvalue of ``M^{-1/2} K M^{-1/2}`` over the free dofs, K = −∂f/∂x of the
    scene's whole force (internal and effects, at ``t``) applied matrix-free by ``jax.jvp``
    (Lanczos, ``scipy.sparse.linalg.eigsh``); ``damping_rate`` c_max is the largest eigenvalue of
    ``M^{-1/2} C M^{-1/2}``, C = −∂f/∂v (0 without damping).  ``damped_stable_dt =
    (−c + sqrt(c² + 4ω²))/ω²`` with (c_max, ω_max) is symplectic Euler's limit for a mode
    ``ü + c u̇ + ω² u = 0`` (``ω²Δt² + 2cΔt < 4``), decreasing in both: a conservative estimate of
    the damped explicit limit (K and C need not share modes).  Runs in the model's dtype.
    """
    p = model.params(params)
    X = model.X
    zero = jnp.zeros_like(X)
    tj = jnp.asarray(t, model.dtype)
    free = ~_fixed_mask(model)
    s = 1.0 / np.sqrt(np.repeat(np.asarray(model.disc.mass, np.float64), 3))[free]
    n = int(free.sum())

    def full(u):
        out = np.zeros(free.size)
        out[free] = u
        return jnp.asarray(out.reshape(X.shape), model.dtype)

    kx = jax.jit(lambda u: -jax.jvp(lambda x: model.force(x, zero, p, tj), (X,), (u,))[1])
    cv = jax.jit(lambda u: -jax.jvp(lambda v: model.force(X, v, p, tj), (zero,), (u,))[1])

    def top(fn) -> float:
        A = spla.LinearOperator((n, n), dtype=np.float64,
                                matvec=lambda u: s * np.asarray(fn(full(s * np.ravel(u))), np.float64).reshape(-1)[free])
        return top_eigenvalue(A, tol)

    omega = math.sqrt(max(top(kx), 0.0))
    c = max(top(cv), 0.0) if model.damping else 0.0
    damped = (-c + math.sqrt(c * c + 4.0 * omega**2)) / omega**2 if omega > 0 else math.inf
    return {"omega_max": omega, "stable_dt": 2.0 / omega if omega > 0 else math.inf,
            "damping_rate": c, "damped_stable_dt": damped}


@_jit_on_model
def _step_jacobian(model, params, dt, t):
    free = np.flatnonzero(~_fixed_mask(model))  # static: from the scene's constraints
    X = model.X
    integ = model.integrator
    solver = integ.init(model, model.initial_state(), params, dt, t)

    def step(y):
        x = X.reshape(-1).at[free].add(y[: free.size]).reshape(X.shape)
        v = jnp.zeros(X.size, X.dtype).at[free].set(y[free.size:]).reshape(X.shape)
        s = integ.step(model, model.initial_state(x, v), solver, params, dt, t)[0]
        return jnp.concatenate([(s.x - X).reshape(-1)[free], s.v.reshape(-1)[free]])

    return jax.jacfwd(step)(jnp.zeros(2 * free.size, model.dtype))


def step_matrix(model, params, dt, *, t: float = 0.0) -> np.ndarray:
    """The scheme's step map ``(x, v) → (x⁺, v⁺)`` linearised at rest, on the free dofs:
    a dense ``(2n, 2n)`` float64 matrix from ``jax.jacfwd`` (n free dofs; compiled once per model)."""
    return np.asarray(_step_jacobian(model, model.params(params), jnp.asarray(dt, model.dtype),
                                     jnp.asarray(t, model.dtype)), np.float64)


def spectral_radius(model, params, dt, *, t: float = 0.0) -> float:
    """Largest |eigenvalue| of :func:`step_matrix`: > 1 means small perturbations grow."""
    return float(np.max(np.abs(np.linalg.eigvals(step_matrix(model, params, dt, t=t)))))


def linear_stability_limit(model, params, lo: float, hi: float, *, rtol: float = 1e-3,
                           slack: float = 1e-9) -> float | None:
    """The largest Δt in ``[lo, hi]`` with spectral radius ≤ 1 + ``slack``, by bisection in log Δt
    (to relative width ``rtol``); ``hi`` if stable there, None if ``lo`` is already unstable.

    Small-amplitude (linear) theory at rest: exact for the first growth of a perturbation.
    Assumes one stable-to-unstable transition in the bracket.
    """
    stable = lambda dt: spectral_radius(model, params, dt) <= 1.0 + slack  # noqa: E731
    if stable(hi):
        return float(hi)
    if not stable(lo):
        return None
    a, b = math.log(lo), math.log(hi)
    while b - a > rtol:
        m = 0.5 * (a + b)
        if stable(math.exp(m)):
            a = m
        else:
            b = m
    return float(math.exp(a))
