"""Simulated Moon-navigation sightings with the spacecraft on a propagated orbit (seed 001, Ch. 4 II.B).

``spintrack.models.simulator`` holds the spacecraft at a fixed geostationary point,
which is right for attitude but not for navigation, where the parallax of
the Moon against the orbit is the signal.  This module makes the report's
Moon-egress data over the 25 Sept - 3 Oct 1968 arc on an orbit of the full
force model (:mod:`spintrack.models.orbit.forces`):

- sighting windows of Table 4-VIII (UTC hours on each day; the
  spacecraft in the Earth's shadow), data sets of ``scans_per_set`` spin
  periods every ``set_interval_s`` inside each window;
- per-day attitude from Table 4-III (the first row of each day: spin axis
  right ascension and declination, spin rate), used here as ICRF values,
  the azimuth origin drawn uniformly per data set; slit angles of Day 270
  (data/scenarios/ats3-day270.toml);
- the trailing-edge egress times from :mod:`spintrack.models.orbit.measurements`
  solved on the true trajectory (Newton to << 1 ns), kept with the
  detection probabilities of ``spintrack.models.simulator._moon_pulses`` (slit 1
  0.52, slits 2-3 0.85; Figure 4-5), Gaussian timing noise ``sigma_us``
  (5 us as the simulator; Ch. 2 E found 1-7 us set-to-set), and optional
  per-(day, slit) biases with the sign of Table 4-IX (``measured = true -
  correction``: the correction is added to the measured time);
- optional time corrections from the Chapter 2 E phase law
  (``phase_law_us``: ``c_j = a_j + b_j (90 - i) / 90`` with ``i`` the
  Moon's phase angle seen from the spacecraft, see
  :func:`phase_law_correction_us`), added to the per-(day, slit) ones;
- optional attitude errors: the navigator is given per-set attitudes
  perturbed by Gaussian errors (``attitude_sigma``, degrees), as if from
  the star solution.

The result is a :class:`NavSimulation` of numpy arrays; everything is drawn
from one seeded ``numpy.random.Generator``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "TABLE_4_VIII",
    "TABLE_4_III_FIRST",
    "TABLE_4_IX_US",
    "ARC_1968",
    "NavScenario",
    "NavSimulation",
    "tdb_seconds_after",
    "day_attitude",
    "simulate_moon_navigation",
    "moon_phase_angle_deg",
    "phase_law_function",
    "phase_law_correction_us",
    "fit_phase_law_to_table_4_ix",
]

# Table 4-VIII: (date, initial, final hour UTC) of the Moon sightings.
TABLE_4_VIII = (
    ("1968-09-05", 3.03, 3.22), ("1968-09-06", 2.95, 3.03),
    ("1968-09-25", 2.93, 3.43), ("1968-09-26", 2.78, 3.43), ("1968-09-27", 2.66, 3.41),
    ("1968-09-28", 2.68, 3.41), ("1968-09-29", 2.54, 3.39), ("1968-09-30", 3.26, 3.28),
    ("1968-10-02", 2.63, 3.29), ("1968-10-03", 2.95, 3.35),
)
ARC_1968 = TABLE_4_VIII[2:]          # the 8-day arc of Figures 4-17, 4-18

# Table 4-III, first row of each day: (date, RA deg, Dec deg, spin rate deg/s).
# Days 249-250 (5-6 Sept) from the same table.
TABLE_4_III_FIRST = {
    "1968-09-05": (207.664, -89.162, 636.7697), "1968-09-06": (211.483, -89.079, 636.7308),
    "1968-09-25": (215.599, -88.959, 636.9445), "1968-09-26": (219.769, -88.960, 636.8642),
    "1968-09-27": (219.361, -88.950, 636.7721), "1968-09-28": (220.146, -88.944, 636.7996),
    "1968-09-29": (220.674, -88.946, 636.6723), "1968-09-30": (220.989, -88.933, 637.0716),
    "1968-10-02": (222.504, -88.924, 636.7313), "1968-10-03": (222.619, -88.925, 636.8874),
}

# Table 4-IX: time corrections (us) to Moon transit times, slits 1, 2, 3 (None: unusable).
TABLE_4_IX_US = {
    "1968-09-05": (None, 101.0, 75.0), "1968-09-06": (None, 150.0, 150.0),
    "1968-09-25": (-90.0, -72.0, -43.0), "1968-09-26": (-2.0, -30.0, -69.0),
    "1968-09-27": (15.0, -56.0, -60.0), "1968-09-28": (11.0, -62.0, -71.0),
    "1968-09-29": (-4.0, -62.0, -73.0), "1968-09-30": (0.0, -20.0, -68.0),
    "1968-10-02": (75.0, 50.0, 17.0), "1968-10-03": (55.0, 87.0, 98.0),
}

# Day 270 slit angles (data/scenarios/ats3-day270.toml, Table 3-VI).
SLIT_DAY270 = {"gamma_deg": -11.102, "sigma_deg": 84.17348, "epsilon_deg": 0.39144}


@dataclass(frozen=True)
class NavScenario:
    """The Moon-navigation arc to simulate."""

    orbit_epoch_utc: str = "1968-09-25T00:00:00Z"
    windows: tuple = ARC_1968
    set_interval_s: float = 120.0
    scans_per_set: int = 25
    sigma_us: float = 5.0
    detect_probability: tuple = (0.52, 0.85, 0.85)     # slits 1, 2, 3
    biases_us: dict | None = None                      # {(date, slit): correction us}; None: none
    attitude_sigma: dict | None = None                  # {"xi1_deg": s, ...} errors given to the navigator
    longitude_deg: float = -47.0
    area_to_mass_m2_kg: float = 0.01
    slit: dict = field(default_factory=lambda: dict(SLIT_DAY270))
    initial_state: tuple | None = None                  # GCRS (6,) at the orbit epoch; None: geostationary point
    phase_law_us: dict | None = None                    # {slit: (a_us, b_us)}: Ch. 2 E law; None: none
    # the eclipse spin-up within a night (deg/s per hour from the window's start, where the rate is Table
    # 4-III's first): Table 3-VI, Day 270, 636.863 deg/s at 02:46 to 637.129 at 03:21, ~0.46 deg/s/h.  Each
    # data set keeps one rate (over its 14 s the change is 0.002 deg/s, ~5 us of azimuth); 0: constant
    spin_up_deg_s_per_h: float = 0.0


@dataclass
class NavSimulation:
    """Moon egress sightings (one row per transit) and the truth."""

    orbit_epoch_utc: str
    date: np.ndarray            # (N,) str: the day's date (tape epoch at 00:00 UTC)
    tape_epoch: dict            # date -> UTC ISO tape epoch
    t: np.ndarray               # (N,) measured trailing-edge time, s after the day's tape epoch
    t_true: np.ndarray          # (N,) noise- and bias-free egress time
    tau_s: np.ndarray           # (N,) TDB s after the orbit epoch at t
    slit: np.ndarray            # (N,) 1..3
    set_key: np.ndarray         # (N,) int: data set number (global)
    attitude_true: dict         # set_key -> parameter dict
    attitude_given: dict        # set_key -> parameter dict handed to the navigator
    zeta_rad: np.ndarray        # (N,) slit half-width
    width_s: np.ndarray         # (N,) pulse width (2 sin(phi + zeta) / |dg/dt|)
    truth_state: np.ndarray     # (6,) at the orbit epoch
    truth_trajectory: object    # spintrack.models.orbit.integrate.Trajectory (with STM)
    force_model: object
    tables: object              # spintrack.models.orbit.measurements.MoonTables
    bias_s: np.ndarray          # (N,) correction c per row (t_true = t_measured + c, before noise)

    def __len__(self):
        return len(self.t)


def tdb_seconds_after(epoch, times):
    """TDB seconds from the skyfield Time ``epoch`` to ``times`` (whole/fraction kept apart)."""
    return ((np.asarray(times.whole) - epoch.whole) + (np.asarray(times.tdb_fraction) - epoch.tdb_fraction)) * 86400.0


def day_attitude(date, s0_deg, slit=None):
    """Fixed-axis parameters for a day from Table 4-III (first row), ICRF, with ``s0_deg``."""
    from spintrack.models.frames import ra_dec_to_axis, xi_from_axis

    ra, dec, rate = TABLE_4_III_FIRST[date]
    xi1, xi2 = xi_from_axis(ra_dec_to_axis(ra, dec))
    p = dict(xi1_deg=float(xi1), xi2_deg=float(xi2), s0_deg=float(s0_deg), sdot_deg_s=float(rate),
             sddot_deg_s2=0.0, sdddot_deg_s3=0.0)
    p.update(SLIT_DAY270 if slit is None else slit)
    return p


def perturbed_attitude(params: dict, attitude_sigma, rng) -> dict:
    """The attitude handed to the estimator: ``params`` with Gaussian errors of ``attitude_sigma``
    (``{name: sigma}``, or None for none) drawn in its order."""
    given = dict(params)
    for k, s in (attitude_sigma or {}).items():
        given[k] = params[k] + s * rng.standard_normal()
    return given


def simulate_moon_navigation(scenario: NavScenario, seed: int, step_s=None) -> NavSimulation:
    """Moon egress sightings on a propagated orbit over the scenario's windows."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.orbit.geostationary import geostationary_state
    from spintrack.models.orbit.integrate import GEO_STEP_S, interpolate_state, propagate_orbit
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    step_s = GEO_STEP_S if step_s is None else float(step_s)
    epoch = time_from_utc(scenario.orbit_epoch_utc)
    last = max(float(tdb_seconds_after(epoch, time_from_utc(f"{d}T00:00:00Z", h1 * 3600.0)))
               for d, _, h1 in scenario.windows)
    first = min(float(tdb_seconds_after(epoch, time_from_utc(f"{d}T00:00:00Z", h0 * 3600.0)))
                for d, h0, _ in scenario.windows)
    if first < 0:
        raise ValueError("simulate_moon_navigation: the orbit epoch must precede the first window")
    n_steps = M.arc_steps(last, step_s)
    fm = build_force_model(epoch, -2 * step_s, n_steps * step_s + 2 * step_s,
                           area_to_mass_m2_kg=scenario.area_to_mass_m2_kg)
    tables = M.moon_tables(epoch, -86400.0, n_steps * step_s + 86400.0)
    x0 = (np.asarray(scenario.initial_state, dtype=float) if scenario.initial_state is not None
          else geostationary_state(epoch, scenario.longitude_deg))
    traj = propagate_orbit(fm, 0.0, jnp.asarray(x0), step_s, n_steps, True)
    sensor = SlitScanner()

    rows = {k: [] for k in ("date", "t", "t_true", "tau", "slit", "set", "zeta", "width", "bias")}
    att_true, att_given = {}, {}
    set_key = 0
    for date, h0, h1 in scenario.windows:
        tape_epoch = f"{date}T00:00:00Z"
        day_rate = TABLE_4_III_FIRST[date][2]
        period = 360.0 / day_rate
        length = scenario.scans_per_set * period
        starts = np.arange(h0 * 3600.0, h1 * 3600.0 - length + 1e-9, scenario.set_interval_s)
        if starts.size == 0:
            starts = np.array([h0 * 3600.0])
        for t0 in starts:
            t1 = t0 + length
            set_key += 1
            params = day_attitude(date, rng.uniform(0.0, 360.0), scenario.slit)
            params["sdot_deg_s"] += scenario.spin_up_deg_s_per_h * (t0 - h0 * 3600.0) / 3600.0
            att_true[set_key] = params
            att_given[set_key] = perturbed_attitude(params, scenario.attitude_sigma, rng)
            mid = 0.5 * (t0 + t1)
            tau_mid = float(tdb_seconds_after(epoch, time_from_utc(tape_epoch, mid)))
            x_mid = np.asarray(interpolate_state(traj, tau_mid))
            m, d = M.moon_apparent_jit(tables, tau_mid, jnp.asarray(x_mid[:3]), jnp.asarray(x_mid[3:]))
            radius_deg = np.degrees(np.arcsin(M.MOON_RADIUS_KM / float(d)))
            offset = sensor.moon_egress_offset(params, np.array([radius_deg]))
            tr = sensor.predict_transits(params, np.asarray(m)[None, :], t0, t1, egress_offsets=offset)
            if tr["t"].size == 0:
                continue
            tau = tdb_seconds_after(epoch, time_from_utc(tape_epoch, tr["t"]))
            zeta = np.full(tr["t"].size, sensor.half_width_rad(params["sigma_deg"]))
            att = np.tile([params[k] for k in M.ATTITUDE_KEYS], (tr["t"].size, 1))
            t_c, _, hdot = M.moon_transit_and_partials(traj, tables, att, tr["t"], tau, tr["slit"] - 1, zeta)
            t_c = np.asarray(t_c)
            keep = rng.random(t_c.size) < np.asarray(scenario.detect_probability)[tr["slit"] - 1]
            keep &= (t_c >= t0) & (t_c <= t1)
            n = int(keep.sum())
            bias_us = np.array([((scenario.biases_us or {}).get((date, int(s))) or 0.0) for s in tr["slit"][keep]])
            if scenario.phase_law_us:
                i_deg = float(moon_phase_angle_deg(epoch, np.array([tau_mid]), x_mid[None, :3])[0])
                bias_us = bias_us + phase_law_correction_us(i_deg, tr["slit"][keep], scenario.phase_law_us)
            t_true = t_c[keep]
            t_meas = t_true - bias_us * 1e-6 + rng.normal(0.0, scenario.sigma_us * 1e-6, n)
            rows["date"].extend([date] * n)
            rows["t"].append(t_meas)
            rows["t_true"].append(t_true)
            rows["tau"].append(tdb_seconds_after(epoch, time_from_utc(tape_epoch, t_meas)))
            rows["slit"].append(tr["slit"][keep])
            rows["set"].append(np.full(n, set_key))
            rows["zeta"].append(zeta[keep])
            rows["width"].append(2.0 * offset[0] / np.abs(np.asarray(hdot)[keep]))
            rows["bias"].append(bias_us * 1e-6)
    cat = lambda k, dt=float: (np.concatenate(rows[k]).astype(dt) if rows[k] else np.zeros(0, dt))  # noqa: E731
    return NavSimulation(
        orbit_epoch_utc=scenario.orbit_epoch_utc, date=np.asarray(rows["date"], dtype=str),
        tape_epoch={d: f"{d}T00:00:00Z" for d, _, _ in scenario.windows},
        t=cat("t"), t_true=cat("t_true"), tau_s=cat("tau"), slit=cat("slit", np.int64), set_key=cat("set", np.int64),
        attitude_true=att_true, attitude_given=att_given, zeta_rad=cat("zeta"), width_s=cat("width"),
        truth_state=np.asarray(x0, dtype=float), truth_trajectory=traj, force_model=fm, tables=tables,
        bias_s=cat("bias"))


def moon_phase_angle_deg(epoch, tau_s, r_sc_km):
    """Phase angle of the Moon seen from the spacecraft (deg; 0 full, 180 new): Ch. 2 E, Figure 2-14.

    The angle at the Moon between the Sun and the observer, from skyfield's
    apparent Sun and Moon (DE421) seen from ``r_sc_km`` ((N, 3) GCRS km) at
    ``tau_s`` (N,) TDB seconds after the skyfield Time ``epoch``.  The
    spacecraft's parallax moves it by up to ~6 deg against the geocentric
    value; an orbit error of 1000 km by ~0.15 deg.
    """
    from spintrack.models.ephemeris import apparent_body
    from spintrack.models.timescales import timescale

    tau = np.atleast_1d(np.asarray(tau_s, dtype=np.float64))
    r = np.broadcast_to(np.asarray(r_sc_km, dtype=np.float64), (tau.size, 3))
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
    m, dm = apparent_body("moon", times, r)
    s, ds = apparent_body("sun", times, r)
    to_obs = -np.atleast_2d(m) * np.atleast_1d(dm)[:, None]
    to_sun = np.atleast_2d(s) * np.atleast_1d(ds)[:, None] + to_obs
    cos_i = np.sum(to_obs * to_sun, axis=1) / (np.linalg.norm(to_obs, axis=1) * np.linalg.norm(to_sun, axis=1))
    return np.degrees(np.arccos(np.clip(cos_i, -1.0, 1.0)))


def phase_law_function(phase_deg):
    """The known function of the phase law: ``f = (90 - i) / 90`` (+1 full, 0 quarter, -1 new).

    Ch. 2 E (seed lines 681-692): "the correction is larger at full moon (0
    degrees phase) than at new moon (180 deg phase) ... The simplest
    relationship between the phase and the correction factor is a linear
    relation between the two."
    """
    return (90.0 - np.asarray(phase_deg, dtype=np.float64)) / 90.0


def phase_law_correction_us(phase_deg, slit, coefficients):
    """Time correction (us, added to the measured time) ``c = a_j + b_j f(i)`` for slit ``j``.

    ``coefficients``: {slit: (a_us, b_us)}; ``a_j`` the correction at
    quarter phase, ``b_j`` its change from quarter to full (b > 0: larger at
    full Moon, as the seed observes).

    >>> float(phase_law_correction_us(0.0, 2, {2: (-10.0, 100.0)}))
    90.0
    """
    f = phase_law_function(phase_deg)
    slit = np.asarray(slit)
    a = np.vectorize(lambda j: coefficients[int(j)][0], otypes=[float])(slit) if slit.size else np.zeros(0)
    b = np.vectorize(lambda j: coefficients[int(j)][1], otypes=[float])(slit) if slit.size else np.zeros(0)
    return a + b * f


def fit_phase_law_to_table_4_ix(dates=None, common_slope=False, longitude_deg=-47.0):
    """Least-squares fit of the phase law to Table 4-IX (data/tables/table_4-IX.csv).

    The phase angle of each day is taken at the middle of its Table 4-VIII
    window from the geostationary point (``longitude_deg``; the parallax of
    an orbit error of 100 km is 0.015 deg).  ``dates``: the days to fit
    (default every printed value, 28 of them); ``common_slope``: one ``b`` for
    the three slits (4 coefficients instead of 6).  Returns ``(coefficients
    {slit: (a_us, b_us)}, rows)`` with rows a list of dicts (date, slit,
    phase_deg, table_us, law_us, residual_us).
    """
    from spintrack.models.orbit.geostationary import geostationary_state
    from spintrack.models.seed_tables import load_table
    from spintrack.models.timescales import time_from_utc

    windows = {d: 0.5 * (h0 + h1) for d, h0, h1 in TABLE_4_VIII}
    table = load_table("4-IX")
    rows = []
    for rec in table:
        date = str(rec["date"])
        if dates is not None and date not in dates:
            continue
        t = time_from_utc(f"{date}T00:00:00Z", windows[date] * 3600.0)
        x = geostationary_state(t, longitude_deg)
        phase = float(moon_phase_angle_deg(t, np.zeros(1), x[None, :3])[0])
        for j in (1, 2, 3):
            c = float(rec[f"slit{j}_us"])
            if np.isfinite(c):
                rows.append({"date": date, "slit": j, "phase_deg": phase, "table_us": c})
    f = phase_law_function([r["phase_deg"] for r in rows])
    slit = np.array([r["slit"] for r in rows])
    S = np.stack([slit == j for j in (1, 2, 3)], axis=1).astype(float)
    A = np.hstack([S, f[:, None]] if common_slope else [S, S * f[:, None]])
    y = np.array([r["table_us"] for r in rows])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    law = A @ coef
    for r, v in zip(rows, law):
        r["law_us"] = float(v)
        r["residual_us"] = float(r["table_us"] - v)
    b = [coef[3]] * 3 if common_slope else coef[3:6]
    return {j: (float(coef[j - 1]), float(b[j - 1])) for j in (1, 2, 3)}, rows
