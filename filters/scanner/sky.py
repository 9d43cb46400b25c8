"""Apparent directions (S1) of the sources the star scanner can see, per data set.

:class:`Sky` selects the catalogue stars in a band around the scanner's field and the planets, and
computes their apparent directions at a data set's nominal time as the batch solver does (proper motion,
aberration from the geostationary spacecraft, planets with light time and parallax), one set at a time (the
reference). :func:`set_directions` gives the tracking engine the same directions: the stars interpolated between
the nodes of a fixed grid, within 5e-4 arcsec (docs/sequential.md, "Sky").
"""
from __future__ import annotations


import numpy as np

NODE_S = 600.0            # sky directions: interpolation nodes this far apart, from the tape epoch


class Sky:
    """Apparent directions (S1) of the catalog stars near the scanner's field and
    the planets, per data set, as :func:`spintrack.filters.estimation.observations.observations_from_labels`
    computes them (proper motion, aberration from the geostationary spacecraft,
    planets with light time and parallax). ``direction_time(t_first, sdot)``:
    the set's first pulse plus half of 25 scans, the nominal set mid time."""

    def __init__(self, epoch: str, config, axis, frame_rotation=None):
        from spintrack.models import catalog as catalog_mod
        from spintrack.models.simulator import BODY_NAMES

        self.epoch = epoch
        self.config = config
        stars = catalog_mod.load_bright_stars(config.search.magnitude_limit)
        axis = np.asarray(axis, dtype=float)
        centre = config.sensor.sigma_deg - config.sensor.optical_axis_offset_deg
        from spintrack.models.timescales import time_from_utc

        jd = float(time_from_utc(epoch).tt)
        z = np.degrees(np.arccos(np.clip(stars.directions_icrs(jd) @ axis, -1, 1)))
        band = stars.select(np.abs(z - centre) <= config.sensor.field_halfwidth_deg + 4.0)
        self.star_names = band.names()
        self.sky = catalog_mod.to_skyfield_stars(band) if len(band) else None
        self.planets = [p for p in ("venus", "mars", "jupiter", "mercury", "saturn")]
        self.planet_names = [BODY_NAMES[p] for p in self.planets]
        self.names = self.star_names + self.planet_names
        self.rotation = frame_rotation
        self._cache = {}

    def directions(self, set_id: int, t_s: float) -> np.ndarray:
        key = int(set_id)
        if key in self._cache:
            return self._cache[key]
        from spintrack.models import ephemeris as eph
        from spintrack.models.timescales import time_from_utc

        sc = self.config.spacecraft
        tm = time_from_utc(self.epoch, np.array([t_s]))
        pos, vel = eph.spacecraft_geostationary(tm, sc.longitude_deg, sc.latitude_deg)
        parts = []
        if self.sky is not None:
            parts.append(np.atleast_2d(eph.apparent_star_directions(self.sky, time_from_utc(self.epoch, t_s),
                                                                    pos[0], vel[0])))
        for p in self.planets:
            unit, _ = eph.apparent_body(p, tm, pos, vel)
            parts.append(np.atleast_2d(unit)[:1])
        d = np.concatenate(parts, axis=0)
        if self.rotation is not None:
            d = d @ np.asarray(self.rotation, dtype=float).T
        self._cache[key] = d
        return d


def set_directions(sky: Sky, keep: np.ndarray, set_times: dict, node_cache: dict | None = None) -> dict:
    """``{set_id: (len(keep), 3)}`` apparent directions (S1, rotated like :meth:`Sky.directions`) of the
    tracked sources ``keep`` at each set's nominal time. Stars: interpolated linearly (renormalised) between the
    nodes of a fixed grid, every :data:`NODE_S` seconds from the tape epoch, within 5e-4 arcsec
    (docs/sequential.md, "Sky"); the grid does not depend on which sets are asked for, so a set's directions are
    the same whether it comes alone (a stream) or with the whole tape. ``node_cache`` (a dict kept by the caller
    for one ``keep``) holds the nodes already computed. Planets at each set's own time."""
    from skyfield.api import Star

    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    keep = np.asarray(keep, dtype=int)
    cache = {} if node_cache is None else node_cache
    sids = sorted(set_times)
    times = np.array([float(set_times[s]) for s in sids])
    lower = np.floor(times / NODE_S).astype(np.int64)
    n_star = len(sky.star_names)
    star_idx = keep[keep < n_star]
    planet_idx = keep[keep >= n_star] - n_star
    sc = sky.config.spacecraft
    col = {int(k): j for j, k in enumerate(keep)}
    need = sorted({int(k) for k in np.concatenate([lower, lower + 1])} - set(cache))
    if need:
        nodes = np.array(need, dtype=float) * NODE_S
        tm = time_from_utc(sky.epoch, nodes)
        pos, vel = eph.spacecraft_geostationary(tm, sc.longitude_deg, sc.latitude_deg)
        sub = None
        if star_idx.size:
            st = sky.sky
            sub = Star(ra_hours=np.atleast_1d(st.ra.hours)[star_idx],
                       dec_degrees=np.atleast_1d(st.dec.degrees)[star_idx],
                       ra_mas_per_year=np.atleast_1d(st.ra_mas_per_year)[star_idx],
                       dec_mas_per_year=np.atleast_1d(st.dec_mas_per_year)[star_idx],
                       parallax_mas=np.atleast_1d(st.parallax_mas)[star_idx], epoch=st.epoch)
        cols = [col[int(k)] for k in star_idx]
        for i, k in enumerate(need):
            d = np.zeros((keep.size, 3))
            if sub is not None:
                d[cols] = np.atleast_2d(eph.apparent_star_directions(sub, time_from_utc(sky.epoch, nodes[i]),
                                                                     pos[i], vel[i]))
            cache[k] = d
    # planets at each set's time itself (their parallax from the spacecraft turns once a day: ~1 arcsec a minute)
    planet_dirs = np.zeros((times.size, keep.size, 3))
    if planet_idx.size:
        tm_sets = time_from_utc(sky.epoch, times)
        pos_s, vel_s = eph.spacecraft_geostationary(tm_sets, sc.longitude_deg, sc.latitude_deg)
        for p in planet_idx:
            unit, _ = eph.apparent_body(sky.planets[int(p)], tm_sets, pos_s, vel_s)
            planet_dirs[:, col[int(p) + n_star]] = np.reshape(unit, (times.size, 3))
    is_planet = np.zeros(keep.size, dtype=bool)
    is_planet[[col[int(p) + n_star] for p in planet_idx]] = True
    rot = None if sky.rotation is None else np.asarray(sky.rotation, dtype=float)
    out = {}
    for i, (s, t) in enumerate(zip(sids, times)):
        k = int(lower[i])
        w = (t - k * NODE_S) / NODE_S
        d = (1.0 - w) * cache[k] + w * cache[k + 1]
        d[~is_planet] /= np.linalg.norm(d[~is_planet], axis=1, keepdims=True)
        d[is_planet] = planet_dirs[i, is_planet]
        out[s] = d if rot is None else d @ rot.T
    return out
