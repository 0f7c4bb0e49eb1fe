"""A reduced twin check of `calib diagnose` on the in-house engine (slow): the diagnosis must not name an effect
other than the one that made the data, and must name none where no effect did.

Each twin is a "lab" data set made by the real engine at smoke fidelity (two of the paper's moisture
contents, its three loads, two lab tests per load on seeds the diagnosis never uses, given as curves),
calibrated with the effect withheld, then diagnosed on three candidate effects. The full benchmark, with
every effect of the library and more twins, is benchmarks/diagnose_twins.py.
"""

from __future__ import annotations

import pytest

from calib.diagnose import Options, diagnose_study
from calib.diagnose.twins import PAPER_MOISTURES, calibrated_twin
from calib.executors import make_executor

pytestmark = pytest.mark.slow

MOISTURES = {m: PAPER_MOISTURES[m] for m in (11.2, 28.2)}
PARAMS = {11.2: {"cohesion_pa": 1.5e4, "eta": 0.06}, 28.2: {"cohesion_pa": 2.0e4, "eta": 0.10}}
LAB_SEEDS = (5_000_001, 5_000_002)
EFFECTS = ("rolling_resistance_unbonded", "bond_reformation", "wall_friction")


def diagnosed_twin(tmp_path, effect: str | None, ex) -> dict:
    study = calibrated_twin(tmp_path, MOISTURES, PARAMS, effect, 1.0, LAB_SEEDS, ex, budget=6)
    return diagnose_study(study, Options(effects=EFFECTS, replicates=3, fresh=1), tmp_path / "diagnosis",
                          executor=ex, say=lambda m: None)


@pytest.fixture(scope="module")
def executor():
    ex = make_executor("local", workers=2)
    yield ex
    ex.close()


def test_a_twin_with_moments_on_unbonded_contacts_is_not_diagnosed_as_another_effect(tmp_path, executor):
    # The spec: the check fails if the diagnosis names the wrong effect. Whether it names the right one or
    # none (a miss) is a chaotic draw of this one small twin: the engine is compiled for the host's CPU, so
    # the twin's curves differ from host to host, and the same commit named the effect on one host and no
    # effect on another (best bond_reformation, p = 0.026 against 0.017 needed). How often the diagnosis
    # names the right effect is measured over many twins in benchmarks/diagnose_twins.py, not here.
    # Bond re-formation is the near twin of this effect (signatures with a cosine near 0.9): where both refits
    # confirm and fit alike, the answer is "one or the other" (not_told_apart_from), which is not a wrong name;
    # naming bond re-formation over it decisively is.
    res = diagnosed_twin(tmp_path, "rolling_resistance_unbonded", executor)
    a = res["answer"]
    assert a["effect"] in ("rolling_resistance_unbonded", None) or "rolling_resistance_unbonded" in a["not_told_apart_from"], \
        a["why"]
    if a["effect"] is not None:
        assert a["confirmed"] is True, a["why"]


def test_a_null_twin_of_the_engine_names_no_effect(tmp_path, executor):
    res = diagnosed_twin(tmp_path, None, executor)
    assert res["answer"]["effect"] is None, res["answer"]["why"]
