"""The native per-element kernel of quadratic tets (heartfem.discretize.NativeP2): its layout
reproduces the group's gradients, its force equals the pure-JAX reference to rounding (float32
and float64, with and without damping, both assemblies, serial and threaded, curved tets, other
rules), and derivatives through it are the reference's."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heartfem import forces
from heartfem.discretize import NativeGroup, NativeP2, QuadratureGroup, discretize, from_mesh, lumped_masses
from heartfem.elements import P2_EDGES, p2_shape_grad
from heartfem.forces import internal_force
from heartfem.laws import Params
from heartfem.shapes import lv_ellipsoid

pytestmark = pytest.mark.skipif(not forces.use_native(), reason="native kernel unavailable (no C++ compiler)")

TH = (2.0, 1.0, 0.3, 0.2)


@pytest.fixture(scope="module")
def lv():
    return lv_ellipsoid(n_circ=10, n_long=6, n_trans=1, order=2)  # 330 quadratic tets, curved walls


def _small_lv():
    """36 quadratic tets: coarse for the LV's curvature, so some mid nodes go back toward their
    chords (shapes warns), the others stay on the ellipsoids."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "to_quadratic: .* moved back", UserWarning)
        return lv_ellipsoid(n_circ=4, n_long=2, n_trans=1, order=2)


def _curved(mesh) -> bool:
    """Some mid-edge node off its chord's midpoint."""
    X = mesh.points[mesh.tets]
    mid = 0.5 * (X[:, P2_EDGES[:, 0]] + X[:, P2_EDGES[:, 1]])
    return float(np.abs(X[:, 4:] - mid).max()) > 1e-3 * mesh.min_edge_length()


def _state(mesh, dtype, seed=4):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(mesh.points + 0.2 * rng.normal(size=mesh.points.shape), dtype)
    v = jnp.asarray(rng.normal(size=mesh.points.shape), dtype)
    return x, v, Params(*(jnp.asarray(q, dtype) for q in TH))


def _force(native: bool, min_parallel=None):
    """internal_force jitted afresh: use_native and the thread threshold are read at trace time."""
    forces.use_native(native)
    was = forces._NATIVE_MIN_PARALLEL
    if min_parallel is not None:
        forces._NATIVE_MIN_PARALLEL = min_parallel
    try:
        return jax.jit(lambda x, v, p, d, damping: internal_force(x, v, p, d, damping), static_argnums=4).lower
    finally:
        forces.use_native(True)
        forces._NATIVE_MIN_PARALLEL = was


def _call(native, x, v, p, d, damping, min_parallel=None):
    return _force(native, min_parallel)(x, v, p, d, damping).compile()(x, v, p, d)


def test_layout_reproduces_the_group_gradients(x64, lv):
    """J⁻¹ per point with the rule's ∂N/∂ξ gives back every stored ∇N; the CSR incidence lists
    each (element, slot) exactly once under its node."""
    d = from_mesh(lv, 1.0, jnp.float64)
    (nat,) = d.native_groups
    assert isinstance(nat, NativeP2) and d.native is None
    E = lv.n_tets
    n = nat.bary.shape[0]
    assert n == 4 and nat.tets.shape == (10, E) and nat.jinv.shape == (n, 9, E) and nat.wt.shape == (n, E)
    dN = p2_shape_grad(np.asarray(nat.bary))  # (n,10,3)
    Ji = np.asarray(nat.jinv).reshape(n, 3, 3, E)  # [q, j, m, e]
    grad = np.einsum("qkj,qjme->eqkm", dN, Ji).reshape(E * n, 10, 3)
    np.testing.assert_allclose(grad, np.asarray(d.grads[0]), rtol=0, atol=1e-12 * np.abs(grad).max())
    np.testing.assert_array_equal(np.asarray(nat.wt).T.reshape(-1), np.asarray(d.weights[0]))
    ptr, idx = np.asarray(nat.inc_ptr), np.asarray(nat.inc_idx)
    assert np.array_equal(np.sort(idx), np.arange(10 * E))
    node_of = np.repeat(np.arange(lv.n_nodes), np.diff(ptr))
    assert np.array_equal(np.asarray(nat.tets).reshape(-1)[idx], node_of)


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 2e-5), (jnp.float64, 1e-12)])
@pytest.mark.parametrize("damping", [True, False])
def test_native_p2_force_equals_reference(x64, lv, dtype, tol, damping):
    """Both assemblies, serial and on the thread pool, against use_native(False), to rounding."""
    assert _curved(lv)
    d = from_mesh(lv, 1.0, dtype)
    x, v, p = _state(lv, dtype)
    ref = _call(False, x, v, p, d, damping)
    scale = float(jnp.abs(ref).max())
    (nat,) = d.native_groups
    assert nat.jinv.dtype == jnp.dtype(dtype)
    for assembly in ("gather", "scatter"):
        dd = dataclasses.replace(d, native_groups=(dataclasses.replace(nat, assembly=assembly),))
        for min_parallel in (None, 1):
            f = _call(True, x, v, p, dd, damping, min_parallel)
            assert f.dtype == jnp.dtype(dtype)
            err = float(jnp.abs(f - ref).max())
            assert err <= tol * scale, (assembly, min_parallel, err / scale)


def test_other_rules_and_fallback(x64):
    """A degree-4 rule (27 points a tet) runs on the element kernel too; a K = 10 group that is not
    of the P2 form, and p2_kernel="slots", take the K-slot kernel; a float64 discretization cast
    to float32 casts the element layout."""
    mesh = _small_lv()
    d = from_mesh(mesh, 1.0, jnp.float64, quadrature_degree=4)
    (nat,) = d.native_groups
    assert isinstance(nat, NativeP2) and nat.bary.shape == (27, 4)
    x, v, p = _state(mesh, jnp.float64)
    ref = _call(False, x, v, p, d, True)
    assert float(jnp.abs(_call(True, x, v, p, d, True) - ref).max()) <= 1e-12 * float(jnp.abs(ref).max())

    from heartfem.discretize import p2_group

    g = p2_group(mesh.points, mesh.tets)
    m = lumped_masses(mesh.points, mesh.tets, 1.0)
    assert isinstance(discretize([g], m, p2_kernel="slots").native_groups[0], NativeGroup)
    bent = QuadratureGroup(g.support, g.grad * (1 + 0.01 * np.random.default_rng(0).random(g.grad.shape)), g.weight)
    assert isinstance(discretize([bent], m).native_groups[0], NativeGroup)

    d32 = from_mesh(mesh, 1.0, jnp.float64).astype(jnp.float32)
    (n32,) = d32.native_groups
    assert isinstance(n32, NativeP2) and all(a.dtype == jnp.float32 for a in (n32.jinv, n32.wt, n32.bary, n32.grad))


def test_derivatives_through_the_native_p2_primal_are_the_reference(x64):
    """jacfwd in x, jvp in (x, v, θ) and vmap over θ with the native primal equal the pure-JAX
    ones (the custom_jvp tangent is the reference); the jvp's primal is the native force."""
    mesh = _small_lv()
    assert _curved(mesh)
    d = from_mesh(mesh, 1.0, jnp.float64)
    assert isinstance(d.native_groups[0], NativeP2)
    x, v, p = _state(mesh, jnp.float64, seed=7)
    rng = np.random.default_rng(8)
    dx, dv = (jnp.asarray(rng.normal(size=x.shape)) for _ in range(2))
    dp = Params(*(jnp.asarray(q) for q in (0.1, -0.2, 0.3, 0.05)))
    ps = Params(*(jnp.asarray([q, 1.5 * q]) for q in TH))
    out = {}
    for native in (True, False):
        forces.use_native(native)
        try:
            f = lambda x, v, p: internal_force(x, v, p, d, True)  # noqa: E731
            out[native] = (
                jax.jit(jax.jacfwd(f))(x, v, p),
                jax.jit(lambda *a: jax.jvp(f, a[:3], a[3:]))(x, v, p, dx, dv, dp),
                jax.jit(jax.vmap(f, in_axes=(None, None, 0)))(x, v, ps),
            )
        finally:
            forces.use_native(True)
    (J1, (f1, t1), b1), (J0, (f0, t0), b0) = out[True], out[False]
    scale = float(jnp.abs(J0).max())
    assert float(jnp.abs(J1 - J0).max()) <= 1e-12 * scale
    assert float(jnp.abs(t1 - t0).max()) <= 1e-12 * float(jnp.abs(t0).max())
    assert float(jnp.abs(f1 - f0).max()) <= 1e-12 * float(jnp.abs(f0).max())
    assert float(jnp.abs(b1 - b0).max()) <= 1e-12 * float(jnp.abs(b0).max())
    assert float(jnp.abs(b1[1] - b1[0]).max()) > 0.1 * float(jnp.abs(b1[0]).max())  # θ did change the force


def test_bench_p2_pair_records_shortened(monkeypatch):
    """experiments/bench_p2 shortened (tiny LVs, one thread setting, 2 steps): one record per
    kernel and measure, the P2 ones on 4 points a tet with ns/element-step = 4 × ns/point-step,
    and P2 ÷ P1 ratios per point for every P2 kernel."""
    from experiments import bench_p2

    monkeypatch.setattr(bench_p2, "THREADS", ("serial",))
    monkeypatch.setattr(bench_p2, "_lv", lambda level, order: lv_ellipsoid(n_circ=10, n_long=6, n_trans=1, order=order))
    recs = bench_p2._bench_pair(0, "float32", steps=2, repeats=1, log=lambda *a: None)
    assert sorted((r["kernel"], r["mode"]) for r in recs) == sorted((k, m) for k in bench_p2.VARIANTS
                                                                     for m in ("step", "force"))
    for r in recs:
        assert r["us_per_step"] > 0 and r["n_points"] == r["n_tets"] * (4 if r["order"] == 2 else 1)
        assert np.isclose(r["ns_per_element_step"], r["ns_per_point_step"] * r["n_points"] / r["n_tets"])
    ratios = bench_p2._ratios(recs)
    assert sorted((r["kernel"], r["mode"]) for r in ratios) == sorted((k, m) for k in bench_p2.VARIANTS[1:]
                                                                       for m in ("step", "force"))
