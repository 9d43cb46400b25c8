"""Explorer XI's orbit for the orientation sensors (Moore 1960, seed 000).

Moore's nominal orbit: perigee 220 km, apogee 1040 km, "period - 90 min".
Those heights give a = 6378 + 630 = 7008 km and a Kepler period of 97.3 min
(the 90 min does not follow from them; we keep the heights, which fix the
Earth's apparent size). Inclination 28.8 deg is Explorer XI's actual one
(launched 1961-04-27 from Cape Canaveral; not in the seed).

Positions come from Moore's Appendix I mean elements with J2 secular rates
(:mod:`spintrack.models.orbit.mean_elements`) when that module is available; otherwise
from a plain Keplerian ellipse (same formulas, no secular rates), the
stand-in :func:`kepler_position_km`. :func:`position_km` hides the choice.

>>> a, e = nominal_a_e()
>>> round(a, 1), round(e, 5)
(7008.0, 0.0585)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_KM = 6378.0          # Moore's r0 (Appendix IV)
GM_KM3_S2 = 398600.4418
PERIGEE_KM = 220.0
APOGEE_KM = 1040.0
INCLINATION_DEG = 28.8


def nominal_a_e(perigee_km: float = PERIGEE_KM, apogee_km: float = APOGEE_KM,
                radius_km: float = EARTH_RADIUS_KM):
    """(a km, e) of the ellipse with the given perigee and apogee heights."""
    rp, ra = radius_km + perigee_km, radius_km + apogee_km
    return 0.5 * (rp + ra), (ra - rp) / (ra + rp)


@dataclass(frozen=True)
class Orbit:
    """Elements at t = 0 (seconds after the tape epoch); angles in degrees."""

    a_km: float
    e: float
    inclination_deg: float = INCLINATION_DEG
    raan_deg: float = 0.0
    argp_deg: float = 0.0
    mean_anomaly_deg: float = 0.0
    use_j2: bool = True

    @classmethod
    def nominal(cls, **kw) -> "Orbit":
        a, e = nominal_a_e()
        return cls(a_km=a, e=e, **kw)

    @property
    def period_s(self) -> float:
        return 2.0 * np.pi * np.sqrt(self.a_km**3 / GM_KM3_S2)


def kepler_position_km(orbit: Orbit, t_s):
    """(N, 3) km: Keplerian ellipse (Appendix I without secular rates)."""
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    n = np.sqrt(GM_KM3_S2 / orbit.a_km**3)
    M = np.radians(orbit.mean_anomaly_deg) + n * t
    e = orbit.e
    E = M + e * np.sin(M)
    for _ in range(8):
        E = E - (E - e * np.sin(E) - M) / (1.0 - e * np.cos(E))
    R = orbit.a_km * (1.0 - e * np.cos(E))
    v = np.arctan2(np.sqrt(1.0 - e * e) * np.sin(E), np.cos(E) - e)
    u = np.radians(orbit.argp_deg) + v
    W, i = np.radians(orbit.raan_deg), np.radians(orbit.inclination_deg)
    return np.stack([R * (np.cos(u) * np.cos(W) - np.sin(u) * np.cos(i) * np.sin(W)),
                     R * (np.cos(u) * np.sin(W) + np.sin(u) * np.cos(i) * np.cos(W)),
                     R * np.sin(u) * np.sin(i)], axis=-1)


def _mean_elements_position(orbit: Orbit, t_s):
    from spintrack.models.orbit import mean_elements as me

    el = me.from_j2(orbit.a_km, orbit.e, np.radians(orbit.inclination_deg), np.radians(orbit.raan_deg),
                    np.radians(orbit.argp_deg), np.radians(orbit.mean_anomaly_deg))
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    return me.positions_at(el, t).T.reshape(t.shape + (3,))


def position_km(orbit: Orbit, t_s):
    """(N, 3) GCRS km at ``t_s`` (s after epoch): J2 mean elements if available."""
    if orbit.use_j2:
        try:
            return _mean_elements_position(orbit, t_s)
        except ImportError:
            pass
    return kepler_position_km(orbit, t_s)


def earth_vector_er(orbit: Orbit, t_s, radius_km: float = EARTH_RADIUS_KM):
    """(N, 3): spacecraft -> Earth centre in Earth radii (the earth sensor's input)."""
    return -position_km(orbit, t_s) / radius_km
