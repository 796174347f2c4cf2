"""``rvdjax bench``: the quick set prints one JSON object with the required keys (tiny
workload, in a subprocess so the CPU device setting does not leak into this process), and the
package finds the benchmarks' reference model of a source checkout."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rvdjax import cli
from rvdjax.bench import baselines

# ------------------------------------------------------------------------------------------
# rvdjax bench --quick --json
# ------------------------------------------------------------------------------------------

TINY = [
    "--batch", "2", "--grad-batch", "2", "--horizon", "0.05", "--repeats", "1",
    "--scipy-rollouts", "1", "--numpy-batch", "2", "--cpu-devices", "1",
    "--realistic-batch", "2", "--realistic-horizon", "1",
    "--set", 'sim.solver="euler"',
]  # fmt: skip


def test_quick_bench_prints_one_json_object_with_the_keys():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    flags = env.get("XLA_FLAGS", "").split()  # one device (the test process's codegen flags)
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    proc = subprocess.run(
        [sys.executable, "-m", "rvdjax", "bench", "--quick", "--json", *TINY],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    r = json.loads(proc.stdout)  # the whole of stdout is one object
    assert isinstance(r, dict)
    keys = ("rollouts_per_s", "scipy_rollouts_per_s", "speedup", "grad_over_forward")
    for k in (*keys, "realistic_rollouts_per_s"):
        assert isinstance(r[k], float) and np.isfinite(r[k]) and r[k] > 0, k
    assert r["batch"] == 2 and r["dtype"] == "float32" and r["devices"] == 1
    assert r["n_steps"] == 5 and r["quick"] is True and r["engine"] == "auto"
    assert r["forward"][0]["engine"] == "vmap"  # auto at a batch of 2
    assert r["speedup"] == pytest.approx(r["rollouts_per_s"] / r["scipy_rollouts_per_s"])
    f = r["forward"][0]
    assert f["finite"] and f["compile_s"] > 0 and f["median_s"] > 0
    assert r["rollouts_per_s"] == pytest.approx(2 / f["median_s"])
    f = r["realistic"]  # the flight-like workload: 1 s at its 10 Hz
    assert f["finite"] and f["batch"] == 2 and f["n_steps"] == 10 and f["dtype"] == "float32"
    assert r["realistic_rollouts_per_s"] == pytest.approx(2 / f["median_s"])
    g = r["gradient"][0]
    assert g["grad_finite"] and g["objective_matches"] and g["grad_norm"] > 0
    assert g["gradient"]["peak_bytes"] > g["forward"]["peak_bytes"]


def test_map_batch_chunks_and_engines_give_the_vmapped_values():
    """``map_batch`` of a toy rollout: 7 keys in chunks of 3 (a remainder of 1) or whole, by
    either engine, against ``jax.vmap``."""
    import importlib

    import jax
    import jax.numpy as jnp

    W = importlib.import_module("rvdjax.bench.workload")

    def f(sim, key):
        x = jax.random.normal(key, (3,))
        return {"y": jnp.cross(sim, x) * jnp.sum(x * x), "n": jnp.linalg.norm(x)}

    sim = jnp.array([0.3, -1.0, 2.0])
    keys = jax.random.split(jax.random.key(1), 7)
    want = jax.vmap(f, in_axes=(None, 0))(sim, keys)
    for engine in ("vmap", "batch_last"):
        for chunk in (None, 3, 7):
            got = W.map_batch(f, sim, keys, chunk, engine)
            for k in want:
                np.testing.assert_allclose(got[k], want[k], rtol=1e-13, err_msg=(engine, chunk))
    with pytest.raises(ValueError, match="engine = 'pmap' is invalid"):
        W.map_batch(f, sim, keys, None, "pmap")


def test_timed_together_interleaves_the_calls_and_skips_over_the_memory_limit():
    """Each function's first call in order, then rounds of one call each (the log of an
    ordered host callback); a function over ``max_bytes`` is compiled, not run."""
    import time

    import jax
    import jax.numpy as jnp
    from jax.experimental import io_callback

    from rvdjax.bench.measure import timed, timed_together

    log = []
    nap = 0.02  # s: what each call of "b" sleeps (in its host callback), so at least its time

    def logged(name, sleep=0.0):
        def note():
            log.append(name)
            time.sleep(sleep)

        def f(x):
            io_callback(note, None, ordered=True)
            return x * 2.0

        return jax.jit(f)

    x = jnp.ones(3)
    t0 = time.perf_counter()
    ra, rb = timed_together([(logged("a"), (x,)), (logged("b", nap), (x,))], repeats=3)
    wall = time.perf_counter() - t0
    assert log == ["a", "b"] * 4
    for r in (ra, rb):
        assert len(r["times_s"]) == 3 and r["median_s"] == sorted(r["times_s"])[1]
        # first call = compile + first run, each measured (the run waited for)
        assert r["first_call_s"] == pytest.approx(r["compile_s"] + r["first_run_s"], rel=1e-12)
        assert r["compile_s"] > 0 and r["first_run_s"] > 0
        np.testing.assert_array_equal(r["_out"], 2.0 * np.ones(3))
    # every timed call waited for its result: "b" sleeps `nap` per call; all the timed
    # intervals lie inside the wall time of the whole call
    assert rb["first_run_s"] >= nap and min(rb["times_s"]) >= nap
    parts = sum(r["compile_s"] + r["first_run_s"] + sum(r["times_s"]) for r in (ra, rb))
    assert parts <= wall
    log.clear()
    big = jax.jit(lambda x: jnp.outer(x, x))  # a 4096 x 4096 output
    skipped, ran = timed_together([(big, (jnp.ones(4096),)), (logged("c"), (x,))], 2, 1e5)
    assert "skipped" in skipped and "median_s" not in skipped and ran["median_s"] > 0
    assert log == ["c"] * 3
    assert timed(logged("d"), (x,), 2)["times_s"] and log[3:] == ["d"] * 3


def test_bench_rejects_bad_arguments(capsys):
    assert cli.main(["bench", "--quick", "--batch", "0"]) == 2
    err = capsys.readouterr().err
    assert "--batch" in err and len(err.strip().splitlines()) == 1


def test_reference_model_is_found_beside_the_package_or_where_the_environment_says(
    tmp_path, monkeypatch
):
    path = baselines.reference_path()
    assert path.name == "reference.py" and path.parent.name == "benchmarks" and path.is_file()
    monkeypatch.setenv("RVDJAX_BENCHMARKS", str(tmp_path))
    monkeypatch.delitem(sys.modules, baselines._NAME, raising=False)
    mod, why = baselines.load_reference()
    assert mod is None and str(tmp_path) in why
