"""Tests of the ``heartfem`` command line (heartfem.app.cli) and trajectory files (heartfem.io)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import heartfem as hf
from heartfem.app.cli import chunk_plan, main, simulate_chunked
from heartfem.app.config import config_hash, load_config
from heartfem.io import read_hdf5, write_hdf5, write_xdmf

TINY = """
name = "tiny_column"
[mesh]
shape = "column"
[material]
lam = 250.0
mu = 100.0
psi = 0.1
[time]
dt = 0.002
t_end = 0.08
save_every = 4
[[effects]]
kind = "fixed"
nodes = "bottom"
[[effects]]
kind = "load"
nodes = "top"
force = [0.0, 0.0, -50.0]
times = [0.0, 0.02, 0.021]
values = [0.0, 1.0, 0.0]
[[effects]]
kind = "tool"
radius = 0.5
stiffness = 1e3
times = [0.0, 0.08]
centers = [[0.5, 0.5, 4.45], [0.5, 0.5, 4.3]]
"""


@pytest.fixture
def x64():
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(textwrap.dedent(TINY))
    return path


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def single_call(cfg):
    """The trajectory of one heartfem.simulate call for ``cfg`` (x64 must be on)."""
    model = cfg.build_scene().compile(cfg.time.integrator)
    return hf.simulate(model, model.initial_state(), cfg.params(), cfg.time.dt, cfg.time.n_steps,
                       cfg.time.save_every)


# ------------------------------------------------------------------ heartfem run


def test_run_writes_files(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "run", tiny, "--out", out)
    assert rc == 0, err
    names = {p.name for p in out.iterdir()}
    assert names == {"trajectory.h5", "trajectory.xdmf", "trajectory.xdmf.h5", "config.resolved.json", "summary.json"}
    cfg = load_config(tiny)
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert resolved == cfg.resolved()
    s = json.loads((out / "summary.json").read_text())
    assert s["config_hash"] == config_hash(resolved) == cfg.hash()
    assert (s["name"], s["n_nodes"], s["n_tets"], s["n_steps"], s["dt"]) == ("tiny_column", 20, 24, 40, 0.002)
    assert s["courant_dt"] == pytest.approx(math.sqrt(1 / 450), rel=1e-12)
    assert s["first_bad"] == -1 and s["steps_run"] == 40 and s["steps_per_second"] > 0
    rec = read_hdf5(out / "trajectory.h5")
    u = np.linalg.norm(rec.traj.x - rec.mesh.points, axis=2)
    assert s["max_displacement"] == pytest.approx(u.max()) and u.max() > 1e-3  # the load moved it
    mass = hf.lumped_masses(rec.mesh.points, rec.mesh.tets, 1.0)
    assert s["final_kinetic_energy"] == pytest.approx(0.5 * np.sum(mass[:, None] * rec.traj.v[-1] ** 2))
    assert rec.attrs["config"] == resolved and rec.attrs["config_hash"] == s["config_hash"]
    assert "tiny_column: 20 nodes, 24 tets" in stdout and "max |u|" in stdout


def test_same_config_twice_is_bitwise_identical_and_equals_one_call(tiny, tmp_path, capsys, x64):
    rc1, *_ = run(capsys, "run", tiny, "--out", tmp_path / "a", "-q")
    rc2, *_ = run(capsys, "run", tiny, "--out", tmp_path / "b", "-q", "--chunk", "3")  # 3+3+3+1 saves
    assert rc1 == rc2 == 0
    a, b = read_hdf5(tmp_path / "a" / "trajectory.h5").traj, read_hdf5(tmp_path / "b" / "trajectory.h5").traj
    ref = single_call(load_config(tiny))
    for name in ("t", "x", "v"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
        assert np.array_equal(getattr(a, name), np.asarray(getattr(ref, name)))
    assert a.x.dtype == np.float64 and a.x.shape == (11, 20, 3)


def test_simulate_chunked_matches_one_call(tiny, x64):
    cfg = load_config(tiny)
    model = cfg.build_scene().compile(cfg.time.integrator)
    ref = single_call(cfg)
    for chunk in (1, 4, None):
        traj, info = simulate_chunked(model, model.initial_state(), cfg.params(), cfg.time.dt,
                                      cfg.time.n_steps, cfg.time.save_every, chunk_saves=chunk)
        assert info["steps_run"] == 40 and int(traj.first_bad) == -1
        assert all(np.array_equal(np.asarray(r), c) for r, c in zip(ref[:3], traj[:3]))
    assert chunk_plan(10, 3) == [3, 3, 3, 1]
    assert chunk_plan(200) == [10] * 20 and chunk_plan(7) == [1] * 7 and sum(chunk_plan(101)) == 101


def test_default_out_dir_is_named_by_hash(tiny, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, *_ = run(capsys, "run", tiny, "-q")
    assert rc == 0
    assert (tmp_path / "results" / f"tiny_column-{load_config(tiny).hash()}" / "summary.json").is_file()


def test_errors_exit_2_with_key_and_no_traceback(tiny, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(tiny.read_text().replace('nodes = "top"', 'nodes = "topp"'))
    rc, out, err = run(capsys, "run", bad, "--out", tmp_path / "o")
    assert rc == 2 and "Traceback" not in err
    assert err.startswith(f"heartfem: error: {bad}: effects[1].nodes: no node set 'topp'; available node sets:")
    bad.write_text(tiny.read_text().replace("radius = 0.5", "radius = -0.5"))
    rc, out, err = run(capsys, "run", bad)
    assert rc == 2 and err == f"heartfem: error: {bad}: effects[2].radius: Input should be greater than 0 (got -0.5)\n"
    rc, out, err = run(capsys, "run", tmp_path / "missing.toml")
    assert rc == 2 and "no such config file" in err
    bad.write_text(tiny.read_text().replace("dt = 0.002", "dt = 0.05").replace("t_end = 0.08", "t_end = 0.2"))
    rc, out, err = run(capsys, "run", bad, "--out", tmp_path / "o")
    assert rc == 2 and err.startswith("heartfem: error: Δt = 0.05 exceeds the symplectic limit")


def test_blow_up_exits_1_naming_the_time_step_element_and_reason(tiny, tmp_path, capsys):
    bad = tmp_path / "blowup.toml"
    text = tiny.read_text().replace("dt = 0.002", "dt = 0.2").replace("t_end = 0.08", "t_end = 40.0")
    text = text.replace("times = [0.0, 0.02, 0.021]\nvalues = [0.0, 1.0, 0.0]\n", "")  # a constant load
    bad.write_text(text.replace("save_every = 4", "save_every = 4\ncheck_dt = false"))
    rc, out, err = run(capsys, "run", bad, "--out", tmp_path / "o", "-q", "--chunk", "5")
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert rc == 1 and s["first_bad"] > 0 and s["steps_run"] < 200  # stopped at the bad chunk
    assert f"by t = {s['first_bad_time']:g} (step ≈ " in err and f"saved frame {s['first_bad']})" in err
    assert "an element inverted (det F <= 0): element " in err or "the state is not finite" in err


# ------------------------------------------------------------------ heartfem info


def test_info_column_json(capsys):
    rc, out, err = run(capsys, "info", "column", "--lam", "250", "--mu", "100", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["n_tets"] == 24 and d["n_nodes"] == 20
    assert d["volume"] == pytest.approx(4.0, rel=1e-12)
    assert d["courant_dt"] == pytest.approx(1.0 * math.sqrt(1 / 450), rel=1e-12)
    assert d["courant_limits"]["semi_implicit"] == pytest.approx(2 * d["courant_dt"])
    assert d["node_sets"]["bottom"] == 4 and d["node_sets"]["surface"] == 20 and d["face_sets"]["surface"] == 36
    assert d["min_edge_length"] == pytest.approx(1.0)


def test_info_shape_options_file_and_errors(tmp_path, capsys):
    rc, out, _ = run(capsys, "info", "lv_ellipsoid:n_circ=13,n_long=9")
    assert rc == 0 and "354 nodes, 1326 tets" in out and "node sets: APEX (3)" in out
    assert "Courant" not in out
    rc, out, _ = run(capsys, "info", "column:n=2,size=(1,1,2)", "--json")
    assert rc == 0 and json.loads(out)["n_tets"] == 24 * 8 // 2
    hf.write_mesh(tmp_path / "m.vtu", hf.shapes.ellipsoid_shell())
    rc, out, _ = run(capsys, "info", tmp_path / "m.vtu", "--json")
    d = json.loads(out)
    assert rc == 0 and d["source"] == "file" and d["n_tets"] == 72 and set(d["face_sets"]) == {"INNER", "OUTER"}
    rc, _, err = run(capsys, "info", "column:nn=2")
    assert rc == 2 and "unknown option 'nn' for shape 'column'; did you mean 'n'?" in err
    rc, _, err = run(capsys, "info", "column:n=0")
    assert rc == 2 and "n must be an integer >= 1" in err
    rc, _, err = run(capsys, "info", tmp_path / "none.msh")
    assert rc == 2 and "no such mesh file, nor a built-in shape" in err
    rc, _, err = run(capsys, "info", "column", "--lam", "1")
    assert rc == 2 and "give both --lam and --mu" in err


def test_console_script_subprocess():
    exe = Path(sys.executable).with_name("heartfem")
    assert exe.is_file(), "the console script is installed with the package (pip install -e .)"
    res = subprocess.run([str(exe), "info", "ellipsoid_shell", "--lam", "5", "--mu", "2", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["n_tets"] == 72 and d["courant_dt"] == pytest.approx(d["min_edge_length"] / 3.0)


# ------------------------------------------------------------------ trajectory files


def fake_trajectory(mesh, n_frames=5, dtype=np.float64):
    """A deterministic (S, N, 3) motion: a growing twist about z, with its velocity."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, n_frames)
    X = mesh.points
    x = X[None] + t[:, None, None] * 0.01 * rng.standard_normal(X.shape)[None]
    v = np.gradient(x, t, axis=0)
    return hf.Trajectory(t.astype(dtype), x.astype(dtype), v.astype(dtype), np.int64(-1))


def test_xdmf_reads_back_with_meshio(tmp_path, monkeypatch):
    import meshio

    mesh = hf.shapes.column()
    traj = fake_trajectory(mesh)
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the HDF5 data must land beside the .xdmf, not in the cwd
    pressure = np.arange(5 * 20, dtype=np.float64).reshape(5, 20)
    write_xdmf(tmp_path / "traj.xdmf", mesh, traj, point_data_extra={"p": pressure, "mask": np.ones(20)})
    assert list(elsewhere.iterdir()) == [] and (tmp_path / "traj.xdmf.h5").is_file()
    with meshio.xdmf.TimeSeriesReader(tmp_path / "traj.xdmf") as reader:
        points, cells = reader.read_points_cells()
        assert reader.num_steps == 5
        np.testing.assert_array_equal(points, mesh.points)
        assert cells[0].type == "tetra"
        np.testing.assert_array_equal(cells[0].data, mesh.tets)
        for k in range(5):
            t, pd, _ = reader.read_data(k)
            assert float(t) == traj.t[k]
            np.testing.assert_array_equal(pd["u"], traj.x[k] - mesh.points)
            np.testing.assert_array_equal(pd["v"], traj.v[k])
            np.testing.assert_array_equal(pd["p"], pressure[k])
    with pytest.raises(ValueError, match="trajectory has 3 nodes"):
        write_xdmf(tmp_path / "bad.xdmf", mesh, hf.Trajectory(traj.t, traj.x[:, :3], traj.v[:, :3], -1))


def test_hdf5_round_trip(tmp_path):
    mesh = hf.shapes.lv_ellipsoid(n_circ=4, n_long=2, n_trans=1)
    mesh = mesh.with_sets(node_sets={"a/b node": [0, 1, 2]}) if hasattr(mesh, "with_sets") else mesh
    traj = fake_trajectory(mesh, 4, np.float32)
    attrs = {"config": {"name": "x", "list": [1, 2.5]}, "config_hash": "abc", "seed": 3, "ok": True}
    write_hdf5(tmp_path / "r.h5", mesh, traj, attrs=attrs)
    rec = read_hdf5(tmp_path / "r.h5")
    np.testing.assert_array_equal(rec.mesh.points, mesh.points)
    np.testing.assert_array_equal(rec.mesh.tets, mesh.tets)
    assert set(rec.mesh.node_sets) == set(mesh.node_sets) and set(rec.mesh.face_sets) == set(mesh.face_sets)
    for name in mesh.node_sets:
        np.testing.assert_array_equal(rec.mesh.node_sets[name], mesh.node_sets[name])
    for name in mesh.face_sets:
        np.testing.assert_array_equal(rec.mesh.face_sets[name], mesh.face_sets[name])
    for a, b in zip(rec.traj[:3], traj[:3]):
        assert a.dtype == np.float32 and np.array_equal(a, b)
    assert int(rec.traj.first_bad) == -1
    assert rec.attrs["config"] == attrs["config"] and rec.attrs["config_hash"] == "abc"
    assert rec.attrs["seed"] == 3 and bool(rec.attrs["ok"]) is True and rec.attrs["heartfem_version"] == hf.__version__
    with pytest.raises(ValueError, match="not a heartfem trajectory"):
        (tmp_path / "o.h5").write_bytes(b"")
        import h5py

        with h5py.File(tmp_path / "o.h5", "w") as f:
            f["x"] = 1
        read_hdf5(tmp_path / "o.h5")


def test_compilation_cache_keeps_executables_and_can_be_turned_off(tmp_path):
    """The console scripts' persistent compilation cache: a jitted function run in a fresh process
    leaves an entry in $HEARTFEM_CACHE/xla, a second process finds it (a cache hit, counted by JAX's
    own monitoring events), and HEARTFEM_COMPILE_CACHE=0 writes nothing. (Own processes: the cache
    is global JAX state.)"""
    code = textwrap.dedent("""
        import jax, jax.numpy as jnp
        from jax._src import monitoring
        from heartfem.app.defaults import use_compilation_cache
        hits = []
        monitoring.register_event_listener(lambda name, **kw: hits.append(name) if "cache_hits" in name else None)
        print(use_compilation_cache(min_compile_time_s=0.0))
        print(float(jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)(jnp.ones((4, 4))).sum()))
        print("hits", len(hits))
    """)
    env = {**__import__("os").environ, "HEARTFEM_CACHE": str(tmp_path / "c")}
    run = lambda e: subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, check=True).stdout  # noqa: E731
    first, second = run(env), run(env)
    assert "hits 0" in first and "hits 0" not in second, (first, second)
    assert first.splitlines()[1] == second.splitlines()[1]  # the cached executable gives the same numbers
    assert any((tmp_path / "c" / "xla").iterdir())
    off = run({**env, "HEARTFEM_CACHE": str(tmp_path / "d"), "HEARTFEM_COMPILE_CACHE": "0"})
    assert off.splitlines()[0] == "None" and not (tmp_path / "d" / "xla").exists()
