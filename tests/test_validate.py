"""`calib validate`: calibrated parameters on fresh samples, the out-of-sample error, resumable, exported."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from calib.calibrator import run_study
from calib.export import calibration
from calib.scoring import score_replicates
from calib.store import TrialStore
from calib.validate import Validator, noise_floor_pct, pooled_cv2, summarize, validate_study
from tests import fakes
from tests.cli_driver import calib
from tests.test_calibrator import make_study


pytestmark = pytest.mark.usefixtures("analytic_backend")  # tests/conftest.py


def calibrated(tmp_path, **kw):
    study = make_study(tmp_path, budget=6, options={"seed_noise_kpa": 1.0}, backend={"seed": 3}, **kw)
    run_study(study, executor=fakes.InlineExecutor(slots=2))
    return study


def test_validation_runs_fresh_seeds_and_scores_the_mean_over_them(tmp_path):
    study = calibrated(tmp_path)
    search_calls = len(fakes.CALLS)
    results = validate_study(study, samples=4, executor=fakes.InlineExecutor(slots=2))
    assert len(fakes.CALLS) - search_calls == 2 * 4 * 3  # moistures x samples x loads
    seeds = [study.backend.validation_seed(j) for j in range(4)]
    assert min(seeds) >= 3 + 1_000_000
    tables = []
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study("unit").id
        for v, case in zip(results, study.moistures):
            best = min((t for t in store.trials(sid, case.moisture_pct) if t.objective is not None),
                       key=lambda t: (t.objective, t.number))
            assert v.trial_number == best.number and v.samples == 4
            runs = store.validation_runs(best.id)
            assert sorted({r.seed for r in runs}) == seeds
            loads = [p.normal_stress_kpa for p in case.points]
            c, eta = best.params["cohesion_pa"], best.params["eta"]
            table = np.array([[fakes.analytic_tau_kpa(s, c, eta) + fakes.sample_offset(seed, s) for s in loads]
                              for seed in seeds])
            tables.append(table)
            expected = score_replicates(table, [p.tau_kpa for p in case.points], "mean")
            assert v.error_pct == pytest.approx(expected.objective, rel=1e-6)
            assert v.error_se_pct == pytest.approx(expected.objective_se, rel=1e-6)
        table = calibration(study, store, sid).table
    assert table["oos_samples"].tolist() == [4, 4]
    assert table["oos_error_pct"].to_numpy() == pytest.approx([v.error_pct for v in results])
    assert table["oos_error_se_pct"].to_numpy() == pytest.approx([v.error_se_pct for v in results])
    # the noise floor: one run's scatter pooled over both moistures' fresh samples
    cv = np.sqrt(pooled_cv2(tables)[0])
    assert cv > 0
    assert table["oos_floor_pct"].to_numpy() == pytest.approx([noise_floor_pct(cv, 4)] * 2, rel=1e-9)
    assert [v.floor_pct for v in results] == pytest.approx([100 * np.sqrt(2 / np.pi) * cv / 2] * 2, rel=1e-9)
    # every searched parameter gets an interval around its calibrated value
    for name in ("cohesion_pa", "eta"):
        low, high = table[f"interval_low_{name}"], table[f"interval_high_{name}"]
        assert (low <= high).all()


@pytest.mark.parametrize("shared", [0.0, 0.8])
def test_the_noise_floor_is_what_a_model_exact_in_the_mean_scores(shared):
    """Monte Carlo against the closed form: tau = lab (1 + cv z) on K samples, scored by Eq. 25's mean; with
    ``shared`` of the variance common to the loads of a sample (a denser sample is stronger at every load),
    which must not change the expectation of a mean."""
    rng = np.random.default_rng(7)
    lab = np.array([11.96, 17.5, 24.9])
    cv, k, draws = 0.14, 3, 20_000
    z = np.sqrt(shared) * rng.standard_normal((draws, k, 1)) + np.sqrt(1 - shared) * rng.standard_normal((draws, k, 3))
    taus = lab * (1 + cv * z)
    scores = [score_replicates(t, lab, "mean").objective for t in taus[:4000]]
    errors = (np.abs(taus.mean(axis=1) - lab) / lab).mean(axis=1) * 100  # the same, vectorised, on every draw
    assert np.mean(scores) == pytest.approx(errors[:4000].mean(), rel=1e-9)
    assert errors.mean() == pytest.approx(noise_floor_pct(cv, k), rel=0.02)
    assert noise_floor_pct(cv, 4 * k) == pytest.approx(noise_floor_pct(cv, k) / 2)
    cv2, dof = pooled_cv2(list(taus[:200]))
    assert np.sqrt(cv2) == pytest.approx(cv, rel=0.05) and dof == 200 * (k - 1) * 3


def test_pooled_scatter_against_hand_values():
    # columns (9, 11) and (18, 22): variance 2 and 8 about means 10 and 20, cv^2 0.02 each; a one-row table adds nothing
    assert pooled_cv2([np.array([[9.0, 18.0], [11.0, 22.0]]), np.array([[5.0, 7.0]])]) == pytest.approx((0.02, 2))
    # (10, 10, 13) about 11: variance 3, cv^2 3/121 with 2 dof; (9, 11): 0.02 with 1 dof; weighted by their dof
    assert pooled_cv2([np.array([[10.0], [10.0], [13.0]]), np.array([[9.0], [11.0]])]) == pytest.approx(
        ((2 * 3 / 121 + 0.02) / 3, 3))
    assert pooled_cv2([np.array([[5.0, 7.0]])]) is None and pooled_cv2([]) is None
    # a load with no positive mean (or a NaN) has no coefficient of variation: it is left out, not a NaN
    assert pooled_cv2([np.array([[9.0, 0.0], [11.0, 0.0]]), np.array([[np.nan], [1.0]])]) == pytest.approx((0.02, 1))


def test_no_floor_for_an_objective_whose_expectation_needs_the_correlation(tmp_path):
    study = calibrated(tmp_path, objective="max")
    results = validate_study(study, samples=3, executor=fakes.InlineExecutor(slots=2))
    assert all(v.samples == 3 and v.floor_pct is None for v in results)
    with TrialStore(study.storage_url, create=False) as store:
        assert all(v.floor_pct is None for v in summarize(study, store, store.find_study("unit").id))
        table = calibration(study, store, store.find_study("unit").id).table
    assert table["oos_floor_pct"].isna().all()


def test_shared_samples_validate_on_one_deposition_per_fresh_seed(tmp_path):
    study = make_study(tmp_path, budget=4, options={"seed_noise_kpa": 1.0},
                       backend={"seed": 3, "shared_samples_moisture_pct": 11.2})
    run_study(study, executor=fakes.InlineExecutor(slots=2))
    executor = fakes.InlineExecutor(slots=4)  # both moistures ask for a sample while its deposition is in flight
    results = validate_study(study, samples=2, executor=executor)
    assert len([k for k in executor.submitted if k.startswith("validate-deposit:")]) == 2  # not 2 moistures x 2
    assert len([k for k in executor.submitted if k.startswith("validate:")]) == 2 * 2 * 3
    assert all(v.samples == 2 and v.failed_runs == 0 for v in results)
    with TrialStore(study.storage_url, create=False) as store:
        assert Validator(study, store, fakes.InlineExecutor(), samples=2).missing_runs() == 0


def test_validation_resumes_without_recomputing(tmp_path):
    study = calibrated(tmp_path)

    class Stop(fakes.InlineExecutor):
        def submit(self, key, fn, /, *args, **kwargs):
            if len(self.submitted) == 5:
                raise KeyboardInterrupt
            return super().submit(key, fn, *args, **kwargs)

    with pytest.raises(KeyboardInterrupt):
        validate_study(study, samples=3, executor=Stop())
    before = list(fakes.CALLS)
    validate_study(study, samples=3, executor=fakes.InlineExecutor())
    new = fakes.CALLS[len(before):]
    assert len(set(before) | set(new)) == len(before) + len(new)  # nothing run twice
    with TrialStore(study.storage_url, create=False) as store:
        v = Validator(study, store, fakes.InlineExecutor(), samples=3)
        assert v.missing_runs() == 0


def test_a_failed_validation_run_is_recorded_and_retried(tmp_path):
    study = calibrated(tmp_path)
    with TrialStore(study.storage_url, create=False) as store:
        v = Validator(study, store, fakes.InlineExecutor(), samples=2)
        plan = v.plan()
        case, best, seed = plan[0]
        store.add_validation_run(best.id, seed, case.points[0].normal_stress_kpa, "analytic", "k", "FAILED",
                                 error="the packing blew apart")
        assert v.missing_runs() == len(plan) * 3
    results = validate_study(study, samples=2, executor=fakes.InlineExecutor())
    assert all(r.samples == 2 and r.failed_runs == 0 for r in results)


def test_cli_validate_prints_the_error_and_refuses_a_study_never_run(tmp_path):
    from tests.test_cli import study_doc, write_study

    path = write_study(tmp_path, study_doc(budget=3))
    refused = calib("validate", str(path), cwd=tmp_path)
    assert refused.returncode == 1 and refused.stderr.count("\n") == 1 and "calib run" in refused.stderr
    assert not (tmp_path / "study.db").exists()
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    bad = calib("validate", str(path), "--samples", "0", cwd=tmp_path)
    assert bad.returncode == 1 and "--samples 0" in bad.stderr
    proc = calib("validate", str(path), "--samples", "2", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "12 runs to do" in proc.stdout and proc.stdout.count("out-of-sample error") == 2
    assert proc.stdout.count("noise floor") == 1 and "on 2 fresh samples" in proc.stdout
    again = calib("validate", str(path), "--samples", "2", "-q", cwd=tmp_path)
    assert "0 runs to do" in again.stdout and again.stdout.count("out-of-sample error") == 2
    exported = calib("export", str(path), "--format", "yaml", cwd=tmp_path)
    rows = yaml.safe_load(exported.stdout)["table"]
    assert [r["oos_samples"] for r in rows] == [2, 2]
    status = calib("status", str(path), cwd=tmp_path)
    assert "se unknown" in status.stdout  # one replicate: the standard error is not known


def test_a_study_stored_before_replicates_upgrades_resumes_and_exports(tmp_path):
    from alembic import command

    from calib.store.migrate import alembic_config, current_revision
    from tests.test_cli import study_doc, write_study

    path = write_study(tmp_path, study_doc(budget=2))
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    url = f"sqlite:///{tmp_path / 'study.db'}"
    command.downgrade(alembic_config(url), "0003")  # the store as calib left it before replicates
    assert current_revision(url) == "0003"
    assert calib("db", "upgrade", str(path), cwd=tmp_path).returncode == 0
    resumed = calib("run", str(path), "-q", "--budget", "3", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    exported = calib("export", str(path), "--format", "yaml", cwd=tmp_path)
    assert exported.returncode == 0, exported.stderr
    rows = yaml.safe_load(exported.stdout)["table"]
    assert [r["trials_used"] for r in rows] == [3, 3]
    assert all(r["objective_se"] is None and r["replicates"] == 1 and r["oos_samples"] == 0 for r in rows)
