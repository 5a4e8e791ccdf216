"""experiments/multiresolution.py helpers: the LV case's meshes are nested, the patch sits on the
EPI node under the tool, and the error metric is zero for the reference and scales with an offset."""

import tomllib

import numpy as np
import pytest

from experiments import multiresolution as mr
from experiments.multiresolution import ROOT


def _lv_cfg():
    return tomllib.loads((ROOT / "configs" / "multiresolution_lv.toml").read_text())


def test_lv_meshes_nested_and_patch_on_epi():
    cfg = _lv_cfg()
    st = dict(cfg["study"], reference_level=1)  # level 2 (88 608 tets) is too big for a unit test
    coarse, uniform, reference = mr.meshes(st)
    assert (coarse.n_tets, uniform[0].n_tets) == (1326, 10920)
    d = np.linalg.norm(reference.points[None] - coarse.points[:, None], axis=-1).min(axis=1)
    assert d.max() < 1e-9  # every coarse node is a node of the refined LV
    c = np.asarray(mr.patch_centre(coarse, cfg))
    epi = coarse.points[coarse.node_sets["EPI"]]
    assert np.min(np.linalg.norm(epi - c, axis=1)) < 1e-12
    np.testing.assert_allclose(c, [9.1819, 0.0, -7.9227], atol=1e-3)  # the node the config's tool aims at


def test_errors_metric():
    X = np.random.default_rng(0).normal(size=(20, 3))
    t = np.linspace(0.0, 1.0, 4)
    u = np.random.default_rng(1).normal(size=(4, 20, 3))
    F = np.array([1.0, 2.0, 3.0])
    ref = {"label": "ref", "_X": X, "_x": X + u, "_t": t, "_F": F, "reaction": 3.0}
    off = dict(ref, label="off", _x=X + 1.1 * u, _F=1.1 * F, reaction=3.3)
    rows = mr.errors([off], ref, X[:5])
    assert rows[1]["disp_error_near_contact"] == 0.0 and rows[1]["reaction_error"] == 0.0
    np.testing.assert_allclose([rows[0]["disp_error_near_contact"], rows[0]["reaction_error"],
                                rows[0]["reaction_end_error"]], 0.1, rtol=1e-12)
    assert "_x" not in rows[0] and rows[0]["n_probes"] == 5
    # against a limit: the same metric, relative to the limit's RMS (here the offset row itself)
    lim = mr.errors([off], ref, X[:5], limit=(1.1 * u[1:, :5], 1.1 * F))
    assert lim[0]["disp_error_near_contact_vs_limit"] < 1e-15 and lim[0]["reaction_error_vs_limit"] < 1e-15
    np.testing.assert_allclose([lim[1]["disp_error_near_contact_vs_limit"], lim[1]["reaction_error_vs_limit"]],
                               0.1 / 1.1, rtol=1e-12)


def test_richardson_recovers_the_limit_and_order_of_a_geometric_sequence():
    """u_k = u∞ + C·2^(−p k)·g (nested meshes h, h/2, h/4): the limit and the order come back exactly;
    a sequence whose differences grow is refused."""
    rng = np.random.default_rng(3)
    u_inf, g = rng.normal(size=(5, 4, 3)), rng.normal(size=(5, 4, 3))
    for p in (0.6, 1.0, 2.0):
        seq = [u_inf + 0.3 * 2.0 ** (-p * k) * g for k in range(3)]
        lim, order = mr.richardson(*seq)
        np.testing.assert_allclose(lim, u_inf, atol=1e-12)
        assert abs(order - p) < 1e-12
    with pytest.raises(ValueError, match="do not shrink"):
        mr.richardson(u_inf, u_inf + g, u_inf - g)


def test_cached_reference_reused_only_for_the_same_inputs(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"label": "reference FE", "wall_per_sim_second": float("nan"), "_x": np.ones((2, 3, 3)) * len(calls),
                "_X": np.zeros((3, 3)), "_F": np.arange(2.0), "_t": np.arange(3.0)}

    path = tmp_path / "ref.npz"
    a = mr.cached_reference(path, {"mesh": [1, 2], "dt_fraction": 0.9}, compute)
    b = mr.cached_reference(path, {"dt_fraction": 0.9, "mesh": [1, 2]}, compute)  # same key, other order
    assert len(calls) == 1 and np.array_equal(a["_x"], b["_x"]) and b["label"] == "reference FE"
    assert np.isnan(b["wall_per_sim_second"])
    c = mr.cached_reference(path, {"mesh": [1, 2], "dt_fraction": 0.5}, compute)  # an input changed
    assert len(calls) == 2 and c["_x"][0, 0, 0] == 2


def test_refinement_takes_per_spacing_quadrature_and_radius():
    st = dict(_lv_cfg()["study"], spacings=[1.5, 0.75], subdivisions=[0, 1], gauss=4, patch_radius=[5.0, 6.0],
              min_removed_share=[0.1, 0.5])
    assert (mr.refinement(st, 1.5).subdivisions, mr.refinement(st, 0.75).subdivisions) == (0, 1)
    assert mr.refinement(st, 0.75).gauss == 4 and mr.refinement(st, 0.75).spacing == 0.75
    assert (mr.refinement(st, 1.5).radius, mr.refinement(st, 0.75).radius) == (5.0, 6.0)
    assert (mr.refinement(st, 1.5).min_removed_share, mr.refinement(st, 0.75).min_removed_share) == (0.1, 0.5)
    assert mr.refinement(dict(st, patch_radius=4.0), 0.75).radius == 4.0  # a scalar serves every spacing


def test_based_patches_take_their_own_keys_and_refuse_an_incomplete_entry():
    st = _lv_cfg()["study"]
    (label, base, ref), = mr.based_patches(dict(st, based_patches=[
        {"spacing": 0.75, "base_level": 1, "patch_radius": 4.0, "subdivisions": 0, "min_removed_share": 0.1}]))
    assert label == "level 1 FE + EFG h=0.75" and base.n_tets == 10920
    assert (ref.spacing, ref.radius, ref.subdivisions, ref.min_removed_share) == (0.75, 4.0, 0, 0.1)
    assert ref.gauss == st["gauss"]  # what the entry leaves out comes from the study
    with pytest.raises(ValueError, match=r"based_patches\[0\].*base_level"):
        mr.based_patches(dict(st, based_patches=[{"spacing": 0.75}]))


def test_mode_clusters_and_mac_see_through_a_rotated_degenerate_pair():
    from experiments.multiresolution_modes import clusters, mac

    assert clusters([1.0, 1.005, 2.0, 3.0, 3.01]) == [[0, 1], [2], [3, 4]]
    rng = np.random.default_rng(0)
    psi = np.linalg.qr(rng.normal(size=(30, 3)))[0].T.reshape(3, 10, 3)  # three orthonormal modes
    c, s = np.cos(0.7), np.sin(0.7)
    phi = np.stack([c * psi[0] + s * psi[1], -s * psi[0] + c * psi[1], -2.0 * psi[2]])  # the pair rotated
    idx = (np.arange(10), np.arange(10))
    M = mac(phi, psi, idx)
    np.testing.assert_allclose(M[:2, :2].sum(axis=1), 1.0, atol=1e-12)  # each lies in the pair's plane
    assert M[0, 0] < 0.7 and M[2, 2] == pytest.approx(1.0) and M[2, :2].max() < 1e-12  # scale-free
    np.testing.assert_allclose(mac(psi, psi, idx), np.eye(3), atol=1e-12)
