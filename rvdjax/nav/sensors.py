"""Sensor models of the chaser: relative pose, gyro, the cooperative target's telemetry.

What and why: the controller must not read the true state; what a camera, lidar or gyro
delivers is a noisy, biased, sometimes missing sample at its own rate. Each model here is a
pure, jittable function of an ``equinox.Module`` (its parameters), the true state, the
sample index ``k`` (control periods) and a key, and returns the sample with a validity flag
(never NaN: an invalid sample is a finite dummy). Rates are whole numbers of control periods
(``period``: due when ``k % period == 0``); latency is a whole number of periods, applied by
the closed loop's buffer. Equations (docs/equations.md): pose sensor N1, gyro N2, target
telemetry N3. Frames: rotation-first twists and left (sensor-frame) noise, as the rest of
rvdjax (docs/equations.md, "Conventions").
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key

from rvdjax.core import lie
from rvdjax.core.dynamics import TargetState
from rvdjax.core.numerics import safe_norm

__all__ = [
    "PoseSensor",
    "PoseSample",
    "Gyro",
    "GyroState",
    "TargetLink",
    "due",
    "marker_pose",
    "pose_sigma",
    "pose_covariance",
    "measure_pose",
    "relative_pose",
    "relative_covariance",
    "gyro_init",
    "gyro_bias",
    "measure_gyro",
    "gyro_variance",
    "measure_target",
    "CAMERA_DEFAULTS",
    "TACTICAL_GYRO",
]

_DEG = math.pi / 180
_HOUR = 3600.0

#: The cooperative-target camera of issue 30 (5 Hz at a 100 Hz loop, 2 cm + 0.2 % of range
#: per position axis, 0.2 deg per attitude axis, 0.1 s latency, a 30 deg field of view read
#: as the full cone, so a 15 deg half-angle). Units: m, rad, s, periods of 0.01 s.
CAMERA_DEFAULTS = {
    "sigma0": (0.2 * _DEG,) * 3 + (0.02,) * 3,
    "sigma_per_m": (0.0,) * 3 + (0.002,) * 3,
    "fov_half_angle": 15 * _DEG,
    "range_min": 0.3,
    "range_max": 200.0,
    "period": 20,
    "latency": 10,
}

#: A tactical-grade fibre-optic gyro: angle random walk 0.07 deg/sqrt(h), bias instability
#: 1 deg/h (first-order Gauss-Markov, 300 s), rate random walk 1 deg/h/sqrt(h), turn-on
#: bias 1 deg/h per axis (1 sigma, a dispersion). The ARW and bias figures are those of the
#: LN-200S class (Northrop Grumman LN-200S datasheet) and at the good end of Groves' tactical
#: grade (Groves, Principles of GNSS, Inertial, and Multisensor Integrated Navigation Systems,
#: 2nd ed., 2013, Sec. 4.4: bias 1-100 deg/h, ARW 0.05-0.5 deg/sqrt(h)); the RRW is chosen
#: (datasheets rarely give it). Units: rad/sqrt(s), rad/s, s, rad/s/sqrt(s), rad/s.
TACTICAL_GYRO = {
    "arw": 0.07 * _DEG / math.sqrt(_HOUR),
    "bias_instability": 1.0 * _DEG / _HOUR,
    "correlation_time": 300.0,
    "rrw": 1.0 * _DEG / _HOUR / math.sqrt(_HOUR),
    "turn_on_bias": 1.0 * _DEG / _HOUR,
    "period": 1,
}


def due(k: Int[Array, ""], period: int) -> Bool[Array, ""]:
    """Whether a sensor of rate ``1 / (period dt)`` samples at control period ``k``."""
    return (k % period) == 0


class PoseSensor(eqx.Module):
    """A relative pose sensor (camera or lidar) on a cooperative target's markers (N1).

    ``mount``: the sensor frame in the chaser frame ``S`` ``[4, 4]`` (boresight: its z axis);
    ``marker``: the marker frame in the target frame ``M`` ``[4, 4]``; ``sigma0`` ``[6]``
    (rad, m) and ``sigma_per_m`` ``[6]`` (rad/m, m/m): 1-sigma noise per axis (rotation
    first, sensor frame) ``sigma0 + sigma_per_m * range``; ``bias`` ``[6]`` (rad, m);
    ``fov_half_angle`` (rad); ``range_min``, ``range_max`` (m); ``dropout_prob`` per sample;
    ``dropout_windows`` ``[K, 2]`` (s) intervals ``[t0, t1)`` without samples; ``period``
    and ``latency`` (control periods).
    """

    mount: Float[Array, "4 4"]
    marker: Float[Array, "4 4"]
    sigma0: Float[Array, "6"]
    sigma_per_m: Float[Array, "6"]
    bias: Float[Array, "6"]
    fov_half_angle: Float[Array, ""]
    range_min: Float[Array, ""]
    range_max: Float[Array, ""]
    dropout_prob: Float[Array, ""]
    dropout_windows: Float[Array, "K 2"]
    period: int = eqx.field(static=True, default=1)
    latency: int = eqx.field(static=True, default=0)


class PoseSample(eqx.Module):
    """One pose sample: ``T`` the measured marker pose in the sensor frame ``[4, 4]``, its
    ``range`` (m, true), and ``valid`` (False: ``T`` is a finite dummy, to be ignored)."""

    T: Float[Array, "4 4"]
    range: Float[Array, ""]
    valid: Bool[Array, ""]


def marker_pose(sensor: PoseSensor, h: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """True marker pose in the sensor frame, ``S^-1 h^-1 M`` (N1), for ``h = C_t^-1 C_c``."""
    return lie.inverse(h @ sensor.mount) @ sensor.marker


def pose_sigma(sensor: PoseSensor, rng: Float[ArrayLike, ""]) -> Float[Array, "6"]:
    """1-sigma noise per axis at range ``rng`` (m): ``sigma0 + sigma_per_m * rng``. ``[6]``."""
    return sensor.sigma0 + sensor.sigma_per_m * rng


def pose_covariance(sensor: PoseSensor, rng: Float[ArrayLike, ""]) -> Float[Array, "6 6"]:
    """Noise covariance (sensor frame, rotation first) at range ``rng``. ``[6, 6]``."""
    return jnp.diag(pose_sigma(sensor, rng) ** 2)


def measure_pose(
    sensor: PoseSensor,
    h: Float[Array, "4 4"],
    k: Int[Array, ""],
    t: Float[Array, ""],
    key: Key[Array, ""],
) -> PoseSample:
    """Sample the sensor at period ``k`` (time ``t``, s) for the true ``h`` (N1).

    ``T = exp(hat(n + b)) S^-1 h^-1 M`` with ``n ~ N(0, diag(sigma(range)^2))``; valid when
    due, the marker is inside the cone (angle to the boresight <= ``fov_half_angle``) and
    the range limits, outside every dropout window, and not dropped (probability
    ``dropout_prob``).
    """
    dtype = h.dtype
    k_noise, k_drop = jax.random.split(key)
    T_true = marker_pose(sensor, h)
    p = T_true[:3, 3]
    rng = safe_norm(p)
    in_fov = p[2] >= jnp.cos(sensor.fov_half_angle) * rng
    in_range = (rng >= sensor.range_min) & (rng <= sensor.range_max)
    w = sensor.dropout_windows
    in_window = jnp.any((t >= w[:, 0]) & (t < w[:, 1]))
    kept = jax.random.uniform(k_drop, (), dtype) >= sensor.dropout_prob
    valid = due(k, sensor.period) & in_fov & in_range & ~in_window & kept
    n = pose_sigma(sensor, rng) * jax.random.normal(k_noise, (6,), dtype) + sensor.bias
    return PoseSample(lie.exp(n) @ T_true, rng, valid)


def relative_pose(sensor: PoseSensor, T: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """The ``h`` a pose sample implies, ``M T^-1 S^-1`` (N1): ``h exp(-Ad_S n)``."""
    return sensor.marker @ lie.inverse(T) @ lie.inverse(sensor.mount)


def relative_covariance(sensor: PoseSensor, cov: Float[Array, "6 6"]) -> Float[Array, "6 6"]:
    """The covariance of ``relative_pose``'s right perturbation, ``Ad_S cov Ad_S^T`` (N1)."""
    A = lie.Ad(sensor.mount)
    return A @ cov @ A.T


class Gyro(eqx.Module):
    """A rate-integrating gyro triad on the chaser (N2), chaser body axes.

    ``arw`` (rad/sqrt(s)); ``bias_instability`` (rad/s, 1-sigma of a first-order
    Gauss-Markov process of correlation time ``correlation_time``, s); ``rrw``
    (rad/s/sqrt(s)); ``turn_on_bias`` ``[3]`` (rad/s, this rollout's draw); ``period``
    (control periods).
    """

    arw: Float[Array, ""]
    bias_instability: Float[Array, ""]
    correlation_time: Float[Array, ""]
    rrw: Float[Array, ""]
    turn_on_bias: Float[Array, "3"]
    period: int = eqx.field(static=True, default=1)


class GyroState(eqx.Module):
    """The gyro's wandering bias: the rate random walk and the Gauss-Markov part (rad/s)."""

    walk: Float[Array, "3"]
    markov: Float[Array, "3"]


def gyro_init(gyro: Gyro) -> GyroState:
    """Zero walk and zero Gauss-Markov bias (the turn-on bias is a field of ``gyro``)."""
    z = jnp.zeros_like(gyro.turn_on_bias)
    return GyroState(z, z)


def gyro_bias(gyro: Gyro, state: GyroState) -> Float[Array, "3"]:
    """Total bias ``b = b0 + walk + markov`` (rad/s). ``[3]``."""
    return gyro.turn_on_bias + state.walk + state.markov


def gyro_variance(gyro: Gyro, dt: Float[ArrayLike, ""]) -> Float[Array, ""]:
    """Variance of one sample's white noise, ``arw^2 / (period dt)`` ((rad/s)^2) (N2)."""
    return gyro.arw**2 / (gyro.period * dt)


def measure_gyro(
    gyro: Gyro,
    state: GyroState,
    omega: Float[Array, "3"],
    k: Int[Array, ""],
    dt: Float[ArrayLike, ""],
    key: Key[Array, ""],
) -> tuple[Float[Array, "3"], Bool[Array, ""], GyroState]:
    """``(rate (rad/s), valid, new state)`` for the true body rate ``omega`` at period ``k``.

    ``z = omega + b + arw / sqrt(T_g) n`` with ``T_g = period dt``; then, when due, the walk
    gains ``rrw sqrt(T_g) n`` and the Gauss-Markov part decays by ``exp(-T_g / tau)`` and
    gains ``sigma_bi sqrt(1 - exp(-2 T_g / tau)) n`` (N2).
    """
    dtype = omega.dtype
    k_w, k_rw, k_gm = jax.random.split(key, 3)
    Tg = gyro.period * dt
    z = (
        omega
        + gyro_bias(gyro, state)
        + jnp.sqrt(gyro_variance(gyro, dt)) * jax.random.normal(k_w, (3,), dtype)
    )
    a = jnp.exp(-Tg / gyro.correlation_time)
    walk = state.walk + gyro.rrw * jnp.sqrt(Tg) * jax.random.normal(k_rw, (3,), dtype)
    markov = a * state.markov + gyro.bias_instability * jnp.sqrt(1 - a * a) * jax.random.normal(
        k_gm, (3,), dtype
    )
    valid = due(k, gyro.period)
    new = GyroState(jnp.where(valid, walk, state.walk), jnp.where(valid, markov, state.markov))
    return z, valid, new


class TargetLink(eqx.Module):
    """The cooperative target's telemetry of its own attitude and rate (N3): 1-sigma
    ``attitude_sigma`` (rad, per axis, target frame) and ``rate_sigma`` (rad/s); ``period``
    and ``latency`` (control periods)."""

    attitude_sigma: Float[Array, ""]
    rate_sigma: Float[Array, ""]
    period: int = eqx.field(static=True, default=1)
    latency: int = eqx.field(static=True, default=0)


def measure_target(link: TargetLink, target: TargetState, key: Key[Array, ""]) -> TargetState:
    """What the target sends: ``R_t exp(S(n_R))``, ``w_t + n_w`` (N3); its ECI position and
    velocity pass unchanged (ground tracking: km-level orbit errors change the relative
    dynamics by far less than the filter's process noise)."""
    dtype = target.omega.dtype
    k_r, k_w = jax.random.split(key)
    dR = link.attitude_sigma * jax.random.normal(k_r, (3,), dtype)
    R = target.R + target.R @ lie.so3_expm1(dR)
    omega = target.omega + link.rate_sigma * jax.random.normal(k_w, (3,), dtype)
    return TargetState(target.r, target.v, R, omega)
