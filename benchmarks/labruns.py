"""Shearing one stored packing at every lab load of a moisture (import it from a script in this folder)."""

from __future__ import annotations

import os
from typing import Callable


def lab_runs(study_path: str, moisture: float, packing: dict, seed: int, cohesion_pa: float, eta: float,
             change: Callable | None = None) -> tuple[list, list]:
    """(lab points, results): the study's loads of ``moisture`` run on ``packing`` (a ``Packing.to_dict()``).

    ``change`` maps each ShearTest to the one to run (for example another
    fidelity); a worker process runs the engine on one thread.
    """
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem import DemBackend
    from calib.shear import Packing
    from calib.study import load_study

    study = load_study(study_path)
    case = study.moisture(moisture)
    pk = Packing.from_dict(packing)
    backend = DemBackend()
    results = []
    for point in case.points:
        test = study.shear_test(case, point.normal_stress_kpa, {"cohesion_pa": cohesion_pa, "eta": eta}, packing=pk, seed=seed)
        results.append(backend.run(change(test) if change else test))
    return list(case.points), results
