"""The star scanner's tracking engine: the sequential EKF and UKF over a tape or a live stream.

:class:`ScanTracker` takes rows as they arrive and tracks each data set when it ends: acquisition (identification
and a batch solve, :func:`~spintrack.filters.scanner.tracker.batch_initializer`); the tracked sources' directions
(:func:`~spintrack.filters.scanner.sky.set_directions`); the candidate transits
(:mod:`~spintrack.filters.scanner.candidates`); association rounds on a
:class:`~spintrack.filters.scanner.set_pass.SetPass` (every pulse decided under its prior -- gate, window, score with
the detection prior and the pulse width, clutter and rare-source tests, the best pulse of a transit's gate -- and
the Kalman recursion over the associations in one jitted scan) until at most :data:`ONE_PASS_SETTLED` of the
decisions change, with the exact fixed point of the one-pulse-at-a-time rules (:meth:`ScanTracker._fixed_point`) when they do
not settle; the divergence tests vectorised over the set, and re-acquisition after a divergence. The outputs land in
a :class:`~spintrack.filters.scanner.filter.Filter` (:mod:`~spintrack.filters.scanner.records`). A tape file
(:func:`track_tape`) and the same rows from a stream give bit-identical results. docs/sequential.md, "The tracking
engine", has the derivation and docs/performance.md the time budget.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from spintrack.filters.scanner.blends import without_blends
from spintrack.filters.scanner.candidates import set_candidates
from spintrack.filters.scanner.kalman_kernel import PriorCov
from spintrack.filters.scanner.measurement import PARAM_ORDER, linearise, parameter_vector
from spintrack.filters.scanner.records import commit, history_from_parts, scan_column
from spintrack.filters.scanner.results import TrackResult, result_of
from spintrack.filters.scanner.set_pass import SetPass
from spintrack.filters.scanner.sky import set_directions
from spintrack.filters.scanner.state import FilterSettings
from spintrack.filters.scanner.tracker import RATE_WINDOW_S, Tracker, batch_initializer

MAX_ITERATIONS = 8        # fixed-point iterations per data set (associations and linearisation)
ONE_PASS_ROUNDS = 4       # association rounds under the actual priors before the exact fixed point takes over
ONE_PASS_SETTLED = 0.002  # a set is settled when at most this fraction of its decisions still change


class ScanTracker:
    """The star scanner's tracking engine: rows in as they arrive, a data set processed when it ends.

    :meth:`push` (one row) and :meth:`push_rows` (arrays of rows) buffer the rows of the current data set; a row of
    another set (or :meth:`finish`) ends it, and the set is tracked as a whole: acquisition by identification +
    batch solve when no filter runs (``initializer``, or ``initial=(params, cov[, sources[, counts]])`` at the
    first row), candidate transits, association rounds and the Kalman recursion, divergence tests; after a
    divergence the rest of the set is acquired again. Nothing depends on how the rows were handed in (the sky
    directions come from a fixed grid, each set's from its own time), so a tape pushed row by row from a stream
    and the same tape pushed whole give bit-identical results. ``on_update(update, state)`` is called for each
    update with the posterior :class:`~spintrack.filters.scanner.state.State` at the update's time, when its set
    has been processed. :meth:`finish` returns the :class:`~spintrack.filters.scanner.results.TrackResult`."""

    def __init__(self, epoch: str, config, free: Sequence[str], settings: FilterSettings | None = None,
                 initializer=None, initial=None, inflate: float = 100.0, rotation=None, on_update=None,
                 on_event=None):
        settings = settings or FilterSettings(sigma_us=config.sensor.transit_sigma_us)
        if initializer is None and initial is None:
            initializer = batch_initializer(config, free, rotation=rotation, frame=config.frame)
        self.tr = Tracker(epoch, config, free, settings, initializer=initializer, initial=initial, inflate=inflate,
                          rotation=rotation, on_event=on_event)
        self.epoch = epoch
        self.on_update = on_update
        self.initial = initial
        self.reach_guess = None             # the last set's largest candidate reach (SetPass)
        self._dirs: dict = {}               # per set, for the current segment's tracked sources
        self._nodes: dict = {}              # the sky grid's nodes for them
        self._set = None                    # the buffered set: its id and rows
        self._rows: list = []
        self._done = False

    # ------------------------------------------------------------------ input
    def push(self, set_id: int, t: float, kind: str, width: float = float("nan"), row: int = -1) -> None:
        """One tape row (rows in time order within a set)."""
        set_id = int(set_id)
        if self._set is not None and set_id != self._set:
            self._end_set()
        self._set = set_id
        self._rows.append((float(t), kind, float(width), int(row)))
        self._count(set_id, float(t), kind)

    def push_rows(self, set_id, t, kind, width, rows=None) -> None:
        """Rows as arrays (a whole tape, or what a stream has delivered): the same as :meth:`push` row by row."""
        set_id = np.asarray(set_id, dtype=np.int64)
        t = np.asarray(t, dtype=float)
        kind = np.asarray(kind)
        width = np.asarray(width, dtype=float)
        rows = np.arange(t.size) if rows is None else np.asarray(rows, dtype=np.int64)
        if t.size == 0:
            return
        brk = np.flatnonzero(np.diff(set_id) != 0) + 1
        for a, b in zip(np.concatenate([[0], brk]).tolist(), np.concatenate([brk, [t.size]]).tolist()):
            sid = int(set_id[a])
            if self._set is not None and sid != self._set:
                self._end_set()
            self._set = sid
            self._rows.extend(zip(t[a:b].tolist(), kind[a:b].tolist(), width[a:b].tolist(), rows[a:b].tolist()))
            tr = self.tr
            k = kind[a:b]
            tr.n_rows += b - a
            tr.n_pulses += int(np.count_nonzero(k == "pulse"))
            tr.n_sun += int(np.count_nonzero(k == "sun"))
            tr.first_t.setdefault(sid, float(t[a]))

    def _count(self, set_id, t, kind):
        tr = self.tr
        tr.n_rows += 1
        tr.n_pulses += kind == "pulse"
        tr.n_sun += kind == "sun"
        tr.first_t.setdefault(set_id, t)

    def finish(self, smooth: bool = False) -> TrackResult:
        """Track the last set and return the result (``smooth``: with the RTS smoother over the pass)."""
        if not self._done:
            self._end_set()
            for seg in self.tr.segments:
                seg.filter._history_builder = history_from_parts   # converted when the history is first read
            self._done = True
        return result_of(self.tr, smooth)

    # ------------------------------------------------------------------ one data set
    def _end_set(self) -> None:
        rows, set_id = self._rows, self._set
        self._rows, self._set = [], None
        if not rows:
            return
        self._load(rows, set_id, count=True)
        tr = self.tr
        t = self.t
        pos, n = 0, t.size
        while pos < n:
            if tr.filter is None:
                if self.initial is not None and not tr.segments:
                    tr._start(self.initial[0], np.asarray(self.initial[1]), float(t[pos]), "a-priori")
                    self._new_segment()
                elif not self.acquire(pos, n):
                    return
            cut = self.track(pos, n)
            pos = n if cut is None else cut + 1

    def _load(self, rows: list, set_id: int, count: bool = False) -> None:
        """The set's buffered rows as the arrays :meth:`track` and :meth:`acquire` read, without the rows isolated in
        time (``count``: the set has ended, they are counted, :meth:`Tracker.isolated`)."""
        t, kind, width, row = (np.array(c) for c in zip(*rows))
        far = self.tr.isolated(set_id, t.astype(float), kind, row, count)   # outliers: left out
        if far.any():
            t, kind, width, row = t[~far], kind[~far], width[~far], row[~far]
        self.t, self.kind, self.width, self.row = t.astype(float), kind, width.astype(float), row.astype(np.int64)
        self.is_pulse = kind == "pulse"
        self.set_id = int(set_id)

    def _new_segment(self) -> None:
        self._dirs, self._nodes = {}, {}

    def acquire(self, a: int, b: int) -> bool:
        """The tracker's acquisition on the set's rows ``[a, b)`` (identification + batch)."""
        from spintrack.filters.io.tape import Tape

        tr = self.tr
        if b <= a:
            return False
        sl = slice(a, b)
        sub = Tape(epoch=self.epoch, metadata={"format": "spintrack-tape/1", "epoch": self.epoch},
                   set_id=[self.set_id] * (b - a), t=self.t[sl].tolist(), kind=self.kind[sl].tolist(),
                   width=self.width[sl].tolist(), amplitude=np.full(b - a, np.nan))
        result, info = (tr.initializer(sub, self.row[sl]) if tr.initializer else (None, {"status": "no initializer"}))
        if result is None:
            tr._event(event="acquisition failed", t=float(self.t[a]), set=self.set_id, reason=info.get("status", "?"))
            return False
        params, cov = result
        tr._start(params, cov, float(self.t[a]), f"identification + batch of set {self.set_id} ({info.get('status')})",
                  info.get("sources"), info.get("counts"))
        self._new_segment()
        return True

    def directions(self, set_id: int) -> np.ndarray:
        """The tracked sources' directions at the set's nominal time (its first row plus half of 25 scans at the
        spin rate of the estimate when the set starts)."""
        if set_id not in self._dirs:
            f = self.tr.filter
            t_mid = self.tr.first_t[set_id] + 12.5 * 360.0 / f.spin_rate_deg_s
            self._dirs.update(set_directions(self.tr.sky, self.tr.segments[-1].keep, {set_id: t_mid}, self._nodes))
        return self._dirs[set_id]

    def provisional(self) -> list:
        """The updates of the data set still arriving, tracked as far as its rows go, nothing committed:
        ``[(Update, State)]`` (``Update.k`` is -1), for a live view between a pulse and the end of its set. The
        set's final updates (on_update, the result) come when it ends and do not depend on these calls; a set
        that is being acquired (no filter yet), or has no pulse, gives none."""
        from spintrack.filters.scanner.filter import Update

        f = self.tr.filter
        if f is None or not self._rows:
            return []
        self._load(self._rows, self._set)
        guess = self.reach_guess
        got = self.track(0, self.t.size, commit=False)
        self.reach_guess = guess
        if got is None:
            return []
        out, t_ref, src, slit = got
        names = f.names
        ups = []
        for i in range(out["t"].size):
            c = int(out["cid"][i])
            y, S = float(out["y"][i]), float(out["S"][i])
            up = Update(t=float(out["t"][i]), row=int(out["row"][i]), set_id=self.set_id, source=names[int(src[c])],
                        slit=int(slit[c]), innovation_s=y, S_s2=S, nis=y * y / S, k=-1,
                        nis_limit=float(out["nis_limit"][i]))
            ups.append((up, f._state_at(up.t, np.asarray(out["x_post"][i]), np.asarray(out["P_post"][i]), t_ref,
                                        f.tail)))
        return ups

    # ------------------------------------------------------------------
    def track(self, a: int, b: int, commit: bool = True):
        """Track rows ``[a, b)`` (one data set's run); returns the row of a divergence or None. ``commit=False``
        (:meth:`provisional`): the set's updates ``(out, t_ref, src, slit)`` without divergence tests, and
        nothing of the engine's state changed but for what the committed run would change the same way (the set's
        reference time and directions)."""
        tr = self.tr
        f = tr.filter
        L = f.layout
        idx = np.flatnonzero(self.is_pulse[a:b]) + a
        if idx.size == 0:
            return None
        tp_all = self.t[idx]
        N = idx.size
        set_id = self.set_id
        if f._t_first is None:
            f._t_first = float(tp_all[0])
        f._rereference(float(tp_all[0]))
        t_ref = f.t_ref
        lin = f._lin_state()
        p = lin.params(L)
        dirs = self.directions(set_id)
        tpred, src, slit, cand = set_candidates(tr.sensor, p, lin.chain, dirs, t_ref, tp_all, f.log_prior,
                                                self.width[idx])
        f.n_refresh += commit
        free_cols = tuple(PARAM_ORDER.index(k) for k in L.free)
        if f.settings.blend_test:       # blended pulses: neither updates nor clutter (blends.py)
            idx, tp_all, cand = without_blends(self, f, p, lin.chain, t_ref, idx, tp_all, cand, free_cols, commit)
            if idx.size == 0:
                return None
            N = idx.size
        parts, win_all, first_clutter_all, ncl, wstat, wnoise = self._set_passes(
            f, tp_all, cand, dirs, parameter_vector(p, lin.chain), t_ref, free_cols, tpred.size)
        cat = lambda k: parts[0][k] if len(parts) == 1 else np.concatenate([q_[k] for q_ in parts])  # noqa: E731
        idx_w = cat("idx")
        kbw = cat("kb")
        out = {"t": tp_all[idx_w], "row": self.row[idx[idx_w]], "cid": cand["cid"][idx_w, kbw], "y": cat("y"), "S": cat("S"),
               "nis_limit": cat("nis_limit"), "x_prior": cat("x_prior"), "P_prior": cat("P_prior"),
               "x_post": cat("x_post"), "P_post": cat("P_post")}
        if not commit:
            return out, t_ref, src, slit
        step_of = idx_w                                  # the pulse of each update
        cut, reason = self._divergence(f, step_of, out, tp_all, tpred, N)
        keep = np.arange(idx_w.size) if cut is None else np.flatnonzero(step_of <= cut)
        self._commit(f, out if cut is None else {k: v[keep] for k, v in out.items()}, set_id, t_ref, src, slit, tpred)
        if cut is None:
            f._wstat[...] = wstat
            f._wnoise[...] = wnoise
            f._n_clutter = int(round(ncl))
            return None
        # diverged: the width models and the clutter count from the pulses up to the cut only
        last = cut + 1
        kept = idx_w[keep]
        lw = np.log(np.where(cand["width"] > 0, cand["width"], np.nan))
        if getattr(f.settings, "width_test", False):
            _merge_widths(f._wstat.reshape(-1, 3), cand["group"][kept, kbw[keep]], lw[kept])
            fc = np.flatnonzero(first_clutter_all[:last])
            _merge_widths(f._wnoise[None, :], np.zeros(fc.size, dtype=np.int64), lw[fc])
        f._n_clutter += int(np.sum(~win_all[:last]))
        tr._diverge(float(tp_all[min(cut, N - 1)]), reason)
        return int(idx[min(cut, N - 1)])

    def _set_passes(self, f, tp_all, cand, dirs, qfix, t_ref, free_cols, n_c):
        """The associations and filter output of one set's pulses ``tp_all`` (candidates ``cand``,
        :func:`~spintrack.filters.scanner.candidates.set_candidates`) from the filter's state: :meth:`_one_pass` on a
        :class:`~spintrack.filters.scanner.set_pass.SetPass` over the whole set. When it does not settle (a diffuse
        prior: every decision moves the state), the prefix whose decisions no longer change is exact (a pulse's
        prior depends only on the pulses before it): it is kept and the set restarts from there. Returns
        ``(parts, win, first_clutter, ncl, wstat, wnoise)``: the filter output of each pass (``idx`` and
        ``kb``, the pulse and candidate of each update, as of the whole set), the winners and the pulses whose
        first association found nothing, the clutter count and the width models after the set."""
        N = tp_all.size
        ukf = f.settings.kind == "ukf"
        group = cand["group"]
        per_source = {"src_dirs": dirs}                      # not per pulse: passed whole to every SetPass
        x, P, t_last, ncl = f.xr.copy(), f.Pr.copy(), float(f.t), float(f._n_clutter)
        wstat, wnoise = f._wstat.copy(), f._wnoise.copy()
        parts = []
        first_clutter_all = np.zeros(N, dtype=bool)
        win_all = np.zeros(N, dtype=bool)
        s0 = 0
        while s0 < N:
            rng = slice(s0, N)
            sub = {k: v[rng] for k, v in cand.items()}
            if n_c:
                sub.update(per_source)
            sp = SetPass(f, x, P, t_last, tp_all[rng], sub, qfix, t_ref, free_cols, linearise, wstat, wnoise,
                         reach_guess=self.reach_guess)
            self.reach_guess = sp.reach_max
            res, win, kb, first_clutter, settled, p_stable = self._one_pass(sp, ncl, ukf, n_c, group[rng])
            n_sub = N - s0
            if settled:
                end = n_sub
            else:
                # keep the stable prefix, less the gates still open at its end (2 ms)
                end = int(np.searchsorted(sp.t, sp.t[min(p_stable, n_sub - 1)] - 2e-3, side="left"))
                end = max(end, 1)
                self.restarts = getattr(self, "restarts", 0) + 1
            keep_w = res["idx"] < end
            all_w = bool(keep_w.all())
            part = {k: (v[keep_w] if not all_w and isinstance(v, np.ndarray) and v.shape[:1] == res["idx"].shape else v)
                    for k, v in res.items()}
            part["idx"] = part["idx"] + s0
            part["kb"] = kb[res["idx"][keep_w]]
            parts.append(part)
            win_all[s0:s0 + end] = win[:end]
            first_clutter_all[s0:s0 + end] = first_clutter[:end]
            ncl += float(np.sum(~win[:end]))
            if sp.lw is not None:
                kw = res["idx"][keep_w]
                _merge_widths(wstat.reshape(-1, 3), group[rng][kw, kb[kw]], sp.lw[kw])
                fc = np.flatnonzero(first_clutter[:end])
                _merge_widths(wnoise[None, :], np.zeros(fc.size, dtype=np.int64), sp.lw[fc])
            if keep_w.any():
                x, P, t_last = part["x_post"][-1], part["P_post"][-1], float(sp.t[res["idx"][keep_w][-1]])
            s0 += end
        return parts, win_all, first_clutter_all, ncl, wstat, wnoise

    def _one_pass(self, sp: SetPass, ncl0: float, ukf: bool, n_c: int, group: np.ndarray):
        """Associations of a whole set from few passes, then a check (docs/sequential.md, the tracking engine's
        step 4). First every pulse is associated under the prediction from the set's first state
        (:func:`_first_round`); the Kalman recursion over those associations gives each pulse's actual prior,
        under which every association is decided again (:meth:`SetPass.decide`: window, gate, score, clutter and
        rare-source tests; one pulse per transit, the best score); changed decisions are adopted and the
        recursion re-run, until at most :data:`ONE_PASS_SETTLED` of the pulses still change. Then an update whose
        decision does not hold under its final prior is dropped and the recursion re-run without it (until none
        fails), so no pulse that fails the gate, the window or the clutter test under its actual prior updates
        the state. When the decisions keep changing after :data:`ONE_PASS_ROUNDS` rounds (a diffuse prior:
        acquisition) the set falls back to the exact fixed point (:meth:`_fixed_point`). Same returns as
        :meth:`_fixed_point`."""
        N = sp.N
        ar = np.arange(N)
        valid, kb, cb, sb, lim, wl = _first_round(sp, ncl0)
        first_clutter = ~valid
        win = sp.winners(valid, cb, sb)
        drop = np.zeros(N, dtype=bool)
        ukf_priors = None
        settled = False
        # after the first round a pulse's decision can change only if an input of it changed: its prior (the
        # updates before it), clutter count, width ratio or linearisation. Each round re-runs the recursion
        # from the first update that differs from the previous round's and decides again from the first pulse
        # with a changed input; before it both are the previous round's (EKF: the UKF's rows follow every prior)
        prev_res = prev_in = prev_dec = prev_ncl = prev_wl = wl_in = None
        stale_first = N
        for it in range(ONE_PASS_ROUNDS + 8):
            w = win & ~drop
            start = 0
            if prev_in is not None and not ukf:
                start = min(_first((w != prev_in[0]) | (w & (kb != prev_in[1])), N), stale_first)
            res = sp.filter(w, kb, ukf_priors, prev_res, start)
            prev_res, prev_in = res, (w, kb)
            if ukf_priors is not None and not np.all(res["ok"]):
                drop[res["idx"][~res["ok"]]] = True            # UKF NIS past the gate: no update
                w = win & ~drop
                res = sp.filter(w, kb, ukf_priors)
            xp, Pp = sp.priors(res)
            stale = sp.relinearise_moved(xp)
            stale_first = int(stale[0]) if stale.size else N
            if ukf:
                ukf_priors = (xp, Pp)
            ncl_before = ncl0 + np.concatenate([[0], np.cumsum(~w)[:-1]])
            if not settled:
                # the width models with the set's associations before each pulse (after settling, the few
                # changed associations leave them as they are)
                W = res["idx"]
                sp.win_group = group[W, kb[W]]
                ws = 0 if wl_in is None else _first((w != wl_in[0]) | (w & (kb != wl_in[1])) |
                                                    (first_clutter != wl_in[2]), N)
                wl = sp.width_ratio(ar, W, first_clutter, ws, None if wl_in is None else wl)
                wl_in = (w, kb, first_clutter)
            ds = 0
            if prev_dec is not None and not ukf:
                ds = _decide_start(min(start, stale_first), ncl_before, prev_ncl, wl, prev_wl, sp.pr)
            dec = sp.decide(xp, Pp, ncl_before, None, ar, wl, ds, prev_dec)
            prev_dec, prev_ncl, prev_wl = dec, ncl_before, wl
            v2, kb2, cb2, sb2, _, _, lim2 = dec
            if not settled:
                first_clutter = ~v2
                win2 = sp.winners(v2, cb2, sb2)
                changed = int(np.sum(np.where(win2, cb2, -1) != np.where(w, cb, -1)))
                win, kb, cb, lim = win2, kb2, cb2, lim2
                drop[:] = False
                if it == 0 and ukf:
                    continue                              # the UKF's rows need each pulse's prior first
                if changed <= ONE_PASS_SETTLED * N and not stale.size:
                    settled = True
                    if changed == 0:
                        break
                elif it + 1 >= ONE_PASS_ROUNDS:
                    self.fallbacks = getattr(self, "fallbacks", 0) + 1
                    return self._fixed_point(sp, ncl0, ukf, n_c, group)
                continue
            # settled: drop the updates whose decision fails under their final prior
            fail = w & ~(v2 & (kb2 == kb))
            lim = np.where(w, lim2, lim)
            if not fail.any() and not stale.size:
                break
            drop |= fail
        _label(res, cb, group, kb, lim)
        self.dropped = getattr(self, "dropped", 0) + int(np.sum(win & ~w))
        sp.with_priors(res)
        return res, w, kb, first_clutter | (win & ~w), True, N

    @staticmethod
    def _fixed_point(sp: SetPass, ncl0: float, ukf: bool, n_c: int, group: np.ndarray):
        """Iterate associations and filter to the fixed point of the one-pulse-at-a-time rules. Returns ``(res, win, kb,
        first_clutter, settled, p_stable)``: the filter output, winners, their candidate, the pulses whose
        first association found nothing, whether it settled within :data:`MAX_ITERATIONS`, and otherwise
        the first pulse whose decision still changed in the last iteration."""
        f = sp.f
        N = sp.N
        ncl_before = _clutter_guess(sp, ncl0)
        W = np.zeros(0, dtype=np.int64)
        res = sp.filter(np.zeros(N, dtype=bool), np.zeros(N, dtype=np.int64))
        res["cid"] = np.zeros(0, dtype=np.int64)
        res["group"] = np.zeros(0, dtype=np.int64)
        res["nis_limit"] = np.zeros(0)
        deadline = np.zeros(0)
        prev = None
        prev_dec = None
        reject = np.zeros(N, dtype=bool)
        ukf_priors = None
        stale = np.zeros(0, dtype=np.int64)
        first_clutter = np.zeros(N, dtype=bool)
        settled = False
        p_stable = 0
        for it in range(MAX_ITERATIONS):
            valid_, kb, cb, sb, yb, Sb, lim, first_clutter = sp.associate(W, res, deadline, ncl_before, n_c,
                                                                          first_clutter)
            win = sp.winners(valid_ & ~reject, cb, sb)
            dec = np.where(win, cb, -1)
            key = (win.tobytes(), kb[win].tobytes())
            if key == prev and not stale.size and (not ukf or it > 2):
                settled = True
                break
            if prev_dec is not None:
                p_stable = _first(dec != prev_dec, N)
            prev_dec = dec
            res = sp.filter(win, kb, ukf_priors)
            if ukf_priors is not None and not np.all(res["ok"]):
                reject[res["idx"][~res["ok"]]] = True       # UKF NIS past the gate: no update, clutter
                win &= ~reject
                res = sp.filter(win, kb, ukf_priors)
            W = _label(res, cb, group, kb, lim)
            deadline = sp.t[W] - yb[W] + np.sqrt(f.gate * Sb[W])
            xp, Pp = sp.priors(res)
            if ukf:
                ukf_priors = (xp, Pp)
            ncl_before = ncl0 + np.concatenate([[0], np.cumsum(~win)[:-1]])
            stale = sp.relinearise_moved(xp)
            prev = key
        sp.with_priors(res)
        return res, win, kb, first_clutter, settled, p_stable

    def _commit(self, f, out, set_id, t_ref, src, slit, tpred):
        """The updates into the filter (:func:`~spintrack.filters.scanner.records.commit`), then ``on_update`` with
        each update's posterior state at its time."""
        m = commit(f, out, set_id, t_ref, src, slit, tpred)
        if m and self.on_update is not None:
            for u, t, x, P in zip(f.updates[-m:], out["t"].tolist(), out["x_post"], out["P_post"]):
                self.on_update(u, f._state_at(t, np.asarray(x), np.asarray(P), t_ref, f.tail))

    def _divergence(self, f, step_of, out, tp_all, tpred, N):
        """The first pulse (step) at which the tracker's divergence tests fire, or (None, None)."""
        tr = self.tr
        s = f.settings
        W = s.divergence_window
        first = []
        # the time the pulses last resumed after a gap in the data (> 0.5 s without a pulse), at each pulse
        prev_t = np.concatenate([[tr._last_pulse_t], tp_all[:-1]])
        resumed = np.maximum.accumulate(np.where(tp_all - prev_t > 0.5, tp_all, -np.inf))
        # windowed NIS, every 10 updates once W are in
        n0 = len(f.updates)
        nis = out["y"] ** 2 / out["S"]
        if step_of.size:
            allnis = np.concatenate([scan_column(f, "nis")[-W:], nis]) if n0 else nis
            off = min(n0, W)
            counts = n0 + np.arange(1, step_of.size + 1)
            cs = np.concatenate([[0.0], np.cumsum(allnis)])
            sel = np.flatnonzero((counts >= W) & (counts % 10 == 0))
            e = off + sel + 1
            ms = (cs[e] - cs[e - W]) / W
            bad = np.flatnonzero(~((tr.nis_lo <= ms) & (ms <= tr.nis_hi)))
            if bad.size:
                j, m = sel[bad[0]], float(ms[bad[0]])
                first.append((int(step_of[j]), f"windowed NIS {m:.2f} outside [{tr.nis_lo:.2f}, "
                                               f"{tr.nis_hi:.2f}] over {W} updates"))
        # starvation: steps without an update
        period = 360.0 / f.spin_rate_deg_s
        last0 = float(scan_column(f, "t")[-1]) if len(f.updates) else tr.segments[-1].start_t
        done = np.zeros(N, dtype=bool)
        done[step_of] = True
        upd_t = np.full(N, -np.inf)
        upd_t[step_of] = out["t"]
        last = np.maximum.accumulate(np.maximum(upd_t, last0))
        cand = np.flatnonzero(~done & (tp_all - last >= s.starve_scans * period))
        if cand.size:
            # the transits predicted since the last update while pulses were arriving: not those of a gap in the
            # data (> 0.5 s without a pulse, the rate check's rule; the tracker's transit table starts anew after
            # one), which no filter could have seen
            since = np.maximum(last[cand], resumed[cand] - 0.01)
            passed = np.searchsorted(tpred, tp_all[cand]) - np.searchsorted(tpred, since, side="right")
            hit = np.flatnonzero(passed >= 10)
            if hit.size:
                i = int(cand[hit[0]])
                first.append((i, f"no association for {tp_all[i] - last[i]:.2f} s while {int(passed[hit[0]])} "
                                 f"transits were predicted"))
        # association rate (needs the initialisation's detection counts)
        if f.detections_per_scan is not None:
            expected = f.detections_per_scan * f.spin_rate_deg_s / 360.0 * RATE_WINDOW_S
            if expected >= 20:
                all_t = np.concatenate([scan_column(f, "t"), out["t"]])
                # the updates are in time order (sets in order, pulses in order within a set); sort if not
                order_t = all_t if np.all(all_t[1:] >= all_t[:-1]) else np.sort(all_t)
                start_t = tr.segments[-1].start_t
                # the tracker's checks (once a second, after a gap of > 0.5 s the window restarts), vectorised
                since = np.maximum(resumed, tr._rate_since)
                # the pulses at which the tracker checks: the first at least 1 s after the last check
                nxt = _first_at_least(tp_all, tp_all, 1.0)
                i = int(_first_at_least(tp_all, np.array([tr._rate_checked]), 1.0)[0])
                at = []
                while i < N:
                    at.append(i)
                    i = int(nxt[i])
                at = np.array(at, dtype=np.int64)
                checked = tr._rate_checked
                fired = None
                if at.size:
                    tc = tp_all[at]
                    W_r = RATE_WINDOW_S
                    n_upd = n0 + np.searchsorted(step_of, at, side="right")
                    n_win = n_upd - np.minimum(np.searchsorted(order_t, tc - W_r, side="left"), n_upd)
                    fire = ~((tc - start_t < 2 * W_r) | (tc - since[at] < W_r)) & (n_win < 0.25 * expected)
                    j = int(np.argmax(fire)) if fire.any() else at.size - 1
                    checked = float(tc[j])
                    if fire.any():
                        fired = int(at[j])
                        first.append((fired, f"{int(n_win[j])} associations over {W_r:.0f} s where "
                                              f"{expected:.0f} were expected"))
                end = N - 1 if fired is None else fired
                tr._last_pulse_t, tr._rate_since, tr._rate_checked = float(tp_all[end]), float(since[end]), checked
        if not first:
            return None, None
        return min(first)


def _first(mask: np.ndarray, default: int) -> int:
    """The index of the first true entry of ``mask``, or ``default``."""
    nz = np.flatnonzero(mask)
    return int(nz[0]) if nz.size else default


def _clutter_guess(sp: SetPass, ncl0: float) -> np.ndarray:
    """A first guess of the clutter count before each pulse of a set: ``ncl0`` plus the rate measured so far
    (30 per second before any), refined by the rounds."""
    f = sp.f
    rate0 = f.clutter_rate_hz(float(sp.t[0])) if f._t_first is not None else 30.0
    return ncl0 + rate0 * (sp.t - sp.t[0])


def _first_round(sp: SetPass, ncl0: float):
    """The decisions of every pulse of a set under the prediction from the set's first state (its covariance
    propagated by ``Q dt``; after acquisition the state moves by much less than the gate within a set), with the
    width models of the filter and no transit used before: ``(valid, kb, cid, score, nis_limit, width_ratio)``."""
    N = sp.N
    ar = np.arange(N)
    wl = sp.width_ratio(ar, np.zeros(0, dtype=np.int64), np.zeros(N, dtype=bool))
    P_first = PriorCov(sp.P0[None], np.zeros(N, dtype=np.int64), np.abs(sp.t - sp.t_last), sp.qdiag)
    valid, kb, cb, sb, _, _, lim = sp.decide(np.broadcast_to(sp.x0, (N, sp.n)), P_first, _clutter_guess(sp, ncl0),
                                             None, ar, wl)
    return valid, kb, cb, sb, lim, wl


def _decide_start(start: int, ncl_before, prev_ncl, wl, prev_wl, pair_row) -> int:
    """The first pulse whose decision must be taken again in this round: at most ``start`` (the first changed
    update or re-linearised pulse), at most the first changed clutter count, at most the pulse of the first
    changed width ratio (``wl`` per valid pair, ``pair_row`` the pulse of each pair)."""
    ds = min(start, _first(ncl_before != prev_ncl, start))
    if wl is not prev_wl:
        j = _first(wl != prev_wl, -1)
        if j >= 0:
            ds = min(ds, int(pair_row[j]))
    return ds


def _label(res: dict, cid: np.ndarray, group: np.ndarray, kb: np.ndarray, nis_limit: np.ndarray) -> np.ndarray:
    """Each update of a filter output ``res`` labelled with its transit ``cid``, (source, slit) ``group`` and
    acceptance region ``nis_limit`` (per pulse, for the candidates ``kb``); returns the updated pulses."""
    W = res["idx"]
    res["cid"] = cid[W]
    res["group"] = group[W, kb[W]]
    res["nis_limit"] = nis_limit[W]
    return W


def _first_at_least(t: np.ndarray, after: np.ndarray, gap: float) -> np.ndarray:
    """For each time of ``after``, the index of the first of the sorted times ``t`` with ``t - after >= gap``
    (``t.size`` if none), decided on the difference as the tracker does (not on ``after + gap``)."""
    k = np.searchsorted(t, after + gap, side="left")
    n = t.size
    while True:                                   # rounding: a - b >= gap and a < b + gap can disagree
        back = (k > 0) & (t[np.maximum(k - 1, 0)] - after >= gap)
        fwd = (k < n) & (t[np.minimum(k, n - 1)] - after < gap)
        if not (back.any() or fwd.any()):
            return k
        k = k - back + fwd


def _merge_widths(stats: np.ndarray, groups: np.ndarray, log_widths: np.ndarray) -> None:
    """Add log widths to Welford statistics ``(n, mean, M2)`` per group in place (Chan's merge,
    vectorised over the groups)."""
    ok = np.isfinite(log_widths)
    groups, x = groups[ok], log_widths[ok]
    if groups.size == 0:
        return
    G = stats.shape[0]
    n_b = np.bincount(groups, minlength=G).astype(float)
    s1 = np.bincount(groups, weights=x, minlength=G)
    has = n_b > 0
    m_b = np.where(has, s1 / np.where(has, n_b, 1.0), 0.0)
    M_b = np.bincount(groups, weights=(x - m_b[groups]) ** 2, minlength=G)
    n_a, m_a, M_a = stats[:, 0], stats[:, 1], stats[:, 2]
    n = n_a + n_b
    d = m_b - m_a
    nn = np.where(has, n, 1.0)
    new = np.stack([n, m_a + d * n_b / nn, M_a + M_b + d * d * n_a * n_b / nn], axis=1)
    stats[has] = new[has]


def track_tape(tape, config, free: Sequence[str], settings: FilterSettings | None = None, initializer=None,
               initial=None, inflate: float = 100.0, smooth: bool = False, rotation=None, on_update=None,
               on_event=None) -> TrackResult:
    """Track a whole :class:`~spintrack.filters.io.tape.Tape` (:class:`ScanTracker`, the rows pushed at once)."""
    engine = ScanTracker(tape.epoch, config, free, settings, initializer=initializer, initial=initial,
                         inflate=inflate, rotation=rotation, on_update=on_update, on_event=on_event)
    engine.push_rows(tape.set_id, tape.t, tape.kind, tape.width)
    return engine.finish(smooth)
