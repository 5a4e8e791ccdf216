"""Where the counts fit's misfit comes from: the Poisson deviance at the true parameters, per fit model.

    python -m experiments.counts_misfit [--study FILE] [--models 400:60:4,400:70:4,400:60:8,1600:60:4] [--out counts_misfit.json]

docs/counts.md. For the built-in study (or ``--study``, a synthetic study file with its ground
truth) it reconstructs the ED surfaces and, for each fit model ``ELEMENTS:HELIX:STEPS`` (the
advancing-front P2 mesh's target tets, the fibres' helix angle ±HELIX [deg], BDF2 steps per gate),
evaluates ½ D (``identify.counts``: ½ the Poisson deviance of every compared voxel) at the truth —
θ, T_max, R_p, C and the activity of the phantom's config — with each gate's deviance per voxel.
The noise floor is ½ D of the study against its own true expected counts. A model whose ½ D at the
truth lies far above the floor cannot return the truth: some wrong θ explains the counts better.
Writes one JSON object; runs through the runner (experiments/_cli.py).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from heartfem.app.runner import ExperimentConfig

from ._cli import output_file, parser, run_options

DEFAULT_MODELS = "400:60:4,400:70:4,400:60:8,1600:60:4"


class Config(ExperimentConfig):
    """``models``: comma-separated ``ELEMENTS:HELIX:STEPS``; ``study``: a study file (default: the
    built-in study of ``identify fit``); ``out``: the JSON file (default: counts_misfit.json in the
    results folder)."""

    models: str = DEFAULT_MODELS
    study: str | None = None
    out: str | None = None


def parse_models(text: str) -> list[tuple[int, float, int]]:
    """``"400:60:4,1600:70:8"`` → [(400, 60.0, 4), (1600, 70.0, 8)] (ValueError naming the item)."""
    out = []
    for item in text.split(","):
        try:
            n, h, s = item.strip().split(":")
            out.append((int(n), float(h), int(s)))
        except ValueError:
            raise ValueError(f"models: {item!r} is not ELEMENTS:HELIX:STEPS, e.g. 400:60:4") from None
    return out


def run(cfg: Config, ctx) -> dict:
    from heartfem.app.schema import x64

    with x64(True):  # identify runs in float64; the caller's mode is restored after
        out = _evaluate(cfg, ctx)
    with open(output_file(ctx, cfg.out, "counts_misfit.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    return {"floor": out["floor"], "models": len(out["models"])}


def _study(cfg: Config):
    from identify.config import FitConfig, PhantomConfig
    from identify.formats import read_study
    from identify.phantom import cached_phantom

    if cfg.study:
        return read_study(cfg.study)
    return cached_phantom(PhantomConfig.from_dict(FitConfig().study.phantom, source="study.phantom"))[0]


def _evaluate(cfg: Config, ctx) -> dict:
    import jax.numpy as jnp
    import numpy as np

    from heartfem.shapes import from_surfaces
    from identify.config import CycleConfig
    from identify.counts import CountsModel, deviance_residuals
    from identify.observe import CycleModel, CycleSpec, check_gates, heart_frame
    from identify.surfaces import reconstruct

    study = _study(cfg)
    truth = study.truth
    if truth is None:
        raise ValueError(f"{study.source}: the study has no ground truth")
    conf = (truth.info or {}).get("config", {})
    cycle, uptake = CycleConfig(**conf["cycle"]), conf["uptake"]
    if uptake.get("defect") is not None:
        raise ValueError(f"{study.source}: a study with a perfusion defect has no uniform true uptake to evaluate at")
    F, rr = check_gates(study.frame_times, (study.meta or {}).get("rr_s"), study.source)
    rec = reconstruct(study)
    axis = heart_frame(rec)
    f0 = rec.frames[0]
    beat = cycle.beat()
    floor = None
    rows = []
    for elements, helix, steps in parse_models(cfg.models):
        tic = time.perf_counter()
        mesh = from_surfaces((axis.to_local(f0.endo.vertices), f0.endo.triangles),
                             (axis.to_local(f0.epi.vertices), f0.epi.triangles), n_elements=elements, order=2)
        spec = CycleSpec(frames=F, rr=rr, substeps=steps, **{**beat, "helix": (helix, -helix)})
        cm = CountsModel(CycleModel(mesh, spec), study, axis, uptake="uniform")
        data = cm.data()
        z = np.concatenate([np.log(np.asarray(truth.params, np.float64)), np.log(spec.nuisance),
                            [math.log(uptake["blood"]), math.log(uptake["background"]), 0.0]])
        if floor is None and truth.expected is not None:
            mu = np.asarray(truth.expected, np.float64)[(slice(None), *cm.crop)]
            floor = 0.5 * float(np.sum(np.asarray(deviance_residuals(data.counts, jnp.asarray(mu))) ** 2))
        r = np.asarray(cm.residual(jnp.asarray(z), data))[:data.counts.size]
        per_gate = (r.reshape(F, -1) ** 2).mean(axis=1)
        row = {"elements": elements, "tets": mesh.n_tets, "helix": helix, "steps": steps, "half_deviance": 0.5 * float(r @ r),
               "per_gate": per_gate.tolist(), "seconds": time.perf_counter() - tic}
        rows.append(row)
        ctx.log(f"{mesh.n_tets} P2 tets, ±{helix:g}°, {steps} steps/gate: ½D at the truth {row['half_deviance']:.6g} "
                f"({row['seconds']:.0f} s)")
    return {"study": study.source, "voxels": int(data.counts.size), "floor": floor, "models": rows}


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--models", default=DEFAULT_MODELS)
    ap.add_argument("--study", default=None)
    ap.add_argument("--out", default="counts_misfit.json")
    args = ap.parse_args(argv)
    run_options("counts_misfit", {"models": args.models, "study": args.study, "out": args.out},
                outputs=Path(args.out).parent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
