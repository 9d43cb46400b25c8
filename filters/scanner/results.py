"""What a tracking run returns: the epoch estimate, the updates, the history, the RTS smoother.

:func:`result_of` turns a tracker's last good segment into a :class:`TrackResult`: the filter's final state
referred back to the tape epoch (formats.md section 4, ``s0_deg`` in [0, 360)), its updates and events, and the
per-update history of priors and posteriors (:class:`LazyHistory`, converted when first read); with ``smooth``
the Rauch-Tung-Striebel smoother (:func:`rts_smooth`, the Taylor transition of
:func:`~spintrack.filters.scanner.state.transition`) gives the smoothed estimate at the first update.
:func:`truth_state_errors` compares the history with a simulation truth.
"""
from __future__ import annotations

import collections.abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

import numpy as np

from spintrack.filters.estimation.kalman import rts_recursion, wrap180
from spintrack.filters.scanner.state import CHAIN, Layout, ProcessNoise, State, epoch_estimate, taylor_shift, transition

if TYPE_CHECKING:
    from spintrack.filters.scanner.filter import Filter


class LazyHistory(collections.abc.Mapping):
    """A filter's :attr:`Filter.history`, converted when first read (a live pass, or a ``track`` run without
    ``--smooth``, never reads it): a read-only mapping with the same keys and values."""

    def __init__(self, f: "Filter"):
        self._f = f
        self._h = None

    def _data(self) -> dict:
        if self._h is None:
            self._h = self._f.history
        return self._h

    def __getitem__(self, key):
        return self._data()[key]

    def __iter__(self):
        return iter(self._data())

    def __len__(self):
        return len(self._data())


@dataclass
class TrackResult:
    layout: Layout
    kind: str
    parameters: dict                 # final filter estimate referred to the epoch
    covariance: np.ndarray
    updates: list
    history: dict
    events: list
    n_pulses: int
    n_rows: int
    n_noise: int
    n_refresh: int
    fixed: dict
    smoothed_parameters: dict | None = None
    smoothed_covariance: np.ndarray | None = None
    smoothed: dict | None = None
    filter: Filter | None = None
    n_isolated: int = 0                  # rows isolated in time, left out (Tracker.isolated)
    blend_rows: tuple = ()               # tape rows of the blended pulses left out (filters/scanner/blends.py)

    @property
    def n_blends(self) -> int:
        return len(self.blend_rows)

    def sigma(self, smoothed=False) -> dict:
        P = self.smoothed_covariance if smoothed else self.covariance
        return {k: float(math.sqrt(max(P[i, i], 0.0))) for i, k in enumerate(self.layout.free)}


def rts_smooth(layout: Layout, history: dict, noise: ProcessNoise) -> dict:
    """Rauch-Tung-Striebel fixed-interval smoother over a filter's history (:func:`rts_recursion`
    with the Taylor transition of :func:`transition`). Returns ``{"t", "x", "P"}`` (azimuth terms
    about each time)."""
    t = np.asarray(history["t"])
    out = rts_recursion(lambda k: transition(layout, t[k + 1] - t[k]), history["x_prior"], history["P_prior"],
                        history["x_post"], history["P_post"], layout.i_s)
    return {"t": t, **out}


def smoothed_state(layout: Layout, smoothed: dict, history: dict, k: int, fixed: dict) -> State:
    x = smoothed["x"][k]
    chain = np.asarray(history["chain"][k]).copy()
    chain[:layout.nc] = x[layout.i_chain]
    return State(t=float(smoothed["t"][k]), x=x, P=smoothed["P"][k], fixed=fixed, chain=chain)


def result_of(tracker, smooth: bool = False) -> TrackResult:
    """The :class:`TrackResult` of a :class:`~spintrack.filters.scanner.tracker.Tracker` (either engine's): its last
    segment that did not diverge, with the RTS smoothed estimate at the first update if ``smooth``."""
    good = [s for s in tracker.segments if not s.diverged]
    if not good:
        why = "; ".join(f"{e['event']} at t={e['t']:.2f}: {e.get('reason', '')}" for e in tracker.events)
        raise RuntimeError("tracking never acquired: " + (why or ("no pulses" if tracker.n_pulses == 0 else
                                                                  "no data set was tracked")))
    f = good[-1].filter
    params, cov = epoch_estimate(tracker.layout, f.state)
    res = TrackResult(layout=tracker.layout, kind=f.settings.kind, parameters=params, covariance=cov,
                      updates=f.updates, history=LazyHistory(f), events=tracker.events, n_pulses=tracker.n_pulses,
                      n_rows=tracker.n_rows, n_noise=tracker.n_noise, n_refresh=f.n_refresh, fixed=f.state.fixed,
                      filter=f, n_isolated=tracker.n_isolated,
                      blend_rows=tuple(sorted(tracker.blend_rows)))
    if smooth and len(f.history["t"]) > 1:
        sm = rts_smooth(tracker.layout, f.history, f.settings.process)
        k = 1   # the first update (index 0 is the initial prior)
        st = smoothed_state(tracker.layout, sm, f.history, k, f.state.fixed)
        res.smoothed_parameters, res.smoothed_covariance = epoch_estimate(tracker.layout, st)
        res.smoothed = sm
    return res


def truth_state_errors(result: TrackResult, truth: Mapping, smoothed=False) -> tuple[np.ndarray, np.ndarray]:
    """(errors (K, n), covariances (K, n, n)) of the posterior (or smoothed) states against a
    fixed-axis truth (epoch parameters), azimuth terms compared about each update time."""
    L = result.layout
    h = result.history
    xs = result.smoothed["x"] if smoothed else h["x_post"]
    Ps = result.smoothed["P"] if smoothed else h["P_post"]
    chain0 = np.array([float(truth.get(k, 0.0)) for k in CHAIN])
    errs, covs = [], []
    for k in range(1, len(h["t"])):
        ref = np.array([float(truth[kk]) for kk in L.free])
        if L.nc:
            ref[L.i_chain] = (taylor_shift(4, h["t"][k]) @ chain0)[:L.nc]
        e = xs[k] - ref
        if L.i_s is not None:
            e[L.i_s] = wrap180(e[L.i_s])
        errs.append(e)
        covs.append(Ps[k])
    return np.array(errs), np.array(covs)
