"""The refit's shifted start: where the base model's own calibration says a model with the effect on fits best.

A refit begins at the re-tuned base point and steps along local sensitivities. Where the calibration absorbed
the withheld effect (moments on unbonded contacts come out as a sigma_coh three to twelve times the truth,
benchmarks/twin_check_draws.txt), tau hardly answers sigma_coh there, and one step does not travel back to
where the effect's own model fits (benchmarks/twin_check_draws.txt, --truth: on 4 of 6 draws the twin's own
model fits better than the true effect's refit by 2.4-6.8 sd).

The calibration itself knows more than the local sensitivities: its trials ran the base model over the whole
parameter space. This module uses them as a global model of the base model's tau (output space mapping, a
multi-fidelity correction):

* one GP of log tau over the parameters, the moisture and the load (:mod:`calib.tau_surrogate`, the
  calibration's own surrogate), told every search trial of the calibration (mean tau over its samples at each
  load, with its standard error);
* per moisture content and load, the correction ``c = log tau_model(p0) - GP(p0)``: the model's mean tau on the
  K diagnosis samples at the point ``p0`` where it last ran (its last refit step), less the GP's prediction
  there; it holds what the effect adds there and the diagnosis samples' offset from the calibration's;
* the shifted start: the parameters whose corrected prediction ``exp(GP(p) + c)`` scores best by the study's
  objective (Eq. 25's reduction), over random and local candidates of the whole space.

Its assumption: the effect shifts log tau by about the same at the start as at ``p0`` (additive on the log
scale). Where it does not (an effect that grows as bonds weaken), the start lies between ``p0`` and the effect's
best fit; where it grows the other way, beyond. So the shift is repeated (SHIFT_STEPS starts, each corrected by
the runs at the one before: the correction is then measured where the start lies), every start runs on the K
samples, and each moisture content keeps whichever of ``p0`` and the starts fits best there (:func:`keep_lowest`:
pairwise, on the refits' gains' own yardstick). The base model gets its own starts the same way, so that keeping the best of several
points favours no model over the base.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from calib.diagnose import stats as st
from calib.diagnose.search import Params, _Frame, in_turn
from calib.optimizer import ACQ_POINTS, _random_state

#: shifted starts per model, each from the runs at the one before
SHIFT_STEPS = 2


def calibration_rows(d, f: _Frame) -> list:
    """The tau surrogate's rows of every search trial of the calibration (all moisture contents the diagnosis
    covers; refine trials, which ran another box, left out), the moistures' trials taken in turn (search.in_turn:
    a model told at most MAX_ROWS of them keeps some of every moisture's)."""
    from calib import tau_surrogate as ts
    from calib.results import observations

    each = []
    for b, case in enumerate(d.cases):
        trials = []
        for o in observations(d.store.trials(d.study_id, case.moisture_pct)):
            if o.tau_kpa is None or o.normal_stress_kpa is None:
                continue
            try:
                u = f.unit([float(o.values[dim.name]) for dim in f.dims])
            except (KeyError, ValueError):
                continue
            trials.append(ts.rows_of(u, f.u_m[b], o.normal_stress_kpa, o.tau_kpa, o.tau_se_kpa, f.load_range))
        each.append(trials)
    return in_turn(each)


def corrections(model, f: _Frame, Y: np.ndarray, at: Params, cases) -> list[np.ndarray | None]:
    """Per moisture content, ``log tau`` of the runs ``Y`` (points x K samples, their mean at each load) less the
    GP's ``log tau`` at the parameters ``at`` they ran at; None where a load has no positive mean."""
    from calib import tau_surrogate as ts

    mean = st._nanmean(Y)
    out: list[np.ndarray | None] = []
    for b, case in enumerate(cases):
        tau = mean[f.rows[b]]
        if not (np.all(np.isfinite(tau)) and np.all(tau > 0)):
            out.append(None)
            continue
        u = np.array([f.unit([at[case.moisture_pct][dim.name] for dim in f.dims])])
        out.append(np.log(tau) - model.mean(ts._grid(u, f.u_m[b], f.features[b])))
    return out


def shifted(d, lay: st.Layout, Y: np.ndarray, at: Params, seed: int) -> dict[float, dict[str, float]] | None:
    """Every moisture content of diagnosis ``d``: its shifted start (see the module docstring) from the runs ``Y``
    at ``at``; ``at``'s own parameters where its correction is unknown. None where the calibration kept no
    trial's tau per load. Deterministic in its inputs."""
    from calib import tau_surrogate as ts

    cases, objective = d.cases, d.study.objective
    f = _Frame(d.study.parameters, cases, lay)
    rows = calibration_rows(d, f)
    if not rows:
        return None
    model = ts.TauModel(rows[:ts.MAX_ROWS], _random_state(seed, -3.0))
    corr = corrections(model, f, Y, at, cases)
    out = {}
    for b, case in enumerate(cases):
        if corr[b] is None:
            out[case.moisture_pct] = dict(at[case.moisture_pct])
            continue
        rs = _random_state(seed, case.moisture_pct)
        rng = np.random.default_rng(rs)
        per = len(f.features[b])

        def score(u: np.ndarray) -> np.ndarray:
            log_tau = model.mean(ts._grid(u, f.u_m[b], f.features[b])).reshape(len(u), per) + corr[b]
            return ts.scores(log_tau, f.lab[b], objective)

        cand = np.asarray(f.sk.transform(f.sk.rvs(ACQ_POINTS, random_state=rs)), dtype=float)
        here = np.array([f.unit([at[case.moisture_pct][dim.name] for dim in f.dims])])
        cand = np.vstack([cand, here])
        s = score(cand)
        centres = cand[np.argsort(s, kind="stable")[:5]]
        local = np.clip(np.repeat(centres, ts.LOCAL_POINTS // len(centres) + 1, axis=0)[:ts.LOCAL_POINTS]
                        + rng.normal(0.0, ts.LOCAL_SD, (ts.LOCAL_POINTS, cand.shape[1])), 0.0, 1.0)
        cand = np.vstack([cand, local])
        s = np.concatenate([s, score(local)])
        out[case.moisture_pct] = f.params(at[case.moisture_pct], cand[int(np.argmin(s))])
    return out


def _pair_x2(a: st.Residuals, b: st.Residuals, lay: st.Layout, rows: np.ndarray) -> tuple[float, float]:
    """The X2 of two fits at one moisture content's ``rows`` on the refits' gains' own yardstick
    (analysis.common_chi2: st.common_se, st.pair_chi2); NaN where a point is missing from either."""
    common = st.common_se(a.se, b.se)
    if not (np.all(np.isfinite(a.residual[rows])) and np.all(np.isfinite(b.residual[rows]))
            and np.all(np.isfinite(common[rows])) and np.all(common[rows] > 0)):
        return float("nan"), float("nan")
    return st.pair_chi2(a.residual, b.residual, common, lay, rows)


def keep_lowest(cases, lay: st.Layout,
                sets: Sequence[tuple[np.ndarray, Params]]) -> tuple[dict[float, dict[str, float]], list[int]]:
    """Per moisture content, the parameters of the set of ``sets`` (runs on the K samples, parameters by
    moisture) that fits best there: the first, then each next one kept where its X2 is lower than the one kept so
    far, the two on one yardstick (:func:`_pair_x2`: a point is not better for merely scattering less, and not
    worse for it either). Returns the parameters and, per moisture, the index of the set kept."""
    res = [st.residuals(Y, lay) for Y, _ in sets]
    out, took = {}, []
    for b, (case, rows) in enumerate(zip(cases, lay.blocks)):
        i = 0
        for j in range(1, len(sets)):
            xi, xj = _pair_x2(res[i], res[j], lay, rows)
            if np.isfinite(xj) and xj < xi:
                i = j
        out[case.moisture_pct] = dict(sets[i][1][case.moisture_pct])
        took.append(i)
    return out, took


def moved(cases, names: Sequence[str], a: Params, b: Mapping[float, Mapping[str, float]]) -> bool:
    """Whether ``b`` differs from ``a`` in any searched parameter at any moisture content."""
    return any(not np.isclose(float(a[c.moisture_pct][k]), float(b[c.moisture_pct][k]), rtol=1e-9, atol=0.0)
               for c in cases for k in names)


__all__ = ["SHIFT_STEPS", "calibration_rows", "corrections", "keep_lowest", "moved", "shifted"]
