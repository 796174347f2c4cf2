"""rvdjax.studies.nn_training: the dataset of conventional-SMC rollouts and offline training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.config import ConfigError, Scenario, preset
from rvdjax.control import smc
from rvdjax.core import dynamics
from rvdjax.sim import build, closed_loop
from rvdjax.studies import nn_training

SCN = Scenario.paper()


def test_dataset_reconstruction_and_offline_training_lowers_heldout_loss():
    # one test (one worker under xdist): the dataset and training share their compiled code
    scn = SCN.with_overrides(
        ["sim.horizon=4.0", 'sim.solver="euler"', "nn.hidden=6", "nn.train_steps=300"]
    )
    ds = nn_training.collect(scn, 8, jax.random.key(11))  # same batch shape as train's: one compile
    assert ds.rho.shape == (16, 40, 6) and ds.accel.shape == (16, 40, 10, 6)
    assert list(ds.scenario) == [0] * 8 + [1] * 8
    # the dataset records every period whatever sim.save_every (the realistic preset's is 10;
    # it used to fail to reshape): the same program, the same arrays
    ds5 = nn_training.collect(scn.with_overrides(["sim.save_every=5"]), 8, jax.random.key(11))
    for name in ("rho", "rho_true", "sigma", "s", "accel", "ks1", "ks2"):
        np.testing.assert_array_equal(getattr(ds5, name), getattr(ds, name), err_msg=name)
    # the reconstructed measured rho gives back the controller's own s (twist noise off)
    gains = smc.SMCGains(*(jnp.asarray(v) for v in (0.5, 0.5, 0.5, 1.5)), None, None)
    s = smc.sliding_surface(jnp.asarray(ds.rho), jnp.asarray(ds.sigma), gains)
    np.testing.assert_allclose(s, ds.s, atol=1e-9)
    # the measurement is noisy (pose noise on), the truth is not the measurement
    assert np.std(ds.rho[:, 5:] - ds.rho_true[:, 5:]) > 0.05
    # rollouts of scenario A and B start where their configs say (true rho at t = 0)
    for i, sc in ((0, scn), (8, nn_training.scenario_b(scn))):
        rho0 = dynamics.error_twist(build.initial_state(sc).rel, build.desired_pose(sc))
        np.testing.assert_allclose(ds.rho_true[i, 0], rho0, atol=1e-12)
    # gains drawn in ks0 * spread^U(-1, 1)
    assert np.all(ds.ks1 >= 0.5 - 1e-12) and np.all(ds.ks1 <= 2.0 + 1e-12)
    assert np.std(np.log(ds.ks1)) > 0.1

    nets, rep = nn_training.train(scn, train_rollouts=6, heldout_rollouts=2, seed=3)
    e = rep["estimator"]["heldout"]
    # fresh estimator = persistence rho_e(t+1) = rho(t); training must beat it clearly
    assert e["init"] == pytest.approx(e["persistence"], rel=1e-12)
    assert e["trained"] < 0.8 * e["init"], e
    assert e["trained_vs_true"] < 0.8 * e["persistence_vs_true"], e
    c = rep["critic"]["train"]
    assert c["trained"] < c["init"], c
    assert np.isfinite(rep["gain"]["train"]["trained"])
    assert rep["dataset"]["train_samples"] == 12 * 38
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(nets))


def test_the_dataset_sees_what_the_guided_delayed_controller_saw():
    """On the flight-like preset (guidance, 0.1 s latency, pose and twist noise): the errors
    the dataset reconstructs give back the controller's own s at every sample (the errors
    of the measurement one period old, against D(t) of the plan made from the first
    measurement); a short collect runs on it."""
    scn = preset("realistic").replace(sim={"horizon": 6.0, "save_every": 1, "solver": "euler"})
    assert scn.guidance.enabled and scn.noise.latency_steps == 1 and scn.noise.twist
    sim = build.simulation(scn, warn=False)
    key = jax.random.key(4)
    tr = jax.jit(closed_loop.simulate)(sim, key)
    idx = jnp.arange(sim.n_steps)
    rho, sigma, rho_true = jax.jit(nn_training.tick_errors)(sim, tr, key, idx)
    s = smc.sliding_surface(rho, sigma, sim.params.gains)
    np.testing.assert_allclose(s, tr.s, rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.asarray(rho_true - tr.rho))) > 1.0  # D(t) is not D
    ds = nn_training.collect(scn, 2, jax.random.key(1))
    assert ds.rho.shape == (4, 6, 6) and np.all(np.isfinite(ds.rho))
    # the diagnostic restarts the plant from states rebuilt against D: refused here, by name
    with pytest.raises(ConfigError, match="guidance.enabled") as e:
        nn_training.gradient_agreement(scn, None)
    assert e.value.path == "guidance.enabled"
