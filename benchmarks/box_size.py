"""The box-size ladder: tau_max at fixed parameters against the box scale, at the quick physics.

Everything is the quick preset's (mass scaling, shear speed, shear distance,
timestep factor, deposition target) except ``box_scale``, which runs from 0.25
to 1.0 (1.0 is the paper's 60 x 60 x 30 mm box). The material is the study's
(studies/quick.yaml) at one moisture (default 18.7 %, the material of
benchmarks/fidelity.py) with the fixed candidate of benchmarks/fidelity.py:
sigma_coh = tau_coh = 10 kPa, eta_r = eta_tw = 0.05. The tests are built the
way the calibrator builds them (Study.shear_test, calibrator.deposit_test for
the shared sample); only the fidelity and the seed are replaced.

For every scale and seed: deposit one sample (steps 1-2; its own per scale,
cached on disk by content so a rerun reuses it), then shear it at each lab
load (default the paper's 11.96 / 19.61 / 29.42 kPa). Per scale and load the
report gives the spheres, mean tau_max +- standard error over the seeds, the
seed-to-seed SD in %, the ratio to the largest scale measured (error
propagated from both standard errors), where the curves peak, and the wall
and CPU time of a deposition and of a shear run; per scale, the envelope
(friction angle, cohesion intercept) of the mean tau_max and the mean +- se of
the per-seed envelopes. It then says, per load, the first scale whose mean
lies within one combined standard error of the mean of every larger scale
measured: a statement about what these seeds resolve, not a proof that
tau_max is constant beyond it.

The work runs in order of cost (every seed of the smallest scale first) and
is written to box_size.json after each run; a rerun resumes from it. With
--deadline HH:MM (UTC) no sample is started that its measured (or, for a new
scale, extrapolated) deposition time would carry past the deadline; what is
skipped is reported as not run, with the estimate that ruled it out.

With --physics main the ladder runs at the main job's physics instead: the
fidelity of studies/quick.yaml (the quick preset with its deposition target,
mass scaling, shear time step and deposition time step overridden), again with
only ``box_scale`` changed; it writes box_size-main.* so that the two ladders
stay apart. --workers N runs N samples at a time, each in its own process (one
thread each); the report gives every run's own wall and CPU seconds.

Run:  nice -n 10 python benchmarks/box_size.py [--physics quick|main] [--scales 0.25,0.35,0.5,0.7,1.0]
          [--seeds 4] [--loads 11.96,19.61,29.42] [--moisture 18.7] [--workers 1] [--deadline 21:00] [--report-only]
Writes benchmarks/box_size.txt, box_size.json and box_size.png (beside this file; box_size-main.* with --physics main).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import signal
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for p in (str(ROOT), str(HERE)):
    if p not in sys.path:
        sys.path.insert(0, p)

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

from backend_parity import LOADS_KPA, Tee, summary

from calib.calibrator import deposit_test
from calib.envelope import fit_envelope
from calib.fidelity import resolve
from calib.shear.keys import load_key
from calib.study import load_study

STUDY = ROOT / "studies" / "quick.yaml"
DEFAULT_CACHE = Path(tempfile.gettempdir()) / "calib-box-size-packings"
#: what each --physics is called in the report, and the suffix of its files
PHYSICS = {"quick": ("the quick physics", ""), "main": ("the main job's physics (studies/quick.yaml's fidelity)", "-main")}


def outputs(physics: str) -> tuple[Path, Path, Path]:
    """(json, txt, png) of a ladder."""
    tag = PHYSICS[physics][1]
    return HERE / f"box_size{tag}.json", HERE / f"box_size{tag}.txt", HERE / f"box_size{tag}.png"




def fidelity_at(scale: float, physics: str = "quick"):
    """The quick preset (or the main job's fidelity) with only the box scale changed."""
    if physics == "main":
        base = load_study(str(STUDY)).backend.fidelity
        return dataclasses.replace(base, name=f"{base.name}@{scale:g}", box_scale=scale)
    return resolve({"preset": "quick", "box_scale": scale})


def tests_for(study, case, scale: float, seed: int, loads: list[float], values: dict, physics: str = "quick"):
    """(deposition test, {load key: shear test}) of one sample, built as the calibrator builds them."""
    fid = fidelity_at(scale, physics)
    st = dataclasses.replace(study, backend=dataclasses.replace(study.backend, fidelity=fid))
    dep = deposit_test(st, case).replace(seed=seed)
    shear = {load_key(x): st.shear_test(case, x, values).replace(seed=seed) for x in loads}
    return dep, shear


def load_state(path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    return {"samples": [], "runs": [], "sessions": [], "skipped": []}


def save_state(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state, indent=1, default=float))
    tmp.replace(path)


def find(rows: list[dict], **keys) -> dict | None:
    for r in rows:
        if all(r.get(k) == v for k, v in keys.items()):
            return r
    return None


def deposit_estimate_s(state: dict, scale: float, spheres_expected: int) -> tuple[float, str]:
    """Wall time a new deposition at ``scale`` is expected to take, and how it was got."""
    own = [s["deposit_s"] for s in state["samples"] if s["box_scale"] == scale and not s.get("from_cache")]
    if own:
        return max(own), f"measured at this scale (slowest of {len(own)})"
    done = [s for s in state["samples"] if not s.get("from_cache")]
    if not done:
        return 0.0, "nothing measured yet"
    # deposition steps grow slowly with the box; the cost per sphere-step is about flat:
    # extrapolate the largest scale measured by spheres (labelled as an extrapolation)
    big = max(s["box_scale"] for s in done)
    ref = [s for s in done if s["box_scale"] == big]
    rate = np.mean([s["deposit_s"] / s["spheres"] for s in ref])
    return float(rate * spheres_expected), f"extrapolated from scale {big:g} by sphere count"


def one_sample(study, case, scale: float, seed: int, loads: list[float], todo: list[float], values: dict, physics: str,
               cache_dir: Path, known: bool) -> tuple[dict | None, list[dict]]:
    """Deposit (or load from the cache) one sample and shear it at the loads ``todo``: (its sample row or None, its run rows).

    Runs in a worker process with --workers > 1; times are that process's own.
    """
    from calib.backends.dem import DemBackend

    backend = DemBackend(cache_dir=cache_dir)
    dep, shear = tests_for(study, case, scale, seed, loads, values, physics)
    w0, c0 = time.perf_counter(), time.process_time()
    packing = backend.deposit(dep)
    w1, c1 = time.perf_counter(), time.process_time()
    sample = None
    if not known:
        fresh = (w1 - w0) > 0.5 * packing.meta.get("wall_s", 0.0)
        sample = {
            "box_scale": scale, "seed": seed, "spheres": len(packing.radii_mm),
            "deposit_s": (w1 - w0) if fresh else packing.meta.get("wall_s"),
            "deposit_cpu_s": (c1 - c0) if fresh else None, "from_cache": not fresh,
            "deposit_steps": packing.meta.get("steps"), "unbalanced": packing.meta.get("unbalanced_force"),
            "coordination": packing.meta.get("coordination"), "solid_fraction": packing.meta.get("solid_fraction"),
            "key": packing.meta.get("key"), "finished_utc": time.strftime("%H:%M:%S", time.gmtime()),
        }
    runs = []
    for k in todo:
        test = shear[k].replace(packing=packing)
        w0, c0 = time.perf_counter(), time.process_time()
        r = backend.run(test)
        w1, c1 = time.perf_counter(), time.process_time()
        d = np.asarray(r.displacement_mm)
        t = np.asarray(r.shear_stress_kpa)
        runs.append({
            "box_scale": scale, "seed": seed, "load_kpa": k, "spheres": r.counts["spheres"],
            "tau_max_kpa": r.tau_max_kpa, "displacement_at_peak_mm": r.displacement_at_peak_mm,
            "peak_at_end": bool(r.displacement_at_peak_mm >= d[-1] - 1e-9), "tau_end_kpa": float(t[-1]),
            "run_s": w1 - w0, "run_cpu_s": c1 - c0, "steps_shear": r.steps.get("shear"),
            "inertial_number": r.diagnostics.get("inertial_number"), "dt_s": r.diagnostics.get("dt_s"),
            "bonds_broken": r.counts.get("bonds_broken"),
            "displacement_mm": d.tolist(), "shear_stress_kpa": t.tolist(),
        })
    return sample, runs


def run_ladder(a, state: dict, say) -> None:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from calib.backends.dem.sample import sphere_count

    study = load_study(str(STUDY)).with_own_samples()  # one moisture's own samples
    case = study.moisture(a.moisture)
    values = {"cohesion_pa": a.cohesion_pa, "eta": a.eta}
    deadline = None
    if a.deadline:
        hh, mm = (int(x) for x in a.deadline.split(":"))
        deadline = datetime.now(UTC).replace(hour=hh, minute=mm, second=0, microsecond=0).timestamp()
    state["skipped"] = []
    jobs = []  # (scale, seed, loads to run, sample known), cheapest first
    for scale in a.scales:
        for seed in range(1, a.seeds + 1):
            todo = [k for k in a.loads if find(state["runs"], box_scale=scale, seed=seed, load_kpa=k) is None]
            if todo:
                jobs.append((scale, seed, todo, find(state["samples"], box_scale=scale, seed=seed) is not None))

    def record(sample: dict | None, runs: list[dict]) -> None:
        if sample is not None:
            state["samples"].append(sample)
            say(f"# scale {sample['box_scale']:g} seed {sample['seed']}: {sample['spheres']} spheres, deposit {sample['deposit_s']:.0f} s wall"
                + (f", {sample['deposit_cpu_s']:.0f} s CPU" if sample["deposit_cpu_s"] else " (cached)"))
        for r in runs:
            state["runs"].append(r)
            say(f"#   scale {r['box_scale']:g} seed {r['seed']} {r['load_kpa']:g} kPa: tau_max {r['tau_max_kpa']:.2f} kPa at "
                f"{r['displacement_at_peak_mm']:.2f} mm, {r['run_s']:.0f} s wall, {r['run_cpu_s']:.0f} s CPU")
        save_state(a.json, state)
        a.txt.write_text(report(a, state))

    def startable(scale: float, seed: int, known: bool) -> bool:
        if known or deadline is None:
            return True
        dep, _ = tests_for(study, case, scale, seed, a.loads[:1], values, a.physics)
        est, how = deposit_estimate_s(state, scale, sphere_count(dep))
        left = deadline - time.time()
        if est <= left:
            return True
        state["skipped"].append({"box_scale": scale, "seed": seed, "estimate_s": est, "how": how, "left_s": left})
        say(f"# skip scale {scale:g} seed {seed}: deposition {how} {est / 60:.0f} min > {max(left, 0) / 60:.0f} min left")
        save_state(a.json, state)
        return False

    if a.workers <= 1:
        for scale, seed, todo, known in jobs:
            if startable(scale, seed, known):
                record(*one_sample(study, case, scale, seed, a.loads, todo, values, a.physics, a.cache_dir, known))
        return
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        running = set()
        queue = list(jobs)
        while queue or running:
            while queue and len(running) < a.workers:
                scale, seed, todo, known = queue.pop(0)
                if startable(scale, seed, known):
                    running.add(pool.submit(one_sample, study, case, scale, seed, a.loads, todo, values, a.physics, a.cache_dir, known))
            if not running:
                break
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                record(*f.result())


class Lines:
    """Collects the report's lines (printed once, by main)."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, line: str) -> None:
        self.lines.append(line)

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def report(a, state: dict) -> str:
    out = Lines()
    s0 = state["sessions"]
    scales = sorted({s["box_scale"] for s in state["samples"]})
    loads = [x for x in a.loads]
    fid = fidelity_at(scales[0] if scales else 0.35, a.physics)
    out(f"# benchmarks/box_size.py{' --physics main' if a.physics == 'main' else ''}: tau_max against box scale at {PHYSICS[a.physics][0]} "
        f"(mass_scale {fid.mass_scale:g}, {fid.shear_speed_mm_s:g} mm/s, {fid.shear_distance_mm:g} mm of shear, "
        f"timestep factor {fid.timestep_factor:g}, deposited to an unbalanced force of {fid.deposit_unbalanced:g}"
        + (f" at a time step factor {fid.deposit_timestep_factor:g}" if getattr(fid, "deposit_timestep_factor", None) else "")
        + "); only box_scale changes")
    out(f"# studies/quick.yaml at {a.moisture:g} % moisture, sigma_coh = tau_coh = {a.cohesion_pa:g} Pa, eta_r = eta_tw = {a.eta:g}; "
        "the paper's contact model; one sample per scale and seed (seeds 1..n, n in the table), sheared at each load")
    for s in s0:
        out(f"# session {s['start_utc']}..{s.get('end_utc', '?')} UTC: load average (1, 5, 15 min) at start "
            f"{'/'.join(f'{x:.1f}' for x in s['load_start'])}, at end {'/'.join(f'{x:.1f}' for x in s.get('load_end', [float('nan')] * 3))}; "
            f"CPU share of this process {s.get('cpu_share', float('nan')):.0%} ({s.get('cpu_s', 0):.0f} s CPU in {s.get('wall_s', 0):.0f} s wall); "
            + ("one process, " if s.get("workers", 1) <= 1 else f"{s['workers']} worker processes (the CPU share above: the main process's), ")
            + f"nice {s.get('nice', '?')}, one thread each, on {s.get('cpus', '?')} shared cores")
    out("# tau_max: mean +- standard error over seeds (n); sd: seed-to-seed SD in % of the mean; ratio: to the largest scale "
        "with >= 2 seeds at that load, +- the error propagated from both standard errors;")
    out("# d_peak: mean displacement at the peak; at end: runs whose peak is the last sample; deposit/shear: wall (CPU) seconds per run")
    header = (f"{'scale':>5s} {'box mm':>9s} {'spheres':>7s} {'load':>6s} {'n':>2s} {'tau_max kPa':>15s} {'sd %':>5s} "
              f"{'ratio':>14s} {'d_peak':>6s} {'at end':>6s} {'deposit s':>13s} {'shear s':>11s}")
    out(header)
    largest: dict[float, float] = {}
    stats: dict[tuple[float, float], tuple[float, float, int]] = {}
    for x in loads:
        for sc in scales:
            taus = [r["tau_max_kpa"] for r in state["runs"] if r["box_scale"] == sc and r["load_kpa"] == x]
            if taus:
                m, sd = summary(taus)
                stats[(sc, x)] = (m, sd / math.sqrt(len(taus)) if len(taus) > 1 else float("nan"), len(taus))
                if len(taus) > 1:
                    largest[x] = sc
    for sc in scales:
        samples = [s for s in state["samples"] if s["box_scale"] == sc]
        dep_w = [s["deposit_s"] for s in samples if not s.get("from_cache")]
        dep_c = [s["deposit_cpu_s"] for s in samples if s.get("deposit_cpu_s")]
        spheres = np.mean([s["spheres"] for s in samples])
        for x in loads:
            rs = [r for r in state["runs"] if r["box_scale"] == sc and r["load_kpa"] == x]
            if not rs:
                continue
            m, se, n = stats[(sc, x)]
            sd = summary([r["tau_max_kpa"] for r in rs])[1]
            ratio = "-"
            if x in largest and largest[x] != sc:
                mL, seL, _ = stats[(largest[x], x)]
                q = m / mL
                dq = q * math.sqrt((se / m) ** 2 + (seL / mL) ** 2) if n > 1 else float("nan")
                ratio = f"{q:.3f} +- {dq:.3f}" if n > 1 else f"{q:.3f} (1 seed)"
            elif x in largest:
                ratio = "1 (largest)"
            dep = f"{np.mean(dep_w):5.0f} ({np.mean(dep_c):4.0f})" if dep_w and dep_c else "cached"
            out(f"{sc:5.2f} {60 * sc:4.1f}x{30 * sc:4.1f} {spheres:7.0f} {x:6.2f} {n:2d} {m:6.2f} +- {se:5.2f} {100 * sd / m:5.1f} "
                f"{ratio:>14s} {np.mean([r['displacement_at_peak_mm'] for r in rs]):6.2f} "
                f"{sum(r['peak_at_end'] for r in rs):3d}/{len(rs):<2d} {dep:>13s} "
                f"{np.mean([r['run_s'] for r in rs]):5.0f} ({np.mean([r['run_cpu_s'] for r in rs]):3.0f})")
    if len(loads) >= 2:
        out("")
        out("# envelope per scale: of the mean tau_max per load (phi, c), and the mean +- se of the per-seed envelopes "
            "(the three loads of one seed share one sample)")
        for sc in scales:
            if not all((sc, x) in stats for x in loads):
                continue
            env = fit_envelope(loads, [stats[(sc, x)][0] for x in loads])
            per = []
            for seed in sorted({r["seed"] for r in state["runs"] if r["box_scale"] == sc}):
                t = [find(state["runs"], box_scale=sc, seed=seed, load_kpa=x) for x in loads]
                if all(t):
                    per.append(fit_envelope(loads, [r["tau_max_kpa"] for r in t]))
            line = f"{sc:5.2f}: phi {env.friction_angle_deg:5.1f} deg, c {env.cohesion_kpa:6.2f} kPa (r2 {env.r2:.3f})"
            if len(per) > 1:
                pm, ps = summary([e.friction_angle_deg for e in per])
                cm, cs = summary([e.cohesion_kpa for e in per])
                line += (f"; per seed (n {len(per)}): phi {pm:5.1f} +- {ps / math.sqrt(len(per)):4.1f} deg, "
                         f"c {cm:6.2f} +- {cs / math.sqrt(len(per)):4.2f} kPa")
            out(line)
    out("")
    out("# where tau_max stops changing: per load, the first scale whose mean lies within one combined standard error "
        "sqrt(se_i^2 + se_j^2) of the mean of every larger scale measured (>= 2 seeds each)")
    for x in loads:
        out(f"{x:6.2f} kPa: " + plateau({sc: stats[(sc, x)] for sc in scales if (sc, x) in stats}, "kPa"))
    if len(loads) >= 2:
        # one number per sample: the mean over its loads of tau_max / sigma_n (the loads of one sample share it)
        pooled: dict[float, tuple[float, float, int]] = {}
        out("")
        out("# all loads pooled: per sample the mean over the loads of tau_max / sigma_n (samples with every load run)")
        out(f"{'scale':>5s} {'n':>2s} {'tau/sigma':>17s} {'sd %':>5s} {'ratio':>14s}")
        for sc in scales:
            per = []
            for seed in sorted({r["seed"] for r in state["runs"] if r["box_scale"] == sc}):
                t = [find(state["runs"], box_scale=sc, seed=seed, load_kpa=x) for x in loads]
                if all(t):
                    per.append(float(np.mean([r["tau_max_kpa"] / x for r, x in zip(t, loads)])))
            if per:
                m, sd = summary(per)
                pooled[sc] = (m, sd / math.sqrt(len(per)) if len(per) > 1 else float("nan"), len(per))
        big = max((sc for sc, v in pooled.items() if v[2] > 1), default=None)
        for sc, (m, se, n) in pooled.items():
            ratio = "-"
            if big is not None:
                mL, seL, _ = pooled[big]
                ratio = "1 (largest)" if sc == big else f"{m / mL:.3f} +- {m / mL * math.hypot(se / m, seL / mL):.3f}"
            out(f"{sc:5.2f} {n:2d} {m:7.4f} +- {se:6.4f} {100 * se * math.sqrt(n) / m if n > 1 else float('nan'):5.1f} {ratio:>14s}")
        out("pooled: " + plateau(pooled, ""))
    if len(state["sessions"]) > 1 and len(loads) >= 2:
        # the working tree is shared and the engine may change between sessions: the pooled statistic per session
        starts = [x["start_utc"][-5:] for x in state["sessions"]]
        out("")
        out("# pooled tau/sigma per session (each session runs the engine as it stood when it started): mean +- se (n)")
        for sc in scales:
            cells = []
            for i in range(len(starts)):
                per = []
                for smp in state["samples"]:
                    k = max(j for j in range(len(starts)) if starts[j] <= smp["finished_utc"][:5]) if any(
                        st <= smp["finished_utc"][:5] for st in starts) else 0
                    if smp["box_scale"] != sc or k != i:
                        continue
                    t = [find(state["runs"], box_scale=sc, seed=smp["seed"], load_kpa=x) for x in loads]
                    if all(t):
                        per.append(float(np.mean([r["tau_max_kpa"] / x for r, x in zip(t, loads)])))
                if per:
                    m, sd = summary(per)
                    cells.append(f"session {i + 1} ({starts[i]}): {m:.3f} +- {sd / math.sqrt(len(per)) if len(per) > 1 else float('nan'):.3f} "
                                 f"({len(per)}, seeds {min(x['seed'] for x in state['samples'] if x['box_scale'] == sc and x['finished_utc'][:5] >= starts[i] and (i + 1 == len(starts) or x['finished_utc'][:5] < starts[i + 1]))}..)")
            out(f"{sc:5.2f}: " + "; ".join(cells))
    if state.get("skipped"):
        out("")
        out("# not run (deadline): " + "; ".join(
            f"scale {s['box_scale']:g} seed {s['seed']} (deposition {s['how']}: {s['estimate_s'] / 60:.0f} min, "
            f"{max(s['left_s'], 0) / 60:.0f} min left)" for s in state["skipped"]))
    for note in state.get("notes", []):
        out(f"# note: {note}")
    missing = [sc for sc in a.scales if sc not in scales]
    if missing:
        out("# scales with no sample: " + ", ".join(f"{sc:g}" for sc in missing))
    out("# per run (scale seed: tau_max at each load): " + "; ".join(
        f"{s['box_scale']:g} s{s['seed']}: " + "/".join(
            f"{r['tau_max_kpa']:.2f}" if (r := find(state["runs"], box_scale=s["box_scale"], seed=s["seed"], load_kpa=x)) else "-"
            for x in loads) for s in sorted(state["samples"], key=lambda s: (s["box_scale"], s["seed"]))))
    samples = state["samples"]
    if samples:
        out(f"# deposition: unbalanced force {min(s['unbalanced'] for s in samples):.1e}..{max(s['unbalanced'] for s in samples):.1e}, "
            f"coordination {min(s['coordination'] for s in samples):.2f}..{max(s['coordination'] for s in samples):.2f}, "
            f"steps {min(s['deposit_steps'] for s in samples)}..{max(s['deposit_steps'] for s in samples)}")
        fresh = [s for s in samples if s.get("deposit_cpu_s")]
        if fresh:
            out("# deposition speed: " + "; ".join(
                f"{sc:g}: {np.mean([s['spheres'] * s['deposit_steps'] / s['deposit_cpu_s'] for s in fresh if s['box_scale'] == sc]) / 1e6:.1f} M "
                "particle-steps per CPU second" for sc in sorted({s['box_scale'] for s in fresh})))
    plot(state, loads, stats, scales, a)
    return out.text()


def plateau(stats: dict[float, tuple[float, float, int]], unit: str) -> str:
    """The first scale whose mean lies within one combined standard error of every larger scale's (>= 2 seeds each)."""
    have = sorted(sc for sc, v in stats.items() if v[2] > 1)
    if len(have) < 2:
        return "fewer than two scales with >= 2 seeds; not determined"
    first = None
    for i, sc in enumerate(have[:-1]):
        m, se, _ = stats[sc]
        if all(abs(m - stats[b][0]) <= math.hypot(se, stats[b][1]) for b in have[i + 1:]):
            first = sc
            break
    steps = "; ".join(
        f"{have[i]:g}->{have[i + 1]:g}: {stats[have[i + 1]][0] - stats[have[i]][0]:+.3g} +- "
        f"{math.hypot(stats[have[i]][1], stats[have[i + 1]][1]):.2g}" for i in range(len(have) - 1))
    if first is None:
        verdict = f"no scale below {have[-1]:g} (the largest with >= 2 seeds) meets it: still changing up to {have[-1]:g}"
    else:
        resol = max(math.hypot(stats[first][1], stats[b][1]) / stats[b][0] for b in have if b > first)
        verdict = (f"from scale {first:g} on within one combined se of every larger scale up to {have[-1]:g} "
                   f"(a difference under about {100 * resol:.0f} % is not resolved by these seeds; nothing is shown beyond {have[-1]:g})")
    return f"{verdict}; steps {steps}{(' ' + unit) if unit else ''}"


def plot(state: dict, loads: list[float], stats: dict, scales: list[float], a) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for x in loads:
        sc = [s for s in scales if (s, x) in stats]
        if not sc:
            continue
        m = [stats[(s, x)][0] for s in sc]
        e = [stats[(s, x)][1] if stats[(s, x)][2] > 1 else 0.0 for s in sc]
        line = ax.errorbar(sc, m, yerr=e, marker="o", capsize=3, label=f"{x:g} kPa")
        for r in state["runs"]:
            if r["load_kpa"] == x:
                ax.plot(r["box_scale"], r["tau_max_kpa"], ".", color=line[0].get_color(), alpha=0.35)
    ax.set_xlabel("box scale (1.0 = the paper's 60 x 60 x 30 mm box)")
    ax.set_ylabel("tau_max [kPa] (mean +- se; dots: single runs)")
    ax.set_title(f"tau_max against box size at {PHYSICS[a.physics][0].split(' (')[0]}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--physics", choices=sorted(PHYSICS), default="quick",
                    help="quick: the quick preset; main: the main job's fidelity (studies/quick.yaml); only box_scale changes")
    ap.add_argument("--scales", default="0.25,0.35,0.5,0.7,1.0")
    ap.add_argument("--workers", type=int, default=1, help="samples at a time, one process (one thread) each")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--loads", default=",".join(f"{x:g}" for x in LOADS_KPA))
    ap.add_argument("--moisture", type=float, default=18.7)
    ap.add_argument("--cohesion-pa", type=float, default=10e3)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE, help="packings, by content (default: a folder in the system's temp)")
    ap.add_argument("--deadline", default=None, help="HH:MM UTC: start no sample whose deposition would end after it")
    ap.add_argument("--note", action="append", default=[], help="a line kept in box_size.json and printed in the report")
    ap.add_argument("--report-only", action="store_true", help="rewrite box_size.txt/.png from box_size.json, run nothing")
    a = ap.parse_args(argv)
    a.scales = [float(x) for x in a.scales.split(",")]
    a.loads = [load_key(float(x)) for x in a.loads.split(",")]
    a.json, a.txt, a.png = outputs(a.physics)
    state = load_state(a.json)
    state.setdefault("notes", []).extend(a.note)
    if not a.report_only:
        say = Tee()
        session = {"start_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "load_start": list(os.getloadavg()),
                   "nice": os.nice(0), "cpus": os.cpu_count(), "python": platform.python_version(), "workers": a.workers,
                   "command": "python benchmarks/box_size.py " + " ".join(argv if argv is not None else sys.argv[1:])}
        state["sessions"].append(session)
        say(f"# start {session['start_utc']} UTC, load average {os.getloadavg()}")
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a kill still records the session and the report
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            run_ladder(a, state, say)
        finally:
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            session.update({"end_utc": time.strftime("%H:%M", time.gmtime()), "load_end": list(os.getloadavg()),
                            "wall_s": wall, "cpu_s": cpu, "cpu_share": cpu / wall if wall > 0 else float("nan")})
            save_state(a.json, state)
            a.txt.write_text(report(a, state))
    if a.report_only and a.note:
        save_state(a.json, state)
    text = report(a, state)
    a.txt.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
