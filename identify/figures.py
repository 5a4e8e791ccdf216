"""One figure per study: mid-ventricular slices with the reconstructed contours, and the
cavity-volume curve over the cycle (matplotlib, Agg backend).

Rows: end-diastole (the frame of largest reconstructed cavity) and end-systole (smallest).
Columns: short axis at mid-ventricle, horizontal long axis (e1, e3), vertical long axis (e2, e3),
counts in grey with ENDO (red) and EPI (cyan) contours — the true surfaces dashed when the study
has a ground truth — and, on the right, the cavity volume [mL] per frame, reconstructed and true.
"""

from __future__ import annotations

import numpy as np

__all__ = ["study_figure", "slice_image", "surface_section", "loss_figure", "fit_figure"]


def slice_image(study, frame: int, origin, u, v, half: float = 70.0, step: float = 1.0):
    """Counts on the plane ``origin + a u + b v`` (a, b ∈ [−half, half] mm) by trilinear sampling."""
    from scipy.ndimage import map_coordinates

    a = np.arange(-half, half + 1e-9, step)
    A, B = np.meshgrid(a, a, indexing="xy")
    pts = origin + A[..., None] * u + B[..., None] * v
    idx = study.grid.to_index(pts.reshape(-1, 3)).T
    img = map_coordinates(np.asarray(study.images[frame], float), idx, order=1, mode="constant", cval=0.0)
    return img.reshape(A.shape), (-half, half, -half, half)


def surface_section(vertices, triangles, origin, u, v) -> np.ndarray:
    """Segments (S, 2, 2) in plane coordinates (a, b) where the triangle surface crosses the plane
    through ``origin`` spanned by the orthonormal ``u``, ``v``."""
    n = np.cross(u, v)
    P = np.asarray(vertices)[np.asarray(triangles)]  # (T, 3, 3)
    d = (P - origin) @ n  # (T, 3)
    segs = []
    for k0, k1, k2 in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        # vertex k0 alone on its side: the two crossings are on edges k0-k1 and k0-k2
        alone = (np.sign(d[:, k0]) != np.sign(d[:, k1])) & (np.sign(d[:, k0]) != np.sign(d[:, k2])) & (d[:, k0] != 0)
        if not alone.any():
            continue
        t1 = d[alone, k0] / (d[alone, k0] - d[alone, k1])
        t2 = d[alone, k0] / (d[alone, k0] - d[alone, k2])
        p1 = P[alone, k0] + t1[:, None] * (P[alone, k1] - P[alone, k0])
        p2 = P[alone, k0] + t2[:, None] * (P[alone, k2] - P[alone, k0])
        for p in (p1, p2):
            p -= origin
        segs.append(np.stack([np.stack([p1 @ u, p1 @ v], -1), np.stack([p2 @ u, p2 @ v], -1)], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def study_figure(study, rec, path, metrics: dict | None = None, title: str | None = None) -> None:
    """Write the study figure (module docstring) to ``path`` (png, pdf, svg, ...)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    ax = rec.axis
    frames = list(rec.settings.get("frames", range(len(rec.frames))))
    vols = rec.cavity_volumes
    ed, es = int(np.argmax(vols)), int(np.argmin(vols))
    truth = study.truth
    # mid-ventricle: halfway between the apex (lowest endo point) and the base plane
    fs0 = rec.frames[ed]
    zeta = ax.to_local(fs0.epi.vertices)[:, 2]
    z_mid = 0.5 * (zeta.min() + ax.to_local(fs0.base_point[None])[0, 2])
    centre = ax.center + z_mid * ax.e3
    planes = [("short axis", centre, ax.e1, ax.e2), ("horizontal long axis", ax.center, ax.e1, ax.e3),
              ("vertical long axis", ax.center, ax.e2, ax.e3)]
    fig = plt.figure(figsize=(15, 8.2))
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 1.25])
    for row, k in enumerate((ed, es)):
        f = frames[k]
        fsk = rec.frames[k]
        vmax = float(np.percentile(study.images[f], 99.9))
        for col, (name, o, u, v) in enumerate(planes):
            a = fig.add_subplot(gs[row, col])
            img, ext = slice_image(study, f, o, u, v)
            a.imshow(img, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=vmax)
            for surf, colour in ((fsk.endo, "tab:red"), (fsk.epi, "tab:cyan")):
                a.add_collection(LineCollection(surface_section(surf.vertices, surf.triangles, o, u, v),
                                                colors=colour, linewidths=1.2))
            if truth is not None:
                for nm, colour in (("ENDO", "tab:red"), ("EPI", "tab:cyan")):
                    V, T = truth.surface(nm, f)
                    a.add_collection(LineCollection(surface_section(V, T, o, u, v), colors=colour,
                                                    linewidths=0.8, linestyles="dashed", alpha=0.8))
            a.set_xticks([])
            a.set_yticks([])
            a.set_title(f"{'ED' if row == 0 else 'ES'} (frame {f}) · {name}", fontsize=9)
    a = fig.add_subplot(gs[:, 3])
    t = np.asarray(rec.frame_times)
    a.plot(t, vols / 1000.0, "o-", color="tab:red", label="reconstructed")
    if truth is not None:
        a.plot(t, truth.cavity_volumes()[frames] / 1000.0, "s--", color="k", label="true")
    a.set_xlabel("time after the R wave [s]")
    a.set_ylabel("cavity volume [mL]")
    a.grid(alpha=0.3)
    a.legend()
    if metrics:
        text = (f"mean surface distance {metrics['mean_distance']:.2f} mm "
                f"({metrics['mean_distance_voxels']:.2f} voxels)\n"
                f"cavity error max {100 * metrics['max_abs_cavity_error']:.1f} %\n"
                f"EF true {100 * metrics['ef_true']:.1f} %, reconstructed {100 * metrics['ef_rec']:.1f} %")
        a.set_title(text, fontsize=8.5, loc="left")
    fig.suptitle(title or f"{study.source} — solid: reconstructed, dashed: true", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def loss_figure(summary: dict, path) -> None:
    """Loss ½‖r‖² [mm²] against iteration for every start of a fit (the winner bold)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, a = plt.subplots(figsize=(6, 4))
    for k, run in enumerate(summary.get("runs_history") or [summary["loss_history"]]):
        a.semilogy(np.arange(len(run)), run, "o-", lw=1.0, ms=3, label=f"start {k}")
    a.semilogy(np.arange(len(summary["loss_history"])), summary["loss_history"], "k-", lw=2.2, label="best")
    a.set_xlabel("iteration")
    a.set_ylabel("loss ½‖r‖² [mm²]")
    a.grid(alpha=0.3, which="both")
    a.legend(fontsize=8)
    a.set_title(f"{summary.get('name', '')}: {summary.get('method', '')} ({summary.get('reason', '')})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fit_figure(rec, axis, model, x, obs, path, title: str | None = None) -> None:
    """Observed (solid) against fitted (dashed) ENDO/EPI per frame, on the long-axis plane
    (e1, e3) of the heart frame; ``x (F, N, 3)`` fitted positions in that frame."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    frames = list(obs.frames)
    recf = list(rec.settings.get("frames", range(len(rec.frames))))
    n = len(frames)
    cols = min(n, 5)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.3 * rows), squeeze=False)
    o, u, v = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    m = model.mesh
    for k, g in enumerate(frames):
        a = axes[k // cols, k % cols]
        fs = rec.frames[recf.index(g)]
        for surf, colour in ((fs.endo, "tab:red"), (fs.epi, "tab:cyan")):
            a.add_collection(LineCollection(surface_section(axis.to_local(surf.vertices), surf.triangles, o, u, v),
                                            colors=colour, linewidths=1.3))
        for nm, colour in (("ENDO", "darkred"), ("EPI", "teal")):
            a.add_collection(LineCollection(surface_section(x[g], m.face_set(nm), o, u, v), colors=colour,
                                            linewidths=1.0, linestyles="dashed"))
        pts = axis.to_local(fs.epi.vertices)
        a.set_xlim(pts[:, 0].min() - 5, pts[:, 0].max() + 5)
        a.set_ylim(pts[:, 2].min() - 5, pts[:, 2].max() + 5)
        a.set_aspect("equal")
        a.set_xticks([])
        a.set_yticks([])
        a.set_title(f"frame {g}", fontsize=9)
    for k in range(n, rows * cols):
        axes[k // cols, k % cols].axis("off")
    fig.suptitle(title and f"{title}: observed (solid) and fitted (dashed) surfaces, long-axis section"
                 or "observed (solid) and fitted (dashed) surfaces", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
