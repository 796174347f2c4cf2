"""Memory of one tuning-gradient step against horizon: ``rvdjax.tune``'s objective on a
preset (default the flight-like ``realistic``, through ``tune.smooth_surrogate`` as ``rvdjax
tune`` trains it), checkpointed (``tune.checkpoint = true``), for ``tune.record_every = 0``
(the divisor of the step count nearest its square root: memory ~ sqrt(horizon)) and for a
fixed ``record_every`` (memory ~ horizon). Compiles only (XLA's buffer-assignment estimate),
one CPU device; writes ``tuning_memory.{json,md}``::

    python benchmarks/tuning_memory.py --out out/bench          # about 6 min on 2 cores
"""

from __future__ import annotations

import argparse
import sys
import time

import common


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="realistic")
    p.add_argument("--horizons", type=common.floats, default=[100.0, 300.0, 900.0])
    p.add_argument(
        "--record-every",
        type=common.ints,
        default=[10],
        help="fixed record_every values measured beside the automatic one (10)",
    )
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--out", default=common.DEFAULT_OUT)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from rvdjax import tune
    from rvdjax.bench.measure import xla_memory
    from rvdjax.config import preset

    rows = []
    for horizon in args.horizons:
        for k in (0, *args.record_every):  # 0: tune's automatic choice
            over = [f"sim.horizon={horizon}", f"tune.record_every={k}", f'sim.dtype="{args.dtype}"']
            scn = tune.smooth_surrogate(preset(args.preset)).with_overrides(over)
            problem = tune.make_problem(scn, "gains")
            theta = tune.initial_theta(problem)
            idx = jnp.arange(args.batch, dtype=jnp.int32)
            common.log(f"{args.preset} {horizon:g} s, record_every {k}")
            t0 = time.perf_counter()
            lowered, _ = tune.lower_loss_and_grad(
                theta, problem, jax.random.key(0), idx, jnp.asarray(1.0), devices=jax.devices()[:1]
            )
            mem = xla_memory(lowered.compile())
            peak = mem["peak_bytes"]
            rows.append(
                {
                    "horizon_s": horizon,
                    "steps": problem.sim.n_steps,
                    "record_every": problem.sim.save_every,
                    "record_every_option": k,
                    "batch": args.batch,
                    "peak_mib": None if peak is None else peak / 2**20,
                    "kib_per_rollout": None if peak is None else peak / args.batch / 1024,
                    "compile_s": time.perf_counter() - t0,
                }
            )
    data = {"preset": args.preset, "dtype": args.dtype, "environment": common.environment()}
    data["rows"] = rows
    md = [
        common.header(
            "Tuning-gradient memory against horizon (XLA estimate, compiled only)",
            data["environment"],
            [f"preset {args.preset} (smooth surrogate), {args.dtype}, batch {args.batch}"],
        ),
        "",
        common.table(
            rows,
            [
                ("horizon (s)", "horizon_s", "g"),
                ("steps", "steps", "d"),
                ("record_every", "record_every", "d"),
                ("XLA peak (MiB)", "peak_mib", ".3g"),
                ("per rollout (KiB)", "kib_per_rollout", ".3g"),
                ("compile (s)", "compile_s", ".1f"),
            ],
        ),
    ]
    return common.report(args.out, "tuning_memory", data, "\n".join(md))


if __name__ == "__main__":
    sys.exit(main())
