"""Moon-egress navigation (seed 001, Ch. 4): measurement model, partials, differential correction.

References independent of the code under test: skyfield's apparent Moon
(``spintrack.models.ephemeris.apparent_body``), central finite differences, the truth
of seeded simulations (noise-free: exact recovery; noisy: the chi-square
distribution of the estimation error under the reported covariance).
"""
import numpy as np
import pytest
from scipy import stats

from spintrack.filters.navigation import differential_correction as N
from spintrack.models import ephemeris as eph
from spintrack.models.jaxconfig import jnp
from spintrack.models.orbit import measurements as M
from spintrack.models.orbit import simulate_nav as S
from spintrack.models.orbit.integrate import interpolate_state, propagate_orbit
from spintrack.models.timescales import time_from_utc, timescale

WINDOWS = S.ARC_1968[:3]          # 25-27 Sept 1968 (Table 4-VIII)
PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])   # km, km/s


@pytest.fixture(scope="module")
def clean():
    return S.simulate_moon_navigation(S.NavScenario(windows=WINDOWS, set_interval_s=600.0, sigma_us=0.0), 11)


@pytest.fixture(scope="module")
def noisy(clean):
    """The same transits with 5 us Gaussian noise (seeded), as the simulator's Moon sigma."""
    rng = np.random.default_rng(5)
    obs = N.observations_from_simulation(clean, sigma_us=5.0)
    obs.t = obs.t + rng.normal(0.0, 5e-6, len(obs))
    return obs


def _epoch(sim):
    return time_from_utc(sim.orbit_epoch_utc)


def test_moon_direction_matches_skyfield(clean):
    """Light time + aberration in jax vs skyfield observe().apparent(): < 1 mas, distance < 1 m."""
    epoch = _epoch(clean)
    ts = timescale()
    for tau in (3.0 * 3600.0, 1.3 * 86400.0, 2.1 * 86400.0):
        x = np.asarray(interpolate_state(clean.truth_trajectory, tau))
        t = ts.tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
        u, d = eph.apparent_body("moon", t, x[:3], x[3:])
        m, dm = M.moon_apparent(clean.tables, tau, jnp.asarray(x[:3]), jnp.asarray(x[3:]))
        mas = np.linalg.norm(np.cross(np.asarray(m), u)) * 206264806.2
        assert mas < 1.0, f"direction differs by {mas:.3f} mas at tau={tau}"
        assert abs(float(dm) - float(d)) < 1e-3, f"distance differs by {float(dm) - float(d):.2e} km"


def test_simulated_egress_satisfies_skyfield_condition(clean):
    """At each simulated egress, skyfield's Moon gives n.m + sin(phi + zeta) = 0 to < 0.01 us."""
    epoch = _epoch(clean)
    ts = timescale()
    idx = np.arange(0, len(clean), max(1, len(clean) // 40))
    worst = 0.0
    for i in idx:
        tau = clean.tau_s[i] + (clean.t_true[i] - clean.t[i])
        x = np.asarray(interpolate_state(clean.truth_trajectory, tau))
        t = ts.tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
        u, d = eph.apparent_body("moon", t, x[:3], x[3:])
        att = np.array([clean.attitude_true[int(clean.set_key[i])][k] for k in M.ATTITUDE_KEYS])
        n = np.asarray(M.slit_normal(jnp.asarray(att), clean.t_true[i], int(clean.slit[i]) - 1))
        g = n @ u + np.sin(np.arcsin(M.MOON_RADIUS_KM / d) + clean.zeta_rad[i])
        # |dg/dt| ~ spin rate x |n'| ~ 11 rad/s x sin(angle): the pulse width gives it exactly
        rate = 2.0 * np.sin(np.arcsin(M.MOON_RADIUS_KM / d) + clean.zeta_rad[i]) / clean.width_s[i]
        worst = max(worst, abs(g / rate))
    assert worst < 1e-8, f"egress condition off by {worst * 1e6:.4f} us in time"


def test_partials_match_finite_differences(clean):
    """d t_c / d x0 from (dh/dx) Phi / (dh/dt) vs central differences through the propagation."""
    obs = N.observations_from_simulation(clean, attitude="true")
    sel = obs.select(np.arange(0, len(obs), 7))
    traj = clean.truth_trajectory
    n_steps = traj.t_s.shape[0] - 1

    def tc(x):
        tr = propagate_orbit(clean.force_model, 0.0, jnp.asarray(x), 300.0, n_steps, True)
        return M.moon_transit_and_partials(tr, clean.tables, sel.attitude, sel.t, sel.tau_s, sel.slit - 1,
                                           sel.zeta_rad)[0]

    _, dtc, _ = M.moon_transit_and_partials(traj, clean.tables, sel.attitude, sel.t, sel.tau_s, sel.slit - 1,
                                            sel.zeta_rad)
    steps = [0.1, 0.1, 0.1, 1e-5, 1e-5, 1e-5]
    fd = np.stack([(tc(clean.truth_state + h * e) - tc(clean.truth_state - h * e)) / (2 * h)
                   for h, e in zip(steps, np.eye(6))], axis=1)
    for block in (slice(0, 3), slice(3, 6)):
        scale = np.max(np.abs(dtc[:, block]))
        err = np.max(np.abs(fd[:, block] - dtc[:, block])) / scale
        # round-off of t_c (~1e-12 s) over 2h, relative to the block's largest partial: ~1e-6
        assert err < 1e-4, f"partials differ from differences by {err:.2e} (block {block})"
    # the out-of-plane position is seen 100x more weakly than the in-plane (Ch. 4 II.B.3)
    ratio = np.max(np.abs(dtc[:, 2])) / np.max(np.abs(dtc[:, :2]))
    assert ratio < 0.05, f"z sensitivity ratio {ratio:.3f}"


def test_noise_free_recovery(clean):
    """From a (30 km, 2 m/s) error, noise-free transits give back the true state (< 1 m, < 1 mm/s)."""
    obs = N.observations_from_simulation(clean, attitude="true", sigma_us=5.0)
    sol = N.solve_orbit(obs, clean.truth_state + PERTURB, _epoch(clean), force_model=clean.force_model,
                        tables=clean.tables)
    err = sol.state - clean.truth_state
    assert sol.converged, sol.reason
    assert np.max(np.abs(err[:3])) < 1e-3, f"position error {err[:3]} km"
    assert np.max(np.abs(err[3:])) < 1e-6, f"velocity error {err[3:]} km/s"
    assert sol.rms_residual_us < 0.01, f"rms {sol.rms_residual_us:.4f} us"


def test_noisy_recovery_within_covariance(clean, noisy):
    """5 us noise: (x - truth)^T P^-1 (x - truth) below chi2(6) 99.9 %; RMS consistent with sigma."""
    sol = N.solve_orbit(noisy, clean.truth_state + PERTURB, _epoch(clean), force_model=clean.force_model,
                        tables=clean.tables)
    err = sol.state - clean.truth_state
    q = float(err @ np.linalg.solve(sol.covariance[:6, :6], err))
    bound = stats.chi2.ppf(0.999, 6)
    assert sol.converged, sol.reason
    assert q < bound, f"normalised error {q:.2f} > {bound:.1f}; err {err}, sigma {sol.sigma[:6]}"
    n = sol.n_used
    rel = sol.rms_residual_us / 5.0 - 1.0
    assert abs(rel) < 4.0 / np.sqrt(2 * n), f"rms {sol.rms_residual_us:.3f} us vs 5 us (n={n})"


def test_time_corrections_estimated(clean, noisy):
    """Per-(day, slit) biases (drawn N(0, 20 us), seeded) on the measured times, estimated with that
    a-priori: each within 4 posterior sigma, the state error chi2(6)-consistent.

    Over three nights the corrections trade against the orbit: unconstrained, nine corrections leave
    position sigmas of thousands of km; with a 60 us a-priori (Table 4-IX's size) the sigmas are
    ~350 km, where the linearisation no longer holds (second-order transit-time terms of ~40 us),
    so the statistical check is made at 20 us (sigmas ~140 km). The report took its corrections
    from Goddard's orbit instead of estimating them."""
    rng = np.random.default_rng(42)
    groups = sorted({(d, int(s)) for d, s in zip(noisy.day, noisy.slit)})
    true_c = {g: 20.0 * rng.standard_normal() for g in groups}
    biased = N.NavObservations(noisy.t.copy(), noisy.tau_s, noisy.slit, noisy.attitude, noisy.zeta_rad,
                               noisy.day, noisy.set_key, noisy.sigma_us)
    biased.t = biased.t - 1e-6 * np.array([true_c[(d, int(s))] for d, s in zip(biased.day, biased.slit)])
    sol = N.solve_orbit(biased, clean.truth_state + PERTURB, _epoch(clean), force_model=clean.force_model,
                        tables=clean.tables, estimate_corrections=True, correction_apriori_us=20.0)
    assert sol.converged, sol.reason
    for g, (value, sigma) in sol.corrections_us.items():
        assert abs(value - true_c[g]) < 4 * sigma, f"{g}: {value:.1f} +- {sigma:.1f} us, true {true_c[g]:.1f}"
    err = sol.state - clean.truth_state
    q = float(err @ np.linalg.solve(sol.covariance[:6, :6], err))
    assert q < stats.chi2.ppf(0.999, 6), f"normalised state error {q:.2f}"
    rel = sol.rms_residual_us / 5.0 - 1.0
    assert abs(rel) < 4.0 / np.sqrt(2 * sol.n_used), f"rms {sol.rms_residual_us:.3f} us"
    # ignoring the biases, the same data cannot be fitted at the 5 us level
    plain = N.solve_orbit(biased, clean.truth_state + PERTURB, _epoch(clean), force_model=clean.force_model,
                          tables=clean.tables, max_iterations=10)
    assert plain.rms_residual_us > 3 * sol.rms_residual_us, (plain.rms_residual_us, sol.rms_residual_us)


def test_converges_across_a_gap_by_relinearising():
    """6 Sept + 25-26 Sept (a 19-day gap, where the report did not converge): from a 50 km, 2 m/s
    error, re-propagating the reference and extending the arc day by day reaches the truth."""
    windows = (S.TABLE_4_VIII[1], S.ARC_1968[0], S.ARC_1968[1])
    sim = S.simulate_moon_navigation(S.NavScenario(orbit_epoch_utc="1968-09-06T00:00:00Z", windows=windows,
                                                   set_interval_s=1800.0, sigma_us=0.0), 3)
    obs = N.observations_from_simulation(sim, attitude="true")
    start = sim.truth_state + np.array([50.0, -30.0, 20.0, 2e-3, -1e-3, 1e-3])
    sol = N.solve_orbit(obs, start, time_from_utc(sim.orbit_epoch_utc), force_model=sim.force_model,
                        tables=sim.tables, arc_extension=True)
    err = sol.state - sim.truth_state
    assert sol.converged, sol.reason
    assert np.max(np.abs(err[:3])) < 1e-2, f"position error {err[:3]} km after {sol.iterations} iterations"
    assert sol.rms_residual_us < 0.05, sol.rms_residual_us
