"""Test setup: JAX's 64-bit mode, and one persistent compilation cache for the whole run.

The suite's time is mostly XLA compiles, and the same program is often compiled more than
once in a run: by both pytest-xdist workers, by the notebooks' kernels and by the
subprocesses that run the CLI. Pointing every process at one cache directory (JAX's
persistent compilation cache, keyed by the compiled program, so a hit is the same
executable) compiles each program once. The directory is
``.pytest_cache/jax-compilation-cache-locked`` under the repository (set
``JAX_COMPILATION_CACHE_DIR`` to use another one); subprocesses inherit it through the
environment. Reads and writes are locked (a size limit, far above what the suite writes).
"""

import os
from pathlib import Path

os.environ.setdefault("RVDJAX_ENABLE_X64", "1")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache-locked"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# A size limit makes JAX lock the cache (filelock) around every read and write: without it a
# process can read an entry another process is still writing (a segfault in deserialising).
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(16 * 2**30))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import rvdjax  # noqa: E402,F401
