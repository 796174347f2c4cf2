"""The CI lane with XLA's default code generation: a smoke set of the closed loop, the Monte
Carlo sweep and the gradients, compiled as users compile them.

The suite compiles with :data:`tests.conftest.TEST_XLA_FLAGS` (LLVM -O0, the classic
emitters, one LLVM module: half the compile time), so nothing else runs the programs as a
user's process builds them (XLA's defaults, which also run the MLIR fusion emitters and
LLVM's optimisation). This test runs :data:`SMOKE` in a fresh pytest process with
``RVDJAX_TEST_XLA_DEFAULTS=1`` and the test flags taken out of ``XLA_FLAGS``; about 40 s on
one core (2-core Xeon), inside the suite's 10-minute budget.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TEST_XLA_FLAGS

REPO = Path(__file__).resolve().parent.parent

#: The smoke set: a closed-loop rollout against its convergence bound, the Monte Carlo sweep
#: against NumPy, the gains' gradient through a closed loop against central differences.
SMOKE = (
    "tests/sim/test_closed_loop.py::test_ideal_paper_scenario_converges",
    "tests/studies/test_montecarlo.py::test_metrics_and_settling_against_numpy",
    "tests/sim/test_closed_loop.py::test_no_nan_in_trajectories_or_gain_gradients_through_zero[float64]",
)


@pytest.mark.skipif(
    os.environ.get("RVDJAX_TEST_XLA_DEFAULTS") == "1", reason="the whole run has XLA's defaults"
)
def test_smoke_set_passes_with_xla_default_flags():
    env = dict(os.environ, RVDJAX_TEST_XLA_DEFAULTS="1")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f not in TEST_XLA_FLAGS]
    env["XLA_FLAGS"] = " ".join(flags)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *SMOKE],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, tail
    assert f"{len(SMOKE)} passed" in proc.stdout, tail
