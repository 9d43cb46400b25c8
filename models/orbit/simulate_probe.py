"""Simulated ejected-probe navigation (seed 001, Ch. 4 I.A eqs. 4-6, 16; II.A; Tables 4-IV, 4-V).

The report's probe experiment: a 3-inch probe is pushed out of ATS-3 at
``|dv| = 3 ft/s`` (0.9144 m/s) in a direction that the ejection mechanism
does not fix well, and the star scanner times its transits across the three
slits.  The navigator knows the speed and solves for the spacecraft state
at ejection and the right ascension / declination of the ejection (the
eight unknowns of eq. 16; :func:`spintrack.filters.navigation.differential_correction.solve_orbit` with
``probe=ProbeSetup(...)``).  Since neither real probe gave a solution, the
report's results are simulations (Ch. 4 II.A.3, seed lines 2266-2293):
"equatorial, 24 hour, circular spacecraft orbit (Kepler force field)",
ejection ``A0 = 9 deg, E0 = -40 deg`` (Table 4-IV; the text prints
``E0 = 40``, the table title ``-40``: the minus sign is read as lost in
the text) or the near-optimum ``A0 = -2 deg 19', E0 = -40 deg``
(Table 4-V), three-slit transits for ``0 <= t <= 6 h`` (Table 4-V:
``0.5 <= t <= 6 h`` and ``24.4 <= t <= 26 h``), each time with a normal
error of sigma 40 us.

This module makes the same data on propagated trajectories:

- **epoch**: the second probe's ejection, Day 202 0000 GMT, 20 July 1968
  (seed line 1822); t = 0 at ejection, the tape epoch = the orbit epoch;
- **orbit**: ``force="kepler"`` (default, the report's assumption 1):
  point-mass Earth, circular orbit of one sidereal day at 47 deg W on the
  equator of date; ``force="full"``: :func:`spintrack.models.orbit.forces.
  build_force_model` (EGM96 4x4, Sun, Moon, SRP) from the geostationary
  point with J2;
- **ejection**: azimuth ``A0`` and elevation ``E0`` in the moving system R
  at t0 (seed Figures 4-7, 4-8; :func:`spintrack.models.orbit.probe.ejection_velocity`),
  converted to the GCRS right ascension / declination that the estimator
  uses (:func:`ejection_ra_dec_deg`); the probe starts at ``X1(t0) + (0,
  dv u)`` (eq. 5) and is propagated in the same force field;
- **sightings**: data sets of ``scans_per_set`` spin periods every
  ``set_interval_s`` inside each window (hours after ejection; the first
  starts 5 min after ejection by default, when the probe is a point target:
  seed line 1568).  6 scans every 600 s gives 108 transits per hour,
  the report's rate (n = 324, 429, 534, 639 at 3-6 h: 105 per hour);
- **attitude**: the spin axis and rate of Table 4-I's first Day-202 row
  (xi1 179.98510, xi2 -0.94688, sdot 598.92117 deg/s; ICRF here), the slit
  angles of Day 201 (Table 3-VII, data/scenarios/ats3-day201.toml: the
  report used "slit parameters determined ... from earlier experiments"),
  the azimuth origin drawn uniformly per data set as
  :mod:`spintrack.models.orbit.simulate_nav`; optional per-set attitude errors given
  to the navigator (``attitude_sigma``);
- **transits**: first guesses from :meth:`spintrack.models.sensors.slit_scanner.
  SlitScanner.predict_transits` with the probe direction at mid-set (inside
  the 15 deg field), then Newton on ``n_j(t) . (R2 - R1) = 0`` along both
  trajectories (:func:`spintrack.models.orbit.measurements.probe_transit_and_partials`,
  converged << 1 ns); every transit is kept (detection probability 1 per
  slit, as the report's simulation) unless ``detect_probability`` says
  otherwise; Gaussian timing noise ``sigma_us`` (40 us), or uniform in
  +-``sigma_us`` with ``noise="uniform"`` (see docs/probe-navigation.md on
  the report's post-fit 24 us).

Everything random comes from one seeded ``numpy.random.Generator``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "EJECTION_UTC_1968",
    "EJECTION_SPEED_M_S",
    "TABLE_4_IV_EJECTION_DEG",
    "TABLE_4_V_EJECTION_DEG",
    "DESIGN_EJECTION_DEG",
    "TABLE_4_I_FIRST",
    "SLIT_DAY201",
    "ProbeScenario",
    "ProbeSimulation",
    "table_4_iv_scenario",
    "table_4_v_scenario",
    "circular_state",
    "ejection_ra_dec_deg",
    "simulate_probe_navigation",
]

EJECTION_UTC_1968 = "1968-07-20T00:00:00Z"     # Day 202 0000 GMT (seed line 1822)
EJECTION_SPEED_M_S = 3.0 * 0.3048               # 3 ft/s
TABLE_4_IV_EJECTION_DEG = (9.0, -40.0)          # (A0, E0), Table 4-IV title (seed line 2297)
TABLE_4_V_EJECTION_DEG = (-(2.0 + 19.0 / 60.0), -40.0)   # -2 deg 19', Table 4-V title (line 2322)
DESIGN_EJECTION_DEG = (0.0, -45.0)              # the mechanism's design: radial, E0 = -45 (Ch. 4 II.A)

# Table 4-I (seed lines 1835-1856), first row 0001:06 (the OCR labels both xi columns xi_2).
TABLE_4_I_FIRST = {"xi1_deg": 179.98510, "xi2_deg": -0.94688, "sdot_deg_s": 598.92117}
# Day 201 slit angles, Table 3-VII (data/scenarios/ats3-day201.toml).
SLIT_DAY201 = {"gamma_deg": -11.087, "sigma_deg": 84.437, "epsilon_deg": 0.199}
FIRST_SIGHTING_H = 5.0 / 60.0                   # point target from ~5 min after ejection (line 1568)


@dataclass(frozen=True)
class ProbeScenario:
    """The probe-navigation experiment to simulate (defaults: Table 4-IV, 5 min - 6 h)."""

    ejection_utc: str = EJECTION_UTC_1968
    speed_m_s: float = EJECTION_SPEED_M_S
    azimuth_deg: float = TABLE_4_IV_EJECTION_DEG[0]        # A0 in R at ejection
    elevation_deg: float = TABLE_4_IV_EJECTION_DEG[1]      # E0
    windows_h: tuple = ((FIRST_SIGHTING_H, 6.0),)         # sighting windows, hours after ejection
    set_interval_s: float = 600.0
    scans_per_set: int = 6
    sigma_us: float = 40.0
    noise: str = "normal"                                  # "normal" (sigma) or "uniform" (+-sigma)
    detect_probability: tuple = (1.0, 1.0, 1.0)            # slits 1, 2, 3
    attitude: dict = field(default_factory=lambda: dict(TABLE_4_I_FIRST))
    slit: dict = field(default_factory=lambda: dict(SLIT_DAY201))
    attitude_sigma: dict | None = None                      # {"xi1_deg": s, ...} errors given to the navigator
    force: str = "kepler"                                   # "kepler" (the report's) or "full"
    longitude_deg: float = -47.0
    field_halfwidth_deg: float = 15.0
    initial_state: tuple | None = None                      # GCRS (6,) at ejection; None: circular_state
    step_s: float = 300.0


@dataclass
class ProbeSimulation:
    """Probe transits (one row per transit) and the truth (units km, km/s, s)."""

    scenario: ProbeScenario
    ejection_utc: str                # orbit epoch = tape epoch (t = tau = 0 at ejection, up to TDB - UTC)
    t: np.ndarray                    # (N,) measured transit time, s after ejection (tape time)
    t_true: np.ndarray               # (N,) noise-free transit
    tau_s: np.ndarray                # (N,) TDB s after the orbit epoch at t
    slit: np.ndarray                 # (N,) 1..3
    set_key: np.ndarray              # (N,) data set number
    attitude_true: dict              # set_key -> parameter dict
    attitude_given: dict             # set_key -> parameter dict handed to the navigator
    zeta_rad: np.ndarray             # (N,) slit half-width (pulse width only)
    width_s: np.ndarray              # (N,) pulse width of a point source
    distance_km: np.ndarray          # (N,) |R2 - R1| at the transit
    window: np.ndarray               # (N,) index of the sighting window (scenario.windows_h)
    truth_state: np.ndarray          # (6,) spacecraft at ejection
    probe_state: np.ndarray          # (6,) probe at ejection
    ejection_ra_deg: float           # GCRS direction of the ejection velocity
    ejection_dec_deg: float
    speed_km_s: float
    truth_trajectory: object         # spintrack.models.orbit.integrate.Trajectory (with STM)
    probe_trajectory: object
    force_model: object

    def __len__(self):
        return len(self.t)

    @property
    def hours(self) -> np.ndarray:
        """Transit times in hours after ejection."""
        return self.t / 3600.0


def table_4_iv_scenario(**kw) -> ProbeScenario:
    """Table 4-IV: A0 = 9 deg, E0 = -40 deg, sightings 5 min - 6 h, every slit crossing (no field limit).

    The report's simulated set has transits of all three slits from t = 0
    (n = 324 at 3 h: 108 per hour, as here); the real 15 deg field would
    cut the first ~1.5 h, when the probe sits at the field's edge (zenith
    angle 50 deg from the spin axis, field 49.5-79.5 deg).
    """
    kw.setdefault("field_halfwidth_deg", 90.0)
    return ProbeScenario(azimuth_deg=TABLE_4_IV_EJECTION_DEG[0], elevation_deg=TABLE_4_IV_EJECTION_DEG[1], **kw)


def table_4_v_scenario(second_orbit=True, **kw) -> ProbeScenario:
    """Table 4-V: A0 = -2 deg 19', E0 = -40 deg, sightings 0.5-6 h and (second orbit) 24.4-26 h (no field limit)."""
    windows = ((0.5, 6.0), (24.4, 26.0)) if second_orbit else ((0.5, 6.0),)
    kw.setdefault("field_halfwidth_deg", 90.0)
    return ProbeScenario(azimuth_deg=TABLE_4_V_EJECTION_DEG[0], elevation_deg=TABLE_4_V_EJECTION_DEG[1],
                         windows_h=kw.pop("windows_h", windows), **kw)


def circular_state(epoch, longitude_deg=-47.0, force="kepler"):
    """Spacecraft at ejection: the geostationary point (GCRS (6,), km, km/s).

    ``kepler``: radius (GM / omega^2)^(1/3) = 42164.17 km, so that the
    point-mass orbit is circular with a period of one sidereal day (the
    report's "equatorial, 24 hour, circular"); ``full``: the J2 synchronous
    radius (:func:`spintrack.models.orbit.geostationary.synchronous_radius_km`).
    """
    from spintrack.models.orbit.geostationary import geostationary_state, synchronous_radius_km

    return geostationary_state(epoch, longitude_deg, synchronous_radius_km(with_j2=(force != "kepler")))


def ejection_ra_dec_deg(state, azimuth_deg, elevation_deg):
    """GCRS right ascension and declination (deg) of an ejection at (A0, E0) in R (Figure 4-8).

    >>> import numpy as np
    >>> x = np.array([42164.17, 0, 0, 0, 3.0747, 0])        # on the x axis, moving +y
    >>> [round(v, 6) for v in ejection_ra_dec_deg(x, 90.0, 0.0)]     # along-track = +y
    [90.0, 0.0]
    """
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit.probe import ejection_velocity

    x = np.asarray(state, dtype=float)
    u = np.asarray(ejection_velocity(1.0, np.radians(azimuth_deg), np.radians(elevation_deg),
                                     jnp.asarray(x[:3]), jnp.asarray(x[3:])))
    return float(np.degrees(np.arctan2(u[1], u[0])) % 360.0), float(np.degrees(np.arcsin(np.clip(u[2], -1, 1))))


_KEPLER = None


def _force_model(scenario, epoch, end_s):
    from spintrack.models.orbit.forces import ForceModel, build_force_model

    global _KEPLER
    if scenario.force == "kepler":       # one instance: the compiled propagation is keyed on the model's identity
        if _KEPLER is None:
            _KEPLER = ForceModel()
        return _KEPLER
    if scenario.force == "full":
        return build_force_model(epoch, -2 * scenario.step_s, end_s + 2 * scenario.step_s)
    raise ValueError(f"ProbeScenario.force must be 'kepler' or 'full', not {scenario.force!r}")


def _noise(rng, scenario, n):
    if scenario.noise == "normal":
        return rng.normal(0.0, scenario.sigma_us * 1e-6, n)
    if scenario.noise == "uniform":
        return rng.uniform(-scenario.sigma_us * 1e-6, scenario.sigma_us * 1e-6, n)
    raise ValueError(f"ProbeScenario.noise must be 'normal' or 'uniform', not {scenario.noise!r}")


def _positions(traj, tau_s):
    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.orbit.integrate import interpolate_state

    return jax.vmap(interpolate_state, in_axes=(None, 0))(traj, jnp.asarray(tau_s, dtype=jnp.float64))[:, :3]


def simulate_probe_navigation(scenario: ProbeScenario, seed: int) -> ProbeSimulation:
    """Probe transits on propagated spacecraft and probe trajectories over the scenario's windows."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.integrate import interpolate_state, propagate_orbit
    from spintrack.models.orbit.simulate_nav import perturbed_attitude, tdb_seconds_after
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    epoch_iso = scenario.ejection_utc
    epoch = time_from_utc(epoch_iso)
    if min(h0 for h0, _ in scenario.windows_h) < 0:
        raise ValueError("simulate_probe_navigation: sighting windows start at or after ejection (t >= 0)")
    end_s = max(h1 for _, h1 in scenario.windows_h) * 3600.0
    n_steps = M.arc_steps(end_s, scenario.step_s)
    fm = _force_model(scenario, epoch, n_steps * scenario.step_s)
    x1 = (np.asarray(scenario.initial_state, dtype=float) if scenario.initial_state is not None
          else circular_state(epoch, scenario.longitude_deg, scenario.force))
    ra, dec = ejection_ra_dec_deg(x1, scenario.azimuth_deg, scenario.elevation_deg)
    speed_km_s = scenario.speed_m_s * 1e-3
    u = np.asarray(M.probe_direction_unit(np.radians(ra), np.radians(dec)))
    x2 = x1 + np.concatenate([np.zeros(3), speed_km_s * u])
    traj = propagate_orbit(fm, 0.0, jnp.asarray(x1), scenario.step_s, n_steps, True)
    traj_p = propagate_orbit(fm, 0.0, jnp.asarray(x2), scenario.step_s, n_steps, True)
    sensor = SlitScanner(field_halfwidth_deg=scenario.field_halfwidth_deg)
    zeta = sensor.half_width_rad(scenario.slit["sigma_deg"])

    rows = {k: [] for k in ("t", "t_true", "slit", "set", "width", "dist", "window")}
    att_true, att_given = {}, {}
    period = 360.0 / scenario.attitude["sdot_deg_s"]
    length = scenario.scans_per_set * period
    set_key = 0
    for k_window, (h0, h1) in enumerate(scenario.windows_h):
        starts = np.arange(h0 * 3600.0, h1 * 3600.0 - length + 1e-9, scenario.set_interval_s)
        for t0 in starts:
            t1 = t0 + length
            set_key += 1
            params = dict(xi1_deg=float(scenario.attitude["xi1_deg"]), xi2_deg=float(scenario.attitude["xi2_deg"]),
                          s0_deg=float(rng.uniform(0.0, 360.0)), sdot_deg_s=float(scenario.attitude["sdot_deg_s"]),
                          sddot_deg_s2=0.0, sdddot_deg_s3=0.0, **scenario.slit)
            att_true[set_key] = params
            att_given[set_key] = perturbed_attitude(params, scenario.attitude_sigma, rng)
            mid = 0.5 * (t0 + t1)
            tau_mid = float(tdb_seconds_after(epoch, time_from_utc(epoch_iso, mid)))
            d = np.asarray(interpolate_state(traj_p, tau_mid))[:3] - np.asarray(interpolate_state(traj, tau_mid))[:3]
            tr = sensor.predict_transits(params, (d / np.linalg.norm(d))[None, :], t0, t1)
            if tr["t"].size == 0:
                continue
            tau = tdb_seconds_after(epoch, time_from_utc(epoch_iso, tr["t"]))
            att = np.tile([params[k] for k in M.ATTITUDE_KEYS], (tr["t"].size, 1))
            t_c, _, hdot = M.probe_transit_and_partials(traj, traj_p, att, tr["t"], tau, tr["slit"] - 1,
                                                        speed_km_s, np.radians(ra), np.radians(dec))
            t_c = np.asarray(t_c)
            keep = rng.random(t_c.size) < np.asarray(scenario.detect_probability)[tr["slit"] - 1]
            keep &= (t_c >= t0) & (t_c <= t1)
            t_true = t_c[keep]
            tau_true = tdb_seconds_after(epoch, time_from_utc(epoch_iso, t_true))
            dist = np.linalg.norm(np.asarray(_positions(traj_p, tau_true)) - np.asarray(_positions(traj, tau_true)),
                                  axis=1)
            rows["t_true"].append(t_true)
            rows["t"].append(t_true + _noise(rng, scenario, t_true.size))
            rows["slit"].append(tr["slit"][keep])
            rows["set"].append(np.full(t_true.size, set_key))
            rows["width"].append(2.0 * np.sin(zeta) / np.abs(np.asarray(hdot)[keep]))
            rows["dist"].append(np.asarray(dist, dtype=float))
            rows["window"].append(np.full(t_true.size, k_window))
    cat = lambda k, dt=float: (np.concatenate(rows[k]).astype(dt) if rows[k] else np.zeros(0, dt))  # noqa: E731
    t = cat("t")
    return ProbeSimulation(
        scenario=scenario, ejection_utc=epoch_iso, t=t, t_true=cat("t_true"),
        tau_s=np.asarray(tdb_seconds_after(epoch, time_from_utc(epoch_iso, t)), dtype=float).reshape(-1),
        slit=cat("slit", np.int64), set_key=cat("set", np.int64), attitude_true=att_true, attitude_given=att_given,
        zeta_rad=np.full(t.size, zeta), width_s=cat("width"), distance_km=cat("dist"), window=cat("window", np.int64),
        truth_state=np.asarray(x1, dtype=float), probe_state=np.asarray(x2, dtype=float), ejection_ra_deg=ra,
        ejection_dec_deg=dec, speed_km_s=speed_km_s, truth_trajectory=traj, probe_trajectory=traj_p, force_model=fm)


