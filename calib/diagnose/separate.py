"""Which further lab test would tell apart two effects that the lab's tests do not.

Where the answer names an effect "or" another (not told apart: their refits fit the lab alike), the user's
next step is a lab test where the two refitted models differ. The diagnosis runs both, each at its refitted
parameters and strength, at loads beyond the lab's (:data:`FACTORS`: half the lowest load, 1.5 and 2 times the
highest) on the same K diagnosis samples (common random numbers: their difference is measured far more
precisely than either), and for every moisture content and load reports

* the two mean tau and their difference, with the difference's standard error over the paired samples (a
  difference within 1.96 of it is marked: the K samples cannot tell it from noise);
* what n further lab tests there would buy: the expected X2 by which the true one of the two would then fit
  better than the other, ``d^2 / (v1 / n + lab_var + (se_a^2 + se_b^2) / 2 + var_par)``, where ``d`` is the
  difference, ``v1`` one sample's variance of tau there (the two models' pooled over the K samples: one lab
  test on a sample like the simulated ones scatters like one), ``lab_var`` the lab's own variance
  (``--lab-cv``, not reduced by repeats), ``se_a``, ``se_b`` the standard errors of the two means (the refits'
  gains' own yardstick), and ``var_par`` the variance of the difference that the two refits' parameters carry
  (below); for one test, and the fewest tests for 3.84 (1.96 sd) where any number would do.

The refitted parameters are estimates: the lab's noise that placed them moves both predictions at the new
test (a test far outside the lab's loads extrapolates, and its prediction is the less certain the less the
lab's loads pin the parameters). Each refit also runs with every searched parameter stepped
("separate-d:<model>:<parameter>") at its point, at the lab's loads and the new ones, on the K samples: J, the
sensitivities of every observable at the lab's loads, whitened by the two fits' common standard errors (their
yardstick, :func:`calib.diagnose.stats.common_se`; the points of one moisture taken as independent), and g, tau's
at the new load. Linearised, a whitened lab noise e (independent, unit variance) moves model x's prediction
there by ``u_x . e`` with ``u_x = pinv(J_x)^T g_x`` (least squares: a line fitted to three loads and
evaluated at a fourth has the textbook variance ``s^2 (1/n + (L - mean L)^2 / Sxx)``), and since both models
were fitted to the same lab on the same samples, the difference by ``(u_a - u_b) . e``:
``var_par = |u_a - u_b|^2`` (:func:`parameter_variance`). A shared strength is taken as known.

A refit may also sit off its model's best fit to the lab (one Gauss-Newton step from the re-tuned base model
need not reach it), and then it extrapolates from the wrong place, not only uncertainly. The same J and g
give each model's prediction after one more linear step towards its best fit, bounded to the searched range
(:func:`calib.diagnose.stats.linear_step` on the refit's residual at the lab's points, the pair's one
yardstick): ``tau + g . step`` (``tau_a_best_kpa``, ``tau_b_best_kpa``, ``difference_best_kpa``, and the X2 one
test buys with that difference, ``chi2_one_test_best``). They are reported beside the refits' own; the
proposal is made on the refits' own predictions.

The loads are a proposal, not a finding: a test outside the lab's range runs the model where it was not
calibrated. The answer's pair of effects is what the lab's tests cannot decide; which one a new test favours is
for the user to measure.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

#: the separating tests' loads: half the lab's lowest, 1.5 and 2 times its highest
FACTORS = ((0.5, "lowest"), (1.5, "highest"), (2.0, "highest"))
#: the expected X2 a further test must buy to tell the two apart (1.96 sd)
TELL_APART = 3.84


def candidate_loads(loads_kpa: Sequence[float]) -> list[float]:
    """The loads of the separating tests for a moisture content tested at ``loads_kpa`` (rounded to 0.01 kPa)."""
    lo, hi = min(loads_kpa), max(loads_kpa)
    return [round(f * (lo if end == "lowest" else hi), 2) for f, end in FACTORS]


def parameter_deviation(A: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``u = pinv(A)^T g``: how a fit's prediction answers the whitened lab noise at its points (``A``: the
    whitened sensitivities, points x parameters; ``g``: the prediction's sensitivities to the same parameters).
    A direction the points do not pin (a zero singular value) moves no fitted parameter and adds nothing."""
    A, g = np.asarray(A, float), np.asarray(g, float)
    if A.size == 0:
        return np.zeros(A.shape[0])
    return np.linalg.pinv(A, rcond=1e-10).T @ g


def parameter_variance(A_a: np.ndarray, g_a: np.ndarray, A_b: np.ndarray, g_b: np.ndarray) -> float:
    """The variance of two fitted models' difference at a new test from their parameters' uncertainty, both fitted
    to the same lab (the same whitened noise): ``|u_a - u_b|^2`` (:func:`parameter_deviation`; the module
    docstring)."""
    return float(np.sum((parameter_deviation(A_a, g_a) - parameter_deviation(A_b, g_b)) ** 2))


def separation(tau_a: np.ndarray, tau_b: np.ndarray, lab_var_kpa2: float = 0.0,
               parameter_var_kpa2: float = 0.0, best_shift_kpa: tuple[float, float] | None = None) -> dict[str, Any] | None:
    """The separation of two models at one moisture content and load from their tau on the same K samples
    (``tau_a``, ``tau_b``: one value per sample, NaN for a failed run), the variance of their difference from
    their parameters (``parameter_var_kpa2``) and how far one more linear step towards each model's best fit
    moves its prediction (``best_shift_kpa``: a's, b's; see the module docstring). None with fewer than 2 samples
    where both ran."""
    a, b = np.asarray(tau_a, float), np.asarray(tau_b, float)
    both = np.isfinite(a) & np.isfinite(b)
    k = int(both.sum())
    if k < 2:
        return None
    a, b = a[both], b[both]
    d = float(np.mean(a - b))
    d_se = float(np.std(a - b, ddof=1) / math.sqrt(k))
    var_a, var_b = float(np.var(a, ddof=1)), float(np.var(b, ddof=1))
    v1 = 0.5 * (var_a + var_b)
    pred = v1 / k  # the two means' variances, (se_a^2 + se_b^2) / 2
    par = max(float(parameter_var_kpa2), 0.0)

    def one_test(floor: float, diff: float = d) -> float:
        return diff * diff / (v1 + floor) if v1 + floor > 0 else math.inf

    room = d * d / TELL_APART - lab_var_kpa2 - pred - par  # what is left for the lab tests' own variance
    tests = None if room <= 0 else (1 if v1 <= 0 else max(1, math.ceil(v1 / room)))
    out = {"tau_a_kpa": float(np.mean(a)), "tau_b_kpa": float(np.mean(b)), "difference_kpa": d,
           "difference_se_kpa": d_se, "difference_beyond_noise": bool(abs(d) > 1.96 * d_se),
           "sample_sd_kpa": math.sqrt(v1), "parameter_sd_kpa": math.sqrt(par),
           "chi2_one_test": one_test(lab_var_kpa2 + pred + par),
           "chi2_one_test_parameters_exact": one_test(lab_var_kpa2 + pred), "tests_needed": tests, "samples": k}
    if best_shift_kpa is not None and all(math.isfinite(x) for x in best_shift_kpa):
        sa, sb = (float(x) for x in best_shift_kpa)
        db = d + sa - sb
        out.update({"tau_a_best_kpa": out["tau_a_kpa"] + sa, "tau_b_best_kpa": out["tau_b_kpa"] + sb,
                    "difference_best_kpa": db, "chi2_one_test_best": one_test(lab_var_kpa2 + pred + par, db)})
    return out


def best_fit_shift(g: np.ndarray, step: np.ndarray) -> float:
    """How far a model's prediction at a new test moves (``g``: its sensitivities there) with the step ``step`` of
    its parameters towards its best fit to the lab (:func:`calib.diagnose.stats.linear_step`)."""
    return float(np.dot(np.asarray(g, float), np.asarray(step, float)))


def best(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The most telling of ``rows`` (one pair's separations): a difference beyond noise first, then the most X2
    from one test."""
    ok = [r for r in rows if r.get("chi2_one_test") is not None]
    if not ok:
        return None
    return max(ok, key=lambda r: (r["difference_beyond_noise"], r["chi2_one_test"]))


def table(pairs: Sequence[tuple[str, str]], tau: Mapping[tuple[str, float, float], np.ndarray],
          loads: Mapping[float, Sequence[float]], lab_cv_pct: float = 0.0,
          parameter_var: Mapping[tuple[str, str, float, float], float] | None = None,
          best_shift: Mapping[tuple[str, str, float, float], tuple[float, float]] | None = None) -> list[dict[str, Any]]:
    """Per pair (named effect, its rival): every moisture content and separating load's :func:`separation`
    (``tau``: (model, moisture, load) -> tau on the K samples; ``parameter_var``: (model a, model b, moisture,
    load) -> :func:`parameter_variance`, 0 where absent; ``best_shift``: the same keys -> the two models'
    :func:`best_fit_shift`, none where absent), and the most telling of them."""
    out = []
    for a, b in pairs:
        rows = []
        for m, ls in loads.items():
            for load in ls:
                ta, tb = tau.get((a, m, load)), tau.get((b, m, load))
                if ta is None or tb is None:
                    continue
                both = np.concatenate([ta, tb])
                mean = float(np.nanmean(both)) if np.isfinite(both).any() else 0.0
                key = (a, b, m, load)
                s = separation(ta, tb, (lab_cv_pct / 100.0 * mean) ** 2, (parameter_var or {}).get(key, 0.0),
                               (best_shift or {}).get(key))
                if s is not None:
                    rows.append({"moisture_pct": float(m), "normal_stress_kpa": float(load), **s})
        out.append({"models": [a, b], "tests": rows, "best": best(rows)})
    return out


def lines(result: Mapping[str, Any]) -> list[str]:
    """The report's lines for the separating tests of ``result`` (diagnosis.json's ``separating_tests``)."""
    out = []
    for p in result.get("separating_tests") or []:
        a, b = p["models"]
        t = p.get("best")
        if t is None:
            out.append(f"separating test for {a} or {b}: none ran")
            continue
        need = ("no number of lab tests there tells them apart with these samples (run more --replicates)"
                if t["tests_needed"] is None else f"{t['tests_needed']} lab test(s) there for 1.96 sd")
        out.append(
            f"separating test for {a} or {b}: {t['moisture_pct']:g} % at {t['normal_stress_kpa']:g} kPa, where "
            f"{a} gives tau {t['tau_a_kpa']:.2f} kPa and {b} {t['tau_b_kpa']:.2f} (difference "
            f"{t['difference_kpa']:+.2f} +- {t['difference_se_kpa']:.2f} on the same samples"
            + ("" if t["difference_beyond_noise"] else ", within noise")
            + (f"; +- {t['parameter_sd_kpa']:.2f} from the two refits' parameters" if t.get("parameter_sd_kpa") is not None else "")
            + (f"; {t['difference_best_kpa']:+.2f} after one more step to each one's best fit"
               if t.get("difference_best_kpa") is not None else "")
            + f"); one lab test there buys X2 {t['chi2_one_test']:.1f}; {need}")
    return out


__all__ = ["FACTORS", "TELL_APART", "best", "best_fit_shift", "candidate_loads", "lines", "parameter_deviation", "parameter_variance",
           "separation", "table"]
