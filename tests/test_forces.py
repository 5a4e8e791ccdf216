"""Element force kernel: invariants, patch test, energy consistency, native vs reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import forces
from heartfem.discretize import from_mesh

TH = hf.Params(2.0, 1.0, 0.3, 0.2)


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture
def cube(x64):
    mesh = hf.shapes.column(2, size=(1.0, 1.0, 1.0))
    return mesh, from_mesh(mesh, 1.0, jnp.float64)


@pytest.mark.parametrize("native", [True, False])
def test_rigid_motion_gives_zero_strain_and_force(cube, rng, native):
    mesh, disc = cube
    R = _rotation(rng)
    X = mesh.points
    x = X @ R.T + np.array([0.3, -1.2, 2.0])
    w = rng.normal(size=3)
    v = np.cross(w, x - x.mean(0)) + rng.normal(size=3)  # rigid velocity field
    forces.use_native(native)
    try:
        f = hf.internal_force(jnp.asarray(x), jnp.asarray(v), TH, disc, damping=True)
    finally:
        forces.use_native(True)
    F = np.einsum("qki,qkj->qij", x[mesh.tets], np.asarray(disc.grads[0]))
    np.testing.assert_allclose(np.einsum("qmi,qmj->qij", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    assert np.abs(np.asarray(f)).max() < 1e-12


def test_patch_test_linear_field(cube, rng):
    """x = A X + b: constant F = A at every element, zero force on interior nodes."""
    mesh, disc = cube
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    x = mesh.points @ A.T + 0.5
    F = np.einsum("qki,qkj->qij", x[mesh.tets], np.asarray(disc.grads[0]))
    np.testing.assert_allclose(F, np.broadcast_to(A, F.shape), atol=1e-12)
    v = mesh.points @ (0.2 * rng.normal(size=(3, 3))).T
    f = np.asarray(hf.internal_force(jnp.asarray(x), jnp.asarray(v), TH, disc))
    interior = np.setdiff1d(np.arange(mesh.n_nodes), np.unique(mesh.boundary_faces()))
    assert interior.size > 0
    assert np.abs(f[interior]).max() < 1e-12
    assert np.abs(f).max() > 1e-2  # boundary nodes carry the traction
    np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-12)  # internal forces balance


def test_elastic_force_is_minus_energy_gradient(cube, rng):
    mesh, disc = cube
    x = jnp.asarray(mesh.points + 0.05 * rng.normal(size=mesh.points.shape))
    f = hf.internal_force(x, None, TH, disc, damping=False)
    g = jax.grad(hf.elastic_energy)(x, TH, disc)
    np.testing.assert_allclose(np.asarray(f), -np.asarray(g), atol=1e-12)


def test_element_jacobian_matches_central_differences(cube, rng):
    mesh, disc = cube
    x = mesh.points + 0.05 * rng.normal(size=mesh.points.shape)
    v = 0.1 * rng.normal(size=mesh.points.shape)
    J = np.asarray(hf.element_jacobians(jnp.asarray(x), jnp.asarray(v), TH, disc, damping=True))
    e = 5
    xe, ve = x[mesh.tets[e]], v[mesh.tets[e]]
    g, w = disc.grads[0][e], disc.weights[0][e]
    f = lambda y: np.asarray(hf.point_forces(jnp.asarray(y), jnp.asarray(ve), g, w, TH, True)).reshape(-1)  # noqa
    h = 1e-6
    fd = np.zeros((12, 12))
    for c in range(12):
        d = np.zeros(12)
        d[c] = h
        fd[:, c] = (f(xe + d.reshape(4, 3)) - f(xe - d.reshape(4, 3))) / (2 * h)
    np.testing.assert_allclose(J[e], fd, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-12), ("float32", 2e-5)])
@pytest.mark.parametrize("damping", [True, False])
def test_native_kernel_matches_reference(x64, rng, dtype, tol, damping):
    if not hf.forces.use_native():
        pytest.skip("native kernel unavailable (no C++ compiler)")
    mesh = hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=2)
    disc = from_mesh(mesh, 1.0, dtype)
    x = jnp.asarray(mesh.points * (1 + 0.05 * rng.normal(size=mesh.points.shape)), dtype)
    v = jnp.asarray(rng.normal(size=mesh.points.shape), dtype)
    # a fresh function per jit: use_native is read at trace time, and jitting hf.internal_force
    # itself twice would reuse the first trace (comparing the native kernel with itself)
    f_nat = np.asarray(jax.jit(lambda *a: hf.internal_force(*a), static_argnums=4)(x, v, TH, disc, damping))
    forces.use_native(False)
    try:
        f_ref = np.asarray(jax.jit(lambda *a: hf.internal_force(*a), static_argnums=4)(x, v, TH, disc, damping))
    finally:
        forces.use_native(True)
    scale = np.abs(f_ref).max()
    assert np.abs(f_nat - f_ref).max() <= tol * scale
    if dtype == "float64":  # two implementations: rounding differs somewhere (not the same trace)
        assert np.abs(f_nat - f_ref).max() > 0


def test_native_derivatives_equal_reference(x64, rng):
    """grad w.r.t. θ and jacfwd w.r.t. x through the native primal equal the pure-JAX ones."""
    mesh = hf.shapes.column(1)
    disc = from_mesh(mesh, 1.0, jnp.float64)
    x = jnp.asarray(mesh.points + 0.05 * rng.normal(size=mesh.points.shape))
    v = jnp.asarray(rng.normal(size=mesh.points.shape))
    wts = jnp.asarray(rng.normal(size=mesh.points.shape))

    def loss(th, x):
        return jnp.sum(wts * hf.internal_force(x, v, th, disc)) ** 2

    out = {}
    for native in (True, False):
        forces.use_native(native)
        try:
            out[native] = (jax.grad(loss)(TH, x), jax.jacfwd(lambda x: hf.internal_force(x, v, TH, disc))(x))
        finally:
            forces.use_native(True)
    for a, b in zip(jax.tree.leaves(out[True]), jax.tree.leaves(out[False])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    # and the θ-gradient against central differences
    g = out[True][0]
    for i, name in enumerate(hf.Params._fields):
        h = 1e-6
        up = hf.Params(*[p + (h if j == i else 0.0) for j, p in enumerate(TH)])
        dn = hf.Params(*[p - (h if j == i else 0.0) for j, p in enumerate(TH)])
        fd = (loss(up, x) - loss(dn, x)) / (2 * h)
        np.testing.assert_allclose(float(getattr(g, name)), float(fd), rtol=1e-6)
