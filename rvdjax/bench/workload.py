"""The benchmark workloads and the jitted functions that are timed.

The standard workload (:func:`workload`) is the paper scenario with its measurement noise on,
a 10 s horizon at 100 Hz control (``sim.horizon = 10``, ``sim.dt = 0.01``: 1000 control
periods of one step of the default ``rk4`` solver), float32 or float64. A batch of rollouts
differs in the noise key only (``jax.random.split``), which is the Monte Carlo the library is
built for.

* **forward** (:func:`forward_fn`): ``jax.jit(jax.vmap(simulate))`` (or ``batch_last``)
  reduced to per-rollout scalars (:func:`rollout_summary`), the batch axis sharded over
  ``devices``; a device's share above ``chunk`` rollouts runs as ``jax.lax.map`` over
  batched chunks (:func:`map_batch`).
* **gradient** (:func:`gradient_fns`): ``jax.value_and_grad`` of a tuning-style objective
  (:func:`objective`: mean over rollouts of the integral of ``|rel_position|^2 +
  attitude_error^2`` plus ``EFFORT_WEIGHT (delta_v + torque_impulse)``) with respect to
  ``sim.params.gains``, data parallel over the devices.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from rvdjax.config import Scenario, preset
from rvdjax.sim import closed_loop
from rvdjax.sim.devices import batch_shardings
from rvdjax.sim.setup import Setup, as_setup
from rvdjax.soa import vectorize

__all__ = [
    "EFFORT_WEIGHT",
    "DEFAULT_CHUNK",
    "workload",
    "simulation",
    "rollout_summary",
    "rollout_cost",
    "objective",
    "forward_fn",
    "gradient_fns",
    "map_batch",
]

#: Weight of the control-effort term ``delta_v + torque_impulse`` in :func:`objective`.
EFFORT_WEIGHT = 0.1

#: Forward batches larger than this per device run as ``lax.map`` over vmapped chunks of it
#: (:func:`forward_fn`), which keeps the loop's working set in cache (the chunk sizes
#: measured: ``docs/performance.md``, "Measured").
DEFAULT_CHUNK = 1024

#: ``rvdjax bench`` does not run a gradient whose XLA memory estimate exceeds this (bytes).
GRAD_MAX_BYTES = 8 * 2**30


#: ``(horizon, dt)`` of each preset's workload (s): the paper's 10 s at 100 Hz, the flight-like
#: preset's own 900 s at 10 Hz.
WORKLOAD_TIMES = {"paper": (10.0, 0.01), "realistic": (900.0, 0.1)}


def workload(
    dtype: str = "float32",
    horizon: float | None = None,
    dt: float | None = None,
    overrides=(),
    preset_name: str = "paper",
) -> Scenario:
    """The standard workload as a ``Scenario``: the preset's (the paper's by default, noise
    on), ``horizon`` at ``dt`` (defaults :data:`WORKLOAD_TIMES`)."""
    h0, dt0 = WORKLOAD_TIMES.get(preset_name, (None, None))
    horizon = h0 if horizon is None else horizon
    dt = dt0 if dt is None else dt
    times = [] if horizon is None else [f"sim.horizon={horizon!r}", f"sim.dt={dt!r}"]
    return preset(preset_name).with_overrides([*times, f'sim.dtype="{dtype}"', *overrides])


def simulation(scn: Scenario | Setup):
    """The workload's simulation (of ``rvdjax.sim.setup.as_setup``; benchmarks only time, so
    without the sampled-stability warning)."""
    return as_setup(scn).sim


# ------------------------------------------------------------------------- JAX functions


def rollout_summary(sim, key) -> dict:
    """One rollout reduced to scalars (what a Monte Carlo sweep keeps). Jittable, vmappable."""
    tr = closed_loop.simulate(sim, key)
    pos = jnp.linalg.norm(tr.rel_position, axis=-1)
    return {
        "final_position_error": jnp.linalg.norm(tr.final_rel_position),
        "final_attitude_error": tr.final_attitude_error,
        "max_position_error": jnp.max(pos),
        "tracking_cost": jnp.sum(pos * pos + tr.attitude_error**2) * sim.dt,
        "delta_v": tr.delta_v,
        "torque_impulse": tr.torque_impulse,
        "force_chattering": tr.force_chattering,
        "torque_chattering": tr.torque_chattering,
    }


def rollout_cost(sim, key):
    """Tuning-style cost of one rollout: ``int (|p|^2 + theta^2) dt + w (delta_v + impulse)``."""
    tr = closed_loop.simulate(sim, key)
    track = (tr.rel_position**2).sum(-1) + tr.attitude_error**2
    return track.sum() * sim.dt + EFFORT_WEIGHT * (tr.delta_v + tr.torque_impulse)


def map_batch(f, sim, keys, chunk: int | None = None, engine: str = "vmap"):
    """``f(sim, key)`` over the batch ``keys`` (``sim`` shared), vectorised by ``engine``
    (``rvdjax.soa.ENGINES``): one batch, or (``chunk``) sequential chunks of
    ``chunk`` rollouts (``jax.lax.map``; a remainder runs as one more, smaller batch)."""
    g = vectorize(engine)(f, in_axes=(None, 0))
    n = keys.shape[0]
    if chunk is None or n <= chunk:
        return g(sim, keys)
    full = n // chunk * chunk
    head = jax.lax.map(lambda kc: g(sim, kc), keys[:full].reshape(n // chunk, chunk))
    head = jax.tree.map(lambda x: x.reshape(full, *x.shape[2:]), head)
    if full == n:
        return head
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), head, g(sim, keys[full:]))


def objective(gains, sim, keys, chunk: int | None = None, engine: str = "vmap"):
    """Mean :func:`rollout_cost` over the keys with the SMC gains replaced by ``gains``.

    ``chunk``, ``engine``: how the rollouts are evaluated (:func:`map_batch`; same value).
    """
    sim = eqx.tree_at(lambda s: s.params.gains, sim, gains)
    return jnp.mean(map_batch(rollout_cost, sim, keys, chunk, engine))


_FORWARD: dict = {}
_GRADIENT: dict = {}


def forward_fn(devices, chunk: int | None = None, engine: str = "vmap"):
    """``(f, batch_sharding, replicated)``: ``f(sim, keys)`` = batched :func:`rollout_summary`.

    ``chunk=None``: one batch (``engine``: ``jax.vmap`` or ``batch_last``) over the whole
    batch, partitioned over ``devices`` by ``jit`` with ``NamedSharding`` inputs.
    ``chunk=C``: each device runs its share of the batch as sequential chunks of ``C``
    rollouts (:func:`map_batch`, under ``shard_map``), which keeps the loop body's working
    set in cache.
    """
    key = (tuple(devices), chunk, engine)
    if key not in _FORWARD:
        batch, rep = batch_shardings(devices)
        if chunk is None:

            def whole(sim, keys):
                return map_batch(rollout_summary, sim, keys, None, engine)

            f = jax.jit(whole, in_shardings=(rep, batch), out_shardings=batch)
        else:

            def local(sim, keys):
                return map_batch(rollout_summary, sim, keys, chunk, engine)

            f = jax.jit(
                jax.shard_map(
                    local,
                    mesh=batch.mesh,
                    in_specs=(P(), P("batch")),
                    out_specs=P("batch"),
                    check_vma=False,  # diffrax's internal loops carry unvarying values
                ),
                in_shardings=(rep, batch),
                out_shardings=batch,
            )
        _FORWARD[key] = (f, batch, rep)
    return _FORWARD[key]


def gradient_fns(devices, chunk: int | None = None, engine: str = "vmap"):
    """``(objective_fn, value_and_grad_fn, batch_sharding, replicated)`` over ``devices``.

    Data parallel: each device differentiates the mean over its share of the keys
    (``shard_map``) and the shares are averaged once (``pmean``). Left to ``jit``'s
    partitioner, the gradient w.r.t. the replicated gains was reduced across devices inside
    the backward loop, which wasted most of the second device (``docs/performance.md``, "One
    JAX device per CPU core").
    """

    key = (tuple(devices), chunk, engine)
    if key not in _GRADIENT:
        batch, rep = batch_shardings(devices)
        obj = functools.partial(objective, chunk=chunk, engine=engine)

        def data_parallel(f):
            g = jax.shard_map(
                lambda gains, sim, keys: jax.lax.pmean(f(gains, sim, keys), "batch"),
                mesh=batch.mesh,
                in_specs=(P(), P(), P("batch")),
                out_specs=P(),
                check_vma=False,  # diffrax's internal loops carry unvarying values
            )
            return jax.jit(g, in_shardings=(rep, rep, batch), out_shardings=rep)

        _GRADIENT[key] = (
            data_parallel(obj),
            data_parallel(jax.value_and_grad(obj)),
            batch,
            rep,
        )
    return _GRADIENT[key]
