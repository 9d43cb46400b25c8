"""MODULO: fold a data set modulo the period and detect its repeating peaks (Chapter 3 I.B steps 2-3).

Folding per set makes the fold immune to the write gaps and to sddot != 0 (over one 14 s set
sddot = 1.4e-4 deg/s^2 shifts a transit by < 5 us). A peak is a cluster of folded pulses in a
sliding window ~3 sigma wide; the threshold is statistical, a Poisson tail on the background
measured on the fold, so that a noise peak per set is rare (THRESH of Table 3-II made adaptive).
The circular-window helpers here (:func:`circ_diff` above all) serve every later step that works
on the fold.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _circular_window_counts(phase, period, half_window):
    """For sorted phases in [0, period): number of phases within +-half_window (circular)."""
    ext = np.concatenate([phase - period, phase, phase + period])
    lo = np.searchsorted(ext, phase - half_window, side="left")
    hi = np.searchsorted(ext, phase + half_window, side="right")
    return hi - lo


def _window(ph, centre, hw, period):
    """Indices of sorted phases ``ph`` (in [0, period)) within +-hw of
    ``centre`` on the circle, and their wrapped offsets from it."""
    lo, hi = centre - hw, centre + hw
    parts = [np.arange(np.searchsorted(ph, max(lo, 0.0)), np.searchsorted(ph, min(hi, period), side="right"))]
    if lo < 0:
        parts.append(np.arange(np.searchsorted(ph, lo + period), ph.size))
    if hi > period:
        parts.append(np.arange(0, np.searchsorted(ph, hi - period, side="right")))
    idx = np.unique(np.concatenate(parts)) if len(parts) > 1 else parts[0]
    d = circ_diff(ph[idx], centre, period)
    keep = np.abs(d) <= hw
    return idx[keep], d[keep]


def circ_diff(a, b, period):
    """a - b wrapped into [-period/2, period/2)."""
    return (np.asarray(a) - np.asarray(b) + 0.5 * period) % period - 0.5 * period


@dataclass
class Peak:
    centre_s: float        # fold phase of the peak (s after t_ref modulo the period)
    count: int
    members: np.ndarray    # indices into the set's pulse arrays
    sigma_s: float         # standard error of the centre
    width_s: float         # median pulse width


def detect_peaks(t, width, t_ref, period, sigma_s, n_scans, false_peaks=0.02):
    """MODULO: fold ``t`` modulo ``period`` and return repeating peaks.

    A peak is a cluster of folded pulses within +-``3 sigma`` (sigma the
    timing noise plus the period's drift); the detection threshold is the
    smallest count whose Poisson tail, for the background measured on the
    fold, gives fewer than ``false_peaks`` noise peaks per set.
    """
    from scipy.stats import poisson

    n = t.size
    if n == 0:
        return [], 0
    phase = (t - t_ref) % period
    order = np.argsort(phase)
    ph = phase[order]
    hw = max(3.0 * sigma_s, 60e-6)
    if not 4 * hw < period:
        return [], 0           # the window covers the fold (a drift over a huge span): no peak can stand out
    counts = _circular_window_counts(ph, period, hw)
    # background: pulses per window width on the fold (all pulses: an upper bound)
    cells = period / (2 * hw)
    mu = n / cells
    tail_target = false_peaks / cells
    k = int(poisson.isf(tail_target, mu)) + 1
    threshold = max(k, 4, int(np.ceil(0.16 * n_scans)))
    used = np.zeros(n, dtype=bool)
    peaks = []
    for i in np.argsort(-counts, kind="stable"):
        if counts[i] < threshold:
            break
        if used[i]:
            continue
        centre = ph[i]
        for _ in range(3):
            idx, d = _window(ph, centre, hw, period)
            free = ~used[idx]
            if not free.any():
                break
            centre = (centre + float(np.median(d[free]))) % period
        idx, d = _window(ph, centre, hw, period)
        free = ~used[idx]
        idx, d = idx[free], d[free]
        if idx.size < threshold:
            continue
        centre = (centre + float(np.mean(d))) % period
        used[idx] = True
        members = order[np.sort(idx)]
        sd = float(np.std(d)) if idx.size > 2 else sigma_s
        peaks.append(Peak(centre, int(idx.size), members, max(sd, 0.5 * sigma_s) / np.sqrt(idx.size),
                          float(np.nanmedian(width[members])) if np.isfinite(width[members]).any() else np.nan))
    peaks.sort(key=lambda p: p.centre_s)
    return peaks, threshold
