"""The report of an orbit solution (``spintrack-orbit/1``, ``spintrack navigate``; issue 18).

:func:`gather` samples the orbit along its arc (``arc_tdb_s``, every 300 s TDB) with the force model
of its ``force`` settings and propagates the epoch covariance of the file with the transition
matrix, ``P(t) = Phi(t, 0) P0 Phi(t, 0)^T`` (:func:`spintrack.filters.io.ccsds.oem_samples`, the
samples ``spintrack export --oem`` writes). With a truth (``spintrack-truth/1`` of ``simulate-nav``,
its ``orbit`` block) the true state is propagated with the same force model over the same times.
The RSW frame at each time is that of the *estimated* state (R radial, S along-track in the orbit
plane, W the orbit normal; :func:`spintrack.filters.navigation.differential_correction.rsw_basis`).
The covariance is the file's (the a-priori timing sigma, not scaled by the variance factor).

:func:`build_report` draws

* ``egress_residuals.png``: the post-fit Moon-egress residuals (µs) against time, a row of panels per
  slit and a column per night, with the ±3σ band (the a-priori timing sigma scaled by the square root
  of the variance factor), from the file's optional ``egress_residuals`` block (navigate writes it;
  an older file without it gets no residual figure and a note in report.md);
* ``position_error.png``: the position error estimate − truth along the arc in R, S, W (km) inside
  the ±1σ and ±3σ envelopes of the propagated covariance; without a truth the envelopes alone;
* ``covariance_ellipses.png``: the 1σ and 3σ ellipses of the epoch position covariance in the R-S,
  R-W and S-W planes (km), with the truth's offset from the estimate when given;

and ``report.md`` (the epoch in UTC and as the TDB reading of the solution's time scale, the state
with its sigmas in GCRS and RSW, the fit's RMS, variance factor and counts, the residuals per night
and slit, the errors against the truth, the figures).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spintrack.filters.report import figures as fg
from spintrack.filters.report import style as st

ORBIT_FORMAT = "spintrack-orbit/1"
RSW = ("R", "S", "W")
PLANES = ((0, 1), (0, 2), (1, 2))           # R-S, R-W, S-W
CAPTIONS = {"egress_residuals": "Moon-egress residuals per slit and night",
            "position_error": "Position error along the arc (R, S, W)",
            "covariance_ellipses": "RSW covariance ellipses at the epoch"}


@dataclass
class OrbitInputs:
    """What the orbit figures are drawn from: the document, the arc's sample times (TDB s after the
    epoch), states ``(n, 6)`` and covariances ``(n, 6, 6)``, the RSW bases ``(n, 3, 3)`` (rows R, S, W),
    the truth's states at the same times (or None) and the egress residual columns (or None)."""

    solution: dict
    tape_name: str                      # the orbit file's name (the figures' titles)
    epoch: str
    method: str
    tau_s: np.ndarray
    states: np.ndarray
    covariances: np.ndarray
    bases: np.ndarray
    truth_states: np.ndarray | None = None
    truth_epoch_state: np.ndarray | None = None
    truth_path: str | None = None
    residuals: dict | None = None
    notes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    def epoch_state(self) -> np.ndarray:
        from spintrack.filters.io.orbit_solution import STATE_NAMES

        doc = self.solution
        return np.array([doc["values"][doc["parameters"].index(k)] for k in STATE_NAMES], dtype=float)

    def epoch_covariance(self) -> np.ndarray:
        from spintrack.filters.io.ccsds import orbit_state_covariance

        return orbit_state_covariance(self.solution)[2]


def is_orbit(doc) -> bool:
    return isinstance(doc, dict) and doc.get("format") == ORBIT_FORMAT


def rsw_covariance(basis, cov_position) -> np.ndarray:
    """``B P B^T``: a GCRS position covariance in the RSW frame of ``basis`` (rows R, S, W)."""
    B = np.asarray(basis, dtype=float)
    return B @ np.asarray(cov_position, dtype=float) @ B.T


def ellipse_axes(cov2) -> tuple:
    """``(major, minor, angle_deg)`` of the 1σ ellipse of a 2x2 covariance: the square roots of its
    eigenvalues and the direction of the major axis from the first axis toward the second."""
    w, v = np.linalg.eigh(0.5 * (np.asarray(cov2) + np.asarray(cov2).T))
    w = np.clip(w, 0.0, None)
    angle = (math.degrees(math.atan2(v[1, 1], v[0, 1])) + 90.0) % 180.0 - 90.0      # an axis: (-90, 90]
    return float(math.sqrt(w[1])), float(math.sqrt(w[0])), float(90.0 if angle == -90.0 else angle)


def _force_model(epoch_iso, force, lo, hi):
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.orbit.integrate import GEO_STEP_S
    from spintrack.models.timescales import time_from_utc

    return build_force_model(time_from_utc(epoch_iso), min(0.0, lo) - 2 * GEO_STEP_S, max(0.0, hi) + 2 * GEO_STEP_S,
                             degree=int(force["degree"]), order=int(force["order"]), sun=bool(force["sun"]),
                             moon=bool(force["moon"]), area_to_mass_m2_kg=float(force["area_to_mass_m2_kg"]),
                             reflectivity=float(force["reflectivity"]))


def read_truth_orbit(path) -> dict:
    """The ``orbit`` block of a ``spintrack-truth/1`` (``simulate-nav``): epoch, r_km, v_km_s (validated)."""
    from spintrack.filters.io import solution_checks as check
    from spintrack.models.errors import InputError, read_json

    doc = read_json(Path(path))
    if not isinstance(doc, dict) or doc.get("format") != "spintrack-truth/1" or not isinstance(doc.get("orbit"), dict):
        raise InputError(path, None, "not a spintrack-truth/1 document with an orbit block (spintrack simulate-nav "
                                     "writes one beside each tape)")
    orbit = doc["orbit"]
    check.epoch(path, "orbit.epoch", orbit.get("epoch"))
    for k in ("r_km", "v_km_s"):
        check.numbers(path, f"orbit.{k}", orbit.get(k), 3)
    if orbit.get("frame", "GCRS") != "GCRS" or orbit.get("time_scale", "TDB") != "TDB":
        raise InputError(path, None, f"orbit: frame {orbit.get('frame')!r}, time scale {orbit.get('time_scale')!r} "
                                     f"(the orbit report compares GCRS TDB states)")
    return orbit


def truth_states(truth_orbit, orbit_doc, tau_s, step_s):
    """The true state at ``tau_s`` (TDB s after the *orbit's* epoch; uniform, ``step_s`` apart) and at
    the orbit epoch: the truth's state propagated from its own epoch with the orbit's force model
    (the truth's ``force`` when it has one)."""
    from spintrack.filters.io import ccsds
    from spintrack.models.orbit.integrate import sample_with_stm
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.timescales import time_from_utc

    force = ccsds.orbit_force({"force": truth_orbit.get("force") or orbit_doc.get("force")})
    offset = float(tdb_seconds_after(time_from_utc(truth_orbit["epoch"]), time_from_utc(orbit_doc["epoch"])))
    x0 = np.array([*truth_orbit["r_km"], *truth_orbit["v_km_s"]], dtype=float)
    t = np.asarray(tau_s, dtype=float) + offset
    model = _force_model(truth_orbit["epoch"], force, min(float(t[0]), offset), max(float(t[-1]), offset))
    states, _ = sample_with_stm(model, x0, float(t[0]), float(step_s), t.size)
    at_epoch, _ = sample_with_stm(model, x0, offset, 1.0, 1)
    return np.asarray(states), np.asarray(at_epoch[0])


def gather(doc, orbit_name, truth_path=None, step_s=None, path="<orbit>") -> OrbitInputs:
    """Sample the orbit ``doc`` (a validated ``spintrack-orbit/1`` dict) along its arc; the truth's
    states with ``truth_path``."""
    from spintrack.filters.io import ccsds
    from spintrack.filters.navigation.differential_correction import rsw_basis
    from spintrack.models.errors import InputError

    try:
        ccsds.check_orbit_sampling(doc)
    except ValueError as exc:
        raise InputError(path, None, str(exc)) from None
    truth = read_truth_orbit(truth_path) if truth_path else None
    step = ccsds.OEM_STEP_S if step_s is None else float(step_s)
    tau, states, cov = ccsds.oem_samples(doc, step_s=step)
    bases = np.stack([rsw_basis(x) for x in states])
    inp = OrbitInputs(solution=doc, tape_name=Path(str(orbit_name)).name, epoch=doc["epoch"],
                      method=str(doc.get("method", "batch-differential-correction")), tau_s=np.asarray(tau),
                      states=np.asarray(states), covariances=np.asarray(cov), bases=bases, truth_path=truth_path,
                      metadata={"spacecraft": "ATS-3", "scenario": "Moon-egress navigation"})
    if truth is not None:
        inp.truth_states, inp.truth_epoch_state = truth_states(truth, doc, tau, step)
    block = doc.get("egress_residuals")
    if block is not None:
        n = len(block["tau_tdb_s"])
        inp.residuals = {"tau_s": np.asarray(block["tau_tdb_s"], dtype=float),
                         "slit": np.asarray(block["slit"], dtype=int),
                         "residual_us": np.asarray(block["residual_us"], dtype=float),
                         "day": [str(d) for d in block.get("day", ["all"] * n)],
                         "sigma_us": block.get("sigma_us")}
    else:
        inp.notes.append("the orbit file has no egress_residuals (written by a navigate before issue 18): "
                         "no residual figure; re-run navigate to get it")
    if "arc_tdb_s" not in doc:
        inp.notes.append("the orbit file has no arc_tdb_s: the arc drawn is one day from the epoch")
    return inp


# ------------------------------------------------------------------ statistics


def residual_table(inp: OrbitInputs) -> list:
    """Per (night, slit): count, mean and RMS of the egress residuals (µs), then per slit over all nights."""
    res = inp.residuals
    if res is None:
        return []
    out = []
    days = list(dict.fromkeys(res["day"]))
    day = np.asarray(res["day"])
    for d in days + [None]:
        for s in (1, 2, 3):
            on = (res["slit"] == s) & (day == d if d is not None else True)
            if not on.any():
                continue
            r = res["residual_us"][on]
            out.append({"night": d or "all", "slit": s, "n": int(on.sum()), "mean_us": float(np.mean(r)),
                        "rms_us": float(np.sqrt(np.mean(r ** 2)))})
    return out


def band_sigma_us(inp: OrbitInputs) -> float:
    """The σ of the residual band: the a-priori timing sigma times sqrt(variance factor), else the RMS."""
    res, doc = inp.residuals, inp.solution
    sig = res.get("sigma_us")
    vf = doc.get("variance_factor")
    if sig is not None:
        return float(sig) * math.sqrt(vf if vf is not None else 1.0)
    return float(np.sqrt(np.mean(res["residual_us"] ** 2)))


def rsw_sigmas(inp: OrbitInputs) -> np.ndarray:
    """``(n, 3)`` 1σ of the position in R, S, W along the arc (km)."""
    P = inp.covariances[:, :3, :3]
    C = np.einsum("nij,njk,nlk->nil", inp.bases, P, inp.bases)
    return np.sqrt(np.clip(np.einsum("nii->ni", C), 0.0, None))


def position_errors(inp: OrbitInputs) -> np.ndarray | None:
    """``(n, 3)`` estimate − truth in R, S, W along the arc (km), or None without a truth."""
    if inp.truth_states is None:
        return None
    d = inp.states[:, :3] - inp.truth_states[:, :3]
    return np.einsum("nij,nj->ni", inp.bases, d)


def epoch_statistics(inp: OrbitInputs) -> dict:
    """At the epoch: RSW covariance and sigmas, and with a truth the error (GCRS, RSW, |error|) and the
    position NEES (3 degrees of freedom) with the unscaled covariance."""
    from spintrack.filters.navigation.differential_correction import rsw_basis

    x = inp.epoch_state()
    P = inp.epoch_covariance()
    B = rsw_basis(x)
    C = rsw_covariance(B, P[:3, :3])
    out = {"basis": B, "rsw_covariance": C, "rsw_sigma_km": np.sqrt(np.clip(np.diag(C), 0, None))}
    if inp.truth_epoch_state is not None:
        d = x - inp.truth_epoch_state
        out.update(error_gcrs_km=d[:3], error_rsw_km=B @ d[:3], error_km=float(np.linalg.norm(d[:3])),
                   velocity_error_km_s=float(np.linalg.norm(d[3:])),
                   nees_position=float(d[:3] @ np.linalg.solve(P[:3, :3], d[:3])))
    return out


# ------------------------------------------------------------------ figures


def _night_colours(days) -> dict:
    return {d: st.PALETTE[i % len(st.PALETTE)] for i, d in enumerate(dict.fromkeys(days))}


def figure_egress_residuals(inp: OrbitInputs):
    """One row per slit, one column per night (its own time range: the nights are a day apart and a few
    hours long), one colour per night; each panel states its count, mean and RMS."""
    fg._plt()
    res = inp.residuals
    slits = [s for s in (1, 2, 3) if (res["slit"] == s).any()]
    colours = _night_colours(res["day"])
    nights = list(colours)
    fig, axes = st.new_figure(1.3 + 1.5 * len(slits), len(slits), len(nights), sharey=True, sharex="col",
                              squeeze=False)
    band = 3.0 * band_sigma_us(inp)
    day = np.asarray(res["day"])
    t_h = res["tau_s"] / 3600.0
    stats = {(e["night"], e["slit"]): e for e in residual_table(inp)}
    lim = max(1.3 * band, 1.15 * float(np.max(np.abs(res["residual_us"]))))
    for c, night in enumerate(nights):
        in_night = day == night
        lo, hi = float(t_h[in_night].min()), float(t_h[in_night].max())
        pad = max(0.05 * (hi - lo), 0.05)
        for r, s in enumerate(slits):
            ax = axes[r, c]
            ax.axhspan(-band, band, color="0.92", zorder=0)
            ax.axhline(0.0, color="0.2", lw=0.5)
            on = in_night & (res["slit"] == s)
            ax.plot(t_h[on], res["residual_us"][on], ".", ms=2.5, color=colours[night])
            e = stats.get((night, s))
            if e is not None:
                ax.text(0.02, 0.97, f"n {e['n']}, mean {e['mean_us']:+.2f}\nRMS {e['rms_us']:.2f} {st.US}",
                        transform=ax.transAxes, va="top", ha="left", fontsize=6)
            ax.set_xlim(lo - pad, hi + pad)
            ax.set_ylim(-lim, lim)
            ax.grid(alpha=0.3, lw=0.4)
            if c == 0:
                ax.set_ylabel(f"slit {s}\nO{st.MINUS}C ({st.US})")
        axes[0, c].set_title(night, fontsize=7)
        axes[-1, c].tick_params(axis="x", labelsize=6)
    fig.supxlabel(f"TDB hours after the epoch; grey band {st.PLUS_MINUS}3{st.SIGMA} = {st.pm(band, '.2f')}",
                  fontsize=8)
    fig.suptitle(st.title(inp, CAPTIONS["egress_residuals"]))
    return fig, {"band_us": band, "table": residual_table(inp)}


plot_egress_residuals = fg._drawn(figure_egress_residuals)


def figure_position_error(inp: OrbitInputs):
    fg._plt()
    sig = rsw_sigmas(inp)
    err = position_errors(inp)
    t_h = inp.tau_s / 3600.0
    fig, axes = st.new_figure(5.4, 3, 1, sharex=True, squeeze=False)
    names = ("radial", "along-track", "cross-track")
    stats = {"sigma_max_km": sig.max(axis=0).tolist(), "sigma_epoch_km": sig[0].tolist()}
    for k, ax in enumerate(axes[:, 0]):
        ax.fill_between(t_h, -3 * sig[:, k], 3 * sig[:, k], color="0.88", lw=0, label=f"{st.PLUS_MINUS}3{st.SIGMA}")
        ax.fill_between(t_h, -sig[:, k], sig[:, k], color="0.70", lw=0, label=f"{st.PLUS_MINUS}1{st.SIGMA}")
        ax.axhline(0.0, color="0.2", lw=0.5)
        if err is not None:
            ax.plot(t_h, err[:, k], "-", color="#cc3311", lw=1.0, label=f"estimate {st.MINUS} truth")
        if inp.residuals is not None:
            ax.plot(inp.residuals["tau_s"] / 3600.0, np.full(inp.residuals["tau_s"].size, -3.2 * sig[:, k].max()),
                    "|", ms=3, color="#4477aa", alpha=0.5, label="egress times" if k == 0 else None)
        ax.set_ylabel(f"{RSW[k]} ({names[k]})\nkm")
        ax.grid(alpha=0.3, lw=0.4)
    if err is not None:
        inside1 = np.abs(err) <= sig
        inside3 = np.abs(err) <= 3 * sig
        stats.update(error_rms_km=np.sqrt(np.mean(err ** 2, axis=0)).tolist(),
                     error_max_km=np.max(np.abs(err), axis=0).tolist(),
                     inside1=inside1.mean(axis=0).tolist(), inside3=inside3.mean(axis=0).tolist())
        for k, ax in enumerate(axes[:, 0]):
            ax.set_title(f"RMS error {stats['error_rms_km'][k]:.3g} km; inside 1{st.SIGMA} "
                         f"{100 * stats['inside1'][k]:.0f} %, 3{st.SIGMA} {100 * stats['inside3'][k]:.0f} %",
                         fontsize=7, loc="left")
    else:
        for k, ax in enumerate(axes[:, 0]):
            ax.set_title(f"1{st.SIGMA} {sig[0, k]:.3g} km at the epoch, at most {sig[:, k].max():.3g} km "
                         f"(no truth: the envelope alone)", fontsize=7, loc="left")
    axes[-1, 0].set_xlabel("TDB hours after the epoch (covariance as in the file, not scaled)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=4, frameon=False)
    fig.suptitle(st.title(inp, CAPTIONS["position_error"]))
    return fig, stats


plot_position_error = fg._drawn(figure_position_error)


def figure_covariance_ellipses(inp: OrbitInputs):
    from matplotlib.patches import Ellipse

    fg._plt()
    ep = epoch_statistics(inp)
    C = ep["rsw_covariance"]
    fig, axes = st.new_figure(2.9, 1, 3, squeeze=False)
    stats = {"planes": {}}
    for (i, j), ax in zip(PLANES, axes[0]):
        c2 = C[np.ix_([i, j], [i, j])]
        a, b, ang = ellipse_axes(c2)
        stats["planes"][f"{RSW[i]}-{RSW[j]}"] = {"major_1sigma_km": a, "minor_1sigma_km": b, "angle_deg": ang}
        half = 3.0 * a
        for k, ls in ((1, "-"), (3, "--")):
            ax.add_patch(Ellipse((0.0, 0.0), 2 * k * a, 2 * k * b, angle=ang, fill=False, color="#0077bb",
                                 lw=1.0, ls=ls, label=f"{k}{st.SIGMA}"))
        if "error_rsw_km" in ep:
            e = -ep["error_rsw_km"]          # the truth relative to the estimate
            ax.plot(e[i], e[j], "+", color="k", ms=8, mew=1.2, label="truth")
            half = max(half, 1.1 * float(max(abs(e[i]), abs(e[j]))))
        ax.plot(0.0, 0.0, ".", color="#0077bb", ms=4)
        ax.set_xlim(-1.1 * half, 1.1 * half)
        ax.set_ylim(-1.1 * half, 1.1 * half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(f"{RSW[i]} (km)")
        ax.set_ylabel(f"{RSW[j]} (km)")
        ax.set_title(f"{RSW[i]}-{RSW[j]}: 1{st.SIGMA} {a:.3g} x {b:.3g} km", fontsize=7)
        ax.grid(alpha=0.3, lw=0.4)
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=3, frameon=False)
    fig.suptitle(st.title(inp, CAPTIONS["covariance_ellipses"]))
    return fig, stats


plot_covariance_ellipses = fg._drawn(figure_covariance_ellipses)


# ------------------------------------------------------------------ report.md


def _epoch_tdb(doc) -> str:
    from spintrack.filters.io import ccsds

    return ccsds.tdb_epoch(doc)


def _arc_lines(inp: OrbitInputs) -> list:
    """The RSW 1-sigma (and the error against the truth) at the arc's first, middle and last samples."""
    sig = rsw_sigmas(inp)
    err = position_errors(inp)
    n = inp.tau_s.size
    rows = sorted({0, n // 2, n - 1})
    head = "| TDB s after the epoch | sigma R (km) | sigma S (km) | sigma W (km) |"
    rule = "|---|---|---|---|"
    if err is not None:
        head += " error R (km) | error S (km) | error W (km) |"
        rule += "---|---|---|"
    lines = ["", "## Along the arc", "",
             "The position 1-sigma propagated with the transition matrix (file covariance, not scaled)"
             + (", and the estimate minus the truth" if err is not None else "") + ", in the RSW frame of the "
             "estimated state at each time.", "", head, rule]
    for k in rows:
        cells = [f"{inp.tau_s[k]:.0f}"] + [f"{v:.6g}" for v in sig[k]]
        if err is not None:
            cells += [f"{v:+.6g}" for v in err[k]]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def summary_markdown(inp: OrbitInputs, figures: dict, stats: dict) -> str:
    """``report.md`` of an orbit solution."""
    from spintrack.filters.io.orbit_solution import STATE_NAMES

    doc = inp.solution
    names = list(doc["parameters"])
    P_all = np.asarray(doc["covariance"], dtype=float)
    vf = doc.get("variance_factor")
    ep = epoch_statistics(inp)
    units = {k: ("km" if k.endswith("_km") else "km/s" if k.endswith("_km_s") else "us" if k.endswith("_us")
                 else "deg" if k.endswith("_deg") else "") for k in names}
    lines = [f"# spintrack report: {inp.tape_name}", "",
             f"Orbit solution (spintrack-orbit/1), method **{inp.method}**, frame {doc.get('frame', 'GCRS')}.", "",
             "## Summary", "", "| quantity | value |", "|---|---|",
             f"| epoch ({doc.get('time_scale', 'TDB')}, the solution's time scale) | {_epoch_tdb(doc)} TDB |",
             f"| epoch (UTC instant, as in the file) | {doc['epoch']} |"]
    arc = doc.get("arc_tdb_s")
    if arc is not None:
        lines.append(f"| arc | {arc[0]:.0f} to {arc[1]:.0f} TDB s after the epoch ({(arc[1] - arc[0]) / 3600:.2f} h) |")
    lines.append(f"| RMS residual | {doc['rms_residual_us']:.3f} {st.US} |" if doc.get("rms_residual_us") is not None
                 else "| RMS residual | - |")
    lines.append(f"| variance factor | {vf:.4f} |" if vf is not None else "| variance factor | - |")
    for k, label in (("n_used", "egress transits used"), ("iterations", "iterations")):
        if k in doc:
            lines.append(f"| {label} | {doc[k]} |")
    if inp.residuals is not None:
        lines.append(f"| nights | {len(set(inp.residuals['day']))} |")
        lines.append(f"| egress residuals in the file | {inp.residuals['residual_us'].size} |")
    if "converged" in doc:
        lines.append(f"| converged | {'yes' if doc['converged'] else 'NO'} ({doc.get('reason', '')}) |")
    for k in ("labels_from", "attitude_from", "force_model"):
        if k in doc:
            lines.append(f"| {k.replace('_', ' ')} | {doc[k]} |")
    lines += ["", "## State at the epoch", "",
              "The 1-sigma is that of the file's covariance (a-priori timing sigma); the scaled one is "
              "multiplied by the square root of the variance factor.", "",
              "| parameter | value | 1-sigma | scaled 1-sigma |", "|---|---|---|---|"]
    for i, k in enumerate(names):
        s = math.sqrt(max(P_all[i, i], 0.0))
        scaled = f"{s * math.sqrt(vf):.6g} {units[k]}" if vf is not None else "-"
        lines.append(f"| {k} | {float(doc['values'][i]):.6f} | {s:.6g} {units[k]} | {scaled} |")
    rs = ep["rsw_sigma_km"]
    lines += ["", "Position 1-sigma in the RSW frame of the epoch state: "
              + ", ".join(f"{RSW[k]} {rs[k]:.4g} km" for k in range(3)) + "."]
    if "covariance_ellipses" in stats:
        lines += ["", "| plane | 1-sigma semi-major (km) | 1-sigma semi-minor (km) | major axis angle (deg) |",
                  "|---|---|---|---|"]
        for plane, e in stats["covariance_ellipses"]["planes"].items():
            lines.append(f"| {plane} | {e['major_1sigma_km']:.4g} | {e['minor_1sigma_km']:.4g} | {e['angle_deg']:.1f} |")
    if inp.truth_epoch_state is not None:
        e = ep["error_rsw_km"]
        lines += ["", "## Against the truth", "",
                  f"Truth: {Path(str(inp.truth_path)).name}. Estimate minus truth at the epoch: "
                  f"|dr| = {ep['error_km']:.4g} km (R {e[0]:+.4g}, S {e[1]:+.4g}, W {e[2]:+.4g} km; "
                  + ", ".join(f"{RSW[k]} {e[k] / rs[k]:+.2f} sigma" for k in range(3))
                  + f"), |dv| = {ep['velocity_error_km_s'] * 1e3:.4g} m/s; position NEES "
                  f"{ep['nees_position']:.2f} (3 degrees of freedom, 95 % bounds 0.22-9.35)."]
        pe = stats.get("position_error") or {}
        if "error_rms_km" in pe:
            lines.append("Along the arc: " + "; ".join(
                f"{RSW[k]} RMS {pe['error_rms_km'][k]:.4g} km, max {pe['error_max_km'][k]:.4g} km, "
                f"inside 3-sigma {100 * pe['inside3'][k]:.0f} %" for k in range(3)) + ".")
    lines += _arc_lines(inp)
    table = residual_table(inp)
    if table:
        lines += ["", "## Egress residuals", "", f"| night | slit | n | mean ({st.US}) | RMS ({st.US}) |", "|---|---|---|---|---|"]
        for r in table:
            lines.append(f"| {r['night']} | {r['slit']} | {r['n']} | {r['mean_us']:+.3f} | {r['rms_us']:.3f} |")
    corr = doc.get("corrections_us") or []
    if corr:
        lines += ["", "## Time corrections", "", f"| day | slit | value ({st.US}) | 1{st.SIGMA} ({st.US}) |", "|---|---|---|---|"]
        for c in corr:
            sg = "-" if c.get("sigma") is None else f"{c['sigma']:.3f}"
            lines.append(f"| {c.get('day')} | {c.get('slit')} | {c.get('value', float('nan')):+.3f} | {sg} |")
    if inp.notes:
        lines += [""] + [f"- note: {n}" for n in inp.notes]
    lines += ["", "## Figures", ""]
    for name, (fname, caption) in figures.items():
        lines += [f"### {caption}", "", f"![{caption}]({fname})", ""]
    return "\n".join(lines) + "\n"


def build_report(inp: OrbitInputs, out_dir, progress=None, keep_figures=None) -> dict:
    """Draw the orbit figures into ``out_dir`` and write ``report.md`` (one set of outputs, as
    :func:`spintrack.filters.report.summary.build_report`)."""
    from spintrack.models.atomic import atomic_write, one_set

    out = Path(out_dir)
    out.mkdir(exist_ok=True)
    figures, stats = {}, {}
    todo = [("position_error", plot_position_error), ("covariance_ellipses", plot_covariance_ellipses)]
    if inp.residuals is not None and inp.residuals["residual_us"].size:
        todo.insert(0, ("egress_residuals", plot_egress_residuals))
    with one_set():
        for name, fn in todo:
            path = out / f"{name}.png"
            result = fn(inp, path, keep=keep_figures)
            figures[name] = (path.name, CAPTIONS[name])
            if result is not None:
                stats[name] = result
            if progress is not None:
                progress(1)
        text = summary_markdown(inp, figures, stats)
        with atomic_write(out / "report.md") as handle:
            handle.write(text)
    return {"figures": {k: out / v[0] for k, v in figures.items()}, "summary": out / "report.md", "stats": stats}


def figure_count(doc) -> int:
    return 3 if doc.get("egress_residuals") else 2


__all__ = ["OrbitInputs", "gather", "build_report", "is_orbit", "rsw_covariance", "ellipse_axes", "epoch_statistics",
           "position_errors", "rsw_sigmas", "residual_table"]
