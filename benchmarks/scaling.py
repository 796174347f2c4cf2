"""Scaling of the closed loop: rollouts/s against batch size, and cost against horizon.

Batch sweep: rollouts/s of one ``jax.vmap`` over the batch (the library used as is) for
batches 1 ... 2048: throughput rises while the batch amortises the per-step overhead of the
scan, and falls again once the loop's working set leaves the core's cache (see
``forward.py --chunk``). Horizon
sweep: time per call at a fixed batch for horizons 1 ... 20 s; a ``lax.scan`` over the
control periods should cost ``a + b n_steps`` (linear), with a compile time that does not
depend on the horizon. The least-squares line, its R^2 and the largest relative deviation
from it are reported.

    python benchmarks/scaling.py [--batches 1,8,64,256,512,2048] [--horizons 1,2.5,5,10,20]

Writes ``scaling.json``, ``.md`` and ``.png`` into ``--out`` (``out/bench``).
"""

from __future__ import annotations

import argparse
import sys

import common
import numpy as np


def worker(spec: dict) -> dict:
    import jax

    from rvdjax import bench

    devices = jax.devices()
    out = {"batch_sweep": [], "horizon_sweep": []}
    for dtype in spec["dtypes"]:
        scn = bench.workload(dtype, spec["horizon"], spec["dt"], spec["overrides"])
        for b in spec["batches"]:
            r = bench.measure_forward(scn, b, devices, spec["repeats"])
            r["load_average"] = common.load_average()
            common.log(f"  {dtype} batch {b}: {r['rollouts_per_s']:.4g} rollouts/s")
            out["batch_sweep"].append(r)
        for h in spec["horizons"]:
            scn_h = bench.workload(dtype, h, spec["dt"], spec["overrides"])
            r = bench.measure_forward(scn_h, spec["horizon_batch"], devices, spec["repeats"])
            r["load_average"] = common.load_average()
            common.log(f"  {dtype} horizon {h} s: median {r['median_s']:.4g} s")
            out["horizon_sweep"].append(r)
    return out


def linear_fit(rows: list[dict]) -> dict:
    n = np.array([r["n_steps"] for r in rows], float)
    t = np.array([r["median_s"] for r in rows], float)
    if len(n) < 2:
        return {}
    b, a = np.polyfit(n, t, 1)
    pred = a + b * n
    ss_res = float(np.sum((t - pred) ** 2))
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    return {
        "intercept_s": float(a),
        "seconds_per_step": float(b),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else None,
        "max_rel_deviation": float(np.max(np.abs(t - pred) / t)),
        "time_ratio_longest_over_shortest": float(t[np.argmax(n)] / t[np.argmin(n)]),
        "steps_ratio_longest_over_shortest": float(n.max() / n.min()),
    }


def markdown(data: dict) -> str:
    for r in data["batch_sweep"] + data["horizon_sweep"]:
        r["load"] = "/".join(f"{x:g}" for x in r.get("load_average") or [])
    lines = [
        common.header(
            "Scaling: rollouts/s vs batch, cost vs horizon",
            data["environment"],
            [
                f"workload: paper scenario, noise on, dt = {data['dt_s']:g} s; "
                f"{data['devices']} CPU device(s)",
                f"load average at start {data['load_average_start']}, at end "
                f"{data['load_average_end']}",
            ],
        ),
        f"## Batch sweep ({data['horizon_s']:g} s horizon)",
        "",
        common.table(
            data["batch_sweep"],
            [
                ("dtype", "dtype", ""),
                ("batch", "batch", "d"),
                ("median (s)", "median_s", ".4g"),
                ("rollouts/s", "rollouts_per_s", ".4g"),
                ("steps/s", "steps_per_s", ".4g"),
                ("compile (s)", "compile_s", ".1f"),
                ("load", "load", ""),
            ],
        ),
        "",
        f"## Horizon sweep (batch {data['horizon_batch']})",
        "",
        common.table(
            data["horizon_sweep"],
            [
                ("dtype", "dtype", ""),
                ("horizon (s)", "horizon_s", "g"),
                ("steps", "n_steps", "d"),
                ("median (s)", "median_s", ".4g"),
                ("s per step", "s_per_step", ".3g"),
                ("compile (s)", "compile_s", ".1f"),
                ("load", "load", ""),
            ],
        ),
        "",
        "Linear fit time = a + b n_steps:",
        "",
    ]
    for dtype, fit in data["horizon_fit"].items():
        lines.append(
            f"- {dtype}: a = {fit['intercept_s']:.3g} s, b = {fit['seconds_per_step']:.3g} s per "
            f"step, R^2 = {common.fmt(fit['r2'], '.5f')}, largest deviation "
            f"{100 * fit['max_rel_deviation']:.1f} %; "
            f"{fit['steps_ratio_longest_over_shortest']:g}x the steps cost "
            f"{fit['time_ratio_longest_over_shortest']:.3g}x the time"
        )
    return "\n".join(lines)


def plot(data: dict):
    fig, (a1, a2) = common.figure(2, width=5.5)
    for dtype in sorted({r["dtype"] for r in data["batch_sweep"]}):
        sel = [r for r in data["batch_sweep"] if r["dtype"] == dtype]
        a1.plot([r["batch"] for r in sel], [r["rollouts_per_s"] for r in sel], "o-", label=dtype)
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("batch")
    a1.set_ylabel("rollouts / s")
    a1.set_title(f"throughput vs batch ({data['horizon_s']:g} s horizon)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    for dtype, fit in data["horizon_fit"].items():
        sel = [r for r in data["horizon_sweep"] if r["dtype"] == dtype]
        n = np.array([r["n_steps"] for r in sel], float)
        a2.plot(n, [r["median_s"] for r in sel], "o", label=f"{dtype} measured")
        nn = np.linspace(0, n.max(), 50)
        a2.plot(
            nn,
            fit["intercept_s"] + fit["seconds_per_step"] * nn,
            "--",
            label=f"{dtype} linear fit (R^2 {common.fmt(fit['r2'], '.4f')})",
        )
    a2.set_xlabel("control periods (horizon / dt)")
    a2.set_ylabel("time per call (s)")
    a2.set_title(f"cost vs horizon (batch {data['horizon_batch']})")
    a2.grid(True, alpha=0.3)
    a2.legend(fontsize=8)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_common(p)
    p.add_argument("--batches", type=common.ints, default=[1, 8, 64, 256, 512, 2048])
    p.add_argument("--horizons", type=common.floats, default=[1.0, 2.5, 5.0, 10.0, 20.0])
    p.add_argument("--horizon-batch", type=int, default=256)
    p.add_argument("--dtypes", type=common.names, default=["float32"])
    p.add_argument("--devices", type=int, default=1, help="CPU devices (1)")
    args = p.parse_args(argv)
    if args.worker:
        common.emit(worker(common.spec_arg(args)))
        return 0

    load0 = common.load_average()
    env = common.environment()
    spec = {
        "dtypes": args.dtypes,
        "batches": args.batches,
        "horizons": args.horizons,
        "horizon_batch": args.horizon_batch,
        "horizon": args.horizon,
        "dt": args.dt,
        "overrides": args.set,
        "repeats": args.repeats,
    }
    common.log(f"scaling worker with {args.devices} CPU device(s)")
    res = common.run_worker(__file__, spec, args.devices)
    for r in res["horizon_sweep"]:
        r["s_per_step"] = r["median_s"] / r["n_steps"]
    fits = {
        dtype: linear_fit([r for r in res["horizon_sweep"] if r["dtype"] == dtype])
        for dtype in args.dtypes
    }
    data = {
        "horizon_s": args.horizon,
        "dt_s": args.dt,
        "devices": args.devices,
        "horizon_batch": args.horizon_batch,
        "overrides": args.set,
        "load_average_start": load0,
        "load_average_end": common.load_average(),
        "environment": env,
        **res,
        "horizon_fit": fits,
    }
    return common.report(args.out, "scaling", data, markdown(data), plot(data))


if __name__ == "__main__":
    sys.exit(main())
