"""Benchmark workloads, the NumPy/SciPy baselines, and the set behind ``rvdjax bench``.

The standard workload (issue 8) is the paper scenario with its measurement noise on, a 10 s
horizon at 100 Hz control (``sim.horizon = 10``, ``sim.dt = 0.01``: 1000 control periods of
one step of the default ``rk4`` solver), float32 or float64. A batch of rollouts differs in
the noise key only (``jax.random.split``), which is the Monte Carlo the library is built for.

What is timed:

* **forward**: ``jax.jit(jax.vmap(simulate))`` reduced to per-rollout scalars (final errors,
  tracking-error integral, delta-V, ...), the batch axis sharded over ``devices`` with a
  ``Mesh`` / ``NamedSharding``; a device's share above ``chunk`` rollouts runs as
  ``jax.lax.map`` over vmapped chunks (:func:`forward_fn`). Compile time is measured apart
  (ahead-of-time ``lower().compile()``), then the first call and the median of ``repeats``
  later calls.
* **gradient**: ``jax.value_and_grad`` of a tuning-style objective (:func:`objective`: mean
  over rollouts of the integral of ``|rel_position|^2 + attitude_error^2`` plus
  ``EFFORT_WEIGHT (delta_v + torque_impulse)``) with respect to ``sim.params.gains``, against
  the same objective's forward pass; XLA's buffer assignment gives the peak memory of each.
* **baselines** (same scenario, controller and noise model, written in NumPy the way a SciPy
  or MATLAB user would, in absolute ECI coordinates, float64): ``scipy.integrate.solve_ivp``
  (RK45) in a Python loop over the control periods (:func:`scipy_rollout`), and a
  NumPy-vectorised fixed-step RK4 over the whole batch (:func:`numpy_rk4_batch`).
  ``tests/test_bench.py`` checks that both agree with ``closed_loop.simulate`` fed the same
  noise draws (:func:`pose_noise_jax`), so the comparison is apples to apples.

``rvdjax bench --quick`` runs a small set (float32, one batch, one gradient batch, one SciPy
rollout) in about a minute on 2 cores; without ``--quick`` it runs batches 1-4096 in float32
and float64 and the gradient at batch 64 and 1024. The scripts in ``benchmarks/`` run the
full sweeps (batch 16384, 1 and 2 CPU devices, scaling in horizon) and write JSON, markdown
and PNG files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import dataclass

import numpy as np

from rvdjax._io import atomic_write_json, json_value

__all__ = [
    "EFFORT_WEIGHT",
    "QUICK",
    "NumpyModel",
    "workload",
    "simulation",
    "configure_cpu_devices",
    "rollout_summary",
    "rollout_cost",
    "objective",
    "forward_fn",
    "gradient_fns",
    "measure_forward",
    "measure_gradient",
    "numpy_model",
    "absolute_state",
    "initial_absolute",
    "plant_rhs",
    "control",
    "scipy_rollout",
    "numpy_rk4_batch",
    "pose_noise_jax",
    "pose_noise_numpy",
    "measure_scipy",
    "measure_numpy_batch",
    "environment",
    "run_bench",
    "register_cli",
    "run_cli",
]

#: Weight of the control-effort term ``delta_v + torque_impulse`` in :func:`objective`.
EFFORT_WEIGHT = 0.1

#: Forward batches larger than this per device run as ``lax.map`` over vmapped chunks of it
#: (:func:`forward_fn`), which keeps the loop's working set in cache: on the 2-core test
#: machine (2 devices, batch 4096, float32) chunks of 1024 ran at 810 rollouts/s against
#: 700-750 for 512, 2048 or one vmap.
DEFAULT_CHUNK = 1024

#: ``rvdjax bench`` does not run a gradient whose XLA memory estimate exceeds this (bytes).
GRAD_MAX_BYTES = 8 * 2**30

#: The quick set (``rvdjax bench --quick``).
QUICK = {
    "dtype": "float32",
    "batch": 1024,
    "grad_batch": 128,
    "scipy_rollouts": 1,
    "numpy_batch": 256,
    "repeats": 3,
}

#: The default set (``rvdjax bench`` without ``--quick``).
STANDARD = {
    "dtypes": ("float32", "float64"),
    "batches": (1, 64, 1024, 4096),
    "grad_batches": (64, 1024),
    "scipy_rollouts": 3,
    "numpy_batch": 1024,
    "repeats": 3,
}


# ------------------------------------------------------------------------------- workload


def workload(dtype: str = "float32", horizon: float = 10.0, dt: float = 0.01, overrides=()):
    """The standard workload as a ``Scenario``: the paper's, noise on, ``horizon`` at ``dt``."""
    from rvdjax.config import Scenario

    scn = Scenario.paper().with_overrides(
        [f"sim.horizon={horizon!r}", f"sim.dt={dt!r}", f'sim.dtype="{dtype}"', *overrides]
    )
    return scn


def simulation(scn):
    """``build.simulation`` without the sampled-stability warning (benchmarks only time)."""
    from rvdjax import build

    return build.simulation(scn, warn=False)


def configure_cpu_devices(k: int | None) -> int:
    """Expose ``k`` CPU devices (default: one per core) if JAX has not started; returns the count.

    XLA runs one CPU device on about one core, so sharding over ``k`` devices is how a
    rollout batch uses ``k`` cores. Once JAX has started (or when ``XLA_FLAGS`` already sets
    a device count) this only reports what is there.
    """
    import jax

    if k is not None and k < 1:
        raise ValueError(f"--cpu-devices = {k} is invalid: need >= 1")
    if k is None and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        affinity = getattr(os, "sched_getaffinity", None)
        k = len(affinity(0)) if affinity else (os.cpu_count() or 1)
    if k is not None:
        try:
            jax.config.update("jax_num_cpu_devices", int(k))
        except RuntimeError:  # JAX already started
            pass
    return len(jax.devices())


# ------------------------------------------------------------------------- JAX functions


def rollout_summary(sim, key) -> dict:
    """One rollout reduced to scalars (what a Monte Carlo sweep keeps). Jittable, vmappable."""
    import jax.numpy as jnp

    from rvdjax import closed_loop

    tr = closed_loop.simulate(sim, key)
    pos = jnp.linalg.norm(tr.rel_position, axis=-1)
    return {
        "final_position_error": jnp.linalg.norm(tr.final_rel_position),
        "final_attitude_error": tr.final_attitude_error,
        "max_position_error": jnp.max(pos),
        "tracking_cost": jnp.sum(pos * pos + tr.attitude_error**2) * sim.dt,
        "delta_v": tr.delta_v,
        "torque_impulse": tr.torque_impulse,
        "chattering": tr.chattering,
    }


def rollout_cost(sim, key):
    """Tuning-style cost of one rollout: ``int (|p|^2 + theta^2) dt + w (delta_v + impulse)``."""
    from rvdjax import closed_loop

    tr = closed_loop.simulate(sim, key)
    track = (tr.rel_position**2).sum(-1) + tr.attitude_error**2
    return track.sum() * sim.dt + EFFORT_WEIGHT * (tr.delta_v + tr.torque_impulse)


def objective(gains, sim, keys, chunk: int | None = None):
    """Mean :func:`rollout_cost` over the keys with the SMC gains replaced by ``gains``.

    ``chunk``: evaluate the rollouts as ``jax.lax.map`` over vmapped chunks of this size
    (same value; see :func:`forward_fn`).
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    sim = eqx.tree_at(lambda s: s.params.gains, sim, gains)
    if chunk is None:
        return jnp.mean(jax.vmap(rollout_cost, in_axes=(None, 0))(sim, keys))
    return jnp.mean(jax.lax.map(lambda k: rollout_cost(sim, k), keys, batch_size=chunk))


_FORWARD: dict = {}
_GRADIENT: dict = {}


def _mesh(devices):
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(devices, dtype=object), ("batch",))
    return NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())


def forward_fn(devices, chunk: int | None = None):
    """``(f, batch_sharding, replicated)``: ``f(sim, keys)`` = vmapped :func:`rollout_summary`.

    ``chunk=None``: one ``jax.vmap`` over the whole batch, partitioned over ``devices`` by
    ``jit`` with ``NamedSharding`` inputs. ``chunk=C``: each device runs its share of the
    batch as ``jax.lax.map(..., batch_size=C)`` (sequential chunks of ``C`` vmapped rollouts,
    under ``shard_map``), which keeps the loop body's working set in cache.
    """
    import jax
    from jax.sharding import PartitionSpec as P

    key = (tuple(devices), chunk)
    if key not in _FORWARD:
        batch, rep = _mesh(devices)
        vm = jax.vmap(rollout_summary, in_axes=(None, 0))
        if chunk is None:
            f = jax.jit(vm, in_shardings=(rep, batch), out_shardings=batch)
        else:

            def local(sim, keys):
                return jax.lax.map(lambda k: rollout_summary(sim, k), keys, batch_size=chunk)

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


def gradient_fns(devices, chunk: int | None = None):
    """``(objective_fn, value_and_grad_fn, batch_sharding, replicated)`` over ``devices``.

    Data parallel: each device differentiates the mean over its share of the keys
    (``shard_map``) and the shares are averaged once (``pmean``). Left to ``jit``'s
    partitioner, the gradient w.r.t. the replicated gains was reduced across devices inside
    the backward loop, and 2 devices ran the gradient only ~1.3x faster than one.
    """
    import functools

    import jax
    from jax.sharding import PartitionSpec as P

    key = (tuple(devices), chunk)
    if key not in _GRADIENT:
        batch, rep = _mesh(devices)
        obj = functools.partial(objective, chunk=chunk)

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


def _memory(compiled) -> dict:
    """XLA's buffer-assignment sizes (bytes) of a compiled executable (``None`` if unknown)."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        ma = None
    if ma is None:
        return {"temp_bytes": None, "peak_bytes": None}
    temp = int(ma.temp_size_in_bytes)
    peak = temp + int(ma.argument_size_in_bytes) + int(ma.output_size_in_bytes)
    peak -= int(getattr(ma, "alias_size_in_bytes", 0) or 0)
    return {"temp_bytes": temp, "peak_bytes": peak}


def _proc_status_kib(field: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return None


def rss_mb() -> float | None:
    """Current resident set size of this process (MiB; Linux only, else ``None``)."""
    kib = _proc_status_kib("VmRSS")
    return None if kib is None else kib / 1024.0


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (``VmHWM``) of this process; ``False`` if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_since_reset_mb() -> float | None:
    kib = _proc_status_kib("VmHWM")
    return None if kib is None else kib / 1024.0


def _timed(fn, args, repeats: int, max_bytes: float | None = None) -> dict:
    """Ahead-of-time compile, first call, then ``repeats`` later calls of a jitted ``fn``.

    Memory: XLA's buffer assignment of the executable (``peak_bytes``: arguments, outputs
    and temporaries) and, on Linux, the process's resident memory before the calls and its
    peak during them (``run_peak_rss_mb``; the peak mark is reset after compiling). If
    ``max_bytes`` is given and XLA's estimate exceeds it, nothing is run (``skipped``).
    """
    import jax

    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t1 = time.perf_counter()
    mem = _memory(compiled)
    res = {"compile_s": t1 - t0, **mem}
    if max_bytes is not None and mem["peak_bytes"] is not None and mem["peak_bytes"] > max_bytes:
        res["skipped"] = f"XLA peak estimate {mem['peak_bytes'] / 2**30:.1f} GiB > limit"
        return res
    res["rss_before_run_mb"] = rss_mb()
    have_reset = reset_peak_rss()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    t2 = time.perf_counter()  # first call = compile + first run
    times = []
    for _ in range(max(1, repeats)):
        s = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - s)
    res.update(
        {
            "first_run_s": t2 - t1,
            "median_s": statistics.median(times),
            "times_s": times,
            "run_peak_rss_mb": peak_rss_since_reset_mb() if have_reset else None,
            "_out": out,
        }
    )
    res["first_call_s"] = res["compile_s"] + res["first_run_s"]
    return res


def _padded(batch: int, n_devices: int) -> int:
    return n_devices * math.ceil(batch / n_devices)


def _keys(seed: int, n: int):
    import jax

    return jax.random.split(jax.random.key(seed), n)


def measure_forward(
    scn, batch: int, devices=None, repeats: int = 3, seed: int = 0, chunk: int | None = None
) -> dict:
    """Forward throughput of ``batch`` rollouts of ``scn`` sharded over ``devices``.

    A batch that does not divide among the devices is padded (the padding is computed and
    not counted). ``chunk``: see :func:`forward_fn` (only used when a device's share of the
    batch exceeds it). Returns times (s), ``rollouts_per_s``, ``steps_per_s`` (control
    periods of all rollouts per second) and XLA's memory estimate.
    """
    import jax

    devices = list(jax.devices() if devices is None else devices)
    sim = simulation(scn)
    if chunk is not None and math.ceil(batch / len(devices)) <= chunk:
        chunk = None  # one chunk per device: the plain vmap
    f, batch_sh, rep = forward_fn(devices, chunk)
    padded = _padded(batch, len(devices))
    keys = jax.device_put(_keys(seed, padded), batch_sh)
    sim = jax.device_put(sim, rep)
    r = _timed(f, (sim, keys), repeats)
    out = r.pop("_out")
    finite = bool(np.all(np.isfinite(np.asarray(out["final_position_error"]))))
    return {
        "dtype": scn.sim.dtype,
        "batch": batch,
        "padded_batch": padded,
        "devices": len(devices),
        "chunk": chunk,
        "n_steps": sim.n_steps,
        "horizon_s": sim.n_steps * float(scn.sim.dt),
        **r,
        "rollouts_per_s": batch / r["median_s"],
        "steps_per_s": batch * sim.n_steps / r["median_s"],
        "finite": finite,
        "mean_final_position_error": float(np.mean(np.asarray(out["final_position_error"]))),
    }


def measure_gradient(
    scn,
    batch: int,
    devices=None,
    repeats: int = 3,
    seed: int = 0,
    max_bytes: float | None = None,
    parts=("forward", "gradient"),
    chunk: int | None = None,
    checkpoint: bool = False,
) -> dict:
    """Time and memory of ``value_and_grad(objective)`` against ``objective`` alone.

    ``max_bytes``: do not run an executable whose XLA memory estimate exceeds it (its compile
    time and estimate are still reported). ``parts``: which of the two to measure.
    ``chunk``: :func:`objective`'s chunking, used on a single device for batches above it.
    ``checkpoint``: run with ``Simulation.checkpoint`` (``jax.checkpoint`` on each step).
    """
    import dataclasses

    import jax

    devices = list(jax.devices() if devices is None else devices)
    sim = simulation(scn)
    if checkpoint:
        sim = dataclasses.replace(sim, checkpoint=True)
    if chunk is not None and (len(devices) > 1 or batch <= chunk):
        chunk = None
    fwd, vg, batch_sh, rep = gradient_fns(devices, chunk)
    padded = _padded(batch, len(devices))
    keys = jax.device_put(_keys(seed, padded), batch_sh)
    sim = jax.device_put(sim, rep)
    gains = sim.params.gains
    res = {
        "dtype": scn.sim.dtype,
        "batch": batch,
        "padded_batch": padded,
        "devices": len(devices),
        "chunk": chunk,
        "checkpoint": bool(checkpoint),
        "n_steps": sim.n_steps,
    }
    value = gval = grads = None
    if "forward" in parts:
        rf = _timed(fwd, (gains, sim, keys), repeats, max_bytes)
        value = float(rf.pop("_out")) if "_out" in rf else None
        res["forward"] = rf
    if "gradient" in parts:
        rg = _timed(vg, (gains, sim, keys), repeats, max_bytes)
        if "_out" in rg:
            gval, grads = rg.pop("_out")
        res["gradient"] = rg
        if rg["temp_bytes"] is not None:
            res["grad_temp_bytes_per_rollout_step"] = rg["temp_bytes"] / (padded * sim.n_steps)
    rf, rg = res.get("forward", {}), res.get("gradient", {})
    if "median_s" in rf and "median_s" in rg:
        res["grad_over_forward"] = rg["median_s"] / rf["median_s"]
    if rf.get("peak_bytes") and rg.get("peak_bytes"):
        res["memory_ratio"] = rg["peak_bytes"] / rf["peak_bytes"]
    if grads is not None:
        leaves = [np.asarray(x) for x in jax.tree.leaves(grads)]
        res["objective"] = float(gval)
        if value is not None:
            res["objective_matches"] = bool(np.isclose(value, float(gval), rtol=1e-5))
        res["grad_finite"] = bool(all(np.all(np.isfinite(x)) for x in leaves))
        res["grad_norm"] = float(np.sqrt(sum(float(np.sum(x * x)) for x in leaves)))
    elif value is not None:
        res["objective"] = value
    return res


# ------------------------------------------------------------------- NumPy: the model


@dataclass(frozen=True)
class NumpyModel:
    """Everything the NumPy baselines need, as float64 NumPy values (from a ``Simulation``)."""

    mu: float
    j2: float
    r_e: float
    include_j2: bool
    gravity_gradient: bool
    J_t: np.ndarray
    m_t: float
    J_c: np.ndarray
    m_c: float
    # the controller's nominal model
    mu_n: float
    j2_n: float
    r_e_n: float
    include_j2_n: bool
    gravity_gradient_n: bool
    J_t_n: np.ndarray
    J_c_n: np.ndarray
    m_c_n: float
    D: np.ndarray
    target_port: np.ndarray
    chaser_port: np.ndarray
    k1: float
    k2: float
    l1: float
    l2: float
    ks1: np.ndarray
    ks2: np.ndarray
    force_limit: float
    torque_limit: float
    q1_epsilon: float
    dist_kind: str
    dist_amplitude: np.ndarray
    dist_frequency: np.ndarray
    dist_phase: np.ndarray
    dist_on_target: bool
    pose_factor: np.ndarray
    noise_pose: bool
    dt: float
    n_steps: int

    @property
    def J_t_inv(self):
        return np.linalg.inv(self.J_t)

    @property
    def J_c_inv(self):
        return np.linalg.inv(self.J_c)


def numpy_model(sim) -> NumpyModel:
    """The ``NumpyModel`` of a ``Simulation`` (sampled mode, pose noise only)."""
    if sim.mode != "sampled":
        raise ValueError("the NumPy baselines implement sim.mode = 'sampled' only")
    if sim.noise.twist:
        raise ValueError("the NumPy baselines implement pose noise only (noise.twist = false)")
    if sim.disturbance.kind not in ("none", "sinusoid", "constant"):
        raise ValueError(f"the NumPy baselines do not implement disturbance {sim.disturbance.kind}")
    f = lambda x: np.asarray(x, dtype=np.float64)
    s = lambda x: float(np.asarray(x, dtype=np.float64))
    six = lambda x: np.broadcast_to(f(x), (6,)).copy()
    g, gn = sim.plant.gravity, sim.params.model.gravity
    p, gains = sim.params, sim.params.gains
    return NumpyModel(
        mu=s(g.mu),
        j2=s(g.j2),
        r_e=s(g.r_e),
        include_j2=g.include_j2,
        gravity_gradient=g.gravity_gradient,
        J_t=f(sim.plant.target.inertia),
        m_t=s(sim.plant.target.mass),
        J_c=f(sim.plant.chaser.inertia),
        m_c=s(sim.plant.chaser.mass),
        mu_n=s(gn.mu),
        j2_n=s(gn.j2),
        r_e_n=s(gn.r_e),
        include_j2_n=gn.include_j2,
        gravity_gradient_n=gn.gravity_gradient,
        J_t_n=f(p.model.target.inertia),
        J_c_n=f(p.model.chaser.inertia),
        m_c_n=s(p.model.chaser.mass),
        D=f(sim.D),
        target_port=f(sim.target_port),
        chaser_port=f(sim.chaser_port),
        k1=s(gains.k1),
        k2=s(gains.k2),
        l1=s(gains.l1),
        l2=s(gains.l2),
        ks1=six(gains.ks1),
        ks2=six(gains.ks2),
        force_limit=s(p.force_limit),
        torque_limit=s(p.torque_limit),
        q1_epsilon=s(p.q1_epsilon),
        dist_kind=sim.disturbance.kind,
        dist_amplitude=six(sim.disturbance.amplitude),
        dist_frequency=six(sim.disturbance.frequency),
        dist_phase=six(sim.disturbance.phase),
        dist_on_target=sim.disturbance.on_target,
        pose_factor=f(sim.noise.pose_factor),
        noise_pose=sim.noise.pose,
        dt=s(sim.dt),
        n_steps=int(sim.n_steps),
    )


# -------------------------------------------------------------- NumPy: SO(3) and SE(3)
# Batched over leading axes. Small angles use Taylor series (theta < 1e-2 or 0.1, where the
# truncation error is below float64 rounding of the closed forms).


def _mv(A, x):
    return np.einsum("...ij,...j->...i", A, x)


def _mT(A):
    return np.swapaxes(A, -1, -2)


def _hat(w):
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = np.zeros_like(x)
    return np.stack(
        [np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2
    )


def _theta(w):
    t2 = np.sum(w * w, axis=-1)
    return t2, np.sqrt(t2)


def _coef(t2, t, closed, series, switch):
    small = t < switch
    ts = np.where(small, 1.0, t)
    with np.errstate(all="ignore"):
        c = closed(ts)
    poly = np.zeros_like(t2)
    for a in reversed(series):
        poly = poly * t2 + a
    return np.where(small, poly, c)


def _ca(t2, t):  # sin t / t
    return _coef(t2, t, lambda s: np.sin(s) / s, [1, -1 / 6, 1 / 120, -1 / 5040], 1e-2)


def _cb(t2, t):  # (1 - cos t) / t^2
    return _coef(t2, t, lambda s: (1 - np.cos(s)) / s**2, [1 / 2, -1 / 24, 1 / 720], 1e-2)


def _cc(t2, t):  # (t - sin t) / t^3
    return _coef(t2, t, lambda s: (s - np.sin(s)) / s**3, [1 / 6, -1 / 120, 1 / 5040], 1e-1)


def _cd(t2, t):  # 1/t^2 - (1 + cos t) / (2 t sin t)
    return _coef(
        t2,
        t,
        lambda s: 1 / s**2 - (1 + np.cos(s)) / (2 * s * np.sin(s)),
        [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600],
        1e-1,
    )


def _cc2(t2, t):  # (t^2 + 2 cos t - 2) / (2 t^4)
    return _coef(
        t2,
        t,
        lambda s: (s**2 + 2 * np.cos(s) - 2) / (2 * s**4),
        [1 / 24, -1 / 720, 1 / 40320, -1 / 3628800],
        1e-1,
    )


def _cc3(t2, t):  # (2 t - 3 sin t + t cos t) / (2 t^5)
    return _coef(
        t2,
        t,
        lambda s: (2 * s - 3 * np.sin(s) + s * np.cos(s)) / (2 * s**5),
        [1 / 120, -1 / 2520, 1 / 120960, -1 / 9979200],
        1e-1,
    )


def _so3_exp(w):
    t2, t = _theta(w)
    S = _hat(w)
    return np.eye(3) + _ca(t2, t)[..., None, None] * S + _cb(t2, t)[..., None, None] * (S @ S)


def _so3_left_jacobian(w):
    t2, t = _theta(w)
    S = _hat(w)
    return np.eye(3) + _cb(t2, t)[..., None, None] * S + _cc(t2, t)[..., None, None] * (S @ S)


def _so3_left_jacobian_inv(w):
    t2, t = _theta(w)
    S = _hat(w)
    return np.eye(3) - 0.5 * S + _cd(t2, t)[..., None, None] * (S @ S)


def _so3_log(R):
    u = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        -1,
    )  # sin(theta) n
    s = np.linalg.norm(u, axis=-1)
    c = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = np.arctan2(s, c)
    small = s < 1e-6
    with np.errstate(all="ignore"):
        ratio = np.where(small, 1.0 + s * s / 6.0, theta / np.where(small, 1.0, s))
    phi = ratio[..., None] * u
    near_pi = c < -0.5  # axis from the symmetric part (1 - c) n n^T
    if np.any(near_pi):
        B = 0.5 * (R + _mT(R)) - c[..., None, None] * np.eye(3)
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.sum(n * u, axis=-1) < 0, -1.0, 1.0)
        phi = np.where(near_pi[..., None], (sign * theta)[..., None] * n, phi)
    return phi


def _se3_q(w, v):
    t2, t = _theta(w)
    F, P = _hat(w), _hat(v)
    FP, PF = F @ P, P @ F
    FPF = FP @ F
    c1, c2, c3 = (f(t2, t)[..., None, None] for f in (_cc, _cc2, _cc3))
    return (
        0.5 * P + c1 * (FP + PF + FPF) + c2 * (F @ FP + PF @ F - 3 * FPF) + c3 * (FPF @ F + F @ FPF)
    )


def _se3_right_jacobian_inv_apply(xi, x):
    """``J_r^-1(xi) x`` = ``J_l^-1(-xi) x`` (rotation first), without forming the 6x6 matrix."""
    w, v = -xi[..., :3], -xi[..., 3:]
    Ji = _so3_left_jacobian_inv(w)
    a = _mv(Ji, x[..., :3])
    b = _mv(Ji, x[..., 3:]) - _mv(Ji, _mv(_se3_q(w, v), a))
    return np.concatenate([a, b], -1)


def _se3_exp(xi):
    w, v = xi[..., :3], xi[..., 3:]
    return _so3_exp(w), _mv(_so3_left_jacobian(w), v)


def _se3_log(R, p):
    phi = _so3_log(R)
    return np.concatenate([phi, _mv(_so3_left_jacobian_inv(phi), p)], -1)


def _orthonormalize(R):
    return R - 0.5 * R @ (_mT(R) @ R - np.eye(3))


# -------------------------------------------------------------- NumPy: the dynamics
# Absolute state, float64, ``[..., 36]``: target r, v (ECI), R (body -> ECI, row-major),
# w (body); chaser r, v, R, w. Wrenches are [torque; force] in the body frame.

_SLICES = [(0, 3), (3, 6), (6, 15), (15, 18), (18, 21), (21, 24), (24, 33), (33, 36)]


def _unpack(y):
    parts = [y[..., a:b] for a, b in _SLICES]
    parts[2] = parts[2].reshape(y.shape[:-1] + (3, 3))
    parts[6] = parts[6].reshape(y.shape[:-1] + (3, 3))
    return parts


def _pack(rt, vt, Rt, wt, rc, vc, Rc, wc):
    lead = rt.shape[:-1]
    return np.concatenate(
        [rt, vt, Rt.reshape(lead + (9,)), wt, rc, vc, Rc.reshape(lead + (9,)), wc], -1
    )


def _gravity(r, mu, j2, r_e, include_j2):
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    g = -mu * r / rn**3
    if include_j2:
        z2 = (r[..., 2:3] / rn) ** 2
        k = -1.5 * j2 * mu * r_e**2 / rn**5
        g = g + k * r * np.concatenate([1 - 5 * z2, 1 - 5 * z2, 3 - 5 * z2], -1)
    return g


def _gg_torque(R, r, J, mu, on):
    if not on:
        return np.zeros_like(r)
    rb = _mv(_mT(R), r)
    rn = np.linalg.norm(rb, axis=-1, keepdims=True)
    return 3.0 * mu / rn**5 * np.cross(rb, _mv(J, rb))


_SIN_COS = np.array([False, True, False, False, True, False])
_SIN_SIGN = np.array([1.0, 1.0, -1.0, 1.0, 1.0, -1.0])


def _disturbance(t, m: NumpyModel):
    if m.dist_kind == "none":
        return np.zeros(6)
    if m.dist_kind == "constant":
        return m.dist_amplitude.copy()
    theta = m.dist_frequency * t + m.dist_phase
    return m.dist_amplitude * _SIN_SIGN * np.where(_SIN_COS, np.cos(theta), np.sin(theta))


def plant_rhs(t, y, u, m: NumpyModel):
    """Absolute rigid-body dynamics of target and chaser (Eq. 1-3, 6 with NOTES 1), ``[..., 36]``.

    ``u``: control wrench on the chaser ``[..., 6]`` (held over the period). The bounded
    disturbance acts on the chaser (and on the target if ``on_target``).
    """
    rt, vt, Rt, wt, rc, vc, Rc, wc = _unpack(y)
    d = _disturbance(t, m)
    Mt = _gg_torque(Rt, rt, m.J_t, m.mu, m.gravity_gradient)
    at = _gravity(rt, m.mu, m.j2, m.r_e, m.include_j2)
    if m.dist_on_target:
        Mt = Mt + d[:3]
        at = at + _mv(Rt, np.broadcast_to(d[3:], rt.shape)) / m.m_t
    wt_dot = _mv(m.J_t_inv, np.cross(_mv(m.J_t, wt), wt) + Mt)
    Mc = _gg_torque(Rc, rc, m.J_c, m.mu, m.gravity_gradient) + u[..., :3] + d[:3]
    Fc = u[..., 3:] + d[3:]
    ac = _gravity(rc, m.mu, m.j2, m.r_e, m.include_j2) + _mv(Rc, Fc) / m.m_c
    wc_dot = _mv(m.J_c_inv, np.cross(_mv(m.J_c, wc), wc) + Mc)
    return _pack(vt, at, Rt @ _hat(wt), wt_dot, vc, ac, Rc @ _hat(wc), wc_dot)


def absolute_state(x) -> np.ndarray:
    """The absolute float64 state ``[36]`` of a ``PlantState`` (target state, ``h``, ``sigma``)."""
    f = lambda a: np.asarray(a, dtype=np.float64)
    rt, vt, Rt, wt = f(x.target.r), f(x.target.v), f(x.target.R), f(x.target.omega)
    Rh, ph, sigma = f(x.rel.R), f(x.rel.p), f(x.rel.sigma)
    Rc = Rt @ Rh
    rc = rt + Rt @ ph
    wc = sigma[:3] + Rh.T @ wt
    u = Rh @ sigma[3:]  # dp_h/dt in the target frame
    vc = vt + Rt @ (u + np.cross(wt, ph))
    return _pack(rt, vt, Rt, wt, rc, vc, Rc, wc)


def initial_absolute(sim) -> np.ndarray:
    """``absolute_state(sim.x0)``."""
    return absolute_state(sim.x0)


def _relative(y):
    """``(R_h, p_h, sigma)`` of an absolute state (NOTES 2-3), and the target's parts."""
    rt, vt, Rt, wt, rc, vc, Rc, wc = _unpack(y)
    Rh = _mT(Rt) @ Rc
    ph = _mv(_mT(Rt), rc - rt)
    vbt = _mv(_mT(Rt), vt)
    sw = wc - _mv(_mT(Rh), wt)
    sv = _mv(_mT(Rc), vc) - _mv(_mT(Rh), vbt + np.cross(wt, ph))
    return Rh, ph, np.concatenate([sw, sv], -1), (rt, vt, Rt, wt)


def _sig(x, l):
    return np.sign(x) * np.abs(x) ** l


def _drift(target, Rh, ph, sigma, m: NumpyModel):
    """``a(x)`` of the nominal model by the corrected Eq. 15 (NOTES 4), absolute quantities.

    ``I_c sigma_dot = ad_{xi_c}^T I_c xi_c + phi_g + I_c (ad_sigma Ad_{h^-1} xi_t -
    Ad_{h^-1} xi_t_dot)`` with no control and no disturbance (the controller's model).
    """
    rt, vt, Rt, wt = target
    vbt = _mv(_mT(Rt), vt)
    Mt = _gg_torque(Rt, rt, m.J_t_n, m.mu_n, m.gravity_gradient_n)
    wt_dot = _mv(np.linalg.inv(m.J_t_n), np.cross(_mv(m.J_t_n, wt), wt) + Mt)
    vbt_dot = np.cross(vbt, wt) + _mv(
        _mT(Rt), _gravity(rt, m.mu_n, m.j2_n, m.r_e_n, m.include_j2_n)
    )
    RhT = _mT(Rh)

    def ad_inv(w, v):  # Ad_{h^-1} [w; v] = [R^T w; R^T (v + w x p)]
        return _mv(RhT, w), _mv(RhT, v + np.cross(w, ph))

    aw, av = ad_inv(wt, vbt)  # Ad_{h^-1} xi_t
    dw, dv = ad_inv(wt_dot, vbt_dot)
    sw, sv = sigma[..., :3], sigma[..., 3:]
    wc, vc = sw + aw, sv + av  # xi_c
    Rc = Rt @ Rh
    rc = rt + _mv(Rt, ph)
    Mg = _gg_torque(Rc, rc, m.J_c_n, m.mu_n, m.gravity_gradient_n)
    Fg = m.m_c_n * _mv(_mT(Rc), _gravity(rc, m.mu_n, m.j2_n, m.r_e_n, m.include_j2_n))
    # ad_sigma [aw; av] = [sw x aw; sv x aw + sw x av]
    rot = np.cross(_mv(m.J_c_n, wc), wc) + Mg + _mv(m.J_c_n, np.cross(sw, aw) - dw)
    tra = m.m_c_n * np.cross(vc, wc) + Fg + m.m_c_n * (np.cross(sv, aw) + np.cross(sw, av) - dv)
    return np.concatenate([_mv(np.linalg.inv(m.J_c_n), rot), tra / m.m_c_n], -1)


def control(y, pose_noise, m: NumpyModel):
    """The fixed-time SMC (Eq. 16-18 corrected) on a noisy measurement of ``y``.

    ``pose_noise``: tangent-space draw ``m`` ``[..., 6]`` (``E_noisy = exp(hat m) E``, NOTES 12).
    Returns ``(force, torque, rel_position, attitude_error)``, the last two of the true state.
    """
    Rh, ph, sigma, target = _relative(y)
    RD, pD = m.D[:3, :3], m.D[:3, 3]
    RE = RD.T @ Rh
    pE = _mv(RD.T, ph - pD)
    beta_true = _so3_log(RE)
    if m.noise_pose:
        Rm, pm = _se3_exp(pose_noise)
        RE, pE = Rm @ RE, _mv(Rm, pE) + pm
    rho = _se3_log(RE, pE)
    Rh_n, ph_n = RD @ RE, _mv(RD, pE) + pD  # h = D E_noisy
    s = sigma + m.k1 * _sig(rho, m.l1) + m.k2 * _sig(rho, m.l2)
    r2 = rho * rho + m.q1_epsilon**2
    q = m.k1 * m.l1 * r2 ** (0.5 * (m.l1 - 1)) + m.k2 * m.l2 * r2 ** (0.5 * (m.l2 - 1))
    rho_dot = _se3_right_jacobian_inv_apply(rho, sigma)
    a = _drift(target, Rh_n, ph_n, sigma, m)
    accel = -a - q * rho_dot - m.ks1 * _sig(s, m.l1) - m.ks2 * _sig(s, m.l2)
    torque = np.clip(_mv(m.J_c_n, accel[..., :3]), -m.torque_limit, m.torque_limit)
    force = np.clip(m.m_c_n * accel[..., 3:], -m.force_limit, m.force_limit)
    rel_position = ph + _mv(Rh, m.chaser_port) - m.target_port
    return force, torque, rel_position, np.linalg.norm(beta_true, axis=-1)


def _orthonormalize_state(y):
    rt, vt, Rt, wt, rc, vc, Rc, wc = _unpack(y)
    return _pack(rt, vt, _orthonormalize(Rt), wt, rc, vc, _orthonormalize(Rc), wc)


def _finish(recs, y, m: NumpyModel):
    axis = y.ndim - 1  # records: [N, ...] for one rollout, [B, N, ...] for a batch
    force, torque, pos, att = (np.stack(r, axis) for r in zip(*recs, strict=True))
    _, _, pf, attf = control(y, np.zeros(y.shape[:-1] + (6,)), _no_noise(m))
    return {
        "force": force,
        "torque": torque,
        "rel_position": pos,
        "attitude_error": att,
        "final_rel_position": pf,
        "final_attitude_error": attf,
        "delta_v": np.sum(np.linalg.norm(force, axis=-1), axis=-1) * m.dt / m.m_c,
        "torque_impulse": np.sum(np.linalg.norm(torque, axis=-1), axis=-1) * m.dt,
        "final_state": y,
    }


def _no_noise(m: NumpyModel) -> NumpyModel:
    from dataclasses import replace

    return replace(m, noise_pose=False)


def scipy_rollout(
    m: NumpyModel,
    y0,
    pose_noise,
    n_steps: int | None = None,
    rtol=1e-8,
    atol=1e-8,
    method: str = "RK45",
):
    """One rollout with ``scipy.integrate.solve_ivp`` called once per control period.

    ``pose_noise`` ``[n_steps, 6]``: the measurement draws. The rotation matrices are
    re-orthonormalised after every period (as the JAX integrator does). Returns records
    ``[n_steps, ...]`` (same convention as ``Trajectory``: state before the period) and the
    final errors, ``delta_v``, ``torque_impulse`` and the number of right-hand-side calls.
    """
    from scipy.integrate import solve_ivp

    n = m.n_steps if n_steps is None else n_steps
    y = np.array(y0, dtype=np.float64)
    recs, nfev = [], 0
    for k in range(n):
        t = k * m.dt
        force, torque, pos, att = control(y, pose_noise[k], m)
        u = np.concatenate([torque, force])
        recs.append((force, torque, pos, att))
        sol = solve_ivp(
            plant_rhs, (t, t + m.dt), y, method=method, args=(u, m), rtol=rtol, atol=atol
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {t:g} s: {sol.message}")
        nfev += sol.nfev
        y = _orthonormalize_state(sol.y[:, -1])
    out = _finish(recs, y, m)
    out["nfev"] = nfev
    return out


def numpy_rk4_batch(m: NumpyModel, y0, pose_noise, n_steps: int | None = None, records=True):
    """A batch ``y0 [B, 36]`` with one classical RK4 step per control period, NumPy-vectorised.

    ``pose_noise`` ``[B, n_steps, 6]``. ``records=False`` keeps only the summaries (memory).
    """
    n = m.n_steps if n_steps is None else n_steps
    y = np.array(y0, dtype=np.float64)
    h = m.dt
    recs = []
    dv = np.zeros(y.shape[:-1])
    ti = np.zeros(y.shape[:-1])
    for k in range(n):
        t = k * h
        force, torque, pos, att = control(y, pose_noise[:, k], m)
        u = np.concatenate([torque, force], -1)
        if records:
            recs.append((force, torque, pos, att))
        else:
            dv += np.linalg.norm(force, axis=-1) * h / m.m_c
            ti += np.linalg.norm(torque, axis=-1) * h
        k1 = plant_rhs(t, y, u, m)
        k2 = plant_rhs(t + h / 2, y + h / 2 * k1, u, m)
        k3 = plant_rhs(t + h / 2, y + h / 2 * k2, u, m)
        k4 = plant_rhs(t + h, y + h * k3, u, m)
        y = _orthonormalize_state(y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    if records:
        return _finish(recs, y, m)
    _, _, pf, attf = control(y, np.zeros(y.shape[:-1] + (6,)), _no_noise(m))
    return {
        "final_rel_position": pf,
        "final_attitude_error": attf,
        "delta_v": dv,
        "torque_impulse": ti,
        "final_state": y,
    }


def pose_noise_jax(sim, key, n_steps: int | None = None) -> np.ndarray:
    """The pose-noise draws ``m_k`` that ``closed_loop.simulate(sim, key)`` uses, ``[n, 6]``.

    Mirrors ``closed_loop.measure``: ``m_k = pose_factor @ normal(split(fold_in(key, k))[0])``.
    """
    import jax
    import jax.numpy as jnp

    n = sim.n_steps if n_steps is None else n_steps
    dtype = sim.x0.rel.sigma.dtype

    def one(k):
        k_pose, _ = jax.random.split(jax.random.fold_in(key, k))
        return sim.noise.pose_factor @ jax.random.normal(k_pose, (6,), dtype)

    return np.asarray(jax.jit(jax.vmap(one))(jnp.arange(n, dtype=jnp.int32)), np.float64)


def pose_noise_numpy(m: NumpyModel, rng, batch: int, n_steps: int | None = None):
    """Pose-noise draws of the same distribution from a NumPy ``Generator``, ``[B, n, 6]``."""
    n = m.n_steps if n_steps is None else n_steps
    return rng.standard_normal((batch, n, 6)) @ m.pose_factor.T


def measure_scipy(sim, rollouts: int = 1, seed: int = 0, rtol=1e-8, atol=1e-8) -> dict:
    """Rollouts/s of the ``solve_ivp`` loop (one core, float64)."""
    m = numpy_model(sim)
    y0 = initial_absolute(sim)
    noise = pose_noise_numpy(m, np.random.default_rng(seed), rollouts)
    scipy_rollout(m, y0, noise[0], n_steps=min(5, m.n_steps), rtol=rtol, atol=atol)  # warm-up
    times, nfev, final = [], [], []
    for i in range(rollouts):
        t0 = time.perf_counter()
        out = scipy_rollout(m, y0, noise[i], rtol=rtol, atol=atol)
        times.append(time.perf_counter() - t0)
        nfev.append(out["nfev"])
        final.append(float(np.linalg.norm(out["final_rel_position"])))
    return {
        "method": "RK45",
        "rtol": rtol,
        "atol": atol,
        "rollouts": rollouts,
        "n_steps": m.n_steps,
        "times_s": times,
        "median_s": statistics.median(times),
        "rollouts_per_s": 1.0 / statistics.median(times),
        "steps_per_s": m.n_steps / statistics.median(times),
        "rhs_evals_per_rollout": statistics.median(nfev),
        "mean_final_position_error": float(np.mean(final)),
    }


def measure_numpy_batch(sim, batch: int, seed: int = 0, repeats: int = 1) -> dict:
    """Rollouts/s of the NumPy-vectorised fixed-step RK4 batch (one core, float64)."""
    m = numpy_model(sim)
    y0 = np.broadcast_to(initial_absolute(sim), (batch, 36))
    noise = pose_noise_numpy(m, np.random.default_rng(seed), batch)
    numpy_rk4_batch(m, y0, noise, n_steps=min(5, m.n_steps), records=False)  # warm-up
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = numpy_rk4_batch(m, y0, noise, records=False)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {
        "method": "numpy RK4",
        "batch": batch,
        "n_steps": m.n_steps,
        "times_s": times,
        "median_s": med,
        "rollouts_per_s": batch / med,
        "steps_per_s": batch * m.n_steps / med,
        "mean_final_position_error": float(
            np.mean(np.linalg.norm(out["final_rel_position"], axis=-1))
        ),
    }


# ------------------------------------------------------------------------ environment


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def peak_rss_mb() -> float:
    """Peak resident set size of this process (MiB; Linux reports KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def environment() -> dict:
    """Versions, CPU, devices and the load average (timings are only comparable within one)."""
    import jax
    import jaxlib

    affinity = getattr(os, "sched_getaffinity", None)
    return {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "processor": _cpu_name(),
        "cpu_cores": len(affinity(0)) if affinity else os.cpu_count(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "load_average": load_average(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


# -------------------------------------------------------------------------- the sets


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[bench] {msg}", file=sys.stderr, flush=True)


def _clean(x):
    """JSON-ready (``_io.json_value``: numpy -> Python, non-finite -> null), without the
    private (``_``-prefixed) keys the measurements use internally."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return json_value(x)


def run_bench(
    quick: bool = True,
    *,
    dtype: str | None = None,
    batch: int | None = None,
    grad_batch: int | None = None,
    horizon: float = 10.0,
    dt: float = 0.01,
    overrides=(),
    repeats: int | None = None,
    scipy_rollouts: int | None = None,
    numpy_batch: int | None = None,
    skip_grad: bool = False,
    chunk: int | None = DEFAULT_CHUNK,
    checkpoint: bool = True,
    quiet: bool = False,
) -> dict:
    """Run the quick (or standard) set in this process; returns the JSON-ready result.

    ``checkpoint``: the gradient runs with ``Simulation.checkpoint`` (as ``rvdjax tune``
    does by default: memory bounded, and faster than storing every step on CPU).

    Headline keys: ``rollouts_per_s`` (forward, largest batch of the first dtype),
    ``scipy_rollouts_per_s``, ``speedup`` (their ratio), ``numpy_rollouts_per_s``,
    ``speedup_vs_numpy``, ``grad_over_forward``, ``batch``, ``dtype``, ``devices``.
    """
    import jax

    spec = dict(QUICK) if quick else dict(STANDARD)
    dtypes = (dtype,) if dtype else ((spec["dtype"],) if quick else spec["dtypes"])
    batches = (batch,) if batch else ((spec["batch"],) if quick else spec["batches"])
    if grad_batch is not None:
        gbatches = (grad_batch,)
    else:
        gbatches = (spec["grad_batch"],) if quick else spec["grad_batches"]
    repeats = spec["repeats"] if repeats is None else repeats
    n_scipy = spec["scipy_rollouts"] if scipy_rollouts is None else scipy_rollouts
    n_numpy = spec["numpy_batch"] if numpy_batch is None else numpy_batch
    devices = jax.devices()
    t_start = time.perf_counter()
    load0 = load_average()

    forward = []
    for dt_name in dtypes:
        scn = workload(dt_name, horizon, dt, overrides)
        for b in batches:
            _log(quiet, f"forward {dt_name} batch {b} on {len(devices)} device(s)")
            forward.append(measure_forward(scn, b, devices, repeats, chunk=chunk))
    grads = []
    if not skip_grad:
        for b in gbatches:
            scn = workload(dtypes[0], horizon, dt, overrides)
            _log(quiet, f"gradient {dtypes[0]} batch {b}")
            grads.append(
                measure_gradient(
                    scn,
                    b,
                    devices,
                    repeats,
                    max_bytes=GRAD_MAX_BYTES,
                    chunk=chunk,
                    checkpoint=checkpoint,
                )
            )

    base_sim = simulation(workload("float64", horizon, dt, overrides))
    scipy_res = None
    try:
        import scipy  # noqa: F401
    except ImportError:
        print(
            "warning: scipy is not installed: no solve_ivp baseline (pip install scipy)",
            file=sys.stderr,
        )
    else:
        if n_scipy > 0:
            _log(quiet, f"scipy solve_ivp loop, {n_scipy} rollout(s)")
            scipy_res = measure_scipy(base_sim, n_scipy)
    numpy_res = None
    if n_numpy > 0:
        _log(quiet, f"numpy RK4 batch {n_numpy}")
        numpy_res = measure_numpy_batch(base_sim, n_numpy)

    head = max(
        (r for r in forward if r["dtype"] == dtypes[0]), key=lambda r: (r["batch"], -r["median_s"])
    )
    rps = head["rollouts_per_s"]
    scipy_rps = scipy_res["rollouts_per_s"] if scipy_res else None
    numpy_rps = numpy_res["rollouts_per_s"] if numpy_res else None
    g_head = grads[0] if grads else None
    result = {
        "rollouts_per_s": rps,
        "steps_per_s": head["steps_per_s"],
        "scipy_rollouts_per_s": scipy_rps,
        "speedup": rps / scipy_rps if scipy_rps else None,
        "numpy_rollouts_per_s": numpy_rps,
        "speedup_vs_numpy": rps / numpy_rps if numpy_rps else None,
        "grad_over_forward": g_head.get("grad_over_forward") if g_head else None,
        "grad_batch": g_head["batch"] if g_head else None,
        "grad_memory_ratio": g_head.get("memory_ratio") if g_head else None,
        "grad_checkpoint": checkpoint,
        "compile_s": head["compile_s"],
        "batch": head["batch"],
        "chunk": head["chunk"],
        "dtype": head["dtype"],
        "devices": len(devices),
        "n_steps": head["n_steps"],
        "horizon_s": head["horizon_s"],
        "dt_s": dt,
        "quick": quick,
        "forward": forward,
        "gradient": grads,
        "scipy": scipy_res,
        "numpy": numpy_res,
        "wall_time_s": time.perf_counter() - t_start,
        "load_average_start": load0,
        "environment": environment(),
        "peak_rss_mb": peak_rss_mb(),
    }
    return _clean(result)


def _fmt(x, spec=".3g") -> str:
    return "-" if x is None else format(x, spec)


def format_text(r: dict) -> str:
    """A human-readable summary of :func:`run_bench`'s result."""
    lines = [
        f"rvdjax bench ({'quick' if r['quick'] else 'standard'} set): paper scenario, noise on, "
        f"{r['horizon_s']:g} s at dt = {r['dt_s']:g} s ({r['n_steps']} steps), "
        f"{r['devices']} device(s), load average {r['environment']['load_average']}",
        "",
        "| dtype | batch | devices | chunk | compile (s) | first call (s) | median (s) "
        "| rollouts/s | steps/s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in r["forward"]:
        lines.append(
            f"| {f['dtype']} | {f['batch']} | {f['devices']} | {f['chunk'] or '-'} | "
            f"{f['compile_s']:.1f} | "
            f"{f['first_call_s']:.2f} | {f['median_s']:.3f} | {f['rollouts_per_s']:.4g} | "
            f"{f['steps_per_s']:.4g} |"
        )
    for g in r["gradient"]:
        fw, gr = g.get("forward", {}), g.get("gradient", {})
        lines.append(
            f"gradient {g['dtype']} batch {g['batch']}: value_and_grad "
            f"{_fmt(gr.get('median_s'), '.3f')} s vs forward {_fmt(fw.get('median_s'), '.3f')} s "
            f"= {_fmt(g.get('grad_over_forward'), '.2f')}x; XLA peak memory "
            f"{_fmt(_mib(gr.get('peak_bytes')), '.1f')} MiB vs "
            f"{_fmt(_mib(fw.get('peak_bytes')), '.1f')} MiB; compile "
            f"{_fmt(gr.get('compile_s'), '.1f')} s"
        )
    if r["scipy"]:
        s = r["scipy"]
        lines.append(
            f"scipy solve_ivp (RK45, rtol {s['rtol']:g}) loop: {s['rollouts_per_s']:.3g} "
            f"rollouts/s ({s['median_s']:.2f} s per rollout, "
            f"{s['rhs_evals_per_rollout']:.0f} rhs calls)"
        )
    if r["numpy"]:
        n = r["numpy"]
        lines.append(
            f"numpy RK4 batch {n['batch']}: {n['rollouts_per_s']:.3g} rollouts/s "
            f"({n['median_s']:.2f} s)"
        )
    lines.append(
        f"speed-up (rvdjax {r['dtype']} batch {r['batch']}): {_fmt(r['speedup'], '.4g')}x vs "
        f"solve_ivp, {_fmt(r['speedup_vs_numpy'], '.4g')}x vs numpy RK4; "
        f"gradient / forward = {_fmt(r['grad_over_forward'], '.3g')}"
    )
    lines.append(f"wall time {r['wall_time_s']:.1f} s")
    return "\n".join(lines)


def _mib(b):
    return None if b is None else b / 2**20


# ---------------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "bench",
        help="benchmark rollouts/s against SciPy and NumPy, and the gradient cost",
        description=(
            "Time the closed loop on the standard workload (paper scenario, noise on, 10 s at "
            "100 Hz control): vmapped forward rollouts (compile time apart; median of later "
            "calls), jax.value_and_grad of a tuning objective w.r.t. the SMC gains against "
            "its forward pass, and in the same run a scipy.integrate.solve_ivp (RK45) loop "
            "and a NumPy-vectorised RK4 batch of the same model and controller. --quick runs "
            f"float32 batch {QUICK['batch']}, gradient batch {QUICK['grad_batch']} and one "
            "SciPy rollout (about a minute on 2 cores); without it, batches "
            f"{', '.join(map(str, STANDARD['batches']))} in float32 and float64. For the "
            "full sweeps see benchmarks/README.md."
        ),
    )
    q, s = QUICK, STANDARD

    def sets(quick, standard) -> str:
        j = lambda v: ", ".join(map(str, v)) if isinstance(v, tuple | list) else str(v)
        if j(quick) == j(standard):
            return f"default: {j(quick)}"
        return f"default: {j(quick)} with --quick, else {j(standard)}"

    p.add_argument("--quick", action="store_true", help="the quick set")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--out", metavar="FILE", help="also write the JSON result to FILE (default: print only)"
    )
    p.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        help=f"only this dtype ({sets(q['dtype'], ' and '.join(s['dtypes']))})",
    )
    counts = (  # option, help ({} = its default), key in QUICK, key in STANDARD
        ("--batch", "only this forward batch size (rollouts; {})", "batch", "batches"),
        (
            "--grad-batch",
            "only this gradient batch size (rollouts; {})",
            "grad_batch",
            "grad_batches",
        ),
        ("--repeats", "timed calls after the first ({})", "repeats", "repeats"),
        (
            "--scipy-rollouts",
            "solve_ivp rollouts (0: skip; {})",
            "scipy_rollouts",
            "scipy_rollouts",
        ),
        ("--numpy-batch", "numpy RK4 batch (rollouts; 0: skip; {})", "numpy_batch", "numpy_batch"),
    )
    for opt, text, kq, ks in counts:
        p.add_argument(opt, type=int, metavar="N", help=text.format(sets(q[kq], s[ks])))
    p.add_argument("--no-grad", action="store_true", help="skip the gradient measurement")
    p.add_argument(
        "--chunk",
        type=int,
        default=DEFAULT_CHUNK,
        metavar="C",
        help="run each device's share of a forward batch as lax.map over vmapped chunks of C "
        f"rollouts when it is larger (0: one vmap; default {DEFAULT_CHUNK})",
    )
    p.add_argument(
        "--horizon", type=float, default=10.0, metavar="S", help="horizon (s; default 10)"
    )
    p.add_argument(
        "--dt", type=float, default=0.01, metavar="S", help="control period (s; default 0.01)"
    )
    p.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help='override a scenario key of the workload (repeatable), e.g. --set sim.solver="tsit5"',
    )
    p.add_argument(
        "--cpu-devices",
        type=int,
        metavar="K",
        help="shard over K CPU devices (default: one per core, when JAX has not started)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=run_cli)
    return p


def _positive(name: str, v, allow_zero: bool = False):
    if v is None:
        return
    if not (v > 0 or (allow_zero and v == 0)) or (isinstance(v, float) and not math.isfinite(v)):
        need = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} = {v!r} is invalid: need {need}")


def run_cli(args: argparse.Namespace) -> int:
    """Run ``rvdjax bench``; returns the exit status (2 for invalid arguments)."""
    from rvdjax.cli import error_line
    from rvdjax.config import ConfigError

    try:
        for name in ("batch", "grad_batch", "repeats", "horizon", "dt", "cpu_devices"):
            _positive("--" + name.replace("_", "-"), getattr(args, name))
        for name in ("scipy_rollouts", "numpy_batch", "chunk"):
            _positive("--" + name.replace("_", "-"), getattr(args, name), allow_zero=True)
        configure_cpu_devices(args.cpu_devices)
        result = run_bench(
            args.quick,
            dtype=args.dtype,
            batch=args.batch,
            grad_batch=args.grad_batch,
            horizon=args.horizon,
            dt=args.dt,
            overrides=tuple(args.set),
            repeats=args.repeats,
            scipy_rollouts=args.scipy_rollouts,
            numpy_batch=args.numpy_batch,
            skip_grad=args.no_grad,
            chunk=args.chunk or None,
            quiet=args.quiet or args.json,
        )
    except (ValueError, ConfigError) as exc:
        print(error_line("rvdjax bench", exc), file=sys.stderr)
        return 2
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, allow_nan=False) if args.json else format_text(result))
    return 0


def main(argv=None) -> int:
    """``python -m rvdjax.bench [--quick] [--json] ...`` (same options as ``rvdjax bench``)."""
    from rvdjax import cli

    return cli.main(["bench", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
