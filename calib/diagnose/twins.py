"""Twin lab data: what a study's lab would measure if the model, with one effect on, were the truth.

A twin checks the diagnosis where the answer is known: its curves are made by
a backend with an effect at a known strength (or none), on samples whose seeds
the diagnosis never uses, and given to a study as measured curves
(``lab.curves``). `benchmarks/diagnose_twins.py` and the tests use it; a user
can use it to see which effects their data could tell apart.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from calib import jobs
from calib.calibrator import deposit_test, run_study
from calib.diagnose.library import candidate
from calib.shear import Packing, ShearResult
from calib.study import study_from_dict


#: three of the paper's moisture contents [%]: particle density [kg/m3], particle friction angle [deg], time step [us]
PAPER_MOISTURES = {11.2: (1379, 42.2, 4.7), 18.7: (1393, 41.6, 4.8), 28.2: (1410, 37.5, 5.0)}
#: the paper's three normal loads [kPa]
PAPER_LOADS_KPA = (11.96, 19.61, 29.42)


def study_doc(name: str, moistures: Mapping[float, tuple[float, float, float]], lab: Mapping[str, Any], storage: str,
              *, fidelity: str = "smoke", budget: int = 8, replicates: int | None = None, seed: int = 0) -> dict[str, Any]:
    """A twin's study (as a study file's dict): the paper's hulled millet and shear box on the in-house engine,
    ``moistures`` (moisture -> density, friction angle, time step, as :data:`PAPER_MOISTURES`) whose entries
    ``lab`` completes (``points``, or ``curves`` beside them), searched over sigma_coh 2-200 kPa (log) and eta
    0-0.15 with ``budget`` trials (4 of them a Latin hypercube), on two local workers. ``seed`` is the study's
    ``backend.seed``: its search samples are seeds ``seed``.., its validation and diagnosis samples ``seed`` +
    1 000 000.., so twins with the same seed share every sample."""
    rows = [{"moisture_pct": m, "particle_density_kg_m3": rho, "particle_friction_angle_deg": phi, "timestep_us": dt}
            for m, (rho, phi, dt) in moistures.items()]
    points = lab.get("points")
    backend = {"name": "dem", "fidelity": {"preset": fidelity, "deposit_unbalanced": 1e-2}, "timestep": "fidelity",
               "timeout_s": 900, "seed": int(seed)}
    if replicates is not None:
        backend["replicates"] = replicates
    return {
        "name": name,
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2,
                     "alpha_kr": 2.0, "alpha_ktw": 2.0},
        "wall": {"density_kg_m3": 7750, "young_pa": 200e9, "stiffness_ratio": 0.3, "friction_deg": 40.1},
        "apparatus": {"length_mm": 60, "width_mm": 60, "lower_height_mm": 15, "upper_height_mm": 15, "damping": 0.5},
        "lab": ({"moistures": [dict(r, points=[dict(p) for p in points]) for r in rows]} if points is not None
                else {"moistures": rows, **lab}),
        "parameters": {"cohesion_pa": {"low": 2e3, "high": 2e5, "scale": "log"}, "eta": {"low": 0.0, "high": 0.15}},
        "objective": "mean",
        "optimizer": {"initial_points": 4, "budget": budget, "seed": 0, "batch_size": 2},
        "backend": backend,
        "executor": {"kind": "local", "workers": 2},
        "storage": storage,
    }


def lab_curves(base, params: Mapping[float, Mapping[str, float]], effect: str | None, strength: float, seed: int,
               executor, *, engine: str = "dem", cache: Path | None = None, timeout_s: float = 1800) -> list[dict[str, Any]]:
    """Run one lab test per moisture and load of ``base`` (a Study) at ``params`` with ``effect`` at ``strength``,
    on the sample of ``seed`` (deposited by the in-house engine; ``cache``: a folder keeping the packings).

    Returns one dict per test: moisture_pct, normal_stress_kpa and the curve (h, tau, lid rise z).
    """
    cand = None if effect is None else candidate(effect)
    mean_x = float(np.mean([c.moisture_pct for c in base.moistures]))
    deps = []
    for case in base.moistures:
        dep = deposit_test(base, case, seed=seed)
        if cand is not None and cand.changes_deposit:
            dep = dep.replace(effects=cand.effects_at(dep.effects, strength, wall_friction_deg=0.0,
                                                      particle_friction_deg=dep.particle.friction_deg))
        deps.append((case, dep, None if cache is None else Path(cache) / f"lab-{dep.key()}.json"))
    packings: dict[str, Packing] = {}
    pending = []
    for _, dep, path in deps:
        if path is not None and path.exists():
            packings[dep.key()] = Packing.from_dict(json.loads(path.read_text()))
        elif dep.key() not in [p[0] for p in pending]:
            pending.append((dep.key(), path, executor.submit(f"twin-deposit:{dep.key()}", jobs.deposit, "dem", {},
                                                             dep.to_dict(), timeout_s)))
    for key, path, fut in pending:
        executor.wait([fut])
        payload = executor.result(fut)
        if not payload.get("ok"):
            raise RuntimeError(f"twin lab deposition failed: {payload.get('error')}")
        packings[key] = Packing.from_dict(payload["packing"])
        if path is not None:
            path.write_text(json.dumps(payload["packing"]))
    options = {"deposit_with": "dem"} if engine == "yade" else {}
    futures = []
    for case, dep, _ in deps:
        for p in case.points:
            t = base.shear_test(case, p.normal_stress_kpa, params[case.moisture_pct], packing=packings[dep.key()], seed=seed)
            if cand is not None:
                t = cand.apply(t, strength, case.moisture_pct, mean_x)
            path = None if cache is None else Path(cache) / f"labrun-{engine}-{t.key()}.json"
            if path is not None and path.exists():
                futures.append((case.moisture_pct, p.normal_stress_kpa, path, None))
                continue
            futures.append((case.moisture_pct, p.normal_stress_kpa, path,
                            executor.submit(f"twin:{case.moisture_pct}:{p.normal_stress_kpa}", jobs.run_shear, engine,
                                            options, t.to_dict(), timeout_s)))
    out = []
    for m, load, path, fut in futures:
        if fut is None:
            out.append(json.loads(path.read_text()))
            continue
        executor.wait([fut])
        payload = executor.result(fut)
        if not payload.get("ok"):
            raise RuntimeError(f"twin lab run at {m} % / {load} kPa failed: {payload.get('error')}")
        r = ShearResult.from_dict(payload["result"])
        test = {"moisture_pct": m, "normal_stress_kpa": load, "h": r.displacement_mm.tolist(),
                "tau": r.shear_stress_kpa.tolist(), "z": (r.plate_z_mm - r.plate_z_mm[0]).tolist()}
        if path is not None:
            path.write_text(json.dumps(test))
        out.append(test)
    return out


def calibrated_twin(folder: Path, moistures: Mapping[float, tuple[float, float, float]],
                    params: Mapping[float, Mapping[str, float]], effect: str | None, strength: float,
                    lab_seeds, executor, *, seed: int = 0, budget: int = 8, replicates: int | None = None):
    """A twin study in ``folder``, calibrated as a user would: its lab curves (every load of the paper on each of
    ``lab_seeds``, made at ``params`` with ``effect`` at ``strength``: :func:`lab_curves`), kept in
    ``folder``/curves.csv and made only where that file is missing, then `calib run` with the effect withheld
    (``budget`` trials on ``replicates`` samples per moisture, backend.seed ``seed``; its store is
    ``folder``/twin.db). Returns the Study."""
    folder = Path(folder)
    storage = f"sqlite:///{folder / 'twin.db'}"
    if not (folder / "curves.csv").exists():
        points = [{"normal_stress_kpa": s, "tau_kpa": 10.0} for s in PAPER_LOADS_KPA]
        base = study_from_dict(study_doc("twin", moistures, {"points": points}, storage, budget=budget, seed=seed),
                               base_dir=folder, source="base.yaml")
        write_curves(folder / "curves.csv", [lab_curves(base, params, effect, strength, s, executor) for s in lab_seeds])
    study = study_from_dict(study_doc("twin", moistures, {"curves": "curves.csv"}, storage, budget=budget, seed=seed,
                                      replicates=replicates), base_dir=folder, source="twin.yaml")
    run_study(study, executor=executor)
    return study


def mean_curves(tests: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """The mean curve of each test over repeated lab tests (lists from :func:`lab_curves` on different samples), on
    the first one's displacement grid: a lab that reports only the mean of repeated tests. (Its shape is not the
    mean of the repeats' shapes; :func:`write_curves` keeps the repeats.)"""
    out = []
    for parts in zip(*tests):
        h = np.asarray(parts[0]["h"])
        out.append({**parts[0], "h": h.tolist(),
                    **{k: np.mean([np.interp(h, p["h"], p[k]) for p in parts], axis=0).tolist() for k in ("tau", "z")}})
    return out


def write_curves(path: Path, curves: list[dict[str, Any]] | list[list[dict[str, Any]]]) -> None:
    """One long curve CSV (lab.curves): moisture, load, [replicate,] shear displacement, shear stress, lid rise.

    ``curves``: one list of tests (from :func:`lab_curves` or :func:`mean_curves`), or one such list per repeated
    lab test (each on its own sample), written with a replicate column labelled 1, 2, ...
    """
    repeats = curves if curves and isinstance(curves[0], list) else None
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["moisture_pct", "normal_stress_kpa"] + (["replicate"] if repeats else [])
                   + ["shear_displacement_mm", "shear_stress_kpa", "vertical_displacement_mm"])
        for k, tests in enumerate(repeats or [curves], start=1):
            for c in tests:
                last = -1.0
                for h, tau, z in zip(c["h"], c["tau"], c["z"]):
                    if h <= last:  # a repeated sample would read as displacement going backwards
                        continue
                    last = h
                    w.writerow([c["moisture_pct"], c["normal_stress_kpa"]] + ([k] if repeats else [])
                               + [f"{h:.6f}", f"{tau:.6f}", f"{z:.6f}"])


__all__ = ["PAPER_LOADS_KPA", "PAPER_MOISTURES", "calibrated_twin", "lab_curves", "mean_curves", "study_doc",
           "write_curves"]
