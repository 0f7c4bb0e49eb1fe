"""Does the separating test that `calib diagnose` proposes tell the two effects apart once the lab has made it?

Where a diagnosis answers "effect A or B (not told apart)", it proposes a further lab test (a moisture content and
a load beyond the lab's, :mod:`calib.diagnose.separate`). This script takes the draws of
benchmarks/twin_check_draws.json whose answer was such a pair with the twin's true effect in it, makes the
proposed test in the twin's lab (the twin's own model at its own parameters on its own lab seeds, as many tests
as at every other load), adds it to the twin's curves, calibrates the twin again (the same trials, samples and
seeds, now with the extra load at that moisture), diagnoses it again with the same options and prints the
answer before and after.

Run:  python benchmarks/separating_tests.py [--variant test] [--samples 4,3,5,1] [--shift] [--draws 0-5]
      python benchmarks/separating_tests.py --report-only
Each extended twin's store is kept under benchmarks/.cache/twin_check_draws/<draw's folder>-plus-<m>-<load>/.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from benchstats import mean_se  # noqa: E402
from twin_check_draws import BUDGET, MOISTURES, VARIANTS, design, draw_folder, draws, verdict  # noqa: E402

from calib.diagnose import Options, diagnose_study  # noqa: E402
from calib.diagnose.twins import PAPER_LOADS_KPA, calibrated_twin, lab_curves, study_doc  # noqa: E402
from calib.executors import make_executor  # noqa: E402
from calib.study import study_from_dict  # noqa: E402


def add_test(folder: Path, new: Path, m: float, load: float, params, effect, strength, labs, ex, seed: int,
             moistures=MOISTURES, engine: str = "dem", cache: Path | None = None, **study) -> None:
    """``new``: ``folder``'s curves with one more test at moisture ``m`` and ``load``, one curve per lab seed (the
    twin's own model at its own parameters, made by ``engine``), as the replicates of the other tests; ``study``:
    the twin study's other settings (twins.study_doc: fidelity, ...; the twin check's budget by default)."""
    new.mkdir(parents=True, exist_ok=True)
    if (new / "curves.csv").exists():
        return
    study.setdefault("budget", BUDGET)
    base = study_from_dict(study_doc("twin", moistures, {"points": [{"normal_stress_kpa": v, "tau_kpa": 10.0} for v in (load, PAPER_LOADS_KPA[0])]},
                                     f"sqlite:///{new / 'lab.db'}", seed=seed, **study),
                           base_dir=new, source="base.yaml")  # every moisture, as the twin's lab (an effect may
    # depend on the mean moisture) and a second load (a study needs two); the test at ``m`` and ``load`` kept
    rows = (folder / "curves.csv").read_text().splitlines()
    header = rows[0].split(",")
    with (new / "curves.tmp").open("w", newline="") as fh:
        fh.write("\n".join(rows) + "\n")
        w = csv.writer(fh)
        for k, s in enumerate(labs, start=1):
            (c,) = [c for c in lab_curves(base, params, effect, strength, s, ex, engine=engine, cache=cache)
                    if c["moisture_pct"] == m and c["normal_stress_kpa"] == load]
            last = -1.0
            for h, tau, z in zip(c["h"], c["tau"], c["z"]):
                if h <= last:
                    continue
                last = h
                w.writerow([c["moisture_pct"], c["normal_stress_kpa"]] + ([k] if "replicate" in header else [])
                           + [f"{h:.6f}", f"{tau:.6f}", f"{z:.6f}"])
    (new / "curves.tmp").replace(new / "curves.csv")


def run(row: dict, ex, work: Path, control: str | None = None) -> dict | None:
    """The draw of ``row`` with the proposed test added, or with ``control``, the least telling of the separating
    tests instead (the lowest X2 expected of the twin's lab tests there, benchmarks/twin_check_draws --truth):
    as many lab tests more, where the proposal expects least of them; ``control`` "least": the least telling of
    all, "same": the least telling at the proposal's moisture (the proposal's moisture kept, only its load
    changed)."""
    v, budget, steps, rounds, refit, samples, shift = design(row)
    effect, strength, params, candidates = VARIANTS[v]
    pair = next((p for p in row.get("separating_tests") or [] if effect in p["models"] and p.get("best")), None)
    if pair is None:
        return None
    best = pair["best"]
    m, load = best["moisture_pct"], best["normal_stress_kpa"]
    if control:
        checked = (row.get("separating_check") or {}).get("pairs") or []
        others = [t for p in checked for t in p["tests"] if not t["proposed"] and t["expected_chi2"] is not None
                  and (control == "least" or t["moisture_pct"] == m)]
        if not others:
            return None
        least = min(others, key=lambda t: t["expected_chi2"])
        m, load = least["moisture_pct"], least["normal_stress_kpa"]
    folder = draw_folder(work, v, row["draw"], budget, tuple(samples))
    new = folder.parent / f"{folder.name}-plus-{m:g}-{load:g}"
    t0 = time.monotonic()
    add_test(folder, new, m, load, params, effect, strength, row["lab_seeds"], ex, row["seed"])
    n_lab, n_cal, n_diag, n_fresh = samples
    study = calibrated_twin(new, MOISTURES, params, effect, strength, row["lab_seeds"], ex, seed=row["seed"],
                            budget=budget, replicates=n_cal)
    res = diagnose_study(study, Options(effects=candidates, replicates=n_diag, fresh=n_fresh, budget=steps,
                                        search=rounds, refit=refit, shift=shift, separate=False),
                         new / "diagnosis", executor=ex, say=lambda s: None)
    a = res["answer"]
    after = {"named": a["effect"], "not_told_apart_from": a.get("not_told_apart_from", []), "effect": effect}
    gains = {f["model"]: f.get("chi2_gain") for f in res["refits"] if f["model"] != "base"}
    return {"variant": v, "draw": row["draw"], "samples": list(samples), "shift": shift, "control": control or False,
            # which criterion proposed the test: the parameters' share counted, or (rows from before it) exact
            "criterion": "parameters" if "parameter_sd_kpa" in best else "exact",
            "added": [m, load], "proposed": [best["moisture_pct"], best["normal_stress_kpa"]],
            "expected_chi2_one_test": None if control else best["chi2_one_test"],
            "tests_needed": None if control else best["tests_needed"],
            "before": {"named": row["named"], "not_told_apart_from": row.get("not_told_apart_from", []),
                       "verdict": verdict(row), "gains": row.get("gains")},
            "after": {**after, "verdict": verdict(after), "gains": gains, "gap_p": res["gap"]["p"]},
            "wall_s": round(time.monotonic() - t0)}


def control_kind(r: dict) -> str:
    """"proposed" (the test proposed with the refits' parameters' share counted), "proposed-exact" (by the
    criterion before it, the parameters exact), or the control's kind: "least" (rows from before the kinds say
    True), "same"."""
    c = r.get("control")
    if not c:
        return "proposed" if r.get("criterion") == "parameters" else "proposed-exact"
    return "least" if c is True else c


def rival(r: dict) -> str | None:
    """The true effect's rival in the answer before: the other one of "named or not told apart from"."""
    b = r["before"]
    return next((m for m in [b["named"], *b.get("not_told_apart_from", [])] if m and m != r["after"]["effect"]), None)


def lead(gains: dict, true: str, other: str | None) -> float | None:
    """The true effect's in-sample X2 gain (over the base model's refit) less its rival's."""
    a, b = (gains or {}).get(true), (gains or {}).get(other)
    return None if a is None or b is None else a - b


def gain_changes(rows: list[dict]) -> list[str]:
    """Per kind of test added: the change of the true effect's lead over its rival, after less before (mean +-
    se over the draws), and paired against the proposed test's on the same draws."""
    change: dict = {}
    for r in rows:
        true = r["after"]["effect"]
        before, after = lead(r["before"]["gains"], true, rival(r)), lead(r["after"]["gains"], true, rival(r))
        if before is not None and after is not None:
            change.setdefault(control_kind(r), {})[(r["variant"], tuple(r["samples"]), r["shift"], r["draw"])] = after - before

    def ms(v: list[float]) -> str:
        m, se = mean_se(v)
        return f"{m:+.1f} +- {se:.1f} (n = {len(v)})"

    out = [""]
    for kind, by in change.items():
        out.append(f"{kind:8s}: the true effect's lead over its rival (in-sample X2 gains), after less before: "
                   f"{ms(list(by.values()))}; by draw (s: --shift) "
                   + ", ".join(f"{k[3]}{'s' if k[2] else ''}: {v:+.1f}" for k, v in sorted(by.items())))
    for first in ("proposed", "proposed-exact"):
        prop = change.get(first, {})
        for kind, by in change.items():
            both = sorted(set(prop) & set(by))
            if not kind.startswith("proposed") and both:
                out.append(f"{first} less {kind} on the same draws: {ms([prop[k] - by[k] for k in both])}")
    return out


def report(rows: list[dict]) -> str:
    lines = [f"{'variant':8s} {'samples':8s} {'shift':5s} {'test':14s} {'draw':>4s}  {'test added':18s} {'X2 1 test':>9s} "
             f"{'needed':>6s}  {'before':38s} after"]
    for r in rows:
        g = r["after"]["gains"]
        x2 = "-" if r["expected_chi2_one_test"] is None else f"{r['expected_chi2_one_test']:.2f}"
        added = f"{r['added'][0]:g} % {r['added'][1]:g} kPa"
        lines.append(f"{r['variant']:8s} {'/'.join(map(str, r['samples'])):8s} {str(r['shift']):5s} "
                     f"{control_kind(r):14s} {r['draw']:4d}  {added:18s} {x2:>9s} "
                     f"{str(r['tests_needed'] if not r.get('control') else '-'):>6s}  {r['before']['verdict']:38s} {r['after']['verdict']} "
                     f"({', '.join(f'{k} {v:.1f}' for k, v in g.items() if v is not None)})")
    lines += gain_changes(rows)
    for kind in ("proposed", "proposed-exact", "least", "same"):
        moved: dict = {}
        for r in rows:
            if control_kind(r) == kind:
                key = (r["before"]["verdict"], r["after"]["verdict"])
                moved[key] = moved.get(key, 0) + 1
        if moved:
            lines += ["", f"{kind}: verdict before -> after (draws): "
                      + "; ".join(f"{a} -> {b}: {n}" for (a, b), n in moved.items())]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="test")
    ap.add_argument("--samples", default="4,3,5,1")
    ap.add_argument("--shift", action="store_true")
    ap.add_argument("--draws", default="0-5")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--control", nargs="?", const="least", choices=("least", "same"),
                    help="add the least telling separating test instead of the proposed one (as many lab tests); "
                         "'same': the least telling at the proposal's moisture")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    out = HERE / "separating_tests.json"
    if args.report_only:
        rows = json.loads(out.read_text())
    else:
        samples = [int(x) for x in args.samples.split(",")]
        want = set(draws(args.draws))
        source = [r for r in json.loads((HERE / "twin_check_draws.json").read_text())
                  if r["variant"] == args.variant and list(r.get("samples", ())) == samples
                  and bool(r.get("shift")) == args.shift and r["draw"] in want and "separating_tests" in r]
        work = HERE / ".cache" / "twin_check_draws"
        ex = make_executor("local", workers=args.workers)
        rows = []
        try:
            for r in source:
                res = run(r, ex, work, args.control)
                if res is not None:
                    rows.append(res)
                    print(json.dumps(res), flush=True)
        finally:
            ex.close()
        def key(r):
            return r["variant"], tuple(r["samples"]), r["shift"], control_kind(r), r["draw"]

        made = {key(r) for r in rows}
        kept = [r for r in (json.loads(out.read_text()) if out.exists() else []) if key(r) not in made]
        rows = sorted(kept + rows, key=key)
        out.write_text(json.dumps(rows, indent=1) + "\n")
    text = report(rows)
    print(text, end="")
    if not args.report_only:
        txt = HERE / "separating_tests.txt"
        notes = [ln for ln in (txt.read_text().splitlines() if txt.exists() else []) if ln.startswith("#")]
        txt.write_text(text + ("\n" + "\n".join(notes) + "\n" if notes else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
