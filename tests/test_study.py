"""Study files: the shipped studies, the spec, shear tests, and every malformed case."""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml

from calib.shear import Effects, ShearTest
from calib.errors import StudyError
from calib.fidelity import PRESETS
from calib.study import (
    Dimension,
    LabPoint,
    MoistureCase,
    ParameterSpace,
    Study,
    load_study,
    study_from_dict,
)
from tests.files import tree

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "studies"

# Tables 1 and 2 of the paper, typed in from the paper (not from the CSV files)
TABLE1 = {  # moisture: (density, friction, timestep_us)
    11.2: (1379, 42.2, 4.7),
    16.1: (1388, 42.1, 4.8),
    18.7: (1393, 41.6, 4.8),
    23.6: (1402, 40.5, 4.9),
    24.1: (1403, 38.7, 4.9),
    28.2: (1410, 37.5, 5.0),
}
LOADS = (11.96, 19.61, 29.42)
TABLE2_MEASURED = {
    11.2: (14.42, 17.42, 25.47),
    16.1: (14.42, 18.61, 24.86),
    18.7: (12.58, 17.78, 25.06),
    23.6: (11.97, 17.11, 24.11),
    24.1: (10.19, 16.25, 22.89),
    28.2: (10.31, 15.19, 21.97),
}


@pytest.fixture
def base() -> dict[str, Any]:
    """The quick study as a dict (lab data as CSV paths relative to the file)."""
    return yaml.safe_load((STUDIES / "quick.yaml").read_text())


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    shutil.copytree(STUDIES / "data", tmp_path / "data")
    return tmp_path


def write(folder: Path, data: Any, name: str = "study.yaml") -> Path:
    path = folder / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def inline_lab() -> dict[str, Any]:
    return {
        "moistures": [
            {
                "moisture_pct": x,
                "particle_density_kg_m3": rho,
                "particle_friction_angle_deg": phi,
                "timestep_us": dt,
                "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in zip(LOADS, TABLE2_MEASURED[x])],
            }
            for x, (rho, phi, dt) in TABLE1.items()
        ]
    }


# --------------------------------------------------------------------------- shipped studies


@pytest.mark.parametrize("fname, preset, cohesion_range", [("hulled_millet.yaml", "paper", (1e3, 1e6)),
                                                            ("quick.yaml", "quick+custom", (2e3, 2e5))])
def test_shipped_studies_hold_the_papers_tables(fname: str, preset: str, cohesion_range) -> None:
    study = load_study(STUDIES / fname)
    assert [c.moisture_pct for c in study.moistures] == sorted(TABLE1)
    for case in study.moistures:
        rho, phi, dt = TABLE1[case.moisture_pct]
        assert case.density_kg_m3 == rho
        assert case.friction_deg == phi
        assert case.timestep_s == pytest.approx(dt * 1e-6, rel=1e-12)
        assert [p.normal_stress_kpa for p in case.points] == list(LOADS)
        assert [p.tau_kpa for p in case.points] == list(TABLE2_MEASURED[case.moisture_pct])
    assert study.backend.fidelity.name == preset
    assert study.parameters.names == ["cohesion_pa", "eta"]
    coh = study.parameters.dimension("cohesion_pa")
    assert (coh.low, coh.high, coh.scale) == (*cohesion_range, "log")
    assert study.particle.diameter_mm == 1.8 and study.particle.young_pa == 20e6
    assert study.wall.friction_deg == 40.1 and study.wall.young_pa == 200e9
    assert study.box.area_mm2 == 3600.0
    assert study.damping == 0.5
    assert study.objective == "mean"
    assert study.storage_url == f"sqlite:///{(STUDIES / fname).with_suffix('.db')}"


def test_quick_study_budget_and_fidelity() -> None:
    study = load_study(STUDIES / "quick.yaml")
    assert (study.optimizer.initial_points, study.optimizer.budget) == (3, 6)
    assert study.optimizer.share_moistures and study.optimizer.surrogate == "tau"
    assert study.backend.replicates == 6 and study.validation.samples == 3
    # no apparatus speed/distance: the fidelity's own apply, deposited to 1e-2 (benchmarks/noise.txt), inertia
    # scaled by 400 (benchmarks/mass_scale.txt), the shear stepped at 0.8 x Eq. 23 and the deposition at 0.5
    # (benchmarks/mass_scale-dt.txt)
    assert study.fidelity == dataclasses.replace(PRESETS["quick"], name="quick+custom", deposit_unbalanced=1e-2, mass_scale=400.0,
                                                 timestep_factor=0.8, deposit_timestep_factor=0.5)


def test_paper_study_apparatus_matches_the_paper() -> None:
    study = load_study(STUDIES / "hulled_millet.yaml")
    assert study.fidelity.shear_speed_mm_s == 1.0
    assert study.fidelity.shear_distance_mm == 6.0
    assert study.optimizer.budget == 30


def test_loading_writes_nothing(tmp_path: Path, base: dict) -> None:
    shutil.copytree(STUDIES / "data", tmp_path / "data")
    path = write(tmp_path, base)
    before = tree(tmp_path)
    study = load_study(path)
    assert tree(tmp_path) == before
    assert study.storage_url == f"sqlite:///{tmp_path.resolve() / 'study.db'}"


# --------------------------------------------------------------------------- spec


def test_spec_is_stable_and_excludes_run_settings(workdir: Path, base: dict) -> None:
    a = load_study(write(workdir, base))
    b = load_study(write(workdir, base), storage_url="sqlite:///elsewhere.db", budget=99)
    assert b.optimizer.budget == 99 and b.storage_url != a.storage_url
    changed = copy.deepcopy(base)
    changed["executor"] = {"kind": "dask", "address": "tcp://127.0.0.1:8786"}
    changed["storage"] = "sqlite:///other.db"
    changed["description"] = "another text"
    changed["optimizer"]["budget"] = 3
    c = load_study(write(workdir, changed))
    assert a.spec() == b.spec() == c.spec()
    assert a.spec_hash() == b.spec_hash() == c.spec_hash()
    spec = a.spec()
    assert "budget" not in spec["optimizer"]
    assert "storage" not in spec and "storage_url" not in spec and "executor" not in spec
    # lab data inlined, no file names
    assert "hulled_millet" not in json.dumps(spec) and len(spec["moistures"]) == 6


@pytest.mark.parametrize(
    "change",
    [
        lambda d: d["parameters"]["cohesion_pa"].update(high=2.0e6),
        lambda d: d["optimizer"].update(seed=1),
        lambda d: d["backend"].update(fidelity="smoke"),
        lambda d: d["apparatus"].update(damping=0.3),
        lambda d: d.update(objective="max"),
        lambda d: d["lab"].update(moisture_pct=[11.2]),
    ],
)
def test_spec_changes_with_what_changes_results(workdir: Path, base: dict, change: Callable) -> None:
    changed = copy.deepcopy(base)
    change(changed)
    assert load_study(write(workdir, base)).spec_hash() != load_study(write(workdir, changed, "b.yaml")).spec_hash()


def test_inline_and_csv_lab_data_give_the_same_spec(workdir: Path, base: dict) -> None:
    inline = copy.deepcopy(base)
    inline["lab"] = inline_lab()
    a = load_study(write(workdir, base))
    b = load_study(write(workdir, inline, "inline.yaml"))
    assert a.moistures == b.moistures
    assert a.spec() == b.spec()


def test_study_from_dict_resolves_against_base_dir(workdir: Path, base: dict) -> None:
    study = study_from_dict(base, base_dir=workdir)
    assert study.path is None
    assert len(study.moistures) == 6
    assert study.storage_url == f"sqlite:///{workdir.resolve() / 'quick.db'}"


def test_moisture_subset_and_lookup(workdir: Path, base: dict) -> None:
    base["lab"]["moisture_pct"] = [16.1, 11.2]
    study = load_study(write(workdir, base))
    assert [c.moisture_pct for c in study.moistures] == [11.2, 16.1]
    assert study.moisture(16.1).density_kg_m3 == 1388
    with pytest.raises(StudyError, match="no moisture content 18.7"):
        study.moisture(18.7)


def test_relative_sqlite_storage_resolves_beside_the_study(workdir: Path, base: dict) -> None:
    base["storage"] = "sqlite:///runs/db.sqlite"
    study = load_study(write(workdir, base))
    assert study.storage_url == f"sqlite:///{workdir.resolve() / 'runs' / 'db.sqlite'}"
    base["storage"] = "postgresql://user:pw@db.example/calib"
    assert load_study(write(workdir, base)).storage_url == "postgresql://user:pw@db.example/calib"


# --------------------------------------------------------------------------- shear tests


def test_shear_test_builds_the_material_of_each_moisture(workdir: Path, base: dict) -> None:
    study = load_study(STUDIES / "hulled_millet.yaml")
    values = {"cohesion_pa": 2.5e4, "eta": 0.05}
    for case in study.moistures:
        test = study.shear_test(case, 19.61, values)
        assert isinstance(test, ShearTest)
        rho, phi, dt = TABLE1[case.moisture_pct]
        assert test.particle.density_kg_m3 == rho
        assert test.particle.friction_deg == phi
        assert test.timestep_s == pytest.approx(dt * 1e-6)
        assert test.particle.cohesion_normal_pa == test.particle.cohesion_shear_pa == 2.5e4
        assert test.particle.eta_roll == test.particle.eta_twist == 0.05
        assert test.particle.young_pa == 20e6 and test.particle.diameter_mm == 1.8
        assert test.normal_stress_kpa == 19.61
        assert test.damping == 0.5 and test.wall == study.wall and test.box == study.box
        assert test.fidelity.name == "paper"
    # common random numbers: one sample seed whatever the candidate
    t1 = study.shear_test(study.moistures[0], 11.96, values)
    t2 = study.shear_test(study.moistures[0], 11.96, {"cohesion_pa": 1e3, "eta": 0.3})
    assert t1.seed == t2.seed and t1.key() != t2.key()
    assert [t.normal_stress_kpa for t in study.shear_tests(study.moistures[0], values)] == list(LOADS)


def test_fidelity_timestep_leaves_dt_to_the_engine() -> None:
    study = load_study(STUDIES / "quick.yaml")
    test = study.shear_test(study.moistures[0], 11.96, {"cohesion_pa": 1e4, "eta": 0.1})
    assert test.timestep_s is None
    assert test.fidelity == dataclasses.replace(PRESETS["quick"], name="quick+custom", deposit_unbalanced=1e-2, mass_scale=400.0,
                                                timestep_factor=0.8, deposit_timestep_factor=0.5)


def test_untied_parameters(workdir: Path, base: dict) -> None:
    base["parameters"] = {
        "tie_cohesion": False,
        "tie_eta": False,
        "cohesion_normal_pa": {"low": 1e3, "high": 1e6, "scale": "log"},
        "cohesion_shear_pa": {"low": 1e3, "high": 1e5, "scale": "log"},
        "eta_roll": {"low": 0.0, "high": 0.3},
        "eta_twist": 0.02,
    }
    study = load_study(write(workdir, base))
    assert study.parameters.names == ["cohesion_normal_pa", "cohesion_shear_pa", "eta_roll"]
    assert study.parameters.dimension("eta_roll").scale == "linear"
    values = {"cohesion_normal_pa": 5e4, "cohesion_shear_pa": 2e4, "eta_roll": 0.1}
    p = study.shear_test(study.moistures[1], 29.42, values).particle
    assert (p.cohesion_normal_pa, p.cohesion_shear_pa, p.eta_roll, p.eta_twist) == (5e4, 2e4, 0.1, 0.02)
    with pytest.raises(StudyError, match="lacks parameter"):
        study.parameters.material_overrides({"cohesion_normal_pa": 1.0})
    with pytest.raises(StudyError, match="unknown parameter"):
        study.parameters.material_overrides({**values, "eta": 0.1})


def test_fixed_eta_is_not_searched(workdir: Path, base: dict) -> None:
    base["parameters"]["eta"] = 0.05
    study = load_study(write(workdir, base))
    assert study.parameters.names == ["cohesion_pa"]
    p = study.shear_test(study.moistures[0], 11.96, {"cohesion_pa": 1e4}).particle
    assert p.eta_roll == p.eta_twist == 0.05


def test_parameter_space_direct() -> None:
    space = ParameterSpace((Dimension("cohesion_pa", 1e3, 1e6, "log"), Dimension("eta", 0.0, 0.3, "linear")))
    assert space.material_overrides({"cohesion_pa": 7.0, "eta": 0.2}) == {
        "cohesion_normal_pa": 7.0,
        "cohesion_shear_pa": 7.0,
        "eta_roll": 0.2,
        "eta_twist": 0.2,
    }


def test_young_modulus_moisture_effect(workdir: Path, base: dict) -> None:
    base["effects"] = {"young_modulus_moisture": {"reference_pct": 18.7, "slope_pa_per_pct": -5.0e5}}
    study = load_study(write(workdir, base))
    for case in study.moistures:
        assert case.young_pa == pytest.approx(20e6 - 5e5 * (case.moisture_pct - 18.7))
        assert study.shear_test(case, 11.96, {"cohesion_pa": 1e4, "eta": 0.1}).particle.young_pa == case.young_pa
    base["effects"]["young_modulus_moisture"]["slope_pa_per_pct"] = -3.0e6  # 20 MPa - 3 MPa * 9.5 < 0
    with pytest.raises(StudyError, match=r"effects\.young_modulus_moisture gives young_pa .* at moisture_pct 28\.2"):
        load_study(write(workdir, base))


def test_effects_pass_through(workdir: Path, base: dict) -> None:
    base["effects"] = {"bond_reformation": True, "rolling_stiffness_basis": "kn", "wall_friction_deg": 20}
    study = load_study(write(workdir, base))
    assert study.effects == Effects(bond_reformation=True, rolling_stiffness_basis="kn", wall_friction_deg=20.0)
    assert study.shear_test(study.moistures[0], 11.96, {"cohesion_pa": 1e4, "eta": 0.1}).effects == study.effects


def test_with_overrides(workdir: Path, base: dict) -> None:
    study = load_study(write(workdir, base))
    s2 = study.with_overrides(budget=3, workers=1, fidelity="smoke")
    assert (s2.optimizer.budget, s2.executor.workers, s2.backend.fidelity.name) == (3, 1, "smoke")
    assert s2.optimizer.initial_points == study.optimizer.initial_points
    with pytest.raises(StudyError, match="did you mean 'budget'"):
        study.with_overrides(budgte=3)
    with pytest.raises(StudyError, match=r"optimizer\.budget must be >= 1, got 0"):
        study.with_overrides(budget=0)


def test_budget_below_initial_points_is_allowed(workdir: Path, base: dict) -> None:
    base["optimizer"].update(initial_points=8, budget=3)
    study = load_study(write(workdir, base))
    assert (study.optimizer.initial_points, study.optimizer.budget) == (8, 3)


# --------------------------------------------------------------------------- malformed files


def _set(path: str, value: Any) -> Callable[[dict], None]:
    """Mutator setting a dotted path (list indices as numbers) to value; DELETE removes it."""

    def apply(d: dict) -> None:
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        node: Any = d
        for k in keys[:-1]:
            node = node[k]
        if value is DELETE:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value

    return apply


DELETE = object()


def _inline(mutate: Callable[[dict], None]) -> Callable[[dict], None]:
    def apply(d: dict) -> None:
        d["lab"] = inline_lab()
        mutate(d)

    return apply


MALFORMED = [
    # (id, mutator, fragments the one-line message must contain)
    ("unknown-top", _set("objectve", "mean"), ["unknown key objectve", "did you mean 'objective'?"]),
    ("unknown-nested", _set("parameters.cohesion_pa.scal", "log"), ["unknown key parameters.cohesion_pa.scal", "did you mean 'scale'?"]),
    ("unknown-apparatus", _set("apparatus.dampng", 0.5), ["apparatus.dampng", "did you mean 'damping'?"]),
    ("material-density", _set("material.density_kg_m3", 1400), ["material.density_kg_m3 is not allowed here", "per moisture"]),
    ("missing-name", _set("name", DELETE), ["name is required but missing"]),
    ("missing-parameters", _set("parameters", DELETE), ["parameters is required but missing"]),
    ("missing-young", _set("material.young_pa", DELETE), ["material.young_pa is required but missing"]),
    ("missing-cohesion", _set("parameters.cohesion_pa", DELETE), ["parameters.cohesion_pa is required but missing"]),
    ("missing-fidelity", _set("backend.fidelity", DELETE), ["backend.fidelity is required but missing"]),
    ("missing-high", _set("parameters.eta.high", DELETE), ["parameters.eta.high is required but missing"]),
    ("type-young", _set("material.young_pa", "stiff"), ["material.young_pa must be a number, got 'stiff'"]),
    ("type-material", _set("material", [1, 2]), ["material must be a mapping", "got a list"]),
    ("type-tie", _set("parameters.tie_eta", "yes"), ["parameters.tie_eta must be true or false"]),
    ("type-budget", _set("optimizer.budget", 2.5), ["optimizer.budget must be an integer, got float 2.5"]),
    ("type-workers", _set("executor.workers", "two"), ["executor.workers must be an integer"]),
    ("type-moistures", _inline(_set("lab.moistures", {"a": 1})), ["lab.moistures must be a list"]),
    ("negative-load", _inline(_set("lab.moistures.2.points.0.normal_stress_kpa", -3)),
     ["lab.moistures[2].points[0].normal_stress_kpa must be > 0, got -3"]),
    ("zero-load", _inline(_set("lab.moistures.0.points.1.normal_stress_kpa", 0)),
     ["lab.moistures[0].points[1].normal_stress_kpa must be > 0, got 0"]),
    ("zero-tau", _inline(_set("lab.moistures.0.points.1.tau_kpa", 0)), ["lab.moistures[0].points[1].tau_kpa must be > 0, got 0"]),
    ("no-points", _inline(_set("lab.moistures.3.points", [])), ["lab.moistures[3].points", "without lab data"]),
    ("same-load-twice", _inline(_set("lab.moistures.0.points.1.normal_stress_kpa", 11.96)),
     ["lab.moistures[0].points has two points at normal_stress_kpa 11.96"]),
    ("duplicate-moisture", _inline(_set("lab.moistures.1.moisture_pct", 11.2)), ["lab.moistures gives moisture_pct 11.2 twice"]),
    ("zero-timestep", _inline(_set("lab.moistures.4.timestep_us", 0)), ["lab.moistures[4].timestep_us must be > 0, got 0"]),
    ("friction-90", _inline(_set("lab.moistures.0.particle_friction_angle_deg", 95)),
     ["lab.moistures[0].particle_friction_angle_deg must be an angle in degrees below 90, got 95"]),
    ("inline-and-csv", lambda d: d["lab"].update(inline_lab()), ["lab gives both inline moistures and CSV file(s)"]),
    ("no-lab-data", _set("lab", {}), ["lab needs the lab data"]),
    ("missing-shear-csv-key", _set("lab.shear_strength", DELETE), ["lab.shear_strength is required but missing"]),
    ("subset-absent", _set("lab.moisture_pct", [11.2, 30.0]),
     ["lab.moisture_pct[1] is 30 but the lab data have no such moisture content", "11.2, 16.1"]),
    ("subset-twice", _set("lab.moisture_pct", [11.2, 11.2]), ["lab.moisture_pct[1] names moisture 11.2 twice"]),
    ("low-above-high", _set("parameters.cohesion_pa", {"low": 1e6, "high": 1e3, "scale": "log"}),
     ["parameters.cohesion_pa needs low < high, got low 1e+06 >= high 1000"]),
    ("low-equals-high", _set("parameters.eta", {"low": 0.1, "high": 0.1}), ["parameters.eta needs low < high"]),
    ("log-zero", _set("parameters.cohesion_pa.low", 0.0), ["parameters.cohesion_pa.low must be > 0 on a log scale, got 0"]),
    ("negative-bound", _set("parameters.eta.low", -0.1), ["parameters.eta.low must be >= 0, got -0.1"]),
    ("bad-scale", _set("parameters.eta.scale", "logarithmic"), ["parameters.eta.scale must be one of log, linear, got 'logarithmic'"]),
    ("untied-leftover", _set("parameters.tie_cohesion", False), ["parameters.cohesion_pa is only used with tie_cohesion: true"]),
    ("all-fixed", lambda d: d["parameters"].update(cohesion_pa=1e4, eta=0.05), ["parameters fixes every parameter"]),
    ("objective", _set("objective", "median"), ["objective must be one of mean, max, rms, got 'median'"]),
    ("acquisition", _set("optimizer.acquisition", "ei"), ["optimizer.acquisition must be one of gp_hedge, EI, LCB, PI, got 'ei'; did you mean 'EI'?"]),
    ("random-generator", _set("optimizer.initial_point_generator", "random"), ["optimizer.initial_point_generator", "resume"]),
    ("budget-zero", _set("optimizer.budget", 0), ["optimizer.budget must be >= 1, got 0"]),
    ("initial-zero", _set("optimizer.initial_points", 0), ["optimizer.initial_points must be >= 1, got 0"]),
    ("backend-name", _set("backend.name", "dme"), ["backend.name must be one of dem, yade, got 'dme'", "did you mean 'dem'?"]),
    ("fidelity-preset", _set("backend.fidelity", "fast"), ["backend.fidelity: unknown preset 'fast'", "expected one of smoke, quick, medium"]),
    ("fidelity-field", _set("backend.fidelity", {"preset": "quick", "box_scal": 0.4}),
     ["backend.fidelity.box_scal: unknown fidelity field", "did you mean 'box_scale'?"]),
    ("fidelity-value", _set("backend.fidelity", {"preset": "quick", "box_scale": -1}), ["backend.fidelity.box_scale must be > 0, got -1"]),
    ("timestep-source", _set("backend.timestep", "table"), ["backend.timestep must be one of lab, fidelity"]),
    ("threads-zero", _set("backend.threads", 0), ["backend.threads must be >= 1, got 0"]),
    ("timeout-zero", _set("backend.timeout_s", 0), ["backend.timeout_s must be > 0, got 0"]),
    ("executor-kind", _set("executor.kind", "slurm"), ["executor.kind must be one of local, dask, got 'slurm'"]),
    ("address-local", _set("executor.address", "tcp://h:8786"), ["executor.address applies to kind 'dask' only", "remove address or set kind: dask"]),
    ("storage-url", _set("storage", "not a url"), ["storage must be an SQLAlchemy URL"]),
    ("name-chars", _set("name", "my study/1"), ["name must not hold control characters, '/'"]),
    ("damping-1", _set("apparatus.damping", 1.0), ["apparatus.damping must be in [0, 1)"]),
    ("std-too-big", _set("material.diameter_std_mm", 1.0), ["material.diameter_std_mm must be < diameter_mm / 2"]),
    ("effects-basis", _set("effects", {"rolling_stiffness_basis": "kt"}), ["effects.rolling_stiffness_basis must be one of ks, kn"]),
    ("effects-unknown", _set("effects", {"bond_reform": True}), ["unknown key effects.bond_reform", "did you mean 'bond_reformation'?"]),
    ("replicates-zero", _set("backend.replicates", 0), ["backend.replicates must be >= 1, got 0"]),
    ("replicates-text", _set("backend.replicates", "two"), ["backend.replicates must be an integer"]),
    ("peak-window-wide", _set("peak", {"statistic": "smoothed", "window_mm": 50.0}),
     ["peak.window_mm is 50 mm, not below the shear distance", "give a narrower window"]),
    ("peak-window-without-smoothing", _set("peak", {"window_mm": 0.5}), ["peak.window_mm applies to statistic: smoothed only"]),
    ("peak-statistic", _set("peak", {"statistic": "mean"}), ["peak.statistic must be one of max, smoothed"]),
    ("validation-zero", _set("validation", {"samples": 0}), ["validation.samples must be >= 1, got 0"]),
    ("share-text", _set("optimizer.share_moistures", "yes"), ["optimizer.share_moistures must be"]),
    ("surrogate-choice", _set("optimizer.surrogate", "taus"), ["optimizer.surrogate must be one of objective, tau, got 'taus'"]),
    ("refine-same-box", _set("optimizer.refine", {"fidelity": "quick", "trials": 2}),
     ["optimizer.refine.fidelity has box_scale 0.35, not larger than backend.fidelity's 0.35"]),
    ("refine-smaller-box", _set("optimizer.refine", {"fidelity": "smoke", "trials": 2}),
     ["optimizer.refine.fidelity has box_scale 0.25, not larger than backend.fidelity's 0.35"]),
    ("refine-trials-zero", _set("optimizer.refine", {"fidelity": "medium", "trials": 0}),
     ["optimizer.refine.trials must be >= 1, got 0"]),
    ("refine-trials-missing", _set("optimizer.refine", {"fidelity": "medium"}), ["optimizer.refine.trials is required"]),
    ("refine-fidelity-missing", _set("optimizer.refine", {"trials": 2}), ["optimizer.refine.fidelity is required"]),
    ("refine-preset", _set("optimizer.refine", {"fidelity": "huge", "trials": 2}),
     ["optimizer.refine.fidelity: unknown preset 'huge'"]),
    ("refine-key", _set("optimizer.refine", {"fidelity": "medium", "trial": 2}),
     ["unknown key optimizer.refine.trial", "did you mean 'trials'?"]),
]


@pytest.mark.parametrize("mutate, fragments", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_study_is_refused_with_a_one_line_message(
    workdir: Path, base: dict, mutate: Callable[[dict], None], fragments: list[str]
) -> None:
    data = copy.deepcopy(base)
    mutate(data)
    path = write(workdir, data)
    before = tree(workdir)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: "), msg
    for fragment in fragments:
        assert fragment in msg, msg
    assert tree(workdir) == before


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("name: [unclosed\n", "not valid YAML"),
        ("name: a\n  bad: indentation\n", "not valid YAML"),
        ("- just\n- a list\n", "the top level must be a mapping"),
        ("just a sentence\n", "the top level must be a mapping"),
        ("", "the file is empty"),
    ],
)
def test_not_a_study_file(tmp_path: Path, text: str, fragment: str) -> None:
    path = write(tmp_path, text)
    before = tree(tmp_path)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(path)) and fragment in msg, msg
    assert tree(tmp_path) == before


def test_duplicate_key_is_refused(workdir: Path) -> None:
    text = (STUDIES / "quick.yaml").read_text().replace("  budget: 6\n", "  budget: 6\n  budget: 20\n")
    path = write(workdir, text)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: not valid YAML: key 'budget' is given twice"), msg
    assert "line" in msg


def test_yaml_numbers_without_a_dot_and_fidelity_overrides(workdir: Path) -> None:
    # PyYAML reads 1e6 (no dot) as a string; the loader takes it as the number it means
    text = (STUDIES / "quick.yaml").read_text()
    text = text.replace("{low: 2.0e3, high: 2.0e5, scale: log}", "{low: 1e3, high: 1e6, scale: log}")
    fid = "fidelity: {preset: quick, deposit_unbalanced: 1.0e-2, mass_scale: 400, timestep_factor: 0.8, deposit_timestep_factor: 0.5}"
    assert fid in text
    text = text.replace(fid, "fidelity: {preset: quick, box_scale: 0.4}")
    study = load_study(write(workdir, text))
    dim = study.parameters.dimension("cohesion_pa")
    assert (dim.low, dim.high) == (1e3, 1e6)
    assert study.backend.fidelity == dataclasses.replace(PRESETS["quick"], name="quick+custom", box_scale=0.4)


def test_missing_study_file(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="study file not found"):
        load_study(tmp_path / "nope.yaml")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_given_as_the_study_file_is_refused_as_a_folder(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="is a folder; give the study file") as err:
        load_study(tmp_path)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_a_name_too_long_for_the_system_is_not_found(workdir: Path, base: dict) -> None:
    # os.stat raises ENAMETOOLONG for a path component over 255 bytes; Path.is_file lets it through
    with pytest.raises(StudyError, match="study file not found"):
        load_study(workdir / ("x" * 300 + ".yaml"))
    base["lab"]["materials"] = "x" * 300 + ".csv"
    with pytest.raises(StudyError, match="not found") as err:
        load_study(write(workdir, base))
    assert "lab.materials" in str(err.value) and "\n" not in str(err.value)


# --------------------------------------------------------------------------- malformed CSV data


def _csv_case(workdir: Path, base: dict, which: str, text: str) -> str:
    (workdir / "data" / f"hulled_millet_{which}.csv").write_text(text)
    path = write(workdir, base)
    before = tree(workdir)
    with pytest.raises(StudyError) as err:
        load_study(path)
    assert tree(workdir) == before
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: lab."), msg
    return msg


def test_csv_file_missing(workdir: Path, base: dict) -> None:
    base["lab"]["materials"] = "data/absent.csv"
    path = write(workdir, base)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert "lab.materials (data/absent.csv)" in msg and str(workdir / "data" / "absent.csv") in msg and "not found" in msg


def test_csv_wrong_columns(workdir: Path, base: dict) -> None:
    msg = _csv_case(workdir, base, "shear_strength", "moisture_pct,sigma,tau\n11.2,11.96,14.42\n")
    assert "lacks column(s) normal_stress_kpa, tau_measured_kpa" in msg and "found moisture_pct, sigma, tau" in msg


def test_csv_bad_value_names_line_and_column(workdir: Path, base: dict) -> None:
    text = (STUDIES / "data" / "hulled_millet_materials.csv").read_text().replace("4.9\n", "0\n", 1)
    msg = _csv_case(workdir, base, "materials", text)
    assert "lab.materials (data/hulled_millet_materials.csv) line 5: timestep_us must be > 0, got 0" in msg


def test_csv_negative_load(workdir: Path, base: dict) -> None:
    text = (STUDIES / "data" / "hulled_millet_shear_strength.csv").read_text().replace("16.1,19.61", "16.1,-19.61")
    msg = _csv_case(workdir, base, "shear_strength", text)
    assert "line 6: normal_stress_kpa must be > 0, got -19.61" in msg


def test_csv_moisture_without_shear_rows(workdir: Path, base: dict) -> None:
    text = (STUDIES / "data" / "hulled_millet_materials.csv").read_text() + "30.0,1420,36.0,5.0\n"
    msg = _csv_case(workdir, base, "materials", text)
    assert "moisture_pct 30 has no shear-strength rows (a moisture without lab data)" in msg
    # leaving it out of the calibrated subset is fine
    base["lab"]["moisture_pct"] = [11.2]
    assert [c.moisture_pct for c in load_study(write(workdir, base)).moistures] == [11.2]
    base["lab"]["moisture_pct"] = [30.0]
    with pytest.raises(StudyError, match=r"lab\.moisture_pct selects moisture_pct 30, which has no shear-strength rows"):
        load_study(write(workdir, base))


def test_csv_shear_rows_without_material(workdir: Path, base: dict) -> None:
    text = (STUDIES / "data" / "hulled_millet_shear_strength.csv").read_text() + "31.0,11.96,9.0,,\n"
    msg = _csv_case(workdir, base, "shear_strength", text)
    assert "moisture_pct 31 has shear-strength rows but no row in lab.materials" in msg


def test_csv_duplicate_moisture(workdir: Path, base: dict) -> None:
    text = (STUDIES / "data" / "hulled_millet_materials.csv").read_text() + "11.2,1379,42.2,4.7\n"
    msg = _csv_case(workdir, base, "materials", text)
    assert "gives moisture_pct 11.2 twice" in msg


def test_csv_timestep_column_optional(workdir: Path, base: dict) -> None:
    (workdir / "data" / "m.csv").write_text(
        "moisture_pct,particle_density_kg_m3,particle_friction_angle_deg\n11.2,1379,42.2\n"
    )
    base["lab"].update(materials="data/m.csv", moisture_pct=11.2)
    base["backend"].pop("shared_samples_moisture_pct")  # its 23.6 % is not in these lab data
    case = load_study(write(workdir, base)).moistures[0]
    assert case == MoistureCase(11.2, 1379.0, 42.2, None, tuple(LabPoint(s, t) for s, t in zip(LOADS, TABLE2_MEASURED[11.2])))


def test_study_is_frozen() -> None:
    study = load_study(STUDIES / "quick.yaml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        study.name = "x"  # type: ignore[misc]
    assert isinstance(study, Study)


def test_defaults_of_replicates_and_peak_leave_the_spec_hash_of_older_studies(workdir: Path, base: dict) -> None:
    base["backend"].pop("replicates")
    plain = load_study(write(workdir, base))
    assert "replicates" not in plain.spec()["backend"] and "peak" not in plain.spec()
    data = copy.deepcopy(base)
    data["backend"]["replicates"] = 1
    data["peak"] = {"statistic": "max"}
    data["validation"] = {"samples": 5}
    assert load_study(write(workdir, data)).spec_hash() == plain.spec_hash()
    data["backend"]["replicates"] = 2
    assert load_study(write(workdir, data)).spec_hash() != plain.spec_hash()


def test_the_default_surrogate_leaves_the_spec_hash_of_older_studies(workdir: Path, base: dict) -> None:
    base["optimizer"].pop("surrogate", None)
    plain = load_study(write(workdir, base))
    assert plain.optimizer.surrogate == "objective" and "surrogate" not in plain.spec()["optimizer"]
    data = copy.deepcopy(base)
    data["optimizer"]["surrogate"] = "objective"
    assert load_study(write(workdir, data)).spec_hash() == plain.spec_hash()
    data["optimizer"]["surrogate"] = "tau"
    tau = load_study(write(workdir, data))
    assert tau.optimizer.surrogate == "tau" and tau.spec_hash() != plain.spec_hash()


def test_effect_fields_added_later_leave_the_spec_hash_of_older_studies(workdir: Path, base: dict) -> None:
    base.pop("effects", None)
    plain = load_study(write(workdir, base))
    # the effects an older store hashed: the six fields that existed before deposit_friction_deg
    older = {"bond_reformation", "rolling_stiffness_basis", "twist_limit_basis", "wall_friction_deg",
             "consolidation_cohesion", "rolling_resistance_unbonded"}
    assert set(plain.spec()["effects"]) == older
    data = copy.deepcopy(base)
    data["effects"] = {"deposit_friction_deg": 20}
    denser = load_study(write(workdir, data, "b.yaml"))
    assert denser.effects.deposit_friction_deg == 20.0
    assert denser.spec()["effects"]["deposit_friction_deg"] == 20.0
    assert denser.spec_hash() != plain.spec_hash()
    # consolidation cohesion changed its rule (end of loading, not bonding): a study with it on gets a new hash
    data["effects"] = {"consolidation_cohesion": 0.2}
    assert load_study(write(workdir, data, "c.yaml")).spec()["effects"]["consolidation_at"] == "end_of_loading"
