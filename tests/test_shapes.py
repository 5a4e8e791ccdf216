"""Tests of heartfem.shapes: counts, exact geometry, conformity, sets, volume convergence rates."""

from __future__ import annotations

import numpy as np
import pytest

from heartfem.mesh import TetMesh, cavity_volume
from heartfem.shapes import (
    LV_35K,
    LV_BASE_Z,
    LV_CAVITY_VOLUME,
    LV_ENDO,
    LV_EPI,
    LV_WALL_VOLUME,
    column,
    ellipsoid_shell,
    ellipsoid_shell_volume,
    lv_ellipsoid,
    truncated_ellipsoid_volume,
)

EXACT_CAVITY = truncated_ellipsoid_volume(*LV_ENDO, LV_BASE_Z)
EXACT_WALL = truncated_ellipsoid_volume(*LV_EPI, LV_BASE_Z) - EXACT_CAVITY


def _face_counts(tets):
    """Number of tets sharing each distinct face (computed here, independently of TetMesh)."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]],
                            tets[:, [0, 1, 2]]])
    _, counts = np.unique(np.sort(faces, axis=1), axis=0, return_counts=True)
    return counts


def _euler_characteristic(mesh: TetMesh) -> int:
    """V − E + F − T of the tet complex: 1 for a ball, 2 for a spherical shell."""
    return mesh.n_nodes - len(mesh.edges()) + len(_face_counts(mesh.tets)) - mesh.n_tets


def _assert_conforming_closed(mesh: TetMesh, chi: int):
    counts = _face_counts(mesh.tets)
    assert set(np.unique(counts)) <= {1, 2}
    assert np.count_nonzero(counts == 1) == len(mesh.boundary_faces())
    assert _euler_characteristic(mesh) == chi
    # the boundary is a closed, consistently oriented surface: each directed edge once, and its
    # reverse once
    bf = mesh.boundary_faces()
    directed = bf[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed)
    fwd = {tuple(e) for e in directed}
    assert all((b, a) in fwd for a, b in fwd)
    # divergence theorem with the outward boundary: (1/3) ∮ x·n dA = volume
    x = mesh.points[bf]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    assert np.isclose(np.einsum("ij,ij->", x.mean(axis=1), n) / 6, mesh.total_volume(), rtol=1e-12)
    assert (mesh.volumes() > 0).all()
    assert mesh.min_dihedral_angle().min() > 1.0  # nothing degenerate or sliver-like


def _observed_rate(hs, errors):
    return np.polyfit(np.log(hs), np.log(np.abs(errors)), 1)[0]


# ------------------------------------------------------------------------------- column


@pytest.mark.parametrize("n", [1, 2, 3])
def test_column_counts_volume_and_conformity(n):
    mesh = column(n)
    assert mesh.n_tets == 24 * n**3
    assert mesh.n_nodes == (n + 1) ** 2 * (4 * n + 1)
    assert mesh.total_volume() == pytest.approx(4.0, rel=1e-14)
    np.testing.assert_allclose(mesh.volumes(), 1.0 / (6 * n**3), rtol=1e-12)
    _assert_conforming_closed(mesh, chi=1)
    assert len(mesh.boundary_faces()) == 36 * n**2  # 2 ends × 2n² + 4 sides × 4n² × 2
    assert mesh.min_edge_length() == pytest.approx(1.0 / n)


@pytest.mark.parametrize("n", [1, 2])
def test_column_sets(n):
    mesh = column(n)
    z = mesh.points[:, 2]
    assert len(mesh.node_set("bottom")) == (n + 1) ** 2 and (z[mesh.node_set("bottom")] == 0).all()
    assert len(mesh.node_set("top")) == (n + 1) ** 2 and (z[mesh.node_set("top")] == 4).all()
    np.testing.assert_array_equal(mesh.node_set("bottom"), np.flatnonzero(z == 0))
    counts = {k: len(mesh.face_set(k)) for k in ("bottom", "top", "sides", "surface")}
    assert counts == {"bottom": 2 * n**2, "top": 2 * n**2, "sides": 32 * n**2, "surface": 36 * n**2}
    centre = mesh.points.mean(axis=0)
    for name in ("bottom", "top", "sides", "surface"):
        x = mesh.points[mesh.face_set(name)]
        normal = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
        assert (np.einsum("ij,ij->i", normal, x.mean(axis=1) - centre) > 0).all(), name
    x = mesh.points[mesh.face_set("sides")]
    assert (x[:, :, 2].max(axis=1) > 0).all() and (x[:, :, 2].min(axis=1) < 4).all()


def test_column_size_scales_cells():
    mesh = column(2, size=(0.01, 0.01, 0.04))
    assert mesh.n_tets == 24 * 8
    assert mesh.total_volume() == pytest.approx(4e-6, rel=1e-12)
    assert mesh.points[:, 2].max() == 0.04
    wide = column(1, size=(2.0, 1.0, 3.0))
    assert wide.n_tets == 6 * 2 * 1 * 3 and wide.total_volume() == pytest.approx(6.0)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        column(0)


def test_column_is_deterministic():
    a, b = column(2), column(2)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.tets, b.tets)


# ---------------------------------------------------------------------- left ventricle


@pytest.fixture(scope="module")
def lv():
    return lv_ellipsoid()


def test_lv_reference_volumes_match_the_benchmark():
    assert EXACT_WALL == pytest.approx(LV_WALL_VOLUME, abs=0.01)
    assert EXACT_CAVITY == pytest.approx(LV_CAVITY_VOLUME, abs=0.01)


def test_lv_default_counts_and_sets(lv):
    n_circ, n_long, n_trans = 13, 9, 2
    assert lv.n_tets == n_trans * n_circ * (6 * (n_long - 1) + 3) == 1326
    assert lv.n_nodes == (n_trans + 1) * (1 + n_long * n_circ)
    assert len(lv.face_set("ENDO")) == len(lv.face_set("EPI")) == n_circ * (2 * n_long - 1)
    assert len(lv.face_set("BASE")) == 2 * n_circ * n_trans
    assert len(lv.node_set("BASE")) == n_circ * (n_trans + 1)
    assert len(lv.node_set("APEX")) == n_trans + 1
    # the three face sets partition the boundary
    all_sets = np.vstack([lv.face_set(k) for k in ("ENDO", "EPI", "BASE")])
    assert len(np.unique(np.sort(all_sets, axis=1), axis=0)) == len(lv.boundary_faces())


def test_lv_is_conforming_without_degenerate_tets(lv):
    _assert_conforming_closed(lv, chi=1)
    assert lv.quality().max_aspect_ratio < 3.0
    fine = lv_ellipsoid(**LV_35K)
    assert fine.n_tets == 35136
    _assert_conforming_closed(fine, chi=1)
    assert abs(fine.total_volume() / EXACT_WALL - 1) < 0.005


def test_lv_nodes_lie_exactly_on_their_surfaces(lv):
    x = lv.points
    for name, (r_s, r_l) in (("ENDO", LV_ENDO), ("EPI", LV_EPI)):
        p = x[lv.node_set(name)]
        np.testing.assert_allclose((p[:, 0] ** 2 + p[:, 1] ** 2) / r_s**2 + p[:, 2] ** 2 / r_l**2,
                                   1.0, rtol=0, atol=1e-12)
        assert p[:, 2].max() == LV_BASE_Z
    assert (x[lv.node_set("BASE"), 2] == LV_BASE_Z).all()
    assert (x[:, 2] <= LV_BASE_Z).all()
    apex = x[lv.node_set("APEX")]
    assert (apex[:, :2] == 0).all()
    np.testing.assert_allclose(apex[:, 2], [-17.0, -18.5, -20.0])


def test_lv_face_sets_point_out_of_the_wall(lv):
    x = lv.points
    for name, (r_s, r_l), sign in (("ENDO", LV_ENDO, -1), ("EPI", LV_EPI, +1)):
        f = lv.face_set(name)
        c = x[f].mean(axis=1)
        normal = np.cross(x[f][:, 1] - x[f][:, 0], x[f][:, 2] - x[f][:, 0])
        grad = c / np.array([r_s**2, r_s**2, r_l**2])  # outward normal of the ellipsoid
        assert (sign * np.einsum("ij,ij->i", normal, grad) > 0).all(), name
    xb = x[lv.face_set("BASE")]
    normal = np.cross(xb[:, 1] - xb[:, 0], xb[:, 2] - xb[:, 0])
    assert (normal[:, 2] > 0).all() and (normal[:, :2] == 0).all()


def test_lv_wall_and_cavity_volumes_converge_at_second_order():
    # the volumes depend on the boundary only, so one transmural layer suffices
    hs, wall, cavity = [], [], []
    for k in range(3):
        mesh = lv_ellipsoid(13 * 2**k, 9 * 2**k, 1)
        hs.append(2.0**-k)
        wall.append(mesh.total_volume() - EXACT_WALL)
        cavity.append(cavity_volume(mesh, "ENDO") - EXACT_CAVITY)
    assert all(e < 0 for e in wall + cavity)  # inscribed polyhedra: from below
    assert abs(_observed_rate(hs, wall) - 2.0) < 0.1
    assert abs(_observed_rate(hs, cavity) - 2.0) < 0.1
    assert abs(wall[-1] / EXACT_WALL) < 0.01 and abs(cavity[-1] / EXACT_CAVITY) < 0.01
    # the EPI cavity (closed by the same base plane) minus the ENDO cavity is the wall
    assert np.isclose(-cavity_volume(mesh, "EPI") - cavity_volume(mesh, "ENDO"),
                      mesh.total_volume(), rtol=1e-12)


def test_lv_level_shortcut_and_transmural_layers():
    assert lv_ellipsoid(level=1).n_tets == 4 * 26 * (6 * 17 + 3)
    a = lv_ellipsoid(n_trans=1, level=1)  # level multiplies the given counts by 2**level
    np.testing.assert_array_equal(a.tets, lv_ellipsoid(26, 18, 2).tets)
    b = lv_ellipsoid(26, 18, 5)
    assert b.n_tets * 2 == a.n_tets * 5
    # interior layers do not change the polyhedral volume: the boundary is the same
    assert a.total_volume() == pytest.approx(b.total_volume(), rel=1e-12)
    with pytest.raises(ValueError, match="n_circ must be an integer >= 3"):
        lv_ellipsoid(n_circ=2)


def test_lv_cavity_volume_follows_deformation(lv):
    q, _ = np.linalg.qr(np.array([[0.3, 1.0, 0.2], [1.0, 0.1, 0.4], [0.0, 0.5, 1.0]]))
    moved = lv.points @ q.T + [1.0, 2.0, 3.0]
    base = cavity_volume(lv)
    assert cavity_volume(lv, points=moved) == pytest.approx(base, rel=1e-12)
    assert cavity_volume(lv, points=1.1 * lv.points) == pytest.approx(1.331 * base, rel=1e-12)


# ----------------------------------------------------------------------- hollow ellipsoid


def test_shell_level0_count_sets_and_geometry():
    mesh = ellipsoid_shell()
    assert mesh.n_tets == 72 and abs(mesh.n_tets - 74) <= 2
    _assert_conforming_closed(mesh, chi=2)
    a, b, c = 1.5, 1.0, 1.0
    for name, s in (("INNER", 0.6), ("OUTER", 1.0)):
        p = mesh.points[mesh.node_set(name)]
        np.testing.assert_allclose((p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + (p[:, 2] / c) ** 2,
                                   s**2, atol=1e-12)
        f = mesh.face_set(name)
        x = mesh.points[f]
        normal = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
        outward = np.einsum("ij,ij->i", normal, x.mean(axis=1) / np.array([a, b, c]) ** 2)
        assert ((1 if name == "OUTER" else -1) * outward > 0).all(), name
    assert len(mesh.face_set("INNER")) + len(mesh.face_set("OUTER")) == len(mesh.boundary_faces())


def test_shell_volume_converges_at_second_order():
    exact = ellipsoid_shell_volume()
    assert exact == pytest.approx(4 / 3 * np.pi * 1.5 * (1 - 0.6**3))
    hs, errors, cavity = [], [], []
    for level in (1, 2, 3):
        mesh = ellipsoid_shell(level)
        hs.append(2.0**-level)
        errors.append(mesh.total_volume() - exact)
        cavity.append(cavity_volume(mesh, "INNER") - 4 / 3 * np.pi * 1.5 * 0.6**3)
    assert mesh.n_tets == 8 * 48 * (6 * 22 + 6)
    assert abs(_observed_rate(hs, errors) - 2.0) < 0.1
    assert abs(_observed_rate(hs, cavity) - 2.0) < 0.1  # closed inner surface: no cap
    assert abs(errors[-1] / exact) < 0.01


def test_shell_other_shapes():
    mesh = ellipsoid_shell(1, outer=(2.0, 1.0, 0.5), inner_ratio=0.5)
    _assert_conforming_closed(mesh, chi=2)
    assert mesh.total_volume() < ellipsoid_shell_volume((2.0, 1.0, 0.5), 0.5)
    with pytest.raises(ValueError, match="inner_ratio"):
        ellipsoid_shell(inner_ratio=1.0)


def test_quadratic_lv_walls_are_isoparametric_and_never_fold():
    """Every mid node at the wall map's mean parameters: even 3 × 1 × 1 cells build with no fold
    and no mid node pulled back (no warning), ENDO/EPI nodes (mid nodes too) lie on their
    ellipsoids, BASE nodes on the plane, and the wall's volume converges at fourth order."""
    import warnings

    from heartfem.shapes import truncated_ellipsoid_volume, truncated_ellipsoid_wall

    endo, epi, zb = (25.0, 60.0), (35.0, 70.0), 15.0
    exact = truncated_ellipsoid_volume(*epi, zb) - truncated_ellipsoid_volume(*endo, zb)
    err = []
    for cells in ((3, 1, 1), (6, 3, 1), (12, 6, 1), (24, 12, 1)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            m = truncated_ellipsoid_wall(endo, epi, zb, *cells, order=2)
        for name, (a, b) in (("ENDO", endo), ("EPI", epi)):
            p = m.points[m.node_set(name)]
            assert np.abs((p[:, 0] ** 2 + p[:, 1] ** 2) / a**2 + p[:, 2] ** 2 / b**2 - 1).max() < 1e-12
        assert np.abs(m.points[m.node_set("BASE"), 2] - zb).max() == 0.0
        err.append(abs(m.total_volume() / exact - 1))
    rates = np.log2(np.array(err[1:-1]) / np.array(err[2:]))
    assert (rates > 3.5).all(), (err, rates)


def test_base_graded_levels():
    from heartfem.shapes import base_graded_levels

    u = base_graded_levels(12, 3.0)
    du = np.diff(u)
    assert u[0] == 0.0 and u[-1] == 1.0 and (du > 0).all()
    assert np.allclose(du[1:] / du[:-1], np.exp(-3.0 / 12)) and du[-1] / du[0] == pytest.approx(np.exp(-3.0 * 11 / 12))
    assert np.allclose(base_graded_levels(5, 0.0), np.linspace(0, 1, 6))
    with pytest.raises(ValueError, match="grading"):
        base_graded_levels(5, -1.0)


def test_to_quadratic_takes_every_mid_node_or_refuses_them_by_name():
    """``mid_nodes`` places every mid node (the chord midpoints reproduce the plain call); a wrong
    shape, a non-finite entry or a ``project`` beside it is refused."""
    from heartfem.mesh import MeshError

    m = lv_ellipsoid(4, 2, 1)
    e = m.edges()
    chord = 0.5 * (m.points[e[:, 0]] + m.points[e[:, 1]])
    a, b = m.to_quadratic(interior=None), m.to_quadratic(mid_nodes=chord)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.tets, b.tets)
    assert all(np.array_equal(a.node_sets[k], b.node_sets[k]) for k in a.node_sets)
    with pytest.raises(MeshError, match="mid_nodes must be finite positions of shape"):
        m.to_quadratic(mid_nodes=chord[:-1])
    bad = chord.copy()
    bad[0, 0] = np.nan
    with pytest.raises(MeshError, match="non-finite"):
        m.to_quadratic(mid_nodes=bad)
    with pytest.raises(MeshError, match="not both"):
        m.to_quadratic(lambda mid, a, b: mid, mid_nodes=chord)
