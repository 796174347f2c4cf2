"""Write the tutorial notebooks (outputs stripped) from the cells below.

    python notebooks/make_notebooks.py

Edit the cells here, not the .ipynb files, then rerun this script. ``tests/test_notebooks.py``
executes every notebook and checks that each .ipynb is what this script writes.
Each notebook is small by default (a few seconds of simulated time, tens of rollouts, the
2-stage ``heun`` solver, which compiles faster than the default ``Scenario.paper().sim.solver``)
so that it runs in about a minute on one CPU core; a markdown cell in each says how to scale
it up.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = """\
%matplotlib inline
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import rvdjax
from rvdjax import Scenario, simulate

print("rvdjax", rvdjax.__version__, "| jax", jax.__version__, "| devices", jax.devices())
print("float64 enabled:", jax.config.jax_enable_x64)"""

SMALL = """\
# Small by default (runs in about a minute on one core). To scale up: a longer horizon
# (the paper's is 20 s), more rollouts, and drop "sim.solver=heun" for the default solver.
SMALL = ["sim.horizon=8", "sim.solver=heun"]"""

QUICK_START = [
    new_markdown_cell(
        """\
# rvdjax quick start

A chaser spacecraft docks with a tumbling target on a Molniya orbit; a fixed-time sliding-mode
controller (SMC) drives the relative pose error on SE(3) to zero. This notebook:

1. builds the paper's scenario and runs one noisy closed-loop rollout,
2. runs a batch of rollouts at once with `jax.vmap` (over noise keys, then over a gain),
3. takes the gradient of a trajectory cost with respect to the controller gains, and checks
   it against a finite difference.

Conventions (see `docs/concepts.md`): twists and wrenches are rotation first
(`[omega; v]`, `[torque; force]`), SI units, and `rel_position` is the chaser's docking port
relative to the target's, in the target frame.

**Size.** Small by default: 8 s of simulated time and the 2-stage `heun` solver (the default,
`Scenario.paper().sim.solver`, has more stages per step and compiles slower). For the paper's
numbers use `Scenario.paper()` as is (20 s), or `rvdjax simulate --out out/paper`."""
    ),
    new_code_cell(SETUP),
    new_markdown_cell(
        """\
## 1. A scenario and one rollout

`Scenario.paper()` holds every parameter (orbit, bodies, docking port, initial error,
disturbance, noise, gains, solver); `rvdjax config paper` prints it as TOML with units and
valid ranges, and `docs/configuration.md` lists every key. Overrides use the same
`section.key=value` syntax as the command line's `--set`."""
    ),
    new_code_cell(
        SMALL
        + """
scn = Scenario.paper().with_overrides(SMALL)
print(scn.sim)
print(scn.controller)
print("initial position (target frame, m):", scn.initial.position)"""
    ),
    new_code_cell(
        """\
sim = rvdjax.simulation(scn)  # a pytree: plant, initial state, controller, gains, noise, ...
run = jax.jit(simulate)

t0 = time.perf_counter()
traj = jax.block_until_ready(run(sim, jax.random.key(0)))  # compile + run
print(f"first call (compile + run): {time.perf_counter() - t0:.1f} s")
t0 = time.perf_counter()
traj = jax.block_until_ready(run(sim, jax.random.key(0)))
print(f"second call (run only): {1e3 * (time.perf_counter() - t0):.0f} ms")

from rvdjax.sim.setup import evaluate, floor_to_host, setup

# one evaluation: the rollout, the same rollout (same noise) started on the surface at the
# docked state, its noise floor, the reach band from it, and the metrics of [criteria]
ev = jax.device_get(evaluate(setup(scn), jax.random.key(0)))
m = {k: float(v) for k, v in ev.metrics.items() if np.ndim(v) == 0}
floor = floor_to_host(ev.floor)
for k in ("final_position_error", "final_attitude_error", "delta_v", "max_force"):
    print(f"{k:22s} {m[k]:.4g}")
print(f"true-state s inside the band from {m['reach_time']:.3g} s "
      f"(fixed-time bound {m['reach_time_bound']:.3g} s)")
print(f"noise floor: {floor['position_rms']:.3g} m and {floor['attitude_rms']:.3g} rad RMS")"""
    ),
    new_markdown_cell(
        """\
The same figures as the paper's Figs. 2-5 (`rvdjax.plots`; the inset zooms on the tail after
the fixed-time reaching bound). With measurement noise on (the paper's
`Sigma = diag(0.01 I3, 0.05 I3)`, i.e. about 0.1 rad and 0.22 m standard deviation) the
errors settle to a noise floor of a few cm and about 0.01 rad rather than to zero."""
    ),
    new_code_cell(
        """\
from rvdjax import plots

bound = m["reach_time_bound"]
fig, axes = plt.subplots(2, 2, figsize=(12, 7), layout="constrained")
plots.plot_position(traj, ax=axes[0, 0], zoom=bound)
plots.plot_attitude(traj, ax=axes[0, 1], zoom=bound)
plots.plot_force(traj, ax=axes[1, 0], zoom=bound)
plots.plot_torque(traj, ax=axes[1, 1], zoom=bound)
plt.show()"""
    ),
    new_markdown_cell(
        """\
## 2. Many rollouts at once

`simulate(sim, key)` is a pure function, so `jax.vmap` runs a batch in one compiled call.
Over keys, each rollout gets its own measurement-noise realisation (sample `k` of a rollout
draws from `fold_in(key, k)`)."""
    ),
    new_code_cell(
        """\
keys = jax.random.split(jax.random.key(1), 64)
batch = jax.jit(jax.vmap(simulate, in_axes=(None, 0)))(sim, keys)
err = np.linalg.norm(np.asarray(batch.rel_position), axis=-1)  # [64, n_samples]
print("batch shape:", batch.rel_position.shape)
final = np.linalg.norm(np.asarray(batch.final_rel_position), axis=-1)
print(f"final port error over 64 rollouts: median {np.median(final):.3g} m, "
      f"max {final.max():.3g} m")

t = np.asarray(batch.t[0])
plt.figure(figsize=(7, 3.5))
plt.semilogy(t, err.T, color="C0", alpha=0.2, lw=0.7)
plt.xlabel("t (s)")
plt.ylabel("|port error| (m)")
plt.title("64 noisy rollouts")
plt.show()"""
    ),
    new_markdown_cell(
        """\
`vmap` works over any leaf of the `Simulation` pytree, not only keys. Here: one rollout per
value of the reaching gain `ks2` (all six axes), with the same noise key. `eqx.tree_at`
replaces a leaf of the (immutable) pytree."""
    ),
    new_code_cell(
        """\
def with_ks2(value):
    gains = sim.params.gains
    new = eqx.tree_at(lambda g: g.ks2, gains, jnp.full(6, value, gains.ks2.dtype))
    return eqx.tree_at(lambda s: s.params.gains, sim, new)

ks2_values = jnp.array([0.25, 0.5, 1.0, 2.0, 4.0])
sweep = jax.jit(jax.vmap(lambda v: simulate(with_ks2(v), jax.random.key(0))))(ks2_values)
for v, dv, ef in zip(ks2_values, sweep.delta_v, sweep.final_attitude_error):
    print(f"ks2 = {float(v):4.2f}: delta-V {float(dv):7.1f} m/s, "
          f"final attitude error {float(ef):.2e} rad")"""
    ),
    new_markdown_cell(
        """\
## 3. Gradients through the closed loop

The cost below (mean squared port error and attitude error over the trajectory) is
differentiated with respect to every gain (`k1, k2, l1, l2` and the per-axis `ks1, ks2`)
through the whole noisy rollout: measurement, control law, zero-order hold, solver steps.
This is what `rvdjax tune` and notebook 03 optimise with optax."""
    ),
    new_code_cell(
        """\
def cost(gains):
    tr = simulate(eqx.tree_at(lambda s: s.params.gains, sim, gains), jax.random.key(2))
    return jnp.mean(jnp.sum(tr.rel_position**2, -1)) + jnp.mean(tr.attitude_error**2)

value_and_grad = jax.jit(jax.value_and_grad(cost))
t0 = time.perf_counter()
value, grads = value_and_grad(sim.params.gains)
print(f"cost {float(value):.6g}; gradient (compile + run): {time.perf_counter() - t0:.1f} s")
for name in ("k1", "k2", "l1", "l2", "ks1", "ks2"):
    print(f"d cost / d {name:3s} = {np.asarray(getattr(grads, name))}")"""
    ),
    new_markdown_cell(
        """\
Trust, but verify: central finite differences of the same cost along `k1` converge to the
autodiff value as the step `h` shrinks (their error is O(h^2): the cost is strongly curved in
`k1`). The test suite checks every gain this way (`tests/studies/test_tune.py`)."""
    ),
    new_code_cell(
        """\
f = lambda gains: value_and_grad(gains)[0]  # the cost, by the function compiled above
g0 = sim.params.gains
ad = float(grads.k1)
print(f"autodiff            {ad:.10g}")
for h in (1e-3, 1e-5, 1e-7):
    plus = eqx.tree_at(lambda g: g.k1, g0, g0.k1 + h)
    minus = eqx.tree_at(lambda g: g.k1, g0, g0.k1 - h)
    fd = float((f(plus) - f(minus)) / (2 * h))
    print(f"central, h = {h:.0e}  {fd:.10g}  (relative difference {abs(ad - fd) / abs(fd):.1e})")
assert abs(ad - fd) < 1e-4 * abs(fd)  # the smallest step agrees"""
    ),
    new_markdown_cell(
        """\
## Next

* `02_monte_carlo.ipynb`: dispersed Monte Carlo sweeps with statistics, storage and resume.
* `03_gradient_tuning.ipynb`: tuning the gains by Adam through noisy batches, against a
  gradient-free baseline.
* `docs/concepts.md` (frames, `h`, `E`, `rho`, `sigma`), `docs/configuration.md` (every key),
  `docs/performance.md` (float32, devices, memory)."""
    ),
]

MONTE_CARLO = [
    new_markdown_cell(
        """\
# Monte Carlo sweeps

`rvdjax.studies.montecarlo.run_montecarlo` runs `n` closed-loop rollouts, each with its own draw of
the scenario's `[dispersion]` section (initial pose and twist, the controller's model of the
chaser mass and inertia, disturbance amplitude and phase) and its own measurement noise, and
summarises them: success rate, settling-time and delta-V percentiles, failures counted and
excluded. It is the same code as `rvdjax montecarlo --n N --out DIR`.

**Size.** 64 rollouts of 8 s with the `heun` solver, in memory, so it runs in about a minute
on one core. To scale up, see the last cell."""
    ),
    new_code_cell(SETUP + "\n\nfrom rvdjax import montecarlo"),
    new_code_cell(
        SMALL
        + """
scn = Scenario.paper().with_overrides(SMALL)
d, cr = scn.dispersion, scn.criteria
print("pose dispersion:", d.pose, "std (rad, rad, rad, m, m, m):", np.round(d.pose_std, 4))
print("mass / inertia spread:", d.mass_spread, d.inertia_spread)
print("docked: final port error <", cr.dock_position, "m and attitude error <",
      cr.dock_attitude, "rad")"""
    ),
    new_code_cell(
        """\
t0 = time.perf_counter()
res = montecarlo.run_montecarlo(scn, 64, seed=0, chunk_size=32, quiet=True)
print(f"64 rollouts in {time.perf_counter() - t0:.1f} s (compile included)")
s = res.summary
print(f"docked {s['n_docked']}/{s['n']} (success rate {s['success_rate']:.2f}), "
      f"failed {s['n_failed']} (non-finite {s['n_nonfinite']}, diverged {s['n_diverged']})")
fmt = lambda x: "never" if x is None else f"{x:.3g}"
st = s["stats"]["settling_time"]  # "never settled" ranks last, never averaged in
print(f"{'settling_time':22s} p5 {fmt(st['p5'])}  p50 {fmt(st['p50'])}  p95 {fmt(st['p95'])}"
      f"  ({st['n_settled']} of {st['n']} settled)")
for k in ("final_position_error", "final_attitude_error", "delta_v"):
    st = s["stats"][k]
    print(f"{k:22s} p5 {st['p5']:.3g}  p50 {st['p50']:.3g}  p95 {st['p95']:.3g}  "
          f"max {st['max']:.3g}  (n = {st['n']})")"""
    ),
    new_markdown_cell(
        """\
The envelope: median and 5-95 % band of the port position error and the attitude error over
the rollouts that did not fail, against the docking thresholds (the CLI writes the same plot
as `envelope.png`)."""
    ),
    new_code_cell(
        """\
env = res.envelope
fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
for ax, name, unit, thr in ((axes[0], "position_error", "m", cr.dock_position),
                            (axes[1], "attitude_error", "rad", cr.dock_attitude)):
    ax.fill_between(env["t"], env[f"{name}_p5"], env[f"{name}_p95"], alpha=0.3,
                    label="5-95 %")
    ax.plot(env["t"], env[f"{name}_p50"], label="median")
    ax.axhline(thr, color="k", ls="--", lw=1, label=f"docking threshold {thr:g} {unit}")
    ax.set_yscale("log")
    ax.set_ylabel(f"{name.replace('_', ' ')} ({unit})")
    ax.legend(fontsize=8)
axes[1].set_xlabel("t (s)")
plt.show()

ok = ~res.classes["failed"]
plt.figure(figsize=(7, 3))
plt.hist(res.metrics["settling_time"][ok], bins=20)
plt.axvline(s["reaching_time_bound_s"], color="r", ls="--", label="fixed-time reaching bound")
plt.xlabel("settling time (s)")
plt.ylabel("rollouts")
plt.legend()
plt.show()"""
    ),
    new_markdown_cell(
        """\
## Reproducible by construction

Rollout `i` draws everything from `fold_in(key(seed), i)` alone, so its result does not
depend on the batch it ran in, the chunk size or the number of devices. A sweep of 32
rollouts is the first half of the sweep above:"""
    ),
    new_code_cell(
        """\
short = montecarlo.run_montecarlo(scn, 32, seed=0, chunk_size=32, quiet=True)
for k in ("final_position_error", "delta_v", "draw_pose_xi"):
    same = np.array_equal(short.metrics[k], res.metrics[k][:32])
    print(k, "identical:", same)
    assert same"""
    ),
    new_markdown_cell(
        """\
## Stored and resumable

With `out=DIR` every chunk is written atomically as it finishes (with `manifest.json`,
`scenario.toml`, then `results.npz`, `summary.json` and the plots). Running the same sweep
again resumes: finished chunks are verified and skipped (here: no chunk runs the second
time). Another configuration in the same directory is refused."""
    ),
    new_code_cell(
        """\
import os
import tempfile

out = os.path.join(tempfile.mkdtemp(), "sweep")
montecarlo.run_montecarlo(scn, 64, seed=0, chunk_size=32, out=out, quiet=True)
print(sorted(os.listdir(out)))
ran = []
again = montecarlo.run_montecarlo(scn, 64, seed=0, chunk_size=32, out=out, quiet=True,
                                  on_chunk=lambda c, done: ran.append(c))
print("chunks computed on the rerun:", ran)
assert ran == [] and again.summary["n"] == 64"""
    ),
    new_markdown_cell(
        """\
## Scaling up

* More rollouts and the full horizon: `montecarlo.run_montecarlo(Scenario.paper(), 10_000,
  out="runs/mc")`, or `rvdjax montecarlo --n 10000 --out runs/mc`.
* All CPU cores: XLA runs one CPU device on about one core; the CLI exposes one device per
  core (`--cpu-devices`), in Python set
  `XLA_FLAGS=--xla_force_host_platform_device_count=K` before JAX starts. Each chunk is
  sharded over the devices.
* `chunk_size` bounds the memory (rollouts per compiled call); see `docs/performance.md`."""
    ),
]

TUNING = [
    new_markdown_cell(
        """\
# Gradient tuning of the controller

`rvdjax.studies.tune.run` tunes the SMC gains by Adam on Monte Carlo batches of noisy, dispersed
closed-loop rollouts, with `jax.grad` through the whole trajectories (checkpointed, so the
memory stays bounded). The objective per rollout (weights in the `[tune]` section) is

`J = w_p int |port error| dt + w_a int angle dt + w_dv delta_v + w_ti torque_impulse
+ w_fc force_chattering + w_tc torque_chattering
+ w_lim int (actuator excess over tune.force_limit / torque_limit) dt`.

Each step uses fresh rollouts; every few steps the gains are scored on a held-out validation
set and the best validated gains are kept; a separate test set reports the result. A
gradient-free baseline (CMA-ES or random search) gets the same rollout budget. Same code as
`rvdjax tune`.

**Size.** 8 Adam steps of 4 rollouts on an 8 s horizon with `heun`: about a minute on one
core. The learning curve is therefore short and noisy; see the last cell to scale up."""
    ),
    new_code_cell(SETUP + "\n\nfrom rvdjax import tune"),
    new_code_cell(
        SMALL
        + """
BUDGET = ["tune.steps=8", "tune.batch=4", "tune.validation_rollouts=16",
          "tune.validate_every=2", "tune.population=4"]
scn = Scenario.paper().with_overrides(SMALL + BUDGET)
print(scn.tune)"""
    ),
    new_code_cell(
        """\
t0 = time.perf_counter()
res = tune.run(scn, what="gains", method="gradient", out=None, progress=False, quiet=True)
print(f"gradient tuning: {time.perf_counter() - t0:.1f} s (compiles included)")
m = res.metrics
print(f"validation objective {m['validation_objective_initial']:.4g} "
      f"+- {m['validation_objective_initial_stderr']:.2g} -> "
      f"{m['validation_objective_final']:.4g} +- {m['validation_objective_final_stderr']:.2g}")
print(f"held-out test objective {m['test_objective_initial']:.4g} -> "
      f"{m['test_objective_final']:.4g} (paired change "
      f"{m['test_paired_change']['mean']:.3g} +- {m['test_paired_change']['stderr']:.2g}, "
      f"improved on {100 * m['test_paired_change']['fraction_improved']:.0f} % of rollouts)")
print("gains before:", m["gains_initial"])
print("gains after: ", m["gains_final"])"""
    ),
    new_markdown_cell(
        """\
The learning curve: the objective of each training batch (fresh rollouts, so it is noisy)
and of the fixed validation set, against the training rollouts spent."""
    ),
    new_code_cell(
        """\
def curve(history, label, color):
    tr = [r for r in history["train"] if r.get("objective") is not None]
    va = [r for r in history["validation"] if r.get("objective") is not None]
    plt.plot([r["rollouts"] for r in tr], [r["objective"] for r in tr], ".-", lw=0.8,
             alpha=0.5, color=color, label=f"{label}: training batch")
    plt.errorbar([r["rollouts"] for r in va], [r["objective"] for r in va],
                 yerr=[r["stderr"] or 0 for r in va], fmt="o-", capsize=2, color=color,
                 label=f"{label}: validation")

plt.figure(figsize=(7, 4))
curve(res.history, "Adam", "C0")
plt.xlabel("training rollouts")
plt.ylabel("objective J")
plt.legend()
plt.show()"""
    ),
    new_markdown_cell(
        """\
## Against a gradient-free baseline

Random search (or `method="cmaes"`) on the same objective, seeds and rollout budget
(`steps * batch` training rollouts: `steps // population` generations of `population`
candidates, each scored on the same batch)."""
    ),
    new_code_cell(
        """\
base = tune.run(scn, what="gains", method="random", out=None, progress=False, quiet=True)
b = base.metrics
print(f"random search: validation {b['validation_objective_initial']:.4g} -> "
      f"{b['validation_objective_final']:.4g}; test {b['test_objective_initial']:.4g} -> "
      f"{b['test_objective_final']:.4g}; training rollouts {b['training_rollouts']} "
      f"(Adam: {m['training_rollouts']})")
assert b["training_rollouts"] == m["training_rollouts"]  # the same budget"""
    ),
    new_markdown_cell(
        """\
## Use the tuned gains

`tune.tuned_scenario` returns the scenario with the tuned `[controller]` gains (the CLI
writes it as `tuned.toml`); simulate both on the same noise key."""
    ),
    new_code_cell(
        """\
from rvdjax.sim.setup import evaluate, setup

tuned = tune.tuned_scenario(scn, res.theta)
rows = {}
for name, s in (("default", scn), ("tuned", tuned)):
    ev = jax.device_get(evaluate(setup(s.with_overrides(["criteria.reach_band=0.1"])),
                                 jax.random.key(7), surface=False))
    tr, rows[name] = ev.trajectory, {k: float(v) for k, v in ev.metrics.items() if np.ndim(v) == 0}
    plt.semilogy(np.asarray(tr.t), np.linalg.norm(np.asarray(tr.rel_position), axis=-1),
                 label=name)
plt.xlabel("t (s)")
plt.ylabel("|port error| (m)")
plt.legend()
plt.show()
for k in ("position_settling_time", "attitude_settling_time", "delta_v", "force_chattering"):
    print(f"{k:24s} default {rows['default'][k]:10.4g}   tuned {rows['tuned'][k]:10.4g}")"""
    ),
    new_markdown_cell(
        """\
## Scaling up

* `rvdjax tune --out runs/tune` uses the `[tune]` defaults (200 steps of 32 rollouts,
  128 validation rollouts, the full horizon); `--quick` is a small demonstration budget.
  Rerunning the same command resumes from `checkpoint.npz`.
* `--method cmaes` / `random` for the baselines; `--what network` tunes the gain network of
  the NN-tuned SMC instead of the static gains.
* Memory: `tune.record_every = 0` gives gradient memory ~ sqrt(horizon) (see
  `docs/performance.md`); `tune.horizon` truncates the training horizon (validation always
  uses the full one: a short training horizon can tune for the transient only)."""
    ),
]

NOTEBOOKS = {
    "01_quick_start.ipynb": QUICK_START,
    "02_monte_carlo.ipynb": MONTE_CARLO,
    "03_gradient_tuning.ipynb": TUNING,
}

METADATA = {
    "kernelspec": {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"},
    "language_info": {"name": "python"},
}


def notebook(cells) -> nbformat.NotebookNode:
    nb = new_notebook(cells=cells, metadata=METADATA)
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{i:02d}"  # stable ids: regenerating gives the same file
    return nb


def render(name: str) -> str:
    return nbformat.writes(notebook(NOTEBOOKS[name])) + "\n"


def main() -> int:
    for name in NOTEBOOKS:
        path = HERE / name
        nb = notebook(NOTEBOOKS[name])
        nbformat.validate(nb)
        path.write_text(render(name), "utf-8")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
