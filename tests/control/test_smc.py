"""Unit tests of rvdjax.smc (fixed-time SMC, Eq. 16-18 corrected) against independent oracles.

Oracles: numpy formulas, central finite differences, quadrature of the scalar reaching ODE
(scipy.integrate.quad / solve_ivp) and its closed form, automatic differentiation of the
sliding variable along the plant's flow (the control law is written with the closed-form
Jacobian ``J_r^-1``; the oracle differentiates ``log`` instead), exact scaling laws of the
nominal model. Also the ``ConfigError`` contract of the controller's parameters.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

from rvdjax import build, closed_loop, lie, smc
from rvdjax.config import ConfigError, Scenario
from rvdjax.control import guidance
from rvdjax.core.dynamics import (
    RelativeState,
    error_twist,
    relative_acceleration,
    target_derivatives,
)

DTYPES = [jnp.float32, jnp.float64]

# ------------------------------------------------------------------------------ sig^l

_sig_b = jax.jit(jax.vmap(smc.sig, in_axes=(0, None)))
_dsig_b = jax.jit(jax.vmap(jax.grad(smc.sig, argnums=(0, 1)), in_axes=(0, None)))
_d2sig_b = jax.jit(jax.vmap(jax.grad(jax.grad(smc.sig)), in_axes=(0, None)))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("l", [0.5, 1.0, 1.5, 0.2, 2.7])
def test_sig_values(dtype, l):
    x = np.array([-1e6, -3.0, -1.0, -1e-7, 0.0, 1e-7, 0.5, 1.0, 2.0, 1e6])
    got = np.asarray(_sig_b(jnp.asarray(x, dtype), jnp.asarray(l, dtype)))
    xr, lr = np.asarray(x, dtype).astype(float), float(np.asarray(l, dtype))  # rounded inputs
    want = np.sign(xr) * np.abs(xr) ** lr
    assert got.dtype == dtype
    # exp(l log|x|) (numerics.nonneg_pow): rounding of log|x| grows with |l log|x||.
    with np.errstate(divide="ignore"):
        scale = 1.0 + np.abs(lr * np.log(np.abs(xr)))
    tol = 4 * float(jnp.finfo(dtype).eps) * np.where(xr == 0, 1.0, scale)
    np.testing.assert_array_less(np.abs(got - want), tol * np.abs(want) + (want == 0))
    assert got[4] == 0.0  # sig^l(0) = 0 exactly (odd function)


@pytest.mark.parametrize("l", [0.5, 1.5, 0.3, 2.2])
def test_sig_jvp_matches_finite_differences(l):
    """Away from 0: d/dx = l |x|^(l-1) and d/dl = sig^l(x) log|x|, against central FD."""
    x = np.concatenate([np.logspace(-6, 3, 19), -np.logspace(-6, 3, 19)])
    dx, dl = (np.asarray(a) for a in _dsig_b(jnp.asarray(x), jnp.asarray(l)))
    hx = 1e-6 * np.abs(x)
    fd_x = (np.sign(x + hx) * np.abs(x + hx) ** l - np.sign(x - hx) * np.abs(x - hx) ** l) / (
        2 * hx
    )
    hl = 1e-6
    fd_l = (np.sign(x) * np.abs(x) ** (l + hl) - np.sign(x) * np.abs(x) ** (l - hl)) / (2 * hl)
    np.testing.assert_allclose(dx, fd_x, rtol=1e-8)
    np.testing.assert_allclose(dl, fd_l, rtol=1e-8, atol=1e-12 * np.abs(fd_l).max())
    np.testing.assert_allclose(dx, l * np.abs(x) ** (l - 1), rtol=1e-13)
    np.testing.assert_allclose(dl, np.sign(x) * np.abs(x) ** l * np.log(np.abs(x)), rtol=1e-13)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("l", [0.5, 0.2, 1.5])
def test_sig_derivatives_finite_at_zero(dtype, l):
    """At 0 (infinite slope for l < 1) the JVP is finite: d/dx capped at |x| = eps^(3/4)
    (documented), d/dl = 0; second derivatives are finite too."""
    x = jnp.asarray([0.0, -0.0], dtype)
    dx, dl = _dsig_b(x, jnp.asarray(l, dtype))
    floor = float(jnp.finfo(dtype).eps) ** 0.75
    assert np.all(np.isfinite(np.asarray(dx))) and np.all(np.isfinite(np.asarray(dl)))
    np.testing.assert_allclose(np.asarray(dx), l * floor ** (l - 1), rtol=1e-5)
    assert np.all(np.asarray(dl) == 0.0)
    assert np.all(np.isfinite(np.asarray(_d2sig_b(x, jnp.asarray(l, dtype)))))
    # tiny nonzero arguments: still finite, and at the cap (below the floor)
    tiny = jnp.asarray([float(jnp.finfo(dtype).tiny), 1e-30, -1e-30], dtype)
    dxt, dlt = (np.asarray(a) for a in _dsig_b(tiny, jnp.asarray(l, dtype)))
    assert np.all(np.isfinite(dxt)) and np.all(np.isfinite(dlt))
    np.testing.assert_allclose(dxt, l * floor ** (l - 1), rtol=1e-5)


# ------------------------------------------------------------------ reaching time bound


def _reach_time_quad(s0, ks1, ks2, l1, l2):
    """Exact reaching time of s_dot = -ks1 sig^l1(s) - ks2 sig^l2(s) from |s0| (quadrature)."""
    # s = exp(u): smooth integrand e^u / (ks1 e^(l1 u) + ks2 e^(l2 u)) on (-inf, log s0]
    return quad(
        _integrand_u(ks1, ks2, l1, l2), -np.inf, math.log(s0), limit=400, epsabs=0.0, epsrel=1e-11
    )[0]


def _integrand_u(ks1, ks2, l1, l2):
    def g(u):
        a, b = (l1 - 1.0) * u, (l2 - 1.0) * u
        m = max(a, b)  # 1 / (ks1 e^a + ks2 e^b) without overflow
        return math.exp(-m) / (ks1 * math.exp(a - m) + ks2 * math.exp(b - m))

    return g


@pytest.mark.parametrize("seed", range(5))
def test_reaching_time_bound_is_lemma1_integral(seed):
    """T_reach = int_0^1 ds/(ks1 s^l1) + int_1^inf ds/(ks2 s^l2) (the proof of Lemma 1), and
    the exact reaching time from any |s0| (quadrature of the scalar ODE) is below it."""
    rng = np.random.default_rng(seed)
    l1, l2 = rng.uniform(0.1, 0.9), rng.uniform(1.1, 2.5)
    ks1, ks2 = rng.uniform(0.2, 5.0, 2)
    bound = float(smc.reaching_time_bound(ks1, ks2, l1, l2))
    lemma = (
        quad(lambda s: 1.0 / (ks1 * s**l1), 0.0, 1.0)[0]
        + quad(lambda s: 1.0 / (ks2 * s**l2), 1.0, np.inf)[0]
    )
    np.testing.assert_allclose(bound, lemma, rtol=1e-8)
    times = [_reach_time_quad(s0, ks1, ks2, l1, l2) for s0 in np.logspace(-6, 12, 19)]
    assert all(t < bound for t in times)
    assert np.all(np.diff(times) > -1e-12 * bound)  # non-decreasing in |s0|, to the sup
    sup = quad(
        _integrand_u(ks1, ks2, l1, l2), -np.inf, np.inf, limit=400, epsabs=0.0, epsrel=1e-11
    )[0]
    assert times[-1] <= sup * (1 + 1e-10) and sup < bound
    # jax arrays, per axis, as used by the controller
    b6 = smc.reaching_time_bound(jnp.full(6, ks1), jnp.full(6, ks2), l1, l2)
    np.testing.assert_allclose(np.asarray(b6), bound, rtol=1e-14)


def test_reaching_time_closed_form_default_gains():
    """l1 = 1/2, l2 = 3/2, ks1 = ks2 = 1: with y = sqrt|s|, dy/dt = -(1 + y^2)/2, so
    y(t) = tan(atan(y0) - t/2) and s reaches 0 at 2 atan(sqrt|s0|) < pi < T_reach = 4."""
    c = Scenario.paper().controller
    assert (c.l1, c.l2, c.ks1, c.ks2) == (0.5, 1.5, (1.0,) * 6, (1.0,) * 6)
    bound = float(smc.reaching_time_bound(1.0, 1.0, 0.5, 1.5))
    assert bound == 4.0
    for s0 in [1e-4, 0.3, 1.0, 50.0, 342.0, 1e6]:
        t_cf = 2.0 * math.atan(math.sqrt(s0))
        np.testing.assert_allclose(_reach_time_quad(s0, 1, 1, 0.5, 1.5), t_cf, rtol=1e-9)
        # the trajectory itself, from solve_ivp on the ODE in s (stop at |s| = 1e-12 s0)
        ode = lambda t, s: [-(np.sign(s[0]) * (abs(s[0]) ** 0.5 + abs(s[0]) ** 1.5))]
        ev = lambda t, s, s0=s0: abs(s[0]) - 1e-12 * s0
        ev.terminal = True
        sol = solve_ivp(
            ode,
            (0, 4),
            [s0],
            method="DOP853",
            rtol=1e-12,
            atol=1e-14 * s0,
            events=ev,
            dense_output=True,
        )
        ts = np.linspace(0, 0.999 * sol.t[-1], 50)
        y = np.tan(np.arctan(np.sqrt(s0)) - ts / 2)
        np.testing.assert_allclose(sol.sol(ts)[0], y**2, rtol=1e-7, atol=1e-9 * s0)
        assert sol.t[-1] <= t_cf < np.pi < bound


def test_sliding_time_bound_formula():
    rng = np.random.default_rng(7)
    for _ in range(3):
        k1, k2 = rng.uniform(0.2, 3.0, 2)
        l1, l2 = rng.uniform(0.1, 0.9), rng.uniform(1.1, 2.5)
        lemma = (
            quad(lambda x, k=k1, l=l1: 1.0 / (k * x**l), 0.0, 1.0)[0]
            + quad(lambda x, k=k2, l=l2: 1.0 / (k * x**l), 1.0, np.inf)[0]
        )
        bound = float(smc.sliding_time_bound(k1, k2, l1, l2))
        np.testing.assert_allclose(bound, lemma, rtol=1e-8)


# ------------------------------------------------------------- surface, law, sampled limit


def _gains(scn=None):
    return build.smc_params(Scenario.paper() if scn is None else scn).gains


def test_sliding_surface_and_reaching_law_formulas():
    rng = np.random.default_rng(3)
    g = _gains(
        Scenario.paper().with_overrides(
            [
                "controller.k1=0.7",
                "controller.k2=0.3",
                "controller.l1=0.6",
                "controller.l2=1.8",
                "controller.ks1=[1,2,3,4,5,6]",
                "controller.ks2=[0.5,1,1.5,2,2.5,3]",
            ]
        )
    )
    rho = rng.normal(size=(50, 6)) * 3
    rho[0] = 0.0
    sigma = rng.normal(size=(50, 6))
    s = np.asarray(jax.vmap(smc.sliding_surface, in_axes=(0, 0, None))(rho, sigma, g))
    sg = lambda x, l: np.sign(x) * np.abs(x) ** l
    np.testing.assert_allclose(s, sigma + 0.7 * sg(rho, 0.6) + 0.3 * sg(rho, 1.8), rtol=1e-13)
    np.testing.assert_array_equal(s[0], sigma[0])
    r = np.asarray(
        jax.vmap(smc.reaching_law, in_axes=(0, None, None, None, None))(s, g.ks1, g.ks2, g.l1, g.l2)
    )
    ks1, ks2 = np.arange(1.0, 7.0), np.arange(0.5, 3.01, 0.5)
    np.testing.assert_allclose(r, -ks1 * sg(s, 0.6) - ks2 * sg(s, 1.8), rtol=1e-13)


def test_sampled_stability_margin_meaning():
    """``dt ks2 |s|^(l2-1)`` is the overshoot factor of one explicit step of the l2 term:
    s_1 = s_0 (1 - m); the discrete law shrinks |s| for m < 2 and diverges for m > 2."""
    dt, ks2, l2 = 0.01, 1.3, 1.5
    step = lambda s: s - dt * ks2 * np.sign(s) * np.abs(s) ** l2
    for m_target in [0.5, 1.5, 1.99, 2.01, 3.0]:
        s0 = (m_target / (dt * ks2)) ** (1.0 / (l2 - 1.0))
        m = float(smc.sampled_stability_margin(jnp.asarray(s0), dt, ks2, l2))
        np.testing.assert_allclose(m, m_target, rtol=1e-12)
        np.testing.assert_allclose(step(s0) / s0, 1.0 - m, rtol=1e-10)
        s = s0
        for _ in range(200):
            s = step(s)
            if not np.isfinite(s) or abs(s) > 1e12:
                break
        assert (abs(s) < 1e-2 * s0) if m_target < 2 else (not np.isfinite(s) or abs(s) > s0)


# -------------------------------------------------------------- the control law (Eq. 18)

_SCN = Scenario.paper().ideal()
_SIM = build.simulation(_SCN, warn=False)
_KEY = jax.random.key(0)


def _rel_states(n, seed):
    """The paper's initial relative state and random ones (|rho_i| well away from 0)."""
    rng = np.random.default_rng(seed)
    x0 = _SIM.x0.rel
    Rs, ps, sigs = [np.asarray(x0.R)], [np.asarray(x0.p)], [np.asarray(x0.sigma)]
    D = np.asarray(_SIM.D)
    while len(Rs) < n:
        rho = rng.uniform(0.05, 1.0, 6) * rng.choice([-1, 1], 6) * np.array([1, 1, 1, 30, 30, 30])
        E = np.asarray(lie.exp(jnp.asarray(rho)))
        h = D @ E
        Rs.append(h[:3, :3])
        ps.append(h[:3, 3])
        sigs.append(rng.normal(size=6) * np.array([0.05, 0.05, 0.05, 1.0, 1.0, 1.0]))
    # batched, built under vmap (the runtime shape check of the fields sees one state)
    return jax.vmap(RelativeState)(*(jnp.asarray(np.stack(a)) for a in (Rs, ps, sigs)))


def _s_of(rel, D, gains):
    return smc.sliding_surface(error_twist(rel, D), rel.sigma, gains)


def _control_and_sdot(rel, params, wrench_extra):
    """Control of FixedTimeSMC at ``rel`` and the resulting ``ds/dt`` along the true flow.

    ``ds/dt`` is the directional derivative (jax.jvp) of ``s(h, sigma)`` along
    ``h exp(tau sigma)``, ``sigma + tau sigma_dot`` (``h^-1 h_dot = hat(sigma)``) with
    ``sigma_dot`` from the plant's relative dynamics under the control (+ ``wrench_extra``).
    """
    sim = _SIM
    x = eqx.tree_at(lambda s: s.rel, sim.x0, rel)
    meas = closed_loop.measure(x, sim.D, sim.noise, _KEY, jnp.zeros(()))
    ctrl = smc.FixedTimeSMC()
    force, torque, cstate = ctrl(meas, ctrl.init(params, jnp.float64), params)
    _, _, wt_dot = target_derivatives(x.target, sim.plant)
    wrench = jnp.concatenate([torque, force]) + wrench_extra
    sigma_dot = relative_acceleration(x.target, wt_dot, rel, sim.plant, wrench)

    def s_along(tau):
        h = rel.pose() @ lie.exp(tau * rel.sigma)
        return _s_of(
            RelativeState(h[:3, :3], h[:3, 3], rel.sigma + tau * sigma_dot), sim.D, params.gains
        )

    s, s_dot = jax.jvp(s_along, (jnp.zeros(()),), (jnp.ones(()),))
    return force, torque, cstate.s, s, s_dot


_control_b = jax.jit(jax.vmap(_control_and_sdot, in_axes=(0, None, None)))


def test_control_law_realises_reaching_law_per_component():
    """Exact nominal model, no disturbance: ds_i/dt = -ks1 sig^l1(s_i) - ks2 sig^l2(s_i)."""
    params = eqx.tree_at(lambda p: p.q1_epsilon, _SIM.params, jnp.asarray(1e-12))
    rels = _rel_states(8, seed=0)
    _, _, s_logged, s, s_dot = _control_b(rels, params, jnp.zeros(6))
    c = _SCN.controller  # Eq. 17 in numpy, from the scenario's numbers
    s = np.asarray(s)
    ks1, ks2 = np.asarray(c.ks1), np.asarray(c.ks2)
    want = -ks1 * np.sign(s) * np.abs(s) ** c.l1 - ks2 * np.sign(s) * np.abs(s) ** c.l2
    assert np.abs(s).min() > 1e-3  # away from the non-smooth point
    np.testing.assert_allclose(np.asarray(s_logged), s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s_dot), want, rtol=1e-8, atol=1e-9 * np.abs(want).max())


def test_control_law_does_not_cancel_the_disturbance():
    """The controller never sees phi_d (equations.md C5): with a disturbance wrench d the
    reaching law is off by exactly I_c^-1 d, and the commanded wrench is unchanged."""
    params = eqx.tree_at(lambda p: p.q1_epsilon, _SIM.params, jnp.asarray(1e-12))
    rels = _rel_states(8, seed=1)
    d = jnp.asarray([0.3, -0.2, 0.1, 2.0, -1.0, 0.5])
    f0, m0, _, _, sd0 = _control_b(rels, params, jnp.zeros(6))
    f1, m1, _, _, sd1 = _control_b(rels, params, d)
    np.testing.assert_array_equal(np.asarray(f0), np.asarray(f1))
    np.testing.assert_array_equal(np.asarray(m0), np.asarray(m1))
    J, m = np.asarray(_SIM.plant.chaser.inertia), float(_SIM.plant.chaser.mass)
    Iinv_d = np.concatenate([np.linalg.solve(J, np.asarray(d[:3])), np.asarray(d[3:]) / m])
    np.testing.assert_allclose(
        np.asarray(sd1 - sd0), np.broadcast_to(Iinv_d, sd0.shape), rtol=1e-7, atol=1e-9
    )


_law_b = jax.jit(
    jax.vmap(lambda meas, st, p: smc.FixedTimeSMC()(meas, st, p), in_axes=(0, None, None))
)


@jax.jit
@jax.vmap
def _measurements(rel):
    x = eqx.tree_at(lambda s: s.rel, _SIM.x0, rel)
    return closed_loop.measure(x, _SIM.D, _SIM.noise, _KEY, jnp.zeros(()))


def test_controller_reads_only_measurement_state_params():
    """FixedTimeSMC is a pure function of (measurement, params): its ControllerState input is
    not read (stateless law), the true plant is not an argument, and the nominal model is the
    one used: force scales exactly with the nominal mass, torque with the nominal inertia."""
    rels = _rel_states(6, seed=2)
    meas = _measurements(rels)
    p = _SIM.params
    ctrl = smc.FixedTimeSMC()
    st0 = ctrl.init(p, jnp.float64)
    st1 = smc.ControllerState(jnp.full(6, 123.0), jnp.full(6, 7.0), jnp.full(6, -3.0))
    f0, m0, n0 = _law_b(meas, st0, p)
    f1, m1, n1 = _law_b(meas, st1, p)
    for a, b in [(f0, f1), (m0, m1), (n0.s, n1.s), (n0.ks1, n1.ks1)]:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        np.asarray(n0.ks1), np.broadcast_to(np.asarray(p.gains.ks1), n0.ks1.shape)
    )
    heavy = eqx.tree_at(lambda q: q.model.chaser.mass, p, 2.5 * p.model.chaser.mass)
    f2, m2, _ = _law_b(meas, st0, heavy)
    np.testing.assert_allclose(np.asarray(f2), 2.5 * np.asarray(f0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m2), np.asarray(m0), rtol=1e-12)
    stiff = eqx.tree_at(lambda q: q.model.chaser.inertia, p, 0.6 * p.model.chaser.inertia)
    f3, m3, _ = _law_b(meas, st0, stiff)
    np.testing.assert_allclose(np.asarray(m3), 0.6 * np.asarray(m0), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(f3), np.asarray(f0), rtol=1e-12)


def test_saturation_clips_each_axis():
    rels = _rel_states(6, seed=4)
    meas = _measurements(rels)
    p = _SIM.params
    st = smc.FixedTimeSMC().init(p, jnp.float64)
    f, m = (np.asarray(a) for a in _law_b(meas, st, p)[:2])
    fl, tl = float(np.median(np.abs(f))), float(np.median(np.abs(m)))
    sat = eqx.tree_at(
        lambda q: (q.force_limit, q.torque_limit), p, (jnp.asarray(fl), jnp.asarray(tl))
    )
    fs, ms, ns = _law_b(meas, st, sat)
    np.testing.assert_array_equal(np.asarray(fs), np.clip(f, -fl, fl))
    np.testing.assert_array_equal(np.asarray(ms), np.clip(m, -tl, tl))
    assert 0 < np.sum(np.abs(f) > fl) < f.size and 0 < np.sum(np.abs(m) > tl) < m.size
    # saturation acts on the output only: the logged sliding variable is unchanged
    np.testing.assert_array_equal(np.asarray(ns.s), np.asarray(_law_b(meas, st, p)[2].s))


# ------------------------------------------------------------------------- bad input


def _toml_matrix(m):
    return "[" + ",".join("[" + ",".join(repr(float(x)) for x in row) + "]" for row in m) + "]"


_NONSYM = np.eye(6)
_NONSYM[0, 1] = 0.5
_COV_NONSYM = _toml_matrix(_NONSYM)
_COV_INDEF = _toml_matrix(np.diag([1.0, 1.0, -0.1, 1.0, 1.0, 1.0]))
_COV_ZERO = _toml_matrix(np.zeros((6, 6)))


@pytest.mark.parametrize(
    "override, path",
    [
        ("controller.l1=0", "controller.l1"),
        ("controller.l1=1", "controller.l1"),
        ("controller.l1=1.5", "controller.l1"),
        ("controller.l1=-0.5", "controller.l1"),
        ("controller.l1=nan", "controller.l1"),
        ("controller.l2=1", "controller.l2"),
        ("controller.l2=0.7", "controller.l2"),
        ("controller.l2=inf", "controller.l2"),
        ("controller.k1=0", "controller.k1"),
        ("controller.k1=-1", "controller.k1"),
        ("controller.k2=0", "controller.k2"),
        ("controller.k2=-0.5", "controller.k2"),
        ("controller.ks1=0", "controller.ks1"),
        ("controller.ks1=[1,1,1,1,1,0]", "controller.ks1"),
        ("controller.ks2=-1", "controller.ks2"),
        ("controller.ks2=[1,1,-2,1,1,1]", "controller.ks2"),
        ("controller.ks2=[1,1,1]", "controller.ks2"),
        ("sim.dt=0", "sim.dt"),
        ("sim.dt=-0.001", "sim.dt"),
        (f"noise.pose_cov={_COV_NONSYM}", "noise.pose_cov"),
        (f"noise.pose_cov={_COV_INDEF}", "noise.pose_cov"),
        (f"noise.twist_cov={_COV_INDEF}", "noise.twist_cov"),
        ("controller.force_limit=0", "controller.force_limit"),
        ("controller.force_limit=-1", "controller.force_limit"),
        ("controller.torque_limit=0", "controller.torque_limit"),
        ("controller.torque_limit=-2", "controller.torque_limit"),
        ("controller.q1_epsilon=0", "controller.q1_epsilon"),
    ],
)
def test_bad_controller_input_raises_config_error(override, path):
    with pytest.raises(ConfigError) as exc:
        Scenario.paper().with_overrides([override])
    assert exc.value.path == path
    assert path in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_boundary_controller_input_is_accepted():
    scn = Scenario.paper().with_overrides(
        [
            "controller.l1=0.999",
            "controller.l2=1.001",
            "controller.k1=1e-9",
            "controller.ks1=1e-9",
            "controller.ks2=[1,2,3,4,5,6]",
            "sim.dt=1e-9",
            "sim.horizon=1e-9",
            f"noise.pose_cov={_COV_ZERO}",
            "controller.force_limit=inf",
            "controller.torque_limit=1e-6",
        ]
    )
    assert scn.controller.l1 == 0.999 and scn.controller.ks2 == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    p = build.smc_params(scn)
    assert np.isinf(float(p.force_limit)) and float(p.torque_limit) == 1e-6


# ------------------------------------------------------------- tracking a moving reference

_GSCN = (
    Scenario.paper()
    .with_overrides(
        ["guidance.enabled=true", "actuators.force_max=2", "controller.q1_epsilon=1e-12"]
    )
    .ideal()
)
_GSIM = build.simulation(_GSCN, warn=False)


def _guided_sdot(rel, t):
    """Guided FixedTimeSMC at ``rel`` and time ``t`` (plan made at t = 0 from the initial
    state) and ``ds/dt`` along the true flow, the reference moving with time (jax.jvp)."""
    sim = _GSIM
    ctrl = sim.controller
    params = sim.params
    x0 = sim.x0
    meas0 = closed_loop.measure(x0, sim.D, sim.noise, _KEY, jnp.zeros(()))
    _, _, st = ctrl(meas0, ctrl.init(params, jnp.float64), params)  # makes the plan
    x = eqx.tree_at(lambda s: s.rel, x0, rel)
    meas = closed_loop.measure(x, sim.D, sim.noise, _KEY, t)
    force, torque, st2 = ctrl(meas, st, params)
    _, _, wt_dot = target_derivatives(x.target, sim.plant)
    sigma_dot = relative_acceleration(
        x.target, wt_dot, rel, sim.plant, jnp.concatenate([torque, force])
    )

    def s_along(tau):
        h = rel.pose() @ lie.exp(tau * rel.sigma)
        rel_t = RelativeState(h[:3, :3], h[:3, 3], rel.sigma + tau * sigma_dot)
        m = closed_loop.measure(eqx.tree_at(lambda s: s.rel, x, rel_t), sim.D, sim.noise, _KEY,
                                t + tau)  # fmt: skip
        return ctrl.surface(m, st, params)

    s, s_dot = jax.jvp(s_along, (jnp.zeros(()),), (jnp.ones(()),))
    return st2.s, s, s_dot


_guided_b = jax.jit(jax.vmap(_guided_sdot, in_axes=(0, None)))


@pytest.mark.parametrize("t", [60.0, 300.0, 460.0])
def test_guided_law_realises_the_reaching_law_on_the_moving_reference(t):
    """equations.md C17: with D(t) = T(q(t)) D, sigma_e = sigma - [0; R_h^T q'] and the
    feed-forward [0; R_h^T q'' - sigma_w x R_h^T q'], ds/dt is the reaching law while the
    reference moves (the transfer at 60 s and 300 s, the final approach at 460 s)."""
    rels = _rel_states(6, seed=3)
    q, qd, qdd = guidance.reference(_GSIM.params.guidance, _guided_plan(), jnp.asarray(t))
    assert float(jnp.linalg.norm(qd)) > 1e-3 and float(jnp.linalg.norm(qdd)) > 1e-6
    rels = eqx.tree_at(lambda r: r.p, rels, rels.p + q)  # near the reference, not at D
    s_logged, s, s_dot = _guided_b(rels, jnp.asarray(t))
    c = _GSCN.controller
    s = np.asarray(s)
    ks1, ks2 = np.asarray(c.ks1), np.asarray(c.ks2)
    want = -ks1 * np.sign(s) * np.abs(s) ** c.l1 - ks2 * np.sign(s) * np.abs(s) ** c.l2
    assert np.abs(s).min() > 1e-3
    np.testing.assert_allclose(np.asarray(s_logged), s, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.asarray(s_dot), want, rtol=1e-7, atol=1e-8 * np.abs(want).max())


def _guided_plan():
    sim = _GSIM
    meas0 = closed_loop.measure(sim.x0, sim.D, sim.noise, _KEY, jnp.zeros(()))
    st = sim.controller(meas0, sim.controller.init(sim.params, jnp.float64), sim.params)[2]
    return st.plan


def test_saturation_aware_reaching_serves_the_feed_forward_first():
    """Per axis |phi_i| <= limit; where the feed-forward fits, the reaching term keeps its
    sign and only its size is cut (compared with the plain clip of the whole command)."""
    scn = Scenario.paper().with_overrides(
        [
            "controller.force_limit=2",
            "controller.torque_limit=0.2",
            "controller.reaching_saturation=true",
        ]
    )
    sim = build.simulation(scn, warn=False)
    plain = smc.FixedTimeSMC()
    aware = sim.controller
    assert aware.saturation_aware and not plain.saturation_aware
    meas = _measurements(_rel_states(6, seed=4))
    f_a, m_a, _ = jax.vmap(lambda m: aware.law(m, sim.params, *_ks(sim)))(meas)
    f_p, m_p, _ = jax.vmap(lambda m: plain.law(m, sim.params, *_ks(sim)))(meas)
    assert np.all(np.abs(f_a) <= 2.0) and np.all(np.abs(m_a) <= 0.2)
    big = eqx.tree_at(lambda p: (p.force_limit, p.torque_limit), sim.params,
                      (jnp.asarray(jnp.inf), jnp.asarray(jnp.inf)))  # fmt: skip
    f_u, m_u, _ = jax.vmap(lambda m: aware.law(m, big, *_ks(sim)))(meas)
    f_0, m_0, _ = jax.vmap(lambda m: plain.law(m, big, *_ks(sim)))(meas)
    np.testing.assert_array_equal(f_u, f_0)  # no limits: the same law
    np.testing.assert_array_equal(m_u, m_0)
    assert not np.array_equal(np.asarray(f_a), np.asarray(f_p))  # the limits bind here
    # The promise, per axis, in accelerations of the nominal (diagonal) chaser: the
    # unlimited law with zero reaching gains is the feed-forward ff, with the gains ff + r;
    # with the limits A the command is ff + clip(r, +-(A - |ff|)) where |ff| <= A (the
    # feed-forward served first; the reaching term keeps its sign, only its size is cut),
    # and sign(ff) A where it is not. Here (2 N, 0.2 N m) the feed-forward rarely fits; at
    # 600 N and 5 N m it mostly does and the reaching term is cut.
    body = sim.params.model.chaser
    J = np.asarray(body.inertia)
    assert np.count_nonzero(J - np.diag(np.diagonal(J))) == 0
    I = np.concatenate([np.diagonal(J), np.full(3, float(body.mass))])
    z = jnp.zeros(6)
    f_ff, m_ff, _ = jax.vmap(lambda m: aware.law(m, big, z, z))(meas)
    acc = lambda f, m: np.concatenate([np.asarray(m), np.asarray(f)], -1) / I
    ff, r = acc(f_ff, m_ff), acc(f_u, m_u) - acc(f_ff, m_ff)
    counts = []
    for f_lim, m_lim in ((2.0, 0.2), (600.0, 5.0)):
        lim = eqx.tree_at(lambda p: (p.force_limit, p.torque_limit), sim.params,
                          (jnp.asarray(f_lim), jnp.asarray(m_lim)))  # fmt: skip
        got = acc(*jax.vmap(lambda m, lim=lim: aware.law(m, lim, *_ks(sim)))(meas)[:2])
        A = np.concatenate([np.full(3, m_lim), np.full(3, f_lim)]) / I
        fits = np.abs(ff) <= A
        room = np.maximum(A - np.abs(ff), 0.0)
        want = np.where(fits, ff + np.clip(r, -room, room), np.sign(ff) * A)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * A.max())
        cut = fits & (np.abs(r) > room)
        assert np.all(np.sign(got - ff)[cut] == np.sign(r)[cut])
        counts.append((int(fits.sum()), int(cut.sum()), int((~fits).sum())))
    assert counts[0][2] >= 20 and counts[1][1] >= 15  # both cases occur, many times


def _ks(sim):
    return sim.params.gains.ks1, sim.params.gains.ks2
