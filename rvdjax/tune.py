"""Differentiable tuning of the controller through whole noisy closed-loop trajectories.

``jax.grad`` through entire Monte Carlo batches of closed-loop rollouts tunes either the
static gains of the fixed-time SMC or the gain network of the NN-tuned SMC (``rvdjax.nn_smc``)
with optax, against a gradient-free baseline (CMA-ES or random search, written here in
``jax.numpy``) spending the same number of rollouts::

    from rvdjax import config, tune
    scn = config.Scenario.paper()
    res = tune.run(scn, what="gains", out="runs/tune")        # or method="cmaes"
    res.metrics["validation_objective_initial"], res.metrics["validation_objective_final"]

or ``rvdjax tune [--config F] [--set sec.key=value ...] [--what gains|network]
[--method gradient|cmaes|random] [--steps N] [--quick] --out DIR``.

Parameters. Static gains are tuned in free coordinates (:func:`gains_to_free`,
:func:`free_to_gains`) in which every value is valid: ``k1, k2, ks1, ks2 = exp(.)``,
``l1 = sigmoid(.)`` in (0, 1), ``l2 = 1 + exp(.)`` > 1 (the free values are clipped to
+-30, +-15 in float32, so the constraints hold strictly in floating point too). The network
(``--what network``) is the gain network ``G`` of the NN-tuned SMC, whose output goes through
``rvdjax.nn.band_gains`` (so its gains stay in ``floor ks0 < ks < cap ks0``); its static gains,
estimator and critic are kept.

Objective (:func:`objective_terms`, weights in ``[tune]``). Rollout ``i`` of a Monte Carlo
batch is exactly rollout ``i`` of ``rvdjax.montecarlo`` with the same seed (the same
``[dispersion]`` draws and measurement-noise key, ``montecarlo.make_draws``); per rollout::

    J = w_p int |port error| dt + w_a int angle(E) dt + w_dv delta_v + w_ti torque_impulse
        + w_ch chattering + w_lim int sum_i [max(0, |F_i|/F_lim - 1) + max(0, |M_i|/M_lim - 1)] dt

The error integrals use the trapezoidal rule on the recorded samples (and the final state),
the limit excess the rectangle rule; ``delta_v``, ``torque_impulse`` and ``chattering`` are
the closed loop's full-rate integrals (chattering over the fixed window after the default
gains' reaching-time bound, for every candidate alike). Validation and test record every
control period (exact quadrature at ``dt``); training records every ``tune.record_every``
periods (1 by default). The batch objective is the mean of ``J``; a rollout with a
non-finite value makes it non-finite (the step is skipped, see below).

Gradients with bounded memory. The tuning rollouts run with ``Simulation.checkpoint``
(``jax.checkpoint`` on each control period and on each block of ``record_every`` periods):
reverse mode stores one carry and one record per block plus the carries of the block being
differentiated, ``~ n_steps / record_every + record_every`` instead of every step's solver
residuals (measured on the CPU, float64: 0.37 instead of 7.4 KB per rollout and control
period at ``record_every = 1``, still linear in the horizon; ``record_every = 0`` picks the
divisor of ``n_steps`` nearest its square root: memory ~ sqrt(n_steps), 8.4 MB for 256
rollouts of 2000 periods, at the price of sampling the training objective's integrals every
~sqrt(n_steps) periods, which over-weights the initial force spike in the limit term).
``tune.horizon`` truncates the training horizon (validation and test always use
``sim.horizon``).

Gradient tuning (``method="gradient"``). Adam with ``clip_by_global_norm`` on the batch
objective divided by the initial validation objective (scale-free learning rate and clip),
and a non-finite batch (a diverged rollout) skips the step (counted; the run stops after
``MAX_NONFINITE`` in a row, the best validated iterate is kept). Step
``j`` uses the fresh Monte Carlo rollouts ``j*batch ... (j+1)*batch - 1`` of
``tune.seed``. Every ``validate_every`` steps the iterate is scored on the held-out
validation set (``tune.validation_rollouts`` rollouts of ``tune.validation_seed``, full
horizon); the best validated iterate is returned; early stopping after ``patience``
validations without a relative improvement of ``min_delta``. A tqdm bar shows the loss.

Baselines (``method="cmaes"`` / ``"random"``), same objective and seeds, equal rollout
budget: generation ``g`` scores ``population`` candidates, all on the same ``batch``
rollouts ``g*batch ...`` of ``tune.seed`` (common random numbers), so ``steps // population``
generations spend the ``steps * batch`` rollouts of gradient tuning. CMA-ES: the standard
(mu/mu_w, lambda) algorithm with rank-one and rank-mu covariance updates and cumulative
step-size adaptation (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016). Random
search: a (1 + lambda) search around the incumbent (re-scored on every batch) with the 1/5
success rule. Validation and selection as for gradient tuning (the CMA-ES mean / incumbent).

Checkpoints. ``out/checkpoint.npz`` (every ``checkpoint_every`` steps, atomically) holds the
iterate, the optimizer state, the best validated iterate, the counters and the history, and a
fingerprint of everything that defines the run (the scenario outside ``[tune]``, the
``[tune]`` keys that change the iterates of this method, what, method, initial parameters;
not e.g. ``tune.steps``, so a finished run can be extended). A rerun with the same arguments
resumes and continues exactly as an uninterrupted run would (the draws depend on the step
index only); a checkpoint of another run in ``out`` is an error.

Outputs (``out``): ``metrics.json`` (``validation_objective_initial`` / ``_final`` with their
standard errors, the paired per-rollout improvement, the same on the test set
``tune.test_seed``, the objective's terms, budget, timings and the history), ``params.json``,
``tuned.toml`` (the scenario with the tuned ``[controller]`` gains, for ``--what gains``) or
``networks.npz`` (``rvdjax.nn.save``, for ``--what network``), ``learning_curve.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from rvdjax import build, closed_loop, lie, montecarlo
from rvdjax import metrics as _metrics
from rvdjax._io import atomic_write, atomic_write_json, json_value
from rvdjax.config import ConfigError, DispersionConfig, NNConfig, Scenario, TuneConfig
from rvdjax.dynamics import RelativeState
from rvdjax.smc import FixedTimeSMC, SMCGains

__all__ = [
    "TuneError",
    "TERMS",
    "METHODS",
    "free_bound",
    "gains_to_free",
    "free_to_gains",
    "auto_record_every",
    "Problem",
    "make_problem",
    "initial_theta",
    "controller_params",
    "objective_terms",
    "batch_objective",
    "loss_and_grad",
    "population_objective",
    "evaluate",
    "CMAState",
    "cma_init",
    "cma_ask",
    "cma_tell",
    "TuneResult",
    "run",
    "quick_overrides",
    "tuned_scenario",
    "register_cli",
    "run_cli",
    "main",
]

#: Objective terms, in the order of the weight vector.
TERMS = ("position", "attitude", "delta_v", "torque_impulse", "chattering", "limit")
METHODS = ("gradient", "cmaes", "random")
#: Gradient tuning stops after this many consecutive non-finite batches.
MAX_NONFINITE = 10
FORMAT = "rvdjax-tune"
FORMAT_VERSION = 1
_GAIN_NAMES = ("k1", "k2", "l1", "l2", "ks1", "ks2")


class TuneError(RuntimeError):
    """A tuning run that cannot go on as asked (e.g. a checkpoint of another run)."""


# ------------------------------------------------------------------------ parameters


def free_bound(dtype) -> float:
    """Free coordinates are clipped to ``+-free_bound``: 30 (float64), 15 (float32), so
    ``exp``, ``sigmoid`` and ``1 + exp`` keep their constraints strictly in that dtype."""
    return 15.0 if jnp.dtype(dtype) == jnp.float32 else 30.0


def gains_to_free(gains: SMCGains) -> dict:
    """Free coordinates of valid gains (inverse of :func:`free_to_gains`)."""
    f = lambda x: jnp.asarray(x)
    return {
        "k1": jnp.log(f(gains.k1)),
        "k2": jnp.log(f(gains.k2)),
        "l1": jnp.log(f(gains.l1)) - jnp.log1p(-f(gains.l1)),
        "l2": jnp.log(f(gains.l2) - 1.0),
        "ks1": jnp.log(f(gains.ks1)),
        "ks2": jnp.log(f(gains.ks2)),
    }


def free_to_gains(theta: Mapping[str, Any]) -> SMCGains:
    """Gains from free coordinates: ``k1, k2, ks1, ks2 = exp``, ``l1 = sigmoid``, ``l2 = 1 +
    exp`` (so ``k, ks > 0`` and ``0 < l1 < 1 < l2`` for every input)."""
    dtype = jnp.result_type(theta["k1"])
    c = free_bound(dtype)
    cl = lambda x: jnp.clip(x, -c, c)
    return SMCGains(
        jnp.exp(cl(theta["k1"])),
        jnp.exp(cl(theta["k2"])),
        jax.nn.sigmoid(cl(theta["l1"])),
        1.0 + jnp.exp(cl(theta["l2"])),
        jnp.exp(cl(theta["ks1"])),
        jnp.exp(cl(theta["ks2"])),
    )


def auto_record_every(n_steps: int) -> int:
    """The divisor of ``n_steps`` nearest ``sqrt(n_steps)`` (the smaller one on a tie)."""
    root = math.sqrt(n_steps)
    divisors = [d for d in range(1, n_steps + 1) if n_steps % d == 0]
    return min(divisors, key=lambda d: (abs(d - root), d))


# --------------------------------------------------------------------------- problem


class Problem(eqx.Module):
    """One tuning objective: a base rollout plus how parameters enter it (a pytree).

    ``sim``: the nominal simulation (horizon, ``save_every = record_every``, ``checkpoint``)
    with the controller's initial parameters; ``weights`` ``[6]`` (:data:`TERMS`);
    ``limits`` ``[2]``: force and torque limit of the excess penalty. Static: ``scn`` (the
    resolved scenario of this horizon; its ``[dispersion]`` gives the draws) and ``what``.
    """

    sim: closed_loop.Simulation
    weights: jax.Array
    limits: jax.Array
    scn: Scenario = eqx.field(static=True)
    what: str = eqx.field(static=True)


def _nn_modules():
    from rvdjax import nn, nn_smc

    return nn, nn_smc


def make_problem(
    scn: Scenario,
    what: str | None = None,
    nets=None,
    *,
    horizon: float | None = None,
    record_every: int | None = None,
    checkpoint: bool | None = None,
) -> Problem:
    """The tuning objective of ``scn`` (weights, limits and defaults from ``scn.tune``).

    ``what``: ``"gains"`` or ``"network"`` (then ``nets``, ``rvdjax.nn.Networks``, are the
    NN-tuned SMC's networks). ``horizon`` (s; default ``sim.horizon``), ``record_every``
    (default ``tune.record_every``; 0 = :func:`auto_record_every`) and ``checkpoint``
    (default ``tune.checkpoint``).
    """
    t: TuneConfig = scn.tune
    what = t.what if what is None else what
    if what not in ("gains", "network"):
        raise ConfigError(f"what = {what!r} is invalid: need 'gains' or 'network'")
    horizon = scn.sim.horizon if horizon is None else float(horizon)
    record_every = t.record_every if record_every is None else int(record_every)
    checkpoint = t.checkpoint if checkpoint is None else bool(checkpoint)
    n = max(1, math.ceil(horizon / scn.sim.dt - 1e-9))
    k = auto_record_every(n) if record_every == 0 else record_every
    # the static scenario of the problem: what the rollouts depend on only (the [tune]
    # values are arrays of the problem; [nn] matters to the network only), so that runs
    # differing in budget or weights share one compiled function
    scn_h = scn.replace(
        sim={"horizon": max(horizon, scn.sim.dt), "save_every": k}, tune=TuneConfig()
    )
    if what == "gains":
        scn_h = scn_h.replace(nn=NNConfig())
    dflt = DispersionConfig()
    scn_h = scn_h.replace(
        dispersion={"trajectory": dflt.trajectory, "trajectory_every": dflt.trajectory_every}
    )
    dtype = build.resolve_dtype(scn.sim.dtype)
    if what == "gains":
        ctrl, params = FixedTimeSMC(), build.smc_params(scn_h, dtype)
    else:
        if nets is None:
            raise TuneError("what = 'network' needs the NN-tuned SMC's networks (nets)")
        _, nn_smc = _nn_modules()
        ctrl, params = nn_smc.make(scn_h, nets, dtype)
    sim = build.simulation(scn_h, ctrl, params, warn=False)
    sim = dataclasses.replace(sim, checkpoint=checkpoint)
    c = lambda x: jnp.asarray(np.asarray(x, dtype=float), dtype)
    weights = c(
        [
            t.weight_position,
            t.weight_attitude,
            t.weight_delta_v,
            t.weight_torque_impulse,
            t.weight_chattering,
            t.weight_limit,
        ]
    )
    return Problem(sim, weights, c([t.force_limit, t.torque_limit]), scn_h, what)


def initial_theta(problem: Problem):
    """The free parameters of the problem's initial controller."""
    if problem.what == "gains":
        return gains_to_free(problem.sim.params.gains)
    return dict(problem.sim.params.nets.gain)


def controller_params(problem: Problem, theta):
    """The controller's parameters with the free parameters ``theta`` in place."""
    p = problem.sim.params
    if problem.what == "gains":
        return eqx.tree_at(lambda q: q.gains, p, free_to_gains(theta))
    return eqx.tree_at(lambda q: q.nets.gain, p, dict(theta))


def _with_nominal_chaser(problem: Problem, params, body):
    if problem.what == "gains":
        return eqx.tree_at(lambda q: q.model.chaser, params, body)
    return eqx.tree_at(lambda q: q.smc.model.chaser, params, body)


def _dispersed(problem: Problem, params, dr) -> closed_loop.Simulation:
    """The rollout of draws ``dr`` exactly as ``montecarlo.make_rollout`` builds it."""
    sim = problem.sim
    d = problem.scn.dispersion
    rel = sim.x0.rel
    if d.pose == "none":
        R0, p0 = rel.R, rel.p
    else:
        h0 = lie.from_rotation_translation(rel.R, rel.p) @ lie.exp(dr["pose_xi"])
        R0, p0 = h0[:3, :3], h0[:3, 3]
    twist_on = any(x > 0 for x in d.twist_std)
    sigma0 = rel.sigma + dr["twist"] if twist_on else rel.sigma
    body = sim.plant.chaser.scaled(dr["mass_factor"], dr["inertia_factor"])
    params_i = _with_nominal_chaser(problem, params, body)
    dist = sim.disturbance
    dist_i = eqx.tree_at(
        lambda q: (q.amplitude, q.phase, q.key),
        dist,
        (
            dist.amplitude * dr["disturbance_scale"],
            dist.phase + dr["disturbance_phase"],
            dr["disturbance_key"],
        ),
    )
    return eqx.tree_at(
        lambda s: (s.x0.rel, s.params, s.disturbance),
        sim,
        (RelativeState(R0, p0, sigma0), params_i, dist_i),
    )


def _norm(x):
    """Euclidean norm over the last axis, gradient-safe at 0."""
    n2 = jnp.sum(x * x, axis=-1)
    small = n2 < jnp.finfo(x.dtype).tiny ** 0.5
    return jnp.where(small, 0.0, jnp.sqrt(jnp.where(small, 1.0, n2)))


def objective_terms(tr: closed_loop.Trajectory, sim: closed_loop.Simulation, limits):
    """The six unweighted terms (:data:`TERMS`) of one rollout, ``[6]`` (module doc)."""
    h = sim.dt * sim.save_every
    pos = _norm(tr.rel_position)
    att = tr.attitude_error

    def trapz(f, f_end):
        return h * (jnp.sum(f) - 0.5 * f[0] + 0.5 * f_end)

    excess = jnp.sum(jax.nn.relu(jnp.abs(tr.force) / limits[0] - 1.0), axis=-1) + jnp.sum(
        jax.nn.relu(jnp.abs(tr.torque) / limits[1] - 1.0), axis=-1
    )
    return jnp.stack(
        [
            trapz(pos, _norm(tr.final_rel_position)),
            trapz(att, tr.final_attitude_error),
            tr.delta_v,
            tr.torque_impulse,
            tr.chattering,
            h * jnp.sum(excess),
        ]
    )


def _rollout(problem: Problem, theta, base_key, index):
    """``(terms [6], trajectory)`` of rollout ``index`` with free parameters ``theta``."""
    dr = montecarlo.make_draws(problem.scn)(jax.random.fold_in(base_key, index))
    sim_i = _dispersed(problem, controller_params(problem, theta), dr)
    tr = closed_loop.simulate(sim_i, dr["noise_key"])
    return objective_terms(tr, sim_i, problem.limits), tr


def batch_objective(problem: Problem, theta, base_key, indices):
    """Per-rollout objective ``J`` ``[B]`` and terms ``[B, 6]`` of rollouts ``indices``."""
    terms = jax.vmap(lambda i: _rollout(problem, theta, base_key, i)[0])(indices)
    return terms @ problem.weights, terms


@eqx.filter_jit
def loss_and_grad(theta, problem: Problem, base_key, indices, scale):
    """``((mean J / scale, (J [B], terms [B, 6])), grad)`` of the batch (jitted)."""

    def loss(th):
        J, terms = batch_objective(problem, th, base_key, indices)
        return jnp.mean(J) / scale, (J, terms)

    return jax.value_and_grad(loss, has_aux=True)(theta)


@eqx.filter_jit
def _evaluate_chunk(theta, problem: Problem, base_key, indices):
    d = problem.scn.dispersion

    def one(i):
        terms, tr = _rollout(problem, theta, base_key, i)
        m = _metrics.metrics(
            tr,
            position_threshold=d.settle_position,
            attitude_threshold=d.settle_attitude,
            reach_threshold=d.reach_threshold,
        )
        out = {k: getattr(m, k) for k in montecarlo.SCALAR_METRICS if k != "settling_time"}
        out["settling_time"] = jnp.maximum(m.position_settling_time, m.attitude_settling_time)
        out.update(
            finite=m.finite,
            final_rel_position=tr.final_rel_position,
            final_rho=tr.final_rho,
            final_sigma=tr.final.rel.sigma,
            terms=terms,
            objective=terms @ problem.weights,
        )
        return out

    return jax.vmap(one)(indices)


@eqx.filter_jit
def population_objective(thetas, problem: Problem, base_key, indices):
    """``[P, B]`` objectives of ``P`` stacked candidates on the same rollouts (jitted)."""
    return jax.vmap(lambda th: batch_objective(problem, th, base_key, indices)[0])(thetas)


def evaluate(problem: Problem, theta, seed: int, n: int, *, chunk: int = 256) -> dict:
    """Forward evaluation of ``n`` rollouts of ``seed`` (numpy, per rollout).

    ``objective`` [n], ``terms`` [n, 6] and the per-rollout metrics of a Monte Carlo sweep
    (``montecarlo.SCALAR_METRICS``, final state errors, ``finite``), so
    ``montecarlo.summarize(out, scn.dispersion)`` gives the sweep's statistics. Chunks of
    ``chunk`` rollouts (the last one padded: one compile).
    """
    base_key = jax.random.key(seed)
    size = min(chunk, n)
    parts: dict[str, list] = {}
    for lo in range(0, n, size):
        idx = jnp.arange(lo, lo + size, dtype=jnp.int32)
        res = jax.device_get(_evaluate_chunk(theta, problem, base_key, idx))
        for k, v in res.items():
            parts.setdefault(k, []).append(np.asarray(v)[: min(size, n - lo)])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["index"] = np.arange(n, dtype=np.int64)
    return out


def _stat(x) -> dict[str, Any]:
    """Mean, standard deviation and standard error of a sample (``inf`` mean if any is)."""
    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    n = int(x.size)
    if not np.all(finite):
        return {
            "mean": math.inf,
            "std": None,
            "stderr": None,
            "n": n,
            "n_nonfinite": int(np.sum(~finite)),
        }
    sd = float(np.std(x, ddof=1)) if n > 1 else 0.0
    return {
        "mean": float(np.mean(x)),
        "std": sd,
        "stderr": sd / math.sqrt(n),
        "n": n,
        "n_nonfinite": 0,
    }


# ----------------------------------------------------------------------------- CMA-ES


class CMAState(NamedTuple):
    """CMA-ES state (flat parameters ``[n]``): ``mean``, step size ``sigma``, covariance
    ``C`` ``[n, n]``, evolution paths ``ps``, ``pc``, generation ``gen``."""

    mean: jax.Array
    sigma: jax.Array
    C: jax.Array
    ps: jax.Array
    pc: jax.Array
    gen: jax.Array


def _cma_constants(n: int, lam: int):
    mu = lam // 2
    w = math.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w = w / w.sum()
    mueff = 1.0 / float(np.sum(w * w))
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chin = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    return mu, w, mueff, cc, cs, c1, cmu, damps, chin


def cma_init(x0, sigma) -> CMAState:
    """Initial CMA-ES state at ``x0`` ``[n]`` with step size ``sigma`` and ``C = I``."""
    x0 = jnp.asarray(x0)
    n = x0.shape[0]
    z = jnp.zeros(n, x0.dtype)
    return CMAState(
        x0, jnp.asarray(sigma, x0.dtype), jnp.eye(n, dtype=x0.dtype), z, z, jnp.zeros((), jnp.int32)
    )


def _eig(C):
    lam, B = jnp.linalg.eigh(0.5 * (C + C.T))
    return B, jnp.sqrt(jnp.maximum(lam, 1e-30))


@jax.jit
def _cma_ask(state: CMAState, z):
    B, D = _eig(state.C)
    return state.mean + state.sigma * (z * D) @ B.T


def cma_ask(state: CMAState, key, lam: int):
    """``lam`` candidates ``[lam, n]``: ``mean + sigma B D z``, ``z ~ N(0, I)``."""
    z = jax.random.normal(key, (lam, state.mean.shape[0]), state.mean.dtype)
    return _cma_ask(state, z)


@jax.jit
def cma_tell(state: CMAState, xs, fitness) -> CMAState:
    """One CMA-ES update from candidates ``xs`` ``[lam, n]`` and their ``fitness`` ``[lam]``
    (lower is better; non-finite values rank last)."""
    lam, n = xs.shape
    mu, w, mueff, cc, cs, c1, cmu, damps, chin = _cma_constants(n, lam)
    dtype = xs.dtype
    w = jnp.asarray(w, dtype)
    f = jnp.where(jnp.isfinite(fitness), fitness, jnp.inf)
    order = jnp.argsort(f)
    y = (xs[order[:mu]] - state.mean) / state.sigma  # [mu, n]
    yw = w @ y
    mean = state.mean + state.sigma * yw
    B, D = _eig(state.C)
    c_inv_sqrt_yw = B @ ((B.T @ yw) / D)
    ps = (1 - cs) * state.ps + math.sqrt(cs * (2 - cs) * mueff) * c_inv_sqrt_yw
    g = (state.gen + 1).astype(dtype)
    ps_norm = jnp.linalg.norm(ps)
    hsig = ps_norm / jnp.sqrt(1 - (1 - cs) ** (2 * g)) < (1.4 + 2 / (n + 1)) * chin
    hsig = hsig.astype(dtype)
    pc = (1 - cc) * state.pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * yw
    rank_mu = (y.T * w) @ y
    C = (
        (1 - c1 - cmu) * state.C
        + c1 * (jnp.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * state.C)
        + cmu * rank_mu
    )
    sigma = state.sigma * jnp.exp((cs / damps) * (ps_norm / chin - 1))
    return CMAState(mean, sigma, C, ps, pc, state.gen + 1)


# --------------------------------------------------------------------------- storage


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


#: The ``[tune]`` keys that change the iterates of a run, by method (the others, e.g. the
#: step budget, the checkpoint interval or the test seed, may differ when a run resumes).
_RUN_KEYS = {
    "gradient": ("batch", "clip_norm", "horizon", "record_every", "checkpoint", "seed"),
    "search": (
        "batch",
        "horizon",
        "record_every",
        "seed",
        "baseline",
        "population",
        "baseline_sigma",
    ),
}
_VALIDATION_KEYS = (
    "validation_rollouts",
    "validate_every",
    "patience",
    "min_delta",
    "validation_seed",
    "weight_position",
    "weight_attitude",
    "weight_delta_v",
    "weight_torque_impulse",
    "weight_chattering",
    "weight_limit",
    "force_limit",
    "torque_limit",
)


def _fingerprint(problem: Problem, scn: Scenario, method: str, theta0) -> str:
    """sha256 of what defines a run: the scenario outside ``[tune]`` (and outside ``[nn]``
    for the gains), the ``[tune]`` keys of this method, the initial parameters."""
    t = scn.tune
    base = scn.replace(tune=TuneConfig())
    if problem.what == "gains":
        base = base.replace(nn=NNConfig())
    keys = _RUN_KEYS["gradient" if method == "gradient" else "search"] + _VALIDATION_KEYS
    if method == "gradient":
        keys += ("learning_rate",) if problem.what == "gains" else ("network_learning_rate",)
    h = hashlib.sha256(base.to_toml().encode("utf-8"))
    h.update(json.dumps({k: getattr(t, k) for k in keys}, sort_keys=True).encode("utf-8"))
    h.update(f"{FORMAT}:{FORMAT_VERSION}:{problem.what}:{method};".encode())
    for a in _leaves(theta0) + _leaves(problem.sim.params):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):  # pragma: no cover
            continue
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _save_checkpoint(path: Path, fingerprint: str, trees: Mapping[str, Any], meta) -> None:
    arrays = {
        "__meta__": np.asarray(
            json.dumps(
                json_value(
                    {
                        **meta,
                        "fingerprint": fingerprint,
                        "format": FORMAT,
                        "version": FORMAT_VERSION,
                    }
                )
            )
        )
    }
    for name, tree in trees.items():
        for i, a in enumerate(_leaves(tree)):
            arrays[f"{name}/{i:04d}"] = a
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def _load_checkpoint(path: Path, fingerprint: str, templates: Mapping[str, Any]):
    """``(trees, meta)`` from a checkpoint, the trees shaped like ``templates``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data.pop("__meta__")))
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise TuneError(f"{path}: unreadable tuning checkpoint ({exc}); delete it") from None
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise TuneError(f"{path}: not an {FORMAT} v{FORMAT_VERSION} checkpoint")
    if meta.get("fingerprint") != fingerprint:
        raise TuneError(
            f"{path.parent} holds a tuning run of another configuration (fingerprint "
            f"{str(meta.get('fingerprint'))[:12]}..., this run {fingerprint[:12]}...): choose "
            "another output directory or delete it"
        )
    trees = {}
    for name, tmpl in templates.items():
        leaves, treedef = jax.tree.flatten(tmpl)
        new = []
        for i, ref in enumerate(leaves):
            a = data[f"{name}/{i:04d}"]
            ref = jnp.asarray(ref)
            if a.shape != ref.shape:
                raise TuneError(f"{path}: {name}[{i}] has shape {a.shape}, expected {ref.shape}")
            new.append(jnp.asarray(a, ref.dtype))
        trees[name] = jax.tree.unflatten(treedef, new)
    return trees, meta


# ------------------------------------------------------------------------------ run


@dataclasses.dataclass
class TuneResult:
    """What :func:`run` returns: the best validated free parameters ``theta`` and the
    controller ``params`` they give, ``metrics`` (the content of metrics.json), the
    ``history`` and the output directory (``None`` in memory)."""

    theta: Any
    params: Any
    metrics: dict
    history: dict
    problem: Problem
    out: Path | None


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"tune: {msg}", file=sys.stderr, flush=True)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    if enabled:
        from tqdm.auto import tqdm
    else:  # tqdm.auto warns in a notebook without ipywidgets, even for a disabled bar
        from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        disable=not enabled,
        desc=desc,
        unit="step",
        dynamic_ncols=True,
        leave=False,
    )


def _validate(problem_val: Problem, theta, seed: int, n: int):
    res = evaluate(problem_val, theta, seed, n)
    return res["objective"], res


def _gains_dict(problem: Problem, theta) -> dict[str, Any]:
    g = free_to_gains(theta)
    out = {}
    for name in _GAIN_NAMES:
        a = np.asarray(getattr(g, name), dtype=np.float64)
        out[name] = float(a) if a.ndim == 0 else [float(x) for x in a]
    return out


def tuned_scenario(scn: Scenario, theta) -> Scenario:
    """``scn`` with the ``[controller]`` gains of free parameters ``theta`` (``what = gains``)."""
    g = free_to_gains(theta)
    vals = {}
    for name in _GAIN_NAMES:
        a = np.asarray(getattr(g, name), dtype=np.float64)
        vals[name] = float(a) if a.ndim == 0 else tuple(float(x) for x in a)
    return scn.replace(controller=vals)


def quick_overrides(scn: Scenario) -> list[str]:
    """The ``--quick`` presets (applied before ``--set``): a few steps on small batches,
    training on a 2 s horizon (validation on the scenario's), small network pre-training."""
    return [
        "tune.steps=6",
        "tune.batch=4",
        "tune.validation_rollouts=16",
        "tune.validate_every=2",
        "tune.checkpoint_every=2",
        "tune.population=3",
        f"tune.horizon={min(2.0, scn.sim.horizon)}",
        "nn.train_steps=200",
        "nn.train_rollouts=4",
        "nn.heldout_rollouts=2",
    ]


def run(
    scn: Scenario,
    *,
    what: str | None = None,
    method: str = "gradient",
    nets=None,
    out: str | os.PathLike[str] | None = None,
    steps: int | None = None,
    max_steps: int | None = None,
    progress: bool = True,
    quiet: bool = False,
    plot: bool = True,
) -> TuneResult:
    """Tune the controller of ``scn`` (module doc); returns a :class:`TuneResult`.

    Args:
        scn: the scenario (its ``[tune]`` section sets everything not given here).
        what: ``"gains"`` or ``"network"`` (default ``tune.what``); ``nets``: the NN-tuned
            SMC's initial networks (``what = "network"``).
        method: ``"gradient"`` (Adam), ``"cmaes"`` or ``"random"`` (gradient-free, equal
            rollout budget ``steps * batch``).
        out: output directory (checkpoints, resume, results); ``None``: in memory only.
        steps: optimizer steps (default ``tune.steps``; the baselines get
            ``steps // population`` generations).
        max_steps: stop this session after this many steps / generations (resumable).
    """
    if method not in METHODS:
        raise TuneError(f"method = {method!r} is invalid: need one of {', '.join(METHODS)}")
    t = scn.tune
    steps = t.steps if steps is None else int(steps)
    if steps < 1:
        raise TuneError(f"steps = {steps} is invalid: need >= 1")
    if steps != t.steps:
        scn = scn.replace(tune={"steps": steps})
    what = t.what if what is None else what
    train_h = t.horizon if t.horizon > 0 else scn.sim.horizon
    problem = make_problem(scn, what, nets, horizon=train_h)
    problem_val = make_problem(scn, what, nets, record_every=1, checkpoint=False)
    theta0 = initial_theta(problem)
    outdir = None if out is None else Path(out)
    if outdir is not None:
        if outdir.exists() and not outdir.is_dir():
            raise TuneError(f"{outdir} exists and is not a directory")
        outdir.mkdir(parents=True, exist_ok=True)
    fp = _fingerprint(problem, scn, method, theta0)
    ckpt = None if outdir is None else outdir / "checkpoint.npz"
    t_start = time.perf_counter()

    if method == "gradient":
        state = _GradientRun(problem, theta0, t)
        units = steps
    else:
        units = max(1, steps // t.population)
        state = _SearchRun(problem, theta0, t, method)
    templates = state.templates()
    resumed = False
    if ckpt is not None and ckpt.exists():
        trees, meta = _load_checkpoint(ckpt, fp, templates)
        state.restore(trees, meta)
        resumed = True
        _log(quiet, f"resuming {outdir}: {state.done}/{units} {state.unit}s done")
    else:
        v0, _ = _validate(problem_val, theta0, t.validation_seed, t.validation_rollouts)
        state.start(v0)
        if ckpt is not None:
            _save_checkpoint(ckpt, fp, state.trees(), state.meta())
    desc = f"tune {what} ({method})"
    bar = _progress(units, state.done, progress and not quiet, desc)
    session = 0
    try:
        while state.done < units and not state.stopped:
            if max_steps is not None and session >= max_steps:
                break
            info = state.advance()
            session += 1
            bar.update(1)
            bar.set_postfix_str(info, refresh=False)
            last = state.done == units
            if state.done % state.validate_every == 0 or last:
                v, _ = _validate(
                    problem_val, state.current(), t.validation_seed, t.validation_rollouts
                )
                state.record_validation(v)
            if ckpt is not None and (
                state.done % state.checkpoint_every == 0 or last or state.stopped
            ):
                _save_checkpoint(ckpt, fp, state.trees(), state.meta())
    finally:
        bar.close()
    if ckpt is not None:
        _save_checkpoint(ckpt, fp, state.trees(), state.meta())
    wall = time.perf_counter() - t_start
    finished = state.done >= units or state.stopped
    theta = state.best_theta
    metrics = _final_metrics(
        scn, problem, problem_val, state, theta0, theta, method, units, finished, resumed, wall
    )
    params = controller_params(problem_val, theta)
    if outdir is not None:
        _write_outputs(outdir, scn, problem, theta, metrics, state.history, plot, params)
    return TuneResult(theta, params, metrics, state.history, problem, outdir)


class _Common:
    """Validation, early stopping and history shared by the gradient and search runs."""

    unit = "step"

    def __init__(self, problem: Problem, theta0, t: TuneConfig):
        self.problem = problem
        self.t = t
        self.theta = theta0
        self.best_theta = theta0
        self.done = 0
        self.stopped = False
        self.best = math.inf
        self.bad = 0
        self.scale = 1.0
        self.nonfinite_run = 0
        self.stop_reason: str | None = None
        self.validate_every = t.validate_every
        self.checkpoint_every = t.checkpoint_every
        self.history: dict[str, list] = {"train": [], "validation": []}
        self.initial_validation: np.ndarray | None = None

    def rollouts_per_unit(self) -> int:
        return self.t.batch

    def current(self):
        return self.theta

    def start(self, v0: np.ndarray) -> None:
        self.initial_validation = np.asarray(v0)
        m = float(np.mean(v0))
        if not math.isfinite(m) or m <= 0:
            raise TuneError(
                f"the initial validation objective is {m!r}: need a finite positive value "
                "(do the initial gains diverge on this scenario?)"
            )
        self.scale = m
        self.best = m
        self.history["validation"].append(self._vrec(v0))

    def _vrec(self, v) -> dict:
        s = _stat(v)
        return {
            "step": self.done,
            "rollouts": self.done * self.rollouts_per_unit(),
            "objective": s["mean"],
            "stderr": s["stderr"],
        }

    def record_validation(self, v: np.ndarray) -> None:
        rec = self._vrec(v)
        self.history["validation"].append(rec)
        m = rec["objective"]
        if math.isfinite(m) and m < self.best * (1.0 - self.t.min_delta):
            self.best = m
            self.best_theta = self.current()
            self.bad = 0
        else:
            if math.isfinite(m) and m < self.best:  # better, but not by min_delta
                self.best = m
                self.best_theta = self.current()
            self.bad += 1
            if self.t.patience and self.bad >= self.t.patience:
                self.stopped = True
                self.stop_reason = f"no improvement in {self.bad} validations"

    def meta(self) -> dict:
        return {
            "done": self.done,
            "stopped": self.stopped,
            "best": self.best,
            "bad": self.bad,
            "scale": self.scale,
            "nonfinite_run": self.nonfinite_run,
            "stop_reason": self.stop_reason,
            "history": self.history,
            "initial_validation": np.asarray(self.initial_validation).tolist(),
        }

    def restore_common(self, trees, meta) -> None:
        self.theta = trees["theta"]
        self.best_theta = trees["best_theta"]
        self.done = int(meta["done"])
        self.stopped = bool(meta["stopped"])
        self.best = math.inf if meta["best"] is None else float(meta["best"])
        self.bad = int(meta["bad"])
        self.scale = float(meta["scale"])
        self.nonfinite_run = int(meta["nonfinite_run"])
        self.stop_reason = meta["stop_reason"]
        self.history = meta["history"]
        iv = meta["initial_validation"]
        self.initial_validation = np.asarray([np.inf if x is None else x for x in iv])


def _make_optimizer(clip_norm: float, learning_rate: float):
    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate))


_UPDATES: dict = {}


def _update_fn(clip_norm: float, learning_rate: float):
    key = (clip_norm, learning_rate)
    if key not in _UPDATES:
        opt = _make_optimizer(clip_norm, learning_rate)

        @jax.jit
        def update(g, opt_state, theta):
            upd, opt_state = opt.update(g, opt_state, theta)
            return optax.apply_updates(theta, upd), opt_state

        _UPDATES[key] = (opt, update)
    return _UPDATES[key]


class _GradientRun(_Common):
    def __init__(self, problem, theta0, t):
        super().__init__(problem, theta0, t)
        lr = t.learning_rate if problem.what == "gains" else t.network_learning_rate
        self.opt, self.update = _update_fn(t.clip_norm, lr)
        self.opt_state = self.opt.init(theta0)
        self.key = jax.random.key(t.seed)

    def templates(self):
        return {"theta": self.theta, "best_theta": self.theta, "opt_state": self.opt_state}

    def trees(self):
        return {"theta": self.theta, "best_theta": self.best_theta, "opt_state": self.opt_state}

    def restore(self, trees, meta):
        self.restore_common(trees, meta)
        self.opt_state = trees["opt_state"]

    def advance(self) -> str:
        B = self.t.batch
        j = self.done
        idx = jnp.arange(j * B, (j + 1) * B, dtype=jnp.int32)
        (loss, (J, terms)), g = loss_and_grad(
            self.theta, self.problem, self.key, idx, jnp.asarray(self.scale)
        )
        gflat = np.asarray(ravel_pytree(g)[0])
        finite = bool(np.all(np.isfinite(gflat))) and bool(np.isfinite(loss))
        if finite:
            self.theta, self.opt_state = self.update(g, self.opt_state, self.theta)
            self.nonfinite_run = 0
        else:  # a diverged rollout: skip the step (fresh draws next time)
            self.nonfinite_run += 1
            if self.nonfinite_run >= MAX_NONFINITE:
                self.stopped = True
                self.stop_reason = f"{MAX_NONFINITE} non-finite batches in a row"
        self.done += 1
        J = np.asarray(J)
        self.history["train"].append(
            {
                "step": self.done,
                "rollouts": self.done * B,
                "objective": float(np.mean(J)),
                "grad_norm": float(np.linalg.norm(gflat)) if finite else None,
                "finite": finite,
                "terms": [float(x) for x in np.mean(np.asarray(terms), axis=0)],
            }
        )
        return f"loss {float(np.mean(J)):.4g}"


class _SearchRun(_Common):
    unit = "generation"

    def __init__(self, problem, theta0, t, method: str):
        super().__init__(problem, theta0, t)
        self.method = method
        flat, self.unravel = ravel_pytree(theta0)
        self.flat_dtype = flat.dtype
        self.validate_every = max(1, round(t.validate_every / t.population))
        self.checkpoint_every = max(1, round(t.checkpoint_every / t.population))
        self.key = jax.random.key(t.seed)
        self.search_key = jax.random.fold_in(jax.random.key(t.seed), 0x5EA4C4)
        if method == "cmaes":
            self.state = cma_init(flat, t.baseline_sigma)
        else:
            self.state = {"x": flat, "sigma": jnp.asarray(t.baseline_sigma, flat.dtype)}

    def rollouts_per_unit(self) -> int:
        return self.t.batch * self.t.population

    def current(self):
        x = self.state.mean if self.method == "cmaes" else self.state["x"]
        return self.unravel(x)

    def templates(self):
        return {"theta": self.theta, "best_theta": self.theta, "search": self.state}

    def trees(self):
        return {"theta": self.current(), "best_theta": self.best_theta, "search": self.state}

    def restore(self, trees, meta):
        self.restore_common(trees, meta)
        self.state = trees["search"]

    def advance(self) -> str:
        B, P = self.t.batch, self.t.population
        g = self.done
        idx = jnp.arange(g * B, (g + 1) * B, dtype=jnp.int32)
        k = jax.random.fold_in(self.search_key, g)
        n = ravel_pytree(self.theta)[0].shape[0]
        if self.method == "cmaes":
            xs = cma_ask(self.state, k, P)
        else:
            x, sigma = self.state["x"], self.state["sigma"]
            z = jax.random.normal(k, (P - 1, n), self.flat_dtype)
            xs = jnp.concatenate([x[None], x + sigma * z])
        thetas = jax.vmap(self.unravel)(xs)
        f = np.asarray(jnp.mean(population_objective(thetas, self.problem, self.key, idx), 1))
        if self.method == "cmaes":
            self.state = cma_tell(self.state, xs, jnp.asarray(f))
        else:
            ff = np.where(np.isfinite(f), f, np.inf)
            i = int(np.argmin(ff))
            success = i != 0
            x = xs[i]
            sigma = self.state["sigma"] * (math.exp(1 / 3) if success else math.exp(-1 / 12))
            self.state = {"x": x, "sigma": jnp.asarray(sigma, self.flat_dtype)}
        self.theta = self.current()
        self.done += 1
        finite = np.isfinite(f)
        self.history["train"].append(
            {
                "step": self.done,
                "rollouts": self.done * B * P,
                "objective": float(np.min(f[finite])) if finite.any() else None,
                "population_mean": float(np.mean(f)) if finite.all() else None,
                "finite": bool(finite.all()),
            }
        )
        best = np.min(f[finite]) if finite.any() else math.inf
        return f"best {best:.4g}"


def _paired(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """Per-rollout ``b - a`` (same rollouts): mean, std, stderr, fraction with ``b < a``."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    s = _stat(d)
    ok = np.isfinite(d)
    s["fraction_improved"] = float(np.mean(d[ok] < 0)) if ok.any() else None
    return s


def _final_metrics(
    scn, problem, problem_val, state, theta0, theta, method, units, finished, resumed, wall
) -> dict:
    t = scn.tune
    v_init = state.initial_validation
    v_final, val_res = _validate(problem_val, theta, t.validation_seed, t.validation_rollouts)
    te0 = evaluate(problem_val, theta0, t.test_seed, t.validation_rollouts)
    te1 = evaluate(problem_val, theta, t.test_seed, t.validation_rollouts)
    si, sf = _stat(v_init), _stat(v_final)
    ti, tf = _stat(te0["objective"]), _stat(te1["objective"])
    train = state.history["train"]
    gn = [r["grad_norm"] for r in train if r.get("grad_norm") is not None]
    val_hist = state.history["validation"]
    best_rec = min(
        (r for r in val_hist if r["objective"] is not None and math.isfinite(r["objective"])),
        key=lambda r: r["objective"],
        default=None,
    )
    out = {
        "what": problem.what,
        "method": method,
        "validation_objective_initial": si["mean"],
        "validation_objective_final": sf["mean"],
        "validation_objective_initial_stderr": si["stderr"],
        "validation_objective_final_stderr": sf["stderr"],
        "validation_objective_initial_std": si["std"],
        "validation_objective_final_std": sf["std"],
        "validation_paired_change": _paired(v_init, v_final),
        "test_objective_initial": ti["mean"],
        "test_objective_final": tf["mean"],
        "test_objective_initial_stderr": ti["stderr"],
        "test_objective_final_stderr": tf["stderr"],
        "test_paired_change": _paired(te0["objective"], te1["objective"]),
        "terms": list(TERMS),
        "validation_terms_final_mean": np.mean(val_res["terms"], axis=0).tolist(),
        "test_terms_initial_mean": np.mean(te0["terms"], axis=0).tolist(),
        "test_terms_final_mean": np.mean(te1["terms"], axis=0).tolist(),
        "weights": np.asarray(problem.weights).tolist(),
        "validation_rollouts": t.validation_rollouts,
        "validation_seed": t.validation_seed,
        "test_seed": t.test_seed,
        "train_seed": t.seed,
        "units": units,
        "unit": state.unit,
        "done": state.done,
        "finished": finished,
        "stopped_early": state.stopped,
        "stop_reason": state.stop_reason,
        "resumed": resumed,
        "best_validation_step": None if best_rec is None else best_rec["step"],
        "training_rollouts": state.done * state.rollouts_per_unit(),
        "training_horizon_s": problem.sim.n_steps * float(problem.sim.dt),
        "validation_horizon_s": problem_val.sim.n_steps * float(problem_val.sim.dt),
        "record_every": problem.sim.save_every,
        "checkpoint": problem.sim.checkpoint,
        "nonfinite_steps": sum(not r["finite"] for r in train),
        "grad_norm": None
        if not gn
        else {"first": gn[0], "last": gn[-1], "max": max(gn), "median": float(np.median(gn))},
        "wall_time_s_this_session": wall,
        "tune_config": scn.tune.to_dict(),
    }
    if problem.what == "gains":
        out["gains_initial"] = _gains_dict(problem, theta0)
        out["gains_final"] = _gains_dict(problem, theta)
    out["history"] = state.history
    return out


def _write_outputs(out: Path, scn, problem, theta, metrics, history, plot, params) -> None:
    files = ["metrics.json", "params.json", "checkpoint.npz"]
    if problem.what == "gains":
        tuned = tuned_scenario(scn, theta)
        tuned.save(out / "tuned.toml")
        files.append("tuned.toml")
        atomic_write_json(
            out / "params.json",
            {
                "what": "gains",
                "gains": _gains_dict(problem, theta),
                "free": jax.tree.map(np.asarray, theta),
            },
        )
    else:
        nn, _ = _nn_modules()
        nn.save(out / "networks.npz", params.nets, meta={"tuned_by": "rvdjax.tune"})
        files.append("networks.npz")
        atomic_write_json(out / "params.json", {"what": "network", "networks": "networks.npz"})
    if plot:
        plot_learning_curve(
            history, out / "learning_curve.png", title=f"{problem.what} ({metrics['method']})"
        )
        files.append("learning_curve.png")
    metrics["files"] = files
    atomic_write_json(out / "metrics.json", metrics)


def plot_learning_curve(history: Mapping, path, title: str = "") -> None:
    """Training batch objective and validation objective vs training rollouts (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    tr = [r for r in history["train"] if r.get("objective") is not None]
    if tr:
        ax.plot(
            [r["rollouts"] for r in tr],
            [r["objective"] for r in tr],
            ".-",
            lw=0.8,
            ms=3,
            alpha=0.6,
            label="training batch",
        )
    va = [r for r in history["validation"] if r.get("objective") is not None]
    if va:
        x = np.asarray([r["rollouts"] for r in va], float)
        y = np.asarray([r["objective"] for r in va], float)
        e = np.asarray([r["stderr"] or 0.0 for r in va], float)
        ax.errorbar(x, y, yerr=e, fmt="o-", ms=4, capsize=2, label="validation (mean +- s.e.)")
    ax.set_xlabel("training rollouts")
    ax.set_ylabel("objective J")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write(Path(path), buf.getvalue())


# ------------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to an ``argparse`` subparsers object."""
    from rvdjax.cli import add_scenario_args

    p = subparsers.add_parser(
        "tune",
        help="tune the SMC gains or the gain network by gradients through noisy rollouts",
        description="Tune the controller on Monte Carlo batches of noisy closed-loop rollouts "
        "([tune] section: objective weights, optimizer, budget) by jax.grad through whole "
        "trajectories (or by a gradient-free baseline at equal rollout budget). Writes into "
        "--out DIR: metrics.json (validation_objective_initial / _final, ...), params.json, "
        "tuned.toml (gains) or networks.npz (network), learning_curve.png, checkpoint.npz. "
        "Rerunning the same command resumes.",
    )
    add_scenario_args(p, "--set tune.batch=64 (rollouts per step; applied after --quick)")
    p.add_argument(
        "--what",
        choices=["gains", "network"],
        help="what to tune (default: tune.what, 'gains' for the paper)",
    )
    p.add_argument(
        "--method",
        choices=list(METHODS),
        default="gradient",
        help="gradient (Adam, default) or a gradient-free baseline at equal rollout budget",
    )
    p.add_argument(
        "--steps",
        type=int,
        metavar="N",
        help="optimizer steps, each on tune.batch fresh rollouts (default: tune.steps, 200 "
        "for the paper, 6 with --quick)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small demonstration budget: " + ", ".join(quick_overrides(Scenario.paper())),
    )
    p.add_argument(
        "--nets",
        metavar="FILE",
        help="initial networks for --what network (rvdjax.nn checkpoint; default: offline "
        "training by rvdjax.nn.train with the [nn] settings)",
    )
    p.add_argument(
        "--max-steps",
        type=int,
        metavar="K",
        help="stop after K steps in this session, rerun to resume (default: no limit)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output directory (required; rerun with the same arguments to resume)",
    )
    p.set_defaults(func=run_cli)
    return p


def load_or_train_networks(scn: Scenario, path: str | None, quiet: bool = False):
    """The NN-tuned SMC's networks: from an ``rvdjax.nn`` checkpoint, or offline-trained."""
    nn, _ = _nn_modules()
    dtype = build.resolve_dtype(scn.sim.dtype)
    if path is not None:
        try:
            nets, _ = nn.load(path, hidden=scn.nn.hidden, dtype=dtype)
        except nn.CheckpointError as exc:
            raise TuneError(f"--nets: {exc}") from None
        return nets
    _log(quiet, "no --nets: offline training of the networks (rvdjax.nn.train)")
    nets, _ = nn.train(scn, verbose=not quiet)
    return nets


def run_cli(args: argparse.Namespace) -> int:
    """Run the ``tune`` subcommand; returns the exit status (2: bad input)."""
    from rvdjax.cli import CLIError, _load_scenario, check_dtype, error_line

    try:
        if args.max_steps is not None and args.max_steps < 0:
            raise CLIError(f"--max-steps {args.max_steps} is invalid: need >= 0")
        scn = _load_scenario(args.config)
        overrides = (quick_overrides(scn) if args.quick else []) + list(args.set)
        if overrides:
            scn = scn.with_overrides(overrides)
        check_dtype(scn)  # e.g. float64 without JAX's x64 mode: one line, not a traceback
        what = args.what or scn.tune.what
        nets = None
        if what == "network":
            nets = load_or_train_networks(scn, args.nets, args.quiet)
        res = run(
            scn,
            what=what,
            method=args.method,
            nets=nets,
            out=args.out,
            steps=args.steps,
            max_steps=args.max_steps,
            quiet=args.quiet,
        )
    except (ConfigError, TuneError, CLIError, OSError) as exc:
        print(error_line("rvdjax tune", exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"rvdjax tune: interrupted; rerun the same command to resume from {args.out}",
            file=sys.stderr,
        )
        return 130
    if not args.quiet:
        m = res.metrics
        pc = m["validation_paired_change"]
        se = lambda x: "n/a" if x is None else f"{x:.3g}"
        print(
            f"tune {m['what']} ({m['method']}): {m['done']}/{m['units']} {m['unit']}s, "
            f"{m['training_rollouts']} training rollouts; validation objective "
            f"{m['validation_objective_initial']:.4g} +- "
            f"{se(m['validation_objective_initial_stderr'])}"
            f" -> {m['validation_objective_final']:.4g} +- "
            f"{se(m['validation_objective_final_stderr'])} (paired change {pc['mean']:.4g} +- "
            f"{se(pc['stderr'])}); test {m['test_objective_initial']:.4g} -> "
            f"{m['test_objective_final']:.4g}"
        )
        print(f"results: {Path(args.out) / 'metrics.json'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rvdjax.tune --out DIR ...`` (same options as the subcommand)."""
    from rvdjax import cli

    return cli.main(["tune", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
