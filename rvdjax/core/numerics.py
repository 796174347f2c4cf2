"""Small gradient-safe numerical helpers shared by the core (and, through it, every layer).

Each is pure, jittable and vmappable and keeps the dtype of its input.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["float_dtype", "safe_sqrt", "safe_norm", "nonneg_pow"]


def float_dtype(*xs) -> jnp.dtype:
    """The floating dtype the arguments promote to (Python scalars are weak)."""
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(dtype, 1.0)
    return dtype


def safe_sqrt(x2: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``sqrt(x2)``, and 0 with a zero (not NaN or inf) gradient where ``x2 <= tiny``.

    The double ``where`` keeps ``sqrt``'s infinite derivative at 0 out of the backward pass.
    """
    x2 = jnp.asarray(x2)
    ok = x2 > jnp.finfo(float_dtype(x2)).tiny
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x2, 1.0)), 0.0)


def safe_norm(x: Float[ArrayLike, "... n"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm over ``axis``, gradient-safe at 0 (:func:`safe_sqrt`)."""
    x = jnp.asarray(x)
    return safe_sqrt(jnp.sum(x * x, axis=axis))


def nonneg_pow(a: Float[ArrayLike, "..."], p: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``a ** p`` for ``a >= 0``, as ``exp(p log a)``; at ``a = 0`` what ``a ** p`` gives
    there (0 for ``p > 0``, 1 for ``p = 0``, inf for ``p < 0``).

    Why not ``a ** p``: XLA's CPU backend emits a float ``pow`` as a scalar libm call per
    element, and ``exp``, ``log`` as vectorised polynomials (float32, 2048-element arrays:
    2.9 ns against 0.85 ns per element). The controller takes 36 powers per control period,
    and XLA shares ``log a`` between ``a ** l1`` and ``a ** l2``. The values agree with ``a ** p``
    to a few ulp times ``|p log a|``. Gradient-safe by a double ``where``: the derivative at
    ``a = 0`` is 0 (not ``0 * inf``), in ``a`` and in ``p``.
    """
    a = jnp.asarray(a)
    p = jnp.asarray(p, float_dtype(a, p))
    pos = a > 0
    y = jnp.exp(p * jnp.log(jnp.where(pos, a, 1.0)))
    at_zero = jnp.where(p > 0, 0.0, jnp.where(p == 0, 1.0, jnp.inf)).astype(y.dtype)
    return jnp.where(pos, y, at_zero)
