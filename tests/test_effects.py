"""Effects: gravity equilibrium, follower pressure, tool contact, fixed/sliding nodes; diffrax bridge."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.effects import _pressure_face_forces
from heartfem.stepping.ode import implicit_solver, solve_ode
from heartfem.stepping.static import solve_static


def test_gravity_static_equilibrium_reaction_equals_weight(x64):
    mesh = hf.shapes.column(2)
    rho, g = 2.0, 0.5
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"), hf.Gravity((0.0, 0.0, -g))), density=rho,
                     damping=False, dtype="float64").compile()
    res = solve_static(model, hf.Params(250.0, 100.0), load_steps=2)
    f_int = np.asarray(hf.internal_force(jnp.asarray(res.x), None, model.params(hf.Params(250.0, 100.0)),
                                         model.disc, damping=False))
    bottom = mesh.node_set("bottom")
    # the clamp carries the weight: Σ internal forces on clamped nodes + their own weight = total weight
    reaction = -(f_int[bottom].sum(0) + np.asarray(model.disc.mass)[bottom].sum() * np.array([0, 0, -g]))
    np.testing.assert_allclose(reaction, [0, 0, rho * 4.0 * g], rtol=1e-8, atol=1e-10)
    assert res.x[:, 2].max() < 4.0  # sags


def test_follower_pressure_is_normal_to_the_deformed_face_and_sums_to_p_area(x64, rng):
    tri = jnp.asarray(rng.normal(size=(3, 3)))
    f = np.asarray(_pressure_face_forces(tri, jnp.asarray(2.0)))
    an = 0.5 * np.cross(tri[1] - tri[0], tri[2] - tri[0])
    np.testing.assert_allclose(f.sum(0), -2.0 * an, rtol=1e-12)
    # follower: rotating the face rotates the force
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    f_rot = np.asarray(_pressure_face_forces(jnp.asarray(np.asarray(tri) @ q.T), jnp.asarray(2.0)))
    np.testing.assert_allclose(f_rot, f @ q.T, atol=1e-12)


def test_cavity_pressure_inflates_the_lv(x64):
    mesh = hf.shapes.lv_ellipsoid(8, 5, 2)
    model = hf.Scene(mesh, (hf.FixedNodes("BASE", components=(2,)), hf.FixedNodes("APEX", components=(0, 1)),
                            hf.Pressure("ENDO", (0.0,), (1e-3,))), damping=False, dtype="float64").compile()
    res = solve_static(model, hf.Params(0.04, 1.6e-3 * 10), load_steps=2)
    v0 = hf.cavity_volume(mesh)
    v1 = hf.cavity_volume(mesh, points=res.x)
    assert v1 > 1.01 * v0
    assert np.abs(res.x[mesh.node_set("BASE"), 2] - mesh.points[mesh.node_set("BASE"), 2]).max() < 1e-12  # sliding base


def test_tool_pushes_only_where_it_touches_and_reaction_balances(x64):
    mesh = hf.shapes.column(2)
    tool = hf.SphereTool(radius=0.5, stiffness=1e3, times=(0.0,), centers=((0.5, 0.5, 4.3),), nodes="top")
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"), tool), damping=False, dtype="float64").compile()
    f = np.asarray(model.external_force(model.X, model.X * 0, 0.0))
    X = mesh.points
    d = np.linalg.norm(X - np.array([0.5, 0.5, 4.3]), axis=1)
    touched = d < 0.5
    assert touched.any() and np.all(f[~touched] == 0)
    assert np.all(f[touched, 2] < 0)  # pushes down, along (x − c)/|x − c|
    np.testing.assert_allclose(np.linalg.norm(f[touched], axis=1), 1e3 * (0.5 - d[touched]), rtol=1e-12)
    res = solve_static(model, hf.Params(250.0, 100.0), load_steps=2)
    assert res.x[mesh.node_set("top"), 2].min() < 4.0 - 1e-3


def test_waveform_is_numpys_interp_with_jumps_and_clamped_ends(x64, rng):
    """The per-step waveform (knots counted, no searchsorted loop) equals np.interp: inside, at the
    knots, at a repeated time (a jump: the later value from it on), before and after the ends."""
    from heartfem.effects import waveform

    t = np.array([-1.0, 0.0, 0.3, 1.0, 1.0 + 1e-9, 2.0, 3.0, 3.5, 5.0, 7.0])
    for ts, vs in (([0.0, 1.0, 1.0, 3.0], rng.normal(size=(4, 3))), ([0.0, 2.0, 5.0], rng.normal(size=3)),
                   ([1.0, 1.0], rng.normal(size=(2, 2))), ([2.0], rng.normal(size=(1, 3)))):
        w = waveform(ts, vs, jnp.float64)
        V = np.asarray(vs).reshape(len(ts), -1)
        got = np.stack([np.asarray(w(jnp.float64(q))).reshape(-1) for q in t])
        ref = np.stack([[np.interp(q, ts, V[:, d]) for d in range(V.shape[1])] for q in t])
        np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-15)


def test_tool_acts_only_on_its_node_set(x64):
    """A sphere reaching past the "top" set pushes the top nodes only (the force is masked by the set)."""
    mesh = hf.shapes.column(2)
    tool = hf.SphereTool(radius=1.0, stiffness=1e3, times=(0.0,), centers=((0.5, 0.5, 4.2),), nodes="top")
    model = hf.Scene(mesh, (tool,), damping=False, dtype="float64").compile()
    f = np.asarray(model.external_force(model.X, model.X * 0, 0.0))
    top = np.zeros(mesh.n_nodes, bool)
    top[mesh.node_set("top")] = True
    inside = np.linalg.norm(mesh.points - np.array([0.5, 0.5, 4.2]), axis=1) < 1.0
    assert (inside & ~top).any() and (inside & top).any()
    assert np.all(f[~top] == 0) and np.all(np.linalg.norm(f[inside & top], axis=1) > 0)


def test_bad_effect_input_is_refused_with_the_name(x64):
    mesh = hf.shapes.column(1)
    with pytest.raises(hf.MeshError, match="no node set 'TOP'"):
        hf.Scene(mesh, (hf.FixedNodes("TOP"),)).compile()
    with pytest.raises(ValueError, match="2 times but 3 values"):
        hf.Scene(mesh, (hf.NodalLoad("top", (0, 0, 1.0), (0.0, 1.0), (0.0, 1.0, 2.0)),)).compile()


def test_diffrax_reference_converges_with_symplectic_first_order(x64):
    """Tsit5 (tight tolerance) is the reference; symplectic Euler error halves when Δt halves."""
    mesh = hf.shapes.column(1)
    scene = hf.Scene(mesh, (hf.FixedNodes("bottom"), hf.NodalLoad("top", (0.0, 0.0, -5.0), (0.0, 0.2), (0.0, 1.0))),
                     damping=True, dtype="float64")
    model = scene.compile("symplectic")
    th = hf.Params(250.0, 100.0, 0.0, 0.1)
    T = 0.2
    # one reference at the saved times (every Δt below saves at t = 0, T/4, T/2, 3T/4, T)
    ts = T * jnp.arange(5) / 4
    ref = solve_ode(model, model.initial_state(), th, T, ts=ts, rtol=1e-10, atol=1e-12)
    assert int(ref.first_bad) == -1
    errs = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        n = int(round(T / dt))
        tr = hf.simulate(model, model.initial_state(), th, dt, n, n // 4)
        np.testing.assert_allclose(np.asarray(tr.t), np.asarray(ts), rtol=1e-12)
        errs.append(float(jnp.abs(tr.x - ref.x).max()))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert abs(rates[-1] - 1.0) < 0.15 and np.all(np.abs(rates - 1.0) < 0.4), rates
    # an implicit diffrax solver with GMRES runs the same scene and agrees with the reference at
    # t = 0 and T/4 (the reference's first two saved states; its tolerances are 1e-4 of the imp's)
    imp = solve_ode(model, model.initial_state(), th, float(ts[1]), ts=ts[:2],
                    solver=implicit_solver("kvaerno3", rtol=1e-7, atol=1e-10), rtol=1e-6, atol=1e-9)
    assert int(imp.first_bad) == -1
    ref_x = ref.x[:2]
    assert float(jnp.abs(imp.x - ref_x).max()) < 1e-4 * float(jnp.abs(ref_x[-1] - ref_x[0]).max()) + 1e-7


def test_interactive_tool_is_the_sphere_tool_with_a_traced_centre(x64):
    """InteractiveTool's force and step equal SphereTool's at the same centre; a new centre (and
    stiffness) given at run time reuses the compiled step (one trace), and no input outlives its block."""
    from heartfem.effects import ToolBound

    mesh = hf.shapes.column(2)
    R, k, start = 0.5, 1e3, (0.5, 0.5, 5.0)
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"), hf.InteractiveTool(R, k, start, nodes="top")),
                     dtype="float64").compile()
    tool = next(b for b in model.bound if isinstance(b, ToolBound))
    p = model.params(hf.Params(250.0, 100.0, 1.0, 1.0))
    traces = []

    @jax.jit
    def run(x, v, c, kk):
        traces.append(1)
        with tool.driven(c, stiffness=kk):
            st = model(hf.State(x, v), p, 1e-3, 0.0)
            return model.external_force(x, v, 0.0), st.x, st.v

    x0 = model.X + 0.01 * jnp.sin(model.X)
    v0 = jnp.zeros_like(x0)
    for i, c in enumerate(((0.5, 0.5, 4.3), (0.2, 0.7, 4.2), (0.9, 0.1, 4.4))):
        ref = hf.Scene(mesh, (hf.FixedNodes("bottom"), hf.SphereTool(R, k, (0.0,), (c,), nodes="top")),
                       dtype="float64").compile()
        f, x1, v1 = run(x0, v0, jnp.asarray(c), jnp.asarray(k))
        f_ref = ref.external_force(x0, v0, 0.0)
        assert np.abs(np.asarray(f_ref)).max() > 1.0  # in contact
        np.testing.assert_allclose(f, f_ref, rtol=1e-13, atol=1e-12)
        if i == 0:  # the whole step too (symplectic Euler: the force enters v, then x)
            st = jax.jit(lambda x, v: ref(hf.State(x, v), p, 1e-3, 0.0))(x0, v0)
            np.testing.assert_allclose(x1, st.x, rtol=1e-13, atol=1e-14)
            np.testing.assert_allclose(v1, st.v, rtol=1e-12, atol=1e-12)
    f2, _, _ = run(x0, v0, jnp.asarray(c), jnp.asarray(2 * k))  # the stiffness is traced too
    np.testing.assert_allclose(f2, 2 * np.asarray(f), rtol=1e-13, atol=1e-12)
    assert len(traces) == 1
    # outside a block: the effect's own centre (here off the column: no force), no tracer left behind
    assert tool.inputs()[0] is tool.defaults[0]
    assert float(jnp.abs(model.external_force(x0, v0, 0.0)).max()) == 0.0
    with pytest.raises(ValueError, match="InteractiveTool: radius and stiffness"):
        hf.Scene(mesh, (hf.InteractiveTool(0.0, k),)).compile()
