"""Test setup: JAX's 64-bit mode, and one persistent compilation cache for the subprocesses.

The suite's time is mostly XLA compiles. The processes it starts (the CLI, the notebooks'
kernels, the multi-process jobs) often compile the same program as each other (a killed
sweep's processes and its resume). They share one cache directory
(JAX's persistent compilation cache, keyed by the compiled program, so a hit is the same
executable): ``.pytest_cache/jax-compilation-cache-locked`` under the repository (set
``JAX_COMPILATION_CACHE_DIR`` to use another one), inherited through the environment. Reads
and writes are locked (a size limit, far above what the suite writes). The test processes
themselves do not use it: the two xdist workers run different files and hit it once in a
cold run, and writing each of their compiles to it cost 13-46 of 193 CPU-seconds on
``tests/core tests/control`` (two alternating pairs of runs); with it off in-process, a cold
``pytest -n 2`` took 923 CPU-seconds instead of 988 (2-core Xeon, 2026-12-20).

XLA's CPU code generation: the suite compiles with the classic (not the MLIR fusion)
emitters, LLVM at -O0, and each program's LLVM module in one piece (:data:`TEST_XLA_FLAGS`,
appended to ``XLA_FLAGS`` and so inherited by every subprocess and notebook kernel). The
programs and their floating-point semantics are the same (XLA's CPU fast math stays off);
they compile in about half the time and run slower, which suits tests of small batches.
Measured on a paper-scenario value-and-grad of 2 rollouts: 16.0 s -> 7.5 s compile;
``tests/sim/test_closed_loop.py`` cold: 112 s -> 77 s. Splitting the module for parallel
code generation (XLA's default, up to 32 parts) cost 10 % of a compile in ``llvm::SplitModule``
and gains nothing when both cores run a test worker: 8.0 -> 6.5 s (medians of 3, a paper
value-and-grad of 8 s with Heun steps). ``RVDJAX_TEST_XLA_DEFAULTS=1`` runs the suite with
XLA's default code generation instead; ``tests/test_xla_defaults.py`` runs a smoke set (closed
loop, Monte Carlo, gradient) that way in every run. Benchmarks never use these flags.

Tracing and lowering (about 40 % of the in-process compile time of a cold run) allocate
millions of short-lived Python objects, and the cyclic garbage collector's default
thresholds spent 4 % of it in ``gc_collect_main``; freezing what is imported and collecting
the youngest generation every 50 000 allocations made a paper value-and-grad's trace and
lowering 5.4 -> 4.5 s (medians of 3).
"""

import gc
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

#: XLA flags of the test processes (module doc).
TEST_XLA_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_backend_optimization_level=0",
    "--xla_cpu_parallel_codegen_split_count=1",
)
if os.environ.get("RVDJAX_TEST_XLA_DEFAULTS") != "1":
    _flags = os.environ.get("XLA_FLAGS", "").split()
    os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in TEST_XLA_FLAGS if f not in _flags])

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# The persistent cache serves the subprocesses only (module doc).
jax.config.update("jax_enable_compilation_cache", False)

from hypothesis import settings  # noqa: E402

import rvdjax  # noqa: E402,F401

# Hypothesis: in CI (``CI=true``, as ``.ci/run`` is run) the examples are derandomised (a
# fixed seed per test, no example database), so a run draws the same examples as the last
# one and a failure reproduces; ``--hypothesis-profile=ci`` gives the same draws locally, and
# ``--hypothesis-seed=N`` fixes a seed of one's own (README, "Quick start").
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("true", "1"):
    settings.load_profile("ci")

# Python's cyclic garbage collector (module doc): what is imported by now lives for the whole
# run, so it is moved out of the collected generations, and the youngest generation is
# collected every 50 000 allocations instead of 700.
gc.freeze()
gc.set_threshold(50_000, 20, 20)


#: The slowest test files, slowest first (seconds of tests per file in a cold run,
#: 2026-12-19). ``--dist loadfile`` hands each worker one file at a time, and xdist's default
#: order (the most tests first) leaves these few-test, long files to the end, where one worker
#: finishes them alone: a greedy schedule of the measured per-file times in that order loads
#: the two workers 456 s and 394 s, and in this order (longest first) 425 s and 425 s.
SLOW_FILES = (
    "studies/test_tune.py",
    "test_notebooks.py",
    "sim/test_distributed.py",
    "sim/test_closed_loop.py",
    "studies/test_montecarlo.py",
    "control/test_nn_smc.py",
    "core/test_lie.py",
    "core/test_integrate.py",
    "studies/test_flight.py",
    "bench/test_bench.py",
    "test_xla_defaults.py",
)
_missing = [f for f in SLOW_FILES if not (Path(__file__).resolve().parent / f).is_file()]
assert not _missing, f"tests/conftest.py SLOW_FILES names missing files: {_missing}"


def pytest_collection_modifyitems(session, config, items):
    """The files of :data:`SLOW_FILES` first, in that order, then the rest as collected
    (``--no-loadscope-reorder`` in ``pyproject.toml`` keeps this order under xdist)."""
    tests = Path(__file__).resolve().parent
    rank = {name: i for i, name in enumerate(SLOW_FILES)}

    def key(item):
        rel = Path(item.fspath).resolve().relative_to(tests).as_posix()
        return rank.get(rel, len(SLOW_FILES))

    items[:] = sorted(items, key=key)  # stable: each file's tests keep their order
