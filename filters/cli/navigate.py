"""``spintrack navigate`` and ``spintrack simulate-nav``: orbit from Moon egress transits (issue 6).

::

    spintrack simulate-nav --seed N --out DIR [--interval 120] [--sigma-us 5] [--biases]
                           [--stars] [--days N] [--noise-rate 20]
    spintrack navigate TAPES... --config CFG --out ORBIT.json [--truth TRUTHS...]
                       [--epoch ISO] [--start x,y,z,vx,vy,vz] [--corrections] [--correction-apriori-us S]
                       [--arc-extension] [--sigma-us 5] [--reject-k 3] [--axis-apriori-deg 3]
                       [--axis-consensus-deg 0.5] [--alpha 1e-3] [--max-iterations 30] [--quiet]

``simulate-nav`` writes the 25 Sept - 3 Oct 1968 Moon sightings
(Table 4-VIII windows) made on a propagated orbit
(:mod:`spintrack.models.orbit.simulate_nav`): one ``spintrack-tape/1`` per day
(``moon-<date>.csv``, Moon pulses: centre = trailing edge - width/2)
and its ``spintrack-truth/1`` (``moon-<date>.truth.json``) with per-row
labels, per-set attitudes (``set_attitudes``) and the true orbit
(``orbit``).  With ``--stars`` the tapes also hold the star pulses of each
data set (:func:`star_pulses`: Hipparcos stars to V 4 through the
detection model of :mod:`spintrack.models.simulator`, 30 us timing noise, the +-25
deg of scan about the Moon blanked, Poisson noise pulses) and ``DIR``
gets ``nav-config.toml``, the configuration of the simulated instrument
(Day 270 slit angles), so that ``navigate`` can run without ``--truth``.

``navigate`` reads the tapes and, for each tape:

- with ``--truth`` (one per tape, same order): the labels (which pulses are
  Moon egresses, which slit) and the attitude of each data set are taken
  from the truth files;
- without it: the tape is identified (:func:`spintrack.filters.identify.pipeline.identify_tape`,
  which labels the Moon's trailing-edge egress), then each identified data
  set's attitude is solved by batch least squares on its star transits
  (:func:`spintrack.filters.estimation.batch.solve`, free parameters from the configuration's
  ``[solve] free``, starting from the set's identification, 2-sigma
  rejection as ``spintrack solve``), and the Moon egresses labelled by the
  identification in the sets whose solution is accepted are kept
  (:mod:`spintrack.filters.navigation.tape_attitudes`: converged, chi-square
  test, a-priori and neighbour axes; issue 15); a tape that cannot be used
  is skipped with a warning, exit 2 only if none can.

The orbit fit rejects Moon egresses beyond ``--reject-k`` x RMS (the batch
solver's loop); a run that does not converge exits 1 and writes nothing; a
variance factor outside its chi-square interval is a warning (``report``).

The trailing edge is ``t + width/2``.  It then runs
:func:`spintrack.filters.navigation.differential_correction.solve_orbit` and writes ``spintrack-orbit/1``
(docs/formats.md) with ``labels_from``/``attitude_from`` saying which way
was taken and, without ``--truth``, a per-tape summary of the
identification and attitude solutions.  Importing this module does not
import jax.
"""
from __future__ import annotations

import json
import sys

from spintrack.filters.cli.common import EXIT_FAILURE, EXIT_OK, UsageError, output_folder
from spintrack.filters.navigation.tape_attitudes import (AXIS_APRIORI_DEG, AXIS_CONSENSUS_DEG, CHI2_ALPHA,
                                                       MOON_REJECT_K, MOON_REJECT_PASSES, TapeUnusable,
                                                       moon_rows_from_tape, variance_factor_interval)



def register(subparsers) -> None:
    p = subparsers.add_parser(
        "navigate", help="orbit (state at epoch, covariance) from Moon trailing-edge transits",
        description="Batch differential correction of the spacecraft state from Moon egress transits "
                    "(seed 001, Chapter 4); labels and per-set attitudes from --truth, else from the tapes "
                    "(identification, then a batch attitude solution per data set).")
    p.add_argument("tapes", nargs="+", help="transit tapes (spintrack-tape/1), one per day")
    p.add_argument("--config", required=True, help="configuration (TOML), or a bundled one by name (ats3-scns, ...)")
    p.add_argument("--out", required=True, help="output orbit solution (JSON, spintrack-orbit/1)")
    p.add_argument("--truth", nargs="+",
                   help="per tape, a spintrack-truth/1 with row labels and set_attitudes (default: identify "
                        "each tape and solve each data set's attitude from its stars)")
    p.add_argument("--epoch", help="orbit epoch, UTC ISO 8601 (default: 00:00 UTC of the first tape's day)")
    p.add_argument("--start", help="a-priori state x,y,z,vx,vy,vz (GCRS km, km/s); default: the configured "
                                   "geostationary longitude")
    p.add_argument("--corrections", action="store_true", help="estimate per-(day, slit) time corrections")
    p.add_argument("--correction-apriori-us", type=float, help="a-priori sigma of the corrections (us)")
    p.add_argument("--arc-extension", action="store_true", help="add the days one at a time (long gaps)")
    p.add_argument("--sigma-us", type=float, default=5.0, help="timing sigma of a Moon egress (default 5 us)")
    p.add_argument("--reject-k", type=float, default=MOON_REJECT_K,
                   help=f"reject Moon egresses beyond K x rms and re-solve, up to {MOON_REJECT_PASSES} passes "
                        f"(default {MOON_REJECT_K:g}; 0: keep all)")
    p.add_argument("--axis-apriori-deg", type=float, default=AXIS_APRIORI_DEG,
                   help=f"reject a data set whose solved spin axis is farther than this from the [apriori] axis "
                        f"(default {AXIS_APRIORI_DEG:g} deg)")
    p.add_argument("--axis-consensus-deg", type=float, default=AXIS_CONSENSUS_DEG,
                   help=f"reject a data set whose spin axis is farther than this from the median axis of its "
                        f"tape's sets (default {AXIS_CONSENSUS_DEG:g} deg)")
    p.add_argument("--alpha", type=float, default=CHI2_ALPHA,
                   help=f"chi-square level: a set whose variance factor exceeds its 1-alpha quantile is rejected; "
                        f"an orbit variance factor outside its two-sided interval is a warning (default {CHI2_ALPHA:g})")
    p.add_argument("--max-iterations", type=int, default=30,
                   help="differential-correction iterations before the run stops as not converged (exit 1; "
                        "default 30)")
    p.add_argument("--quiet", action="store_true", help="no summary on standard error (warnings are still printed)")
    p.set_defaults(func=cmd_navigate, paths=(("tapes", "config", "truth"), ("out",)))

    p = subparsers.add_parser(
        "simulate-nav", help="simulate the 1968 Moon-navigation sightings on a propagated orbit",
        description="Moon egress tapes and truths for 25 Sept - 3 Oct 1968 (Table 4-VIII windows).")
    p.add_argument("--seed", type=int, required=True, help="random seed")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--interval", type=float, default=120.0, help="seconds between data sets (default 120)")
    p.add_argument("--sigma-us", type=float, default=5.0, help="timing noise (default 5 us)")
    p.add_argument("--biases", action="store_true", help="apply Table 4-IX's corrections as true biases")
    p.add_argument("--stars", action="store_true",
                   help="also write each data set's star and noise pulses, and nav-config.toml (for navigate "
                        "without --truth)")
    p.add_argument("--days", type=int, help="only the first N days of the arc (default: all eight)")
    p.add_argument("--noise-rate", type=float, default=20.0, help="noise pulses per second with --stars (default 20)")
    p.add_argument("--spin-up", type=float, default=0.0, metavar="DEG_S_PER_H",
                   help="the eclipse spin-up: each night's spin rate grows by this many deg/s per hour from its "
                        "first data set (Table 3-VI: ~0.46 on Day 270; default 0, constant)")
    p.add_argument("--scenario", choices=("moon", "probe"), default="moon",
                   help="moon: the 1968 Moon arc (default); probe: the Table 4-IV/4-V ejected probe "
                        "(docs/probe-navigation.md)")
    p.add_argument("--table", choices=("4-IV", "4-V"), default="4-IV", help="probe geometry (with --scenario probe)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate_nav, paths=((), ("out",)), out_dirs=("out",))


def _read_json(path):
    from spintrack.models.errors import read_json

    return read_json(path)


NAV_CONFIG = """# The instrument of `spintrack simulate-nav --stars` (models/orbit/simulate_nav.py):
# ATS-III slit scanner with the Day 270 slit angles (Table 3-VI) the simulation uses.
[sensor]
type = "slit-scanner"
gamma_deg = {gamma_deg}
sigma_deg = {sigma_deg}
epsilon_deg = {epsilon_deg}
slit_width_arcmin = 7.6
field_halfwidth_deg = 15.0
transit_sigma_us = {sigma_us}
optical_axis_offset_deg = 19.90

[search]
period_min_s = 0.5648
period_max_s = 0.5658
magnitude_limit = 4.0

[apriori]
spin_axis_ra_deg = 220.0
spin_axis_dec_deg = -89.0

[solve]
free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]

[spacecraft]
longitude_deg = -47.0
"""


def set_windows(scenario) -> dict:
    """{set_key: (date, t0, t1)}: the data sets of :func:`spintrack.models.orbit.simulate_nav.simulate_moon_navigation`
    (same order and numbering: ``scans_per_set`` periods every ``set_interval_s`` in each window)."""
    import numpy as np

    from spintrack.models.orbit.simulate_nav import TABLE_4_III_FIRST

    out, key = {}, 0
    for date, h0, h1 in scenario.windows:
        length = scenario.scans_per_set * 360.0 / TABLE_4_III_FIRST[date][2]
        starts = np.arange(h0 * 3600.0, h1 * 3600.0 - length + 1e-9, scenario.set_interval_s)
        if starts.size == 0:
            starts = np.array([h0 * 3600.0])
        for t0 in starts:
            key += 1
            out[key] = (date, float(t0), float(t0 + length))
    return out


def star_pulses(sim, scenario, rng, noise_rate_hz=20.0, sigma_us=30.0, moon_blank_halfwidth_deg=25.0,
                magnitude_limit=4.0):
    """Star and noise pulses of every data set of a :class:`spintrack.models.orbit.simulate_nav.NavSimulation`.

    As :func:`spintrack.models.simulator.simulate` (its :class:`~spintrack.models.simulator.DetectionModel`, widths, noise
    pulses) but seen from the simulation's propagated orbit, in the Earth's shadow (no Sun pulses),
    with the +-``moon_blank_halfwidth_deg`` of scan about the Moon's azimuth lost (Ch. 4 II.B.1).
    Returns ``{set_key: dict(t, width, source, slit, t_true)}`` (source None for noise).
    """
    import numpy as np

    from spintrack.models import catalog as catalog_mod
    from spintrack.models import ephemeris as eph
    from spintrack.models.attitude import FixedAxis
    from spintrack.models.orbit.integrate import interpolate_state
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.simulator import DetectionModel, _spin_frame_azimuth_deg, _wrap180
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.timescales import time_from_utc

    sensor, detection = SlitScanner(), DetectionModel()
    stars = catalog_mod.load_bright_stars(magnitude_limit)
    epoch = time_from_utc(sim.orbit_epoch_utc)
    windows = set_windows(scenario)
    out = {}
    band_cache = {}
    for key, params in sim.attitude_true.items():
        date, t0, t1 = windows[key]
        tape_epoch = sim.tape_epoch[date]
        mid = 0.5 * (t0 + t1)
        t_mid = time_from_utc(tape_epoch, mid)
        x = np.asarray(interpolate_state(sim.truth_trajectory, float(tdb_seconds_after(epoch, t_mid))))
        if date not in band_cache:
            axis = FixedAxis.spin_axis(params)
            icrs = stars.directions_icrs(float(t_mid.tt))
            zen = np.degrees(np.arccos(np.clip(icrs @ np.asarray(axis), -1, 1)))
            centre = sensor.field_centre_zenith_deg(float(params["sigma_deg"]))
            band = stars.select(np.abs(zen - centre) <= sensor.field_halfwidth_deg + 2.0)
            band_cache[date] = (band, catalog_mod.to_skyfield_stars(band))
        band, band_sky = band_cache[date]
        dirs = np.atleast_2d(eph.apparent_star_directions(band_sky, t_mid, x[:3], x[3:]))
        mags = np.asarray(band.instrument_mag, dtype=float)
        names = band.names()
        moon_unit, _ = eph.apparent_body("moon", time_from_utc(tape_epoch, np.array([mid])), x[:3], x[3:])
        blank = np.abs(_wrap180(_spin_frame_azimuth_deg(params, dirs)
                                - _spin_frame_azimuth_deg(params, moon_unit[:1])[0])) < moon_blank_halfwidth_deg
        tr = sensor.predict_transits(params, dirs, t0, t1)
        p_det = np.where(blank[tr["source"]], 0.0, detection.probability(mags[tr["source"]], tr["off_axis_deg"]))
        idx = np.nonzero(rng.random(p_det.shape) < p_det)[0]
        t_true = tr["t"][idx]
        t_meas = t_true + rng.normal(0.0, sigma_us * 1e-6, idx.size)
        width = np.abs(tr["width_s"][idx] * (1.0 + 0.05 * rng.standard_normal(idx.size)))
        n_noise = rng.poisson(noise_rate_hz * (t1 - t0))
        t_noise = rng.uniform(t0, t1, n_noise)
        w_noise = 180e-6 * np.exp(0.35 * rng.standard_normal(n_noise))
        out[key] = {"t": np.concatenate([t_meas, t_noise]), "width": np.concatenate([width, w_noise]),
                    "source": [names[i] for i in tr["source"][idx]] + [None] * n_noise,
                    "slit": np.concatenate([tr["slit"][idx], np.zeros(n_noise, dtype=np.int64)]),
                    "t_true": np.concatenate([t_true, np.full(n_noise, np.nan)])}
    return out


def cmd_simulate_nav(args) -> int:
    if getattr(args, "scenario", "moon") == "probe":
        return cmd_simulate_probe(args)

    import numpy as np

    from spintrack.models.atomic import write_text
    from spintrack.filters.cli.common import EXIT_OK as ok
    from spintrack.filters.io.tape import format_tape
    from spintrack.models.orbit.simulate_nav import (ARC_1968, SLIT_DAY270, TABLE_4_IX_US, NavScenario, simulate_moon_navigation)

    biases = None
    if args.biases:
        biases = {(d, s + 1): v[s] for d, v in TABLE_4_IX_US.items() for s in range(3) if v[s] is not None}
    windows = ARC_1968
    if args.days is not None:
        if not 1 <= args.days <= len(ARC_1968):
            raise UsageError(f"--days must be 1..{len(ARC_1968)}")
        windows = ARC_1968[:args.days]
    if not (np.isfinite(args.spin_up) and abs(args.spin_up) <= 10.0):
        raise UsageError(f"--spin-up {args.spin_up:g}: must be within +-10 deg/s per hour")
    scenario = NavScenario(windows=windows, set_interval_s=args.interval, sigma_us=args.sigma_us, biases_us=biases,
                           spin_up_deg_s_per_h=args.spin_up)
    sim = simulate_moon_navigation(scenario, args.seed)
    stars = star_pulses(sim, scenario, np.random.default_rng([args.seed, 1]), noise_rate_hz=args.noise_rate) \
        if args.stars else {}
    out = output_folder(args, "out")      # the call's staging folder: DIR gets every file when the call succeeds
    outputs = []
    n_star = 0
    for date, tape, truth, n in moon_tapes(sim, scenario, stars, args.seed, args.sigma_us,
                                           args.noise_rate if args.stars else None):
        n_star += n
        outputs.append((out / f"moon-{date}.csv", format_tape(tape)))
        outputs.append((out / f"moon-{date}.truth.json", json.dumps(truth, indent=1) + "\n"))
    if args.stars:
        outputs.append((out / "nav-config.toml", NAV_CONFIG.format(sigma_us=30.0, **SLIT_DAY270)))
    for path, text in outputs:
        write_text(path, text)
    if not args.quiet:
        extra = f", {n_star} star pulses" if args.stars else ""
        print(f"simulate-nav: {len(sim)} Moon egress transits{extra} on {len(sim.tape_epoch)} days -> {args.out}/",
              file=sys.stderr)
    return ok


def moon_tapes(sim, scenario, stars, seed, sigma_us, noise_rate=None) -> list:
    """The ``spintrack-tape/1`` and ``spintrack-truth/1`` of each day of a
    :class:`spintrack.models.orbit.simulate_nav.NavSimulation`: ``[(date, Tape, truth dict, n_star)]``.

    ``stars``: :func:`star_pulses` (``{}``: Moon pulses only); ``noise_rate``: recorded in the truth
    when the tapes hold star pulses (None: they do not).  ``simulate-nav`` writes these; a test may
    change ``stars`` (another attitude's pulses for one set) before calling it.
    """
    import numpy as np

    from spintrack.filters.io.tape import TAPE_FORMAT, Tape

    out_tapes = []
    for date, epoch in sim.tape_epoch.items():
        n_star = 0
        rows = np.nonzero(sim.date == date)[0]
        keys = sorted(set(int(k) for k in sim.set_key[rows]) | {k for k in stars if k in sim.attitude_true
                                                                  and set_windows(scenario)[k][0] == date})
        local = {k: i + 1 for i, k in enumerate(keys)}
        cols = {"set": [local[int(k)] for k in sim.set_key[rows]], "t": list(sim.t[rows] - 0.5 * sim.width_s[rows]),
                "width": list(sim.width_s[rows]), "source": ["Moon"] * rows.size, "slit": list(sim.slit[rows]),
                "t_true": list(sim.t_true[rows])}
        for k in keys:
            st = stars.get(k)
            if st is None:
                continue
            n_star += int(sum(1 for x in st["source"] if x))
            cols["set"] += [local[k]] * st["t"].size
            cols["t"] += list(st["t"])      # a star's pulse centre is its transit time
            cols["width"] += list(st["width"])
            cols["source"] += st["source"]
            cols["slit"] += list(st["slit"])
            cols["t_true"] += list(st["t_true"])
        order = np.lexsort((np.asarray(cols["t"]), np.asarray(cols["set"])))
        col = {k: [v[i] for i in order] for k, v in cols.items()}
        n = len(order)
        tape = Tape(epoch=epoch, metadata={"format": TAPE_FORMAT, "epoch": epoch, "spacecraft": "ATS-3",
                                           "sensor": "slit-scanner", "scenario": "moon-navigation-1968"},
                    set_id=np.asarray(col["set"], dtype=np.int64), t=np.asarray(col["t"], dtype=float),
                    kind=np.array(["pulse"] * n), width=np.asarray(col["width"], dtype=float),
                    amplitude=np.full(n, np.nan))
        truth = {"format": "spintrack-truth/1", "scenario": "moon-navigation-1968", "epoch": epoch, "frame": "ICRF",
                 "model": "fixed-axis", "seed": int(seed), "moon_sigma_us": sigma_us,
                 "set_attitudes": [{"set": local[k], **sim.attitude_true[k]} for k in keys],
                 "orbit": {"epoch": sim.orbit_epoch_utc, "frame": "GCRS", "time_scale": "TDB",
                           "r_km": sim.truth_state[:3].tolist(), "v_km_s": sim.truth_state[3:].tolist()},
                 "rows": [{"source": src, "slit": int(sl), "t_true": (None if not np.isfinite(tt) else float(tt))}
                          for src, sl, tt in zip(col["source"], col["slit"], col["t_true"])]}
        if noise_rate is not None:
            truth["transit_sigma_us"] = 30.0
            truth["noise_rate_hz"] = noise_rate
        out_tapes.append((date, tape, truth, n_star))
    return out_tapes


def _moon_rows_from_truth(path, tape, tpath, sensor):
    """Moon egress rows of one tape with labels and per-set attitudes from its truth file."""
    import numpy as np

    from spintrack.models.errors import InputError
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    doc = _read_json(tpath)
    if doc.get("format") != "spintrack-truth/1" or not isinstance(doc.get("rows"), list):
        raise InputError(tpath, None, "not a spintrack-truth/1 document with rows")
    if len(doc["rows"]) != len(tape):
        raise InputError(tpath, None, f"truth has {len(doc['rows'])} rows, the tape {len(tape)}")
    atts = {int(a["set"]): a for a in doc.get("set_attitudes", [])}
    rows = []
    for i, row in enumerate(doc["rows"]):
        if row.get("source") != "Moon" or tape.kind[i] != "pulse":
            continue
        sid = int(tape.set_id[i])
        if sid not in atts:
            raise InputError(tpath, None, f"no set_attitudes entry for set {sid}")
        if not np.isfinite(tape.width[i]):
            raise InputError(path, None, f"Moon pulse in row {i + 1} has no width (trailing edge = t + width/2)")
        rows.append((i, int(row["slit"]), sid, [float(atts[sid][k]) for k in ATTITUDE_KEYS]))
    return rows, {"attitude_from": "truth", "labels_from": "truth"}


PROBE_SCENARIO = "probe-navigation-1968"


def refuse_probe_tape(path, tape) -> None:
    """A probe tape (``simulate-nav --scenario probe``: its pulses are the ejected probe's, there is no
    Moon on it) is not read by ``navigate``: say so (exit 2) instead of failing later on identification."""
    from spintrack.models.errors import InputError

    if tape.metadata.get("scenario") == PROBE_SCENARIO:
        raise InputError(path, None, f"a probe tape (scenario {PROBE_SCENARIO}, from simulate-nav --scenario "
                                     f"probe): navigate reads Moon-egress tapes only and does not read probe tapes; "
                                     f"the ejected probe's orbit is solved from the library "
                                     f"(spintrack.filters.navigation.probe_experiment, docs/probe-navigation.md)")


def _check_arguments(args):
    """The options checked before any tape is read or identified; returns the ``--start`` state or None."""
    import numpy as np

    from spintrack.models.timescales import time_from_utc

    if args.truth is not None and len(args.truth) != len(args.tapes):
        raise UsageError(f"--truth: {len(args.truth)} files for {len(args.tapes)} tapes (one per tape)")
    start = None
    if args.start:            # checked before the tapes are read and identified
        try:
            start = np.array([float(v) for v in args.start.split(",")])
        except ValueError:
            raise UsageError("--start needs six numbers x,y,z,vx,vy,vz") from None
        if start.size != 6 or not np.all(np.isfinite(start)):
            raise UsageError("--start needs six finite numbers x,y,z,vx,vy,vz")
    if args.max_iterations < 1:
        raise UsageError("--max-iterations must be at least 1")
    if not 0.0 < args.alpha < 1.0:
        raise UsageError("--alpha must be between 0 and 1")
    if args.epoch:            # checked before the tapes are read and identified
        try:
            time_from_utc(args.epoch)
        except Exception as exc:  # noqa: BLE001
            raise UsageError(f"--epoch: cannot read {args.epoch!r} ({exc})") from None
    return start


def _tape_rows(args, tapes, config, sensor):
    """Each tape's Moon rows (from ``--truth``, or identified with the data sets' accepted attitudes);
    a tape that cannot be used is skipped with a warning. Returns (per_tape, skipped, rejected_sets,
    [(n_tape, path, tape, rows)])."""
    checks = {"axis_apriori_deg": args.axis_apriori_deg, "axis_consensus_deg": args.axis_consensus_deg,
              "alpha": args.alpha}
    per_tape, skipped, rejected_sets, tape_rows = [], [], [], []
    for n_tape, (path, tape) in enumerate(zip(args.tapes, tapes)):
        if args.truth is not None:
            rows, info = _moon_rows_from_truth(path, tape, args.truth[n_tape], sensor)
        else:
            try:
                rows, info = moon_rows_from_tape(path, tape, config, checks)
            except TapeUnusable as exc:
                skipped.append({"tape": path, "reason": str(exc)})
                print(f"navigate: warning: {path}: skipped: {exc}", file=sys.stderr)
                continue
            for e in info["sets"]:
                if e["status"] != "solved":
                    rejected_sets.append({"tape": path, "set": e["set"], "reason": e["reason"]})
                    print(f"navigate: warning: {path}: set {e['set']} not used: {e['reason']}", file=sys.stderr)
        per_tape.append({"tape": path, "n_moon": len(rows), **{k: v for k, v in info.items()
                                                                 if k not in ("attitude_from", "labels_from")}})
        tape_rows.append((n_tape, path, tape, rows))
    return per_tape, skipped, rejected_sets, tape_rows


def _orbit_report(args, sol, obs, row_of, reject_k, rejected_sets, skipped) -> dict:
    """The output's ``report``: rejected sets, skipped tapes, Moon outliers, variance-factor interval and
    warnings (docs/formats.md)."""
    import numpy as np

    warnings = []
    lo, hi = variance_factor_interval(sol.dof, args.alpha)
    if not lo <= sol.variance_factor <= hi:
        warnings.append(f"variance factor {sol.variance_factor:.3g} outside its {1 - args.alpha:g} chi-square "
                        f"interval [{lo:.3g}, {hi:.3g}] for {sol.dof} degrees of freedom: the timing sigma "
                        f"(--sigma-us {args.sigma_us:g}) does not describe the residuals (rms "
                        f"{sol.rms_residual_us:.2f} us), and the reported sigmas are not to be trusted")
    if not sol.converged:
        warnings.append(f"the orbit did NOT converge ({sol.reason}) after {sol.iterations} iterations")
    used = sol.used if sol.used is not None else np.ones(len(obs), dtype=bool)
    outliers = [{"tape": row_of[j][0], "row": row_of[j][1] + 1, "set": row_of[j][2],
                 "slit": int(obs.slit[j]), "residual_us": float(sol.residuals_us[j])} for j in np.flatnonzero(~used)]
    report = {"rejected_sets": rejected_sets, "skipped_tapes": skipped,
              "moon_outliers": {"reject_k": reject_k, "passes": MOON_REJECT_PASSES, "n_rejected": len(outliers),
                                "threshold_us": sol.rejection_threshold_us, "rejected": outliers},
              "variance_factor_interval": [lo, hi], "alpha": args.alpha, "warnings": warnings,
              "checks": {"axis_apriori_deg": args.axis_apriori_deg, "axis_consensus_deg": args.axis_consensus_deg,
                         "chi2_alpha": args.alpha}}
    return report


def cmd_navigate(args) -> int:
    import numpy as np

    from spintrack.filters.io.orbit_solution import egress_residuals, orbit_document
    from spintrack.filters.navigation import differential_correction as N
    from spintrack.models.atomic import write_text
    from spintrack.filters.io.config import load_config
    from spintrack.models.errors import InputError
    from spintrack.filters.io.tape_reader import read_tape
    from spintrack.models.orbit.geostationary import geostationary_state
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.timescales import time_from_utc

    start = _check_arguments(args)
    config = load_config(args.config)
    sensor = SlitScanner(slit_width_arcmin=config.sensor.slit_width_arcmin,
                         field_halfwidth_deg=config.sensor.field_halfwidth_deg,
                         optical_axis_offset_deg=config.sensor.optical_axis_offset_deg)
    tapes = [read_tape(p) for p in args.tapes]
    for path, tape in zip(args.tapes, tapes):
        refuse_probe_tape(path, tape)
    per_tape, skipped, rejected_sets, tape_rows = _tape_rows(args, tapes, config, sensor)
    if not tape_rows:
        raise InputError(args.tapes[0], None, "no tape can be used: " +
                         "; ".join(f"{s_['tape']}: {s_['reason']}" for s_ in skipped))
    epoch_iso = args.epoch or (tape_rows[0][2].epoch[:10] + "T00:00:00Z")
    try:
        epoch = time_from_utc(epoch_iso)
    except Exception as exc:  # noqa: BLE001
        raise UsageError(f"--epoch: cannot read {epoch_iso!r} ({exc})") from None
    cols = {k: [] for k in ("t", "tau", "slit", "att", "zeta", "day", "set", "row", "tape")}
    for n_tape, path, tape, rows in tape_rows:
        t_tape = []
        for i, slit, sid, att in rows:
            t_tape.append(tape.t[i] + 0.5 * tape.width[i])
            cols["slit"].append(slit)
            cols["att"].append(att)
            cols["zeta"].append(sensor.half_width_rad(att[ATTITUDE_KEYS.index("sigma_deg")]))
            cols["day"].append(tape.epoch[:10])
            cols["set"].append(n_tape * 100000 + sid)
            cols["row"].append((path, i, sid))
            cols["tape"].append(n_tape)
        cols["t"].extend(t_tape)
        if t_tape:
            cols["tau"].extend(tdb_seconds_after(epoch, time_from_utc(tape.epoch, np.asarray(t_tape))))
    if len(cols["t"]) < 7:
        raise InputError(tape_rows[0][1], None, f"only {len(cols['t'])} labelled Moon egress transits")
    obs = N.NavObservations(cols["t"], cols["tau"], cols["slit"], np.asarray(cols["att"]), cols["zeta"], cols["day"],
                            cols["set"], args.sigma_us)
    if np.min(obs.tau_s) < 0:
        raise UsageError(f"--epoch {epoch_iso} is after the first transit")
    if start is None:
        start = geostationary_state(epoch, config.spacecraft.longitude_deg)
    reject_k = args.reject_k if args.reject_k and args.reject_k > 0 else None
    sol = N.solve_orbit(obs, start, epoch, estimate_corrections=args.corrections,
                        correction_apriori_us=args.correction_apriori_us, arc_extension=args.arc_extension,
                        reject_k=reject_k, reject_passes=MOON_REJECT_PASSES, max_iterations=args.max_iterations)
    report = _orbit_report(args, sol, obs, cols["row"], reject_k, rejected_sets, skipped)
    warnings, outliers = report["warnings"], report["moon_outliers"]["rejected"]
    source = "truth" if args.truth is not None else None
    extra = {"labels_from": source or "identification", "attitude_from": source or "stars (batch per set)",
             "tapes": list(args.tapes), "a_priori_state": start.tolist(),
             "arc_tdb_s": [0.0, float(np.max(obs.tau_s))]}
    if args.truth is None:
        extra["per_tape"] = per_tape
    extra["report"] = report
    extra["egress_residuals"] = egress_residuals(sol, obs, cols["tape"], [r[1] for r in cols["row"]])
    doc = orbit_document(sol, epoch_iso, extra=extra)
    write_text(args.out, json.dumps(doc, indent=1) + "\n")
    if not args.quiet:
        s = sol.sigma
        if args.truth is None:
            for pt in per_tape:
                n_ok = sum(1 for x in pt["sets"] if x["status"] == "solved")
                print(f"navigate: {pt['tape']}: {pt['identification']}, {n_ok} of {len(pt['sets'])} set attitudes "
                      f"from the stars accepted, {pt['n_moon']} Moon egresses", file=sys.stderr)
        print(f"navigate: {sol.n_used} Moon transits on {len(set(obs.day))} days ({len(outliers)} rejected beyond "
              f"{'-' if reject_k is None else f'{reject_k:g}'} x rms), rms {sol.rms_residual_us:.2f} us, variance "
              f"factor {sol.variance_factor:.3f}, {sol.iterations} iterations, "
              f"{'converged' if sol.converged else 'NOT converged: ' + sol.reason}, {sol.elapsed_s:.1f} s",
              file=sys.stderr)
        print(f"  r = {np.array2string(sol.state[:3], precision=3)} km  sigma {np.array2string(s[:3], precision=3)} km",
              file=sys.stderr)
        print(f"  v = {np.array2string(sol.state[3:6], precision=6)} km/s sigma {np.array2string(s[3:6], precision=6)}",
              file=sys.stderr)
    for w in warnings:
        print(f"navigate: warning: {w}", file=sys.stderr)
    if not sol.converged:
        print(f"navigate: error: the orbit did not converge ({sol.reason}) after {sol.iterations} iterations; "
              f"no output written", file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK


def cmd_simulate_probe(args) -> int:
    """``spintrack simulate-nav --scenario probe``: one tape + truth of the Table 4-IV (or --table 4-V) probe.

    Writes ``probe-<date>.csv`` (spintrack-tape/1: probe pulses, centre =
    transit time, one set per data set) and ``probe-<date>.truth.json``
    (spintrack-truth/1 with row labels ``source: "probe"``, per-set
    attitudes, the orbit at ejection and the ejection direction).  Reads
    ``args.seed``, ``args.out``, ``args.interval``, ``args.quiet`` and, if
    present, ``args.sigma_us`` (default 40 here: the report's probe noise)
    and ``args.table`` ("4-IV" or "4-V").
    """
    import json
    import sys

    import numpy as np

    from spintrack.models.atomic import write_text
    from spintrack.filters.io.tape import TAPE_FORMAT, Tape, format_tape
    from spintrack.models.orbit.simulate_probe import (simulate_probe_navigation, table_4_iv_scenario, table_4_v_scenario)

    sigma = getattr(args, "sigma_us", None)
    sigma = 40.0 if sigma is None or sigma == 5.0 else float(sigma)     # 5.0 is the Moon default of simulate-nav
    common = dict(set_interval_s=float(getattr(args, "interval", 600.0) or 600.0), sigma_us=sigma)
    table = getattr(args, "table", "4-IV") or "4-IV"
    sc = table_4_v_scenario(**common) if table == "4-V" else table_4_iv_scenario(**common)
    sim = simulate_probe_navigation(sc, int(args.seed))
    out = output_folder(args, "out")
    order = np.argsort(sim.t, kind="stable")
    date = sim.ejection_utc[:10]
    tape = Tape(epoch=sim.ejection_utc, metadata={"format": TAPE_FORMAT, "epoch": sim.ejection_utc,
                                                  "spacecraft": "ATS-3", "sensor": "slit-scanner",
                                                  "scenario": "probe-navigation-1968"},
                set_id=sim.set_key[order], t=sim.t[order], kind=np.array(["pulse"] * order.size),
                width=sim.width_s[order], amplitude=np.full(order.size, np.nan))
    truth = {"format": "spintrack-truth/1", "scenario": "probe-navigation-1968", "epoch": sim.ejection_utc,
             "frame": "ICRF", "model": "fixed-axis", "seed": int(args.seed), "probe_sigma_us": sigma,
             "table": table, "set_attitudes": [{"set": k, **v} for k, v in sorted(sim.attitude_true.items())],
             "orbit": {"epoch": sim.ejection_utc, "frame": "GCRS", "time_scale": "TDB", "force": sc.force,
                       "r_km": sim.truth_state[:3].tolist(), "v_km_s": sim.truth_state[3:].tolist()},
             "probe": {"speed_km_s": sim.speed_km_s, "ra_deg": sim.ejection_ra_deg, "dec_deg": sim.ejection_dec_deg,
                       "azimuth_deg": sc.azimuth_deg, "elevation_deg": sc.elevation_deg},
             "rows": [{"source": "probe", "slit": int(sim.slit[i]), "t_true": float(sim.t_true[i]),
                       "distance_km": float(sim.distance_km[i])} for i in order]}
    write_text(out / f"probe-{date}.csv", format_tape(tape))
    write_text(out / f"probe-{date}.truth.json", json.dumps(truth, indent=1) + "\n")
    if not getattr(args, "quiet", False):
        print(f"simulate-nav --scenario probe: {len(sim)} probe transits (Table {table} geometry, {sigma:g} us) "
              f"-> {args.out}/", file=sys.stderr)
    return 0
