"""Tests of rvdjax.sim.setup: compiles follow structure, not values; the provenance hash; the
one set of rollout metrics; the auto engine.

Oracle of "compiles nothing": JAX's own count of XLA backend compiles (a ``jax.monitoring``
listener on the backend-compile event), not a timer.
"""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax import montecarlo, tune
from rvdjax.config import ConfigError, Scenario
from rvdjax.control.nn_smc import NNSMC
from rvdjax.sim import devices
from rvdjax.sim.setup import Setup, as_setup, evaluate, rollout_metrics, setup
from rvdjax.studies import nn_training

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"

# short enough to compile and run in seconds; noise, disturbance and dispersions on
SCN = Scenario.paper().with_overrides(
    ["sim.horizon=0.05", 'sim.solver="euler"', "tune.horizon=0", "tune.validate_every=1"]
)


@contextlib.contextmanager
def compiles():
    """Yields a list that counts the XLA backend compiles made inside the block."""
    seen: list[str] = []

    def listener(event, duration, **kw):
        if event == COMPILE_EVENT:
            seen.append(kw.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def test_a_sweep_that_changes_only_values_compiles_nothing():
    """A second sweep of the same scenario with another docking threshold and another pose
    dispersion reuses every compiled function; the results do change."""
    a = SCN.with_overrides(["criteria.dock_position=0.1"])
    b = SCN.with_overrides(
        ["criteria.dock_position=0.3", "dispersion.pose_std=[0.1, 0.1, 0.1, 0.6, 0.6, 0.6]"]
    )
    kw = dict(seed=3, chunk_size=4, quiet=True, progress=False, engine="vmap")
    with compiles() as first:
        ra = montecarlo.run_montecarlo(a, 4, **kw)
    assert first, "the listener saw no compile: the event name changed?"
    with compiles() as second:
        rb = montecarlo.run_montecarlo(b, 4, **kw)
    assert second == []
    assert not np.array_equal(ra.metrics["draw_pose_xi"], rb.metrics["draw_pose_xi"])
    ratio = np.array([0.1, 0.1, 0.1, 0.6, 0.6, 0.6]) / np.array(a.dispersion.pose_std)
    np.testing.assert_allclose(
        rb.metrics["draw_pose_xi"], ratio * ra.metrics["draw_pose_xi"], rtol=1e-12
    )  # same keys, the new magnitudes


def test_tuning_evaluations_at_other_gains_compile_nothing():
    problem = tune.make_problem(SCN, "gains", record_every=1, checkpoint=False)
    theta = tune.initial_theta(problem)
    other = jax.tree.map(lambda x: x + 0.1, theta)
    tune.evaluate(problem, theta, 0, 2)
    with compiles() as seen:
        ev = tune.evaluate(problem, other, 0, 2)
    assert seen == []
    assert np.all(np.isfinite(ev["objective"]))


def test_provenance_follows_the_values_and_traceable_drops_the_host_fields():
    s = setup(SCN)
    assert setup(SCN).provenance == s.provenance
    t = setup(SCN.with_overrides(["criteria.dock_position=0.3"]))
    assert t.provenance != s.provenance and t.fingerprint == s.fingerprint
    tr = s.traceable()
    assert tr.scenario is None and tr.provenance == "" and tr.controller == "smc"
    # the traceable setups of the two scenarios have one structure: one compile for both
    assert jax.tree.structure(tr) == jax.tree.structure(t.traceable())
    assert isinstance(tr, Setup) and s.horizon == pytest.approx(0.05)


def test_studies_take_a_setup_or_a_scenario():
    s = setup(SCN)
    assert as_setup(s) is s
    assert as_setup(SCN).provenance == s.provenance  # a scenario is set up at once
    with pytest.raises(ConfigError, match="setup's own"):
        as_setup(s, "nn_smc")  # a setup's controller is its own
    with pytest.raises(ConfigError, match="conventional SMC"):
        nn_training.collect(setup(SCN, (NNSMC(), None)), 2, jax.random.key(0))


def test_rollout_metrics_are_the_metrics_of_the_trajectory():
    """settling_time is the later of the two settling times; the final errors are the
    trajectory's; the reach band enters reach_time."""
    s = setup(SCN.with_overrides(["criteria.reach_band=0.5"]))
    ev = jax.device_get(evaluate(s, jax.random.key(0)))
    m, tr = ev.metrics, ev.trajectory
    assert m["settling_time"] == max(m["position_settling_time"], m["attitude_settling_time"])
    np.testing.assert_array_equal(m["final_rho"], tr.final_rho)
    np.testing.assert_array_equal(m["final_sigma"], tr.final.rel.sigma)
    assert m["final_position_error"] == pytest.approx(np.linalg.norm(tr.final_rel_position))
    wide = rollout_metrics(jax.tree.map(jnp.asarray, tr), s.criteria, jnp.full(6, 1e9))
    assert float(wide["reach_time"]) == 0.0  # everything is inside an infinite band


def test_auto_engine_picks_batch_last_for_large_cpu_batches():
    cpu = jax.devices("cpu")
    assert devices.choose_engine("auto", 4096, cpu)[0] == "batch_last"
    assert devices.choose_engine("auto", devices.AUTO_MIN_BATCH - 1, cpu)[0] == "vmap"
    assert devices.choose_engine("vmap", 4096, cpu) == ("vmap", "as asked")
    with pytest.raises(devices.DeviceError, match="engine = 'fast' is invalid"):
        devices.choose_engine("fast", 8, cpu)
