"""The locking-free linear tet (heartfem.anp): energy consistency, patch test, jacfwd tangents, and
that it does not lock where the standard tet does (Lamé thick sphere at ν = 0.499)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import anp, laws
from heartfem.discretize import from_mesh
from heartfem.forces import elastic_energy, internal_force
from heartfem.jacobian import assemble_sparse, disc_force_jacobian, nodal_blocks
from heartfem.stepping.static import solve_static


@pytest.fixture
def box(x64, rng):
    mesh = hf.shapes.column(2, size=(2.0, 1.0, 1.0))
    X = np.asarray(mesh.points)
    x = jnp.asarray(X + 0.05 * rng.standard_normal(X.shape))
    v = jnp.asarray(0.3 * rng.standard_normal(X.shape))
    return mesh, from_mesh(mesh, 1.0, jnp.float64, formulation="anp"), x, v


LAWS = [("svk", hf.Params(1.0, 0.3, 0.2, 0.05)),
        ("neo_hookean", laws.NeoHookeanParams(mu=0.3, kappa=30.0, phi=0.1, psi=0.02))]


@pytest.mark.parametrize("name,params", LAWS)
def test_force_is_minus_the_gradient_of_the_nodal_energy(box, rng, name, params):
    mesh, disc, x, _ = box
    disc = disc.with_law(laws.get_law(name))
    f = internal_force(x, None, params, disc, False)
    dx = jnp.asarray(rng.standard_normal(x.shape)) * 1e-6
    fd = (elastic_energy(x + dx, params, disc) - elastic_energy(x - dx, params, disc)) / 2
    assert float(-jnp.sum(f * dx)) == pytest.approx(float(fd), rel=1e-6)
    # and the nodal energy is not the element energy: a non-uniform volume change is averaged
    std = from_mesh(mesh, 1.0, jnp.float64).with_law(laws.get_law(name))
    assert float(elastic_energy(x, params, disc)) < float(elastic_energy(x, params, std))  # Jensen


def test_uniform_deformation_and_rate_give_the_standard_tet(box):
    """Patch test: a homogeneous F (and Ḟ) has m_a = m_e, so the forces are the standard tet's."""
    mesh, disc, _, _ = box
    A = jnp.asarray([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, 0.01, 1.05]])
    X = jnp.asarray(mesh.points)
    x, v = X @ A.T, X @ (0.2 * A).T
    p = hf.Params(1.0, 0.3, 0.2, 0.05)
    std = from_mesh(mesh, 1.0, jnp.float64)
    f, fs = internal_force(x, v, p, disc), internal_force(x, v, p, std)
    assert np.max(np.abs(np.asarray(f - fs))) < 1e-12 * np.max(np.abs(np.asarray(fs)))


@pytest.mark.parametrize("name,params", LAWS[:1])  # the energy laws' path: the force test, Land's ANP LV Newton
def test_static_tangent_equals_jacfwd_of_the_force(box, name, params):
    mesh, disc, x, _ = box
    disc = disc.with_law(laws.get_law(name))
    K = disc_force_jacobian(disc, x, params).toarray()
    ref = jax.jacfwd(lambda y: internal_force(y, None, params, disc, False).reshape(-1))(x)
    ref = np.asarray(ref).reshape(K.shape)
    assert np.max(np.abs(K - ref)) < 1e-11 * np.max(np.abs(ref))
    # the star couples neighbours' neighbours: the standard tet's pattern is strictly smaller
    std = disc_force_jacobian(from_mesh(mesh, 1.0, jnp.float64).with_law(laws.get_law(name)), x, params)
    assert std.nnz < (np.abs(K) > 0).sum()


def test_tangent_with_velocity_tied_to_position_as_in_bdf2(box, rng):
    """BDF2's ``v = (α x + h)/Δt``: local + star blocks = jacfwd of f(x, v(x)), damper included."""
    mesh, disc, x, _ = box
    p = hf.Params(1.0, 0.3, 0.2, 0.05)
    h, a, dt = jnp.asarray(rng.standard_normal(x.shape)), 1.5, 0.01
    blocks = anp.tangent_blocks(x, p, disc, True, tie=(h, a, dt))
    K = sum(assemble_sparse(b, s, mesh.n_nodes) for s, b in blocks).toarray()
    ref = np.asarray(jax.jacfwd(lambda y: internal_force(y, (a * y + h) / dt, p, disc).reshape(-1))(x)).reshape(K.shape)
    assert np.max(np.abs(K - ref)) < 1e-11 * np.max(np.abs(ref))
    # own-node blocks (semi-implicit filter) in x and in v
    n = mesh.n_nodes
    _, _, v = None, None, jnp.asarray(rng.standard_normal(x.shape))
    for wrt, fn in (("x", lambda y: internal_force(y, v, p, disc)), ("v", lambda w: internal_force(x, w, p, disc))):
        full = np.asarray(jax.jacfwd(lambda y: fn(y).reshape(-1))(x if wrt == "x" else v)).reshape(n, 3, n, 3)
        diag = full[np.arange(n), :, np.arange(n), :]
        got = np.asarray(nodal_blocks(x, p, disc, v=v, damping=True, wrt=wrt))
        assert np.max(np.abs(got - diag)) < 1e-10 * np.max(np.abs(diag))


def test_formulation_is_checked(x64):
    mesh = hf.shapes.column(1)
    with pytest.raises(ValueError, match="unknown formulation 'fbar'"):
        from_mesh(mesh, formulation="fbar")
    with pytest.raises(ValueError, match="linear tets"):
        from_mesh(hf.shapes.column(1, order=2), formulation="anp")
    disc = from_mesh(mesh, 1.0, jnp.float64, formulation="anp").with_law(laws.get_law("clamped_svk"))
    with pytest.raises(ValueError, match="volumetric split"):
        internal_force(jnp.asarray(mesh.points), None, hf.Params(1.0, 1.0), disc, False)


def _sphere_error(formulation, nu, level=1, n_trans=2, a=1.0, b=2.0, E=1000.0, p=1.0):
    """Mean radial displacement of the inner and outer surfaces against Lamé's (small strain)."""
    mesh = hf.shapes.ellipsoid_shell(level, outer=(b, b, b), inner_ratio=a / b, n_trans=n_trans)
    X = mesh.points
    effects = [hf.Pressure("INNER", (0.0,), (p,))]
    for ax in range(3):  # the six outer axis points move along their axis only
        for sgn in (1.0, -1.0):
            target = np.zeros(3)
            target[ax] = sgn * b
            i = int(np.argmin(np.linalg.norm(X - target, axis=1)))
            effects.append(hf.FixedNodes([i], components=tuple(c for c in range(3) if c != ax)))
    model = hf.Scene(mesh, tuple(effects), damping=False, dtype="float64", formulation=formulation).compile()
    lam, mu = hf.lame_from_young(E, nu)
    res = solve_static(model, hf.Params(lam, mu), load_steps=1)
    u = res.x - X
    ur = (u * X).sum(1) / np.linalg.norm(X, axis=1)

    def exact(r):
        return p * a**3 / (b**3 - a**3) * ((1 - 2 * nu) * r / E + (1 + nu) * b**3 / (2 * E * r**2))

    return {s: ur[mesh.node_set(s)].mean() / exact(r) - 1 for s, r in (("INNER", a), ("OUTER", b))}


def test_thick_sphere_near_incompressibility_does_not_lock(x64):
    """Lamé's thick sphere on one coarse mesh (2 tets through the wall): from ν = 0.3 to 0.4999 the
    standard linear tet's error grows from −9 % to −79 % (it locks), the nodal average's stays at
    the mesh's own −8 … −15 % (measured)."""
    std = _sphere_error("standard", 0.4999)
    soft, hard = _sphere_error("anp", 0.3), _sphere_error("anp", 0.4999)
    assert std["OUTER"] < -0.6
    for s in ("INNER", "OUTER"):
        assert abs(hard[s]) < 0.2
        assert abs(hard[s]) < 2.0 * abs(soft[s])

