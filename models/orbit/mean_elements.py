"""Orbit from mean elements with secular rates (Moore 1960, seed 000, Appendix I).

Moore's "first approximation" (good to ~10 km for a close satellite)::

    omega = omega_0 + omega_1 (t - t0)          argument of perigee
    Omega = Omega_0 + Omega_1 (t - t0)          ascending node
    i = i_0,  e = e_0
    M = M_0 + M_1 (t - t0) + M_2 (t - t0)^2     mean anomaly (M_2: drag)
    a^3 Mdot^2 = k,  k = (274.5)^2 Mm^3 rev^2/day^2
    M = E - e sin E,  R = a (1 - e cos E)
    sin v = (1 - e^2)^0.5 sin E / (1 - e cos E),  cos v = (cos E - e) / (1 - e cos E)
    x = R (cos(omega + v) cos Omega - sin(omega + v) cos i sin Omega)
    y = R (cos(omega + v) sin Omega + sin(omega + v) cos i cos Omega)
    z = R  sin(omega + v) sin i

OCR fixes (seed 000 lost brackets and the ``sin E`` factor): the printed
``x = R (cos omega + v cos Omega - ...)`` means ``cos(omega + v) cos Omega``;
``sin v = (1 - e^2)^.5 / (1 - e cos E)`` lacks ``sin E``; ``M_1 t - t_0``
means ``M_1 (t - t0)``; the printed ``a = (k/Mdot)^(2/3)`` holds with
``k = 274.5`` (i.e. ``sqrt(k)``); from ``a^3 Mdot^2 = k`` it is
``a = (k / Mdot^2)^(1/3)``.  Moore's k is GM in his units:
``sqrt(GM) = 274.54`` Mm^1.5 rev/day for GM = 398600.4415 km^3/s^2.

Here ``a`` is given at t0 (so it may be the J2-consistent mean semi-major
axis) and follows Moore's law of areas as the mean motion changes,
``a(t) = a0 (M_1 / Mdot(t))^(2/3)``, ``Mdot = M_1 + 2 M_2 (t - t0)``.

Secular J2 rates (:func:`j2_secular_rates`; Kozai 1959, AJ 64, 367;
Brouwer 1959, AJ 64, 378; Vallado, *Fundamentals of Astrodynamics*, 4th ed.,
eqs. 9-41), with ``n = sqrt(GM/a^3)``, ``p = a (1 - e^2)``::

    dOmega/dt = -3/2 n J2 (R/p)^2 cos i
    domega/dt =  3/4 n J2 (R/p)^2 (5 cos^2 i - 1)
    dM/dt     =  n [1 + 3/4 J2 (R/p)^2 sqrt(1 - e^2) (3 cos^2 i - 1)]

For Moore's 220 x 1040 km orbit at Explorer XI's 28.8 deg: node -6.32
deg/day, perigee +10.24 deg/day (Moore: "5 deg/Day", a round figure),
period 97.3 min (Moore: "period - 90 min").
Positions are in the frame of the elements (equator and equinox of the
elements; GCRS for our use); velocities are the time derivative by jax
(they include the secular rates).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.orbit.forces import GM_EARTH_KM3_S2, R_EARTH_KM, unnormalized_coefficients

__all__ = [
    "positions_at",
    "MOORE_K_MM3_REV2_DAY2",
    "J2",
    "MeanElements",
    "j2_secular_rates",
    "from_j2",
    "moore_semi_major_axis_km",
    "eccentric_anomaly",
    "position",
    "position_velocity",
    "osculating_elements",
]

MOORE_K_MM3_REV2_DAY2 = 274.5**2
J2 = float(-unnormalized_coefficients(2, 0)[0][2, 0])   # EGM96: 1.0826267e-3


class MeanElements(NamedTuple):
    """Moore's elements: angles in rad, rates in rad/s (and rad/s^2), t0 in s."""

    a_km: float
    e: float
    inclination_rad: float
    raan_rad: float
    raan_rate_rad_s: float
    argp_rad: float
    argp_rate_rad_s: float
    mean_anomaly_rad: float
    mean_motion_rad_s: float
    mean_motion_rate_rad_s2: float = 0.0   # Moore's M_2 (drag)
    t0_s: float = 0.0


def j2_secular_rates(a_km, e, inclination_rad, j2=J2, gm=GM_EARTH_KM3_S2, radius_km=R_EARTH_KM):
    """(dOmega/dt, domega/dt, dM/dt) in rad/s from J2 (module docstring)."""
    n = jnp.sqrt(gm / a_km**3)
    p = a_km * (1.0 - e * e)
    k = 1.5 * n * j2 * (radius_km / p) ** 2
    c2 = jnp.cos(inclination_rad) ** 2
    return (-k * jnp.cos(inclination_rad),
            0.5 * k * (5.0 * c2 - 1.0),
            n + 0.5 * k * jnp.sqrt(1.0 - e * e) * (3.0 * c2 - 1.0))


def from_j2(a_km, e, inclination_rad, raan_rad, argp_rad, mean_anomaly_rad,
            mean_motion_rate_rad_s2=0.0, t0_s=0.0, j2=J2):
    """:class:`MeanElements` with the J2 secular rates of the mean (a, e, i)."""
    raan_dot, argp_dot, m_dot = (float(x) for x in j2_secular_rates(a_km, e, inclination_rad, j2))
    return MeanElements(float(a_km), float(e), float(inclination_rad), float(raan_rad), raan_dot,
                        float(argp_rad), argp_dot, float(mean_anomaly_rad), m_dot,
                        float(mean_motion_rate_rad_s2), float(t0_s))


def moore_semi_major_axis_km(mean_motion_rev_day):
    """a = (k / Mdot^2)^(1/3) with Moore's k (Mm, rev/day) -> km.

    >>> round(float(moore_semi_major_axis_km(14.80)))   # 220 x 1040 km: a = 7008 km, Mdot ~ 14.80 rev/day
    7007
    """
    return 1000.0 * (MOORE_K_MM3_REV2_DAY2 / np.asarray(mean_motion_rev_day, dtype=np.float64) ** 2) ** (1.0 / 3.0)


def eccentric_anomaly(mean_anomaly_rad, e, iterations=8):
    """Kepler's equation M = E - e sin E by Newton (fixed count; e < 0.3 converges to rounding in 6)."""
    M = jnp.asarray(mean_anomaly_rad)
    E = M + e * jnp.sin(M)
    for _ in range(iterations):
        E = E - (E - e * jnp.sin(E) - M) / (1.0 - e * jnp.cos(E))
    return E


def position(el, t_s):
    """Position (3,) km at ``t_s`` from Moore's formulas (module docstring); (3, N) for N times."""
    dt = t_s - el.t0_s
    argp = el.argp_rad + el.argp_rate_rad_s * dt
    raan = el.raan_rad + el.raan_rate_rad_s * dt
    M = el.mean_anomaly_rad + el.mean_motion_rad_s * dt + el.mean_motion_rate_rad_s2 * dt * dt
    m_dot = el.mean_motion_rad_s + 2.0 * el.mean_motion_rate_rad_s2 * dt
    a = el.a_km * (el.mean_motion_rad_s / m_dot) ** (2.0 / 3.0)
    e = el.e
    E = eccentric_anomaly(M, e)
    den = 1.0 - e * jnp.cos(E)
    sin_v = jnp.sqrt(1.0 - e * e) * jnp.sin(E) / den
    cos_v = (jnp.cos(E) - e) / den
    R = a * den
    u_c = jnp.cos(argp) * cos_v - jnp.sin(argp) * sin_v   # cos(omega + v)
    u_s = jnp.sin(argp) * cos_v + jnp.cos(argp) * sin_v   # sin(omega + v)
    ci, si = jnp.cos(el.inclination_rad), jnp.sin(el.inclination_rad)
    return R * jnp.stack([u_c * jnp.cos(raan) - u_s * ci * jnp.sin(raan),
                          u_c * jnp.sin(raan) + u_s * ci * jnp.cos(raan),
                          u_s * si])


_position_compiled = jax.jit(position)


def positions_at(el, t_s) -> np.ndarray:
    """:func:`position` at N times for a numpy caller: (3, N) km as numpy.

    One compiled kernel per power-of-two length (the times are padded with the last one), where
    calling :func:`position` eagerly compiles each of its ~20 operations again for every new N.

    >>> el = from_j2(7008.0, 0.07, 0.5, 1.0, 2.0, 0.3)
    >>> bool(np.allclose(positions_at(el, np.array([0.0, 60.0, 120.0])), position(el, np.array([0.0, 60.0, 120.0]))))
    True
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n = t.size
    if n == 0:
        return np.zeros((3, 0))
    m = 1 << (n - 1).bit_length()
    padded = np.concatenate([t, np.full(m - n, t[-1])])
    return np.asarray(_position_compiled(el, padded), dtype=np.float64)[:, :n]


def position_velocity(el, t_s):
    """(position (3,) km, velocity (3,) km/s): velocity is d position / dt by jax.jvp."""
    t_s = jnp.asarray(t_s, dtype=jnp.float64)
    return jax.jvp(lambda t: position(el, t), (t_s,), (jnp.ones_like(t_s),))


def osculating_elements(r_km, v_km_s, gm=GM_EARTH_KM3_S2):
    """(a, e, i, Omega, omega, M) of a state (..., 3), angles in rad (numpy; for tests and a-priori)."""
    r = np.asarray(r_km, dtype=np.float64)
    v = np.asarray(v_km_s, dtype=np.float64)
    rn = np.linalg.norm(r, axis=-1)
    h = np.cross(r, v)
    hn = np.linalg.norm(h, axis=-1)
    inc = np.arccos(h[..., 2] / hn)
    raan = np.arctan2(h[..., 0], -h[..., 1])
    ecc_vec = np.cross(v, h) / gm - r / rn[..., None]
    e = np.linalg.norm(ecc_vec, axis=-1)
    a = 1.0 / (2.0 / rn - np.sum(v * v, axis=-1) / gm)
    node = np.stack([np.cos(raan), np.sin(raan), np.zeros_like(raan)], axis=-1)
    w_axis = np.cross(h / hn[..., None], node)
    argp = np.arctan2(np.sum(ecc_vec * w_axis, axis=-1), np.sum(ecc_vec * node, axis=-1))
    p_hat = ecc_vec / e[..., None]
    q_hat = np.cross(h / hn[..., None], p_hat)
    true_anom = np.arctan2(np.sum(r * q_hat, axis=-1), np.sum(r * p_hat, axis=-1))
    E = 2.0 * np.arctan2(np.sqrt(1.0 - e) * np.sin(true_anom / 2.0), np.sqrt(1.0 + e) * np.cos(true_anom / 2.0))
    return a, e, inc, raan, argp, E - e * np.sin(E)
