"""A realistic SCNS pass from the real sky (seed 001, Chapters 1-3, App. B).

What a tape of the ATS-III star scanner holds, made from the truth:

* every catalog star, planet and the Moon inside the 30 deg field crosses
  the three slits once per scan (Newton to << 1 ns on the transit
  constraint of :mod:`spintrack.models.sensors.slit_scanner`);
* each crossing is detected with a probability falling with its instrument
  magnitude plus the vignetting penalty at its off-axis angle
  (:class:`DetectionModel`; outer slits cross farther from the axis, so they
  are detected less often, Chapter 2 Figure 2-2);
* Gaussian timing noise (30 us default), pulse widths from the rotational
  slit width (211 us at 600 deg/s, Chapter 2 footnote 6);
* Poisson noise pulses (0-400 per second, Appendix B), one sun-sensor pulse
  per scan, a sun-blanked azimuth sector in daylight (180-200 deg, Chapter
  2), the Moon's egress from each slit's trailing edge and the +-25 deg of
  scan it obliterates when in the field (Chapter 4 I.B, item 3);
* data sets of about 25 scans separated by write gaps (Table 3-II: GAP 1.2 s,
  TGAP 1.26 s).

Everything is drawn from one ``numpy.random.Generator`` seeded by the
caller: the same scenario and seed give the same tape, bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spintrack.models.attitude import FixedAxis, fixed_axis_in_frame
from spintrack.models.frames import H_matrix
from spintrack.models.sensors.slit_scanner import SlitScanner

MOON_GLARE_MARGIN_DEG = 5.0   # Moon light off the sunshield just before it enters the field (Chapter 2 B)
PLANET_COLOUR_B_V = {"venus": 0.82, "mars": 1.36, "jupiter": 0.87, "mercury": 0.93, "saturn": 1.04}
BODY_NAMES = {"venus": "Venus", "mars": "Mars", "jupiter": "Jupiter", "mercury": "Mercury",
              "saturn": "Saturn", "moon": "Moon", "sun": "Sun"}


@dataclass(frozen=True)
class DetectionModel:
    """Probability that a slit crossing gives a pulse above threshold.

    ``p = L(m50, width) + (1 - L(m50, width)) * a L(m_tail, w_tail)`` with
    ``L(m0, w) = 1 / (1 + exp((m_eff - m0) / w))`` and the effective magnitude
    ``m_eff = m_instrument + k * off_axis^2``. The sharp term is calibrated so
    that exactly the eight stars of Figure 2-3 are regularly detected on Day
    269 (triplets in >= 25 % of scans); the tail gives the occasional
    detections of fainter stars (Appendix B: to visual 3.8 at gain 6). The vignetting
    coefficient k = 0.009 mag/deg^2 fits Table 2-I: Antares (instrument 1.54
    on axis) seen at 1.56 in the centre slit and 1.72 in the outer slits,
    Fomalhaut (1.21) at 1.39 and 1.60, Dschubba (2.26) at 2.30 and 2.41, at
    the off-axis angles of their crossings (about 1.5, 4 and 6 deg).
    """

    m50_mag: float = 2.6
    width_mag: float = 0.08
    vignetting_mag_per_deg2: float = 0.009
    tail_amplitude: float = 0.2
    tail_m50_mag: float = 3.3
    tail_width_mag: float = 0.3

    def effective_magnitude(self, instrument_mag, off_axis_deg):
        return np.asarray(instrument_mag) + self.vignetting_mag_per_deg2 * np.asarray(off_axis_deg) ** 2

    def probability(self, instrument_mag, off_axis_deg):
        """A sharp threshold (the regularly detected stars) plus a soft tail
        of occasional detections of fainter stars (to V ~ 3.8, Chapter 2 I.A)."""
        m = self.effective_magnitude(instrument_mag, off_axis_deg)
        sharp = 1.0 / (1.0 + np.exp((m - self.m50_mag) / self.width_mag))
        tail = self.tail_amplitude / (1.0 + np.exp((m - self.tail_m50_mag) / self.tail_width_mag))
        return sharp + (1.0 - sharp) * tail


@dataclass(frozen=True)
class Scenario:
    """A named pass: truth attitude, instrument, sky conditions, data sets."""

    name: str
    description: str
    epoch: str                                  # UTC ISO 8601 (tape epoch)
    attitude: dict                              # fixed-axis + slit parameters
    attitude_frame: str = "mean-of-date"        # frame of ``attitude``
    config: str = "sensors/ats3-scns.toml"      # matching configuration (data/)
    sensor: SlitScanner = field(default_factory=SlitScanner)
    n_sets: int = 8
    scans_per_set: int = 25
    write_gap_s: float = 1.26
    transit_sigma_us: float = 30.0
    noise_rate_hz: float = 20.0
    detection: DetectionModel = field(default_factory=DetectionModel)
    magnitude_limit: float = 4.0
    spacecraft_longitude_deg: float = -47.0
    sun_pulses: bool = True
    sun_sensor_azimuth_deg: float = 0.0
    sun_blank_halfwidth_deg: float = 0.0
    sun_sigma_us: float = 100.0                 # sun-sensor reference jitter: a coarse azimuth check
    moon: bool = True
    moon_blank_halfwidth_deg: float = 25.0
    moon_sigma_us: float = 5.0
    planets: tuple = ("venus", "mars", "jupiter", "mercury", "saturn")
    timing_bias_us: tuple = ()                  # ((source, slit, shift_us), ...)
    pulse_width_scatter: float = 0.05
    noise_width_median_us: float = 180.0

    def spin_period_s(self) -> float:
        return 360.0 / float(self.attitude["sdot_deg_s"])


@dataclass
class Simulation:
    """A simulated tape (columns of spintrack-tape/1) and its truth."""

    epoch: str
    set_id: np.ndarray
    t: np.ndarray
    kind: np.ndarray
    width: np.ndarray
    amplitude: np.ndarray
    source: list            # per row: "HIP n", "Moon", "Venus", "Sun" or None (noise)
    slit: np.ndarray        # per row: 1..3, 0 for none
    t_true: np.ndarray      # per row: noise-free event time (NaN for noise)
    truth: dict             # spintrack-truth/1 body without the rows
    transits: dict = field(default_factory=dict)   # every crossing, detected or not
    blend: list = field(default_factory=list)      # per row: the merged sources (brightest first) of a blend, or None

    def __len__(self) -> int:
        return len(self.t)


def set_windows(scenario: Scenario):
    """(start_s, end_s) of each data set: ``scans_per_set`` spin periods, then a write gap."""
    period = scenario.spin_period_s()
    length = scenario.scans_per_set * period
    starts = np.arange(scenario.n_sets) * (length + scenario.write_gap_s)
    return [(float(s), float(s + length)) for s in starts]


def truth_parameters_icrf(scenario: Scenario, epoch_time=None) -> dict:
    """The scenario's attitude re-expressed in the ICRF (formats.md default)."""
    if scenario.attitude_frame == "ICRF":
        return dict(scenario.attitude)
    from spintrack.models.ephemeris import mean_of_date_rotation
    from spintrack.models.timescales import time_from_utc

    epoch_time = epoch_time if epoch_time is not None else time_from_utc(scenario.epoch)
    P = np.asarray(mean_of_date_rotation(epoch_time))  # ICRS -> mean of date
    # Scenario params act on mean-of-date components; ICRS components are P^T v_mod.
    return fixed_axis_in_frame(scenario.attitude, P.T)


def _spin_frame_azimuth_deg(params, directions):
    H = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
    u = np.atleast_2d(directions) @ H.T
    return np.degrees(np.arctan2(u[:, 1], u[:, 0]))


def _wrap180(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def simulate(scenario: Scenario, seed: int, progress=None) -> Simulation:
    """Simulate the scenario's pass with ``numpy.random.default_rng(seed)``.

    ``progress`` is an optional callable ``progress(done_sets, total_sets)``.
    """
    # Long because: one seeded generator is drawn in a fixed order through the whole pass (attitude, sets,
    # stars, noise, widths); the seeds' tapes are reproduced bit for bit only while that order is kept.
    from spintrack.models import catalog as catalog_mod
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    sensor = scenario.sensor
    epoch_time = time_from_utc(scenario.epoch)
    params = truth_parameters_icrf(scenario, epoch_time)
    axis = FixedAxis.spin_axis(params)
    stars = catalog_mod.load_bright_stars(scenario.magnitude_limit)
    centre_zenith = sensor.field_centre_zenith_deg(float(params["sigma_deg"]))
    radius = sensor.field_halfwidth_deg + 2.0
    icrs = stars.directions_icrs(float(epoch_time.tt))
    zenith = np.degrees(np.arccos(np.clip(icrs @ axis, -1, 1)))
    in_band = np.abs(zenith - centre_zenith) <= radius
    band = stars.select(in_band)
    band_sky = catalog_mod.to_skyfield_stars(band)
    bias = {(src, int(sl)): float(us) * 1e-6 for src, sl, us in scenario.timing_bias_us}

    windows = set_windows(scenario)
    columns = {k: [] for k in ("set", "t", "kind", "width", "amplitude", "source", "slit", "t_true")}
    all_transits = {k: [] for k in ("set", "t", "source", "slit", "off_axis_deg", "p_detect", "detected")}
    n_stars = len(band)
    star_names = band.names()

    for set_number, (t0, t1) in enumerate(windows, start=1):
        mid = 0.5 * (t0 + t1)
        t_mid = time_from_utc(scenario.epoch, np.array([mid]))
        sc_pos, sc_vel = eph.spacecraft_geostationary(t_mid, scenario.spacecraft_longitude_deg)
        star_dirs = eph.apparent_star_directions(band_sky, time_from_utc(scenario.epoch, mid),
                                                 sc_pos[0], sc_vel[0])
        names = list(star_names)
        mags = list(band.instrument_mag)
        dirs = [np.atleast_2d(star_dirs)]
        for planet in scenario.planets:
            unit, dist = eph.apparent_body(planet, t_mid, sc_pos, sc_vel)
            vmag = float(np.ravel(eph.planet_magnitude(planet, t_mid, sc_pos))[0])
            names.append(BODY_NAMES[planet])
            mags.append(float(catalog_mod.instrument_magnitude(np.array([vmag]), np.array([PLANET_COLOUR_B_V[planet]]))[0]))
            dirs.append(np.atleast_2d(unit)[:1])
        directions = np.concatenate(dirs, axis=0)
        mags = np.asarray(mags, dtype=float)
        sources_az = _spin_frame_azimuth_deg(params, directions)

        blank = np.zeros(len(names), dtype=bool)
        sun_unit, _ = eph.apparent_body("sun", t_mid, sc_pos, sc_vel)
        sun_az = _spin_frame_azimuth_deg(params, sun_unit[:1])[0]
        if scenario.sun_blank_halfwidth_deg > 0:
            blank |= np.abs(_wrap180(sources_az - sun_az)) < scenario.sun_blank_halfwidth_deg
        moon_unit, moon_dist = eph.apparent_body("moon", t_mid, sc_pos, sc_vel)
        moon_az = _spin_frame_azimuth_deg(params, moon_unit[:1])[0]
        moon_in_field = False
        if scenario.moon:
            # The Moon in (or within a few degrees of) the field floods the
            # detector over ~25 deg of scan either side (Chapter 4 I.B, item 3).
            _, moon_off, _ = sensor.crossing_azimuths_deg(params, moon_unit[:1])
            if np.nanmin(moon_off) <= sensor.field_halfwidth_deg + MOON_GLARE_MARGIN_DEG:
                blank |= np.abs(_wrap180(sources_az - moon_az)) < scenario.moon_blank_halfwidth_deg

        tr = sensor.predict_transits(params, directions, t0, t1)
        p_det = scenario.detection.probability(mags[tr["source"]], tr["off_axis_deg"])
        p_det = np.where(blank[tr["source"]], 0.0, p_det)
        detected = rng.random(p_det.shape) < p_det
        for key, value in (("set", np.full(tr["t"].shape, set_number)), ("t", tr["t"]), ("source", tr["source"]),
                           ("slit", tr["slit"]), ("off_axis_deg", tr["off_axis_deg"]), ("p_detect", p_det),
                           ("detected", detected)):
            all_transits[key].append(value)

        # detected point-source pulses
        idx = np.nonzero(detected)[0]
        t_true = tr["t"][idx]
        shift = np.array([bias.get((names[s], int(sl)), 0.0) for s, sl in zip(tr["source"][idx], tr["slit"][idx])])
        t_meas = t_true + shift + rng.normal(0.0, scenario.transit_sigma_us * 1e-6, idx.size)
        m_eff = scenario.detection.effective_magnitude(mags[tr["source"][idx]], tr["off_axis_deg"][idx])
        brightness = np.clip(1.0 + 0.12 * (scenario.detection.m50_mag - m_eff), 0.6, 2.0)
        width = tr["width_s"][idx] * brightness * (1.0 + scenario.pulse_width_scatter * rng.standard_normal(idx.size))
        pulses = {"t": t_meas, "width": np.abs(width), "source": [names[s] for s in tr["source"][idx]],
                  "slit": tr["slit"][idx], "t_true": t_true, "mag": m_eff, "blend": [None] * idx.size}
        pulses = _merge_blends(pulses, idx, tr, names, scenario.detection.effective_magnitude(
            mags[tr["source"]], tr["off_axis_deg"]), bias)

        # the Moon: trailing-edge egress (Chapter 2 E, eq. 1)
        if scenario.moon:
            moon_rows = _moon_pulses(scenario, params, set_number, t0, t1, rng)
            if moon_rows is not None:
                moon_in_field = True
                for key in ("t", "width", "t_true", "mag"):
                    pulses[key] = np.concatenate([pulses[key], moon_rows[key]])
                pulses["slit"] = np.concatenate([pulses["slit"], moon_rows["slit"]])
                pulses["source"] = pulses["source"] + ["Moon"] * len(moon_rows["t"])
                pulses["blend"] = pulses["blend"] + [None] * len(moon_rows["t"])

        pulses = _merge_conflicts(pulses)
        n_pulse = len(pulses["t"])
        # noise pulses (Appendix B), uniform in time
        n_noise = rng.poisson(scenario.noise_rate_hz * (t1 - t0))
        t_noise = np.sort(rng.uniform(t0, t1, n_noise))
        w_noise = scenario.noise_width_median_us * 1e-6 * np.exp(0.35 * rng.standard_normal(n_noise))

        # one sun-sensor pulse per scan (kind "sun")
        if scenario.sun_pulses:
            s_sun = sun_az - scenario.sun_sensor_azimuth_deg
            s_lo = float(FixedAxis.azimuth_deg(params, t0))
            s_hi = float(FixedAxis.azimuth_deg(params, t1))
            ks = np.arange(np.ceil((s_lo - s_sun) / 360.0), np.floor((s_hi - s_sun) / 360.0) + 1)
            from spintrack.models.sensors.slit_scanner import _invert_azimuth

            t_sun_true = _invert_azimuth(FixedAxis, params, s_sun + 360.0 * ks, t0, t1)
            t_sun_true = t_sun_true[(t_sun_true >= t0) & (t_sun_true <= t1)]
            t_sun = t_sun_true + rng.normal(0.0, scenario.sun_sigma_us * 1e-6, t_sun_true.size)
        else:
            t_sun = t_sun_true = np.zeros(0)

        t_all = np.concatenate([pulses["t"], t_noise, t_sun])
        order = np.argsort(t_all, kind="stable")
        kind = np.array(["pulse"] * (n_pulse + n_noise) + ["sun"] * len(t_sun))
        width_all = np.concatenate([pulses["width"], w_noise, np.full(len(t_sun), np.nan)])
        source_all = pulses["source"] + [None] * n_noise + ["Sun"] * len(t_sun)
        blend_all = pulses["blend"] + [None] * (n_noise + len(t_sun))
        slit_all = np.concatenate([pulses["slit"], np.zeros(n_noise + len(t_sun), dtype=int)])
        ttrue_all = np.concatenate([pulses["t_true"], np.full(n_noise, np.nan), t_sun_true])
        columns["set"].append(np.full(len(order), set_number))
        columns["t"].append(t_all[order])
        columns["kind"].append(kind[order])
        columns["width"].append(width_all[order])
        columns["amplitude"].append(np.full(len(order), np.nan))
        columns["source"].extend([source_all[i] for i in order])
        columns.setdefault("blend", []).extend([blend_all[i] for i in order])
        columns["slit"].append(slit_all[order])
        columns["t_true"].append(ttrue_all[order])
        columns.setdefault("moon_in_field", []).append(moon_in_field)
        if progress is not None:
            progress(set_number, len(windows))

    cat = lambda key, dtype=None: (np.concatenate(columns[key]).astype(dtype) if dtype else np.concatenate(columns[key]))  # noqa: E731
    transits = {k: np.concatenate(v) for k, v in all_transits.items()}
    truth = {
        "format": "spintrack-truth/1",
        "scenario": scenario.name,
        "epoch": scenario.epoch,
        "frame": "ICRF",
        "model": FixedAxis.name,
        "parameters": _with_ra_dec(params),
        "scenario_frame": scenario.attitude_frame,
        "parameters_scenario_frame": _with_ra_dec(dict(scenario.attitude)),
        "transit_sigma_us": scenario.transit_sigma_us,
        "moon_sigma_us": scenario.moon_sigma_us,
        "noise_rate_hz": scenario.noise_rate_hz,
        "spin_period_s": scenario.spin_period_s(),
        "seed": int(seed),
        "sets": [{"set": i + 1, "start_s": a, "end_s": b} for i, (a, b) in enumerate(windows)],
        "sources_in_field": sorted(set(star_names[i] for i in range(n_stars))),
        "source_index_names": list(names),
    }
    return Simulation(epoch=scenario.epoch, set_id=cat("set", np.int64), t=cat("t", float), kind=cat("kind"),
                      width=cat("width", float), amplitude=cat("amplitude", float), source=columns["source"],
                      slit=cat("slit", np.int64), t_true=cat("t_true", float), truth=truth, transits=transits,
                      blend=columns.get("blend", []))


def _with_ra_dec(params: dict) -> dict:
    from spintrack.models.frames import axis_to_ra_dec

    out = {k: float(v) for k, v in params.items()}
    ra, dec = axis_to_ra_dec(FixedAxis.spin_axis(params))
    out["ra_deg"], out["dec_deg"] = float(ra), float(dec)
    out["s0_deg"] = out["s0_deg"] % 360.0
    return out


def blend_groups(t_true, slit, source, width_s):
    """Group label per transit: transits of different sources on the same slit whose true times are closer
    than the mean of their pulse widths (``width_s``: the rotational slit width over the crossing rate) share a
    label, chained in time order (a pair within the width of a third joins it). Returns ``(label (N,), n)``."""
    t_true = np.asarray(t_true, dtype=float)
    n = t_true.size
    label = np.arange(n)
    if n < 2:
        return label, n
    order = np.lexsort((t_true, slit))
    ts, ss, src, ws = t_true[order], np.asarray(slit)[order], np.asarray(source)[order], np.asarray(width_s)[order]
    join = (ss[1:] == ss[:-1]) & (src[1:] != src[:-1]) & (ts[1:] - ts[:-1] < 0.5 * (ws[1:] + ws[:-1]))
    run = np.concatenate([[0], np.cumsum(~join)])
    label[order] = run
    return label, int(run[-1]) + 1


def _merge_blends(pulses: dict, idx, tr: dict, names: list, m_eff, bias: dict) -> dict:
    """Transits of different sources on the same slit closer than the pulse width (:func:`blend_groups` over
    every transit ``tr``, detected or not: the light of both is in the pulse) make ONE pulse when any of them is
    detected (``idx``, the detected transits, the rows of ``pulses``): at the flux-weighted mean (flux
    10^(-0.4 m_eff)) of the members' times (true time plus any timing ``bias``; the recorded time adds the
    brightest detected member's timing noise, the true time is the weighted mean of the true times), from the
    first member's leading edge to the last one's trailing edge (an undetected member: its nominal width), with
    the brightest member's source and the magnitude of the summed flux; ``blend`` lists the members, brightest
    first. Nothing is drawn from the generator here: a tape without blends is the same bit for bit."""
    label, n_groups = blend_groups(tr["t"], tr["slit"], tr["source"], tr["width_s"])
    if n_groups == label.size or idx.size == 0:
        return pulses
    size = np.bincount(label, minlength=n_groups)
    det_label = label[idx]
    if np.all(size[det_label] == 1):
        return pulses
    flux_all = 10.0 ** (-0.4 * np.asarray(m_eff, dtype=float))
    shift = np.array([bias.get((names[s], int(sl)), 0.0) for s, sl in zip(tr["source"], tr["slit"])])
    row_of = np.full(label.size, -1)
    row_of[idx] = np.arange(idx.size)
    noise = pulses["t"] - (pulses["t_true"] + shift[idx])
    out = {k: [] for k in pulses}
    done = set()
    for r in range(idx.size):
        g = int(det_label[r])
        if size[g] == 1:
            for k in pulses:
                out[k].append(pulses[k][r])
            continue
        if g in done:
            continue
        done.add(g)
        m = np.flatnonzero(label == g)
        m = m[np.argsort(-flux_all[m], kind="stable")]                 # brightest first
        w = flux_all[m] / flux_all[m].sum()
        det = row_of[m] >= 0
        b = int(row_of[m[det][0]])                                       # the brightest detected member
        out["t_true"].append(float(np.sum(w * tr["t"][m])))
        out["t"].append(float(np.sum(w * (tr["t"][m] + shift[m])) + noise[b]))
        wid = np.where(det, pulses["width"][np.maximum(row_of[m], 0)], tr["width_s"][m])
        out["width"].append(float(np.max(tr["t"][m] + 0.5 * wid) - np.min(tr["t"][m] - 0.5 * wid)))
        out["source"].append(names[int(tr["source"][m[0]])])
        out["slit"].append(int(tr["slit"][m[0]]))
        out["mag"].append(float(-2.5 * np.log10(flux_all[m].sum())))
        out["blend"].append(tuple(names[int(tr["source"][i])] for i in m))
    order = np.argsort(np.asarray(out["t"]), kind="stable")
    res = {}
    for k, v in out.items():
        res[k] = [v[i] for i in order] if isinstance(pulses[k], list) else np.asarray(v)[order].astype(
            np.asarray(pulses[k]).dtype)
    return res


def _merge_conflicts(pulses: dict) -> dict:
    """Two sources within one slit width give one pulse: keep the brighter
    (GENTIME flags such "transit time conflicts", Chapter 3 I.B)."""
    t = pulses["t"]
    if t.size < 2:
        return pulses
    order = np.argsort(t, kind="stable")
    keep = np.ones(t.size, dtype=bool)
    last = order[0]
    for i in order[1:]:
        if t[i] - t[last] < 0.5 * (pulses["width"][i] + pulses["width"][last]):
            if pulses["mag"][i] < pulses["mag"][last]:
                keep[last] = False
                last = i
            else:
                keep[i] = False
        else:
            last = i
    out = {k: (np.asarray(v)[keep] if not isinstance(v, list) else [x for x, k2 in zip(v, keep) if k2])
           for k, v in pulses.items()}
    return out


def _moon_pulses(scenario: Scenario, params, set_number, t0, t1, rng):
    """Trailing-edge egress pulses of the Moon, direction and radius updated
    at each transit (its apparent motion from GEO is ~1.6 deg/h)."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    sensor = scenario.sensor
    mid = np.array([0.5 * (t0 + t1)])
    tm = time_from_utc(scenario.epoch, mid)
    pos, vel = eph.spacecraft_geostationary(tm, scenario.spacecraft_longitude_deg)
    unit, dist = eph.apparent_body("moon", tm, pos, vel)
    radius_deg = eph.moon_apparent_radius_deg(dist)
    _, off_axis, visible = sensor.crossing_azimuths_deg(params, unit[:1])
    if not np.any(off_axis[0] <= sensor.field_halfwidth_deg + float(radius_deg[0])):
        return None
    offset = sensor.moon_egress_offset(params, radius_deg)
    tr = sensor.predict_transits(params, unit[:1], t0, t1, egress_offsets=offset)
    if tr["t"].size == 0:
        return None
    # refine: the Moon's direction at each predicted egress, then re-solve
    from spintrack.models.sensors.base import solve_events
    from spintrack.models.sensors.slit_scanner import slit_constraint

    for _ in range(2):
        times = time_from_utc(scenario.epoch, tr["t"])
        pos, vel = eph.spacecraft_geostationary(times, scenario.spacecraft_longitude_deg)
        unit_t, dist_t = eph.apparent_body("moon", times, pos, vel)
        off_t = sensor.moon_egress_offset(params, eph.moon_apparent_radius_deg(dist_t))
        t_new, _ = solve_events(slit_constraint(FixedAxis), params, tr["t"], unit_t, tr["slit"] - 1, -off_t)
        tr["t"] = t_new
    _, rate = sensor.constraint_and_rate(params, tr["t"], unit_t, tr["slit"], FixedAxis)
    width = 2.0 * off_t / np.abs(rate)
    # slit 1 is detected less regularly (Figure 4-5: 13 transits against 21 in
    # slits 2 and 3 over 26 scans)
    p = np.where(tr["slit"] == 1, 0.52, 0.85)
    keep = rng.random(p.shape) < p
    t_egress = tr["t"][keep] + rng.normal(0.0, scenario.moon_sigma_us * 1e-6, keep.sum())
    w = width[keep] * (1.0 + 0.03 * rng.standard_normal(keep.sum()))
    return {"t": t_egress - 0.5 * w, "width": w, "slit": tr["slit"][keep], "t_true": tr["t"][keep] - 0.5 * w,
            "mag": np.full(keep.sum(), -12.0)}
