"""What the closed loop of each preset hands to ``jax.vmap`` under ``batch_last``: exactly the
primitives measured here, so a new fallback (or a rule that stops matching a renamed
primitive) fails this test. Traced only (``jax.eval_shape``, two save intervals): no compile.
"""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from rvdjax import soa
from rvdjax.config import PRESETS, preset
from rvdjax.sim import build, closed_loop
from rvdjax.sim.setup import setup
from rvdjax.studies.montecarlo.rollout import rollout

# The fallbacks, the same for every preset (counts differ: paper / realistic):
# * random_split, random_fold_in, random_bits: the rollout's noise keys (and the dispersion's
#   draws), batched keys;
# * gather: ``jnp.diagonal`` of a 3x3 in ``core.lie`` (its non-Mosaic branch, at unbatched
#   indices: 3 / 6 per trace), and the indexed lookups of ``sim.metrics`` (Monte Carlo);
# * dynamic_slice: the metrics' reach, settling and docking times at batched indices.
SIMULATE = {"gather", "random_bits", "random_fold_in", "random_split"}
MONTECARLO = SIMULATE | {"dynamic_slice"}


def _scenario(name):
    scn = preset(name)
    return scn.with_overrides([f"sim.horizon={2 * scn.sim.dt * scn.sim.save_every}"])


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_closed_loop_falls_back_only_where_expected(name):
    scn = _scenario(name)
    sim = build.simulation(scn, warn=False)
    keys = jax.random.split(jax.random.key(0), 3)
    with soa.fallbacks() as seen:  # a fresh lambda: JAX would reuse a cached trace
        jax.eval_shape(lambda s, k: closed_loop.simulate_batch(s, k), sim, keys)
    assert set(seen) == SIMULATE


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_monte_carlo_rollout_falls_back_only_where_expected(name):
    s = setup(_scenario(name))
    s = dataclasses.replace(s, band=jnp.ones(6, s.dtype)).traceable()
    f = soa.batch_last(rollout, in_axes=(None, None, 0))
    with soa.fallbacks() as seen:
        jax.eval_shape(f, s, jax.random.key(1), jnp.arange(3, dtype=jnp.int32))
    assert set(seen) == MONTECARLO
