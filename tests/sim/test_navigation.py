"""``[navigation]`` in the closed loop (rvdjax.sim.build.navigation, closed_loop, nav.navigator):
``filter = "ideal"`` builds no filter (today's loop, unchanged); ``"ekf"`` runs the sensors
and the EKF, and the paper scenario docks on the filter's estimate, finite in float64 and
float32; gradients through it match central differences; the boundary refuses the filter
in continuous mode."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.config import ConfigError, Scenario
from rvdjax.nav.navigator import estimation_metrics
from rvdjax.sim import build
from rvdjax.sim import setup as su
from rvdjax.sim.closed_loop import simulate

EKF = [
    'navigation.filter="ekf"',
    "navigation.camera_fov_deg=360.0",  # the paper's start is not in a camera's cone
    "navigation.camera_range=[0.0, 200.0]",  # the camera sits at the port: down to contact
    "sim.horizon=12.0",
]


def test_ideal_navigation_builds_no_filter():
    assert Scenario().navigation.filter == "ideal"
    sim = build.simulation(Scenario())
    assert sim.nav is None
    assert Scenario().with_overrides(EKF).ideal().navigation.filter == "ideal"


def test_a_camera_blind_before_docking_says_so():
    """The default camera's range starts at 0.3 m, above the 0.1 m docking threshold: the
    filter would propagate blind to contact, and building the simulation warns; a camera that
    sees down to contact does not."""
    with pytest.warns(UserWarning, match=r"camera_range starts at 0\.3 m.*blind to contact"):
        build.simulation(Scenario().with_overrides(['navigation.filter="ekf"']))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build.simulation(Scenario().with_overrides(EKF))


def test_the_filter_needs_the_sampled_loop():
    with pytest.raises(ConfigError, match=r"navigation\.filter = 'ekf' is invalid: need sim\.mode"):
        Scenario().with_overrides(EKF + ['sim.mode="continuous"'])


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_paper_scenario_docks_on_the_filter_estimate(dtype):
    scn = Scenario().with_overrides(EKF + [f'sim.dtype="{dtype}"'])
    s = su.setup(scn)
    assert s.sim.nav is not None and s.sim.nav.camera.period == 20
    ev = su.evaluate(s, jax.random.key(0))
    m = {k: np.asarray(v) for k, v in ev.metrics.items()}
    assert ev.trajectory.rho.dtype == jnp.dtype(dtype)
    assert bool(m["finite"])
    assert np.isfinite(m["docking_time"]) and m["docking_time"] < 10.0
    assert m["final_position_error"] < 0.05 and m["final_attitude_error"] < 0.01
    # what navigation did, per recorded sample, and its per-rollout summary
    rec = ev.trajectory.nav
    n = ev.trajectory.t.shape[0]
    assert rec.error.shape == rec.std.shape == (n, 15) and rec.nis.shape == (n,)
    em = {k: float(v) for k, v in estimation_metrics(rec).items()}
    assert all(np.isfinite(v) for v in em.values())
    assert em["pose_updates"] == np.sum(np.arange(n) % 20 == 0)  # 5 Hz, every record
    assert em["position_error_rms"] < 0.2 and em["velocity_error_rms"] < 0.2
    assert 1.0 < em["nees_pose_mean"] < 30.0 and 1.0 < em["nis_mean"] < 30.0


def test_gradients_through_the_filter_in_the_loop_match_central_differences():
    """A process-noise scale and a gain, through 50 periods of the loop with the filter."""
    scn = Scenario().with_overrides(EKF[:3] + ["sim.horizon=0.5", 'sim.solver="euler"'])
    sim0 = build.simulation(scn)
    key = jax.random.key(0)

    def loss(theta):
        c, k1 = theta
        sim = eqx.tree_at(
            lambda s: (s.nav.model.q_twist, s.params.gains.k1),
            sim0,
            (sim0.nav.model.q_twist * c, k1),
        )
        tr = simulate(sim, key)
        return 1e-3 * jnp.sum(tr.final_rel_position**2) + jnp.sum(tr.nav.error[:, 9:12] ** 2)

    f = jax.jit(jax.value_and_grad(loss))
    theta = jnp.asarray([1.0, 0.5])
    _, g = f(theta)
    assert np.all(np.isfinite(np.asarray(g)))
    for i, (h, tol) in enumerate([(1e-3, 1e-6), (1e-5, 1e-5)]):  # measured 1e-7, 6e-7
        e = jnp.zeros(2).at[i].set(h)
        fd = (float(f(theta + e)[0]) - float(f(theta - e)[0])) / (2 * h)
        assert abs(float(g[i]) - fd) < tol * abs(fd), (i, float(g[i]), fd)
