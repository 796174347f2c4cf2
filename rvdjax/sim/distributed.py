"""Processes: joining a multi-process JAX job (``jax.distributed``), one process per host.

rvdjax runs on JAX's own multi-controller runtime: every process runs the same command, calls
:func:`initialize` before JAX's first operation, and then sees every process's devices in
``jax.devices()`` (its own in ``jax.local_devices()``). On CPU the collectives are JAX's gloo
backend. What each study does with the processes:

- Monte Carlo (``rvdjax.studies.montecarlo``): process ``p`` of ``P`` runs the chunks
  ``k % P == p`` on its local devices and writes them into the shared output directory;
  process 0 writes the manifest and the results after a barrier.
- Tuning (``rvdjax.studies.tune``): every rollout batch is split over the global mesh of all
  processes' devices; gradients and objectives are summed across it, so every process takes
  the same step; process 0 writes the checkpoint and the results.

A process count of 1 (no options, no cluster) never starts the runtime. Faults (a process
that never comes, a missing coordinator, a held port, a process lost mid-job) end every
surviving process with one line instead of JAX's C++ abort (:func:`initialize`).
``docs/distributed.md`` shows launches by hand, on Slurm, with ``mpirun`` and as a
Kubernetes indexed Job, and the faults.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import socket
import sys
import threading

import jax

from rvdjax._errors import UserError

__all__ = [
    "DistributedError",
    "cluster_detected",
    "initialize",
    "barrier",
    "lost",
    "is_peer_failure",
]

#: Seconds a process waits for the others to join (``jax.distributed`` default 300).
DEFAULT_TIMEOUT = 300
#: Longest heartbeat timeout (s, ``jax.distributed``'s default): a process silent for
#: ``min(timeout, MAX_HEARTBEAT_S)`` counts as dead.
MAX_HEARTBEAT_S = 100


class DistributedError(UserError, ValueError):
    """Process options that cannot start a multi-process job."""


def _int_env(name: str) -> int:
    try:
        return int(os.environ.get(name, "1").split("(")[0])
    except ValueError:
        return 1


#: The variables JAX's own cluster detection reads (``jax._src.clusters``), per launcher.
_SLURM = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
_OMPI = ("OMPI_MCA_orte_hnp_uri", "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK")


def cluster_detected() -> str | None:
    """The launcher of a multi-process job this process is part of, detected from its
    environment, or None: ``"slurm"`` (a Slurm job step, ``srun``, of ``SLURM_NTASKS > 1``
    tasks) or ``"ompi"`` (Open MPI's ``mpirun -np P``, ``P > 1``; versions that set
    ``OMPI_MCA_orte_hnp_uri``). JAX reads the coordinator, the process count and this
    process's index from the same variables; other launchers pass the three options."""
    if all(v in os.environ for v in _SLURM) and _int_env("SLURM_NTASKS") > 1:
        return "slurm"
    if all(v in os.environ for v in _OMPI) and _int_env("OMPI_COMM_WORLD_SIZE") > 1:
        return "ompi"
    return None


_ADDRESS = re.compile(r"^(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def _check(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise DistributedError(
            "--coordinator, --num-processes and --process-id go together: give all three "
            "(or none, to run as one process or let a Slurm / Open MPI launch be detected)"
        )
    if not any(given):
        return
    m = _ADDRESS.match(str(coordinator))
    if m is None or not 1 <= int(m.group(2)) <= 65535:
        raise DistributedError(
            f"--coordinator {coordinator!r} is invalid: need HOST:PORT with 1 <= PORT <= 65535 "
            "(the address of process 0, e.g. 127.0.0.1:12345)"
        )
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise DistributedError(f"--num-processes {num_processes!r} is invalid: need >= 1")
    if (
        isinstance(process_id, bool)
        or not isinstance(process_id, int)
        or not 0 <= process_id < num_processes
    ):
        raise DistributedError(
            f"--process-id {process_id!r} is invalid: need 0 <= process id < --num-processes "
            f"{num_processes}"
        )


def _port_free(coordinator: str) -> str | None:
    """Why process 0 cannot serve ``HOST:PORT`` (its port taken), or None. JAX's service
    binds every interface (``[::]:PORT``); a port another program holds crashed it."""
    port = int(coordinator.rsplit(":", 1)[1])
    for family, addr in ((socket.AF_INET6, ("::", port)), (socket.AF_INET, ("0.0.0.0", port))):
        try:
            with socket.socket(family, socket.SOCK_STREAM) as sock:
                sock.bind(addr)
            return None
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return f"port {port} is already in use on this host"
            continue  # e.g. no IPv6: try IPv4
    return None


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout: int = DEFAULT_TIMEOUT,
    prog: str = "rvdjax",
) -> int:
    """Join the job; returns the process count (1: nothing was started).

    Give all of ``coordinator`` (``"HOST:PORT"`` of process 0), ``num_processes`` and
    ``process_id``, or none: then the runtime starts only inside a detected cluster launch
    (:func:`cluster_detected`, JAX's own detection). Must run before JAX's first operation
    (after ``rvdjax.sim.devices.configure_cpu_devices``). ``timeout`` (s): how long to wait
    for every process to join, and the heartbeat timeout (at most
    :data:`MAX_HEARTBEAT_S`): a process silent that long counts as dead.

    Faults are a :class:`DistributedError` (one line, exit 2) instead of JAX's C++ abort
    (SIGABRT, a stack trace): a peer that never arrives or a coordinator that is not there
    (after ``timeout`` s), a coordinator port already held (at once, in process 0). Once
    joined, a peer that dies or hangs (silent for half the heartbeat timeout, at least
    :data:`MIN_SILENCE_S` s), a collective it broke, or process 0's death (JAX's runtime
    then terminates, :func:`_catch_terminate`) ends every other process with one line
    ``PROG: error: ...`` and exit status 1 (:func:`lost`).
    """
    _check(coordinator, num_processes, process_id)
    if isinstance(timeout, bool) or not isinstance(timeout, int) or timeout < 1:
        raise DistributedError(f"--init-timeout {timeout!r} is invalid: need an integer >= 1 s")
    if coordinator is None and cluster_detected() is None:
        return 1
    if coordinator is not None and num_processes == 1:
        return 1
    where = coordinator or cluster_detected()
    if coordinator is not None and process_id == 0:
        busy = _port_free(coordinator)
        if busy:
            raise DistributedError(
                f"--coordinator {coordinator}: {busy}: process 0 serves the job there; choose "
                "another port (the same in every process)"
            )
    heartbeat = max(min(timeout, MAX_HEARTBEAT_S), 2 * MIN_SILENCE_S)
    from jax._src import distributed as jax_distributed

    if not os.environ.get("JAX_LOGGING_LEVEL"):  # JAX's C++ logs: a dozen lines per fault
        jax.config.update("jax_logging_level", "CRITICAL")
    real = jax_distributed._jax
    jax_distributed._jax = _WithFaultCallback(real)
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=timeout,
            heartbeat_timeout_seconds=heartbeat,
        )
    except RuntimeError as exc:
        text = " ".join(str(exc).split())
        if "initialize should only be called once" in text:
            return jax.process_count()
        _forget(jax_distributed.global_state)
        if text == "std::bad_cast":  # the fault callback's (see _WithFaultCallback)
            text = "not every process arrived (a process not started, or process 0 not there)"
        raise DistributedError(
            f"could not join the multi-process job ({where}) within --init-timeout {timeout} "
            f"s: {text[:300]}; start every process with the same --coordinator (process 0's "
            "address) and --num-processes"
        ) from None
    finally:
        jax_distributed._jax = real
    _start_watch(jax_distributed.global_state.client, where, heartbeat // 2, prog)
    # The CPU collectives' (gloo) context is set up by the first collective, and that waits
    # only 30 s for the other processes: a process that reaches its first collective later
    # (compiling what another found in a compilation cache) would fail it. Set it up now,
    # while every process is here; later collectives wait as long as they must.
    barrier("rvdjax.distributed.initialize")
    return jax.process_count()


def _forget(state) -> None:
    """Drop a failed join's client and service, so that JAX's exit hook does not shut them
    down again (a traceback after the one line)."""
    with contextlib.suppress(Exception):
        state.shutdown()
    for name in ("client", "service", "preemption_sync_manager"):
        if hasattr(state, name):
            setattr(state, name, None)


class _WithFaultCallback:
    """JAX's extension module, with its runtime client given a fault callback: with JAX's
    default one, a join that times out is a fatal C++ error (SIGABRT and a stack trace after
    13 s). Any Python callback makes it an exception of ``connect`` instead (jaxlib 0.10
    cannot pass the status to Python: the exception is a ``std::bad_cast``)."""

    def __init__(self, module):
        self._module = module

    def __getattr__(self, name):
        return getattr(self._module, name)

    def get_distributed_runtime_client(self, *args, **kw):
        kw.setdefault("missed_heartbeat_callback", _fault)
        return self._module.get_distributed_runtime_client(*args, **kw)


def _fault(*status) -> None:  # pragma: no cover - never called (see _WithFaultCallback)
    pass


def barrier(name: str) -> None:
    """Wait until every process of the job reaches the barrier ``name`` (nothing in a
    single-process run); a peer lost on the way ends the process (:func:`lost`)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        try:
            multihost_utils.sync_global_devices(name)
        except Exception as exc:  # gloo: "Connection closed by peer"
            lost(f"at the barrier {name}: {' '.join(str(exc).split())[:200]}")


#: Seconds between two signs of life of a process (a thread of each, through the job's
#: key-value store).
BEAT_S = 1.0
#: A peer silent this long (s) at least counts as lost (JAX's heartbeat: twice as long).
MIN_SILENCE_S = 10
_watch = {"where": "", "prog": "rvdjax", "exiting": False}


def lost(why: str) -> None:
    """End this process of a job whose peer is gone: one line, exit status 1 (without JAX's
    shutdown, which would wait for the lost peer)."""
    print(
        f"{_watch['prog']}: error: the multi-process job ({_watch['where']}) lost a process "
        f"{why}; what was stored is kept: rerun the same command in every process to resume",
        file=sys.stderr,
    )
    with contextlib.suppress(Exception):
        sys.stderr.flush()
        sys.stdout.flush()
    os._exit(1)


def is_peer_failure(exc: BaseException) -> bool:
    """Whether ``exc`` (raised by a collective of a multi-process job) says a peer is gone."""
    text = str(exc)
    marks = ("Gloo", "Connection closed by peer", "Connection reset by peer")
    return any(k in text for k in marks) and jax.process_count() > 1  # the text first: cheap


def _start_watch(client, where: str, silence: int, prog: str) -> None:
    """A daemon thread: every :data:`BEAT_S` s, this process's sign of life into the job's
    key-value store and a look at the others'; a peer silent ``silence`` s, or the store gone
    (process 0, which serves it, died), ends this process (:func:`lost`) before JAX's
    heartbeat would abort it."""
    import atexit
    import time

    if client is None:  # pragma: no cover
        return
    _watch.update(where=where, prog=prog)
    me, count = jax.process_index(), jax.process_count()
    atexit.register(_watch.update, exiting=True)  # before JAX's shutdown (LIFO): beat on

    def run() -> None:
        seen: dict[str, tuple[str, float]] = {}
        start = time.monotonic()
        n = 0
        while True:
            time.sleep(BEAT_S)
            n += 1
            try:
                client.key_value_set(f"rvdjax/alive/{me}", str(n), True)
                beats = {
                    k.rsplit("/", 1)[-1]: v for k, v in client.key_value_dir_get("rvdjax/alive/")
                }
            except Exception as exc:
                if _watch["exiting"]:
                    return
                text = " ".join(str(exc).split())[:120]
                lost(f"(process 0 and its coordination service are gone: {text})")
            if _watch["exiting"]:
                continue
            now = time.monotonic()
            for i in map(str, range(count)):
                if i == str(me):
                    continue
                v = beats.get(i)
                if i not in seen or seen[i][0] != v:
                    seen[i] = (v, now if v is not None or i in seen else start)
                elif now - seen[i][1] > silence:
                    lost(f"(process {i}: no sign of life for {silence} s: it died or hangs)")

    threading.Thread(target=run, name="rvdjax-peers", daemon=True).start()
    _catch_terminate()


_terminate = {}


def _catch_terminate() -> None:
    """Make C++'s ``std::terminate`` end the process with :func:`lost`'s line: when process 0
    dies, JAX's client reports it at once through its fault callback, which cannot reach
    Python (``_WithFaultCallback``) and terminates the process (SIGABRT) before the watch
    thread notices. ``libstdc++``'s ``set_terminate``, through ``ctypes``; where that is not
    there, nothing changes."""
    import ctypes

    try:
        lib = ctypes.CDLL("libstdc++.so.6")
        set_terminate = lib._ZSt13set_terminatePFvvE
    except (OSError, AttributeError):  # pragma: no cover - another C++ runtime
        return
    handler = ctypes.CFUNCTYPE(None)(
        lambda: lost("(JAX's runtime failed: process 0 and its coordination service are gone?)")
    )
    set_terminate.restype = ctypes.c_void_p
    set_terminate.argtypes = [ctypes.CFUNCTYPE(None)]
    set_terminate(handler)
    _terminate["handler"] = handler  # kept alive for the process's life
