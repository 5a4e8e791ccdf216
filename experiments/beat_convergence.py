"""Convergence of the identification's own beat with the mesh: P1, P2 (and F-bar P1) at ν = 0.43, 0.48, 0.495 (issue 17, item 7).

    python -m experiments.beat_convergence [CONFIG.toml] [--quick] --out FILE.json

The beat is identify's phantom cycle (:class:`identify.observe.CycleModel`): the default patient's
geometry, μ, φ, ψ, systolic suction p_sys, waveform, gates and BDF2 substeps from the phantom
config (``configs/phantom_suction.toml``: the paper's passive beat), the base clamped (``base = "fixed"``, identify's
default).  λ is set from each Poisson ratio with μ fixed: ``λ = 2 μ ν / (1 − 2 ν)``.

Every series is a list of nested structured meshes (:func:`identify.phantom.lv_mesh`, cells
``(n_circ, n_long, n_trans)`` doubling from one mesh to the next), linear (``order = 1``) or
quadratic (``order = 2``: 10-node tets with the boundary mid-edge nodes on the true ellipsoids,
HRZ lumped masses).  Reported per run, at end-systole (the gate of least cavity volume on the
series' finest mesh, the same gate for every mesh of one ν):

* ``ef``: ejection fraction ``1 − V(t_es) / V(0)`` of the cavity closed by the base plane
  (:func:`heartfem.mesh.cavity_volume`; the curved cavity for P2);
* ``apex_mm``: the endocardial apex's displacement along the long axis (+z, towards the base);
* ``thickening``: relative change of the length of the equatorial transmural segments (rest
  points ``(25 cos s, 25 sin s, 0)`` → ``(35 cos s, 35 sin s, 0)``, s = 0°, 45°, … 315°; material
  points found by the inverse isoparametric map of the element that holds them, so every mesh
  measures the same segments).

For each ν, series and quantity: the Richardson limit over the three finest meshes
(:func:`experiments.multiresolution.richardson`), its observed order and every mesh's error
against it.  Cost per discretization: one cycle (median of ``repeats`` after a compiling run)
and one residual Jacobian (``jax.jacfwd`` of the surface residuals w.r.t. the four log-parameters,
exactly :meth:`identify.fit.Problem.rj`'s jitted function, compiled once per mesh, median of ``repeats`` after its compilation) —
skipped above ``jacobian_max_nodes``.

``checks``: advancing-front meshes (:func:`heartfem.shapes.from_surfaces` of the true rest
surfaces, as identify's fit builds its mesh from the reconstructed ones) measured the same way,
with their errors against the limit of the ``reference`` series — the check that the fit's
discretization is within 1 % of the limit.

``formulation``: passed to :class:`heartfem.scene.Scene` (through ``CycleModel(formulation=...)``):
``"anp"`` is the locking-free linear tet (average nodal pressure, issue 17 item 2); a formulation
the Scene does not know is reported as skipped, with the reason.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import Field, model_validator

import heartfem as hf
from heartfem.app.defaults import source_root
from heartfem.app.runner import ExperimentConfig
from heartfem.app.schema import Strict
from heartfem.mesh import cavity_volume

from ._cli import Outputs, parser, read_study, run_options
from .multiresolution import richardson

ROOT = source_root()
QUANTITIES = ("ef", "apex_mm", "thickening")


class Series(Strict):
    """One discretization: ``name``, element ``order`` (1, 2), ``formulation`` (None: the standard
    displacement element; "anp": heartfem's locking-free linear tet), the nested
    structured meshes ``meshes`` ([n_circ, n_long, n_trans] each, coarse to fine)."""

    name: str
    order: int = Field(1, ge=1, le=2)
    formulation: Optional[str] = None
    meshes: list[tuple[int, int, int]] = Field(min_length=1)

    @model_validator(mode="after")
    def _nested(self):
        for a, b in zip(self.meshes, self.meshes[1:]):
            if any(y != 2 * x for x, y in zip(a, b)):
                raise ValueError(f"series {self.name!r}: meshes must be nested (each twice the last in every "
                                 f"count), got {list(a)} then {list(b)}")
        return self


class Check(Strict):
    """A mesh measured against the reference limit: by default an advancing-front mesh of the true
    rest surfaces (``elements`` target tets, ``order``); with ``cells`` ([n_circ, n_long, n_trans])
    a structured one off the series (e.g. a phantom's truth mesh)."""

    name: str
    order: int = Field(2, ge=1, le=2)
    elements: int = Field(400, ge=50)
    cells: Optional[tuple[int, int, int]] = None


class Config(ExperimentConfig):
    """``phantom``: the phantom config whose patient is simulated (path relative to the project);
    ``cycle``: keys of the phantom's [cycle] replaced (e.g. ``{frames = 4, substeps = 2}`` for a short
    test; default none); ``nu``: Poisson ratios (λ from ν with the phantom's μ); ``series``; ``checks``; ``reference``: the
    series whose limit the checks are measured against; ``surface_resolution``: cells of the
    structured mesh whose ENDO/EPI triangles are the checks' input surfaces (order 1 [n_circ,
    n_long]); ``repeats``: timed runs per cost; ``jacobian_max_nodes``; ``quick``: the keys
    ``--quick`` puts over these (command line only); ``out``: the JSON file."""

    phantom: str = "configs/phantom_suction.toml"
    cycle: dict = Field(default_factory=dict)
    nu: list[float] = Field(default_factory=lambda: [0.43, 0.48, 0.495], min_length=1)
    series: list[Series] = Field(min_length=1)
    checks: list[Check] = Field(default_factory=list)
    reference: str = "P2"
    surface_resolution: tuple[int, int] = (96, 48)
    repeats: int = Field(2, ge=1)
    jacobian_max_nodes: int = Field(4000, ge=0)
    quick: dict = Field(default_factory=dict)
    out: Optional[str] = None

    @model_validator(mode="after")
    def _check(self):
        for v in self.nu:
            if not 0.0 < v < 0.5:
                raise ValueError(f"nu: every Poisson ratio must lie in (0, 0.5), got {v}")
        names = [s.name for s in self.series]
        if len(set(names)) != len(names):
            raise ValueError(f"series: names must be unique, got {names}")
        if self.checks and self.reference not in names:
            raise ValueError(f"reference: {self.reference!r} is not a series name ({names})")
        return self


# ------------------------------------------------------------------------------------------ meshes


def structured_mesh(cfg, cells, order: int):
    """identify's phantom mesh (``lv_mesh``) with ``cells`` = (n_circ, n_long, n_trans), P1 or P2."""
    from identify.phantom import lv_mesh

    g = cfg.geometry
    return lv_mesh(g.endo, g.epi, g.base_z, *cells, order=order)


def surface_mesh(cfg, resolution, elements: int, order: int):
    """Advancing-front mesh of the true rest ENDO/EPI surfaces (those of a fine structured mesh)."""
    from heartfem.shapes import from_surfaces

    fine = structured_mesh(cfg, (resolution[0], resolution[1], 1), 1)
    surf = {k: (fine.points, fine.face_set(k)) for k in ("ENDO", "EPI")}
    return from_surfaces(surf["ENDO"], surf["EPI"], n_elements=elements, order=order)


def _shape(bary, order):
    """Shape functions (M, K) of the linear or quadratic tet at barycentric ``bary (M, 4)``
    (meshio's tetra10 order: mid nodes 01, 12, 02, 03, 13, 23)."""
    if order == 1:
        return bary
    edges = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
    return np.concatenate([bary * (2 * bary - 1)] + [4 * bary[:, [i]] * bary[:, [j]] for i, j in edges], axis=1)


def material_points(mesh, q):
    """(M,) elements and (M, K) shape-function values locating rest points ``q (M, 3)`` by the inverse
    isoparametric map (Newton on the element's own map, from the straight tet's barycentrics; the
    element whose reference coordinates lie most inside — points just outside a polyhedral
    boundary are extrapolated from the nearest element)."""
    P, T = np.asarray(mesh.points, np.float64), np.asarray(mesh.tets)
    order = 1 if T.shape[1] == 4 else 2
    cen = P[T[:, :4]].mean(axis=1)
    out_e, out_N = [], []
    for p in np.asarray(q, np.float64):
        cand = np.argsort(np.linalg.norm(cen - p, axis=1))[:24]
        best = None
        for e in cand:
            X = P[T[e]]
            V = X[:4]
            lam = np.linalg.solve((V[1:] - V[0]).T, p - V[0])
            for _ in range(20 if order == 2 else 0):
                b = np.concatenate([[1 - lam.sum()], lam])[None]
                h = 1e-7
                f = _shape(b, order)[0] @ X - p
                Jm = np.empty((3, 3))
                for k in range(3):
                    lk = lam.copy()
                    lk[k] += h
                    bk = np.concatenate([[1 - lk.sum()], lk])[None]
                    Jm[:, k] = (_shape(bk, order)[0] @ X - p - f) / h
                d = np.linalg.solve(Jm, -f)
                lam = lam + d
                if np.abs(d).max() < 1e-12:
                    break
            b = np.concatenate([[1 - lam.sum()], lam])
            if best is None or b.min() > best[0]:
                best = (b.min(), e, b)
            if b.min() >= -1e-9:
                break
        if best[0] < -1.0:  # beyond a whole element: not a point of this mesh
            raise ValueError(f"the rest point {p.tolist()} lies in no element (nearest reference coordinate {best[0]:.3g})")
        out_e.append(best[1])
        out_N.append(_shape(best[2][None], order)[0])
    return np.asarray(out_e), np.asarray(out_N)


def probes(mesh, geometry):
    """Where the reported quantities are measured: (the endocardial apex node, the segments' element
    indices and shape values (endo, epi))."""
    (a, b), (c, _) = geometry.endo, geometry.epi
    apex = int(np.argmin(np.linalg.norm(mesh.points - np.array([0.0, 0.0, -b]), axis=1)))
    if np.linalg.norm(mesh.points[apex] - np.array([0.0, 0.0, -b])) > 1e-6 * b:
        apex = None  # not a node: located by the inverse map
    s = np.radians(np.arange(0, 360, 45))
    ring = lambda r: np.stack([r * np.cos(s), r * np.sin(s), 0 * s], axis=1)  # noqa: E731
    return apex, material_points(mesh, ring(a)), material_points(mesh, ring(c)), material_points(mesh, [[0, 0, -b]])


def measures(mesh, x, where) -> dict:
    """Per-gate ejection fraction, apex displacement [mm] and equatorial thickening of positions x (F, N, 3)."""
    apex, (ee, Ne), (ep, Np), (ea, Na) = where
    T = np.asarray(mesh.tets)
    V = np.array([cavity_volume(mesh, "ENDO", points=xf) for xf in x])
    u = x - x[0]
    if apex is not None:
        du = u[:, apex, 2]
    else:
        du = np.einsum("k,fk->f", Na[0], u[:, T[ea[0]], 2])
    xe = np.einsum("mk,fmkd->fmd", Ne, x[:, T[ee]])
    xp = np.einsum("mk,fmkd->fmd", Np, x[:, T[ep]])
    L = np.linalg.norm(xp - xe, axis=-1)
    return {"volume_ml": (V / 1000.0).tolist(), "ef": (1.0 - V / V[0]).tolist(), "apex_mm": du.tolist(),
            "thickening": (L.mean(axis=1) / L[0].mean() - 1.0).tolist()}


def mesh_size(mesh) -> float:
    """Mean edge length [mm] of the vertex mesh."""
    e = np.asarray(mesh.to_linear().edges())
    p = mesh.to_linear().points
    return float(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1).mean())


# ------------------------------------------------------------------------------------------ runs


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


_MODELS: dict = {}


def simulate_one(mesh, spec, theta, formulation, *, repeats: int, jacobian: bool) -> dict:
    """One discretization: positions at the gates, costs and Newton iterations."""
    from identify.fit import _jit_rj
    from identify.observe import CycleModel, Observation, residual_function

    kw = {} if formulation is None else {"formulation": formulation}
    t0 = time.perf_counter()
    key = (id(mesh), formulation)
    if key not in _MODELS:  # θ is traced: one compiled model (and Jacobian) per mesh serves every ν
        _MODELS[key] = (mesh, CycleModel(mesh, spec, **kw), {})
    _, model, problems = _MODELS[key]
    res = model.run(theta)
    x = np.asarray(res.x)
    first = time.perf_counter() - t0
    model.check(res)
    # a cycle that takes over a minute is not run again: its cost is that first run's (compilation,
    # a few seconds, included; ``cycle_timed_once``)
    row = {"cycle_first_s": first, "newton_max": int(np.asarray(res.iterations).max())}
    if first < 60.0:
        row["cycle_s"] = _median_time(lambda: model.run(theta).x, repeats)
    else:
        row["cycle_s"], row["cycle_timed_once"] = first, True
    if jacobian:
        z = np.log(np.asarray(theta, np.float64))
        if "rj" not in problems:  # Problem.residual_and_jacobian's jitted function, held for every ν
            problems["rj"] = _jit_rj(residual_function(model))
        rj, obs = problems["rj"], Observation.from_positions(model, x)
        t0 = time.perf_counter()
        r, J = jax.block_until_ready(rj(jnp.asarray(z), obs))
        row["jacobian_first_s"] = time.perf_counter() - t0
        row["jacobian_s"] = _median_time(lambda: rj(jnp.asarray(z), obs)[1], repeats)
        row["residuals"] = int(r.size)
    return row, x


def _limits(rows, es: int) -> dict:
    out = {}
    ok = [r for r in rows if "failed" not in r]
    if len(ok) < 3:
        return {q: {"limit": None, "why": f"{len(ok)} meshes: the Richardson limit needs three"} for q in QUANTITIES}
    for q in QUANTITIES:
        c, m, f = (r["series_" + q][es] for r in ok[-3:])
        try:
            lim, p = richardson([c], [m], [f])
            lim = float(lim[0])
            out[q] = {"limit": lim, "order": float(p) / 1.0, "meshes": [r["mesh"] for r in ok[-3:]],
                      "error_pct": [100.0 * (r["series_" + q][es] - lim) / abs(lim) for r in ok]}
        except ValueError as exc:
            out[q] = {"limit": None, "why": str(exc), "meshes": [r["mesh"] for r in ok[-3:]]}
    return out


def run(cfg: Config, ctx) -> dict:
    from identify.config import load_phantom_config
    from identify.observe import CycleSpec

    jax.config.update("jax_enable_x64", True)
    outputs = Outputs(ctx, str(Path(cfg.out).parent) if cfg.out else None)
    ph_path = Path(cfg.phantom)
    ph = load_phantom_config(ph_path if ph_path.is_absolute() else ROOT / ph_path)
    if cfg.cycle:
        ph = ph.replace(cycle=dict(cfg.cycle))
    cy, mat = ph.cycle, ph.material
    spec = CycleSpec(frames=cy.frames, rr=cy.rr, substeps=cy.substeps, base=cy.base, density=cy.density,
                     dynamics=cy.dynamics, tol=1e-9, **cy.beat())
    meshes = {}

    def mesh_of(key, make):
        if key not in meshes:
            meshes[key] = make()
        return meshes[key]

    runs, limits, skipped, checks = [], {}, [], []
    for nu in cfg.nu:
        lam = 2.0 * mat.mu * nu / (1.0 - 2.0 * nu)
        theta = hf.Params(lam, mat.mu, mat.phi, mat.psi)
        per_series = {}
        for s in cfg.series:
            rows = []
            for cells in s.meshes:
                label = "x".join(map(str, cells))
                mesh = mesh_of((tuple(cells), s.order), lambda: structured_mesh(ph, cells, s.order))
                row = {"nu": nu, "lam": lam, "series": s.name, "order": s.order, "formulation": s.formulation,
                       "mesh": label, "kind": "structured", "tets": int(mesh.n_tets), "nodes": int(mesh.n_nodes),
                       "h_mm": mesh_size(mesh)}
                try:
                    cost, x = simulate_one(mesh, spec, theta, s.formulation, repeats=cfg.repeats,
                                           jacobian=mesh.n_nodes <= cfg.jacobian_max_nodes)
                except TypeError as exc:
                    if s.formulation is None:
                        raise
                    skipped.append({"series": s.name, "nu": nu, "why": f"heartfem has no formulation "
                                                                       f"{s.formulation!r} yet ({exc})"})
                    ctx.log(f"{s.name}: skipped ({exc})")
                    break
                except Exception as exc:  # one failed discretization keeps the others
                    row["failed"] = f"{type(exc).__name__}: {exc}"
                    rows.append(row)
                    ctx.log(f"ν={nu} {s.name} {label}: FAILED {row['failed']}")
                    continue
                row.update(cost)
                row.update({"series_" + k: v for k, v in measures(mesh, x, probes(mesh, ph.geometry)).items()})
                rows.append(row)
                ctx.log(_describe(row))
            per_series[s.name] = rows
        ref_rows = [r for r in per_series.get(cfg.reference, []) if "failed" not in r] or \
            [r for rows in per_series.values() for r in rows if "failed" not in r]
        es = int(np.argmin(ref_rows[-1]["series_volume_ml"])) if ref_rows else None
        for name, rows in per_series.items():
            for r in rows:
                r["es_gate"] = es
                if "failed" not in r:
                    r.update({q: r["series_" + q][es] for q in QUANTITIES})
            limits[f"nu={nu}/{name}"] = _limits(rows, es) if es is not None else {}
            runs += rows
        ref_lim = limits.get(f"nu={nu}/{cfg.reference}", {})
        for c in cfg.checks:
            if c.cells is None:
                mesh = mesh_of(("surf", c.elements, c.order),
                               lambda: surface_mesh(ph, cfg.surface_resolution, c.elements, c.order))
                label, kind = f"from_surfaces({c.elements})", "advancing-front"
            else:
                mesh = mesh_of((tuple(c.cells), c.order), lambda: structured_mesh(ph, c.cells, c.order))
                label, kind = "x".join(map(str, c.cells)), "structured"
            row = {"nu": nu, "lam": lam, "series": c.name, "order": c.order, "formulation": None,
                   "mesh": label, "kind": kind, "tets": int(mesh.n_tets),
                   "nodes": int(mesh.n_nodes), "h_mm": mesh_size(mesh), "es_gate": es}
            try:
                cost, x = simulate_one(mesh, spec, theta, None, repeats=cfg.repeats,
                                       jacobian=mesh.n_nodes <= cfg.jacobian_max_nodes)
            except Exception as exc:  # recorded: a check that fails is a finding, not a crash
                row["failed"] = f"{type(exc).__name__}: {exc}"
                checks.append(row)
                ctx.log(f"ν={nu} {c.name} {row['mesh']}: FAILED {row['failed']}")
                continue
            row.update(cost)
            row.update({"series_" + k: v for k, v in measures(mesh, x, probes(mesh, ph.geometry)).items()})
            row.update({q: row["series_" + q][es] for q in QUANTITIES})
            row["error_pct_vs_limit"] = {q: (100.0 * (row[q] - ref_lim[q]["limit"]) / abs(ref_lim[q]["limit"])
                                             if ref_lim.get(q, {}).get("limit") is not None else None)
                                         for q in QUANTITIES}
            checks.append(row)
            ctx.log(_describe(row) + "  vs limit " + ", ".join(
                f"{q} {v:+.2f} %" for q, v in row["error_pct_vs_limit"].items() if v is not None))
        _write(cfg, outputs, runs, limits, checks, skipped, spec, mat, done=False)  # each ν as it completes
    return _write(cfg, outputs, runs, limits, checks, skipped, spec, mat, done=True)


def _write(cfg, outputs, runs, limits, checks, skipped, spec, mat, done: bool) -> dict:
    result = {"runs": runs, "richardson": limits, "checks": checks, "skipped": skipped,
              "reference": cfg.reference, "phantom": cfg.phantom, "cycle_overrides": cfg.cycle,
              "theta": {"mu": mat.mu, "phi": mat.phi, "psi": mat.psi, "lam": "2 mu nu / (1 - 2 nu)"},
              "cycle": spec.__dict__ | {"waveform": None}, "quantities": list(QUANTITIES),
              "units": "mm, s, MPa; ef and thickening as fractions; errors in %", "complete": done}
    text = json.dumps(result, indent=1, default=float)
    name = Path(cfg.out).name if cfg.out else "beat_convergence.json"
    outputs(name).write_text(text)
    outputs(Path(name).stem + ".md").write_text(markdown(result))
    return {f"{k}/{q}": v.get("limit") for k, lim in limits.items() for q, v in lim.items()}


def markdown(result) -> str:
    """The result as Markdown tables: per ν, every run's values, errors against its series' limit and
    costs; the limits and observed orders; the checks against the reference limit."""
    lines = []
    for nu in sorted({r["nu"] for r in result["runs"]}):
        rows = [r for r in result["runs"] if r["nu"] == nu]
        lines += [f"### ν = {nu} (λ = {rows[0]['lam']:.4g} MPa), end-systole = gate {rows[0]['es_gate']}", "",
                  "| series | mesh | tets | nodes | EF | err | apex [mm] | err | thickening | err | cycle [s] | Jacobian [s] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if "failed" in r:
                lines.append(f"| {r['series']} | {r['mesh']} | {r['tets']} | {r['nodes']} | failed: {r['failed'][:60]} |")
                continue
            lim = result["richardson"].get(f"nu={nu}/{r['series']}", {})
            ok = [x for x in rows if x["series"] == r["series"] and "failed" not in x]
            i = ok.index(r)
            cells = []
            for q in QUANTITIES:
                e = lim.get(q, {}).get("error_pct")
                cells += [f"{r[q]:.4g}", f"{e[i]:+.1f} %" if e else "—"]
            j = f"{r['jacobian_s']:.2f}" if "jacobian_s" in r else "—"
            lines.append(f"| {r['series']} | {r['mesh']} | {r['tets']} | {r['nodes']} | " + " | ".join(cells)
                         + f" | {r['cycle_s']:.2f}{'*' if r.get('cycle_timed_once') else ''} | {j} |")
        lines += ["", "| series | EF limit (order) | apex limit [mm] (order) | thickening limit (order) |", "|---|---|---|---|"]
        for key, lim in result["richardson"].items():
            if not key.startswith(f"nu={nu}/"):
                continue
            cells = [f"{v['limit']:.4g} ({v['order']:.2f})" if v.get("limit") is not None else "none" for v in
                     (lim.get(q, {}) for q in QUANTITIES)]
            lines.append(f"| {key.split('/')[1]} | " + " | ".join(cells) + " |")
        checks = [c for c in result["checks"] if c["nu"] == nu]
        if checks:
            lines += ["", f"| check | mesh | tets | nodes | EF | apex [mm] | thickening | vs {result['reference']} limit "
                          "(EF, apex, thickening) | cycle [s] | Jacobian [s] |", "|---|---|---|---|---|---|---|---|---|---|"]
            for c in checks:
                if "failed" in c:
                    lines.append(f"| {c['series']} | {c['mesh']} | {c['tets']} | {c['nodes']} | failed: "
                                 f"{c['failed'][:90]} |")
                    continue
                e = ", ".join(f"{v:+.2f} %" if v is not None else "—" for v in c["error_pct_vs_limit"].values())
                j = f"{c['jacobian_s']:.2f}" if "jacobian_s" in c else "—"
                lines.append(f"| {c['series']} | {c['mesh']} | {c['tets']} | {c['nodes']} | {c['ef']:.4g} | "
                             f"{c['apex_mm']:.4g} | {c['thickening']:.4g} | {e} | {c['cycle_s']:.2f} | {j} |")
        lines.append("")
    return "\n".join(lines)


def _describe(r) -> str:
    j = f"  jac {r['jacobian_s']:.2f}s" if "jacobian_s" in r else ""
    vals = "  ".join(f"{q}={r['series_' + q][r['es_gate']]:.5g}" for q in QUANTITIES) if r.get("es_gate") is not None \
        else f"max ef={max(r['series_ef']):.5g} apex={max(r['series_apex_mm']):.5g}"
    return (f"ν={r['nu']} {r['series']:6s} {r['mesh']:18s} tets={r['tets']:6d} nodes={r['nodes']:6d} {vals}  "
            f"cycle {r['cycle_s']:.2f}s{j}")


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("config", nargs="?", default=None,
                    help="default: configs/beat_convergence.toml (--quick: its [quick] table)")
    ap.add_argument("--quick", action="store_true", help="the config's [quick] table: a few minutes")
    ap.add_argument("--out", default=str(ROOT / "results" / "beat_convergence" / "beat_convergence.json"),
                    help="the JSON file")
    args = ap.parse_args(argv)
    path = args.config or str(ROOT / "configs" / "beat_convergence.toml")
    tables = read_study(path)
    quick = tables.pop("quick", {})
    if args.quick:
        tables = {**tables, **quick, "name": quick.get("name", tables.get("name", "beat_convergence") + "_quick")}
    out = Path(args.out)
    data = {"name": "beat_convergence", **tables, "out": str(out)}
    out.parent.mkdir(parents=True, exist_ok=True)
    run_options("beat_convergence", data, outputs=str(out.parent), source=path)
    print(out, file=sys.stderr)


if __name__ == "__main__":
    main()
