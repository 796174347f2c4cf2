"""Networks of the NN-tuned fixed-time SMC (paper Sec. 3.3), their offline training, checkpoints.

Three one-hidden-layer networks (sigmoid hidden layer, linear output; NOTES 11) written
functionally on plain pytrees of arrays (``{"W1", "b1", "W2", "b2"[, "Ws"]}``), so they run
inside ``jit``/``scan``/``vmap``/``grad`` with no framework overhead. All three see the same
36 features, at network tick ``t`` (every ``nn.period_steps`` control periods; ``t - 1`` is the
previous tick)::

    x(t) = [n(rho(t)), n(rho(t-1)), n(s(t)), n(s(t-1)), n(phi_s(t)), n(phi_s(t-1))],
    n(v) = asinh(v / scale)     (per component; scales: [nn] rho_scale, s_scale, phi_scale)

``rho`` is the measured error twist, ``s`` the sliding variable and ``phi_s`` the reaching-phase
control of Eq. 20 corrected (NOTES 10): ``phi_s = -ks1 sig^l1(s) - ks2 sig^l2(s)`` (units of
``s_dot``). ``asinh`` is linear for ``|v| << scale`` and logarithmic beyond, so the same
network sees the noise-level steady state (the default scales are the steady-state standard
deviations of the measured quantities under the paper's noise) and the initial transient
(``|s| ~ 300``) without saturating the optimiser. The scales are stored with the weights.

* **Gain network** ``G``: 36 -> hidden -> 12, offsets ``u = [u1; u2]`` of the reaching gains.
  Gains stay in a band around their static part ``ks0`` (positive, so the fixed-time argument
  applies with ``ks >= floor ks0``, and bounded, so the sampled reaching law stays stable)::

      ks = ks0 (floor + (cap - floor) logistic(z0 + u)),   z0 = log((1 - floor) / (cap - 1))

  which is exactly ``ks0`` at ``u = 0`` (:func:`band_gains`). The output layer starts at zero:
  an untrained gain network is the conventional SMC.
* **Estimator (actor)** ``E``: 36 -> hidden -> 6 plus a linear skip from the inputs; predicts
  ``y_e = n(rho_e(t+1))``, the next tick's measured ``rho`` in the normalised coordinates
  (``rho_e = rho_scale sinh(y_e)``). It starts as the persistence model ``rho_e(t+1) = rho(t)``.
* **Critic** ``V``: 36 -> hidden -> 1 (the paper's ``V = sum_j W_h0 Y_h,j``), trained on the TD
  error of NOTES 13, ``delta = R(t) + g V(t) - V(t-1)``, with the reward of the transition
  ``t-1 -> t``: ``R(t) = -r1 ||n(rho_e(t)) - n(rho(t))||^2 - r2 mean ||n(a_c)||^2``, the mean
  over the control periods of ``[t-1, t)`` (``a_c = I_c^-1 phi_c``, the commanded acceleration,
  normalised by ``phi_scale``; the paper's ``phi_c`` in N, N m mixes units). So ``V(x(t-1))``
  scores the control chosen at ``t - 1`` (``phi_s(t-1)`` is one of its inputs): it is the
  action value the gain network is trained against.

Cost (our reading of the paper's ambiguous ``J``): the predicted next-tick tracking error
``J(t) = 1/2 ||y_e(t+1)||^2`` (:func:`cost`), which depends on the gains through
``phi_s(t)``, an input of the estimator. ``dJ/du`` comes from ``jax.grad`` through ``E``.

Offline training (:func:`train`), as the paper does, from conventional fixed-time SMC rollouts
in two scenarios (A = the scenario's ``[initial]``, B = the ``nn.scenario_b_*`` keys), noise
on, each rollout with constant gains ``ks0 * gain_spread^U(-1, 1)`` per axis (the variation
lets the estimator and critic see the effect of the gains); held-out rollouts use other seeds:

1. estimator: Adam on ``mean ||E(x(t)) - n(rho(t+1))||^2`` (measured targets);
2. critic: Adam on the mean squared TD error ``mean (R(t) + g V(x(t)) - V(x(t-1)))^2``
   (starting from the constant ``mean R / (1 - g)``);
3. gain network: one-step policy improvement through the frozen estimator and critic,
   ``mean [J(u) - value_weight V(x_E(u)) + gain_reg/2 ||u||^2]``, ``u = G(x(t))`` and ``x_E(u)``
   the features with ``phi_s(t)`` recomputed at the gains ``band_gains(u)``.

:func:`gradient_agreement` is a diagnostic of the online update: it compares the estimator's
``dJ/dks`` with the simulator's gradient of the true next-tick error (``docs/paper.md``).

Checkpoints (:func:`save`, :func:`load`) are ``.npz`` files with a format name and version and
the network shapes; loading a file of another format, version or shape is a
:class:`CheckpointError` naming what differs.
"""

from __future__ import annotations

import functools
import io
import json
import os
import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from rvdjax import build, closed_loop, lie
from rvdjax._io import atomic_write
from rvdjax.config import NNConfig, Scenario
from rvdjax.dynamics import PlantState, RelativeState
from rvdjax.smc import reaching_law, sig

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "N_FEATURES",
    "N_GAINS",
    "CheckpointError",
    "Scales",
    "Networks",
    "scales_from_config",
    "normalise",
    "denormalise",
    "features",
    "init_mlp",
    "mlp",
    "init_networks",
    "gain_offset",
    "estimate",
    "value",
    "band_gains",
    "cost",
    "reward",
    "td_error",
    "momentum_update",
    "delta_phi_s",
    "predicted_cost",
    "scenario_b",
    "Dataset",
    "collect",
    "samples",
    "estimator_loss",
    "td_loss",
    "gain_loss",
    "train",
    "gradient_agreement",
    "save",
    "load",
]

FORMAT = "rvdjax-nn"
FORMAT_VERSION = 1
N_FEATURES = 36
N_GAINS = 12
_NETS = ("gain", "estimator", "critic")
_OUT = {"gain": N_GAINS, "estimator": 6, "critic": 1}
_SKIP = {"gain": False, "estimator": True, "critic": False}


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded (wrong format, version or shapes)."""


# ------------------------------------------------------------------------------ features


def _six(pair, dtype) -> Array:
    """``[rot, trans]`` -> ``[rot, rot, rot, trans, trans, trans]``."""
    r, t = (float(v) for v in pair)
    return jnp.asarray([r, r, r, t, t, t], dtype)


class Scales(eqx.Module):
    """Feature scales ``[6]`` each (rotational components first): ``rho`` (rad, m), ``s``
    (rad/s, m/s), ``phi`` (of ``phi_s`` and of the commanded acceleration, rad/s^2, m/s^2)."""

    rho: Array
    s: Array
    phi: Array


def scales_from_config(cfg: NNConfig, dtype=jnp.float64) -> Scales:
    """The ``[nn]`` scales as :class:`Scales`."""
    return Scales(_six(cfg.rho_scale, dtype), _six(cfg.s_scale, dtype), _six(cfg.phi_scale, dtype))


def normalise(v, scale):
    """``asinh(v / scale)``: linear below ``scale``, logarithmic above."""
    return jnp.arcsinh(v / scale)


def denormalise(y, scale):
    """Inverse of :func:`normalise`: ``scale sinh(y)``."""
    return scale * jnp.sinh(y)


def features(rho, rho_prev, s, s_prev, phi, phi_prev, scales: Scales):
    """The 36 network inputs at a tick (module doc). Each argument ``[6]`` (or ``[..., 6]``)."""
    return jnp.concatenate(
        [
            normalise(rho, scales.rho),
            normalise(rho_prev, scales.rho),
            normalise(s, scales.s),
            normalise(s_prev, scales.s),
            normalise(phi, scales.phi),
            normalise(phi_prev, scales.phi),
        ],
        axis=-1,
    )


# ----------------------------------------------------------------------------- networks


def init_mlp(key, n_in, n_hidden, n_out, dtype=jnp.float64, *, skip=False, zero_output=False):
    """Parameters of ``x -> W2 sigmoid(W1 x + b1) + b2 (+ Ws x)`` (Glorot-uniform ``W1, W2``).

    ``zero_output``: ``W2 = 0`` (the output starts at ``b2 = 0``); ``skip``: add ``Ws``
    (zeros).
    """
    k1, k2 = jax.random.split(key)
    lim1 = float(np.sqrt(6.0 / (n_in + n_hidden)))
    lim2 = float(np.sqrt(6.0 / (n_hidden + n_out)))
    p = {
        "W1": jax.random.uniform(k1, (n_in, n_hidden), dtype, -lim1, lim1),
        "b1": jnp.zeros(n_hidden, dtype),
        "W2": (
            jnp.zeros((n_hidden, n_out), dtype)
            if zero_output
            else jax.random.uniform(k2, (n_hidden, n_out), dtype, -lim2, lim2)
        ),
        "b2": jnp.zeros(n_out, dtype),
    }
    if skip:
        p["Ws"] = jnp.zeros((n_in, n_out), dtype)
    return p


def mlp(p: Mapping[str, Array], x):
    """One sigmoid hidden layer, linear output (plus the linear skip ``Ws`` if present)."""
    h = jax.nn.sigmoid(x @ p["W1"] + p["b1"])
    y = h @ p["W2"] + p["b2"]
    if "Ws" in p:
        y = y + x @ p["Ws"]
    return y


class Networks(eqx.Module):
    """Gain network, estimator (actor) and critic parameters, with the feature scales."""

    gain: dict
    estimator: dict
    critic: dict
    scales: Scales

    @property
    def hidden(self) -> int:
        return int(self.gain["W1"].shape[1])

    def astype(self, dtype) -> Networks:
        return jax.tree.map(lambda a: jnp.asarray(a, dtype), self)


def init_networks(key, hidden: int, scales: Scales, dtype=jnp.float64) -> Networks:
    """Fresh networks: the gain network outputs 0 (= the conventional SMC), the estimator is
    the persistence model ``rho_e(t+1) = rho(t)`` (skip = identity on the ``rho(t)`` block)."""
    kg, ke, kc = jax.random.split(key, 3)
    gain = init_mlp(kg, N_FEATURES, hidden, N_GAINS, dtype, zero_output=True)
    est = init_mlp(ke, N_FEATURES, hidden, 6, dtype, skip=True, zero_output=True)
    est["Ws"] = est["Ws"].at[:6, :].set(jnp.eye(6, dtype=dtype))
    critic = init_mlp(kc, N_FEATURES, hidden, 1, dtype, zero_output=True)
    return Networks(gain, est, critic, jax.tree.map(lambda a: jnp.asarray(a, dtype), scales))


def gain_offset(nets: Networks, x):
    """``u = G(x)`` ``[12]``: offsets of ``[ks1; ks2]`` in the coordinates of :func:`band_gains`."""
    return mlp(nets.gain, x)


def estimate(nets: Networks, x):
    """``y_e = E(x)`` ``[6]``: predicted ``n(rho)`` at the next tick."""
    return mlp(nets.estimator, x)


def value(nets: Networks, x):
    """``V(x)``, scalar (``[...]`` for batched ``x``)."""
    return mlp(nets.critic, x)[..., 0]


# ------------------------------------------------------------------------- scheme pieces


def band_gains(u, ks0, floor, cap):
    """``ks = ks0 (floor + (cap - floor) logistic(z0 + u))``, ``z0 = log((1-floor)/(cap-1))``.

    ``floor ks0 < ks < cap ks0`` for every ``u`` and ``ks = ks0`` at ``u = 0``.
    """
    z0 = jnp.log((1.0 - floor) / (cap - 1.0))
    return ks0 * (floor + (cap - floor) * jax.nn.sigmoid(z0 + u))


def cost(y_e):
    """``J = 1/2 ||y_e||^2``: the predicted next-tick tracking error (normalised)."""
    return 0.5 * jnp.sum(y_e * y_e, axis=-1)


def reward(y_e_prev, rho, accel, scales: Scales, r1, r2):
    """``R(t) = -r1 ||y_e(t) - n(rho(t))||^2 - r2 mean_k ||n(a_c,k)||^2`` (NOTES 13, normalised).

    The reward of the transition ``t-1 -> t``: ``y_e_prev`` is the estimator's prediction of
    tick ``t`` made at ``t - 1``, ``rho`` the measured ``rho(t)``; ``accel`` ``[..., n, 6]``:
    the commanded accelerations ``I_c^-1 phi_c`` of the ``n`` control periods of
    ``[t-1, t)``, i.e. the control chosen at ``t - 1``.
    """
    e = y_e_prev - normalise(rho, scales.rho)
    a = normalise(accel, scales.phi)
    return -r1 * jnp.sum(e * e, axis=-1) - r2 * jnp.mean(jnp.sum(a * a, axis=-1), axis=-1)


def td_error(r, v, v_prev, discount):
    """``delta = R(t) + g V(t) - V(t-1)`` (NOTES 13; the paper writes ``R + g (V(t) - V(t-1))``)."""
    return r + discount * v - v_prev


def momentum_update(grad, m1, m2, alpha, gamma):
    """The paper's online update (Sec. 3.3), elementwise:

    ``dk(t) = -alpha dJ/dk + gamma dk(t-1) + gamma (1 - gamma) dk(t-2)``.
    """
    return -alpha * grad + gamma * m1 + gamma * (1.0 - gamma) * m2


def delta_phi_s(s, s_prev, ks1, ks2, l1, l2):
    """Eq. 21 in general form (NOTES 10): ``phi_s(t) - phi_s(t-1)`` at constant gains,
    ``-ks1 [sig^l1(s_t) - sig^l1(s_t-1)] - ks2 [sig^l2(s_t) - sig^l2(s_t-1)]``.

    (The paper's form factors out one ``sign(s)``, valid only when ``s`` keeps its sign.)
    """
    return -ks1 * (sig(s, l1) - sig(s_prev, l1)) - ks2 * (sig(s, l2) - sig(s_prev, l2))


def predicted_cost(
    nets: Networks, u, rho, rho_prev, s, s_prev, phi_prev, ks0_1, ks0_2, l1, l2, floor, cap
):
    """``J(u)``: the estimator's predicted cost if the gains ``band_gains(u)`` act now.

    ``phi_s(t) = reaching_law(s(t), ks1(u), ks2(u))`` is the only input that depends on ``u``.
    """
    ks1 = band_gains(u[..., :6], ks0_1, floor, cap)
    ks2 = band_gains(u[..., 6:], ks0_2, floor, cap)
    phi = reaching_law(s, ks1, ks2, l1, l2)
    x = features(rho, rho_prev, s, s_prev, phi, phi_prev, nets.scales)
    return cost(estimate(nets, x))


# ------------------------------------------------------------------------------ dataset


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

    ``rho``: measured error twist (reconstructed exactly from the rollout's noise key);
    ``rho_true``; ``sigma``: the true relative twist; ``s``: the controller's (measured)
    sliding variable; ``accel`` ``[R, T, P, 6]``: the commanded accelerations
    ``I_c^-1 phi_c`` of the ``P`` control periods from each tick; ``ks1, ks2`` ``[R, 6]``:
    the rollout's constant gains; ``scenario`` ``[R]``: 0 = A, 1 = B; ``l1, l2``: exponents;
    ``t`` ``[T]``: tick times (s).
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


def _measured_rho(rho_true, sim: closed_loop.Simulation, key, k, t):
    """The controller's measured ``rho`` at sample ``k``: ``closed_loop.measure`` applied to a
    state whose error twist is ``rho_true`` (same key schedule ``fold_in(key, k)``)."""
    E = lie.exp(rho_true)
    D = sim.D
    h = D @ E
    rel = RelativeState(h[:3, :3], h[:3, 3], jnp.zeros(6, rho_true.dtype))
    m = closed_loop.measure(
        PlantState(sim.x0.target, rel), D, sim.noise, jax.random.fold_in(key, k), t
    )
    return m.rho


def _collect_one(sim: closed_loop.Simulation, period: int, rel0, ks1, ks2, key):
    """One conventional-SMC rollout from ``rel0`` with gains ``ks1, ks2`` -> tick samples."""
    n_ticks = sim.n_steps // period
    idx = jnp.arange(n_ticks) * period
    params = eqx.tree_at(lambda p: (p.gains.ks1, p.gains.ks2), sim.params, (ks1, ks2))
    s_i = eqx.tree_at(lambda s: (s.x0.rel, s.params), sim, (rel0, params))
    tr = closed_loop.simulate(s_i, key)
    rho_true = tr.rho[idx]
    t = tr.t[idx]
    rho_m = jax.vmap(lambda r, k, tt: _measured_rho(r, s_i, key, k, tt))(rho_true, idx, t)
    wrench = jnp.concatenate([tr.torque, tr.force], axis=-1)[: n_ticks * period]
    body = sim.params.model.chaser  # the controller's nominal chaser: a_c = I_c^-1 phi_c
    acc = jnp.concatenate(
        [jnp.linalg.solve(body.inertia, wrench[:, :3].T).T, wrench[:, 3:] / body.mass], axis=-1
    )
    return rho_m, rho_true, tr.sigma[idx], tr.s[idx], acc.reshape(n_ticks, period, 6), t


@functools.partial(jax.jit, static_argnums=(1,))
def _collect_batch(sim, period, rels, ks1, ks2, keys):
    return jax.vmap(lambda r, a, b, k: _collect_one(sim, period, r, a, b, k))(rels, ks1, ks2, keys)


def collect(scn: Scenario, n_per_scenario: int, key, *, scenarios=("A", "B")) -> Dataset:
    """Conventional fixed-time SMC rollouts of scenario A (``scn``) and B (:func:`scenario_b`).

    ``n_per_scenario`` rollouts each, noise as in ``scn``; rollout ``i`` has gains
    ``ks0 * gain_spread^U(-1, 1)`` per axis and noise key from ``key``. One jitted call.
    """
    cfg = scn.nn
    P = cfg.period_steps
    dtype = build.resolve_dtype(scn.sim.dtype)
    sim = build.simulation(scn, warn=False)
    if sim.n_steps // P < 4:
        raise ValueError(
            f"sim.horizon / sim.dt = {sim.n_steps} control periods give "
            f"{sim.n_steps // P} network ticks of nn.period_steps = {P}: need at least 4"
        )
    names = list(scenarios)
    x0s = {
        "A": build.initial_state(scn, dtype).rel,
        "B": build.initial_state(scenario_b(scn), dtype).rel,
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
    scn: Scenario,
    *,
    seed: int | None = None,
    train_steps: int | None = None,
    train_rollouts: int | None = None,
    heldout_rollouts: int | None = None,
    verbose: bool = False,
) -> tuple[Networks, dict[str, Any]]:
    """Offline training of the three networks (module doc); returns ``(networks, report)``.

    Budget and hyperparameters from ``scn.nn`` (the keyword arguments override it). The report
    holds the dataset sizes, the losses before and after training on the training and the
    held-out rollouts (estimator also against the true ``rho`` and the persistence model
    ``rho_e(t+1) = rho(t)``), the loss histories' ends and the wall times.
    """
    cfg = scn.nn
    seed = cfg.seed if seed is None else seed
    steps = cfg.train_steps if train_steps is None else train_steps
    n_train = cfg.train_rollouts if train_rollouts is None else train_rollouts
    n_held = cfg.heldout_rollouts if heldout_rollouts is None else heldout_rollouts
    dtype = build.resolve_dtype(scn.sim.dtype)
    key = jax.random.key(seed)
    k_init, k_data = jax.random.split(key)
    log = (lambda m: print(f"nn.train: {m}", flush=True)) if verbose else (lambda m: None)

    t0 = time.perf_counter()
    scales = scales_from_config(cfg, dtype)
    ds = collect(scn, n_train + n_held, k_data)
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
    crit0 = dict(nets.critic)
    crit0["b2"] = jnp.full_like(crit0["b2"], jnp.mean(rew) / jnp.maximum(1.0 - r[2], 1e-3))
    crit, h_crit = _fit(_critic_objective, crit0, (nets, smp["x"], rew, r[2]), steps, lr)
    nets = eqx.tree_at(lambda q: q.critic, nets, crit)

    # 3. gain network
    gains = build.smc_params(scn, dtype).gains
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
    scn: Scenario,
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
    median magnitudes.
    """
    P = scn.nn.period_steps
    scn1 = scn.with_overrides(["nn.gain_spread=1.0"])
    ds = collect(scn1, n_rollouts, jax.random.key(seed), scenarios=("A",))
    smp = samples(ds, nets.scales)
    sim_tick = build.simulation(
        scn1.with_overrides([f"sim.horizon={P * scn.sim.dt!r}", "sim.save_every=1"]), warn=False
    )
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
        cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
        out[name] = {
            "n": int(m.sum()),
            "sign_agreement": float(np.mean(np.sign(a) == np.sign(b))),
            "median_cosine": float(np.median(cos)),
            "correlation_per_component": [
                float(np.corrcoef(a[:, k], b[:, k])[0, 1]) for k in range(12)
            ],
            "median_abs_true": float(np.median(np.abs(a))),
            "median_abs_estimator": float(np.median(np.abs(b))),
        }
    return out


def _pct(a: np.ndarray) -> dict[str, float]:
    q = np.percentile(a, [5, 50, 95])
    return {"p5": float(q[0]), "p50": float(q[1]), "p95": float(q[2])}


# ---------------------------------------------------------------------------- checkpoints


def _arrays(nets: Networks) -> dict[str, np.ndarray]:
    out = {}
    for name in _NETS:
        for k, v in getattr(nets, name).items():
            out[f"{name}/{k}"] = np.asarray(v)
    for k in ("rho", "s", "phi"):
        out[f"scales/{k}"] = np.asarray(getattr(nets.scales, k))
    return out


def _expected_shapes(hidden: int) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for name in _NETS:
        no = _OUT[name]
        shapes.update(
            {
                f"{name}/W1": (N_FEATURES, hidden),
                f"{name}/b1": (hidden,),
                f"{name}/W2": (hidden, no),
                f"{name}/b2": (no,),
            }
        )
        if _SKIP[name]:
            shapes[f"{name}/Ws"] = (N_FEATURES, no)
    for k in ("rho", "s", "phi"):
        shapes[f"scales/{k}"] = (6,)
    return shapes


def save(path, nets: Networks, meta: Mapping[str, Any] | None = None) -> None:
    """Write ``nets`` to ``path`` (``.npz``; atomically: temp file then ``os.replace``).

    Stored: every array under ``"<network>/<name>"``, ``"scales/<name>"``, and a JSON header
    ``{"format", "version", "hidden", "shapes", "meta"}``.
    """
    arrays = _arrays(nets)
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "hidden": nets.hidden,
        "shapes": {k: list(v.shape) for k, v in arrays.items()},
        "meta": dict(meta or {}),
    }
    buf = io.BytesIO()
    np.savez(buf, __header__=np.asarray(json.dumps(header)), **arrays)
    atomic_write(path, buf.getvalue())


def load(path, *, hidden: int | None = None, dtype=jnp.float64) -> tuple[Networks, dict]:
    """Read a checkpoint written by :func:`save`; returns ``(networks, meta)``.

    Raises :class:`CheckpointError` if the file is not an rvdjax-nn checkpoint, has another
    format version, or if any array's shape differs from the one its header and ``hidden``
    (when given: the expected hidden width, e.g. ``scn.nn.hidden``) require.
    """
    path = os.fspath(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable .npz checkpoint ({exc})") from None
    with z:
        if "__header__" not in z.files:
            raise CheckpointError(f"{path}: not an {FORMAT} checkpoint (no header)")
        try:
            header = json.loads(str(z["__header__"]))
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{path}: unreadable header ({exc})") from None
        if header.get("format") != FORMAT:
            raise CheckpointError(f"{path}: format {header.get('format')!r} is not {FORMAT!r}")
        if header.get("version") != FORMAT_VERSION:
            raise CheckpointError(
                f"{path}: format version {header.get('version')!r} is not supported "
                f"(this rvdjax reads version {FORMAT_VERSION})"
            )
        h = int(header.get("hidden", -1))
        if hidden is not None and h != hidden:
            raise CheckpointError(
                f"{path}: hidden width {h} does not match the expected {hidden} (nn.hidden)"
            )
        expected = _expected_shapes(h)
        missing = sorted(set(expected) - set(z.files))
        extra = sorted(set(z.files) - set(expected) - {"__header__"})
        if missing or extra:
            raise CheckpointError(f"{path}: arrays missing {missing}, unexpected {extra}")
        for k, shp in expected.items():
            if tuple(z[k].shape) != shp:
                raise CheckpointError(
                    f"{path}: array {k} has shape {tuple(z[k].shape)}, expected {shp} "
                    f"(hidden = {h})"
                )
        arr = {k: jnp.asarray(z[k], dtype) for k in expected}
    nets = Networks(
        *(
            {k.split("/", 1)[1]: v for k, v in arr.items() if k.startswith(name + "/")}
            for name in _NETS
        ),
        Scales(arr["scales/rho"], arr["scales/s"], arr["scales/phi"]),
    )
    return nets, header.get("meta", {})
