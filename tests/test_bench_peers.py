"""experiments/bench_peers shortened: heartfem alone (every peer's import blocked), tiny meshes.

The JSON keeps each peer, unavailable, with the import error word for word; heartfem's step and
static records are there with their numbers (the static gradient's signs: a stiffer column moves
less); no ratio is made without a peer.  No timing is asserted."""

import json
import sys

import numpy as np

from experiments import bench_peers


def test_quick_run_reports_absent_peers(tmp_path, monkeypatch):
    for mod in ("warp", "newton", "torch", "torchfem", "jax_fem"):
        monkeypatch.setitem(sys.modules, mod, None)  # `import mod` now raises ImportError
    out = tmp_path / "peers.json"
    bench_peers.main(["--out", str(out), "--quick", "--step-meshes", "column", "--columns", "1",
                      "--repeats", "1"])
    res = json.loads(out.read_text())
    assert set(res) == {"machine", "peers", "settings", "step", "static", "ratios", "checks"}
    assert res["machine"]["nproc"] >= 1 and len(res["machine"]["loadavg_start"]) == 3
    assert set(res["peers"]) == set(bench_peers.PEERS)
    for name, p in res["peers"].items():
        assert p["available"] is False
        # the exception's type and message, as the import raised them
        assert p["error"].startswith("ModuleNotFoundError: import of ") and "None in sys.modules" in p["error"], p["error"]
        assert p["physics"] and p["solver"] and set(p["versions"])

    (step,) = [r for r in res["step"] if r["code"] == "heartfem"]
    assert step["n_tets"] == 24 and step["steps"] == 200 and step["median_s"] > 0
    assert np.isclose(step["us_per_step"], step["median_s"] / step["steps"] * 1e6)
    assert np.isclose(step["ns_per_tet_step"], step["us_per_step"] * 1e3 / 24)
    (newton,) = [r for r in res["step"] if r["code"] == "newton"]
    assert newton["available"] is False and newton["error"] == res["peers"]["newton"]["error"]

    (static,) = [r for r in res["static"] if r["code"] == "heartfem"]
    assert static["mesh"] == "column(1)" and static["message"] == "ok"
    assert static["loss"] > 0 and static["max_displacement"] > 0.1  # a large deformation
    assert all(g < 0 for g in static["grad"])  # stiffer (λ or μ up): smaller displacements
    absent = {r["code"]: r["error"] for r in res["static"] if not r["available"]}
    assert set(absent) == {"torchfem", "jax_fem"} and all("None in sys.modules" in e for e in absent.values())
    assert res["ratios"] == [] and res["checks"] == []
