"""Does searching eta buy anything on the paper's data? The main job with eta searched beside it with eta fixed.

The paper calibrates sigma_coh = tau_coh per moisture and finds eta_r = eta_tw = 0.05 "regardless of the moisture
content" (section 3); `studies/quick.yaml` searches both, and its runs land anywhere along a valley of sigma_coh and
eta (`benchmarks/main_job_repeats.txt`). This script sets exports of the main job with eta searched (``--searched``)
beside exports of the same study with ``eta`` given as a single number (``--fixed``), run for run: the i-th of each
list must share the search samples, the fresh samples and the optimiser seed (``backend.seed``, ``optimizer.seed``).

It prints, per run and moisture, the in-sample and out-of-sample errors and sigma_coh of both; then

* the out-of-sample difference fixed - searched, paired by moisture and run (the same fresh samples), mean +- se;
* the in-sample mean and worst moisture of each run;
* how reproducible sigma_coh is from one run (seed set) to the next: the mean |ln ratio| over the moistures
  between runs, for each mode (0: the same value; 0.69: a factor of 2);
* how smoothly sigma_coh follows the moisture: R^2 of the quadratic fit the paper uses (its Fig. 7), per run.

Run:  python benchmarks/fixed_eta.py --searched A.csv B.csv --fixed C.csv D.csv   (results: benchmarks/fixed_eta.txt)
``--name TEXT`` names the second variant in the output (default "fixed"): any other change to the study (a wider
range of eta, say) is compared the same way, paired on the same samples.
Each CSV is what `calib export STUDY.yaml -o TABLE.csv` wrote after `calib run` and `calib validate`.
"""

from __future__ import annotations

import argparse
import itertools
import math

import numpy as np
import pandas as pd

from benchstats import mean_se


def read(path: str) -> pd.DataFrame:
    t = pd.read_csv(path, comment="#").sort_values("moisture_pct").reset_index(drop=True)
    for col in ("objective", "oos_error_pct", "cohesion_normal_pa", "eta_roll"):
        if col not in t:
            raise SystemExit(f"{path}: no column {col}; give a table of `calib export -o` after `calib validate`")
    return t


def quadratic_r2(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of the least-squares quadratic y(x) (the paper's fit of the strengths against moisture)."""
    if len(x) < 4:
        return math.nan
    fit = np.polyval(np.polyfit(x, y, 2), x)
    ss = float(((y - y.mean()) ** 2).sum())
    return math.nan if ss == 0 else 1.0 - float(((y - fit) ** 2).sum()) / ss


def spread(tables: list[pd.DataFrame]) -> tuple[float, float] | None:
    """Mean |ln(sigma_coh of run a / of run b)| over moistures and pairs of runs, with its se (None: one run)."""
    if len(tables) < 2:
        return None
    logs = [np.abs(np.log(a["cohesion_normal_pa"].to_numpy(float) / b["cohesion_normal_pa"].to_numpy(float)))
            for a, b in itertools.combinations(tables, 2)]
    return mean_se(np.concatenate(logs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--searched", nargs="+", required=True, help="exports of the main job (eta searched)")
    ap.add_argument("--fixed", nargs="+", required=True, help="exports of the same runs with eta fixed, in the same order")
    ap.add_argument("--labels", nargs="*", help="one label per run (default: run 1, run 2, ...)")
    ap.add_argument("--name", default="fixed", help="what to call the variant given by --fixed in the output")
    args = ap.parse_args()
    if len(args.searched) != len(args.fixed):
        raise SystemExit("--searched and --fixed need as many tables each: run i of one pairs with run i of the other")
    labels = args.labels or [f"run {i + 1}" for i in range(len(args.searched))]
    if len(labels) != len(args.searched):
        raise SystemExit("--labels: one per run")
    searched = [read(p) for p in args.searched]
    fixed = [read(p) for p in args.fixed]
    for a, b, label in zip(searched, fixed, labels):
        if a["moisture_pct"].tolist() != b["moisture_pct"].tolist():
            raise SystemExit(f"{label}: the two tables have different moisture contents")
    name = args.name
    etas = sorted({float(v) for t in fixed for v in t["eta_roll"]})
    if len(etas) == 1:  # one value for every moisture and run: the variant fixes eta
        print(f"{name}: eta {', '.join(f'{e:g}' for e in etas)}; searched: eta searched in the study's range")
    print(f"per moisture: in sample / out of sample [%], sigma_coh [kPa] (eta) - searched | {name}")
    diffs = []
    for a, b, label in zip(searched, fixed, labels):
        print(f"\n{label}")
        for (_, ra), (_, rb) in zip(a.iterrows(), b.iterrows()):
            print(f"  {ra['moisture_pct']:5g} %   {ra['objective']:6.2f} / {ra['oos_error_pct']:5.2f}  "
                  f"{ra['cohesion_normal_pa'] / 1e3:6.1f} ({ra['eta_roll']:.3f})   |   {rb['objective']:6.2f} / "
                  f"{rb['oos_error_pct']:5.2f}  {rb['cohesion_normal_pa'] / 1e3:6.1f} ({rb['eta_roll']:.3f})")
            diffs.append(float(rb["oos_error_pct"] - ra["oos_error_pct"]))
        for variant, t in (("searched", a), (name, b)):
            x = t["moisture_pct"].to_numpy(float)
            print(f"  {variant:8s}: in-sample mean {t['objective'].mean():5.2f} %, worst {t['objective'].max():5.2f} %, "
                  f"out of sample mean {np.nanmean(t['oos_error_pct']):5.2f} %; sigma_coh against moisture, "
                  f"quadratic R^2 {quadratic_r2(x, t['cohesion_normal_pa'].to_numpy(float)):.2f}")
    m, se = mean_se(diffs)
    print(f"\nout of sample, {name} - searched, paired by moisture and run: {m:+.2f} +- {se:.2f} %-points "
          f"(mean +- se, n = {len(diffs)})")
    for variant, tables in (("searched", searched), (name, fixed)):
        ins = [t["objective"].mean() for t in tables]
        oos = [np.nanmean(t["oos_error_pct"]) for t in tables]
        s = spread(tables)
        s_text = "" if s is None else f"; sigma_coh from run to run: mean |ln ratio| {s[0]:.2f} +- {s[1]:.2f}"
        print(f"{variant:8s}: in-sample mean {np.mean(ins):5.2f} %, out of sample {np.mean(oos):5.2f} % "
              f"(mean over {len(tables)} runs){s_text}")


if __name__ == "__main__":
    main()
