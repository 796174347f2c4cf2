"""Fixed-time SMC vs NN-tuned SMC on the paper scenario: figures, Monte Carlo metrics, claims.

The paper's comparison (Sec. 4) repeated with statistics (``rvdjax compare``, or :func:`run`):
the networks trained offline (``rvdjax.studies.nn_training``), both controllers on the same
measurement-noise realisations of one scenario (paired: rollout ``i`` has the same key for
both), per-rollout metrics (:func:`comparison_metrics`) with bootstrap confidence intervals,
and the paper's four claims judged by the 95 % CI of the paired mean difference NN-SMC - SMC
(:func:`claims`). This Monte Carlo varies the measurement noise only, with a batch runner of
its own: a sweep's stored rollouts hold no control history, which the smoothness metric
needs. ``dispersed`` adds a sweep of both controllers over the ``[dispersion]`` draws
(``rvdjax.studies.montecarlo``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from rvdjax._version import __version__
from rvdjax.config import Scenario
from rvdjax.control import networks
from rvdjax.control.nn_smc import NNSMC
from rvdjax.io.atomic import atomic_write_json, atomic_write_npz
from rvdjax.plots import save_all
from rvdjax.plots.studies import gain_history
from rvdjax.sim.closed_loop import TRAJECTORY_FIELDS
from rvdjax.sim.metrics import settling_time
from rvdjax.sim.report import criteria_note
from rvdjax.sim.setup import evaluate, floor_to_host, setup
from rvdjax.studies import montecarlo, nn_training
from rvdjax.studies.stats import LEVEL, N_BOOT, describe, paired, wilson_interval

__all__ = [
    "QUICK_OVERRIDES",
    "QUICK_N",
    "FULL_OVERRIDES",
    "METRICS",
    "comparison_metrics",
    "claims",
    "run",
    "summary_lines",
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
    "s_settling_time": "s",
    "final_position_error": "m",
    "final_attitude_error": "rad",
    "ss_position_rms": "m",
    "ss_attitude_rms": "rad",
    "force_chattering": "N/s",
    "torque_chattering": "N m/s",
    "roughness": "-",
    "delta_v": "m/s",
    "torque_impulse": "N m s",
    "max_force": "N",
    "max_torque": "N m",
}
TIMES = ("settling_time", "s_settling_time")
CLAIM_TIME = 4.0

LABELS = {"smc": "SMC", "nn_smc": "NN-SMC", "nn_smc_offline": "NN-SMC (offline gains only)"}


# ------------------------------------------------------------------------------ metrics


#: ``settling_time`` over the rows of ``err [n, N]`` (``t [N]`` shared).
_settle = jax.vmap(settling_time, in_axes=(None, 0, None))

#: What :func:`comparison_metrics` takes of ``rvdjax.sim.setup.rollout_metrics``.
_SHARED = (
    "settling_time",
    "final_position_error",
    "final_attitude_error",
    "force_chattering",
    "torque_chattering",
    "delta_v",
    "torque_impulse",
    "max_force",
    "max_torque",
)


def comparison_metrics(
    traj,
    m: Mapping[str, Any],
    *,
    reach_band,
    chatter_start: float,
    tail_fraction: float = 0.25,
) -> dict[str, np.ndarray]:
    """The metrics of :data:`METRICS` of a batch of rollouts: those of
    ``rvdjax.sim.setup.rollout_metrics`` (``m``, arrays ``[n]``) and, from the trajectories
    ``traj`` (a batched ``Trajectory``, arrays ``[n, N, ...]``), the settling time of ``s``
    (``reach_band``: scalar or ``[6]``, units of ``s``), the steady-state RMS errors over the
    last ``tail_fraction`` of the horizon and the roughness after ``chatter_start`` (s).
    Returns ``{name: [n]}``.

    Times are recorded sample times, settling times ``rvdjax.sim.metrics.settling_time``; the
    bands are the scenario's ``[criteria]``:

    * ``settling_time``: first time after which the port position error stays below
      ``criteria.settle_position`` (m) *and* the attitude error below
      ``criteria.settle_attitude`` (rad), including the final state (``inf``: not settled);
    * ``s_settling_time``: first time after which every ``|s_true_i|`` (the sliding variable
      of the true state) stays below the reach band (``rvdjax.sim.criteria.reach_band``: with
      ``criteria.reach_band = 0`` the noise floor of the SMC run started on the surface, the
      same band for both controllers). This is a settling time of ``s``, not
      ``rvdjax.sim.metrics.reach_time`` (the first entry of every ``|s_i|`` into the band);
    * steady-state error: ``final_position_error`` (m), ``final_attitude_error`` (rad) and
      their RMS over the last quarter of the horizon (``ss_position_rms``,
      ``ss_attitude_rms``);
    * ``force_chattering`` (N/s), ``torque_chattering`` (N m/s): total variation of the force
      and of the torque per second after the fixed-time reaching bound;
    * ``roughness`` (control smoothness, lower is smoother; dimensionless): after the reaching
      bound, the mean over force and torque of ``sqrt(mean ||u_k+1 - u_k||^2) /
      sqrt(mean ||u_k||^2)``: 0 for a constant control, ``sqrt(2)`` for white noise. It does
      not reward using less control, which chattering does;
    * ``delta_v`` (m/s), ``torque_impulse`` (N m s), ``max_force`` (N), ``max_torque`` (N m).
    """
    g = lambda k: np.asarray(getattr(traj, k))
    t = g("t")
    t = t[0] if t.ndim == 2 else t
    dt = t[1] - t[0] if t.shape[0] > 1 else 0.0
    pos = np.linalg.norm(g("rel_position"), axis=-1)
    att = g("attitude_error")
    s = g("s_true")
    s_rel = np.max(np.abs(s) / np.broadcast_to(np.asarray(reach_band, float), (6,)), axis=-1)
    s_settle = np.asarray(_settle(t, s_rel, 1.0))
    tail = t >= t[-1] - tail_fraction * (t[-1] - t[0] + dt) + 0.5 * dt
    late = t >= chatter_start
    if late.sum() < 2:
        late = np.ones_like(late)

    def roughness(u):  # dimensionless, per signal
        ul = u[:, late]
        du = np.diff(ul, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(np.mean(np.sum(du * du, -1), -1)) / np.sqrt(
                np.mean(np.sum(ul * ul, -1), -1)
            )

    out = {k: np.asarray(m[k]) for k in _SHARED}
    out.update(
        s_settling_time=s_settle,
        ss_position_rms=np.sqrt(np.mean(pos[:, tail] ** 2, axis=1)),
        ss_attitude_rms=np.sqrt(np.mean(att[:, tail] ** 2, axis=1)),
        roughness=0.5 * (roughness(g("force")) + roughness(g("torque"))),
    )
    return {k: out[k] for k in METRICS}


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
    """The paper's four claims checked against the measured metrics.

    Each comes with its numbers and a verdict from the 95 % CI of the paired mean difference
    NN-SMC - SMC (``reproduced`` if it excludes 0 in the paper's direction, ``contradicted``
    if it excludes 0 in the other, else ``not significant``; the relative size of the
    difference is reported beside it, ``negligible`` below 5 % of the SMC's mean):

    1. "s converges within 4 s with NN-SMC": share of NN-SMC rollouts with
       ``s_settling_time <= claim_time``; reproduced if its Wilson 95 % lower bound is at
       least 0.9;
    2. "conventional SMC chatters after reaching, NN-SMC less": ``force_chattering`` (the
       torque's is reported beside it);
    3. "NN-SMC control is smoother": ``roughness``;
    4. "NN-SMC converges faster": ``settling_time`` (a rollout that never settles counts as
       the end of the horizon in the paired difference; the counts are reported, and the
       verdict is ``inconclusive`` when fewer than half of either controller's rollouts
       settle).
    """
    nn, smc = per["nn_smc"], per["smc"]
    out = []

    n = int(nn["s_settling_time"].size)
    k = int(np.sum(nn["s_settling_time"] <= claim_time))
    k_smc = int(np.sum(smc["s_settling_time"] <= claim_time))
    lo, hi = wilson_interval(k, n)
    out.append(
        {
            "claim": "s converges within 4 s with NN-SMC",
            "metric": "s_settling_time",
            "measured": (
                f"NN-SMC: {k}/{n} rollouts settle (max_i |s_i| stays below the band) within "
                f"{claim_time:g} s (95% CI of the share [{lo:.3f}, {hi:.3f}]), mean settling "
                f"time of s {_ci_text(stats['nn_smc']['s_settling_time'], 's')}; SMC: "
                f"{k_smc}/{n}, {_ci_text(stats['smc']['s_settling_time'], 's')}"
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

    smc_ch = stats["smc"]["force_chattering"]
    chatters = smc_ch["ci"][0] is not None and smc_ch["ci"][0] > 0
    torque = (
        f"; torque chattering: SMC {_ci_text(stats['smc']['torque_chattering'], 'N m/s')}, "
        f"NN-SMC {_ci_text(stats['nn_smc']['torque_chattering'], 'N m/s')}"
    )
    diff_claim(
        "conventional SMC chatters after reaching, NN-SMC less",
        "force_chattering",
        METRICS["force_chattering"],
        torque + "; SMC chatters after the reaching bound: " + ("yes" if chatters else "no"),
    )
    if not chatters and out[-1]["verdict"] == "reproduced":
        out[-1]["verdict"] = "partly reproduced (SMC does not chatter)"
    diff_claim("NN-SMC control is smoother", "roughness", "-")
    diff_claim("NN-SMC converges faster", "settling_time", "s")
    settled = {c: int(np.sum(np.isfinite(per[c]["settling_time"]))) for c in ("smc", "nn_smc")}
    n_all = int(np.asarray(per["smc"]["settling_time"]).size)
    if min(settled.values()) < 0.5 * n_all:  # censored: a difference of "never"s says nothing
        out[-1]["verdict"] = (
            f"inconclusive (settled: SMC {settled['smc']}/{n_all}, NN-SMC "
            f"{settled['nn_smc']}/{n_all}; fewer than half of one controller's rollouts)"
        )
    return out


# ------------------------------------------------------------------------------- running


def run(
    scn: Scenario,
    out: str,
    *,
    n: int = 100,
    seed: int = 0,
    quick: bool = False,
    full: bool = False,
    nets: networks.Networks | None = None,
    nets_from: str | None = None,
    figures: bool = True,
    ablation: bool = True,
    dispersed: bool = False,
    engine: str = "auto",
    log: Callable[[str], None] = lambda m: None,
) -> dict[str, Any]:
    """The compare experiment; returns the content of ``metrics.json``.

    1. trains the networks offline (``rvdjax.studies.nn_training``, the budget of the
       ``[nn]`` section) unless ``nets`` is given;
    2. runs both controllers on the same ``n`` measurement-noise realisations of the scenario
       (the paper's experiment: one scenario, noise on; rollout ``i`` uses the key
       ``fold_in(key(seed), i)`` for both controllers, so the comparison is paired), one
       ``jit(vmap(simulate))`` call per controller; with ``ablation`` also the NN-SMC with its
       online adaptation off (offline-trained gains only);
    3. writes into ``out``: ``metrics.json`` (per-controller statistics with 95 % bootstrap
       confidence intervals of the mean, paired NN-SMC - SMC differences, the claims check,
       the training report, criteria, timings), the paper's figures side by side, (a) SMC and
       (b) NN-SMC, for rollout 0 (``fig2_position.png``, ``fig3_attitude.png``,
       ``fig4_force.png``, ``fig5_torque.png``, ``sliding_variable.png``; with ``figures``)
       plus ``gains.png`` (the NN-SMC's reaching gains), ``trajectory_smc.npz``,
       ``trajectory_nn_smc.npz``, ``nn_checkpoint.npz``, ``config.toml``.

    ``dispersed``: also a sweep of both controllers through
    ``rvdjax.studies.montecarlo.run_montecarlo`` (controllers ``"smc"`` and ``"nn_smc"``): the
    ``[dispersion]`` draws of initial pose and twist, model mismatch and disturbance
    (``rvdjax.sim.dispersion``), identical per rollout index for both controllers; its
    statistics go to ``metrics.json["dispersed"]``.

    ``scn``: the scenario, with the budget overrides already applied (:data:`QUICK_OVERRIDES`
    for ``quick``, :data:`FULL_OVERRIDES` for ``full``: the flags only label the result);
    ``nets``: the networks (loaded from ``nets_from``, say), else trained offline here.
    ``engine``: how the dispersed sweep vectorises its chunks (``run_montecarlo``).
    """
    t_start = time.perf_counter()
    os.makedirs(out, exist_ok=True)

    # 1. networks
    t0 = time.perf_counter()
    if nets is not None:
        report = {"loaded_from": None if nets_from is None else os.path.abspath(nets_from)}
        log(f"compare: networks loaded from {nets_from}")
    else:
        log(
            f"compare: training the networks ({scn.nn.train_rollouts} + "
            f"{scn.nn.heldout_rollouts} rollouts per scenario, {scn.nn.train_steps} steps)"
        )
        nets, report = nn_training.train(scn, verbose=False)
        e = report["estimator"]["heldout"]
        log(
            f"compare: estimator held-out loss {e['init']:.4g} -> {e['trained']:.4g} "
            f"(vs true rho {e['persistence_vs_true']:.4g} -> {e['trained_vs_true']:.4g}); "
            f"critic TD {report['critic']['heldout']['init']:.4g} -> "
            f"{report['critic']['heldout']['trained']:.4g}"
        )
    networks.save(os.path.join(out, "nn_checkpoint.npz"), nets, meta={"scenario": scn.to_toml()})
    t_train = time.perf_counter() - t0

    # 2. Monte Carlo over noise realisations, paired keys; one band for all controllers,
    # the noise floor of the SMC run started on the surface
    cr = scn.criteria
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(np.arange(n))
    smc = setup(scn, key=jax.random.key(seed))
    same_band = lambda s: dataclasses.replace(
        s, band=smc.band, floor=smc.floor, band_source=smc.band_source
    )
    setups = {"smc": smc, "nn_smc": same_band(setup(scn, "nn_smc", nets=nets))}
    if ablation:
        setups["nn_smc_offline"] = same_band(setup(scn, "nn_smc", nets=nets, online=False))
    bound = float(smc.reach_bound)
    band, band_how, floor = np.asarray(smc.band, float), smc.band_source, floor_to_host(smc.floor)
    per, rep_traj, timing = {}, {}, {}
    for name, s in setups.items():
        t1 = time.perf_counter()
        ev = jax.block_until_ready(evaluate(s, keys, surface=False))
        timing[name] = time.perf_counter() - t1
        tr = ev.trajectory
        per[name] = comparison_metrics(tr, ev.metrics, reach_band=band, chatter_start=bound)
        rep_traj[name] = {k: np.asarray(getattr(tr, k)[0]) for k in TRAJECTORY_FIELDS}
        for k in ("final_rel_position", "final_attitude_error"):
            rep_traj[name][k] = np.asarray(getattr(tr, k)[0])
        log(f"compare: {LABELS[name]}: {n} rollouts in {timing[name]:.1f} s (incl. compile)")

    stats = {
        name: {m: describe(v[m], ci=True, seed=seed) for m in METRICS} for name, v in per.items()
    }
    t_end = smc.horizon

    def diff(a, b):
        return {
            m: paired(a[m], b[m], censor=t_end if m in TIMES else None, seed=seed) for m in METRICS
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
        atomic_write_npz(path, rep_traj[name])
        files.append(os.path.basename(path))
    scn.save(os.path.join(out, "config.toml"))
    note = f"{criteria_note(cr, band)} ({band_how.split(':')[0]})"
    if figures:
        pair = {"SMC": rep_traj["smc"], "NN-SMC": rep_traj["nn_smc"]}
        files += list(save_all(pair, out, reach_time_bound=bound, note=note))
        gain_history(rep_traj["nn_smc"], os.path.join(out, "gains.png"))
        files.append("gains.png")

    result = {
        "experiment": (
            "fixed-time SMC vs NN-tuned SMC (rvdjax.control.nn_smc) on one scenario, Monte "
            "Carlo over the measurement-noise realisation; rollout i of both controllers uses key "
            "fold_in(key(seed), i)"
        ),
        "quick": quick,
        "full_budget": full,
        "n": n,
        "seed": seed,
        "below_requested_100_rollouts": n < 100,
        "noise": {"pose": scn.noise.pose, "twist": scn.noise.twist},
        "horizon_s": smc.horizon,
        "dt_s": scn.sim.dt,
        "criteria": {
            **cr.to_dict(),
            "note": note,
            "reach_band": band.tolist(),
            "reach_band_source": band_how,
            "noise_floor": floor,
            "reach_time_bound_s": bound,
            "guaranteed_nn_reach_time_s": NNSMC.guaranteed_reach_time(setups["nn_smc"].sim.params),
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
        "rvdjax_version": __version__,
        "files": files,
    }
    if ablation:
        result["difference_nn_smc_offline_minus_smc"] = diffs_offline
    if dispersed:
        t1 = time.perf_counter()
        result["dispersed"] = _dispersed(scn, nets, n, seed, engine)
        result["timing_s"]["dispersed"] = time.perf_counter() - t1
        log(f"compare: dispersed Monte Carlo ({n} each) in {time.perf_counter() - t1:.1f} s")
        result["timing_s"]["total"] = time.perf_counter() - t_start
    atomic_write_json(os.path.join(out, "metrics.json"), result)
    return result


#: Per-rollout metrics of ``rvdjax.studies.montecarlo`` compared in the dispersed sweep.
DISPERSED_METRICS = (
    "settling_time",
    "reach_time",
    "final_position_error",
    "final_attitude_error",
    "force_chattering",
    "torque_chattering",
    "delta_v",
)


def _dispersed(scn: Scenario, nets, n: int, seed: int, engine: str) -> dict[str, Any]:
    """Both controllers through ``rvdjax.studies.montecarlo.run_montecarlo`` (its
    ``[dispersion]`` draws, identical per rollout index for both: paired); statistics as in
    the main run."""
    setups = {c: setup(scn, c, nets=nets) for c in ("smc", "nn_smc")}
    res = {
        c: montecarlo.run_montecarlo(
            setups[c],
            n,
            seed=seed,
            chunk_size=n,
            quiet=True,
            progress=False,
            engine=engine,
        )
        for c in setups
    }
    per = {
        c: {m: np.asarray(r.metrics[m], float) for m in DISPERSED_METRICS} for c, r in res.items()
    }
    horizon = setups["smc"].horizon
    return {
        "engine": "rvdjax.studies.montecarlo.run_montecarlo (controller 'smc' and 'nn_smc')",
        "criterion": res["smc"].summary["criterion"],
        "success_rate": {c: r.summary["success_rate"] for c, r in res.items()},
        "n_failed": {c: r.summary["n_failed"] for c, r in res.items()},
        "stats": {
            c: {m: describe(v[m], ci=True, seed=seed) for m in DISPERSED_METRICS}
            for c, v in per.items()
        },
        "difference_nn_smc_minus_smc": {
            m: paired(
                per["smc"][m],
                per["nn_smc"][m],
                censor=horizon if m.endswith("_time") else None,
                seed=seed,
            )
            for m in DISPERSED_METRICS
        },
    }


def summary_lines(result: Mapping[str, Any]) -> list[str]:
    """Human-readable summary of a :func:`run` result (what the command prints)."""
    st = result["stats"]
    lines = [
        f"rvdjax compare: {result['n']} rollouts per controller (noise seeds, paired), "
        f"horizon {result['horizon_s']:g} s; total {result['timing_s']['total']:.1f} s "
        f"(training {result['timing_s']['training']:.1f} s)"
    ]
    lines.append(f"  {result['criteria']['note']}")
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
            f"  dispersed Monte Carlo (rvdjax.studies.montecarlo): success rate SMC "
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
