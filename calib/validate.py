"""`calib validate`: the calibrated parameters on fresh samples, and the out-of-sample error.

A calibration's best trial is the minimum of a noisy objective over the
samples the search used, so its in-sample error is biased low (the winner's
curse). Validation runs the best trial's parameters of every calibrated
moisture content on ``validation.samples`` fresh samples (seeds from
:meth:`~calib.study.specs.BackendSpec.validation_seed` on, never a seed of
the search), every lab load on each, and scores them as a trial is scored
(:func:`calib.scoring.score_replicates`): the mean tau per load over the
fresh samples, its Eq. 25 error, and that error's standard error.

Even a model whose mean tau equals the lab's at every load scores above zero
on K fresh samples, because the mean of K samples scatters about the model's
mean. :func:`noise_floor_pct` gives that expected error for Eq. 25's mean
(the study's default objective): with one run's coefficient of variation
``cv`` (pooled by :func:`pooled_cv2` over every load and moisture of the
validation, each with its K samples), ``E|mean of K - tau| / tau`` is the mean
of a half-normal, ``sqrt(2 / pi) * cv / sqrt(K)``, and a mean over the loads
has the mean of those as its expectation whatever the correlation between the
loads of one sample. An out-of-sample error near that floor cannot tell the
calibrated parameters from exact ones (`benchmarks/noise_floor.txt`). The
pooling assumes one coefficient of variation for every point; the points share
their K seeds, so the floor is itself uncertain by more than its degrees of
freedom say. For the objectives ``max`` and ``rms`` the expectation depends on
that correlation, and no floor is given.

Runs are kept in the store (``validation_runs``) as they arrive, so an
interrupted validation continues where it stopped and a finished run is
never recomputed; a failed run is recorded with its reason and retried by
the next ``calib validate``. Validating again after the search has found a
better trial validates the new one.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from calib import jobs
from calib.calibrator import deposit_test, run_tau
from calib.errors import CalibError, ExecutorError, StoreError
from calib.results import best_trial, trial_study
from calib.scoring import score_replicates
from calib.shear import Packing, ShearResult, load_key
from calib.store import TrialStore
from calib.study import Study
from calib.timeouts import Timeout

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Validation:
    """The out-of-sample score of one moisture content's calibrated trial."""

    moisture_pct: float
    trial_number: int
    samples: int  # fresh samples with every load COMPLETE
    failed_runs: int
    error_pct: float | None  # the study's objective of the mean tau per load over the fresh samples
    error_se_pct: float | None  # its standard error (None with fewer than 2 samples)
    tau_kpa: list[float] | None
    tau_se_kpa: list[float] | None
    floor_pct: float | None = None  # the error an exact model is expected to score on these samples (noise_floor_pct)
    scatter_cv: float | None = None  # one run's coefficient of variation behind floor_pct (pooled_cv2), set with it


HALF_NORMAL = math.sqrt(2.0 / math.pi)  # E|z| of a standard normal z


def pooled_cv2(tables: list[np.ndarray]) -> tuple[float, int] | None:
    """One run's squared coefficient of variation, pooled over every point of ``tables``, and its degrees of freedom.

    Each table holds tau, one row per sample and one column per load; a table
    with fewer than 2 rows carries no scatter, nor does a load whose mean is
    not positive or that holds a non-finite tau. None when none does.
    """
    num, dof = 0.0, 0
    for t in tables:
        t = np.atleast_2d(np.asarray(t, dtype=float))
        n = t.shape[0]
        mean = t.mean(axis=0)
        ok = np.isfinite(t).all(axis=0) & (mean > 0)  # a coefficient of variation needs a positive mean
        if n < 2 or not ok.any():
            continue
        num += float((t[:, ok].var(axis=0, ddof=1) / mean[ok] ** 2).sum() * (n - 1))
        dof += (n - 1) * int(ok.sum())
    return None if dof == 0 else (num / dof, dof)


def noise_floor_pct(cv: float, samples: int) -> float:
    """Eq. 25's mean error [%] that a model exact in the mean is expected to score on ``samples`` samples."""
    return 100.0 * HALF_NORMAL * cv / math.sqrt(samples)


def _seeds(study: Study, samples: int) -> list[int]:
    return [study.backend.validation_seed(j) for j in range(samples)]


def summarize(study: Study, store: TrialStore, study_id: int, samples: int | None = None) -> list[Validation]:
    """What the store holds of the validation of each calibrated moisture content (read-only).

    ``samples``: count only the first ``samples`` fresh samples; None: every fresh sample validated so far.
    """
    out, tables = [], []
    for case in study.moistures:
        best = best_trial(store.trials(study_id, case.moisture_pct))
        if best is None:
            continue
        runs = store.validation_runs(best.id)
        failed = sum(r.status != "COMPLETE" for r in runs)
        table = fresh_table(study, runs, case, samples)
        if not len(table):
            out.append(Validation(case.moisture_pct, best.number, 0, failed, None, None, None, None))
            continue
        tables.append(table)
        sc = score_replicates(table, [p.tau_kpa for p in case.points], study.objective)
        out.append(Validation(case.moisture_pct, best.number, len(table), failed, sc.objective, sc.objective_se,
                              sc.tau_kpa.tolist(), None if sc.tau_se_kpa is None else sc.tau_se_kpa.tolist()))
    pooled = pooled_cv2(tables)
    if pooled is None or study.objective != "mean":
        return out
    cv = math.sqrt(pooled[0])
    return [v if not v.samples else replace(v, floor_pct=noise_floor_pct(cv, v.samples), scatter_cv=cv) for v in out]


def fresh_table(study: Study, runs, case, samples: int | None = None) -> np.ndarray:
    """tau [kPa] of one trial's validation ``runs``: one row per fresh sample (by seed) that finished every load of
    ``case``, one column per load; no rows when none did. ``samples``: only the first ``samples`` fresh samples."""
    loads = [load_key(p.normal_stress_kpa) for p in case.points]
    wanted = None if samples is None else set(_seeds(study, samples))
    by_seed: dict[int, dict[float, float]] = {}
    for r in runs:
        if r.status == "COMPLETE" and (wanted is None or r.seed in wanted):
            by_seed.setdefault(r.seed, {})[load_key(r.normal_stress_kpa)] = run_tau(study, r)
    full = [s for s in sorted(by_seed) if all(load in by_seed[s] for load in loads)]
    return np.array([[by_seed[s][load] for load in loads] for s in full], dtype=float).reshape(len(full), len(loads))


class Validator:
    """Deposits the fresh samples and runs the calibrated parameters on them; the store's only writer meanwhile."""

    def __init__(self, study: Study, store: TrialStore, executor, *, samples: int | None = None,
                 on_run: Callable[[int, int], None] | None = None) -> None:
        self.study, self.store, self.executor = study, store, executor
        self.samples = int(samples or study.validation.samples)
        self.on_run = on_run
        self.timeout = Timeout.from_study(study)
        record = store.find_study(study.name, study.spec(), study.spec_hash())
        if record is None:
            raise StoreError(f"study '{study.name}' is not in {study.storage_url}; calibrate it first with "
                             f"`calib run {study.path or 'STUDY.yaml'}`")
        self.study_id = record.id
        self.inflight: dict[Any, dict[str, Any]] = {}
        self.done = 0

    def plan(self) -> list[tuple[Any, Any, int]]:
        """(case, best trial, seed) of every fresh sample to validate on."""
        out = []
        for case in self.study.moistures:
            best = best_trial(self.store.trials(self.study_id, case.moisture_pct))
            if best is not None:
                out += [(case, best, seed) for seed in _seeds(self.study, self.samples)]
        return out

    def missing_runs(self) -> int:
        """Runs still to do (finished ones are never redone)."""
        todo = 0
        for case, best, seed in self.plan():
            have = self._finished_loads(best, seed)
            todo += sum(load_key(p.normal_stress_kpa) not in have for p in case.points)
        return todo

    def run(self) -> list[Validation]:
        """Run what is missing; return the summaries. KeyboardInterrupt leaves every arrived run stored."""
        plan = self.plan()
        if not plan:
            raise CalibError(f"study '{self.study.name}' has no calibrated moisture content yet; run `calib run` first")
        b = self.study.backend
        pending = list(plan)
        while pending or self.inflight:
            while pending and len(self.inflight) < self.executor.slots:
                self._start(*pending.pop(0), b)
            if not self.inflight:
                continue
            finished, _ = self.executor.wait(list(self.inflight), timeout=5.0)
            for job in finished:
                info = self.inflight.pop(job)
                try:
                    payload, error = self.executor.result(job), None
                except ExecutorError as exc:
                    payload, error = None, f"ExecutorError: {exc}"
                self._record(info, payload, error, b)
        return summarize(self.study, self.store, self.study_id, self.samples)

    # ------------------------------------------------------------------ internals
    def _at(self, best) -> Study:
        """The study at the fidelity ``best`` ran at: the refine fidelity for a refine trial (optimizer.refine)."""
        return trial_study(self.study, best)

    def _finished_loads(self, best, seed: int) -> set[float]:
        """Load keys of ``best``'s COMPLETE validation runs on the sample of ``seed``."""
        return {load_key(r.normal_stress_kpa) for r in self.store.validation_runs(best.id)
                if r.seed == seed and r.status == "COMPLETE"}

    def _start(self, case, best, seed: int, b) -> None:
        """Submit the deposition of the sample of ``seed`` (or, if stored, its missing runs)."""
        test = deposit_test(self._at(best), case, seed=seed)
        key = test.key()
        sample = self.store.load_sample(key)
        if sample is None:
            for info in self.inflight.values():  # a sample shared by the moistures, already on its way
                if info["kind"] == "deposit" and info["key"] == key:
                    info["waiting"].append((case, best, seed))
                    return
            job = self.executor.submit(f"validate-deposit:{case.moisture_pct}:{seed}", jobs.deposit, b.name,
                                       dict(b.options), test.to_dict(), self.timeout.run_s)
            self.inflight[job] = {"kind": "deposit", "case": case, "best": best, "seed": seed, "key": key, "waiting": []}
            return
        self._submit_runs(case, best, seed, sample, b)

    def _submit_runs(self, case, best, seed: int, sample: Packing, b) -> None:
        have = self._finished_loads(best, seed)
        for p in case.points:
            if load_key(p.normal_stress_kpa) in have:
                continue
            test = self._at(best).shear_test(case, p.normal_stress_kpa, dict(best.params), packing=sample, seed=seed)
            job = self.executor.submit(f"validate:{case.moisture_pct}:{seed}:{p.normal_stress_kpa}", jobs.run_shear,
                                       b.name, dict(b.options), test.to_dict(), self.timeout.run_s)
            self.inflight[job] = {"kind": "run", "case": case, "best": best, "seed": seed,
                                  "load": p.normal_stress_kpa, "key": test.key(), "t0": time.monotonic()}

    def _record(self, info: dict[str, Any], payload: dict[str, Any] | None, error: str | None, b) -> None:
        ok = payload is not None and payload.get("ok")
        if info["kind"] == "deposit":
            case = info["case"]
            users = [(case, info["best"], info["seed"]), *info["waiting"]]  # several with shared samples
            where = self.study.deposit_case(case).moisture_pct  # the moisture whose material deposited it
            if ok:
                sample = Packing.from_dict(payload["packing"])
                self.store.save_sample(info["key"], self.study_id, where, sample)
                for c, best, seed in users:
                    self._submit_runs(c, best, seed, sample, b)
            else:
                reason = error or payload.get("error", "deposition failed")
                self.store.record_deposit_failure(info["key"], self.study_id, where, reason)
                for c, best, seed in users:
                    for p in c.points:  # each load of this sample is recorded as failed, with the reason
                        self.store.add_validation_run(best.id, seed, p.normal_stress_kpa, b.name, "", "FAILED",
                                                      error=f"deposition of the fresh sample failed: {reason}")
                    log.error("validation sample %d at %g %% failed to deposit: %s", seed, c.moisture_pct, reason)
            return
        if ok:
            result = ShearResult.from_dict(payload["result"])
            self.store.add_validation_run(info["best"].id, info["seed"], info["load"], result.backend or b.name,
                                          info["key"], "COMPLETE", result=result, wall_s=payload.get("wall_s"))
        else:
            reason = error or payload.get("error", "unknown failure")
            self.store.add_validation_run(info["best"].id, info["seed"], info["load"], b.name, info["key"], "FAILED",
                                          error=reason, wall_s=None if payload is None else payload.get("wall_s"))
        self.done += 1
        if self.on_run is not None:
            self.on_run(self.done, 0)


def validate_study(study: Study, *, samples: int | None = None, executor=None, on_run=None) -> list[Validation]:
    """Validate ``study``'s calibrated trials on fresh samples; see :class:`Validator`."""
    from calib.executors import make_executor

    store = TrialStore(study.storage_url, create=False)
    own = executor is None
    try:
        if own:
            spec = study.executor
            executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
        return Validator(study, store, executor, samples=samples, on_run=on_run).run()
    finally:
        if own and executor is not None:
            executor.close()
        store.close()


def format_validation(v: Validation) -> str:
    """One line of `calib validate`'s output."""
    if v.error_pct is None:
        return f"  x = {v.moisture_pct:5.1f} %  trial {v.trial_number}: no fresh sample finished every load ({v.failed_runs} runs failed)"
    se = "unknown (one sample)" if v.error_se_pct is None else f"{v.error_se_pct:.2f}"
    fail = f", {v.failed_runs} runs failed" if v.failed_runs else ""
    return (f"  x = {v.moisture_pct:5.1f} %  trial {v.trial_number}: out-of-sample error {v.error_pct:.2f} % "
            f"+- {se} (n = {v.samples} fresh samples{fail})")


def format_floor(results: list[Validation]) -> str | None:
    """The line under `calib validate`'s table: the noise floor (:func:`noise_floor_pct`), or None without one."""
    with_floor = [v for v in results if v.floor_pct is not None and v.scatter_cv is not None]
    if not with_floor:
        return None
    at = ", ".join(f"{f:.2f} % on {k}" for k, f in sorted({(v.samples, round(v.floor_pct, 2)) for v in with_floor}))
    return (f"  noise floor: a model whose mean tau equals the lab's would score about {at} fresh samples "
            f"(one run scatters by {100 * with_floor[0].scatter_cv:.1f} % here, pooled); an error near it cannot be "
            f"told from exact")


__all__ = ["Validation", "Validator", "format_floor", "format_validation", "fresh_table", "noise_floor_pct", "pooled_cv2", "summarize", "validate_study"]
