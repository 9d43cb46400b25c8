"""Explorer XI's orientation record, simulated (Moore 1960, seed 000).

"The Orientation Data": two photoelectric sensors look along the telescope
axis; the record holds, per rotation, a positive spike when the Sun crosses
the sun sensor's 120 x 10 deg fan (amplitude "(roughly) proportional to the
cosine of the angle to the sun", calibration drifting with time) and a
negative pulse while the earth sensor's 10 deg field sees the illuminated
Earth, "whose beginning and end mark the crossings of the earth's
(illuminated) horizons" -- or of the terminator, "a distinction of unknown
difficulty". Moore's data items (Fig. 3) are exactly what this writes:
times of the two horizon crossings (``earth_in``, ``earth_out``), time of
solar transit and its amplitude (``sun``).

The geometry is not re-derived here: spikes and edges come from
:meth:`spintrack.models.sensors.sun_sensor.SunSensor.predict_transits` and
:meth:`spintrack.models.sensors.earth_sensor.EarthSensor.predict_transits` (which
decides when the field sees sunlit Earth and whether an edge is a horizon
or a terminator), the attitude from :class:`spintrack.models.attitude_explorer.ExplorerSpin`,
the orbit from :func:`spintrack.models.explorer_orbit.position_km` (Appendix I
mean elements with J2 rates) and the Sun from DE421 (skyfield, offline),
seen from the spacecraft at the middle of each data set (it moves 0.04
deg/hour, << the 0.12 deg of a 2 ms timing error at 60 deg/s).

Noise (drawn from one ``numpy.random.default_rng(seed)``, so a scenario and
a seed give the same record bit for bit):

* Gaussian timing noise: ``sun_sigma_ms`` on spikes, ``earth_sigma_ms`` on
  horizon edges, ``terminator_sigma_ms`` on terminator edges (the twilight
  zone makes the lit/dark boundary soft, so its edges scatter more);
* amplitude: ``amplitude * (1 + amplitude_sigma * N(0, 1))`` (a fraction of
  the spike), about the calibration curve of the truth
  (``sun_gain``, ``sun_gain_drift_per_day``, ``sun_cal_exponent``);
* dropouts: each spike, and each earth pulse (both its edges together), is
  lost with ``dropout_probability``; a pulse whose noisy trailing edge
  comes before its leading edge (a grazing pulse shorter than the noise)
  is not recorded either;
* sensor resolution: earth pulses and gaps shorter than ``min_pulse_ms``
  are not resolved, and edges the earth-sensor model returns out of in/out
  alternation (deep twilight) are dropped (:func:`clean_edges`).

The orbit is evaluated once for all sets and interpolated per set
(:func:`orbit_interpolators`, error ~4e-10 km).

Data sets: ``n_sets`` records of ``rotations_per_set`` rotations, one every
``set_interval_s`` seconds (start to start), the first at the epoch.

>>> sc = ExplorerScenario(name="x", description="", epoch="1961-05-01T00:00:00Z", orbit=Orbit.nominal(),
...                       ra_deg=120.0, dec_deg=30.0, n_sets=2, set_interval_s=600.0)
>>> sc.spin_period_s(), sc.set_windows()
(6.0, [(0.0, 60.0), (600.0, 660.0)])
>>> round(sc.params()["sdot_deg_s"], 6), sc.params()["sun_gain_drift_per_day"]
(60.0, -0.02)
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params, precession_rate_deg_day
from spintrack.models.explorer_orbit import EARTH_RADIUS_KM, Orbit, position_km
from spintrack.models.sensors.earth_sensor import HORIZON, TERMINATOR, EarthSensor
from spintrack.models.sensors.sun_sensor import SunSensor

EVENT_SUN = "Sun"
EVENT_HORIZON = "Earth horizon"
EVENT_TERMINATOR = "Earth terminator"
EVENT_OF_CHANNEL = {HORIZON: EVENT_HORIZON, TERMINATOR: EVENT_TERMINATOR}
ATTITUDE_TERMS = ("nutation_deg", "nutation_phase_deg", "nutation_rate_deg_s",
                  "roll_deg", "roll_amplitude_deg", "roll_rate_deg_s", "roll_phase_deg")


@dataclass(frozen=True)
class ExplorerScenario:
    """A simulated Explorer XI record: truth attitude, orbit, sensors, noise, data sets.

    Attitude: the angular momentum at (``ra_deg``, ``dec_deg``) (ICRF) at the
    epoch, moving ``precession_deg_day`` on the sky in the direction
    ``precession_direction_deg`` (0 = increasing xi1), flat spin at
    ``spin_rpm`` with spin angle ``s0_deg`` at the epoch; optional nutation and
    roll terms as in :class:`spintrack.models.attitude_explorer.ExplorerSpin`.
    """

    name: str
    description: str
    epoch: str                                  # UTC ISO 8601 (tape epoch, t = 0)
    orbit: Orbit
    ra_deg: float
    dec_deg: float
    config: str = "sensors/explorer11.toml"     # matching configuration (data/)
    kind = "explorer"                           # scenario discriminator (not a field)
    # data sets
    n_sets: int = 48
    rotations_per_set: int = 10
    set_interval_s: float = 1800.0
    # attitude truth
    precession_deg_day: float = 1.0
    precession_direction_deg: float = 0.0
    spin_rpm: float = 10.0
    s0_deg: float = 0.0
    nutation_deg: float = 0.0
    nutation_phase_deg: float = 0.0
    nutation_rate_deg_s: float = 0.0
    roll_deg: float = 0.0
    roll_amplitude_deg: float = 0.0
    roll_rate_deg_s: float = 0.0
    roll_phase_deg: float = 0.0
    # sensor geometry (truth)
    sun_fan_length_deg: float = 120.0
    sun_fan_width_deg: float = 10.0
    earth_field_radius_deg: float = 5.0
    # sun-sensor calibration truth (spintrack.models.sensors.sun_sensor)
    sun_gain: float = 1.0
    sun_gain_drift_per_day: float = -0.02
    sun_cal_exponent: float = 1.0
    # noise
    sun_sigma_ms: float = 2.0
    earth_sigma_ms: float = 5.0
    terminator_sigma_ms: float = 15.0
    amplitude_sigma: float = 0.03
    dropout_probability: float = 0.0
    min_pulse_ms: float = 20.0                  # shorter earth pulses / gaps are not resolved

    def spin_period_s(self) -> float:
        return 60.0 / float(self.spin_rpm)

    def set_windows(self) -> list[tuple[float, float]]:
        """(start_s, end_s) of each data set."""
        length = self.rotations_per_set * self.spin_period_s()
        starts = np.arange(self.n_sets) * float(self.set_interval_s)
        return [(float(s), float(s + length)) for s in starts]

    def params(self) -> dict:
        """Every truth parameter: ExplorerSpin's, the calibration's and the earth field radius."""
        extra = {k: float(getattr(self, k)) for k in ATTITUDE_TERMS}
        p = explorer_params(self.ra_deg, self.dec_deg, precession_deg_day=self.precession_deg_day,
                            precession_direction_deg=self.precession_direction_deg, spin_rpm=self.spin_rpm,
                            s0_deg=self.s0_deg, **extra)
        p.update(sun_gain=float(self.sun_gain), sun_gain_drift_per_day=float(self.sun_gain_drift_per_day),
                 sun_cal_exponent=float(self.sun_cal_exponent),
                 earth_field_radius_deg=float(self.earth_field_radius_deg))
        return {k: float(v) for k, v in p.items()}

    def sun_sensor(self) -> SunSensor:
        return SunSensor(fan_length_deg=self.sun_fan_length_deg, fan_width_deg=self.sun_fan_width_deg,
                         amplitude_sigma_frac=self.amplitude_sigma, time_sigma_s=self.sun_sigma_ms * 1e-3)

    def earth_sensor(self) -> EarthSensor:
        return EarthSensor(field_radius_deg=self.earth_field_radius_deg, edge_sigma_s=self.earth_sigma_ms * 1e-3)


@dataclass
class ExplorerSimulation:
    """A simulated record (columns of spintrack-tape/1) and its truth, row by row."""

    epoch: str
    set_id: np.ndarray
    t: np.ndarray
    kind: np.ndarray              # "sun", "earth_in", "earth_out"
    width: np.ndarray             # NaN: no width on this record
    amplitude: np.ndarray         # sun spikes; NaN for earth edges
    source: list                  # per row: "Sun", "Earth horizon" or "Earth terminator"
    t_true: np.ndarray            # per row: noise-free event time
    amplitude_true: np.ndarray    # per row: noise-free amplitude (NaN for earth edges)
    cos_angle: np.ndarray         # per row: cos(angle telescope-Sun) at the spike (NaN for earth edges)
    truth: dict                   # spintrack-truth/1 body without the rows
    events: dict = field(default_factory=dict)   # every predicted event, recorded or not

    def __len__(self) -> int:
        return len(self.t)

    def truth_document(self) -> dict:
        """The spintrack-truth/1 document: the truth plus one entry per tape row."""
        doc = dict(self.truth)
        doc["rows"] = [{"source": s, "slit": None, "t_true": float(t),
                        "amplitude_true": (None if a != a else float(a)),
                        "cos_angle": (None if c != c else float(c))}
                       for s, t, a, c in zip(self.source, self.t_true, self.amplitude_true, self.cos_angle)]
        return doc


def sun_direction(epoch: str, t_s: float, orbit: Orbit) -> np.ndarray:
    """(3,) apparent Sun unit vector (GCRS) from the spacecraft at ``t_s`` (DE421)."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    pos = position_km(orbit, np.array([float(t_s)]))
    unit, _ = eph.apparent_body("sun", time_from_utc(epoch, np.array([float(t_s)])), pos)
    return np.asarray(unit, dtype=float)[0]


def _elevation_deg(position_km_, sun_unit) -> np.ndarray:
    """Sun's elevation (deg) at the sub-spacecraft point: 90 - angle(position, Sun)."""
    r = np.atleast_2d(np.asarray(position_km_, dtype=float))
    c = (r @ np.asarray(sun_unit, dtype=float)) / np.linalg.norm(r, axis=-1)
    return 90.0 - np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def sun_elevation_of_subpoint_deg(orbit: Orbit, t_s, sun_unit) -> np.ndarray:
    """Sun's elevation (deg) at the sub-spacecraft point at times ``t_s``."""
    return _elevation_deg(position_km(orbit, np.atleast_1d(np.asarray(t_s, dtype=float))), sun_unit)


def orbit_interpolators(orbit: Orbit, windows, step_s: float = 2.0, extra_times=()):
    """Per data set, ``earth_vectors(t) -> (N, 3)`` (Earth radii) for the earth sensor.

    The orbit is sampled every ``step_s`` over each set (one
    :func:`spintrack.models.explorer_orbit.position_km` call for all sets and for
    ``extra_times``) and interpolated by a cubic spline: its error, about
    h^4 |r^(4)| / 384 with |r^(4)| ~ n^4 a ~ 1e-8 km/s^4, is ~4e-10 km, while
    it spares the mean elements inside every Newton pass of the edge solver.
    Returns ``(interpolators, positions_km at extra_times)``.
    """
    from scipy.interpolate import CubicSpline

    grids = [np.arange(t0 - 3 * step_s, t1 + 3.5 * step_s, step_s) for t0, t1 in windows]
    extra = np.atleast_1d(np.asarray(extra_times, dtype=float))
    if not grids and not extra.size:
        return [], np.zeros((0, 3))
    pos = np.atleast_2d(position_km(orbit, np.concatenate(grids + [extra])))
    vectors = -pos / EARTH_RADIUS_KM
    out, k = [], 0
    for g in grids:
        spline = CubicSpline(g, vectors[k:k + g.size], axis=0)
        k += g.size
        out.append(lambda t, s=spline: s(np.atleast_1d(np.asarray(t, dtype=float))))
    return out, pos[k:]


def clean_edges(t_true, kind, t_start: float, t_end: float, min_pulse_s: float):
    """Keep-mask of the earth sensor's edges (time-ordered), as the sensor records them.

    Edges must alternate in/out: in deep twilight, where the terminator
    constraint is a maximum over the field circle, the model can return two
    edges converged on one root or out of order; those are dropped. Gaps
    shorter than ``min_pulse_s`` are bridged and pulses shorter than it are
    not recorded (a field grazing a thin lit crescent is not saturated).
    Returns ``(keep, n_removed)``.
    """
    n = len(t_true)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep, 0
    intervals = []                      # [in edge or None (on at the start), out edge or None (on at the end)]
    on = kind[0] == "earth_out"
    start = None
    for i in range(n):
        if kind[i] == "earth_in" and not on:
            start, on = i, True
        elif kind[i] == "earth_out" and on:
            intervals.append([start, i])
            on = False
    if on:
        intervals.append([start, None])
    merged = []
    for iv in intervals:
        if (merged and merged[-1][1] is not None and iv[0] is not None
                and t_true[iv[0]] - t_true[merged[-1][1]] < min_pulse_s):
            merged[-1][1] = iv[1]
        else:
            merged.append(iv)
    for a, b in merged:
        t_a = t_start if a is None else t_true[a]
        t_b = t_end if b is None else t_true[b]
        if a is not None and b is not None and t_b - t_a < min_pulse_s:
            continue
        for i in (a, b):
            if i is not None:
                keep[i] = True
    return keep, int(n - keep.sum())


def simulate_explorer(scenario: ExplorerScenario, seed: int, progress=None) -> ExplorerSimulation:
    """Simulate the scenario's record with ``numpy.random.default_rng(seed)``.

    ``progress`` is an optional callable ``progress(done_sets, total_sets)``.
    """
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    params = scenario.params()
    sun_sensor, earth_sensor = scenario.sun_sensor(), scenario.earth_sensor()
    orbit = scenario.orbit
    sigma_s = {EVENT_SUN: scenario.sun_sigma_ms * 1e-3, EVENT_HORIZON: scenario.earth_sigma_ms * 1e-3,
               EVENT_TERMINATOR: scenario.terminator_sigma_ms * 1e-3}
    windows = scenario.set_windows()
    mids = np.array([0.5 * (a + b) for a, b in windows])
    earth_vectors_of_set, pos_mid = orbit_interpolators(orbit, windows, extra_times=mids)
    if windows:
        suns, _ = eph.apparent_body("sun", time_from_utc(scenario.epoch, mids), pos_mid)
        suns = np.atleast_2d(np.asarray(suns, dtype=float))
    cols = {k: [] for k in ("set", "t", "kind", "amplitude", "source", "t_true", "amplitude_true", "cos_angle")}
    events = {k: [] for k in ("set", "t", "kind", "source", "recorded")}
    set_info = []
    counts = {"dropped": 0, "inverted_pulses": 0, "unresolved_edges": 0, "twilight_edges_removed": 0}

    for index, (t0, t1) in enumerate(windows):
        set_number = index + 1
        sun = suns[index]
        spikes = sun_sensor.predict_transits(params, [sun], t0, t1)
        edges = earth_sensor.predict_transits(params, earth_vectors_of_set[index], t0, t1, sun_unit=sun)
        counts["unresolved_edges"] += int(edges.get("unresolved", 0))
        valid, removed = clean_edges(edges["t"], np.asarray(edges["kind"]), t0, t1, scenario.min_pulse_ms * 1e-3)
        counts["twilight_edges_removed"] += removed

        # sun spikes: timing and amplitude noise, dropouts
        n_sun = spikes["t"].size
        t_sun = spikes["t"] + rng.normal(0.0, sigma_s[EVENT_SUN], n_sun)
        amp_sun = spikes["amplitude"] * (1.0 + scenario.amplitude_sigma * rng.standard_normal(n_sun))
        keep_sun = rng.random(n_sun) >= scenario.dropout_probability

        # earth edges: sigma by channel; a pulse (both its edges) drops out together
        e_t = edges["t"][valid]
        e_kind = np.asarray(edges["kind"])[valid].astype(str)
        e_source = np.array([EVENT_OF_CHANNEL[int(c)] for c in edges["channel"][valid]], dtype=object)
        n_e = e_t.size
        e_sigma = np.array([sigma_s[s] for s in e_source], dtype=float)
        t_edge = e_t + e_sigma * rng.standard_normal(n_e)
        label = np.arange(n_e)
        for i in range(n_e - 1):
            if e_kind[i] == "earth_in" and e_kind[i + 1] == "earth_out":
                label[i + 1] = label[i]
        lost = (rng.random(n_e) < scenario.dropout_probability)[label]   # the pulse's first edge decides
        keep_e = ~lost
        for i in range(n_e - 1):
            if label[i + 1] == label[i] and keep_e[i] and t_edge[i + 1] <= t_edge[i]:
                keep_e[i] = keep_e[i + 1] = False
                counts["inverted_pulses"] += 1
        counts["dropped"] += int((~keep_sun).sum()) + int(lost.sum())

        t_all = np.concatenate([t_sun[keep_sun], t_edge[keep_e]])
        order = np.argsort(t_all, kind="stable")
        n_keep = int(keep_sun.sum())
        kinds = np.array(["sun"] * n_keep + list(e_kind[keep_e]), dtype=object)
        sources = [EVENT_SUN] * n_keep + list(e_source[keep_e])
        nan_e = np.full(int(keep_e.sum()), np.nan)
        cols["set"].append(np.full(t_all.size, set_number, dtype=np.int64))
        cols["t"].append(t_all[order])
        cols["kind"].append(kinds[order])
        cols["amplitude"].append(np.concatenate([amp_sun[keep_sun], nan_e])[order])
        cols["source"].extend(sources[i] for i in order)
        cols["t_true"].append(np.concatenate([spikes["t"][keep_sun], e_t[keep_e]])[order])
        cols["amplitude_true"].append(np.concatenate([spikes["amplitude"][keep_sun], nan_e])[order])
        cols["cos_angle"].append(np.concatenate([spikes["cos_angle"][keep_sun], nan_e])[order])

        events["set"].append(np.full(n_sun + n_e, set_number, dtype=np.int64))
        events["t"].append(np.concatenate([spikes["t"], e_t]))
        events["kind"].append(np.array(["sun"] * n_sun + list(e_kind), dtype=object))
        events["source"].append(np.array([EVENT_SUN] * n_sun + list(e_source), dtype=object))
        events["recorded"].append(np.concatenate([keep_sun, keep_e]))

        set_info.append({"set": set_number, "start_s": t0, "end_s": t1, "sun_unit": [float(x) for x in sun],
                         "height_km": float(np.linalg.norm(pos_mid[index])) - EARTH_RADIUS_KM,
                         "subpoint_sun_elevation_deg": float(_elevation_deg(pos_mid[index], sun)[0]),
                         "sun_spikes": n_keep, "earth_edges": int(keep_e.sum())})
        if progress is not None:
            progress(set_number, len(windows))

    def cat(key, dtype=None):
        parts = cols[key]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype or float)

    truth = _truth(scenario, params, seed, set_info, counts)
    kind = np.concatenate(cols["kind"]).astype(str) if cols["kind"] else np.zeros(0, dtype=str)
    return ExplorerSimulation(
        epoch=scenario.epoch, set_id=cat("set", np.int64), t=cat("t", float), kind=kind,
        width=np.full(kind.size, np.nan), amplitude=cat("amplitude", float), source=cols["source"],
        t_true=cat("t_true", float), amplitude_true=cat("amplitude_true", float), cos_angle=cat("cos_angle", float),
        truth=truth, events={k: np.concatenate(v) for k, v in events.items()} if windows else {})


def _truth(scenario: ExplorerScenario, params: dict, seed: int, set_info: list, counts: dict) -> dict:
    from spintrack.models.frames import axis_to_ra_dec

    parameters = dict(params)
    ra, dec = axis_to_ra_dec(ExplorerSpin.spin_axis(params))
    parameters["ra_deg"], parameters["dec_deg"] = float(ra), float(dec)
    parameters["s0_deg"] = parameters["s0_deg"] % 360.0
    orbit = {k: (bool(v) if isinstance(v, bool) else float(v)) for k, v in asdict(scenario.orbit).items()}
    orbit["period_s"] = float(scenario.orbit.period_s)
    return {
        "format": "spintrack-truth/1",
        "scenario": scenario.name,
        "epoch": scenario.epoch,
        "frame": "ICRF",
        "model": ExplorerSpin.name,
        "sensor": "sun-earth",
        "parameters": parameters,
        "precession_deg_day": float(precession_rate_deg_day(params)),
        "precession_direction_deg": float(scenario.precession_direction_deg),
        "spin_rpm": float(scenario.spin_rpm),
        "spin_period_s": scenario.spin_period_s(),
        "orbit": orbit,
        "sensor_geometry": {"sun_fan_length_deg": scenario.sun_fan_length_deg,
                            "sun_fan_width_deg": scenario.sun_fan_width_deg,
                            "earth_field_radius_deg": scenario.earth_field_radius_deg},
        "noise": {"sun_sigma_ms": scenario.sun_sigma_ms, "earth_sigma_ms": scenario.earth_sigma_ms,
                  "terminator_sigma_ms": scenario.terminator_sigma_ms, "amplitude_sigma": scenario.amplitude_sigma,
                  "dropout_probability": scenario.dropout_probability,
                  "min_pulse_ms": scenario.min_pulse_ms},
        "noise_rate_hz": 0.0,
        "seed": int(seed),
        "counts": dict(counts),
        "sets": set_info,
    }
