"""Measuring a jitted function: compile time apart, the first call, the median of later
calls, XLA's memory estimate and the process's resident memory; the forward and gradient
measurements of the workloads (``rvdjax.bench.workload``); the environment of a run.

Timings are only comparable within one run (these machines are noisy): every result carries
the load average and the environment (:func:`environment`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import resource
import statistics
import sys
import time

import jax
import jaxlib
import numpy as np

from rvdjax.bench.workload import forward_fn, gradient_fns
from rvdjax.config import Scenario
from rvdjax.sim.devices import choose_engine, padded_size
from rvdjax.sim.setup import Setup, as_setup

__all__ = [
    "xla_memory",
    "rss_mb",
    "reset_peak_rss",
    "peak_rss_since_reset_mb",
    "peak_rss_mb",
    "timed",
    "timed_together",
    "batch_keys",
    "measure_forward",
    "measure_gradient",
    "load_average",
    "environment",
]


def xla_memory(compiled) -> dict:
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


def timed(fn, args, repeats: int, max_bytes: float | None = None) -> dict:
    """Ahead-of-time compile, first call, then ``repeats`` later calls of a jitted ``fn``.

    Memory: XLA's buffer assignment of the executable (``peak_bytes``: arguments, outputs
    and temporaries) and, on Linux, the process's resident memory before the first call and
    its peak during it (``run_peak_rss_mb``; the peak mark is reset after compiling; later
    calls allocate the same buffers). If ``max_bytes`` is given and XLA's estimate exceeds
    it, nothing is run (``skipped``).
    """
    return timed_together([(fn, args)], repeats, max_bytes)[0]


def timed_together(calls, repeats: int, max_bytes: float | None = None) -> list[dict]:
    """:func:`timed` for several ``(fn, args)`` at once, their calls interleaved.

    Each is compiled and called once first, in order; then ``repeats`` rounds call each once
    in turn. The load of these shared machines drifts by tens of percent over minutes, so
    the ratio of two medians (a gradient over its forward pass) is only meaningful when both
    were timed over the same minutes. Returns one :func:`timed` result per call.
    """
    prepared = [_first_call(fn, args, max_bytes) for fn, args in calls]
    runs = [
        (c, res, args)
        for (c, res), (_, args) in zip(prepared, calls, strict=True)
        if c is not None  # not skipped
    ]
    for _, res, _ in runs:
        res["times_s"] = []
    for _ in range(max(1, repeats)):
        for compiled, res, args in runs:
            s = time.perf_counter()
            res["_out"] = jax.block_until_ready(compiled(*args))
            res["times_s"].append(time.perf_counter() - s)
    for _, res, _ in runs:
        res["median_s"] = statistics.median(res["times_s"])
    return [res for _, res in prepared]


def _first_call(fn, args, max_bytes):
    """``(compiled, result so far)`` of :func:`timed`; ``compiled`` is ``None`` if skipped."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t1 = time.perf_counter()
    mem = xla_memory(compiled)
    res = {"compile_s": t1 - t0, **mem}
    if max_bytes is not None and mem["peak_bytes"] is not None and mem["peak_bytes"] > max_bytes:
        res["skipped"] = f"XLA peak estimate {mem['peak_bytes'] / 2**30:.1f} GiB > limit"
        return None, res
    res["rss_before_run_mb"] = rss_mb()
    have_reset = reset_peak_rss()
    t1 = time.perf_counter()
    res["_out"] = jax.block_until_ready(compiled(*args))
    res["first_run_s"] = time.perf_counter() - t1  # first call = compile + first run
    res["run_peak_rss_mb"] = peak_rss_since_reset_mb() if have_reset else None
    res["first_call_s"] = res["compile_s"] + res["first_run_s"]
    return compiled, res


def batch_keys(seed: int, n: int):
    return jax.random.split(jax.random.key(seed), n)


def measure_forward(
    scn: Scenario | Setup,
    batch: int,
    devices=None,
    repeats: int = 3,
    seed: int = 0,
    chunk: int | None = None,
    engine: str = "auto",
) -> dict:
    """Forward throughput of ``batch`` rollouts of ``scn`` (a scenario or its setup) sharded
    over ``devices``.

    A batch that does not divide among the devices is padded (the padding is computed and
    not counted). ``chunk``: see :func:`forward_fn` (only used when a device's share of the
    batch exceeds it). Returns times (s), ``rollouts_per_s``, ``steps_per_s`` (control
    periods of all rollouts per second) and XLA's memory estimate. ``engine``: ``auto``
    (``rvdjax.sim.devices.choose_engine`` for the padded batch), ``vmap`` or ``batch_last``.
    """
    devices = list(jax.devices() if devices is None else devices)
    engine = choose_engine(engine, padded_size(batch, len(devices)), devices)[0]
    s = as_setup(scn)
    sim = s.sim
    if chunk is not None and math.ceil(batch / len(devices)) <= chunk:
        chunk = None  # one chunk per device: the plain vmap
    f, batch_sh, rep = forward_fn(devices, chunk, engine)
    padded = padded_size(batch, len(devices))
    keys = jax.device_put(batch_keys(seed, padded), batch_sh)
    sim = jax.device_put(sim, rep)
    r = timed(f, (sim, keys), repeats)
    out = r.pop("_out")
    finite = bool(np.all(np.isfinite(np.asarray(out["final_position_error"]))))
    return {
        "dtype": str(s.dtype),
        "batch": batch,
        "padded_batch": padded,
        "devices": len(devices),
        "chunk": chunk,
        "engine": engine,
        "n_steps": sim.n_steps,
        "horizon_s": s.horizon,
        **r,
        "rollouts_per_s": batch / r["median_s"],
        "steps_per_s": batch * sim.n_steps / r["median_s"],
        "finite": finite,
        "mean_final_position_error": float(np.mean(np.asarray(out["final_position_error"]))),
    }


def measure_gradient(
    scn: Scenario | Setup,
    batch: int,
    devices=None,
    repeats: int = 3,
    seed: int = 0,
    max_bytes: float | None = None,
    parts=("forward", "gradient"),
    chunk: int | None = None,
    checkpoint: bool = False,
    engine: str = "auto",
) -> dict:
    """Time and memory of ``value_and_grad(objective)`` against ``objective`` alone, their
    calls interleaved (:func:`timed_together`) so that ``grad_over_forward`` compares them
    under the same load.

    ``max_bytes``: do not run an executable whose XLA memory estimate exceeds it (its compile
    time and estimate are still reported). ``parts``: which of the two to measure.
    ``chunk``: :func:`objective`'s chunking, used on a single device for batches above it.
    ``checkpoint``: run with ``Simulation.checkpoint`` (``jax.checkpoint`` on each step).
    ``engine``: ``auto`` (resolved for the padded batch), ``vmap`` or ``batch_last``
    (``rvdjax.bench.workload.map_batch``).
    """

    devices = list(jax.devices() if devices is None else devices)
    engine = choose_engine(engine, padded_size(batch, len(devices)), devices)[0]
    s = as_setup(scn)
    sim = s.sim
    if checkpoint:
        sim = dataclasses.replace(sim, checkpoint=True)
    if chunk is not None and (len(devices) > 1 or batch <= chunk):
        chunk = None
    fwd, vg, batch_sh, rep = gradient_fns(devices, chunk, engine)
    padded = padded_size(batch, len(devices))
    keys = jax.device_put(batch_keys(seed, padded), batch_sh)
    sim = jax.device_put(sim, rep)
    gains = sim.params.gains
    res = {
        "dtype": str(s.dtype),
        "batch": batch,
        "padded_batch": padded,
        "devices": len(devices),
        "chunk": chunk,
        "engine": engine,
        "checkpoint": bool(checkpoint),
        "n_steps": sim.n_steps,
    }
    value = gval = grads = None
    fns = {"forward": fwd, "gradient": vg}
    names = [p for p in ("forward", "gradient") if p in parts]
    timings = timed_together([(fns[p], (gains, sim, keys)) for p in names], repeats, max_bytes)
    res.update(zip(names, timings, strict=True))
    if "_out" in res.get("forward", {}):
        value = float(res["forward"].pop("_out"))
    if "gradient" in res:
        rg = res["gradient"]
        if "_out" in rg:
            gval, grads = rg.pop("_out")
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
