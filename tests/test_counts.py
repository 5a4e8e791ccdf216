"""identify.counts: the Poisson deviance residuals, the two-part counts Jacobian, recovery from
noise-free counts, the Fisher intervals (their √counts scaling and coverage), refusals."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identify.counts import CountsData, CountsModel, deviance_residuals, uptake_basis
from identify.fit import laplace, levenberg_marquardt
from identify.observe import CycleModel, CycleSpec
from identify.phantom import lv_mesh
from identify.spect import Grid, Study, StudyError
from identify.surfaces import LVAxis

THETA = np.array([0.5, 0.02, 0.05, 1.25e-3])
SPEC = CycleSpec(frames=4, substeps=2, tol=1e-10)
ACT = np.array([math.log(0.15), math.log(0.1), 0.0, 0.1, -0.05, 0.05])  # blood, bg, log-uptake coefficients
IDENTITY = LVAxis(center=np.zeros(3), e1=np.array([1.0, 0, 0]), e2=np.array([0.0, 1, 0]), e3=np.array([0.0, 0, 1]))


def test_deviance_residuals_square_to_the_poisson_deviance(x64):
    rng = np.random.default_rng(0)
    mu = rng.uniform(0.05, 60.0, 2000)
    y = rng.poisson(mu).astype(np.float64)
    y[:5] = mu[:5] * (1 + np.array([0.0, 1e-9, -1e-7, 1e-4, -2e-3]))  # at and around y = μ: the series branch
    r = np.asarray(deviance_residuals(jnp.asarray(y), jnp.asarray(mu)))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 2 * np.where(y > 0, y * np.log(y / mu), 0.0) - 2 * (y - mu)
    np.testing.assert_allclose(r**2, d, rtol=1e-7, atol=1e-12)  # (d itself cancels to ~1e-15 near y = μ)
    assert np.all(np.sign(r[np.abs(y - mu) > 1e-6]) == np.sign((y - mu)[np.abs(y - mu) > 1e-6]))
    # the derivative is finite at y = μ and equals the closed form −√(q/y) − (y − μ) ∂√(q/y)/∂μ → −1/√y there
    g = jax.vmap(jax.grad(lambda m, yy: deviance_residuals(yy, m)))(jnp.asarray(mu), jnp.asarray(y))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(np.asarray(g)[:3], -1 / np.sqrt(y[:3]), rtol=1e-5)
    h = 1e-6 * mu
    fd = (np.asarray(deviance_residuals(jnp.asarray(y), jnp.asarray(mu + h)))
          - np.asarray(deviance_residuals(jnp.asarray(y), jnp.asarray(mu - h)))) / (2 * h)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-8, atol=1e-10)


def test_uptake_basis_is_smooth_and_zero_coefficients_are_uniform():
    mesh = lv_mesh(n_circ=8, n_long=4, n_trans=1)
    B = uptake_basis(mesh, "linear")
    assert B.shape == (mesh.n_tets, 4) and np.all(B[:, 0] == 1)
    assert -0.6 < B[:, 1].min() < B[:, 1].max() < 0.6 and np.abs(B[:, 2:]).max() <= 1
    assert np.linalg.matrix_rank(B) == 4
    assert uptake_basis(mesh, "uniform").shape == (mesh.n_tets, 1)
    with pytest.raises(ValueError, match="uptake basis must be one of"):
        uptake_basis(mesh, "aha")


@pytest.fixture(scope="module")
def tiny(x64_module):
    """The active beat of a 168-tet LV through 4 gates, its counts model and its own noise-free counts."""
    mesh = lv_mesh(n_circ=8, n_long=4, n_trans=1)
    model = CycleModel(mesh, SPEC)
    grid = Grid.centered(28, 6.4, center=0.5 * (mesh.points.min(0) + mesh.points.max(0)))
    study = Study(np.zeros((SPEC.frames,) + grid.shape), grid, SPEC.gate_times,
                  meta={"fwhm_mm": 10.0, "counts_per_ml": 500.0})
    cm = CountsModel(model, study, IDENTITY, uptake="linear")
    zt = np.concatenate([np.log(THETA), np.log(SPEC.nuisance), ACT])
    mu = cm.expected(cm.saves(jnp.asarray(zt[:7])), jnp.asarray(zt[7:]))
    return cm, zt, mu


def _prior(cm):
    return jnp.log(jnp.asarray(cm.model.spec.nuisance)), jnp.asarray([1.0, 2.0, 2.0])


@pytest.mark.slow
def test_counts_jacobian_matches_central_differences(tiny):
    """The two-part Jacobian (the beat's 7 tangents, then the projector's) equals central differences
    of the residuals in both kinds of parameter (one moving the wall, the activity)."""
    cm, zt, mu = tiny
    data = CountsData(mu * 1.3 + 2.0, _prior(cm))  # away from the optimum, so r ≠ 0
    z = zt + 0.05
    r, J = cm.rj(jnp.asarray(z), data)
    assert np.all(np.isfinite(J)) and J.shape == (r.shape[0], len(cm.names))
    # the same residuals (the batched Newton solves may take one more iteration)
    np.testing.assert_allclose(r, cm.residual(jnp.asarray(z), data), rtol=1e-8, atol=1e-10)
    for j in (0, 7, 10):  # λ (through the beat), blood and an uptake coefficient (the projector only)
        e = np.zeros(z.size)
        e[j] = 1e-4
        fd = (cm.residual(jnp.asarray(z + e), data) - cm.residual(jnp.asarray(z - e), data)) / 2e-4
        err = float(jnp.linalg.norm(fd - J[:, j]) / jnp.linalg.norm(J[:, j]))
        assert err < 1e-3, (cm.names[j], err)  # (the trilinear splat is piecewise linear: kinks within h)


@pytest.mark.slow
def test_noise_free_counts_recovered_within_one_percent_from_factor_three_starts(tiny):
    cm, zt, mu = tiny
    data = CountsData(mu, _prior(cm))
    z0 = zt.copy()
    z0[:7] += math.log(3.0) * np.array([1, -1, 1, -1, -1, 1, -1])
    z0[7:] = cm.activity_start(data)  # the activity from the images alone
    res = levenberg_marquardt(cm.problem(data), z0, max_iter=40, max_step=0.3)
    assert res.converged, res.reason
    ratio = np.exp(res.z[:9] - zt[:9])  # θ, T_max, R_p, C, blood, background
    assert np.all(np.abs(ratio - 1) < 0.01), dict(zip(cm.names, ratio.round(4)))
    assert np.abs(res.z[9:] - zt[9:]).max() < 0.01  # the uptake field's coefficients


def test_fisher_intervals_shrink_as_root_counts_and_cover(tiny):
    """At the truth the deviance residuals' Jacobian scales as √(counts): 4× the counts halves every
    standard error (a plain-difference loss would quarter them). Over 20 Poisson draws the one-step
    (Gauss–Newton from the truth) estimates' 95 % intervals cover θ at about the nominal rate."""
    cm, zt, mu = tiny
    flat = (jnp.zeros(3), jnp.zeros(3))  # no prior: the information is the counts' alone
    r1, J1 = cm.rj(jnp.asarray(zt), CountsData(mu, flat))
    z4 = zt.copy()
    z4[7:10] += math.log(4.0)  # blood, background and the uptake's level ×4: the same heart at 4× the dose
    r4, J4 = cm.rj(jnp.asarray(z4), CountsData(4.0 * mu, flat))
    se1 = laplace(zt, r1, J1, names=cm.names, sigma=1.0).se
    se4 = laplace(z4, r4, J4, names=cm.names, sigma=1.0).se
    np.testing.assert_allclose(se4 / se1, 0.5, rtol=1e-6)
    prior = _prior(cm)
    z = jnp.asarray(zt)
    r0, J = cm.rj(z, CountsData(mu, prior))
    assert np.abs(np.asarray(r0)).max() < 1e-6  # the model's own counts: the residuals vanish at the truth
    J = np.asarray(J)
    rng = np.random.default_rng(7)
    cover, n = np.zeros(4), 20
    mu_n = np.asarray(mu)
    for _ in range(n):  # the residuals at the truth: the draw's deviance residuals, and the prior rows (0 there)
        y = jnp.asarray(rng.poisson(mu_n), jnp.float64)
        r = np.concatenate([np.asarray(deviance_residuals(y, mu)).reshape(-1), np.zeros(3)])
        dz = -np.linalg.lstsq(J, r, rcond=None)[0]
        unc = laplace(zt + dz, r, J, names=cm.names, sigma=1.0)
        cover += [unc.ci95[nm][0] <= THETA[j] <= unc.ci95[nm][1] for j, nm in enumerate(cm.names[:4])]
    assert np.all(cover >= 16), cover  # 95 % of 20 is 19; ≥ 16 of 20 fails a calibrated interval with p < 2 %


def test_malformed_counts_are_refused(tiny):
    cm, zt, mu = tiny
    model, study = cm.model, cm.study
    with pytest.raises(StudyError, match="the study has 3 gates, the beat 4"):
        CountsModel(model, study.with_images(study.images[:3], frame_times=study.frame_times[:3]), IDENTITY)
    with pytest.raises(StudyError, match="gate indices must lie in 0..3"):
        CountsModel(model, study, IDENTITY, frames=(0, 4))
    bad = np.zeros_like(study.images)
    bad[2, 3, 4, 5] = np.nan
    with pytest.raises(StudyError, match="frame 2"):  # the study itself refuses NaN counts and names the gate
        study.with_images(bad)
    with pytest.raises(StudyError, match="unloaded reference"):
        CountsModel(CycleModel(model.mesh, CycleSpec(frames=4, substeps=2, unloaded=True)), study, IDENTITY)
    far = Study(study.images, Grid.centered(28, 6.4, center=(900.0, 0, 0)), study.frame_times)
    with pytest.raises(Exception, match="outside the grid|does not contain"):
        CountsModel(model, far, IDENTITY)


def test_identify_fit_with_the_counts_loss_end_to_end(tmp_path):
    """``fit.loss = "counts"`` through the main job on the small patient of tests/test_identify.py
    (the same phantom tables: one cached study): the summary names θ, the nuisances and the
    activity with the phantom's truths, the deviance decreases, the outputs are written."""
    import json

    from identify.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text(
        'name = "small"\n[study.phantom]\nname = "small"\n[study.phantom.geometry]\nn_circ = 8\nn_long = 4\n'
        'n_trans = 1\norder = 1\n[study.phantom.cycle]\nframes = 6\nsubsteps = 2\n[study.phantom.scanner]\nmatrix = 28\n'
        '[study.phantom.uptake.defect]\nstiffness = 3.0\n'
        '[mesh]\nelements = 300\norder = 1\n[forward]\nsubsteps = 1\n[fit]\nloss = "counts"\nmax_iter = 1\n'
        '[fit.counts]\nuptake = "uniform"\n')
    out = tmp_path / "out"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["loss_kind"] == "counts" and s["names"][-3:] == ["blood", "background", "uptake_0"]
    assert s["true"]["blood"] == pytest.approx(0.15) and "uptake_0" not in s["true"]  # the defect: not uniform
    assert s["loss"] < s["loss_history"][0] and np.isfinite(s["dispersion"]) and s["dispersion"] > 0
    assert s["n_residuals"] == 6 * int(np.prod(s["counts"]["grid"]))
    assert any("Fisher information" in t for t in s["statements"])
    assert (out / "fitted.h5").stat().st_size > 0 and (out / "surfaces.png").stat().st_size > 0


def test_a_nuisance_pulled_far_from_its_prior_is_reported_as_misfit():
    """A fit that carries T_max 4 prior sd above its centre (the stress-scale runaway of a model that
    misses the images) says so, instead of calling it set by the prior or identified."""
    from identify.estimate import prior_statements

    names = ("t_max", "R_p", "C")
    centre = np.log([0.2, 1.7e-7, 9.0e6])
    z = np.concatenate([np.zeros(4), centre + np.array([4.4, -0.2, 0.0])])
    unc = laplace(z, np.zeros(7), np.diag([1.0, 1, 1, 1, 1, 0.1, 0.1]), names=NAMES7, sigma=1.0)
    words = prior_statements(unc, names, [1.0, 0.5, 0.5], z, centre)
    assert len(words) == 3
    assert words[0].startswith("T_max lies 4.4 prior sd above") and "misses them" in words[0]
    assert words[1].startswith("R_p is set mostly by its prior") and words[2].startswith("C is set mostly")
    assert prior_statements(unc, names, [1.0, 50.0, 50.0], z, centre)[1:] == []  # wide priors: nothing to say


NAMES7 = ("lam", "mu", "phi", "psi", "t_max", "R_p", "C")


def test_counts_misfit_models_are_parsed_and_bad_ones_named():
    from experiments.counts_misfit import DEFAULT_MODELS, parse_models

    assert parse_models("400:60:4, 1600:70.5:8") == [(400, 60.0, 4), (1600, 70.5, 8)]
    assert len(parse_models(DEFAULT_MODELS)) == 4
    with pytest.raises(ValueError, match=r"models: '400:60' is not ELEMENTS:HELIX:STEPS"):
        parse_models("400:60:4,400:60")
