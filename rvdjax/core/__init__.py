"""The pure-JAX core: SE(3) geometry, orbits and gravity, disturbances, the coupled rigid-body
dynamics and the integrator on the group.

Every function here is pure, jittable and vmappable, keeps the dtype of its inputs and never
sees a scenario: outside ``rvdjax.core`` the core imports only ``rvdjax.soa`` (where
``numerics`` registers its ``sincos`` rule).

* ``lie``: SO(3) / SE(3) hat, exp, log, adjoints and Jacobians (rotation-first twists).
* ``orbit``: Keplerian elements, point-mass and J2 gravity, differential gravity,
  gravity-gradient torque, orbit propagation.
* ``disturbance``: bounded disturbance wrenches.
* ``dynamics``: rigid bodies, plant state and parameters, target and relative dynamics.
* ``integrate``: Runge-Kutta-Munthe-Kaas steps with diffrax solvers.
* ``numerics``: gradient-safe square roots and norms.
"""

from rvdjax.core import disturbance, dynamics, integrate, lie, numerics, orbit

__all__ = ["disturbance", "dynamics", "integrate", "lie", "numerics", "orbit"]
