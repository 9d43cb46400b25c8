"""The batch problem's layout and evaluator: parameter dicts to a free vector, residuals and Jacobian.

:class:`Problem` keeps the bookkeeping between the parameter dict of a model
(:func:`spintrack.filters.estimation.parameters.model_parameters`) and the
vector of free parameters the solver steps: the free shared terms (axis,
slit, sensor), then per group of rows (one per data set when the solution is
joint, else one) the free azimuth terms. Azimuth terms refer to the tape
epoch in every output, but each group is solved about its own mid time
(``s(t) = a0 + a1 (t-tm) + ...``): the epoch-referred ``s0`` of a set far
from the epoch is an extrapolation whose correlation with ``sdot`` would
ruin the conditioning; the conversion is linear
(:meth:`Problem.epoch_transform`) and the covariance is carried through it
exactly.

:class:`Evaluator` runs the residual kernels
(:mod:`spintrack.filters.estimation.residual_kernels`) over the rows, each
kernel's rows padded to a power-of-two bucket (padded rows are dropped
before the normal equations), and assembles the Jacobian over the free
vector. :func:`residuals_and_jacobian`, :func:`residual_function` and
:func:`cramer_rao` expose the same function to tests and peer solvers.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from spintrack.filters.estimation.observations import Observations
from spintrack.filters.estimation.parameters import (CHAINS, _shift_matrix, _taylor_shift, chain_keys, is_slit_model,
                                                     model_defaults, model_parameters)
from spintrack.filters.estimation.residual_kernels import _kernels, _kernels_sun_earth
from spintrack.models.attitude import FixedAxis
from spintrack.models.attitude_explorer import flat_if_possible
from spintrack.models.sensors.base import bucket_size, pad_rows


SUN_EARTH_BUCKET_STEPS = 4


class Problem:
    """Bookkeeping between parameter dicts and the free-parameter vector."""

    def __init__(self, model, obs: Observations, params0: Mapping, free, joint: bool):
        self.model = model
        names = model_parameters(model)
        defaults = model_defaults(model)
        full = {k: float(params0.get(k, defaults.get(k, 0.0))) for k in names}
        missing = [k for k in names if k not in params0 and k not in defaults]
        if missing:
            raise KeyError(f"starting values missing for {', '.join(missing)}")
        unknown = [k for k in free if k not in names]
        if unknown:
            raise KeyError(f"unknown free parameter(s) {', '.join(unknown)} for model {model.name}; known: {', '.join(names)}")
        self.free = tuple(k for k in names if k in free)
        self.params0 = full
        self.chains = CHAINS[model.name]
        self.chain_set = set(chain_keys(model))
        self.shared_free = tuple(k for k in self.free if k not in self.chain_set)
        self.chain_free = tuple(k for k in chain_keys(model) if k in self.free)
        self.shared_fixed = tuple(k for k in names if k not in self.chain_set and k not in self.free)
        self.chain_fixed = tuple(k for k in chain_keys(model) if k not in self.free)
        # groups: one per data set (joint) or a single one
        sets = np.asarray(obs.set_id)
        if joint:
            self.group_ids = np.unique(sets)
            self.group_of_row = np.searchsorted(self.group_ids, sets)
        else:
            self.group_ids = np.array([0])
            self.group_of_row = np.zeros(len(obs), dtype=np.int64)
        self.n_groups = len(self.group_ids)
        # reference times: mid time of each group, when the free terms of every chain are a prefix
        prefix_ok = all(all(c[i] in self.free for i in range(sum(k in self.free for k in c))) for c in self.chains)
        t_ref = np.zeros(self.n_groups)
        # (sun/earth models: the slowly moving frame, calibration drift, nutation and roll phases are
        # referred to the epoch through the row time, so their rows keep t about the epoch)
        if prefix_ok and len(obs) and is_slit_model(model):
            for gi in range(self.n_groups):
                tt = obs.t[self.group_of_row == gi]
                t_ref[gi] = 0.5 * (tt.min() + tt.max()) if tt.size else 0.0
        self.t_ref = t_ref
        # chain terms about each group's reference time (the internal parameters)
        self.chain_values = np.zeros((self.n_groups, len(chain_keys(model))))
        ck = chain_keys(model)
        for gi in range(self.n_groups):
            col = 0
            for chain in self.chains:
                vals = _taylor_shift([full[k] for k in chain], t_ref[gi])
                # the angle itself modulo 360 (the model is periodic): a set an hour after the epoch has
                # s ~ 2e6 deg, whose round-off (2e-10 deg) would exceed the convergence tolerance
                vals[0] = vals[0] % 360.0
                self.chain_values[gi, col:col + len(chain)] = vals
                col += len(chain)
        self.chain_index = {k: i for i, k in enumerate(ck)}
        # layout of the free vector: shared free, then per group the free chain terms
        self.labels = list(self.shared_free)
        for gi in range(self.n_groups):
            for k in self.chain_free:
                self.labels.append(k if not joint else f"{k}[set {int(self.group_ids[gi])}]")
        self.n_free = len(self.labels)

    def x0(self) -> np.ndarray:
        x = [self.params0[k] for k in self.shared_free]
        for gi in range(self.n_groups):
            x += [self.chain_values[gi, self.chain_index[k]] for k in self.chain_free]
        return np.array(x, dtype=float)

    def split(self, x):
        ns = len(self.shared_free)
        xs = {k: float(x[i]) for i, k in enumerate(self.shared_free)}
        chain = self.chain_values.copy()
        xc_group = np.asarray(x[ns:], dtype=float).reshape(self.n_groups, len(self.chain_free))
        for j, k in enumerate(self.chain_free):
            chain[:, self.chain_index[k]] = xc_group[:, j]
        return xs, chain

    def column_of(self, gi: int, k: str) -> int:
        return len(self.shared_free) + gi * len(self.chain_free) + self.chain_free.index(k)

    def epoch_parameters(self, x, group: int = 0) -> dict:
        """All parameters with the chain terms of ``group`` referred to the tape epoch."""
        xs, chain = self.split(x)
        out = dict(self.params0)
        out.update(xs)
        col = 0
        for c in self.chains:
            vals = _taylor_shift(chain[group, col:col + len(c)], -self.t_ref[group])
            out.update({k: float(v) for k, v in zip(c, vals)})
            col += len(c)
        return out

    def epoch_transform_blocks(self) -> np.ndarray:
        """Per group the Jacobian of its epoch-referred free azimuth terms with respect to the internal
        ones, (n_groups, n_chain_free, n_chain_free); the shared terms are unchanged."""
        nc = len(self.chain_free)
        T = np.tile(np.eye(nc), (self.n_groups, 1, 1))
        for gi in range(self.n_groups):
            for c in self.chains:
                fk = [k for k in c if k in self.free]
                if not fk:
                    continue
                M = _shift_matrix(len(c), -self.t_ref[gi])[:len(fk), :len(fk)]
                cols = [self.chain_free.index(k) for k in fk]
                T[gi][np.ix_(cols, cols)] = M
        return T

    def epoch_transform(self) -> np.ndarray:
        """Jacobian of the epoch-referred free parameters with respect to the internal ones (dense,
        ``blockdiag(I, T_0, T_1, ...)`` of :meth:`epoch_transform_blocks`)."""
        T = np.eye(self.n_free)
        ns, nc = len(self.shared_free), len(self.chain_free)
        for gi, block in enumerate(self.epoch_transform_blocks()):
            T[ns + gi * nc: ns + (gi + 1) * nc, ns + gi * nc: ns + (gi + 1) * nc] = block
        return T


class Evaluator:
    """Residuals (s; cosine on amplitude rows) and Jacobian (per unit of each free parameter).

    Rows are evaluated in parts, one per kernel: all rows at once for the
    slit scanner, one part per observation kind for sun/earth rows; each
    part is padded to its own power-of-two bucket."""

    def __init__(self, problem: Problem, obs: Observations, newton_steps: int = 1):
        from spintrack.models.jaxconfig import jnp

        self.p = problem
        self.n = len(obs)
        self._shared_fixed = None
        gr = problem.group_of_row
        t_rel = obs.t - problem.t_ref[gr]
        self.parts = []
        self.slit = is_slit_model(problem.model)
        if self.slit:
            idx = np.arange(self.n)
            size = bucket_size(self.n)
            rows = (jnp.asarray(pad_rows(t_rel, size)), jnp.asarray(pad_rows(obs.directions, size)),
                    jnp.asarray(pad_rows(obs.slit - 1, size)), jnp.asarray(pad_rows(obs.target, size)))
            self.parts.append((_kernels(problem.model, newton_steps), rows, pad_rows(gr, size), idx))
            return
        # the same matrix in a smaller graph when nutation and roll are fixed at zero
        kernel_model = flat_if_possible(problem.model, problem.params0, problem.free)
        for kind in np.unique(obs.kind):
            idx = np.flatnonzero(obs.kind == kind)
            # quarter-octave buckets: a sun/earth row costs 5-100 us (the terminator's 64-point
            # circle), so padding 1,050 rows to 2,048 doubled the cost of every evaluation
            size = bucket_size(idx.size, steps=SUN_EARTH_BUCKET_STEPS)
            rows = tuple(jnp.asarray(pad_rows(a[idx], size))
                         for a in (t_rel, obs.directions, obs.target, obs.extra))
            self.parts.append((_kernels_sun_earth(kernel_model, int(kind), newton_steps), rows,
                               pad_rows(gr[idx], size), idx))

    def _args(self, x, part):
        # numpy leaves (0-d float64 for scalars): jit converts them on the call, which costs a few
        # microseconds per leaf, where a jnp.asarray per leaf is a dispatch of its own (~0.1 ms);
        # the fixed shared values do not change between calls and are converted once
        _, rows, group, _ = part
        xs, chain = self.p.split(x)
        per_row = chain[group]
        if self._shared_fixed is None:
            from spintrack.models.jaxconfig import jnp

            self._shared_fixed = {k: jnp.asarray(float(self.p.params0[k])) for k in self.p.shared_fixed}
        chain_rows = {k: np.ascontiguousarray(per_row[:, i]) for k, i in self.p.chain_index.items()}
        free = {k: np.asarray(v, dtype=np.float64) for k, v in xs.items()}
        if not self.slit:
            return (self._shared_fixed, free, chain_rows) + rows
        return ({**self._shared_fixed, **free}, chain_rows) + rows

    def residuals(self, x) -> np.ndarray:
        r = np.zeros(self.n)
        for part in self.parts:
            (f, _), _, _, idx = part
            r[idx] = np.asarray(f(*self._args(x, part)))[: idx.size]
        return r

    def residuals_and_blocks(self, x):
        """``(r (n,), Js (n, n_shared_free), Jc (n, n_chain_free))``: the residuals, their derivatives by
        the shared free terms and by the free azimuth terms of each row's own group (the only ones a row
        depends on; ``problem.group_of_row`` says which). The batch solver accumulates its normal
        equations from these (:mod:`~spintrack.filters.estimation.arrow_normal`)."""
        n = self.n
        r = np.zeros(n)
        Js = np.zeros((n, len(self.p.shared_free)))
        Jc = np.zeros((n, len(self.p.chain_free)))
        for part in self.parts:
            (_, fj), _, _, idx = part
            m = idx.size
            rp, (js, jc) = fj(*self._args(x, part))
            r[idx] = np.asarray(rp)[:m]
            for i, k in enumerate(self.p.shared_free):
                Js[idx, i] = np.asarray(js[k])[:m]
            for j, k in enumerate(self.p.chain_free):
                Jc[idx, j] = np.asarray(jc[k])[:m]
        return r, Js, Jc

    def residuals_and_jacobian(self, x):
        """``(r, J (n, n_free))``: the dense Jacobian over the whole free vector (for tests and peer
        solvers; the batch solver never forms it)."""
        r, Js, Jc = self.residuals_and_blocks(x)
        ns, nc = Js.shape[1], Jc.shape[1]
        J = np.zeros((self.n, self.p.n_free))
        J[:, :ns] = Js
        gr = self.p.group_of_row
        rows = np.arange(self.n)
        for j in range(nc):
            J[rows, ns + gr * nc + j] = Jc[:, j]
        return r, J


def subproblem(problem: Problem, obs: Observations, used: np.ndarray) -> Problem:
    """The same layout (groups, reference times) restricted to the used rows."""
    sub = Problem.__new__(Problem)
    sub.__dict__.update(problem.__dict__)
    sub.group_of_row = problem.group_of_row[used]
    return sub


def residuals_and_jacobian(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
                           newton_steps: int = 1):
    """``(r_s (N,), J (N, n_free), labels)`` at ``params`` with azimuth terms about
    the tape epoch (no reference-time shift): the function the solver
    minimises, for finite-difference checks and peer solvers."""
    problem = Problem(model, observations, params, free, joint=False)
    problem.t_ref = np.zeros(problem.n_groups)
    problem.chain_values = np.array([[float(problem.params0[k]) for k in chain_keys(model)]])
    ev = Evaluator(problem, observations, newton_steps)
    r, J = ev.residuals_and_jacobian(problem.x0())
    return r, J, list(problem.labels)


def residual_function(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
                      newton_steps: int = 1):
    """``(fun(x), jac(x), x0, labels)`` over the free vector (epoch-referred
    azimuth terms), e.g. for ``scipy.optimize.least_squares``. Residuals in s."""
    problem = Problem(model, observations, params, free, joint=False)
    problem.t_ref = np.zeros(problem.n_groups)
    problem.chain_values = np.array([[float(problem.params0[k]) for k in chain_keys(model)]])
    ev = Evaluator(problem, observations, newton_steps)
    return ev.residuals, (lambda x: ev.residuals_and_jacobian(x)[1]), problem.x0(), list(problem.labels)


def cramer_rao(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
               sigma_us: float = 30.0) -> tuple[dict, np.ndarray, list]:
    """Cramer-Rao bound of the free parameters at the truth ``params``:
    ``sigma^2 (J^T J)^-1`` for Gaussian timing noise of ``sigma_us``.
    Returns ``({name: 1-sigma}, covariance, labels)``."""
    _, J, labels = residuals_and_jacobian(observations, params, free, model)
    A = J / (sigma_us * 1e-6) if observations.sigma is None else J / observations.sigma[:, None]
    cov = np.linalg.inv(A.T @ A)
    return {k: float(np.sqrt(cov[i, i])) for i, k in enumerate(labels)}, cov, labels
