"""identify: tissue-parameter identification for heartfem — from gated SPECT to a heart mesh.

Depends on heartfem, never the reverse (DESIGN.md). The public surface is listed in ``__all__``;
one module per idea:

- :mod:`identify.spect`: the scanner model — voxel grids, rendering a mesh to counts and noise,
  the :class:`Study` / :class:`GroundTruth` data and :class:`StudyError`;
- :mod:`identify.formats`: study files (HDF5, NIfTI + JSON sidecar, DICOM NM) and surfaces files;
- :mod:`identify.geometry`: triangle surfaces — closest points, distances, enclosed volumes;
- :mod:`identify.surfaces`: the reconstruction — long axis, valve plane and PSF-aware endo/epi
  surfaces per frame;
- :mod:`identify.config`: the config schemas (:class:`PhantomConfig`, :class:`FitConfig`, their
  sections, loaders and errors) on :mod:`heartfem.app.schema`;
- :mod:`identify.phantom`: the human-sized LV phantom (mesh, cycle, synthetic study) with known truth;
- :mod:`identify.observe`: the beat's forward model (:class:`CycleModel`, the systolic waveform)
  and the signed surface-distance residuals;
- :mod:`identify.fit`: Levenberg–Marquardt, optax L-BFGS and Adam, multi-start, Laplace uncertainty;
- :mod:`identify.regional`: per-region θ fields fitted by reverse mode;
- :mod:`identify.projector`: the differentiable gated-SPECT projector (expected counts of a mesh);
- :mod:`identify.counts`: the counts likelihood — θ fitted to the voxels by their Poisson deviance;
- :mod:`identify.job`: the main job ``identify fit`` (:func:`run_fit`);
- :mod:`identify.figures`: the per-study and per-fit figures;
- :mod:`identify.cli`: the ``identify`` command;
- the advancing-front mesher is :func:`heartfem.shapes.from_surfaces`.
"""

from .config import FitConfig, FitConfigError, PhantomConfig, PhantomConfigError, load_fit_config, load_phantom_config
from .fit import FitResult, Problem, Uncertainty, laplace, levenberg_marquardt, multistart
from .formats import read_study, read_surfaces, write_study, write_surfaces
from .geometry import TriSurface, closest_on_triangles, enclosed_volume, surface_distance
from .counts import CountsFit, CountsModel, deviance_residuals, fit_counts
from .estimate import CycleFit, fit_cycle
from .job import run_fit
from .observe import (
    CycleModel,
    CycleSpec,
    Observation,
    residual_function,
    residuals,
    signed_distance,
    volume_waveform,
)
from .phantom import gated_cycle, lv_mesh, make_phantom
from .projector import Activity, Projector, ProjectorError, crop_grid
from .spect import Grid, GroundTruth, Study, StudyError, poisson_counts, render_frame, voxelize
from .surfaces import LVAxis, Reconstruction, compare_to_truth, find_axis, reconstruct

__all__ = [
    "Grid", "GroundTruth", "Study", "StudyError", "render_frame", "voxelize", "poisson_counts",
    "read_study", "write_study", "read_surfaces", "write_surfaces",
    "TriSurface", "surface_distance", "enclosed_volume", "closest_on_triangles",
    "LVAxis", "Reconstruction", "find_axis", "reconstruct", "compare_to_truth",
    "PhantomConfig", "PhantomConfigError", "load_phantom_config", "FitConfig", "FitConfigError", "load_fit_config",
    "make_phantom", "lv_mesh", "gated_cycle",
    "CycleModel", "CycleSpec", "Observation", "residuals", "residual_function", "signed_distance", "volume_waveform",
    "Problem", "FitResult", "Uncertainty", "levenberg_marquardt", "multistart", "laplace",
    "run_fit", "fit_cycle", "CycleFit", "CountsModel", "CountsFit", "fit_counts", "deviance_residuals", "Projector", "Activity", "ProjectorError", "crop_grid",
]
