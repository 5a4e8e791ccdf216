"""heartfem view (issue 20): the interactive surgery scene.

* the command refuses bad input with a message, no traceback, before anything is served;
* the session's compiled step is traced once: new θ, Δt, tool positions and patch moves reuse it
  (trace counters and jax's compile events on the stepping thread);
* in a real browser (Debian's headless Chromium driven by Playwright, no browser download) the
  page loads with no request leaving 127.0.0.1, the panel shows a physics rate, the tool is moved
  through the panel's own "Tool centre" input (a 3D-gizmo drag in a WebGL canvas cannot be scripted
  reliably), the surface positions streamed over the websocket change, the patch follows the tool,
  and the screenshot (docs/view.png with HEARTFEM_UPDATE_DOCS=1) is not blank; the app stops cleanly (threads ended, port closed).
"""

from __future__ import annotations

import os
import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from heartfem.app import cli

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"

viser = pytest.importorskip("viser")


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "configs/table1_heart.toml").read_text().replace("[material]\n", "[material]\nlamda = 1\n"))
    assert cli.main(["view", str(bad), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "heartfem: error:" in err and "lamda" in err and "Traceback" not in err
    assert cli.main(["view", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "Traceback" not in err
    assert cli.main(["view", "--speed", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--speed" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def session():
    from heartfem.app.config import load_config
    from heartfem.app.view import Session, ViewOptions

    return Session(load_config(ROOT / "configs/table1_heart.toml"), ViewOptions(patch_trials=1))


def _epi_point(s, z):
    """The tool-node rest position nearest the lateral wall at height z, and its outward normal."""
    X = s.X0[s.tool_nodes]
    p = X[np.argmin(np.linalg.norm(X - np.array([30.0, 0.0, z]), axis=1))]
    n = np.array([p[0], p[1], 0.0]) / np.hypot(p[0], p[1])
    return p, n


@pytest.mark.slow
@pytest.mark.xdist_group("view")  # one worker builds the session once
def test_patch_follows_the_tool_without_compiling(session):
    from heartfem.app.view import PLACER_THREAD, compile_count

    s = session
    s.reset()
    traces = dict(s.traces)
    c0 = compile_count(exclude=(PLACER_THREAD,))
    centres, force = [], 0.0
    s.tool_speed = 0.05
    for z in (-4.72, -2.4, -0.2):  # the tool slides up the lateral wall, 0.5 mm deep
        p, n = _epi_point(s, z)
        s.set_tool(p + n * (s.tool_radius - 0.5))
        for _ in range(40):
            s.step(500)
            force = max(force, np.linalg.norm(s.reaction))
            s.wait_for_patch()
            if np.allclose(s.tool_at, s.tool):
                break
        s.step(500)
        assert np.allclose(s.tool_at, s.tool) and not s.stopped, s.message
        assert s.patch_centre is not None
        centres.append(s.patch_centre.copy())
        assert np.linalg.norm(s.patch_centre - p) < 0.5 * s.options.patch_radius + 1e-9, s.message
    assert np.linalg.norm(centres[2] - centres[0]) > 2.0
    assert force > 1e-3, force  # in contact (the soft ventricle bends away: the penetration stays small)
    s.set_params(mu=3e-3, phi=2e-4)
    s.set_dt(5e-3)
    s.step(100)
    s.set_patch_enabled(False)
    s.step(100)
    assert s.patch_centre is None
    s.set_patch_enabled(True)
    s.step(100)
    assert s.traces == traces  # one trace of each compiled function, at start-up
    assert compile_count(exclude=(PLACER_THREAD,)) == c0
    assert s.patch_moves >= 3 and not s.stopped  # placed, moved, released
    s.set_params(mu=1.6e-3, phi=1e-4)
    s.set_dt(7.5e-3)
    s.tool_speed = s.options.tool_speed
    s.reset()


@pytest.mark.slow
@pytest.mark.xdist_group("view")  # one worker builds the session once
def test_health_monitor_stops_an_unstable_run(session):
    s = session
    s.reset()
    s.set_dt(40.0)  # far beyond the explicit limit (≈ 5)
    for _ in range(20):
        s.step(50)
        if s.stopped:
            break
    assert s.stopped and "stopped at t" in s.message and "reset" in s.message
    assert np.all(np.isfinite(s.snapshot()["x"]))  # the last good state, never NaN geometry
    s.set_dt(7.5e-3)
    s.reset()
    assert not s.stopped


# ------------------------------------------------------------------------------ the browser
@pytest.mark.slow
@pytest.mark.xdist_group("view")  # one worker builds the session once
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium (.ci/run installs it)")
def test_browser_drags_the_tool_into_the_heart(session, tmp_path, viser_wire):
    sync_api = pytest.importorskip("playwright.sync_api")
    from heartfem.app.view import ViewApp

    s = session
    s.reset()
    s.tool_speed = 0.03  # mm per time unit: the 1.2 mm push takes 40 time units (Table 1: 200)
    app = ViewApp(s, host="127.0.0.1", port=0, speed=10.0)
    port = app.port
    frames, external = [], []
    try:
        app.start()
        assert viser_wire.port_open(port)
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=viser_wire.chromium, headless=True,
                                         args=viser_wire.launch_args)
            try:
                page = viser_wire.open_page(browser, port, app.url, frames, external)
                status = page.get_by_text("steps/s").first
                status.wait_for()
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    rate = float(status.inner_text().split("steps/s")[0].replace(",", "").split()[-1])
                    if rate > 0:
                        break
                    time.sleep(0.25)
                assert rate > 0, status.inner_text()
                time.sleep(1.0)
                n_before = len(frames)
                # move the tool through the panel: "Tool centre" x from 12.9 (just off the wall) to
                # 11.7, 1.2 mm into the lateral wall at mid-ventricle (Table 1's push)
                tool_x = page.locator("input[type=text]").nth(0)
                assert abs(float(tool_x.input_value()) - s.start_centre[0]) < 1e-6
                for _ in range(4):  # a loaded machine can drop the first edit: retry until the app has it
                    tool_x.fill("11.7")
                    tool_x.press("Enter")
                    tool_x.blur()
                    seen = time.monotonic() + 8
                    while time.monotonic() < seen and s.tool[0] != pytest.approx(11.7):
                        time.sleep(0.2)
                    if s.tool[0] == pytest.approx(11.7):
                        break
                deadline = time.monotonic() + 40
                while time.monotonic() < deadline and not (np.allclose(s.tool_at, s.tool) or s.stopped):
                    time.sleep(0.25)
                assert s.tool[0] == pytest.approx(11.7) and np.allclose(s.tool_at, s.tool), (s.tool, s.tool_at)
                time.sleep(2.0)  # let the wall answer
                # the README's picture is refreshed only on request (HEARTFEM_UPDATE_DOCS=1): a test
                # run leaves the tracked tree as it found it
                out = ROOT / "docs/view.png" if os.environ.get("HEARTFEM_UPDATE_DOCS") == "1" else tmp_path / "view.png"
                shot = page.screenshot(path=str(out))
                text = page.inner_text("body")
            finally:
                browser.close()
        assert not external, f"the page fetched from outside 127.0.0.1: {external[:3]}"
        assert s.patch_centre is not None and not s.stopped, s.message
        assert "contact force" in text and "real-time factor" in text
        assert float(re.search(r"([\d,]+) steps/s", text).group(1).replace(",", "")) > 0
        # the surface streamed to the browser moved under the tool
        before = [v for p in frames[:n_before] for v in viser_wire.vertices(viser_wire.decode(p), "/heart")]
        after = [v for p in frames[n_before:] for v in viser_wire.vertices(viser_wire.decode(p), "/heart")]
        assert before and len(after) >= 10, (len(before), len(after))
        moved = np.abs(after[-1] - before[-1]).max()
        assert moved > 0.05, moved  # [mm]; the tool went 1.2 mm into the lateral wall
        # a screenshot with content: many distinct colours, not a blank page
        from io import BytesIO

        import matplotlib.image as mpimg

        img = mpimg.imread(BytesIO(shot), format="png")[..., :3]
        assert img.std() > 0.05
        assert len(np.unique((img.reshape(-1, 3) * 31).astype(int), axis=0)) > 50
    finally:
        app.stop()
        s.tool_speed = s.options.tool_speed
    assert not app.loop._thread.is_alive() and not app._publisher.is_alive()
    deadline = time.monotonic() + 10
    while viser_wire.port_open(port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not viser_wire.port_open(port)
    assert not [t for t in threading.enumerate() if t.name in ("heartfem-physics", "heartfem-publish")]
