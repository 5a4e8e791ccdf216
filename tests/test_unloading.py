"""heartfem.unloading: the stress-free reference of a loaded geometry (inverse elastostatics)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.forces import internal_force
from heartfem.stepping import BDF2
from heartfem.stepping.static import solve_static
from heartfem.unloading import UnloadingError, reference_force, unload

LOADS = (hf.FixedNodes("BASE"), hf.Pressure("ENDO", values=(1e-3,)))  # MPa: 7.5 mmHg on a 1 kPa-ish wall
THETA = hf.Params(0.01, 3e-3)


def _loaded(order):
    return hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=1, order=order)


@pytest.mark.parametrize("order", [1, 2])
def test_unloading_then_reloading_returns_the_loaded_geometry(x64, order):
    """The reference X* found from the loaded mesh, loaded again by a forward static solve, is the
    loaded mesh (the issue asks for 0.1 mm on a heart; here to 1e-8 of the wall's 1 cm motion scale)."""
    mesh = _loaded(order)
    scene = hf.Scene(mesh, LOADS, dtype="float64", damping=False)
    X = np.asarray(unload(scene, THETA))
    assert np.abs(X - mesh.points).max() > 0.5  # the pressure moved the wall by more than half a unit
    ref = dataclasses.replace(mesh, points=X)
    model = hf.Scene(ref, LOADS, dtype="float64", damping=False).compile(BDF2(inertia=False))
    again = solve_static(model, THETA, load_steps=4).x
    assert np.abs(again - mesh.points).max() < 1e-8


def test_reference_force_is_the_internal_force_at_the_rest_reference(x64, rng):
    for order in (1, 2):
        mesh = _loaded(order)
        model = hf.Scene(mesh, LOADS, dtype="float64", damping=False).compile()
        X = jnp.asarray(mesh.points)
        x = X + 0.05 * jnp.asarray(rng.standard_normal(X.shape))
        a, b = reference_force(model, x, X, THETA), internal_force(x, None, THETA, model.disc, False)
        assert float(jnp.abs(a - b).max()) < 1e-12 * float(jnp.abs(b).max())


def test_unloaded_reference_differentiates(x64):
    """jacfwd (implicit-function theorem) = central differences; grad = its transpose."""
    scene = hf.Scene(_loaded(1), LOADS, dtype="float64", damping=False)

    def ref(z):
        return unload(scene, hf.Params(*jnp.exp(z), 0.0, 0.0))

    z0 = jnp.log(jnp.array([0.01, 3e-3]))
    J = np.asarray(jax.jacfwd(ref)(z0))
    h = 1e-5
    for k in range(1):  # λ by central differences (μ's column shares the code path; grad checks both)
        e = np.zeros(2)
        e[k] = h
        fd = (np.asarray(ref(z0 + e)) - np.asarray(ref(z0 - e))) / (2 * h)
        assert np.abs(fd - J[..., k]).max() < 1e-7 * np.abs(J).max()
    w = np.random.default_rng(1).standard_normal(J.shape[:2])
    g = jax.grad(lambda z: jnp.sum(ref(z) * w))(z0)
    np.testing.assert_allclose(np.asarray(g), np.einsum("ij,ijk->k", w, J), rtol=1e-9)


def test_unloading_refuses_reference_dependent_loads_and_reports_failure(x64):
    mesh = _loaded(1)
    with pytest.raises(ValueError, match="RobinSupport"):
        unload(hf.Scene(mesh, LOADS + (hf.RobinSupport("EPI", stiffness=1e-3),), dtype="float64"), THETA)
    with pytest.raises(UnloadingError, match="load step 1/1"):  # a pressure the wall cannot have come from
        unload(hf.Scene(mesh, (hf.FixedNodes("BASE"), hf.Pressure("ENDO", values=(1.0,))), dtype="float64"),
               THETA, load_steps=1, max_iter=5)


def test_anisotropic_unloading_reloads_with_the_pulled_back_fibres(x64):
    """Guccione with the rule-based fibres of the imaged (loaded) heart: the reference with the
    fibres pulled back (f₀ ∝ F⁻¹ f) reloads to the loaded mesh; the rule recomputed on the
    reference does not (a fibre field lives on the imaged geometry)."""
    from heartfem import laws
    from heartfem.unloading import pulled_back_frames

    mesh = _loaded(1)
    law = laws.get_law("guccione")
    th = laws.GuccioneParams(C=2e-3, bf=8.0, bt=2.0, bfs=4.0, kappa=0.1)
    scene = hf.Scene(mesh, LOADS, law=law, fibres="lv", dtype="float64", damping=False)
    X = np.asarray(unload(scene, th))
    ref = dataclasses.replace(mesh, points=X)

    def reload(fibres):
        model = hf.Scene(ref, LOADS, law=law, fibres=fibres, dtype="float64", damping=False).compile(BDF2(inertia=False))
        return np.abs(solve_static(model, th, load_steps=4).x - mesh.points).max()

    assert reload(pulled_back_frames(scene, X)) < 1e-7
    assert reload("lv") > 1e-3


def test_bdf2_runs_on_a_traced_reference_as_on_a_mesh_of_it(x64):
    """A model of the loaded mesh run with ``disc=reference_discretization(model, X)`` is the model
    compiled on a mesh whose points are X (fibres pulled back): the same trajectory and the same
    θ-derivative, and reloading the unloaded reference returns the loaded mesh."""
    from heartfem import laws
    from heartfem.stepping import simulate
    from heartfem.unloading import pulled_back_frames, reference_discretization

    mesh = hf.shapes.lv_ellipsoid(n_circ=6, n_long=4, n_trans=1)
    law = laws.get_law("guccione")
    th = laws.GuccioneParams(C=2e-3, bf=8.0, bt=2.0, bfs=4.0, kappa=0.1)
    ramp = (hf.FixedNodes("BASE"), hf.Pressure("ENDO", times=(0.0, 1.0), values=(0.0, 1e-3)))
    loaded = hf.Scene(mesh, ramp, law=law, fibres="lv", dtype="float64", damping=False)
    X = np.asarray(unload(dataclasses.replace(loaded, effects=LOADS), th))
    ref = dataclasses.replace(mesh, points=X)
    a = hf.Scene(ref, ramp, law=law, fibres=pulled_back_frames(loaded, X), dtype="float64",
                 damping=False).compile(BDF2(inertia=False, tol=1e-11))
    b = loaded.compile(BDF2(inertia=False, tol=1e-11))
    disc = reference_discretization(b, jnp.asarray(X))

    def run_a(C):
        return simulate(a, a.initial_state(), th._replace(C=C), 0.5, 2).x

    def run_b(C):
        return simulate(b, b.initial_state(x=X), th._replace(C=C), 0.5, 2, disc=disc).x

    xa, xb = run_a(th.C), run_b(th.C)
    assert np.abs(np.asarray(xb[-1]) - mesh.points).max() < 1e-7  # reloaded to the loaded geometry
    assert float(jnp.abs(xa - xb).max()) < 1e-9
    da = jax.jvp(run_a, (th.C,), (1.0,))[1]
    db = jax.jvp(run_b, (th.C,), (1.0,))[1]
    assert float(jnp.abs(da - db).max()) < 1e-6 * float(jnp.abs(da).max())


def test_a_regional_theta_unloads_per_element_and_reloads(x64):
    """θ with one value per element: equal values are the scalar θ's reference; a stiffer half
    moves less and the reference reloads to the loaded mesh under the same regional θ."""
    mesh = _loaded(1)
    scene = hf.Scene(mesh, LOADS, dtype="float64", damping=False)
    E = mesh.n_tets
    X0 = np.asarray(unload(scene, THETA))
    same = hf.Params(jnp.full(E, THETA.lam), jnp.full(E, THETA.mu), 0.0, 0.0)
    assert np.abs(np.asarray(unload(scene, same)) - X0).max() < 1e-10
    stiff = mesh.points[mesh.tets].mean(axis=1)[:, 0] > 0  # the half-wall at x > 0, μ × 3
    th = hf.Params(jnp.full(E, THETA.lam), jnp.where(jnp.asarray(stiff), 3.0, 1.0) * THETA.mu, 0.0, 0.0)
    X = np.asarray(unload(scene, th))
    assert np.abs(X - X0).max() > 0.1
    from heartfem.stepping import simulate

    ramp = (hf.FixedNodes("BASE"), hf.Pressure("ENDO", times=(0.0, 1.0), values=(0.0, 1e-3)))
    model = hf.Scene(dataclasses.replace(mesh, points=X), ramp, dtype="float64",
                     damping=False).compile(BDF2(inertia=False, tol=1e-11))
    x = np.asarray(simulate(model, model.initial_state(), th, 0.5, 2).x[-1])  # BDF2 takes a regional θ
    assert np.abs(x - mesh.points).max() < 1e-7
    with pytest.raises(ValueError, match="one value per element"):
        unload(scene, hf.Params(jnp.ones(E + 1), THETA.mu))
