"""Small dense linear algebra written as elementwise products and sums.

Under ``vmap`` a ``3x3 @ 3`` product becomes a batched ``dot_general``, which XLA's CPU
backend runs as a separate library call per product (it does not fuse dots with the
elementwise work around them). Written as broadcast-multiply-sum they fuse into the
surrounding loops; for 3x3, 4x4 and 6x6 operands that is both fewer kernels and fewer
flops wasted on padding. Same rounding as a dot (sums of products in the input dtype).
All functions work over leading batch axes.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["inverse_3x3"]


def inverse_3x3(J):
    """``J^-1`` of a nonsingular 3x3 matrix by its adjugate. ``[..., 3, 3]``.

    Rows ``a, b, c`` of ``J``: ``J^-1 = [b x c, c x a, a x b] / (a . (b x c))`` (columns).
    Elementwise, unlike a batched LU; for the inertia tensors it is applied to (symmetric
    positive definite, validated at the boundary) it is as accurate as a solve.
    """
    a, b, c = J[..., 0, :], J[..., 1, :], J[..., 2, :]
    bc, ca, ab = jnp.cross(b, c), jnp.cross(c, a), jnp.cross(a, b)
    det = jnp.sum(a * bc, axis=-1)[..., None, None]
    return jnp.stack([bc, ca, ab], axis=-1) / det
