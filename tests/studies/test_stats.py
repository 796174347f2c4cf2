"""rvdjax.studies.stats: summary statistics against scipy's t interval and Wilson interval,
censoring of paired differences, and the counts of non-finite values."""

import numpy as np
import pytest
import scipy.stats

from rvdjax.studies.stats import PERCENTILES, describe, paired, wilson_interval


def test_mean_ci_agrees_with_the_t_interval_and_counts_inf():
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 3.0, size=400)
    r = describe(np.append(x, [np.inf, np.inf]), ci=True, seed=0)
    assert r["n"] == 400 and r["n_inf"] == 2
    assert r["mean"] == pytest.approx(x.mean())
    lo, hi = scipy.stats.t.interval(0.95, 399, loc=x.mean(), scale=scipy.stats.sem(x))
    assert r["ci"][0] == pytest.approx(lo, abs=0.1 * (hi - lo))
    assert r["ci"][1] == pytest.approx(hi, abs=0.1 * (hi - lo))
    assert describe([np.inf], ci=True)["mean"] is None


def test_paired_ci_and_censoring():
    a = np.array([1.0, 2.0, np.inf, 4.0])
    b = np.array([0.5, 1.0, 3.0, np.inf])
    r = paired(a, b)
    assert r["n_pairs"] == 2 and r["mean"] == pytest.approx(-0.75)
    r = paired(a, b, censor=10.0)
    assert r["n_pairs"] == 4 and r["n_censored_a"] == 1 and r["n_censored_b"] == 1
    assert r["mean"] == pytest.approx(np.mean([-0.5, -1.0, 3.0 - 10.0, 10.0 - 4.0]))


@pytest.mark.parametrize("k,n", [(0, 10), (7, 10), (100, 100), (37, 120)])
def test_wilson_interval_against_scipy(k, n):
    ref = scipy.stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)


def test_describe_matches_numpy_over_the_finite_values():
    x = np.array([3.0, 1.0, np.nan, 2.0, np.inf, -np.inf, 5.0])
    fin = np.array([3.0, 1.0, 2.0, 5.0])
    d = describe(x)
    assert (d["n"], d["n_inf"], d["n_nan"]) == (4, 2, 1)
    assert d["mean"] == fin.mean() and d["max"] == 5.0
    assert d["std"] == pytest.approx(np.std(fin, ddof=1)) and d["stderr"] == d["std"] / 2.0
    for p, q in zip(PERCENTILES, np.percentile(fin, PERCENTILES), strict=True):
        assert d[f"p{p}"] == q
    one = describe([7.0])
    assert one["std"] == 0.0 and one["stderr"] == 0.0
    empty = describe([])
    assert empty["n"] == 0 and empty["mean"] is None and empty["p50"] is None


def test_chi2_quantile_and_anees_windows():
    from scipy.stats import chi2

    from rvdjax.studies.stats import anees_bounds, anees_windows, chi2_quantile

    for k, tol in ((6, 3e-2), (100, 1e-4), (1536, 1e-5)):
        for p in (0.025, 0.975):
            assert abs(chi2_quantile(p, k) / chi2.ppf(p, k) - 1) < tol, (k, p)
    lo, hi = anees_bounds(6, 256)
    assert lo < 6 < hi
    rng = np.random.default_rng(0)
    t = np.arange(300) * 0.5
    good = rng.chisquare(6, size=(256, t.size))
    w = anees_windows(good, t, 60.0, dof=6, start=30.0)
    assert [r["t0"] for r in w] == [30.0, 90.0]  # the last, partial window: 90 .. 150 s
    assert all(0.85 < r["inside"] <= 1.0 and abs(r["anees"] - 6) < 0.1 for r in w)
    bad = anees_windows(good * 1.5, t, 60.0, dof=6, start=30.0)  # an overconfident filter
    assert all(r["inside"] < 0.05 for r in bad)
    nis = np.where(np.arange(t.size) % 4 == 0, good, np.nan)  # samples without an update
    assert anees_windows(nis, t, 60.0, dof=6)[0]["samples"] == 30
