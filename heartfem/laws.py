"""The constitutive laws: Green strain, the elastic laws (energies) and the viscous stress (MODEL.md §2).

The paper uses the O'Brien–Hodgins normalisation without the factor 1/2:

* strain (eq 1)          ``ε = FᵀF − I``            (``ε = 2E``, E Green–Lagrange)
* elastic stress (eq 2)  ``σᵉ = λ tr(ε) I + 2μ ε``
* strain rate (eq 3)     ``ν = FᵀḞ + ḞᵀF``          (``ν = 2Ė``)
* viscous stress (eq 4)  ``σᵛ = φ tr(ν) I + 2ψ ν``

The elastic part is St Venant–Kirchhoff with Lamé (λ, μ); its energy density is
``W = μ E:E + (λ/2)(tr E)²`` and ``σᵉ = 2 ∂W/∂C``-style: the element force built from σ equals
``−∂(V W)/∂x`` (checked with ``jax.grad`` in the tests).  The viscous part has no energy and is
written as the paper writes it.

All functions act on the trailing two axes, so they broadcast over leading batch axes.

Elastic laws (a static choice of the scene; :func:`get_law` and :data:`LAWS`, the registry)
---------------------------------------------------------------------------------------------

A law has ``name``, ``native`` (whether the native CPU kernel implements it), ``energy_density(F, θ)``
and ``piola_correction(F, θ)``: the force kernel evaluates SVK's stress and adds the law's
correction (None for SVK itself), so the SVK path and its derivatives are shared by every law.

* :class:`StVenantKirchhoff` (``"svk"``, :data:`SVK`) — the paper's law, the default.
* :class:`EnergyLaw` subclasses — :class:`NeoHookean`, :class:`Guccione`, :class:`HolzapfelOgden`
  (MODEL.md §9): the energy ``W(F; θ, fibre frame)`` is all they define; the force kernel takes
  ``P = jax.grad(W)`` in place of SVK's stress, their tangents come from ``jax.jacfwd``, and each
  has its own θ pytree (``law.Params``, with the paper's φ, ψ: the damper combines with any law).
* :class:`ClampedSVK` (``"clamped_svk"``) — Inversion-safe St Venant–Kirchhoff: clamped principal stretches (Irving, Teran & Fedkiw 2004).


  Why: SVK's energy ``W = μ E:E + (λ/2)(tr E)²`` depends on F only through ``C = FᵀF``, which does
  not see the sign of ``det F``.  Under a large compression its stress softens (the principal stress
  ``s(λ tr E + 2μ E)`` of a stretch s → 0 goes back to zero) and an inverted element sits in a
  zero-energy well (``F = diag(1, 1, −1)``): nothing pushes it back.  Explicit steps then invert
  elements (tests/test_stability.py, case ``crush_to_inversion``).

  The law (:class:`ClampedSVK`, threshold ``c`` in (0, 1)):

  1. Signed SVD ``F = U diag(s) Vᵀ`` with U, V proper rotations: when ``det F < 0`` the sign goes on
     the smallest singular value, so an inverted element has ``s₃ < 0`` (ITF §4).
  2. Clamp: ``ŝ = max(s, c)`` component-wise.
  3. Energy: SVK's principal-stretch energy ``ψ(s) = μ Σ E_i² + (λ/2)(Σ E_i)²``, ``E_i = (s_i² − 1)/2``,
     extended below the clamp by its first-order Taylor expansion about ŝ:

         ψ̂(s) = ψ(ŝ) + ∇ψ(ŝ) · (s − ŝ)

     so the principal stress ``p = ∂ψ̂/∂s`` of a clamped direction j is ``p_j = ∂ψ/∂s_j(ŝ)``, SVK's
     stress at the clamp — ITF's clamped stress, held constant below c and for s_j < 0, so an
     inverted element is pushed back with a finite force — and an unclamped direction gains
     ``Σ_i H_ji(ŝ)(s_i − ŝ_i)`` (H = ∇²ψ).  That extra term is what makes the law conservative:
     the force is exactly ``−∂(Σ w ψ̂)/∂x``, so the energy that heartfem monitors is the one that
     the scheme (nearly) conserves.  ITF's plain recipe (SVK's P on the clamped diagonal, rotated
     back) differs from this one only in the unclamped directions, by ``λ ŝ_j Σ_i ŝ_i (s_i − ŝ_i)``
     (zero when every direction is clamped, or for λ = 0); it is not the gradient of any energy when
     clamped and unclamped stretches coexist.  ψ̂ is C¹ in s: the stress is continuous at the clamp.
  4. First Piola stress ``P = U diag(p) Vᵀ = ∂ψ̂/∂F`` (the paper's ``½ F σ`` for SVK, MODEL.md eq 8).

  Above the clamp (every s_i > c, in particular at rest and for ``det F > 0`` small strains) ψ̂ = ψ
  and P is SVK's exactly: :func:`piola_correction` is exactly zero there, which is how the force
  kernel uses the law (SVK plus a correction), so the SVK path and its derivatives are untouched.

  Derivatives (``jax.jacfwd`` for the eq 11 filter and the sparse tangent): the SVD's own derivative
  divides by ``s_i² − s_j²`` and is NaN at repeated singular values (F = I at rest).  P therefore has a
  ``custom_jvp`` from the isotropic-tangent formula (Teran et al. 2005): with ``dF̂ = Uᵀ dF V``,

      dP̂_ii = Σ_j Ĥ_ij dF̂_jj,       Ĥ = ∇²ψ̂(s)   (plus ∂p/∂θ dθ)
      dP̂_ij = ½(A+B) dF̂_ij + ½(A−B) dF̂_ji   (i ≠ j),   A = (p_i − p_j)/(s_i − s_j),  B = (p_i + p_j)/(s_i + s_j)
      dP    = U dP̂ Vᵀ

  A → ``½(Ĥ_ii + Ĥ_jj) − Ĥ_ij`` (its limit for a symmetric ψ̂) when ``|s_i − s_j| ≤ √eps·max(1, |s|)``;
  B's denominator vanishes only for an inverted element with ``s₃ = −s_j``, where the signed SVD
  switches which value carries the sign and P itself jumps (ITF accept this measure-zero set): its
  denominator is kept away from zero by the same tolerance.  Accuracy: √eps near repeated values.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "Params",
    "params_like",
    "strain",
    "strain_rate",
    "elastic_stress",
    "viscous_stress",
    "energy_density",
    "lame_from_young",
    "young_poisson",
    "StVenantKirchhoff",
    "SVK",
    "ClampedSVK",
    "signed_svd",
    "clamped_piola",
    "clamped_energy_density",
    "principal_stress",
    "EnergyLaw",
    "NeoHookean",
    "NeoHookeanParams",
    "Guccione",
    "GuccioneParams",
    "HolzapfelOgden",
    "HolzapfelOgdenParams",
    "volumetric_energy",
    "LAWS",
    "get_law",
]


Mat3 = Float[Array, "... 3 3"]


class _ParamsFields(NamedTuple):
    lam: ArrayLike
    mu: ArrayLike
    phi: ArrayLike = 0.0
    psi: ArrayLike = 0.0


class Params(_ParamsFields):
    """Material parameters θ = (λ, μ, φ, ψ) of MODEL.md §2, a JAX pytree (a NamedTuple).

    ``lam``, ``mu``: Lamé coefficients [stress]; ``phi``, ``psi``: viscous coefficients
    [stress · time].  Leaves may be Python floats, scalars or batched arrays (for ``vmap``).
    Density is not a material parameter here: it is passed separately.  Give two values (λ, μ:
    no damper) or four; three is refused — ψ would silently be 0 (issue 22).
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        given = set(cls._fields[:len(args)]) | set(kwargs)
        if "phi" in given and "psi" not in given:
            raise ValueError(f"Params takes 2 values (λ, μ; no damper) or 4 (λ, μ, φ, ψ), got 3: "
                             f"{args!r} {kwargs or ''}; give ψ too (psi=0 for none)")
        return super().__new__(cls, *args, **kwargs)

    def astype(self, dtype) -> "Params":
        """The same parameters as ``dtype`` arrays (never recompiles for a new value)."""
        return Params(*(jnp.asarray(p, dtype) for p in self))


def params_like(params, leaves) -> NamedTuple:
    """θ of the same pytree type as ``params`` (:class:`Params` or an energy law's) with new
    ``leaves``; a plain tuple is taken as :class:`Params`."""
    cls = type(params) if hasattr(params, "_fields") else Params
    return cls(*leaves)


def _eye_like(A: Mat3) -> Mat3:
    return jnp.broadcast_to(jnp.eye(3, dtype=A.dtype), A.shape)


def strain(F: Mat3) -> Mat3:
    """Paper's strain (eq 1): ``ε = FᵀF − I`` = 2 × Green–Lagrange strain."""
    return jnp.swapaxes(F, -1, -2) @ F - _eye_like(F)


def strain_rate(F: Mat3, Fdot: Mat3) -> Mat3:
    """Paper's strain rate (eq 3): ``ν = FᵀḞ + ḞᵀF`` = 2 Ė."""
    A = jnp.swapaxes(F, -1, -2) @ Fdot
    return A + jnp.swapaxes(A, -1, -2)


def _isotropic(T: Mat3, a, b) -> Mat3:
    tr = jnp.trace(T, axis1=-2, axis2=-1)[..., None, None]
    return a * tr * _eye_like(T) + 2.0 * b * T


def elastic_stress(eps: Mat3, params: Params) -> Mat3:
    """Elastic stress (eq 2): ``σᵉ = λ tr(ε) I + 2μ ε``."""
    return _isotropic(eps, params.lam, params.mu)


def viscous_stress(nu: Mat3, params: Params) -> Mat3:
    """Viscous stress (eq 4): ``σᵛ = φ tr(ν) I + 2ψ ν``."""
    return _isotropic(nu, params.phi, params.psi)


def energy_density(F: Mat3, params: Params) -> Float[Array, "..."]:
    """St Venant–Kirchhoff energy per rest volume, ``W = μ E:E + (λ/2)(tr E)²``, E = ε/2."""
    E = 0.5 * strain(F)
    trE = jnp.trace(E, axis1=-2, axis2=-1)
    return params.mu * jnp.sum(E * E, axis=(-2, -1)) + 0.5 * params.lam * trE**2


def lame_from_young(E: float, nu: float) -> tuple[float, float]:
    """(λ, μ) from Young's modulus E and Poisson ratio ν."""
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    return lam, mu


def young_poisson(lam: float, mu: float) -> tuple[float, float]:
    """(E, ν) from Lamé (λ, μ): ``E = μ(3λ+2μ)/(λ+μ)``, ``ν = λ/(2(λ+μ))``."""
    return mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))




# --------------------------------------------------------------------------------------------
# St Venant–Kirchhoff (the paper's law)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StVenantKirchhoff:
    """The paper's elastic law (eq 2), the default.  The force kernel writes its stress out
    (:func:`heartfem.forces.point_forces`) and the native CPU kernel implements it; another law is
    SVK plus a :meth:`piola_correction` (here None: nothing to add)."""

    name = "svk"
    native = True

    def energy_density(self, F: Mat3, params: Params) -> Float[Array, "..."]:
        return energy_density(F, params)

    def piola_correction(self, F: Mat3, params: Params):
        return None

    # the volumetric split W = W_dev(F) + W_vol(m(F)) the locking-free tet averages (heartfem.anp)
    def volumetric_measure(self, F: Mat3) -> Float[Array, "..."]:
        """``m = tr E`` (E = ½(FᵀF − I)): the volumetric strain of W's ``(λ/2)(tr E)²`` term."""
        return 0.5 * (jnp.sum(F * F, axis=(-2, -1)) - 3.0)

    def volumetric_density(self, m, params: Params) -> Float[Array, "..."]:
        """``W_vol(m) = (λ/2) m²`` — so ``W − W_vol = μ E:E``."""
        return 0.5 * _p(params.lam) * m * m


SVK = StVenantKirchhoff()



# --------------------------------------------------------------------------------------------
# the inversion-safe clamped SVK (Irving, Teran & Fedkiw 2004)
# --------------------------------------------------------------------------------------------

def _col(a):
    """A parameter broadcast against a trailing axis of 3 (scalars stay 0-d: no rank promotion)."""
    return a if jnp.ndim(a) == 0 else jnp.expand_dims(a, -1)


def _det3(A: Mat3):
    a = A[..., 0, :]
    b = A[..., 1, :]
    c = A[..., 2, :]
    return jnp.sum(a * jnp.cross(b, c), axis=-1)


def signed_svd(F: Mat3):
    """``F = U diag(s) Vh`` with ``det U = det Vh = +1``; ``s (…,3)`` descending in |s|, and
    ``s₃ < 0`` exactly when ``det F < 0`` (ITF's reflection-free SVD)."""
    U, s, Vh = jnp.linalg.svd(F)
    fu = _det3(U) < 0
    fv = _det3(Vh) < 0
    U = U.at[..., :, 2].multiply(jnp.where(fu, -1.0, 1.0).astype(U.dtype)[..., None])
    Vh = Vh.at[..., 2, :].multiply(jnp.where(fv, -1.0, 1.0).astype(Vh.dtype)[..., None])
    s = s.at[..., 2].multiply(jnp.where(fu ^ fv, -1.0, 1.0).astype(s.dtype))
    return U, s, Vh


def _psi(s, lam, mu):
    """SVK in principal stretches: ``ψ = μ Σ E_i² + (λ/2)(Σ E_i)²``, ``E_i = (s_i² − 1)/2``."""
    E = 0.5 * (s * s - 1.0)
    return mu * jnp.sum(E * E, axis=-1) + 0.5 * lam * jnp.sum(E, axis=-1) ** 2


def _grad_psi(s, lam, mu):
    """``∂ψ/∂s_i = s_i (λ Σ E + 2μ E_i)`` (…,3)."""
    E = 0.5 * (s * s - 1.0)
    return s * (_col(lam) * jnp.sum(E, axis=-1, keepdims=True) + 2.0 * _col(mu) * E)


def _hess_psi_times(s, lam, mu, d):
    """``∇²ψ(s) d`` (…,3): ``H_ij = δ_ij (λ Σ E + 2μ E_i + 2μ s_i²) + λ s_i s_j``."""
    E = 0.5 * (s * s - 1.0)
    diag = _col(lam) * jnp.sum(E, axis=-1, keepdims=True) + 2.0 * _col(mu) * (E + s * s)
    return diag * d + _col(lam) * s * jnp.sum(s * d, axis=-1, keepdims=True)


def principal_stress(s, lam, mu, clamp: float):
    """``p = ∂ψ̂/∂s`` (…,3) of the Taylor-extended clamped energy (module docstring, step 3)."""
    sh = jnp.maximum(s, clamp)
    d = s - sh
    up = (s > clamp).astype(s.dtype)
    return _grad_psi(sh, lam, mu) + up * _hess_psi_times(sh, lam, mu, d)


def _energy_principal(s, lam, mu, clamp: float):
    sh = jnp.maximum(s, clamp)
    return _psi(sh, lam, mu) + jnp.sum(_grad_psi(sh, lam, mu) * (s - sh), axis=-1)


def _diag_times(U, p, Vh):
    return (U * p[..., None, :]) @ Vh


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def clamped_piola(F: Mat3, lam, mu, clamp: float) -> Mat3:
    """First Piola stress ``P = ∂ψ̂/∂F = U diag(p(s)) Vᵀ`` (…,3,3) [stress] of the clamped law."""
    U, s, Vh = signed_svd(F)
    return _diag_times(U, principal_stress(s, lam, mu, clamp), Vh)


@clamped_piola.defjvp
def _clamped_piola_jvp(clamp, primals, tangents):
    F, lam, mu = primals
    dF, dlam, dmu = tangents
    U, s, Vh = signed_svd(F)
    V = jnp.swapaxes(Vh, -1, -2)
    dFh = jnp.swapaxes(U, -1, -2) @ dF @ V
    pfun = lambda s_, l_, m_: principal_stress(s_, l_, m_, clamp)  # noqa: E731
    ds = jnp.diagonal(dFh, axis1=-2, axis2=-1)
    p, dp = jax.jvp(pfun, (s, lam, mu), (ds, dlam, dmu))
    # Ĥ = ∇²ψ̂ column by column (three jvps), for the limit of A at repeated singular values
    eye = jnp.eye(3, dtype=s.dtype)
    H = jnp.stack([jax.jvp(lambda s_: pfun(s_, lam, mu), (s,), (jnp.broadcast_to(eye[k], s.shape),))[1]
                   for k in range(3)], axis=-1)  # H[..., j, k] = ∂p_j/∂s_k
    tol = jnp.sqrt(jnp.finfo(s.dtype).eps) * jnp.maximum(1.0, jnp.max(jnp.abs(s), axis=-1))[..., None, None]
    si, sj = s[..., :, None], s[..., None, :]
    pi, pj = p[..., :, None], p[..., None, :]
    Hd = jnp.diagonal(H, axis1=-2, axis2=-1)
    dif = si - sj
    near = jnp.abs(dif) <= tol
    A = jnp.where(near, 0.5 * (Hd[..., :, None] + Hd[..., None, :]) - H, (pi - pj) / jnp.where(near, 1.0, dif))
    tot = si + sj
    tot = jnp.where(jnp.abs(tot) <= tol, jnp.where(tot < 0, -tol, tol), tot)
    B = (pi + pj) / tot
    off = 0.5 * (A + B) * dFh + 0.5 * (A - B) * jnp.swapaxes(dFh, -1, -2)
    I = jnp.broadcast_to(eye, dFh.shape)
    dPh = off * (1.0 - I) + I * dp[..., None, :]
    return _diag_times(U, p, Vh), U @ dPh @ Vh


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _clamped_energy(F: Mat3, lam, mu, clamp: float):
    return _energy_principal(signed_svd(F)[1], lam, mu, clamp)


@_clamped_energy.defjvp
def _clamped_energy_jvp(clamp, primals, tangents):
    F, lam, mu = primals
    dF, dlam, dmu = tangents
    s = signed_svd(F)[1]
    W, dW = jax.jvp(lambda l_, m_: _energy_principal(s, l_, m_, clamp), (lam, mu), (dlam, dmu))
    P = clamped_piola(F, lam, mu, clamp)
    return W, dW + jnp.sum(P * dF, axis=(-2, -1))


def _any_clamped(F: Mat3, clamp: float):
    """(…) bool: some signed singular value of F is ≤ the clamp (where the law departs from SVK)."""
    return jnp.min(jax.lax.stop_gradient(signed_svd(F)[1]), axis=-1) <= clamp


def clamped_energy_density(F: Mat3, params: Params, clamp: float) -> Float[Array, "..."]:
    """``ψ̂(F)`` per rest volume [energy/length³]: SVK's W exactly where every s_i > c."""
    return jnp.where(_any_clamped(F, clamp), _clamped_energy(F, params.lam, params.mu, clamp),
                     energy_density(F, params))


def _svk_piola(F: Mat3, params: Params) -> Mat3:
    """SVK's ``P = F S``, ``S = λ tr(E) I + 2μ E`` (= ½ F σᵉ of eq 2)."""
    I = jnp.broadcast_to(jnp.eye(3, dtype=F.dtype), F.shape)
    E = 0.5 * (jnp.swapaxes(F, -1, -2) @ F - I)
    trE = jnp.trace(E, axis1=-2, axis2=-1)[..., None, None]
    lam = params.lam if jnp.ndim(params.lam) == 0 else jnp.asarray(params.lam)[..., None, None]
    mu = params.mu if jnp.ndim(params.mu) == 0 else jnp.asarray(params.mu)[..., None, None]
    return F @ (lam * trE * I + 2.0 * mu * E)


@dataclasses.dataclass(frozen=True)
class ClampedSVK:
    """St Venant–Kirchhoff with principal stretches clamped at ``clamp`` (module docstring).

    ``clamp``: the stretch c in (0, 1) below which the stress stops softening (ITF use 0.1–0.3).
    Static (part of the compiled program).  The native CPU kernel implements SVK only: a scene
    with this law runs the pure-JAX force kernel.
    """

    clamp: float = 0.2
    name = "clamped_svk"
    native = False

    def __post_init__(self):
        c = self.clamp
        if not isinstance(c, (int, float)) or not 0.0 < float(c) < 1.0:
            raise ValueError(f"ClampedSVK.clamp must be a number in (0, 1) (a principal stretch), got {c!r}")
        object.__setattr__(self, "clamp", float(c))

    def energy_density(self, F: Mat3, params: Params) -> Float[Array, "..."]:
        """``ψ̂(F)`` per rest volume (module docstring)."""
        return clamped_energy_density(F, params, self.clamp)

    def piola(self, F: Mat3, params: Params) -> Mat3:
        """First Piola stress ``∂ψ̂/∂F`` (…,3,3)."""
        return _svk_piola(F, params) + self.piola_correction(F, params)

    def piola_correction(self, F: Mat3, params: Params) -> Mat3:
        """``P_clamped − P_SVK`` (…,3,3): exactly zero (value and derivative) where every s_i > c."""
        dP = clamped_piola(F, params.lam, params.mu, self.clamp) - _svk_piola(F, params)
        return jnp.where(_any_clamped(F, self.clamp)[..., None, None], dP, 0.0)


# --------------------------------------------------------------------------------------------
# hyperelastic energies of cardiac mechanics (MODEL.md §9): stresses by jax.grad, never by hand
# --------------------------------------------------------------------------------------------


class NeoHookeanParams(NamedTuple):
    """θ of :class:`NeoHookean`: shear modulus ``mu`` and bulk modulus ``kappa`` [stress]; the
    paper's viscous ``phi``, ``psi`` [stress·time] (the damper combines with every law)."""

    mu: ArrayLike
    kappa: ArrayLike
    phi: ArrayLike = 0.0
    psi: ArrayLike = 0.0


class GuccioneParams(NamedTuple):
    """θ of :class:`Guccione`: ``C`` [stress], the exponents ``bf``, ``bt``, ``bfs`` [-], bulk
    ``kappa`` [stress]; the paper's viscous ``phi``, ``psi``."""

    C: ArrayLike
    bf: ArrayLike
    bt: ArrayLike
    bfs: ArrayLike
    kappa: ArrayLike
    phi: ArrayLike = 0.0
    psi: ArrayLike = 0.0


class HolzapfelOgdenParams(NamedTuple):
    """θ of :class:`HolzapfelOgden` (2009): ``a`` [stress], ``b`` [-] (isotropic); ``af, bf``,
    ``as_, bs`` (fibre, sheet); ``afs, bfs`` (fibre–sheet shear); bulk ``kappa``; ``phi, psi``."""

    a: ArrayLike
    b: ArrayLike
    af: ArrayLike
    bf: ArrayLike
    as_: ArrayLike
    bs: ArrayLike
    afs: ArrayLike
    bfs: ArrayLike
    kappa: ArrayLike
    phi: ArrayLike = 0.0
    psi: ArrayLike = 0.0


def _p(q):
    """A parameter broadcast against per-point values (scalars, or one value per point)."""
    return jnp.asarray(q)


def _kinematics(F: Mat3):
    """``(C, J, C̄)``: right Cauchy–Green ``FᵀF``, ``J = det F`` and the isochoric ``J^(−2/3) C``."""
    C = jnp.swapaxes(F, -1, -2) @ F
    J = jnp.linalg.det(F)
    return C, J, J[..., None, None] ** (-2.0 / 3.0) * C


def volumetric_energy(J, kappa):
    """``U(J) = κ/4 (J² − 1 − 2 ln J)`` [stress]: zero with zero slope at J = 1, ∞ as J → 0⁺;
    small-strain bulk modulus κ (λ = κ − 2μ/3 of the matching linear law)."""
    return 0.25 * kappa * (J * J - 1.0 - 2.0 * jnp.log(J))


def _fibre_frame(frame, shape):
    if frame is None:
        raise ValueError("this law is anisotropic: it needs a fibre frame per quadrature point "
                         "(Scene(fibres=...), heartfem.fibres)")
    return frame


class EnergyLaw:
    """An elastic law given by its energy density ``W(F; θ, frame)`` per rest volume: the first
    Piola stress is ``jax.grad`` of it and every tangent ``jax.jacfwd`` of that (STYLE.md habit 3).
    ``frame (..., 3, 3)``: rows the unit fibre, sheet and sheet-normal directions f₀, s₀, n₀ at
    rest, one per quadrature point (None for an isotropic law).  The paper's viscous stress
    (φ, ψ of θ) adds to any law in the force kernel."""

    native = False
    energy_law = True
    anisotropic = False
    Params: type = NeoHookeanParams

    def energy_density(self, F: Mat3, params, frame=None) -> Float[Array, "..."]:  # pragma: no cover
        raise NotImplementedError

    def small_strain_lame(self, params) -> tuple[float, float]:  # pragma: no cover - abstract
        """``(λ, μ)`` with λ + 2μ ≥ the law's small-strain P-wave modulus and μ ≥ its largest shear
        modulus at rest: what a Courant Δt and the damped bounds of :mod:`heartfem.stability` use."""
        raise NotImplementedError

    def piola(self, F: Mat3, params, frame=None) -> Mat3:
        """First Piola stress ``P = ∂W/∂F (…, 3, 3)`` by ``jax.grad`` (each point's W depends on
        its own F only, so the gradient of the sum is the pointwise gradient)."""
        return jax.grad(lambda G: jnp.sum(self.energy_density(G, params, frame)))(F)

    def volumetric_measure(self, F: Mat3) -> Float[Array, "..."]:
        """``m = J = det F``: every energy law here is ``W_iso(C̄) + U(J)``."""
        return jnp.linalg.det(F)

    def volumetric_density(self, m, params) -> Float[Array, "..."]:
        """``W_vol(J) = U(J)`` (:func:`volumetric_energy`, bulk penalty κ)."""
        return volumetric_energy(m, _p(params.kappa))


@dataclasses.dataclass(frozen=True)
class NeoHookean(EnergyLaw):
    """Compressible neo-Hookean: ``W = μ/2 (Ī₁ − 3) + U(J)`` (:func:`volumetric_energy`), Ī₁ =
    J^(−2/3) tr C.  Isotropic; the small-strain limit is linear elasticity with (λ = κ − 2μ/3, μ);
    κ → ∞ approaches incompressibility (and locks linear tets)."""

    name = "neo_hookean"
    Params = NeoHookeanParams

    def small_strain_lame(self, params):
        """``(λ, μ)`` of the linear law it reduces to: ``(κ − 2μ/3, μ)``."""
        return float(params.kappa) - 2.0 * float(params.mu) / 3.0, float(params.mu)

    def energy_density(self, F: Mat3, params, frame=None):
        _, J, Cb = _kinematics(F)
        I1b = jnp.trace(Cb, axis1=-2, axis2=-1)
        return 0.5 * _p(params.mu) * (I1b - 3.0) + volumetric_energy(J, _p(params.kappa))


@dataclasses.dataclass(frozen=True)
class Guccione(EnergyLaw):
    """Guccione (transversely isotropic Fung): ``W = C/2 (e^Q − 1) + U(J)`` with the isochoric Green
    strain ``Ē = ½(C̄ − I)`` in the fibre frame, ``Q = b_f Ē_ff² + b_t (Ē_ss² + Ē_nn² + 2Ē_sn²) +
    2 b_fs (Ē_fs² + Ē_fn²)`` (MODEL.md §9).  With b_f = b_t = b_fs = b its small-strain limit is
    linear elasticity with μ = C b / 2, λ = κ − 2μ/3."""

    name = "guccione"
    anisotropic = True
    Params = GuccioneParams

    def small_strain_lame(self, params):
        """``(λ, μ)`` bounding its small-strain stiffness: μ = C max(b_f, b_t, b_fs)/2 (the stiffest
        shear), λ = κ − 2μ/3 (exact when the three exponents are equal)."""
        mu = float(params.C) * max(float(params.bf), float(params.bt), float(params.bfs)) / 2.0
        return float(params.kappa) - 2.0 * mu / 3.0, mu

    def energy_density(self, F: Mat3, params, frame=None):
        R = _fibre_frame(frame, F.shape)
        _, J, Cb = _kinematics(F)
        E = 0.5 * (R @ Cb @ jnp.swapaxes(R, -1, -2) - _eye_like(Cb))  # Ē in (f, s, n)
        Q = (_p(params.bf) * E[..., 0, 0] ** 2
             + _p(params.bt) * (E[..., 1, 1] ** 2 + E[..., 2, 2] ** 2 + 2.0 * E[..., 1, 2] ** 2)
             + 2.0 * _p(params.bfs) * (E[..., 0, 1] ** 2 + E[..., 0, 2] ** 2))
        return 0.5 * _p(params.C) * jnp.expm1(Q) + volumetric_energy(J, _p(params.kappa))


@dataclasses.dataclass(frozen=True)
class HolzapfelOgden(EnergyLaw):
    """Holzapfel–Ogden (2009): ``W = a/(2b) (e^{b(Ī₁−3)} − 1) + Σ_{i=f,s} a_i/(2b_i) (e^{b_i ⟨I₄ᵢ−1⟩²} − 1)
    + a_fs/(2b_fs) (e^{b_fs I₈fs²} − 1) + U(J)``, I₄ᵢ = i₀·C i₀, I₈fs = f₀·C s₀.  ``⟨x⟩ = max(x, 0)``
    is the switch that keeps fibres and sheets from acting in compression (C¹: ⟨x⟩² is).  With
    a_f = a_s = a_fs = 0 the small-strain limit is linear elasticity with μ = a, λ = κ − 2μ/3."""

    name = "holzapfel_ogden"
    anisotropic = True
    Params = HolzapfelOgdenParams

    def small_strain_lame(self, params):
        """``(λ, μ)`` bounding its small-strain stiffness: a fibre or sheet in tension adds 4 a_i to
        the P-wave modulus κ + 4a/3 and the fibre–sheet term a_fs to a shear modulus, so μ = a +
        3 max(a_f, a_s) + a_fs, λ = κ − 2μ/3 (exact for a_i = 0).  The fibre terms use the full C
        and so respond to a dilatation too: the bound is for the Δt checks, not an identity."""
        mu = float(params.a) + 3.0 * max(float(params.af), float(params.as_)) + float(params.afs)
        return float(params.kappa) - 2.0 * mu / 3.0, mu

    def energy_density(self, F: Mat3, params, frame=None):
        R = _fibre_frame(frame, F.shape)
        C, J, Cb = _kinematics(F)
        I1b = jnp.trace(Cb, axis1=-2, axis2=-1)
        # I₄ᵢ − 1 = 2 i₀·E i₀ and I₈fs = 2 f₀·E s₀ with E = ½(C − I): exactly 0 at rest (not ±1 ulp),
        # so the fibres' switch sits on the compression side there and the rest tangent is the
        # isotropic one whatever the frame's rounding
        Ef = R @ (0.5 * (C - _eye_like(C))) @ jnp.swapaxes(R, -1, -2)

        def exp_term(a, b, x):  # a/(2b) (e^{b x} − 1); a x / 2 at b = 0 (double where: finite gradients)
            a, b = _p(a), _p(b)
            safe = jnp.where(b == 0, 1.0, b)
            return jnp.where(b == 0, 0.5 * a * x, 0.5 * a * jnp.expm1(safe * x) / safe)

        tension = lambda x: jnp.where(x > 0, x, 0.0) ** 2  # noqa: E731  (⟨x⟩², C¹, zero for x ≤ 0)
        return (exp_term(params.a, params.b, I1b - 3.0) + exp_term(params.af, params.bf, tension(2.0 * Ef[..., 0, 0]))
                + exp_term(params.as_, params.bs, tension(2.0 * Ef[..., 1, 1]))
                + exp_term(params.afs, params.bfs, (2.0 * Ef[..., 0, 1]) ** 2) + volumetric_energy(J, _p(params.kappa)))


LAWS: dict[str, type] = {"svk": StVenantKirchhoff, "clamped_svk": ClampedSVK, "neo_hookean": NeoHookean,
                         "guccione": Guccione, "holzapfel_ogden": HolzapfelOgden}
"""The law registry: name → class.  :func:`get_law` accepts these names (``"svk"``, St
Venant–Kirchhoff, eq 2, θ = :class:`Params`; ``"clamped_svk"``, inversion-safe clamped principal
stretches; the energies ``"neo_hookean"``, ``"guccione"``, ``"holzapfel_ogden"``, each with its own
θ pytree, ``law.Params``); a new energy joins by adding its class here."""


def get_law(spec=None, **options):
    """An elastic law from an instance, a name in :data:`LAWS` (``options`` go to its class, e.g.
    ``get_law("clamped_svk", clamp=0.3)``), a mapping ``{"name": ..., **options}``, or None (SVK)."""
    if spec is None:
        spec = "svk"
    if isinstance(spec, dict):
        spec = dict(spec)
        name = spec.pop("name", None)
        return get_law(name, **{**spec, **options})
    if isinstance(spec, tuple(LAWS.values())):
        if options:
            raise ValueError(f"get_law: options {sorted(options)} given with a law instance {spec!r}")
        return spec
    if spec == "svk":
        if options:
            raise ValueError(f"the 'svk' law takes no options, got {sorted(options)}")
        return SVK
    if spec not in LAWS:
        raise ValueError(f"unknown elastic law {spec!r}; choose one of {list(LAWS)}")
    fields = {f.name for f in dataclasses.fields(LAWS[spec])}
    bad = set(options) - fields
    if bad:
        only = " and ".join(repr(f) for f in sorted(fields))
        raise ValueError(f"the {spec!r} law takes only {only}, got {sorted(bad)}")
    return LAWS[spec](**options)
