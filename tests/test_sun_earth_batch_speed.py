"""The sun/earth batch (Moore Appendix IV) from its default start: few iterations, truth within 4 sigma (issue 15).

A seeded Explorer XI tape (tests/test_sun_earth_batch.py's ``simulate_tape``:
the sensor models at a known truth, Gaussian noise at the configured sigmas)
solved with ``params0=None``: the Appendix III direct solution, its rival axes,
the horizon/terminator passes and the final fit. ``SunEarthSolution.iterations``
counts the Gauss-Newton iterations of every one of those fits (it was 151 for
this kind of tape before issue 15: one converged solve per rejection pass and
rival fits of up to 50 steps).
"""
from __future__ import annotations

import numpy as np
import pytest

from spintrack.filters.io.config import load_config
from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params
from spintrack.models.frames import angular_separation_deg
from spintrack.models.paths import data_dir
from tests.test_sun_earth_batch import FREE, simulate_tape


@pytest.mark.parametrize("seed", [11])
def test_default_start_converges_in_few_iterations_and_within_4_sigma(seed):
    from spintrack.filters.explorer import observations as seo

    config = load_config(data_dir() / "sensors" / "explorer11.toml")
    truth = explorer_params(ra_deg=110.0, dec_deg=25.0, s0_deg=40.0)
    tape, _ = simulate_tape(truth, config, 1200.0, seed=seed)
    data = seo.read_sun_earth_tape(tape, config)
    res = seo.solve_tape(data, config, None, FREE, reject_k=None)
    sol = res.solution
    assert sol.converged, sol.termination
    assert res.iterations < 15, f"{res.iterations} Gauss-Newton iterations in all (final fit {sol.iterations})"
    # the axis error against its reported sigma (the a-priori covariance of xi1, xi2, on the sky)
    i = [sol.labels.index("xi1_deg"), sol.labels.index("xi2_deg")]
    d = np.array([sol.parameters["xi1_deg"] - truth["xi1_deg"], sol.parameters["xi2_deg"] - truth["xi2_deg"]])
    cov = sol.covariance_apriori[np.ix_(i, i)]
    c = np.cos(np.radians(truth["xi2_deg"]))
    sigma_sky = float(np.sqrt(cov[0, 0] * c * c + cov[1, 1]))
    err = float(angular_separation_deg(ExplorerSpin.spin_axis(sol.parameters), ExplorerSpin.spin_axis(truth)))
    assert err < 4.0 * sigma_sky, f"axis error {err:.2e} deg, sigma {sigma_sky:.2e} deg"
    # and every free parameter within 4 of its own sigma (s0 modulo 360)
    for k in FREE:
        e = sol.parameters[k] - truth[k]
        if k == "s0_deg":
            e = (e + 180.0) % 360.0 - 180.0
        assert abs(e) < 4.0 * sol.sigma_apriori[k], (k, e, sol.sigma_apriori[k])
