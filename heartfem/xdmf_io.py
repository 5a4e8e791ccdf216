"""FEniCS-style XDMF meshes: a tet grid plus grids of marked facets sharing its geometry.

The layouts read and written here (docs/mesh_io.md) are the ones dolfin and dolfinx produce:

- **dolfinx** (``XDMFFile.write_mesh`` then ``write_meshtags``): ``Domain`` holds the mesh
  ``<Grid Name="mesh">`` (``Topology TopologyType="Tetrahedron"``, ``Geometry GeometryType="XYZ"``,
  data in ``mesh.h5:/Mesh/mesh/topology`` and ``/geometry``) and one grid per meshtags
  (``<Grid Name="facet_tags">``) whose first child is ``<xi:include
  xpointer="xpointer(/Xdmf/Domain/Grid[@Name='mesh']/Geometry)"/>``, then a ``Triangle``
  topology of the tagged facets only (``/MeshTags/facet_tags/topology``) and ``<Attribute
  Center="Cell">`` with one value each (``/MeshTags/facet_tags/Values``).
- **legacy dolfin** (``XDMFFile.write(mesh)`` then ``write(MeshFunction)`` into the same file):
  the mesh grid (``/Mesh/0/mesh/...``), then a second grid whose geometry is ``<Geometry
  Reference="XML">/Xdmf/Domain/Grid/Geometry</Geometry>`` (an ``xi:include`` is read too) with
  the topology of *every* facet (``/MeshFunction/0/topology``) and one value each
  (``/MeshFunction/0/values``), 0 on facets that carry no marker.

Reading (:func:`read_dolfin_xdmf`, reached through :func:`heartfem.read_mesh` for any ``.xdmf``
with several grids or a shared geometry): the first tet grid (``Tetrahedron`` or
``Tetrahedron_10``, node order as VTK/meshio) is the body; every grid sharing its geometry with a
``Triangle``/``Triangle_6`` topology and a cell attribute gives facet markers, each non-zero value a
face set; ``Polyvertex`` grids give node sets the same way; tag grids of tets (cell tags) are
listed by :func:`describe_xdmf` but not read.  Value 0 — and the largest unsigned integer, an
uninitialised dolfin ``MeshFunction`` — means "unmarked".  Names, first found wins:

1. the ``markers`` argument, ``{"ENDO": 1, "EPI": 2, "BASE": 3}`` (a value may also be
   ``[value, dim]`` with dim 2 for facets, 0 for vertices);
2. the file: an ``<Information Name="markers">`` element holding that mapping as JSON (what
   :func:`write_dolfin_xdmf` writes), or ``<Information Name="ENDO">1</Information>`` elements
   (dolfinx ``write_information``);
3. a ``markers.json`` (or ``<stem>.markers.json``) beside the file — the sidecar cardiac mesh
   generators (cardiac-geometries) write, ``{"ENDO": [1, 2], ...}``;
4. otherwise each value ``v`` names the set ``marker_<v>``.

With names (1–3) a marked value that has none is an error naming it; so is a marked facet that is
not a boundary face of the tets (naming the facet's row in its grid, its nodes and its value).

Writing (:func:`write_dolfin_xdmf`): the same two layouts, one ``.xdmf`` and its ``.h5`` beside;
each face set gets a value (``markers`` or 1, 2, … in set order), node sets that are not the
nodes of a same-named face set become a vertex tag grid, and the names are stored in an
``Information`` element, so ParaView, dolfin/dolfinx and :func:`read_dolfin_xdmf` open it.

Fields (fibre, sheet, normal): :func:`xdmf_fields` lists the vector attributes of a file
(name, centre, shape) and :func:`read_field` reads one — ``FILE.xdmf:NAME`` (an XDMF attribute),
``FILE.h5:/PATH`` (an HDF5 dataset), or ``FILE.vtu:NAME`` (meshio point or cell data);
:func:`heartfem.fibres.read_fibres` puts them on the quadrature points.
"""

from __future__ import annotations

import json
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .mesh import MeshError, TetMesh, format_list, lookup_rows

__all__ = ["is_dolfin_xdmf", "read_dolfin_xdmf", "write_dolfin_xdmf", "describe_xdmf", "xdmf_fields",
           "read_field", "XdmfField", "read_meshio_file"]

_XI = "http://www.w3.org/2001/XInclude"
#: XDMF topology type (lower case) → (dimension, nodes per cell)
_TOPOLOGY = {"tetrahedron": (3, 4), "tetrahedron_10": (3, 10), "tet_10": (3, 10), "triangle": (2, 3),
             "triangle_6": (2, 6), "tri_6": (2, 6), "polyvertex": (0, 1)}
_UNMARKED_MAX = (np.iinfo(np.uint32).max, np.iinfo(np.uint64).max, np.iinfo(np.int32).max,
                 np.iinfo(np.int64).max)



def read_meshio_file(path: str, meshio):
    """meshio.read with the format chosen from the extension and every failure as MeshError.

    The format's own reader (``meshio.gmsh.read``, ``meshio.vtu.read``, ...) is called directly:
    ``meshio.read`` tries e.g. ANSYS before gmsh for .msh, prints each failure and calls
    ``sys.exit`` when none works.
    """
    ext = os.path.splitext(path)[1].lower()
    formats = ["gmsh"] if ext == ".msh" else meshio.extension_to_filetypes.get(ext)
    if not formats:
        raise MeshError(
            f"{path}: unsupported mesh format {ext or '(no extension)'!r}; use .msh, .vtu or "
            ".xdmf (or another extension meshio reads)"
        )
    reasons = []
    for fmt in formats:
        reader = getattr(getattr(meshio, fmt, None), "read", None)
        if reader is None:
            reasons.append(f"as {fmt}: no meshio reader")
            continue
        try:
            return reader(path)
        except Exception as exc:  # meshio raises ReadError, ValueError, KeyError, ... on bad files
            why = str(exc) or f"not a valid {fmt} file"
            reasons.append(f"as {fmt}: {type(exc).__name__}: {why}")
    raise MeshError(f"{path}: cannot read mesh ({'; '.join(reasons)})")

def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _data_item(element):
    """The first ``<DataItem>`` child of ``element`` (a Topology, Geometry or Attribute), or None."""
    return next((c for c in element if _local(c.tag) == "DataItem"), None)


def _dims(item, where: str) -> tuple[int, ...]:
    """A DataItem's ``Dimensions`` as ints (``()`` without the attribute or without an item)."""
    text = (item.get("Dimensions") or "") if item is not None else ""
    try:
        return tuple(int(d) for d in text.split())
    except ValueError:
        raise MeshError(f"{where}: DataItem Dimensions {text!r} are not whole numbers") from None


# --------------------------------------------------------------------------------------------
# the document: grids, references, data items
# --------------------------------------------------------------------------------------------


class _Doc:
    """A parsed XDMF file: its folder (for the HDF5 files it names) and its element tree."""

    def __init__(self, path: str):
        self.path = path
        self.folder = os.path.dirname(os.path.abspath(path))
        try:
            self.root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise MeshError(f"{path}: not a valid XDMF (XML) file: {exc}") from None
        except OSError as exc:
            raise MeshError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if _local(self.root.tag) != "Xdmf":
            raise MeshError(f"{path}: not an XDMF file (root element <{_local(self.root.tag)}>, expected <Xdmf>)")
        self.domain = next((c for c in self.root if _local(c.tag) == "Domain"), None)
        if self.domain is None:
            raise MeshError(f"{path}: the XDMF file has no <Domain>")
        self._h5 = {}

    def close(self):
        for f in self._h5.values():
            f.close()
        self._h5.clear()

    def grids(self) -> list:
        """The Uniform grids directly under Domain (a Collection's own grids are not meshes here)."""
        return [g for g in self.domain if _local(g.tag) == "Grid"
                and g.get("GridType", "Uniform") == "Uniform"]

    def xpath(self, expr: str, where: str):
        """The element an XPath of the forms dolfin/dolfinx write points at (``/Xdmf/Domain/…``,
        ``//Grid[@Name="mesh"]/Geometry``)."""
        e = expr.strip()
        m = re.fullmatch(r"xpointer\((.*)\)", e, flags=re.S)
        if m:
            e = m.group(1).strip()
        if e.startswith("//"):
            rel = "." + e
        elif e.startswith("/"):
            parts = e.lstrip("/").split("/", 1)
            if _local(parts[0]).split("[")[0] != "Xdmf":
                raise MeshError(f"{self.path}: {where}: cannot resolve {expr!r} (it must start at /Xdmf)")
            rel = parts[1] if len(parts) > 1 else "."
        else:
            rel = e
        try:
            found = self.root.find(rel)
        except (SyntaxError, KeyError) as exc:
            raise MeshError(f"{self.path}: {where}: cannot resolve the reference {expr!r} ({exc})") from None
        if found is None:
            raise MeshError(f"{self.path}: {where}: the reference {expr!r} points at nothing")
        return found

    def child(self, grid, name: str, where: str):
        """``grid``'s child element ``name`` (Topology or Geometry), following an ``xi:include``
        or a ``Reference="XML"`` to where it really is."""
        for c in grid:
            tag = _local(c.tag)
            if tag == name:
                if c.get("Reference"):
                    return self.xpath(c.text or "", f"{where} <{name} Reference>")
                return c
            if tag == "include":
                ptr = c.get("xpointer", "").strip()
                inner = re.fullmatch(r"xpointer\((.*)\)", ptr, flags=re.S)
                ptr = inner.group(1).strip() if inner else ptr
                # dolfin's time series: xpointer(//Grid[@Name="mesh"]/*[self::Topology or self::Geometry])
                several = re.fullmatch(r"(.*)/\*\[\s*(self::\w+(?:\s+or\s+self::\w+)*)\s*\]", ptr, flags=re.S)
                if several:
                    if name not in re.findall(r"self::(\w+)", several.group(2)):
                        continue
                    parent = self.xpath(several.group(1), f"{where} <xi:include>")
                    ref = next((x for x in parent if _local(x.tag) == name), None)
                    if ref is not None:
                        return ref
                    continue
                ref = self.xpath(ptr, f"{where} <xi:include>")
                if _local(ref.tag) == name:
                    return ref
        return None

    def data(self, item, where: str) -> np.ndarray:
        """The array of a ``DataItem`` (Format HDF or XML), shaped by its Dimensions."""
        if item is None:
            raise MeshError(f"{self.path}: {where}: no <DataItem>")
        if item.get("Reference"):
            item = self.xpath(item.text or "", where)
        dims = _dims(item, f"{self.path}: {where}")
        fmt = item.get("Format", "XML")
        text = (item.text or "").strip()
        if fmt == "HDF":
            file, sep, dset = text.partition(":")
            if not sep:
                raise MeshError(f"{self.path}: {where}: HDF data item {text!r} is not FILE.h5:/PATH")
            arr = self._read_h5(file.strip(), dset.strip(), where)
        elif fmt == "XML":
            number = item.get("NumberType", item.get("DataType", "Float"))
            dtype = np.float64 if number == "Float" else np.int64
            try:
                arr = np.array(text.split(), dtype=dtype)
            except ValueError:
                raise MeshError(f"{self.path}: {where}: XML data item holds non-numbers") from None
        else:
            raise MeshError(f"{self.path}: {where}: data Format {fmt!r} is not supported (HDF or XML)")
        if dims:
            if int(np.prod(dims)) != arr.size:
                raise MeshError(f"{self.path}: {where}: Dimensions {' '.join(map(str, dims))} but the data "
                                f"holds {arr.size} values (shape {arr.shape})")
            arr = arr.reshape(dims)
        return arr

    def _read_h5(self, file: str, dset: str, where: str) -> np.ndarray:
        import h5py

        full = file if os.path.isabs(file) else os.path.join(self.folder, file)
        if full not in self._h5:
            if not os.path.isfile(full):
                raise MeshError(f"{self.path}: {where}: the HDF5 file {file!r} it names is missing "
                                f"(looked for {full})")
            try:
                self._h5[full] = h5py.File(full, "r")
            except OSError as exc:
                raise MeshError(f"{self.path}: {where}: cannot open {full} as HDF5: {exc}") from None
        h5 = self._h5[full]
        if dset not in h5 or not isinstance(h5[dset], h5py.Dataset):
            raise MeshError(f"{self.path}: {where}: {file} has no dataset {dset!r}")
        return np.asarray(h5[dset][()])


def _topology(doc: _Doc, grid, where: str):
    """(dim, nodes per cell, cells (C, k) int64) of a grid's Topology, or None without one."""
    topo = doc.child(grid, "Topology", where)
    if topo is None:
        return None
    kind = topo.get("TopologyType", topo.get("Type", ""))
    if kind.lower() not in _TOPOLOGY:
        return (None, kind, None)
    dim, k = _TOPOLOGY[kind.lower()]
    item = _data_item(topo)
    cells = doc.data(item, f"{where} Topology").reshape(-1, k)
    if cells.size and not np.issubdtype(cells.dtype, np.integer):
        if not np.all(cells == np.round(cells)):
            raise MeshError(f"{doc.path}: {where} Topology: node indices are not integers")
    return dim, k, cells.astype(np.int64)


def _scalar_dims(attribute, where: str) -> bool:
    """Whether an Attribute's DataItem has one value per entity (Dimensions ``n`` or ``n 1``)."""
    dims = _dims(_data_item(attribute), where)
    return len(dims) <= 1 or (len(dims) == 2 and dims[1] == 1)


def _grid_name(grid, i: int) -> str:
    return f"grid {i} ({grid.get('Name')!r})" if grid.get("Name") else f"grid {i}"


def _attributes(doc: _Doc, grid, where: str) -> list:
    return [a for a in grid if _local(a.tag) == "Attribute"]


# --------------------------------------------------------------------------------------------
# what a file holds
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class XdmfField:
    """A vector attribute of an XDMF file: ``name``, ``center`` (Node, Cell or Other), ``shape``,
    the grid it sits on; ``spec`` reads it with :func:`read_field`."""

    name: str
    center: str
    shape: tuple
    grid: str
    spec: str


@dataclass
class _Layout:
    doc: _Doc
    mesh_grid: object
    mesh_index: int
    geometry: object
    points: np.ndarray
    tets: np.ndarray
    tag_grids: list = field(default_factory=list)  # (index, grid, dim, cells, values, attribute name)
    layout: str = "dolfinx"


def _parse(doc: _Doc) -> _Layout:
    grids = doc.grids()
    if not grids:
        raise MeshError(f"{doc.path}: the XDMF Domain holds no Uniform <Grid>")
    mesh_i = None
    topo = {}
    for i, g in enumerate(grids):
        t = _topology(doc, g, _grid_name(g, i))
        topo[i] = t
        if mesh_i is None and t is not None and t[0] == 3 and not _attributes(doc, g, ""):
            mesh_i = i
    if mesh_i is None:  # a tet grid carrying attributes (cell tags written on the mesh grid)
        mesh_i = next((i for i, t in topo.items() if t is not None and t[0] == 3), None)
    if mesh_i is None:
        kinds = sorted({str(t[1]) if t else "none" for t in topo.values()})
        raise MeshError(f"{doc.path}: no grid of tetrahedra (Tetrahedron or Tetrahedron_10 topology) among its "
                        f"{len(grids)} grid(s); topologies found: {', '.join(kinds)}")
    mg = grids[mesh_i]
    where = _grid_name(mg, mesh_i)
    geom = doc.child(mg, "Geometry", where)
    if geom is None:
        raise MeshError(f"{doc.path}: {where}: the mesh grid has no <Geometry>")
    gtype = geom.get("GeometryType", geom.get("Type", "XYZ"))
    if gtype != "XYZ":
        raise MeshError(f"{doc.path}: {where}: GeometryType {gtype!r}; heartfem needs 3-D points (XYZ)")
    item = _data_item(geom)
    points = np.asarray(doc.data(item, f"{where} Geometry"), np.float64).reshape(-1, 3)
    lay = _Layout(doc, mg, mesh_i, geom, points, topo[mesh_i][2])
    _collect_tags(doc, grids, topo, lay, skip=mesh_i, geom=geom)
    return lay


def _collect_tags(doc: _Doc, grids, topo, lay: _Layout, *, skip=None, geom=None, external=False) -> None:
    """Append to ``lay.tag_grids`` every grid of ``doc`` on the mesh's geometry (``geom`` by
    reference, or equal coordinates) with a scalar cell attribute."""
    points = lay.points
    for i, g in enumerate(grids):
        if i == skip or topo[i] is None or topo[i][0] is None:
            continue
        gw = (f"facet file {doc.path}: " if external else "") + _grid_name(g, i)
        gg = doc.child(g, "Geometry", gw)
        if gg is None or (geom is not None and gg is geom):
            if gg is None:
                continue
        else:
            other = doc.data(_data_item(gg), f"{gw} Geometry")
            if other.size != points.size or not np.allclose(other.reshape(-1, 3), points):
                if external:
                    raise MeshError(f"{gw}: its geometry ({other.size // 3} points) is not the mesh's "
                                    f"({len(points)} points of {lay.doc.path}); the facets must index the mesh's points")
                continue  # another mesh's grid
        attrs = [a for a in _attributes(doc, g, gw) if a.get("Center", "Node") == "Cell"
                 and a.get("AttributeType", "Scalar") == "Scalar"
                 and _scalar_dims(a, f"{doc.path}: {gw} Attribute {a.get('Name')!r}")]
        for a in attrs:
            aw = f"{gw} Attribute {a.get('Name')!r}"
            values = doc.data(_data_item(a), aw)
            if values.size != len(topo[i][2]):
                raise MeshError(f"{doc.path}: {aw}: {values.size} values for the grid's {len(topo[i][2])} cells")
            lay.tag_grids.append((aw, g, topo[i][0], topo[i][2], values.reshape(-1), a.get("Name") or gw))
        if any(_local(c.tag) == "Geometry" and c.get("Reference") for c in g):
            lay.layout = "dolfin"


def is_dolfin_xdmf(path) -> bool:
    """True when ``path`` is an XDMF file whose Domain holds several Uniform grids or a grid whose
    geometry is a reference (the dolfin/dolfinx layouts); False for anything else (meshio's
    single-grid files, time series), also for files that cannot be parsed."""
    try:
        root = ET.parse(os.fspath(path)).getroot()
    except (ET.ParseError, OSError):
        return False
    domain = next((c for c in root if _local(c.tag) == "Domain"), None)
    if domain is None:
        return False
    grids = [g for g in domain if _local(g.tag) == "Grid"]
    if any(g.get("GridType", "Uniform") != "Uniform" for g in grids):
        return False
    refs = any(_local(c.tag) == "include" or c.get("Reference") for g in grids for c in g)
    return len(grids) > 1 or refs


# --------------------------------------------------------------------------------------------
# marker names
# --------------------------------------------------------------------------------------------


def _norm_markers(markers: Mapping, where: str) -> dict:
    """{name: (value, dim)} from {name: value | [value, dim]} (dim 2 facets, 0 vertices, 3 cells)."""
    if not isinstance(markers, Mapping):
        raise MeshError(f"{where}: markers must map names to values, e.g. {{ENDO = 1, EPI = 2}}, got {markers!r}")
    out = {}
    for name, v in markers.items():
        vv = v if isinstance(v, (list, tuple)) else [v, 2]
        if len(vv) != 2 or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in vv):
            raise MeshError(f"{where}: markers.{name}: expected an integer value (or [value, dim]), got {v!r}")
        out[str(name)] = (int(vv[0]), int(vv[1]))
    seen = {}
    for name, key in out.items():
        if key in seen:
            raise MeshError(f"{where}: markers {seen[key]!r} and {name!r} both name value {key[0]} (dim {key[1]})")
        seen[key] = name
    return out


def _file_markers(doc: _Doc) -> tuple[dict | None, str | None]:
    """Names carried by the file or its sidecar: ({name: (value, dim)}, where) or (None, None)."""
    infos = [e for e in doc.root.iter() if _local(e.tag) == "Information"]
    for e in infos:
        if e.get("Name") in ("markers", "facet_markers"):
            text = (e.text or e.get("Value") or "").strip()
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise MeshError(f"{doc.path}: <Information Name={e.get('Name')!r}>: not JSON ({exc})") from None
            return _norm_markers(data, f"{doc.path}: <Information Name={e.get('Name')!r}>"), "file"
    named = {}
    for e in infos:
        text = (e.text or e.get("Value") or "").strip()
        if e.get("Name") and re.fullmatch(r"[+-]?\d+", text):
            named[e.get("Name")] = int(text)
    if named:
        return _norm_markers(named, f"{doc.path}: <Information>"), "file"
    stem = os.path.splitext(os.path.basename(doc.path))[0]
    for side in (f"{stem}.markers.json", "markers.json"):
        full = os.path.join(doc.folder, side)
        if os.path.isfile(full):
            try:
                with open(full) as f:
                    data = json.load(f)
            except (OSError, json.JSONDecodeError) as exc:
                raise MeshError(f"{full}: cannot read the marker names: {exc}") from None
            return _norm_markers(data, full), full
    return None, None


def _is_unmarked(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values)
    out = v == 0
    if np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating):
        for m in _UNMARKED_MAX:
            out |= v == m
    return out


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


def read_dolfin_xdmf(path, markers: Mapping | None = None, facets=None) -> TetMesh:
    """The :class:`~heartfem.mesh.TetMesh` of a dolfin/dolfinx XDMF file with its facet markers as
    face sets (and vertex markers as node sets), named as the module docstring says.

    ``facets``: another XDMF file holding the marked facets on the same points (the two files of
    a mesh converted for legacy dolfin with meshio: ``mesh.xdmf`` of tets, ``facets.xdmf`` of
    triangles with a cell attribute); its names, if it carries them, come after the mesh file's.

    Raises:
        MeshError: naming the file and the grid, data item, facet or marker value that is wrong
            (missing HDF5 file or dataset, no tet grid, a marked facet not on the boundary, a
            marker value with no name, a bad element).
    """
    path = os.fspath(path)
    doc = _Doc(path)
    fdoc = None
    try:
        lay = _parse(doc)
        names, source = _file_markers(doc)
        if facets is not None:
            fdoc = _Doc(os.fspath(facets))
            fgrids = fdoc.grids()
            ftopo = {i: _topology(fdoc, g, _grid_name(g, i)) for i, g in enumerate(fgrids)}
            before = len(lay.tag_grids)
            _collect_tags(fdoc, fgrids, ftopo, lay, external=True)
            if len(lay.tag_grids) == before:
                raise MeshError(f"{fdoc.path}: no grid of marked facets (a Triangle topology with a scalar "
                                "Attribute Center=\"Cell\")")
            if names is None:
                names, source = _file_markers(fdoc)
        if markers is not None:  # the argument's names replace the file's for the dimensions it names
            given = _norm_markers(markers, f"{path}: markers")
            dims = {d for _, d in given.values()}
            kept = {k: v for k, v in (names or {}).items() if v[1] not in dims and k not in given}
            names, source = {**kept, **given}, "the markers argument" + (f" and {source}" if kept else "")
        return _build(lay, names, source)
    finally:
        doc.close()
        if fdoc is not None:
            fdoc.close()


def _build(lay: _Layout, names: dict | None, source: str | None) -> TetMesh:
    path = lay.doc.path
    points, tets = lay.points, lay.tets
    n = len(points)
    bad = np.flatnonzero((tets < 0) | (tets >= n))
    if len(bad):
        e = bad[0] // tets.shape[1]
        raise MeshError(f"{path}: {_grid_name(lay.mesh_grid, lay.mesh_index)}: tet {e} has node index out of "
                        f"range [0, {n}): {tets[e].tolist()}")
    by_value = {} if names is None else {key: name for name, key in names.items()}
    face_parts, node_parts = {}, {}
    if names is not None:
        for name, (_v, dim) in names.items():
            (face_parts if dim == 2 else node_parts if dim == 0 else {}).setdefault(name, [])
    # boundary faces of the vertex tets (facets are named by their vertices)
    from .mesh import TET_FACES

    vt = tets[:, :4]
    keys = np.sort(vt[:, TET_FACES].reshape(-1, 3), axis=1)
    uniq, counts = np.unique(keys, axis=0, return_counts=True)
    for gw, grid, dim, cells, values, aname in lay.tag_grids:
        if dim == 3:
            continue  # cell tags: no cell sets in a TetMesh
        if cells.size and (cells.min() < 0 or cells.max() >= n):
            r = int(np.flatnonzero(((cells < 0) | (cells >= n)).any(axis=1))[0])
            raise MeshError(f"{path}: {gw}: entity {r} has node index out of range [0, {n}): {cells[r].tolist()}")
        keep = ~_is_unmarked(values)
        if not np.all(values[keep] == np.round(values[keep])):
            raise MeshError(f"{path}: {gw}: marker values must be integers")
        vals = values.astype(np.int64)
        for v in np.unique(vals[keep]):
            rows = np.flatnonzero(keep & (vals == v))
            name = by_value.get((int(v), dim))
            if name is None:
                listed = [f"{k} = {key[0]}" for k, key in (names or {}).items() if key[1] == dim]
                if listed:  # names for this dimension, but none for this value
                    what = "facets" if dim == 2 else "vertices"
                    raise MeshError(
                        f"{path}: {gw}: marker value {int(v)} ({len(rows)} {what}, e.g. row {rows[0]}) has no "
                        f"name in the markers from {source} ({', '.join(listed)}); add it, e.g. markers = "
                        f"{{NAME = {int(v)}}}")
                name = f"marker_{int(v)}" if dim == 2 else f"vertex_marker_{int(v)}"
            if dim == 2:
                tri = cells[rows, :3]
                where = lookup_rows(uniq, np.sort(tri, axis=1))
                shared = np.where(where >= 0, counts[np.maximum(where, 0)], 0)
                off = np.flatnonzero(shared != 1)
                if len(off):
                    r = rows[off[0]]
                    why = "an interior face shared by two tets" if shared[off[0]] == 2 else "not a face of any tet"
                    raise MeshError(
                        f"{path}: {gw}: marked facet {r} (nodes {cells[r, :3].tolist()}, value {int(v)}, set "
                        f"{name!r}) is not a boundary face of the tets: it is {why} ({len(off)} such facet(s) "
                        f"with this value: rows {format_list(rows[off])}); face sets must lie on the boundary")
                face_parts.setdefault(name, []).append(tri)
            elif dim == 0:
                node_parts.setdefault(name, []).append(cells[rows, 0])
    face_sets = {k: (np.concatenate(v) if v else np.zeros((0, 3), np.int64)) for k, v in face_parts.items()}
    node_sets = {k: (np.unique(np.concatenate(v)) if v else np.zeros(0, np.int64)) for k, v in node_parts.items()}
    import warnings

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mesh = TetMesh.from_arrays(points, tets, node_sets, face_sets)
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from None
    for w in caught:
        warnings.warn(f"{path}: {w.message}", w.category, stacklevel=3)
    return mesh.compact()


def describe_xdmf(path, facets=None) -> dict:
    """What a dolfin/dolfinx XDMF file (and its ``facets`` file, as :func:`read_dolfin_xdmf`) holds,
    for ``heartfem info``: layout, the mesh grid, each tag grid (name, dimension, count, values),
    the marker names and where they came from, and the vector fields (:func:`xdmf_fields`)."""
    path = os.fspath(path)
    doc = _Doc(path)
    fdoc = None
    try:
        lay = _parse(doc)
        names, source = _file_markers(doc)
        if facets is not None:
            fdoc = _Doc(os.fspath(facets))
            fgrids = fdoc.grids()
            ftopo = {i: _topology(fdoc, g, _grid_name(g, i)) for i, g in enumerate(fgrids)}
            before = len(lay.tag_grids)
            _collect_tags(fdoc, fgrids, ftopo, lay, external=True)
            if len(lay.tag_grids) == before:
                raise MeshError(f"{fdoc.path}: no grid of marked facets (a Triangle topology with a scalar "
                                "Attribute Center=\"Cell\")")
            if names is None:
                names, source = _file_markers(fdoc)
        tags = [{"grid": grid.get("Name") or label.split(" Attribute")[0], "attribute": aname,
                 "dim": int(dim), "entities": int(len(cells)),
                 "marked": int(np.count_nonzero(~_is_unmarked(values))),
                 "values": sorted(int(v) for v in np.unique(values[~_is_unmarked(values)]))}
                for label, grid, dim, cells, values, aname in lay.tag_grids]
    finally:
        doc.close()
        if fdoc is not None:
            fdoc.close()
    return {"layout": lay.layout, "mesh_grid": lay.mesh_grid.get("Name") or f"grid {lay.mesh_index}",
            "tag_grids": tags,
            "markers": None if names is None else {k: list(v) for k, v in names.items()},
            "markers_source": source, "fields": [f.__dict__ for f in xdmf_fields(path)]}


# --------------------------------------------------------------------------------------------
# fields
# --------------------------------------------------------------------------------------------


def xdmf_fields(path) -> list[XdmfField]:
    """The vector (3-component) attributes anywhere in an XDMF file, in document order (the
    fibre, sheet and normal fields a file carries; grids of a time series included)."""
    path = os.fspath(path)
    doc = _Doc(path)
    out = []
    try:
        for g in doc.domain.iter():
            if _local(g.tag) != "Grid":
                continue
            for a in g:
                if _local(a.tag) != "Attribute":
                    continue
                dims = _dims(_data_item(a), f"{path}: Attribute {a.get('Name')!r}")
                if a.get("AttributeType") == "Vector" or (len(dims) == 2 and dims[1] == 3):
                    name = a.get("Name") or "?"
                    out.append(XdmfField(name, a.get("Center", "Node"), dims, g.get("Name") or "", f"{path}:{name}"))
    finally:
        doc.close()
    return out


def _split_spec(spec: str) -> tuple[str, str | None]:
    """``FILE`` or ``FILE:NAME`` (the longest prefix that is an existing file)."""
    if os.path.isfile(spec):
        return spec, None
    i = spec.rfind(":")
    while i > 0:
        if os.path.isfile(spec[:i]):
            return spec[:i], spec[i + 1 :] or None
        i = spec.rfind(":", 0, i)
    raise MeshError(f"{spec}: no such field file (give FILE.xdmf:NAME, FILE.h5:/DATASET or FILE.vtu:NAME)")


def _dolfin_function(group, spec: str, mesh) -> tuple[np.ndarray, str]:
    """A vector function as legacy dolfin's ``HDF5File.write(Function)`` stores it (a group with
    ``cell_dofs``, ``x_cell_dofs``, ``cells`` and ``vector_0``): DG0 (3 dofs per cell, x y z) as
    cell values, CG1 (12 dofs per cell, component-major over the cell's vertices in ascending
    node order, as dolfin orders them) as node values — checked: every cell must give a node the
    same vector.  Other spaces (quadrature, higher degree) are refused."""
    vec_name = next((k for k in ("vector_0", "vector") if k in group), None)
    if vec_name is None:
        raise MeshError(f"{spec}: a dolfin function group needs a 'vector_0' dataset (it has {sorted(group)})")
    vec = np.asarray(group[vec_name][()], np.float64).ravel()
    dofs = np.asarray(group["cell_dofs"][()], np.int64).ravel()
    offsets = np.asarray(group["x_cell_dofs"][()], np.int64).ravel()
    cells = np.asarray(group["cells"][()], np.int64).ravel() if "cells" in group else np.arange(len(offsets))
    if len(offsets) == len(cells):
        offsets = np.append(offsets, len(dofs))
    per = np.unique(np.diff(offsets))
    if len(per) != 1 or len(offsets) != len(cells) + 1:
        raise MeshError(f"{spec}: the dolfin function's x_cell_dofs do not give one dof block per cell")
    local = dofs[offsets[0]:offsets[-1]].reshape(len(cells), int(per[0]))
    if per[0] == 3:  # DG0 vector
        out = np.full((len(cells), 3), np.nan)
        out[cells] = vec[local]
        return out, "Cell"
    if per[0] == 12 and mesh is not None and mesh.order == 1 and len(cells) == mesh.n_tets:
        verts = np.sort(mesh.tets[cells], axis=1)  # (E, 4) dolfin's local vertex order
        vals = vec[local].reshape(len(cells), 3, 4).transpose(0, 2, 1)  # (E, 4 vertices, 3)
        out = np.full((mesh.n_nodes, 3), np.nan)
        out[verts.ravel()] = vals.reshape(-1, 3)
        spread = np.abs(out[verts] - vals).max()
        if not spread <= 1e-10 * max(1.0, np.abs(vals).max()):
            raise MeshError(f"{spec}: reading it as a CG1 vector function gives a node different vectors from "
                            f"different cells (by {spread:.3g}); export the field per node or per cell instead")
        return out, "Node"
    raise MeshError(f"{spec}: a dolfin function with {per[0]} dofs per cell: heartfem reads vector DG0 (3 per cell) "
                    "and, on a linear mesh, CG1 (12 per cell); for quadrature or higher-degree spaces write "
                    "the values per heartfem quadrature point (heartfem.discretize.quadrature_points) to HDF5")


def read_field(spec: str, mesh=None) -> tuple[np.ndarray, str | None]:
    """``(values (n, 3), center)`` of a field named by ``spec``: ``FILE.xdmf[:NAME]`` (an XDMF
    attribute; the name may be left out when the file holds one vector attribute),
    ``FILE.h5:/DATASET`` (an array, or a legacy dolfin function group, :func:`_dolfin_function`,
    which needs ``mesh`` for CG1), or ``FILE.vtu:NAME`` / any meshio file (point or cell data).
    ``center`` is ``"Node"``, ``"Cell"`` or None where the file does not say (an HDF5 array)."""
    file, name = _split_spec(os.fspath(spec))
    ext = os.path.splitext(file)[1].lower()
    if ext in (".h5", ".hdf5", ".hdf"):
        import h5py

        if name is None:
            raise MeshError(f"{spec}: name the dataset, e.g. {file}:/fibre")
        with h5py.File(file, "r") as h5:
            if name in h5 and isinstance(h5[name], h5py.Group) and "cell_dofs" in h5[name]:
                return _dolfin_function(h5[name], spec, mesh)
            if name not in h5 or not isinstance(h5[name], h5py.Dataset):
                raise MeshError(f"{spec}: {file} has no dataset {name!r}")
            return np.asarray(h5[name][()], np.float64), None
    if ext == ".xdmf":
        fields = xdmf_fields(file)
        pick = [f for f in fields if name is None or f.name == name]
        if not pick:
            raise MeshError(f"{spec}: no vector attribute {name!r} in {file} (vector attributes: "
                            f"{', '.join(f.name for f in fields) or 'none'})")
        if name is None and len(pick) > 1:
            raise MeshError(f"{spec}: {file} holds several vector attributes ({', '.join(f.name for f in pick)}); "
                            f"name one, e.g. {file}:{pick[0].name}")
        doc = _Doc(file)
        try:
            for g in doc.domain.iter():
                for a in g:
                    if _local(a.tag) == "Attribute" and (a.get("Name") or "?") == pick[0].name:
                        if a.get("ItemType") == "FiniteElementFunction":
                            raise MeshError(f"{spec}: a dolfin checkpoint function (write_checkpoint) holds dofs, "
                                            f"not values; give its HDF5 group (FILE.h5:/GROUP) or write it with "
                                            "XDMFFile.write (values per node)")
                        item = _data_item(a)
                        arr = np.asarray(doc.data(item, f"Attribute {pick[0].name!r}"), np.float64)
                        return arr, a.get("Center", "Node")
        finally:
            doc.close()
    import meshio

    m = read_meshio_file(file, meshio)
    if name in m.point_data:
        return np.asarray(m.point_data[name], np.float64), "Node"
    if name in m.cell_data:
        blocks = [np.asarray(d) for b, d in zip(m.cells, m.cell_data[name]) if b.type in ("tetra", "tetra10")]
        return np.asarray(np.concatenate(blocks), np.float64), "Cell"
    raise MeshError(f"{spec}: no point or cell data {name!r} in {file} (point data: "
                    f"{', '.join(m.point_data) or 'none'}; cell data: {', '.join(m.cell_data) or 'none'})")


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


def _assign_markers(mesh: TetMesh, markers: Mapping | None, path: str) -> dict:
    """{name: (value, dim)} for the face sets (dim 2) and the node sets written as vertex tags (dim 0)."""
    extra_nodes = [k for k, v in mesh.node_sets.items()
                   if not (k in mesh.face_sets and np.array_equal(v, mesh.face_set_nodes(k)))]
    wanted = {**{k: 2 for k in mesh.face_sets}, **{k: 0 for k in extra_nodes}}
    given = {} if markers is None else _norm_markers(
        {k: (v if isinstance(v, (list, tuple)) else [v, wanted.get(k, 2)]) for k, v in markers.items()},
        f"{path}: markers")
    unknown = sorted(set(given) - set(wanted))
    if unknown:
        raise MeshError(f"{path}: markers name {unknown[0]!r}, which is not a set of the mesh "
                        f"(face sets: {sorted(mesh.face_sets) or 'none'}; node sets: {extra_nodes or 'none'})")
    out = {}
    for dim in (2, 0):
        used = {v for (v, d) in given.values() if d == dim}
        nxt = 1
        for name, d in wanted.items():
            if d != dim:
                continue
            if name in given:
                if given[name][0] == 0:
                    raise MeshError(f"{path}: markers.{name} = 0: value 0 means 'unmarked' in these files")
                out[name] = given[name]
                continue
            while nxt in used:
                nxt += 1
            out[name] = (nxt, dim)
            used.add(nxt)
    return out


def write_dolfin_xdmf(path, mesh: TetMesh, *, layout: str = "dolfinx", markers: Mapping | None = None) -> None:
    """Write ``mesh`` and its sets as a dolfinx (``layout="dolfinx"``) or legacy dolfin
    (``"dolfin"``) XDMF file with an ``.h5`` beside it (module docstring); :func:`read_dolfin_xdmf`
    gives the mesh and its sets back.

    ``markers``: ``{name: value}`` for some or all sets (the rest get the smallest free values
    from 1). A face set's value marks its faces, so two face sets may not share a face.

    Raises:
        MeshError: an unknown layout, a marker naming no set, value 0, face sets that overlap,
            or a failed write.
    """
    import h5py

    path = os.fspath(path)
    if layout not in ("dolfinx", "dolfin"):
        raise MeshError(f"{path}: layout must be 'dolfinx' or 'dolfin', got {layout!r}")
    names = _assign_markers(mesh, markers, path)
    nb = len(mesh.boundary_faces())
    value = np.zeros(nb, np.int64)
    for name in mesh.face_sets:
        idx = mesh.face_set_index(name)
        clash = idx[value[idx] != 0]
        if len(clash):
            other = next(k for k, (v, d) in names.items() if d == 2 and v == value[clash[0]])
            raise MeshError(f"{path}: face sets {other!r} and {name!r} share {len(clash)} face(s) (e.g. "
                            f"{mesh.boundary_faces()[clash[0]].tolist()}); a facet marker holds one value per facet")
        value[idx] = names[name][0]
    quad = mesh.order == 2
    faces = mesh.boundary_faces_quadratic() if quad else mesh.boundary_faces()
    h5name = os.path.splitext(os.path.basename(path))[0] + ".h5"
    h5path = os.path.join(os.path.dirname(os.path.abspath(path)), h5name)
    if layout == "dolfinx":
        topo_p, geom_p = "/Mesh/mesh/topology", "/Mesh/mesh/geometry"
        marked = np.flatnonzero(value)
        f_cells, f_vals = faces[marked], value[marked]
        f_topo, f_vals_p, int_type = "/MeshTags/facet_tags/topology", "/MeshTags/facet_tags/Values", "Int"
    else:
        topo_p, geom_p = "/Mesh/0/mesh/topology", "/Mesh/0/mesh/geometry"
        # a MeshFunction has a value for every facet, 0 on interior and unmarked ones
        from .mesh import TET_FACES

        allf = mesh.vertex_tets[:, TET_FACES].reshape(-1, 3)
        _, first, cnt = np.unique(np.sort(allf, axis=1), axis=0, return_index=True, return_counts=True)
        interior = np.sort(first[cnt == 2])
        f_cells = np.concatenate([faces, mesh._quadratic_faces(allf[interior])])
        f_vals = np.concatenate([value, np.zeros(len(interior), np.int64)])
        f_topo, f_vals_p, int_type = "/MeshFunction/0/topology", "/MeshFunction/0/values", "UInt"
    vert = [(k, mesh.node_sets[k], v) for k, (v, d) in names.items() if d == 0]
    tet_type = "Tetrahedron_10" if quad else "Tetrahedron"
    tri_type = "Triangle_6" if quad else "Triangle"
    try:
        with h5py.File(h5path, "w") as h5:
            h5.create_dataset(topo_p, data=mesh.tets.astype(np.int64))
            h5.create_dataset(geom_p, data=mesh.points.astype(np.float64))
            h5.create_dataset(f_topo, data=f_cells.astype(np.int64))
            h5.create_dataset(f_vals_p, data=f_vals.astype(np.int32 if layout == "dolfinx" else np.uint64)[:, None])
            if vert:
                vn = np.concatenate([np.asarray(n, np.int64) for _, n, _ in vert])
                vv = np.concatenate([np.full(len(n), v, np.int32) for _, n, v in vert])
                h5.create_dataset("/MeshTags/vertex_tags/topology", data=vn[:, None])
                h5.create_dataset("/MeshTags/vertex_tags/Values", data=vv[:, None])
    except OSError as exc:
        raise MeshError(f"{h5path}: cannot write: {exc}") from None

    xi = "xi:include"
    root = ET.Element("Xdmf", {"Version": "3.0", "xmlns:xi": "https://www.w3.org/2001/XInclude" if layout == "dolfinx"
                               else "http://www.w3.org/2001/XInclude"})
    domain = ET.SubElement(root, "Domain")

    def item(parent, dims, dset, number=None, precision=8):
        a = {"Dimensions": " ".join(map(str, dims))}
        if number:
            a["NumberType"] = number
        a["Format"] = "HDF"
        a["Precision"] = str(precision)  # the bytes of the HDF5 dataset's type
        e = ET.SubElement(parent, "DataItem", a)
        e.text = f"{h5name}:{dset}"

    def topology(parent, kind, cells, dset):
        k = cells.shape[1]
        t = ET.SubElement(parent, "Topology", {"TopologyType": kind, "NumberOfElements": str(len(cells)),
                                               "NodesPerElement": str(k)})
        item(t, (len(cells), k), dset, int_type)

    g = ET.SubElement(domain, "Grid", {"Name": "mesh", "GridType": "Uniform"})
    topology(g, tet_type, mesh.tets, topo_p)
    geo = ET.SubElement(g, "Geometry", {"GeometryType": "XYZ"})
    item(geo, mesh.points.shape, geom_p)
    tag_name = "facet_tags" if layout == "dolfinx" else "f"
    t = ET.SubElement(domain, "Grid", {"Name": tag_name if layout == "dolfinx" else "mesh", "GridType": "Uniform"})
    if layout == "dolfinx":
        ET.SubElement(t, xi, {"xpointer": "xpointer(/Xdmf/Domain/Grid[@Name='mesh']/Geometry)"})
        topology(t, tri_type, f_cells, f_topo)
    else:
        topology(t, tri_type, f_cells, f_topo)
        ref = ET.SubElement(t, "Geometry", {"Reference": "XML"})
        ref.text = "/Xdmf/Domain/Grid/Geometry"
    a = ET.SubElement(t, "Attribute", {"Name": tag_name, "AttributeType": "Scalar", "Center": "Cell"})
    item(a, (len(f_vals), 1), f_vals_p, int_type, 4 if layout == "dolfinx" else 8)
    if vert:
        v = ET.SubElement(domain, "Grid", {"Name": "vertex_tags", "GridType": "Uniform"})
        ET.SubElement(v, xi, {"xpointer": "xpointer(/Xdmf/Domain/Grid[@Name='mesh']/Geometry)"})
        topology(v, "Polyvertex", vn[:, None], "/MeshTags/vertex_tags/topology")
        av = ET.SubElement(v, "Attribute", {"Name": "vertex_tags", "AttributeType": "Scalar", "Center": "Cell"})
        item(av, (len(vv), 1), "/MeshTags/vertex_tags/Values", "Int", 4)
    info = ET.SubElement(domain, "Information", {"Name": "markers"})
    info.text = json.dumps({k: [v, d] for k, (v, d) in names.items()})
    ET.indent(root, "  ")
    text = ('<?xml version="1.0"?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode") + "\n")
    try:
        with open(path, "w") as f:
            f.write(text)
    except OSError as exc:
        raise MeshError(f"{path}: cannot write: {exc.strerror or exc}") from None
