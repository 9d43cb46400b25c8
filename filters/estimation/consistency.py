"""Filter consistency statistics (issue 5; Bar-Shalom, Li & Kirubarajan, ch. 5.4).

* NIS ``y^2 / S`` per update, its mean over all updates and over windows,
  with two-sided 95 % bounds of a mean of ``n`` chi-square(dof) variables:
  ``chi2.ppf([0.025, 0.975], n dof) / n`` (scipy.stats.chi2);
* the same for a gated filter: an update is accepted only when its NIS is
  inside its acceptance region ``NIS <= c_k`` (the chi-square gate, narrowed
  by the clutter test), so its NIS follows the chi-square *truncated* at
  ``c_k``: mean ``F3(c)/F1(c)`` and second moment ``3 F5(c)/F1(c)`` (F_k the
  chi-square(k) CDF: ``x^m f_1(x)`` is proportional to ``f_{1+2m}(x)``), and
  the mean over updates has the two-sided 95 % bounds of a sum of
  independent such variables (normal approximation, n in the thousands):
  :func:`gated_mean_bounds95`;
* NEES ``e^T P^-1 e`` against a simulation truth, with the same bounds for
  dimension ``n_x`` (averaged over independent runs; over the updates of
  one run the values are correlated, so its bound is indicative only);
* whiteness of the normalised innovations ``y / sqrt(S)``: autocorrelations at
  lags 1..L against the 95 % band ``+-1.96 / sqrt(N)`` and the Ljung-Box
  statistic ``Q = N (N + 2) sum rho_k^2 / (N - k)``, chi-square with L
  degrees of freedom under whiteness (p-value from scipy.stats.chi2);
* per-source, per-slit innovation means with their standard errors (a
  timing shift of one source, like the report's Sirius shift, shows here).
"""
from __future__ import annotations

import numpy as np


def mean_bounds95(n: int, dof: int = 1) -> list:
    """Two-sided 95 % bounds of the mean of ``n`` independent chi-square(dof) values."""
    from scipy.stats import chi2

    if n <= 0:
        return [None, None]
    return [float(chi2.ppf(0.025, n * dof) / n), float(chi2.ppf(0.975, n * dof) / n)]


def truncated_chi2_moments(limit, dof: int = 1):
    """Mean and variance of chi-square(``dof``) conditioned on ``x <= limit`` (arrays allowed).

    >>> m, v = truncated_chi2_moments(10.8276)       # the 0.999 gate of one degree of freedom
    >>> round(float(m), 4), round(float(v), 3)
    (0.9883, 1.861)
    """
    from scipy.stats import chi2

    c = np.asarray(limit, dtype=float)
    k = float(dof)
    F0 = chi2.cdf(c, k)
    m1 = k * chi2.cdf(c, k + 2) / F0
    m2 = k * (k + 2) * chi2.cdf(c, k + 4) / F0
    return m1, m2 - m1 * m1


def gated_mean_bounds95(limits, dof: int = 1) -> tuple:
    """(expected mean, [lo, hi]) of the mean NIS of updates accepted inside ``NIS <= limits[k]``."""
    limits = np.asarray(limits, dtype=float)
    n = limits.size
    if n == 0:
        return None, [None, None]
    m, v = truncated_chi2_moments(limits, dof)
    mean = float(np.mean(m))
    half = 1.959963984540054 * float(np.sqrt(np.sum(v))) / n
    return mean, [mean - half, mean + half]


def nis_summary(nis, dof: int = 1, window: int = 100, limits=None) -> dict:
    nis = np.asarray(nis, dtype=float)
    n = nis.size
    out = {"nis_mean": float(nis.mean()) if n else None, "nis_dof": int(dof), "nis_count": int(n),
           "nis_bounds95": mean_bounds95(n, dof)}
    if limits is not None and n:
        limits = np.asarray(limits, dtype=float)
        if np.isfinite(limits).all():
            out["nis_gated_mean_expected"], out["nis_gated_bounds95"] = gated_mean_bounds95(limits, dof)
    if n >= window:
        w = nis[: (n // window) * window].reshape(-1, window).mean(axis=1)
        lo, hi = mean_bounds95(window, dof)
        out["nis_window"] = int(window)
        out["nis_window_bounds95"] = [lo, hi]
        out["nis_windows_inside95"] = float(np.mean((w >= lo) & (w <= hi)))
        out["nis_window_min"], out["nis_window_max"] = float(w.min()), float(w.max())
    return out


def nees(errors, covariances) -> np.ndarray:
    """``e_k^T P_k^-1 e_k`` for each row."""
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    return np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])


def nees_summary(errors, covariances) -> dict:
    v = nees(errors, covariances)
    dim = int(np.asarray(errors).shape[1])
    return {"nees_mean": float(v.mean()), "nees_final": float(v[-1]), "nees_dim": dim, "nees_count": int(v.size),
            "nees_final_bounds95": mean_bounds95(1, dim)}


def whiteness(normalised, lags: int = 20) -> dict:
    """Lag autocorrelations of a normalised innovation sequence and the Ljung-Box test."""
    from scipy.stats import chi2

    z = np.asarray(normalised, dtype=float)
    n = z.size
    lags = int(min(lags, max(n - 2, 1)))
    z = z - z.mean()
    den = float(z @ z)
    rho = np.array([float(z[:-k] @ z[k:]) / den for k in range(1, lags + 1)]) if n > lags and den > 0 else np.zeros(0)
    band = 1.96 / np.sqrt(n) if n else float("nan")
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, rho.size + 1)))) if rho.size else 0.0
    return {"autocorrelation": [float(r) for r in rho], "autocorrelation_band95": float(band),
            "autocorrelation_inside95": float(np.mean(np.abs(rho) <= band)) if rho.size else None,
            "ljung_box_q": q, "ljung_box_lags": int(rho.size),
            "ljung_box_p": float(chi2.sf(q, rho.size)) if rho.size else None}


def residual_means(sources, slits, innovations_us, S_us2) -> list:
    """Per (source, slit): count, mean innovation (us) and its standard error."""
    groups = {}
    for s, sl, y, S in zip(sources, slits, innovations_us, S_us2):
        groups.setdefault((s, int(sl)), []).append((y, S))
    out = []
    for (s, sl), v in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        y = np.array([a for a, _ in v])
        S = np.array([b for _, b in v])
        out.append({"source": s, "slit": sl, "n": int(y.size), "mean_us": float(y.mean()),
                    "standard_error_us": float(np.sqrt(S.mean() / y.size))})
    return out


def consistency_block(updates, errors=None, covariances=None, window: int = 100, lags: int = 20) -> dict:
    """The solution's ``consistency`` block from a filter's updates (formats.md section 4)."""
    nis = np.array([u.nis for u in updates])
    y = np.array([u.innovation_s for u in updates]) * 1e6
    S = np.array([u.S_s2 for u in updates]) * 1e12
    limits = [getattr(u, "nis_limit", np.inf) for u in updates]
    out = nis_summary(nis, 1, window, limits)
    out["whiteness"] = whiteness(y / np.sqrt(S), lags) if nis.size > 3 else {}
    out["residual_means"] = residual_means([u.source for u in updates], [u.slit for u in updates], y, S)
    if errors is not None and len(errors):
        out.update(nees_summary(errors, covariances))
    return out
