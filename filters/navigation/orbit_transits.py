"""The orbit filter's observations (issue 6): labelled star and Moon transits, and simulated ones.

:class:`OrbitTransits` holds the transits :func:`spintrack.filters.navigation.orbit_filter.track_orbit`
filters, one row per transit in time order, with each data set's given attitude.
:func:`simulate_star_transits` draws the star transits of a simulated Moon-navigation pass
(:class:`spintrack.models.orbit.simulate_nav.NavSimulation`) with the filter's own measurement
model (:mod:`spintrack.filters.navigation.star_directions`), and :func:`transits_from_simulation`
joins them to the simulation's Moon egress transits.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spintrack.filters.navigation.star_directions import (earth_velocity_km_s, apparent_star_direction,
                                                          astrometric_star_directions)
from spintrack.filters.navigation.transit_kernels import ATT9, interp_rows, slit_rows

__all__ = ["OrbitTransits", "simulate_star_transits", "transits_from_simulation"]


@dataclass
class OrbitTransits:
    """Labelled transits, one row per transit, sorted by ``tau_s`` on construction.

    ``t``: measured time (s after the day's tape epoch); ``tau_s``: TDB s after
    the orbit epoch at ``t``; ``slit`` 1..3; ``set_key`` data set; ``is_moon``:
    Moon trailing-edge egress (else a star); ``direction`` (N, 3) catalogue
    ICRS unit vector at the date (stars; ignored for the Moon); ``zeta_rad``
    slit half-width; ``sigma_s`` timing sigma (s); ``set_attitude``: set_key ->
    the set's given attitude (:data:`ATT9` keys, tape-epoch referred) used
    to initialise it; ``source``: names; ``day``: labels.
    """

    t: np.ndarray
    tau_s: np.ndarray
    slit: np.ndarray
    set_key: np.ndarray
    is_moon: np.ndarray
    direction: np.ndarray
    zeta_rad: np.ndarray
    sigma_s: np.ndarray
    set_attitude: dict
    source: np.ndarray | None = None
    day: np.ndarray | None = None

    def __post_init__(self):
        self.tau_s = np.asarray(self.tau_s, dtype=np.float64).reshape(-1)
        n = self.tau_s.size
        order = np.argsort(self.tau_s, kind="stable")
        self.tau_s = self.tau_s[order]
        self.t = np.asarray(self.t, dtype=np.float64).reshape(n)[order]
        self.slit = np.asarray(self.slit, dtype=np.int64).reshape(n)[order]
        self.set_key = np.asarray(self.set_key, dtype=np.int64).reshape(n)[order]
        self.is_moon = np.asarray(self.is_moon, dtype=bool).reshape(n)[order]
        self.direction = np.asarray(self.direction, dtype=np.float64).reshape(n, 3)[order]
        self.zeta_rad = np.broadcast_to(np.asarray(self.zeta_rad, dtype=np.float64), (n,))[order].copy()
        self.sigma_s = np.broadcast_to(np.asarray(self.sigma_s, dtype=np.float64), (n,))[order].copy()
        self.source = (np.where(self.is_moon, "Moon", "star") if self.source is None
                       else np.asarray(self.source).astype(str).reshape(n)[order])
        self.day = np.full(n, "") if self.day is None else np.asarray(self.day).astype(str).reshape(n)[order]
        if n and not np.isin(self.slit, (1, 2, 3)).all():
            raise ValueError("OrbitTransits.slit must be 1, 2 or 3")
        missing = set(np.unique(self.set_key).tolist()) - set(int(k) for k in self.set_attitude)
        if missing:
            raise ValueError(f"OrbitTransits: no given attitude for set(s) {sorted(missing)[:5]}")
        # sets must be contiguous in time (the azimuth chain is per set)
        change = np.flatnonzero(np.diff(self.set_key) != 0)
        if np.unique(self.set_key).size != change.size + (1 if n else 0):
            raise ValueError("OrbitTransits: the transits of a data set must be contiguous in time")

    def __len__(self):
        return self.tau_s.size

    def select(self, mask) -> "OrbitTransits":
        m = np.asarray(mask)
        return OrbitTransits(self.t[m], self.tau_s[m], self.slit[m], self.set_key[m], self.is_moon[m],
                             self.direction[m], self.zeta_rad[m], self.sigma_s[m], self.set_attitude,
                             self.source[m], self.day[m])


def simulate_star_transits(sim, seed: int, sigma_us: float = 30.0, magnitude_limit: float = 3.5,
                           detection=None, moon_blank_halfwidth_deg: float = 25.0, sensor=None) -> dict:
    """Star transits for the data sets of a :class:`spintrack.models.orbit.simulate_nav.NavSimulation`.

    Each set spans its Moon transits (+- a quarter spin period) with the set's true attitude;
    stars of the Hipparcos catalogue (``magnitude_limit`` in V) near the scanner's field, the
    catalogue direction at the date aberrated by ``v_E + v`` of the true orbit
    (:func:`apparent_star_direction`), transits from
    :meth:`SlitScanner.predict_transits <spintrack.models.sensors.slit_scanner.SlitScanner.predict_transits>`, refined by
    Newton on ``n_j(t) . S(tau) = 0`` with ``S`` at each transit's own time (so that the filter's
    measurement model holds to < 1e-12 s); detected with the simulator's
    :class:`spintrack.models.simulator.DetectionModel` and blanked within ``moon_blank_halfwidth_deg`` of the
    Moon's spin azimuth (Chapter 4 I.B: the Moon floods the detector); Gaussian noise ``sigma_us``.
    Returns a dict of row arrays (``t``, ``t_true``, ``tau_s``, ``slit``, ``set_key``, ``direction``,
    ``source``, ``sigma_s``)."""
    from spintrack.models import catalog as catalog_mod
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.simulator import DetectionModel
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    sensor = sensor or SlitScanner()
    detection = detection or DetectionModel()
    epoch = time_from_utc(sim.orbit_epoch_utc)
    stars = catalog_mod.load_bright_stars(magnitude_limit)
    out = {k: [] for k in ("t", "t_true", "tau_s", "slit", "set_key", "direction", "source")}
    for key in np.unique(sim.set_key):
        predicted = _predicted_set_transits(sim, int(key), stars, epoch, sensor, moon_blank_halfwidth_deg)
        if predicted is None:
            continue
        params, date, band, u, tr, blank = predicted
        p = detection.probability(stars.instrument_mag[band][tr["source"]], tr["off_axis_deg"])
        p = np.where(blank[tr["source"]], 0.0, p)
        keep = rng.random(p.size) < p
        if not keep.any():
            continue
        t_pred, src, slit = tr["t"][keep], tr["source"][keep], tr["slit"][keep]
        tau = tdb_seconds_after(epoch, time_from_utc(sim.tape_epoch[date], t_pred))
        t_true = _refined_transit_times(sim, epoch, params, u[src], t_pred, tau, slit)
        noise = rng.normal(0.0, sigma_us * 1e-6, t_true.size)
        out["t"].append(t_true + noise)
        out["t_true"].append(t_true)
        out["tau_s"].append(tau + (t_true - t_pred) + noise)
        out["slit"].append(slit)
        out["set_key"].append(np.full(t_true.size, int(key)))
        out["direction"].append(u[src])
        out["source"].extend([f"HIP {int(h)}" for h in stars.hip[band][src]])
    cat = {k: (np.concatenate(v) if k != "source" else np.asarray(v, dtype=str)) for k, v in out.items()}
    cat["sigma_s"] = np.full(cat["t"].size, sigma_us * 1e-6)
    return cat


def _predicted_set_transits(sim, key, stars, epoch, sensor, moon_blank_halfwidth_deg):
    """The star transits one data set's true attitude predicts over its span (its Moon transits
    +- a quarter spin period), with the directions at the span's middle: ``(params, date, band,
    u, transits, blank)`` (``band``: catalogue indices near the field, ``u`` their directions,
    ``blank`` per band star: within ``moon_blank_halfwidth_deg`` of the Moon's spin azimuth), or
    None when no star crosses."""
    from spintrack.models.attitude import FixedAxis
    from spintrack.models.frames import H_matrix
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.timescales import time_from_utc

    m = sim.set_key == key
    params = sim.attitude_true[key]
    date = str(sim.date[m][0])
    period = 360.0 / float(params["sdot_deg_s"])
    t0, t1 = float(sim.t[m].min()) - 0.25 * period, float(sim.t[m].max()) + 0.25 * period
    tmid = 0.5 * (t0 + t1)
    tau_mid = float(tdb_seconds_after(epoch, time_from_utc(sim.tape_epoch[date], tmid)))
    x_mid, _ = interp_rows(sim.truth_trajectory, np.array([tau_mid]))
    x_mid = x_mid[0]
    axis = np.asarray(FixedAxis.spin_axis(params))
    u_all = astrometric_star_directions(stars, epoch, tau_mid)
    zen = np.degrees(np.arccos(np.clip(u_all @ axis, -1, 1)))
    band = np.flatnonzero(np.abs(zen - sensor.field_centre_zenith_deg(float(params["sigma_deg"])))
                          <= sensor.field_halfwidth_deg + 2.0)
    if band.size == 0:
        return None
    u = u_all[band]
    S_mid = apparent_star_direction(u, earth_velocity_km_s(epoch, [tau_mid]) + x_mid[3:])
    tr = sensor.predict_transits(params, S_mid, t0, t1)
    if tr["t"].size == 0:
        return None
    # Moon blanking in spin azimuth
    Hm = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
    mu, _ = M.moon_apparent_jit(sim.tables, tau_mid, jnp.asarray(x_mid[:3]), jnp.asarray(x_mid[3:]))
    az = lambda d: np.degrees(np.arctan2(*(np.atleast_2d(d) @ Hm.T)[:, [1, 0]].T))  # noqa: E731
    blank = np.abs((az(S_mid) - az(np.asarray(mu)) + 180.0) % 360.0 - 180.0) < moon_blank_halfwidth_deg
    return params, date, band, u, tr, blank


def _refined_transit_times(sim, epoch, params, u, t_pred, tau, slit):
    """Transit times refined by Newton on ``n_j(t) . S(tau) = 0`` with the apparent direction of
    catalogue directions ``u`` at each transit's own time (the true orbit's ``v``)."""
    X, _ = interp_rows(sim.truth_trajectory, tau)
    S = apparent_star_direction(u, earth_velocity_km_s(epoch, tau) + X[:, 3:])
    att = np.tile([float(params.get(k, 0.0)) for k in ATT9], (t_pred.size, 1))
    t_true = t_pred.copy()
    for _ in range(3):
        g, gt, _, _ = slit_rows(att, t_true, S, slit - 1)
        t_true = t_true - g / gt
    return t_true


def transits_from_simulation(sim, stars: dict | None = None, attitude: str = "given", moon_sigma_us: float = 5.0,
                             moon_t=None) -> OrbitTransits:
    """:class:`OrbitTransits` from a Moon-navigation simulation (its egress transits, times ``moon_t``
    if given, e.g. with added noise) and the star rows of :func:`simulate_star_transits`."""
    given = sim.attitude_given if attitude == "given" else sim.attitude_true
    mt = np.asarray(sim.t if moon_t is None else moon_t, dtype=float)
    n_m = mt.size
    parts = dict(t=[mt], tau_s=[sim.tau_s + (mt - sim.t)], slit=[sim.slit], set_key=[sim.set_key],
                 is_moon=[np.ones(n_m, bool)], direction=[np.zeros((n_m, 3))], zeta_rad=[sim.zeta_rad],
                 sigma_s=[np.full(n_m, moon_sigma_us * 1e-6)], source=[np.full(n_m, "Moon")], day=[sim.date])
    if stars is not None and stars["t"].size:
        n_s = stars["t"].size
        day_of = {int(k): d for k, d in zip(sim.set_key, sim.date)}
        for k, v in (("t", stars["t"]), ("tau_s", stars["tau_s"]), ("slit", stars["slit"]),
                     ("set_key", stars["set_key"]), ("is_moon", np.zeros(n_s, bool)),
                     ("direction", stars["direction"]), ("zeta_rad", np.zeros(n_s)), ("sigma_s", stars["sigma_s"]),
                     ("source", stars["source"]), ("day", np.array([day_of[int(k)] for k in stars["set_key"]]))):
            parts[k].append(v)
    c = {k: np.concatenate(v) for k, v in parts.items()}
    return OrbitTransits(c["t"], c["tau_s"], c["slit"], c["set_key"], c["is_moon"], c["direction"], c["zeta_rad"],
                         c["sigma_s"], {int(k): dict(v) for k, v in given.items()}, c["source"], c["day"])
