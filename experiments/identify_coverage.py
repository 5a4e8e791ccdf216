"""How well does the whole pipeline identify θ, and are its 95 % intervals honest? (issue 4)

    heartfem experiment configs/identify_coverage.toml   (or: python -m experiments identify_coverage)

One synthetic patient (the default phantom: known θ) is imaged with ``seeds`` independent Poisson
noise realisations at clinical settings; each study goes through the main job (identify.job:
surfaces → advancing-front mesh → viscoelastic cycle → Levenberg–Marquardt → Laplace). Per
parameter it reports the bias and RMSE of log θ, the relative bias, and how often the 95 %
interval covers the truth. Two reference fits separate the pipeline's own biases from noise:
``true surfaces`` (the truth's own ENDO/EPI surfaces observed, a mesh made by advancing front
from them: the mesh and time-step bias alone) and ``noise-free images`` (the reconstruction's
bias added).

Writes ``fits.csv`` (one row per fit), ``summary.csv`` (per parameter), ``data.h5`` and
``coverage.png`` (estimates and intervals per seed against the truth).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from heartfem.app.runner import ExperimentConfig

NAMES = ("lam", "mu", "phi", "psi")


class Config(ExperimentConfig):
    """``phantom``: PhantomConfig keys applied to the default; ``fit``: identify.job FitConfig
    tables (mesh, forward, fit) applied to the default; ``seeds``: noise realisations."""

    phantom: dict = Field(default_factory=dict)
    fit: dict = Field(default_factory=dict)
    seeds: int = Field(10, ge=1)
    references: bool = True


def _true_surface_fit(fcfg, study):
    """The mesh-and-time-step bias alone: fit to the truth's own surfaces (heart frame), by the
    main job's estimate (:func:`identify.estimate.fit_cycle`)."""

    from heartfem.shapes import from_surfaces
    from identify.estimate import fit_cycle
    from identify.observe import CycleModel, CycleSpec, Observation

    tr = study.truth
    H = tr.heart_to_world
    loc = lambda p: (p - H[:3, 3]) @ H[:3, :3]  # noqa: E731
    Ve, Te = tr.surface("ENDO", 0)
    Vp, Tp = tr.surface("EPI", 0)
    mesh = from_surfaces((loc(Ve), Te), (loc(Vp), Tp), n_elements=fcfg.mesh.elements, order=fcfg.mesh.order)
    fw = fcfg.forward
    F = study.n_frames
    model = CycleModel(mesh, CycleSpec(frames=F, rr=float(F * (study.frame_times[1] - study.frame_times[0])),
                                       substeps=fw.substeps, base=fw.base, density=fw.density,
                                       dynamics=fw.dynamics, **fw.beat()))

    def tris(name, g):
        V, T = tr.surface(name, g)
        return loc(V)[T]

    obs = Observation(tuple(range(1, F)), np.stack([tris("ENDO", g) for g in range(1, F)]),
                      np.stack([tris("EPI", g) for g in range(1, F)]), np.ones(F - 1))
    f = fcfg.fit
    ini = f.initial
    out = fit_cycle(model, obs, (ini.lam, ini.mu, ini.phi, ini.psi), max_iter=f.max_iter, max_step=f.max_step,
                    correlated=False, nuisance_sd=f.nuisance_sd, prior_sigma=f.prior_sigma)
    return out.best, out.unc


def run(cfg: Config, ctx) -> dict:
    from identify.job import FitConfig, run_fit
    from identify.phantom import PhantomConfig, make_phantom

    base = PhantomConfig.from_dict({"name": cfg.name, "seed": cfg.seed, **cfg.phantom}, source="phantom")
    fcfg = FitConfig.from_dict({"name": cfg.name, **cfg.fit}, source="fit")
    truth = np.array([base.material.lam, base.material.mu, base.material.phi, base.material.psi])
    rows = []

    def record(kind, seed, est, ci, seconds, extra=None):
        row = {"kind": kind, "seed": seed, "seconds": seconds}
        for j, k in enumerate(NAMES):
            row[k] = est[k]
            row[f"{k}_lo"], row[f"{k}_hi"] = ci[k]
            row[f"{k}_covered"] = bool(ci[k][0] <= truth[j] <= ci[k][1])
        row.update(extra or {})
        rows.append(row)
        ctx.log(f"{kind:>16} {seed:>3}: " + ", ".join(f"{k} {est[k] / truth[j]:.3f}×" for j, k in enumerate(NAMES))
                + "  covered " + "".join("✓" if row[f"{k}_covered"] else "✗" for k in NAMES) + f"  {seconds:.0f} s")

    if cfg.references:
        import time

        with ctx.timer("true surfaces"):
            tic = time.perf_counter()
            study = make_phantom(base.replace(scanner={"noise": False}))
            res, u = _true_surface_fit(fcfg, study)
            record("true surfaces", -1, dict(zip(NAMES, res.theta.tolist())), u.ci95, time.perf_counter() - tic)
        with ctx.timer("noise-free images"):
            tic = time.perf_counter()
            s = run_fit(fcfg.model_copy(update={"study": fcfg.study.model_copy(
                update={"phantom": base.replace(scanner={"noise": False}).model_dump(mode="json")})}), log=None)
            record("noise-free images", -1, s["estimate"], s["ci95"], s["seconds"], {"inflation": s["uncertainty"]["inflation"]})
    for k in ctx.progress(range(cfg.seeds), desc="seeds", unit="fit"):
        seed = cfg.seed + 1 + k
        study_cfg = base.replace(seed=seed).model_dump(mode="json")
        s = run_fit(fcfg.model_copy(update={"study": fcfg.study.model_copy(update={"phantom": study_cfg})}), log=None)
        record("noisy", seed, s["estimate"], s["ci95"], s["seconds"],
               {"inflation": s["uncertainty"]["inflation"], "loss": s["loss"], "reason": s["reason"]})
    ctx.table("fits", rows)
    noisy = [r for r in rows if r["kind"] == "noisy"]
    summary = []
    for j, k in enumerate(NAMES):
        e = np.log([r[k] for r in noisy]) - math.log(truth[j])
        summary.append({"parameter": k, "true": truth[j], "bias_log": float(e.mean()),
                        "relative_bias": float(math.exp(e.mean()) - 1), "rmse_log": float(np.sqrt(np.mean(e**2))),
                        "sd_log": float(e.std(ddof=1)) if len(e) > 1 else float("nan"),
                        "coverage": float(np.mean([r[f"{k}_covered"] for r in noisy])),
                        "median_halfwidth_log": float(np.median([0.5 * math.log(r[f"{k}_hi"] / r[f"{k}_lo"])
                                                                for r in noisy]))})
        ctx.log(f"{k}: relative bias {100 * summary[-1]['relative_bias']:+.1f} %, RMSE(log) {summary[-1]['rmse_log']:.3f}, "
                f"coverage {100 * summary[-1]['coverage']:.0f} %")
    ctx.table("summary", summary)
    ctx.save("truth", truth)
    with ctx.figure("coverage", 1, 4, figsize=(14, 3.8)) as (fig, axes):
        coverage_axes(axes.ravel(), rows, truth)
    return {"summary": summary}


def coverage_axes(axes, rows, truth) -> None:
    """Estimate / truth with its 95 % interval for every fit, one panel per parameter (log scale)."""
    colours = {"noisy": "tab:blue", "true surfaces": "tab:green", "noise-free images": "tab:orange"}
    for j, (k, a) in enumerate(zip(NAMES, axes)):
        for i, r in enumerate(rows):
            est, lo, hi = (float(r[c]) / truth[j] for c in (k, f"{k}_lo", f"{k}_hi"))
            a.errorbar(i, est, yerr=[[est - lo], [hi - est]], fmt="o", color=colours[r["kind"]], ms=4, capsize=2)
        a.axhline(1.0, color="k", lw=1)
        a.set_yscale("log")
        a.set_title(f"{k}: estimate / truth, 95 % interval", fontsize=10)
        a.set_xlabel("fit (green: true surfaces, orange: noise-free, blue: noise seeds)", fontsize=7)
