"""Sequential EKF/UKF on Explorer XI's sun and earth sensors (issue 7; seed 000, Appendix IV).

The data are simulated here from the geometry alone (numpy, no jax): the
body frame of a flat spin (rows of H(xi1, xi2) rotated by s, formats.md
section 1; cross-checked against :class:`ExplorerSpin`), the Sun crossing the
fan plane (``j4 . S = 0`` with ``i4 . S > 0`` inside the 120 deg fan, Moore's
solar transit) and the field edge crossing the Earth's limb
(``i4 . e = cos(rho + alpha)``, ``sin rho = r0/r``) where the limb point the
field touches is sunlit (:func:`limb_contact_sunlit`), on the nominal
Explorer XI orbit. The truth follows the filter's own process model
(piecewise-constant precession and spin rates whose steps are the random
walks of :class:`SunEarthProcessNoise`), so the NEES must sit inside its
chi-square bounds; the initial errors are drawn from the initial covariance.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest

from spintrack.filters.explorer.sun_earth_filter import SunEarthSettings, consistency, state_errors, track_rows
from spintrack.filters.explorer.sun_earth_model import (DEFAULT_FREE, KIND_AMPLITUDE, KIND_EARTH, KIND_SUN, SunEarthLayout,
                                                       SunEarthProcessNoise, SunEarthRows)
from spintrack.models.attitude_explorer import DAY_S
from spintrack.models.explorer_orbit import Orbit, earth_vector_er
from spintrack.models.frames import ra_dec_to_axis, xi_from_axis
from spintrack.models.sensors.earth_sensor import limb_contact_sunlit

ARCSEC = 1.0 / 3600.0
FAN_HALF_LENGTH_DEG = 60.0
FIELD_RADIUS_DEG = 5.0


# ------------------------------------------------------------------ truth and data (numpy geometry)
def body_axes(xi1_deg, xi2_deg, s_deg):
    """(i4, j4, k4) in S1, each (..., 3): rows of R3(s) H(xi1, xi2) (formats.md section 1)."""
    x1, x2, s = np.radians(xi1_deg), np.radians(xi2_deg), np.radians(s_deg)
    c1, s1, c2, s2 = np.cos(x1), np.sin(x1), np.cos(x2), np.sin(x2)
    h1 = np.stack([c2, s1 * s2, -c1 * s2], axis=-1)
    h2 = np.stack([np.zeros_like(c1), c1, s1], axis=-1)
    h3 = np.stack([s2, -s1 * c2, c1 * c2], axis=-1)
    cs, sn = np.cos(s)[..., None], np.sin(s)[..., None]
    return cs * h1 + sn * h2, -sn * h1 + cs * h2, h3


@dataclass
class Truth:
    """Piecewise-linear truth: segment starts ``t_k`` with the state there (xi, rates, s, sdot)."""

    t_k: np.ndarray
    state_k: np.ndarray          # (K, 6) over DEFAULT_FREE

    def state(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self.t_k, t, side="right") - 1, 0, self.t_k.size - 1)
        x = self.state_k[k].copy()
        dt = t - self.t_k[k]
        x[:, 0] += x[:, 2] * dt / DAY_S
        x[:, 1] += x[:, 3] * dt / DAY_S
        x[:, 4] = (x[:, 4] + x[:, 5] * dt) % 360.0
        return x

    def __call__(self, t):
        return self.state(t)[0]


def make_truth(rng, duration_s, precession_deg_day, noise: SunEarthProcessNoise, segment_s=60.0,
               ra_deg=100.0, dec_deg=30.0, direction_deg=30.0, s0_deg=10.0, spin_deg_s=60.0) -> Truth:
    """Start at (ra, dec) precessing at ``precession_deg_day`` toward ``direction_deg``; at each
    segment boundary the axis, the precession rates and the spin rate take the random-walk steps
    of ``noise`` over the segment (the filter's process model, discretised)."""
    xi1, xi2 = (float(v) for v in xi_from_axis(ra_dec_to_axis(ra_deg, dec_deg)))
    d = math.radians(direction_deg)
    x = np.array([xi1, xi2, precession_deg_day * math.cos(d) / math.cos(math.radians(xi2)),
                  precession_deg_day * math.sin(d), s0_deg, spin_deg_s])
    t_k = np.arange(0.0, duration_s, segment_s)
    h = segment_s
    sd = np.array([noise.axis_arcsec_per_sqrt_h * ARCSEC * math.sqrt(h / 3600.0)] * 2
                  + [noise.rate_deg_day_per_sqrt_day * math.sqrt(h / DAY_S)] * 2
                  + [0.0, noise.spin_accel_deg_s_per_sqrt_s * math.sqrt(h)])
    states = [x.copy()]
    for _ in range(1, t_k.size):
        x = x.copy()
        x[0] += x[2] * h / DAY_S
        x[1] += x[3] * h / DAY_S
        x[4] = (x[4] + x[5] * h) % 360.0
        x = x + sd * rng.standard_normal(6)
        states.append(x)
    return Truth(t_k, np.array(states))


def _refine(f, t, iterations=5, h=1e-4):
    """Newton with a central-difference derivative, vectorised over roots."""
    for _ in range(iterations):
        t = t - f(t) * (2 * h) / (f(t + h) - f(t - h))
    return t


@lru_cache(maxsize=8)
def _grid(t_end: float, step_s: float, turn_s: float, every: int, orbit: Orbit):
    """Search grid over the kept rotations and the Earth vectors there (the orbit does not
    depend on the attitude: computed once per scenario)."""
    grid = np.arange(0.0, t_end, step_s)
    if every > 1:
        grid = grid[np.floor(grid / turn_s).astype(int) % every == 0]
    return grid, earth_vector_er(orbit, grid)


def simulate_events(truth: Truth, t_end: float, sun_unit, orbit: Orbit, step_deg=3.0, every=1, spin_deg_s=60.0):
    """Noise-free sun spikes (t, cos at the spike) and lit horizon edges (t) in [0, t_end].

    ``every``: keep the events of one rotation (of the nominal period) in ``every`` (a short test)."""
    turn = 360.0 / spin_deg_s
    grid, d_grid = _grid(float(t_end), step_deg / spin_deg_s, turn, int(every), orbit)
    S = np.asarray(sun_unit, dtype=float)

    def axes(t):
        x = truth.state(t)
        return body_axes(x[:, 0], x[:, 1], x[:, 4])

    def earth_f(t, d):
        D = np.linalg.norm(d, axis=-1)
        return np.sum(axes(t)[0] * d, axis=-1) / D - np.cos(np.arcsin(1.0 / D) + np.radians(FIELD_RADIUS_DEG))

    def roots(f, v, grid):
        i = np.flatnonzero((np.sign(v[1:]) != np.sign(v[:-1])) & (np.diff(grid) < 1.5 * (grid[1] - grid[0])))
        guess = grid[i] - v[i] * (grid[i + 1] - grid[i]) / (v[i + 1] - v[i])
        return _refine(f, guess)

    f_sun = lambda t: axes(t)[1] @ S  # noqa: E731
    t_sun = roots(f_sun, f_sun(grid), grid)
    i4, _, k4 = axes(t_sun)
    t_sun = t_sun[(i4 @ S > 0) & (np.abs(k4 @ S) <= math.sin(math.radians(FAN_HALF_LENGTH_DEG)))]
    f_earth = lambda t: earth_f(t, earth_vector_er(orbit, t))  # noqa: E731
    t_earth = roots(f_earth, earth_f(grid, d_grid), grid)
    t_earth = t_earth[limb_contact_sunlit(axes(t_earth)[0], earth_vector_er(orbit, t_earth), S, FIELD_RADIUS_DEG)]
    return t_sun, axes(t_sun)[0] @ S, t_earth


def noisy_rows(rng, events, sun_unit, orbit, settings: SunEarthSettings) -> SunEarthRows:
    """Rows with the settings' noise: spike time, amplitude at the observed spike, edge time."""
    t_sun, cos_sun, t_earth = events
    ts = t_sun + settings.sun_sigma_s * rng.standard_normal(t_sun.size)
    amp = cos_sun * (1.0 + settings.amplitude_sigma * rng.standard_normal(t_sun.size))   # gain 1, exponent 1; relative noise
    te = t_earth + settings.earth_sigma_s * rng.standard_normal(t_earth.size)
    t = np.concatenate([ts, ts, te])
    kind = np.concatenate([np.full(ts.size, KIND_SUN), np.full(ts.size, KIND_AMPLITUDE), np.full(te.size, KIND_EARTH)])
    amplitude = np.concatenate([np.full(ts.size, np.nan), amp, np.full(te.size, np.nan)])
    return SunEarthRows(t=t, kind=kind, channel=0, sun_unit=sun_unit, earth_vector_er=earth_vector_er(orbit, t),
                        amplitude=amplitude)


def initial(rng, truth: Truth, P0):
    """Epoch parameters whose state at t = 0 is the truth plus an error drawn from P0."""
    x = truth(0.0) + np.linalg.cholesky(P0) @ rng.standard_normal(P0.shape[0])
    return dict(zip(DEFAULT_FREE, x))


P0_SIGMA = np.array([0.3, 0.3, 2.0, 2.0, 0.5, 5e-3])      # deg, deg, deg/day x2, deg, deg/s
SUN = ra_dec_to_axis(140.0, 10.0)
ORBIT = Orbit.nominal(raan_deg=40.0, argp_deg=60.0)
DURATION_S = 3.0 * ORBIT.period_s                          # three orbits, 4.9 h
EVERY = 4                                                  # one rotation in four: ~730 rotations used


def run(seed, kind="ekf", smooth=False, precession_deg_day=1.0, duration_s=None, every=EVERY, settings=None):
    """One seeded case: its own truth (random walks of the process model), data and filter run."""
    settings = settings or SunEarthSettings()
    duration_s = DURATION_S if duration_s is None else duration_s
    rng = np.random.default_rng(1000 + seed)
    truth = make_truth(rng, duration_s, precession_deg_day, settings.process)
    events = simulate_events(truth, duration_s, SUN, ORBIT, every=every)
    rows = noisy_rows(rng, events, SUN, ORBIT, settings)
    P0 = np.diag(P0_SIGMA ** 2)
    start = initial(rng, truth, P0)
    s = SunEarthSettings(kind=kind, process=settings.process, sun_sigma_s=settings.sun_sigma_s,
                         earth_sigma_s=settings.earth_sigma_s, amplitude_sigma=settings.amplitude_sigma)
    return rows, truth, track_rows(rows, DEFAULT_FREE, start, P0, s, t0=0.0, smooth=smooth)


# ------------------------------------------------------------------ tests
def test_generator_geometry_matches_explorer_spin():
    from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params
    from spintrack.models.jaxconfig import jnp

    p = explorer_params(ra_deg=100.0, dec_deg=30.0, precession_deg_day=1.0, s0_deg=10.0)
    t = np.array([0.0, 123.4, 4000.0])
    M = np.asarray(ExplorerSpin.matrix({k: jnp.asarray(v) for k, v in p.items()}, t))
    xi1, xi2 = ExplorerSpin.xi_deg(p, t)
    i4, j4, k4 = body_axes(np.asarray(xi1), np.asarray(xi2), p["s0_deg"] + p["sdot_deg_s"] * t)
    err = max(np.abs(M[:, 0] - i4).max(), np.abs(M[:, 1] - j4).max(), np.abs(M[:, 2] - k4).max())
    assert err < 1e-12, err


def test_measurement_residuals_against_numpy_geometry():
    """Each kernel's residual against Moore's formulas evaluated in numpy from the frame
    (Appendix IV "Examination"): horizon ``(o . e - cos(rho + alpha)) / (d/dt)``, solar transit
    ``j4 . S / (d/dt)`` (central differences), amplitude ``k - i4 . S``; the flat-spin model equals
    ExplorerSpin; the Jacobian equals central differences of the residual."""
    from spintrack.filters.explorer.sun_earth_model import ALL_PARAMS, FlatExplorerSpin, row_kernels
    from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params
    from spintrack.models.jaxconfig import jnp

    p = explorer_params(ra_deg=100.0, dec_deg=30.0, precession_deg_day=1.0, s0_deg=10.0)
    p.update(sun_gain=1.0, sun_gain_drift_per_day=0.0, sun_cal_exponent=1.0, earth_field_radius_deg=5.0)
    q = np.array([p[k] for k in ALL_PARAMS])
    idx = [ALL_PARAMS.index(k) for k in DEFAULT_FREE]
    t_state, t = 400.0, 401.3
    d = earth_vector_er(ORBIT, np.array([t]))[0]
    x = q[idx].copy()
    x[0] += p["xi1dot_deg_day"] * t_state / DAY_S                 # the state's angles at t_state
    x[1] += p["xi2dot_deg_day"] * t_state / DAY_S
    x[4] = (x[4] + p["sdot_deg_s"] * t_state) % 360.0
    pj = {k: jnp.asarray(v) for k, v in p.items()}
    M = np.asarray(ExplorerSpin.matrix(pj, np.array([t - 1e-4, t, t + 1e-4])))
    assert np.abs(np.asarray(FlatExplorerSpin.matrix(pj, np.array([t]))) - M[1:2]).max() < 1e-14
    D = np.linalg.norm(d)
    horizon = M[:, 0] @ d / D - math.cos(math.asin(1.0 / D) + math.radians(5.0))
    fan = M[:, 1] @ SUN
    expected = {(KIND_EARTH, 0): horizon[1] / ((horizon[2] - horizon[0]) / 2e-4),
                (KIND_SUN, 0): fan[1] / ((fan[2] - fan[0]) / 2e-4),
                (KIND_AMPLITUDE, 0): 0.7 - M[1, 0] @ SUN}
    for (kind, ch), want in expected.items():
        jac, _ = row_kernels(kind, ch, DEFAULT_FREE, FlatExplorerSpin)
        r, J = jac(x, q, t_state, t, SUN, d, 0.7)
        assert abs(float(r) - want) < 1e-8 * max(1.0, abs(want)), (kind, float(r), want)
        step = np.array([1e-5, 1e-5, 1e-3, 1e-3, 1e-5, 1e-7])
        fd = [(float(jac(x + dx, q, t_state, t, SUN, d, 0.7)[0]) - float(jac(x - dx, q, t_state, t, SUN, d, 0.7)[0]))
              / (2 * h) for h, dx in zip(step, np.diag(step))]
        assert np.allclose(np.asarray(J), fd, rtol=1e-4, atol=1e-9), (kind, np.asarray(J), fd)


def test_transition_and_process_noise_units():
    layout = SunEarthLayout(DEFAULT_FREE)
    noise = SunEarthProcessNoise()
    Q = layout.process_covariance(noise, 3600.0)
    # axis random walk: variance of xi over one hour = (30 arcsec)^2 plus the rate's integrated part
    q_rate = 1.0 / DAY_S                                   # (deg/day)^2 per s
    expected = (30.0 * ARCSEC) ** 2 + q_rate * 3600.0 ** 3 / 3.0 / DAY_S ** 2
    assert abs(Q[0, 0] - expected) < 1e-15, (Q[0, 0], expected)
    assert abs(Q[2, 2] - 3600.0 / DAY_S) < 1e-15, Q[2, 2]       # (deg/day)^2 over 1/24 day
    # Q is the integral of F(tau) G q G^T F(tau)^T: it composes, F(a) Q(b) F(a)^T + Q(a) = Q(a + b)
    a, b = 1234.0, 4321.0
    F = layout.transition(a)
    lhs = F @ layout.process_covariance(noise, b) @ F.T + layout.process_covariance(noise, a)
    assert np.allclose(lhs, layout.process_covariance(noise, a + b), rtol=1e-12, atol=1e-30)
    assert np.all(np.linalg.eigvalsh(Q) > 0)


@pytest.fixture(scope="module")
def ekf_runs():
    return [run(seed) for seed in range(4)]


def test_final_axis_within_three_sigma(ekf_runs):
    """The final angular momentum on the sky within 3 sigma of the truth (the 2-D error's
    Mahalanobis distance < chi2(2) 99.73 % = 11.8, i.e. "3 sigma" in two dimensions)."""
    from scipy.stats import chi2

    bound = float(chi2.ppf(0.9973, 2))
    for rows, truth, res in ekf_runs:
        e = res.final_x[:2] - truth(res.final_t)[:2]
        d2 = float(e @ np.linalg.solve(res.final_P[:2, :2], e))
        sky_arcsec = math.hypot(e[0] * math.cos(math.radians(res.final_x[1])), e[1]) * 3600.0
        assert d2 < bound, f"axis error {sky_arcsec:.1f} arcsec, Mahalanobis^2 {d2:.2f} >= {bound:.2f}"
        # and the filter did learn: the axis sigma shrank far below its 0.3 deg prior
        assert math.sqrt(res.final_P[0, 0]) < 0.05 and math.sqrt(res.final_P[1, 1]) < 0.05, np.sqrt(np.diag(res.final_P))


def test_nees_inside_chi_square_bounds(ekf_runs):
    """Final NEES over the seeds against the two-sided 95 % bounds of a mean of chi2(6) (independent
    runs), and the NIS mean over all used rows against its bounds (1 dof)."""
    from spintrack.filters.estimation.consistency import mean_bounds95

    final = []
    for rows, truth, res in ekf_runs:
        e = res.final_x - truth(res.final_t)
        e[4] = (e[4] + 180.0) % 360.0 - 180.0
        final.append(float(e @ np.linalg.solve(res.final_P, e)))
    lo, hi = mean_bounds95(len(final), 6)
    m = float(np.mean(final))
    assert lo <= m <= hi, f"final NEES mean {m:.2f} outside [{lo:.2f}, {hi:.2f}] ({final})"
    nis = np.concatenate([[u.nis for u in res.updates if u.used] for _, _, res in ekf_runs])
    lo, hi = mean_bounds95(nis.size, 1)
    assert lo <= nis.mean() <= hi, f"NIS mean {nis.mean():.4f} outside [{lo:.4f}, {hi:.4f}] over {nis.size}"
    # the whole-run NEES mean (correlated samples: the bound is indicative) stays near dim = 6
    rows, truth, res = ekf_runs[0]
    errs, covs = state_errors(res, truth)
    cons = consistency(res, errs, covs)
    assert 3.0 < cons["nees_mean"] < 12.0, cons["nees_mean"]


def test_covariance_symmetric_positive_definite(ekf_runs):
    rows, truth, res = ekf_runs[0]
    worst_asym, worst_eig = 0.0, np.inf
    for P in res.history["P_post"][:: max(1, len(res.history["P_post"]) // 500)]:
        worst_asym = max(worst_asym, float(np.abs(P - P.T).max() / np.abs(P).max()))
        worst_eig = min(worst_eig, float(np.linalg.eigvalsh(P).min()))
    assert worst_asym == 0.0 and worst_eig > 0.0, (worst_asym, worst_eig)


def test_ekf_and_ukf_agree(ekf_runs):
    """Same rows, same start: the UKF's final state within a fifth of a sigma of the EKF's."""
    rows, truth, ekf = ekf_runs[0]
    _, _, ukf = run(0, "ukf")
    d = (ukf.final_x - ekf.final_x) / np.sqrt(np.diag(ekf.final_P))
    d[4] = ((ukf.final_x[4] - ekf.final_x[4] + 180.0) % 360.0 - 180.0) / math.sqrt(ekf.final_P[4, 4])
    assert np.max(np.abs(d)) < 0.2, d
    ratio = np.sqrt(np.diag(ukf.final_P) / np.diag(ekf.final_P))
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio


def test_rts_matches_slit_smoother_where_transitions_coincide():
    """Without rate terms the layout's F is the slit filter's Taylor transition: the two RTS
    smoothers must give the same result on the same history (a random, consistent one)."""
    from spintrack.filters.estimation.kalman import joseph_update, wrap180
    from spintrack.filters.scanner.results import rts_smooth as slit_rts_smooth
    from spintrack.filters.scanner.state import Layout, ProcessNoise
    from spintrack.filters.explorer.sun_earth_filter import rts_smooth

    free = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s")
    mine, slit = SunEarthLayout(free), Layout(free)
    rng = np.random.default_rng(5)
    noise = SunEarthProcessNoise()
    t = np.cumsum(rng.uniform(0.5, 3.0, 40))
    h = {"t": list(t), "x_prior": [], "P_prior": [], "x_post": [], "P_post": []}
    x, P = np.array([10.0, 20.0, 100.0, 60.0]), np.diag([1e-2, 1e-2, 1e-2, 1e-6])
    for k in range(t.size):
        if k:
            F = mine.transition(t[k] - t[k - 1])
            x, P = F @ x, F @ P @ F.T + mine.process_covariance(noise, t[k] - t[k - 1])
        h["x_prior"].append(x.copy())
        h["P_prior"].append(P.copy())
        H = rng.standard_normal(4)
        S = float(H @ P @ H + 1e-6)
        x, P = joseph_update(x, P, H, rng.standard_normal() * 1e-3, S, 1e-6)
        h["x_post"].append(x.copy())
        h["P_post"].append(P.copy())
    a, b = rts_smooth(mine, h), slit_rts_smooth(slit, h, ProcessNoise())
    dx = max(float(np.abs(wrap180(np.asarray(u) - np.asarray(v))).max()) for u, v in zip(a["x"], b["x"]))
    dP = max(float(np.abs(np.asarray(u) - np.asarray(v)).max()) for u, v in zip(a["P"], b["P"]))
    assert dx < 1e-10 and dP < 1e-14, (dx, dP)
    assert np.all(np.diag(a["P"][0]) <= np.diag(h["P_post"][0]) + 1e-18)   # smoothing never loses information
