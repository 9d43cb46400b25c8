"""PERIOD: the spin period from the pulse times (seed 001, Chapter 3 I.B step 1).

The histogram of the differences between pulse times that fall inside the configured period
bounds (bin PERSLT = 50 us, Table 3-II); the mean of the fullest bin. Each data set then refines
its own period by a joint least-squares fit of every repeating peak, ``t = c_k + P n`` (to ~1e-7
relative on 25 scans).
"""
from __future__ import annotations

import numpy as np

PERSLT_S = 50e-6           # bin of the period histogram (Table 3-II)


def estimate_period(times_by_set, period_min_s, period_max_s, bin_s=PERSLT_S):
    """PERIOD (Chapter 3 I.B): differences of pulse times in [TMIN, TMAX]
    (within each data set), histogram with bins ``bin_s`` from TMIN - TP to
    TMAX + TP; the mean of the differences in the fullest bin.

    Returns ``(period_s, count_in_bin)`` or ``(None, 0)``.
    """
    diffs = []
    for t in times_by_set:
        t = np.sort(np.asarray(t, dtype=float))
        lo = np.searchsorted(t, t + period_min_s, side="left")
        hi = np.searchsorted(t, t + period_max_s, side="right")
        counts = hi - lo
        if counts.sum() == 0:
            continue
        first = np.repeat(np.arange(t.size), counts)
        offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        diffs.append(t[np.repeat(lo, counts) + offs] - t[first])
    if not diffs:
        return None, 0
    d = np.concatenate(diffs)
    edges = np.arange(period_min_s - bin_s, period_max_s + 2 * bin_s, bin_s)
    # two interleaved histograms (offset by half a bin) so a peak on an edge is not split
    best_n, best_mean = 0, None
    for shift in (0.0, 0.5 * bin_s):
        hist, e = np.histogram(d, bins=edges + shift)
        k = int(np.argmax(hist))
        if hist[k] > best_n:
            inside = d[(d >= e[k]) & (d < e[k + 1])]
            best_n, best_mean = int(hist[k]), float(inside.mean())
    return best_mean, best_n


def refine_period(t, t_ref, period, peaks, sigma_s):
    """Joint least squares ``t = c_k + P n`` over the members of every peak
    (outliers beyond 4 sigma dropped). Returns ``(period, sigma_period)``."""
    rows_t, rows_n, rows_k = [], [], []
    for k, p in enumerate(peaks):
        tm = t[p.members]
        nn = np.round((tm - t_ref - p.centre_s) / period)
        rows_t.append(tm - t_ref)
        rows_n.append(nn)
        rows_k.append(np.full(tm.size, k))
    if not rows_t:
        return period, np.inf
    tt, nn, kk = (np.concatenate(r) for r in (rows_t, rows_n, rows_k))
    keep = np.ones(tt.size, dtype=bool)
    est, sig = period, np.inf
    for _ in range(2):
        # eliminate the offsets: regress (t - mean_k t) on (n - mean_k n)
        if keep.sum() < 4:
            break
        tk = np.bincount(kk[keep], tt[keep], minlength=len(peaks))
        nk = np.bincount(kk[keep], nn[keep], minlength=len(peaks))
        ck = np.bincount(kk[keep], minlength=len(peaks)).astype(float)
        ck[ck == 0] = 1
        dt = tt - (tk / ck)[kk]
        dn = nn - (nk / ck)[kk]
        sxx = float(np.sum(dn[keep] ** 2))
        if sxx <= 0:
            break
        est = float(np.sum(dn[keep] * dt[keep]) / sxx)
        res = dt - est * dn
        sig_res = max(float(np.std(res[keep])), 1e-7)
        sig = sig_res / np.sqrt(sxx)
        keep = np.abs(res) < 4 * max(sig_res, sigma_s)
    return est, sig
