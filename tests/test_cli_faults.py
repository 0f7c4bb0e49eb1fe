"""The real `calib` command in a subprocess, on faults and bad input (issue 12, "Defects found").

Each test names the defect it pins. Runs use the closed-form backend double
(tests/fakes.py) through the `calib.backends` entry point of tests/plugin,
with real local worker processes.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import psutil
import pytest
import yaml

from calib.shear import load_label
from calib.store import TrialState, TrialStore
from tests.cli_driver import calib, env
from tests.test_cli import study_doc, write_study


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The single stderr line of a refused command (no traceback), checked for ``needles``."""
    assert proc.returncode != 0, proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("calib: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def stored(db: Path, name: str = "cli"):
    with TrialStore(f"sqlite:///{db}", create=False) as store:
        sid = store.find_study(name).id
        return store.trials(sid), store.runs(study_id=sid)


def workers_of(pid: int) -> list[psutil.Process]:
    """The local worker processes of the coordinator ``pid`` (not multiprocessing's resource tracker)."""
    out = []
    for child in psutil.Process(pid).children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "multiprocessing" in cmd and "resource_tracker" not in cmd:
            out.append(child)
    return out


def wait_for(predicate, timeout: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _runs_stored(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        return len(stored(db)[1])
    except Exception:  # schema being created, or study row not there yet
        return 0


# --------------------------------------------------------------------------- defect 1: a hung worker


def test_a_stopped_worker_fails_only_its_own_trial_and_is_replaced(tmp_path):
    """Defect 1: SIGSTOP one local worker mid-run with backend.timeout_s 5.

    Only the trial whose job was stuck fails (cancelled past its deadline, which
    counts from when a worker started it); the jobs queued behind it run on the
    replacement worker; the stopped worker is killed; the cancelled run is never
    run again.
    """
    doc = study_doc(budget=3, sleep_s=0.3, workers=1)
    doc["lab"]["moistures"] = doc["lab"]["moistures"][:1]
    doc["backend"]["timeout_s"] = 5
    path = write_study(tmp_path, doc)
    db = tmp_path / "study.db"
    proc = subprocess.Popen([sys.executable, "-m", "calib", "run", str(path), "-q"], cwd=tmp_path, env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: _runs_stored(db) >= 1, what="a first stored run")
        [worker] = workers_of(proc.pid)
        worker.send_signal(signal.SIGSTOP)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    trials, runs = stored(db)
    assert len(trials) == 3
    failed = [t for t in trials if t.state is TrialState.FAILED]
    assert len(failed) == 1, [(t.number, t.state, t.error) for t in trials]
    assert "BackendTimeout" in failed[0].error and "cancelled" in failed[0].error
    assert all(t.state is TrialState.COMPLETE for t in trials if t is not failed[0])
    # the stuck run stays FAILED: it was not run again and replaced by a result
    stuck = [r for r in runs if r.trial_id == failed[0].id and r.status == "FAILED"]
    assert len(stuck) == 1 and "BackendTimeout" in stuck[0].error
    assert len(runs) == len({(r.trial_id, r.normal_stress_kpa) for r in runs}) == 9
    assert not worker.is_running() or worker.status() == psutil.STATUS_ZOMBIE, "the stopped worker was not killed"
    assert "failed" in out  # status line of the run


@pytest.mark.slow
def test_under_dask_a_run_past_its_limit_is_cancelled_and_the_study_goes_on(tmp_path):
    """Structure 3, time limits: Dask runs jobs in threads (no alarm there); the coordinator's deadline,
    derived from backend.timeout_s, cancels the run, restarts its worker, and the other trials complete."""
    doc = study_doc(budget=1, sleep_s=600.0)
    doc["lab"]["moistures"] = doc["lab"]["moistures"][:1]
    doc["executor"] = {"kind": "dask", "workers": 3}
    doc["backend"]["timeout_s"] = 2
    path = write_study(tmp_path, doc)
    t0 = time.monotonic()
    r = calib("run", str(path), "-q", cwd=tmp_path, timeout=300)
    assert r.returncode != 0 and "not calibrated" in r.stderr  # the one trial timed out
    assert time.monotonic() - t0 < 200, "the 600 s runs were not stopped"
    trials, runs = stored(tmp_path / "study.db")
    assert [t.state for t in trials] == [TrialState.FAILED]
    assert len(runs) == 3 and all("BackendTimeout" in r.error for r in runs)
    assert "BackendTimeout" in trials[0].error and "cancelled" in trials[0].error


# --------------------------------------------------------------------------- defect 11: orphaned workers


def test_workers_stop_soon_after_their_coordinator_is_killed(tmp_path):
    """Defect 11: kill -9 of the coordinator while its workers compute: they exit within a couple of seconds."""
    path = write_study(tmp_path, study_doc(budget=2, sleep_s=30.0, workers=2))
    db = tmp_path / "study.db"
    proc = subprocess.Popen([sys.executable, "-m", "calib", "run", str(path), "-q"], cwd=tmp_path, env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: db.exists() and len(workers_of(proc.pid)) == 2, what="two workers")
        wait_for(lambda: any(p.cpu_times().user > 0 for p in workers_of(proc.pid)), what="workers busy")
        time.sleep(2.0)  # the workers are inside their 30 s jobs now
        workers = workers_of(proc.pid)
        proc.kill()
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    gone, alive = psutil.wait_procs(workers, timeout=5)
    for p in alive:
        p.kill()
    assert not alive, f"{len(alive)} orphaned worker(s) kept computing"


# --------------------------------------------------------------------------- defect 9: nothing calibrated


@pytest.mark.parametrize("shared", [False, True], ids=["own samples", "shared samples"])
def test_a_failed_deposition_makes_run_fail_and_status_say_why(tmp_path, shared):
    """Defect 9: a moisture whose sample could not be deposited: `run` exits non-zero; `status` names it and why
    (with shared samples, for every moisture that runs on the failed one)."""
    doc = study_doc(budget=2)
    doc["backend"]["options"]["fail_deposit"] = True
    if shared:
        doc["backend"]["shared_samples_moisture_pct"] = 18.7
    path = write_study(tmp_path, doc)
    r = calib("run", str(path), "-q", cwd=tmp_path)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    for m in ("11.2", "18.7"):
        assert f"moisture {m} % was not calibrated" in r.stderr and "would not settle" in r.stderr
    status = calib("status", str(path), cwd=tmp_path)
    assert status.returncode == 0, status.stderr
    lines = [line for line in status.stdout.splitlines() if "x =" in line]
    assert len(lines) == 2 and all("could not be deposited" in line and "would not settle" in line for line in lines)


# --------------------------------------------------------------------------- structure 5: stored loads


def test_a_load_with_many_decimals_runs_scores_and_exports(tmp_path):
    """Structure 5: a lab load of 11.961234 kPa (stored under its canonical key) runs, scores and exports."""
    doc = study_doc(budget=2)
    for m in doc["lab"]["moistures"]:
        m["points"][0]["normal_stress_kpa"] = 11.961234
    path = write_study(tmp_path, doc)
    r = calib("run", str(path), "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    trials, _ = stored(tmp_path / "study.db")
    assert len(trials) == 4 and all(t.state is TrialState.COMPLETE for t in trials)
    e = calib("export", str(path), "-o", str(tmp_path / "table.csv"), cwd=tmp_path)
    assert e.returncode == 0, e.stderr
    table = pd.read_csv(tmp_path / "table.csv")
    column = f"rel_error_{load_label(11.961234)}kpa_pct"  # the canonical key names the column
    assert column in table and table[column].notna().all()


# --------------------------------------------------------------------------- defect 11: plain CSV export


def test_export_csv_is_a_plain_table_and_the_fits_go_beside_it(tmp_path):
    """Defect 11: pandas reads the exported CSV with numeric columns; the fits are in <table>.fits.csv and in JSON."""
    doc = study_doc(budget=3)
    path = write_study(tmp_path, doc)
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    e = calib("export", str(path), "-o", str(tmp_path / "table.csv"), cwd=tmp_path)
    assert e.returncode == 0, e.stderr
    assert "table.fits.csv" in e.stdout
    table = pd.read_csv(tmp_path / "table.csv")
    assert list(table["moisture_pct"]) == [11.2, 18.7]
    for column in ("moisture_pct", "cohesion_normal_pa", "eta_roll", "mean_error_pct", "trials_used"):
        assert table[column].dtype.kind in "fi", column
    fits = pd.read_csv(tmp_path / "table.fits.csv")
    assert sorted(fits["parameter"]) == sorted(["cohesion_normal_pa", "cohesion_shear_pa", "eta_roll", "eta_twist"])
    # two moistures: a straight line through both calibrated points
    for _, f in fits.iterrows():
        assert f["degree"] == 1
        predicted = f["coef_x1"] * table["moisture_pct"] + f["coef_x0"]
        assert predicted.to_numpy() == pytest.approx(table[f["parameter"]].to_numpy(), rel=1e-6)
    j = calib("export", str(path), "--format", "json", cwd=tmp_path)
    assert j.returncode == 0 and '"fits"' in j.stdout and "cohesion_normal_pa" in j.stdout
    stdout = calib("export", str(path), cwd=tmp_path)
    assert len(pd.read_csv(io.StringIO(stdout.stdout))) == 2


# --------------------------------------------------------------------------- defect 3: readers check the spec


def test_status_and_export_refuse_an_edited_study_file(tmp_path):
    """Defect 3: after a lab value is edited, status and export refuse the file as run and resume do."""
    doc = study_doc(budget=2)
    path = write_study(tmp_path, doc)
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    doc["lab"]["moistures"][0]["points"][1]["tau_kpa"] = 19.0
    write_study(tmp_path, doc)
    for command in ("status", "export", "resume"):
        one_line_error(calib(command, str(path), cwd=tmp_path), "different spec", "points[1].tau_kpa")


# --------------------------------------------------------------------------- defect 10: stray files


def test_resume_of_a_study_never_run_creates_nothing(tmp_path):
    """Defect 10: `calib resume` on a study never run says so and leaves no database."""
    path = write_study(tmp_path, study_doc())
    one_line_error(calib("resume", str(path), "-q", cwd=tmp_path), "calib run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.yaml"]


def test_db_current_on_a_missing_file_creates_nothing(tmp_path):
    """Defect 10: `calib db current` on a path that does not exist fails and creates no file."""
    missing = tmp_path / "nothing.db"
    one_line_error(calib("db", "current", "--storage", f"sqlite:///{missing}", cwd=tmp_path), "does not exist")
    assert not missing.exists() and list(tmp_path.iterdir()) == []


def test_a_failed_dask_start_leaves_no_database(tmp_path):
    """Defect 10: a Dask scheduler that is not there: one line, no database."""
    doc = study_doc()
    doc["executor"] = {"kind": "dask", "address": "tcp://127.0.0.1:9"}
    path = write_study(tmp_path, doc)
    one_line_error(calib("run", str(path), "-q", cwd=tmp_path, timeout=180), "Dask")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.yaml"]


# --------------------------------------------------------------------------- defects 6 and 11: db commands


def _foreign_db(path: Path) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
    con.execute("INSERT INTO customers (name) VALUES ('Ada')")
    con.commit()
    con.close()


def _tables(path: Path) -> list[str]:
    con = sqlite3.connect(path)
    try:
        return sorted(r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'"))
    finally:
        con.close()


def test_db_upgrade_refuses_a_foreign_database_and_writes_nothing(tmp_path):
    """Defect 6: a database with other tables and no calib schema is refused in one line; nothing is written."""
    other = tmp_path / "other.db"
    _foreign_db(other)
    before = other.read_bytes()
    one_line_error(calib("db", "upgrade", "--storage", f"sqlite:///{other}", cwd=tmp_path), "customers",
                   "not a calib trial store")
    assert _tables(other) == ["customers"] and other.read_bytes() == before
    cur = calib("db", "current", "--storage", f"sqlite:///{other}", cwd=tmp_path)
    assert cur.returncode != 0 and "not a calib trial store" in cur.stdout and "calib db upgrade" not in cur.stdout


def test_db_current_on_a_newer_database_does_not_advise_an_upgrade(tmp_path):
    """Defect 11: a database newer than this calib: `db current` says so instead of advising `calib db upgrade`."""
    db = tmp_path / "s.db"
    url = f"sqlite:///{db}"
    assert calib("db", "upgrade", "--storage", url, cwd=tmp_path).returncode == 0
    con = sqlite3.connect(db)
    con.execute("UPDATE alembic_version SET version_num = '0099'")
    con.commit()
    con.close()
    cur = calib("db", "current", "--storage", url, cwd=tmp_path)
    assert cur.returncode != 0
    assert "newer than this calib" in cur.stdout and "calib db upgrade" not in cur.stdout


# --------------------------------------------------------------------------- defect 8: output paths


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory):
    folder = tmp_path_factory.mktemp("finished")
    doc = study_doc(budget=2)
    doc["backend"]["options"]["fail_above_pa"] = 0.0  # `simulate` always fails: it must never get that far
    path = write_study(folder, doc)
    r = calib("run", str(path), "-q", cwd=folder)
    assert r.returncode != 0  # every trial failed (fail_above_pa 0): nothing calibrated, said by the exit code
    return path


@pytest.mark.parametrize("where", ["missing-folder", "a-folder"])
def test_export_to_a_bad_path_is_one_line(finished_study, tmp_path, where):
    target = tmp_path / "nowhere" / "t.csv" if where == "missing-folder" else tmp_path
    one_line_error(calib("export", str(finished_study), "-o", str(target), cwd=tmp_path), "-o")
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("name, args, needle", [
    ("t.xlsx", (), "the extension .xlsx names no export format; name a file ending in .csv, .json, .yaml, .yml"),
    ("table", (), "the extension (none) names no export format"),
    ("t.csv", ("--format", "json"), "the extension says csv, --format says json; make them agree"),
])
def test_export_to_a_file_of_another_format_is_one_line(finished_study, tmp_path, name, args, needle):
    one_line_error(calib("export", str(finished_study), "-o", str(tmp_path / name), *args, cwd=tmp_path), needle)
    assert list(tmp_path.iterdir()) == []


def test_export_format_follows_the_file_extension(tmp_path):
    path = write_study(tmp_path, study_doc(budget=2))
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    for name, parse in (("t.json", json.loads), ("t.YAML", yaml.safe_load)):
        proc = calib("export", str(path), "-o", str(tmp_path / name), cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        doc = parse((tmp_path / name).read_text())
        assert doc["study"] == "cli" and doc["fits"], doc.keys()
    proc = calib("export", str(path), "-o", str(tmp_path / "t.csv"), cwd=tmp_path)
    assert proc.returncode == 0 and (tmp_path / "t.fits.csv").is_file(), proc.stderr


def test_report_to_a_bad_path_is_one_line(finished_study, tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("not a folder")
    one_line_error(calib("report", str(finished_study), "-o", str(a_file), cwd=tmp_path))
    assert a_file.read_text() == "not a folder"


def test_simulate_checks_its_json_path_before_it_simulates(finished_study, tmp_path):
    """The backend of this study fails every run: an error about --json proves the path was checked first."""
    args = ["simulate", str(finished_study), "--moisture", "11.2", "--normal-stress", "11.96", "--cohesion", "1e4",
            "--eta", "0.1"]
    one_line_error(calib(*args, "--json", str(tmp_path / "nowhere" / "r.json"), cwd=tmp_path), "--json", "does not exist")
    one_line_error(calib(*args, "--json", str(tmp_path), cwd=tmp_path), "--json", "directory")


@pytest.mark.parametrize("option,value", [("--eta", "inf"), ("--eta", "nan"), ("--cohesion", "-1"), ("--threads", "0")])
def test_simulate_refuses_values_that_cannot_run(finished_study, tmp_path, option, value):
    args = {"--moisture": "11.2", "--normal-stress": "11.96", "--cohesion": "1e4", "--eta": "0.1"}
    args[option] = value
    flat = [x for kv in args.items() for x in kv]
    one_line_error(calib("simulate", str(finished_study), *flat, cwd=tmp_path), option)


# --------------------------------------------------------------------------- defect 11: read-only folder


def _read_only_command(folder: Path, *args: str) -> subprocess.CompletedProcess:
    """Run calib with ``folder`` read-only: a private read-only bind mount (root), else the folder's mode."""
    cmd = [sys.executable, "-m", "calib", *args]
    if os.geteuid() == 0:
        if shutil.which("unshare") is None:
            pytest.skip("needs unshare to make a folder read-only for root")
        script = f'mount --bind "{folder}" "{folder}" && mount -o remount,bind,ro "{folder}" && exec "$@"'
        cmd = ["unshare", "-m", "sh", "-c", script, "sh", *cmd]
    else:
        folder.chmod(0o555)
    try:
        proc = subprocess.run(cmd, cwd=folder.parent, env=env(), capture_output=True, text=True, timeout=120)
    finally:
        folder.chmod(0o755)
    if "mount:" in proc.stderr or "unshare:" in proc.stderr:
        pytest.skip(f"cannot make a read-only folder here: {proc.stderr.strip()}")
    return proc


def test_a_finished_study_in_a_read_only_folder_can_be_read(tmp_path):
    folder = tmp_path / "ro"
    path = write_study(folder, study_doc(budget=2))
    assert calib("run", str(path), "-q", cwd=folder).returncode == 0
    before = sorted(p.name for p in folder.iterdir())
    status = _read_only_command(folder, "status", str(path))
    assert status.returncode == 0, status.stderr
    assert "2 done / 0 failed / 2 budget" in status.stdout
    export = _read_only_command(folder, "export", str(path))
    assert export.returncode == 0, export.stderr
    assert len(pd.read_csv(io.StringIO(export.stdout))) == 2
    assert sorted(p.name for p in folder.iterdir()) == before
