"""Configuration files (TOML), formats.md section 3, plus the project's keys.

Every key of formats.md section 3 is accepted as written. The project adds
(documented in docs/formats.md):

* ``frame = "ICRF" | "mean-of-date"`` (top level): the frame of every output;
* ``[sensor] optical_axis_offset_deg`` (19.90): optical axis from the vertex;
* ``[spacecraft] longitude_deg`` (-47.0), ``latitude_deg`` (0.0): the
  geostationary sub-satellite point used for parallax and aberration;
* ``[sensor] type = "sun-earth"``: Explorer XI's sun and earth-horizon
  sensors (seed 000). Its keys are :data:`SUN_EARTH_SENSOR_KEYS` (timing
  sigmas in ms, the relative amplitude sigma, the fan and field
  geometry, the sun-sensor calibration); slit-scanner keys are refused for
  it and vice versa;
* ``[orbit]``: Moore's Appendix I mean elements at the tape epoch
  (perigee/apogee heights, inclination, node, perigee argument, mean
  anomaly, ``use_j2``), for the sun-earth sensor;
* the ``[solve] free`` list accepts the parameters of the sensor's model
  (:data:`ESTIMABLE` for the slit scanner, :data:`ESTIMABLE_SUN_EARTH`).

A key the project does not know is refused with :class:`InputError` naming the
file, the line and the key, so that a typo never passes silently.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "c.toml"
>>> _ = p.write_text('[sensor]\\ntype = "slit-scanner"\\ngamma_deg = -11.102\\n')
>>> load_config(p).sensor.gamma_deg
-11.102
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path

from spintrack.filters.io.ranges import CONFIG_RANGES
from spintrack.models.errors import InputError, read_input_text

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ESTIMABLE = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3",
             "gamma_deg", "sigma_deg", "epsilon_deg")
ESTIMABLE_SUN_EARTH = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s",
                       "nutation_deg", "nutation_phase_deg", "nutation_rate_deg_s",
                       "roll_deg", "roll_amplitude_deg", "roll_rate_deg_s", "roll_phase_deg",
                       "sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent", "earth_field_radius_deg")
FRAMES = ("ICRF", "mean-of-date")
SENSOR_TYPES = ("slit-scanner", "sun-earth")
SLIT_SENSOR_KEYS = ("gamma_deg", "sigma_deg", "epsilon_deg", "slit_width_arcmin", "field_halfwidth_deg",
                    "transit_sigma_us", "optical_axis_offset_deg")
SUN_EARTH_SENSOR_KEYS = ("sun_fan_length_deg", "sun_fan_width_deg", "earth_field_radius_deg", "sun_sigma_ms",
                         "earth_sigma_ms", "terminator_sigma_ms", "amplitude_sigma", "sun_gain", "sun_gain_drift_per_day",
                         "sun_cal_exponent")


@dataclass(frozen=True)
class SensorConfig:
    type: str = "slit-scanner"
    gamma_deg: float = -11.102
    sigma_deg: float = 84.437
    epsilon_deg: float = 0.199
    slit_width_arcmin: float = 7.6
    field_halfwidth_deg: float = 15.0
    transit_sigma_us: float = 30.0
    optical_axis_offset_deg: float = 19.90
    # sun-earth sensor (Explorer XI, seed 000 "The Orientation Data")
    sun_fan_length_deg: float = 120.0
    sun_fan_width_deg: float = 10.0
    earth_field_radius_deg: float = 5.0
    sun_sigma_ms: float = 2.0          # solar-transit timing sigma
    earth_sigma_ms: float = 5.0        # horizon edge timing sigma
    terminator_sigma_ms: float = 15.0  # terminator edge timing sigma (a soft edge: twilight)
    amplitude_sigma: float = 0.03      # sun-spike amplitude sigma, relative (a fraction of the amplitude)
    sun_gain: float = 1.0              # calibration (spintrack.models.sensors.sun_sensor)
    sun_gain_drift_per_day: float = 0.0
    sun_cal_exponent: float = 1.0

    def estimable(self) -> tuple:
        return ESTIMABLE_SUN_EARTH if self.type == "sun-earth" else ESTIMABLE


@dataclass(frozen=True)
class OrbitConfig:
    """Moore's Appendix I mean elements at the tape epoch (heights in km above r0 = 6378 km)."""

    perigee_height_km: float = 220.0
    apogee_height_km: float = 1040.0
    inclination_deg: float = 28.8
    raan_deg: float = 0.0
    argp_deg: float = 0.0
    mean_anomaly_deg: float = 0.0
    use_j2: bool = True

    def orbit(self):
        """The :class:`spintrack.models.explorer_orbit.Orbit` these elements describe."""
        from spintrack.models.explorer_orbit import Orbit, nominal_a_e

        a, e = nominal_a_e(self.perigee_height_km, self.apogee_height_km)
        return Orbit(a_km=a, e=e, inclination_deg=self.inclination_deg, raan_deg=self.raan_deg,
                     argp_deg=self.argp_deg, mean_anomaly_deg=self.mean_anomaly_deg, use_j2=self.use_j2)


@dataclass(frozen=True)
class SearchConfig:
    period_min_s: float = 0.5648
    period_max_s: float = 0.5658
    magnitude_limit: float = 4.0


@dataclass(frozen=True)
class AprioriConfig:
    spin_axis_ra_deg: float | None = None
    spin_axis_dec_deg: float | None = None


@dataclass(frozen=True)
class SolveConfig:
    free: tuple = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s")


@dataclass(frozen=True)
class TrackConfig:
    """``[track]``: the sequential filter's random-walk process noise (``spintrack track``; None: the default of
    :class:`spintrack.filters.scanner.state.ProcessNoise`; the command line's options win)."""
    axis_noise_arcsec_per_sqrt_h: float | None = None
    slit_noise_arcsec_per_sqrt_h: float | None = None
    rate_noise_deg_s_per_sqrt_h: float | None = None
    accel_noise_deg_s2_per_sqrt_h: float | None = None


@dataclass(frozen=True)
class SpacecraftConfig:
    longitude_deg: float = -47.0
    latitude_deg: float = 0.0


@dataclass(frozen=True)
class Config:
    path: str = "<defaults>"
    frame: str = "ICRF"
    sensor: SensorConfig = field(default_factory=SensorConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    apriori: AprioriConfig | None = None
    solve: SolveConfig = field(default_factory=SolveConfig)
    spacecraft: SpacecraftConfig = field(default_factory=SpacecraftConfig)
    orbit: OrbitConfig | None = None
    track: TrackConfig = field(default_factory=TrackConfig)

    def slit_parameters(self) -> dict:
        """Nominal slit angles as a parameter mapping."""
        s = self.sensor
        return {"gamma_deg": s.gamma_deg, "sigma_deg": s.sigma_deg, "epsilon_deg": s.epsilon_deg}


SECTIONS = {"sensor": SensorConfig, "search": SearchConfig, "apriori": AprioriConfig,
            "solve": SolveConfig, "spacecraft": SpacecraftConfig, "orbit": OrbitConfig, "track": TrackConfig}
TOP_LEVEL = {"frame"}


def _line_of(text: str, section: str | None, key: str) -> int | None:
    """1-based line of ``key = `` inside ``[section]`` (or before any section)."""
    current = None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        header = re.match(r"^\[\s*([A-Za-z0-9_.-]+)\s*\]", stripped)
        if header:
            current = header.group(1)
            if section is not None and current == section and key is None:
                return number
            continue
        if current == section and re.match(rf"^\"?{re.escape(key)}\"?\s*=", stripped):
            return number
    return None


def _check_number(path, text, section, key, value, rng=None):
    """``value`` as a float (an int when ``rng.integer``): a TOML number, finite, inside ``rng``
    (:mod:`spintrack.filters.io.ranges`); else an InputError naming the file, line, key and range.
    The range is compared before any conversion, so a 400-digit integer is refused, not overflowed."""
    integer = rng is not None and rng.integer
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        kind = "an integer" if integer else "a number"
        raise InputError(path, _line_of(text, section, key), f"[{section}] {key} must be {kind}, got {value!r}")
    if value != value or value in (float("inf"), float("-inf")):
        raise InputError(path, _line_of(text, section, key), f"[{section}] {key} must be finite")
    if rng is not None and not rng.contains(value):
        raise InputError(path, _line_of(text, section, key), rng.refusal(section, key, value))
    return value if integer else float(value)


def parse_config(text: str, path="<string>") -> Config:
    """Parse configuration text; raise InputError on any problem."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        match = re.search(r"line (\d+)", str(exc))
        raise InputError(path, int(match.group(1)) if match else None, f"not valid TOML: {exc}") from None
    kwargs = {"path": str(path)}
    sensor_type = raw.get("sensor", {}).get("type", "slit-scanner") if isinstance(raw.get("sensor"), dict) else "slit-scanner"
    estimable = ESTIMABLE_SUN_EARTH if sensor_type == "sun-earth" else ESTIMABLE
    for key, value in raw.items():
        if key in TOP_LEVEL:
            if value not in FRAMES:
                raise InputError(path, _line_of(text, None, key), f"frame must be one of {FRAMES}, got {value!r}")
            kwargs["frame"] = value
            continue
        if key not in SECTIONS:
            line = _line_of(text, key, None) if isinstance(value, dict) else _line_of(text, None, key)
            raise InputError(path, line, f"unknown {'section' if isinstance(value, dict) else 'key'} {key!r}")
        if not isinstance(value, dict):
            raise InputError(path, _line_of(text, None, key), f"{key!r} must be a [section]")
        cls = SECTIONS[key]
        known = {f.name: f for f in fields(cls)}
        values = {}
        for name, item in value.items():
            if name not in known:
                raise InputError(path, _line_of(text, key, name), f"unknown key {name!r} in [{key}]")
            if key == "sensor" and name == "type":
                if item not in SENSOR_TYPES:
                    raise InputError(path, _line_of(text, key, name),
                                     f"[sensor] type {item!r} is not supported (known: {', '.join(map(repr, SENSOR_TYPES))})")
                values[name] = item
            elif key == "sensor" and name in (SLIT_SENSOR_KEYS if sensor_type == "sun-earth" else SUN_EARTH_SENSOR_KEYS):
                raise InputError(path, _line_of(text, key, name),
                                 f"[sensor] {name!r} does not apply to a {sensor_type!r} sensor")
            elif key == "orbit" and name == "use_j2":
                if not isinstance(item, bool):
                    raise InputError(path, _line_of(text, key, name), "[orbit] use_j2 must be true or false")
                values[name] = item
            elif key == "solve" and name == "free":
                if not isinstance(item, list) or not all(isinstance(v, str) for v in item):
                    raise InputError(path, _line_of(text, key, name), "[solve] free must be a list of parameter names")
                unknown = [v for v in item if v not in estimable]
                if unknown:
                    raise InputError(path, _line_of(text, key, name),
                                     f"[solve] free: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(estimable)}")
                values[name] = tuple(item)
            else:
                values[name] = _check_number(path, text, key, name, item, CONFIG_RANGES[key, name])
        if key == "apriori" and len(values) != 2:
            raise InputError(path, _line_of(text, key, None),
                             "[apriori] needs both spin_axis_ra_deg and spin_axis_dec_deg")
        kwargs[key] = cls(**values)
    config = Config(**kwargs)
    s = config.search
    if not 0 < s.period_min_s < s.period_max_s:
        raise InputError(path, _line_of(text, "search", "period_min_s"),
                         "[search] needs 0 < period_min_s < period_max_s")
    if s.period_max_s > 2.0 * s.period_min_s:
        raise InputError(path, _line_of(text, "search", "period_max_s"),
                         f"[search] period_max_s ({s.period_max_s:g} s) exceeds twice period_min_s "
                         f"({s.period_min_s:g} s): the window would hold twice the period as well")
    return config


def list_configs() -> list[str]:
    """Names of the bundled configurations (``data/sensors/*.toml``)."""
    from spintrack.models.paths import data_dir

    return sorted(p.stem for p in (data_dir() / "sensors").glob("*.toml"))


def config_path(name_or_path) -> Path:
    """A configuration file by path, or a bundled one by name.

    A bare name (no folder) that does not exist (as a file or a directory) is looked up in the bundled
    ``data/sensors/``: ``ats3-scns`` or ``ats3-scns.toml`` is ``data/sensors/ats3-scns.toml``.

    >>> config_path("ats3-scns").parent.name
    'sensors'
    """
    from spintrack.models.paths import data_dir

    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1:
        return path
    name = path.name[: -len(".toml")] if path.suffix == ".toml" else path.name
    candidate = data_dir() / "sensors" / f"{name}.toml"
    if candidate.is_file():
        return candidate
    raise InputError(path, None, f"no such file, nor a bundled configuration; bundled: {', '.join(list_configs())}")


def load_config(path) -> Config:
    """Read a configuration file (formats.md section 3), or a bundled one by name (:func:`config_path`)."""
    path = config_path(path)
    return parse_config(read_input_text(path), path)
