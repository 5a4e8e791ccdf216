"""P2 against P1 step cost: ns per quadrature-point-step and per element-step (issue 17 goal).

    python -m experiments.bench_p2 --out bench_p2.json [--quick]
    python -m experiments bench_p2 configs/bench_p2.toml

On pairs of idealised LVs of about the same node count — linear tets at level L + 1 against
quadratic tets at level L (a P2 mesh has the nodes of its linear mesh refined once) — times, in
one run and on one machine:

* ``p1``: the linear-tet native kernel (one point per tet);
* ``p2_slots``: quadratic tets on the K-slot group kernel, point by point (each of the 4 points
  gathers its 10 nodes and scatters its 30 force components) — the path before the element kernel;
* ``p2_gather`` / ``p2_scatter``: the per-element P2 kernel (:class:`heartfem.discretize.NativeP2`:
  10 nodes gathered once, 4 points, 30 forces) with the CSR node-gather assembly or a plain
  scatter into the nodal forces.

Each variant runs serial (every native kernel on one thread) and on XLA's intra-op pool (the
default threshold).  Two measures per variant, float32 and float64: ``step`` — a whole symplectic step with damping,
base held (as docs/step_cost.md's P1 rows); ``force`` — the internal force alone (a scan of
``internal_force`` calls).  Each figure is the median over ``repeats`` timed scans after compiling,
the variants interleaved within each repeat so that load from other jobs on the machine falls on
all of them alike.  A last block times the Land 2015 beam meshes (problem 1, ``shapes.column(n,
size=(10, 1, 1), order)``) whose tip deflections docs/land2015.md measured, for accuracy per cost.
Writes a JSON object ``{machine, records, ratios, beam}`` through the runner (experiments/_cli.py).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import Field

import heartfem as hf
from heartfem import forces, shapes, stability
from heartfem.app.runner import ExperimentConfig
from heartfem.discretize import discretize, lumped_masses, p2_group

from ._cli import Outputs, parser, run_options
from .bench_step import machine

VARIANTS = ("p1", "p2_slots", "p2_gather", "p2_scatter")
#: "serial": every native kernel on one thread; "pool": the default (XLA's intra-op pool above
#: heartfem.forces._NATIVE_MIN_PARALLEL points)
THREADS = ("serial", "pool")
TH = hf.Params(0.04, 1.6e-3, 1e-4, 1e-4)  # Table 1 heart
#: Land 2015 problem 1, z of (10, 0.5, 1) at κ/C = 1000 (docs/land2015.md; consensus 4.17 mm):
#: (order, n) → z [mm]
BEAM_Z = {(1, 2): 1.1303, (1, 4): 1.2809, (1, 8): 1.7331, (2, 1): 3.7800, (2, 2): 4.0443}
BEAM_CONSENSUS_Z = 4.17


class Config(ExperimentConfig):
    """``out``: the JSON file (default bench_p2.json in the results folder); ``levels``: the P2 LV
    levels L (each against P1 at L + 1); ``steps``: steps per timed scan at level 0 (halved per
    level); ``repeats``: timed scans per variant; ``beam``: also the Land-beam block."""

    out: str | None = None
    levels: list[int] = Field(default_factory=lambda: [0, 1], min_length=1)
    steps: int = Field(400, ge=10)
    repeats: int = Field(7, ge=1)
    beam: bool = True


def _lv(level: int, order: int):
    return shapes.lv_ellipsoid(level=level, order=order) if level > 0 else shapes.lv_ellipsoid(order=order)


def _models(mesh, dtype: str, p2: bool):
    """{variant: compiled symplectic model} of ``mesh`` (base held, damping on)."""
    model = hf.Scene(mesh, (hf.FixedNodes("BASE" if "BASE" in mesh.node_sets else "bottom"),), damping=True,
                     dtype=dtype).compile("symplectic")
    if not p2:
        assert model.disc.native is not None
        return {"p1": model}
    (nat,) = model.disc.native_groups
    assert type(nat).__name__ == "NativeP2", type(nat)
    slots = discretize([p2_group(mesh.points, mesh.tets)], lumped_masses(mesh.points, mesh.tets, 1.0),
                       model.dtype, p2_kernel="slots").native_groups
    return {
        "p2_slots": model.with_disc(dataclasses.replace(model.disc, native_groups=slots)),
        "p2_gather": model.with_disc(dataclasses.replace(model.disc, native_groups=(dataclasses.replace(nat, assembly="gather"),))),
        "p2_scatter": model.with_disc(dataclasses.replace(model.disc, native_groups=(dataclasses.replace(nat, assembly="scatter"),))),
    }


def _runners(model, mesh, steps: int):
    """(step scan, force scan, Courant Δt of the model at TH) of ``model``, compiled."""
    rng = np.random.default_rng(0)
    x0 = mesh.points + 1e-3 * mesh.min_edge_length() * rng.normal(size=mesh.points.shape)
    s0 = model.initial_state(x=x0)
    dt_c = float(stability.courant_dt(model, TH))
    dt = 0.1 * dt_c
    th = hf.Params(*(jnp.asarray(q, model.dtype) for q in TH))
    step = lambda: hf.simulate(model, s0, th, dt, steps, steps)  # noqa: E731

    @jax.jit
    def force_scan(x, v, th):
        def body(x, _):
            f = forces.internal_force(x, v, th, model.disc, True)
            return x + jnp.asarray(1e-12, x.dtype) * f, None

        return jax.lax.scan(body, x, None, length=steps)[0]

    xs, vs = jnp.asarray(x0, model.dtype), jnp.asarray(0.01 * rng.normal(size=x0.shape), model.dtype)
    force = lambda: force_scan(xs, vs, th)  # noqa: E731
    jax.block_until_ready(step())
    jax.block_until_ready(force())
    return step, force, dt_c


def _time(fn) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def _bench_pair(level: int, dtype: str, steps: int, repeats: int, log) -> list[dict]:
    meshes = {1: _lv(level + 1, 1), 2: _lv(level, 2)}
    runs = {}
    was = forces._NATIVE_MIN_PARALLEL
    try:
        for threads in THREADS:  # read at trace time: compiled into each runner
            forces._NATIVE_MIN_PARALLEL = was if threads == "pool" else 2**62
            for order, mesh in meshes.items():
                for name, model in _models(mesh, dtype, order == 2).items():
                    runs[name, threads] = (mesh, *_runners(model, mesh, steps)[:2])
    finally:
        forces._NATIVE_MIN_PARALLEL = was
    times = {(key, mode): [] for key in runs for mode in ("step", "force")}
    for _ in range(repeats):  # interleaved: a burst of load from other jobs falls on every variant
        for key, (_, step, force) in runs.items():
            times[key, "step"].append(_time(step))
            times[key, "force"].append(_time(force))
    out = []
    for ((name, threads), mode), ts in times.items():
        mesh = runs[name, threads][0]
        order = 2 if name.startswith("p2") else 1
        E = int(mesh.n_tets)
        Q = 4 * E if order == 2 else E
        us = float(np.median(ts)) / steps * 1e6
        r = {"pair": f"lv-L{level}", "kernel": name, "threads": threads, "order": order, "dtype": dtype, "mode": mode,
             "n_nodes": int(mesh.n_nodes), "n_tets": E, "n_points": Q, "us_per_step": us,
             "ns_per_point_step": us * 1e3 / Q, "ns_per_element_step": us * 1e3 / E,
             "spread": float(np.ptp(ts) / np.median(ts)), "steps": steps, "repeats": repeats}
        out.append(r)
        log(f"{r['pair']} {dtype} {mode:5s} {threads:6s} {name:10s} nodes {r['n_nodes']:6d} tets {E:6d} points {Q:6d}: "
            f"{us:9.1f} us/step {r['ns_per_point_step']:7.1f} ns/point-step {r['ns_per_element_step']:7.1f} "
            f"ns/element-step (spread {r['spread']:.2f})")
    return out


def _bench_beam(steps: int, repeats: int, log) -> list[dict]:
    runs = {}
    for (order, n) in BEAM_Z:
        mesh = shapes.column(n, size=(10.0, 1.0, 1.0), order=order)
        model = hf.Scene(mesh, (hf.FixedNodes("bottom"),), damping=True, dtype="float32").compile("symplectic")
        step, _, dt_c = _runners(model, mesh, steps)
        runs[order, n] = (mesh, step, dt_c)
    times = {k: [] for k in runs}
    for _ in range(repeats):
        for k, (_, step, _) in runs.items():
            times[k].append(_time(step))
    out = []
    for (order, n), ts in times.items():
        mesh, _, dt_c = runs[order, n]
        us = float(np.median(ts)) / steps * 1e6
        z = BEAM_Z[order, n]
        r = {"order": order, "n": n, "n_tets": int(mesh.n_tets), "n_nodes": int(mesh.n_nodes),
             "n_points": int(mesh.n_tets) * (4 if order == 2 else 1), "us_per_step": us, "courant_dt": dt_c,
             "us_per_courant_time": us / dt_c, "tip_z_mm": z,
             "deflection_error": (z - 1.0 - (BEAM_CONSENSUS_Z - 1.0)) / (BEAM_CONSENSUS_Z - 1.0)}
        out.append(r)
        log(f"beam P{order} n={n}: {r['n_tets']} tets, {r['n_nodes']} nodes, {us:.1f} us/step (float32), "
            f"Courant dt {dt_c:.3g}, "
            f"deflection error {100 * r['deflection_error']:+.1f} %")
    return out


def _ratios(records: list[dict]) -> list[dict]:
    """P2 ÷ P1 per point-step, per pair, dtype and mode."""
    by = {(r["pair"], r["dtype"], r["mode"], r["threads"], r["kernel"]): r for r in records}
    out = []
    for (pair, dtype, mode, threads, kernel), r in by.items():
        if kernel == "p1":
            continue
        p1 = by[pair, dtype, mode, threads, "p1"]
        out.append({"pair": pair, "dtype": dtype, "mode": mode, "threads": threads, "kernel": kernel,
                    "per_point_vs_p1": r["ns_per_point_step"] / p1["ns_per_point_step"]})
    return out


def run(cfg: Config, ctx) -> dict:
    if not forces.use_native():
        raise RuntimeError("the native CPU kernels are unavailable (no C++ compiler?): nothing to compare")
    records = []
    for level in cfg.levels:
        steps = max(10, cfg.steps >> (3 * level))  # each level has ~8x the elements
        for dtype in ("float32", "float64"):
            records += _bench_pair(level, dtype, steps, cfg.repeats, ctx.log)
    ratios = _ratios(records)
    for r in ratios:
        ctx.log(f"{r['pair']} {r['dtype']} {r['mode']:5s} {r['threads']:6s} {r['kernel']:10s} P2/P1 per point {r['per_point_vs_p1']:.2f}x")
    beam = _bench_beam(cfg.steps, cfg.repeats, ctx.log) if cfg.beam else []
    result = {"machine": machine(), "records": records, "ratios": ratios, "beam": beam,
              "beam_consensus_z_mm": BEAM_CONSENSUS_Z}
    out = Path(cfg.out) if cfg.out else None
    path = Outputs(ctx, out and str(out.parent))(out.name if out else "bench_p2.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    return {"records": len(records), "ratios": ratios}


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--quick", action="store_true", help="level 0 only, 3 repeats, no beam block")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    opts = {"out": args.out, "repeats": args.repeats}
    if args.quick:
        opts.update(levels=[0], repeats=3, beam=False, steps=200)
    run_options("bench_p2", opts, outputs=Path(args.out).parent)


if __name__ == "__main__":
    main()
