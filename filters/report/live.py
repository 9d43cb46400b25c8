"""A live view of a pass (issue 18): what a controller watches during ``spintrack track --live``.

:class:`LiveView` is fed by the same ``on_update(up, state, provisional=False)`` callback as ``--stream`` (and the
engine's ``on_event``), so there is one engine and no second filter. Each call only records (a reference to the
state, running sums, counters: O(1)); the numbers are worked out when the view is drawn (:meth:`LiveView.snapshot`),
by :class:`Display` from a thread of its own at most :data:`REFRESH_HZ` times a second -- a rich ``Live`` panel on
standard error when it is a terminal, else plain lines at most one per :data:`PLAIN_EVERY_S` of wall time and one
final line. The view shows:

* the filter's estimate referred to the tape epoch (:func:`~spintrack.filters.scanner.state.epoch_estimate`, as
  the solution's ``filter_parameters``) with its 1-sigma, in the report's units: angles in deg with sigmas in
  arcsec, the spin rate in deg/s (sigma arcsec/s), its derivatives in deg/s^n (sigma arcsec/s^n); the azimuth's
  sigma also as transit time, sigma(s0) / sdot in µs;
* the windowed NIS of the current segment: means over consecutive windows of :data:`NIS_WINDOW` updates (those
  of the solution's consistency block, :func:`~spintrack.filters.estimation.consistency.nis_summary`) as a
  sparkline against their chi-square 95 % bounds
  (:func:`~spintrack.filters.estimation.consistency.mean_bounds95`), and the running mean of the window filling;
* the counts: updates used (the current segment's, the solution's ``n_used``), noise (pulses that updated no
  state, ``n_noise``), rejected input rows (isolated in time plus standard input's dropped lines), blends (pulses at a predicted blend of
  two sources on one slit, left out: :mod:`~spintrack.filters.scanner.blends`);
* divergences and re-acquisitions, the last events;
* the latency from a pulse's arrival (its row read) to its update: final updates come when their data set ends,
  provisional ones (a set still arriving) when the input pauses.
"""
from __future__ import annotations

import collections
import math
import sys
import threading
import time

import numpy as np

REFRESH_HZ = 4.0        # rich Live redraws per second (at most 10)
PLAIN_EVERY_S = 1.0     # plain lines (standard error not a terminal): at most one per this many seconds
NIS_WINDOW = 100        # updates per NIS window: the consistency block's window
SPARK_WINDOWS = 40      # window means in the sparkline
ARCSEC = 3600.0
SPARK = "▁▂▃▄▅▆▇█"

# key -> (value unit, value format, sigma unit, sigma scale, sigma format): the report's units
UNITS = {
    "sdot_deg_s": ("deg/s", "{:.8f}", "arcsec/s", ARCSEC, "{:.4f}"),
    "sddot_deg_s2": ("deg/s²", "{:.4e}", "arcsec/s²", ARCSEC, "{:.5f}"),
    "sdddot_deg_s3": ("deg/s³", "{:.4e}", "arcsec/s³", ARCSEC, "{:.6f}"),
}
ANGLE = ("deg", "{:.6f}", "arcsec", ARCSEC, "{:.3f}")


def units(key: str) -> tuple:
    """(value unit, value format, sigma unit, sigma scale, sigma format) of a parameter in the view."""
    return UNITS.get(key, ANGLE)


def shown(key: str, value: float, sigma: float | None) -> tuple:
    """(value, sigma) of a parameter (deg, deg/s^n) in the view's units: the value as it is, the sigma in arcsec
    (arcsec/s^n)."""
    scale = units(key)[3]
    return float(value), None if sigma is None else float(sigma) * scale


def formatted(key: str, value: float, sigma: float | None) -> tuple:
    """(value text, sigma text) as the view shows them, units apart."""
    vu, vf, su, sc, sf = units(key)
    v, s = shown(key, value, sigma)
    return vf.format(v), ("-" if s is None else sf.format(s))


def sparkline(values, lo: float, hi: float) -> str:
    """One character per value on a scale from 0 to twice the upper bound (the bounds' band in the middle)."""
    top = 2.0 * hi if hi and hi > 0 else 2.0
    out = []
    for v in values:
        k = int(min(max(v / top, 0.0), 1.0) * (len(SPARK) - 1) + 0.5)
        out.append(SPARK[k])
    return "".join(out)


class LiveView:
    """The view's state, fed by :meth:`update` (the ``--stream`` callback's arguments), :meth:`event` (the engine's
    events) and :meth:`set_counts` (the engine's pulse and row counts); :meth:`snapshot` works out what is shown,
    :meth:`render` is the rich renderable and :meth:`plain_line` the one-line text. Thread-safe: the feeding calls
    and the drawing (another thread) take a lock only to record or copy."""

    def __init__(self, layout, title: str = "spintrack track", window: int = NIS_WINDOW, clock=time.perf_counter):
        from spintrack.filters.estimation.consistency import mean_bounds95

        self.layout = layout
        self.title = title
        self.window = int(window)
        self.bounds95 = mean_bounds95(self.window, 1)
        self.clock = clock
        self._lock = threading.Lock()
        self.started = clock()
        self._arrival: list = []          # row -> wall time its row was read
        self.state = None                 # the latest state shown (final or provisional) and its update
        self.last = None
        self.provisional = False
        self.final_state = None           # the latest final update's state
        self.n_used = 0                   # final updates of the current segment
        self.n_updates = 0                # final updates of every segment
        self.n_provisional = 0
        self.n_pulses = 0
        self.n_isolated = 0
        self.n_blends = 0
        self.n_dropped = 0
        self.divergences = 0
        self.reacquisitions = 0
        self._starts = 0
        self.status = "waiting for pulses"
        self.events = collections.deque(maxlen=4)
        self.windows: list = []           # NIS window means of the current segment
        self._acc = 0.0
        self._acc_n = 0
        self._innov = collections.deque(maxlen=self.window)
        self.latency_final = None
        self.latency_provisional = None
        self._lat = collections.deque(maxlen=self.window)
        self.version = 0                  # bumped by every feeding call: whether anything changed

    # ------------------------------------------------------------------ feeding (the filter's thread)
    def arrived(self, row: int, now: float | None = None) -> None:
        """Row ``row`` (0-based, in order) has been read now."""
        now = self.clock() if now is None else now
        with self._lock:
            a = self._arrival
            if row == len(a):
                a.append(now)
            elif row > len(a):
                a.extend([now] * (row + 1 - len(a)))

    def update(self, up, st, provisional: bool = False) -> None:
        """One state update (a :class:`~spintrack.filters.scanner.filter.Update` and the posterior
        :class:`~spintrack.filters.scanner.state.State` at its time), as ``--stream``'s ``on_update``."""
        now = self.clock()
        with self._lock:
            lat = now - self._arrival[up.row] if 0 <= up.row < len(self._arrival) else None
            self.state, self.last, self.provisional = st, up, provisional
            if provisional:
                self.n_provisional += 1
                self.latency_provisional = lat
            else:
                self.final_state = st
                self.n_used += 1
                self.n_updates += 1
                self._acc += up.nis
                self._acc_n += 1
                if self._acc_n == self.window:
                    self.windows.append(self._acc / self.window)
                    self._acc, self._acc_n = 0.0, 0
                self._innov.append(up.innovation_s * 1e6)
                self.latency_final = lat
                if lat is not None:
                    self._lat.append(lat)
                self.status = "tracking"
            self.version += 1

    def event(self, e: dict) -> None:
        """An engine event (``start``, ``divergence``, ``acquisition failed``, ``outlier``)."""
        with self._lock:
            kind = e.get("event")
            if kind == "start":
                self._starts += 1
                self.reacquisitions = self._starts - 1
                self.n_used, self.windows, self._acc, self._acc_n = 0, [], 0.0, 0
                self._innov.clear()
                self.status = "tracking" if self._starts == 1 else "re-acquired"
            elif kind == "divergence":
                self.divergences += 1
                self.status = "diverged, re-acquiring"
            elif kind == "acquisition failed":
                self.status = "acquisition failed, waiting"
            self.events.append(f"t={float(e.get('t', math.nan)):.2f} s {kind}: {e.get('how', e.get('reason', ''))}")
            self.version += 1

    def set_counts(self, n_pulses: int, n_isolated: int = 0, n_dropped: int = 0, n_blends: int = 0) -> None:
        """The engine's counts: pulses of the data sets tracked, rows isolated in time, input lines dropped,
        blended pulses left out."""
        with self._lock:
            new = (int(n_pulses), int(n_isolated), int(n_dropped), int(n_blends))
            if new != (self.n_pulses, self.n_isolated, self.n_dropped, self.n_blends):
                self.n_pulses, self.n_isolated, self.n_dropped, self.n_blends = new
                self.version += 1

    def finish(self, status: str = "done") -> None:
        with self._lock:
            self.status = status
            self.version += 1

    # ------------------------------------------------------------------ what is shown (any thread)
    def snapshot(self) -> dict:
        """What the view shows, as numbers: ``parameters`` and ``sigma`` (epoch-referred, in the view's units:
        :func:`shown`), ``counts``, ``nis`` (window, bounds, window means, running mean), ``latency_s``,
        ``events``, ``status``, the latest update's time, set and innovation."""
        from spintrack.filters.scanner.state import epoch_estimate

        with self._lock:
            st, up, prov = self.state, self.last, self.provisional
            snap = {"status": self.status, "provisional": prov, "version": self.version,
                    "wall_s": self.clock() - self.started,
                    "counts": {"used": self.n_used, "noise": max(self.n_pulses - self.n_updates - self.n_blends, 0),
                               "blends": self.n_blends,
                               "rejected": self.n_isolated + self.n_dropped, "pulses": self.n_pulses,
                               "provisional": self.n_provisional},
                    "divergences": self.divergences, "reacquisitions": self.reacquisitions,
                    "events": list(self.events),
                    "nis": {"window": self.window, "bounds95": list(self.bounds95), "windows": list(self.windows),
                            "filling": self._acc / self._acc_n if self._acc_n else None, "filling_n": self._acc_n},
                    "latency_s": {"final": self.latency_final, "provisional": self.latency_provisional,
                                  "max": max(self._lat) if self._lat else None,
                                  "median": float(np.median(self._lat)) if self._lat else None},
                    "innovation_rms_us": float(np.sqrt(np.mean(np.square(self._innov)))) if self._innov else None}
        snap["t"] = None if up is None else float(up.t)
        snap["set"] = None if up is None else int(up.set_id)
        snap["innovation_us"] = None if up is None else float(up.innovation_s) * 1e6
        params, sig = {}, {}
        if st is not None:
            p, cov = epoch_estimate(self.layout, st)
            for i, k in enumerate(self.layout.free):
                params[k], sig[k] = shown(k, p[k], math.sqrt(max(float(cov[i, i]), 0.0)))
            if "s0_deg" in sig and p.get("sdot_deg_s"):
                snap["s0_sigma_us"] = sig["s0_deg"] / ARCSEC / abs(float(p["sdot_deg_s"])) * 1e6
        snap["parameters"], snap["sigma"] = params, sig
        return snap

    def render(self, snap: dict | None = None):
        """The rich renderable of the view (a panel of tables)."""
        from rich.console import Group
        from rich.panel import Panel
        from rich.table import Table
        from rich.text import Text

        s = self.snapshot() if snap is None else snap
        head = Text()
        head.append(f"{s['status']}", style="bold green" if s["status"] in ("tracking", "done") else "bold yellow")
        if s["t"] is not None:
            head.append(f"   t = {s['t']:.3f} s, set {s['set']}" + (" (provisional)" if s["provisional"] else ""))
        head.append(f"   wall {s['wall_s']:.1f} s")

        est = Table(title="estimate at the tape epoch ± 1-sigma", title_justify="left", expand=False)
        for c, j in (("parameter", "left"), ("value", "right"), ("", "left"), ("1-sigma", "right"), (" ", "left")):
            est.add_column(c, justify=j)
        for k in self.layout.free:
            if k not in s["parameters"]:
                continue
            vt, st = formatted(k, s["parameters"][k], s["sigma"][k] / units(k)[3])
            est.add_row(k, vt, units(k)[0], st, units(k)[2])
        if "s0_sigma_us" in s:
            est.add_row("s0 as time", "", "", f"{s['s0_sigma_us']:.1f}", "µs")

        lo, hi = s["nis"]["bounds95"]
        w = s["nis"]["windows"][-SPARK_WINDOWS:]
        nis = Text()
        nis.append(f"NIS, windows of {s['nis']['window']} (95 %: {lo:.3f}-{hi:.3f}) ")
        for v, ch in zip(w, sparkline(w, lo, hi)):
            nis.append(ch, style="green" if lo <= v <= hi else "bold red")
        if w:
            nis.append(f"  last {w[-1]:.3f}", style="green" if lo <= w[-1] <= hi else "bold red")
        if s["nis"]["filling"] is not None:
            nis.append(f"  filling {s['nis']['filling']:.3f} ({s['nis']['filling_n']})")

        c = s["counts"]
        counts = Text(f"used {c['used']}   noise {c['noise']}   rejected {c['rejected']}   of {c['pulses']} pulses"
                      + (f"   blends {c['blends']}" if c["blends"] else "")
                      + f"   divergences {s['divergences']}   re-acquisitions {s['reacquisitions']}")
        lat = s["latency_s"]
        lt = Text("latency pulse -> update: " + ", ".join(
            f"{name} {lat[key] * 1e3:.0f} ms" for name, key in (("last", "final"), ("median", "median"),
                                                                 ("max", "max"), ("provisional", "provisional"))
            if lat[key] is not None) or "latency pulse -> update: -")
        if s["innovation_us"] is not None:
            lt.append(f"   innovation {s['innovation_us']:.1f} µs"
                      + (f", rms {s['innovation_rms_us']:.1f} µs" if s["innovation_rms_us"] is not None else ""))
        parts = [head, est, nis, counts, lt]
        if s["events"]:
            parts.append(Text("\n".join(s["events"]), style="dim"))
        return Panel(Group(*parts), title=self.title, title_align="left")

    def plain_line(self, snap: dict | None = None) -> str:
        """The view in one line (standard error not a terminal)."""
        s = self.snapshot() if snap is None else snap
        c = s["counts"]
        lo, hi = s["nis"]["bounds95"]
        w = s["nis"]["windows"]
        nis = (f"NIS({s['nis']['window']}) {w[-1]:.3f} [{lo:.3f}, {hi:.3f}]" if w else
               f"NIS({s['nis']['window']}) -")
        lat = s["latency_s"]["final"]
        parts = [f"spintrack: live: {s['status']}",
                 "t -" if s["t"] is None else f"t={s['t']:.3f} s set {s['set']}" + (" prov" if s["provisional"] else ""),
                 f"used {c['used']} noise {c['noise']} rejected {c['rejected']}"
                 + (f" blends {c['blends']}" if c["blends"] else ""),
                 f"div {s['divergences']} reacq {s['reacquisitions']}", nis,
                 "latency -" if lat is None else f"latency {lat * 1e3:.0f} ms"]
        for k in self.layout.free:
            if k in s["parameters"]:
                vt, st = formatted(k, s["parameters"][k], s["sigma"][k] / units(k)[3])
                parts.append(f"{k} {vt} {units(k)[0]} ± {st} {units(k)[2]}")
        parts.append(f"wall {s['wall_s']:.1f} s")
        return " | ".join(parts)


class PlainLines:
    """Plain lines of a view on a stream: :meth:`tick` writes one when something changed and at least ``every``
    seconds of wall time have passed since the last; :meth:`final` writes the last one."""

    def __init__(self, view: LiveView, file=None, every: float = PLAIN_EVERY_S, clock=time.perf_counter):
        self.view, self.file, self.every, self.clock = view, file, float(every), clock
        self.last_t = -math.inf
        self.last_version = -1
        self.n_lines = 0

    def _write(self, text):
        f = self.file if self.file is not None else sys.stderr
        f.write(text + "\n")
        f.flush()
        self.n_lines += 1

    def tick(self, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        if now - self.last_t < self.every or self.view.version == self.last_version:
            return False
        snap = self.view.snapshot()
        self.last_t, self.last_version = now, snap["version"]
        self._write(self.view.plain_line(snap))
        return True

    def final(self) -> None:
        self._write(self.view.plain_line())


class Display:
    """Draws a :class:`LiveView` while the block runs, from a thread of its own: rich ``Live`` on ``file``
    (standard error) at :data:`REFRESH_HZ` when it is a terminal, else :class:`PlainLines`; the final view when the
    block ends."""

    def __init__(self, view: LiveView, file=None, refresh_hz: float = REFRESH_HZ, plain_every: float = PLAIN_EVERY_S):
        self.view = view
        self.file = file
        self.refresh_hz = min(float(refresh_hz), 10.0)
        self.plain_every = plain_every
        self.live = self.plain = None
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        from rich.console import Console

        console = Console(file=self.file if self.file is not None else sys.stderr)
        if console.is_terminal:
            from rich.live import Live

            self.live = Live(get_renderable=self.view.render, console=console, refresh_per_second=self.refresh_hz,
                             redirect_stdout=False, redirect_stderr=True, transient=False)
            self.live.start()
        else:
            self.plain = PlainLines(self.view, self.file, self.plain_every)

            def run():
                while not self._stop.wait(min(self.plain_every, 1.0 / self.refresh_hz)):
                    self.plain.tick()

            self._thread = threading.Thread(target=run, name="spintrack-live", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.live is not None:
            self.live.update(self.view.render(), refresh=True)
            self.live.stop()
        elif self.plain is not None:
            self.plain.final()
        return False
