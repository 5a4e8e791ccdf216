"""identify view (issue 20, item 2): a fit's results folder in the browser.

* a folder that lacks a file the view needs (a fit run with ``[output] trajectory = false`` has no
  fitted.h5) is refused with a message naming the file — exit 2, no traceback, nothing served;
* the slices' contours are the plane sections of the surfaces (a known sphere);
* the app starts on a free 127.0.0.1 port, serves its page and stops cleanly (thread ended, port
  closed);
* in a real browser (Debian's headless Chromium driven by Playwright, no browser download, no
  request leaving 127.0.0.1) the θ table shows the fitted values and their intervals, and moving
  the gate slider with the keyboard streams new fitted-surface vertices over the websocket.

The results folder is one real ``identify fit`` — the cheapest that runs every stage (4 gates,
a 22³ study, a 200-tet wall, the quasi-static cycle, one LM iteration) — made once for the module.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

viser = pytest.importorskip("viser")

CHEAP_FIT = (
    'name = "cheap"\n[study.phantom]\nname = "cheap"\n[study.phantom.geometry]\nn_circ = 8\nn_long = 4\n'
    'n_trans = 1\norder = 1\n[study.phantom.cycle]\nframes = 4\nsubsteps = 1\ndynamics = "quasistatic"\naverage = false\nload = "suction"\n'
    '[study.phantom.material]\nlam = 0.01\nmu = 1.6e-3\nphi = 1e-3\npsi = 1e-4\n[study.phantom.scanner]\nmatrix = 22\n[mesh]\nelements = 200\norder = 1\n[forward]\nsubsteps = 1\n'
    'dynamics = "quasistatic"\naverage = false\nload = "suction"\n[fit]\nstarts = 1\nmax_iter = 1\n'
    'initial = { lam = 0.02, mu = 3.0e-3, phi = 4.0e-4, psi = 2.5e-4 }\n'
    '[output]\nfigures = false\n')


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    from identify.cli import main

    d = tmp_path_factory.mktemp("identify_view")
    (d / "cheap.toml").write_text(CHEAP_FIT)
    out = d / "out"
    assert main(["fit", str(d / "cheap.toml"), "--out", str(out), "--quiet"]) == 0
    return out


def test_a_folder_without_what_the_view_needs_is_refused_by_name(tmp_path, capsys):
    from identify.cli import main

    folder = tmp_path / "fit"
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"estimate": {}, "ci95": {}}))  # as with trajectory = false
    assert main(["view", str(folder), "--port", "0", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "identify: error:" in err and "fitted.h5" in err and "trajectory = true" in err and "Traceback" not in err
    assert main(["view", str(tmp_path / "nowhere"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "no such results folder" in err and "Traceback" not in err
    assert main(["view", str(folder), "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err


def test_contours_are_the_plane_sections_of_the_surface():
    """A unit sphere (latitude–longitude triangles) cut at height z: every contour point lies on the
    circle of radius sqrt(1 − z²) (up to the triangles' chord error), in the plane's (u, v)."""
    from identify.view import plane_contours

    n_lon, n_lat = 96, 48
    th, ph = np.meshgrid(np.linspace(0, np.pi, n_lat + 1), np.linspace(0, 2 * np.pi, n_lon, endpoint=False),
                         indexing="ij")
    V = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
    c, d = a + n_lon, b + n_lon
    T = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    for z in (0.05, 0.3, -0.7):
        seg = plane_contours(V, T, np.array([0.0, 0.0, z]), np.array([0.0, 0.0, 1.0]),
                             np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        r = np.linalg.norm(seg.reshape(-1, 2), axis=1)
        assert len(seg) >= n_lon and np.abs(r - np.sqrt(1 - z * z)).max() < 2e-3
    none = plane_contours(V, T, np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0]),
                          np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert none.shape == (0, 2, 2)


@pytest.mark.slow
# the cheap fit leaves λ unidentified: its Laplace interval overflows to ∞ (shown "not identified")
@pytest.mark.filterwarnings("ignore:overflow encountered in exp:RuntimeWarning")
def test_the_results_in_a_browser_follow_the_gate_slider(results, tmp_path, viser_wire, capsys):
    from identify.cli import main
    from identify.view import FitResults, ResultsApp

    # the command serves the folder and stops by itself
    assert main(["view", str(results), "--port", "0", "--duration", "0.5"]) == 0
    printed = capsys.readouterr().out
    assert "open http://127.0.0.1:" in printed and "stopped" in printed

    res = FitResults.load(results)  # what identify fit wrote for the view: observed.h5, study.h5 (no truth)
    assert res.n_gates == len(res.observed.frames) == res.study.images.shape[0] == 4 and res.study.truth is None
    assert res.study.images.shape[1:] == (22, 22, 22) and res.summary["true"] is not None
    est = res.summary["estimate"]
    app = ResultsApp(res, host="127.0.0.1", port=0)
    port, frames, external = app.port, [], []
    if not Path(viser_wire.chromium).exists():
        app.stop()
        pytest.skip("needs Debian's chromium (.ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api")
    try:
        assert viser_wire.port_open(port)
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=viser_wire.chromium, headless=True,
                                         args=viser_wire.launch_args)
            try:
                page = viser_wire.open_page(browser, port, app.url, frames, external)
                page.get_by_text("95 % interval").first.wait_for()
                page.get_by_text("gate 0 of 4").first.wait_for()
                n_before = len(frames)
                slider = page.get_by_role("slider").first
                slider.focus()
                slider.press("ArrowRight")  # gate 0 → 1, as a user's keyboard or drag does
                page.get_by_text("gate 1 of 4").first.wait_for()
                time.sleep(0.5)
                text = page.inner_text("body")
                page.screenshot(path=str(tmp_path / "identify_view.png"))
            finally:
                browser.close()
        assert not external, f"the page fetched from outside 127.0.0.1: {external[:3]}"
        assert app.gate == 1
        for k in ("lam", "mu", "phi", "psi"):  # the θ table: every fitted value, with its interval
            assert f"{est[k]:.4g}" in text, (k, text[:400])
        lo, hi = res.summary["ci95"]["mu"]
        assert f"[{lo:.4g}, {hi:.4g}]" in text
        before = [v for p in frames[:n_before] for v in viser_wire.vertices(viser_wire.decode(p), "/fitted")]
        after = [v for p in frames[n_before:] for v in viser_wire.vertices(viser_wire.decode(p), "/fitted")]
        assert before and after, (len(before), len(after))
        nodes = app._fitted_nodes
        np.testing.assert_allclose(before[0], res.x[0][nodes], atol=1e-4)  # gate 0, then gate 1 streamed
        np.testing.assert_allclose(after[-1], res.x[1][nodes], atol=1e-4)
        assert np.abs(after[-1] - before[0]).max() > 0.1  # [mm]: the wall moved between the gates
    finally:
        app.stop()
    assert not app._player.is_alive()
    deadline = time.monotonic() + 10
    while viser_wire.port_open(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not viser_wire.port_open(port)
    assert not [t for t in threading.enumerate() if t.name == "identify-view-play"]
