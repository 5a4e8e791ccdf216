"""Hyperelastic energies (heartfem.laws, MODEL.md §9) and the rule-based fibres (heartfem.fibres).

Every energy law: zero stress at rest, force = −∇(energy) through the force kernel, the jacfwd
tangent against finite differences, the small-strain limit equal to linear elasticity with the
matching (λ, μ), frame indifference; the anisotropic laws stiffer along the fibre, and
Holzapfel–Ogden's fibres idle in compression.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import fibres, laws
from heartfem.discretize import from_mesh, tet_gradients
from heartfem.jacobian import element_jacobians

jax.config.update("jax_enable_x64", True)

NH = (laws.NeoHookean(), laws.NeoHookeanParams(mu=1.5, kappa=20.0, phi=0.1, psi=0.2))
GU = (laws.Guccione(), laws.GuccioneParams(C=1.2, bf=8.0, bt=2.0, bfs=4.0, kappa=20.0, phi=0.1, psi=0.2))
HO = (laws.HolzapfelOgden(), laws.HolzapfelOgdenParams(a=0.6, b=5.0, af=2.0, bf=8.0, as_=1.0, bs=6.0, afs=0.5,
                                                       bfs=4.0, kappa=20.0, phi=0.1, psi=0.2))
LAWS = {"neo_hookean": NH, "guccione": GU, "holzapfel_ogden": HO}


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _frame(rng):
    return _rotation(rng)  # rows: an orthonormal (f, s, n)


@pytest.mark.parametrize("name", sorted(LAWS))
def test_zero_stress_and_energy_at_rest(name):
    law, th = LAWS[name]
    R = jnp.asarray(_frame(np.random.default_rng(0)))
    I = jnp.eye(3)
    assert abs(float(law.energy_density(I, th, R))) < 1e-14
    assert float(jnp.abs(law.piola(I, th, R)).max()) < 1e-12


@pytest.mark.parametrize("name", sorted(LAWS))
def test_frame_indifference(name, rng):
    law, th = LAWS[name]
    R = jnp.asarray(_frame(rng))
    F = jnp.asarray(np.eye(3) + 0.2 * rng.standard_normal((3, 3)))
    Q = jnp.asarray(_rotation(rng))
    np.testing.assert_allclose(law.energy_density(Q @ F, th, R), law.energy_density(F, th, R), rtol=1e-12)
    np.testing.assert_allclose(law.piola(Q @ F, th, R), Q @ law.piola(F, th, R), rtol=1e-10, atol=1e-12)


def _small_strain_lame(name):
    """The linear law an energy reduces to at small strain (module docstring)."""
    law, th = LAWS[name]
    if name == "neo_hookean":
        return law, th, th.mu
    if name == "guccione":  # equal exponents: isotropic Fung, μ = C b / 2
        th = th._replace(bf=3.0, bt=3.0, bfs=3.0)
        return law, th, th.C * 3.0 / 2.0
    th = th._replace(af=0.0, as_=0.0, afs=0.0)  # Holzapfel–Ogden without fibre terms: μ = a
    return law, th, th.a


@pytest.mark.parametrize("name", sorted(LAWS))
def test_small_strain_limit_is_linear_elasticity(name, rng):
    """dP/dF at F = I applied to H equals λ tr(H) I + 2μ sym(H), with λ = κ − 2μ/3."""
    law, th, mu = _small_strain_lame(name)
    lam = th.kappa - 2.0 * mu / 3.0
    R = jnp.asarray(_frame(rng))
    H = jnp.asarray(rng.standard_normal((3, 3)))
    _, dP = jax.jvp(lambda F: law.piola(F, th, R), (jnp.eye(3),), (H,))
    sym = 0.5 * (H + H.T)
    np.testing.assert_allclose(dP, lam * jnp.trace(H) * jnp.eye(3) + 2.0 * mu * sym, rtol=1e-10, atol=1e-10)


def _tiny(rng, name, damping=True):
    mesh = hf.shapes.column(1)
    law, th = LAWS[name]
    frames = np.stack([_frame(rng) for _ in range(mesh.n_tets)])
    disc = from_mesh(mesh, 1.0, jnp.float64).with_law(law).with_frames((frames,))
    x = jnp.asarray(mesh.points + 0.05 * rng.standard_normal(mesh.points.shape))
    v = jnp.asarray(0.1 * rng.standard_normal(mesh.points.shape))
    return mesh, law, th, disc, x, v


@pytest.mark.parametrize("name", sorted(LAWS))
def test_force_is_minus_the_energy_gradient(name, rng):
    mesh, law, th, disc, x, _ = _tiny(rng, name)
    f = hf.internal_force(x, None, th, disc, damping=False)
    g = jax.grad(lambda y: hf.elastic_energy(y, th, disc))(x)
    np.testing.assert_allclose(np.asarray(f), -np.asarray(g), rtol=1e-10, atol=1e-12 * float(jnp.abs(g).max()))
    assert float(jnp.abs(f).max()) > 1e-3  # the deformation is not trivial


@pytest.mark.parametrize("name", sorted(LAWS))
def test_jacfwd_tangent_matches_finite_differences(name, rng):
    """The element tangent (jax.jacfwd through jax.grad of the energy, the damper included)."""
    mesh, law, th, disc, x, v = _tiny(rng, name)
    J = np.asarray(element_jacobians(x, v, th, disc, damping=True))  # (E, 12, 12)
    sup = np.asarray(disc.supports[0])
    e = 3
    f = jax.jit(lambda xe: hf.forces.point_forces(xe, v[sup[e]], disc.grads[0][e], disc.weights[0][e], th, True,
                                                   law, disc.frames[0][e]).reshape(-1))
    xe = x[sup[e]]
    h = 1e-6
    fd = np.stack([(np.asarray(f(xe.reshape(-1).at[k].add(h).reshape(4, 3)))
                    - np.asarray(f(xe.reshape(-1).at[k].add(-h).reshape(4, 3)))) / (2 * h) for k in range(12)], axis=1)
    np.testing.assert_allclose(J[e], fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


@pytest.mark.parametrize("name", ["guccione", "holzapfel_ogden"])
def test_stiffer_along_the_fibre(name):
    law, th = LAWS[name]
    R = jnp.eye(3)  # f = x, s = y, n = z
    def stretch(i):  # isochoric: 1.1 along axis i, 1/sqrt(1.1) across (the bulk term stays at rest)
        d = jnp.full(3, 1.0 / np.sqrt(1.1)).at[i].set(1.1)
        return jnp.diag(d)

    W = [float(law.energy_density(stretch(i), th, R)) for i in range(3)]
    assert W[0] > 1.5 * W[2] and W[0] > 1.5 * W[1], W


def test_holzapfel_ogden_fibres_idle_in_compression():
    law, th = HO
    R = jnp.eye(3)
    compress = jnp.diag(jnp.array([0.9, 1.0 / np.sqrt(0.9), 1.0 / np.sqrt(0.9)]))  # isochoric shortening along f
    no_fibres = th._replace(af=0.0)
    assert float(law.energy_density(compress, th, R)) == pytest.approx(float(law.energy_density(compress, no_fibres, R)))
    pull = jnp.diag(jnp.array([1.1, 1.0 / np.sqrt(1.1), 1.0 / np.sqrt(1.1)]))
    assert float(law.energy_density(pull, th, R)) > float(law.energy_density(pull, no_fibres, R)) + 1e-3


def test_lv_fibres_rotate_through_the_wall():
    mesh = hf.shapes.lv_ellipsoid()
    frames = fibres.lv_fibres(mesh)
    assert frames.shape == (mesh.n_tets, 3, 3)
    t, alpha = fibres.helix_angles(frames, mesh)
    # α = 60 − 120 t exactly at every point (the rule), and the wall spans the range
    np.testing.assert_allclose(alpha, 60.0 - 120.0 * t, atol=1e-6)
    assert t.min() < 0.25 and t.max() > 0.75
    # the sheet is the transmural direction: from the cavity outwards, ⊥ the fibre
    c = np.asarray(mesh.points)[np.asarray(mesh.tets)].mean(axis=1)
    radial = c.copy()
    radial[:, 2] = 0.0
    mid = c[:, 2] < 0.0  # below the equator of the truncated ellipsoids
    assert np.mean(np.sum(frames[mid, 1] * radial[mid], axis=1) > 0) > 0.95


def test_bad_frames_and_missing_fibres_are_refused():
    frames = np.tile(np.eye(3), (4, 1, 1))
    frames[2, 0] *= 1.5
    with pytest.raises(ValueError, match="frame 2 is not orthonormal"):
        fibres.check_frames(frames)
    mesh = hf.shapes.lv_ellipsoid()
    with pytest.raises(ValueError, match="anisotropic"):
        hf.Scene(mesh, (), law="guccione", dtype="float64").compile()
    with pytest.raises(ValueError, match="give one per point"):
        hf.Scene(mesh, (), law="guccione", dtype="float64", fibres=np.tile(np.eye(3), (3, 1, 1))).compile()


def test_an_energy_law_runs_an_lv_beat_under_bdf2(compile_o0):
    """The pressurised LV with the Holzapfel–Ogden law and rule-based fibres, BDF2 through the
    one driver: it converges, inflates, and the jacfwd derivative w.r.t. θ is finite."""
    mesh = hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=1)
    law, th = HO
    th = laws.HolzapfelOgdenParams(2e-4, 5.0, 1e-3, 8.0, 5e-4, 5.0, 2e-4, 5.0, 0.05, 1e-4, 1e-4)
    scene = hf.Scene(mesh, (hf.FixedNodes("BASE"), hf.Pressure("ENDO", times=(0, 50), values=(0, 2e-4))),
                     dtype="float64", law="holzapfel_ogden", fibres="lv")
    model = scene.compile(hf.BDF2())
    # both programs compiled with LLVM at optimisation level 0: the test is compile-bound (6 BDF2
    # steps on 216 tets), level 0 compiles in about half the time and computes the same function
    def run(p):
        return hf.simulate(model, model.initial_state(), p, 10.0, 6, 3)

    traj = compile_o0(run, th)(th)
    assert traj.message == "ok"
    assert hf.cavity_volume(mesh, points=traj.x[-1]) > 1.01 * hf.cavity_volume(mesh)
    a = jnp.asarray(th.a)
    d = compile_o0(jax.jacfwd(lambda a: run(th._replace(a=a)).x[-1]), a)(a)
    assert np.all(np.isfinite(np.asarray(d))) and float(jnp.abs(d).max()) > 0


def test_active_stress_is_the_fibre_energy_gradient_and_contracts_the_lv():
    """ActiveStress: at fixed t its force is −∂/∂x Σ w ½ T (I₄f − 1); on the LV a positive tension
    shortens the fibres and empties the cavity (statically, BDF2's tangent through jacfwd)."""
    from heartfem.stepping.static import solve_static

    mesh = hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=1)
    eff = hf.effects.ActiveStress(times=(0.0, 10.0), values=(0.0, 1e-3))
    b = eff.bind(mesh, np.ones(mesh.n_nodes), jnp.float64)
    frames = fibres.lv_fibres(mesh)
    grad, vol = tet_gradients(mesh.points, mesh.tets)
    x = jnp.asarray(mesh.points + 0.1 * np.random.default_rng(3).standard_normal(mesh.points.shape))

    def energy(y, T):
        F = jnp.einsum("eki,ekj->eij", y[mesh.tets], grad)
        Ff = jnp.einsum("eij,ej->ei", F, frames[:, 0])
        I4 = jnp.sum(Ff * Ff, axis=-1)
        return jnp.sum(vol * 0.5 * T * (I4 - 1.0))

    np.testing.assert_allclose(np.asarray(b.force(x, None, 5.0)), -np.asarray(jax.grad(energy)(x, 0.5e-3)),
                               rtol=1e-10, atol=1e-16)
    assert float(jnp.abs(b.force(x, None, 0.0)).max()) == 0.0  # no tension, no force
    th = hf.Params(0.01, 1.6e-3, 0.0, 0.0)
    model = hf.Scene(mesh, (hf.FixedNodes("BASE"), eff), dtype="float64").compile(hf.BDF2(inertia=False))
    res = solve_static(model, th, t=10.0, load_steps=3)
    assert hf.cavity_volume(mesh, points=res.x) < 0.9 * hf.cavity_volume(mesh)
    F = np.einsum("eki,ekj->eij", np.asarray(res.x)[mesh.tets], grad)
    fibre_stretch = np.linalg.norm(np.einsum("eij,ej->ei", F, frames[:, 0]), axis=1)
    assert np.median(fibre_stretch) < 0.97


def test_params_from_the_wrong_number_of_values_is_refused():
    assert hf.Params(1.0, 2.0) == (1.0, 2.0, 0.0, 0.0)  # elastic only: no damper
    assert hf.Params(1.0, 2.0, 3.0, psi=4.0).psi == 4.0
    with pytest.raises(ValueError, match=r"2 values .* or 4 .* got 3"):
        hf.Params(1.0, 2.0, 3.0)  # ψ would silently be 0
    with pytest.raises(TypeError):
        hf.Params(1.0, 2.0, 3.0, 4.0, 5.0)
    doubled = jax.tree.map(lambda a: 2 * a, hf.Params(1.0, 2.0, 3.0, 4.0))  # still a pytree
    assert type(doubled) is hf.Params and doubled.psi == 8.0


@pytest.mark.parametrize("name", sorted(LAWS))
def test_stability_of_an_energy_law(name):
    """Δt limits of a scene with an energy law: its ω_max from its own jacfwd stiffness (equal to
    SVK's where the law's small-strain limit is SVK's Lamé pair), the Courant Δt from its
    small-strain bound, and check_dt naming its own θ."""
    from heartfem import stability

    law, th, _ = _small_strain_lame(name)
    mesh = hf.shapes.column(1)
    frames = np.tile(np.eye(3), (mesh.n_tets, 1, 1))
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"),), dtype="float64", law=law, fibres=frames).compile("symplectic")
    lam, mu = law.small_strain_lame(th)
    svk = hf.Scene(mesh, (hf.FixedNodes("bottom"),), dtype="float64").compile("symplectic")
    lame = hf.Params(lam, mu, th.phi, th.psi)
    assert stability.omega_max(model, th) == pytest.approx(stability.omega_max(svk, lame), rel=1e-8)
    assert stability.courant_dt(model, th) == pytest.approx(stability.courant_dt(svk, lame))
    assert stability.dt_limit(model, th).limit == pytest.approx(stability.dt_limit(svk, lame).limit, rel=1e-6)
    with pytest.raises(hf.StabilityError, match="κ=20"):
        stability.check_dt(model, 10.0, th)


def test_quadratic_meshes_take_pressure_fibres_and_active_stress():
    """P2: a uniform follower pressure on a closed quadratic surface has zero resultant and does
    work p·ΔV (its force is −p ∂V/∂x of the exactly integrated cavity volume); fibres and the
    active tension live on the quadrature points; the Courant Δt uses the node spacing."""
    from heartfem import stability
    from heartfem.discretize import quadrature_points

    mesh = hf.shapes.lv_ellipsoid(n_circ=12, n_long=8, n_trans=2, order=2)  # coarser ones fold when curved
    b = hf.Pressure("ENDO", times=(0.0,), values=(1.0,)).bind(mesh, np.ones(mesh.n_nodes), jnp.float64)
    x = jnp.asarray(mesh.points)
    f = np.asarray(b.force(x, None, 0.0))
    # the resultant of a pressure on the open ENDO cup is p × (its base-plane projection), along +z
    assert abs(f[:, 0].sum()) < 1e-9 and abs(f[:, 1].sum()) < 1e-9
    h = 1e-4  # V is a polynomial of low degree in h: the central difference is exact to rounding
    u = np.random.default_rng(0).standard_normal(mesh.points.shape) * 1e-2
    u[:, 2] = 0.0
    dvol = (hf.cavity_volume(mesh, points=mesh.points + h * u) - hf.cavity_volume(mesh, points=mesh.points - h * u)) / (2 * h)
    assert np.sum(f * u) == pytest.approx(dvol, rel=1e-8)  # virtual work = p dV (in-plane moves: the base cap stays flat)
    q = quadrature_points(mesh)
    model = hf.Scene(mesh, (hf.FixedNodes("BASE"), hf.effects.ActiveStress(times=(0.0,), values=(1e-3,))),
                     law="holzapfel_ogden", fibres="lv", dtype="float64").compile("symplectic")
    assert model.disc.frames[0].shape == (len(q), 3, 3) and len(q) == 4 * mesh.n_tets
    assert stability.courant_dt(model, HO[1]) < stability.courant_dt(mesh.to_linear(), hf.Params(*model.disc.law.small_strain_lame(HO[1])))


def test_review_fixes_zero_exponents_theta_types_and_keyword_params():
    law, th = HO
    zero_b = th._replace(bf=0.0, b=0.0)
    F = jnp.diag(jnp.array([1.1, 1.0, 1.0]))
    W = float(law.energy_density(F, zero_b, jnp.eye(3)))
    assert np.isfinite(W) and np.all(np.isfinite(np.asarray(law.piola(F, zero_b, jnp.eye(3)))))
    # b → 0 is the limit a x / 2 of a/(2b)(e^{bx} − 1)
    near = float(law.energy_density(F, th._replace(bf=1e-9, b=1e-9), jnp.eye(3)))
    assert W == pytest.approx(near, rel=1e-6)
    # at rest the fibres idle whatever the frame's rounding: the rest tangent is the isotropic one
    R = jnp.asarray(_frame(np.random.default_rng(7)))
    H = jnp.asarray(np.random.default_rng(8).standard_normal((3, 3)))
    d_fib = jax.jvp(lambda G: law.piola(G, th, R), (jnp.eye(3),), (H,))[1]
    d_iso = jax.jvp(lambda G: law.piola(G, th._replace(af=0.0, as_=0.0), R), (jnp.eye(3),), (H,))[1]  # a_fs: shear
    np.testing.assert_allclose(d_fib, d_iso, atol=1e-12)
    with pytest.raises(ValueError, match="give ψ too"):
        hf.Params(1.0, 2.0, phi=0.5)
    model = hf.Scene(hf.shapes.column(1), (), law="neo_hookean", dtype="float64").compile()
    with pytest.raises(TypeError, match="NeoHookeanParams"):
        model.params(hf.Params(1.0, 2.0))


def test_active_stress_reads_the_scenes_fibres_by_default(x64):
    """ActiveStress without fibres contracts along the Scene's own field (the law's), not the rule's."""
    mesh = hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=1)
    frames = np.broadcast_to(np.eye(3), (mesh.n_tets, 3, 3)).copy()  # fibres along x everywhere
    x = jnp.asarray(mesh.points * np.array([1.05, 0.98, 1.01]))

    def active_force(effect, **scene):
        model = hf.Scene(mesh, (effect,), dtype="float64", **scene).compile("symplectic")
        return np.asarray(model.external_force(x, jnp.zeros_like(x), 0.0))

    plain = hf.effects.ActiveStress(values=(1e-3,))
    own = active_force(plain, fibres=frames, law="neo_hookean")
    np.testing.assert_allclose(own, active_force(hf.effects.ActiveStress(values=(1e-3,), fibres=frames)), atol=1e-15)
    rule = active_force(plain)  # no Scene fibres: the rule-based LV field
    np.testing.assert_allclose(rule, active_force(hf.effects.ActiveStress(values=(1e-3,), fibres="lv")), atol=1e-15)
    assert np.abs(own - rule).max() > 1e-3 * np.abs(rule).max()
