"""The 0D closure (heartfem.circulation): the cavity pressure as an unknown of BDF2's Newton,
coupled to the cavity volume through valves and a Windkessel — one beat of a coarse P1 LV."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import circulation as circ
from heartfem.laws import NeoHookeanParams

KPA = 1e-3  # the scene's units: mm, s, MPa
DT, STEPS = 0.01, 80  # one 0.8 s beat
TH = NeoHookeanParams(mu=2e-3, kappa=0.1)
WK = circ.Windkessel(R_p=8e-6, C=1.25e5, Z_c=4e-7, p_art0=8 * KPA, p_atrial=1 * KPA, R_mitral=5e-8, p0=0.0)


@pytest.fixture(scope="module")
def beat():
    """One beat of the clamped-base LV (216 tets), neo-Hookean with a twitch along the fibres,
    from the unloaded state: filling, then the twitch at 0.15 s for 0.4 s."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    mesh = hf.shapes.lv_ellipsoid(8, 5, 1)
    scene = hf.Scene(mesh, (hf.FixedNodes("BASE"), hf.ActiveStress(*hf.effects.twitch(0.08, 0.15, 0.4))),
                     law="neo_hookean", damping=False, dtype="float64", density=1e-9)
    model = scene.compile(hf.BDF2(circulation=WK, max_iter=25))  # chord-Newton on (x, p): 6–13 iterations
    traj = hf.simulate(model, model.initial_state(), TH, DT, STEPS)
    yield mesh, model, traj
    jax.config.update("jax_enable_x64", old)


def test_a_beat_visits_the_four_phases_in_order_and_closes_its_loop(beat):
    mesh, model, traj = beat
    assert traj.message == "ok"
    rec = traj.extra
    assert isinstance(rec, circ.CirculationRecord) and np.asarray(rec.p).shape == (STEPS + 1,)
    loop = circ.pv_loop(rec)
    assert loop["phases"] == ["filling", "isovolumic contraction", "ejection", "isovolumic relaxation", "filling"]
    # the record's volume is the mesh's cavity volume of the saved frames
    V = np.asarray(rec.V)
    for k in (0, 30, STEPS):
        assert V[k] == pytest.approx(hf.cavity_volume(mesh, points=np.asarray(traj.x[k])), rel=1e-12)
    # a real ejection and a closed loop: the beat ends refilled near its end-diastolic volume, at
    # the atrial pressure
    assert 0.15 < loop["EF"] < 0.6 and loop["p_max"] > 8 * KPA
    assert abs(V[-1] - loop["EDV"]) < 0.02 * loop["EDV"]
    assert float(rec.p[-1]) == pytest.approx(WK.p_atrial, rel=0.05)
    # the valves: the mitral flow enters, the aortic flow leaves, the aorta opens at its pressure
    ph = np.asarray(rec.phase)
    # (the valve switches at a step's start: the filling step before a closure carries the reversed flow that closed it)
    before_close = np.append(ph[1:] == circ.ISOVOLUMIC_CONTRACTION, False)
    assert np.all(np.asarray(rec.q_mitral)[(ph == circ.FILLING) & ~before_close] >= 0)
    assert np.all(np.asarray(rec.q_aortic)[ph == circ.EJECTION][:-1] > 0)
    k = int(np.flatnonzero(ph == circ.EJECTION)[0])
    assert float(rec.p[k - 1]) > float(rec.p_art[k - 1]) and float(rec.p[k - 2]) <= float(rec.p_art[k - 2])
    assert int(np.max(np.asarray(traj.iterations))) <= model.integrator.max_iter


def test_isovolumic_phases_hold_the_volume_to_newton_tolerance(beat):
    _, _, traj = beat
    rec = traj.extra
    loop = circ.pv_loop(rec)
    assert loop["iso_drift"] < 1e-9  # the issue asks for 1 %
    ph, p = np.asarray(rec.phase), np.asarray(rec.p)
    # the pressure is what moves in them: up in contraction, down in relaxation
    assert np.ptp(p[ph == circ.ISOVOLUMIC_CONTRACTION]) > 3 * KPA and np.ptp(p[ph == circ.ISOVOLUMIC_RELAXATION]) > 3 * KPA


def test_windkessel_obeys_its_ode_and_takes_the_ejected_volume(beat):
    """Every BDF2 step: C (3/2 p_art,n − 2 p_art,n−1 + ½ p_art,n−2)/Δt = q_n − (p_art,n − p_out)/R_p,
    q the aortic flow (0 with the valve shut), to rounding; p_art = p − Z_c q in ejection; and the
    volume ejected equals ∫ q dt and the Windkessel's own C Δp_art + ∫ (p_art − p_out)/R_p dt."""
    _, _, traj = beat
    rec = traj.extra
    pa, q, p = (np.asarray(a, np.float64) for a in (rec.p_art, rec.q_aortic, rec.p))
    ph = np.asarray(rec.phase)
    lhs = WK.C * (1.5 * pa[2:] - 2.0 * pa[1:-1] + 0.5 * pa[:-2]) / DT
    rhs = q[2:] - (pa[2:] - WK.p_out) / WK.R_p
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-10 * np.abs(q).max())
    ej = np.flatnonzero(ph == circ.EJECTION)
    np.testing.assert_allclose(pa[ej], p[ej] - WK.Z_c * q[ej], rtol=1e-12)
    V = np.asarray(rec.V)
    a, b = ej[0], ej[-1]
    ejected = V[a - 1] - V[b]
    flow = q[ej].sum() * DT  # BDF2's flows telescope to the volume change, up to the last step's half
    assert abs(flow - ejected) <= 0.5 * abs(V[b - 1] - V[b]) + 1e-9 * ejected
    # the Windkessel's side, by the trapezoidal rule on the saved pressures
    drained = np.sum(0.5 * (pa[a:b + 1] + pa[a - 1:b]) - WK.p_out) * DT / WK.R_p
    assert WK.C * (pa[b] - pa[a - 1]) + drained == pytest.approx(ejected, rel=0.02)
    assert 0.2 * V[a - 1] < ejected


def test_unit_pressure_force_is_the_volume_gradient_where_the_cap_does_not_move(x64):
    """Virtual work: Pressure's unit force g on the ENDO faces equals ∇V of the capped cavity at
    every node off the base rim (P1 and P2 faces); at the rim the cap's share differs, along the
    base's normal only for a flat cap — so g = ∇V on the free dofs of a clamped base, or of a base
    held along its normal (BDF2's border then is symmetric); the solver uses both separately."""
    for order in (1, 2):
        mesh = hf.shapes.lv_ellipsoid(8, 5, 1) if order == 1 else hf.shapes.lv_ellipsoid(8, 5, 1, order=2)
        rng = np.random.default_rng(order)
        x = jnp.asarray(mesh.points * (1.0 + 0.05 * rng.standard_normal((1, 3))))
        unit = hf.Pressure("ENDO").bind(mesh, np.ones(mesh.n_nodes), jnp.float64)
        g = np.asarray(jax.jit(lambda y: unit.force(y, None, 0.0))(x))
        dV = np.asarray(jax.jit(jax.grad(hf.cavity_volume_function(mesh)))(x))
        rim = np.zeros(mesh.n_nodes, bool)
        rim[np.asarray(mesh.node_set("BASE"))] = True
        on = np.zeros(mesh.n_nodes, bool)
        on[np.unique(np.asarray(mesh.face_set_quadratic("ENDO")))] = True
        scale = np.abs(dV).max()
        assert np.abs(g - dV)[~rim].max() < 1e-12 * scale
        assert np.abs(dV[~on]).max() == 0.0
        # the rim: only the z components (the flat cap's normal) differ
        assert np.abs(g - dV)[rim][:, :2].max() < 1e-12 * scale and np.abs(g - dV)[rim][:, 2].max() > 1e-3 * scale


@pytest.fixture(scope="module")
def one_step(beat):
    mesh, model, _ = beat

    @jax.jit
    def run(z, case):
        """Two steps from a frame of the beat (its x, v, phase, p, p_art at t0), θ = μ = exp z₀, R_p, C = exp z₁, exp z₂."""
        x0, v0, phase, t0, p0, pa0 = case
        th = TH._replace(mu=jnp.exp(z[0]))
        prm = WK.params()._replace(R_p=jnp.exp(z[1]), C=jnp.exp(z[2]))
        st = hf.State(x0, v0)
        s0 = circ.initial_solver_state(model, st, th, DT, t0, prm, p0=p0, p_art0=pa0, phase=phase)
        tr = hf.simulate(model, st, th, DT, 2, t0=t0, solver_state=s0)
        return tr, jnp.concatenate([(tr.x[-1] - mesh.points).reshape(-1), tr.extra.p[1:] / KPA, tr.extra.p_art[1:] / KPA])

    return run


@pytest.fixture(scope="module")
def jac_step(one_step, compile_o0):
    """jacfwd of ``one_step``'s observation in z, compiled once for all three phases (the case is
    traced) with LLVM at optimisation level 0: the tangent test is compile-bound, and level 0
    compiles in about half the time; it computes the same function."""
    compiled = []

    def jac(z, case):
        if not compiled:
            compiled.append(compile_o0(jax.jacfwd(lambda z, c: one_step(z, c)[1]), z, case))
        return compiled[0](z, case)

    return jac


def _case(traj, phase):
    """The beat's state in the middle of its first run of ``phase``."""
    ph = np.asarray(traj.extra.phase)
    idx = np.flatnonzero(ph == circ.PHASES.index(phase))
    k = int(idx[min(3, idx.size // 2)]) if phase != "filling" else 5
    assert np.all(ph[k:k + 3] == ph[k])  # two more steps in it
    r = traj.extra
    return (traj.x[k], traj.v[k], r.phase[k], traj.t[k], r.p[k], r.p_art[k])


@pytest.mark.parametrize("phase", ["ejection", "isovolumic contraction", "filling"])
def test_bordered_tangent_matches_central_differences(beat, one_step, jac_step, phase):
    """jacfwd of two steps (backward Euler, then BDF2) w.r.t. μ, R_p and C — through the bordered
    implicit-function rule — equals central differences, in each kind of row."""
    case = _case(beat[2], phase)
    z0 = jnp.log(jnp.array([TH.mu, WK.R_p, WK.C]))
    tr, y = one_step(z0, case)
    assert tr.message == "ok" and np.all(np.asarray(tr.extra.phase) == int(case[2]))
    J = np.asarray(jac_step(z0, case))
    h = 1e-4
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (np.asarray(one_step(z0 + e, case)[1]) - np.asarray(one_step(z0 - e, case)[1])) / (2 * h)
        assert np.abs(fd - J[:, i]).max() < 1e-6 * np.abs(J).max() + 1e-10, (phase, i)
    # R and C reach the cavity only in ejection (the arterial pressure always)
    big = np.abs(J[:-4, 1:]).max() > 1e-3 * np.abs(J).max()
    assert big == (phase == "ejection")


def test_new_circulation_parameters_do_not_recompile(beat, one_step):
    z0 = jnp.log(jnp.array([TH.mu, WK.R_p, WK.C]))
    one_step(z0, _case(beat[2], "ejection"))
    n = one_step._cache_size()
    for phase in circ.PHASES:  # the state, phase, start and pressures are traced too
        case = _case(beat[2], phase)
        tr, y = one_step(z0 + jnp.array([0.0, 0.1, -0.1]), case)
        assert tr.message == "ok" and np.all(np.asarray(tr.extra.phase) == int(case[2]))
    assert one_step._cache_size() == n


def test_windkessel_checks_its_input():
    with pytest.raises(ValueError, match="Windkessel.R_p"):
        circ.Windkessel(R_p=0.0, C=1.0, p_art0=0.0, p_atrial=0.0)
    with pytest.raises(ValueError, match="Windkessel.phase"):
        circ.Windkessel(R_p=1.0, C=1.0, p_art0=0.0, p_atrial=0.0, phase="systole")
    with pytest.raises(TypeError, match="BDF2.circulation"):
        hf.BDF2(circulation="windkessel")
