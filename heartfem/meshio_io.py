"""Reading and writing meshes through meshio — gmsh ``.msh``, VTU, XDMF.

:func:`read_mesh` turns a file into a validated :class:`~heartfem.mesh.TetMesh` (with its named
node and face sets); :func:`write_mesh` writes one back so that :func:`read_mesh` returns it
exactly.  meshio is imported only when a file is read or written.

File conventions for sets
-------------------------
- gmsh ``.msh`` (read): 2D physical groups of triangles become face sets named by their physical
  name (``physical_<tag>`` if unnamed) and, implicitly, node sets of the same name; 0D/1D physical
  groups (vertices, lines) become node sets; 3D physical groups are ignored (all tets form the
  body, several tetra blocks are concatenated in file order).
- ``.msh`` (write, gmsh 2.2 format): tets as one block in physical volume 1 (unnamed); one triangle
  block per face set, in a named 2D physical group; one vertex block per node set in a named 0D
  physical group, omitted when it is exactly the implied node set of a same-named face set. A node
  set whose name is also a face set name but whose nodes differ is written as ``<name>:nodes``
  (the suffix is stripped on reading).
- ``.vtu`` / ``.xdmf`` (read and write): node set ``NAME`` is point data ``set:NAME`` (uint8 mask);
  face sets live in one triangle block holding every face of any set, with cell data ``set:NAME``
  (uint8 mask; zeros on the tetra block).

- FEniCS-style ``.xdmf`` (read and write, :mod:`heartfem.xdmf_io`): a tet grid plus grids of
  marked facets sharing its geometry (dolfinx ``meshtags``, legacy dolfin ``MeshFunction``);
  each marker value is a face set, named by ``read_mesh(..., markers={"ENDO": 1, ...})``, by the
  file or a ``markers.json`` beside it; ``write_mesh(..., layout="dolfinx" | "dolfin")``.

Points used by no tet are removed by :func:`read_mesh` (indices of every set remapped).

Quadratic tets: ``tetra10`` cells (meshio's node order = VTK's: vertices, then mid-edge nodes of
edges 01, 12, 02, 03, 13, 23; meshio converts gmsh's order, which swaps the last two) are read
into a quadratic :class:`~heartfem.mesh.TetMesh` and written back as ``tetra10``; their face
sets are written as ``triangle6`` (vertices, then mid-nodes of ab, bc, ca) in place of
``triangle``, and either is read (the vertex triangle names the face).  A file mixing ``tetra``
and ``tetra10`` is refused; quadratic meshes are written to ``.msh`` and ``.vtu`` (not ``.xdmf``,
whose mixed quadratic topology meshio does not read back).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping

import numpy as np

from .mesh import MeshError, TetMesh
from .xdmf_io import is_dolfin_xdmf, read_dolfin_xdmf, read_meshio_file, write_dolfin_xdmf

__all__ = ["read_mesh", "write_mesh"]

_NODES_SUFFIX = ":nodes"  # .msh node-set name when it collides with a face-set name
_SET_PREFIX = "set:"  # .vtu/.xdmf point/cell data name prefix for sets

_CELL_DIM = {"vertex": 0, "line": 1, "line3": 1, "triangle": 2, "triangle6": 2, "tetra": 3, "tetra10": 3}
_TRIANGLES = ("triangle", "triangle6")
_HIGHER_ORDER_TETS = ("tetra20", "tetra35", "tetra56")


def _gmsh_names(field_data: Mapping) -> dict:
    """(tag, dim) → name from meshio's gmsh ``field_data`` {name: [tag, dim]}."""
    names = {}
    for name, value in field_data.items():
        v = np.asarray(value).ravel()
        if v.size == 2 and np.issubdtype(v.dtype, np.integer):
            names[(int(v[0]), int(v[1]))] = str(name)
    return names


def _add(store: dict, name: str, array: np.ndarray) -> None:
    store.setdefault(name, []).append(array)


def _sets_from_meshio(m) -> tuple[dict, dict]:
    """Node and face sets {name: array} from a meshio Mesh, by the module's conventions."""
    node_parts: dict = {}
    face_parts: dict = {}
    names = _gmsh_names(m.field_data)

    def node_name(name: str) -> str:
        return name[: -len(_NODES_SUFFIX)] if name.endswith(_NODES_SUFFIX) else name

    # gmsh physical groups. msh4 (meshio fills cell_sets per physical name, handling entities in
    # several groups) or msh2 (gmsh:physical per element; gmsh repeats an element per group).
    gmsh_sets = {k: v for k, v in m.cell_sets.items() if k in m.field_data}
    if gmsh_sets:
        for name, per_block in gmsh_sets.items():
            dim = int(np.asarray(m.field_data[name]).ravel()[1])
            for block, idx in zip(m.cells, per_block):
                if idx is None or len(idx) == 0 or _CELL_DIM.get(block.type) != dim:
                    continue
                data = np.asarray(block.data)[np.asarray(idx, dtype=np.int64)]
                if dim == 2:
                    _add(face_parts, name, data[:, :3])
                elif dim in (0, 1):
                    _add(node_parts, node_name(name), data.ravel())
    elif "gmsh:physical" in m.cell_data and len(m.cell_data["gmsh:physical"]) == len(m.cells):
        for block, tags in zip(m.cells, m.cell_data["gmsh:physical"]):
            dim = _CELL_DIM.get(block.type)
            if dim is None or dim == 3:
                continue
            tags = np.asarray(tags).ravel()
            data = np.asarray(block.data)
            for tag in np.unique(tags):
                if tag == 0:  # gmsh: a zero tag means "no physical group"
                    continue
                name = names.get((int(tag), dim), f"physical_{int(tag)}")
                rows = data[tags == tag]
                if dim == 2:
                    _add(face_parts, name, rows[:, :3])
                else:
                    _add(node_parts, node_name(name), rows.ravel())
    # physical names without elements still define (empty) sets
    for (_tag, dim), name in names.items():
        if dim == 2:
            face_parts.setdefault(name, [])
        elif dim in (0, 1):
            node_parts.setdefault(node_name(name), [])

    # heartfem's .vtu/.xdmf convention: "set:NAME" masks
    for key, mask in m.point_data.items():
        if key.startswith(_SET_PREFIX):
            _add(node_parts, key[len(_SET_PREFIX) :], np.flatnonzero(np.asarray(mask).ravel()))
    for key, per_block in m.cell_data.items():
        if not key.startswith(_SET_PREFIX):
            continue
        name = key[len(_SET_PREFIX) :]
        face_parts.setdefault(name, [])
        for block, mask in zip(m.cells, per_block):
            if block.type in _TRIANGLES:
                _add(face_parts, name, np.asarray(block.data)[np.asarray(mask).ravel() != 0][:, :3])

    node_sets = {
        k: (np.concatenate(v).astype(np.int64) if v else np.zeros(0, np.int64))
        for k, v in node_parts.items()
    }
    face_sets = {
        k: (np.concatenate(v).astype(np.int64) if v else np.zeros((0, 3), np.int64))
        for k, v in face_parts.items()
    }
    return node_sets, face_sets


def read_mesh(path: str | os.PathLike, *, markers: Mapping | None = None,
              facets: str | os.PathLike | None = None) -> TetMesh:
    """Read a tet mesh (linear or quadratic) and its sets with meshio (module docstring).

    Reads gmsh ``.msh`` (v2 ASCII/binary, v4.1), ``.vtu``, ``.xdmf`` and any other format meshio
    reads that holds ``tetra`` or ``tetra10`` cells. All tetra blocks are concatenated in file
    order; points used by no tet are removed (sets renumbered); inverted tets are re-oriented
    with a warning.

    An ``.xdmf`` in the FEniCS layouts (several grids: a tet grid and grids of marked facets
    sharing its geometry, as dolfin's ``MeshFunction`` and dolfinx's ``meshtags`` are written) is
    read by :func:`heartfem.xdmf_io.read_dolfin_xdmf`: each marker value becomes a face set, named
    by ``markers`` (``{"ENDO": 1, "EPI": 2, "BASE": 3}``), else by the names the file or a
    ``markers.json`` beside it carries, else ``marker_<value>``. ``markers`` is refused for
    other files.

    Raises:
        MeshError: naming the file and the reason (missing, unreadable, no tetra cells, tets of
            order > 2 or of mixed order, a bad element or a face-set face not on the boundary).
    """
    import meshio


    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"{path}: no such file")
    if path.lower().endswith(".xdmf") and (facets is not None or is_dolfin_xdmf(path)):
        return read_dolfin_xdmf(path, markers=markers, facets=facets)
    if facets is not None:
        raise MeshError(f"{path}: facets = {os.fspath(facets)!r} give the marked facets of an .xdmf mesh")
    if markers is not None:
        raise MeshError(f"{path}: markers name the facet markers of a FEniCS-style XDMF file (a tet grid plus "
                        "a grid of marked facets); this file is not one")
    m = read_meshio_file(path, meshio)
    types = [b.type for b in m.cells]
    higher = sorted(set(types) & set(_HIGHER_ORDER_TETS))
    if higher:
        raise MeshError(
            f"{path}: tets of order > 2 {higher} are not supported; export 'tetra' or 'tetra10' cells "
            "(gmsh: Mesh.ElementOrder 1 or 2)"
        )
    kinds = sorted({b.type for b in m.cells} & {"tetra", "tetra10"})
    if len(kinds) > 1:
        raise MeshError(f"{path}: the file mixes linear 'tetra' and quadratic 'tetra10' cells; give one order")
    blocks = [np.asarray(b.data) for b in m.cells if b.type in ("tetra", "tetra10")]
    if not blocks:
        found = sorted(set(types)) or "none"
        raise MeshError(f"{path}: no tetra cells (cell types found: {found})")
    points = np.asarray(m.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"{path}: points must be 3-D, got shape {points.shape}")
    try:
        node_sets, face_sets = _sets_from_meshio(m)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mesh = TetMesh.from_arrays(points, np.concatenate(blocks), node_sets, face_sets)
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from None
    for w in caught:  # name the file in repair warnings
        warnings.warn(f"{path}: {w.message}", w.category, stacklevel=2)
    return mesh.compact()


def write_mesh(path: str | os.PathLike, mesh: TetMesh, *, binary: bool | None = None,
               layout: str | None = None, markers: Mapping | None = None) -> None:
    """Write ``mesh`` with its sets so that :func:`read_mesh` gives them back exactly.

    ``.msh`` is written in gmsh 2.2 format (ASCII by default, binary with ``binary=True``);
    ``.vtu`` (binary by default, ASCII with ``binary=False``) and ``.xdmf`` (with an ``.h5`` data
    file beside it) use ``set:NAME`` masks. Conventions in the module docstring.
    ``layout="dolfinx"`` or ``"dolfin"`` (``.xdmf`` only) writes the FEniCS layout instead — a tet
    grid and a grid of facet markers sharing its geometry, the values from ``markers``
    (:func:`heartfem.xdmf_io.write_dolfin_xdmf`); quadratic meshes too.

    Raises:
        MeshError: for an extension other than .msh, .vtu, .xdmf, a layout or markers that do not
            apply, or a failed write.
    """
    import meshio

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if layout is not None or markers is not None:
        if ext != ".xdmf" or layout is None:
            raise MeshError(f"{path}: layout and markers write FEniCS-style XDMF: give a .xdmf path and "
                            "layout='dolfinx' or 'dolfin'")

        return write_dolfin_xdmf(path, mesh, layout=layout, markers=markers)
    if ext == ".msh":
        m = _to_meshio_gmsh(mesh, meshio)
        kwargs = {"file_format": "gmsh22", "binary": bool(binary)}
    elif ext == ".vtu":
        m = _to_meshio_masks(mesh, meshio)
        kwargs = {"file_format": "vtu", "binary": True if binary is None else bool(binary)}
    elif ext == ".xdmf":
        if mesh.order == 2:
            # meshio (5.3) writes mixed tetra10 + triangle6 XDMF topologies that its own reader
            # misparses (it miscounts the nodes of quadratic cells in a mixed topology)
            raise MeshError(f"{path}: quadratic meshes are written as .vtu or .msh (meshio cannot read "
                            "back a quadratic XDMF with face sets)")
        m = _to_meshio_masks(mesh, meshio)
        kwargs = {"file_format": "xdmf"}
    else:
        raise MeshError(f"{path}: cannot write format {ext!r}; use .msh, .vtu or .xdmf")
    try:
        meshio.write(path, m, **kwargs)
    except Exception as exc:
        raise MeshError(f"{path}: cannot write mesh: {type(exc).__name__}: {exc}") from exc


def _cell_types(mesh: TetMesh) -> tuple[str, str]:
    return ("tetra", "triangle") if mesh.order == 1 else ("tetra10", "triangle6")


def _to_meshio_gmsh(mesh: TetMesh, meshio):
    tet_type, tri_type = _cell_types(mesh)
    cells = [(tet_type, mesh.tets)]
    physical = [np.ones(mesh.n_tets, dtype=np.int32)]
    field_data = {}
    tag = 0
    for name, faces in mesh.face_sets.items():
        tag += 1
        field_data[name] = np.array([tag, 2])
        if len(faces):
            cells.append((tri_type, mesh.face_set_quadratic(name)))
            physical.append(np.full(len(faces), tag, dtype=np.int32))
    tag = 0
    for name, nodes in mesh.node_sets.items():
        if name in mesh.face_sets:
            if np.array_equal(nodes, mesh.face_set_nodes(name)):
                continue  # implied by the face set on reading
            name = name + _NODES_SUFFIX
        tag += 1
        field_data[name] = np.array([tag, 0])
        if len(nodes):
            cells.append(("vertex", nodes[:, None]))
            physical.append(np.full(len(nodes), tag, dtype=np.int32))
    return meshio.Mesh(
        mesh.points,
        cells,
        cell_data={"gmsh:physical": physical, "gmsh:geometrical": [p.copy() for p in physical]},
        field_data=field_data,
    )


def _to_meshio_masks(mesh: TetMesh, meshio):
    n_b = len(mesh.boundary_faces())
    in_any = np.zeros(n_b, dtype=bool)
    idx = {}
    for name, faces in mesh.face_sets.items():
        idx[name] = mesh.face_set_index(name)
        in_any[idx[name]] = True
    used = np.flatnonzero(in_any)
    position = np.full(n_b, -1, dtype=np.int64)
    position[used] = np.arange(len(used))
    tet_type, tri_type = _cell_types(mesh)
    cells = [(tet_type, mesh.tets)]
    if len(used):
        cells.append((tri_type, mesh.boundary_faces_quadratic()[used]))
    cell_data = {}
    for name in mesh.face_sets:
        masks = [np.zeros(mesh.n_tets, dtype=np.uint8)]
        if len(used):
            tri = np.zeros(len(used), dtype=np.uint8)
            tri[position[idx[name]]] = 1
            masks.append(tri)
        cell_data[_SET_PREFIX + name] = masks
    point_data = {}
    for name, nodes in mesh.node_sets.items():
        mask = np.zeros(mesh.n_nodes, dtype=np.uint8)
        mask[nodes] = 1
        point_data[_SET_PREFIX + name] = mask
    return meshio.Mesh(mesh.points, cells, point_data=point_data, cell_data=cell_data)
