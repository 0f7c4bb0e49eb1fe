"""The real `calib` command in a subprocess: bad input, SIGKILL/SIGINT and resume, export, status, report.

Runs use the closed-form backend double (tests/fakes.py), reached through the
`calib.backends` entry point of tests/plugin, with real local worker processes.
"""

from __future__ import annotations

import csv
import io
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import pytest
import yaml

from calib.store import TrialStore

from tests.cli_driver import calib, env




def study_doc(budget: int = 4, sleep_s: float = 0.0, workers: int = 2) -> dict:
    cases = [(11.2, 1379, 42.2, 4.7, [14.42, 17.42, 25.47]), (18.7, 1393, 41.6, 4.8, [12.58, 17.78, 25.06])]
    return {
        "name": "cli",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [
            {"moisture_pct": m, "particle_density_kg_m3": rho, "particle_friction_angle_deg": phi, "timestep_us": dt,
             "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in zip((11.96, 19.61, 29.42), taus)]}
            for m, rho, phi, dt, taus in cases]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"initial_points": 3, "budget": budget, "seed": 11, "batch_size": 2},
        "backend": {"name": "analytic", "fidelity": "smoke", "options": {"sleep_s": sleep_s}},
        "executor": {"kind": "local", "workers": workers},
    }


def write_study(folder: Path, doc: dict, name: str = "study.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(yaml.safe_dump(doc))
    return path


def trials(db: Path) -> list[tuple]:
    with TrialStore(f"sqlite:///{db}", create=False) as store:
        sid = store.find_study("cli").id
        rows = [(t.moisture_pct, t.number, t.state, tuple(sorted(t.params.items())), t.objective) for t in store.trials(sid)]
        runs = store.runs(study_id=sid)
    return rows, runs


# --------------------------------------------------------------------------- bad input


def _bad(doc_or_text, tmp_path: Path):
    folder = tmp_path / "bad"
    folder.mkdir()
    path = folder / "study.yaml"
    path.write_text(doc_or_text if isinstance(doc_or_text, str) else yaml.safe_dump(doc_or_text))
    before = sorted(p.name for p in folder.iterdir())
    proc = calib("run", str(path), cwd=folder)
    after = sorted(p.name for p in folder.iterdir())
    return proc, before, after


def _unknown_key():
    d = study_doc()
    d["optimiser"] = d.pop("optimizer")
    return d, "did you mean 'optimizer'"


def _negative_load():
    d = study_doc()
    d["lab"]["moistures"][1]["points"][0]["normal_stress_kpa"] = -3
    return d, "normal_stress_kpa"


def _moisture_without_data():
    d = study_doc()
    d["lab"]["moistures"][0]["points"] = []
    return d, "points"


def _low_above_high():
    d = study_doc()
    d["parameters"]["eta"] = {"low": 0.4, "high": 0.1}
    return d, "parameters.eta"


@pytest.mark.parametrize("case", [_unknown_key, _negative_load, _moisture_without_data, _low_above_high,
                                  lambda: ("name: [unclosed\n  - : :", "YAML"), lambda: ("just a sentence", "mapping")],
                         ids=["unknown-key", "negative-load", "moisture-without-data", "low-above-high", "not-yaml", "not-a-mapping"])
def test_malformed_study_one_line_no_traceback_no_database(case, tmp_path):
    doc, needle = case()
    proc, before, after = _bad(doc, tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and needle in lines[0]
    assert lines[0].startswith("calib: error: ") and "study.yaml" in lines[0]
    assert before == after, "a malformed study must not write anything"


def test_status_of_a_study_never_run_names_the_command(tmp_path):
    path = write_study(tmp_path, study_doc())
    proc = calib("status", str(path), cwd=tmp_path)
    assert proc.returncode != 0 and "calib run" in proc.stderr
    assert not (tmp_path / "study.db").exists()


# --------------------------------------------------------------------------- kill and resume


def _finished_trials(db: Path) -> list[tuple]:
    """Finished trials, read with plain sqlite3 in read-only mode while a coordinator writes."""
    if not db.exists():
        return []
    try:
        with closing(sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True, timeout=5)) as con:
            return con.execute("SELECT moisture_pct, number FROM trials WHERE state != 'RUNNING'").fetchall()
    except sqlite3.Error:  # the schema is being created
        return []


def _run_until_some_trials(path: Path, db: Path, at_least: int, sig: int) -> tuple[int, str]:
    # a signal the test process ignores (an earlier test may leave SIGINT ignored) stays ignored in
    # its children: give the coordinator the default disposition, as a terminal's calib has. It is set
    # in this process around the start, not with preexec_fn: a preexec_fn makes subprocess fork and
    # run Python in the child, which can hang when the test process holds other threads (numba's
    # parallel pool after the engine's thread tests: seen as a pytest stuck in sched_yield here)
    previous = signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "calib", "run", str(path), "-q"], cwd=path.parent, env=env(),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
        if len(_finished_trials(db)) >= at_least:
            break
    assert proc.poll() is None, f"the study ended before the signal could be sent: {proc.communicate()[1]}"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err


def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path):
    ref = write_study(tmp_path / "ref", study_doc(budget=5, sleep_s=0.15))
    r = calib("run", str(ref), "-q", cwd=ref.parent, timeout=300)
    assert r.returncode == 0, r.stderr
    expected, _ = trials(ref.parent / "study.db")

    cut = write_study(tmp_path / "cut", study_doc(budget=5, sleep_s=0.15))
    db = cut.parent / "study.db"
    rc, _ = _run_until_some_trials(cut, db, at_least=3, sig=signal.SIGKILL)
    assert rc == -signal.SIGKILL
    partial, partial_runs = trials(db)
    assert len(partial) < len(expected)

    r = calib("resume", str(cut), "-q", cwd=cut.parent, timeout=300)
    assert r.returncode == 0, r.stderr
    got, runs = trials(db)
    assert got == expected
    assert len(runs) == len({(x.trial_id, x.normal_stress_kpa) for x in runs}) == len(expected) * 3
    # no finished run was lost or recomputed: every run stored before the kill is still there, unchanged
    kept = {(x.trial_id, x.normal_stress_kpa): x.created_at for x in partial_runs}
    now = {(x.trial_id, x.normal_stress_kpa): x.created_at for x in runs}
    assert all(now[k] == v for k, v in kept.items())

    out = calib("export", str(cut), "--format", "csv", cwd=cut.parent)
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(io.StringIO("".join(l + "\n" for l in out.stdout.splitlines() if not l.startswith("#")))))
    assert [float(row["moisture_pct"]) for row in rows] == [11.2, 18.7]
    for column in ("cohesion_normal_pa", "cohesion_shear_pa", "eta_roll", "eta_twist", "friction_angle_sim_deg",
                   "cohesion_sim_kpa", "rel_error_11.96kpa_pct", "rel_error_29.42kpa_pct", "mean_error_pct",
                   "max_error_pct", "trials_used"):
        assert column in rows[0]
    assert all(int(row["trials_used"]) == 5 for row in rows)


def test_sigint_stops_cleanly_and_resume_finishes(tmp_path):
    # six trials of 3 x 0.3 s per moisture: after two are done the rest take seconds, so the
    # signal always lands while the study is still running, however loaded the machine
    path = write_study(tmp_path, study_doc(budget=6, sleep_s=0.3))
    db = tmp_path / "study.db"
    rc, err = _run_until_some_trials(path, db, at_least=2, sig=signal.SIGINT)
    assert rc == 130, err
    assert "calib resume" in err and "Traceback" not in err
    r = calib("resume", str(path), "-q", cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    got, runs = trials(db)
    assert len(got) == 12 and all(t[2] == "COMPLETE" for t in got)

    status = calib("status", str(path), cwd=tmp_path)
    assert status.returncode == 0
    assert "6 done / 0 failed / 6 budget" in status.stdout

    report = calib("report", str(path), "-o", str(tmp_path / "rep"), cwd=tmp_path, timeout=180)
    assert report.returncode == 0, report.stderr
    names = sorted(p.name for p in (tmp_path / "rep").iterdir())
    for expected in ("convergence.png", "envelopes.png", "fits.png", "index.md", "table.csv", "curves_11.2.png"):
        assert expected in names
    assert (tmp_path / "rep" / "convergence.png").read_bytes()[:4] == b"\x89PNG"


def test_old_schema_is_refused_until_calib_db_upgrade(tmp_path):
    from calib.store.migrate import current_revision, head_revision, upgrade

    path = write_study(tmp_path, study_doc(budget=1))
    url = f"sqlite:///{tmp_path / 'study.db'}"
    upgrade(url, "0001")
    proc = calib("run", str(path), "-q", cwd=tmp_path)
    assert proc.returncode != 0 and "calib db upgrade" in proc.stderr and "Traceback" not in proc.stderr
    assert current_revision(url) == "0001"  # refused without touching it
    up = calib("db", "upgrade", str(path), cwd=tmp_path)
    assert up.returncode == 0, up.stderr
    assert current_revision(url) == head_revision()
    cur = calib("db", "current", "--storage", url, cwd=tmp_path)
    assert "up to date" in cur.stdout


@pytest.mark.slow
def test_same_candidates_whatever_the_executor_and_worker_count(tmp_path):
    """Issue 5, reproducibility: fixed seed and batch size -> the same trials on 1 or 2 local workers and on Dask."""
    tables = {}
    for label, executor in (("local1", {"kind": "local", "workers": 1}), ("local2", {"kind": "local", "workers": 2}),
                            ("dask2", {"kind": "dask", "workers": 2})):
        doc = study_doc(budget=5, sleep_s=0.05)
        doc["executor"] = executor
        path = write_study(tmp_path / label, doc)
        r = calib("run", str(path), "-q", cwd=path.parent, timeout=300)
        assert r.returncode == 0, r.stderr
        tables[label] = trials(path.parent / "study.db")[0]
    assert tables["local1"] == tables["local2"] == tables["dask2"]
    assert len(tables["local1"]) == 10
