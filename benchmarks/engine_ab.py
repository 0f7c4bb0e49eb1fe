"""The in-house engine against an earlier commit of itself: the same work, side by side.

For each seed, a whole deposition (the study's fidelity, one moisture) and one
shear run per lab load at fixed parameters, done once by the engine of the
working tree and once by the engine of ``--baseline`` (a git revision), one
after the other in fresh processes, the order alternated from seed to seed so
that a drift of the machine falls on both alike. Per seed it prints the wall
time of the deposition and of the runs, their ratio (this tree / baseline),
whether the two gave the same packing and the same curves bit for bit, and the
load average at the start; then the ratios' mean +- standard error over the
seeds.

The baseline's ``calib`` package is taken with ``git archive`` into
``benchmarks/.cache/engine_ab/<rev>/`` under the name ``calib_base`` (imports
rewritten), so that both engines have their own compiled-code cache; each
process is warmed (one short deposition step and one run of the kernels) so
that no figure includes compilation.

Run:  python benchmarks/engine_ab.py --baseline 1391943 [--seeds 4 5 6 7] [--moisture 18.7] [--box-scale 0.5]
Prints its table; ``--out FILE`` also writes it there.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CACHE = HERE / ".cache" / "engine_ab"

CHILD = r"""
import hashlib, importlib, json, os, sys, time
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, sys.argv[1])
pkg, study_path, moisture, seed, cohesion, eta = sys.argv[2], sys.argv[3], float(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7])
box_scale = float(sys.argv[8])  # 0: the study's fidelity as it is
dem = importlib.import_module(pkg + ".backends.dem")
S = importlib.import_module(pkg + ".backends.dem.sample")
cal = importlib.import_module(pkg + ".calibrator")
st = importlib.import_module(pkg + ".study")
study = st.load_study(study_path)
case = study.moisture(moisture)
backend = dem.DemBackend()
# warm-up: compile (or load) every kernel on a throwaway smoke-box case before timing
import dataclasses
fid = importlib.import_module(pkg + ".fidelity")
smoke = dataclasses.replace(fid.PRESETS["smoke"], deposit_unbalanced=0.3)
warm = cal.deposit_test(study, case, seed=10**9).replace(fidelity=smoke)
wp = S.deposit(warm)
wt = study.shear_test(case, case.points[0].normal_stress_kpa, {"cohesion_pa": cohesion, "eta": eta}, packing=wp, seed=10**9)
backend.run(wt.replace(fidelity=dataclasses.replace(smoke, shear_distance_mm=0.2)))
def scaled(test):
    return test if box_scale <= 0 else test.replace(fidelity=dataclasses.replace(test.fidelity, box_scale=box_scale))
t0 = time.perf_counter()
packing = S.deposit(scaled(cal.deposit_test(study, case, seed=seed)))
deposit_s = time.perf_counter() - t0
runs = []
for point in case.points:
    test = study.shear_test(case, point.normal_stress_kpa, {"cohesion_pa": cohesion, "eta": eta}, packing=packing, seed=seed)
    t0 = time.perf_counter()
    r = backend.run(scaled(test))
    runs.append({"run_s": time.perf_counter() - t0, "tau_max_kpa": r.tau_max_kpa,
                 "curve": hashlib.sha256(repr([list(map(float, r.displacement_mm)), list(map(float, r.shear_stress_kpa)),
                                                list(map(float, r.plate_z_mm))]).encode()).hexdigest()[:16]})
print(json.dumps({"deposit_s": deposit_s, "steps": packing.meta["steps"], "spheres": packing.count,
                  "packing": packing.digest(), "runs": runs}))
"""


def baseline_package(rev: str) -> Path:
    """The baseline's calib package as ``calib_base`` under the cache; returns the folder to put on sys.path."""
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()
    where = CACHE / sha[:12]
    pkg = where / "calib_base"
    if pkg.exists():
        return where
    tar = subprocess.run(["git", "archive", sha, "calib"], cwd=ROOT, check=True, capture_output=True).stdout
    tmp = CACHE / f"{sha[:12]}.{os.getpid()}.tmp"
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(tmp, filter="data")
    for path in (tmp / "calib").rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\bfrom calib\.", "from calib_base.", text)
        text = re.sub(r"\bimport calib\.", "import calib_base.", text)
        text = re.sub(r"\bfrom calib import\b", "from calib_base import", text)
        path.write_text(text)
    where.mkdir(parents=True, exist_ok=True)
    (tmp / "calib").rename(pkg)
    tmp.rmdir()
    return where


def one(path: Path, pkg: str, a: argparse.Namespace, seed: int) -> dict:
    load = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), pkg, str(a.study), str(a.moisture), str(seed),
                          str(a.cohesion_pa), str(a.eta), str(a.box_scale or 0.0)], cwd=ROOT, check=True, capture_output=True, text=True)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d["load"] = load
    return d


def mean_se(x) -> tuple[float, float]:
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git revision whose engine is the reference")
    ap.add_argument("--study", type=Path, default=ROOT / "studies" / "quick.yaml")
    ap.add_argument("--moisture", type=float, default=18.7)
    ap.add_argument("--seeds", type=int, nargs="+", default=[4, 5, 6, 7])
    ap.add_argument("--cohesion-pa", type=float, default=1.0e4)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--box-scale", type=float, help="replaces the fidelity's box_scale (default: the study's)")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    base = baseline_package(a.baseline)
    head = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    lines = [f"# benchmarks/engine_ab.py --baseline {a.baseline} --seeds {' '.join(map(str, a.seeds))} --moisture {a.moisture:g} "
             f"{'' if a.box_scale is None else f'--box-scale {a.box_scale:g} '}(study {a.study.name}, sigma_coh = tau_coh = {a.cohesion_pa:g} Pa, eta = {a.eta:g})",
             f"# this tree: {head}; baseline: {a.baseline}; {os.cpu_count()} cores, shared; one process at a time, one thread; "
             f"started {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
             f"{'seed':>4s} {'load':>5s} {'spheres':>7s} {'steps':>7s} {'deposit s base':>14s} {'this':>6s} {'ratio':>6s} "
             f"{'runs s base':>11s} {'this':>6s} {'ratio':>6s}  same packing, same curves"]
    print("\n".join(lines), flush=True)
    dep_ratio, run_ratio, identical = [], [], []
    for k, seed in enumerate(a.seeds):
        order = [("base", base, "calib_base"), ("this", ROOT, "calib")]
        if k % 2:
            order.reverse()
        res = {name: one(path, pkg, a, seed) for name, path, pkg in order}
        b, t = res["base"], res["this"]
        rb = sum(r["run_s"] for r in b["runs"])
        rt = sum(r["run_s"] for r in t["runs"])
        same_p = b["packing"] == t["packing"]
        same_c = [x["curve"] == y["curve"] for x, y in zip(b["runs"], t["runs"])]
        identical.append(same_p and all(same_c))
        dep_ratio.append(t["deposit_s"] / b["deposit_s"])
        run_ratio.append(rt / rb)
        line = (f"{seed:4d} {max(b['load'], t['load']):5.2f} {t['spheres']:7d} {t['steps']:7d} {b['deposit_s']:14.1f} {t['deposit_s']:6.1f} "
                f"{dep_ratio[-1]:6.3f} {rb:11.1f} {rt:6.1f} {run_ratio[-1]:6.3f}  {'yes' if same_p else 'NO'}, "
                f"{' '.join('yes' if s else 'NO' for s in same_c)}")
        lines.append(line)
        print(line, flush=True)
    md, sd = mean_se(dep_ratio)
    mr, sr = mean_se(run_ratio)
    tail = [f"deposition time, this / baseline: {md:.3f} +- {sd:.3f} (mean +- se over {len(a.seeds)} seeds)",
            f"shear runs' time ({len(b['runs'])} loads), this / baseline: {mr:.3f} +- {sr:.3f}",
            f"bit for bit the same packing and curves: {sum(identical)} of {len(identical)} seeds",
            f"load average at the end: {os.getloadavg()[0]:.2f}"]
    print("\n".join(tail))
    if a.out:
        a.out.write_text("\n".join(lines + tail) + "\n")


if __name__ == "__main__":
    main()
