"""The ``heartfem`` command: run a scene from a config, describe a mesh.

    heartfem run [CONFIG.toml] [--out DIR] [--overwrite] [--chunk SAVES] [--quiet]
    heartfem info MESH [--markers NAME=VALUE,...] [--facets FILE] [--lam L --mu M --density RHO] [--json]
    heartfem experiment CONFIG.toml [--root DIR] [--out DIR] [--overwrite] [--quiet]   (heartfem.app.runner)

``run`` validates the config (heartfem.app.config), compiles the scene, checks Δt against the
scheme's Courant multiple (``time.check_dt``), simulates in chunks of saved frames so a progress
bar can advance (the state and time carry over between chunks, so the numbers are those of one
``heartfem.simulate`` call, bit for bit), and writes into DIR (default
``results/<name>-<config hash>/``) through :class:`heartfem.app.results.ResultsFolder`: DIR is
checked and locked before any work, written as a hidden sibling and renamed into place at the
end, so it holds one complete run or nothing; a non-empty DIR is refused unless ``--overwrite``
(which replaces the whole folder)::

    trajectory.h5          heartfem.io.write_hdf5 record (attrs: resolved config, summary, versions)
    trajectory.xdmf        ParaView time series (u, v per frame) + trajectory.xdmf.h5
    config.resolved.json   the config with every default filled in (its hash names DIR)
    summary.json           sizes, Δt and Courant Δt, timings, max displacement, final kinetic
                           energy, first non-finite frame, config hash, environment

Exit status (:data:`EXIT_CODES`, the same for ``identify``): 0 done; 1 the simulation stopped (a
non-finite state, an inverted element, a Newton failure: the message names the time of the first
bad frame; the folder is still written); 2 bad input — a config, mesh, number, file or usage, any
``OSError`` or decoding error at the edge, an ``--out`` that is not writable, in use or not empty
— with ``heartfem: error: <message>`` on stderr and no traceback, before any work; 130
interrupted (Ctrl-C: no results folder is left that looks complete).

``MESH`` for ``info`` is a mesh file (heartfem.read_mesh) or a built-in shape name with optional
options, e.g. ``lv_ellipsoid:n_circ=13,n_long=9`` or ``column:n=2,size=(1,1,2)``. For a
FEniCS-style XDMF (dolfin ``MeshFunction`` / dolfinx ``meshtags`` facet markers) ``info`` also
shows the tag grids, the marker names and where they came from (``--markers ENDO=1,EPI=2,BASE=3``
names them), and the vector (fibre) fields the file carries.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from ..mesh import MeshError
from .. import stability
from .._version import __version__
from ..laws import Params
from ..stepping import INTEGRATORS, INVERTED, REASONS, StabilityError
from ..stepping.chunked import chunk_plan, simulate_chunked
from .config import SHAPES, ConfigError, MeshConfig, RunConfig, load_config
from .defaults import default_config, source_root
from .schema import format_errors, x64
from ..io import write_hdf5, write_xdmf
from ..meshio_io import read_mesh
from .results import OutputError, ResultsFolder, exit_process
from .runner import run_experiment

__all__ = ["main", "console_main", "simulate_chunked", "chunk_plan", "UsageError", "EXIT_CODES", "edge_error"]

PROG = "heartfem"

#: what each exit status of ``heartfem`` and ``identify`` means
EXIT_CODES = {0: "done", 1: "the simulation stopped (non-finite state, inverted element, Newton failure)",
              2: "bad input (config, mesh, number, file, --out, usage), named, before any work",
              130: "interrupted (Ctrl-C); no results folder that looks complete is left"}
EPILOG = "exit status: " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items())


class UsageError(ValueError):
    """Bad command-line arguments that argparse cannot check by itself."""


_ERRORS = (ConfigError, MeshError, StabilityError, OutputError, UsageError, OSError, ValueError)


def edge_error(exc: BaseException) -> str:
    """The message of an error at the command line's edge, naming the file where there is one."""
    if isinstance(exc, OSError) and not isinstance(exc, OutputError):
        name = exc.filename
        why = exc.strerror or str(exc)
        if name is not None and str(name) not in why:
            return f"{name}: {why}"
        return why
    if isinstance(exc, UnicodeDecodeError):
        return f"not UTF-8 text (byte {exc.start}: {exc.reason})"
    return str(exc)


# --------------------------------------------------------------------------------------------
# heartfem run
# --------------------------------------------------------------------------------------------


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _git(*args) -> str | None:
    root = source_root()
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def environment() -> dict:
    """Versions, device and git commit, for the results folder (DESIGN.md decision 7)."""
    from importlib import metadata

    import jax

    def version(pkg):
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    dev = jax.devices()[0]
    commit = _git("rev-parse", "HEAD")
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "heartfem": __version__,
        "python": platform.python_version(),
        **{pkg: version(pkg) for pkg in ("jax", "jaxlib", "numpy", "meshio", "h5py", "pydantic")},
        "platform": dev.platform,
        "device": getattr(dev, "device_kind", str(dev)),
        "git_commit": commit,
        "git_dirty": None if dirty is None else bool(dirty),
    }


def _run(cfg: RunConfig, args, dest: Path, out: Path) -> int:
    """The run, its files written into ``dest`` (the results folder being written; ``out`` is
    where it will be, for the messages)."""
    import jax

    tic = time.perf_counter()
    mesh = cfg.build_mesh()
    model = cfg.build_scene(mesh).compile(cfg.time.build_integrator())
    params = cfg.params()
    tc = cfg.time
    if tc.check_dt:
        stability.check_dt(model, tc.dt, params)
    lim = stability.dt_limit(model, params)
    limit, courant, stable = lim.limit, lim.courant, lim.stable
    resolved = cfg.resolved()
    chash = cfg.hash()
    build_s = time.perf_counter() - tic

    from tqdm import tqdm

    with tqdm(total=tc.n_steps, unit="step", desc=cfg.name, disable=True if args.quiet else None,
              leave=False, file=sys.stderr) as bar:
        traj, info = simulate_chunked(model, model.initial_state(), params, tc.dt, tc.n_steps,
                                      tc.save_every, chunk_saves=args.chunk, progress=bar.update)

    t, x, v = traj.t, traj.x, traj.v
    first_bad = int(traj.first_bad)
    good = slice(None) if first_bad < 0 else slice(0, first_bad)
    disp = np.linalg.norm(x[good].astype(np.float64) - mesh.points, axis=2)
    i_max = np.unravel_index(int(np.argmax(disp)), disp.shape) if disp.size else (0, 0)
    mass = np.asarray(model.disc.mass, np.float64)
    kinetic = 0.5 * float(np.sum(mass[:, None] * np.asarray(v[-1], np.float64) ** 2))
    steps_per_s = info["steps_run"] / info["simulate_seconds"] if info["simulate_seconds"] > 0 else None
    summary = {
        "name": cfg.name,
        "description": cfg.description,
        "config_hash": chash,
        "config_source": cfg.source,
        "mesh": cfg.mesh.shape or str(cfg.mesh_path()),
        "n_nodes": mesh.n_nodes,
        "n_tets": mesh.n_tets,
        "integrator": tc.integrator,
        "dtype": tc.dtype,
        "dt": tc.dt,
        "courant_dt": courant,
        "stable_dt": stable,
        "dt_limit": limit,
        "damped_dt": lim.damped,
        "dt_limit_binding": lim.binding,
        "n_steps": tc.n_steps,
        "save_every": tc.save_every,
        "n_frames": tc.n_saves + 1,
        "t_end": tc.t_end_effective,
        "steps_run": info["steps_run"],
        "chunks": info["chunks"],
        "build_seconds": build_s,
        "compile_seconds": info["compile_seconds"],
        "simulate_seconds": info["simulate_seconds"],
        "steps_per_second": steps_per_s,
        "max_displacement": float(disp[i_max]) if disp.size else 0.0,
        "max_displacement_time": float(t[i_max[0]]),
        "max_displacement_node": int(i_max[1]),
        "final_kinetic_energy": _finite_or_none(kinetic),
        "first_bad": first_bad,
        "first_bad_time": float(t[first_bad]) if first_bad >= 0 else None,
        "environment": environment(),
    }
    (dest / "config.resolved.json").write_text(json.dumps(resolved, indent=2) + "\n")
    files = ["config.resolved.json"]
    if cfg.output.hdf5:
        write_hdf5(dest / "trajectory.h5", mesh, traj,
                   attrs={"config": resolved, "config_hash": chash, "summary": summary})
        files.append("trajectory.h5")
    if cfg.output.xdmf:
        write_xdmf(dest / "trajectory.xdmf", mesh, traj, data_file="trajectory.xdmf.h5")
        files += ["trajectory.xdmf", "trajectory.xdmf.h5"]
    summary["wall_seconds"] = time.perf_counter() - tic
    summary["files"] = files + ["summary.json"]
    (dest / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    if not args.quiet:
        rate = f"{steps_per_s:,.0f} steps/s" if steps_per_s else "—"
        print(f"{cfg.name}: {mesh.n_nodes} nodes, {mesh.n_tets} tets; {tc.integrator}, {tc.dtype}, "
              f"Δt = {tc.dt:g} (Courant Δt {courant:.4g}"
              + (f", 2/ω_max {stable:.4g}" if stable is not None else "")
              + f", {model.integrator.name} limit {limit:.4g}, {lim.binding} bound)")
        print(f"  {info['steps_run']} steps to t = {float(t[-1]):g} in {info['simulate_seconds']:.3g} s "
              f"({rate}; compile {info['compile_seconds']:.3g} s, {info['chunks']} chunks) on "
              f"{jax.devices()[0].platform}")
        print(f"  max |u| = {summary['max_displacement']:.4g} (node {summary['max_displacement_node']}, "
              f"t = {summary['max_displacement_time']:g}); final kinetic energy "
              f"{kinetic:.4g}")
        print(f"  wrote {out}/ ({', '.join(summary['files'])})")
    if first_bad >= 0:
        what = REASONS.get(int(traj.reason), "the state failed")
        if int(traj.reason) == INVERTED:
            what += f": element {int(traj.bad_element)}"
        last = f"; the last good frame is t = {float(t[first_bad - 1]):g}" if first_bad > 0 else ""
        print(f"{PROG}: error: {what} by t = {float(t[first_bad]):g} (step ≈ {int(round(float(t[first_bad]) / tc.dt))}, "
              f"saved frame {first_bad}){last}; the run stopped there (files in {out}/). "
              f"Δt = {tc.dt:g}, {tc.integrator} limit {limit:.4g}: try a smaller Δt or "
              f"check_dt = true", file=sys.stderr)
        return 1
    return 0


def _cmd_run(args) -> int:
    if args.chunk is not None and args.chunk < 1:  # before anything is built or compiled
        raise UsageError(f"--chunk must be ≥ 1, got {args.chunk}")
    cfg = load_config(args.config) if args.config else default_config()
    out = Path(args.out) if args.out else Path("results") / f"{cfg.name}-{cfg.hash()}"
    # checked and locked before any work; complete or absent at the end (heartfem.app.results)
    with ResultsFolder(out, overwrite=args.overwrite) as folder, x64(cfg.time.dtype == "float64"):
        return _run(cfg, args, folder.path, out)


# --------------------------------------------------------------------------------------------
# heartfem info
# --------------------------------------------------------------------------------------------


def _split_top(text: str) -> list[str]:
    """Split at commas that are not inside (), [] or {}."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return [p.strip() for p in parts if p.strip()]


def _literal(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _markers_arg(text: str | None) -> dict | None:
    """``--markers ENDO=1,EPI=2,BASE=3`` as {name: value}."""
    if text is None:
        return None
    out = {}
    for item in _split_top(text):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UsageError(f"--markers: expected NAME=VALUE, got {item!r}")
        try:
            out[key.strip()] = int(value)
        except ValueError:
            raise UsageError(f"--markers: expected NAME=VALUE pairs with integer values, e.g. ENDO=1,EPI=2, "
                             f"got {item!r}") from None
    return out


def mesh_from_spec(spec: str, markers: dict | None = None, facets: str | None = None):
    """``(mesh, description)`` from a file path or ``shape[:key=value,...]``; ``markers`` names the
    facet markers of a FEniCS-style XDMF file (heartfem.read_mesh)."""
    name, _, rest = spec.partition(":")
    if name in SHAPES and not Path(spec).is_file():
        if markers is not None or facets is not None:
            raise UsageError("--markers and --facets are for a mesh file, not a built-in shape")
        options = {}
        for item in _split_top(rest):
            key, eq, value = item.partition("=")
            if not eq or not key.strip():
                raise UsageError(f"mesh {spec!r}: expected key=value options after ':', got {item!r}")
            options[key.strip()] = _literal(value.strip())
        data = {"shape": name, "options": options}
        try:
            mc = MeshConfig.model_validate(data)
        except ValidationError as exc:
            raise MeshError(format_errors(exc, data, f"mesh {spec!r}", MeshConfig)) from None
        try:
            mesh = mc.build(source=f"mesh {spec!r}")
        except ConfigError as exc:
            raise MeshError(str(exc)) from None
        return mesh, {"source": "shape", "shape": name, "options": mc.options}
    if not Path(spec).is_file():
        raise FileNotFoundError(f"{spec}: no such mesh file, nor a built-in shape ({', '.join(SHAPES)})")

    origin = {"source": "file", "path": spec}
    from ..xdmf_io import describe_xdmf, is_dolfin_xdmf, read_field, xdmf_fields

    if spec.lower().endswith(".xdmf"):
        if facets is not None or is_dolfin_xdmf(spec):
            origin["xdmf"] = describe_xdmf(spec, facets)
            if markers is not None:
                origin["xdmf"].update(markers={k: [v, 2] for k, v in markers.items()}, markers_source="--markers")
        else:
            origin["xdmf"] = {"layout": "meshio", "fields": [f.__dict__ for f in xdmf_fields(spec)]}
        for f in origin["xdmf"]["fields"]:  # how far from unit each field's vectors are
            try:
                values, _ = read_field(f["spec"])
                f["max_unit_error"] = float(np.max(np.abs(np.linalg.norm(values.reshape(-1, 3), axis=1) - 1.0)))
            except (MeshError, ValueError) as exc:
                f["error"] = str(exc)
    return read_mesh(spec, markers=markers, facets=facets), origin


def _cmd_info(args) -> int:
    if (args.lam is None) != (args.mu is None):
        raise UsageError("give both --lam and --mu for the Courant Δt (or neither)")
    mesh, origin = mesh_from_spec(args.mesh, _markers_arg(args.markers), args.facets)
    q = mesh.quality()
    data = {"mesh": args.mesh, **origin, **dataclasses.asdict(q),
            "n_boundary_faces": int(len(mesh.boundary_faces())),
            "node_sets": {k: int(len(v)) for k, v in mesh.node_sets.items()},
            "face_sets": {k: int(len(v)) for k, v in mesh.face_sets.items()}}
    if args.lam is not None:
        if not args.density > 0:
            raise UsageError(f"--density must be > 0, got {args.density:g}")
        try:
            dt = stability.courant_dt(mesh, Params(args.lam, args.mu), args.density)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        data.update(lam=args.lam, mu=args.mu, density=args.density, courant_dt=dt,
                    courant_limits={k: f for k, f in ((k, make().courant_factor * dt) for k, make in INTEGRATORS.items())
                                    if math.isfinite(f)})  # the explicit schemes (an implicit one has none)
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    what = (f"built-in shape {origin['shape']}({', '.join(f'{k}={v!r}' for k, v in origin['options'].items())})"
            if origin["source"] == "shape" else f"file {origin['path']}")
    sets = lambda d: ", ".join(f"{k} ({n})" for k, n in d.items()) or "none"  # noqa: E731
    print(f"{args.mesh}: {what}")
    print(f"  {q.n_nodes} nodes, {q.n_tets} tets, {data['n_boundary_faces']} boundary faces, volume {q.volume:.6g}")
    print(f"  aspect ratio R/3r: min {q.min_aspect_ratio:.3f}, median {q.median_aspect_ratio:.3f}, "
          f"max {q.max_aspect_ratio:.3f}")
    print(f"  dihedral angles {q.min_dihedral_angle:.2f}°–{q.max_dihedral_angle:.2f}°; edge lengths "
          f"{q.min_edge_length:.4g}–{q.max_edge_length:.4g}")
    print(f"  node sets: {sets(data['node_sets'])}")
    print(f"  face sets: {sets(data['face_sets'])}")
    xd = origin.get("xdmf")
    if xd is not None:
        if xd["layout"] != "meshio":
            tags = "; ".join(f"{t['grid']} (dim {t['dim']}: {t['marked']} of {t['entities']} marked, values "
                             f"{', '.join(map(str, t['values'])) or 'none'})" for t in xd["tag_grids"]) or "none"
            print(f"  {xd['layout']} XDMF layout: mesh grid {xd['mesh_grid']!r}; tag grids: {tags}")
            names = ("marker_<value> (no names in the file; give --markers NAME=VALUE,...)" if xd["markers"] is None
                     else ", ".join(f"{k} = {v[0]}" + ("" if v[1] == 2 else f" (dim {v[1]})")
                                    for k, v in xd["markers"].items()) + f" (from {xd['markers_source']})")
            print(f"  marker names: {names}")
        def unit(f):
            if "error" in f:
                return "unreadable: " + f["error"]
            e = f["max_unit_error"]
            return "unit" if e <= 1e-5 else f"not unit: max ||v| − 1| = {e:.3g}"

        fields = ", ".join(f"{f['name']} ({f['center'].lower()}, {'×'.join(map(str, f['shape']))}, {unit(f)})"
                           for f in xd["fields"]) or "none"
        print(f"  vector fields (fibres): {fields}")
    if args.lam is not None:
        limits = ", ".join(f"{k} {v:.4g}" for k, v in data["courant_limits"].items())
        print(f"  Courant Δt (eq 10, λ = {args.lam:g}, μ = {args.mu:g}, ρ = {args.density:g}): "
              f"{data['courant_dt']:.6g}; × each scheme's factor: {limits}")
    return 0


# --------------------------------------------------------------------------------------------
# heartfem experiment
# --------------------------------------------------------------------------------------------


def _cmd_experiment(args) -> int:
    rec = run_experiment(args.config, root=args.root, out=args.out, quiet=args.quiet, overwrite=args.overwrite)
    if not args.quiet:
        print(f"wrote {rec.folder}/")
    return 0


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="heartfem: JAX soft-tissue simulator (FE + EFG).",
                                epilog=EPILOG)
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile everything afresh (default: reuse compiled code from the cache folder, "
                        "$HEARTFEM_CACHE/xla; HEARTFEM_COMPILE_CACHE=0 also turns it off)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("run", help="run a scene from a TOML config",
                       description="Run a scene from a TOML config and write its results folder "
                                   "(complete or not at all).", epilog=EPILOG)
    r.add_argument("config", nargs="?", metavar="CONFIG.toml",
                   help="run config (default: configs/table1_heart.toml)")
    r.add_argument("--out", metavar="DIR", help="results folder (default: results/<name>-<config hash>/); "
                                                 "refused if it is not empty, unless --overwrite")
    r.add_argument("--overwrite", action="store_true", help="replace a non-empty --out (the whole folder)")
    r.add_argument("--chunk", type=int, metavar="SAVES",
                   help="saved frames per simulate call (default: about 20 calls)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    r.set_defaults(func=_cmd_run)

    i = sub.add_parser("info", help="describe a mesh file or built-in shape",
                       description="Counts, volume, quality, sets and (with --lam, --mu) the Courant Δt of a mesh; "
                                   "for a FEniCS-style XDMF also its marker grids, marker names and vector (fibre) fields.",
                       epilog=EPILOG)
    i.add_argument("mesh", metavar="MESH",
                   help=f"mesh file, or a shape ({', '.join(SHAPES)}) with options, e.g. lv_ellipsoid:n_circ=13")
    i.add_argument("--lam", type=float, help="Lamé λ for the Courant Δt")
    i.add_argument("--mu", type=float, help="Lamé μ for the Courant Δt")
    i.add_argument("--density", type=float, default=1.0, help="rest density ρ (default 1)")
    i.add_argument("--markers", metavar="NAME=VALUE,...",
                   help="names of the facet markers of a FEniCS-style XDMF file, e.g. ENDO=1,EPI=2,BASE=3")
    i.add_argument("--facets", metavar="FILE.xdmf",
                   help="a second XDMF of marked triangles on the mesh's points (meshio's mesh + facets pair)")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=_cmd_info)

    e = sub.add_parser("experiment", help="run a study from its TOML config (heartfem.app.runner)",
                       description="Validate an experiment config, run its script (experiments/<experiment>.py) "
                                   "and write results/<name>-<config hash>/.", epilog=EPILOG)
    e.add_argument("config", metavar="CONFIG.toml", help="experiment config, e.g. configs/dt_sweep.toml")
    e.add_argument("--root", default="results", help="parent of the results folder (default: results)")
    e.add_argument("--out", metavar="DIR", help="results folder (default: ROOT/<name>-<config hash>/)")
    e.add_argument("--overwrite", action="store_true", help="replace a non-empty results folder (the whole folder)")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bars or log lines")
    e.set_defaults(func=_cmd_experiment)

    from .view import add_view_parser  # heartfem view: the browser scene (heartfem.app.view)
    add_view_parser(sub, EPILOG)
    return p


def main(argv=None, *, compile_cache: bool = False) -> int:
    """Run the ``heartfem`` command line; returns the exit status (see the module docstring).
    ``compile_cache``: use JAX's persistent compilation cache (the console script's default,
    :func:`heartfem.app.defaults.use_compilation_cache`) unless ``--no-compile-cache``."""
    parser = _parser()
    args = parser.parse_args(argv)
    if compile_cache and not args.no_compile_cache:
        from .defaults import use_compilation_cache
        use_compilation_cache()
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no results were written", file=sys.stderr)
        return 130
    except _ERRORS as exc:
        print(f"{PROG}: error: {edge_error(exc)}", file=sys.stderr)
        return 2


def console_main() -> None:
    """The ``heartfem`` console script: :func:`main`, then the process exits with its status."""
    exit_process(main(compile_cache=True))


if __name__ == "__main__":
    console_main()
