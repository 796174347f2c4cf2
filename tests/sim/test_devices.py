"""rvdjax.sim.devices: the CPU device request is validated, refused once JAX has started with
another count (and otherwise a no-op), and the shardings split the batch axis over the mesh."""

import inspect
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from rvdjax.sim import devices

REPO = Path(__file__).resolve().parents[2]


def test_cpu_device_requests():
    have = len(jax.devices("cpu"))  # JAX has started: a request must match or is refused
    devices.configure_cpu_devices(have)
    devices.configure_cpu_devices(None)  # the default never fails
    with pytest.raises(devices.DeviceError, match=f"JAX already started with {have}"):
        devices.configure_cpu_devices(have + 1)
    # the function's own check (of what a command line passes), past the runtime type check
    # of its annotation (which refuses 1.5 first, as a TypeError)
    unchecked = inspect.unwrap(devices.configure_cpu_devices)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(devices.DeviceError, match="--cpu-devices"):
            unchecked(bad)
    with pytest.raises((devices.DeviceError, TypeError)):
        devices.configure_cpu_devices(1.5)


_SPLIT = """
import jax, numpy as np
from rvdjax.sim import devices
devices.configure_cpu_devices(2)
devs = jax.devices()
assert len(devs) == 2, devs
batch, rep = devices.batch_shardings(devs)
assert tuple(batch.spec) == (devices.BATCH_AXIS,) and tuple(rep.spec) == ()
assert rep.mesh.axis_names == (devices.BATCH_AXIS,)
x = jax.device_put(np.arange(8.0).reshape(4, 2), batch)
shards = sorted(x.addressable_shards, key=lambda sh: sh.device.id)
assert [sh.device for sh in shards] == sorted(devs, key=lambda d: d.id)
for i, sh in enumerate(shards):  # device i holds rows 2i, 2i + 1, whole
    want = np.arange(8.0).reshape(4, 2)[2 * i : 2 * i + 2]
    np.testing.assert_array_equal(np.asarray(sh.data), want)
y = jax.device_put(np.arange(3.0), rep)
assert all(np.array_equal(np.asarray(sh.data), np.arange(3.0)) for sh in y.addressable_shards)
assert len(y.addressable_shards) == 2
print("split ok")
"""


def test_batch_shardings_split_the_batch_axis():
    """On two CPU devices (a fresh process: the count is fixed when JAX starts), the split
    sharding gives each device its contiguous block of rows of the batch axis, and the
    replicated one the whole array (with one device a split cannot be told from a copy)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    proc = subprocess.run(
        [sys.executable, "-c", _SPLIT], env=env, cwd=REPO, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0 and "split ok" in proc.stdout, proc.stderr[-3000:]
