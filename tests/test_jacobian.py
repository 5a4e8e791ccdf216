"""Force Jacobians by jax.jacfwd: against scikit-fem's stiffness, dense jacfwd, nodal blocks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skfem
from skfem.models.elasticity import linear_elasticity

import heartfem as hf
from heartfem.discretize import from_mesh


def _skfem_stiffness(mesh, lam, mu):
    m = skfem.MeshTet(np.ascontiguousarray(mesh.points.T), np.ascontiguousarray(mesh.tets.T))
    basis = skfem.Basis(m, skfem.ElementVector(skfem.ElementTetP1()))
    dofs = basis.nodal_dofs  # (3, N): component c of node a
    assert np.array_equal(dofs, 3 * np.arange(mesh.n_nodes)[None, :] + np.arange(3)[:, None])
    return skfem.asm(linear_elasticity(lam, mu), basis)


@pytest.mark.parametrize("make", [lambda: hf.shapes.column(2), lambda: hf.shapes.lv_ellipsoid(8, 5, 2)])
def test_rest_jacobian_is_minus_linear_elastic_stiffness(x64, make):
    mesh = make()
    lam, mu = 250.0, 100.0
    J = hf.force_jacobian(mesh, hf.Params(lam, mu, 0.0, 0.1), density=1.0)
    K = _skfem_stiffness(mesh, lam, mu)
    diff = abs(J + K).max()
    assert diff / abs(K).max() < 1e-10
    assert J.shape == (3 * mesh.n_nodes, 3 * mesh.n_nodes)


def test_sparse_jacobian_equals_dense_jacfwd_when_deformed(x64, rng):
    mesh = hf.shapes.column(1)
    th = hf.Params(2.0, 1.0, 0.3, 0.2)
    disc = from_mesh(mesh, 1.0, jnp.float64)
    x = mesh.points + 0.05 * rng.normal(size=mesh.points.shape)
    dense = jax.jacfwd(lambda y: hf.internal_force(y, None, th, disc, damping=False).reshape(-1))(
        jnp.asarray(x).reshape(-1, 3))
    dense = np.asarray(dense).reshape(3 * mesh.n_nodes, 3 * mesh.n_nodes)
    J = hf.force_jacobian(mesh, th, x=x).toarray()
    np.testing.assert_allclose(J, dense, atol=1e-12)
    # damping Jacobian ∂f/∂v
    v = jnp.asarray(rng.normal(size=x.shape))
    dv = jax.jacfwd(lambda w: hf.internal_force(jnp.asarray(x), w, th, disc).reshape(-1))(v)
    Jv = hf.force_jacobian(mesh, th, x=x, v=v, damping=True, wrt="v").toarray()
    np.testing.assert_allclose(Jv, np.asarray(dv).reshape(Jv.shape), atol=1e-12)


def test_nodal_blocks_are_the_diagonal_of_the_sparse_jacobian(x64, rng):
    mesh = hf.shapes.lv_ellipsoid(8, 5, 2)
    th = hf.Params(0.04, 1.6e-3, 1e-4, 1e-4)
    disc = from_mesh(mesh, 1.0, jnp.float64)
    x = mesh.points + 0.1 * rng.normal(size=mesh.points.shape)
    B = np.asarray(hf.nodal_blocks(jnp.asarray(x), th, disc))
    J = hf.force_jacobian(mesh, th, x=x).toarray()
    for a in (0, 7, mesh.n_nodes - 1):
        np.testing.assert_allclose(B[a], J[3 * a:3 * a + 3, 3 * a:3 * a + 3], atol=1e-14)
    # at rest the blocks are symmetric negative definite (stable filter)
    B0 = np.asarray(hf.nodal_blocks(jnp.asarray(mesh.points), th, disc))
    np.testing.assert_allclose(B0, np.swapaxes(B0, 1, 2), atol=1e-15)
    assert np.all(np.linalg.eigvalsh(B0) < 0)


def test_dense_jacobian_reads_the_fibre_frames(x64):
    """The dense (coarse mesh + patch) assembly equals the sparse one for an anisotropic law: both
    evaluate the law in each point's own fibre frame."""
    from heartfem import laws
    from heartfem.discretize import from_mesh
    from heartfem.jacobian import dense_force_jacobian, disc_force_jacobian

    mesh = hf.shapes.column(1)
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.standard_normal((mesh.n_tets, 3, 3)))
    law = laws.get_law("guccione")
    th = laws.GuccioneParams(C=2.0, bf=8.0, bt=2.0, bfs=4.0, kappa=50.0)
    disc = from_mesh(mesh, 1.0, jnp.float64).with_law(law).with_frames((jnp.asarray(q),))
    x = jnp.asarray(mesh.points + 0.05 * rng.standard_normal(mesh.points.shape))
    dense = np.asarray(dense_force_jacobian(disc, x, th, chunk=16))
    sparse = disc_force_jacobian(disc, x, th).toarray()
    assert np.abs(dense - sparse).max() < 1e-10 * np.abs(sparse).max()
