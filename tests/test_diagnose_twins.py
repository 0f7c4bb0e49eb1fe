"""A reduced twin check of `calib diagnose` on the in-house engine (slow): the diagnosis must name the effect
that made the data, and none where no effect did.

Each twin is a "lab" data set made by the real engine at smoke fidelity (two of the paper's moisture
contents, its three loads, two lab tests per load on seeds the diagnosis never uses, given as curves),
calibrated with the effect withheld, then diagnosed on three candidate effects. The full benchmark, with
every effect of the library and more twins, is benchmarks/diagnose_twins.py.
"""

from __future__ import annotations

import pytest

from calib.calibrator import run_study
from calib.diagnose import Options, diagnose_study
from calib.diagnose.twins import lab_curves, write_curves
from calib.executors import make_executor
from calib.study import study_from_dict

pytestmark = pytest.mark.slow

MOISTURES = {11.2: (1379, 42.2, 4.7), 28.2: (1410, 37.5, 5.0)}  # the paper's density, friction angle, time step
LOADS = (11.96, 19.61, 29.42)
PARAMS = {11.2: {"cohesion_pa": 1.5e4, "eta": 0.06}, 28.2: {"cohesion_pa": 2.0e4, "eta": 0.10}}
LAB_SEEDS = (5_000_001, 5_000_002)
EFFECTS = ("rolling_resistance_unbonded", "bond_reformation", "wall_friction")


def doc(lab: dict, storage: str) -> dict:
    return {
        "name": "twin",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2,
                     "alpha_kr": 2.0, "alpha_ktw": 2.0},
        "wall": {"density_kg_m3": 7750, "young_pa": 200e9, "stiffness_ratio": 0.3, "friction_deg": 40.1},
        "apparatus": {"length_mm": 60, "width_mm": 60, "lower_height_mm": 15, "upper_height_mm": 15, "damping": 0.5},
        "lab": lab,
        "parameters": {"cohesion_pa": {"low": 2e3, "high": 2e5, "scale": "log"}, "eta": {"low": 0.0, "high": 0.15}},
        "objective": "mean",
        "optimizer": {"initial_points": 4, "budget": 6, "seed": 0, "batch_size": 2},
        "backend": {"name": "dem", "fidelity": {"preset": "smoke", "deposit_unbalanced": 1e-2}, "timestep": "fidelity",
                    "timeout_s": 900, "seed": 0},
        "executor": {"kind": "local", "workers": 2},
        "storage": storage,
    }


def moistures() -> list[dict]:
    return [{"moisture_pct": m, "particle_density_kg_m3": rho, "particle_friction_angle_deg": phi, "timestep_us": dt}
            for m, (rho, phi, dt) in MOISTURES.items()]


def diagnosed_twin(tmp_path, effect: str | None, ex) -> dict:
    storage = f"sqlite:///{tmp_path / 'twin.db'}"
    base = study_from_dict(doc({"moistures": [dict(m, points=[{"normal_stress_kpa": s, "tau_kpa": 10.0} for s in LOADS])
                                              for m in moistures()]}, storage), base_dir=tmp_path, source="base.yaml")
    tests = [lab_curves(base, PARAMS, effect, 1.0, seed, ex) for seed in LAB_SEEDS]
    write_curves(tmp_path / "curves.csv", tests)
    study = study_from_dict(doc({"moistures": moistures(), "curves": "curves.csv"}, storage), base_dir=tmp_path,
                            source="twin.yaml")
    run_study(study, executor=ex)
    return diagnose_study(study, Options(effects=EFFECTS, replicates=3, fresh=1), tmp_path / "diagnosis",
                          executor=ex, say=lambda m: None)


@pytest.fixture(scope="module")
def executor():
    ex = make_executor("local", workers=2)
    yield ex
    ex.close()


def test_a_twin_with_moments_on_unbonded_contacts_is_diagnosed_as_such(tmp_path, executor):
    res = diagnosed_twin(tmp_path, "rolling_resistance_unbonded", executor)
    assert res["answer"]["effect"] == "rolling_resistance_unbonded", res["answer"]["why"]
    assert res["answer"]["confirmed"] is True


def test_a_null_twin_of_the_engine_names_no_effect(tmp_path, executor):
    res = diagnosed_twin(tmp_path, None, executor)
    assert res["answer"]["effect"] is None, res["answer"]["why"]
