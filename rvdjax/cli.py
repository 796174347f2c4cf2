"""Command-line interface: ``rvdjax <command> [options]`` (``rvdjax <command> --help``).

Commands are registered in :data:`COMMANDS` (name -> builder adding a subparser whose
``func`` default handles it), so later ones (montecarlo, compare, tune, bench) plug in.

Errors a user can fix (invalid scenario values, unknown keys, bad arguments, missing files)
are reported as one line ``rvdjax COMMAND: error: ...`` on stderr (``rvdjax: error: ...``
before a command is known) with exit status 2, never a traceback. Python warnings (e.g. the
sampled-stability warning of ``build.simulation``) are printed as one line ``warning: ...`` on
stderr. Every option's help states its default (:class:`HelpFormatter`) and its unit.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
import warnings
from collections.abc import Callable

from rvdjax._io import atomic_write_json, atomic_write_npz

__all__ = [
    "main",
    "COMMANDS",
    "CLIError",
    "HelpFormatter",
    "add_scenario_args",
    "build_parser",
    "check_dtype",
    "error_line",
]

PROG = "rvdjax"
EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130

SLIDING_PHASE_NOTE = (
    "reach_time_bound is the fixed-time bound of the reaching phase only (every s_i reaches 0 "
    "within 1/(ks1 (1-l1)) + 1/(ks2 (l2-1)) in continuous time, Lemma 1 / NOTES 9); on s = 0 "
    "the sliding phase rho_dot = -G(rho)(k1 sig^l1(rho) + k2 sig^l2(rho)) needs its own time, "
    "so the pose errors settle later than reach_time. reach_time is measured on the sampled "
    "s the controller computed from its (possibly noisy) measurement."
)

TRAJECTORY_KEYS = (
    "t",
    "rho",
    "sigma",
    "s",
    "force",
    "torque",
    "rel_position",
    "attitude_error",
    "ks1",
    "ks2",
)


class CLIError(Exception):
    """A user error: printed as one line, exit status 2. ``prog``: the command it came from."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one-line ``CLIError`` (no usage dump)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise CLIError(f"{message} (see '{self.prog} --help')", prog=self.prog)


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help unless the help already gives its default.

    Flags (``store_true``), required options and options whose default is ``None`` are left
    as they are: their help says what happens when they are not given.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            not action.option_strings
            or action.required
            or "default" in text.lower()
            or default is None
            or default is argparse.SUPPRESS
            or isinstance(default, bool)
            or default == []
        ):
            return text
        return text + " (default: %(default)s)"


def error_line(prog: str, message: object) -> str:
    """The one-line form of a user error: ``PROG: error: MESSAGE`` (whitespace collapsed)."""
    return f"{prog}: error: {_one_line(message)}"


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {_one_line(message)}", file=sys.stderr)


def _warn(message: str) -> None:
    print(f"warning: {_one_line(message)}", file=sys.stderr)


# ----------------------------------------------------------------------------- helpers


def _load_scenario(path: str | None):
    from rvdjax.config import Scenario

    if path is None:
        return Scenario.paper()
    try:
        return Scenario.load(path)
    except FileNotFoundError:
        raise CLIError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise CLIError(f"config file {path} is a directory") from None
    except OSError as exc:
        raise CLIError(f"cannot read config file {path}: {exc.strerror or exc}") from None


def add_scenario_args(parser: argparse.ArgumentParser, set_example: str) -> None:
    """``--config FILE`` and the repeatable ``--set SECTION.KEY=VALUE`` every command that
    builds a scenario takes (read back by ``_load_scenario`` and ``Scenario.with_overrides``).
    ``set_example``: the command's own example, e.g. ``"--set sim.dt=0.001 (s)"``."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="scenario TOML file (default: the paper scenario, see 'rvdjax config paper'); "
        "missing keys take their defaults",
    )
    parser.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help=f"override one scenario key, value parsed as TOML, e.g. {set_example}; "
        "repeatable; units and ranges are listed by 'rvdjax config paper' and "
        "docs/configuration.md",
    )


def check_dtype(scn) -> None:
    """``sim.dtype`` usable in this process (float64 needs JAX's x64 mode), else a CLIError."""
    from rvdjax.build import resolve_dtype

    try:
        resolve_dtype(scn.sim.dtype)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _prepare_outdir(path: str) -> str:
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"--out {path}: exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--out {path}: cannot create directory: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise CLIError(f"--out {path}: directory is not writable")
    return path


def _fmt_time(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{x:.3g} s"


# ------------------------------------------------------------------------------ config


def _add_config(sub) -> None:
    p = sub.add_parser(
        "config",
        help="print a built-in scenario as TOML",
        description=(
            "Print a built-in scenario as TOML on stdout: every key with a comment giving its "
            "meaning, unit and valid range. Save it, edit it and pass it to "
            "'rvdjax simulate --config FILE'."
        ),
    )
    p.add_argument(
        "name",
        choices=["paper"],
        help="built-in scenario: 'paper' (Sahoo & Sinha with the reconstructed values of NOTES.md)",
    )
    p.set_defaults(func=_cmd_config)


def _cmd_config(args) -> int:
    from rvdjax.config import Scenario

    sys.stdout.write(Scenario.paper().to_toml())
    return 0


# ---------------------------------------------------------------------------- simulate


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="run one closed-loop rollout and write trajectory, summary, config and figures",
        description=(
            "Run one closed-loop rendezvous-and-docking rollout (fixed-time SMC) and write "
            "into --out DIR: trajectory.npz (arrays per recorded sample: t [s], rho, sigma, s, "
            "force [N], torque [N m], rel_position [m], attitude_error [rad], ks1, ks2), "
            "summary.json (metrics, reach time vs its fixed-time bound, horizon, dt, dtype, "
            "wall time; non-finite values such as 'never settled' are null), config.toml "
            "(the fully resolved scenario) and the figures fig2_position.png, "
            "fig3_attitude.png, fig4_force.png, fig5_torque.png, sliding_variable.png. "
            "The scenario is built in this order: --config (default: the paper scenario), "
            "--ideal, --no-noise, --set, --mode, --seed."
        ),
    )
    add_scenario_args(p, "--set sim.dt=0.001 (s) or --set controller.ks1=[1,1,1,2,2,2]")
    p.add_argument(
        "--seed",
        type=int,
        metavar="N",
        help="random seed (sets sim.seed; the rollout key is jax.random.key(N); default: "
        "sim.seed of the scenario, 0 for the paper)",
    )
    p.add_argument(
        "--no-noise",
        action="store_true",
        help="turn the measurement noise off (noise.pose = noise.twist = false); "
        "the disturbance and model mismatch stay",
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="ideal case: exact model (mismatch factors 1), no disturbance, no noise",
    )
    p.add_argument(
        "--mode",
        choices=["sampled", "continuous"],
        help="control mode (sets sim.mode): 'sampled' = zero-order hold over each control "
        "period sim.dt, 'continuous' = law evaluated at every solver stage (default: the "
        "scenario's, 'sampled' for the paper)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        required=True,
        help="output directory (created if needed; files in it are replaced atomically)",
    )
    p.add_argument(
        "--position-threshold",
        type=float,
        default=0.01,
        metavar="M",
        help="settling band of the docking-port position error (m; default 0.01)",
    )
    p.add_argument(
        "--attitude-threshold",
        type=float,
        default=1e-3,
        metavar="RAD",
        help="settling band of the attitude error angle (rad; default 0.001)",
    )
    p.add_argument(
        "--reach-threshold",
        type=float,
        default=1e-3,
        metavar="S",
        help="|s_i| below this counts as reached (rad/s or m/s; default 0.001)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_cmd_simulate)


def _check_positive(name: str, v: float) -> None:
    if not (v > 0 and math.isfinite(v)):
        raise CLIError(f"{name} = {v!r} is invalid: need a finite number > 0")


def _scenario_from_args(args):
    scn = _load_scenario(args.config)
    if args.ideal:
        scn = scn.ideal()
    if args.no_noise:
        scn = scn.replace(noise={"pose": False, "twist": False})
    overrides = list(args.set)
    if args.mode is not None:
        overrides.append(f'sim.mode="{args.mode}"')
    if args.seed is not None:
        overrides.append(f"sim.seed={args.seed}")
    return scn.with_overrides(overrides) if overrides else scn


_SIMULATE = None
_METRICS = None


def _jitted():
    """Module-level jitted rollout and metrics (compiled once per static structure)."""
    global _SIMULATE, _METRICS
    if _SIMULATE is None:
        import jax

        from rvdjax import closed_loop, metrics

        _SIMULATE = jax.jit(closed_loop.simulate)
        _METRICS = jax.jit(metrics.metrics)
    return _SIMULATE, _METRICS


def _cmd_simulate(args) -> int:
    t_start = time.perf_counter()
    for name in ("position_threshold", "attitude_threshold", "reach_threshold"):
        _check_positive("--" + name.replace("_", "-"), getattr(args, name))
    scn = _scenario_from_args(args)
    check_dtype(scn)
    outdir = _prepare_outdir(args.out)

    import jax
    import numpy as np

    import rvdjax
    from rvdjax import build, plots
    from rvdjax.config import ConfigError
    from rvdjax.metrics import UNITS, scenario_reach_time_bound

    try:
        sim = build.simulation(scn)
    except ConfigError:
        raise
    except ValueError as exc:  # e.g. float64 without x64
        raise CLIError(str(exc)) from None
    key = jax.random.key(scn.sim.seed)
    bound = scenario_reach_time_bound(scn)
    simulate, metrics_fn = _jitted()

    t0 = time.perf_counter()
    compiled = simulate.lower(sim, key).compile()
    t1 = time.perf_counter()
    traj = jax.block_until_ready(compiled(sim, key))
    t2 = time.perf_counter()
    m = metrics_fn(
        traj,
        position_threshold=args.position_threshold,
        attitude_threshold=args.attitude_threshold,
        reach_threshold=args.reach_threshold,
        reach_time_bound=bound,
    ).to_dict()
    if not m["finite"]:
        _warn("the trajectory has non-finite values: the rollout diverged")

    arrays = {k: np.asarray(getattr(traj, k)) for k in TRAJECTORY_KEYS}
    atomic_write_npz(os.path.join(outdir, "trajectory.npz"), arrays)
    scn.save(os.path.join(outdir, "config.toml"))
    figures = []
    if not args.no_figures:
        figures = list(plots.save_all(traj, outdir, reach_time_bound=bound))
    t3 = time.perf_counter()

    dt = float(scn.sim.dt)
    reached = math.isfinite(m["reach_time"]) and m["reach_time"] <= bound
    summary = {
        **m,
        "reached_within_bound": reached,
        "sliding_phase_note": SLIDING_PHASE_NOTE,
        "thresholds": {
            "position": args.position_threshold,
            "attitude": args.attitude_threshold,
            "reach": args.reach_threshold,
        },
        "units": UNITS,
        "horizon": sim.n_steps * dt,
        "dt": dt,
        "n_steps": sim.n_steps,
        "n_samples": int(arrays["t"].shape[0]),
        "save_every": scn.sim.save_every,
        "dtype": scn.sim.dtype,
        "mode": scn.sim.mode,
        "solver": scn.sim.solver,
        "substeps": scn.sim.substeps,
        "seed": scn.sim.seed,
        "compile_time_s": t1 - t0,
        "run_time_s": t2 - t1,
        "wall_time_s": t3 - t_start,
        "device": str(jax.devices()[0]),
        "rvdjax_version": rvdjax.__version__,
        "files": ["trajectory.npz", "summary.json", "config.toml", *figures],
    }
    atomic_write_json(os.path.join(outdir, "summary.json"), summary)

    p = summary
    lines = [
        f"rvdjax simulate: {p['horizon']:g} s horizon ({p['n_steps']} steps of {dt:g} s, "
        f"{p['dtype']}, {p['mode']}, {p['solver']}), seed {p['seed']}; wall time "
        f"{p['wall_time_s']:.2f} s (compile {p['compile_time_s']:.2f} s, "
        f"run {p['run_time_s']:.2f} s)",
        f"  final position error {m['final_position_error']:.4g} m; settling time (< "
        f"{args.position_threshold:g} m) {_fmt_time(m['position_settling_time'])}",
        f"  final attitude error {m['final_attitude_error']:.4g} rad; settling time (< "
        f"{args.attitude_threshold:g} rad) {_fmt_time(m['attitude_settling_time'])}",
        f"  reach time (all |s_i| < {args.reach_threshold:g}) {_fmt_time(m['reach_time'])} "
        f"vs fixed-time bound {bound:.3g} s (reaching phase only): "
        + ("within" if reached else "NOT within"),
        f"  delta-V {m['delta_v']:.4g} m/s; torque impulse {m['torque_impulse']:.4g} N m s; "
        f"max |F| {m['max_force']:.4g} N; max |M| {m['max_torque']:.4g} N m; "
        f"chattering {m['chattering']:.4g} N/s + N m/s",
        f"  wrote {outdir}: " + ", ".join(summary["files"]),
    ]
    print("\n".join(lines))
    return 0


# -------------------------------------------------------------------------------- main


#: Subcommand name -> builder ``f(subparsers)`` that adds it (sets ``func`` as default).
def _from_module(name: str) -> Callable:
    """Builder that imports ``rvdjax.<name>`` and calls its ``register_cli(subparsers)``."""

    def build(sub):
        return importlib.import_module(f"rvdjax.{name}").register_cli(sub)

    return build


COMMANDS: dict[str, Callable] = {
    "config": _add_config,
    "simulate": _add_simulate,
    "montecarlo": _from_module("montecarlo"),
    "compare": _from_module("compare"),
    "bench": _from_module("bench"),
    "tune": _from_module("tune"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="JAX-accelerated, differentiable simulator for coupled spacecraft "
        "rendezvous and docking on SE(3) (fixed-time sliding-mode control).",
        epilog="Run 'rvdjax COMMAND --help' for the options of a command (units and defaults).",
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for build in COMMANDS.values():
        build(sub)
    for p in sub.choices.values():
        if p.formatter_class is argparse.HelpFormatter:
            p.formatter_class = HelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from rvdjax.config import ConfigError

    prog = PROG
    with warnings.catch_warnings():
        warnings.simplefilter("default", UserWarning)
        warnings.showwarning = _show_warning
        try:
            parser = build_parser()
            args = parser.parse_args(argv)
            prog = f"{PROG} {args.command}"
            return int(args.func(args) or 0)
        except SystemExit as exc:  # --help
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        except (CLIError, ConfigError) as exc:
            print(error_line(getattr(exc, "prog", None) or prog, exc), file=sys.stderr)
            return EXIT_USAGE
        except OSError as exc:  # writing the outputs
            name = f"{exc.filename}: " if exc.filename else ""
            print(error_line(prog, f"{name}{exc.strerror or exc}"), file=sys.stderr)
            return EXIT_FAILURE
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
