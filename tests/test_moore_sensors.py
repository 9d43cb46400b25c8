"""Explorer XI sensors and Moore's direct solution (seed 000) against analytic geometry."""
import numpy as np
import pytest

from spintrack.filters.explorer.moore_direct import (RotationData, rotation_data_from_events, solve_rotation, solve_rotations)
from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params, precession_rate_deg_day
from spintrack.models.explorer_orbit import EARTH_RADIUS_KM, Orbit, earth_vector_er
from spintrack.models.frames import angular_separation_deg, ra_dec_to_axis
from spintrack.models.sensors.earth_sensor import HORIZON, TERMINATOR, EarthSensor, apparent_radius_deg
from spintrack.models.sensors.sun_sensor import CALIBRATION_DEFAULTS, SunSensor, cos_from_amplitude

# Equatorial spin plane: p = k1, telescope o(t) = (cos s, sin s, 0), s = s0 + 60 t.
FLAT = explorer_params(ra_deg=0.0, dec_deg=90.0, s0_deg=-100.0)


def test_apparent_earth_radius_from_sin_rho():
    # sin rho = r0/r (tangent line of sight) -> cos rho = (1 - (r0/r)^2)^(1/2), Moore App. IV
    r = EARTH_RADIUS_KM + np.array([220.0, 1040.0])
    rho = apparent_radius_deg(r)
    moore = np.degrees(np.arccos(np.sqrt(1.0 - (EARTH_RADIUS_KM / r) ** 2)))
    assert np.allclose(rho, moore, atol=1e-10), (rho, moore)
    # independent: half-angle of the tangent cone from the tangent length sqrt(r^2 - r0^2)
    tangent = np.degrees(np.arctan2(EARTH_RADIUS_KM, np.sqrt(r**2 - EARTH_RADIUS_KM**2)))
    assert np.allclose(rho, tangent, atol=1e-10)
    assert abs(rho[0] - 75.163) < 1e-3 and abs(rho[1] - 59.294) < 1e-3, rho


def test_sun_in_spin_plane_transits_at_its_azimuth():
    az = 37.0
    sun = ra_dec_to_axis(az, 0.0)
    ev = SunSensor().predict_transits(FLAT, [sun], 0.0, 20.0)
    expected = (az - FLAT["s0_deg"]) / 60.0 + 6.0 * np.arange(3)      # 2.283, 8.283, 14.283 s
    assert ev["t"].size == 3, ev["t"]
    assert np.allclose(ev["t"], expected, atol=1e-9), ev["t"] - expected
    assert np.allclose(ev["cos_angle"], 1.0, atol=1e-12) and np.allclose(ev["amplitude"], 1.0, atol=1e-12)


def test_sun_amplitude_follows_calibration_and_drift():
    elev = 35.0
    sun = ra_dec_to_axis(80.0, elev)                      # 35 deg from the spin plane
    p = dict(FLAT, sun_gain=2.0, sun_gain_drift_per_day=-0.5, sun_cal_exponent=1.0)
    ev = SunSensor().predict_transits(p, [sun], 0.0, 43200.0 / 1000)
    assert np.allclose(ev["t"], (80.0 - FLAT["s0_deg"]) / 60.0 + 6.0 * np.arange(ev["t"].size), atol=1e-9)
    expected = 2.0 * (1.0 - 0.5 * ev["t"] / 86400.0) * np.cos(np.radians(elev))
    assert np.allclose(ev["amplitude"], expected, rtol=1e-12), ev["amplitude"] / expected
    back = np.asarray(cos_from_amplitude({k: p[k] for k in CALIBRATION_DEFAULTS}, ev["t"], ev["amplitude"]))
    assert np.allclose(back, np.cos(np.radians(elev)), atol=1e-12)
    # the Sun 70 deg from the spin plane is outside the 120 deg fan
    assert SunSensor().predict_transits(FLAT, [ra_dec_to_axis(80.0, 70.0)], 0.0, 20.0)["t"].size == 0


def test_roll_shifts_spike_and_varies_consecutive_amplitudes():
    elev = 30.0
    sun = ra_dec_to_axis(50.0, elev)
    p = dict(FLAT, roll_amplitude_deg=3.0, roll_rate_deg_s=47.0)   # not commensurate with the 60 deg/s spin
    ev = SunSensor().predict_transits(p, [sun], 0.0, 30.0)
    t_true = (50.0 - FLAT["s0_deg"]) / 60.0 + 6.0 * np.arange(ev["t"].size)
    shift_deg = 60.0 * (ev["t"] - t_true)
    # a fan rolled by r about the boresight (normal cos r j4 + sin r k4) meets the
    # Sun at elevation e when cos r cos e sin(-shift) + sin r sin e = 0
    # (spherical trigonometry), i.e. sin(shift) = tan(r) tan(e)
    roll = np.asarray(ExplorerSpin.roll_deg(p, ev["t"]))
    predicted = np.degrees(np.arcsin(np.tan(np.radians(roll)) * np.tan(np.radians(elev))))
    assert np.all(np.abs(shift_deg - predicted) < 1e-7), shift_deg - predicted
    # the spike's cosine is i4 . S = cos e cos(shift): it changes from spike to spike
    amp_expected = np.cos(np.radians(elev)) * np.cos(np.radians(shift_deg))
    assert np.allclose(ev["amplitude"], amp_expected, atol=1e-10), ev["amplitude"] - amp_expected
    assert np.ptp(ev["amplitude"]) > 1e-4, np.ptp(ev["amplitude"])   # 2.9e-4 at 3 deg of roll


def _two_edges(sensor, params, d, sun, t0, t1):
    return sensor.predict_transits(params, lambda t: np.broadcast_to(d, (np.size(t), 3)), t0, t1, sun_unit=sun)


def test_earth_horizon_edges_against_spherical_trigonometry():
    # spacecraft at 600 km, Earth centre at azimuth 20, 15 deg below the spin plane;
    # Sun behind the spacecraft, so the whole visible disk is lit
    r = EARTH_RADIUS_KM + 600.0
    az_e, dec_e = 20.0, -15.0
    e = ra_dec_to_axis(az_e, dec_e)
    d = e * r / EARTH_RADIUS_KM
    sensor = EarthSensor()
    ev = _two_edges(sensor, FLAT, d, -e, 0.0, 6.0)
    rho = apparent_radius_deg(r)
    # right spherical triangle: cos(rho + alpha) = cos(dec_e) cos(s - az_e)
    half = np.degrees(np.arccos(np.cos(np.radians(rho + 5.0)) / np.cos(np.radians(dec_e))))
    expected = np.array([(az_e - half - FLAT["s0_deg"]) / 60.0, (az_e + half - FLAT["s0_deg"]) / 60.0])
    assert list(ev["kind"]) == ["earth_in", "earth_out"] and list(ev["channel"]) == [HORIZON, HORIZON]
    assert np.allclose(ev["t"], expected, atol=1e-9), ev["t"] - expected


def test_earth_terminator_edge_against_spherical_trigonometry():
    # Earth centre on the scan at azimuth 0; Sun at azimuth 90 in the spin plane:
    # the terminator is the plane y = 0 through the spacecraft, i.e. the sky's
    # great circle through e perpendicular to the scan, lit side y > 0
    r = EARTH_RADIUS_KM + 400.0
    d = np.array([1.0, 0.0, 0.0]) * r / EARTH_RADIUS_KM
    sun = np.array([0.0, 1.0, 0.0])
    p = explorer_params(ra_deg=0.0, dec_deg=90.0, s0_deg=-150.0)
    ev = _two_edges(EarthSensor(), p, d, sun, 0.0, 6.0)
    rho = apparent_radius_deg(r)
    # the field (radius 5) reaches the terminator great circle at s = -5, leaves the lit limb at s = rho + 5
    expected = np.array([(-5.0 + 150.0) / 60.0, (rho + 5.0 + 150.0) / 60.0])
    assert list(ev["kind"]) == ["earth_in", "earth_out"], ev["kind"]
    assert list(ev["channel"]) == [TERMINATOR, HORIZON], ev["channel"]
    assert np.allclose(ev["t"], expected, atol=1e-6), ev["t"] - expected
    # the classifier finds the same kinds from the times alone
    chan, resid = EarthSensor().classify_edges(p, ev["t"], lambda t: np.broadcast_to(d, (np.size(t), 3)), sun)
    assert list(chan) == [TERMINATOR, HORIZON], resid


def test_precession_rate_and_frame_motion():
    p = explorer_params(ra_deg=120.0, dec_deg=-20.0, precession_deg_day=1.0, precession_direction_deg=30.0)
    assert abs(precession_rate_deg_day(p) - 1.0) < 1e-12
    # the axis starts moving at 1 deg/day (xi is linear in time, so the path is not
    # quite a great circle: over a whole day it covers 1.0017 deg here)
    moved = angular_separation_deg(ExplorerSpin.angular_momentum_axis(p, 0.0),
                                   ExplorerSpin.angular_momentum_axis(p, 864.0))
    assert abs(moved - 0.01) < 1e-6, moved
    # the telescope stays perpendicular to p without nutation
    t = np.linspace(0.0, 100.0, 7)
    o = ExplorerSpin.telescope_axis(p, t)
    assert np.max(np.abs(np.sum(o * ExplorerSpin.angular_momentum_axis(p, t), axis=-1))) < 1e-12


def _random_case(rng, min_sep_deg=20.0):
    """Exact Appendix III data for a random p, Sun and Earth (rigid flat spin)."""
    while True:
        p, s, e = (v / np.linalg.norm(v) for v in rng.normal(size=(3, 3)))
        sep = angular_separation_deg(s, e)
        a, b = p @ s, p @ e
        if min_sep_deg < sep < 180.0 - min_sep_deg and abs(a) < 0.85 and abs(b) < 0.5:
            break
    rho = 65.0
    half = np.degrees(np.arccos(np.cos(np.radians(rho + 5.0)) / np.sqrt(1.0 - b * b)))
    from spintrack.filters.explorer.moore_direct import separation_about_deg

    sep_spin = separation_about_deg(p, s, e)
    t2 = sep_spin / 60.0
    data = RotationData(t_sun=0.0, sun_cos=float(np.sqrt(1 - a * a)), t_earth_in=t2 - half / 60.0,
                        t_earth_out=t2 + half / 60.0, spin_rate_deg_s=60.0, sun_unit=s, earth_unit=e,
                        earth_rho_deg=rho)
    return p, data


def test_direct_solution_candidates_contain_truth():
    rng = np.random.default_rng(7)
    n, found, refined = 300, 0, []
    for _ in range(n):
        p, data = _random_case(rng)
        sol = solve_rotation(data)
        fit = np.abs(sol.separation_residual_deg) < 1e-6
        found += bool(np.any(angular_separation_deg(sol.candidates[fit], p) < 1e-6))
        if angular_separation_deg(sol.candidates[sol.chosen], p) < 1e-6:
            # exact data: a' = a and b' = b, so the three determinations coincide with the truth
            refined.append(float(np.max(angular_separation_deg(sol.determinations, p))))
    assert found / n >= 0.99, f"truth among the fitting candidates in {found}/{n}"
    assert len(refined) > n // 4 and max(refined) < 1e-6, (len(refined), max(refined))


def test_one_rotation_leaves_the_reflected_axis():
    rng = np.random.default_rng(3)
    p, data = _random_case(rng)
    sol = solve_rotation(data)
    s, e = data.sun_unit, data.earth_unit
    n = np.cross(s, e) / np.linalg.norm(np.cross(s, e))
    mirror = -(p - 2 * (p @ n) * n)
    fit = sol.candidates[np.abs(sol.separation_residual_deg) < 1e-6]
    assert np.any(angular_separation_deg(fit, mirror) < 1e-6), "the reflected axis fits the data too"
    assert sol.degenerate and sol.margin_deg < 1e-6, (sol.margin_deg, sol.reasons)


@pytest.fixture(scope="module")
def simulated_pass():
    """Sun spikes and earth pulses over 200 s from the sensor models (noise-free)."""
    orbit = Orbit.nominal(raan_deg=40.0, argp_deg=10.0)
    earth = lambda t: earth_vector_er(orbit, np.atleast_1d(t))  # noqa: E731
    p = explorer_params(ra_deg=100.0, dec_deg=30.0, precession_deg_day=1.0, s0_deg=10.0)
    sun = ra_dec_to_axis(140.0, 10.0)
    spikes = SunSensor().predict_transits(p, [sun], 0.0, 200.0)
    pulses = EarthSensor().predict_transits(p, earth, 0.0, 200.0, sun_unit=sun)
    return p, sun, earth, spikes, pulses


def _rotations(sim, rng=None, edge_sigma_s=0.0, amp_frac=0.0):
    p, sun, earth, spikes, pulses = sim
    spikes = dict(spikes)
    pulses = dict(pulses)
    if rng is not None:
        spikes["t"] = spikes["t"] + rng.normal(0.0, edge_sigma_s, spikes["t"].size)
        spikes["amplitude"] = spikes["amplitude"] * (1.0 + rng.normal(0.0, amp_frac, spikes["t"].size))
        pulses["t"] = pulses["t"] + rng.normal(0.0, edge_sigma_s, pulses["t"].size)
    cal = dict(CALIBRATION_DEFAULTS)
    return rotation_data_from_events(spikes, pulses, p["sdot_deg_s"], lambda t: sun, lambda t: earth(t)[0],
                                     lambda t, A: float(cos_from_amplitude(cal, t, A)))


def test_direct_solution_recovers_simulated_axis_noise_free(simulated_pass):
    p = simulated_pass[0]
    rots = _rotations(simulated_pass)
    assert len(rots) >= 20, len(rots)
    ms = solve_rotations(rots)
    truth = ExplorerSpin.angular_momentum_axis(p, 100.0)
    err = float(angular_separation_deg(ms.axis, truth))
    # residual errors: the Earth moves ~0.02 deg during a pulse (mid-pulse is not quite the transit)
    assert err < 0.1, f"axis error {err:.4f} deg, scatter {ms.scatter_deg:.4f}"
    assert not ms.degenerate and ms.support == len(rots), ms.reasons


def test_direct_solution_with_noise_scatter_is_honest(simulated_pass):
    p = simulated_pass[0]
    rng = np.random.default_rng(11)
    rots = _rotations(simulated_pass, rng, edge_sigma_s=0.003, amp_frac=0.03)
    ms = solve_rotations(rots)
    truth = ExplorerSpin.angular_momentum_axis(p, 100.0)
    per_rot = np.array([angular_separation_deg(s.axis, ExplorerSpin.angular_momentum_axis(p, r.t_earth))
                        for s, r in zip(ms.per_rotation, rots)])
    err = float(angular_separation_deg(ms.axis, truth))
    # 3 % amplitude noise at a Sun 42 deg from the spin plane moves a by ~0.03 cos^2/sin: ~2 deg per
    # rotation; the mean of N rotations should be within 3 sigma/sqrt(N) of the truth
    rms = float(np.sqrt(np.mean(per_rot**2)))
    assert err < 3.0 * rms / np.sqrt(len(rots)) + 0.1, f"mean error {err:.3f} deg, per-rotation rms {rms:.3f}"
    assert rms < 5.0, f"per-rotation rms {rms:.3f} deg: far beyond the 20 deg field's needs?"
