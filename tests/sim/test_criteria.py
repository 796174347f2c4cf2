"""Tests of rvdjax.sim.criteria: the run started on the surface, the noise floor, the band,
as the resolved setup's evaluation (``rvdjax.sim.setup.evaluate``) computes them.

Oracles: the docked state is an equilibrium of the exact, noise-free closed loop up to the
zero-order hold (s and the errors stay within O(dt) of 0); the 2-cycle of the scalar sampled
reaching law ``s_{k+1} = s_k - dt ks1 sig^l1(s_k)`` iterated in NumPy; the noise floor of a
noisy run against the same run's errors once it has converged, and against NumPy's RMS and
percentile of the surface run.
"""

import jax
import numpy as np
import pytest

from rvdjax.config import Scenario
from rvdjax.sim import criteria
from rvdjax.sim.setup import FIXED_BAND_SOURCE, evaluate, setup

HORIZON = 10.0


@pytest.fixture(scope="module")
def runs():
    """The ideal and the noisy paper scenario (10 s), each evaluated with its surface-started
    run (the structure is the same: one compile)."""
    out = {}
    for name, scn in (
        ("ideal", Scenario.paper().ideal()),
        ("noisy", Scenario.paper()),
    ):
        scn = scn.with_overrides([f"sim.horizon={HORIZON}"])
        ev = jax.device_get(evaluate(setup(scn), jax.random.key(0)))
        out[name] = (scn, ev, ev.trajectory, ev.surface)
    return out


def _sampling_floor(scn):
    c = scn.controller
    return np.asarray(criteria.sampling_floor(scn.sim.dt, np.asarray(c.ks1), c.l1))


def test_on_surface_starts_docked_and_stays_there_without_noise(runs):
    scn, ev, main, surf = runs["ideal"]
    assert np.all(surf.s_true[0] == 0.0) and np.all(surf.rho[0] == 0.0)
    # the docked state is an equilibrium of the exact closed loop, up to the hold of the
    # command over one period: s stays O(dt) (dt = 0.01 s), the pose errors O(dt^2)
    dt = scn.sim.dt
    assert 0 < np.max(np.abs(surf.s_true)) < 0.2 * dt
    assert np.max(np.linalg.norm(surf.rel_position, axis=1)) < dt**2
    assert np.max(surf.attitude_error) < dt**2
    # the main run of the pair is the scenario's own rollout (not moved to the surface)
    assert np.linalg.norm(main.rel_position[0]) > 1.0
    # the sampled reaching law's floor, (dt ks1_i / 2)^(1 / (1 - l1)) (module doc of
    # rvdjax.sim.criteria; the 2-cycle below), written out
    c = scn.controller
    sampling = (dt * np.asarray(c.ks1) / 2.0) ** (1.0 / (1.0 - c.l1))
    band = np.asarray(ev.band)
    np.testing.assert_allclose(band, np.maximum(np.max(np.abs(surf.s_true), axis=0), sampling),
                               rtol=1e-14)  # fmt: skip
    assert np.all(band == np.max(np.abs(surf.s_true), axis=0))  # above the sampling floor
    assert "noise floor" in ev.band_source


def test_noise_floor_is_where_a_converged_run_sits(runs):
    """Under the paper's noise the errors of the scenario's own run, once converged (its
    last half), are as large as those of the run started docked: same order, same noise."""
    scn, ev, main, surf = runs["noisy"]
    floor = ev.floor
    assert 0 < floor["position_rms"] < floor["position_p95"]
    assert 0 < floor["attitude_rms"] < floor["attitude_p95"]
    half = main.t >= 0.8 * HORIZON  # settled by about 5.5 s
    pos = np.linalg.norm(main.rel_position[half], axis=1)
    att = main.attitude_error[half]
    # within 30 % (measured: 0.80 and 0.88, key 0; the last 2 s are ~200 correlated samples)
    assert 0.7 < np.sqrt(np.mean(pos**2)) / floor["position_rms"] < 1.3
    assert 0.7 < np.sqrt(np.mean(att**2)) / floor["attitude_rms"] < 1.3
    # the band is the surface run's max |s_true_i| (above the sampling floor here)
    band = ev.band
    np.testing.assert_allclose(band, np.max(np.abs(surf.s_true), axis=0), rtol=1e-12)
    assert np.all(band > _sampling_floor(scn))
    # the measured s is noisier than the true-state s
    assert np.std(main.s[half] - main.s_true[half]) > 0


def test_noise_floor_is_numpys_statistics_of_the_surface_run(runs):
    _, ev, _, surf = runs["noisy"]
    pos = np.linalg.norm(surf.rel_position, axis=1)
    att = surf.attitude_error
    want = {
        "s_band": np.max(np.abs(surf.s_true), axis=0),
        "position_rms": np.sqrt(np.mean(pos**2)),
        "position_p95": np.percentile(pos, 95),
        "attitude_rms": np.sqrt(np.mean(att**2)),
        "attitude_p95": np.percentile(att, 95),
    }
    assert ev.floor.keys() == want.keys()
    for k, v in want.items():
        np.testing.assert_allclose(ev.floor[k], v, rtol=1e-12, err_msg=k)


def test_sampling_floor_is_the_two_cycle_of_the_sampled_reaching_law():
    scn = Scenario.paper().with_overrides(["controller.ks1=[1,1,1,2,2,2]", "sim.dt=0.02"])
    c = scn.controller
    floor = _sampling_floor(scn)
    for i in (0, 3):
        k, dt, s = c.ks1[i], scn.sim.dt, 0.3
        for _ in range(20000):
            s = s - dt * k * np.sign(s) * abs(s) ** c.l1
        assert abs(s) == pytest.approx(floor[i], rel=1e-6)
        s2 = s - dt * k * np.sign(s) * abs(s) ** c.l1
        assert s2 == pytest.approx(-s, rel=1e-6)  # a 2-cycle: it never gets closer


def test_explicit_reach_band_and_unresolved_band():
    scn = Scenario.paper().with_overrides(["criteria.reach_band=0.2", "sim.horizon=0.05"])
    s = setup(scn)
    assert np.asarray(s.band).tolist() == [0.2] * 6 and s.band_source == FIXED_BAND_SOURCE
    unresolved = setup(scn.with_overrides(["criteria.reach_band=0"]))
    assert unresolved.band is None and unresolved.band_source == ""
    with pytest.raises(ValueError, match="noise floor"):
        evaluate(unresolved, jax.random.key(0), surface=False)
    # a floor below the sampled law's: the band is (dt ks1_i / 2)^(1 / (1 - l1)), by hand
    sampling = criteria.sampling_floor(0.02, np.array([1.0, 1, 1, 2, 2, 2]), 0.5)
    band = criteria.reach_band(np.full(6, 1e-9), sampling)
    np.testing.assert_allclose(band, [0.01**2] * 3 + [0.02**2] * 3, rtol=1e-14)
    band = criteria.reach_band(np.full(6, 0.5), sampling)  # the noise floor's
    np.testing.assert_array_equal(band, np.full(6, 0.5))
