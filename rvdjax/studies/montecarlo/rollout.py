"""One Monte Carlo rollout and the sharded, jitted function that runs a chunk of them.

A rollout is :func:`rvdjax.studies.dispersion.dispersed_rollout` (the draws of rollout
``i``, applied to the nominal simulation) reduced to what a sweep stores
(:func:`rollout_outputs`): the scalar metrics of ``rvdjax.sim.metrics.metrics`` with the
``[criteria]`` bands (and the reach band of ``rvdjax.sim.criteria``) plus ``settling_time``
(the later of the position and attitude settling times), the final state errors, the draws
(``draw_*``) and, if ``dispersion.trajectory``, a decimated trajectory (``traj_*``).

Execution. ``jax.jit(shard_map(vmap(rollout)))`` runs one chunk of rollout indices; its batch
axis is split over a 1-axis mesh of the devices (``rvdjax.sim.devices``; every chunk is padded
to a multiple of the device count and the padding is dropped). The simulation (its controller
parameters included) is an argument of the jitted function, so a sweep's chunks compile once
and sweeps that differ only in parameter values (e.g. network weights) share the compile.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from rvdjax.config import DispersionConfig, Scenario
from rvdjax.sim import build, closed_loop, devices
from rvdjax.sim import metrics as _metrics
from rvdjax.soa import vectorize
from rvdjax.studies.dispersion import dispersed_rollout, make_draws

__all__ = [
    "SCALAR_METRICS",
    "STAT_METRICS",
    "TIME_METRICS",
    "FINAL_STATE",
    "FINITE_KEYS",
    "STORED_TRAJECTORY_KEYS",
    "rollout_metrics",
    "rollout_outputs",
    "make_rollout",
    "trajectory_times",
    "runner",
    "run_chunk",
]

#: Per-rollout scalar metrics (``rvdjax.sim.metrics.Metrics`` plus ``settling_time``).
SCALAR_METRICS = (
    "final_position_error",
    "final_attitude_error",
    "settling_time",
    "position_settling_time",
    "attitude_settling_time",
    "reach_time",
    "delta_v",
    "torque_impulse",
    "force_chattering",
    "torque_chattering",
    "max_force",
    "max_torque",
    "max_axis_force",
    "max_axis_torque",
    "max_wheel_momentum",
    "propellant",
    "docking_time",
    "corridor_violation_time",
    "keep_out_clearance",
)
#: Per-rollout final state errors (vectors).
FINAL_STATE = ("final_rel_position", "final_rho", "final_sigma")
#: Arrays that must be finite (with ``finite``, every trajectory array) for a finite rollout.
FINITE_KEYS = (
    "final_position_error",
    "final_attitude_error",
    "final_rel_position",
    "final_rho",
    "final_sigma",
    "delta_v",
    "torque_impulse",
    "force_chattering",
    "torque_chattering",
)
#: Metrics summarised in summary.json.
STAT_METRICS = SCALAR_METRICS
#: Times that are ``inf`` when never settled / reached.
TIME_METRICS = (
    "settling_time",
    "position_settling_time",
    "attitude_settling_time",
    "reach_time",
    "docking_time",
)
#: The decimated trajectory arrays a sweep stores per rollout (``dispersion.trajectory``).
STORED_TRAJECTORY_KEYS = ("traj_rel_position", "traj_attitude_error", "traj_s", "traj_s_true")


def rollout_metrics(tr: closed_loop.Trajectory, c: _metrics.Criteria, band) -> dict:
    """The per-rollout metrics of a sweep (module doc), ``finite`` and the final state errors.

    Pure and vmappable; ``c``: the thresholds and geometry (``rvdjax.sim.build.criteria``),
    ``band`` ``[6]``: the reach band (``rvdjax.sim.criteria.reach_band``).
    """
    m = _metrics.metrics(tr, c, reach_band=band)
    out = {k: getattr(m, k) for k in SCALAR_METRICS if k != "settling_time"}
    out["settling_time"] = jnp.maximum(m.position_settling_time, m.attitude_settling_time)
    out.update(
        finite=m.finite,
        final_rel_position=tr.final_rel_position,
        final_rho=tr.final_rho,
        final_sigma=tr.final.rel.sigma,
    )
    return out


def rollout_outputs(
    tr: closed_loop.Trajectory, dr: dict, d: DispersionConfig, c: _metrics.Criteria, band
) -> dict:
    """What a sweep stores of one rollout: :func:`rollout_metrics`, the draws ``dr`` as
    ``draw_*`` and the decimated trajectory ``traj_*`` (if ``d.trajectory``)."""
    out = rollout_metrics(tr, c, band)
    twist_on = any(x > 0 for x in d.twist_std)
    out.update(
        draw_pose_xi=dr["pose_xi"],
        draw_twist=dr["twist"] if twist_on else jnp.zeros_like(dr["twist"]),
        draw_mass_factor=dr["mass_factor"],
        draw_inertia_factor=dr["inertia_factor"],
        draw_disturbance_scale=dr["disturbance_scale"],
        draw_disturbance_phase=dr["disturbance_phase"],
    )
    if d.trajectory:
        every = d.trajectory_every
        out["traj_rel_position"] = tr.rel_position[::every]
        out["traj_attitude_error"] = tr.attitude_error[::every]
        out["traj_s"] = tr.s[::every]
        out["traj_s_true"] = tr.s_true[::every]
    return out


def make_rollout(scn: Scenario) -> Callable[..., dict]:
    """``rollout(sim, band, base_key, index) -> dict`` of :func:`rollout_outputs` (pure,
    jit/vmap-able).

    ``sim``: the nominal simulation of ``scn`` with its controller (``build.simulation``);
    ``band`` ``[6]``: the reach band; ``base_key = jax.random.key(seed)``. The draws and the
    criteria (``build.criteria``) come from ``scn``.
    """
    d, c = scn.dispersion, build.criteria(scn)
    draws = make_draws(scn)

    def rollout(sim, band, base_key, index) -> dict:
        tr, dr = dispersed_rollout(sim, draws, d, base_key, index)
        return rollout_outputs(tr, dr, d, c, band)

    return rollout


def trajectory_times(scn: Scenario) -> np.ndarray:
    """Times (s) of the stored decimated trajectory samples."""
    n = build.horizon_steps(scn)
    k = np.arange(0, n, scn.sim.save_every, dtype=np.float64)[:: scn.dispersion.trajectory_every]
    return k * np.float64(scn.sim.dt)


_RUNNERS: OrderedDict = OrderedDict()
_RUNNERS_MAX = 8


def runner(scn: Scenario, devs: Sequence[Any], engine: str = "vmap"):
    """``(jitted chunk function, batch sharding, replicated sharding)``, cached per scenario,
    devices and ``engine`` (``rvdjax.core.batching.ENGINES``; ``jax.jit`` compiles once per
    structure of the simulation argument, i.e. per controller type and static fields).
    The function is
    ``f(sim, band, base_key, indices) -> {name: [len(indices), ...]}``."""
    vectorise = vectorize(engine)
    key = (scn, tuple(devs), engine)
    hit = _RUNNERS.get(key)
    if hit is not None:
        _RUNNERS.move_to_end(key)
        return hit
    batched = vectorise(make_rollout(scn), in_axes=(None, None, None, 0))
    batch, rep = devices.batch_shardings(devs)
    fn = jax.jit(
        jax.shard_map(
            batched,
            mesh=batch.mesh,
            in_specs=(P(), P(), P(), P(devices.BATCH_AXIS)),
            out_specs=P(devices.BATCH_AXIS),
            check_vma=False,  # diffrax's internal while loops carry unvarying zeros
        )
    )
    hit = (fn, batch, rep)
    _RUNNERS[key] = hit
    while len(_RUNNERS) > _RUNNERS_MAX:
        _RUNNERS.popitem(last=False)
    return hit


def run_chunk(
    run, sim: closed_loop.Simulation, band, base_key, lo: int, hi: int, padded: int
) -> dict[str, np.ndarray]:
    """Rollouts ``lo .. hi - 1`` (padded to ``padded`` indices, the padding dropped) as numpy
    arrays, with ``index`` (int64)."""
    fn, batch_sharding, rep_sharding = run
    idx = np.arange(lo, lo + padded, dtype=np.int32)  # padding past hi is computed and dropped
    out = fn(
        jax.device_put(sim, rep_sharding),
        jax.device_put(band, rep_sharding),
        jax.device_put(base_key, rep_sharding),
        jax.device_put(idx, batch_sharding),
    )
    out = jax.device_get(out)
    res = {k: np.asarray(v)[: hi - lo] for k, v in out.items()}
    res["index"] = idx[: hi - lo].astype(np.int64)
    return res
