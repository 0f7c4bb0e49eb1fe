"""Speed and memory of the in-house DEM engine in the dense shearing phase.

Samples: the medium preset's deposited packing (seed 1: ~2 300 spheres,
30 x 30 x 15 mm) and that packing tiled 3 x 3 in the horizontal plane
(~20 000 spheres, 90 x 90 x 15 mm; the copies never overlap because the walls
kept every sphere at least its radius from the box sides). The packing is
deposited once and kept under a fixed name in the cache folder, so that every
code change is timed on the same spheres (a deposition of the medium box takes
minutes). Each case runs in a fresh process: a short warm-up run first
(compile time and the first neighbour build are excluded), then the timed run:
load the plate to 19.61 kPa, shear. Reported: particle-steps per second of the
shear phase (wall clock, and per CPU-second of the process), the process's CPU
share over the timed run (CPU time / wall time: 1.0 is one whole core, 2.0 two),
and its peak resident memory.

Cases: one thread with the spatial sort off and on (the engine's
``SORT_MIN_SPHERES`` forced to never / always; by default it sorts from 4 096
spheres), each through ``DemBackend.run`` in its own process; then, since the
machine's load changes by the minute, the same comparison interleaved in one
process (``Simulation`` copies stepping in turn), with a third copy on two
threads (the kernels' parallel twins). The machine's load average is printed
at the start and the end.

``--full``: the ``full`` preset's shear phase (60 x 60 x 30 mm box, quick
physics) on the medium packing tiled 2 x 2 x 2 (~18 000 spheres; the upper
layer stands on the lower one's highest sphere; spheres whose centres lie above
the box top are struck off), a few thousand shear steps, extrapolated to one run's shear
steps from ``calib/shear/procedure.py`` (loading: the steps this sample took,
capped).

Run:  python benchmarks/dem_speed.py [--steps-small 3000 --steps-large 1200] [--full [--full-threads]]
Writes benchmarks/dem_speed.txt (the results table; notes are added by hand).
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
PACKING = CACHE / "medium-seed1.json"  # fixed name: the same spheres whatever the engine's sources


def medium_packing():
    from calib.shear import Packing, ParticleMaterial, ShearTest
    from calib.fidelity import PRESETS

    base = ShearTest(ParticleMaterial(), 19.61, fidelity=PRESETS["medium"], seed=1)
    if PACKING.exists():
        return base, Packing.from_dict(json.loads(PACKING.read_text()))
    from calib.backends.dem import DemBackend

    pk = DemBackend(cache_dir=CACHE).deposit(base)
    PACKING.parent.mkdir(parents=True, exist_ok=True)
    PACKING.write_text(json.dumps(pk.to_dict()))
    return base, pk


def tiled(tiles: int, layers: int = 1):
    import numpy as np

    from calib.shear import BoxGeometry, Packing

    base, pk = medium_packing()
    box = base.box.scaled(base.fidelity.box_scale)
    top = float((pk.positions_mm[:, 2] + pk.radii_mm).max())
    shifts = [np.array([ix * box.length_mm, iy * box.width_mm, iz * top]) for ix in range(tiles) for iy in range(tiles)
              for iz in range(layers)]
    pos = np.vstack([pk.positions_mm + s for s in shifts])
    rad = np.tile(pk.radii_mm, len(shifts))
    big = BoxGeometry(box.length_mm * tiles, box.width_mm * tiles, box.lower_height_mm * layers, box.upper_height_mm * layers)
    keep = pos[:, 2] <= big.height_mm  # struck off at the box top, as a deposition is
    return base, Packing(pos[keep], rad[keep], {}), big


def _sort(on: bool) -> None:
    from calib.backends.dem import engine

    engine.SORT_MIN_SPHERES = 0 if on else 10**12


#: shear samples of a timed run, each one Simulation.step call timed on its own; run_shear reads the
#: positions after each, which puts a sorted simulation back into the caller's order (~36 ms at 20 000
#: spheres, ~11 steps): long samples, as in real runs (1 278 steps at the full preset), keep that small
SAMPLES = 3


def _timed_steps() -> list[tuple[int, float, float]]:
    """Record (steps, CPU s, wall s) of every Simulation.step call from now on."""
    from calib.backends.dem import engine

    calls: list[tuple[int, float, float]] = []
    step = engine.Simulation.step

    def timed(self, nsteps, quench=False):
        c, w = time.process_time(), time.perf_counter()
        step(self, nsteps, quench)
        calls.append((int(nsteps), time.process_time() - c, time.perf_counter() - w))

    engine.Simulation.step = timed
    return calls


def _shear_figures(n: int, calls: list[tuple[int, float, float]]) -> dict:
    """Throughput of the last SAMPLES calls (run_shear's shear samples): overall, per CPU-second, best sample."""
    shear = calls[-SAMPLES:]
    steps = sum(c[0] for c in shear)
    cpu = sum(c[1] for c in shear)
    wall = sum(c[2] for c in shear)
    return {"pstep_per_cpu_s": n * steps / max(cpu, 1e-9), "cpu_share": cpu / max(wall, 1e-9),
            "best_sample_per_cpu_s": max(n * c[0] / max(c[1], 1e-9) for c in shear)}


def child(tiles: int, steps: int, threads: int, sort: int, load_cap: int) -> dict:
    import dataclasses

    from calib.backends.dem import DemBackend
    from calib.backends.dem.shearbox import timestep

    _sort(bool(sort))
    base, packing, big = tiled(tiles)
    fid0 = dataclasses.replace(base.fidelity, box_scale=1.0)
    dt = timestep(base.replace(fidelity=fid0), packing.radii_mm * 1e-3)

    def test_for(n_steps: int):
        dist = n_steps * fid0.shear_speed_mm_s * dt
        # loading capped at max(20 chunks, load_cap) steps (calib/shear/procedure.py: deposit_max_steps / 2)
        fid = dataclasses.replace(fid0, shear_distance_mm=dist, sample_interval_mm=dist / SAMPLES, deposit_max_steps=2 * load_cap)
        return base.replace(box=big, fidelity=fid, packing=packing, threads=threads)

    backend = DemBackend()
    _, small, small_box = tiled(1)  # warm-up on the small sample, loading capped: compilation, caches
    warm = dataclasses.replace(test_for(50).fidelity, deposit_max_steps=1)
    backend.run(base.replace(box=small_box, fidelity=warm, packing=small, threads=threads))
    calls = _timed_steps()
    r = backend.run(test_for(steps))
    n = r.counts["spheres"]
    shear_steps = r.steps["shear"]
    wall = r.wall_s["shear"]
    return {
        "spheres": n, "threads": threads, "sort": bool(sort), "shear_steps": shear_steps, "shear_wall_s": wall,
        "pstep_per_s_wall": n * shear_steps / wall, **_shear_figures(n, calls),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "contacts": r.counts["contacts"], "load_steps": r.steps["load"],
    }


def child_full(shear_steps: int, load_cap: int, threads: int) -> dict:
    import dataclasses

    from calib.backends.dem import DemBackend
    from calib.backends.dem.shearbox import timestep
    from calib.fidelity import PRESETS
    from calib.shear import BoxGeometry
    from calib.shear import procedure as proc

    full = PRESETS["full"]
    base, packing, _ = tiled(2, layers=2)
    box = BoxGeometry()  # the paper's 60 x 60 x 30 mm box, the full preset's (box_scale 1)
    probe = base.replace(box=box, fidelity=full, packing=packing, threads=threads)
    dt = timestep(probe, packing.radii_mm * 1e-3)
    v = full.shear_speed_mm_s * 1e-3
    per_sample = proc.steps_per_sample(full.sample_interval_mm, v, dt)
    run_shear_steps = proc.sample_count(full.shear_distance_mm, full.sample_interval_mm) * per_sample
    samples = max(1, round(shear_steps / per_sample))
    # loading is capped at max(20 chunks, deposit_max_steps / 2) steps (calib/shear/procedure.py)
    fid = dataclasses.replace(full, shear_distance_mm=samples * full.sample_interval_mm, deposit_max_steps=2 * load_cap)
    backend = DemBackend()
    _, small, small_box = tiled(1)  # warm-up on the small sample, loading capped: compilation, caches
    warm = dataclasses.replace(fid, shear_distance_mm=full.sample_interval_mm / per_sample * 20,
                               sample_interval_mm=full.sample_interval_mm / per_sample * 10, deposit_max_steps=1)
    backend.run(probe.replace(box=small_box, fidelity=dataclasses.replace(warm, box_scale=1.0), packing=small))
    calls = _timed_steps()
    r = backend.run(probe.replace(fidelity=fid))
    n = r.counts["spheres"]
    cpu = sum(c[1] for c in calls[-samples:])
    s_shear = r.wall_s["shear"] / max(r.steps["shear"], 1)
    s_load = r.wall_s["load"] / max(r.steps["load"], 1)
    return {
        "spheres": n, "threads": threads, "dt_s": dt, "shear_steps": r.steps["shear"], "shear_wall_s": r.wall_s["shear"],
        "load_steps": r.steps["load"], "load_wall_s": r.wall_s["load"], "load_converged": r.diagnostics["load_converged"],
        "pstep_per_s_wall": n * r.steps["shear"] / r.wall_s["shear"], "cpu_share": cpu / max(r.wall_s["shear"], 1e-9),
        "run_shear_steps": run_shear_steps, "per_sample": per_sample,
        "shear_s_per_run": s_shear * run_shear_steps, "load_s_per_run": s_load * r.steps["load"],
        "shear_cpu_s_per_run": cpu / max(r.steps["shear"], 1) * run_shear_steps, "contacts": r.counts["contacts"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def child_ab(tiles: int, load_steps: int, chunk: int, rounds: int) -> dict:
    """Interleaved: three copies of the loaded sample (sort off, sort on, sort on + 2 threads) step in turn.

    One process, the copies taking turns chunk by chunk, so that the three see
    the same machine (its load changes by the minute); the medians per chunk of
    particle-steps per CPU-second and per wall-second are reported.
    """
    import dataclasses
    import statistics

    from calib.backends.dem import engine
    from calib.backends.dem import shearbox as SB
    from calib.shear import procedure as proc

    base, packing, big = tiled(tiles)
    fid = dataclasses.replace(base.fidelity, box_scale=1.0)
    test = base.replace(box=big, fidelity=fid, packing=packing)
    L, W, hl, hu = SB.geometry_m(test)
    pos, rad = packing.positions_mm * 1e-3, packing.radii_mm * 1e-3
    dt = SB.timestep(test, rad)
    v = fid.shear_speed_mm_s * 1e-3

    def loaded(sort: bool):
        walls = SB.build_walls(L, W, hl, hu, rim=proc.shear_rim_m(fid.shear_distance_mm, float(rad.max()), float(rad.mean())),
                               frame_top=None, extra=proc.top_extra_m(float(rad.mean())))
        sim = engine.Simulation(pos, rad, SB.make_params(test, dt), walls, test.particle.density_kg_m3, fid.mass_scale)
        sim.spatial_sort = sort
        sim.activate_touching()
        sim.goff[engine.G_PLATE, 2] = float((sim.pos[:, 2] + sim.rad).max())
        sim.servo[engine.S_ON] = 1.0
        sim.servo[engine.S_TARGET] = test.normal_stress_kpa * 1e3 * L * W
        sim.servo[engine.S_ALPHA] = proc.SERVO_ALPHA
        sim.servo[engine.S_VMAX] = proc.load_speed_cap(v)
        sim.servo[engine.S_KREF] = proc.wall_kn(float(rad.mean()), test.particle.young_pa, test.wall.young_pa)
        sim.rebuild()
        sim.step(load_steps)  # load the plate
        sim.servo[engine.S_VMAX] = proc.shear_speed_cap(v)
        sim.gvel[engine.G_LOWER, 0] = v  # and shear
        return sim

    cases = [("off", 1), ("on", 1), ("on", 2)]
    sims = []
    for sort, threads in cases:
        engine.set_threads(threads)
        sims.append(loaded(sort == "on"))
    cpu: list[list[float]] = [[] for _ in cases]
    wall: list[list[float]] = [[] for _ in cases]
    for _ in range(rounds):
        for k, (sort, threads) in enumerate(cases):
            engine.set_threads(threads)
            c, w = time.process_time(), time.perf_counter()
            sims[k].step(chunk)
            cpu[k].append(time.process_time() - c)
            wall[k].append(time.perf_counter() - w)
    engine.set_threads(1)
    n = sims[0].n
    return {"spheres": n, "chunk": chunk, "rounds": rounds, "load_steps": load_steps,
            "contacts": [s.contacts_pp() + int(s.wsum[1]) for s in sims],
            "cases": [{"sort": sort, "threads": threads,
                       "cpu_m": n * chunk / statistics.median(cpu[k]) / 1e6, "wall_m": n * chunk / statistics.median(wall[k]) / 1e6,
                       "share": sum(cpu[k]) / sum(wall[k])}
                      for k, (sort, threads) in enumerate(cases)]}


def run_child(args: list[str], threads: int) -> dict:
    env = dict(os.environ)
    env["NUMBA_NUM_THREADS"] = str(max(2, threads))
    env.setdefault("PYTHONPATH", str(ROOT))
    out = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True, text=True, cwd=str(ROOT))
    if out.returncode != 0:
        raise SystemExit(f"benchmark child {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def load_avg() -> str:
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps-small", type=int, default=3000)
    ap.add_argument("--steps-large", type=int, default=1200)
    ap.add_argument("--no-parallel", action="store_true", help="skip the 2-thread cases")
    ap.add_argument("--processes", action="store_true",
                    help="also run 2 threads as a case of its own process (the interleaved comparison always has it)")
    ap.add_argument("--ab-rounds", type=int, default=6, help="chunks per copy in the interleaved comparison")
    ap.add_argument("--full", action="store_true", help="also time the full preset's shear phase and extrapolate one run")
    ap.add_argument("--full-steps", type=int, default=3000, help="shear steps of the --full timing")
    ap.add_argument("--full-load-cap", type=int, default=5000, help="loading steps at most in the --full timing")
    ap.add_argument("--load-cap", type=int, default=4000, help="loading steps at most before the timed shear")
    ap.add_argument("--full-threads", action="store_true", help="also time the full preset on 2 threads")
    ap.add_argument("--child", nargs=5, type=int, metavar=("TILES", "STEPS", "THREADS", "SORT", "LOAD_CAP"))
    ap.add_argument("--child-full", nargs=3, type=int, metavar=("STEPS", "LOAD_CAP", "THREADS"))
    ap.add_argument("--child-ab", nargs=4, type=int, metavar=("TILES", "LOAD_STEPS", "CHUNK", "ROUNDS"))
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(*a.child)))
        return
    if a.child_full:
        print(json.dumps(child_full(*a.child_full)))
        return
    if a.child_ab:
        print(json.dumps(child_ab(*a.child_ab)))
        return
    medium_packing()  # deposit once (in this process) if it is not cached yet
    load_start = load_avg()
    t_start = time.perf_counter()
    print(f"load average at start (1/5/15 min): {load_start}", flush=True)
    rows = []
    for tiles, steps in ((1, a.steps_small), (3, a.steps_large)):
        cases = [(1, 0), (1, 1)] + ([(2, 1)] if a.processes and not a.no_parallel else [])
        for threads, sort in cases:
            rows.append(run_child(["--child", str(tiles), str(steps), str(threads), str(sort), str(a.load_cap)], threads))
            print(rows[-1], flush=True)
    ab = []
    for tiles, chunk in ((1, 1000), (3, 200)):
        ab.append(run_child(["--child-ab", str(tiles), str(a.load_cap), str(chunk), str(a.ab_rounds)], 2))
        print(ab[-1], flush=True)
    full = []
    if a.full:
        for threads in (1, 2) if a.full_threads and not a.no_parallel else (1,):
            full.append(run_child(["--child-full", str(a.full_steps), str(a.full_load_cap), str(threads)], threads))
            print(full[-1], flush=True)
    load_end = load_avg()
    lines = [
        "# benchmarks/dem_speed.py: dense shearing phase (medium preset's sample, tiled 3 x 3 for the large case), 19.61 kPa",
        f"# machine: {os.cpu_count()} cores shared with other users; load average (1/5/15 min) {load_start} at the start, "
        f"{load_end} at the end; {time.perf_counter() - t_start:.0f} s in all",
        "# target: >= 6e6 particle-steps/s on one core at ~19 000 spheres, < 2 GB at 21 000 spheres",
        f"# shear phase after at most {a.load_cap} loading steps, in {SAMPLES} samples; Mpstep/s CPU: per CPU-second of the "
        "process (all its threads); best sample: the least disturbed of them; CPU share: CPU time / wall time of the shear "
        "phase (1.0 = one whole core)",
        f"{'spheres':>7s} {'threads':>7s} {'sort':>5s} {'steps':>6s} {'wall s':>7s} {'Mpstep/s wall':>13s} {'Mpstep/s CPU':>12s} "
        f"{'best sample':>11s} {'CPU share':>9s} {'contacts':>8s} {'peak MB':>8s}",
    ]
    for r in rows:
        lines.append(f"{r['spheres']:7d} {r['threads']:7d} {'on' if r['sort'] else 'off':>5s} {r['shear_steps']:6d} "
                     f"{r['shear_wall_s']:7.2f} {r['pstep_per_s_wall'] / 1e6:13.2f} {r['pstep_per_cpu_s'] / 1e6:12.2f} "
                     f"{r['best_sample_per_cpu_s'] / 1e6:11.2f} {r['cpu_share']:9.2f} {r['contacts']:8d} {r['peak_rss_mb']:8.0f}")
    lines += [
        f"# interleaved (one process, three copies of the sample loaded {a.load_cap} steps, then sheared, stepping in turn "
        f"{a.ab_rounds} chunks each, so that all see the same machine): median Mpstep/s per CPU-second / per wall-second",
        f"{'spheres':>7s} {'chunk':>6s} " + " ".join(f"{'sort ' + c['sort'] + ', ' + str(c['threads']) + ' thr':>22s}"
                                                   for c in ab[0]["cases"]) + f" {'contacts':>8s}",
    ]
    for r in ab:
        lines.append(f"{r['spheres']:7d} {r['chunk']:6d} " + " ".join(
            f"{c['cpu_m']:6.2f} / {c['wall_m']:5.2f} ({c['share']:.2f})".rjust(22) for c in r["cases"]) + f" {r['contacts'][1]:8d}")
    lines.append("#   (CPU share in brackets: CPU time / wall time; 2.0 would be two whole cores)")
    for f in full:
        lines += [
            f"# full preset, {f['spheres']} spheres (medium sample tiled 2 x 2 x 2), {f['threads']} thread(s), dt {f['dt_s']:.3g} s: "
            f"{f['shear_steps']} shear steps in {f['shear_wall_s']:.1f} s ({f['pstep_per_s_wall'] / 1e6:.2f} M particle-steps/s, "
            f"CPU share {f['cpu_share']:.2f}); loading {f['load_steps']} steps in {f['load_wall_s']:.1f} s "
            f"({'converged' if f['load_converged'] else 'not converged: capped'})",
            f"#   extrapolated (not measured) to one run: {f['run_shear_steps']} shear steps "
            f"({f['per_sample']} per 0.1 mm sample) -> {f['shear_s_per_run'] / 60:.1f} min shearing + "
            f"{f['load_s_per_run'] / 60:.1f} min loading = {(f['shear_s_per_run'] + f['load_s_per_run']) / 60:.1f} min per run "
            f"at this run's CPU share" + (f"; the shearing at its CPU rate (a free core): {f['shear_cpu_s_per_run'] / 60:.1f} min"
                                          if f["threads"] == 1 else ""),
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    (HERE / "dem_speed.txt").write_text(text)


if __name__ == "__main__":
    main()
