"""Named simulation scenarios shipped in ``data/scenarios/*.toml``.

A scenario file has the sections ``[scenario]`` (name, description, epoch,
config, data-set layout, noise), ``[attitude]`` (the truth, fixed-axis and
slit parameters, with its ``frame``), and optional ``[sensor]``,
``[detection]``, ``[sun]``, ``[moon]`` and ``[[timing_bias]]``; see
docs/formats.md. Unknown keys are refused (file, line, key).

``[scenario] kind = "explorer"`` selects an Explorer XI sun/earth-sensor
scenario (Moore 1960) instead: sections ``[scenario]``, ``[attitude]``
(angular momentum, precession, spin, optional nutation and roll),
``[sensor]``, ``[calibration]``, ``[noise]`` and an optional ``[orbit]``
(else the configuration's ``[orbit]``); see docs/explorer11.md.
"""
from __future__ import annotations

import sys
from dataclasses import fields
from pathlib import Path

from spintrack.filters.io.config import _check_number, _line_of
from spintrack.filters.io.ranges import EXPLORER_SCENARIO_RANGES, SCENARIO_RANGES
from spintrack.models.errors import InputError, read_input_text
from spintrack.models.paths import data_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ATTITUDE_KEYS = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3",
                 "gamma_deg", "sigma_deg", "epsilon_deg")
SCENARIO_KEYS = {"name": str, "description": str, "epoch": str, "config": str, "n_sets": int,
                 "scans_per_set": int, "write_gap_s": float, "transit_sigma_us": float, "noise_rate_hz": float,
                 "magnitude_limit": float, "spacecraft_longitude_deg": float, "planets": list,
                 "pulse_width_scatter": float, "noise_width_median_us": float}
SENSOR_KEYS = ("slit_width_arcmin", "field_halfwidth_deg", "optical_axis_offset_deg")
DETECTION_KEYS = ("m50_mag", "width_mag", "vignetting_mag_per_deg2", "tail_amplitude", "tail_m50_mag",
                  "tail_width_mag")
SUN_KEYS = {"pulses": bool, "sensor_azimuth_deg": float, "blank_halfwidth_deg": float, "sigma_us": float}
MOON_KEYS = {"include": bool, "blank_halfwidth_deg": float, "sigma_us": float}


def scenario_dir() -> Path:
    return data_dir() / "scenarios"


def list_scenarios() -> list[str]:
    """Names of the bundled scenarios."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def scenario_path(name_or_path) -> Path:
    """A bundled scenario by name, or a scenario file by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    candidate = scenario_dir() / f"{name_or_path}.toml"
    if candidate.exists():
        return candidate
    raise InputError(name_or_path, None,
                     f"unknown scenario; bundled scenarios: {', '.join(list_scenarios())}")


def _typed(path, text, section, key, value, kind, ranges):
    line = _line_of(text, section, key)
    if kind in (float, int):   # every number has its valid range (spintrack.filters.io.ranges)
        return _check_number(path, text, section, key, value, ranges[section, key])
    if kind is bool:
        if not isinstance(value, bool):
            raise InputError(path, line, f"[{section}] {key} must be true or false")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise InputError(path, line, f"[{section}] {key} must be a string")
        return value
    if kind is list:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise InputError(path, line, f"[{section}] {key} must be a list of strings")
        return tuple(value)
    raise AssertionError(kind)


def _section(path, text, raw, section, spec, required=(), ranges=SCENARIO_RANGES):
    table = raw.get(section, {})
    if not isinstance(table, dict):
        raise InputError(path, _line_of(text, None, section), f"{section!r} must be a [section]")
    out = {}
    for key, value in table.items():
        if key not in spec:
            raise InputError(path, _line_of(text, section, key), f"unknown key {key!r} in [{section}]")
        out[key] = _typed(path, text, section, key, value, spec[key], ranges)
    for key in required:
        if key not in out:
            raise InputError(path, _line_of(text, section, None), f"[{section}] needs {key!r}")
    return out


def load_scenario(name_or_path):
    """Read a scenario: a :class:`spintrack.models.simulator.Scenario` (ATS-III slit
    scanner), or a :class:`spintrack.models.simulator_explorer.ExplorerScenario` when
    ``[scenario] kind = "explorer"``."""
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.simulator import BODY_NAMES, DetectionModel, Scenario
    from spintrack.filters.io.tape import parse_epoch

    path = scenario_path(name_or_path)
    text = read_input_text(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None
    kind = raw.get("scenario", {}).get("kind", "slit-scanner") if isinstance(raw.get("scenario"), dict) else None
    if kind == "explorer":
        return _load_explorer(path, text, raw)
    if kind not in (None, "slit-scanner"):
        raise InputError(path, _line_of(text, "scenario", "kind"),
                         f"[scenario] kind must be {' or '.join(map(repr, SCENARIO_KINDS))}, not {kind!r}")
    if isinstance(raw.get("scenario"), dict):
        raw["scenario"].pop("kind", None)
    known = {"scenario", "attitude", "sensor", "detection", "sun", "moon", "timing_bias"}
    for key in raw:
        if key not in known:
            raise InputError(path, _line_of(text, key, None) or _line_of(text, None, key), f"unknown section {key!r}")
    sc = _section(path, text, raw, "scenario", SCENARIO_KEYS, required=("name", "description", "epoch"))
    try:
        parse_epoch(sc["epoch"])
    except ValueError as exc:
        raise InputError(path, _line_of(text, "scenario", "epoch"), f"bad epoch: {exc}") from None
    att_spec = {k: float for k in ATTITUDE_KEYS} | {"frame": str}
    att = _section(path, text, raw, "attitude", att_spec, required=ATTITUDE_KEYS[:4] + ATTITUDE_KEYS[6:])
    frame = att.pop("frame", "mean-of-date")
    if frame not in ("ICRF", "mean-of-date"):
        raise InputError(path, _line_of(text, "attitude", "frame"), f"frame must be ICRF or mean-of-date, not {frame!r}")
    att.setdefault("sddot_deg_s2", 0.0)
    att.setdefault("sdddot_deg_s3", 0.0)
    sensor = _section(path, text, raw, "sensor", {k: float for k in SENSOR_KEYS})
    detection = _section(path, text, raw, "detection", {k: float for k in DETECTION_KEYS})
    sun = _section(path, text, raw, "sun", SUN_KEYS)
    moon = _section(path, text, raw, "moon", MOON_KEYS)
    biases = []
    entries = raw.get("timing_bias", [])
    header_lines = [i for i, l in enumerate(text.splitlines(), start=1) if l.strip().startswith("[[timing_bias]]")]
    if not isinstance(entries, list):
        raise InputError(path, _line_of(text, None, "timing_bias"), "timing_bias must be an array of tables [[timing_bias]]")
    for i, item in enumerate(entries):
        line = header_lines[i] if i < len(header_lines) else None
        if set(item) != {"source", "slit", "shift_us"}:
            raise InputError(path, line, f"[[timing_bias]] entry {i + 1} needs exactly source, slit, shift_us")
        if not isinstance(item["source"], str):
            raise InputError(path, line, f"[[timing_bias]] entry {i + 1}: source must be a string like 'HIP 32349'")
        if isinstance(item["slit"], bool) or item["slit"] not in (1, 2, 3):
            raise InputError(path, line, f"[[timing_bias]] entry {i + 1}: slit must be 1, 2 or 3")
        shift, rng = item["shift_us"], SCENARIO_RANGES["timing_bias", "shift_us"]
        if isinstance(shift, bool) or not isinstance(shift, (int, float)) or shift != shift or abs(shift) == float("inf"):
            raise InputError(path, line, f"[[timing_bias]] entry {i + 1}: shift_us must be a finite number")
        if not rng.contains(shift):
            raise InputError(path, line, f"entry {i + 1}: " + rng.refusal("timing_bias", "shift_us", shift))
        biases.append((item["source"], int(item["slit"]), float(shift)))
    planets = sc.pop("planets", None)
    if planets is not None:
        bad = [p for p in planets if p not in BODY_NAMES or p in ("moon", "sun")]
        if bad:
            raise InputError(path, _line_of(text, "scenario", "planets"), f"unknown planet(s): {', '.join(bad)}")
    kwargs = dict(sc)
    kwargs.update(attitude=att, attitude_frame=frame, sensor=SlitScanner(**sensor),
                  detection=DetectionModel(**detection), timing_bias_us=tuple(biases))
    if planets is not None:
        kwargs["planets"] = planets
    renames = ((sun, {"pulses": "sun_pulses", "sensor_azimuth_deg": "sun_sensor_azimuth_deg",
                      "blank_halfwidth_deg": "sun_blank_halfwidth_deg", "sigma_us": "sun_sigma_us"}),
               (moon, {"include": "moon", "blank_halfwidth_deg": "moon_blank_halfwidth_deg",
                       "sigma_us": "moon_sigma_us"}))
    for table, names in renames:
        kwargs.update({names[key]: value for key, value in table.items()})
    valid = {f.name for f in fields(Scenario)}
    assert set(kwargs) <= valid, set(kwargs) - valid
    return Scenario(**kwargs)


# ----------------------------------------------------------------- Explorer XI (Moore 1960)
SCENARIO_KINDS = ("slit-scanner", "explorer")
EXPLORER_SCENARIO_KEYS = {"kind": str, "name": str, "description": str, "epoch": str, "config": str,
                          "n_sets": int, "rotations_per_set": int, "set_interval_s": float}
EXPLORER_ATTITUDE_KEYS = ("ra_deg", "dec_deg", "precession_deg_day", "precession_direction_deg", "spin_rpm",
                          "s0_deg", "nutation_deg", "nutation_phase_deg", "nutation_rate_deg_s", "roll_deg",
                          "roll_amplitude_deg", "roll_rate_deg_s", "roll_phase_deg")
EXPLORER_SENSOR_KEYS = ("sun_fan_length_deg", "sun_fan_width_deg", "earth_field_radius_deg")
EXPLORER_CALIBRATION_KEYS = ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent")
EXPLORER_NOISE_KEYS = ("sun_sigma_ms", "earth_sigma_ms", "terminator_sigma_ms", "amplitude_sigma",
                       "dropout_probability", "min_pulse_ms")
EXPLORER_ORBIT_KEYS = {"perigee_height_km": float, "apogee_height_km": float, "inclination_deg": float,
                       "raan_deg": float, "argp_deg": float, "mean_anomaly_deg": float, "use_j2": bool}


def _load_explorer(path, text, raw):
    """An Explorer XI scenario (``[scenario] kind = "explorer"``), docs/explorer11.md."""
    from spintrack.filters.io.config import OrbitConfig, load_config
    from spintrack.filters.io.tape import parse_epoch
    from spintrack.models.simulator_explorer import ExplorerScenario

    known = {"scenario", "attitude", "sensor", "calibration", "noise", "orbit"}
    for key in raw:
        if key not in known:
            raise InputError(path, _line_of(text, key, None) or _line_of(text, None, key), f"unknown section {key!r}")
    sc = _section(path, text, raw, "scenario", EXPLORER_SCENARIO_KEYS, required=("name", "description", "epoch"),
                  ranges=EXPLORER_SCENARIO_RANGES)
    sc.pop("kind")
    try:
        parse_epoch(sc["epoch"])
    except ValueError as exc:
        raise InputError(path, _line_of(text, "scenario", "epoch"), f"bad epoch: {exc}") from None
    att = _section(path, text, raw, "attitude", {k: float for k in EXPLORER_ATTITUDE_KEYS},
                   required=("ra_deg", "dec_deg"), ranges=EXPLORER_SCENARIO_RANGES)
    sensor = _section(path, text, raw, "sensor", {k: float for k in EXPLORER_SENSOR_KEYS}, ranges=EXPLORER_SCENARIO_RANGES)
    calibration = _section(path, text, raw, "calibration", {k: float for k in EXPLORER_CALIBRATION_KEYS},
                           ranges=EXPLORER_SCENARIO_RANGES)
    noise = _section(path, text, raw, "noise", {k: float for k in EXPLORER_NOISE_KEYS}, ranges=EXPLORER_SCENARIO_RANGES)
    orbit_keys = _section(path, text, raw, "orbit", EXPLORER_ORBIT_KEYS, ranges=EXPLORER_SCENARIO_RANGES)
    config_name = sc.get("config", "sensors/explorer11.toml")
    config_path = (data_dir() / config_name).resolve()
    if Path(config_name).is_absolute() or not config_path.is_relative_to(data_dir().resolve()):
        # a path taken from a file is followed only inside the bundled data (issue 16, item 8)
        raise InputError(path, _line_of(text, "scenario", "config"),
                         f"[scenario] config {config_name!r} is not a file of the bundled data (relative to data/)")
    if orbit_keys.keys() != EXPLORER_ORBIT_KEYS.keys():
        config = load_config(config_path) if config_path.exists() else None
        base = config.orbit if config is not None and config.orbit is not None else None
        if base is None and not orbit_keys:
            raise InputError(path, _line_of(text, "scenario", "config"),
                             f"no [orbit] here and none in the configuration {config_name!r}")
        base = base or OrbitConfig()
        orbit_keys = {**{k: getattr(base, k) for k in EXPLORER_ORBIT_KEYS}, **orbit_keys}
    orbit_config = OrbitConfig(**orbit_keys)
    if not 0.0 <= orbit_config.perigee_height_km <= orbit_config.apogee_height_km:
        raise InputError(path, _line_of(text, "orbit", "perigee_height_km"),
                         "[orbit] needs 0 <= perigee_height_km <= apogee_height_km")
    scenario = ExplorerScenario(orbit=orbit_config.orbit(), **sc, **att, **sensor, **calibration, **noise)
    if scenario.set_interval_s < scenario.rotations_per_set * scenario.spin_period_s():
        raise InputError(path, _line_of(text, "scenario", "set_interval_s"),
                         f"[scenario] set_interval_s ({scenario.set_interval_s} s) is shorter than a data set "
                         f"({scenario.rotations_per_set} rotations of {scenario.spin_period_s():g} s)")
    return scenario
