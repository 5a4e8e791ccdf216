"""RobinSupport: spring–damper supports on face sets (the pericardium / great-vessel closure)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.effects import face_mass
from heartfem.stepping import BDF2
from heartfem.stepping.static import solve_static


def test_face_mass_integrates_area_and_first_moments(x64):
    """Σ_ab M_ab = area, and Σ_b M_ab x_b = ∫ N_a x dA (linear fields exact) on 3- and 6-node faces."""
    for order in (1, 2):
        mesh = hf.shapes.column(2, size=(1.0, 2.0, 3.0), order=order)
        tri = np.asarray(mesh.face_set_quadratic("bottom"))
        M = face_mass(mesh.points, tri)
        assert M.sum() == pytest.approx(2.0, rel=1e-12)  # the 1 × 2 bottom face
        xy = np.einsum("fab,fbd->d", M, mesh.points[tri])  # ∫ x dA, ∫ y dA
        assert xy[:2] == pytest.approx([1.0, 2.0], rel=1e-12)


@pytest.mark.parametrize("order", [1, 2])
def test_normal_springs_carry_the_weight(x64, order):
    """A block standing on normal springs (k_n, its bottom face) under gravity: at equilibrium
    the springs carry the weight, k_n ∫ u_z dA = −ρ V g, whatever the block's own deformation;
    tangential springs hold it sideways (no rigid mode left)."""
    mesh = hf.shapes.column(2, size=(1.0, 1.0, 2.0), order=order)
    k, rho, g = 200.0, 2.0, 1.0
    sup = hf.RobinSupport("bottom", stiffness=k, tangential_stiffness=5.0)
    model = hf.Scene(mesh, (sup, hf.Gravity((0.0, 0.0, -g))), density=rho, damping=False,
                     dtype="float64").compile(BDF2(inertia=False))
    res = solve_static(model, hf.Params(40.0, 30.0), load_steps=1)
    tri = np.asarray(mesh.face_set_quadratic("bottom"))
    u = res.x - mesh.points
    carried = np.einsum("fab,fbd->d", face_mass(mesh.points, tri), u[tri])  # ∫ u dA over the bottom
    assert k * carried[2] == pytest.approx(-rho * 2.0 * g, rel=1e-9)
    # no horizontal load: the tangential springs' net force vanishes (the base spreads, Poisson)
    assert np.abs(carried[:2]).max() < 1e-9 * abs(carried[2]) and np.abs(u[:, :2]).max() > 1e-5


def test_robin_damper_under_bdf2_converges_and_differentiates(x64):
    """With a Robin damper the BDF2 tangent ties v to x (exact: Newton in a few iterations) and
    jacfwd through the steps (whose solve uses that tangent) equals central differences."""
    mesh = hf.shapes.column(1)
    sup = hf.RobinSupport("bottom", stiffness=200.0, tangential_stiffness=50.0, damping=5.0, tangential_damping=1.0)
    model = hf.Scene(mesh, (sup, hf.Pressure("top", values=(2.0,))), damping=True, dtype="float64").compile(BDF2())

    @jax.jit
    def run(z):
        tr = hf.simulate(model, model.initial_state(), hf.Params(*jnp.exp(z)), 0.01, 8, 4)
        return tr, (tr.x[1:] - mesh.points[None]).reshape(-1)

    z0 = jnp.log(jnp.array([250.0, 100.0, 0.5, 1.0]))
    tr, y = run(z0)
    assert tr.message == "ok" and np.abs(np.asarray(y)).max() > 1e-3
    assert int(np.max(np.asarray(tr.iterations))) <= 5
    J = np.asarray(jax.jacfwd(lambda z: run(z)[1])(z0))
    h = 1e-5
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        fd = (np.asarray(run(z0 + e)[1]) - np.asarray(run(z0 - e)[1])) / (2 * h)
        assert np.abs(fd - J[:, i]).max() < 1e-6 * np.abs(J).max() + 1e-10


def test_robin_support_checks_its_input(x64):
    mesh = hf.shapes.column(1)
    for bad in (dict(stiffness=-1.0), dict(), dict(stiffness=float("nan"))):
        with pytest.raises(ValueError, match="RobinSupport\\('bottom'\\)"):
            hf.Scene(mesh, (hf.RobinSupport("bottom", **bad),)).compile()
    with pytest.raises(Exception, match="nowhere"):
        hf.Scene(mesh, (hf.RobinSupport("nowhere", stiffness=1.0),)).compile()
