"""``spintrack identify TAPE --config CFG --out IDS.csv [--per-set]`` (spec/cli.md).

Writes one CSV row per tape row, columns ``source`` and ``slit`` (empty for
noise, sun pulses and earth edges), atomically; a summary (period, stars
found, pulses labelled, per-set status) goes to standard error. Importing
this module does not import jax (the work happens in :mod:`spintrack.filters.identify.pipeline`).
"""
from __future__ import annotations

import sys

def register(subparsers) -> None:
    p = subparsers.add_parser(
        "identify", help="label every pulse with its source and slit (lost in space)",
        description="Identify the star-scanner pulses of a tape from the pulses alone "
                    "(period, folding, triplets, catalog match, verification) and write "
                    "one row per tape row with its source and slit.")
    p.add_argument("tape", help="spintrack-tape/1 file")
    p.add_argument("--config", required=True, help="configuration TOML (sensor, search, optional apriori), or a bundled one by name (ats3-scns, ...)")
    p.add_argument("--out", required=True, help="output CSV: source,slit per tape row")
    p.add_argument("--per-set", action="store_true", help="identify each data set on its own, as SCAT did")
    p.set_defaults(func=cmd_identify, paths=(("tape", "config"), ("out",)))


def format_ids(tape, ident) -> str:
    """The output CSV text: the header ``source,slit``, then one line per tape row."""
    lines = ["source,slit"]
    for s, sl in zip(ident.source, ident.slit):
        lines.append(f"{s},{int(sl)}" if s else ",")
    return "\n".join(lines) + "\n"


def conflicts_text(conflicts) -> str:
    """What the transit-time conflicts are (GENTIME's, docs/identify.md "Conflicts"), and how many were left
    unlabelled."""
    n_unl = sum(1 for c in conflicts if c.get("unlabelled"))
    closest = min(conflicts, key=lambda c: c["separation_us"])
    return (f"(a transit-time conflict: two sources predicted to cross the slits less than one slit width apart "
            f"in time, so a pulse there could be either; {n_unl} of {len(conflicts)} left unlabelled as ambiguous; "
            f"closest {closest['sources'][0]} / "
            f"{closest['sources'][1]}, {closest['separation_us']:.0f} us apart in set {closest['set']})")


def summary_text(ident, n_rows: int) -> str:
    period = f"{ident.period_s:.7f} s" if ident.period_s else "not found"
    stars = ident.stars()
    others = sorted({s for s in ident.source if s and not s.startswith("HIP ")})
    reason = f" ({ident.reason})" if ident.reason and ident.reason not in ident.status else ""
    out = [f"identify: {ident.status}{reason}",
           f"  period {period}; {len(stars)} stars found" + (f", also {', '.join(others)}" if others else ""),
           f"  {ident.n_labelled()} of {n_rows} rows labelled; {len(ident.conflicts)} transit-time conflicts"]
    if ident.conflicts:
        out.append("  " + conflicts_text(ident.conflicts))
    if getattr(ident, "isolated", None):
        rows = ", ".join(str(r + 1) for r in ident.isolated[:5]) + (", ..." if len(ident.isolated) > 5 else "")
        out.append(f"  {len(ident.isolated)} row(s) isolated in time left out, unlabelled (data row {rows})")
    for rep in ident.sets:
        extra = ""
        if "sources" in rep:
            extra = f", {len(rep['sources'])} sources, {rep['n_labelled']} pulses, fold RMS {rep['rms_fold_us']:.1f} us"
            if rep.get("labelling") == "likelihood":
                extra += (f", batch RMS {rep['rms_fit_us']:.1f} us, noise {rep['noise_rate_hz']:.0f} pulses/s")
        out.append(f"  set {rep['set']}: {rep['status']}{extra}")
    return "\n".join(out)


def cmd_identify(args) -> int:
    from spintrack.models.atomic import atomic_write
    from spintrack.filters.io.config import load_config
    from spintrack.filters.identify.pipeline import identify_tape
    from spintrack.filters.io.tape_reader import read_tape

    tape = read_tape(args.tape)
    config = load_config(args.config)
    ident = identify_tape(tape, config, per_set=args.per_set)
    if not ident.identified:
        # No labels is not an answer: say why, exit 1 (cli.md: anything else), write nothing.
        print(summary_text(ident, len(tape)), file=sys.stderr)
        return 1
    with atomic_write(args.out) as handle:
        handle.write(format_ids(tape, ident))
    print(summary_text(ident, len(tape)), file=sys.stderr)
    return 0
