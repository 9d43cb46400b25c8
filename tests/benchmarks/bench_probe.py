"""Benchmark: ejected-probe navigation, our Tables 4-IV and 4-V (issue 6; seed 001 Ch. 4 II.A.3).

Two noise-free simulations (:mod:`spintrack.models.orbit.simulate_probe`, Kepler
field, circular 24 h orbit, 3 ft/s): Table 4-IV's ejection (A0 = 9 deg,
E0 = -40 deg, sightings 5 min - 6 h) and Table 4-V's (A0 = -2 deg 19',
sightings 0.5-6 h and 24.4-26 h).  For each of ``SEEDS`` one list of
N(0, 40 us) timing errors is drawn for the whole set and *truncated* for
the shorter sighting lengths, as the report did (seed line 2291), and the
eight unknowns (state at ejection + ejection RA/Dec, known speed) are
solved from an a-priori 30 km / 2 m/s off and the design ejection
direction (A0 = 0, E0 = -45 deg: 9.5 deg off for 4-IV); the second-orbit
rows add the second window by arc extension.  Reported per length: how
many seeds converged, the median |error| of x, y, z (GCRS, km; z ~ the
orbit normal), the median RSS, the reported 1-sigma of x, y, z, the
ejection-direction error, the post-fit RMS (the report's Sigma) and n;
the report's printed row beside it.  One more row: uniform +-40 us errors
(sigma 23.1 us), for the report's post-fit Sigma of 23-25 us.
"""
from __future__ import annotations

import time

import numpy as np

SEEDS = (11, 12, 13, 14, 15)
PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])     # km, km/s (as bench_navigation)
LENGTHS_IV = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
LENGTHS_V = (3.0, 4.0, 5.0, 6.0, 24.5, 25.0, 26.0)


def _report_row(table, T):
    from spintrack.models.seed_tables import load_table

    t = load_table(table)
    rows = t[np.isclose(t["T_h"], T)]
    if rows.size == 0:
        return "not in the table"
    r = rows[0]
    if not r["converged"]:
        return f"report: no convergence (n {r['n']:.0f}, dist {r['dist_km']} km)"
    return (f"report: d(x,y,z) {r['dx_km']:g}, {r['dy_km']:g}, {r['dz_km']:g} km, RSS "
            f"{np.sqrt(r['dx_km']**2 + r['dy_km']**2 + r['dz_km']**2):.0f} km; da/de {r['da_deg']:g}/{r['de_deg']:g} "
            f"deg; Sigma {r['sigma_us']:g} us; n {r['n']:.0f}; dist {r['dist_km']} km")


def _solve_lengths(sim, table, lengths, noise_lists, start_deg):
    from spintrack.models.orbit import simulate_probe as SP
    from spintrack.filters.navigation import probe_experiment as PX

    out = []
    for T in lengths:
        mask = sim.hours <= T
        res = []
        t0 = time.perf_counter()
        for noise in noise_lists:
            obs = PX.probe_observations(sim, sigma_us=40.0, noise_s=noise, mask=mask)
            sol = PX.solve_probe(sim, obs, sim.truth_state + PERTURB, start_deg, arc_extension=T > 20.0)
            e = PX.probe_errors(sol, sim)
            res.append((sol, e))
        elapsed = (time.perf_counter() - t0) / len(noise_lists)
        # converged: the solver's flag and a full-rank normal matrix (below ~1.5 h the 8 unknowns are not
        # separable: the SVD drops directions and the "solution" is millions of km off)
        good = [sol.converged and bool(np.all(sol.sigma > 0)) for sol, _ in res]
        n_rankdef = sum(1 for sol, _ in res if sol.converged and not np.all(sol.sigma > 0))
        ok = [e for (sol, e), g in zip(res, good) if g]
        res_ok = [sol for (sol, _), g in zip(res, good) if g]
        n_ok = len(ok)
        if ok:
            med = np.median(np.abs([e["dr_km"] for e in ok]), axis=0)
            rss = float(np.median([e["rss_km"] for e in ok]))
            sig = np.median([e["sigma_r_km"] for e in ok], axis=0)
            dae = np.median(np.abs([[e["dra_deg"], e["ddec_deg"]] for e in ok]), axis=0)
            q = [e["q_pos"] for e in ok]
            rms = np.median([sol.rms_residual_us for sol in res_ok])
            inside = sum(1 for v in q if np.isfinite(v) and v < 3.0**2 * 3)   # loose: within 3 sigma per axis
            measured = (f"{n_ok}/{len(res)} converged; median |d(x,y,z)| {med[0]:.0f}, {med[1]:.0f}, {med[2]:.0f} km, "
                        f"RSS {rss:.0f} km; sigma(x,y,z) {sig[0]:.0f}, {sig[1]:.0f}, {sig[2]:.0f} km")
            notes = (f"|da|/|de| {dae[0]:.4f}/{dae[1]:.4f} deg; rms {rms:.1f} us; n {int(mask.sum())}; "
                     f"dist {sim.distance_km[mask].max():.1f} km; {inside}/{n_ok} with q < 27; "
                     f"{elapsed:.1f} s per solve. {_report_row(table, T)}")
        else:
            reasons = sorted({sol.reason for sol, _ in res})
            measured = (f"0/{len(res)} converged ({n_rankdef} stopped with a rank-deficient normal matrix; "
                        f"{'; '.join(reasons)})")
            notes = f"n {int(mask.sum())}; dist {sim.distance_km[mask].max():.1f} km. {_report_row(table, T)}"
        out.append((f"Probe navigation, Table {table} geometry, sightings to {T:g} h, 40 us, {len(res)} seeds",
                    measured, notes, "report's row (tens of km at 6 h, z dominant; none at 3 h)"))
    return out


def bench_probe():
    from spintrack.models.orbit import simulate_probe as SP
    from spintrack.filters.navigation import probe_experiment as PX

    rows = []
    sims = {}
    for table, scen in (("4-IV", SP.table_4_iv_scenario(sigma_us=0.0)), ("4-V", SP.table_4_v_scenario(sigma_us=0.0))):
        t0 = time.perf_counter()
        sims[table] = SP.simulate_probe_navigation(scen, 2024)
        sim = sims[table]
        rows.append((f"Simulate the probe experiment, Table {table} geometry", f"{time.perf_counter() - t0:.1f} s",
                     f"{len(sim)} transits, {len(sim.attitude_true)} data sets, ejection RA/Dec "
                     f"{sim.ejection_ra_deg:.3f}/{sim.ejection_dec_deg:.3f} deg", "-"))
    for table, lengths in (("4-IV", LENGTHS_IV), ("4-V", LENGTHS_V)):
        sim = sims[table]
        start = SP.ejection_ra_dec_deg(sim.truth_state, *SP.DESIGN_EJECTION_DEG)
        noise_lists = [np.random.default_rng(s).normal(0.0, 40e-6, len(sim)) for s in SEEDS]
        rows.extend(_solve_lengths(sim, table, lengths, noise_lists, start))
    # the report's Sigma (23-25 us with "40 us" errors): uniform +-40 us has sigma 40/sqrt(3) = 23.1 us
    sim = sims["4-IV"]
    start = SP.ejection_ra_dec_deg(sim.truth_state, *SP.DESIGN_EJECTION_DEG)
    uni = [np.random.default_rng(s).uniform(-40e-6, 40e-6, len(sim)) for s in SEEDS]
    rows.extend([(w.replace("40 us", "uniform +-40 us"), m, n, "report's Sigma 23.7-24.6 us")
                 for w, m, n, _ in _solve_lengths(sim, "4-IV", (6.0,), uni, start)])
    return rows


if __name__ == "__main__":
    for row in bench_probe():
        print(" | ".join(row))
