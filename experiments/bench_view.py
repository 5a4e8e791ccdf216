"""Benchmark of ``heartfem view`` (issue 20 goals), headless; prints one JSON object.

    python -m experiments.bench_view [CONFIG.toml] [--seconds 10] [--out docs/bench_view.json] [--no-browser]

On the Table 1 heart (configs/table1_heart.toml; float32, semi-implicit, Δt = 7.5e-3) with the tool
1.2 mm into the lateral wall and the EFG patch active under it:

* ``physics``: steps/s of the compiled step run flat out (``Session.step`` in chunks the size the
  app's 120 Hz loop uses at ``speed``), median over chunks, and the real-time factor that rate
  allows (steps/s × Δt);
* ``realtime``: the app's physics thread at ``speed`` = 1 (simulated time keeps pace with wall
  time): the achieved real-time factor and step rate over ``--seconds`` — at the config's Δt
  (133 steps/s keep pace) and at Δt = 1e-3 (``realtime_dt_1e-3``: 1000 steps/s needed);
* ``browser``: mesh updates per second received by a headless Chromium (Playwright, websocket
  frames carrying the "/heart" vertices; when no Chromium is found, the updates the server sent —
  the JSON says which);
* ``latency``: from ``set_tool`` (a tool move) to the publication of the first surface computed
  with the moved tool (the chunk in flight, then the next chunk, then the publisher's next tick),
  tool speed unlimited so the number is the pipeline's and not the tool's travel; median and max
  over ``--moves`` moves;
* ``placement``: EFG patch placements per second (``Model.place_patch`` at ``--placements`` tool
  nodes of the mid-ventricle band, after one warm placement) and the XLA compilations they cause
  (``--placements-only``: this alone, no physics or browser).

Goals (issue 20): ≥ 1000 steps/s with tool + patch, real-time factor ≥ 1, ≥ 30 mesh updates/s.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _session(config, seconds):
    from heartfem.app.config import load_config
    from heartfem.app.view import Session, ViewOptions

    t0 = time.perf_counter()
    s = Session(load_config(config), ViewOptions())
    return s, time.perf_counter() - t0


def _press(s):
    """Tool 1.2 mm into the lateral wall at mid-ventricle (Table 1's push), patch placed under it."""
    s.reset()
    s.tool_speed = 0.03
    s.set_tool(np.array([11.7, 0.0, -4.72]))
    for _ in range(60):
        s.step(1000)
        s.wait_for_patch()
        if np.allclose(s.tool_at, s.tool):
            break
    s.step(500)
    s.wait_for_patch()
    s.step(10)
    return s.patch_centre is not None and not s.stopped


def bench_physics(s, seconds, chunk):
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        s.step(chunk)
        times.append(time.perf_counter() - t0)
    per = np.asarray(times) / chunk
    return {"chunk_steps": chunk, "chunks": len(times), "steps_per_s_median": float(1 / np.median(per)),
            "steps_per_s_mean": float(len(times) * chunk / sum(times)),
            "real_time_factor_possible": float(s.dt / np.median(per)), "patch_active": s.patch_centre is not None,
            "stopped": s.stopped}


def bench_realtime(s, seconds, dt=None):
    from heartfem.app.view import PhysicsLoop

    dt0 = s.dt
    if dt is not None:
        s.set_dt(dt)
    loop = PhysicsLoop(s, speed=1.0).start()
    steps0, t0, w0 = s.steps, s.t, time.perf_counter()
    time.sleep(seconds)
    steps1, t1, w1 = s.steps, s.t, time.perf_counter()
    loop.stop()
    s.set_dt(dt0)
    return {"speed": 1.0, "dt": s.dt if dt is None else dt, "seconds": w1 - w0, "real_time_factor": (t1 - t0) / (w1 - w0),
            "steps_per_s": (steps1 - steps0) / (w1 - w0), "patch_active": s.patch_centre is not None,
            "stopped": s.stopped}


def bench_app(s, seconds, moves, browser):
    from heartfem.app.view import ViewApp

    app = ViewApp(s, port=0, speed=1.0)
    # chunk log: (start wall, end wall, steps after) of every Session.step call
    log, lock = [], threading.Lock()
    step = s.step

    def logged(n):
        t0 = time.perf_counter()
        step(n)
        with lock:
            log.append((t0, time.perf_counter(), s.steps))

    s.step = logged
    out = {}
    frames = []
    try:
        app.start()
        chromium = shutil.which("chromium")
        if browser and chromium:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                b = pw.chromium.launch(executable_path=chromium, headless=True,
                                       args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"])
                page = b.new_page(viewport={"width": 1200, "height": 800})
                page.on("websocket", lambda ws: ws.on("framereceived",
                                                      lambda f: frames.append((time.perf_counter(), len(f)))))
                page.goto(app.url)
                page.wait_for_selector("canvas", timeout=60_000)
                page.wait_for_timeout(2000)  # (the sync API delivers events only inside its own calls)
                n0, w0 = len(frames), time.perf_counter()
                page.wait_for_timeout(1000 * seconds)
                n1, w1 = len(frames), time.perf_counter()
                big = [f for f in frames[n0:n1] if f[1] > 4 * 3 * len(app._vnodes)]  # frames carrying vertices
                b.close()
            out["browser"] = {"source": "headless chromium websocket frames", "frames_per_s": (n1 - n0) / (w1 - w0),
                              "mesh_updates_per_s": len(big) / (w1 - w0), "seconds": w1 - w0}
        else:
            u0, w0 = app.updates, time.perf_counter()
            time.sleep(seconds)
            out["browser"] = {"source": "updates the server sent (no chromium found)",
                              "mesh_updates_per_s": (app.updates - u0) / (time.perf_counter() - w0)}
        # latency: tool moves (unlimited tool speed) → first published surface stepped with it
        s.tool_speed = 1e6
        lat = []
        base = s.tool.copy()
        for k in range(moves):
            time.sleep(0.4)
            t_move = time.perf_counter()
            s.set_tool(base + np.array([0.0, 0.05 * (1 if k % 2 else -1), 0.0]))
            deadline = t_move + 5
            while time.perf_counter() < deadline:
                with lock:
                    after = [c for c in log if c[0] >= t_move]
                if after:
                    pubs = [p for p in app.publish_log if p[1] >= after[0][2] and p[0] >= after[0][1]]
                    if pubs:
                        lat.append(pubs[0][0] - t_move)
                        break
                time.sleep(0.002)
        out["latency"] = {"moves": len(lat), "median_ms": 1e3 * float(np.median(lat)) if lat else None,
                          "max_ms": 1e3 * float(np.max(lat)) if lat else None,
                          "what": "set_tool → publication of the first surface stepped with the moved tool "
                                  "(server side; the local websocket adds the transfer)"}
        out["app_physics"] = {"steps_per_s": app.loop.rate, "real_time_factor": app.loop.rtf}
    finally:
        app.stop()
        s.step = step
    return out


def bench_placement(s, n: int) -> dict:
    """Patch placements per second at ``n`` tool nodes of the band −5 < z < 0 (the capacities fixed
    by the session), and the compilations they caused (all threads)."""
    from heartfem import efg
    from heartfem.app.view import compile_count

    X = s.X0[s.tool_nodes]
    band = X[np.abs(X[:, 2] + 2.5) < 2.5][: n + 1]
    s.model.place_patch(band[0])  # the MLS kernels of these capacities compiled once (as the session did)
    c0, t0, done, skipped = compile_count(), time.perf_counter(), 0, 0
    for c in band[1:]:
        try:
            s.model.place_patch(c)
            done += 1
        except efg.EFGError:  # beyond the capacities sized at start-up: the app keeps the patch where it is
            skipped += 1
    dt = time.perf_counter() - t0
    return {"placements": done, "skipped_capacity": skipped, "placements_per_s": done / dt if dt > 0 else None,
            "ms_per_placement": 1e3 * dt / max(done, 1),
            "compilations_per_placement": (compile_count() - c0) / max(done + skipped, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_view", description=__doc__.split("\n")[0])
    p.add_argument("config", nargs="?", default=str(ROOT / "configs/table1_heart.toml"))
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--moves", type=int, default=10)
    p.add_argument("--out", help="also write the JSON here")
    p.add_argument("--no-browser", action="store_true")
    p.add_argument("--placements", type=int, default=12, help="patch placements to time (default 12)")
    p.add_argument("--placements-only", action="store_true", help="time the patch placements only")
    a = p.parse_args(argv)
    import os

    import jax

    from heartfem.app.view import compile_count

    s, setup = _session(a.config, a.seconds)
    if a.placements_only:
        text = json.dumps({"config": a.config, "setup_s": setup, "placement": bench_placement(s, a.placements),
                           "load_average_1min": os.getloadavg()[0]}, indent=2)
        print(text)
        if a.out:
            Path(a.out).write_text(text + "\n")
        return 0
    pressed = _press(s)
    c0 = compile_count()
    app_chunk = max(1, int(round((1 / 120) / s.dt)))  # steps per 120 Hz tick at speed 1
    res = {
        "config": a.config, "dtype": s.options.dtype, "integrator": s.integrator_name, "dt": s.dt,
        "n_tets": int(s.mesh.n_tets), "n_nodes": int(s.mesh.n_nodes),
        "particle_capacity": int(s.model.patch.refinement.particle_capacity) if s.model.patch else 0,
        "setup_s": setup, "tool_pressed_with_patch": pressed,
        "physics": bench_physics(s, a.seconds, 100),
        "physics_app_chunk": bench_physics(s, a.seconds / 2, app_chunk),
    }
    res["realtime"] = bench_realtime(s, a.seconds)
    # real time at Δt = 1e-3: keeping pace then takes 1000 steps per wall second (a haptic rate)
    res["realtime_dt_1e-3"] = bench_realtime(s, a.seconds, dt=1e-3)
    res.update(bench_app(s, a.seconds, a.moves, not a.no_browser))
    res["compilations_while_benchmarking"] = compile_count() - c0
    res["placement"] = bench_placement(s, a.placements)
    res["goals"] = {"steps_per_s>=1000": res["physics"]["steps_per_s_median"] >= 1000,
                    "real_time_at_1000_steps_per_s": res["realtime_dt_1e-3"]["real_time_factor"] >= 0.99,
                    "real_time_factor>=1": res["realtime"]["real_time_factor"] >= 0.99,
                    "mesh_updates_per_s>=30": res["browser"]["mesh_updates_per_s"] >= 30}
    res["machine"] = {"cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "python": sys.version.split()[0],
                      "jax": jax.__version__, "platform": platform.platform(),
                      "note": "shared 2-core VM; other jobs were running (see load_average)"}
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
