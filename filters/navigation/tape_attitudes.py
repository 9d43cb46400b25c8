"""Which data sets' attitudes and which tapes ``spintrack navigate`` uses (issue 15).

Without ``--truth``, each tape is identified and each identified data set's attitude solved from its
stars (:func:`moon_rows_from_tape`); a set's solution is used for its Moon egresses only when it
converged, passes its chi-square test (:func:`set_variance_test`) and agrees with the a-priori axis and
its neighbours (:func:`check_set_attitudes`).  A tape with no usable set raises :class:`TapeUnusable`.
docs/probe-navigation.md ("Moon-limb navigation on real nights") has the thresholds and why.
Importing this module imports nothing but the standard library (the CLI's parser reads its constants).
"""
from __future__ import annotations

__all__ = ["AXIS_APRIORI_DEG", "AXIS_CONSENSUS_DEG", "CHI2_ALPHA", "MOON_REJECT_K", "MOON_REJECT_PASSES",
           "TapeUnusable", "set_variance_test", "variance_factor_interval", "check_set_attitudes",
           "moon_rows_from_tape"]

# Acceptance of a data set's attitude solution (docs/probe-navigation.md, "Which data sets are used").
AXIS_APRIORI_DEG = 3.0      # largest angle between a set's spin axis and the configured [apriori] axis
AXIS_CONSENSUS_DEG = 0.5    # largest angle between a set's axis and the median axis of its tape's sets
CHI2_ALPHA = 1e-3           # a set's chi-square test, and the orbit's variance-factor interval
MOON_REJECT_K = 3.0         # Moon egresses beyond k x RMS are rejected and the orbit re-solved
MOON_REJECT_PASSES = 3


class TapeUnusable(Exception):
    """A tape navigate cannot use (its identification failed, or none of its data sets passed): the
    tape is skipped with a warning while another tape is usable."""


def _axis_sep_deg(a, b) -> float:
    """The angle between two axes (any length): :func:`spintrack.models.frames.angular_separation_deg`."""
    from spintrack.models.frames import angular_separation_deg

    return float(angular_separation_deg(a, b))


def set_variance_test(sol, alpha: float):
    """``(variance factor, p)``: the upper-tail chi-square probability of a set's post-fit
    ``variance_factor x dof`` with ``dof = n_used - rank`` (scipy.stats.chi2); ``p < alpha``: the residuals
    are far above the configured timing sigma (a wrong identification fits badly)."""
    from scipy.stats import chi2

    dof = max(int(sol.n_used) - int(sol.rank["rank"]), 1)
    vf = float(sol.variance_factor)
    return vf, float(chi2.sf(vf * dof, dof))


def variance_factor_interval(dof: int, alpha: float):
    """The two-sided ``1 - alpha`` interval of a variance factor ``chi^2 / dof`` with ``dof`` degrees of
    freedom: ``(chi2.ppf(alpha/2, dof) / dof, chi2.ppf(1 - alpha/2, dof) / dof)``."""
    from scipy.stats import chi2

    dof = max(int(dof), 1)
    return float(chi2.ppf(alpha / 2.0, dof) / dof), float(chi2.ppf(1.0 - alpha / 2.0, dof) / dof)


def check_set_attitudes(entries, apriori_axis, axis_apriori_deg=AXIS_APRIORI_DEG,
                        axis_consensus_deg=AXIS_CONSENSUS_DEG) -> None:
    """Reject, in place, the solved sets of one tape whose spin axis is more than ``axis_apriori_deg``
    from ``apriori_axis`` (None: no such test) or more than ``axis_consensus_deg`` from its
    neighbours' consensus: the component-wise median of the axes of the tape's sets that passed the
    a-priori test (with three or more sets, a minority of wrong sets does not move it; with two that
    disagree, neither can be trusted and both go; one set alone has no neighbours).  ``entries``: dicts with ``"status"`` and, when solved,
    ``"_axis"``; a rejected entry gets ``status = "rejected"`` and its ``reason``."""
    import numpy as np

    ok = [e for e in entries if e["status"] == "solved"]
    for e in ok:
        if apriori_axis is not None:
            e["apriori_sep_deg"] = _axis_sep_deg(e["_axis"], apriori_axis)
            if e["apriori_sep_deg"] > axis_apriori_deg:
                e["status"], e["reason"] = "rejected", (f"spin axis {e['apriori_sep_deg']:.2f} deg from the a-priori "
                                                        f"axis (limit {axis_apriori_deg:g} deg)")
    ok = [e for e in ok if e["status"] == "solved"]
    if len(ok) < 2:
        return
    med = None if len(ok) == 2 else np.median(np.array([o["_axis"] for o in ok]), axis=0)
    for e in ok:
        ref = [o for o in ok if o is not e][0]["_axis"] if med is None else med
        e["consensus_sep_deg"] = _axis_sep_deg(e["_axis"], ref)
    for e in ok:
        if e["consensus_sep_deg"] > axis_consensus_deg:
            what = "the other set's axis" if len(ok) == 2 else f"the median axis of the tape's {len(ok)} sets"
            e["status"], e["reason"] = "rejected", (f"spin axis {e['consensus_sep_deg']:.2f} deg from {what} "
                                                    f"(limit {axis_consensus_deg:g} deg)")


def moon_rows_from_tape(path, tape, config, checks=None):
    """Moon egress rows of one tape: identification labels, per-set batch attitudes from the stars,
    kept only for the sets whose solution passes the checks (``checks``: dict of axis_apriori_deg,
    axis_consensus_deg, alpha; :func:`check_set_attitudes`, :func:`set_variance_test`).

    Raises :class:`TapeUnusable` when the tape's identification fails or none of its sets passes."""
    import numpy as np

    from spintrack.filters.estimation import batch, observations, parameters
    from spintrack.filters.identify.pipeline import _apriori_axis, identify_tape
    from spintrack.filters.identify.starting_values import starting_values
    from spintrack.models.attitude import FixedAxis
    from spintrack.models.errors import InputError
    from spintrack.models.frames import axis_to_ra_dec
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    checks = checks or {}
    alpha = float(checks.get("alpha", CHI2_ALPHA))
    free = list(config.solve.free)
    unknown = [f for f in free if f not in parameters.model_parameters(FixedAxis)]
    if unknown:
        raise InputError(config.path, None, f"[solve] free: unknown parameter(s) {', '.join(unknown)}")
    ident = identify_tape(tape, config)
    if not ident.identified:
        raise TapeUnusable(f"identification failed: {ident.reason or ident.status}")
    obs = observations.observations_from_labels(tape, ident.source, ident.slit, config, frame="ICRF")
    entries = []
    for rep in ident.sets:
        sid = int(rep["set"])
        if "attitude" not in rep:
            entries.append({"set": sid, "status": "rejected", "reason": rep["status"]})
            continue
        sel = obs.set_id == sid
        if int(sel.sum()) < len(free) + 3:
            entries.append({"set": sid, "status": "rejected", "reason": f"only {int(sel.sum())} star transits"})
            continue
        ident_set = type(ident)(ident.source, ident.slit, ident.period_s, dict(rep["attitude"]))
        start = starting_values(obs.select(sel), config, FixedAxis, ident_set, None, free)
        sol = batch.solve(obs.select(sel), start, free, sigma_us=config.sensor.transit_sigma_us, reject_k=2.0)
        e = {"set": sid, "status": "solved", "n_stars": int(sol.n_used), "rms_residual_us": float(sol.rms_residual_us)}
        entries.append(e)
        if not (bool(sol.converged) and np.all(np.isfinite([sol.parameters[k] for k in ATTITUDE_KEYS]))):
            e["status"], e["reason"] = "rejected", f"attitude not converged: {sol.termination}"
            continue
        e["_att"] = [float(sol.parameters[k]) for k in ATTITUDE_KEYS]
        e["_axis"] = np.asarray(FixedAxis.spin_axis(sol.parameters), dtype=float)
        ra, dec = axis_to_ra_dec(e["_axis"])
        e["axis_ra_deg"], e["axis_dec_deg"] = float(ra), float(dec)
        e["variance_factor"], e["chi2_p"] = set_variance_test(sol, alpha)
        if e["chi2_p"] < alpha:
            e["status"], e["reason"] = "rejected", (
                f"rms {sol.rms_residual_us:.1f} us against a timing sigma of {config.sensor.transit_sigma_us:g} us: "
                f"variance factor {e['variance_factor']:.2f}, chi-square p = {e['chi2_p']:.1e} < {alpha:g}")
    check_set_attitudes(entries, _apriori_axis(config), float(checks.get("axis_apriori_deg", AXIS_APRIORI_DEG)),
                        float(checks.get("axis_consensus_deg", AXIS_CONSENSUS_DEG)))
    atts = {e["set"]: e["_att"] for e in entries if e["status"] == "solved"}
    summary = [{k: v for k, v in e.items() if not k.startswith("_")} for e in entries]
    rows = []
    for i, (src, sl) in enumerate(zip(ident.source, ident.slit)):
        if src != "Moon" or tape.kind[i] != "pulse":
            continue
        sid = int(tape.set_id[i])
        if sid in atts and np.isfinite(tape.width[i]) and int(sl) in (1, 2, 3):
            rows.append((i, int(sl), sid, atts[sid]))
    info = {"attitude_from": "stars (batch per set)", "labels_from": "identification",
            "identification": ident.status, "sets": summary}
    if not rows:
        why = "; ".join(f"set {e['set']}: {e['reason']}" for e in summary if e["status"] != "solved")
        raise TapeUnusable(f"no data set with an accepted attitude and Moon egresses ({why or 'no sets'})")
    return rows, info
