"""Apparent directions of catalogue stars from a moving spacecraft (seed 001 Ch. 3-4, issue 6).

:func:`astrometric_star_directions`: the geocentric astrometric ICRS directions at a date (proper
motion and the annual parallax of the Earth's barycentric position, DE421);
:func:`apparent_star_direction`: aberrated by the observer's barycentric velocity ``v_E + v`` with
skyfield's relativistic formula. The orbit filter (:mod:`spintrack.filters.navigation.orbit_filter`)
predicts star transits with them and the star-transit simulation
(:func:`spintrack.filters.navigation.orbit_transits.simulate_star_transits`) draws them.
"""
from __future__ import annotations

import numpy as np

C_KM_S = 299792.458
AU_KM = 149597870.700
STAR_DISTANCE_AU = 1e9        # any large distance: aberration of a direction


def earth_velocity_km_s(epoch, tau_s):
    """Barycentric velocity of the Earth (DE421, km/s) at TDB ``tau_s`` after ``epoch``: (N, 3)."""
    from spintrack.models.ephemeris import ephemeris
    from spintrack.models.timescales import timescale

    tau_s = np.atleast_1d(np.asarray(tau_s, dtype=float))
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau_s / 86400.0)
    return np.asarray(ephemeris()["earth"].at(times).velocity.km_per_s, dtype=np.float64).T.reshape(-1, 3)


def astrometric_star_directions(catalog, epoch, tau_s):
    """(N, 3) geocentric astrometric ICRS unit vectors of ``catalog``'s stars at TDB ``tau_s`` after
    ``epoch``: proper motion to the date (:meth:`spintrack.models.catalog.StarCatalog.directions_icrs`) and the
    annual parallax of the Earth's barycentric position (DE421; up to 0.75 arcsec for the nearest
    bright stars).  The spacecraft's 42,000 km from the geocentre adds < 0.3 mas: neglected."""
    from spintrack.models.ephemeris import ephemeris
    from spintrack.models.timescales import timescale

    tau = float(tau_s)
    u = catalog.directions_icrs(float(epoch.tt) + tau / 86400.0)
    t = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
    earth_au = np.asarray(ephemeris()["earth"].at(t).position.au, dtype=np.float64).reshape(3)
    plx = np.asarray(catalog.parallax_mas, dtype=float) * (np.pi / 180.0 / 3.6e6)
    dist_au = np.where(plx > 0, 1.0 / np.where(plx > 0, plx, 1.0), np.inf)
    p = np.where(np.isfinite(dist_au)[:, None], u * np.where(np.isfinite(dist_au), dist_au, 0.0)[:, None]
                 - earth_au, u)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def apparent_star_direction(u_icrs, observer_velocity_km_s):
    """Aberrated unit vectors (N, 3) of catalogue directions ``u_icrs`` (N, 3) for an observer moving
    at ``observer_velocity_km_s`` (N, 3; barycentric, the Earth's plus the spacecraft's): skyfield's
    relativistic formula (:func:`skyfield.relativity.add_aberration`) on a distant point."""
    from skyfield.relativity import add_aberration

    u = np.atleast_2d(np.asarray(u_icrs, dtype=float))
    v = np.atleast_2d(np.asarray(observer_velocity_km_s, dtype=float)) * 86400.0 / AU_KM   # AU/day
    p = (u * STAR_DISTANCE_AU).T.copy()
    add_aberration(p, v.T.copy(), STAR_DISTANCE_AU * AU_KM / C_KM_S / 86400.0)
    return (p / np.linalg.norm(p, axis=0)).T
