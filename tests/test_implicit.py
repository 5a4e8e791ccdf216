"""heartfem.stepping.implicit: BDF2/Newton steps under the one driver, their implicit-function-theorem
derivatives, failure status."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.efg import Refinement
from heartfem.stepping import BDF2, NOT_CONVERGED, OK, ConvergenceError, StabilityError
from heartfem.stepping.static import solve_static

jax.config.update("jax_enable_x64", True)

THETA = hf.Params(250.0, 100.0, 0.5, 1.0)


def _column(effects, damping=True, density=1.0, integrator=BDF2()):
    mesh = hf.shapes.column(1)
    return hf.Scene(mesh, (hf.FixedNodes("bottom"),) + tuple(effects), density=density, damping=damping,
                    dtype="float64").compile(integrator)


def _run(model, params, dt, n_steps, save_every):
    return hf.simulate(model, model.initial_state(), params, dt, n_steps, save_every)


def _loads():
    mesh = hf.shapes.column(1)
    top = np.flatnonzero(np.isclose(mesh.points[:, 2], mesh.points[:, 2].max()))
    return [hf.NodalLoad(tuple(int(i) for i in top), force=(2.0, 0.0, -6.0))]


@pytest.fixture(scope="module")
def loaded():
    """A column under a suddenly applied end load: a damped oscillation (inertia + damper), BDF2."""
    return _column(_loads())


def test_quasistatic_limit_is_the_static_equilibrium():
    model = _column([hf.Gravity((0.0, 0.0, -4.0))], damping=False, integrator=BDF2(inertia=False))
    res = _run(model, THETA, 0.1, 3, 1)
    assert int(res.first_bad) == -1 and res.message == "ok"
    ref = solve_static(model, THETA, load_steps=2)
    # no inertia, no damper: every step is the equilibrium itself, whatever Δt
    assert np.abs(np.asarray(res.x[-1]) - ref.x).max() < 1e-9 * np.abs(ref.x).max()
    assert np.abs(ref.x - model.mesh.points).max() > 1e-3  # and it did move


T_END = 0.2


@pytest.fixture(scope="module")
def reference(loaded):
    """x(T) of the loaded column with 1280 BDF2 steps (both order tests' reference)."""
    return np.asarray(_run(loaded, THETA, T_END / 1280, 1280, 1280).x[-1])


def _at_end(integ, n, n_max):
    """x(T) from n steps of T/n, for n in (n_max / 4, n_max / 2, n_max). Every n runs the same
    executable, n_max steps saved every n_max / 4 (n_steps and save_every are static: one compile
    for the three); its frame 4n / n_max is the state after exactly n steps, t = T."""
    every = n_max // 4
    res = _run(integ, THETA, T_END / n, n_max, every)
    assert np.isclose(float(res.t[n // every]), T_END)
    return np.asarray(res.x[n // every])


def test_bdf2_converges_at_second_order(loaded, reference):
    ref = reference
    X = loaded.mesh.points
    assert np.abs(ref - X).max() > 1e-3
    errs = [np.abs(_at_end(loaded, n, 80) - ref).max() for n in (20, 40, 80)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 1.7), (errs, rates)  # the backward-Euler start step does not spoil order 2


def test_backward_euler_is_first_order(loaded, reference):
    be = _column(_loads(), integrator=BDF2(order=1))
    assert be.integrator.name == "backward_euler"
    errs = [np.abs(_at_end(be, n, 160) - reference).max() for n in (40, 80, 160)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((rates > 0.8) & (rates < 1.3)), rates


@pytest.mark.slow
def test_jacfwd_and_grad_match_finite_differences(loaded, compile_o0):
    X = loaded.mesh.points

    def obs(z):
        return (_run(loaded, hf.Params(*jnp.exp(z)), 0.01, 12, 4).x[1:] - X[None]).reshape(-1)

    z0 = jnp.log(jnp.array(THETA))
    J = np.asarray(compile_o0(jax.jacfwd(obs), z0)(z0))
    f = compile_o0(obs, z0)
    h = 1e-5
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        fd = (np.asarray(f(z0 + e)) - np.asarray(f(z0 - e))) / (2 * h)
        assert np.abs(fd - J[:, k]).max() < 1e-6 * np.abs(J).max() + 1e-10, k
    assert np.abs(J).min(axis=0).max() >= 0 and np.all(np.abs(J).max(axis=0) > 0)  # every θ moves it
    # reverse mode goes through the same tangent rule (custom_linear_solve transposes the solve)
    w = np.random.default_rng(0).normal(size=J.shape[0])
    g = compile_o0(jax.grad(lambda z: jnp.dot(obs(z), w)), z0)(z0)
    assert np.allclose(np.asarray(g), J.T @ w, rtol=1e-8, atol=1e-12)


def test_vmap_over_theta_matches_a_loop_and_no_recompile(loaded):
    thetas = np.array([THETA, [300.0, 80.0, 0.3, 2.0], [200.0, 120.0, 1.0, 0.5]])
    run = lambda th: _run(loaded, hf.Params(*th), 0.01, 8, 4).x  # noqa: E731
    batched = np.asarray(jax.vmap(run)(jnp.asarray(thetas)))
    for k, th in enumerate(thetas):
        assert np.abs(batched[k] - np.asarray(run(th))).max() < 1e-10
    n = hf.simulate._cache_size()
    _run(loaded, hf.Params(123.0, 45.0, 0.2, 0.3), 0.007, 8, 4)
    assert hf.simulate._cache_size() == n  # new θ and Δt: same executable


def test_failure_is_a_status_and_a_named_error():
    mesh = hf.shapes.column(1)
    top = np.flatnonzero(np.isclose(mesh.points[:, 2], mesh.points[:, 2].max()))
    crush = hf.NodalLoad(tuple(int(i) for i in top), force=(0.0, 0.0, -5e4))  # far beyond SVK's collapse
    model = _column([crush], damping=False, integrator=BDF2(inertia=False, max_iter=8))
    res = _run(model, THETA, 0.1, 4, 1)
    assert int(res.first_bad) > 0 and int(res.reason) != OK
    err = ConvergenceError if int(res.reason) == NOT_CONVERGED else StabilityError
    with pytest.raises(err, match=r"t = 0\.\d+"):
        res.raise_if_bad(0.1)
    assert "failed at saved frame" in res.message


def test_refuses_efg_scenes_and_bad_orders():
    with pytest.raises(ValueError, match="order"):
        BDF2(order=3)
    ref = Refinement(radius=0.6, spacing=0.25, lumping="hrz", particle_capacity=60, cell_capacity=80,
                     support_capacity=56, surface_capacity=100)
    scene = hf.Scene(hf.shapes.column(2), (), dtype="float64", refinement=ref, refinement_centre=(0.5, 0.5, 4.0))
    with pytest.raises(ValueError, match="FE scenes only"):
        scene.compile(BDF2())


def test_bdf2_in_chunks_is_one_run(loaded):
    """heartfem run's chunks carry BDF2's history and chord matrix: 1, 3 or 12 saves a chunk give
    the trajectory of one call (a restart would take a backward-Euler step at each chunk)."""
    from heartfem.stepping.chunked import simulate_chunked

    one = _run(loaded, THETA, 0.01, 12, 1)
    for chunk in (1, 3, None):
        traj, info = simulate_chunked(loaded, loaded.initial_state(), THETA, 0.01, 12, 1, chunk_saves=chunk)
        assert np.abs(np.asarray(traj.x) - np.asarray(one.x)).max() < 1e-12 * np.abs(np.asarray(one.x)).max()
    assert info["steps_run"] == 12


def test_newton_failure_is_reported_without_the_monitor_and_disc_is_refused(loaded):
    """monitor=False keeps the steps' own result code (NOT_CONVERGED); BDF2 steps another reference
    of its mesh (tests/test_unloading.py) but refuses a discretization with another mass, which its
    bound mass matrix would ignore."""
    model = _column([hf.Gravity((0.0, 0.0, -400.0))], damping=False, integrator=BDF2(inertia=False, max_iter=1))
    for monitor in (True, False):
        res = hf.simulate(model, model.initial_state(), THETA, 0.1, 4, 1, monitor=monitor)
        assert int(res.reason) == NOT_CONVERGED and int(res.first_bad) == 1, monitor
    other = dataclasses.replace(loaded.disc, mass=2.0 * loaded.disc.mass)
    with pytest.raises(ValueError, match="bound one's mass"):
        hf.simulate(loaded, loaded.initial_state(), THETA, 0.01, 2, 1, disc=other)


def test_continuing_with_another_dt_restarts_the_history(loaded):
    """A solver state handed back by a run at Δt continues BDF2 at the same Δt (its history), and
    restarts with backward Euler at another Δt — exactly what a fresh start from that state does."""
    first, solver = hf.simulate(loaded, loaded.initial_state(), THETA, 0.01, 6, 6, return_solver_state=True)
    state = hf.State(first.x[-1], first.v[-1])

    def go(dt, solver_state):
        return np.asarray(hf.simulate(loaded, state, THETA, dt, 4, 4, t0=0.06, solver_state=solver_state).x[-1])

    assert np.abs(go(0.005, solver) - go(0.005, None)).max() < 1e-13 * np.abs(go(0.005, None)).max()
    assert np.abs(go(0.01, solver) - go(0.01, None)).max() > 1e-8  # same Δt: the BDF2 history is used


def _axial_mode(mesh, K, M, free):
    import scipy.linalg as sl

    w2, V = sl.eigh(K, M)
    for k in range(len(w2)):
        u = np.zeros(3 * mesh.n_nodes)
        u[free] = V[:, k]
        U = u.reshape(-1, 3)
        if (U[:, 2] ** 2).sum() > 0.9 * (U**2).sum():
            return np.sqrt(w2[k]) / (2 * np.pi), U
    raise AssertionError("no axial mode")


@pytest.mark.parametrize("mass_matrix", ["lumped", "consistent"])
def test_bdf2_vibrates_at_the_frequency_of_its_mass_matrix(mass_matrix):
    """A column released from its first axial mode of (K, M) swings at that mode's frequency under
    BDF2 with the same M (phase error O(Δt²) ≪ the 1.5 % between the two masses); the consistent
    mass's frequency lies above the exact one, the lumped mass's below (MODEL.md §8)."""
    from heartfem.discretize import consistent_mass
    from heartfem.jacobian import force_jacobian

    mesh = hf.shapes.column(1)
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"),), damping=False, dtype="float64").compile(
        BDF2(mass_matrix=mass_matrix))
    free = np.flatnonzero(~model.held().reshape(-1))
    theta = hf.Params(0.0, 100.0, 0.0, 0.0)
    K = -force_jacobian(mesh, theta).toarray()[np.ix_(free, free)]
    M = consistent_mass(mesh, 1.0, vector=True).toarray() if mass_matrix == "consistent" else \
        np.diag(np.repeat(np.asarray(model.disc.mass), 3))
    f, U = _axial_mode(mesh, K, M[np.ix_(free, free)], free)
    x0 = jnp.asarray(mesh.points + 1e-4 * U / np.abs(U).max())
    n = 200
    tr = hf.simulate(model, hf.State(x0, jnp.zeros_like(x0)), theta, 1.0 / (f * n), 170, 1)
    z = np.asarray(tr.x[:, :, 2] - mesh.points[None, :, 2]) @ U[:, 2]
    i = np.flatnonzero(np.sign(z[:-1]) != np.sign(z[1:]))[:2]
    crossings = (i + z[i] / (z[i] - z[i + 1])) / (f * n)
    f_sim = 1.0 / (2.0 * (crossings[1] - crossings[0]))
    assert abs(f_sim / f - 1.0) < 5e-4
    exact = np.sqrt(200.0) / (4.0 * mesh.points[:, 2].max())  # E = 2μ at λ = 0
    assert (f > exact) if mass_matrix == "consistent" else (f < exact)


def test_consistent_mass_free_fall_of_quadratic_tets_is_rigid():
    """Quadratic tets: the consistent mass with the consistent body force (row sums, negative at
    the vertices) accelerate every node alike — the mesh falls without deforming."""
    mesh = hf.shapes.column(1, order=2)
    model = hf.Scene(mesh, (hf.Gravity((0.0, 0.0, -9.81)),), damping=False, dtype="float64").compile(
        BDF2(mass_matrix="consistent"))
    tr = hf.simulate(model, model.initial_state(), hf.Params(1.0, 1.0), 0.01, 5, 5)
    u = np.asarray(tr.x[-1]) - mesh.points
    assert u[:, 2].mean() < -1e-3
    assert np.abs(u - u.mean(axis=0)).max() < 1e-12
    with pytest.raises(ValueError, match="mass_matrix must be"):
        BDF2(mass_matrix="diagonal")


def test_line_search_changes_no_converged_result():
    """BDF2(line_search=True) — Newton steps halved until the residual's norm falls — converges to
    the same quasi-static equilibria as the plain chord loop and as solve_static (issue 21's SVK
    column, smaller: column(2), bottom fixed, (0.5, 0, −2) spread over the top, λ = 250, μ = 100,
    4 load steps)."""
    mesh = hf.shapes.column(2)
    load = hf.NodalLoad("top", (0.5, 0.0, -2.0), times=(0.0, 4.0), values=(0.0, 1.0))
    xs = {}
    for ls in (False, True):
        model = hf.Scene(mesh, (hf.FixedNodes("bottom"), load), damping=False, dtype="float64").compile(
            BDF2(inertia=False, line_search=ls))
        tr = hf.simulate(model, model.initial_state(), hf.Params(250.0, 100.0), 1.0, 4)
        assert tr.message == "ok"
        xs[ls] = np.asarray(tr.x[-1])
    ref = solve_static(model, hf.Params(250.0, 100.0), t=4.0, load_steps=4)
    assert np.abs(ref.x - mesh.points).max() > 0.3  # large deformation
    for ls in (False, True):  # to the Newton tolerance (the last increment ≤ 1e-9 × the mesh size)
        assert np.abs(xs[ls] - ref.x).max() < model.integrator.xtol
