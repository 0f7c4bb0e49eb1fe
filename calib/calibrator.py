"""The calibration loop: ask -> dispatch -> score -> store.

One coordinator process drives every moisture content of a study. It is the
only writer of the store; workers (see :mod:`calib.executors`) only compute.

Per moisture content:

1. ``backend.replicates`` samples (one by default) are deposited once each
   (common random numbers: every candidate and every normal load of that
   moisture starts from the same packings), kept in the store;
2. the optimiser proposes a candidate (see :mod:`calib.optimizer` for the
   batch rule that keeps proposals independent of the number of workers);
3. the trial is stored RUNNING *before* any job is dispatched, then its
   normal loads on each replicate go out as separate jobs; a run of the exact
   same test that already finished is reused, never recomputed;
4. when every run is back the trial is scored on Eq. 25 of the mean tau per
   load over the replicates (:mod:`calib.scoring`, with the objective's
   standard error) and stored COMPLETE, or FAILED with the reason (a backend
   error, a timeout, a non-finite result).

With ``optimizer.refine``, once a moisture's search has used its budget its
refine trials follow, one at a time, on the larger box of the refine fidelity
(its own samples, deposited once per replicate like the search's); what they
run is :func:`calib.refine.propose` of the stored trials.

Interrupted at any moment (SIGKILL included), the study resumes from the
store: RUNNING trials keep their number and parameters, their finished runs
are reused and only the missing loads are run again.

Time limits come from one :class:`~calib.timeouts.Timeout` built from the
study: the workers enforce ``run_s``, and a job that is still not back
:attr:`~calib.timeouts.Timeout.deadline_s` after a worker *started* it (a
stopped or stuck worker) is cancelled, its worker replaced, and only its own
trial fails. A trial recorded as finished is never run again.

Loads and moistures are indexed by their canonical keys
(:mod:`calib.shear.keys`), the same ones the store and the export use.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from calib import jobs
from calib import refine as refine_mod
from calib.envelope import fit_envelope
from calib.errors import CalibError, ExecutorError, StoreError
from calib.optimizer import CandidateOptimizer, Observation
from calib.results import MoistureSummary, is_refine, observations, search_best, split_trials, summarize
from calib.scoring import run_tau_kpa, score_replicates
from calib.shear import Packing, ShearResult, ShearTest, load_key
from calib.store import TrialState, TrialStore, make_lock_owner
from calib.study import MoistureCase, Study
from calib.timeouts import Timeout

log = logging.getLogger(__name__)

HEARTBEAT_S = 5.0


class Interrupted(CalibError):
    """The run was stopped by the user (SIGINT); the study can be resumed."""


@dataclass
class _InFlight:
    kind: str  # "run" | "deposit"
    moisture_pct: float
    submitted: float
    trial_id: int | None = None
    normal_stress_kpa: float | None = None
    test_key: str | None = None
    replicate: int = 0
    large: bool = False  # a deposition of the refine fidelity's sample


@dataclass
class _Case:
    case: MoistureCase
    optimizer: CandidateOptimizer
    trials: list = field(default_factory=list)  # TrialRecord, by number
    samples: list = field(default_factory=list)  # Packing | None, one per replicate
    sample_keys: list = field(default_factory=list)
    sample_errors: list = field(default_factory=list)  # str | None per replicate
    depositing: set = field(default_factory=set)  # replicates being deposited
    large: "_Case | None" = None  # the refine fidelity's samples (the same fields), with optimizer.refine

    def history(self) -> list[Observation]:
        return observations(self.trials)

    @property
    def ready(self) -> bool:
        """Every replicate sample is deposited."""
        return bool(self.samples) and all(p is not None for p in self.samples)

    @property
    def sample_error(self) -> str | None:
        """Why this moisture cannot run (the first replicate whose deposition failed), or None."""
        for r, err in enumerate(self.sample_errors):
            if err is not None:
                return err if len(self.sample_errors) == 1 else f"replicate {r}: {err}"
        return None


def deposit_test(study: Study, case: MoistureCase, replicate: int = 0, *, seed: int | None = None) -> ShearTest:
    """The test whose deposition gives replicate sample ``replicate`` of ``case`` (or the sample of ``seed``).

    Deposition does not depend on the candidate (bonds are set after it and the
    engine deposits with a fixed rolling resistance), so cohesion and eta are
    zeroed: the key, hence the sample, is the same for every candidate. With
    ``backend.shared_samples_moisture_pct`` it is also the same for every
    moisture (:meth:`Study.deposit_case`).
    """
    values = {d.name: d.low for d in study.parameters.dimensions}
    case = study.deposit_case(case)  # backend.shared_samples_moisture_pct: one material deposits every moisture's samples
    test = study.shear_test(case, case.points[0].normal_stress_kpa, values, replicate=replicate, seed=seed)
    particle = dataclasses.replace(test.particle, cohesion_normal_pa=0.0, cohesion_shear_pa=0.0, eta_roll=0.0, eta_twist=0.0)
    return test.replace(particle=particle)


def score(study: Study, case: MoistureCase, tau_sim_kpa: dict[float, float] | dict[float, list[float]]
          ) -> tuple[float, float | None, dict[str, Any]]:
    """Objective, its standard error and the details kept with the trial.

    ``tau_sim_kpa``: per load key, tau on each replicate (a list, in replicate
    order) or one number (one replicate). Scored on the mean per load
    (:func:`calib.scoring.score_replicates`).
    """
    loads = [p.normal_stress_kpa for p in case.points]
    tau_lab = np.array([p.tau_kpa for p in case.points])
    columns = [np.atleast_1d(np.asarray(tau_sim_kpa[load_key(load)], dtype=float)) for load in loads]
    table = np.column_stack(columns)  # replicate x load
    sc = score_replicates(table, tau_lab, study.objective)
    env = fit_envelope(np.array(loads), sc.tau_kpa)
    details = {
        "normal_stress_kpa": loads,
        "tau_lab_kpa": tau_lab.tolist(),
        "tau_sim_kpa": sc.tau_kpa.tolist(),
        "rel_error_pct": sc.errors_pct.tolist(),
        "friction_angle_deg": env.friction_angle_deg,
        "cohesion_kpa": env.cohesion_kpa,
        "replicates": sc.replicates,
        "peak": study.peak.statistic,
    }
    if sc.replicates > 1:
        details["tau_se_kpa"] = sc.tau_se_kpa.tolist()
        details["tau_replicates_kpa"] = table.tolist()
        details["objective_se"] = sc.objective_se
    return sc.objective, sc.objective_se, details


def run_tau(study: Study, run) -> float:
    """tau of one stored run under the study's peak statistic."""
    return run_tau_kpa(run.result_data, run.tau_max_kpa, study.peak.statistic, study.peak.window_mm)


class Calibrator:
    """Runs (or resumes) one study against one store with one executor.

    Args:
        study: the validated study.
        store: the trial store (the calibrator writes; nobody else does).
        executor: where jobs run; the calibrator does not close it.
        budget: trials per moisture content (default: the study's).
        on_trial: called with (moisture_pct, TrialRecord) after each finished trial.
        require_existing: refuse to create the study (``calib resume``).
    """

    def __init__(self, study: Study, store: TrialStore, executor, *, budget: int | None = None,
                 on_trial: Callable[[float, Any], None] | None = None, require_existing: bool = False) -> None:
        self.study = study
        self.store = store
        self.executor = executor
        self.budget = int(budget if budget is not None else study.optimizer.budget)
        self.on_trial = on_trial
        self.timeout = Timeout.from_study(study)
        if "timeout_s" in study.backend.options:
            log.warning("backend.options.timeout_s (%s) is not used: backend.timeout_s (%s) is the one time limit",
                        study.backend.options["timeout_s"], self.timeout.describe())
        self.owner = make_lock_owner()
        if require_existing and store.find_study(study.name) is None:
            raise StoreError(
                f"study '{study.name}' is not in {study.storage_url}; start it with `calib run {study.path or 'STUDY.yaml'}`"
            )
        self.study_id = store.get_or_create_study(study.name, study.spec(), study.spec_hash())
        self.inflight: dict[Any, _InFlight] = {}
        self.cases: list[_Case] = []
        self._last_beat = 0.0
        self.refine_study = study.refine_study() if study.optimizer.refine is not None else None
        self._proposals: dict[int, refine_mod.Proposal] = {}  # refine trial id -> how it was chosen

    # ------------------------------------------------------------------ setup
    def _load_cases(self) -> None:
        self.cases = []
        span = (self.study.moistures[0].moisture_pct, self.study.moistures[-1].moisture_pct)
        loads = [p.normal_stress_kpa for case in self.study.moistures for p in case.points]
        for case in self.study.moistures:
            lab = [(p.normal_stress_kpa, p.tau_kpa) for p in case.points]
            c = _Case(case, CandidateOptimizer(self.study.parameters, self.study.optimizer, case.moisture_pct, span, lab=lab,
                                               objective=self.study.objective, load_range_kpa=(min(loads), max(loads))))
            c.trials = self.store.trials(self.study_id, case.moisture_pct)
            k = self.study.backend.replicates
            c.sample_keys = [deposit_test(self.study, case, r).key() for r in range(k)]
            c.samples = [self.store.load_sample(key) for key in c.sample_keys]
            c.sample_errors = [None] * k
            if self.refine_study is not None:
                c.large = _Case(case, None)
                c.large.sample_keys = [deposit_test(self.refine_study, case, r).key() for r in range(k)]
                c.large.samples = [self.store.load_sample(key) for key in c.large.sample_keys]
                c.large.sample_errors = [None] * k
            self.cases.append(c)

    def summary(self) -> list[MoistureSummary]:
        return [summarize(c.case.moisture_pct, c.trials, self.budget, c.sample_error) for c in self.cases]

    # ------------------------------------------------------------------ dispatch
    def _submit(self, key: str, fn, *args, info: _InFlight) -> None:
        job = self.executor.submit(key, fn, *args)
        self.inflight[job] = info

    def _backend_args(self) -> tuple[str, dict[str, Any], float | None]:
        b = self.study.backend
        return b.name, dict(b.options), self.timeout.run_s

    def _holders(self, key: str) -> list[tuple["_Case", int]]:
        """(samples, replicate) of every moisture and level whose sample is ``key`` (several with
        ``backend.shared_samples_moisture_pct``)."""
        out = []
        for c in self.cases:
            for h in (c, c.large) if c.large is not None else (c,):
                out += [(h, r) for r, k in enumerate(h.sample_keys) if k == key]
        return out

    def _submit_deposit(self, c: _Case, replicate: int, large: bool = False) -> None:
        name, options, timeout_s = self._backend_args()
        test = deposit_test(self.refine_study if large else self.study, c.case, replicate)
        key = (c.large if large else c).sample_keys[replicate]
        for h, r in self._holders(key):  # one deposition for every moisture that shares the sample
            h.depositing.add(r)
        tag = ":refine" if large else ""
        self._submit(f"deposit:{c.case.moisture_pct}:{replicate}{tag}", jobs.deposit, name, options, test.to_dict(),
                     timeout_s, info=_InFlight("deposit", c.case.moisture_pct, time.monotonic(), test_key=key,
                                               replicate=replicate, large=large))

    def _level(self, c: _Case, trial) -> tuple[_Case, Study]:
        """The samples and the study (hence fidelity) that ``trial`` runs with: the refine ones for a refine trial."""
        if c.large is not None and is_refine(trial, self.budget):
            return c.large, self.refine_study
        return c, self.study

    def _dispatch_trial(self, c: _Case, trial) -> None:
        """Send every (load, replicate) of ``trial`` that has no run yet (reusing identical finished runs)."""
        name, options, timeout_s = self._backend_args()
        have = {(load_key(r.normal_stress_kpa), r.replicate) for r in self.store.runs(trial_id=trial.id)}
        busy = {(load_key(i.normal_stress_kpa), i.replicate) for i in self.inflight.values() if i.trial_id == trial.id}
        holder, study = self._level(c, trial)
        for r, sample in enumerate(holder.samples):
            for point in c.case.points:
                load = point.normal_stress_kpa
                if (load_key(load), r) in have or (load_key(load), r) in busy:
                    continue
                test = study.shear_test(c.case, load, dict(trial.params), packing=sample, replicate=r)
                key = test.key()
                previous = self.store.find_run(key)
                if previous is not None:  # the exact same test finished before: reuse it
                    self.store.add_run(trial.id, load, previous.backend, key, "COMPLETE", result=previous.result(),
                                       wall_s=previous.wall_s, replicate=r)
                    continue
                self._submit(f"run:{c.case.moisture_pct}:{trial.number}:{load}:{r}", jobs.run_shear, name, options,
                             test.to_dict(), timeout_s,
                             info=_InFlight("run", c.case.moisture_pct, time.monotonic(), trial.id, load, key, r))
        self._maybe_finish(c, trial)

    def _propose(self, c: _Case) -> bool:
        """Create and dispatch the next trial of ``c`` if the budget and batch rule allow."""
        search, refined = split_trials(c.trials, self.budget)
        if refined or len(search) >= self.budget:  # the search is over (a refine that started ends it for good)
            return self._propose_refine(c, search, refined)
        if not c.ready:
            return False
        history = c.history()
        if not c.optimizer.ready(history):
            return False
        others: list[tuple[float, Any]] = []
        if c.optimizer.pooled(history):
            # one surrogate over every moisture: proposal k waits for trials 0 .. k - batch of every moisture
            # that can run (a moisture whose sample failed is left out), so that it is a function of the
            # stored trials alone, whatever the timing
            settled = c.optimizer.settled(len(history))
            for o in self.cases:
                if o is c or o.sample_error is not None:
                    continue
                theirs = o.history()[:settled]
                if len(theirs) < settled or not all(h.finished for h in theirs):
                    return False
                others += [(o.case.moisture_pct, h) for h in theirs]
        values = c.optimizer.propose(history, others)
        trial = self.store.create_trial(self.study_id, c.case.moisture_pct, values, number=len(c.trials))
        c.trials.append(trial)
        self._dispatch_trial(c, trial)
        return True

    def _propose_refine(self, c: _Case, search, refined) -> bool:
        """The next refine trial of ``c`` (optimizer.refine), once every earlier trial has finished."""
        spec = self.study.optimizer.refine
        if spec is None or len(refined) >= spec.trials or not c.large.ready:
            return False
        if not all(t.state.is_finished() for t in c.trials) or search_best(search) is None:
            return False
        proposal = refine_mod.propose(self.study, c.case, search, refined)
        trial = self.store.create_trial(self.study_id, c.case.moisture_pct, proposal.params, number=len(c.trials))
        self._proposals[trial.id] = proposal
        c.trials.append(trial)
        self._dispatch_trial(c, trial)
        return True

    def _marker(self, c: _Case, trial) -> dict[str, Any] | None:
        """What a refine trial's details carry (None for a search trial): see :func:`calib.refine.details`."""
        if c.large is None or not is_refine(trial, self.budget):
            return None
        search, refined = split_trials([t for t in c.trials if t.number < trial.number], self.budget)
        proposal = self._proposals.get(trial.id) or refine_mod.propose(self.study, c.case, search, refined)
        return refine_mod.details(self.study, proposal)

    # ------------------------------------------------------------------ results
    def _case(self, moisture_pct: float) -> _Case:
        return next(c for c in self.cases if c.case.moisture_pct == moisture_pct)

    def _maybe_finish(self, c: _Case, trial) -> None:
        k = len(c.samples)
        runs = [r for r in self.store.runs(trial_id=trial.id) if r.replicate < k]
        if len({(load_key(r.normal_stress_kpa), r.replicate) for r in runs}) < len(c.case.points) * k:
            return
        failed = [r for r in runs if r.status != "COMPLETE"]
        if failed:
            on = (lambda r: f" on replicate {r.replicate}") if k > 1 else (lambda r: "")
            reason = "; ".join(f"{r.normal_stress_kpa:g} kPa{on(r)}: {r.error}" for r in failed)
            self.store.finish_trial(trial.id, TrialState.FAILED, error=reason, details=self._marker(c, trial))
        else:
            self._score_and_finish(c, trial, runs)
        c.trials = self.store.trials(self.study_id, c.case.moisture_pct)
        done = next(t for t in c.trials if t.id == trial.id)
        if self.on_trial is not None:
            self.on_trial(c.case.moisture_pct, done)

    def _score_and_finish(self, c: _Case, trial, runs) -> None:
        taus: dict[float, list[float]] = {}
        for r in sorted(runs, key=lambda r: r.replicate):
            taus.setdefault(load_key(r.normal_stress_kpa), []).append(run_tau(self.study, r))
        try:
            value, se, details = score(self.study, c.case, taus)
        except ValueError as exc:  # a smoothed peak that cannot be read, a non-finite tau
            self.store.finish_trial(trial.id, TrialState.FAILED, error=f"cannot score: {exc}",
                                    details=self._marker(c, trial))
            return
        details.update(self._marker(c, trial) or {})
        if math.isfinite(value):
            self.store.finish_trial(trial.id, TrialState.COMPLETE, objective=value, details=details, objective_se=se)
        else:
            self.store.finish_trial(trial.id, TrialState.FAILED, error=f"objective is not finite ({value})",
                                    details=details)

    def _record(self, job, info: _InFlight, payload: dict[str, Any] | None, error: str | None) -> None:
        c = self._case(info.moisture_pct)
        if info.kind == "deposit":
            key = info.test_key
            where = self.study.deposit_case(c.case).moisture_pct  # the moisture whose material deposited it
            sample, reason = None, None
            if payload is not None and payload.get("ok"):
                sample = Packing.from_dict(payload["packing"])
                self.store.save_sample(key, self.study_id, where, sample)
            else:
                reason = error or payload.get("error", "deposition failed")
                self.store.record_deposit_failure(key, self.study_id, where, reason)
                log.error("moisture %g: deposition of replicate %d%s failed: %s", c.case.moisture_pct, info.replicate,
                          " at the refine fidelity (no refine trials)" if info.large else "", reason)
            for h, r in self._holders(key):  # the samples of the refine fidelity, or of the search, of each sharer
                h.depositing.discard(r)
                h.samples[r], h.sample_errors[r] = sample, reason
            return
        name = self.study.backend.name
        trial = next(t for t in c.trials if t.id == info.trial_id)
        if trial.state.is_finished():  # recorded before (e.g. past its deadline): never again
            log.warning("ignoring a late result for finished trial %d at %g %%", trial.number, c.case.moisture_pct)
            return
        if payload is not None and payload.get("ok"):
            result = ShearResult.from_dict(payload["result"])
            self.store.add_run(trial.id, info.normal_stress_kpa, result.backend or name, info.test_key, "COMPLETE",
                               result=result, wall_s=payload.get("wall_s"), replicate=info.replicate)
        else:
            reason = error or payload.get("error", "unknown failure")
            self.store.add_run(trial.id, info.normal_stress_kpa, name, info.test_key, "FAILED", error=reason,
                               wall_s=None if payload is None else payload.get("wall_s"), replicate=info.replicate)
        self._maybe_finish(c, trial)

    def _collect(self, timeout: float) -> None:
        done, _ = self.executor.wait(list(self.inflight), timeout=timeout)
        for job in done:
            info = self.inflight.pop(job)
            try:
                payload, error = self.executor.result(job), None
            except ExecutorError as exc:
                payload, error = None, f"ExecutorError: {exc}"
            self._record(job, info, payload, error)
        self._enforce_timeouts()

    def _drain(self) -> None:
        """On a clean stop, keep every result that has already arrived."""
        try:
            if self.inflight:
                self._collect(timeout=0)
        except (KeyboardInterrupt, CalibError) as exc:  # a second Ctrl-C, or a broken executor: just stop
            log.warning("stopped without collecting finished jobs: %s", type(exc).__name__)

    def _started(self, job, info: _InFlight) -> float | None:
        """When a worker started ``job`` (an executor that cannot tell: when it was submitted)."""
        started = getattr(self.executor, "started", None)
        return info.submitted if started is None else started(job)

    def _enforce_timeouts(self) -> None:
        """Cancel jobs still running past their deadline (a stopped or stuck worker, a Dask thread).

        The deadline counts from when a worker started the job, so jobs queued
        behind a stuck one are not charged for its time; the stuck job is
        cancelled (its worker replaced) and only its own trial fails.
        """
        now = time.monotonic()
        for job, info in list(self.inflight.items()):
            started = self._started(job, info)
            if not self.timeout.expired(started, now):
                continue
            reason = (f"BackendTimeout: no result {now - started:.0f} s after a worker started it "
                      f"(backend.timeout_s = {self.timeout.describe()}); the job was cancelled and its worker replaced")
            cancel = getattr(self.executor, "cancel", None)
            if cancel is not None:
                cancel(job, reason)
            del self.inflight[job]
            self._record(job, info, None, reason)

    def _beat(self) -> None:
        now = time.monotonic()
        if now - self._last_beat < HEARTBEAT_S:
            return
        self._last_beat = now
        self.store.refresh_lock(self.study_id, "*", self.owner)
        running = [t.id for c in self.cases for t in c.trials if t.state is TrialState.RUNNING]
        if running:
            self.store.heartbeat(running)

    # ------------------------------------------------------------------ the loop
    def run(self) -> list[MoistureSummary]:
        """Run until every moisture content has used its budget.

        Raises:
            Interrupted: on SIGINT (KeyboardInterrupt); the store stays consistent.
            StudyConflict: another coordinator holds this study.
        """
        self.store.acquire_lock(self.study_id, "*", self.owner)
        try:
            self._load_cases()
            while True:  # _fill also finishes what an earlier coordinator left RUNNING
                self._fill()
                if not self.inflight:
                    break
                self._collect(timeout=HEARTBEAT_S)
                self._beat()
        except KeyboardInterrupt:
            self._drain()
            raise Interrupted(
                f"interrupted; finished trials are kept. Continue with `calib resume {self.study.path or 'STUDY.yaml'}`"
            ) from None
        finally:
            self.store.release_lock(self.study_id, "*", self.owner)
        return self.summary()

    def _fill(self) -> None:
        for c in self.cases:
            for h in (c, c.large) if c.large is not None else (c,):
                for r, sample in enumerate(h.samples):
                    if sample is None and r not in h.depositing and h.sample_errors[r] is None:
                        self._submit_deposit(c, r, large=h is c.large)
            for t in c.trials:  # a sample that just arrived: dispatch trials waiting for it
                if t.state is TrialState.RUNNING and not any(i.trial_id == t.id for i in self.inflight.values()):
                    if self._level(c, t)[0].ready:
                        self._dispatch_trial(c, t)
        progressed = True
        while progressed and self._jobs_running() < self.executor.slots:
            progressed = False
            for c in self.cases:  # round-robin over moistures, in order
                if self._jobs_running() >= self.executor.slots:
                    break
                progressed |= self._propose(c)

    def _jobs_running(self) -> int:
        return len(self.inflight)


def run_study(study: Study, *, executor=None, store: TrialStore | None = None, budget: int | None = None,
              on_trial=None, require_existing: bool = False) -> list[MoistureSummary]:
    """Create or continue ``study`` and run it to its budget; see :class:`Calibrator`."""
    from calib.executors import make_executor
    from calib.store.engine import sqlite_path

    own_store = store is None
    own_executor = executor is None
    path = sqlite_path(study.storage_url)
    new_file = path is not None and not path.exists()
    try:
        # An existing store is checked before the executor starts (a bad one costs no cluster start); a new
        # SQLite file is created only once the executor runs, so a failed start (no Dask scheduler there)
        # leaves no database behind. Resume never creates one: a study never run has none.
        if own_store and (require_existing or not new_file):
            store = TrialStore(study.storage_url, create=not require_existing)
            if require_existing and store.find_study(study.name) is None:
                raise StoreError(f"study '{study.name}' was never run in {study.storage_url} (nothing was created); "
                                 f"start it with `calib run {study.path or 'STUDY.yaml'}`")
        if executor is None:
            spec = study.executor
            executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
        if store is None:
            store = TrialStore(study.storage_url)
        cal = Calibrator(study, store, executor, budget=budget, on_trial=on_trial, require_existing=require_existing)
        return cal.run()
    finally:
        if own_executor and executor is not None:
            executor.close()
        if own_store and store is not None:
            store.close()
