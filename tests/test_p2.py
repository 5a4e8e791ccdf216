"""Quadratic (10-node) tetrahedra (issue 17 item 1): node order, patch tests, the O(h³) L2 rate on
a static manufactured problem (vs P1's O(h²)), the rest tangent against scikit-fem's ElementTetP2,
the quadrature rule's exactness, HRZ masses, mid-edge nodes on the true LV surfaces, meshio I/O of
tetra10, the native kernel, and P2 scenes through the explicit schemes and BDF2."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.discretize import consistent_mass, from_mesh, lumped_masses, quadrature_points
from heartfem.effects import Bound, Effect, FixedNodes
from heartfem.elements import P2_EDGES, p2_shape, tet_rule
from heartfem.forces import elastic_energy, internal_force
from heartfem.jacobian import assemble_sparse, element_jacobians, force_jacobian
from heartfem.laws import Params
from heartfem.mesh import MeshError, TetMesh, cavity_volume
from heartfem.meshio_io import read_mesh, write_mesh
from heartfem.shapes import (LV_BASE_Z, LV_CAVITY_VOLUME, LV_ENDO, LV_EPI, column, ellipsoid_shell,
                             ellipsoid_shell_volume, lv_ellipsoid, truncated_ellipsoid_volume)
from heartfem.stepping.static import solve_static

pytestmark = pytest.mark.usefixtures("x64")

LV_WALL = truncated_ellipsoid_volume(*LV_EPI, LV_BASE_Z) - truncated_ellipsoid_volume(*LV_ENDO, LV_BASE_Z)


def _distorted_column(n=2, seed=0, amount=0.08):
    """A straight-sided P2 box: Kuhn cubes with the interior vertices moved, mid nodes at midpoints."""
    m = column(n, size=(1.0, 1.0, 1.0))
    p = m.points.copy()
    inner = np.all((p > 1e-9) & (p < 1 - 1e-9), axis=1)
    p[inner] += amount / n * np.random.default_rng(seed).uniform(-1, 1, (inner.sum(), 3))
    return TetMesh(p, m.tets, dict(m.node_sets), dict(m.face_sets)).to_quadratic()


def test_tetra10_node_order_is_meshio_vtk():
    """Nodes 4–9 are the mid-edge nodes of 01, 12, 02, 03, 13, 23, and N_k is nodal there."""
    assert P2_EDGES.tolist() == [[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]]
    bary = np.concatenate([np.eye(4), 0.5 * (np.eye(4)[P2_EDGES[:, 0]] + np.eye(4)[P2_EDGES[:, 1]])])
    np.testing.assert_allclose(p2_shape(bary), np.eye(10), atol=1e-15)
    m = column(1).to_quadratic()
    p = m.points[m.tets]
    np.testing.assert_allclose(p[:, 4:], 0.5 * (p[:, P2_EDGES[:, 0]] + p[:, P2_EDGES[:, 1]]), atol=1e-15)
    assert m.order == 2 and column(1).order == 1
    assert m.n_nodes == column(1).n_nodes + len(column(1).edges())  # one shared node per edge
    assert np.array_equal(m.to_linear().tets, column(1).tets)
    # orientation repair of a quadratic tet carries its mid nodes along
    t = m.tets.copy()
    t[3] = t[3][[0, 2, 1, 3, 6, 5, 4, 7, 9, 8]]
    with pytest.warns(UserWarning, match="re-oriented 1"):
        fixed = TetMesh.from_arrays(m.points, t)
    assert np.all(fixed.vertex_volumes() > 0) and np.array_equal(fixed.edge_nodes(), m.edge_nodes())
    bad = m.tets.copy()
    bad[0, 4] = bad[0, 5]
    with pytest.raises(MeshError, match="tet 0"):
        TetMesh(m.points, bad)


def test_patch_quadratic_field_and_linear_field():
    """A quadratic field is reproduced exactly (its gradient at every point); a linear one gives
    one constant F on curved elements too, and — at finite strain — zero force at interior nodes."""
    m = _distorted_column()
    rng = np.random.default_rng(1)
    A, B = rng.normal(size=(3, 3)) * 0.3, rng.normal(size=(3, 3, 3)) * 0.2
    B = 0.5 * (B + B.transpose(0, 2, 1))
    u = lambda X: X @ A.T + np.einsum("ijk,nj,nk->ni", B, X, X)  # noqa: E731
    du = lambda X: A[None] + 2 * np.einsum("ijk,nk->nij", B, X)  # noqa: E731
    d = from_mesh(m, 1.0, jnp.float64)
    sup, grad = np.asarray(d.supports[0]), np.asarray(d.grads[0])
    x = m.points + u(m.points)
    F = np.einsum("qki,qkj->qij", x[sup], grad)
    Xq = quadrature_points(m)
    np.testing.assert_allclose(F, np.eye(3) + du(Xq), atol=1e-12)
    # interpolation at the quadrature points reproduces u itself
    bary, _ = tet_rule(2)
    uq = np.einsum("qk,eki->eqi", p2_shape(bary), (x - m.points)[m.tets]).reshape(-1, 3)
    np.testing.assert_allclose(uq, u(Xq), atol=1e-12)

    # linear field: constant F (isoparametric, curved LV too) and zero interior residual (straight)
    G = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    lv = lv_ellipsoid(order=2)
    for mesh in (lv, m):
        dd = from_mesh(mesh, 1.0, jnp.float64)
        Fq = np.einsum("qki,qkj->qij", (mesh.points @ G.T)[np.asarray(dd.supports[0])], np.asarray(dd.grads[0]))
        np.testing.assert_allclose(Fq, np.broadcast_to(G, Fq.shape), atol=1e-11)
    p = Params(*(jnp.asarray(v) for v in (2.0, 1.0, 0.0, 0.0)))
    f = np.asarray(internal_force(jnp.asarray(m.points @ G.T), None, p, d, False))
    interior = np.setdiff1d(np.arange(m.n_nodes), np.unique(m.boundary_faces_quadratic()))
    assert len(interior) > 0
    assert np.abs(f[interior]).max() < 1e-12 * np.abs(f).max()


# -------------------------------------------------------------- static convergence (manufactured)

_LAM, _MU, _AMP = 1.0, 1.0, 0.05
_DIR = np.array([1.0, 0.5, -0.7])


def _u_exact(X):
    return _AMP * jnp.sin(jnp.pi * X[0]) * jnp.sin(jnp.pi * X[1]) * jnp.sin(jnp.pi * X[2]) * (1 + X[0]) * jnp.asarray(_DIR)


def _piola(X):
    F = jnp.eye(3) + jax.jacfwd(_u_exact)(X)
    E = 0.5 * (F.T @ F - jnp.eye(3))
    return F @ (_LAM * jnp.trace(E) * jnp.eye(3) + 2 * _MU * E)


@dataclasses.dataclass(frozen=True)
class _NodalForces(Effect):
    """A constant nodal force vector (the consistent load ∫ b N_a of the manufactured body force)."""

    f: object = None

    def bind(self, mesh, mass, dtype):
        fj = jnp.asarray(self.f, dtype)
        return Bound("body", force=lambda x, v, t: fj, terms=[(np.arange(mesh.n_nodes)[:, None], None)])


def _static_l2_error(n: int, order: int) -> float:
    """L2 error of SVK statics on the unit cube (all faces held) for the manufactured u: body force
    b = −Div P(u) by jax, consistent load and error integrals with a degree-7 rule."""
    m = column(n, size=(1.0, 1.0, 1.0), order=order)
    bary, w = tet_rule(7)
    N = bary if order == 1 else p2_shape(bary)
    Xq = np.einsum("qk,eki->eqi", bary, m.points[m.vertex_tets])
    flat = jnp.asarray(Xq.reshape(-1, 3))
    b = np.asarray(jax.vmap(lambda X: -jnp.trace(jax.jacfwd(_piola)(X), axis1=1, axis2=2))(flat)).reshape(Xq.shape)
    vol = m.vertex_volumes()
    f = np.zeros((m.n_nodes, 3))
    np.add.at(f, m.tets, np.einsum("qa,eqi,q,e->eai", N, b, w, vol))
    held = FixedNodes(tuple(m.node_set("surface").tolist()))
    model = hf.Scene(m, [held, _NodalForces(f)], dtype="float64", damping=False).compile("symplectic")
    res = solve_static(model, Params(_LAM, _MU, 0.0, 0.0), load_steps=1, tol=1e-11)
    uh = np.einsum("qk,eki->eqi", N, (res.x - m.points)[m.tets])
    ue = np.asarray(jax.vmap(_u_exact)(flat)).reshape(Xq.shape)
    return float(np.sqrt(np.sum(np.sum((uh - ue) ** 2, axis=2) @ w * vol)))


@pytest.mark.slow
def test_static_convergence_order_p2_vs_p1():
    """L2 error of the finite-strain static problem: O(h³) for P2 (4-point rule), O(h²) for P1."""
    rate = lambda ns, e: np.polyfit(np.log(1.0 / np.asarray(ns)), np.log(e), 1)[0]  # noqa: E731
    p2 = [_static_l2_error(n, 2) for n in (2, 3, 4)]
    p1 = [_static_l2_error(n, 1) for n in (4, 8)]
    assert 2.75 < rate((2, 3, 4), p2) < 3.4, p2
    assert 1.6 < rate((4, 8), p1) < 2.3, p1
    assert p2[-1] < p1[-1]  # 729 P2 nodes beat 729 P1 nodes by far


# -------------------------------------------------------------- tangent and quadrature


def _skfem_p2_stiffness(mesh: TetMesh, lam: float, mu: float) -> np.ndarray:
    """scikit-fem's ElementTetP2 linear-elasticity stiffness in heartfem's node-major dofs."""
    import skfem
    from skfem.models.elasticity import linear_elasticity

    nv = int(mesh.vertex_tets.max()) + 1
    sk = skfem.MeshTet(mesh.points[:nv].T.copy(), mesh.vertex_tets.T.copy())
    basis = skfem.Basis(sk, skfem.ElementVector(skfem.ElementTetP2()))
    K = skfem.asm(linear_elasticity(lam, mu), basis).toarray()
    # skfem's dof of (vertex or edge, component) → heartfem's node-major dof
    ours = np.empty(K.shape[0], dtype=np.int64)
    ours[basis.nodal_dofs.T.reshape(-1)] = (3 * np.arange(nv)[:, None] + np.arange(3)).reshape(-1)
    lookup = {tuple(e): k for k, e in zip(mesh.edge_nodes(), mesh.edges())}
    mids = np.array([lookup[tuple(sorted(e))] for e in sk.edges.T])
    ours[basis.edge_dofs.T.reshape(-1)] = (3 * mids[:, None] + np.arange(3)).reshape(-1)
    out = np.zeros_like(K)
    out[np.ix_(ours, ours)] = K
    return out


def test_rest_tangent_equals_scikit_fem_p2():
    """−∂f/∂x at rest (jax.jacfwd, degree-2 rule) = scikit-fem's P2 stiffness (exact quadrature)."""
    m = _distorted_column(2)
    lam, mu = 1.7, 0.6
    K_ref = _skfem_p2_stiffness(m, lam, mu)
    K = -force_jacobian(m, Params(lam, mu, 0.0, 0.0)).toarray()
    assert np.abs(K - K_ref).max() < 1e-10 * np.abs(K_ref).max()
    # the degree-2 rule is exact for the tangent: a degree-5 rule gives the same matrix
    d5 = from_mesh(m, 1.0, jnp.float64, quadrature_degree=5)
    p = Params(*(jnp.asarray(v) for v in (lam, mu, 0.0, 0.0)))
    K5 = -assemble_sparse(element_jacobians(jnp.asarray(m.points), None, p, d5), d5.supports[0], m.n_nodes).toarray()
    assert np.abs(K5 - K_ref).max() < 1e-10 * np.abs(K_ref).max()


def test_quadrature_exactness_of_the_finite_strain_energy():
    """SVK energy of straight P2 tets is quartic in X: rules of degree 4 and 5 agree to round-off,
    the default degree-2 rule does not (its error is the O(h³)-consistent quadrature error);
    an affine deformation (constant F) is exact with every rule."""
    m = _distorted_column(2)
    rng = np.random.default_rng(3)
    p = Params(*(jnp.asarray(v) for v in (1.3, 0.8, 0.0, 0.0)))
    x = jnp.asarray(m.points + 0.15 * rng.normal(size=m.points.shape))
    G = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
    e = {k: float(elastic_energy(x, p, from_mesh(m, 1.0, jnp.float64, quadrature_degree=k))) for k in (2, 4, 5)}
    assert abs(e[4] - e[5]) < 1e-12 * abs(e[5])
    assert abs(e[2] - e[5]) > 1e-4 * abs(e[5])
    a = {k: float(elastic_energy(jnp.asarray(m.points @ G.T), p, from_mesh(m, 1.0, jnp.float64, quadrature_degree=k)))
         for k in (2, 5)}
    assert abs(a[2] - a[5]) < 1e-12 * abs(a[5])


# -------------------------------------------------------------- masses


def test_hrz_masses_positive_with_exact_total():
    lv = lv_ellipsoid(order=2)  # curved tets
    rho = 1.3
    m = lumped_masses(lv.points, lv.tets, rho)
    assert m.min() > 0
    assert abs(m.sum() - rho * lv.total_volume()) < 1e-12 * m.sum()
    M = consistent_mass(lv, rho)
    assert abs(M.sum() - rho * lv.total_volume()) < 1e-12 * m.sum()
    assert (M @ np.ones(lv.n_nodes))[lv.vertex_nodes()].min() < 0  # why row sums cannot lump P2
    Mv = consistent_mass(lv, rho, vector=True)
    assert Mv.shape == (3 * lv.n_nodes,) * 2 and abs(Mv.sum() - 3 * M.sum()) < 1e-9
    # straight tets: V/36 per vertex, 4V/27 per mid node, per tet
    one = column(1).to_quadratic()
    single = TetMesh(one.points, one.tets[:1])
    ms = lumped_masses(single.points, single.tets, 1.0)[single.tets[0]]
    V = single.total_volume()
    np.testing.assert_allclose(ms, np.r_[np.full(4, V / 36), np.full(6, 4 * V / 27)], rtol=1e-13)
    # the consistent mass of a straight tet: ∫N_a N_b, exact (scikit-fem's P2 mass)
    import skfem
    from skfem.models.poisson import mass

    sk = skfem.MeshTet(single.points[single.tets[0, :4]].T.copy(), np.arange(4)[:, None])
    Mref = skfem.asm(mass, skfem.Basis(sk, skfem.ElementTetP2())).toarray()
    Me = consistent_mass(single).toarray()[np.ix_(single.tets[0], single.tets[0])]
    np.testing.assert_allclose(np.sort(Me.ravel()), np.sort(Mref.ravel()), atol=1e-14)


# -------------------------------------------------------------- curved geometry


def test_lv_mid_edge_nodes_on_the_true_surfaces():
    for mesh in (lv_ellipsoid(order=2), lv_ellipsoid(n_trans=1, order=2)):
        for name, (rs, rl) in (("ENDO", LV_ENDO), ("EPI", LV_EPI)):
            p = mesh.points[mesh.face_set_nodes(name)]
            assert len(p) > len(np.unique(mesh.face_set(name)))  # the mid nodes are in the set
            assert np.abs((p[:, 0] ** 2 + p[:, 1] ** 2) / rs**2 + p[:, 2] ** 2 / rl**2 - 1).max() < 1e-12
        assert np.abs(mesh.points[mesh.face_set_nodes("BASE"), 2] - LV_BASE_Z).max() < 1e-12
    # the curved wall and cavity converge at O(h⁴) (chords: O(h²))
    meshes = [lv_ellipsoid(level=k, order=2) for k in (0, 1)]
    wall = [abs(m.total_volume() - LV_WALL) for m in meshes]
    cav = [abs(cavity_volume(m) - truncated_ellipsoid_volume(*LV_ENDO, LV_BASE_Z)) for m in meshes]
    assert wall[0] / wall[1] > 12 and cav[0] / cav[1] > 12
    assert abs(cavity_volume(meshes[1]) - LV_CAVITY_VOLUME) < 0.05
    # the generic conversion on the same LV, no projection: chords (error as P1's)
    chords = lv_ellipsoid().to_quadratic()
    assert abs(chords.total_volume() - lv_ellipsoid().total_volume()) < 1e-9
    # the hollow shell: mid nodes on both ellipsoids, O(h⁴) volume
    s = [abs(ellipsoid_shell(k, order=2).total_volume() - ellipsoid_shell_volume()) for k in (1, 2)]
    assert s[0] / s[1] > 12
    sh = ellipsoid_shell(1, order=2)
    q = sh.points[sh.face_set_nodes("OUTER")] / np.array([1.5, 1.0, 1.0])
    assert np.abs(np.sum(q**2, axis=1) - 1).max() < 1e-12


def _min_det_and_quality(mesh):
    """(E,) smallest det J at _p2_min_det's check points, and that over the mean det J per tet."""
    from heartfem.elements import p2_jacobians
    from heartfem.mesh import _p2_min_det

    bary, w = tet_rule(3)  # det J is cubic: exact mean
    det = _p2_min_det(mesh.points, mesh.tets)
    return det, det / (np.linalg.det(p2_jacobians(mesh.points, mesh.tets, bary)) @ w)


@pytest.mark.parametrize("case", ["sphere shell", "coarse LV"])
def test_projected_mid_nodes_stay_on_the_surface_and_no_tet_folds(case):
    """The curved boundary is carried into the body (to_quadratic's elastic interior): on meshes so
    coarse that the old fold guard pulled most boundary mid nodes back to their chords (54 of 72 on
    the 72-tet sphere shell, 96 of 192 on the 8×4×1 LV), every one stays on its surface, no tet
    folds, and the worst tet's min/mean det J is no longer ~0 (docs/p2_meshing.md)."""
    import warnings

    from heartfem.shapes import ellipsoid_projector

    if case == "sphere shell":
        lin, sets, polar = ellipsoid_shell(0, outer=(1.0, 1.0, 1.0)), {"OUTER": (1.0,) * 3, "INNER": (0.6,) * 3}, 0
        q_min = 0.4  # measured 0.454 (chords inside: 0.000, 54 pulled back)
    else:
        lin, polar = lv_ellipsoid(8, 4, 1), 2
        sets = {"ENDO": (LV_ENDO[0], LV_ENDO[0], LV_ENDO[1]), "EPI": (LV_EPI[0], LV_EPI[0], LV_EPI[1])}
        q_min = 0.1  # measured 0.114 (chords inside: 0.067, 96 pulled back)
    project = ellipsoid_projector(list(sets.values()), polar)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no mid node is moved back
        mesh = lin.to_quadratic(project)
    for name, axes in sets.items():
        mids = np.setdiff1d(mesh.face_set_nodes(name), np.unique(mesh.face_set(name)))
        q = mesh.points[mids] / np.asarray(axes)
        r = np.linalg.norm(q, axis=1)
        assert np.abs(r - 1.0).max() * max(axes) < 1e-9, name  # on the ellipsoid (to ~roundoff)
    det, quality = _min_det_and_quality(mesh)
    assert det.min() > 0 and quality.min() > q_min
    assert np.array_equal(mesh.to_linear().points, lin.points)  # the vertices never move
    # the old guard (interior mid nodes on their chords) had to give up most of the boundary
    with pytest.warns(UserWarning, match=r"to_quadratic: (54 of 72|96 of 192) projected mid-edge nodes were moved"):
        old = lin.to_quadratic(project, interior=None)
    assert _min_det_and_quality(old)[1].min() < quality.min()
    # nothing projected: chords everywhere, interior included
    assert np.allclose(lin.to_quadratic().total_volume(), lin.total_volume(), rtol=1e-12)
    with pytest.raises(MeshError, match="interior must be 'elastic' or None"):
        lin.to_quadratic(project, interior="laplace")


# -------------------------------------------------------------- I/O


@pytest.mark.parametrize("ext", [".msh", ".vtu"])
def test_meshio_tetra10_roundtrip(tmp_path, ext):
    mesh = lv_ellipsoid(order=2).with_sets(node_sets={"probe": [0, 7, 2000]})
    path = tmp_path / f"lv{ext}"
    write_mesh(path, mesh)
    import meshio

    raw = meshio.read(path)
    assert "tetra10" in [c.type for c in raw.cells] and "tetra" not in [c.type for c in raw.cells]
    back = read_mesh(path)
    assert back.order == 2 and np.array_equal(back.tets, mesh.tets)
    np.testing.assert_allclose(back.points, mesh.points, rtol=0, atol=1e-12)
    assert sorted(back.node_sets) == sorted(mesh.node_sets) and sorted(back.face_sets) == sorted(mesh.face_sets)
    for k in mesh.node_sets:
        assert np.array_equal(back.node_sets[k], mesh.node_sets[k]), k
    for k in mesh.face_sets:
        assert np.array_equal(back.face_sets[k], mesh.face_sets[k]), k
    with pytest.raises(MeshError, match="quadratic meshes are written as"):
        write_mesh(tmp_path / "lv.xdmf", mesh)


# -------------------------------------------------------------- kernel and schemes


def test_native_p2_kernel_matches_xla():
    lv = lv_ellipsoid(order=2)
    d = from_mesh(lv, 1.0, jnp.float64)
    assert d.native is None and len(d.native_groups) == 1 and d.supports[0].shape == (4 * lv.n_tets, 10)
    rng = np.random.default_rng(4)
    x = jnp.asarray(lv.points + 0.2 * rng.normal(size=lv.points.shape))
    v = jnp.asarray(rng.normal(size=lv.points.shape))
    p = Params(*(jnp.asarray(q) for q in (2.0, 1.0, 0.3, 0.2)))
    f_nat = internal_force(x, v, p, d, True)
    f_xla = internal_force(x, v, p, dataclasses.replace(d, native_groups=()), True)
    assert float(jnp.abs(f_nat - f_xla).max()) < 1e-12 * float(jnp.abs(f_xla).max())


@pytest.mark.slow
def test_p2_scene_runs_explicit_and_bdf2():
    """A P2 column under gravity, base held: symplectic, the paper's filter and BDF2 agree on a
    short run (BDF2 is a different scheme: agreement to O(Δt²) of the motion), all finite."""
    mesh = column(1, size=(1.0, 1.0, 2.0), order=2)
    th = Params(25.0, 10.0, 0.0, 0.1)
    scene = hf.Scene(mesh, (hf.FixedNodes("bottom"), hf.Gravity((0.0, 0.0, -1.0))), dtype="float64")
    dt, n = 2e-4, 200
    out = {}
    for name in ("symplectic", "semi_implicit", hf.BDF2()):
        model = scene.compile(name)
        traj = hf.simulate(model, model.initial_state(), th, dt, n, n)
        out[getattr(name, "name", name)] = np.asarray(traj.x[-1])
    ref = out["symplectic"]
    disp = np.abs(ref - mesh.points).max()
    assert np.all(np.isfinite(ref)) and disp > 1e-4
    held = mesh.node_set("bottom")
    assert len(held) == 9 and np.array_equal(ref[held], mesh.points[held])  # mid nodes of the base held too
    for k, x in out.items():
        assert np.abs(x - ref).max() < 0.05 * disp, k


def test_from_surfaces_quadratic_on_a_smooth_surface():
    """The advancing-front mesh made quadratic: with ``project="smooth"`` the ENDO/EPI mid nodes
    leave the chords for the smooth (Phong) surface through the input triangulation, which brings
    the wall volume to that of a finer model of the same heart — closer than the piecewise-flat
    input triangulation itself."""
    from identify.phantom import lv_mesh

    from heartfem.shapes import from_surfaces

    src = lv_mesh(n_circ=24, n_long=12, n_trans=2)
    surf = []
    for name in ("ENDO", "EPI"):
        f = src.face_set(name)
        used, inv = np.unique(f, return_inverse=True)
        surf.append((src.points[used], inv.reshape(f.shape)))
    fine = lv_mesh(n_circ=96, n_long=48, n_trans=2).total_volume()
    smooth = from_surfaces(*surf, n_elements=1352, order=2)
    chord = from_surfaces(*surf, n_elements=1352, order=2, project=None)
    assert smooth.order == 2 and np.array_equal(smooth.tets, chord.tets)
    # the input triangulation encloses 127,019 of 128,931 mm³, the chords 126,567; the smooth
    # surface 129,015 (with the coarse mesh's own normals it recovered only about a third)
    assert abs(smooth.total_volume() - fine) < 0.1 * abs(chord.total_volume() - fine)
    assert abs(smooth.total_volume() - fine) < 0.2 * abs(src.total_volume() - fine)
    base_z = lambda m: np.ptp(m.points[m.face_set_nodes("BASE"), 2])  # noqa: E731
    assert base_z(smooth) <= base_z(chord) + 1e-9  # the flat base and its rim stay flat
