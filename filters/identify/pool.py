"""The catalogue pool of a tape and the indexed pair table LINK searches (Chapter 3 I.B step 6).

The pool: catalog stars brighter than ``[search] magnitude_limit`` and the planets at each data
set's mid time. The pair table: the sorted separations of every catalog pair (whole sky, as
lost-in-space star trackers do), cached on disk in ``cache_dir()``.
"""
from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

MAX_PAIR_SEP_DEG = 170.0
PLANETS = ("venus", "mars", "jupiter", "mercury", "saturn")
PLANET_NAMES = {"venus": "Venus", "mars": "Mars", "jupiter": "Jupiter", "mercury": "Mercury", "saturn": "Saturn"}
PLANET_B_V = {"venus": 0.82, "mars": 1.36, "jupiter": 0.87, "mercury": 0.93, "saturn": 1.04}
PAIR_TABLE_FORMAT = 1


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
    try:        # a unique temporary renamed into place: two processes building the table never mix their bytes
        from spintrack.models.atomic import atomic_write

        buffer = io.BytesIO()
        np.savez(buffer, sep=sep, i=i, j=j)
        with atomic_write(path, mode="wb", alone=True) as handle:
            handle.write(buffer.getvalue())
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
def bright_catalog(limit):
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
    cat = bright_catalog(limit)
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
