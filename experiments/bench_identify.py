"""Cost of the identification's derivatives against one forward simulation (issue 4 goal: ≤ 5×).

    python -m experiments.bench_identify [--out bench_identify.json] [--repeats 5] [--elements 1352]

The default synthetic patient's frame-0 surfaces (noise-free phantom, reconstructed) are meshed by
advancing front; on that mesh it times, after compilation, the median of ``repeats`` calls of:
the forward cycle (positions at the 16 gates), the residual vector, the residual Jacobian by
``jax.jacfwd`` (four tangents, one pass) and the loss gradient by reverse mode (``jax.grad``
through the implicit steps' transposed solves). Writes JSON with the machine, the times and the
ratios to the forward simulation.  Runs through the runner (experiments/_cli.py): the run record goes
to ``<folder of --out>/bench_identify-<config hash>/``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

from pydantic import Field

from heartfem.app.runner import ExperimentConfig

from ._cli import output_file, parser, run_options


class Config(ExperimentConfig):
    """``out``: the JSON file (default: bench_identify.json in the results folder); ``repeats``:
    timed calls per case; ``elements``: tets of the advancing-front mesh."""

    out: str | None = None
    repeats: int = Field(5, ge=1)
    elements: int = Field(1352, ge=1)


def run(cfg: Config, ctx) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from heartfem.laws import Params
    from heartfem.shapes import from_surfaces
    from identify.fit import Problem
    from identify.observe import CycleModel, CycleSpec, Observation, heart_frame, residual_function
    from identify.phantom import PhantomConfig, make_phantom
    from identify.surfaces import reconstruct

    study = make_phantom(PhantomConfig().replace(scanner={"noise": False}))
    rec = reconstruct(study)
    axis = heart_frame(rec)
    f0 = rec.frames[0]
    mesh = from_surfaces((axis.to_local(f0.endo.vertices), f0.endo.triangles),
                         (axis.to_local(f0.epi.vertices), f0.epi.triangles), n_elements=cfg.elements)
    model = CycleModel(mesh, CycleSpec(frames=study.n_frames))
    obs = Observation.from_reconstruction(rec, axis)
    problem = Problem(residual_function(model), obs)
    z = jnp.log(jnp.asarray(np.asarray(study.truth.params)))
    fwd = jax.jit(lambda z: model.positions(Params(*jnp.exp(z))))
    grad = jax.jit(jax.grad(lambda z: 0.5 * jnp.sum(problem.fn(z, obs) ** 2)))
    cases = {"forward": lambda k: fwd(z + 1e-3 * k), "residual": lambda k: problem.residual(z + 1e-3 * k),
             "jacfwd_residual_jacobian": lambda k: problem.residual_and_jacobian(z + 1e-3 * k),
             "grad_reverse": lambda k: grad(z + 1e-3 * k)}
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                       "device": str(jax.devices()[0])},
           "mesh": {"tets": mesh.n_tets, "nodes": mesh.n_nodes}, "steps": (study.n_frames - 1) * model.spec.substeps,
           "repeats": cfg.repeats, "seconds": {}, "compile_seconds": {}}
    for name, f in cases.items():
        tic = time.perf_counter()
        jax.block_until_ready(f(0))
        out["compile_seconds"][name] = time.perf_counter() - tic
        ts = []
        for k in range(1, cfg.repeats + 1):
            tic = time.perf_counter()
            jax.block_until_ready(f(k))
            ts.append(time.perf_counter() - tic)
        out["seconds"][name] = statistics.median(ts)
        ctx.log(f"{name:>26}: {out['seconds'][name]:.3f} s (median of {cfg.repeats}; compile {out['compile_seconds'][name]:.1f} s)")
    base = out["seconds"]["forward"]
    out["ratio_to_forward"] = {k: v / base for k, v in out["seconds"].items()}
    with open(output_file(ctx, cfg.out, "bench_identify.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    ctx.log(json.dumps(out["ratio_to_forward"], indent=1))
    return {"ratio_to_forward": out["ratio_to_forward"]}


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--out", default="bench_identify.json")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--elements", type=int, default=1352)
    args = ap.parse_args(argv)
    run_options("bench_identify", {"out": args.out, "repeats": args.repeats, "elements": args.elements},
                outputs=Path(args.out).parent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
