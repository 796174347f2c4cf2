"""Offline training of the NN-tuned SMC's networks (paper Sec. 3.3) and a diagnostic of its
online update.

The networks themselves are ``rvdjax.control.networks``. As the paper does, they are trained
from conventional fixed-time SMC rollouts in two scenarios (A = the scenario's ``[initial]``,
B = the ``nn.scenario_b_*`` keys), noise on, each rollout with constant gains
``ks0 * gain_spread^U(-1, 1)`` per axis (the variation lets the estimator and critic see the
effect of the gains); held-out rollouts use other seeds (:func:`train`). The samples are
the errors the controller itself used (:func:`tick_errors`): on a guided scenario (the
flight-like preset) those against the moving reference ``D(t)``, which the NN-SMC's networks
see there too, and with the measurement latency's delay:

1. estimator: Adam on ``mean ||E(x(t)) - n(rho(t+1))||^2`` (measured targets);
2. critic: Adam on the mean squared TD error ``mean (R(t) + g V(x(t)) - V(x(t-1)))^2``
   (starting from the constant ``mean R / (1 - g)``);
3. gain network: one-step policy improvement through the frozen estimator and critic,
   ``mean [J(u) - value_weight V(x_E(u)) + gain_reg/2 ||u||^2]``, ``u = G(x(t))`` and ``x_E(u)``
   the features with ``phi_s(t)`` recomputed at the gains ``band_gains(u)``.

:func:`gradient_agreement` is a diagnostic of the online update: it compares the estimator's
``dJ/dks`` with the simulator's gradient of the true next-tick error (``docs/paper.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from rvdjax.config import ConfigError, Scenario
from rvdjax.control.base import Measurement
from rvdjax.control.networks import (
    Networks,
    Scales,
    band_gains,
    cost,
    denormalise,
    estimate,
    features,
    gain_offset,
    init_networks,
    mlp,
    normalise,
    reward,
    td_error,
    value,
)
from rvdjax.control.smc import FixedTimeSMC, reaching_law
from rvdjax.core import lie
from rvdjax.core.dynamics import PlantState, RelativeState
from rvdjax.sim import build, closed_loop
from rvdjax.sim.setup import Setup, as_setup, setup

__all__ = [
    "scenario_b",
    "tick_errors",
    "Dataset",
    "collect",
    "samples",
    "estimator_loss",
    "td_loss",
    "gain_loss",
    "train",
    "gradient_agreement",
]


def scenario_b(scn: Scenario) -> Scenario:
    """The second training scenario: ``scn`` with ``[initial]`` from ``nn.scenario_b_*``."""
    c = scn.nn
    return scn.replace(
        initial={
            "position": c.scenario_b_position,
            "velocity": c.scenario_b_velocity,
            "attitude_error_rotvec_deg": c.scenario_b_attitude_error_rotvec_deg,
            "omega_rel": c.scenario_b_omega_rel,
        }
    )


class Dataset(NamedTuple):
    """Conventional-SMC rollouts sampled at the network ticks (``[R, T, ...]``, ``T`` ticks).

    ``rho``: the error twist the controller used (:func:`tick_errors`: measured, reconstructed
    exactly from the rollout's noise key, the latency's delay included; against ``D(t)`` when
    guided); ``rho_true``: the same error of the true state; ``sigma``: the true relative
    twist; ``s``: the controller's (measured) sliding variable; ``accel`` ``[R, T, P, 6]``:
    the commanded accelerations ``I_c^-1 phi_c`` of the ``P`` control periods from each
    tick; ``ks1, ks2`` ``[R, 6]``: the rollout's constant gains; ``scenario`` ``[R]``: 0 = A,
    1 = B; ``l1, l2``: exponents; ``t`` ``[T]``: tick times (s).
    """

    rho: np.ndarray
    rho_true: np.ndarray
    sigma: np.ndarray
    s: np.ndarray
    accel: np.ndarray
    ks1: np.ndarray
    ks2: np.ndarray
    scenario: np.ndarray
    l1: float
    l2: float
    t: np.ndarray

    def concat(self, other: Dataset) -> Dataset:
        cat = lambda a, b: np.concatenate([a, b], axis=0)
        return self._replace(**{k: cat(getattr(self, k), getattr(other, k)) for k in _PER_ROLLOUT})


_PER_ROLLOUT = ("rho", "rho_true", "sigma", "s", "accel", "ks1", "ks2", "scenario")


def tick_errors(sim: closed_loop.Simulation, tr: closed_loop.Trajectory, key, idx):
    """What the ``FixedTimeSMC`` of ``sim`` saw at samples ``idx`` of its rollout ``tr`` (recorded
    every period, noise key ``key``): ``(rho, sigma, rho_true)`` ``[len(idx), 6]``.

    ``rho``, ``sigma``: the errors its law used (``Controller.errors``: against ``D``, or
    against ``D(t)`` of the transfer planned at the first sample when guided) of the
    measurement it used, ``closed_loop.measure`` of the true state ``latency`` samples
    earlier (the first one before that), with the rollout's key schedule ``fold_in(key, k)``;
    ``rho_true``: the same errors of the true state at the sample. So ``sliding_surface(rho,
    sigma)`` is the controller's own ``s`` (tested)."""
    ctrl, params = sim.controller, sim.params
    dtype = tr.rho.dtype

    def state(k):
        h = sim.D @ lie.exp(tr.rho[k])
        return PlantState(sim.x0.target, RelativeState(h[:3, :3], h[:3, 3], tr.sigma[k]))

    def measured(k):
        k_key = jax.random.fold_in(key, k)
        return closed_loop.measure(state(k), sim.D, sim.noise, k_key, tr.t[k])

    plan = ctrl.plan(measured(0), ctrl.init(params, dtype), params) if ctrl.guided else None

    def one(k):
        rho, sigma, _ = ctrl.errors(measured(jnp.maximum(k - sim.noise.latency, 0)), params, plan)
        x = state(k)
        truth = Measurement(tr.t[k], tr.rho[k], x.rel, x.target)
        return rho, sigma, ctrl.errors(truth, params, plan)[0]

    return jax.vmap(one)(idx)


def _collect_one(sim: closed_loop.Simulation, period: int, rel0, ks1, ks2, key):
    """One conventional-SMC rollout from ``rel0`` with gains ``ks1, ks2`` -> tick samples."""
    n_ticks = sim.n_steps // period
    idx = jnp.arange(n_ticks) * period
    params = eqx.tree_at(lambda p: (p.gains.ks1, p.gains.ks2), sim.params, (ks1, ks2))
    s_i = eqx.tree_at(lambda s: (s.x0.rel, s.params), sim, (rel0, params))
    tr = closed_loop.simulate(s_i, key)
    rho_m, _, rho_true = tick_errors(s_i, tr, key, idx)
    t = tr.t[idx]
    wrench = jnp.concatenate([tr.torque, tr.force], axis=-1)[: n_ticks * period]
    body = sim.params.model.chaser  # the controller's nominal chaser: a_c = I_c^-1 phi_c
    acc = jnp.concatenate(
        [jnp.linalg.solve(body.inertia, wrench[:, :3].T).T, wrench[:, 3:] / body.mass], axis=-1
    )
    return rho_m, rho_true, tr.sigma[idx], tr.s[idx], acc.reshape(n_ticks, period, 6), t


@functools.partial(jax.jit, static_argnums=(1,))
def _collect_batch(sim, period, rels, ks1, ks2, keys):
    return jax.vmap(lambda r, a, b, k: _collect_one(sim, period, r, a, b, k))(rels, ks1, ks2, keys)


def _smc_setup(x: Scenario | Setup) -> Setup:
    """The conventional SMC's setup of ``x`` (a scenario, or a setup of that controller)."""
    s = as_setup(x)
    if not isinstance(s.sim.controller, FixedTimeSMC):
        raise ConfigError(f"need a setup of the conventional SMC ('smc'), not {s.controller!r}")
    return s


def collect(scn: Scenario | Setup, n_per_scenario: int, key, *, scenarios=("A", "B")) -> Dataset:
    """Conventional fixed-time SMC rollouts of scenario A (``scn``, or its ``"smc"`` setup)
    and B (:func:`scenario_b`).

    ``n_per_scenario`` rollouts each, noise as in ``scn``; rollout ``i`` has gains
    ``ks0 * gain_spread^U(-1, 1)`` per axis and noise key from ``key``. One jitted call.
    """
    s = _smc_setup(scn)
    scn = s.scenario
    cfg = scn.nn
    P = cfg.period_steps
    dtype = s.dtype
    # every period recorded (the ticks and the periods between them), whatever sim.save_every
    sim = dataclasses.replace(s.sim, save_every=1)
    if sim.n_steps // P < 4:
        raise ValueError(
            f"sim.horizon / sim.dt = {sim.n_steps} control periods give "
            f"{sim.n_steps // P} network ticks of nn.period_steps = {P}: need at least 4"
        )
    names = list(scenarios)
    x0s = {
        "A": sim.x0.rel,
        "B": setup(scenario_b(scn)).sim.x0.rel,
    }
    R = n_per_scenario * len(names)
    rels = jax.tree.map(
        lambda *a: jnp.stack(a), *[x0s[n] for n in names for _ in range(n_per_scenario)]
    )
    k_gain, k_noise = jax.random.split(key)
    logs = jnp.log(cfg.gain_spread) * jax.random.uniform(k_gain, (R, 12), dtype, -1.0, 1.0)
    g = sim.params.gains
    ks1 = g.ks1 * jnp.exp(logs[:, :6])
    ks2 = g.ks2 * jnp.exp(logs[:, 6:])
    keys = jax.random.split(k_noise, R)
    rho_m, rho_t, sigma, s, acc, t = _collect_batch(sim, P, rels, ks1, ks2, keys)
    return Dataset(
        rho=np.asarray(rho_m),
        rho_true=np.asarray(rho_t),
        sigma=np.asarray(sigma),
        s=np.asarray(s),
        accel=np.asarray(acc),
        ks1=np.asarray(ks1),
        ks2=np.asarray(ks2),
        scenario=np.repeat(np.arange(len(names)), n_per_scenario),
        l1=float(scn.controller.l1),
        l2=float(scn.controller.l2),
        t=np.asarray(t[0]),
    )


def samples(ds: Dataset, scales: Scales) -> dict[str, Array]:
    """Per-rollout training arrays from a dataset (``[R, T - 2, ...]``), tick ``j = 1 .. T-2``:

    ``rho, rho_prev, s, s_prev, phi, phi_prev`` (raw; ``phi`` at the rollout's gains), ``x``
    (features), ``target`` / ``target_true`` = ``n(rho)`` measured / true at tick ``j + 1``,
    ``accel``: the commanded accelerations of the ``P`` control periods from tick ``j``.
    """
    rho = jnp.asarray(ds.rho)
    s = jnp.asarray(ds.s)
    ks1 = jnp.asarray(ds.ks1)[:, None, :]
    ks2 = jnp.asarray(ds.ks2)[:, None, :]
    phi = reaching_law(s, ks1, ks2, ds.l1, ds.l2)
    out = {
        "rho": rho[:, 1:-1],
        "rho_prev": rho[:, :-2],
        "s": s[:, 1:-1],
        "s_prev": s[:, :-2],
        "phi": phi[:, 1:-1],
        "phi_prev": phi[:, :-2],
        "target": normalise(rho[:, 2:], scales.rho),
        "target_true": normalise(jnp.asarray(ds.rho_true)[:, 2:], scales.rho),
        "accel": jnp.asarray(ds.accel)[:, 1:-1],
    }
    out["x"] = features(
        out["rho"], out["rho_prev"], out["s"], out["s_prev"], out["phi"], out["phi_prev"], scales
    )
    return out


# ----------------------------------------------------------------------------- losses


def estimator_loss(est: dict, x, target):
    """``mean ||E(x) - target||^2`` over samples (sum over the 6 components)."""
    e = mlp(est, x) - target
    return jnp.mean(jnp.sum(e * e, axis=-1))


def _rewards(nets: Networks, smp, r1, r2):
    """``R`` of the transitions ``x[:, i] -> x[:, i+1]`` ``[R, T-3]``."""
    y = estimate(nets, smp["x"][:, :-1])
    rho_next = denormalise(smp["target"][:, :-1], nets.scales.rho)
    return reward(y, rho_next, smp["accel"][:, :-1], nets.scales, r1, r2)


def td_loss(critic: dict, nets: Networks, x, rewards, discount, *, semi_gradient=False):
    """``mean delta^2`` over the transitions ``x[:, i] -> x[:, i+1]`` of each rollout.

    Minimised as is (the residual gradient: the critic "minimises the TD error"); with
    ``semi_gradient`` the bootstrap ``V(t)`` is held fixed (TD(0)).
    """
    n = eqx.tree_at(lambda q: q.critic, nets, critic)
    v = value(n, x)
    v_next = jax.lax.stop_gradient(v[:, 1:]) if semi_gradient else v[:, 1:]
    d = td_error(rewards, v_next, v[:, :-1], discount)
    return jnp.mean(d * d)


def gain_loss(gain: dict, nets: Networks, smp, ks0_1, ks0_2, cfg_arrays):
    """Offline objective of the gain network (module doc, step 3), mean over samples."""
    floor, cap, w_v, reg, l1, l2 = cfg_arrays
    n = eqx.tree_at(lambda q: q.gain, nets, gain)
    u = gain_offset(n, smp["x"])
    ks1 = band_gains(u[..., :6], ks0_1, floor, cap)
    ks2 = band_gains(u[..., 6:], ks0_2, floor, cap)
    phi = reaching_law(smp["s"], ks1, ks2, l1, l2)
    xe = features(
        smp["rho"], smp["rho_prev"], smp["s"], smp["s_prev"], phi, smp["phi_prev"], n.scales
    )
    J = cost(estimate(n, xe))
    V = value(n, xe)
    return jnp.mean(J - w_v * V + 0.5 * reg * jnp.sum(u * u, axis=-1))


def _est_objective(p, data):
    x, y = data
    return estimator_loss(p, x, y)


def _critic_objective(p, data):
    nets, x, rew, g = data
    return td_loss(p, nets, x, rew, g)


def _gain_objective(p, data):
    nets, smp, ks0_1, ks0_2, carr = data
    return gain_loss(p, nets, smp, ks0_1, ks0_2, carr)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _fit(objective, p0, data, steps: int, lr):
    """Full-batch Adam on ``objective(p, data)`` for ``steps`` steps in one ``lax.scan``.

    Returns ``(params, loss history [steps])``; compiled once per objective and shapes.
    """
    opt = optax.adam(lr)

    def step(carry, _):
        p, st = carry
        loss, g = jax.value_and_grad(objective)(p, data)
        upd, st = opt.update(g, st, p)
        return (optax.apply_updates(p, upd), st), loss

    (p, _), hist = jax.lax.scan(step, (p0, opt.init(p0)), None, length=steps)
    return p, hist


@jax.jit
def _evaluate(nets0, nets, crit0, sets, carr, ks0, r):
    """Every loss of the training report for each set of samples, in one compiled call."""
    return tuple(_evaluate_one(nets0, nets, crit0, smp, carr, ks0, r) for smp in sets)


def _evaluate_one(nets0, nets, crit0, smp, carr, ks0, r):
    scales = nets.scales
    xs, ys, yt = _flat(smp["x"]), _flat(smp["target"]), _flat(smp["target_true"])
    persist = normalise(_flat(smp["rho"]), scales.rho)
    rew = _rewards(nets, smp, r[0], r[1])
    u = gain_offset(nets, xs)
    return {
        "estimator": {
            "init": estimator_loss(nets0.estimator, xs, ys),
            "trained": estimator_loss(nets.estimator, xs, ys),
            "persistence": jnp.mean(jnp.sum((persist - ys) ** 2, -1)),
            "trained_vs_true": estimator_loss(nets.estimator, xs, yt),
            "persistence_vs_true": jnp.mean(jnp.sum((persist - yt) ** 2, -1)),
        },
        "critic": {
            "init": td_loss(crit0, nets, smp["x"], rew, r[2]),
            "trained": td_loss(nets.critic, nets, smp["x"], rew, r[2]),
            "mean_reward": jnp.mean(rew),
        },
        "gain": {
            "init": gain_loss(nets0.gain, nets, smp, ks0[0], ks0[1], carr),
            "trained": gain_loss(nets.gain, nets, smp, ks0[0], ks0[1], carr),
        },
        "ks1_over_ks0": band_gains(u[:, :6], ks0[0], carr[0], carr[1]) / ks0[0],
        "ks2_over_ks0": band_gains(u[:, 6:], ks0[1], carr[0], carr[1]) / ks0[1],
    }


# ------------------------------------------------------------------------------ training


def _flat(a):
    return a.reshape((-1,) + a.shape[2:])


def train(
    scn: Scenario | Setup,
    *,
    seed: int | None = None,
    train_steps: int | None = None,
    train_rollouts: int | None = None,
    heldout_rollouts: int | None = None,
    verbose: bool = False,
) -> tuple[Networks, dict[str, Any]]:
    """Offline training of the three networks (module doc) on ``scn`` (a scenario, or its
    ``"smc"`` setup); returns ``(networks, report)``.

    Budget and hyperparameters from ``scn.nn`` (the keyword arguments override it). The report
    holds the dataset sizes, the losses before and after training on the training and the
    held-out rollouts (estimator also against the true ``rho`` and the persistence model
    ``rho_e(t+1) = rho(t)``), the loss histories' ends and the wall times.
    """
    s = _smc_setup(scn)
    scn = s.scenario
    cfg = scn.nn
    seed = cfg.seed if seed is None else seed
    steps = cfg.train_steps if train_steps is None else train_steps
    n_train = cfg.train_rollouts if train_rollouts is None else train_rollouts
    n_held = cfg.heldout_rollouts if heldout_rollouts is None else heldout_rollouts
    dtype = s.dtype
    key = jax.random.key(seed)
    k_init, k_data = jax.random.split(key)
    log = (lambda m: print(f"nn.train: {m}", flush=True)) if verbose else (lambda m: None)

    t0 = time.perf_counter()
    scales = build.nn_scales(scn, dtype)
    ds = collect(s, n_train + n_held, k_data)
    # rollouts [0, n) are scenario A, [n, 2n) scenario B: split each into train / held-out
    n = n_train + n_held
    tr_idx = np.r_[0:n_train, n : n + n_train]
    ho_idx = np.r_[n_train:n, n + n_train : 2 * n]
    smp_all = samples(ds, scales)
    smp = jax.tree.map(lambda a: a[tr_idx], smp_all)
    hold = jax.tree.map(lambda a: a[ho_idx], smp_all)
    t_data = time.perf_counter() - t0
    log(
        f"dataset: {len(tr_idx)} + {len(ho_idx)} rollouts x {smp['x'].shape[1]} ticks "
        f"({t_data:.1f} s)"
    )

    nets0 = init_networks(k_init, cfg.hidden, scales, dtype)
    c = lambda v: jnp.asarray(v, dtype)
    lr = c(cfg.learning_rate)

    # 1. estimator
    x, y = _flat(smp["x"]), _flat(smp["target"])
    est, h_est = _fit(_est_objective, nets0.estimator, (x, y), steps, lr)
    nets = eqx.tree_at(lambda q: q.estimator, nets0, est)

    # 2. critic (rewards from the trained estimator), from the constant mean R / (1 - g)
    r = (c(cfg.r1), c(cfg.r2), c(cfg.discount))
    rew = _rewards(nets, smp, r[0], r[1])
    out = nets.critic["output"]
    bias = jnp.full_like(out["bias"], jnp.mean(rew) / jnp.maximum(1.0 - r[2], 1e-3))
    crit0 = {**nets.critic, "output": {**out, "bias": bias}}
    crit, h_crit = _fit(_critic_objective, crit0, (nets, smp["x"], rew, r[2]), steps, lr)
    nets = eqx.tree_at(lambda q: q.critic, nets, crit)

    # 3. gain network
    gains = s.sim.params.gains
    ks0 = (gains.ks1, gains.ks2)
    carr = tuple(
        c(v) for v in (cfg.gain_floor, cfg.gain_cap, cfg.value_weight, cfg.gain_reg, ds.l1, ds.l2)
    )
    gain, h_gain = _fit(_gain_objective, nets.gain, (nets, smp, *ks0, carr), steps, lr)
    nets_final = eqx.tree_at(lambda q: q.gain, nets, gain)
    ev_t, ev_h = jax.device_get(_evaluate(nets0, nets_final, crit0, (smp, hold), carr, ks0, r))
    t_train = time.perf_counter() - t0 - t_data
    fl = lambda d: {k: float(v) for k, v in d.items()}
    report = {
        "dataset": {
            "scenarios": ["A (scenario [initial])", "B (nn.scenario_b_*)"],
            "train_rollouts_per_scenario": n_train,
            "heldout_rollouts_per_scenario": n_held,
            "ticks_per_rollout": int(smp["x"].shape[1]),
            "tick_period_s": float(scn.sim.dt * cfg.period_steps),
            "train_samples": int(x.shape[0]),
            "heldout_samples": int(_flat(hold["x"]).shape[0]),
        },
        "budget": {
            "train_steps": steps,
            "learning_rate": cfg.learning_rate,
            "hidden": cfg.hidden,
            "seed": seed,
        },
        "estimator": {"train": fl(ev_t["estimator"]), "heldout": fl(ev_h["estimator"])},
        "critic": {"train": fl(ev_t["critic"]), "heldout": fl(ev_h["critic"])},
        "gain": {
            "train": fl(ev_t["gain"]),
            "heldout": fl(ev_h["gain"]),
            "heldout_ks1_over_ks0": _pct(ev_h["ks1_over_ks0"]),
            "heldout_ks2_over_ks0": _pct(ev_h["ks2_over_ks0"]),
        },
        "history_last": {
            "estimator": float(h_est[-1]),
            "critic": float(h_crit[-1]),
            "gain": float(h_gain[-1]),
        },
        "time_s": {"data": t_data, "train": t_train},
    }
    e = report["estimator"]["heldout"]
    log(
        f"estimator held-out loss {e['init']:.4g} (init = persistence) -> {e['trained']:.4g}; "
        f"critic TD {report['critic']['heldout']['init']:.4g} -> "
        f"{report['critic']['heldout']['trained']:.4g} ({t_train:.1f} s)"
    )
    return nets_final, report


def _next_tick_rho(sim_tick, ks, rho_true, sigma_true, key):
    """The true ``rho`` one tick after a state with error twist ``rho_true`` and twist
    ``sigma_true``, under the conventional SMC with constant gains ``ks = [ks1; ks2]``."""
    h = sim_tick.D @ lie.exp(rho_true)
    rel = RelativeState(h[:3, :3], h[:3, 3], sigma_true)
    params = eqx.tree_at(lambda p: (p.gains.ks1, p.gains.ks2), sim_tick.params, (ks[:6], ks[6:]))
    sim = eqx.tree_at(lambda s: (s.x0.rel, s.params), sim_tick, (rel, params))
    return closed_loop.simulate(sim, key).final_rho


@functools.partial(jax.jit, static_argnums=(5,))
def _true_grads(sim_tick, ks, rho_true, sigma_true, keys, n_noise, scale):
    def one(r, sg, kk):
        def J(k, key):
            y = normalise(_next_tick_rho(sim_tick, k, r, sg, key), scale)
            return 0.5 * jnp.sum(y * y)

        return jnp.mean(jax.vmap(lambda key: jax.grad(J)(ks, key))(kk[:n_noise]), axis=0)

    return jax.vmap(one)(rho_true, sigma_true, keys)


def gradient_agreement(
    scn: Scenario | Setup,
    nets: Networks,
    *,
    n_rollouts: int = 4,
    every: int = 3,
    n_noise: int = 8,
    seed: int = 999,
) -> dict[str, Any]:
    """Does the estimator know the effect of the gains? (a diagnostic of the online update)

    At the ticks of ``n_rollouts`` conventional-SMC rollouts of scenario A (gains ``ks0``),
    compares the estimator's ``dJ/dks`` (``J`` of :func:`predicted_cost`, as the online
    update uses it) with the simulator's gradient of the true next-tick error
    ``1/2 ||n(rho_true(t + tick))||^2`` (``jax.grad`` through the closed loop from the true
    state, mean over ``n_noise`` noise realisations). Returns, for all ticks, the transient
    ``t < 2 s`` and ``t >= 4 s``: the share of the 12 components with the same sign, the
    median cosine similarity per tick, the per-component correlation and both gradients'
    median magnitudes. Unguided, undelayed scenarios only (it restarts the plant from states
    rebuilt from the errors against ``D``).
    """
    scn = _smc_setup(scn).scenario
    if scn.guidance.enabled or scn.noise.latency_steps:
        raise ConfigError(
            "gradient_agreement rebuilds states from the errors against the fixed docked "
            "configuration D: it takes guidance.enabled = false and noise.latency_steps = 0",
            "guidance.enabled" if scn.guidance.enabled else "noise.latency_steps",
        )
    P = scn.nn.period_steps
    scn1 = scn.with_overrides(["nn.gain_spread=1.0"])
    ds = collect(scn1, n_rollouts, jax.random.key(seed), scenarios=("A",))
    smp = samples(ds, nets.scales)
    sim_tick = setup(
        scn1.with_overrides([f"sim.horizon={P * scn.sim.dt!r}", "sim.save_every=1"])
    ).sim
    g = sim_tick.params.gains
    ks0 = jnp.concatenate([g.ks1, g.ks2])
    R, T = smp["x"].shape[:2]
    rr, ii = (a.ravel() for a in np.meshgrid(np.arange(R), np.arange(0, T, every), indexing="ij"))
    keys = jax.random.split(jax.random.key(seed + 1), rr.size * n_noise).reshape(rr.size, n_noise)
    gt = _true_grads(
        sim_tick,
        ks0,
        jnp.asarray(ds.rho_true)[rr, ii + 1],
        jnp.asarray(ds.sigma)[rr, ii + 1],
        keys,
        n_noise,
        nets.scales.rho,
    )

    def est_J(ks, rho, rho_p, s, s_p, phi_p):
        phi = reaching_law(s, ks[:6], ks[6:], g.l1, g.l2)
        return cost(estimate(nets, features(rho, rho_p, s, s_p, phi, phi_p, nets.scales)))

    pick = lambda k: smp[k][rr, ii]
    ge = jax.vmap(jax.grad(est_J), in_axes=(None, 0, 0, 0, 0, 0))(
        ks0, pick("rho"), pick("rho_prev"), pick("s"), pick("s_prev"), pick("phi_prev")
    )
    gt, ge = np.asarray(gt), np.asarray(ge)
    t = ds.t[ii + 1]
    out = {"ticks": int(rr.size), "tick_period_s": P * scn.sim.dt, "noise_draws": n_noise}
    for name, m in (("all", t >= 0), ("t<2s", t < 2.0), ("t>=4s", t >= 4.0)):
        a, b = gt[m], ge[m]
        if not m.any():  # a horizon that ends before the window
            out[name] = {"n": 0}
            continue
        cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
        out[name] = {
            "n": int(m.sum()),
            "sign_agreement": float(np.mean(np.sign(a) == np.sign(b))),
            "median_cosine": float(np.median(cos)),
            # None where either gradient is constant over the window (no correlation)
            "correlation_per_component": [
                float(np.corrcoef(a[:, k], b[:, k])[0, 1])
                if np.ptp(a[:, k]) > 0 and np.ptp(b[:, k]) > 0
                else None
                for k in range(12)
            ],
            "median_abs_true": float(np.median(np.abs(a))),
            "median_abs_estimator": float(np.median(np.abs(b))),
        }
    return out


def _pct(a: np.ndarray) -> dict[str, float]:
    q = np.percentile(a, [5, 50, 95])
    return {"p5": float(q[0]), "p50": float(q[1]), "p95": float(q[2])}
