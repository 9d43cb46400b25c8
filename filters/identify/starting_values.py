"""Starting values of the batch solution: the identification's attitude, else the a-priori axis.

On a tape of many data sets the best set's azimuth polynomial, extrapolated, misses the other sets
(the eclipse spin-up of Table 3-VI: s̈ = 1.4e-4 °/s², s⃛ = 2.2e-9 °/s³ on Day 269 move the azimuth
by 0.27° of s⃛ alone over 15 minutes): :func:`azimuth_history_start` then fits the polynomial
s(t) = s0 + ṡ t + s̈ t²/2 + s⃛ t³/6 (seed 001, Ch. 3 I.A) to every identified set's own azimuth
and rate, unwrapped set to set.
"""
from __future__ import annotations

# the best set's polynomial is replaced when it misses another identified set's azimuth by more than this
HISTORY_MISMATCH_DEG = 0.5


def azimuth_history_start(obs, ident, att):
    """``att`` with s0, ṡ, s̈, s⃛ fitted to the identified sets' azimuths and rates at their mid times
    (``obs.set_id``, ``obs.t``; identification-frame set attitudes ``ident.sets[k]["attitude"]``), or
    ``att`` unchanged when fewer than two sets are identified or the best set's polynomial already
    meets every set within ``HISTORY_MISMATCH_DEG``.  Weighted least squares with 0.02° on an azimuth
    and 2e-4 °/s on a rate (a set's own fit is better than both); the degree is at most 3 and at most
    the number of sets - 1.

    >>> import types, numpy as np
    >>> truth = dict(s0_deg=10.0, sdot_deg_s=637.0, sddot_deg_s2=1.4e-4, sdddot_deg_s3=2.2e-9)
    >>> from spintrack.models.attitude import FixedAxis
    >>> sets, t, sid = [], [], []
    >>> for k, tm in enumerate((7.0, 300.0, 600.0, 900.0)):
    ...     s_m, r_m = float(FixedAxis.azimuth_deg(truth, tm)), float(FixedAxis.spin_rate_deg_s(truth, tm))
    ...     sets.append({"set": k + 1, "attitude": dict(s0_deg=(s_m - r_m * tm) % 360.0, sdot_deg_s=r_m)})
    ...     t += [tm - 7.0, tm + 7.0]; sid += [k + 1, k + 1]
    >>> obs = types.SimpleNamespace(t=np.array(t), set_id=np.array(sid))
    >>> ident = types.SimpleNamespace(sets=sets)
    >>> fit = azimuth_history_start(obs, ident, dict(sets[0]["attitude"], sddot_deg_s2=0.0, sdddot_deg_s3=0.0))
    >>> round(fit["sddot_deg_s2"] / 1.4e-4, 3), round(fit["sdddot_deg_s3"] / 2.2e-9, 2), round(fit["s0_deg"], 4)
    (1.0, 1.0, 10.0)
    """
    import numpy as np

    from spintrack.models.attitude import FixedAxis

    rows = []
    for rep in ident.sets:
        sel = obs.set_id == rep.get("set")
        if "attitude" not in rep or not np.any(sel):
            continue
        tm = 0.5 * (float(np.min(obs.t[sel])) + float(np.max(obs.t[sel])))
        a = rep["attitude"]
        rows.append((tm, float(FixedAxis.azimuth_deg(a, tm)), float(FixedAxis.spin_rate_deg_s(a, tm))))
    if len(rows) < 2:
        return att
    t, phase, rate = (np.array(c) for c in zip(*sorted(rows)))
    wrap = lambda x: (x + 180.0) % 360.0 - 180.0          # noqa: E731
    if np.max(np.abs(wrap(np.asarray(FixedAxis.azimuth_deg(att, t)) - phase))) <= HISTORY_MISMATCH_DEG:
        return att
    S = phase.copy()
    for j in range(1, t.size):                  # unwrap: trapezoid of the two rates across the gap
        guess = S[j - 1] + 0.5 * (rate[j - 1] + rate[j]) * (t[j] - t[j - 1])
        S[j] = guess + wrap(phase[j] - guess)
    degree = min(3, t.size - 1)
    powers = np.arange(degree + 1)
    fact = np.array([1.0, 1.0, 2.0, 6.0])[:degree + 1]
    A_phase = t[:, None] ** powers / fact
    A_rate = np.where(powers > 0, powers * t[:, None] ** np.maximum(powers - 1, 0), 0.0) / fact
    A = np.vstack([A_phase / 0.02, A_rate / 2e-4])
    b = np.concatenate([S / 0.02, rate / 2e-4])
    scale = np.linalg.norm(A, axis=0)
    coef = np.linalg.lstsq(A / scale, b, rcond=None)[0] / scale
    out = dict(att)
    for k, name in enumerate(("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3")):
        out[name] = float(coef[k] % 360.0) if k == 0 else (float(coef[k]) if k <= degree else 0.0)
    return out


def starting_values(obs, config, model, ident, rotation, free, azimuth_history=False):
    """Starting parameters (epoch-referred, in the output frame).  With ``azimuth_history`` (the batch
    over a whole tape) the azimuth polynomial comes from every identified set
    (:func:`azimuth_history_start`)."""
    from spintrack.models.errors import InputError
    from spintrack.models.attitude import fixed_axis_in_frame

    slit = config.slit_parameters()
    if ident is not None and ident.attitude:
        att = {k: float(v) for k, v in ident.attitude.items() if k not in ("ra_deg", "dec_deg")}
        if azimuth_history and getattr(ident, "sets", None):
            att = azimuth_history_start(obs, ident, att)
        if rotation is not None:
            att = fixed_axis_in_frame(att, rotation)
    else:
        ap = config.apriori
        if ap is None or ap.spin_axis_ra_deg is None:
            raise InputError(config.path, None, "no starting attitude: labels were given without identification, "
                                                "so the configuration needs [apriori] spin_axis_ra_deg/dec_deg")
        from spintrack.filters.estimation.observations import initial_azimuth
        from spintrack.models.frames import ra_dec_to_axis, xi_from_axis
        import numpy as np

        axis = ra_dec_to_axis(ap.spin_axis_ra_deg, ap.spin_axis_dec_deg)
        if rotation is not None:
            axis = np.asarray(rotation) @ axis
        xi1, xi2 = xi_from_axis(axis)
        att = dict(xi1_deg=float(xi1), xi2_deg=float(xi2), sddot_deg_s2=0.0, sdddot_deg_s3=0.0)
        s = config.search
        att.update(initial_azimuth(obs, {**att, **slit}, 360.0 / s.period_max_s, 360.0 / s.period_min_s,
                                   optical_axis_offset_deg=config.sensor.optical_axis_offset_deg))
    # fixed parameters at their configured values; free ones start from identification where it has them
    start = dict(att)
    for k, v in slit.items():
        start[k] = float(att[k]) if (k in free and k in att) else float(v)
    if model.name == "precessional":
        start = dict(start, theta_deg=0.0, psi0_deg=0.0, psidot_deg_s=0.0, phi0_deg=start["s0_deg"],
                     phidot_deg_s=start["sdot_deg_s"])
    return start
