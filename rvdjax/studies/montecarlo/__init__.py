"""Monte Carlo sweeps: vmapped, chunked, sharded, resumable, with statistics and plots.

A sweep runs ``n`` closed-loop rollouts of a scenario, each with its own draw of the
``[dispersion]`` section (initial pose and twist, controller model mismatch, disturbance
amplitude and phase; ``rvdjax.sim.dispersion``) and its own measurement noise
(``[noise]``), and summarises them as distributions::

    from rvdjax import Scenario, montecarlo
    res = montecarlo.run_montecarlo(Scenario.paper(), 1000, seed=0, out="runs/paper")
    res.summary["success_rate"], res.metrics["settling_time"]

or ``rvdjax montecarlo --n 1000 --out runs/paper [--config F] [--set sec.key=value ...]``.

* ``rollout``: one rollout's stored outputs and the sharded chunk function;
* ``store``: configuration hash, manifest, chunk files;
* ``summary``: classification (failed, docked), statistics, envelope;
* ``run``: ``run_montecarlo`` and reading a finished sweep back.
"""

from rvdjax.sim.dispersion import draws, rollout_key
from rvdjax.studies.montecarlo.rollout import (
    FINAL_STATE,
    FINITE_KEYS,
    SCALAR_METRICS,
    STAT_METRICS,
    STORED_TRAJECTORY_KEYS,
    TIME_METRICS,
    rollout,
    rollout_outputs,
    trajectory_times,
)
from rvdjax.studies.montecarlo.run import (
    MonteCarloResult,
    config_hash,
    controller_fingerprint,
    load_results,
    load_trajectories,
    plot,
    run_montecarlo,
)
from rvdjax.studies.montecarlo.store import MonteCarloError
from rvdjax.studies.montecarlo.summary import (
    classify,
    envelope,
    failure_causes,
    one_line,
    summarize,
)
from rvdjax.studies.stats import PERCENTILES

__all__ = [
    "MonteCarloError",
    "MonteCarloResult",
    "draws",
    "rollout",
    "rollout_key",
    "rollout_outputs",
    "config_hash",
    "controller_fingerprint",
    "run_montecarlo",
    "summarize",
    "classify",
    "failure_causes",
    "envelope",
    "one_line",
    "plot",
    "load_results",
    "load_trajectories",
    "trajectory_times",
    "SCALAR_METRICS",
    "STAT_METRICS",
    "TIME_METRICS",
    "FINAL_STATE",
    "FINITE_KEYS",
    "STORED_TRAJECTORY_KEYS",
    "PERCENTILES",
]
