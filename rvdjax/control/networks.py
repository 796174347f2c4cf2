"""Networks of the NN-tuned fixed-time SMC (paper Sec. 3.3) and their checkpoints.

Three one-hidden-layer networks (sigmoid hidden layer, linear output; equations.md C11), each
a flax ``linen`` :class:`MLP` applied functionally (:func:`mlp`), so that the closed loop stays
a pure function of parameter pytrees inside ``jit``/``scan``/``vmap``/``grad``, with no module
state to carry. All three see the same 36 features of a network tick (:func:`features`). The
gain network ``G`` gives offsets of the reaching gains within a band around their static part
(:func:`band_gains`; untrained, it is the conventional SMC); the estimator (actor) ``E``
predicts the next tick's measured ``rho`` (:func:`estimate`), and its predicted tracking error
is the cost ``J`` (:func:`cost`) whose ``dJ/du`` comes from ``jax.grad`` through ``E``; the
critic ``V`` learns the action value of the TD error of C13 (:func:`value`). Their offline
training is ``rvdjax.studies.nn_training``; checkpoints: :func:`save`, :func:`load`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from rvdjax.control.smc import reaching_law, sig
from rvdjax.io import checkpoint
from rvdjax.io.checkpoint import CheckpointError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "N_FEATURES",
    "N_GAINS",
    "CheckpointError",
    "Scales",
    "Networks",
    "make_scales",
    "normalise",
    "denormalise",
    "features",
    "MLP",
    "init_mlp",
    "mlp",
    "init_networks",
    "gain_offset",
    "estimate",
    "value",
    "band_gains",
    "cost",
    "reward",
    "td_error",
    "momentum_update",
    "delta_phi_s",
    "predicted_cost",
    "save",
    "load",
]

FORMAT = "rvdjax-nn"
#: 3: the flax parameter names (``gain/hidden/kernel``, ...); 2 had ``gain/W1``, ...
FORMAT_VERSION = 3
N_FEATURES = 36
N_GAINS = 12


# ------------------------------------------------------------------------------ features


def _six(pair, dtype) -> Array:
    """``[rot, trans]`` -> ``[rot, rot, rot, trans, trans, trans]``."""
    r, t = (float(v) for v in pair)
    return jnp.asarray([r, r, r, t, t, t], dtype)


class Scales(eqx.Module):
    """Feature scales ``[6]`` each (rotational components first): ``rho`` (rad, m), ``s``
    (rad/s, m/s), ``phi`` (of ``phi_s`` and of the commanded acceleration, rad/s^2, m/s^2).

    The defaults (``[nn]`` rho_scale, s_scale, phi_scale) are the steady-state standard
    deviations of the measured quantities under the paper's noise; the scales are stored with
    the weights (:func:`save`).
    """

    rho: Array
    s: Array
    phi: Array


def make_scales(rho_scale, s_scale, phi_scale, dtype=jnp.float64) -> Scales:
    """:class:`Scales` from ``[rotational, translational]`` pairs (``[nn]`` rho_scale, ...)."""
    return Scales(_six(rho_scale, dtype), _six(s_scale, dtype), _six(phi_scale, dtype))


def normalise(v: Float[Array, "... n"], scale: Float[Array, " n"]) -> Float[Array, "... n"]:
    """``asinh(v / scale)``: linear below ``scale``, logarithmic above."""
    return jnp.arcsinh(v / scale)


def denormalise(y: Float[Array, "... n"], scale: Float[Array, " n"]) -> Float[Array, "... n"]:
    """Inverse of :func:`normalise`: ``scale sinh(y)``."""
    return scale * jnp.sinh(y)


def features(
    rho: Float[Array, "... 6"],
    rho_prev: Float[Array, "... 6"],
    s: Float[Array, "... 6"],
    s_prev: Float[Array, "... 6"],
    phi: Float[Array, "... 6"],
    phi_prev: Float[Array, "... 6"],
    scales: Scales,
) -> Float[Array, "... 36"]:
    """The 36 network inputs at a tick. Each argument ``[6]`` (or ``[..., 6]``).

    At network tick ``t`` (every ``nn.period_steps`` control periods; ``t - 1`` is the
    previous tick)::

        x(t) = [n(rho(t)), n(rho(t-1)), n(s(t)), n(s(t-1)), n(phi_s(t)), n(phi_s(t-1))],
        n(v) = asinh(v / scale)     (per component, :func:`normalise`)

    ``rho`` is the measured error twist, ``s`` the sliding variable and ``phi_s`` the
    reaching-phase control of Eq. 20 corrected (C10): ``phi_s = -ks1 sig^l1(s) - ks2
    sig^l2(s)`` (units of ``s_dot``). ``asinh`` is linear for ``|v| << scale`` and logarithmic
    beyond, so the same network sees the noise-level steady state and the initial transient
    (``|s| ~ 300``) without saturating the optimiser.
    """
    return jnp.concatenate(
        [
            normalise(rho, scales.rho),
            normalise(rho_prev, scales.rho),
            normalise(s, scales.s),
            normalise(s_prev, scales.s),
            normalise(phi, scales.phi),
            normalise(phi_prev, scales.phi),
        ],
        axis=-1,
    )


# ----------------------------------------------------------------------------- networks


class MLP(nn.Module):
    """``x -> output(sigmoid(hidden(x))) (+ skip(x))``: one sigmoid hidden layer of width
    ``hidden``, a linear output of ``out`` (``zero_output``: its kernel starts at 0, so the
    network starts at its output bias, 0), and with ``skip`` a linear map of the inputs
    added (no bias; starts at 0). Glorot-uniform kernels otherwise, zero biases.

    Its parameters are a plain pytree of arrays, the ``"params"`` collection of
    ``MLP.init``: ``{"hidden": {"kernel", "bias"}, "output": {"kernel", "bias"}[, "skip":
    {"kernel"}]}``, applied by the functional ``MLP.apply`` (:func:`mlp`).
    """

    hidden: int
    out: int
    skip: bool = False
    zero_output: bool = False
    param_dtype: Any = jnp.float64

    @nn.compact
    def __call__(self, x: Float[Array, "... n_in"]) -> Float[Array, "... n_out"]:
        glorot, zeros = nn.initializers.glorot_uniform(), nn.initializers.zeros
        dense = lambda n, name, init, bias=True: nn.Dense(  # noqa: E731
            n, use_bias=bias, kernel_init=init, param_dtype=self.param_dtype, name=name
        )
        h = nn.sigmoid(dense(self.hidden, "hidden", glorot)(x))
        y = dense(self.out, "output", zeros if self.zero_output else glorot)(h)
        if self.skip:
            y = y + dense(self.out, "skip", zeros, bias=False)(x)
        return y


def init_mlp(key, n_in, n_hidden, n_out, dtype=jnp.float64, *, skip=False, zero_output=False):
    """Parameters of an :class:`MLP` (the ``"params"`` collection of ``MLP.init``)."""
    module = MLP(n_hidden, n_out, skip=skip, zero_output=zero_output, param_dtype=dtype)
    return module.init(key, jnp.zeros((n_in,), dtype))["params"]


def mlp(p: Mapping[str, Any], x: Float[Array, "... n_in"]) -> Float[Array, "... n_out"]:
    """``MLP.apply`` of the parameters ``p`` (the module's widths read from their shapes)."""
    kernel = p["output"]["kernel"]
    module = MLP(p["hidden"]["kernel"].shape[1], kernel.shape[1], skip="skip" in p)
    return module.apply({"params": p}, x)


class Networks(eqx.Module):
    """Gain network, estimator (actor) and critic parameters, with the feature scales."""

    gain: dict
    estimator: dict
    critic: dict
    scales: Scales

    @property
    def hidden(self) -> int:
        return int(self.gain["hidden"]["kernel"].shape[1])

    def astype(self, dtype) -> Networks:
        return jax.tree.map(lambda a: jnp.asarray(a, dtype), self)


def init_networks(key, hidden: int, scales: Scales, dtype=jnp.float64) -> Networks:
    """Fresh networks: the gain network outputs 0 (= the conventional SMC), the estimator is
    the persistence model ``rho_e(t+1) = rho(t)`` (skip = identity on the ``rho(t)`` block)."""
    kg, ke, kc = jax.random.split(key, 3)
    gain = init_mlp(kg, N_FEATURES, hidden, N_GAINS, dtype, zero_output=True)
    est = init_mlp(ke, N_FEATURES, hidden, 6, dtype, skip=True, zero_output=True)
    eye = est["skip"]["kernel"].at[:6, :].set(jnp.eye(6, dtype=dtype))
    est = {**est, "skip": {"kernel": eye}}
    critic = init_mlp(kc, N_FEATURES, hidden, 1, dtype, zero_output=True)
    return Networks(gain, est, critic, jax.tree.map(lambda a: jnp.asarray(a, dtype), scales))


def gain_offset(nets: Networks, x: Float[Array, "... 36"]) -> Float[Array, "... 12"]:
    """``u = G(x)`` ``[12]``: offsets of ``[ks1; ks2]`` in the coordinates of :func:`band_gains`.

    The gain network: 36 -> hidden -> 12. Its output layer starts at zero, so an untrained
    gain network is the conventional SMC.
    """
    return mlp(nets.gain, x)


def estimate(nets: Networks, x: Float[Array, "... 36"]) -> Float[Array, "... 6"]:
    """``y_e = E(x)`` ``[6]``: predicted ``n(rho)`` at the next tick.

    The estimator (actor): 36 -> hidden -> 6 plus a linear skip from the inputs; ``y_e =
    n(rho_e(t+1))``, the next tick's measured ``rho`` in the normalised coordinates
    (``rho_e = rho_scale sinh(y_e)``). It starts as the persistence model
    ``rho_e(t+1) = rho(t)`` (:func:`init_networks`).
    """
    return mlp(nets.estimator, x)


def value(nets: Networks, x: Float[Array, "... 36"]) -> Float[Array, "..."]:
    """``V(x)``, scalar (``[...]`` for batched ``x``).

    The critic: 36 -> hidden -> 1 (the paper's ``V = sum_j W_h0 Y_h,j``), trained on the TD
    error of C13 (:func:`td_error`) with the reward of the transition ``t-1 -> t``
    (:func:`reward`). So ``V(x(t-1))`` scores the control chosen at ``t - 1`` (``phi_s(t-1)``
    is one of its inputs): it is the action value the gain network is trained against.
    """
    return mlp(nets.critic, x)[..., 0]


# ------------------------------------------------------------------------- scheme pieces


def band_gains(
    u: Float[Array, "... 6"],
    ks0: Float[Array, "6"],
    floor: Real[ArrayLike, ""],
    cap: Real[ArrayLike, ""],
) -> Float[Array, "... 6"]:
    """``ks = ks0 (floor + (cap - floor) logistic(z0 + u))``, ``z0 = log((1-floor)/(cap-1))``.

    ``floor ks0 < ks < cap ks0`` for every ``u`` and ``ks = ks0`` at ``u = 0``: the gains stay
    positive, so the fixed-time argument applies with ``ks >= floor ks0``, and bounded, so the
    sampled reaching law stays stable.
    """
    z0 = jnp.log((1.0 - floor) / (cap - 1.0))
    return ks0 * (floor + (cap - floor) * jax.nn.sigmoid(z0 + u))


def cost(y_e: Float[Array, "... 6"]) -> Float[Array, "..."]:
    """``J = 1/2 ||y_e||^2``: the predicted next-tick tracking error (normalised).

    Our reading of the paper's ambiguous ``J`` (C13): ``J(t) = 1/2 ||y_e(t+1)||^2`` depends on
    the gains through ``phi_s(t)``, an input of the estimator (:func:`predicted_cost`), so
    ``dJ/du`` comes from ``jax.grad`` through ``E``.
    """
    return 0.5 * jnp.sum(y_e * y_e, axis=-1)


def reward(y_e_prev, rho, accel, scales: Scales, r1, r2):
    """``R(t) = -r1 ||y_e(t) - n(rho(t))||^2 - r2 mean_k ||n(a_c,k)||^2`` (C13, normalised).

    The reward of the transition ``t-1 -> t``: ``y_e_prev`` is the estimator's prediction of
    tick ``t`` made at ``t - 1``, ``rho`` the measured ``rho(t)``; ``accel`` ``[..., n, 6]``:
    the commanded accelerations ``I_c^-1 phi_c`` of the ``n`` control periods of
    ``[t-1, t)``, i.e. the control chosen at ``t - 1``. The acceleration is normalised by
    ``phi_scale`` because the paper's ``phi_c`` in N, N m mixes units.
    """
    e = y_e_prev - normalise(rho, scales.rho)
    a = normalise(accel, scales.phi)
    return -r1 * jnp.sum(e * e, axis=-1) - r2 * jnp.mean(jnp.sum(a * a, axis=-1), axis=-1)


def td_error(
    r: Float[Array, "..."],
    v: Float[Array, "..."],
    v_prev: Float[Array, "..."],
    discount: Real[ArrayLike, ""],
) -> Float[Array, "..."]:
    """``delta = R(t) + g V(t) - V(t-1)`` (C13; the paper writes ``R + g (V(t) - V(t-1))``)."""
    return r + discount * v - v_prev


def momentum_update(
    grad: Float[Array, "12"],
    m1: Float[Array, "12"],
    m2: Float[Array, "12"],
    alpha: Real[ArrayLike, ""],
    gamma: Real[ArrayLike, ""],
) -> Float[Array, "12"]:
    """The paper's online update (Sec. 3.3), elementwise:

    ``dk(t) = -alpha dJ/dk + gamma dk(t-1) + gamma (1 - gamma) dk(t-2)``.
    """
    return -alpha * grad + gamma * m1 + gamma * (1.0 - gamma) * m2


def delta_phi_s(s, s_prev, ks1, ks2, l1, l2):
    """Eq. 21 in general form (equations.md C10): ``phi_s(t) - phi_s(t-1)`` at constant gains,
    ``-ks1 [sig^l1(s_t) - sig^l1(s_t-1)] - ks2 [sig^l2(s_t) - sig^l2(s_t-1)]``.

    (The paper's form factors out one ``sign(s)``, valid only when ``s`` keeps its sign.)
    """
    return -ks1 * (sig(s, l1) - sig(s_prev, l1)) - ks2 * (sig(s, l2) - sig(s_prev, l2))


def predicted_cost(
    nets: Networks, u, rho, rho_prev, s, s_prev, phi_prev, ks0_1, ks0_2, l1, l2, floor, cap
):
    """``J(u)``: the estimator's predicted cost if the gains ``band_gains(u)`` act now.

    ``phi_s(t) = reaching_law(s(t), ks1(u), ks2(u))`` is the only input that depends on ``u``.
    """
    ks1 = band_gains(u[..., :6], ks0_1, floor, cap)
    ks2 = band_gains(u[..., 6:], ks0_2, floor, cap)
    phi = reaching_law(s, ks1, ks2, l1, l2)
    x = features(rho, rho_prev, s, s_prev, phi, phi_prev, nets.scales)
    return cost(estimate(nets, x))


# ---------------------------------------------------------------------------- checkpoints


def save(
    path: str | os.PathLike[str], nets: Networks, meta: Mapping[str, Any] | None = None
) -> None:
    """Write ``nets`` to ``path`` (``rvdjax.io.checkpoint``, atomically).

    Stored: every array under ``"<network>/<name>"`` and ``"scales/<name>"``; the header holds
    the format, version, shapes, the hidden width and ``meta`` (the project's codec: an
    ``.npz`` with a format name, version and the network shapes).
    """
    checkpoint.save(
        path,
        nets,
        format=FORMAT,
        version=FORMAT_VERSION,
        meta={"hidden": nets.hidden, "meta": dict(meta or {})},
    )


def load(
    path: str | os.PathLike[str], *, hidden: int | None = None, dtype=jnp.float64
) -> tuple[Networks, dict]:
    """Read a checkpoint written by :func:`save`; returns ``(networks, meta)``.

    Raises ``CheckpointError`` if the file is not an rvdjax-nn checkpoint, has another format
    version, or if any array's shape differs from the one its header and ``hidden`` (when
    given: the expected hidden width, e.g. ``scn.nn.hidden``) require.
    """
    header = checkpoint.read_header(path, format=FORMAT, version=FORMAT_VERSION)
    stored = header.get("meta") or {}
    h = int(stored.get("hidden", -1))
    if hidden is not None and h != hidden:
        raise CheckpointError(
            f"{os.fspath(path)}: hidden width {h} does not match the expected {hidden} (nn.hidden)"
        )
    if h < 1:
        raise CheckpointError(f"{os.fspath(path)}: no valid hidden width in the header")
    zero = Scales(*(jnp.zeros(6, dtype) for _ in range(3)))
    template = init_networks(jax.random.key(0), h, zero, dtype)
    nets, meta = checkpoint.load(path, template, format=FORMAT, version=FORMAT_VERSION)
    return nets, meta.get("meta", {})
