"""rvdjax.control.networks: network shapes and gain band, the momentum update, dJ/dk,
checkpoints."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvdjax.config import Scenario
from rvdjax.control import networks as nn
from rvdjax.sim import build

SCN = Scenario.paper()
SCALES = build.nn_scales(SCN)


def _random_nets(key, hidden=5, scale=1.0):
    """Networks with every weight random (the fresh ones have zero output layers)."""
    nets = nn.init_networks(key, hidden, SCALES)
    leaves, tree = jax.tree.flatten((nets.gain, nets.estimator, nets.critic))
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    leaves = [
        scale * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)
    ]
    gain, est, critic = jax.tree.unflatten(tree, leaves)
    return nn.Networks(gain, est, critic, nets.scales)


# ----------------------------------------------------------------------- shapes, gain band


def test_shapes_and_fresh_networks():
    nets = nn.init_networks(jax.random.key(0), 7, SCALES)
    assert nets.hidden == 7
    x = jax.random.normal(jax.random.key(1), (5, nn.N_FEATURES))
    assert nn.gain_offset(nets, x).shape == (5, 12)
    assert nn.estimate(nets, x).shape == (5, 6)
    assert nn.value(nets, x).shape == (5,)
    # fresh: the gain network outputs 0 (the conventional SMC), the estimator is persistence
    np.testing.assert_array_equal(nn.gain_offset(nets, x), 0.0)
    np.testing.assert_array_equal(nn.estimate(nets, x), x[:, :6])
    # features: 36 values, asinh(v / scale) per block, in the documented order
    r = jax.random.normal(jax.random.key(2), (6, 6)) * 3.0
    f = nn.features(*r, SCALES)
    assert f.shape == (36,)
    sc = [SCALES.rho, SCALES.rho, SCALES.s, SCALES.s, SCALES.phi, SCALES.phi]
    for i in range(6):
        np.testing.assert_allclose(f[6 * i : 6 * i + 6], np.arcsinh(np.asarray(r[i] / sc[i])))
    np.testing.assert_allclose(SCALES.rho, [0.1] * 3 + [0.2] * 3)


def test_gain_band_positive_bounded_and_exact_at_zero():
    ks0 = jnp.asarray([0.5, 1.0, 2.0, 1.0, 3.0, 0.7])
    floor, cap = 0.1, 3.0
    np.testing.assert_allclose(nn.band_gains(jnp.zeros(6), ks0, floor, cap), ks0, rtol=1e-14)
    u = jnp.linspace(-20.0, 20.0, 401)[:, None] * jnp.ones(6)
    ks = nn.band_gains(u, ks0, floor, cap)
    assert np.all(ks > floor * ks0) and np.all(ks < cap * ks0)
    assert np.all(np.diff(ks, axis=0) > 0)  # strictly increasing in u
    # saturated (|u| huge): at the bounds, never outside, never 0
    ks = nn.band_gains(jnp.asarray([[-1e4] * 6, [1e4] * 6]), ks0, floor, cap)
    np.testing.assert_allclose(ks, [floor * ks0, cap * ks0], rtol=1e-14)
    # through the networks, for wild weights and inputs: the gains stay in the band
    nets = _random_nets(jax.random.key(3), scale=30.0)
    x = 50.0 * jax.random.normal(jax.random.key(4), (200, nn.N_FEATURES))
    u = nn.gain_offset(nets, x)
    k1 = nn.band_gains(u[:, :6], ks0, floor, cap)
    assert np.all(np.isfinite(k1)) and np.all(k1 > 0) and np.all(k1 >= floor * ks0)


# ------------------------------------------------------------------------ momentum update


def test_momentum_update_by_hand():
    # dk(t) = -alpha g(t) + gamma dk(t-1) + gamma (1 - gamma) dk(t-2), alpha 0.5, gamma 0.3
    g = [2.0, -1.0, 4.0, 0.0]
    hand = [-1.0, 0.5 + 0.3 * -1.0]  # t = 1, 2 (dk(0) = dk(-1) = 0)
    hand.append(-2.0 + 0.3 * hand[1] + 0.3 * 0.7 * hand[0])  # = -2.15
    hand.append(0.0 + 0.3 * hand[2] + 0.3 * 0.7 * hand[1])
    m1 = m2 = jnp.zeros(12)  # the 12 gains, elementwise: all alike here
    got = []
    for gi in g:
        m = nn.momentum_update(jnp.full(12, gi), m1, m2, 0.5, 0.3)
        m1, m2 = m, m1
        assert np.all(np.asarray(m) == m[0])
        got.append(float(m[0]))
    np.testing.assert_allclose(got, hand, rtol=1e-15)
    assert abs(hand[2] - (-2.15)) < 1e-12


def test_delta_phi_s_general_form():
    # equations.md C10: the difference of Eq. 20 at constant gains, also across a sign change of s
    s = jnp.asarray([0.3, -0.2, 1.5, -2.0, 0.01, 0.0])
    s_prev = jnp.asarray([-0.4, 0.5, 1.2, -1.0, -0.02, 0.3])
    ks1 = jnp.asarray([1.3, 0.9, 2.0, 0.4, 1.1, 0.6])
    ks2 = jnp.asarray([0.7, 1.4, 0.3, 2.2, 0.5, 0.8])
    l1, l2 = 0.5, 1.5
    # NumPy from the definition sig^l(x) = |x|^l sign(x) (equations.md, Definition 1) and
    # phi_s = -ks1 sig^l1(s) - ks2 sig^l2(s) (C10), not the library's reaching law
    sig = lambda x, p: np.sign(x) * np.abs(x) ** p
    phi = lambda x: -np.asarray(ks1) * sig(x, l1) - np.asarray(ks2) * sig(x, l2)
    want = phi(np.asarray(s)) - phi(np.asarray(s_prev))
    np.testing.assert_allclose(nn.delta_phi_s(s, s_prev, ks1, ks2, l1, l2), want, rtol=1e-14)
    # by hand, component 0: -1.3 (sqrt(0.3) + sqrt(0.4)) - 0.7 (0.3^1.5 + 0.4^1.5)
    hand = -1.3 * (0.3**0.5 + 0.4**0.5) - 0.7 * (0.3**1.5 + 0.4**1.5)
    assert float(nn.delta_phi_s(s, s_prev, ks1, ks2, l1, l2)[0]) == pytest.approx(hand, rel=1e-14)


def test_reward_and_td_error_by_their_formulas():
    """C13 in NumPy: ``R = -r1 ||y_e_prev - asinh(rho / rho_scale)||^2 - r2 mean_k
    ||asinh(a_k / phi_scale)||^2`` over the control periods ``k`` of the tick, batched;
    ``delta = R + g V - V_prev``."""
    rng = np.random.default_rng(4)
    y = rng.normal(size=(3, 6))
    rho = rng.normal(0, 0.3, (3, 6))
    accel = rng.normal(0, 2.0, (3, 4, 6))
    r1, r2 = 0.7, 0.05
    got = np.asarray(nn.reward(jnp.asarray(y), jnp.asarray(rho), jnp.asarray(accel), SCALES,
                               r1, r2))  # fmt: skip
    e = y - np.arcsinh(rho / np.asarray(SCALES.rho))
    a = np.arcsinh(accel / np.asarray(SCALES.phi))
    want = -r1 * (e**2).sum(-1) - r2 * (a**2).sum(-1).mean(-1)
    assert got.shape == (3,)
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # a perfect prediction and no control: zero reward; the reward is never positive
    zero = nn.reward(jnp.arcsinh(jnp.asarray(rho) / SCALES.rho), jnp.asarray(rho),
                     jnp.zeros((3, 4, 6)), SCALES, r1, r2)  # fmt: skip
    np.testing.assert_allclose(zero, 0.0, atol=1e-15)
    assert np.all(got < 0)
    r, v, v_prev = rng.normal(size=(3, 5))
    np.testing.assert_allclose(
        nn.td_error(jnp.asarray(r), jnp.asarray(v), jnp.asarray(v_prev), 0.9),
        r + 0.9 * v - v_prev, rtol=1e-14,
    )  # fmt: skip
    assert float(nn.td_error(jnp.asarray(1.0), jnp.asarray(2.0), jnp.asarray(0.5), 0.5)) == 1.5


# ------------------------------------------------------------------------------- dJ/dk


def _handwritten_dJdu(nets, u, rho, rho_p, s, s_p, phi_p, ks0, l1, l2, floor, cap):
    """Backprop by hand (numpy): the paper's chain dJ/dy * dy/dphi * dphi/dks * dks/du with
    the corrected sigmoid derivative Y_h (1 - Y_h) (equations.md C11)."""
    est = nets.estimator  # the flax parameters of the estimator's MLP
    e = {
        "W1": est["hidden"]["kernel"], "b1": est["hidden"]["bias"],
        "W2": est["output"]["kernel"], "b2": est["output"]["bias"], "Ws": est["skip"]["kernel"],
    }  # fmt: skip
    e = {k: np.asarray(v) for k, v in e.items()}
    sc = {k: np.asarray(getattr(nets.scales, k)) for k in ("rho", "s", "phi")}
    z0 = np.log((1 - floor) / (cap - 1))
    sg = 1 / (1 + np.exp(-(z0 + u)))
    ks = ks0 * (floor + (cap - floor) * sg)
    dks_du = ks0 * (cap - floor) * sg * (1 - sg)
    sgn = lambda x, l: np.sign(x) * np.abs(x) ** l
    ks1, ks2 = ks[:6], ks[6:]
    phi = -ks1 * sgn(s, l1) - ks2 * sgn(s, l2)
    n = lambda v, c: np.arcsinh(v / c)
    x = np.concatenate(
        [n(rho, sc["rho"]), n(rho_p, sc["rho"]), n(s, sc["s"]), n(s_p, sc["s"]),
         n(phi, sc["phi"]), n(phi_p, sc["phi"])]
    )  # fmt: skip
    yh = 1 / (1 + np.exp(-(x @ e["W1"] + e["b1"])))
    y = yh @ e["W2"] + e["b2"] + x @ e["Ws"]
    dy_dx = (e["W1"] * (yh * (1 - yh))) @ e["W2"] + e["Ws"]  # [36, 6]
    dJ_dx = dy_dx @ y  # J = 1/2 |y|^2
    dx_dphi = 1 / (sc["phi"] * np.sqrt(1 + (phi / sc["phi"]) ** 2))
    dJ_dphi = dJ_dx[24:30] * dx_dphi
    dphi_dks1 = -sgn(s, l1)
    dphi_dks2 = -sgn(s, l2)
    return np.concatenate([dJ_dphi * dphi_dks1, dJ_dphi * dphi_dks2]) * dks_du


def test_dJdu_autodiff_vs_finite_differences_and_hand_backprop():
    nets = _random_nets(jax.random.key(5), hidden=6, scale=0.5)
    k = jax.random.split(jax.random.key(6), 6)
    rho, rho_p = 0.3 * jax.random.normal(k[0], (6,)), 0.3 * jax.random.normal(k[1], (6,))
    s, s_p = jax.random.normal(k[2], (6,)), jax.random.normal(k[3], (6,))
    phi_p = jax.random.normal(k[4], (6,))
    u = 0.7 * jax.random.normal(k[5], (12,))
    ks0 = jnp.asarray(SCN.controller.ks1)
    args = (rho, rho_p, s, s_p, phi_p, ks0, ks0, 0.5, 1.5, 0.1, 3.0)
    J = lambda uu: nn.predicted_cost(nets, uu, *args)
    g = np.asarray(jax.grad(J)(u))
    assert np.all(np.isfinite(g)) and np.max(np.abs(g)) > 1e-3
    h = 1e-6
    fd = np.array(
        [(J(u.at[i].add(h)) - J(u.at[i].add(-h))) / (2 * h) for i in range(12)], dtype=float
    )
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    hand = _handwritten_dJdu(
        nets, np.asarray(u), *(np.asarray(a) for a in (rho, rho_p, s, s_p, phi_p)),
        np.tile(np.asarray(ks0), 2), 0.5, 1.5, 0.1, 3.0,
    )  # fmt: skip
    np.testing.assert_allclose(g, hand, rtol=1e-10, atol=1e-14)


# -------------------------------------------------------------------------- training


# ------------------------------------------------------------------------ checkpoints


def test_checkpoint_round_trip_identical_outputs(tmp_path):
    nets = _random_nets(jax.random.key(7), hidden=5)
    path = tmp_path / "nets.npz"
    nn.save(path, nets, meta={"note": "x"})
    back, meta = nn.load(path, hidden=5)
    assert meta == {"note": "x"}
    x = jax.random.normal(jax.random.key(8), (9, nn.N_FEATURES))
    for f in (nn.gain_offset, nn.estimate, nn.value):
        np.testing.assert_array_equal(f(back, x), f(nets, x))
    for a, b in zip(jax.tree.leaves(nets), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)


def _rewrite(src, dst, header=None, arrays=None):
    z = dict(np.load(src))
    h = json.loads(str(z.pop("__header__")))
    if header:
        h.update(header)
    z.update(arrays or {})
    np.savez(dst, __header__=np.asarray(json.dumps(h)), **z)


def test_checkpoint_wrong_version_shape_or_file_is_a_clear_error(tmp_path):
    nets = _random_nets(jax.random.key(9), hidden=5)
    good = tmp_path / "good.npz"
    nn.save(good, nets)
    with pytest.raises(nn.CheckpointError, match="hidden width 5 does not match .* 8"):
        nn.load(good, hidden=8)
    bad = tmp_path / "v.npz"
    _rewrite(good, bad, header={"version": 99})
    with pytest.raises(nn.CheckpointError, match="version 99 is not supported"):
        nn.load(bad)
    _rewrite(good, bad, header={"format": "other"})
    with pytest.raises(nn.CheckpointError, match="format 'other'"):
        nn.load(bad)
    _rewrite(good, bad, arrays={"estimator/output/kernel": np.zeros((4, 6))})
    with pytest.raises(
        nn.CheckpointError,
        match=r"estimator/output/kernel has shape \(4, 6\), expected \(5, 6\)",
    ):
        nn.load(bad)
    np.savez(bad, a=np.zeros(3))
    with pytest.raises(nn.CheckpointError, match="no header"):
        nn.load(bad)
    (tmp_path / "t.npz").write_text("not a zip")
    with pytest.raises(nn.CheckpointError, match="not a readable"):
        nn.load(tmp_path / "t.npz")
