"""Native (C++) XLA FFI kernels on the CPU backend: internal forces of linear tets (K = 4,
slot-major), of quadratic tets (element by element: 10 nodes gathered once for the element's
quadrature points), and of K-slot groups (EFG points, ragged live slots), and the sparse
interpolation rows of an EFG patch's contact points (interpolate, spread).

XLA's CPU backend gathers and scatters element by element (≈1–2 ns per value here) and re-emits a
fused expression once per output of a concatenation, so the pure-JAX kernel costs 60–170 ns per
tet-step.  ``tet_forces.cc`` computes the same eq 8 in one vectorised element loop plus a
conflict-free node gather, on XLA's own intra-op thread pool.

The library is compiled on first use with the system C++ compiler into a per-user cache
(``$HEARTFEM_CACHE`` or ``~/.cache/heartfem``), keyed by the source, the jaxlib version and the
flags.  Where no compiler is found, :func:`available` is False and heartfem uses the pure-JAX
kernel, which is always the reference for derivatives.  ``HEARTFEM_NATIVE=0`` disables it.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

__all__ = ["available", "load", "TARGETS", "GROUP_TARGETS", "P2_TARGETS", "ROW_TARGETS"]

_SRC = Path(__file__).with_name("tet_forces.cc")
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-ffp-contract=fast", "-fopenmp-simd", "-std=c++17", "-shared",
          "-fPIC"]
TARGETS = {"float32": "heartfem_tet_forces_f32", "float64": "heartfem_tet_forces_f64"}
#: the K-slot (EFG) group kernel, same formula, ragged layout of the live slots
GROUP_TARGETS = {"float32": "heartfem_group_forces_f32", "float64": "heartfem_group_forces_f64"}
#: quadratic (10-node) tets element by element: gather once, all the element's points, assemble once
P2_TARGETS = {"float32": "heartfem_p2_forces_f32", "float64": "heartfem_p2_forces_f64"}
#: sparse interpolation rows and their transpose (an EFG patch's contact points)
ROW_TARGETS = {op: {"float32": f"heartfem_{op}_f32", "float64": f"heartfem_{op}_f64"} for op in ("interpolate", "spread")}


def _cache_dir() -> Path:
    return Path(os.environ.get("HEARTFEM_CACHE", Path.home() / ".cache" / "heartfem"))


def _build() -> Path:
    import jax
    import jaxlib

    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX)")
    src = _SRC.read_bytes()
    key = hashlib.sha256(src + jaxlib.__version__.encode() + " ".join(_FLAGS + [cxx]).encode()).hexdigest()[:16]
    lib = _cache_dir() / f"tet_forces-{key}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        out = Path(tmp) / lib.name
        cmd = [cxx, *_FLAGS, f"-I{jax.ffi.include_dir()}", str(_SRC), "-o", str(out)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"compiling {_SRC.name} failed:\n{res.stderr[-2000:]}")
        os.replace(out, lib)  # atomic: parallel test workers may build at once
    return lib


@functools.cache
def load() -> bool:
    """Build (if needed), load and register the FFI targets; True on success."""
    if os.environ.get("HEARTFEM_NATIVE", "1") == "0":
        return False
    import jax

    try:
        lib = ctypes.cdll.LoadLibrary(str(_build()))
        rows = [n for t in ROW_TARGETS.values() for n in t.values()]
        for name in (*TARGETS.values(), *GROUP_TARGETS.values(), *P2_TARGETS.values(), *rows):
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    except Exception as exc:  # no compiler, old jaxlib headers...: fall back, loudly
        warnings.warn(f"heartfem native CPU kernel unavailable, using the pure-JAX kernel: {exc}", stacklevel=2)
        return False
    return True


def available() -> bool:
    """Whether the native CPU kernel can be used in this process."""
    return load()
