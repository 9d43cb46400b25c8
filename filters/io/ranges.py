"""The valid range of every number a configuration or a scenario file sets (issue 16, item 1).

One table per kind of file, keyed by ``(section, key)``: :data:`CONFIG_RANGES` (configuration
TOML, :mod:`spintrack.filters.io.config`), :data:`SCENARIO_RANGES` (an ATS-III scenario) and
:data:`EXPLORER_SCENARIO_RANGES` (``[scenario] kind = "explorer"``), both read by
:mod:`spintrack.filters.io.scenarios`. A value outside its range is refused by the reader with
:meth:`Range.refusal` ("[sensor] transit_sigma_us = 0 is outside its valid range (0, 1000] us").
docs/formats.md prints the tables as :func:`markdown_table` writes them (a test compares).

The ranges are physical (a declination within [-90, 90] deg, a sigma > 0, a probability < 1) and
computational: a period window of 0.1 s to 60 s (the period histogram has one 50 us bin per
step), a magnitude limit that keeps the identification's all-pairs table of catalogue stars under
~330 MB (5.5: 2867 stars, 4.1 million pairs; 6.0 would be 12.8 million pairs, ~1 GB), slit
angles that keep the field clear of the spin axis, data-set counts that keep a simulated tape to
a few million rows. Integers are compared exactly, so a 400-digit integer is refused rather than
overflowing a float.

>>> CONFIG_RANGES["apriori", "spin_axis_dec_deg"].contains(-200)
False
>>> CONFIG_RANGES["sensor", "transit_sigma_us"].text()
'(0, 1000] us'
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    """``lo .. hi`` in ``unit``; an open end excludes its bound; ``integer``: whole numbers only."""

    lo: float
    hi: float
    unit: str
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False

    def contains(self, value) -> bool:
        """Whether ``value`` (an int of any size, or a float) lies inside (exact comparison)."""
        if value != value:  # NaN
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return bool(above and below)

    def text(self) -> str:
        """The range in interval notation with its unit: ``[-90, 90] deg``, ``(0, 1000] us``."""
        interval = f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        return f"{interval} {self.unit}" if self.unit else interval

    def refusal(self, section: str, key: str, value) -> str:
        """The reason a reader gives for a value outside the range."""
        return f"[{section}] {key} = {_show(value)} is outside its valid range {self.text()}"


def _num(bound: float) -> str:
    """A bound as written in docs/formats.md: ``1000000``, ``0.1``, ``1e-05``."""
    return str(int(bound)) if bound == int(bound) and abs(bound) < 1e15 else f"{bound:g}"


def _show(value) -> str:
    """A number for a message; a huge integer is shortened to its first digits and its length."""
    text = repr(value)
    if isinstance(value, int) and len(text) > 24:
        return f"{text[:12]}... ({len(text.lstrip('-'))} digits)"
    return text


def _r(lo, hi, unit, lo_open=False, hi_open=False):
    return Range(float(lo), float(hi), unit, lo_open, hi_open)


def _count(lo, hi, unit="count"):
    return Range(float(lo), float(hi), unit, integer=True)


ANGLE = _r(-360, 360, "deg")           # a longitude, right ascension, azimuth, phase
LATITUDE = _r(-90, 90, "deg")
POSITIVE_SIGMA_US = _r(0, 1000, "us", lo_open=True)
SIGMA_US = _r(0, 1000, "us")           # simulation noise: 0 (noise-free) allowed
SIGMA_MS = _r(0, 1000, "ms", lo_open=True)
NOISE_MS = _r(0, 1000, "ms")

# Slit-scanner geometry, shared by the configuration's [sensor] and a scenario's [sensor]/[attitude].
SLIT_ANGLES = {
    "gamma_deg": _r(-45, 45, "deg"),
    "sigma_deg": _r(45, 135, "deg"),
    "epsilon_deg": _r(-10, 10, "deg"),
}
SLIT_GEOMETRY = {
    "slit_width_arcmin": _r(0.1, 60, "arcmin"),
    "field_halfwidth_deg": _r(1, 45, "deg"),
    "optical_axis_offset_deg": _r(0, 40, "deg"),
}
SUN_EARTH_GEOMETRY = {
    "sun_fan_length_deg": _r(0, 180, "deg", lo_open=True),
    "sun_fan_width_deg": _r(0, 90, "deg", lo_open=True),
    "earth_field_radius_deg": _r(0, 90, "deg", lo_open=True),
}
SUN_CALIBRATION = {
    "sun_gain": _r(0, 100, "", lo_open=True),
    "sun_gain_drift_per_day": _r(-1, 1, "1/day"),
    "sun_cal_exponent": _r(0, 10, "", lo_open=True),
}
ORBIT = {
    "perigee_height_km": _r(0, 100000, "km"),
    "apogee_height_km": _r(0, 1000000, "km"),
    "inclination_deg": _r(0, 180, "deg"),
    "raan_deg": ANGLE,
    "argp_deg": ANGLE,
    "mean_anomaly_deg": ANGLE,
}
PERIOD = _r(0.1, 60, "s")
MAGNITUDE_LIMIT = _r(-1.5, 5.5, "mag")

CONFIG_RANGES = {
    **{("sensor", k): v for k, v in SLIT_ANGLES.items()},
    ("sensor", "slit_width_arcmin"): SLIT_GEOMETRY["slit_width_arcmin"],
    ("sensor", "field_halfwidth_deg"): SLIT_GEOMETRY["field_halfwidth_deg"],
    ("sensor", "transit_sigma_us"): POSITIVE_SIGMA_US,
    ("sensor", "optical_axis_offset_deg"): SLIT_GEOMETRY["optical_axis_offset_deg"],
    **{("sensor", k): v for k, v in SUN_EARTH_GEOMETRY.items()},
    ("sensor", "sun_sigma_ms"): SIGMA_MS,
    ("sensor", "earth_sigma_ms"): SIGMA_MS,
    ("sensor", "terminator_sigma_ms"): SIGMA_MS,
    ("sensor", "amplitude_sigma"): _r(0, 1, "", lo_open=True),
    **{("sensor", k): v for k, v in SUN_CALIBRATION.items()},
    ("search", "period_min_s"): PERIOD,
    ("search", "period_max_s"): PERIOD,
    ("search", "magnitude_limit"): MAGNITUDE_LIMIT,
    ("apriori", "spin_axis_ra_deg"): ANGLE,
    ("apriori", "spin_axis_dec_deg"): LATITUDE,
    ("spacecraft", "longitude_deg"): ANGLE,
    ("spacecraft", "latitude_deg"): LATITUDE,
    **{("orbit", k): v for k, v in ORBIT.items()},
    ("track", "axis_noise_arcsec_per_sqrt_h"): _r(0, 36000, "arcsec/sqrt(h)"),
    ("track", "slit_noise_arcsec_per_sqrt_h"): _r(0, 36000, "arcsec/sqrt(h)"),
    ("track", "rate_noise_deg_s_per_sqrt_h"): _r(0, 10, "deg/s/sqrt(h)"),
    ("track", "accel_noise_deg_s2_per_sqrt_h"): _r(0, 0.01, "deg/s^2/sqrt(h)"),
}

SCENARIO_RANGES = {
    ("scenario", "n_sets"): _count(1, 1000, "sets"),
    ("scenario", "scans_per_set"): _count(1, 200, "scans"),
    ("scenario", "write_gap_s"): _r(0, 3600, "s"),
    ("scenario", "transit_sigma_us"): SIGMA_US,
    ("scenario", "noise_rate_hz"): _r(0, 200, "Hz"),
    ("scenario", "magnitude_limit"): _r(-1.5, 6.0, "mag"),
    ("scenario", "spacecraft_longitude_deg"): ANGLE,
    ("scenario", "pulse_width_scatter"): _r(0, 1, ""),
    ("scenario", "noise_width_median_us"): _r(1, 10000, "us"),
    ("attitude", "xi1_deg"): ANGLE,
    ("attitude", "xi2_deg"): LATITUDE,
    ("attitude", "s0_deg"): ANGLE,
    ("attitude", "sdot_deg_s"): _r(6, 3600, "deg/s"),
    ("attitude", "sddot_deg_s2"): _r(-0.01, 0.01, "deg/s^2"),
    ("attitude", "sdddot_deg_s3"): _r(-1e-5, 1e-5, "deg/s^3"),
    **{("attitude", k): v for k, v in SLIT_ANGLES.items()},
    **{("sensor", k): v for k, v in SLIT_GEOMETRY.items()},
    ("detection", "m50_mag"): _r(-2, 8, "mag"),
    ("detection", "width_mag"): _r(0.01, 5, "mag"),
    ("detection", "vignetting_mag_per_deg2"): _r(0, 1, "mag/deg^2"),
    ("detection", "tail_amplitude"): _r(0, 1, ""),
    ("detection", "tail_m50_mag"): _r(-2, 8, "mag"),
    ("detection", "tail_width_mag"): _r(0.01, 5, "mag"),
    ("sun", "sensor_azimuth_deg"): ANGLE,
    ("sun", "blank_halfwidth_deg"): _r(0, 180, "deg"),
    ("sun", "sigma_us"): _r(0, 100000, "us"),
    ("moon", "blank_halfwidth_deg"): _r(0, 180, "deg"),
    ("moon", "sigma_us"): _r(0, 100000, "us"),
    ("timing_bias", "shift_us"): _r(-10000, 10000, "us"),
}

EXPLORER_SCENARIO_RANGES = {
    ("scenario", "n_sets"): _count(1, 10000, "sets"),
    ("scenario", "rotations_per_set"): _count(1, 1000, "rotations"),
    ("scenario", "set_interval_s"): _r(0, 864000, "s", lo_open=True),
    ("attitude", "ra_deg"): ANGLE,
    ("attitude", "dec_deg"): LATITUDE,
    ("attitude", "precession_deg_day"): _r(-360, 360, "deg/day"),
    ("attitude", "precession_direction_deg"): ANGLE,
    ("attitude", "spin_rpm"): _r(1, 600, "rpm"),
    ("attitude", "s0_deg"): ANGLE,
    ("attitude", "nutation_deg"): _r(0, 90, "deg"),
    ("attitude", "nutation_phase_deg"): ANGLE,
    ("attitude", "nutation_rate_deg_s"): _r(-3600, 3600, "deg/s"),
    ("attitude", "roll_deg"): _r(-180, 180, "deg"),
    ("attitude", "roll_amplitude_deg"): _r(0, 90, "deg"),
    ("attitude", "roll_rate_deg_s"): _r(-3600, 3600, "deg/s"),
    ("attitude", "roll_phase_deg"): ANGLE,
    **{("sensor", k): v for k, v in SUN_EARTH_GEOMETRY.items()},
    **{("calibration", k): v for k, v in SUN_CALIBRATION.items()},
    ("noise", "sun_sigma_ms"): NOISE_MS,
    ("noise", "earth_sigma_ms"): NOISE_MS,
    ("noise", "terminator_sigma_ms"): NOISE_MS,
    ("noise", "amplitude_sigma"): _r(0, 1, ""),
    ("noise", "dropout_probability"): _r(0, 1, "", hi_open=True),
    ("noise", "min_pulse_ms"): _r(0, 1000, "ms"),
    **{("orbit", k): v for k, v in ORBIT.items()},
}

TABLES = {"config": CONFIG_RANGES, "scenario": SCENARIO_RANGES, "explorer-scenario": EXPLORER_SCENARIO_RANGES}


def markdown_table(name: str) -> str:
    """The rows of docs/formats.md for the table ``name`` (a key of :data:`TABLES`)."""
    lines = ["| section | key | unit | valid range |", "| --- | --- | --- | --- |"]
    for (section, key), rng in TABLES[name].items():
        interval = rng.text()[: -len(rng.unit) - 1] if rng.unit else rng.text()
        kind = " (integer)" if rng.integer else ""
        lines.append(f"| `[{section}]` | `{key}` | {rng.unit or '1'} | {interval}{kind} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover - prints the tables for docs/formats.md
    for table in TABLES:
        print(f"<!-- ranges:{table} -->\n{markdown_table(table)}<!-- /ranges:{table} -->\n")
