"""The Lie groups SO(3) and SE(3): hat/vee, exp/log, adjoints and Jacobians.

Conventions (the paper's; ``docs/equations.md``, "Conventions"):

* Twists are rotation first, ``xi = [omega; v]`` (shape ``[..., 6]``), body frame. Many
  references (Barfoot, Sola, manif, jaxlie) order them translation first; the blocks below
  are the rotation-first rearrangement of theirs.
* SE(3) elements are 4x4 homogeneous matrices ``[[R, p], [0, 1]]`` (shape ``[..., 4, 4]``).
* ``Ad_T = [[R, 0], [S(p) R, R]]`` and ``ad_xi = [[S(w), 0], [S(v), S(w)]]``; the coadjoint
  of the paper's Eq. 6/10 is ``coad(xi) = ad_xi^T``.
* The right Jacobian ``J_r`` is defined by ``exp(xi + d) = exp(xi) exp(J_r(xi) d + O(d^2))``,
  so for ``E = exp(rho)`` with body velocity ``E^-1 dE/dt = hat(sigma)``,
  ``d rho/dt = J_r^-1(rho) sigma``: ``right_jacobian_inv`` is the paper's ``G(rho)``
  (equations.md C6).

Every function is pure, jittable, works over leading batch axes and under ``vmap``, and
preserves the dtype of its input (float32 or float64). Near ``theta = 0`` the closed-form
coefficients are replaced by their Taylor series (equations.md, "Series near theta = 0") with the
switch-over chosen per coefficient and per dtype, and the branches are combined with the
double-``where`` trick so that values, ``jax.grad`` and ``jax.jacfwd`` stay finite at
``theta = 0``. ``so3_log`` switches to an axis extraction from the symmetric part near
``theta = pi``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from rvdjax.core import numerics

__all__ = [
    "so3_hat",
    "so3_vee",
    "so3_exp",
    "so3_expm1",
    "so3_log",
    "so3_left_jacobian",
    "so3_left_jacobian_inv",
    "so3_right_jacobian",
    "so3_right_jacobian_inv",
    "hat",
    "vee",
    "exp",
    "log",
    "inverse",
    "compose",
    "from_rotation_translation",
    "rotation",
    "translation",
    "Ad",
    "Ad_inv",
    "ad",
    "coad",
    "left_jacobian",
    "left_jacobian_inv",
    "right_jacobian",
    "right_jacobian_inv",
    "ad_apply",
    "right_jacobian_inv_apply",
    "right_jacobian_inv_series",
    "so3_right_jacobian_inv_series",
]


# --------------------------------------------------------------------------------------
# Shape checks (static, so they run at trace time, also under jit).


def _check_last(x, n: int, name: str, what: str):
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected {what} of shape [..., {n}], got shape {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _check_square(x, n: int, name: str, what: str):
    x = jnp.asarray(x)
    if x.ndim < 2 or x.shape[-2:] != (n, n):
        raise ValueError(f"{name}: expected {what} of shape [..., {n}, {n}], got shape {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


# --------------------------------------------------------------------------------------
# Gradient-safe scalar coefficients of theta.
#
# Each coefficient f(theta) is evaluated as its Taylor series in theta^2 below a switch-over
# theta_s and in closed form above it. theta_s balances the closed form's cancellation error
# (~ eps / theta^p) against the truncation error of the series (~ a_next theta^(2K)), per
# dtype, and is capped at 1. The closed form is evaluated at a safe dummy theta inside the
# series region (double-where), so no inf/NaN leaks into the backward pass.


def _series(t2, coeffs: Sequence[float]):
    out = jnp.zeros_like(t2) + coeffs[-1]
    for c in reversed(coeffs[:-1]):
        out = out * t2 + c
    return out


def _switch_over(a_next: float, order: int, p: int, dtype) -> float:
    eps = float(jnp.finfo(dtype).eps)
    return min(1.0, (eps / a_next) ** (1.0 / (order + p)))


def _coefficient(t2, closed: Callable, coeffs: Sequence[float], a_next: float, p: int):
    """f(theta) from theta^2: series below the switch-over, closed form above it."""
    order = 2 * len(coeffs)
    ts = _switch_over(a_next, order, p, t2.dtype)
    small = t2 < ts * ts
    t_safe = jnp.sqrt(jnp.where(small, jnp.ones_like(t2), t2))
    return jnp.where(small, _series(t2, coeffs), closed(t_safe))


_F = math.factorial

# sin t / t
_A_SERIES = [(-1) ** k / _F(2 * k + 1) for k in range(5)]
# (1 - cos t) / t^2
_B_SERIES = [(-1) ** k / _F(2 * k + 2) for k in range(5)]
# (t - sin t) / t^3
_C_SERIES = [(-1) ** k / _F(2 * k + 3) for k in range(5)]
# (t^2 + 2 cos t - 2) / (2 t^4)
_C2_SERIES = [(-1) ** k / _F(2 * k) for k in range(2, 7)]
# (2 t - 3 sin t + t cos t) / (2 t^5)
_C3_SERIES = [(-1) ** k * (k - 1) / _F(2 * k + 1) for k in range(2, 7)]
# (1 - (t/2) cot(t/2)) / t^2 = 1/t^2 - (1 + cos t) / (2 t sin t): sum |B_2n| t^(2n-2) / (2n)!
_BERNOULLI = [1 / 6, 1 / 30, 1 / 42, 1 / 30, 5 / 66, 691 / 2730]
_D_SERIES = [_BERNOULLI[n - 1] / _F(2 * n) for n in range(1, 6)]


def _coef_a(t2):
    return _coefficient(t2, lambda t: jnp.sin(t) / t, _A_SERIES, 1 / _F(11), 0)


def _coef_b(t2):
    return _coefficient(t2, lambda t: (1 - jnp.cos(t)) / t**2, _B_SERIES, 1 / _F(12), 2)


def _coef_c(t2):
    return _coefficient(t2, lambda t: (t - jnp.sin(t)) / t**3, _C_SERIES, 1 / _F(13), 3)


def _coef_c2(t2):
    return _coefficient(
        t2, lambda t: (t**2 + 2 * jnp.cos(t) - 2) / (2 * t**4), _C2_SERIES, 1 / _F(14), 4
    )


def _coef_c3(t2):
    return _coefficient(
        t2,
        lambda t: (2 * t - 3 * jnp.sin(t) + t * jnp.cos(t)) / (2 * t**5),
        _C3_SERIES,
        6 / _F(15),
        5,
    )


def _coef_d(t2):
    # (1 - (t/2) cot(t/2)) / t^2; finite up to (not at) t = 2 pi, 1/pi^2 at t = pi.
    def closed(t):
        h = 0.5 * t
        return (1 - h * jnp.cos(h) / jnp.sin(h)) / t**2

    return _coefficient(t2, closed, _D_SERIES, _BERNOULLI[5] / _F(12), 2)


# --------------------------------------------------------------------------------------
# SO(3)


def so3_hat(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Skew-symmetric matrix ``S(w)`` with ``S(w) u = w x u``. ``[..., 3] -> [..., 3, 3]``."""
    w = _check_last(w, 3, "so3_hat", "a rotation vector")
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([o, -z, y], axis=-1),
            jnp.stack([z, o, -x], axis=-1),
            jnp.stack([-y, x, o], axis=-1),
        ],
        axis=-2,
    )


def so3_vee(W: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Inverse of ``so3_hat`` (of the skew part of ``W``). ``[..., 3, 3] -> [..., 3]``."""
    W = _check_square(W, 3, "so3_vee", "a 3x3 matrix")
    return 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def _sq(v):
    return jnp.sum(v * v, axis=-1)


def so3_exp(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues' formula, ``R = I + A S + B S^2``. ``[..., 3] -> [..., 3, 3]``."""
    phi = _check_last(phi, 3, "so3_exp", "a rotation vector")
    t2 = _sq(phi)[..., None, None]
    S = so3_hat(phi)
    eye = jnp.eye(3, dtype=phi.dtype)
    return eye + _coef_a(t2) * S + _coef_b(t2) * (S @ S)


def so3_expm1(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``exp(S(phi)) - I = A S + B S^2``, without rounding the identity into a small increment
    (``R exp(phi)`` is formed as ``R + R so3_expm1(phi)`` for small ``phi`` in float32)."""
    phi = _check_last(phi, 3, "so3_expm1", "a rotation vector")
    t2 = _sq(phi)[..., None, None]
    S = so3_hat(phi)
    return _coef_a(t2) * S + _coef_b(t2) * (S @ S)


def so3_log(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation vector of ``R`` with ``|phi| in [0, pi]``. ``[..., 3, 3] -> [..., 3]``.

    Three regimes: a series in ``sin^2 theta`` near 0, ``theta / (2 sin theta) vee(R - R^T)``
    in between, and for ``cos theta < -0.5`` the axis from the symmetric part
    ``(R + R^T)/2 - cos(theta) I = (1 - cos theta) n n^T`` with the sign of ``vee(R - R^T)``,
    which stays accurate up to and at ``theta = pi``.
    """
    R = _check_square(R, 3, "so3_log", "a rotation matrix")
    dtype = R.dtype
    u = so3_vee(R)  # sin(theta) n
    s2 = _sq(u)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1)
    c = jnp.clip(c, -1.0, 1.0)

    # theta / sin(theta) as a function of s^2 = sin^2 theta (theta < pi/2 branch):
    # arcsin(s)/s = 1 + s^2/6 + 3 s^4/40 + 5 s^6/112 + 35 s^8/1152.
    asin_series = [1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152]
    eps = float(jnp.finfo(dtype).eps)
    s_switch2 = min(0.25, (eps / (63 / 2816)) ** (2 / 10))  # next term 63/2816 s^10
    small = s2 < s_switch2
    s_safe = jnp.sqrt(jnp.where(small, jnp.ones_like(s2), s2))
    c_safe = jnp.where(small, jnp.ones_like(c), c)
    ratio = jnp.where(small, _series(s2, asin_series), numerics.atan2(s_safe, c_safe) / s_safe)
    phi_regular = ratio[..., None] * u

    # Near pi: axis from the symmetric part (largest column of B = (1 - c) n n^T).
    near_pi = c < -0.5
    c_pi = jnp.where(near_pi, c, -jnp.ones_like(c))
    B = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - c_pi[..., None, None] * jnp.eye(3, dtype=dtype)
    diag = jnp.diagonal(B, axis1=-2, axis2=-1)
    # B[:, argmax(diag)], selected elementwise (a gather under vmap costs far more).
    d0, d1, d2 = diag[..., 0:1], diag[..., 1:2], diag[..., 2:3]
    col = jnp.where(
        (d0 >= d1) & (d0 >= d2), B[..., :, 0], jnp.where(d1 >= d2, B[..., :, 1], B[..., :, 2])
    )
    col_norm = jnp.sqrt(jnp.maximum(_sq(col), jnp.finfo(dtype).tiny))
    n = col / col_norm[..., None]
    one = jnp.ones((), dtype)
    sign = jnp.where(jnp.sum(n * u, axis=-1) < 0, -one, one)
    s_pi = jnp.sqrt(jnp.where(near_pi, s2, jnp.ones_like(s2)))
    theta_pi = numerics.atan2(s_pi, c_pi)
    phi_pi = (sign * theta_pi)[..., None] * n

    return jnp.where(near_pi[..., None], phi_pi, phi_regular)


def so3_left_jacobian(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_l = I + B S + C S^2`` (equations.md, "SE(3) Jacobians"). ``[..., 3] -> [..., 3, 3]``."""
    phi = _check_last(phi, 3, "so3_left_jacobian", "a rotation vector")
    t2 = _sq(phi)[..., None, None]
    S = so3_hat(phi)
    return jnp.eye(3, dtype=phi.dtype) + _coef_b(t2) * S + _coef_c(t2) * (S @ S)


def so3_left_jacobian_inv(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_l^-1 = I - S/2 + c S^2``, ``c = 1/t^2 - (1+cos t)/(2 t sin t)``. Singular at 2 pi."""
    phi = _check_last(phi, 3, "so3_left_jacobian_inv", "a rotation vector")
    t2 = _sq(phi)[..., None, None]
    S = so3_hat(phi)
    return jnp.eye(3, dtype=phi.dtype) - 0.5 * S + _coef_d(t2) * (S @ S)


def so3_right_jacobian(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_r(phi) = J_l(-phi)``. ``[..., 3] -> [..., 3, 3]``."""
    return so3_left_jacobian(-_check_last(phi, 3, "so3_right_jacobian", "a rotation vector"))


def so3_right_jacobian_inv(phi: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_r^-1(phi) = J_l^-1(-phi)``; ``d phi/dt = J_r^-1(phi) omega`` for body rate omega."""
    return so3_left_jacobian_inv(
        -_check_last(phi, 3, "so3_right_jacobian_inv", "a rotation vector")
    )


# --------------------------------------------------------------------------------------
# SE(3)


def from_rotation_translation(
    R: Float[ArrayLike, "... 3 3"], p: Float[ArrayLike, "... 3"]
) -> Float[Array, "... 4 4"]:
    """Assemble ``[[R, p], [0, 1]]`` from ``R [..., 3, 3]`` and ``p [..., 3]``."""
    R = _check_square(R, 3, "from_rotation_translation", "a rotation matrix")
    p = _check_last(p, 3, "from_rotation_translation", "a translation")
    R, p = jnp.broadcast_arrays(R, p[..., None])
    p = p[..., 0]
    top = jnp.concatenate([R, p[..., None]], axis=-1)
    bottom = jnp.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype).at[..., 0, 3].set(1)
    return jnp.concatenate([top, bottom], axis=-2)


def rotation(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 3 3"]:
    """Rotation block of ``T``. ``[..., 4, 4] -> [..., 3, 3]``."""
    return _check_square(T, 4, "rotation", "an SE(3) matrix")[..., :3, :3]


def translation(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 3"]:
    """Translation of ``T``. ``[..., 4, 4] -> [..., 3]``."""
    return _check_square(T, 4, "translation", "an SE(3) matrix")[..., :3, 3]


def hat(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 4 4"]:
    """``hat([w; v]) = [[S(w), v], [0, 0]]`` in se(3). ``[..., 6] -> [..., 4, 4]``."""
    xi = _check_last(xi, 6, "hat", "a twist [omega; v]")
    top = jnp.concatenate([so3_hat(xi[..., :3]), xi[..., 3:, None]], axis=-1)
    bottom = jnp.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype)
    return jnp.concatenate([top, bottom], axis=-2)


def vee(X: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 6"]:
    """Inverse of ``hat``. ``[..., 4, 4] -> [..., 6]``."""
    X = _check_square(X, 4, "vee", "an se(3) matrix")
    return jnp.concatenate([so3_vee(X[..., :3, :3]), X[..., :3, 3]], axis=-1)


def exp(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 4 4"]:
    """``exp(hat(xi)) = [[exp(S(w)), J_l(w) v], [0, 1]]``. ``[..., 6] -> [..., 4, 4]``."""
    xi = _check_last(xi, 6, "exp", "a twist [omega; v]")
    w, v = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    p = jnp.einsum("...ij,...j->...i", so3_left_jacobian(w), v)
    return from_rotation_translation(R, p)


def log(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 6"]:
    """Inverse of ``exp``: ``[phi; J_l^-1(phi) p]``, ``|phi| <= pi``. ``[..., 4, 4] -> [.., 6]``."""
    T = _check_square(T, 4, "log", "an SE(3) matrix")
    phi = so3_log(T[..., :3, :3])
    rho = jnp.einsum("...ij,...j->...i", so3_left_jacobian_inv(phi), T[..., :3, 3])
    return jnp.concatenate([phi, rho], axis=-1)


def inverse(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 4 4"]:
    """``T^-1 = [[R^T, -R^T p], [0, 1]]``. ``[..., 4, 4] -> [..., 4, 4]``."""
    T = _check_square(T, 4, "inverse", "an SE(3) matrix")
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return from_rotation_translation(Rt, -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def compose(
    T1: Float[ArrayLike, "... 4 4"], T2: Float[ArrayLike, "... 4 4"]
) -> Float[Array, "... 4 4"]:
    """Group product ``T1 T2``. ``[..., 4, 4] x [..., 4, 4] -> [..., 4, 4]``."""
    T1 = _check_square(T1, 4, "compose", "an SE(3) matrix")
    T2 = _check_square(T2, 4, "compose", "an SE(3) matrix")
    return T1 @ T2


def _blocks(A, B, C, D):
    return jnp.concatenate(
        [jnp.concatenate([A, B], axis=-1), jnp.concatenate([C, D], axis=-1)], axis=-2
    )


def Ad(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 6 6"]:
    """Adjoint ``Ad_T = [[R, 0], [S(p) R, R]]``, ``hat(Ad_T xi) = T hat(xi) T^-1``.

    ``[..., 4, 4] -> [..., 6, 6]``.
    """
    T = _check_square(T, 4, "Ad", "an SE(3) matrix")
    R, p = T[..., :3, :3], T[..., :3, 3]
    return _blocks(R, jnp.zeros_like(R), so3_hat(p) @ R, R)


def Ad_inv(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 6 6"]:
    """``Ad_{T^-1} = [[R^T, 0], [-R^T S(p), R^T]]`` without forming ``T^-1``. ``-> [..., 6, 6]``."""
    T = _check_square(T, 4, "Ad_inv", "an SE(3) matrix")
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return _blocks(Rt, jnp.zeros_like(Rt), -Rt @ so3_hat(T[..., :3, 3]), Rt)


def ad(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """``ad_xi = [[S(w), 0], [S(v), S(w)]]``, ``ad_xi eta = vee([hat xi, hat eta])``.

    ``[..., 6] -> [..., 6, 6]``.
    """
    xi = _check_last(xi, 6, "ad", "a twist [omega; v]")
    Sw, Sv = so3_hat(xi[..., :3]), so3_hat(xi[..., 3:])
    return _blocks(Sw, jnp.zeros_like(Sw), Sv, Sw)


def coad(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """Coadjoint of Eq. 6/10, ``ad_xi^T`` (not ``-ad^T``; equations.md, "Conventions").

    ``coad(xi) I xi = [(J w) x w; m v x w]`` for ``I = blockdiag(J, m I3)``. ``-> [..., 6, 6]``.
    """
    return jnp.swapaxes(ad(_check_last(xi, 6, "coad", "a twist [omega; v]")), -1, -2)


def _se3_q(xi):
    """Coupling block Q of the SE(3) left Jacobian (Barfoot & Furgale 2014, Eq. 102)."""
    phi, rho = xi[..., :3], xi[..., 3:]
    t2 = _sq(phi)[..., None, None]
    F, P = so3_hat(phi), so3_hat(rho)
    FP, PF = F @ P, P @ F
    FPF = FP @ F
    return (
        0.5 * P
        + _coef_c(t2) * (FP + PF + FPF)
        + _coef_c2(t2) * (F @ FP + PF @ F - 3 * FPF)
        + _coef_c3(t2) * (FPF @ F + F @ FPF)
    )


def left_jacobian(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """SE(3) left Jacobian ``[[J_l, 0], [Q, J_l]]``, rotation first. ``[..., 6] -> [..., 6, 6]``."""
    xi = _check_last(xi, 6, "left_jacobian", "a twist [omega; v]")
    J = so3_left_jacobian(xi[..., :3])
    return _blocks(J, jnp.zeros_like(J), _se3_q(xi), J)


def left_jacobian_inv(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """``[[J_l^-1, 0], [-J_l^-1 Q J_l^-1, J_l^-1]]``. ``[..., 6] -> [..., 6, 6]``."""
    xi = _check_last(xi, 6, "left_jacobian_inv", "a twist [omega; v]")
    Ji = so3_left_jacobian_inv(xi[..., :3])
    return _blocks(Ji, jnp.zeros_like(Ji), -Ji @ _se3_q(xi) @ Ji, Ji)


def right_jacobian(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """``J_r(xi) = J_l(-xi)``; ``J_l(xi) = Ad_{exp xi} J_r(xi)``. ``[..., 6] -> [..., 6, 6]``."""
    return left_jacobian(-_check_last(xi, 6, "right_jacobian", "a twist [omega; v]"))


def right_jacobian_inv(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 6 6"]:
    """``G(rho) = J_r^-1(rho)`` of ``d rho/dt = G(rho) sigma`` (equations.md C6)."""
    return left_jacobian_inv(-_check_last(xi, 6, "right_jacobian_inv", "a twist [omega; v]"))


# --------------------------------------------------------------------------------------
# Matrix-free products (cross products only): what the integrator and controller need.


def ad_apply(
    xi: Float[ArrayLike, "... 6"], eta: Float[ArrayLike, "... 6"]
) -> Float[Array, "... 6"]:
    """``ad_xi eta = [w x a; v x a + w x b]``, ``xi = [w; v]``, ``eta = [a; b]``. ``[..., 6]``."""
    w, v, a, b = xi[..., :3], xi[..., 3:], eta[..., :3], eta[..., 3:]
    return jnp.concatenate([jnp.cross(w, a), jnp.cross(v, a) + jnp.cross(w, b)], axis=-1)


def right_jacobian_inv_apply(
    xi: Float[ArrayLike, "... 6"], eta: Float[ArrayLike, "... 6"]
) -> Float[Array, "... 6"]:
    """``J_r^-1(xi) eta`` without forming the 6x6 matrix (exact, any ``|w| < 2 pi``). ``[..., 6]``.

    With ``phi = -w``, ``rho = -v`` (``J_r^-1(xi) = J_l^-1(-xi)``), ``J_l^-1 = I - S/2 + d S^2``
    and the coupling block ``Q`` of ``left_jacobian``, applied by cross products:
    ``[Ji a; Ji b - Ji Q Ji a]``.
    """
    xi = _check_last(xi, 6, "right_jacobian_inv_apply", "a twist [omega; v]")
    phi, rho = -xi[..., :3], -xi[..., 3:]
    a, b = eta[..., :3], eta[..., 3:]
    t2 = _sq(phi)[..., None]
    d = _coef_d(t2)
    X = jnp.cross

    def ji(y):
        py = X(phi, y)
        return y - 0.5 * py + d * X(phi, py)

    def q(y):  # the coupling block of left_jacobian (_se3_q) applied to y
        Py, Fy = X(rho, y), X(phi, y)
        FFy = X(phi, Fy)
        FPFy = X(phi, X(rho, Fy))
        return (
            0.5 * Py
            + _coef_c(t2) * (X(phi, Py) + X(rho, Fy) + FPFy)
            + _coef_c2(t2) * (X(phi, X(phi, Py)) + X(rho, FFy) - 3 * FPFy)
            + _coef_c3(t2) * (X(phi, X(rho, X(phi, Fy))) + X(phi, FPFy))
        )

    ja = ji(a)
    return jnp.concatenate([ja, ji(b) - ji(q(ja))], axis=-1)


#: ``B_k / k!`` (Bernoulli numbers, ``B_1 = -1/2``) for k = 0, 1, 2, 4, 6, 8: the series
#: ``J_l^-1(x) = sum_k B_k / k! ad_x^k`` (odd k > 1 vanish).
_DEXPINV = {0: 1.0, 1: -0.5, 2: 1 / 12, 4: -1 / 720, 6: 1 / 30240, 8: -1 / 1209600}


def _dexpinv_series(ad_x, y, order: int):
    """``sum_{k < order} B_k/k! (-ad_x)^k y``: ``J_r^-1(x) y`` to ``O(|x|^order)``."""
    if order - 1 > max(_DEXPINV):
        raise ValueError(f"order = {order} is invalid: need 1 <= order <= {max(_DEXPINV) + 1}")
    out, term = y, y
    for k in range(1, order):
        term = -ad_x(term)
        if k in _DEXPINV:
            out = out + _DEXPINV[k] * term
    return out


def right_jacobian_inv_series(
    xi: Float[ArrayLike, "... 6"], eta: Float[ArrayLike, "... 6"], order: int
) -> Float[Array, "... 6"]:
    """``J_r^-1(xi) eta`` truncated after ``ad_xi^(order-1)``: error ``O(|xi|^order |eta|)``.

    This is what a Runge-Kutta-Munthe-Kaas step of order ``order`` needs for its local
    coordinates ``xi = O(h)`` (Munthe-Kaas 1999): the truncation error is of the method's own
    order, and for ``eta`` parallel to ``xi`` (constant twist) it is exact. Cross products
    only (no transcendental functions). ``[..., 6]``.
    """
    return _dexpinv_series(lambda u: ad_apply(xi, u), eta, order)


def so3_right_jacobian_inv_series(
    phi: Float[ArrayLike, "... 3"], w: Float[ArrayLike, "... 3"], order: int
) -> Float[Array, "... 3"]:
    """SO(3) ``right_jacobian_inv_series``: ``J_r^-1(phi) w``, error ``O(|phi|^order)``."""
    return _dexpinv_series(lambda u: jnp.cross(phi, u), w, order)
