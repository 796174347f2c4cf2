"""Integration on the group: Runge-Kutta-Munthe-Kaas steps with diffrax solvers.

Each step starts from the current configurations ``R_t`` (SO(3)) and ``h`` (SE(3)) as base
points and integrates local exponential coordinates ``zeta_t`` and ``zeta_h`` from zero,

    zeta_t_dot = J_r^-1(zeta_t) w_t,     zeta_h_dot = J_r^-1(zeta_h) sigma,

together with the Euclidean states ``(r_t, v_t, w_t, sigma)`` by one step of a diffrax
solver (no ``diffeqsolve`` per step). Explicit Runge-Kutta solvers are stepped from their
diffrax Butcher tableau in one fused stage loop (``_erk_step``: the same arithmetic as
``solver.step`` without its error estimate, dense output and FSAL evaluation); any other
diffrax solver goes through ``solver.init`` / ``solver.step``. Since ``zeta = O(h)``,
``J_r^-1(zeta)`` is applied as its Bernoulli series truncated at the solver's order
(``lie.right_jacobian_inv_series``; Munthe-Kaas 1999): cross products only, and the
method keeps its order (``tests/test_integrate.py`` measures it). The configurations
are then mapped back, ``R_t <- R_t exp(zeta_t)``, ``h <- h exp(zeta_h)`` (re-based every
step), so they stay on the group by construction; one Newton step of the polar
decomposition removes the rounding drift of ``R^T R`` (it changes ``R`` at rounding level).

The vector field gets the reconstructed ``PlantState`` and returns the time derivatives of
the target and relative states; see ``rvdjax.sim.closed_loop`` for the wrench it applies.
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rvdjax.core import lie
from rvdjax.core.dynamics import PlantState, RelativeState, TargetState

__all__ = ["RK4", "SOLVERS", "make_solver", "group_step", "orthonormalize"]


class RK4(diffrax.AbstractERK):
    """The classical 4th-order Runge-Kutta method (fixed step; no error estimate)."""

    tableau = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 4


SOLVERS: dict[str, Callable[[], diffrax.AbstractSolver]] = {
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "rk4": RK4,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
}


def make_solver(name: str) -> diffrax.AbstractSolver:
    """A diffrax solver by name (one of ``SOLVERS``)."""
    try:
        return SOLVERS[name]()
    except KeyError:
        raise ValueError(f"solver = {name!r} is invalid: need one of {sorted(SOLVERS)}") from None


def orthonormalize(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """One Newton step of the polar decomposition, ``R - R (R^T R - I) / 2``. ``[..., 3, 3]``."""
    eye = jnp.eye(3, dtype=R.dtype)
    return R - 0.5 * R @ (jnp.swapaxes(R, -1, -2) @ R - eye)


class _Local(eqx.Module):
    """ODE state of one step: Euclidean states and local coordinates about the bases."""

    r: jnp.ndarray
    v: jnp.ndarray
    zeta_t: jnp.ndarray
    omega_t: jnp.ndarray
    zeta_h: jnp.ndarray
    sigma: jnp.ndarray


def _reconstruct(y: _Local, base: PlantState) -> PlantState:
    # R <- R exp(zeta) written as R + R (exp(zeta) - I): the increment is formed at full
    # relative precision before the one rounding into R (this matters in float32).
    Rt = base.target.R + base.target.R @ lie.so3_expm1(y.zeta_t)
    Rb, pb = base.rel.R, base.rel.p
    w, v = y.zeta_h[:3], y.zeta_h[3:]
    Rh = Rb + Rb @ lie.so3_expm1(w)
    ph = pb + Rb @ (lie.so3_left_jacobian(w) @ v)
    return PlantState(TargetState(y.r, y.v, Rt, y.omega_t), RelativeState(Rh, ph, y.sigma))


def _combine(y0, h, coeffs, ks):
    """``y0 + h sum_j a_j k_j`` over pytrees, skipping zero coefficients."""
    terms = [(float(a), k) for a, k in zip(coeffs, ks, strict=False) if a != 0.0]

    def leaf(y, *kl):
        acc = None
        for (a, _), k in zip(terms, kl, strict=True):
            acc = a * k if acc is None else acc + a * k
        return y if acc is None else y + h * acc

    return jax.tree.map(leaf, y0, *(k for _, k in terms))


def _erk_step(f, t0, t1, y0, tableau: diffrax.ButcherTableau):
    """One step of an explicit Runge-Kutta method from diffrax's Butcher ``tableau``.

    The same arithmetic as ``solver.step`` for that solver, without what a single fixed
    step does not use (error estimate, dense-output coefficients, the FSAL evaluation at
    the step's end: with ``ssal`` the last stage's input is the solution), and with every
    stage combination written as scalar-times-array sums that XLA fuses (diffrax's
    ``tensordot`` over a stage buffer becomes one small batched matmul per leaf and stage
    under ``vmap``, which dominated the closed loop's time on CPU).
    """
    h = t1 - t0
    if _sequential(tableau):
        return _sequential_erk_step(f, t0, h, y0, tableau)
    ks = [f(t0 + tableau.c1 * h, y0)]
    n = len(tableau.a_lower)
    for i, (c, a) in enumerate(zip(tableau.c, tableau.a_lower, strict=True)):
        yi = _combine(y0, h, a, ks)
        if tableau.ssal and i == n - 1:
            return yi
        ks.append(f(t0 + float(c) * h, yi))
    return _combine(y0, h, tableau.b_sol, ks)


def _sequential(tableau: diffrax.ButcherTableau) -> bool:
    """Whether each stage uses only the previous one (RK4, Heun, midpoint, Ralston, ...)."""
    return (
        len(tableau.a_lower) > 0
        and not tableau.ssal
        and all(np.all(np.asarray(a)[:-1] == 0) for a in tableau.a_lower)
    )


def _sequential_erk_step(f, t0, h, y0, tableau: diffrax.ButcherTableau):
    """:func:`_erk_step` for a tableau whose stage ``i`` reads stage ``i - 1`` only, as a
    ``lax.scan`` over the stages: the vector field is traced and compiled once, not once
    per stage (the same arithmetic: ``y_i = y0 + h (a_i k_{i-1})``, ``y1 = y0 + h sum_i
    b_i k_i`` summed in stage order)."""
    n = len(tableau.a_lower) + 1
    dtype = jnp.result_type(h)
    c = jnp.asarray([tableau.c1, *tableau.c], dtype)
    a = jnp.asarray([0.0, *(float(np.asarray(r)[-1]) for r in tableau.a_lower)], dtype)
    b = jnp.asarray(tableau.b_sol, dtype)

    def stage(carry, x):
        k_prev, acc = carry
        ci, ai, bi = x
        yi = jax.tree.map(lambda y, k: y + h * (ai * k), y0, k_prev)
        k = f(t0 + ci * h, yi)
        acc = jax.tree.map(lambda s, kk: s + bi * kk, acc, k)
        return (k, acc), None

    zero = jax.tree.map(jnp.zeros_like, y0)
    (_, acc), _ = jax.lax.scan(stage, (zero, zero), (c, a, b), length=n)
    return jax.tree.map(lambda y, s: y + h * s, y0, acc)


def _order(solver) -> int:
    """The solver's order of accuracy (diffrax's ``order(terms)``; it ignores ``terms``)."""
    return int(solver.order(None))


def group_step(
    vector_field: Callable,
    state: PlantState,
    t0: Float[Array, ""] | float,
    t1: Float[Array, ""] | float,
    args,
    solver: diffrax.AbstractSolver,
) -> PlantState:
    """Advance ``state`` from ``t0`` to ``t1`` by one solver step on the group.

    ``vector_field(t, state, args) -> (r_dot, v_dot, omega_t_dot, sigma_dot)`` evaluates the
    dynamics at a reconstructed ``PlantState``; the kinematics of the local coordinates are
    added here.
    """

    order = _order(solver)

    def f(t, y: _Local, base):
        x = _reconstruct(y, base)
        r_dot, v_dot, wt_dot, sigma_dot = vector_field(t, x, args)
        return _Local(
            r_dot,
            v_dot,
            lie.so3_right_jacobian_inv_series(y.zeta_t, y.omega_t, order),
            wt_dot,
            lie.right_jacobian_inv_series(y.zeta_h, y.sigma, order),
            sigma_dot,
        )

    dtype = state.rel.sigma.dtype
    t0, t1 = jnp.asarray(t0, dtype), jnp.asarray(t1, dtype)
    y0 = _Local(
        state.target.r,
        state.target.v,
        jnp.zeros(3, dtype),
        state.target.omega,
        jnp.zeros(6, dtype),
        state.rel.sigma,
    )
    tableau = getattr(solver, "tableau", None)
    if isinstance(solver, diffrax.AbstractERK) and tableau is not None:
        y1 = _erk_step(lambda t, y: f(t, y, state), t0, t1, y0, tableau)
    else:
        terms = diffrax.ODETerm(f)
        solver_state = solver.init(terms, t0, t1, y0, state)
        y1, _, _, _, _ = solver.step(terms, t0, t1, y0, state, solver_state, made_jump=False)
    x1 = _reconstruct(y1, state)
    return PlantState(
        eqx.tree_at(lambda s: s.R, x1.target, orthonormalize(x1.target.R)),
        eqx.tree_at(lambda s: s.R, x1.rel, orthonormalize(x1.rel.R)),
    )
