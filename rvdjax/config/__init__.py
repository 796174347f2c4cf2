"""Scenario configuration: every parameter of a run, validated at the boundary.

``Scenario`` (``rvdjax.config.scenario``) holds one frozen section per TOML table; the
sections live beside the feature they configure (``plant``, ``control``, ``studies``) and the
machinery they share (field metadata, coercion, validation, TOML output) is
``rvdjax.config.schema``. Pure Python and NumPy; of rvdjax it imports only the core's name
lists (solvers, disturbance kinds) and the atomic writer.
"""

from rvdjax.config.control import ControllerConfig, GuidanceConfig, NNConfig
from rvdjax.config.criteria import CriteriaConfig
from rvdjax.config.navigation import FILTERS, NavigationConfig
from rvdjax.config.plant import (
    PAPER_TARGET_INERTIA,
    TORQUE_SOURCES,
    ActuatorConfig,
    ChaserConfig,
    DisturbanceConfig,
    DockingConfig,
    EarthConfig,
    InitialConfig,
    MismatchConfig,
    NoiseConfig,
    OrbitConfig,
    TargetConfig,
)
from rvdjax.config.presets import PRESETS, preset
from rvdjax.config.scenario import DTYPES, MODES, SOLVERS, Scenario, SimConfig, reference
from rvdjax.config.schema import ConfigError
from rvdjax.config.studies import (
    POSE_DISPERSIONS,
    TUNE_BASELINES,
    TUNE_WHAT,
    DispersionConfig,
    TuneConfig,
)
from rvdjax.core.disturbance import DISTURBANCE_KINDS

__all__ = [
    "ConfigError",
    "EarthConfig",
    "OrbitConfig",
    "TargetConfig",
    "ChaserConfig",
    "DockingConfig",
    "InitialConfig",
    "DisturbanceConfig",
    "ActuatorConfig",
    "ControllerConfig",
    "GuidanceConfig",
    "NoiseConfig",
    "NavigationConfig",
    "FILTERS",
    "MismatchConfig",
    "SimConfig",
    "CriteriaConfig",
    "DispersionConfig",
    "NNConfig",
    "TuneConfig",
    "Scenario",
    "PRESETS",
    "preset",
    "TORQUE_SOURCES",
    "DISTURBANCE_KINDS",
    "SOLVERS",
    "DTYPES",
    "MODES",
    "POSE_DISPERSIONS",
    "TUNE_WHAT",
    "TUNE_BASELINES",
    "PAPER_TARGET_INERTIA",
    "reference",
]
