"""The default gated-SPECT phantom: a human-sized idealised LV and its cardiac cycle from heartfem.

Geometry
--------
:func:`lv_mesh` is :func:`heartfem.shapes.lv_ellipsoid`'s structured topology (same node and tet
numbering, sets ENDO, EPI, BASE, APEX) with the points recomputed for any truncated-ellipsoid
pair ``x = r_s sin t cos s, y = r_s sin t sin s, z = r_l cos t`` (MODEL.md §8). The default,
:data:`~identify.config.HUMAN_LV`, is the Land et al. benchmark LV made human-sized: endocardium
(r_s, r_l) = (25, 60) mm, epicardium (35, 70) mm, base plane z = +15 mm: 85 mm from the epicardial
apex to the base, a 10 mm wall at the equator and at the apex, cavity 107.4 mL, wall 142.2 mL. This is the
**end-diastolic** shape: the beat's stress-free reference at the R wave.

Cycle
-----
The truth's beat is :class:`identify.observe.CycleModel`'s — the model :mod:`identify.fit`
identifies — on a richer discretization than the fit's: the phantom's own structured mesh, 6 BDF2
steps per gate (the fit's default: 4), and a ±70° fibre helix where the fit assumes ±60°. By
default the wall contracts along its fibres against a Windkessel aorta (``cycle.load = "active"``;
θ = λ 0.5, μ 0.02, φ 0.05, ψ 1.25e-3, T_max 0.3 MPa: EF ≈ 0.54 and a peak pressure ≈ 117 mmHg above
EDP on the 12 × 6 × 2 P2 wall, docs/identify.md); ``cycle.load = "suction"`` gives the paper's
passive wall pulled in by ``p_sys`` (configs/phantom_suction.toml). A scanner sums its counts over
each gate's window: the truth renders ``cycle.samples`` positions inside every window (of
``cycle.beats`` beats whose R–R varies by ``cycle.rr_sd``) and averages their images; the stored
frames are the gate-mean positions (:func:`gated_cycle`). Units: mm, s, MPa and t/mm³.
``cycle.dynamics = "quasistatic"`` gives an equilibrium per step instead (φ, ψ then play no role).

The config schema (:class:`~identify.config.PhantomConfig`, its sections and loader) is
:mod:`identify.config`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path

import jax
import numpy as np

import heartfem
from heartfem import Params
from heartfem._compat import moved_names
from heartfem.mesh import TetMesh
from heartfem.shapes import base_graded_levels, truncated_ellipsoid_volume, truncated_ellipsoid_wall

from .config import HUMAN_LV, CycleConfig, DefectConfig, GeometryConfig, MaterialConfig, PhantomConfig, PhantomConfigError
from .observe import CycleModel, CycleSpec, volume_waveform
from .spect import GroundTruth, Grid, Study, closed_surfaces, expected_counts, poisson_counts, render_frame

__all__ = [
    "lv_mesh",
    "TET10_SPLIT",
    "linear_view",
    "lv_volumes",
    "GatedCycle",
    "gated_cycle",
    "rotation_to",
    "make_phantom",
    "cached_phantom",
    "phantom_motion",
    "defect_mask",
    "defect_uptake",
    "element_params",
]

# moved names, kept one release: the config schemas are identify.config (the waveform is identify.observe's)
__getattr__ = moved_names(__name__, {name: "identify.config" for name in (
    "load_phantom_config", "PlacementConfig", "UptakeConfig", "ScannerConfig", "Pair", "Vec3")})

def lv_mesh(
    endo=HUMAN_LV["endo"],
    epi=HUMAN_LV["epi"],
    base_z: float = HUMAN_LV["base_z"],
    n_circ: int = 24,
    n_long: int = 12,
    n_trans: int = 2,
    order: int = 1,
    base_grading: float = 0.0,
) -> TetMesh:
    """Truncated-ellipsoid LV wall [mm] with lv_ellipsoid's topology and sets (module docstring):
    :func:`heartfem.shapes.truncated_ellipsoid_wall` with the human-sized default.

    Args:
        endo, epi: (r_s, r_l) of the endo- and epicardial ellipsoids; the radii of the
            transmural levels are interpolated linearly between them.
        base_z: base plane; must satisfy |base_z| < endo r_l. The apex points to −z.
        n_circ, n_long, n_trans: cells around, apex to base, and through the wall
            (n_trans · n_circ · (6 n_long − 3) tets).
        order: 1 (4-node tets), or 2: 10-node tets, every mid-edge node at the wall map's image
            of its edge's mean parameters — isoparametric curved tets whose ENDO and EPI mid nodes
            lie on the true ellipsoids; the vertices are the order-1 mesh's.
        base_grading: g of :func:`heartfem.shapes.base_graded_levels`: rings finer toward the
            base, the last cell e^(−g) times the first (0: uniform in arc length).

    Returns:
        TetMesh with face sets ENDO, EPI, BASE (outward) and node set APEX, like
        :func:`heartfem.shapes.lv_ellipsoid`; its cavity volume converges to
        ``truncated_ellipsoid_volume(*endo, base_z)``.
    """
    u = None if base_grading == 0 else base_graded_levels(n_long, base_grading)
    return truncated_ellipsoid_wall(endo, epi, base_z, n_circ, n_long, n_trans, order=order, u_levels=u,
                                    name="lv_mesh")


#: the eight linear tets of a 10-node tet (meshio order: vertices 0–3, mid nodes 01, 12, 02, 03, 13, 23 =
#: 4–9): four corner tets and the inner octahedron cut along its diagonal 02–13 (nodes 6–8)
TET10_SPLIT = ((0, 4, 6, 7), (4, 1, 5, 8), (6, 5, 2, 9), (7, 8, 9, 3), (6, 8, 4, 5), (6, 8, 5, 9), (6, 8, 9, 7),
               (6, 8, 7, 4))

#: the other two cuts of the inner octahedron: along 01–23 (nodes 4–9) and 12–03 (nodes 5–7)
_OCTAHEDRON_CUTS = (TET10_SPLIT[4:], ((4, 9, 5, 6), (4, 9, 6, 7), (4, 9, 7, 8), (4, 9, 8, 5)),
                    ((5, 7, 4, 6), (5, 7, 6, 9), (5, 7, 9, 8), (5, 7, 8, 4)))


def _six_volumes(P: np.ndarray, T: np.ndarray) -> np.ndarray:
    """6 × signed volumes of the linear tets ``T (..., 4)`` of points ``P``."""
    a = P[T[..., 0]]
    return np.einsum("...i,...i->...", P[T[..., 1]] - a, np.cross(P[T[..., 2]] - a, P[T[..., 3]] - a))


def linear_view(mesh: TetMesh) -> tuple[TetMesh, int]:
    """A linear mesh over all nodes of ``mesh`` and the number of its tets per tet of ``mesh``.

    A linear mesh is returned as is (1). A quadratic one becomes 8 linear tets per 10-node tet — the
    four corner tets of :data:`TET10_SPLIT` and the inner octahedron cut along whichever of its three
    diagonals keeps its four tets largest (smallest signed volume the greatest), each oriented as it
    is in the straight-sided element — with each 6-node face split into its four sub-triangles
    (:func:`identify.observe.surface_triangles`). The same points, so a trajectory of ``mesh`` is one
    of the view: the scanner model (:mod:`identify.spect`) renders and stores it. Tet e of ``mesh``
    owns the view's tets 8e … 8e + 7. A curved element whose interior mid nodes have moved (an
    isoparametric wall) can turn one fixed cut's octahedron tets inside out; the choice of cut keeps
    them positive, so the view's tets tile the curved element without overlap.
    """
    if mesh.order == 1:
        return mesh, 1
    from .observe import surface_triangles

    tets = np.asarray(mesh.tets)
    P = np.asarray(mesh.points, np.float64)
    straight = P.copy()  # the chord-midpoint element: each sub-tet's orientation in the reference element
    edges = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
    for k, (i, j) in enumerate(edges):
        straight[tets[:, 4 + k]] = 0.5 * (P[tets[:, i]] + P[tets[:, j]])

    def oriented(split):
        T = tets[:, np.asarray(split)]  # (E, n, 4)
        flip = _six_volumes(straight, T) < 0
        T[flip] = T[flip][:, [0, 2, 1, 3]]
        return T

    cuts = [oriented(c) for c in _OCTAHEDRON_CUTS]
    best = np.argmax(np.stack([_six_volumes(P, T).min(axis=1) for T in cuts]), axis=0)  # (E,)
    inner = np.stack(cuts)[best, np.arange(len(tets))]
    T = np.concatenate([oriented(TET10_SPLIT[:4]), inner], axis=1).reshape(-1, 4)
    faces = {k: surface_triangles(mesh, k) for k in mesh.face_sets}
    return TetMesh(P, T, dict(mesh.node_sets), faces), len(TET10_SPLIT)


def lv_volumes(endo=HUMAN_LV["endo"], epi=HUMAN_LV["epi"], base_z=HUMAN_LV["base_z"]) -> tuple[float, float]:
    """Exact (cavity, wall) volumes [mm³] of the truncated-ellipsoid LV."""
    cav = truncated_ellipsoid_volume(*endo, base_z)
    return cav, truncated_ellipsoid_volume(*epi, base_z) - cav


def rotation_to(axis, roll_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rotation taking +z onto the unit vector ``axis``, then rolling by ``roll_deg`` about it.

    Used to place the heart frame (long axis +z from apex to base) in scanner coordinates.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, a)
    c = float(z @ a)
    if np.linalg.norm(v) < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))
    g = np.radians(roll_deg)
    Rz = np.array([[np.cos(g), -np.sin(g), 0.0], [np.sin(g), np.cos(g), 0.0], [0.0, 0.0, 1.0]])
    return R @ Rz


@dataclasses.dataclass
class GatedCycle:
    """The truth's frames of one R–R interval in the heart frame.

    ``times (F,)`` [s] the gates' starts, ``x (F, N, 3)`` [mm] each gate's mean position,
    ``pressure (F,)`` each gate's mean ENDO pressure [MPa] (the suction's −p_sys·w; the active
    beat's cavity pressure above EDP), ``iterations`` the most Newton iterations of a step in each
    beat; ``samples (F, S, N, 3)`` the positions the scanner sees within each gate (S per gate,
    over every beat: the renderer averages their images) — ``x[:, None]`` for snapshot frames;
    ``volume (F,)`` the cavity volume per gate [mm³] of the active beat (else None).
    """

    times: np.ndarray
    x: np.ndarray
    pressure: np.ndarray
    iterations: list
    samples: np.ndarray | None = None
    volume: np.ndarray | None = None


def gated_cycle(mesh: TetMesh, params, spec: CycleSpec | None = None, *, beats: int = 1, rr_sd: float = 0.0,
                samples: int = 4, seed: int = 0, progress=None) -> GatedCycle:
    """The truth's gated frames: the beat of :class:`identify.observe.CycleModel` on the phantom's own
    mesh and time step, averaged over its gates as a clinical acquisition is (module docstring).

    With ``spec.average``, ``beats`` beats are simulated, beat b with R–R ``rr · (1 + rr_sd ξ_b)``
    (ξ_b standard normal from ``seed``; the twitch keeps its duration in seconds, so a short beat has
    a short diastole), each gate the same fraction of each beat; a gate's frame is the mean over its
    windows of every beat (exact means of the piecewise-linear trajectory), and its ``samples`` are
    the positions at ``samples`` equally spaced times inside each window, for the renderer.
    Without it, one beat's states at the gates' starts (frame 0: the rest position exactly).
    Runs in float64 when JAX's x64 mode is on, else float32 (library code never flips the flag).

    Args:
        mesh: the rest (end-diastolic) LV with sets ENDO, EPI, BASE (and APEX).
        params: θ = heartfem.Params (scalars, or (E,) arrays: one value per tet of ``mesh``).
        spec: the beat (default :class:`CycleSpec()`); its tolerance is tightened to 1e-9 (float64).

    Raises:
        heartfem.stepping.StabilityError: a step's Newton iteration failed (ConvergenceError) or an element inverted.
    """
    spec = CycleSpec() if spec is None else spec
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    spec = dataclasses.replace(spec, tol=1e-9 if dtype == "float64" else 1e-5)
    F, rr = spec.frames, spec.rr
    times = spec.gate_times
    cm = CycleModel(mesh, spec, dtype=dtype)
    if not spec.average:
        beats = 1
    rng = np.random.default_rng(seed)
    rrs = rr * (1.0 + rr_sd * rng.standard_normal(beats)) if rr_sd > 0 else np.full(beats, rr)
    means, pressures, volumes, subs, iters = [], [], [], [], []
    X = cm.reference(params)  # the unloaded reference (spec.unloaded; else None): one per θ, not per beat
    for rr_b in rrs:
        res = cm.run(params, rr=float(rr_b), reference=X)
        cm.check(res)
        xs = np.asarray(res.x, np.float64)
        iters.append(int(np.asarray(res.iterations).max()))
        if spec.load == "suction":
            t_saved = np.asarray(res.t, np.float64)
            p_saved = -spec.p_sys * volume_waveform(t_saved / spec.rr)  # the table is in seconds of spec.rr
        else:
            p_saved = np.asarray(res.extra.p, np.float64)
            volumes.append(np.asarray(cm.frames_of(np.asarray(res.extra.V, np.float64))))
        means.append(np.asarray(cm.frames_of(xs)))
        pressures.append(np.asarray(cm.frames_of(p_saved)))
        if spec.average:  # positions inside each window, linear between the saved steps
            u = (np.arange(F)[:, None] + (np.arange(samples)[None, :] + 0.5) / samples) / F  # (F, S) fractions
            pos = u * (xs.shape[0] - 1)
            i0 = np.minimum(np.floor(pos).astype(int), xs.shape[0] - 2)
            w = (pos - i0)[..., None, None]
            subs.append((1 - w) * xs[i0] + w * xs[i0 + 1])
        else:
            subs.append(xs[:, None])
    if progress is not None:
        for g in range(F):
            progress(g)
    return GatedCycle(times, np.mean(means, axis=0), np.mean(pressures, axis=0), iters,
                      samples=np.concatenate(subs, axis=1),
                      volume=np.mean(volumes, axis=0) if volumes else None)


# --------------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------------


def defect_mask(mesh: TetMesh, defect: DefectConfig | None) -> np.ndarray:
    """(E,) bool: the tets of the defect sector (heart-frame rest centroids; none without a defect)."""
    if defect is None:
        return np.zeros(mesh.n_tets, bool)
    c = mesh.points[mesh.tets].mean(axis=1)
    ang = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
    d = (ang - defect.angle + 180.0) % 360.0 - 180.0
    return (np.abs(d) <= defect.width / 2) & (c[:, 2] >= min(defect.z)) & (c[:, 2] <= max(defect.z))


def defect_uptake(mesh: TetMesh, defect: DefectConfig | None) -> np.ndarray:
    """(E,) relative uptake: ``defect.factor`` in the defect sector (heart-frame rest centroids), else 1."""
    u = np.ones(mesh.n_tets)
    if defect is not None:
        u[defect_mask(mesh, defect)] = defect.factor
    return u


def element_params(mesh: TetMesh, material: MaterialConfig, defect: DefectConfig | None) -> np.ndarray | None:
    """(E, 4) θ per tet when the defect's ``stiffness`` ≠ 1 (μ × stiffness in the defect), else None."""
    if defect is None or defect.stiffness == 1.0:
        return None
    theta = np.tile([material.lam, material.mu, material.phi, material.psi], (mesh.n_tets, 1))
    theta[defect_mask(mesh, defect), 1] *= defect.stiffness
    return theta


def phantom_motion(config: PhantomConfig):
    """The rest mesh and the simulated cycle of ``config`` (heart frame), cached.

    The motion depends only on the geometry, material and cycle sections, on a defect's stiffness
    (when it is not 1) and on JAX's x64 mode, so studies that differ in placement, uptake or
    scanner share it; the cache keeps the last 8.
    """
    d = config.uptake.defect
    mech = d.model_dump(mode="json", exclude={"factor"}) if d is not None and d.stiffness != 1.0 else None
    key = json.dumps([config.geometry.model_dump(mode="json"), config.material.model_dump(mode="json"),
                      config.cycle.model_dump(mode="json"), mech, bool(jax.config.jax_enable_x64)], sort_keys=True)
    return _motion(key)


@functools.lru_cache(maxsize=8)
def _motion(key: str):
    geometry, material, cycle, mech, _ = json.loads(key)
    g = GeometryConfig(**geometry)
    m = MaterialConfig(**material)
    c = CycleConfig(**cycle)
    mesh = lv_mesh(g.endo, g.epi, g.base_z, g.n_circ, g.n_long, g.n_trans, order=g.order, base_grading=g.base_grading)
    ep = element_params(mesh, m, None if mech is None else DefectConfig(**mech))
    theta = Params(m.lam, m.mu, m.phi, m.psi) if ep is None else Params(*(np.asarray(c_) for c_ in ep.T))
    spec = CycleSpec(frames=c.frames, rr=c.rr, substeps=c.substeps, density=c.density, dynamics=c.dynamics,
                     base=c.base, **c.beat())
    cyc = gated_cycle(mesh, theta, spec, beats=c.beats, rr_sd=c.rr_sd, samples=c.samples, seed=0)
    for a in (cyc.x, cyc.samples):
        a.setflags(write=False)
    return mesh, cyc


def make_phantom(config: PhantomConfig | None = None, *, progress=None, keep_expected: bool = True):
    """Build the synthetic gated study of ``config`` (module docstrings of this module and
    :mod:`identify.spect`): mesh, quasi-static cycle, placement, rendering, counts and noise.

    Args:
        config: the phantom (default :class:`PhantomConfig()`).
        progress: optional callable(stage: str, done: int, total: int) for progress bars.
        keep_expected: store the noise-free expected counts in the ground truth.

    Returns:
        :class:`identify.spect.Study` with its :class:`~identify.spect.GroundTruth`.
    """
    cfg = PhantomConfig() if config is None else config
    g = cfg.geometry
    theta = Params(cfg.material.lam, cfg.material.mu, cfg.material.phi, cfg.material.psi)
    F = cfg.cycle.frames
    report = (lambda stage, i: progress(stage, i + 1, F)) if progress is not None else None
    mesh, cycle = phantom_motion(cfg)
    if progress is not None:
        progress("mechanics", F, F)
    R = rotation_to(cfg.placement.long_axis, cfg.placement.roll)
    mid = np.array([0.0, 0.0, 0.5 * (g.base_z - g.epi[1])])
    t = np.asarray(cfg.placement.center) - R @ mid
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, t
    to_world = lambda p: p @ R.T + t  # noqa: E731
    # a quadratic truth is rendered (and stored) as its linear view: 8 flat tets per curved one,
    # over all its nodes, so the curved wall is resolved to the mid-edge nodes
    mech_mesh = mesh
    mesh, per_tet = linear_view(mech_mesh)
    uptake = np.repeat(defect_uptake(mech_mesh, cfg.uptake.defect), per_tet)
    sc = cfg.scanner
    grid = Grid.centered(sc.matrix, sc.voxel, sc.center)
    surfaces = closed_surfaces(mesh.tets, mesh.face_set("ENDO"), uptake)
    xw = to_world(cycle.x)
    sw = to_world(cycle.samples)  # (F, S, N, 3): what the scanner sees within each gate
    lo, hi = grid.to_index(sw.reshape(-1, 3)).min(axis=0), grid.to_index(sw.reshape(-1, 3)).max(axis=0)
    if (lo < -0.5).any() or (hi > np.asarray(grid.shape) - 0.5).any():
        raise PhantomConfigError(
            f"scanner: the heart (world {np.round(xw.reshape(-1, 3).min(0), 1).tolist()} to "
            f"{np.round(xw.reshape(-1, 3).max(0), 1).tolist()} mm) does not fit in the field of view "
            f"({sc.matrix} voxels of {sc.voxel} mm about {list(sc.center)}); enlarge scanner.matrix"
        )
    expected = np.empty((F,) + grid.shape)
    for f in range(F):  # a gate's image: the mean of its samples' images (the counts of the whole window)
        acts = [render_frame(mesh.tets, xs, mesh.face_set("ENDO"), grid, uptake=uptake,
                             blood=cfg.uptake.blood, background=cfg.uptake.background, fwhm=sc.fwhm,
                             oversample=sc.oversample or None, supersample=sc.supersample, surfaces=surfaces)
                for xs in sw[f]]
        expected[f] = expected_counts(np.mean(acts, axis=0), grid, sc.counts_per_ml)
        if report is not None:
            report("render", f)
    images = poisson_counts(expected, cfg.seed) if sc.noise else expected.astype(np.float32)
    ep = element_params(mech_mesh, cfg.material, cfg.uptake.defect)
    truth = GroundTruth(
        points=to_world(mesh.points), tets=np.asarray(mesh.tets),
        faces={k: np.asarray(v) for k, v in mesh.face_sets.items()}, x=xw,
        params=np.asarray(theta, dtype=np.float64), uptake=uptake,
        expected=expected.astype(np.float32) if keep_expected else None, heart_to_world=H,
        pressure=cycle.pressure, element_params=None if ep is None else np.repeat(ep, per_tet, axis=0),
        info={"config": cfg.model_dump(mode="json"), "seed": cfg.seed, "heartfem": heartfem.__version__,
              "newton_iterations": cycle.iterations, "mesh_order": int(mech_mesh.order),
              "mechanics_tets": int(mech_mesh.n_tets), "samples_per_gate": int(sw.shape[1]),
              "cavity_volume_ml": None if cycle.volume is None else (np.asarray(cycle.volume) / 1000).tolist(),
              "x64": bool(jax.config.jax_enable_x64)},
    )
    meta = {"name": cfg.name, "description": cfg.description, "fwhm_mm": sc.fwhm, "counts_per_ml": sc.counts_per_ml,
            "noise": sc.noise, "seed": cfg.seed, "rr_s": cfg.cycle.rr, "synthetic": True, "units": "counts"}
    return Study(images, grid, cycle.times, truth, meta, source=f"phantom:{cfg.name}")


@functools.cache
def _source_digest() -> str:
    """sha256 of everything a phantom's numbers depend on besides its config: the code of the
    heartfem package and of identify's modules but the fit's (:data:`_NOT_THE_PHANTOMS`), and the
    versions of jax, jaxlib, numpy and scipy."""
    import jaxlib
    import scipy

    h = hashlib.sha256()
    for pkg in (heartfem, __import__("identify")):
        root = Path(pkg.__file__).parent
        for p in sorted(root.rglob("*")):
            if p.parent.name == "identify" and p.stem in _NOT_THE_PHANTOMS:
                continue
            if p.suffix in (".py", ".c", ".cc", ".h") and p.is_file():
                h.update(p.relative_to(root.parent).as_posix().encode() + b"\0" + _code_of(p))
    h.update(f"jax {jax.__version__} jaxlib {jaxlib.__version__} numpy {np.__version__} scipy {scipy.__version__} "
             f"x64 {bool(jax.config.jax_enable_x64)}".encode())
    return h.hexdigest()


#: identify's modules a phantom's numbers do not depend on (the fit and its reports): editing them
#: keeps the cached studies
_NOT_THE_PHANTOMS = frozenset({"job", "estimate", "fit", "cli", "view", "figures", "regional", "projector", "counts"})


def _code_of(path: Path) -> bytes:
    """A source file's code without its comments and docstrings (Python: its AST with every
    docstring removed), so editing documentation does not re-make the cached studies; other files
    as they are."""
    import ast

    src = path.read_bytes()
    if path.suffix != ".py":
        return src
    try:
        tree = ast.parse(src)
    except SyntaxError:
        return src
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree).encode()


def phantom_key(config: PhantomConfig | None = None) -> str:
    """The cache key of ``config``'s study: sha256 of its resolved JSON and :func:`_source_digest`
    (a changed key, a changed line of code or another library version gives another study)."""
    cfg = PhantomConfig() if config is None else config
    text = json.dumps(cfg.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256((text + _source_digest()).encode()).hexdigest()


def cached_phantom(config: PhantomConfig | None = None, *, folder=None, progress=None) -> tuple[Study, str]:
    """:func:`make_phantom`'s study of ``config``, from the cache when this exact config and code made
    it before: ``(study, how)`` with ``how`` "cached" or "made".

    The cache is ``folder`` (default :func:`heartfem.app.defaults.cache_dir` ``("phantoms")``), one
    HDF5 study per :func:`phantom_key`, written whole to a temporary name and renamed into place (a
    run interrupted while writing leaves no half file; two runs racing write the same bytes).  The
    study read back is the one written: images, frame times, grid and ground truth as
    :func:`identify.formats.write_hdf5` stores them (counts float32, as a study file always holds
    them); its ``source`` is the phantom's, as if it had been made.  A cache file that cannot be read
    is made again and replaced.
    """
    from heartfem.app.defaults import cache_dir

    from .formats import StudyError, read_study, write_study

    cfg = PhantomConfig() if config is None else config
    where = Path(folder) if folder is not None else cache_dir("phantoms")
    where.mkdir(parents=True, exist_ok=True)
    path = where / f"{phantom_key(cfg)}.h5"
    if path.is_file():
        try:
            return dataclasses.replace(read_study(path), source=f"phantom:{cfg.name}"), "cached"
        except (StudyError, OSError, KeyError, ValueError):
            pass  # unreadable: made again below
    study = make_phantom(cfg, progress=progress)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.h5")
    try:
        write_study(tmp, study)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return dataclasses.replace(read_study(path), source=study.source), "made"
