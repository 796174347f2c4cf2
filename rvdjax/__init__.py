"""rvdjax: differentiable, JAX-accelerated rendezvous and docking on SE(3).

rvdjax turns on JAX's 64-bit mode when it is imported, because float64 is its default
precision (set ``RVDJAX_ENABLE_X64=0`` before importing to keep JAX's 32-bit default).
Every function preserves the dtype of its inputs, so float32 runs are chosen by passing
float32 arrays (or ``sim.dtype = "float32"`` in a scenario).
"""

import os as _os

import jax as _jax

if _os.environ.get("RVDJAX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from rvdjax import build, closed_loop, config, dynamics, integrate, lie, orbit, smc  # noqa: E402
from rvdjax.build import simulation  # noqa: E402
from rvdjax.closed_loop import (  # noqa: E402
    Disturbance,
    Noise,
    Simulation,
    Trajectory,
    measure,
    simulate,
)
from rvdjax.config import ConfigError, Scenario  # noqa: E402
from rvdjax.dynamics import (  # noqa: E402
    Gravity,
    PlantParams,
    PlantState,
    RelativeState,
    RigidBody,
    TargetState,
)
from rvdjax.integrate import group_step, make_solver  # noqa: E402
from rvdjax.smc import (  # noqa: E402
    ControllerState,
    FixedTimeSMC,
    Measurement,
    SMCGains,
    SMCParams,
    reaching_time_bound,
    sig,
)

__version__ = "0.1.0"

__all__ = [
    "build",
    "closed_loop",
    "config",
    "dynamics",
    "integrate",
    "lie",
    "orbit",
    "smc",
    "simulation",
    "simulate",
    "measure",
    "Disturbance",
    "Noise",
    "Simulation",
    "Trajectory",
    "ConfigError",
    "Scenario",
    "Gravity",
    "PlantParams",
    "PlantState",
    "RelativeState",
    "RigidBody",
    "TargetState",
    "group_step",
    "make_solver",
    "ControllerState",
    "FixedTimeSMC",
    "Measurement",
    "SMCGains",
    "SMCParams",
    "reaching_time_bound",
    "sig",
    "__version__",
]
