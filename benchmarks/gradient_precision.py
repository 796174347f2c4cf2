"""Precision of the float32 gradient: ``jax.value_and_grad`` of the bench's tuning objective
(``rvdjax.bench.objective``, checkpointed) with respect to the SMC gains, in float32 by each
engine, against the float64 gradient on the same keys, at several horizons. One CPU device;
writes ``gradient_precision.{json,md}`` (``gradient_precision_<preset>.*`` for another
preset)::

    python benchmarks/gradient_precision.py --out out/bench             # about 5 min on 2 cores
    python benchmarks/gradient_precision.py --preset realistic --batch 32 --horizons 100

Per row: the objective's relative error, ``|g32 - g64| / |g64|``, the cosine of the two
gradients, and the median and largest relative error of a single gain's derivative.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import common

DT = {"paper": 0.01, "realistic": 0.1}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper", choices=sorted(DT))
    p.add_argument("--horizons", type=common.floats, default=[1.0, 3.0, 10.0])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--engines", default="vmap,batch_last")
    p.add_argument("--out", default=common.DEFAULT_OUT)
    args = p.parse_args(argv)

    import jax
    import numpy as np
    from jax.flatten_util import ravel_pytree

    from rvdjax import bench

    def gradient(dtype, horizon, engine):
        scn = bench.workload(dtype, horizon, DT[args.preset], preset_name=args.preset)
        sim = dataclasses.replace(bench.simulation(scn), checkpoint=True)
        _, vg, _, _ = bench.gradient_fns(jax.devices()[:1], None, engine)
        value, grads = vg(sim.params.gains, sim, bench.batch_keys(0, args.batch))
        return float(value), np.asarray(ravel_pytree(grads)[0], np.float64)

    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    rows = []
    for horizon in args.horizons:
        common.log(f"{args.preset} {horizon:g} s: float64 reference")
        t0 = time.perf_counter()
        v64, g64 = gradient("float64", horizon, "vmap")
        for engine in engines:
            common.log(f"{args.preset} {horizon:g} s: float32, {engine}")
            v32, g32 = gradient("float32", horizon, engine)
            rel = np.abs(g32 - g64) / np.abs(g64)
            rows.append(
                {
                    "horizon_s": horizon,
                    "engine": engine,
                    "objective_rel_error": abs(v32 - v64) / abs(v64),
                    "gradient_rel_error": float(np.linalg.norm(g32 - g64) / np.linalg.norm(g64)),
                    "cosine": float(g32 @ g64 / (np.linalg.norm(g32) * np.linalg.norm(g64))),
                    "median_gain_rel_error": float(np.median(rel)),
                    "max_gain_rel_error": float(np.max(rel)),
                    "gradient_float64": g64.tolist(),
                    "gradient_float32": g32.tolist(),
                }
            )
        common.log(f"{horizon:g} s done in {time.perf_counter() - t0:.0f} s")
    data = {"preset": args.preset, "batch": args.batch, "environment": common.environment()}
    data["rows"] = rows
    md = [
        common.header(
            "float32 gradient of the tuning objective against float64 (same keys)",
            data["environment"],
            [f"preset {args.preset}, batch {args.batch}, checkpointed, gradient w.r.t. the gains"],
        ),
        "",
        common.table(
            rows,
            [
                ("horizon (s)", "horizon_s", "g"),
                ("engine", "engine", "s"),
                ("objective rel. error", "objective_rel_error", ".1e"),
                ("gradient rel. error (2-norm)", "gradient_rel_error", ".3g"),
                ("cosine", "cosine", ".5f"),
                ("per gain: median rel. error", "median_gain_rel_error", ".2g"),
                ("per gain: max rel. error", "max_gain_rel_error", ".2g"),
            ],
        ),
    ]
    # the paper's results as gradient_precision.*, another preset's under its name
    name = "gradient_precision" if args.preset == "paper" else f"gradient_precision_{args.preset}"
    return common.report(args.out, name, data, "\n".join(md))


if __name__ == "__main__":
    sys.exit(main())
