"""What the subcommands share: the one-line error type, the help formatter, the scenario
options (``--config``, ``--set``) and reading them back, checks of ``--out`` and ``sim.dtype``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile

from rvdjax._errors import UserError
from rvdjax.config import PRESETS, Scenario, preset
from rvdjax.config.schema import SEED_MAX
from rvdjax.sim import distributed
from rvdjax.sim.build import resolve_dtype
from rvdjax.sim.devices import (
    AUTO_MIN_BATCH,
    ENGINE_CHOICES,
    check_platform,
    configure_cpu_devices,
)

__all__ = [
    "CLIError",
    "Parser",
    "HelpFormatter",
    "error_line",
    "one_line",
    "warn",
    "add_scenario_args",
    "load_scenario",
    "scenario_from_args",
    "check_dtype",
    "int_in",
    "SEED_TYPE",
    "INT32_MAX",
    "check_positive",
    "check_outdir",
    "check_outfile",
    "prepare_outdir",
    "add_device_args",
    "start_devices",
]


class CLIError(UserError):
    """A user error of the command line: printed as one line, exit status 2. ``prog``: the
    command it came from."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class Parser(argparse.ArgumentParser):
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


def one_line(text: object) -> str:
    """``text`` with its whitespace collapsed to single spaces."""
    return " ".join(str(text).split())


#: The longest error line printed (a message naming a huge value or key list is cut).
MAX_ERROR_CHARS = 2000


def error_line(prog: str, message: object) -> str:
    """The one-line form of a user error: ``PROG: error: MESSAGE`` (at most
    :data:`MAX_ERROR_CHARS` characters of it)."""
    text = one_line(message)
    if len(text) > MAX_ERROR_CHARS:
        text = f"{text[: MAX_ERROR_CHARS - 40]}... ({len(text)} characters)"
    return f"{prog}: error: {text}"


def _bound(x: int) -> str:
    return {SEED_MAX: "2^63 - 1", INT32_MAX: "2^31 - 1"}.get(x, str(x))


def int_in(lo: int, hi: int, note: str = ""):
    """An argparse ``type``: an integer with ``lo <= value <= hi`` (``note``: why the bound),
    else argparse's one-line error naming the option and the range."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not an integer") from None
        if not lo <= v <= hi:
            shown = text if len(text) <= 40 else f"{text[:20]}... ({len(text)} digits)"
            raise argparse.ArgumentTypeError(
                f"{shown} is out of range: need {_bound(lo)} <= value <= {_bound(hi)}"
                + (f" ({note})" if note else "")
            )
        return v

    parse.__name__ = "integer"
    return parse


#: Most rollouts, chunks, steps and counts an option takes (32-bit indices).
INT32_MAX = 2**31 - 1
#: ``--seed``: what ``jax.random.key`` takes (``rvdjax.config.schema.SEED_MAX``).
SEED_TYPE = int_in(0, SEED_MAX, "jax.random.key's 64-bit seed")
#: Most CPU devices ``--cpu-devices`` makes (each is a thread pool of XLA's).
MAX_CPU_DEVICES = 1024
#: Longest ``--init-timeout`` (s): a day.
MAX_INIT_TIMEOUT = 86_400
#: Most processes of a job.
MAX_PROCESSES = 65_536


def warn(message: object) -> None:
    """``warning: MESSAGE`` on stderr, one line."""
    print(f"warning: {one_line(message)}", file=sys.stderr)


def add_scenario_args(parser: argparse.ArgumentParser, set_example: str) -> None:
    """``--preset NAME``, ``--config FILE`` and the repeatable ``--set SECTION.KEY=VALUE``
    every command that builds a scenario takes (read back by :func:`scenario_from_args`).
    ``set_example``: the command's own example, e.g. ``"--set sim.dt=0.001 (s)"``."""
    parser.add_argument(
        "--preset",
        choices=list(PRESETS),
        default="paper",
        help="the base scenario: paper (Sahoo & Sinha, unbounded actuators) or realistic (a "
        "flight-like docking: 2 N thrusters, 0.2 N m wheels, 2 cm navigation, 10 Hz, an "
        "approach corridor; docs/concepts.md); 'rvdjax config NAME' prints it",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="scenario TOML file (default: none, the preset as it is); missing keys take the "
        "preset's values",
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


def load_scenario(path: str | None, preset_name: str = "paper") -> Scenario:
    """The scenario of ``--preset`` and ``--config`` (the preset alone without a file; a
    file's missing keys take the preset's values); file errors are one line."""
    base = preset(preset_name)
    if path is None:
        return base
    try:
        return Scenario.load(path, base)
    except FileNotFoundError:
        raise CLIError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise CLIError(f"config file {path} is a directory") from None
    except OSError as exc:
        raise CLIError(f"cannot read config file {path}: {exc.strerror or exc}") from None


def scenario_from_args(args: argparse.Namespace, pre: list[str] = ()) -> Scenario:
    """``--config``, then the overrides ``pre`` (a command's presets), then ``--set``; the
    resulting ``sim.dtype`` is checked to be usable (:func:`check_dtype`)."""
    scn = load_scenario(args.config, args.preset)
    overrides = [*pre, *args.set]
    if overrides:
        scn = scn.with_overrides(overrides)
    check_dtype(scn)
    return scn


def check_dtype(scn: Scenario) -> None:
    """``sim.dtype`` usable in this process (float64 needs JAX's x64 mode), else a CLIError;
    first JAX's platform (``check_platform``: this is the commands' first use of JAX)."""
    check_platform()
    try:
        resolve_dtype(scn.sim.dtype)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def check_positive(name: str, v: float | None, allow_zero: bool = False) -> None:
    """An option's value ``v`` is finite and > 0 (>= 0 with ``allow_zero``), else a CLIError;
    ``None`` (not given) passes."""
    if v is None:
        return
    ok = v > 0 or (allow_zero and v == 0)
    if not ok or (isinstance(v, float) and not math.isfinite(v)):
        need = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise CLIError(f"{name} = {v!r} is invalid: need {need}")


def _probe(directory: str, what: str) -> None:
    """Create and remove a file in ``directory``: whether this process can write there (the
    permission bits say nothing for root, nor for a read-only file system)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".rvdjax-probe-", dir=directory)
    except OSError as exc:
        raise CLIError(f"{what}: cannot write there: {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(name)


def check_outdir(path: str) -> None:
    """``--out`` can be created and written (checked without creating anything)."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"--out {path}: exists and is not a directory")
    parent = os.path.abspath(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise CLIError(f"--out {path}: {parent} is not a directory")
    _probe(parent, f"--out {path}")


def check_outfile(path: str, option: str = "--out") -> None:
    """A file option (``--out FILE``) names a file this process can write atomically."""
    if os.path.isdir(path):
        raise CLIError(f"{option} {path}: is a directory")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise CLIError(f"{option} {path}: the directory {directory} does not exist")
    _probe(directory, f"{option} {path}")


def prepare_outdir(path: str) -> str:
    """Create ``--out`` (or check the existing one is a writable directory)."""
    check_outdir(path)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--out {path}: cannot create directory: {exc.strerror or exc}") from None
    _probe(path, f"--out {path}")
    return path


def add_engine_arg(parser: argparse.ArgumentParser, batch: str) -> None:
    """``--engine``: how a batch of rollouts is vectorised (``batch``: what a batch is)."""
    parser.add_argument(
        "--engine",
        choices=list(ENGINE_CHOICES),
        default="auto",
        help="how a batch of rollouts is vectorised: vmap (batch axis first; fast to compile), "
        "batch_last (structure of arrays, one [B] array per component: faster per rollout on "
        "CPU for large batches, longer to compile) or auto (default: batch_last on CPU for "
        f"{batch} of {AUTO_MIN_BATCH}+ rollouts, else vmap; the choice is printed and saved). "
        "The values are the same either way, so a resume may switch",
    )


def add_device_args(parser: argparse.ArgumentParser, processes: bool = True) -> None:
    """``--cpu-devices K`` and, with ``processes``, the multi-process options
    ``--coordinator HOST:PORT --num-processes P --process-id I [--init-timeout S]`` (read by
    :func:`start_devices`)."""
    parser.add_argument(
        "--cpu-devices",
        type=int_in(1, MAX_CPU_DEVICES),
        default=None,
        metavar="K",
        help="expose K CPU devices to shard over (default: one per CPU core, when JAX has not "
        "started yet and XLA_FLAGS does not set it; no effect on accelerators)",
    )
    if not processes:
        return
    g = parser.add_argument_group(
        "multi-process (jax.distributed; docs/distributed.md)",
        "run the same command in P processes, one per host, with --out on a shared file "
        "system; without these options a Slurm or Open MPI launch of P > 1 tasks is detected",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="address of process 0, the same in every process (default: none, one process)",
    )
    g.add_argument(
        "--num-processes",
        type=int_in(1, MAX_PROCESSES),
        metavar="P",
        help="number of processes (default: none)",
    )
    g.add_argument(
        "--process-id",
        type=int_in(0, MAX_PROCESSES - 1),
        metavar="I",
        help="this process, 0 <= I < P (default: none)",
    )
    g.add_argument(
        "--init-timeout",
        type=int_in(1, MAX_INIT_TIMEOUT),
        default=distributed.DEFAULT_TIMEOUT,
        metavar="S",
        help="seconds to wait for every process to join",
    )


def start_devices(args: argparse.Namespace) -> int:
    """Set up the CPU devices and join the multi-process job of :func:`add_device_args`'s
    options, before JAX's first operation, then start the backend (a platform that is not
    available: one line, ``rvdjax.sim.devices.check_platform``); returns the process count."""
    configure_cpu_devices(args.cpu_devices)
    count = distributed.initialize(
        args.coordinator,
        args.num_processes,
        args.process_id,
        timeout=args.init_timeout,
        prog=f"rvdjax {args.command}",
    )
    check_platform()
    return count
