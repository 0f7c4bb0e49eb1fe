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

A strength effect's strength is searched too, one strength shared by every moisture content (the library's
effects are not per moisture by nature): the spread's SPREAD sets each run at one strength of a Latin hypercube
over the effect's range, the surrogate takes the strength as one more input (its runs at every strength in one
model), and a round runs every moisture at the one strength whose expected improvement, each moisture's best
candidate at it, summed over the moistures, is highest. A switch runs on (strength 1) throughout.

After the last round, a strength effect's strength is profiled: the X2 summed over the moistures, each at its
parameters best for the strength. A tried point's own X2 is above the profile wherever it did not run at the
best parameters for its strength, so each point is first relaxed along the sensitivities at the kept points
(one more set per searched parameter; :func:`relaxed`): for a model linear in its parameters this gives the
exact profile at its strength, whatever parameters it ran at, and near the kept points it is the local
approximation. PROFILE_GRID sets over the range and up to PROFILE_ROUNDS steps at the interval's ends
(:func:`profile_grid`, :func:`profile_probes`) run every moisture at its best predicted parameters for their
strength (:func:`propose_at`), and the interval is where a parabola fitted to the profile, each strength weighed
by its X2's noise and those far above the fit left out, lies within CHI2_95 of its lowest on the range
(:func:`profile_fit`, :func:`profile_interval`). These sets only profile: the strength and the points kept are
the search's (the tried strength whose moistures' best points give the lowest X2 summed), so that a candidate
is not picked from more points than the base model.

The base model is searched exactly as the candidates are (the same rounds, from its own runs), so that a
candidate's gain is not the search's: keeping the best of several points on the K samples lowers their X2 for
every model alike, and the fresh samples, which chose nothing, keep their veto.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import scipy.stats as sps
from skopt.space import Space

from calib.diagnose import stats as st
from calib.optimizer import ACQ_POINTS, _dimensions, _random_state

Params = Mapping[float, Mapping[str, float]]

#: a strength's interval: the strengths whose profiled X2 is within this of the best (chi2, 1 dof, 95 %)
CHI2_95 = float(sps.chi2.ppf(0.95, 1))
#: strengths on the unit grid the shared-strength proposal weighs (besides those tried, and STRENGTH_STEP and
#: half of it on either side of the best tried so far, on the unit scale of the effect's range)
STRENGTH_GRID = 21
STRENGTH_STEP = 0.025
#: random parameter candidates per moisture content and strength in the shared-strength proposal
SHARED_CANDIDATES = 500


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
    strength: float = 0.0  # the effect's shared strength it ran with (0: the base model)
    residual: tuple[float, ...] = ()  # the mean less the lab at every point of its moisture (the block's rows)


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1.0)


def told(sets: Sequence[tuple], cases, names: list[str], lay: st.Layout, se: np.ndarray) -> list[list[Point]]:
    """Per moisture content, the distinct points of the model's ``sets``: (runs on the K samples, the parameters
    of every moisture content they ran at[, the effect's strength they ran with; default 0])."""
    out: list[list[Point]] = [[] for _ in cases]
    tau = lay.rows(st.TAU)
    for Y, params, *rest in sets:
        strength = float(rest[0]) if rest else 0.0
        x2 = block_chi2(Y, lay, se)
        res = st.residuals(Y, lay)
        n = np.sum(np.isfinite(Y), axis=1)
        sd = np.where(n >= 2, np.nanstd(np.where(n[:, None] >= 2, Y, 0.0), axis=1, ddof=1), np.nan)
        for b, (case, rows) in enumerate(zip(cases, lay.blocks)):
            p = params.get(case.moisture_pct)
            if p is None or not np.isfinite(x2[b]):
                continue
            x = tuple(float(p[k]) for k in names)
            if any(np.allclose(x, q.values, rtol=1e-9, atol=0.0) and _same(strength, q.strength) for q in out[b]):
                continue
            r = rows[tau[rows]]
            out[b].append(Point(x, float(x2[b]), tuple(float(v) for v in res.mean[r]),
                                tuple(float(v) for v in sd[r] / np.sqrt(np.maximum(n[r], 1))), strength,
                                tuple(float(v) for v in res.residual[rows])))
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


class _Frame:
    """The surrogate's inputs for a model's points: the parameters, the moisture and the load on [0, 1]."""

    def __init__(self, space, cases, lay: st.Layout) -> None:
        from calib import tau_surrogate as ts

        self.sk = Space(_dimensions(space))
        self.dims = space.dimensions
        tau = lay.rows(st.TAU)
        loads_all = lay.load_kpa[tau]
        self.load_range = (float(loads_all.min()), float(loads_all.max()))
        self.ms = [c.moisture_pct for c in cases]
        lo, hi = min(self.ms), max(self.ms)
        self.u_m = [0.0 if hi <= lo else (m - lo) / (hi - lo) for m in self.ms]
        self.rows = [lay.blocks[b][tau[lay.blocks[b]]] for b in range(len(cases))]  # each moisture's tau rows
        self.loads = [lay.load_kpa[r] for r in self.rows]
        self.features = [np.array([ts.load_feature(v, self.load_range) for v in ld]) for ld in self.loads]
        self.lab = [lay.lab[r] for r in self.rows]

    def unit(self, values: Sequence[float]) -> list[float]:
        return [float(v) for v in self.sk.transform([list(values)])[0]]

    def point_rows(self, b: int, q: Point, extra: Sequence[float] = ()) -> list:
        from calib import tau_surrogate as ts

        return ts.rows_of(self.unit(q.values) + list(extra), self.u_m[b], self.loads[b], q.tau_kpa, q.tau_se_kpa,
                          self.load_range)

    def params(self, current: Mapping[str, float], u: Sequence[float]) -> dict[str, float]:
        """``current`` with the searched parameters at the unit point ``u`` (clipped to their range)."""
        values = self.sk.inverse_transform(np.asarray(u, dtype=float).reshape(1, -1))[0]
        p = dict(current)
        for d, v in zip(self.dims, values):
            p[d.name] = float(min(max(float(v), d.low), d.high))
        return p


def propose(space, cases, points: list[list[Point]], lay: st.Layout, objective: str, current: Params,
            round_no: int, seed: int) -> dict[float, dict[str, float]]:
    """Round ``round_no``'s point of every moisture content (``current`` where nothing is told): the tau
    surrogate's expected improvement of ``objective`` (the study's reduction of Eq. 25) from every moisture's
    points. Deterministic in its inputs, so that a resumed diagnosis proposes what the interrupted one did."""
    from calib import tau_surrogate as ts

    f = _Frame(space, cases, lay)
    each = [[row for q in points[b] for row in f.point_rows(b, q)] for b in range(len(cases))]
    out = {}
    for b, case in enumerate(cases):
        if not points[b]:
            out[case.moisture_pct] = dict(current[case.moisture_pct])
            continue
        rs = _random_state(seed + 7919 * round_no, case.moisture_pct)
        order = sorted(range(len(cases)), key=lambda j: (abs(f.ms[j] - f.ms[b]), j))  # its own rows first
        rows = [row for j in order for row in each[j]]
        own = np.array([f.unit(q.values) for q in points[b]], dtype=float)
        cand = np.asarray(f.sk.transform(f.sk.rvs(ACQ_POINTS, random_state=rs)), dtype=float)
        dim = len(space.dimensions)
        u = ts.propose_unit(rows, np.zeros((0, dim)), np.zeros((0, dim)), own, cand, f.u_m[b], f.features[b],
                            f.lab[b], objective, rs)
        out[case.moisture_pct] = f.params(current[case.moisture_pct], u)
    return out


def spread_strengths(low: float, high: float, seed: int, n: int = SPREAD) -> list[float]:
    """The spread sets' shared strengths: a Latin hypercube of ``n`` over [low, high] (its order shuffled,
    seeded by ``seed``)."""
    rng = np.random.default_rng(_random_state(seed, -1.0))
    u = (rng.permutation(n) + rng.uniform(0.0, 1.0, n)) / n
    return [float(low + (high - low) * v) for v in u]


def in_turn(each: Sequence[Sequence[Sequence]]) -> list:
    """The rows of every moisture content's groups (``each``: per moisture, its points' or trials' rows) taken in
    turn, one group of every moisture after the other, so that a model told at most MAX_ROWS of them
    (calib.tau_surrogate) keeps some of every moisture's."""
    rows: list = []
    for i in range(max((len(e) for e in each), default=0)):
        rows += [row for e in each if i < len(e) for row in e[i]]
    return rows


def _shared_frame(space, cases, points: list[list[Point]], lay: st.Layout, strength_range: tuple[float, float],
                  round_no: int, seed: int):
    """The frame, the surrogate over the parameters and the unit strength told every moisture's ``points``, its
    random state, and the strength's offset and width."""
    from calib import tau_surrogate as ts

    lo_s, hi_s = strength_range
    width = hi_s - lo_s if hi_s > lo_s else 1.0
    f = _Frame(space, cases, lay)
    each = [[f.point_rows(b, q, [(q.strength - lo_s) / width]) for q in points[b]] for b in range(len(cases))]
    rows = in_turn(each)
    rs = _random_state(seed + 7919 * round_no, -2.0)
    return f, ts.TauModel(rows[:ts.MAX_ROWS], rs), rs, lo_s, width


def _at_strengths(space, f: _Frame, model, rs: int, points: list[list[Point]], objective: str, grid: np.ndarray,
                  lo_s: float, width: float, round_no: int, seed: int):
    """For each unit strength of ``grid`` and each told moisture content: the largest expected improvement over
    its candidates (random ones and some around its best point), the lowest predicted objective, and the
    candidates that give them."""
    from calib import tau_surrogate as ts

    nb = len(points)
    ei, pred = np.zeros((len(grid), nb)), np.zeros((len(grid), nb))
    by_ei: dict[tuple[int, int], np.ndarray] = {}
    by_pred: dict[tuple[int, int], np.ndarray] = {}
    rng = np.random.default_rng(rs)
    dim = len(space.dimensions)
    for b in (b for b in range(nb) if points[b]):
        own = np.array([f.unit(q.values) + [(q.strength - lo_s) / width] for q in points[b]], dtype=float)
        own_pred = ts.predicted_objective(model, own, f.u_m[b], f.features[b], f.lab[b], objective)
        incumbent = float(np.min(own_pred))
        best_own = own[int(np.argmin(own_pred)), :dim]
        rs_b = _random_state(seed + 7919 * round_no, f.ms[b])
        cand = np.vstack([np.asarray(f.sk.transform(f.sk.rvs(SHARED_CANDIDATES, random_state=rs_b)), dtype=float),
                          np.clip(best_own + rng.normal(0.0, ts.LOCAL_SD, (ts.LOCAL_POINTS // 3, dim)), 0.0, 1.0),
                          best_own[None, :]])
        draws = rng.standard_normal((ts.DRAWS, len(f.features[b])))
        for g, u_s in enumerate(grid):
            X = np.column_stack([cand, np.full(len(cand), u_s)])
            k = model.cross(ts._grid(X, f.u_m[b], f.features[b]))
            e = ts.expected_improvement(model, X, f.u_m[b], f.features[b], f.lab[b], objective, incumbent, draws, k)
            po = ts.predicted_objective(model, X, f.u_m[b], f.features[b], f.lab[b], objective, k)
            ei[g, b], pred[g, b] = float(e.max()), float(po.min())
            by_ei[g, b] = cand[int(np.argmax(e))] if e.max() > 0 else cand[int(np.argmin(po))]
            by_pred[g, b] = cand[int(np.argmin(po))]
    return ei, pred, by_ei, by_pred


def propose_shared(space, cases, points: list[list[Point]], lay: st.Layout, objective: str, current: Params,
                   strength_range: tuple[float, float], strength: float, round_no: int,
                   seed: int) -> tuple[dict[float, dict[str, float]], float]:
    """Round ``round_no``'s points and their one shared strength for a strength effect whose strength lies in
    ``strength_range``: one tau surrogate over the parameters, the strength, the moisture and the load, told
    every moisture's points; each strength of a grid (STRENGTH_GRID on the range, every strength tried, and
    finer steps around the best so far) is
    worth the sum over the moistures of the expected improvement of each one's best candidate at it (where none
    is expected to improve anywhere: the lowest summed predicted objective); every moisture content proposes its
    best candidate at the strength of most worth. ``current``, ``strength``: the answer where nothing is told.
    Deterministic in its inputs."""
    if not any(points):
        return {c.moisture_pct: dict(current[c.moisture_pct]) for c in cases}, strength
    f, model, rs, lo_s, width = _shared_frame(space, cases, points, lay, strength_range, round_no, seed)
    tried = sorted({min(max((q.strength - lo_s) / width, 0.0), 1.0) for pts in points for q in pts})
    so_far, x2 = shared_strength(points, strength)
    near = [] if x2 is None else [(so_far - lo_s) / width + h * STRENGTH_STEP
                                        for h in (-1.0, -0.5, 0.5, 1.0)]  # finer around the best strength so far
    grid = np.unique(np.clip(np.concatenate([np.linspace(0.0, 1.0, STRENGTH_GRID), tried, near]), 0.0, 1.0))
    ei, pred, pick, _ = _at_strengths(space, f, model, rs, points, objective, grid, lo_s, width, round_no, seed)
    worth = ei.sum(axis=1)
    g = int(np.argmax(worth)) if np.any(worth > 0) else int(np.argmin(pred.sum(axis=1)))
    out = {c.moisture_pct: (f.params(current[c.moisture_pct], pick[g, b]) if points[b]
                            else dict(current[c.moisture_pct])) for b, c in enumerate(cases)}
    return out, float(lo_s + width * grid[g])


def propose_at(space, cases, points: list[list[Point]], lay: st.Layout, objective: str, current: Params,
               strength_range: tuple[float, float], strengths: Sequence[float], round_no: int,
               seed: int) -> list[dict[float, dict[str, float]]]:
    """For each of ``strengths``, every moisture content's point of lowest predicted objective at that strength
    (the surrogate of :func:`propose_shared`, told every moisture's ``points``): a profile step, the parameters
    re-optimised at a fixed strength (``current`` where nothing is told). Deterministic in its inputs."""
    if not strengths:
        return []
    if not any(points):
        return [{c.moisture_pct: dict(current[c.moisture_pct]) for c in cases} for _ in strengths]
    f, model, rs, lo_s, width = _shared_frame(space, cases, points, lay, strength_range, round_no, seed)
    grid = np.clip((np.asarray(strengths, dtype=float) - lo_s) / width, 0.0, 1.0)
    _, _, _, pick = _at_strengths(space, f, model, rs, points, objective, grid, lo_s, width, round_no, seed)
    return [{c.moisture_pct: (f.params(current[c.moisture_pct], pick[g, b]) if points[b]
                              else dict(current[c.moisture_pct])) for b, c in enumerate(cases)}
            for g in range(len(grid))]


def strength_profile(points: list[list[Point]],
                     chi2: list[list[float]] | None = None) -> list[tuple[float, float]]:
    """(strength, the X2 of every moisture content's best point at it, summed) for each strength tried at every
    moisture content that has points, in increasing strength; ``chi2``: each point's X2 to use instead of its own
    (:func:`relaxed`)."""
    vals = chi2 if chi2 is not None else [[q.chi2 for q in pts] for pts in points]
    told_b = [list(zip(pts, v)) for pts, v in zip(points, vals) if pts]
    strengths: list[float] = []
    for q in sorted((q for pts in points for q in pts), key=lambda q: q.strength):
        if not strengths or not _same(q.strength, strengths[-1]):
            strengths.append(q.strength)
    out = []
    for s in strengths:
        mins = [min((v for q, v in pts if _same(q.strength, s)), default=None) for pts in told_b]
        if told_b and all(m is not None for m in mins):
            out.append((s, float(sum(mins))))
    return out


def relaxed(points: list[list[Point]], lay: st.Layout, se: np.ndarray, J: np.ndarray) -> list[list[float]]:
    """Each point's X2 once its moisture's parameters are let go along the sensitivities ``J`` (points x searched
    parameters; a linear model): what is left of its whitened residual off the span of the whitened J of its
    moisture. For a model linear in its parameters this is the profile's X2 at the point's strength, whatever
    parameters it ran at; a point without its residual keeps its own X2."""
    out = []
    for b, pts in enumerate(points):
        rows = lay.blocks[b]
        w, _ = st.whitener(lay, rows, se)
        A = w(np.where(np.isfinite(J[rows]), J[rows], 0.0))
        vals = []
        for q in pts:
            if len(q.residual) != len(rows):
                vals.append(q.chi2)
                continue
            (left,), _ = st._off_span(A, w(np.asarray(q.residual, dtype=float)))
            vals.append(float(min(np.sum(left ** 2), q.chi2)))
        out.append(vals)
    return out


def shared_strength(points: list[list[Point]], fallback: float) -> tuple[float, float | None]:
    """The strength of lowest profiled X2 (:func:`strength_profile`) and that X2; ``fallback`` and None where no
    strength was tried at every moisture."""
    prof = strength_profile(points)
    if not prof:
        return fallback, None
    s, x2 = min(prof, key=lambda t: t[1])
    return s, x2


#: a tried strength whose X2 lies this many of its standard deviations above the fitted profile ran at poor
#: parameters for its strength (a point's X2 is at or above the profile, never below it by more than its noise)
#: and is left out of the fit
PROFILE_ABOVE_Z = 2.0


def profile_fit(prof: list[tuple[float, float]], dof: int) -> np.ndarray | None:
    """The profile's parabola (coefficients of s^2, s, 1), fitted to its tried strengths by least squares, each
    weighted by the inverse variance of its X2 (a non-central chi-square on ``dof`` degrees of freedom: 2 (2 X2 -
    dof), at least 2 dof): a point's X2 scatters by several units from its runs alone, so the interval is read
    from the fit to all of them, not from the differences between neighbours. One-sided: a strength more than
    PROFILE_ABOVE_Z standard deviations above the fit is left out and the rest refitted, until none is. None with
    fewer than 3 strengths."""
    s = np.array([t for t, _ in prof], dtype=float)
    v = np.array([x for _, x in prof], dtype=float)
    sd = np.sqrt(2.0 * np.maximum(2.0 * v - dof, dof))
    keep = np.ones(len(s), dtype=bool)
    c = None
    while keep.sum() >= 3:
        c = np.polyfit(s[keep], v[keep], 2, w=1.0 / sd[keep])
        above = keep & ((v - np.polyval(c, s)) / sd > PROFILE_ABOVE_Z)
        if not above.any() or keep.sum() - above.sum() < 3:
            break
        keep &= ~above
    return c


def profile_interval(prof: list[tuple[float, float]], strength_range: tuple[float, float], dof: int,
                     keep: float | None = None) -> tuple[float, float, bool, bool]:
    """(low, high, whether each reaches the range's end) of the strengths whose fitted profile (:func:`profile_fit`)
    lies within CHI2_95 of its lowest on the range: the contiguous set around that lowest, between the parabola's
    roots at that level or the range's ends; widened to hold ``keep`` (the strength reported). The whole range where
    the profile cannot be fitted."""
    lo_r, hi_r = strength_range
    c = profile_fit(prof, dof)
    if c is None:
        lo, hi = lo_r, hi_r
    else:
        f = np.poly1d(c)
        cands = [lo_r, hi_r] + ([-c[1] / (2.0 * c[0])] if c[0] > 0 else [])
        s_min = min((t for t in cands if lo_r <= t <= hi_r), key=f)
        roots = [float(r.real) for r in np.roots(c - np.array([0.0, 0.0, f(s_min) + CHI2_95])) if abs(r.imag) < 1e-12]
        lo = max([r for r in roots if lo_r < r < s_min], default=lo_r)
        hi = min([r for r in roots if s_min < r < hi_r], default=hi_r)
    if keep is not None:
        lo, hi = min(lo, keep), max(hi, keep)
    return float(lo), float(hi), bool(lo <= lo_r), bool(hi >= hi_r)


#: the profile's first sets: this many strengths spread evenly over the effect's range (the middles of as many equal
#: parts), every moisture at its best predicted parameters there (propose_at): the search's own points crowd
#: around its best strength and its spread points ran at random parameters, far above the profile
PROFILE_GRID = 4
#: then this many profile steps, each a set at either end of the interval where no strength near it was tried
PROFILE_ROUNDS = 1
#: where the profile cannot be fitted yet, the step out from the best, on the unit scale of the range
PROFILE_STEP = 0.25


def profile_grid(strength_range: tuple[float, float], n: int = PROFILE_GRID) -> list[float]:
    """``n`` strengths spread evenly over ``strength_range``: the middles of its ``n`` equal parts."""
    lo, hi = strength_range
    return [float(lo + (hi - lo) * (i + 0.5) / n) for i in range(n)]


def profile_probes(prof: list[tuple[float, float]], strength_range: tuple[float, float], dof: int) -> list[float]:
    """The strengths of the next profile step: each end of the profile's interval (:func:`profile_interval`) that
    is not the range's end and has no tried strength within STRENGTH_STEP (of the range); where the profile cannot
    be fitted, PROFILE_STEP out from the best tried strength on either side."""
    lo_r, hi_r = strength_range
    width = hi_r - lo_r if hi_r > lo_r else 1.0
    tried = [t for t, _ in prof]
    if len(prof) < 3:  # too few strengths for profile_fit
        s_best = min(prof, key=lambda t: t[1])[0] if prof else 0.5 * (lo_r + hi_r)
        ends = [min(max(s_best + h * PROFILE_STEP * width, lo_r), hi_r) for h in (-1.0, 1.0)]
    else:
        lo, hi, lo_end, hi_end = profile_interval(prof, strength_range, dof)
        ends = [v for v, at_end in ((lo, lo_end), (hi, hi_end)) if not at_end]
    return [float(v) for v in dict.fromkeys(ends) if all(abs(v - t) > STRENGTH_STEP * width for t in tried)]


def best(cases, names: list[str], points: list[list[Point]], current: Params,
         strength: float | None = None) -> dict[float, dict[str, float]]:
    """Every moisture content's point of lowest X2 (at ``strength`` if given; ``current`` where none was told)."""
    out = {}
    for b, case in enumerate(cases):
        p = dict(current[case.moisture_pct])
        pts = [q for q in points[b] if strength is None or _same(q.strength, strength)]
        if pts:
            p.update(zip(names, min(pts, key=lambda q: q.chi2).values))
        out[case.moisture_pct] = p
    return out


__all__ = ["CHI2_95", "PROFILE_GRID", "PROFILE_ROUNDS", "SPREAD", "Point", "best", "block_chi2", "in_turn", "profile_fit", "profile_grid", "profile_interval", "profile_probes", "relaxed",
           "propose", "propose_at", "propose_shared", "shared_strength", "spread", "spread_strengths", "strength_profile",
           "told"]
