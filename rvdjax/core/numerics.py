"""Small gradient-safe numerical helpers shared by the core (and, through it, every layer).

Each is pure, jittable and vmappable and keeps the dtype of its input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from rvdjax.soa import register_rule

__all__ = ["float_dtype", "safe_sqrt", "safe_norm", "nonneg_pow", "sincos", "atan2"]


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
    element, and ``exp``, ``log`` as vectorised polynomials (timings in
    ``docs/performance.md``, "Scalar library calls"), and the controller takes 36 powers per
    control period. The values agree with ``a ** p`` to a few ulp times ``1 + |p log a|``.
    Gradient-safe by a double ``where``: the derivative at ``a = 0`` is 0 (not
    ``0 * inf``), in ``a`` and in ``p``.
    """
    a = jnp.asarray(a)
    p = jnp.asarray(p, float_dtype(a, p))
    pos = a > 0
    y = jnp.exp(p * jnp.log(jnp.where(pos, a, 1.0)))
    at_zero = jnp.where(p > 0, 0.0, jnp.where(p == 0, 1.0, jnp.inf)).astype(y.dtype)
    return jnp.where(pos, y, at_zero)


# Cody-Waite reduction by pi/4 in three parts and the minimax polynomials of Cephes' sinf/cosf
# and sin/cos (S. Moshier), per dtype: (pi/4 parts, sin coefficients, cos coefficients).
_SINCOS = {
    np.dtype("float32"): (
        (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8),
        (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
        (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2),
    ),
    np.dtype("float64"): (
        (7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15),
        (
            1.58962301576546568060e-10,
            -2.50507477628578072866e-8,
            2.75573136213857245213e-6,
            -1.98412698295895385996e-4,
            8.33333333332211858878e-3,
            -1.66666666666666307295e-1,
        ),
        (
            -1.13585365213876817300e-11,
            2.08757008419747316778e-9,
            -2.75573141792967388112e-7,
            2.48015872888517045348e-5,
            -1.38888888888730564116e-3,
            4.16666666666665929218e-2,
        ),
    ),
}


def _horner(z, coeffs):
    out = jnp.asarray(coeffs[0], z.dtype)
    for c in coeffs[1:]:
        out = out * z + c
    return out


@jax.custom_jvp
def sincos(x: Float[ArrayLike, "..."]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """``(sin x, cos x)`` elementwise, in arithmetic XLA vectorises.

    XLA's CPU backend evaluates ``sin`` and ``cos`` as scalar libm calls (timings in
    ``docs/performance.md``, "Scalar library calls"), and the closed loop takes
    about 50 of them per control period (the SO(3)/SE(3) coefficient functions, the
    sinusoidal disturbance). This module registers it as the ``rvdjax.soa`` rule of batched
    ``sin`` and ``cos`` entries, so ``batch_last`` evaluates them with it (the library code
    calls ``jnp.sin``/``jnp.cos``, which compile faster where they run once per rollout or
    under ``vmap``). Here: the argument reduced
    by multiples of pi/4 (Cody-Waite, in three parts) and Cephes' minimax polynomials on
    [-pi/4, pi/4], float32 and float64.
    Within one ulp (absolute) of the exact values for |x| up to 1e6 (float32) and 1e12
    (float64) (``tests/core/test_numerics.py``). Derivative: ``(cos x, -sin x) dx``.
    """
    x = jnp.asarray(x)
    if x.dtype not in _SINCOS:
        return jnp.sin(x), jnp.cos(x)
    (d1, d2, d3), sin_c, cos_c = _SINCOS[x.dtype]
    ax = jnp.abs(x)
    y = jnp.floor(ax * (4 / np.pi))
    y = y + (y - 2 * jnp.floor(0.5 * y))  # the even multiple: octant pairs
    k = y - 8 * jnp.floor(0.125 * y)  # 0, 2, 4, 6: the quadrant, doubled
    z = ((ax - y * d1) - y * d2) - y * d3  # in [-pi/4, pi/4]
    zz = z * z
    s = z + z * zz * _horner(zz, sin_c)
    c = 1 - 0.5 * zz + zz * zz * _horner(zz, cos_c)
    swap = (k == 2) | (k == 6)
    one = jnp.ones((), x.dtype)
    sin_ax = jnp.where(swap, c, s) * jnp.where(k >= 4, -one, one)
    cos_x = jnp.where(swap, s, c) * jnp.where((k == 2) | (k == 4), -one, one)
    return jnp.where(x < 0, -sin_ax, sin_ax), cos_x


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def _sin_entry(x, **params):
    """A batched ``sin`` of ``rvdjax.soa`` (an explicit ``accuracy`` keeps the primitive)."""
    return sincos(x)[0] if params.get("accuracy") is None else lax.sin_p.bind(x, **params)


def _cos_entry(x, **params):
    """A batched ``cos`` of ``rvdjax.soa`` (an explicit ``accuracy`` keeps the primitive)."""
    return sincos(x)[1] if params.get("accuracy") is None else lax.cos_p.bind(x, **params)


register_rule(lax.sin_p, _sin_entry)
register_rule(lax.cos_p, _cos_entry)


# atan on [0, 1]: beyond the split t -> (t - 1) / (t + 1) and pi/4 added; Cephes' atanf
# polynomial (float32) and atan rational function P/Q (float64), per dtype: (split, P, Q).
_ATAN = {
    np.dtype("float32"): (
        0.4142135623730950,
        (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1),
        None,
    ),
    np.dtype("float64"): (
        0.66,
        (
            -8.750608600031904122785e-1,
            -1.615753718733365076637e1,
            -7.500855792314704667340e1,
            -1.228866684490136173410e2,
            -6.485021904942025371773e1,
        ),
        (
            1.0,
            2.485846490142306297962e1,
            1.650270098316988542046e2,
            4.328810604912902668951e2,
            4.853903996359136964868e2,
            1.945506571482613964425e2,
        ),
    ),
}


@jax.custom_jvp
def atan2(y: Float[ArrayLike, "..."], x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``arctan2(y, x)`` elementwise, in arithmetic XLA vectorises (its own ``atan2`` is a
    scalar libm call on CPU; timings in ``docs/performance.md``, "Scalar library calls").

    ``min(|x|, |y|) / max(|x|, |y|)`` in [0, 1], Cephes' atan on it, and the octant restored.
    Within 2 ulp (relative) of NumPy's float64 ``arctan2`` in float32 and float64
    (``tests/core/test_numerics.py``); ``atan2(0, 0) = 0``, signed zeros and infinities are
    not distinguished. Derivative ``(x dy - y dx) / (x^2 + y^2)`` (undefined at the origin,
    as ``jnp.arctan2``'s).
    """
    y, x = jnp.asarray(y), jnp.asarray(x)
    dtype = jnp.result_type(y, x)
    if dtype not in _ATAN:
        return jnp.arctan2(y, x)
    split, p, q = _ATAN[dtype]
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    num, den = jnp.where(swap, ax, ay), jnp.where(swap, ay, ax)
    t = num / jnp.where(den > 0, den, 1)
    big = t > split
    u = jnp.where(big, (t - 1) / (t + 1), t)
    z = u * u
    r = u + u * (z * _horner(z, p) if q is None else z * _horner(z, p) / _horner(z, q))
    r = jnp.where(big, np.pi / 4 + r, r)
    r = jnp.where(swap, np.pi / 2 - r, r)
    r = jnp.where(x < 0, np.pi - r, r)
    return jnp.where(y < 0, -r, r)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    return atan2(y, x), (x * dy - y * dx) / (x * x + y * y)
