"""`calib diagnose`: plans, runs and stores the diagnosis runs, then analyses them.

Stages (each resumes from the store; a finished test is never run again,
whichever command ran it):

1. *sensitivities*, on K diagnosis samples per moisture content (the seeds of
   `calib validate`'s fresh samples 0..K-1: never a seed of the search):
   the calibrated parameters ("base") and each searched parameter stepped
   ("d:<name>");
2. *re-tuning* of the base model on those samples: Gauss-Newton steps of every
   moisture's parameters with those sensitivities ("center:<i>"), kept while
   the deviance falls (at most MAX_CENTER_STEPS): the screening then measures
   what re-tuning cannot absorb, not what a rough calibration left over;
3. *screen*: every candidate effect at its probe strength at the re-tuned
   parameters ("probe:<effect>");
4. *refit*, for the base model (the re-tuned point, on H further fresh
   samples too) and the top candidates: a Gauss-Newton step of every
   moisture's parameters with the candidate's shared strength, on the K
   samples and the H fresh ones ("refit:<effect>:<step>"); ``budget`` steps
   each. A candidate's steps use its own sensitivities, measured at the
   re-tuned point with the candidate at its probe strength ("dc:<effect>:<name>",
   K samples): with moments on unbonded contacts, say, tau answers eta
   several times more strongly than in the base model, and a step with the
   base model's sensitivities overshoots; with ``shift``, then two shifted
   starts of every refitted model, the base model too ("shift:<model>:<i>",
   K samples; :mod:`calib.diagnose.shift`) and each moisture's best of the
   three points on the K and the H fresh samples ("refit:<model>:shift");
5. *search* (``search`` > 0), for every refitted model, the base model too: a
   Latin hypercube of every moisture's parameters ("spread:<model>:<i>") and
   ``search`` rounds of the tau surrogate told the model's runs so far
   ("search:<model>:<round>"), on the K samples; for a strength effect, its
   strength's profile: the sensitivities at the best points ("at:<model>",
   "ds:<model>:<name>") and the profile's sets ("profile:<model>:<step>:<j>"),
   on the K samples; then each moisture's best point on the K and the H fresh
   samples ("refit:<model>:best"), which the answer reads instead of the last
   step (:mod:`calib.diagnose.search`).

6. *separating tests* (``separate``), where the answer's effect is not told
   apart from another: both models at their refitted points at loads beyond
   the lab's, on the K samples ("separate:<model>";
   :mod:`calib.diagnose.separate`).

The analysis (:func:`calib.diagnose.analysis.analyse`) needs only the stored
results, so an interrupted diagnosis continues where it stopped.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from calib import jobs
from calib.calibrator import deposit_test
from calib.diagnose.library import LIBRARY, Candidate, candidate, supported
from calib.errors import CalibError, ExecutorError, StoreError, StudyError
from calib.lab import MoistureCase
from calib.results import best_trial, trial_study
from calib.shear import Packing, ShearResult, ShearTest
from calib.store import TrialStore
from calib.study import Study
from calib.timeouts import Timeout

log = logging.getLogger(__name__)

FD_LOG_STEP = math.log(1.5)  # sensitivity step of a log-scaled parameter: x 1.5
FD_LINEAR_STEP = 0.15  # of the range, for a linear one


REFIT_MODES = ("significant", "all")


@dataclass(frozen=True)
class Options:
    """What `calib diagnose` is asked to do."""

    effects: tuple[str, ...] | None = None  # None: every library effect the backend models
    replicates: int = 4  # diagnosis samples per moisture content (K)
    fresh: int = 2  # further fresh samples for the refit's held-out check (H)
    budget: int = 1  # refit steps per refitted model
    #: > 0: then recalibrate every refitted model with its effect on, this many rounds of a GP search per moisture
    #: (:mod:`calib.diagnose.search`), and confirm at each moisture's best point
    search: int = 0
    #: then also run every refitted model, the base model too, at its shifted start (:mod:`calib.diagnose.shift`:
    #: the calibration's trials as a global model of the base model, corrected by the model's own runs) and keep,
    #: per moisture, the lower X2 of the two
    shift: bool = False
    #: where the answer's effect is not told apart from another, run both at loads beyond the lab's and say which
    #: further lab test would tell them apart (:mod:`calib.diagnose.separate`)
    separate: bool = True
    top: int = 3  # refit at most this many candidates (the top one, and the next ones where significant too)
    #: "significant": refit the screening's top candidates (``top``); "all": refit every candidate with its own
    #: sensitivities and name by the refits' likelihood-ratio test alone (the screening only orders them)
    refit: str = "significant"
    lab_cv_pct: float = 0.0  # the lab's relative standard error of tau [%]; 0: exact
    lab_samples: float = 0.0  # > 0: the lab also scatters like the mean of this many simulated samples
    alpha: float = 0.05  # family-wise level of the screening (Bonferroni over the candidates)


@dataclass(frozen=True)
class Job:
    """One planned run: its set, moisture, sample and exact test (without the packing)."""

    label: str
    case: MoistureCase
    seed: int
    load_kpa: float
    test: ShearTest  # packing attached at submission
    deposit: ShearTest  # the test whose deposition gives its sample

    def key_with(self, packing: Packing) -> str:
        """The stored key of this run on its sample (the packing enters the key through its digest)."""
        return self.test.replace(packing=packing).key()


def check_options(study: Study, opts: Options) -> list[Candidate]:
    """The candidates to screen; StudyError (one line) for a bad option."""
    if opts.replicates < 2:
        raise StudyError(f"--replicates {opts.replicates}: the scatter needs at least 2 samples; give --replicates 2 or more")
    if opts.fresh < 0:
        raise StudyError(f"--fresh {opts.fresh}: must be >= 0")
    if opts.refit not in REFIT_MODES:
        raise StudyError(f"--refit {opts.refit}: must be one of {', '.join(REFIT_MODES)}")
    if opts.search < 0:
        raise StudyError(f"--search {opts.search}: must be >= 0 (0: the refit's Gauss-Newton steps alone)")
    if opts.budget < 0:
        raise StudyError(f"--budget {opts.budget}: must be >= 0 (0: screening only)")
    if not (0 <= opts.lab_cv_pct < 100 and math.isfinite(opts.lab_cv_pct)):
        raise StudyError(f"--lab-cv {opts.lab_cv_pct:g}: must be a percentage in [0, 100)")
    if not (opts.lab_samples >= 0 and math.isfinite(opts.lab_samples)):
        raise StudyError(f"--lab-samples {opts.lab_samples:g}: must be a number >= 0 (0: the lab's scatter is --lab-cv alone)")
    from calib.backends.registry import backend_class

    modelled = backend_class(study.backend.name).supported_effects
    if opts.effects is not None:
        chosen = [candidate(n) for n in opts.effects]
        twice = sorted(n for n, times in Counter(c.name for c in chosen).items() if times > 1)
        if twice:
            raise StudyError(f"--effects: {', '.join(twice)} named more than once; name each effect once")
        for c in chosen:
            if not supported(c, modelled):
                raise StudyError(f"--effects: backend '{study.backend.name}' cannot model '{c.name}' ({c.description}); "
                                 f"leave it out or use backend dem")
            if c.active_in(study.effects):
                raise StudyError(f"--effects: '{c.name}' is already on in the study's effects; leave it out")
        if not chosen:
            raise StudyError("--effects: name at least one effect")
        return chosen
    return [c for c in LIBRARY if supported(c, modelled) and not c.active_in(study.effects)]


class Diagnoser:
    """Runs what the diagnosis still needs; the store's only writer meanwhile."""

    def __init__(self, study: Study, store: TrialStore, executor, opts: Options, *,
                 on_progress: Callable[[str], None] | None = None) -> None:
        self.study, self.store, self.executor, self.opts = study, store, executor, opts
        self.candidates = check_options(study, opts)
        self.say = on_progress or (lambda msg: None)
        record = store.find_study(study.name, study.spec(), study.spec_hash())
        if record is None:
            raise StoreError(f"study '{study.name}' is not in {study.storage_url}; calibrate it first with "
                             f"`calib run {study.path or 'STUDY.yaml'}`")
        self.study_id = record.id
        self.cases, self.best, self.skipped = self._calibrated()
        if not self.cases:
            raise CalibError(f"study '{study.name}' has no finished calibration yet (no moisture content has run its "
                             f"budget); run `calib run {study.path or 'STUDY.yaml'}` first")
        self.timeout = Timeout.from_study(study)
        self.moisture_mean = float(np.mean([c.moisture_pct for c in self.cases]))
        self._samples: dict[str, Packing] = {}

    # ------------------------------------------------------------------ what is calibrated
    def _calibrated(self):
        cases, best, skipped = [], {}, []
        budget = self.study.optimizer.budget
        for case in self.study.moistures:
            trials = self.store.trials(self.study_id, case.moisture_pct)
            finished = sum(t.state.value in ("COMPLETE", "FAILED") for t in trials)
            b = best_trial(trials)
            if b is None or finished < budget:
                skipped.append(case.moisture_pct)
                continue
            cases.append(case)
            best[case.moisture_pct] = b
        return cases, best, skipped

    def at(self, case: MoistureCase) -> Study:
        """The study at the fidelity the calibrated trial of ``case`` ran at."""
        return trial_study(self.study, self.best[case.moisture_pct])

    def params(self, case: MoistureCase) -> dict[str, float]:
        return {k: float(v) for k, v in self.best[case.moisture_pct].params.items()}

    def seeds(self) -> tuple[list[int], list[int]]:
        """(diagnosis seeds, fresh seeds): validation seeds 0..K-1 and K..K+H-1."""
        b = self.study.backend
        k, h = self.opts.replicates, self.opts.fresh
        return [b.validation_seed(j) for j in range(k)], [b.validation_seed(k + j) for j in range(h)]

    # ------------------------------------------------------------------ building tests
    def job(self, label: str, case: MoistureCase, seed: int, load_kpa: float, params: Mapping[str, float],
            cand: Candidate | None = None, strength: float = 0.0) -> Job:
        st = self.at(case)
        base = st.shear_test(case, load_kpa, dict(params), seed=seed)
        dep = deposit_test(st, case, seed=seed)
        if cand is not None and strength != 0:
            base = cand.apply(base, strength, case.moisture_pct, self.moisture_mean)
            if cand.changes_deposit:
                dep = dep.replace(effects=cand.effects_at(
                    dep.effects, strength, wall_friction_deg=0.0, particle_friction_deg=dep.particle.friction_deg))
        return Job(label, case, seed, float(load_kpa), base, dep)

    def steps(self, case: MoistureCase, origin: Mapping[str, float] | None = None) -> list[tuple[str, dict[str, float], float]]:
        """(name, stepped parameters, step in the search scale) of every searched parameter, from ``origin``
        (default: the calibrated parameters)."""
        out = []
        p = dict(origin) if origin is not None else self.params(case)
        for d in self.study.parameters.dimensions:
            q = dict(p)
            if d.scale == "log":
                h = FD_LOG_STEP if p[d.name] * 1.5 <= d.high else -FD_LOG_STEP
                q[d.name] = p[d.name] * math.exp(h)
            else:
                h = FD_LINEAR_STEP * (d.high - d.low)
                h = h if p[d.name] + h <= d.high else -h
                q[d.name] = p[d.name] + h
            out.append((d.name, q, h))
        return out

    def step_sets(self, prefix: str, origin: Mapping[float, Mapping[str, float]] | None = None
                  ) -> list[tuple[str, dict[float, dict[str, float]]]]:
        """The sets of :meth:`steps` from ``origin`` (default: the calibrated parameters), as (label
        "<prefix>:<parameter>", the parameters of every moisture)."""
        by = {c.moisture_pct: self.steps(c, None if origin is None else origin[c.moisture_pct]) for c in self.cases}
        return [(f"{prefix}:{d.name}", {m: s[k][1] for m, s in by.items()})
                for k, d in enumerate(self.study.parameters.dimensions)]

    def sensitivity_jobs(self) -> list[Job]:
        """The calibrated parameters ("base") and each searched parameter stepped ("d:<name>"), on the K samples."""
        sets = [("base", {c.moisture_pct: self.params(c) for c in self.cases})] + self.step_sets("d")
        return [j for label, params in sets for j in self.set_jobs(label, params)]

    def set_jobs(self, label: str, params: Mapping[float, Mapping[str, float]], cand: Candidate | None = None,
                 strength: float = 0.0, fresh: bool = False) -> list[Job]:
        """One parameter set per moisture (``params`` by moisture), on the K samples (and the H fresh ones)."""
        seeds, more = self.seeds()
        seeds = seeds + (more if fresh else [])
        return [self.job(label, case, seed, pt.normal_stress_kpa, params[case.moisture_pct], cand, strength)
                for case in self.cases for seed in seeds for pt in case.points]

    def probe_jobs(self, params: Mapping[float, Mapping[str, float]]) -> list[Job]:
        """Every candidate at its probe strength at ``params`` ("probe:<effect>"), on the K samples."""
        return [j for c in self.candidates for j in self.set_jobs(f"probe:{c.name}", params, c, c.probe)]

    def candidate_sensitivity_jobs(self, name: str, params: Mapping[float, Mapping[str, float]]) -> list[Job]:
        """The candidate's own sensitivities: each searched parameter stepped from ``params`` with the candidate
        at its probe strength ("dc:<effect>:<name>"; their origin is the screening's "probe:<effect>"), on the
        K samples. A switch changes how tau answers sigma_coh and eta, so its refit steps with these."""
        cand = candidate(name)
        return [j for label, q in self.step_sets(f"dc:{name}", params) for j in self.set_jobs(label, q, cand, cand.probe)]

    def refit_jobs(self, name: str, step: int | str, params: Mapping[float, Mapping[str, float]], strength: float) -> list[Job]:
        cand = None if name == "base" else candidate(name)
        return self.set_jobs(f"refit:{name}:{step}", params, cand, strength, fresh=True)

    # ------------------------------------------------------------------ running
    def sample(self, deposit_key: str) -> Packing | None:
        """The stored sample of a deposition (cached: a stored sample never changes)."""
        if deposit_key not in self._samples:
            p = self.store.load_sample(deposit_key)
            if p is None:
                return None
            self._samples[deposit_key] = p
        return self._samples[deposit_key]

    def keyed(self, planned: list[Job]) -> list[tuple[Job, str | None]]:
        """Each job with its run's key (None while its sample is not deposited: then it has no run)."""
        out = []
        for j in planned:
            p = self.sample(j.deposit.key())
            out.append((j, None if p is None else j.key_with(p)))
        return out

    def missing(self, planned: list[Job]) -> tuple[list[Job], int]:
        """The jobs whose test has no COMPLETE run in the store, and how many depositions they need."""
        keyed = self.keyed(planned)
        have = self.store.completed_results([k for _, k in keyed if k is not None])
        todo = [j for j, k in keyed if k is None or k not in have]
        deposits = {j.deposit.key() for j in todo}
        return todo, sum(self.sample(k) is None for k in deposits)

    def results(self, planned: list[Job]) -> dict[int, dict[str, Any]]:
        """The stored result of each planned job that has one, by the job's index in ``planned``."""
        keyed = self.keyed(planned)
        have = self.store.completed_results([k for _, k in keyed if k is not None])
        return {i: have[k] for i, (_, k) in enumerate(keyed) if k is not None and k in have}

    def failures(self) -> dict[str, str]:
        return {r.test_key: r.error or "failed" for r in self.store.diagnosis_runs(self.study_id) if r.status != "COMPLETE"}

    def execute(self, planned: list[Job], stage: str) -> None:
        """Run every planned job that has no COMPLETE run; KeyboardInterrupt leaves every arrived run stored."""
        todo, _ = self.missing(planned)
        todo = list({(j.test.key(), j.deposit.key()): j for j in todo}.values())
        if not todo:
            return
        b = self.study.backend
        by_deposit: dict[str, list[Job]] = {}
        for j in todo:
            by_deposit.setdefault(j.deposit.key(), []).append(j)
        inflight: dict[Any, dict[str, Any]] = {}
        pending = list(by_deposit.items())
        runs: list[tuple[Job, Packing]] = []
        total, t0, last = len(todo), time.monotonic(), 0.0
        count = 0
        while pending or runs or inflight:
            while (runs or pending) and len(inflight) < self.executor.slots:
                if runs:
                    j, packing = runs.pop(0)
                    job = self.executor.submit(f"diagnose:{j.label}:{j.case.moisture_pct}:{j.seed}:{j.load_kpa}",
                                               jobs.run_shear, b.name, dict(b.options),
                                               j.test.replace(packing=packing).to_dict(), self.timeout.run_s)
                    inflight[job] = {"kind": "run", "job": j, "key": j.key_with(packing)}
                    continue
                key, group = pending.pop(0)
                sample = self.sample(key)
                if sample is not None:
                    runs += [(j, sample) for j in group]
                    continue
                dep = group[0].deposit
                job = self.executor.submit(f"diagnose-deposit:{group[0].case.moisture_pct}:{dep.seed}", jobs.deposit,
                                           b.name, dict(b.options), dep.to_dict(), self.timeout.run_s)
                inflight[job] = {"kind": "deposit", "key": key, "group": group}
            if not inflight:
                continue
            finished, _ = self.executor.wait(list(inflight), timeout=5.0)
            for fut in finished:
                info = inflight.pop(fut)
                try:
                    payload, error = self.executor.result(fut), None
                except ExecutorError as exc:
                    payload, error = None, f"ExecutorError: {exc}"
                ok = payload is not None and payload.get("ok")
                if info["kind"] == "deposit":
                    group = info["group"]
                    if ok:
                        sample = Packing.from_dict(payload["packing"])
                        self.store.save_sample(info["key"], self.study_id, group[0].case.moisture_pct, sample)
                        self._samples[info["key"]] = sample
                        runs += [(j, sample) for j in group]
                    else:
                        reason = error or payload.get("error", "deposition failed")
                        self.store.record_deposit_failure(info["key"], self.study_id, group[0].case.moisture_pct, reason)
                        for j in group:
                            self._store(j, j.test.key(), None, f"deposition of the sample failed: {reason}", None)
                            count += 1
                    continue
                j = info["job"]
                if ok:
                    self._store(j, info["key"], ShearResult.from_dict(payload["result"]), None, payload.get("wall_s"))
                else:
                    self._store(j, info["key"], None, error or payload.get("error", "unknown failure"),
                                None if payload is None else payload.get("wall_s"))
                count += 1
                now = time.monotonic()
                if now - last > 10 or count == total:
                    last = now
                    self.say(f"  {stage}: {count}/{total} runs ({now - t0:.0f} s)")

    def _store(self, j: Job, key: str, result: ShearResult | None, error: str | None, wall_s: float | None) -> None:
        b = self.study.backend
        if result is not None:
            self.store.add_diagnosis_run(self.study_id, key, j.label, j.case.moisture_pct, j.seed, j.load_kpa,
                                         result.backend or b.name, "COMPLETE", result=result, wall_s=wall_s)
        else:
            log.error("diagnosis run %s at %g %%, seed %d, %g kPa failed: %s", j.label, j.case.moisture_pct, j.seed,
                      j.load_kpa, error)
            self.store.add_diagnosis_run(self.study_id, key, j.label, j.case.moisture_pct, j.seed, j.load_kpa,
                                         b.name, "FAILED", error=error, wall_s=wall_s)


__all__ = ["Diagnoser", "Job", "Options", "check_options"]
