"""Consistency statistics (filters/estimation/consistency.py) against independent references."""
import numpy as np
from scipy.integrate import quad
from scipy.stats import chi2

from spintrack.filters.estimation.consistency import gated_mean_bounds95, mean_bounds95, truncated_chi2_moments


def test_truncated_chi2_moments_match_quadrature():
    for c in (1.0, 3.84, 10.83, 25.0):
        F = chi2.cdf(c, 1)
        m_ref = quad(lambda x: x * chi2.pdf(x, 1), 0, c)[0] / F
        m2_ref = quad(lambda x: x * x * chi2.pdf(x, 1), 0, c)[0] / F
        m, v = truncated_chi2_moments(c)
        assert abs(m - m_ref) < 1e-9, (c, m, m_ref)
        assert abs(v - (m2_ref - m_ref ** 2)) < 1e-8, (c, v)
    m, v = truncated_chi2_moments(1e6)           # no truncation: chi-square(1)
    assert abs(m - 1.0) < 1e-12 and abs(v - 2.0) < 1e-9


def test_gated_bounds_cover_simulated_gated_means():
    """Seeded: the mean of accepted chi-square(1) draws (mixed acceptance limits, as a gate narrowed
    by a clutter test) falls inside the 95 % bounds in ~95 % of 200 trials (binomial 3-sigma band)."""
    rng = np.random.default_rng(2024)
    n, trials, inside = 2000, 200, 0
    for _ in range(trials):
        limits = rng.choice([10.83, 7.0, 4.0], size=n, p=[0.7, 0.2, 0.1])
        x = np.empty(n)
        todo = np.ones(n, bool)
        while todo.any():                       # rejection sampling of chi2(1) below each limit
            draw = rng.standard_normal(todo.sum()) ** 2
            ok = draw <= limits[todo]
            idx = np.flatnonzero(todo)[ok]
            x[idx] = draw[ok]
            todo[idx] = False
        _, (lo, hi) = gated_mean_bounds95(limits)
        inside += lo <= x.mean() <= hi
    p = inside / trials
    band = 3 * np.sqrt(0.95 * 0.05 / trials)
    assert abs(p - 0.95) < band, f"coverage {p:.3f}, expected 0.95 +- {band:.3f}"


def test_plain_bounds_are_chi2_quantiles():
    lo, hi = mean_bounds95(100, 2)
    assert abs(lo - chi2.ppf(0.025, 200) / 100) < 1e-12 and abs(hi - chi2.ppf(0.975, 200) / 100) < 1e-12
