"""identify: tissue-parameter identification for heartfem — from gated SPECT to a heart mesh.

Depends on heartfem, never the reverse (DESIGN.md). The public surface is listed in ``__all__``:

- :mod:`identify.spect`: voxel grids, the synthetic gated-SPECT renderer, study files
  (HDF5, NIfTI + sidecar, DICOM NM) and :class:`StudyError`;
- :mod:`identify.phantom`: the human-sized LV phantom, its quasi-static cycle and config;
- :mod:`identify.surfaces`: long axis, valve plane and PSF-aware endo/epi surfaces per frame;
- :mod:`identify.figures`: the per-study figure;
- the advancing-front mesher is :func:`heartfem.shapes.from_surfaces`.
"""

from .phantom import PhantomConfig, PhantomConfigError, gated_cycle, load_phantom_config, lv_mesh, make_phantom
from .spect import (
    Grid,
    GroundTruth,
    Study,
    StudyError,
    poisson_counts,
    read_study,
    render_frame,
    voxelize,
    write_study,
)
from .surfaces import (
    LVAxis,
    Reconstruction,
    TriSurface,
    compare_to_truth,
    find_axis,
    read_surfaces,
    reconstruct,
    surface_distance,
    write_surfaces,
)

__all__ = [
    "Grid", "GroundTruth", "Study", "StudyError", "read_study", "write_study", "render_frame", "voxelize",
    "poisson_counts",
    "PhantomConfig", "PhantomConfigError", "load_phantom_config", "make_phantom", "lv_mesh", "gated_cycle",
    "LVAxis", "TriSurface", "Reconstruction", "find_axis", "reconstruct", "compare_to_truth",
    "surface_distance", "write_surfaces", "read_surfaces",
]
