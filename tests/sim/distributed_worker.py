"""A worker the multi-process tests start (``python tests/sim/distributed_worker.py``): one
tuning gradient of a short paper batch (``rvdjax.studies.tune.loss_and_grad``, the batch
split over every process's device), on ``P`` processes of one CPU device each.

``python distributed_worker.py OUT P I PORT``: process ``I`` of ``P`` (``P = 1``: no
runtime); process 0 writes ``OUT`` (``.npz``: the flat gradient, the loss and ``J``).
"""

import sys

import numpy as np

from rvdjax.sim import distributed
from rvdjax.sim.devices import configure_cpu_devices

#: The paper's scenario, short, with Euler steps (the fastest to compile).
OVERRIDES = ["sim.horizon=0.5", "sim.solver=euler", "tune.record_every=5"]


def main(out: str, p: int, i: int, port: int) -> None:
    configure_cpu_devices(1)
    if p > 1:
        distributed.initialize(f"127.0.0.1:{port}", p, i, timeout=60)
    import jax
    from jax.flatten_util import ravel_pytree

    from rvdjax.config import Scenario
    from rvdjax.studies import tune

    assert jax.process_count() == p and len(jax.devices()) == p
    scn = Scenario.paper().with_overrides(OVERRIDES)
    problem = tune.make_problem(tune.smooth_surrogate(scn), "gains")  # what tune.run trains
    theta = tune.initial_theta(problem)
    idx = np.arange(10, 17)  # 7 rollouts: 4 + 3 and a zero-weight pad
    (loss, (J, _)), g = tune.loss_and_grad(theta, problem, jax.random.key(7), idx, 2.0)
    if jax.process_index() == 0:
        flat = np.asarray(ravel_pytree(g)[0])
        np.savez(out, grad=flat, loss=np.asarray(loss), J=np.asarray(J))
    distributed.barrier("worker.done")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
