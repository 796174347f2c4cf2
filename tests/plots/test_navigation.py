"""rvdjax.plots.navigation: the figures draw the arrays and windows they are given (the
drawn data read back from the figure's artists)."""

import numpy as np
import pytest

from rvdjax.plots import navigation


@pytest.fixture
def captured(monkeypatch):
    figs = []
    monkeypatch.setattr(navigation, "save_figure", lambda fig, path, dpi=110: figs.append(fig))
    return figs


def test_estimation_figure_draws_each_error_against_its_3_sigma(captured, tmp_path):
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 5.0, 11)
    err, std = rng.normal(size=(11, 15)), rng.uniform(0.1, 1.0, (11, 15))
    navigation.estimation_figure(t, err, std, tmp_path / "n.png", title="x")
    (fig,) = captured
    axes = fig.axes
    assert len(axes) == 4  # attitude, position, rate, velocity
    for ax, first in zip(axes, (0, 3, 6, 9), strict=True):
        lines = ax.get_lines()
        assert len(lines) == 9
        for j in range(3):
            e, up, down = lines[3 * j : 3 * j + 3]
            np.testing.assert_array_equal(e.get_xdata(), t)
            np.testing.assert_array_equal(e.get_ydata(), err[:, first + j])
            np.testing.assert_array_equal(up.get_ydata(), 3 * std[:, first + j])
            np.testing.assert_array_equal(down.get_ydata(), -3 * std[:, first + j])


def test_anees_figure_draws_each_window_and_its_bounds(captured, tmp_path):
    ws = [{"t0": 30.0 + 60 * i, "t1": 90.0 + 60 * i, "anees": a, "lo": 5.5, "hi": 6.5}
          for i, a in enumerate((6.1, None, 5.9))]  # fmt: skip
    navigation.anees_figure({"pose": ws, "nis": ws}, tmp_path / "a.png")
    (fig,) = captured
    assert len(fig.axes) == 2
    (line,) = fig.axes[0].get_lines()
    np.testing.assert_array_equal(line.get_xdata(), [60.0, 120.0, 180.0])
    np.testing.assert_array_equal(line.get_ydata(), [6.1, np.nan, 5.9])
    assert "NIS" in fig.axes[1].get_ylabel() and "NEES" in fig.axes[0].get_ylabel()
