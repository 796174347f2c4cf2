"""Navigation: the sensors the chaser carries and the relative-navigation filter on SE(3).

Pure JAX, like ``rvdjax.control``: functions of ``equinox.Module`` pytrees and arrays, no
scenario (``rvdjax.sim`` builds the pytrees and wires them into the closed loop).

* ``sensors``: a relative pose sensor on a cooperative target (range-dependent noise, bias,
  field of view, range limits, dropouts), a gyro (angle random walk, bias instability, rate
  random walk, turn-on bias), the cooperative target's telemetry (docs/equations.md N1-N3).
* ``ekf``: the error-state EKF on SE(3) of the relative pose, the relative twist and the
  gyro bias: propagation, Joseph-form tangent-space updates, NEES and NIS, late samples (N4-N11).
* ``navigator``: one control period of navigation in the closed loop (sensors, filter,
  estimate), behind ``navigation.filter = "ekf"``.
"""

from rvdjax.nav import ekf, navigator, sensors

__all__ = ["ekf", "navigator", "sensors"]
