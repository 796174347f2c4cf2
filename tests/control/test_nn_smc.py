"""rvdjax.nn_smc: the NN-tuned SMC in the closed loop (vmap, grad, momentum state, Monte Carlo),
on the paper's scenario and wrapping the guided, saturation-aware SMC of the flight-like preset."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from rvdjax.config import Scenario, preset
from rvdjax.control import networks as nn
from rvdjax.control import nn_smc, smc
from rvdjax.sim import build, closed_loop

# short horizon and Euler steps: these tests are about the controller, not the integrator
SCN = Scenario.paper().with_overrides(["sim.horizon=0.3", 'sim.solver="euler"'])
KEYS = jax.random.split(jax.random.key(0), 2)
BATCH = jax.jit(jax.vmap(closed_loop.simulate, in_axes=(None, 0)))
SCALES = build.nn_scales(SCN)


def _random_nets(key, hidden=4, scale=1.0):
    nets = nn.init_networks(key, hidden, SCALES)
    leaves, tree = jax.tree.flatten((nets.gain, nets.estimator, nets.critic))
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    leaves = [scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    return nn.Networks(*jax.tree.unflatten(tree, leaves), nets.scales)


def _with(sim, **kw):
    """The simulation with NNSMCParams fields replaced."""
    names = tuple(kw)
    return eqx.tree_at(
        lambda s: tuple(getattr(s.params, n) for n in names), sim, tuple(kw.values())
    )


def _loss(params, sim):
    """Mean final ``|rho|^2`` (plus a little delta-V) over a vmapped batch; aux: the batch."""
    sim = eqx.tree_at(lambda s: s.params, sim, params)
    tr = jax.vmap(closed_loop.simulate, in_axes=(None, 0))(sim, KEYS)
    return jnp.mean(jnp.sum(tr.final_rho**2, axis=-1)) + 1e-4 * jnp.mean(tr.delta_v), tr


def _nn_sim(nets):
    return build.simulation(SCN, *build.controller(SCN, "nn_smc", nets=nets), warn=False)


# one compiled function serves every NN-SMC rollout of this file (same structure)
_VG = jax.jit(jax.value_and_grad(_loss, has_aux=True))


def test_untrained_nn_smc_is_the_conventional_smc():
    # fresh networks: gain offsets 0 and a persistence estimator whose prediction does not
    # depend on the gains, so dJ/du = 0 and the online update stays 0 even with alpha > 0
    ref = BATCH(build.simulation(SCN, warn=False), KEYS)
    nets = nn.init_networks(jax.random.key(1), 4, SCALES)
    sim = _with(_nn_sim(nets), alpha=jnp.asarray(3.0))
    tr = BATCH(sim, KEYS)
    for k in ("rho", "force", "torque", "s", "rel_position", "ks1", "ks2"):
        np.testing.assert_allclose(getattr(tr, k), getattr(ref, k), rtol=1e-9, atol=1e-9)
    assert not np.allclose(tr.force[0], tr.force[1])  # vmap over noise keys


_CALL = jax.jit(lambda c, m, s, p: c(m, s, p), static_argnums=0)


def _J(nets, rho, rp, s, sp, pp, g, floor, cap, u):
    args = (rho, rp, s, sp, pp, g.ks1, g.ks2, g.l1, g.l2, floor, cap)
    return float(nn.predicted_cost(nets, jnp.asarray(u), *args))


def test_momentum_state_follows_the_paper_update_with_fd_gradients():
    nets = _random_nets(jax.random.key(3), scale=0.7)
    ctrl, params = build.controller(SCN, "nn_smc", nets=nets)
    ctrl = nn_smc.NNSMC(period=1, online=True)
    params = eqx.tree_at(lambda p: (p.alpha, p.gamma), params, (jnp.asarray(0.8), jnp.asarray(0.4)))
    x0 = build.initial_state(SCN)
    g = params.smc.gains
    floor, cap = params.gain_floor, params.gain_cap
    state = ctrl.init(params, jnp.float64)
    key = jax.random.key(4)
    m1 = m2 = np.zeros(12)
    prev = None
    ks_prev = (np.asarray(g.ks1), np.asarray(g.ks2))
    for step in range(3):
        k = jax.random.fold_in(key, step)
        rho = 0.5 * jax.random.normal(k, (6,))
        sigma = 0.2 * jax.random.normal(jax.random.fold_in(k, 1), (6,))
        meas = smc.Measurement(
            jnp.asarray(0.01 * step), rho, x0.rel.__class__(x0.rel.R, x0.rel.p, sigma), x0.target
        )
        force, torque, state = _CALL(ctrl, meas, state, params)
        # oracle, from the nn primitives and finite differences
        s = smc.sliding_surface(rho, sigma, g)
        phi_prior = smc.reaching_law(s, *map(jnp.asarray, ks_prev), g.l1, g.l2)
        rp, sp, pp = (rho, s, phi_prior) if prev is None else prev
        u_net = nn.gain_offset(nets, nn.features(rho, rp, s, sp, phi_prior, pp, SCALES))
        prior = np.asarray(u_net) + 0.4 * m1 + 0.4 * 0.6 * m2
        J = functools.partial(_J, nets, rho, rp, s, sp, pp, g, floor, cap)
        h = 1e-5
        grad = np.array([(J(prior + h * e) - J(prior - h * e)) / (2 * h) for e in np.eye(12)])
        m = -0.8 * grad + 0.4 * m1 + 0.4 * 0.6 * m2
        np.testing.assert_allclose(state.m1, m, rtol=1e-6, atol=1e-9)
        ks1 = nn.band_gains(u_net[:6] + m[:6], g.ks1, floor, cap)
        ks2 = nn.band_gains(u_net[6:] + m[6:], g.ks2, floor, cap)
        np.testing.assert_allclose(state.ks1, ks1, rtol=1e-6)
        np.testing.assert_allclose(state.ks2, ks2, rtol=1e-6)
        # the control is the fixed-time SMC law with these gains
        f_ref, t_ref, _ = smc.FixedTimeSMC().law(meas, params.smc, state.ks1, state.ks2)
        np.testing.assert_allclose(force, f_ref, rtol=1e-12)
        np.testing.assert_allclose(torque, t_ref, rtol=1e-12)
        assert int(state.k) == step + 1
        phi = smc.reaching_law(s, state.ks1, state.ks2, g.l1, g.l2)
        prev = (rho, s, phi)
        ks_prev = (np.asarray(state.ks1), np.asarray(state.ks2))
        m1, m2 = m, m1
    assert np.max(np.abs(m1)) > 1e-4  # the online update did something


def test_by_name_in_montecarlo_runs_vmapped():
    from rvdjax.studies import montecarlo

    nets = _random_nets(jax.random.key(6), scale=0.5)
    assert build.CONTROLLERS["nn_smc"] is nn_smc.NNSMC
    scn = SCN.with_overrides(["dispersion.trajectory=false"])
    res = montecarlo.run_montecarlo(
        scn, 3, seed=1, chunk_size=3, controller="nn_smc", nets=nets, quiet=True, progress=False
    )
    assert res.controller == "nn_smc"
    for k in ("final_position_error", "final_attitude_error", "delta_v", "force_chattering"):
        v = np.asarray(res.metrics[k])
        assert v.shape == (3,) and np.all(np.isfinite(v)), k
    # the rollouts differ (each has its own dispersion draw and noise)
    assert np.unique(np.asarray(res.metrics["delta_v"])).size == 3


# ------------------------------------------ the flight-like preset: the guided SMC wrapped

# 3 s (30 periods, 3 network ticks) of the realistic preset: guided, saturation-aware SMC,
# noisy navigation with latency, PWM thrusters and wheels; every sample recorded
REAL = preset("realistic").replace(sim={"horizon": 3.0, "save_every": 1, "solver": "euler"})
REAL_SCALES = build.nn_scales(REAL)


def test_zero_offset_nn_smc_on_the_realistic_preset_is_its_guided_saturation_aware_smc():
    nets = nn.init_networks(jax.random.key(1), 4, REAL_SCALES)  # zero gain offsets
    ctrl, params = build.controller(REAL, "nn_smc", nets=nets, online=False)
    smc_ctrl, smc_params = build.controller(REAL, "smc")
    assert ctrl.smc == smc_ctrl and smc_ctrl.guided and smc_ctrl.saturation_aware
    ref = BATCH(build.simulation(REAL, smc_ctrl, smc_params, warn=False), KEYS)
    tr = BATCH(build.simulation(REAL, ctrl, params, warn=False), KEYS)
    for k in ("force", "torque", "s", "s_true", "ks1", "ks2", "rho"):
        np.testing.assert_allclose(getattr(tr, k), getattr(ref, k), rtol=1e-12, atol=1e-12)
    # not trivially equal: the reaching term is cut by the limits, the rollouts differ
    assert np.max(np.abs(np.asarray(ref.torque))) == pytest.approx(REAL.controller.torque_limit)
    assert not np.allclose(tr.force[0], tr.force[1])


def test_guided_nn_smc_features_and_estimator_see_the_errors_against_the_reference():
    nets = _random_nets(jax.random.key(5), scale=0.7)
    ctrl, params = build.controller(REAL, "nn_smc", nets=nets, online=False)
    x0 = build.initial_state(REAL)
    meas = closed_loop.measure(
        x0, build.desired_pose(REAL), build.noise(REAL), KEYS[0], jnp.asarray(0.0)
    )
    state0 = ctrl.init(params, jnp.float64)
    force, torque, state = _CALL(ctrl, meas, state0, params)
    # oracle: the guided SMC's plan and errors, the networks on them (first tick: t-1 = t)
    plan = ctrl.smc.plan(meas, state0, params.smc)
    rho, sigma_e, _ = ctrl.smc.errors(meas, params.smc, plan)
    assert float(jnp.max(jnp.abs(rho - meas.rho))) > 1.0  # D(t) is far from D at t = 0
    g = params.smc.gains
    s = smc.sliding_surface(rho, sigma_e, g)
    phi0 = smc.reaching_law(s, g.ks1, g.ks2, g.l1, g.l2)
    u = nn.gain_offset(nets, nn.features(rho, rho, s, s, phi0, phi0, nets.scales))
    ks1 = nn.band_gains(u[:6], g.ks1, params.gain_floor, params.gain_cap)
    ks2 = nn.band_gains(u[6:], g.ks2, params.gain_floor, params.gain_cap)
    phi = smc.reaching_law(s, ks1, ks2, g.l1, g.l2)
    y_e = nn.estimate(nets, nn.features(rho, rho, s, s, phi, phi0, nets.scales))
    for got, want in ((state.u, u), (state.ks1, ks1), (state.ks2, ks2), (state.s, s),
                      (state.rho_prev, rho), (state.y_e, y_e)):  # fmt: skip
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    assert bool(state.planned) and not bool(state0.planned)
    jax.tree.map(np.testing.assert_array_equal, state.plan, plan)
    np.testing.assert_allclose(ctrl.surface(meas, state, params), s, rtol=1e-12, atol=1e-14)
    f_ref, t_ref, _ = ctrl.smc.law(meas, params.smc, ks1, ks2, plan)
    np.testing.assert_allclose(force, f_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(torque, t_ref, rtol=1e-12, atol=1e-14)


def test_vmapped_closed_loop_gains_in_band_and_grad_finite_matching_fd():
    """The online NN-SMC wrapping the guided, saturation-aware SMC of the flight-like preset
    with smooth actuators (the tuning surrogate: a pulse's quantisation has no gradient):
    gains in the band and held between ticks; the gradient finite, reaching the networks,
    and matching central differences in ``alpha`` and along a random direction of the gain
    network's weights. One test (one worker): the value-and-grad compile is the expensive
    part; the unguided NN-SMC's gradient is checked the same way in tests/studies/test_tune.py."""
    scn = REAL.replace(actuators={"smooth": True, "pwm": False})
    nets = _random_nets(jax.random.key(7), scale=1.0)
    ctrl, params = build.controller(scn, "nn_smc", nets=nets, online=True)
    assert ctrl.smc.guided and ctrl.smc.saturation_aware and ctrl.smc.smooth
    sim = _with(build.simulation(scn, ctrl, params, warn=False), alpha=jnp.asarray(2.0))
    (val, tr), g = _VG(sim.params, sim)

    # forward: gains in the band, held between ticks, changed by the networks
    assert tr.ks1.shape == (2, sim.n_steps, 6)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tr))
    ks0 = np.asarray(scn.controller.ks1)
    f, c = scn.nn.gain_floor, scn.nn.gain_cap
    off_tick = np.arange(sim.n_steps) % scn.nn.period_steps != 0
    for k in (tr.ks1, tr.ks2):
        k = np.asarray(k)
        assert np.all(k >= f * ks0) and np.all(k <= c * ks0)
        np.testing.assert_array_equal(k[:, off_tick], k[:, np.flatnonzero(off_tick) - 1])
        assert np.max(np.abs(k - ks0)) > 1e-3
    assert not np.allclose(tr.force[0], tr.force[1])

    # gradient: finite everywhere, reaches the networks, matches central differences
    assert np.isfinite(float(val))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
    assert abs(float(g.alpha)) > 0
    assert float(jnp.max(jnp.abs(g.nets.estimator["hidden"]["kernel"]))) > 0  # online update
    # The objective's slope in alpha is small (~1e-3): a step of 1e-5 leaves the difference
    # to the rollout's rounding (measured: central differences of 1e-3, 1e-4, 1e-5, 3e-6 are
    # 2e-6, 2e-5, 6e-5, 4e-4 from the gradient), 1e-3 to truncation.
    h_alpha = 1e-3
    fwd_a = lambda a: float(_VG(_with(sim, alpha=jnp.asarray(a)).params, sim)[0][0])
    fd = (fwd_a(2.0 + h_alpha) - fwd_a(2.0 - h_alpha)) / (2 * h_alpha)
    assert float(g.alpha) == pytest.approx(fd, rel=1e-4, abs=1e-10)
    h = 1e-5
    flat, unravel = ravel_pytree(sim.params.nets.gain)
    gf = np.asarray(ravel_pytree(g.nets.gain)[0])
    assert np.count_nonzero(gf) > 0.5 * gf.size
    v = np.random.default_rng(0).standard_normal(gf.shape[0])

    def fwd(w):
        return float(_VG(eqx.tree_at(lambda p: p.nets.gain, sim.params, unravel(w)), sim)[0][0])

    fd = (fwd(flat + h * v) - fwd(flat - h * v)) / (2 * h)
    assert gf @ v == pytest.approx(fd, rel=1e-4, abs=1e-10)
