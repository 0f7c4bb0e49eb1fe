"""studies/tiny_yade.yaml calibrates end to end on the real Yade (marked ``yade``).

Skips when Yade is absent; fails instead with ``CALIB_REQUIRE_YADE=1``.
The jobs run inline (tests/fakes.py InlineExecutor) so that this test holds
one core; every shear test is still a real Yade process.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import pytest

from calib.calibrator import run_study
from calib.store import TrialStore
from calib.study import load_study
from tests import fakes

ROOT = Path(__file__).resolve().parents[3]


@pytest.mark.yade
def test_tiny_yade_study_calibrates_two_trials(tmp_path):
    if shutil.which(os.environ.get("CALIB_YADE") or "yade") is None:
        if os.environ.get("CALIB_REQUIRE_YADE") == "1":
            pytest.fail("CALIB_REQUIRE_YADE=1 but no Yade executable found (apt-get install -y yade)")
        pytest.skip("Yade is not installed here (apt-get install -y yade)")
    url = f"sqlite:///{tmp_path / 'tiny_yade.db'}"
    study = load_study(ROOT / "studies" / "tiny_yade.yaml", storage_url=url)
    assert study.backend.name == "yade"
    summaries = run_study(study, executor=fakes.InlineExecutor(slots=2))
    assert len(summaries) == 1
    s = summaries[0]
    assert s.sample_error is None
    assert (s.complete, s.failed) == (2, 0)
    assert s.best_objective is not None and math.isfinite(s.best_objective)
    with TrialStore(url, create=False) as store:
        sid = store.find_study("tiny_yade").id
        runs = store.runs(study_id=sid)
        assert len(runs) == 2 * 3  # two trials, three normal loads each
        results = [r.result() for r in runs]
    assert all(r.backend == "yade" and r.backend_version.startswith("Yade ") for r in results)
    # every run of a trial started from the one shared Yade-deposited sample
    assert len({r.counts["spheres"] for r in results}) == 1
