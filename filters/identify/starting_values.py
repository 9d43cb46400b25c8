"""Starting values of the batch solution: the identification's attitude, else the a-priori axis."""
from __future__ import annotations


def starting_values(obs, config, model, ident, rotation, free):
    """Starting parameters (epoch-referred, in the output frame)."""
    from spintrack.models.errors import InputError
    from spintrack.models.attitude import fixed_axis_in_frame

    slit = config.slit_parameters()
    if ident is not None and ident.attitude:
        att = {k: float(v) for k, v in ident.attitude.items() if k not in ("ra_deg", "dec_deg")}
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
