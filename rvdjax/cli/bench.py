"""``rvdjax bench``: rollouts/s against SciPy and NumPy, and the gradient cost."""

from __future__ import annotations

import argparse
import json

from rvdjax.bench.run import QUICK, STANDARD, format_text, run_bench
from rvdjax.bench.workload import DEFAULT_CHUNK
from rvdjax.cli.common import (
    INT32_MAX,
    add_device_args,
    add_engine_arg,
    check_outfile,
    check_positive,
    int_in,
)
from rvdjax.config import PRESETS
from rvdjax.io.atomic import atomic_write_json
from rvdjax.sim.devices import check_platform, configure_cpu_devices

__all__ = ["register", "run"]


def register(sub) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand."""
    p = sub.add_parser(
        "bench",
        help="benchmark rollouts/s against SciPy and NumPy, and the gradient cost",
        description=(
            "Time the closed loop on the standard workload (paper scenario, noise on, 10 s at "
            "100 Hz control): vmapped forward rollouts (compile time apart; median of later "
            "calls), jax.value_and_grad of a tuning objective w.r.t. the SMC gains against "
            "its forward pass, and in the same run a scipy.integrate.solve_ivp (RK45) loop "
            "and a NumPy-vectorised RK4 batch of the same model and controller; beside it the "
            "flight-like workload (preset realistic, 900 s at 10 Hz). --quick runs "
            f"float32 batch {QUICK['batch']}, gradient batch {QUICK['grad_batch']}, one "
            f"SciPy rollout and {QUICK['realistic_batch']} flight-like rollouts (about 2 "
            "minutes on 2 cores); without it, batches "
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
        (
            "--realistic-batch",
            "batch of the flight-like workload timed beside the paper's (preset realistic, "
            "float32; 0: skip; {})",
            "realistic_batch",
            "realistic_batch",
        ),
    )
    for opt, text, kq, ks in counts:
        lo = 0 if "0: skip" in text else 1
        p.add_argument(
            opt, type=int_in(lo, INT32_MAX), metavar="N", help=text.format(sets(q[kq], s[ks]))
        )
    p.add_argument("--no-grad", action="store_true", help="skip the gradient measurement")
    p.add_argument(
        "--chunk",
        type=int_in(0, INT32_MAX),
        default=DEFAULT_CHUNK,
        metavar="C",
        help="run each device's share of a forward batch as lax.map over vmapped chunks of C "
        f"rollouts when it is larger (0: one vmap; default {DEFAULT_CHUNK})",
    )
    add_engine_arg(p, "batches (per device call)")
    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        default="paper",
        help="the workload's scenario: paper or realistic (the flight-like preset; no "
        "NumPy/SciPy baselines, which model the paper's plant)",
    )
    p.add_argument(
        "--horizon",
        type=float,
        metavar="S",
        help="horizon (s; default 10 for paper, 900 for realistic)",
    )
    p.add_argument(
        "--dt",
        type=float,
        metavar="S",
        help="control period (s; default 0.01 for paper, 0.1 for realistic)",
    )
    p.add_argument(
        "--realistic-horizon",
        type=float,
        metavar="S",
        help="horizon of the flight-like workload (s; default 900)",
    )
    p.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help='override a scenario key of the workload (repeatable), e.g. --set sim.solver="tsit5"',
    )
    add_device_args(p, processes=False)
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``rvdjax bench``; returns the exit status."""
    for name in ("batch", "grad_batch", "repeats", "horizon", "dt", "realistic_horizon"):
        check_positive("--" + name.replace("_", "-"), getattr(args, name))
    check_positive("--cpu-devices", args.cpu_devices)
    for name in ("scipy_rollouts", "numpy_batch", "realistic_batch", "chunk"):
        check_positive("--" + name.replace("_", "-"), getattr(args, name), allow_zero=True)
    if args.out:
        check_outfile(args.out)  # before minutes of benchmarking, not after
    configure_cpu_devices(args.cpu_devices)
    check_platform()
    result = run_bench(
        args.quick,
        dtype=args.dtype,
        batch=args.batch,
        grad_batch=args.grad_batch,
        horizon=args.horizon,
        dt=args.dt,
        overrides=tuple(args.set),
        preset_name=args.preset,
        repeats=args.repeats,
        scipy_rollouts=args.scipy_rollouts,
        numpy_batch=args.numpy_batch,
        realistic_batch=args.realistic_batch,
        realistic_horizon=args.realistic_horizon,
        skip_grad=args.no_grad,
        chunk=args.chunk or None,
        engine=args.engine,
        quiet=args.quiet or args.json,
    )
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, allow_nan=False) if args.json else format_text(result))
    return 0
