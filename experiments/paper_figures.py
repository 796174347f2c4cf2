"""Reproduce the paper's Figs. 2-5 (plus s(t)) side by side: (a) fixed-time SMC, (b) NN-SMC.

Usage::

    python experiments/paper_figures.py --out runs/paper            # runs `rvdjax compare`
    python experiments/paper_figures.py --out runs/paper --quick    # seconds, not for numbers
    python experiments/paper_figures.py --from runs/compare --out runs/paper   # re-plot only

Writes into --out: the five figures of ``rvdjax.plots.save_all`` for rollout 0 (labelled
"(a) SMC", "(b) NN-SMC"), ``paper_figures.png`` (all of them in one grid: one row per figure,
columns (a) and (b), like the paper's layout) and ``claims.md`` (the claims check and the
main metrics with their 95 % confidence intervals, as a Markdown table for docs/paper.md).
Extra arguments after ``--`` go to ``rvdjax compare`` (e.g. ``-- --full --dispersed``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def _load(directory: str):
    traj = {
        "SMC": dict(np.load(os.path.join(directory, "trajectory_smc.npz"))),
        "NN-SMC": dict(np.load(os.path.join(directory, "trajectory_nn_smc.npz"))),
    }
    with open(os.path.join(directory, "metrics.json")) as f:
        metrics = json.load(f)
    return traj, metrics


def grid(traj, path: str, reach_time_bound: float | None) -> None:
    """One figure: rows = Figs. 2-5 and s(t), columns = (a) SMC, (b) NN-SMC."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from rvdjax import plots

    rows = [
        ("Fig. 2 relative position (m)", plots.plot_position),
        ("Fig. 3 attitude error (rad)", plots.plot_attitude),
        ("Fig. 4 control force (N)", plots.plot_force),
        ("Fig. 5 control torque (N m)", plots.plot_torque),
        ("sliding variable |s|", plots.plot_sliding),
    ]
    fig = Figure(figsize=(13, 3.2 * len(rows)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), 2, squeeze=False)
    for r, (title, fn) in enumerate(rows):
        ax = list(axes[r])
        if fn is plots.plot_sliding:
            fn(traj, ax=ax, reach_time_bound=reach_time_bound)
        else:
            fn(traj, ax=ax, zoom=reach_time_bound)
        ax[0].sharey(ax[1])
        for a, lab in zip(ax, ("(a) SMC", "(b) NN-SMC"), strict=True):
            a.set_title(f"{title}: {lab}", fontsize="medium")
    fig.savefig(path, dpi=110)


def claims_markdown(metrics) -> str:
    """The claims check and the headline metrics as Markdown tables."""
    st = metrics["stats"]
    units = metrics["units"]

    def ci(s, u=""):
        if s["mean"] is None:
            return f"never ({s['n_inf']})"
        txt = f"{s['mean']:.4g} [{s['ci'][0]:.4g}, {s['ci'][1]:.4g}]"
        return txt + (f" ({s['n_inf']} never)" if s.get("n_inf") else "")

    lines = [
        f"{metrics['n']} rollouts per controller, horizon {metrics['horizon_s']:g} s, "
        "mean [95 % bootstrap CI]:",
        "",
        "| metric | unit | SMC | NN-SMC | NN-SMC - SMC (paired) |",
        "| --- | --- | --- | --- | --- |",
    ]
    diff = metrics["difference_nn_smc_minus_smc"]
    for m in st["smc"]:
        lines.append(
            f"| {m} | {units.get(m, '')} | {ci(st['smc'][m])} | {ci(st['nn_smc'][m])} | "
            f"{ci(diff[m])} |"
        )
    lines += ["", "| claim | verdict | measured |", "| --- | --- | --- |"]
    for c in metrics["claims"]:
        eff = f", effect {c['effect_size']}" if c.get("effect_size") else ""
        measured = c["measured"].replace("|", "\\|")
        lines.append(f"| {c['claim']} | **{c['verdict']}**{eff} | {measured} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--from", dest="src", help="an existing `rvdjax compare` output directory")
    p.add_argument("--quick", action="store_true", help="rvdjax compare --quick")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    src = args.src
    if src is None:
        from rvdjax import cli

        src = os.path.join(args.out, "compare")
        rc = cli.main(["compare", "--out", src, *(["--quick"] if args.quick else []), *extra])
        if rc:
            return rc
    traj, metrics = _load(src)

    from rvdjax import plots

    bound = metrics["criteria"]["reach_time_bound_s"]
    plots.save_all(traj, args.out, reach_time_bound=bound)
    grid(traj, os.path.join(args.out, "paper_figures.png"), bound)
    text = claims_markdown(metrics)
    with open(os.path.join(args.out, "claims.md"), "w") as f:
        f.write(text)
    print(text)
    print(f"wrote {args.out}: paper_figures.png, claims.md and the five figures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
