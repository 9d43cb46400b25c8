"""Geostationary initial states: ATS-3 near 47 deg W (seed 001, Ch. 4).

The idealized geostationary point is fixed in the ITRS on the equator and
carried round by the Earth's rotation (``spintrack.models.ephemeris.
spacecraft_geostationary``).  Its radius is the synchronous radius of the
point-mass Earth (42164.17 km) unless ``radius_km`` is given;
:func:`synchronous_radius_km` adds the equatorial J2 pull,

    omega^2 r = GM / r^2 (1 + 3/2 J2 (R/r)^2)        (r = 42164.69 km),

so that a J2-only orbit started there stays on station to the metre level
instead of drifting ~20 km/day westward.
"""
from __future__ import annotations

import numpy as np

from spintrack.models.orbit.forces import (EARTH_ROTATION_RATE_RAD_S, GM_EARTH_KM3_S2, R_EARTH_KM, unnormalized_coefficients)

__all__ = ["ATS3_LONGITUDE_DEG", "synchronous_radius_km", "geostationary_state"]

ATS3_LONGITUDE_DEG = -47.0   # seed 001, Ch. 4: ATS-3 near 47 deg W on the equator


def synchronous_radius_km(with_j2=True, rate_rad_s=EARTH_ROTATION_RATE_RAD_S):
    """Radius of a circular equatorial orbit of period one sidereal day (km).

    >>> round(synchronous_radius_km(with_j2=False), 2), round(synchronous_radius_km(), 2)
    (42164.17, 42164.69)
    """
    j2 = -unnormalized_coefficients(2, 0)[0][2, 0] if with_j2 else 0.0
    r = (GM_EARTH_KM3_S2 / rate_rad_s**2) ** (1.0 / 3.0)
    for _ in range(50):   # fixed point, contracts by ~J2 per pass
        r = (GM_EARTH_KM3_S2 * (1.0 + 1.5 * j2 * (R_EARTH_KM / r) ** 2) / rate_rad_s**2) ** (1.0 / 3.0)
    return float(r)


def geostationary_state(epoch, longitude_deg=ATS3_LONGITUDE_DEG, radius_km=None):
    """GCRS state (6,) km, km/s (or (N, 6) for N times) of the geostationary point.

    ``radius_km=None``: :func:`synchronous_radius_km` (with J2).
    """
    from spintrack.models.ephemeris import spacecraft_geostationary

    r = synchronous_radius_km() if radius_km is None else float(radius_km)
    pos, vel = spacecraft_geostationary(epoch, longitude_deg, 0.0, r)
    return np.concatenate([pos, vel], axis=-1)
