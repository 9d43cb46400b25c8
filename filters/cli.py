"""The ``spintrack`` command (spec/cli.md).

Exit status 0 on success, 2 for bad input or usage (a message naming file,
line and reason on standard error), 1 for anything else. Outputs are written
atomically, so a failed run leaves no partial file.

Heavy modules (jax, skyfield) are imported inside the commands, so
``spintrack --help`` starts quickly.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILURE, EXIT_INPUT = 0, 1, 2
PLUGIN_COMMANDS = ("identify", "solve", "track", "report", "navigate", "export")


class UsageError(Exception):
    """Bad command-line usage (exit 2)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spintrack",
        description="Attitude of a spinning spacecraft from sensor transit times (ATS-III SCNS).",
        epilog="Formats: docs/formats.md. Examples: docs/cli.md.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="write a realistic tape for a named scenario",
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
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("scenarios", help="list the bundled scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("demo", help="run every stage that exists on the bundled pass",
                       description="Simulate the bundled ats3-day269 pass, write its tape, truth "
                                   "and legacy SCAT tape, read them back and report what the tape shows.")
    p.add_argument("--out", default="build/demo", help="output directory (default build/demo)")
    p.add_argument("--seed", type=int, default=269, help="random seed (default 269)")
    p.add_argument("--scenario", default="ats3-day269", help="scenario (default ats3-day269)")
    p.add_argument("--sets", type=int, help="number of data sets (default: the scenario's)")
    p.set_defaults(func=cmd_demo)

    # Further commands live in their own modules, filters/cmd_<name>.py, each
    # with ``register(subparsers)`` (importing them must not import jax).
    for name in PLUGIN_COMMANDS:
        try:
            module = importlib.import_module(f"filters.cmd_{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"filters.cmd_{name}":
                continue  # not built yet
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: 2 for usage errors, 0 for --help
        return int(exc.code or 0)
    from filters.errors import InputError

    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"spintrack: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except UsageError as exc:
        print(f"spintrack: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("spintrack: interrupted", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:  # noqa: BLE001 - the last line of defence
        print(f"spintrack: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE


# ----------------------------------------------------------------- commands
def cmd_scenarios(args) -> int:
    from filters.scenarios import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:16s} {sc.description}")
    return EXIT_OK


def _is_explorer(scenario) -> bool:
    return getattr(scenario, "kind", "slit-scanner") == "explorer"


def _simulate(scenario_name, seed, sets=None, noise_rate=None, progress_label=None, quiet=False,
              allow_explorer=True):
    import dataclasses

    from filters.scenarios import load_scenario
    from models.simulator import simulate

    scenario = load_scenario(scenario_name)
    if _is_explorer(scenario):
        if not allow_explorer:
            raise UsageError(f"scenario {scenario.name!r} is an Explorer XI (sun-earth) scenario; "
                             "this command runs slit-scanner scenarios only")
        if noise_rate is not None:
            raise UsageError("--noise-rate applies to slit-scanner scenarios (an Explorer XI record has no noise pulses)")
        from models.simulator_explorer import simulate_explorer as simulate_fn
    else:
        simulate_fn = simulate
    changes = {}
    if sets is not None:
        if sets <= 0:
            raise UsageError("--sets must be positive")
        changes["n_sets"] = sets
    if noise_rate is not None:
        if not noise_rate >= 0:
            raise UsageError("--noise-rate must be >= 0")
        changes["noise_rate_hz"] = noise_rate
    if changes:
        scenario = dataclasses.replace(scenario, **changes)
    from filters.progress import stage

    with stage(progress_label or f"simulating {scenario.name}", total=scenario.n_sets, quiet=quiet) as advance:
        sim = simulate_fn(scenario, seed, progress=lambda done, total: advance(1))
    return scenario, sim


def simulation_to_tape(scenario, sim):
    from filters.tape import TAPE_FORMAT, Tape

    spacecraft, sensor = ("Explorer XI", "sun-earth") if _is_explorer(scenario) else ("ATS-3", "slit-scanner")
    metadata = {"format": TAPE_FORMAT, "epoch": sim.epoch, "spacecraft": spacecraft, "sensor": sensor,
                "scenario": scenario.name, "config": scenario.config}
    return Tape(epoch=sim.epoch, metadata=metadata, set_id=sim.set_id, t=sim.t, kind=sim.kind,
                width=sim.width, amplitude=sim.amplitude)


def truth_document(sim) -> dict:
    if hasattr(sim, "truth_document"):          # Explorer XI: rows carry the event and its amplitude
        return sim.truth_document()
    doc = dict(sim.truth)
    doc["rows"] = [{"source": s, "slit": (int(sl) if sl else None), "t_true": (None if t != t else float(t))}
                   for s, sl, t in zip(sim.source, sim.slit, sim.t_true)]
    return doc


def write_json(path, document) -> None:
    from filters.atomic import atomic_write

    with atomic_write(path) as handle:
        json.dump(document, handle, indent=1)
        handle.write("\n")


def cmd_simulate(args) -> int:
    from filters.atomic import write_text
    from filters.tape import format_scat_tape, format_tape

    if args.scat:
        from filters.scenarios import load_scenario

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
            from filters.tape_summary import summarize, format_summary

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


def cmd_demo(args) -> int:
    """The main job on bundled data: simulate a pass, then every later stage
    that exists (identify, solve, track, report), each checked against the
    simulation truth."""
    from filters.tape import read_scat_tape, read_tape
    from filters.tape_summary import format_summary, summarize
    from models.paths import data_dir

    out = Path(args.out)
    started = time.perf_counter()
    print(f"spintrack demo: scenario {args.scenario}, seed {args.seed}, output in {out}/")
    scenario, sim = _simulate(args.scenario, args.seed, sets=args.sets, progress_label=f"simulate {args.scenario}",
                              allow_explorer=False)
    out.mkdir(parents=True, exist_ok=True)    # only once the scenario is accepted: a refusal leaves nothing
    tape = simulation_to_tape(scenario, sim)
    tape_path, truth_path, scat_path = out / "tape.csv", out / "truth.json", out / "tape.scat"
    from filters.atomic import write_text
    from filters.tape import format_scat_tape, format_tape

    write_text(tape_path, format_tape(tape))
    write_text(truth_path, json.dumps(truth_document(sim), indent=1) + "\n")
    write_text(scat_path, format_scat_tape(tape))
    print(f"wrote {tape_path} ({len(tape)} rows), {truth_path}, {scat_path} (legacy SCAT)")
    back = read_tape(tape_path)
    legacy = read_scat_tape(scat_path, sim.epoch[:10])
    same = bool(len(back) == len(tape) and back.identical(tape))
    worst_us = float(abs(legacy.t - tape.t).max() * 1e6) if len(legacy) == len(tape) else float("nan")
    print(f"read back: spintrack-tape/1 identical: {same}; SCAT tape {len(legacy)} rows, "
          f"max time difference {worst_us:.2f} us (1 us resolution)")
    summary = summarize(sim)
    report = [format_summary(summary, scenario), _figure_4_5_check(args.seed)]
    print("\n".join(report))

    config = str(data_dir() / scenario.config)
    # SCOOT-like free set: the nominal slit angles of the configuration are not
    # the scenario's (as in 1968), so sigma and epsilon are estimated too.
    free = "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg"
    stages = []
    if _has_command("identify"):
        ids = out / "ids.csv"
        stages.append(("identify", ["identify", str(tape_path), "--config", config, "--out", str(ids)],
                       lambda: _label_check(ids, sim)))
    if _has_command("solve"):
        sol = out / "solution.json"
        labels = ["--labels", str(out / "ids.csv")] if _has_command("identify") else ["--truth", str(truth_path)]
        aem = out / "attitude.aem"
        stages.append(("solve", ["solve", str(tape_path), "--config", config, "--out", str(sol), "--free", free,
                                 "--aem", str(aem)] + labels,
                       lambda: _truth_check(sol, sim) + f"; CCSDS AEM {aem.name}"))
    if _has_command("track"):
        trk = out / "track.json"
        stages.append(("track", ["track", str(tape_path), "--config", config, "--filter", "ekf", "--smooth",
                                 "--free", free, "--truth", str(truth_path), "--out", str(trk)],
                       lambda: _truth_check(trk, sim)))
    if _has_command("report"):
        plots = out / "plots"
        stages.append(("report", ["report", str(out / "solution.json"), "--tape", str(tape_path),
                                  "--plots", str(plots)], lambda: f"plots in {plots}/"))
        if _has_command("track"):
            fplots = out / "plots-filter"
            stages.append(("report (filter)", ["report", str(out / "track.json"), "--tape", str(tape_path),
                                               "--truth", str(truth_path), "--plots", str(fplots)],
                           lambda: f"NIS/NEES and whiteness plots in {fplots}/"))
    from filters.progress import stage

    for name, argv, check in stages:
        t0 = time.perf_counter()
        with stage(name):
            rc = main(argv)
        if rc != 0:
            print(f"{name}: failed with exit status {rc}")
            return EXIT_FAILURE
        line = f"{name}: done in {time.perf_counter() - t0:.1f} s; {check()}"
        print(line)
        report.append(line)
    missing = [c for c in ("identify", "solve", "track", "report") if not _has_command(c)]
    if missing:
        print(f"not built yet: {', '.join(missing)} (see docs/index.md)")
    from filters.atomic import atomic_write

    products = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != "summary.md")
    with atomic_write(out / "summary.md") as handle:
        handle.write(f"# spintrack demo: {scenario.name}, seed {args.seed}\n\n```\n")
        handle.write("\n".join(report) + "\n```\n\n## Products\n\n")
        handle.write("".join(f"- [{name}]({name})\n" for name in products))
    print(f"done in {time.perf_counter() - started:.1f} s; products in {out}/ (summary.md lists them)")
    return EXIT_OK


def _has_command(name: str) -> bool:
    return importlib.util.find_spec(f"filters.cmd_{name}") is not None


def _label_check(ids_path, sim) -> str:
    """Compare an identification's labels with the simulation truth."""
    from filters.cmd_solve import read_labels

    sources, slits = read_labels(ids_path, len(sim.t))
    labelled = [i for i, s in enumerate(sources) if s]
    wrong = sum(1 for i in labelled if sources[i] != sim.source[i] or int(slits[i]) != int(sim.slit[i]))
    stars = len({s for s in sources if s})
    return (f"{len(labelled)} pulses labelled from {stars} sources; {wrong} disagree with the truth "
            f"({100.0 * wrong / max(len(labelled), 1):.3f} %)")


def _truth_check(solution_path, sim) -> str:
    """Largest |estimate - truth| / sigma over the free parameters."""
    doc = json.loads(Path(solution_path).read_text())
    truth = sim.truth["parameters"]
    worst = []
    for key, sig in (doc.get("sigma") or {}).items():
        if not sig or key not in truth:
            continue
        diff = doc["parameters"][key] - truth[key]
        if key == "s0_deg":
            diff = (diff + 180.0) % 360.0 - 180.0
        worst.append((abs(diff) / sig, key))
    if not worst:
        return "no free parameters with sigma"
    z, key = max(worst)
    return (f"RMS residual {doc.get('rms_residual_us', float('nan')):.1f} us over {doc.get('n_used')} transits; "
            f"largest |estimate - truth| = {z:.2f} sigma ({key})")


def _figure_4_5_check(seed: int) -> str:
    """Simulate Day 270's third set from 03:16:01 (data set 270.35) and set its
    Moon separations beside Figure 4-5's."""
    import dataclasses

    from filters.scenarios import load_scenario
    from filters.tape_summary import moon_spacings
    from models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day270"), n_sets=3, noise_rate_hz=0.0)
    sim = simulate(scenario, seed)
    rows = sim.set_id == 3
    sub = dataclasses.replace(sim, t=sim.t[rows], width=sim.width[rows], slit=sim.slit[rows],
                              source=[s for s, r in zip(sim.source, rows) if r])
    moon = moon_spacings(sub)
    if not moon or moon["delta1_us"] is None or moon["delta2_us"] is None:
        return "Figure 4-5 check: no Moon egress pulses simulated"
    d1, d2 = moon["delta1_us"], moon["delta2_us"]
    return (f"Figure 4-5 check (Day 270, set 35): Moon separations {d1:.0f} / {d2:.0f} us, difference "
            f"{d2 - d1:.0f} us; printed 4999 / 5040 us, difference 41 us")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
