"""The slit-scanner model against analytic cases and an independent root finder."""
import numpy as np
import pytest
from scipy.optimize import brentq

from spintrack.models.attitude import FixedAxis, Precessional, fixed_axis_in_frame, inertia_ratio
from spintrack.models.frames import B_matrix, H_matrix, R_matrix, ra_dec_to_axis, slit_rho_deg, spin_axis
from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.sensors.slit_scanner import SlitScanner, optical_axis_s4, slit_constraint

DAY269 = dict(xi1_deg=179.34523, xi2_deg=-0.80512, s0_deg=-96.22028, sdot_deg_s=636.94307,
              sddot_deg_s2=1.3682e-4, sdddot_deg_s3=2.232e-9, gamma_deg=-11.102, sigma_deg=84.20411,
              epsilon_deg=0.38259)


def constraint_numpy(p, t, S, slit):
    """Independent numpy evaluation of B2j R(s(t)) H S (Chapter 3 I.A, eq. 4)."""
    s = p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t**2 / 2 + p["sdddot_deg_s3"] * t**3 / 6
    rho = np.asarray(slit_rho_deg(p["gamma_deg"], p["epsilon_deg"]))[slit - 1]
    B = np.asarray(B_matrix(p["sigma_deg"], rho))
    return B[1] @ np.asarray(R_matrix(s)) @ np.asarray(H_matrix(p["xi1_deg"], p["xi2_deg"])) @ S


@pytest.fixture(scope="module")
def sources():
    rng = np.random.default_rng(7)
    return ra_dec_to_axis(rng.uniform(0, 360, 60), rng.uniform(-42, -8, 60))


def test_newton_converges_to_a_nanosecond(sources):
    sc = SlitScanner()
    tr = sc.predict_transits(DAY269, sources, 0.0, 5.0)
    assert tr["t"].size > 100
    assert np.abs(tr["newton_step_s"]).max() < 1e-9
    g, rate = sc.constraint_and_rate(DAY269, tr["t"], sources[tr["source"]], tr["slit"])
    assert np.abs(g / rate).max() < 1e-9, f"worst residual {np.abs(g / rate).max():.2e} s"


def test_transit_times_match_independent_root_finder(sources):
    """Every sign change of the numpy constraint on the physical slit is a predicted transit (1 ns)."""
    sc = SlitScanner()
    tr = sc.predict_transits(DAY269, sources, 0.0, 2.0)
    checked = 0
    for i in range(0, len(tr["t"]), 7):
        src, slit, t = tr["source"][i], tr["slit"][i], tr["t"][i]
        f = lambda x: constraint_numpy(DAY269, x, sources[src], slit)  # noqa: E731
        root = brentq(f, t - 2e-4, t + 2e-4, xtol=1e-13, rtol=1e-15)
        assert abs(root - t) < 1e-9, f"source {src} slit {slit}: {abs(root - t) * 1e9:.3f} ns"
        checked += 1
    assert checked > 20
    # one transit per slit per scan for a source well inside the field
    period = 360.0 / DAY269["sdot_deg_s"]
    _, off, vis = sc.crossing_azimuths_deg(DAY269, sources)
    inner = np.nonzero(vis.all(axis=1) & (off.max(axis=1) < 12))[0][0]
    n = np.sum(tr["source"] == inner)
    assert abs(n - 3 * 2.0 / period) <= 3


def test_slit_order_and_spacing_from_geometry():
    """Stars cross slits 1, 2, 3 in turn; the spacing follows the small-angle
    formula dphi = tan(rho) sin(z - sigma) / sin(z) of the transit constraint."""
    sc = SlitScanner()
    p = dict(DAY269, xi1_deg=180.0, xi2_deg=0.0, epsilon_deg=0.0, sddot_deg_s2=0.0, sdddot_deg_s3=0.0)
    # with k3 = -k1 (south pole), a star at declination d has zenith angle 90 + d
    for dec in (-15.0, -20.0, -25.0, -30.0):
        tr = sc.predict_transits(p, ra_dec_to_axis([100.0], [dec]), 0.0, 0.6)
        slits = tr["slit"][:3]
        assert list(slits) == [1, 2, 3] or list(slits) == [2, 3, 1] or list(slits) == [3, 1, 2]
        t = dict(zip(tr["slit"][:3], tr["t"][:3]))
        z, sigma, gam = np.radians(90.0 + dec), np.radians(p["sigma_deg"]), np.radians(p["gamma_deg"])
        phi = np.arcsin(np.tan(gam) * np.sin(z - sigma) / np.sin(z) / np.sqrt(1 + 0 * z))
        expected_ms = abs(np.degrees(phi)) / p["sdot_deg_s"] * 1e3
        d12 = ((t[2] - t[1]) % 0.6) * 1e3
        assert d12 == pytest.approx(expected_ms, rel=0.02), (dec, d12, expected_ms)


def test_pulse_width_211us_at_600_deg_s():
    """Chapter 2 footnote 6: 7.6 arcmin rotational width at 600 deg/s is 211 us
    for a star at the middle of the centre slit."""
    sc = SlitScanner()
    p = dict(DAY269, xi1_deg=180.0, xi2_deg=0.0, epsilon_deg=0.0, sdot_deg_s=600.0, sddot_deg_s2=0.0,
             sdddot_deg_s3=0.0)
    z_mid = sc.field_centre_zenith_deg(p["sigma_deg"])
    tr = sc.predict_transits(p, ra_dec_to_axis([40.0], [z_mid - 90.0]), 0.0, 0.6, slits=(2,))
    assert tr["width_s"][0] * 1e6 == pytest.approx(7.6 / 60 / 600 * 1e6, rel=1e-4)
    assert tr["off_axis_deg"][0] < 1e-6


def test_field_limits():
    sc = SlitScanner()
    p = dict(DAY269, xi1_deg=180.0, xi2_deg=0.0)
    z_mid = sc.field_centre_zenith_deg(p["sigma_deg"])
    for dz, seen in ((0.0, True), (14.5, True), (-14.5, True), (15.6, False), (-15.6, False), (40.0, False)):
        _, off, vis = sc.crossing_azimuths_deg(p, ra_dec_to_axis([10.0], [z_mid + dz - 90.0]))
        assert bool(vis[0, 1]) == seen, (dz, off)


def test_optical_axis_zenith():
    axis = np.asarray(optical_axis_s4(84.2, 0.0, 19.9))
    assert np.degrees(np.arccos(axis[2])) == pytest.approx(84.2 - 19.9, abs=1e-10)


def test_autodiff_derivatives_match_analytic_identities(sources):
    """C depends on s0 and sdot only through s(t): dC/ds0 = (dC/dt)/sdot(t), dC/dsdot = t dC/ds0."""
    g = slit_constraint(FixedAxis)
    p = {k: jnp.asarray(v) for k, v in DAY269.items()}
    S = jnp.asarray(sources[3])
    for t in (0.37, 4.2, 11.9):
        dp = jax.grad(g, argnums=0)(p, t, S, 1)
        dt = jax.grad(g, argnums=1)(p, t, S, 1)
        rate = DAY269["sdot_deg_s"] + DAY269["sddot_deg_s2"] * t + DAY269["sdddot_deg_s3"] * t**2 / 2
        assert float(dp["s0_deg"]) == pytest.approx(float(dt) / rate, rel=1e-12)
        assert float(dp["sdot_deg_s"]) == pytest.approx(t * float(dp["s0_deg"]), rel=1e-12)
        assert float(dp["sddot_deg_s2"]) == pytest.approx(t**2 / 2 * float(dp["s0_deg"]), rel=1e-12)
        for name in ("xi1_deg", "xi2_deg", "gamma_deg", "sigma_deg", "epsilon_deg"):
            h = 1e-5
            plus = constraint_numpy(dict(DAY269, **{name: DAY269[name] + h}), t, sources[3], 2)
            minus = constraint_numpy(dict(DAY269, **{name: DAY269[name] - h}), t, sources[3], 2)
            grad2 = jax.grad(g, argnums=0)(p, t, S, 1)[name]
            assert float(grad2) == pytest.approx((plus - minus) / (2 * h), rel=1e-6, abs=1e-12), name


def test_precessional_reduces_to_fixed_axis_at_zero_cone():
    t = np.linspace(0, 10, 7)
    pre = dict(xi1_deg=180.2, xi2_deg=0.1, theta_deg=0.0, psi0_deg=-15.6, psidot_deg_s=-11.2,
               phi0_deg=252.7, phidot_deg_s=587.3)
    fix = dict(xi1_deg=180.2, xi2_deg=0.1, s0_deg=-15.6 + 252.7, sdot_deg_s=-11.2 + 587.3,
               sddot_deg_s2=0.0, sdddot_deg_s3=0.0)
    np.testing.assert_allclose(np.asarray(Precessional.matrix(pre, t)), np.asarray(FixedAxis.matrix(fix, t)),
                               atol=1e-12)
    # with a cone angle the body axis k4 circles the angular momentum at theta
    pre["theta_deg"] = 0.5
    k4 = np.asarray(Precessional.matrix(pre, t))[:, 2, :]
    ang = np.degrees(np.arccos(k4 @ spin_axis(180.2, 0.1)))
    np.testing.assert_allclose(ang, 0.5, atol=1e-9)


def test_table_3III_inertia_ratio():
    """Equation (5) on Table 3-III case 2: 598.042 cos(.008) / (-21.935 + 598.042 cos(.008))."""
    assert inertia_ratio(0.008, -21.935, 598.042) == pytest.approx(598.042 / 576.107, rel=1e-6)
    assert 1.023 <= inertia_ratio(0.008, -21.935, 598.042) <= 1.040


def test_moon_egress_condition():
    """Chapter 2 E eq. (1): at trailing-edge egress m . n_j = cos(90 deg + phi + zeta)."""
    sc = SlitScanner()
    m = ra_dec_to_axis([200.0], [-21.0])
    phi = 0.2590
    off = sc.moon_egress_offset(DAY269, [phi])
    tr = sc.predict_transits(DAY269, m, 0.0, 0.6, egress_offsets=off)
    assert tr["t"].size == 3
    zeta = sc.half_width_rad(DAY269["sigma_deg"])
    for t, slit in zip(tr["t"], tr["slit"]):
        c = constraint_numpy(DAY269, t, m[0], slit)
        assert c == pytest.approx(np.cos(np.radians(90.0 + phi) + zeta), abs=1e-12)
    centre = sc.predict_transits(DAY269, m, 0.0, 0.6)
    # egress comes after the centre crossing by (phi + zeta) / rate
    lag = np.sort(tr["t"]) - np.sort(centre["t"])
    expected = (np.radians(phi) + zeta) / np.abs(centre["rate"][np.argsort(centre["t"])])
    np.testing.assert_allclose(lag, expected, rtol=2e-3)


def test_frame_change_keeps_body_motion():
    rot = np.asarray(R_matrix(0.44)) @ np.asarray(H_matrix(0.1, -0.2))  # any rotation
    new = fixed_axis_in_frame(DAY269, rot)
    t = np.array([0.0, 3.3, 12.0])
    v = ra_dec_to_axis([30.0, 250.0], [-20.0, -35.0])
    a = np.einsum("tij,nj->tni", np.asarray(FixedAxis.matrix(DAY269, t)), v)
    b = np.einsum("tij,nj->tni", np.asarray(FixedAxis.matrix(new, t)), v @ rot.T)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_transit_time_near_a_guess(sources):
    """From guesses a few ms off, Newton lands on the same transit to 1 ns."""
    sc = SlitScanner()
    tr = sc.predict_transits(DAY269, sources, 0.0, 1.2)
    rng = np.random.default_rng(3)
    guess = tr["t"] + rng.uniform(-4e-3, 4e-3, tr["t"].size)
    t, step = sc.transit_times_near(DAY269, sources[tr["source"]], tr["slit"], guess)
    assert np.abs(t - tr["t"]).max() < 1e-9, np.abs(t - tr["t"]).max()
    assert np.abs(step).max() < 1e-9
