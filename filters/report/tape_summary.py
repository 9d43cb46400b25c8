"""What a simulated tape shows: the numbers a person checks against the report.

Per data set the counts of pulses by origin; per source and slit the
detection frequency (Chapter 2 I.A: detections / possible crossings); the
"regularly detected" sources (Figure 2-3, footnote 4: detected in all three
slits, as triplets, at least 25 % of the time); triplet spacings per slit
pair (Figure 4-5: about 5 ms).
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np

REGULAR_TRIPLET_FRACTION = 0.25


def triplet_groups(transits: dict):
    """Group every possible crossing into scans: ``{(set, source): [(t1, d1, t2, d2, t3, d3), ...]}``.

    A scan's group starts at a slit-1 crossing; the slit-2 and slit-3
    crossings that follow it belong to it (stars cross the slits in the
    order 1, 2, 3). Groups cut by a set boundary are dropped.
    """
    order = np.lexsort((transits["t"], transits["source"], transits["set"]))
    groups = defaultdict(list)
    current = {}
    for i in order:
        key = (int(transits["set"][i]), int(transits["source"][i]))
        slit = int(transits["slit"][i])
        if slit == 1:
            current[key] = {1: (transits["t"][i], bool(transits["detected"][i]))}
        elif key in current and slit == max(current[key]) + 1:
            current[key][slit] = (transits["t"][i], bool(transits["detected"][i]))
            if slit == 3:
                g = current.pop(key)
                groups[key].append((g[1][0], g[1][1], g[2][0], g[2][1], g[3][0], g[3][1]))
    return groups


def summarize(sim) -> dict:
    """Numbers describing a :class:`spintrack.models.simulator.Simulation`."""
    tr = sim.transits
    per_set = []
    for s in np.unique(sim.set_id):
        rows = sim.set_id == s
        srcs = [sim.source[i] for i in np.nonzero(rows)[0]]
        per_set.append({
            "set": int(s),
            "rows": int(rows.sum()),
            "star_pulses": sum(1 for x in srcs if x and x.startswith("HIP")),
            "planet_pulses": sum(1 for x in srcs if x in ("Venus", "Mars", "Jupiter", "Mercury", "Saturn")),
            "moon_pulses": sum(1 for x in srcs if x == "Moon"),
            "noise_pulses": sum(1 for x in srcs if x is None),
            "sun_pulses": int(np.sum(sim.kind[rows] == "sun")),
        })
    groups = triplet_groups(tr)
    by_source = defaultdict(lambda: {"scans": 0, "triplets": 0, "d12": [], "d23": []})
    for (set_no, source), scans in groups.items():
        entry = by_source[source]
        for t1, d1, t2, d2, t3, d3 in scans:
            entry["scans"] += 1
            entry["triplets"] += int(d1 and d2 and d3)
            entry["d12"].append(t2 - t1)
            entry["d23"].append(t3 - t2)
    name_of = sim.truth.get("source_index_names", [])
    sources = []
    for source, e in sorted(by_source.items()):
        if e["scans"] == 0:
            continue
        mask = tr["source"] == source
        freq = [float(tr["detected"][mask & (tr["slit"] == j)].mean()) if np.any(mask & (tr["slit"] == j)) else 0.0
                for j in (1, 2, 3)]
        sources.append({
            "source": name_of[source] if source < len(name_of) else str(source),
            "scans": e["scans"],
            "triplet_fraction": e["triplets"] / e["scans"],
            "detection_frequency": freq,
            "spacing_12_ms": float(np.mean(e["d12"]) * 1e3),
            "spacing_23_ms": float(np.mean(e["d23"]) * 1e3),
        })
    regular = [s["source"] for s in sources if s["triplet_fraction"] >= REGULAR_TRIPLET_FRACTION]
    return {"spin_period_s": sim.truth["spin_period_s"], "sets": per_set, "sources": sources,
            "regularly_detected": regular, "n_rows": len(sim.t), "moon": moon_spacings(sim)}


def moon_spacings(sim) -> dict | None:
    """Mean slit-to-slit separations of the Moon's trailing-edge egress times
    (Figure 4-5: Delta_1 = slit 2 - slit 1, Delta_2 = slit 3 - slit 2)."""
    rows = np.array([s == "Moon" for s in sim.source], dtype=bool)
    if not rows.any():
        return None
    egress = sim.t[rows] + 0.5 * sim.width[rows]
    slit = sim.slit[rows]
    d1, d2 = [], []
    order = np.argsort(egress)
    egress, slit = egress[order], slit[order]
    for i in range(len(egress) - 1):
        gap = egress[i + 1] - egress[i]
        if gap < 0.02 and slit[i + 1] == slit[i] + 1:
            (d1 if slit[i] == 1 else d2).append(gap)
    return {"n": int(rows.sum()), "delta1_us": float(np.mean(d1) * 1e6) if d1 else None,
            "delta2_us": float(np.mean(d2) * 1e6) if d2 else None}


def format_summary(summary: dict, scenario=None) -> str:
    """A few readable lines for standard error."""
    from spintrack.models.catalog import star_name

    def label(source):
        if source.startswith("HIP "):
            name = star_name(int(source.split()[1]))
            return f"{source} ({name})" if name else source
        return source

    lines = []
    if scenario is not None:
        lines.append(f"scenario {scenario.name}: {scenario.description}")
    sets = summary["sets"]
    lines.append(f"spin period {summary['spin_period_s']:.6f} s; {len(sets)} data sets, {summary['n_rows']} rows")
    mean = lambda k: np.mean([s[k] for s in sets])  # noqa: E731
    lines.append(f"per set: {mean('rows'):.0f} rows = {mean('star_pulses'):.0f} star + {mean('planet_pulses'):.0f} planet"
                 f" + {mean('moon_pulses'):.0f} Moon + {mean('noise_pulses'):.0f} noise + {mean('sun_pulses'):.0f} sun pulses")
    reg = [s for s in summary["sources"] if s["source"] in summary["regularly_detected"]]
    lines.append(f"regularly detected (triplets in >= 25 % of scans): {len(reg)}")
    for s in sorted(reg, key=lambda s: -s["triplet_fraction"]):
        f = s["detection_frequency"]
        lines.append(f"  {label(s['source']):28s} triplets {100 * s['triplet_fraction']:5.1f} %  "
                     f"slits {f[0]:.2f} {f[1]:.2f} {f[2]:.2f}  spacing {s['spacing_12_ms']:.3f} / {s['spacing_23_ms']:.3f} ms")
    moon = summary.get("moon")
    if moon and moon["delta1_us"] and moon["delta2_us"]:
        lines.append(f"Moon: {moon['n']} egress pulses; trailing-edge separations {moon['delta1_us']:.0f} and "
                     f"{moon['delta2_us']:.0f} us (slit 2 - slit 1, slit 3 - slit 2)")
    return "\n".join(lines)
