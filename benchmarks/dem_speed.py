"""Speed and memory of the in-house DEM engine in the dense shearing phase.

Samples: the medium preset's deposited packing (~2 000 spheres, 30 x 30 x 15 mm)
and that packing tiled 3 x 3 in the horizontal plane (~18 000-20 000 spheres,
90 x 90 x 15 mm; the copies never overlap because the walls kept every sphere
at least its radius from the box sides). Each case runs in a fresh process:
a short warm-up run first (compile time and the first neighbour build are
excluded), then the timed run: load the plate to 19.61 kPa, shear. Reported:
particle-steps per second of the shear phase (wall clock and CPU time of the
process), and the process's peak resident memory.

"serial" is the default build (kernels in one thread); "parallel" is the
CALIB_DEM_PARALLEL=1 build with NUMBA_NUM_THREADS=2 (Numba's parallel loops,
same results: forces are gathered per particle in a fixed order).

Run:  python benchmarks/dem_speed.py [--steps-small 3000 --steps-large 800]
Writes benchmarks/dem_speed.txt.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
CACHE = Path(os.environ.get("CALIB_DEM_BENCH_CACHE", "/tmp/calib-dem-bench-cache"))


def packings(tiles: int):
    import numpy as np

    from calib.shear import BoxGeometry, Packing, ParticleMaterial, ShearTest
    from calib.backends.dem import DemBackend
    from calib.fidelity import PRESETS

    base = ShearTest(ParticleMaterial(), 19.61, fidelity=PRESETS["medium"], seed=1)
    pk = DemBackend(cache_dir=CACHE).deposit(base)
    box = base.box.scaled(base.fidelity.box_scale)
    pos = [pk.positions_mm + np.array([ix * box.length_mm, iy * box.width_mm, 0.0]) for ix in range(tiles) for iy in range(tiles)]
    packing = Packing(np.vstack(pos), np.tile(pk.radii_mm, tiles * tiles), {})
    big = BoxGeometry(box.length_mm * tiles, box.width_mm * tiles, box.lower_height_mm, box.upper_height_mm)
    return base, packing, big


def child(tiles: int, steps: int, threads: int) -> dict:
    import dataclasses

    from calib.backends.dem import DemBackend
    from calib.backends.dem.shearbox import timestep

    base, packing, big = packings(tiles)
    fid0 = dataclasses.replace(base.fidelity, box_scale=1.0)
    dt = timestep(base.replace(fidelity=fid0), packing.radii_mm * 1e-3)

    def test_for(n_steps: int):
        dist = n_steps * fid0.shear_speed_mm_s * dt
        fid = dataclasses.replace(fid0, shear_distance_mm=dist, sample_interval_mm=dist / 4)
        return base.replace(box=big, fidelity=fid, packing=packing, threads=threads)

    backend = DemBackend()
    backend.run(test_for(50))  # warm-up: compilation, caches
    c0 = time.process_time()
    r = backend.run(test_for(steps))
    cpu = time.process_time() - c0
    n = r.counts["spheres"]
    shear_steps = r.steps["shear"]
    wall = r.wall_s["shear"]
    cpu_share = cpu * wall / max(r.wall_s["total"], 1e-9)  # CPU of the shear phase, prorated
    return {
        "spheres": n, "threads": threads, "shear_steps": shear_steps, "shear_wall_s": wall,
        "pstep_per_s_wall": n * shear_steps / wall, "pstep_per_s_cpu": n * shear_steps / max(cpu_share, 1e-9),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "contacts": r.counts["contacts"], "load_steps": r.steps["load"],
    }


def run_child(tiles: int, steps: int, parallel: bool) -> dict:
    env = dict(os.environ)
    env["CALIB_DEM_PARALLEL"] = "1" if parallel else "0"
    env["NUMBA_NUM_THREADS"] = "2" if parallel else "1"
    out = subprocess.run([sys.executable, __file__, "--child", str(tiles), str(steps), "2" if parallel else "1"],
                         env=env, capture_output=True, text=True, cwd=str(ROOT), check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps-small", type=int, default=3000)
    ap.add_argument("--steps-large", type=int, default=800)
    ap.add_argument("--child", nargs=3, type=int, metavar=("TILES", "STEPS", "THREADS"))
    ap.add_argument("--no-parallel", action="store_true")
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(*a.child)))
        return
    rows = []
    for tiles, steps in ((1, a.steps_small), (3, a.steps_large)):
        for parallel in ((False,) if a.no_parallel else (False, True)):
            rows.append(dict(run_child(tiles, steps, parallel), build="parallel" if parallel else "serial"))
            print(rows[-1], flush=True)
    lines = [
        "# benchmarks/dem_speed.py: dense shearing phase (medium preset's sample, tiled 3 x 3 for the large case), 19.61 kPa",
        f"# machine: {os.cpu_count()} cores shared with other users; load average {os.getloadavg()[0]:.1f} at the end",
        "# target: >= 5e6 particle-steps/s per core, < 2 GB at 21 000 spheres",
        f"{'spheres':>7s} {'build':>8s} {'threads':>7s} {'steps':>6s} {'wall s':>7s} {'Mpstep/s wall':>13s} {'Mpstep/s CPU':>12s} {'peak MB':>8s}",
    ]
    for r in rows:
        lines.append(f"{r['spheres']:7d} {r['build']:>8s} {r['threads']:7d} {r['shear_steps']:6d} {r['shear_wall_s']:7.2f} "
                     f"{r['pstep_per_s_wall'] / 1e6:13.2f} {r['pstep_per_s_cpu'] / 1e6:12.2f} {r['peak_rss_mb']:8.0f}")
    text = "\n".join(lines) + "\n"
    print(text)
    (HERE / "dem_speed.txt").write_text(text)


if __name__ == "__main__":
    main()
