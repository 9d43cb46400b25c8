"""``spintrack simulate`` and ``spintrack scenarios``: tapes of the bundled scenarios."""
from __future__ import annotations

import json
import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError
from spintrack.filters.io.simulation import _is_explorer, simulation_to_tape, truth_document


def cmd_scenarios(args) -> int:
    from spintrack.filters.io.scenarios import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:16s} {sc.description}")
    return EXIT_OK


def _simulate(scenario_name, seed, sets=None, noise_rate=None, progress_label=None, quiet=False,
              allow_explorer=True):
    import dataclasses

    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.simulator import simulate

    scenario = load_scenario(scenario_name)
    if _is_explorer(scenario):
        if not allow_explorer:
            raise UsageError(f"scenario {scenario.name!r} is an Explorer XI (sun-earth) scenario; "
                             "this command runs slit-scanner scenarios only")
        if noise_rate is not None:
            raise UsageError("--noise-rate applies to slit-scanner scenarios (an Explorer XI record has no noise pulses)")
        from spintrack.models.simulator_explorer import simulate_explorer as simulate_fn
    else:
        simulate_fn = simulate
    from spintrack.filters.io.ranges import EXPLORER_SCENARIO_RANGES, SCENARIO_RANGES

    ranges = EXPLORER_SCENARIO_RANGES if _is_explorer(scenario) else SCENARIO_RANGES
    changes = {}
    if sets is not None:
        if sets <= 0:
            raise UsageError("--sets must be positive")
        if not ranges["scenario", "n_sets"].contains(sets):   # the scenario file's own range (issue 16, item 1)
            raise UsageError(f"--sets {sets} is outside the valid range {ranges['scenario', 'n_sets'].text()} "
                             f"of [scenario] n_sets")
        changes["n_sets"] = sets
    if noise_rate is not None:
        if not noise_rate >= 0:
            raise UsageError("--noise-rate must be >= 0")
        if not ranges["scenario", "noise_rate_hz"].contains(noise_rate):
            raise UsageError(f"--noise-rate {noise_rate:g} is outside the valid range "
                             f"{ranges['scenario', 'noise_rate_hz'].text()} of [scenario] noise_rate_hz")
        changes["noise_rate_hz"] = noise_rate
    if changes:
        scenario = dataclasses.replace(scenario, **changes)
    from spintrack.filters.cli.progress import stage

    with stage(progress_label or f"simulating {scenario.name}", total=scenario.n_sets, quiet=quiet) as advance:
        sim = simulate_fn(scenario, seed, progress=lambda done, total: advance(1))
    return scenario, sim


def cmd_simulate(args) -> int:
    from spintrack.models.atomic import write_text
    from spintrack.filters.io.scat_tape import format_scat_tape
    from spintrack.filters.io.tape import format_tape

    if args.scat:
        from spintrack.filters.io.scenarios import load_scenario

        if _is_explorer(load_scenario(args.scenario)):
            raise UsageError("--scat: the legacy SCAT format holds slit-scanner pulses, not earth-sensor edges")
    scenario, sim = _simulate(args.scenario, args.seed, args.sets, args.noise_rate, quiet=args.quiet)
    tape = simulation_to_tape(scenario, sim)
    # Format every output first, so that a failure writes none of them.
    outputs = [(args.out, format_tape(tape))]
    if args.truth:
        outputs.append((args.truth, json.dumps(truth_document(sim), indent=1) + "\n"))
    if args.scat:
        outputs.append((args.scat, format_scat_tape(tape)))
    for path, text in outputs:
        write_text(path, text)
    if not args.quiet:
        if _is_explorer(scenario):
            print(format_explorer_summary(sim), file=sys.stderr)
        else:
            from spintrack.filters.report.tape_summary import summarize, format_summary

            print(format_summary(summarize(sim), scenario), file=sys.stderr)
    return EXIT_OK


def format_explorer_summary(sim) -> str:
    """A few lines on a simulated Explorer XI record (what the tape holds)."""
    import numpy as np

    truth = sim.truth
    sets = truth["sets"]
    source = np.asarray(sim.source, dtype=object)
    n_sun = int(np.sum(sim.kind == "sun"))
    n_hor, n_term = int(np.sum(source == "Earth horizon")), int(np.sum(source == "Earth terminator"))
    night = sum(1 for s in sets if s["earth_edges"] == 0)
    p, c = truth["parameters"], truth["counts"]
    return "\n".join([
        f"{truth['scenario']}: {len(sets)} data sets, {len(sim)} rows "
        f"(sun {n_sun}, earth edges {n_hor + n_term}: horizon {n_hor}, terminator {n_term})",
        f"  angular momentum ra {p['ra_deg']:.3f} dec {p['dec_deg']:.3f} deg, precession "
        f"{truth['precession_deg_day']:g} deg/day, spin {truth['spin_rpm']:g} rpm ({truth['spin_period_s']:g} s)",
        f"  sets without earth pulses (night side or Earth off the sweep): {night}; dropped {c['dropped']}, "
        f"unresolved twilight edges removed {c['twilight_edges_removed']}",
    ])


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="write a realistic tape for a named scenario",
                       description="Simulate a pass of a bundled scenario (data/scenarios) "
                                   "and write a spintrack-tape/1 file, optionally its truth.")
    p.add_argument("scenario", help="scenario name (see 'spintrack scenarios') or a scenario .toml file")
    p.add_argument("--seed", type=int, required=True, help="random seed (same seed, same tape)")
    p.add_argument("--out", required=True, help="output tape (CSV, spintrack-tape/1); '-' for standard output")
    p.add_argument("--truth", help="also write the simulation truth (spintrack-truth/1 JSON)")
    p.add_argument("--sets", type=int, help="number of data sets (overrides the scenario)")
    p.add_argument("--noise-rate", type=float, help="noise pulses per second (overrides the scenario)")
    p.add_argument("--scat", help="also write the tape in the legacy SCAT format")
    p.add_argument("--quiet", action="store_true", help="nothing on standard error but errors")
    p.set_defaults(func=cmd_simulate, paths=(("scenario",), ("out", "truth", "scat")))

    p = subparsers.add_parser("scenarios", help="list the bundled scenarios")
    p.set_defaults(func=cmd_scenarios)
