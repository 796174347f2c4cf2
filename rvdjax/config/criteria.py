"""The one set of criteria every command judges a rollout by (``[criteria]``).

``rvdjax simulate``, ``montecarlo``, ``compare`` and ``tune`` all read these keys, and every
figure and summary prints the ones it used. Positions are the docking-port error (m), angles
the rotation angle of the attitude error (rad), the reach band applies to each component of
the true-state sliding variable ``s`` (rad/s for the rotational, m/s for the translational
components; 0 derives it from the noise floor, ``rvdjax.sim.criteria``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from rvdjax.config.schema import NONNEGATIVE, POSITIVE, Range, Section, check_above, field

__all__ = ["CriteriaConfig"]


@dataclasses.dataclass(frozen=True)
class CriteriaConfig(Section):
    """Criteria of docking, settling, reaching and divergence (used by every command)."""

    section: ClassVar[str] = "criteria"
    dock_position: float = field(
        0.1,
        "float",
        "m",
        "docked: final port position error below this (a docking mechanism's capture "
        "envelope is about 0.1 m)",
        range=POSITIVE,
    )
    dock_attitude: float = field(
        0.05,
        "float",
        "rad",
        "docked: final attitude error below this (capture envelopes allow about 3-5 deg)",
        range=POSITIVE,
    )
    settle_position: float = field(
        0.1,
        "float",
        "m",
        "settling band of the port position error (settled: stays below it)",
        range=POSITIVE,
    )
    settle_attitude: float = field(
        0.05,
        "float",
        "rad",
        "settling band of the attitude error angle (settled: stays below it)",
        range=POSITIVE,
    )
    reach_band: float = field(
        0.0,
        "float",
        "rad/s, m/s",
        "reached: every component of the true-state sliding variable has entered |s_i| < "
        "band_i (0: band_i is the noise floor, the largest |s_i| of the same rollout started "
        "on the surface at the docked state)",
        range=NONNEGATIVE,
    )
    diverged_position: float = field(
        10.0,
        "float",
        "m",
        "failed (diverged): final port position error above this",
        range=POSITIVE,
        rule="diverged_position > dock_position",
        check=check_above("dock_position"),
    )
    diverged_attitude: float = field(
        0.5,
        "float",
        "rad",
        "failed (diverged): final attitude error above this",
        range=POSITIVE,
        rule="diverged_attitude > dock_attitude",
        check=check_above("dock_attitude"),
    )
    runaway_position: float = field(
        1e4,
        "float",
        "m",
        "ran away: a port position error above this at any recorded time, or a non-finite "
        "value (simulate then exits 3)",
        range=Range(lo=0.0, allow_inf=True),
        rule="runaway_position > diverged_position",
        check=check_above("diverged_position"),
    )
    capture_speed: float = field(
        math.inf,
        "float",
        "m/s",
        "captured: closing and lateral speed of the port both below this (and the errors "
        "below dock_*)",
        range=Range(lo=0.0, allow_inf=True),
    )
    capture_rate: float = field(
        math.inf,
        "float",
        "rad/s",
        "captured: relative angular rate below this",
        range=Range(lo=0.0, allow_inf=True),
    )
    corridor: bool = field(
        False,
        "bool",
        "",
        "a corridor violation (guidance.corridor_half_angle_deg, keep_out_radius) fails the "
        "rollout",
    )
    capture_dwell: float = field(
        1.0,
        "float",
        "s",
        "captured: every capture condition holds this long (docking_time is its start)",
        range=NONNEGATIVE,
    )
    target_success: float = field(
        0.9973,
        "float",
        "",
        "the success probability a sweep is to show (its lower confidence bound at "
        "target_confidence at least this; 0.9973: 3 sigma); summaries say how many more runs "
        "without a failure would show it",
        range=Range(lo=0.0, hi=1.0),
    )
    target_confidence: float = field(
        0.9,
        "float",
        "",
        "confidence level of target_success (one-sided Clopper-Pearson bound)",
        range=Range(lo=0.0, hi=1.0),
    )
