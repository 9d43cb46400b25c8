"""The tracker: acquisition, divergence and re-acquisition around the per-pulse filter.

:class:`Tracker` takes tape rows one at a time (:meth:`Tracker.push`). Acquisition buffers a data set, then
identifies it and solves it in batch (:func:`batch_initializer`), starts a
:class:`~spintrack.filters.scanner.filter.Filter` at the set's first pulse and replays the set through it.
Divergence (the windowed NIS outside its bounds, no association for a few spin periods while transits passed,
or far fewer associations than the detection counts predict over :data:`RATE_WINDOW_S`) closes the segment and
re-acquires. :func:`track_tape` runs it over a whole tape; the batched engine
(:mod:`~spintrack.filters.scanner.scan_engine`) uses the same tracker for acquisition and divergence.
docs/sequential.md, "Divergence".
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from spintrack.filters.estimation import batch
from spintrack.filters.scanner.filter import Filter
from spintrack.filters.scanner.results import TrackResult, result_of
from spintrack.filters.scanner.sky import Sky
from spintrack.filters.scanner.state import FilterSettings, Layout, state_from_epoch
from spintrack.models.attitude import FixedAxis

RATE_WINDOW_S = 2.0        # association-rate divergence test window


def _reorder(sol, layout: Layout) -> tuple[dict, np.ndarray]:
    """Batch solution -> (epoch parameters, a-priori covariance over layout.free)."""
    idx = [sol.labels.index(k) for k in layout.free]
    cov = np.asarray(sol.covariance_apriori)[np.ix_(idx, idx)]
    return dict(sol.parameters), cov


def batch_initializer(config, free, labels: Callable | None = None, rotation=None, frame="ICRF",
                      reject_k: float | None = 2.0):
    """``init(tape_rows, rows) -> (params, covariance, info)`` or None: identification
    (:func:`spintrack.filters.identify.pipeline.identify_tape`, or ``labels(rows) -> (sources, slits)``
    for given labels) plus a batch solve (:func:`spintrack.filters.estimation.batch.solve`) of the rows."""
    layout = Layout(free)

    def init(sub_tape, rows):
        from spintrack.filters.identify.starting_values import starting_values

        ident = None
        if labels is not None:
            sources, slits = labels(rows)
        else:
            from spintrack.filters.identify.pipeline import identify_tape

            ident = identify_tape(sub_tape, config)
            if not ident.identified:
                return None, {"status": ident.status}
            sources, slits = ident.source, ident.slit
        obs = batch.observations_from_labels(sub_tape, sources, slits, config, rotation=rotation, frame=frame)
        if len(obs) < 3 * layout.n:
            return None, {"status": f"only {len(obs)} labelled transits"}
        if ident is None:
            if config.apriori is None or config.apriori.spin_axis_ra_deg is None:
                return None, {"status": "labels without identification need [apriori]"}
        start = starting_values(obs, config, FixedAxis, ident, rotation, layout.free)
        sol = batch.solve(obs, start, list(layout.free), sigma_us=config.sensor.transit_sigma_us,
                          reject_k=reject_k)
        if not sol.converged or sol.rank["deficient"]:
            return None, {"status": f"batch solve failed: {sol.termination}; {'; '.join(sol.warnings)}"}
        params, cov = _reorder(sol, layout)
        return (params, cov), {"status": "identified" if ident is not None else "labels", "n_used": sol.n_used,
                               "rms_residual_us": sol.rms_residual_us,
                               "sources": sorted({d["source"] for d in sol.identified}),
                               "counts": {(d["source"], int(d["slit"])): int(d["n"]) for d in sol.identified}}

    return init


@dataclass
class Segment:
    filter: Filter
    start_t: float
    diverged: bool = False
    keep: np.ndarray | None = None


class Tracker:
    """Feed tape rows one at a time (:meth:`push`), then :meth:`finish`.

    Acquisition buffers the rows of a data set until it ends, then runs
    ``initializer`` (identification + batch solve) on them, starts a filter
    at the set's first pulse with the batch covariance times ``inflate`` and
    replays the buffered rows through it. Divergence (windowed NIS, or no
    association for ``starve_scans`` spin periods while transits were
    predicted) closes the segment and re-acquires from the next rows.
    ``initial=(params, cov[, sources[, counts]])`` starts tracking at the first
    row without acquisition (``counts``: detections per (source, slit) of the
    initialisation, the detection prior). ``on_update(Update, Filter)`` is called for each update.
    """

    def __init__(self, epoch: str, config, free: Sequence[str], settings: FilterSettings,
                 initializer: Callable | None = None, initial=None, inflate: float = 100.0, rotation=None,
                 on_update: Callable | None = None, on_event: Callable | None = None):
        from spintrack.models.sensors.slit_scanner import SlitScanner
        from scipy.stats import chi2

        self.epoch = epoch
        self.config = config
        self.layout = Layout(free)
        self.settings = settings
        self.initializer = initializer
        self.initial = initial
        self.inflate = float(inflate)
        self.rotation = rotation
        self.on_update = on_update
        self.on_event = on_event
        s = config.sensor
        self.sensor = SlitScanner(slit_width_arcmin=s.slit_width_arcmin, field_halfwidth_deg=s.field_halfwidth_deg,
                                  optical_axis_offset_deg=s.optical_axis_offset_deg, transit_sigma_us=s.transit_sigma_us)
        self.sky: Sky | None = None
        self.segments: list[Segment] = []
        self.events: list[dict] = []
        self.buffer: list[tuple] = []
        self.first_t: dict = {}
        self.n_rows = self.n_pulses = self.n_sun = 0
        W = settings.divergence_window
        self.nis_hi = float(chi2.ppf(1.0 - settings.divergence_probability / 2, W)) / W
        self.nis_lo = float(chi2.ppf(settings.divergence_probability / 2, W)) / W
        self._replaying = False
        self._rate_checked = -math.inf
        self._rate_since = -math.inf
        self._last_pulse_t = -math.inf

    @property
    def filter(self) -> Filter | None:
        seg = self.segments[-1] if self.segments else None
        return None if seg is None or seg.diverged else seg.filter

    def _event(self, **e):
        self.events.append(e)
        if self.on_event is not None:
            self.on_event(e)

    def push(self, set_id: int, t: float, kind: str, width: float = float("nan"), row: int = -1) -> None:
        self.n_rows += 1
        self.first_t.setdefault(int(set_id), float(t))
        if kind == "pulse":
            self.n_pulses += 1
        elif kind == "sun":
            self.n_sun += 1
        if self.filter is None:
            if self.initial is not None and not self.segments:
                params, cov = self.initial[:2]
                self._start(params, np.asarray(cov), float(t), "a-priori")
            else:
                if self.buffer and self.buffer[-1][0] != int(set_id):
                    self._acquire()
                if self.filter is None:
                    self.buffer.append((int(set_id), float(t), kind, float(width), int(row)))
                    return
        self._track(int(set_id), float(t), kind, int(row), float(width))

    def finish(self) -> None:
        if self.filter is None and self.buffer:
            self._acquire()
        f = self.filter
        if f is not None:
            up = f.flush()
            if up is not None:
                self._updated(up, f, up.t)

    @property
    def n_noise(self) -> int:
        """Pulses that updated no state (noise, untracked sources, rows of failed acquisitions)."""
        return self.n_pulses - sum(len(s.filter.updates) for s in self.segments)

    # ------------------------------------------------------------------
    def _start(self, params, cov, t0, how, sources=None, counts=None):
        if self.sky is None:
            self.sky = Sky(self.epoch, self.config, FixedAxis.spin_axis(params), self.rotation)
        st = state_from_epoch(self.layout, params, cov * self.inflate, t0)
        if sources is None and self.initial is not None and len(self.initial) > 2:
            sources = self.initial[2]
        if counts is None and self.initial is not None and len(self.initial) > 3:
            counts = self.initial[3]
        # tracked sources: those the initialisation identified (as SCAT tracks its identified stars) and the
        # planets; without a list, every catalog source in the band
        keep = (np.arange(len(self.sky.names)) if not sources else
                np.array([i for i, nm in enumerate(self.sky.names) if nm in set(sources)], dtype=int))
        self.segments.append(Segment(Filter(self.layout, st, self.settings, [self.sky.names[i] for i in keep]), t0))
        self.segments[-1].keep = keep
        if counts:
            # detection prior per (source, slit): how often the initialisation saw it (SCAT's regular stars)
            f = self.segments[-1].filter
            top = max(counts.values())
            for i, nm in enumerate(f.names):
                for j in range(3):
                    f.log_prior[i, j] = math.log((counts.get((nm, j + 1), 0) + 0.5) / (top + 1.0))
            f.detections_per_scan = float(np.sum(np.exp(f.log_prior)))
        self._event(event="start", t=t0, how=how)

    def _acquire(self):
        from spintrack.filters.io.tape import Tape

        rows = self.buffer
        self.buffer = []
        if not rows:
            return
        sub = Tape(epoch=self.epoch, metadata={"format": "spintrack-tape/1", "epoch": self.epoch},
                   set_id=[r[0] for r in rows], t=[r[1] for r in rows], kind=[r[2] for r in rows],
                   width=[r[3] for r in rows], amplitude=np.full(len(rows), np.nan))
        result, info = self.initializer(sub, np.array([r[4] for r in rows])) if self.initializer else (None, {
            "status": "no initializer"})
        if result is None:
            self._event(event="acquisition failed", t=rows[0][1], set=rows[0][0], reason=info.get("status", "?"))
            return
        params, cov = result
        self._start(params, cov, rows[0][1], f"identification + batch of set {rows[0][0]} ({info.get('status')})",
                    info.get("sources"), info.get("counts"))
        for r in rows:
            if self.filter is None:      # diverged again while replaying: keep the rest for the next acquisition
                self.buffer.append(r)
                continue
            self._track(r[0], r[1], r[2], r[4], r[3])

    def _directions(self, set_id, t):
        f = self.filter
        sdot = f.spin_rate_deg_s
        return self.sky.directions(set_id, self.first_t.get(set_id, t) + 12.5 * 360.0 / sdot)[self.segments[-1].keep]

    def _track(self, set_id, t, kind, row, width=float("nan")):
        if kind != "pulse":
            return
        f = self.filter
        if not f.table_ok(t, set_id):
            f.ensure_table(t, set_id, self._directions(set_id, t), self.sensor)
        up = f.step(t, row, set_id, width)
        if t - self._last_pulse_t > 0.5:          # a gap in the data: the rate window restarts
            self._rate_since = t
        self._last_pulse_t = t
        if t - self._rate_checked >= 1.0:
            self._rate_checked = t
            self._check_association_rate(t)
            if self.filter is None:
                return
        if up is None:
            self._check_starvation(t)
            return
        self._updated(up, f, t)

    def _check_association_rate(self, t):
        """Divergence when the associations over the last ``RATE_WINDOW_S`` fall below a quarter of
        those expected from the initialisation's detection counts: a lost filter keeps associating
        clutter (at 300 noise pulses/s some pulse is in some gate most of the time, and the clutter
        test makes those look consistent), so starvation and the NIS window alone do not see it."""
        f = self.filter
        if (f is None or f.detections_per_scan is None or t - self.segments[-1].start_t < 2 * RATE_WINDOW_S
                or t - self._rate_since < RATE_WINDOW_S):
            return
        expected = f.detections_per_scan * f.spin_rate_deg_s / 360.0 * RATE_WINDOW_S
        if expected < 20:
            return
        n = 0
        for u in reversed(f.updates):
            if u.t < t - RATE_WINDOW_S:
                break
            n += 1
        if n < 0.25 * expected:
            self._diverge(t, f"{n} associations over {RATE_WINDOW_S:.0f} s where {expected:.0f} were expected")

    def _updated(self, up, f, t):
        if self.on_update is not None:
            self.on_update(up, f)
        W = self.settings.divergence_window
        if len(f.updates) >= W and len(f.updates) % 10 == 0:
            m = float(np.mean([u.nis for u in f.updates[-W:]]))
            if not (self.nis_lo <= m <= self.nis_hi):
                self._diverge(t, f"windowed NIS {m:.2f} outside [{self.nis_lo:.2f}, {self.nis_hi:.2f}] over {W} updates")

    def _check_starvation(self, t):
        f = self.filter
        last = f.updates[-1].t if f.updates else self.segments[-1].start_t
        period = 360.0 / f.spin_rate_deg_s
        if t - last < self.settings.starve_scans * period:
            return
        tab = f.table
        passed = int(np.sum((tab.t_pred > last) & (tab.t_pred < t)))
        if passed >= 10:
            self._diverge(t, f"no association for {t - last:.2f} s while {passed} transits were predicted")

    def _diverge(self, t, reason):
        seg = self.segments[-1]
        seg.diverged = True
        self._event(event="divergence", t=float(t), reason=reason, updates=len(seg.filter.updates))
        self.buffer = []


def track_tape(tape, config, free: Sequence[str], settings: FilterSettings | None = None, initializer=None,
               initial=None, inflate: float = 100.0, smooth: bool = False, rotation=None,
               on_update=None) -> TrackResult:
    """Run a tracker over a whole :class:`spintrack.filters.io.tape.Tape` (rows in order)."""
    settings = settings or FilterSettings(sigma_us=config.sensor.transit_sigma_us)
    if initializer is None and initial is None:
        initializer = batch_initializer(config, free, rotation=rotation, frame=config.frame)
    tr = Tracker(tape.epoch, config, free, settings, initializer=initializer, initial=initial, inflate=inflate,
                 rotation=rotation, on_update=on_update)
    kinds = tape.kind.tolist()
    for i, (sid, t, kind, w) in enumerate(zip(tape.set_id.tolist(), tape.t.tolist(), kinds, tape.width.tolist())):
        tr.push(sid, t, kind, w, i)
    tr.finish()
    return result_of(tr, smooth)
