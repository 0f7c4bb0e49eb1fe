"""Reading a finished main job's store from a benchmark script (import it from a script in this folder)."""

from __future__ import annotations

import os

from calib.store import TrialStore
from calib.study import load_study
from calib.validate import Validator


def labels_for(paths: list[str], labels: list[str] | None) -> list[str]:
    """One label per study file: the ones given, or each file's folder name."""
    labels = labels or [os.path.basename(os.path.dirname(os.path.abspath(p))) for p in paths]
    if len(labels) != len(paths):
        raise SystemExit("--labels: one per study")
    return labels


def open_validated(path: str):
    """(study, store, study id) of a study calibrated by `calib run` and validated by `calib validate`."""
    study = load_study(path)
    store = TrialStore(study.storage_url, create=False)
    record = store.find_study(study.name, study.spec(), study.spec_hash())
    if record is None:
        raise SystemExit(f"{path}: the study is not in its store; run calib run and calib validate first")
    return study, store, record.id


class PlanValidator(Validator):
    """`calib validate`'s machinery on a given plan of (case, trial, seed) instead of each moisture's calibrated trial
    on the study's validation seeds: the runs are stored as that trial's validation runs, so nothing runs twice."""

    def __init__(self, *args, plan: list, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._plan = list(plan)

    def plan(self):
        return list(self._plan)
