"""The NN-tuned fixed-time SMC (paper Sec. 3.3): reaching gains from a network plus online
momentum adaptation through the estimator, as a controller of ``rvdjax.sim.closed_loop``.

:class:`NNSMC` wraps a ``FixedTimeSMC`` with all its options (guided, saturation-aware,
smooth; equations.md C17) and replaces its constant reaching gains: every ``period`` control
samples (a *tick*) the gain network of ``rvdjax.control.networks`` proposes offsets, the
paper's momentum update corrects them with ``dJ/du`` by ``jax.grad`` through the estimator
(C11, not the paper's hand-written backprop), and the gains, held until the next tick, stay in
a band ``floor ks0 < ks < cap ks0`` around the static ones, so the fixed-time bound of C9
still holds with the floor gains (:meth:`NNSMC.guaranteed_reach_time`). Everything is pure
``jax.numpy``: rollouts ``vmap`` and the whole loop differentiates with respect to
``NNSMCParams``. Built from a scenario by ``rvdjax.sim.build.controller(scn, "nn_smc",
nets=nets)``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rvdjax.control.base import Controller, ControllerState, Measurement
from rvdjax.control.guidance import Plan
from rvdjax.control.networks import (
    Networks,
    band_gains,
    cost,
    estimate,
    features,
    gain_offset,
    momentum_update,
    predicted_cost,
)
from rvdjax.control.smc import (
    FixedTimeSMC,
    SMCParams,
    reaching_law,
    reaching_time_bound,
    sliding_surface,
)
from rvdjax.core.dynamics import RigidBody

__all__ = ["NNSMCParams", "NNSMCState", "NNSMC"]


class NNSMCParams(eqx.Module):
    """Parameters of the NN-tuned SMC (all arrays: differentiable).

    ``smc``: the fixed-time SMC's parameters (static gains ``ks0 = smc.gains.ks1, ks2``);
    ``nets``: the three networks; ``alpha``, ``gamma``: online learning and momentum rates;
    ``gain_floor``, ``gain_cap``: the band ``floor ks0 < ks < cap ks0``.
    """

    smc: SMCParams
    nets: Networks
    alpha: Float[Array, ""]
    gamma: Float[Array, ""]
    gain_floor: Float[Array, ""]
    gain_cap: Float[Array, ""]


class NNSMCState(ControllerState):
    """``ControllerState`` (``s``, ``ks1``, ``ks2``: logged by the closed loop) plus:

    ``k``: samples seen (int32); ``rho_prev``, ``s_prev``, ``phi_prev``: the previous tick's
    ``rho``, ``s``, ``phi_s`` ``[6]``; ``m1``, ``m2``: the momentum terms ``m(t-1)``,
    ``m(t-2)`` ``[12]``; ``u``: the gain offsets in use ``[12]``; ``y_e``: the estimator's
    prediction of ``n(rho)`` at the next tick ``[6]``; ``cost``: its ``J``. ``plan``,
    ``planned`` (bool): as ``GuidedState``, the transfer planned at the first sample, when
    the wrapped SMC is guided; ``None`` otherwise (fixed per controller, so the pytree's
    structure is fixed under ``lax.scan`` and ``vmap``).
    """

    k: Array
    rho_prev: Array
    s_prev: Array
    phi_prev: Array
    m1: Array
    m2: Array
    u: Array
    y_e: Array
    cost: Array
    plan: Plan | None = None
    planned: Array | None = None


class NNSMC(Controller):
    """NN-tuned fixed-time SMC. ``smc``: the wrapped SMC (its static options: ``guided``,
    ``saturation_aware``, ``smooth``); ``period``: control samples per network tick;
    ``online``: run the momentum adaptation (``False``: offline-trained gains only).

    The interface is ``rvdjax.control.base.Controller``; ``nets`` of the builder is a
    ``rvdjax.control.networks.Networks``. With ``guided`` the errors ``rho``, ``sigma_e`` are
    against the moving reference ``D(t)`` of the transfer planned at the first sample
    (equations.md C17); unguided, against ``D`` (``rho`` is the measured error twist). The
    networks and the estimator see these errors (``FixedTimeSMC.errors``), the ones the law
    controls. At each tick :meth:`gains` runs; between ticks the gains are held and the law
    runs at every sample. The controller state (counter, previous-tick features, momentum
    terms, prediction; guided, the plan) is carried by the closed loop's ``lax.scan``, so
    ``jax.grad`` of a rollout metric with respect to ``NNSMCParams`` goes through the whole
    loop. In ``mode = "continuous"`` the tick's gains are re-evaluated at each solver stage
    from that stage's measurement (the state advances once per period).
    """

    smc: FixedTimeSMC = FixedTimeSMC()
    period: int = eqx.field(static=True, default=10)
    online: bool = eqx.field(static=True, default=True)

    def surface(self, meas: Measurement, state: NNSMCState, params: NNSMCParams):
        """Eq. 16 at the state of ``meas`` with the static gains (against ``D(t)`` of the
        state's plan when guided: ``FixedTimeSMC.surface``). ``[6]``."""
        return self.smc.surface(meas, state, params.smc)

    def nominal_chaser(self, params: NNSMCParams) -> RigidBody:
        return params.smc.model.chaser

    def with_nominal_chaser(self, params: NNSMCParams, body: RigidBody) -> NNSMCParams:
        return eqx.tree_at(lambda p: p.smc.model.chaser, params, body)

    @staticmethod
    def guaranteed_reach_time(params: NNSMCParams) -> float:
        """Fixed-time reaching bound that holds for any gains in the band (s): the bound of
        the floor gains ``gain_floor * ks0`` (max over the six axes).

        With ``ks >= floor ks0`` at all times, each ``s_i`` still reaches 0 within
        ``reaching_time_bound(floor ks1_0, floor ks2_0, l1, l2)``; like the SMC's, the bound
        assumes unbounded inputs: it does not hold with ``smc.saturation_aware``.
        """
        g, f = params.smc.gains, np.asarray(params.gain_floor)
        ks1, ks2 = f * np.asarray(g.ks1), f * np.asarray(g.ks2)
        return float(np.max(reaching_time_bound(ks1, ks2, np.asarray(g.l1), np.asarray(g.l2))))

    def init(self, params: NNSMCParams, dtype) -> NNSMCState:
        base = self.smc.init(params.smc, dtype)  # s, ks1, ks2 (and the unplanned plan)
        z6 = jnp.zeros(6, dtype)
        z12 = jnp.zeros(12, dtype)
        return NNSMCState(
            s=base.s,
            ks1=base.ks1,
            ks2=base.ks2,
            k=jnp.zeros((), jnp.int32),
            rho_prev=z6,
            s_prev=z6,
            phi_prev=z6,
            m1=z12,
            m2=z12,
            u=z12,
            y_e=z6,
            cost=jnp.zeros((), dtype),
            plan=getattr(base, "plan", None),
            planned=getattr(base, "planned", None),
        )

    def gains(
        self, meas: Measurement, state: NNSMCState, params: NNSMCParams, plan: Plan | None = None
    ):
        """The tick update: ``(ks1, ks2, s, new tick fields)`` as if ``meas`` were at a tick.

        ``plan``: the reference's plan when guided (``smc.plan``); ``rho``, ``s`` are the
        errors against it (``FixedTimeSMC.errors``; unguided: the measured ``rho``). At tick
        ``t`` (``t - 1`` the previous tick):

        1. computes ``s(t)`` (Eq. 16) from the measurement and the 36 features ``x_G(t)`` of
           ``rvdjax.control.networks.features``, with ``phi_s(t)`` at the gains in use (those
           of the previous tick);
        2. gets the network's gain offsets ``u_net = G(x_G(t))``;
        3. online adaptation, the paper's momentum update with ``dJ/du`` by ``jax.grad``
           through the estimator (equations.md C11)::

               m(t) = -alpha dJ/du + gamma m(t-1) + gamma (1 - gamma) m(t-2),
               J(u) = 1/2 ||E(x_E(u))||^2,  at u = u_net + gamma m(t-1) + gamma (1-gamma) m(t-2)

           where ``x_E(u)`` are the features with ``phi_s(t)`` at the gains ``band_gains(u)``:
           ``J`` is the estimator's predicted tracking error at the next tick if those gains
           act now;
        4. returns ``ks1, ks2 = band_gains(u_net + m)`` (``floor ks0 < ks < cap ks0``) for the
           control law of Eq. 18 (corrected, ``smc.law``: guided, saturation-aware, smooth as
           configured) until the next tick.
        """
        g = params.smc.gains
        nets = params.nets
        floor, cap = params.gain_floor, params.gain_cap
        rho, sigma_e, _ = self.smc.errors(meas, params.smc, plan)
        s = sliding_surface(rho, sigma_e, g)
        first = state.k == 0
        rho_p = jnp.where(first, rho, state.rho_prev)
        s_p = jnp.where(first, s, state.s_prev)
        phi_prior = reaching_law(s, state.ks1, state.ks2, g.l1, g.l2)
        phi_p = jnp.where(first, phi_prior, state.phi_prev)
        u_net = gain_offset(nets, features(rho, rho_p, s, s_p, phi_prior, phi_p, nets.scales))
        gam = params.gamma
        prior = u_net + gam * state.m1 + gam * (1.0 - gam) * state.m2
        if self.online:
            grad = jax.grad(predicted_cost, argnums=1)(
                nets, prior, rho, rho_p, s, s_p, phi_p, g.ks1, g.ks2, g.l1, g.l2, floor, cap
            )
        else:
            grad = jnp.zeros_like(prior)
        # m is the paper's "variable part" Delta k of the gains (ks = ks + Delta ks, static
        # part ks0), so the recursion is a stable filter of the gradient
        # (gamma + gamma (1 - gamma) < 1), not an unbounded integrator
        m = momentum_update(grad, state.m1, state.m2, params.alpha, gam)  # stays 0 offline
        u = u_net + m
        ks1 = band_gains(u[:6], g.ks1, floor, cap)
        ks2 = band_gains(u[6:], g.ks2, floor, cap)
        phi = reaching_law(s, ks1, ks2, g.l1, g.l2)
        y_e = estimate(nets, features(rho, rho_p, s, s_p, phi, phi_p, nets.scales))
        return ks1, ks2, s, (rho, s, phi, m, u, y_e, cost(y_e))

    def __call__(self, meas: Measurement, state: NNSMCState, params: NNSMCParams):
        guided = self.smc.guided
        plan = self.smc.plan(meas, state, params.smc) if guided else None
        ks1_t, ks2_t, s, (rho, s_t, phi, m, u, y_e, J) = self.gains(meas, state, params, plan)
        tick = (state.k % self.period) == 0
        sel = lambda new, old: jnp.where(tick, new, old)
        ks1 = sel(ks1_t, state.ks1)
        ks2 = sel(ks2_t, state.ks2)
        force, torque, _ = self.smc.law(meas, params.smc, ks1, ks2, plan)
        new = NNSMCState(
            s=s,
            ks1=ks1,
            ks2=ks2,
            k=state.k + 1,
            rho_prev=sel(rho, state.rho_prev),
            s_prev=sel(s_t, state.s_prev),
            phi_prev=sel(phi, state.phi_prev),
            m1=sel(m, state.m1),
            m2=sel(state.m1, state.m2),
            u=sel(u, state.u),
            y_e=sel(y_e, state.y_e),
            cost=sel(J, state.cost),
            plan=plan,
            planned=jnp.ones((), bool) if guided else None,
        )
        return force, torque, new
