"""Tests of the benchmarks' reference model (``benchmarks/reference.py``, loaded the way
``rvdjax bench`` loads it) against the library: two independent implementations of one model.

* The NumPy baseline's right-hand side (absolute ECI coordinates, written independently)
  agrees with the closed loop's vector field; the relative acceleration is recovered from
  the absolute derivatives with the kinematics of equations.md C3-C4, not with the library's
  cancellation-free form.
* On a short float64 horizon, the ``solve_ivp`` loop and the NumPy RK4 batch fed the same
  noise draws reproduce ``closed_loop.simulate`` (records, final state, integrals), so the
  speed comparison is between two implementations of the same closed loop.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax import bench, closed_loop, dynamics, lie
from rvdjax.bench.baselines import load_reference

ref, _why = load_reference()
assert ref is not None, _why  # the tests run from a source checkout

HORIZON = 0.3  # s: 30 control periods
KEYS = jax.random.split(jax.random.key(7), 2)

_SIMULATE = jax.jit(jax.vmap(closed_loop.simulate, in_axes=(None, 0)))
_DYNAMICS = jax.jit(jax.vmap(closed_loop._dynamics, in_axes=(None, 0, None, 0)))


@pytest.fixture(scope="module")
def sim64():
    return bench.simulation(bench.workload("float64", horizon=HORIZON))


# ------------------------------------------------------------------------------------------
# right-hand side
# ------------------------------------------------------------------------------------------


def _perturbed_states(sim, n, seed=0):
    """``n`` plant states: the initial one with its relative pose and twist perturbed."""
    rng = np.random.default_rng(seed)
    x0 = sim.x0
    Rs, ps, sigmas = [], [], []
    for _ in range(n):
        xi = np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 20.0, 3)])
        E = np.asarray(lie.from_rotation_translation(x0.rel.R, x0.rel.p)) @ np.asarray(
            lie.exp(jnp.asarray(xi))
        )
        Rs.append(E[:3, :3])
        ps.append(E[:3, 3])
        sigmas.append(np.asarray(x0.rel.sigma) + rng.normal(0, [0.02] * 3 + [0.5] * 3))
    stack = lambda a: jnp.asarray(np.stack(a))
    target = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), x0.target)
    rel = jax.vmap(dynamics.RelativeState)(stack(Rs), stack(ps), stack(sigmas))  # batched
    u = rng.normal(0, 1.0, (n, 6)) * np.array([0.3, 0.3, 0.3, 5.0, 5.0, 5.0])
    return dynamics.PlantState(target, rel), u


def _sigma_dot_from_absolute(y, ydot):
    """``d/dt sigma`` of ``sigma = xi_c - Ad_{h^-1} xi_t`` from absolute derivatives.

    ``d/dt xi = [w_dot; v_b x w + R^T a]`` for a body twist ``xi = [w; R^T v]``, and
    ``d/dt Ad_{h^-1} xi_t = Ad_{h^-1} xi_t_dot - ad_sigma Ad_{h^-1} xi_t`` (equations.md C3).
    """
    rt, vt, Rt, wt, rc, vc, Rc, wc = ref.unpack(y)
    _, at, _, wt_dot, _, ac, _, wc_dot = ref.unpack(ydot)
    Rh = Rt.T @ Rc
    ph = Rt.T @ (rc - rt)
    vbt, vbc = Rt.T @ vt, Rc.T @ vc
    xi_c_dot = np.concatenate([wc_dot, np.cross(vbc, wc) + Rc.T @ ac])
    xi_t = np.concatenate([wt, vbt])
    xi_t_dot = np.concatenate([wt_dot, np.cross(vbt, wt) + Rt.T @ at])
    # Ad_{h^-1} = [[R^T, 0], [-R^T S(p), R^T]], ad_xi = [[S(w), 0], [S(v), S(w)]]
    # (equations.md, Conventions), in NumPy
    z = np.zeros((3, 3))
    A = np.block([[Rh.T, z], [-Rh.T @ _S(ph), Rh.T]])
    a_xi_t = A @ xi_t
    sigma = np.concatenate([wc, vbc]) - a_xi_t
    ad_sigma = np.block([[_S(sigma[:3]), z], [_S(sigma[3:]), _S(sigma[:3])]])
    return xi_c_dot + ad_sigma @ a_xi_t - A @ xi_t_dot


def _S(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def test_numpy_rhs_matches_closed_loop_vector_field(sim64):
    """Target and relative accelerations agree at perturbed states, with control and
    disturbance (t = 1.3 s). Tolerance 1e-9 m/s^2: float64 rounding of the ~1e2 m/s^2 terms
    that cancel in the absolute form is ~1e-13, and the smallest modelled effect (the J2 part
    of the differential gravity at tens of metres) is ~1e-7 m/s^2."""
    n = 6
    xs, u = _perturbed_states(sim64, n)
    t = 1.3
    _, v_dot, wt_dot, sigma_dot = _DYNAMICS(sim64, xs, jnp.asarray(t), jnp.asarray(u))
    m = ref.numpy_model(sim64)
    for i in range(n):
        xi = jax.tree.map(lambda a, i=i: a[i], xs)
        y = ref.absolute_state(xi)
        ydot = ref.plant_rhs(t, y, u[i], m)
        np.testing.assert_allclose(ydot[3:6], np.asarray(v_dot[i]), rtol=1e-13, atol=0)
        np.testing.assert_allclose(ydot[15:18], np.asarray(wt_dot[i]), rtol=1e-12, atol=1e-20)
        np.testing.assert_allclose(
            _sigma_dot_from_absolute(y, ydot), np.asarray(sigma_dot[i]), rtol=0, atol=1e-9
        )
    # the check has teeth: the gravity-gradient torque on the chaser alone is visible
    from dataclasses import replace

    y = ref.absolute_state(jax.tree.map(lambda a: a[0], xs))
    no_gg = ref.plant_rhs(t, y, u[0], replace(m, gravity_gradient=False))
    diff = _sigma_dot_from_absolute(y, no_gg) - np.asarray(sigma_dot[0])
    assert np.max(np.abs(diff[:3])) > 1e3 * 1e-9


# ------------------------------------------------------------------------------------------
# closed loop on a short horizon
# ------------------------------------------------------------------------------------------


def test_baselines_reproduce_closed_loop_with_same_noise(sim64):
    """Same noise draws -> the same rollout. Differences are integration error (tsit5 and
    RK4 at dt = 0.01 s, local error ~1e-12) plus ECI rounding of float64 positions
    (ulp(|r_t|) ~ 1e-9 m per period): tolerances 2e-8 m, 1e-10 rad, 1e-9 of the peak
    force and torque. A wrong noise draw would change the force at O(1)."""
    tr = _SIMULATE(sim64, KEYS)
    m = ref.numpy_model(sim64)
    y0 = ref.initial_absolute(sim64)
    noise = np.stack([ref.pose_noise_jax(sim64, k) for k in KEYS])
    assert noise.shape == (2, m.n_steps, 6) and m.n_steps == 30
    rk4 = ref.numpy_rk4_batch(m, np.stack([y0, y0]), noise)
    for i in range(2):
        sp = ref.scipy_rollout(m, y0, noise[i], rtol=1e-12, atol=1e-12)
        for out in (sp, {k: v[i] for k, v in rk4.items()}):
            want = {k: np.asarray(getattr(tr, k)[i]) for k in ("force", "torque")}
            for k in ("force", "torque"):
                scale = np.max(np.abs(want[k]))
                np.testing.assert_allclose(out[k], want[k], rtol=0, atol=1e-9 * scale)
            np.testing.assert_allclose(
                out["rel_position"], np.asarray(tr.rel_position[i]), rtol=0, atol=2e-8
            )
            np.testing.assert_allclose(
                out["attitude_error"], np.asarray(tr.attitude_error[i]), rtol=0, atol=1e-10
            )
            np.testing.assert_allclose(
                out["final_rel_position"], np.asarray(tr.final_rel_position[i]), atol=2e-8
            )
            np.testing.assert_allclose(out["delta_v"], float(tr.delta_v[i]), rtol=1e-9)
            np.testing.assert_allclose(
                out["torque_impulse"], float(tr.torque_impulse[i]), rtol=1e-9
            )
    # different keys really are different rollouts (the noise is on)
    assert np.max(np.abs(np.asarray(tr.force[0] - tr.force[1]))) > 1e-3 * np.max(
        np.abs(np.asarray(tr.force))
    )
