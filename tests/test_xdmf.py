"""FEniCS-style XDMF meshes (heartfem.xdmf_io): dolfinx meshtags and legacy dolfin MeshFunction
layouts written here with h5py in the structure those codes produce, facet markers → face sets,
fibre fields from files onto quadrature points, ``heartfem info`` / ``heartfem run`` on them."""

from __future__ import annotations

import json
import re
import textwrap
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
import skfem
from skfem.models.elasticity import linear_elasticity

import heartfem as hf
from heartfem.app.cli import main
from heartfem.discretize import quadrature_points
from heartfem.fibres import frames_from_spec, read_fibres
from heartfem.mesh import TET_FACES, MeshError
from heartfem.meshio_io import read_mesh, write_mesh
from heartfem.xdmf_io import describe_xdmf, is_dolfin_xdmf, xdmf_fields

MARKERS = {"ENDO": 1, "EPI": 2, "BASE": 3}


@pytest.fixture(scope="module")
def lv():
    return hf.shapes.lv_ellipsoid(8, 5, 2)


def _facets(mesh, rng):
    """(F, 3) marked facets and (F,) values of ENDO/EPI/BASE, rows shuffled and half of them
    reversed (a file's facets come in its own order and orientation)."""
    rows, vals = [], []
    for name, v in MARKERS.items():
        rows.append(mesh.face_set(name))
        vals.append(np.full(len(mesh.face_set(name)), v))
    rows, vals = np.concatenate(rows), np.concatenate(vals)
    flip = rng.random(len(rows)) < 0.5
    rows[flip] = rows[flip][:, ::-1]
    order = rng.permutation(len(rows))
    return rows[order], vals[order]


def _all_facets(mesh):
    """Every facet of the tets once (a legacy MeshFunction's entities) and whether it is interior."""
    faces = mesh.tets[:, TET_FACES].reshape(-1, 3)
    _, first, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    return faces[first], counts == 2


def write_dolfinx(path, mesh, facets, values, *, xpointer="/Xdmf/Domain/Grid[@GridType='Uniform'][1]/Geometry",
                  info=None):
    """What ``XDMFFile.write_mesh(mesh); write_meshtags(ft, mesh.geometry)`` of dolfinx writes."""
    h5 = path.with_suffix(".h5")
    with h5py.File(h5, "w") as f:
        f["/Mesh/mesh/topology"] = mesh.tets.astype(np.int64)
        f["/Mesh/mesh/geometry"] = mesh.points
        f["/MeshTags/facet_tags/topology"] = facets.astype(np.int64)
        f["/MeshTags/facet_tags/Values"] = values.astype(np.int32)
    n, e, m = mesh.n_nodes, mesh.n_tets, len(facets)
    extra = "".join(f'<Information Name="{k}">{v}</Information>' for k, v in (info or {}).items())
    path.write_text(textwrap.dedent(f"""\
        <?xml version="1.0"?>
        <!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>
        <Xdmf Version="3.0" xmlns:xi="https://www.w3.org/2001/XInclude">
          <Domain>
            <Grid Name="mesh" GridType="Uniform">
              <Topology TopologyType="Tetrahedron" NumberOfElements="{e}" NodesPerElement="4">
                <DataItem Dimensions="{e} 4" NumberType="Int" Format="HDF">{h5.name}:/Mesh/mesh/topology</DataItem>
              </Topology>
              <Geometry GeometryType="XYZ">
                <DataItem Dimensions="{n} 3" Format="HDF">{h5.name}:/Mesh/mesh/geometry</DataItem>
              </Geometry>
            </Grid>
            <Grid Name="facet_tags" GridType="Uniform">
              <xi:include xpointer="xpointer({xpointer})" />
              <Topology TopologyType="Triangle" NumberOfElements="{m}" NodesPerElement="3">
                <DataItem Dimensions="{m} 3" NumberType="Int" Format="HDF">{h5.name}:/MeshTags/facet_tags/topology</DataItem>
              </Topology>
              <Attribute Name="facet_tags" AttributeType="Scalar" Center="Cell">
                <DataItem Dimensions="{m} 1" NumberType="Int" Format="HDF">{h5.name}:/MeshTags/facet_tags/Values</DataItem>
              </Attribute>
            </Grid>
            EXTRA
          </Domain>
        </Xdmf>
        """).replace("EXTRA", extra))
    return path


def write_legacy(path, mesh, facets, values, *, include=False):
    """What legacy dolfin's ``XDMFFile.write(mesh); write(MeshFunction)`` writes into one file: the
    MeshFunction grid lists every facet (0 = unmarked) and points back at the mesh's geometry."""
    h5 = path.with_suffix(".h5")
    with h5py.File(h5, "w") as f:
        f["/Mesh/0/mesh/topology"] = mesh.tets.astype(np.uint64)
        f["/Mesh/0/mesh/geometry"] = mesh.points
        f["/MeshFunction/0/topology"] = facets.astype(np.uint64)
        f["/MeshFunction/0/values"] = values.astype(np.uint64)
    n, e, m = mesh.n_nodes, mesh.n_tets, len(facets)
    geom = ('<xi:include xpointer="xpointer(//Grid[@Name=&quot;mesh&quot;][1]/Geometry)" />' if include
            else '<Geometry Reference="XML">/Xdmf/Domain/Grid/Geometry</Geometry>')
    path.write_text(textwrap.dedent(f"""\
        <?xml version="1.0"?>
        <!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>
        <Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">
          <Domain>
            <Grid Name="mesh" GridType="Uniform">
              <Topology NumberOfElements="{e}" TopologyType="Tetrahedron" NodesPerElement="4">
                <DataItem Dimensions="{e} 4" NumberType="UInt" Format="HDF">{h5.name}:/Mesh/0/mesh/topology</DataItem>
              </Topology>
              <Geometry GeometryType="XYZ">
                <DataItem Dimensions="{n} 3" Format="HDF">{h5.name}:/Mesh/0/mesh/geometry</DataItem>
              </Geometry>
            </Grid>
            <Grid Name="mesh" GridType="Uniform">
              <Topology NumberOfElements="{m}" TopologyType="Triangle" NodesPerElement="3">
                <DataItem Dimensions="{m} 3" NumberType="UInt" Format="HDF">{h5.name}:/MeshFunction/0/topology</DataItem>
              </Topology>
              {geom}
              <Attribute Name="f" AttributeType="Scalar" Center="Cell">
                <DataItem Dimensions="{m} 1" NumberType="UInt" Format="HDF">{h5.name}:/MeshFunction/0/values</DataItem>
              </Attribute>
            </Grid>
          </Domain>
        </Xdmf>
        """))
    return path


def _legacy_values(mesh, facets):
    keys = {tuple(sorted(f)): v for name, v in MARKERS.items() for f in mesh.face_set(name)}
    return np.array([keys.get(tuple(sorted(f)), 0) for f in facets])


def assert_same_sets(read, mesh, names=MARKERS):
    """Counts and every set's faces (as vertex triples; the read mesh's own orientation is outward)."""
    assert (read.n_nodes, read.n_tets) == (mesh.n_nodes, mesh.n_tets)
    np.testing.assert_array_equal(read.points, mesh.points)
    np.testing.assert_array_equal(read.tets, mesh.tets)
    assert sorted(read.face_sets) == sorted(names)
    total = 0
    for name in names:
        got, want = read.face_set(name), mesh.face_set(name)
        assert len(got) == len(want) > 0
        np.testing.assert_array_equal(got, want)  # canonical: outward, in boundary-face order
        total += len(got)
    assert total == len(mesh.boundary_faces())


# ------------------------------------------------------------------ reading both layouts


@pytest.mark.parametrize("xpointer", ["/Xdmf/Domain/Grid[@GridType='Uniform'][1]/Geometry",
                                      "/Xdmf/Domain/Grid[@Name='mesh']/Geometry"])
def test_dolfinx_meshtags_layout_reads_into_face_sets(lv, tmp_path, rng, xpointer):
    facets, values = _facets(lv, rng)
    path = write_dolfinx(tmp_path / "lv.xdmf", lv, facets, values, xpointer=xpointer)
    assert is_dolfin_xdmf(path)
    mesh = read_mesh(path, markers=MARKERS)
    assert_same_sets(mesh, lv)
    for name in MARKERS:  # implied node sets
        np.testing.assert_array_equal(mesh.node_set(name), np.unique(lv.face_set(name)))
    # without names: marker_<value>
    bare = read_mesh(path)
    assert sorted(bare.face_sets) == ["marker_1", "marker_2", "marker_3"]
    np.testing.assert_array_equal(bare.face_set("marker_3"), lv.face_set("BASE"))


def test_legacy_meshfunction_layout_reads_into_face_sets(lv, tmp_path):
    facets, interior = _all_facets(lv)
    values = _legacy_values(lv, facets)
    assert np.all(values[interior] == 0) and np.count_nonzero(values) == len(lv.boundary_faces())
    for include in (False, True):
        path = write_legacy(tmp_path / f"legacy{include}.xdmf", lv, facets, values, include=include)
        d = describe_xdmf(path)
        assert d["tag_grids"][0]["entities"] == len(facets) > len(lv.boundary_faces())
        assert d["tag_grids"][0]["marked"] == len(lv.boundary_faces())
        assert_same_sets(read_mesh(path, markers=MARKERS), lv)


def test_names_from_the_file_and_from_a_sidecar(lv, tmp_path, rng):
    facets, values = _facets(lv, rng)
    (tmp_path / "a").mkdir()
    a = write_dolfinx(tmp_path / "a" / "lv.xdmf", lv, facets, values, info=MARKERS)  # dolfinx write_information
    assert_same_sets(read_mesh(a), lv)
    b_dir = tmp_path / "b"
    b_dir.mkdir()
    b = write_dolfinx(b_dir / "lv.xdmf", lv, facets, values)
    (b_dir / "markers.json").write_text(json.dumps({k: [v, 2] for k, v in MARKERS.items()}))  # cardiac-geometries
    assert_same_sets(read_mesh(b), lv)
    assert describe_xdmf(b)["markers_source"] == str(b_dir / "markers.json")
    # the argument wins over the file
    renamed = read_mesh(a, markers={"inner": 1, "outer": 2, "top": 3})
    np.testing.assert_array_equal(renamed.face_set("outer"), lv.face_set("EPI"))


# ------------------------------------------------------------------ writing both layouts


@pytest.mark.parametrize("layout", ["dolfinx", "dolfin"])
def test_written_layouts_have_the_fenics_structure_and_read_back(lv, tmp_path, layout):
    path = tmp_path / f"{layout}.xdmf"
    write_mesh(path, lv, layout=layout, markers={"ENDO": 30})
    root = ET.parse(path).getroot()
    grids = root.findall("Domain/Grid")
    assert [g.find("Topology").get("TopologyType") for g in grids][:2] == ["Tetrahedron", "Triangle"]
    tag = grids[1]
    if layout == "dolfinx":
        assert tag[0].tag == "{https://www.w3.org/2001/XInclude}include"
        assert "Geometry" in tag[0].get("xpointer")
    else:
        assert tag.find("Geometry").get("Reference") == "XML"
    attr = tag.find("Attribute")
    assert attr.get("Center") == "Cell"
    with h5py.File(path.with_suffix(".h5")) as f:
        prefix = "/MeshTags/facet_tags" if layout == "dolfinx" else "/MeshFunction/0"
        vals = f[prefix + ("/Values" if layout == "dolfinx" else "/values")][()].ravel()
        n_facets = len(f[prefix + "/topology"])
    nb = len(lv.boundary_faces())
    assert n_facets == (nb if layout == "dolfinx" else nb + lv.n_interior_faces())
    assert sorted(np.unique(vals).tolist()) == ([1, 2, 30] if layout == "dolfinx" else [0, 1, 2, 30])
    back = read_mesh(path)  # names from the file's Information
    assert_same_sets(back, lv)
    assert sorted(back.node_sets) == sorted(lv.node_sets)
    for k in lv.node_sets:
        np.testing.assert_array_equal(back.node_set(k), lv.node_set(k))
    assert describe_xdmf(path)["markers"]["ENDO"] == [30, 2]


def test_quadratic_mesh_round_trip(lv, tmp_path):
    q = lv.to_quadratic()
    write_mesh(tmp_path / "q.xdmf", q, layout="dolfinx")
    back = read_mesh(tmp_path / "q.xdmf")
    assert back.order == 2
    np.testing.assert_array_equal(back.tets, q.tets)
    for k in q.face_sets:
        np.testing.assert_array_equal(back.face_set_quadratic(k), q.face_set_quadratic(k))


# ------------------------------------------------------------------ bad input


def test_marked_facet_not_on_the_boundary_is_refused(lv, tmp_path, rng):
    facets, values = _facets(lv, rng)
    all_f, interior = _all_facets(lv)
    inner = all_f[np.flatnonzero(interior)[0]]
    bad = np.concatenate([facets, inner[None]])
    path = write_dolfinx(tmp_path / "lv.xdmf", lv, bad, np.concatenate([values, [2]]))
    with pytest.raises(MeshError, match=rf"marked facet {len(facets)} \(nodes {re.escape(str(inner.tolist()))}, value 2, set 'EPI'\)"
                                        r" is not a boundary face.*interior face shared by two tets"):
        read_mesh(path, markers=MARKERS)
    nowhere = np.array([[0, 1, lv.n_nodes - 1]])
    path = write_dolfinx(tmp_path / "lv2.xdmf", lv, np.concatenate([facets, nowhere]), np.concatenate([values, [1]]))
    with pytest.raises(MeshError, match="not a face of any tet"):
        read_mesh(path, markers=MARKERS)
    # in a legacy MeshFunction, value 0 on the interior facets is "unmarked", not an error
    legacy = write_legacy(tmp_path / "legacy.xdmf", lv, all_f, _legacy_values(lv, all_f))
    assert len(read_mesh(legacy, markers=MARKERS).face_sets) == 3


def test_marker_value_with_no_name_is_refused(lv, tmp_path, rng):
    facets, values = _facets(lv, rng)
    path = write_dolfinx(tmp_path / "lv.xdmf", lv, facets, values)
    with pytest.raises(MeshError, match=r"lv.xdmf: grid 1 \('facet_tags'\).*marker value 3 \(32 facets.*has no name"
                                        r".*ENDO = 1, EPI = 2"):
        read_mesh(path, markers={"ENDO": 1, "EPI": 2})
    with pytest.raises(MeshError, match="both name value 1"):
        read_mesh(path, markers={"ENDO": 1, "EPI": 1, "BASE": 3})
    with pytest.raises(MeshError, match="markers name the facet markers of a FEniCS-style XDMF"):
        write_mesh(tmp_path / "m.vtu", lv)
        read_mesh(tmp_path / "m.vtu", markers=MARKERS)


def test_missing_data_and_bad_writes_are_named(lv, tmp_path, rng):
    facets, values = _facets(lv, rng)
    path = write_dolfinx(tmp_path / "lv.xdmf", lv, facets, values)
    path.with_suffix(".h5").unlink()
    with pytest.raises(MeshError, match=r"lv.xdmf: grid 0 \('mesh'\) Topology: the HDF5 file 'lv.h5' it names is missing"):
        read_mesh(path)
    overlap = hf.TetMesh.from_arrays(lv.points, lv.tets, face_sets={"A": lv.face_set("ENDO"), "B": lv.face_set("ENDO")[:3]})
    with pytest.raises(MeshError, match="face sets 'A' and 'B' share 3 face"):
        write_mesh(tmp_path / "o.xdmf", overlap, layout="dolfinx")
    with pytest.raises(MeshError, match="markers name 'LV', which is not a set of the mesh"):
        write_mesh(tmp_path / "o.xdmf", lv, layout="dolfinx", markers={"LV": 4})


# ------------------------------------------------------------------ fibre fields


def _frames_at(x):
    """A smooth orthonormal field: rotation about z by an angle growing with x."""
    a = 0.1 * x[:, 0]
    c, s = np.cos(a), np.sin(a)
    f = np.stack([c, s, 0 * a], 1)
    sh = np.stack([-s, c, 0 * a], 1)
    return f, sh, np.cross(f, sh)


def _write_nodal_fields(path, mesh, fields, center="Node"):
    """A dolfin-style function file: a grid sharing the mesh geometry, one vector attribute each."""
    write_mesh(path, mesh, layout="dolfinx")
    h5 = path.with_suffix(".h5")
    with h5py.File(h5, "a") as f:
        for name, v in fields.items():
            f[f"/Function/{name}/0"] = v
    tree = ET.parse(path)
    dom = tree.getroot().find("Domain")
    g = ET.SubElement(dom, "Grid", {"Name": "fields", "GridType": "Uniform"})
    ET.SubElement(g, "{https://www.w3.org/2001/XInclude}include",
                  {"xpointer": "xpointer(/Xdmf/Domain/Grid[@Name='mesh']/*[self::Topology or self::Geometry])"})
    for name, v in fields.items():
        a = ET.SubElement(g, "Attribute", {"Name": name, "AttributeType": "Vector", "Center": center})
        d = ET.SubElement(a, "DataItem", {"Dimensions": f"{len(v)} 3", "Format": "HDF"})
        d.text = f"{h5.name}:/Function/{name}/0"
    tree.write(path)


def test_nodal_fibres_from_xdmf_onto_quadrature_points(lv, tmp_path):
    f, s, n = _frames_at(lv.points)
    path = tmp_path / "fib.xdmf"
    _write_nodal_fields(path, lv, {"fiber": f, "sheet": s, "sheet_normal": n})
    assert [x.name for x in xdmf_fields(path)] == ["fiber", "sheet", "sheet_normal"]
    frames = read_fibres(lv, f"{path}:fiber", f"{path}:sheet", f"{path}:sheet_normal")
    q = quadrature_points(lv)
    assert frames.shape == (lv.n_tets, 3, 3)
    np.testing.assert_allclose(frames @ np.swapaxes(frames, 1, 2), np.broadcast_to(np.eye(3), frames.shape), atol=1e-12)
    fq, sq, nq = _frames_at(q)
    # linear interpolation of a field turning by ≤ 0.1 rad per unit: close to the field at the points
    assert np.max(np.linalg.norm(frames[:, 0] - fq, axis=1)) < 0.02
    assert np.min(np.sum(frames[:, 2] * nq, axis=1)) > 0.999
    # the mesh reads with the fields in it; a scene spec reads them too
    assert len(read_mesh(path).face_sets) == 3
    np.testing.assert_array_equal(frames_from_spec(lv, {"fibre": f"{path}:fiber", "sheet": f"{path}:sheet"}, points=q),
                                  frames)


def test_cell_and_point_fibres(lv, tmp_path):
    q2 = lv.to_quadratic()
    cf, cs, _ = _frames_at(lv.points[lv.tets].mean(axis=1))
    path = tmp_path / "cells.xdmf"
    _write_nodal_fields(path, lv, {"f": cf, "s": cs}, center="Cell")
    got = read_fibres(lv, f"{path}:f", f"{path}:s")
    np.testing.assert_allclose(got[:, 0], cf, atol=1e-14)
    # per cell onto a P2 mesh's 4 points per tet; per point from an HDF5 dataset
    got2 = read_fibres(q2, cf, cs, center="cell")
    np.testing.assert_allclose(got2[:, 1], np.repeat(cs, 4, axis=0), atol=1e-14)
    pf, ps, _ = _frames_at(quadrature_points(q2))
    with h5py.File(tmp_path / "qp.h5", "w") as h:
        h["fibre"], h["sheet"] = pf, ps
    got3 = read_fibres(q2, f"{tmp_path / 'qp.h5'}:/fibre", f"{tmp_path / 'qp.h5'}:/sheet")
    np.testing.assert_allclose(got3[:, 0], pf, atol=1e-14)


def test_bad_fibre_fields_are_refused(lv, tmp_path):
    f, s, n = _frames_at(lv.points)
    path = tmp_path / "fib.xdmf"
    _write_nodal_fields(path, lv, {"fiber": f[:-1], "sheet": s, "long": 1.5 * f, "skew": _unit(f + s)})
    with pytest.raises(ValueError, match=rf"fibre field .*fib.xdmf:fiber: {lv.n_nodes - 1} vectors on 'Node' centres;"
                                         rf" the mesh needs one per node \({lv.n_nodes}\)"):
        read_fibres(lv, f"{path}:fiber", f"{path}:sheet")
    with pytest.raises(ValueError, match=r"fibre field .*fib.xdmf:long: the vector of node 0 has length 1.5, not 1"):
        read_fibres(lv, f"{path}:long", f"{path}:sheet")
    with pytest.raises(ValueError, match=r"not orthogonal at node 0 \(\|fibre · sheet\| = 0.707"):
        read_fibres(lv, f"{path}:skew", f"{path}:sheet")
    with pytest.raises(MeshError, match="no vector attribute 'fibre' .*vector attributes: fiber, sheet, long, skew"):
        read_fibres(lv, f"{path}:fibre", f"{path}:sheet")


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


# ------------------------------------------------------------------ physics, CLI


def test_rest_tangent_of_a_read_mesh_equals_scikit_fem_stiffness(x64, lv, tmp_path, rng):
    facets, _ = _all_facets(lv)
    path = write_legacy(tmp_path / "lv.xdmf", lv, facets, _legacy_values(lv, facets))
    mesh = read_mesh(path, markers=MARKERS)
    lam, mu = 250.0, 100.0
    J = hf.force_jacobian(mesh, hf.Params(lam, mu, 0.0, 0.1))
    m = skfem.MeshTet(np.ascontiguousarray(mesh.points.T), np.ascontiguousarray(mesh.tets.T))
    K = skfem.asm(linear_elasticity(lam, mu), skfem.Basis(m, skfem.ElementVector(skfem.ElementTetP1())))
    assert abs(J + K).max() / abs(K).max() < 1e-10


def test_info_shows_sets_markers_and_fibre_fields(lv, tmp_path, capsys):
    f, s, n = _frames_at(lv.points)
    path = tmp_path / "fib.xdmf"
    _write_nodal_fields(path, lv, {"fiber": f, "sheet": s, "long": 2 * f})
    assert main(["info", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["face_sets"] == {k: len(lv.face_set(k)) for k in lv.face_sets}
    assert data["xdmf"]["layout"] == "dolfinx" and data["xdmf"]["markers_source"] == "file"
    assert [(x["name"], x["center"], x["shape"]) for x in data["xdmf"]["fields"]] == [
        ("fiber", "Node", [lv.n_nodes, 3]), ("sheet", "Node", [lv.n_nodes, 3]), ("long", "Node", [lv.n_nodes, 3])]
    assert data["xdmf"]["fields"][0]["max_unit_error"] < 1e-14
    assert data["xdmf"]["fields"][2]["max_unit_error"] == pytest.approx(1.0)
    assert main(["info", str(path), "--markers", "ENDO=1,EPI=2,BASE=3"]) == 0
    out = capsys.readouterr().out
    assert "face sets: ENDO (72), EPI (72), BASE (32)" in out
    assert f"vector fields (fibres): fiber (node, {lv.n_nodes}×3, unit)" in out and "long (node" in out
    assert "not unit: max ||v| − 1| = 1" in out
    assert main(["info", str(path), "--markers", "ENDO=1"]) == 2
    assert "marker value 2" in capsys.readouterr().err


def test_heartfem_run_takes_such_a_mesh_by_path(tmp_path, capsys):
    col = hf.shapes.column(1)
    facets = np.concatenate([col.face_set(k) for k in col.face_sets])
    values = np.concatenate([np.full(len(col.face_set(k)), i + 1) for i, k in enumerate(col.face_sets)])
    write_dolfinx(tmp_path / "col.xdmf", col, facets, values)
    (tmp_path / "markers.json").write_text(json.dumps({k: i + 1 for i, k in enumerate(col.face_sets)}))
    cfg = tmp_path / "run.toml"
    cfg.write_text(textwrap.dedent(f"""
        name = "xdmf_column"
        [mesh]
        path = "col.xdmf"
        [material]
        lam = 250.0
        mu = 100.0
        psi = 0.1
        [time]
        dt = 0.002
        t_end = 0.008
        save_every = 2
        [[effects]]
        kind = "fixed"
        nodes = "{sorted(col.face_sets)[0]}"
        [[effects]]
        kind = "pressure"
        faces = "{sorted(col.face_sets)[-1]}"
        """))
    rc = main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (summary["n_nodes"], summary["n_tets"]) == (col.n_nodes, col.n_tets)
    assert summary["max_displacement"] > 0


def test_legacy_dolfin_function_groups(lv, tmp_path, rng):
    """``HDF5File.write(Function)`` groups (cell_dofs, x_cell_dofs, cells, vector_0): DG0 per cell,
    CG1 per node (component-major over each cell's vertices in ascending order)."""
    f, s, _ = _frames_at(lv.points)
    cf, cs, _ = _frames_at(lv.points[lv.tets].mean(axis=1))
    order = rng.permutation(lv.n_tets)  # the file's cell order
    perm = rng.permutation(3 * lv.n_nodes)  # a global dof numbering: dof of (node a, component c)
    path = tmp_path / "microstructure.h5"
    with h5py.File(path, "w") as h:
        for name, cell_v, node_v in (("f0", cf, f), ("s0", cs, s)):
            g = h.create_group(f"dg0/{name}")
            g["cells"], g["x_cell_dofs"] = order, 3 * np.arange(lv.n_tets + 1)
            g["cell_dofs"] = np.arange(3 * lv.n_tets)
            g["vector_0"] = cell_v[order].ravel()
            g = h.create_group(f"cg1/{name}")
            verts = np.sort(lv.tets[order], axis=1)
            g["cells"], g["x_cell_dofs"] = order, 12 * np.arange(lv.n_tets + 1)
            g["cell_dofs"] = perm[3 * verts[:, None, :] + np.arange(3)[None, :, None]].ravel()
            vec = np.zeros(3 * lv.n_nodes)
            vec[perm] = node_v.ravel()
            g["vector_0"] = vec
    dg = read_fibres(lv, f"{path}:/dg0/f0", f"{path}:/dg0/s0")
    np.testing.assert_allclose(dg[:, 0], cf, atol=1e-14)
    cg = read_fibres(lv, f"{path}:/cg1/f0", f"{path}:/cg1/s0")
    ref = read_fibres(lv, f, s)
    np.testing.assert_allclose(cg, ref, atol=1e-14)
    with h5py.File(path, "a") as h:
        d = h["cg1/f0/cell_dofs"][()]
        h["cg1/f0/cell_dofs"][...] = np.roll(d, 1)  # a wrong dof map is caught, not read as garbage
    with pytest.raises(MeshError, match="CG1 vector function gives a node different vectors"):
        read_fibres(lv, f"{path}:/cg1/f0", f"{path}:/cg1/s0")


def test_inline_xml_data_and_mismatched_dimensions(lv, tmp_path, rng):
    facets, values = _facets(lv, rng)
    path = write_dolfinx(tmp_path / "lv.xdmf", lv, facets, values)
    text = path.read_text()
    pts = " ".join(f"{x:.17g}" for x in lv.points.ravel())
    inline = text.replace(f'<DataItem Dimensions="{lv.n_nodes} 3" Format="HDF">lv.h5:/Mesh/mesh/geometry</DataItem>',
                          f'<DataItem Dimensions="{lv.n_nodes} 3" Format="XML">{pts}</DataItem>')
    assert inline != text
    path.write_text(inline)
    assert_same_sets(read_mesh(path, markers=MARKERS), lv)
    path.write_text(text.replace(f'Dimensions="{len(facets)} 1"', f'Dimensions="{len(facets) + 1} 1"'))
    with pytest.raises(MeshError, match=rf"Attribute 'facet_tags'.*Dimensions {len(facets) + 1} 1 but the data holds "
                                        rf"{len(facets)} values"):
        read_mesh(path)
    # Dimensions that are not numbers: one check (heartfem.xdmf_io._dims) for data items and attributes alike
    for before, where in ((f'Dimensions="{len(facets)} 1"', "Attribute 'facet_tags'"),
                          (f'Dimensions="{lv.n_nodes} 3"', "Geometry")):
        path.write_text(text.replace(before, 'Dimensions="n 1"'))
        with pytest.raises(MeshError, match=rf"lv\.xdmf: .*{where}.*: DataItem Dimensions 'n 1' are not whole numbers"):
            read_mesh(path)


def test_separate_facet_file_as_meshio_converts_for_legacy_dolfin(lv, tmp_path, rng):
    """The usual gmsh → meshio → dolfin recipe: mesh.xdmf (tets) and facets.xdmf (triangles with
    cell data ``name_to_read``) on the same points."""
    import meshio

    facets, values = _facets(lv, rng)
    meshio.write(tmp_path / "mesh.xdmf", meshio.Mesh(lv.points, [("tetra", lv.tets)]))
    meshio.write(tmp_path / "facets.xdmf", meshio.Mesh(lv.points, [("triangle", facets)],
                                                       cell_data={"name_to_read": [values]}))
    assert_same_sets(read_mesh(tmp_path / "mesh.xdmf", facets=tmp_path / "facets.xdmf", markers=MARKERS), lv)
    meshio.write(tmp_path / "other.xdmf", meshio.Mesh(lv.points[:-1], [("triangle", facets[:3])],
                                                      cell_data={"name_to_read": [values[:3]]}))
    with pytest.raises(MeshError, match=r"facet file .*other.xdmf: grid 0 \('Grid'\): its geometry \(122 points\) is not the mesh's"):
        read_mesh(tmp_path / "mesh.xdmf", facets=tmp_path / "other.xdmf")
