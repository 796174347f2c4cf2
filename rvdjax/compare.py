"""Fixed-time SMC vs NN-tuned SMC on the paper scenario: figures, Monte Carlo metrics, claims.

``rvdjax compare [--quick | --full] --out DIR`` (or :func:`run`):

1. trains the networks of ``rvdjax.nn`` offline (default budget of the ``[nn]`` section, small
   enough for a few minutes on 2 CPU cores; ``--full``: 64 rollouts per scenario and 10 000
   optimizer steps per network; ``--checkpoint FILE``: load instead of training);
2. runs both controllers on the same ``n`` (default 100) measurement-noise realisations of the
   scenario (the paper's experiment: one scenario, noise on; rollout ``i`` uses the key
   ``fold_in(key(seed), i)`` for both controllers, so the comparison is paired), one
   ``jit(vmap(simulate))`` call per controller; unless ``--no-ablation`` also the NN-SMC with
   its online adaptation off (offline-trained gains only);
3. writes into DIR: ``metrics.json`` (per-controller statistics with 95 % bootstrap confidence
   intervals of the mean, paired NN-SMC - SMC differences, the claims check, the training
   report, criteria, timings), the paper's figures side by side, (a) SMC and (b) NN-SMC, for
   rollout 0 (``fig2_position.png``, ``fig3_attitude.png``, ``fig4_force.png``,
   ``fig5_torque.png``, ``sliding_variable.png``) plus ``gains.png`` (the NN-SMC's reaching
   gains), ``trajectory_smc.npz``, ``trajectory_nn_smc.npz``, ``nn_checkpoint.npz``,
   ``config.toml``.

Per-rollout metrics (:func:`rollout_metrics`; times are recorded sample times):

* ``settling_time``: first time after which the port position error stays below
  ``settle_position`` (m) *and* the attitude error below ``settle_attitude`` (rad), including
  the final state (``inf``: not settled at the end);
* ``reach_time``: first time after which ``max_i |s_i|`` stays below ``reach_threshold``
  (under the paper's noise the measured ``s`` never goes to 0: the default band 1.5 is about
  5 standard deviations of its steady-state noise);
* steady-state error: ``final_position_error`` (m), ``final_attitude_error`` (rad) and their
  RMS over the last quarter of the horizon (``ss_position_rms``, ``ss_attitude_rms``);
* ``chattering``: total variation of ``[torque; force]`` per second after the fixed-time
  reaching bound (``Trajectory.chattering``, N/s + N m/s);
* ``roughness`` (control smoothness, lower is smoother; dimensionless): after the reaching
  bound, ``sqrt(mean ||u_k+1 - u_k||^2) / sqrt(mean ||u_k||^2)``, ``u = [torque; force]``: 0
  for a constant control, ``sqrt(2)`` for white noise. It does not reward using less control,
  which ``chattering`` does;
* ``delta_v`` (m/s), ``torque_impulse`` (N m s), ``max_force`` (N), ``max_torque`` (N m).

Claims (:func:`claims`), each with its numbers and a verdict from the 95 % CI of the paired
mean difference NN-SMC - SMC (``reproduced`` if it excludes 0 in the paper's direction,
``contradicted`` if it excludes 0 in the other, else ``not significant``; the relative size
of the difference is reported beside it, ``negligible`` below 5 % of the SMC's mean):

1. "s converges within 4 s with NN-SMC": share of NN-SMC rollouts with ``reach_time <= 4 s``;
   reproduced if its Wilson 95 % lower bound is at least 0.9;
2. "conventional SMC chatters after reaching, NN-SMC less": ``chattering``;
3. "NN-SMC control is smoother": ``roughness``;
4. "NN-SMC converges faster": ``settling_time`` (a rollout that never settles counts as the
   end of the horizon in the paired difference; the counts are reported).

The Monte Carlo above varies the measurement noise only, with a batch runner of its own
(``rvdjax.montecarlo``'s rollouts return no control history, which the smoothness metric
needs). ``--dispersed`` adds a sweep of both controllers through
``rvdjax.montecarlo.run_montecarlo`` (the NN-SMC registered as ``"nn_smc"`` by
``rvdjax.nn_smc.register_montecarlo``): the ``[dispersion]`` draws of initial pose and twist,
model mismatch and disturbance, identical per rollout index for both controllers; its
statistics go to ``metrics.json["dispersed"]``.

``--quick`` (tests): 5 s horizon, Euler steps, 4 hidden units, 2 + 1 rollouts per scenario,
50 optimizer steps, 8 rollouts per controller; not for numbers.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from rvdjax._io import atomic_write_json
from rvdjax.cli import TRAJECTORY_KEYS

__all__ = [
    "QUICK_OVERRIDES",
    "FULL_OVERRIDES",
    "METRICS",
    "rollout_metrics",
    "mean_ci",
    "paired_ci",
    "wilson_interval",
    "claims",
    "run",
    "register_cli",
    "run_cli",
]

#: ``--quick``: for tests, not for numbers (short horizon, Euler steps, tiny networks and
#: training budget, 8 rollouts).
QUICK_OVERRIDES = (
    "sim.horizon=5.0",
    'sim.solver="euler"',
    "nn.hidden=4",
    "nn.train_rollouts=2",
    "nn.heldout_rollouts=1",
    "nn.train_steps=50",
)
QUICK_N = 8
#: ``--full``: the full training budget.
FULL_OVERRIDES = ("nn.train_rollouts=64", "nn.train_steps=10000")

#: Metric name -> (unit, lower is better).
METRICS = {
    "settling_time": "s",
    "reach_time": "s",
    "final_position_error": "m",
    "final_attitude_error": "rad",
    "ss_position_rms": "m",
    "ss_attitude_rms": "rad",
    "chattering": "N/s + N m/s",
    "roughness": "-",
    "delta_v": "m/s",
    "torque_impulse": "N m s",
    "max_force": "N",
    "max_torque": "N m",
}
TIMES = ("settling_time", "reach_time")
CLAIM_TIME = 4.0
LEVEL = 0.95
N_BOOT = 2000

LABELS = {"smc": "SMC", "nn_smc": "NN-SMC", "nn_smc_offline": "NN-SMC (offline gains only)"}


# ------------------------------------------------------------------------------ metrics


def _settle(t: np.ndarray, err: np.ndarray, thr: float) -> np.ndarray:
    """Per row of ``err [n, N]``: first time after the last sample with ``err >= thr`` (NaN
    counts as above); ``t[0]`` if none, ``inf`` if the last sample is above."""
    above = ~(err < thr)
    n, N = err.shape
    any_above = above.any(axis=1)
    last = N - 1 - np.argmax(above[:, ::-1], axis=1)
    after = t[np.minimum(last + 1, N - 1)]
    out = np.where(any_above, after, t[0]).astype(float)
    return np.where(above[:, -1], np.inf, out)


def rollout_metrics(
    traj: Mapping[str, Any] | Any,
    *,
    settle_position: float,
    settle_attitude: float,
    reach_threshold: float,
    chatter_start: float,
    tail_fraction: float = 0.25,
) -> dict[str, np.ndarray]:
    """Per-rollout metrics (module doc) of a batch of trajectories (arrays ``[n, N, ...]``).

    ``traj``: a batched ``Trajectory`` or a mapping with its fields. Returns ``{name: [n]}``.
    """
    g = (
        (lambda k: np.asarray(traj[k]))
        if isinstance(traj, Mapping)
        else (lambda k: np.asarray(getattr(traj, k)))
    )
    t = g("t")
    t = t[0] if t.ndim == 2 else t
    dt = t[1] - t[0] if t.shape[0] > 1 else 0.0
    t_ext = np.append(t, t[-1] + dt)
    pos = np.linalg.norm(g("rel_position"), axis=-1)
    att = g("attitude_error")
    pos_f = np.linalg.norm(g("final_rel_position"), axis=-1)
    att_f = g("final_attitude_error")
    pos_x = np.concatenate([pos, pos_f[:, None]], axis=1)
    att_x = np.concatenate([att, att_f[:, None]], axis=1)
    settle = np.maximum(
        _settle(t_ext, pos_x, settle_position), _settle(t_ext, att_x, settle_attitude)
    )
    smax = np.max(np.abs(g("s")), axis=-1)
    reach = _settle(t, smax, reach_threshold)
    tail = t >= t[-1] - tail_fraction * (t[-1] - t[0] + dt) + 0.5 * dt
    u = np.concatenate([g("torque"), g("force")], axis=-1)
    late = t >= chatter_start
    if late.sum() < 2:
        late = np.ones_like(late)
    ul = u[:, late]
    du = np.diff(ul, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rough = np.sqrt(np.mean(np.sum(du * du, -1), -1)) / np.sqrt(
            np.mean(np.sum(ul * ul, -1), -1)
        )
    return {
        "settling_time": settle,
        "reach_time": reach,
        "final_position_error": pos_f,
        "final_attitude_error": att_f,
        "ss_position_rms": np.sqrt(np.mean(pos[:, tail] ** 2, axis=1)),
        "ss_attitude_rms": np.sqrt(np.mean(att[:, tail] ** 2, axis=1)),
        "chattering": g("chattering"),
        "roughness": rough,
        "delta_v": g("delta_v"),
        "torque_impulse": g("torque_impulse"),
        "max_force": np.max(np.linalg.norm(g("force"), axis=-1), axis=1),
        "max_torque": np.max(np.linalg.norm(g("torque"), axis=-1), axis=1),
    }


# ----------------------------------------------------------------------------- statistics


def _boot_means(x: np.ndarray, n_boot: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.shape[0], size=(n_boot, x.shape[0]))
    return x[idx].mean(axis=1)


def mean_ci(x, *, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0) -> dict[str, Any]:
    """Mean, median and percentile-bootstrap CI of the mean over the finite values of ``x``.

    ``n``: finite values used; ``n_inf``: infinite ones (never settled / reached), ``n_nan``.
    """
    x = np.asarray(x, dtype=float).ravel()
    fin = x[np.isfinite(x)]
    out: dict[str, Any] = {
        "n": int(fin.size),
        "n_inf": int(np.isinf(x).sum()),
        "n_nan": int(np.isnan(x).sum()),
    }
    if fin.size == 0:
        return {**out, "mean": None, "ci": [None, None], "median": None, "p5": None, "p95": None}
    bm = _boot_means(fin, n_boot, seed)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(bm, [a, 1.0 - a])
    p5, p50, p95 = np.percentile(fin, [5, 50, 95])
    return {
        **out,
        "mean": float(fin.mean()),
        "ci": [float(lo), float(hi)],
        "median": float(p50),
        "p5": float(p5),
        "p95": float(p95),
    }


def paired_ci(
    a, b, *, censor: float | None = None, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0
) -> dict:
    """Mean of ``b - a`` over the pairs where both are finite, with its bootstrap CI.

    ``censor``: replace ``+inf`` (never settled) by this value first (the end of the
    horizon), so such rollouts count as the slowest instead of being dropped; the counts
    ``n_censored_a``, ``n_censored_b`` are reported (a difference involving a censored value
    is a bound in magnitude, with the right sign).
    """
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    extra = {}
    if censor is not None:
        extra = {"n_censored_a": int(np.sum(a == np.inf)), "n_censored_b": int(np.sum(b == np.inf))}
        a = np.where(a == np.inf, censor, a)
        b = np.where(b == np.inf, censor, b)
    ok = np.isfinite(a) & np.isfinite(b)
    d = b[ok] - a[ok]
    r = mean_ci(d, level=level, n_boot=n_boot, seed=seed)
    r["n_pairs"] = int(ok.sum())
    r["n_excluded"] = int((~ok).sum())
    r.update(extra)
    return r


def wilson_interval(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``."""
    if n == 0:
        return (0.0, 1.0)
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    p = k / n
    den = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def _verdict(diff: Mapping[str, Any]) -> str:
    lo, hi = diff["ci"]
    if lo is None:
        return "not testable (no finite pairs)"
    if hi < 0:
        return "reproduced"
    if lo > 0:
        return "contradicted"
    return "not significant"


def _effect(rel) -> str | None:
    """Size of a relative difference: negligible < 5 % <= small < 20 % <= large."""
    if rel is None:
        return None
    a = abs(rel)
    return "negligible (< 5 %)" if a < 0.05 else "small (5-20 %)" if a < 0.2 else "large (>= 20 %)"


def _fmt(x, unit="", digits=4) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float) and not math.isfinite(x):
        return "never"
    return f"{x:.{digits}g}{(' ' + unit) if unit and unit != '-' else ''}"


def _ci_text(st: Mapping[str, Any], unit: str) -> str:
    lo, hi = st["ci"]
    txt = f"{_fmt(st['mean'], unit)} [{_fmt(lo)}, {_fmt(hi)}]"
    if st.get("n_inf"):
        txt += f" ({st['n_inf']} never)"
    return txt


def claims(
    per: Mapping[str, Mapping[str, np.ndarray]],
    stats: Mapping[str, Any],
    diffs: Mapping[str, Any],
    *,
    claim_time: float = CLAIM_TIME,
) -> list[dict]:
    """The paper's four claims checked against the measured metrics (module doc)."""
    nn, smc = per["nn_smc"], per["smc"]
    out = []

    n = int(nn["reach_time"].size)
    k = int(np.sum(nn["reach_time"] <= claim_time))
    k_smc = int(np.sum(smc["reach_time"] <= claim_time))
    lo, hi = wilson_interval(k, n)
    out.append(
        {
            "claim": "s converges within 4 s with NN-SMC",
            "metric": "reach_time",
            "measured": (
                f"NN-SMC: {k}/{n} rollouts reach (max_i |s_i| stays below the band) within "
                f"{claim_time:g} s (95% CI of the share [{lo:.3f}, {hi:.3f}]), mean reach time "
                f"{_ci_text(stats['nn_smc']['reach_time'], 's')}; SMC: {k_smc}/{n}, "
                f"{_ci_text(stats['smc']['reach_time'], 's')}"
            ),
            "nn_smc_share": k / n if n else None,
            "nn_smc_share_ci": [lo, hi],
            "smc_share": k_smc / n if n else None,
            "verdict": (
                "reproduced" if lo >= 0.9 else "not reproduced" if hi < 0.9 else "inconclusive"
            ),
        }
    )

    def diff_claim(text, metric, unit, extra=""):
        d = diffs[metric]
        cens = ""
        if d.get("n_censored_a") or d.get("n_censored_b"):
            cens = (
                f" (never settled, counted as the end of the horizon: SMC "
                f"{d['n_censored_a']}, NN-SMC {d['n_censored_b']})"
            )
        ref = stats["smc"][metric]["mean"]
        rel = d["mean"] / ref if d["mean"] is not None and ref else None
        rel_txt = "" if rel is None else f" ({100 * rel:+.2g} % of SMC's mean)"
        out.append(
            {
                "claim": text,
                "metric": metric,
                "measured": (
                    f"SMC {_ci_text(stats['smc'][metric], unit)}, NN-SMC "
                    f"{_ci_text(stats['nn_smc'][metric], unit)}; paired NN-SMC - SMC "
                    f"{_ci_text(d, unit)}{rel_txt} over {d['n_pairs']} rollouts{cens}{extra}"
                ),
                "difference": d,
                "relative_difference": rel,
                "effect_size": _effect(rel),
                "verdict": _verdict(d),
            }
        )

    smc_ch = stats["smc"]["chattering"]
    chatters = smc_ch["ci"][0] is not None and smc_ch["ci"][0] > 0
    diff_claim(
        "conventional SMC chatters after reaching, NN-SMC less",
        "chattering",
        METRICS["chattering"],
        "; SMC chatters after the reaching bound: " + ("yes" if chatters else "no"),
    )
    if not chatters and out[-1]["verdict"] == "reproduced":
        out[-1]["verdict"] = "partly reproduced (SMC does not chatter)"
    diff_claim("NN-SMC control is smoother", "roughness", "-")
    diff_claim("NN-SMC converges faster", "settling_time", "s")
    return out


# ------------------------------------------------------------------------------- running

_BATCH = None


def _batch():
    """Module-level ``jit(vmap(simulate))`` over keys (compiled once per controller type)."""
    global _BATCH
    if _BATCH is None:
        import jax

        from rvdjax import closed_loop

        _BATCH = jax.jit(jax.vmap(closed_loop.simulate, in_axes=(None, 0)))
    return _BATCH


def _plot_gains(traj, path: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.8, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    t = np.asarray(traj["t"])
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    for ax, key in zip(axes, ("ks1", "ks2"), strict=True):
        k = np.asarray(traj[key])
        for i in range(6):
            ax.plot(
                t,
                k[:, i],
                color=f"C{i}",
                linewidth=1.0,
                label=f"{key}[{names[i]}]",
                drawstyle="steps-post",
            )
        ax.set_xlabel("t (s)")
        ax.set_title(f"NN-SMC reaching gain {key}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small", ncol=2)
    axes[0].set_ylabel("gain (-)")
    fig.savefig(path, dpi=120)


def run(
    scn,
    out: str,
    *,
    n: int = 100,
    seed: int = 0,
    quick: bool = False,
    full: bool = False,
    checkpoint: str | None = None,
    figures: bool = True,
    ablation: bool = True,
    dispersed: bool = False,
    settle_position: float = 0.1,
    settle_attitude: float = 0.05,
    reach_threshold: float = 1.5,
    log: Callable[[str], None] = lambda m: None,
) -> dict[str, Any]:
    """The compare experiment (module doc); returns the content of ``metrics.json``."""
    import jax

    import rvdjax
    from rvdjax import build, nn, nn_smc, plots
    from rvdjax.metrics import scenario_reach_time_bound

    t_start = time.perf_counter()
    if quick:
        scn = scn.with_overrides(list(QUICK_OVERRIDES))
    if full:
        scn = scn.with_overrides(list(FULL_OVERRIDES))
    os.makedirs(out, exist_ok=True)

    # 1. networks
    t0 = time.perf_counter()
    if checkpoint is not None:
        nets, meta = nn.load(checkpoint, hidden=scn.nn.hidden)
        report = {"loaded_from": os.path.abspath(checkpoint), "meta": meta}
        log(f"compare: networks loaded from {checkpoint}")
    else:
        log(
            f"compare: training the networks ({scn.nn.train_rollouts} + "
            f"{scn.nn.heldout_rollouts} rollouts per scenario, {scn.nn.train_steps} steps)"
        )
        nets, report = nn.train(scn, verbose=False)
        e = report["estimator"]["heldout"]
        log(
            f"compare: estimator held-out loss {e['init']:.4g} -> {e['trained']:.4g} "
            f"(vs true rho {e['persistence_vs_true']:.4g} -> {e['trained_vs_true']:.4g}); "
            f"critic TD {report['critic']['heldout']['init']:.4g} -> "
            f"{report['critic']['heldout']['trained']:.4g}"
        )
    nn.save(os.path.join(out, "nn_checkpoint.npz"), nets, meta={"scenario": scn.to_toml()})
    t_train = time.perf_counter() - t0

    # 2. Monte Carlo over noise realisations, paired keys
    bound = scenario_reach_time_bound(scn)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(np.arange(n))
    sims = {
        "smc": build.simulation(scn, warn=False),
        "nn_smc": nn_smc.simulation(scn, nets, warn=False),
    }
    if ablation:
        sims["nn_smc_offline"] = nn_smc.simulation(scn, nets, online=False, warn=False)
    per, rep_traj, timing = {}, {}, {}
    for name, sim in sims.items():
        t1 = time.perf_counter()
        tr = jax.block_until_ready(_batch()(sim, keys))
        timing[name] = time.perf_counter() - t1
        per[name] = rollout_metrics(
            tr,
            settle_position=settle_position,
            settle_attitude=settle_attitude,
            reach_threshold=reach_threshold,
            chatter_start=bound,
        )
        rep_traj[name] = {k: np.asarray(getattr(tr, k)[0]) for k in TRAJECTORY_KEYS}
        for k in ("final_rel_position", "final_attitude_error"):
            rep_traj[name][k] = np.asarray(getattr(tr, k)[0])
        log(f"compare: {LABELS[name]}: {n} rollouts in {timing[name]:.1f} s (incl. compile)")

    stats = {name: {m: mean_ci(v[m], seed=seed) for m in METRICS} for name, v in per.items()}
    t_end = float(sims["smc"].n_steps * scn.sim.dt)

    def diff(a, b):
        return {
            m: paired_ci(a[m], b[m], censor=t_end if m in TIMES else None, seed=seed)
            for m in METRICS
        }

    diffs = diff(per["smc"], per["nn_smc"])
    cl = claims(per, stats, diffs)
    if ablation:
        diffs_offline = diff(per["smc"], per["nn_smc_offline"])
    nn_tr = rep_traj["nn_smc"]
    ks_stats = {
        k: {
            "mean_over_ks0": float(np.mean(nn_tr[k] / np.asarray(getattr(scn.controller, k)))),
            "min_over_ks0": float(np.min(nn_tr[k] / np.asarray(getattr(scn.controller, k)))),
            "max_over_ks0": float(np.max(nn_tr[k] / np.asarray(getattr(scn.controller, k)))),
        }
        for k in ("ks1", "ks2")
    }

    # 3. outputs
    files = ["metrics.json", "config.toml", "nn_checkpoint.npz"]
    for name in ("smc", "nn_smc"):
        path = os.path.join(out, f"trajectory_{name}.npz")
        np.savez(path, **rep_traj[name])
        files.append(os.path.basename(path))
    scn.save(os.path.join(out, "config.toml"))
    if figures:
        pair = {"SMC": rep_traj["smc"], "NN-SMC": rep_traj["nn_smc"]}
        files += list(plots.save_all(pair, out, reach_time_bound=bound))
        _plot_gains(rep_traj["nn_smc"], os.path.join(out, "gains.png"))
        files.append("gains.png")

    result = {
        "experiment": (
            "fixed-time SMC vs NN-tuned SMC (rvdjax.nn_smc) on one scenario, Monte Carlo over "
            "the measurement-noise realisation; rollout i of both controllers uses key "
            "fold_in(key(seed), i)"
        ),
        "quick": quick,
        "full_budget": full,
        "n": n,
        "seed": seed,
        "below_requested_100_rollouts": n < 100,
        "noise": {"pose": scn.noise.pose, "twist": scn.noise.twist},
        "horizon_s": float(sims["smc"].n_steps * scn.sim.dt),
        "dt_s": scn.sim.dt,
        "criteria": {
            "settle_position_m": settle_position,
            "settle_attitude_rad": settle_attitude,
            "reach_threshold": reach_threshold,
            "reach_time_bound_s": bound,
            "guaranteed_nn_reach_time_s": nn_smc.guaranteed_reach_time(scn),
            "claim_time_s": CLAIM_TIME,
            "confidence_level": LEVEL,
            "bootstrap_resamples": N_BOOT,
            "tail_fraction_for_ss_rms": 0.25,
        },
        "units": METRICS,
        "stats": stats,
        "difference_nn_smc_minus_smc": diffs,
        "claims": cl,
        "nn_smc_gains_rollout0": ks_stats,
        "training": report,
        "timing_s": {
            "training": t_train,
            "rollouts": timing,
            "total": time.perf_counter() - t_start,
        },
        "device": str(jax.devices()[0]),
        "rvdjax_version": rvdjax.__version__,
        "files": files,
    }
    if ablation:
        result["difference_nn_smc_offline_minus_smc"] = diffs_offline
    if dispersed:
        t1 = time.perf_counter()
        result["dispersed"] = _dispersed(scn, nets, n, seed)
        result["timing_s"]["dispersed"] = time.perf_counter() - t1
        log(f"compare: dispersed Monte Carlo ({n} each) in {time.perf_counter() - t1:.1f} s")
        result["timing_s"]["total"] = time.perf_counter() - t_start
    atomic_write_json(os.path.join(out, "metrics.json"), result)
    return result


#: Per-rollout metrics of ``rvdjax.montecarlo`` compared in the dispersed sweep (those of
#: them its results have).
DISPERSED_METRICS = (
    "settling_time",
    "reach_time",
    "reaching_time",
    "final_position_error",
    "final_attitude_error",
    "chattering",
    "delta_v",
)


def _dispersed(scn, nets, n: int, seed: int) -> dict[str, Any]:
    """Both controllers through ``rvdjax.montecarlo.run_montecarlo`` (its ``[dispersion]``
    draws, identical per rollout index for both: paired); statistics as in the main run."""
    from rvdjax import montecarlo, nn_smc

    name = nn_smc.register_montecarlo(nets, "nn_smc")
    res = {
        c: montecarlo.run_montecarlo(
            scn, n, seed=seed, chunk_size=n, controller=c, quiet=True, progress=False
        )
        for c in ("smc", name)
    }
    names = [m for m in DISPERSED_METRICS if all(m in r.metrics for r in res.values())]
    per = {c: {m: np.asarray(r.metrics[m], float) for m in names} for c, r in res.items()}
    horizon = float(build_horizon(scn))
    return {
        "engine": "rvdjax.montecarlo.run_montecarlo (controller 'smc' and 'nn_smc')",
        "criterion": res["smc"].summary["criterion"],
        "success_rate": {c: r.summary["success_rate"] for c, r in res.items()},
        "n_failed": {c: r.summary["n_failed"] for c, r in res.items()},
        "stats": {c: {m: mean_ci(v[m], seed=seed) for m in names} for c, v in per.items()},
        "difference_nn_smc_minus_smc": {
            m: paired_ci(
                per["smc"][m],
                per[name][m],
                censor=horizon if m.endswith("_time") else None,
                seed=seed,
            )
            for m in names
        },
    }


def build_horizon(scn) -> float:
    """Simulated duration (s) of a scenario (whole control periods)."""
    from rvdjax import build

    return build.horizon_steps(scn) * scn.sim.dt


def summary_lines(result: Mapping[str, Any]) -> list[str]:
    """Human-readable summary of a :func:`run` result (what the command prints)."""
    st = result["stats"]
    lines = [
        f"rvdjax compare: {result['n']} rollouts per controller (noise seeds, paired), "
        f"horizon {result['horizon_s']:g} s; total {result['timing_s']['total']:.1f} s "
        f"(training {result['timing_s']['training']:.1f} s)"
    ]
    if result["below_requested_100_rollouts"]:
        lines.append(f"  note: n = {result['n']} < 100 rollouts (e.g. --quick): low power")
    for m, unit in METRICS.items():
        lines.append(
            f"  {m:22s} SMC {_ci_text(st['smc'][m], unit):40s} NN-SMC "
            f"{_ci_text(st['nn_smc'][m], unit)}"
        )
    if "dispersed" in result:
        d = result["dispersed"]
        lines.append(
            f"  dispersed Monte Carlo (rvdjax.montecarlo): success rate SMC "
            f"{d['success_rate']['smc']:.3g}, NN-SMC {d['success_rate']['nn_smc']:.3g}"
        )
        for m in d["stats"]["smc"]:
            lines.append(
                f"    {m:20s} SMC {_ci_text(d['stats']['smc'][m], ''):32s} NN-SMC "
                f"{_ci_text(d['stats']['nn_smc'][m], '')}"
            )
    lines.append("  claims (95% CIs; paired NN-SMC - SMC):")
    for c in result["claims"]:
        eff = f" (effect {c['effect_size']})" if c.get("effect_size") else ""
        lines.append(f'  - "{c["claim"]}": {c["verdict"].upper()}{eff}')
        lines.append(f"      {c['measured']}")
    return lines


# ----------------------------------------------------------------------------------- CLI


def register_cli(subparsers):
    """Add the ``compare`` subcommand to an ``argparse`` subparsers object."""
    from rvdjax.cli import add_scenario_args

    p = subparsers.add_parser(
        "compare",
        help="fixed-time SMC vs NN-tuned SMC: figures, Monte Carlo metrics, claims check",
        description=(
            "Train the NN-tuned SMC offline (rvdjax.nn), run it and the fixed-time SMC on the "
            "same measurement-noise realisations of the scenario (default: the paper's, noise "
            "on) and write into --out DIR: metrics.json (settling time, steady-state error, "
            "chattering, control roughness, delta-V, ... with 95% bootstrap CIs, paired "
            "differences and the paper's four claims with verdicts; never settled = null), "
            "the figures fig2_position.png, fig3_attitude.png, fig4_force.png, "
            "fig5_torque.png, sliding_variable.png ((a) SMC, (b) NN-SMC, rollout 0), "
            "gains.png, trajectory_smc.npz, trajectory_nn_smc.npz, nn_checkpoint.npz and "
            "config.toml. Scenario: --config, then --set."
        ),
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, help="output directory (required; created)"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--quick",
        action="store_true",
        help=f"seconds, for tests: {', '.join(QUICK_OVERRIDES)}, {QUICK_N} rollouts",
    )
    g.add_argument(
        "--full",
        action="store_true",
        help="full training budget: " + ", ".join(FULL_OVERRIDES),
    )
    add_scenario_args(p, "--set nn.alpha=0")
    p.add_argument(
        "--n",
        type=int,
        metavar="N",
        help=f"rollouts per controller (default 100; {QUICK_N} with --quick)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="Monte Carlo seed (default 0)")
    p.add_argument(
        "--checkpoint",
        metavar="FILE",
        help="load the networks from FILE (an rvdjax.nn checkpoint, e.g. nn_checkpoint.npz of "
        "an earlier run) instead of training (default: train offline)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--dispersed",
        action="store_true",
        help="also sweep both controllers through rvdjax.montecarlo ([dispersion] draws: "
        "initial pose and twist, model mismatch, disturbance; same draws for both)",
    )
    p.add_argument(
        "--no-ablation",
        action="store_true",
        help="skip the NN-SMC run without online adaptation",
    )
    p.add_argument(
        "--settle-position",
        type=float,
        default=0.1,
        metavar="M",
        help="settling band of the port position error (m; default 0.1)",
    )
    p.add_argument(
        "--settle-attitude",
        type=float,
        default=0.05,
        metavar="RAD",
        help="settling band of the attitude error (rad; default 0.05)",
    )
    p.add_argument(
        "--reach-threshold",
        type=float,
        default=1.5,
        metavar="S",
        help="reaching band of max_i |s_i| (rad/s and m/s; default 1.5)",
    )
    p.set_defaults(func=run_cli)
    return p


def run_cli(args) -> int:
    """Handle ``rvdjax compare`` (errors a user can fix raise ``rvdjax.cli.CLIError``)."""
    from rvdjax.cli import CLIError, _load_scenario, _prepare_outdir
    from rvdjax.nn import CheckpointError

    n = args.n if args.n is not None else (QUICK_N if args.quick else 100)
    if n < 2:
        raise CLIError(f"--n {n} is invalid: need at least 2 rollouts")
    if args.seed < 0:
        raise CLIError(f"--seed {args.seed} is invalid: need >= 0")
    for name in ("settle_position", "settle_attitude", "reach_threshold"):
        v = getattr(args, name)
        if not (v > 0 and math.isfinite(v)):
            raise CLIError(f"--{name.replace('_', '-')} = {v!r} is invalid: need > 0")
    if args.checkpoint is not None and not os.path.isfile(args.checkpoint):
        raise CLIError(f"checkpoint file not found: {args.checkpoint}")
    scn = _load_scenario(args.config)
    if args.set:
        scn = scn.with_overrides(list(args.set))
    out = _prepare_outdir(args.out)
    try:
        result = run(
            scn,
            out,
            n=n,
            seed=args.seed,
            quick=args.quick,
            full=args.full,
            checkpoint=args.checkpoint,
            figures=not args.no_figures,
            ablation=not args.no_ablation,
            dispersed=args.dispersed,
            settle_position=args.settle_position,
            settle_attitude=args.settle_attitude,
            reach_threshold=args.reach_threshold,
            log=lambda m: print(m, flush=True),
        )
    except CheckpointError as exc:
        raise CLIError(str(exc)) from None
    print("\n".join(summary_lines(result)))
    print(f"  wrote {out}: " + ", ".join(result["files"]))
    return 0
