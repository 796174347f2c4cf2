"""Acceptance tests of the plant propagation (rvdjax.integrate.group_step on PlantState).

Oracles:

* conservation laws of torque-free rigid bodies (kinetic energy, |J w|, the inertial angular
  momentum vector, the chaser's straight-line inertial motion) and the group constraint
  ``R^T R = I``;
* an independent absolute propagation of target and chaser written here in numpy/scipy
  (ECI r, v; R body->ECI; w body; point-mass + J2 gravity of equations.md C15 and the
  gravity-gradient torque of Eq. 3; ``solve_ivp`` DOP853), from which ``h = C_t^-1 C_c``
  and ``sigma = xi_c - Ad_{h^-1} xi_t`` are formed in float64;
* float64 as the reference of float32 runs;
* the convergence order of the underlying Runge-Kutta method (Richardson).

Every rollout goes through module-level jitted functions (one compile per solver, shape
and dtype), batched with ``vmap`` where several cases share a shape.
"""

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from rvdjax import build, closed_loop, config
from rvdjax import dynamics as dyn
from rvdjax import integrate as itg
from rvdjax.control.base import Controller, ControllerState

MU, J2, RE = 3.986004418e14, 1.08263e-3, 6378137.0


# ----------------------------------------------------------------------------- rollouts


def plant_field(t, x, args):
    """Uncontrolled plant with constant body-frame wrenches ``[M; F]`` on chaser and target."""
    params, wrench_c, wrench_t = args
    r_dot, v_dot, wt_dot = dyn.target_derivatives(x.target, params, wrench_t)
    sigma_dot = dyn.relative_acceleration(x.target, wt_dot, x.rel, params, wrench_c, wrench_t[3:])
    return r_dot, v_dot, wt_dot, sigma_dot


@functools.cache
def rollout(solver_name: str, n_blocks: int, n_inner: int):
    """Jitted, vmapped ``(x0[B], params, wrench_c[B], wrench_t[B], dt) -> states[B, n_blocks]``:
    ``n_blocks * n_inner`` steps of ``group_step`` in ``lax.scan``, the state recorded after
    every ``n_inner`` steps (at t = (k + 1) n_inner dt)."""
    solver = itg.make_solver(solver_name)

    def run(x0, params, wrench_c, wrench_t, dt):
        def inner(x, k):
            # Step ends t_k = k dt: the durations t_{k+1} - t_k telescope exactly, also in
            # float32 (``t + dt`` would not, see test_float32_vs_float64_closed_loop).
            t0, t1 = k * dt, (k + 1) * dt
            return itg.group_step(
                plant_field, x, t0, t1, (params, wrench_c, wrench_t), solver
            ), None

        def outer(x, kb):
            x, _ = jax.lax.scan(inner, x, kb * n_inner + jnp.arange(n_inner, dtype=dt.dtype))
            return x, x

        return jax.lax.scan(outer, x0, jnp.arange(n_blocks, dtype=dt.dtype))[1]

    return jax.jit(jax.vmap(run, in_axes=(0, None, 0, 0, 0)))


def stack(*trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def np64(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float64), tree)


def angle(Ra, Rb):
    """Angle (rad) of Ra^T Rb, [..., 3, 3] (accurate for small angles)."""
    A = np.swapaxes(Ra, -1, -2) @ Rb
    s = 0.5 * np.stack(
        [A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]],
        axis=-1,
    )
    return np.arcsin(np.minimum(np.linalg.norm(s, axis=-1), 1.0))


def orth_error(R):
    """max_k ||R_k^T R_k - I||_F."""
    E = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    return np.sqrt((E**2).sum(axis=(-1, -2))).max()


# ----------------------------------------------------------------------------- numpy oracle


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def np_Ad_inv(R, p):
    """Ad_{g^-1} = [[R^T, 0], [-R^T S(p), R^T]] for g = (R, p)."""
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R.T
    A[3:, :3] = -R.T @ skew(p)
    return A


def np_gravity(r):
    """Point mass + J2 (equations.md C15)."""
    rn = np.linalg.norm(r)
    c = 5.0 * r[2] ** 2 / rn**2
    return -MU * r / rn**3 - 1.5 * J2 * MU * RE**2 / rn**5 * r * np.array([1 - c, 1 - c, 3 - c])


def np_gg_torque(r_body, J):
    """Gravity-gradient torque (paper Eq. 3), body frame."""
    return 3.0 * MU / np.linalg.norm(r_body) ** 5 * np.cross(r_body, J @ r_body)


def abs_rhs(_, y, bodies):
    """Target (y[:18]) and chaser (y[18:]): r, v (ECI), R (body->ECI, row-major), w (body).

    ``bodies``: ((J, m, [M; F] body wrench), ...) for target and chaser.
    """
    out = np.empty_like(y)
    for i, (J, m, wr) in enumerate(bodies):
        s, o = y[18 * i : 18 * i + 18], out[18 * i : 18 * i + 18]
        r, v, R, w = s[:3], s[3:6], s[6:15].reshape(3, 3), s[15:18]
        o[:3] = v
        o[3:6] = np_gravity(r) + R @ wr[3:] / m
        o[6:15] = (R @ skew(w)).ravel()
        o[15:18] = np.linalg.solve(J, np.cross(J @ w, w) + np_gg_torque(R.T @ r, J) + wr[:3])
    return out


def polar(R):
    """Nearest rotation (SVD), the renormalisation of an integrated rotation matrix."""
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def absolute_reference(x0, params, wrench_c, wrench_t, t_eval, rtol=1e-12):
    """Propagate both bodies in absolute coordinates (float64 scipy) and form h, sigma.

    Returns dict of arrays over ``t_eval``: ``Rh``, ``p``, ``sigma``, target ``r, v, Rt, wt``
    and the largest ||R^T R - I|| before renormalisation.
    """
    x0, P = np64(x0), np64(params)
    t, rel = x0.target, x0.rel
    # initial chaser: C_c = C_t h, xi_c = sigma + Ad_{h^-1} xi_t
    Rc = t.R @ rel.R
    rc = t.r + t.R @ rel.p
    wc = rel.sigma[:3] + rel.R.T @ t.omega
    vc = t.v + t.R @ (np.cross(t.omega, rel.p) + rel.R @ rel.sigma[3:])  # no cancellation
    y0 = np.concatenate([t.r, t.v, t.R.ravel(), t.omega, rc, vc, Rc.ravel(), wc])
    bodies = (
        (P.target.inertia, P.target.mass, np.asarray(wrench_t, float)),
        (P.chaser.inertia, P.chaser.mass, np.asarray(wrench_c, float)),
    )
    atol = np.concatenate([np.full(6, 1e-12), np.full(12, 1e-15)] * 2)
    sol = solve_ivp(
        abs_rhs, (0.0, t_eval[-1]), y0, "DOP853", t_eval=t_eval, args=(bodies,), rtol=rtol,
        atol=atol,
    )  # fmt: skip
    assert sol.success
    out = {k: [] for k in ("Rh", "p", "sigma", "r", "v", "Rt", "wt")}
    orth = 0.0
    for y in sol.y.T:
        r, v, Rt_raw, wt = y[:3], y[3:6], y[6:15].reshape(3, 3), y[15:18]
        rc, vc, Rc_raw, wc = y[18:21], y[21:24], y[24:33].reshape(3, 3), y[33:36]
        orth = max(orth, orth_error(Rt_raw), orth_error(Rc_raw))
        Rt, Rc = polar(Rt_raw), polar(Rc_raw)
        Rh, p = Rt.T @ Rc, Rt.T @ (rc - r)  # float64 difference of ECI positions
        xi_t = np.concatenate([wt, Rt.T @ v])
        sigma = np.concatenate([wc, Rc.T @ vc]) - np_Ad_inv(Rh, p) @ xi_t
        for k, val in zip(out, (Rh, p, sigma, r, v, Rt, wt), strict=True):
            out[k].append(val)
    out = {k: np.array(v) for k, v in out.items()}
    out["orth"] = orth
    return out


# ----------------------------------------------------------------------------- scenarios


def _rng_inertia(seed, lam):
    Q = Rotation.random(random_state=seed).as_matrix()
    return Q @ np.diag(lam) @ Q.T


JT_FREE = _rng_inertia(10, [120.0, 90.0, 60.0])  # triaxial, non-diagonal
JC_FREE = _rng_inertia(11, [50.0, 100.0, 70.0])


def free_params(dtype):
    """No gravity at all (mu = 0, no J2, no gravity gradient): both bodies torque-free."""
    c = lambda a: jnp.asarray(np.asarray(a, float), dtype)
    return dyn.PlantParams(
        dyn.Gravity(c(0.0), c(0.0), c(RE), include_j2=False, gravity_gradient=False),
        dyn.RigidBody(c(110.0), c(JT_FREE)),
        dyn.RigidBody(c(100.0), c(JC_FREE)),
    )


def free_state(dtype):
    c = lambda a: jnp.asarray(np.asarray(a, float), dtype)
    return dyn.PlantState(
        dyn.TargetState(
            c([7.0e6, 1.0e6, -2.0e6]),
            c([100.0, 7.4e3, 500.0]),
            c(Rotation.random(random_state=1).as_matrix()),
            c([0.05, -0.08, 0.1]),
        ),
        dyn.RelativeState(
            c(Rotation.random(random_state=2).as_matrix()),
            c([30.0, -20.0, 10.0]),
            c([0.02, -0.03, 0.04, 0.3, -0.2, 0.1]),
        ),
    )


def free_invariants(xs):
    """Invariants of the torque-free bodies along a trajectory ``xs`` ([N] leaves)."""
    x = np64(xs)
    Rt, wt, Rh, p, sg = x.target.R, x.target.omega, x.rel.R, x.rel.p, x.rel.sigma
    wc = sg[:, :3] + np.einsum("nji,nj->ni", Rh, wt)  # w_c = sigma_w + R_h^T w_t
    Jt, Jc = JT_FREE, JC_FREE
    u = np.einsum("nij,nj->ni", Rh, sg[:, 3:])  # dp_h/dt in the target frame
    return dict(
        E_t=0.5 * np.einsum("ni,ij,nj->n", wt, Jt, wt),
        E_c=0.5 * np.einsum("ni,ij,nj->n", wc, Jc, wc),
        Jw_t=np.linalg.norm(wt @ Jt.T, axis=-1),
        Jw_c=np.linalg.norm(wc @ Jc.T, axis=-1),
        L_t=np.einsum("nij,jk,nk->ni", Rt, Jt, wt),  # R_t J_t w_t, ECI
        L_c=np.einsum("nij,njk,kl,nl->ni", Rt, Rh, Jc, wc),  # R_c J_c w_c, ECI
        # chaser's ECI velocity relative to the (unaccelerated) target: R_t (w_t x p + u)
        dv=np.einsum("nij,nj->ni", Rt, np.cross(wt, p) + u),
        d=np.einsum("nij,nj->ni", Rt, p),  # r_c - r_t, ECI
    )


# ----------------------------------------------------------------------------- torque-free


FREE_DT, FREE_BLOCKS, FREE_INNER = 0.1, 100, 100  # tsit5, 1e4 steps = 1000 s
FREE_DTS = (FREE_DT, 2 * FREE_DT)  # the second one for the convergence order


@functools.cache
def free_run(solver, dtype):
    """Torque-free rollouts, (x0, states[B, FREE_BLOCKS]) with dt = FREE_DTS (float64) or
    FREE_DT only (float32)."""
    dts = FREE_DTS if dtype == jnp.float64 else FREE_DTS[:1]
    x0 = free_state(dtype)
    z = jnp.zeros((len(dts), 6), dtype)
    xs = rollout(solver, FREE_BLOCKS, FREE_INNER)(
        stack(*[x0] * len(dts)), free_params(dtype), z, z, jnp.asarray(dts, dtype)
    )
    return x0, xs


def block(xs, b):
    return jax.tree.map(lambda a: a[b], xs)


def test_torque_free_conservation_float64():
    """Issue: kinetic energy and |J w| conserved to 1e-10 relative over 1000 s; the inertial
    angular momentum R J w conserved as a vector; ||R^T R - I|| < 1e-12 after 1e4 steps.

    Both bodies are torque-free and tumbling (|w_t| = 0.14 rad/s, triaxial non-diagonal
    inertias); the chaser is carried relative to the rotating target, so its invariants
    test relative_acceleration and the SE(3) branch of group_step together.
    Step: tsit5, dt = 0.1 s.
    """
    x0, xs = free_run("tsit5", jnp.float64)
    xs = block(xs, 0)  # dt = 0.1 s
    assert xs.rel.sigma.shape == (FREE_BLOCKS, 6)
    inv0 = free_invariants(stack(x0))
    inv = free_invariants(xs)
    errs = {}
    for k in ("E_t", "E_c", "Jw_t", "Jw_c"):
        errs[k] = np.abs(inv[k] / inv0[k][0] - 1.0).max()
    for k in ("L_t", "L_c", "dv"):
        errs[k] = (np.linalg.norm(inv[k] - inv0[k][0], axis=-1) / np.linalg.norm(inv0[k][0])).max()
    # straight line: r_c - r_t = d0 + dv0 t
    t = FREE_DT * FREE_INNER * np.arange(1, FREE_BLOCKS + 1)
    line = inv0["d"][0] + t[:, None] * inv0["dv"][0]
    errs["line"] = (np.linalg.norm(inv["d"] - line, axis=-1) / np.linalg.norm(line, axis=-1)).max()
    errs["orth"] = max(orth_error(np.asarray(xs.target.R)), orth_error(np.asarray(xs.rel.R)))
    print("torque-free float64, tsit5 dt=0.1 s, 1000 s:", {k: f"{v:.1e}" for k, v in errs.items()})
    for k in ("E_t", "E_c", "Jw_t", "Jw_c", "L_t", "L_c"):
        assert errs[k] < 1e-10, (k, errs[k])
    assert errs["orth"] < 1e-12
    # Linear motion (not in the issue): a 5th-order global error, 4e-10 measured; bound
    # at 1e-8 relative.
    assert errs["dv"] < 1e-8 and errs["line"] < 1e-8
    # the trajectory really tumbles: the body rate vector moves a lot in 1000 s
    w = np.asarray(xs.target.omega)
    assert np.linalg.norm(w - np.asarray(x0.target.omega), axis=-1).max() > 0.05


def test_torque_free_float32():
    """Issue: ||R^T R - I|| < 1e-6 in float32 after 1e4 steps; dtype stays float32."""
    x0, xs = free_run("tsit5", jnp.float32)
    xs = block(xs, 0)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(xs))
    orth = max(orth_error(np.asarray(xs.target.R, float)), orth_error(np.asarray(xs.rel.R, float)))
    inv0 = free_invariants(stack(x0))
    inv = free_invariants(xs)
    e = max(np.abs(inv[k] / inv0[k][0] - 1.0).max() for k in ("E_t", "E_c", "Jw_t", "Jw_c"))
    print(f"torque-free float32: orth {orth:.1e}, energy/|Jw| {e:.1e}")
    assert orth < 1e-6
    # rounding random walk: ~eps32 sqrt(1e4) ~ 1e-5 (8e-6 measured)
    assert e < 5e-5


@pytest.mark.parametrize("solver,order", [("tsit5", 5), ("rk4", 4)])
def test_group_step_convergence_order(solver, order):
    """The RKMK step keeps the order of its Runge-Kutta method (tsit5; the RK4 tableau of
    rvdjax.integrate): the global error of the torque-free chaser's inertial straight line
    (closed form r_c - r_t = d0 + dv0 t) at dt = 0.2 s and 0.1 s, t = 200 ... 1000 s.

    Not at 0.1 and 0.05 s: tsit5's error there (1.5e-9 m at 500 s) is within a decade of
    the rounding part of the trajectory, about 2e-10 m (measured: it is what changes
    between XLA's code generators), so the observed order moved with the compiler."""
    x0, xs = free_run(solver, jnp.float64)
    inv0 = free_invariants(stack(x0))
    errs = []
    for b, dt in enumerate(FREE_DTS):
        inv = free_invariants(block(xs, b))
        t = dt * FREE_INNER * np.arange(1, FREE_BLOCKS + 1)
        errs.append(np.linalg.norm(inv["d"] - (inv0["d"][0] + t[:, None] * inv0["dv"][0]), axis=-1))
    # same physical times t = 20 (k + 1) s: coarse (dt 0.2) block k, fine (dt 0.1) block 2k + 1
    k = np.arange(9, 50)
    coarse, fine = errs[1][k], errs[0][2 * k + 1]
    p = np.log2(coarse / fine)
    print(f"{solver}: observed orders {p.min():.2f} .. {p.max():.2f}, "
          f"errors at 1000 s: {coarse[-1]:.1e} m (dt 0.2), {fine[-1]:.1e} m (dt 0.1)")  # fmt: skip
    assert np.all(fine > 10 * 2e-10)  # a decade above the rounding part: the ratio means something
    assert np.all(np.abs(p - order) < 0.4)  # 4.88 .. 4.90 and 4.00 .. 4.01 measured


# ----------------------------------------------------------------------------- consistency


SIM_DT, SIM_BLOCKS, SIM_INNER = 0.01, 10, 1000  # tsit5 (sim.dt default), 1e4 steps = 100 s
WRENCH_C = np.array([0.01, -0.02, 0.005, 0.3, -0.2, 0.1])  # [M; F], chaser body frame
WRENCH_T = np.array([-0.004, 0.003, 0.002, 0.1, 0.05, -0.2])  # target body frame


def scenario_cases():
    """(name, scenario, wrench_c, wrench_t): the default paper scenario uncontrolled and
    with constant body wrenches, and a tumbling target (|w_t| ~ 0.06 rad/s)."""
    base = config.Scenario.paper().ideal()
    tumbling = base.with_overrides(["target.omega=[0.02, -0.03, 0.05]"])
    z = np.zeros(6)
    return [
        ("default", base, z, z),
        ("default+wrench", base, WRENCH_C, z),
        ("tumbling+wrenches", tumbling, WRENCH_C, WRENCH_T),
    ]


@pytest.fixture(scope="module")
def float64_runs():
    cases = scenario_cases()
    dtype = jnp.float64
    x0 = stack(*(build.initial_state(s, dtype) for _, s, _, _ in cases))
    params = build.plant_params(cases[0][1], dtype)
    wc = jnp.asarray(np.stack([c[2] for c in cases]), dtype)
    wt = jnp.asarray(np.stack([c[3] for c in cases]), dtype)
    dt = jnp.full((len(cases),), SIM_DT, dtype)
    xs = rollout("tsit5", SIM_BLOCKS, SIM_INNER)(x0, params, wc, wt, dt)
    return cases, x0, params, xs


def test_relative_propagation_matches_absolute_scipy(float64_runs):
    """Issue: target and chaser propagated each in absolute coordinates (float64 scipy,
    tight tolerances, same forces), h and sigma then formed, agree with the relative-state
    propagation to 1e-6 m and 1e-9 rad over 100 s.

    Same forces: point mass + J2, gravity gradient on both bodies, plus constant body-frame
    wrenches on the chaser (and on the tumbling target). 1e-6 m at |r| = 7.4e6 m (perigee)
    is 1.3e-13 relative, ~1000 ulp of float64: reachable because both bodies are one
    ``solve_ivp`` state (their step errors are correlated and cancel in r_c - r_t) and that
    difference is formed once, rounded at ~1e-9 m. The reference's own error (rtol 1e-12 vs
    1e-13) is measured and must stay below 1e-7 m / 1e-10 rad.
    """
    cases, x0, params, xs = float64_runs
    t_eval = SIM_DT * SIM_INNER * np.arange(1, SIM_BLOCKS + 1)
    for b, (name, _, wc, wt) in enumerate(cases):
        x0b = jax.tree.map(lambda a, b=b: a[b], x0)
        xb = np64(jax.tree.map(lambda a, b=b: a[b], xs))
        ref = absolute_reference(x0b, params, wc, wt, t_eval)
        ref13 = absolute_reference(x0b, params, wc, wt, t_eval, rtol=1e-13)
        dp = np.linalg.norm(xb.rel.p - ref["p"], axis=-1).max()
        da = angle(xb.rel.R, ref["Rh"]).max()
        ds = np.abs(xb.rel.sigma - ref["sigma"]).max(axis=0)
        dat = angle(xb.target.R, ref["Rt"]).max()
        dwt = np.abs(xb.target.omega - ref["wt"]).max()
        dr = np.linalg.norm(xb.target.r - ref["r"], axis=-1).max()
        # the reference's own error: rtol 1e-12 vs 1e-13
        ref_dp = np.linalg.norm(ref["p"] - ref13["p"], axis=-1).max()
        ref_da = angle(ref["Rh"], ref13["Rh"]).max()
        moved = np.linalg.norm(ref["p"][-1] - np.asarray(x0b.rel.p))
        print(
            f"{name}: |dp| {dp:.1e} m, angle {da:.1e} rad, sigma_w {ds[:3].max():.1e} rad/s, "
            f"sigma_v {ds[3:].max():.1e} m/s, R_t {dat:.1e} rad, w_t {dwt:.1e} rad/s, "
            f"r_t {dr:.1e} m; reference self-consistency {ref_dp:.1e} m, {ref_da:.1e} rad, "
            f"orth {ref['orth']:.1e}; chaser moved {moved:.0f} m"
        )
        assert ref_dp < 1e-7 and ref_da < 1e-10  # the oracle itself is good enough
        assert dp < 1e-6, (name, dp)
        assert da < 1e-9, (name, da)
        # twist: rad/s at the attitude tolerance per 100 s; sigma_v is formed from ECI
        # velocities of ~1e4 m/s rotated by R_c, R_t (their 1e-13 rad errors -> 1e-9 m/s)
        assert ds[:3].max() < 1e-11 and ds[3:].max() < 1e-8, (name, ds)
        assert dat < 1e-9 and dwt < 1e-11, (name, dat, dwt)
        assert dr < 1e-6, (name, dr)  # target ECI position (~1e3 km travelled in 100 s)


@pytest.fixture(scope="module")
def float32_run():
    scn = scenario_cases()[0][1]
    dtype = jnp.float32
    x0 = stack(build.initial_state(scn, dtype))
    z = jnp.zeros((1, 6), dtype)
    xs = rollout("tsit5", SIM_BLOCKS, SIM_INNER)(
        x0, build.plant_params(scn, dtype), z, z, jnp.asarray([SIM_DT], dtype)
    )
    return jax.tree.map(lambda a: a[0], xs)


def test_float32_vs_float64_uncontrolled(float64_runs, float32_run):
    """Issue: float32 vs float64, uncontrolled relative motion with the default step
    (sim.dt = 0.01 s, tsit5): relative position within 1 mm and attitude within 1e-5 rad
    over 10 s, within 1 cm and 1e-4 rad over 100 s.

    group_step in lax.scan with step ends t_k = k dt (exact durations in float32 too); the
    same criterion through closed_loop.simulate is test_float32_vs_float64_closed_loop.
    """
    _, _, _, xs = float64_runs
    x64 = np64(jax.tree.map(lambda a: a[0], xs))  # case "default"
    x32 = float32_run
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(x32))
    x32 = np64(x32)
    dp = np.linalg.norm(x32.rel.p - x64.rel.p, axis=-1)  # [10] at t = 10, 20, ..., 100 s
    da = angle(x32.rel.R, x64.rel.R)
    print(f"float32 vs float64: 10 s: {dp[0]:.1e} m, {da[0]:.1e} rad; "
          f"100 s: {dp.max():.1e} m, {da.max():.1e} rad")  # fmt: skip
    assert dp[0] < 1e-3 and da[0] < 1e-5
    assert dp.max() < 1e-2 and da.max() < 1e-4


class NoControl(Controller):
    """A controller that applies nothing (uncontrolled plant through closed_loop.simulate)."""

    def nominal_chaser(self, params):
        raise NotImplementedError("NoControl has no plant model")

    def with_nominal_chaser(self, params, body):
        return params

    def init(self, params, dtype):
        z = jnp.zeros(6, dtype)
        return ControllerState(z, z, z)

    def __call__(self, meas, state, params):
        z = jnp.zeros(3, meas.rel.sigma.dtype)
        return z, z, state


@functools.cache
def _simulate_jit():
    return jax.jit(closed_loop.simulate)


def uncontrolled_simulation(dtype):
    scn = config.Scenario.paper().ideal().with_overrides(
        [f"sim.dtype={jnp.dtype(dtype).name!r}".replace("'", '"'), "sim.horizon=100",
         "sim.save_every=100"]
    )  # fmt: skip
    assert scn.sim.dt == SIM_DT and scn.sim.solver == "rk4" and scn.sim.substeps == 1
    sim = build.simulation(scn, controller=NoControl(), warn=False)
    tr = _simulate_jit()(sim, jax.random.key(0))
    D = np.asarray(build.desired_pose(scn, jnp.float64))
    # h = D exp(rho) at t = 0, 1, ..., 99 s, and the final state at 100 s
    rho = np.concatenate([np.asarray(tr.rho, float), np.asarray(tr.final_rho, float)[None]])
    h = np.stack([D @ sla.expm(hat6(r)) for r in rho])
    return tr, h


def hat6(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = skew(xi[:3])
    X[:3, 3] = xi[3:]
    return X


def test_float32_vs_float64_closed_loop():
    """Issue acceptance test through the user path (build.simulation + closed_loop.simulate,
    default sim.dt = 0.01 s, rk4, no control, no disturbance, no noise): float32 within
    1 mm and 1e-5 rad of float64 over 10 s, within 1 cm and 1e-4 rad over 100 s.

    Regression test of a fixed bug: closed_loop._advance used to step the plant from
    ``ts`` to ``ts + h`` with ``ts = k dt``, and in float32 ``(k dt + dt) - k dt`` is not
    ``dt``: for t in [64, 128) s, ulp(t) = 7.6e-6 s and dt = 1310.72 ulp rounds up to 1311
    ulp at every step (+2.1e-4 relative; -1.7e-4 in [32, 64) s): the float32 plant
    integrated 100.003 s instead of 100 s, and the attitude was 1.3e-4 rad off at 100 s.
    With exact step ends ``test_float32_vs_float64_uncontrolled`` gets 7e-6 rad.
    """
    tr64, h64 = uncontrolled_simulation(jnp.float64)
    tr32, h32 = uncontrolled_simulation(jnp.float32)
    assert tr32.rho.dtype == jnp.float32 and tr64.rho.dtype == jnp.float64
    dp = np.linalg.norm(h32[:, :3, 3] - h64[:, :3, 3], axis=-1)  # [101], t = 0..100 s
    da = angle(h32[:, :3, :3], h64[:, :3, :3])
    # the plant time the closed loop integrates: sum over periods of (t_k + dt) - t_k
    t_k = np.arange(10_000).astype(np.float32) * np.float32(SIM_DT)
    total = np.sum(((t_k + np.float32(SIM_DT)) - t_k).astype(np.float64))
    print(
        f"closed loop float32 vs float64: 10 s: {dp[:11].max():.1e} m, {da[:11].max():.1e} rad;"
        f" 100 s: {dp.max():.1e} m, {da.max():.1e} rad; float32 plant time integrated over"
        f" 1e4 periods: {total:.6f} s"
    )
    assert dp[:11].max() < 1e-3 and da[:11].max() < 1e-5
    assert dp.max() < 1e-2 and da.max() < 1e-4


# ----------------------------------------------------------------------------- group_step


@pytest.mark.parametrize("times", ["state-dtype arrays", "python floats"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("solver", ["tsit5", "rk4", "euler"])
def test_group_step_dtype(solver, dtype, times):
    """float32 in -> float32 out (and float64 -> float64) for every leaf, shapes unchanged.

    Abstract evaluation (``jax.eval_shape``: traced, not compiled). The times are arrays of
    the state's dtype, or Python floats (weakly typed: they must not promote the state).
    The float32 rollouts above check the same on computed values.

    Regression test of a fixed bug (float32 + Python floats): group_step used to hand
    t0, t1 to ``solver.step`` uncast, diffrax makes the control ``t1 - t0`` a
    float64 array (x64 is on), and the multi-stage solvers raise in their float32 stage
    buffer while euler silently returns float64.
    """
    scn = config.Scenario.paper()
    x0 = build.initial_state(scn, dtype)
    params = build.plant_params(scn, dtype)
    z = jnp.zeros(6, dtype)
    if times == "python floats":
        t0, t1 = 5.0, 5.0 + SIM_DT
    else:
        t0, t1 = jnp.asarray(5.0, dtype), jnp.asarray(5.0 + SIM_DT, dtype)

    def step(x):
        return itg.group_step(plant_field, x, t0, t1, (params, z, z), itg.make_solver(solver))

    x1 = jax.eval_shape(step, x0)
    assert jax.tree.structure(x1) == jax.tree.structure(x0)
    for a, b in zip(jax.tree.leaves(x0), jax.tree.leaves(x1), strict=True):
        assert b.dtype == dtype and b.shape == a.shape


def test_orthonormalize_and_make_solver():
    rng = np.random.default_rng(0)
    R = Rotation.random(3, random_state=rng).as_matrix()
    Rp = R + 1e-5 * rng.normal(size=(3, 3, 3))
    Rn = np.asarray(itg.orthonormalize(jnp.asarray(Rp)))
    # one Newton step of the polar decomposition is quadratic: ~0.75 ||R^T R - I||^2
    e0 = orth_error(Rp)
    assert e0 > 1e-5 and orth_error(Rn) < e0**2
    np.testing.assert_allclose(Rn, np.stack([polar(r) for r in Rp]), rtol=0, atol=e0**2)
    assert itg.orthonormalize(jnp.asarray(R, jnp.float32)).dtype == jnp.float32
    for name in itg.SOLVERS:
        assert isinstance(itg.make_solver(name), diffrax.AbstractSolver)
    with pytest.raises(ValueError, match="solver"):
        itg.make_solver("rk45")


# ------------------------------------------------------------- the fused explicit RK step


@pytest.mark.parametrize("name", ["heun", "midpoint", "ralston", "bosh3", "rk4", "tsit5",
                                  "dopri5", "dopri8"])  # fmt: skip
def test_erk_step_is_diffrax_step(name):
    """itg._erk_step (the fused stage loop group_step uses for explicit RK solvers) gives
    diffrax's own solver.step to rounding, on a nonlinear pytree ODE. Both of its paths: the
    scan over stages for tableaus whose stages read only the previous one, the unrolled
    stages for the others."""
    solver = itg.make_solver(name)
    assert itg._sequential(solver.tableau) == (name in ("heun", "midpoint", "ralston", "rk4"))

    def f(t, y, args):
        a, b = y
        return (jnp.sin(b[0]) * a + t, jnp.stack([a[0] * a[1], jnp.cos(t * b[0]) - b[1] ** 2]))

    y0 = (jnp.array([0.3, -1.2, 0.5]), jnp.array([0.7, 0.1]))
    t0, t1 = jnp.asarray(0.2), jnp.asarray(0.45)
    terms = diffrax.ODETerm(f)
    state = solver.init(terms, t0, t1, y0, None)
    ref, *_ = solver.step(terms, t0, t1, y0, None, state, made_jump=False)
    got = itg._erk_step(lambda t, y: f(t, y, None), t0, t1, y0, solver.tableau)
    for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-14, atol=1e-15)
