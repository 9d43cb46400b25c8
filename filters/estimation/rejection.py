"""Outlier rejection of the batch solvers: SCAT's k x RMS cut and the variance factor of what it keeps.

Chapter 3 III (SCAT): transits beyond k times the RMS residual are dropped and the problem re-solved
(:func:`reject_pass`, shared by the attitude batch and the orbit's differential correction). The kept
residuals are then a normal truncated at the threshold, so their chi-square under-estimates the variance:
:func:`variance_factor` corrects for it with the variance of the truncated normal
(:func:`truncation_variance`, the ``scipy.stats.truncnorm(-k, k).var()``).
"""
from __future__ import annotations

import math

import numpy as np


def truncation_variance(k_sigma: float) -> float:
    """Variance of a unit normal truncated to |z| < k_sigma:
    1 - 2 k phi(k) / (2 Phi(k) - 1) (the ``scipy.stats.truncnorm(-k, k).var()``)."""
    from scipy.stats import norm

    k = float(k_sigma)
    if k > 12.0:
        return 1.0
    return 1.0 - 2.0 * k * float(norm.pdf(k)) / (2.0 * float(norm.cdf(k)) - 1.0)


def reject_pass(z: np.ndarray, used: np.ndarray, reject_k: float):
    """One pass of the outlier loop: ``(used & |z| <= reject_k * RMS(z[used]), reject_k * RMS)``.

    The k-sigma rejection of :func:`spintrack.filters.estimation.batch.solve` (SCAT's 2 x RMS), shared with the orbit's differential
    correction (:func:`spintrack.filters.navigation.differential_correction.solve_orbit`); the caller
    re-solves on the kept rows and calls it again until no row goes or its passes run out.

    >>> reject_pass(np.array([1.0, -1.0, 1.0, -1.0, 9.0]), np.ones(5, bool), 1.5)[0].tolist()
    [True, True, True, True, False]
    """
    used = np.asarray(used, dtype=bool)
    rms = float(np.sqrt(np.mean(np.asarray(z)[used] ** 2)))
    return used & (np.abs(z) <= reject_k * rms), reject_k * rms


def variance_factor(r_w: np.ndarray, dof: int, threshold_w: float | None) -> float:
    """Post-fit variance factor of unit-weight residuals.

    Without rejection: sum r^2 / dof. When rows beyond ``threshold_w``
    (unit-weight) were rejected, the kept residuals follow a normal of
    variance v truncated at that threshold, whose variance is
    v c(threshold / sqrt(v)): solve ``v c(T/sqrt v) = sum r^2 / dof`` for v
    (brentq; the left side increases from 0 to T^2/3)."""
    if dof <= 0:
        return float("nan")
    s2 = float(np.sum(r_w ** 2)) / dof
    if threshold_w is None or not np.isfinite(threshold_w):
        return s2
    T2 = float(threshold_w) ** 2
    if s2 >= T2 / 3.0 * (1.0 - 1e-9):
        return s2
    from scipy.optimize import brentq

    h = lambda v: v * truncation_variance(math.sqrt(T2 / v)) - s2  # noqa: E731
    hi = s2
    while h(hi) < 0:
        hi *= 2.0
    return float(brentq(h, s2 * 0.999999, hi, xtol=1e-14 * s2, rtol=1e-12))
