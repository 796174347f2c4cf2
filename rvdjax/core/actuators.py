"""Actuators: what turns the controller's commanded wrench into the wrench on the chaser.

Between the controller's command ``(F_cmd, M_cmd)`` (N, N m, chaser body frame) and the plant
sits :class:`Actuators` (equations.md C16): thrusters with a per-axis force limit, optional
on/off pulse-width modulation at the control rate (:func:`pulse_width`), misalignment, scale
and propellant flow (:func:`thrust`); torque from thrusters (``wheels = False``, the paper: an
external body torque with a per-axis limit) or from reaction wheels with a momentum capacity
(:func:`wheel_torque`). Every function is pure, jittable, vmappable and keeps its input's
dtype. The hard models are what a simulation uses; ``smooth = True`` replaces the force and
torque ``clip`` by :func:`soft_clip` so that tuning gradients see the saturation; it excludes
pulse-width modulation (whose quantisation has no useful gradient).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

__all__ = ["Actuators", "soft_clip", "saturate", "pulse_width", "thrust", "wheel_torque", "G0"]

#: Standard gravity (m/s^2): exhaust velocity ``v_e = Isp G0``.
G0 = 9.80665
#: Where :func:`soft_clip` stops evaluating its polynomial (``|u| / limit``).
_R_CAP = 1e4


def soft_clip(u: Float[ArrayLike, "..."], limit: Real[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``u / (1 + (u / limit)^8)^(1/8)``: a smooth ``clip(u, -limit, limit)``.

    Odd, monotone, ``|soft_clip(u)| < limit``, within 0.05 % of ``u`` for ``|u| <= limit / 2``
    and ``limit`` itself as ``|u| -> inf``; the identity for ``limit = inf``. The power is
    even, so the gradient is finite everywhere (0 included).
    """
    u = jnp.asarray(u)
    r = u / limit
    # |r| is capped where r^8 would overflow (float32: beyond 6e4); there the result is
    # limit * sign(u) to the dtype's precision anyway. Double where: no 0/0 in either branch.
    big = jnp.abs(r) > _R_CAP
    rc = jnp.clip(r, -_R_CAP, _R_CAP)
    r4 = (rc * rc) * (rc * rc)
    # The eighth root as three square roots: XLA's CPU backend vectorises sqrt, not pow.
    root8 = jnp.sqrt(jnp.sqrt(jnp.sqrt(1.0 + r4 * r4)))
    return u * jnp.where(big, rc / jnp.where(big, r, 1.0), 1.0) / root8


def saturate(
    u: Float[ArrayLike, "..."], limit: Real[ArrayLike, "..."], smooth: bool = False
) -> Float[Array, "..."]:
    """Per-axis saturation: ``clip(u, -limit, limit)``, or :func:`soft_clip` if ``smooth``."""
    return soft_clip(u, limit) if smooth else jnp.clip(u, -limit, limit)


def pulse_width(
    f: Float[ArrayLike, "3"],
    residual: Float[ArrayLike, "3"],
    force_max: Real[ArrayLike, ""],
    min_impulse_bit: Real[ArrayLike, ""],
    dt: Real[ArrayLike, ""],
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(impulse-equivalent force (N), new residual (N s))`` of on/off thrusters for a
    command ``f`` ``[3]`` within ``force_max`` (N) and the undelivered impulse ``residual``
    (N s), with minimum impulse bit (N s) and period ``dt`` (s).

    Axis ``i`` fires at full thrust for ``tau_i = |J_i| / force_max`` where
    ``J_i = f_i dt + r_i`` is the impulse asked for, the command plus the residual ``r_i``
    that earlier pulses did not deliver; no pulse is shorter than the minimum impulse bit
    allows (``t_min = min_impulse_bit / force_max``: pulses under ``t_min / 2`` are dropped,
    those in ``[t_min/2, t_min)`` stretched to ``t_min``) or longer than the period, and
    ``r_i <- J_i - delivered_i``. So the impulse delivered up to any period is the commanded
    one to within one minimum impulse bit (half of one while the command is within the
    limit), and a small steady command is delivered as an occasional pulse instead of never
    (a first-order sigma-delta modulator, the discrete analogue of a pulse-width
    pulse-frequency modulator). The plant integrates the impulse-equivalent force
    ``delivered_i / dt`` over the period (the pulse's position inside a 0.1 s period is below
    what the closed loop resolves).
    """
    want = jnp.asarray(f) * dt + residual  # impulse asked for (N s)
    on = jnp.clip(jnp.abs(want) / force_max, 0.0, dt)  # on-time (s)
    t_min = min_impulse_bit / force_max
    on = jnp.where(on < 0.5 * t_min, 0.0, jnp.maximum(on, t_min))
    delivered = jnp.sign(want) * force_max * on
    return delivered / dt, want - delivered


class Actuators(eqx.Module):
    """Thrusters and torque actuators (equations.md C16). Limits per axis; ``inf``: none.

    ``force_max`` (N), ``torque_max`` (N m), ``wheel_capacity`` (N m s), ``min_impulse_bit``
    (N s, with ``pwm``), ``exhaust_velocity`` ``v_e = Isp g0`` (m/s), ``thrust_rotation``
    ``[3, 3]`` (misalignment: the thrust direction of a command ``e`` is ``R_mis e``),
    ``thrust_scale`` (magnitude factor, 1 nominal). Static: ``pwm``, ``wheels``, ``smooth``.
    """

    force_max: Float[Array, ""]
    torque_max: Float[Array, ""]
    wheel_capacity: Float[Array, ""]
    min_impulse_bit: Float[Array, ""]
    exhaust_velocity: Float[Array, ""]
    thrust_rotation: Float[Array, "3 3"]
    thrust_scale: Float[Array, ""]
    pwm: bool = eqx.field(static=True, default=False)
    wheels: bool = eqx.field(static=True, default=False)
    smooth: bool = eqx.field(static=True, default=False)


def thrust(
    act: Actuators,
    f_cmd: Float[Array, "3"],
    residual: Float[Array, "3"],
    dt: Real[ArrayLike, ""],
) -> tuple[Float[Array, "3"], Float[Array, ""], Float[Array, "3"]]:
    """``(force applied (N, body frame), propellant mass flow (kg/s), new residual (N s))``
    over one period (the residual is the pulse modulator's, zero without ``pwm``).

    Per-axis limit ``|F_i| <= force_max`` (hard ``clip``, or :func:`soft_clip` with
    ``smooth``), then :func:`pulse_width` with ``pwm``; the thrust is then misaligned and
    scaled, ``F = thrust_scale R_mis F``. Propellant flows at ``sum_i |F_i| / v_e`` (one
    thruster per axis direction, ``v_e = Isp g0``).
    """
    f = saturate(f_cmd, act.force_max, act.smooth)
    if act.pwm:
        f, residual = pulse_width(f, residual, act.force_max, act.min_impulse_bit, dt)
    f = act.thrust_scale * f
    # the chaser's mass is not decreased: a few hundred grams at most against 100 kg
    mdot = jnp.sum(jnp.abs(f)) / act.exhaust_velocity
    return act.thrust_rotation @ f, mdot, residual


def wheel_torque(
    act: Actuators,
    m_cmd: Float[Array, "3"],
    h_wheel: Float[Array, "3"],
    omega_c: Float[Array, "3"],
    dt: Real[ArrayLike, ""],
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
    """``(actuator torque (N m), gyroscopic torque (N m), wheel momentum at the end of the
    period (N m s))``; the body gets their sum.

    Thrusters (``wheels = False``): the saturated command, no gyroscopic torque, the
    momentum unchanged. Wheels: the command saturated at ``torque_max`` and then at what
    keeps ``|h_w,i| <= wheel_capacity`` after ``h_w <- h_w - M dt``; the gyroscopic torque
    ``-omega_c x h_w`` of the spinning wheels (``omega_c``: the chaser's inertial body rate
    at the start of the period, rad/s). The wheels' momentum ``h_w`` (N m s, body frame) is
    part of the simulated state; the torque they exert on the body is ``M = -dh_w/dt``, held
    over the period, so a full wheel gives no torque in the direction that would overfill it.
    """
    m = saturate(m_cmd, act.torque_max, act.smooth)
    if not act.wheels:
        return m, jnp.zeros_like(m), h_wheel
    cap = act.wheel_capacity
    m = jnp.clip(m, (h_wheel - cap) / dt, (h_wheel + cap) / dt)
    return m, -jnp.cross(omega_c, h_wheel), h_wheel - m * dt
