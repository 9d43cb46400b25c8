"""Segments of tracking: acquisition's start, divergence's end, and what a pass counted.

:class:`Tracker` is the bookkeeping of a pass for the tracking engine (:mod:`~spintrack.filters.scanner.scan_engine`):
the sky of the pass (:class:`~spintrack.filters.scanner.sky.Sky`), the segments of tracking (each a
:class:`~spintrack.filters.scanner.filter.Filter` started by an acquisition, closed by a divergence), the events,
the row counts and the divergence tests' bounds and running state. :func:`batch_initializer` is the acquisition:
identification and a batch solve of a data set. docs/sequential.md, "Divergence".
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from spintrack.filters.estimation import batch, observations
from spintrack.filters.io.tape import isolated_rows
from spintrack.filters.scanner.filter import Filter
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
        obs = observations.observations_from_labels(sub_tape, sources, slits, config, rotation=rotation, frame=frame)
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
    """A pass's segments, events and counts (module docstring). ``initial=(params, cov[, sources[, counts]])``
    starts tracking without acquisition (``counts``: detections per (source, slit) of the initialisation, the
    detection prior); else ``initializer(tape, rows) -> ((params, cov) | None, info)`` acquires."""

    def __init__(self, epoch: str, config, free: Sequence[str], settings: FilterSettings,
                 initializer: Callable | None = None, initial=None, inflate: float = 100.0, rotation=None,
                 on_event: Callable | None = None):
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
        self.on_event = on_event
        s = config.sensor
        self.sensor = SlitScanner(slit_width_arcmin=s.slit_width_arcmin, field_halfwidth_deg=s.field_halfwidth_deg,
                                  optical_axis_offset_deg=s.optical_axis_offset_deg, transit_sigma_us=s.transit_sigma_us)
        self.sky: Sky | None = None
        self.segments: list[Segment] = []
        self.events: list[dict] = []
        self.first_t: dict = {}
        self.n_rows = self.n_pulses = self.n_sun = 0
        self.n_isolated = 0                 # rows isolated in time, left out (:meth:`isolated`)
        self.blend_rows: set = set()        # tape rows of the pulses at a predicted blend, not used (blends.py)
        W = settings.divergence_window
        self.nis_hi = float(chi2.ppf(1.0 - settings.divergence_probability / 2, W)) / W
        self.nis_lo = float(chi2.ppf(settings.divergence_probability / 2, W)) / W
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

    def isolated(self, set_id: int, t: np.ndarray, kind: np.ndarray, row: np.ndarray, count: bool) -> np.ndarray:
        """The rows of a data set (times ``t``) isolated in time, far from the rest of it
        (:func:`~spintrack.filters.io.tape.isolated_rows`): outliers, not data. With ``count`` (the set has ended)
        they are taken off the row counts, counted in ``n_isolated`` and recorded as an ``outlier`` event."""
        far = isolated_rows(np.zeros(t.size, dtype=np.int64), t)
        if count and far.any():
            k = kind[far]
            self.n_rows -= int(far.sum())
            self.n_pulses -= int(np.count_nonzero(k == "pulse"))
            self.n_sun -= int(np.count_nonzero(k == "sun"))
            self.n_isolated += int(far.sum())
            self.first_t[set_id] = float(t[~far][0])
            self._event(event="outlier", t=float(t[far][0]), set=int(set_id),
                        reason=f"{int(far.sum())} row(s) of set {set_id} isolated in time left out (data row "
                               f"{', '.join(str(int(r) + 1) for r in row[far][:5])})")
        return far

    @property
    def n_noise(self) -> int:
        """Pulses that updated no state (noise, untracked sources, rows of failed acquisitions), blends apart."""
        return self.n_pulses - sum(len(s.filter.updates) for s in self.segments) - len(self.blend_rows)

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

    def _diverge(self, t, reason):
        seg = self.segments[-1]
        seg.diverged = True
        self._event(event="divergence", t=float(t), reason=reason, updates=len(seg.filter.updates))
