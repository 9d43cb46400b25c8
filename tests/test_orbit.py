"""spintrack.models.orbit: forces, integrator + STM, probe closed form (seed 001 eqs. 18-19),
Moore's mean elements (seed 000 App. I) and the ATS-3 geostationary state.

Every reference is independent of the code under test: scipy's Legendre
functions, skyfield/DE421, Kepler's equation, conservation laws, finite
differences, the numbers printed in the seeds, and stated linear theory.
"""
import numpy as np
import pytest
from scipy.special import lpmv

from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.orbit import forces as F
from spintrack.models.orbit import geostationary as G
from spintrack.models.orbit import integrate as I
from spintrack.models.orbit import mean_elements as ME
from spintrack.models.orbit import probe as P
from spintrack.models.timescales import time_from_utc, timescale

GM = F.GM_EARTH_KM3_S2
SIDEREAL_DAY_S = 2.0 * np.pi / F.EARTH_ROTATION_RATE_RAD_S
EPOCH_ISO = "1968-09-25T00:00:00Z"   # Moon-navigation arc of Ch. 4 (eclipse season)
MILE_M = 1609.344
GEO_DAY_STEPS = int(SIDEREAL_DAY_S // I.GEO_STEP_S)   # 287 steps: one compile for every GEO-day test


@pytest.fixture(scope="module")
def epoch():
    return time_from_utc(EPOCH_ISO)


@pytest.fixture(scope="module")
def full_model(epoch):
    return F.build_force_model(epoch, -3600.0, 2 * 86400.0)


def _kepler_states(a, e, mean_anomaly):
    """Two-body states in the orbit plane from Kepler's equation (numpy Newton)."""
    E = np.array(mean_anomaly, dtype=float)
    for _ in range(40):
        E = E - (E - e * np.sin(E) - mean_anomaly) / (1 - e * np.cos(E))
    n = np.sqrt(GM / a**3)
    Ed = n / (1 - e * np.cos(E))
    b = a * np.sqrt(1 - e * e)
    zero = 0 * E
    return np.stack([a * (np.cos(E) - e), b * np.sin(E), zero,
                     -a * np.sin(E) * Ed, b * np.cos(E) * Ed, zero], axis=-1)


def _legendre_potential(r, C, S, degree_min=2, order_min=0):
    """Harmonic potential from scipy's lpmv (Condon-Shortley phase removed)."""
    rn = np.linalg.norm(r)
    sphi, lon = r[2] / rn, np.arctan2(r[1], r[0])
    u = 0.0
    for n in range(degree_min, C.shape[0]):
        for m in range(order_min, n + 1):
            pnm = (-1) ** m * lpmv(m, n, sphi)
            u += (F.R_EARTH_KM / rn) ** n * pnm * (C[n, m] * np.cos(m * lon) + S[n, m] * np.sin(m * lon))
    return GM / rn * u


def _fd_gradient(fun, r, h):
    return np.array([(fun(r + h * e) - fun(r - h * e)) / (2 * h) for e in np.eye(3)])


# ---------------------------------------------------------------- forces

@pytest.mark.parametrize("r", [(42164.0, 3000.0, 500.0), (5000.0, -3000.0, 4000.0)])
def test_harmonics_are_the_gradient_of_the_legendre_potential(r):
    r = np.array(r)
    C, S = F.unnormalized_coefficients(4, 4)
    got = np.asarray(F.harmonic_acceleration_ecef(jnp.asarray(r), C, S))
    ref = _fd_gradient(lambda x: _legendre_potential(x, C, S), r, 1e-2 * np.linalg.norm(r) / 42164.0)
    rel = np.abs(got - ref).max() / np.abs(ref).max()
    assert rel < 1e-7, f"V/W recursion vs grad of lpmv potential: rel {rel:.2e}"
    u = float(F.harmonic_potential_ecef(jnp.asarray(r), C, S))
    assert u == pytest.approx(_legendre_potential(r, C, S), rel=1e-12), "potential"


def test_earth_rotation_advanced_in_jax_matches_skyfield(epoch):
    errs = [F.rotation_error_rad(epoch, t) for t in (3600.0, 86400.0, 2 * 86400.0)]
    # Precession-nutation held at the epoch: < 1e-6 rad per day of arc (module docstring).
    assert errs[1] < 1e-6 and errs[2] < 2e-6, f"rotation errors {errs} rad"


def test_chebyshev_sun_moon_against_skyfield(epoch):
    from spintrack.models.ephemeris import ephemeris

    eph = ephemeris()
    t = np.linspace(-3600.0, 2 * 86400.0 - 1.0, 301) + 7.3   # off the Chebyshev nodes
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + t / 86400.0)
    for name in ("sun", "moon"):
        table = F.chebyshev_table(name, epoch, -3600.0, 2 * 86400.0)
        got = np.asarray(jax.jit(jax.vmap(lambda s: F.chebyshev_position(table, s)))(jnp.asarray(t)))
        ref = (eph[name] - eph["earth"]).at(times).position.km.T
        err = np.abs(got - ref).max()
        assert err < 1e-5, f"{name} interpolation error {err:.2e} km"


def test_conical_shadow_durations_at_equinox_geo(epoch, full_model):
    """ATS-3 eclipse on 25 Sept 1968: umbra and penumbra durations from the disk geometry."""
    t = np.arange(0.0, 86400.0, 1.0)
    r_itrs = G.geostationary_state(epoch)[:3] @ np.asarray(F.gcrs_to_itrs(full_model.rotation, 0.0)).T

    @jax.jit
    @jax.vmap
    def nu_and_sun(s):
        sun = F.chebyshev_position(full_model.sun, s)
        pos = F.gcrs_to_itrs(full_model.rotation, s).T @ jnp.asarray(r_itrs)
        return F.shadow_fraction(pos, sun), sun

    nu, sun = (np.asarray(x) for x in nu_and_sun(jnp.asarray(t)))
    umbra_s, shadow_s = float(np.sum(nu == 0.0)), float(np.sum(nu < 1.0))
    # Reference: circular equatorial orbit, Sun at declination delta, apparent
    # radii a (Sun) and b (Earth) from GEO; the angle to the anti-Sun point
    # shrinks at the solar-day rate.
    d_sun = np.linalg.norm(sun, axis=1)
    delta = np.arcsin(sun[:, 2] / d_sun)[np.argmin(nu)]
    b = np.arcsin(F.R_EARTH_KM / G.synchronous_radius_km())
    a = np.arcsin(F.R_SUN_KM / d_sun.mean())
    rate = 2 * np.pi / 86400.0
    umbra_ref = 2 * np.arccos(np.cos(b - a) / np.cos(delta)) / rate
    shadow_ref = 2 * np.arccos(np.cos(b + a) / np.cos(delta)) / rate
    assert abs(umbra_s - umbra_ref) < 20 and abs(shadow_s - shadow_ref) < 20, (  # noqa: E501
        f"umbra {umbra_s:.0f} s vs {umbra_ref:.0f} s; shadow {shadow_s:.0f} s vs {shadow_ref:.0f} s")
    assert 3600 < umbra_s < 4400, f"equinox GEO umbra ~70 min, got {umbra_s / 60:.1f} min"
    part = nu[(nu > 0) & (nu < 1)]
    assert part.size > 100 and np.all(np.abs(np.diff(nu)) < 0.02), "nu continuous through the penumbra"


# ---------------------------------------------------------------- integrator

def test_two_body_kepler_energy_and_dense_output_over_one_geo_day():
    a, e = 42164.17, 0.1
    x0 = _kepler_states(a, e, np.array(0.0))
    n_steps = GEO_DAY_STEPS
    traj = I.propagate_orbit(F.ForceModel(), 0.0, x0, I.GEO_STEP_S, n_steps)
    n = np.sqrt(GM / a**3)
    ref = _kepler_states(a, e, n * np.asarray(traj.t_s))
    err_km = np.abs(np.asarray(traj.state)[:, :3] - ref[:, :3]).max()
    assert err_km < 1e-6, f"two-body position error over one day {err_km * 1e6:.3f} mm"
    st = np.asarray(traj.state)
    energy = 0.5 * np.sum(st[:, 3:] ** 2, 1) - GM / np.linalg.norm(st[:, :3], axis=1)
    drift = np.abs(energy - energy[0]).max() / abs(energy[0])
    assert drift < 1e-13, f"energy drift {drift:.1e}"
    tq = np.linspace(0.0, n_steps * I.GEO_STEP_S - 1.0, 41) + 123.4
    dense = np.stack([np.asarray(I.interpolate_state(traj, s)) for s in tq])
    ref_q = _kepler_states(a, e, n * tq)
    assert np.abs(dense[:, :3] - ref_q[:, :3]).max() < 1e-5, "dense position (km)"
    assert np.abs(dense[:, 3:] - ref_q[:, 3:]).max() < 1e-8, "dense velocity (km/s)"


def test_jacobi_constant_in_the_rotating_degree4_field(epoch):
    """E - omega . h is conserved in a uniformly rotating field; E alone is not."""
    model = F.ForceModel(*F.unnormalized_coefficients(4, 4), rotation=F.earth_rotation(epoch))
    x0 = _kepler_states(30000.0, 0.3, np.array(0.0)) @ np.kron(np.eye(2), _rot_x(0.5)).T
    traj = I.propagate_orbit(model, 0.0, x0, 120.0, 720)
    st, t = np.asarray(traj.state), np.asarray(traj.t_s)
    axis = np.asarray(model.rotation.gcrs_to_itrs_epoch)[2]           # ITRS pole in GCRS
    u = np.asarray(jax.jit(jax.vmap(lambda s, x: model.potential(s, x[:3])))(traj.t_s, traj.state))
    energy = 0.5 * np.sum(st[:, 3:] ** 2, 1) - u
    jacobi = energy - model.rotation.rate_rad_s * np.cross(st[:, :3], st[:, 3:]) @ axis
    dj = np.ptp(jacobi) / abs(jacobi[0])
    de = np.ptp(energy) / abs(energy[0])
    assert dj < 1e-12, f"Jacobi drift {dj:.1e}"
    assert de > 1e3 * dj, f"energy varies ({de:.1e}) far more than the Jacobi constant ({dj:.1e})"


def _rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_stm_against_central_differences_full_model(epoch, full_model):
    x0 = G.geostationary_state(epoch)
    h, n_steps = I.GEO_STEP_S, GEO_DAY_STEPS
    traj = I.propagate_orbit(full_model, 0.0, x0, h, n_steps, True)
    phi = np.asarray(traj.stm[-1])
    steps = np.array([1e-1] * 3 + [1e-5] * 3)   # km, km/s
    ends = [np.asarray(I.final_state(full_model, 0.0, x0 + sign * dx, h, n_steps))
            for sign in (1.0, -1.0) for dx in np.diag(steps)]
    fd = ((np.stack(ends[:6]) - np.stack(ends[6:])) / (2 * steps[:, None])).T
    rel = np.abs(phi - fd).max(axis=0) / np.abs(fd).max(axis=0)
    assert rel.max() < 1e-6, f"STM columns vs central differences (through the eclipse): rel {rel}"
    # Dense STM at mid-step 40.5 against node 81 of a half-step propagation.
    stm_q = np.asarray(I.interpolate_stm(traj, 40.5 * h))
    half = np.asarray(I.propagate_orbit(full_model, 0.0, x0, h / 2, n_steps, True).stm[81])
    rel_q = np.abs(stm_q - half).max() / np.abs(half).max()
    assert rel_q < 1e-7, f"cubic Hermite STM at mid-step: rel {rel_q:.1e}"


def test_variational_stm_equals_autodiff_through_the_integrator():
    model = F.ForceModel(*F.unnormalized_coefficients(2, 0))
    x0 = _kepler_states(7000.0, 0.02, np.array(0.3)) @ np.kron(np.eye(2), _rot_x(0.9)).T
    traj = I.propagate_orbit(model, 0.0, x0, 30.0, 200, True)
    jac = np.asarray(jax.jacfwd(lambda x: I.final_state(model, 0.0, x, 30.0, 200))(jnp.asarray(x0)))
    rel = np.abs(jac - np.asarray(traj.stm[-1])).max() / np.abs(jac).max()
    assert rel < 1e-10, f"variational vs jacfwd: rel {rel:.1e}"


# ---------------------------------------------------------------- probe (seed 001 eqs. 18-19)

def test_probe_closed_form_reproduces_the_seed_figures():
    """Figure 4-9 text: 24 h orbit, 1 mph; -15 miles at 12 h (radial), -72 miles at 24 h (tangential)."""
    n = 2 * np.pi / 86400.0
    r6, _, _ = np.asarray(P.probe_rsz(P.MPH_TO_M_S, 0.0, 0.0, n * 6 * 3600.0, n)) / MILE_M
    _, s12, _ = np.asarray(P.probe_rsz(P.MPH_TO_M_S, 0.0, 0.0, n * 12 * 3600.0, n)) / MILE_M
    r12 = float(P.probe_rsz(P.MPH_TO_M_S, 0.0, 0.0, n * 12 * 3600.0, n)[0])
    _, s24, _ = np.asarray(P.probe_rsz(P.MPH_TO_M_S, np.pi / 2, 0.0, n * 86400.0, n)) / MILE_M
    assert abs(s12 + 15) < 0.5 and abs(r12) < 1e-9, f"radial ejection at 12 h: s {s12:.2f} mi"
    assert abs(s24 + 72) < 0.5, f"tangential ejection at 24 h: s {s24:.2f} mi"
    # "approximately 3 miles" at 6 h: the closed form gives dv/n = 3.82 miles.
    assert 3.0 < r6 < 4.0, f"max radial distance {r6:.2f} mi"


def test_probe_direction_eq19_and_its_small_angle_expansion():
    rng = np.random.default_rng(6)
    for A0, E0 in rng.uniform([-np.pi, -1.2], [np.pi, 1.2], size=(20, 2)):
        nu = 0.3
        rsz = np.asarray(P.probe_rsz(1.0, A0, E0, nu, 1.0))
        A, E = (float(x) for x in P.probe_direction(A0, E0, nu))
        assert np.angle(np.exp(1j * (A - np.arctan2(rsz[1], rsz[0])))) == pytest.approx(0.0, abs=1e-12)
        assert E == pytest.approx(np.arcsin(rsz[2] / np.linalg.norm(rsz)), abs=1e-12)
        # Our second-order expansion leaves O(nu^3): shrinking nu by 2 cuts the residual ~8x.
        res = []
        for v in (0.02, 0.01):
            exact = np.array([float(x) for x in P.probe_direction(A0, E0, v)])
            approx = np.array([float(x) for x in P.probe_direction_small_angle(A0, E0, v)])
            d = exact - approx
            d[0] = np.angle(np.exp(1j * d[0]))
            res.append(np.abs(d).max())
        assert res[1] < 1e-5 and res[0] / res[1] > 6.0, f"expansion residuals {res}"


def test_numerical_probe_agrees_with_the_closed_form_to_second_order():
    """3 ft/s from a circular GEO orbit, 6 h, point-mass Earth (the seed's assumption)."""
    a = 42164.17
    n = np.sqrt(GM / a**3)
    x1 = np.array([a, 0.0, 0.0, 0.0, a * n, 0.0])
    dirs = [(0.0, 0.0), (np.pi / 2, 0.0), (0.7, 0.4), (2.0, -0.8), (0.0, np.pi / 2)]
    n_steps, h = 72, 300.0
    model = F.ForceModel()

    def probes(speed_km_s):
        out = [x1]
        for A0, E0 in dirs:
            x2 = x1.copy()
            x2[3:] += np.asarray(P.ejection_velocity(speed_km_s, A0, E0, jnp.asarray(x1[:3]), jnp.asarray(x1[3:])))
            out.append(x2)
        return np.asarray(jax.vmap(lambda x: I.propagate_orbit(model, 0.0, x, h, n_steps).state)(jnp.asarray(out)))

    t = np.arange(n_steps + 1) * h
    worst = {}
    for speed in (3.0 * P.FT_S_TO_M_S * 1e-3, 1.5 * P.FT_S_TO_M_S * 1e-3):   # 3 ft/s and half
        st = probes(speed)
        basis = np.stack([np.asarray(P.rsz_basis(s[:3], s[3:])) for s in st[0]])
        for k, (A0, E0) in enumerate(dirs):
            rel = np.einsum("tij,tj->ti", basis, st[k + 1, :, :3] - st[0, :, :3])
            cw = np.stack([np.asarray(P.probe_rsz(speed, A0, E0, n * s, n)) for s in t])
            err = np.linalg.norm(rel - cw, axis=1).max()
            rho = np.linalg.norm(rel, axis=1).max()
            assert err < rho**2 / a, f"A0 {A0} E0 {E0}: {err * 1e3:.2f} m vs rho^2/r {rho**2 / a * 1e3:.2f} m"
            worst.setdefault((A0, E0), []).append(err)
    ratios = [e[0] / e[1] for e in worst.values()]
    assert all(3.6 < q < 4.4 for q in ratios), f"error scales as dv^2: ratios {ratios}"


# ---------------------------------------------------------------- Moore's mean elements (seed 000 App. I)

def _moore_orbit():
    ra, rp = F.R_EARTH_KM + 1040.0, F.R_EARTH_KM + 220.0
    return 0.5 * (ra + rp), (ra - rp) / (ra + rp), np.radians(28.8)


def test_moore_k_is_gm_and_the_period_of_his_orbit():
    sqrt_k = np.sqrt(GM * 1e-9 * (86400.0 / (2 * np.pi)) ** 2)    # Mm^1.5 rev/day
    assert abs(sqrt_k - 274.5) < 0.05, f"sqrt(GM) = {sqrt_k:.3f} in Moore's units vs 274.5"
    a, e, inc = _moore_orbit()
    rev_day = 86400.0 / (2 * np.pi) * float(ME.j2_secular_rates(a, e, inc)[2])
    assert ME.moore_semi_major_axis_km(rev_day) == pytest.approx(a, rel=2e-3)   # J2 shifts Mdot by ~1e-3
    period_min = 1440.0 / rev_day
    assert abs(period_min - 90.0) / 90.0 < 0.1, f"period {period_min:.1f} min vs Moore's round 90 min"


def test_moore_formulas_are_two_body_motion_without_rates():
    a, e, inc = _moore_orbit()
    el = ME.MeanElements(a, e, inc, 0.3, 0.0, 1.0, 0.0, 0.5, np.sqrt(GM / a**3))
    t = 30.0 * np.arange(201)
    mine = np.asarray(jax.jit(jax.vmap(lambda s: jnp.concatenate(ME.position_velocity(el, s))))(jnp.asarray(t)))
    traj = I.propagate_orbit(F.ForceModel(), 0.0, mine[0], 30.0, 200)
    err = np.abs(mine - np.asarray(traj.state)).max(axis=0)
    assert err[:3].max() < 1e-6 and err[3:].max() < 1e-9, f"Moore vs integrated Kepler {err}"


def test_j2_secular_rates_against_numerical_integration():
    """Node, perigee and argument-of-latitude rates of a J2-only day, 220 x 1040 km at 28.8 deg."""
    a, e, inc = _moore_orbit()
    x0 = _kepler_states(a, e, np.array(0.5)) @ np.kron(np.eye(2), _rot_x(inc)).T
    traj = I.propagate_orbit(F.ForceModel(*F.unnormalized_coefficients(2, 0)), 0.0, x0, 30.0, 2880)
    st, t = np.asarray(traj.state), np.asarray(traj.t_s)
    a_o, e_o, i_o, raan, argp, _ = ME.osculating_elements(st[:, :3], st[:, 3:])
    node = np.stack([np.cos(raan), np.sin(raan), 0 * raan], -1)
    h = np.cross(st[:, :3], st[:, 3:])
    h /= np.linalg.norm(h, axis=1)[:, None]
    arg_lat = np.arctan2(np.sum(st[:, :3] * np.cross(h, node), 1), np.sum(st[:, :3] * node, 1))
    # First-order theory with the day-averaged elements; its neglected terms are
    # O(J2 (R/p)^2) ~ 1e-3 relative (second-order secular, residual short-period).
    ref = [float(x) for x in ME.j2_secular_rates(a_o.mean(), e_o.mean(), i_o.mean())]
    got = [np.polyfit(t, np.unwrap(y), 1)[0] for y in (raan, argp, arg_lat)]
    node_deg_day = np.degrees(got[0]) * 86400
    assert got[0] / ref[0] - 1 == pytest.approx(0, abs=5e-3), f"node {node_deg_day:.3f} deg/day vs {np.degrees(ref[0]) * 86400:.3f}"
    assert got[1] / ref[1] - 1 == pytest.approx(0, abs=2e-2), f"perigee {got[1]:.4e} vs {ref[1]:.4e} rad/s"
    assert got[2] / (ref[1] + ref[2]) - 1 == pytest.approx(0, abs=1e-3), "argument of latitude rate"
    assert -7.0 < node_deg_day < -5.0, f"node regression {node_deg_day:.2f} deg/day (Moore: ~5 deg/day)"


# ---------------------------------------------------------------- ATS-3 on station

def test_geostationary_drift_over_one_day(epoch, full_model):
    """Start at the idealized point 47 deg W; drift from J2, the tesserals and the Sun/Moon."""
    from spintrack.models.ephemeris import spacecraft_geostationary

    n_steps = GEO_DAY_STEPS
    t_end = n_steps * I.GEO_STEP_S
    x0 = G.geostationary_state(epoch)
    end = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + t_end / 86400.0)
    p_ideal, v_ideal = spacecraft_geostationary(end, G.ATS3_LONGITUDE_DEG, 0.0, G.synchronous_radius_km())
    along = np.cross(np.cross(p_ideal, v_ideal), p_ideal)
    along /= np.linalg.norm(along)
    rot = full_model.rotation

    def finish(model):
        return np.asarray(I.propagate_orbit(model, 0.0, x0, I.GEO_STEP_S, n_steps).state[-1, :3])

    j2_end = finish(F.ForceModel(*F.unnormalized_coefficients(2, 0), rotation=rot))
    d_j2 = np.linalg.norm(j2_end - p_ideal)
    assert d_j2 < 0.1, f"J2 only from the J2 synchronous radius: {d_j2:.3f} km (point mass would drift ~20 km)"

    # Tesseral (m > 0) forces at 47 W, constant along the day: Hill's equations
    # give an along-track offset (f tangential, g radial)
    #   y = -3/2 f t^2 + 4 f / n^2 (1 - cos n t) - 2 g / n^2 (n t - sin n t).
    C, S = F.unnormalized_coefficients(4, 4)
    r_itrs = np.asarray(F.gcrs_to_itrs(rot, 0.0)) @ x0[:3]
    grad = _fd_gradient(lambda x: _legendre_potential(x, C, S, order_min=1), r_itrs, 1.0)
    east = np.cross([0.0, 0.0, 1.0], r_itrs)
    east /= np.linalg.norm(east)
    f, g = grad @ east, grad @ (r_itrs / np.linalg.norm(r_itrs))
    n = F.EARTH_ROTATION_RATE_RAD_S
    nt = n * t_end
    predicted = -1.5 * f * t_end**2 + 4 * f / n**2 * (1 - np.cos(nt)) - 2 * g / n**2 * (nt - np.sin(nt))
    deg4_end = finish(F.ForceModel(C, S, rotation=rot))
    measured = (deg4_end - j2_end) @ along
    assert measured == pytest.approx(predicted, rel=0.02), f"tesseral along-track {measured:.3f} km vs {predicted:.3f} km"

    # Full model: the luni-solar tide (GM_b r / d_b^3 ~ 5e-9 km/s^2) dominates;
    # its Hill response is bounded by 3/2 a_tide T^2.
    full_end = finish(full_model)
    d_full = np.linalg.norm(full_end - p_ideal)
    a_tide = (F.GM_MOON_KM3_S2 / 384400.0**3 + F.GM_SUN_KM3_S2 / F.AU_KM**3) * 42164.0
    bound = 1.5 * a_tide * t_end**2
    assert 1.0 < d_full < bound, f"full-model drift {d_full:.2f} km after one day (bound {bound:.0f} km)"
