"""rvdjax.studies.nn_training: the dataset of conventional-SMC rollouts and offline training."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.config import ConfigError, Scenario, preset
from rvdjax.control import networks, smc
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
    ks = jnp.ones(6)  # not read by the surface
    gains = smc.SMCGains(*(jnp.asarray(v) for v in (0.5, 0.5, 0.5, 1.5)), ks, ks)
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
        inspect.unwrap(nn_training.gradient_agreement)(scn, None)  # refused before nets
    assert e.value.path == "guidance.enabled"


# ------------------------------------------------------------------ the three losses


def _np_mlp(p, x):
    """One sigmoid hidden layer, linear output, optional linear skip (equations.md C11)."""
    p = jax.tree.map(np.asarray, p)
    h = 1.0 / (1.0 + np.exp(-(x @ p["hidden"]["kernel"] + p["hidden"]["bias"])))
    y = h @ p["output"]["kernel"] + p["output"]["bias"]
    return y + x @ p["skip"]["kernel"] if "skip" in p else y


def _random_nets(key, hidden=4):
    nets = networks.init_networks(key, hidden, build.nn_scales(SCN))
    leaves, tree = jax.tree.flatten((nets.gain, nets.estimator, nets.critic))
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    leaves = [0.5 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    return networks.Networks(*jax.tree.unflatten(tree, leaves), nets.scales)


def test_the_three_losses_against_numpy():
    """``estimator_loss``, ``td_loss`` (residual and semi-gradient) and ``gain_loss`` on
    random networks and samples, against NumPy written from their definitions; the
    semi-gradient's gradient against central differences with the bootstrap held fixed."""
    nets = _random_nets(jax.random.key(2))
    rng = np.random.default_rng(0)
    R, T = 2, 5
    x = rng.normal(size=(R, T, networks.N_FEATURES))
    target = rng.normal(size=(R, T, 6))
    got = float(nn_training.estimator_loss(nets.estimator, jnp.asarray(x), jnp.asarray(target)))
    assert got == pytest.approx(np.mean(np.sum((_np_mlp(nets.estimator, x) - target) ** 2, -1)),
                                rel=1e-13)  # fmt: skip

    rew, g = rng.normal(size=(R, T - 1)), 0.8
    V = lambda critic: _np_mlp(critic, x)[..., 0]
    td = lambda vn, vp: np.mean((rew + g * vn - vp) ** 2)
    v0 = V(nets.critic)
    args = (nets, jnp.asarray(x), jnp.asarray(rew), g)
    d = jax.tree.map(lambda a: rng.normal(size=a.shape), nets.critic)
    h = 1e-6
    vp = V(jax.tree.map(lambda a, b: np.asarray(a) + h * b, nets.critic, d))
    vm = V(jax.tree.map(lambda a, b: np.asarray(a) - h * b, nets.critic, d))
    fds = {  # the semi-gradient holds the bootstrap V(t) at the current critic
        False: (td(vp[:, 1:], vp[:, :-1]) - td(vm[:, 1:], vm[:, :-1])) / (2 * h),
        True: (td(v0[:, 1:], vp[:, :-1]) - td(v0[:, 1:], vm[:, :-1])) / (2 * h),
    }
    for semi, fd in fds.items():
        loss, gr = jax.value_and_grad(nn_training.td_loss)(nets.critic, *args, semi_gradient=semi)
        assert float(loss) == pytest.approx(td(v0[:, 1:], v0[:, :-1]), rel=1e-13)
        ad = sum(
            float(np.sum(np.asarray(a) * b))
            for a, b in zip(jax.tree.leaves(gr), jax.tree.leaves(d), strict=True)
        )
        assert ad == pytest.approx(fd, rel=1e-6), (semi, ad, fd)
    assert abs(fds[True] - fds[False]) > 1e-3 * abs(fds[False])  # two different gradients

    # gain_loss: u = G(x), ks = ks0 (floor + (cap - floor) logistic(z0 + u)), phi_s of the
    # new gains replaces the phi feature, J = 1/2 |E(x')|^2, mean(J - w_v V(x') + reg/2 |u|^2)
    sc = {k: np.asarray(getattr(nets.scales, k)) for k in ("rho", "s", "phi")}
    smp = {k: rng.normal(0, 0.5, (R, T, 6)) for k in ("rho", "rho_prev", "s", "s_prev",
                                                       "phi_prev")}  # fmt: skip
    smp["x"] = x
    ks0_1, ks0_2 = np.array([1.0, 2, 3, 1, 2, 3]), np.array([0.5, 1, 1.5, 2, 2.5, 3])
    floor, cap, w_v, reg, l1, l2 = 0.2, 3.0, 0.3, 0.01, 0.5, 1.5
    u = _np_mlp(nets.gain, x)
    z0 = np.log((1 - floor) / (cap - 1))
    band = lambda uu, k0: k0 * (floor + (cap - floor) / (1 + np.exp(-(z0 + uu))))
    sig = lambda v, p: np.sign(v) * np.abs(v) ** p
    phi = -band(u[..., :6], ks0_1) * sig(smp["s"], l1) - band(u[..., 6:], ks0_2) * sig(smp["s"], l2)
    n = lambda v, k: np.arcsinh(v / sc[k])
    xe = np.concatenate(
        [n(smp["rho"], "rho"), n(smp["rho_prev"], "rho"), n(smp["s"], "s"),
         n(smp["s_prev"], "s"), n(phi, "phi"), n(smp["phi_prev"], "phi")], -1
    )  # fmt: skip
    J = 0.5 * np.sum(_np_mlp(nets.estimator, xe) ** 2, -1)
    want = np.mean(J - w_v * _np_mlp(nets.critic, xe)[..., 0] + 0.5 * reg * np.sum(u * u, -1))
    got = nn_training.gain_loss(
        nets.gain, nets, {k: jnp.asarray(v) for k, v in smp.items()}, jnp.asarray(ks0_1),
        jnp.asarray(ks0_2), tuple(jnp.asarray(v) for v in (floor, cap, w_v, reg, l1, l2)),
    )  # fmt: skip
    assert float(got) == pytest.approx(want, rel=1e-12)


# a constant (zero) estimator gradient has no correlation, and a 1 s run has no tick at
# t >= 4 s: neither may warn (NumPy does, on a NaN correlation or an empty mean)
@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_gradient_agreement_reports_a_fresh_estimator_as_blind_to_the_gains():
    """A fresh estimator is the persistence model (its prediction does not depend on the
    reaching control): its dJ/dks is exactly 0 at every tick, while the simulator's gradient
    of the true next-tick error is finite and nonzero; the tick count is rollouts x
    ceil(ticks / every). A constant gradient has no correlation and an empty window no
    statistics: neither warns."""
    scn = SCN.with_overrides(["sim.horizon=1.0", 'sim.solver="euler"', "nn.hidden=3"])
    nets = networks.init_networks(jax.random.key(0), 3, build.nn_scales(scn))
    out = nn_training.gradient_agreement(scn, nets, n_rollouts=1, every=4, n_noise=1, seed=5)
    T = round(scn.sim.horizon / (scn.nn.period_steps * scn.sim.dt)) - 2  # samples' ticks
    assert out["ticks"] == -(-T // 4) and out["noise_draws"] == 1
    a = out["all"]
    assert a["n"] == out["ticks"] and a["median_abs_estimator"] == 0.0
    assert a["median_cosine"] == 0.0
    assert np.isfinite(a["median_abs_true"]) and a["median_abs_true"] > 0
    assert a["correlation_per_component"] == [None] * 12
    assert out["t>=4s"] == {"n": 0} and out["t<2s"]["n"] == a["n"]
