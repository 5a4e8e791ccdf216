"""Time averages of a trajectory over windows — what a gated acquisition records.

A gated study (SPECT, MRI) bins hundreds of beats into F gates of the R–R interval and averages the
counts in each: gate g shows the mean of the state over its window ``[g, g+1) · rr / F``, not the
state at one instant.  :func:`window_means` returns those means exactly for the piecewise-linear
interpolant of saved frames (trapezoids, split at the window edges), as one linear map
``mean_g = Σ_t W[g, t] value_t`` — so it is differentiable in the values and costs one small
matrix product.  A constant gives itself; a linear motion gives its value at the window's midpoint
(both tested).
"""

from __future__ import annotations

import numpy as np

import jax.numpy as jnp

__all__ = ["window_weights", "window_means", "gate_windows"]


def gate_windows(rr: float, frames: int, *, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(starts, ends)`` of ``frames`` equal gates of an R–R interval ``rr`` [time] from ``t0``."""
    if not (rr > 0 and int(frames) == frames and frames >= 1):
        raise ValueError(f"gate_windows: need rr > 0 and a whole number of frames ≥ 1, got rr = {rr}, frames = {frames}")
    edges = t0 + rr * np.arange(int(frames) + 1) / int(frames)
    return edges[:-1], edges[1:]


def window_weights(times, starts, ends) -> np.ndarray:
    """``W (G, T)``: ``W @ values`` = the mean over ``[starts[g], ends[g]]`` of the piecewise-linear
    interpolant through ``(times[t], values[t])``.  ``times`` increasing; windows inside them."""
    t = np.asarray(times, np.float64).reshape(-1)
    a, b = np.asarray(starts, np.float64).reshape(-1), np.asarray(ends, np.float64).reshape(-1)
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("window_weights: times must be at least two, strictly increasing")
    if a.shape != b.shape or np.any(b <= a):
        raise ValueError("window_weights: every window needs end > start")
    tol = 1e-9 * (t[-1] - t[0])
    if np.any(a < t[0] - tol) or np.any(b > t[-1] + tol):
        raise ValueError(f"window_weights: windows [{a.min():g}, {b.max():g}] reach outside the saved times "
                         f"[{t[0]:g}, {t[-1]:g}]: simulate the whole span")
    W = np.zeros((a.size, t.size))
    for g in range(a.size):
        for i in range(t.size - 1):
            lo, hi = max(a[g], t[i]), min(b[g], t[i + 1])
            if hi <= lo:
                continue
            m = (0.5 * (lo + hi) - t[i]) / (t[i + 1] - t[i])  # where the segment's mean value sits
            W[g, i] += (hi - lo) * (1.0 - m)
            W[g, i + 1] += (hi - lo) * m
        W[g] /= b[g] - a[g]
    return W


def window_means(times, values, starts, ends):
    """``(G, ...)`` window means of ``values (T, ...)`` saved at ``times (T,)`` (module docstring)."""
    W = jnp.asarray(window_weights(times, starts, ends), jnp.asarray(values).dtype)
    return jnp.tensordot(W, values, axes=1)
