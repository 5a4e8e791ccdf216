"""The beat from the unloaded reference (issue 18 item 2): the end-diastolic mesh is the wall under
the end-diastolic pressure, its stress-free reference X(θ) comes from heartfem.unload, and the beat
starts there in equilibrium — differentiably, so θ's derivative sees the reference move."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem import Params
from heartfem.circulation import MMHG
from heartfem.stepping import BDF2
from heartfem.stepping.static import solve_static
from identify.fit import Problem, jittable, lbfgs
from identify.observe import CycleModel, CycleSpec, Observation, residual_function
from identify.phantom import lv_mesh

THETA = Params(0.5, 0.02, 0.05, 1.25e-3)
# the twitch starts after two steps: the beat's first saves are the end-diastolic state at rest
SPEC = CycleSpec(frames=4, substeps=2, unloaded=True, edp=8.0 * MMHG, onset=0.25, tol=1e-9)


@pytest.fixture(scope="module")
def model(x64_module):
    return CycleModel(lv_mesh(n_circ=6, n_long=4, n_trans=1), SPEC)


def test_the_reference_reloads_to_the_end_diastolic_mesh_and_the_beat_starts_at_rest(model):
    """Unloading then reloading to EDP returns the ED geometry (the issue: within 0.1 mm); the beat
    from that reference rests at the ED frame until the twitch starts, at the (absolute) EDP, while
    the same pressure on a stress-free ED mesh would inflate it by about the unloading's displacement;
    then it contracts and ejects."""
    mesh = model.mesh
    X = np.asarray(model.reference(THETA))
    moved = np.abs(X - mesh.points).max()
    assert moved > 0.05  # EDP stretches this 20 kPa wall by a tenth of a millimetre
    ref = dataclasses.replace(mesh, points=X)
    again = hf.Scene(ref, model._ed_scene.effects, law="neo_hookean", dtype="float64",
                     damping=False).compile(BDF2(inertia=False))
    x = np.asarray(solve_static(again, model.law_params(THETA), load_steps=4).x)
    assert np.abs(x - mesh.points).max() < 1e-6
    run = model.run(THETA)
    assert run.message == "ok"
    before = np.asarray(run.t) <= SPEC.onset + 1e-12
    assert before.sum() == 3
    # what is left is the smooth mitral valve's leak at p = p_atrial (ε ln 2 / R_mitral), as in the
    # stress-free beat
    assert np.abs(np.asarray(run.x)[before] - mesh.points).max() < 0.02 * moved
    p = np.asarray(run.extra.p) / MMHG
    assert np.all(np.abs(p[before] - 8.0) < 0.2) and p.max() > 60.0  # from EDP up past the aorta's pressure
    V = np.asarray(run.extra.V)
    assert V.min() < 0.8 * V[0]


def test_the_fit_differentiates_through_the_reference_outside_a_jit(model):
    """The residual function solves the reference on the host: it says so (not jittable, refused by
    the jitted optimisers), and the fit's forward-mode Jacobian — the beat's implicit derivative and
    the unloading's — is central differences (holding the reference fixed misses ~2 % of λ's column
    on this wall, twenty times the tolerance)."""
    fn = residual_function(model)
    assert not jittable(fn)
    z0 = jnp.log(jnp.asarray(THETA))
    obs = Observation.from_positions(model, np.asarray(model.positions(THETA)) + 0.1)
    prob = Problem(fn, obs)
    r, J = prob.rj(z0)
    assert J.shape == (r.size, 4) and np.all(np.isfinite(J))
    h = 1e-5
    e = np.array([h, 0.0, 0.0, 0.0])
    fd = (np.asarray(prob.residual(z0 + e)) - np.asarray(prob.residual(z0 - e))) / (2 * h)
    assert np.abs(J[:, 0] - fd).max() < 1e-3 * np.abs(fd).max()
    with pytest.raises(ValueError, match="host"):
        lbfgs(prob, z0, max_iter=1)


def test_configs_refuse_what_is_not_unloaded_yet():
    """The keys reach the beat in scene units; the combination that cannot run (a jitted reverse-mode
    regional fit through the host solve) is refused by name."""
    from identify.config import FitConfig, FitConfigError, PhantomConfig

    fw = FitConfig.from_dict({"forward": {"unloaded": True, "edp": 10.0}}).forward.beat()
    assert fw["unloaded"] and fw["edp"] == pytest.approx(10.0 * MMHG)
    from identify.config import load_fit_config

    shipped, _ = load_fit_config("configs/identify_unloaded.toml")  # the truth and the fit both unloaded
    assert shipped.forward.unloaded and PhantomConfig.from_dict(shipped.study.phantom).cycle.unloaded
    with pytest.raises(FitConfigError, match="forward.*load"):
        FitConfig.from_dict({"forward": {"unloaded": True, "load": "suction"}})
    with pytest.raises(FitConfigError, match="regions method"):
        FitConfig.from_dict({"forward": {"unloaded": True}, "fit": {"regions": {"method": "lbfgs"}}})
    FitConfig.from_dict({"forward": {"unloaded": True}, "fit": {"regions": {"method": "lm"}}})
    assert PhantomConfig.from_dict({"cycle": {"unloaded": True}, "uptake": {"defect": {"stiffness": 3.0}}}).cycle.unloaded
    with pytest.raises(ValueError, match="active"):
        CycleSpec(load="suction", unloaded=True)
