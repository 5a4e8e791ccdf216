"""heartfem: a differentiable, jit-compiled JAX simulator of soft tissue (MODEL.md).

The public surface is listed explicitly in ``__all__``.
"""

from ._version import __version__

from ._compat import MOVED_MODULES, alias_modules

alias_modules(MOVED_MODULES)  # old module paths keep working one release (DeprecationWarning)

from .discretize import Discretization, QuadratureGroup, discretize, from_mesh, lumped_masses, tet_group  # noqa: E402
from .effects import (ActiveStress, FixedNodes, Gravity, InteractiveTool, NodalLoad, Pressure, RobinSupport,
                      SphereTool)
from .forces import elastic_energy, internal_force, point_forces
from .jacobian import element_jacobians, force_jacobian, nodal_blocks
from .laws import SVK, ClampedSVK, Params, get_law, lame_from_young, young_poisson
from .mesh import MeshError, MeshQuality, TetMesh, cavity_volume, cavity_volume_function
from .meshio_io import read_mesh, write_mesh
from .scene import Model, Scene
from .stability import DtLimit, Modes, courant_dt
from .stepping import (BDF2, ConvergenceError, ForwardEuler, Integrator, SemiImplicit, StabilityError, State,
                       SymplecticEuler, Trajectory, get_integrator, simulate)
from . import anp, stability, stepping
from . import circulation
from .circulation import Windkessel
from .fibres import read_fibres
from .unloading import UnloadingError, reference_discretization, unload
from . import shapes
from .app.config import ConfigError, RunConfig, load_config
from .io import read_hdf5, write_hdf5, write_xdmf


__all__ = [
    "Params", "lame_from_young", "young_poisson", "SVK", "ClampedSVK", "get_law",
    "TetMesh", "MeshError", "MeshQuality", "read_mesh", "write_mesh", "cavity_volume", "cavity_volume_function", "shapes",
    "QuadratureGroup", "Discretization", "discretize", "from_mesh", "tet_group", "lumped_masses",
    "point_forces", "internal_force", "elastic_energy",
    "element_jacobians", "nodal_blocks", "force_jacobian",
    "State", "Integrator", "ForwardEuler", "SymplecticEuler", "SemiImplicit", "BDF2", "get_integrator",
    "stepping", "stability", "courant_dt", "DtLimit", "ConvergenceError",
    "Gravity", "FixedNodes", "NodalLoad", "Pressure", "SphereTool", "InteractiveTool", "ActiveStress", "RobinSupport",
    "Scene", "Model", "Modes", "Trajectory", "simulate", "StabilityError",
    "ConfigError", "RunConfig", "load_config", "write_xdmf", "write_hdf5", "read_hdf5",
    "anp", "unload", "reference_discretization", "UnloadingError", "read_fibres", "circulation", "Windkessel",
]
