"""Gradient cost: ``jax.value_and_grad`` of a tuning objective against its forward pass.

The objective (``rvdjax.bench.objective``) is the mean over a batch of noisy rollouts of
``int (|rel_position|^2 + attitude_error^2) dt + 0.1 (delta_v + torque_impulse)``, and the
gradient is taken with respect to the SMC gains ``sim.params.gains`` (k1, k2, l1, l2, ks1,
ks2). Each (dtype, batch) runs in its own worker process; memory is reported two ways: XLA's
buffer assignment of the compiled executable (arguments + outputs + temporaries: what the
run needs) and the process's peak resident memory during the first call (the peak mark is
reset after compiling, so compile memory is not counted).

Batches above ``--chunk`` (256) run as ``jax.lax.map`` over vmapped chunks in both passes
(see ``forward.py``). By default (``Simulation.checkpoint = False``) reverse mode stores the
residuals of every step, so memory grows linearly with the horizon with a large constant;
``--checkpoint both`` (the default) also measures ``Simulation.checkpoint = True``
(``jax.checkpoint`` on each control period: one carry per step is stored and the forward
pass is recomputed). ``--memory-horizons`` compiles the gradient at several horizons and
reports XLA's estimate, without running it.

    python benchmarks/gradient.py [--batches 64,1024] [--dtypes float32,float64]

Writes ``gradient.json``, ``.md`` and ``.png`` into ``--out`` (``out/bench``).
"""

from __future__ import annotations

import argparse
import sys

import common


def worker(spec: dict) -> dict:
    import jax

    from rvdjax import bench

    scn = bench.workload(spec["dtype"], spec["horizon"], spec["dt"], spec["overrides"])
    parts = spec.get("parts", ("forward", "gradient"))
    r = bench.measure_gradient(
        scn,
        spec["batch"],
        jax.devices(),
        spec["repeats"],
        max_bytes=spec["max_bytes"],
        parts=parts,
        chunk=spec.get("chunk"),
        checkpoint=spec.get("checkpoint", False),
    )
    r["horizon_s"] = spec["horizon"]
    return r


def compile_only(spec: dict) -> dict:
    """XLA's memory estimate of the gradient at one horizon (compiled, not run)."""
    import dataclasses

    import jax

    from rvdjax import bench

    scn = bench.workload(spec["dtype"], spec["horizon"], spec["dt"], spec["overrides"])
    sim = bench.simulation(scn)
    if spec.get("checkpoint"):
        sim = dataclasses.replace(sim, checkpoint=True)
    _, vg, batch_sh, rep = bench.gradient_fns(jax.devices())
    keys = jax.device_put(bench.batch_keys(0, spec["batch"]), batch_sh)
    sim = jax.device_put(sim, rep)
    r = bench.timed(vg, (sim.params.gains, sim, keys), 1, max_bytes=0)  # compile only
    return {
        "dtype": spec["dtype"],
        "batch": spec["batch"],
        "checkpoint": bool(spec.get("checkpoint")),
        "horizon_s": spec["horizon"],
        "n_steps": sim.n_steps,
        "compile_s": r["compile_s"],
        "temp_bytes": r["temp_bytes"],
        "peak_bytes": r["peak_bytes"],
    }


def _run(base, dtype, b, ckpt, devices) -> dict:
    common.log(f"gradient worker {dtype} batch {b}{' checkpointed' if ckpt else ''}")
    load = common.load_average()
    r = common.run_worker(__file__, dict(base, dtype=dtype, batch=b, checkpoint=ckpt), devices)
    r["load_average"] = load
    common.log(
        f"  forward {r.get('forward', {}).get('median_s')} s, grad "
        f"{r.get('gradient', {}).get('median_s')} s, ratio {r.get('grad_over_forward')}"
    )
    return r


def markdown(data: dict) -> str:
    rows = []
    for r in data["runs"]:
        f, g = r.get("forward", {}), r.get("gradient", {})
        rows.append(
            {
                "dtype": r["dtype"],
                "batch": r["batch"],
                "ckpt": "yes" if r.get("checkpoint") else "no",
                "chunk": r.get("chunk") or "-",
                "fwd_s": f.get("median_s"),
                "grad_s": g.get("median_s"),
                "ratio": r.get("grad_over_forward"),
                "fwd_mib": _mib(f.get("peak_bytes")),
                "grad_mib": _mib(g.get("peak_bytes")),
                "fwd_rss": _delta(f),
                "grad_rss": _delta(g),
                "per_step": r.get("grad_temp_bytes_per_rollout_step"),
                "fwd_c": f.get("compile_s"),
                "grad_c": g.get("compile_s"),
                "note": g.get("skipped", "") or f.get("skipped", ""),
                "load": "/".join(f"{x:g}" for x in r.get("load_average") or []),
            }
        )
    cols = [
        ("dtype", "dtype", ""),
        ("batch", "batch", "d"),
        ("checkpoint", "ckpt", ""),
        ("chunk", "chunk", "d"),
        ("forward (s)", "fwd_s", ".3f"),
        ("value_and_grad (s)", "grad_s", ".3f"),
        ("grad / forward", "ratio", ".2f"),
        ("XLA peak fwd (MiB)", "fwd_mib", ".3g"),
        ("XLA peak grad (MiB)", "grad_mib", ".4g"),
        ("RSS growth in run fwd (MiB)", "fwd_rss", ".0f"),
        ("RSS growth in run grad (MiB)", "grad_rss", ".0f"),
        ("grad temp bytes / rollout-step", "per_step", ".0f"),
        ("compile fwd (s)", "fwd_c", ".1f"),
        ("compile grad (s)", "grad_c", ".1f"),
        ("note", "note", ""),
        ("load", "load", ""),
    ]
    lines = [
        common.header(
            "Gradient cost: value_and_grad of the tuning objective vs its forward pass",
            data["environment"],
            [
                f"workload: paper scenario, noise on, {data['horizon_s']:g} s at dt = "
                f"{data['dt_s']:g} s; gradient w.r.t. sim.params.gains; "
                f"{data['devices']} CPU device(s)",
                f"load average at start {data['load_average_start']}, at end "
                f"{data['load_average_end']}",
                "checkpoint no: Simulation.checkpoint = False (the default; reverse mode keeps "
                "every step's residuals); yes: jax.checkpoint on each control period",
            ],
        ),
        common.table(rows, cols),
    ]
    if data["memory_vs_horizon"]:
        lines += [
            "",
            "## Gradient memory against horizon (XLA estimate, compiled only)",
            "",
            common.table(
                [
                    dict(r, mib=_mib(r["peak_bytes"]), ckpt="yes" if r.get("checkpoint") else "no")
                    for r in data["memory_vs_horizon"]
                ],
                [
                    ("dtype", "dtype", ""),
                    ("checkpoint", "ckpt", ""),
                    ("batch", "batch", "d"),
                    ("horizon (s)", "horizon_s", "g"),
                    ("steps", "n_steps", "d"),
                    ("XLA peak (MiB)", "mib", ".4g"),
                    ("compile (s)", "compile_s", ".1f"),
                ],
            ),
        ]
    return "\n".join(lines)


def _delta(r: dict):
    """Peak RSS during the first call minus the RSS before it (MiB)."""
    a, b = r.get("rss_before_run_mb"), r.get("run_peak_rss_mb")
    return None if a is None or b is None else b - a


def _mib(b):
    return None if b is None else b / 2**20


def plot(data: dict):
    fig, (a1, a2) = common.figure(2, width=5.5)
    for dtype in sorted({r["dtype"] for r in data["runs"]}):
        for ckpt in (False, True):
            sel = sorted(
                (
                    r
                    for r in data["runs"]
                    if r["dtype"] == dtype
                    and bool(r.get("checkpoint")) == ckpt
                    and "median_s" in r.get("gradient", {})
                ),
                key=lambda r: r["batch"],
            )
            if not sel:
                continue
            b = [r["batch"] for r in sel]
            tag = f"{dtype}{', checkpointed' if ckpt else ''}"
            if not ckpt:
                a1.plot(b, [r["forward"]["median_s"] for r in sel], "o--", label=f"forward {dtype}")
            a1.plot(
                b,
                [r["gradient"]["median_s"] for r in sel],
                "s-" if not ckpt else "^-",
                label=f"grad {tag}",
            )
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("batch")
    a1.set_ylabel("time per call (s)")
    a1.set_title("value_and_grad vs forward")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    mem = data["memory_vs_horizon"]
    for dtype in sorted({r["dtype"] for r in mem}):
        for ckpt in (False, True):
            sel = sorted(
                (r for r in mem if r["dtype"] == dtype and bool(r.get("checkpoint")) == ckpt),
                key=lambda r: r["horizon_s"],
            )
            if sel:
                a2.plot(
                    [r["horizon_s"] for r in sel],
                    [_mib(r["peak_bytes"]) for r in sel],
                    "o-",
                    label=f"{dtype}, batch {sel[0]['batch']}{', checkpointed' if ckpt else ''}",
                )
    a2.set_xlabel("horizon (s)")
    a2.set_ylabel("XLA peak memory of the gradient (MiB)")
    a2.set_yscale("log")
    a2.set_title("gradient memory vs horizon")
    a2.grid(True, which="both", alpha=0.3)
    if mem:
        a2.legend(fontsize=8)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common(p)
    p.add_argument("--batches", type=common.ints, default=[64, 1024])
    p.add_argument("--dtypes", type=common.names, default=["float32", "float64"])
    p.add_argument("--devices", type=int, default=1, help="CPU devices (1)")
    p.add_argument(
        "--f64-max-batch",
        type=int,
        default=64,
        help="largest float64 batch (64: the float64 gradient at 1024 needs ~8 GiB)",
    )
    p.add_argument(
        "--max-gib",
        type=float,
        default=10.0,
        help="do not run an executable whose XLA memory estimate exceeds this (GiB; 10)",
    )
    p.add_argument(
        "--memory-horizons",
        type=common.floats,
        default=[1.0, 2.5, 5.0, 10.0],
        help="horizons (s) at which to compile the gradient for its memory estimate",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=256,
        help="evaluate batches above this as lax.map over vmapped chunks of it, in the "
        "forward pass and the gradient alike (0: one vmap; default 256)",
    )
    p.add_argument(
        "--checkpoint",
        choices=["off", "on", "both"],
        default="both",
        help="Simulation.checkpoint (jax.checkpoint on each step) off, on, or both "
        "(float32 only; default both)",
    )
    p.add_argument("--memory-batch", type=int, default=64)
    p.add_argument("--memory-dtypes", type=common.names, default=["float32"])
    p.add_argument("--no-memory-horizons", action="store_true")
    args = p.parse_args(argv)
    if args.worker:
        spec = common.spec_arg(args)
        common.emit(compile_only(spec) if spec.get("compile_only") else worker(spec))
        return 0

    load0 = common.load_average()
    env = common.environment()
    base = {
        "horizon": args.horizon,
        "dt": args.dt,
        "overrides": args.set,
        "repeats": args.repeats,
        "max_bytes": args.max_gib * 2**30,
        "chunk": args.chunk or None,
    }
    runs = []
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.checkpoint]
    for ckpt in modes:
        for dtype in args.dtypes:
            for b in args.batches:
                if dtype == "float64" and (b > args.f64_max_batch or ckpt):
                    continue
                runs.append(_run(base, dtype, b, ckpt, args.devices))
    mem = []
    if not args.no_memory_horizons:
        for ckpt in modes:
            for dtype in args.memory_dtypes:
                for h in args.memory_horizons:
                    common.log(
                        f"gradient memory estimate {dtype} batch {args.memory_batch} {h} s"
                        f"{' checkpointed' if ckpt else ''}"
                    )
                    spec = dict(
                        base,
                        dtype=dtype,
                        batch=args.memory_batch,
                        horizon=h,
                        compile_only=True,
                        checkpoint=ckpt,
                    )
                    mem.append(common.run_worker(__file__, spec, args.devices))
    data = {
        "horizon_s": args.horizon,
        "dt_s": args.dt,
        "devices": args.devices,
        "overrides": args.set,
        "load_average_start": load0,
        "load_average_end": common.load_average(),
        "environment": env,
        "runs": runs,
        "memory_vs_horizon": mem,
    }
    return common.report(args.out, "gradient", data, markdown(data), plot(data))


if __name__ == "__main__":
    sys.exit(main())
