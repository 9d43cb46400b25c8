"""spintrack.models.orbit.dop853_tableau: the DOP853 coefficients and the order of the integrator.

References, each independent of the transcribed numbers: the Runge-Kutta order conditions
(J. C. Butcher's rooted-tree conditions, as in Hairer, Norsett & Wanner, *Solving ODEs I*,
2nd ed., Sec. II.2: order p iff sum_i b_i Phi_i(t) = 1/gamma(t) for every rooted tree t with
|t| <= p; the numbers of trees per order, 1, 1, 2, 4, 9, 20, 48, 115, 286, are OEIS
A000081); the analytic solutions of y' = y and of the Kepler problem; and, where scipy still
ships it, scipy's own copy of the same published tableau.
"""
from __future__ import annotations

import importlib
from functools import lru_cache

import numpy as np
import pytest

from spintrack.models.jaxconfig import jnp
from spintrack.models.orbit import dop853_tableau as T
from spintrack.models.orbit import forces as F
from spintrack.models.orbit import integrate as I

GM = F.GM_EARTH_KM3_S2


@lru_cache(None)
def _trees(order: int) -> tuple:
    """Rooted trees with ``order`` vertices, each a sorted tuple of its root's subtrees."""
    if order == 1:
        return ((),)
    found = set()

    def grow(remaining, children):
        if remaining == 0:
            found.add(tuple(sorted(children)))
            return
        for k in range(1, remaining + 1):
            for sub in _trees(k):
                grow(remaining - k, children + [sub])

    grow(order - 1, [])
    return tuple(sorted(found))


def _size(tree) -> int:
    return 1 + sum(_size(c) for c in tree)


def _gamma(tree) -> float:
    """Density gamma(t) = |t| * prod gamma(subtrees) (HNW I, Sec. II.2)."""
    return _size(tree) * float(np.prod([_gamma(c) for c in tree]))


def _phi(tree, A) -> np.ndarray:
    """Elementary weights per stage: Phi_i(t) = prod over subtrees u of sum_j a_ij Phi_j(u)."""
    out = np.ones(A.shape[0])
    for sub in tree:
        out = out * (A @ _phi(sub, A))
    return out


def test_tableau_shape_and_row_sums():
    A, B, C = T.A, T.B, T.C
    assert A.dtype == B.dtype == C.dtype == np.float64
    assert A.shape == (12, 12) and B.shape == C.shape == (12,)
    assert np.all(np.triu(A) == 0.0), "explicit method: A strictly lower triangular"
    assert C[0] == 0.0 and C[-1] == 1.0
    assert np.abs(A.sum(axis=1) - C).max() < 1e-15, "c_i = sum_j a_ij"
    assert abs(B.sum() - 1.0) < 1e-15


def test_quadrature_conditions_of_order_8():
    """sum_i b_i c_i^(k-1) = 1/k for k = 1..8, and not for k = 9 (the order is exactly 8)."""
    res = np.array([T.B @ T.C ** (k - 1) - 1.0 / k for k in range(1, 9)])
    assert np.abs(res).max() < 1e-15, res
    assert abs(T.B @ T.C**8 - 1.0 / 9) > 1e-6


def test_all_200_rooted_tree_conditions_up_to_order_8():
    counts = [len(_trees(n)) for n in range(1, 10)]
    assert counts == [1, 1, 2, 4, 9, 20, 48, 115, 286], counts      # OEIS A000081
    worst = {n: max(abs(T.B @ _phi(t, T.A) * _gamma(t) - 1.0) for t in _trees(n)) for n in range(1, 10)}
    for n in range(1, 9):
        assert worst[n] < 1e-13, f"order-{n} conditions: worst relative residual {worst[n]:.1e}"
    assert worst[9] > 1e-3, "some order-9 condition must fail for an 8th-order method"


def test_integrator_is_eighth_order_on_y_equals_y():
    """Global error at t = 2 of y' = y, y(0) = 1, against e^2: halving h divides it by ~2^8."""
    err = {}
    for h in (0.5, 0.25, 0.125):
        _, ys, _ = I.integrate_fixed(lambda t, y: y, 0.0, jnp.ones(1), h, int(round(2.0 / h)))
        err[h] = abs(float(ys[-1, 0]) - np.exp(2.0))
    orders = [np.log2(err[0.5] / err[0.25]), np.log2(err[0.25] / err[0.125])]
    assert all(7.5 < p < 8.5 for p in orders), f"observed orders {orders}, errors {err}"


def test_integrator_is_eighth_order_on_a_kepler_orbit():
    """One period of an e = 0.1 GEO-size orbit against Kepler's equation, step h and h/2."""
    a, e = 42164.17, 0.1
    period = 2 * np.pi * np.sqrt(a**3 / GM)
    x0 = _kepler_state(a, e, 0.0)
    ref = _kepler_state(a, e, 2 * np.pi)
    err = {}
    for n in (32, 48, 64, 96):
        traj = I.propagate_orbit(F.ForceModel(), 0.0, x0, period / n, n)
        err[n] = np.linalg.norm(np.asarray(traj.state[-1])[:3] - ref[:3])
    orders = [np.log2(err[32] / err[64]), np.log2(err[48] / err[96])]
    assert all(7.5 < p < 8.5 for p in orders), f"observed orders {orders}, errors (km) {err}"


def _kepler_state(a, e, mean_anomaly):
    """Two-body state in the orbit plane from Kepler's equation (Newton iteration)."""
    E = mean_anomaly
    for _ in range(40):
        E = E - (E - e * np.sin(E) - mean_anomaly) / (1 - e * np.cos(E))
    Ed = np.sqrt(GM / a**3) / (1 - e * np.cos(E))
    b = a * np.sqrt(1 - e * e)
    return np.array([a * (np.cos(E) - e), b * np.sin(E), 0.0, -a * np.sin(E) * Ed, b * np.cos(E) * Ed, 0.0])


def test_same_numbers_as_scipys_copy_of_the_published_tableau():
    """Cross-check only, skipped once scipy drops its private module: bit-for-bit the same doubles,
    so the integrator's output is unchanged by the move to the project's own transcription."""
    try:
        dop = importlib.import_module("scipy.integrate._ivp.dop853_coefficients")
    except ImportError:
        pytest.skip("scipy no longer ships scipy.integrate._ivp.dop853_coefficients")
    n = dop.N_STAGES
    assert np.array_equal(T.A, dop.A[:n, :n])
    assert np.array_equal(T.B, dop.B)
    assert np.array_equal(T.C, dop.C[:n])
