"""Advancing-front tetrahedralisation of the LV wall (heartfem.shapes.from_surfaces, gmsh frontal 3D).

Bounds and why:
- element count within 15 % of the target (the issue's tolerance; the size iteration aims at 5 %);
- every tet has positive volume (TetMesh invariant) and the smallest dihedral angle is reported and
  ≥ 10° (gmsh's frontal mesher plus the Netgen optimiser give ~15–20° here);
- the mesh lies between the surfaces: boundary nodes on the input triangles (to 1e-6 mm: gmsh
  places them on the reparametrised input surfaces), interior nodes inside the wall (winding
  number 1 of the closed wall boundary);
- the wall volume matches the volume enclosed by the surfaces and the base annulus within 2 %:
  at h ≈ 10 mm the remeshed curved surfaces become chords, which moves ENDO into the cavity and
  EPI inwards by sagittas of ~h²/(8R) ≈ 0.4 mm;
- the face sets drive a pressure scene: the net ENDO pressure force of the open cup is
  −p × (area of the base opening) along the long axis.
"""

from __future__ import annotations

import contextlib

import gmsh
import jax
import numpy as np
import pytest

import heartfem as hf
from heartfem.mesh import MeshError
from heartfem.shapes import from_surfaces
from heartfem.surface_mesh import closed_wall_surface
from identify.phantom import lv_mesh


def _surfaces(mesh):
    out = []
    for name in ("ENDO", "EPI"):
        f = mesh.face_set(name)
        used, inv = np.unique(f, return_inverse=True)
        out.append((mesh.points[used], inv.reshape(f.shape)))
    return out


@pytest.fixture(scope="module")
def heart_surfaces():
    return _surfaces(lv_mesh(n_circ=24, n_long=12, n_trans=2))  # the default human-sized LV, rest shape


@pytest.fixture(scope="module")
def meshed(heart_surfaces):
    endo, epi = heart_surfaces
    return from_surfaces(endo, epi, n_elements=1352, return_info=True)


def _winding(points, V, T):
    """Winding number of closed oriented surface (V, T) about each point (van Oosterom–Strackee)."""
    a = V[T[:, 0]][None] - points[:, None]
    b = V[T[:, 1]][None] - points[:, None]
    c = V[T[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("pti,pti->pt", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pti,pti->pt", a, b) * lc + np.einsum("pti,pti->pt", a, c) * lb \
        + np.einsum("pti,pti->pt", b, c) * la
    return (2 * np.arctan2(num, den)).sum(1) / (4 * np.pi)


def test_size_quality_and_positive_volumes(meshed):
    mesh, info = meshed
    assert abs(mesh.n_tets - 1352) <= 0.15 * 1352
    assert info.n_tets == mesh.n_tets and info.tries[-1][1] > 0
    assert np.all(mesh.volumes() > 0)
    q = mesh.quality()
    assert q == info.quality
    assert q.min_dihedral_angle >= 10.0 and q.max_aspect_ratio < 10.0
    assert set(mesh.face_sets) == {"ENDO", "EPI", "BASE"}
    assert not gmsh.isInitialized()  # never left initialised


def test_mesh_lies_between_the_surfaces(meshed, heart_surfaces):
    mesh, info = meshed
    V, T, lab, wall = closed_wall_surface(*heart_surfaces)
    from identify.geometry import point_to_surface

    bnd = np.unique(mesh.boundary_faces())
    d = point_to_surface(mesh.points[bnd], V, T)
    assert d.max() < 1e-6
    interior = np.setdiff1d(np.arange(mesh.n_nodes), bnd)
    assert len(interior) > 0
    assert np.allclose(_winding(mesh.points[interior], V, T), 1.0, atol=1e-6)
    # the wall volume matches the enclosed volume
    assert mesh.total_volume() == pytest.approx(wall, rel=0.02)
    assert info.wall_volume == pytest.approx(wall)
    # ENDO faces sit on the endocardium, EPI on the epicardium, BASE on the base annulus
    for name, k in (("ENDO", 0), ("EPI", 1), ("BASE", 2)):
        c = mesh.points[mesh.face_set(name)].mean(1)
        d = point_to_surface(c, V, T[lab == k])
        assert np.median(d) < 1.0, name


def test_ready_for_a_pressure_scene(meshed):
    mesh, _ = meshed
    p = 1e-3
    scene = hf.Scene(mesh, (hf.Pressure("ENDO", values=(p,)), hf.FixedNodes("BASE", components=(2,))),
                     damping=False, dtype="float32")
    model = scene.compile("symplectic")
    x = jax.numpy.asarray(mesh.points, jax.numpy.float32)
    f = np.asarray(model.force(x, jax.numpy.zeros_like(x), hf.Params(0.04, 1.6e-3), 0.0), np.float64)
    # internal force vanishes at rest, so f is the pressure load: −p × base-opening area along +z
    rim = mesh.points[np.intersect1d(mesh.node_set("ENDO"), mesh.node_set("BASE"))]
    ang = np.arctan2(rim[:, 1], rim[:, 0])
    rim = rim[np.argsort(ang)]
    area = 0.5 * abs(np.sum(rim[:, 0] * np.roll(rim[:, 1], -1) - np.roll(rim[:, 0], -1) * rim[:, 1]))
    assert f.sum(0) == pytest.approx([0.0, 0.0, -p * area], abs=2e-3 * p * area)
    assert hf.cavity_volume(mesh) == pytest.approx(hf.cavity_volume(lv_mesh(n_circ=24, n_long=12, n_trans=2)), rel=0.05)


@pytest.mark.parametrize("target", [500, 3000])
def test_other_element_counts(heart_surfaces, target):
    mesh, info = from_surfaces(*heart_surfaces, n_elements=target, return_info=True)
    assert abs(mesh.n_tets - target) <= 0.15 * target
    assert info.quality.min_dihedral_angle >= 8.0


def test_reconstructed_surfaces_mesh(tmp_path, capsys):
    from identify.cli import main
    from identify.config import PhantomConfig
    from identify.formats import write_study, write_surfaces
    from identify.phantom import make_phantom
    from identify.surfaces import reconstruct

    cfg = PhantomConfig(name="test_surfaces", geometry={"n_circ": 16, "n_long": 8, "n_trans": 2},
                        material={"lam": 0.01, "mu": 1.6e-3, "phi": 1.0e-3, "psi": 1.0e-4},  # the paper's passive beat: the cheaper phantom
                        cycle={"frames": 8, "average": False, "load": "suction", "substeps": 4},
                        scanner={"voxel": 6.4, "matrix": 28, "noise": True})
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        st = make_phantom(cfg)
    finally:
        jax.config.update("jax_enable_x64", old)
    rec = reconstruct(st, frames=[0])
    fs = rec.frames[0]
    mesh = from_surfaces(fs.endo, fs.epi, n_elements=1352)
    assert abs(mesh.n_tets - 1352) <= 0.15 * 1352
    assert hf.cavity_volume(mesh) == pytest.approx(fs.cavity_volume, rel=0.05)
    assert mesh.total_volume() == pytest.approx(fs.wall_volume, rel=0.03)
    # the command: from a surfaces file, written as gmsh .msh and read back with its sets
    study, surf, out = tmp_path / "st.h5", tmp_path / "surf.h5", tmp_path / "heart.msh"
    write_study(study, st)
    write_surfaces(surf, rec)
    assert main(["mesh", str(study), "--surfaces", str(surf), "--elements", "800", "--out", str(out), "--quiet"]) == 0
    assert "tets" in capsys.readouterr().out
    back = hf.read_mesh(out)
    assert abs(back.n_tets - 800) <= 0.15 * 800 and set(back.face_sets) >= {"ENDO", "EPI", "BASE"}
    assert main(["mesh", str(study), "--surfaces", str(surf), "--frame", "3", "--elements", "800",
                 "--out", str(out)]) == 2
    assert "frame 3 was not reconstructed" in capsys.readouterr().err


def test_bad_input_is_refused_and_gmsh_is_released(heart_surfaces):
    endo, epi = heart_surfaces
    with pytest.raises(MeshError, match="encloses a non-positive volume|not consistently oriented"):
        from_surfaces(epi, endo)  # swapped: the "endocardium" is outside
    closed = hf.shapes.ellipsoid_shell(0)
    f = closed.face_set("OUTER")
    with pytest.raises(MeshError, match="closed"):
        from_surfaces((closed.points, f), epi)
    V, T = endo
    with pytest.raises(MeshError, match="more than one loop|not a simple loop"):
        from_surfaces((V, np.delete(T, [40, 41, 500], 0)), epi)  # holes: several open loops
    with pytest.raises(MeshError, match="could not reach"):
        from_surfaces(endo, epi, n_elements=20, max_tries=1, tolerance=0.01)
    assert not gmsh.isInitialized()


def test_inside_a_callers_gmsh_session(heart_surfaces):
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 1)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        gmsh.model.add("callers")
        mesh = from_surfaces(*heart_surfaces, n_elements=600)
        assert abs(mesh.n_tets - 600) <= 0.15 * 600
        assert gmsh.isInitialized()
        assert gmsh.option.getNumber("General.Terminal") == 1  # options restored
        assert gmsh.option.getNumber("Mesh.Algorithm3D") == 1
        assert gmsh.model.getCurrent() == "callers"  # the caller's model is current again
    finally:
        with contextlib.suppress(Exception):
            gmsh.finalize()


def test_gmsh_output_kept_off_the_terminal_and_progress_per_try(capfd, tmp_path):
    """Issue 22: gmsh's own output goes to the log file (nothing on stdout/stderr), unless
    verbose; each meshing try is reported; a target beyond memory is refused before gmsh runs."""
    endo, epi = _surfaces(lv_mesh(n_circ=12, n_long=6, n_trans=1))
    tries = []
    log = tmp_path / "gmsh.log"
    mesh, info = from_surfaces(endo, epi, n_elements=400, return_info=True, log=log,
                               progress=lambda k, h, n: tries.append((k, h, n)))
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert [(h, n) for _, h, n in tries] == info.tries and [k for k, _, _ in tries] == list(range(1, len(tries) + 1))
    assert log.is_file()
    from_surfaces(endo, epi, n_elements=400, verbose=True)
    out, err = capfd.readouterr()
    assert "Info" in out + err  # gmsh's own messages, on the terminal when asked for
    from heartfem.resources import ResourceError

    with pytest.raises(ResourceError, match="a mesh of 100,000,000 tets needs ≈ .* of memory"):
        from_surfaces(endo, epi, n_elements=100_000_000)


def _spheroid_distance(p, r_s, r_l):
    """Distance of points p (n, 3) to the spheroid (ρ/r_s)² + (z/r_l)² = 1 (Newton on the meridian)."""
    rho, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    t = np.arctan2(rho / r_s, z / r_l)
    for _ in range(30):
        s, c = np.sin(t), np.cos(t)
        f = (r_s * s - rho) * r_s * c - (r_l * c - z) * r_l * s
        df = (r_s * c) ** 2 + (r_l * s) ** 2 - (r_s * s - rho) * r_s * s - (r_l * c - z) * r_l * c
        t -= f / df
    return np.hypot(r_s * np.sin(t) - rho, r_l * np.cos(t) - z)


def test_quadratic_boundary_on_the_true_surfaces():
    """P2 from finely triangulated true ellipsoids, as identify's fit builds it (400 tets, order 2):
    the mid nodes go onto the smooth surface through the INPUT triangulation (its Phong surface),
    not onto one estimated from the coarse mesh's own normals, and the body carries the curving.
    Measured (docs/p2_meshing.md; gmsh's mesh varies a little from run to run): the curved ENDO/EPI
    faces, sampled at 15 points each, are within 0.05/0.02 mm RMS of the true ellipsoids (the old
    vertex-normal projector: 0.32–0.43/0.21–0.23 mm); the mid nodes within 0.0003 mm (old: 0.5–0.6
    mm RMS, 1.5–2.5 mm max); what is left is P2's own interpolation error on the apex faces, whose
    edges (17–23 mm) are twice the endocardium's apical radius of curvature (10.4 mm)."""
    import warnings

    from identify.geometry import point_to_surface

    from heartfem.elements import tri6_shape

    axes = {"ENDO": (25.0, 60.0), "EPI": (35.0, 70.0)}  # identify.config.HUMAN_LV
    surf = _surfaces(lv_mesh(axes["ENDO"], axes["EPI"], 15.0, n_circ=96, n_long=48, n_trans=1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no mid node pulled back toward its chord
        mesh = from_surfaces(*surf, n_elements=400, order=2)
    bary = np.array([(i / 4, j / 4, 1 - (i + j) / 4) for i in range(5) for j in range(5 - i)])
    for (name, (r_s, r_l)), (V, T) in zip(axes.items(), surf):
        f6 = mesh.face_set_quadratic(name)
        samples = np.einsum("sk,fkd->fsd", tri6_shape(bary), mesh.points[f6]).reshape(-1, 3)
        d = _spheroid_distance(samples, r_s, r_l)
        assert np.sqrt(np.mean(d**2)) < 0.1, name  # old: 0.21–0.43 mm
        assert d.max() < 1.2, name  # old: 1.3–3.0 mm
        mids = np.unique(f6[:, 3:])
        assert _spheroid_distance(mesh.points[mids], r_s, r_l).max() < 0.005, name  # old: 1.2–2.5 mm
        assert point_to_surface(mesh.points[mids], V, T).max() < 0.03, name  # the input's own sagitta: 0.013 mm
    rim = np.intersect1d(mesh.face_set_nodes("BASE"), mesh.face_set_nodes("ENDO"))
    assert np.abs(mesh.points[mesh.face_set_nodes("BASE"), 2] - 15.0).max() < 1e-6  # the base stays flat
    assert len(rim) == 2 * len(np.intersect1d(mesh.face_set("BASE"), mesh.face_set("ENDO")))  # mid nodes included
    r_rim = np.hypot(*mesh.points[rim, :2].T)
    # on the rim's circle (the vertices on the input's 96-gon: its sagitta is 0.013 mm); old: 1.5 mm
    assert np.abs(r_rim - 25.0 * np.sqrt(1 - (15.0 / 60.0) ** 2)).max() < 0.02


def test_smooth_surface_through_an_input_triangulation():
    """The surface from_surfaces' mid nodes go onto: Max's vertex normals are exact on a sphere, and
    the Phong surface (shape factor ½) of an irregular triangulation of the unit sphere is 19× closer
    to it than the flat triangles (measured 0.0018 against 0.034); the Phong curve of a 24-gon in a
    plane stays in the plane and is 80× closer to the circle than the polygon."""
    from scipy.spatial import ConvexHull

    from heartfem.surface_mesh import _phong, _phong_curve, _vertex_normals

    rng = np.random.default_rng(0)
    P = rng.standard_normal((400, 3))
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    T = ConvexHull(P).simplices
    inward = np.einsum("ij,ij->i", np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]]), P[T].mean(1)) < 0
    T[inward] = T[inward][:, ::-1]
    N = _vertex_normals(P, T)
    assert np.abs(np.einsum("ij,ij->i", N, P) - 1.0).max() < 1e-12
    Q = rng.standard_normal((2000, 3))
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    on = _phong(0.97 * Q, P, T, N)
    flat = 1.0 - np.linalg.norm(P[T].mean(1), axis=1).min()  # the flat triangles' largest sagitta
    assert np.abs(np.linalg.norm(on, axis=1) - 1.0).max() < flat / 10
    assert np.einsum("ij,ij->i", on, Q).min() > 0.99  # the closest point, not somewhere else
    t = np.linspace(0.0, 2.0 * np.pi, 25)[:-1]
    ring = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1)
    c = _phong_curve(0.99 * np.stack([np.cos(t + 0.1), np.sin(t + 0.1), np.zeros_like(t)], axis=1), ring)
    assert np.abs(c[:, 2]).max() == 0.0
    assert np.abs(np.linalg.norm(c, axis=1) - 1.0).max() < (1.0 - np.cos(np.pi / 24)) / 50
