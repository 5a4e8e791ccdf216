"""Known answers from the literature (MODEL.md §8): column frequency, Lamé thick sphere."""

import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import stability
from heartfem.stepping.static import BandedSolver, equilibrium_equations, solve_static

from experiments.land2015 import newton


def _first_longitudinal_frequency(mesh, lam, mu, rho=1.0):
    """Lowest mode of K φ = ω² M φ (lumped M, clamped bottom) whose kinetic energy is mostly axial (> 90 %)."""
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"),), density=rho, damping=False, dtype="float64").compile()
    modes = stability.modes(model, hf.Params(lam, mu), k=12)
    m = np.asarray(model.disc.mass)[:, None]
    for w, u in zip(modes.omega, modes.shapes):
        assert np.isclose((m * u**2).sum(), 1.0)  # mass-normalised
        if (m[:, 0] * u[:, 2] ** 2).sum() > 0.9:
            return w / (2 * np.pi)
    raise AssertionError("no longitudinal mode among the 12 lowest")


def test_clamped_free_column_first_longitudinal_frequency(x64):
    lam, mu, L = 0.0, 100.0, 4.0  # ν = 0: E = 2μ
    E, _ = hf.young_poisson(lam, mu) if lam else (2 * mu, 0.0)
    f_exact = 1.0 / (4 * L) * np.sqrt(E / 1.0)
    errs = [(_first_longitudinal_frequency(hf.shapes.column(n), lam, mu) - f_exact) / f_exact for n in (1, 2, 4)]
    assert abs(errs[-1]) < 0.02
    assert all(e < 0 for e in errs)  # lumped mass converges from below (MODEL.md §8)
    assert abs(errs[-1]) < abs(errs[0])


def test_modes_refuse_a_count_outside_the_free_dofs(x64):
    model = hf.Scene(hf.shapes.column(1), (hf.FixedNodes("bottom"),), damping=False, dtype="float64").compile()
    n_free = int((~model.held()).sum())
    for k in (0, n_free):
        with pytest.raises(ValueError, match=f"k must be between 1 and {n_free - 1}"):
            stability.modes(model, hf.Params(1.0, 1.0), k=k)


def _lame_sphere(level, a=1.0, b=2.0, E=1000.0, nu=0.3, p=1.0, order=1, formulation="standard", linear=False, **kw):
    """Relative errors of the mean radial displacement on INNER and OUTER against Lamé's solution
    (MODEL.md §8).  ``order=2``: 10-node tets whose mid-edge nodes on every concentric layer of the
    shell (INNER, OUTER and the transmural layers between) lie on their sphere.  Linear-elastic
    in the limit: SVK at a strain of ~10⁻³ (the geometric nonlinearity is ~0.1 % of the answer)."""
    mesh = hf.shapes.ellipsoid_shell(level, outer=(b, b, b), inner_ratio=a / b, **kw)
    if order == 2:
        layers = np.linspace(a, b, kw.get("n_trans", 1) * 2**level + 1)
        mesh = mesh.to_quadratic(hf.shapes.ellipsoid_projector([(r, r, r) for r in layers], polar_axis=0))
    X = mesh.points
    effects = [hf.Pressure("INNER", (0.0,), (p,))]
    # remove rigid motions without constraining the radial expansion: the six outer axis points
    # may only move along their axis
    for ax in range(3):
        for sgn in (1.0, -1.0):
            target = np.zeros(3)
            target[ax] = sgn * b
            i = int(np.argmin(np.linalg.norm(X - target, axis=1)))
            assert np.linalg.norm(X[i] - target) < 1e-9
            effects.append(hf.FixedNodes([i], components=tuple(c for c in range(3) if c != ax)))
    lam, mu = hf.lame_from_young(E, nu)
    if order == 1 and formulation == "standard":
        model = hf.Scene(mesh, tuple(effects), damping=False, dtype="float64").compile()
        x = solve_static(model, hf.Params(lam, mu), load_steps=1).x
    elif linear:  # Lamé's problem is linear: one Newton step from rest (the linearised equilibrium)
        model = hf.Scene(mesh, tuple(effects), damping=False, dtype="float64",
                         formulation=formulation).compile(hf.BDF2(inertia=False))
        residual, tangent, free = equilibrium_equations(model, hf.Params(lam, mu))
        X0 = jnp.asarray(X)
        r = np.asarray(residual(X0, 1.0, 0.0)).reshape(-1)[free]
        du = np.zeros(X.size)
        du[free] = BandedSolver()(tangent(X0, 1.0, 0.0), -r)
        x = X + du.reshape(X.shape)
    else:  # the band-ordered sparse LU of the Land experiment's Newton: spsolve's ordering fills P2 ~4× more
        model = hf.Scene(mesh, tuple(effects), damping=False, dtype="float64",
                         formulation=formulation).compile(hf.BDF2(inertia=False))
        x, _ = newton(model, hf.Params(lam, mu), 1)
    u = np.asarray(x) - X
    ur = (u * X).sum(1) / np.linalg.norm(X, axis=1)

    def exact(r):
        return p * a**3 / (b**3 - a**3) * ((1 - 2 * nu) * r / E + (1 + nu) * b**3 / (2 * E * r**2))

    return {s: ur[mesh.node_set(s)].mean() / exact(r) - 1 for s, r in (("INNER", a), ("OUTER", b))}


@pytest.mark.slow
def test_thick_sphere_under_internal_pressure_matches_lame(x64):
    coarse = _lame_sphere(1)
    fine = _lame_sphere(2, n_trans=3)  # 19,008 tets, 12 elements through the wall
    assert abs(fine["INNER"]) < 0.03 and abs(fine["OUTER"]) < 0.03
    assert abs(fine["INNER"]) < abs(coarse["INNER"]) / 3


@pytest.mark.slow
def test_thick_sphere_at_nu_0499_within_one_percent_on_quadratic_tets(x64):
    """Issue 17's test: the Lamé sphere at ν = 0.499 within 1 % on P2 — level 2 (6336 tets, 9522
    nodes, 4 layers through the wall), linear elasticity as Lamé's solution is (one Newton step
    from rest, ~38 s here): measured −0.13 % INNER, −0.65 % OUTER (the full SVK Newton: −0.10 % /
    −0.68 %, 126 s of CPU).  Four layers through the wall are needed: level 1 (two layers) is
    −2.1 % / −3.9 %."""
    fine = _lame_sphere(2, nu=0.499, order=2, linear=True)  # linear elasticity: one Newton step from rest
    assert abs(fine["INNER"]) < 0.01 and abs(fine["OUTER"]) < 0.01
