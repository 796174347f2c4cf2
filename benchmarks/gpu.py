"""One prepared run for an accelerator: the forward, gradient and scaling measurements in < 5 min.

For a machine with a GPU that is lent for a short time: everything runs in this one process
on JAX's default backend, in priority order, and stops starting new measurements when the
next one is predicted to overrun ``--budget-s`` (default 240 s, compile times included).
Results are rewritten after every measurement, so a run that is cut off still leaves its
JSON and markdown behind.

1. forward throughput, float32, batches 1024 ... 65536 (compile apart, median of
   ``--repeats`` later calls);
2. the flight-like workload (preset ``realistic``, 900 s at 10 Hz: 9000 periods with
   guidance, thruster pulses and wheels), float32, batches 4096 and 65536;
3. forward, float64, batch 16384;
4. gradient (``value_and_grad`` of the tuning objective w.r.t. the SMC gains) against its
   forward pass, float32, batch 1024 (and its XLA memory estimate);
5. cost against horizon, float32, batch 16384, at half the horizon (linearity);
6. the SciPy ``solve_ivp`` loop and the NumPy RK4 batch on the host CPU, for the ratios.

``--tiny`` runs the same sequence with tiny sizes (works on a CPU-only machine: it is what
proves the script before a GPU is lent)::

    python benchmarks/gpu.py --tiny --out /tmp/gpu-tiny
    python benchmarks/gpu.py --out "${OUT:-out/bench}/gpu"       # on the GPU machine

Writes ``gpu.json`` and ``gpu.md`` (and ``gpu.png``) into ``--out``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import common
import reference

FULL = {
    "horizon": 10.0,
    "f32_batches": [1024, 16384, 65536],
    "realistic_batches": [4096, 65536],
    "realistic_horizon": 900.0,
    "f64_batches": [16384],
    "grad_batches": [1024],
    "horizon_batch": 16384,
    "half_horizon": 5.0,
    "scipy_rollouts": 1,
    "numpy_batch": 256,
}
TINY = {
    "horizon": 0.1,
    "f32_batches": [2, 8],
    "realistic_batches": [2],
    "realistic_horizon": 1.0,
    "f64_batches": [4],
    "grad_batches": [2],
    "horizon_batch": 8,
    "half_horizon": 0.05,
    "scipy_rollouts": 1,
    "numpy_batch": 4,
}


class Budget:
    """Predicts whether the next measurement fits in what is left of the time budget."""

    def __init__(self, seconds: float):
        self.t0 = time.perf_counter()
        self.seconds = seconds
        self.compile_s = 0.0
        self.step_s = {}  # workload -> seconds per (rollout x step), from the last measurement

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def predict(self, name: str, batch: int, n_steps: int, calls: int, factor=1.0) -> float:
        per = self.step_s.get(name, self.step_s.get("float32"))
        run = 0.0 if per is None else per * batch * n_steps * calls * factor
        return self.compile_s * factor + run

    def fits(self, estimate: float) -> bool:
        return self.elapsed() + estimate <= self.seconds

    def learn(self, name: str, r: dict) -> None:
        self.compile_s = max(self.compile_s, r.get("compile_s", 0.0))
        if r.get("median_s"):
            self.step_s[name] = r["median_s"] / (r["padded_batch"] * r["n_steps"])


def markdown(data: dict) -> str:
    env = data["environment"]
    lines = [
        common.header(
            f"Accelerator run ({'tiny' if data['tiny'] else 'full'})",
            env,
            [
                f"devices: {env.get('devices')}",
                f"workloads: paper scenario, noise on, {data['horizon_s']:g} s at dt = "
                f"{data['dt_s']:g} s; flight-like (preset realistic) at its 10 Hz",
                f"budget {data['budget_s']:g} s, used {data.get('elapsed_s', 0):.0f} s; "
                f"skipped: {', '.join(data['skipped']) or 'nothing'}",
                f"host load average {data['load_average_start']}",
            ],
        ),
        "## Forward",
        "",
        common.table(
            data["forward"],
            [
                ("workload", "preset", ""),
                ("dtype", "dtype", ""),
                ("batch", "batch", "d"),
                ("horizon (s)", "horizon_s", "g"),
                ("compile (s)", "compile_s", ".1f"),
                ("first call (s)", "first_call_s", ".2f"),
                ("median (s)", "median_s", ".4g"),
                ("rollouts/s", "rollouts_per_s", ".4g"),
                ("steps/s", "steps_per_s", ".4g"),
                ("x solve_ivp", "x_scipy", ".4g"),
                ("x numpy RK4", "x_numpy", ".3g"),
            ],
        ),
        "",
        "## Gradient",
        "",
    ]
    grows = []
    for g in data["gradient"]:
        f, gr = g.get("forward", {}), g.get("gradient", {})
        grows.append(
            {
                "dtype": g["dtype"],
                "batch": g["batch"],
                "f": f.get("median_s"),
                "g": gr.get("median_s"),
                "ratio": g.get("grad_over_forward"),
                "mem": None if gr.get("peak_bytes") is None else gr["peak_bytes"] / 2**20,
                "c": gr.get("compile_s"),
            }
        )
    lines.append(
        common.table(
            grows,
            [
                ("dtype", "dtype", ""),
                ("batch", "batch", "d"),
                ("forward (s)", "f", ".4g"),
                ("value_and_grad (s)", "g", ".4g"),
                ("grad / forward", "ratio", ".2f"),
                ("XLA peak grad (MiB)", "mem", ".4g"),
                ("compile grad (s)", "c", ".1f"),
            ],
        )
    )
    b = data.get("baselines", {})
    if b:
        lines += [
            "",
            "## Host-CPU baselines (float64)",
            "",
            f"- solve_ivp RK45 loop: {common.fmt(b.get('scipy_rollouts_per_s'), '.4g')} rollouts/s",
            f"- numpy RK4 batch {b.get('numpy_batch')}: "
            f"{common.fmt(b.get('numpy_rollouts_per_s'), '.4g')} rollouts/s",
        ]
    if data.get("horizon_ratio"):
        h = data["horizon_ratio"]
        lines += [
            "",
            f"Horizon: {h['steps_ratio']:g}x the steps took {h['time_ratio']:.3g}x the time "
            f"(float32, batch {h['batch']}).",
        ]
    return "\n".join(lines)


def plot(data: dict):
    fig, (ax,) = common.figure()
    for dtype in ("float32", "float64"):
        sel = sorted(
            (
                r
                for r in data["forward"]
                if r["dtype"] == dtype
                and r["horizon_s"] == data["horizon_s"]
                and r["preset"] == "paper"
            ),
            key=lambda r: r["batch"],
        )
        if sel:
            ax.plot(
                [r["batch"] for r in sel],
                [r["rollouts_per_s"] for r in sel],
                "o-",
                label=f"rvdjax {dtype}",
            )
    b = data.get("baselines", {})
    if b.get("scipy_rollouts_per_s"):
        ax.axhline(b["scipy_rollouts_per_s"], color="k", ls=":", label="solve_ivp loop (CPU)")
    if b.get("numpy_rollouts_per_s"):
        ax.axhline(b["numpy_rollouts_per_s"], color="gray", ls="--", label="numpy RK4 (CPU)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch")
    ax.set_ylabel("rollouts / s")
    ax.set_title(f"{data['environment'].get('backend')}: closed loop, noise on")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="tiny sizes (proves the script on CPU)")
    p.add_argument("--budget-s", type=float, default=240.0, help="time budget (s; 240)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument(
        "--out",
        default=os.path.join(os.environ.get("OUT", common.DEFAULT_OUT), "gpu"),
        help="output dir ($OUT/gpu, else out/bench/gpu)",
    )
    args = p.parse_args(argv)
    cfg = TINY if args.tiny else FULL

    import jax

    from rvdjax import bench, build

    budget = Budget(args.budget_s)
    env = common.environment()
    devices = jax.devices()
    try:
        env["device_kind"] = devices[0].device_kind
        stats = devices[0].memory_stats() or {}
        env["device_memory_gib"] = stats.get("bytes_limit", 0) / 2**30 or None
    except Exception:  # noqa: BLE001 - informational only
        pass
    common.log(f"devices: {env['devices']}")
    data = {
        "tiny": args.tiny,
        "budget_s": args.budget_s,
        "horizon_s": cfg["horizon"],
        "dt_s": args.dt,
        "load_average_start": common.load_average(),
        "environment": env,
        "forward": [],
        "gradient": [],
        "baselines": {},
        "skipped": [],
    }

    def save():
        data["elapsed_s"] = budget.elapsed()
        common.write(args.out, "gpu", data, markdown(data))

    def forward(dtype, batch, horizon, preset="paper"):
        scn = bench.workload(dtype, horizon, args.dt if preset == "paper" else None, (), preset)
        n = build.horizon_steps(scn)
        name = dtype if preset == "paper" else preset
        what = f"forward {preset} {dtype} batch {batch} ({horizon:g} s)"
        est = budget.predict(name, batch, n, 1 + args.repeats, 2.0 if dtype == "float64" else 1.0)
        if not budget.fits(est):
            data["skipped"].append(what)
            common.log(f"skip {what}: needs ~{est:.0f} s")
            return None
        common.log(what)
        try:
            r = bench.measure_forward(scn, batch, devices, args.repeats)
        except Exception as exc:  # noqa: BLE001 - e.g. out of device memory: record, go on
            data["skipped"].append(f"{what}: {type(exc).__name__}")
            common.log(f"  failed: {exc}")
            return None
        r["preset"] = preset
        budget.learn(name, r)
        data["forward"].append(r)
        common.log(f"  {r['rollouts_per_s']:.4g} rollouts/s, compile {r['compile_s']:.1f} s")
        save()
        return r

    for b in cfg["f32_batches"]:
        forward("float32", b, cfg["horizon"])
    for b in cfg["realistic_batches"]:
        forward("float32", b, cfg["realistic_horizon"], "realistic")
    for b in cfg["f64_batches"]:
        forward("float64", b, cfg["horizon"])
    for b in cfg["grad_batches"]:
        scn = bench.workload("float32", cfg["horizon"], args.dt)
        n = build.horizon_steps(scn)
        est = budget.predict("float32", b, n, (1 + args.repeats) * 6, 3.0)
        if not budget.fits(est):
            data["skipped"].append(f"gradient float32 batch {b}")
            continue
        common.log(f"gradient float32 batch {b}")
        try:
            g = bench.measure_gradient(scn, b, devices, args.repeats)
        except Exception as exc:  # noqa: BLE001
            data["skipped"].append(f"gradient batch {b}: {type(exc).__name__}")
            common.log(f"  failed: {exc}")
            continue
        data["gradient"].append(g)
        common.log(f"  grad / forward = {g.get('grad_over_forward')}")
        save()
    full = next(
        (
            r
            for r in data["forward"]
            if r["dtype"] == "float32"
            and r["batch"] == cfg["horizon_batch"]
            and r["preset"] == "paper"
        ),
        None,
    )
    if full is not None:
        half = forward("float32", cfg["horizon_batch"], cfg["half_horizon"])
        if half is not None:
            data["horizon_ratio"] = {
                "batch": cfg["horizon_batch"],
                "steps_ratio": full["n_steps"] / half["n_steps"],
                "time_ratio": full["median_s"] / half["median_s"],
            }
    sim64 = bench.simulation(bench.workload("float64", cfg["horizon"], args.dt))
    if budget.fits(10.0 * cfg["horizon"]):
        common.log("host-CPU baselines")
        s = reference.measure_scipy(sim64, cfg["scipy_rollouts"])
        nb = reference.measure_numpy_batch(sim64, cfg["numpy_batch"])
        data["baselines"] = {
            "scipy_rollouts_per_s": s["rollouts_per_s"],
            "numpy_batch": cfg["numpy_batch"],
            "numpy_rollouts_per_s": nb["rollouts_per_s"],
            "scipy": s,
            "numpy": nb,
        }
        for r in (r for r in data["forward"] if r["preset"] == "paper"):
            r["x_scipy"] = r["rollouts_per_s"] / s["rollouts_per_s"]
            r["x_numpy"] = r["rollouts_per_s"] / nb["rollouts_per_s"]
    else:
        data["skipped"].append("host-CPU baselines")
    data["elapsed_s"] = budget.elapsed()
    return common.report(args.out, "gpu", data, markdown(data), plot(data))


if __name__ == "__main__":
    sys.exit(main())
