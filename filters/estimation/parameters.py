"""The parameters of every sensor problem the batch solver fits (seed 001 Chapter 3; seed 000 Appendix IV).

A problem's parameters are its attitude model's terms followed by its
sensor's terms (:func:`model_parameters`): the slit angles of the star
scanner (:data:`spintrack.models.sensors.slit_scanner.SLIT_PARAMETERS`), or
for :class:`~spintrack.models.attitude_explorer.ExplorerSpin` the sun
calibration and the earth field radius (:data:`SUN_EARTH_PARAMETERS`). The
azimuth-like terms of each attitude model are Taylor chains in time
(:data:`CHAINS`): value, rate, acceleration, jerk, shifted to another
reference time by :func:`_shift_matrix` (each data set is solved about its own
mid time, :mod:`spintrack.filters.estimation.batch_problem`).

>>> model_parameters(ExplorerSpin)[-4:] == SUN_EARTH_PARAMETERS
True
>>> _taylor_shift([10.0, 2.0, 0.5], 2.0).tolist()   # s(t) = 10 + 2 t + 0.5 t^2/2 about t = 2
[15.0, 3.0, 0.5]
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from spintrack.models.attitude import FixedAxis, Precessional
from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.sensors.slit_scanner import SLIT_PARAMETERS

# Azimuth-like terms: Taylor chains in time (value, rate, acceleration, jerk).
CHAINS = {
    FixedAxis.name: (("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3"),),
    Precessional.name: (("psi0_deg", "psidot_deg_s"), ("phi0_deg", "phidot_deg_s")),
    ExplorerSpin.name: (("s0_deg", "sdot_deg_s"),),
}

# sensor parameters of each attitude model's problem (after the attitude terms)
SUN_EARTH_PARAMETERS = ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent", "earth_field_radius_deg")
SENSOR_PARAMETERS = {ExplorerSpin.name: SUN_EARTH_PARAMETERS}
SENSOR_DEFAULTS = {ExplorerSpin.name: {"sun_gain": 1.0, "sun_gain_drift_per_day": 0.0, "sun_cal_exponent": 1.0,
                                       "earth_field_radius_deg": 5.0}}


def model_parameters(model=FixedAxis) -> tuple:
    """Every estimable parameter of ``model``: attitude terms then sensor terms
    (slit angles; for :class:`ExplorerSpin` the sun calibration and the earth
    field radius, :data:`SUN_EARTH_PARAMETERS`)."""
    return tuple(model.parameters) + SENSOR_PARAMETERS.get(model.name, SLIT_PARAMETERS)


def model_defaults(model=FixedAxis) -> dict:
    """Default values of the parameters of ``model``'s problem that have one."""
    return {**SENSOR_DEFAULTS.get(model.name, {}), **model.defaults}


def is_slit_model(model) -> bool:
    """Whether ``model``'s rows are slit-scanner transits (else Moore's sun/earth rows)."""
    return model.name not in SENSOR_PARAMETERS


def chain_keys(model=FixedAxis) -> tuple:
    return tuple(k for chain in CHAINS[model.name] for k in chain)


def _taylor_shift(values: Sequence[float], tau: float) -> np.ndarray:
    """Chain (c0, c1, ...) at time 0 -> the same polynomial's terms about time tau."""
    return _shift_matrix(len(values), tau) @ np.asarray(values, dtype=float)


def _shift_matrix(n: int, tau: float) -> np.ndarray:
    """M with (terms about tau) = M (terms about 0): M[m, k] = tau^(k-m)/(k-m)!, k >= m."""
    M = np.zeros((n, n))
    for m in range(n):
        for k in range(m, n):
            M[m, k] = tau ** (k - m) / math.factorial(k - m)
    return M
