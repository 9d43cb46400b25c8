"""The campaign's result table: its rows (built on the worker from one task's results) and its files.

One row per tape (``level = "tape"``) and one per data set (``level = "set"``), in task order then set
order. Columns (docs/campaigns.md lists them with units): the task (``key``, ``tape``, ``scenario``,
``seed``), ``set``, ``epoch`` (the tape epoch, which every parameter refers to) and ``t_mid_s`` (a data
set's middle, s after the epoch), ``status`` (``ok``/``failed``) and ``reason``; counts (``n_rows``,
``n_pulses``, ``n_labelled``, ``solve_n_used``, ``solve_n_rejected``, ``track_n_used``, ``track_blends``,
``track_divergences``); for each stage and each free parameter P ``solve_P`` / ``track_P`` and
``..._sigma``, ``solve_rms_us``, ``track_rms_us``, ``track_nis_mean`` with its 95 % bounds
(``track_nis_low``/``_high``, and the gated ones); for a simulation ``truth_P`` and
``solve_P_err_sigma`` / ``track_P_err_sigma`` ((estimate - truth) / sigma, the azimuth wrapped to
[-180, 180) deg). :func:`write_table` writes ``campaign.parquet`` (pyarrow) and ``campaign.csv``
together, atomically (:class:`spintrack.models.atomic.OutputSet`).
"""
from __future__ import annotations

import math

FIRST = ("level", "key", "tape", "scenario", "seed", "set", "epoch", "t_mid_s", "status", "reason")


def _wrap(name: str, error: float) -> float:
    return (error + 180.0) % 360.0 - 180.0 if name == "s0_deg" else error


def _estimates(row: dict, prefix: str, params: dict, sigma: dict, truth: dict | None) -> None:
    for name in sigma:
        value, s = float(params[name]), float(sigma[name])
        row[f"{prefix}_{name}"], row[f"{prefix}_{name}_sigma"] = value, s
        if truth is not None and name in truth:
            row[f"truth_{name}"] = truth[name]
            row[f"{prefix}_{name}_err_sigma"] = _wrap(name, value - truth[name]) / s if s > 0 else None


def _base(task, tape, level: str, set_id=None) -> dict:
    return {"level": level, "key": task.key, "tape": task.name, "scenario": task.scenario and task.name.split(" seed")[0],
            "seed": task.seed, "set": set_id, "epoch": tape.epoch if tape is not None else None, "t_mid_s": None}


def _nis(row: dict, updates, prefix: str = "track") -> None:
    import numpy as np

    from spintrack.filters.estimation.consistency import nis_summary

    nis = np.array([u.nis for u in updates])
    if not nis.size:
        return
    s = nis_summary(nis, 1, 100, [u.nis_limit for u in updates])
    row[f"{prefix}_nis_mean"] = s["nis_mean"]
    row[f"{prefix}_nis_low"], row[f"{prefix}_nis_high"] = s["nis_bounds95"]
    gated = s.get("nis_gated_bounds95") or (None, None)
    row[f"{prefix}_nis_gated_low"], row[f"{prefix}_nis_gated_high"] = gated
    y = np.array([u.innovation_s for u in updates]) * 1e6
    row[f"{prefix}_rms_us"] = float(np.sqrt(np.mean(y ** 2)))


def task_rows(task, tape, ident, solved, tracked, truth) -> list:
    """The rows of a finished task: its tape's, then one per data set."""
    import numpy as np

    pulse = np.asarray(tape.kind) == "pulse"
    top = {**_base(task, tape, "tape"), "status": "ok", "reason": "", "n_rows": len(tape),
           "n_pulses": int(pulse.sum())}
    sets = sorted({int(s) for s in np.unique(tape.set_id)})
    rows = {sid: {**_base(task, tape, "set", sid), "status": "ok", "reason": "",
                  "n_rows": int((tape.set_id == sid).sum()), "n_pulses": int((pulse & (tape.set_id == sid)).sum())}
            for sid in sets}
    for sid, row in rows.items():
        t = np.asarray(tape.t)[tape.set_id == sid]
        row["t_mid_s"] = 0.5 * (float(t.min()) + float(t.max())) if t.size else None
    if ident is not None:
        labelled = np.array([bool(s) for s in ident.source])
        top.update(identify_status=ident.status, n_labelled=int(labelled.sum()), period_s=ident.period_s)
        for sid, row in rows.items():
            row["n_labelled"] = int((labelled & (tape.set_id == sid)).sum())
    if solved is not None:
        sol, per, _ = solved
        for row, s in [(top, sol)] + [(rows[int(k)], v) for k, v in per.items() if int(k) in rows]:
            _estimates(row, "solve", s.parameters, s.sigma, truth)
            row.update(solve_rms_us=s.rms_residual_us, solve_n_used=s.n_used, solve_n_rejected=len(s.rejected_rows),
                       solve_converged=bool(s.converged), solve_free=",".join(s.free))
    if tracked is not None:
        res, cons, doc = tracked
        _estimates(top, "track", doc["parameters"], doc["sigma"], truth)
        _nis(top, res.updates)
        top.update(track_n_used=len(res.updates), track_blends=int(res.n_blends),
                   track_divergences=int(doc["divergences"]), track_nees_mean=cons.get("nees_mean"),
                   track_method=doc["method"])
        blend_sets = np.asarray(tape.set_id)[list(res.blend_rows)] if res.n_blends else np.array([], int)
        for sid, row in rows.items():
            mine = [u for u in res.updates if u.set_id == sid]
            _nis(row, mine)
            row.update(track_n_used=len(mine), track_blends=int((blend_sets == sid).sum()))
    return [top] + [rows[s] for s in sets]


def failed_rows(task, tape, reason: str) -> list:
    """The one row of a failed task (its tape's)."""
    row = {**_base(task, tape, "tape"), "status": "failed", "reason": reason}
    if tape is not None:
        row["n_rows"] = len(tape)
    return [row]


def columns(rows) -> list:
    """Every column of ``rows`` in a fixed order: :data:`FIRST`, then the others in order of appearance."""
    seen = dict.fromkeys(FIRST)
    for row in rows:
        seen.update(dict.fromkeys(row))
    return list(seen)


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def arrow_table(rows):
    """The rows as a ``pyarrow.Table`` (missing values null; float64 for every number but counts)."""
    import pyarrow as pa

    names = columns(rows)
    data = {n: [_clean(r.get(n)) for r in rows] for n in names}
    fields = []
    for n in names:
        values = [v for v in data[n] if v is not None]
        if values and all(isinstance(v, bool) for v in values):
            kind = pa.bool_()
        elif values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            kind = pa.int64()
        elif values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            kind = pa.float64()
            data[n] = [None if v is None else float(v) for v in data[n]]
        else:
            kind = pa.string()
            data[n] = [None if v is None else str(v) for v in data[n]]
        fields.append(pa.field(n, kind))
    return pa.table(data, schema=pa.schema(fields))


def write_table(folder, rows) -> tuple:
    """``folder/campaign.parquet`` and ``folder/campaign.csv``, written together (both or neither)."""
    import io
    from pathlib import Path

    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    from spintrack.models.atomic import OutputSet

    table = arrow_table(rows)
    parquet, csv = Path(folder) / "campaign.parquet", Path(folder) / "campaign.csv"
    text = io.BytesIO()
    pacsv.write_csv(table, text)
    outputs = OutputSet()
    try:
        with outputs.open(parquet, "wb") as handle:
            pq.write_table(table, handle)
        with outputs.open(csv, "wb") as handle:
            handle.write(text.getvalue())
    except BaseException:
        outputs.discard()
        raise
    outputs.commit()
    return parquet, csv
