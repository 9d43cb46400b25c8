"""The tape: every SCAT step in order, and the :class:`Identification` it returns.

:func:`identify_tape` splits the tape into data sets, finds the period (PERIOD), analyses and
identifies each set (:mod:`~spintrack.filters.identify.link`), and labels each identified set
(:mod:`~spintrack.filters.identify.likelihood`, or the fold windows of
:mod:`~spintrack.filters.identify.labelling`). Without ``per_set`` the data sets share one spin
axis: sets that failed on their own (or disagree) are identified again with the consensus axis by
a one-dimensional vote on the azimuth origin.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spintrack.filters.identify.attitude_fit import params_from_set_frame
from spintrack.filters.identify.geometry import Geometry, spacing_table
from spintrack.filters.identify.labelling import label_set
from spintrack.filters.identify.likelihood import label_set_likelihood, observer_velocity_km_s
from spintrack.filters.identify.link import SetData, analyse_set, identify_set, identify_set_with_axis
from spintrack.filters.identify.period import estimate_period
from spintrack.filters.identify.pool import bright_catalog, build_pool, pair_table
from spintrack.models.errors import InputError
from spintrack.filters.io.tape import isolated_rows
from spintrack.models.frames import axis_to_ra_dec

MAXWD_S = 1000e-6          # maximum width of a star pulse (Table 3-II)


@dataclass
class Identification:
    """Per-row labels of a tape and what identification found.

    ``source[i]`` is ``"HIP n"``, a planet name or ``"Moon"``, or None (noise,
    sun pulses, earth edges); ``slit[i]`` 1..3 or 0. ``status`` is
    ``"identified"``, ``"partial"`` (some sets failed) or
    ``"not identified: <why>"``; ``reason`` says why in words.
    """

    source: list
    slit: np.ndarray
    period_s: float | None
    attitude: dict
    sets: list = field(default_factory=list)
    conflicts: list = field(default_factory=list)
    status: str = "not identified"
    reason: str = ""
    isolated: list = field(default_factory=list)   # rows isolated in time (left out, unlabelled)

    @property
    def identified(self) -> bool:
        return self.status in ("identified", "partial")

    def stars(self) -> list[str]:
        """Distinct catalog stars labelled."""
        return sorted({s for s in self.source if s and s.startswith("HIP ")})

    def n_labelled(self) -> int:
        return int(sum(1 for s in self.source if s))


def _moon_for_sets(epoch, mids, config):
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    times = time_from_utc(epoch, np.asarray(mids, dtype=float))
    pos, vel = eph.spacecraft_geostationary(times, config.spacecraft.longitude_deg, config.spacecraft.latitude_deg)
    unit, dist = eph.apparent_body("moon", times, pos, vel)
    return np.atleast_2d(unit), np.atleast_1d(eph.moon_apparent_radius_deg(dist))


def identify_tape(tape, config, per_set=False, refine=True) -> Identification:
    """Label every row of ``tape`` (a :class:`spintrack.filters.io.tape.Tape`) with its
    source and slit, from the pulses alone (config: slit nominals, period
    bounds, magnitude limit and optional a-priori axis).

    With ``per_set`` each data set is identified on its own (as SCAT did);
    otherwise sets that fail alone are identified with the axis the others
    agree on. Never a guess: a set that cannot be identified uniquely keeps
    no labels and its status says why.

    With ``refine`` (default) each identified set is labelled by
    :func:`~spintrack.filters.identify.likelihood.label_set_likelihood`
    (batch refinement, GENTIME, posterior gate); otherwise, or if its
    refinement fails, by the fold windows of
    :func:`~spintrack.filters.identify.labelling.label_set`.

    Rows isolated in time, far from the rest of their data set
    (:func:`~spintrack.filters.io.tape.isolated_rows`), are outliers: left
    out of every step, unlabelled, and listed in ``Identification.isolated``.
    """
    n_rows = len(tape)
    source = [None] * n_rows
    slit = np.zeros(n_rows, dtype=np.int64)
    geometry = Geometry.from_config(config)
    if not spacing_table(geometry)[2].any():
        # each key is inside its range (spintrack.filters.io.ranges), but not the combination
        raise InputError(config.path, None, "[sensor] sigma_deg, gamma_deg, epsilon_deg, optical_axis_offset_deg and "
                                            "field_halfwidth_deg put no co-latitude between 35 and 88 deg in the field "
                                            "of all three slits at once: no star can be identified")
    isolated = isolated_rows(tape.set_id, tape.t)
    ident = _identify_sets(tape, config, per_set, refine, geometry, _data_sets(tape, ~isolated), source, slit)
    ident.isolated = np.flatnonzero(isolated).tolist()
    return ident


def _identify_sets(tape, config, per_set, refine, geometry, sets, source, slit) -> Identification:
    """:func:`identify_tape` on the data sets ``sets`` (:func:`_data_sets`)."""
    if not sets:
        return _not_identified(source, slit, "the tape holds no star-scanner pulses")
    s = config.search
    period0, nbin = estimate_period([sd.t[sd.star_mask] for sd in sets], s.period_min_s, s.period_max_s)
    if period0 is None or nbin < 5:
        return _not_identified(source, slit, f"no spin period between {s.period_min_s} and {s.period_max_s} s "
                                             f"({nbin} pulse-time differences in the best bin)")
    for sd in sets:
        analyse_set(sd, period0, geometry)
    mids = [(sd.set_id, 0.5 * (sd.t[0] + sd.t[-1])) for sd in sets]
    pool = build_pool(tape.epoch, mids, config)
    pairs = pair_table(bright_catalog(float(config.search.magnitude_limit)).hip, pool.directions[:pool.n_stars],
                       _decade(tape.epoch))
    apriori = _apriori_axis(config)
    for sd in sets:
        identify_set(sd, pool, pairs, geometry, apriori)
    if not per_set:
        _identify_with_common_axis(sets, pool, geometry, apriori)
    moon_units, moon_radii = _moon_for_sets(tape.epoch, [m for _, m in mids], config)
    velocities = observer_velocity_km_s(tape.epoch, [m for _, m in mids], config)
    conflicts = []
    set_reports = []
    for k, sd in enumerate(sets):
        rep = {"set": sd.set_id, "status": sd.status, "period_s": float(sd.period), "n_pulses": int(sd.t.size),
               "n_peaks": len(sd.peaks), "n_triplets": len(sd.triplets), "peak_threshold": int(sd.threshold)}
        if sd.match is not None:
            moon = (moon_units[k], float(moon_radii[k]))
            conflicts += _label_set_rows(sd, pool, geometry, moon, velocities[k], refine, source, slit, rep)
        set_reports.append(rep)
    return _summary(sets, set_reports, source, slit, conflicts)


def _not_identified(source, slit, why):
    return Identification(source, slit, None, {}, [], [], f"not identified: {why}", why)


def _data_sets(tape, keep=True):
    """The star-scanner pulses of each data set (pulses wider than MAXWD kept, outside ``star_mask``), of the
    rows ``keep`` (a mask: the rows isolated in time left out)."""
    is_pulse = (np.asarray(tape.kind) == "pulse") & keep
    set_ids = np.asarray(tape.set_id)
    t_all = np.asarray(tape.t, dtype=float)
    w_all = np.asarray(tape.width, dtype=float)
    sets = []
    for sid in np.unique(set_ids[is_pulse]):
        rows = np.nonzero(is_pulse & (set_ids == sid))[0]
        if rows.size == 0:
            continue
        t = t_all[rows]
        w = w_all[rows]
        star = ~(w > MAXWD_S)
        sets.append(SetData(int(sid), rows, t, w, star, float(t[0])))
    return sets


def _apriori_axis(config):
    """The configured a-priori spin axis (unit vector), or None."""
    if config.apriori is not None and config.apriori.spin_axis_ra_deg is not None:
        from spintrack.models.frames import ra_dec_to_axis

        return ra_dec_to_axis(config.apriori.spin_axis_ra_deg, config.apriori.spin_axis_dec_deg)
    return None


COMMON_AXIS_DEG = 0.5       # sets whose axes are within this of the reference agree with it
APRIORI_REFERENCE_DEG = 3.0  # a reference set's axis is within this of the a-priori axis, when one is given


def _reference_set(ok, apriori=None):
    """The identified set whose axis the others are measured against: among the sets within
    APRIORI_REFERENCE_DEG of the a-priori axis (all of them if none is, or without an a-priori), the one
    whose axis the most sets share (within COMMON_AXIS_DEG), then the one with the most sources.  One
    set identified alone at a wrong attitude with many sources must not become the tape's axis and
    force its correct neighbours to it (issue 15)."""
    cands = ok
    if apriori is not None:
        near = [sd for sd in ok if _axis_sep_deg(sd.match.Q[2], apriori) <= APRIORI_REFERENCE_DEG]
        cands = near or ok

    def votes(sd):
        return sum(1 for o in ok if _axis_sep_deg(o.match.Q[2], sd.match.Q[2]) <= COMMON_AXIS_DEG)

    return max(cands, key=lambda sd: (votes(sd), sd.match.n_sources, sd.match.n_matched))


def _identify_with_common_axis(sets, pool, geometry, apriori=None):
    """Sets that failed alone, or whose axis is more than 0.5 deg from the reference
    set's (:func:`_reference_set`), identified again with the reference set's axis
    (:func:`~spintrack.filters.identify.link.identify_set_with_axis`)."""
    ok = [sd for sd in sets if sd.match is not None]
    if not ok:
        return
    ref = _reference_set(ok, apriori)
    axis = ref.match.Q[2]
    for sd in sets:
        if sd.match is not None and _axis_sep_deg(sd.match.Q[2], axis) <= 0.5:
            continue
        before = sd.status if sd.match is None else f"disagreed with the common axis by " \
            f"{_axis_sep_deg(sd.match.Q[2], axis):.2f} deg"
        sd.match = None
        identify_set_with_axis(sd, ref.match.Q, ref.match.sigma_deg, ref.match.epsilon_deg, pool, geometry)
        if sd.match is None:
            sd.status = f"{sd.status} (alone: {before.replace('not identified: ', '')})"


def _label_set_rows(sd, pool, geometry, moon, velocity_km_s, refine, source, slit, rep):
    """Label one identified set's rows of ``source``/``slit`` (by likelihood
    with ``refine``, else or on failure by fold windows), complete its report
    ``rep`` (method, attitude, labels) and return its transit-time conflicts."""
    out = label_set_likelihood(sd, pool, geometry, velocity_km_s, moon) if refine else None
    if out is None:
        lab_src, lab_slit, conf, _ = label_set(sd, pool, geometry, moon)
        info = {}
    else:
        lab_src, lab_slit, conf, info = out
    for r, si, sl in zip(sd.rows, lab_src, lab_slit):
        if si >= 0:
            source[r] = pool.names[si]
            slit[r] = sl
        elif si == -2:
            source[r] = "Moon"
            slit[r] = sl
    params = params_from_set_frame(sd.match.Q, sd.t_ref, sd.rate, sd.match.sigma_deg, geometry.gamma_deg,
                                   sd.match.epsilon_deg)
    if info:
        from spintrack.models.attitude import FixedAxis

        params = dict(info["params"])
        ra, dec = axis_to_ra_dec(np.asarray(FixedAxis.spin_axis(params), dtype=float))
        params["ra_deg"], params["dec_deg"] = float(ra), float(dec)
        rep.update(labelling="likelihood", rms_fit_us=float(info["solution"].rms_residual_us),
                   sigma_fit_us=float(info["sigma_s"] * 1e6), noise_rate_hz=float(info["noise_rate_hz"]))
    else:
        rep.update(labelling="fold windows")
    labelled = [pool.names[i] for i in set(lab_src[lab_src >= 0].tolist())]
    rep.update(method=sd.method, attitude=params, rms_fold_us=float(sd.match.rms_s * 1e6),
               n_sources_confirmed=int(sd.match.n_sources),
               sources=sorted(labelled), n_labelled=int(np.sum(lab_src != -1)))
    return conf


def _summary(sets, set_reports, source, slit, conflicts) -> Identification:
    """The tape's result: the best set's attitude, the median period, the status and why."""
    ok = [sd for sd in sets if sd.match is not None]
    if not ok:
        why = "; ".join(f"set {sd.set_id}: {sd.status.replace('not identified: ', '')}" for sd in sets[:4])
        ident = _not_identified(source, slit, why)
        ident.period_s = float(np.median([sd.period for sd in sets]))
        ident.sets = set_reports
        return ident
    best = max(ok, key=lambda sd: (sd.match.n_sources, sd.match.n_matched))
    attitude = next(r["attitude"] for r in set_reports if r["set"] == best.set_id)
    status = "identified" if len(ok) == len(sets) else "partial"
    reason = (f"{len(ok)} of {len(sets)} data sets identified" +
              ("" if status == "identified" else "; " + "; ".join(
                  f"set {sd.set_id}: {sd.status.replace('not identified: ', '')}" for sd in sets if sd.match is None)))
    return Identification(source, slit, float(np.median([sd.period for sd in ok])), attitude, set_reports,
                          conflicts, status, reason)


def _axis_sep_deg(a, b):
    from spintrack.models.frames import angular_separation_deg      # atan2 form: any length, exact near 0

    return float(angular_separation_deg(a, b))


def _decade(epoch: str) -> int:
    return int(epoch[:4]) // 10 * 10
