"""rvdjax._signals through the command line: SIGTERM and SIGINT give exit 143 / 130 and one
line at every stage: in the command (in-process), when Python swallows the raise (a
``__del__``), while JAX is imported (a subprocess), and when the main thread is stuck in
native code (a subprocess: the watchdog's forced exit after the grace time)."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from rvdjax import _signals, cli
from rvdjax.cli import show_config
from rvdjax.cli.main import DEFAULT_RESUME_HINT

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Old(Exception):
    """What the test's own handler raises: seen only when main installs none."""


@pytest.fixture
def own_handlers():
    """SIGTERM and SIGINT raise _Old unless main replaces the handlers (as it must)."""

    def old(signum, frame):
        raise _Old(signum)

    before = {s: signal.signal(s, old) for s in (signal.SIGTERM, signal.SIGINT)}
    yield old
    for s, h in before.items():
        signal.signal(s, h)


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_in_the_command_is_one_line_and_its_status(
    capsys, monkeypatch, own_handlers, sig, status
):
    def run(args):
        os.kill(os.getpid(), sig)
        time.sleep(5)
        return 0

    monkeypatch.setattr(show_config, "run", run)
    t0 = time.perf_counter()
    rc = cli.main(["config", "paper"])
    err = capsys.readouterr().err
    assert rc == status and time.perf_counter() - t0 < 4
    assert err.count("\n") == 1
    assert err.startswith(f"rvdjax config: interrupted ({signal.Signals(sig).name}); ")
    assert "rerun the same command" in err
    assert signal.getsignal(sig) is own_handlers  # restored after the command


def test_a_signal_python_swallows_is_raised_again(capsys, monkeypatch):
    """A SIGINT whose KeyboardInterrupt lands in a ``__del__`` (as in JAX's garbage-collection
    callbacks) is only printed as "Exception ignored" by Python; the command must stop."""

    class Finalized:
        def __del__(self):
            signal.raise_signal(signal.SIGINT)  # the handler runs here: its raise is swallowed

    def run(args):
        Finalized()  # collected at once
        for _ in range(300):
            time.sleep(0.01)
        return 0

    monkeypatch.setattr(show_config, "run", run)
    t0 = time.perf_counter()
    rc = cli.main(["config", "paper"])
    err = capsys.readouterr().err
    assert rc == 130 and time.perf_counter() - t0 < 2, err  # not at the end: raised again
    assert err.splitlines()[-1].startswith("rvdjax config: interrupted (SIGINT); ")
    assert "Traceback" not in err and "Exception ignored" not in err


def test_interrupted_is_a_keyboard_interrupt_with_the_shell_status():
    e = _signals.Interrupted(signal.SIGTERM)
    assert isinstance(e, KeyboardInterrupt) and e.exit_status == 143 and e.name == "SIGTERM"
    assert _signals.exit_status(signal.SIGINT) == 130
    _signals.raise_if_pending()  # nothing pending: nothing raised


def _env(**extra):
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO, **extra}


def test_signals_at_start_up_and_in_native_code_are_one_line(tmp_path):
    """Two processes at once: (a) ``python -m rvdjax config paper`` sent SIGTERM 0.3 s after
    its start (JAX is still being imported: the signal is recorded and raised once the
    command starts); (b) a command stuck in one native call (pbkdf2, ~10 s) sent SIGTERM:
    the watchdog prints the line and exits after RVDJAX_GRACE_S = 1 s."""
    stuck = textwrap.dedent(
        """
        import hashlib, sys
        from rvdjax import cli
        from rvdjax.cli import show_config
        def run(args):
            print("started", flush=True)
            hashlib.pbkdf2_hmac("sha256", b"x", b"y", 30_000_000)  # one C call, GIL released
            return 0
        show_config.run = run
        sys.exit(cli.main(["config", "paper"]))
        """
    )
    early = subprocess.Popen(
        [sys.executable, "-m", "rvdjax", "config", "paper"],
        env=_env(),
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    native = subprocess.Popen(
        [sys.executable, "-c", stuck],
        env=_env(RVDJAX_GRACE_S="1"),
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.3)
    early.send_signal(signal.SIGTERM)
    assert native.stdout.readline() == "started\n", native.communicate()
    time.sleep(0.3)  # into the native call (a signal before it is raised by Python at once)
    t0 = time.perf_counter()
    native.send_signal(signal.SIGTERM)
    out, err = native.communicate(timeout=60)
    waited = time.perf_counter() - t0
    assert native.returncode == 143, err
    assert err.strip() == f"rvdjax config: interrupted (SIGTERM); {DEFAULT_RESUME_HINT}"
    assert 0.9 < waited < 5, waited
    out, err = early.communicate(timeout=60)
    assert early.returncode == 143, err
    assert out == "" and err.count("\n") == 1 and "interrupted (SIGTERM)" in err, err


def test_after_a_command_the_start_up_recorder_gives_way_to_the_defaults():
    """The recording handler of start-up (defer_early) must not outlive the command: a
    SIGTERM during the interpreter's exit (JAX's multi-process shutdown waits minutes) has to
    stop the process, so the defaults come back."""
    before = {s: signal.signal(s, _signals._handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with _signals.handling(print):
            assert signal.getsignal(signal.SIGTERM) is _signals._handler
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        for s, h in before.items():
            signal.signal(s, h)
