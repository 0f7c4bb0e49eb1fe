"""The read side of a study: stored trials as results (best trial, history, summaries).

Status, export and report read results through this module; none of them
imports the calibration loop. The coordinator uses the same functions for
its optimiser history and its final summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

from calib.errors import StoreError
from calib.optimizer import Observation
from calib.store import TrialRecord, TrialState, TrialStore


@dataclass(frozen=True)
class MoistureSummary:
    """Counts and best trial of one moisture content; ``sample_error`` says why it did not run."""

    moisture_pct: float
    complete: int
    failed: int
    running: int
    budget: int
    best_objective: float | None
    best_params: dict[str, float] | None
    best_trial: int | None
    sample_error: str | None = None
    best_objective_se: float | None = None  # over replicate samples; None: unknown

    @property
    def calibrated(self) -> bool:
        """Whether this moisture has a best trial (at least one COMPLETE trial)."""
        return self.best_trial is not None


def observations(trials: Iterable[TrialRecord]) -> list[Observation]:
    """Stored trials (in number order) as the optimiser sees them."""
    return [Observation(dict(t.params), t.objective if t.state is TrialState.COMPLETE else None, t.state.is_finished(),
                        t.objective_se if t.state is TrialState.COMPLETE else None)
            for t in trials]


def best_trial(trials: Iterable[TrialRecord]) -> TrialRecord | None:
    """The COMPLETE trial with the lowest objective (the earliest on a tie), or None."""
    done = [t for t in trials if t.state is TrialState.COMPLETE and t.objective is not None]
    return min(done, key=lambda t: (t.objective, t.number)) if done else None


def summarize(moisture_pct: float, trials: Sequence[TrialRecord], budget: int,
              sample_error: str | None = None) -> MoistureSummary:
    """Counts and best trial of one moisture content."""
    best = best_trial(trials)
    return MoistureSummary(
        moisture_pct,
        complete=sum(t.state is TrialState.COMPLETE and t.objective is not None for t in trials),
        failed=sum(t.state is TrialState.FAILED for t in trials),
        running=sum(t.state is TrialState.RUNNING for t in trials),
        budget=budget,
        best_objective=None if best is None else best.objective,
        best_params=None if best is None else dict(best.params),
        best_trial=None if best is None else best.number,
        sample_error=sample_error,
        best_objective_se=None if best is None else best.objective_se,
    )


def open_results(study) -> tuple[TrialStore, int]:
    """Open the study's store for reading: never creates or writes anything.

    Runs the same spec check as ``calib run`` and ``calib resume``: a study
    file changed since the study was stored is refused, naming the change.

    Raises:
        StoreError: no database, or the study is not in it.
        StudyConflict: the stored spec differs from the study file.
    """
    store = TrialStore(study.storage_url, readonly=True)
    try:
        record = store.find_study(study.name, study.spec(), study.spec_hash())
        if record is None:
            raise StoreError(
                f"study '{study.name}' has no results in {study.storage_url}; run `calib run {study.path or 'STUDY.yaml'}` first"
            )
    except BaseException:
        store.close()
        raise
    return store, record.id
