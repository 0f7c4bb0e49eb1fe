"""The read side of a study: stored trials as results (best trial, history, summaries).

Status, export and report read results through this module; none of them
imports the calibration loop. The coordinator uses the same functions for
its optimiser history and its final summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Sequence

from calib.errors import StoreError
from calib.optimizer import Observation
from calib.shear import Fidelity
from calib.store import RunRecord, TrialRecord, TrialState, TrialStore

if TYPE_CHECKING:
    from calib.study import Study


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
    best_fidelity: str | None = None  # the refine fidelity if the best trial is a refine trial; None: the study's
    refined: int = 0  # finished refine trials (optimizer.refine)

    @property
    def calibrated(self) -> bool:
        """Whether this moisture has a best trial (at least one COMPLETE trial)."""
        return self.best_trial is not None


def refine_index(trial: TrialRecord) -> int | None:
    """k of a finished refine trial (``optimizer.refine``, :mod:`calib.refine`), from its details; else None."""
    k = (trial.details or {}).get("refine")
    return None if k is None else int(k)


def is_refine(trial: TrialRecord, budget: int | None = None) -> bool:
    """Whether ``trial`` is a refine trial: its details say so (written when it finishes), or, still
    RUNNING without details, its number is at or beyond the search ``budget`` (refine trials are
    numbered after it)."""
    if refine_index(trial) is not None:
        return True
    return budget is not None and trial.details is None and trial.state is TrialState.RUNNING and trial.number >= budget


def split_trials(trials: Iterable[TrialRecord], budget: int | None = None
                 ) -> tuple[list[TrialRecord], list[TrialRecord]]:
    """(search trials, refine trials), each in number order; see :func:`is_refine`."""
    search: list[TrialRecord] = []
    refine: list[TrialRecord] = []
    for t in trials:
        (refine if is_refine(t, budget) else search).append(t)
    return search, refine


def trial_fidelity(trial: TrialRecord) -> str | None:
    """The fidelity a refine trial ran at (its details); None for a search trial (the study's fidelity)."""
    return (trial.details or {}).get("fidelity") if refine_index(trial) is not None else None


def trial_study(study: "Study", trial: TrialRecord) -> "Study":
    """``study`` at the fidelity ``trial`` ran at: the refine fidelity for a refine trial (optimizer.refine)."""
    return study.refine_study() if trial_fidelity(trial) is not None else study


def peak_at_end(displacement_at_peak_mm: float, fidelity: Fidelity) -> bool:
    """The peak is the curve's last sample: the curve was still rising when the run stopped, so its tau_max
    (Eq. 2's maximum) is the stress at the fidelity's shear distance, not a peak of the material."""
    return displacement_at_peak_mm >= fidelity.shear_distance_mm - 0.5 * fidelity.sample_interval_mm


def peaks_at_end(runs: Iterable[RunRecord], fidelity: Fidelity) -> int:
    """How many COMPLETE ``runs`` peak at their curve's last sample (:func:`peak_at_end`)."""
    return sum(r.status == "COMPLETE" and r.displacement_at_peak_mm is not None
               and peak_at_end(r.displacement_at_peak_mm, fidelity) for r in runs)


def observations(trials: Iterable[TrialRecord]) -> list[Observation]:
    """Stored search trials (in number order) as the optimiser sees them.

    Refine trials are left out: they ran on another box, and the search's
    surrogate models the study's own fidelity.
    """
    return [_observation(t) for t in trials if refine_index(t) is None]


def _observation(t: TrialRecord) -> Observation:
    complete = t.state is TrialState.COMPLETE
    d = t.details or {}
    taus = d.get("tau_sim_kpa") if complete else None
    loads = d.get("normal_stress_kpa") if complete else None
    se = d.get("tau_se_kpa") if complete else None
    known = taus is not None and loads is not None and len(taus) == len(loads)
    return Observation(dict(t.params), t.objective if complete else None, t.state.is_finished(),
                       t.objective_se if complete else None,
                       normal_stress_kpa=tuple(float(v) for v in loads) if known else None,
                       tau_kpa=tuple(float(v) for v in taus) if known else None,
                       tau_se_kpa=tuple(float(v) for v in se) if known and se is not None and len(se) == len(taus) else None)


def _lowest(trials: Iterable[TrialRecord]) -> TrialRecord | None:
    done = [t for t in trials if t.state is TrialState.COMPLETE and t.objective is not None]
    return min(done, key=lambda t: (t.objective, t.number)) if done else None


def best_trial(trials: Iterable[TrialRecord]) -> TrialRecord | None:
    """The calibrated trial: the COMPLETE trial with the lowest objective (the earliest on a tie), or None.

    Once a refine trial has finished, the best is taken among the refine
    trials only: their objective is the large box's error, and a large-box
    answer replaces the cheap one.
    """
    trials = list(trials)
    refined = _lowest(t for t in trials if refine_index(t) is not None)
    return refined if refined is not None else _lowest(trials)


def search_best(trials: Iterable[TrialRecord]) -> TrialRecord | None:
    """The best search trial (the study's own fidelity), refine trials left out."""
    return _lowest(t for t in trials if refine_index(t) is None)


def summarize(moisture_pct: float, trials: Sequence[TrialRecord], budget: int,
              sample_error: str | None = None) -> MoistureSummary:
    """Counts (of the search trials; refine trials in ``refined``) and best trial of one moisture content."""
    best = best_trial(trials)
    search, refine = split_trials(trials, budget)
    return MoistureSummary(
        moisture_pct,
        complete=sum(t.state is TrialState.COMPLETE and t.objective is not None for t in search),
        failed=sum(t.state is TrialState.FAILED for t in search),
        running=sum(t.state is TrialState.RUNNING for t in trials),
        budget=budget,
        best_objective=None if best is None else best.objective,
        best_params=None if best is None else dict(best.params),
        best_trial=None if best is None else best.number,
        sample_error=sample_error,
        best_objective_se=None if best is None else best.objective_se,
        best_fidelity=None if best is None else trial_fidelity(best),
        refined=sum(t.state.is_finished() for t in refine),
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
