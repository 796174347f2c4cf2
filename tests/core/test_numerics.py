"""Tests of rvdjax.core.numerics against NumPy's float64 functions (the oracle): ``nonneg_pow``
against ``power`` in both dtypes, at 0, and its gradients against ``p a^(p-1)`` and
``a^p log a`` (0 at ``a = 0``); ``sincos`` against ``sin``/``cos`` and ``atan2`` against
``arctan2`` in every octant, with their derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.core.numerics import atan2, nonneg_pow, sincos

DTYPES = [jnp.float32, jnp.float64]

_A = np.concatenate([np.geomspace(1e-30, 1e30, 61), [0.3, 1.0, 7.5]])
_P = np.array([0.1, 0.5, 0.99, 1.0, 1.7, 3.0, -0.4, -2.0])


@jax.jit
def _values_and_grads(a, p):
    """``nonneg_pow`` and its two partial derivatives on the grid ``a [n] x p [m]``."""
    f = jax.vmap(jax.vmap(jax.value_and_grad(nonneg_pow, argnums=(0, 1)), (None, 0)), (0, None))
    y, (da, dp) = f(a, p)
    return y, da, dp


@pytest.mark.parametrize("dtype", DTYPES)
def test_nonneg_pow_matches_numpy_power(dtype):
    finfo = np.finfo(dtype)
    # |p| <= 3: a within max^(+-1/4) keeps every power and derivative in range.
    a = _A[(_A > finfo.max**-0.25) & (_A < finfo.max**0.25)].astype(dtype)
    p = _P.astype(dtype)
    y, da, dp = (
        np.asarray(x, np.float64) for x in _values_and_grads(jnp.asarray(a), jnp.asarray(p))
    )
    a64, p64 = a.astype(np.float64)[:, None], p.astype(np.float64)[None, :]
    ref = np.power(a64, p64)
    # exp(p log a): relative error a few ulp times (1 + |p log a|).
    tol = 8 * finfo.eps * (1.0 + np.abs(p64 * np.log(a64)))
    np.testing.assert_array_less(np.abs(y - ref) / ref, tol)
    np.testing.assert_array_less(
        np.abs(da - p64 * ref / a64) / np.abs(p64 * ref / a64), tol + 4 * finfo.eps
    )
    d_ref = ref * np.log(a64)
    ok = np.abs(d_ref) > 0
    np.testing.assert_array_less(
        np.abs(dp - d_ref)[ok] / np.abs(d_ref)[ok], (tol + 4 * finfo.eps)[ok] * 4
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_nonneg_pow_at_zero_is_the_power_and_gradient_safe(dtype):
    p = jnp.asarray(_P, dtype)
    y, da, dp = (np.asarray(x) for x in _values_and_grads(jnp.zeros((1,), dtype), p))
    with np.errstate(divide="ignore"):
        ref = np.power(np.zeros_like(_P), _P)  # 0, or inf for p < 0
    np.testing.assert_array_equal(y[0], ref)
    assert np.all(da == 0) and np.all(dp == 0)
    assert float(nonneg_pow(jnp.asarray(0.0, dtype), jnp.asarray(0.0, dtype))) == 1.0


_X = {
    np.float32: np.concatenate(
        [
            np.linspace(-10.0, 10.0, 4001),
            np.geomspace(1e-30, 1e6, 400),
            -np.geomspace(1e-30, 1e6, 400),
        ]
    ),
    np.float64: np.concatenate(
        [
            np.linspace(-10.0, 10.0, 4001),
            np.geomspace(1e-300, 1e12, 400),
            -np.geomspace(1e-300, 1e12, 400),
        ]
    ),
}
_sincos_and_grads = jax.jit(
    jax.vmap(
        lambda x: (
            sincos(x),
            jax.grad(lambda u: sincos(u)[0])(x),
            jax.grad(lambda u: sincos(u)[1])(x),
        )
    )
)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_matches_numpy_and_its_derivatives(dtype):
    """Within one ulp (absolute) of numpy's float64 sin/cos over the documented range, exact
    signs and relative accuracy near 0, and derivatives (cos, -sin)."""
    x = _X[dtype].astype(dtype)
    (s, c), ds, dc = (
        jax.tree.map(lambda a: np.asarray(a, np.float64), o)
        for o in _sincos_and_grads(jnp.asarray(x))
    )
    x64 = x.astype(np.float64)
    eps = float(np.finfo(dtype).eps)
    np.testing.assert_array_less(np.abs(s - np.sin(x64)), eps)
    np.testing.assert_array_less(np.abs(c - np.cos(x64)), eps)
    tiny = np.abs(x64) < 1e-3  # sin x = x (1 + O(x^2)): relative accuracy, the sign included
    np.testing.assert_allclose(s[tiny], np.sin(x64[tiny]), rtol=2 * eps, atol=0)
    np.testing.assert_allclose(ds, c, rtol=0, atol=0)
    np.testing.assert_allclose(dc, -s, rtol=0, atol=0)
    assert s[x64 == 0].size == 0 or np.all(s[x64 == 0] == 0)


_atan2_and_grads = jax.jit(jax.vmap(jax.value_and_grad(atan2, argnums=(0, 1))))


@pytest.mark.parametrize("dtype", DTYPES)
def test_atan2_matches_numpy_in_every_octant(dtype):
    rng = np.random.default_rng(0)
    ang = np.concatenate([rng.uniform(-np.pi, np.pi, 4000), np.arange(-8, 9) * np.pi / 4])
    rad = 10 ** rng.uniform(-20, 20, ang.size)
    y, x = (rad * np.sin(ang)).astype(dtype), (rad * np.cos(ang)).astype(dtype)
    y = np.concatenate([y, [0, 0, 1, -1, 2.5]]).astype(dtype)  # the axes, and y = x
    x = np.concatenate([x, [1, -1, 0, 0, 2.5]]).astype(dtype)
    got, (dy, dx) = (
        jax.tree.map(lambda a: np.asarray(a, np.float64), o)
        for o in _atan2_and_grads(jnp.asarray(y), jnp.asarray(x))
    )
    y64, x64 = y.astype(np.float64), x.astype(np.float64)
    ref = np.arctan2(y64, x64)
    eps = float(np.finfo(dtype).eps)
    np.testing.assert_array_less(np.abs(got - ref), 2 * eps * np.abs(ref) + (ref == 0))
    assert np.all(got[ref == 0] == 0)
    r2 = x64 * x64 + y64 * y64
    fin = np.finfo(dtype)
    ok = (r2 < float(fin.max) / 4) & (r2 > float(fin.tiny) / eps)  # x^2 + y^2 in the dtype's range
    np.testing.assert_allclose(dy[ok], (x64 / r2)[ok], rtol=8 * eps)
    np.testing.assert_allclose(dx[ok], (-y64 / r2)[ok], rtol=8 * eps)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_safe_sqrt_and_safe_norm_values_and_gradients_including_zero(dtype):
    """Values: NumPy's sqrt and norm. Gradients: ``1 / (2 sqrt x)`` and ``x / |x|`` away
    from 0 (closed forms); at 0 (and below ``tiny``) the value is 0 with a zero gradient,
    where ``jnp.sqrt`` / ``jnp.linalg.norm`` give inf or NaN."""
    from rvdjax.core.numerics import safe_norm, safe_sqrt

    tiny = float(jnp.finfo(dtype).tiny)
    x2 = jnp.asarray([0.0, 0.5 * tiny, 1e-20, 0.25, 4.0, 9.0], dtype)
    v, g = jax.vmap(jax.value_and_grad(safe_sqrt))(x2)
    np.testing.assert_allclose(v[2:], np.sqrt(np.asarray(x2[2:], np.float64)), rtol=1e-6)
    np.testing.assert_allclose(g[2:], 0.5 / np.sqrt(np.asarray(x2[2:], np.float64)), rtol=1e-6)
    assert v.dtype == dtype and np.all(np.asarray(v[:2]) == 0) and np.all(np.asarray(g[:2]) == 0)
    assert not np.isfinite(float(jax.grad(jnp.sqrt)(jnp.asarray(0.0, dtype))))  # what it avoids
    x = jnp.asarray([[0.0, 0.0, 0.0], [3.0, -4.0, 0.0], [1e-3, 2e-3, -2e-3]], dtype)
    v, g = jax.vmap(jax.value_and_grad(safe_norm))(x)
    xn = np.asarray(x, np.float64)
    np.testing.assert_allclose(v, np.linalg.norm(xn, axis=1), rtol=1e-6)
    np.testing.assert_allclose(g[1:], xn[1:] / np.linalg.norm(xn[1:], axis=1)[:, None], rtol=1e-6)
    np.testing.assert_array_equal(g[0], 0.0)
    assert np.all(np.isnan(np.asarray(jax.grad(jnp.linalg.norm)(x[0]))))
    # over another axis, batched
    np.testing.assert_allclose(safe_norm(x, axis=0), np.linalg.norm(xn, axis=0), rtol=1e-6)
