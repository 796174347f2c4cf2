"""Bounded disturbance wrenches ``phi_d = [M_d (N m); F_d (N)]`` (paper Assumption 1).

Each model is a pure function of time (and, for the random one, of a key), jittable and
vmappable, bounded componentwise by :func:`disturbance_bound` of its amplitude.
:class:`Disturbance` selects one by name (:data:`DISTURBANCE_KINDS`); it is what the closed
loop applies to the chaser (and, optionally, to the target). A new model is a function here,
a name in :data:`DISTURBANCE_KINDS` and a branch of ``Disturbance.__call__``.

Wrench order is rotation first, ``[torque; force]``, body frame, as everywhere in rvdjax.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Key, Real

from rvdjax.core.numerics import float_dtype

__all__ = [
    "DISTURBANCE_KINDS",
    "Disturbance",
    "disturbance_bound",
    "sinusoid_disturbance",
    "constant_disturbance",
    "bounded_random_disturbance",
]

#: The disturbance models, by name (``disturbance.kind`` of a scenario).
DISTURBANCE_KINDS = ("none", "sinusoid", "constant", "random")

_TWO_PI = 2.0 * np.pi


def disturbance_bound(amplitude: Real[ArrayLike, "*6"]) -> Float[Array, "6"]:
    """Component-wise bound [6] of the disturbance models below.

    ``|phi_k(t)| <= disturbance_bound(amplitude)[k]`` for all t, where ``amplitude`` is the
    model's ``amplitude`` (``sinusoid_disturbance``), ``value`` (``constant_disturbance``) or
    ``bound`` (``bounded_random_disturbance``), scalar or [6]. The Euclidean bounds follow:
    |M_d|, |F_d| <= |bound[0:3]|, |bound[3:6]| (for the sinusoid the tighter
    sqrt(2) * amplitude holds for a scalar amplitude with a common frequency and phase).
    """
    return jnp.abs(jnp.broadcast_to(jnp.asarray(amplitude), (6,)))


_SIN_PATTERN_COS = np.array([False, True, False, False, True, False])
_SIN_PATTERN_SIGN = np.array([1.0, 1.0, -1.0, 1.0, 1.0, -1.0])


def sinusoid_disturbance(
    t: Real[ArrayLike, ""],
    amplitude: Real[ArrayLike, "*6"] = 0.005,
    frequency: Real[ArrayLike, "*6"] = 0.1,
    phase: Real[ArrayLike, "*6"] = 0.0,
) -> Float[Array, "6"]:
    """Sinusoidal disturbance wrench (the paper lab's ``0.005 [sin 0.1t, cos 0.1t, -sin 0.1t]``
    N and N m; equations.md, "Parameters the paper does not give").

        theta = frequency t + phase
        phi_d = amplitude [sin, cos, -sin, sin, cos, -sin](theta)     ([torque; force])

    ``amplitude`` (N m for 0:3, N for 3:6), ``frequency`` (angular, rad/s) and ``phase``
    (rad) are scalars or [6] arrays (component k uses entry k), so Monte Carlo runs can vary
    them. Bound: |phi_k| <= |amplitude_k| (``disturbance_bound(amplitude)``).

    Args:
        t: time, scalar (s).

    Returns:
        [6] wrench (N m, N).
    """
    theta = jnp.broadcast_to(frequency * t + phase, (6,))
    base = jnp.where(_SIN_PATTERN_COS, jnp.cos(theta), jnp.sin(theta))
    return amplitude * (_SIN_PATTERN_SIGN.astype(base.dtype) * base)


def constant_disturbance(t: Real[ArrayLike, ""], value: Real[ArrayLike, "*6"]) -> Float[Array, "6"]:
    """Constant disturbance wrench phi_d(t) = value, scalar or [6] (N m, N) -> [6].

    ``t`` (s) is unused except for dtype promotion. Bound: |phi_k| = |value_k|.
    """
    dtype = float_dtype(t, value)
    return jnp.broadcast_to(jnp.asarray(value, dtype=dtype), (6,))


def bounded_random_disturbance(
    t: Real[ArrayLike, ""],
    key: Key[Array, ""],
    bound: Real[ArrayLike, "*6"] = 0.005,
    n_modes: int = 4,
    min_frequency: float = 0.01,
    max_frequency: float = 0.2,
) -> Float[Array, "6"]:
    """Smooth, bounded random disturbance wrench: a pure function of (t, key).

    For each of the 6 components k, ``key`` draws ``n_modes`` angular frequencies
    w_jk ~ U(min_frequency, max_frequency) (rad/s), phases p_jk ~ U(0, 2 pi) and weights
    c_jk = u_jk / sum_j u_jk with u_jk ~ U(0.1, 1):

        phi_k(t) = bound_k * clip(sum_j c_jk sin(w_jk t + p_jk), -1, 1)

    Since sum_j c_jk = 1, |phi_k(t)| <= |bound_k| for every t (the clip only guards against
    rounding), and |dphi_k/dt| <= |bound_k| max_frequency. The same key gives the same
    realisation, so it can be evaluated at any t inside an ODE solver; vmap over keys for
    Monte Carlo.

    Args:
        t: time, scalar (s).
        key: a ``jax.random`` key (typed or raw uint32).
        bound: scalar or [6] amplitude bound (N m for 0:3, N for 3:6).
        n_modes: static int, number of sinusoids per component.
        min_frequency, max_frequency: angular frequency range (rad/s).

    Returns:
        [6] wrench (N m, N).
    """
    dtype = float_dtype(t, bound, min_frequency, max_frequency)
    k_w, k_p, k_c = jax.random.split(key, 3)
    shape = (n_modes, 6)
    w = jax.random.uniform(k_w, shape, dtype=dtype, minval=min_frequency, maxval=max_frequency)
    p = jax.random.uniform(k_p, shape, dtype=dtype, minval=0.0, maxval=_TWO_PI)
    u = jax.random.uniform(k_c, shape, dtype=dtype, minval=0.1, maxval=1.0)
    c = u / jnp.sum(u, axis=0)
    s = jnp.sum(c * jnp.sin(w * jnp.asarray(t, dtype=dtype) + p), axis=0)
    return bound * jnp.clip(s, -1.0, 1.0)


class Disturbance(eqx.Module):
    """Bounded disturbance wrench ``[M; F]`` (N m, N), body frame, a pure function of time.

    ``kind`` (static; one of :data:`DISTURBANCE_KINDS`): ``"none"``, ``"sinusoid"``
    (:func:`sinusoid_disturbance`), ``"constant"`` (``amplitude`` on every axis) or
    ``"random"`` (:func:`bounded_random_disturbance` from ``key``). ``|phi_d,j| <= amplitude``
    for every kind. ``on_target`` (static) also applies it to the target.

    Attributes:
        amplitude: scalar or [6] (N m, N). frequency: rad/s. phase: rad. key: a PRNG key.
    """

    amplitude: Float[Array, "*6"]
    frequency: Float[Array, "*6"]
    phase: Float[Array, "*6"]
    key: Key[Array, ""]
    kind: str = eqx.field(static=True, default="sinusoid")
    on_target: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(
                f"disturbance.kind = {self.kind!r} is invalid: need one of {DISTURBANCE_KINDS}"
            )

    def __call__(self, t: Real[ArrayLike, ""]) -> Float[Array, "6"]:
        """The wrench at time ``t`` (s), ``[6]``."""
        dtype = jnp.result_type(self.amplitude)
        if self.kind == "sinusoid":
            return sinusoid_disturbance(t, self.amplitude, self.frequency, self.phase)
        if self.kind == "constant":
            return constant_disturbance(t, jnp.broadcast_to(self.amplitude, (6,)))
        if self.kind == "random":
            return bounded_random_disturbance(t, self.key, self.amplitude)
        return jnp.zeros(6, dtype)
