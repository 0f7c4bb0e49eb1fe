"""How often does the reduced twin check of the tests come out the same on another draw of its samples?

The check in tests/test_diagnose_twins.py is one small twin (two of the paper's moisture contents, its three
loads, two lab tests per load as curves, calibrated at smoke fidelity with 6 trials, diagnosed with 3 samples,
1 fresh one and three candidates). The engine is compiled for the host's CPU, so another host gives it other
curves from the same seeds: another draw. This script makes that draw on purpose, on other seeds (the study's
backend.seed for its search, diagnosis and fresh samples; two lab seeds), for

* ``test``: the check's own twin (moments on unbonded contacts; sigma_coh 15 / 20 kPa, eta 0.06 / 0.10: the
  check's MOISTURES, PARAMS, LAB_SEEDS and EFFECTS, repeated here; keep them alike),
* ``high-eta``: the same effect at eta 0.13 / 0.14 (its signature grows with eta),
* ``null``: the check's null twin (no effect, its parameters),
* ``null-high-eta``: no effect, at eta 0.13 / 0.14,
* ``consolidation-3``: consolidation cohesion at c = 3 (the top of its range), the check's parameters,
* ``consolidation-3-alone``: the same twin with consolidation cohesion the only candidate, so that its refit
  (and with --search its searched strength) is always made,

and prints, per draw, what the diagnosis named, what it could not tell it apart from, and the screening's top.

Run:  python benchmarks/twin_check_draws.py [--variants test,high-eta] [--draws 0-7] [--workers 2]
      python benchmarks/twin_check_draws.py --report-only     (the table from benchmarks/twin_check_draws.json)
Each draw's store is kept under benchmarks/.cache/twin_check_draws/ (git-ignored); a rerun of a draw whose
diagnosis.json exists re-diagnoses it from its stored runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from calib.diagnose import Options, diagnose_study  # noqa: E402
from calib.diagnose.twins import PAPER_MOISTURES, calibrated_twin  # noqa: E402
from calib.executors import make_executor  # noqa: E402

#: the calibration's trials in the check (4 of them a Latin hypercube)
BUDGET = 6
MOISTURES = {m: PAPER_MOISTURES[m] for m in (11.2, 28.2)}
TEST = {11.2: {"cohesion_pa": 1.5e4, "eta": 0.06}, 28.2: {"cohesion_pa": 2.0e4, "eta": 0.10}}
HIGH_ETA = {11.2: {"cohesion_pa": 1.5e4, "eta": 0.13}, 28.2: {"cohesion_pa": 2.0e4, "eta": 0.14}}
SWITCHES = ("rolling_resistance_unbonded", "bond_reformation", "wall_friction")
#: variant -> (effect, strength, parameters, candidates)
VARIANTS = {
    "test": ("rolling_resistance_unbonded", 1.0, TEST, SWITCHES),
    "high-eta": ("rolling_resistance_unbonded", 1.0, HIGH_ETA, SWITCHES),
    "null": (None, 0.0, TEST, SWITCHES),
    "null-high-eta": (None, 0.0, HIGH_ETA, SWITCHES),
    "consolidation-3": ("consolidation_cohesion", 3.0, TEST, ("consolidation_cohesion", "bond_reformation", "wall_friction")),
    "consolidation-3-alone": ("consolidation_cohesion", 3.0, TEST, ("consolidation_cohesion",)),
}


#: the check's samples: lab tests per load, calibration samples per moisture, diagnosis samples, fresh samples
SAMPLES = (2, 1, 3, 1)


def draw(k: int, lab_samples: int = SAMPLES[0]) -> tuple[int, tuple[int, ...]]:
    """Draw k's study seed and lab seeds (draw 0 is the check's own: seed 0, lab 5 000 001-2). A draw's samples stay
    its own with up to 6 calibration samples, up to 6 diagnosis and fresh samples together and up to 10 lab tests."""
    return (0 if k == 0 else 6 * k + 1), tuple(5_000_001 + 10 * k + i for i in range(lab_samples))


def draw_folder(work: Path, variant: str, k: int, budget: int = BUDGET, samples: tuple[int, ...] = SAMPLES) -> Path:
    """Where draw ``k`` of ``variant`` (calibrated with ``budget`` trials, with ``samples``) keeps its store."""
    return work / (variant + ("" if budget == BUDGET else f"-budget{budget}")
                   + ("" if tuple(samples) == SAMPLES else "-samples" + "-".join(map(str, samples))) + f"-{k}")


@contextmanager
def diagnoser(study, res: dict, ex):
    """A Diagnoser of ``study`` with diagnosis ``res``'s effects and samples, running on ``ex`` (its store closed
    after)."""
    from calib.diagnose.runner import Diagnoser
    from calib.store import TrialStore

    o = res["options"]
    store = TrialStore(study.storage_url, create=False)
    try:
        d = Diagnoser(study, store, None, Options(effects=tuple(o["effects"]), replicates=o["replicates"],
                                                  fresh=o["fresh"]))
        d.executor = ex
        yield d
    finally:
        store.close()


def truth_fit(study, res: dict, effect: str | None, strength: float, params, ex) -> dict | None:
    """The twin's own model (``effect`` at ``strength``, the twin's ``params``) run on the diagnosis's K samples
    (one more set, "truth:<effect>", kept in the study's store), against every refit of diagnosis ``res``: each
    refit's X2 less the truth's, on their common yardstick, with that difference's standard deviation were the two
    equally close (calib.diagnose.analysis.rival_difference). Where a refit fits much worse than the truth, the
    data could have told it apart and the refit did not reach the truth's fit. None for a null twin."""
    from calib.diagnose import analysis
    from calib.diagnose.library import candidate

    if effect is None:
        return None
    with diagnoser(study, res, ex) as d:
        lay = analysis.layout(d, study.fidelity.shear_distance_mm)
        jobs = d.set_jobs(f"truth:{effect}", params, candidate(effect), strength)
        d.execute(jobs, "the truth")
        fit = analysis._fit_stats(analysis.collect(d, jobs, lay).values.get(f"truth:{effect}"), lay)
    if fit is None:
        return None
    vs = {}
    for f in res["refits"]:
        diff = analysis.rival_difference(fit, f["in_sample"], lay) if f.get("in_sample") else None
        if diff is not None:
            vs[f["model"]] = [round(diff[0], 2), round(diff[1], 2)]
    return {"tau_error_pct": fit["mean_error_pct"], "refit_minus_truth": vs}


def separating_check(study, res: dict, effect: str | None, strength: float, params, labs, ex) -> dict | None:
    """Where the answer says "or" with the true effect in the pair: the twin's own lab tests (its model at its
    parameters, on its lab seeds ``labs``) at every separating test the diagnosis proposed (runs "twin-lab:separate",
    kept in the study's store), and at each the X2 by which they favour the true effect over its rival there:
    (lab - rival)^2 - (lab - true)^2 over the variance the proposal assumed, a sample's variance over the lab tests
    plus over the K samples (calib.diagnose.separate). None where no such pair was proposed."""
    import numpy as np

    from calib.diagnose import stats as st
    from calib.diagnose.analysis import sim_features
    from calib.diagnose.library import candidate

    pairs = [p for p in res.get("separating_tests") or [] if effect in p["models"] and p["tests"]]
    if effect is None or not pairs:
        return None
    with diagnoser(study, res, ex) as d:
        cases = {c.moisture_pct: c for c in d.cases}
        where = sorted({(t["moisture_pct"], t["normal_stress_kpa"]) for p in pairs for t in p["tests"]})
        jobs = [d.job("twin-lab:separate", cases[m], seed, load, params[m], candidate(effect), strength)
                for m, load in where for seed in labs]
        d.execute(jobs, "the twin's lab at the separating tests")
        done = d.results(jobs)
    lab: dict = {}
    for i, j in enumerate(jobs):
        if i in done:
            lab.setdefault((j.case.moisture_pct, j.load_kpa), []).append(sim_features(study, done[i])[st.TAU])
    from calib.diagnose import separate

    out = []
    for p in pairs:
        true_first = p["models"][0] == effect
        # the test the proposal would make were the refits' parameters exact (before they carried their share)
        exact = separate.best([{**t, "chi2_one_test": t.get("chi2_one_test_parameters_exact", t["chi2_one_test"])}
                               for t in p["tests"]])
        # and the test it would make on the two models' predictions after a step to their best fits
        stepped = separate.best([{**t, "chi2_one_test": t["chi2_one_test_best"]} for t in p["tests"]
                                 if t.get("chi2_one_test_best") is not None])
        rows = []
        for t in p["tests"]:
            y = lab.get((t["moisture_pct"], t["normal_stress_kpa"]))
            if not y:
                continue
            var = t["sample_sd_kpa"] ** 2 * (1.0 / len(y) + 1.0 / t["samples"])
            tau_true, tau_rival = (t["tau_a_kpa"], t["tau_b_kpa"]) if true_first else (t["tau_b_kpa"], t["tau_a_kpa"])
            best_true, best_rival = ((t.get("tau_a_best_kpa"), t.get("tau_b_best_kpa")) if true_first
                                     else (t.get("tau_b_best_kpa"), t.get("tau_a_best_kpa")))
            y_mean = float(np.mean(y))
            at = (t["moisture_pct"], t["normal_stress_kpa"])
            rows.append({"moisture_pct": t["moisture_pct"], "normal_stress_kpa": t["normal_stress_kpa"],
                         "lab_tau_kpa": round(y_mean, 3), "lab_tests": len(y),
                         "expected_chi2": round((tau_true - tau_rival) ** 2 / var, 2) if var > 0 else None,
                         "favours_true_by": round(((y_mean - tau_rival) ** 2 - (y_mean - tau_true) ** 2) / var, 2)
                         if var > 0 else None,
                         "chi2_one_test": t["chi2_one_test"],
                         "chi2_one_test_parameters_exact": t.get("chi2_one_test_parameters_exact"),
                         "parameter_sd_kpa": t.get("parameter_sd_kpa"),
                         "proposed": at == (p["best"]["moisture_pct"], p["best"]["normal_stress_kpa"]) if p.get("best") else False,
                         "proposed_parameters_exact": exact is not None and at == (exact["moisture_pct"], exact["normal_stress_kpa"]),
                         # the two refits' predictions after one more linear step to their best fits
                         "sd_kpa": round(math.sqrt(var), 3) if var > 0 else None,
                         "tau_true_kpa": tau_true, "tau_rival_kpa": tau_rival,
                         "tau_true_best_kpa": best_true, "tau_rival_best_kpa": best_rival,
                         "chi2_one_test_best": t.get("chi2_one_test_best"),
                         "favours_true_by_best": round(((y_mean - best_rival) ** 2 - (y_mean - best_true) ** 2) / var, 2)
                         if var > 0 and best_true is not None else None,
                         "proposed_best": stepped is not None and at == (stepped["moisture_pct"], stepped["normal_stress_kpa"])})
        out.append({"rival": p["models"][1] if true_first else p["models"][0], "tests": rows})
    return {"pairs": out}


def run_draw(variant: str, k: int, ex, work: Path, budget: int = BUDGET, refit_budget: int = 1, search: int = 0,
             refit: str = "significant", samples: tuple[int, ...] = SAMPLES, truth: bool = False,
             shift: bool = False) -> dict:
    effect, strength, params, candidates = VARIANTS[variant]
    n_lab, n_cal, n_diag, n_fresh = samples
    seed, labs = draw(k, n_lab)
    folder = draw_folder(work, variant, k, budget, samples)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    study = calibrated_twin(folder, MOISTURES, params, effect, strength, labs, ex, seed=seed, budget=budget,
                            replicates=n_cal)
    res = diagnose_study(study, Options(effects=candidates, replicates=n_diag, fresh=n_fresh, budget=refit_budget,
                                        search=search, refit=refit, shift=shift),
                         folder / ("diagnosis" + ("" if refit_budget == 1 else f"-budget{refit_budget}")
                                   + ("" if search == 0 else f"-search{search}")
                                   + ("" if refit == "significant" else f"-refit-{refit}")
                                   + ("-shift" if shift else "")),
                         executor=ex, say=lambda m: None)
    a = res["answer"]
    true = {f["model"]: f for f in res["refits"]}.get(effect or "", {})
    extra = {"truth_fit": truth_fit(study, res, effect, strength, params, ex),
             "separating_check": separating_check(study, res, effect, strength, params, labs, ex)} if truth else {}
    return {"variant": variant, "draw": k, "budget": budget, "refit_budget": refit_budget, "search": search,
            "refit": refit, "samples": list(samples), "shift": shift, "seed": seed,
            "lab_seeds": list(labs), "effect": effect, "strength": strength, "named": a["effect"],
            "confirmed": a["confirmed"], "not_told_apart_from": a.get("not_told_apart_from", []),
            "gap_p": res["gap"]["p"], "top": res["ranking"][0]["effect"], "top_p": res["ranking"][0]["p"],
            "wall_s": round(time.monotonic() - t0), "calibrated": res["calibrated"],
            "true_refit": {"chi2_gain": true.get("chi2_gain"), "fresh_chi2_gain": true.get("fresh_chi2_gain"),
                           "params": true.get("params"), "strength": true.get("strength"),
                           "strength_interval": true.get("strength_interval"), "shifted": true.get("shifted"),
                           "strength_interval_to_range_end": true.get("strength_interval_to_range_end")} if true else None,
            **extra,
            "gains": {f["model"]: f.get("chi2_gain") for f in res["refits"] if f["model"] != "base"},
            "separating_tests": [{"models": p["models"], "best": p["best"]} for p in res.get("separating_tests") or []]}


def design(r: dict) -> tuple:
    """A row's design: variant, calibration trials, refit steps, search rounds, which candidates are refitted, and
    its samples (:data:`SAMPLES`), and whether the refits ran their shifted starts (--shift)."""
    return (r["variant"], r.get("budget", BUDGET), r.get("refit_budget", 1), r.get("search", 0),
            r.get("refit", "significant"), tuple(r.get("samples", SAMPLES)), bool(r.get("shift", False)))


def label(r: dict) -> str:
    v, budget, steps, rounds, refit, samples, shift = design(r)
    return (v + ("" if budget == BUDGET else f", {budget} trials") + ("" if steps == 1 else f", {steps} refit steps")
            + ("" if rounds == 0 else f", search {rounds}") + ("" if refit == "significant" else f", refit {refit}")
            + ("" if samples == SAMPLES else ", samples " + "/".join(map(str, samples))) + (", shift" if shift else ""))


def verdict(r: dict) -> str:
    """right / right, not told apart / wrong, not told apart from the truth / wrong / none."""
    alike = r.get("not_told_apart_from") or []
    if r["named"] is None:
        return "none"
    if r["named"] == r["effect"]:
        return "right, not told apart" if alike else "right"
    return "wrong, not told apart from the truth" if r["effect"] in alike else "wrong"


def calibrated_against_truth(r: dict) -> str:
    """sigma_coh calibrated / true at each moisture (the calibration with the effect withheld), or '-'."""
    cal = r.get("calibrated")
    if not cal:
        return "-"
    truth = VARIANTS[r["variant"]][2]
    return " ".join(f"{cal[str(m)]['cohesion_pa'] / p['cohesion_pa']:.1f}" for m, p in truth.items() if str(m) in cal)


def _g(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def report(rows: list[dict]) -> str:
    lines = [f"{'variant':36s} {'draw':>4s} {'seed':>4s} {'named':28s} {'not told apart from':28s} {'top of screening':28s} "
             f"{'p(top)':>8s} {'gap p':>8s} {'sigma_coh cal/true':>18s}  verdict"]
    for r in rows:
        lines.append(f"{label(r):36s} {r['draw']:4d} {r['seed']:4d} {str(r['named']):28s} "
                     f"{', '.join(r.get('not_told_apart_from') or []) or '-':28s} {r['top']:28s} {r['top_p']:8.2g} "
                     f"{r['gap_p']:8.2g} {calibrated_against_truth(r):>18s}  {verdict(r)}")
    lines.append("")
    for des in dict.fromkeys(design(r) for r in rows):
        same = [r for r in rows if design(r) == des]
        mine = [verdict(r) for r in same]
        counts = {k: mine.count(k) for k in dict.fromkeys(mine)}
        fails = sum(x != "none" for x in mine) if VARIANTS[des[0]][0] is None else sum(x == "wrong" for x in mine)
        lines.append(f"{label(same[0])}: {len(mine)} draws; " + ", ".join(f"{k} {n}" for k, n in counts.items())
                     + f"; the check's assertion fails on {fails} of {len(mine)}")
    def searched(r: dict) -> str:
        t = r["true_refit"]
        lo, hi = t["strength_interval"]
        ends = t.get("strength_interval_to_range_end")
        lo_m, hi_m = ("", "") if ends is None else ("<" if ends[0] else "", ">" if ends[1] else "")
        return (f"{t['strength']:.3g} [{lo_m}{lo:.3g}, {hi:.3g}{hi_m}] (true {r['strength']:.3g}); X2 gain over the base "
                f"model's refit {_g(t['chi2_gain'])} in sample, {_g(t['fresh_chi2_gain'])} fresh")

    def against_truth(r: dict) -> str:
        t = r["truth_fit"]
        return (", ".join(f"{m} {v[0]:+.1f} [{v[1]:.1f}]" for m, v in t["refit_minus_truth"].items())
                + f"; truth's tau error {t['tau_error_pct']:.1f} %")

    def separating(r: dict) -> str:
        out = []
        for p in r["separating_check"]["pairs"]:
            best = next((t for t in p["tests"] if t["proposed"]), None)
            right = sum(t["favours_true_by"] is not None and t["favours_true_by"] > 0 for t in p["tests"])
            out.append(f"against {p['rival']}: proposed " + ("-" if best is None else
                       f"{best['moisture_pct']:g} % at {best['normal_stress_kpa']:g} kPa, the twin's {best['lab_tests']} "
                       f"lab tests there favour the truth by X2 {best['favours_true_by']:+.1f} (expected "
                       f"{best['expected_chi2']:.1f})") + f"; over all {len(p['tests'])} separating tests the truth "
                       f"favoured at {right}")
        return "; ".join(out)

    for header, pick, line in (
            ("the true effect's refit, its strength searched (--search): fitted strength [its interval: the profile "
             "within 3.84 of its lowest; '<' or '>': the range's end] against the truth (rows without the marks are "
             "from before the profile: tried strengths within 3.84 of its X2)",
             lambda r: (r.get("true_refit") or {}).get("strength_interval") is not None, searched),
            ("the twin's own model at its own parameters on the diagnosis samples (--truth): each refit's X2 less the "
             "truth's, on their common yardstick [the difference's standard deviation were the two equally close]; "
             "tau error of the truth in sample", lambda r: bool(r.get("truth_fit")), against_truth),
            ("the separating test proposed where the answer says 'or' with the true effect in the pair (--truth): the "
             "twin's own lab tests there (its model at its parameters on its lab seeds), the X2 by which they favour "
             "the true effect over its rival (expected: the X2 the proposal expects were the true effect's mean right)",
             lambda r: bool(r.get("separating_check")), separating)):
        chosen = [r for r in rows if pick(r)]
        if chosen:
            lines += ["", header] + [f"  {label(r):28s} draw {r['draw']}: {line(r)}" for r in chosen]
    lines += criteria(rows)
    return "\n".join(lines) + "\n"


def criteria(rows: list[dict]) -> list[str]:
    """The separating tests' two criteria against the twin's own lab tests there (--truth, rows whose checks carry
    both): the test each proposes and how much its lab tests favour the truth (mean +- se over the draws), and over
    every separating test the rank correlation of each criterion with the X2 the lab tests favour the truth by
    (Spearman)."""
    from scipy.stats import spearmanr

    from benchstats import mean_se

    checked = [(r, p) for r in rows for p in (r.get("separating_check") or {}).get("pairs", [])
               if p["tests"] and all(t.get("chi2_one_test_parameters_exact") is not None for t in p["tests"])]
    if not checked:
        return []
    out = ["", "the separating tests' criterion with the refits' parameters' share of the variance (now) and without "
               "it (the parameters exact), against the twin's own lab tests there (--truth): the X2 by which the "
               "lab tests at the test each proposes favour the truth over its rival (mean +- se over the draws), "
               "and over every separating test of every draw Spearman's rank correlation of the criterion with it"]
    stepped = all(t.get("chi2_one_test_best") is not None for _, p in checked for t in p["tests"])
    kinds = [("chi2_one_test", "proposed", "with the parameters' share"),
             ("chi2_one_test_parameters_exact", "proposed_parameters_exact", "parameters exact")]
    if stepped:
        kinds.append(("chi2_one_test_best", "proposed_best", "after a step to best fits"))
    for key, flag, name in kinds:
        fav = np.array([t["favours_true_by"] for _, p in checked for t in p["tests"] if t.get(flag)], float)
        every = [(t[key], t["favours_true_by"]) for _, p in checked for t in p["tests"] if t["favours_true_by"] is not None]
        rho = spearmanr(*zip(*every)).statistic if len(every) > 2 else float("nan")
        m, se = mean_se(fav)
        out.append(f"  {name:28s}: proposed test favours the truth by {m:+.1f} +- {se:.1f} (n = {fav.size}; "
                   f"favours it at {int((fav > 0).sum())}); rank correlation over {len(every)} tests {rho:+.2f}")
    same = sum(next(t for t in p["tests"] if t["proposed"]) is next(t for t in p["tests"] if t["proposed_parameters_exact"])
               for _, p in checked)
    out.append(f"  the first two criteria propose the same test in {same} of {len(checked)} draws")
    if stepped:
        out += prediction_errors([p["tests"] for _, p in checked])
    return out


def prediction_errors(pairs: list[list[dict]]) -> list[str]:
    """How near the twin's own lab tests (their mean) the true effect's refit predicts tau at the separating
    tests (``pairs``: each draw's tests), as it is and after one more linear step to its best fit
    (calib.diagnose.separate), in sd of the difference (a lab mean's and the K samples' mean's variance, the
    proposal's): root mean square of each over the tests; per draw the mean of |before| - |after| (> 0: the step
    brings it nearer), as mean +- se over the draws (a draw's tests share its refits: they are not independent),
    and on how many draws it is nearer; and the lab's verdict on the two models both so stepped (per draw too)."""
    from benchstats import mean_se

    draws = [[t for t in tests if t.get("sd_kpa") and t.get("tau_true_best_kpa") is not None] for tests in pairs]
    draws = [ts for ts in draws if ts]
    if not draws:
        return []

    def err(t: dict, key: str) -> float:
        return (t["lab_tau_kpa"] - t[key]) / t["sd_kpa"]

    before = np.array([err(t, "tau_true_kpa") for ts in draws for t in ts])
    after = np.array([err(t, "tau_true_best_kpa") for ts in draws for t in ts])
    gain = np.array([np.mean([abs(err(t, "tau_true_kpa")) - abs(err(t, "tau_true_best_kpa")) for t in ts]) for ts in draws])
    m, se = mean_se(gain)
    (fm, fse), (bm, bse) = (mean_se(np.array([np.mean([t[k] for t in ts]) for ts in draws], float))
                            for k in ("favours_true_by", "favours_true_by_best"))
    return ["", f"the true effect's refit against the twin's lab at the {before.size} separating tests of {len(draws)} "
                f"draws, in sd of the difference: rms error {np.sqrt(np.mean(before ** 2)):.2f} as refitted, "
                f"{np.sqrt(np.mean(after ** 2)):.2f} after a step to its best fit (mean error {before.mean():+.2f} -> "
                f"{after.mean():+.2f}); per draw |error| smaller by {m:+.2f} +- {se:.2f} (n = {len(draws)}; nearer on "
                f"{int((gain > 0).sum())}); the lab favours the truth over its rival by {fm:+.1f} +- {fse:.1f} as "
                f"refitted, {bm:+.1f} +- {bse:.1f} with both stepped (a draw's mean over its tests; mean +- se over draws)"]


def draws(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(x) for x in text.split(",")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="test,null")
    ap.add_argument("--draws", default="0-2", help="draws to make: '0-7', or '3,4,5'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--budget", type=int, default=BUDGET, help="the calibration's trials (the check's: 6)")
    ap.add_argument("--refit-budget", type=int, default=1, help="the diagnosis's refit steps (--budget of calib diagnose; the check's: 1)")
    ap.add_argument("--search", type=int, default=0, help="the diagnosis's search rounds (--search of calib diagnose)")
    ap.add_argument("--refit", default="significant", choices=("significant", "all"),
                    help="which candidates the diagnosis refits (--refit of calib diagnose)")
    ap.add_argument("--lab-samples", type=int, default=SAMPLES[0], help="lab tests per load (the check's: 2)")
    ap.add_argument("--cal-samples", type=int, default=SAMPLES[1],
                    help="the calibration's samples per moisture (backend.replicates; the check's: 1)")
    ap.add_argument("--replicates", type=int, default=SAMPLES[2], help="the diagnosis's samples (the check's: 3)")
    ap.add_argument("--fresh", type=int, default=SAMPLES[3], help="the diagnosis's fresh samples (the check's: 1)")
    ap.add_argument("--truth", action="store_true",
                    help="also run the twin's own model at its own parameters on the diagnosis samples and compare "
                         "every refit with it (one more set a draw)")
    ap.add_argument("--shift", action="store_true",
                    help="the diagnosis also runs every refit's shifted starts (--shift of calib diagnose)")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--rediagnose", action="store_true",
                    help="diagnose every committed draw whose store is under benchmarks/.cache again from its stored "
                         "runs (after a change to the analysis), the others kept as they are; --variants and --draws "
                         "are ignored")
    args = ap.parse_args(argv)
    samples = (args.lab_samples, args.cal_samples, args.replicates, args.fresh)
    if samples[0] > 10 or samples[1] > 6 or samples[2] + samples[3] > 6 or min(samples) < 1 or samples[2] < 2:
        ap.error("samples: at most 10 lab tests, 6 calibration samples and 6 diagnosis and fresh samples together "
                 "(a draw's seeds stay its own), at least 1 of each and 2 diagnosis samples")
    out = HERE / "twin_check_draws.json"
    if args.report_only:
        rows = json.loads(out.read_text())
    else:
        work = HERE / ".cache" / "twin_check_draws"
        ex = make_executor("local", workers=args.workers)
        rows = []
        try:
            if args.rediagnose:
                for r in json.loads(out.read_text()) if out.exists() else []:
                    v, budget, steps, rounds, refit, samples, shift = design(r)
                    if (draw_folder(work, v, r["draw"], budget, samples) / "twin.db").exists():
                        rows.append(dict(run_draw(v, r["draw"], ex, work, budget, steps, rounds, refit, samples,
                                                  "truth_fit" in r, shift),
                                         wall_s=r["wall_s"]))  # the time of the live run that made its runs
                        print(json.dumps(rows[-1]), flush=True)
                    else:
                        print(f"kept as it was (no store): {label(r)} draw {r['draw']}", flush=True)
            else:
                for v in args.variants.split(","):
                    for k in draws(args.draws):
                        rows.append(run_draw(v, k, ex, work, args.budget, args.refit_budget, args.search, args.refit,
                                             samples, args.truth, args.shift))
                        print(json.dumps(rows[-1]), flush=True)
        finally:
            ex.close()
        # merged into the committed draws: a draw made again replaces its row
        made = {(design(r), r["draw"]) for r in rows}
        kept = [r for r in (json.loads(out.read_text()) if out.exists() else []) if (design(r), r["draw"]) not in made]
        order = list(VARIANTS)
        rows = sorted(kept + rows, key=lambda r: (order.index(r["variant"]), *design(r)[1:], r["draw"]))
        out.write_text(json.dumps(rows, indent=1) + "\n")
    text = report(rows)
    print(text, end="")
    if not args.report_only:
        # the by-hand notes (lines from "#") of the committed file are kept below the new report
        txt = HERE / "twin_check_draws.txt"
        notes = [ln for ln in (txt.read_text().splitlines() if txt.exists() else []) if ln.startswith("#")]
        txt.write_text(text + ("\n" + "\n".join(notes) + "\n" if notes else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
