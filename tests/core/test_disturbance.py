"""Tests of rvdjax.core.disturbance: closed forms of the models, their bounds, purity in
(t, key), the dtype, and the ``Disturbance`` module's selection by kind."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.core import disturbance as dist

# --------------------------------------------------------------------------------------
# Disturbances
# --------------------------------------------------------------------------------------

T_GRID = jnp.linspace(0.0, 600.0, 6001)


def test_sinusoid_disturbance():
    phi = jax.vmap(dist.sinusoid_disturbance)(T_GRID)
    t = np.asarray(T_GRID)
    s, c = np.sin(0.1 * t), np.cos(0.1 * t)
    expected = 0.005 * np.stack([s, c, -s, s, c, -s], 1)  # the same for torque and force
    np.testing.assert_allclose(phi, expected, atol=1e-15)

    # per-component arrays, vmapped over Monte Carlo samples of amplitude/frequency/phase
    rng = np.random.default_rng(7)
    amp = jnp.asarray(rng.uniform(-0.01, 0.01, (8, 6)))
    freq = jnp.asarray(rng.uniform(0.01, 1.0, (8, 6)))
    ph = jnp.asarray(rng.uniform(0, 2 * np.pi, (8, 6)))
    f = jax.vmap(jax.vmap(dist.sinusoid_disturbance, (0, None, None, None)), (None, 0, 0, 0))
    phi = np.asarray(f(T_GRID, amp, freq, ph))  # [8, T, 6]
    th = np.asarray(freq)[:, None, :] * t[None, :, None] + np.asarray(ph)[:, None, :]
    pattern = np.where([0, 1, 0, 0, 1, 0], np.cos(th), np.sin(th)) * [1, 1, -1, 1, 1, -1]
    np.testing.assert_allclose(phi, np.asarray(amp)[:, None, :] * pattern, atol=1e-15)
    bound = jax.vmap(dist.disturbance_bound)(amp)
    assert np.all(np.abs(phi) <= np.asarray(bound)[:, None, :])
    assert np.all(np.max(np.abs(phi), axis=1) > 0.99 * np.asarray(bound))  # bound is tight

    np.testing.assert_array_equal(dist.constant_disturbance(3.0, 0.2), np.full(6, 0.2))
    val = jnp.arange(6.0)
    np.testing.assert_array_equal(
        jax.vmap(dist.constant_disturbance, (0, None))(T_GRID[:4], val)[3], val
    )


def test_bounded_random_disturbance():
    keys = jax.random.split(jax.random.key(0), 64)
    bound = jnp.array([1e-3, 2e-3, 3e-3, 0.01, 0.02, 0.05])
    f = jax.jit(
        jax.vmap(jax.vmap(dist.bounded_random_disturbance, (0, None, None)), (None, 0, None))
    )
    phi = np.asarray(f(T_GRID, keys, bound))  # [64, T, 6]
    assert np.all(np.isfinite(phi))
    assert np.all(np.abs(phi) <= np.asarray(bound))
    assert np.max(np.abs(phi) / np.asarray(bound)) > 0.7  # uses a good part of the range
    # smooth: |dphi/dt| <= bound * max_frequency (0.2 rad/s)
    rate = np.abs(np.diff(phi, axis=1)) / float(T_GRID[1] - T_GRID[0])
    assert np.all(rate <= 0.2 * np.asarray(bound) * (1 + 1e-6))
    # pure in (t, key): same key reproduces, different keys differ
    again = dist.bounded_random_disturbance(T_GRID[123], keys[5], bound)
    np.testing.assert_allclose(again, phi[5, 123], rtol=1e-12, atol=0)
    assert np.max(np.abs(phi[0] - phi[1])) > 1e-4
    # scalar bound, and the bound helper
    phi_s = jax.vmap(dist.bounded_random_disturbance, (0, None))(T_GRID, keys[0])
    assert np.all(np.abs(phi_s) <= 0.005)
    np.testing.assert_array_equal(dist.disturbance_bound(0.005), np.full(6, 0.005))


def test_float32_preserved():
    f32 = jnp.float32
    t = jnp.asarray(1.5, f32)
    assert dist.sinusoid_disturbance(t).dtype == f32
    assert dist.constant_disturbance(t, 0.1).dtype == f32
    assert dist.bounded_random_disturbance(t, jax.random.key(1)).dtype == f32
    assert dist.disturbance_bound(jnp.asarray(0.1, f32)).dtype == f32


def test_module_selects_the_model_by_kind_and_rejects_others():
    """Each kind against its closed form in NumPy (the random one, which has none, by its
    properties: bounded by the amplitude, slower than the top frequency, linear in the
    amplitude, drawn from the key), evaluated over a time grid."""
    key = jax.random.key(3)
    a, w, ph = 0.01, 0.3, 0.2
    t = np.linspace(0.0, 60.0, 601)
    call = lambda kind, amp=a, k=key: np.asarray(jax.vmap(
        dist.Disturbance(jnp.asarray(amp), jnp.asarray(w), jnp.asarray(ph), k, kind=kind)
    )(jnp.asarray(t)))  # fmt: skip
    th = w * t + ph
    sin, cos = np.sin(th), np.cos(th)
    np.testing.assert_allclose(call("sinusoid"), a * np.stack([sin, cos, -sin, sin, cos, -sin], 1),
                               rtol=0, atol=1e-15)  # fmt: skip
    np.testing.assert_array_equal(call("constant"), np.full((t.size, 6), a))
    np.testing.assert_array_equal(call("none"), np.zeros((t.size, 6)))
    r = call("random")
    assert np.all(np.abs(r) <= a) and np.max(np.abs(r)) > 0.3 * a
    assert np.all(np.abs(np.diff(r, axis=0)) / 0.1 <= 0.2 * a * (1 + 1e-9))
    np.testing.assert_allclose(call("random", amp=2 * a), 2 * r, rtol=1e-14, atol=0)
    assert np.max(np.abs(call("random", k=jax.random.key(4)) - r)) > 0.1 * a
    with pytest.raises(ValueError, match="disturbance.kind = 'gust' is invalid"):
        dist.Disturbance(jnp.asarray(a), jnp.asarray(w), jnp.asarray(ph), key, kind="gust")
