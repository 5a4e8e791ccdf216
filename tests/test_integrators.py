"""Integrators and the simulate driver: energy behaviour, vmap, no recompilation, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import stability

TH = hf.Params(250.0, 100.0, 0.0, 0.1)  # the paper's column (Table 1)


def _column_model(integrator, damping, dtype="float64", n=1):
    mesh = hf.shapes.column(n)
    scene = hf.Scene(mesh, (hf.FixedNodes("bottom"),), damping=damping, dtype=dtype)
    return mesh, scene.compile(integrator)


def _perturbed(model, mesh, amp=0.02):
    """Initial state: a bent-and-stretched column at rest."""
    X = mesh.points
    z = X[:, 2:3] / X[:, 2].max()
    x = X + amp * z**2 * np.array([1.0, 0.5, 2.0])
    return model.initial_state(x=x)


def _energies(model, traj, th):
    e = jax.vmap(lambda x, v: model.energy(hf.State(x, v), model.params(th))["total"])(traj.x, traj.v)
    return np.asarray(e)


@pytest.mark.parametrize("fraction", [0.2, 0.7])
def test_symplectic_undamped_energy_bounded_for_1e4_steps(x64, fraction):
    """Below the stability limit (here 2/ω_max < eq 10's Courant Δt) energy oscillates, no drift."""
    mesh, model = _column_model("symplectic", damping=False)
    dt = fraction * stability.stable_dt(model, TH)
    assert dt < stability.courant_dt(model, TH)
    traj = hf.simulate(model, _perturbed(model, mesh), TH, dt, 10_000, 50)
    e = _energies(model, traj, TH)
    assert int(traj.first_bad) == -1
    fifth = len(e) // 5
    assert e[-fifth:].max() < 1.1 * e[:fifth].max()  # no secular growth
    assert e.max() < (1.0 + 2.0 * fraction) * e[0]  # fluctuation O(Δt ω)


def test_damped_energy_decreases_monotonically(x64):
    mesh, model = _column_model("symplectic", damping=True)
    th = TH._replace(psi=2.0, phi=1.0)
    dt = 0.25 * stability.courant_dt(model, th)
    traj = hf.simulate(model, _perturbed(model, mesh), th, dt, 4000, 40)
    e = _energies(model, traj, th)
    assert np.all(np.diff(e) < 0), np.diff(e).max()
    assert e[-1] < 0.5 * e[0]


def test_forward_euler_undamped_energy_grows(x64):
    mesh, model = _column_model("forward_euler", damping=False)
    dt = 0.05 * stability.stable_dt(model, TH)
    traj = hf.simulate(model, _perturbed(model, mesh), TH, dt, 500, 50)
    e = _energies(model, traj, TH)
    assert int(traj.first_bad) == -1
    assert e[-1] > 1.5 * e[0]
    assert np.all(np.diff(e) > 0)


def test_semi_implicit_filter_is_stable_beyond_symplectic_limit(x64):
    """Eq 11's filter damps the stiffest modes: stable where symplectic Euler blows up."""
    mesh, sym = _column_model("symplectic", damping=False)
    _, semi = _column_model("semi_implicit", damping=False)
    dt = 1.3 * stability.stable_dt(sym, TH)
    s0 = _perturbed(sym, mesh)
    bad_sym = hf.simulate(sym, s0, TH, dt, 3000, 100)
    good = hf.simulate(semi, s0, TH, dt, 3000, 100)
    assert int(bad_sym.first_bad) >= 0 or not np.all(np.abs(np.asarray(bad_sym.x[-1])) < 1e3)
    assert int(good.first_bad) == -1
    e = _energies(semi, good, TH)
    assert e[-1] <= e[0] * 1.001


def test_vmap_over_dt_and_params_equals_loop(x64):
    mesh, model = _column_model("semi_implicit", damping=True)
    s0 = _perturbed(model, mesh)
    dts = jnp.array([1e-3, 2e-3, 5e-3])
    run = lambda dt, th: hf.simulate(model, s0, th, dt, 200, 50).x[-1]  # noqa: E731
    batched = jax.vmap(lambda dt: run(dt, TH))(dts)
    for i, dt in enumerate(dts):
        np.testing.assert_allclose(batched[i], run(dt, TH), rtol=1e-12, atol=1e-12)
    lams = jnp.array([200.0, 250.0, 300.0])
    bp = jax.vmap(lambda lam: run(2e-3, TH._replace(lam=lam)))(lams)
    for i, lam in enumerate(lams):
        np.testing.assert_allclose(bp[i], run(2e-3, TH._replace(lam=lam)), rtol=1e-12, atol=1e-12)


def test_new_params_or_dt_do_not_recompile(x64):
    mesh, model = _column_model("symplectic", damping=True)
    s0 = model.initial_state()
    hf.simulate(model, s0, TH, 1e-3, 20, 10)
    n = hf.simulate._cache_size()
    hf.simulate(model, s0, TH._replace(lam=300.0, psi=0.2), 1e-3, 20, 10)
    hf.simulate(model, s0, TH, 2e-3, 20, 10)
    assert hf.simulate._cache_size() == n
    hf.simulate(model, s0, TH, 2e-3, 40, 10)  # n_steps is static: one new trace
    assert hf.simulate._cache_size() == n + 1


def _loss_factory(model, s0, n_steps=150, save_every=30, checkpoint=False):
    def loss(th):
        tr = hf.simulate(model, s0, th, 2e-3, n_steps, save_every, checkpoint=checkpoint)
        return jnp.sum((tr.x - model.X[None]) ** 2)

    return loss


@pytest.mark.parametrize("integrator", ["symplectic", "semi_implicit"])
@pytest.mark.slow
def test_trajectory_gradient_matches_finite_differences(x64, integrator, compile_o0):
    mesh, model = _column_model(integrator, damping=True)
    s0 = _perturbed(model, mesh)
    th = hf.Params(250.0, 100.0, 0.5, 0.3)
    # the gradient test is compile-bound (four executables of 150 steps on a 24-tet column): each is
    # compiled once at optimisation level 0, one executable for all eight differences
    loss = compile_o0(_loss_factory(model, s0), th)
    g = compile_o0(jax.grad(_loss_factory(model, s0)), th)(th)
    jf = compile_o0(jax.jacfwd(_loss_factory(model, s0)), th)(th)
    gc = compile_o0(jax.grad(_loss_factory(model, s0, checkpoint=True)), th)(th)
    for i, name in enumerate(hf.Params._fields):
        p = float(th[i])
        h = 1e-5 * p
        up = th._replace(**{name: p + h})
        dn = th._replace(**{name: p - h})
        fd = (float(loss(up)) - float(loss(dn))) / (2 * h)
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-5, abs=1e-12)
        assert float(getattr(jf, name)) == pytest.approx(float(getattr(g, name)), rel=1e-10)
        assert float(getattr(gc, name)) == pytest.approx(float(getattr(g, name)), rel=1e-10)


def test_courant_dt_and_stability_check(x64):
    mesh, model = _column_model("symplectic", damping=True)
    assert hf.courant_dt(mesh, TH, 1.0) == pytest.approx(1.0 * np.sqrt(1.0 / 450.0))
    assert hf.courant_dt(mesh, TH, 4.0) == pytest.approx(2.0 * np.sqrt(1.0 / 450.0))
    # the column's true explicit limit 2/ω_max is below eq 10's bound; the elastic part uses the
    # smaller.  With ψ = 0.1 the viscous bound (−c + sqrt(c² + 4ω²))/ω² is 1.5 % below 2/ω and
    # binds (tests/test_dt_limit.py: within 1 % of the exact linear limit), so the check uses it
    elastic = min(stability.courant_dt(model, TH), stability.stable_dt(model, TH))
    assert stability.stable_dt(model, TH) < stability.courant_dt(model, TH)
    lim = stability.dt_limit(model, TH)
    assert (lim.courant, lim.stable) == (stability.courant_dt(model, TH), stability.stable_dt(model, TH))
    assert lim.binding == "viscous" and lim.limit == lim.damped
    assert 0.98 * elastic < lim.limit < elastic
    stability.check_dt(model, 0.99 * lim.limit, TH)
    with pytest.raises(hf.StabilityError, match="exceeds the symplectic limit .* set by the viscous bound"):
        stability.check_dt(model, 1.01 * lim.limit, TH)
    _, undamped = _column_model("symplectic", damping=False)
    assert stability.dt_limit(undamped, TH).limit == pytest.approx(stability.stable_dt(undamped, TH), rel=1e-12)


def test_simulate_reports_blow_up_frame(x64):
    mesh, model = _column_model("forward_euler", damping=False)
    traj = hf.simulate(model, _perturbed(model, mesh), TH, 5 * stability.courant_dt(model, TH), 4000, 100)
    k = int(traj.first_bad)
    assert k > 0
    assert np.all(np.isfinite(np.asarray(traj.x[:k])))
    assert not np.all(np.isfinite(np.asarray(traj.x[k])))


def test_simulate_stops_at_an_inverted_element_and_names_it(x64):
    """Crushing the column past St Venant–Kirchhoff's limit load inverts tets: the run stops there."""
    mesh = hf.shapes.column(1)
    crush = hf.NodalLoad("top", (0.0, 0.0, -400.0))
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"), crush), damping=True, dtype="float64").compile()
    dt = 0.2 * stability.stable_dt(model, TH)
    traj = hf.simulate(model, model.initial_state(), TH._replace(psi=1.0), dt, 4000, 20)
    k = int(traj.first_bad)
    assert k > 0 and int(traj.reason) == 2 and 0 <= int(traj.bad_element) < mesh.n_tets
    jmin, e = model.min_det_f(traj.x[k])
    assert float(jmin) <= 0 and int(e) == int(traj.bad_element)
    assert float(model.min_det_f(traj.x[k - 1])[0]) > 0
    np.testing.assert_array_equal(np.asarray(traj.x[-1]), np.asarray(traj.x[k]))  # stopped stepping
    with pytest.raises(hf.StabilityError, match=rf"element {int(traj.bad_element)}\): an element inverted"):
        traj.raise_if_bad(dt)


@pytest.mark.parametrize("name", sorted(hf.stepping.INTEGRATORS) + ["tsit5"])
def test_every_scheme_runs_under_the_one_driver(x64, name):
    """Each scheme by name: the same Trajectory contract (frame 0 = the initial state, a result
    code, per-frame iterations), and — except the eq 11 filter, whose artificial damping is O(1)
    at such Δt (test_accuracy) — the motion of a suddenly loaded column that Tsit5 at Δt/4 gives."""
    mesh = hf.shapes.column(1)
    top = np.flatnonzero(np.isclose(mesh.points[:, 2], mesh.points[:, 2].max()))
    load = hf.NodalLoad(tuple(int(i) for i in top), force=(0.0, 0.0, -0.5))
    scene = hf.Scene(mesh, (hf.FixedNodes("bottom"), load), dtype="float64")
    model = scene.compile(name)
    s0 = model.initial_state()
    base = 0.2 * stability.dt_limit(scene.compile("symplectic"), TH).limit
    n = 400 * max(1, int(np.ceil(base / (0.5 * stability.dt_limit(model, TH).limit))))  # forward Euler: viscous limit
    traj = hf.simulate(model, s0, TH, 400 * base / n, n, n // 4)
    assert traj.x.shape == (5,) + s0.x.shape and np.array_equal(np.asarray(traj.x[0]), np.asarray(s0.x))
    assert int(traj.first_bad) == -1 and traj.message == "ok" and int(traj.iterations[0]) == 0
    assert np.all(np.asarray(traj.iterations[1:]) >= 1)
    if name == "semi_implicit":
        return
    ref = scene.compile("tsit5")
    u_ref = np.asarray(hf.simulate(ref, s0, TH, base / 4, 1600, 400).x[-1]) - mesh.points
    u = np.asarray(traj.x[-1]) - mesh.points
    # measured: tsit5 2e-7, symplectic 0.007, bdf2 0.011, backward Euler 0.11 (first order, dissipative)
    assert np.abs(u - u_ref).max() < 0.15 * np.abs(u_ref).max()


def test_fixed_step_diffrax_matches_solve_ode(x64):
    """The driver's Tsit5 step equals diffrax's own fixed-step Tsit5 (solve_ode, ConstantStepSize)."""
    import diffrax

    from heartfem.stepping.ode import solve_ode

    mesh, model = _column_model("tsit5", damping=True)
    s0 = model.initial_state(v=np.tile([0.0, 0.0, -1.0], (mesh.n_nodes, 1)) * (mesh.points[:, 2:3] / 4.0))
    dt = 0.5 * stability.stable_dt(model, TH)
    ours = hf.simulate(model, s0, TH, dt, 40, 40).x[-1]
    theirs = solve_ode(model, s0, TH, 40 * dt, solver=diffrax.Tsit5(), dt0=dt,
                       stepsize_controller=diffrax.ConstantStepSize()).x[-1]
    np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=0, atol=1e-10 * float(np.abs(theirs).max()))


def test_moved_stepping_and_stability_names_warn_and_still_work(x64):
    """Old paths of issue 16's moves keep working one release, each with a DeprecationWarning."""
    import importlib
    import sys

    for old, new in [("heartfem.integrators", "heartfem.stepping"), ("heartfem.implicit", "heartfem.stepping.implicit"),
                     ("heartfem.sweeps", "heartfem.stepping.sweeps"), ("heartfem.material", "heartfem.laws"),
                     ("heartfem.invertible", "heartfem.laws")]:
        sys.modules.pop(old, None)
        with pytest.warns(DeprecationWarning, match=f"module {old} moved to {new}"):
            mod = importlib.import_module(old)
        assert mod is importlib.import_module(new) and mod.__spec__.name == new
    with pytest.warns(DeprecationWarning, match="moved to heartfem.stability"):
        from heartfem.integrators import courant_dt
    assert courant_dt is stability.courant_dt
    mesh, model = _column_model("symplectic", damping=True)
    with pytest.warns(DeprecationWarning, match=r"Model.dt_limit moved to heartfem.stability.dt_limit"):
        assert model.dt_limit(TH) == stability.dt_limit(model, TH)
    with pytest.warns(DeprecationWarning, match="heartfem.scene.simulate moved"):
        assert hf.scene.simulate is hf.simulate
