"""EFG: MLS shape functions, the coupled FE–EFG patch, and a patch that moves without recompiling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import stability
from heartfem import efg
from heartfem.efg import Refinement, build_patch


@pytest.fixture
def cloud(rng):
    h = 0.2
    g = np.stack(np.meshgrid(*[np.arange(6) * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g + 0.02 * rng.normal(size=g.shape)
    pts = rng.uniform(0.2, 0.8, size=(40, 3))
    return h, g, pts, np.full(len(g), 2.5 * h)


@pytest.mark.parametrize("kind", ["cubic", "quartic"])
def test_mls_partition_of_unity_and_linear_reproduction(x64, cloud, rng, kind):
    h, g, pts, d = cloud
    nbr = efg.neighbours(pts, g, d, 100)
    phi, dphi, mineig = efg.mls_shapes(jnp.asarray(pts), jnp.asarray(g), jnp.asarray(d), jnp.asarray(nbr),
                                      scale=h, kind=kind)
    phi, dphi = np.asarray(phi), np.asarray(dphi)
    assert np.all(np.asarray(mineig) > 0)
    assert np.abs(phi.sum(1) - 1).max() < 1e-10 and np.abs(dphi.sum(1)).max() < 1e-10
    A, c = rng.normal(size=(3, 3)), rng.normal(size=3)
    u = (g @ A.T + c)[np.maximum(nbr, 0)] * (nbr >= 0)[..., None]
    assert np.abs(np.einsum("mk,mkc->mc", phi, u) - (pts @ A.T + c)).max() < 1e-10
    assert np.abs(np.einsum("mkj,mkc->mcj", dphi, u) - A).max() < 1e-10


def test_mls_gradients_agree_with_jacfwd(x64, cloud):
    h, g, pts, d = cloud
    nbr = efg.neighbours(pts, g, d, 100)
    for m in (0, 7, 21):
        sel = nbr[m]
        xi, di, valid = jnp.asarray(g[np.maximum(sel, 0)]), jnp.asarray(d[np.maximum(sel, 0)]), jnp.asarray(sel >= 0)
        x0 = jnp.asarray(pts[m])
        phi, dphi, _ = efg.mls_shape(x0, xi, di, valid, scale=h)
        J = jax.jacfwd(lambda y: efg.mls_shape(y, xi, di, valid, scale=h, center=x0)[0])(x0)
        np.testing.assert_allclose(np.asarray(J), np.asarray(dphi), atol=1e-12)


def test_too_few_particles_is_an_error_naming_the_point(x64):
    parts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(efg.EFGError, match=r"support of point 0 at \[0.2, 0.2, 0.2\] holds 3 particles"):
        efg.neighbours(np.array([[0.2, 0.2, 0.2]]), parts, np.full(3, 5.0), 10)


def test_supports_widen_until_the_moment_matrix_is_conditioned(x64, rng):
    """A point whose supports hold only a plane of particles (singular moment matrix) gets the
    next-nearest off-plane particles' supports stretched to it; points already well covered keep
    their supports."""
    h = 0.2
    plane = np.stack(np.meshgrid(np.arange(5) * h, np.arange(5) * h, indexing="ij"), -1).reshape(-1, 2)
    layer = np.concatenate([plane, np.zeros((len(plane), 1))], axis=1)
    parts = np.concatenate([layer, layer + [0, 0, 2 * h]])  # two layers, 2h apart
    radii = np.full(len(parts), 1.3 * h)
    pts = np.array([[0.4, 0.4, 0.02], [0.4, 0.4, 0.2]])  # on the bottom layer; midway between
    before = efg._moment_conditioning(pts, parts, radii, h, "cubic")
    assert before[0] < 1e-8 and before[1] < 1e-8  # a coplanar support / no support
    wider = efg._condition_supports(pts, parts, radii, h, "cubic", k=4)
    after = efg._moment_conditioning(pts, parts, wider, h, "cubic")
    assert np.all(after >= 1e-4) and np.all(wider >= radii)
    far = np.linalg.norm(parts - [0.0, 0.0, 0.0], axis=1) > 0.9  # the corners' supports were not needed
    assert np.all(wider[far] == radii[far])


def test_native_group_stores_exactly_the_live_slots_point_by_point(x64):
    """The native (ragged) layout holds, for each point, exactly the slots of the padded JAX
    layout with a non-zero gradient — same nodes, same gradients — and nothing past the end."""
    _, p = _cube_patch()
    d = p.disc
    ng = d.native_groups[0]
    grad_jax, sup_jax, w = np.asarray(d.grads[1]), np.asarray(d.supports[1]), np.asarray(d.weights[1])
    off, sup, g = np.asarray(ng.offsets), np.asarray(ng.slot_support), np.asarray(ng.slot_grad)
    live = (w[:, None] != 0) & np.any(grad_jax != 0, axis=-1)
    np.testing.assert_array_equal(np.diff(off), live.sum(1))
    assert sup.shape == (grad_jax.shape[0] * grad_jax.shape[1],) and off[-1] < sup.size
    assert np.all(g[off[-1]:] == 0) and live.sum(1).max() < grad_jax.shape[1]  # the padding is gone
    for q in np.flatnonzero(w > 0)[::7]:
        a = sorted(zip(sup[off[q]:off[q + 1]], map(tuple, g[off[q]:off[q + 1]])))
        b = sorted(zip(sup_jax[q][live[q]], map(tuple, grad_jax[q][live[q]])))
        assert a == b


def _cube_patch(subdivisions=1, **kw):
    mesh = hf.shapes.column(4, size=(2.0, 2.0, 2.0))
    ref = Refinement(radius=0.45, spacing=0.2, lumping="hrz", subdivisions=subdivisions, **kw)
    return mesh, build_patch(mesh, ref, (1.0, 1.0, 1.0), dtype=jnp.float64)


def test_coupled_patch_test(x64, rng):
    """x = A X + c on every FE node and particle: constant F = A at every active quadrature
    point (HFM keeps linear consistency exactly); zero force on interior FE nodes; interior
    particles' forces vanish as the background quadrature is refined."""
    A, c = np.eye(3) + 0.05 * rng.normal(size=(3, 3)), rng.normal(size=3)
    th = hf.Params(2.0, 1.0, 0.0, 0.0)
    interior_particle_force = []
    for s in (0, 1, 2):
        mesh, p = _cube_patch(s)
        d, N = p.disc, mesh.n_nodes
        X = np.asarray(d.rest)
        x = X @ A.T + c
        for sup, grad, w in zip(d.supports, d.grads, d.weights):
            F = np.einsum("qki,qkj->qij", x[np.asarray(sup)], np.asarray(grad))[np.asarray(w) > 0]
            assert np.abs(F - A).max() < 1e-10
        f = np.asarray(hf.internal_force(jnp.asarray(x), None, th, d, damping=False))
        boundary = np.unique(mesh.boundary_faces())
        interior = np.setdiff1d(np.arange(N), boundary)
        assert np.abs(f[interior]).max() < 1e-12 * np.abs(f).max() + 1e-14
        np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-12)
        Xp = X[N:N + p.n_particles]
        inside = np.minimum(Xp, 2.0 - Xp).min(axis=1) > 0.5  # supports away from the boundary
        assert inside.sum() > 5
        interior_particle_force.append(np.abs(f[N:N + p.n_particles][inside]).max() / np.abs(f).max())
    r = interior_particle_force
    assert r[1] < 1e-2 and r[2] < 1e-4 and r[2] < r[1] < r[0], r


def _coupled_model(damping=False, effects=(), integrator="symplectic", **kw):
    mesh = hf.shapes.column(2)
    centre = kw.pop("centre", (0.5, 0.5, 4.0))
    ref = Refinement(radius=0.6, spacing=0.25, lumping="hrz", particle_capacity=60, cell_capacity=80,
                     support_capacity=56, surface_capacity=100, **kw)
    scene = hf.Scene(mesh, effects, damping=damping, dtype="float64", refinement=ref, refinement_centre=centre)
    return mesh, scene.compile(integrator)


def test_coupled_scene_at_rest_stays_at_rest_and_conserves_momentum(x64, rng):
    mesh, model = _coupled_model(damping=True)
    th = hf.Params(250.0, 100.0, 0.1, 0.2)
    dt = 0.5 * stability.courant_dt(model, th)
    rest = hf.simulate(model, model.initial_state(), th, dt, 200, 50)
    assert np.abs(np.asarray(rest.x) - np.asarray(model.X)[None]).max() < 1e-12
    act = np.asarray(model.disc.active)
    v0 = rng.normal(size=model.X.shape) * act
    tr = hf.simulate(model, model.initial_state(v=v0), th, dt, 200, 50)
    m = np.asarray(model.disc.mass)[:, None]
    mom = (m[None] * np.asarray(tr.v)).sum(axis=1)
    assert int(tr.first_bad) == -1
    np.testing.assert_allclose(mom, np.broadcast_to(mom[0], mom.shape), atol=1e-10 * np.abs(m * v0).sum())


def test_coupled_scene_energy_bounded_below_stability_limit(x64):
    mesh, model = _coupled_model(effects=(hf.FixedNodes("bottom"),), gauss=1)
    th = hf.Params(250.0, 100.0, 0.0, 0.0)
    dt = 0.7 * min(stability.stable_dt(model, th), stability.courant_dt(model, th))
    X = np.asarray(model.X)
    x0 = X + 0.01 * (X[:, 2:3] / 4.0) ** 2 * np.array([1.0, 0.5, 2.0]) * np.asarray(model.disc.active)
    x0[: mesh.n_nodes][mesh.node_set("bottom")] = X[mesh.node_set("bottom")]
    tr = hf.simulate(model, model.initial_state(x=x0), th, dt, 1200, 30)
    e = np.asarray(jax.vmap(lambda x, v: model.energy(hf.State(x, v), model.params(th))["total"])(tr.x, tr.v))
    assert int(tr.first_bad) == -1
    fifth = len(e) // 5
    assert e[-fifth:].max() < 1.1 * e[:fifth].max() and e.max() < 3 * e[0]


def test_coupled_scene_has_no_spurious_low_modes(x64):
    """The patch (one Gauss point a cell: the under-integrated case) adds no soft, zero-energy
    modes: none of the coupled column's 6 lowest modes is below 0.9× the twice finer FE column's
    (0.94× at the closest), and its two bending modes stay the coarse column's (the particles
    refine the top, not the bending; 1.5 % stiffer)."""
    _, model = _coupled_model(effects=(hf.FixedNodes("bottom"),), gauss=1)
    th = hf.Params(250.0, 100.0, 0.0, 0.0)

    def fe_omega(n):
        return stability.modes(hf.Scene(hf.shapes.column(n), (hf.FixedNodes("bottom"),), damping=False,
                                        dtype="float64").compile(), th, k=6).omega

    w, coarse, fine = stability.modes(model, th, k=6).omega, fe_omega(2), fe_omega(4)
    assert np.all(w > 0.9 * fine), (w, fine)
    np.testing.assert_allclose(w[:2], coarse[:2], rtol=0.03)


def test_moving_the_patch_reuses_the_compiled_step_and_round_trips_fields(x64, rng):
    tool = hf.SphereTool(radius=0.3, stiffness=50.0, times=(0.0, 1.0), centers=((0.5, 0.5, 4.3), (0.5, 0.5, 3.9)))
    mesh, model = _coupled_model(damping=True, effects=(hf.FixedNodes("bottom"), tool))
    th = hf.Params(250.0, 100.0, 0.0, 0.5)
    s0 = model.initial_state()
    tr = hf.simulate(model, s0, th, 2e-3, 100, 50, disc=model.patch.disc)
    n = hf.simulate._cache_size()
    moved = model.place_patch((0.5, 0.5, 3.0))
    assert moved.n_particles != model.patch.n_particles  # a different placement, same shapes
    state = efg.activate(efg.release(tr.final, model.patch), moved)
    tr2 = hf.simulate(model, state, th, 2e-3, 100, 50, disc=moved.disc)
    assert hf.simulate._cache_size() == n and int(tr2.first_bad) == -1
    # FE → particles → FE round trip of a linear field is exact (P1 and MLS reproduce it)
    A, c = np.eye(3) + 0.05 * rng.normal(size=(3, 3)), rng.normal(size=3)
    lin = np.asarray(moved.disc.rest) @ A.T + c
    fe = hf.State(jnp.asarray(lin * 0 + np.asarray(moved.disc.rest)).at[: mesh.n_nodes].set(lin[: mesh.n_nodes]),
                  jnp.zeros_like(jnp.asarray(lin)))
    on = efg.activate(fe, moved)
    k = moved.n_particles
    np.testing.assert_allclose(np.asarray(on.x[mesh.n_nodes:mesh.n_nodes + k]), lin[mesh.n_nodes:mesh.n_nodes + k],
                               atol=1e-12)
    scrambled = hf.State(on.x.at[np.asarray(moved.removed)[np.asarray(moved.removed) >= 0]].set(0.0), on.v)
    back = efg.release(scrambled, moved)
    np.testing.assert_allclose(np.asarray(back.x[: mesh.n_nodes]), lin[: mesh.n_nodes], atol=1e-12)


@pytest.mark.slow
def test_coupled_jacobian_semi_implicit_and_param_gradients(x64, compile_o0):
    from heartfem.jacobian import disc_force_jacobian

    mesh, model = _coupled_model(damping=True, effects=(hf.FixedNodes("bottom"),), integrator="semi_implicit",
                                 gauss=1)
    th = hf.Params(250.0, 100.0, 0.3, 0.5)
    X = model.X
    x = X + 0.01 * jnp.sin(3 * X[:, ::-1]) * model.disc.active
    J = disc_force_jacobian(model.disc, x, th)
    f = lambda y: hf.internal_force(y, None, model.params(th), model.disc, damping=False).reshape(-1)  # noqa: E731
    rng = np.random.default_rng(0)
    active_dofs = np.flatnonzero(np.repeat(np.asarray(model.disc.active)[:, 0] > 0, 3))
    # the JVP, the gradient and the loss are compiled once each with LLVM at optimisation level 0:
    # the test is compile-bound (the loss compiles in 17 s at the default level, 6 s at level 0,
    # and computes the same function)
    e = jnp.zeros_like(x)
    jvp = compile_o0(lambda e: jax.jvp(f, (x,), (e,))[1], e)
    for col in rng.choice(active_dofs, size=6, replace=False):  # columns of the dense jacfwd, by JVP
        e = jnp.zeros(x.size, x.dtype).at[col].set(1.0).reshape(x.shape)
        jcol = jvp(e)
        np.testing.assert_allclose(J[:, col].toarray()[:, 0], np.asarray(jcol), atol=1e-10)
    s0 = model.initial_state(x=x)

    def loss_of(p):
        tr = hf.simulate(model, s0, p, 2e-3, 6, 3)  # (6 steps, not 20: a trajectory's gradient all the same)
        return jnp.sum((tr.x - X[None]) ** 2)

    g = compile_o0(jax.grad(loss_of), th)(th)
    loss = compile_o0(loss_of, th)
    for name in ("lam", "psi"):
        p0 = float(getattr(th, name))
        hstep = 1e-5 * p0
        fd = (float(loss(th._replace(**{name: p0 + hstep}))) - float(loss(th._replace(**{name: p0 - hstep})))) / (2 * hstep)
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-5)


def test_scene_without_refinement_has_no_efg_group():
    model = hf.Scene(hf.shapes.column(1), (hf.FixedNodes("bottom"),)).compile()
    assert model.patch is None and len(model.disc.supports) == 1 and model.disc.active is None


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-12), ("float32", 2e-5)])
@pytest.mark.parametrize("damping", [True, False])
def test_native_k_slot_kernel_equals_jax_primal_and_jvp(x64, rng, damping, dtype, tol):
    """The EFG group (4 FE + padded MLS slots) on the native group kernel equals the pure-JAX
    formula to 1e-12 in float64 (2e-5 in float32: the vectorised gathers of both precisions),
    value and JVP (the JVP goes through the JAX reference by construction)."""
    from heartfem import forces

    if not forces.use_native():
        pytest.skip("native kernel unavailable (no C++ compiler)")
    mesh, p = _cube_patch()
    d = p.disc.astype(jnp.dtype(dtype))
    assert len(d.native_groups) == 1 and d.native_groups[0].support.shape[1] > 8
    assert d.native_groups[0].slot_grad.dtype == jnp.dtype(dtype)
    X = np.asarray(d.rest)
    x = jnp.asarray(X + 0.05 * rng.normal(size=X.shape), dtype)
    v = jnp.asarray(rng.normal(size=X.shape), dtype)
    dx, dv = jnp.asarray(rng.normal(size=X.shape), dtype), jnp.asarray(rng.normal(size=X.shape), dtype)
    th = hf.Params(2.0, 1.0, 0.3, 0.2)
    out = {}
    was = forces._NATIVE_MIN_PARALLEL
    for key, native, min_parallel in (("serial", True, was), ("threads", True, 1), ("jax", False, was)):
        forces.use_native(native)  # not jitted: use_native and the threshold are read at trace time
        forces._NATIVE_MIN_PARALLEL = min_parallel  # 1: the threaded path with private nodal sums
        try:
            f = lambda x, v: hf.internal_force(x, v, th, d, damping=damping)  # noqa: E731
            out[key] = jax.jvp(f, (x, v), (dx, dv))
        finally:
            forces.use_native(True)
            forces._NATIVE_MIN_PARALLEL = was
    for key in ("serial", "threads"):
        for a, b in zip(out[key], out["jax"]):
            a, b = np.asarray(a), np.asarray(b)
            assert np.abs(b).max() > 0
            assert np.abs(a - b).max() <= tol * np.abs(b).max()
    # the particles' rows really come from the group kernel: non-zero, and the padded slots add nothing
    assert np.abs(np.asarray(out["serial"][0])[mesh.n_nodes:mesh.n_nodes + p.n_particles]).max() > 0


def test_surface_point_contact_under_rigid_translation_equals_the_uniform_fe_surface(x64, rng):
    """The tool acts on the patch's surface points (x_s = Σ N x, force spread back by N): under a
    rigid translation of body and tool, the patched coarse column feels exactly the contact force
    of the uniform mesh of the patch spacing (whose surface nodes are those points), and the
    force on the nodes sums to the force on the points."""
    t = rng.normal(size=(1, 3)) * 0.3
    c = np.array([0.5, 0.5, 4.15]) + t[0]
    tool = hf.SphereTool(radius=0.3, stiffness=1e3, times=(0.0,), centers=(tuple(c),))
    ref = Refinement(radius=0.6, spacing=0.25, lumping="shepard", gauss=1)
    coarse = hf.Scene(hf.shapes.column(2), (tool,), dtype="float64", refinement=ref,
                      refinement_centre=(0.5, 0.5, 4.2)).compile()
    fine = hf.Scene(hf.shapes.column(4), (tool,), dtype="float64").compile()
    x = coarse.X + t
    f = np.asarray(coarse.external_force(x, x * 0, 0.0))
    xf = fine.X + t
    f_fine = np.asarray(fine.external_force(xf, xf * 0, 0.0))
    touched = int((np.linalg.norm(np.asarray(xf) - c, axis=1) < 0.3).sum())
    assert touched >= 5  # several fine nodes in contact: the coarse FE alone would see one node
    np.testing.assert_allclose(f.sum(0), f_fine.sum(0), rtol=1e-10, atol=1e-10)
    surf = coarse.disc.surface
    xs = np.asarray(surf.positions(x))[np.asarray(surf.valid)[:, 0] > 0]
    Xs = np.asarray(surf.positions(coarse.X))[np.asarray(surf.valid)[:, 0] > 0]
    np.testing.assert_allclose(xs, Xs + t, atol=1e-12)  # linear fields are reproduced at the points
    # the nodes under the patch are frozen and take no load; particles carry it
    N = coarse.n_fe
    assert np.abs(f[:N][np.asarray(coarse.disc.active)[:N, 0] == 0]).max() == 0
    assert np.abs(f[N:]).max() > 0


def test_moved_patch_brings_its_own_contact_surface(x64):
    """After a move the contact acts on the moved patch's surface points (they live in the traced
    discretization), not on the first placement's: a patch placed away from the tool and moved
    under it feels the same contact as one placed there from the start, and vice versa."""
    tool = hf.SphereTool(radius=0.3, stiffness=1e3, times=(0.0,), centers=((0.5, 0.5, 4.15),))
    effects = (hf.FixedNodes("bottom"), tool)
    mesh, far = _coupled_model(effects=effects, centre=(0.5, 0.5, 2.0))
    _, near = _coupled_model(effects=effects)
    moved = far.place_patch((0.5, 0.5, 4.0))
    x = near.X
    f_near = np.asarray(near.external_force(x, x * 0, 0.0))
    f_moved = np.asarray(far.with_disc(moved.disc).external_force(x, x * 0, 0.0))
    assert np.abs(f_near[mesh.n_nodes:]).max() > 0  # particles carry contact load
    np.testing.assert_allclose(f_moved, f_near, atol=1e-12)
    back = np.asarray(near.with_disc(far.patch.disc).external_force(far.X, far.X * 0, 0.0))
    plain = hf.Scene(mesh, effects, dtype="float64").compile()
    np.testing.assert_allclose(back[: mesh.n_nodes], np.asarray(plain.external_force(plain.X, plain.X * 0, 0.0)),
                               atol=1e-12)
    np.testing.assert_allclose(back[mesh.n_nodes:], 0.0, atol=1e-12)
    # inside simulate the disc argument decides too: one step on the moved patch equals its view
    s0 = hf.State(x, x * 0)
    th = far.params(hf.Params(250.0, 100.0, 0.0, 0.0))
    a = np.asarray(hf.simulate(far, s0, th, 1e-4, 1, 1, disc=moved.disc, monitor=False).x[-1])
    b = np.asarray(near(s0, th, 1e-4, 0.0).x)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_shepard_masses_are_positive_and_exact_in_total(x64):
    """'shepard' lumping: every active node positive, the total the body's mass, and no
    near-zero particle masses (smallest ≥ 1/10 of ρh³·share, unlike HRZ)."""
    mesh = hf.shapes.column(2)
    out = {}
    for lump in ("hrz", "shepard"):
        ref = Refinement(radius=0.6, spacing=1 / 6, lumping=lump, gauss=1)
        p = build_patch(mesh, ref, (0.5, 0.5, 4.2), density=2.0, dtype=jnp.float64)
        m, act = np.asarray(p.disc.mass), np.asarray(p.disc.active)[:, 0] > 0
        assert np.all(m[act] > 0)
        np.testing.assert_allclose(m[act].sum(), 2.0 * 4.0, rtol=1e-10)
        out[lump] = m[mesh.n_nodes:mesh.n_nodes + p.n_particles].min()
    assert out["shepard"] > 3 * out["hrz"], out


def test_sparse_rows_native_equal_jax_and_are_transposes(x64, rng):
    """The contact points' sparse rows: the native interpolate/spread equal the JAX formula, spread
    is the transpose of interpolate (⟨B x, y⟩ = ⟨x, Bᵀ y⟩), and reverse mode goes through."""
    from heartfem import forces, rows

    N, S, K = 30, 12, 7
    idx = jnp.asarray(rng.integers(0, N, size=(S, K)), jnp.int32)
    val = jnp.asarray(rng.normal(size=(S, K)) * (rng.uniform(size=(S, K)) < 0.7))
    x, y = jnp.asarray(rng.normal(size=(N, 3))), jnp.asarray(rng.normal(size=(S, 3)))
    Bx = rows.sparse_rows("interpolate", x, idx, val)
    Bty = rows.sparse_rows("spread", y, idx, val, N)
    ref = rows._rows_reference
    np.testing.assert_allclose(np.asarray(Bx), np.asarray(ref("interpolate", x, idx, val, None)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(Bty), np.asarray(ref("spread", y, idx, val, N)), rtol=0, atol=1e-13)
    assert abs(float(jnp.sum(Bx * y) - jnp.sum(x * Bty))) < 1e-12
    g = jax.grad(lambda x: jnp.sum(rows.sparse_rows("interpolate", x, idx, val) ** 2))(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(2 * ref("spread", Bx, idx, val, N)), atol=1e-12)
    # rows with their entries first and a length: the native loop stops there, same values
    order = np.argsort(np.asarray(val) == 0, axis=1, kind="stable")
    idx2, val2 = np.take_along_axis(np.asarray(idx), order, 1), np.take_along_axis(np.asarray(val), order, 1)
    length = jnp.asarray((val2 != 0).sum(1), jnp.int32)
    idx2, val2 = jnp.asarray(idx2), jnp.asarray(val2)
    np.testing.assert_allclose(np.asarray(rows.sparse_rows("interpolate", x, idx2, val2, length=length)),
                               np.asarray(Bx), atol=1e-13)
    np.testing.assert_allclose(np.asarray(rows.sparse_rows("spread", y, idx2, val2, N, length=length)),
                               np.asarray(Bty), atol=1e-13)


def test_static_indentation_of_a_patch_has_the_jvp_tangent_and_damped_newton_takes_one_tool_step(x64):
    """Static equilibrium of a patched column under a tool (contact on the patch's surface points):
    the tangent — added densely in XLA, and summed sparse from point blocks (the two ways
    equilibrium_equations builds it) — equals the JVP of the residual (internal + surface-point
    contact) on the free dofs — frozen FE nodes and unused particle slots excluded — and the damped
    Newton of solve_static reaches the pushed-in state in one tool step of a stiff penalty (the
    full-step Newton takes 27 iterations there: its steps drive the surface deep into the tool)."""
    from heartfem.stepping.static import equilibrium_equations, solve_static

    tool = hf.SphereTool(radius=0.3, stiffness=500.0, times=(0.0, 1.0), centers=((0.5, 0.5, 4.3), (0.5, 0.5, 3.95)))
    mesh, model = _coupled_model(effects=(hf.FixedNodes("bottom"), tool), gauss=1)
    th = hf.Params(250.0, 100.0, 0.0, 0.0)
    residual, tangent, free = equilibrium_equations(model, th)  # dense, C = ∂P/∂F contracted
    tangent_blocks = equilibrium_equations(model, th, dense_limit=0)[1]  # summed from point blocks
    held = model.held().reshape(-1)
    assert not held[free].any() and held[3 * np.flatnonzero(np.asarray(model.disc.active)[:, 0] == 0)].all()
    X = model.X
    x = X + 0.01 * jnp.sin(3 * X[:, ::-1]) * model.disc.active
    t = jnp.asarray(1.0)
    J = tangent(x, 1.0, t)
    J_blocks = tangent_blocks(x, 1.0, t)
    assert isinstance(J, np.ndarray)
    np.testing.assert_allclose(J, J_blocks.toarray(), atol=1e-9 * np.abs(J).max())
    touched = np.asarray(model.disc.surface.positions(x))
    assert (np.linalg.norm(touched - np.array([0.5, 0.5, 3.95]), axis=1) < 0.3).sum() >= 3  # contact is on
    f = lambda y: residual(y, 1.0, t).reshape(-1)[free]  # noqa: E731
    rng = np.random.default_rng(1)
    for k in rng.choice(len(free), size=8, replace=False):
        e = jnp.zeros(x.size, x.dtype).at[free[k]].set(1.0).reshape(x.shape)
        _, jcol = jax.jvp(f, (x,), (e,))
        np.testing.assert_allclose(J[:, k], np.asarray(jcol), atol=1e-9 * np.abs(jcol).max())
    res = solve_static(model, th, t=1.0, load_steps=1, ramp="time", tol=1e-11)
    assert max(res.iterations) <= 10
    top = np.asarray(model.disc.surface.positions(jnp.asarray(res.x)))[:, 2]
    assert top.min() < 4.0 - 1e-3  # the surface is pushed in under the tool
