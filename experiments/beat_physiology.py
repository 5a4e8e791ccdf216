"""The built-in patient's beat as physiology: its pressure–volume loop, EF, wall thickening and what each parameter moves.

    python -m experiments.beat_physiology [--cells 12x6x2] [--order 2] [--frames 16] [--substeps 8] [--unloaded]
        [--out beat_physiology.json]

docs/identify.md ("The physiological beat").  The default phantom's heart (configs/phantom_default.toml:
its LV, θ, twitch, Windkessel and fibres) on ``identify.phantom.lv_mesh(CIRC, LONG, TRANS, order)``
through one beat of :class:`identify.observe.CycleModel`. Recorded per BDF2 step: the cavity
volume and pressure, the aortic pressure and the valve phase (``Trajectory.extra``); per gate: the
gate-mean cavity volume, and the wall thickness at mid-ventricle (the mean EPI − ENDO radius of
the nodes 23–47 mm below the base, in the heart frame). From them: EDV, ESV, EF, stroke volume,
peak pressures, the phases' durations, systolic wall thickening and the wall's volume change.
The sensitivity of the gated surfaces to each parameter: ``jax.jacfwd`` of the gate-mean
ENDO/EPI node positions in ``log`` (λ, μ, φ, ψ, T_max, R_p, C), as the RMS over nodes and gates
of the normal displacement per unit log [mm] — what the fit can see of each.  Writes one JSON
object and a figure (PV loop; pressures and volume over the beat) beside it.

``--unloaded``: the beat starts from the wall's stress-free reference under the phantom's EDP
(``CycleSpec(unloaded=True)``); the JSON then adds how far that reference lies from the mesh
(``reference_mm``), what unloading costs (``unload_s``) and how far the gated surfaces of the
unloaded beat lie from the stress-free-mesh beat's (``stress_free_difference_mm``, with its EF).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from pydantic import Field

from heartfem.app.runner import ExperimentConfig

from ._cli import output_file, parser, run_options

NUISANCES = ("t_max", "R_p", "C")


class Config(ExperimentConfig):
    """``cells``: ``CIRCxLONGxTRANS`` of the structured LV; ``order`` 1 or 2; ``frames``, ``substeps``:
    gates per beat and BDF2 steps per gate (the phantom's 16 and 8 by default); ``sensitivity``:
    also the jacfwd of the gated surfaces; ``unloaded``: the beat from the unloaded reference (and
    its difference from the stress-free-mesh beat); ``out``: the JSON file."""

    cells: str = "12x6x2"
    order: int = Field(2, ge=1, le=2)
    frames: int = Field(16, ge=2)
    substeps: int = Field(8, ge=1)
    sensitivity: bool = True
    unloaded: bool = False
    out: str | None = None


def parse_cells(text: str) -> tuple[int, int, int]:
    """``"12x6x2"`` → (12, 6, 2) (ValueError naming the text)."""
    try:
        c, n, t = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"cells: {text!r} is not CIRCxLONGxTRANS, e.g. 12x6x2") from None
    if min(c, n, t) < 1:
        raise ValueError(f"cells: {text!r} needs positive counts")
    return c, n, t


def run(cfg: Config, ctx) -> dict:
    from heartfem.app.schema import x64

    with x64(True):  # identify's beat runs in float64; the caller's mode is restored after
        out = _beat(cfg, ctx)
    path = Path(output_file(ctx, cfg.out, "beat_physiology.json"))
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    _figure(out, path.with_suffix(".png"))
    return {k: out[k] for k in ("EF", "EDV_ml", "ESV_ml", "p_max_mmhg", "thickening")}


def _beat(cfg: Config, ctx) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import heartfem as hf
    from heartfem import circulation as circ
    from identify.config import PhantomConfig
    from identify.observe import CycleModel, CycleSpec
    from identify.phantom import lv_mesh

    ph = PhantomConfig()
    g, m, cy = ph.geometry, ph.material, ph.cycle
    c, n, t = parse_cells(cfg.cells)
    mesh = lv_mesh(g.endo, g.epi, g.base_z, c, n, t, order=cfg.order)
    spec = CycleSpec(frames=cfg.frames, rr=cy.rr, substeps=cfg.substeps, density=cy.density, dynamics=cy.dynamics,
                     base=cy.base, tol=1e-9, **{**cy.beat(), "unloaded": cfg.unloaded})
    model = CycleModel(mesh, spec)
    theta = hf.Params(m.lam, m.mu, m.phi, m.psi)
    extra, X = {}, None
    if cfg.unloaded:
        tic = time.perf_counter()
        X = np.asarray(model.reference(theta))
        d = np.linalg.norm(X - mesh.points, axis=1)
        extra = {"reference_mm": {"max": float(d.max()), "rms": float(np.sqrt(np.mean(d**2)))},
                 "unload_s": time.perf_counter() - tic, "edp_mmhg": spec.edp / circ.MMHG}
    tic = time.perf_counter()
    res = model.run(theta, reference=X)  # the reference above, not solved again
    model.check(res)
    seconds = time.perf_counter() - tic
    rec = res.extra
    times = np.asarray(res.t)
    V = np.asarray(rec.V) / 1000.0
    p = np.asarray(rec.p) / circ.MMHG
    pa = np.asarray(rec.p_art) / circ.MMHG
    phase = np.asarray(rec.phase)
    x = np.asarray(model.frames_of(res.x))  # (F, N, 3) gate means
    Vg = np.asarray(model.frames_of(jnp.asarray(V)))
    wall = np.array([hf.TetMesh(xf, mesh.tets).total_volume() for xf in np.asarray(res.x)])
    z = mesh.points[:, 2]
    mid = np.abs(z - (g.base_z - 35.0)) < 12.0  # mid-ventricle, 23–47 mm below the base

    def thickness(xf):
        r = np.hypot(xf[:, 0], xf[:, 1])
        sel = lambda name: np.intersect1d(mesh.node_set(name), np.flatnonzero(mid))  # noqa: E731
        return float(r[sel("EPI")].mean() - r[sel("ENDO")].mean())

    es = int(np.argmin(Vg))
    durations = {circ.PHASES[k]: float(np.sum(phase[1:] == k) * spec.dt) for k in range(4)}
    out = {
        "mesh": {"cells": [c, n, t], "order": cfg.order, "tets": mesh.n_tets, "nodes": mesh.n_nodes},
        "spec": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(spec).items() if k != "waveform"},
        "theta": list(map(float, theta)),
        "EDV_ml": float(V[0]), "ESV_ml": float(V.min()), "SV_ml": float(V[0] - V.min()),
        "EF": float((V[0] - V.min()) / V[0]),
        "EF_gated": float((Vg.max() - Vg.min()) / Vg.max()),
        "p_max_mmhg": float(p.max()), "p_art_range_mmhg": [float(pa.min()), float(pa.max())],
        "t_p_max_s": float(times[int(np.argmax(p))]), "t_es_s": float(times[int(np.argmin(V))]),
        "phase_seconds": durations,
        "loop_closes_ml": float(V[-1] - V[0]),
        "thickening": thickness(x[es]) / thickness(np.asarray(mesh.points)) - 1.0,
        "wall_volume_change": float((wall.max() - wall.min()) / wall[0]),
        "newton_max": int(np.asarray(res.iterations).max()),
        "cycle_s": seconds,
        "unloaded": cfg.unloaded, **extra,
        "series": {"t_s": times.tolist(), "V_ml": V.tolist(), "p_mmhg": p.tolist(), "p_art_mmhg": pa.tolist(),
                   "phase": phase.tolist(), "V_gate_ml": Vg.tolist()},
    }
    ctx.log(f"{mesh.n_tets} tets: EDV {out['EDV_ml']:.1f} mL, ESV {out['ESV_ml']:.1f} mL, EF {out['EF']:.3f}, "
            f"p_max {out['p_max_mmhg']:.0f} mmHg, thickening {100 * out['thickening']:.0f} %, {seconds:.0f} s")
    if cfg.unloaded:  # the same beat on the mesh taken as stress-free
        free = CycleModel(mesh, dataclasses.replace(spec, unloaded=False))
        rf = free.run(theta)
        free.check(rf)
        nodes = np.concatenate([model.endo_nodes, model.epi_nodes])
        dx = np.linalg.norm(np.asarray(free.frames_of(rf.x))[:, nodes] - x[:, nodes], axis=-1)
        Vf = np.asarray(rf.extra.V) / 1000.0
        out["stress_free_difference_mm"] = {"max": float(dx.max()), "rms": float(np.sqrt(np.mean(dx**2))),
                                            "EF_stress_free": float((Vf[0] - Vf.min()) / Vf[0])}
        ctx.log(f"unloaded reference {out['reference_mm']['max']:.3f} mm from the mesh (max); gated surfaces "
                f"{out['stress_free_difference_mm']['rms']:.3f} mm rms from the stress-free beat's")
    if cfg.sensitivity:
        names = ("lam", "mu", "phi", "psi") + NUISANCES
        z0 = jnp.log(jnp.asarray([*theta, *spec.nuisance]))
        nodes = np.concatenate([model.endo_nodes, model.epi_nodes])
        normals = _node_normals(mesh, nodes)

        def surf(zv):
            th = jnp.exp(zv)
            return model.positions(hf.Params(*th[:4]), tuple(th[4:]))[:, nodes]

        tic = time.perf_counter()
        J = np.asarray(jax.jacfwd(surf)(z0))  # (F, P, 3, 7)
        dn = np.einsum("fpdk,pd->fpk", J, normals)
        out["sensitivity_mm"] = {k: float(np.sqrt(np.mean(dn[..., j] ** 2))) for j, k in enumerate(names)}
        out["sensitivity_s"] = time.perf_counter() - tic
        ctx.log("sensitivity of the gated surfaces [mm per unit log]: "
                + ", ".join(f"{k} {v:.3f}" for k, v in out["sensitivity_mm"].items()))
    return out


def _node_normals(mesh, nodes):
    """Unit outward rest normals at ``nodes`` (area-weighted over the ENDO and EPI faces; ENDO's
    point into the cavity, i.e. out of the wall)."""
    import numpy as np

    n = np.zeros((mesh.n_nodes, 3))
    for name in ("ENDO", "EPI"):
        f = np.asarray(mesh.face_set(name))[:, :3]
        P = mesh.points[f]
        a = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        for k in range(3):
            np.add.at(n, f[:, k], a)
    for name in ("ENDO", "EPI"):  # mid-edge nodes of quadratic faces: the mean of their edge's ends
        f = np.asarray(mesh.face_set(name))
        if f.shape[1] == 6:
            for mid, (i, j) in zip((3, 4, 5), ((0, 1), (1, 2), (2, 0))):
                n[f[:, mid]] = n[f[:, i]] + n[f[:, j]]
    v = n[nodes]
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)


def _figure(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = out["series"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(s["V_ml"], s["p_mmhg"], "-", color="tab:red")
    a.set_xlabel("cavity volume [mL]")
    gauge = "" if out.get("unloaded") else " above EDP"  # the unloaded beat's pressures are absolute
    a.set_ylabel(f"cavity pressure{gauge} [mmHg]")
    a.set_title(f"pressure–volume loop: EF {100 * out['EF']:.0f} %, SV {out['SV_ml']:.0f} mL", fontsize=10)
    b.plot(s["t_s"], s["p_mmhg"], label="cavity")
    b.plot(s["t_s"], s["p_art_mmhg"], label="aorta")
    b.set_xlabel("time after the R wave [s]")
    b.set_ylabel(f"pressure{gauge} [mmHg]")
    b2 = b.twinx()
    b2.plot(s["t_s"], s["V_ml"], color="tab:gray", lw=1, label="volume")
    b2.set_ylabel("cavity volume [mL]")
    b.legend(loc="upper right", fontsize=8)
    b.set_title(f"thickening {100 * out['thickening']:.0f} %, {out['mesh']['tets']} tets", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--cells", default="12x6x2")
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--substeps", type=int, default=8)
    ap.add_argument("--no-sensitivity", action="store_true")
    ap.add_argument("--unloaded", action="store_true")
    ap.add_argument("--out", default="beat_physiology.json")
    args = ap.parse_args(argv)
    run_options("beat_physiology", {"cells": args.cells, "order": args.order, "frames": args.frames,
                                    "substeps": args.substeps, "sensitivity": not args.no_sensitivity,
                                    "unloaded": args.unloaded, "out": args.out}, outputs=Path(args.out).parent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
