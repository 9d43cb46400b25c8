"""The ejected-probe experiments of Tables 4-IV and 4-V, solved (seed 001, Ch. 4 II.A).

The simulation is :mod:`spintrack.models.orbit.simulate_probe`; this module turns it into
observations and solves them with :func:`spintrack.filters.navigation.differential_correction.solve_orbit`.
"""
from __future__ import annotations

import numpy as np

from spintrack.models.orbit.simulate_probe import ProbeSimulation


def probe_observations(sim: ProbeSimulation, attitude="given", sigma_us=None, mask=None, noise_s=None):
    """:class:`spintrack.filters.navigation.differential_correction.NavObservations` of the probe rows (as ``observations_from_simulation``).

    ``attitude``: "given" (the navigator's, perturbed by ``attitude_sigma``)
    or "true"; ``sigma_us``: the weight (default the scenario's); ``mask``:
    rows to keep (e.g. ``sim.hours <= 4``); ``noise_s``: if given, (N,)
    timing errors replacing the simulated ones (``t = t_true + noise_s``;
    tau shifted with t), to reuse one noise-free simulation.  The ``day``
    label is the sighting window (``"1968-07-20+0.5h"``, ``"...+24.4h"``),
    so that ``solve_orbit(..., arc_extension=True)`` solves the first
    orbit's sightings before adding the second's.
    """
    from spintrack.filters.navigation.differential_correction import NavObservations
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    source = sim.attitude_given if attitude == "given" else sim.attitude_true
    att = np.array([[source[int(k)][name] for name in ATTITUDE_KEYS] for k in sim.set_key]).reshape(-1, 9)
    t, tau = sim.t, sim.tau_s
    if noise_s is not None:
        t = sim.t_true + np.asarray(noise_s, dtype=float)
        tau = sim.tau_s + (t - sim.t)
    # one label per sighting window: solve_orbit(arc_extension=True) adds the windows one at a time
    hours = [h0 for h0, _ in sim.scenario.windows_h]
    day = np.array([f"{sim.ejection_utc[:10]}+{hours[k]:g}h" for k in sim.window])
    obs = NavObservations(t, tau, sim.slit, att, sim.zeta_rad, day, sim.set_key,
                          sim.scenario.sigma_us if sigma_us is None else float(sigma_us))
    return obs if mask is None else obs.select(mask)


def probe_setup(sim: ProbeSimulation, start_deg=None):
    """:class:`spintrack.filters.navigation.differential_correction.ProbeSetup`: known speed, starting (RA, Dec) ``start_deg`` (default truth)."""
    from spintrack.filters.navigation.differential_correction import ProbeSetup

    ra, dec = (sim.ejection_ra_deg, sim.ejection_dec_deg) if start_deg is None else start_deg
    return ProbeSetup(dv_km_s=sim.speed_km_s, ra_deg=float(ra), dec_deg=float(dec))


def solve_probe(sim: ProbeSimulation, obs, start_state, start_deg, **kw):
    """:func:`spintrack.filters.navigation.differential_correction.solve_orbit` in the 8-unknown probe form, in the simulation's force field.

    ``start_state`` (6,) a-priori spacecraft state at ejection; ``start_deg``
    the a-priori ejection (RA, Dec).  The propagated arc covers the whole
    simulation (one compiled propagation for any subset of the rows).
    """
    from spintrack.filters.navigation.differential_correction import solve_orbit
    from spintrack.models.timescales import time_from_utc

    kw.setdefault("tau_end_s", float(sim.truth_trajectory.t_s[-1]) - 700.0)
    return solve_orbit(obs, np.asarray(start_state, dtype=float), time_from_utc(sim.ejection_utc),
                       force_model=sim.force_model, step_s=sim.scenario.step_s, probe=probe_setup(sim, start_deg),
                       **kw)


def probe_errors(sol, sim: ProbeSimulation) -> dict:
    """Errors true - estimated (the report's sign, Table 4-IV notes) at ejection.

    Keys: ``dr_km`` (3,) GCRS, ``dv_m_s`` (3,), ``rsw_km`` (3,) radial /
    along / cross-track, ``dra_deg``, ``ddec_deg``, ``rss_km``, ``sigma_r_km``
    (3,) reported 1-sigma of x, y, z, ``q_pos`` the position error
    normalised by the reported covariance (chi-square, 3 dof, if consistent;
    NaN where the covariance is singular).
    """
    from spintrack.filters.navigation.differential_correction import rsw_basis

    d = sim.truth_state - sol.state
    ra, dec = sol.probe_direction_deg
    dra = (sim.ejection_ra_deg - ra + 180.0) % 360.0 - 180.0
    cov = np.asarray(sol.covariance)[:3, :3]
    try:
        q = float(d[:3] @ np.linalg.solve(cov, d[:3]))
    except np.linalg.LinAlgError:          # rank-deficient normal matrix (sightings too short)
        q = float("nan")
    return {
        "dr_km": d[:3], "dv_m_s": d[3:] * 1e3, "rsw_km": rsw_basis(sim.truth_state) @ d[:3],
        "dra_deg": float(dra), "ddec_deg": float(sim.ejection_dec_deg - dec), "rss_km": float(np.linalg.norm(d[:3])),
        "sigma_r_km": np.sqrt(np.diag(cov)), "q_pos": q,
    }
