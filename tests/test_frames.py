"""Frames H, R, B (seed 001, Chapter 3 I.A) against the report's tables and
analytic identities."""
import numpy as np
import pytest

from spintrack.models.frames import (B_matrix, H_matrix, R_matrix, angular_separation_deg, axis_to_ra_dec, ra_dec_to_axis, spin_axis, well_conditioned_frame, xi_from_axis)
from spintrack.models.seed_tables import load_table

# The printed xi are rounded to 0.001 deg (3-VII) or 0.00001 deg (3-VI): a
# rounding of 0.0005 deg moves the axis by up to 0.0005*sqrt(2) deg = 2.5 arcsec.
# Compare on the sky (shared/README: near the pole alpha is ill-conditioned).
ROUNDING_ARCSEC = {"3-V": 2.6, "3-VII": 2.6}
# The tables print alpha to 0.001-0.01 deg and delta to 0.001 deg: at
# delta ~ -89 deg, 0.005 deg of alpha is 0.005 * cos(delta) * 3600 < 0.4 arcsec.
PRINT_ARCSEC = {"3-V": 3.6 * 0.5 + 0.4, "3-VII": 3.6 * 0.5 + 0.4}
# From Day 151 on the printed delta is 0.0006-0.0016 deg less negative than H
# gives (shared/README), at most ~8 arcsec on the sky.
LATE_OFFSET_ARCSEC = 8.0


def _sky_differences(name):
    rows = load_table(name)
    rows = rows[~np.isnan(rows["ra_deg"])] if "ra_deg" in rows.dtype.names else rows
    axis = spin_axis(rows["xi1_deg"], rows["xi2_deg"])
    printed = ra_dec_to_axis(rows["ra_deg"], rows["dec_deg"])
    return rows, angular_separation_deg(axis, printed) * 3600.0


def test_spin_axis_is_third_row_of_H():
    for xi1, xi2 in [(179.346, -0.805), (10.0, 30.0), (250.0, -70.0)]:
        H = np.asarray(H_matrix(xi1, xi2))
        np.testing.assert_allclose(H[2], spin_axis(xi1, xi2), atol=1e-15)
        np.testing.assert_allclose(H @ H.T, np.eye(3), atol=1e-14)


def test_table_3V_alpha_delta_follow_from_xi():
    rows, diff = _sky_differences("table_3-V")
    limit = ROUNDING_ARCSEC["3-V"] + PRINT_ARCSEC["3-V"]
    worst = int(np.argmax(diff))
    assert diff.max() < limit, (f"Table 3-V: largest axis difference {diff.max():.2f} arcsec "
                                f"(day {rows['day'][worst]}) exceeds rounding {limit:.1f}")
    print(f"Table 3-V: largest difference {diff.max():.2f} arcsec over {len(rows)} rows")


def test_table_3VII_alpha_delta_follow_from_xi():
    rows, diff = _sky_differences("table_3-VII")
    misprinted = np.isin(rows["day"], [97, 270])  # shared/README: rows 97e and 270e alpha misprinted
    early = (rows["day"] < 151) & ~misprinted
    late = (rows["day"] >= 151) & ~misprinted
    limit = ROUNDING_ARCSEC["3-VII"] + PRINT_ARCSEC["3-VII"]
    assert diff[early].max() < limit, f"Table 3-VII before Day 151: largest {diff[early].max():.2f} arcsec"
    assert diff[late].max() < limit + LATE_OFFSET_ARCSEC, (
        f"Table 3-VII from Day 151: largest {diff[late].max():.2f} arcsec")
    # The misprinted rows really are off: 0.1 deg of alpha at delta -89.5 is ~3 arcsec,
    # at delta -88.956 (Day 270) ~6.5 arcsec.
    assert diff[misprinted].min() > 2.5, f"rows 97e/270e differ by only {diff[misprinted]} arcsec"
    print(f"Table 3-VII: largest difference {diff[~misprinted].max():.2f} arcsec "
          f"(misprinted rows 97e, 270e: {np.round(diff[misprinted], 1)} arcsec)")


def test_R_is_rotation_about_k3():
    R = np.asarray(R_matrix(30.0))
    np.testing.assert_allclose(R @ np.array([0, 0, 1.0]), [0, 0, 1.0], atol=1e-15)
    # i4 = R i3 components: the body x axis seen in S3 is at azimuth +s
    np.testing.assert_allclose(R.T @ np.array([1.0, 0, 0]), [np.cos(np.pi / 6), np.sin(np.pi / 6), 0], atol=1e-15)


def test_B_second_row_is_B2VEC():
    sigma, rho = 84.437, -10.903
    B = np.asarray(B_matrix(sigma, rho))
    s, r = np.radians(sigma), np.radians(rho)
    np.testing.assert_allclose(B[1], [-np.sin(r) * np.cos(s), np.cos(r), np.sin(r) * np.sin(s)], atol=1e-15)
    np.testing.assert_allclose(B[2], [np.sin(s), 0.0, np.cos(s)], atol=1e-15)  # k5: the vertex
    np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-14)


@pytest.mark.parametrize("ra,dec", [(219.09, -88.962), (0.0, 0.0), (123.4, 45.6), (359.9, -12.0), (77.0, 89.99)])
def test_xi_round_trip(ra, dec):
    axis = ra_dec_to_axis(ra, dec)
    xi1, xi2 = xi_from_axis(axis)
    np.testing.assert_allclose(spin_axis(xi1, xi2), axis, atol=1e-14)
    ra2, dec2 = axis_to_ra_dec(spin_axis(xi1, xi2))
    assert angular_separation_deg(ra_dec_to_axis(ra2, dec2), axis) < 1e-10


def test_well_conditioned_near_i1():
    # At k3 = i1 the printed angles are singular: d(k3)/d(xi1) = 0.
    def conditioning(P, xi1, xi2):
        eps = 1e-6
        J = np.stack([(spin_axis(xi1 + eps, xi2) - spin_axis(xi1 - eps, xi2)) / (2 * eps),
                      (spin_axis(xi1, xi2 + eps) - spin_axis(xi1, xi2 - eps)) / (2 * eps)], axis=1)
        sv = np.linalg.svd(P.T @ J, compute_uv=False)
        return sv.min() / sv.max()

    axis = ra_dec_to_axis(1.0, 0.5)  # 1.1 deg from i1
    x1, x2 = xi_from_axis(axis)
    assert conditioning(np.eye(3), x1, x2) < 0.03
    P, y1, y2 = well_conditioned_frame(axis)
    np.testing.assert_allclose(P.T @ spin_axis(y1, y2), axis, atol=1e-14)
    assert conditioning(P, y1, y2) > 0.99
    # far from i1 the report's angles are kept
    P, y1, y2 = well_conditioned_frame(spin_axis(179.346, -0.805))
    np.testing.assert_allclose(P, np.eye(3))
    assert abs(y1 - 179.346) < 1e-9 and abs(y2 + 0.805) < 1e-9
