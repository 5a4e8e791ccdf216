"""Multiresolution study (issue 5, item 6): what an EFG patch buys near a tool, and at what cost.

A sphere indents the top of a clamped block (``configs/multiresolution.toml``) along a smoothstep
push and a hold.

    python -m experiments.multiresolution [configs/multiresolution.toml] [--out results/multiresolution]

Variants: coarse FE; coarse FE + EFG patch at each particle spacing; uniformly refined FE at the
same spacings; reference = the finest uniform mesh.  For each: the displacement error at the
coarse nodes near the contact (RMS over the saved frames of the push and hold, relative to the
reference's RMS; nested column meshes share those nodes; under a patch the FE nodes take the
particles' field back through :func:`heartfem.efg.release`), the RMS error of the tool's reaction
force over the same frames (and at the end), the Δt limit, and wall time per simulated second
(median of repeats, after compilation).
Writes ``multiresolution.csv``, ``multiresolution.json`` and ``multiresolution.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
import tomllib
from pathlib import Path

import jax
import numpy as np

import heartfem as hf
from heartfem import efg

ROOT = Path(__file__).resolve().parent.parent


def tool_path(t):
    """Key times and centres of the tool: ``ramp_points`` > 0 replaces the first segment by a
    smoothstep ``3s² − 2s³`` (zero velocity at both ends, so the push excites little ringing)."""
    times, centers = np.asarray(t["times"], float), np.asarray(t["centers"], float)
    k = int(t.get("ramp_points", 0))
    if k > 0:
        s = np.linspace(0.0, 1.0, k + 1)
        ramp_t = times[0] + s * (times[1] - times[0])
        ramp_c = centers[0] + (3 * s**2 - 2 * s**3)[:, None] * (centers[1] - centers[0])
        times, centers = np.concatenate([ramp_t, times[2:]]), np.concatenate([ramp_c, centers[2:]])
    return tuple(times.tolist()), tuple(map(tuple, centers.tolist()))


def _scene(mesh, cfg, refinement=None, centre=None):
    t = cfg["tool"]
    times, centers = tool_path(t)
    tool = hf.SphereTool(radius=t["radius"], stiffness=t["stiffness"], times=times, centers=centers)
    return hf.Scene(mesh, (hf.FixedNodes("bottom"), tool), density=cfg["material"]["density"], damping=True,
                    dtype="float64", refinement=refinement, refinement_centre=centre)


def run_variant(label, mesh, cfg, refinement=None, centre=None, repeats=None):
    print(f"running {label} ...", flush=True)
    st, m = cfg["study"], cfg["material"]
    th = hf.Params(m["lam"], m["mu"], m["phi"], m["psi"])
    centre = (centre if centre is not None else st["patch_centre"]) if refinement else None
    model = _scene(mesh, cfg, refinement, centre).compile(st["integrator"])
    limit, courant, stable = model.dt_limit(th)[:3]
    t_end = float(cfg["tool"]["times"][-1])
    dt0 = st["dt_fraction"] * limit
    frames = int(st.get("frames", 10))
    n = int(np.ceil(t_end / dt0 / frames)) * frames
    dt = t_end / n
    run = lambda: hf.simulate(model, model.initial_state(), th, dt, n, n // frames)  # noqa: E731
    traj = jax.block_until_ready(run())
    times = []
    for _ in range(st["repeats"] if repeats is None else repeats):
        tic = time.perf_counter()
        jax.block_until_ready(run())
        times.append(time.perf_counter() - tic)
    traj.raise_if_bad(dt)
    # tool reaction −Σ f_tool at every saved frame (the FixedNodes effect adds no force)
    f_tool = jax.vmap(model.external_force)(traj.x, traj.v, traj.t)
    reaction = -np.asarray(f_tool.sum(axis=1))
    xs = traj.x
    if model.patch is not None:  # FE nodes under the patch take the particles' field (MLS at rest)
        xs = jax.vmap(lambda x, v: efg.release(hf.State(x, v), model.patch).x)(traj.x, traj.v)
    x_fe = np.asarray(xs)[:, : mesh.n_nodes]
    return {
        "label": label, "n_tets": int(mesh.n_tets), "n_particles": int(model.patch.n_particles) if model.patch else 0,
        "dofs": int(3 * (np.asarray(model.disc.active).sum() if model.disc.active is not None else mesh.n_nodes)),
        "dt": dt, "dt_limit": limit, "courant_dt": courant, "stable_dt": stable, "steps": n,
        "omega_elastic": model.omega_max(th), "omega_penalty": model.penalty_omega(),
        "wall_per_sim_second": float(np.median(times)) / t_end, "reaction_z": float(reaction[-1, 2]),
        "_x": x_fe, "_X": np.asarray(mesh.points), "_F": reaction[1:, 2], "_t": np.asarray(traj.t),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "multiresolution.toml"))
    ap.add_argument("--out", default="results/multiresolution")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    cfg = tomllib.loads(Path(args.config).read_text())
    st = cfg["study"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = tuple(st.get("size", (1.0, 1.0, 4.0)))
    coarse = hf.shapes.column(st["coarse_n"], size)
    rows = [run_variant("coarse FE", coarse, cfg)]
    for h in st["spacings"]:
        ref = efg.Refinement(radius=st["patch_radius"], spacing=h, lumping=st.get("lumping", "hrz"),
                             subdivisions=st.get("subdivisions", 1), gauss=st.get("gauss", 1),
                             d_max=st.get("d_max", 2.2), node_support=st.get("node_support"),
                             lattice_offset=st.get("lattice_offset", 0.5))
        for centre in st.get("patch_centres", [st["patch_centre"]]):
            tag = f" @z={centre[2]:g}" if "patch_centres" in st else ""
            rows.append(run_variant(f"coarse FE + EFG h={h:g}{tag}", coarse, cfg, ref, centre))
        rows.append(run_variant(f"uniform FE h={h:g}", hf.shapes.column(int(round(1 / h)), size), cfg))
    ref_row = run_variant("reference FE", hf.shapes.column(st["reference_n"], size), cfg, repeats=1)
    # probes: coarse nodes near the contact; nested meshes contain them
    c = np.asarray(cfg["tool"]["centers"][-1])
    Xc = coarse.points
    probes = Xc[np.linalg.norm(Xc - c, axis=1) < st["probe_radius"]]

    def at_probes(r):  # (frames, probes, 3) displacements, frame 0 (rest) dropped
        idx = [int(np.argmin(np.linalg.norm(r["_X"] - p, axis=1))) for p in probes]
        assert np.allclose(r["_X"][idx], probes)
        assert np.allclose(r["_t"], ref_row["_t"])  # every variant saves at the same times
        return r["_x"][1:, idx] - probes[None]

    # errors over the whole push and hold (RMS over saved frames and probes), relative to the RMS
    # of the reference: a single end-of-run snapshot of a lightly damped column measures the phase
    # of its ringing as much as the resolution near the contact
    u_ref = at_probes(ref_row)
    scale = np.sqrt((u_ref**2).sum(axis=-1).mean())
    F_scale = np.sqrt((ref_row["_F"] ** 2).mean())
    table = []
    for r in rows + [ref_row]:
        e = np.sqrt(((at_probes(r) - u_ref) ** 2).sum(axis=-1).mean()) / scale
        r2 = {k: v for k, v in r.items() if not k.startswith("_")}
        r2["disp_error_near_contact"] = float(e)
        r2["reaction_error"] = float(np.sqrt(((r["_F"] - ref_row["_F"]) ** 2).mean()) / F_scale)
        r2["reaction_end_error"] = abs(r["reaction_z"] - ref_row["reaction_z"]) / abs(ref_row["reaction_z"])
        table.append(r2)
        print(f"{r2['label']:26s} tets={r2['n_tets']:6d} particles={r2['n_particles']:4d} dt={r2['dt']:.3g} "
              f"err_u={e:.3g} err_F={r2['reaction_error']:.3g} wall/sim-s={r2['wall_per_sim_second']:.3g}",
              flush=True)
    with open(out / "multiresolution.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    (out / "multiresolution.json").write_text(json.dumps(table, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, title in ((axes[0], "disp_error_near_contact", "displacement error near contact"),
                           (axes[1], "reaction_error", "tool reaction force error")):
        for r in table[:-1]:
            marker = "o" if "EFG" in r["label"] else ("s" if "uniform" in r["label"] else "^")
            ax.loglog(r["wall_per_sim_second"], max(r[key], 1e-6), marker, label=r["label"])
        ax.set_xlabel("wall seconds per simulated second")
        ax.set_ylabel("relative error vs finest uniform FE")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "multiresolution.png", dpi=120)


if __name__ == "__main__":
    main()
