"""Tests of rvdjax.core.numerics: ``nonneg_pow`` against NumPy's ``power`` (float64 oracle) in
both dtypes, its values at 0, and its gradients against the analytic ``p a^(p-1)`` and
``a^p log a`` (finite, 0 at ``a = 0``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.core.numerics import nonneg_pow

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
