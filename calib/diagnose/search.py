"""The refit's recalibration: every moisture's searched parameters searched again with the model's effect on.

With the effect withheld the calibration absorbs it where it can: moments on unbonded contacts, say, come out
as a sigma_coh three to twelve times the truth (benchmarks/twin_check_draws.txt). Up there tau hardly answers
sigma_coh, so a Gauss-Newton step of the refit, which trusts the local sensitivities, does not travel back to
the truth with the effect on. The search can: it proposes through the calibration's own surrogate of tau per
load (:mod:`calib.tau_surrogate`: one GP of log tau over the parameters, the moisture and the load, and the
expected improvement of Eq. 25's objective through it) over the study's whole parameter space, told every
point this model has been run at on the diagnosis samples so far (the mean tau of the K samples at each load
and its standard error), every moisture's points in one model. One proposal per moisture content a round;
all of a round's runs at once.

Before the first round every moisture content runs SPREAD points of a Latin hypercube over the whole space
(maximin, seeded per model and moisture): the points told until then lie around the calibrated point, and a
surrogate told only those has no reason to look far from it, which is where an absorbed effect's truth lies.

A point is judged by the X2 of its moisture's points (tau at each load and the curves' shape features): the
mean over the K diagnosis samples against the lab, whitened with one fixed standard error per point (the
re-tuned base model's), so that a point is not better for merely scattering less. After the last round each
moisture content keeps its point of lowest X2, which then also runs on the fresh samples.

The base model is searched exactly as the candidates are (the same rounds, from its own runs), so that a
candidate's gain is not the search's: keeping the best of several points on the K samples lowers their X2 for
every model alike, and the fresh samples, which chose nothing, keep their veto.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from skopt.space import Space

from calib.diagnose import stats as st
from calib.optimizer import ACQ_POINTS, _dimensions, _random_state

Params = Mapping[float, Mapping[str, float]]


def block_chi2(Y: np.ndarray, lay: st.Layout, se: np.ndarray) -> np.ndarray:
    """Per moisture content (block), the X2 of the mean of runs ``Y`` (points x samples) against the lab, whitened
    with ``se``; NaN for a block where a point has no run or no standard error (an incomplete set is not told)."""
    mean = st._nanmean(Y)
    out = np.full(len(lay.blocks), np.nan)
    for b, rows in enumerate(lay.blocks):
        r = mean[rows] - lay.lab[rows]
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(se[rows])) and np.all(se[rows] > 0)):
            continue
        w, _ = st.whitener(lay, rows, se)
        out[b] = float(np.sum(w(r) ** 2))
    return out


@dataclass(frozen=True)
class Point:
    """One point a model ran at, at one moisture content, on the K diagnosis samples."""

    values: tuple[float, ...]  # the searched parameters, in the study's order
    chi2: float  # its moisture's X2 (block_chi2)
    tau_kpa: tuple[float, ...]  # mean tau at each of its moisture's loads
    tau_se_kpa: tuple[float, ...]  # their standard errors over the samples


def told(sets: list[tuple[np.ndarray, Params]], cases, names: list[str], lay: st.Layout,
         se: np.ndarray) -> list[list[Point]]:
    """Per moisture content, the distinct points of the model's ``sets``: (runs on the K samples, the parameters
    of every moisture content they ran at)."""
    out: list[list[Point]] = [[] for _ in cases]
    tau = lay.rows(st.TAU)
    for Y, params in sets:
        x2 = block_chi2(Y, lay, se)
        res = st.residuals(Y, lay)
        n = np.sum(np.isfinite(Y), axis=1)
        sd = np.where(n >= 2, np.nanstd(np.where(n[:, None] >= 2, Y, 0.0), axis=1, ddof=1), np.nan)
        for b, (case, rows) in enumerate(zip(cases, lay.blocks)):
            p = params.get(case.moisture_pct)
            if p is None or not np.isfinite(x2[b]):
                continue
            x = tuple(float(p[k]) for k in names)
            if any(np.allclose(x, q.values, rtol=1e-9, atol=0.0) for q in out[b]):
                continue
            r = rows[tau[rows]]
            out[b].append(Point(x, float(x2[b]), tuple(float(v) for v in res.mean[r]),
                                tuple(float(v) for v in sd[r] / np.sqrt(np.maximum(n[r], 1)))))
    return out


#: the Latin hypercube's points per moisture content before the surrogate's rounds
SPREAD = 3


def spread(space, cases, current: Params, seed: int, n: int = SPREAD) -> list[dict[float, dict[str, float]]]:
    """``n`` sets, each one point of every moisture content's own Latin hypercube over ``space`` (maximin; its
    seed from ``seed`` and the moisture): the exploration before the surrogate's rounds."""
    from skopt.sampler import Lhs

    dims = _dimensions(space)
    out: list[dict[float, dict[str, float]]] = [{} for _ in range(n)]
    for case in cases:
        xs = Lhs(lhs_type="classic", criterion="maximin", iterations=200).generate(
            dims, n, random_state=_random_state(seed, case.moisture_pct))
        for i, x in enumerate(xs):
            p = dict(current[case.moisture_pct])
            p.update((d.name, float(min(max(float(v), d.low), d.high))) for d, v in zip(space.dimensions, x))
            out[i][case.moisture_pct] = p
    return out


def propose(space, cases, points: list[list[Point]], lay: st.Layout, objective: str, current: Params,
            round_no: int, seed: int) -> dict[float, dict[str, float]]:
    """Round ``round_no``'s point of every moisture content (``current`` where nothing is told): the tau
    surrogate's expected improvement of ``objective`` (the study's reduction of Eq. 25) from every moisture's
    points. Deterministic in its inputs, so that a resumed diagnosis proposes what the interrupted one did."""
    from calib import tau_surrogate as ts

    sk = Space(_dimensions(space))
    tau = lay.rows(st.TAU)
    loads_all = lay.load_kpa[tau]
    load_range = (float(loads_all.min()), float(loads_all.max()))
    ms = [c.moisture_pct for c in cases]
    lo, hi = min(ms), max(ms)

    def u_m(m: float) -> float:
        return 0.0 if hi <= lo else (m - lo) / (hi - lo)

    def rows_of(b: int) -> list:
        r = lay.blocks[b][tau[lay.blocks[b]]]
        out = []
        for q in points[b]:
            u = [float(v) for v in sk.transform([list(q.values)])[0]]
            out += ts.rows_of(u, u_m(ms[b]), lay.load_kpa[r], q.tau_kpa, q.tau_se_kpa, load_range)
        return out

    each = [rows_of(b) for b in range(len(cases))]
    out = {}
    for b, case in enumerate(cases):
        if not points[b]:
            out[case.moisture_pct] = dict(current[case.moisture_pct])
            continue
        rs = _random_state(seed + 7919 * round_no, case.moisture_pct)
        order = sorted(range(len(cases)), key=lambda j: (abs(ms[j] - ms[b]), j))  # its own rows first
        rows = [row for j in order for row in each[j]]
        own = np.array([sk.transform([list(q.values)])[0] for q in points[b]], dtype=float)
        cand = np.asarray(sk.transform(sk.rvs(ACQ_POINTS, random_state=rs)), dtype=float)
        r = lay.blocks[b][tau[lay.blocks[b]]]
        features = np.array([ts.load_feature(s, load_range) for s in lay.load_kpa[r]])
        dim = len(space.dimensions)
        u = ts.propose_unit(rows, np.zeros((0, dim)), np.zeros((0, dim)), own, cand, u_m(ms[b]), features,
                            lay.lab[r], objective, rs)
        values = sk.inverse_transform(np.asarray(u, dtype=float).reshape(1, -1))[0]
        p = dict(current[case.moisture_pct])
        for d, v in zip(space.dimensions, values):
            p[d.name] = float(min(max(float(v), d.low), d.high))
        out[case.moisture_pct] = p
    return out


def best(cases, names: list[str], points: list[list[Point]], current: Params) -> dict[float, dict[str, float]]:
    """Every moisture content's point of lowest X2 (``current`` where none was told)."""
    out = {}
    for b, case in enumerate(cases):
        p = dict(current[case.moisture_pct])
        if points[b]:
            p.update(zip(names, min(points[b], key=lambda q: q.chi2).values))
        out[case.moisture_pct] = p
    return out


__all__ = ["SPREAD", "Point", "best", "block_chi2", "propose", "spread", "told"]
