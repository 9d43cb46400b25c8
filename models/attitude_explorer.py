"""Attitude of the Explorer XI gamma-ray telescope (Moore 1960, seed 000).

Moore's picture ("Determining the Orientation", Appendix IV): a rapid
rotation in a slowly moving reference frame. The satellite ends in a flat
spin about its axis of maximum inertia at 10 rpm; the telescope (the long
body axis) sweeps the plane perpendicular to the angular momentum, whose
direction precesses under drag and gravity-gradient torques by about
1 deg/day (Explorer IV showed 10x that). Nutation and residual roll are
optional parameters "the data can confirm or reject" (Appendix IV).

Body frame S4 (same conventions as seed 001, formats.md section 1):

* i4 = the telescope axis, along which both orientation sensors look
  (Moore's o, "mounted beside the telescope pointing in the same direction");
* k4 = the axis of maximum inertia, nominally along the angular momentum p;
* j4 = k4 x i4: the normal of the sun sensor's fan (the fan is the (i4, k4)
  plane, "parallel to the angular momentum vector").

The matrix (components in S4 of a vector given in S1) is::

    M(t) = R1(roll(t)) R3(s(t) - phi(t)) R1(theta) R3(phi(t)) H(xi1(t), xi2(t))

    xi(t)   = xi0 + xidot t                 slowly moving frame (precession)
    s(t)    = s0 + sdot t                   spin azimuth (Moore's omega t)
    phi(t)  = phi0 + phidot t,  theta        nutation: k4 cones about p
    roll(t) = roll0 + roll_amp sin(roll_phase + roll_rate t)   about i4

With theta = roll = 0 and xidot = 0 it is :class:`spintrack.models.attitude.FixedAxis`
with a linear azimuth, and the telescope axis is Moore's
``o = A o1 = cos(wt) x1 + sin(wt) x2`` with x1 = i3, x2 = j3, x3 = k3 = p.
Precession rates are in deg/day (t in seconds); the speed of p on the sky
is :func:`precession_rate_deg_day`.

>>> p = explorer_params(ra_deg=30.0, dec_deg=20.0, precession_deg_day=1.0)
>>> round(float(precession_rate_deg_day(p)), 6), round(p["sdot_deg_s"], 3)
(1.0, 60.0)
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from spintrack.models.frames import H_matrix, R1_matrix, R_matrix, spin_axis, xi_from_axis
from spintrack.models.jaxconfig import jnp

DAY_S = 86400.0
RPM_TO_DEG_S = 6.0


class ExplorerSpin:
    """Flat spin in a precessing frame, optional nutation and roll (Moore 1960)."""

    name = "explorer-spin"
    parameters = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s",
                  "nutation_deg", "nutation_phase_deg", "nutation_rate_deg_s",
                  "roll_deg", "roll_amplitude_deg", "roll_rate_deg_s", "roll_phase_deg")
    defaults = {"xi1dot_deg_day": 0.0, "xi2dot_deg_day": 0.0, "nutation_deg": 0.0,
                "nutation_phase_deg": 0.0, "nutation_rate_deg_s": 0.0, "roll_deg": 0.0,
                "roll_amplitude_deg": 0.0, "roll_rate_deg_s": 0.0, "roll_phase_deg": 0.0}

    @staticmethod
    def azimuth_deg(p: Mapping, t):
        """s(t) = s0 + sdot t, degrees (not reduced)."""
        return p["s0_deg"] + p["sdot_deg_s"] * jnp.asarray(t)

    @staticmethod
    def spin_rate_deg_s(p: Mapping, t):
        return p["sdot_deg_s"] + 0.0 * jnp.asarray(t)

    @staticmethod
    def xi_deg(p: Mapping, t):
        """(xi1(t), xi2(t)): the angular momentum's angles, linear in time."""
        days = jnp.asarray(t) / DAY_S
        return (p["xi1_deg"] + p.get("xi1dot_deg_day", 0.0) * days,
                p["xi2_deg"] + p.get("xi2dot_deg_day", 0.0) * days)

    @staticmethod
    def roll_deg(p: Mapping, t):
        t = jnp.asarray(t)
        return p.get("roll_deg", 0.0) + p.get("roll_amplitude_deg", 0.0) * jnp.sin(
            jnp.radians(p.get("roll_phase_deg", 0.0) + p.get("roll_rate_deg_s", 0.0) * t))

    @classmethod
    def matrix(cls, p: Mapping, t):
        """M(t): components in S4 of a vector given in S1 (module docstring)."""
        t = jnp.asarray(t)
        xi1, xi2 = cls.xi_deg(p, t)
        s = cls.azimuth_deg(p, t)
        phi = p.get("nutation_phase_deg", 0.0) + p.get("nutation_rate_deg_s", 0.0) * t
        theta = p.get("nutation_deg", 0.0) + 0.0 * t
        return (R1_matrix(cls.roll_deg(p, t)) @ R_matrix(s - phi) @ R1_matrix(theta)
                @ R_matrix(phi) @ H_matrix(xi1, xi2))

    @staticmethod
    def spin_axis(p: Mapping):
        """The angular momentum p in S1 at the epoch (numpy)."""
        return spin_axis(float(p["xi1_deg"]), float(p["xi2_deg"]))

    @classmethod
    def angular_momentum_axis(cls, p: Mapping, t):
        """p(t) in S1 (numpy, (..., 3)): the third row of H(xi(t))."""
        xi1, xi2 = cls.xi_deg(p, np.asarray(t, dtype=float))
        return spin_axis(np.asarray(xi1), np.asarray(xi2))

    @classmethod
    def telescope_axis(cls, p: Mapping, t):
        """Moore's o(t) = i4 in S1 (numpy, (..., 3)): the first row of M(t)."""
        return np.asarray(cls.matrix(p, np.asarray(t, dtype=float)))[..., 0, :]


class FlatExplorerSpin(ExplorerSpin):
    """:class:`ExplorerSpin` without nutation and roll: ``M = R3(s) H(xi(t))`` (R1(0) = I and
    R3(s - phi) R3(phi) = R3(s)). The same matrix in a smaller jax graph (compiles and runs
    faster); the batch and the sequential filters evaluate their kernels with it when nutation
    and roll are fixed at zero (:func:`flat_if_possible`)."""

    name = "explorer-spin-flat"

    @classmethod
    def matrix(cls, p: Mapping, t):
        xi1, xi2 = cls.xi_deg(p, t)
        return R_matrix(cls.azimuth_deg(p, t)) @ H_matrix(xi1, xi2)


NUTATION_ROLL = ("nutation_deg", "roll_deg", "roll_amplitude_deg")


def flat_if_possible(model, fixed: Mapping, free=()):
    """:class:`FlatExplorerSpin` for :class:`ExplorerSpin` when the nutation and roll amplitudes
    are not free and zero in ``fixed``, else ``model``."""
    if model is not ExplorerSpin or any(k in free for k in NUTATION_ROLL):
        return model
    return FlatExplorerSpin if all(float(fixed.get(k, 0.0)) == 0.0 for k in NUTATION_ROLL) else model


def precession_rate_deg_day(p: Mapping):
    """Angular speed of p on the sky: sqrt((xi1dot cos xi2)^2 + xi2dot^2) (the
    partials of k3 by xi1 and xi2 are orthogonal with norms cos xi2 and 1)."""
    return np.hypot(p.get("xi1dot_deg_day", 0.0) * np.cos(np.radians(p["xi2_deg"])), p.get("xi2dot_deg_day", 0.0))


def explorer_params(ra_deg: float, dec_deg: float, precession_deg_day: float = 0.0,
                    precession_direction_deg: float = 0.0, spin_rpm: float = 10.0,
                    s0_deg: float = 0.0, **extra) -> dict:
    """Parameters of :class:`ExplorerSpin` from the angular momentum's (ra, dec).

    ``precession_direction_deg`` is the direction of the axis's motion in the
    (xi1 cos xi2, xi2) plane (0 = increasing xi1). ``extra`` sets any other
    parameter (nutation_deg, roll_amplitude_deg, ...). 10 rpm = 60 deg/s.
    """
    from spintrack.models.frames import ra_dec_to_axis

    xi1, xi2 = xi_from_axis(ra_dec_to_axis(ra_deg, dec_deg))
    d = np.radians(precession_direction_deg)
    p = dict(ExplorerSpin.defaults)
    p.update(xi1_deg=float(xi1), xi2_deg=float(xi2), s0_deg=float(s0_deg),
             sdot_deg_s=float(spin_rpm) * RPM_TO_DEG_S,
             xi1dot_deg_day=float(precession_deg_day * np.cos(d) / np.cos(np.radians(xi2))),
             xi2dot_deg_day=float(precession_deg_day * np.sin(d)))
    p.update(extra)
    return p
