"""Coordinate frames S1..S6 of the SCNS report (seed 001, Chapter 3, section I.A).

S1 is the celestial frame (i1 to the equinox, k1 to the north pole). The
matrices map unit vectors of one frame onto the next, as printed::

    (i3, j3, k3)^T   = H(xi1, xi2)     (i1, j1, k1)^T    celestial -> spin
    (i4, j4, k4)^T   = R(s)            (i3, j3, k3)^T    spin -> satellite fixed
    (i6j, j6j, k6j)^T = B(sigma, rho_j) (i4, j4, k4)^T    satellite fixed -> slit j

with rho_1 = epsilon + Gamma, rho_2 = epsilon, rho_3 = epsilon - Gamma. A
vector's components transform the same way: ``u3 = H @ u1``. The spin axis
k3 is the third row of H::

    k3 = (sin xi2, -sin xi1 cos xi2, cos xi1 cos xi2)

Angles in the public functions are in degrees; the ``*_matrix`` functions are
jax-traceable (they accept jax arrays and broadcast over leading axes).

>>> import numpy as np
>>> axis = spin_axis(179.346, -0.805)
>>> [round(float(v), 3) for v in axis_to_ra_dec(axis)]
[219.089, -88.963]
"""
from __future__ import annotations

import numpy as np

from spintrack.models.jaxconfig import jnp

DEG = np.pi / 180.0


def _stack3x3(rows):
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def H_matrix(xi1_deg, xi2_deg):
    """H(xi1, xi2): celestial S1 to spin frame S3 (Chapter 3 I.A, rotation xi1
    about i1 then xi2 about j2)."""
    x1 = jnp.asarray(xi1_deg) * DEG
    x2 = jnp.asarray(xi2_deg) * DEG
    c1, s1, c2, s2 = jnp.cos(x1), jnp.sin(x1), jnp.cos(x2), jnp.sin(x2)
    zero = jnp.zeros_like(c1 * c2)
    return _stack3x3([
        [c2 + zero, s1 * s2, -c1 * s2],
        [zero, c1 + zero, s1 + zero],
        [s2 + zero, -s1 * c2, c1 * c2],
    ])


def R_matrix(s_deg):
    """R(s): spin frame S3 to the satellite-fixed S4, a rotation s about k3."""
    s = jnp.asarray(s_deg) * DEG
    c, sn = jnp.cos(s), jnp.sin(s)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return _stack3x3([[c, sn, zero], [-sn, c, zero], [zero, zero, one]])


def R1_matrix(theta_deg):
    """Rotation theta about the first axis (frame rotation, same sign as R)."""
    th = jnp.asarray(theta_deg) * DEG
    c, sn = jnp.cos(th), jnp.sin(th)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return _stack3x3([[one, zero, zero], [zero, c, sn], [zero, -sn, c]])


def B_matrix(sigma_deg, rho_deg):
    """B(sigma, rho_j): satellite-fixed S4 to slit frame S6j (Chapter 3 I.A).

    Its second row is the slit-plane normal n_j = j6j in S4 (routine B2VEC):
    (-sin rho cos sigma, cos rho, sin rho sin sigma)."""
    sg = jnp.asarray(sigma_deg) * DEG
    rh = jnp.asarray(rho_deg) * DEG
    cs, ss, cr, sr = jnp.cos(sg), jnp.sin(sg), jnp.cos(rh), jnp.sin(rh)
    zero = jnp.zeros_like(cs * cr)
    return _stack3x3([
        [cr * cs, sr + zero, -cr * ss],
        [-sr * cs, cr + zero, sr * ss],
        [ss + zero, zero, cs + zero],
    ])


def slit_rho_deg(gamma_deg, epsilon_deg):
    """(rho_1, rho_2, rho_3) = (epsilon + Gamma, epsilon, epsilon - Gamma)."""
    g = jnp.asarray(gamma_deg)
    e = jnp.asarray(epsilon_deg)
    return jnp.stack([e + g, e + 0.0 * g, e - g], axis=-1)


def spin_axis(xi1_deg, xi2_deg):
    """k3 in S1: the third row of H."""
    x1 = np.asarray(xi1_deg, dtype=float) * DEG
    x2 = np.asarray(xi2_deg, dtype=float) * DEG
    return np.stack([np.sin(x2), -np.sin(x1) * np.cos(x2), np.cos(x1) * np.cos(x2)], axis=-1)


def axis_to_ra_dec(axis):
    """Right ascension in [0, 360) and declination of a direction, degrees."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    ra = np.degrees(np.arctan2(a[..., 1], a[..., 0])) % 360.0
    dec = np.degrees(np.arcsin(np.clip(a[..., 2], -1.0, 1.0)))
    return ra, dec


def ra_dec_to_axis(ra_deg, dec_deg):
    """Unit vector in S1 from right ascension and declination (equation 3)."""
    ra = np.asarray(ra_deg, dtype=float) * DEG
    dec = np.asarray(dec_deg, dtype=float) * DEG
    return np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=-1)


def xi_from_axis(axis):
    """(xi1, xi2) in degrees with k3 = ``axis``: xi2 in [-90, 90], xi1 in [0, 360).

    The inverse of :func:`spin_axis`. The other branch (xi1 + 180, 180 - xi2)
    gives the same axis; the printed tables use this one (|xi2| small). Near
    k3 = +-i1 (|xi2| -> 90) xi1 is undefined: see :func:`well_conditioned_frame`.
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    xi2 = np.degrees(np.arcsin(np.clip(a[..., 0], -1.0, 1.0)))
    xi1 = np.degrees(np.arctan2(-a[..., 1], a[..., 2])) % 360.0
    return xi1, xi2


# Cyclic permutation (x, y, z) -> (y, z, x): maps i1 onto k, far from the
# singular direction of the xi parametrisation.
_CYCLIC = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def well_conditioned_frame(axis, threshold_deg: float = 45.0):
    """A reference rotation P and angles (xi1, xi2) with H(xi1, xi2) @ P well
    conditioned for a spin axis ``axis`` (unit vector in S1).

    The report's angles are singular where k3 = +-i1 (Chapter 3 I.A: "the
    choice of xi1 and xi2 introduces a singularity if the spin axis were at
    +-i1"). If the axis lies within ``threshold_deg`` of +-i1, estimate in the
    frame P S1 (a cyclic relabelling of the axes that puts i1 on the pole);
    otherwise P is the identity and the angles are the report's. Returns
    ``(P, xi1_deg, xi2_deg)`` with ``H(xi1, xi2)[2] @ P == axis``.

    >>> P, x1, x2 = well_conditioned_frame([1.0, 0.0, 0.0])
    >>> bool(abs(x2) < 1e-9)
    True
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    if abs(a[0]) > np.cos(np.radians(threshold_deg)):
        P = _CYCLIC
    else:
        P = np.eye(3)
    xi1, xi2 = xi_from_axis(P @ a)
    return P, float(xi1), float(xi2)


def angular_separation_deg(u, v):
    """Angle between unit vectors (numerically safe for tiny angles)."""
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    # the cross product written out: np.cross costs ~30 us of axis bookkeeping per call, which the
    # direct solution (Appendix III) pays thousands of times on single vectors
    u, v = np.broadcast_arrays(u, v)
    c = np.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1], u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                  u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], axis=-1)
    cross = np.sqrt(np.sum(c * c, axis=-1))
    dot = np.sum(u * v, axis=-1)
    return np.degrees(np.arctan2(cross, dot))
