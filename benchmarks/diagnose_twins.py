"""Does `calib diagnose` name the effect that made the data? Twins whose effect is withheld.

Each twin is a "lab" data set made by the in-house engine (or by Yade, for
bond re-formation and wall friction) with one effect on at a known strength,
or with none (null twins):

* three of the paper's moisture contents (11.2, 18.7, 28.2 %: its densities,
  friction angles and time steps), base parameters drawn per twin and
  moisture from the range calibrated on the paper's data (sigma_coh
  log-uniform in 8-30 kPa, eta uniform in 0.04-0.12);
* per load three lab tests (--lab-samples), on samples whose seeds the
  diagnosis never uses (three of a pool of six from 5 000 000 on, a different
  choice per twin), given to the study as measured curves, one per test
  (lab.curves with a replicate column, with the lid's rise), so that tau_max
  is the mean of the tests' peaks (Eq. 2 on each) and the diagnosis compares
  the mean of the tests' shapes with the mean of the samples' shapes;
  --mean-curve gives the mean curve of the tests instead (the first design,
  whose shape is not the mean of the shapes: the reason it was replaced);
* then, as a user would: `calib run` calibrates the base model (the effect
  withheld; two replicate samples, 8 trials) and `calib diagnose`
  (the lab's mean of three tests scatters like the mean of three simulated
  samples: the diagnosis counts the repeats) screens the whole library, refits the top
  candidates (up to three) and names the one whose refit confirms it (X2
  lower than the base model's refit by more than 3.84), or none.

It prints one line per twin and the confusion table (true effect x named
effect), and the figures the issue asks for: top-1 correct, false alarms on
null twins, the median gap shrink and the fitted strength of the twins named
correctly (the shrink both of the tau error and of the X2 in excess of its
expectation, over every observable), and the screening's answer before the
refit confirms it. Runs and samples are kept in one store under benchmarks/.cache
(git-ignored), so a rerun only adds what is missing.

Run:  python benchmarks/diagnose_twins.py [--twins 20] [--fidelity smoke] [--workers 2] [--yade 2]
Writes benchmarks/diagnose_twins.txt and benchmarks/diagnose_twins.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from calib.calibrator import run_study  # noqa: E402
from calib.diagnose import Options, diagnose_study  # noqa: E402
from calib.diagnose.library import candidate  # noqa: E402
from calib.diagnose.twins import PAPER_MOISTURES, lab_curves, mean_curves, study_doc, write_curves  # noqa: E402
from calib.executors import make_executor  # noqa: E402
from calib.study import load_study  # noqa: E402

MOISTURES = PAPER_MOISTURES
LOADS = (11.96, 19.61, 29.42)
LAB_SEED = 5_000_000
#: effect -> true strength of its twins (switches: on)
TRUTH = {
    None: 0.0,
    "wall_friction": -20.0,
    "consolidation_cohesion": 1.0,
    "rolling_resistance_unbonded": 1.0,
    "packing_density": -25.0,
    "bond_reformation": 1.0,
}
ORDER = [None, "wall_friction", "consolidation_cohesion", "rolling_resistance_unbonded", "packing_density",
         "bond_reformation"]
#: twins made by Yade (the diagnosis runs on the in-house engine)
YADE_EFFECTS = ("bond_reformation", "wall_friction")


def twins(n: int, yade: int) -> list[dict]:
    out = []
    yade_left = {e: 0 for e in YADE_EFFECTS}
    for i in range(n):
        effect = ORDER[i % len(ORDER)]
        rng = np.random.default_rng([20261215, i])
        params = {m: {"cohesion_pa": float(math.exp(rng.uniform(math.log(8e3), math.log(3e4)))),
                      "eta": float(rng.uniform(0.04, 0.12))} for m in MOISTURES}
        out.append({"index": i, "effect": effect, "strength": TRUTH[effect], "params": params, "engine": "dem"})
    # the first twins of the Yade effects are made by Yade, up to ``yade`` in all
    for t in out:
        if sum(yade_left.values()) >= yade:
            break
        if t["effect"] in YADE_EFFECTS and yade_left[t["effect"]] < math.ceil(yade / len(YADE_EFFECTS)):
            t["engine"] = "yade"
            yade_left[t["effect"]] += 1
    return out


#: --own-samples: twin i's study seed (its search, diagnosis and fresh samples) and lab seeds are i's alone
OWN_SEED_STEP = 10_000


def lab_seeds(index: int, n: int, own: bool = False) -> list[int]:
    """The lab samples of twin ``index``: n of a pool of 2n seeds (5 000 000 on), a different choice per twin, so
    that twins share lab samples; with ``own``, n seeds of twin ``index`` alone."""
    if own:
        return [LAB_SEED + OWN_SEED_STEP * (index + 1) + j for j in range(n)]
    return [LAB_SEED + (index + j) % (2 * n) for j in range(n)]


def study_seed(index: int, own: bool = False) -> int:
    """The backend seed of twin ``index``'s study: 0 for every twin (they share their search, diagnosis and fresh
    samples: the committed table's design), or with ``own`` one per twin, whose samples no other twin uses (search
    seeds s, s+1; diagnosis and fresh samples s + 1 000 000..; below the lab seeds for fewer than 400 twins)."""
    return OWN_SEED_STEP * (index + 1) if own else 0


class StoredOnly:
    """An executor that runs nothing (--stored-only): a re-diagnosis of the stored runs with today's code, or
    with other options (--budget 1 on runs made with --budget 2), fails where a run is missing."""

    slots = 2

    def submit(self, key, *args, **kwargs):
        raise RuntimeError(f"--stored-only: '{key}' has no stored run")

    def close(self) -> None:
        pass


def twin_folder(work: Path, index: int, engine: str, mean_curve: bool = False, own_samples: bool = False) -> Path:
    """Where a twin's study files and lab curves live under the cache ``work`` (one folder per design: a twin
    with samples of its own, or given the mean curve, is a study of its own)."""
    own = "-own" if own_samples else ""
    return work / f"twin-{index:02d}-{engine}" / (("mean-curve" if mean_curve else "repeats") + own)


#: every twin's calibration: its trials and samples per moisture (calib run)
TWIN_STUDY = {"budget": 8, "replicates": 2}


def twin_doc(name: str, lab: dict, storage: str, args, seed: int) -> dict:
    """A twin's study file (twins.study_doc) at --fidelity with the twins' calibration (TWIN_STUDY)."""
    return study_doc(name, MOISTURES, lab, storage, fidelity=args.fidelity, seed=seed, **TWIN_STUDY)


def run_twin(twin: dict, args, ex, work: Path) -> dict:
    own = "-own" if args.own_samples else ""
    folder = twin_folder(work, twin["index"], twin["engine"], args.mean_curve, args.own_samples)
    folder.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{(work / 'twins.db').resolve()}"
    lab = f"lab{args.lab_samples}" + ("" if args.mean_curve else "x")  # x: the repeats' curves one by one
    name = f"twin-{twin['index']:02d}-{twin['engine']}-{lab}{own}"
    seed = study_seed(twin["index"], args.own_samples)
    doc = twin_doc(name, {"curves": "curves.csv"}, storage, args, seed)
    base_doc = twin_doc(name, {"points": [{"normal_stress_kpa": s, "tau_kpa": 10.0} for s in LOADS]}, storage, args, seed)
    (folder / "base.yaml").write_text(yaml.safe_dump(base_doc))
    base = load_study(folder / "base.yaml")
    if not (folder / "curves.csv").exists():
        tests = [lab_curves(base, twin["params"], twin["effect"], twin["strength"], seed, ex, engine=twin["engine"],
                            cache=work) for seed in lab_seeds(twin["index"], args.lab_samples, args.own_samples)]
        write_curves(folder / "curves.csv", mean_curves(tests) if args.mean_curve else tests)
    (folder / "twin.yaml").write_text(yaml.safe_dump(doc))
    study = load_study(folder / "twin.yaml")
    t0 = time.monotonic()
    run_study(study, executor=ex)
    t1 = time.monotonic()
    res = diagnose_study(study, options(args),
                         folder / (("diagnosis" if args.refit == "significant" else f"diagnosis-{args.refit}")
                                   + ("" if args.search == 0 else f"-search{args.search}")),
                         executor=ex, say=lambda m: None)
    t2 = time.monotonic()
    proposed = next((p["best"] for p in res.get("separating_tests") or [] if p.get("best")), None)
    asked = ask(twin, proposed, args, ex, work, folder, name, storage, seed) if args.ask else None
    fits = {f["model"]: f for f in res["refits"]}
    named = res["answer"]["effect"]
    row = {"index": twin["index"], "effect": twin["effect"], "true_strength": twin["strength"], "engine": twin["engine"],
           "named": named, "screened": res["answer"].get("screened"),
           "top": res["ranking"][0]["effect"], "top_p": res["ranking"][0]["p"],
           "gap_p": res["gap"]["p"], "calibrate_s": t1 - t0, "diagnose_s": t2 - t1,
           "separating_test": proposed,
           **({"asked": asked} if args.ask else {}),
           "ranking": [(r["effect"], r["score_stat"], r["p"], r["strength"], r["interval"]) for r in res["ranking"]],
           # every refitted model: its X2 gain over the base model's refit and its tau error in sample / fresh [%]
           "refits": [(f["model"], f.get("chi2_gain"), (f["in_sample"] or {}).get("mean_error_pct"),
                       (f["fresh"] or {}).get("mean_error_pct"), f.get("fresh_chi2_gain")) for f in res["refits"]],
           # where the base model stands against the twin's truth (the effect's signature depends on it)
           "params": {str(m): {"true": twin["params"][m], "calibrated": res["calibrated"][str(m)],
                               "retuned": res["retuned"]["params"][str(m)]} for m in MOISTURES}}
    if twin["effect"] is not None:
        # what the screening expected of the true effect at its true strength, against what it saw: the score's
        # mean would be (strength / probe) x (one probe's signature beyond re-tuning, in standard errors)
        r = next(r for r in res["ranking"] if r["effect"] == twin["effect"])
        probe = candidate(twin["effect"]).probe
        row["true_effect"] = {"p": r["p"], "score": r["score_stat"] ** 0.5, "strength": r["strength"],
                              "per_probe_se": r.get("per_probe_se"),
                              "expected_score": None if r.get("per_probe_se") is None
                              else abs(twin["strength"] / probe) * r["per_probe_se"],
                              "detectable_strength": r.get("detectable_strength"), "most_alike": r.get("most_alike")}
    if named is not None:
        r = next(r for r in res["ranking"] if r["effect"] == named)
        b, e = fits["base"], fits.get(named)
        # the fitted strength: the search's where it searched the strength (--search), else the screening's
        searched = e is not None and e.get("strength_interval") is not None
        row["strength"], row["interval"] = (e["strength"], e["strength_interval"]) if searched else (r["strength"], r["interval"])
        row["confirmed"] = res["answer"].get("confirmed")
        row["not_told_apart_from"] = res["answer"].get("not_told_apart_from")
        if e and e.get("common_chi2"):
            cc = e["common_chi2"]
            row["chi2_base"], row["chi2_effect"], row["points"] = cc["base"], cc["effect"], cc["points"]
            # the gap beyond noise: X2 in excess of its expectation (one per point), on one yardstick
            if cc["base"] > cc["points"]:
                row["excess_shrink"] = 1.0 - max(cc["effect"] - cc["points"], 0.0) / (cc["base"] - cc["points"])
        for where in ("in_sample", "fresh"):
            if e and b[where] and e[where] and b[where]["mean_error_pct"]:
                row[f"{where}_before_pct"] = b[where]["mean_error_pct"]
                row[f"{where}_after_pct"] = e[where]["mean_error_pct"]
                row[f"{where}_shrink"] = 1.0 - e[where]["mean_error_pct"] / b[where]["mean_error_pct"]
    return row


def options(args) -> Options:
    """The diagnosis's options of every twin (with the repeats' curves the diagnosis counts the lab's samples
    itself, one per repeat)."""
    return Options(replicates=args.replicates, fresh=args.fresh, budget=args.budget, refit=args.refit,
                   search=args.search, lab_samples=args.lab_samples if args.mean_curve else 0.0)


def ask(twin: dict, best: dict | None, args, ex, work: Path, folder: Path, name: str, storage: str,
        seed: int) -> dict | None:
    """--ask: what a user told "A or B" would do next. Where the answer proposes a separating test (``best``), the twin's lab
    makes it (its own model at its own parameters, on its own lab seeds: as many tests as at every other load,
    by the twin's engine), the test joins the twin's curves, and the twin is calibrated and diagnosed again with
    the same options (a study of its own, "<twin>-plus-<moisture>-<load>", in the same store). None where no
    test was proposed."""
    from separating_tests import add_test

    if best is None:
        return None
    m, load = best["moisture_pct"], best["normal_stress_kpa"]
    plus = f"-plus-{m:g}-{load:g}"
    new = folder.parent / (folder.name + plus)
    t0 = time.monotonic()
    add_test(folder, new, m, load, twin["params"], twin["effect"], twin["strength"],
             lab_seeds(twin["index"], args.lab_samples, args.own_samples), ex, seed, moistures=MOISTURES,
             engine=twin["engine"], cache=work, fidelity=args.fidelity, **TWIN_STUDY)
    (new / "twin.yaml").write_text(yaml.safe_dump(twin_doc(name + plus, {"curves": "curves.csv"}, storage, args, seed)))
    study = load_study(new / "twin.yaml")
    run_study(study, executor=ex)
    again = diagnose_study(study, options(args), new / "diagnosis", executor=ex, say=lambda s: None)
    a = again["answer"]
    return {"test": [m, load], "chi2_one_test": best["chi2_one_test"], "tests_needed": best["tests_needed"],
            "named": a["effect"], "not_told_apart_from": a.get("not_told_apart_from") or [],
            "gap_p": again["gap"]["p"], "wall_s": round(time.monotonic() - t0)}


def asked_lines(rows: list[dict]) -> list[str]:
    """--ask's figures: each twin whose answer proposed a separating test, named before and after the test was
    made, and top-1 over every twin with the asked twins' second answer."""
    have = [r for r in rows if "asked" in r]
    if not have:
        return []
    done = [r for r in have if r["asked"]]

    def answer(named, alike) -> str:
        return str(named) + (f" or {' or '.join(alike)}" if alike else "")

    out = ["", "--ask: where the answer proposed a separating test, the twin's lab made it, and the twin was calibrated "
               "and diagnosed again (true effect: before -> after)"]
    for r in done:
        a = r["asked"]
        out.append(f"  twin {r['index']:2d} {str(r['effect']):28s} {a['test'][0]:g} % at {a['test'][1]:g} kPa "
                   f"(X2 {a['chi2_one_test']:.2f} a test, {a['tests_needed'] or 'no number of'} tests for 1.96 sd): "
                   f"{answer(r['named'], r.get('not_told_apart_from') or [])} -> {answer(a['named'], a['not_told_apart_from'])}"
                   f" ({a['wall_s']} s)")
    final = [r["asked"]["named"] if r["asked"] else r["named"] for r in have]
    right = sum(f == r["effect"] for f, r in zip(final, have))
    out.append(f"top-1 correct with the asked twins' second answer: {right} of {len(have)} "
               f"(before: {sum(r['named'] == r['effect'] for r in have)}); a test proposed for {len(done)}")
    won = sum(r["named"] != r["effect"] and r["asked"]["named"] == r["effect"] for r in done)
    lost = sum(r["named"] == r["effect"] and r["asked"]["named"] != r["effect"] for r in done)
    out.append(f"  of the {len(done)} asked: the truth named first after the test where it was not before {won}, "
               f"no longer first {lost}, the same {len(done) - won - lost}")
    return out


def report(rows: list[dict], args, load: tuple[float, float]) -> str:
    labels = [str(e) for e in ORDER]
    named_labels = labels + sorted({str(r["named"]) for r in rows} - set(labels))
    lines = [f"benchmarks/diagnose_twins.py --twins {args.twins} --fidelity {args.fidelity} --yade {args.yade} "
             f"--replicates {args.replicates} --fresh {args.fresh} --lab-samples {args.lab_samples} --workers {args.workers}"
             + f" --budget {args.budget} --search {args.search} --refit {args.refit}" + (f" --only {' '.join(map(str, args.only))}" if args.only else "")
             + (" --stored-only" if args.stored_only else "")
             + (" --mean-curve" if args.mean_curve else "") + (" --own-samples" if args.own_samples else "")
             + (" --ask" if getattr(args, "ask", False) else ""),
             f"load average before/after: {load[0]:.2f} / {load[1]:.2f} on {os.cpu_count()} cores", ""]
    lines.append(f"{'twin':>4s} {'engine':6s} {'true effect':28s} {'named':28s} {'top of ranking':28s} {'p(top)':>8s} "
                 f"{'strength (true)':>18s} {'shrink in/fresh':>16s} {'time':>6s}")
    for r in rows:
        s = "" if r.get("strength") is None else f"{r['strength']:.3g} ({r['true_strength']:.3g})"
        sh = "" if r.get("in_sample_shrink") is None else f"{100 * r['in_sample_shrink']:.0f}/{100 * r.get('fresh_shrink', float('nan')):.0f} %"
        lines.append(f"{r['index']:4d} {r['engine']:6s} {str(r['effect']):28s} {str(r['named']):28s} {r['top']:28s} "
                     f"{r['top_p']:8.2g} {s:>18s} {sh:>16s} {r['calibrate_s'] + r['diagnose_s']:5.0f}s")
    lines += ["", "confusion (rows: true effect; columns: named effect; None: no effect named)"]
    lines.append(" " * 28 + " ".join(f"{c[:12]:>12s}" for c in named_labels))
    for t in labels:
        cells = [sum(str(r["effect"]) == t and str(r["named"]) == c for r in rows) for c in named_labels]
        lines.append(f"{t:28s}" + " ".join(f"{v:12d}" for v in cells))
    correct = [r for r in rows if r["named"] == r["effect"]]
    nulls = [r for r in rows if r["effect"] is None]
    named_ok = [r for r in correct if r["effect"] is not None]
    shrink = [r["in_sample_shrink"] for r in named_ok if r.get("in_sample_shrink") is not None]
    fresh = [r["fresh_shrink"] for r in named_ok if r.get("fresh_shrink") is not None]
    strength_ok = [abs(r["strength"] - r["true_strength"]) <= 0.5 * abs(r["true_strength"]) for r in named_ok
                   if r.get("strength") is not None]
    excess = [r["excess_shrink"] for r in named_ok if r.get("excess_shrink") is not None]
    x2 = [f"{r['chi2_base']:.0f} -> {r['chi2_effect']:.0f}" for r in named_ok if r.get("chi2_base") is not None]
    pts = sorted({r["points"] for r in named_ok if r.get("points")})
    n = len(rows)
    lines += ["",
              f"top-1 correct: {len(correct)} of {n} ({100 * len(correct) / max(n, 1):.0f} %; target >= 80 % over >= 20 twins)",
              f"false alarms on null twins: {sum(r['named'] is not None for r in nulls)} of {len(nulls)} (target <= 10 %)",
              f"twins named correctly (effect on): {len(named_ok)}; median gap shrink in sample "
              f"{100 * float(np.median(shrink)) if shrink else float('nan'):.0f} %, on fresh samples "
              f"{100 * float(np.median(fresh)) if fresh else float('nan'):.0f} % (target >= 60 %)",
              f"the same twins' X2 over every observable (one yardstick), base -> effect refit: {', '.join(x2) or '-'} "
              f"on {'/'.join(map(str, pts)) or '-'} points; median shrink of the excess over its expectation "
              f"(X2 - points) {100 * float(np.median(excess)) if excess else float('nan'):.0f} %",
              f"screening alone (before the refit confirms): top-1 correct {sum(r.get('screened') == r['effect'] for r in rows)} "
              f"of {n}, null twins with an effect screened {sum(r.get('screened') is not None for r in nulls)} of {len(nulls)}",
              f"fitted strength within +-50 % of the true one: {sum(strength_ok)} of {len(strength_ok)} "
              f"(switches: the fraction of the switch's signature, true 1)",
              not_told_apart(rows),
              "by engine: " + ", ".join(f"{e}: {sum(r['named'] == r['effect'] for r in rows if r['engine'] == e)} of "
                                        f"{sum(r['engine'] == e for r in rows)} correct" for e in ("dem", "yade"))]
    lines += asked_lines(rows)
    lines += expected_against_seen(rows)
    lines += calibration_against_truth(rows)
    return "\n".join(lines) + "\n"


def not_told_apart(rows: list[dict]) -> str:
    """How many named twins were named "this effect or those" (the refits of near twins confirm alike)."""
    have = [r for r in rows if r["named"] is not None and r.get("not_told_apart_from") is not None]
    if not have:
        return "not told apart from another confirmed effect: not recorded (rows from before the field)"
    alike = [r for r in have if r["not_told_apart_from"]]
    wrong = [r for r in alike if r["named"] != r["effect"] and r["effect"] in r["not_told_apart_from"]]
    which = ", ".join(f"twin {r['index']}: {r['named']} or {' or '.join(r['not_told_apart_from'])}" for r in alike)
    return (f"named, but not told apart from another confirmed effect: {len(alike)} of {len(have)} named twins"
            + (f" ({which})" if alike else "")
            + f"; of the wrongly named, the true effect among those not told apart: {len(wrong)}")


def calibration_against_truth(rows: list[dict]) -> list[str]:
    """Where `calib run` put the base model against each twin's truth, per true effect (mean over twins and
    moistures: the geometric mean of sigma_coh calibrated / true with the standard error of its log, the mean of
    eta calibrated - true), and how often the named effect is the true one where the twin's data show a gap
    beyond noise at the re-tuned base model (the diagnosis's overall test, p < 0.05) and where they do not."""
    rows = [r for r in rows if r.get("params")]
    if not rows:
        return []
    lines = ["", "the base calibration (the effect withheld) against the twin's truth, over twins x moistures: "
                 "sigma_coh calibrated / true (geometric mean, x/ exp(se of the log)), how many below 1, "
                 "eta calibrated - true (mean +- se)",
             f"{'true effect':28s} {'n':>3s} {'sigma_coh cal/true':>22s} {'below 1':>8s} {'eta cal - true':>16s}"]
    for label in [e for e in ORDER if any(r["effect"] == e for r in rows)]:
        fits = [v for r in rows if r["effect"] == label for v in r["params"].values()]
        lr = np.array([math.log(v["calibrated"]["cohesion_pa"] / v["true"]["cohesion_pa"]) for v in fits])
        de = np.array([v["calibrated"]["eta"] - v["true"]["eta"] for v in fits])
        n = len(fits)
        se_lr = float(lr.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
        se_de = float(de.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
        lines.append(f"{str(label):28s} {n:3d} {math.exp(lr.mean()):10.2f} x/ {math.exp(se_lr):<8.2f} {int((lr < 0).sum()):4d}/{n:<3d}"
                     f" {de.mean():+8.3f} +- {se_de:.3f}")
    with_effect = [r for r in rows if r["effect"] is not None and r.get("gap_p") is not None]
    gap = [r for r in with_effect if r["gap_p"] < 0.05]
    quiet = [r for r in with_effect if r["gap_p"] >= 0.05]
    nulls = [r for r in rows if r["effect"] is None and r.get("gap_p") is not None]
    lines.append(f"twins with an effect whose data show a gap beyond noise (p < 0.05): {len(gap)} of {len(with_effect)}, "
                 f"named right {sum(r['named'] == r['effect'] for r in gap)}; without one: {len(quiet)}, named right "
                 f"{sum(r['named'] == r['effect'] for r in quiet)}; null twins with a gap: "
                 f"{sum(r['gap_p'] < 0.05 for r in nulls)} of {len(nulls)}")
    return lines


def expected_against_seen(rows: list[dict]) -> list[str]:
    """What the screening expected of each twin's true effect against what it saw, and where the calibration put
    the base model against the twin's truth."""
    with_effect = [r for r in rows if r.get("true_effect")]
    if not with_effect:
        return []
    lines = ["", "the true effect as the screening saw it: expected score = (true strength / probe) x one probe's "
                 "signature beyond re-tuning [se] (the score's mean if the data were the re-tuned model plus the "
                 "effect), against the score seen; detectable: the smallest |strength| found with 80 % probability; "
                 "sigma_coh calibrated / true (per moisture)",
             f"{'twin':>4s} {'true effect':28s} {'named':28s} {'expected':>8s} {'seen':>6s} {'p':>8s} {'detectable':>10s} "
             f"{'(true)':>7s}  {'most alike (cosine)':36s} sigma_coh calibrated / true"]
    for r in with_effect:
        t = r["true_effect"]
        alike = t.get("most_alike") or {}
        ratio = " ".join(f"{v['calibrated']['cohesion_pa'] / v['true']['cohesion_pa']:.1f}" for v in r["params"].values()) \
            if r.get("params") else "-"
        lines.append(f"{r['index']:4d} {str(r['effect']):28s} {str(r['named']):28s} "
                     f"{t['expected_score'] if t.get('expected_score') is not None else float('nan'):8.1f} {t['score']:6.1f} "
                     f"{t['p']:8.2g} {t['detectable_strength'] if t.get('detectable_strength') is not None else float('nan'):10.3g} "
                     f"{abs(r['true_strength']):7.3g}  {str(alike.get('effect')) + ' (' + format(alike.get('cosine', float('nan')), '+.2f') + ')':36s} {ratio}")
    exp = np.array([r["true_effect"].get("expected_score") or np.nan for r in with_effect], float)
    seen = np.array([r["true_effect"]["score"] for r in with_effect], float)
    detectable = [r for r in with_effect if (r["true_effect"].get("detectable_strength") or np.inf) <= abs(r["true_strength"])]
    lines.append(f"median expected score {np.nanmedian(exp):.1f}, median seen {np.median(seen):.1f} (seen / expected: "
                 f"median {np.nanmedian(seen / exp):.2f}); true strength at or above the detectable one: "
                 f"{len(detectable)} of {len(with_effect)} twins, named right {sum(r['named'] == r['effect'] for r in detectable)} of them")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--twins", type=int, default=20)
    ap.add_argument("--fidelity", default="smoke")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--yade", type=int, default=2, help="twins made by Yade (bond re-formation, wall friction)")
    ap.add_argument("--replicates", type=int, default=4)
    ap.add_argument("--fresh", type=int, default=2, help="fresh samples for the refits' held-out check")
    ap.add_argument("--lab-samples", type=int, default=3, help="lab tests averaged per load (the lab's repeats)")
    ap.add_argument("--mean-curve", action="store_true",
                    help="give the study the mean curve of the lab tests per load (the first design) instead of each "
                         "test's curve (a replicate column)")
    ap.add_argument("--own-samples", action="store_true",
                    help="give each twin samples of its own (search, diagnosis, fresh and lab samples); by default "
                         "every twin uses the same search, diagnosis and fresh samples and lab tests from a pool of "
                         "2 x --lab-samples seeds, so the twins are not independent draws of the sample noise")
    ap.add_argument("--budget", type=int, default=Options().budget,
                    help="refit steps per refitted model (calib diagnose --budget)")
    ap.add_argument("--search", type=int, default=Options().search,
                    help="search rounds per refitted model (calib diagnose --search)")
    ap.add_argument("--refit", default=Options().refit, help="calib diagnose --refit: significant or all")
    ap.add_argument("--ask", action="store_true",
                    help="where the answer proposes a separating test, make it in the twin's lab and calibrate and "
                         "diagnose the twin again (what a user told 'A or B' would do next)")
    ap.add_argument("--only", type=int, nargs="*", help="run only these twin indices, in this order")
    ap.add_argument("--out", default=str(HERE / "diagnose_twins"))
    ap.add_argument("--report-only", action="store_true", help="print the report of the twins in OUT.json, run nothing")
    ap.add_argument("--stored-only", action="store_true",
                    help="diagnose again from the stored runs only (a twin that would need a new run fails)")
    ap.add_argument("--times-from", nargs="*", default=[], metavar="JSON",
                    help="earlier results of this script whose runs this run reuses: each twin's time column is the "
                         "longest of theirs and this run's (a re-diagnosis of stored runs takes seconds)")
    args = ap.parse_args()
    if args.only and not args.report_only and Path(args.out).resolve() == (HERE / "diagnose_twins").resolve():
        # a partial run would overwrite the committed table with some of its twins
        raise SystemExit("--only runs some twins: give --out a path of its own (e.g. --out /tmp/twins), "
                         "so that the committed benchmarks/diagnose_twins.json and .txt stay whole")
    if args.report_only:
        rows = json.loads(Path(args.out + ".json").read_text())
        text = report(rows, args, os.getloadavg()[:2])
        print(text)
        Path(args.out + ".txt").write_text(text)
        return
    work = HERE / ".cache" / f"twins-{args.fidelity}"
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()[0]
    ex = StoredOnly() if args.stored_only else make_executor("local", workers=args.workers)
    earlier = [r for f in args.times_from for r in json.loads(Path(f).read_text())]
    rows = []
    try:
        planned = twins(args.twins, args.yade)
        if args.only:
            planned = [t for i in args.only for t in planned if t["index"] == i]
        for twin in planned:
            t0 = time.monotonic()
            row = run_twin(twin, args, ex, work)
            for r in earlier:
                if r["index"] == row["index"] and r["calibrate_s"] + r["diagnose_s"] > row["calibrate_s"] + row["diagnose_s"]:
                    row["calibrate_s"], row["diagnose_s"] = r["calibrate_s"], r["diagnose_s"]
            rows.append(row)
            print(f"twin {row['index']:2d} ({row['engine']}): true {row['effect']}, named {row['named']} "
                  f"(top {row['top']}, p {row['top_p']:.2g}), {time.monotonic() - t0:.0f} s", flush=True)
            Path(args.out + ".json").write_text(json.dumps(rows, indent=1))
    finally:
        ex.close()
    text = report(rows, args, (load0, os.getloadavg()[0]))
    print(text)
    Path(args.out + ".txt").write_text(text)


if __name__ == "__main__":
    main()
