"""The Moon's position from egress transits with the spacecraft known (seed 001, Ch. 4 II.B.4).

Independent references: a Moon displaced by a *known* correction (a
constant offset folded into DE421's Chebyshev coefficients and checked
with :func:`spintrack.models.orbit.measurements.moon_egress_constraint`; an orbit
correction checked by integrating the Moon's equations with scipy), exact
recovery without noise, and the estimation error against the reported
covariance with seeded 5 us noise.

To stay fast the spacecraft here rides the geostationary point (an
Earth-fixed point at -47 deg; skyfield, no propagation: its positions are
"known" whatever they are) and the transits come from the closed-form
crossing geometry (:func:`spintrack.models.sensors.slit_scanner.slit_phase_deg`) refined by the
egress kernel with the displaced Moon.
"""
import numpy as np
import pytest
from scipy import integrate, stats

from spintrack.filters.navigation import moon_position as MP
from spintrack.filters.navigation.differential_correction import NavObservations
from spintrack.models.ephemeris import apparent_body
from spintrack.models.frames import H_matrix
from spintrack.models.jaxconfig import jnp
from spintrack.models.orbit import measurements as M
from spintrack.models.orbit.forces import GM_SUN_KM3_S2, ChebyshevTable
from spintrack.models.orbit.geostationary import geostationary_state
from spintrack.models.orbit.integrate import Trajectory
from spintrack.models.orbit.simulate_nav import ARC_1968, TABLE_4_III_FIRST, day_attitude, tdb_seconds_after
from spintrack.models.sensors.slit_scanner import SlitScanner, slit_phase_deg
from spintrack.models.timescales import time_from_utc, timescale

EPOCH_UTC = "1968-09-25T00:00:00Z"
WINDOWS = ARC_1968[:3]
SETS_PER_WINDOW = 4
SIGMA_US = 5.0


def _geo_trajectory(epoch, days):
    """Nodes every 300 s of the -47 deg geostationary point (GCRS), centripetal acceleration."""
    tau = np.arange(-3600.0, days * 86400.0 + 3600.0, 300.0)
    x = geostationary_state(timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0), -47.0)
    r, v = x[:, :3], x[:, 3:]
    a = -(np.sum(v * v, axis=1) / np.sum(r * r, axis=1))[:, None] * r
    return Trajectory(jnp.asarray(tau), jnp.asarray(x), jnp.asarray(a))


@pytest.fixture(scope="module")
def setup():
    """Guesses of the egress times (slits 1-3, every scan of SETS_PER_WINDOW 25-scan sets a night)."""
    rng = np.random.default_rng(2025)
    epoch = time_from_utc(EPOCH_UTC)
    traj = _geo_trajectory(epoch, 3)
    tables = M.moon_tables(epoch, -86400.0, 4 * 86400.0)
    sensor = SlitScanner()
    cols = {k: [] for k in ("t", "tau", "slit", "att", "zeta", "day", "set")}
    key = 0
    for date, h0, h1 in WINDOWS:
        period = 360.0 / TABLE_4_III_FIRST[date][2]
        for t0 in np.linspace(h0 * 3600.0, h1 * 3600.0 - 30.0, SETS_PER_WINDOW):
            key += 1
            p = day_attitude(date, rng.uniform(0.0, 360.0))
            tau_mid = float(tdb_seconds_after(epoch, time_from_utc(f"{date}T00:00:00Z", t0 + 7.0)))
            x = geostationary_state(timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau_mid / 86400.0), -47.0)
            u, d = apparent_body("moon", time_from_utc(f"{date}T00:00:00Z", t0 + 7.0), x[:3], x[3:])
            s3 = np.asarray(H_matrix(p["xi1_deg"], p["xi2_deg"])) @ np.ravel(u)
            z, a = np.degrees(np.arccos(s3[2])), np.degrees(np.arctan2(s3[1], s3[0]))
            zeta = sensor.half_width_rad(p["sigma_deg"])
            offset = np.sin(np.arcsin(M.MOON_RADIUS_KM / float(np.ravel(d)[0])) + zeta)
            phi, _, vis = slit_phase_deg(z, p["sigma_deg"], p["gamma_deg"], p["epsilon_deg"],
                                         sensor.optical_axis_offset_deg, sensor.field_halfwidth_deg, offset)
            assert vis.all(), f"the Moon is in the field on {date} (Table 4-VIII)"
            for j in range(3):
                first = ((a - phi[0, j] - p["s0_deg"]) % 360.0) / p["sdot_deg_s"]
                t = first + period * np.arange(np.ceil((t0 - first) / period), np.floor((t0 + 25 * period - first) / period))
                cols["t"].extend(t)
                cols["slit"].extend([j + 1] * t.size)
                cols["att"].extend([[p[k] for k in M.ATTITUDE_KEYS]] * t.size)
                cols["zeta"].extend([zeta] * t.size)
                cols["day"].extend([date] * t.size)
                cols["set"].extend([key] * t.size)
                cols["tau"].extend(tdb_seconds_after(epoch, time_from_utc(f"{date}T00:00:00Z", t)))
    guess = NavObservations(cols["t"], cols["tau"], cols["slit"], np.asarray(cols["att"]), cols["zeta"],
                            cols["day"], cols["set"], SIGMA_US)
    return epoch, traj, tables, guess


def _displaced(setup, correction, p_true, noise_us=0.0, seed=0):
    """Observations of a Moon displaced by ``correction`` with parameters ``p_true`` (Newton twice)."""
    epoch, traj, tables, g = setup
    t, tau = g.t.copy(), g.tau_s.copy()
    for _ in range(2):
        off = correction.offset_km(p_true, tau, g.day)
        t_new, _ = MP.egress_times_with_offset(traj, tables, g.attitude, t, tau, g.slit - 1, g.zeta_rad, off)
        tau, t = tau + (t_new - t), t_new
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, noise_us * 1e-6, t.size)
    return NavObservations(t + noise, tau + noise, g.slit, g.attitude, g.zeta_rad, g.day, g.set_key, SIGMA_US)


def test_offset_kernel_matches_shifted_ephemeris(setup):
    """Egress times for a constant 500 km offset satisfy the egress condition of
    measurements.moon_egress_constraint evaluated with DE421's Chebyshev series shifted by that
    offset (|h / (dh/dt)| < 1 ns), and dt_c/d(offset) agrees with central differences."""
    epoch, traj, tables, g = setup
    off = np.array([500.0, -300.0, 200.0])
    corr = MP.make_correction("constant", g, epoch)
    obs = _displaced(setup, corr, off)
    coef = np.array(tables.moon.coefficients_km)
    coef[:, 0, :] += off
    shifted = M.MoonTables(ChebyshevTable(tables.moon.t_start_s, tables.moon.segment_s, coef), tables.earth_velocity)
    from spintrack.models.orbit.integrate import interpolate_state

    def h(i, dt):
        """The egress function of measurements.py (moon_apparent_jit) with the shifted tables."""
        x = np.asarray(interpolate_state(traj, obs.tau_s[i] + dt))
        m, d = M.moon_apparent_jit(shifted, obs.tau_s[i] + dt, jnp.asarray(x[:3]), jnp.asarray(x[3:]))
        n = np.asarray(M.slit_normal(jnp.asarray(obs.attitude[i]), obs.t[i] + dt, int(obs.slit[i]) - 1))
        return float(n @ np.asarray(m)) + np.sin(np.arcsin(M.MOON_RADIUS_KM / float(d)) + obs.zeta_rad[i])

    worst = 0.0
    for i in np.arange(0, len(obs), max(1, len(obs) // 10)):
        rate = (h(i, 1e-5) - h(i, -1e-5)) / 2e-5
        worst = max(worst, abs(h(i, 0.0) / rate))
    assert worst < 1e-9, f"egress condition with the shifted ephemeris off by {worst * 1e9:.3f} ns"
    # partials vs central differences (1 km steps)
    sel = np.arange(0, len(obs), 9)
    _, g0 = MP.egress_times_with_offset(traj, tables, obs.attitude[sel], obs.t[sel], obs.tau_s[sel],
                                        obs.slit[sel] - 1, obs.zeta_rad[sel], np.tile(off, (sel.size, 1)))
    fd = []
    for e in np.eye(3):
        tp, _ = MP.egress_times_with_offset(traj, tables, obs.attitude[sel], obs.t[sel], obs.tau_s[sel],
                                            obs.slit[sel] - 1, obs.zeta_rad[sel], np.tile(off + e, (sel.size, 1)))
        tm, _ = MP.egress_times_with_offset(traj, tables, obs.attitude[sel], obs.t[sel], obs.tau_s[sel],
                                            obs.slit[sel] - 1, obs.zeta_rad[sel], np.tile(off - e, (sel.size, 1)))
        fd.append((tp - tm) / 2.0)
    fd = np.stack(fd, axis=1)
    rel = np.max(np.abs(fd - g0)) / np.max(np.abs(g0))
    assert rel < 1e-4, f"dt_c/d offset differs from central differences by {rel:.2e} (relative)"


def test_moon_transition_matches_nonlinear_integration(setup):
    """Phi(tau, tau_ref) p vs the difference of two scipy integrations of the Moon's geocentric
    equations (Earth-Moon point mass + the Sun's tide along DE421) from DE421's state +- p: the
    linear map is right to the second-order remainder (|p| = 100 km, 10 m/s)."""
    epoch = setup[0]
    from spintrack.filters.navigation.moon_position import _de421_geocentric, _mu
    from spintrack.models.ephemeris import BODY_NAMES, ephemeris

    tau_ref, tau_end = 1.5 * 86400.0, 4.0 * 86400.0
    tr = MP.moon_transition(epoch, tau_ref, 0.0, tau_end)
    eph = ephemeris()
    t_ref = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau_ref / 86400.0)
    vec = (eph[BODY_NAMES["moon"]] - eph["earth"]).at(t_ref)
    x_ref = np.concatenate([vec.position.km, vec.velocity.km_per_s])
    mu = _mu()

    def rhs(tau, x):
        sun = _de421_geocentric(epoch, np.array([tau]), "sun")[0]
        d = x[:3] - sun
        a = -mu * x[:3] / np.linalg.norm(x[:3]) ** 3 - GM_SUN_KM3_S2 * (d / np.linalg.norm(d) ** 3
                                                                           + sun / np.linalg.norm(sun) ** 3)
        return np.concatenate([x[3:], a])

    p = np.array([100.0, -60.0, 40.0, 0.01, -0.005, 0.004])
    taus = np.array([0.0, tau_end])
    ends = []
    for sign in (1.0, -1.0):
        out = []
        for t_end in taus:
            sol = integrate.solve_ivp(rhs, (tau_ref, t_end), x_ref + sign * p, method="DOP853", rtol=1e-12, atol=1e-9)
            out.append(sol.y[:, -1])
        ends.append(np.array(out))
    diff = 0.5 * (ends[0] - ends[1])
    lin = np.einsum("nij,j->ni", tr(taus), p)
    err = np.max(np.abs(diff[:, :3] - lin[:, :3]))
    size = np.max(np.abs(lin[:, :3]))
    # the central difference cancels the second order: what is left is third order, ~(|p|/r)^2 ~ 1e-7
    assert err < 1e-4 * size, f"Phi p off by {err:.3e} km of {size:.1f} km"


@pytest.mark.parametrize("model, p_true", [
    ("per-day", np.array([300.0, -200.0, 150.0, -120.0, 250.0, 80.0, 40.0, -90.0, -300.0])),
    ("orbit", np.array([300.0, -200.0, 150.0, 1e-3, 2e-3, -1e-3])),
])
def test_noise_free_recovery_from_thousands_of_km(setup, model, p_true):
    """Noise-free transits of a displaced Moon, solved from DE421 offset by ~3000 km the other way
    (the report: "initial guesses, several 1000 km from the solution led to the right solution"):
    the displacement comes back to < 1 m."""
    epoch, traj, tables, g = setup
    corr = MP.make_correction(model, g, epoch)
    obs = _displaced(setup, corr, p_true)
    start = -p_true * (3000.0 / np.max(np.abs(p_true[:3])))
    sol = MP.solve_moon_position(obs, traj, epoch, tables=tables, correction=corr, p0=start)
    assert sol.converged, sol.reason
    pos = np.max(np.abs(sol.offset_km(obs.tau_s, obs.day) - corr.offset_km(p_true, obs.tau_s, obs.day)))
    assert pos < 1e-3, f"Moon position recovered to {pos:.2e} km ({sol.iterations} iterations)"
    assert sol.rms_residual_us < 0.01, f"rms {sol.rms_residual_us:.4f} us"


@pytest.mark.parametrize("model", ["per-day", "orbit"])
def test_noisy_recovery_within_covariance(setup, model):
    """5 us noise: every parameter within 3 sigma of the reported covariance, the normalised error
    below chi2(P) 99.9 %, and the Moon's position error at each transit within 3 sigma of B P B^T."""
    epoch, traj, tables, g = setup
    corr = MP.make_correction(model, g, epoch)
    p_true = (np.array([300.0, -200.0, 150.0] * 3) if model == "per-day"
              else np.array([300.0, -200.0, 150.0, 1e-3, 2e-3, -1e-3]))
    obs = _displaced(setup, corr, p_true, noise_us=SIGMA_US, seed=17 if model == "orbit" else 18)
    sol = MP.solve_moon_position(obs, traj, epoch, tables=tables, correction=corr)
    assert sol.converged, sol.reason
    err = sol.values - p_true
    z = err / sol.sigma
    assert np.max(np.abs(z)) < 3.0, f"normalised parameter errors {np.round(z, 2)}"
    q = float(err @ np.linalg.solve(sol.covariance, err))
    assert q < stats.chi2.ppf(0.999, err.size), f"normalised error {q:.2f} (P={err.size})"
    d = sol.offset_km(obs.tau_s, obs.day) - corr.offset_km(p_true, obs.tau_s, obs.day)
    s = np.sqrt(np.einsum("nii->ni", sol.position_covariance(obs.tau_s, obs.day)))
    assert np.max(np.abs(d / s)) < 3.0, f"position error / sigma up to {np.max(np.abs(d / s)):.2f}"
    rel = sol.rms_residual_us / SIGMA_US - 1.0
    assert abs(rel) < 4.0 / np.sqrt(2 * sol.n_used), f"rms {sol.rms_residual_us:.3f} us vs {SIGMA_US} (n={sol.n_used})"
