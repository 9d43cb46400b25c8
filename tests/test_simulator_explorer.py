"""The Explorer XI simulator (Moore 1960, seed 000) against analytic geometry
and the statistics of its own seeded draws."""
import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

from spintrack.filters.cli.command import main
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.tape_reader import read_tape
from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.explorer_orbit import EARTH_RADIUS_KM, position_km
from spintrack.models.paths import data_dir
from spintrack.models.simulator_explorer import EVENT_HORIZON, EVENT_SUN, EVENT_TERMINATOR, simulate_explorer

SEED = 19610427
P_TWO_SIDED = 1e-3          # chi-square bounds: a false alarm once in a thousand runs per check


@pytest.fixture(scope="module")
def day():
    scenario = load_scenario("explorer11")
    return scenario, simulate_explorer(scenario, SEED)


def _source(sim):
    return np.asarray(sim.source, dtype=object)


def _positions_km(orbit, t, size=1024):
    """position_km at times t, padded to one array size (jax's eager ops compile once per shape)."""
    t = np.asarray(t, dtype=float)
    assert t.size <= size
    return position_km(orbit, np.concatenate([t, np.zeros(size - t.size)]))[:t.size]


def _chi2_bounds(n):
    return stats.chi2.ppf(P_TWO_SIDED / 2, n), stats.chi2.ppf(1 - P_TWO_SIDED / 2, n)


def test_scenario_orbit_is_the_configurations():
    scenario = load_scenario("explorer11")
    assert scenario.orbit == load_config(data_dir() / scenario.config).orbit.orbit()
    assert abs(scenario.orbit.period_s / 60.0 - 97.3) < 0.05, scenario.orbit.period_s   # 220 x 1040 km
    fast = load_scenario("explorer11-fast")
    assert fast.precession_deg_day == 10.0 and scenario.precession_deg_day == 1.0


def test_rotation_period_from_spike_spacing(day):
    scenario, sim = day
    period = 60.0 / scenario.spin_rpm                       # 10 rpm -> 6 s
    sun = sim.kind == "sun"
    slopes, errors = [], []
    for s in np.unique(sim.set_id[sun]):
        t = sim.t[sun & (sim.set_id == s)]
        t_true = sim.t_true[sun & (sim.set_id == s)]
        if t.size < 3:
            continue
        k = np.round((t_true - t_true[0]) / period)          # rotation number (dropouts leave gaps)
        # noise-free spikes: the Sun moves < 1e-4 deg per turn in the spin frame
        assert np.all(np.abs(np.diff(t_true) / np.diff(k) - period) < 1e-5), np.diff(t_true)
        fit = stats.linregress(k, t)
        slopes.append(fit.slope)
        errors.append(scenario.sun_sigma_ms * 1e-3 / np.sqrt(np.sum((k - k.mean()) ** 2)))
    slopes, errors = np.array(slopes), np.array(errors)
    w = 1.0 / errors**2
    mean = np.sum(w * slopes) / np.sum(w)
    se = 1.0 / np.sqrt(np.sum(w))
    assert abs(mean - period) < 4.0 * se, f"spike spacing {mean:.6f} s, expected {period} +- {se:.2e}"


def test_horizon_pulse_duration_is_the_chord_across_the_disk(day):
    """Field (radius alpha) across the disk (radius rho, cos rho = (1 - (r0/r)^2)^(1/2)):
    the pulse lasts while cos(beta) cos(ds) > cos(rho + alpha), beta the Earth's
    angle from the spin plane, so it covers 2 acos(cos(rho + alpha) / cos beta) of
    spin angle, at the spin rate less the Earth's azimuth rate in the spin frame."""
    scenario, sim = day
    p = scenario.params()
    src = _source(sim)
    pairs = []
    for i in np.flatnonzero((sim.kind == "earth_in") & (src == EVENT_HORIZON)):
        j = i + 1
        while j < len(sim) and sim.kind[j] == "sun":
            j += 1
        if j < len(sim) and sim.kind[j] == "earth_out" and src[j] == EVENT_HORIZON and sim.set_id[j] == sim.set_id[i]:
            pairs.append((i, j))
    assert len(pairs) >= 50, f"only {len(pairs)} horizon-to-horizon pulses"
    i, j = np.array(pairs).T
    t_in, t_out = sim.t_true[i], sim.t_true[j]
    t_mid = 0.5 * (t_in + t_out)
    k = ExplorerSpin.angular_momentum_axis(p, t_mid)                        # spin-plane normal
    d = -_positions_km(scenario.orbit, np.concatenate([t_mid, t_mid - 1.0, t_mid + 1.0])).reshape(3, -1, 3)
    d /= EARTH_RADIUS_KM                                                     # spacecraft -> Earth, Earth radii
    r_km = np.linalg.norm(d[0], axis=-1) * EARTH_RADIUS_KM
    rho = np.arccos(np.sqrt(1.0 - (EARTH_RADIUS_KM / r_km) ** 2))           # Moore, Appendix IV
    e = d[0] / np.linalg.norm(d[0], axis=-1, keepdims=True)
    cos_beta = np.sqrt(1.0 - np.sum(e * k, axis=-1) ** 2)
    a, b = (x - np.sum(x * k, axis=-1, keepdims=True) * k for x in (d[1], d[2]))
    earth_rate = np.degrees(np.arctan2(np.sum(np.cross(a, b) * k, axis=-1), np.sum(a * b, axis=-1))) / 2.0
    alpha = np.radians(scenario.earth_field_radius_deg)
    chord_deg = 2.0 * np.degrees(np.arccos(np.cos(rho + alpha) / cos_beta))
    expected = chord_deg / (p["sdot_deg_s"] - earth_rate)                  # Earth azimuth rate ~0.07 deg/s
    # the neglected terms are second order in the Earth's motion: < 1 us for 3 s pulses
    error = (t_out - t_in) - expected
    assert np.all(np.abs(error) < 1e-5), f"duration - chord: max {np.abs(error).max() * 1e6:.2f} us"
    assert np.all(np.abs(earth_rate) > 0.02), earth_rate                    # the correction matters (> 1 ms)


def test_amplitudes_follow_cosine_and_drifting_calibration(day):
    """Flat spin, no roll: at the spike the telescope is the Sun's projection on the
    spin plane, so cos(angle) = (1 - (p . S)^2)^(1/2), p the angular momentum."""
    scenario, sim = day
    p = scenario.params()
    sun_rows = np.flatnonzero(sim.kind == "sun")
    sets = {s["set"]: np.array(s["sun_unit"]) for s in sim.truth["sets"]}
    t = sim.t_true[sun_rows]
    k = ExplorerSpin.angular_momentum_axis(p, t)
    S = np.array([sets[s] for s in sim.set_id[sun_rows]])
    cos_angle = np.sqrt(1.0 - np.sum(k * S, axis=-1) ** 2)
    assert np.allclose(cos_angle, sim.cos_angle[sun_rows], atol=1e-9)
    gain = scenario.sun_gain * (1.0 + scenario.sun_gain_drift_per_day * t / 86400.0)
    ratio = sim.amplitude[sun_rows] / (gain * cos_angle**scenario.sun_cal_exponent)
    n, sigma = ratio.size, scenario.amplitude_sigma
    assert abs(ratio.mean() - 1.0) < 4.0 * sigma / np.sqrt(n), f"mean ratio {ratio.mean():.5f} (n={n})"
    lo, hi = _chi2_bounds(n)
    chi2 = np.sum((ratio - 1.0) ** 2) / sigma**2
    assert lo < chi2 < hi, f"amplitude scatter {ratio.std():.4f} against {sigma} (chi2 {chi2:.1f}, n {n})"
    # the drift shows: the day's last spikes are ~2 % weaker than the first at the same angle
    assert gain[-1] / gain[0] < 0.985, gain[-1] / gain[0]


@pytest.mark.parametrize("event,key", [(EVENT_SUN, "sun_sigma_ms"), (EVENT_HORIZON, "earth_sigma_ms"),
                                       (EVENT_TERMINATOR, "terminator_sigma_ms")])
def test_timing_noise_matches_configured_sigma(day, event, key):
    scenario, sim = day
    rows = _source(sim) == event
    r = sim.t[rows] - sim.t_true[rows]
    n, sigma = r.size, getattr(scenario, key) * 1e-3
    assert n >= 20, f"only {n} {event} rows"
    lo, hi = _chi2_bounds(n)
    chi2 = np.sum(r**2) / sigma**2
    assert lo < chi2 < hi, f"{event}: rms {1e3 * np.sqrt(np.mean(r**2)):.2f} ms against {sigma * 1e3} ms (n {n})"
    assert abs(r.mean()) < 4.0 * sigma / np.sqrt(n), f"{event}: mean {r.mean() * 1e3:.3f} ms"


def test_no_earth_pulses_over_the_night_side(day):
    """Every point the spacecraft sees lies within lambda = acos(r0/r) of the
    sub-spacecraft point, so if the Sun is more than lambda below the horizon
    there (at both ends of the set), no lit Earth is in view; if it is more than
    lambda above, all of the visible disk is lit and every edge is a horizon."""
    scenario, sim = day
    src = _source(sim)
    night = lit = 0
    sets = sim.truth["sets"]
    ends = _positions_km(scenario.orbit, [t for info in sets for t in (info["start_s"], info["end_s"])])
    for n, info in enumerate(sets):
        r = ends[2 * n:2 * n + 2]
        sun = np.array(info["sun_unit"])
        elev = 90.0 - np.degrees(np.arccos(r @ sun / np.linalg.norm(r, axis=-1)))
        cap = np.degrees(np.arccos(EARTH_RADIUS_KM / np.linalg.norm(r, axis=-1)))
        rows = (sim.set_id == info["set"]) & (sim.kind != "sun")
        if np.all(elev < -cap):
            night += 1
            assert not np.any(rows), f"set {info['set']}: {rows.sum()} earth edges at sun elevation {elev}"
        elif np.all(elev > cap):
            lit += 1
            assert np.sum(rows) >= 2 * scenario.rotations_per_set - 2, f"set {info['set']}: {rows.sum()} edges"
            assert np.all(src[rows] == EVENT_HORIZON), f"set {info['set']}: terminator edge on a fully lit disk"
    assert night >= 5 and lit >= 5, (night, lit)


def test_same_seed_same_record():
    scenario = dataclasses.replace(load_scenario("explorer11"), n_sets=2)
    a, b, c = simulate_explorer(scenario, 5), simulate_explorer(scenario, 5), simulate_explorer(scenario, 6)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.kind, b.kind) and a.source == b.source
    assert np.array_equal(a.amplitude, b.amplitude, equal_nan=True)
    assert a.truth_document() == b.truth_document()
    # another seed: the same events (geometry does not depend on it), other noise
    assert np.array_equal(a.events["t"], c.events["t"]) and a.events["t"].size >= 15
    assert not np.array_equal(a.t, c.t)


def test_tape_round_trips_and_cli(tmp_path, capsys):
    tape_path, truth_path = tmp_path / "e.csv", tmp_path / "e.json"
    rc = main(["simulate", "explorer11", "--seed", "3", "--sets", "2", "--out", str(tape_path),
               "--truth", str(truth_path)])
    assert rc == 0, capsys.readouterr().err
    tape = read_tape(tape_path)
    assert tape.metadata["sensor"] == "sun-earth" and tape.metadata["spacecraft"] == "Explorer XI"
    scenario = dataclasses.replace(load_scenario("explorer11"), n_sets=2)
    sim = simulate_explorer(scenario, 3)
    assert np.array_equal(tape.t, sim.t) and np.array_equal(tape.kind, sim.kind.astype(str))
    assert np.array_equal(tape.amplitude, sim.amplitude, equal_nan=True)
    assert np.all(np.isnan(tape.amplitude) == (tape.kind != "sun"))
    doc = json.loads(truth_path.read_text())
    assert doc["format"] == "spintrack-truth/1" and len(doc["rows"]) == len(tape)
    assert all((r["source"] == EVENT_SUN) == (k == "sun") for r, k in zip(doc["rows"], tape.kind))
    for key in ExplorerSpin.parameters + ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent",
                                          "earth_field_radius_deg", "ra_deg", "dec_deg"):
        assert key in doc["parameters"], key
    assert "explorer11: 2 data sets" in capsys.readouterr().err


def test_bad_scenario_key_exits_2_with_line(tmp_path, capsys):
    lines = (data_dir() / "scenarios" / "explorer11.toml").read_text().splitlines()
    index = next(i for i, l in enumerate(lines) if l.startswith("spin_rpm"))
    lines.insert(index + 1, "spin_rmp = 10.0")
    bad = tmp_path / "bad.toml"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "x.csv"
    assert main(["simulate", str(bad), "--seed", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:{index + 2}:" in err and "spin_rmp" in err, err
    assert not out.exists()
    # a slit-scanner-only option is refused for this scenario
    assert main(["simulate", "explorer11", "--seed", "1", "--noise-rate", "5", "--out", str(out)]) == 2
    assert not out.exists()
