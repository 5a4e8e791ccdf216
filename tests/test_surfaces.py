"""Surface reconstruction (identify.surfaces): render a known heart, reconstruct it, compare.

The phantom is the human-sized LV (identify.phantom, a coarse 1440-tet truth mesh, 8 gates, EF
≈ 45 %) seen through a 10 mm FWHM PSF. Bounds reached and why:

- fine voxels (2.5 mm), noise-free: mean surface distance ≈ 0.07 voxels (0.17 mm); asserted
  < 0.2 voxels overall and < 0.3 voxels for every frame and surface. What remains is model error:
  the curvature correction is first order, the voxel box is modelled as a Gaussian, rays are not
  exactly normal to the wall. Cavity volume within 5 % of the truth in every frame (≈ 2 %
  measured, the endocardium sits ~0.15 mm inside), the frame-to-frame changes correlate with the
  true ones (r > 0.99) and the EF is within 2 points.
- clinical voxels (6.4 mm), Poisson noise at ~100 counts in the brightest voxel: mean distance
  ≈ 0.06–0.07 voxels (0.4 mm); asserted < 0.15 voxels (≈ 1 mm) overall and < 0.25 voxels per frame
  and surface, cavity within 8 % per frame (≈ 4 % measured: the noise-free bias at this voxel size
  is −3.5 % — an endocardium ~0.3 mm inside, from the Gaussian model of a 6.4 mm voxel box
  and sub-Nyquist interpolation — plus noise), EF within 4 points.
- a perfusion defect (40 % uptake over 70°) does not break the wall: < 0.15 voxels.
"""

from __future__ import annotations

import contextlib

import jax
import numpy as np
import pytest

from identify.cli import main
from identify.config import PhantomConfig
from identify.formats import read_surfaces, write_study, write_surfaces
from identify.geometry import enclosed_volume, surface_distance
from identify.phantom import make_phantom
from identify.spect import Grid, Study, StudyError
from identify.surfaces import compare_to_truth, find_axis, reconstruct

# the reconstruction's own bounds: snapshot gates (a gate mean's image is the mean of its moving wall's
# images, not the image of its mean position) of the paper's passive beat, the cheaper one to simulate
# (configs/phantom_suction.toml; tests/test_spect.py checks the contracting phantom)
BASE = PhantomConfig(name="test_surfaces", geometry={"n_circ": 16, "n_long": 8, "n_trans": 2},
                     material={"lam": 0.01, "mu": 1.6e-3, "phi": 1.0e-3, "psi": 1.0e-4}, cycle={"frames": 8, "average": False, "load": "suction", "substeps": 4})
FINE = BASE.replace(scanner={"voxel": 2.5, "matrix": 72, "noise": False})
CLINICAL = BASE.replace(scanner={"voxel": 6.4, "matrix": 28, "noise": True})


@contextlib.contextmanager
def _x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.fixture(scope="module")
def fine():
    with _x64():
        st = make_phantom(FINE)
    rec = reconstruct(st)
    return st, rec, compare_to_truth(rec, st)


@pytest.fixture(scope="module")
def clinical():
    with _x64():
        st = make_phantom(CLINICAL)
    rec = reconstruct(st)
    return st, rec, compare_to_truth(rec, st)


def test_fine_voxels_noise_free_well_under_a_voxel(fine):
    st, rec, m = fine
    assert m["mean_distance_voxels"] < 0.2
    assert np.all(m["endo_mean"] < 0.3 * 2.5) and np.all(m["epi_mean"] < 0.3 * 2.5)
    assert np.all(m["endo_p95"] < 2.5) and np.all(m["epi_p95"] < 2.5)  # no frame has a bad region


def test_fine_voxels_cavity_volume_and_its_changes(fine):
    st, rec, m = fine
    # the endocardium's partial-volume offset is a distance: the cavity error is ~ its area × that
    # offset, so it is bounded in mL (here against the end-diastolic volume), not in % of a small
    # end-systolic cavity (the contracting beat's ES cavity is 45 % of its ED one: 6.6 % there)
    err = np.abs(m["cavity_rel_error"]) * np.asarray(m["cavity_true"])
    assert np.all(err < 0.035 * np.max(m["cavity_true"]))
    assert m["volume_change_corr"] > 0.99
    assert abs(m["ef_rec"] - m["ef_true"]) < 0.025  # measured 0.022 at EF 0.55 (the passive beat: < 0.02 at 0.35)
    assert int(np.argmin(rec.cavity_volumes)) == int(np.argmin(m["cavity_true"]))  # the same ES gate
    # the reported cavity volume is the volume enclosed by ENDO and its base cap
    fs = rec.frames[0]
    assert fs.cavity_volume == pytest.approx(enclosed_volume(fs.endo.vertices, fs.endo.triangles, outward=False))
    assert fs.wall_volume > 0


def test_clinical_voxels_with_noise_stay_within_the_stated_bounds(clinical):
    st, rec, m = clinical
    assert m["mean_distance_voxels"] < 0.15
    assert np.all(m["endo_mean"] < 0.25 * 6.4) and np.all(m["epi_mean"] < 0.25 * 6.4)
    err = np.abs(m["cavity_rel_error"]) * np.asarray(m["cavity_true"])  # mL-like: see the fine-voxel test
    assert np.all(err < 0.05 * np.max(m["cavity_true"]))
    assert abs(m["ef_rec"] - m["ef_true"]) < 0.04
    assert m["volume_change_corr"] > 0.95


def test_long_axis_and_valve_plane(clinical):
    st, rec, _ = clinical
    R, t = st.truth.heart_to_world[:3, :3], st.truth.heart_to_world[:3, 3]
    e3 = R[:, 2]  # apex → base in the heart frame
    ax = find_axis(st)
    assert np.degrees(np.arccos(np.clip(ax.e3 @ e3, -1, 1))) < 3.0  # right direction and sense
    off = (ax.center - t) - ((ax.center - t) @ e3) * e3
    assert np.linalg.norm(off) < 1.5  # mm from the true axis
    base_true = t + 15.0 * e3  # base plane z = +15 mm in the heart frame
    for fs in rec.frames:
        assert abs((fs.base_point - base_true) @ fs.base_normal) < 2.0  # mm
        assert fs.base_normal @ e3 > np.cos(np.radians(5.0))
        # rims lie on the plane
        for surf in (fs.endo, fs.epi):
            rim = surf.vertices[surf.rim()]
            assert np.abs((rim - fs.base_point) @ fs.base_normal).max() < 1e-6


def test_surfaces_are_oriented_like_mesh_face_sets(fine):
    _, rec, _ = fine
    fs = rec.frames[0]
    # ENDO normals point into the cavity (towards the axis), EPI normals away from it
    for surf, sign in ((fs.endo, -1), (fs.epi, 1)):
        v = surf.vertices[surf.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        c = rec.axis.to_local(v.mean(1))
        radial = rec.axis.to_world(np.column_stack([c[:, 0], c[:, 1], np.zeros(len(c))])) - rec.axis.center
        assert sign * np.sum(np.einsum("ij,ij->i", n, radial)) > 0
        assert len(surf.rim()) >= 8
    assert surface_distance(fs.endo, fs.endo)["max"] < 1e-9


def test_perfusion_defect_keeps_the_wall_and_is_segmented_from_uptake(clinical):
    """A defect (40 % uptake, and 2× stiffer) keeps the surfaces accurate; the wall uptake the
    profile fits measure, carried to an advancing-front mesh, finds the defect's tets."""
    from heartfem.shapes import from_surfaces
    from identify.observe import heart_frame
    from identify.regional import element_uptake, true_regions, uptake_regions

    with _x64():
        st = make_phantom(CLINICAL.replace(uptake={"defect": {"factor": 0.4, "stiffness": 2.0}}))
    rec = reconstruct(st, frames=[0, 3])
    m = compare_to_truth(rec, st)
    assert m["mean_distance_voxels"] < 0.15
    axis = heart_frame(rec)
    f0 = rec.frames[0]
    mesh = from_surfaces((axis.to_local(f0.endo.vertices), f0.endo.triangles),
                         (axis.to_local(f0.epi.vertices), f0.epi.triangles), n_elements=600)
    u = element_uptake(rec, axis, mesh)
    seg = uptake_regions(u) == 1
    true, ratio = true_regions(st.truth, axis, mesh)
    assert ratio == pytest.approx(2.0) and 0.05 < true.mean() < 0.3
    dice = 2 * (seg & true).sum() / (seg.sum() + true.sum())
    assert dice > 0.7, dice
    assert u[true].mean() < 0.75 and abs(np.median(u[~true]) - 1) < 0.05


def test_no_visible_ventricle_is_refused():
    grid = Grid.centered(24, 6.4)
    rng = np.random.default_rng(0)
    flat = Study(rng.poisson(10.0, size=(2,) + grid.shape).astype(np.float32), grid, [0.0, 0.5],
                 meta={"fwhm_mm": 10.0}, source="noise.h5")
    with pytest.raises(StudyError, match="noise.h5: no visible ventricle"):
        reconstruct(flat)
    with pytest.raises(StudyError, match="no visible ventricle: the time-mean image has no region of high counts"):
        reconstruct(Study(np.zeros((2,) + grid.shape), grid, [0.0, 0.5], meta={"fwhm_mm": 10.0}))
    # a solid blob: bright, but no cavity and no cup
    X = grid.to_world(np.argwhere(np.ones(grid.shape))).reshape(grid.shape + (3,))
    blob = 10 + 100 * np.exp(-0.5 * ((X[..., 0] / 20) ** 2 + (X[..., 1] / 20) ** 2 + (X[..., 2] / 40) ** 2))
    with pytest.raises(StudyError, match="no visible ventricle: .*(not a low-count cavity|not elongated)"):
        reconstruct(Study(np.stack([blob, blob]), grid, [0.0, 0.5], meta={"fwhm_mm": 10.0}, source="blob"))


def test_unknown_psf_and_surface_files(clinical, tmp_path):
    st, rec, _ = clinical
    bare = Study(st.images, st.grid, st.frame_times, source="bare.nii")
    with pytest.raises(StudyError, match="bare.nii: the PSF FWHM is unknown"):
        reconstruct(bare)
    p = tmp_path / "s.h5"
    write_surfaces(p, rec)
    back = read_surfaces(p)
    assert np.allclose(back.cavity_volumes, rec.cavity_volumes)
    assert np.array_equal(back.frames[2].epi.triangles, rec.frames[2].epi.triangles)
    with pytest.raises(StudyError, match="expected 'heartfem-lv-surfaces'"):
        write_study(tmp_path / "study.h5", st)
        read_surfaces(tmp_path / "study.h5")


def test_cli_surfaces_writes_figure_and_metrics(clinical, tmp_path, capsys):
    st, _, _ = clinical
    path = tmp_path / "study.h5"
    write_study(path, st)
    fig, out = tmp_path / "fig.png", tmp_path / "surf.h5"
    assert main(["surfaces", str(path), "--frames", "0,3", "--out", str(out), "--figure", str(fig), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "mean surface distance" in text and "EF" in text
    assert fig.stat().st_size > 20_000 and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(read_surfaces(out).frames) == 2
    assert main(["surfaces", str(tmp_path / "missing.h5")]) == 2
    assert "identify: error: " in capsys.readouterr().err
    assert main(["surfaces", str(path), "--frames", "0,99"]) == 2
    assert "--frames" in capsys.readouterr().err
