"""Run configurations: a TOML file → validated pydantic models → a :class:`heartfem.Scene`.

A run config names a mesh (a built-in shape with options, or a file), the material θ and
density, the time stepping and the effects (DESIGN.md decision 7: an experiment is a config plus
a script).  Every model forbids unknown keys, so a misspelt key is an error, and every error
names the file and the dotted key path, e.g.::

    configs/x.toml: effects[2].radius: Input should be greater than 0 (got -0.5)

Schema (defaults in brackets; units are the mesh's)::

    name         str, required; letters, digits, ``_.-`` (used for output folder names)
    description  str [""]
    [mesh]       exactly one of
                   shape = "column" | "ellipsoid_shell" | "lv_ellipsoid"
                   path = "heart.msh"   (relative to the config file; heartfem.read_mesh)
                 markers = {ENDO = 1, EPI = 2, BASE = 3}  a FEniCS XDMF's facet markers → set names
                 facets = "facets.xdmf"  its facet markers in a second file [none]
                 options = {..}  keyword arguments of heartfem.shapes.<shape> [{}]; the resolved
                                 config lists every option, defaults filled in
    [material]   lam, mu [stress], required; phi [0], psi [0] [stress·time] ≥ 0;
                 density [1] > 0; damping [true] (false: the viscous stress is not compiled);
                 law ["svk"] | "clamped_svk" (inversion-safe clamped principal stretches,
                 heartfem.laws); clamp [0.2] in (0, 1), the stretch clamp of "clamped_svk";
                 formulation ["standard"] | "anp" (linear tets with the volumetric energy averaged
                 at the nodes: locking-free near incompressibility, heartfem.anp; "svk" only)
    [time]       dt > 0, t_end > 0, required; save_every [10] ≥ 1;
                 integrator ["symplectic"] | "forward_euler" | "semi_implicit" | "bdf2" |
                 "backward_euler" | a fixed-step diffrax scheme ("tsit5", "kvaerno5", …);
                 dtype ["float64"] | "float32"; check_dt [true] (Model.check_dt before running);
                 mass_matrix ["lumped"] | "consistent" (bdf2 / backward_euler only)
    [[effects]]  a list, each with ``kind`` (see the ``*Effect`` classes below):
                 fixed(nodes, components?) · fixed_region(lo, hi, nodes?, components?) · gravity(g) ·
                 load(nodes, force, times?, values?) · pressure(faces, times?, values?) ·
                 tool(radius, stiffness, times, centers, nodes?)
    [output]     xdmf [true], hdf5 [true]

Number of steps: ``n_steps = round(t_end / dt)`` rounded *up* to a multiple of ``save_every``,
so the run ends at ``n_steps · dt`` (≥ t_end up to half a step; :attr:`TimeConfig.t_end_effective`).

``nodes`` is a node-set name of the mesh, ``"surface"`` (every boundary node) or a list of node
indices; ``faces`` a face-set name.  Waveforms ``(times, values)`` are piecewise linear and held
constant outside the table (heartfem.effects).
"""

from __future__ import annotations

import difflib
import hashlib
import inspect
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import (
    BeforeValidator,
    Field,
    PlainSerializer,
    PlainValidator,
    PrivateAttr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from .schema import Strict, jsonable, read_toml, validated
from .. import shapes
from ..mesh import MeshError
from ..meshio_io import read_mesh
from ..scene import Scene
from ..stepping import DIFFRAX_SCHEMES, INTEGRATORS
from ..laws import get_law, Params
from ..effects import FixedNodes, Gravity, NodalLoad, Pressure, SphereTool, resolve_nodes

__all__ = [
    "ConfigError",
    "RunConfig",
    "MeshConfig",
    "MeshFileKeys",
    "resolve_file",
    "MaterialConfig",
    "TimeConfig",
    "OutputConfig",
    "FixedEffect",
    "FixedRegionEffect",
    "GravityEffect",
    "LoadEffect",
    "PressureEffect",
    "ToolEffect",
    "EFFECT_KINDS",
    "SHAPES",
    "load_config",
    "config_hash",
]

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}")

SHAPES = ("column", "ellipsoid_shell", "lv_ellipsoid")
"""Built-in shape names: functions of :mod:`heartfem.shapes`."""


class ConfigError(ValueError):
    """A config that cannot be used; the message names the file and the dotted key path."""


# --------------------------------------------------------------------------------------------
# field types
# --------------------------------------------------------------------------------------------


def _node_spec(value):
    """A node set name (non-empty str) or a non-empty list of node indices ≥ 0 → str | tuple."""
    if isinstance(value, str):
        if not value:
            raise ValueError("a node set name must not be empty")
        return value
    if isinstance(value, (list, tuple)) and value:
        if all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in value):
            idx = tuple(int(i) for i in value)
            if min(idx) < 0:
                raise ValueError(f"node indices must be ≥ 0, got {min(idx)}")
            return idx
    raise ValueError(
        f"expected a node set name, \"surface\" or a non-empty list of node indices, got {value!r}"
    )


NodeSpec = Annotated[
    Union[str, tuple[int, ...]],
    PlainValidator(_node_spec),
    PlainSerializer(lambda v: v if isinstance(v, str) else list(v), return_type=Any),
]
"""``nodes = "top"`` (a node set), ``"surface"`` (all boundary nodes) or ``[0, 4, 7]``."""


def _three(value):
    if isinstance(value, (list, tuple)) and len(value) != 3:
        raise ValueError(f"expected three numbers [x, y, z], got {len(value)}: {list(value)}")
    return value


Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_three)]

_AXES = "xyz"


def _components(value):
    """Held components: a non-empty list of "x", "y", "z" (or 0, 1, 2) → sorted letters."""
    items = [value] if isinstance(value, (str, int)) else value
    if not isinstance(items, (list, tuple)) or not items:
        raise ValueError(f'expected a non-empty list of "x", "y", "z", got {value!r}')
    out = set()
    for c in items:
        if isinstance(c, str) and c in _AXES and len(c) == 1:
            out.add(_AXES.index(c))
        elif isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 2:
            out.add(c)
        else:
            raise ValueError(f'components must be "x", "y", "z" (or 0, 1, 2), got {c!r}')
    return tuple(_AXES[i] for i in sorted(out))


Components = Annotated[
    tuple[str, ...],
    PlainValidator(_components),
    PlainSerializer(list, return_type=list[str]),
]
"""``components = ["z"]``: which coordinates a fixed node holds (a subset slides)."""
Times = Annotated[list[float], Field(min_length=1)]


def _non_decreasing(times: list[float]) -> list[float]:
    if any(b < a for a, b in zip(times, times[1:])):
        raise ValueError(f"times must be non-decreasing, got {times}")
    return times


def _same_length(values: list, info: ValidationInfo, what: str) -> list:
    times = info.data.get("times")
    if times is not None and len(values) != len(times):
        raise ValueError(f"{len(values)} {what} for {len(times)} times; give one per time")
    return values


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------


def _shape_function(name: str):
    return getattr(shapes, name)


def _plain(value) -> bool:
    """Whether ``value`` is a finite number, str, bool or None, or lists (and str-keyed tables) of them."""
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return math.isfinite(value)
    return value is None or isinstance(value, (str, int))


def resolve_file(path, base_dir=None) -> Path:
    """A config's file name made absolute against ``base_dir`` (the config file's folder)."""
    p = Path(path).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = Path(base_dir) / p
    return p


class MeshFileKeys(Strict):
    """The keys that name a mesh file — ``path``, ``markers``, ``facets`` — and its reading; the
    ``[mesh]`` tables of ``heartfem run`` (:class:`MeshConfig`) and of ``identify fit``
    (:class:`identify.config.MeshConfig`) both build on it.

    ``path``: the mesh file, relative to the config file's folder (:func:`heartfem.read_mesh`);
    ``markers``: a FEniCS XDMF's facet marker values → face-set names (``{ENDO = 1, EPI = 2}``);
    ``facets``: its facet markers in a second file (relative likewise).
    """

    path: str | None = None
    markers: dict[str, int] | None = None
    facets: str | None = None

    @model_validator(mode="after")
    def _markers_need_a_path(self):
        if self.path is None and (self.markers is not None or self.facets is not None):
            raise ValueError("mesh.markers and mesh.facets name the facet markers of a mesh file: give mesh.path")
        return self

    def resolve_path(self, base_dir=None) -> Path | None:
        """``path`` made absolute against ``base_dir`` (the config file's folder), or None."""
        return None if self.path is None else resolve_file(self.path, base_dir)

    def read(self, base_dir=None, source: str = "<config>", error: type[Exception] = ConfigError):
        """``heartfem.read_mesh(path, markers=, facets=)`` with both files resolved against
        ``base_dir``. A missing file or an unreadable mesh raises ``error`` naming ``source``,
        the key (``mesh.path`` / ``mesh.facets``) and the file looked for."""
        path = self.resolve_path(base_dir)
        if path is None:
            raise error(f"{source}: mesh.path: no mesh file given")
        if not path.is_file():
            raise error(f"{source}: mesh.path: {self.path}: no such mesh file (looked for {path})")
        facets = None
        if self.facets is not None:
            facets = resolve_file(self.facets, base_dir)
            if not facets.is_file():
                raise error(f"{source}: mesh.facets: {self.facets}: no such file (looked for {facets})")
        try:
            return read_mesh(path, markers=self.markers, facets=facets)
        except MeshError as exc:
            raise error(f"{source}: mesh.path: {exc}") from None


class MeshConfig(MeshFileKeys):
    """``shape`` (with ``options`` for ``heartfem.shapes.<shape>``) or ``path`` to a mesh file
    (with ``markers`` and ``facets``: :class:`MeshFileKeys`)."""

    shape: Literal["column", "ellipsoid_shell", "lv_ellipsoid"] | None = None
    options: dict[str, Any] = Field(default_factory=dict, validate_default=True)

    @field_validator("options")
    @classmethod
    def _shape_options(cls, options, info: ValidationInfo):
        shape = info.data.get("shape")
        if shape is None:
            return options
        params = inspect.signature(_shape_function(shape)).parameters
        valid = [k for k, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        unknown = [k for k in options if k not in valid]
        if unknown:
            hint = difflib.get_close_matches(unknown[0], valid, n=1)
            raise ValueError(
                f"unknown option {unknown[0]!r} for shape {shape!r}"
                + (f"; did you mean {hint[0]!r}?" if hint else "")
                + f" (valid options: {', '.join(valid)})"
            )
        # record every option, defaults filled in, so that the resolved config pins the mesh
        full = {k: params[k].default for k in valid if params[k].default is not params[k].empty}
        full.update(options)
        if not _plain(full):
            raise ValueError(f"options must be finite numbers, strings, booleans or lists of them, got {options}")
        return jsonable(full)

    @model_validator(mode="after")
    def _one_source(self):
        if (self.shape is None) == (self.path is None):
            raise ValueError(
                "give exactly one of mesh.shape (one of " + ", ".join(SHAPES) + ") or mesh.path"
            )
        if self.path is not None and self.options:
            raise ValueError("mesh.options apply to a built-in shape, not to mesh.path")
        return self

    def build(self, base_dir=None, source: str = "<config>"):
        """The TetMesh: ``heartfem.shapes.<shape>(**options)`` or ``heartfem.read_mesh(path)``.

        Raises ConfigError naming ``source`` and ``mesh.options`` or ``mesh.path``.
        """

        if self.shape is not None:
            try:
                return _shape_function(self.shape)(**self.options)
            except (TypeError, ValueError) as exc:  # MeshError is a ValueError
                raise ConfigError(f"{source}: mesh.options: {self.shape}(): {exc}") from None
        return self.read(base_dir, source)


class MaterialConfig(Strict):
    """θ = (λ, μ, φ, ψ) of MODEL.md §2 [stress, stress·time], rest density ρ, viscous switch."""

    lam: float
    mu: float = Field(gt=0)
    phi: float = Field(0.0, ge=0)
    psi: float = Field(0.0, ge=0)
    density: float = Field(1.0, gt=0)
    damping: bool = True
    law: Literal["svk", "clamped_svk"] = "svk"
    clamp: float = Field(0.2, gt=0, lt=1)
    formulation: Literal["standard", "anp"] = "standard"

    @model_validator(mode="after")
    def _anp_needs_a_split_law(self):
        if self.formulation == "anp" and self.law == "clamped_svk":
            raise ValueError("formulation 'anp' averages the volumetric part of the energy, and the "
                             "'clamped_svk' law has no volumetric split: use law = 'svk'")
        return self

    def elastic_law(self):
        """The :mod:`heartfem.laws` law object of ``law`` (and ``clamp``)."""
        return get_law(self.law, **({"clamp": self.clamp} if self.law == "clamped_svk" else {}))

    @field_validator("mu")
    @classmethod
    def _bulk_positive(cls, mu, info: ValidationInfo):
        lam = info.data.get("lam")
        if lam is not None and not lam + 2.0 * mu / 3.0 > 0:
            raise ValueError(
                f"the bulk modulus λ + 2μ/3 must be > 0, got λ = {lam:g}, μ = {mu:g}"
            )
        return mu


class TimeConfig(Strict):
    """Δt, end time, saving stride, scheme, precision and the Δt check."""

    dt: float = Field(gt=0)
    t_end: float = Field(gt=0)
    save_every: int = Field(10, ge=1)
    integrator: Literal[tuple(INTEGRATORS) + DIFFRAX_SCHEMES] = "symplectic"  # type: ignore[valid-type]
    dtype: Literal["float32", "float64"] = "float64"
    check_dt: bool = True
    mass_matrix: Literal["lumped", "consistent"] = "lumped"

    @model_validator(mode="after")
    def _consistent_mass_is_implicit(self):
        if self.mass_matrix == "consistent" and self.integrator not in ("bdf2", "backward_euler"):
            raise ValueError(f"mass_matrix = 'consistent' needs an implicit scheme (bdf2, backward_euler), "
                             f"not {self.integrator!r}: explicit steps invert the lumped masses")
        return self

    def build_integrator(self):
        """The integrator of ``integrator`` (a name, or BDF2 with ``mass_matrix``)."""
        if self.mass_matrix == "lumped":
            return self.integrator
        from ..stepping import BDF2

        return BDF2(order=1 if self.integrator == "backward_euler" else 2, mass_matrix=self.mass_matrix)

    @field_validator("t_end")
    @classmethod
    def _at_least_one_step(cls, t_end, info: ValidationInfo):
        dt = info.data.get("dt")
        if dt is not None and round(t_end / dt) < 1:
            raise ValueError(f"t_end = {t_end:g} is shorter than half a step (dt = {dt:g})")
        return t_end

    @property
    def n_steps(self) -> int:
        """``round(t_end / dt)`` rounded up to a multiple of ``save_every``."""
        raw = max(1, round(self.t_end / self.dt))
        return -(-raw // self.save_every) * self.save_every

    @property
    def n_saves(self) -> int:
        """Saved frames after the initial one: ``n_steps // save_every``."""
        return self.n_steps // self.save_every

    @property
    def t_end_effective(self) -> float:
        """The end time actually reached, ``n_steps · dt``."""
        return self.n_steps * self.dt


class OutputConfig(Strict):
    """Which trajectory files ``heartfem run`` writes."""

    xdmf: bool = True
    hdf5: bool = True


# --------------------------------------------------------------------------------------------
# effects
# --------------------------------------------------------------------------------------------


def _axes(letters) -> tuple[int, ...]:
    return tuple(_AXES.index(c) for c in letters)


class _Effect(Strict):
    #: the key that names the mesh set this effect acts on (blamed when the set is wrong)
    _set_key: ClassVar[str | None] = "nodes"

    def to_effect(self, mesh):  # pragma: no cover - abstract
        raise NotImplementedError


class _TimedEffect(_Effect):
    """An effect with a time table: ``times`` non-decreasing, ``values`` (where the effect has
    them) one per time."""

    @field_validator("times", check_fields=False)
    @classmethod
    def _times(cls, times):
        return _non_decreasing(times)

    @field_validator("values", check_fields=False)
    @classmethod
    def _values(cls, values, info: ValidationInfo):
        return _same_length(values, info, "values")


class FixedEffect(_Effect):
    """``kind = "fixed"``: the nodes stay at rest (heartfem.FixedNodes); ``components``
    (default all of x, y, z) are the coordinates held, a subset slides (e.g. ``["z"]``)."""

    kind: Literal["fixed"]
    nodes: NodeSpec
    components: Components = ("x", "y", "z")

    def to_effect(self, mesh):
        return FixedNodes(self.nodes, _axes(self.components))


class FixedRegionEffect(_Effect):
    """``kind = "fixed_region"``: fix the nodes whose rest position lies in the box [lo, hi]
    (closed), optionally only those of the node set ``nodes``; becomes FixedNodes(indices)."""

    kind: Literal["fixed_region"]
    lo: Vec3
    hi: Vec3
    nodes: NodeSpec | None = None
    components: Components = ("x", "y", "z")

    @field_validator("hi")
    @classmethod
    def _ordered(cls, hi, info: ValidationInfo):
        lo = info.data.get("lo")
        if lo is not None and any(h < l for l, h in zip(lo, hi)):
            raise ValueError(f"need lo ≤ hi in every coordinate, got lo = {list(lo)}, hi = {list(hi)}")
        return hi

    def select(self, mesh) -> np.ndarray:
        """Sorted indices of the nodes in the box (and in ``nodes`` when given)."""
        p = mesh.points
        inside = np.all((p >= np.asarray(self.lo)) & (p <= np.asarray(self.hi)), axis=1)
        if self.nodes is not None:
            allowed = np.zeros(mesh.n_nodes, dtype=bool)
            allowed[resolve_nodes(mesh, self.nodes, "fixed_region")] = True
            inside &= allowed
        return np.flatnonzero(inside)

    def to_effect(self, mesh):
        return FixedNodes(tuple(int(i) for i in self.select(mesh)), _axes(self.components))


class GravityEffect(_Effect):
    """``kind = "gravity"``: body force m g, ``g`` [length/time²] in the mesh's units (required:
    there is no sensible default when the units are the mesh's)."""

    _set_key: ClassVar[str | None] = None
    kind: Literal["gravity"]
    g: Vec3

    def to_effect(self, mesh):
        return Gravity(tuple(self.g))


class LoadEffect(_TimedEffect):
    """``kind = "load"``: total ``force`` [force] × w(t) shared by the nodes; w from
    ``times``/``values`` (default: constant 1)."""

    kind: Literal["load"]
    nodes: NodeSpec
    force: Vec3
    times: Times = [0.0]
    values: list[float] = [1.0]

    def to_effect(self, mesh):
        return NodalLoad(self.nodes, tuple(self.force), tuple(self.times), tuple(self.values))


class PressureEffect(_TimedEffect):
    """``kind = "pressure"``: follower pressure p(t) [force/length²] on the face set ``faces``."""

    _set_key: ClassVar[str | None] = "faces"
    kind: Literal["pressure"]
    faces: str = Field(min_length=1)
    times: Times = [0.0]
    values: list[float] = [1.0]

    def to_effect(self, mesh):
        return Pressure(self.faces, tuple(self.times), tuple(self.values))


class ToolEffect(_TimedEffect):
    """``kind = "tool"``: a rigid sphere of ``radius`` with penalty ``stiffness`` [force/length]
    whose centre follows ``centers`` (one per time) piecewise linearly; touches ``nodes``."""

    kind: Literal["tool"]
    radius: float = Field(gt=0)
    stiffness: float = Field(gt=0)
    times: Times
    centers: list[Vec3]
    nodes: NodeSpec = "surface"

    @field_validator("centers")
    @classmethod
    def _centers(cls, centers, info: ValidationInfo):
        return _same_length(centers, info, "centers")

    def to_effect(self, mesh):
        return SphereTool(self.radius, self.stiffness, tuple(self.times),
                          tuple(tuple(c) for c in self.centers), self.nodes)


EFFECT_KINDS = {
    "fixed": FixedEffect,
    "fixed_region": FixedRegionEffect,
    "gravity": GravityEffect,
    "load": LoadEffect,
    "pressure": PressureEffect,
    "tool": ToolEffect,
}

EffectConfig = Annotated[
    Union[FixedEffect, FixedRegionEffect, GravityEffect, LoadEffect, PressureEffect, ToolEffect],
    Field(discriminator="kind"),
]


# --------------------------------------------------------------------------------------------
# the run config
# --------------------------------------------------------------------------------------------


class RunConfig(Strict):
    """A whole run: mesh, material, time stepping, effects and outputs (module docstring)."""

    name: str
    description: str = ""
    mesh: MeshConfig
    material: MaterialConfig
    time: TimeConfig
    effects: list[EffectConfig] = Field(default_factory=list)
    output: OutputConfig = Field(default_factory=OutputConfig)

    @field_validator("name")
    @classmethod
    def _folder_name(cls, name):
        if not _NAME.fullmatch(name):
            raise ValueError(
                f"{name!r} cannot name an output folder: use 1–100 letters, digits, '_', '.' or '-', "
                "starting with a letter or digit"
            )
        return name

    _source: str = PrivateAttr("<config>")
    _base_dir: Path | None = PrivateAttr(None)

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>", base_dir=None) -> "RunConfig":
        """Validate a plain dict; :class:`ConfigError` names ``source`` and each key path."""
        cfg = validated(cls, data, source, ConfigError)
        cfg._source = str(source)
        cfg._base_dir = None if base_dir is None else Path(base_dir)
        return cfg

    @property
    def source(self) -> str:
        """The file (or label) this config came from, used in error messages."""
        return self._source

    def _error(self, key: str, message) -> ConfigError:
        return ConfigError(f"{self._source}: {key}: {message}")

    # ---------------------------------------------------------------- outputs
    def resolved(self) -> dict:
        """The full config with every default filled in, as JSON-serialisable data."""
        return self.model_dump(mode="json")

    def hash(self) -> str:
        """:func:`config_hash` of :meth:`resolved`."""
        return config_hash(self.resolved())

    def params(self):
        """θ = heartfem.Params(λ, μ, φ, ψ) as Python floats."""
        m = self.material
        return Params(m.lam, m.mu, m.phi, m.psi)

    def mesh_path(self) -> Path | None:
        """``mesh.path`` resolved against the config file's folder, or None for a shape."""
        return self.mesh.resolve_path(self._base_dir)

    def build_mesh(self):
        """The TetMesh: ``heartfem.shapes.<shape>(**options)`` or ``heartfem.read_mesh(path)``."""
        return self.mesh.build(self._base_dir, self._source)

    def build_effects(self, mesh) -> list:
        """heartfem effects, each checked against the mesh; errors name ``effects[i].<key>``."""
        out = []
        for i, e in enumerate(self.effects):
            key = f"effects[{i}]"
            spec = getattr(e, e._set_key) if e._set_key else None
            where = f"{key}.{e._set_key}"
            try:
                if e._set_key == "faces":
                    if len(mesh.face_set(spec)) == 0:
                        raise MeshError(f"face set {spec!r} is empty")
                elif spec is not None and len(resolve_nodes(mesh, spec, where)) == 0:
                    raise MeshError(f"node set {spec!r} is empty")
            except ValueError as exc:  # MeshError (a missing set) or resolve_nodes' index range
                raise self._error(where, str(exc).removeprefix(f"{where}: ")) from None
            if isinstance(e, FixedRegionEffect) and len(e.select(mesh)) == 0:
                lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
                raise self._error(
                    key, f"the box lo = {list(e.lo)}, hi = {list(e.hi)} holds no node"
                    + (f" of {e.nodes!r}" if e.nodes is not None else "")
                    + f" (the mesh spans {np.round(lo, 4).tolist()} to {np.round(hi, 4).tolist()})"
                )
            out.append(e.to_effect(mesh))
        return out

    def build_scene(self, mesh=None):
        """The :class:`heartfem.Scene` (mesh built unless given); compile it with
        ``scene.compile(self.time.build_integrator())``.

        Raises ConfigError for a bad mesh source, a missing or empty node/face set, or
        ``dtype = "float64"`` while JAX's 64-bit mode is off (it would silently run in float32).
        """
        import jax

        if self.time.dtype == "float64" and not jax.config.jax_enable_x64:
            raise self._error(
                "time.dtype",
                'float64 needs jax_enable_x64; call jax.config.update("jax_enable_x64", True) '
                'first (heartfem run does) or use dtype = "float32"',
            )
        mesh = self.build_mesh() if mesh is None else mesh
        return Scene(mesh, tuple(self.build_effects(mesh)), density=self.material.density,
                     damping=self.material.damping, dtype=self.time.dtype, law=self.material.elastic_law(),
                     formulation=self.material.formulation)


# --------------------------------------------------------------------------------------------
# loading and hashing
# --------------------------------------------------------------------------------------------


def load_config(path) -> RunConfig:
    """Read and validate a TOML run config.

    Raises:
        FileNotFoundError: no such file.
        ConfigError: invalid TOML or an invalid field; the message names the file and key path.
    """
    path, data = read_toml(path, ConfigError)
    return RunConfig.from_dict(data, source=str(path), base_dir=path.parent)


def config_hash(resolved: dict) -> str:
    """First 12 hex digits of the sha256 of the canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(resolved, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:12]
