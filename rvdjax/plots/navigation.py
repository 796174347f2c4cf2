"""What the navigation filter did (``navigation.filter = "ekf"``): one rollout's estimation
errors against the filter's own 3-sigma (``navigation.png`` of ``rvdjax simulate``), and a
sweep's average NEES and NIS per time window inside their 95 % chi-square bounds
(``anees.png`` of ``rvdjax montecarlo``; docs/equations.md N10)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rvdjax.plots.common import new_figure, save_figure

__all__ = ["estimation_figure", "anees_figure"]

#: The error blocks of ``NavRecord.error`` ``[15]`` drawn: (slice, label, unit).
_BLOCKS = (
    (slice(0, 3), "attitude", "rad"),
    (slice(3, 6), "position", "m"),
    (slice(6, 9), "rate", "rad/s"),
    (slice(9, 12), "velocity", "m/s"),
)


def estimation_figure(
    t: np.ndarray, error: np.ndarray, std: np.ndarray, path: str | os.PathLike[str], title=""
) -> None:
    """Per component of the attitude, position, rate and velocity errors ``error`` ``[N, 15]``
    (true minus estimated, the error state of N4) against ``+-3 std`` ``[N, 15]``."""
    t, error, std = (np.asarray(a, dtype=float) for a in (t, error, std))
    fig = new_figure(figsize=(10, 7.5), constrained_layout=True)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for ax, (sl, name, unit) in zip(axes, _BLOCKS, strict=True):
        for j, c in zip(range(sl.start, sl.stop), ("C0", "C1", "C2"), strict=True):
            ax.plot(t, error[:, j], color=c, lw=0.8, label=f"{'xyz'[j - sl.start]}")
            ax.plot(t, 3 * std[:, j], color=c, lw=0.6, ls="--")
            ax.plot(t, -3 * std[:, j], color=c, lw=0.6, ls="--")
        ax.set_ylabel(f"{name} error [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, title="error; dashed: +-3 sigma")
    for ax in axes[2:]:
        ax.set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=9)
    save_figure(fig, path, dpi=110)


def anees_figure(
    windows: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike[str], title=""
) -> None:
    """One panel per entry of ``windows`` (``summary.json``'s ``anees``: ``pose``, ``twist``,
    ``nis``): each window's average (``anees``) against its bounds ``[lo, hi]``."""
    fig = new_figure(figsize=(7.5, 2.6 * len(windows)), constrained_layout=True)
    axes = np.atleast_1d(fig.subplots(len(windows), 1, sharex=True))
    for ax, (name, ws) in zip(axes, windows.items(), strict=True):
        mid = np.array([0.5 * (w["t0"] + w["t1"]) for w in ws])
        val = np.array([np.nan if w["anees"] is None else w["anees"] for w in ws])
        lo = np.array([w["lo"] for w in ws])
        hi = np.array([w["hi"] for w in ws])
        edges = np.array([w["t0"] for w in ws] + [ws[-1]["t1"]]) if ws else np.zeros(1)
        if ws:
            ax.stairs(hi, edges, baseline=lo, fill=True, alpha=0.25, label="95 % bounds")
            ax.plot(mid, val, "o-", ms=3, label="average over the batch")
        ax.set_ylabel(f"A{'NIS' if name == 'nis' else 'NEES'} {name}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s] (windows)")
    if title:
        axes[0].set_title(title, fontsize=9)
    save_figure(fig, path, dpi=110)
