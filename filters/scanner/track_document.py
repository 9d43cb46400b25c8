"""The ``spintrack-solution/1`` document of a sequential filter's pass (``spintrack track``, and each tape of
``spintrack campaign``): one writer, so a campaign's per-tape solution is the one ``track`` writes."""
from __future__ import annotations


def dropped_text(dropped: dict) -> str:
    """``"3 rows dropped: 2 not valid UTF-8, 1 isolated time jump"`` of :attr:`spintrack.filters.io.tape_reader.LiveRows.dropped`."""
    n = sum(dropped.values())
    return f"{n} row{'s' * (n != 1)} dropped: " + ", ".join(f"{v} {k}" for k, v in sorted(dropped.items()))


def solution_document(res, cons, epoch, config, layout, args, noise, dropped=None) -> dict:
    """The ``spintrack-solution/1`` document of a :class:`spintrack.filters.scanner.results.TrackResult`
    (smoothed when ``args.smooth``; ``args.filter`` names the filter), its consistency block ``cons``, the engine
    and process noise, and a warning when the model does not fit the pulses. The rows left out are counted (only when there are any):
    ``isolated_rows`` (isolated in time, :meth:`~spintrack.filters.scanner.tracker.Tracker.isolated`), ``blends``
    (pulses at a predicted blend of two sources on one slit, not used: :mod:`~spintrack.filters.scanner.blends`) and
    ``input_dropped`` (standard input's lines skipped, reason -> rows: ``dropped``, ``LiveRows.dropped``), each
    with a warning."""
    import numpy as np

    from spintrack.filters.estimation.parameters import model_parameters
    from spintrack.filters.io.solution import minimal_document

    use_smooth = args.smooth and res.smoothed_parameters is not None
    params = res.smoothed_parameters if use_smooth else res.parameters
    sigma = res.sigma(smoothed=use_smooth)
    identified = {}
    for u in res.updates:
        identified[(u.source, u.slit)] = identified.get((u.source, u.slit), 0) + 1
    y = np.array([u.innovation_s for u in res.updates]) * 1e6
    doc = minimal_document(epoch, params, frame=config.frame, method=args.filter + ("+rts" if use_smooth else ""),
                           sigma=sigma, free=layout.free, rms_residual_us=float(np.sqrt(np.mean(y ** 2))) if y.size else 0.0,
                           n_used=len(res.updates), n_pulses=res.n_pulses,
                           identified=[{"source": s, "slit": sl, "n": n} for (s, sl), n in
                                       sorted(identified.items(), key=lambda kv: (-kv[1], kv[0]))],
                           consistency=cons)
    doc["filter_parameters"] = {k: float(res.parameters[k]) for k in model_parameters()}
    doc["filter_sigma"] = res.sigma()
    doc["covariance"] = {"labels": list(layout.free),
                         "matrix": (res.smoothed_covariance if use_smooth else res.covariance).tolist()}
    if use_smooth:
        doc["smoothed"] = True
    doc["events"] = [{k: (float(v) if isinstance(v, (np.floating,)) else v) for k, v in e.items()} for e in res.events]
    doc["divergences"] = sum(1 for e in res.events if e["event"] == "divergence")
    doc["n_noise"] = res.n_noise
    doc["gentime_refreshes"] = res.n_refresh
    doc["engine"] = "scan"
    doc["process_noise"] = {"axis_arcsec_per_sqrt_h": noise.axis_arcsec_per_sqrt_h,
                            "slit_arcsec_per_sqrt_h": noise.slit_arcsec_per_sqrt_h}
    warnings = list(doc.get("warnings") or [])
    if doc["divergences"] >= 3 and len(res.updates) < 0.25 * max(res.n_pulses, 1):
        fixed_slits = [k for k in ("gamma_deg", "sigma_deg", "epsilon_deg") if k not in res.layout.free]
        hint = (f"; the slit angles {', '.join(fixed_slits)} are fixed at the configuration's nominal values: "
                f"try --free with sigma_deg,epsilon_deg") if fixed_slits else ""
        warnings.append(f"the model does not fit these pulses: {doc['divergences']} divergences, "
                        f"{len(res.updates)} of {res.n_pulses} pulses used (the windowed NIS rose above its bound "
                        f"after every re-acquisition){hint}")
    if res.n_isolated:
        doc["isolated_rows"] = int(res.n_isolated)
        warnings.append(f"{res.n_isolated} row(s) isolated in time left out (far from the rest of their data set)")
    if res.n_blends:
        doc["blends"] = int(res.n_blends)
    if dropped:
        doc["input_dropped"] = dict(sorted(dropped.items()))
        warnings.append(f"standard input: {dropped_text(dropped)}")
    if warnings:
        doc["warnings"] = warnings
    return doc
