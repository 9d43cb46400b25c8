"""A solution's report (issue 8): every figure that applies and ``report.md`` beside them.

:func:`build_report` draws, for a :class:`spintrack.filters.report.inputs.ReportInputs` (from
:func:`spintrack.filters.report.inputs.gather`: a ``spintrack-solution/1`` document, its tape and
labels), the PNG figures of :mod:`spintrack.filters.report.figures` (residuals, residual means,
pulse map, sky track; for filter solutions, ``method`` ekf/ukf[+rts], NIS/NEES and whiteness)
and writes ``report.md`` (:func:`summary_markdown`): the parameters with 1-sigma, the sources
used, the rejected transits and the consistency verdicts, and a link to every figure.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from spintrack.filters.report import figures as fg
from spintrack.filters.report import style as st
from spintrack.filters.report.inputs import ReportInputs

FIGURE_CAPTIONS = {
    "residuals": "Transit-time residuals per slit",
    "residual_means": "Mean residual per source and slit",
    "pulse_map": "Folded pulse map",
    "sky_track": "Spin-axis track on the sky",
    "nis": "NIS (and NEES) against time",
    "whiteness": "Innovation autocorrelation",
}


def _fmt_sigma(key, sig):
    if sig is None:
        return "not determined"
    if key.endswith("_deg"):
        return f"{sig * fg.ARCSEC:.3f} arcsec"
    if key == "sdot_deg_s":
        return f"{sig * fg.ARCSEC:.4f} arcsec/s"
    if key.endswith("_s2"):
        return f"{sig * fg.ARCSEC:.5f} arcsec/s^2"
    return f"{sig:.3g}"


def derived_axis_sigmas(doc) -> dict:
    """``{"ra_deg": text, "dec_deg": text}``: the spin axis's RA/Dec are derived from xi1, xi2 (never fixed
    nor free themselves); their 1-sigma propagated from the xi block of the solution's covariance."""
    from spintrack.filters.estimation.batch import axis_ra_dec_sigma

    p = doc["parameters"]
    if "xi1_deg" not in p or "xi2_deg" not in p:
        return {}
    cov = doc.get("covariance") or {}
    labels, matrix = cov.get("labels") or [], cov.get("matrix")
    if not labels:   # no covariance in the file: the free xi sigmas alone
        sg = doc.get("sigma") or {}
        labels = [k for k in ("xi1_deg", "xi2_deg") if sg.get(k) is not None]
        matrix = np.diag([sg[k] ** 2 for k in labels]) if labels else None
    _, _, s_ra, s_dec = axis_ra_dec_sigma(p, labels, matrix)
    if s_ra is None:
        return {"ra_deg": "derived from xi1, xi2 (fixed axis)" if not set(labels) & {"xi1_deg", "xi2_deg"}
                else "derived from xi1, xi2", "dec_deg": "derived from xi1, xi2"}
    return {"ra_deg": f"{s_ra * fg.ARCSEC:.3f} arcsec (RA x cos dec), derived from xi1, xi2",
            "dec_deg": f"{s_dec * fg.ARCSEC:.3f} arcsec, derived from xi1, xi2"}


def _parameter_lines(inp: ReportInputs) -> list:
    """The heading, the parameter table and (with a truth) the errors in sigma."""
    doc = inp.solution
    p, sg = doc["parameters"], doc.get("sigma") or {}
    lines = [f"# spintrack report: {inp.tape_name}", "",
             f"Solution method **{inp.method}**, model {doc.get('model')}, frame {doc.get('frame')}, "
             f"epoch {inp.epoch}. Labels from {inp.labels_from}.", "", "## Parameters", "",
             "| parameter | value | 1-sigma |", "|---|---|---|"]
    derived = derived_axis_sigmas(doc)
    for k, v in p.items():
        s = sg.get(k)
        if k in derived:
            txt = derived[k]
        else:
            txt = _fmt_sigma(k, s) if k in doc.get("free", []) else "fixed"
        lines.append(f"| {k} | {v:.8f} | {txt} |")
    if inp.truth is not None:
        lines += ["", "Against the simulation truth: " + ", ".join(
            f"{k} {((p[k] - inp.truth['parameters'][k] + 180) % 360 - 180 if k == 's0_deg' else p[k] - inp.truth['parameters'][k]) / sg[k]:+.2f} sigma"
            for k in doc.get("free", []) if sg.get(k) and k in inp.truth["parameters"])]
    return lines


def _transit_lines(inp: ReportInputs, stats: dict) -> list:
    """The transits used and rejected, the significant mean residuals, the pulse map and sky counts."""
    doc = inp.solution
    used = ~inp.rejected
    rms = float(np.sqrt(np.mean(inp.residual_us[used] ** 2))) if used.any() else float("nan")
    file_rms = doc.get("rms_residual_us")                  # null (formats.md) when it could not be computed
    file_rms = float("nan") if file_rms is None else file_rms
    srcs = sorted({s for s, u in zip(inp.source, used) if u})
    lines = ["", "## Transits", "",
             f"- {int(used.sum())} transits used of {len(inp.source)} labelled ({doc.get('n_pulses')} pulses on the tape); "
             f"recomputed RMS residual {rms:.1f} {st.US} (file: {file_rms:.1f} {st.US}); "
             f"3{st.SIGMA} band {st.PLUS_MINUS}{3 * inp.sigma_us:.0f} {st.US}.",
             f"- sources used ({len(srcs)}): {', '.join(st.star_label(x) for x in srcs)}.",
             f"- rejected transits: {int(inp.rejected.sum())}"
             + (f" (e.g. tape rows {', '.join(str(e['row']) for e in doc.get('rejected', [])[:8])})"
                if doc.get("rejected") else "") + "."]
    if doc.get("skipped"):
        lines.append("- left out of the fit: " + ", ".join(f"{k} {v}" for k, v in doc["skipped"].items()) + ".")
    means, big = fg.significant_means(inp)      # the same test marks them in residual_means.png
    lines.append(f"- mean residuals beyond {fg.SIGNIFICANT_K:g} standard errors (of {len(means)} source/slit groups "
                 f"with >= {fg.SIGNIFICANT_MIN_N} transits; "
                 f"{0.0027 * len(means):.1f} expected by chance): " + (", ".join(
        f"{r['source']} slit {r['slit']} {r['mean_us']:+.1f} {st.PLUS_MINUS} {r['standard_error_us']:.1f} {st.US}"
        for r in big[:10])
        if big else "none") + ".")
    if "pulse_map" in stats:
        pm = stats["pulse_map"]
        lines.append(f"- pulse map: {pm['pulses']} pulses over {pm['scans']} scans, {pm['noise']} unlabelled, "
                     f"{pm['triplet_members']} in full triplets.")
    if "sky" in stats and stats["sky"]["sets"]:
        sk = stats["sky"]
        lines.append(f"- spin axis of {sk['sets']} data sets: RMS spread {sk['spread_arcsec']:.1f} arcsec about "
                     f"RA {sk['mean_ra_deg']:.4f}, Dec {sk['mean_dec_deg']:.4f} deg.")
    return lines


def _consistency_lines(inp: ReportInputs, stats: dict) -> list:
    """The verdicts: variance factor, NIS, whiteness, NEES, the solution's warnings, the notes."""
    doc = inp.solution
    lines = ["", "## Consistency", ""]
    cons = doc.get("consistency") or {}
    verdicts = []
    if doc.get("variance_factor") is not None:
        verdicts.append(f"- batch variance factor {doc['variance_factor']:.3f} (1 when the a-priori sigma "
                        f"{doc.get('transit_sigma_us')} {st.US} is right).")
    if cons.get("nis_mean") is not None:
        # a gated filter's NIS is a truncated chi-square: judge it by the bounds of that distribution
        # (filters/estimation/consistency.py) where the solution has them, else by the plain chi-square bounds
        gated = cons.get("nis_gated_bounds95")
        lo, hi = gated if gated and None not in gated else cons["nis_bounds95"]
        kind = "gated 95 % bounds" if gated and None not in gated else "95 % bounds"
        ok = lo <= cons["nis_mean"] <= hi
        verdicts.append(f"- NIS mean {cons['nis_mean']:.3f} over {cons['nis_count']} updates, {kind} "
                        f"{lo:.3f}-{hi:.3f}: **{'consistent' if ok else 'NOT consistent'}**.")
        if "nis_windows_inside95" in cons:
            verdicts.append(f"- {100 * cons['nis_windows_inside95']:.0f} % of {cons['nis_window']}-update NIS "
                            f"windows inside their 95 % bounds.")
    wh = cons.get("whiteness") or {}
    if wh.get("ljung_box_p") is not None:
        verdicts.append(f"- whiteness: {100 * wh['autocorrelation_inside95']:.0f} % of lags inside the band, "
                        f"Ljung-Box p = {wh['ljung_box_p']:.3f}: **{'white' if wh['ljung_box_p'] > 0.01 else 'NOT white'}**.")
    if cons.get("nees_mean") is not None:
        lo, hi = cons["nees_final_bounds95"]
        ok = lo <= cons["nees_final"] <= hi
        verdicts.append(f"- final NEES {cons['nees_final']:.2f} ({cons['nees_dim']} states), 95 % bounds "
                        f"{lo:.2f}-{hi:.2f}: **{'consistent' if ok else 'NOT consistent'}**; mean over the pass "
                        f"{cons['nees_mean']:.2f}.")
    if "nis" in stats and stats["nis"].get("nees_inside95") is not None:
        verdicts.append(f"- recomputed NEES inside its chi-square 95 % bounds at "
                        f"{100 * stats['nis']['nees_inside95']:.0f} % of updates.")
    if doc.get("warnings"):
        verdicts += [f"- warning: {w}" for w in doc["warnings"]]
    lines += verdicts or ["- no consistency statistics in this solution."]
    lines += [f"- note: {n}" for n in inp.notes]
    return lines


def summary_markdown(inp: ReportInputs, figures: dict, stats: dict) -> str:
    """``report.md``: parameters, transits, consistency, and every figure (``{name: (file, caption)}``)
    with the statistics the plot functions returned (``stats``)."""
    lines = _parameter_lines(inp) + _transit_lines(inp, stats) + _consistency_lines(inp, stats)
    lines += ["", "## Figures", ""]
    for name, (fname, caption) in figures.items():
        lines += [f"### {caption}", "", f"![{caption}]({fname})", ""]
    return "\n".join(lines) + "\n"


def build_report(inp: ReportInputs, out_dir, progress=None, keep_figures=None) -> dict:
    """Draw every figure that applies into ``out_dir`` and write ``report.md``
    (``progress(1)`` after each figure, if given); returns ``{"figures": {name: path}, "summary": path, "stats": {...}}``.
    The figures and report.md are one set of outputs (:func:`spintrack.models.atomic.one_set`): all of them
    are written, or, if one fails, none. ``out_dir`` is created if missing (its parent must exist).
    ``keep_figures``, a dict, receives the saved matplotlib Figures by name, left open for inspection."""
    from spintrack.models.atomic import atomic_write, one_set

    out = Path(out_dir)
    out.mkdir(exist_ok=True)
    figures, stats = {}, {}

    def add(name, fn):
        path = out / f"{name}.png"
        result = fn(inp, path, keep=keep_figures)
        figures[name] = (path.name, FIGURE_CAPTIONS[name])
        if result is not None:
            stats[name] = result
        if progress is not None:
            progress(1)

    with one_set():
        add("residuals", fg.plot_residuals)
        add("residual_means", fg.plot_residual_means)
        add("pulse_map", fg.plot_pulse_map)
        add("sky_track", fg.plot_sky_track)
        stats["sky"] = stats.pop("sky_track")
        if inp.filter_series is not None:
            add("nis", fg.plot_nis)
            add("whiteness", fg.plot_whiteness)
        text = summary_markdown(inp, figures, stats)
        with atomic_write(out / "report.md") as handle:
            handle.write(text)
    return {"figures": {k: out / v[0] for k, v in figures.items()}, "summary": out / "report.md", "stats": stats}
