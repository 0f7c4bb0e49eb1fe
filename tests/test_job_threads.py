"""``backend.threads: auto``: a job takes the cores its executor leaves it (issue 9, item 5).

threads = max(1, cores // workers): a pool that fills the cores keeps one
thread per process, a single worker (one big run) gets every core. The test
key never depends on threads.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from calib import jobs
from calib.errors import StudyError
from calib.executors import CORES_PER_JOB_ENV, LocalExecutor, available_cores, cores_per_job
from calib.fidelity import PRESETS
from calib.shear import ParticleMaterial, ShearTest
from calib.study import json_schema, load_study
from calib.study.specs import THREADS_AUTO

ROOT = Path(__file__).resolve().parents[1]


def moisture(x: float) -> dict:
    return {"moisture_pct": x, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6, "timestep_us": 4.8,
            "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in ((11.96, 12.58), (19.61, 17.78), (29.42, 25.06))]}


def study_doc(threads: Any) -> dict:
    d = yaml.safe_load((ROOT / "studies" / "quick.yaml").read_text())
    d["lab"] = {"moistures": [moisture(18.7)]}
    d["backend"].pop("shared_samples_moisture_pct", None)  # the main job's 23.6 % is not in these lab data
    d["backend"]["threads"] = threads
    return d


def write(folder: Path, doc: dict) -> Path:
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_threads_auto_reaches_the_shear_test_and_leaves_its_key_alone(tmp_path: Path) -> None:
    auto = load_study(write(tmp_path, study_doc("auto")))
    assert auto.backend.threads == THREADS_AUTO
    fixed = load_study(write(tmp_path, study_doc(1)))
    case = auto.moistures[0]
    values = {d.name: d.low for d in auto.parameters.dimensions}
    a = auto.shear_test(case, 19.61, values)
    b = fixed.shear_test(case, 19.61, values)
    assert a.threads == THREADS_AUTO and b.threads == 1
    assert a.key() == b.key()
    assert auto.spec() == fixed.spec()  # the study's identity ignores threads too


@pytest.mark.parametrize("bad, message", [
    ("many", "backend.threads must be an integer >= 1 or auto, got 'many'"),
    ("Auto", "backend.threads must be an integer >= 1 or auto, got 'Auto'"),
    (0, "backend.threads must be >= 1, got 0"),
    (1.5, "backend.threads must be an integer"),
])
def test_bad_threads_are_refused_in_one_line_naming_the_field(tmp_path: Path, bad: Any, message: str) -> None:
    path = write(tmp_path, study_doc(bad))
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(StudyError) as err:
        load_study(path)
    text = str(err.value)
    assert message in text and "\n" not in text, text
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_the_schema_takes_auto_and_integers_only() -> None:
    validator = jsonschema.Draft202012Validator(json_schema())
    for good in ("auto", 1, 4):
        assert not list(validator.iter_errors(study_doc(good))), good
    for bad in ("many", 0, 1.5):
        assert list(validator.iter_errors(study_doc(bad))), bad


def test_job_threads_from_what_the_executor_says(monkeypatch: pytest.MonkeyPatch) -> None:
    assert jobs.job_threads(3) == 3  # an explicit count is kept
    monkeypatch.setenv(CORES_PER_JOB_ENV, "5")
    assert jobs.job_threads(THREADS_AUTO) == 5
    monkeypatch.delenv(CORES_PER_JOB_ENV)
    assert jobs.job_threads(THREADS_AUTO) == available_cores()  # in the coordinator's process: one run, every core


def test_cores_per_job_fills_the_machine_once() -> None:
    n = available_cores()
    assert cores_per_job(1) == n
    assert cores_per_job(n) == 1
    assert cores_per_job(4 * n) == 1
    assert cores_per_job(2) == max(1, n // 2)


@pytest.mark.parametrize("workers", [1, 2])
def test_local_workers_tell_their_jobs_the_cores_they_leave(workers: int) -> None:
    with LocalExecutor(workers=workers) as ex:
        job = ex.submit("threads", jobs.job_threads, THREADS_AUTO)
        assert ex.result(job) == max(1, available_cores() // workers)


@pytest.mark.slow  # a deposition and two runs in a worker: about a minute here
def test_an_auto_job_runs_the_engine_on_the_cores_left_to_it() -> None:
    """One worker on this machine: the DEM run reports every core as its threads (diagnostics), same curve as 1 thread."""
    from calib.backends.dem import DemBackend

    fid = dataclasses.replace(PRESETS["smoke"], shear_distance_mm=0.1)
    test = ShearTest(ParticleMaterial(), 19.61, fidelity=fid, seed=3)
    test = test.replace(packing=DemBackend().deposit(test))
    with LocalExecutor(workers=1) as ex:
        auto = ex.result(ex.submit("auto", jobs.run_shear, "dem", {}, test.replace(threads=THREADS_AUTO).to_dict(), None))
        one = ex.result(ex.submit("one", jobs.run_shear, "dem", {}, test.replace(threads=1).to_dict(), None))
    assert auto["ok"] and one["ok"], (auto, one)
    assert auto["result"]["diagnostics"]["threads"] == min(available_cores(), _numba_pool())
    assert one["result"]["diagnostics"]["threads"] == 1
    assert auto["result"]["shear_force_n"] == one["result"]["shear_force_n"]  # bit for bit


def _numba_pool() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)
