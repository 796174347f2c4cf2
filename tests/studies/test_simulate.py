"""rvdjax.studies.simulate: with the navigation filter, the run writes navigation.png beside
the usual figures, drawn from the trajectory's navigation record, and removes it with them
when asked for no figures."""

import os

from rvdjax.config import Scenario
from rvdjax.studies import simulate

EKF = [
    'navigation.filter="ekf"',
    "navigation.camera_fov_deg=360.0",
    "navigation.camera_range=[0.0, 200.0]",
    "sim.horizon=1.0",
    'sim.solver="euler"',
]


def test_the_filter_s_figure_is_drawn_from_its_record(tmp_path, monkeypatch):
    drawn = []
    real = simulate.estimation_figure
    monkeypatch.setattr(
        simulate,
        "estimation_figure",
        lambda t, e, s, path, **kw: drawn.append((t, e, s)) or real(t, e, s, path, **kw),
    )
    out = str(tmp_path / "ekf")
    os.makedirs(out)
    summary, _ = simulate.run(Scenario().with_overrides(EKF), out)
    assert os.path.getsize(os.path.join(out, simulate.NAVIGATION)) > 0
    ((t, e, s),) = drawn
    assert e.shape == s.shape == (t.shape[0], 15) and (s > 0).all()
    # rerun without figures: the figure is removed with the others
    simulate.run(Scenario().with_overrides(EKF), out, figures=False)
    assert not os.path.exists(os.path.join(out, simulate.NAVIGATION))
