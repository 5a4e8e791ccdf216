"""identify.projector: agreement with the phantom's renderer, mass conservation, gradients, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heartfem.mesh import cavity_volume
from heartfem.stepping import window_weights
from identify.phantom import linear_view, lv_mesh, rotation_to
from identify.projector import Activity, Projector, ProjectorError, crop_grid, tet_subdivision, triangle_subdivision
from identify.spect import Grid, expected_counts, render_frame

CPM = 500.0


def _placed(mesh, axis=(1.0, 0.6, -0.8), roll=20.0, center=(3.0, -2.0, 5.0)):
    """The mesh's rest points rotated off the grid axes and shifted (the phantom's placement)."""
    R = rotation_to(axis, roll)
    return np.asarray(mesh.points) @ R.T + np.asarray(center)


def _grid_around(x, voxel, margin):
    lo, hi = x.min(axis=0), x.max(axis=0)
    n = np.ceil((hi - lo + 2 * margin) / voxel).astype(int)
    return Grid.centered(tuple(n), voxel, 0.5 * (lo + hi))


def _uptake(mesh, seed=0):
    return np.where(np.random.default_rng(seed).random(mesh.n_tets) < 0.2, 0.4, 1.0)


def _reference(mesh, x, grid, uptake, blood, background, fwhm, supersample=3):
    view, per = linear_view(mesh)
    act = render_frame(view.tets, x, view.face_set("ENDO"), grid, uptake=np.repeat(uptake, per), blood=blood,
                       background=background, fwhm=fwhm, supersample=supersample)
    return expected_counts(act, grid, CPM)


def _wobble(x, amp=1.5):
    """A smooth, non-affine deformation [mm] (a stand-in for a gate of the beat)."""
    c = x.mean(axis=0)
    r = x - c
    return x + amp * np.stack([np.sin(r[:, 1] / 17.0), np.cos(r[:, 2] / 23.0) - 1.0, np.sin(r[:, 0] / 19.0)], -1) \
        - 0.04 * r * (r[:, 2:3] / 60.0)


# --------------------------------------------------------------------------------------------
# agreement with identify.spect.render_frame → expected_counts
# --------------------------------------------------------------------------------------------


def _oblique_grid(x, voxel, margin, axis=(0.3, -0.2, 1.0), roll=15.0):
    """A grid whose index axes are rotated off the world axes (Grid.direction), about the heart."""
    D = rotation_to(axis, roll)
    xi = x @ D  # coordinates along the grid's axes
    lo, hi = xi.min(axis=0), xi.max(axis=0)
    n = np.ceil((hi - lo + 2 * margin) / voxel).astype(int)
    origin = D @ (0.5 * (lo + hi) - 0.5 * (n - 1) * voxel)
    return Grid(tuple(n), (voxel,) * 3, tuple(origin), tuple(map(tuple, D)))


@pytest.mark.filterwarnings("ignore:to_quadratic")
@pytest.mark.parametrize("oblique", [False, True], ids=["aligned-grid", "oblique-grid"])
def test_agrees_with_renderer_at_clinical_settings(oblique):
    """The phantom's default mesh (P2, 12 × 6 × 2), placed off-axis and deformed, 6.4 mm voxels,
    FWHM 10 mm, a 0.4 defect: max |projector − render_frame| < 1 % of the peak counts.

    Measured (docs/projector.md): 0.33 % against render_frame's default on the aligned grid;
    against render_frame at supersample 6 (closer to its continuum model) 0.15 % and 0.33 %. The
    default's own sampling error across its ray columns reaches 0.9 % for some orientations of
    the heart to the grid (then the projector is the closer of the two to the continuum), so the
    oblique grid is compared with supersample 6 only."""
    mesh = lv_mesh(n_circ=12, n_long=6, n_trans=2, order=2)
    x = _wobble(_placed(mesh))
    grid = _oblique_grid(x, 6.4, 20.0) if oblique else _grid_around(x, 6.4, 20.0)
    u = _uptake(mesh)
    pr = Projector(mesh, grid, fwhm=10.0)
    assert pr.oversample == 3  # render_frame's fine grid
    c = np.asarray(pr(jnp.asarray(x, jnp.float32), Activity.make(u, 0.15, 0.1, 10.0, CPM)))
    fine = _reference(mesh, x, grid, u, 0.15, 0.1, 10.0, supersample=6)
    err6 = np.abs(c - fine).max() / fine.max()
    print(f"clinical ({'oblique' if oblique else 'aligned'}): max error {100 * err6:.3f} % of peak vs supersample 6; "
          f"totals {c.sum() / fine.sum() - 1:+.1e}")
    assert err6 < 0.006
    assert abs(c.sum() / fine.sum() - 1) < 2e-3
    if not oblique:
        ref = _reference(mesh, x, grid, u, 0.15, 0.1, 10.0)
        err = np.abs(c - ref).max() / ref.max()
        print(f"clinical: max error {100 * err:.3f} % of peak vs render_frame's default")
        assert err < 0.01


def test_agrees_with_renderer_at_finer_settings():
    """A coarse linear LV (large tets) at 3.2 mm voxels, FWHM 6 mm and a brighter blood pool:
    < 1 % of the peak against render_frame at supersample 6 (measured 0.53 %; against its default
    supersample 3: 0.87 %, of which 0.85 % is render_frame's own sampling error across columns)."""
    mesh = lv_mesh(n_circ=12, n_long=6, n_trans=2, order=1)
    x = _wobble(_placed(mesh, axis=(0.0, 1.0, 0.3), roll=0.0))
    grid = _grid_around(x, 3.2, 12.0)
    u = _uptake(mesh, 1)
    ref = _reference(mesh, x, grid, u, 0.3, 0.1, 6.0, supersample=6)
    pr = Projector(mesh, grid, fwhm=6.0)
    c = np.asarray(pr(jnp.asarray(x, jnp.float32), Activity.make(u, 0.3, 0.1, 6.0, CPM)))
    err = np.abs(c - ref).max() / ref.max()
    print(f"finer: max error {100 * err:.3f} % of peak, {sum(pr.n_points)} points, subdivision {pr.subdivision}")
    assert err < 0.01


def test_reproduces_a_phantom_study_from_its_truth():
    """make_phantom's noise-free study (a small quasi-static LV with a 0.4 defect, 4 gates, the
    default scanner at 24³): the projector on the stored truth (its linear mesh, per-frame
    positions, uptake and the scanner's settings) gives the stored expected counts to < 1 % of the
    peak in every gate (measured 0.18–0.36 %)."""
    from identify.config import PhantomConfig
    from identify.phantom import make_phantom

    cfg = PhantomConfig(geometry={"n_circ": 8, "n_long": 4, "n_trans": 1, "order": 1},
                        material={"lam": 0.01, "mu": 1.6e-3, "phi": 1.0e-3, "psi": 1.0e-4},
                        cycle={"frames": 4, "dynamics": "quasistatic", "substeps": 2, "average": False, "load": "suction"},
                        scanner={"matrix": 24, "noise": False}, uptake={"defect": {"factor": 0.4}})
    study = make_phantom(cfg)
    truth = study.truth
    fwhm = study.meta["fwhm_mm"]
    pr = Projector(truth.mesh(), study.grid, fwhm=fwhm)
    act = Activity.make(truth.uptake, cfg.uptake.blood, cfg.uptake.background, fwhm, study.meta["counts_per_ml"])
    c = np.asarray(pr.frames(jnp.asarray(truth.x, jnp.float32), act))
    ref = np.asarray(truth.expected, np.float64)
    err = np.abs(c - ref).max(axis=(1, 2, 3)) / ref.max()
    print("phantom study: max error per gate [% of peak]", np.round(100 * err, 3).tolist())
    assert np.all(err < 0.01)
    np.testing.assert_allclose(c.sum(axis=(1, 2, 3)), ref.sum(axis=(1, 2, 3)), rtol=2e-3)


# --------------------------------------------------------------------------------------------
# small problems (float64): totals, gradients, gates
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    mesh = lv_mesh((12.0, 24.0), (18.0, 30.0), 6.0, n_circ=6, n_long=3, n_trans=1)
    x = _placed(mesh)
    grid = _grid_around(x, 6.4, 22.0)
    return mesh, x, grid, Projector(mesh, grid, fwhm=10.0)


def _act(mesh, **kw):
    p = dict(uptake=_uptake(mesh, 2), blood=0.25, background=0.1, fwhm=10.0, counts_per_ml=CPM)
    p.update(kw)
    return Activity.make(**p)


def test_quadrature_rules_are_partitions():
    """The static rules integrate 1 and x exactly (equal weights, the centroid of the reference cell)."""
    for n in (1, 2, 3):
        for rule in (1, 4):
            b = tet_subdivision(n, rule)
            assert b.shape == (rule * n**3, 4) and np.all(b > 0)
            np.testing.assert_allclose(b.mean(axis=0), 0.25, atol=1e-14)
    for m in (1, 2, 5):
        t = triangle_subdivision(m)
        assert t.shape == (m * m, 3)
        np.testing.assert_allclose(t.mean(axis=0), 1 / 3, atol=1e-14)


def test_mass_conservation(small, x64):
    """Σ counts = (cpm / 1000) · ∫ activity: bg · grid volume + Σ (u_e − bg) V_e + (b − bg) V_cav,
    with V_cav from heartfem's divergence-theorem cavity volume, at rest and deformed."""
    mesh, x0, grid, pr = small
    act = _act(mesh)
    for x in (x0, _wobble(x0, 2.0)):
        c = np.asarray(pr(x, act))
        P = x[np.asarray(mesh.tets)]
        vol = np.abs(np.einsum("ei,ei->e", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))) / 6
        vcav = cavity_volume(mesh, "ENDO", points=x)
        bg = 0.1
        integral = bg * grid.voxel_volume * np.prod(grid.shape) + np.sum((np.asarray(act.uptake) - bg) * vol) \
            + (0.25 - bg) * vcav
        np.testing.assert_allclose(c.sum(), CPM / 1000.0 * integral, rtol=1e-10)


def test_gradient_positions_finite_differences(small, x64):
    """d/dε of a weighted sum of the counts along a random smooth displacement = central differences."""
    mesh, x0, grid, pr = small
    act = _act(mesh)
    rng = np.random.default_rng(3)
    w = jnp.asarray(rng.random(grid.shape))
    dx = _wobble(x0, 1.0) - x0 + 0.3 * rng.standard_normal(x0.shape)
    x = jnp.asarray(_wobble(x0, 1.0))
    loss = lambda y: jnp.sum(w * pr(y, act))  # noqa: E731
    g = jax.grad(loss)(x)
    ana = float(jnp.sum(g * dx))
    h = 1e-4
    fd = (float(loss(x + h * dx)) - float(loss(x - h * dx))) / (2 * h)
    assert np.isfinite(ana) and abs(ana) > 0
    assert abs(ana - fd) <= 1e-4 * abs(fd), (ana, fd)
    # forward mode agrees with reverse mode
    _, jv = jax.jvp(loss, (x,), (jnp.asarray(dx),))
    np.testing.assert_allclose(float(jv), ana, rtol=1e-9)


@pytest.mark.parametrize("name", ["uptake", "blood", "background", "fwhm", "counts_per_ml"])
def test_gradient_parameters_finite_differences(small, x64, name):
    mesh, x0, grid, pr = small
    act = _act(mesh)
    rng = np.random.default_rng(4)
    w = jnp.asarray(rng.random(grid.shape))
    x = jnp.asarray(_wobble(x0, 1.0))
    loss = lambda a: jnp.sum(w * pr(x, a))  # noqa: E731
    g = getattr(jax.grad(loss)(act), name)
    base = getattr(act, name)
    d = jnp.asarray(rng.standard_normal(np.shape(base)))
    ana = float(jnp.sum(g * d))
    h = 1e-4 * (10.0 if name == "fwhm" else 1.0)
    shifted = lambda s: dataclasses.replace(act, **{name: base + s * d})  # noqa: E731
    fd = (float(loss(shifted(h))) - float(loss(shifted(-h)))) / (2 * h)
    assert abs(ana) > 0
    assert abs(ana - fd) <= 1e-6 * abs(fd) + 1e-9, (name, ana, fd)


def test_gates_and_no_recompilation(small, x64):
    """gated(xs, W) = W · frames(xs) (the image is linear in the masses); frames = one gate at a
    time; new parameter values reuse the compiled function."""
    mesh, x0, grid, pr = small
    act = _act(mesh)
    xs = np.stack([_wobble(x0, a) for a in (0.0, 1.0, 2.0)])
    W = window_weights([0.0, 0.5, 1.0], [0.0, 0.25], [0.5, 1.0])
    frames = np.asarray(pr.frames(xs, act))
    np.testing.assert_allclose(frames[1], np.asarray(pr(xs[1], act)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(pr.gated(xs, W, act)), np.einsum("gt,txyz->gxyz", W, frames), rtol=1e-10)
    n0 = pr._one._cache_size()
    pr(xs[0], _act(mesh, blood=0.4, fwhm=12.0, uptake=np.full(mesh.n_tets, 0.7)))
    pr(xs[2], _act(mesh, background=0.05))
    assert pr._one._cache_size() == n0


def test_cropped_grid_equals_the_full_grid_cut(small, x64):
    """crop_grid: the projector on a crop (margin 2.5 FWHM) = the full grid's counts cut to it;
    outside the crop the full grid holds only the background."""
    mesh, x0, grid, pr = small
    act = _act(mesh)
    x = _wobble(x0, 1.0)
    big = Grid(tuple(n + 6 for n in grid.shape), grid.spacing, tuple(grid.to_world([-3.0, -3.0, -3.0])))
    sub, sl = crop_grid(big, x, 25.0)
    assert sub.same_as(crop_grid(big, x, 25.0)[0]) and sub.shape[0] < big.shape[0]
    cropped = np.asarray(Projector(mesh, sub, fwhm=10.0)(x, act))
    whole = np.asarray(Projector(mesh, big, fwhm=10.0)(x, act))
    np.testing.assert_allclose(cropped, whole[sl], rtol=1e-7)
    outside = whole.copy()
    outside[sl] = np.nan
    bg = 0.1 * CPM * grid.voxel_volume / 1000.0
    np.testing.assert_allclose(outside[np.isfinite(outside)], bg, rtol=1e-7)


def test_malformed_input_refused(small):
    mesh, x0, grid, pr = small
    act = _act(mesh)
    with pytest.raises(ProjectorError, match=r"shape \(N, 3\) with N = %d" % len(x0)):
        pr(x0[:-1], act)
    with pytest.raises(ProjectorError, match=r"\(T, N, 3\)"):
        pr.frames(x0, act)
    bad = x0.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ProjectorError, match="non-finite.*node 7"):
        pr(bad, act)
    with pytest.raises(ProjectorError, match="does not contain the heart"):
        pr(x0 + np.array([0.0, 0.0, 80.0]), act)
    with pytest.raises(ProjectorError, match="fwhm must be > 0"):
        pr(x0, _act(mesh, fwhm=-2.0))
    with pytest.raises(ProjectorError, match="fwhm must be a positive"):
        Projector(mesh, grid, fwhm=-1.0)
    with pytest.raises(ProjectorError, match=r"one value per tet of the mesh \(%d,\)" % mesh.n_tets):
        pr(x0, _act(mesh, uptake=np.ones(mesh.n_tets + 1)))
    with pytest.raises(ProjectorError, match=r"weights must have shape \(G, T\)"):
        pr.gated(np.stack([x0, x0]), np.ones((2, 3)) / 3, act)
