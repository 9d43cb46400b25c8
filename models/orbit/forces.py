"""Forces on a geosynchronous spacecraft (seed 001, Chapter 4 I.A.3, subroutine FORCES).

The report's FORCES routine summed "the earth's gravitational field,
radiation pressure, and perturbations due to the sun and moon", with Earth
harmonics "including fourth order ... as given by Kozai" taken from Wagner,
NASA TN D-2103 (seed 001, Ch. 4, footnote 2).  We keep the same four terms:

1. **Earth gravity through degree and order 4**: the fully normalized EGM96
   coefficients (Lemoine et al. 1998, NASA/TP-1998-206861; the values below
   are the EGM96 ``.gfc`` distribution, tide-free, GM = 398600.4415 km^3/s^2,
   a = 6378.1363 km).  The report's 1960s set (Kozai's zonals, Wagner's
   tesserals from 24-hour-satellite drift) is not printed in the seed and
   differed from modern values at the percent level in the tesserals, so
   we use the modern published set.  Accelerations from the V/W recursion of
   Cunningham (1970) as written by Montenbruck & Gill, *Satellite Orbits*
   (2000), eqs. (3.27)-(3.33).
2. **Earth orientation**: the GCRS -> ITRS matrix of skyfield
   (``framelib.itrs``: frame bias, IAU 2006 precession, IAU 2000A nutation,
   GAST; no polar motion) is computed once at the epoch and advanced inside
   jax by a rotation about the ITRS pole at the Earth-rotation-angle rate
   ``EARTH_ROTATION_RATE_RAD_S`` (IERS Conventions 2010, eq. 5.15):
   ``R(t) = R3(omega t) R(t0)``.  Neglected: the change of precession-
   nutation over the arc (< 0.2 arcsec/day, i.e. < 1e-6 rad/day; 4 cm at GEO
   radius per day) and UT1 - TAI rate changes (length-of-day excess ~3 ms/day:
   2e-7 rad/day).  :func:`rotation_error_rad` measures it against skyfield.
3. **Sun and Moon** as point masses (third-body acceleration, M&G eq. 3.37)
   with geometric geocentric positions from DE421 (``spintrack.models.ephemeris``),
   sampled once with skyfield and held as piecewise Chebyshev series
   (:class:`ChebyshevTable`, one-day segments, degree 12: interpolation
   error 1e-7 km for the Sun and 4e-8 km for the Moon against skyfield,
   i.e. float64 rounding of the positions) so that jax can trace them.
   Outside the fitted arc the position is held at the arc's end: fit the
   arc at least one integration step wider than the propagation.  GM values of DE421 (Folkner et al. 2008, IPN PR 42-178).
4. **Solar radiation pressure**, cannonball: ``a = nu Cr P (AU/d)^2 (A/m) u``
   with ``u`` the unit vector Sun -> spacecraft, P = 4.56e-6 N/m^2 at 1 AU
   (M&G eq. 3.75) and the conical Earth-shadow function ``nu`` of M&G
   Sec. 3.4.2 (area fraction of the solar disk hidden by the Earth).  It is
   continuous with continuous first derivative (the hidden area grows as
   the 3/2 power of the overlap at each contact), so the state-transition
   matrix exists everywhere; the second derivative is singular at the four
   contacts.  A cylindrical shadow would be discontinuous and is not offered.

Units: km, s, km/s^2.  Time ``t_s`` is TDB seconds after the force model's
epoch.  All acceleration functions are pure and jax-traceable.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial
from typing import NamedTuple

import numpy as np

from spintrack.models.jaxconfig import jax, jnp

__all__ = [
    "GM_EARTH_KM3_S2",
    "R_EARTH_KM",
    "GM_SUN_KM3_S2",
    "GM_MOON_KM3_S2",
    "EARTH_ROTATION_RATE_RAD_S",
    "SOLAR_PRESSURE_1AU_N_M2",
    "R_SUN_KM",
    "AU_KM",
    "EGM96_NORMALIZED",
    "unnormalized_coefficients",
    "point_mass_acceleration",
    "harmonic_acceleration_ecef",
    "harmonic_potential_ecef",
    "EarthRotation",
    "earth_rotation",
    "gcrs_to_itrs",
    "rotation_error_rad",
    "ChebyshevTable",
    "chebyshev_table",
    "chebyshev_position",
    "third_body_acceleration",
    "shadow_fraction",
    "srp_acceleration",
    "ForceModel",
    "build_force_model",
]

# EGM96 (Lemoine et al. 1998), tide-free.
GM_EARTH_KM3_S2 = 398600.4415
R_EARTH_KM = 6378.1363
# DE421 (Folkner, Williams & Boggs 2008): GM_sun = 0.2959122082855911e-3 AU^3/d^2.
AU_KM = 149597870.700
GM_SUN_KM3_S2 = 0.2959122082855911e-3 * AU_KM**3 / 86400.0**2   # 1.32712440e11
GM_MOON_KM3_S2 = 4902.800066                                    # DE421/DE430 lunar GM
# Earth rotation angle rate (IERS Conventions 2010 eq. 5.15): 2 pi 1.00273781191135448 / 86400 s.
EARTH_ROTATION_RATE_RAD_S = 2.0 * np.pi * 1.00273781191135448 / 86400.0
SOLAR_PRESSURE_1AU_N_M2 = 4.56e-6   # Montenbruck & Gill (2000) eq. 3.69
R_SUN_KM = 696000.0                 # M&G Table 3.4 (used in the shadow function)

# (n, m, Cbar_nm, Sbar_nm): EGM96 fully normalized coefficients, degree 2-4.
EGM96_NORMALIZED = (
    (2, 0, -0.484165371736e-03, 0.0),
    (2, 1, -0.186987635955e-09, 0.119528012031e-08),
    (2, 2, 0.243914352398e-05, -0.140016683654e-05),
    (3, 0, 0.957254173792e-06, 0.0),
    (3, 1, 0.202998882184e-05, 0.248513158716e-06),
    (3, 2, 0.904627768605e-06, -0.619025944205e-06),
    (3, 3, 0.721072657057e-06, 0.141435626958e-05),
    (4, 0, 0.539873863789e-06, 0.0),
    (4, 1, -0.536321616971e-06, -0.473440265853e-06),
    (4, 2, 0.350694105785e-06, 0.662671572540e-06),
    (4, 3, 0.990771803829e-06, -0.200928369177e-06),
    (4, 4, -0.188560802735e-06, 0.308853169333e-06),
)


def unnormalized_coefficients(degree=4, order=4, table=EGM96_NORMALIZED):
    """(C, S) arrays (degree+1, degree+1) of unnormalized coefficients.

    ``C_nm = N_nm Cbar_nm`` with ``N_nm = sqrt((2 - delta_m0)(2n+1)(n-m)!/(n+m)!)``
    (M&G eq. 3.24).  Terms with n > degree or m > order are left at zero.

    >>> C, S = unnormalized_coefficients(2, 0)
    >>> round(float(-C[2, 0]) * 1e3, 7)   # J2
    1.0826267
    """
    C = np.zeros((degree + 1, degree + 1))
    S = np.zeros((degree + 1, degree + 1))
    for n, m, cbar, sbar in table:
        if n > degree or m > order:
            continue
        norm = np.sqrt((2.0 - (m == 0)) * (2 * n + 1) * factorial(n - m) / factorial(n + m))
        C[n, m] = norm * cbar
        S[n, m] = norm * sbar
    return C, S


# --------------------------------------------------------------------------
# Earth gravity


def point_mass_acceleration(r_km, gm=GM_EARTH_KM3_S2):
    """-GM r / |r|^3 (km/s^2)."""
    r2 = jnp.sum(r_km * r_km)
    return -gm * r_km / (r2 * jnp.sqrt(r2))


def _vw(r_km, radius, nmax):
    """Cunningham's V_nm, W_nm for n, m <= nmax (M&G eqs. 3.30-3.31)."""
    x, y, z = r_km[0], r_km[1], r_km[2]
    r2 = x * x + y * y + z * z
    rho = radius * radius / r2
    x0, y0, z0 = radius * x / r2, radius * y / r2, radius * z / r2
    zero = jnp.zeros_like(x)
    V = [[zero] * (nmax + 1) for _ in range(nmax + 1)]
    W = [[zero] * (nmax + 1) for _ in range(nmax + 1)]
    V[0][0] = radius / jnp.sqrt(r2)
    for m in range(nmax + 1):
        if m > 0:
            V[m][m] = (2 * m - 1) * (x0 * V[m - 1][m - 1] - y0 * W[m - 1][m - 1])
            W[m][m] = (2 * m - 1) * (x0 * W[m - 1][m - 1] + y0 * V[m - 1][m - 1])
        for n in range(m + 1, nmax + 1):
            V[n][m] = ((2 * n - 1) * z0 * V[n - 1][m]
                       - (n + m - 1) * rho * (V[n - 2][m] if n - 2 >= m else zero)) / (n - m)
            W[n][m] = ((2 * n - 1) * z0 * W[n - 1][m]
                       - (n + m - 1) * rho * (W[n - 2][m] if n - 2 >= m else zero)) / (n - m)
    return V, W


def harmonic_acceleration_ecef(r_km, C, S, gm=GM_EARTH_KM3_S2, radius=R_EARTH_KM):
    """Gravity of the terms n >= 2 of (C, S) at Earth-fixed ``r_km`` (km/s^2).

    M&G eq. (3.33); the central term is :func:`point_mass_acceleration`.
    ``C``, ``S``: unnormalized numpy arrays (:func:`unnormalized_coefficients`);
    zero entries are skipped at trace time.
    """
    nmax = C.shape[0] - 1
    V, W = _vw(r_km, radius, nmax + 1)
    ax = ay = az = jnp.zeros_like(r_km[0])
    for n in range(2, nmax + 1):
        for m in range(n + 1):
            c, s = float(C[n, m]), float(S[n, m])
            if c == 0.0 and s == 0.0:
                continue
            if m == 0:
                ax = ax - c * V[n + 1][1]
                ay = ay - c * W[n + 1][1]
            else:
                f = factorial(n - m + 2) / factorial(n - m)
                ax = ax + 0.5 * ((-c * V[n + 1][m + 1] - s * W[n + 1][m + 1])
                                 + f * (c * V[n + 1][m - 1] + s * W[n + 1][m - 1]))
                ay = ay + 0.5 * ((-c * W[n + 1][m + 1] + s * V[n + 1][m + 1])
                                 + f * (-c * W[n + 1][m - 1] + s * V[n + 1][m - 1]))
            az = az + (n - m + 1) * (-c * V[n + 1][m] - s * W[n + 1][m])
    return (gm / radius**2) * jnp.stack([ax, ay, az])


def harmonic_potential_ecef(r_km, C, S, gm=GM_EARTH_KM3_S2, radius=R_EARTH_KM):
    """Potential (km^2/s^2, positive) of the terms n >= 2: GM/R sum C V + S W (M&G eq. 3.29)."""
    nmax = C.shape[0] - 1
    V, W = _vw(r_km, radius, nmax)
    u = jnp.zeros_like(r_km[0])
    for n in range(2, nmax + 1):
        for m in range(n + 1):
            u = u + float(C[n, m]) * V[n][m] + float(S[n, m]) * W[n][m]
    return gm / radius * u


# --------------------------------------------------------------------------
# Earth orientation


class EarthRotation(NamedTuple):
    """GCRS -> ITRS at the epoch (3, 3) and the rotation rate about the ITRS pole."""

    gcrs_to_itrs_epoch: np.ndarray
    rate_rad_s: float = EARTH_ROTATION_RATE_RAD_S


def earth_rotation(epoch):
    """:class:`EarthRotation` at a skyfield ``Time`` (skyfield ``framelib.itrs``)."""
    from skyfield.framelib import itrs

    return EarthRotation(np.asarray(itrs.rotation_at(epoch), dtype=np.float64), EARTH_ROTATION_RATE_RAD_S)


def gcrs_to_itrs(rotation, t_s):
    """(3, 3) GCRS -> ITRS at ``t_s`` seconds after the epoch: R3(omega t) R(t0)."""
    th = rotation.rate_rad_s * t_s
    c, s = jnp.cos(th), jnp.sin(th)
    one, zero = jnp.ones_like(th), jnp.zeros_like(th)
    r3 = jnp.stack([jnp.stack([c, s, zero]), jnp.stack([-s, c, zero]), jnp.stack([zero, zero, one])])
    return r3 @ jnp.asarray(rotation.gcrs_to_itrs_epoch)


def rotation_error_rad(epoch, t_s):
    """Angle (rad) between :func:`gcrs_to_itrs` and skyfield's matrix at epoch + t_s."""
    from skyfield.framelib import itrs

    from spintrack.models.timescales import timescale

    later = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + t_s / 86400.0)
    d = np.asarray(gcrs_to_itrs(earth_rotation(epoch), t_s)) @ np.asarray(itrs.rotation_at(later)).T
    return float(np.arccos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0)))


# --------------------------------------------------------------------------
# Sun and Moon


class ChebyshevTable(NamedTuple):
    """Piecewise Chebyshev series of a geocentric position (km) over an arc."""

    t_start_s: float
    segment_s: float
    coefficients_km: np.ndarray   # (n_segments, degree + 1, 3)


def chebyshev_table(body, epoch, t_start_s, t_end_s, segment_s=86400.0, degree=12):
    """Fit DE421 geometric geocentric positions of ``body`` ('sun', 'moon').

    Each segment is sampled at its degree + 1 Chebyshev nodes (interpolation).
    Times: TDB seconds after the skyfield ``epoch``.
    """
    from spintrack.models.ephemeris import BODY_NAMES, ephemeris
    from spintrack.models.timescales import timescale

    if t_end_s <= t_start_s:
        raise ValueError("chebyshev_table: t_end_s must exceed t_start_s")
    eph = ephemeris()
    vec = eph[BODY_NAMES[body]] - eph["earth"]
    n_seg = max(1, int(np.ceil((t_end_s - t_start_s) / segment_s - 1e-9)))
    x = np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))
    starts = t_start_s + segment_s * np.arange(n_seg)
    t_nodes = (starts[:, None] + 0.5 * segment_s * (x[None, :] + 1.0)).ravel()
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + t_nodes / 86400.0)
    pos = np.asarray(vec.at(times).position.km, dtype=np.float64).T.reshape(n_seg, degree + 1, 3)
    coef = np.stack([np.polynomial.chebyshev.chebfit(x, pos[k], degree) for k in range(n_seg)])
    return ChebyshevTable(float(t_start_s), float(segment_s), coef)


def chebyshev_position(table, t_s):
    """Geocentric position (3,) km at ``t_s`` (clamped to the fitted arc)."""
    coef = jnp.asarray(table.coefficients_km)
    n_seg = coef.shape[0]
    u = (t_s - table.t_start_s) / table.segment_s
    k = jnp.clip(jnp.floor(u), 0, n_seg - 1).astype(jnp.int32)
    x = jnp.clip(2.0 * (u - k) - 1.0, -1.0, 1.0)
    c = coef[k]
    b1 = jnp.zeros(3)
    b2 = jnp.zeros(3)
    for j in range(c.shape[0] - 1, 0, -1):   # Clenshaw
        b1, b2 = 2.0 * x * b1 - b2 + c[j], b1
    return x * b1 - b2 + c[0]


def third_body_acceleration(r_km, body_km, gm):
    """Direct minus indirect term, GM [(s - r)/|s - r|^3 - s/|s|^3] (M&G eq. 3.37)."""
    d = body_km - r_km
    d3 = jnp.sum(d * d) ** 1.5
    s3 = jnp.sum(body_km * body_km) ** 1.5
    return gm * (d / d3 - body_km / s3)


# --------------------------------------------------------------------------
# Solar radiation pressure


def _safe_acos(x):
    return jnp.arccos(jnp.clip(x, -1.0 + 1e-15, 1.0 - 1e-15))


def shadow_fraction(r_km, sun_km, r_earth_km=R_EARTH_KM, r_sun_km=R_SUN_KM):
    """Fraction (0..1) of the solar disk visible from ``r_km`` (conical, M&G Sec. 3.4.2).

    ``a``, ``b``: apparent radii of the Sun and Earth, ``c`` their separation;
    full sun for c >= a + b, umbra for c <= b - a, else 1 - overlap/(pi a^2).
    """
    d = sun_km - r_km
    dn = jnp.sqrt(jnp.sum(d * d))
    rn = jnp.sqrt(jnp.sum(r_km * r_km))
    a = jnp.arcsin(r_sun_km / dn)
    b = jnp.arcsin(jnp.minimum(r_earth_km / rn, 1.0 - 1e-15))
    cross = jnp.cross(-r_km, d)
    c = jnp.arctan2(jnp.sqrt(jnp.sum(cross * cross)), jnp.sum(-r_km * d))
    partial = (c < a + b) & (c > jnp.abs(b - a))
    cs = jnp.where(partial, c, a + b)            # keep the unused branch finite
    x = (cs * cs + a * a - b * b) / (2.0 * cs)
    y = jnp.sqrt(jnp.maximum(a * a - x * x, 1e-300))
    area = a * a * _safe_acos(x / a) + b * b * _safe_acos((cs - x) / b) - cs * y
    nu_partial = 1.0 - area / (np.pi * a * a)
    inside = c <= b - a                           # Sun disk wholly behind the Earth
    annular = c <= a - b                          # Earth disk wholly inside the Sun's
    nu = jnp.where(partial, nu_partial, jnp.where(inside, 0.0, jnp.where(annular, 1.0 - (b * b) / (a * a), 1.0)))
    return nu


def srp_acceleration(r_km, sun_km, area_to_mass_m2_kg, reflectivity=1.3):
    """Cannonball radiation pressure (km/s^2) with the conical shadow (M&G eq. 3.75)."""
    d = r_km - sun_km
    dist = jnp.sqrt(jnp.sum(d * d))
    scale = SOLAR_PRESSURE_1AU_N_M2 * reflectivity * area_to_mass_m2_kg * (AU_KM / dist) ** 2 * 1e-3
    return shadow_fraction(r_km, sun_km) * scale * d / dist


# --------------------------------------------------------------------------
# The total


@dataclass(frozen=True, eq=False)
class ForceModel:
    """Total acceleration ``model(t_s, r_km, v_km_s)`` (GCRS, km/s^2); hashable by identity.

    ``C``, ``S``: unnormalized harmonics (None: point mass only);
    ``rotation``: :class:`EarthRotation` (None: harmonics in GCRS axes);
    ``sun``, ``moon``: :class:`ChebyshevTable` or None; SRP needs ``sun``
    and a positive ``area_to_mass_m2_kg``; ``sun_gravity=False`` keeps the
    Sun's table for SRP only.
    """

    C: np.ndarray | None = None
    S: np.ndarray | None = None
    rotation: EarthRotation | None = None
    sun: ChebyshevTable | None = None
    moon: ChebyshevTable | None = None
    area_to_mass_m2_kg: float = 0.0
    reflectivity: float = 1.3
    gm: float = GM_EARTH_KM3_S2
    radius_km: float = R_EARTH_KM
    sun_gravity: bool = True

    def __call__(self, t_s, r_km, v_km_s=None):
        acc = point_mass_acceleration(r_km, self.gm)
        if self.C is not None:
            if self.rotation is None:
                acc = acc + harmonic_acceleration_ecef(r_km, self.C, self.S, self.gm, self.radius_km)
            else:
                m = gcrs_to_itrs(self.rotation, t_s)
                acc = acc + m.T @ harmonic_acceleration_ecef(m @ r_km, self.C, self.S, self.gm, self.radius_km)
        if self.moon is not None:
            acc = acc + third_body_acceleration(r_km, chebyshev_position(self.moon, t_s), GM_MOON_KM3_S2)
        if self.sun is not None:
            sun = chebyshev_position(self.sun, t_s)
            if self.sun_gravity:
                acc = acc + third_body_acceleration(r_km, sun, GM_SUN_KM3_S2)
            if self.area_to_mass_m2_kg > 0.0:
                acc = acc + srp_acceleration(r_km, sun, self.area_to_mass_m2_kg, self.reflectivity)
        return acc

    def potential(self, t_s, r_km):
        """Earth's potential GM/r + harmonics (km^2/s^2) at GCRS ``r_km`` (no Sun/Moon)."""
        u = self.gm / jnp.sqrt(jnp.sum(r_km * r_km))
        if self.C is None:
            return u
        rr = r_km if self.rotation is None else gcrs_to_itrs(self.rotation, t_s) @ r_km
        return u + harmonic_potential_ecef(rr, self.C, self.S, self.gm, self.radius_km)


def build_force_model(epoch, t_start_s, t_end_s, *, degree=4, order=4, sun=True, moon=True,
                      area_to_mass_m2_kg=0.01, reflectivity=1.3):
    """The full model over the arc [t_start_s, t_end_s] after skyfield ``epoch``.

    ``area_to_mass_m2_kg``: the report gives no value; 0.01 m^2/kg is the
    order of a 1.4 m drum of a few hundred kg (ATS-3 class); 0 disables SRP.
    """
    C, S = unnormalized_coefficients(degree, order) if degree >= 2 else (None, None)
    need_sun = sun or area_to_mass_m2_kg > 0.0
    return ForceModel(C=C, S=S, rotation=earth_rotation(epoch),
                      sun=chebyshev_table("sun", epoch, t_start_s, t_end_s) if need_sun else None,
                      moon=chebyshev_table("moon", epoch, t_start_s, t_end_s) if moon else None,
                      area_to_mass_m2_kg=float(area_to_mass_m2_kg), reflectivity=float(reflectivity),
                      sun_gravity=bool(sun))
