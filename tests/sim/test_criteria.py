"""Tests of rvdjax.sim.criteria: the run started on the surface, the noise floor, the band.

Oracles: the docked state is an equilibrium of the exact, noise-free closed loop up to the
zero-order hold (s and the errors stay within O(dt) of 0); the 2-cycle of the scalar sampled
reaching law ``s_{k+1} = s_k - dt ks1 sig^l1(s_k)`` iterated in NumPy; the noise floor of a
noisy run against the same run's errors once it has converged.
"""

import jax
import numpy as np
import pytest

from rvdjax import build, closed_loop
from rvdjax.config import Scenario
from rvdjax.sim import criteria

HORIZON = 10.0


@pytest.fixture(scope="module")
def runs():
    """The ideal and the noisy paper scenario (10 s), each with its surface-started run, in
    one vmapped call per scenario (the structure is the same: one compile)."""
    fn = jax.jit(jax.vmap(closed_loop.simulate, in_axes=(0, None)))
    out = {}
    for name, scn in (
        ("ideal", Scenario.paper().ideal()),
        ("noisy", Scenario.paper()),
    ):
        scn = scn.with_overrides([f"sim.horizon={HORIZON}"])
        sim = build.simulation(scn, warn=False)
        both = fn(criteria.with_surface_run(sim), jax.random.key(0))
        out[name] = (scn, sim, jax.tree.map(lambda a: np.asarray(a[0]), both),
                     jax.tree.map(lambda a: np.asarray(a[1]), both))  # fmt: skip
    return out


def test_on_surface_starts_docked_and_stays_there_without_noise(runs):
    scn, sim, main, surf = runs["ideal"]
    assert np.all(surf.s_true[0] == 0.0) and np.all(surf.rho[0] == 0.0)
    # the docked state is an equilibrium of the exact closed loop, up to the hold of the
    # command over one period: s stays O(dt) (dt = 0.01 s), the pose errors O(dt^2)
    dt = scn.sim.dt
    assert 0 < np.max(np.abs(surf.s_true)) < 0.2 * dt
    assert np.max(np.linalg.norm(surf.rel_position, axis=1)) < dt**2
    assert np.max(surf.attitude_error) < dt**2
    # the main run of the pair is the scenario's own rollout (not moved to the surface)
    assert np.linalg.norm(main.rel_position[0]) > 1.0
    floor = criteria.noise_floor(surf)
    band, how = criteria.reach_band(scn, floor)
    # the sampled reaching law's floor, (dt ks1_i / 2)^(1 / (1 - l1)) (module doc of
    # rvdjax.sim.criteria; the 2-cycle below), written out
    c = scn.controller
    sampling = (dt * np.asarray(c.ks1) / 2.0) ** (1.0 / (1.0 - c.l1))
    np.testing.assert_allclose(band, np.maximum(np.max(np.abs(surf.s_true), axis=0), sampling),
                               rtol=1e-14)  # fmt: skip
    assert np.all(band == np.max(np.abs(surf.s_true), axis=0))  # above the sampling floor
    assert "noise floor" in how


def test_noise_floor_is_where_a_converged_run_sits(runs):
    """Under the paper's noise the errors of the scenario's own run, once converged (its
    last half), are as large as those of the run started docked: same order, same noise."""
    scn, sim, main, surf = runs["noisy"]
    floor = criteria.noise_floor(surf)
    assert 0 < floor["position_rms"] < floor["position_p95"]
    assert 0 < floor["attitude_rms"] < floor["attitude_p95"]
    half = main.t >= 0.8 * HORIZON  # settled by about 5.5 s
    pos = np.linalg.norm(main.rel_position[half], axis=1)
    att = main.attitude_error[half]
    # within 30 % (measured: 0.80 and 0.88, key 0; the last 2 s are ~200 correlated samples)
    assert 0.7 < np.sqrt(np.mean(pos**2)) / floor["position_rms"] < 1.3
    assert 0.7 < np.sqrt(np.mean(att**2)) / floor["attitude_rms"] < 1.3
    # the band is the surface run's max |s_true_i| (above the sampling floor here)
    band, _ = criteria.reach_band(scn, floor)
    np.testing.assert_allclose(band, np.max(np.abs(surf.s_true), axis=0), rtol=1e-12)
    assert np.all(band > criteria.sampling_floor(scn))
    # the measured s is noisier than the true-state s
    assert np.std(main.s[half] - main.s_true[half]) > 0


def test_noise_floor_runs_the_surface_rollout_itself(runs):
    _, sim, _, surf = runs["noisy"]
    floor = criteria.noise_floor(sim=sim, key=jax.random.key(0))
    want = criteria.noise_floor(surf)
    assert floor.keys() == want.keys()
    for k, v in want.items():
        np.testing.assert_allclose(floor[k], v, rtol=1e-9, err_msg=k)


def test_sampling_floor_is_the_two_cycle_of_the_sampled_reaching_law():
    scn = Scenario.paper().with_overrides(["controller.ks1=[1,1,1,2,2,2]", "sim.dt=0.02"])
    c = scn.controller
    floor = criteria.sampling_floor(scn)
    for i in (0, 3):
        k, dt, s = c.ks1[i], scn.sim.dt, 0.3
        for _ in range(20000):
            s = s - dt * k * np.sign(s) * abs(s) ** c.l1
        assert abs(s) == pytest.approx(floor[i], rel=1e-6)
        s2 = s - dt * k * np.sign(s) * abs(s) ** c.l1
        assert s2 == pytest.approx(-s, rel=1e-6)  # a 2-cycle: it never gets closer


def test_explicit_reach_band_and_missing_floor():
    scn = Scenario.paper().with_overrides(["criteria.reach_band=0.2"])
    band, how = criteria.reach_band(scn, None)
    assert band.tolist() == [0.2] * 6 and how == "criteria.reach_band"
    with pytest.raises(ValueError, match="noise floor"):
        criteria.reach_band(Scenario.paper(), None)
    # a floor below the sampled law's: the band is (dt ks1_i / 2)^(1 / (1 - l1)), by hand
    scn = Scenario.paper().with_overrides(["controller.ks1=[1,1,1,2,2,2]", "sim.dt=0.02"])
    band, _ = criteria.reach_band(scn, {"s_band": np.full(6, 1e-9)})
    l1 = scn.controller.l1
    np.testing.assert_allclose(band, [0.01 ** (1 / (1 - l1))] * 3 + [0.02 ** (1 / (1 - l1))] * 3,
                               rtol=1e-14)  # fmt: skip
    band, _ = criteria.reach_band(scn, {"s_band": np.full(6, 0.5)})  # the noise floor's
    np.testing.assert_array_equal(band, np.full(6, 0.5))
