"""The ``identify`` command: synthetic gated SPECT, surfaces, and the wall mesh.

    identify phantom [CONFIG.toml] --out STUDY [--seed N] [--no-noise] [--quiet]
    identify surfaces STUDY [--out SURFACES.h5] [--figure FIG.png] [--fwhm MM] [--frames 0,6] [--json M.json]
    identify mesh STUDY --elements N --out HEART.msh [--surfaces SURFACES.h5] [--frame 0] [--fwhm MM] [--verbose]
    identify fit [CONFIG.toml | STUDY] [--out DIR] [--overwrite] [--starts N] [--method lm|lbfgs|adam] [--quiet]
    identify view RESULTS_DIR [--host 127.0.0.1] [--port 8080] [--duration S]

``phantom`` builds the study of a phantom config (identify.phantom; every key has a default, see
configs/phantom_default.toml) and writes it by extension: ``.h5`` (with ground truth), ``.nii.gz``
(+ ``.json`` frame-time sidecar) or ``.dcm`` (NM multi-frame, counts only). ``surfaces``
reconstructs ENDO and EPI per frame (identify.surfaces), prints the cavity volume per frame and,
when the study has a ground truth, the surface distances and volume errors; ``--figure`` writes
the study figure (identify.figures). ``mesh`` meshes the wall of one frame (default 0, the
end-diastolic gate) with gmsh's advancing-front mesher (heartfem.shapes.from_surfaces) and
writes it with heartfem.write_mesh (.msh, .vtu, .xdmf).

Long steps show tqdm progress bars or lines on stderr (``--quiet`` turns them off); gmsh's own
output goes to a log file (``<mesh>.gmsh.log``, ``<fit out>/gmsh.log``) unless ``--verbose``.
Every output is checked before any work (its folder writable; the fit's folder locked and empty
unless ``--overwrite``) and written whole or not at all (heartfem.app.results). Exit status, as
for ``heartfem``: 0 done; 1 the simulation stopped (a forward run failed); 2 bad input — config,
study, mesh, number (e.g. ``--fwhm`` ≤ 0, an element target beyond this machine's memory), file,
output, usage, any ``OSError`` or decoding error — with ``identify: error: <message>`` on stderr
and no traceback; 130 interrupted (no output that looks complete is left).

``fit`` is the main job (identify.job): with no argument it synthesises the built-in patient
(known θ), reconstructs its surfaces, meshes the wall by advancing front, fits θ = (λ, μ, φ, ψ)
and prints true value, estimate and 95 % interval per parameter with the total time; ``--out``
(default ``results/identify``) receives summary.json, fitted.h5/.xdmf, loss.png, surfaces.png.
The argument is a fit config (.toml, configs/identify_heart.toml documents it) or a study file.

``view`` serves a fit's folder in the browser (identify.view, extra ``.[view]``): observed and
fitted surfaces per gate, the counts as slices with both contours, θ with its intervals.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from heartfem import write_mesh
from heartfem.app.cli import EPILOG, edge_error
from heartfem.app.results import OutputError, OutputFile, exit_process
from heartfem.app.schema import jsonable, x64
from heartfem.mesh import MeshError, cavity_volume
from heartfem.resources import BYTES_PER_TET, check_memory
from heartfem.shapes import from_surfaces
from heartfem.stepping import StabilityError

from .config import FitConfig, FitConfigError, PhantomConfigError, load_fit_config, load_phantom_config
from .figures import study_figure
from .formats import read_study, read_surfaces, write_study, write_surfaces
from .job import run_fit
from .phantom import make_phantom
from .spect import StudyError
from .surfaces import compare_to_truth, reconstruct
from .view import add_view_parser

__all__ = ["main", "console_main"]

PROG = "identify"


class _Usage(ValueError):
    pass


def _errors():
    return (StudyError, PhantomConfigError, FitConfigError, MeshError, OutputError, OSError, _Usage, ValueError)


def _positive(text: str) -> float:
    """argparse type: a finite number > 0 (``--fwhm``)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x > 0 and x != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of mm, got {text}")
    return x


def _outputs(*paths):
    """:class:`OutputFile` for each given path (None skipped), opened: checked before any work."""
    return [OutputFile(p).open() for p in paths if p]


def _bar(total, desc, quiet, unit="frame"):
    return tqdm(total=total, desc=desc, unit=unit, disable=True if quiet else None, file=sys.stderr, leave=False)


def _frames_arg(text, n):
    if text is None:
        return None
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise _Usage(f"--frames must be comma-separated frame indices, got {text!r}") from None
    bad = [f for f in out if not 0 <= f < n]
    if bad or not out:
        raise _Usage(f"--frames: indices must lie in 0..{n - 1}, got {text!r}")
    return out


# --------------------------------------------------------------------------------------------
# phantom
# --------------------------------------------------------------------------------------------


def _cmd_phantom(args) -> int:
    cfg = load_phantom_config(args.config)
    changes = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.no_noise:
        changes["scanner"] = {"noise": False}
    if changes:
        cfg = cfg.replace(**changes)
    bars = {}

    def progress(stage, done, total):
        if stage not in bars:
            bars[stage] = _bar(total, stage, args.quiet)
        bars[stage].n = done
        bars[stage].refresh()

    tic = time.perf_counter()
    with OutputFile(args.out) as f:  # checked before the work, written whole at the end
        try:
            study = make_phantom(cfg, progress=progress)
        finally:
            for b in bars.values():
                b.close()
        write_study(f.path, study)
    v = study.truth.cavity_volumes()
    g = study.grid
    print(f"{args.out}: {study.n_frames} frames of {g.shape[0]}×{g.shape[1]}×{g.shape[2]} voxels of "
          f"{g.spacing[0]:g} mm, FWHM {cfg.scanner.fwhm:g} mm, {'Poisson noise (seed %d)' % cfg.seed if cfg.scanner.noise else 'noise-free'}")
    print(f"  true cavity volume {v.max() / 1000:.1f} mL (ED) → {v.min() / 1000:.1f} mL (ES), "
          f"EF {100 * (v.max() - v.min()) / v.max():.1f} %; peak counts {study.images.max():.0f}; "
          f"{time.perf_counter() - tic:.1f} s")
    return 0


# --------------------------------------------------------------------------------------------
# surfaces
# --------------------------------------------------------------------------------------------


def _reconstruct(study, args, frames=None):
    frames = _frames_arg(getattr(args, "frames", None), study.n_frames) if frames is None else frames
    n = study.n_frames if frames is None else len(frames)
    bar = _bar(n, "surfaces", args.quiet)
    try:
        rec = reconstruct(study, fwhm=args.fwhm, frames=frames,
                          progress=lambda done, total: bar.update(1))
    finally:
        bar.close()
    return rec


def _cmd_surfaces(args) -> int:
    outs = _outputs(args.out, args.figure, args.json)  # before any work
    try:
        return _surfaces(args, outs)
    finally:
        for o in outs:
            o.abort()  # no-op once committed


def _surfaces(args, outs) -> int:
    where = dict(zip([p for p in (args.out, args.figure, args.json) if p], outs))
    study = read_study(args.study)
    tic = time.perf_counter()
    rec = _reconstruct(study, args)
    metrics = compare_to_truth(rec, study) if study.truth is not None else None
    if args.out:
        write_surfaces(where[args.out].path, rec, metrics)
    if args.figure:
        study_figure(study, rec, where[args.figure].path, metrics)
    vols = rec.cavity_volumes
    print(f"{args.study}: {len(rec.frames)} frames, σ_edge {rec.sigma:.2f} mm, {time.perf_counter() - tic:.1f} s")
    print("  frame  t [s]   cavity [mL]" + ("   true [mL]  endo [mm]  epi [mm]" if metrics else ""))
    for i, f in enumerate(rec.settings["frames"]):
        line = f"  {f:5d}  {rec.frame_times[i]:5.3f}  {vols[i] / 1000:10.2f}"
        if metrics:
            line += (f"  {metrics['cavity_true'][i] / 1000:10.2f}  {metrics['endo_mean'][i]:9.2f}"
                     f"  {metrics['epi_mean'][i]:8.2f}")
        print(line)
    print(f"  EF {100 * rec.ejection_fraction():.1f} %")
    if metrics:
        print(f"  mean surface distance {metrics['mean_distance']:.3f} mm = {metrics['mean_distance_voxels']:.3f} voxels; "
              f"largest cavity error {100 * metrics['max_abs_cavity_error']:.2f} %; true EF {100 * metrics['ef_true']:.1f} %")
    if args.json:
        with open(where[args.json].path, "w") as fh:
            json.dump(jsonable({"cavity_volume": vols, "frame_times": rec.frame_times,
                                 "metrics": metrics or {}, "settings": rec.settings}), fh, indent=1)
    for o in outs:
        o.commit()
    return 0


# --------------------------------------------------------------------------------------------
# mesh
# --------------------------------------------------------------------------------------------


def _cmd_mesh(args) -> int:
    if args.elements < 10:
        raise _Usage(f"--elements must be ≥ 10, got {args.elements}")
    check_memory(4.0 * BYTES_PER_TET * args.elements, f"--elements {args.elements:,}: a mesh of that many tets",
                 "ask for fewer elements")
    with OutputFile(args.out) as f:  # checked before any work, written whole (with its gmsh log)
        try:
            return _mesh(args, f.path)
        except MeshError as exc:
            raise MeshError(keep_log(exc, f.path.parent / f"{f.path.name}.gmsh.log", f.target.parent)) from None


def keep_log(exc, log: Path, where: Path) -> str:
    """The message of ``exc`` with gmsh's log moved out of a folder that is about to be removed
    (a failed output leaves nothing behind but the log that says why)."""
    msg = str(exc)
    if log.is_file():
        kept = where / log.name
        os.replace(log, kept)
        msg = msg.replace(str(log), str(kept))
    return msg


def _mesh(args, dest) -> int:
    if args.surfaces:
        rec = read_surfaces(args.surfaces)
        frames = list(rec.settings.get("frames", range(len(rec.frames))))
        if args.frame not in frames:
            raise StudyError(f"{args.surfaces}: frame {args.frame} was not reconstructed (frames {frames})")
        fs = rec.frames[frames.index(args.frame)]
    else:
        study = read_study(args.study)
        if not 0 <= args.frame < study.n_frames:
            raise _Usage(f"--frame must lie in 0..{study.n_frames - 1}, got {args.frame}")
        fs = _reconstruct(study, args, frames=[args.frame]).frames[0]
    log = dest.parent / f"{dest.name}.gmsh.log"
    bar = _bar(None, "advancing front", args.quiet, unit="try")

    def progress(k, h, n):
        bar.set_postfix_str(f"h = {h:.3g} mm → {n} tets (target {args.elements})")
        bar.update(1)

    try:
        mesh, info = from_surfaces(fs.endo, fs.epi, n_elements=args.elements, return_info=True, progress=progress,
                                   log=log, verbose=args.verbose)
    finally:
        bar.close()
    write_mesh(dest, mesh)
    q = info.quality
    print(f"{args.out}: {mesh.n_tets} tets ({100 * (mesh.n_tets - args.elements) / args.elements:+.1f} % of "
          f"{args.elements}), {mesh.n_nodes} nodes, size h = {info.size:.2f} mm after {len(info.tries)} tries, "
          f"{info.seconds:.1f} s")
    print(f"  quality: dihedral angles {q.min_dihedral_angle:.1f}°–{q.max_dihedral_angle:.1f}°, aspect ratio "
          f"R/3r median {q.median_aspect_ratio:.2f} max {q.max_aspect_ratio:.2f}")
    print(f"  wall volume {mesh.total_volume() / 1000:.2f} mL (surfaces {info.wall_volume / 1000:.2f} mL), "
          f"cavity {cavity_volume(mesh, 'ENDO') / 1000:.2f} mL (surfaces {fs.cavity_volume / 1000:.2f} mL); "
          f"face sets {', '.join(f'{k} {len(v)}' for k, v in mesh.face_sets.items())}")
    return 0


# --------------------------------------------------------------------------------------------
# fit
# --------------------------------------------------------------------------------------------


def _cmd_fit(args) -> int:
    src = args.config
    if src is not None and not str(src).endswith(".toml"):
        cfg, folder = FitConfig(study={"file": str(src)}), None
    else:
        cfg, folder = load_fit_config(src)
    changes = {}
    if args.starts is not None:
        changes["starts"] = args.starts
    if args.method is not None:
        changes["method"] = args.method
    if changes:
        data = cfg.model_dump()
        data["fit"].update(changes)
        cfg = FitConfig.from_dict(data, "command line")
    log = (lambda *a: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    print(f"identify fit: {cfg.name} ({'study ' + cfg.study.file if cfg.study.file else 'synthetic patient'}) "
          f"→ {args.out}", file=sys.stderr)
    report = run_fit(cfg, args.out, folder=folder, log=log, overwrite=args.overwrite, verbose=args.verbose)
    print(report.table())
    print(f"wrote {args.out}/summary.json")
    return 0


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Gated SPECT → LV surfaces → tet mesh (heartfem).",
                                epilog=EPILOG)
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile everything afresh (default: reuse compiled code from the cache folder, "
                        "$HEARTFEM_CACHE/xla; HEARTFEM_COMPILE_CACHE=0 also turns it off)")
    sub = p.add_subparsers(dest="command", required=True, metavar="{phantom,surfaces,mesh,fit,view}")
    a = sub.add_parser("phantom", help="synthesise a gated SPECT study from a phantom config")
    a.add_argument("config", nargs="?", help="phantom TOML (default: every default of identify.phantom)")
    a.add_argument("--out", required=True, help="study file: .h5, .nii/.nii.gz or .dcm")
    a.add_argument("--seed", type=int, help="override the config's noise seed")
    a.add_argument("--no-noise", action="store_true", help="write the expected counts (no Poisson noise)")
    a.add_argument("--quiet", action="store_true", help="no progress bars")
    a.set_defaults(run=_cmd_phantom, x64=True)  # the quasi-static cycle runs in float64
    b = sub.add_parser("surfaces", help="reconstruct ENDO/EPI surfaces and cavity volumes per frame")
    b.add_argument("study", help="study file (.h5, .nii/.nii.gz with .json sidecar, .dcm)")
    b.add_argument("--out", help="surfaces HDF5 to write")
    b.add_argument("--figure", help="study figure to write (png, pdf, svg)")
    b.add_argument("--fwhm", type=_positive, help="PSF FWHM [mm] > 0 (required if the study does not record it)")
    b.add_argument("--frames", help="comma-separated frame indices (default all)")
    b.add_argument("--json", help="write volumes and metrics as JSON")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(run=_cmd_surfaces)
    c = sub.add_parser("mesh", help="advancing-front tet mesh of the wall of one frame")
    c.add_argument("study", help="study file")
    c.add_argument("--elements", type=int, required=True, help="target tet count (the paper's heart: 1352)")
    c.add_argument("--out", required=True, help="mesh file (.msh, .vtu, .xdmf)")
    c.add_argument("--surfaces", help="use surfaces from this HDF5 (identify surfaces --out) instead of "
                                      "reconstructing")
    c.add_argument("--frame", type=int, default=0, help="frame to mesh (default 0, end-diastole)")
    c.add_argument("--fwhm", type=_positive, help="PSF FWHM [mm] > 0 if the study does not record it")
    c.add_argument("--quiet", action="store_true")
    c.add_argument("--verbose", action="store_true", help="gmsh's output on the terminal (default: OUT.gmsh.log)")
    c.set_defaults(run=_cmd_mesh)
    d = sub.add_parser("fit", help="fit λ, μ, φ, ψ to a gated study (default: the built-in synthetic patient)")
    d.add_argument("config", nargs="?", help="fit config (.toml) or a study file (default: built-in patient)")
    d.add_argument("--out", default="results/identify",
                   help="output folder (default results/identify); refused if not empty, unless --overwrite")
    d.add_argument("--overwrite", action="store_true", help="replace a non-empty --out (the whole folder)")
    d.add_argument("--verbose", action="store_true", help="gmsh's output on the terminal (default: OUT/gmsh.log)")
    d.add_argument("--starts", type=int, help="override fit.starts")
    d.add_argument("--method", choices=("lm", "lbfgs", "adam"), help="override fit.method")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.set_defaults(run=_cmd_fit, x64=True)  # identification defaults to float64 (DESIGN.md 5)
    add_view_parser(sub)
    return p


def main(argv=None, *, compile_cache: bool = False) -> int:
    """Run the command line; returns the exit status (module docstring: 0, 1, 2, 130).
    ``compile_cache``: use JAX's persistent compilation cache (the console script's default,
    :func:`heartfem.app.defaults.use_compilation_cache`) unless ``--no-compile-cache``."""
    parser = _parser()
    args = parser.parse_args(argv)
    if compile_cache and not args.no_compile_cache:
        from heartfem.app.defaults import use_compilation_cache
        use_compilation_cache()
    try:
        with x64(getattr(args, "x64", False)):  # float64 for the commands that need it, restored after
            return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no output was written", file=sys.stderr)
        return 130
    except StabilityError as exc:  # a forward run stopped (also ConvergenceError: Newton failed)
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except _errors() as exc:
        print(f"{PROG}: error: {edge_error(exc)}", file=sys.stderr)
        return 2


def console_main() -> None:
    """The ``identify`` console script: :func:`main`, then the process exits with its status."""
    exit_process(main(compile_cache=True))


if __name__ == "__main__":  # pragma: no cover
    console_main()
