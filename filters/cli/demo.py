"""``spintrack demo``: the main job on bundled data, every stage checked against the truth."""
from __future__ import annotations

import json
import time
from pathlib import Path

from spintrack.filters.cli.common import EXIT_FAILURE, EXIT_OK, output_folder
from spintrack.filters.cli.simulate import _simulate
from spintrack.filters.io.simulation import simulation_to_tape, truth_document

DEFAULT_OUT = "build/demo"


def cmd_demo(args) -> int:
    """The main job on bundled data: simulate a pass, then every later stage
    (identify, solve, track, report), each checked against the simulation
    truth and marked PASS or FAIL; exit status 1 when a check fails."""
    from spintrack.filters.io.scat_tape import read_scat_tape
    from spintrack.filters.io.tape_reader import read_tape
    from spintrack.filters.report.tape_summary import format_summary, summarize
    from spintrack.models.paths import data_dir

    final = Path(args.out or DEFAULT_OUT)
    started = time.perf_counter()
    print(f"spintrack demo: scenario {args.scenario}, seed {args.seed}, output in {final}/")
    scenario, sim = _simulate(args.scenario, args.seed, sets=args.sets, progress_label=f"simulate {args.scenario}",
                              allow_explorer=False)
    if args.out is None:       # the default build/demo: build/ is made too, once the scenario is accepted
        final.parent.mkdir(parents=True, exist_ok=True)
        args.out = str(final)
    # Every product goes to the call's staging folder (the stages read each other's outputs there); DIR
    # gets them all when the demo succeeds, none if a stage fails or the demo is stopped.
    out = output_folder(args, "out")
    tape = simulation_to_tape(scenario, sim)
    tape_path, truth_path, scat_path = out / "tape.csv", out / "truth.json", out / "tape.scat"
    from spintrack.models.atomic import write_text
    from spintrack.filters.io.scat_tape import format_scat_tape
    from spintrack.filters.io.tape import format_tape

    write_text(tape_path, format_tape(tape))
    write_text(truth_path, json.dumps(truth_document(sim), indent=1) + "\n")
    write_text(scat_path, format_scat_tape(tape))
    print(f"wrote {final / tape_path.name} ({len(tape)} rows), {final / truth_path.name}, {final / scat_path.name} "
          f"(legacy SCAT)")
    back = read_tape(tape_path)
    legacy = read_scat_tape(scat_path, sim.epoch[:10])
    same = bool(len(back) == len(tape) and back.identical(tape))
    worst_us = float(abs(legacy.t - tape.t).max() * 1e6) if len(legacy) == len(tape) else float("nan")
    read_back = same and worst_us <= 0.5 + 1e-9     # the SCAT tape holds whole microseconds
    read_line = (f"read back: {'PASS' if read_back else 'FAIL'} spintrack-tape/1 identical: {same}; SCAT tape "
                 f"{len(legacy)} rows, max time difference {worst_us:.2f} us (1 us resolution)")
    print(read_line)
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
         lambda: _truth_check(sol, sim, f"; CCSDS AEM {aem.name}")),
        ("track", ["track", str(tape_path), "--config", config, "--filter", "ekf", "--smooth",
                   "--free", free, "--truth", str(truth_path), "--out", str(trk)],
         lambda: _truth_check(trk, sim)),
        ("report", ["report", str(sol), "--tape", str(tape_path), "--labels", str(ids), "--truth", str(truth_path),
                    "--plots", str(plots), "--quiet"],
         lambda: _products_check(plots, shown=final / plots.name)),
        ("report (filter)", ["report", str(trk), "--tape", str(tape_path), "--truth", str(truth_path),
                             "--plots", str(fplots), "--quiet"],
         lambda: _products_check(fplots, ("nis.png", "whiteness.png"), shown=final / fplots.name)),
    ]
    from spintrack.filters.cli.progress import stage

    verdicts = [("read back", read_back)]
    report.insert(0, read_line)
    for name, argv, check in stages:
        t0 = time.perf_counter()
        with stage(name, quiet=True):
            rc = args.dispatch(argv)
        if rc != 0:
            line = f"{name}: FAIL: exit status {rc}"
            verdicts.append((name, False))
        else:
            text, ok = check()
            line = f"{name}: {'PASS' if ok else 'FAIL'} {text} ({time.perf_counter() - t0:.1f} s)"
            verdicts.append((name, ok))
        print(line)
        report.append(line)
        if rc != 0 and name in ("identify", "solve"):
            break                                 # the later stages read this one's output
    failed = [name for name, ok in verdicts if not ok]
    verdict = (f"demo: {len(verdicts) - len(failed)} of {len(verdicts)} checks PASS"
               + (f"; FAIL: {', '.join(failed)}" if failed else ""))
    report.append(verdict)
    from spintrack.models.atomic import atomic_write

    products = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != "summary.md")
    with atomic_write(out / "summary.md") as handle:
        handle.write(f"# spintrack demo: {scenario.name}, seed {args.seed}\n\n```\n")
        handle.write("\n".join(report) + "\n```\n\n## Products\n\n")
        handle.write("".join(f"- [{name}]({name})\n" for name in products))
    print(verdict)
    if failed:       # a failed call leaves no output (docs/cli.md, "Outputs: all or nothing")
        print(f"done in {time.perf_counter() - started:.1f} s; nothing written to {final}/ (a check failed)")
        return EXIT_FAILURE
    print(f"done in {time.perf_counter() - started:.1f} s; products in {final}/ (summary.md lists them)")
    return EXIT_OK


# What a stage must show against the simulation truth to PASS (issue 18: the demo checks its own answers).
WRONG_LABELS_MAX = 0.005     # fraction of the labels that disagree with the truth (independent tapes: <= 0.47 %)
SIGMA_MAX = 4.0              # |estimate - truth| / sigma, every free parameter (the project's 4-sigma criterion)


def _label_check(ids_path, sim) -> tuple:
    """Compare an identification's labels with the simulation truth: ``(text, passed)``."""
    from spintrack.filters.io.labels import read_labels

    sources, slits = read_labels(ids_path, len(sim.t))
    labelled = [i for i, s in enumerate(sources) if s]
    wrong = sum(1 for i in labelled if sources[i] != sim.source[i] or int(slits[i]) != int(sim.slit[i]))
    stars = len({s for s in sources if s})
    fraction = wrong / max(len(labelled), 1)
    return (f"{len(labelled)} pulses labelled from {stars} sources; {wrong} disagree with the truth "
            f"({100.0 * fraction:.3f} %, at most {100 * WRONG_LABELS_MAX:.1f} %)",
            bool(labelled) and fraction <= WRONG_LABELS_MAX)


def _truth_check(solution_path, sim, extra: str = "") -> tuple:
    """Largest |estimate - truth| / sigma over the free parameters (and, for a filter, its NIS mean
    against the gated 95 % bounds): ``(text, passed)``."""
    from spintrack.filters.io.solution import read_solution

    doc = read_solution(solution_path)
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
        return "no free parameters with sigma", False
    z, key = max(worst)
    text = (f"RMS residual {doc.get('rms_residual_us', float('nan')):.1f} us over {doc.get('n_used')} transits; "
            f"largest |estimate - truth| = {z:.2f} sigma ({key}; at most {SIGMA_MAX:g})")
    ok = z <= SIGMA_MAX
    consistency = doc.get("consistency") or {}
    bounds = consistency.get("nis_gated_bounds95")
    if "nis_mean" in consistency and bounds:
        inside = bounds[0] <= consistency["nis_mean"] <= bounds[1]
        text += f"; NIS {consistency['nis_mean']:.3f} (gated 95 % {bounds[0]:.3f}-{bounds[1]:.3f})"
        ok = ok and inside
    return text + extra, ok


def _products_check(folder, figures=(), shown=None) -> tuple:
    """A report PASSes when its report.md and every figure it must draw are there: ``(text, passed)``
    (``shown``: the folder's name once the call's outputs are committed)."""
    folder = Path(folder)
    missing = [name for name in ("report.md", "residuals.png", *figures) if not (folder / name).is_file()]
    return (f"plots in {shown or folder}/" + (f"; missing {', '.join(missing)}" if missing else ""), not missing)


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
    p.add_argument("--out", help=f"output folder, created if missing (its parent must exist); default {DEFAULT_OUT}, "
                                 "created with its parent")
    p.add_argument("--seed", type=int, default=269, help="random seed (default 269)")
    p.add_argument("--scenario", default="ats3-day269", help="scenario (default ats3-day269)")
    p.add_argument("--sets", type=int, help="number of data sets (default: the scenario's)")
    p.set_defaults(func=cmd_demo, paths=((), ("out",)), out_dirs=("out",))
