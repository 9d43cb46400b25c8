"""Batch weighted least squares on transit times: SCAT and SCOOT (seed 001, Chapter 3).

The rows are :class:`~spintrack.filters.estimation.observations.Observations`
(identified transits, or Moore's sun/earth observations), each with a
residual in time (the first Newton step from the observed time to the
predicted event, :mod:`spintrack.filters.estimation.residual_kernels`) or,
for sun amplitudes, in cosine units; the parameters are those of
:func:`spintrack.filters.estimation.parameters.model_parameters`, laid out
and evaluated by :mod:`spintrack.filters.estimation.batch_problem`.

Estimation (Chapter 3 I.B and II.B, Appendix D):

* weighted Gauss-Newton, each step from the column-equilibrated normal
  equations, arrow-shaped (shared terms, per-set azimuth terms), accumulated
  set by set and solved by Schur complement
  (:mod:`~spintrack.filters.estimation.arrow_normal`: time and memory linear
  in the number of sets), with a Levenberg-Marquardt safeguard (the damping is
  only switched on when a Gauss-Newton step fails to lower the cost);
  converged when every parameter moves by less than ``xtol`` (1e-8) times
  its own 1-sigma; at most 50 iterations (ATTUD4);
* outlier loop: transits with ``|r| > reject_k * RMS`` (2 as SCAT) are
  dropped and the problem re-solved (``reject_passes`` times, 1 as SCAT);
* covariance ``(J^T W J)^-1`` with the a-priori timing sigma, and the same
  scaled by the post-fit variance factor (residual variance over sigma^2,
  corrected for the truncation of the residual distribution by the
  rejection, ``scipy.stats.truncnorm``); correlations;
* rank deficiency: singular values of the equilibrated Jacobian (each set's
  azimuth block, then the reduced shared matrix) below ``rcond`` times the
  largest are declared null; the step leaves those
  combinations at their starting values, their sigmas are reported as
  ``None`` and the null-space direction is named in ``rank`` and
  ``warnings`` (e.g. Gamma and sigma free with all stars in one narrow
  zenith band, the locus of Appendix D).

Azimuth terms refer to the tape epoch in every output, but each data set
is solved about its own mid time (see :mod:`~spintrack.filters.estimation.batch_problem`);
the conversion is linear and the covariance is carried through it exactly.

Second sensor model (Explorer XI, seed 000 Appendix IV): with
``model=ExplorerSpin`` the rows are Moore's observations, each with a
``kind`` (:data:`~spintrack.filters.estimation.observations.KIND_NAMES`).
Rows carry their own a-priori sigma (``Observations.sigma``: s for times,
cosine for amplitudes; the weight is its inverse square, Appendix IV
"Examination") and an ``extra`` vector (the Sun unit for earth rows); the
sensor calibration terms (``sun_gain``, ...) and ``earth_field_radius_deg``
are parameters of the problem. Rows are grouped by kind and each group runs
its own jitted kernel (the slit scanner is the one-group case, unchanged).
Residual statistics are reported per kind (``rms_by_kind``); rejection and
the variance factor work on residuals divided by their sigma.

Several data sets: :func:`solve` with ``joint=True`` fits per-set azimuth
terms with shared axis and slit terms; :func:`solve_per_set` solves each set
alone (Tables 3-VI, 4-III). :func:`format_summary` is the human summary of a
:class:`BatchSolution`.

>>> import numpy as np
>>> from spintrack.filters.estimation.observations import Observations
>>> from spintrack.models.sensors.slit_scanner import SlitScanner
>>> from spintrack.models.frames import ra_dec_to_axis
>>> truth = dict(xi1_deg=179.34, xi2_deg=-0.63, s0_deg=263.38, sdot_deg_s=636.94307,
...              sddot_deg_s2=0.0, sdddot_deg_s3=0.0, gamma_deg=-11.102, sigma_deg=84.204, epsilon_deg=0.383)
>>> stars = ra_dec_to_axis([10.0, 80.0, 150.0, 220.0, 300.0], [-25.0, -20.0, -30.0, -22.0, -28.0])
>>> tr = SlitScanner().predict_transits(truth, stars, 0.0, 5.0)
>>> obs = Observations(t=tr["t"], directions=stars[tr["source"]], slit=tr["slit"])
>>> start = dict(truth, xi1_deg=179.3, s0_deg=263.3)
>>> sol = solve(obs, start, ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"], reject_k=None)
>>> sol.converged, round(sol.parameters["xi1_deg"], 8), sol.rms_residual_us < 1e-3
(True, 179.34, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from spintrack.filters.estimation.arrow_normal import ArrowNormal
from spintrack.filters.estimation.batch_problem import Evaluator, Problem, subproblem
from spintrack.filters.estimation.observations import (KIND_EARTH_HORIZON, KIND_EARTH_TERMINATOR, KIND_NAMES,
                                                       KIND_SUN_AMPLITUDE, KIND_SUN_TIME, TIME_KINDS, Observations)
from spintrack.filters.estimation.parameters import chain_keys, is_slit_model
from spintrack.filters.estimation.rejection import reject_pass, variance_factor
from spintrack.models.attitude import FixedAxis

MAX_ITERATIONS = 50          # ATTUD4 (Chapter 3 I.B)
XTOL_SIGMA = 1e-8            # converged when every step < XTOL_SIGMA x its 1-sigma
# Rank: singular values of the weighted Jacobian with unit-norm columns. A
# combination with singular value below RCOND x the largest is determined
# more than 1,000 times worse than its parameters one at a time: at 30 us
# and ~600 transits that is a slit-angle sigma of degrees, far outside the
# linear regime (Gauss-Newton then crawls along the curved Gamma/sigma
# locus of Appendix D without converging). Such combinations are declared
# undetermined and held at their starting values.
RCOND = 1e-3
ILL_CONDITIONED = 100.0      # condition number worth a warning (correlations beyond ~0.9999)


# ------------------------------------------------------------------ result
@dataclass
class BatchSolution:
    """What :func:`solve` returns. Angles in degrees, rates per second, times in s.

    ``parameters``: every parameter of the model, azimuth terms referred to
    the tape epoch (joint solutions: those of the first set; every set's in
    ``set_terms``). ``sigma``: 1-sigma of each free parameter scaled by the
    post-fit variance factor (``None`` where not determined, see ``rank``);
    ``sigma_apriori``: from the a-priori timing sigma alone. ``covariance``
    (scaled) and ``covariance_apriori`` and ``correlation`` are over
    ``labels``. ``residual_us`` holds the final residual of every input
    observation (rejected ones included), ``used`` marks those in the fit.
    """

    model: str
    frame: str
    free: tuple
    labels: list
    parameters: dict
    sigma: dict
    sigma_apriori: dict
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    correlation: np.ndarray
    residual_us: np.ndarray
    used: np.ndarray
    rejected_rows: np.ndarray
    rms_residual_us: float
    n_used: int
    n_pulses: int
    variance_factor: float
    iterations: int
    converged: bool
    termination: str
    rank: dict
    warnings: list
    identified: list
    set_terms: list = field(default_factory=list)
    sigma_us: float = 30.0
    rejected: list = field(default_factory=list)   # [{row, set, source, slit, residual_us}]
    # per row, natural units (s for time rows, cosine for amplitude rows) and kind (KIND_NAMES)
    residual: np.ndarray | None = None
    kind: np.ndarray | None = None
    # {kind name: {"n_used", "rms", "unit", "sigma"}}; time kinds in ms, amplitudes in cosine units
    rms_by_kind: dict = field(default_factory=dict)


# ------------------------------------------------------------------ solver core
def _normal(ev: Evaluator, x, weights, rcond):
    """Residuals, the block (arrow) normal equations at ``x`` and the per-row Jacobian blocks (kept, so
    new weights need no new evaluation: :func:`_reweighted`)."""
    r, Js, Jc = ev.residuals_and_blocks(x)
    return r, _reweighted(ev, r, (Js, Jc), weights, rcond), (Js, Jc)


def _reweighted(ev: Evaluator, r, blocks, weights, rcond):
    """The normal equations of residuals ``r`` and Jacobian ``blocks`` under ``weights``."""
    return ArrowNormal(r, blocks[0], blocks[1], ev.p.group_of_row, weights, ev.p.n_groups, rcond)


def _gauss_newton(ev: Evaluator, x0, weights, max_iter, xtol, rcond, roundoff=1e-9, reweight=None,
                  reweight_first=False):
    """Weighted GN with an LM safeguard. Returns (x, r, normal equations, iterations, converged, reason,
    weights).

    Each step solves the column-equilibrated normal equations by Schur complement
    (:class:`~spintrack.filters.estimation.arrow_normal.ArrowNormal`: the per-set azimuth terms are
    eliminated, the shared step solved, the per-set steps back-substituted), over the directions kept
    by ``rcond``.

    ``reweight(r, weights) -> new weights or None`` (optional): the rejection of
    :func:`solve` done inside the iterations instead of a converged solve per
    rejection pass. It is called at the current point once a step is within
    one formal sigma in every component (the linear regime: the residuals
    there differ from those at the minimum by much less than their noise);
    when it changes the weights the normal equations are rebuilt at the same
    point and the iterations go on (no new evaluation); convergence needs a
    small step under weights that no longer change. ``reweight_first``: also at
    ``x0``, before the first step, until the weights no longer change (for a
    start that is the minimum of a nearby problem).

    A step is accepted when the cost decreases, or when the decrease the
    linear model predicts is below ``roundoff`` x cost: the cost of ~1,000
    residuals is only known to ~1e-11 relative, flat within ~1e-4 sigma of
    the minimum, so near convergence the (gradient-based) Gauss-Newton step
    is trusted instead of the cost comparison. Converged when every step
    component is below ``xtol`` times that parameter's formal 1-sigma."""
    x = np.array(x0, dtype=float)
    r, ne, blocks = _normal(ev, x, weights, rcond)
    while reweight is not None and reweight_first:
        new_w = reweight(r, weights)
        if new_w is None:
            break
        weights = new_w
        ne = _reweighted(ev, r, blocks, weights, rcond)
    cost = ne.cost
    lam = 0.0
    reason = "maximum iterations"
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        sig = ne.sigma()  # formal 1-sigma, unit weights
        accepted = False
        for _ in range(12):
            delta, predicted = ne.step(lam)
            x_new = x + delta
            r_new, ne_new, blocks_new = _normal(ev, x_new, weights, rcond)
            cost_new = ne_new.cost
            if np.isfinite(cost_new) and (cost_new <= cost or predicted <= roundoff * cost):
                accepted = True
                break
            lam = max(lam * 10.0, 1e-8)
        sig_ok = np.where(sig > 0, sig, np.inf)
        small = bool(np.all(np.abs(delta) <= xtol * sig_ok)) if delta.size else True
        linear = bool(np.all(np.abs(delta) <= sig_ok)) if delta.size else True
        if not accepted:
            if reweight is not None:
                new_w = reweight(r, weights)
                if new_w is not None:
                    weights = new_w
                    ne = _reweighted(ev, r, blocks, weights, rcond)
                    cost = ne.cost
                    lam = 0.0
                    continue
            converged = small
            reason = "steps below tolerance" if small else "step rejected (cost does not decrease)"
            break
        x, r, ne, blocks, cost = x_new, r_new, ne_new, blocks_new, cost_new
        lam = lam / 10.0 if lam > 1e-8 else 0.0
        if reweight is not None and linear:
            new_w = reweight(r, weights)
            if new_w is not None:
                weights = new_w
                ne = _reweighted(ev, r, blocks, weights, rcond)
                cost = ne.cost
                continue
        if small:
            converged, reason = True, f"steps below {xtol:g} sigma"
            break
    return x, r, ne, it, converged, reason, weights


def solve(observations: Observations, params0: Mapping, free: Sequence[str], model=FixedAxis,
          sigma_us: float = 30.0, reject_k: float | None = 2.0, reject_passes: int = 1,
          max_iter: int = MAX_ITERATIONS, joint: bool = False, xtol: float = XTOL_SIGMA, rcond: float = RCOND,
          newton_steps: int = 1, reject_at_start: bool = False) -> BatchSolution:
    """Weighted batch least squares of the ``free`` parameters on identified transits.

    ``params0``: starting (and fixed) values of every parameter of ``model``
    (degrees, seconds; azimuth terms referred to the tape epoch). ``free``:
    any subset of :func:`~spintrack.filters.estimation.parameters.model_parameters`. ``sigma_us``: a-priori timing
    sigma of one transit. ``reject_k``: reject ``|r| > reject_k * RMS`` and
    re-solve (None: no rejection). ``joint``: per-set azimuth terms with
    shared axis/slit terms. ``reject_at_start`` (sun/earth rows): the
    rejection also at ``params0``, for a start that is already the
    solution of a nearby problem (a later horizon/terminator pass).
    """
    obs = observations
    if len(obs) == 0:
        raise ValueError("no observations to solve")
    problem = Problem(model, obs, params0, free, joint)
    sigma_s = float(sigma_us) * 1e-6
    per_row = obs.sigma is not None
    row_sigma = obs.sigma if per_row else np.full(len(obs), sigma_s)
    if not is_slit_model(model) and not per_row:
        raise ValueError(f"model {model.name}: sun/earth rows need Observations.sigma (s or cosine units per row)")
    x = problem.x0()
    used = np.ones(len(obs), dtype=bool)
    threshold = None
    total_iter = 0
    passes = 0
    slit = is_slit_model(model)
    full_ev = None if slit else Evaluator(problem, obs, newton_steps)
    while True:
        if slit:
            sub = obs.select(used)
            sub_problem = problem if used.all() else subproblem(problem, obs, used)
            ev = Evaluator(sub_problem, sub, newton_steps)
            w = np.full(len(sub), 1.0 / sigma_s) if not per_row else 1.0 / row_sigma[used]
            x, r_used, ne, it, converged, reason, _ = _gauss_newton(ev, x, w, max_iter, xtol, rcond)
            full_ev = Evaluator(problem, obs, newton_steps)
            r_all = full_ev.residuals_and_blocks(x)[0]  # same compiled kernel as the iterations
        else:
            # rejected rows keep their place with zero weight: the row buckets of the compiled
            # kernels do not change between rejection passes, and the rejection runs inside the
            # iterations (_gauss_newton's reweight), not as one converged solve per pass
            state = {"passes": 0, "threshold": None}

            def reweight(r, w_cur):
                if reject_k is None or state["passes"] >= reject_passes:
                    return None
                cur = w_cur > 0
                z = r / row_sigma
                rms = float(np.sqrt(np.mean(z[cur] ** 2)))
                new = cur & (np.abs(z) <= reject_k * rms)
                if new.sum() == cur.sum():
                    return None
                state["passes"] += 1
                state["threshold"] = reject_k * rms
                return np.where(new, 1.0 / row_sigma, 0.0)

            w_all = np.where(used, 1.0 / row_sigma, 0.0)
            # (rejected rows have zero weight: they add nothing to the normal equations)
            x, r_all, ne, it, converged, reason, w_all = _gauss_newton(full_ev, x, w_all, max_iter, xtol, rcond,
                                                                      reweight=reweight,
                                                                      reweight_first=reject_at_start)
            used = w_all > 0
            threshold = state["threshold"]
            total_iter += it
            break
        total_iter += it
        if reject_k is None or passes >= reject_passes:
            break
        z = r_all / row_sigma if per_row else r_all     # mixed units: reject on residual / sigma
        new_used, new_threshold = reject_pass(z, used, reject_k)
        passes += 1
        if new_used.sum() == used.sum():
            break
        threshold = new_threshold
        used = new_used
    threshold_w = None if threshold is None else (threshold if per_row else threshold / sigma_s)
    return _finish(problem, obs, x, r_all, used, ne, row_sigma, threshold_w, total_iter, converged, reason,
                   rcond, sigma_us)


# ------------------------------------------------------------------ the solution at the optimum
def _finish(problem, obs, x, r_all, used, ne, row_sigma, threshold_w, iterations, converged, reason, rcond,
            sigma_us):
    """The :class:`BatchSolution` at ``x``: covariances, rank, epoch-referred sigmas, residual statistics."""
    # the normal equations' inverse over the determined subspace, carried to epoch-referred azimuth terms
    cov_apriori = ne.covariance(problem.epoch_transform_blocks())
    rank = ne.rank
    s, null_dirs = ne.spectrum()
    cond, weakest = ne.condition()
    n_used = int(used.sum())
    dof = n_used - rank
    r_w = r_all[used] / row_sigma[used]
    vf = variance_factor(r_w, dof, threshold_w)
    cov = cov_apriori * vf
    deficient = rank < problem.n_free
    warnings_out, null, undetermined = _rank_warnings(problem.labels, [v for _, v in null_dirs], weakest,
                                                      deficient, cond)
    if not converged:
        warnings_out.append(f"not converged after {iterations} iterations ({reason})")
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    sd_ap = np.sqrt(np.clip(np.diag(cov_apriori), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    if deficient:
        # the covariance of the determined subspace is a pseudo-inverse: parameters touching a null
        # direction have no meaningful sigma
        bad = np.array([lab in undetermined for lab in problem.labels])
        sd = np.where(bad, np.nan, sd)
        sd_ap = np.where(bad, np.nan, sd_ap)
    group0 = 0
    params = problem.epoch_parameters(x, group0)
    sigma, sigma_ap = _group_sigmas(problem, sd, sd_ap, group0)
    set_terms = _set_terms(problem, x, used, sd)
    if "s0_deg" in params:
        params["s0_deg"] = params["s0_deg"] % 360.0
        for e in set_terms:
            e["s0_deg"] = e["s0_deg"] % 360.0
    slit_rows = is_slit_model(problem.model)
    if slit_rows:
        identified, rms_by_kind = _identified_sources(obs, used), {}
    else:
        identified, rms_by_kind = _kind_statistics(obs, used, r_all, row_sigma)
    time_rows = np.isin(obs.kind, TIME_KINDS)
    residual_us = np.where(time_rows, r_all * 1e6, np.nan)
    rms_time = float(np.sqrt(np.mean(r_all[used & time_rows] ** 2)) * 1e6) if (used & time_rows).any() else float("nan")
    rank_info = {"rank": rank, "n_free": problem.n_free, "deficient": bool(deficient), "condition_number": cond,
                 "rcond": rcond, "singular_values": [float(v) for v in s], "null_space": null}
    return BatchSolution(
        model=problem.model.name, frame=obs.frame, free=problem.free, labels=list(problem.labels),
        parameters=params, sigma=sigma, sigma_apriori=sigma_ap, covariance=cov, covariance_apriori=cov_apriori,
        correlation=corr, residual_us=residual_us, used=used, rejected_rows=obs.row[~used],
        rms_residual_us=rms_time, n_used=n_used, n_pulses=int(obs.n_pulses),
        variance_factor=float(vf), iterations=int(iterations), converged=bool(converged), termination=reason,
        rank=rank_info, warnings=warnings_out, identified=identified, set_terms=set_terms, sigma_us=float(sigma_us),
        rejected=_rejected(obs, used, r_all, row_sigma, slit_rows),
        residual=r_all, kind=obs.kind.copy(), rms_by_kind=rms_by_kind)


def _rank_warnings(labels, null_dirs, weakest, deficient: bool, cond: float):
    """``(warnings, null-space combinations, labels in one)``: the combinations of the free parameters
    the transits do not determine (``null_dirs``, unit directions of the equilibrated problem), else
    the ``weakest`` one when ill conditioned."""
    warnings_out = []
    null = []
    undetermined = set()
    for v in null_dirs:
        comp = _components(labels, v)
        null.append(comp)
        undetermined.update(comp)
    if deficient:
        warnings_out.append(
            f"rank deficient: {len(null_dirs)} combination(s) of the free parameters are not "
            f"determined by these transits (condition number {cond:.3g}); left at their starting values: "
            + "; ".join(_combination(comp) for comp in null))
    elif cond > ILL_CONDITIONED:
        warnings_out.append(f"ill conditioned (condition number {cond:.3g}); weakest combination: "
                            + _combination(_components(labels, weakest)))
    return warnings_out, null, undetermined


def _components(labels, v) -> dict:
    """The components of a unit direction ``v`` over 0.05 by label, largest first (4 decimals)."""
    return {labels[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}


def _group_sigmas(problem, sd, sd_ap, group: int):
    """``({name: scaled 1-sigma}, {name: a-priori 1-sigma})`` of the shared free parameters and of
    ``group``'s azimuth terms (None where not determined)."""
    sigma, sigma_ap = {}, {}
    for i, lab in enumerate(problem.labels):
        key = lab.split("[")[0]
        if "[" in lab and not lab.endswith(f"[set {int(problem.group_ids[group])}]"):
            continue
        sigma[key] = None if not np.isfinite(sd[i]) else float(sd[i])
        sigma_ap[key] = None if not np.isfinite(sd_ap[i]) else float(sd_ap[i])
    return sigma, sigma_ap


def _set_terms(problem, x, used, sd) -> list:
    """Joint solutions: per data set its azimuth terms referred to the epoch, their sigmas, its rows used."""
    set_terms = []
    if problem.n_groups > 1:
        for gi, sid in enumerate(problem.group_ids):
            pg = problem.epoch_parameters(x, gi)
            entry = {"set": int(sid), "t_ref_s": float(problem.t_ref[gi]), "n_used": int(used[problem.group_of_row == gi].sum())}
            for k in chain_keys(problem.model):
                entry[k] = pg[k]
                if k in problem.chain_free:
                    c = problem.column_of(gi, k)
                    entry[f"sigma_{k}"] = None if not np.isfinite(sd[c]) else float(sd[c])
            set_terms.append(entry)
    return set_terms


def _identified_sources(obs, used) -> list:
    """Slit transits: the (source, slit) pairs used, most transits first."""
    used_sources = {}
    for name, sl, u in zip(obs.source, obs.slit, used):
        if u:
            used_sources[(name, int(sl))] = used_sources.get((name, int(sl)), 0) + 1
    return [{"source": s, "slit": sl, "n": n} for (s, sl), n in sorted(used_sources.items(), key=lambda kv: (-kv[1], kv[0]))]


def _kind_statistics(obs, used, r_all, row_sigma):
    """Sun/earth rows: ``(identified, rms_by_kind)``, the rows used per source and the residual RMS per
    kind (time kinds in ms, amplitudes in cosine units)."""
    identified = []
    rms_by_kind = {}
    for code, name in KIND_NAMES.items():
        rows_k = (obs.kind == code)
        if not rows_k.any():
            continue
        uk = rows_k & used
        is_time = code in TIME_KINDS
        scale = 1e3 if is_time else 1.0
        rms_by_kind[name] = {"n": int(rows_k.sum()), "n_used": int(uk.sum()),
                             "rms": float(np.sqrt(np.mean(r_all[uk] ** 2)) * scale) if uk.any() else None,
                             "sigma": float(np.sqrt(np.mean(row_sigma[rows_k] ** 2)) * scale),
                             "unit": "ms" if is_time else "cosine"}
        if code != KIND_SUN_AMPLITUDE:
            identified.append({"source": {KIND_SUN_TIME: "Sun", KIND_EARTH_HORIZON: "Earth horizon",
                                          KIND_EARTH_TERMINATOR: "Earth terminator"}.get(code, name),
                               "slit": 0, "n": int(uk.sum())})
    return identified, rms_by_kind


def _rejected(obs, used, r_all, row_sigma, slit_rows: bool) -> list:
    """One entry per rejected row: tape row, set, source, and slit and residual (us), or kind and residual."""
    return [{"row": int(obs.row[i]), "set": int(obs.set_id[i]), "source": obs.source[i], "slit": int(obs.slit[i]),
             "residual_us": float(r_all[i] * 1e6)} if slit_rows else
            {"row": int(obs.row[i]), "set": int(obs.set_id[i]), "source": obs.source[i],
             "kind": KIND_NAMES[int(obs.kind[i])], "residual": float(r_all[i]),
             "residual_sigma": float(r_all[i] / row_sigma[i])} for i in np.flatnonzero(~used)]


def solve_per_set(observations: Observations, params0: Mapping, free: Sequence[str], **kwargs) -> dict:
    """:func:`solve` on each data set alone: ``{set number: BatchSolution}``."""
    out = {}
    for sid in observations.sets():
        out[sid] = solve(observations.select(observations.set_id == sid), params0, free, **kwargs)
    return out


# ------------------------------------------------------------------ summary
AZIMUTH_TAYLOR = {"s0_deg": 0, "sdot_deg_s": 1, "sddot_deg_s2": 2, "sdddot_deg_s3": 3}


def azimuth_sigma_at(sol: BatchSolution, t_s: float) -> float | None:
    """1-sigma (deg) of the spin azimuth s(t_s) = s0 + sdot t + sddot t^2/2 + sdddot t^3/6: sqrt(J C J^T)
    with J = ds(t_s)/d(free parameters) and C the solution's (scaled) covariance; None if s0 is not free or
    a term it needs is undetermined."""
    labels = list(sol.labels)
    if "s0_deg" not in labels:
        return None
    J = np.zeros(len(labels))
    for k, n in AZIMUTH_TAYLOR.items():
        if k in labels:
            J[labels.index(k)] = float(t_s) ** n / math.factorial(n)
    idx = np.flatnonzero(J)
    C = np.asarray(sol.covariance, dtype=float)[np.ix_(idx, idx)]
    if not np.all(np.isfinite(C)):
        return None
    return float(math.sqrt(max(float(J[idx] @ C @ J[idx]), 0.0)))


def axis_ra_dec_sigma(params: Mapping, labels: Sequence[str] = (), covariance=None):
    """``(ra, dec, sigma_ra cos(dec), sigma_dec)`` in deg of the spin axis at the epoch, derived from
    ``xi1_deg``, ``xi2_deg`` of ``params``; the sigmas propagated from their block of ``covariance``
    (over ``labels``) by central differences (None where neither is in ``labels`` or undetermined)."""
    from spintrack.models.frames import axis_to_ra_dec, spin_axis

    p = {k: float(params[k]) for k in ("xi1_deg", "xi2_deg")}
    labels = list(labels)

    def ra_dec(x1, x2):
        ra, dec = axis_to_ra_dec(spin_axis(x1, x2))
        return np.array([float(ra), float(dec)])

    ra, dec = ra_dec(p["xi1_deg"], p["xi2_deg"])
    keys = [k for k in ("xi1_deg", "xi2_deg") if k in labels]
    if not keys or covariance is None:
        return float(ra), float(dec), None, None
    h = 1e-6
    J = np.zeros((2, len(keys)))
    for j, k in enumerate(keys):
        plus, minus = dict(p), dict(p)
        plus[k] += h
        minus[k] -= h
        d = ra_dec(plus["xi1_deg"], plus["xi2_deg"]) - ra_dec(minus["xi1_deg"], minus["xi2_deg"])
        d[0] = (d[0] + 180.0) % 360.0 - 180.0
        J[:, j] = d / (2 * h)
    idx = [labels.index(k) for k in keys]
    C = np.array([[np.nan if v is None else v for v in row] for row in np.asarray(covariance, dtype=object)],
                 dtype=float)[np.ix_(idx, idx)]
    if not np.all(np.isfinite(C)):
        return float(ra), float(dec), None, None
    V = J @ C @ J.T
    return (float(ra), float(dec), float(math.sqrt(max(V[0, 0], 0.0)) * math.cos(math.radians(dec))),
            float(math.sqrt(max(V[1, 1], 0.0))))


def unique_rows(rows) -> list:
    """Tape rows in their order, each once (a spike gives a sun-time and an amplitude observation)."""
    seen, out = set(), []
    for r in rows:
        r = int(r)
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


def format_summary(sol: BatchSolution, title: str = "batch solution", own_epoch_s: float | None = None,
                   pulses_of: str = "pulses") -> str:
    """Human summary: parameters with 1-sigma in arcsec (rates arcsec/s^n), the spin axis's RA/Dec derived
    from xi1, xi2, RMS, sources, rejections. ``own_epoch_s``: also print the 1-sigma of the azimuth at that
    time (a data set's own mid time) beside the tape-epoch s0 sigma; ``pulses_of``: what the pulse count is
    of (e.g. "pulses in set 3")."""
    lines = [f"{title}: model {sol.model}, frame {sol.frame}, {sol.iterations} iterations, "
             f"{'converged' if sol.converged else 'NOT converged'} ({sol.termination})"]
    width = max([len(k) for k in sol.parameters] + [len(k) for k in sol.rms_by_kind] + [14])
    rate = sol.parameters.get("sdot_deg_s", 636.9)
    for k, v in sol.parameters.items():
        if k in sol.free:
            s = sol.sigma.get(k)
            s_txt = "undetermined" if s is None else f"+- {s * 3600:.3f} arcsec" + _unit_suffix(k)
            if k in ("s0_deg", "psi0_deg", "phi0_deg") and s is not None and "sdot_deg_s" in sol.parameters:
                s_txt += f" ({s / rate * 1e6:.1f} us)"
                own = azimuth_sigma_at(sol, own_epoch_s) if own_epoch_s is not None and k == "s0_deg" else None
                if own is not None:
                    s_txt += (f"; s(t) at the set's own epoch t = {own_epoch_s:.1f} s: +- {own * 3600:.3f} arcsec "
                              f"({own / rate * 1e6:.1f} us)")
            lines.append(f"  {k:{width}s} {v:16.8f}  {s_txt}")
        else:
            lines.append(f"  {k:{width}s} {v:16.8f}  (fixed)")
    if "xi1_deg" in sol.parameters and "xi2_deg" in sol.parameters:
        ra, dec, s_ra, s_dec = axis_ra_dec_sigma(sol.parameters, sol.labels, sol.covariance)
        ra_txt = "" if s_ra is None else f"+- {s_ra * 3600:.3f} arcsec (RA x cos dec); "
        dec_txt = "" if s_dec is None else f"+- {s_dec * 3600:.3f} arcsec; "
        lines.append(f"  {'ra_deg':{width}s} {ra:16.8f}  {ra_txt}derived from xi1, xi2 (spin axis at the epoch)")
        lines.append(f"  {'dec_deg':{width}s} {dec:16.8f}  {dec_txt}derived from xi1, xi2")
    if sol.rms_by_kind:
        for name, e in sol.rms_by_kind.items():
            rms_txt = "-" if e["rms"] is None else f"{e['rms']:.4g}"
            lines.append(f"  {name:{width}s} RMS {rms_txt} {e['unit']} (a priori {e['sigma']:.4g} {e['unit']}); "
                         f"{e['n_used']} used of {e['n']}")
        lines.append(f"  variance factor {sol.variance_factor:.3f}; {sol.n_used} observations used")
    else:
        lines.append(f"  RMS residual {sol.rms_residual_us:.1f} us (a priori {sol.sigma_us:.1f} us, variance factor "
                     f"{sol.variance_factor:.3f}); {sol.n_used} transits used of {sol.n_pulses} {pulses_of}")
    stars = sorted({d["source"] for d in sol.identified})
    if sol.rms_by_kind:
        lines.append("  " + ", ".join(f"{d['source']}: {d['n']}" for d in sol.identified))
    else:
        lines.append(f"  sources used ({len(stars)}): {', '.join(stars)}")
    rows = unique_rows(sol.rejected_rows)
    n_rej = len(sol.rejected_rows)
    what = "observations" if sol.rms_by_kind else "transits"
    plural = "s" if len(rows) != 1 else ""
    lines.append(f"  rejected {what}: {n_rej}" + (f" on {len(rows)} tape row{plural}" if len(rows) != n_rej else "")
                 + (f" (tape row{plural} {', '.join(str(r) for r in rows[:12])}" + (" ..." if len(rows) > 12 else "")
                    + ")" if rows else ""))
    for w in sol.warnings:
        lines.append(f"  WARNING: {w}")
    return "\n".join(lines)


def _combination(comp: dict) -> str:
    return " ".join(f"{c:+.3f} {k}" for k, c in comp.items())


def _unit_suffix(key: str) -> str:
    if key.endswith("_deg_s"):
        return "/s"
    if key.endswith("_deg_s2"):
        return "/s^2"
    if key.endswith("_deg_s3"):
        return "/s^3"
    return ""
