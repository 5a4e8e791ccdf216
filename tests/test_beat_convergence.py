"""experiments.beat_convergence (issue 17 item 7; docs/beat_convergence.md): the identification's own
beat on nested meshes, P1 against P2, in a short version (4 gates, 2 BDF2 substeps, coarse meshes)."""

import json

import jax
import numpy as np
import pytest

from experiments import beat_convergence as B
from heartfem.app.runner import run_experiment
from identify.config import load_phantom_config
from identify.phantom import lv_mesh


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The experiment through the runner: ν = 0.43, P1 on three nested meshes, P2 on the coarsest
    (≈ 20 s on an idle 2-core VM)."""
    old = jax.config.jax_enable_x64
    out = tmp_path_factory.mktemp("beat") / "beat.json"
    cfg = {"experiment": "beat_convergence", "name": "beat_test", "nu": [0.43], "cycle": {"frames": 4, "substeps": 2},
           "repeats": 1, "jacobian_max_nodes": 0,
           "series": [{"name": "P1", "order": 1, "meshes": [[4, 2, 1], [8, 4, 2], [16, 8, 4]]},
                      {"name": "P2", "order": 2, "meshes": [[4, 2, 1]]}],
           "out": str(out)}
    try:
        run_experiment(cfg, out=out.parent / "record", quiet=True)
    finally:
        jax.config.update("jax_enable_x64", old)
    return json.loads(out.read_text())


def test_linear_tets_lock_and_quadratic_tets_move_more(study):
    runs = {(r["series"], r["mesh"]): r for r in study["runs"]}
    p1 = [runs["P1", m]["ef"] for m in ("4x2x1", "8x4x2", "16x8x4")]
    assert p1[0] < p1[1] < p1[2]  # locking: the ejection fraction grows with refinement, from below
    p2 = runs["P2", "4x2x1"]  # on the same cells (36 tets), quadratic tets lock less
    assert p2["ef"] > 1.5 * runs["P1", "4x2x1"]["ef"]
    assert p2["thickening"] > runs["P1", "4x2x1"]["thickening"]
    # and the 36 quadratic tets are closer to the finest linear mesh (2880 tets) than 36 linear ones
    assert abs(p2["ef"] - p1[2]) < 0.5 * abs(p1[0] - p1[2])


def test_richardson_limits_and_errors_are_consistent(study):
    lim = study["richardson"]["nu=0.43/P1"]
    for q in B.QUANTITIES:
        rows = [r for r in study["runs"] if r["series"] == "P1"]
        if lim[q]["limit"] is None:
            continue
        err = lim[q]["error_pct"]
        assert len(err) == 3 and abs(err[-1]) < abs(err[0])  # the finest mesh is the closest to the limit
        for r, e in zip(rows, err):
            assert e == pytest.approx(100 * (r[q] - lim[q]["limit"]) / abs(lim[q]["limit"]))
    assert study["richardson"]["nu=0.43/P2"]["ef"]["limit"] is None  # one mesh: no limit claimed
    es = {r["es_gate"] for r in study["runs"]}
    assert len(es) == 1 and 0 < es.pop() < 4  # one end-systolic gate for every mesh of one ν
    # costs: every cycle timed; the residual Jacobian only up to jacobian_max_nodes (0 here: its
    # compilation would double the fixture's time)
    assert all(r["cycle_s"] > 0 and "jacobian_s" not in r for r in study["runs"])


@pytest.mark.parametrize("order", [1, 2])
def test_material_points_are_found_by_the_inverse_map(order):
    """The segments' rest points: the inverse isoparametric map reproduces them (curved P2 tets too)."""
    g = load_phantom_config().geometry
    mesh = lv_mesh(g.endo, g.epi, g.base_z, 8, 4, 2, order=order)
    rng = np.random.default_rng(3)
    e = rng.choice(mesh.n_tets, 6, replace=False)
    b = rng.dirichlet(np.ones(4), size=6)
    q = np.einsum("mk,mkd->md", B._shape(b, order), mesh.points[mesh.tets[e]])
    ee, N = B.material_points(mesh, q)
    back = np.einsum("mk,mkd->md", N, mesh.points[mesh.tets[ee]])
    assert np.abs(back - q).max() < 1e-8
    assert np.allclose(N.sum(axis=1), 1.0)


def test_series_must_be_nested():
    with pytest.raises(ValueError, match="nested"):
        B.Series(name="P1", meshes=[[4, 2, 1], [8, 4, 1]])


def test_base_grading_study_runs_its_meshes_and_reports_their_status(tmp_path):
    """experiments.beat_base_grading, shortened: the P2 beat's EF rises from 4 × 2 × 1 to 8 × 4 × 1
    cells (the long-axis convergence of docs/beat_convergence.md section E, from below), every
    status is reported, and a malformed mesh item is refused by name."""
    import json

    from experiments import beat_base_grading as B

    out = tmp_path / "b.json"
    B.main(["--meshes", "4x2x1:0,8x4x1:0", "--out", str(out)])
    runs = json.loads(out.read_text())["runs"]
    assert [r["status"] for r in runs] == ["ok", "ok"]
    assert 0.3 < runs[0]["ef_gate6"] < runs[1]["ef_gate6"] < 0.45
    with pytest.raises(ValueError, match="'12x6' is not CIRCxLONGxTRANS"):
        B.parse_meshes("12x6x1:0,12x6")
