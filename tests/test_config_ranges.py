"""Issue 16, item 1: every configuration and scenario number has a documented valid range, and a
value outside it is refused (exit 2) naming the file, the line, the key and the range."""
import re
from dataclasses import fields
from pathlib import Path

import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.config import parse_config
from spintrack.models.errors import InputError
from spintrack.models.paths import data_dir

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = (data_dir() / "sensors" / "ats3-scns.toml").read_text()
HUGE = "7" * 400   # a 400-digit integer (float() of it overflows)

# The findings of item 1: key, value, the range docs/formats.md gives (unit included).
FINDINGS = [
    ("sensor", "transit_sigma_us", "0", "(0, 1000] us"),          # divided by zero
    ("sensor", "transit_sigma_us", "-30.0", "(0, 1000] us"),      # blamed the tape
    ("sensor", "slit_width_arcmin", "-7.6", "[0.1, 60] arcmin"),  # blamed the tape
    ("sensor", "field_halfwidth_deg", "0", "[1, 45] deg"),        # zero-size array
    ("sensor", "sigma_deg", "0", "[45, 135] deg"),                # zero-size array
    ("sensor", "gamma_deg", "1e308", "[-45, 45] deg"),            # zero-size array
    ("search", "period_max_s", "1e300", "[0.1, 60] s"),           # gigabytes
    ("search", "magnitude_limit", "30", "[-1.5, 5.5] mag"),       # gigabytes
    ("sensor", "slit_width_arcmin", HUGE, "[0.1, 60] arcmin"),    # OverflowError
    ("apriori", "spin_axis_dec_deg", "-200", "[-90, 90] deg"),    # exit 0, dec +6.30
]
IDS = [f"{key}={value[:8]}" for _, key, value, _ in FINDINGS]


def _bundled_with(key, value):
    """The bundled ats3-scns.toml with ``key = value``, and that line's number."""
    lines = BUNDLED.splitlines()
    index = next(i for i, line in enumerate(lines) if line.startswith(f"{key} ="))
    lines[index] = f"{key} = {value}"
    return "\n".join(lines) + "\n", index + 1


@pytest.mark.parametrize("section,key,value,valid", FINDINGS, ids=IDS)
def test_out_of_range_value_refused_by_parse_config(section, key, value, valid):
    text, line = _bundled_with(key, value)
    with pytest.raises(InputError) as info:
        parse_config(text, "cfg.toml")
    message = str(info.value)
    assert info.value.line == line and message.startswith(f"cfg.toml:{line}: [{section}] {key} = ")
    assert message.endswith(f"is outside its valid range {valid}")
    if value == HUGE:
        assert "(400 digits)" in message and len(message) < 200


@pytest.fixture(scope="module")
def tape(tmp_path_factory):
    d = tmp_path_factory.mktemp("ranges")
    assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "1", "--quiet", "--out", str(d / "t.csv")]) == 0
    return d / "t.csv"


@pytest.mark.parametrize("section,key,value,valid", FINDINGS, ids=IDS)
def test_out_of_range_value_exit_2_names_file_line_key_range(tape, tmp_path, capsys, section, key, value, valid):
    text, line = _bundled_with(key, value)
    cfg, out = tmp_path / "cfg.toml", tmp_path / "ids.csv"
    cfg.write_text(text)
    capsys.readouterr()
    assert main(["identify", str(tape), "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}:{line}: [{section}] {key} = " in err and f"outside its valid range {valid}" in err
    assert "internal error" not in err and str(tape) not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.toml"]


def test_geometry_without_a_three_slit_colatitude_refused(tape, tmp_path, capsys):
    """Each key inside its range, the combination not: a 1-deg field never holds the three slits."""
    text, _ = _bundled_with("field_halfwidth_deg", "1.0")
    cfg, out = tmp_path / "cfg.toml", tmp_path / "ids.csv"
    cfg.write_text(text)
    capsys.readouterr()
    assert main(["identify", str(tape), "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: [sensor]" in err and "field_halfwidth_deg" in err and "all three slits" in err
    assert not out.exists()


@pytest.mark.parametrize("text,accepted", [
    ("[sensor]\ntransit_sigma_us = 1000\n", True),
    ("[sensor]\ntransit_sigma_us = 1000.001\n", False),
    ("[sensor]\ntransit_sigma_us = 1e-3\n", True),
    ("[apriori]\nspin_axis_ra_deg = 360\nspin_axis_dec_deg = -90\n", True),
    ("[apriori]\nspin_axis_ra_deg = 0\nspin_axis_dec_deg = 90.0001\n", False),
    ("[search]\nmagnitude_limit = 5.5\n", True),
    ("[search]\nmagnitude_limit = 5.51\n", False),
    ("[search]\nperiod_min_s = 5.5\nperiod_max_s = 6.5\n", True),
    ("[search]\nperiod_min_s = 0.5\nperiod_max_s = 1.0\n", True),      # twice: the limit
    ("[search]\nperiod_min_s = 0.5\nperiod_max_s = 1.01\n", False),    # would hold 2 P as well
    ("[search]\nperiod_min_s = 0.09\nperiod_max_s = 0.1\n", False),
    ('[sensor]\ntype = "sun-earth"\nsun_sigma_ms = 0\n', False),
    ('[sensor]\ntype = "sun-earth"\namplitude_sigma = 1.0\n', True),
    ("[orbit]\ninclination_deg = 180.5\n", False),
    ("[spacecraft]\nlatitude_deg = -91\n", False),
])
def test_range_ends(text, accepted):
    if accepted:
        parse_config(text, "c.toml")
    else:
        with pytest.raises(InputError, match=r"c\.toml:\d+: \[search\] period_max_s \(1\.01 s\) exceeds twice|"
                                             r"c\.toml:\d+: \[\w+\] \w+ = .* is outside its valid range"):
            parse_config(text, "c.toml")


def test_every_numeric_key_has_exactly_one_range():
    from spintrack.filters.io import config as C
    from spintrack.filters.io import scenarios as S
    from spintrack.filters.io.ranges import CONFIG_RANGES, EXPLORER_SCENARIO_RANGES, SCENARIO_RANGES

    numeric = {(section, f.name) for section, cls in C.SECTIONS.items() for f in fields(cls)
               if section not in ("solve",) and f.name not in ("type", "use_j2")}
    assert numeric == set(CONFIG_RANGES)
    slit = ({("scenario", k) for k, kind in S.SCENARIO_KEYS.items() if kind in (int, float)}
            | {("attitude", k) for k in S.ATTITUDE_KEYS} | {("sensor", k) for k in S.SENSOR_KEYS}
            | {("detection", k) for k in S.DETECTION_KEYS}
            | {("sun", k) for k, kind in S.SUN_KEYS.items() if kind is float}
            | {("moon", k) for k, kind in S.MOON_KEYS.items() if kind is float} | {("timing_bias", "shift_us")})
    assert slit == set(SCENARIO_RANGES)
    explorer = ({("scenario", k) for k, kind in S.EXPLORER_SCENARIO_KEYS.items() if kind in (int, float)}
                | {("attitude", k) for k in S.EXPLORER_ATTITUDE_KEYS} | {("sensor", k) for k in S.EXPLORER_SENSOR_KEYS}
                | {("calibration", k) for k in S.EXPLORER_CALIBRATION_KEYS}
                | {("noise", k) for k in S.EXPLORER_NOISE_KEYS}
                | {("orbit", k) for k, kind in S.EXPLORER_ORBIT_KEYS.items() if kind is float})
    assert explorer == set(EXPLORER_SCENARIO_RANGES)


def test_docs_tables_equal_the_code_tables():
    from spintrack.filters.io.ranges import TABLES, markdown_table

    doc = (ROOT / "docs" / "formats.md").read_text()
    for name in TABLES:
        match = re.search(rf"<!-- ranges:{name} -->\n(.*?)<!-- /ranges:{name} -->", doc, re.S)
        assert match, f"docs/formats.md has no ranges:{name} table"
        assert match.group(1) == markdown_table(name), f"docs/formats.md ranges:{name} differs from the code"


def test_bundled_configurations_and_scenarios_are_inside_their_ranges():
    from spintrack.filters.io.config import list_configs, load_config
    from spintrack.filters.io.scenarios import list_scenarios, load_scenario

    assert len(list_configs()) == 4 and len(list_scenarios()) == 7
    for name in list_configs():
        load_config(name)
    for name in list_scenarios():
        load_scenario(name)


# ----------------------------------------------------------------- scenario files
def _scenario_with(name, section, key, value):
    lines = (data_dir() / "scenarios" / f"{name}.toml").read_text().splitlines()
    start = lines.index(f"[{section}]")
    index = next(i for i in range(start, len(lines)) if lines[i].startswith(f"{key} ="))
    lines[index] = f"{key} = {value}"
    return "\n".join(lines) + "\n", index + 1


@pytest.mark.parametrize("name,section,key,value,valid", [
    ("ats3-day269", "scenario", "n_sets", HUGE, "[1, 1000] sets"),
    ("ats3-day269", "scenario", "scans_per_set", "0", "[1, 200] scans"),
    ("ats3-day269", "scenario", "transit_sigma_us", "-1.0", "[0, 1000] us"),
    ("ats3-day269", "attitude", "xi2_deg", "-200", "[-90, 90] deg"),
    ("ats3-day269", "attitude", "sdot_deg_s", "0", "[6, 3600] deg/s"),
    ("ats3-day269", "moon", "blank_halfwidth_deg", "1e308", "[0, 180] deg"),
    ("explorer11", "attitude", "dec_deg", "-200", "[-90, 90] deg"),
    ("explorer11", "scenario", "n_sets", HUGE, "[1, 10000] sets"),
    ("explorer11", "noise", "dropout_probability", "1.0", "[0, 1)"),
])
def test_scenario_value_out_of_range_exit_2(tmp_path, capsys, name, section, key, value, valid):
    text, line = _scenario_with(name, section, key, value)
    path, out = tmp_path / "s.toml", tmp_path / "t.csv"
    path.write_text(text)
    capsys.readouterr()
    assert main(["simulate", str(path), "--seed", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:{line}: [{section}] {key} = " in err and err.rstrip().endswith(f"outside its valid range {valid}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_scenario_timing_bias_out_of_range(tmp_path):
    from spintrack.filters.io.scenarios import load_scenario

    text = (data_dir() / "scenarios" / "ats3-day269.toml").read_text()
    text += '\n[[timing_bias]]\nsource = "HIP 32349"\nslit = 3\nshift_us = 1e6\n'
    path = tmp_path / "s.toml"
    path.write_text(text)
    line = text.splitlines().index("[[timing_bias]]") + 1
    with pytest.raises(InputError) as info:
        load_scenario(path)
    assert info.value.line == line
    assert str(info.value).endswith("[timing_bias] shift_us = 1000000.0 is outside its valid range [-10000, 10000] us")


@pytest.mark.parametrize("argv,needle", [
    (["ats3-day269", "--sets", "1001"], "--sets 1001 is outside the valid range [1, 1000] sets of [scenario] n_sets"),
    (["ats3-day269", "--sets", HUGE], "is outside the valid range [1, 1000] sets"),
    (["explorer11", "--sets", "10001"], "--sets 10001 is outside the valid range [1, 10000] sets"),
    (["ats3-day269", "--noise-rate", "1e9"], "--noise-rate 1e+09 is outside the valid range [0, 200] Hz"),
])
def test_simulate_options_keep_the_scenario_ranges(tmp_path, capsys, argv, needle):
    out = tmp_path / "t.csv"
    capsys.readouterr()
    assert main(["simulate", *argv, "--seed", "1", "--out", str(out)]) == 2
    assert needle in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
