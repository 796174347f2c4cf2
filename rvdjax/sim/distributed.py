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

A process count of 1 (no options, no cluster) never starts the runtime. ``docs/distributed.md``
shows launches by hand, on Slurm, with ``mpirun`` and as a Kubernetes indexed Job.
"""

from __future__ import annotations

import os
import re

import jax

from rvdjax._errors import UserError

__all__ = ["DistributedError", "cluster_detected", "initialize", "barrier"]

#: Seconds a process waits for the others to join (``jax.distributed`` default 300).
DEFAULT_TIMEOUT = 300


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


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout: int = DEFAULT_TIMEOUT,
) -> int:
    """Join the job; returns the process count (1: nothing was started).

    Give all of ``coordinator`` (``"HOST:PORT"`` of process 0), ``num_processes`` and
    ``process_id``, or none: then the runtime starts only inside a detected cluster launch
    (:func:`cluster_detected`, JAX's own detection). Must run before JAX's first operation
    (after ``rvdjax.sim.devices.configure_cpu_devices``). ``timeout`` (s): how long to wait
    for every process to join.
    """
    _check(coordinator, num_processes, process_id)
    if isinstance(timeout, bool) or not isinstance(timeout, int) or timeout < 1:
        raise DistributedError(f"--init-timeout {timeout!r} is invalid: need an integer >= 1 s")
    if coordinator is None and cluster_detected() is None:
        return 1
    if coordinator is not None and num_processes == 1:
        return 1
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=timeout,
        )
    except RuntimeError as exc:
        text = " ".join(str(exc).split())
        if "initialize should only be called once" in text:
            return jax.process_count()
        where = coordinator or cluster_detected()
        raise DistributedError(
            f"could not join the multi-process job ({where}): {text[:300]}"
        ) from None
    # The CPU collectives' (gloo) context is set up by the first collective, and that waits
    # only 30 s for the other processes: a process that reaches its first collective later
    # (compiling what another found in a compilation cache) would fail it. Set it up now,
    # while every process is here; later collectives wait as long as they must.
    barrier("rvdjax.distributed.initialize")
    return jax.process_count()


def barrier(name: str) -> None:
    """Wait until every process of the job reaches the barrier ``name`` (nothing in a
    single-process run)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
