"""The in-house engine against an earlier commit of itself, on the same packings: time and tau_max, paired.

``engine_ab.py`` compares whole depositions and runs, and asks for bit-for-bit
equal results; a change that alters rounding (fast-math flags, another order
of operations) gives other curves by chaos, and then the question is whether
tau_max moves *systematically*. This script answers it: every sample stored in
a study's SQLite store (``--store``: the main job's search and validation
samples, deposited once by whichever engine made them) is sheared by this
tree's engine and by ``--baseline``'s at the same moistures, loads and
parameters, the two engines in two processes at the same time (one core
each, so both see the same machine), the sides swapped from sample to
sample. Printed: per sample the run time of each engine and their ratio; then
the ratio's mean +- se over the samples, and tau_max this / baseline - 1 per
moisture x load and pooled (mean +- se over the sample x moisture x load
points, n given).

The baseline's ``calib`` package is taken by ``engine_ab.baseline_package``
(``git archive``, imports renamed ``calib_base``), so both have their own
compiled-code cache; each child runs one throwaway shear first so that no
figure includes compilation.

Run:  python benchmarks/engine_pair.py --baseline REV --store studies/quick.db [--study studies/quick.yaml]
          [--moistures 11.2 18.7 28.2] [--cohesion-pa 1e4] [--eta 0.12] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from benchstats import mean_se  # noqa: E402
from engine_ab import baseline_package  # noqa: E402

CHILD = r"""
import importlib, json, os, sys, time
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, sys.argv[1])
pkg, study_path, packing_path = sys.argv[2], sys.argv[3], sys.argv[4]
moistures = [float(m) for m in sys.argv[5].split(",")]
values = {"cohesion_pa": float(sys.argv[6]), "eta": float(sys.argv[7])}
dem = importlib.import_module(pkg + ".backends.dem")
st = importlib.import_module(pkg + ".study")
shear = importlib.import_module(pkg + ".shear")
study = st.load_study(study_path)
packing = shear.Packing.from_dict(json.load(open(packing_path)))
backend = dem.DemBackend()
case = study.moisture(moistures[0])
warm = study.shear_test(case, case.points[0].normal_stress_kpa, values, packing=packing, seed=0)
import dataclasses
backend.run(warm.replace(fidelity=dataclasses.replace(warm.fidelity, shear_distance_mm=0.1)))
runs = []
for m in moistures:
    case = study.moisture(m)
    for point in case.points:
        test = study.shear_test(case, point.normal_stress_kpa, values, packing=packing, seed=0)
        t0 = time.perf_counter()
        r = backend.run(test)
        runs.append({"moisture_pct": m, "normal_stress_kpa": point.normal_stress_kpa, "tau_max_kpa": r.tau_max_kpa,
                     "run_s": time.perf_counter() - t0})
print(json.dumps(runs))
"""


def packings(store: Path) -> list[dict]:
    """Every sample of the SQLite store, as Packing.to_dict() (read with this tree's store code)."""
    from calib.store import TrialStore

    with sqlite3.connect(f"file:{store}?mode=ro", uri=True) as c:
        keys = [k for (k,) in c.execute("select key from samples order by created_at, key")]
    with TrialStore(f"sqlite:///{store}", create=False) as s:
        return [s.load_sample(k).to_dict() for k in keys]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git revision whose engine is the reference")
    ap.add_argument("--store", type=Path, required=True, help="an SQLite store whose samples are sheared")
    ap.add_argument("--study", type=Path, default=ROOT / "studies" / "quick.yaml")
    ap.add_argument("--moistures", type=float, nargs="+", default=[11.2, 18.7, 28.2])
    ap.add_argument("--cohesion-pa", type=float, default=1.0e4)
    ap.add_argument("--eta", type=float, default=0.12)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    if not a.store.is_file():
        ap.error(f"--store {a.store}: no such file (give the SQLite file of a study that has deposited its samples)")
    base = baseline_package(a.baseline)
    head = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    samples = packings(a.store.resolve())
    moist = ",".join(f"{m:g}" for m in a.moistures)
    lines = [f"# benchmarks/engine_pair.py --baseline {a.baseline} --store {a.store.name} --moistures {' '.join(f'{m:g}' for m in a.moistures)} "
             f"(study {a.study.name}, sigma_coh = tau_coh = {a.cohesion_pa:g} Pa, eta = {a.eta:g})",
             f"# this tree: {head}; baseline: {a.baseline}; {len(samples)} samples; the two engines side by side, one process "
             f"and one thread each; started {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {os.getloadavg()[0]:.2f}",
             f"{'sample':>6s} {'spheres':>7s} {'runs s base':>11s} {'this':>6s} {'ratio':>6s} {'tau this/base - 1, mean over runs':>34s}"]
    print("\n".join(lines), flush=True)
    ratios, diffs = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for k, pk in enumerate(samples):
            path = Path(tmp) / f"p{k}.json"
            path.write_text(json.dumps(pk))
            sides = [("base", base, "calib_base"), ("this", ROOT, "calib")]
            if k % 2:
                sides.reverse()
            procs = {name: subprocess.Popen([sys.executable, "-c", CHILD, str(where), pkg, str(a.study), str(path), moist,
                                             str(a.cohesion_pa), str(a.eta)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
                     for name, where, pkg in sides}
            res = {}
            for name, p in procs.items():
                out, _ = p.communicate()
                if p.returncode != 0:
                    raise SystemExit(f"the {name} engine failed on sample {k} (exit {p.returncode})")
                res[name] = json.loads(out.strip().splitlines()[-1])
            b, t = res["base"], res["this"]
            rb, rt = sum(r["run_s"] for r in b), sum(r["run_s"] for r in t)
            ratios.append(rt / rb)
            d = []
            for x, y in zip(b, t):
                rel = 100.0 * (y["tau_max_kpa"] / x["tau_max_kpa"] - 1.0)
                diffs.setdefault((x["moisture_pct"], x["normal_stress_kpa"]), []).append(rel)
                d.append(rel)
            line = f"{k:6d} {len(pk['radii_mm']):7d} {rb:11.1f} {rt:6.1f} {ratios[-1]:6.3f} {np.mean(d):+33.2f} %"
            lines.append(line)
            print(line, flush=True)
    mr, sr = mean_se(ratios)
    pooled = [v for vs in diffs.values() for v in vs]
    mp, sp = mean_se(pooled)
    tail = [f"run time, this / baseline: {mr:.3f} +- {sr:.3f} (mean +- se over {len(ratios)} samples)",
            "tau_max, this / baseline - 1 [%], mean +- se over the samples:"]
    for (m, s), v in sorted(diffs.items()):
        mv, sv = mean_se(v)
        tail.append(f"  {m:5.1f} % {s:6.2f} kPa: {mv:+6.2f} +- {sv:4.2f}")
    tail.append(f"  pooled: {mp:+.2f} +- {sp:.2f} % (n = {len(pooled)} sample x moisture x load points)")
    tail.append(f"load average at the end: {os.getloadavg()[0]:.2f}")
    print("\n".join(tail))
    if a.out:
        a.out.write_text("\n".join(lines + tail) + "\n")


if __name__ == "__main__":
    main()
