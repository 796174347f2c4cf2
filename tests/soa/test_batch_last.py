"""``rvdjax.soa.batch_last`` against ``jax.vmap`` on one composite function (the families one by
one: ``test_soa.py``).

One function exercises every kind of rule (split elementwise and structural primitives,
small and large ``dot_general``, reductions, ``scan`` whose carry becomes batched, ``cond``
on an unbatched index, ``jax.checkpoint``, ``custom_jvp``, and the ``jax.vmap`` fallback
through a gather and random bits); its values and gradients must equal ``jax.vmap``'s in
float64 and float32 with dtype-aware tolerances.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.core import lie
from rvdjax.soa import SPLIT_SIZE, batch_last

B = 5


def _tol(dtype):
    return 1e-12 if dtype == jnp.float64 else 2e-5


def _many(xi, W, key):
    """``xi [6]`` (batched), ``W [12, 12]`` (shared), ``key`` (batched)."""
    T = lie.exp(xi)
    back = lie.log(T)
    R = lie.so3_exp(xi[:3])
    Rp = R @ xi[3:]  # small dot, split
    v = jnp.concatenate([back, Rp, jnp.where(xi[:3] > 0, xi[:3], -2 * xi[:3])])  # [12]
    big = W @ v  # 144 products: split multiply-adds (at most SMALL_DOT)
    big = jax.nn.relu(big)  # custom_jvp
    wide = jnp.outer(v, v)  # [12, 12] = 144 > SPLIT_SIZE: a packed value
    norm = jnp.sqrt(jnp.sum(wide * wide))

    def body(c, w):
        c = c + jnp.sin(w) * xi[0]  # the carry starts unbatched, becomes batched
        return c, c * 2

    c, ys = jax.lax.scan(body, jnp.zeros(()), jnp.linspace(0.0, 1.0, 4, dtype=xi.dtype))
    sel = jax.lax.cond(W[0, 0] > 0, lambda a: a * 3, lambda a: a - 1, xi[3:])
    chk = jax.checkpoint(lambda a: jnp.cos(a) * a)(xi)
    idx = jnp.argmax(jnp.abs(xi))  # batched index: a gather through the fallback
    noise = jax.random.normal(key, (2,), xi.dtype)
    return {
        "T": T,
        "big": big,
        "norm": norm,
        "c": c,
        "ys": ys,
        "sel": sel,
        "chk": chk,
        "gather": xi[idx],
        "noise": noise,
        "max": jnp.max(v),
        "Ad": lie.Ad(T),
    }


_V = jax.jit(jax.vmap(_many, in_axes=(0, None, 0)))
_L = jax.jit(batch_last(_many, in_axes=(0, None, 0)))


def _scalar(f):
    def total(xi, W, keys):
        out = f(xi, W, keys)
        return sum(jnp.sum(jnp.sin(x)) for x in jax.tree.leaves(out))

    return total


_GV = jax.jit(jax.grad(_scalar(jax.vmap(_many, in_axes=(0, None, 0))), argnums=(0, 1)))
_GL = jax.jit(jax.grad(_scalar(batch_last(_many, in_axes=(0, None, 0))), argnums=(0, 1)))


def _inputs(dtype):
    k1, k2, k3 = jax.random.split(jax.random.key(3), 3)
    xi = 0.8 * jax.random.normal(k1, (B, 6), dtype)
    xi = xi.at[0, :3].set(0.0)  # theta = 0 in one lane
    W = jax.random.normal(k2, (12, 12), dtype)
    return xi, W, jax.random.split(k3, B)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_values_and_gradients_equal_vmap(dtype):
    xi, W, keys = _inputs(dtype)
    want, got = _V(xi, W, keys), _L(xi, W, keys)
    assert jax.tree.structure(want) == jax.tree.structure(got)
    for name in want:
        a, b = np.asarray(want[name]), np.asarray(got[name])
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(b, a, rtol=_tol(dtype), atol=_tol(dtype), err_msg=name)
    gv, gl = _GV(xi, W, keys), _GL(xi, W, keys)
    for a, b in zip(gv, gl, strict=True):
        assert np.all(np.isfinite(np.asarray(b)))
        scale = float(np.max(np.abs(np.asarray(a))))
        np.testing.assert_allclose(b, a, rtol=_tol(dtype), atol=_tol(dtype) * scale)


def _scan_then_reuse(x):
    """The first value used twice sits inside a scan body, the next one after it."""

    def body(c, _):
        y = c * 1.5
        return y + y * y * 0.1, None

    c, _ = jax.lax.scan(body, x, None, length=3)
    z = c * 2.0
    return z * z + z


def test_no_value_of_a_loop_body_leaks_out_of_it():
    """Materialised entries and their runtime 1.0 belong to one trace: reusing those of a
    scan body after the loop was an escaped tracer (UnexpectedTracerError, or a program
    compiled for more inputs than it is called with under shard_map)."""
    x = jnp.arange(12.0).reshape(4, 3) / 10
    got = jax.jit(batch_last(_scan_then_reuse))(x)
    np.testing.assert_allclose(got, jax.vmap(_scan_then_reuse)(x), rtol=1e-14)


def test_the_test_function_exercises_packed_values():
    assert 12 * 12 > SPLIT_SIZE  # `wide` above is packed, `v` split


def test_in_axes_errors_name_the_argument():
    xi, W, keys = _inputs(jnp.float64)
    with pytest.raises(ValueError, match="in_axes entries must be 0 or None"):
        batch_last(_many, in_axes=(1, None, 0))(xi, W, keys)
    with pytest.raises(ValueError, match="in_axes has 2 entries for 3 arguments"):
        batch_last(_many, in_axes=(0, None))(xi, W, keys)
    with pytest.raises(ValueError, match="one batch size"):
        batch_last(_many, in_axes=(0, None, 0))(xi, W, keys[:2])
