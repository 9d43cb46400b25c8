"""``spintrack demo``: the main job on bundled data, every stage checked against the truth."""
from __future__ import annotations

import json
import time
from pathlib import Path

from spintrack.filters.cli.common import EXIT_FAILURE, EXIT_OK
from spintrack.filters.cli.simulate import _simulate
from spintrack.filters.io.simulation import simulation_to_tape, truth_document


def cmd_demo(args) -> int:
    """The main job on bundled data: simulate a pass, then every later stage
    that exists (identify, solve, track, report), each checked against the
    simulation truth."""
    from spintrack.filters.io.scat_tape import read_scat_tape
    from spintrack.filters.io.tape_reader import read_tape
    from spintrack.filters.report.tape_summary import format_summary, summarize
    from spintrack.models.paths import data_dir

    out = Path(args.out)
    started = time.perf_counter()
    print(f"spintrack demo: scenario {args.scenario}, seed {args.seed}, output in {out}/")
    scenario, sim = _simulate(args.scenario, args.seed, sets=args.sets, progress_label=f"simulate {args.scenario}",
                              allow_explorer=False)
    out.mkdir(parents=True, exist_ok=True)    # only once the scenario is accepted: a refusal leaves nothing
    tape = simulation_to_tape(scenario, sim)
    tape_path, truth_path, scat_path = out / "tape.csv", out / "truth.json", out / "tape.scat"
    from spintrack.models.atomic import write_text
    from spintrack.filters.io.scat_tape import format_scat_tape
    from spintrack.filters.io.tape import format_tape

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
    ids, sol, aem = out / "ids.csv", out / "solution.json", out / "attitude.aem"
    trk, plots, fplots = out / "track.json", out / "plots", out / "plots-filter"
    stages = [
        ("identify", ["identify", str(tape_path), "--config", config, "--out", str(ids)],
         lambda: _label_check(ids, sim)),
        ("solve", ["solve", str(tape_path), "--config", config, "--out", str(sol), "--free", free,
                   "--aem", str(aem), "--labels", str(ids)],
         lambda: _truth_check(sol, sim) + f"; CCSDS AEM {aem.name}"),
        ("track", ["track", str(tape_path), "--config", config, "--filter", "ekf", "--smooth",
                   "--free", free, "--truth", str(truth_path), "--out", str(trk)],
         lambda: _truth_check(trk, sim)),
        ("report", ["report", str(sol), "--tape", str(tape_path), "--plots", str(plots)],
         lambda: f"plots in {plots}/"),
        ("report (filter)", ["report", str(trk), "--tape", str(tape_path), "--truth", str(truth_path),
                             "--plots", str(fplots)],
         lambda: f"NIS/NEES and whiteness plots in {fplots}/"),
    ]
    from spintrack.filters.cli.progress import stage

    for name, argv, check in stages:
        t0 = time.perf_counter()
        with stage(name):
            rc = args.dispatch(argv)
        if rc != 0:
            print(f"{name}: failed with exit status {rc}")
            return EXIT_FAILURE
        line = f"{name}: done in {time.perf_counter() - t0:.1f} s; {check()}"
        print(line)
        report.append(line)
    from spintrack.models.atomic import atomic_write

    products = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != "summary.md")
    with atomic_write(out / "summary.md") as handle:
        handle.write(f"# spintrack demo: {scenario.name}, seed {args.seed}\n\n```\n")
        handle.write("\n".join(report) + "\n```\n\n## Products\n\n")
        handle.write("".join(f"- [{name}]({name})\n" for name in products))
    print(f"done in {time.perf_counter() - started:.1f} s; products in {out}/ (summary.md lists them)")
    return EXIT_OK


def _label_check(ids_path, sim) -> str:
    """Compare an identification's labels with the simulation truth."""
    from spintrack.filters.io.labels import read_labels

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

    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.report.tape_summary import moon_spacings
    from spintrack.models.simulator import simulate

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


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run every stage that exists on the bundled pass",
                       description="Simulate the bundled ats3-day269 pass, write its tape, truth "
                                   "and legacy SCAT tape, read them back and report what the tape shows.")
    p.add_argument("--out", default="build/demo", help="output directory (default build/demo)")
    p.add_argument("--seed", type=int, default=269, help="random seed (default 269)")
    p.add_argument("--scenario", default="ats3-day269", help="scenario (default ats3-day269)")
    p.add_argument("--sets", type=int, help="number of data sets (default: the scenario's)")
    p.set_defaults(func=cmd_demo)
