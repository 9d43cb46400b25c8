"""Attitude models: the orientation of the satellite-fixed frame S4 in S1.

Two models share one interface (seed 001, Chapter 3):

* :class:`FixedAxis` (section I.A and II.B): the body spins about a fixed
  axis, ``M(t) = R(s(t)) H(xi1, xi2)`` with the cubic azimuth of equation (2)::

      s(t) = s0 + sdot t + sddot t^2/2 + sdddot t^3/6      (t in s after epoch)

* :class:`Precessional` (section II.A, Table 3-III): a torque-free, rigid,
  nearly symmetric body. The angular momentum fixes S3 = H S1; the body
  principal axis precesses about it at half-cone angle theta::

      M(t) = R3(psi0 + psidot t) R1(theta) R3(phi0 + phidot t) H(xi1, xi2)

  (3-1-3 Euler angles: precession phi about k3, nutation theta, spin psi about
  the body axis). With theta = 0 it is the fixed-axis model with
  s = psi + phi; Table 3-III's psidot + phidot (e.g. -11.222 + 587.328) is the
  total spin rate. The report's inertia ratio, equation (5), is
  :func:`inertia_ratio`.

Parameters are plain mappings ``{name: value}`` (degrees and seconds), so
``jax.jacfwd`` differentiates with respect to every one of them.

>>> p = dict(xi1_deg=179.34523, xi2_deg=-0.80512, s0_deg=-96.22028,
...          sdot_deg_s=636.94307, sddot_deg_s2=1.3682e-4, sdddot_deg_s3=2.232e-9)
>>> round(float(FixedAxis.azimuth_deg(p, 1.0)), 5)
540.72286
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from spintrack.models.frames import H_matrix, R1_matrix, R_matrix, spin_axis
from spintrack.models.jaxconfig import jnp


class FixedAxis:
    """Spin about a fixed axis with cubic azimuth (Chapter 3 I.A, eq. 2)."""

    name = "fixed-axis"
    parameters = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3")
    defaults = {"sddot_deg_s2": 0.0, "sdddot_deg_s3": 0.0}

    @staticmethod
    def azimuth_deg(p: Mapping, t):
        """s(t) in degrees (not reduced modulo 360)."""
        t = jnp.asarray(t)
        return (p["s0_deg"] + p["sdot_deg_s"] * t + p.get("sddot_deg_s2", 0.0) * t**2 / 2.0
                + p.get("sdddot_deg_s3", 0.0) * t**3 / 6.0)

    @staticmethod
    def spin_rate_deg_s(p: Mapping, t):
        """ds/dt in deg/s."""
        t = jnp.asarray(t)
        return p["sdot_deg_s"] + p.get("sddot_deg_s2", 0.0) * t + p.get("sdddot_deg_s3", 0.0) * t**2 / 2.0

    @classmethod
    def matrix(cls, p: Mapping, t):
        """M(t) = R(s(t)) H: components in S4 of a vector given in S1."""
        return R_matrix(cls.azimuth_deg(p, t)) @ H_matrix(p["xi1_deg"], p["xi2_deg"])

    @staticmethod
    def spin_axis(p: Mapping):
        """The spin axis k3 in S1 (numpy)."""
        return spin_axis(float(p["xi1_deg"]), float(p["xi2_deg"]))


class Precessional:
    """Torque-free nearly symmetric body (Chapter 3 II.A, Table 3-III)."""

    name = "precessional"
    parameters = ("xi1_deg", "xi2_deg", "theta_deg", "psi0_deg", "psidot_deg_s", "phi0_deg", "phidot_deg_s")
    defaults: dict = {}

    @staticmethod
    def azimuth_deg(p: Mapping, t):
        """psi + phi: the azimuth of the body about k3 when theta -> 0."""
        t = jnp.asarray(t)
        return p["psi0_deg"] + p["phi0_deg"] + (p["psidot_deg_s"] + p["phidot_deg_s"]) * t

    @staticmethod
    def spin_rate_deg_s(p: Mapping, t):
        return p["psidot_deg_s"] + p["phidot_deg_s"] + 0.0 * jnp.asarray(t)

    @staticmethod
    def matrix(p: Mapping, t):
        """M(t) = R3(psi) R1(theta) R3(phi) H."""
        t = jnp.asarray(t)
        psi = p["psi0_deg"] + p["psidot_deg_s"] * t
        phi = p["phi0_deg"] + p["phidot_deg_s"] * t
        theta = p["theta_deg"] + 0.0 * t
        return R_matrix(psi) @ R1_matrix(theta) @ R_matrix(phi) @ H_matrix(p["xi1_deg"], p["xi2_deg"])

    @staticmethod
    def spin_axis(p: Mapping):
        """The angular momentum direction in S1 (numpy)."""
        return spin_axis(float(p["xi1_deg"]), float(p["xi2_deg"]))


def inertia_ratio(theta_deg, psidot_deg_s, phidot_deg_s):
    """Equation (5) of Chapter 3 II.A: phidot cos(theta) / (psidot + phidot cos(theta)).

    For a symmetric body this is the ratio of the spin-axis moment to the
    transverse moment; Table 3-III gives 1.023 to 1.040.
    """
    c = np.cos(np.radians(theta_deg))
    return phidot_deg_s * c / (psidot_deg_s + phidot_deg_s * c)


MODELS = {FixedAxis.name: FixedAxis, Precessional.name: Precessional}


def model_by_name(name: str):
    """The attitude model class called ``name`` ("fixed-axis" or "precessional")."""
    try:
        return MODELS[name]
    except KeyError:
        raise KeyError(f"unknown attitude model {name!r}; known: {', '.join(MODELS)}") from None


def fixed_axis_in_frame(params: Mapping, rotation) -> dict:
    """Re-express fixed-axis parameters for the frame S1' = ``rotation`` S1.

    ``params`` describe ``M(t) = R(s) H(xi)`` acting on S1 components; the
    result describes the same body motion acting on components in S1', where
    ``v' = rotation @ v``. The axis moves (k3' = rotation k3), the azimuth
    origin shifts by a constant (``R(s') H(xi') = R(s) H(xi) rotation^T``),
    rates are unchanged. Use it to go between ICRF and mean-of-date.
    """
    from spintrack.models.frames import xi_from_axis

    rotation = np.asarray(rotation, dtype=float)
    H_old = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
    H_rot = H_old @ rotation.T
    xi1, xi2 = xi_from_axis(H_rot[2])
    H_new = np.asarray(H_matrix(float(xi1), float(xi2)))
    Q = H_rot @ H_new.T  # = R(delta)
    delta = np.degrees(np.arctan2(Q[0, 1], Q[0, 0]))
    out = dict(params)
    out["xi1_deg"], out["xi2_deg"] = float(xi1), float(xi2)
    out["s0_deg"] = float(params["s0_deg"]) + float(delta)
    return out
