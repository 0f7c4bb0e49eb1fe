"""Parity of the two backends: the in-house engine and Yade 2023.02a on the same samples.

For each seed the in-house engine deposits one sample (``DemBackend().deposit``);
both backends then shear that very sample at the paper's three normal loads
(11.96, 19.61, 29.42 kPa). Single runs diverge chaotically, so the comparison
is over the seeds: per load, the mean tau_max and mean displacement at the
peak of each backend, their relative difference, the seed-to-seed spread, the
paired (same-sample) differences, and whether the difference lies within the
spread. The speed of each backend is measured in the same run as
particle-steps per second over the phases both run (bond, load, shear; Yade's
process start and Numba's first compile excluded, and reported apart).

    python benchmarks/backend_parity.py                 # 3 seeds, smoke fidelity
    python benchmarks/backend_parity.py --seeds 1 2 3 4 --material cohesive

Writes beside itself: backend_parity[-MATERIAL].txt (this output),
backend_parity[-MATERIAL].json (every number) and backend_parity[-MATERIAL].png
(both sets of curves). Target: agreement within 5 % and within the spread.

Recorded (the paper's contact model in both backends: moments on bonded
contacts only; samples deposited by the in-house engine to the paper's 1e-3;
smoke fidelity, ~260 spheres, 3 mm of shear; 12 seeds; relative differences
Yade - in-house of the mean over seeds, +- the standard error of the paired
(same-sample) differences, in % of the in-house mean):

* backend_parity-cohesive.txt (sigma_coh = tau_coh = 20 kPa, eta = 0.05):
  tau_max -5.2 +- 4.8 %, +5.2 +- 2.7 %, +0.1 +- 3.5 % at 11.96, 19.61,
  29.42 kPa; the mean stress over the curve -3.7 +- 3.2 %, -0.3 +- 2.3 %,
  -1.4 +- 1.8 %; the lid height within 0.3 %; bonds broken by the end
  within 0.4 %. One difference is beyond the noise: at 11.96 kPa Yade's
  curve lies 19.5 +- 5.0 % below the in-house one at 2 mm (after the peak)
  and 9.9 +- 4.5 % above it at 0.5 mm.
* backend_parity-weak.txt (sigma_coh = tau_coh = 5 kPa): tau_max -6.8 +- 7.3 %,
  -10.1 +- 8.6 %, -9.9 +- 6.0 %; the mean stress over the curve -3.6 +- 5.1 %,
  -7.9 +- 4.4 %, -7.2 +- 3.5 %: Yade lower at every load once nearly all
  bonds have broken (445 of 447 by the end, the same in both).
* backend_parity.txt (frictional: no bonds, so no moments either): tau_max
  -6.6 +- 6.4 %, +6.3 +- 6.1 %, +3.5 +- 5.5 %; the mean stress over the
  curve -2.2 +- 4.2 %, +2.5 +- 4.9 %, +3.1 +- 3.8 %; no difference beyond
  one standard error, but 12 smoke samples resolve only about 6 %.
* speed: the in-house engine runs about 4x more particle-steps per second
  than Yade (single thread each, both runs sharing the 2 cores), about 6x in
  whole run() time (Yade's process start, and a Python PyRunner per step for
  the servo and force sums).

Earlier recordings, under the old model (moments on every contact): see git
history of the .txt files.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calib.shear import Packing, ParticleMaterial, ShearResult, ShearTest, WallMaterial  # noqa: E402
from calib.errors import BackendError  # noqa: E402
from calib.fidelity import resolve  # noqa: E402

LOADS_KPA = (11.96, 19.61, 29.42)
TOLERANCE = 0.05
MATERIALS = {
    # the reference material at 18.7 % moisture with the paper's eta
    "frictional": ParticleMaterial(eta_roll=0.05, eta_twist=0.05),
    # the same with bonds (sigma_coh = tau_coh, as the paper ties them)
    "cohesive": ParticleMaterial(cohesion_normal_pa=20e3, cohesion_shear_pa=20e3, eta_roll=0.05, eta_twist=0.05),
    # weaker bonds (the 5 kPa of the issue's own Yade comparison)
    "weak": ParticleMaterial(cohesion_normal_pa=5e3, cohesion_shear_pa=5e3, eta_roll=0.05, eta_twist=0.05),
}


class Tee:
    def __init__(self) -> None:
        self.buf = io.StringIO()

    def __call__(self, *args: object) -> None:
        line = " ".join(str(a) for a in args)
        print(line, flush=True)
        self.buf.write(line + "\n")


def phase_speed(res: ShearResult) -> tuple[float, float]:
    """(particle-steps, seconds) over the phases both backends run."""
    phases = ("bond", "load", "shear")
    steps = sum(res.steps.get(p, 0) for p in phases)
    secs = sum(res.wall_s.get(p, 0.0) for p in phases)
    return float(steps * res.counts.get("spheres", 0)), float(secs)


def curve_mean(res: ShearResult) -> float:
    """Mean shear stress over the whole shear distance (trapezoids): a robust summary of the curve."""
    d, t = np.asarray(res.displacement_mm), np.asarray(res.shear_stress_kpa)
    return float(np.sum(0.5 * (t[1:] + t[:-1]) * np.diff(d)) / (d[-1] - d[0]))


CURVE_POINTS_MM = (0.5, 1.0, 2.0)


def curve_at(res: ShearResult, d_mm: float) -> tuple[float, float]:
    """(shear stress [kPa], lid height [mm]) at shear displacement d_mm, interpolated."""
    d = np.asarray(res.displacement_mm)
    return (float(np.interp(d_mm, d, np.asarray(res.shear_stress_kpa))),
            float(np.interp(d_mm, d, np.asarray(res.plate_z_mm))))


def summary(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--fidelity", default="smoke", help="fidelity preset (default smoke: box 0.25, ~330 spheres)")
    ap.add_argument("--material", choices=sorted(MATERIALS), default="frictional")
    ap.add_argument("--deposit-unbalanced", type=float, default=None,
                    help="override fidelity.deposit_unbalanced for the in-house deposition")
    ap.add_argument("--packing-source", choices=("dem", "yade-fast"), default="dem",
                    help="dem: DemBackend().deposit (the target); yade-fast: Yade deposits frictionless spheres "
                         "under 10 g (settles in 30 000 steps), trimmed to the box height")
    ap.add_argument("--yade-timeout", type=float, default=900.0)
    ap.add_argument("--out", default=None, help="output stem (default benchmarks/backend_parity[-material])")
    args = ap.parse_args(argv)

    from calib.backends.dem import DemBackend
    from calib.backends.yade import YadeBackend

    out_stem = Path(args.out) if args.out else HERE / ("backend_parity" if args.material == "frictional" else f"backend_parity-{args.material}")
    say = Tee()
    overrides = {"preset": args.fidelity}
    if args.deposit_unbalanced is not None:
        overrides["deposit_unbalanced"] = args.deposit_unbalanced
    fid = resolve(overrides)
    material = MATERIALS[args.material]
    dem, yade = DemBackend(), YadeBackend(timeout_s=args.yade_timeout)
    say(f"# backend parity: in-house '{dem.version()}' vs '{yade.version()}'")
    say(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}, "
        f"python {platform.python_version()}; command: python benchmarks/backend_parity.py {' '.join(argv or sys.argv[1:])}")
    say(f"# fidelity {fid}")
    say(f"# material '{args.material}': {material}")
    say(f"# seeds {args.seeds}, loads {LOADS_KPA} kPa, samples from '{args.packing_source}'; every run single-threaded")

    base = ShearTest(material, LOADS_KPA[0], fidelity=fid)
    runs: list[dict] = []
    packings: dict[int, Packing] = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        try:
            packing = deposit(args.packing_source, base.replace(seed=seed), dem, yade)
        except BackendError as exc:
            say(f"seed {seed}: the {args.packing_source} deposition failed: {exc}")
            return 1
        packings[seed] = packing
        m = packing.meta
        say(f"seed {seed}: deposited {packing.count} spheres in {time.perf_counter() - t0:.1f} s "
            f"(unbalanced {m.get('unbalanced_force', float('nan')):.3g}, coordination {m.get('coordination', float('nan')):.2f}, "
            f"top {m.get('top_mm', float('nan')):.2f} mm, solid fraction {m.get('solid_fraction', float('nan')):.3f})")

    # Numba compiles on the first call (cached afterwards): one untimed warm-up run
    t0 = time.perf_counter()
    dem.run(base.replace(seed=args.seeds[0], packing=packings[args.seeds[0]]))
    say(f"in-house warm-up run (compile and cache load): {time.perf_counter() - t0:.1f} s")

    for seed in args.seeds:
        for load in LOADS_KPA:
            test = base.replace(normal_stress_kpa=load, seed=seed, packing=packings[seed])
            for name, backend in (("dem", dem), ("yade", yade)):
                res = backend.run(test)
                ps, secs = phase_speed(res)
                runs.append({
                    "backend": name, "seed": seed, "load_kpa": load,
                    "tau_max_kpa": res.tau_max_kpa, "displacement_at_peak_mm": res.displacement_at_peak_mm,
                    "tau_mean_kpa": curve_mean(res),
                    "particle_steps": ps, "phase_s": secs, "total_s": res.wall_s.get("total", float("nan")),
                    "steps": dict(res.steps), "counts": dict(res.counts),
                    "mean_normal_kpa": float(np.mean(res.normal_stress_kpa)),
                    "load_converged": res.diagnostics.get("load_converged", float("nan")),
                    "displacement_mm": res.displacement_mm.tolist(), "shear_stress_kpa": res.shear_stress_kpa.tolist(),
                    "plate_z_mm": res.plate_z_mm.tolist(),
                    **{f"tau_at_{d}mm_kpa": curve_at(res, d)[0] for d in CURVE_POINTS_MM},
                    **{f"lid_at_{d}mm_mm": curve_at(res, d)[1] for d in CURVE_POINTS_MM},
                    "bonds_broken": res.counts.get("bonds_broken", 0), "bonds_made": res.diagnostics.get("bonds_at_setcohesion", 0.0),
                    "version": res.backend_version or backend.version(),
                })  # fmt: skip
                say(f"  seed {seed} {load:5.2f} kPa {name:4s}: tau_max {res.tau_max_kpa:6.2f} kPa at {res.displacement_at_peak_mm:5.2f} mm, "
                    f"mean normal {np.mean(res.normal_stress_kpa):5.2f} kPa, {int(sum(res.steps.get(p, 0) for p in ('bond', 'load', 'shear')))} steps, "
                    f"{ps / secs:9.0f} particle-steps/s, {res.wall_s.get('total', float('nan')):5.1f} s in all")

    say("")
    say("## per load: mean over seeds (std = seed-to-seed spread, ddof 1)")
    say(f"{'load':>6} | {'dem tau':>15} {'yade tau':>15} {'rel diff':>8} {'paired':>15} {'ok':>3} | "
        f"{'dem d_peak':>13} {'yade d_peak':>13} {'rel diff':>8} {'ok':>3}")
    verdicts = []
    table = []
    for load in LOADS_KPA:
        row = {"load_kpa": load}
        cells = []
        for key in ("tau_max_kpa", "displacement_at_peak_mm"):
            d = [r[key] for r in runs if r["backend"] == "dem" and r["load_kpa"] == load]
            y = [r[key] for r in runs if r["backend"] == "yade" and r["load_kpa"] == load]
            md, sd = summary(d)
            my, sy = summary(y)
            rel = (my - md) / md if md else float("nan")
            spread = math.sqrt(0.5 * (sd**2 + sy**2)) if len(d) > 1 else float("nan")
            paired_mean, paired_std = summary([b - a for a, b in zip(d, y)])
            within_spread = abs(my - md) <= spread
            ok = abs(rel) <= TOLERANCE and within_spread
            verdicts.append(ok)
            row[key] = {"dem_mean": md, "dem_std": sd, "yade_mean": my, "yade_std": sy, "rel_diff": rel, "spread": spread,
                        "within_spread": within_spread, "within_5pct": abs(rel) <= TOLERANCE,
                        "paired_diff_mean": paired_mean, "paired_diff_std": paired_std}
            cells.append((md, sd, my, sy, rel, paired_mean, paired_std, ok))
        table.append(row)
        (a, b) = cells
        say(f"{load:6.2f} | {a[0]:7.2f} ± {a[1]:5.2f} {a[2]:7.2f} ± {a[3]:5.2f} {a[4]:+8.1%} {a[5]:+7.2f} ± {a[6]:5.2f} {'yes' if a[7] else 'no':>3} | "
            f"{b[0]:5.2f} ± {b[1]:5.2f} {b[2]:5.2f} ± {b[3]:5.2f} {b[4]:+8.1%} {'yes' if b[7] else 'no':>3}")
    say("(ok: |rel diff| <= 5 % and |difference of means| <= pooled seed-to-seed std; "
        "paired: yade - dem on the same sample, mean ± std)")
    say("")
    say("## per load: the mean curve (mean over seeds of tau and of the lid height at fixed displacements); ok: within 5 %")
    curve_verdicts = []
    for load in LOADS_KPA:
        cells = []
        for d_mm in CURVE_POINTS_MM:
            for key, unit in ((f"tau_at_{d_mm}mm_kpa", "kPa"), (f"lid_at_{d_mm}mm_mm", "mm")):
                d = [r[key] for r in runs if r["backend"] == "dem" and r["load_kpa"] == load]
                y = [r[key] for r in runs if r["backend"] == "yade" and r["load_kpa"] == load]
                (md, sd), (my, sy) = summary(d), summary(y)
                rel = (my - md) / md if md else float("nan")
                ok = abs(rel) <= TOLERANCE
                curve_verdicts.append(ok)
                row_key = "tau" if unit == "kPa" else "lid"
                table[LOADS_KPA.index(load)].setdefault("curve", {})[f"{row_key}_at_{d_mm}mm"] = {
                    "dem_mean": md, "dem_std": sd, "yade_mean": my, "yade_std": sy, "rel_diff": rel, "within_5pct": ok}
                cells.append(f"{row_key}@{d_mm}: {md:6.2f}/{my:6.2f} {rel:+6.1%}{'' if ok else ' !'}")
        say(f"{load:6.2f} | " + " | ".join(cells))
    say("(dem/yade mean over seeds, relative difference; ! marks a miss)")
    say("")
    say("## per load: bonds at setCohesionNow and broken by the end (mean over seeds)")
    for load in LOADS_KPA:
        cells = []
        for name in ("dem", "yade"):
            made = [r["bonds_made"] for r in runs if r["backend"] == name and r["load_kpa"] == load]
            broken = [r["bonds_broken"] for r in runs if r["backend"] == name and r["load_kpa"] == load]
            cells.append(f"{name} {np.mean(made):6.1f} made, {np.mean(broken):6.1f} broken")
        say(f"{load:6.2f} | " + " | ".join(cells))
    say("")
    say("## per load: mean shear stress over the whole curve (not part of the verdict; robust to where the peak falls)")
    for load in LOADS_KPA:
        d = [r["tau_mean_kpa"] for r in runs if r["backend"] == "dem" and r["load_kpa"] == load]
        y = [r["tau_mean_kpa"] for r in runs if r["backend"] == "yade" and r["load_kpa"] == load]
        (md, sd), (my, sy) = summary(d), summary(y)
        pm, ps = summary([b - a for a, b in zip(d, y)])
        say(f"{load:6.2f} | dem {md:6.2f} ± {sd:5.2f}  yade {my:6.2f} ± {sy:5.2f}  rel diff {(my - md) / md:+6.1%}  paired {pm:+6.2f} ± {ps:5.2f}")

    speed = {}
    for name in ("dem", "yade"):
        ps = sum(r["particle_steps"] for r in runs if r["backend"] == name)
        secs = sum(r["phase_s"] for r in runs if r["backend"] == name)
        total = sum(r["total_s"] for r in runs if r["backend"] == name)
        speed[name] = {"particle_steps": ps, "phase_s": secs, "particle_steps_per_s": ps / secs, "total_s": total}
    ratio = speed["dem"]["particle_steps_per_s"] / speed["yade"]["particle_steps_per_s"]
    ratio_total = speed["yade"]["total_s"] / speed["dem"]["total_s"]
    say("")
    say("## speed (same machine, same run, one thread each)")
    for name in ("dem", "yade"):
        s = speed[name]
        say(f"{name:4s}: {s['particle_steps_per_s']:10.0f} particle-steps/s over bond+load+shear "
            f"({s['particle_steps']:.3g} particle-steps in {s['phase_s']:.1f} s); {s['total_s']:.1f} s of run() in all")
    say(f"in-house speed-up over Yade: {ratio:.2f}x in particle-steps/s, {ratio_total:.2f}x in whole run() time "
        f"(Yade's includes its ~1.5 s process start and its Python servo)")
    say("")
    say(f"verdict: tau_max {sum(verdicts[0::2])}/{len(verdicts[0::2])} loads within 5 % and within the spread; "
        f"displacement at the peak {sum(verdicts[1::2])}/{len(verdicts[1::2])}; "
        f"mean curve {sum(curve_verdicts)}/{len(curve_verdicts)} points within 5 %")

    out_stem.parent.mkdir(parents=True, exist_ok=True)
    out_stem.with_suffix(".txt").write_text(say.buf.getvalue())
    out_stem.with_suffix(".json").write_text(json.dumps(
        {"fidelity": fid.__dict__, "material": material.__dict__, "seeds": args.seeds, "loads_kpa": LOADS_KPA,
         "table": table, "speed": speed, "speedup": ratio, "runs": runs,
         "packings": {str(k): v.meta for k, v in packings.items()}}, indent=1, default=float))
    plot(runs, out_stem.with_suffix(".png"), f"{args.material}, {fid.name}, seeds {args.seeds}")
    say(f"wrote {out_stem.with_suffix('.txt').name}, {out_stem.with_suffix('.json').name}, {out_stem.with_suffix('.png').name}")
    out_stem.with_suffix(".txt").write_text(say.buf.getvalue())
    return 0


def deposit(source: str, test: ShearTest, dem, yade) -> Packing:
    """One sample for ``test.seed`` from the chosen source (both backends then start from it)."""
    m = test.particle
    if source == "dem":
        # deposition does not depend on cohesion and eta (see calib.calibrator.deposit_test)
        flat = ParticleMaterial(**{**m.__dict__, "cohesion_normal_pa": 0.0, "cohesion_shear_pa": 0.0,
                                   "eta_roll": 0.0, "eta_twist": 0.0})  # fmt: skip
        return dem.deposit(test.replace(particle=flat))
    fast = test.replace(
        particle=ParticleMaterial(**{**m.__dict__, "friction_deg": 0.0, "cohesion_normal_pa": 0.0, "cohesion_shear_pa": 0.0,
                                     "eta_roll": 0.0, "eta_twist": 0.0}),
        wall=WallMaterial(**{**test.wall.__dict__, "friction_deg": 0.0}),
        gravity_m_s2=10 * test.gravity_m_s2,
        fidelity=dataclasses.replace(test.fidelity, deposit_max_steps=30_000),
    )  # fmt: skip
    p = yade.deposit(fast)
    height = test.box.scaled(test.fidelity.box_scale).height_mm
    keep = p.positions_mm[:, 2] + p.radii_mm <= height
    meta = dict(p.meta, source="yade-fast (frictionless, 10 g, trimmed to the box height)", trimmed=int((~keep).sum()))
    return Packing(p.positions_mm[keep], p.radii_mm[keep], meta)


def plot(runs: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(LOADS_KPA), figsize=(5 * len(LOADS_KPA), 4), sharey=True)
    colors = {"dem": "tab:blue", "yade": "tab:red"}
    for ax, load in zip(axes, LOADS_KPA):
        for name in ("dem", "yade"):
            curves = [r for r in runs if r["backend"] == name and r["load_kpa"] == load]
            for r in curves:
                ax.plot(r["displacement_mm"], r["shear_stress_kpa"], color=colors[name], lw=0.6, alpha=0.4)
            n = min(len(r["displacement_mm"]) for r in curves)
            mean = np.mean([r["shear_stress_kpa"][:n] for r in curves], axis=0)
            ax.plot(curves[0]["displacement_mm"][:n], mean, color=colors[name], lw=2.0,
                    label=f"{name} (mean of {len(curves)})" if name == "dem" else f"Yade (mean of {len(curves)})")
        ax.set_title(f"normal stress {load} kPa")
        ax.set_xlabel("shear displacement [mm]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("shear stress [kPa]")
    axes[0].legend()
    fig.suptitle(f"backend parity: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
