"""Devices: one JAX CPU device per core, and the 1-axis mesh a batch of rollouts is split over.

XLA runs one CPU device on about one core, so a batch only uses every core of a CPU when each
core is a device: :func:`configure_cpu_devices` sets that up before JAX's first operation
(the command line does it, ``--cpu-devices``). :func:`batch_shardings` gives the
``NamedSharding`` pair (split along the batch axis, replicated) over a list of devices that
Monte Carlo sweeps and the benchmarks both use. :func:`choose_engine` resolves the
``auto`` engine for a batch on those devices.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rvdjax._errors import UserError
from rvdjax.soa import ENGINES

__all__ = [
    "DeviceError",
    "check_platform",
    "configure_cpu_devices",
    "batch_shardings",
    "padded_size",
    "choose_engine",
    "ENGINE_CHOICES",
    "AUTO_MIN_BATCH",
    "BATCH_AXIS",
]

#: Name of the mesh axis rollouts are split along.
BATCH_AXIS = "batch"


class DeviceError(UserError, ValueError):
    """A device request that cannot be met (e.g. ``--cpu-devices`` after JAX started)."""


def _cores() -> int:
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity else (os.cpu_count() or 1)


def configure_cpu_devices(k: int | None = None) -> None:
    """Split the host CPU into ``k`` JAX devices (default: one per core) if JAX has not started.

    Must happen before JAX's first operation. Afterwards, or when ``XLA_FLAGS`` already sets
    a host device count, the default does nothing and an explicit ``k`` that does not match
    the devices JAX has is a :class:`DeviceError`. No effect on accelerators.
    """
    if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
        raise DeviceError(f"--cpu-devices = {k!r} is invalid: need an integer >= 1")
    if k is None and "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    want = _cores() if k is None else k
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError:  # JAX already started
        have = len(jax.devices("cpu"))
        if k is not None and have != k:
            raise DeviceError(
                f"--cpu-devices {k}: JAX already started with {have} CPU devices"
            ) from None


def _usable_platforms(failed: set[str]) -> list[str]:
    """The platforms this JAX has a backend for that may start here: the CPU always, an
    accelerator whose plugin (or ``libtpu``) is installed and that did not just fail."""
    import importlib.util

    from jax._src import xla_bridge

    names = ["cpu"]
    for name in getattr(xla_bridge, "_backend_factories", {}):
        if name == "cpu" or name in failed:
            continue
        if name == "tpu" and importlib.util.find_spec("libtpu") is None:
            continue
        names.append(name)
    return names


def check_platform() -> list[Any]:
    """JAX's devices, starting its backend; a requested platform (``JAX_PLATFORMS``) that is
    not available is a :class:`DeviceError` naming it and what is available (JAX itself ends
    in a bare ``AssertionError`` or a ``RuntimeError`` of several lines)."""
    try:
        return jax.devices()
    except (RuntimeError, AssertionError, ValueError) as exc:
        asked = os.environ.get("JAX_PLATFORMS") or jax.config.jax_platforms or ""
        failed = {p.strip() for p in str(asked).split(",") if p.strip()}
        why = " ".join(str(exc).split()).split(" (set JAX_PLATFORMS")[0][:200]
        raise DeviceError(
            f"JAX platform {asked or '(default)'!r} is not available here"
            f"{f' ({why})' if why else ''}; available: {', '.join(_usable_platforms(failed))}; "
            "set JAX_PLATFORMS to one of them, or unset it to let JAX choose"
        ) from None


def padded_size(n: int, n_devices: int) -> int:
    """The smallest multiple of ``n_devices`` that holds ``n`` rows (a batch split evenly
    over the batch axis; the extra rows are padding)."""
    return n_devices * math.ceil(n / n_devices)


def batch_shardings(devices: Sequence[Any]) -> tuple[NamedSharding, NamedSharding]:
    """``(split along the batch axis, replicated)`` over a 1-axis mesh of ``devices``."""
    mesh = Mesh(np.asarray(list(devices), dtype=object), (BATCH_AXIS,))
    return NamedSharding(mesh, P(BATCH_AXIS)), NamedSharding(mesh, P())


#: The engines a command takes: ``auto`` and those of ``rvdjax.soa.ENGINES``.
ENGINE_CHOICES = ("auto", *ENGINES)
#: ``auto`` picks ``batch_last`` for batches (per jitted call) of at least this many rollouts
#: on CPU devices: below a few hundred its longer compile outweighs its faster steps
#: (``docs/performance.md``).
AUTO_MIN_BATCH = 256


def choose_engine(engine: str, batch: int, devices: Sequence[Any]) -> tuple[str, str]:
    """``(engine, why)``: ``engine`` itself unless it is ``auto``, which is ``batch_last`` on
    CPU devices for a ``batch`` of at least :data:`AUTO_MIN_BATCH` rollouts per call and
    ``vmap`` elsewhere (small batches; accelerators, where ``batch_last`` is unmeasured).
    The values are the same either way (``rvdjax.soa``)."""
    if engine not in ENGINE_CHOICES:
        raise DeviceError(
            f"engine = {engine!r} is invalid: need one of {', '.join(ENGINE_CHOICES)}"
        )
    if engine != "auto":
        return engine, "as asked"
    platforms = sorted({d.platform for d in devices})
    if platforms != ["cpu"]:
        return "vmap", f"auto: {'/'.join(platforms)} devices"
    if batch < AUTO_MIN_BATCH:
        return "vmap", f"auto: batches of {batch} < {AUTO_MIN_BATCH} rollouts"
    return "batch_last", f"auto: CPU, batches of {batch} >= {AUTO_MIN_BATCH} rollouts"
