"""The error-state EKF on SE(3) (rvdjax.nav.ekf, docs/equations.md N4-N10).

* Oracle: translation only, no rotation, no gravity, position measurements: the filter is a
  linear Kalman filter, and equals one written here in NumPy to 1e-9 relative at every step.
* The propagation's transition matrix is the Jacobian of the mean map (finite differences,
  with rotation and gravity), so the right-perturbation convention and ``-ad`` are right.
* float32: over a long run with gravity, a tumbling target, pose and gyro updates the
  covariance stays symmetric positive definite.
* No measurement: an exact no-op with a finite gradient; gradients finite at zero innovation
  and near a rotation of pi.
* Gradients through a short run match central differences in a process-noise scale.
* Consistency: the batch-averaged NEES (and NIS) of a tumbling free body lies in the 95 %
  chi-square bounds; a filter with process noise / 100 does not.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

from rvdjax.core import dynamics as dyn
from rvdjax.core import lie
from rvdjax.nav import ekf

RE = 6378137.0
DT = 0.01


def _plant(dtype, mu=0.0, j2=0.0):
    c = lambda x: jnp.asarray(x, dtype)
    on = mu > 0
    return dyn.PlantParams(
        dyn.Gravity(c(mu), c(j2), c(RE), include_j2=on, gravity_gradient=on),
        dyn.RigidBody(c(110.0), c(np.diag([133.3, 66.7, 66.7]))),
        dyn.RigidBody(c(100.0), c(np.diag([50.0, 100.0, 50.0]))),
    )


def _target(dtype, omega=(0.0, 0.0, 0.0)):
    c = lambda x: jnp.asarray(x, dtype)
    return dyn.TargetState(c([7.0e6, 0, 0]), c([0, 7.5e3, 0]), c(np.eye(3)), c(omega))


def _pose(phi, p, dtype=jnp.float64):
    return lie.from_rotation_translation(
        lie.so3_exp(jnp.asarray(phi, dtype)), jnp.asarray(p, dtype)
    )


# --------------------------------------------------------------------------------------
# (a) the oracle: a linear Gaussian system

TRANS = np.r_[3:6, 9:12]  # the error-state indices of [position; velocity]
N_ORACLE = 60


@jax.jit
def _oracle_run(model, s0, forces, zs, Rm, valid):
    tgt = _target(jnp.float64)
    zero3 = jnp.zeros(3)

    def step(s, inp):
        f, z, v = inp
        s = ekf.propagate(model, s, jnp.concatenate([zero3, f]), tgt, DT)
        zT = lie.from_rotation_translation(jnp.eye(3), z)
        s, nis = ekf.update_pose(s, zT, Rm, v)
        return s, (s.T, s.sigma, s.P, nis)

    return jax.lax.scan(step, s0, (forces, zs, valid))[1]


def _numpy_kf(x0, P0, q, m, forces, zs, Rp, valid):
    """The textbook linear KF of a double integrator, written out (Bar-Shalom, Li,
    Kirubarajan 2001: the continuous white noise acceleration model)."""
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    F = np.block([[I3, DT * I3], [Z3, I3]])
    B = np.vstack([0.5 * DT**2 * I3, DT * I3]) / m
    Q = np.block([[DT**3 / 3 * I3, DT**2 / 2 * I3], [DT**2 / 2 * I3, DT * I3]]) * q
    H = np.hstack([I3, Z3])
    x, P, out = x0.copy(), P0.copy(), []
    for f, z, v in zip(forces, zs, valid, strict=True):
        x = F @ x + B @ f
        P = F @ P @ F.T + Q
        if v:
            S = H @ P @ H.T + Rp
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (z - H @ x)
            P = (np.eye(6) - K @ H) @ P
        out.append((x.copy(), P.copy()))
    return out


def test_oracle_linear_gaussian_equals_a_numpy_kalman_filter():
    rng = np.random.default_rng(0)
    q, m = 2e-3, 100.0
    A = rng.normal(size=(6, 6))
    P0 = A @ A.T / 6 + 0.1 * np.eye(6)  # correlated position and velocity
    Bp = rng.normal(size=(3, 3))
    Rp = Bp @ Bp.T * 1e-3 + 1e-3 * np.eye(3)
    x0 = np.r_[1.0, -2.0, 3.0, 0.1, 0.2, -0.3]
    forces = rng.normal(size=(N_ORACLE, 3))
    zs = x0[:3] + rng.normal(size=(N_ORACLE, 3))
    valid = (np.arange(N_ORACLE) % 3 != 1) & (np.arange(N_ORACLE) < 40)  # gaps, then none

    P15 = np.zeros((15, 15))
    P15[np.ix_(TRANS, TRANS)] = P0
    Rm = np.zeros((6, 6))
    Rm[:3, :3] = 1e-4 * np.eye(3)  # the (unmeasured) rotation part: any SPD block
    Rm[3:, 3:] = Rp
    model = ekf.NavModel(
        _plant(jnp.float64), jnp.asarray([0, 0, 0, q, q, q]), jnp.zeros(3), dynamics="relative"
    )
    s0 = ekf.init(_pose([0, 0, 0], x0[:3]), np.r_[0, 0, 0, x0[3:]], np.zeros(3), P15)
    T, sigma, P, _ = _oracle_run(model, s0, forces, zs, jnp.asarray(Rm), jnp.asarray(valid))
    T, sigma, P = map(np.asarray, (T, sigma, P))
    ref = _numpy_kf(x0, P0, q, m, forces, zs, Rp, valid)
    worst = 0.0
    for k, (x, Pk) in enumerate(ref):
        est = np.r_[T[k, :3, 3], sigma[k, 3:]]
        worst = max(worst, np.max(np.abs(est - x)) / np.max(np.abs(x)))
        worst = max(worst, np.max(np.abs(P[k][np.ix_(TRANS, TRANS)] - Pk)) / np.max(np.abs(Pk)))
        np.testing.assert_array_equal(T[k, :3, :3], np.eye(3))
        rest = np.delete(np.delete(P[k], TRANS, 0), TRANS, 1)
        np.testing.assert_array_equal(rest, 0.0)
    print(f"oracle: max relative error {worst:.2e}")
    assert worst < 1e-9


LAG, EVERY_LAG = 3, 5


@jax.jit
def _delayed_run(model, s0, forces, zs, Rm, valid):
    tgt = _target(jnp.float64)
    zero3 = jnp.zeros(3)

    def step(carry, inp):
        s, d = carry
        f, z, v = inp
        Phi, Qd, a = ekf.transition(model, s, jnp.concatenate([zero3, f]), tgt, DT)
        s = ekf.predict(s, Phi, Qd, a, DT)
        s, d, _ = ekf.delay_apply(s, ekf.delay_advance(d, Phi))
        zT = lie.from_rotation_translation(jnp.eye(3), z)
        d_new = ekf.delay_pose(s, zT, Rm, v, LAG)
        d = jax.tree.map(lambda a, b: jnp.where(v, a, b), d_new, d)
        return (s, d), (s.T, s.sigma, s.P)

    return jax.lax.scan(step, (s0, ekf.no_delayed(jnp.float64)), (forces, zs, valid))[1]


def test_delayed_pose_sample_equals_a_kalman_filter_that_goes_back_in_time():
    """Larsen's extrapolation (N11) is exact for a linear system without other samples in
    the lag: against a NumPy KF that, when a sample arrives LAG periods late, goes back to
    its time, updates, and propagates forward again."""
    rng = np.random.default_rng(1)
    q, m = 2e-3, 100.0
    A = rng.normal(size=(6, 6))
    P0 = A @ A.T / 6 + 0.1 * np.eye(6)
    Rp = 1e-3 * np.eye(3) + np.diag([1e-3, 2e-3, 3e-3])
    x0 = np.r_[1.0, -2.0, 3.0, 0.1, 0.2, -0.3]
    forces = rng.normal(size=(N_ORACLE, 3))
    zs = x0[:3] + rng.normal(size=(N_ORACLE, 3))
    valid = np.arange(N_ORACLE) % EVERY_LAG == 1
    P15 = np.zeros((15, 15))
    P15[np.ix_(TRANS, TRANS)] = P0
    Rm = np.eye(6) * 1e-4
    Rm[3:, 3:] = Rp
    model = ekf.NavModel(_plant(jnp.float64), jnp.asarray([0, 0, 0, q, q, q]), jnp.zeros(3))
    s0 = ekf.init(_pose([0, 0, 0], x0[:3]), np.r_[0, 0, 0, x0[3:]], np.zeros(3), P15)
    T, sigma, P = map(np.asarray, _delayed_run(model, s0, forces, zs, jnp.asarray(Rm), valid))

    I3, Z3 = np.eye(3), np.zeros((3, 3))
    F = np.block([[I3, DT * I3], [Z3, I3]])
    B = np.vstack([0.5 * DT**2 * I3, DT * I3]) / m
    Q = np.block([[DT**3 / 3 * I3, DT**2 / 2 * I3], [DT**2 / 2 * I3, DT * I3]]) * q
    H = np.hstack([I3, Z3])
    x, Pk, saved, worst = x0.copy(), P0.copy(), {}, 0.0
    for k in range(N_ORACLE):
        x, Pk = F @ x + B @ forces[k], F @ Pk @ F.T + Q
        if valid[k]:
            saved[k] = (x.copy(), Pk.copy())
        if k - LAG in saved:  # the sample of k - LAG arrives: back to its time, then forward
            xs, Ps = saved.pop(k - LAG)
            K = Ps @ H.T @ np.linalg.inv(H @ Ps @ H.T + Rp)
            xs, Ps = xs + K @ (zs[k - LAG] - H @ xs), (np.eye(6) - K @ H) @ Ps
            for j in range(k - LAG + 1, k + 1):
                xs, Ps = F @ xs + B @ forces[j], F @ Ps @ F.T + Q
            x, Pk = xs, Ps
        est = np.r_[T[k, :3, 3], sigma[k, 3:]]
        worst = max(worst, np.max(np.abs(est - x)) / np.max(np.abs(x)))
        worst = max(worst, np.max(np.abs(P[k][np.ix_(TRANS, TRANS)] - Pk)) / np.max(np.abs(Pk)))
    print(f"delayed oracle: max relative error {worst:.2e}")
    assert worst < 1e-9


# --------------------------------------------------------------------------------------
# the transition matrix is the Jacobian of the mean map


@jax.jit
def _mean_step(model, T, sigma, wrench, tgt):
    z = jnp.zeros((15, 15), sigma.dtype)
    s = ekf.propagate(model, ekf.init(T, sigma, z[0, :3], z), wrench, tgt, DT)
    return s.T, s.sigma


def test_transition_matrix_is_the_jacobian_of_the_mean_map():
    model = ekf.NavModel(
        _plant(jnp.float64, mu=3.986004418e14, j2=1.08263e-3), jnp.ones(6), jnp.zeros(3)
    )
    tgt = _target(jnp.float64, omega=(0.01, -0.02, 0.03))
    T = _pose([0.3, -0.2, 0.5], [20.0, -5.0, 8.0])
    sigma = jnp.asarray([0.05, -0.03, 0.02, 0.3, -0.1, 0.2])
    wrench = jnp.asarray([0.1, -0.2, 0.05, 2.0, -1.0, 0.5])
    Phi = np.asarray(
        ekf.transition(model, ekf.init(T, sigma, jnp.zeros(3), jnp.eye(15)), wrench, tgt, DT)[0]
    )
    T1, s1 = _mean_step(model, T, sigma, wrench, tgt)

    def mapped(d):
        Tb, sb = _mean_step(model, T @ lie.exp(d[:6]), sigma + d[6:], wrench, tgt)
        return jnp.concatenate([lie.log(lie.inverse(T1) @ Tb), sb - s1])

    Jm = np.asarray(jax.jit(jax.jacfwd(mapped))(jnp.zeros(12)))
    # the mean map is Euler in sigma, Phi of second order: they agree to O(dt^2 |A|^2);
    # a wrong sign of ad or a transposed block of F is off by O(dt |A|) ~ 1e-3
    err = np.abs(Phi[:12, :12] - Jm).max()
    print(f"Phi against the Jacobian of the mean map: {err:.1e}")
    assert err < 2e-5
    np.testing.assert_array_equal(Phi[12:], np.eye(15)[12:])


def test_gyro_jacobian_is_the_derivative_along_the_error_state():
    s = _state()
    w_t = jnp.asarray([0.01, -0.03, 0.02])
    pred, H = ekf.gyro_prediction(s, w_t)

    def along(d):
        moved = ekf.NavState(s.T @ lie.exp(d[:6]), s.sigma + d[6:12], s.bias + d[12:], s.P)
        return ekf.gyro_prediction(moved, w_t)[0]

    np.testing.assert_allclose(H, jax.jacfwd(along)(jnp.zeros(15)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(along(jnp.zeros(15)), pred, rtol=1e-15)


N_BIAS = 3000
B_TRUE = np.array([2e-4, -3e-4, 1e-4])  # rad/s (~40-60 deg/h)


@jax.jit
def _bias_run(model, s0, key):
    """A tumbling free body, pose samples at 5 Hz, a gyro with a constant bias every period."""
    R = jnp.diag(jnp.asarray([2e-3] * 3 + [0.02] * 3) ** 2)
    g_var = 2e-5**2 / DT
    T0 = _pose([0.2, -0.1, 0.3], [10.0, -3.0, 5.0])
    sig = jnp.asarray([0.02, -0.03, 0.01, 0.05, 0.02, -0.01])

    def step(c, k):
        (T, s), st = c
        T = T @ lie.exp(sig * DT)
        k1, k2 = jax.random.split(jax.random.fold_in(key, k))
        st = ekf.propagate(model, st, jnp.zeros(6), None, DT)
        w = sig[:3] + B_TRUE + jnp.sqrt(g_var) * jax.random.normal(k1, (3,))
        st, _ = ekf.update_gyro(st, w, jnp.zeros(3), g_var * jnp.eye(3), k >= 0)
        n = jnp.asarray([2e-3] * 3 + [0.02] * 3) * jax.random.normal(k2, (6,))
        st, _ = ekf.update_pose(st, T @ lie.exp(n), R, k % 20 == 0)
        return ((T, s), st), (st.bias, jnp.sqrt(jnp.diagonal(st.P)[12:]))

    return jax.lax.scan(step, ((T0, sig), s0), jnp.arange(N_BIAS))[1]


def test_gyro_bias_is_estimated_from_pose_samples():
    """The bias is observable through the gyro against the attitude of the pose samples
    (N9's ``H``): after 30 s it is within 3 sigma of the truth and sigma has shrunk."""
    model = ekf.NavModel(
        _plant(jnp.float64),
        jnp.asarray([1e-8] * 3 + [1e-6] * 3),
        jnp.full(3, 1e-14),
        dynamics="free",
    )
    P0 = np.diag([0.05**2] * 3 + [0.5**2] * 3 + [1e-4] * 3 + [1e-2] * 3 + [1e-3**2] * 3)
    s0 = ekf.init(
        _pose([0.2, -0.1, 0.3], [10.0, -3.0, 5.0]),
        jnp.asarray([0.02, -0.03, 0.01, 0.05, 0.02, -0.01]),
        jnp.zeros(3),
        P0,
    )
    b, sd = map(np.asarray, _bias_run(model, s0, jax.random.key(3)))
    print(f"bias estimate {b[-1]}, truth {B_TRUE}, 1-sigma {sd[-1]}")
    assert np.all(np.abs(b[-1] - B_TRUE) < 3 * sd[-1])
    assert np.all(sd[-1] < 0.05 * 1e-3)  # from 1e-3 rad/s: 20x smaller


# --------------------------------------------------------------------------------------
# (b) float32: symmetric positive definite over a long run

N_LONG = 6000  # 60 s at 100 Hz: 300 pose updates at 5 Hz, a gyro update every period


@jax.jit
def _long_run(model, truth0, s0, tgt, key):
    dtype = s0.sigma.dtype
    gyro_var = jnp.asarray(2.0e-5**2 / DT, dtype)
    Rz = jnp.diag(jnp.asarray([3.5e-3] * 3 + [0.02] * 3, dtype) ** 2)
    wrench = jnp.asarray([0.01, -0.02, 0.01, 0.5, -0.3, 0.2], dtype)
    model_true = eqx.tree_at(lambda m: m.q_twist, model, jnp.zeros(6, dtype))

    def step(carry, k):
        (Tt, st), s = carry
        kk = jax.random.fold_in(key, k)
        k1, k2 = jax.random.split(kk)
        Tt, st = _mean_step(model_true, Tt, st, wrench, tgt)
        s = ekf.propagate(model, s, wrench, tgt, DT)
        n = jnp.asarray([3.5e-3] * 3 + [0.02] * 3, dtype) * jax.random.normal(k1, (6,), dtype)
        s, _ = ekf.update_pose(s, Tt @ lie.exp(n), Rz, k % 20 == 0)
        w = st[:3] + Tt[:3, :3].T @ tgt.omega + jnp.sqrt(gyro_var) * jax.random.normal(k2, (3,))
        s, _ = ekf.update_gyro(
            s, w.astype(dtype), tgt.omega, gyro_var * jnp.eye(3, dtype=dtype), k >= 0
        )
        return ((Tt, st), s), s.P

    _, Ps = jax.lax.scan(step, (truth0, s0), jnp.arange(N_LONG))
    return Ps[::10]


def test_float32_covariance_stays_symmetric_positive_definite():
    f32 = jnp.float32
    model = ekf.NavModel(
        _plant(f32, mu=3.986004418e14, j2=1.08263e-3),
        jnp.asarray([1e-8] * 3 + [1e-6] * 3, f32),
        jnp.asarray([1e-14] * 3, f32),
    )
    tgt = _target(f32, omega=(0.0, 0.0, 0.0011))
    T = _pose([0.3, -0.2, 0.5], [20.0, -5.0, 8.0], f32)
    sigma = jnp.asarray([0.01, -0.02, 0.015, 0.3, -0.1, 0.2], f32)
    P0 = np.diag([0.05**2] * 3 + [1.0] * 3 + [0.01**2] * 3 + [0.1**2] * 3 + [1e-5**2] * 3)
    s0 = ekf.init(T, sigma, jnp.zeros(3, f32), jnp.asarray(P0, f32))
    Ps = np.asarray(_long_run(model, (T, sigma), s0, tgt, jax.random.key(1)))
    assert Ps.dtype == np.float32 and np.all(np.isfinite(Ps))
    np.testing.assert_array_equal(Ps, np.swapaxes(Ps, -1, -2))
    # relative to the scale of each state (the blocks span 1e-10 .. 1 in value)
    d = np.sqrt(np.diagonal(Ps, axis1=-2, axis2=-1).astype(np.float64))
    corr = Ps.astype(np.float64) / (d[:, :, None] * d[:, None, :])
    lam = np.linalg.eigvalsh(corr).min()
    lam_abs = np.linalg.eigvalsh(Ps.astype(np.float64)).min()
    print(f"float32: min eigenvalue {lam_abs:.3e}, of the correlation matrix {lam:.3e}")
    assert lam_abs > 0 and lam > 0


# --------------------------------------------------------------------------------------
# (c) no measurement: an exact no-op; gradients finite at zero error and near pi


def _state(dtype=jnp.float64):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(15, 15))
    P = A @ A.T / 15 + 0.01 * np.eye(15)
    return ekf.init(
        _pose([0.2, 0.1, -0.3], [5.0, 1.0, -2.0], dtype),
        jnp.asarray(rng.normal(size=6) * 0.1, dtype),
        jnp.zeros(3, dtype),
        jnp.asarray(P, dtype),
    )


def _loss(s: ekf.NavState, nis):
    return jnp.sum(s.T) + jnp.sum(s.sigma) + jnp.sum(s.bias) + jnp.sum(s.P) + nis


@jax.jit
def _pose_update_grads(s, zs, valid):
    R = 1e-2 * jnp.eye(6)

    def f(s, z, v):
        return _loss(*ekf.update_pose(s, z, R, v))

    return jax.vmap(jax.value_and_grad(f, argnums=(0, 1)), in_axes=(None, 0, 0))(s, zs, valid)


def test_update_without_measurement_is_an_exact_no_op_with_finite_gradients():
    s = _state()
    garbage = jnp.full((4, 4), jnp.nan)  # not even a number
    out, nis = ekf.update_pose(s, garbage, jnp.eye(6), jnp.asarray(False))
    jax.tree.map(np.testing.assert_array_equal, out, s)
    assert nis == 0
    out, nis = ekf.update_gyro(s, garbage[0, :3], jnp.zeros(3), jnp.eye(3), jnp.asarray(False))
    jax.tree.map(np.testing.assert_array_equal, out, s)
    # values and gradients: no measurement, zero innovation, a rotation of pi -/+ and at pi
    axis = np.array([1.0, 2.0, -2.0]) / 3
    zs = jnp.stack(
        [garbage, s.T] + [s.T @ _pose(a * axis, [1.0, 0, 0]) for a in (np.pi - 1e-4, np.pi)]
    )
    vals, (gs, gz) = _pose_update_grads(s, zs, jnp.asarray([False, True, True, True]))
    for leaf in jax.tree.leaves((vals, gs, gz)):
        assert np.all(np.isfinite(leaf))
    np.testing.assert_array_equal(gz[0], 0.0)  # no measurement: z does not matter
    # and the no-op's gradient in the state is the identity's: d loss / d s of loss(s)
    g_id = jax.grad(lambda s: _loss(s, 0.0))(s)
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(lambda g: g[0], gs), g_id)


# --------------------------------------------------------------------------------------
# (d) gradients through a short run match central differences


N_GRAD = 30


@jax.jit
def _grad_loss(scale, model, s0, zs, valid, truth):
    m = eqx.tree_at(lambda m: m.q_twist, model, model.q_twist * scale)
    R = jnp.diag(jnp.asarray([1e-3] * 3 + [1e-2] * 3) ** 2)
    tgt = _target(jnp.float64, omega=(0.0, 0.0, 0.0011))
    wrench = jnp.asarray([0.0, 0.0, 0.0, 0.5, 0.0, -0.2])

    def step(s, inp):
        z, v, (Tt, st) = inp
        s = ekf.propagate(m, s, wrench, tgt, DT)
        s, nis = ekf.update_pose(s, z, R, v)
        e = ekf.error_state(s, Tt, st, jnp.zeros(3))
        return s, ekf.nees(e[:12], s.P[:12, :12]) + nis

    return jnp.mean(jax.lax.scan(step, s0, (zs, valid, truth))[1])


def test_gradient_in_a_process_noise_scale_matches_central_differences():
    model = ekf.NavModel(
        _plant(jnp.float64, mu=3.986004418e14), jnp.asarray([1e-6] * 3 + [1e-4] * 3), jnp.zeros(3)
    )
    s0 = _state()
    rng = np.random.default_rng(5)
    truth = (
        jnp.stack(
            [
                s0.T @ _pose(rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.05)
                for _ in range(N_GRAD)
            ]
        ),
        jnp.asarray(np.asarray(s0.sigma) + rng.normal(size=(N_GRAD, 6)) * 0.01),
    )
    zs = jnp.stack(
        [t @ _pose(rng.normal(size=3) * 1e-3, rng.normal(size=3) * 1e-2) for t in truth[0]]
    )
    valid = jnp.asarray(np.arange(N_GRAD) % 4 == 0)
    f = lambda c: _grad_loss(c, model, s0, zs, valid, truth)
    c0, h = 1.7, 1e-3
    g = float(jax.grad(f)(jnp.asarray(c0)))
    fd = (float(f(jnp.asarray(c0 + h))) - float(f(jnp.asarray(c0 - h)))) / (2 * h)
    rel = abs(g - fd) / abs(fd)
    print(f"gradient {g:.9e}, central difference {fd:.9e}, relative error {rel:.2e}")
    assert np.isfinite(g) and rel < 1e-6


# --------------------------------------------------------------------------------------
# (e) consistency: ANEES and ANIS in the chi-square bounds, and a mistuned filter outside

B_CONS, N_CONS, EVERY = 128, 400, 5
Q_TRUE = np.array([1e-6] * 3 + [1e-4] * 3)  # (rad/s^2)^2 s, (m/s^2)^2 s
R_TRUE = np.array([2e-3] * 3 + [0.02] * 3)  # rad, m (1 sigma)


def _truth(key):
    """A tumbling free body whose twist is a random walk of intensity Q_TRUE."""
    k0, kw = jax.random.split(key)
    n0 = jax.random.normal(k0, (12,))
    T0 = _pose(
        jnp.asarray([0.2, -0.1, 0.3]) + 0.05 * n0[:3],
        jnp.asarray([10.0, -3.0, 5.0]) + 0.5 * n0[3:6],
    )
    s0 = (
        jnp.asarray([0.05, -0.08, 0.1, 0.2, 0.1, -0.1])
        + jnp.sqrt(jnp.asarray([1e-4] * 3 + [1e-2] * 3)) * n0[6:]
    )
    w = jax.random.normal(kw, (N_CONS, 6)) * jnp.sqrt(Q_TRUE * DT)

    def step(c, wk):
        T, s = c
        T = T @ lie.exp(s * DT + 0.5 * wk * DT)
        return (T, s + wk), (T, s + wk)

    return jax.lax.scan(step, (T0, s0), w)[1]


@jax.jit
def _consistency(q_scale, key):
    model = ekf.NavModel(
        _plant(jnp.float64), jnp.asarray(Q_TRUE) * q_scale, jnp.zeros(3), dynamics="free"
    )
    R = jnp.diag(jnp.asarray(R_TRUE) ** 2)
    P0 = jnp.diag(jnp.asarray([0.05**2] * 3 + [0.5**2] * 3 + [1e-4] * 3 + [1e-2] * 3 + [1e-6] * 3))
    s0 = ekf.init(
        _pose([0.2, -0.1, 0.3], [10.0, -3.0, 5.0]),
        jnp.asarray([0.05, -0.08, 0.1, 0.2, 0.1, -0.1]),
        jnp.zeros(3),
        P0,
    )

    def one(key):
        kt, km = jax.random.split(key)
        Ts, ss = _truth(kt)
        nz = jax.random.normal(km, (N_CONS, 6)) * jnp.asarray(R_TRUE)

        def step(s, inp):
            k, T, st, n = inp
            s = ekf.propagate(model, s, jnp.zeros(6), None, DT)
            s, nis = ekf.update_pose(s, T @ lie.exp(n), R, k % EVERY == EVERY - 1)
            e = ekf.error_state(s, T, st, jnp.zeros(3))
            return s, (ekf.nees(e[:12], s.P[:12, :12]), nis)

        return jax.lax.scan(step, s0, (jnp.arange(N_CONS), Ts, ss, nz))[1]

    return jax.vmap(one)(jax.random.split(key, B_CONS))


def _bounds(dof):
    return chi2.ppf([0.025, 0.975], B_CONS * dof) / B_CONS


@pytest.mark.parametrize("q_scale", [1.0, 1e-2], ids=["tuned", "q/100"])
def test_anees_and_anis_in_chi_square_bounds_and_a_mistuned_filter_outside(q_scale):
    nees, nis = map(np.asarray, _consistency(q_scale, jax.random.key(7)))
    late = slice(N_CONS // 4, None)  # after the initial transient
    anees = nees.mean(axis=0)[late]
    upd = (np.arange(N_CONS) % EVERY == EVERY - 1)[late]
    anis = nis.mean(axis=0)[late][upd]
    lo, hi = _bounds(12)
    lo6, hi6 = _bounds(6)
    inside = np.mean((anees >= lo) & (anees <= hi))
    inside_nis = np.mean((anis >= lo6) & (anis <= hi6))
    print(
        f"q x {q_scale}: ANEES mean {anees.mean():.2f} in [{lo:.2f}, {hi:.2f}] at "
        f"{inside:.0%} of samples; ANIS mean {anis.mean():.2f} in [{lo6:.2f}, {hi6:.2f}] at "
        f"{inside_nis:.0%}"
    )
    if q_scale == 1.0:
        assert inside >= 0.9 and inside_nis >= 0.9
        assert lo < anees.mean() < hi
    else:
        assert inside < 0.2 and anees.mean() > hi
