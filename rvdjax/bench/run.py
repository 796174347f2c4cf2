"""The benchmark sets behind ``rvdjax bench``: the quick set and the standard one, each in
one process, with the baselines of the same run (``rvdjax.bench.baselines``) and the ratios
between them.

``rvdjax bench --quick`` runs float32 at one batch, one gradient batch and one SciPy rollout;
without ``--quick`` it runs batches 1-4096 in float32 and float64 and the gradient at batch
64 and 1024. The scripts in ``benchmarks/`` run the full sweeps (batch 16384, 1 and 2 CPU
devices, scaling in horizon) and write JSON, markdown and PNG files.
"""

from __future__ import annotations

import sys
import time

import jax

from rvdjax.bench.baselines import load_reference
from rvdjax.bench.measure import (
    environment,
    load_average,
    measure_forward,
    measure_gradient,
    peak_rss_mb,
)
from rvdjax.bench.workload import DEFAULT_CHUNK, simulation, workload
from rvdjax.io.atomic import json_value

__all__ = ["QUICK", "STANDARD", "GRAD_MAX_BYTES", "clean_result", "run_bench", "format_text"]


#: ``rvdjax bench`` does not run a gradient whose XLA memory estimate exceeds this (bytes).
GRAD_MAX_BYTES = 8 * 2**30

#: The quick set (``rvdjax bench --quick``).
QUICK = {
    "dtype": "float32",
    "batch": 1024,
    "grad_batch": 128,
    "scipy_rollouts": 1,
    "numpy_batch": 256,
    "realistic_batch": 256,
    "repeats": 3,
}

#: The default set (``rvdjax bench`` without ``--quick``).
STANDARD = {
    "dtypes": ("float32", "float64"),
    "batches": (1, 64, 1024, 4096),
    "grad_batches": (64, 1024),
    "scipy_rollouts": 3,
    "numpy_batch": 1024,
    "realistic_batch": 4096,
    "repeats": 3,
}


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[bench] {msg}", file=sys.stderr, flush=True)


def clean_result(x):
    """JSON-ready (``rvdjax.io.json_value``: numpy -> Python, non-finite -> null), without the
    private (``_``-prefixed) keys the measurements use internally."""
    if isinstance(x, dict):
        return {k: clean_result(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [clean_result(v) for v in x]
    return json_value(x)


def run_bench(
    quick: bool = True,
    *,
    dtype: str | None = None,
    batch: int | None = None,
    grad_batch: int | None = None,
    horizon: float | None = None,
    dt: float | None = None,
    overrides=(),
    preset_name: str = "paper",
    repeats: int | None = None,
    scipy_rollouts: int | None = None,
    numpy_batch: int | None = None,
    realistic_batch: int | None = None,
    realistic_horizon: float | None = None,
    skip_grad: bool = False,
    chunk: int | None = DEFAULT_CHUNK,
    checkpoint: bool = True,
    engine: str = "auto",
    quiet: bool = False,
) -> dict:
    """Run the quick (or standard) set in this process; returns the JSON-ready result.

    ``preset_name``: the workload's scenario (``horizon``, ``dt``: its defaults when None,
    ``rvdjax.bench.workload.WORKLOAD_TIMES``); the NumPy/SciPy baselines model the paper's
    plant only (no actuators, guidance or sensor latency), so other presets skip them.
    ``checkpoint``: the gradient runs with ``Simulation.checkpoint`` (as ``rvdjax tune``
    does by default: memory bounded, and faster than storing every step on CPU).
    ``realistic_batch``: also time the flight-like workload (preset ``realistic``, float32,
    ``realistic_horizon``, default its 900 s at 10 Hz) at this batch beside the paper's
    (0: skip; with ``preset_name = "realistic"`` the main forward is that workload already).
    ``engine``: how every JAX batch is vectorised: ``auto`` (per batch,
    ``rvdjax.sim.devices.choose_engine``; each measurement records its engine), ``vmap`` or
    ``batch_last``.

    Headline keys: ``rollouts_per_s`` (forward, largest batch of the first dtype),
    ``scipy_rollouts_per_s``, ``speedup`` (their ratio), ``numpy_rollouts_per_s``,
    ``speedup_vs_numpy``, ``grad_over_forward``, ``realistic_rollouts_per_s``, ``batch``,
    ``dtype``, ``devices``.
    """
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
    n_real = spec["realistic_batch"] if realistic_batch is None else realistic_batch
    devices = jax.devices()
    t_start = time.perf_counter()
    load0 = load_average()

    forward = []
    for dt_name in dtypes:
        scn = workload(dt_name, horizon, dt, overrides, preset_name)
        for b in batches:
            _log(quiet, f"forward {dt_name} batch {b} on {len(devices)} device(s)")
            forward.append(measure_forward(scn, b, devices, repeats, chunk=chunk, engine=engine))
    realistic = None
    if preset_name == "paper" and n_real > 0:
        scn = workload("float32", realistic_horizon, None, (), "realistic")
        _log(quiet, f"forward realistic float32 batch {n_real} on {len(devices)} device(s)")
        realistic = measure_forward(scn, n_real, devices, repeats, chunk=chunk, engine=engine)
    grads = []
    if not skip_grad:
        for b in gbatches:
            scn = workload(dtypes[0], horizon, dt, overrides, preset_name)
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
                    engine=engine,
                )
            )

    base_scn = workload("float64", horizon, dt, overrides, preset_name)
    base_sim = simulation(base_scn)
    scipy_res = numpy_res = None
    if preset_name != "paper":
        n_scipy = n_numpy = 0
        _log(quiet, f"no NumPy/SciPy baselines: they model the paper's plant, not {preset_name!r}")
    ref, why = load_reference() if n_scipy > 0 or n_numpy > 0 else (None, None)
    if why is not None:
        print(f"warning: no NumPy/SciPy baselines: {why}", file=sys.stderr)
    if ref is not None and n_scipy > 0:
        _log(quiet, f"scipy solve_ivp loop, {n_scipy} rollout(s)")
        scipy_res = ref.measure_scipy(base_sim, n_scipy)
    if ref is not None and n_numpy > 0:
        _log(quiet, f"numpy RK4 batch {n_numpy}")
        numpy_res = ref.measure_numpy_batch(base_sim, n_numpy)

    head = max(
        (r for r in forward if r["dtype"] == dtypes[0]), key=lambda r: (r["batch"], -r["median_s"])
    )
    rps = head["rollouts_per_s"]
    scipy_rps = scipy_res["rollouts_per_s"] if scipy_res else None
    numpy_rps = numpy_res["rollouts_per_s"] if numpy_res else None
    g_head = grads[0] if grads else None
    if preset_name == "realistic":
        realistic = head
    result = {
        "rollouts_per_s": rps,
        "steps_per_s": head["steps_per_s"],
        "scipy_rollouts_per_s": scipy_rps,
        "speedup": rps / scipy_rps if scipy_rps else None,
        "numpy_rollouts_per_s": numpy_rps,
        "speedup_vs_numpy": rps / numpy_rps if numpy_rps else None,
        "realistic_rollouts_per_s": realistic["rollouts_per_s"] if realistic else None,
        "grad_over_forward": g_head.get("grad_over_forward") if g_head else None,
        "grad_batch": g_head["batch"] if g_head else None,
        "grad_memory_ratio": g_head.get("memory_ratio") if g_head else None,
        "grad_checkpoint": checkpoint,
        "compile_s": head["compile_s"],
        "batch": head["batch"],
        "chunk": head["chunk"],
        "engine": engine,
        "dtype": head["dtype"],
        "devices": len(devices),
        "n_steps": head["n_steps"],
        "horizon_s": head["horizon_s"],
        "dt_s": base_scn.sim.dt,
        "preset": preset_name,
        "quick": quick,
        "forward": forward,
        "gradient": grads,
        "scipy": scipy_res,
        "numpy": numpy_res,
        "realistic": realistic,
        "baselines_missing": why,
        "wall_time_s": time.perf_counter() - t_start,
        "load_average_start": load0,
        "environment": environment(),
        "peak_rss_mb": peak_rss_mb(),
    }
    return clean_result(result)


def _fmt(x, spec=".3g") -> str:
    return "-" if x is None else format(x, spec)


def format_text(r: dict) -> str:
    """A human-readable summary of :func:`run_bench`'s result."""
    lines = [
        f"rvdjax bench ({'quick' if r['quick'] else 'standard'} set): paper scenario, noise on, "
        f"{r['horizon_s']:g} s at dt = {r['dt_s']:g} s ({r['n_steps']} steps), "
        f"{r['devices']} device(s), engine {r['engine']}, "
        f"load average {r['environment']['load_average']}",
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
    if r.get("realistic") and r["preset"] == "paper":
        f = r["realistic"]
        lines.append(
            f"flight-like workload (preset realistic, {f['dtype']}, {f['horizon_s']:g} s, "
            f"{f['n_steps']} steps) batch {f['batch']}: {f['rollouts_per_s']:.4g} rollouts/s "
            f"({f['median_s']:.2f} s; compile {f['compile_s']:.1f} s)"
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
