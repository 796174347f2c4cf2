"""Benchmarks: the workloads that are timed (``workload``), how they are measured
(``measure``), the NumPy/SciPy baselines of a source checkout (``baselines``) and the sets of
``rvdjax bench`` (``run``). The full sweeps and their result files are ``benchmarks/``."""

from rvdjax.bench.measure import (
    batch_keys,
    environment,
    measure_forward,
    measure_gradient,
    peak_rss_since_reset_mb,
    reset_peak_rss,
    rss_mb,
    timed,
    timed_together,
    xla_memory,
)
from rvdjax.bench.run import GRAD_MAX_BYTES, QUICK, STANDARD, clean_result, format_text, run_bench
from rvdjax.bench.workload import (
    DEFAULT_CHUNK,
    EFFORT_WEIGHT,
    forward_fn,
    gradient_fns,
    objective,
    rollout_cost,
    rollout_summary,
    simulation,
    workload,
)

__all__ = [
    "DEFAULT_CHUNK",
    "EFFORT_WEIGHT",
    "GRAD_MAX_BYTES",
    "QUICK",
    "STANDARD",
    "workload",
    "simulation",
    "rollout_summary",
    "rollout_cost",
    "objective",
    "forward_fn",
    "gradient_fns",
    "xla_memory",
    "rss_mb",
    "reset_peak_rss",
    "peak_rss_since_reset_mb",
    "timed",
    "timed_together",
    "batch_keys",
    "measure_forward",
    "measure_gradient",
    "environment",
    "clean_result",
    "run_bench",
    "format_text",
]
