"""The joint solution by Schur complement (issue 19) against an independent dense weighted least squares.

The solver never forms the full Jacobian: it accumulates the arrow-shaped normal equations set by set
and eliminates the per-set azimuth terms (filters/estimation/arrow_normal.py). The reference here is the
textbook dense solution, computed in the test with numpy on the full Jacobian of the problem's own
residual function (``Evaluator.residuals_and_jacobian``, itself checked against central differences of
``Evaluator.residuals``): Gauss-Newton steps by ``np.linalg.lstsq`` from the same start, covariance
``T (J^T W J)^-1 T^T`` (``T``: the epoch transform of the azimuth terms), the condition number and the
null directions from ``np.linalg.svd`` of the column-equilibrated weighted Jacobian.
"""
import dataclasses

import numpy as np
import pytest

from spintrack.filters.estimation import batch, observations
from spintrack.filters.estimation.batch_problem import Evaluator, Problem, subproblem
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.simulation import simulation_to_tape
from spintrack.models.attitude import FixedAxis
from spintrack.models.frames import H_matrix
from spintrack.models.paths import data_dir
from spintrack.models.sensors.slit_scanner import SlitScanner
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "gamma_deg"]
SIGMA_US = 30.0


def _wrap(d):
    return (d + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def three_sets():
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=3)
    sim = simulate(scenario, 1919)
    obs = observations.observations_from_labels(simulation_to_tape(scenario, sim), sim.source, sim.slit,
                                                load_config(CONFIG))
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.03, xi2_deg=truth["xi2_deg"] - 0.03,
                 s0_deg=truth["s0_deg"] + 0.03, sigma_deg=truth["sigma_deg"] + 0.01)
    sol = batch.solve(obs, start, FREE, joint=True, sigma_us=SIGMA_US)   # rejection at 2 x RMS, as SCAT
    return obs, start, sol


def _dense_reference(obs, start, used, free, sigma_us=SIGMA_US, model=FixedAxis):
    """Dense weighted Gauss-Newton on the rows ``used``: ``(problem, x, J, A, cov_epoch)``."""
    problem = Problem(model, obs, start, free, joint=True)
    sub_problem = subproblem(problem, obs, used) if not used.all() else problem
    ev = Evaluator(sub_problem, obs.select(used))
    w = 1.0 / (sigma_us * 1e-6)
    x = problem.x0()
    for _ in range(30):
        r, J = ev.residuals_and_jacobian(x)
        delta = np.linalg.lstsq(w * J, -w * r, rcond=None)[0]
        x = x + delta
        sd = np.sqrt(np.diag(np.linalg.inv((w * J).T @ (w * J))))
        if np.all(np.abs(delta) < 1e-12 * sd):
            break
    r, J = ev.residuals_and_jacobian(x)
    A = w * J
    T = problem.epoch_transform()
    return problem, ev, x, J, A, T @ np.linalg.inv(A.T @ A) @ T.T


def test_dense_jacobian_of_the_joint_problem_is_the_derivative_of_its_residuals(three_sets):
    """The reference's Jacobian (per-set columns placed by set) against central differences."""
    obs, start, sol = three_sets
    problem, ev, x, J, _, _ = _dense_reference(obs, start, sol.used, FREE)
    assert problem.n_groups == 3 and J.shape[1] == 4 + 3 * 3
    # steps ~1e-5 of a turn (scaled by the set half-span for sddot): truncation ~1e-9 relative, well above
    # round-off (1e-16 |r| / h)
    span = float(np.max(np.abs(obs.t - problem.t_ref[problem.group_of_row])))
    steps = {"sddot_deg_s2": 1e-4 / span}
    for j, lab in enumerate(problem.labels):
        h = steps.get(lab.split("[")[0], 1e-4)
        e = np.zeros_like(x)
        e[j] = h
        fd = (ev.residuals(x + e) - ev.residuals(x - e)) / (2 * h)
        scale = np.max(np.abs(J[:, j]))
        assert scale > 0, lab
        assert np.max(np.abs(fd - J[:, j])) < 1e-6 * scale, lab


def test_joint_schur_equals_dense_least_squares(three_sets):
    obs, start, sol = three_sets
    assert sol.converged and not sol.rank["deficient"]
    assert 0 < len(sol.rejected) < 0.1 * len(obs)         # the rejection loop ran and dropped a few transits
    problem, ev, x, J, A, cov_ref = _dense_reference(obs, start, sol.used, FREE)
    sd = np.sqrt(np.diag(cov_ref))
    # the a-priori covariance: every element within 1e-9 of the product of the two sigmas
    C = np.asarray(sol.covariance_apriori)
    assert C.shape == cov_ref.shape
    assert np.max(np.abs(C - cov_ref) / np.outer(sd, sd)) < 1e-9
    # the scaled covariance: the same times the variance factor (residual sum of squares over dof,
    # corrected for the rejection's truncation, here recomputed from the dense residuals)
    r = ev.residuals(x)
    s2 = np.sum((r / (SIGMA_US * 1e-6)) ** 2) / (len(r) - len(sd))
    assert s2 <= sol.variance_factor < 1.3 * s2        # sum r^2 / dof, raised by the truncation correction
    assert np.max(np.abs(np.asarray(sol.covariance) - sol.variance_factor * cov_ref)
                  / (sol.variance_factor * np.outer(sd, sd))) < 1e-9
    # the estimate: shared terms and every set's epoch-referred azimuth terms within 1e-9 sigma
    labels = problem.labels
    for k in ("xi1_deg", "xi2_deg", "sigma_deg", "gamma_deg"):
        i = labels.index(k)
        assert abs(sol.parameters[k] - x[i]) < 1e-9 * sd[i], (k, (sol.parameters[k] - x[i]) / sd[i])
        assert abs(sol.sigma_apriori[k] - sd[i]) < 1e-9 * sd[i]
    for gi, entry in enumerate(sol.set_terms):
        ref = problem.epoch_parameters(x, gi)
        for k in ("s0_deg", "sdot_deg_s", "sddot_deg_s2"):
            i = labels.index(f"{k}[set {entry['set']}]")
            d = _wrap(entry[k] - ref[k]) if k == "s0_deg" else entry[k] - ref[k]
            assert abs(d) < 1e-9 * sd[i], (entry["set"], k, d / sd[i])
            assert abs(entry[f"sigma_{k}"] - np.sqrt(sol.variance_factor) * sd[i]) < 1e-9 * sd[i]
    # the condition number of the equilibrated weighted Jacobian
    s = np.linalg.svd(A / np.linalg.norm(A, axis=0), compute_uv=False)
    assert abs(sol.rank["condition_number"] / (s[0] / s[-1]) - 1.0) < 1e-6
    assert sol.rank["rank"] == len(labels)


def _two_set_synthetic(zenith_deg, params, sigma_us=SIGMA_US):
    """Two data sets (0-10 s and 60-70 s) of eight stars at given zenith angles, Gaussian noise."""
    rng = np.random.default_rng(7)
    H = np.asarray(H_matrix(params["xi1_deg"], params["xi2_deg"]))
    z = np.radians(np.broadcast_to(zenith_deg, (8,)))
    a = rng.uniform(0.0, 2 * np.pi, 8)
    stars = np.stack([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)], -1) @ H
    parts = []
    for sid, t0 in ((1, 0.0), (2, 60.0)):
        tr = SlitScanner().predict_transits(params, stars, t0, t0 + 10.0)
        parts.append((tr, np.full(tr["t"].size, sid)))
    t = np.concatenate([p[0]["t"] for p in parts])
    t = t + rng.normal(0.0, sigma_us * 1e-6, t.size)
    src = np.concatenate([p[0]["source"] for p in parts])
    return observations.Observations(t=t, directions=stars[src], slit=np.concatenate([p[0]["slit"] for p in parts]),
                                     set_id=np.concatenate([p[1] for p in parts]),
                                     source=[f"star {i}" for i in src])


def test_joint_rank_deficiency_is_named_as_the_dense_svd_names_it():
    """Gamma and sigma with every star in one narrow zenith band (Appendix D): the shared reduced matrix
    is singular; the null direction reported is the dense SVD's (up to sign), the rest is determined."""
    params = dict(xi1_deg=179.34, xi2_deg=-0.63, s0_deg=263.38, sdot_deg_s=636.94307, sddot_deg_s2=0.0,
                  sdddot_deg_s3=0.0, gamma_deg=-11.102, sigma_deg=84.204, epsilon_deg=0.383)
    obs = _two_set_synthetic(64.3 + np.linspace(-0.01, 0.01, 8), params)
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "gamma_deg", "sigma_deg"]
    sol = batch.solve(obs, params, free, joint=True, reject_k=None)
    assert sol.rank["deficient"] and sol.rank["rank"] == len(sol.labels) - 1, sol.rank
    problem = Problem(FixedAxis, obs, params, free, joint=True)
    _, J = Evaluator(problem, obs).residuals_and_jacobian(problem.x0())
    A = J / (SIGMA_US * 1e-6)
    _, s, Vt = np.linalg.svd(A / np.linalg.norm(A, axis=0), full_matrices=False)
    assert s[-1] < 1e-3 * s[0] < s[-2]                     # the dense reference: one null direction
    null = sol.rank["null_space"]
    assert len(null) == 1
    ref = {problem.labels[j]: float(Vt[-1, j]) for j in range(len(problem.labels)) if abs(Vt[-1, j]) > 0.05}
    assert set(null[0]) == set(ref) and {"gamma_deg", "sigma_deg"} <= set(ref), (null, ref)
    sign = np.sign(null[0]["gamma_deg"] * ref["gamma_deg"])
    for k, v in ref.items():
        assert abs(null[0][k] - sign * v) < 2e-3, (k, null[0][k], v)
    assert sol.sigma["gamma_deg"] is None and sol.sigma["sigma_deg"] is None
    assert sol.sigma["xi1_deg"] is not None
    assert all(e["sigma_s0_deg"] is not None for e in sol.set_terms)


def test_arrow_normal_equals_dense_algebra_on_random_blocks():
    """The block algebra alone (filters/estimation/arrow_normal.py) on a random arrow problem with
    uneven sets and zero-weight rows: the step (undamped and damped), covariance, sigmas and the
    condition number equal numpy's dense solution of the same normal equations."""
    from spintrack.filters.estimation.arrow_normal import ArrowNormal

    rng = np.random.default_rng(19)
    ns, nc, K = 3, 2, 5
    sizes = [7, 12, 5, 9, 30]
    group = rng.permutation(np.repeat(np.arange(K), sizes))
    n = group.size
    Js = rng.normal(size=(n, ns)) * [1.0, 1e3, 1e-2]          # columns of very different scales
    Jc = rng.normal(size=(n, nc)) * [1.0, 50.0]
    r = rng.normal(size=n)
    w = rng.uniform(0.5, 2.0, n)
    w[rng.choice(n, 4, replace=False)] = 0.0                  # rejected rows
    J = np.zeros((n, ns + K * nc))
    J[:, :ns] = Js
    for j in range(nc):
        J[np.arange(n), ns + group * nc + j] = Jc[:, j]
    A, b = w[:, None] * J, w * r
    D = np.linalg.norm(A, axis=0)
    N = (A / D).T @ (A / D)
    g = (A / D).T @ b
    ne = ArrowNormal(r, Js, Jc, group, w, K, rcond=1e-3)
    s = np.linalg.svd(A / D, compute_uv=False)
    assert abs(ne.s_max / s[0] - 1) < 1e-12 and ne.rank == J.shape[1]
    for lam in (0.0, 1e-3, 1.0):
        delta, predicted = ne.step(lam)
        ref = -np.linalg.solve(N + lam * s[0] ** 2 * np.eye(N.shape[0]), g) / D
        assert np.max(np.abs(delta - ref) / np.abs(ref).max()) < 1e-10, lam
        d = ref * D
        assert abs(predicted - (-(g @ d + 0.5 * d @ N @ d))) < 1e-10 * abs(predicted)
    cov = np.linalg.inv(A.T @ A)
    sd = np.sqrt(np.diag(cov))
    assert np.max(np.abs(ne.covariance() - cov) / np.outer(sd, sd)) < 1e-10
    assert np.max(np.abs(ne.sigma() / sd - 1)) < 1e-10
    T = rng.normal(size=(K, nc, nc))
    Tf = np.eye(J.shape[1])
    for k in range(K):
        Tf[ns + k * nc: ns + (k + 1) * nc, ns + k * nc: ns + (k + 1) * nc] = T[k]
    cov_T = Tf @ cov @ Tf.T
    sdT = np.sqrt(np.diag(cov_T))
    assert np.max(np.abs(ne.covariance(T) - cov_T) / np.outer(sdT, sdT)) < 1e-10
    cond, weakest = ne.condition()
    _, s_all, Vt = np.linalg.svd(A / D, full_matrices=False)
    assert abs(cond / (s_all[0] / s_all[-1]) - 1) < 1e-8
    assert abs(abs(weakest @ Vt[-1]) - 1) < 1e-8
    # a set whose rows are all rejected: its two terms are the null space, the rest is the dense
    # least-squares solution without them
    w2 = np.where(group == 2, 0.0, w)
    ne2 = ArrowNormal(r, Js, Jc, group, w2, K, rcond=1e-3)
    assert ne2.rank == J.shape[1] - nc and ne2.deficient
    _, null = ne2.spectrum()
    cols = [ns + 2 * nc + j for j in range(nc)]
    assert len(null) == nc and all(np.allclose(np.delete(v, cols), 0.0) for _, v in null)
    keep = np.setdiff1d(np.arange(J.shape[1]), cols)
    ref = np.linalg.lstsq((w2[:, None] * J)[:, keep], -w2 * r, rcond=None)[0]
    delta, _ = ne2.step(0.0)
    assert np.allclose(delta[cols], 0.0) and np.max(np.abs(delta[keep] - ref) / np.abs(ref).max()) < 1e-10
