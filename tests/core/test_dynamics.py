"""Tests of rvdjax.dynamics (and of the plant's initial state from rvdjax.build).

Oracles, all written independently in float64 numpy/scipy inside this file:

* Euler's equation ``J w_dot = (J w) x w + M`` (equations.md C1) with point-mass + J2 gravity
  (equations.md C15) and the gravity-gradient torque (paper Eq. 3);
* the relative acceleration in the corrected Eq. 15 form (equations.md C4), evaluated from the
  *absolute* states of both bodies,
  ``I_c sigma_dot = ad_{xi_c}^T I_c xi_c + phi_c + phi_g + phi_d
  + I_c (ad_sigma Ad_{h^-1} xi_t - Ad_{h^-1} xi_t_dot)``;
* finite differences of ``h = C_t^-1 C_c`` and of ``sigma = xi_c - Ad_{h^-1} xi_t`` formed
  from absolute states propagated by scipy (``solve_ivp``, DOP853) and ``scipy.linalg.expm``;
* closed forms (perigee radius and speed, the 3-1-3 perifocal rotation, Rodrigues/scipy
  rotations) for ``rvdjax.build.initial_state``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from rvdjax import build, config, lie
from rvdjax import dynamics as dyn

MU, J2, RE = 3.986004418e14, 1.08263e-3, 6378137.0
N_RANDOM = 64  # one batch shape for every vmapped call of this file (one compile each)


# ----------------------------------------------------------------------------- numpy oracle


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def np_hat6(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = skew(xi[:3])
    X[:3, 3] = xi[3:]
    return X


def np_pose(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def np_ad(xi):
    """ad_xi = [[S(w), 0], [S(v), S(w)]] (equations.md conventions, rotation first)."""
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = skew(xi[:3])
    A[3:, :3] = skew(xi[3:])
    return A


def np_Ad_inv(R, p):
    """Ad_{g^-1} = [[R^T, 0], [-R^T S(p), R^T]] for g = (R, p)."""
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R.T
    A[3:, :3] = -R.T @ skew(p)
    return A


def np_gravity(r, mu=MU, j2=J2, re=RE, include_j2=True):
    """Point mass + J2 (equations.md C15: x, y use (1 - 5 z^2/r^2), z uses (3 - 5 z^2/r^2))."""
    rn = np.linalg.norm(r)
    g = -mu * r / rn**3
    if include_j2:
        c = 5.0 * r[2] ** 2 / rn**2
        g = g - 1.5 * j2 * mu * re**2 / rn**5 * r * np.array([1.0 - c, 1.0 - c, 3.0 - c])
    return g


def np_gg_torque(r_body, J, mu=MU):
    """Gravity-gradient torque (paper Eq. 3): 3 mu / |r|^5 r_b x (J r_b), body frame."""
    return 3.0 * mu / np.linalg.norm(r_body) ** 5 * np.cross(r_body, J @ r_body)


def np_euler(J, w, M):
    """Euler's equation with equations.md C1: J w_dot = (J w) x w + M."""
    return np.linalg.solve(J, np.cross(J @ w, w) + M)


def random_rotation(rng):
    return Rotation.random(random_state=rng).as_matrix()


def random_inertia(rng):
    """A physical (triangle inequality), non-diagonal inertia: Q diag(l) Q^T."""
    while True:
        lam = rng.uniform(30.0, 150.0, 3)
        if np.all(2.0 * lam < lam.sum()):
            break
    Q = random_rotation(rng)
    return Q @ np.diag(lam) @ Q.T


def random_cases(seed, n=N_RANDOM):
    """Random absolute target states, relative states, bodies and wrenches (float64)."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        rdir = rng.normal(size=3)
        r = rdir / np.linalg.norm(rdir) * rng.uniform(7.0e6, 4.0e7)
        v = rng.normal(size=3)
        v *= np.sqrt(MU / np.linalg.norm(r)) * rng.uniform(0.7, 1.3) / np.linalg.norm(v)
        cases.append(
            dict(
                r=r,
                v=v,
                Rt=random_rotation(rng),
                wt=rng.normal(size=3) * 0.03,
                Rh=random_rotation(rng),
                p=rng.normal(size=3) * 60.0,
                sigma=np.concatenate([rng.normal(size=3) * 0.03, rng.normal(size=3) * 0.5]),
                Jt=random_inertia(rng),
                mt=rng.uniform(80.0, 200.0),
                Jc=random_inertia(rng),
                mc=rng.uniform(50.0, 150.0),
                wrench_c=np.concatenate([rng.normal(size=3) * 0.05, rng.normal(size=3) * 1.0]),
                wrench_t=np.concatenate([rng.normal(size=3) * 0.05, rng.normal(size=3) * 1.0]),
            )
        )
    return cases


def np_target_twist_dot(c, include_j2=True, gravity_gradient=True):
    """(w_t_dot, xi_t_dot) of the target from Eq. 6 with equations.md C1, in numpy."""
    r, v, Rt, wt, Jt, mt = c["r"], c["v"], c["Rt"], c["wt"], c["Jt"], c["mt"]
    Mt, Ft = c["wrench_t"][:3], c["wrench_t"][3:]
    M = Mt + (np_gg_torque(Rt.T @ r, Jt) if gravity_gradient else 0.0)
    wt_dot = np_euler(Jt, wt, M)
    a = np_gravity(r, include_j2=include_j2) + Rt @ Ft / mt  # ECI acceleration
    vb = Rt.T @ v
    vb_dot = Rt.T @ a - np.cross(wt, vb)  # d/dt (R^T v) = R^T v_dot - w x R^T v
    return wt_dot, np.concatenate([wt_dot, vb_dot])


def np_sigma_dot_eq15(c, wt_dot, xit_dot, include_j2=True, gravity_gradient=True):
    """equations.md C4 (corrected Eq. 15) from the absolute states of both bodies, float64."""
    r, v, Rt, wt = c["r"], c["v"], c["Rt"], c["wt"]
    Rh, p, sigma, Jc, mc = c["Rh"], c["p"], c["sigma"], c["Jc"], c["mc"]
    xi_t = np.concatenate([wt, Rt.T @ v])
    Adi = np_Ad_inv(Rh, p)
    xi_c = sigma + Adi @ xi_t
    Rc, rc = Rt @ Rh, r + Rt @ p
    Ic = sla.block_diag(Jc, mc * np.eye(3))
    M_g = np_gg_torque(Rc.T @ rc, Jc) if gravity_gradient else np.zeros(3)
    phi_g = np.concatenate([M_g, mc * Rc.T @ np_gravity(rc, include_j2=include_j2)])
    # ad_{xi_c}^T I_c xi_c as [(J w) x w; m v x w] (the identity of equations.md, checked in
    # test_rigid_body_matrix_...): the matrix product would add m |v|^2 eps ~ 1e-6 N m of
    # rounding (v x v) to the torque at |v| ~ 1e4 m/s.
    w_c, v_c = xi_c[:3], xi_c[3:]
    coad_term = np.concatenate([np.cross(Jc @ w_c, w_c), mc * np.cross(v_c, w_c)])
    rhs = (
        coad_term
        + c["wrench_c"]  # phi_c + phi_d
        + phi_g
        + Ic @ (np_ad(sigma) @ Adi @ xi_t - Adi @ xit_dot)
    )
    # The largest single term, for a rounding-aware tolerance.
    scale = max(np.abs(coad_term).max(), np.abs(phi_g).max()) / mc
    return np.linalg.solve(Ic, rhs), scale


# ----------------------------------------------------------------------------- jax batches


def _stack(cases, key):
    return jnp.asarray(np.stack([c[key] for c in cases]), jnp.float64)


def jax_batch(cases, include_j2=True, gravity_gradient=True):
    """Batched modules, each built under ``vmap`` from its per-case fields (so that the
    runtime shape checks of the fields see one case)."""
    n = len(cases)
    full = lambda x: jnp.full((n,), x, jnp.float64)
    gravity = lambda mu, j2, re: dyn.Gravity(
        mu, j2, re, include_j2=include_j2, gravity_gradient=gravity_gradient
    )
    params = dyn.PlantParams(
        jax.vmap(gravity)(full(MU), full(J2), full(RE)),
        jax.vmap(dyn.RigidBody)(_stack(cases, "mt"), _stack(cases, "Jt")),
        jax.vmap(dyn.RigidBody)(_stack(cases, "mc"), _stack(cases, "Jc")),
    )
    target = jax.vmap(dyn.TargetState)(
        _stack(cases, "r"), _stack(cases, "v"), _stack(cases, "Rt"), _stack(cases, "wt")
    )
    rel = jax.vmap(dyn.RelativeState)(
        _stack(cases, "Rh"), _stack(cases, "p"), _stack(cases, "sigma")
    )
    return params, target, rel


target_derivatives_b = jax.jit(jax.vmap(dyn.target_derivatives))
target_derivatives_free_b = jax.jit(jax.vmap(lambda t, p: dyn.target_derivatives(t, p)))
relative_acceleration_b = jax.jit(jax.vmap(dyn.relative_acceleration))
relative_acceleration_nf_b = jax.jit(
    jax.vmap(lambda t, wd, r, p, w: dyn.relative_acceleration(t, wd, r, p, w))
)
relative_drift_b = jax.jit(jax.vmap(dyn.relative_drift))


# ----------------------------------------------------------------------------- RigidBody


def test_rigid_body_matrix_blockdiag_energy_and_coadjoint():
    rng = np.random.default_rng(0)
    J, m = random_inertia(rng), 123.4
    body = dyn.RigidBody(jnp.asarray(m), jnp.asarray(J))
    I6 = np.asarray(body.matrix())
    np.testing.assert_array_equal(I6, sla.block_diag(J, m * np.eye(3)))
    xi = rng.normal(size=6)
    # kinetic energy 1/2 xi^T I xi = 1/2 w^T J w + 1/2 m |v|^2
    e = 0.5 * xi @ I6 @ xi
    np.testing.assert_allclose(e, 0.5 * xi[:3] @ J @ xi[:3] + 0.5 * m * xi[3:] @ xi[3:], rtol=1e-14)
    # equations.md conventions: ad_xi^T I xi = [(J w) x w; m v x w]
    w, v = xi[:3], xi[3:]
    lhs = np.asarray(lie.coad(jnp.asarray(xi))) @ I6 @ xi
    np.testing.assert_allclose(
        lhs, np.concatenate([np.cross(J @ w, w), m * np.cross(v, w)]), rtol=1e-13, atol=1e-13
    )
    # dtype is preserved
    b32 = dyn.RigidBody(jnp.asarray(m, jnp.float32), jnp.asarray(J, jnp.float32))
    assert b32.matrix().dtype == jnp.float32
    # scaled(): model mismatch multiplies mass and inertia
    s = body.scaled(2.0, 0.5)
    np.testing.assert_allclose(np.asarray(s.mass), 2.0 * m)
    np.testing.assert_allclose(np.asarray(s.inertia), 0.5 * J)


# ----------------------------------------------------------------------------- target


@pytest.mark.parametrize(
    "include_j2,gravity_gradient", [(True, True), (False, True), (True, False)]
)
def test_target_derivatives_match_numpy_euler(include_j2, gravity_gradient):
    cases = random_cases(1)
    params, target, _ = jax_batch(cases, include_j2, gravity_gradient)
    wrench = _stack(cases, "wrench_t")
    r_dot, v_dot, w_dot = map(np.asarray, target_derivatives_b(target, params, wrench))
    r_dot0, v_dot0, w_dot0 = map(np.asarray, target_derivatives_free_b(target, params))
    for k, c in enumerate(cases):
        wt_dot, xit_dot = np_target_twist_dot(c, include_j2, gravity_gradient)
        np.testing.assert_array_equal(r_dot[k], c["v"])
        a = np_gravity(c["r"], include_j2=include_j2) + c["Rt"] @ c["wrench_t"][3:] / c["mt"]
        np.testing.assert_allclose(v_dot[k], a, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(w_dot[k], wt_dot, rtol=1e-11, atol=1e-17)
        # no wrench: gravity alone
        c0 = dict(c, wrench_t=np.zeros(6))
        wt_dot0, _ = np_target_twist_dot(c0, include_j2, gravity_gradient)
        np.testing.assert_allclose(
            v_dot0[k], np_gravity(c["r"], include_j2=include_j2), rtol=1e-13, atol=1e-16
        )
        np.testing.assert_allclose(w_dot0[k], wt_dot0, rtol=1e-11, atol=1e-17)
    if not gravity_gradient:  # torque-free: Euler's equation alone
        c = cases[0]
        np.testing.assert_allclose(
            w_dot0[0], np_euler(c["Jt"], c["wt"], np.zeros(3)), rtol=1e-12, atol=1e-18
        )


def test_target_twist():
    c = random_cases(2, n=1)[0]
    t = dyn.TargetState(*(jnp.asarray(c[k]) for k in ("r", "v", "Rt", "wt")))
    np.testing.assert_allclose(
        np.asarray(t.twist()), np.concatenate([c["wt"], c["Rt"].T @ c["v"]]), rtol=1e-14
    )


# ----------------------------------------------------------------------------- relative


@pytest.mark.parametrize("with_target_force", [True, False])
def test_relative_acceleration_matches_eq15_form(with_target_force):
    """Cancellation-free form == corrected Eq. 15 (equations.md C4), absolute states, float64."""
    cases = random_cases(3)
    if not with_target_force:
        cases = [dict(c, wrench_t=np.concatenate([c["wrench_t"][:3], np.zeros(3)])) for c in cases]
    params, target, rel = jax_batch(cases)
    wt_dots = [np_target_twist_dot(c) for c in cases]
    wdot = jnp.asarray(np.stack([w for w, _ in wt_dots]))
    wc = _stack(cases, "wrench_c")
    if with_target_force:
        got = np.asarray(
            relative_acceleration_b(target, wdot, rel, params, wc, _stack(cases, "wrench_t")[:, 3:])
        )
    else:
        got = np.asarray(relative_acceleration_nf_b(target, wdot, rel, params, wc))
    worst_w, worst_v = 0.0, 0.0
    for k, c in enumerate(cases):
        ref, scale = np_sigma_dot_eq15(c, *wt_dots[k])
        # the Eq. 15 form (C4) cancels terms of size ``scale`` (~10 m/s^2) down to ~1e-2 m/s^2:
        # its own float64 rounding is ~ a few eps * scale.
        err = np.abs(got[k] - ref)
        worst_w = max(worst_w, err[:3].max())
        worst_v = max(worst_v, err[3:].max() / scale)
        np.testing.assert_allclose(got[k, :3], ref[:3], rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(
            got[k, 3:], ref[3:], rtol=0, atol=50 * np.finfo(float).eps * scale
        )
    print(f"equations.md C4 vs library: rot {worst_w:.2e} rad/s^2, trans {worst_v:.2e} x scale")
    assert worst_w < 1e-13 and worst_v < 50 * np.finfo(float).eps


def test_relative_drift_is_acceleration_without_wrench():
    cases = random_cases(4)
    params, target, rel = jax_batch(cases)
    got = np.asarray(relative_drift_b(target, rel, params))
    for k, c in enumerate(cases):
        c0 = dict(c, wrench_c=np.zeros(6), wrench_t=np.zeros(6))
        ref, scale = np_sigma_dot_eq15(c0, *np_target_twist_dot(c0))
        np.testing.assert_allclose(got[k, :3], ref[:3], rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(
            got[k, 3:], ref[3:], rtol=0, atol=50 * np.finfo(float).eps * scale
        )


def test_h_kinematics_finite_difference():
    """d/dt h = h hat(sigma) for h = C_t^-1 C_c, sigma = xi_c - Ad_{h^-1} xi_t (equations.md C2-C3).

    The bodies move with constant body twists, C(t) = C(0) exp(t hat(xi)), so
    h(t) = exp(-t hat(xi_t)) h(0) exp(t hat(xi_c)) exactly (scipy expm; this avoids the
    rounding of 1e7 m ECI positions). ``Ad_{h^-1}`` is the library's ``lie.Ad_inv``.
    """
    eps = 1e-3
    worst = np.zeros(2)
    for c in random_cases(5, n=8):
        xi_t = np.concatenate([c["wt"], c["Rt"].T @ c["v"]])  # ~1e4 m/s
        h = np_pose(c["Rh"], c["p"])
        sigma = np.asarray(c["sigma"])
        xi_c = sigma + np.asarray(lie.Ad_inv(jnp.asarray(h))) @ xi_t
        np.testing.assert_allclose(
            xi_c, sigma + np_Ad_inv(c["Rh"], c["p"]) @ xi_t, rtol=1e-14, atol=1e-11
        )

        def h_at(t, h=h, xi_t=xi_t, xi_c=xi_c):
            return sla.expm(-t * np_hat6(xi_t)) @ h @ sla.expm(t * np_hat6(xi_c))

        # Richardson-extrapolated central difference, O(eps^4)
        d1 = (h_at(eps) - h_at(-eps)) / (2 * eps)
        d2 = (h_at(2 * eps) - h_at(-2 * eps)) / (4 * eps)
        h_dot = (4 * d1 - d2) / 3
        expect = h @ np_hat6(sigma)
        err = np.abs(h_dot - expect)
        worst = np.maximum(worst, [err[:3, :3].max(), err[:3, 3].max()])
        # translation: ~10 m increments of exp(t hat(xi_t)) cancel, rounding ~1e-15 m / 2e-3 s
        np.testing.assert_allclose(h_dot[:3, :3], expect[:3, :3], rtol=0, atol=1e-11)
        np.testing.assert_allclose(h_dot[:3, 3], expect[:3, 3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(h_dot[3], 0.0, atol=1e-11)


# Absolute rigid-body dynamics of target + chaser (ECI r, v; R body->ECI; w body), numpy.
def _abs_rhs(_, y, Jt, mt, Jc, mc, wrench_t, wrench_c):
    out = np.empty_like(y)
    for i, (J, m, wr) in enumerate(((Jt, mt, wrench_t), (Jc, mc, wrench_c))):
        s = y[18 * i : 18 * (i + 1)]
        r, v, R, w = s[:3], s[3:6], s[6:15].reshape(3, 3), s[15:18]
        o = out[18 * i : 18 * (i + 1)]
        o[:3] = v
        o[3:6] = np_gravity(r) + R @ wr[3:] / m
        o[6:15] = (R @ skew(w)).ravel()
        o[15:18] = np_euler(J, w, np_gg_torque(R.T @ r, J) + wr[:3])
    return out


def test_sigma_dot_finite_difference_of_absolute_motion():
    """sigma_dot of the library == d/dt of sigma formed from absolute states (scipy DOP853).

    A second, independent oracle of ``relative_acceleration``: no equations.md C4 algebra, only the
    absolute equations of motion of each body and the definitions of h and sigma.
    """
    cases = random_cases(6, n=N_RANDOM)
    params, target, rel = jax_batch(cases)
    wdot = jnp.asarray(np.stack([np_target_twist_dot(c)[0] for c in cases]))
    got = np.asarray(
        relative_acceleration_b(
            target, wdot, rel, params, _stack(cases, "wrench_c"), _stack(cases, "wrench_t")[:, 3:]
        )
    )
    eps = 0.1
    worst = np.zeros(2)
    for k, c in enumerate(cases[:6]):
        Rc = c["Rt"] @ c["Rh"]
        xi_c = c["sigma"] + np_Ad_inv(c["Rh"], c["p"]) @ np.concatenate(
            [c["wt"], c["Rt"].T @ c["v"]]
        )
        y0 = np.concatenate(
            [c["r"], c["v"], c["Rt"].ravel(), c["wt"],
             c["r"] + c["Rt"] @ c["p"], Rc @ xi_c[3:], Rc.ravel(), xi_c[:3]]
        )  # fmt: skip
        args = (c["Jt"], c["mt"], c["Jc"], c["mc"], c["wrench_t"], c["wrench_c"])

        def sigma_at(t, y0=y0, args=args):
            if t == 0:
                y = y0
            else:
                sol = solve_ivp(_abs_rhs, (0, t), y0, "DOP853", args=args, rtol=1e-13, atol=1e-15)
                y = sol.y[:, -1]
            r, v, Rt, wt = y[:3], y[3:6], y[6:15].reshape(3, 3), y[15:18]
            rc, vc, Rc, wc = y[18:21], y[21:24], y[24:33].reshape(3, 3), y[33:36]
            Rh, p = Rt.T @ Rc, Rt.T @ (rc - r)
            xi_t = np.concatenate([wt, Rt.T @ v])
            return np.concatenate([wc, Rc.T @ vc]) - np_Ad_inv(Rh, p) @ xi_t

        # r_c rounded at |r| ~ 1e7 m (ulp ~ 2e-9 m) enters sigma_v through w_t x p: ~1e-10 m/s
        np.testing.assert_allclose(sigma_at(0.0), c["sigma"], rtol=0, atol=1e-10)
        d1 = (sigma_at(eps) - sigma_at(-eps)) / (2 * eps)
        d2 = (sigma_at(2 * eps) - sigma_at(-2 * eps)) / (4 * eps)
        fd = (4 * d1 - d2) / 3
        # that rounding, differenced over 0.2 s, bounds the FD accuracy of sigma_v_dot
        np.testing.assert_allclose(got[k, :3], fd[:3], rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(got[k, 3:], fd[3:], rtol=0, atol=1e-8)
        worst = np.maximum(
            worst, [np.abs(got[k, :3] - fd[:3]).max(), np.abs(got[k, 3:] - fd[3:]).max()]
        )
    print(
        f"sigma_dot vs FD of absolute motion: max err rot {worst[0]:.2e} rad/s^2, "
        f"trans {worst[1]:.2e} m/s^2"
    )


# ----------------------------------------------------------------------------- errors, ports


error_twist_b = jax.jit(jax.vmap(dyn.error_twist, in_axes=(0, None)))
configuration_error_b = jax.jit(jax.vmap(dyn.configuration_error, in_axes=(0, None)))
port_error_b = jax.jit(jax.vmap(dyn.port_error, in_axes=(0, None, None)))


def test_error_twist_identities_and_port_error():
    """error_twist(h = D) = 0 and error_twist(h = D exp(x)) = x (|beta| < pi, scipy expm);
    configuration_error = D^-1 h; port_error = h c - t (homogeneous), 0 at h = D."""
    scn = config.Scenario.paper()
    D = build.desired_pose(scn)
    Dn = np.asarray(D)
    tp = jnp.asarray(scn.docking.target_port, jnp.float64)
    cp = jnp.asarray(scn.docking.chaser_port, jnp.float64)
    rng = np.random.default_rng(7)
    xs = np.concatenate(
        [rng.normal(size=(N_RANDOM, 3)), rng.normal(size=(N_RANDOM, 6 - 3)) * 30.0], 1
    )
    xs[:, :3] *= rng.uniform(0.0, 3.0, (N_RANDOM, 1)) / np.linalg.norm(
        xs[:, :3], axis=1, keepdims=True
    )
    xs[0] = 0.0  # h = D exactly
    xs[1, :3] = 0.0  # pure translation
    hs = np.stack([Dn @ sla.expm(np_hat6(x)) for x in xs])
    np.testing.assert_array_equal(hs[0], Dn)
    rel = jax.vmap(
        dyn.RelativeState
    )(  # batched
        jnp.asarray(hs[:, :3, :3]), jnp.asarray(hs[:, :3, 3]), jnp.zeros((N_RANDOM, 6))
    )
    rho = np.asarray(error_twist_b(rel, D))
    np.testing.assert_allclose(rho[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(rho, xs, rtol=1e-9, atol=1e-11)
    RE, pE = map(np.asarray, configuration_error_b(rel, D))
    E = np.linalg.solve(Dn, hs)
    np.testing.assert_allclose(RE, E[:, :3, :3], atol=1e-13)
    np.testing.assert_allclose(pE, E[:, :3, 3], atol=1e-11)
    # the chaser's port in the target frame (homogeneous point h c), minus the target's
    pe = np.asarray(port_error_b(rel, tp, cp))
    c_t = (hs @ np.append(np.asarray(cp), 1.0))[:, :3]
    np.testing.assert_allclose(pe, c_t - np.asarray(tp), atol=1e-11)
    np.testing.assert_allclose(pe[0], 0.0, atol=1e-15)  # docked: the ports coincide
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda r: r.pose())(rel)), hs, atol=1e-15)


def test_chaser_position_eci_offset():
    for c in random_cases(8, n=4):
        t = dyn.TargetState(*(jnp.asarray(c[k]) for k in ("r", "v", "Rt", "wt")))
        rel = dyn.RelativeState(jnp.asarray(c["Rh"]), jnp.asarray(c["p"]), jnp.zeros(6))
        rc = np_pose(c["Rt"], c["r"]) @ np_pose(c["Rh"], c["p"])  # C_c = C_t h
        # r_c - r_t formed in float64 at |r| < 4e7 m: rounding < 1e-8 m
        np.testing.assert_allclose(
            np.asarray(dyn.chaser_position_eci_offset(t, rel)), rc[:3, 3] - c["r"], atol=2e-8
        )


# ----------------------------------------------------------------------------- build


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_initial_state_from_scenario(dtype):
    scn = config.Scenario.paper()
    x = build.initial_state(scn, dtype)
    assert all(leaf.dtype == dtype for leaf in jax.tree.leaves(x))
    tol = 1e-14 if dtype == jnp.float64 else 3e-7
    Rh = np.asarray(x.rel.R, np.float64)
    Rt = np.asarray(x.target.R, np.float64)
    for R in (Rh, Rt):
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=4 * tol)
        assert abs(np.linalg.det(R) - 1.0) < 4 * tol
    ini = scn.initial
    np.testing.assert_allclose(np.asarray(x.rel.p, np.float64), ini.position, rtol=tol)
    # sigma_v = R_h^T initial.velocity, sigma_w = initial.omega_rel
    sig = np.asarray(x.rel.sigma, np.float64)
    np.testing.assert_allclose(Rh @ sig[3:], ini.velocity, rtol=0, atol=10 * tol)
    np.testing.assert_allclose(sig[:3], ini.omega_rel, rtol=tol)
    # R_h = R_D exp(phi_0), R_t from the rotation vector (scipy)
    RD = Rotation.from_rotvec(np.deg2rad(scn.docking.rotation_rotvec_deg)).as_matrix()
    Rh_ref = RD @ Rotation.from_rotvec(np.deg2rad(ini.attitude_error_rotvec_deg)).as_matrix()
    np.testing.assert_allclose(Rh, Rh_ref, atol=4 * tol)
    np.testing.assert_allclose(
        Rt,
        Rotation.from_rotvec(np.deg2rad(scn.target.attitude_rotvec_deg)).as_matrix(),
        atol=4 * tol,
    )
    np.testing.assert_allclose(np.asarray(x.target.omega, np.float64), scn.target.omega, rtol=tol)


@pytest.mark.parametrize("nu_deg", [0.0, 100.0, 250.0])
def test_initial_target_orbit_matches_elements(nu_deg):
    """The target's ECI state from the [orbit] elements: at the default nu = 0 (perigee)
    |r| = a(1-e), r . v = 0 and the vis-viva speed; in general r = p / (1 + e cos nu) along
    cos(nu) P + sin(nu) Q with (P, Q) the first columns of the 3-1-3 (RAAN, i, argp)
    rotation (scipy), specific energy -mu/(2a), |r x v| = sqrt(mu p)."""
    scn = config.Scenario.paper()
    if nu_deg:
        scn = scn.with_overrides([f"orbit.nu_deg={nu_deg}"])
    o, mu = scn.orbit, scn.earth.mu
    x = build.initial_state(scn)
    r, v = np.asarray(x.target.r), np.asarray(x.target.v)
    Q = Rotation.from_euler("ZXZ", np.deg2rad([o.raan_deg, o.i_deg, o.argp_deg])).as_matrix()
    nu = np.deg2rad(nu_deg)
    p = o.a * (1.0 - o.e**2)
    rn = p / (1.0 + o.e * np.cos(nu))
    np.testing.assert_allclose(np.linalg.norm(r), rn, rtol=1e-14)
    np.testing.assert_allclose(r, rn * (np.cos(nu) * Q[:, 0] + np.sin(nu) * Q[:, 1]), atol=1e-7)
    energy = 0.5 * v @ v - mu / np.linalg.norm(r)
    np.testing.assert_allclose(energy, -mu / (2 * o.a), rtol=1e-13)
    h = np.cross(r, v)
    np.testing.assert_allclose(np.linalg.norm(h), np.sqrt(mu * p), rtol=1e-14)
    np.testing.assert_allclose(h / np.linalg.norm(h), Q[:, 2], atol=1e-14)  # orbit normal
    if nu_deg == 0.0:  # perigee
        np.testing.assert_allclose(np.linalg.norm(r), o.a * (1.0 - o.e), rtol=1e-14)
        vp = np.sqrt(mu / o.a * (1.0 + o.e) / (1.0 - o.e))
        np.testing.assert_allclose(np.linalg.norm(v), vp, rtol=1e-14)
        assert abs(r @ v) < 1e-13 * np.linalg.norm(r) * np.linalg.norm(v)
        np.testing.assert_allclose(v, vp * Q[:, 1], atol=1e-10)


def test_inverse_3x3_matches_numpy():
    """The adjugate inverse used for the Euler equations equals numpy's inverse (float64
    and float32) on random symmetric positive definite tensors, batched."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(64, 3, 3))
    J = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    ref = np.linalg.inv(J)
    np.testing.assert_allclose(dyn.inverse_3x3(jnp.asarray(J)), ref, rtol=1e-10, atol=1e-12)
    cond = np.linalg.cond(J)
    got32 = np.asarray(dyn.inverse_3x3(jnp.asarray(J, jnp.float32)), float)
    err = np.abs(got32 - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    assert np.all(err < 20 * cond * np.finfo(np.float32).eps)
