"""``spintrack track``: sequential EKF/UKF over a tape, optionally smoothed (issue 5).

::

    spintrack track TAPE --config CFG --filter ekf|ukf --out SOLUTION.json
                    [--stream] [--live [--replay-speed X]] [--smooth] [--truth TRUTH.json] [--free a,b,c]
                    [--axis-noise ARCSEC_PER_SQRT_H] [--labels-from-truth]

``TAPE`` may be ``-``: rows are read from standard input as they arrive
(:class:`spintrack.filters.io.tape_reader.LiveRows`); a line that does not parse (bad bytes
included), a row that goes back in time and an isolated time jump are reported on standard error
(file, line, reason) and skipped, tracking continues, and the counts per reason end the run (and
the solution's ``input_dropped``); standard input without a pulse is bad input ("no pulses read
from stdin", exit 2). One engine serves both
(:class:`spintrack.filters.scanner.scan_engine.ScanTracker`): a data set is tracked when it ends (a
row of the next set, or the end of the input), so a file and the same rows from standard input give
bit-identical solutions. With ``--stream`` each state update is printed as one
``spintrack-stream/1`` JSON line on standard output when its data set has been tracked (time, tape
row, source, slit, innovation, NIS, the posterior state at the update's time with its azimuth there
``s_deg``, its 1-sigma, and the epoch's ``s0_deg``; docs/schemas/stream-line.schema.json). ``--live`` shows a dashboard of the pass on standard error,
fed by the same callback (:mod:`spintrack.filters.report.live`); on a file, ``--replay-speed X`` feeds the rows at
X times real time. Neither changes the solution. The
final estimate is referred back to the tape
epoch (``s0_deg`` in [0, 360)) and written as ``spintrack-solution/1`` with the ``consistency`` block
(:mod:`spintrack.filters.estimation.consistency`); ``--truth`` adds NEES against a simulation truth
(and, with ``--labels-from-truth``, initialises from its labels instead of identification). Default
free set: the configuration's ``[solve] free`` plus ``sddot_deg_s2``. Importing this module does not
import jax.
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError, aem_sampling, read_truth
from spintrack.filters.scanner.track_document import dropped_text, solution_document


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="sequential EKF/UKF attitude tracking of a pass, transit by transit",
        description="Track the attitude pulse by pulse (EKF or UKF), optionally smooth (RTS), write "
                    "spintrack-solution/1 with consistency statistics.")
    p.add_argument("tape", help="transit tape (spintrack-tape/1); '-' reads standard input as rows arrive")
    p.add_argument("--config", required=True, help="configuration (TOML), or a bundled one by name (ats3-scns, ...)")
    p.add_argument("--filter", default="ekf", choices=("ekf", "ukf"), help="filter (default ekf)")
    p.add_argument("--out", required=True, help="output solution (JSON)")
    p.add_argument("--stream", action="store_true",
                   help="one JSON line per state update on standard output (spintrack-stream/1)")
    p.add_argument("--live", action="store_true",
                   help="a live view of the pass on standard error: estimate and 1-sigma, windowed NIS, counts, "
                        "events, latency (plain lines, at most one a second, when standard error is not a terminal)")
    p.add_argument("--replay-speed", type=float, default=None, metavar="X",
                   help="feed a tape file at X times real time from its times, waiting at most 2 s between two rows "
                        "(default: as fast as possible)")
    p.add_argument("--smooth", action="store_true", help="RTS fixed-interval smoother over the pass")
    p.add_argument("--truth", help="simulation truth (spintrack-truth/1): NEES in the consistency block")
    p.add_argument("--labels-from-truth", action="store_true",
                   help="initialise from the truth's labels instead of identification (needs --truth)")
    p.add_argument("--free", help="comma-separated free parameters (default [solve] free + sddot_deg_s2)")
    p.add_argument("--axis-noise", type=float, default=None,
                   help="spin-axis random walk, arcsec per sqrt(hour) (default: [track] "
                        "axis_noise_arcsec_per_sqrt_h, else 32.4: 14 arcmin in 28 days)")
    p.add_argument("--rate-noise", type=float, default=None,
                   help="spin-rate (sdot_deg_s) random walk, deg/s per sqrt(hour) (default: [track] "
                        "rate_noise_deg_s_per_sqrt_h, else 0)")
    p.add_argument("--accel-noise", type=float, default=None,
                   help="spin-acceleration (sddot_deg_s2) random walk, deg/s^2 per sqrt(hour) (default: [track] "
                        "accel_noise_deg_s2_per_sqrt_h, else 1e-5: Table 3-VI's jerk changes sddot by 8e-6 deg/s^2 an hour)")
    p.add_argument("--inflate", type=float, default=100.0,
                   help="initial covariance = batch covariance of the first data set times this (default 100)")
    p.add_argument("--aem", help="also write a CCSDS AEM (KVN, SPIN) of the final estimate over the pass")
    p.add_argument("--aem-step", type=float, default=0.05,
                   help="AEM sample step in seconds (default 0.05: 32 deg of ATS-3 spin)")
    p.set_defaults(func=cmd_track, paths=(("tape", "config", "truth"), ("out", "aem")))


class StandardInput:
    """Standard input read in blocks as a binary stream (``readline``), with :meth:`waiting`: whether more input is
    already at hand (a full line in the buffer, or bytes ready on the descriptor). ``track -`` tracks a data set
    when it ends and, with ``--stream``, shows the set so far whenever the input pauses."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = b""
        self.pos = 0
        self.eof = False

    def readline(self) -> bytes:
        import os

        while True:
            i = self.buf.find(b"\n", self.pos)
            if i >= 0:
                line, self.pos = self.buf[self.pos:i + 1], i + 1
                return line
            if self.eof:
                line, self.buf, self.pos = self.buf[self.pos:], b"", 0
                return line
            chunk = os.read(self.fd, 1 << 16)
            self.buf, self.pos = self.buf[self.pos:] + chunk, 0
            self.eof = not chunk

    def waiting(self) -> bool:
        import select

        if self.eof or self.buf.find(b"\n", self.pos) >= 0:
            return True
        try:
            return bool(select.select([self.fd], [], [], 0)[0])
        except (OSError, ValueError):        # not selectable: assume more comes
            return True


def _rows_from_stdin(name="<stdin>"):
    """(TapeStream, StandardInput, :class:`~spintrack.filters.io.tape_reader.LiveRows`): the rows of standard input,
    bad lines and isolated time jumps skipped with a message on standard error and counted."""
    from spintrack.filters.io.tape_reader import LiveRows, iter_tape

    source = StandardInput(sys.stdin.fileno())
    ts = iter_tape(source, name)

    def warn(line, message):
        print(f"spintrack: warning: rejected {message} (tracking continues)", file=sys.stderr, flush=True)

    return ts, source, LiveRows(ts, warn)


def _layout(args, config):
    """The state layout of ``--free`` (default: the configuration's ``[solve] free`` plus ``sddot_deg_s2``)."""
    from spintrack.filters.scanner.state import Layout

    free = ([f.strip() for f in args.free.split(",") if f.strip()] if args.free
            else list(dict.fromkeys(list(config.solve.free) + ["sddot_deg_s2"])))
    try:
        return Layout(free)
    except (KeyError, ValueError) as exc:
        raise UsageError(f"--free: {exc}") from None


def _truth_labels(truth):
    """``labels(rows) -> (sources, slits)`` from a truth document's rows (``--labels-from-truth``)."""
    import numpy as np

    trows = truth.get("rows", [])
    src = [r.get("source") for r in trows]
    sl = np.array([r.get("slit") or 0 for r in trows], dtype=np.int64)
    return lambda idx: ([src[i] for i in idx], sl[idx])


STREAM_FORMAT = "spintrack-stream/1"    # the "format" of every --stream line (docs/schemas/stream-line.schema.json)


def _state_key(k: str) -> str:
    """The name of a state component at the line's time: the azimuth there is ``s_deg`` (``s0_deg`` is the epoch's)."""
    return "s_deg" if k == "s0_deg" else k


def _stream_updates(layout):
    """``on_update(up, state, provisional=False)`` printing one ``spintrack-stream/1`` JSON line per state update on
    standard output (``--stream``; docs/formats.md section "Stream lines", docs/schemas/stream-line.schema.json): the
    update, the posterior state at its time ``t`` (the azimuth there as ``s_deg``, s(t) mod 360, the rates at
    ``t``) and its 1-sigma, and ``s0_deg``, the azimuth at the tape epoch that the state implies; ``provisional``
    marks the lines of a data set still arriving (:meth:`ScanTracker.provisional`), which its final lines follow
    when it ends."""
    import json
    import math

    from spintrack.filters.scanner.state import epoch_estimate

    out = sys.stdout
    names = [_state_key(k) for k in layout.free]

    def on_update(up, st, provisional=False):
        line = {"format": STREAM_FORMAT, "t": up.t, "row": up.row, "set": up.set_id, "source": up.source,
                "slit": up.slit, "innovation_us": up.innovation_s * 1e6, "nis": up.nis,
                "state": {k: float(v) for k, v in zip(names, st.x)},
                "sigma": {k: float(math.sqrt(max(st.P[i, i], 0.0))) for i, k in enumerate(names)},
                "provisional": provisional}
        if layout.i_s is not None:
            line["s0_deg"] = float(epoch_estimate(layout, st)[0]["s0_deg"])
        out.write(json.dumps(line) + "\n")
        out.flush()

    return on_update


PROVISIONAL_EVERY_S = 0.02     # --stream: the set so far shown at most this often when the input pauses


LIVE_PROVISIONAL_EVERY_S = 0.1    # --live alone: the set so far worked out at most this often (10 Hz)


class _Provisional:
    """Shows the updates of the set so far that were not shown yet (provisional lines), at most every ``every``
    seconds: called only when the input pauses, so the filter never waits for it."""

    def __init__(self, engine, show, every):
        self.engine, self.show, self.every = engine, show, every
        self.set, self.row, self.last = None, -1, -1.0

    def __call__(self, set_id):
        import time

        if self.show is None or time.perf_counter() - self.last < self.every:
            return
        self.last = time.perf_counter()
        if self.set != set_id:
            self.set, self.row = set_id, -1
        for up, st in self.engine.provisional():
            if up.row > self.row:
                self.show(up, st, provisional=True)
                self.row = up.row


def _track_stdin(engine, source, rows, show, arrived=None, every=PROVISIONAL_EVERY_S):
    """Push the rows read from standard input (``arrived(i)``: row ``i`` has been read); when the input pauses
    (``show`` not None: ``--stream``, ``--live``), show the updates of the set so far that were not shown yet."""
    pending = _Provisional(engine, show, every)
    for i, row in enumerate(rows):
        if arrived is not None:
            arrived(i)
        engine.push(row.set_id, row.t, row.kind, row.width, i)
        if show is not None and not source.waiting():
            pending(row.set_id)


REPLAY_MAX_WAIT_S = 2.0    # --replay-speed: the longest wall-time wait between two rows (gaps between data sets,
#                            a row far out in time)


def _replay(engine, tape, speed, show, arrived=None, every=PROVISIONAL_EVERY_S):
    """Push a tape's rows one by one (the same solution as pushing them whole), at ``speed`` times real time from
    the tape's times (None: as fast as possible), each wait between two rows at most :data:`REPLAY_MAX_WAIT_S`
    (none when the time goes back); while the next row is not yet due, show the set so far."""
    import time

    t, sid, kind, width = tape.t.tolist(), tape.set_id.tolist(), tape.kind.tolist(), tape.width.tolist()
    pending = _Provisional(engine, show, every)
    due = time.perf_counter()
    for i in range(len(t)):
        if speed is not None:
            due += min(max(t[i] - t[i - 1], 0.0) / speed, REPLAY_MAX_WAIT_S) if i else 0.0
            while (wait := due - time.perf_counter()) > 0:
                if show is not None and engine._rows and time.perf_counter() - pending.last >= pending.every:
                    pending(sid[i - 1])
                else:
                    time.sleep(min(wait, 0.02))
        if arrived is not None:
            arrived(i)
        engine.push(sid[i], t[i], kind[i], width[i], i)


def _push_blocks(engine, blocks) -> None:
    """Push a tape file's rows block by block (:class:`~spintrack.filters.io.tape_reader.TapeBlocks`): the engine
    tracks a data set when it ends, so this is the same as pushing the whole tape, rows numbered from 0."""
    import numpy as np

    n = 0
    for piece in blocks:
        engine.push_rows(piece.set_id, piece.t, piece.kind, piece.width, np.arange(n, n + len(piece)))
        n += len(piece)


def _callbacks(stream, view, engine, live):
    """``(on_update, on_event)`` of the engine: ``--stream``'s lines and the ``--live`` view (``engine()``: the
    engine, for the view's counts; ``live``: standard input's rows), both fed by the one engine."""
    if view is None:
        return stream, _print_event

    def on_update(up, st, provisional=False):
        if stream is not None:
            stream(up, st, provisional)
        if not provisional:
            _view_counts(view, engine(), live)
        view.update(up, st, provisional)

    def on_event(e):
        _print_event(e)
        view.event(e)

    return on_update, on_event


def _view_counts(view, engine, live):
    tr = engine.tr
    view.set_counts(tr.n_pulses, tr.n_isolated, sum(live.dropped.values()) if live is not None else 0,
                    len(tr.blend_rows))


def _display(view):
    """The ``--live`` display on standard error while the pass is tracked (nothing without ``--live``)."""
    import contextlib

    if view is None:
        return contextlib.nullcontext()
    from spintrack.filters.report.live import Display

    return Display(view, sys.stderr)


def _print_event(e):
    print(f"spintrack: track: {e['event']} at t={e['t']:.3f} s {e.get('how', e.get('reason', ''))}",
          file=sys.stderr, flush=True)


def process_noise(args, config):
    """The filter's :class:`~spintrack.filters.scanner.state.ProcessNoise`: each random walk from its option
    (``--axis-noise``, ``--rate-noise``, ``--accel-noise``), else the configuration's ``[track]`` key, else the
    default; negative values are refused."""
    from spintrack.filters.scanner.state import ProcessNoise

    given = {"axis_arcsec_per_sqrt_h": (args.axis_noise, "--axis-noise"),
             "rate_deg_s_per_sqrt_h": (args.rate_noise, "--rate-noise"),
             "accel_deg_s2_per_sqrt_h": (args.accel_noise, "--accel-noise")}
    for value, name in given.values():
        if value is not None and (not value >= 0.0 or value == float("inf")):
            raise UsageError(f"{name}: a random walk must be finite and >= 0, got {value}")
    return ProcessNoise.configured(config.track, **{k: v for k, (v, _) in given.items()})


def cmd_track(args) -> int:
    from spintrack.filters.scanner.results import truth_state_errors
    from spintrack.filters.scanner.scan_engine import ScanTracker
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import batch_initializer
    from spintrack.filters.io.config import load_config
    from spintrack.filters.estimation.consistency import consistency_block
    from spintrack.models.errors import InputError
    from spintrack.filters.io.solution import write_solution

    if args.aem:
        aem_sampling(args.aem_step)
    config = load_config(args.config)
    if config.sensor.type == "sun-earth":  # Explorer XI sun/earth rows (issue 7)
        if args.live or args.replay_speed is not None:
            raise UsageError("--live and --replay-speed: star-scanner tapes only (not sun/earth rows)")
        from spintrack.filters.cli.track_sun_earth import run as run_sun_earth
        return run_sun_earth(args, config, None)
    layout = _layout(args, config)
    if args.replay_speed is not None and (args.tape == "-" or not args.replay_speed > 0):
        raise UsageError("--replay-speed needs a tape file and a speed > 0" if args.tape != "-" else
                         "--replay-speed: standard input arrives at its own pace (give a tape file)")
    if args.labels_from_truth and not args.truth:
        raise UsageError("--labels-from-truth needs --truth")
    noise = process_noise(args, config)
    settings = FilterSettings(kind=args.filter, sigma_us=config.sensor.transit_sigma_us, process=noise)
    truth = read_truth(args.truth) if args.truth else None

    tape = rows = live = blocks = None
    if args.tape == "-":
        ts, source, live = _rows_from_stdin()
        rows, epoch = iter(live), ts.epoch
    elif args.live or args.replay_speed is not None:
        from spintrack.filters.io.tape_reader import read_tape

        tape = read_tape(args.tape)
        epoch = tape.epoch
        if args.aem:
            aem_sampling(args.aem_step, tape, args.tape)
    else:   # a file: read and tracked block by block, in bounded memory (the same solution as the whole tape)
        from spintrack.filters.io.tape_reader import TapeBlocks

        blocks = TapeBlocks(args.tape)
        epoch = blocks.epoch

    rotation = None
    if config.frame == "mean-of-date":
        from spintrack.models.ephemeris import mean_of_date_rotation
        from spintrack.models.timescales import time_from_utc

        rotation = mean_of_date_rotation(time_from_utc(epoch))
    labels = _truth_labels(truth) if args.labels_from_truth else None
    init = batch_initializer(config, layout.free, labels=labels, rotation=rotation, frame=config.frame)

    stream = _stream_updates(layout) if args.stream else None
    view = None
    if args.live:
        from spintrack.filters.report.live import LiveView

        view = LiveView(layout, title=f"spintrack track {'<stdin>' if tape is None else args.tape} ({args.filter})")
    on_update, on_event = _callbacks(stream, view, lambda: engine, live)
    engine = ScanTracker(epoch, config, layout.free, settings, initializer=init, inflate=args.inflate,
                         rotation=rotation, on_update=on_update, on_event=on_event)
    every = PROVISIONAL_EVERY_S if args.stream else LIVE_PROVISIONAL_EVERY_S
    arrived = view.arrived if view is not None else None
    with _display(view):
        try:
            if blocks is not None:
                _push_blocks(engine, blocks)
                if args.aem:     # the tape's span, known once it is read: checked before any output
                    aem_sampling(args.aem_step, None, args.tape, span_s=blocks.last_t or 0.0)
            elif rows is None:
                _replay(engine, tape, args.replay_speed, on_update, arrived, every)
            else:
                _track_stdin(engine, source, rows, on_update, arrived, every)
                if live.dropped:
                    print(f"spintrack: track: <stdin>: {dropped_text(live.dropped)}", file=sys.stderr, flush=True)
                if engine.tr.n_pulses == 0:
                    raise InputError("<stdin>", None, "no pulses read from stdin" + (
                        f" ({dropped_text(live.dropped)})" if live.dropped else ""))
            res = engine.finish(smooth=args.smooth)
        except RuntimeError as exc:
            if view is not None:
                view.finish("failed")
            raise InputError(args.tape if args.tape != "-" else "<stdin>", None, str(exc)) from None
        if view is not None:
            _view_counts(view, engine, live)
            view.finish("done")

    errors = covs = None
    if truth is not None:
        errors, covs = truth_state_errors(res, {k: float(v) for k, v in truth["parameters"].items()})
    cons = consistency_block(res.updates, errors, covs)
    doc = solution_document(res, cons, epoch, config, layout, args, noise, live.dropped if live else None)
    write_solution(args.out, doc)
    if args.aem:
        from spintrack.filters.io import ccsds as export

        span = max((float(u.t) for u in res.updates), default=0.0)
        aem_sampling(args.aem_step, None, args.tape if args.tape != "-" else None, span_s=span)
        export.write_aem(args.aem, doc, export.sample_times(0.0, span, args.aem_step))
    print(f"spintrack: track: {len(res.updates)} updates of {res.n_pulses} pulses, NIS mean "
          f"{cons['nis_mean']:.3f} (95 % {cons['nis_bounds95'][0]:.3f}-{cons['nis_bounds95'][1]:.3f}"
          + (f"; gated {cons['nis_gated_bounds95'][0]:.3f}-{cons['nis_gated_bounds95'][1]:.3f}"
             if cons.get("nis_gated_bounds95") and None not in cons["nis_gated_bounds95"] else "") + "), "
          f"{doc['divergences']} divergence(s)", file=sys.stderr)
    for w in doc.get("warnings") or []:
        print(f"spintrack: warning: {w}", file=sys.stderr)
    return EXIT_OK
