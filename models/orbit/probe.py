"""Relative motion of a probe ejected from a circular orbit (seed 001, Ch. 4 II.A, eqs. 18-19).

The moving system R (seed Figure 4-7): ``r_hat = R1/|R1|``, ``s_hat`` in the
orbit plane with ``dR1/dt . s_hat >= 0``, ``z_hat = r_hat x s_hat``.  The
ejection velocity is given by its azimuth A0 and elevation E0 in R at
ejection (Figure 4-8)::

    dv = |dv| (cos E0 cos A0 r_hat + cos E0 sin A0 s_hat + sin E0 z_hat)

For a circular orbit of angular rate nu_dot (= mean motion n) and small
|dv| the probe's position relative to the spacecraft in R is (eq. 18)::

    r = |dv|/nu_dot cos E0 ( cos A0 sin nu + 2 (1 - cos nu) sin A0 )
    s = |dv|/nu_dot cos E0 ( -2 cos A0 (1 - cos nu) + (4 sin nu - 3 nu) sin A0 )
    z = |dv|/nu_dot sin E0 sin nu

with nu = nu_dot t the angle from r_hat(0) to r_hat(t).  This is the
Clohessy-Wiltshire (Hill 1878) solution of the linearised relative motion
``x'' - 2n y' - 3n^2 x = 0, y'' + 2n x' = 0, z'' + n^2 z = 0`` for zero
initial offset; the OCR text prints ``Delta v / v`` for ``Delta v / nu_dot``
(a lost dot, seed README).  The seed's own check numbers (24-hour orbit,
|dv| = 1 mph): radial ejection reaches r = |dv|/n (3.82 miles; the text
says "approximately 3 miles") at 6 h and s = -4 |dv|/n = -15.3 miles at
12 h; tangential ejection gives s = -6 pi |dv|/n = -72.0 miles at 24 h.

Direction to the probe (eq. 19): ``tan A = U/V`` with U, V the bracketed
s and r factors, ``sin E = W / sqrt((U^2 + V^2) cos^2 E0 + W^2)``,
``W = sin E0 sin nu``.  The printed small-nu expansions
``A = A0 - nu + O(nu^3)`` and ``E = E0 - 4/3 nu^2 tan E0 cos^2 A0`` do not
follow from (19): expanding (19) gives (:func:`probe_direction_small_angle`)::

    A = A0 - nu - 1/4 sin(2 A0) nu^2 + O(nu^3)
    E = E0 - 1/4 sin(2 E0) cos^2(A0) nu^2 + O(nu^3)

(the printed A is right for radial or tangential ejection, A0 = 0 or 90 deg;
the printed E coefficient is not recovered; tests check ours against (19)).

Neglected nonlinear terms: the second-order relative acceleration is
~ (3 n^2 / r) rho^2 and R is rectilinear, not curvilinear (offset
s^2 / 2r), so the closed form is good to O(rho^2 / r): ~ 20 m at
rho ~ 30 km (a 3 ft/s probe after 6 h at GEO).
"""
from __future__ import annotations

from spintrack.models.jaxconfig import jnp

__all__ = [
    "FT_S_TO_M_S",
    "MPH_TO_M_S",
    "rsz_basis",
    "ejection_velocity",
    "probe_rsz",
    "probe_direction",
    "probe_direction_small_angle",
]

FT_S_TO_M_S = 0.3048
MPH_TO_M_S = 0.44704


def rsz_basis(r_km, v_km_s):
    """(3, 3) rows r_hat, s_hat, z_hat of the moving system R (seed Figure 4-7)."""
    r_hat = r_km / jnp.linalg.norm(r_km)
    h = jnp.cross(r_km, v_km_s)
    z_hat = h / jnp.linalg.norm(h)
    s_hat = jnp.cross(z_hat, r_hat)
    return jnp.stack([r_hat, s_hat, z_hat])


def ejection_velocity(speed, azimuth_rad, elevation_rad, r_km, v_km_s):
    """Ejection velocity in the inertial frame, same units as ``speed`` (seed eq. before 18)."""
    local = jnp.stack([jnp.cos(elevation_rad) * jnp.cos(azimuth_rad),
                       jnp.cos(elevation_rad) * jnp.sin(azimuth_rad),
                       jnp.sin(elevation_rad)])
    return speed * (local @ rsz_basis(r_km, v_km_s))


def probe_rsz(speed, azimuth_rad, elevation_rad, nu_rad, nu_dot_rad_s):
    """(r, s, z) of the probe in R, units of ``speed`` x seconds (seed eq. 18).

    >>> n = 2 * 3.141592653589793 / 86400.0          # the seed's 24-hour orbit
    >>> r, s, z = probe_rsz(MPH_TO_M_S, 0.0, 0.0, n * 12 * 3600.0, n)
    >>> round(float(s) / 1609.344, 2)                 # "-15 miles" at 12 h
    -15.28
    """
    scale = speed / nu_dot_rad_s
    ca, sa = jnp.cos(azimuth_rad), jnp.sin(azimuth_rad)
    ce, se = jnp.cos(elevation_rad), jnp.sin(elevation_rad)
    one_minus_cos = 1.0 - jnp.cos(nu_rad)
    r = scale * ce * (ca * jnp.sin(nu_rad) + 2.0 * one_minus_cos * sa)
    s = scale * ce * (-2.0 * ca * one_minus_cos + (4.0 * jnp.sin(nu_rad) - 3.0 * nu_rad) * sa)
    z = scale * se * jnp.sin(nu_rad)
    return jnp.stack([r, s, z])


def probe_direction(azimuth_rad, elevation_rad, nu_rad):
    """Azimuth A and elevation E (rad) of the probe seen in R (seed eq. 19)."""
    ca, sa = jnp.cos(azimuth_rad), jnp.sin(azimuth_rad)
    one_minus_cos = 1.0 - jnp.cos(nu_rad)
    V = ca * jnp.sin(nu_rad) + 2.0 * one_minus_cos * sa
    U = -2.0 * ca * one_minus_cos + (4.0 * jnp.sin(nu_rad) - 3.0 * nu_rad) * sa
    W = jnp.sin(elevation_rad) * jnp.sin(nu_rad)
    A = jnp.arctan2(U * jnp.cos(elevation_rad), V * jnp.cos(elevation_rad))
    E = jnp.arcsin(W / jnp.sqrt((U * U + V * V) * jnp.cos(elevation_rad) ** 2 + W * W))
    return A, E


def probe_direction_small_angle(azimuth_rad, elevation_rad, nu_rad):
    """Second-order expansion of eq. (19) in nu (derived here; see module notes)."""
    A = azimuth_rad - nu_rad - 0.25 * jnp.sin(2.0 * azimuth_rad) * nu_rad**2
    E = elevation_rad - 0.25 * jnp.sin(2.0 * elevation_rad) * jnp.cos(azimuth_rad) ** 2 * nu_rad**2
    return A, E
