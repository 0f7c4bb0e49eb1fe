"""From stored diagnosis runs to the answer: the gap, where it lies, which effect explains it, how far it shrinks.

:func:`screen` reads the screening runs and ranks the candidates;
:func:`refit_point` turns a ranking into the next refit's parameters;
:func:`summarise` assembles the whole diagnosis (the content of diagnosis.json).
Statistics are in :mod:`calib.diagnose.stats`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats as sps

from calib.diagnose import stats as st
from calib.diagnose.library import Candidate, candidate
from calib.envelope import fit_envelope
from calib.lab_curves import curve_shape
from calib.scoring import run_tau_kpa
from calib.shear import load_key

SHAPES = st.FEATURES[1:]
#: a candidate is named when its refit lowers X2 against the base model's refit (:func:`common_chi2`) by more than
#: this: the 95 % point of chi2 with one degree of freedom, the price of its one strength
CONFIRM_GAIN = float(sps.chi2.ppf(0.95, 1))


def _shape_of(h, tau, v) -> dict[str, float]:
    try:
        s = curve_shape(h, tau, v)
    except ValueError:
        return {}
    out = {"displacement_at_peak_mm": s.displacement_at_peak_mm, "post_peak_drop": s.post_peak_drop,
           "initial_stiffness_kpa_per_mm": s.initial_stiffness_kpa_per_mm}
    if s.dilation_mm is not None:
        out["dilation_mm"] = s.dilation_mm
    return out


def sim_features(study, data: dict[str, Any]) -> dict[str, float]:
    """Every observable of one stored run (tau under the study's peak statistic, the curve's shape)."""
    out = {st.TAU: run_tau_kpa(data, data.get("tau_max_kpa"), study.peak.statistic, study.peak.window_mm)}
    h = np.asarray(data.get("displacement_mm", []), float)
    tau = np.asarray(data.get("shear_stress_kpa", []), float)
    z = np.asarray(data.get("plate_z_mm", []), float)
    if h.size >= 3:
        out.update(_shape_of(h, tau, z if z.shape == h.shape else None))
    return out


def lab_features(curve, shear_distance_mm: float) -> dict[str, float]:
    """The shape features of a lab curve over the simulated shear distance."""
    keep = curve.displacement_mm <= shear_distance_mm + 1e-9
    if keep.sum() < 3:
        return {}
    v = None if curve.vertical_mm is None else curve.vertical_mm[keep]
    return _shape_of(curve.displacement_mm[keep], curve.shear_stress_kpa[keep], v)


def lab_test_features(curves, shear_distance_mm: float) -> dict[str, float]:
    """The shape features of one lab test: the mean over its repeats' curves of each curve's features (as the
    simulated side takes the mean over samples of each run's features), for the features every repeat has."""
    each = [lab_features(c, shear_distance_mm) for c in curves]
    common = set.intersection(*(set(f) for f in each)) if each else set()
    return {f: float(np.mean([e[f] for e in each])) for f in SHAPES if f in common}


@dataclass
class Data:
    """The observables of the diagnosis: layout and, per set label, the values on each sample."""

    lay: st.Layout
    seeds: list[int]  # diagnosis samples
    fresh: list[int]
    values: dict[str, np.ndarray]  # label -> (points, len(seeds))
    fresh_values: dict[str, np.ndarray]  # label -> (points, len(fresh))
    cases: list


def layout(d, shear_distance_mm: float) -> st.Layout:
    rows = []
    lab_cv = d.opts.lab_cv_pct / 100.0
    for b, case in enumerate(d.cases):
        for p in case.points:
            # a test measured on n >= 2 repeats scatters like the mean of n samples; else the option says
            n = float(len(p.curves)) if len(p.curves) >= 2 else float(d.opts.lab_samples)
            rows.append((b, case.moisture_pct, p.normal_stress_kpa, st.TAU, p.tau_kpa, (lab_cv * p.tau_kpa) ** 2, n))
            for f, v in lab_test_features(p.curves, shear_distance_mm).items():
                rows.append((b, case.moisture_pct, p.normal_stress_kpa, f, v, 0.0, n))
    cols = list(zip(*rows))
    return st.Layout(np.array(cols[0]), np.array(cols[1], float), np.array(cols[2], float), tuple(cols[3]),
                     np.array(cols[4], float), np.array(cols[5], float), np.array(cols[6], float))


def collect(d, planned, lay: st.Layout) -> Data:
    """The values of every planned job that has a COMPLETE run."""
    seeds, fresh = d.seeds()
    results = d.results(planned)
    index = {(b, load_key(l), f): i for i, (b, l, f) in enumerate(zip(lay.block, lay.load_kpa, lay.feature))}
    bidx = {c.moisture_pct: b for b, c in enumerate(d.cases)}
    values: dict[str, np.ndarray] = {}
    fvalues: dict[str, np.ndarray] = {}
    for i, j in enumerate(planned):
        data = results.get(i)
        if data is None:
            continue
        if j.seed in seeds:
            arr, col = values.setdefault(j.label, np.full((lay.size, len(seeds)), np.nan)), seeds.index(j.seed)
        else:
            arr, col = fvalues.setdefault(j.label, np.full((lay.size, len(fresh)), np.nan)), fresh.index(j.seed)
        b = bidx[j.case.moisture_pct]
        for f, v in sim_features(d.study, data).items():
            i = index.get((b, load_key(j.load_kpa), f))
            if i is not None and math.isfinite(v):
                arr[i, col] = v
    return Data(lay, seeds, fresh, values, fvalues, list(d.cases))


@dataclass
class Screening:
    data: Data
    J: np.ndarray
    center: str  # the label of the re-tuned base model's runs
    center_params: dict[float, dict[str, float]]
    base: st.Residuals
    chi2: float
    dof: int
    rankings: list[st.Ranking]
    threshold_p: float


def sensitivities(d, planned) -> tuple[Data, np.ndarray]:
    """The observables so far and J (points x searched parameters) from the "base" and "d:<name>" runs."""
    study = d.study
    lay = layout(d, study.fidelity.shear_distance_mm)
    data = collect(d, planned, lay)
    J = stepped_jacobian(d, data, "base", "d")
    return data, (np.zeros((lay.size, len(study.parameters.dimensions))) if J is None
                  else np.where(np.isfinite(J), J, 0.0))


def stepped_jacobian(d, data: Data, center: str, prefix: str,
                     origin: dict[float, dict[str, float]] | None = None) -> np.ndarray | None:
    """J (points x searched parameters) from the runs of set ``center`` and of its stepped sets
    "<prefix>:<parameter>" (:meth:`Diagnoser.step_sets` from ``origin``, default the calibrated parameters): per
    point, the derivative of its own moisture's stepped parameter; NaN where a run is missing, None without the
    centre's runs."""
    Y0 = data.values.get(center)
    if Y0 is None:
        return None
    names = [dim.name for dim in d.study.parameters.dimensions]
    h = _step_sizes(d, origin)[data.lay.block]
    return st.sensitivities(Y0, [data.values.get(f"{prefix}:{n}", np.full_like(Y0, np.nan)) for n in names],
                            [h[:, k] for k in range(len(names))])


def _step_sizes(d, origin: dict[float, dict[str, float]] | None = None) -> np.ndarray:
    """The finite-difference step (moistures x searched parameters, the search scale, signed) of
    :meth:`Diagnoser.steps` from ``origin`` (default: the calibrated parameters)."""
    return np.array([[h for _, _, h in d.steps(c, None if origin is None else origin[c.moisture_pct])] for c in d.cases])


def _gauss_newton(d, Y: np.ndarray, lay: st.Layout, J: np.ndarray, origin) -> dict[float, dict[str, float]]:
    """Every moisture's parameters one bounded Gauss-Newton step from ``origin``, cancelling the residual of the
    runs ``Y`` (made at ``origin``) with sensitivities ``J``."""
    res = st.residuals(Y, lay)
    lo, hi = _room(d, origin)
    return _moved(d, st.linear_step(res.residual, res.se, J, lay, lo, hi), origin=origin)


def _linear_model(scr: Screening, name: str, strength: float) -> np.ndarray | None:
    """The screening's linear model of the runs at the re-tuned point with ``name`` at ``strength``: the re-tuned
    runs mixed with the probe's in proportion strength / probe (the base model: the re-tuned runs)."""
    Y0 = scr.data.values.get(scr.center)
    if name == "base" or Y0 is None:
        return Y0
    c = candidate(name)
    return st._mix(Y0, scr.data.values.get(f"probe:{name}", np.full_like(Y0, np.nan)), strength / c.probe)


def deviance_of(data: Data, label: str) -> float:
    """-2 log likelihood (less constants) of a set's unprojected residual: X2 + sum of log variances."""
    Y = data.values.get(label)
    if Y is None:
        return float("inf")
    f = _fit_stats(Y, data.lay)
    return float("inf") if f is None else f["deviance"]


def center_step(d, data: Data, J: np.ndarray, label: str, params) -> dict[float, dict[str, float]]:
    """The next re-tuning point of the base model from the runs of ``label`` at ``params`` (a chord step)."""
    return _gauss_newton(d, data.values[label], data.lay, J, params)


def with_correlation(data: Data) -> Data:
    """``data`` whose layout carries the pooled correlation of a sample's deviations between points."""
    import dataclasses

    lay = dataclasses.replace(data.lay, corr=st.noise_correlation(list(data.values.values()), data.lay))
    return dataclasses.replace(data, lay=lay)


def screen(d, planned, center: str, center_params) -> Screening:
    data, J = sensitivities(d, planned)
    data = with_correlation(data)
    lay = data.lay
    Y0 = data.values.get(center, np.full((lay.size, len(data.seeds)), np.nan))
    base = st.residuals(Y0, lay)
    x2, dof = st.chi2(Y0, J, lay)
    rankings = []
    for c in d.candidates:
        Ye = data.values.get(f"probe:{c.name}", np.full_like(Y0, np.nan))
        prof = st.profile(Y0, Ye, c.probe, J, lay, c.low, c.high)
        both = np.isfinite(Y0) & np.isfinite(Ye)
        diff = np.where(both, Ye - Y0, np.nan) / c.probe
        n = np.sum(np.isfinite(diff), axis=1)
        sig = st._nanmean(diff)
        se = np.where(n >= 2, np.nanstd(np.where(n[:, None] >= 2, diff, 0.0), axis=1, ddof=1) / np.sqrt(np.maximum(n, 1)),
                      np.nan)
        notes = []
        if np.sum(np.isfinite(sig)) < lay.size:
            notes.append(f"{lay.size - int(np.sum(np.isfinite(sig)))} of {lay.size} points without probe runs")
        rankings.append(st.Ranking(c.name, c.kind, c.unit, prof, sig, se, notes,
                                   st.signature_beyond_retuning(Y0, Ye, J, lay)))
    rankings.sort(key=lambda r: (r.profile.p_value, -r.profile.delta))
    return Screening(data, J, center, center_params, base, x2, dof, rankings, 0.05 / max(len(d.candidates), 1))


#: the power at which :func:`detectability` states the smallest detectable strength
DETECT_POWER = 0.8
#: a candidate whose signature beyond re-tuning is this close to a significant one's (|cosine|) is its near twin:
#: the screening cannot tell the two apart, so the significant one's test speaks for both, and both are refitted
ALIKE_COSINE = 0.8


def detectability(scr: Screening) -> dict[str, Any]:
    """What this diagnosis could have seen: per effect, how many standard errors one probe moves the residual
    beyond re-tuning, the smallest strength the screening finds with probability DETECT_POWER at its own level
    (Bonferroni), and the effect it is most alike (the cosine of their signatures beyond re-tuning: near 1, the
    screening cannot tell the two apart); the whole matrix of cosines. The linear model of the screening: a
    strength beyond MAX_PROBES probes is extrapolated."""
    names = [r.name for r in scr.rankings]
    size = scr.data.lay.size
    V = np.array([r.beyond if r.beyond is not None else np.zeros(size) for r in scr.rankings]).reshape(len(names), size)
    length = np.linalg.norm(V, axis=1)
    unit = V / np.where(length > 0, length, 1.0)[:, None]
    cos = unit @ unit.T
    by_effect = {}
    for i, r in enumerate(scr.rankings):
        c = candidate(r.name)
        mds = st.detectable_strength(float(length[i]), c.probe, scr.threshold_p, r.profile.side != 0, DETECT_POWER)
        others = [j for j in range(len(names)) if j != i and length[j] > 0]
        alike = max(others, key=lambda j: abs(cos[i, j])) if length[i] > 0 and others else None
        by_effect[r.name] = {
            "per_probe_se": float(length[i]),
            "detectable_strength": _num(mds),
            "detectable_probes": _num(mds / abs(c.probe)),
            "most_alike": None if alike is None else {"effect": names[alike], "cosine": float(cos[i, alike])},
        }
    return {"power": DETECT_POWER, "alpha": scr.threshold_p, "effects": names,
            "cosine": [[float(v) for v in row] for row in cos], "by_effect": by_effect}


def near_twins(scr: Screening, names: list[str], cosine: list[list[float]] | None = None) -> list[str]:
    """The candidates not in ``names`` whose signature beyond re-tuning has |cosine| >= ALIKE_COSINE with one of
    ``names`` (significant candidates), in the screening's order (``cosine``: detectability's matrix, computed
    when not given)."""
    order = [r.name for r in scr.rankings]
    cos = np.array(detectability(scr)["cosine"] if cosine is None else cosine, float)
    mine = [order.index(n) for n in names if n in order]
    return [order[j] for j in range(len(order)) if order[j] not in names
            and any(abs(cos[i, j]) >= ALIKE_COSINE for i in mine)]


def refit_strength(rank: st.Ranking) -> float:
    """The strength a refit runs a candidate at: on for a switch, the profile's best for a strength."""
    return 1.0 if rank.kind == "switch" else rank.profile.best


def candidate_jacobian(d, scr: Screening, name: str, strength: float, planned) -> np.ndarray:
    """J of the model with candidate ``name`` at ``strength``, at the re-tuned point: the candidate's own
    sensitivities ("dc:<name>:<parameter>" against "probe:<name>", both at its probe strength) mixed with the
    base model's as the observables are, linearly in strength / probe (a switch, at 1: its own). A point
    without the candidate's runs keeps the base model's derivative."""
    c = candidate(name)
    lay = scr.data.lay
    data = collect(d, planned, lay)
    Jc = stepped_jacobian(d, data, f"probe:{name}", f"dc:{name}", scr.center_params)
    if Jc is None:
        return scr.J
    Jc = np.where(np.isfinite(Jc), Jc, scr.J)
    t = strength / c.probe
    return (1.0 - t) * scr.J + t * Jc


def refit_point(d, scr: Screening, name: str, strength: float, J: np.ndarray | None = None) -> dict[float, dict[str, float]]:
    """Every moisture's parameters after one Gauss-Newton step of the linear model at ``strength``, from the
    re-tuned base model, with sensitivities ``J`` (default: the base model's; the base model's own refit is
    the re-tuned point itself)."""
    if name == "base":
        return scr.center_params
    return _gauss_newton(d, _linear_model(scr, name, strength), scr.data.lay, scr.J if J is None else J,
                         scr.center_params)


def _to_search(dim, v: float) -> float:
    """A parameter's value in its search scale (log or linear)."""
    return math.log(v) if dim.scale == "log" else v


def _moved(d, step: np.ndarray, origin: dict[float, dict[str, float]] | None = None) -> dict[float, dict[str, float]]:
    out = {}
    for b, case in enumerate(d.cases):
        p = dict(origin[case.moisture_pct]) if origin else d.params(case)
        for k, dim in enumerate(d.study.parameters.dimensions):
            u = _to_search(dim, p[dim.name]) + float(step[b, k])
            v = math.exp(u) if dim.scale == "log" else u
            p[dim.name] = float(min(max(v, dim.low), dim.high))
        out[case.moisture_pct] = p
    return out


def _search_scale(d, params) -> np.ndarray:
    """Every moisture's parameters (moistures x searched parameters) in the search scale (log or linear)."""
    return np.array([[_to_search(dim, params[c.moisture_pct][dim.name]) for dim in d.study.parameters.dimensions]
                     for c in d.cases])


def secant_update(J: np.ndarray, dx: np.ndarray, dy: np.ndarray, lay: st.Layout,
                  scale: np.ndarray | None = None) -> np.ndarray:
    """Broyden's rank-one update of every moisture's block of J: after a step ``dx`` (moistures x parameters,
    the search scale) that changed the mean observables by ``dy`` (points), J answers that step exactly and
    changes least otherwise, least measured in units of ``scale`` (moistures x parameters, the finite-difference
    steps: a unit of log sigma_coh and a unit of eta are not alike). A chord step keeps the sensitivities of
    where the refit began; the update lets a far step (a switch moves eta by half) converge in a few steps.
    Points with no change measured keep J."""
    out = J.copy()
    scale = np.ones_like(dx) if scale is None else np.abs(scale)
    for b, rows in enumerate(lay.blocks):
        s = dx[b]
        w = s / scale[b] ** 2
        n2 = float(s @ w)
        if not n2 > 0:
            continue
        ok = rows[np.isfinite(dy[rows])]
        out[ok] += np.outer(dy[ok] - J[ok] @ s, w) / n2
    return out


def next_point(d, scr: Screening, name: str, step_no: int, params, strength: float, planned,
               J: np.ndarray | None = None, previous=None) -> tuple[dict[float, dict[str, float]], np.ndarray]:
    """Parameters of refit step ``step_no`` + 1 from the runs of step ``step_no``, and the sensitivities it
    used: ``J`` (default the base model's) updated by the secant of step ``step_no``, from ``previous``
    (the parameters the step began at; default the re-tuned point) to ``params``."""
    lay = scr.data.lay
    J = scr.J if J is None else J
    data = collect(d, planned, lay)
    Y = data.values.get(f"refit:{name}:{step_no}")
    if Y is None:
        return params, J
    # where the step began: the linear model at the re-tuned point (step 1), else the previous step's runs
    Yp = _linear_model(scr, name, strength) if step_no == 1 else data.values.get(f"refit:{name}:{step_no - 1}")
    if Yp is not None:
        both = np.isfinite(Y) & np.isfinite(Yp)
        dy = st._nanmean(np.where(both, Y - Yp, np.nan))
        dx = _search_scale(d, params) - _search_scale(d, scr.center_params if previous is None else previous)
        J = secant_update(J, dx, dy, lay, _step_sizes(d))
    return _gauss_newton(d, Y, lay, J, params), J


def _room(d, origin: dict[float, dict[str, float]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How far each moisture's parameters may step (in the search scale) before leaving the searched range."""
    dims = d.study.parameters.dimensions
    lo = np.zeros((len(d.cases), len(dims)))
    hi = np.zeros_like(lo)
    for b, case in enumerate(d.cases):
        p = origin[case.moisture_pct] if origin else d.params(case)
        for k, dim in enumerate(dims):
            u = _to_search(dim, p[dim.name])
            lo[b, k], hi[b, k] = _to_search(dim, dim.low) - u, _to_search(dim, dim.high) - u
    return lo, hi


def _errors(mean: np.ndarray, lay: st.Layout) -> np.ndarray:
    """Eq. 25's relative error [%] at every tau point (NaN at the shape features, whose lab value may be 0)."""
    tau = lay.rows(st.TAU)
    lab = np.where(tau, lay.lab, 1.0)
    return np.where(tau, 100.0 * np.abs(mean - lay.lab) / lab, np.nan)


def _fit_stats(Y: np.ndarray | None, lay: st.Layout, scatter_of: np.ndarray | None = None) -> dict[str, Any] | None:
    """The fit of runs ``Y`` (points x samples) to the lab; one sample's scatter from ``Y`` or ``scatter_of``."""
    if Y is None or not np.isfinite(Y).any():
        return None
    res = st.residuals(Y, lay, scatter_of)
    ok = np.isfinite(res.residual) & (res.se > 0)
    err = _errors(res.mean, lay)
    tau = lay.rows(st.TAU) & np.isfinite(err)
    # the standard error of the mean tau error over points, by the delta method on independent points
    se_err = np.where(tau, 100.0 * res.se / np.where(tau, lay.lab, 1.0), np.nan)
    x2, logdet = 0.0, 0.0
    for rows in lay.blocks:
        rows = rows[ok[rows]]
        if rows.size:
            w, ld = st.whitener(lay, rows, res.se)
            x2 += float(np.sum(w(res.residual[rows]) ** 2))
            logdet += ld
    return {
        "chi2": x2,
        "deviance": x2 + logdet,
        "points": int(ok.sum()),
        "mean_error_pct": float(np.nanmean(err[tau])) if tau.any() else None,
        "mean_error_se_pct": float(np.sqrt(np.nansum(se_err[tau] ** 2)) / max(tau.sum(), 1)) if tau.any() else None,
        "error_pct": [None if not np.isfinite(e) else float(e) for e in err],
        "tau_kpa": [None if not np.isfinite(m) else float(m) for m in res.mean],
        "se": [None if not np.isfinite(s) else float(s) for s in res.se],
    }


def fit_values(fit: dict[str, Any], key: str) -> np.ndarray:
    """A per-point list of :func:`_fit_stats` (``tau_kpa``, ``se``, ``error_pct``) as an array, NaN for None."""
    return np.array([np.nan if v is None else v for v in fit[key]], float)


def common_chi2(base_fit: dict[str, Any], fit: dict[str, Any], lay: st.Layout) -> tuple[float, float, int] | None:
    """X2 of ``base_fit``'s and of ``fit``'s means (two :func:`_fit_stats` on the same samples) and the points they
    share, both residuals whitened with one standard error per point, the root mean square of the two fits'.

    One yardstick for both: a deviance with each fit's own variance rewards a model whose runs merely scatter less
    (K samples estimate a variance within about +-25 %, which moves the log-variance sum by several units)."""
    mb, me, sb, se = (fit_values(f, key) for f, key in ((base_fit, "tau_kpa"), (fit, "tau_kpa"), (base_fit, "se"), (fit, "se")))
    common = st.common_se(sb, se)
    ok = np.isfinite(mb) & np.isfinite(me) & np.isfinite(common) & (common > 0)
    if not ok.any():
        return None
    xb = xe = 0.0
    for rows in lay.blocks:
        rows = rows[ok[rows]]
        if rows.size:
            b, e = st.pair_chi2(mb - lay.lab, me - lay.lab, common, lay, rows)
            xb, xe = xb + b, xe + e
    return xb, xe, int(ok.sum())


def envelope_table(Y: np.ndarray, lay: st.Layout, cases) -> list[dict[str, Any]]:
    """Per moisture: the simulated and lab envelopes (friction angle, cohesion) with the simulation's standard error."""
    out = []
    for b, case in enumerate(cases):
        rows = np.flatnonzero((lay.block == b) & lay.rows(st.TAU))
        loads = lay.load_kpa[rows]
        lab = fit_envelope(loads, lay.lab[rows])
        mean = st._nanmean(Y[rows])
        if not np.isfinite(mean).all():
            out.append({"moisture_pct": case.moisture_pct, "phi_lab_deg": lab.friction_angle_deg, "c_lab_kpa": lab.cohesion_kpa})
            continue
        sim = fit_envelope(loads, mean)
        phis, cs = st.envelope_per_sample(Y[rows], loads)
        k = int(np.sum(np.isfinite(phis)))
        phi_se = float(np.nanstd(phis, ddof=1) / math.sqrt(k)) if k >= 2 else float("nan")
        c_se = float(np.nanstd(cs, ddof=1) / math.sqrt(k)) if k >= 2 else float("nan")
        out.append({
            "moisture_pct": case.moisture_pct,
            "phi_sim_deg": sim.friction_angle_deg, "phi_se_deg": phi_se, "phi_lab_deg": lab.friction_angle_deg,
            "dphi_deg": sim.friction_angle_deg - lab.friction_angle_deg,
            "c_sim_kpa": sim.cohesion_kpa, "c_se_kpa": c_se, "c_lab_kpa": lab.cohesion_kpa,
            "dc_kpa": sim.cohesion_kpa - lab.cohesion_kpa,
        })
    return out


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def summarise(d, scr: Screening, refits: list[dict[str, Any]], planned) -> dict[str, Any]:
    """The whole diagnosis as plain data (diagnosis.json)."""
    lay, data = scr.data.lay, scr.data
    Y0 = data.values.get(scr.center)
    base = scr.base
    z = base.residual / base.se
    crit = float(sps.norm.ppf(0.975))
    points = [{
        "moisture_pct": float(m), "normal_stress_kpa": float(l), "feature": f, "lab": float(v),
        "sim": _num(base.mean[i]), "se": _num(base.se[i]), "residual": _num(base.residual[i]), "z": _num(z[i]),
        "verdict": "gap" if np.isfinite(z[i]) and abs(z[i]) > crit else "noise",
    } for i, (m, l, f, v) in enumerate(zip(lay.moisture_pct, lay.load_kpa, lay.feature, lay.lab))]
    env = envelope_table(Y0, lay, data.cases)
    x = np.array([e["moisture_pct"] for e in env])
    trends = {}
    for key, se_key in (("dphi_deg", "phi_se_deg"), ("dc_kpa", "c_se_kpa")):
        y = np.array([e.get(key, np.nan) for e in env], float)
        s = np.array([e.get(se_key, np.nan) for e in env], float)
        # one standard error for every moisture (the root mean square): a moisture's own, from K samples' envelopes,
        # is too uncertain to weight by (with K = 4 one came out at a third of the others')
        s = np.full_like(s, np.sqrt(np.nanmean(s ** 2))) if np.isfinite(s).any() else s
        slope, sse, p = st.weighted_trend(x, y, s)
        trends[f"{key}_per_pct_moisture"] = {"slope": _num(slope), "se": _num(sse), "p": _num(p)}
    tau = lay.rows(st.TAU) & np.isfinite(z)
    slope, sse, p = st.weighted_trend(lay.load_kpa[tau], base.residual[tau] / lay.lab[tau] * 100,
                                      base.se[tau] / lay.lab[tau] * 100)
    trends["tau_error_pct_per_kpa"] = {"slope": _num(slope), "se": _num(sse), "p": _num(p)}
    p_gap = float(sps.chi2.sf(scr.chi2, scr.dof)) if scr.dof > 0 else None

    ranking = []
    sensitivity = detectability(scr)
    twins = set(near_twins(scr, [r.name for r in scr.rankings if r.profile.p_value < scr.threshold_p],
                           sensitivity["cosine"]))
    for r in scr.rankings:
        lo, hi, lo_edge, hi_edge = r.profile.interval()
        ranking.append({
            "effect": r.name, "kind": r.kind, "unit": r.unit,
            "score_stat": r.profile.delta, "p": r.profile.p_value, "significant": r.profile.p_value < scr.threshold_p,
            # not significant, but a significant candidate's near twin (ALIKE_COSINE): refitted and eligible as it is
            "near_twin": r.name in twins,
            "strength": r.profile.best, "interval": [lo, hi], "interval_at_range_edge": [lo_edge, hi_edge],
            "chi2_after": r.profile.chi2_min,
            "explained_share": max(scr.chi2 - r.profile.chi2_min, 0.0) / scr.chi2 if scr.chi2 > 0 else None,
            "signature": [_num(v) for v in r.signature], "signature_se": [_num(v) for v in r.signature_se],
            "notes": r.notes,
            **sensitivity["by_effect"][r.name],
        })
    effect, confirmed, alike, why = answer(ranking, refits, lay, scr.threshold_p, every=d.opts.refit == "all")
    top = ranking[0] if ranking else None
    gap = p_gap is not None and p_gap < 0.05
    return {
        "study": d.study.name,
        "backend": d.study.backend.name,
        "fidelity": d.study.fidelity.name,
        "options": {"replicates": d.opts.replicates, "fresh": d.opts.fresh, "budget": d.opts.budget, "refit": d.opts.refit,
                    "search": d.opts.search, "shift": d.opts.shift, "separate": d.opts.separate,
                    "lab_cv_pct": d.opts.lab_cv_pct, "lab_samples": d.opts.lab_samples,
                    "lab_repeats": sorted({len(p.curves) for c in data.cases for p in c.points}), "alpha": d.opts.alpha,
                    "effects": [c.name for c in d.candidates]},
        "seeds": data.seeds, "fresh_seeds": data.fresh,
        "moistures": [c.moisture_pct for c in data.cases],
        "skipped_moistures": list(d.skipped),
        "calibrated": {str(c.moisture_pct): d.params(c) for c in data.cases},
        "retuned": {"label": scr.center, "params": {str(k): v for k, v in scr.center_params.items()},
                    "calibrated_fit": _fit_stats(data.values.get("base"), lay)},
        "gap": {"chi2": scr.chi2, "dof": scr.dof, "p": p_gap, "beyond_noise": gap, "points": points,
                "envelope": env, "trends": trends,
                "base_fit": _fit_stats(Y0, lay)},
        "ranking": ranking,
        "detectability": {k: v for k, v in sensitivity.items() if k != "by_effect"},
        "refits": refits,
        "answer": {"gap_beyond_noise": gap, "effect": effect, "confirmed": confirmed, "not_told_apart_from": alike,
                   "screened": top["effect"] if top is not None and top["significant"] else None, "why": why},
    }


def refit_gains(refits: list[dict[str, Any]], lay: st.Layout) -> None:
    """Each effect's refit against the base model's, on one yardstick (:func:`common_chi2`): in sample
    ("chi2_gain", "common_chi2") and on the fresh samples ("fresh_chi2_gain", "fresh_common_chi2"), in place."""
    base_refit = next((f for f in refits if f["model"] == "base"), None)
    for f in refits:
        if f["model"] == "base" or base_refit is None:
            continue
        for where, key in (("in_sample", "chi2_gain"), ("fresh", "fresh_chi2_gain")):
            if not (f.get(where) and base_refit.get(where)):
                continue
            if where == "in_sample":
                f["deviance_gain"] = base_refit[where]["deviance"] - f[where]["deviance"]
            both = common_chi2(base_refit[where], f[where], lay)
            if both is not None:
                # the gap that is not noise: X2 beyond its expectation (one per point), before and after
                f["common_chi2" if where == "in_sample" else "fresh_common_chi2"] = {
                    "base": both[0], "effect": both[1], "points": both[2]}
                f[key] = both[0] - both[1]


#: two confirmed candidates are told apart when their X2 differ by more than this many standard deviations of the
#: difference (:func:`rival_difference`): two-sided, 5 %
TOLD_APART_Z = float(sps.norm.ppf(0.975))


def rival_difference(fa: dict[str, Any], fb: dict[str, Any], lay: st.Layout) -> tuple[float, float] | None:
    """(X2 of fit ``fb`` less X2 of fit ``fa``, both on one yardstick (:func:`common_chi2`), and that difference's
    standard deviation were the two models equally close to the truth), from two fits on the same samples.

    Two models fitted to the same data, neither nested in the other (Vuong's test): with y the whitened data and
    m_a, m_b the two fits' whitened means, X2_b - X2_a = 2 (m_a - m_b) . (y - (m_a + m_b) / 2), whose standard
    deviation under y's unit scatter is 2 |m_a - m_b|. Two near twins that both move the model far from the base
    model (the two switches acting on unbonded contacts) differ by a large X2 from the scatter alone: a fixed
    margin would tell them apart by chance."""
    both = common_chi2(fa, fb, lay)
    if both is None:
        return None

    ma, mb = fit_values(fa, "tau_kpa"), fit_values(fb, "tau_kpa")
    common = st.common_se(fit_values(fa, "se"), fit_values(fb, "se"))
    ok = np.isfinite(ma) & np.isfinite(mb) & np.isfinite(common) & (common > 0)
    dist2 = 0.0
    for rows in lay.blocks:
        rows = rows[ok[rows]]
        if rows.size:
            w, _ = st.whitener(lay, rows, common)
            dist2 += float(np.sum(w(ma[rows] - mb[rows]) ** 2))
    return both[1] - both[0], 2.0 * math.sqrt(dist2)


def not_told_apart(effect: str, gains: dict[str, float], held: dict[str, float | None],
                   fits: dict[str, dict[str, Any]] | None = None, lay: st.Layout | None = None) -> list[str]:
    """The other confirmed candidates (``gains``: their refits' X2 gains in sample; ``held``: on the fresh
    samples; ``fits``: their refits' in-sample fits) that the named ``effect`` is not told apart from: its in-sample
    X2 beats theirs, the two compared directly on one yardstick (:func:`rival_difference`; without ``fits``, their
    gains against the base model), by no more than CONFIRM_GAIN (two models of one strength each fitted to the
    same runs: the same price the effect pays against the base model) nor by more than TOLD_APART_Z standard
    deviations of the difference, or the fresh samples gain at least as much from theirs. Each gain is measured
    against the base model on a yardstick of its own pair (:func:`common_chi2`), and two refits whose standard
    errors differ (tau's scale with its mean) can rank one way by their gains and the other way directly. Both then explain
    the gap, and these data cannot say which (the two switches acting on unbonded contacts, whose signatures have a
    cosine near 0.9, are the usual pair)."""
    mine, mine_held = gains[effect], held.get(effect)
    out = []
    for k, g in gains.items():
        if k == effect:
            continue
        diff = None
        if fits is not None and lay is not None and effect in fits and k in fits:
            diff = rival_difference(fits[effect], fits[k], lay)
        # the two refits compared directly, on their own yardstick, where their fits are given; else their gains
        close = (mine - g <= CONFIRM_GAIN if diff is None else diff[0] <= max(CONFIRM_GAIN, TOLD_APART_Z * diff[1]))
        if close or (mine_held is not None and held.get(k) is not None and held[k] >= mine_held):
            out.append(k)
    return sorted(out)


def answer(ranking: list[dict[str, Any]], refits: list[dict[str, Any]], lay: st.Layout,
           threshold_p: float, every: bool = False) -> tuple[str | None, bool | None, list[str], str]:
    """(the effect named or None, whether a refit confirmed it, the confirmed candidates it is not told apart
    from (:func:`not_told_apart`), why), from the ranked screening (summarise's entries) and the refits
    (:func:`refit_summary`'s, their gains added by :func:`refit_gains`).

    Screening first (the score test, calibrated against the scatter, its own runs' too), then the refit confirms
    on real runs: a significant candidate is named when its refit lowers X2 (one yardstick for both, see
    common_chi2) against the re-tuned base model's refit by more than its strength costs (CONFIRM_GAIN) on the K
    samples, and does not raise it on the H fresh ones (held out: the screening chose the candidate on the K
    samples' residual, so their gain is biased upwards, the fresh samples' is not; it is also far noisier, so it
    vetoes, it does not rank); of those, the one whose refit lowers X2 most is named. A significant candidate's
    near twin (its signature beyond re-tuning within ALIKE_COSINE of the other's: the screening cannot tell them
    apart, and its test speaks for both) is refitted and eligible as a significant one: otherwise the answer
    would name one of two effects that the screening sees alike and not say so, because the other was never
    refitted. The screening's linear
    model only ranks them. The other confirmed candidates that the named one is not told apart from are listed
    beside it (and in ``why``): the answer is then "this one or those", not a coin toss between near twins.

    ``every`` (every candidate refitted, `--refit all`): the screening's significance is not asked for; a
    candidate's refit must lower X2 by more than chi-square 1's point at the screening's Bonferroni level
    (``threshold_p``: the likelihood-ratio test of its strength, paid for every candidate tried), and not raise it
    on the fresh samples. The score test is a local test: where the calibration has absorbed an effect far from
    the truth (a switch), the effect's signature at the re-tuned point need not be what separates the data from
    the model, and only a refit tells."""
    refit_gains(refits, lay)
    base_refit = next((f for f in refits if f["model"] == "base"), None)
    top = ranking[0] if ranking else None
    if top is None:
        return None, None, [], ""
    price = float(sps.chi2.isf(threshold_p, 1)) if every else CONFIRM_GAIN
    tried = {f["model"] for f in refits if f["model"] != "base" and f.get("chi2_gain") is not None}
    if not top["significant"] and not (every and tried):
        why = (f"no effect in the library explains the gap beyond noise: the best, {top['effect']}, explains X2 "
               f"{top['score_stat']:.1f} (p = {top['p']:.2g}; needs p < {threshold_p:.2g})")
        seen = [r for r in ranking if r.get("detectable_strength") is not None]
        if seen:
            why += (f"; this diagnosis would have found (with probability {DETECT_POWER:.0%}) "
                    + ", ".join(f"{r['effect']} from |strength| {r['detectable_strength']:.3g} {r['unit']}"
                                for r in seen))
        return None, None, [], why
    eligible = tried if every else {r["effect"] for r in ranking if r["significant"] or r.get("near_twin")}
    gains = {f["model"]: f["chi2_gain"] for f in refits if f["model"] in eligible and f.get("chi2_gain") is not None}
    held = {f["model"]: f.get("fresh_chi2_gain") for f in refits if f["model"] in gains}
    passed = {k: v for k, v in gains.items() if v > price and (held[k] is None or held[k] > 0)}

    def screened(r: dict) -> str:
        return (f"{r['effect']} explains X2 {r['score_stat']:.1f} beyond re-tuning (p = {r['p']:.2g}, "
                f"{'below' if r['significant'] else 'not below'} {threshold_p:.2g}), at strength {r['strength']:.3g} "
                f"{r['unit']} [{r['interval'][0]:.3g}, {r['interval'][1]:.3g}]")

    def shrink(name: str) -> str:
        fit = next(f for f in refits if f["model"] == name)
        b, a = base_refit["in_sample"]["mean_error_pct"], fit["in_sample"]["mean_error_pct"]
        return f"tau error {b:.2f} -> {a:.2f} % in sample"

    def table() -> str:
        return ", ".join(f"{k}: {v:+.1f}" + ("" if held[k] is None else f" ({held[k]:+.1f} fresh)")
                         for k, v in gains.items())

    if passed:
        effect = max(passed, key=passed.get)
        why = (f"{screened(next(r for r in ranking if r['effect'] == effect))}; its refit on real runs lowers "
               f"X2 by {passed[effect]:.1f} (more than {price:.2f}, the price of its strength"
               + (f" at p < {threshold_p:.2g}, every candidate refitted)" if every else ")")
               + ("" if held[effect] is None else f" and by {held[effect]:.1f} on the fresh samples (held out)")
               + f": {shrink(effect)}")
        if len(gains) > 1:
            why += (f"; of the {'candidates' if every else 'significant candidates'} refitted (X2 lower by {table()}) "
                    f"its refit fits best")
        fits = {f["model"]: f["in_sample"] for f in refits if f["model"] in passed and f.get("in_sample")}
        alike = not_told_apart(effect, passed, held, fits, lay)
        if alike:
            why += (f"; but not told apart from {', '.join(alike)}, whose refit also confirms (its X2, compared "
                    f"directly, within {CONFIRM_GAIN:.2f} or {TOLD_APART_Z:.2f} standard deviations of the difference of "
                    f"this one's in sample, or its gain at least as large on the fresh samples): both explain the gap "
                    f"and these data cannot say which")
        return effect, True, alike, why
    if gains:
        best = max(gains, key=gains.get)
        return None, False, [], (
            f"no effect confirmed: the screening's best, {screened(top)}, but no "
            f"{'' if every else 'significant '}candidate's refit on "
            f"real runs lowers X2 by more than {price:.2f} on the diagnosis samples without raising it on "
            f"the fresh ones (X2 lower by {table()}; {best}: {shrink(best)}): the screening's linear model, the "
            f"runs' scatter or a gain the fresh samples do not repeat; more samples (--replicates, --fresh) or "
            f"refit steps (--budget) would tell")
    return top["effect"], False, [], (f"{screened(top)}; screening only, not confirmed by a refit (--budget 0, or its "
                                  f"refit runs failed)")


def refit_summary(d, scr: Screening, name: str, strength: float, params, step_no: int, planned,
                  label: str | None = None,
                  strength_interval: tuple[float, float, bool, bool] | None = None) -> dict[str, Any]:
    """The refit of model ``name`` at ``params`` and ``strength``: its runs ``label`` (default: those of step
    ``step_no``) on the K and the H fresh samples against the lab, and the leave-one-load-out prediction.
    ``strength_interval``: the search's profiled interval of a searched strength and whether each end reaches the
    effect's range's end (None: not searched; search.profile_interval)."""
    lay = scr.data.lay
    data = collect(d, planned, lay)
    label = label or f"refit:{name}:{step_no}"
    Y, F = data.values.get(label), data.fresh_values.get(label)
    if name == "base":
        lolo = st.leave_one_load_out(data.values[scr.center], None, 1.0, scr.J, lay, 0, 0)
    else:
        c: Candidate = candidate(name)
        Ye = data.values.get(f"probe:{name}")
        lolo = st.leave_one_load_out(data.values[scr.center], Ye, c.probe, scr.J, lay, c.low, c.high,
                                     fixed=1.0 if c.kind == "switch" else None)
    tau = lay.rows(st.TAU) & np.isfinite(lolo)
    return {
        "model": name, "strength": strength, "step": step_no, "label": label,
        "strength_interval": None if strength_interval is None else [float(v) for v in strength_interval[:2]],
        # whether each end of the searched strength's interval reaches the end of the effect's range
        "strength_interval_to_range_end": None if strength_interval is None else [bool(v) for v in strength_interval[2:]],
        "params": {str(k): v for k, v in params.items()},
        "in_sample": _fit_stats(Y, lay),
        # the fresh samples are too few to estimate their own scatter (H may be 1): the K samples' scatter
        "fresh": _fit_stats(F, lay, scatter_of=Y if Y is not None and np.isfinite(Y).any() else None),
        "leave_one_load_out": {"error_pct": [_num(v) for v in lolo],
                               "mean_abs_error_pct": float(np.mean(np.abs(lolo[tau]))) if tau.any() else None},
    }


__all__ = ["ALIKE_COSINE", "Screening", "answer", "rival_difference", "candidate_jacobian", "center_step", "collect", "detectability", "deviance_of", "fit_values", "layout", "near_twins", "next_point", "refit_point", "refit_strength", "secant_update",
           "refit_gains", "refit_summary", "screen", "sensitivities", "sim_features", "stepped_jacobian", "summarise"]
