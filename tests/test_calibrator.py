"""The calibration loop against a closed-form backend double (tests/fakes.py).

The double makes these tests about the service: what is stored, resumed,
reused and failed. The physics of the real engine is tested beside it.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from calib.calibrator import Calibrator, Interrupted, deposit_test, run_study
from calib.errors import StudyConflict
from calib.shear import CONTACT_MODEL
from calib.export import PARAMETER_COLUMNS, calibration, fits_table, render
from calib.store import TrialStore
from calib.study import study_from_dict
from tests import fakes


pytestmark = pytest.mark.usefixtures("analytic_backend")  # tests/conftest.py


def make_study(tmp_path: Path, *, budget: int = 6, batch: int = 1, options: dict | None = None, moistures=(11.2, 18.7),
               objective: str = "mean", timeout_s: float = 600, backend: dict | None = None, extra: dict | None = None,
               select: list | None = None):
    cases = {
        11.2: (1379, 42.2, 4.7, [(11.96, 14.42), (19.61, 17.42), (29.42, 25.47)]),
        18.7: (1393, 41.6, 4.8, [(11.96, 12.58), (19.61, 17.78), (29.42, 25.06)]),
        28.2: (1410, 37.5, 5.0, [(11.96, 10.31), (19.61, 15.19), (29.42, 21.97)]),
    }
    data = {
        "name": "unit",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [
            {"moisture_pct": m, "particle_density_kg_m3": cases[m][0], "particle_friction_angle_deg": cases[m][1],
             "timestep_us": cases[m][2], "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in cases[m][3]]}
            for m in moistures]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "objective": objective,
        "optimizer": {"initial_points": 3, "budget": budget, "seed": 7, "batch_size": batch},
        "backend": {"name": "analytic", "fidelity": "smoke", "options": options or {}, "timeout_s": timeout_s,
                    **(backend or {})},
        "storage": "sqlite:///unit.db",
        **(extra or {}),
    }
    if select is not None:  # lab.moisture_pct: the moistures the study calibrates
        data["lab"]["moisture_pct"] = select
    tmp_path.mkdir(parents=True, exist_ok=True)
    return study_from_dict(data, base_dir=tmp_path, source="unit.yaml")


def trial_table(url: str, name: str = "unit"):
    with TrialStore(url, create=False) as store:
        sid = store.find_study(name).id
        return [(t.moisture_pct, t.number, t.state, tuple(sorted(t.params.items())), t.objective)
                for t in store.trials(sid)], store.runs(study_id=sid)


def test_calibrates_every_moisture_and_stores_each_run_once(tmp_path):
    study = make_study(tmp_path, budget=8)
    summaries = run_study(study, executor=fakes.InlineExecutor(slots=2))
    assert [s.complete for s in summaries] == [8, 8]
    trials, runs = trial_table(study.storage_url)
    assert len(trials) == 16 and all(t[2] == "COMPLETE" for t in trials)
    assert len(runs) == 16 * 3
    assert len({(r.trial_id, r.normal_stress_kpa) for r in runs}) == len(runs)
    # the Bayesian phase improves on the initial design for the closed-form response
    for m in (11.2, 18.7):
        objs = [t[4] for t in trials if t[0] == m]
        assert min(objs) <= min(objs[:3])
    # the whole curve is kept
    assert len(runs[0].result().shear_stress_kpa) == 31


def test_budget_extension_continues_the_same_sequence(tmp_path):
    a = make_study(tmp_path / "a", budget=6)
    run_study(a, executor=fakes.InlineExecutor())
    b = make_study(tmp_path / "b", budget=6)
    run_study(b, executor=fakes.InlineExecutor(), budget=3)
    run_study(b, executor=fakes.InlineExecutor(), budget=6)
    assert trial_table(a.storage_url)[0] == trial_table(b.storage_url)[0]


class _Interrupting(fakes.InlineExecutor):
    """Raises KeyboardInterrupt (as SIGINT would) at the n-th submission, before running it."""

    def __init__(self, after: int, slots: int = 1) -> None:
        super().__init__(slots)
        self.after = after

    def submit(self, key, fn, /, *args, **kwargs):
        if len(self.submitted) == self.after:
            raise KeyboardInterrupt
        return super().submit(key, fn, *args, **kwargs)


@pytest.mark.parametrize("after", [1, 4, 8])
def test_interrupt_then_resume_equals_uninterrupted(tmp_path, after):
    ref = make_study(tmp_path / "ref", budget=5)
    run_study(ref, executor=fakes.InlineExecutor())
    expected = trial_table(ref.storage_url)[0]
    fakes.CALLS.clear()

    study = make_study(tmp_path / "cut", budget=5)
    with pytest.raises(Interrupted, match="calib resume"):
        run_study(study, executor=_Interrupting(after))
    partial, _ = trial_table(study.storage_url)
    assert any(t[2] == "RUNNING" for t in partial) or after == 1
    run_study(study, executor=fakes.InlineExecutor(), require_existing=True)
    got, runs = trial_table(study.storage_url)
    assert got == expected
    assert len(fakes.CALLS) == len(set(fakes.CALLS)), "a finished run was recomputed"
    assert len(runs) == len({(r.trial_id, r.normal_stress_kpa) for r in runs}) == 2 * 5 * 3


def test_backend_failures_are_recorded_and_the_study_goes_on(tmp_path):
    study = make_study(tmp_path, budget=6, options={"fail_above_pa": 2e5, "nan_above_pa": 5e4})
    summaries = run_study(study, executor=fakes.InlineExecutor())
    trials, runs = trial_table(study.storage_url)
    assert len(trials) == 12
    failed = [t for t in trials if t[2] == "FAILED"]
    assert failed, "the design samples cohesions above both limits"
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        errors = [t.error for t in store.trials(sid) if t.state == "FAILED"]
    assert all(("blew the packing apart" in e) or ("not finite" in e) for e in errors)
    assert any(r.status == "FAILED" for r in runs)
    assert sum(s.complete + s.failed for s in summaries) == 12


def test_changed_spec_is_refused_naming_the_change(tmp_path):
    run_study(make_study(tmp_path, budget=2), executor=fakes.InlineExecutor())
    changed = make_study(tmp_path, budget=2, objective="max")
    with pytest.raises(StudyConflict, match="objective"):
        run_study(changed, executor=fakes.InlineExecutor())


def test_a_store_of_the_old_contact_model_is_refused_naming_the_model(tmp_path):
    # trials computed before calib.shear.CONTACT_MODEL existed (moments on every contact)
    # have a spec without "model": they must not be mixed with trials of the paper's model
    study = make_study(tmp_path, budget=2)
    old_spec = {k: v for k, v in study.spec().items() if k != "model"}
    import hashlib
    import json

    old_hash = hashlib.sha256(json.dumps(old_spec, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:32]
    with TrialStore(study.storage_url) as store:
        store.get_or_create_study(study.name, old_spec, old_hash)
    assert study.spec()["model"] == CONTACT_MODEL
    with pytest.raises(StudyConflict, match="model"):
        run_study(study, executor=fakes.InlineExecutor())


def test_a_second_coordinator_is_refused(tmp_path):
    study = make_study(tmp_path, budget=2)
    with TrialStore(study.storage_url) as store:
        sid = store.get_or_create_study(study.name, study.spec(), study.spec_hash())
        store.acquire_lock(sid, "*", "otherhost:1:abcd")
        with pytest.raises(StudyConflict, match="otherhost"):
            Calibrator(study, store, fakes.InlineExecutor()).run()


def test_one_sample_per_moisture_shared_by_all_candidates(tmp_path):
    study = make_study(tmp_path, budget=3)
    run_study(study, executor=fakes.InlineExecutor())
    case = study.moistures[0]
    key = deposit_test(study, case).key()
    with TrialStore(study.storage_url, create=False) as store:
        packing = store.load_sample(key)
    assert packing is not None and packing.count == 4
    # every test of that moisture carried the very same packing
    values = {"cohesion_pa": 1e4, "eta": 0.1}
    t1 = study.shear_test(case, 11.96, values, packing=packing)
    t2 = study.shear_test(case, 11.96, {"cohesion_pa": 2e4, "eta": 0.1}, packing=packing)
    assert t1.packing.digest() == t2.packing.digest() and t1.key() != t2.key()


def test_export_table_and_fits(tmp_path):
    study = make_study(tmp_path, budget=4, moistures=(11.2, 18.7, 28.2))
    run_study(study, executor=fakes.InlineExecutor())
    with TrialStore(study.storage_url, create=False) as store:
        cal = calibration(study, store, store.find_study("unit").id)
    t = cal.table
    assert list(t["moisture_pct"]) == [11.2, 18.7, 28.2]
    assert (t["cohesion_normal_pa"] == t["cohesion_shear_pa"]).all() and (t["eta_roll"] == t["eta_twist"]).all()
    for load in (11.96, 19.61, 29.42):
        assert f"rel_error_{load:g}kpa_pct" in t
    assert (t["mean_error_pct"] <= t["max_error_pct"]).all()
    assert cal.fits["cohesion_normal_pa"]["degree"] == 2
    # the CSV is the table alone, read back with numeric columns; the fits are a table of their own
    back = pd.read_csv(io.StringIO(render(study, cal, "csv")))
    assert list(back["moisture_pct"]) == [11.2, 18.7, 28.2] and back["cohesion_normal_pa"].dtype.kind == "f"
    fits = fits_table(cal)
    assert sorted(fits["parameter"]) == sorted(PARAMETER_COLUMNS)
    for _, f in fits.iterrows():  # three moistures, degree 2: the fit passes through every point
        x = t["moisture_pct"].to_numpy()
        value = f["coef_x2"] * x**2 + f["coef_x1"] * x + f["coef_x0"]
        assert value == pytest.approx(t[f["parameter"]].to_numpy(), rel=1e-6)


@pytest.mark.parametrize("distance_mm,at_end", [(None, 0), (2.0, 6)])
def test_export_counts_the_calibrated_runs_that_peak_at_the_end_of_the_shear(tmp_path, distance_mm, at_end):
    # the double's curve rises to 2 mm and stays flat: its peak is the sample at 2 mm. Sheared to the smoke
    # preset's 3 mm the peak lies inside the curve; with a shear distance of 2 mm it is the curve's last sample
    # (still rising when the run stopped), and every run of the calibrated trial (2 replicates x 3 loads) says so
    extra = {} if distance_mm is None else {"apparatus": {"shear_distance_mm": distance_mm}}
    study = make_study(tmp_path, budget=2, moistures=(18.7,), backend={"replicates": 2}, extra=extra)
    run_study(study, executor=fakes.InlineExecutor())
    with TrialStore(study.storage_url, create=False) as store:
        cal = calibration(study, store, store.find_study("unit").id)
    assert cal.table["runs_peak_at_end"].tolist() == [at_end]
    back = pd.read_csv(io.StringIO(render(study, cal, "csv")))
    assert back["runs_peak_at_end"].dtype.kind == "i"


def test_a_run_past_its_timeout_fails_its_trial_with_the_reason(tmp_path):
    study = make_study(tmp_path, budget=2, moistures=(11.2,), options={"sleep_s": 3.0}, timeout_s=0.3)
    summaries = run_study(study, executor=fakes.InlineExecutor())
    assert summaries[0].failed == 2 and summaries[0].complete == 0
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        errors = [t.error for t in store.trials(sid)]
    assert all("BackendTimeout" in e and "backend.timeout_s" in e for e in errors)


def test_a_backend_workdir_is_removed_unless_kept(tmp_path):
    """Backend.workdir is the one place a run's scratch folder is made and removed (issue 12, duplicates)."""
    study = make_study(tmp_path / "s", budget=1)
    test = study.shear_test(study.moistures[0], 11.96, {"cohesion_pa": 1e4, "eta": 0.1})
    fakes.AnalyticBackend(workdir_root=tmp_path / "scratch").run(test)
    assert list((tmp_path / "scratch").iterdir()) == []
    backend = fakes.AnalyticBackend(workdir_root=tmp_path / "kept", keep_workdir=True)
    backend.run(test)
    with backend.workdir("deposit") as extra:
        assert extra.is_dir() and extra.name.startswith("calib-analytic-deposit-")
    assert sorted(p.name.split("-")[2] != "deposit" for p in (tmp_path / "kept").iterdir()) == [False, True]


def test_replicates_score_the_mean_over_samples_with_its_standard_error(tmp_path):
    from calib.scoring import score_replicates

    study = make_study(tmp_path, budget=4, moistures=(11.2,), options={"seed_noise_kpa": 1.5},
                       backend={"replicates": 3, "seed": 5})
    run_study(study, executor=fakes.InlineExecutor(slots=3))
    case = study.moistures[0]
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        trials = store.trials(sid)
        runs = store.runs(study_id=sid)
        samples = [store.load_sample(deposit_test(study, case, r).key()) for r in range(3)]
    assert all(p is not None for p in samples)
    assert len({p.digest() for p in samples}) == 3
    assert len(runs) == 4 * 3 * 3 and {r.replicate for r in runs} == {0, 1, 2}
    assert len({r.test_key for r in runs}) == len(runs)  # every (trial, load, replicate) is its own test
    loads = [p.normal_stress_kpa for p in case.points]
    lab = [p.tau_kpa for p in case.points]
    for t in trials:
        c, eta = t.params["cohesion_pa"], t.params["eta"]
        table = np.array([[fakes.analytic_tau_kpa(s, c, eta) + 1.5 * fakes.sample_offset(5 + r, s) for s in loads]
                          for r in range(3)])
        expected = score_replicates(table, lab, "mean")
        assert t.objective == pytest.approx(expected.objective, rel=1e-6)
        assert t.objective_se == pytest.approx(expected.objective_se, rel=1e-6)
        assert t.details["tau_sim_kpa"] == pytest.approx(table.mean(axis=0).tolist(), rel=1e-6)
        assert t.details["tau_se_kpa"] == pytest.approx(expected.tau_se_kpa.tolist(), rel=1e-6)
        assert t.details["replicates"] == 3


def test_one_replicate_keeps_the_standard_error_unknown(tmp_path):
    study = make_study(tmp_path, budget=2, moistures=(11.2,))
    run_study(study, executor=fakes.InlineExecutor())
    with TrialStore(study.storage_url, create=False) as store:
        trials = store.trials(store.find_study("unit").id)
    assert all(t.objective_se is None and "tau_se_kpa" not in t.details for t in trials)


def test_the_smoothed_peak_scores_the_windowed_curve(tmp_path):
    from calib.scoring import smoothed_peak

    study = make_study(tmp_path, budget=2, moistures=(11.2,), extra={"peak": {"statistic": "smoothed", "window_mm": 1.0}})
    run_study(study, executor=fakes.InlineExecutor())
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        t = store.trials(sid)[0]
        runs = [r for r in store.runs(study_id=sid) if r.trial_id == t.id]
    for r, tau in zip(runs, t.details["tau_sim_kpa"]):
        curve = r.result()
        assert tau == pytest.approx(smoothed_peak(curve.displacement_mm, curve.shear_stress_kpa, 1.0)[0])
        assert tau < r.tau_max_kpa  # the double's curve rises to a plateau: the window averages in the rise


def _trials_resumed_alike(tmp_path, make):
    """The trials of study ``make(path)`` run whole on two slots, checked equal to those of a run interrupted
    after 20 results and resumed on one slot; returns them."""
    a = make(tmp_path / "a")
    run_study(a, executor=fakes.InlineExecutor(slots=2))
    b = make(tmp_path / "b")
    with pytest.raises(Interrupted):
        run_study(b, executor=_Interrupting(after=20, slots=2))
    run_study(b, executor=fakes.InlineExecutor(slots=1), require_existing=True)
    got_a, _ = trial_table(a.storage_url)
    got_b, _ = trial_table(b.storage_url)
    assert got_a == got_b  # the same trials whatever the slots and the interruption
    return got_a


def test_shared_moistures_propose_from_one_surrogate_and_resume_exactly(tmp_path):
    import dataclasses

    ref = make_study(tmp_path / "ref", budget=6)

    def shared(path):
        st = make_study(path, budget=6)
        return dataclasses.replace(st, optimizer=dataclasses.replace(st.optimizer, share_moistures=True))

    got_a = _trials_resumed_alike(tmp_path, shared)
    # and they differ from separate surrogates after the initial design
    run_study(ref, executor=fakes.InlineExecutor(slots=2))
    got_ref, _ = trial_table(ref.storage_url)
    assert [t[3] for t in got_ref if t[1] < 3] == [t[3] for t in got_a if t[1] < 3]
    assert [t[3] for t in got_ref if t[1] >= 3] != [t[3] for t in got_a if t[1] >= 3]


def test_the_tau_surrogate_proposes_from_stored_taus_and_resumes_exactly(tmp_path):
    import dataclasses

    def tau(path, share):
        st = make_study(path, budget=6)
        return dataclasses.replace(st, optimizer=dataclasses.replace(st.optimizer, surrogate="tau", share_moistures=share))

    got_a = _trials_resumed_alike(tmp_path, lambda path: tau(path, True))
    shared = make_study(tmp_path / "ref", budget=6)
    shared = dataclasses.replace(shared, optimizer=dataclasses.replace(shared.optimizer, share_moistures=True))
    run_study(shared, executor=fakes.InlineExecutor(slots=2))
    got_ref, _ = trial_table(shared.storage_url)
    assert [t[3] for t in got_ref if t[1] < 3] == [t[3] for t in got_a if t[1] < 3]  # the same initial design
    assert [t[3] for t in got_ref if t[1] >= 3] != [t[3] for t in got_a if t[1] >= 3]
    own = tau(tmp_path / "own", False)  # without share_moistures: each moisture's own trials only
    run_study(own, executor=fakes.InlineExecutor(slots=2))
    got_own, _ = trial_table(own.storage_url)
    assert len(got_own) == len(got_a) and [t[3] for t in got_own if t[1] >= 3] != [t[3] for t in got_a if t[1] >= 3]


def test_shared_samples_deposit_once_per_replicate_for_every_moisture(tmp_path):
    study = make_study(tmp_path, budget=3, moistures=(11.2, 18.7, 28.2), options={"seed_noise_kpa": 1.0},
                       backend={"replicates": 2, "seed": 4, "shared_samples_moisture_pct": 18.70})
    assert study.backend.shared_samples_moisture_pct == 18.7
    executor = fakes.InlineExecutor(slots=4)
    run_study(study, executor=executor)
    deposits = [k for k in executor.submitted if k.startswith("deposit:")]
    assert len(deposits) == 2  # not 3 moistures x 2
    keys = {case.moisture_pct: [deposit_test(study, case, r).key() for r in range(2)] for case in study.moistures}
    assert keys[11.2] == keys[18.7] == keys[28.2] and keys[11.2][0] != keys[11.2][1]
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        trials = store.trials(sid)
        assert len(trials) == 9 and all(t.objective is not None for t in trials)
        assert all(store.load_sample(k) is not None for k in keys[11.2])
        runs = store.runs(study_id=sid)
    assert len(runs) == 9 * 2 * 3 and {r.replicate for r in runs} == {0, 1}
    # each moisture still shears with its own material: its runs are its own tests
    assert len({r.test_key for r in runs}) == len(runs)


def test_shared_samples_are_deposited_with_the_named_moisture_s_material(tmp_path):
    own = make_study(tmp_path / "own", moistures=(11.2, 28.2))
    shared = make_study(tmp_path / "shared", moistures=(11.2, 28.2), backend={"shared_samples_moisture_pct": 28.2})
    dry, wet = shared.moistures
    assert deposit_test(shared, dry).key() == deposit_test(shared, wet).key() == deposit_test(own, wet).key()
    assert deposit_test(own, dry).key() != deposit_test(own, wet).key()
    d = deposit_test(shared, dry)
    assert (d.particle.friction_deg, d.particle.density_kg_m3) == (37.5, 1410)
    # the runs keep their moisture's material; the option is part of the study's identity, absent when unset
    assert shared.shear_test(dry, 11.96, {"cohesion_pa": 1e4, "eta": 0.05}).particle.friction_deg == 42.2
    assert "shared_samples" not in own.spec()["backend"]
    assert shared.spec()["backend"]["shared_samples"] == {"moisture_pct": 28.2, "density_kg_m3": 1410, "friction_deg": 37.5,
                                                          "timestep_s": 5.0e-6, "young_pa": None}
    assert own.spec_hash() != make_study(tmp_path / "s2", moistures=(11.2, 28.2),
                                         backend={"shared_samples_moisture_pct": 11.2}).spec_hash()


def test_shared_samples_must_name_a_moisture_of_the_study(tmp_path):
    from calib.errors import StudyError

    with pytest.raises(StudyError) as err:
        make_study(tmp_path, moistures=(11.2, 18.7), backend={"shared_samples_moisture_pct": 19})
    msg = str(err.value)
    assert "\n" not in msg and "backend.shared_samples_moisture_pct" in msg and "11.2, 18.7" in msg
    assert not (tmp_path / "unit.db").exists()


def test_shared_samples_may_come_from_a_moisture_the_study_leaves_out(tmp_path):
    study = make_study(tmp_path, moistures=(11.2, 28.2), backend={"shared_samples_moisture_pct": 28.2}, select=[11.2])
    assert [c.moisture_pct for c in study.moistures] == [11.2]
    d = deposit_test(study, study.moistures[0])
    assert (d.particle.friction_deg, d.particle.density_kg_m3) == (37.5, 1410)
    # the left-out moisture's material is part of the study's identity
    assert study.spec()["backend"]["shared_samples"]["friction_deg"] == 37.5
