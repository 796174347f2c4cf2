"""rvdjax: differentiable, JAX-accelerated rendezvous and docking on SE(3).

rvdjax turns on JAX's 64-bit mode when it is imported, because float64 is its default
precision (set ``RVDJAX_ENABLE_X64=0`` before importing to keep JAX's 32-bit default).
Every function preserves the dtype of its inputs, so float32 runs are chosen by passing
float32 arrays (or ``sim.dtype = "float32"`` in a scenario).

Layers (``docs/architecture.md``; each imports only the ones above it):

* ``rvdjax.core``: SE(3), orbits and gravity, disturbances, dynamics, integrator (pure JAX);
* ``rvdjax.control``: the controller interface, the fixed-time SMC, the NN-tuned SMC;
* ``rvdjax.config``: scenarios (TOML, validation);
* ``rvdjax.sim``: the closed loop, its metrics, scenario -> pytrees, devices;
* ``rvdjax.studies``: Monte Carlo, tuning, offline training, the comparison;
* ``rvdjax.bench``, ``rvdjax.plots``, ``rvdjax.cli``.

The modules are also reachable by their short names (``from rvdjax import lie, montecarlo``);
the studies, benchmarks, plots and the command line are imported on first use.
"""

import importlib as _importlib
import os as _os

from rvdjax import _signals

_signals.defer_early()  # a command's SIGTERM while JAX is imported: raised once it starts

import jax as _jax  # noqa: E402

if _os.environ.get("RVDJAX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from rvdjax import config, control, core, sim, soa  # noqa: E402
from rvdjax._errors import UserError  # noqa: E402
from rvdjax._version import __version__  # noqa: E402
from rvdjax.config import ConfigError, Scenario  # noqa: E402
from rvdjax.control import (  # noqa: E402
    NNSMC,
    Controller,
    ControllerState,
    FixedTimeSMC,
    Measurement,
    NNSMCParams,
    SMCGains,
    SMCParams,
    networks,
    nn_smc,
    smc,
)
from rvdjax.control.smc import reaching_time_bound, sig  # noqa: E402
from rvdjax.core import disturbance, dynamics, integrate, lie, orbit  # noqa: E402
from rvdjax.core.disturbance import Disturbance  # noqa: E402
from rvdjax.core.dynamics import (  # noqa: E402
    Gravity,
    PlantParams,
    PlantState,
    RelativeState,
    RigidBody,
    TargetState,
)
from rvdjax.core.integrate import group_step, make_solver  # noqa: E402
from rvdjax.sim import build, closed_loop, metrics  # noqa: E402
from rvdjax.sim.build import CONTROLLERS, simulation  # noqa: E402
from rvdjax.sim.closed_loop import (  # noqa: E402
    Noise,
    Simulation,
    Trajectory,
    measure,
    simulate,
    simulate_batch,
)
from rvdjax.sim.setup import Evaluation, Setup, evaluate, setup  # noqa: E402
from rvdjax.soa import batch_last  # noqa: E402

#: Modules imported on first access (``from rvdjax import montecarlo``): name -> module.
_LAZY = {
    "studies": "rvdjax.studies",
    "montecarlo": "rvdjax.studies.montecarlo",
    "tune": "rvdjax.studies.tune",
    "compare": "rvdjax.studies.compare",
    "nn_training": "rvdjax.studies.nn_training",
    "dispersion": "rvdjax.sim.dispersion",
    "stats": "rvdjax.studies.stats",
    "bench": "rvdjax.bench",
    "plots": "rvdjax.plots",
    "cli": "rvdjax.cli",
}


def __getattr__(name: str):
    if name in _LAZY:
        return _importlib.import_module(_LAZY[name])
    raise AttributeError(f"module 'rvdjax' has no attribute {name!r}")


__all__ = [
    "Setup",
    "setup",
    "Evaluation",
    "evaluate",
    "core",
    "control",
    "config",
    "sim",
    "lie",
    "orbit",
    "disturbance",
    "dynamics",
    "integrate",
    "smc",
    "networks",
    "nn_smc",
    "build",
    "closed_loop",
    "metrics",
    *_LAZY,
    "simulation",
    "simulate",
    "simulate_batch",
    "batch_last",
    "soa",
    "measure",
    "Disturbance",
    "Noise",
    "Simulation",
    "Trajectory",
    "ConfigError",
    "UserError",
    "Scenario",
    "Gravity",
    "PlantParams",
    "PlantState",
    "RelativeState",
    "RigidBody",
    "TargetState",
    "group_step",
    "make_solver",
    "Controller",
    "CONTROLLERS",
    "ControllerState",
    "FixedTimeSMC",
    "NNSMC",
    "NNSMCParams",
    "Measurement",
    "SMCGains",
    "SMCParams",
    "reaching_time_bound",
    "sig",
    "__version__",
]
