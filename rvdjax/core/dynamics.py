"""Coupled rigid-body dynamics of target and chaser on SE(3), in a float32-safe relative form.

The target is carried in absolute coordinates (:class:`TargetState`: ECI position and
velocity, attitude ``R_t`` (body -> ECI), body rate ``w_t``), the chaser relative to it
(:class:`RelativeState`): the relative configuration ``h = C_t^-1 C_c = (R_h, p_h)``
(equations.md C2; ``p_h`` is the chaser's position in the target frame) and the relative
twist ``sigma = xi_c - Ad_{h^-1} xi_t`` (C3, chaser body frame, rotation first). Nothing here
subtracts two absolute ECI positions or velocities: at 26 000 km and 7 km/s float32 would lose
metres and mm/s. Eq. 6 / 10 corrected (C1: ``J w_dot = (J w) x w + M``) give the absolute
motion of each body (:func:`target_derivatives`); the relative acceleration of the corrected
Eq. 15 (C4) is evaluated in an algebraically identical, cancellation-free form
(:func:`relative_acceleration`). Wrenches are rotation first, ``phi = [torque (N m); force
(N)]`` in the body frame.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from rvdjax.core import lie, orbit

__all__ = [
    "RigidBody",
    "Gravity",
    "PlantParams",
    "TargetState",
    "RelativeState",
    "PlantState",
    "target_derivatives",
    "relative_acceleration",
    "relative_drift",
    "error_twist",
    "configuration_error",
    "chaser_position_eci_offset",
    "port_error",
    "inverse_3x3",
]


class RigidBody(eqx.Module):
    """Mass ``m`` (kg) and inertia ``J`` (kg m^2, [3, 3], body frame about the centre of mass)."""

    mass: Float[Array, ""]
    inertia: Float[Array, "3 3"]

    def matrix(self) -> Float[Array, "6 6"]:
        """Unified inertia ``I = blockdiag(J, m I3)`` of Eq. 6 (rotation first). ``[6, 6]``."""
        J = self.inertia
        z = jnp.zeros_like(J)
        mI = self.mass * jnp.eye(3, dtype=J.dtype)
        return jnp.concatenate(
            [jnp.concatenate([J, z], axis=-1), jnp.concatenate([z, mI], axis=-1)], axis=-2
        )

    def scaled(
        self, mass_factor: Real[ArrayLike, ""], inertia_factor: Real[ArrayLike, ""]
    ) -> RigidBody:
        """The same body with mass and inertia multiplied by factors (model mismatch)."""
        return RigidBody(self.mass * mass_factor, self.inertia * inertia_factor)


class Gravity(eqx.Module):
    """Earth's gravity: ``mu`` (m^3/s^2), ``j2``, equatorial radius ``r_e`` (m)."""

    mu: Float[Array, ""]
    j2: Float[Array, ""]
    r_e: Float[Array, ""]
    include_j2: bool = eqx.field(static=True, default=True)
    gravity_gradient: bool = eqx.field(static=True, default=True)

    def accel(self, r: Float[Array, "3"]) -> Float[Array, "3"]:
        """Absolute gravitational acceleration at ECI position ``r`` (m). ``[3] -> [3]``."""
        return orbit.gravity(r, self.mu, self.j2, self.r_e, include_j2=self.include_j2)

    def differential(self, r_t: Float[Array, "3"], d: Float[Array, "3"]) -> Float[Array, "3"]:
        """``g(r_t + d) - g(r_t)`` without cancellation (``d`` in ECI, m)."""
        return orbit.differential_gravity(
            r_t, d, self.mu, self.j2, self.r_e, include_j2=self.include_j2
        )

    def torque(self, r_body: Float[Array, "3"], inertia: Float[Array, "3 3"]) -> Float[Array, "3"]:
        """Gravity-gradient torque (Eq. 3) on a body at ``r_body`` (its frame), or zero."""
        if not self.gravity_gradient:
            return jnp.zeros_like(r_body)
        return orbit.gravity_gradient_torque(r_body, inertia, self.mu)


class PlantParams(eqx.Module):
    """Physical parameters of the plant: gravity, target and chaser bodies."""

    gravity: Gravity
    target: RigidBody
    chaser: RigidBody


class TargetState(eqx.Module):
    """Target: ECI ``r`` (m) and ``v`` (m/s), attitude ``R`` (body -> ECI), body rate ``omega``."""

    r: Float[Array, "3"]
    v: Float[Array, "3"]
    R: Float[Array, "3 3"]
    omega: Float[Array, "3"]

    def twist(self) -> Float[Array, "6"]:
        """Body twist ``xi_t = [w_t; R_t^T v]`` of Eq. 4-6 (rad/s, m/s). ``[6]``."""
        return jnp.concatenate([self.omega, self.R.T @ self.v])


class RelativeState(eqx.Module):
    """Chaser relative to target: ``h = (R, p)`` (equations.md C2) and ``sigma`` (C3, [6])."""

    R: Float[Array, "3 3"]
    p: Float[Array, "3"]
    sigma: Float[Array, "6"]

    def pose(self) -> Float[Array, "4 4"]:
        """``h`` as a 4x4 homogeneous matrix."""
        return lie.from_rotation_translation(self.R, self.p)


class PlantState(eqx.Module):
    """Full plant state: the target's absolute state and the chaser's relative state."""

    target: TargetState
    rel: RelativeState


def _cross(a, b):
    return jnp.cross(a, b)


def inverse_3x3(J: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """``J^-1`` of a nonsingular 3x3 matrix by its adjugate. ``[..., 3, 3]``.

    Rows ``a, b, c`` of ``J``: ``J^-1 = [b x c, c x a, a x b] / (a . (b x c))`` (columns).
    Elementwise, so it fuses under ``vmap`` (a batched LU is a library call per step); for
    the inertia tensors it is applied to (symmetric positive definite, validated at the
    boundary) it is as accurate as a solve.
    """
    a, b, c = J[..., 0, :], J[..., 1, :], J[..., 2, :]
    bc, ca, ab = jnp.cross(b, c), jnp.cross(c, a), jnp.cross(a, b)
    det = jnp.sum(a * bc, axis=-1)[..., None, None]
    return jnp.stack([bc, ca, ab], axis=-1) / det


def _solve_sym(J, x):
    return inverse_3x3(J) @ x


def target_derivatives(
    target: TargetState, params: PlantParams, wrench: Float[Array, "6"] | None = None
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
    """Time derivatives of the target (Eq. 1-3, 6; Eq. 2 corrected, equations.md C1).

    ``wrench``: optional non-gravitational wrench ``[M; F]`` on the target (body frame).
    Returns ``(r_dot, v_dot, omega_dot)``; ``R_dot = R S(omega)`` is handled on the group.
    """
    g = params.gravity
    body = params.target
    J = body.inertia
    w = target.omega
    torque = g.torque(target.R.T @ target.r, J)
    v_dot = g.accel(target.r)
    if wrench is not None:
        torque = torque + wrench[:3]
        v_dot = v_dot + target.R @ wrench[3:] / body.mass
    omega_dot = _solve_sym(J, _cross(J @ w, w) + torque)
    return target.v, v_dot, omega_dot


def relative_acceleration(
    target: TargetState,
    target_omega_dot: Float[Array, "3"],
    rel: RelativeState,
    params: PlantParams,
    wrench_c: Float[Array, "6"],
    target_force: Float[Array, "3"] | None = None,
) -> Float[Array, "6"]:
    """``sigma_dot`` of the corrected Eq. 15 (equations.md C4) in cancellation-free form.

    The corrected Eq. 15::

        I_c sigma_dot = ad_{xi_c}^T I_c xi_c + phi_c + phi_g + phi_d
                        + I_c (ad_sigma Ad_{h^-1} xi_t - Ad_{h^-1} xi_t_dot)

    contains terms of order ``|v| |w| ~ 10 m/s^2`` that cancel to the micro-g level. This
    evaluates the algebraically identical cancellation-free form (derived from
    ``sigma_w = w_c - R_h^T w_t``, ``sigma_v = R_h^T u`` with ``u = dp_h/dt`` the relative
    velocity seen in the target frame)::

        sigma_w_dot = w_c_dot + sigma_w x (R_h^T w_t) - R_h^T w_t_dot
        sigma_v_dot = -sigma_w x sigma_v + R_h^T p_h_ddot
        p_h_ddot    = R_t^T dg - 2 w_t x u - w_t_dot x p_h - w_t x (w_t x p_h)
                      + R_h F_c / m_c - F_dt / m_t,

    where ``dg = g(r_c) - g(r_t)`` is the differential gravity (Battin's f(q), no
    cancellation) and ``F_c`` is every non-gravitational force on the chaser (control and
    disturbance) in its body frame. ``tests/core/test_dynamics.py`` checks the identity
    against the Eq. 15 form (C4) in float64.

    Args:
        target, target_omega_dot: the target's state and angular acceleration (rad/s^2).
        rel: relative state.
        params: plant parameters (the chaser body used here is the one that moves).
        wrench_c: every non-gravitational wrench on the chaser, ``[M; F]`` (N m, N), body.
        target_force: non-gravitational force on the target (N, target body frame), if any.

    Returns ``sigma_dot`` ``[6]`` (rad/s^2, m/s^2).
    """
    g = params.gravity
    Jc, mc = params.chaser.inertia, params.chaser.mass
    Rh, p, sigma = rel.R, rel.p, rel.sigma
    sw, sv = sigma[:3], sigma[3:]
    wt, wt_dot = target.omega, target_omega_dot

    # Rotation: w_c = sigma_w + R_h^T w_t; Euler's equation (C1) for the chaser.
    wt_c = Rh.T @ wt
    wc = sw + wt_c
    r_c_body = Rh.T @ (target.R.T @ target.r + p)  # chaser position in its own frame
    torque = g.torque(r_c_body, Jc) + wrench_c[:3]
    wc_dot = _solve_sym(Jc, _cross(Jc @ wc, wc) + torque)
    sw_dot = wc_dot + _cross(sw, wt_c) - Rh.T @ wt_dot

    # Translation, in the rotating target frame.
    u = Rh @ sv  # dp_h/dt
    dg = g.differential(target.r, target.R @ p)
    p_ddot = (
        target.R.T @ dg
        - 2.0 * _cross(wt, u)
        - _cross(wt_dot, p)
        - _cross(wt, _cross(wt, p))
        + Rh @ wrench_c[3:] / mc
    )
    if target_force is not None:
        p_ddot = p_ddot - target_force / params.target.mass
    sv_dot = -_cross(sw, sv) + Rh.T @ p_ddot
    return jnp.concatenate([sw_dot, sv_dot])


def relative_drift(
    target: TargetState, rel: RelativeState, params: PlantParams
) -> Float[Array, "6"]:
    """``a(x)``: ``sigma_dot`` with no control and no disturbance, for model ``params``.

    ``sigma_dot = a(x) + I_c^-1 (phi_c + phi_d)`` (rotation first), which the controller
    (Eq. 18 corrected, equations.md C4-C5) inverts with its nominal model.
    """
    _, _, wt_dot = target_derivatives(target, params)
    zero = jnp.zeros(6, dtype=rel.sigma.dtype)
    return relative_acceleration(target, wt_dot, rel, params, zero)


def configuration_error(
    rel: RelativeState, D: Float[Array, "4 4"]
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """``E = D^-1 h`` (equations.md C2) as ``(R_E, p_E)``, from ``h = (R, p)`` and ``D``."""
    RD, pD = D[:3, :3], D[:3, 3]
    return RD.T @ rel.R, RD.T @ (rel.p - pD)


def error_twist(rel: RelativeState, D: Float[Array, "4 4"]) -> Float[Array, "6"]:
    """``rho = log(D^-1 h)^vee`` (corrected Eq. 13, equations.md C2). ``[6]``: ``[beta; delta]``."""
    RE, pE = configuration_error(rel, D)
    return lie.log(lie.from_rotation_translation(RE, pE))


def chaser_position_eci_offset(target: TargetState, rel: RelativeState) -> Float[Array, "3"]:
    """``r_c - r_t = R_t p_h`` in ECI (m), without forming either absolute position."""
    return target.R @ rel.p


def port_error(
    rel: RelativeState, target_port: Float[Array, "3"], chaser_port: Float[Array, "3"]
) -> Float[Array, "3"]:
    """Chaser's docking port relative to the target's, target frame (m): ``p_h + R_h c - t``.

    This is the quantity to plot as relative position (equations.md C14): it is a Euclidean
    translation, not the exponential coordinate ``delta`` of ``rho``.
    """
    return rel.p + rel.R @ chaser_port - target_port
