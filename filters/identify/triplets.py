"""SIMAT and IDONT: triplets of fold peaks and their directions (Chapter 3 I.B steps 4-5).

SIMAT: triplets of peaks whose spacings fit the slit geometry (spacing bounds from the field of
view, spacing 2-3 predicted from spacing 1-2, not merely equal), wrapping past azimuth zero.
IDONT: each triplet's co-latitude z from the slit-1/slit-3 spacing and its azimuth about the spin
axis (relative to the set's azimuth origin) from the three slits, by the closed-form crossing
geometry of :class:`spintrack.models.sensors.slit_scanner.SlitScanner`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spintrack.filters.identify.geometry import (Geometry, colatitude_from_spacing, spacing_table,
                                                 triplet_spacing_bounds_deg)


@dataclass
class Triplet:
    peaks: tuple           # indices into the peak list, slits 1, 2, 3
    phases_s: np.ndarray   # (3,) fold phases, unwrapped (increasing)
    count: int
    z_deg: float
    azimuth_deg: float     # a - s_ref: azimuth about the spin axis from the set's origin
    unit: np.ndarray       # (3,) direction in the frame R(s_ref) H


def find_triplets(peaks, period, geometry: Geometry):
    """SIMAT: peaks (i, j, k) in time order with spacing 1-2 inside the
    geometric bounds and spacing 2-3 within tolerance of the value the
    geometry predicts from spacing 1-2; the fold is extended by one period so
    that triplets across azimuth zero are found. Greedy by total count, each
    peak in one triplet only."""
    if len(peaks) < 3:
        return []
    rate = 360.0 / period
    lo_deg, hi_deg = triplet_spacing_bounds_deg(geometry)
    z, phi, _ = spacing_table(geometry)
    d12_grid, d23_grid = phi[:, 0] - phi[:, 1], phi[:, 1] - phi[:, 2]
    order = np.argsort(d12_grid)
    c = np.array([p.centre_s for p in peaks])
    sig = np.array([p.sigma_s for p in peaks])
    cnt = np.array([p.count for p in peaks])
    m = len(peaks)
    ext_c = np.concatenate([c, c + period])
    ext_i = np.concatenate([np.arange(m), np.arange(m)])
    cands = []
    for i in range(m):
        d = ext_c - c[i]
        js = np.nonzero((d >= lo_deg / rate) & (d <= hi_deg / rate))[0]
        for j in js:
            d12 = (ext_c[j] - c[i]) * rate
            d23_expected = float(np.interp(d12, d12_grid[order], d23_grid[order]))
            tol = 0.03 + 3.0 * rate * np.sqrt(sig[i] ** 2 + 2 * sig[ext_i[j]] ** 2 + 1e-12)
            target = ext_c[j] + d23_expected / rate
            ks = np.nonzero(np.abs(ext_c - target) <= tol / rate)[0]
            for k in ks:
                a, b, cc = i, ext_i[j], ext_i[k]
                if len({a, b, cc}) < 3:
                    continue
                miss = abs(ext_c[k] - target) * rate
                cands.append((-(cnt[a] + cnt[b] + cnt[cc]), miss, a, b, cc, c[i], ext_c[j], ext_c[k]))
    cands.sort()
    used = set()
    out = []
    for _, _, a, b, cc, ta, tb, tc in cands:
        if a in used or b in used or cc in used:
            continue
        used.update((a, b, cc))
        out.append(_make_triplet((a, b, cc), np.array([ta, tb, tc]), int(cnt[a] + cnt[b] + cnt[cc]), rate,
                                 geometry))
    return [tr for tr in out if np.isfinite(tr.z_deg)]


def _make_triplet(idx, phases, count, rate, geometry):
    """IDONT: co-latitude from slits 1 and 3, azimuth from all three."""
    s = phases * rate  # spin azimuth at the three crossings, minus s_ref
    z = float(colatitude_from_spacing(geometry, s[2] - s[0]))
    if not np.isfinite(z):
        return Triplet(idx, phases, count, np.nan, np.nan, np.full(3, np.nan))
    phi, _, _ = geometry.phases(z)
    az = phi[0] + s                       # a - s_ref = phi_j + rate * tau_j
    mean_az = float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(az))))))
    zr, ar = np.radians(z), np.radians(mean_az)
    unit = np.array([np.sin(zr) * np.cos(ar), np.sin(zr) * np.sin(ar), np.cos(zr)])
    return Triplet(idx, phases, count, z, mean_az % 360.0, unit)
