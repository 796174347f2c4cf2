"""``rvdjax compare``: the fixed-time SMC against the NN-tuned SMC, and the paper's claims."""

from __future__ import annotations

import argparse
import os

from rvdjax.cli.common import (
    INT32_MAX,
    SEED_TYPE,
    CLIError,
    add_engine_arg,
    add_scenario_args,
    check_outdir,
    int_in,
    prepare_outdir,
    scenario_from_args,
)
from rvdjax.control import networks
from rvdjax.studies import compare, flight
from rvdjax.studies.compare import FULL_OVERRIDES, QUICK_N, QUICK_OVERRIDES

__all__ = ["register", "run"]


def register(sub) -> argparse.ArgumentParser:
    """Add the ``compare`` subcommand."""
    p = sub.add_parser(
        "compare",
        help="fixed-time SMC vs NN-tuned SMC: figures, Monte Carlo metrics, claims check",
        description=(
            "Train the NN-tuned SMC offline (rvdjax.nn), run it and the fixed-time SMC on the "
            "same measurement-noise realisations of the scenario (default: the paper's, noise "
            "on) and write into --out DIR: metrics.json (settling time, steady-state error, "
            "chattering, control roughness, delta-V, ... with 95% bootstrap CIs, paired "
            "differences and the paper's four claims with verdicts; never settled = null), "
            "the figures fig2_position.png, fig3_attitude.png, fig4_force.png, "
            "fig5_torque.png, sliding_variable.png ((a) SMC, (b) NN-SMC, rollout 0), "
            "gains.png, trajectory_smc.npz, trajectory_nn_smc.npz, nn_checkpoint.npz and "
            "config.toml. Scenario: --preset, --config, then --quick or --full, then --set; the "
            "criteria (settling bands, reach band) are the scenario's [criteria]. With a "
            "guided scenario (guidance.enabled, e.g. --preset realistic) it compares instead "
            "the scenario's guided SMC with the paper's SMC simply clipped to the same "
            "actuators, as two Monte Carlo sweeps of the same draws (guided/, clipped/, "
            "comparison.json: success rates, failure causes, delta-V and docking-time "
            "percentiles)."
        ),
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, help="output directory (required; created)"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--quick",
        action="store_true",
        help=f"seconds, for tests, not for numbers: {', '.join(QUICK_OVERRIDES)}, "
        f"{QUICK_N} rollouts",
    )
    g.add_argument(
        "--full",
        action="store_true",
        help="full training budget: "
        + ", ".join(FULL_OVERRIDES)
        + " (default: the [nn] section's budget, a few minutes on 2 CPU cores)",
    )
    add_scenario_args(p, "--set nn.alpha=0")
    p.add_argument(
        "--n",
        type=int_in(1, INT32_MAX),
        metavar="N",
        help=f"rollouts per controller (default 100; {QUICK_N} with --quick)",
    )
    p.add_argument(
        "--seed", type=SEED_TYPE, default=0, metavar="S", help="Monte Carlo seed (default 0)"
    )
    p.add_argument(
        "--checkpoint",
        metavar="FILE",
        help="load the networks from FILE (an rvdjax.nn checkpoint, e.g. nn_checkpoint.npz of "
        "an earlier run) instead of training (default: train offline)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--dispersed",
        action="store_true",
        help="also sweep both controllers through rvdjax.studies.montecarlo ([dispersion] draws: "
        "initial pose and twist, model mismatch, disturbance; same draws for both)",
    )
    p.add_argument(
        "--no-ablation",
        action="store_true",
        help="skip the NN-SMC run without online adaptation",
    )
    add_engine_arg(p, "batches (per jitted call)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``rvdjax compare``; returns the exit status."""
    n = args.n if args.n is not None else (QUICK_N if args.quick else 100)
    if n < 2:
        raise CLIError(f"--n {n} is invalid: need at least 2 rollouts")
    if args.seed < 0:
        raise CLIError(f"--seed {args.seed} is invalid: need >= 0")
    if args.checkpoint is not None and not os.path.isfile(args.checkpoint):
        raise CLIError(f"checkpoint file not found: {args.checkpoint}")
    base = scenario_from_args(args)
    if base.guidance.enabled:
        return _run_flight(
            args, base, args.n if args.n is not None else (16 if args.quick else 100)
        )
    budget = QUICK_OVERRIDES if args.quick else FULL_OVERRIDES if args.full else ()
    scn = scenario_from_args(args, list(budget))
    check_outdir(args.out)
    nets = None
    if args.checkpoint is not None:  # before anything is written
        nets, _ = networks.load(args.checkpoint, hidden=scn.nn.hidden)
    out = prepare_outdir(args.out)
    result = compare.run(
        scn,
        out,
        n=n,
        seed=args.seed,
        quick=args.quick,
        full=args.full,
        nets=nets,
        nets_from=args.checkpoint,
        figures=not args.no_figures,
        ablation=not args.no_ablation,
        dispersed=args.dispersed,
        engine=args.engine,
        log=lambda m: print(m, flush=True),
    )
    print("\n".join(compare.summary_lines(result)))
    print(f"  wrote {out}: " + ", ".join(result["files"]))
    return 0


def _run_flight(args: argparse.Namespace, scn, n: int) -> int:
    """The flight-like comparison (``rvdjax.studies.flight``)."""
    if args.checkpoint is not None:
        raise CLIError("--checkpoint is for the NN-SMC comparison, not a guided scenario")
    if n < 2:
        raise CLIError(f"--n {n} is invalid: need at least 2 rollouts")
    check_outdir(args.out)
    out = prepare_outdir(args.out)
    result = flight.run(scn, out, n=n, seed=args.seed, log=lambda m: print(m, flush=True))
    print("\n".join(flight.summary_lines(result)))
    print(f"  wrote {out}: " + ", ".join(result["files"]))
    return 0
