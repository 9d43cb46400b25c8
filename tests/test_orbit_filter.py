"""Sequential orbit + attitude EKF from star and Moon transits (issue 6; seed 001 Ch. 4).

Independent references: skyfield's apparent star places; the truth of seeded simulations
(spintrack.models.orbit.simulate_nav on three Table 4-VIII nights, 25-27 Sept 1968, sets every 600 s, with
simulated star transits); the batch differential correction (spintrack.filters.navigation.differential_correction.solve_orbit)
combined with the filter's prior in information form, which a linear filter without process
noise must reproduce exactly; chi-square statistics (scipy.stats).
"""
import numpy as np
import pytest
from scipy import stats

from spintrack.filters.navigation import differential_correction as N
from spintrack.filters.navigation import orbit_filter as OF
from spintrack.filters.navigation import orbit_transits as OT
from spintrack.filters.navigation import star_directions as SD
from spintrack.filters.estimation.consistency import mean_bounds95
from spintrack.models.orbit import simulate_nav as S
from spintrack.models.timescales import time_from_utc

WINDOWS = S.ARC_1968[:3]                 # 25-27 Sept 1968 (Table 4-VIII)
PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])        # km, km/s
P0 = np.diag([30.0 ** 2] * 3 + [2e-3 ** 2] * 3)                    # a-priori: 30 km, 2 m/s
ATT_SIGMA = {"xi1_deg": 0.02, "xi2_deg": 0.02, "s0_deg": 0.05, "sdot_deg_s": 1e-3}   # the default priors


@pytest.fixture(scope="module")
def sim():
    return S.simulate_moon_navigation(S.NavScenario(windows=WINDOWS, set_interval_s=600.0, sigma_us=0.0), 11)


@pytest.fixture(scope="module")
def stars(sim):
    return OT.simulate_star_transits(sim, 3, sigma_us=0.0, magnitude_limit=3.0)


def _epoch(sim):
    return time_from_utc(sim.orbit_epoch_utc)


def _given_attitude(sim, obs, rng):
    """Per-set attitude handed to the filter: the truth plus draws from the filter's priors, the
    azimuth's at the set's reference time (its first transit; the prior's definition).  The axis
    angles only matter for the first set: later sets carry the filter's own."""
    out = {}
    for k, p in sim.attitude_true.items():
        rows = np.flatnonzero(obs.set_key == k)
        t_ref = float(obs.t[rows[0]]) if rows.size else 0.0
        q = dict(p)
        for name, s in ATT_SIGMA.items():
            q[name] = p[name] + s * rng.standard_normal()
        q["s0_deg"] -= (q["sdot_deg_s"] - p["sdot_deg_s"]) * t_ref
        out[k] = q
    return out


def _observations(sim, stars, rng, star_sigma_us, moon_sigma_us):
    st = dict(stars)
    st["t"] = stars["t_true"] + rng.normal(0.0, star_sigma_us * 1e-6, stars["t"].size) if star_sigma_us else stars["t"]
    st["tau_s"] = stars["tau_s"] + (st["t"] - stars["t"])
    st["sigma_s"] = np.full(stars["t"].size, max(star_sigma_us, 30.0) * 1e-6)
    moon_t = sim.t + (rng.normal(0.0, moon_sigma_us * 1e-6, len(sim)) if moon_sigma_us else 0.0)
    obs = OT.transits_from_simulation(sim, st, attitude="true", moon_sigma_us=max(moon_sigma_us, 5.0), moon_t=moon_t)
    obs.set_attitude = _given_attitude(sim, obs, rng)
    return obs


def test_star_direction_matches_skyfield(sim):
    """Catalogue direction + annual parallax + aberration by v_E + v vs skyfield observe().apparent()
    from the spacecraft, which also deflects the light by the Sun: 4.07 mas cot(E/2) at elongation E
    (2 GM_sun / (c^2 AU); the spacecraft's own parallax adds < 0.3 mas).  After that, < 1 mas."""
    from spintrack.models import catalog as C
    from spintrack.models import ephemeris as eph
    from spintrack.models.orbit.integrate import interpolate_state
    from spintrack.models.timescales import timescale

    stars = C.load_bright_stars(2.5)
    epoch = _epoch(sim)
    tau = float(sim.tau_s[len(sim) // 2])
    x = np.asarray(interpolate_state(sim.truth_trajectory, tau))
    t = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
    ref = eph.apparent_star_directions(C.to_skyfield_stars(stars), t, x[:3], x[3:])
    sun, _ = eph.apparent_body("sun", t, x[:3], x[3:])
    u = SD.astrometric_star_directions(stars, epoch, tau)
    mine = SD.apparent_star_direction(u, SD.earth_velocity_km_s(epoch, [tau]) + x[3:])
    mas = np.degrees(np.linalg.norm(np.cross(mine, ref), axis=1)) * 3.6e6
    elong = np.arccos(np.clip(ref @ np.ravel(sun), -1, 1))
    deflection = 4.0724 / np.tan(elong / 2.0)
    unaberrated = np.degrees(np.linalg.norm(np.cross(u, ref), axis=1)) * 3.6e6
    worst = np.max(np.abs(mas - deflection))
    assert worst < 1.0, f"after the deflection {worst:.2f} mas (raw up to {mas.max():.1f} mas, {len(stars)} stars)"
    assert unaberrated.min() > 1000.0, f"aberration should be ~20 arcsec; min {unaberrated.min():.0f} mas"


def test_noise_free_recovery(sim, stars):
    """Noise-free transits, attitude priors perturbed, orbit prior (30, -20, 15) km / 2 m/s off with
    100 km / 10 m/s sigma: at the end of the three nights (where the 5-us position sigma is still
    ~20-30 km) the error is km-level -- what the prior leaves in a linear filter, P_N Phi^-T P0^-1 e0,
    ~1.7 km here, plus the carried axis error at each night (the truth's axis jumps 270 arcsec a day,
    Table 4-III) -- and so is the smoothed error over the whole arc; the last set's azimuth is exact."""
    rng = np.random.default_rng(1)
    obs = _observations(sim, stars, rng, 0.0, 0.0)
    P_diffuse = np.diag([100.0 ** 2] * 3 + [1e-2 ** 2] * 3)
    res = OF.track_orbit(obs, sim.truth_state + PERTURB, P_diffuse, _epoch(sim), force_model=sim.force_model,
                         tables=sim.tables, truth=sim.truth_trajectory, smooth=True,
                         settings=OF.OrbitFilterSettings(accel_noise_km_s2_sqrt_s=0.0))
    err = np.linalg.norm(res.position_error_km[-1])
    sig = np.sqrt(np.trace(res.final_covariance[:3, :3]))
    assert err < 3.0, f"final position error {err:.3f} km (sigma {sig:.2f} km)"
    worst_smoothed = np.max(np.linalg.norm(res.smoothed_position_error_km, axis=1))
    assert worst_smoothed < 3.0, f"smoothed position error up to {worst_smoothed:.3f} km"
    first = np.linalg.norm(res.position_error_km[0])
    assert first > 10 * err, f"no recovery: first {first:.1f} km, final {err:.2f} km"
    key = int(obs.set_key[-1])
    truth = sim.attitude_true[key]
    s_true = truth["s0_deg"] + truth["sdot_deg_s"] * res.attitude_by_set[key]["t_ref_s"]
    ds = (res.attitude_by_set[key]["s0_deg"] - s_true + 180.0) % 360.0 - 180.0
    s_sigma = float(np.sqrt(res.P_post[-1][8, 8]))          # state order: orbit, xi1, xi2, s, sdot
    assert abs(ds) < 0.1 * s_sigma, f"last set's azimuth off by {ds:.2e} deg (sigma {s_sigma:.2e})"


@pytest.fixture(scope="module")
def noisy(sim, stars):
    rng = np.random.default_rng(7)
    obs = _observations(sim, stars, rng, 30.0, 5.0)
    x0 = sim.truth_state + rng.multivariate_normal(np.zeros(6), P0)
    res = OF.track_orbit(obs, x0, P0, _epoch(sim), force_model=sim.force_model, tables=sim.tables,
                         truth=sim.truth_trajectory, smooth=True)
    return obs, res


def test_noisy_final_error_within_covariance(noisy):
    """30 us star and 5 us Moon noise (seeded), priors drawn from their covariances: the final
    position error e satisfies e^T P^-1 e < chi2(3) 99.9 %; so do the smoothed ones at the start."""
    _, res = noisy
    e = res.position_error_km[-1]
    q = float(e @ np.linalg.solve(res.final_covariance[:3, :3], e))
    bound = stats.chi2.ppf(0.999, 3)
    assert q < bound, f"final normalised position error {q:.2f} > {bound:.2f}; e {e} km"
    e0 = res.smoothed_position_error_km[0]
    q0 = float(e0 @ np.linalg.solve(res.smoothed["P"][0][:3, :3], e0))
    assert q0 < bound, f"smoothed normalised position error at the first transit {q0:.2f}; e {e0} km"


def test_nis_mean_inside_bounds(noisy):
    """Mean NIS over all updates (stars and Moon) inside the two-sided 95 % bounds of a mean of
    n chi-square(1) values."""
    _, res = noisy
    lo, hi = mean_bounds95(res.nis.size, 1)
    m = float(res.nis.mean())
    assert lo <= m <= hi, f"NIS mean {m:.4f} outside [{lo:.4f}, {hi:.4f}] (n={res.nis.size})"
    assert res.consistency["nis_count"] == res.nis.size


def test_covariance_symmetric_positive_definite(noisy):
    _, res = noisy
    P = res.P_post
    asym = np.max(np.abs(P - np.transpose(P, (0, 2, 1))))
    # eigenvalues relative to the diagonal scale (km^2 vs deg^2 vs (km/s)^2)
    d = np.sqrt(np.einsum("kii->ki", P))
    corr = P / (d[:, :, None] * d[:, None, :])
    low = float(np.min(np.linalg.eigvalsh(corr)))
    assert asym == 0.0, f"asymmetry {asym:.2e}"
    assert low > 0.0, f"smallest correlation-matrix eigenvalue {low:.2e}"


def test_agrees_with_batch_solution(sim):
    """Moon transits only (5 us), attitude given (as the batch takes it), no process noise, prior
    30 km / 2 m/s with the (30, -20, 15) km / 2.4 m/s error: the filter's final orbit and its
    smoothed first state equal the batch solution combined with the prior in information form,
    propagated to the last transit.

    Linear-Gaussian: identical up to round-off.  Here three nights observe the orbit weakly
    (singular values of the equilibrated Jacobian 2.2 ... 1e-3): one EKF pass, linearised at its
    running estimate (the prior's 2.4 m/s drifts ~1000 km in three days), departs from the batch
    by 7 sigma, as much as the second-order bound of that linearisation error allows.  The
    filter's second pass, linearised about the first pass's smoothed estimate (``iterations=2``),
    is a Gauss-Newton step; what remains is second order in (a) its linearisation error and (b)
    the batch solution's distance from the prior-weighted one (the combination is linearised at
    the batch solution).  Each is bounded in the covariance's metric by sqrt(sum e2_i^2) / sigma_t
    (e2: the second-order term of the transit times over that error; the least-squares shift of a
    model error is a projection), measured here; plus 1e-2 for solve_orbit's 1e-3-sigma convergence."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.integrate import interpolate_state, interpolate_stm, propagate_orbit

    rng = np.random.default_rng(3)
    sigma_us = 5.0
    nav = N.observations_from_simulation(sim, attitude="true", sigma_us=sigma_us)
    nav.t = nav.t + rng.normal(0.0, sigma_us * 1e-6, len(nav))
    nav.tau_s = nav.tau_s + (nav.t - sim.t)
    prior = np.diag([30.0 ** 2] * 3 + [2e-3 ** 2] * 3)
    xbar = sim.truth_state + PERTURB
    sol = N.solve_orbit(nav, xbar, _epoch(sim), force_model=sim.force_model, tables=sim.tables)
    assert sol.converged, sol.reason
    obs = OT.transits_from_simulation(sim, None, attitude="true", moon_sigma_us=sigma_us, moon_t=nav.t)
    settings = OF.OrbitFilterSettings(estimate_attitude=False, accel_noise_km_s2_sqrt_s=0.0)
    res = OF.track_orbit(obs, xbar, prior, _epoch(sim), force_model=sim.force_model, tables=sim.tables,
                         settings=settings, smooth=True, iterations=2)
    # expected: information-form combination at the epoch, mapped by the batch trajectory's STM
    Ib = np.linalg.inv(sol.covariance[:6, :6])
    Ip = np.linalg.inv(prior)
    P_exp = np.linalg.inv(Ib + Ip)
    x_exp = P_exp @ (Ib @ sol.state + Ip @ xbar)
    errs = []
    for k in (-1, 0):
        tau = float(res.tau_s[k])
        Phi = np.asarray(interpolate_stm(sol.trajectory, tau))
        xk = np.asarray(interpolate_state(sol.trajectory, tau)) + Phi @ (x_exp - sol.state)
        Pk = Phi @ P_exp @ Phi.T
        est = res.final_state if k == -1 else res.smoothed["x"][0][:6]
        d = est - xk
        errs.append(float(np.sqrt(d @ np.linalg.solve(Pk, d))))
    # second-order terms: (a) the last pass's linearisation (its epoch base) vs the expected state,
    # (b) the prior-weighted state vs the batch solution
    n_steps = sol.trajectory.t_s.shape[0] - 1

    def second_order_bound(centre, delta):
        tc = [np.asarray(M.moon_transit_and_partials(
            propagate_orbit(sim.force_model, 0.0, jnp.asarray(centre + sgn * delta), 300.0, n_steps, True),
            sim.tables, nav.attitude, nav.t, nav.tau_s, nav.slit - 1, nav.zeta_rad)[0]) for sgn in (-1.0, 0.0, 1.0)]
        e2 = np.abs(tc[0] + tc[2] - 2.0 * tc[1]) / 2.0
        return float(np.sqrt(np.sum(e2 ** 2)) / (sigma_us * 1e-6))

    b_lin = second_order_bound(x_exp, res.epoch_base - x_exp)
    b_map = second_order_bound(sol.state, x_exp - sol.state)
    tol = 3.0 * (b_lin + b_map) + 1e-2
    d_final, d_first = errs
    assert res.iterations == 2
    assert d_final < tol, f"final filter vs batch+prior: {d_final:.4f} sigma (tol {tol:.4f}; bounds {b_lin:.2e}, " \
                          f"{b_map:.2e})"
    assert d_first < tol, f"smoothed first state vs batch+prior: {d_first:.4f} sigma (tol {tol:.4f})"
    assert tol < 1.0, f"the comparison is not a fraction of sigma: tol {tol:.3f}"
    # the covariance: exactly the information of the filter's own rows (Joseph updates, transitions
    # and the epoch prior book-kept right)
    Phi_c, rows = np.eye(6), []
    for k in range(len(res.tau_s)):
        Phi_c = res.transition[k][:6, :6] @ Phi_c
        rows.append(res.H[k][:6] @ Phi_c)
    rows = np.asarray(rows)
    P_own = Phi_c @ np.linalg.inv(rows.T @ rows / (sigma_us * 1e-6) ** 2 + Ip) @ Phi_c.T
    own = np.sqrt(np.diag(res.final_covariance) / np.diag(P_own))
    assert np.max(np.abs(own - 1.0)) < 1e-6, f"filter covariance vs its rows' information: sigma ratios {own}"
