"""Gain tuning by gradients through whole noisy trajectories vs the alternatives (issue 7).

On one held-out Monte Carlo set (``tune.test_seed``, ``--n`` rollouts, >= 1000 in full mode;
the paper scenario's dispersions and noise), compare

1. the default gains (``[controller]``),
2. the paper's NN-tuned SMC (networks trained offline by ``rvdjax.studies.nn_training``),
3. gradient-tuned static gains (``rvdjax.tune``, Adam through whole rollouts),
4. the gradient-tuned gain network (starting from 2.),
5. the gain network warm-started at 3.: fresh networks (zero output layer, persistence
   estimator, so the online update is 0 too) around the tuned static gains, which it starts
   from exactly, trained by gradient; and, for the same total budget, the static gains of 3.
   trained as many steps again, at the learning rate of 3. and at a tenth of it (the
   network's output bias alone can move the gains as constants): the network's paired change
   against the better of those is what a state-dependent schedule adds,
6. the gradient-free baseline (``tune.baseline``: CMA-ES or random search) on the static
   gains, at the same training-rollout budget as 3.,

on the tuning objective (full-rate quadrature, full horizon), its paired change against the
default gains (same rollouts), the success rate, settling-time percentiles, delta-V and
chattering. Writes ``table.md``, ``results.json`` and ``objective_vs_rollouts.png`` (the
validation objective of each tuning run against the training rollouts it spent) into
``--out``; every tuning run keeps its own resumable directory there, so a rerun continues.

Options: ``--quick`` (``rvdjax.tune.quick_overrides`` and 64 test rollouts), ``--variance N``
(the gradient estimator's variance per rollout, plain / antithetic / control variate, from
``N`` rollouts and their mirrors), ``--variance-arms SEEDS`` (the gains tuned at one budget
with each variance reduction from SEEDS training seeds, on the held-out set),
``--warm-seeds SEEDS`` (the warm start repeated with SEEDS training seeds), ``--memory``
(XLA's peak-memory estimate of one gradient step of ``--memory-batch`` rollouts at several
horizons, with and without checkpointing, and one measured run at the default horizon),
``--gradient-horizons`` (norm and spread of the per-rollout gradient at several training
horizons: do full-horizon gradients explode?), ``--skip-network``, ``--only-measurements``.

    python experiments/gain_tuning.py --quick --out out/gain_tuning_quick
    python experiments/gain_tuning.py --out out/gain_tuning           # full (slow on a CPU)
    python experiments/gain_tuning.py --preset realistic --quick --set tune.horizon=0 \
        --out out/gain_tuning_realistic      # the flight-like preset, whole-approach training
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from rvdjax import montecarlo, tune
from rvdjax.config import PRESETS, Scenario, preset
from rvdjax.io import json_value


def _stat_line(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    if not ok.all():
        return {"mean": math.inf, "stderr": None, "n_nonfinite": int((~ok).sum())}
    return {
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "stderr": float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0,
        "n_nonfinite": 0,
    }


def _evaluate(scn, what, nets, theta, n, chunk):
    """Test-set evaluation at full rate (objective quadrature and metrics every period)."""
    problem = tune.make_problem(scn, what, nets, record_every=1, checkpoint=False)
    t0 = time.perf_counter()
    res = tune.evaluate(problem, theta, scn.tune.test_seed, n, chunk=chunk)
    res["_wall_s"] = time.perf_counter() - t0
    return res


def _row(name, res, base, disp, extra):
    summ = montecarlo.summarize(res, disp)
    st = summ["stats"]
    d = np.asarray(res["objective"], np.float64) - np.asarray(base["objective"], np.float64)
    row = {
        "method": name,
        "objective": _stat_line(res["objective"]),
        "change_vs_default": _stat_line(d),
        "fraction_improved_vs_default": float(np.mean(d < 0)) if np.isfinite(d).all() else None,
        "terms_mean": dict(zip(tune.TERMS, np.mean(res["terms"], axis=0).tolist(), strict=True)),
        "success_rate": summ["success_rate"],
        "n_failed": summ["n_failed"],
        "settling_time": {k: st["settling_time"][k] for k in ("p5", "p50", "p95")},
        "n_not_settled": st["settling_time"]["n_not_settled"],
        "delta_v": {k: st["delta_v"][k] for k in ("p5", "p50", "p95")},
        "force_chattering": {k: st["force_chattering"][k] for k in ("p5", "p50", "p95")},
        "max_force_p95": st["max_force"]["p95"],
        "eval_wall_s": res["_wall_s"],
    }
    row.update(extra)
    return row


def _logger(quiet: bool):
    """``log(msg)``: the experiment's progress line on stderr, unless ``quiet``."""

    def log(msg):
        if not quiet:
            print(f"gain_tuning: {msg}", file=sys.stderr, flush=True)

    return log


def _fmt(x, p=4):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{p}g}"


def _markdown(rows, n, scn) -> str:
    lines = [
        f"Held-out Monte Carlo set: {n} rollouts (seed {scn.tune.test_seed}), horizon "
        f"{scn.sim.horizon:g} s, dt {scn.sim.dt:g} s, noise pose={scn.noise.pose}. Objective: "
        "rvdjax.tune (full-rate quadrature), mean +- standard error; change: paired, same "
        "rollouts as the default gains.",
        "",
        "| method | objective | change vs default | improved | success | settling p50 / p95 "
        "(s) | delta-V p50 (m/s) | force chattering p50 (N/s) | training rollouts | "
        "tuning wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        o, c = r["objective"], r["change_vs_default"]
        st = r["settling_time"]
        lines.append(
            f"| {r['method']} | {_fmt(o['mean'])} +- {_fmt(o.get('stderr'), 2)} | "
            f"{_fmt(c['mean'])} +- {_fmt(c.get('stderr'), 2)} | "
            f"{_fmt(r['fraction_improved_vs_default'], 3)} | {_fmt(r['success_rate'], 3)} | "
            f"{_fmt(st['p50'], 3)} / {_fmt(st['p95'], 3)} | {_fmt(r['delta_v']['p50'])} | "
            f"{_fmt(r['force_chattering']['p50'])} | {r.get('training_rollouts', 0)} | "
            f"{_fmt(r.get('tuning_wall_s'), 3)} |"
        )
    for r in rows:
        if "change_vs_tuned_gains" in r:
            c = r["change_vs_tuned_gains"]
            lines += [
                "",
                f"{r['method']}: paired change against the better of the gradient-tuned gains "
                f"continued for the same budget {_fmt(c['mean'])} +- {_fmt(c.get('stderr'), 2)} "
                "(same test rollouts; negative: the state-dependent schedule helps).",
            ]
    return "\n".join(lines) + "\n"


def _plot(curves, hlines, path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, hist in curves.items():
        va = [r for r in hist["validation"] if r.get("objective") is not None]
        x = np.asarray([r["rollouts"] for r in va], float)
        y = np.asarray([r["objective"] for r in va], float)
        e = np.asarray([r.get("stderr") or 0.0 for r in va], float)
        ax.errorbar(x, y, yerr=e, fmt="o-", ms=3, capsize=2, label=name)
    for i, (name, v) in enumerate(hlines.items()):
        ax.axhline(v, ls=["--", ":", "-."][i % 3], color="0.4", lw=1, label=name)
    ax.set_xlabel("training rollouts spent")
    ax.set_ylabel("validation objective (mean)")
    ax.set_title("objective vs rollouts (validation set)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path)


def compare(scn: Scenario, out: Path, n: int, chunk: int, skip_network: bool, quiet: bool):
    disp = scn.criteria
    rows, curves, hlines = [], {}, {}
    t = scn.tune

    log = _logger(quiet)

    base_problem = tune.make_problem(scn, "gains")
    theta0 = tune.initial_theta(base_problem)
    log(f"evaluating the default gains on {n} held-out rollouts")
    base = _evaluate(scn, "gains", None, theta0, n, chunk)
    rows.append(_row("default gains", base, base, disp, {"training_rollouts": 0}))

    nets = None
    if not skip_network:
        from rvdjax import networks, nn_training

        path = out / "nn_paper" / "networks.npz"
        t0 = time.perf_counter()
        if path.exists():
            nets, _ = networks.load(path, hidden=scn.nn.hidden)
        else:
            log("offline training of the paper's NN-SMC networks (rvdjax.studies.nn_training)")
            nets, report = nn_training.train(scn, verbose=not quiet)
            path.parent.mkdir(parents=True, exist_ok=True)
            networks.save(path, nets, meta={"report": report})
        nn_wall = time.perf_counter() - t0
        pnet = tune.make_problem(scn, "network", nets)
        res = _evaluate(scn, "network", nets, tune.initial_theta(pnet), n, chunk)
        rows.append(
            _row(
                "paper NN-SMC (offline)",
                res,
                base,
                disp,
                {"training_rollouts": 0, "offline_training_wall_s": nn_wall},
            )
        )

    runs = [("gradient-tuned gains", "gains", "gradient", "gains_gradient")]
    if not skip_network:
        runs.append(("gradient-tuned gain network", "network", "gradient", "network_gradient"))
    runs.append((f"{t.baseline} (gradient-free) gains", "gains", t.baseline, f"gains_{t.baseline}"))
    for label, what, method, sub in runs:
        log(f"{label}: tuning into {out / sub}")
        t0 = time.perf_counter()
        r = tune.run(scn, what=what, method=method, nets=nets, out=out / sub, quiet=quiet)
        wall = time.perf_counter() - t0
        m = r.metrics
        res = _evaluate(scn, what, nets if what == "network" else None, r.theta, n, chunk)
        rows.append(_row(label, res, base, disp, _tuning_extra(m, wall)))
        curves[label] = r.history
        if "default gains" not in hlines and what == "gains":
            hlines["default gains"] = m["validation_objective_initial"]
        if what == "network":
            hlines["paper NN-SMC"] = m["validation_objective_initial"]
        if method == "gradient" and what == "gains" and not skip_network:
            rows += _warm_start(scn, r.theta, m["training_rollouts"], out, n, chunk, base, curves,
                                quiet, log)  # fmt: skip
    return rows, curves, hlines


def _tuning_extra(m: dict, wall: float, spent: int = 0) -> dict:
    """A tuning run's columns of the table from its metrics ``m`` (``spent``: the training
    rollouts of the run it continues)."""
    keys = ("validation_objective_initial", "validation_objective_final", "done", "units")
    return {
        "training_rollouts": spent + m["training_rollouts"],
        "tuning_wall_s": wall,
        **{k: m[k] for k in (*keys, "unit", "stopped_early", "resumed")},
        "gains_final": m.get("gains_final"),
    }


def _warm_start(scn, theta_gains, spent, out, n, chunk, base, curves, quiet, log):
    """Row 5 of the module doc: from the tuned static gains, as many steps again of the gain
    network and of the static gains (the same total budget); the network's paired change
    against the continued gains."""
    tuned = tune.tuned_scenario(scn, theta_gains)
    fresh = tune.load_or_train_networks(tuned, "fresh")  # = rvdjax tune --nets fresh
    slow = tuned.with_overrides([f"tune.learning_rate={scn.tune.learning_rate / 10!r}"])
    arms = (
        ("gradient-tuned gains, continued (same budget)", tuned, "gains", None, "gains_continued"),
        ("the same at a tenth of the learning rate", slow, "gains", None, "gains_continued_lr10"),
        ("gain network warm-started at the tuned gains", tuned, "network", fresh, "network_warm"),
    )  # fmt: skip
    rows, results = [], []
    for label, arm, what, nets, sub in arms:
        log(f"{label}: tuning into {out / sub}")
        t0 = time.perf_counter()
        r = tune.run(arm, what=what, nets=nets, out=out / sub, quiet=quiet)
        wall = time.perf_counter() - t0
        m = r.metrics
        res = _evaluate(tuned, what, nets, r.theta, n, chunk)
        results.append(np.asarray(res["objective"], np.float64))
        val = [{**v, "rollouts": v["rollouts"] + spent} for v in r.history["validation"]]
        curves[label] = {"validation": val}  # on the same axis as the run it continues
        rows.append(_row(label, res, base, scn.criteria, _tuning_extra(m, wall, spent)))
    best = min(results[:-1], key=np.mean)  # the better constant-gain continuation
    rows[-1]["change_vs_tuned_gains"] = _stat_line(results[-1] - best)
    return rows


def warm_start_seeds(scn: Scenario, out: Path, n: int, chunk: int, seeds: int, quiet: bool):
    """The warm start (row 5) repeated with ``seeds`` training seeds of its three arms
    (``tune.seed = 1 ...``; 1 is the comparison's), all from the same gradient-tuned gains
    (the comparison's run, resumed or made in ``out / "gains_gradient"``): per seed the
    network's paired change against the better continuation, then mean +- standard error
    across seeds (the spread of one optimisation path, which a test set's s.e. leaves out)."""

    log = _logger(quiet)

    r = tune.run(scn, what="gains", out=out / "gains_gradient", quiet=quiet)
    spent = r.metrics["training_rollouts"]
    base = _evaluate(scn, "gains", None, tune.initial_theta(tune.make_problem(scn, "gains")), n,
                     chunk)  # fmt: skip
    per_seed = []
    for seed in range(1, seeds + 1):
        s = scn.with_overrides([f"tune.seed={seed}"])
        sub = out if seed == 1 else out / f"warm_seed{seed}"
        rows = _warm_start(s, r.theta, spent, sub, n, chunk, base, {}, quiet, log)
        per_seed.append(
            {
                "seed": seed,
                "objectives": {x["method"]: x["objective"]["mean"] for x in rows},
                "network_change_vs_better_continuation": rows[-1]["change_vs_tuned_gains"],
            }
        )
    changes = np.asarray([x["network_change_vs_better_continuation"]["mean"] for x in per_seed])
    return {"per_seed": per_seed, "network_change_across_seeds": _stat_line(changes)}


def memory_profile(scn: Scenario, batch: int, horizons, run_default: bool, quiet: bool):
    """XLA's memory estimate of one gradient step (compile only) and one measured run."""
    from rvdjax import bench

    out = []
    theta = None
    for h, rec_every, ck in horizons:
        s = scn.replace(sim={"horizon": h})
        problem = tune.make_problem(s, "gains", record_every=rec_every, checkpoint=ck)
        theta = tune.initial_theta(problem)
        idx = jnp.arange(batch, dtype=jnp.int32)
        key = jax.random.key(s.tune.seed)
        t0 = time.perf_counter()
        lowered, args = tune.lower_loss_and_grad(theta, problem, key, idx, 1.0)
        compiled = lowered.compile()
        mem = bench.xla_memory(compiled)
        rec = {
            "horizon_s": h,
            "n_steps": problem.sim.n_steps,
            "record_every": problem.sim.save_every,
            "checkpoint": ck,
            "batch": batch,
            "xla_temp_mb": mem["temp_bytes"] / 2**20,
            "xla_peak_mb": mem["peak_bytes"] / 2**20,
            "compile_s": time.perf_counter() - t0,
        }
        if run_default and h == scn.sim.horizon and ck:  # the default and the sqrt one
            rss0 = bench.rss_mb()
            have = bench.reset_peak_rss()
            t1 = time.perf_counter()
            (_, (J, _)), g = jax.block_until_ready(compiled(*args))
            rec.update(
                run_s=time.perf_counter() - t1,
                rss_before_mb=rss0,
                run_peak_rss_mb=bench.peak_rss_since_reset_mb() if have else None,
                grad_finite=bool(np.all(np.isfinite(ravel_pytree(g)[0]))),
            )
        out.append(rec)
        if not quiet:
            print(f"memory: {rec}", file=sys.stderr, flush=True)
        del compiled
    return out


def gradient_horizons(scn: Scenario, horizons, n: int, quiet: bool, what="gains", nets=None):
    """Per-rollout gradient statistics at theta0 for several training horizons."""
    out = []
    for h in horizons:
        s = scn.replace(sim={"horizon": h})
        problem = tune.make_problem(s, what, nets)
        theta = tune.initial_theta(problem)
        key = jax.random.key(s.tune.seed)
        gs, Js = [], []
        t0 = time.perf_counter()
        for i in range(n):
            (_, (J, _)), g = tune.loss_and_grad(theta, problem, key, jnp.asarray([i]), 1.0)
            gs.append(np.asarray(ravel_pytree(g)[0]))
            Js.append(float(J[0]))
        G = np.stack(gs)
        norms = np.linalg.norm(G, axis=1)
        mean = G.mean(0)
        rec = {
            "what": what,
            "horizon_s": h,
            "rollouts": n,
            "grad_norms": norms.tolist(),
            "objective_mean": float(np.mean(Js)),
            "grad_norm_median": float(np.median(norms)),
            "grad_norm_max": float(norms.max()),
            "mean_grad_norm": float(np.linalg.norm(mean)),
            # signal-to-noise of the batch gradient: |mean| / (spread / sqrt(n))
            "snr": float(np.linalg.norm(mean) / (np.linalg.norm(G.std(0, ddof=1)) / math.sqrt(n))),
            "relative_grad_norm_median": float(np.median(norms) / np.mean(Js)),
            "finite": bool(np.all(np.isfinite(G))),
            "wall_s": time.perf_counter() - t0,
        }
        out.append(rec)
        if not quiet:
            print(f"gradient horizon: {rec}", file=sys.stderr, flush=True)
    return out


def _draw_matrix(scn: Scenario, seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Z [n, d], mean [d])``: the scalar dispersion draws of rollouts ``0 .. n-1`` (pose,
    twist, mass, inertia, disturbance scale and phase; constant columns dropped) and their
    known means, the regressors of a linear control variate."""
    draws = montecarlo.make_draws(scn)
    dr = jax.vmap(lambda i: draws(montecarlo.rollout_key(seed, i)))(jnp.arange(n))
    d, mm = scn.dispersion, scn.mismatch
    mid = lambda lo, hi: 0.5 * (lo + hi)
    cols = [
        (np.asarray(dr["pose_xi"]), np.zeros(6)),
        (np.asarray(dr["twist"]), np.zeros(6)),
        (np.asarray(dr["mass_factor"])[:, None], [mm.mass_factor]),
        (np.asarray(dr["inertia_factor"])[:, None], [mm.inertia_factor]),
        (np.asarray(dr["disturbance_scale"])[:, None], [mid(*d.disturbance_scale)]),
        (np.asarray(dr["disturbance_phase"])[:, None], [mid(*d.disturbance_phase)]),
    ]
    Z = np.concatenate([c for c, _ in cols], axis=1)
    mu = np.concatenate([np.asarray(m, float) for _, m in cols])
    keep = Z.std(0) > 0
    return Z[:, keep], mu[keep]


def gradient_variance(scn: Scenario, n: int, quiet: bool, what="gains", nets=None) -> dict:
    """The gradient estimator's variance at the initial parameters, per rollout spent, on the
    training problem (``tune.run``'s: training horizon, smooth surrogate): ``n`` rollouts and
    their ``n`` antithetic mirrors, each with its own gradient (``tune.rollout_gradients``).

    * plain: ``tr Cov(g) / B`` for a batch of ``B`` independent rollouts;
    * antithetic: ``B / 2`` pairs, ``tr Cov((g+ + g-) / 2) / (B / 2)``;
    * linear control variate on the dispersion draws (their means are known): the residual
      ``tr Cov(g - beta^T (z - E z))``, ``beta`` fitted on the other half of the rollouts
      (cross-fitted, so no fit to the noise it removes), and the same on the antithetic
      pair means.

    Ratios below 1 are the factor by which the method cuts the variance at equal rollouts
    (the batch it saves); per coordinate too (median), since the trace is led by the largest.
    """
    t = scn.tune
    train_h = t.horizon if t.horizon > 0 else scn.sim.horizon
    problem = tune.make_problem(tune.smooth_surrogate(scn), what, nets, horizon=train_h)
    theta = tune.initial_theta(problem)
    key = jax.random.key(t.seed)
    idx = np.concatenate([np.arange(n), np.arange(n)]).astype(np.int32)
    signs = np.repeat([1.0, -1.0], n)
    t0 = time.perf_counter()
    J, g = tune.rollout_gradients(theta, problem, key, idx, signs=signs)
    G = np.asarray(jax.vmap(lambda x: ravel_pytree(x)[0])(g), np.float64)
    J = np.asarray(J, np.float64)
    wall = time.perf_counter() - t0
    finite = bool(np.all(np.isfinite(G)) and np.all(np.isfinite(J)))
    Gp, Gm = G[:n], G[n:]
    A = 0.5 * (Gp + Gm)
    Z, mu = _draw_matrix(problem.scn, t.seed, n)
    Zc = Z - mu

    def var(X):  # per-coordinate variance of one sample
        return X.var(0, ddof=1)

    def cv_residual(X):
        """Cross-fitted residual of X on the centred draws (halves swap roles)."""
        h = n // 2
        R = np.empty_like(X)
        for fit, use in ((slice(0, h), slice(h, n)), (slice(h, n), slice(0, h))):
            zf = Zc[fit] - Zc[fit].mean(0)
            beta = np.linalg.lstsq(zf, X[fit] - X[fit].mean(0), rcond=None)[0]
            R[use] = X[use] - Zc[use] @ beta
        return R

    v_plain = var(Gp)
    zc = Zc - Zc.mean(0)
    fit = zc @ np.linalg.lstsq(zc, Gp - Gp.mean(0), rcond=None)[0]
    r2 = float(var(fit).sum() / v_plain.sum())  # in sample: an upper bound of what it explains
    live = v_plain > 0  # e.g. a fresh network's hidden layers: no gradient behind a zero output
    per_rollout = {
        "plain": v_plain,
        "antithetic": 2.0 * var(A),  # a pair is 2 rollouts
        "control_variate": var(cv_residual(Gp)),
        "antithetic_and_control_variate": 2.0 * var(cv_residual(A)),
    }
    mean = Gp.mean(0)
    rec = {
        "what": what,
        "horizon_s": train_h,
        "rollouts": 2 * n,
        "parameters": int(G.shape[1]),
        "draw_regressors": int(Z.shape[1]),
        "finite": finite,
        "objective_mean": float(J[:n].mean()),
        "objective_mean_mirrors": float(J[n:].mean()),
        "objective_pair_correlation": float(np.corrcoef(J[:n], J[n:])[0, 1]),
        "draws_in_sample_r2": r2,
        "grad_norm_of_mean": float(np.linalg.norm(mean)),
        "snr_batch": t.batch,
        "wall_s": wall,
    }
    for name, v in per_rollout.items():
        rec[f"{name}_trace_per_rollout"] = float(v.sum())
        rec[f"{name}_variance_ratio"] = float(v.sum() / v_plain.sum())
        rec[f"{name}_variance_ratio_median_coordinate"] = float(np.median(v[live] / v_plain[live]))
        rec[f"{name}_snr"] = float(  # of a batch-`snr_batch` gradient
            np.linalg.norm(mean) / math.sqrt(v.sum() / t.batch)
        )
    if not quiet:
        print(f"gradient variance: {rec}", file=sys.stderr, flush=True)
    return rec


def variance_arms(
    scn: Scenario, out: Path, n: int, chunk: int, seeds: int, quiet: bool
) -> list[dict]:
    """The constant gains tuned by gradient at one rollout budget (``tune.steps *
    tune.batch``) with each variance reduction: plain, antithetic pairs, two accumulated
    micro-batches (half the steps), antithetic with the cosine schedule, antithetic and
    accumulated. Each arm is tuned from ``seeds`` training seeds (``tune.seed = 1 ...``:
    one tuning run is one optimisation path, so the spread across seeds is the comparison's
    noise, not the test set's standard error) and scored on the same held-out set; the
    change is paired against the plain run of the same seed, then averaged over seeds
    (mean +- standard error across seeds)."""
    t = scn.tune
    half = max(1, t.steps // 2)
    arms = (
        ("plain", [], "vr_plain"),
        ("antithetic", ["tune.antithetic=true"], "vr_antithetic"),
        (f"accumulate 2 ({half} steps)", ["tune.accumulate=2", f"tune.steps={half}"], "vr_acc2"),
        ("antithetic + cosine", ["tune.antithetic=true", "tune.lr_schedule=cosine"], "vr_anti_cos"),
        (
            f"antithetic + accumulate 2 ({half} steps)",
            ["tune.antithetic=true", "tune.accumulate=2", f"tune.steps={half}"],
            "vr_anti_acc2",
        ),
    )
    plain: dict[int, np.ndarray] = {}
    rows = []
    for label, sets, sub in arms:
        means, changes, walls, rollouts = [], [], [], None
        for seed in range(1, seeds + 1):
            s = scn.with_overrides([*sets, f"tune.seed={seed}"])
            t0 = time.perf_counter()
            r = tune.run(s, what="gains", out=out / f"{sub}_seed{seed}", quiet=quiet)
            walls.append(time.perf_counter() - t0)
            rollouts = r.metrics["training_rollouts"]
            J = np.asarray(_evaluate(scn, "gains", None, r.theta, n, chunk)["objective"], float)
            plain.setdefault(seed, J)
            means.append(float(J.mean()))
            changes.append(float(np.mean(J - plain[seed])))
        rows.append(
            {
                "method": label,
                "seeds": seeds,
                "objective": _stat_line(np.asarray(means)),
                "change_vs_plain": _stat_line(np.asarray(changes)),
                "objective_per_seed": means,
                "change_per_seed": changes,
                "training_rollouts": rollouts,
                "tuning_wall_s_median": float(np.median(walls)),
            }
        )
    return rows


def _variance_arms_markdown(rows, n) -> str:
    lines = [
        f"Held-out test set: {n} rollouts. Each arm tuned from {rows[0]['seeds']} training "
        "seeds; mean +- standard error across seeds of the held-out mean objective and of its "
        "paired change against the plain run of the same seed.",
        "",
        "| gradient steps | objective | change vs plain | improved seeds | training rollouts |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        o, c = r["objective"], r["change_vs_plain"]
        better = sum(x < 0 for x in r["change_per_seed"])
        lines.append(
            f"| {r['method']} | {_fmt(o['mean'])} +- {_fmt(o.get('stderr'), 2)} | "
            f"{_fmt(c['mean'])} +- {_fmt(c.get('stderr'), 2)} | {better} / {r['seeds']} | "
            f"{r['training_rollouts']} |"
        )
    return "\n".join(lines) + "\n"


def _warm_seeds_markdown(ws) -> str:
    names = list(ws["per_seed"][0]["objectives"])
    lines = [
        "| seed | " + " | ".join(names) + " | network change |",
        "| --- " * (len(names) + 2) + "|",
    ]
    for x in ws["per_seed"]:
        c = x["network_change_vs_better_continuation"]
        vals = " | ".join(_fmt(v) for v in x["objectives"].values())
        lines.append(f"| {x['seed']} | {vals} | {_fmt(c['mean'])} +- {_fmt(c['stderr'], 2)} |")
    c = ws["network_change_across_seeds"]
    lines += ["", f"Across seeds: {_fmt(c['mean'])} +- {_fmt(c['stderr'], 2)}."]
    return "\n".join(lines) + "\n"


def _variance_markdown(recs) -> str:
    lines = [
        "| parameters | estimator | variance per rollout (ratio to plain, trace) | "
        "median coordinate ratio | SNR at the tuning batch |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for r in recs:
        for name in ("plain", "antithetic", "control_variate", "antithetic_and_control_variate"):
            lines.append(
                f"| {r['what']} | {name.replace('_', ' ')} | {r[f'{name}_variance_ratio']:.3f} | "
                f"{r[f'{name}_variance_ratio_median_coordinate']:.3f} | "
                f"{r[f'{name}_snr']:.2f} (batch {r['snr_batch']}) |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=list(PRESETS), default="paper")
    p.add_argument("--config", metavar="FILE", help="a scenario file (its missing keys: --preset)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--n", type=int, default=None, help="held-out rollouts (1000; quick 64)")
    p.add_argument("--chunk", type=int, default=128, help="rollouts per evaluation call")
    p.add_argument("--skip-network", action="store_true")
    p.add_argument("--only-measurements", action="store_true", help="skip the comparison")
    p.add_argument("--memory", action="store_true")
    p.add_argument("--memory-batch", type=int, default=256)
    p.add_argument("--memory-run", action="store_true", help="also run the default horizon")
    p.add_argument("--gradient-horizons", action="store_true")
    p.add_argument(
        "--gradient-horizons-nets",
        metavar="FILE",
        help="also for the gain network of these networks (rvdjax.control.networks checkpoint)",
    )
    p.add_argument(
        "--variance",
        type=int,
        default=0,
        metavar="N",
        help="the gradient estimator's variance from N rollouts and their antithetic mirrors "
        "(plain, antithetic, control variate; gains, and the warm-started network unless "
        "--skip-network); writes variance.md",
    )
    p.add_argument(
        "--variance-arms",
        type=int,
        default=0,
        metavar="SEEDS",
        help="the constant gains tuned at the same budget plain, antithetic, accumulated, "
        "antithetic + cosine, from SEEDS training seeds each; held-out scores "
        "(variance_arms.md)",
    )
    p.add_argument(
        "--warm-seeds",
        type=int,
        default=0,
        metavar="SEEDS",
        help="repeat the warm start's three arms with SEEDS training seeds (warm_seeds.md)",
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", default="out/gain_tuning")
    args = p.parse_args(argv)
    base = preset(args.preset)
    scn = Scenario.load(args.config, base) if args.config else base
    overrides = (tune.quick_overrides(scn) if args.quick else []) + args.set
    if overrides:
        scn = scn.with_overrides(overrides)
    n = args.n or (64 if args.quick else 1000)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {
        "preset": args.preset,
        "scenario_overrides": overrides,
        "n_test": n,
        "quick": args.quick,
        "device": str(jax.devices()[0]),
    }
    if not args.only_measurements:
        rows, curves, hlines = compare(scn, out, n, args.chunk, args.skip_network, args.quiet)
        results["table"] = rows
        (out / "table.md").write_text(_markdown(rows, n, scn))
        _plot(curves, hlines, out / "objective_vs_rollouts.png")
        print(_markdown(rows, n, scn))
    H = scn.sim.horizon
    if args.memory:
        hs = [
            (H / 4, 0, True),
            (H / 2, 0, True),
            (H, 0, True),
            (H / 4, 1, True),
            (H / 2, 1, True),
            (H, 1, True),
            (H / 20, 1, False),
            (H / 10, 1, False),
        ]
        results["memory"] = memory_profile(scn, args.memory_batch, hs, args.memory_run, args.quiet)
    if args.gradient_horizons:
        hs = [h for h in (1.0, 2.0, 5.0, 10.0, 20.0) if h <= H]
        results["gradient_horizons"] = gradient_horizons(scn, hs, 8, args.quiet)
        if args.gradient_horizons_nets:
            from rvdjax import networks

            nets, _ = networks.load(args.gradient_horizons_nets, hidden=scn.nn.hidden)
            results["gradient_horizons"] += gradient_horizons(
                scn, hs, 8, args.quiet, "network", nets
            )
    if args.variance:
        recs = [gradient_variance(scn, args.variance, args.quiet)]
        if not args.skip_network:
            recs.append(
                gradient_variance(
                    scn,
                    args.variance,
                    args.quiet,
                    "network",
                    tune.load_or_train_networks(scn, "fresh"),
                )
            )
        results["gradient_variance"] = recs
        (out / "variance.md").write_text(_variance_markdown(recs))
        print(_variance_markdown(recs))
    if args.warm_seeds:
        ws = warm_start_seeds(scn, out, n, args.chunk, args.warm_seeds, args.quiet)
        results["warm_start_seeds"] = ws
        (out / "warm_seeds.md").write_text(_warm_seeds_markdown(ws))
        print(_warm_seeds_markdown(ws))
    if args.variance_arms:
        rows = variance_arms(scn, out, n, args.chunk, args.variance_arms, args.quiet)
        results["variance_arms"] = rows
        (out / "variance_arms.md").write_text(_variance_arms_markdown(rows, n))
        print(_variance_arms_markdown(rows, n))
    (out / "results.json").write_text(
        json.dumps(json_value(results), indent=2, allow_nan=False) + "\n"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
