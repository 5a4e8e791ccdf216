"""``identify view RESULTS_DIR``: a fit's results in the browser — the observed and fitted surfaces
of every gate in 3D, the counts as slices with both contours, and θ with its intervals.

    identify view RESULTS_DIR [--host 127.0.0.1] [--port 8080] [--duration S]

It reads the folder ``identify fit --out DIR`` writes (:mod:`identify.job`), nothing else:

* ``summary.json`` — θ = (λ, μ, φ, ψ), the 95 % intervals, the truth of a synthetic patient;
* ``fitted.h5`` — the wall mesh (world frame, mm) and its positions at every gate for the fitted θ;
* ``observed.h5`` — the ENDO/EPI surfaces reconstructed from the counts at every gate (what the
  fit was fitted to; :func:`identify.formats.write_surfaces`);
* ``study.h5`` — the counts themselves (:func:`identify.formats.write_study`, without the truth).

The last three are written only with ``[output] trajectory = true`` (the default); a folder that
lacks one is refused with a message naming the file (exit 2, no traceback), before anything is
served.

The page (viser, as ``heartfem view``: :func:`heartfem.app.view.start_server`): the fitted wall
(shaded, red) and the observed surfaces (wireframes: ENDO green, EPI blue), a gate slider and a
Play checkbox; three orthogonal slices of the counts through the heart — the short-axis plane
(normal e₃, the LV axis apex → base) and the two long-axis planes (normals e₁, e₂) — as images in
the panel with the observed (green/blue) and fitted (red) contours, and as textured planes in the
3D scene; the table of θ (true value, estimate, 95 % interval) and the fit's statements.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import numpy as np

from heartfem.app.view import (ViewError, add_server_arguments, check_server_arguments, require_viser, start_server,
                               wait_until_stopped, warn_if_exposed)

__all__ = ["FitResults", "ResultsApp", "ResultsError", "plane_contours", "theta_table", "serve", "add_view_parser"]

#: what the view reads from a results folder, and what writes it
NEEDED = (
    ("summary.json", "the fit's summary"),
    ("fitted.h5", "the fitted trajectory, written when [output] trajectory = true"),
    ("observed.h5", "the observed surfaces of every gate, written with the trajectory"),
    ("study.h5", "the counts, written with the trajectory"),
)


class ResultsError(ViewError):
    """A results folder the view cannot show (it names the file and what is wrong)."""


# ------------------------------------------------------------------------------ the folder
@dataclasses.dataclass
class FitResults:
    """A results folder read whole: ``summary`` (summary.json), the fitted wall ``mesh`` (world
    frame, mm) with its positions ``x (F, N, 3)`` at the gate ``times (F,)`` [s], the ``observed``
    :class:`~identify.surfaces.Reconstruction` and the ``study`` (counts ``(F, X, Y, Z)``)."""

    folder: Path
    summary: dict
    mesh: object
    x: np.ndarray
    times: np.ndarray
    observed: object
    study: object

    @classmethod
    def load(cls, folder) -> "FitResults":
        from heartfem.io import read_hdf5

        from .formats import read_study, read_surfaces

        folder = Path(folder)
        if not folder.is_dir():
            raise ResultsError(f"{folder}: no such results folder (identify fit --out {folder} writes one)")
        for name, what in NEEDED:
            if not (folder / name).is_file():
                raise ResultsError(f"{folder / name}: missing — {what}; rerun identify fit --out {folder} "
                                   "--overwrite (with [output] trajectory = true)")
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ResultsError(f"{folder / 'summary.json'}: not a JSON summary ({exc})") from None
        missing = [k for k in ("estimate", "ci95") if k not in summary]
        if missing:
            raise ResultsError(f"{folder / 'summary.json'}: no {', '.join(missing)} (not an identify fit summary)")
        try:
            rec = read_hdf5(folder / "fitted.h5")
        except (KeyError, ValueError) as exc:
            raise ResultsError(f"{folder / 'fitted.h5'}: not a fitted trajectory ({exc})") from None
        observed = read_surfaces(folder / "observed.h5")  # StudyError names the file and dataset
        study = read_study(folder / "study.h5")
        x, times = np.asarray(rec.traj.x, np.float64), np.asarray(rec.traj.t, np.float64)
        gates = {"fitted.h5": len(x), "observed.h5": len(observed.frames), "study.h5": study.images.shape[0]}
        if len(set(gates.values())) != 1:
            raise ResultsError(f"{folder}: the files hold different numbers of gates: "
                               + ", ".join(f"{k} {v}" for k, v in gates.items()))
        return cls(folder, summary, rec.mesh, x, times, observed, study)

    @property
    def n_gates(self) -> int:
        return len(self.x)

    def fitted_faces(self, name: str | None = None) -> np.ndarray:
        """``(M, 3)`` triangles of the fitted wall: its face set ``name`` (ENDO, EPI), or its whole
        boundary."""
        if name is not None and name in self.mesh.face_sets:
            return np.asarray(self.mesh.face_sets[name], np.int64).reshape(-1, 3)
        return np.asarray(self.mesh.boundary_faces(), np.int64)


def theta_table(summary: dict) -> str:
    """The markdown table of θ: true value (a synthetic patient's), estimate, 95 % interval."""
    from .fit import NAMES, SYMBOLS

    true = summary.get("true")
    rows = ["| | true | estimate | 95 % interval |", "|---|---|---|---|"]
    def finite(q):
        return q is not None and np.isfinite(q)  # summary.json writes ±inf as null

    for k in NAMES:
        lo, hi = summary["ci95"][k]
        ci = "not identified" if not finite(lo) else f"[{lo:.4g}, {hi:.4g}]" if finite(hi) else f"[{lo:.4g}, ∞)"
        t = f"{true[k]:.4g}" if true else "—"
        rows.append(f"| {SYMBOLS[k]} | {t} | **{summary['estimate'][k]:.4g}** | {ci} |")
    return "\n".join(rows)


# ------------------------------------------------------------------------------ slices
def plane_contours(vertices, triangles, origin, normal, u, v) -> np.ndarray:
    """Where a triangle surface crosses the plane through ``origin`` with unit ``normal``:
    ``(K, 2, 2)`` segments in the plane's coordinates ``(p − origin)·u``, ``(p − origin)·v``
    (one per crossing triangle; vertices on the plane count as just above it)."""
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    s = (V - origin) @ normal
    s = np.where(s == 0.0, 1e-12, s)
    S = s[T]
    cut = T[(S.min(axis=1) < 0) & (S.max(axis=1) > 0)]
    if cut.size == 0:
        return np.zeros((0, 2, 2))
    Sc = s[cut]
    pts = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        sa, sb = Sc[:, a], Sc[:, b]
        cross = sa * sb < 0
        f = np.where(cross, sa / np.where(cross, sa - sb, 1.0), 0.0)[:, None]
        pts.append((V[cut[:, a]] + f * (V[cut[:, b]] - V[cut[:, a]]), cross))
    # each crossing triangle has exactly two crossing edges: take them in edge order
    P = np.stack([p for p, _ in pts], axis=1)  # (K, 3, 3)
    C = np.stack([c for _, c in pts], axis=1)  # (K, 3)
    order = np.argsort(~C, axis=1, kind="stable")[:, :2]
    seg = np.take_along_axis(P, order[..., None], axis=1) - origin  # (K, 2, 3)
    return np.stack([seg @ u, seg @ v], axis=-1)


@dataclasses.dataclass(frozen=True)
class _Plane:
    name: str
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    half: float


def _planes(res: FitResults) -> list[_Plane]:
    """The short-axis and the two long-axis planes through the middle of the gate-0 epicardium."""
    ax = res.observed.axis
    e1, e2, e3 = (np.asarray(getattr(ax, k), np.float64) for k in ("e1", "e2", "e3"))
    epi = np.concatenate([np.asarray(f.epi.vertices) for f in res.observed.frames])
    lo, hi = epi.min(axis=0), epi.max(axis=0)
    c = 0.5 * (lo + hi)
    half = 0.6 * float(np.max(hi - lo))
    return [_Plane("short axis", c, e1, e2, e3, half), _Plane("long axis (e₁, e₃)", c, e1, e3, e2, half),
            _Plane("long axis (e₂, e₃)", c, e2, e3, e1, half)]


def _sample(res: FitResults, gate: int, plane: _Plane, n: int) -> np.ndarray:
    """``(n, n)`` counts on the plane: row 0 at +v (the image's top), column 0 at −u."""
    from scipy.ndimage import map_coordinates

    a = np.linspace(-plane.half, plane.half, n)
    U, V = np.meshgrid(a, a[::-1])
    pts = plane.origin + U[..., None] * plane.u + V[..., None] * plane.v
    idx = res.study.grid.to_index(pts.reshape(-1, 3))
    img = np.asarray(res.study.images[gate], np.float64)
    return map_coordinates(img, idx.T, order=1, mode="constant", cval=0.0).reshape(n, n)


def _colormap(a: np.ndarray, vmax: float) -> np.ndarray:
    """``(n, n, 3)`` uint8 of counts on matplotlib's 'magma' up to ``vmax``."""
    from matplotlib import colormaps

    return (colormaps["magma"](np.clip(a / max(vmax, 1e-12), 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


# ------------------------------------------------------------------------------ the app
_OBSERVED = {"ENDO": (60, 200, 90), "EPI": (70, 140, 255)}
_FITTED = (225, 80, 70)


class ResultsApp:
    """The browser view of a :class:`FitResults` (module docstring).  ``port`` 0: a free port
    (:attr:`port`, :attr:`url`); :meth:`set_gate` shows a gate; :meth:`stop` ends the play thread
    and the server."""

    def __init__(self, results: FitResults, host: str = "127.0.0.1", port: int = 8080, *, slice_pixels: int = 96,
                 play_rate: float = 4.0):
        self.results = res = results
        self.server, self.port, self.url = start_server(host, port)
        self.host = host
        self.gate = 0
        self.play_rate = float(play_rate)
        self._n = int(slice_pixels)
        self._planes = _planes(res)
        self._vmax = float(np.percentile(res.study.images, 99.9))
        self._panel_images: dict[int, np.ndarray] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._build_scene()
        self._build_panel()
        self._player = threading.Thread(target=self._play, name="identify-view-play", daemon=True)
        self._player.start()

    # -------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        res, sc = self.results, self.server.scene
        faces = res.fitted_faces()
        nodes = np.unique(faces)
        remap = np.full(res.mesh.n_nodes, -1, np.int64)
        remap[nodes] = np.arange(nodes.size)
        self._fitted_nodes, self._fitted_tris = nodes, remap[faces].astype(np.uint32)
        lo, hi = res.x.reshape(-1, 3).min(axis=0), res.x.reshape(-1, 3).max(axis=0)
        size, centre = float(np.linalg.norm(hi - lo)), 0.5 * (lo + hi)
        sc.set_up_direction(tuple(float(q) for q in res.observed.axis.e3))
        self._fitted = sc.add_mesh_simple("/fitted", res.x[0][nodes].astype(np.float32), self._fitted_tris,
                                          color=_FITTED, side="double", opacity=0.85)
        self._observed = {}
        for name, colour in _OBSERVED.items():
            surf = self._observed_surface(0, name)
            self._observed[name] = sc.add_mesh_simple(f"/observed/{name}", surf.vertices.astype(np.float32),
                                                      np.asarray(surf.triangles, np.uint32), color=colour,
                                                      wireframe=True)
        from viser import transforms

        self._slices3d = []
        for i, p in enumerate(self._planes):
            wxyz = transforms.SO3.from_matrix(np.column_stack([p.u, p.v, p.normal])).wxyz
            self._slices3d.append(sc.add_image(f"/slices/{i}", self._texture(0, p),
                                               2 * p.half, 2 * p.half, wxyz=wxyz, position=tuple(p.origin),
                                               visible=False, cast_shadow=False, receive_shadow=False))

        @self.server.on_client_connect
        def _(client) -> None:
            e1, e3 = (np.asarray(getattr(res.observed.axis, k)) for k in ("e1", "e3"))
            client.camera.position = tuple(centre + (0.8 * e1 + 0.3 * e3) * size)
            client.camera.look_at = tuple(centre)

    def _texture(self, gate: int, plane: _Plane) -> np.ndarray:
        """The counts on ``plane`` as the texture of its 3D image (viser draws row 0 at −v)."""
        return _colormap(_sample(self.results, gate, plane, self._n)[::-1], self._vmax)

    def _observed_surface(self, gate: int, name: str):
        fr = self.results.observed.frames[gate]
        return fr.endo if name == "ENDO" else fr.epi

    # -------------------------------------------------------------- panel
    def _build_panel(self) -> None:
        res, gui, s = self.results, self.server.gui, self.results.summary
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.add_markdown(f"**{s.get('name', res.folder.name)}** · study `{s.get('study', '?')}` · "
                         f"{res.n_gates} gates · {res.mesh.n_tets} tets  \n"
                         f"loss {s.get('loss', float('nan')):.4g} mm² · residual sd {s.get('sigma_mm', float('nan')):.3g}"
                         f" mm · {s.get('method', '?')} ({s.get('reason', '?')}, {s.get('iterations', '?')} iterations)")
        self._gate_slider = gui.add_slider("Gate", min=0, max=max(res.n_gates - 1, 1), step=1, initial_value=0,
                                           disabled=res.n_gates < 2)
        self._play_box = gui.add_checkbox("Play", False)
        self._gate_text = gui.add_markdown(self._gate_caption(0))
        self._show3d = gui.add_checkbox("Slices in 3D", False)
        self._image = gui.add_image(self._slice_panel(0), label="counts: observed (green ENDO, blue EPI), fitted (red)",
                                    format="png")
        with gui.add_folder("θ = (λ, μ, φ, ψ)"):
            self._table = gui.add_markdown(theta_table(s))
            gui.add_markdown("  \n".join(s.get("statements", ())))

        @self._gate_slider.on_update
        def _(_) -> None:
            self.set_gate(int(self._gate_slider.value))

        @self._show3d.on_update
        def _(_) -> None:
            for h in self._slices3d:
                h.visible = bool(self._show3d.value)

    def _gate_caption(self, g: int) -> str:
        t = self.results.times[g]
        return f"gate **{g}** of {self.results.n_gates} · t = {t:.3f} s"

    def _slice_panel(self, gate: int) -> np.ndarray:
        """``(H, W, 3)`` uint8: the three slices of ``gate`` side by side with both contours (cached)."""
        if gate in self._panel_images:
            return self._panel_images[gate]
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        res = self.results
        fig = Figure(figsize=(9.0, 3.3), dpi=80)
        canvas = FigureCanvasAgg(fig)
        x = res.x[gate]
        for i, p in enumerate(self._planes):
            ax = fig.add_subplot(1, 3, i + 1)
            ax.imshow(_sample(res, gate, p, self._n), cmap="gray", vmin=0.0, vmax=self._vmax,
                      extent=(-p.half, p.half, -p.half, p.half), origin="upper")
            for name, colour in _OBSERVED.items():
                surf = self._observed_surface(gate, name)
                seg = plane_contours(surf.vertices, surf.triangles, p.origin, p.normal, p.u, p.v)
                ax.add_collection(LineCollection(seg, colors=[np.asarray(colour) / 255], linewidths=1.2))
            for name in ("ENDO", "EPI"):
                seg = plane_contours(x, res.fitted_faces(name), p.origin, p.normal, p.u, p.v)
                ax.add_collection(LineCollection(seg, colors=[np.asarray(_FITTED) / 255], linewidths=1.2,
                                                 linestyles="--"))
            ax.set_xlim(-p.half, p.half)
            ax.set_ylim(-p.half, p.half)
            ax.set_title(p.name, fontsize=10)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.tight_layout(pad=0.4)
        canvas.draw()
        img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
        self._panel_images[gate] = img
        return img

    # -------------------------------------------------------------- gates
    def set_gate(self, gate: int) -> None:
        """Show gate ``gate`` (0 … F − 1): fitted and observed surfaces, slices, caption, slider."""
        res = self.results
        g = int(np.clip(gate, 0, res.n_gates - 1))
        with self._lock:
            self.gate = g
            img = self._slice_panel(g)
            with self.server.atomic():
                self._fitted.vertices = res.x[g][self._fitted_nodes].astype(np.float32)
                for name, handle in self._observed.items():
                    surf = self._observed_surface(g, name)
                    if surf.vertices.shape == tuple(handle.vertices.shape) and np.array_equal(
                            np.asarray(surf.triangles), np.asarray(handle.faces)):
                        handle.vertices = surf.vertices.astype(np.float32)
                    else:  # another triangulation at this gate: draw it anew
                        handle.remove()
                        self._observed[name] = self.server.scene.add_mesh_simple(
                            f"/observed/{name}", surf.vertices.astype(np.float32),
                            np.asarray(surf.triangles, np.uint32), color=_OBSERVED[name], wireframe=True)
                self._image.image = img
                self._gate_text.content = self._gate_caption(g)
                if self._show3d.value:
                    for h, p in zip(self._slices3d, self._planes):
                        h.image = self._texture(g, p)
            if int(self._gate_slider.value) != g:
                self._gate_slider.value = g

    def _play(self) -> None:
        while not self._stop.is_set():
            if self._play_box.value and self.results.n_gates > 1:
                self.set_gate((self.gate + 1) % self.results.n_gates)
            self._stop.wait(1.0 / self.play_rate)

    def stop(self) -> None:
        self._stop.set()
        if self._player.is_alive():
            self._player.join(5.0)
        self.server.stop()


# ------------------------------------------------------------------------------ the command
def serve(folder, *, host: str = "127.0.0.1", port: int = 8080, duration: float | None = None, out=print) -> int:
    """``identify view``: read the folder (refused before anything is served if it lacks a file),
    start the app, print its URL, serve until Ctrl-C (or ``duration`` seconds)."""
    require_viser("identify view")
    res = FitResults.load(folder)
    warn_if_exposed(host, "identify view")
    app = ResultsApp(res, host=host, port=port)
    out(f"identify view: {res.folder} ({res.n_gates} gates); open {app.url}  (Ctrl-C to stop)")
    try:
        wait_until_stopped(duration)
    finally:
        app.stop()
    out("identify view: stopped")
    return 0


def add_view_parser(sub) -> None:
    """Register ``identify view`` on the ``identify`` sub-command parsers."""
    v = sub.add_parser("view", help="a fit's results in the browser: surfaces per gate, count slices, θ table",
                       description="Serve a local web app (viser) over a folder written by identify fit --out: "
                                   "the observed and fitted surfaces of every gate, the counts as three slices "
                                   "with both contours, and θ with its 95 % intervals.")
    v.add_argument("results", metavar="RESULTS_DIR", help="folder written by identify fit --out")
    add_server_arguments(v)
    v.set_defaults(run=_cmd_view)


def _cmd_view(args) -> int:
    check_server_arguments(args, ResultsError)
    return serve(args.results, host=args.host, port=args.port, duration=args.duration,
                 out=lambda m: print(m, flush=True))
