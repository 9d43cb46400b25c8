"""Lost-in-space identification: raw pulses to labelled transits (issue 3).

The SCAT pipeline of seed 001, Chapter 3 I.B (Figure 3-4, Table 3-II), with
the extensions of issue 3:

1. PERIOD: histogram of the differences between pulse times that fall inside
   the configured period bounds (bin PERSLT = 50 us); the mean of the fullest
   bin, then refined per data set by a joint least-squares fit of every
   repeating peak, ``t = c_k + P n`` (to ~1e-7 relative on 25 scans).
2. MODULO: per data set, fold modulo the period and detect peaks (clusters
   of folded pulses in a sliding window ~3 sigma wide). Folding per set makes
   the fold immune to the write gaps and to sddot != 0 (over one 14 s set
   sddot = 1.4e-4 deg/s^2 shifts a transit by < 5 us). The threshold is
   statistical: a Poisson tail on the measured background, so that a noise
   peak per set is rare (THRESH of Table 3-II made adaptive).
3. SIMAT: triplets of peaks whose spacings fit the slit geometry (spacing
   bounds from the field of view, spacing 2-3 predicted from spacing 1-2,
   not merely equal), wrapping past azimuth zero.
4. IDONT: each triplet's co-latitude z from the slit-1/slit-3 spacing and its
   azimuth about the spin axis (relative to the set's azimuth origin) from
   the three slits, by the closed-form crossing geometry of
   :class:`spintrack.models.sensors.slit_scanner.SlitScanner`.
5. LINK: the inter-triplet separations (independent of the axis) matched
   against a sorted, cached table of catalog pair separations (whole sky, as
   lost-in-space star trackers do), closed triangles with the right
   handedness, ranked by RMS; then a two-star match when only two triplets
   exist (co-latitudes about the a-priori axis and further confirmed peaks
   make it unique). Each candidate is turned into an attitude (Kabsch),
   refined by a small least-squares fit (axis, azimuth origin, sigma,
   epsilon) and verified GENTIME-style: every catalog source's transits are
   predicted and the candidate is kept only if enough predictions are
   confirmed by observed peaks and no other candidate comes close.
6. Labelling: every peak matched to a prediction (triplet members, single-
   and double-slit detections, planets), the Moon's trailing-edge egress
   (pulse centre + width/2, Chapter 2 E), the rest noise; transit-time
   conflicts (two predictions within a rotational slit width) are reported.

Without ``per_set`` the data sets share one spin axis: sets that failed on
their own (or disagree) are identified again with the consensus axis by a
one-dimensional vote on the azimuth origin.

The coarse attitude fit here is a local least squares on fold peaks (the
batch solver of issue 4 refines it on the raw pulses).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import combinations

import numpy as np

from spintrack.models.frames import H_matrix, axis_to_ra_dec, well_conditioned_frame, xi_from_axis
from spintrack.models.sensors.slit_scanner import slit_phase_deg  # noqa: F401  (the closed form; also spintrack.filters.identify.scat's API)

# Table 3-II parameters (seconds unless stated)
MAXWD_S = 1000e-6          # maximum width of a star pulse
PERSLT_S = 50e-6           # bin of the period histogram
EID_DEG = 0.20             # SCAT's separation tolerance (we widen it for slit-parameter errors)
SEPARATION_TOL_DEG = 0.35  # tolerance on triplet-pair separations (nominal sigma may be 0.25 deg off)
VERIFY_TOL_DEG = 0.45      # azimuth tolerance of the first GENTIME check, before the fit
MAX_PAIR_SEP_DEG = 170.0
BRIGHT_TIER_MAG = 3.0      # first LINK pool: instrument magnitude <= this
PLANETS = ("venus", "mars", "jupiter", "mercury", "saturn")
PLANET_NAMES = {"venus": "Venus", "mars": "Mars", "jupiter": "Jupiter", "mercury": "Mercury", "saturn": "Saturn"}
PLANET_B_V = {"venus": 0.82, "mars": 1.36, "jupiter": 0.87, "mercury": 0.93, "saturn": 1.04}
PAIR_TABLE_FORMAT = 1
WEAK_FALSE_PROBABILITY = 1e-4  # a faint source's cluster at its predicted place: Poisson false-alarm level


@dataclass
class Identification:
    """Per-row labels of a tape and what identification found.

    ``source[i]`` is ``"HIP n"``, a planet name or ``"Moon"``, or None (noise,
    sun pulses, earth edges); ``slit[i]`` 1..3 or 0. ``status`` is
    ``"identified"``, ``"partial"`` (some sets failed) or
    ``"not identified: <why>"``; ``reason`` says why in words.
    """

    source: list
    slit: np.ndarray
    period_s: float | None
    attitude: dict
    sets: list = field(default_factory=list)
    conflicts: list = field(default_factory=list)
    status: str = "not identified"
    reason: str = ""

    @property
    def identified(self) -> bool:
        return self.status in ("identified", "partial")

    def stars(self) -> list[str]:
        """Distinct catalog stars labelled."""
        return sorted({s for s in self.source if s and s.startswith("HIP ")})

    def n_labelled(self) -> int:
        return int(sum(1 for s in self.source if s))


# --------------------------------------------------------------------------
# Geometry: crossing azimuths about the spin axis (closed form)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Geometry:
    """Slit geometry used by the search (nominal configuration values)."""

    sigma_deg: float
    gamma_deg: float
    epsilon_deg: float
    offset_deg: float
    halfwidth_deg: float
    slit_width_arcmin: float
    transit_sigma_s: float

    @classmethod
    def from_config(cls, config):
        s = config.sensor
        return cls(s.sigma_deg, s.gamma_deg, s.epsilon_deg, s.optical_axis_offset_deg, s.field_halfwidth_deg,
                   s.slit_width_arcmin, s.transit_sigma_us * 1e-6)

    def phases(self, z_deg, sigma_deg=None, epsilon_deg=None, egress_offset=0.0):
        return slit_phase_deg(z_deg, self.sigma_deg if sigma_deg is None else sigma_deg, self.gamma_deg,
                              self.epsilon_deg if epsilon_deg is None else epsilon_deg, self.offset_deg,
                              self.halfwidth_deg, egress_offset)

    @property
    def zenith_centre_deg(self) -> float:
        return self.sigma_deg - self.offset_deg


@lru_cache(maxsize=16)
def _spacing_table(geometry: Geometry):
    """(z grid, phi grid (N,3), all-visible mask) over co-latitudes 35-88 deg."""
    z = np.arange(35.0, 88.0, 0.005)
    phi, _, vis = geometry.phases(z)
    return z, phi, vis.all(axis=1)


def triplet_spacing_bounds_deg(geometry: Geometry, margin_deg: float = 1.0):
    """(min, max) of the slit-1 to slit-2 azimuth spacing over co-latitudes
    where all three slits are in the field, widened by ``margin_deg`` of
    co-latitude (SIMAT's HDTMIN, HDTMAX derived from the geometry)."""
    z, phi, ok = _spacing_table(geometry)
    zs = z[ok]
    lo_z, hi_z = zs.min() - margin_deg, zs.max() + margin_deg
    sel = (z >= lo_z) & (z <= hi_z)
    d12 = phi[sel, 0] - phi[sel, 1]
    return float(d12.min()), float(d12.max())


def colatitude_from_spacing(geometry: Geometry, d13_deg):
    """IDONT: co-latitude z (deg) from the slit-1/slit-3 azimuth spacing."""
    z, phi, _ = _spacing_table(geometry)
    d13 = phi[:, 0] - phi[:, 2]
    order = np.argsort(d13)
    return np.interp(d13_deg, d13[order], z[order], left=np.nan, right=np.nan)


# --------------------------------------------------------------------------
# PERIOD and MODULO
# --------------------------------------------------------------------------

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
    d = _circ_diff(ph[idx], centre, period)
    keep = np.abs(d) <= hw
    return idx[keep], d[keep]


def _circ_diff(a, b, period):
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


# --------------------------------------------------------------------------
# SIMAT and IDONT
# --------------------------------------------------------------------------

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
    z, phi, _ = _spacing_table(geometry)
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


# --------------------------------------------------------------------------
# Catalog pool and the indexed pair table
# --------------------------------------------------------------------------

@dataclass
class Pool:
    """Candidate sources of one tape: catalog stars then planets."""

    names: list
    mag: np.ndarray          # instrument magnitude
    directions: np.ndarray   # (N, 3) ICRS (stars: at the tape epoch; planets: per set, see planet_dirs)
    n_stars: int
    star_rows: np.ndarray    # row of each star in the full catalogue (for the pair table)
    planet_dirs: dict = field(default_factory=dict)  # set -> (n_planets, 3)

    def directions_for_set(self, set_id):
        if set_id in self.planet_dirs and self.planet_dirs[set_id].size:
            return np.concatenate([self.directions[:self.n_stars], self.planet_dirs[set_id]])
        return self.directions


def _pair_table_path(hips: np.ndarray, decade: int):
    from spintrack.models.paths import cache_dir

    digest = hashlib.sha1(hips.astype(np.int64).tobytes()).hexdigest()[:12]
    return cache_dir() / f"pairs-v{PAIR_TABLE_FORMAT}-{len(hips)}-{digest}-{decade}.npz"


@lru_cache(maxsize=4)
def _pair_table_cached(key: tuple, directions_bytes: bytes, n: int, decade: int):
    hips = np.frombuffer(key[0], dtype=np.int64)
    path = _pair_table_path(hips, decade)
    if path.exists():
        try:
            with np.load(path) as z:
                return z["sep"], z["i"], z["j"]
        except Exception:  # noqa: BLE001 - a damaged cache is rebuilt
            pass
    u = np.frombuffer(directions_bytes, dtype=np.float64).reshape(n, 3)
    i, j = np.triu_indices(n, k=1)
    sep = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", u[i], u[j]), -1.0, 1.0)))
    keep = sep <= MAX_PAIR_SEP_DEG
    order = np.argsort(sep[keep], kind="stable")
    sep, i, j = sep[keep][order], i[keep][order].astype(np.int32), j[keep][order].astype(np.int32)
    try:
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, sep=sep, i=i, j=j)
        tmp.replace(path)
    except OSError:
        pass
    return sep, i, j


def pair_table(hips, directions, decade):
    """Sorted separations (deg) of every catalog pair closer than
    ``MAX_PAIR_SEP_DEG``: ``(sep, i, j)``, cached in ``cache_dir()`` (keyed on
    the stars and the decade of the positions: proper motion moves the
    separations by < 0.01 deg in ten years)."""
    hips = np.ascontiguousarray(hips, dtype=np.int64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    return _pair_table_cached((hips.tobytes(),), d.tobytes(), len(hips), int(decade))


@lru_cache(maxsize=8)
def _catalog(limit):
    from spintrack.models.catalog import load_bright_stars

    return load_bright_stars(limit)


def build_pool(epoch: str, set_mid_times, config) -> Pool:
    """Catalog stars brighter than ``[search] magnitude_limit`` (instrument
    magnitude ordering for the LINK tiers) and the planets at each set's
    mid-time as seen from the geostationary spacecraft."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.catalog import instrument_magnitude
    from spintrack.models.timescales import time_from_utc

    limit = float(config.search.magnitude_limit)
    cat = _catalog(limit)
    t0 = time_from_utc(epoch)
    jd = float(t0.tt)
    dirs = cat.directions_icrs(jd)
    names = cat.names()
    mags = np.asarray(cat.instrument_mag, dtype=float)
    pool = Pool(list(names), mags.copy(), dirs, len(names), np.arange(len(names)))
    mids = np.atleast_1d(np.asarray([m for _, m in set_mid_times], dtype=float))
    if mids.size:
        times = time_from_utc(epoch, mids)
        pos, vel = eph.spacecraft_geostationary(times, config.spacecraft.longitude_deg,
                                                config.spacecraft.latitude_deg)
        pdirs, pnames, pmags = [], [], []
        for planet in PLANETS:
            unit, _ = eph.apparent_body(planet, times, pos, vel)
            vmag = np.asarray(eph.planet_magnitude(planet, times, pos), dtype=float)
            imag = instrument_magnitude(np.nan_to_num(vmag, nan=9.0), np.full(vmag.shape, PLANET_B_V[planet]))
            if not np.nanmin(imag) <= limit:
                continue
            pdirs.append(np.atleast_2d(unit))
            pnames.append(PLANET_NAMES[planet])
            pmags.append(float(np.nanmin(imag)))
        if pnames:
            stack = np.stack(pdirs, axis=1)  # (n_sets, n_planets, 3)
            pool.names += pnames
            pool.mag = np.concatenate([pool.mag, pmags])
            pool.directions = np.concatenate([pool.directions, stack[0]])
            pool.planet_dirs = {sid: stack[k] for k, (sid, _) in enumerate(set_mid_times)}
    return pool


# --------------------------------------------------------------------------
# Attitude in the set frame: u' = Q S with Q = R(s_ref) H
# --------------------------------------------------------------------------

def kabsch(observed, catalog, weights=None):
    """Rotation Q minimising sum w |observed - Q catalog|^2 (rows are vectors)."""
    w = np.ones(len(observed)) if weights is None else np.asarray(weights, dtype=float)
    M = (observed * w[:, None]).T @ catalog
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _rotvec_matrix(v):
    theta = float(np.linalg.norm(v))
    if theta < 1e-15:
        return np.eye(3)
    k = v / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def predict_phases(Q, directions, rate, period, geometry: Geometry, sigma_deg=None, epsilon_deg=None):
    """Fold phases (s) of every source's crossing of each slit for the set
    attitude Q (GENTIME in the fold): ``(tau (N,3), visible (N,3), off_axis (N,3))``."""
    u = directions @ Q.T
    z = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
    a = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
    phi, off, vis = geometry.phases(z, sigma_deg, epsilon_deg)
    tau = ((a[:, None] - phi) % 360.0) / rate
    return tau % period, vis, off


@dataclass
class Match:
    Q: np.ndarray
    sigma_deg: float
    epsilon_deg: float
    peak_source: np.ndarray   # per peak: pool row or -1
    peak_slit: np.ndarray     # per peak: 1..3 or 0
    n_matched: int
    n_sources: int            # sources with >= 2 matched slits
    rms_s: float
    score: float


def _evaluate(Q, pool_dirs, centres, weights, rate, period, geometry, tol_s, sigma_deg=None, epsilon_deg=None):
    tau, vis, _ = predict_phases(Q, pool_dirs, rate, period, geometry, sigma_deg, epsilon_deg)
    ps, pl, miss = _match_peaks(tau, vis, centres, period, tol_s)
    ok = ps >= 0
    if ok.any():
        per_source = np.bincount(ps[ok], minlength=len(pool_dirs))
        n_sources = int(np.sum(per_source >= 2))
        rms = float(np.sqrt(np.mean(miss[ok] ** 2)))
        score = float(np.sum(weights[ok] * (per_source[ps[ok]] >= 2)))
    else:
        n_sources, rms, score = 0, np.inf, 0.0
    return Match(Q, geometry.sigma_deg if sigma_deg is None else sigma_deg,
                 geometry.epsilon_deg if epsilon_deg is None else epsilon_deg,
                 ps, pl, int(ok.sum()), n_sources, rms, score)


def fit_set_attitude(Q0, pool_dirs, centres, sigmas, ps, pl, rate, period, geometry, axis_prior=None,
                     free_slits=True):
    """Small least squares on matched peaks: rotation (3), and sigma,
    epsilon when there are enough peaks (priors 0.5 deg on each; a prior on
    the axis when ``axis_prior`` = (axis_in_Q_frame_unused, unit_S1, sigma_deg))."""
    from scipy.optimize import least_squares

    ok = ps >= 0
    idx = np.nonzero(ok)[0]
    if idx.size < 3:
        return Q0, geometry.sigma_deg, geometry.epsilon_deg, np.inf
    dirs = pool_dirs[ps[idx]]
    slits = pl[idx] - 1
    obs = centres[idx]
    w = 1.0 / np.maximum(sigmas[idx], 2e-6)
    n_slit = 2 if (free_slits and idx.size >= 7) else (1 if (free_slits and idx.size >= 5) else 0)

    def unpack(x):
        Q = _rotvec_matrix(x[:3]) @ Q0
        sg = geometry.sigma_deg + (x[3] if n_slit >= 1 else 0.0)
        ep = geometry.epsilon_deg + (x[4] if n_slit >= 2 else 0.0)
        return Q, sg, ep

    def resid(x):
        Q, sg, ep = unpack(x)
        u = dirs @ Q.T
        z = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
        a = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
        phi, _, _ = geometry.phases(z, sg, ep)
        tau = ((a - phi[np.arange(idx.size), slits]) % 360.0) / rate
        r = _circ_diff(tau, obs, period) * w
        extra = []
        if n_slit >= 1:
            extra.append(x[3] / 0.5)
        if n_slit >= 2:
            extra.append(x[4] / 0.5)
        if axis_prior is not None:
            axis_s1, prior_deg = axis_prior
            ang = np.degrees(np.arccos(np.clip(Q[2] @ axis_s1, -1.0, 1.0)))
            extra.append(ang / prior_deg)
        return np.concatenate([r, np.array(extra)])

    x0 = np.zeros(3 + n_slit)
    sol = least_squares(resid, x0, method="trf", x_scale=np.r_[np.full(3, 1e-3), np.full(n_slit, 0.1)],
                        max_nfev=60)
    Q, sg, ep = unpack(sol.x)
    r = sol.fun[:idx.size] / w
    return Q, sg, ep, float(np.sqrt(np.mean(r ** 2)))


def params_from_set_frame(Q, t_ref, rate_deg_s, sigma_deg, gamma_deg, epsilon_deg):
    """Fixed-axis parameters (ICRF, t = 0 at the tape epoch) from Q = R(s_ref) H."""
    from spintrack.models.attitude import fixed_axis_in_frame

    axis = Q[2] / np.linalg.norm(Q[2])
    P, xi1, xi2 = well_conditioned_frame(axis)
    H = np.asarray(H_matrix(xi1, xi2)) @ P       # acts on S1 components
    Rm = Q @ H.T
    s_ref = float(np.degrees(np.arctan2(Rm[0, 1], Rm[0, 0])))
    params = dict(xi1_deg=xi1, xi2_deg=xi2, s0_deg=s_ref - rate_deg_s * t_ref, sdot_deg_s=rate_deg_s,
                  sddot_deg_s2=0.0, sdddot_deg_s3=0.0, gamma_deg=float(gamma_deg), sigma_deg=float(sigma_deg),
                  epsilon_deg=float(epsilon_deg))
    if P is not np.eye(3) and not np.allclose(P, np.eye(3)):
        params = fixed_axis_in_frame(params, P.T)
    ra, dec = axis_to_ra_dec(axis)
    params["ra_deg"], params["dec_deg"] = float(ra), float(dec)
    params["s0_deg"] = float(params["s0_deg"]) % 360.0
    return params


def _match_peaks(tau, vis, centres, period, tol_s, mag=None, mag_weight=0.15):
    """Assign each observed peak to a visible prediction within ``tol_s``
    (one peak per prediction, closest first). With ``mag`` (per source) the
    cost is ``d / tol + mag_weight * mag``: of two predictions inside the
    tolerance the brighter source wins, as the brighter pulse does on the
    detector (Chapter 3 I.B, GENTIME's transit-time conflicts)."""
    src, slit = np.nonzero(vis)
    m = centres.size
    ps = np.full(m, -1)
    pl = np.zeros(m, dtype=int)
    miss = np.full(m, np.inf)
    if src.size == 0 or m == 0:
        return ps, pl, miss
    pred = tau[src, slit]
    order = np.argsort(pred)
    pred_s = pred[order]
    pad = min(2, order.size)
    ext = np.concatenate([pred_s[-pad:] - period, pred_s, pred_s[:pad] + period])
    ext_k = np.concatenate([order[-pad:], order, order[:pad]])
    pos = np.searchsorted(ext, centres)
    offs = np.arange(-2, 2)
    cand = np.clip(pos[:, None] + offs[None, :], 0, ext.size - 1)        # (m, 4)
    d = np.abs(ext[cand] - centres[:, None])
    k = ext_k[cand]
    cost = d / tol_s
    if mag is not None:
        cost = cost + mag_weight * np.asarray(mag, dtype=float)[src[k]]
    cost = np.where(d <= tol_s, cost, np.inf)
    best_col = np.argmin(cost, axis=1)
    rows = np.arange(m)
    kbest, dbest, cbest = k[rows, best_col], d[rows, best_col], cost[rows, best_col]
    ok = np.isfinite(cbest)
    taken = {}
    for i in np.nonzero(ok)[0][np.argsort(cbest[ok])]:
        if kbest[i] not in taken:
            taken[kbest[i]] = i
    for kk, i in taken.items():
        ps[i], pl[i], miss[i] = src[kk], slit[kk] + 1, dbest[i]
    return ps, pl, miss



# --------------------------------------------------------------------------
# One data set
# --------------------------------------------------------------------------

@dataclass
class SetData:
    set_id: int
    rows: np.ndarray          # tape rows of this set's pulses (all widths)
    t: np.ndarray
    width: np.ndarray
    star_mask: np.ndarray     # width <= MAXWD (or unknown)
    t_ref: float
    period: float = np.nan
    period_sigma: float = np.inf
    n_scans: int = 0
    peaks: list = field(default_factory=list)
    threshold: int = 0
    triplets: list = field(default_factory=list)
    match: Match | None = None
    status: str = ""
    method: str = ""

    @property
    def rate(self):
        return 360.0 / self.period

    def centres(self):
        return np.array([p.centre_s for p in self.peaks])

    def sigmas(self):
        return np.array([p.sigma_s for p in self.peaks])

    def weights(self):
        return np.array([float(p.count) for p in self.peaks])


def analyse_set(sd: SetData, period0: float, geometry: Geometry):
    """PERIOD refinement, MODULO, SIMAT and IDONT for one data set."""
    t = sd.t[sd.star_mask]
    w = sd.width[sd.star_mask]
    span = float(t.max() - t.min()) if t.size else 0.0
    sd.n_scans = max(1, int(round(span / period0)))
    period = period0
    sigma = geometry.transit_sigma_s
    for _ in range(2):
        drift = 1e-6 * period * sd.n_scans / 2 if period is period0 else 0.0
        peaks, thr = detect_peaks(t, w, sd.t_ref, period, np.hypot(sigma, drift), sd.n_scans)
        if not peaks:
            break
        period, psig = refine_period(t, sd.t_ref, period, peaks, sigma)
        sd.period_sigma = psig
    sd.period = period
    peaks, thr = detect_peaks(t, w, sd.t_ref, period, sigma, sd.n_scans)
    # members index the star-mask subset: map to set-local indices
    local = np.nonzero(sd.star_mask)[0]
    for p in peaks:
        p.members = local[p.members]
    sd.peaks, sd.threshold = peaks, thr
    sd.triplets = find_triplets(peaks, period, geometry)
    return sd


def _band_mask(pool_dirs, axis, geometry, margin_deg):
    z = np.degrees(np.arccos(np.clip(pool_dirs @ axis, -1.0, 1.0)))
    return np.abs(z - geometry.zenith_centre_deg) <= geometry.halfwidth_deg + margin_deg


def _same_attitude(Q1, Q2, tol_deg=0.5):
    c = (np.trace(Q1 @ Q2.T) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) < tol_deg


def _finish_candidate(sd, Q, pool_dirs, geometry, axis_prior=None):
    """Fit a candidate on its matched peaks, then verify with a tight tolerance.

    Only peaks of sources seen in at least two slits enter the fit, and
    residuals beyond 4 robust sigma are dropped before the refit (a noise
    peak next to a faint star's prediction must not pull the attitude)."""
    centres, sig, wts = sd.centres(), sd.sigmas(), sd.weights()
    m = _evaluate(Q, pool_dirs, centres, wts, sd.rate, sd.period, geometry, VERIFY_TOL_DEG / sd.rate)
    sg, ep = geometry.sigma_deg, geometry.epsilon_deg
    rms = np.inf
    for tol_deg in (0.15, 0.05, None):
        ps, pl = _multi_slit_only(m.peak_source, m.peak_slit)
        for _ in range(2):
            Q, sg, ep, rms = fit_set_attitude(Q, pool_dirs, centres, sig, ps, pl, sd.rate, sd.period, geometry,
                                              axis_prior)
            if not np.isfinite(rms):
                return m
            tau, _, _ = predict_phases(Q, pool_dirs, sd.rate, sd.period, geometry, sg, ep)
            ok = ps >= 0
            r = np.zeros(ps.size)
            r[ok] = _circ_diff(tau[ps[ok], pl[ok] - 1], centres[ok], sd.period)
            robust = 1.4826 * float(np.median(np.abs(r[ok]))) if ok.any() else 0.0
            bad = ok & (np.abs(r) > max(4.0 * robust, 4.0 * float(np.median(sig)), 15e-6))
            if not bad.any():
                break
            ps, pl = ps.copy(), pl.copy()
            ps[bad], pl[bad] = -1, 0
        tol = (tol_deg / sd.rate) if tol_deg else max(5.0 * rms, 25e-6)
        m = _evaluate(Q, pool_dirs, centres, wts, sd.rate, sd.period, geometry, tol, sg, ep)
    m.rms_s = rms
    return m


def _multi_slit_only(ps, pl):
    ps, pl = ps.copy(), pl.copy()
    ok = ps >= 0
    if ok.any():
        counts = np.bincount(ps[ok])
        single = ok & (counts[np.where(ok, ps, 0)] < 2)
        ps[single], pl[single] = -1, 0
    return ps, pl


def _triangle_candidates(trips, pool_dirs, sep, pi, pj, allowed, tol_deg):
    """LINK: catalog triangles matching three triplets' separations, with the
    same handedness; sorted by RMS separation error."""
    u = np.array([t.unit for t in trips])
    d = [np.degrees(np.arccos(np.clip(u[a] @ u[b], -1, 1))) for a, b in ((0, 1), (1, 2), (2, 0))]
    edges = []
    for dd in d:
        lo, hi = np.searchsorted(sep, dd - tol_deg), np.searchsorted(sep, dd + tol_deg, side="right")
        i, j, s = pi[lo:hi], pj[lo:hi], sep[lo:hi]
        ok = allowed[i] & allowed[j]
        i, j, s = i[ok], j[ok], s[ok]
        edges.append((np.concatenate([i, j]), np.concatenate([j, i]), np.concatenate([s, s]) - dd))
    (ax, ay, ae), (bx, by, be), (cx, cy, ce) = edges
    if ax.size == 0 or bx.size == 0 or cx.size == 0:
        return []
    n = len(allowed)
    ca = dict(zip((cx.astype(np.int64) * n + cy).tolist(), ce.tolist()))  # key C*n + A
    order = np.argsort(bx, kind="stable")
    bxs = bx[order]
    out = []
    sign_obs = np.sign(np.linalg.det(u))
    for x, y, e1 in zip(ax.tolist(), ay.tolist(), ae.tolist()):
        lo, hi = np.searchsorted(bxs, y), np.searchsorted(bxs, y, side="right")
        for q in order[lo:hi]:
            zc = int(by[q])
            if zc == x:
                continue
            e3 = ca.get(zc * n + x)
            if e3 is None:
                continue
            cat = pool_dirs[[x, y, zc]]
            if np.sign(np.linalg.det(cat)) != sign_obs:
                continue
            rms = np.sqrt((e1 ** 2 + be[q] ** 2 + e3 ** 2) / 3.0)
            out.append((rms, (x, y, zc)))
    out.sort()
    return out


def _pair_candidates(trips, pool_dirs, sep, pi, pj, allowed, tol_deg, apriori_axis, geometry):
    """Two-star match: catalog pairs with the separation of two triplets and,
    with an a-priori axis, co-latitudes and azimuth difference near it."""
    u = np.array([t.unit for t in trips[:2]])
    dd = np.degrees(np.arccos(np.clip(u[0] @ u[1], -1, 1)))
    lo, hi = np.searchsorted(sep, dd - tol_deg), np.searchsorted(sep, dd + tol_deg, side="right")
    i, j = pi[lo:hi], pj[lo:hi]
    ok = allowed[i] & allowed[j]
    i, j = np.concatenate([i[ok], j[ok]]), np.concatenate([j[ok], i[ok]])
    err = np.abs(np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", pool_dirs[i], pool_dirs[j]), -1, 1))) - dd)
    if apriori_axis is not None and i.size:
        z1 = np.degrees(np.arccos(np.clip(pool_dirs[i] @ apriori_axis, -1, 1)))
        z2 = np.degrees(np.arccos(np.clip(pool_dirs[j] @ apriori_axis, -1, 1)))
        keep = (np.abs(z1 - trips[0].z_deg) < 2.5) & (np.abs(z2 - trips[1].z_deg) < 2.5)
        i, j, err = i[keep], j[keep], err[keep]
    order = np.argsort(err)
    return [(float(err[k]), (int(i[k]), int(j[k]))) for k in order]


def identify_set(sd: SetData, pool: Pool, pairs, geometry: Geometry, apriori_axis=None, max_combos=12):
    """LINK + GENTIME verification for one analysed set; sets ``sd.match`` and
    ``sd.status`` ("identified" or "not identified: why")."""
    trips = sorted(sd.triplets, key=lambda tr: -tr.count)
    if len(trips) < 2:
        sd.status = (f"not identified: {len(trips)} triplet(s) among {len(sd.peaks)} repeating peaks "
                     "(at least two usable stars are needed)")
        return sd
    pool_dirs = pool.directions_for_set(sd.set_id)
    n_all = len(pool_dirs)
    sep, pi, pj = pairs
    base = np.zeros(n_all, dtype=bool)
    base[:pool.n_stars] = True
    if apriori_axis is not None:
        base &= _band_mask(pool_dirs, apriori_axis, geometry, 4.0)
    planets = np.zeros(n_all, dtype=bool)
    planets[pool.n_stars:] = True
    tiers = [base & (pool.mag[:n_all] <= BRIGHT_TIER_MAG), base]
    prior = (apriori_axis, 3.0) if apriori_axis is not None else None
    best, tried = None, []
    top = trips[:6]

    def consider(Q):
        nonlocal best
        for other in tried:
            if _same_attitude(Q, other):
                return None
        tried.append(Q)
        m = _finish_candidate(sd, Q, pool_dirs, geometry, prior)
        if not (np.isfinite(m.rms_s) and m.rms_s <= _rms_limit_s(sd)):
            m.n_sources = min(m.n_sources, 1)   # a fit that leaves more than the noise confirms nothing
        if best is None or (m.n_sources, m.n_matched, -m.rms_s) > (best.n_sources, best.n_matched, -best.rms_s):
            if best is not None and best.n_sources >= 2:
                m.runner_up = best
            best = m
        elif best is not None and m.n_sources >= 2:
            ru = getattr(best, "runner_up", None)
            if ru is None or (m.n_sources, m.n_matched) > (ru.n_sources, ru.n_matched):
                best.runner_up = m
        return m

    # Triangles (three usable stars), SCAT order: largest total count first
    if len(top) >= 3:
        combos = sorted(combinations(range(len(top)), 3), key=lambda c: -sum(top[k].count for k in c))[:max_combos]
        for tier in tiers:
            for combo in combos:
                tri = [top[k] for k in combo]
                cands = _triangle_candidates(tri, pool_dirs, sep, pi, pj, tier, SEPARATION_TOL_DEG)
                # planets are not in the pair table: they enter through verification
                for rms, (x, y, zc) in cands[:8]:
                    obs = np.array([t.unit for t in tri])
                    Q = kabsch(obs, pool_dirs[[x, y, zc]])
                    consider(Q)
                if _explains_most(best, sd):
                    break
            if _explains_most(best, sd):
                break
    # Two usable stars
    if best is None or best.n_sources < 3:
        for a, b in list(combinations(range(min(len(top), 4)), 2)):
            pair_trips = [top[a], top[b]]
            for tier in tiers:
                cands = _pair_candidates(pair_trips, pool_dirs, sep, pi, pj, tier, SEPARATION_TOL_DEG,
                                         apriori_axis, geometry)
                for err, (x, y) in cands[:40]:
                    obs = np.array([t.unit for t in pair_trips])
                    Q = kabsch(obs, pool_dirs[[x, y]])
                    consider(Q)
            if best is not None and best.n_sources >= 3:
                break
    return _decide(sd, best, apriori_axis, geometry, pool)


def _rms_limit_s(sd):
    """Largest acceptable fold-peak RMS: 4 x the median peak-centre error, at least 20 us."""
    return max(20e-6, 4.0 * float(np.median(sd.sigmas()))) if sd.peaks else 20e-6


def _explains_most(m, sd):
    """A candidate good enough to stop searching: it fits to the noise and
    confirms at least 70 % of the triplets (and at least four sources)."""
    return (m is not None and np.isfinite(m.rms_s) and m.rms_s <= _rms_limit_s(sd)
            and m.n_sources >= max(4, int(np.ceil(0.7 * len(sd.triplets)))))


def _decide(sd, best, apriori_axis, geometry, pool, method="link"):
    if best is None:
        sd.status = f"not identified: no catalog match for {len(sd.triplets)} triplet(s)"
        return sd
    ru = getattr(best, "runner_up", None)
    rms_limit = _rms_limit_s(sd)
    if not np.isfinite(best.rms_s) or best.rms_s > rms_limit:
        sd.status = (f"not identified: best match leaves {best.rms_s * 1e6:.0f} us RMS on the fold peaks "
                     f"(limit {rms_limit * 1e6:.0f} us)")
        return sd
    need = 3
    if apriori_axis is not None or best.n_matched >= 9:
        need = 2
    if best.n_sources < need:
        sd.status = (f"not identified: only {best.n_sources} source(s) confirmed by predicted transits "
                     f"({best.n_matched} peaks), {need} needed")
        return sd
    if ru is not None and ru.n_sources >= best.n_sources and ru.n_matched >= best.n_matched - 1:
        sd.status = (f"not identified: ambiguous, two attitudes confirm {best.n_sources} sources "
                     f"({best.n_matched} and {ru.n_matched} peaks)")
        return sd
    sd.match = best
    sd.method = method
    sd.status = "identified"
    return sd


def identify_set_with_axis(sd: SetData, ref_Q, ref_sigma, ref_eps, pool: Pool, geometry: Geometry):
    """A set identified with a known axis (from the other sets): vote on the
    azimuth-origin shift delta, Q = R(delta) ref_Q, then fit and verify."""
    if not sd.peaks:
        sd.status = "not identified: no repeating peaks"
        return sd
    pool_dirs = pool.directions_for_set(sd.set_id)
    tau, vis, _ = predict_phases(ref_Q, pool_dirs, sd.rate, sd.period, geometry, ref_sigma, ref_eps)
    bright = pool.mag[:len(pool_dirs)] <= BRIGHT_TIER_MAG + 0.5
    pred = tau[vis & bright[:, None]]
    c = sd.centres()
    if pred.size == 0:
        sd.status = "not identified: no catalog source predicted in the field"
        return sd
    shifts = ((pred[None, :] - c[:, None]) % sd.period).ravel()
    binw = 4 * geometry.transit_sigma_s
    hist, edges = np.histogram(shifts, bins=np.arange(0, sd.period + binw, binw))
    hist2 = hist + np.roll(hist, -1)
    k = int(np.argmax(hist2))
    shift = edges[k] + binw
    second = np.max(np.delete(hist2, [(k + d) % hist2.size for d in (-1, 0, 1)]))
    delta_deg = shift * sd.rate
    from spintrack.models.frames import R_matrix

    Q = np.asarray(R_matrix(delta_deg)) @ ref_Q
    m = _finish_candidate(sd, Q, pool_dirs, geometry, None)
    if hist2[k] < 3 or hist2[k] < 2 * second:
        sd.status = f"not identified: azimuth vote with the known axis is not decisive ({hist2[k]} vs {second})"
        return sd
    if m.n_matched < 4:
        sd.status = f"not identified: only {m.n_matched} peaks confirmed with the known axis"
        return sd
    m.runner_up = None
    return _decide(sd, m, ref_Q[2], geometry, pool, method="known-axis")


# --------------------------------------------------------------------------
# Labelling (GENTIME + COMPAR on the raw pulses)
# --------------------------------------------------------------------------

def _rotational_slit_width_s(geometry, rate):
    """ROTSW: the rotational slit width in time (7.6 arcmin at 600 deg/s: 211 us)."""
    return geometry.slit_width_arcmin / 60.0 / rate


def label_set(sd: SetData, pool: Pool, geometry: Geometry, moon=None):
    """Labels for every pulse of an identified set: ``(source_idx (n,), slit (n,),
    conflicts list, peak table)``; source index -1 is noise, -2 the Moon."""
    from scipy.stats import poisson

    m = sd.match
    n = sd.t.size
    lab_src = np.full(n, -1)
    lab_slit = np.zeros(n, dtype=int)
    pool_dirs = pool.directions_for_set(sd.set_id)
    tau, vis, _ = predict_phases(m.Q, pool_dirs, sd.rate, sd.period, geometry, m.sigma_deg, m.epsilon_deg)
    period = sd.period
    # per-pulse timing noise: the configured value, or the spread measured in
    # the repeating peaks if larger (daylight residuals reach 45-90 us)
    spread = [p.sigma_s * np.sqrt(p.count) for p in sd.peaks if p.count >= 8]
    sigma = max(geometry.transit_sigma_s, float(np.median(spread)) if spread else 0.0)
    # conflicts: predicted transits (any slit) closer than ROTSW
    rotsw = _rotational_slit_width_s(geometry, sd.rate)
    src, slit = np.nonzero(vis)
    pred = tau[src, slit]
    order = np.argsort(pred)
    conflicts = []
    if order.size > 1:
        ps_sorted = pred[order]
        gaps = np.diff(np.concatenate([ps_sorted, ps_sorted[:1] + period]))
        for q in np.nonzero(gaps < rotsw)[0]:
            a, b = order[q], order[(q + 1) % order.size]
            conflicts.append({"set": int(sd.set_id), "sources": [pool.names[src[a]], pool.names[src[b]]],
                              "slits": [int(slit[a] + 1), int(slit[b] + 1)],
                              "separation_us": float(gaps[q] * 1e6)})
    # matched peaks (tight tolerance)
    tol = max(5.0 * m.rms_s, 40e-6) if np.isfinite(m.rms_s) else 100e-6
    centres = sd.centres()
    ps, pl, _ = _match_peaks(tau, vis, centres, period, tol, pool.mag[:len(pool_dirs)])
    matched = {(int(ps[i]), int(pl[i])): (centres[i], sd.peaks[i].width_s) for i in range(len(sd.peaks))
               if ps[i] >= 0}
    peak_count = {(int(ps[i]), int(pl[i])): sd.peaks[i].count for i in range(len(sd.peaks)) if ps[i] >= 0}
    source_count = {}
    for (s_i, _j), c in peak_count.items():
        source_count[s_i] = max(source_count.get(s_i, 0), c)
    # weak clusters at predicted transits of other sources (no look-elsewhere: a fixed place)
    in_peak = np.zeros(n, dtype=bool)
    for p in sd.peaks:
        in_peak[p.members] = True
    ts = sd.t[sd.star_mask & ~in_peak]
    ph = np.sort((ts - sd.t_ref) % period)
    hw = 3.0 * sigma
    mu = ts.size * 2 * (hw + tol) / period
    k_weak = max(3, int(poisson.isf(WEAK_FALSE_PROBABILITY, mu)) + 1)
    strong = np.array([c for c, _ in matched.values()])
    strong_sources = {s_i for (s_i, _j) in matched}
    weak = {}
    for s_i, j in zip(src, slit):
        key = (int(s_i), int(j + 1))
        if key in matched or int(s_i) not in strong_sources:
            continue   # weak clusters only complete sources that repeat in another slit
        c = tau[s_i, j]
        if strong.size and np.min(np.abs(_circ_diff(strong, c, period))) < rotsw:
            continue
        d = _circ_diff(ph, c, period)
        sel = np.abs(d) <= hw + tol
        if sel.sum() >= k_weak:
            weak[key] = ((c + float(np.median(d[sel]))) % period, np.nan)
    matched.update(weak)
    # COMPAR: raw pulses against the labelled peaks, one per scan, nearest first
    phase = (sd.t - sd.t_ref) % period
    scan = np.floor((sd.t - sd.t_ref) / period)
    tol_p = 3.5 * sigma
    cand = []
    for (s_i, j), (c, wmed) in matched.items():
        d = _circ_diff(phase, c, period)
        tol_here = tol_p if (s_i, j) not in weak else 2.5 * sigma
        sel = np.nonzero((np.abs(d) <= tol_here) & sd.star_mask)[0]
        if np.isfinite(wmed) and wmed > 0:
            sel = sel[np.abs(np.log(sd.width[sel] / wmed)) <= 0.35]
        for r in sel:
            cand.append((abs(d[r]), int(r), s_i, j, int(np.round((sd.t[r] - sd.t_ref - c) / period))))
    # ambiguous conflicts: a matched transit with another source's prediction
    # within ROTSW, both bright enough to be seen: leave those pulses unlabelled
    seen = {s_i for (s_i, j) in matched if (s_i, j) not in weak}   # sources with a repeating peak
    blocked = []
    for (s_i, j), (c, _w) in matched.items():
        near = np.abs(_circ_diff(pred, c, period)) < min(rotsw, 3.0 * sigma)
        for q in np.nonzero(near)[0]:
            other = int(src[q])
            if other == s_i:
                continue
            # ambiguous only if the other source repeats about as often as this transit's peak
            if (other in seen and abs(pool.mag[other] - pool.mag[s_i]) < 1.0
                    and source_count.get(other, 0) >= 0.5 * peak_count.get((s_i, j), 0)):
                blocked.append((s_i, j))
                for cf in conflicts:
                    if {pool.names[s_i], pool.names[other]} == set(cf["sources"]):
                        cf["unlabelled"] = True
    blocked = set(blocked)
    cand = [cd for cd in cand if (cd[2], cd[3]) not in blocked]
    cand.sort()
    taken_transit = set()
    for d, r, s_i, j, k in cand:
        if lab_src[r] != -1 or (s_i, j, k) in taken_transit:
            continue
        taken_transit.add((s_i, j, k))
        lab_src[r], lab_slit[r] = s_i, j
    # the Moon: trailing-edge egress = centre + width/2 (Chapter 2 E)
    if moon is not None:
        unit, radius_deg = moon
        moon_lab = _label_moon(sd, m, unit, radius_deg, geometry, lab_src)
        for r, j in moon_lab:
            lab_src[r], lab_slit[r] = -2, j
    return lab_src, lab_slit, conflicts, matched


def _label_moon(sd, m, unit, radius_deg, geometry, lab_src):
    zeta = 0.5 * geometry.slit_width_arcmin / 60.0 * np.pi / 180.0 * np.sin(np.radians(geometry.zenith_centre_deg))
    offset = np.sin(np.radians(radius_deg) + zeta)
    u = m.Q @ unit
    z = np.degrees(np.arccos(np.clip(u[2], -1, 1)))
    a = np.degrees(np.arctan2(u[1], u[0]))
    phi, off, vis = slit_phase_deg(z, m.sigma_deg, geometry.gamma_deg, m.epsilon_deg, geometry.offset_deg,
                                   geometry.halfwidth_deg + radius_deg, egress_offset=offset)
    out = []
    w = np.nan_to_num(sd.width, nan=0.0)
    egress = sd.t + 0.5 * w
    phase = (egress - sd.t_ref) % sd.period
    free = lab_src == -1
    for j in range(3):
        if not vis[0, j]:
            continue
        c = ((a - phi[0, j]) % 360.0) / sd.rate
        d = _circ_diff(phase, c, sd.period)
        sel = np.nonzero(free & (np.abs(d) <= 400e-6) & (w > 300e-6))[0]
        if sel.size < 3:
            continue
        centre = float(np.median(d[sel]))
        spread = max(4.0 * 1.4826 * float(np.median(np.abs(d[sel] - centre))), 30e-6)
        sel = sel[np.abs(d[sel] - centre) <= spread]
        if sel.size < 3:
            continue
        scan = np.round((egress[sel] - sd.t_ref - c - centre) / sd.period)
        best = {}
        for r, k in zip(sel, scan):
            if k not in best or abs(d[r] - centre) < abs(d[best[k]] - centre):
                best[k] = r
        out.extend((int(r), j + 1) for r in best.values())
    return out


# --------------------------------------------------------------------------
# Labelling after identification (Chapter 3 I.B steps 8-13): batch
# refinement on the raw pulses, GENTIME, and labels by likelihood
# --------------------------------------------------------------------------

POSTERIOR_GATE = 0.995     # a pulse is labelled only if its source/slit hypothesis has this posterior
WINDOW_SIGMA = 5.0         # candidate pulses within this many sigma of a predicted transit
P_DETECT_FLOOR = 0.01      # (source, slit) hit rates below this are not hypotheses (a faint star's
                           # occasional pulse is then left unlabelled, never given to a neighbour)
KEY_FALSE_PROBABILITY = 1e-4  # a (source, slit) whose hits noise explains this often is not a hypothesis
ENUMERATE_MAX = 12         # largest component (transits + pulses) solved exactly; larger ones: unlabelled
C_KM_S = 299792.458


def observer_velocity_km_s(epoch, mids, config):
    """(n_sets, 3) ICRS barycentric velocity of the geostationary spacecraft at
    each set's mid time (the Earth's from DE421 plus the GEO rotation speed)."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    times = time_from_utc(epoch, np.asarray(mids, dtype=float))
    _, vel = eph.spacecraft_geostationary(times, config.spacecraft.longitude_deg, config.spacecraft.latitude_deg)
    earth = np.asarray(eph.ephemeris()["earth"].at(times).velocity.km_per_s, dtype=float).T
    return np.atleast_2d(earth + vel)


def aberrate(directions, velocity_km_s):
    """Apparent directions (stellar aberration to first order in v/c, error
    ~(v/c)^2 = 1e-8 rad): u' = (u + beta - (u . beta) u) / |...|. The
    differential aberration across the 30 deg field (~10 arcsec, ~4 us) is
    what a rotation of the catalog frame cannot absorb."""
    beta = np.asarray(velocity_km_s, dtype=float) / C_KM_S
    u = np.asarray(directions, dtype=float)
    v = u + beta[None, :] - (u @ beta)[:, None] * u
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scanner(geometry: Geometry):
    from spintrack.models.sensors.slit_scanner import SlitScanner

    return SlitScanner(slit_width_arcmin=geometry.slit_width_arcmin, field_halfwidth_deg=geometry.halfwidth_deg,
                       optical_axis_offset_deg=geometry.offset_deg,
                       transit_sigma_us=geometry.transit_sigma_s * 1e6)


def confident_transits(sd: SetData, excluded=None):
    """Pulses of the repeating peaks matched to sources seen in >= 2 slits,
    one per scan (nearest the peak centre): ``(pulse index, source, slit)``
    arrays for the batch refinement (SCAT's identified peaks, TTI/MST/MSL)."""
    m = sd.match
    ps, pl = _multi_slit_only(m.peak_source, m.peak_slit)
    rows, srcs, slits = [], [], []
    for k, p in enumerate(sd.peaks):
        if ps[k] < 0:
            continue
        mem = np.asarray(p.members)
        if excluded is not None:
            mem = mem[~excluded[mem]]
        if mem.size == 0:
            continue
        d = _circ_diff((sd.t[mem] - sd.t_ref) % sd.period, p.centre_s, sd.period)
        scan = np.round((sd.t[mem] - sd.t_ref - p.centre_s) / sd.period).astype(np.int64)
        order = np.lexsort((np.abs(d), scan))
        first = np.ones(order.size, dtype=bool)
        first[1:] = scan[order][1:] != scan[order][:-1]
        keep = mem[order[first]]
        rows.append(keep)
        srcs.append(np.full(keep.size, ps[k]))
        slits.append(np.full(keep.size, pl[k]))
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(srcs), np.concatenate(slits)


def refine_set_attitude(sd: SetData, directions, geometry: Geometry, sigma_us=None, excluded=None):
    """Batch weighted least squares (:func:`spintrack.filters.estimation.batch.solve`, Chapter 3
    I.B step 9) on the confidently labelled pulses of one set, started from
    the fold fit. Free: axis (xi1, xi2), s0, sdot, and sigma, epsilon when
    at least three sources in >= 2 slits constrain them (Gamma fixed: it is
    not separable from sigma on one set, Appendix D). sddot is left fixed:
    over one 25-scan set (14 s) the observed 1.4e-4 deg/s^2 bends the
    azimuth by < 3 us after the linear fit, well under the 30 us noise.

    Returns ``(params, solution)`` or ``(None, None)`` if the fit fails.
    """
    from spintrack.filters.estimation.batch import solve
    from spintrack.filters.estimation.observations import Observations

    idx, src, slit = confident_transits(sd, excluded)
    if idx.size < 8:
        return None, None
    m = sd.match
    p0 = params_from_set_frame(m.Q, sd.t_ref, sd.rate, m.sigma_deg, geometry.gamma_deg, m.epsilon_deg)
    p0 = {k: v for k, v in p0.items() if k not in ("ra_deg", "dec_deg")}
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
    if len(set(src.tolist())) >= 3 and idx.size >= 40:
        free += ["sigma_deg", "epsilon_deg"]
    obs = Observations(t=sd.t[idx], directions=directions[src], slit=slit, row=idx, source=list(src))
    sigma_us = geometry.transit_sigma_s * 1e6 if sigma_us is None else sigma_us
    try:
        sol = solve(obs, p0, free, sigma_us=sigma_us, reject_k=3.0, reject_passes=2)
    except (ValueError, np.linalg.LinAlgError):
        return None, None
    if not sol.converged or not np.isfinite(sol.rms_residual_us):
        return None, None
    return dict(sol.parameters), sol


def predict_set_transits(params, directions, geometry: Geometry, t_start, t_end, sources=None):
    """GENTIME: every transit of the given sources (rows of ``directions``)
    across the three slits in [t_start, t_end] (:meth:`SlitScanner.predict_transits`)."""
    sources = np.arange(len(directions)) if sources is None else np.asarray(sources)
    if sources.size == 0:
        return {"t": np.zeros(0), "source": np.zeros(0, int), "slit": np.zeros(0, int), "width_s": np.zeros(0)}
    tr = _scanner(geometry).predict_transits(params, directions[sources], t_start, t_end)
    tr["source"] = sources[tr["source"]]
    return tr


def _component_posteriors(T, R, edges, p, mag, merge_pairs):
    """Exact posteriors for one small component of transits ``T`` and pulses
    ``R`` (local indices) joined by ``edges`` = {(transit, pulse): likelihood
    ratio p N(dt) / lambda}. Each transit gives at most one pulse, each pulse
    is one transit or noise. An undetected transit weighs (1 - p); a transit
    hidden by a brighter one detected within a pulse width (the detector
    gives one pulse, the brighter's) weighs 1. Returns {(t, r): posterior}."""
    by_t = {t: [] for t in T}
    for (t, r), w in edges.items():
        by_t[t].append((r, w))
    post = {e: 0.0 for e in edges}
    total = 0.0
    order = list(T)

    def rec(i, used, assigned, weight):
        nonlocal total
        if i == len(order):
            wt = weight
            for t in order:
                if t in assigned:
                    continue
                hidden = any(b in assigned for b in merge_pairs.get(t, ()))
                wt *= 1.0 if hidden else (1.0 - p[t])
            total += wt
            for t, r in assigned.items():
                post[(t, r)] += wt
            return
        t = order[i]
        rec(i + 1, used, assigned, weight)
        for r, w in by_t[t]:
            if r in used:
                continue
            used.add(r)
            assigned[t] = r
            rec(i + 1, used, assigned, weight * w)
            del assigned[t]
            used.discard(r)

    rec(0, set(), {}, 1.0)
    return {e: v / total for e, v in post.items()} if total > 0 else post


def likelihood_labels(t, pred_t, pred_key, pred_mag, pred_width, p_key, sigma_s, noise_rate_hz, available,
                      width_ratio=None):
    """Posterior of every (pulse, predicted transit) pairing.

    ``width_ratio(pulse, key)``, if given, multiplies each pairing's
    likelihood ratio by the pulse width's density under that (source, slit)
    over its density among noise pulses.

    ``t`` pulse times; ``pred_t`` predicted transit times with ``pred_key``
    (index of its (source, slit)), ``pred_mag`` (brightness, for the merge
    rule), ``pred_width`` (pulse duration); ``p_key`` detection probability
    per key; ``available`` pulses that may be a star. The star density at a
    pulse is ``p N(dt; sigma)``, the noise density ``lambda``; components of
    transits and pulses linked by a window of +-WINDOW_SIGMA sigma are solved
    exactly (:func:`_component_posteriors`). Returns ``(pulse, transit,
    posterior)`` arrays of every candidate pairing.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    use_t = p_key[pred_key] >= P_DETECT_FLOOR
    tr_idx = np.nonzero(use_t)[0]
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    if tr_idx.size == 0:
        return empty
    order = np.argsort(pred_t[tr_idx])
    tr_idx = tr_idx[order]
    tp = pred_t[tr_idx]
    pulses = np.nonzero(available)[0]
    tt = t[pulses]
    half = WINDOW_SIGMA * sigma_s
    lo = np.searchsorted(tp, tt - half)
    hi = np.searchsorted(tp, tt + half, side="right")
    cnt = hi - lo
    if cnt.sum() == 0:
        return empty
    e_pulse = np.repeat(np.arange(pulses.size), cnt)
    e_tr = lo[e_pulse] + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    d = tt[e_pulse] - tp[e_tr]
    pk = p_key[pred_key[tr_idx[e_tr]]]
    ratio = pk * np.exp(-0.5 * (d / sigma_s) ** 2) / (np.sqrt(2 * np.pi) * sigma_s * noise_rate_hz)
    if width_ratio is not None:
        ratio = ratio * width_ratio(pulses[e_pulse], pred_key[tr_idx[e_tr]])
    # merge pairs: transits closer than their mean pulse width
    gaps = np.diff(tp)
    close = np.nonzero(gaps < 0.5 * (pred_width[tr_idx][1:] + pred_width[tr_idx][:-1]))[0]
    # graph: transits 0..nT-1, pulses nT..nT+nR-1; merge pairs and pulse edges link them
    nT, nR = tp.size, pulses.size
    rows = np.concatenate([e_tr, close])
    cols = np.concatenate([nT + e_pulse, close + 1])
    g = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(nT + nR, nT + nR))
    _, comp = connected_components(g, directed=False)
    e_comp = comp[e_tr]
    post = np.zeros(e_tr.size)
    # single-transit components (the usual case): closed form
    n_tr_in = np.bincount(comp[:nT], minlength=nT + nR)
    single = n_tr_in[e_comp] == 1
    if single.any():
        p_t = pk[single]
        s_ratio = np.bincount(e_comp[single], weights=ratio[single], minlength=nT + nR)
        post[single] = ratio[single] / ((1.0 - p_t) + s_ratio[e_comp[single]])
    multi = np.nonzero(~single)[0]
    if multi.size:
        merge_of = {}
        for q in close:
            a, b = int(q), int(q) + 1
            ma, mb = pred_mag[tr_idx[a]], pred_mag[tr_idx[b]]
            if ma <= mb:
                merge_of.setdefault(b, []).append(a)   # b hidden when a (brighter) is detected
            if mb <= ma:
                merge_of.setdefault(a, []).append(b)
        groups = {}
        for k in multi:
            groups.setdefault(int(e_comp[k]), []).append(int(k))
        tr_of_comp = {}
        for q in np.nonzero(n_tr_in[comp[:nT]] > 1)[0]:
            tr_of_comp.setdefault(int(comp[q]), []).append(int(q))
        for c, ks in groups.items():
            T = tr_of_comp.get(c, [])
            R = sorted({int(e_pulse[k]) for k in ks})
            if len(T) + len(R) > ENUMERATE_MAX:
                continue   # left unlabelled: too entangled to call
            edges = {(int(e_tr[k]), int(e_pulse[k])): float(ratio[k]) for k in ks}
            pt = {q: float(p_key[pred_key[tr_idx[q]]]) for q in T}
            res = _component_posteriors(T, R, edges, pt, None, {q: merge_of.get(q, ()) for q in T})
            for k in ks:
                post[k] = res[(int(e_tr[k]), int(e_pulse[k]))]
    return pulses[e_pulse], tr_idx[e_tr], post


def _width_model(log_w, available, pu, tq, post, pred_key, pred_width_s, n_keys, bin_log=0.04, prior_n=3.0):
    """Pulse-width likelihood ratio from the set itself (None if widths are unknown).

    Star pulses of one (source, slit) have nearly one width (the rotational
    slit width scaled by brightness, Chapter 2 footnote 6); noise pulses
    spread widely. Star side: per (source, slit) a normal in log width, mean
    from the posterior-weighted pulses (shrunk toward the predicted width
    plus the set's common offset with ``prior_n`` pseudo-pulses), one common
    scatter. Noise side: a smoothed histogram of the log widths of pulses no
    source explains (posterior < 0.5), half a count per bin as floor.
    """
    ok = np.isfinite(log_w)
    if ok.sum() < 50:
        return None
    w_post = post * np.isfinite(log_w[pu])
    lw = np.nan_to_num(log_w[pu])
    kq = pred_key[tq]
    s0 = np.bincount(kq, weights=w_post, minlength=n_keys)
    if s0.sum() < 20:
        return None
    s1 = np.bincount(kq, weights=w_post * lw, minlength=n_keys)
    lw_pred = np.log(np.bincount(pred_key, weights=pred_width_s, minlength=n_keys)
                     / np.maximum(np.bincount(pred_key, minlength=n_keys), 1))
    seen = s0 > 3
    offset = float(np.median(s1[seen] / s0[seen] - lw_pred[seen])) if seen.any() else 0.0
    mean = (s1 + prior_n * (lw_pred + offset)) / (s0 + prior_n)
    resid = lw - mean[kq]
    scatter = max(float(np.sqrt(np.sum(w_post * resid ** 2) / max(w_post.sum(), 1.0))), 0.02)
    var_k = scatter ** 2 * (1.0 + 1.0 / (s0 + prior_n))
    explained = np.zeros(log_w.size)
    np.add.at(explained, pu, post)
    bg = available & ok & (explained < 0.5)
    if bg.sum() < 30:
        return None
    lo, hi = float(np.nanmin(log_w[ok])) - 3 * bin_log, float(np.nanmax(log_w[ok])) + 3 * bin_log
    edges = np.arange(lo, hi + bin_log, bin_log)
    hist, _ = np.histogram(log_w[bg], bins=edges)
    hist = np.convolve(hist.astype(float), [0.25, 0.5, 0.25], mode="same") + 0.5
    dens = hist / (hist.sum() * bin_log)

    def ratio(pulse, key):
        x = log_w[pulse]
        good = np.isfinite(x)
        xs = np.where(good, x, 0.0)
        star = np.exp(-0.5 * (xs - mean[key]) ** 2 / var_k[key]) / np.sqrt(2 * np.pi * var_k[key])
        b = np.clip(np.searchsorted(edges, xs) - 1, 0, dens.size - 1)
        return np.where(good, star / dens[b], 1.0)

    return ratio


def label_set_likelihood(sd: SetData, pool: Pool, geometry: Geometry, velocity_km_s=None, moon=None,
                         em_iterations=3):
    """Labels of one identified set after a batch refinement (SCAT steps 8-13).

    1. Refine the attitude on the confidently labelled pulses
       (:func:`refine_set_attitude`).
    2. Predict every catalog source's transits (GENTIME).
    3. Label each pulse by likelihood: a (source, slit) hypothesis has
       density ``p_det N(dt; sigma_fit)``, noise has the set's measured rate
       ``lambda``; ``p_det`` is the set's own hit rate of that (source, slit)
       and ``lambda`` the rate of pulses not explained by sources, both
       re-estimated from the posteriors (EM, ``em_iterations``). A pulse is
       labelled only when one hypothesis has posterior > POSTERIOR_GATE;
       two sources within a slit width compete in the same posterior, and
       the pulse stays unlabelled unless one dominates.

    Returns ``(source_idx (n,), slit (n,), conflicts, info)`` like
    :func:`label_set` (-1 noise, -2 Moon), or None when the refinement
    fails (the caller falls back to :func:`label_set`).
    """
    n = sd.t.size
    lab_src = np.full(n, -1)
    lab_slit = np.zeros(n, dtype=int)
    moon_rows = []
    if moon is not None:
        unit, radius_deg = moon
        moon_rows = _label_moon(sd, sd.match, unit, radius_deg, geometry, lab_src)
    excluded = np.zeros(n, dtype=bool)
    for r, _j in moon_rows:
        excluded[r] = True
    pool_dirs = pool.directions_for_set(sd.set_id).copy()
    if velocity_km_s is not None:
        pool_dirs[:pool.n_stars] = aberrate(pool_dirs[:pool.n_stars], velocity_km_s)
    params, sol = refine_set_attitude(sd, pool_dirs, geometry, excluded=excluded)
    if params is None:
        return None
    sigma_fit = float(sol.sigma_us * np.sqrt(max(sol.variance_factor, 0.25))) * 1e-6
    from spintrack.models.attitude import FixedAxis

    axis = np.asarray(FixedAxis.spin_axis(params), dtype=float)
    band = np.nonzero(_band_mask(pool_dirs, axis, geometry, 1.0))[0]
    t_lo, t_hi = float(sd.t.min()) - 0.01, float(sd.t.max()) + 0.01
    pred = predict_set_transits(params, pool_dirs, geometry, t_lo, t_hi, band)
    key_src, key_slit = pred["source"], pred["slit"]
    keys, pred_key = np.unique(key_src * 4 + key_slit, return_inverse=True)
    n_pred_key = np.bincount(pred_key, minlength=keys.size).astype(float)
    pred_mag = pool.mag[key_src] + 0.009 * pred["off_axis_deg"] ** 2
    available = sd.star_mask & ~excluded
    span = max(t_hi - t_lo, 1e-3)
    # starting values: hit rate in +-2 sigma minus the noise expected there
    lam = float(available.sum()) / span
    ts = np.sort(sd.t[available])
    hits = (np.searchsorted(ts, pred["t"] + 2 * sigma_fit) - np.searchsorted(ts, pred["t"] - 2 * sigma_fit)) > 0
    noise_hit = 1.0 - np.exp(-lam * 4 * sigma_fit)
    rate = np.bincount(pred_key, weights=hits, minlength=keys.size) / n_pred_key
    p_key = np.clip((rate - noise_hit) / max(0.954 - noise_hit, 1e-3), 0.0, 0.995)
    # a (source, slit) is a hypothesis only if its hits are not explained by
    # noise: Poisson tail of the hit count below KEY_FALSE_PROBABILITY
    # (otherwise noise pulses in its windows would make their own hit rate)
    from scipy.stats import poisson

    n_hits = np.bincount(pred_key, weights=hits, minlength=keys.size)
    significant = poisson.sf(n_hits - 1, n_pred_key * noise_hit) < KEY_FALSE_PROBABILITY
    log_w = np.log(np.where(np.isfinite(sd.width) & (sd.width > 0), sd.width, np.nan))
    width_ratio = None
    for it in range(em_iterations + 1):
        pu, tq, post = likelihood_labels(sd.t, pred["t"], pred_key, pred_mag, pred["width_s"], p_key, sigma_fit,
                                         lam, available, width_ratio)
        if it == em_iterations:
            break
        width_ratio = _width_model(log_w, available, pu, tq, post, pred_key, pred["width_s"], keys.size)
        # M step (Beta(1, 1) prior on each hit rate); noise: pulses not explained by sources
        expected = np.bincount(pred_key[tq], weights=post, minlength=keys.size)
        p_key = np.clip((expected + 1.0) / (n_pred_key + 2.0), 0.0, 0.995)
        p_key[expected < 0.5] = 0.0
        # keys noise may explain compete for pulses (a faint star's real
        # pulse is not given to its neighbour) but are never labels
        p_key[~significant] = np.minimum(p_key[~significant], 0.5)
        lam = max((float(available.sum()) - float(post.sum())) / span, 1.0 / span)
    good = (post > POSTERIOR_GATE) & significant[pred_key[tq]]
    lab_src[pu[good]] = key_src[tq[good]]
    lab_slit[pu[good]] = key_slit[tq[good]]
    for r, j in moon_rows:
        lab_src[r], lab_slit[r] = -2, j
    # conflicts: predicted transits of two detectable sources closer than ROTSW (reported, as GENTIME does)
    rotsw = _rotational_slit_width_s(geometry, sd.rate)
    conflicts = []
    live = np.nonzero(p_key[pred_key] >= P_DETECT_FLOOR)[0]
    order = live[np.argsort(pred["t"][live])]
    seen = set()
    for a, b in zip(order[:-1], order[1:]):
        if pred["t"][b] - pred["t"][a] < rotsw and key_src[a] != key_src[b]:
            pair = (int(key_src[a]), int(key_slit[a]), int(key_src[b]), int(key_slit[b]))
            if pair in seen:
                continue
            seen.add(pair)
            both = [r for r in np.nonzero((np.abs(sd.t - pred["t"][a]) < 3 * sigma_fit) |
                                          (np.abs(sd.t - pred["t"][b]) < 3 * sigma_fit))[0]]
            conflicts.append({"set": int(sd.set_id), "sources": [pool.names[pair[0]], pool.names[pair[2]]],
                              "slits": [pair[1], pair[3]],
                              "separation_us": float((pred["t"][b] - pred["t"][a]) * 1e6),
                              "unlabelled": bool(both) and all(lab_src[r] == -1 for r in both)})
    info = {"params": params, "solution": sol, "sigma_s": sigma_fit, "noise_rate_hz": lam,
            "p_detect": {(int(k // 4), int(k % 4)): float(p) for k, p in zip(keys, p_key) if p > 0}}
    return lab_src, lab_slit, conflicts, info


# --------------------------------------------------------------------------
# The tape
# --------------------------------------------------------------------------

def _moon_for_sets(epoch, mids, config):
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    times = time_from_utc(epoch, np.asarray(mids, dtype=float))
    pos, vel = eph.spacecraft_geostationary(times, config.spacecraft.longitude_deg, config.spacecraft.latitude_deg)
    unit, dist = eph.apparent_body("moon", times, pos, vel)
    return np.atleast_2d(unit), np.atleast_1d(eph.moon_apparent_radius_deg(dist))


def identify_tape(tape, config, per_set=False, refine=True) -> Identification:
    """Label every row of ``tape`` (a :class:`spintrack.filters.io.tape.Tape`) with its
    source and slit, from the pulses alone (config: slit nominals, period
    bounds, magnitude limit and optional a-priori axis).

    With ``per_set`` each data set is identified on its own (as SCAT did);
    otherwise sets that fail alone are identified with the axis the others
    agree on. Never a guess: a set that cannot be identified uniquely keeps
    no labels and its status says why.

    With ``refine`` (default) each identified set is labelled by
    :func:`label_set_likelihood` (batch refinement, GENTIME, posterior
    gate); otherwise, or if its refinement fails, by the fold windows of
    :func:`label_set`.
    """
    n_rows = len(tape)
    source = [None] * n_rows
    slit = np.zeros(n_rows, dtype=np.int64)
    geometry = Geometry.from_config(config)
    is_pulse = np.asarray(tape.kind) == "pulse"
    set_ids = np.asarray(tape.set_id)
    t_all = np.asarray(tape.t, dtype=float)
    w_all = np.asarray(tape.width, dtype=float)
    sets = []
    for sid in np.unique(set_ids[is_pulse]):
        rows = np.nonzero(is_pulse & (set_ids == sid))[0]
        if rows.size == 0:
            continue
        t = t_all[rows]
        w = w_all[rows]
        star = ~(w > MAXWD_S)
        sets.append(SetData(int(sid), rows, t, w, star, float(t[0])))
    fail = lambda why: Identification(source, slit, None, {}, [], [], f"not identified: {why}", why)  # noqa: E731
    if not sets:
        return fail("the tape holds no star-scanner pulses")
    s = config.search
    period0, nbin = estimate_period([sd.t[sd.star_mask] for sd in sets], s.period_min_s, s.period_max_s)
    if period0 is None or nbin < 5:
        return fail(f"no spin period between {s.period_min_s} and {s.period_max_s} s "
                    f"({nbin} pulse-time differences in the best bin)")
    for sd in sets:
        analyse_set(sd, period0, geometry)
    mids = [(sd.set_id, 0.5 * (sd.t[0] + sd.t[-1])) for sd in sets]
    pool = build_pool(tape.epoch, mids, config)
    pairs = pair_table(_catalog(float(config.search.magnitude_limit)).hip, pool.directions[:pool.n_stars],
                       _decade(tape.epoch))
    apriori = None
    if config.apriori is not None and config.apriori.spin_axis_ra_deg is not None:
        from spintrack.models.frames import ra_dec_to_axis

        apriori = ra_dec_to_axis(config.apriori.spin_axis_ra_deg, config.apriori.spin_axis_dec_deg)
    for sd in sets:
        identify_set(sd, pool, pairs, geometry, apriori)
    ok = [sd for sd in sets if sd.match is not None]
    if not per_set and ok:
        ref = max(ok, key=lambda sd: (sd.match.n_sources, sd.match.n_matched))
        axis = ref.match.Q[2]
        for sd in sets:
            if sd.match is not None and _axis_sep_deg(sd.match.Q[2], axis) <= 0.5:
                continue
            before = sd.status if sd.match is None else f"disagreed with the common axis by " \
                f"{_axis_sep_deg(sd.match.Q[2], axis):.2f} deg"
            sd.match = None
            identify_set_with_axis(sd, ref.match.Q, ref.match.sigma_deg, ref.match.epsilon_deg, pool, geometry)
            if sd.match is None:
                sd.status = f"{sd.status} (alone: {before.replace('not identified: ', '')})"
    moon_units, moon_radii = _moon_for_sets(tape.epoch, [m for _, m in mids], config)
    velocities = observer_velocity_km_s(tape.epoch, [m for _, m in mids], config)
    conflicts = []
    set_reports = []
    for k, sd in enumerate(sets):
        rep = {"set": sd.set_id, "status": sd.status, "period_s": float(sd.period), "n_pulses": int(sd.t.size),
               "n_peaks": len(sd.peaks), "n_triplets": len(sd.triplets), "peak_threshold": int(sd.threshold)}
        if sd.match is not None:
            moon = (moon_units[k], float(moon_radii[k]))
            out = label_set_likelihood(sd, pool, geometry, velocities[k], moon) if refine else None
            if out is None:
                lab_src, lab_slit, conf, _ = label_set(sd, pool, geometry, moon)
                info = {}
            else:
                lab_src, lab_slit, conf, info = out
            conflicts += conf
            for r, si, sl in zip(sd.rows, lab_src, lab_slit):
                if si >= 0:
                    source[r] = pool.names[si]
                    slit[r] = sl
                elif si == -2:
                    source[r] = "Moon"
                    slit[r] = sl
            params = params_from_set_frame(sd.match.Q, sd.t_ref, sd.rate, sd.match.sigma_deg, geometry.gamma_deg,
                                           sd.match.epsilon_deg)
            if info:
                from spintrack.models.attitude import FixedAxis

                params = dict(info["params"])
                ra, dec = axis_to_ra_dec(np.asarray(FixedAxis.spin_axis(params), dtype=float))
                params["ra_deg"], params["dec_deg"] = float(ra), float(dec)
                rep.update(labelling="likelihood", rms_fit_us=float(info["solution"].rms_residual_us),
                           sigma_fit_us=float(info["sigma_s"] * 1e6), noise_rate_hz=float(info["noise_rate_hz"]))
            else:
                rep.update(labelling="fold windows")
            labelled = [pool.names[i] for i in set(lab_src[lab_src >= 0].tolist())]
            rep.update(method=sd.method, attitude=params, rms_fold_us=float(sd.match.rms_s * 1e6),
                       n_sources_confirmed=int(sd.match.n_sources),
                       sources=sorted(labelled), n_labelled=int(np.sum(lab_src != -1)))
        set_reports.append(rep)
    ok = [sd for sd in sets if sd.match is not None]
    if not ok:
        why = "; ".join(f"set {sd.set_id}: {sd.status.replace('not identified: ', '')}" for sd in sets[:4])
        ident = fail(why)
        ident.period_s = float(np.median([sd.period for sd in sets]))
        ident.sets = set_reports
        return ident
    best = max(ok, key=lambda sd: (sd.match.n_sources, sd.match.n_matched))
    attitude = next(r["attitude"] for r in set_reports if r["set"] == best.set_id)
    status = "identified" if len(ok) == len(sets) else "partial"
    reason = (f"{len(ok)} of {len(sets)} data sets identified" +
              ("" if status == "identified" else "; " + "; ".join(
                  f"set {sd.set_id}: {sd.status.replace('not identified: ', '')}" for sd in sets if sd.match is None)))
    return Identification(source, slit, float(np.median([sd.period for sd in ok])), attitude, set_reports,
                          conflicts, status, reason)


def _axis_sep_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _decade(epoch: str) -> int:
    return int(epoch[:4]) // 10 * 10
