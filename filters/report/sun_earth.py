"""The report of a sun-earth (Explorer XI) solution: what fits Moore's two sensors (issue 18, item 3).

An ``explorer-spin`` solution (``spintrack solve`` or ``spintrack track`` with a ``[sensor] type =
"sun-earth"`` configuration) has no slits, stars or pulse map. :func:`gather` recomputes, at the
solution's parameters (``model_parameters``, the model's own values), the residual of every
observation of the tape as the solver forms them
(:func:`spintrack.filters.explorer.observations.build_observations`, the earth edges classified as
horizon or terminator at those parameters): the solar transit time and the spike amplitude of each
spike, the time of each earth edge. :func:`build_report` draws

* ``residuals.png``: the residuals against time, one panel per kind (sun time and earth horizon /
  terminator in ms, the amplitude in cosine units) with the +-3 sigma band of each kind (the
  a-priori sigma scaled by the solution's variance factor), rejected observations as crosses;
* ``sky_track.png``: the angular momentum p(t) on the sky over the tape's span (the model's
  precessing frame), each data set's mid time marked, the epoch axis with its 1-sigma ellipse,
  and the truth's track with ``--truth``;

and ``report.md`` (the parameters, RA/Dec derived, the residual statistics per kind, the
rejections, the earth-edge decision, the consistency verdicts and the figures).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spintrack.filters.report import figures as fg
from spintrack.filters.report import style as st

KIND_ORDER = ("sun time", "sun amplitude", "earth horizon", "earth terminator")
CAPTIONS = {"residuals": "Sun-spike and earth-edge residuals", "sky_track": "Angular momentum on the sky"}


@dataclass
class SunEarthInputs:
    """What the sun-earth figures are drawn from: per observation its time (s after the epoch), kind
    name, residual (s for times, cosine units for amplitudes), a-priori sigma (same units), tape row,
    data set and whether the solution rejected it."""

    solution: dict
    tape_name: str
    epoch: str
    method: str
    t_s: np.ndarray
    kind: list
    residual: np.ndarray
    sigma: np.ndarray
    row: np.ndarray
    set_id: np.ndarray
    rejected: np.ndarray
    values: dict
    span_s: tuple
    truth: dict | None = None
    notes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)   # the tape's header (spacecraft, scenario: the figures' titles)


def is_sun_earth(doc, config) -> bool:
    """True for an explorer-spin solution; a sun-earth configuration with another model is bad input."""
    if doc.get("model") == "explorer-spin":
        return True
    if config.sensor.type == "sun-earth":
        from spintrack.models.errors import InputError

        raise InputError(config.path, None, f"a sun-earth configuration for a {doc.get('model')!r} solution: "
                                            f"give the slit-scanner configuration it was solved with (--config)")
    return False


def model_values(doc) -> dict:
    """The explorer-spin parameters and the sensor terms the residuals are evaluated at."""
    from spintrack.filters.estimation import parameters
    from spintrack.models.attitude_explorer import ExplorerSpin

    values = {**doc["parameters"], **(doc.get("model_parameters") or {})}
    defaults = parameters.model_defaults(ExplorerSpin)
    return {k: float(values.get(k, defaults.get(k, 0.0))) for k in parameters.model_parameters(ExplorerSpin)}


def gather(doc, tape, config, tape_name, truth_path=None) -> SunEarthInputs:
    """Residuals of every sun and earth observation of ``tape`` at the solution's parameters."""
    from spintrack.filters.estimation import batch_problem
    from spintrack.filters.estimation.observations import KIND_NAMES
    from spintrack.filters.explorer import observations as seo
    from spintrack.models.attitude_explorer import ExplorerSpin

    if config.sensor.type != "sun-earth":
        from spintrack.models.errors import InputError

        raise InputError(config.path, None, "an explorer-spin solution is reported with a [sensor] type = "
                                            "\"sun-earth\" configuration (e.g. --config explorer11)")
    data = seo.read_sun_earth_tape(tape, config)
    values = model_values(doc)
    channels, _ = seo.classify_earth_edges(values, data)
    obs = seo.build_observations(data, config, channels)
    fun, _, x0, _ = batch_problem.residual_function(obs, values, ["s0_deg"], model=ExplorerSpin)
    residual = np.asarray(fun(x0), dtype=float)
    kinds = [KIND_NAMES[int(k)] for k in obs.kind]
    rejected_keys = {(int(e["row"]), e.get("kind")) for e in doc.get("rejected", []) if "row" in e}
    rejected = np.array([(int(r), k) in rejected_keys for r, k in zip(obs.row, kinds)], dtype=bool)
    t_all = np.asarray(tape.t, dtype=float)
    truth = json.loads(Path(truth_path).read_text(encoding="utf-8")) if truth_path else None
    inp = SunEarthInputs(solution=doc, tape_name=tape_name, epoch=doc["epoch"], method=str(doc["method"]),
                         t_s=obs.t, kind=kinds, residual=residual, sigma=np.asarray(obs.sigma, dtype=float),
                         row=obs.row, set_id=obs.set_id, rejected=rejected, values=values,
                         span_s=(float(t_all.min()), float(t_all.max())) if t_all.size else (0.0, 0.0), truth=truth,
                         metadata=dict(getattr(tape, "metadata", None) or {}))
    edges = doc.get("earth_edges") or {}
    left = int(edges.get("grazing", 0)) + int(edges.get("ambiguous", 0))
    if left:
        inp.notes.append(f"the solution left {left} earth edge(s) out (grazing or ambiguous); they are drawn "
                         f"here among the used observations")
    if str(doc["method"]).split("+")[0] in ("ekf", "ukf"):
        inp.notes.append("a filter solution: the residuals are at its final estimate referred to the epoch, "
                         "not the filter's innovations")
    return inp


def _scale(kind: str):
    return (1.0, "cosine") if kind == "sun amplitude" else (1e3, "ms")


def kind_statistics(inp: SunEarthInputs) -> list:
    """Per kind: rows, used, RMS of the used residuals and the RMS a-priori sigma (ms or cosine)."""
    out = []
    for name in KIND_ORDER:
        on = np.array([k == name for k in inp.kind], dtype=bool)
        if not on.any():
            continue
        scale, unit = _scale(name)
        use = on & ~inp.rejected
        out.append({"kind": name, "n": int(on.sum()), "n_used": int(use.sum()), "unit": unit,
                    "rms": float(np.sqrt(np.mean(inp.residual[use] ** 2)) * scale) if use.any() else None,
                    "sigma": float(np.sqrt(np.mean(inp.sigma[on] ** 2)) * scale)})
    return out


def figure_residuals(inp: SunEarthInputs):
    fg._plt()
    stats = kind_statistics(inp)
    vf = inp.solution.get("variance_factor") or 1.0
    fig, axes = st.new_figure(1.4 + 1.55 * max(len(stats), 1), max(len(stats), 1), 1, sharex=True, squeeze=False)
    t_h = inp.t_s / 3600.0
    for stt, ax in zip(stats, axes[:, 0]):
        scale, unit = _scale(stt["kind"])
        unit_txt = unit
        on = np.array([k == stt["kind"] for k in inp.kind], dtype=bool)
        band = 3.0 * stt["sigma"] * math.sqrt(vf)
        r = inp.residual * scale
        ax.axhspan(-band, band, color="0.92", zorder=0)
        ax.axhline(0.0, color="0.2", lw=0.5)
        use, rj = on & ~inp.rejected, on & inp.rejected
        ax.plot(t_h[use], r[use], ".", ms=2.5, color="#ee7733" if stt["kind"].startswith("sun") else "#4477aa",
                label="used")
        lim = max(2.0 * band, float(np.percentile(np.abs(r[use]), 99.5)) * 1.2 if use.any() else band)
        if rj.any():
            ax.plot(t_h[rj], np.clip(r[rj], -0.95 * lim, 0.95 * lim), "x", ms=3.5, mew=0.8, color="k", label="rejected (clipped)")
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"{stt['kind']}\nO{st.MINUS}C ({unit_txt})", fontsize=7)
        rms = "-" if stt["rms"] is None else f"{stt['rms']:.4g}"
        ax.set_title(f"{st.PLUS_MINUS}3{st.SIGMA} = {st.pm(band, '.3g', unit_txt)}; RMS {rms} {unit_txt}, "
                     f"{stt['n_used']} used of {stt['n']}", fontsize=7, loc="left")
    axes[-1, 0].set_xlabel("time after epoch (h)")
    if inp.rejected.any():
        handles, labels = [], []
        for ax in axes[:, 0]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab == "rejected (clipped)" and lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="outside lower center", frameon=False)
    fig.suptitle(st.title(inp, "Sun-spike and earth-edge residuals"))
    return fig, None


plot_residuals = fg._drawn(figure_residuals)


def axis_track(values: dict, t_s) -> np.ndarray:
    """p(t) in S1 (N, 3): the angular momentum of the explorer-spin parameters at ``t_s``."""
    from spintrack.models.attitude_explorer import ExplorerSpin

    return np.atleast_2d(ExplorerSpin.angular_momentum_axis(values, np.asarray(t_s, dtype=float)))


def figure_sky_track(inp: SunEarthInputs):
    """The axis track in the tangent plane (deg) about the epoch axis; its statistics are the RA/Dec at
    the epoch and the arc it moves over the tape's span."""
    from spintrack.models.frames import angular_separation_deg, axis_to_ra_dec

    fg._plt()
    doc = inp.solution
    t = np.linspace(inp.span_s[0], inp.span_s[1], 200)
    track = axis_track(inp.values, t)
    p0 = axis_track(inp.values, [0.0])[0]
    xy = fg.tangent_plane_arcsec(track, p0) / fg.ARCSEC
    fig, ax = st.new_figure(5.6)
    red = "#cc3311"
    ax.plot(xy[:, 0], xy[:, 1], "-", color=red, lw=1.1, label="solution: p(t) over the tape")
    boxes = [(xy.min(axis=0), xy.max(axis=0))]
    sets = sorted({int(s) for s in inp.set_id})
    mids = [0.5 * (inp.t_s[inp.set_id == s].min() + inp.t_s[inp.set_id == s].max()) for s in sets]
    if mids:
        m = fg.tangent_plane_arcsec(axis_track(inp.values, mids), p0) / fg.ARCSEC
        ax.plot(m[:, 0], m[:, 1], "o", ms=3, color=red, label="data-set mid times")
    ax.plot(0.0, 0.0, "*", color=red, ms=9, label=f"epoch (1{st.SIGMA})")
    cov = fg._xi_cov(doc)
    if cov is not None:
        c = fg.tangent_covariance(inp.values["xi1_deg"], inp.values["xi2_deg"], cov, p0) / fg.ARCSEC ** 2
        boxes.append(fg._ellipse(ax, (0.0, 0.0), c, red, lw=1.0))
    if inp.truth is not None:
        tv = {**inp.values, **{k: float(v) for k, v in inp.truth["parameters"].items() if k in inp.values}}
        tt = fg.tangent_plane_arcsec(axis_track(tv, t), p0) / fg.ARCSEC
        ax.plot(tt[:, 0], tt[:, 1], "--", color="k", lw=0.9, label="truth: p(t)")
        ax.plot(*tt[np.argmin(np.abs(t))], "+", color="k", ms=10, mew=1.3)
        boxes.append((tt.min(axis=0), tt.max(axis=0)))
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * max(float((hi - lo).max()), 1e-4) * 1.12
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ra, dec = (float(v) for v in axis_to_ra_dec(p0))
    arc = float(angular_separation_deg(track[0], track[-1])) if len(track) > 1 else 0.0
    ax.set_xlabel(f"east of the epoch axis ({st.DEGREE})\nepoch axis RA {ra:.4f}{st.DEGREE}, Dec {dec:.4f}{st.DEGREE}; "
                  f"moves {arc:.3f}{st.DEGREE} over the tape; ellipse 1{st.SIGMA}")
    ax.set_ylabel(f"north of the epoch axis ({st.DEGREE})")
    ax.grid(alpha=0.3, lw=0.4)
    fig.legend(loc="outside lower center", ncol=2, frameon=False)
    fig.suptitle(st.title(inp, "Angular momentum on the sky"))
    return fig, {"ra_deg": ra, "dec_deg": dec, "arc_deg": arc, "sets": len(sets)}


plot_sky_track = fg._drawn(figure_sky_track)


def summary_markdown(inp: SunEarthInputs, figures: dict, stats: dict) -> str:
    """``report.md`` of a sun-earth solution."""
    from spintrack.filters.estimation.batch import unique_rows
    from spintrack.filters.report.summary import derived_axis_sigmas, _fmt_sigma

    doc = inp.solution
    p, sg, free = doc["parameters"], doc.get("sigma") or {}, doc.get("free", [])
    values = {**p, **(doc.get("model_parameters") or {})}
    derived = derived_axis_sigmas(doc)
    lines = [f"# spintrack report: {inp.tape_name}", "",
             f"Solution method **{inp.method}**, model {doc.get('model')} (Explorer XI sun and earth sensors), "
             f"frame {doc.get('frame')}, epoch {inp.epoch}.", "", "## Parameters", "",
             "| parameter | value | 1-sigma |", "|---|---|---|"]
    for k, v in values.items():
        if k in derived:
            txt = derived[k]
        elif k in ("gamma_deg", "sigma_deg", "epsilon_deg"):
            txt = "not used by this model (the configuration's slit angle)"
        elif k in free and k.endswith("_deg_day") and sg.get(k) is not None:
            txt = f"{sg[k]:.4g} deg/day"
        elif k in free:
            txt = _fmt_sigma(k, sg.get(k))
        else:
            txt = "fixed"
        lines.append(f"| {k} | {float(v):.8f} | {txt} |")
    if inp.truth is not None:
        tp = inp.truth["parameters"]
        lines += ["", "Against the simulation truth (at the epoch): " + ", ".join(
            f"{k} {((values[k] - tp[k] + 180) % 360 - 180 if k == 's0_deg' else values[k] - tp[k]) / sg[k]:+.2f} sigma"
            for k in free if sg.get(k) and k in tp)]
    lines += ["", "## Observations", "", "| kind | rows | used | RMS (recomputed) | a-priori sigma |",
              "|---|---|---|---|---|"]
    for st in kind_statistics(inp):
        rms = "-" if st["rms"] is None else f"{st['rms']:.4g} {st['unit']}"
        lines.append(f"| {st['kind']} | {st['n']} | {st['n_used']} | {rms} | {st['sigma']:.4g} {st['unit']} |")
    rej = doc.get("rejected", [])
    rows = unique_rows(e["row"] for e in rej if "row" in e)
    lines += ["", f"- rejected observations: {len(rej)}" + (f" on {len(rows)} tape row{'s' if len(rows) != 1 else ''}" if len(rows) != len(rej) else "")
              + (f" (e.g. tape rows {', '.join(str(r) for r in rows[:8])})" if rows else "") + "."]
    edges = doc.get("earth_edges") or {}
    if edges:
        lines.append(f"- earth edges: {edges.get('horizon')} horizon, {edges.get('terminator')} terminator "
                     f"({edges.get('classification_passes')} classification pass(es), decision "
                     f"{'stable' if edges.get('stable') else 'NOT stable'}).")
    if "sky_track" in stats:
        sk = stats["sky_track"]
        lines.append(f"- angular momentum at the epoch: RA {sk['ra_deg']:.4f}, Dec {sk['dec_deg']:.4f} deg; it moves "
                     f"{sk['arc_deg']:.3f} deg over the tape ({sk['sets']} data sets).")
    lines += ["", "## Consistency", ""]
    verdicts = []
    if doc.get("variance_factor") is not None:
        verdicts.append(f"- batch variance factor {doc['variance_factor']:.3f} (1 when the a-priori sigmas are right).")
    cons = doc.get("consistency") or {}
    if cons.get("nis_mean") is not None:
        lo, hi = cons["nis_bounds95"]
        verdicts.append(f"- NIS mean {cons['nis_mean']:.3f} over {cons['nis_count']} updates, 95 % bounds "
                        f"{lo:.3f}-{hi:.3f}: **{'consistent' if lo <= cons['nis_mean'] <= hi else 'NOT consistent'}**.")
    verdicts += [f"- warning: {w}" for w in doc.get("warnings") or []]
    lines += verdicts or ["- no consistency statistics in this solution."]
    lines += [f"- note: {n}" for n in inp.notes]
    lines += ["", "## Figures", ""]
    for name, (fname, caption) in figures.items():
        lines += [f"### {caption}", "", f"![{caption}]({fname})", ""]
    return "\n".join(lines) + "\n"


def build_report(inp: SunEarthInputs, out_dir, progress=None) -> dict:
    """Draw the sun-earth figures into ``out_dir`` and write ``report.md`` (as
    :func:`spintrack.filters.report.summary.build_report`)."""
    from spintrack.models.atomic import atomic_write

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures, stats = {}, {}
    for name, fn in (("residuals", plot_residuals), ("sky_track", plot_sky_track)):
        result = fn(inp, out / f"{name}.png")
        figures[name] = (f"{name}.png", CAPTIONS[name])
        if result is not None:
            stats[name] = result
        if progress is not None:
            progress(1)
    with atomic_write(out / "report.md") as handle:
        handle.write(summary_markdown(inp, figures, stats))
    return {"figures": {k: out / v[0] for k, v in figures.items()}, "summary": out / "report.md", "stats": stats}
