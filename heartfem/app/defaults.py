"""Where the shipped configs live, and the default run config when they are not there.

``heartfem run`` without a CONFIG runs ``configs/table1_heart.toml`` from the ``configs/`` folder
next to the package (a source checkout or an editable install).  A wheel does not ship that
folder, so :data:`TABLE1_HEART` holds the same config as a dict (a test keeps the two equal).
"""

from __future__ import annotations

import os
from pathlib import Path
from .config import load_config, RunConfig

__all__ = ["cache_dir", "use_compilation_cache", "DEFAULT_CONFIG", "TABLE1_HEART", "source_root", "configs_dir", "default_config"]

DEFAULT_CONFIG = "table1_heart.toml"

TABLE1_HEART = {
    "name": "table1_heart",
    "description": "Table 1 heart: idealised LV fixed at its base, poked on the epicardium by a sphere",
    "mesh": {"shape": "lv_ellipsoid", "options": {"n_circ": 13, "n_long": 9, "n_trans": 2}},
    "material": {"lam": 0.04, "mu": 1.6e-3, "phi": 1.0e-4, "psi": 1.0e-4, "density": 1.0, "damping": True},
    "time": {
        "dt": 7.5e-3,
        "t_end": 450.0,
        "save_every": 250,
        "integrator": "semi_implicit",
        "dtype": "float64",
        "check_dt": True,
    },
    "effects": [
        {"kind": "fixed", "nodes": "BASE"},
        {
            "kind": "tool",
            "radius": 3.0,
            "stiffness": 1.0,
            "times": [0.0, 200.0, 300.0, 400.0],
            "centers": [[12.9, 0.0, -4.72], [11.72, 0.0, -4.72], [11.72, 0.0, -4.72], [12.9, 0.0, -4.72]],
            "nodes": "EPI",
        },
    ],
    "output": {"xdmf": True, "hdf5": True},
}
"""The content of ``configs/table1_heart.toml`` (comments there explain the choices)."""


def source_root() -> Path:
    """The folder holding the ``heartfem`` package (a source checkout's root, or site-packages)."""
    return Path(__file__).resolve().parents[2]


def configs_dir() -> Path | None:
    """The ``configs/`` folder beside the ``heartfem`` package, or None when absent."""
    d = source_root() / "configs"
    return d if d.is_dir() else None


def default_config():
    """The default run config: the shipped TOML file if present, else :data:`TABLE1_HEART`."""
    d = configs_dir()
    if d is not None and (d / DEFAULT_CONFIG).is_file():
        return load_config(d / DEFAULT_CONFIG)
    return RunConfig.from_dict(TABLE1_HEART, source=f"<built-in {DEFAULT_CONFIG}>")


def cache_dir(*parts: str) -> Path:
    """The project's cache folder (``$HEARTFEM_CACHE``, else ``~/.cache/heartfem``) joined with
    ``parts``, created: where results that a later run should find again live (long references),
    outside any results folder that a run replaces whole."""
    d = Path(os.environ.get("HEARTFEM_CACHE", Path.home() / ".cache" / "heartfem")).joinpath(*parts)
    d.mkdir(parents=True, exist_ok=True)
    return d



def use_compilation_cache(enabled: bool = True, *, min_compile_time_s: float = 0.2) -> Path | None:
    """Turn on JAX's persistent compilation cache in :func:`cache_dir` ``("xla")``, so that a second
    run of a command loads its compiled executables instead of compiling them again; returns the
    folder, or None when off (``enabled`` False, or ``$HEARTFEM_COMPILE_CACHE`` = ``0``).

    Every executable that took ≥ ``min_compile_time_s`` to compile is kept.  JAX (0.10) does not cache executables
    that call back into Python (``pure_callback``): BDF2's SuperLU solve is one, so the implicit
    scenes and ``identify fit``'s cycle compile on every run; the explicit schemes, the renderers
    and the small jits around them are cached.  The console scripts call this (``--no-compile-cache``
    turns it off); library code and tests never do."""
    if not enabled or os.environ.get("HEARTFEM_COMPILE_CACHE", "1") == "0":
        return None
    import jax

    d = cache_dir("xla")
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return d
