"""Tests of heartfem.app.config: TOML → validated RunConfig → Scene; errors name file and key path."""

from __future__ import annotations

import json
import math
import textwrap

import jax
import numpy as np
import pytest

import heartfem as hf
from heartfem import stability
from heartfem.app.defaults import TABLE1_HEART, configs_dir, default_config
from heartfem.app.config import ConfigError, RunConfig, config_hash, load_config

BASE = """
name = "tiny"
[mesh]
shape = "column"
[material]
lam = 250.0
mu = 100.0
psi = 0.1
[time]
dt = 0.001
t_end = 0.012
save_every = 5
"""

EFFECTS = """
[[effects]]
kind = "fixed"
nodes = "bottom"
[[effects]]
kind = "load"
nodes = "top"
force = [0.0, 0.0, -5.0]
times = [0.0, 0.5, 0.501]
values = [0.0, 1.0, 0.0]
[[effects]]
kind = "tool"
radius = 0.5
stiffness = 1e4
times = [0.0, 1.0]
centers = [[0.5, 0.5, 4.6], [0.5, 0.5, 3.9]]
"""


@pytest.fixture
def x64():
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)


def write(tmp_path, text, name="x.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def error_of(tmp_path, text) -> str:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    return str(exc.value).replace(str(path), "x.toml")


# ------------------------------------------------------------------ errors name the key


def test_misspelt_key_names_the_key_and_suggests(tmp_path):
    msg = error_of(tmp_path, BASE + EFFECTS.replace("radius = 0.5", "raduis = 0.5"))
    assert "x.toml: effects[2].raduis: unknown key 'raduis'; did you mean 'radius'?" in msg
    # the then-missing radius is reported too, at its own path
    assert "x.toml: effects[2].radius: Field required" in msg


@pytest.mark.parametrize("section,old,new,path", [
    ("time", "save_every = 5", "save_evry = 5", "time.save_evry"),
    ("material", "psi = 0.1", "pzi = 0.1", "material.pzi"),
    ("top", 'name = "tiny"', 'name = "tiny"\nnmae = "x"', "nmae"),
])
def test_misspelt_key_in_each_section(tmp_path, section, old, new, path):
    msg = error_of(tmp_path, BASE.replace(old, new))
    assert f"x.toml: {path}: unknown key" in msg


def test_bad_value_names_dotted_path(tmp_path):
    msg = error_of(tmp_path, BASE + EFFECTS.replace("radius = 0.5", "radius = -0.5"))
    assert msg == "x.toml: effects[2].radius: Input should be greater than 0 (got -0.5)"
    msg = error_of(tmp_path, BASE.replace("dt = 0.001", "dt = 0.0"))
    assert msg.startswith("x.toml: time.dt: Input should be greater than 0")
    msg = error_of(tmp_path, BASE.replace("lam = 250.0", "lam = nan"))
    assert msg.startswith("x.toml: material.lam: Input should be a finite number")
    msg = error_of(tmp_path, BASE + EFFECTS.replace("[0.5, 0.5, 3.9]", "[0.5, 3.9]"))
    assert msg.startswith("x.toml: effects[2].centers[1]: expected three numbers")


def test_times_values_length_mismatch_refused(tmp_path):
    msg = error_of(tmp_path, BASE + EFFECTS.replace("values = [0.0, 1.0, 0.0]", "values = [0.0, 1.0]"))
    assert msg == "x.toml: effects[1].values: 2 values for 3 times; give one per time"
    msg = error_of(tmp_path, BASE + EFFECTS.replace("times = [0.0, 1.0]", "times = [0.0, 1.0, 2.0]"))
    assert msg == "x.toml: effects[2].centers: 2 centers for 3 times; give one per time"
    msg = error_of(tmp_path, BASE + EFFECTS.replace("times = [0.0, 0.5, 0.501]", "times = [0.0, 0.5, 0.4]"))
    assert msg.startswith("x.toml: effects[1].times: times must be non-decreasing")


def test_effect_kind_and_mesh_source_errors(tmp_path):
    msg = error_of(tmp_path, BASE + EFFECTS.replace('kind = "load"', 'kind = "lod"'))
    assert msg.startswith("x.toml: effects[1].kind: unknown effect kind 'lod'; choose one of fixed, fixed_region")
    msg = error_of(tmp_path, BASE.replace('shape = "column"', 'shape = "cube"'))
    assert msg.startswith("x.toml: mesh.shape: Input should be 'column', 'ellipsoid_shell' or 'lv_ellipsoid'")
    msg = error_of(tmp_path, BASE.replace('shape = "column"', 'shape = "column"\npath = "a.msh"'))
    assert msg.startswith("x.toml: mesh: give exactly one of mesh.shape")
    msg = error_of(tmp_path, BASE.replace('shape = "column"', 'options = { n = 1 }'))
    assert msg.startswith("x.toml: mesh: give exactly one of mesh.shape")
    msg = error_of(tmp_path, BASE.replace('shape = "column"', 'shape = "column"\noptions = { nn = 2 }'))
    assert msg.startswith("x.toml: mesh.options: unknown option 'nn' for shape 'column'; did you mean 'n'?")
    msg = error_of(tmp_path, BASE + EFFECTS.replace('nodes = "bottom"', 'nodes = "bottom"\ncomponents = ["w"]'))
    assert msg == 'x.toml: effects[0].components: components must be "x", "y", "z" (or 0, 1, 2), got \'w\''
    msg = error_of(tmp_path, BASE.replace('name = "tiny"', 'name = "a/b"'))
    assert msg.startswith("x.toml: name: 'a/b' cannot name an output folder")


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    path = write(tmp_path, "name = \n")
    with pytest.raises(ConfigError, match=r"x\.toml: invalid TOML"):
        load_config(path)


# ------------------------------------------------------------------ resolution and hashing


def test_steps_round_up_to_save_every(tmp_path):
    cfg = load_config(write(tmp_path, BASE))  # round(0.012 / 0.001) = 12 → 15
    assert (cfg.time.n_steps, cfg.time.n_saves) == (15, 3)
    assert cfg.time.t_end_effective == pytest.approx(0.015)
    assert error_of(tmp_path, BASE.replace("t_end = 0.012", "t_end = 0.0004")).startswith(
        "x.toml: time.t_end: t_end = 0.0004 is shorter than half a step")


def test_resolved_defaults_hash_and_round_trip(tmp_path):
    cfg = load_config(write(tmp_path, BASE + EFFECTS))
    r = cfg.resolved()
    json.dumps(r, allow_nan=False)  # JSON-serialisable
    assert r["mesh"]["options"] == {"n": 1, "size": [1.0, 1.0, 4.0], "order": 1}  # shape defaults filled in
    assert r["material"] == {"lam": 250.0, "mu": 100.0, "phi": 0.0, "psi": 0.1, "density": 1.0, "damping": True,
                             "law": "svk", "clamp": 0.2, "formulation": "standard"}
    assert r["time"]["integrator"] == "symplectic" and r["time"]["dtype"] == "float64"
    assert r["effects"][2]["nodes"] == "surface" and r["output"] == {"xdmf": True, "hdf5": True}
    h = config_hash(r)
    assert len(h) == 12 and int(h, 16) >= 0 and h == cfg.hash()
    again = RunConfig.from_dict(r)  # the resolved config is itself a valid config
    assert again.resolved() == r and config_hash(again.resolved()) == h
    # key order does not matter, values do
    assert config_hash(dict(reversed(list(r.items())))) == h
    other = load_config(write(tmp_path, (BASE + EFFECTS).replace("psi = 0.1", "psi = 0.2"), "y.toml"))
    assert other.hash() != h


def test_build_scene_maps_effects(tmp_path, x64):
    cfg = load_config(write(tmp_path, BASE + EFFECTS + """
        [[effects]]
        kind = "gravity"
        g = [0.0, 0.0, -9.81]
        [[effects]]
        kind = "pressure"
        faces = "top"
        times = [0.0, 1.0]
        values = [0.0, 2.0]
        [[effects]]
        kind = "fixed_region"
        lo = [-1.0, -1.0, -1.0]
        hi = [2.0, 2.0, 1.5]
        components = ["z", "x"]
        """))
    scene = cfg.build_scene()
    assert isinstance(scene, hf.Scene) and scene.mesh.n_tets == 24
    assert (scene.density, scene.damping, scene.dtype) == (1.0, True, "float64")
    fixed, load, tool, grav, pres, region = scene.effects
    assert fixed == hf.FixedNodes("bottom", (0, 1, 2))
    assert load == hf.NodalLoad("top", (0.0, 0.0, -5.0), (0.0, 0.5, 0.501), (0.0, 1.0, 0.0))
    assert tool == hf.SphereTool(0.5, 1e4, (0.0, 1.0), ((0.5, 0.5, 4.6), (0.5, 0.5, 3.9)), "surface")
    assert grav == hf.Gravity((0.0, 0.0, -9.81))
    assert pres == hf.Pressure("top", (0.0, 1.0), (0.0, 2.0))
    # the box z ≤ 1.5 holds the two lowest layers of 4 nodes
    assert region == hf.FixedNodes(tuple(int(i) for i in np.flatnonzero(scene.mesh.points[:, 2] <= 1.5)), (0, 2))
    assert len(region.nodes) == 8 and cfg.resolved()["effects"][5]["components"] == ["x", "z"]
    assert cfg.params() == hf.Params(250.0, 100.0, 0.0, 0.1)
    model = scene.compile(cfg.time.integrator)
    assert model.integrator.name == "symplectic"


def test_surface_nodes_of_a_quadratic_mesh_include_the_mid_edge_nodes():
    """A config's ``nodes = "surface"`` is heartfem.effects' rule (resolve_nodes): on a 10-node mesh
    every node of the boundary faces, the mid-edge nodes with the corners (as the effects select)."""
    cfg = RunConfig.from_dict({"name": "p2", "mesh": {"shape": "column", "options": {"order": 2}},
                               "material": {"lam": 250.0, "mu": 100.0}, "time": {"dt": 0.001, "t_end": 0.002},
                               "effects": [{"kind": "fixed_region", "lo": [-1, -1, -1], "hi": [2, 2, 9],
                                            "nodes": "surface"}]}, source="p2")
    mesh = cfg.build_mesh()
    surface = np.unique(mesh.boundary_faces_quadratic())
    assert mesh.order == 2 and len(surface) > len(np.unique(mesh.boundary_faces()))
    assert np.array_equal(cfg.effects[0].select(mesh), surface)
    assert cfg.build_effects(mesh)[0].nodes == tuple(int(i) for i in surface)


def test_missing_set_and_empty_box_name_the_key(tmp_path, x64):
    cfg = load_config(write(tmp_path, BASE + EFFECTS.replace('nodes = "top"', 'nodes = "topp"')))
    with pytest.raises(ConfigError) as exc:
        cfg.build_scene()
    msg = str(exc.value)
    assert msg.startswith(f"{tmp_path / 'x.toml'}: effects[1].nodes: no node set 'topp'")
    assert "available node sets" in msg
    cfg = load_config(write(tmp_path, BASE + """
        [[effects]]
        kind = "pressure"
        faces = "lid"
        [[effects]]
        kind = "fixed_region"
        lo = [5.0, 5.0, 5.0]
        hi = [6.0, 6.0, 6.0]
        """))
    with pytest.raises(ConfigError, match=r"effects\[0\]\.faces: no face set 'lid'"):
        cfg.build_scene()
    cfg = RunConfig.from_dict({**cfg.resolved(), "effects": cfg.resolved()["effects"][1:]}, source="d")
    with pytest.raises(ConfigError, match=r"^d: effects\[0\]: the box lo = \[5.0, 5.0, 5.0\].* holds no node"):
        cfg.build_scene()
    cfg = RunConfig.from_dict({**cfg.resolved(), "effects": [{"kind": "fixed", "nodes": [0, 99]}]}, source="d")
    with pytest.raises(ConfigError, match=r"^d: effects\[0\]\.nodes: node indices must lie in \[0, \d+\), got 0\.\.99$"):
        cfg.build_scene()


def test_float64_without_x64_is_refused(tmp_path):
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        cfg = load_config(write(tmp_path, BASE))
        with pytest.raises(ConfigError, match=r"time\.dtype: float64 needs jax_enable_x64"):
            cfg.build_scene()
        cfg32 = load_config(write(tmp_path, BASE.replace("save_every = 5", 'save_every = 5\ndtype = "float32"'), "f32.toml"))
        assert cfg32.build_scene().dtype == "float32"
    finally:
        jax.config.update("jax_enable_x64", before)


def test_mesh_path_relative_to_config(tmp_path, x64):
    hf.write_mesh(tmp_path / "col.msh", hf.shapes.column())
    sub = tmp_path / "sub"
    sub.mkdir()
    text = BASE.replace('shape = "column"', 'path = "../col.msh"')
    cfg = load_config(write(sub, text))
    assert cfg.build_mesh().n_tets == 24
    cfg = load_config(write(sub, text.replace("../col.msh", "nope.msh")))
    with pytest.raises(ConfigError, match=r"mesh\.path: nope\.msh: no such mesh file"):
        cfg.build_mesh()


# ------------------------------------------------------------------ shipped configs


def test_builtin_default_equals_shipped_file(monkeypatch):
    import heartfem.app.defaults as defaults

    d = configs_dir()
    assert d is not None
    shipped = load_config(d / "table1_heart.toml").resolved()
    assert RunConfig.from_dict(TABLE1_HEART).resolved() == shipped
    assert default_config().resolved() == shipped and default_config().source == str(d / "table1_heart.toml")
    monkeypatch.setattr(defaults, "configs_dir", lambda: None)  # e.g. installed from a wheel
    fallback = default_config()
    assert fallback.source == "<built-in table1_heart.toml>" and fallback.resolved() == shipped


TABLE1 = {  # MODEL.md §5: λ, μ, φ, ψ, Δt; our tet counts
    "table1_column": ((250.0, 100.0, 0.0, 0.1), 0.001, 24),
    "table1_ellipsoids": ((5.0, 2.0, 9e-5, 9e-5), 9e-3, 72),
    "table1_heart": ((0.04, 1.6e-3, 1e-4, 1e-4), 7.5e-3, 1326),
}


@pytest.mark.parametrize("name", sorted(TABLE1))
def test_table1_configs(name, x64):
    theta, dt, n_tets = TABLE1[name]
    cfg = load_config(configs_dir() / f"{name}.toml")
    assert cfg.name == name
    assert tuple(cfg.params()) == theta and cfg.time.dt == dt and cfg.material.density == 1.0
    assert cfg.time.n_steps * cfg.time.dt == pytest.approx(cfg.time.t_end)  # no rounding needed
    scene = cfg.build_scene()
    assert scene.mesh.n_tets == n_tets
    model = scene.compile(cfg.time.integrator)
    stability.check_dt(model, cfg.time.dt, cfg.params())  # the paper's Δt is inside the scheme's limit
    assert math.isfinite(stability.courant_dt(model, cfg.params()))


# ------------------------------------------------------------------ moved modules (issue 16)


@pytest.mark.parametrize("old, new, names", [
    ("heartfem.config", "heartfem.app.config", ("RunConfig", "ConfigError", "load_config", "config_hash")),
    ("heartfem.runner", "heartfem.app.runner", ("run_experiment", "ExperimentConfig", "SceneSpec", "Strict")),
    ("heartfem.cli", "heartfem.app.cli", ("main", "simulate_chunked", "chunk_plan")),
    ("heartfem._defaults", "heartfem.app.defaults", ("TABLE1_HEART", "default_config", "configs_dir")),
])
def test_old_module_paths_still_import(monkeypatch, old, new, names):
    """The pre-issue-16 paths import (with a DeprecationWarning) and give the same objects."""
    import importlib
    import sys

    target = importlib.import_module(new)
    monkeypatch.delitem(sys.modules, old, raising=False)  # a test before may have imported it
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        module = importlib.import_module(old)
    assert module is target
    for name in names:
        assert getattr(module, name) is getattr(target, name)
    from heartfem.app import schema

    assert target.__dict__.get("Strict", schema.Strict) is schema.Strict  # one strict base


def test_formulation_and_mass_matrix_keys(tmp_path, x64):
    """[material] formulation and [time] mass_matrix reach the Scene and BDF2; bad combinations are
    refused naming the key."""
    base = BASE.replace("psi = 0.1", "psi = 0.1\nformulation = \"anp\"").replace(
        "save_every = 5", "save_every = 5\nintegrator = \"bdf2\"\nmass_matrix = \"consistent\"")
    cfg = load_config(write(tmp_path, base + EFFECTS))
    model = cfg.build_scene().compile(cfg.time.build_integrator())
    assert model.scene.formulation == "anp" and model.disc.nodal is not None
    assert model.integrator.spec.mass_matrix == "consistent"
    msg = error_of(tmp_path, BASE.replace("psi = 0.1", "psi = 0.1\nformulation = \"anp\"\nlaw = \"clamped_svk\""))
    assert "material" in msg and "no volumetric split" in msg
    msg = error_of(tmp_path, BASE.replace("save_every = 5", "save_every = 5\nmass_matrix = \"consistent\""))
    assert "time" in msg and "needs an implicit scheme" in msg
    assert "formulation" in error_of(tmp_path, BASE.replace("psi = 0.1", "psi = 0.1\nformulation = \"fbar\""))


def test_mesh_markers_key_names_a_fenics_meshs_facets(tmp_path, x64):
    """[mesh] markers maps a FEniCS XDMF's facet values to face sets (no markers.json needed);
    markers without a path is refused naming the key."""
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_xdmf import write_dolfinx

    col = hf.shapes.column(1)
    names = sorted(col.face_sets)
    facets = np.concatenate([col.face_set(k) for k in names])
    values = np.concatenate([np.full(len(col.face_set(k)), i + 1) for i, k in enumerate(names)])
    write_dolfinx(tmp_path / "col.xdmf", col, facets, values)
    marks = ", ".join(f"{k} = {i + 1}" for i, k in enumerate(names))
    cfg = load_config(write(tmp_path, BASE.replace('shape = "column"', f'path = "col.xdmf"\nmarkers = {{ {marks} }}')))
    mesh = cfg.build_mesh()
    assert mesh.n_tets == col.n_tets and sorted(mesh.face_sets) == names
    for k in names:
        assert len(mesh.face_set(k)) == len(col.face_set(k))
    msg = error_of(tmp_path, BASE.replace('shape = "column"', 'shape = "column"\nmarkers = { ENDO = 1 }'))
    assert "mesh" in msg and "give mesh.path" in msg
