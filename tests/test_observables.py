"""Observables of a beat: gate-averaged frames (heartfem.stepping.averaging) and the differentiable
cavity volume (heartfem.mesh.cavity_volume_function)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import heartfem as hf
from heartfem.stepping import gate_windows, window_means, window_weights


def test_gate_means_of_constant_linear_and_quadratic_motion(x64):
    """A constant gives itself; a linear motion its value at each window's midpoint (exact, even
    with uneven saves that do not fall on the gate edges); a quadratic one converges at O(Δt²)."""
    rng = np.random.default_rng(0)
    t = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 37)]))
    a, b = gate_windows(1.0, 16)
    c = jnp.asarray(rng.standard_normal((5, 3)))
    const = window_means(t, jnp.broadcast_to(c, (t.size, 5, 3)), a, b)
    np.testing.assert_allclose(np.asarray(const), np.broadcast_to(np.asarray(c), (16, 5, 3)), rtol=1e-13)
    lin = window_means(t, jnp.asarray(2.0 + 3.0 * t), a, b)
    np.testing.assert_allclose(np.asarray(lin), 2.0 + 3.0 * 0.5 * (a + b), rtol=1e-13)
    exact = (b**3 - a**3) / (3 * (b - a))  # mean of t² over each gate
    errs = [np.abs(np.asarray(window_means(tt, jnp.asarray(tt**2), a, b)) - exact).max()
            for tt in (np.linspace(0, 1, 65), np.linspace(0, 1, 129))]
    assert 3.5 < errs[0] / errs[1] < 4.5
    assert np.allclose(window_weights(t, a, b).sum(axis=1), 1.0)


def test_gate_windows_and_weights_refuse_bad_input():
    with pytest.raises(ValueError, match="whole number of frames"):
        gate_windows(1.0, 0)
    with pytest.raises(ValueError, match="outside the saved times"):
        window_weights(np.linspace(0, 0.5, 5), *gate_windows(1.0, 4))
    with pytest.raises(ValueError, match="strictly increasing"):
        window_weights([0.0, 0.0, 1.0], [0.0], [1.0])


@pytest.mark.parametrize("order", [1, 2])
def test_cavity_volume_function_is_cavity_volume_and_differentiable(x64, order):
    mesh = hf.shapes.lv_ellipsoid(n_circ=8, n_long=5, n_trans=1, order=order)
    rng = np.random.default_rng(2)
    x = mesh.points + 0.05 * rng.standard_normal(mesh.points.shape)
    V = hf.cavity_volume_function(mesh)
    assert float(V(jnp.asarray(x))) == pytest.approx(hf.cavity_volume(mesh, points=x), rel=1e-13)
    u = rng.standard_normal(x.shape)
    h = 1e-5
    fd = (hf.cavity_volume(mesh, points=x + h * u) - hf.cavity_volume(mesh, points=x - h * u)) / (2 * h)
    assert float(jnp.sum(jax.grad(V)(jnp.asarray(x)) * u)) == pytest.approx(fd, rel=1e-7)
    frames = jnp.stack([jnp.asarray(mesh.points), jnp.asarray(x)])
    np.testing.assert_allclose(np.asarray(jax.vmap(V)(frames)),
                               [hf.cavity_volume(mesh), hf.cavity_volume(mesh, points=x)], rtol=1e-13)


def test_twitch_is_a_smooth_single_contraction(x64):
    from heartfem.effects import twitch, waveform

    times, values = twitch(60.0, 0.1, 0.3)
    T = waveform(times, values, jnp.float64)
    assert float(T(0.05)) == 0.0 and float(T(0.5)) == 0.0  # before onset, after relaxation
    assert float(T(0.25)) == pytest.approx(60.0, rel=1e-12)  # the peak at mid-twitch
    t = np.linspace(0.1, 0.4, 1001)
    exact = 60.0 * np.sin(np.pi * (t - 0.1) / 0.3) ** 2
    assert np.abs(np.asarray(jax.vmap(T)(jnp.asarray(t))) - exact).max() < 3e-3 * 60.0
    with pytest.raises(ValueError, match="duration > 0"):
        twitch(1.0, 0.0, 0.0)
