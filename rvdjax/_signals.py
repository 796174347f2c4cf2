"""Stopping on SIGTERM and SIGINT alike: one exception in the main thread, at every stage.

A batch scheduler (Slurm, Kubernetes) stops a job with SIGTERM, a user with Ctrl-C (SIGINT).
Either becomes :class:`Interrupted` (a ``KeyboardInterrupt``) in the main thread, so the
``try``/``finally`` of every writer runs (files are written atomically, ``rvdjax.io``: a
chunk is never half-written) and the command line prints one line and exits ``128 + signal``
(143, 130). Three things make it land at every stage (:func:`handling`): before the command
runs (importing JAX, :func:`defer_early`) a signal is only recorded and raised once the
command starts; a raise that Python swallows (one landing in a garbage-collection callback or
a ``__del__`` is only printed as "Exception ignored") is raised again (``sys.unraisablehook``),
and the loops of the studies poll :func:`raise_if_pending` between chunks and steps; a main
thread stuck in native code (a long XLA compile or chunk) gets :data:`GRACE_S` seconds, then
the one line is printed and the process exits with the same status.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading
from collections.abc import Callable, Iterator

__all__ = [
    "Interrupted",
    "GRACE_S",
    "exit_status",
    "defer_early",
    "handling",
    "acknowledge",
    "pending",
    "raise_if_pending",
]

#: Seconds between a signal and a forced exit when the main thread does not get back to Python
#: (Slurm waits 30 s, ``KillWait``, and Kubernetes 30 s, before SIGKILL); ``RVDJAX_GRACE_S``.
GRACE_S = 20.0

SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The byte that asks the watchdog to raise a swallowed signal again (not a signal number).
_AGAIN = 255


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: ``signum`` and the exit status ``128 + signum``."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_status(self) -> int:
        return exit_status(self.signum)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def exit_status(signum: int) -> int:
    """The shell's status of a process stopped by ``signum``: ``128 + signum``."""
    return 128 + int(signum)


_state = {"pending": None, "raise": False, "acknowledged": False, "in_hook": False, "again": False}


def pending() -> int | None:
    """The first signal received since handling began, or None."""
    return _state["pending"]


def raise_if_pending() -> None:
    """Raise :class:`Interrupted` if a signal came and was not raised yet (or was swallowed):
    the polls between chunks and steps."""
    if _state["pending"] is not None and _state["raise"]:
        raise Interrupted(_state["pending"])


def _handler(signum, frame) -> None:
    if _state["pending"] is None:
        _state["pending"] = signum
    if _state["raise"] and not _state["in_hook"]:  # not into the hook of a swallowed raise
        _state["again"] = False  # set again by the hook if this raise is swallowed
        raise Interrupted(_state["pending"])


def _cli_process() -> bool:
    """Whether this interpreter runs the command line (``rvdjax ...``, ``python -m rvdjax``)."""
    argv = list(getattr(sys, "orig_argv", ()))
    if "-m" in argv[:-1] and argv[argv.index("-m") + 1].split(".")[0] == "rvdjax":
        return True
    return os.path.basename(sys.argv[0] if sys.argv else "") == "rvdjax"


def defer_early() -> None:
    """In a command-line process, record SIGINT and SIGTERM from now on (importing JAX takes
    a second); the command raises them once it starts (:func:`handling`). Elsewhere (a
    library user's process) nothing changes."""
    if not _cli_process() or threading.current_thread() is not threading.main_thread():
        return
    for s in SIGNALS:
        with contextlib.suppress(ValueError, OSError):
            signal.signal(s, _handler)


@contextlib.contextmanager
def handling(report: Callable[[int], None]) -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread while the block runs
    (one recorded by :func:`defer_early` at the block's first :func:`raise_if_pending`); the
    previous handlers come back after.

    ``report(signum)``: prints the one line; called by the watchdog before a forced exit when
    the main thread is stuck for :data:`GRACE_S` s (the block's handler prints it otherwise,
    and then calls :func:`acknowledge`). Outside the main thread: nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    grace = float(os.environ.get("RVDJAX_GRACE_S", GRACE_S))
    old = {s: signal.getsignal(s) for s in SIGNALS}
    r, w = os.pipe()
    os.set_blocking(w, False)
    old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    old_hook = sys.unraisablehook
    stop = threading.Event()
    _state.update({"raise": True, "acknowledged": False})

    def unraisable(u) -> None:  # a raise that landed where Python cannot propagate it
        if isinstance(u.exc_value, Interrupted):
            _state.update(in_hook=True, again=True, pending=_state["pending"] or u.exc_value.signum)
            try:
                os.write(w, bytes([_AGAIN]))  # the watchdog raises it again, from outside
            except OSError:
                pass
            finally:
                _state["in_hook"] = False
            return
        old_hook(u)

    def force(signum: int) -> None:
        if not stop.is_set() and not _state["acknowledged"]:
            report(signum)
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os._exit(exit_status(signum))

    def watchdog() -> None:
        import _thread

        timer = None
        while not stop.is_set():
            try:  # the C-level handler writes the signal number at once, even in native code
                ready = select.select([r], [], [], 0.2 if _state["again"] else None)[0]
                got = os.read(r, 64) if ready else b""
            except OSError:
                break
            if stop.is_set():
                break
            if _state["again"] and _state["pending"] is not None:  # swallowed: raise it again
                _thread.interrupt_main(_state["pending"])  # the handler runs in the main thread
            signums = [b for b in got if b in SIGNALS]
            if signums and timer is None:
                timer = threading.Timer(grace, force, (_state["pending"] or signums[0],))
                timer.daemon = True
                timer.start()
        if timer is not None:
            timer.cancel()

    thread = threading.Thread(target=watchdog, name="rvdjax-signals", daemon=True)
    for s in SIGNALS:
        signal.signal(s, _handler)
    sys.unraisablehook = unraisable
    thread.start()
    try:
        yield  # a signal that came while starting up: the first raise_if_pending raises it
    finally:
        stop.set()
        with contextlib.suppress(OSError):
            os.write(w, b"\0")
        for s, h in old.items():  # start-up's recording handler: Python's defaults again
            if h is _handler or h is None:
                h = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
            signal.signal(s, h)
        signal.set_wakeup_fd(old_fd)
        sys.unraisablehook = old_hook
        thread.join(1.0)
        os.close(r)
        os.close(w)
        _state.update({"raise": False, "pending": None, "again": False})


def acknowledge() -> None:
    """The interruption was reported: the watchdog must not force an exit."""
    _state["acknowledged"] = True
