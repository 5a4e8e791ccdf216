"""identify fit with the user's own wall mesh (``[mesh] path``, issue 23): a FEniCS-style XDMF in the
study's world coordinates replaces the advancing-front mesh; its refusals name the file and the problem."""

import hashlib
import json

import jax
import numpy as np
import pytest

import heartfem as hf
from heartfem.app.schema import jsonable
from identify.config import FitConfig, FitConfigError, PhantomConfig, load_fit_config
from identify.formats import read_study, write_study
from identify.job import MESH_FILE_TOLERANCE, file_mesh, run_fit
from identify.observe import CycleModel, heart_frame
from identify.phantom import lv_mesh, make_phantom
from identify.surfaces import reconstruct

jax.config.update("jax_enable_x64", True)

MARKERS = {"ENDO": 1, "EPI": 2, "BASE": 3}
#: a coarse synthetic study: 4 gates of an 8 × 4 × 1 linear truth on a 28³ grid of 6.4 mm voxels, snapshots
#: (a gate of 4 averages a quarter of the beat: gate 0 would hold most of the ejection)
PHANTOM = {"name": "tiny", "geometry": {"n_circ": 8, "n_long": 4, "n_trans": 1},
           "material": {"lam": 0.01, "mu": 1.6e-3, "phi": 1.0e-3, "psi": 1.0e-4},  # the paper's passive beat: cheaper
           "cycle": {"frames": 4, "substeps": 2, "average": False, "load": "suction"}, "scanner": {"matrix": 28}}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The study file, its placement (heart → world) and its frame-0 reconstruction."""
    folder = tmp_path_factory.mktemp("study")
    s = make_phantom(PhantomConfig.from_dict(PHANTOM))
    write_study(folder / "study.h5", s)
    rec = reconstruct(read_study(folder / "study.h5"))
    return folder, s.truth.heart_to_world, rec, float(np.mean(s.grid.spacing))


def _placed(mesh, H, shift=(0.0, 0.0, 0.0)):
    """``mesh`` (heart frame) moved into the study's world coordinates by the 4 × 4 placement ``H``."""
    return hf.TetMesh(mesh.points @ H[:3, :3].T + H[:3, 3] + np.asarray(shift), mesh.tets, dict(mesh.node_sets),
                      dict(mesh.face_sets))


def _cfg(name, **mesh):
    return FitConfig.from_dict({"study": {"file": "study.h5"}, "mesh": {"path": name, **mesh}})


def test_fit_runs_on_the_file_mesh_itself(study, monkeypatch):
    """A fit config with ``[mesh] path`` to a dolfinx-layout XDMF (relative to the config file): the
    cycle model is that mesh — every node where the file puts it, moved into the heart frame, none
    added — and the fit lowers the loss; the summary records the file and its sha256."""
    import identify.job

    folder, H, rec, _ = study
    mesh = _placed(lv_mesh(n_circ=8, n_long=4, n_trans=1), H)
    hf.write_mesh(folder / "wall.xdmf", mesh, layout="dolfinx", markers=MARKERS)
    (folder / "fit.toml").write_text('name = "from_file"\n[study]\nfile = "study.h5"\n'
                                     '[mesh]\npath = "wall.xdmf"\nmarkers = {ENDO = 1, EPI = 2, BASE = 3}\n'
                                     '[forward]\nsubsteps = 2\nload = "suction"\naverage = false\n[fit]\nmax_iter = 1\n')
    cfg, where = load_fit_config(folder / "fit.toml")
    models = []

    class Recorded(CycleModel):  # the models the job builds, kept for the test
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            models.append(self)

    monkeypatch.setattr(identify.job, "CycleModel", Recorded)
    s = run_fit(cfg, None, folder=where, log=None)  # no outputs: their own compile is not this test's
    (model,) = models
    axis = heart_frame(rec)  # the job's frame: the same reconstruction of the same file
    assert model.mesh.n_nodes == mesh.n_nodes and np.array_equal(model.mesh.tets, mesh.tets)
    assert np.abs(axis.to_world(model.mesh.points) - mesh.points).max() < 1e-9
    assert sorted(model.mesh.face_sets) == ["BASE", "ENDO", "EPI"]
    m = json.loads(json.dumps(jsonable(s["mesh"])))  # as summary.json holds it
    assert m["source"] == "file" and m["path"] == str((folder / "wall.xdmf").resolve())
    assert m["sha256"] == hashlib.sha256((folder / "wall.xdmf").read_bytes()).hexdigest()
    h5 = folder / "wall.h5"
    assert m["data"] == {str(h5.resolve()): hashlib.sha256(h5.read_bytes()).hexdigest()}
    assert (m["nodes"], m["tets"], m["order"]) == (mesh.n_nodes, mesh.n_tets, 1)
    assert max(m["rest_rms_mm"].values()) < 2.0  # the true rest wall, seen through 6.4 mm voxels
    assert s["config"]["mesh"]["path"] == "wall.xdmf"
    assert np.all(np.isfinite(s["loss_history"])) and s["loss"] < s["loss_history"][0]


def test_a_quadratic_file_mesh_is_moved_into_the_heart_frame(study):
    """A 10-node mesh keeps its order and its nodes; in the heart frame its base lies on z = 0 (the
    frame's origin is on the valve plane) and its apex at −z."""
    folder, H, rec, voxel = study
    world = _placed(lv_mesh(n_circ=10, n_long=5, n_trans=1, order=2), H)  # fine enough for no folding warning
    hf.write_mesh(folder / "wall2.xdmf", world, layout="dolfinx", markers=MARKERS)
    axis = heart_frame(rec)
    mesh, info = file_mesh(_cfg("wall2.xdmf", markers=MARKERS), folder, rec, axis, voxel)
    assert mesh.order == 2 and mesh.n_nodes == world.n_nodes and np.array_equal(mesh.tets, world.tets)
    assert np.abs(axis.to_world(mesh.points) - world.points).max() < 1e-9
    base = mesh.points[mesh.node_set("BASE"), 2]
    assert np.abs(base).max() < voxel and mesh.points[:, 2].min() < -50.0
    assert info["source"] == "file" and max(info["rest_rms_mm"].values()) < 2.0


def test_refusals_name_the_file_and_the_problem(study):
    folder, H, rec, voxel = study
    axis = heart_frame(rec)
    lv = lv_mesh(n_circ=8, n_long=4, n_trans=1)
    # a mesh without a BASE set: the sets it has are listed
    no_base = hf.TetMesh(lv.points, lv.tets, face_sets={k: lv.face_set(k) for k in ("ENDO", "EPI")})
    hf.write_mesh(folder / "nobase.xdmf", _placed(no_base, H), layout="dolfinx", markers={"ENDO": 1, "EPI": 2})
    with pytest.raises(FitConfigError, match=r"nobase\.xdmf: the fit needs the face sets ENDO, EPI, BASE; BASE is "
                                             r"missing \(face sets found: \['ENDO', 'EPI'\]"):
        file_mesh(_cfg("nobase.xdmf", markers={"ENDO": 1, "EPI": 2}), folder, rec, axis, voxel)
    # four voxels off to one side: the distances are given, and the limit
    shift = 4.0 * voxel
    hf.write_mesh(folder / "moved.xdmf", _placed(lv, H, (shift, 0.0, 0.0)), layout="dolfinx", markers=MARKERS)
    with pytest.raises(FitConfigError, match=r"moved\.xdmf: the mesh's surfaces lie far from the study's frame-0 "
                                             r"surfaces: RMS distance of its ENDO nodes [\d.]+ mm") as err:
        file_mesh(_cfg("moved.xdmf", markers=MARKERS), folder, rec, axis, voxel)
    rms = [float(v) for v in __import__("re").findall(r"(?:ENDO|EPI) nodes ([\d.]+) mm", str(err.value))]
    assert len(rms) == 2 and min(rms) > MESH_FILE_TOLERANCE * voxel and max(rms) < 1.2 * shift
    assert f"at most {MESH_FILE_TOLERANCE:g} voxels" in str(err.value)
    # the heart frame instead of the scanner's: said so
    local = hf.TetMesh(axis.to_local(_placed(lv, H).points), lv.tets, dict(lv.node_sets), dict(lv.face_sets))
    hf.write_mesh(folder / "local.xdmf", local, layout="dolfinx", markers=MARKERS)
    with pytest.raises(FitConfigError, match=r"local\.xdmf: .* it does fit them in the heart frame"):
        file_mesh(_cfg("local.xdmf", markers=MARKERS), folder, rec, axis, voxel)
    # a facet file that is not there: the key and the file looked for
    with pytest.raises(FitConfigError, match=r"mesh\.facets: gone\.xdmf: no such file \(looked for .*gone\.xdmf\)"):
        file_mesh(_cfg("local.xdmf", facets="gone.xdmf"), folder, rec, axis, voxel)


def test_a_missing_mesh_file_is_refused_before_any_work(tmp_path):
    # the built-in phantom would take minutes: the refusal comes first
    cfg = FitConfig.from_dict({"mesh": {"path": "nope.xdmf"}})
    with pytest.raises(FitConfigError, match=r"mesh\.path: nope\.xdmf: no such mesh file \(looked for .*nope\.xdmf\)"):
        run_fit(cfg, tmp_path / "out", folder=tmp_path, log=None)
    assert not (tmp_path / "out").exists()


def test_mesh_keys_that_do_not_apply_to_a_file_are_refused():
    with pytest.raises(FitConfigError, match=r"x\.toml: mesh: mesh\.order sets the advancing-front mesh"):
        FitConfig.from_dict({"mesh": {"path": "a.xdmf", "order": 1}}, source="x.toml")
    with pytest.raises(FitConfigError, match=r"mesh\.markers and mesh\.facets name the facet markers of a mesh "
                                             r"file: give mesh\.path"):
        FitConfig.from_dict({"mesh": {"markers": MARKERS}}, source="x.toml")
    cfg = FitConfig.from_dict({"mesh": {"path": "a.xdmf", "markers": MARKERS}, "fit": {"starts": 2}})
    assert FitConfig.from_dict(cfg.model_dump()) == cfg  # a dumped config (the CLI's --starts) reads back
