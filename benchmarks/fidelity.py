"""tau_max at each fidelity preset against the largest case affordable here.

For every preset (and the reference case) and every seed: deposit one sample
(steps 1-2, timed apart), run the shear test at one normal load on it, and
report spheres, steps, seconds per run, the inertial number and tau_max with
its seed-to-seed spread. The reference ("ref") is the quick box with the
paper's physics: real inertia (mass_scale 1), 1 mm/s, timestep factor 0.6;
a 60 x 60 x 30 mm paper run (about 21 000 spheres, 1.25 million steps) takes
hours here and is not affordable in a benchmark.

The material is the paper's at 18.7 % moisture with bonds (sigma_coh =
tau_coh = --cohesion-pa, eta_r = eta_tw = --eta): under the paper's contact
model the moments act on bonded contacts only, so a material without bonds
would not exercise eta at all. Each row also says where the curves peak:
the mean displacement at the peak, and how many runs peak on the last sample
(a preset whose curves still rise at the end of its shear distance measures
the end point, not the peak).

Run:  python benchmarks/fidelity.py [--seeds 6] [--load 19.61] [--jobs 2] [--presets smoke,quick,medium,ref]
Writes benchmarks/fidelity.txt and benchmarks/fidelity.json (beside this file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from calib.shear import ParticleMaterial, ShearTest  # noqa: E402
from calib.fidelity import PRESETS  # noqa: E402

REFERENCE = dataclasses.replace(PRESETS["quick"], name="ref", shear_speed_mm_s=1.0, mass_scale=1.0, timestep_factor=0.6)


def fidelity_of(name: str):
    return REFERENCE if name == "ref" else PRESETS[name]


def one(args: tuple[str, int, float, float, float]) -> dict:
    name, seed, load, cohesion_pa, eta = args
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem import DemBackend

    fid = fidelity_of(name)
    # the deposition does not depend on speed or mass scaling, but it does on the time-step
    # factor (ref: 0.6, quick: 0.5), so ref and quick stand on different samples of one seed
    material = ParticleMaterial(cohesion_normal_pa=cohesion_pa, cohesion_shear_pa=cohesion_pa, eta_roll=eta, eta_twist=eta)
    test = ShearTest(particle=material, normal_stress_kpa=load, fidelity=fid, seed=seed)
    backend = DemBackend()
    t0 = time.perf_counter()
    packing = backend.deposit(test)
    t_dep = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = backend.run(test.replace(packing=packing))
    t_run = time.perf_counter() - t0
    return {
        "preset": name, "seed": seed, "load_kpa": load, "spheres": r.counts["spheres"],
        "steps_shear": r.steps["shear"], "steps_load": r.steps["load"], "run_s": t_run, "deposit_s": t_dep,
        "deposit_steps": packing.meta["steps"], "deposit_unbalanced": packing.meta["unbalanced_force"],
        "coordination": packing.meta["coordination"], "inertial_number": r.diagnostics["inertial_number"],
        "tau_max_kpa": r.tau_max_kpa, "displacement_at_peak_mm": r.displacement_at_peak_mm,
        "peak_at_end": bool(r.displacement_at_peak_mm >= r.displacement_mm[-1] - 1e-9),
        "tau_end_kpa": float(r.shear_stress_kpa[-1]), "shear_distance_mm": fid.shear_distance_mm,
        "solid_fraction": packing.meta.get("solid_fraction"),
        "box_scale": fid.box_scale, "shear_speed_mm_s": fid.shear_speed_mm_s, "mass_scale": fid.mass_scale,
        "dt_s": r.diagnostics["dt_s"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--cohesion-pa", type=float, default=10e3)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--load", type=float, default=19.61)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--presets", default="smoke,quick,medium,ref")
    ap.add_argument("--out", default=str(HERE / "fidelity.txt"))
    a = ap.parse_args()
    names = a.presets.split(",")
    jobs = [(n, s, a.load, a.cohesion_pa, a.eta) for n in names for s in range(1, a.seeds + 1)]
    # warm the compile cache once before timing anything
    one(("smoke", 1, a.load, a.cohesion_pa, a.eta))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        rows = list(ex.map(one, jobs))
    total = time.perf_counter() - t0
    ref = [r["tau_max_kpa"] for r in rows if r["preset"] == "ref"]
    ref_mean = statistics.mean(ref) if ref else float("nan")
    lines = [
        f"# benchmarks/fidelity.py: tau_max per preset, sigma = {a.load} kPa, seeds 1..{a.seeds}, one process per run "
        f"({a.jobs} at a time on a shared 2-core machine; load average at start {os.getloadavg()[0]:.1f})",
        f"# material: the paper's at 18.7 % (rho 1393, phi' 41.6 deg), sigma_coh = tau_coh = {a.cohesion_pa:g} Pa, eta = {a.eta:g}; "
        f"the paper's contact model (moments on bonded contacts only)",
        "# ref = quick box with the paper's physics (mass_scale 1, 1 mm/s, timestep factor 0.6)",
        f"{'preset':8s} {'box':>5s} {'spheres':>7s} {'v mm/s':>6s} {'mass':>5s} {'I':>8s} {'shear steps':>11s} "
        f"{'s/run':>6s} {'deposit s':>9s} {'tau_max kPa (mean +- se, sd)':>34s} {'vs ref':>7s} {'d_peak mm':>9s} {'of':>4s} {'at end':>6s} {'end/peak':>8s}",
    ]
    for n in names:
        rs = [r for r in rows if r["preset"] == n]
        taus = [r["tau_max_kpa"] for r in rs]
        m = statistics.mean(taus)
        sd = statistics.stdev(taus) if len(taus) > 1 else float("nan")
        lines.append(
            f"{n:8s} {rs[0]['box_scale']:5.2f} {statistics.mean(r['spheres'] for r in rs):7.0f} {rs[0]['shear_speed_mm_s']:6.1f} "
            f"{rs[0]['mass_scale']:5.0f} {statistics.mean(r['inertial_number'] for r in rs):8.1e} "
            f"{statistics.mean(r['steps_shear'] for r in rs):11.0f} {statistics.mean(r['run_s'] for r in rs):6.1f} "
            f"{statistics.mean(r['deposit_s'] for r in rs):9.1f} {m:14.2f} +- {sd / len(taus) ** 0.5:5.2f} (sd {sd:5.2f}, {100 * sd / m:4.1f} %) "
            f"{(m / ref_mean - 1) * 100 if ref else float('nan'):+6.1f}% {statistics.mean(r['displacement_at_peak_mm'] for r in rs):9.2f} "
            f"{rs[0]['shear_distance_mm']:4.1f} {sum(r['peak_at_end'] for r in rs):3d}/{len(rs)} "
            f"{statistics.mean(r['tau_end_kpa'] / r['tau_max_kpa'] for r in rs):8.2f}"
        )
    lines.append("# per run: " + "; ".join(f"{r['preset']} s{r['seed']}: {r['tau_max_kpa']:.2f}" for r in rows))
    lines.append(f"# deposition: unbalanced force {min(r['deposit_unbalanced'] for r in rows):.1e}..{max(r['deposit_unbalanced'] for r in rows):.1e}, "
                 f"coordination {min(r['coordination'] for r in rows):.2f}..{max(r['coordination'] for r in rows):.2f}; total {total:.0f} s")
    text = "\n".join(lines) + "\n"
    print(text)
    Path(a.out).write_text(text)
    Path(a.out).with_suffix(".json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
