"""The config schemas of identify: a phantom (:class:`PhantomConfig`) and a fit job (:class:`FitConfig`).

Both are strict pydantic models on :mod:`heartfem.app.schema` (unknown keys and non-finite numbers
are errors; every key has a default). ``configs/phantom_default.toml`` documents every key of a
phantom, ``configs/identify_heart.toml`` every key of a fit. A bad file or key raises
:class:`PhantomConfigError` / :class:`FitConfigError` with one line per problem naming the file and
the dotted key (and the closest valid name for a misspelt key). What the configs drive lives
elsewhere: :mod:`identify.phantom` builds the phantom, :mod:`identify.job` runs the fit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import BeforeValidator, Field, model_validator

from heartfem.app.config import MeshFileKeys
from heartfem.circulation import MMHG
from heartfem.app.schema import Strict, read_toml, validated

__all__ = [
    "HUMAN_LV",
    "PhantomConfigError",
    "GeometryConfig",
    "MaterialConfig",
    "BeatKeys",
    "CycleConfig",
    "PlacementConfig",
    "DefectConfig",
    "UptakeConfig",
    "ScannerConfig",
    "PhantomConfig",
    "load_phantom_config",
    "FitConfigError",
    "ThetaConfig",
    "StudyConfig",
    "MeshConfig",
    "ForwardConfig",
    "RegionsConfig",
    "FitOptions",
    "OutputConfig",
    "FitConfig",
    "load_fit_config",
]

HUMAN_LV = {"endo": (25.0, 60.0), "epi": (35.0, 70.0), "base_z": 15.0}
"""Default human-sized LV [mm]: endo and epi (r_s, r_l), base plane z (:mod:`identify.phantom`)."""


# --------------------------------------------------------------------------------------------
# the phantom (configs/phantom_default.toml documents every key)
# --------------------------------------------------------------------------------------------


class PhantomConfigError(ValueError):
    """A phantom config that cannot be used; the message names the file and the dotted key."""


def _pair(v):
    if isinstance(v, (list, tuple)) and len(v) != 2:
        raise ValueError(f"expected two numbers, got {len(v)}: {list(v)}")
    return v


def _three(v):
    if isinstance(v, (list, tuple)) and len(v) != 3:
        raise ValueError(f"expected three numbers [x, y, z], got {len(v)}: {list(v)}")
    return v


Pair = Annotated[tuple[float, float], BeforeValidator(_pair)]
Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_three)]


class GeometryConfig(Strict):
    """Heart-frame LV [mm] (z from apex to base) and the truth mesh's resolution."""

    endo: Pair = HUMAN_LV["endo"]
    epi: Pair = HUMAN_LV["epi"]
    base_z: float = HUMAN_LV["base_z"]
    n_circ: int = Field(24, ge=3)
    n_long: int = Field(12, ge=2)
    n_trans: int = Field(2, ge=1)
    order: Literal[1, 2] = 1
    base_grading: float = Field(0.0, ge=0, le=10)  # rings finer toward the clamped base (shapes.base_graded_levels)

    @model_validator(mode="after")
    def _nested(self):
        (a, b), (c, d) = self.endo, self.epi
        if not (0 < a < c and 0 < b < d):
            raise ValueError(f"need 0 < endo < epi for both radii (r_s, r_l), got endo={list(self.endo)}, "
                             f"epi={list(self.epi)}")
        if not abs(self.base_z) < b:
            raise ValueError(f"base_z = {self.base_z} must lie inside the endocardium (|base_z| < {b})")
        return self


class MaterialConfig(Strict):
    """θ of the ground truth [MPa, MPa·s]: the small-strain Lamé moduli λ, μ of a wall that can
    carry a physiological beat — μ = 20 kPa, the effective shear stiffness of passive myocardium
    at end-diastolic stretch (the paper's surgical-scene heart, μ = 1.6 kPa, deforms by 35 mm in
    isovolumic contraction under a 30 kPa twitch and never ejects: docs/identify.md), λ = 0.5
    (ν = 0.48: the wall loses 14–18 % of its volume at end-systole; at ν = 0.43 it lost 26 %,
    where a perfused myocardium loses 5–10 %) — and the paper's viscous φ, ψ with relaxation
    times φ/λ = 0.1 s and ψ/μ = 0.0625 s."""

    lam: float = Field(0.5, gt=0)
    mu: float = Field(0.02, gt=0)
    phi: float = Field(0.05, ge=0)
    psi: float = Field(1.25e-3, ge=0)


class BeatKeys(Strict):
    """The beat's keys, shared by the phantom's ``[cycle]`` and the fit's ``[forward]``
    (:class:`identify.observe.CycleSpec`, which takes them in scene units through :meth:`beat`).

    ``load``: "active" (contraction along the fibres against a Windkessel aorta) or "suction" (the
    paper's passive wall pulled in by ``p_sys``); ``average``: frames are gate means. Active:
    ``t_max`` peak tension [MPa], its sin² twitch from ``onset`` for ``duration`` [s]; the fibre
    helix angle ``helix`` = (ENDO, EPI) [deg]; the Windkessel's ``r_p``, ``z_c`` and the valves'
    ``r_mitral``, ``r_aortic`` [mmHg·s/mL], ``compliance`` [mL/mmHg], the pressure ``valve_width``
    [mmHg] over which a valve opens; ``p_art0`` the aortic pressure at the R
    wave above the end-diastolic pressure [mmHg] (the cuff's diastolic minus EDP); ``pressure_sd``
    the log standard deviation of that pressure scale; ``unloaded``: the wall starts from the
    stress-free reference of the mesh under the end-diastolic pressure ``edp`` [mmHg] (else the
    mesh is taken as stress-free and pressures are gauge pressures above EDP)."""

    load: Literal["active", "suction"] = "active"
    average: bool = True
    p_sys: float = Field(5.0e-4, ge=0)
    t_max: float = Field(0.3, gt=0)
    onset: float = Field(0.0, ge=0)
    duration: float = Field(0.5, gt=0)
    helix: Pair = (60.0, -60.0)
    r_p: float = Field(1.0, gt=0)
    compliance: float = Field(1.5, gt=0)
    z_c: float = Field(0.05, ge=0)
    r_mitral: float = Field(0.01, gt=0)
    r_aortic: float = Field(0.005, ge=0)
    valve_width: float = Field(0.01, gt=0)
    p_art0: float = Field(72.0, ge=0)
    pressure_sd: float = Field(0.1, ge=0)
    unloaded: bool = False
    edp: float = Field(8.0, ge=0)

    @model_validator(mode="after")
    def _unloaded_is_active(self):
        if self.unloaded and self.load != "active":
            raise ValueError(f"unloaded = true is the contracting beat's (load = \"active\"), got load = \"{self.load}\"")
        return self

    def beat(self) -> dict:
        """The keys as :class:`identify.observe.CycleSpec` arguments (mm, s, MPa)."""
        mmhg = MMHG
        return dict(load=self.load, average=self.average, p_sys=self.p_sys, t_max=self.t_max, onset=self.onset,
                    duration=self.duration, helix=tuple(self.helix), R_p=self.r_p * mmhg / 1000.0,
                    C=self.compliance * 1000.0 / mmhg, Z_c=self.z_c * mmhg / 1000.0,
                    R_mitral=self.r_mitral * mmhg / 1000.0, R_aortic=self.r_aortic * mmhg / 1000.0,
                    valve_width=self.valve_width * mmhg, p_art0=self.p_art0 * mmhg, pressure_sd=self.pressure_sd,
                    unloaded=self.unloaded, edp=self.edp * mmhg)


class CycleConfig(BeatKeys):
    """Gating and the beat of the truth (module docstring): richer than the fit's by default — a
    ±70° fibre helix (the fit's: ±60°), 6 steps per gate (the fit's: 4), and ``beats`` beats whose R–R varies
    by ``rr_sd`` (relative) averaged into each gate as a clinical acquisition does."""

    frames: int = Field(16, ge=2, le=64)
    rr: float = Field(1.0, gt=0)
    dynamics: Literal["viscoelastic", "quasistatic"] = "viscoelastic"
    substeps: int = Field(6, ge=1, le=64)
    density: float = Field(1.0e-9, ge=0)
    base: Literal["fixed", "sliding"] = "fixed"
    helix: Pair = (70.0, -70.0)
    beats: int = Field(1, ge=1, le=16)
    rr_sd: float = Field(0.0, ge=0, lt=0.5)
    samples: int = Field(4, ge=1, le=16)


class PlacementConfig(Strict):
    """Where the heart lies in the scanner frame: the apex→base axis direction, a roll about it
    [deg], and the world position [mm] of the LV centre (midway between epicardial apex and base)."""

    long_axis: Vec3 = (-0.45, 0.55, 0.70)
    roll: float = 30.0
    center: Vec3 = (2.3, -1.7, 3.1)

    @model_validator(mode="after")
    def _axis(self):
        if np.linalg.norm(self.long_axis) == 0:
            raise ValueError("long_axis must not be the zero vector")
        return self


class DefectConfig(Strict):
    """Reduced uptake (``factor``) in the tets whose rest centroid lies within ``width`` degrees
    around ``angle`` (about the long axis, from the heart frame's +x) and between ``z`` [mm].
    ``stiffness`` multiplies the defect's shear modulus μ (a fibrotic scar is stiffer than the
    healthy wall; 1 = a perfusion defect with normal mechanics)."""

    factor: float = Field(0.4, ge=0, le=1)
    stiffness: float = Field(1.0, gt=0)
    angle: float = 90.0
    width: float = Field(70.0, gt=0, le=360)
    z: Pair = (-55.0, -5.0)


class UptakeConfig(Strict):
    """Activities relative to healthy myocardium (1)."""

    blood: float = Field(0.15, ge=0)
    background: float = Field(0.1, ge=0)
    defect: Optional[DefectConfig] = None


class ScannerConfig(Strict):
    """Grid, PSF and count level (identify.spect module docstring)."""

    voxel: float = Field(6.4, gt=0)
    matrix: Annotated[tuple[int, int, int], BeforeValidator(lambda v: (v, v, v) if isinstance(v, int) else _three(v))] = (32, 32, 32)
    center: Vec3 = (0.0, 0.0, 0.0)
    fwhm: float = Field(10.0, ge=0)
    counts_per_ml: float = Field(500.0, gt=0)
    noise: bool = True
    oversample: int = Field(0, ge=0)
    supersample: int = Field(3, ge=1)


class PhantomConfig(Strict):
    """A whole synthetic study; every section and key has a default (configs/phantom_default.toml)."""

    name: str = "phantom"
    description: str = ""
    seed: int = 20260318
    geometry: GeometryConfig = Field(default_factory=GeometryConfig)
    material: MaterialConfig = Field(default_factory=MaterialConfig)
    cycle: CycleConfig = Field(default_factory=CycleConfig)
    placement: PlacementConfig = Field(default_factory=PlacementConfig)
    uptake: UptakeConfig = Field(default_factory=UptakeConfig)
    scanner: ScannerConfig = Field(default_factory=ScannerConfig)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>") -> "PhantomConfig":
        return validated(cls, data, source, PhantomConfigError)

    def replace(self, **sections) -> "PhantomConfig":
        """A copy with some keys changed: ``cfg.replace(scanner={"voxel": 2.0}, seed=3)``."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key].update(value)
            else:
                data[key] = value
        return PhantomConfig.from_dict(data)


def load_phantom_config(path=None) -> PhantomConfig:
    """Read and validate a phantom TOML config (None: every default).

    Raises FileNotFoundError for a missing file and :class:`PhantomConfigError` for invalid TOML or a
    bad key (the message names the file and the dotted key).
    """
    if path is None:
        return PhantomConfig()
    path, data = read_toml(path, PhantomConfigError)
    return PhantomConfig.from_dict(data, source=str(path))


# --------------------------------------------------------------------------------------------
# the fit job (configs/identify_heart.toml documents every key)
# --------------------------------------------------------------------------------------------


class FitConfigError(ValueError):
    """A fit config that cannot be used; the message names the file and the dotted key."""


class ThetaConfig(Strict):
    lam: float = Field(gt=0)
    mu: float = Field(gt=0)
    phi: float = Field(gt=0)
    psi: float = Field(gt=0)


#: The fit job's built-in patient's truth mesh (issue 17 item 7): the default phantom's geometry as
#: structured isoparametric quadratic tets, 12 × 12 × 2 cells (1656 ten-node tets, 2825 nodes) —
#: finer than, and different from, the fit's ~400-tet advancing-front P2 mesh
#: (docs/beat_convergence.md: the beat's EF converges in the long-axis direction, toward the clamped
#: base; 12 × 6 × 2 was 3 % lower). A phantom config's own default stays linear (24 × 12 × 2) so
#: studies made by ``identify phantom`` and the configs that name it are unchanged.
FIT_PHANTOM_GEOMETRY = {"n_circ": 12, "n_long": 12, "n_trans": 2, "order": 2}


class StudyConfig(Strict):
    """Where the observations come from: ``file`` (a study file), else ``phantom`` (a phantom
    config: a path to its TOML relative to this file, or the phantom's tables inline; default the
    default phantom with :data:`FIT_PHANTOM_GEOMETRY`, a quadratic truth)."""

    file: Optional[str] = None
    phantom: Optional[str | dict] = Field(default_factory=lambda: {"geometry": dict(FIT_PHANTOM_GEOMETRY)})
    fwhm: Optional[float] = Field(None, gt=0)
    rr: Optional[float] = Field(None, gt=0)


class MeshConfig(MeshFileKeys):
    """The fit's wall mesh: ``elements`` target tets of the advancing front from the frame-0
    surfaces, ``order`` 1 (4-node tets) or 2 (10-node tets, mid-edge nodes on the smoothed
    surfaces: docs/beat_convergence.md shows linear tets far from converged on this beat).

    Or a mesh of the user's: ``path`` (relative to this file; any file :func:`heartfem.read_mesh`
    reads, FEniCS-style XDMF included), with ``markers`` (its facet values → ENDO, EPI, BASE) and
    ``facets`` (its facet markers in a second file) — the keys of ``heartfem run``'s ``[mesh]``
    (:class:`heartfem.app.config.MeshFileKeys`). That mesh is in the study's world (scanner)
    coordinates [mm] and keeps its own order; ``elements`` and ``order`` do not apply to it."""

    elements: int = Field(400, ge=50)
    order: Literal[1, 2] = 2

    @model_validator(mode="after")
    def _file_keeps_its_own(self):
        # a value other than the default (a dumped config, re-read, carries the defaults)
        given = [k for k in ("elements", "order") if getattr(self, k) != type(self).model_fields[k].default]
        if self.path is not None and given:
            raise ValueError(f"mesh.{given[0]} sets the advancing-front mesh built from the surfaces, not a mesh "
                             f"read from mesh.path (which keeps its own size and order): remove mesh.{given[0]} "
                             "or mesh.path")
        return self


class ForwardConfig(BeatKeys):
    """The cycle model (identify.observe.CycleSpec); frames and R–R come from the study. Its
    ``t_max``, ``r_p`` and ``compliance`` are the fit's initial guesses and the centres of their
    priors (population values; the built-in patient's truth is 0.3 MPa, 1.0, 1.5)."""

    t_max: float = Field(0.2, gt=0)
    r_p: float = Field(1.3, gt=0)
    compliance: float = Field(1.2, gt=0)

    substeps: int = Field(4, ge=1, le=64)
    base: Literal["fixed", "sliding"] = "fixed"
    density: float = Field(1.0e-9, ge=0)
    dynamics: Literal["viscoelastic", "quasistatic", "elastic-dynamic"] = "viscoelastic"
    waveform_phase: Optional[list[float]] = None
    waveform_value: Optional[list[float]] = None

    @model_validator(mode="after")
    def _wave(self):
        if (self.waveform_phase is None) != (self.waveform_value is None):
            raise ValueError("give both waveform_phase and waveform_value, or neither")
        if self.waveform_phase is not None:
            ph = np.asarray(self.waveform_phase)
            if len(ph) != len(self.waveform_value) or len(ph) < 2 or np.any(np.diff(ph) <= 0) or ph[0] < 0 or ph[-1] > 1:
                raise ValueError("waveform_phase must increase within [0, 1] and match waveform_value in length")
        return self


class RegionsConfig(Strict):
    """A regional refinement after the homogeneous fit (identify.regional.fit_defect): the tets whose
    relative wall uptake lies below ``threshold`` form a defect whose ``field`` is exp(s) × the
    healthy tissue's; s has a Gaussian prior of standard deviation ``prior_sd`` (log units); fitted
    by ``method`` — "lm" (jacfwd, 4 + 1 tangents: for one region 5.7× faster than L-BFGS here,
    same estimate) or "lbfgs" (reverse-mode gradients through the checkpointed steps: its cost
    does not grow with the number of regions).
    ``source = "truth"`` takes a synthetic study's true defect instead of the images' (a reference
    that separates the segmentation's error from the fit's)."""

    source: Literal["uptake", "truth"] = "uptake"
    threshold: float = Field(0.8, gt=0, lt=1)
    field: Literal["lam", "mu", "phi", "psi"] = "mu"
    prior_sd: float = Field(1.0, gt=0)
    method: Literal["lm", "lbfgs"] = "lm"
    max_iter: int = Field(60, ge=1)


class CountsOptions(Strict):
    """``fit.loss = "counts"`` (identify.counts): the activity model fitted beside θ and the beat's
    nuisances. ``uptake``: the wall's uptake field, "uniform" (one level) or "linear" (log uptake
    linear in the heart frame's height and in cos φ, sin φ around the axis: 4 coefficients);
    ``wall``: fit a correction of the end-diastolic wall the mesh was built from (ENDO and EPI
    offsets along the wall's normal [mm], the stress-free reference moving with them:
    identify.counts.wall_offset_basis); ``fwhm``: fit the PSF's width too (default: the scanner's, ``study.fwhm`` or the study's own);
    ``margin`` [mm]: the voxels compared are those within this distance of the end-diastolic
    heart's bounding box (the rest hold background only); ``gate_average``: each gate's expected
    counts are the mean of its window's sub-gate images (False: the image of the mean positions,
    ~4× cheaper, an approximation)."""

    uptake: Literal["uniform", "linear"] = "linear"
    wall: bool = False
    fwhm: bool = False
    margin: float = Field(25.0, gt=0)
    gate_average: bool = True


class FitOptions(Strict):
    # the data the fit compares with: the reconstructed surfaces (distances, mm) or the counts
    # themselves (the Poisson deviance of every voxel of every gate: identify.counts)
    loss: Literal["surfaces", "counts"] = "surfaces"
    counts: CountsOptions = Field(default_factory=CountsOptions)
    method: Literal["lm", "lbfgs", "adam"] = "lm"
    starts: int = Field(1, ge=1, le=16)
    spread: float = Field(2.0, ge=1.0)
    initial: ThetaConfig = Field(default_factory=lambda: ThetaConfig(lam=1.0, mu=0.0375, phi=0.02, psi=3.1e-3))
    max_iter: int = Field(30, ge=1)
    max_step: Optional[float] = Field(0.3, gt=0)  # LM's trust region in log θ (lm only; None: off)
    # the active beat's nuisances: log-normal priors about forward's t_max, r_p, compliance (their log sd)
    nuisance_sd: dict[Literal["t_max", "R_p", "C"], float] = Field(
        default_factory=lambda: {"t_max": 1.0, "R_p": 0.5, "C": 0.5})
    # [mm] the first pass weights the priors for this residual scale (σ √inflation: the surfaces' residuals
    # are ~1 mm and correlated ~50×, so ~8 mm); the second pass re-weights with the measured one
    prior_sigma: float = Field(8.0, gt=0)
    huber: Optional[float] = Field(None, gt=0)
    frames: Optional[list[int]] = None
    frame_weights: Optional[list[float]] = None
    correlated: bool = True
    rest_offset: bool = True
    regions: Optional[RegionsConfig] = None


class OutputConfig(Strict):
    trajectory: bool = True
    figures: bool = True


class FitConfig(Strict):
    name: str = "identify_heart"
    description: str = "synthetic patient: default phantom → surfaces → advancing-front mesh → LM fit of λ, μ, φ, ψ"
    study: StudyConfig = Field(default_factory=StudyConfig)
    mesh: MeshConfig = Field(default_factory=MeshConfig)
    forward: ForwardConfig = Field(default_factory=ForwardConfig)
    fit: FitOptions = Field(default_factory=FitOptions)
    output: OutputConfig = Field(default_factory=OutputConfig)

    @model_validator(mode="after")
    def _unloaded_regions_by_lm(self):
        r = self.fit.regions
        if self.forward.unloaded and r is not None and r.method != "lm":
            raise ValueError(f"[fit] regions method = \"{r.method}\" (reverse mode under a jit) cannot run the "
                             "unloaded reference's host solve: use method = \"lm\" or [forward] unloaded = false")
        return self

    @model_validator(mode="after")
    def _counts_by_lm(self):
        f = self.fit
        if f.loss == "counts":
            if f.method != "lm":
                raise ValueError(f"[fit] loss = \"counts\" is fitted by Levenberg–Marquardt on deviance residuals: "
                                 f"method = \"{f.method}\" is not available for it; use method = \"lm\"")
            if f.regions is not None:
                raise ValueError("[fit] loss = \"counts\" does not fit regions yet: remove [fit.regions] or use "
                                 "loss = \"surfaces\"")
            if f.huber is not None:
                raise ValueError("[fit] huber applies to surface distances; the counts' deviance residuals are "
                                 "already the likelihood's: remove huber or use loss = \"surfaces\"")
        return self

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>") -> "FitConfig":
        return validated(cls, data, source, FitConfigError)


def load_fit_config(path=None) -> tuple[FitConfig, Path | None]:
    """Read and validate a fit TOML (None: every default); returns (config, its folder)."""
    if path is None:
        return FitConfig(), None
    path, data = read_toml(path, FitConfigError)
    return FitConfig.from_dict(data, source=str(path)), path.parent
