"""The main job's headline figures are one draw: the same study run again, side by side with its figures' spread.

Each argument is the table `calib export STUDY.yaml -o TABLE.csv` wrote after `calib run` and `calib validate`
of one run of the main job (another machine, or other seeds: `backend.seed`, `optimizer.seed`), optionally
labelled as LABEL=TABLE.csv. Prints per run the in-sample error of each moisture (the calibrated trial's
objective on the search samples), its mean and worst moisture, the out-of-sample mean, the calibrated
parameters' range; then the mean +- standard error of those figures over the runs, which is what a target
such as "an in-sample mean <= 5 %" must be read against.

Run:  python benchmarks/main_job_repeats.py A=a.csv B=b.csv ...   (results: benchmarks/main_job_repeats.txt)
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from benchstats import mean_se


def summary(table: pd.DataFrame) -> dict:
    return {"in": table["objective"].to_numpy(float), "oos": table["oos_error_pct"].to_numpy(float),
            "cohesion_kpa": table["cohesion_normal_pa"].to_numpy(float) / 1e3, "eta": table["eta_roll"].to_numpy(float)}


def mean_se_text(x) -> str:
    mean, se = mean_se(x)
    return f"{mean:5.2f} +- {se:4.2f}"


def main(args: list[str]) -> None:
    if not args:
        raise SystemExit(__doc__)
    runs = []
    for a in args:
        label, _, path = a.rpartition("=")
        t = pd.read_csv(path, comment="#")
        runs.append((label or path, t))
    moistures = runs[0][1]["moisture_pct"].tolist()
    print("in sample (the calibrated trial's objective on the search samples) / out of sample [%] per moisture, "
          "and the calibrated sigma_coh [kPa], eta")
    print(f"{'run':28s} " + " ".join(f"{m:>13g}%" for m in moistures) + "   mean in  worst in  mean oos")
    rows = []
    for label, t in runs:
        s = summary(t)
        rows.append(s)
        print(f"{label:28s} " + " ".join(f"{a:6.2f} / {b:5.2f}" for a, b in zip(s["in"], s["oos"]))
              + f"   {s['in'].mean():7.2f}  {s['in'].max():8.2f}  {np.nanmean(s['oos']):8.2f}")
        print(f"{'':28s} " + " ".join(f"{c:6.1f} {e:6.3f}" for c, e in zip(s["cohesion_kpa"], s["eta"])))
    print(f"\nover the {len(rows)} runs (mean +- standard error):")
    print(f"  in-sample mean   {mean_se_text([r['in'].mean() for r in rows])} %")
    print(f"  worst moisture   {mean_se_text([r['in'].max() for r in rows])} %")
    print(f"  out-of-sample    {mean_se_text([np.nanmean(r['oos']) for r in rows])} %")
    print(f"  moistures over 10 % in sample: {sum(int((r['in'] > 10).sum()) for r in rows)} of "
          f"{sum(len(r['in']) for r in rows)}; out of sample: {sum(int((r['oos'] > 10).sum()) for r in rows)}")
    print(f"  eta: {min(r['eta'].min() for r in rows):.3f}-{max(r['eta'].max() for r in rows):.3f}; "
          f"sigma_coh {min(r['cohesion_kpa'].min() for r in rows):.1f}-{max(r['cohesion_kpa'].max() for r in rows):.1f} kPa")
    for i, m in enumerate(moistures):
        coh = ", ".join(f"{r['cohesion_kpa'][i]:.1f}" for r in rows)
        eta = ", ".join(f"{r['eta'][i]:.3f}" for r in rows)
        print(f"  {m:5g} %: in sample {mean_se_text([r['in'][i] for r in rows])}, out of sample "
              f"{mean_se_text([r['oos'][i] for r in rows])}, sigma_coh {coh} kPa, eta {eta}")


if __name__ == "__main__":
    main(sys.argv[1:])
