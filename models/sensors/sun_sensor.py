"""Explorer XI's fan sun sensor (Moore 1960, seed 000, "The Orientation Data").

The sensor is collimated to a fan 120 deg long parallel to the angular
momentum and 10 deg wide across it (the text; Fig. 2's caption says 20 deg
wide), looking along the telescope axis i4. The fan is the (i4, k4) plane of
the body frame (:mod:`spintrack.models.attitude_explorer`), so the Sun S crosses it
when::

    g(t) = j4(t) . S = 0,     with i4 . S > 0 and |k4 . S| <= sin 60 deg

(the second root per turn, i4 . S < 0, is behind the sensor). Without roll
j4 = do/dt / omega and this is Moore's transit condition ``s . do/dt = 0``
(Appendix IV, "Time of solar transit"); with residual roll about i4 the fan
tilts, the spike moves off the true transit and its angle is the Sun's
angle in the tilted fan, so consecutive amplitudes differ (Moore: "the
amplitudes of consecutive spikes will vary").

Amplitude: "(roughly) proportional to the cosine of the angle to the sun";
the calibration is known before launch but drifts. At the spike
``cos(angle) = i4 . S`` (Moore's datum k = s . o) and the calibration curve is

    amplitude = sun_gain (1 + sun_gain_drift_per_day t/86400) cos(angle)^sun_cal_exponent

All three calibration terms are parameters (in the params dict) so an
estimator can fit them. Everything is jax-traceable; times come from
:func:`spintrack.models.sensors.base.solve_events`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from spintrack.models.attitude_explorer import DAY_S, ExplorerSpin
from spintrack.models.frames import H_matrix
from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.sensors.base import solve_events

CALIBRATION_DEFAULTS = {"sun_gain": 1.0, "sun_gain_drift_per_day": 0.0, "sun_cal_exponent": 1.0}


def calibration_gain(params, t):
    """The calibration's gain at time t (raw units at zero angle)."""
    return params["sun_gain"] * (1.0 + params["sun_gain_drift_per_day"] * jnp.asarray(t) / DAY_S)


def amplitude_from_cos(params, t, cos_angle):
    """Spike amplitude for the Sun at ``cos_angle`` from the boresight (calibration curve)."""
    return calibration_gain(params, t) * jnp.clip(cos_angle, 0.0, 1.0) ** params["sun_cal_exponent"]


def cos_from_amplitude(params, t, amplitude):
    """The inverse: cos(angle to the Sun) from a spike amplitude (Appendix IV, "Processing")."""
    ratio = jnp.asarray(amplitude) / calibration_gain(params, t)
    return jnp.clip(ratio, 0.0, 1.0) ** (1.0 / params["sun_cal_exponent"])


@lru_cache(maxsize=None)
def sun_constraint(model=ExplorerSpin):
    """``g(params, t, S, channel) = j4(t) . S``: zero when the Sun is in the fan plane."""

    def g(params, t, direction, channel):
        return model.matrix(params, t)[1] @ direction + 0.0 * channel

    g.__name__ = f"sun_constraint_{model.name}"
    return g


@lru_cache(maxsize=None)
def _body_components(model):
    def one(params, t, direction):
        return model.matrix(params, t) @ direction

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def body_components(params, t, directions, model=ExplorerSpin):
    """(N, 3): the source's components (i4 . S, j4 . S, k4 . S) at each time."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    if t.size == 0:
        return np.zeros((0, 3))
    d = np.broadcast_to(np.asarray(directions, dtype=float), (t.size, 3))
    p = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    return np.asarray(_body_components(model)(p, t, d))


@dataclass(frozen=True)
class SunSensor:
    """The fan sensor's fixed geometry; calibration terms live in the params.

    >>> from spintrack.models.attitude_explorer import explorer_params
    >>> p = explorer_params(ra_deg=0.0, dec_deg=90.0, s0_deg=0.0)   # p = k1: spin plane = equator
    >>> sun = [np.cos(np.radians(45.0)), np.sin(np.radians(45.0)), 0.0]
    >>> ev = SunSensor().predict_transits(p, [sun], 0.0, 6.0)
    >>> [round(float(x), 9) for x in ev["t"]]                      # azimuth 45 deg at 60 deg/s
    [0.75]
    """

    fan_length_deg: float = 120.0
    fan_width_deg: float = 10.0
    amplitude_sigma_frac: float = 0.03      # "a few percent" (issue 7)
    time_sigma_s: float = 0.003
    kind = "sun"

    def with_defaults(self, params):
        return {**CALIBRATION_DEFAULTS, **ExplorerSpin.defaults, **dict(params)}

    def predict_transits(self, params, directions, t_start: float, t_end: float, model=ExplorerSpin):
        """Every spike in [t_start, t_end] for Sun directions ``directions`` (N, 3) (S1, constant).

        Returns a dict of arrays sorted by time: ``t``, ``source`` (row of
        directions), ``channel`` (0), ``amplitude`` (calibrated, noise-free),
        ``cos_angle`` (i4 . S at the spike), ``fan_angle_deg`` (the Sun's angle
        from the spin plane measured in the fan, asin(k4 . S)),
        ``newton_step_s``. Start times: the Sun's azimuth in the spin frame at
        the window's middle (flat spin); Newton on the full model.
        """
        params = self.with_defaults(params)
        directions = np.atleast_2d(np.asarray(directions, dtype=float))
        t_mid = 0.5 * (t_start + t_end)
        rate = float(model.spin_rate_deg_s(params, t_mid))
        s_mid = float(model.azimuth_deg(params, t_mid))
        xi_of_t = getattr(model, "xi_deg", lambda p, t: (p["xi1_deg"], p["xi2_deg"]))
        xi1, xi2 = (float(x) for x in xi_of_t(params, t_mid))
        u = directions @ np.asarray(H_matrix(xi1, xi2)).T
        az = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
        rows, t0 = [], []
        for i, a in enumerate(az):
            # the front root: s = a (mod 360) in flat spin
            k_lo = np.floor((s_mid - a + rate * (t_start - t_mid)) / 360.0) - 1
            k_hi = np.ceil((s_mid - a + rate * (t_end - t_mid)) / 360.0) + 1
            for k in np.arange(k_lo, k_hi + 1):
                t0.append(t_mid + (a + 360.0 * k - s_mid) / rate)
                rows.append(i)
        rows = np.asarray(rows, dtype=np.int64)
        t, step = solve_events(sun_constraint(model), params, np.asarray(t0), directions[rows], 0)
        comp = body_components(params, t, directions[rows], model)
        keep = (np.isfinite(t) & (t >= t_start) & (t <= t_end) & (comp[:, 0] > 0.0)
                & (np.abs(comp[:, 2]) <= np.sin(np.radians(0.5 * self.fan_length_deg))))
        t, step, rows, comp = t[keep], step[keep], rows[keep], comp[keep]
        # one spike per turn: Newton from neighbouring guesses may land on the same root
        order = np.argsort(t, kind="stable")
        t, step, rows, comp = t[order], step[order], rows[order], comp[order]
        if t.size:
            dup = np.zeros(t.size, dtype=bool)
            dup[1:] = (np.diff(t) < 1e-6) & (rows[1:] == rows[:-1])
            t, step, rows, comp = t[~dup], step[~dup], rows[~dup], comp[~dup]
        cos_angle = comp[:, 0]
        amp = np.asarray(amplitude_from_cos({k: jnp.asarray(v) for k, v in params.items()}, t, cos_angle))
        return {"t": t, "source": rows, "channel": np.zeros(t.size, dtype=np.int64), "amplitude": amp,
                "cos_angle": cos_angle, "fan_angle_deg": np.degrees(np.arcsin(np.clip(comp[:, 2], -1, 1))),
                "newton_step_s": step}

    def transit_times_near(self, params, directions, channels, t_guess, model=ExplorerSpin):
        """Spike time nearest each guess (within a quarter turn, 1.5 s at 10 rpm)."""
        params = self.with_defaults(params)
        t_guess = np.atleast_1d(np.asarray(t_guess, dtype=float))
        return solve_events(sun_constraint(model), params, t_guess, directions,
                            np.zeros(t_guess.size, dtype=np.int64) if channels is None else channels)

    def amplitude(self, params, t, directions, model=ExplorerSpin):
        """Noise-free amplitude of the spike at times t (i4 . S through the calibration)."""
        params = self.with_defaults(params)
        comp = body_components(params, t, directions, model)
        return np.asarray(amplitude_from_cos({k: jnp.asarray(v) for k, v in params.items()},
                                             np.atleast_1d(np.asarray(t, dtype=float)), comp[:, 0]))
