"""From a validated ``Scenario`` to the JAX pytrees of a rollout (the config boundary).

All conversions happen once, in float64 numpy, before casting to the run's dtype: the
target's ECI state comes from its orbital elements, the chaser's relative state from the
``[initial]`` section (target frame), so no relative quantity is ever formed as a
difference of absolute ECI vectors.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from rvdjax import lie, orbit
from rvdjax.closed_loop import Disturbance, Noise, Simulation
from rvdjax.config import Scenario
from rvdjax.dynamics import Gravity, PlantParams, PlantState, RelativeState, RigidBody, TargetState
from rvdjax.integrate import make_solver
from rvdjax.smc import FixedTimeSMC, SMCGains, SMCParams, reaching_time_bound

__all__ = [
    "resolve_dtype",
    "plant_params",
    "initial_state",
    "desired_pose",
    "rotvec_deg",
    "smc_params",
    "disturbance",
    "noise",
    "simulation",
    "horizon_steps",
]


def resolve_dtype(name_or_dtype) -> jnp.dtype:
    """``"float32"``/``"float64"`` (or a dtype) -> dtype; float64 needs JAX's x64 mode."""
    dtype = jnp.dtype(name_or_dtype)
    if dtype not in (jnp.float32, jnp.float64):
        raise ValueError(f"sim.dtype = {name_or_dtype!r} is invalid: need float32 or float64")
    if dtype == jnp.float64 and not jnp.zeros(1).dtype == jnp.float64:
        raise ValueError(
            "sim.dtype = float64 needs JAX's x64 mode: jax.config.update('jax_enable_x64', True)"
        )
    return dtype


def rotvec_deg(v) -> np.ndarray:
    """Rotation matrix (float64 numpy) of a rotation vector in degrees."""
    return np.asarray(lie.so3_exp(jnp.asarray(np.deg2rad(np.asarray(v, float)), jnp.float64)))


def plant_params(scn: Scenario, dtype=jnp.float64) -> PlantParams:
    """The true plant's parameters (gravity, target and chaser rigid bodies)."""
    c = lambda x: _c(x, dtype)
    return PlantParams(
        Gravity(c(scn.earth.mu), c(scn.earth.j2), c(scn.earth.radius), include_j2=scn.orbit.j2),
        RigidBody(c(scn.target.mass), c(scn.target.inertia)),
        RigidBody(c(scn.chaser.mass), c(scn.chaser.inertia)),
    )


def desired_pose(scn: Scenario, dtype=jnp.float64):
    """Docking configuration ``D`` (Eq. 12) as a 4x4 array."""
    return jnp.asarray(scn.docking.desired_pose(), dtype)


def initial_state(scn: Scenario, dtype=jnp.float64) -> PlantState:
    """Initial ``PlantState``: target on its orbit, chaser per ``[initial]``.

    ``R_h = R_D exp(phi_0)``; ``sigma_w`` is ``initial.omega_rel`` (chaser frame) and
    ``sigma_v = R_h^T initial.velocity`` (``initial.velocity`` is ``dp_h/dt``, target frame).
    """
    o = scn.orbit
    r, v = orbit.elements_to_state(
        *(jnp.asarray(x, jnp.float64) for x in (o.a, o.e)),
        *(
            jnp.deg2rad(jnp.asarray(x, jnp.float64))
            for x in (o.i_deg, o.raan_deg, o.argp_deg, o.nu_deg)
        ),
        mu=jnp.asarray(scn.earth.mu, jnp.float64),
    )
    Rt = rotvec_deg(scn.target.attitude_rotvec_deg)
    RD = scn.docking.desired_pose()[:3, :3]
    Rh = RD @ rotvec_deg(scn.initial.attitude_error_rotvec_deg)
    sigma = np.concatenate([scn.initial.omega_rel, Rh.T @ np.asarray(scn.initial.velocity)])
    c = lambda x: _c(x, dtype)
    return PlantState(
        TargetState(c(r), c(v), c(Rt), c(scn.target.omega)),
        RelativeState(c(Rh), c(scn.initial.position), c(sigma)),
    )


def _c(x, dtype):
    return jnp.asarray(np.asarray(x, dtype=float), dtype=dtype)


def smc_params(scn: Scenario, dtype=jnp.float64) -> SMCParams:
    """Gains and nominal model of the fixed-time SMC (nominal = true x mismatch factors)."""
    c = scn.controller
    true = plant_params(scn, dtype)
    mm = scn.mismatch
    model = PlantParams(
        true.gravity,
        true.target,
        true.chaser.scaled(_c(mm.mass_factor, dtype), _c(mm.inertia_factor, dtype)),
    )
    gains = SMCGains(*(_c(v, dtype) for v in (c.k1, c.k2, c.l1, c.l2, c.ks1, c.ks2)))
    return SMCParams(
        gains, model, _c(c.force_limit, dtype), _c(c.torque_limit, dtype), _c(c.q1_epsilon, dtype)
    )


def disturbance(scn: Scenario, dtype=jnp.float64, key=None) -> Disturbance:
    """The ``[disturbance]`` section as a ``Disturbance`` (``key`` for the random kind)."""
    d = scn.disturbance
    key = jax.random.key(scn.sim.seed + 1) if key is None else key
    return Disturbance(
        _c(d.amplitude, dtype),
        _c(d.frequency, dtype),
        _c(d.phase, dtype),
        key,
        kind=d.kind,
        on_target=d.on_target,
    )


def _factor(cov) -> np.ndarray:
    """``L`` with ``L L^T = cov`` for a symmetric PSD ``cov`` (eigen-decomposition)."""
    lam, V = np.linalg.eigh(np.asarray(cov, dtype=float))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def noise(scn: Scenario, dtype=jnp.float64) -> Noise:
    """The ``[noise]`` section as a ``Noise``."""
    n = scn.noise
    return Noise(
        _c(_factor(n.pose_cov), dtype),
        _c(_factor(n.twist_cov), dtype),
        pose=n.pose,
        twist=n.twist,
    )


def horizon_steps(scn: Scenario) -> int:
    """Control periods in the horizon, rounded up to a multiple of ``sim.save_every``."""
    n = max(1, math.ceil(scn.sim.horizon / scn.sim.dt - 1e-9))
    k = scn.sim.save_every
    return k * math.ceil(n / k)


def simulation(scn: Scenario, controller=None, params=None, *, warn: bool = True) -> Simulation:
    """A ready-to-run ``Simulation`` for a scenario (the fixed-time SMC unless given).

    Warns when the sampled reaching law is outside its stability limit at t = 0
    (``dt ks2 |s_i(0)|^(l2-1) > 2``, see ``rvdjax.smc``).
    """
    dtype = resolve_dtype(scn.sim.dtype)
    controller = FixedTimeSMC() if controller is None else controller
    params = smc_params(scn, dtype) if params is None else params
    c = scn.controller
    x0 = initial_state(scn, dtype)
    D = desired_pose(scn, dtype)
    if warn and scn.sim.mode == "sampled":
        _warn_sampled_limit(scn, x0, D)
    t_reach = float(np.max(reaching_time_bound(np.asarray(c.ks1), np.asarray(c.ks2), c.l1, c.l2)))
    return Simulation(
        plant=plant_params(scn, dtype),
        x0=x0,
        D=D,
        target_port=_c(scn.docking.target_port, dtype),
        chaser_port=_c(scn.docking.chaser_port, dtype),
        disturbance=disturbance(scn, dtype),
        noise=noise(scn, dtype),
        controller=controller,
        params=params,
        dt=_c(scn.sim.dt, dtype),
        chatter_start=_c(t_reach, dtype),
        solver=make_solver(scn.sim.solver),
        n_steps=horizon_steps(scn),
        save_every=scn.sim.save_every,
        substeps=scn.sim.substeps,
        mode=scn.sim.mode,
    )


def _warn_sampled_limit(scn: Scenario, x0: PlantState, D) -> None:
    from rvdjax.dynamics import error_twist
    from rvdjax.smc import sampled_stability_margin, sliding_surface

    gains = smc_params(scn, jnp.float64).gains
    x = initial_state(scn, jnp.float64)
    s0 = sliding_surface(error_twist(x.rel, jnp.asarray(D, jnp.float64)), x.rel.sigma, gains)
    margin = np.asarray(sampled_stability_margin(s0, scn.sim.dt, gains.ks2, gains.l2))
    if np.any(margin > 2.0):
        i = int(np.argmax(margin))
        warnings.warn(
            f"sampled reaching law unstable at t = 0: dt*ks2*|s|^(l2-1) = {margin[i]:.3g} > 2 "
            f"on axis {i} (|s| = {abs(float(s0[i])):.3g}); use a smaller sim.dt, force/torque "
            "saturation, or mode = 'continuous'",
            stacklevel=3,
        )
