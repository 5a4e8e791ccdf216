"""identify's physiological beat (issue 18): the wall contracts along its fibres against a
Windkessel aorta with smooth valves, and each frame is the mean over its gate — one beat of a
small human-sized P1 LV."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heartfem import Params
from heartfem import circulation as circ
from heartfem.stepping import gate_windows
from identify.estimate import fit_cycle
from identify.fit import NAMES, SCALING, laplace, levenberg_marquardt, Problem
from identify.observe import CycleModel, CycleSpec, Observation
from identify.phantom import lv_mesh

THETA = (0.5, 0.02, 0.05, 1.25e-3)  # the built-in patient's λ, μ, φ, ψ [MPa, MPa·s]
SPEC = CycleSpec(frames=8, substeps=4, t_max=0.3, tol=1e-9)
TH = Params(*THETA)


@pytest.fixture(scope="module")
def beat(x64_module):
    """The default beat on a 6 × 4 × 1 P1 LV (126 tets): the model, the run, the gate frames."""
    model = CycleModel(lv_mesh(n_circ=6, n_long=4, n_trans=1), SPEC)
    run = model.run(TH)  # (simulate's cache: model.run and model.positions of this model, eagerly, run it again)
    return model, run


def test_the_beat_contracts_ejects_relaxes_and_refills(beat):
    model, run = beat
    assert run.message == "ok"
    rec = run.extra
    V = np.asarray(rec.V) / 1000.0
    p = np.asarray(rec.p) / circ.MMHG
    loop = circ.pv_loop(rec)
    assert loop["phases"][:4] == ["isovolumic contraction", "ejection", "isovolumic relaxation", "filling"]
    ef = (V[0] - V.min()) / V[0]
    assert 0.3 < ef < 0.7 and 70 < p.max() < 150  # a physiological stroke against the aorta
    # the loop closes: the beat ends refilled to its end-diastolic volume, at the (gauge) atrial pressure 0
    assert abs(V[-1] - V[0]) < 0.01 * V[0] and abs(p[-1]) < 1.0
    # the valves open with the pressure across them: inflow only below the atrial pressure, outflow above the aorta's
    qm, qa = np.asarray(rec.q_mitral), np.asarray(rec.q_aortic)
    assert np.all(qm >= 0) and np.all(qa[1:] >= -1e-6 * np.abs(qa).max())  # (frame 0 holds no step)
    shut = (np.asarray(rec.p) < np.asarray(rec.p_art) - 5 * SPEC.valve_width)[1:]
    assert np.all(qa[1:][shut] < 1e-6 * qa.max())


def test_isovolumic_contraction_holds_the_volume_within_one_percent(beat):
    model, run = beat
    rec = run.extra
    ph = np.asarray(rec.phase)
    V = np.asarray(rec.V)
    ivc = np.flatnonzero(ph[: int(np.argmax(ph == circ.EJECTION))] == circ.ISOVOLUMIC_CONTRACTION)
    assert ivc.size >= 2
    assert np.abs(V[ivc] - V[0]).max() < 0.01 * V[0]
    p = np.asarray(rec.p)
    assert p[ivc[-1]] - p[0] > 20 * circ.MMHG  # while the pressure rises


def test_the_windkessel_takes_the_ejected_volume(beat):
    """C Δp_art + ∫(p_art − p_out)/R_p dt = ∫ q_ao dt = the volume the cavity lost to the aorta."""
    model, run = beat
    rec = run.extra
    t = np.asarray(run.t)
    qa = np.asarray(rec.q_aortic)
    pa = np.asarray(rec.p_art)
    out = np.trapezoid(qa, t)
    stored = SPEC.C * (pa[-1] - pa[0]) + np.trapezoid(pa / SPEC.R_p, t)
    assert stored == pytest.approx(out, rel=0.03)
    V = np.asarray(rec.V)
    inflow = np.trapezoid(np.asarray(rec.q_mitral), t)
    assert V[-1] - V[0] == pytest.approx(inflow - out, abs=0.01 * out)


def test_frames_are_gate_means(beat, compile_o0):
    """A constant gives itself, a linear motion its window's midpoint (the model's window weights)."""
    model, run = beat
    t = np.asarray(run.t)
    assert t.shape == (SPEC.frames * SPEC.substeps + 1,)
    a, b = gate_windows(SPEC.rr, SPEC.frames)
    np.testing.assert_allclose(np.asarray(model.frames_of(jnp.ones_like(jnp.asarray(t)))), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(model.frames_of(jnp.asarray(t))), 0.5 * (a + b), rtol=1e-12)
    x = model.positions(TH)
    np.testing.assert_allclose(np.asarray(x), np.asarray(model.frames_of(run.x)), rtol=1e-12, atol=1e-12)
    snap = CycleModel(model.mesh, dataclasses.replace(SPEC, average=False))
    xs = compile_o0(snap.positions, TH)(TH)
    np.testing.assert_allclose(np.asarray(xs), np.asarray(run.x)[:: SPEC.substeps][: SPEC.frames], atol=1e-9)
    assert float(jnp.abs(x - xs).max()) > 0.3  # a gate's mean is not its snapshot (mm)


def test_the_nuisances_enter_through_an_exact_scale_symmetry(beat, compile_o0):
    """The beat with every stress × 2 (θ, T_max, the pressures; R × 2, C / 2) moves the same: the
    model's T_max nuisance (run at its own reference tension) is that symmetry. Inertia breaks it,
    so the check runs quasi-statically."""
    model, _ = beat
    spec = dataclasses.replace(SPEC, dynamics="quasistatic", frames=4, substeps=4)
    k = 2.0
    hi = dataclasses.replace(spec, p_art0=k * spec.p_art0, Z_c=k * spec.Z_c, R_mitral=k * spec.R_mitral,
                             R_aortic=k * spec.R_aortic, valve_width=k * spec.valve_width)
    a, b = CycleModel(model.mesh, spec), CycleModel(model.mesh, hi)
    nu = (spec.t_max, spec.R_p, spec.C)
    th_k, nu_k = Params(*(k * np.asarray(THETA))), (k * nu[0], k * nu[1], nu[2] / k)
    pos_a = compile_o0(a.positions, TH, nu)  # one executable for xa and xc
    xa = pos_a(TH, nu)
    xb = compile_o0(b.positions, th_k, nu_k)(th_k, nu_k)
    assert float(jnp.abs(xa - xa[:1]).max()) > 3.0
    np.testing.assert_allclose(np.asarray(xb), np.asarray(xa), atol=1e-6)
    # and the pressure does anchor the scale: the same stresses against the lower pressure move otherwise
    xc = pos_a(th_k, nu_k)
    assert float(jnp.abs(xc - xa).max()) > 0.5
    # with inertia the symmetry is not exact (the mass does not scale): a model whose reference
    # tension is 20 % off the beat's moves by a negligible 0.01 mm more
    shifted = CycleModel(model.mesh, dataclasses.replace(SPEC, t_max=1.2 * SPEC.t_max))
    gap = float(jnp.abs(model.positions(TH, nu) - compile_o0(shifted.positions, TH, nu)(TH, nu)).max())
    assert gap < 0.05, gap


def test_the_positions_derivative_in_the_nuisances_matches_central_differences(beat, compile_o0):
    model, _ = beat
    z = jnp.log(jnp.asarray([*THETA, SPEC.t_max, SPEC.R_p, SPEC.C]))

    def f(z):
        return model.positions(Params(*jnp.exp(z[:4])), tuple(jnp.exp(z[4:])))[3]

    e = jnp.zeros(7).at[5].set(1.0)  # R_p: seen only through the smooth aortic valve and the aorta
    jv = compile_o0(lambda z: jax.jvp(f, (z,), (e,))[1], z)(z)
    h = 1e-5
    fd = (f(z + h * e) - f(z - h * e)) / (2 * h)
    assert float(jnp.abs(jv).max()) > 1e-2
    np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), atol=1e-4 * float(jnp.abs(jv).max()))


def test_noise_free_self_consistency_recovers_theta_and_the_nuisances(beat):
    """Observations the fit's own model made (no noise): θ, T_max, R_p and C within 1 % from a start
    20–30 % off (priors off: they would pull the estimate)."""
    model, run = beat
    truth = np.log([*THETA, SPEC.t_max, SPEC.R_p, SPEC.C])
    start = np.array([1.3, 0.77, 1.25, 0.8, 1.2, 1.2, 0.8])
    x = model.positions(Params(*THETA))
    obs = Observation.from_positions(model, np.asarray(x))
    fit = fit_cycle(model, obs, np.asarray(THETA) * start[:4], max_iter=80, nuisance0=np.exp(truth[4:]) * start[4:],
                    nuisance_sd={"t_max": 1e6, "R_p": 1e6, "C": 1e6}, correlated=False)
    ratio = np.exp(fit.best.z - truth)
    assert np.all(np.abs(ratio - 1) < 0.01), (ratio, fit.best.reason, fit.best.iterations)
    assert fit.names == NAMES + ("t_max", "R_p", "C")


def test_the_pressure_scale_adds_its_variance_along_the_scaling():
    rng = np.random.default_rng(0)
    J = rng.standard_normal((200, 3))
    r = 0.1 * rng.standard_normal(200)
    names = ("mu", "t_max", "C")
    a = laplace(np.zeros(3), r, J, names=names)
    b = laplace(np.zeros(3), r, J, names=names, scale_sd=0.2)
    np.testing.assert_allclose(b.se**2 - a.se**2, 0.04, rtol=1e-10)
    v = np.array([SCALING[n] for n in names])
    cov_a = a.corr * np.outer(a.se, a.se)
    cov_b = b.corr * np.outer(b.se, b.se)
    np.testing.assert_allclose(cov_b - cov_a, 0.04 * np.outer(v, v), atol=1e-12)


def test_lm_steps_stay_inside_the_trust_region():
    """``max_step``: no accepted step changes a parameter by more than it (in log)."""
    def fn(z, data):
        return jnp.stack([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0], 0.1 * (z[2] - 3.0)])  # Rosenbrock and a far target

    seen = []
    res = levenberg_marquardt(Problem(fn), np.array([-1.2, 1.0, 0.0]), max_iter=200, max_step=0.25,
                              progress=lambda it, loss, z: seen.append(np.array(z)))
    steps = np.abs(np.diff(np.vstack([[-1.2, 1.0, 0.0]] + seen), axis=0))
    assert steps.max() <= 0.25 + 1e-12
    np.testing.assert_allclose(res.z, [1.0, 1.0, 3.0], atol=1e-5)


def test_a_bad_beat_is_refused():
    for bad in ({"load": "pressure"}, {"t_max": 0.0}, {"C": -1.0}, {"R_mitral": 0.0}, {"helix": (60.0,)}):
        with pytest.raises(ValueError):
            CycleSpec(**bad)
    with pytest.raises(ValueError, match="valves"):
        circ.Windkessel(R_p=1.0, C=1.0, p_art0=0.0, p_atrial=0.0, valves="smooth")  # R_mitral = 0


def test_the_physiology_study_reports_a_closed_loop_and_what_each_parameter_moves(tmp_path):
    """experiments.beat_physiology, shortened (a 6 × 4 × 1 P1 LV, 8 gates): its PV loop closes, the
    ejection fraction and pressures are physiological, every parameter moves the gated surfaces
    (R_p and C far less than θ and T_max: the reason they carry priors), and bad cells are refused."""
    import json

    from experiments import beat_physiology as B

    out = tmp_path / "bp.json"
    B.main(["--cells", "6x4x1", "--order", "1", "--frames", "8", "--substeps", "3", "--out", str(out)])
    d = json.loads(out.read_text())
    assert 0.3 < d["EF"] < 0.7 and 70 < d["p_max_mmhg"] < 150
    assert abs(d["loop_closes_ml"]) < 0.02 * d["EDV_ml"]
    ps = d["phase_seconds"]  # (at 42 ms steps an isovolumic phase may last less than one step)
    assert ps["ejection"] > 0.1 and ps["isovolumic contraction"] + ps["isovolumic relaxation"] > 0
    s = d["sensitivity_mm"]
    assert min(s[k] for k in ("lam", "mu", "phi", "psi", "t_max")) > 0.1
    assert 0 < max(s["R_p"], s["C"]) < 0.2 * min(s["lam"], s["mu"], s["t_max"])
    assert (tmp_path / "bp.png").stat().st_size > 0
    with pytest.raises(ValueError, match="'12x6' is not CIRCxLONGxTRANS"):
        B.parse_cells("12x6")
