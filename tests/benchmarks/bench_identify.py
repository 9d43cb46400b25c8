"""Benchmark of lost-in-space identification (issue 3): success rates over
seeded simulated data sets, wrong-label rate, and time per data set.

Success for a data set (issue 3: "all regularly detected stars right, no
wrong label among them"): the set is identified, and every regularly
detected star (Figure 2-3's criterion: detected in all three slits, as a
triplet, in >= 25 % of the scans, judged from the truth) is identified as
the right catalog source (at least half of its pulses carry its name and
true slit) and none of its pulses carries another label (another source,
or its own name with the wrong slit).

Also reported (stricter, per transit): every (source, slit) seen in >= 30 %
of the scans (THRESH of Table 3-II) has >= 90 % of its pulses right and
none wrong. Wrong labels: labelled pulses whose truth (source, slit)
differs, noise labelled as a source included, over all labelled pulses.

Each data set is identified on its own (``per_set=True``).
``SPINTRACK_BENCH_SETS`` sets the number of data sets per case (default 40;
the issue's targets are stated for 200).
"""
from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

THRESH = 0.30            # Table 3-II: per (source, slit), for the strict metric
TRIPLET_FRACTION = 0.25  # Figure 2-3: regularly detected = triplets in >= 25 % of the scans


def regular_stars(sim, rows, n_scans, fraction=TRIPLET_FRACTION):
    """Point sources of a set detected in all three slits in the same scan in
    at least ``fraction`` of its ``n_scans`` scans (from the truth rows)."""
    period = float(sim.truth["spin_period_s"])
    times = [sim.t_true[i] for i in rows if sim.source[i] not in (None, "Sun") and np.isfinite(sim.t_true[i])]
    if not times:
        return set()
    t_first = min(times)
    scans = {}
    for i in rows:
        s = sim.source[i]
        if s in (None, "Sun", "Moon"):
            continue
        # the three crossings of one scan span < 50 ms of the 565 ms period
        k = int(np.floor((sim.t_true[i] - t_first) / period + 0.25))
        scans.setdefault(s, {}).setdefault(k, set()).add(int(sim.slit[i]))
    return {s for s, by_scan in scans.items() if sum(len(v) == 3 for v in by_scan.values()) >= fraction * n_scans}


def score_set(ident, sim, rows, n_scans):
    """(success, strict success, labelled, wrong, failures) for one data set."""
    truth = [(sim.source[i] if sim.source[i] != "Sun" else None, int(sim.slit[i])) for i in rows]
    labels = [(ident.source[i], int(ident.slit[i])) for i in rows]
    failures = []
    for star in regular_stars(sim, rows, n_scans):
        idx = [k for k, tr in enumerate(truth) if tr[0] == star]
        right = sum(1 for k in idx if labels[k] == truth[k])
        other = sum(1 for k in idx if labels[k][0] is not None and labels[k] != truth[k])
        if right < 0.5 * len(idx) or other:
            failures.append((star, right, len(idx), other))
    strict = True
    counts = {}
    for key in truth:
        if key[0]:
            counts[key] = counts.get(key, 0) + 1
    for key, c in counts.items():
        if c < THRESH * n_scans:
            continue
        idx = [k for k, tr in enumerate(truth) if tr == key]
        right = sum(1 for k in idx if labels[k] == key)
        other = sum(1 for k in idx if labels[k][0] is not None and labels[k] != key)
        strict &= right >= 0.9 * len(idx) and other == 0
    n_lab = sum(1 for s, _ in labels if s)
    n_wrong = sum(1 for lab, tr in zip(labels, truth) if lab[0] and lab != tr)
    return not failures, bool(strict), n_lab, n_wrong, failures


def run_case(name, n_sets_total, apriori=True, noise_rate=None, seed0=1000):
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.io.config import load_config
    from spintrack.filters.identify.pipeline import identify_tape
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    base = load_scenario(name)
    changes = {"n_sets": min(8, n_sets_total)}
    if noise_rate is not None:
        changes["noise_rate_hz"] = noise_rate
    sc = dataclasses.replace(base, **changes)
    cfg = load_config(data_dir() / sc.config)
    if not apriori:
        cfg = dataclasses.replace(cfg, apriori=None)
    done = good = strict_good = labelled = wrong = 0
    times = []
    seed = seed0
    while done < n_sets_total:
        sim = simulate(sc, seed)
        tape = simulation_to_tape(sc, sim)
        t0 = time.perf_counter()
        ident = identify_tape(tape, cfg, per_set=True)
        times.append((time.perf_counter() - t0) / sc.n_sets)
        for sid in np.unique(tape.set_id):
            if done >= n_sets_total:
                break
            rows = np.nonzero(tape.set_id == sid)[0]
            rep = next((r for r in ident.sets if r["set"] == sid), None)
            identified = rep is not None and rep["status"] == "identified"
            ok, strict, n_lab, n_wrong, _ = score_set(ident, sim, rows, sc.scans_per_set)
            good += bool(ok and identified)
            strict_good += bool(strict and identified)
            labelled += n_lab
            wrong += n_wrong
            done += 1
        seed += 1
    return good, strict_good, done, labelled, wrong, float(np.median(times))


def time_one_set(noise_rate=280.0, seed=4242):
    """Seconds to identify one 25-scan set of ~4,000 pulses, whole sky, after warm-up."""
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.io.config import load_config
    from spintrack.filters.identify.pipeline import identify_tape
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    sc = dataclasses.replace(load_scenario("ats3-day269"), n_sets=1, noise_rate_hz=noise_rate)
    cfg = dataclasses.replace(load_config(data_dir() / sc.config), apriori=None)
    tape = simulation_to_tape(sc, simulate(sc, seed))
    identify_tape(tape, cfg)  # warm-up: catalog, pair table, ephemeris, jit of the batch solver
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        ident = identify_tape(tape, cfg)
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times)), int(np.sum(tape.kind == "pulse")), ident.status


def bench_identify():
    n = int(os.environ.get("SPINTRACK_BENCH_SETS", "40"))
    rows = []
    total_lab = total_wrong = 0
    cases = (("ats3-day269", True, None, 0.99, "a-priori axis"), ("ats3-day269", False, None, 0.97, "whole sky"),
             ("ats3-day201", True, None, 0.90, "sunlit, three stars"),
             ("ats3-day269", True, 300.0, 0.95, "300 noise pulses/s"))
    for name, apriori, noise, target, label in cases:
        good, strict, done, lab, wrong, per_set = run_case(name, n, apriori, noise)
        total_lab += lab
        total_wrong += wrong
        rows.append((f"Identify {name}, {label}: success over {done} data sets", f"{100.0 * good / done:.1f} %",
                     f"strict per-transit {100.0 * strict / done:.1f} %; {wrong} wrong of {lab} labels "
                     f"({100.0 * wrong / max(lab, 1):.3f} %), {per_set:.2f} s/set",
                     f">= {100 * target:.0f} % (on 200)"))
    rows.append(("Identify: wrong labels over all cases", f"{100.0 * total_wrong / max(total_lab, 1):.3f} %",
                 f"{total_wrong} of {total_lab}", "< 0.1 %"))
    best, median, n_pulses, status = time_one_set()
    rows.append(("Identify one 25-scan set, whole sky, after warm-up", f"{best:.3f} s (median {median:.3f})",
                 f"{n_pulses} pulses, {status}", "< 0.3 s"))
    return rows


if __name__ == "__main__":
    for row in bench_identify():
        print(" | ".join(row), flush=True)
