"""Tests of rvdjax.lie against independent oracles (scipy expm/logm, finite differences,
the defining identities of Ad, ad and the Jacobians)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rvdjax import lie

DTYPES = [jnp.float32, jnp.float64]
TOL = {jnp.float32: 1e-5, jnp.float64: 1e-12}


def random_twists(n, rng, theta_max=np.pi - 1e-3, scale=3.0):
    """Twists with |omega| uniform in [0, theta_max] (a few exactly at 0) and v ~ scale N(0,1)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = rng.uniform(0, theta_max, size=n)
    theta[:5] = [0.0, 1e-9, 1e-6, 1e-3, theta_max]
    return np.concatenate([theta[:, None] * axis, scale * rng.normal(size=(n, 3))], axis=1)


def np_hat(xi):
    w, v = xi[:3], xi[3:]
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = v
    return X


def np_vee(X):
    return np.array([X[2, 1], X[0, 2], X[1, 0], X[0, 3], X[1, 3], X[2, 3]])


# Module-level jitted, vmapped functions: one compile per dtype for the whole file.
exp_b = jax.jit(jax.vmap(lie.exp))
log_b = jax.jit(jax.vmap(lie.log))


# ----------------------------------------------------------------------------- oracles


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp_log_match_scipy(dtype):
    rng = np.random.default_rng(1)
    xis = random_twists(256, rng)
    T = np.asarray(exp_b(jnp.asarray(xis, dtype)), dtype=np.float64)
    assert T.dtype == np.float64 and exp_b(jnp.asarray(xis, dtype)).dtype == dtype
    xi_back = np.asarray(log_b(jnp.asarray([sla.expm(np_hat(x)) for x in xis], dtype)))
    err_exp, err_log = 0.0, 0.0
    for xi, Tj, xb in zip(xis, T, xi_back, strict=True):
        Te = sla.expm(np_hat(xi))
        scale = max(1.0, np.abs(Te).max())
        err_exp = max(err_exp, np.abs(Tj - Te).max() / scale)
        xl = np_vee(np.real(sla.logm(Te)))
        err_log = max(err_log, np.abs(xb - xl).max() / max(1.0, np.abs(xl).max()))
    assert err_exp <= TOL[dtype], err_exp
    assert err_log <= TOL[dtype], err_log


def test_log_exp_round_trip_and_near_pi():
    rng = np.random.default_rng(2)
    xis = random_twists(200, rng)
    back = np.asarray(log_b(exp_b(jnp.asarray(xis))))
    assert np.abs(back - xis).max() / max(1.0, np.abs(xis).max()) < 1e-12
    # Near and at pi: the angle is recovered and exp(log(T)) = T (the sign of the axis at
    # exactly pi is a convention).
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = np.concatenate([np.full(25, np.pi - 1e-6), np.full(25, np.pi)])
    xis = np.concatenate([theta[:, None] * axis, rng.normal(size=(50, 3))], axis=1)
    Ts = exp_b(jnp.asarray(xis))
    back = log_b(Ts)
    np.testing.assert_allclose(np.linalg.norm(back[:, :3], axis=1), theta, atol=1e-9)
    np.testing.assert_allclose(exp_b(back), Ts, atol=1e-9)
    np.testing.assert_allclose(back[:25], xis[:25], atol=1e-7)


def test_so3_log_matches_scipy_logm_all_regimes():
    rng = np.random.default_rng(3)
    thetas = np.concatenate(
        [
            [0.0, 1e-9, 1e-4, 0.05],
            rng.uniform(0, np.pi - 1e-3, 60),
            [np.pi / 2, 2.0, 2.2, 2.5, 3.0, np.pi - 1e-3],
        ]
    )
    axis = rng.normal(size=(len(thetas), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    phis = thetas[:, None] * axis
    Rs = np.array([sla.expm(np_hat(np.r_[p, 0, 0, 0])[:3, :3]) for p in phis])
    got = np.asarray(jax.vmap(lie.so3_log)(jnp.asarray(Rs)))
    for R, g in zip(Rs, got, strict=True):
        L = np.real(sla.logm(R))
        np.testing.assert_allclose(g, [L[2, 1], L[0, 2], L[1, 0]], atol=1e-12)


# ---------------------------------------------------------------------------- identities


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(4)
    xi = random_twists(64, rng)
    eta = random_twists(64, rng)
    T = np.asarray(exp_b(jnp.asarray(random_twists(64, rng))))
    return xi, eta, T


def test_Ad_identity(samples):
    xi, _, T = samples
    lhs = jnp.einsum("nij,nj->ni", lie.Ad(T), xi)
    rhs = lie.vee(T @ lie.hat(xi) @ np.linalg.inv(T))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    np.testing.assert_allclose(lie.Ad_inv(T), np.linalg.inv(np.asarray(lie.Ad(T))), atol=1e-12)
    np.testing.assert_allclose(lie.inverse(T), np.linalg.inv(T), atol=1e-12)


def test_ad_is_the_bracket(samples):
    xi, eta, _ = samples
    X, Y = lie.hat(xi), lie.hat(eta)
    np.testing.assert_allclose(
        jnp.einsum("nij,nj->ni", lie.ad(xi), eta), lie.vee(X @ Y - Y @ X), atol=1e-12
    )


def test_ad_is_derivative_of_Ad():
    rng = np.random.default_rng(5)
    xi = random_twists(8, rng)
    h = 1e-6
    for x in xi:
        fd = (lie.Ad(lie.exp(h * x)) - lie.Ad(lie.exp(-h * x))) / (2 * h)
        np.testing.assert_allclose(fd, lie.ad(x), atol=1e-8)


def test_coad_identity(samples):
    xi, _, _ = samples
    rng = np.random.default_rng(6)
    A = rng.normal(size=(3, 3))
    J = A @ A.T + 3 * np.eye(3)
    m = 7.5
    II = sla.block_diag(J, m * np.eye(3))
    w, v = xi[:, :3], xi[:, 3:]
    lhs = jnp.einsum("nij,jk,nk->ni", lie.coad(xi), II, xi)
    rhs = np.concatenate([np.cross(w @ J.T, w), m * np.cross(v, w)], axis=1)
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)


def test_jacobian_identities(samples):
    xi, _, _ = samples
    Jl, Jr = lie.left_jacobian(xi), lie.right_jacobian(xi)
    np.testing.assert_allclose(Jl, lie.Ad(lie.exp(xi)) @ Jr, atol=1e-12)
    eye = np.broadcast_to(np.eye(6), Jl.shape)
    np.testing.assert_allclose(lie.right_jacobian_inv(xi) @ Jr, eye, atol=1e-11)
    np.testing.assert_allclose(lie.left_jacobian_inv(xi) @ Jl, eye, atol=1e-11)
    w = xi[:, :3]
    e3 = np.broadcast_to(np.eye(3), (len(w), 3, 3))
    np.testing.assert_allclose(
        lie.so3_left_jacobian_inv(w) @ lie.so3_left_jacobian(w), e3, atol=1e-12
    )
    np.testing.assert_allclose(
        lie.so3_right_jacobian_inv(w) @ lie.so3_right_jacobian(w), e3, atol=1e-12
    )
    # SO(3) blocks of the SE(3) Jacobians.
    np.testing.assert_allclose(Jl[:, :3, :3], lie.so3_left_jacobian(w), atol=1e-14)


def test_left_jacobian_by_finite_differences():
    """exp(xi + h e_k) exp(xi)^-1 = exp(h J_l e_k + O(h^2)): the columns of J_l, also the
    coupling block Q, from central differences of expm (an independent oracle)."""
    rng = np.random.default_rng(7)
    h = 1e-6
    for xi in random_twists(6, rng):
        T0inv = np.linalg.inv(sla.expm(np_hat(xi)))
        cols = []
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            Tp = sla.expm(np_hat(xi + e)) @ T0inv
            Tm = sla.expm(np_hat(xi - e)) @ T0inv
            cols.append(np_vee((Tp - Tm) / (2 * h)))
        np.testing.assert_allclose(lie.left_jacobian(xi), np.array(cols).T, atol=1e-8)


def test_G_is_the_log_derivative():
    """d/dt log(exp(rho) exp(t sigma)) at t = 0 equals right_jacobian_inv(rho) sigma."""
    rng = np.random.default_rng(8)
    h = 1e-5
    for rho, sigma in zip(random_twists(20, rng), random_twists(20, rng), strict=True):
        E = sla.expm(np_hat(rho))
        fp = np.asarray(lie.log(E @ sla.expm(h * np_hat(sigma))))
        fm = np.asarray(lie.log(E @ sla.expm(-h * np_hat(sigma))))
        fd = (fp - fm) / (2 * h)
        ana = np.asarray(lie.right_jacobian_inv(rho) @ sigma)
        assert np.linalg.norm(fd - ana) <= 1e-7 * np.linalg.norm(ana)


# ------------------------------------------------------------------------ gradient safety

SCALAR_FNS = {
    "so3_exp": (3, lambda x: lie.so3_exp(x)),
    "so3_log": (3, lambda x: lie.so3_log(lie.so3_exp(x))),
    "so3_left_jacobian": (3, lie.so3_left_jacobian),
    "so3_left_jacobian_inv": (3, lie.so3_left_jacobian_inv),
    "so3_right_jacobian": (3, lie.so3_right_jacobian),
    "so3_right_jacobian_inv": (3, lie.so3_right_jacobian_inv),
    "exp": (6, lie.exp),
    "log": (6, lambda x: lie.log(lie.exp(x))),
    "Ad": (6, lambda x: lie.Ad(lie.exp(x))),
    "Ad_inv": (6, lambda x: lie.Ad_inv(lie.exp(x))),
    "inverse": (6, lambda x: lie.inverse(lie.exp(x))),
    "ad": (6, lie.ad),
    "coad": (6, lie.coad),
    "left_jacobian": (6, lie.left_jacobian),
    "left_jacobian_inv": (6, lie.left_jacobian_inv),
    "right_jacobian": (6, lie.right_jacobian),
    "right_jacobian_inv": (6, lie.right_jacobian_inv),
}


def np_S(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def np_ad(xi):
    """``ad_xi = [[S(w), 0], [S(v), S(w)]]`` (equations.md, Conventions)."""
    Sw, Sv = np_S(xi[:3]), np_S(xi[3:])
    return np.block([[Sw, np.zeros((3, 3))], [Sv, Sw]])


def np_phi1(A):
    """``sum_k A^k / (k + 1)! = int_0^1 expm(s A) ds``: the top right block of
    ``expm([[A, I], [0, 0]])``; the left Jacobian of exp is ``phi1(ad_xi)`` (of so(3):
    ``phi1(S(w))``), the right one ``phi1(-ad_xi)``."""
    n = A.shape[0]
    return sla.expm(np.block([[A, np.eye(n)], [np.zeros((n, n)), np.zeros((n, n))]]))[:n, n:]


#: Independent values of every function of SCALAR_FNS (scipy's expm, the series of the
#: Jacobians, the tables of equations.md); the two round trips are the identity (|w| < pi).
ORACLES = {
    "so3_exp": lambda x: sla.expm(np_S(x)),
    "so3_log": lambda x: x,
    "so3_left_jacobian": lambda x: np_phi1(np_S(x)),
    "so3_left_jacobian_inv": lambda x: np.linalg.inv(np_phi1(np_S(x))),
    "so3_right_jacobian": lambda x: np_phi1(-np_S(x)),
    "so3_right_jacobian_inv": lambda x: np.linalg.inv(np_phi1(-np_S(x))),
    "exp": lambda x: sla.expm(np_hat(x)),
    "log": lambda x: x,
    "Ad": lambda x: sla.expm(np_ad(x)),
    "Ad_inv": lambda x: sla.expm(-np_ad(x)),
    "inverse": lambda x: sla.expm(-np_hat(x)),
    "ad": np_ad,
    "coad": lambda x: np_ad(x).T,
    "left_jacobian": lambda x: np_phi1(np_ad(x)),
    "left_jacobian_inv": lambda x: np.linalg.inv(np_phi1(np_ad(x))),
    "right_jacobian": lambda x: np_phi1(-np_ad(x)),
    "right_jacobian_inv": lambda x: np.linalg.inv(np_phi1(-np_ad(x))),
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", sorted(SCALAR_FNS))
def test_values_and_gradients_at_singular_points_match_the_oracles(name, dtype):
    """At |w| = 0, 1e-8 and pi - 1e-6 (where the closed forms divide by 0 or lose their
    digits): values against :data:`ORACLES`, and the gradient of ``sum(f W)`` (and its
    forward-mode Jacobian) against central differences of the oracle (h = 1e-5; the round
    trips: their exact gradient ``W``)."""
    n, fn = SCALAR_FNS[name]
    axis = np.array([0.48, -0.6, 0.64])
    pts = []
    for th in [0.0, 1e-8, np.pi - 1e-6]:
        x = np.zeros(n)
        x[:3] = th * axis
        if n == 6:
            x[3:] = [0.3, -1.2, 2.0]
        pts.append(x)
    X = jnp.asarray(np.array(pts), dtype)
    W = np.random.default_rng(0).normal(size=ORACLES[name](pts[0]).shape)

    @jax.jit
    def all_derivatives(X, W):
        return (
            jax.vmap(fn)(X),
            jax.vmap(jax.grad(lambda x: jnp.sum(fn(x) * W)))(X),
            jax.vmap(jax.jacfwd(fn))(X),
        )

    vals, grads, jacs = all_derivatives(X, jnp.asarray(W, dtype))
    assert vals.dtype == dtype and grads.dtype == dtype
    # float32: rounding of the inputs (|x| ~ 3, ulp 2.4e-7) through derivatives of O(10)
    tol = 1e-12 if dtype == jnp.float64 else 2e-5
    h = 1e-5
    for x, v, g, J in zip(pts, vals, grads, jacs, strict=True):
        want = ORACLES[name](x)
        scale = max(1.0, np.abs(want).max())
        np.testing.assert_allclose(v, want, rtol=0, atol=tol * scale, err_msg=name)
        if name in ("so3_log", "log"):
            fd_J = np.eye(n)  # d/dx log(exp(x)) = I
        else:
            cols = [(ORACLES[name](x + h * e) - ORACLES[name](x - h * e)) / (2 * h)
                    for e in np.eye(n)]  # fmt: skip
            fd_J = np.stack(cols, axis=-1)  # [..., n]
        fd_g = np.tensordot(W, fd_J, axes=W.ndim)
        gscale = max(1.0, np.abs(fd_J).max())
        gtol = 1e-8 if dtype == jnp.float64 else 1e-3
        np.testing.assert_allclose(J, fd_J, rtol=0, atol=gtol * gscale, err_msg=name)
        np.testing.assert_allclose(g, fd_g, rtol=0, atol=gtol * gscale * np.abs(W).sum(),
                                   err_msg=name)  # fmt: skip


def test_grad_matches_finite_differences():
    """jax.grad of a scalar of every function matches central differences away from 0, pi."""
    rng = np.random.default_rng(9)
    h = 1e-6
    for name, (n, fn) in SCALAR_FNS.items():
        x = rng.normal(size=n) * 0.7
        W = rng.normal(size=np.shape(fn(jnp.asarray(x))))

        f = jax.jit(lambda z, fn=fn, W=W: jnp.sum(fn(z) * W))
        g = np.asarray(jax.jit(jax.grad(f))(jnp.asarray(x)))
        # All 2n perturbed points in one vmapped call.
        pts = jnp.asarray(np.concatenate([x + h * np.eye(n), x - h * np.eye(n)]))
        fv = np.asarray(jax.vmap(f)(pts))
        fd = (fv[:n] - fv[n:]) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7, err_msg=name)


def test_grad_near_zero_matches_limit():
    """At theta = 0 the gradient of the log/exp round trip is the identity (not just finite)."""
    X0 = jnp.asarray([np.zeros(6), np.r_[1e-8, 0, 0, 1.0, 2.0, 3.0]])
    for jac in (jax.jacfwd, jax.jacrev):
        J = jax.jit(jax.vmap(jac(_round_trip)))(X0)
        np.testing.assert_allclose(J, np.broadcast_to(np.eye(6), (2, 6, 6)), atol=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_series_branch_accuracy_near_switch(dtype):
    """Across the series/closed-form switch the Jacobians agree with the float64 closed
    form evaluated in extended care (scipy expm based finite differences are too coarse
    here, so compare J_l^-1 J_l = I and J_l against mpmath-free float64 references)."""
    thetas = np.geomspace(1e-4, 1.5, 40)
    axis = np.array([0.36, 0.48, 0.8])
    xi = np.concatenate([thetas[:, None] * axis, np.tile([0.5, -1.0, 2.0], (40, 1))], axis=1)
    Jl = lie.left_jacobian(jnp.asarray(xi, dtype))
    Jli = lie.left_jacobian_inv(jnp.asarray(xi, dtype))
    err = np.abs(np.asarray(Jli @ Jl, np.float64) - np.eye(6)).max()
    assert err < (2e-6 if dtype == jnp.float32 else 1e-14), err
    # float64 reference from 1e-1-step-free evaluation: Q via finite differences of expm.
    ref = []
    for x in xi[::8]:
        h = 1e-7
        T0inv = np.linalg.inv(sla.expm(np_hat(x)))
        cols = [
            np_vee((sla.expm(np_hat(x + h * e)) - sla.expm(np_hat(x - h * e))) @ T0inv / (2 * h))
            for e in np.eye(6)
        ]
        ref.append(np.array(cols).T)
    np.testing.assert_allclose(
        np.asarray(Jl, np.float64)[::8], np.array(ref), atol=5e-6 if dtype == jnp.float32 else 1e-8
    )


# ------------------------------------------------------------------ batching and shapes


def test_batch_axes_and_vmap_agree():
    rng = np.random.default_rng(10)
    xi = random_twists(12, rng).reshape(3, 4, 6)
    for fn in (lie.exp, lie.left_jacobian, lie.right_jacobian_inv, lie.ad):
        batched = jax.jit(fn)(jnp.asarray(xi))
        mapped = jax.jit(jax.vmap(jax.vmap(fn)))(jnp.asarray(xi))
        np.testing.assert_allclose(batched, mapped, atol=1e-14)
    T = exp_b(jnp.asarray(xi.reshape(12, 6))).reshape(3, 4, 4, 4)
    assert lie.log(T).shape == (3, 4, 6) and lie.Ad(T).shape == (3, 4, 6, 6)


@pytest.mark.parametrize(
    "fn,arg,expected",
    [
        (lie.exp, np.zeros(5), r"\[\.\.\., 6\]"),
        (lie.hat, np.zeros((2, 3)), r"\[\.\.\., 6\]"),
        (lie.log, np.eye(3), r"\[\.\.\., 4, 4\]"),
        (lie.Ad, np.zeros((4, 3)), r"\[\.\.\., 4, 4\]"),
        (lie.so3_exp, np.zeros(6), r"\[\.\.\., 3\]"),
        (lie.so3_log, np.eye(4), r"\[\.\.\., 3, 3\]"),
        (lie.right_jacobian_inv, np.zeros(3), r"\[\.\.\., 6\]"),
    ],
)
def test_wrong_shapes_raise(fn, arg, expected):
    """The functions' own check (a ValueError naming the shape); under the suite's runtime
    shape checking (jaxtyping + beartype on rvdjax.core) the annotation refuses it first."""
    import inspect

    with pytest.raises(ValueError, match=expected):
        inspect.unwrap(fn)(arg)
    with pytest.raises((ValueError, TypeError)):
        fn(arg)


# -------------------------------------------------------------------- property tests

finite = st.floats(-3.0, 3.0, allow_nan=False, width=64)


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, 6, elements=finite))
def test_property_round_trip(xi):
    theta = np.linalg.norm(xi[:3])
    if theta > np.pi - 1e-3:  # log returns the principal value
        xi = xi.copy()
        xi[:3] *= (np.pi - 1e-3) / theta
    back = np.asarray(_round_trip(jnp.asarray(xi)))
    np.testing.assert_allclose(back, xi, atol=1e-10)


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, 6, elements=finite), arrays(np.float64, 6, elements=finite))
def test_property_Ad(g, xi):
    T = np.asarray(lie.exp(jnp.asarray(g)))
    lhs, rhs = _ad_pair(jnp.asarray(T), jnp.asarray(xi))
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)


_round_trip = jax.jit(lambda x: lie.log(lie.exp(x)))
_ad_pair = jax.jit(lambda T, xi: (lie.Ad(T) @ xi, lie.vee(T @ lie.hat(xi) @ lie.inverse(T))))


# ----------------------------------------------------------------- matrix-free products


def test_ad_apply_and_right_jacobian_inv_apply_match_matrices():
    """The cross-product forms equal the 6x6 matrices (themselves checked against scipy and
    finite differences above), over the whole angle range including near pi."""
    rng = np.random.default_rng(7)
    xi = random_twists(200, rng)
    eta = rng.normal(size=(200, 6))
    x, e = jnp.asarray(xi), jnp.asarray(eta)
    np.testing.assert_allclose(
        lie.ad_apply(x, e), np.einsum("nij,nj->ni", lie.ad(x), eta), atol=1e-13
    )
    G = np.einsum("nij,nj->ni", lie.right_jacobian_inv(x), eta)
    np.testing.assert_allclose(lie.right_jacobian_inv_apply(x, e), G, rtol=1e-11, atol=1e-11)
    g32 = lie.right_jacobian_inv_apply(jnp.asarray(xi, jnp.float32), jnp.asarray(eta, jnp.float32))
    assert g32.dtype == jnp.float32
    np.testing.assert_allclose(g32, G, rtol=2e-4, atol=2e-4)


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, 6, 8])
def test_right_jacobian_inv_series_has_its_order(order):
    """``J_r^-1(xi) eta`` truncated after ``ad^(order-1)`` has error O(|xi|^order): halving
    ``xi`` divides the error by ~2^order (a wrong Bernoulli coefficient or sign breaks it).
    Odd orders above 2 gain one (B_3 = B_5 = ... = 0): 3 and 5 behave like 4 and 6."""
    rng = np.random.default_rng(3)
    xi = rng.normal(size=(50, 6))
    eta = rng.normal(size=(50, 6))
    expect = order + 1 if order in (3, 5) else order
    errs = []
    for s in (0.2, 0.1):
        x = jnp.asarray(s * xi)
        ref = np.einsum("nij,nj->ni", lie.right_jacobian_inv(x), eta)
        se3 = np.abs(lie.right_jacobian_inv_series(x, jnp.asarray(eta), order) - ref).max()
        ref3 = np.einsum("nij,nj->ni", lie.so3_right_jacobian_inv(x[:, :3]), eta[:, :3])
        so3 = np.abs(lie.so3_right_jacobian_inv_series(x[:, :3], jnp.asarray(eta[:, :3]), order)
                     - ref3).max()  # fmt: skip
        errs.append((se3, so3))
    (e1, f1), (e2, f2) = errs
    assert e2 > 1e-15 and f2 > 1e-15  # above rounding, so the ratio means something
    assert abs(np.log2(e1 / e2) - expect) < 0.35
    assert abs(np.log2(f1 / f2) - expect) < 0.35
    # exact for a constant twist (eta parallel to xi): every ad term vanishes
    x = jnp.asarray(0.3 * xi)
    np.testing.assert_allclose(lie.right_jacobian_inv_series(x, x, order), x, atol=1e-15)
    with pytest.raises(ValueError, match="order"):
        lie.right_jacobian_inv_series(x, x, 10)


def test_compose_is_the_matrix_product_batched_and_broadcast():
    """``compose(T1, T2) = T1 T2`` (NumPy), over a batch and with a single pose broadcast
    against a batch; ``compose(T, inverse(T)) = I``; exp of a sum of twists that commute
    (the same axis, screws parallel) is the composition of their exps."""
    rng = np.random.default_rng(11)
    T1 = np.asarray(exp_b(jnp.asarray(random_twists(8, rng))))
    T2 = np.asarray(exp_b(jnp.asarray(random_twists(8, rng))))
    np.testing.assert_allclose(lie.compose(jnp.asarray(T1), jnp.asarray(T2)), T1 @ T2, atol=1e-13)
    np.testing.assert_allclose(lie.compose(jnp.asarray(T1[0]), jnp.asarray(T2)), T1[0] @ T2,
                               atol=1e-13)  # fmt: skip
    np.testing.assert_allclose(lie.compose(jnp.asarray(T1), lie.inverse(jnp.asarray(T1))),
                               np.broadcast_to(np.eye(4), T1.shape), atol=1e-12)  # fmt: skip
    xi = np.array([0.3, -0.2, 0.5, 0.6, -0.4, 1.0])
    a, b = lie.exp(jnp.asarray(0.4 * xi)), lie.exp(jnp.asarray(0.6 * xi))
    np.testing.assert_allclose(lie.compose(a, b), sla.expm(np_hat(xi)), atol=1e-13)
    assert not np.allclose(T1[-1] @ T2[-1], T2[-1] @ T1[-1])  # the order matters (rotations)
