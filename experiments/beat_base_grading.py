"""The identification's beat on isoparametric P2 walls, uniform and graded toward the clamped base.

    python -m experiments.beat_base_grading [--meshes 12x6x1:0,12x12x2:0,12x12x1:3] [--out beat_base_grading.json]

docs/beat_convergence.md section E.  For each mesh ``CIRCxLONGxTRANS:G`` (cells around, apex to base,
through the wall; G the ring grading of :func:`heartfem.shapes.base_graded_levels`, 0 = uniform) it
simulates the default patient's beat exactly as ``identify fit`` does (configs/phantom_default.toml's
LV, ν = 0.43 (λ = 2μν/(1 − 2ν)), μ = 1.6e-3, φ = 1e-3, ψ = 1e-4 MPa·s, p_sys = 5e-4 MPa, 16 gates, 4
BDF2 steps per gate, the base clamped) on ``identify.phantom.lv_mesh(order=2)`` and records the
ejection fraction at gate 6 (end-systole), the simulation's status (``CycleModel.check``: an
inverted element or a Newton failure is reported, not hidden), Newton's most iterations in a step
and the wall time of the cycle (compilation included).  Writes one JSON object; runs through the
runner (experiments/_cli.py).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from pydantic import Field

from heartfem.app.runner import ExperimentConfig

from ._cli import output_file, parser, run_options

DEFAULT_MESHES = "12x6x1:0,12x12x1:0,12x18x1:0,12x12x2:0,12x6x1:2,12x12x1:2,12x12x1:3"


class Config(ExperimentConfig):
    """``meshes``: comma-separated ``CIRCxLONGxTRANS:G``; ``nu``: Poisson ratio of the beat;
    ``out``: the JSON file (default: beat_base_grading.json in the results folder)."""

    meshes: str = DEFAULT_MESHES
    nu: float = Field(0.43, gt=0, lt=0.5)
    out: str | None = None


def parse_meshes(text: str) -> list[tuple[int, int, int, float]]:
    """``"12x6x1:0,12x12x2:3"`` → [(12, 6, 1, 0.0), (12, 12, 2, 3.0)] (ValueError naming the item)."""
    out = []
    for item in text.split(","):
        try:
            cells, g = item.strip().split(":")
            c, n, t = (int(v) for v in cells.split("x"))
            out.append((c, n, t, float(g)))
        except ValueError:
            raise ValueError(f"meshes: {item!r} is not CIRCxLONGxTRANS:GRADING, e.g. 12x6x1:0") from None
    return out


def run(cfg: Config, ctx) -> dict:
    from heartfem.app.schema import x64

    with x64(True):  # identify's beat runs in float64; the caller's mode is restored after
        rows = _simulate(cfg, ctx)
    out = {"nu": cfg.nu, "theta": list(map(float, _theta(cfg.nu))), "runs": rows}
    with open(output_file(ctx, cfg.out, "beat_base_grading.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    return {"runs": len(rows), "failed": sum(r["status"] != "ok" for r in rows)}


def _theta(nu: float):
    """The default patient's θ with λ from ν at μ = 1.6e-3 MPa: λ = 2μν/(1 − 2ν)."""
    from heartfem import Params

    mu = 1.6e-3
    return Params(2 * mu * nu / (1 - 2 * nu), mu, 1e-3, 1e-4)


def _simulate(cfg: Config, ctx) -> list[dict]:
    import numpy as np

    from heartfem.mesh import cavity_volume
    from identify.observe import CycleModel, CycleSpec
    from identify.phantom import lv_mesh

    theta = _theta(cfg.nu)
    spec = CycleSpec(frames=16, rr=1.0, p_sys=5e-4, substeps=4, load="suction", average=False)  # the paper's passive beat
    rows = []
    for c, n, t, g in parse_meshes(cfg.meshes):
        mesh = lv_mesh(n_circ=c, n_long=n, n_trans=t, order=2, base_grading=g)
        tic = time.perf_counter()
        model = CycleModel(mesh, spec)
        res = model.run(theta)
        x = np.asarray(res.x)
        try:
            model.check(res)
            status = "ok"
        except Exception as exc:  # noqa: BLE001 - reported, not raised: the table shows failures
            status = str(exc)
        volume = np.array([cavity_volume(mesh, "ENDO", points=xf) for xf in x])
        ef = 1.0 - volume / volume[0]
        row = {"cells": [c, n, t], "grading": g, "tets": mesh.n_tets, "nodes": mesh.n_nodes, "ef_gate6": float(ef[6]),
               "status": status, "newton_max": int(np.asarray(res.iterations).max()),
               "cycle_s": time.perf_counter() - tic}
        rows.append(row)
        ctx.log(f"{c}x{n}x{t} g={g:g}: {mesh.n_tets} tets, EF(6) {row['ef_gate6']:.4f}, {status[:90]}")
    return rows


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--meshes", default=DEFAULT_MESHES)
    ap.add_argument("--nu", type=float, default=0.43)
    ap.add_argument("--out", default="beat_base_grading.json")
    args = ap.parse_args(argv)
    run_options("beat_base_grading", {"meshes": args.meshes, "nu": args.nu, "out": args.out},
                outputs=Path(args.out).parent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
