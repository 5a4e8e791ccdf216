"""identify.observe / identify.fit / identify.job: recovery, derivatives, uncertainty, refusals."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from identify.fit import NAMES, Problem, adam, laplace, lbfgs, levenberg_marquardt
from identify.config import FitConfig, FitConfigError, load_fit_config
from identify.formats import write_study
from identify.job import run_fit
from identify.observe import CycleModel, CycleSpec, Observation, check_gates, correlation_inflation, residual_function
from identify.observe import residuals as model_residuals
from identify.phantom import lv_mesh
from identify.spect import Grid, Study, StudyError

jax.config.update("jax_enable_x64", True)

TRUTH = np.array([0.01, 1.6e-3, 1.0e-3, 1.0e-4])
SPEC = CycleSpec(frames=8, substeps=2, load="suction", average=False, p_sys=1.5e-4, tol=1e-10)


@pytest.fixture(scope="module")
def small():
    """A coarse LV (396 tets) through an 8-gate cycle, its residual function and its own motion."""
    model = CycleModel(lv_mesh(n_circ=12, n_long=6, n_trans=1), SPEC)
    x = np.asarray(model.positions(hf.Params(*TRUTH)))
    return model, residual_function(model), x


def _noisy(model, x, sigma, seed):
    obs = Observation.from_positions(model, x)
    rng = np.random.default_rng(seed)
    return Observation(obs.frames, obs.endo + rng.normal(0.0, sigma, obs.endo.shape),
                       obs.epi + rng.normal(0.0, sigma, obs.epi.shape), obs.weights)


@pytest.mark.slow
def test_every_parameter_moves_the_surfaces(small):
    model, fn, x = small
    obs = Observation.from_positions(model, x)
    r, J = Problem(fn, obs).rj(np.log(TRUTH))
    assert np.abs(r).max() < 1e-6  # the model sees its own motion
    sens = np.sqrt((J**2).mean(axis=0))
    assert np.all(sens > 1e-3 * sens.max()), dict(zip(NAMES, sens))


def test_noise_free_recovery_within_one_percent_from_factor_three_guesses(small):
    model, fn, x = small
    problem = Problem(fn, Observation.from_positions(model, x))
    for signs in ([1, -1, 1, -1], [-1, 1, -1, 1]):
        z0 = np.log(TRUTH) + math.log(3.0) * np.array(signs)
        res = levenberg_marquardt(problem, z0, max_iter=40)
        assert res.converged, res.reason
        assert np.all(np.abs(res.theta / TRUTH - 1) < 0.01), (signs, res.theta / TRUTH, res.reason)


def test_residual_jacobian_and_gradient_match_finite_differences(small):
    model, fn, x = small
    obs = Observation.from_positions(model, x)
    problem = Problem(fn, obs)
    z = np.log(TRUTH) + np.array([0.2, -0.1, 0.3, -0.2])
    r, J = problem.rj(z)
    h = 1e-5
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        fd = (problem.rj(z + e)[0] - problem.rj(z - e)[0]) / (2 * h)  # one compiled function
        assert np.abs(fd - J[:, k]).max() < 1e-5 * np.abs(J[:, k]).max(), NAMES[k]
    g = np.asarray(jax.grad(problem.loss)(jnp.asarray(z)))
    assert np.allclose(g, J.T @ r, rtol=1e-10)


def test_laplace_intervals_shrink_with_noise_and_cover(small):
    model, fn, x = small
    widths = {}
    for sigma in (0.2, 0.05):
        obs = _noisy(model, x, sigma, seed=7)
        res = levenberg_marquardt(Problem(fn, obs), np.log(TRUTH), max_iter=8)
        u = laplace(res.z, res.r, res.J)
        widths[sigma] = np.array([math.log(u.ci95[k][1] / u.ci95[k][0]) for k in NAMES])
        assert 0.3 * sigma < u.sigma < 1.5 * sigma  # moving vertices moves the surface by less than σ
        assert all(u.identifiable.values())
        lo = np.array([u.ci95[k][0] for k in NAMES])
        hi = np.array([u.ci95[k][1] for k in NAMES])
        # independent noise: the Laplace intervals are honest here (4 of 4 is likely, 3 allowed)
        assert ((lo <= TRUTH) & (TRUTH <= hi)).sum() >= 3
    ratio = widths[0.05] / widths[0.2]
    assert np.all((ratio > 0.15) & (ratio < 0.4)), ratio  # ∝ σ: a quarter


def test_no_dynamics_makes_the_dampers_unidentifiable():
    model = CycleModel(lv_mesh(n_circ=12, n_long=6, n_trans=1),
                       CycleSpec(frames=8, substeps=2, load="suction", average=False, p_sys=1.5e-4, dynamics="quasistatic"))
    x = np.asarray(model.positions(hf.Params(*TRUTH)))
    obs = _noisy(model, x, 0.02, seed=3)
    problem = Problem(residual_function(model), obs)
    res = levenberg_marquardt(problem, np.log(TRUTH * [1.2, 0.9, 1.0, 1.0]), max_iter=20)
    u = laplace(res.z, res.r, res.J)
    assert u.identifiable == {"lam": True, "mu": True, "phi": False, "psi": False}
    assert all(math.isnan(b) for k in ("phi", "psi") for b in u.ci95[k])
    text = " ".join(u.statements)
    assert "φ is not identifiable" in text and "ψ is not identifiable" in text
    # what the data do determine is still found (a rough observed surface biases the distance a
    # little: by far less than the factor-10 unidentified band)
    assert np.all(np.abs(res.theta[:2] / TRUTH[:2] - 1) < 0.05), res.theta[:2] / TRUTH[:2]


def test_laplace_matches_linear_least_squares():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(200, 3))
    z_true = np.array([0.5, -1.0, 2.0])
    r = A @ z_true + rng.normal(0, 0.3, 200)
    z = np.linalg.lstsq(A, r, rcond=None)[0]
    res = A @ z - r
    u = laplace(z, res, A, names=("a", "b", "c"))
    s2 = res @ res / (200 - 3)
    assert np.allclose(u.se, np.sqrt(np.diag(s2 * np.linalg.inv(A.T @ A))), rtol=1e-10)
    assert u.cond >= 1.0 and abs(np.linalg.norm(u.weakest) - 1) < 1e-12
    # two copies of one column: the split is unidentifiable and said so
    B = np.column_stack([A[:, 0], A[:, 0], A[:, 1]])
    u2 = laplace(np.zeros(3), res, B, names=("a", "b", "c"))
    assert not u2.identifiable["a"] and not u2.identifiable["b"] and u2.identifiable["c"]
    assert math.isinf(u2.cond) or u2.cond > 1e12


def _rosenbrock(z, data=None):
    return jnp.stack([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0]])


@pytest.mark.parametrize("method", ["lm", "lbfgs", "adam"])
def test_optimisers_find_the_rosenbrock_minimum(method):
    problem = Problem(_rosenbrock)
    z0 = np.array([-1.2, 1.0])
    if method == "lm":
        res = levenberg_marquardt(problem, z0, max_iter=100, stat_tol=None)
        tol = 1e-8
    elif method == "lbfgs":
        res = lbfgs(problem, z0, max_iter=200, gtol=1e-12)
        tol = 1e-5
    else:
        res = adam(problem, z0, learning_rate=0.05, max_iter=3000, gtol=1e-10)
        tol = 2e-2
    assert np.abs(res.z - 1.0).max() < tol, (method, res.z, res.reason)
    assert res.reason and res.history[-1] <= res.history[0]


def test_gates_and_studies_are_checked(tmp_path):
    assert check_gates(np.arange(16) / 16, 1.0, "s") == (16, 1.0)
    with pytest.raises(StudyError, match=r"frame missing between frame 4 \(t = 0.25 s\) and frame 5"):
        check_gates(np.delete(np.arange(16) / 16, 5), 1.0, "s")
    with pytest.raises(StudyError, match="do not fill the R–R interval"):
        check_gates(np.arange(15) / 16, 1.0, "s")
    grid = Grid.centered((8, 8, 8), 4.0)
    img = np.ones((4, 8, 8, 8), np.float32)
    with pytest.raises(StudyError, match="non-finite"):
        bad = img.copy()
        bad[2, 1, 1, 1] = np.nan
        Study(bad, grid, np.arange(4) / 4)
    with pytest.raises(StudyError, match="voxel shape"):
        Study(img[:, :7], grid, np.arange(4) / 4)
    # the job refuses a study file with a missing gate before any work on it
    path = tmp_path / "gap.h5"
    write_study(path, Study(img, grid, np.array([0.0, 0.25, 0.75, 1.0]) * 0.8, meta={"rr_s": 1.0, "fwhm_mm": 10.0}))
    with pytest.raises(StudyError, match="frame missing between frame 1"):
        run_fit(FitConfig(study={"file": str(path)}), log=None)


def test_fit_config_errors_name_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[fit]\nmethd = 'lm'\n")
    with pytest.raises(FitConfigError, match=r"bad.toml: fit.methd: unknown key 'methd'; did you mean 'method'"):
        load_fit_config(p)
    p.write_text("[fit]\nstarts = 0\n")
    with pytest.raises(FitConfigError, match=r"fit.starts"):
        load_fit_config(p)
    p.write_text("[forward]\nwaveform_phase = [0.0, 1.0]\n")
    with pytest.raises(FitConfigError, match="waveform_value"):
        load_fit_config(p)


@pytest.mark.slow
def test_identify_fit_end_to_end_small(tmp_path):
    """The main job on a small synthetic patient: every stage runs, the outputs are written (linear
    tets for the truth and the fit, which old configs may still ask for: ``order = 1``)."""
    from identify.cli import main

    cfg = tmp_path / "small.toml"
    # as small as every stage still works on: an 8 × 4 × 1 phantom (168 tets) through 6 gates, a
    # ~300-tet fit mesh (at 200 gmsh's coarsest tets fail the dihedral check), one BDF2 step per
    # gate in the fit and one LM iteration of each fit (the job, not the estimate, is the subject)
    cfg.write_text(
        'name = "small"\n[study.phantom]\nname = "small"\n[study.phantom.geometry]\nn_circ = 8\nn_long = 4\n'
        'n_trans = 1\norder = 1\n[study.phantom.cycle]\nframes = 6\nsubsteps = 2\n[study.phantom.scanner]\nmatrix = 28\n'
        '[study.phantom.uptake.defect]\nstiffness = 3.0\n'
        '[mesh]\nelements = 300\norder = 1\n[forward]\nsubsteps = 1\n[fit]\nstarts = 1\nmax_iter = 1\n'
        'regions = { method = "lm", max_iter = 1 }\n')
    out = tmp_path / "out"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("estimate", "ci95", "true", "seconds", "n_frames", "loss"):
        assert key in s
    # θ and the contracting beat's nuisances, each with its truth from the phantom's config
    assert s["n_frames"] == 6 and s["names"] == [*NAMES, "t_max", "R_p", "C"] and set(s["estimate"]) == set(s["names"])
    assert s["true"]["lam"] == pytest.approx(0.5) and s["true"]["t_max"] == pytest.approx(0.3)
    assert set(s["ci95"]) == set(s["names"])
    assert all(np.isfinite(v) and v > 0 for v in s["estimate"].values())
    assert s["loss"] < s["loss_history"][0] or s["iterations"] == 0
    for f in ("fitted.h5", "fitted.xdmf", "loss.png", "surfaces.png"):
        assert (out / f).stat().st_size > 0
    rec = hf.read_hdf5(out / "fitted.h5")
    assert rec.traj.x.shape == (6, rec.mesh.n_nodes, 3)
    assert rec.attrs["estimate"] == pytest.approx(s["estimate"])
    reg = s["regional"]  # the stiff defect: segmented from the images, its ratio fitted with an interval
    assert reg["true_ratio"] == pytest.approx(3.0) and 0 < reg["tets"]["defect"] < reg["tets"]["total"] // 2
    assert reg["dice"] > 0.5 and reg["uptake"]["defect_mean"] < 0.8 < reg["uptake"]["healthy_mean"]
    lo, hi = reg["ci95"]["mu_ratio"]
    assert 0 < lo < reg["estimate"]["mu_ratio"] < hi


def test_correlation_inflation_sees_smooth_residuals(small):
    model, _, x = small
    G = len(range(1, SPEC.frames))
    P = len(model.endo_nodes) + len(model.epi_nodes)
    rng = np.random.default_rng(5)
    f_iid, _ = correlation_inflation(rng.normal(size=G * P), model, G)
    assert f_iid < 1.5
    X = model.mesh.points[np.r_[model.endo_nodes, model.epi_nodes]]
    smooth = np.sin(X[:, 2] / 15.0) + 0.3 * np.cos(X[:, 0] / 10.0)  # one smooth field, every frame
    f_smooth, info = correlation_inflation(np.tile(smooth, G) + 0.05 * rng.normal(size=G * P), model, G)
    assert f_smooth > 10 * f_iid and info["temporal"] > 3


def test_shipped_config_is_the_built_in_default():
    cfg, _ = load_fit_config("configs/identify_heart.toml")
    assert cfg == FitConfig()


_SHARDED_COHORT = r"""
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
assert len(jax.devices()) == 4
import heartfem as hf
from identify.fit import fit_cohort
from identify.observe import CycleModel, CycleSpec, Observation, residual_function
from identify.phantom import lv_mesh
truth = np.array([0.01, 1.6e-3, 1.0e-3, 1.0e-4])
# (a 6 × 3 × 1 LV, 90 tets, 3 gates and 2 iterations: the paths' agreement, not the estimate, is the subject)
model = CycleModel(lv_mesh(n_circ=6, n_long=3, n_trans=1), CycleSpec(frames=3, substeps=2, load="suction", average=False, p_sys=1.5e-4, tol=1e-10))
x = np.asarray(model.positions(hf.Params(*truth)))
obs = Observation.from_positions(model, x)
rng = np.random.default_rng(0)
datas = [Observation(obs.frames, obs.endo + rng.normal(0, 0.05, obs.endo.shape), obs.epi + rng.normal(0, 0.05, obs.epi.shape),
                     obs.weights) for _ in range(4)]
fn = residual_function(model)
z0 = np.log(truth * 1.2)
mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
# a fixed number of iterations: every path is deterministic, so all must agree step by step
a = fit_cohort(fn, datas, z0, max_iter=2)
b = fit_cohort(fn, datas, z0, max_iter=2, mesh=mesh)
err = max(float(np.abs(p.z - q.z).max()) for p, q in zip(a, b))
assert err < 1e-9, err
from identify.fit import Problem, levenberg_marquardt
for d, p in zip(datas[:1], a):  # the cohort is the one-at-a-time method, batched
    one = levenberg_marquardt(Problem(fn, d), z0, max_iter=p.iterations)
    assert np.abs(one.z - p.z).max() < 1e-7, (one.z - p.z, one.reason, p.reason)
assert len({tuple(np.round(p.z, 5)) for p in a}) == len(datas)  # four studies, four answers
print("SHARDED_OK", err)
"""


@pytest.mark.slow
def test_cohort_fit_vmap_sharded_and_one_by_one_agree_on_4_cpu_devices():
    """fit_cohort by vmap, by shard_map over 4 forced host devices, and levenberg_marquardt one study
    at a time give the same iterates (a fresh interpreter: XLA_FLAGS must precede JAX's start)."""
    import os
    import subprocess
    import sys

    # the script is compile-bound (three executables of the cycle's derivatives, each run a few times
    # on 90 tets): LLVM at optimisation level 0 compiles them faster and computes the same numbers
    flags = "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0"
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip(), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", _SHARDED_COHORT], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and "SHARDED_OK" in out.stdout, out.stdout + out.stderr[-4000:]


@pytest.fixture(scope="module")
def scar():
    """A coarse LV (168 tets, 4 gates) whose 120° sector is 3× stiffer in μ, and its own motion."""
    from identify.config import DefectConfig
    from identify.phantom import defect_mask
    from identify.regional import regional_params

    mesh = lv_mesh(n_circ=8, n_long=4, n_trans=1)
    model = CycleModel(mesh, CycleSpec(frames=4, substeps=2, load="suction", average=False, p_sys=1.5e-4, tol=1e-10), checkpoint=True)
    regions = defect_mask(mesh, DefectConfig(angle=0.0, width=120.0, z=(-60.0, 10.0))).astype(np.int32)
    assert 0 < regions.sum() < mesh.n_tets // 2
    z_true = np.r_[np.log(TRUTH), np.log(3.0)]
    x = np.asarray(model.positions(regional_params(jnp.asarray(z_true), regions)))
    return model, regions, z_true, x


@pytest.mark.slow
def test_regional_stiffness_gradient_by_reverse_mode(scar):
    """A stiffer region (μ × 3 in the tets of a sector) observed through the surfaces: the
    reverse-mode gradient through the checkpointed implicit steps is right and points to it."""
    from identify.regional import regional_loss

    model, regions, z_true, x = scar
    obs = Observation.from_positions(model, x)
    loss = jax.jit(regional_loss(model, regions, obs, alpha=1e-6))
    vg = jax.jit(jax.value_and_grad(regional_loss(model, regions, obs, alpha=1e-6)))
    z1 = jnp.asarray(z_true + 0.05)
    g = np.asarray(vg(z1)[1])
    h = 1e-5
    e = np.zeros(5)
    e[4] = h
    fd = (float(loss(z1 + e)) - float(loss(z1 - e))) / (2 * h)
    assert abs(g[4] - fd) < 1e-4 * abs(fd)  # the reverse-mode gradient of the regional field
    # and the stiffer region is what the data point to: the gradient at the homogeneous guess
    # pushes s (the defect's log stiffness ratio) up, towards log 3
    g0 = np.asarray(vg(jnp.asarray(np.r_[np.log(TRUTH), 0.0]))[1])
    assert g0[4] < 0


def test_defect_stiffness_recovered_and_the_prior_acts_as_a_prior(scar):
    """fit_defect on the model's own motion of the stiff-sector LV: from the homogeneous truth and
    s = 0 the ratio and θ come back within 1 % (noise-free); with noise and a prior of sd 0.01 in
    log the ratio stays at 1 and its interval is the prior's."""
    from identify.regional import fit_defect

    model, regions, z_true, x = scar
    out = fit_defect(model, None, None, Observation.from_positions(model, x), np.log(TRUTH), sigma=1e-3,
                     method="lm", regions=regions, max_iter=30)
    est = np.array([out["estimate"][k] for k in (*NAMES, "mu_ratio")])
    assert np.all(np.abs(est / np.exp(z_true) - 1) < 0.01), (est, out["reason"])
    sd = 0.01
    out = fit_defect(model, None, None, _noisy(model, x, 0.02, 3), np.log(TRUTH), sigma=0.02, method="lm",
                     regions=regions, prior_sd=sd, max_iter=30)
    lo, hi = out["ci95"]["mu_ratio"]
    assert abs(out["estimate"]["mu_ratio"] - 1) < 0.03
    assert math.exp(-3 * sd) < lo < 1 < hi < math.exp(3 * sd)  # the prior's ±1.96 sd, about the estimate
    with pytest.raises(ValueError, match="regions must be"):
        fit_defect(model, None, None, Observation.from_positions(model, x), np.log(TRUTH), sigma=0.02,
                   regions=regions[:-1])


# --------------------------------------------------------------------------------------------
# quadratic (10-node) meshes in the identification (issue 17 item 7)
# --------------------------------------------------------------------------------------------


def test_quadratic_surfaces_split_through_the_mid_nodes():
    """A P2 mesh's observed surfaces: each 6-node face as its four sub-triangles, oriented like the
    face, over every surface node (mid-edge nodes included) — the nodes the residuals use — so the
    model's own rest surface nodes lie exactly on its observed surface."""
    from identify.observe import surface_triangles

    mesh = lv_mesh(n_circ=6, n_long=3, n_trans=1, order=2)
    spec = CycleSpec(frames=3, substeps=1, load="suction", average=False, p_sys=1.5e-4)
    model = CycleModel(mesh, spec)
    P = mesh.points
    for name, nodes in (("ENDO", model.endo_nodes), ("EPI", model.epi_nodes)):
        f = mesh.face_set(name)
        t = surface_triangles(mesh, name)
        assert t.shape == (4 * len(f), 3)
        assert np.array_equal(np.unique(t), nodes) and len(nodes) > len(np.unique(f))  # mid nodes in
        n_face = np.cross(P[f[:, 1]] - P[f[:, 0]], P[f[:, 2]] - P[f[:, 0]])
        n_sub = np.cross(P[t[:, 1]] - P[t[:, 0]], P[t[:, 2]] - P[t[:, 0]]).reshape(len(f), 4, 3)
        assert np.all(np.einsum("fd,fsd->fs", n_face, n_sub) > 0)  # the face's orientation kept
    x = np.broadcast_to(P, (spec.frames,) + P.shape)
    obs = Observation.from_positions(model, x)
    r = np.asarray(model_residuals(x, model, obs))
    assert r.shape == ((spec.frames - 1) * (len(model.endo_nodes) + len(model.epi_nodes)),)
    assert np.abs(r).max() < 1e-9


def test_quadratic_phantom_is_rendered_as_its_linear_view():
    """8 flat tets per curved one over the same nodes: positive, filling the curved wall (to the
    mid-node chords), the defect per curved tet carried to its 8 sub-tets."""
    from identify.config import DefectConfig
    from identify.phantom import defect_mask, linear_view

    mesh = lv_mesh(n_circ=12, n_long=6, n_trans=1, order=2)
    lin, k = linear_view(mesh)
    assert k == 8 and lin.n_tets == 8 * mesh.n_tets and lin.order == 1 and lin.n_nodes == mesh.n_nodes
    vol = lin.volumes()
    assert vol.min() > 0
    exact = (hf.shapes.truncated_ellipsoid_volume(35.0, 70.0, 15.0)
             - hf.shapes.truncated_ellipsoid_volume(25.0, 60.0, 15.0))
    flat = lv_mesh(n_circ=12, n_long=6, n_trans=1).total_volume()  # the same vertices, straight tets
    assert mesh.total_volume() == pytest.approx(exact, rel=1e-3)  # the curved wall
    assert abs(lin.total_volume() - exact) < 0.5 * abs(flat - exact)
    d = defect_mask(mesh, DefectConfig())
    assert 0 < d.sum() < mesh.n_tets
    assert lin.face_set("ENDO").shape == (4 * len(mesh.face_set("ENDO")), 3)


@pytest.fixture(scope="module")
def true_surfaces():
    """The inverse-crime-free setting of issue 17: the truth on a finer structured P2 mesh
    (identify.phantom.lv_mesh, 10-node tets on the true ellipsoids), the fit on a coarser
    advancing-front P2 mesh of the true rest surfaces; observed: the truth's own surfaces at the
    gates (its 6-node faces split through their mid nodes), noise-free, no reconstruction."""
    from heartfem.shapes import from_surfaces
    from identify.observe import surface_triangles

    spec = CycleSpec(frames=TRUE_FRAMES, substeps=4, load="suction", average=False, p_sys=4.0e-4)
    truth_mesh = lv_mesh(n_circ=12, n_long=12, n_trans=2, order=2)  # identify fit's built-in truth
    fine = lv_mesh(n_circ=48, n_long=24, n_trans=1)  # the rest surfaces, finely triangulated
    fit_mesh = from_surfaces((fine.points, fine.face_set("ENDO")), (fine.points, fine.face_set("EPI")),
                             n_elements=400, order=2)
    truth, fit = CycleModel(truth_mesh, spec), CycleModel(fit_mesh, spec)
    rest = {k: truth_mesh.points[surface_triangles(truth_mesh, k)] for k in ("ENDO", "EPI")}
    return truth, fit, residual_function(fit), rest


TRUE_FRAMES = 8


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("IDENTIFY_TRUE_SURFACES") != "1",
                    reason="≈ 400 s on the shared 2-core VM (a P2 Jacobian on 761 nodes compiles and runs for "
                           "each LM iteration), beyond the suite's budget: run with IDENTIFY_TRUE_SURFACES=1")
@pytest.mark.xfail(strict=True, reason="measured 2026-12-18 (4 LM iterations from the truth, isoparametric P2 12×12×2 "
                   "truth vs the P2 advancing-front fit on the Phong surface, 8 gates): ν = 0.43 λ 1.17×, μ 1.004×, "
                   "φ 2.00×, ψ 1.09×; ν = 0.48 λ 0.966×, μ 1.005×, φ 3.05×, ψ 1.07× (with the old 12×6×2 truth and "
                   "coarse-normal projector: λ 1.52×/1.76×, φ 3.05×/11.7×) — the suction beat has no mesh-converged "
                   "limit at the clamped base (docs/beat_convergence.md E), and φ's effect is smaller than the meshes' "
                   "difference there")
@pytest.mark.parametrize("lam", [0.01, 0.04], ids=["nu0.43", "nu0.48"])
def test_true_surfaces_identify_every_parameter_within_5_percent(true_surfaces, lam):
    truth, fit, fn, rest = true_surfaces
    assert fit.mesh.n_tets < truth.mesh.n_tets and fit.mesh.order == truth.mesh.order == 2
    theta = np.array([lam, 1.6e-3, 1.0e-3, 1.0e-4])
    x = np.asarray(truth.positions(hf.Params(*theta)))
    obs = Observation.from_positions(truth, x).with_rest_offset(fit, rest["ENDO"], rest["EPI"])
    # from the truth itself: LM walks to the fit model's own optimum, the discretization's bias
    res = levenberg_marquardt(Problem(fn, obs), np.log(theta), max_iter=4)
    print("estimate / truth:", dict(zip(NAMES, np.round(res.theta / theta, 4))), res.reason, res.iterations)
    assert np.all(np.isfinite(res.theta))
    assert np.all(np.abs(res.theta / theta - 1) < 0.05), dict(zip(NAMES, res.theta / theta))
