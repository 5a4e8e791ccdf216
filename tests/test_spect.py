"""Synthetic gated SPECT (identify.spect, identify.phantom): occupancy, PSF, counts, study files.

Bounds and why:
- occupancy: the signed-crossing voxeliser is exact along k and samples s² columns across, so the
  occupied volume of a closed mesh matches its volume to < 0.2 % at s = 3 (discretisation of the
  columns only), and fractions stay in [0, 1];
- PSF: the second moment of a rendered small cube is σ² + (cube² + voxel²)/12 per axis (Gaussian
  blur of a box-averaged object); the recovered FWHM is within 2 %;
- Poisson: over 400 seeds each voxel's mean and variance match λ within 5 standard errors
  (mean: sqrt(λ/n); variance: λ sqrt(2/n) + the λ² term for small λ), and the averages within 2 %;
- the phantom: a realistic ejection (30–60 %) with systolic wall thickening, and a ground truth
  that matches its images frame by frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math

import h5py
import jax
import numpy as np
import pytest

import heartfem as hf
from identify.cli import main
from identify.config import PhantomConfig, PhantomConfigError, load_phantom_config
from identify.formats import read_study, write_study
from identify.phantom import lv_mesh, lv_volumes, make_phantom
from identify.spect import (
    Grid,
    Study,
    StudyError,
    closed_surfaces,
    poisson_counts,
    render_frame,
    voxelize,
)

SMALL = PhantomConfig(
    name="test_small",
    geometry={"n_circ": 16, "n_long": 8, "n_trans": 2},
    cycle={"frames": 8},
    scanner={"voxel": 6.4, "matrix": 28},
)


@contextlib.contextmanager
def _x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.fixture(scope="module")
def study():
    with _x64():
        return make_phantom(SMALL)


# --------------------------------------------------------------------------------------------
# occupancy and rendering
# --------------------------------------------------------------------------------------------


def test_voxelize_volumes_are_exact_to_the_column_sampling():
    mesh = lv_mesh(n_circ=16, n_long=8, n_trans=2)
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    x = mesh.points @ q.T + rng.uniform(-3, 3, 3)  # an oblique, off-grid heart
    grid = Grid.centered(64, 3.0)
    S = closed_surfaces(mesh.tets, mesh.face_set("ENDO"))
    wall = sum(voxelize(x, f, grid, 3) for _, f in S["levels"])
    xc = np.concatenate([x, x[S["rim"]].mean(0)[None]])
    cav = voxelize(xc, S["cavity"], grid, 3)
    assert wall.sum() * grid.voxel_volume == pytest.approx(mesh.total_volume(), rel=2e-3)
    assert cav.sum() * grid.voxel_volume == pytest.approx(hf.cavity_volume(mesh), rel=2e-3)
    assert wall.min() > -1e-9 and (wall + cav).max() < 1 + 1e-9  # disjoint fractions
    # the occupancy's centroid is the wall's centroid (volume-weighted tet centroids)
    c_vox = (grid.to_world(np.argwhere(np.ones(grid.shape))) * wall.reshape(-1, 1)).sum(0) / wall.sum()
    vol = mesh.volumes()
    c_true = (x[mesh.tets].mean(1) * vol[:, None]).sum(0) / vol.sum()
    assert np.linalg.norm(c_vox - c_true) < 0.05  # mm


def test_psf_fwhm_and_activity_levels():
    # a 4 mm cube (Kuhn tets) with no cavity, background 0: the image is the blurred cube
    cube = hf.shapes.column(n=1, size=(4.0, 4.0, 4.0))
    x = cube.points + np.array([0.37, -0.61, 0.23]) - 2.0
    grid = Grid.centered(40, 2.0)
    fwhm = 10.0
    img = render_frame(cube.tets, x, np.zeros((0, 3), int), grid, blood=0.0, background=0.0, fwhm=fwhm)
    assert img.sum() * grid.voxel_volume == pytest.approx(64.0, rel=1e-3)  # activity conserved
    pts = grid.to_world(np.argwhere(np.ones(grid.shape)))
    w = img.reshape(-1)
    c = (pts * w[:, None]).sum(0) / w.sum()
    var = ((pts - c) ** 2 * w[:, None]).sum(0) / w.sum()
    sigma2 = var - 4.0**2 / 12 - 2.0**2 / 12  # minus the cube's and the voxel's box variances
    assert np.sqrt(8 * math.log(2) * sigma2) == pytest.approx([fwhm] * 3, rel=0.02)
    # no blur: myocardium 1, cavity = blood, outside = background, exactly where fully inside
    mesh = lv_mesh(n_circ=16, n_long=8, n_trans=2)
    g = Grid.centered(48, 4.0, (0, 0, -25))
    a = render_frame(mesh.tets, mesh.points, mesh.face_set("ENDO"), g, blood=0.2, background=0.05, fwhm=0.0,
                     oversample=1)
    r = np.hypot(*g.to_world(np.argwhere(np.ones(g.shape)))[:, :2].T).reshape(g.shape)
    z = g.to_world(np.argwhere(np.ones(g.shape)))[:, 2].reshape(g.shape)
    assert np.allclose(a[(r < 18) & (np.abs(z + 20) < 10)], 0.2)  # deep in the cavity
    assert np.allclose(a[(r > 27) & (r < 30) & (np.abs(z + 20) < 6)], 1.0)  # inside the wall
    assert np.allclose(a[z > 22], 0.05)  # above the open valve plane: background only


def test_perfusion_defect_lowers_the_sector_counts(study):
    # (the study fixture first: an uptake defect leaves the motion alone, so this phantom reuses the
    # fixture's simulated cycle from identify.phantom's motion cache instead of simulating it again)
    with _x64():
        st = make_phantom(SMALL.replace(uptake={"defect": {"factor": 0.3}}, scanner={"noise": False}))
    tr = st.truth
    assert set(np.unique(tr.uptake)) == {0.3, 1.0}
    # counts at the defect's wall centroids vs the healthy ones (same frame, no noise)
    c = np.asarray(tr.x[0])[tr.tets].mean(1)
    from scipy.ndimage import map_coordinates

    val = map_coordinates(st.images[0], st.grid.to_index(c).T, order=1)
    assert np.median(val[tr.uptake < 1]) < 0.75 * np.median(val[tr.uptake == 1])


# --------------------------------------------------------------------------------------------
# counts and noise
# --------------------------------------------------------------------------------------------


def test_poisson_statistics_and_seeds():
    lam = np.broadcast_to(np.linspace(0.5, 80.0, 6 * 5 * 4).reshape(1, 6, 5, 4), (2, 6, 5, 4))
    n = 400
    draws = np.stack([poisson_counts(lam, seed) for seed in range(n)])  # (n, 2, 6, 5, 4)
    mean, var = draws.mean(0), draws.var(0, ddof=1)
    se_mean = np.sqrt(lam / n)
    se_var = np.sqrt((2 * lam**2 + lam) / n)
    assert np.all(np.abs(mean - lam) < 5 * se_mean)
    assert np.all(np.abs(var - lam) < 5 * se_var)
    assert np.mean(mean / lam) == pytest.approx(1.0, abs=0.01)
    assert np.mean(var / lam) == pytest.approx(1.0, abs=0.03)
    assert np.array_equal(poisson_counts(lam, 7), poisson_counts(lam, 7))
    assert not np.array_equal(poisson_counts(lam, 7), poisson_counts(lam, 8))
    assert np.array_equal(draws[0], np.round(draws[0]))  # integer counts


def test_seeded_phantoms_are_identical(study):
    with _x64():
        again = make_phantom(SMALL)
        other = make_phantom(SMALL.replace(seed=SMALL.seed + 1))
    assert np.array_equal(study.images, again.images)
    assert not np.array_equal(study.images, other.images)
    assert np.array_equal(study.truth.expected, other.truth.expected)  # noise is the only difference


# --------------------------------------------------------------------------------------------
# the phantom
# --------------------------------------------------------------------------------------------


def test_phantom_cycle_is_a_realistic_beat(study):
    tr = study.truth
    v = tr.cavity_volumes()
    ef = (v.max() - v.min()) / v.max()
    assert 0.45 < ef < 0.70  # a contracting wall against the aorta: real hearts eject 55–65 %
    # ED at the R wave (gate 0 is the mean over isovolumic contraction and the first ejection, so
    # the refilled last gate is as large), ES at ~35 % of R–R
    assert np.argmax(v) in (0, len(v) - 1) and 2 <= np.argmin(v) <= 4
    exact_cav, _ = lv_volumes()
    assert v.max() == pytest.approx(exact_cav, rel=0.05)  # human-sized: ~107 mL
    # the wall nearly keeps its volume (ν = 0.48: a perfused myocardium loses 5–10 % in systole) and thickens
    m = tr.mesh()
    wall = [hf.TetMesh(xf, m.tets).total_volume() for xf in tr.x]
    assert np.ptp(wall) / wall[0] < 0.2
    es = int(np.argmin(v))
    R, t = tr.heart_to_world[:3, :3], tr.heart_to_world[:3, 3]
    heart = (tr.x - t) @ R  # back to the heart frame (axis +z)
    mid = np.abs(heart[0, :, 2] + 20.0) < 12.0  # mid-ventricular rings at end-diastole (rest)

    def radius(name, f):
        sel = np.intersect1d(m.node_set(name), np.flatnonzero(mid))
        return np.hypot(heart[f, sel, 0], heart[f, sel, 1]).mean()

    assert radius("ENDO", es) < 0.85 * radius("ENDO", 0)
    # systolic thickening, as real hearts' (30–50 %; the paper's passive suction gave ~6 %)
    thick = (radius("EPI", es) - radius("ENDO", es)) / (radius("EPI", 0) - radius("ENDO", 0))
    assert thick > 1.15, thick  # measured 1.22 on this P1 mesh (P1 locks: less than the P2 truth)
    # the ground truth matches the images, in world coordinates inside the field of view
    assert tr.x.shape == (study.n_frames, m.n_nodes, 3)
    idx = study.grid.to_index(tr.x.reshape(-1, 3))
    assert idx.min() > 0 and (idx.max(0) < np.asarray(study.grid.shape) - 1).all()
    assert np.all(study.images >= 0) and study.meta["fwhm_mm"] == 10.0


def test_phantom_config_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scanner]\nvoxl = 3.0\n")
    with pytest.raises(PhantomConfigError, match=r"bad.toml: scanner.voxl: unknown key 'voxl'; did you mean 'voxel'"):
        load_phantom_config(bad)
    with pytest.raises(PhantomConfigError, match="endo < epi"):
        PhantomConfig.from_dict({"geometry": {"endo": [40, 60]}})
    with pytest.raises(PhantomConfigError, match="field of view"):
        with _x64():
            make_phantom(SMALL.replace(scanner={"matrix": 10}))
    cfg = load_phantom_config("configs/phantom_default.toml")
    assert cfg.model_dump(exclude={"name", "description"}) == PhantomConfig().model_dump(exclude={"name", "description"})


# --------------------------------------------------------------------------------------------
# study files
# --------------------------------------------------------------------------------------------


def test_hdf5_round_trip_with_truth(study, tmp_path):
    p = tmp_path / "s.h5"
    write_study(p, study)
    back = read_study(p)
    assert np.array_equal(back.images, study.images)
    assert back.grid.same_as(study.grid)
    assert np.array_equal(back.frame_times, study.frame_times)
    for k in ("points", "tets", "x", "params", "uptake", "expected", "heart_to_world", "pressure"):
        assert np.allclose(getattr(back.truth, k), getattr(study.truth, k)), k
    assert back.truth.info["config"]["name"] == "test_small"
    assert np.allclose(back.truth.cavity_volumes(), study.truth.cavity_volumes())


def test_stiff_defect_truth_is_per_element_and_round_trips(study, tmp_path):
    """A defect with ``stiffness`` 3: θ per tet in the truth (μ × 3 exactly in the defect), its
    motion differs from the same patient with normal mechanics, HDF5 keeps it, a bad one is refused."""
    with _x64():
        stiff = make_phantom(SMALL.replace(uptake={"defect": {"factor": 0.5, "stiffness": 3.0}}))
        plain = make_phantom(SMALL.replace(uptake={"defect": {"factor": 0.5}}))
    tr = stiff.truth
    assert plain.truth.element_params is None and np.array_equal(plain.truth.x, study.truth.x)
    d = tr.uptake < 1
    assert 0 < d.sum() < d.size // 2
    assert np.allclose(tr.element_params[d, 1], 3 * tr.params[1]) and np.allclose(tr.element_params[~d, 1], tr.params[1])
    assert np.allclose(tr.element_params[:, [0, 2, 3]], tr.params[[0, 2, 3]])
    moved = np.linalg.norm(tr.x - plain.truth.x, axis=-1).max(axis=1)
    assert moved.max() > 0.5  # mm: the stiff sector moves less
    p = tmp_path / "stiff.h5"
    write_study(p, stiff)
    assert np.array_equal(read_study(p).truth.element_params, tr.element_params)
    bad = dataclasses.replace(tr, element_params=tr.element_params[:-1])
    with pytest.raises(StudyError, match=r"truth/element_params must be \(E, 4\)"):
        bad.check(stiff.n_frames, stiff.grid.shape, "s")


def test_nifti_and_dicom_round_trips(study, tmp_path):
    p = tmp_path / "s.nii.gz"
    write_study(p, study)
    back = read_study(p)
    assert np.array_equal(back.images, study.images) and back.grid.same_as(study.grid, tol=1e-4)
    assert np.allclose(back.frame_times, study.frame_times) and back.truth is None
    d = tmp_path / "s.dcm"
    write_study(d, study)
    back = read_study(d)
    assert np.array_equal(back.images, study.images) and back.grid.same_as(study.grid, tol=1e-4)
    assert np.allclose(back.frame_times, study.frame_times)
    with pytest.raises(StudyError, match="integer counts"):
        write_study(tmp_path / "e.dcm", study.with_images(study.truth.expected))


def _write_bad(path, study, **edit):
    write_study(path, study)
    with h5py.File(path, "a") as f:
        for key, value in edit.items():
            del f[key]
            if value is not None:
                f[key] = value


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"frame_times": np.arange(7) / 8.0}, r"frame_times has 7 entries but images have 8 frames"),
        ({"images": None}, r"dataset 'images' is missing"),
        ({"spacing": np.array([6.4, 6.4])}, r"dataset 'spacing' must have shape \(3,\)"),
        ({"spacing": np.array([6.4, -1.0, 6.4])}, r"spacing must be three positive"),
        ({"truth/x": np.zeros((7, 10, 3))}, r"truth/x has shape \(7, 10, 3\), expected \(8, \d+, 3\)"),
        ({"truth/expected": np.zeros((8, 5, 5, 5))}, r"truth/expected has shape"),
    ],
)
def test_malformed_hdf5_is_refused(study, tmp_path, edit, message):
    p = tmp_path / "bad.h5"
    _write_bad(p, study, **edit)
    with pytest.raises(StudyError, match=r"bad\.h5: .*" + message):
        read_study(p)


def test_nan_counts_and_other_bad_files(study, tmp_path):
    img = np.array(study.images)
    img[3, 5, 6, 7] = np.nan
    p = tmp_path / "nan.h5"
    _write_bad(p, study, images=img)
    with pytest.raises(StudyError, match=r"nan\.h5: images frame 3 holds 1 non-finite value.*\(5, 6, 7\)"):
        read_study(p)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(StudyError, match="junk.h5: not a readable HDF5 file"):
        read_study(junk)
    with pytest.raises(StudyError, match="no such file"):
        read_study(tmp_path / "missing.h5")
    with pytest.raises(StudyError, match="unknown study format"):
        read_study(tmp_path / "s.txt")
    # NIfTI: missing and mismatched sidecars
    n = tmp_path / "s.nii"
    write_study(n, study)
    side = tmp_path / "s.json"
    side.write_text(json.dumps({"frame_times": [0.0, 0.1]}))
    with pytest.raises(StudyError, match=r"s.json: frame_times has 2 entries but .*s.nii has 8 frames"):
        read_study(n)
    side.unlink()
    with pytest.raises(StudyError, match="no frame-time sidecar"):
        read_study(n)
    # DICOM: a missing frame
    import pydicom

    d = tmp_path / "s.dcm"
    write_study(d, study)
    ds = pydicom.dcmread(d)
    sv = list(ds.SliceVector)
    sv[5] = sv[4]
    ds.SliceVector = sv
    ds.save_as(d)
    with pytest.raises(StudyError, match=r"s.dcm: frame for time slot 1, slice 6 is missing"):
        read_study(d)
    # arrays: negative counts, non-increasing times
    with pytest.raises(StudyError, match="negative count"):
        Study(-np.ones((2, 3, 3, 3)), Grid((3, 3, 3), (1, 1, 1)), [0, 1])
    with pytest.raises(StudyError, match="increase strictly"):
        Study(np.ones((2, 3, 3, 3)), Grid((3, 3, 3), (1, 1, 1)), [0, 0])


def test_cli_phantom_and_errors(tmp_path, capsys):
    cfg = tmp_path / "p.toml"
    cfg.write_text('name = "cli"\n[geometry]\nn_circ = 16\nn_long = 8\n[cycle]\nframes = 8\n'
                   '[scanner]\nmatrix = 28\nnoise = false\n')
    out = tmp_path / "st.h5"
    with _x64():  # the command enables float64 for its run; restore the test session's setting
        assert main(["phantom", str(cfg), "--out", str(out), "--quiet"]) == 0
    assert "EF" in capsys.readouterr().out
    st = read_study(out)
    assert st.n_frames == 8 and st.meta["noise"] is False
    assert st.truth.expected is not None and np.allclose(st.images, st.truth.expected)
    bad = tmp_path / "bad.toml"
    bad.write_text("[cycle]\nframez = 8\n")
    assert main(["phantom", str(bad), "--out", str(out)]) == 2
    assert "identify: error: " in capsys.readouterr().err
    assert main(["phantom", str(tmp_path / "none.toml"), "--out", str(out)]) == 2
    assert "no such config file" in capsys.readouterr().err


@pytest.mark.parametrize("old, name, new", [
    ("identify.spect", "read_study", "identify.formats"),
    ("identify.surfaces", "write_surfaces", "identify.formats"),
    ("identify.surfaces", "closest_on_triangles", "identify.geometry"),
    ("identify.phantom", "load_phantom_config", "identify.config"),
    ("identify.job", "load_fit_config", "identify.config"),
])
def test_moved_names_still_import_with_a_warning(old, name, new):
    """Names that moved in the split of identify (issue 16) keep their old import path one release."""
    import importlib

    with pytest.warns(DeprecationWarning, match=rf"{old}\.{name} moved to {new}\.{name}"):
        got = getattr(importlib.import_module(old), name)
    assert got is getattr(importlib.import_module(new), name)
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        getattr(importlib.import_module(old), "no_such_name")


def test_cached_phantom_is_made_once_and_read_back_unchanged(study, tmp_path, monkeypatch):
    """The cache makes a config's study once: the second call reads the file (make_phantom is not
    called), both give the study make_phantom gives (counts bit-equal, truth as stored), another
    seed is another entry, and an unreadable entry is made again."""
    import identify.phantom as ph

    made = []
    real = ph.make_phantom

    def counting(cfg, **kw):
        made.append(cfg.seed)
        return study if cfg == SMALL else real(cfg, **kw)

    monkeypatch.setattr(ph, "make_phantom", counting)
    first, how1 = ph.cached_phantom(SMALL, folder=tmp_path)
    again, how2 = ph.cached_phantom(SMALL, folder=tmp_path)
    assert (how1, how2) == ("made", "cached") and made == [SMALL.seed]
    for s in (first, again):
        assert np.array_equal(s.images, study.images) and np.array_equal(s.frame_times, study.frame_times)
        assert np.allclose(s.truth.x, study.truth.x) and np.array_equal(s.truth.params, study.truth.params)
        assert s.source == study.source
    assert np.array_equal(first.truth.x, again.truth.x)  # warm and cold runs see the same numbers
    (entry,) = tmp_path.glob("*.h5")
    assert entry.stem == ph.phantom_key(SMALL) != ph.phantom_key(SMALL.replace(seed=SMALL.seed + 1))
    entry.write_bytes(b"not hdf5")
    _, how3 = ph.cached_phantom(SMALL, folder=tmp_path)
    assert how3 == "made" and made == [SMALL.seed] * 2 and not list(tmp_path.glob(".*"))


def test_the_cache_key_reads_code_not_documentation(tmp_path):
    """A phantom's cache key digests the packages' code: a docstring or comment edit keeps the key
    (no 26-minute re-make for a documentation change), a code edit changes it."""
    from identify.phantom import _code_of

    base = 'def f(x):\n    """Doc."""\n    return x + 1  # one\n'
    (tmp_path / "a.py").write_text(base)
    (tmp_path / "b.py").write_text(base.replace("Doc.", "Other words.").replace("# one", "# two"))
    (tmp_path / "c.py").write_text(base.replace("x + 1", "x + 2"))
    a, b, c = (_code_of(tmp_path / f"{k}.py") for k in "abc")
    assert a == b != c
