"""The main job: a gated SPECT study in, the patient's θ = (λ, μ, φ, ψ) with uncertainty out.

    study (a synthetic phantom with known θ, or a user's file)
      → surfaces per frame (identify.surfaces.reconstruct)
      → wall mesh from the frame-0 surfaces by advancing front (heartfem.shapes.from_surfaces),
        or the user's own mesh read from ``mesh.path`` (in the study's world coordinates, checked
        against the frame-0 surfaces: :func:`file_mesh`)
      → the cycle simulated for θ (identify.observe.CycleModel) → residuals to the surfaces
      → fit (identify.fit: Levenberg–Marquardt from several starts by default)
      → Laplace uncertainty, summary.json, fitted trajectory (HDF5, XDMF), loss curve, figure;
        with the trajectory the observed surfaces (observed.h5) and the counts (study.h5) for ``identify view``.

:class:`~identify.config.FitConfig` (:mod:`identify.config`) is the TOML file
(``configs/identify_heart.toml`` documents every key; every key has a default, so an empty file —
or none — runs the built-in synthetic patient). Errors in the config name the file and the dotted
key (:class:`~identify.config.FitConfigError`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from heartfem import Params, Trajectory
from heartfem._compat import moved_names
from heartfem.app.config import resolve_file
from heartfem.app.defaults import cache_dir
from heartfem.app.results import ResultsFolder
from heartfem.app.schema import jsonable
from heartfem.resources import BYTES_PER_TET, check_memory
from heartfem.io import write_hdf5, write_xdmf
from heartfem.mesh import MeshError, TetMesh
from heartfem.shapes import from_surfaces

from .config import FitConfig, FitConfigError, PhantomConfig, PhantomConfigError, load_phantom_config
from .figures import fit_figure, loss_figure
from .fit import NAMES, SYMBOLS
from .formats import read_study, write_study, write_surfaces
from .geometry import point_to_surface
from .counts import CountsModel, fit_counts
from .estimate import fit_cycle, nuisance_of
from .observe import CycleModel, CycleSpec, Observation, check_gates, heart_frame
from .phantom import cached_phantom
from .regional import fit_defect, regional_params, true_regions
from .surfaces import reconstruct

__all__ = ["run_fit", "FitReport", "file_mesh", "MESH_FILE_TOLERANCE", "MESH_FILE_SETS"]

MESH_FILE_TOLERANCE = 2.0
"""How far a ``mesh.path`` mesh's ENDO and EPI nodes may lie from the frame-0 reconstructed
surfaces: RMS, in voxels of the study (:func:`file_mesh`)."""

#: the face sets the cycle model needs of a mesh (identify.observe.CycleModel: the ENDO pressure,
#: the ENDO/EPI residuals, the BASE support); an APEX node set is used when there is one
MESH_FILE_SETS = ("ENDO", "EPI", "BASE")

# moved names, kept one release: the config schemas are identify.config
__getattr__ = moved_names(__name__, {name: "identify.config" for name in (
    "load_fit_config", "ThetaConfig", "StudyConfig", "MeshConfig", "ForwardConfig", "RegionsConfig", "FitOptions",
    "OutputConfig")})


def _phantom_config(cfg: FitConfig, folder: Path | None) -> PhantomConfig:
    ph = cfg.study.phantom
    if ph is None:
        return PhantomConfig()
    if isinstance(ph, dict):
        try:
            return PhantomConfig.from_dict(ph, source="study.phantom")
        except PhantomConfigError as exc:
            raise FitConfigError(str(exc)) from None
    p = Path(ph)
    if not p.is_absolute() and folder is not None:
        p = folder / p
    return load_phantom_config(p)


class FitReport(dict):
    """The summary (what summary.json holds) plus ``table()`` for the terminal."""

    def table(self) -> str:
        true = self.get("true")
        lines = [f"{'':10}{'true':>11}{'estimate':>12}{'95 % interval':>27}"]
        for k in self.get("names", NAMES):
            t = f"{true[k]:11.4g}" if true and k in true else f"{'—':>11}"
            lo, hi = self["ci95"][k]
            ci = f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(lo) else "not identified"
            lines.append(f"{SYMBOLS.get(k, k):10}{t}{self['estimate'][k]:12.4g}{ci:>27}")
        spread = (f"deviance / dof {self['dispersion']:.3g}" if self.get("loss_kind") == "counts" else
                  f"residual sd {self['sigma_mm']:.3f} mm")
        lines.append(f"{self['n_frames']} frames, loss {self['loss']:.4g}{'' if self.get('loss_kind') == 'counts' else ' mm²'}, {spread}, "
                     f"{self['method']} stopped on '{self['reason']}' after {self['iterations']} iterations; "
                     f"{self['seconds']:.1f} s in all")
        lines.extend("  " + s for s in self["statements"])
        reg = self.get("regional")
        if reg and "estimate" in reg:
            name = f"{reg['field']}_ratio"
            lines.append(f"regional fit ({reg['method']}, {reg['tets']['defect']} defect tets, "
                         f"{reg['iterations']} iterations, {reg['seconds']:.1f} s):")
            names = list(NAMES) + [name]
            for k in names:
                t = reg.get("true_ratio") if k == name else (true[k] if true else None)
                t = f"{t:11.4g}" if t is not None else f"{'—':>11}"
                lo, hi = reg["ci95"][k]
                ci = f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(lo) else "not identified"
                label = f"{SYMBOLS[reg['field']]}d/{SYMBOLS[reg['field']]}" if k == name else SYMBOLS[k]
                lines.append(f"{label:10}{t}{reg['estimate'][k]:12.4g}{ci:>27}")
        if reg:
            lines.extend("  " + s for s in reg["statements"][:1])
        return "\n".join(lines)


def run_fit(cfg: FitConfig | None = None, out: str | os.PathLike | None = None, *, folder: Path | None = None,
            progress=None, log=print, overwrite: bool = False, verbose: bool = False) -> FitReport:
    """Run the whole job (module docstring); writes ``out/summary.json`` and the other outputs when
    ``out`` is given. ``progress(stage, info)`` is called as stages finish; ``log`` prints lines.

    ``out`` is written through :class:`heartfem.app.results.ResultsFolder`: checked and locked
    before any work (:class:`~heartfem.app.results.OutputError` if it is not writable, in use, or
    not empty without ``overwrite``), complete or absent at the end.  gmsh's output goes to
    ``out/gmsh.log`` (to the terminal with ``verbose``)."""
    cfg = FitConfig() if cfg is None else cfg
    if not jax.config.jax_enable_x64:
        raise RuntimeError("identification runs in float64: enable jax_enable_x64 before run_fit "
                           "(the identify command does)")
    if cfg.mesh.path is not None and not cfg.mesh.resolve_path(folder).is_file():  # before any work
        cfg.mesh.read(folder, source=f"fit config {cfg.name!r}", error=FitConfigError)  # raises: no such file
    if cfg.mesh.path is None:  # a mesh file's size is checked once it is read (file_mesh)
        check_memory(4.0 * (10.0 if cfg.mesh.order == 2 else 1.0) * BYTES_PER_TET * cfg.mesh.elements,
                     f"mesh.elements = {cfg.mesh.elements:,}: the wall mesh", "ask for fewer elements")
    if out is None:
        return _run_fit(cfg, None, None, folder, progress, log, verbose)
    with ResultsFolder(out, overwrite=overwrite) as rf:
        try:
            return _run_fit(cfg, rf.path, Path(out), folder, progress, log, verbose)
        except MeshError as exc:  # the folder is removed: keep gmsh's log beside it
            log_path, kept = rf.path / "gmsh.log", Path(out).parent / f"{Path(out).name}.gmsh.log"
            if log_path.is_file():
                os.replace(log_path, kept)
                raise MeshError(str(exc).replace(str(log_path), str(kept))) from None
            raise


def _run_fit(cfg, dest, out, folder, progress, log, verbose) -> FitReport:
    say = log or (lambda *a: None)
    stages = {}
    tic0 = tic = time.perf_counter()

    def stage(name):
        nonlocal tic
        now = time.perf_counter()
        stages[name] = now - tic
        tic = now
        say(f"  {name}: {stages[name]:.1f} s")
        if progress is not None:
            progress(name, stages[name])

    # 1. the study
    if cfg.study.file:
        p = Path(cfg.study.file)
        if not p.is_absolute() and folder is not None:
            p = folder / p
        study = read_study(p)
        truth = study.truth  # a synthetic study file keeps its ground truth; a patient's has none
    else:
        study, how = cached_phantom(_phantom_config(cfg, folder))  # the same config and code: the same study
        say(f"  the synthetic study: {how} (cache {cache_dir('phantoms')})")
        truth = study.truth
    if cfg.fit.regions is not None and cfg.fit.regions.source == "truth" and truth is None:
        raise FitConfigError(f"fit.regions.source = 'truth' needs a synthetic study with ground truth; "
                             f"{study.source} has none")
    rr = cfg.study.rr or (study.meta or {}).get("rr_s")
    F, rr = check_gates(study.frame_times, rr, study.source)
    stage("study")

    # 2. surfaces, 3. mesh
    rec = reconstruct(study, fwhm=cfg.study.fwhm)
    stage("surfaces")
    axis = heart_frame(rec)
    f0 = rec.frames[0]
    if cfg.mesh.path is not None:
        mesh, mesh_info = file_mesh(cfg, folder, rec, axis, float(np.mean(study.grid.spacing)))
        say(f"    mesh {mesh_info['path']}: {mesh.n_tets} tets, {mesh.n_nodes} nodes, order {mesh.order}; "
            f"RMS distance to the frame-0 surfaces ENDO {mesh_info['rest_rms_mm']['ENDO']:.2f} mm, "
            f"EPI {mesh_info['rest_rms_mm']['EPI']:.2f} mm")
    else:
        mesh = from_surfaces((axis.to_local(f0.endo.vertices), f0.endo.triangles),
                             (axis.to_local(f0.epi.vertices), f0.epi.triangles), n_elements=cfg.mesh.elements,
                             order=cfg.mesh.order,
                             progress=lambda k, h, n: say(f"    mesh try {k}: size h = {h:.3g} mm → {n} tets "
                                                          f"(target {cfg.mesh.elements})"),
                             log=None if dest is None else dest / "gmsh.log", verbose=verbose)
        mesh_info = {"source": "advancing front"}
    stage("mesh")

    # 4. forward model and observations
    fw = cfg.forward
    wave = {} if fw.waveform_phase is None else {"waveform": (tuple(fw.waveform_phase), tuple(fw.waveform_value))}
    spec = CycleSpec(frames=F, rr=rr, substeps=fw.substeps, base=fw.base, density=fw.density,
                     dynamics=fw.dynamics, **wave, **fw.beat())
    names = NAMES + spec.nuisance_names  # θ, then the beat's nuisances (the active beat's T_max, R_p, C)
    model = CycleModel(mesh, spec)
    frames = cfg.fit.frames
    if frames is not None and any(not 0 <= g < F for g in frames):
        raise FitConfigError(f"fit.frames: gate indices must lie in 0..{F - 1}, got {frames}")
    obs = Observation.from_reconstruction(rec, axis, frames, cfg.fit.frame_weights, source=study.source)
    if cfg.fit.rest_offset:  # each surface node's distance at rest to the surfaces the mesh was built from
        obs = obs.with_rest_offset(model, axis.to_local(f0.endo.vertices)[np.asarray(f0.endo.triangles)],
                                   axis.to_local(f0.epi.vertices)[np.asarray(f0.epi.triangles)])
    ini = cfg.fit.initial
    n_starts = cfg.fit.starts

    def report(k, it, loss, z):
        say(f"    start {k}: iteration {it}: loss {loss:.5g}, " + _values(names, z))

    def begin(k, z):
        first = " (its first iteration compiles the residual Jacobian)" if k == 0 else ""
        say(f"    start {k + 1} of {n_starts} ({cfg.fit.method}) from " + _values(names, z) + first)

    # 5. the estimate, then its uncertainty (Laplace; the residuals' correlation; the pressure scale)
    if cfg.fit.loss == "counts":  # the counts themselves (identify.counts), not the surfaces
        return _report_counts(cfg, dest, model, study, axis, rec, obs, truth, F, mesh, mesh_info, stages, stage,
                              tic0, say, report)
    fitted = fit_cycle(model, obs, (ini.lam, ini.mu, ini.phi, ini.psi), method=cfg.fit.method, starts=n_starts,
                       spread=cfg.fit.spread, max_iter=cfg.fit.max_iter, max_step=cfg.fit.max_step,
                       huber=cfg.fit.huber, correlated=cfg.fit.correlated, nuisance_sd=cfg.fit.nuisance_sd,
                       prior_sigma=cfg.fit.prior_sigma, progress=report, on_start=begin, on_stage=stage)
    best, unc, infl, corr_info, n_prior = (fitted.best, fitted.unc, fitted.inflation, fitted.correlation,
                                           fitted.best.r.size - fitted.n_data)
    regional = None
    if cfg.fit.regions is not None:
        rc = cfg.fit.regions
        given = true_regions(truth, axis, mesh, rc.field)[0].astype(np.int32) if rc.source == "truth" else None
        model_r = CycleModel(mesh, spec, checkpoint=True) if rc.method == "lbfgs" else model

        def report_r(it, loss, z):
            say(f"    regional: iteration {it}: loss {loss:.5g}, θ = " + ", ".join(f"{v:.4g}" for v in np.exp(z)))

        regional = fit_defect(model_r, rec, axis, obs, best.z[:4], sigma=unc.sigma, inflation=infl,
                              nuisance=nuisance_of(best.z),
                              threshold=rc.threshold, field=rc.field, prior_sd=rc.prior_sd, method=rc.method,
                              huber=cfg.fit.huber, max_iter=rc.max_iter, truth=truth, regions=given,
                              progress=report_r)
        stage("regional")
    seconds = time.perf_counter() - tic0
    est = dict(zip(names, np.exp(best.z).tolist()))
    summary = FitReport(
        name=cfg.name, names=list(names), estimate=est, ci95={k: list(v) for k, v in unc.ci95.items()},
        true=_true_values(truth, names),
        seconds=seconds, n_frames=int(F), loss=float(best.loss), method=best.method, reason=best.reason,
        iterations=int(best.iterations), converged=bool(best.converged), sigma_mm=unc.sigma,
        n_residuals=int(best.r.size - n_prior), statements=unc.statements, uncertainty=unc.as_dict(),
        stages=stages, evaluations=fitted.evaluations, residual_correlation=corr_info, mesh={"tets": mesh.n_tets, "nodes": mesh.n_nodes, "order": mesh.order, **mesh_info},
        starts=[{"initial": dict(zip(names, np.exp(r.start).tolist())), "estimate": dict(zip(names, r.theta.tolist())),
                 "loss": r.loss, "reason": r.reason, "iterations": r.iterations} for r in best.runs],
        loss_history=[float(v) for v in best.history], runs_history=[[float(v) for v in r.history] for r in best.runs],
        study=study.source, config=cfg.model_dump(mode="json"),
    )
    if regional is not None:
        summary["regional"] = regional
    return _finish(summary, dest, tic0, cfg, model, axis, best, rec, obs, study)


def _report_counts(cfg, dest, model, study, axis, rec, obs, truth, F, mesh, mesh_info, stages, stage, tic0,
                   say, report) -> FitReport:
    """Step 5 of the job for ``fit.loss = "counts"``: θ, the beat's nuisances and the activity fitted
    to the study's counts (:func:`identify.counts.fit_counts`), then the summary and the outputs."""
    co, ini = cfg.fit.counts, cfg.fit.initial
    cm = CountsModel(model, study, axis, uptake=co.uptake, fwhm=cfg.study.fwhm, fit_fwhm=co.fwhm, margin=co.margin,
                     gate_average=co.gate_average, frames=cfg.fit.frames, wall=co.wall)
    say(f"    counts: {len(cm.frames)} gates × {int(np.prod(cm.grid.shape)):,} voxels (grid cropped to "
        f"{cm.grid.shape}), {sum(cm.projector.n_points):,} quadrature points per mesh")
    say("    Levenberg–Marquardt on the deviance residuals (its first iteration compiles the Jacobian)")
    fitted = fit_counts(cm, (ini.lam, ini.mu, ini.phi, ini.psi), nuisance_sd=cfg.fit.nuisance_sd,
                        max_iter=cfg.fit.max_iter, max_step=cfg.fit.max_step, progress=report)
    stage("fit")
    best, unc, names = fitted.best, fitted.unc, fitted.names
    seconds = time.perf_counter() - tic0
    summary = FitReport(
        name=cfg.name, names=list(names), estimate=dict(zip(names, cm.values(best.z).tolist())),
        ci95={k: list(v) for k, v in unc.ci95.items()}, true=_true_values(truth, names), loss_kind="counts",
        seconds=seconds, n_frames=int(F), loss=float(best.loss), method=best.method, reason=best.reason,
        iterations=int(best.iterations), converged=bool(best.converged), sigma_mm=None,
        dispersion=fitted.dispersion, n_residuals=fitted.n_data, statements=unc.statements,
        uncertainty=unc.as_dict(), stages=stages, evaluations=fitted.evaluations,
        counts={"grid": list(cm.grid.shape), "gates": list(cm.frames), "points": list(cm.projector.n_points),
                "uptake": co.uptake, "fwhm_mm": cm.fwhm, "fit_fwhm": co.fwhm, "gate_average": co.gate_average},
        mesh={"tets": mesh.n_tets, "nodes": mesh.n_nodes, "order": mesh.order, **mesh_info},
        starts=[{"initial": dict(zip(names, cm.values(best.start).tolist())),
                 "estimate": dict(zip(names, cm.values(best.z).tolist())), "loss": best.loss, "reason": best.reason,
                 "iterations": best.iterations}],
        loss_history=[float(v) for v in best.history], runs_history=[[float(v) for v in best.history]],
        study=study.source, config=cfg.model_dump(mode="json"),
    )
    mech = dataclasses.replace(best, z=best.z[:4 + len(model.spec.nuisance_names)])
    return _finish(summary, dest, tic0, cfg, model, axis, mech, rec, obs, study,
                   rest=cm.rest(jnp.asarray(best.z[:cm.n_mech])))


def _finish(summary, dest, tic0, *outputs, rest=None) -> FitReport:
    """The job's last step for either loss: the outputs (:func:`_write_outputs` of ``outputs``) and
    summary.json in ``dest`` (none without it), the total time updated."""
    if dest is not None:
        _write_outputs(Path(dest), summary, *outputs, rest=rest)
        summary["seconds"] = time.perf_counter() - tic0
        with open(Path(dest) / "summary.json", "w") as fh:
            json.dump(jsonable(dict(summary)), fh, indent=1)
    return summary


def _values(names, z) -> str:
    return ", ".join(f"{SYMBOLS.get(k, k)} = {v:.4g}" for k, v in zip(names, np.exp(np.asarray(z))))


def _true_values(truth, names) -> dict | None:
    """A synthetic study's true θ and, for the active beat, the true T_max, R_p, C of its phantom
    config (scene units); None for a patient's study."""
    if truth is None:
        return None
    out = dict(zip(NAMES, np.asarray(truth.params, float).tolist()))
    cycle = (truth.info or {}).get("config", {}).get("cycle")
    if cycle is not None and len(names) > 4:
        from .config import CycleConfig

        beat = CycleConfig(**cycle).beat()
        out.update({k: float(beat[k]) for k in names[4:] if k in beat})
    uptake = (truth.info or {}).get("config", {}).get("uptake")
    if uptake is not None and "blood" in names:  # the counts loss's activity, relative to healthy wall (1)
        out.update(blood=float(uptake["blood"]), background=float(uptake["background"]))
        if uptake.get("defect") is None:  # a uniform wall: every uptake factor 1
            out.update({k: 1.0 for k in names if k.startswith("uptake_")})
    return out


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _data_files(path: Path) -> list[Path]:
    """The HDF5 files an XDMF file's ``Format="HDF"`` data items name (they hold its arrays)."""
    if path.suffix.lower() != ".xdmf":
        return []
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return []
    names = {(e.text or "").strip().partition(":")[0].strip() for e in root.iter()
             if e.tag.rsplit("}", 1)[-1] == "DataItem" and e.get("Format") == "HDF"}
    files = [Path(n) if Path(n).is_absolute() else path.parent / n for n in sorted(names) if n]
    return [f for f in files if f.is_file()]


def _file_record(path: Path) -> dict:
    """``{"path", "sha256"}`` of a file, with ``"data"`` {name: sha256} of the HDF5 files an XDMF names."""
    rec = {"path": str(path.resolve()), "sha256": _sha256(path)}
    data = _data_files(path)
    if data:
        rec["data"] = {str(f.resolve()): _sha256(f) for f in data}
    return rec


def file_mesh(cfg: FitConfig, folder: Path | None, rec, axis, voxel: float,
              tolerance: float = MESH_FILE_TOLERANCE) -> tuple[TetMesh, dict]:
    """The wall mesh of ``cfg.mesh.path`` (read as ``heartfem run`` reads one: ``markers``,
    ``facets``; relative to the config's ``folder``), moved into the heart frame of ``axis``.

    The file's nodes are in the study's world (scanner) coordinates [mm] — the frame of its images
    and of the surfaces reconstructed from them — and any order (4- or 10-node tets). Refused with
    a :class:`~identify.config.FitConfigError` naming the file: a missing file; a missing or empty
    face set of :data:`MESH_FILE_SETS` (listing the sets found); ENDO or EPI nodes whose RMS
    distance to the frame-0 reconstructed surfaces ``rec.frames[0]`` exceeds ``tolerance`` voxels
    (``voxel`` [mm]: the study's), giving the distances, and saying so when the mesh fits those
    surfaces in the heart frame instead. Returns (mesh in the heart frame, summary record: source,
    path, sha256 of the file and of the HDF5 files it names, the RMS distances [mm])."""
    where = f"fit config {cfg.name!r}"
    world = cfg.mesh.read(folder, source=where, error=FitConfigError)
    path = cfg.mesh.resolve_path(folder)
    missing = [k for k in MESH_FILE_SETS if len(world.face_sets.get(k, ())) == 0]
    if missing:
        hint = ("" if cfg.mesh.markers is not None else
                " (a FEniCS XDMF's facet values are named by mesh.markers = {ENDO = 1, EPI = 2, BASE = 3})")
        raise FitConfigError(
            f"{path}: the fit needs the face sets {', '.join(MESH_FILE_SETS)}; "
            + ", ".join(f"{k} is {'empty' if k in world.face_sets else 'missing'}" for k in missing)
            + f" (face sets found: {sorted(world.face_sets) or 'none'}; node sets: {sorted(world.node_sets) or 'none'})"
            + hint)
    check_memory(4.0 * (10.0 if world.order == 2 else 1.0) * BYTES_PER_TET * world.n_tets,
                 f"mesh.path {path}: {world.n_tets:,} tets", "give a coarser mesh")
    f0 = rec.frames[0]
    surfaces = {"ENDO": f0.endo, "EPI": f0.epi}

    def rms(points):  # RMS distance [mm] of each set's nodes to the frame-0 surface of its name (world)
        return {k: float(np.sqrt(np.mean(point_to_surface(points[world.face_set_nodes(k)], s.vertices,
                                                          s.triangles) ** 2))) for k, s in surfaces.items()}

    dist = rms(np.asarray(world.points))
    limit = tolerance * voxel
    if not all(v <= limit for v in dist.values()):  # NaN too
        as_local = rms(axis.to_world(world.points))
        lo, hi = np.asarray(world.points).min(axis=0), np.asarray(world.points).max(axis=0)
        both = np.concatenate([f0.endo.vertices, f0.epi.vertices])
        msg = (f"{path}: the mesh's surfaces lie far from the study's frame-0 surfaces: RMS distance of its ENDO "
               f"nodes {dist['ENDO']:.3g} mm, EPI nodes {dist['EPI']:.3g} mm (at most {tolerance:g} voxels "
               f"= {limit:.3g} mm); the mesh must be in the study's world (scanner) coordinates in mm. "
               f"Its nodes span {np.round(lo, 1).tolist()} to {np.round(hi, 1).tolist()}, the surfaces "
               f"{np.round(both.min(axis=0), 1).tolist()} to {np.round(both.max(axis=0), 1).tolist()}")
        if all(v <= limit for v in as_local.values()):
            msg += (f"; it does fit them in the heart frame (RMS {as_local['ENDO']:.3g} / {as_local['EPI']:.3g} mm): "
                    "give it in world coordinates (identify.surfaces.LVAxis.to_world)")
        raise FitConfigError(msg)
    mesh = TetMesh(axis.to_local(world.points), world.tets, dict(world.node_sets), dict(world.face_sets))
    info = {"source": "file", **_file_record(path), "rest_rms_mm": dist}
    if cfg.mesh.facets is not None:
        info["facets"] = _file_record(resolve_file(cfg.mesh.facets, folder))
    return mesh, info


def _write_outputs(out: Path, summary, cfg, model, axis, best, rec, obs, study, rest=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    reg = summary.get("regional")
    if reg and "estimate" in reg:  # the regional model is the better one: its trajectory is written
        z = np.log([reg["estimate"][k] for k in (*NAMES, f"{reg['field']}_ratio")])
        theta = regional_params(jnp.asarray(z), np.asarray(reg["regions"], np.int32), reg["field"])
    else:
        theta = Params(*jnp.exp(jnp.asarray(best.z[:4])))
    nuisance = nuisance_of(best.z)
    x = np.asarray(model.positions(theta, nuisance, nan_if_failed=False, rest=rest))
    t = model.spec.gate_times
    xw = axis.to_world(x)
    m = model.mesh
    world = TetMesh(axis.to_world(m.points), m.tets, dict(m.node_sets), dict(m.face_sets))
    dt = t[1] - t[0]
    v = np.gradient(xw, dt, axis=0)
    traj = Trajectory(t, xw, v, np.int32(-1))
    if cfg.output.trajectory:
        attrs = {"estimate": summary["estimate"], "ci95": summary["ci95"]}
        if reg and "estimate" in reg:
            attrs["regional"] = {"estimate": reg["estimate"], "ci95": reg["ci95"], "field": reg["field"],
                                 "regions": reg["regions"]}
        write_hdf5(out / "fitted.h5", world, traj, attrs=attrs)
        write_xdmf(out / "fitted.xdmf", world, traj)
        # what the fit was fitted to, so the folder can be viewed on its own (identify view):
        # the observed surfaces of every gate and the counts (the ground truth is in summary.json)
        write_surfaces(out / "observed.h5", rec)
        write_study(out / "study.h5", dataclasses.replace(study, truth=None))
    if cfg.output.figures:
        loss_figure(summary, out / "loss.png")
        fit_figure(rec, axis, model, x, obs, out / "surfaces.png", title=summary["name"])
