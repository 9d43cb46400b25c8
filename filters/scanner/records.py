"""The tracking engine's outputs inside a segment's :class:`~spintrack.filters.scanner.filter.Filter`.

:func:`commit` lands a data set's updates in the filter: its raw history lists hold the per-set stacks until read
(:class:`LazyRows`), its :class:`~spintrack.filters.scanner.filter.Update` records are created in bulk when first read
(:class:`LazyUpdates`), and the per-set arrays are kept beside them (``_scan_parts``) for :func:`scan_column` and
for :func:`history_from_parts`, which builds :attr:`Filter.history <spintrack.filters.scanner.filter.Filter.history>` from them in one conversion. So
:func:`~spintrack.filters.scanner.results.result_of` (RTS smoother, consistency block) reads the filter as it is.
"""
from __future__ import annotations

import numpy as np

from spintrack.filters.scanner.filter import Update


class LazyUpdates(list):
    """The filter's :class:`Update` records, created in bulk from the engine's per-set arrays the first time
    they are read (``len`` does not need them): an ordinary list afterwards."""

    _pending = ()
    _n_pending = 0

    def __init__(self, items=()):
        super().__init__(items)
        self._pending = []
        self._n_pending = 0

    def add(self, names, set_id, k_base, t, row, source, slit, innovation, S, nis, nis_limit):
        if not isinstance(self._pending, list):
            self._pending = []
        self._pending.append((names, set_id, k_base, t, row, source, slit, innovation, S, nis, nis_limit))
        self._n_pending += t.size

    def _fill(self):
        if not self._pending:
            return
        pending, self._pending, self._n_pending = self._pending, [], 0
        for names, set_id, k_base, t, row, source, slit, y, S, nis, lim in pending:
            nm = [names[i] for i in source.tolist()]
            list.extend(self, [Update(t=a, row=r, set_id=set_id, source=n_, slit=l_, innovation_s=y_, S_s2=S_, nis=v,
                                      k=k_base + j, nis_limit=lm)
                               for j, (a, r, n_, l_, y_, S_, v, lm) in
                               enumerate(zip(t.tolist(), row.tolist(), nm, slit.tolist(), y.tolist(), S.tolist(),
                                             nis.tolist(), lim.tolist()))])

    def __len__(self):
        return list.__len__(self) + self._n_pending

    def __bool__(self):
        return len(self) > 0


def _lazy(name):
    def method(self, *args, **kwargs):
        self._fill()
        return getattr(list, name)(self, *args, **kwargs)
    method.__name__ = name
    return method


class LazyRows(list):
    """A list of per-update arrays (the filter's raw history: ``x_prior[k]``, ``P_prior[k]``, ...) whose entries
    from the engine's per-set stacks are split into rows the first time they are read (``len`` does not need
    them; :func:`history_from_parts` reads the stacks): an ordinary list afterwards."""

    _pending = ()
    _n_pending = 0

    def add(self, stack):
        if not isinstance(self._pending, list):
            self._pending = []
        self._pending.append(stack)
        self._n_pending += len(stack)

    def _fill(self):
        if not self._pending:
            return
        pending, self._pending, self._n_pending = self._pending, [], 0
        for stack in pending:
            list.extend(self, list(stack))

    def __len__(self):
        return list.__len__(self) + self._n_pending

    def __bool__(self):
        return len(self) > 0


def _head(rows, n0):
    """The first ``n0`` entries of a raw-history list, without splitting a :class:`LazyRows`' pending stacks."""
    if isinstance(rows, LazyRows) and list.__len__(rows) >= n0:
        return list.__getitem__(rows, slice(0, n0))
    return rows[:n0]


for _name in ("__getitem__", "__iter__", "__reversed__", "__contains__", "__eq__", "__ne__", "__repr__", "__add__",
              "__mul__", "__iadd__", "__setitem__", "__delitem__", "append", "extend", "insert", "pop", "remove",
              "index", "count", "copy", "sort", "reverse", "clear", "__reduce_ex__"):
    setattr(LazyUpdates, _name, _lazy(_name))
    setattr(LazyRows, _name, _lazy(_name))
LazyUpdates.__hash__ = None
LazyRows.__hash__ = None


def commit(f, out: dict, set_id: int, t_ref: float, src: np.ndarray, slit: np.ndarray, tpred: np.ndarray) -> int:
    """A data set's updates ``out`` (per update: ``t``, ``row``, ``cid`` the candidate transit, ``y``, ``S``,
    ``nis_limit``, priors and posteriors over the filter's state with the chain about ``t_ref``) into the filter
    ``f``: raw history, Update records, the arrays behind them, used transits (``tpred``, ``src``, ``slit`` per
    candidate transit) and the state. Returns the number of updates."""
    m = out["t"].size
    if m == 0:
        return 0
    raw = f._raw
    k_base = len(raw["t"])
    ts, rows, cids, ys, Ss = out["t"], out["row"], out["cid"], out["y"], out["S"]
    nis = ys * ys / Ss
    raw["t"].extend(ts.tolist())
    raw["t_ref"].extend([t_ref] * m)
    for key in ("x_prior", "P_prior", "x_post", "P_post"):
        if not isinstance(raw[key], LazyRows):
            raw[key] = LazyRows(raw[key])
        raw[key].add(out[key])
    raw["tail"].extend([f.tail] * m)
    parts = f.__dict__.setdefault("_scan_parts", [])
    parts.append({"t": ts, "t_ref": np.full(m, t_ref), "x_prior": out["x_prior"], "P_prior": out["P_prior"],
                  "x_post": out["x_post"], "P_post": out["P_post"],
                  "tail": np.broadcast_to(f.tail, (m, f.tail.size)), "nis": nis})
    names = f.names
    srcs = src[cids]
    sls = slit[cids]
    if not isinstance(f.updates, LazyUpdates):
        f.updates = LazyUpdates(f.updates)
    f.updates.add(names, set_id, k_base, ts, rows, srcs, sls, ys, Ss, nis, out["nis_limit"])
    f.xr = np.array(out["x_post"][-1])
    f.Pr = np.array(out["P_post"][-1])
    f.t = float(out["t"][-1])
    f._hist = None
    return m


def scan_column(f, key: str) -> np.ndarray:
    """A column (``t`` or ``nis``) of the filter's updates, from the scan engine's arrays when they hold all
    of them, else from the Update records."""
    parts = f.__dict__.get("_scan_parts")
    if parts and sum(p["t"].size for p in parts) == len(f.updates):
        return np.concatenate([p[key] for p in parts])
    return np.array([getattr(u, key) for u in f.updates], dtype=float)


def history_from_parts(f) -> None:
    """:attr:`spintrack.filters.scanner.filter.Filter.history` from the scan engine's arrays (the same
    conversion, without the per-update lists; priors, posteriors and chains as ``(K, ...)`` arrays, which index,
    iterate and convert as the lists do): stored as the filter's cached history when the arrays hold every
    update. Installed as the filter's ``_history_builder``, so it runs when the history is first read."""
    parts = f.__dict__.get("_scan_parts")
    raw = f._raw
    K = len(raw["t"])
    if not parts:
        return
    n0 = K - sum(p["t"].size for p in parts)
    if n0 < 1:
        return
    L = f.layout
    col = {k: np.concatenate([np.asarray(_head(raw[k], n0), dtype=float).reshape((n0,) + np.shape(p0[k])[1:])]
                             + [p[k] for p in parts]) for p0 in parts[:1]
           for k in ("t", "t_ref", "x_prior", "P_prior", "x_post", "P_post", "tail")}
    t = col["t"]
    tau = t - col["t_ref"]
    nc = L.nc
    # the Taylor transition about each update time: term a becomes sum_b tau^(b-a) / (b-a)! term b
    coef = [np.ones(K), tau, tau * tau / 2.0, tau ** 3 / 6.0]
    ic = [int(i) for i in L.i_chain]

    def shift(A, idx, axis):
        out_ = A.copy()
        at = (lambda i: (slice(None), i)) if axis == 1 else (lambda i: (slice(None), slice(None), i))  # noqa: E731
        for i, ia in enumerate(idx):
            acc = A[at(ia)].copy()
            for j in range(i + 1, len(idx)):
                acc += coef[j - i].reshape((K,) + (1,) * (acc.ndim - 1)) * A[at(idx[j])]
            out_[at(ia)] = acc
        return out_

    out = {"t": t.tolist()}
    tails = col["tail"].reshape(K, 4 - nc)
    for key in ("prior", "post"):
        x = col["x_" + key]
        P = col["P_" + key]
        # T = identity but the chain block: only the chain rows and columns change (in place on the concatenated
        # copy, rows then columns, ascending: each row or column added is still the original), then the
        # symmetrisation 0.5 (Ps + Ps^T) of Filter.history
        Ps = P
        if nc:
            xs = shift(x, ic, 1)
            for i, ia in enumerate(ic):
                for j in range(i + 1, len(ic)):
                    Ps[:, ia, :] += coef[j - i][:, None] * Ps[:, ic[j], :]
            for i, ia in enumerate(ic):
                for j in range(i + 1, len(ic)):
                    Ps[:, :, ia] += coef[j - i][:, None] * Ps[:, :, ic[j]]
        else:
            xs = x.copy()
        Ps = 0.5 * (Ps + np.transpose(Ps, (0, 2, 1)))
        if key == "post":
            chain = shift(np.concatenate([x[:, ic], tails], axis=1), [0, 1, 2, 3], 1)
            chain[:, 0] %= 360.0
            out["chain"] = chain
        if L.i_s is not None:
            xs[:, L.i_s] %= 360.0
        out["x_" + key] = xs
        out["P_" + key] = Ps
    f._hist = out
