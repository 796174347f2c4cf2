"""Sensor models (rvdjax.nav.sensors, docs/equations.md N1-N3): noise statistics against
their formulas over one vmapped batch, validity flags (rate, field of view, range, dropout
windows and probability), the frame algebra of the pose sample, never a NaN."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from rvdjax.core import dynamics as dyn
from rvdjax.core import lie
from rvdjax.nav import sensors as sn

DT = 0.01
B = 20000


def _camera(**kw):
    d = sn.CAMERA_DEFAULTS
    f = lambda x: jnp.asarray(x, jnp.float64)
    # the sensor looks along the chaser's +x axis (its z axis rotated onto +x)
    mount = lie.from_rotation_translation(
        lie.so3_exp(f([0.0, math.pi / 2, 0.0])), f([0.5, 0.1, -0.2])
    )
    args = dict(
        mount=mount,
        marker=lie.from_rotation_translation(lie.so3_exp(f([0.0, 0.0, 0.3])), f([1.0, 0, 0])),
        sigma0=f(d["sigma0"]),
        sigma_per_m=f(d["sigma_per_m"]),
        bias=f([1e-3, -2e-3, 0.0, 0.01, 0.0, -0.02]),
        fov_half_angle=f(d["fov_half_angle"]),
        range_min=f(d["range_min"]),
        range_max=f(d["range_max"]),
        dropout_prob=f(0.0),
        dropout_windows=f([[5.0, 7.0]]),
        period=d["period"],
        latency=d["latency"],
    )
    args.update(kw)
    return sn.PoseSensor(**args)


def _h_facing(sensor, rng, off_axis=0.0):
    """A relative pose ``h`` with the marker at range ``rng`` (m), ``off_axis`` (rad) off
    the boresight."""
    los = jnp.asarray([math.sin(off_axis), 0.0, math.cos(off_axis)]) * rng
    # choose T_true = (R_any, los) and solve h from T_true = S^-1 h^-1 M
    T_true = lie.from_rotation_translation(lie.so3_exp(jnp.asarray([0.1, -0.2, 0.05])), los)
    return lie.inverse(sensor.mount @ T_true @ lie.inverse(sensor.marker))


_measure = jax.jit(jax.vmap(sn.measure_pose, in_axes=(None, None, 0, 0, 0)))


def test_pose_noise_grows_with_range_and_carries_the_bias():
    cam = _camera()
    rng = 40.0
    h = _h_facing(cam, rng)
    keys = jax.random.split(jax.random.key(0), B)
    ks = jnp.zeros(B, jnp.int32)
    out = _measure(cam, h, ks, jnp.zeros(B), keys)
    T_true = sn.marker_pose(cam, h)
    np.testing.assert_allclose(out.range, rng, rtol=1e-12)
    assert bool(jnp.all(out.valid))
    n = np.asarray(jax.vmap(lambda T: lie.log(T @ lie.inverse(T_true)))(out.T))
    expect = np.asarray(sn.pose_sigma(cam, rng))
    np.testing.assert_allclose(expect[3:], 0.02 + 0.002 * rng)
    np.testing.assert_allclose(n.std(axis=0), expect, rtol=0.03)  # 3 sigma of B samples
    np.testing.assert_allclose(n.mean(axis=0), cam.bias, atol=4 * expect.max() / math.sqrt(B))


def test_relative_pose_is_a_right_perturbation_of_h():
    """``h_z = M T^-1 S^-1 = h exp(-Ad_S n)`` (N1), and its covariance ``Ad_S C Ad_S^T``."""
    cam = _camera(bias=jnp.zeros(6))
    h = _h_facing(cam, 20.0)
    n = jnp.asarray([0.01, -0.02, 0.015, 0.05, 0.02, -0.03])
    T = lie.exp(n) @ sn.marker_pose(cam, h)
    hz = sn.relative_pose(cam, T)
    np.testing.assert_allclose(lie.log(lie.inverse(h) @ hz), -lie.Ad(cam.mount) @ n, atol=1e-12)
    C = sn.pose_covariance(cam, 20.0)
    A = np.asarray(lie.Ad(cam.mount))
    np.testing.assert_allclose(sn.relative_covariance(cam, C), A @ np.asarray(C) @ A.T, atol=1e-20)
    np.testing.assert_allclose(sn.relative_pose(cam, sn.marker_pose(cam, h)), h, atol=1e-12)


def test_validity_flags_rate_fov_range_windows_and_dropouts():
    cam = _camera(dropout_prob=jnp.asarray(0.3))
    fov = float(cam.fov_half_angle)
    cases = [  # (range, off-axis angle, k, t, expected valid without the random dropout)
        (40.0, 0.0, 0, 0.0, True),
        (40.0, 0.0, 7, 0.07, False),  # not due (period 20)
        (40.0, fov + 0.01, 0, 0.0, False),  # outside the cone
        (40.0, fov - 0.01, 0, 0.0, True),
        (0.2, 0.0, 0, 0.0, False),  # too close
        (250.0, 0.0, 0, 0.0, False),  # too far
        (40.0, 0.0, 600, 6.0, False),  # inside the dropout window [5, 7)
        (40.0, 0.0, 700, 7.0, True),
    ]
    hs = jnp.stack([_h_facing(cam, r, a) for r, a, *_ in cases])
    ks = jnp.asarray([c[2] for c in cases])
    ts = jnp.asarray([c[3] for c in cases])
    keys = jax.random.split(jax.random.key(1), B)
    f = jax.jit(
        jax.vmap(
            jax.vmap(sn.measure_pose, in_axes=(None, 0, 0, 0, None)),
            in_axes=(None, None, None, None, 0),
        )
    )
    out = f(cam, hs, ks, ts, keys)  # [B, cases]
    assert np.all(np.isfinite(np.asarray(out.T)))
    rate = np.asarray(out.valid).mean(axis=0)
    for (r, a, k, t, ok), got in zip(cases, rate, strict=True):
        if ok:
            assert abs(got - 0.7) < 0.02, (r, a, k, t, got)  # dropped with probability 0.3
        else:
            assert got == 0.0, (r, a, k, t, got)


def _gyro(**kw):
    d = sn.TACTICAL_GYRO
    f = lambda x: jnp.asarray(x, jnp.float64)
    args = dict(
        arw=f(d["arw"]),
        bias_instability=f(d["bias_instability"]),
        correlation_time=f(d["correlation_time"]),
        rrw=f(d["rrw"]),
        turn_on_bias=f([1e-5, -2e-5, 3e-5]),
        period=d["period"],
    )
    args.update(kw)
    return sn.Gyro(**args)


N_GYRO = 500


@jax.jit
def _gyro_run(gyro, keys):
    omega = jnp.asarray([0.01, -0.02, 0.03])

    def one(key):
        def step(gs, k):
            z, v, gs = sn.measure_gyro(gyro, gs, omega, k, DT, jax.random.fold_in(key, k))
            return gs, (z - omega, v)

        gs, (err, v) = jax.lax.scan(step, sn.gyro_init(gyro), jnp.arange(N_GYRO))
        return err, v, gs

    return jax.vmap(one)(keys)


def test_gyro_white_noise_walk_and_markov_statistics():
    gyro = _gyro()
    err, valid, gs = _gyro_run(gyro, jax.random.split(jax.random.key(2), 4000))
    assert bool(jnp.all(valid))
    err0 = np.asarray(err[:, 0] - gyro.turn_on_bias)  # first sample: the bias is b0 only
    np.testing.assert_allclose(err0.std(axis=0), float(gyro.arw) / math.sqrt(DT), rtol=0.05)
    np.testing.assert_allclose(sn.gyro_variance(gyro, DT), float(gyro.arw) ** 2 / DT)
    np.testing.assert_allclose(err0.mean(axis=0), 0.0, atol=4 * err0.std() / math.sqrt(4000))
    t = N_GYRO * DT  # after t: walk variance rrw^2 t, Markov (1 - exp(-2t/tau)) sigma_bi^2
    np.testing.assert_allclose(np.asarray(gs.walk).std(), float(gyro.rrw) * math.sqrt(t), rtol=0.05)
    var_gm = float(gyro.bias_instability) ** 2 * (
        1 - math.exp(-2 * t / float(gyro.correlation_time))
    )
    np.testing.assert_allclose(np.asarray(gs.markov).std(), math.sqrt(var_gm), rtol=0.05)
    # a slower gyro: due every 5th period, the bias held in between
    slow = _gyro(period=5)
    err, valid, _ = _gyro_run(slow, jax.random.split(jax.random.key(3), 2))
    np.testing.assert_array_equal(np.asarray(valid[0]), np.arange(N_GYRO) % 5 == 0)


def test_target_telemetry_noise():
    link = sn.TargetLink(jnp.asarray(1e-3), jnp.asarray(1e-5))
    tgt = dyn.TargetState(
        jnp.asarray([7e6, 0.0, 0]),
        jnp.asarray([0.0, 7.5e3, 0]),
        lie.so3_exp(jnp.asarray([0.3, 0.2, -0.1])),
        jnp.asarray([0.0, 0.0, 0.0011]),
    )
    out = jax.jit(jax.vmap(sn.measure_target, in_axes=(None, None, 0)))(
        link, tgt, jax.random.split(jax.random.key(4), B)
    )
    dR = np.asarray(jax.vmap(lambda R: lie.so3_log(tgt.R.T @ R))(out.R))
    np.testing.assert_allclose(dR.std(axis=0), 1e-3, rtol=0.03)
    np.testing.assert_allclose(np.asarray(out.omega - tgt.omega).std(axis=0), 1e-5, rtol=0.03)
    np.testing.assert_array_equal(out.r[0], tgt.r)
