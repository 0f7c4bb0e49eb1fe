"""Schema migrations: a database of revision 0001 is refused, then upgraded with its data."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, inspect, text

from calib.errors import SchemaOutdated, StoreError
from calib.store import TrialStore, current_revision, head_revision, upgrade
from calib.store.migrate import known_revisions
from calib.store.models import Base


def test_revisions_form_one_line():
    assert known_revisions() == ["0001", "0002", "0003", "0004", "0005"]
    assert head_revision() == "0005"


def test_0001_database_is_refused_then_upgraded_with_its_data(sqlite_url, tmp_path, monkeypatch, make_result):
    monkeypatch.chdir(tmp_path)  # the migrations are found from the package, not the working directory
    assert upgrade(sqlite_url, "0001") == "0001"
    assert current_revision(sqlite_url) == "0001"
    engine = create_engine(sqlite_url)
    with engine.begin() as conn:
        assert "heartbeat_at" not in {c["name"] for c in inspect(conn).get_columns("trials")}
        assert "locks" not in inspect(conn).get_table_names()
        conn.execute(
            text(
                "INSERT INTO studies (id, name, spec_json, spec_hash, created_at, calib_version) "
                "VALUES (1, 'old', :spec, 'h-old', '2024-01-02 03:04:05', '0.0.1')"
            ),
            {"spec": json.dumps({"name": "old"})},
        )
        conn.execute(
            text(
                "INSERT INTO trials (id, study_id, moisture_pct, number, params_json, state, objective, created_at, finished_at) "
                "VALUES (7, 1, 12.3, 0, :p, 'COMPLETE', 0.25, '2024-01-02 03:04:06', '2024-01-02 03:05:00')"
            ),
            {"p": json.dumps({"cohesion_pa": 1000.0})},
        )
        res = make_result().to_dict()
        res.pop("packing")
        res["diagnostics"]["missing"] = "NaN"
        conn.execute(
            text(
                "INSERT INTO runs (trial_id, normal_stress_kpa, backend, test_key, status, tau_max_kpa, "
                "displacement_at_peak_mm, result_json, wall_s, created_at) "
                "VALUES (7, 9.8, 'dem', 'old-key', 'COMPLETE', 12.0, 2.0, :r, 1.75, '2024-01-02 03:04:50')"
            ),
            {"r": json.dumps(res)},
        )
    engine.dispose()

    with pytest.raises(SchemaOutdated) as err:
        TrialStore(sqlite_url)
    msg = str(err.value)
    assert f"calib db upgrade --storage {sqlite_url}" in msg and "0001" in msg and head_revision() in msg
    assert current_revision(sqlite_url) == "0001"  # refusing changed nothing

    assert upgrade(sqlite_url) == head_revision()
    with TrialStore(sqlite_url, create=False) as store:
        rec = store.find_study("old")
        assert rec.spec == {"name": "old"} and rec.created_at.year == 2024
        [trial] = store.trials(rec.id)
        assert (trial.id, trial.number, trial.state, trial.objective, trial.heartbeat_at) == (7, 0, "COMPLETE", 0.25, None)
        assert trial.params == {"cohesion_pa": 1000.0}
        run = store.find_run("old-key")
        assert run.result().tau_max_kpa == 12.0 and len(run.result().displacement_mm) == 61
        assert store.create_trial(rec.id, 12.3, {}).number == 1
        store.acquire_lock(rec.id, "*", "h:1:x")  # the tables of 0002 work


def test_head_schema_matches_the_models(sqlite_url):
    upgrade(sqlite_url)
    engine = create_engine(sqlite_url)
    with engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diffs == []


def test_downgrade_path_is_reversible(sqlite_url):
    from alembic import command

    from calib.store.migrate import alembic_config

    upgrade(sqlite_url)
    command.downgrade(alembic_config(sqlite_url), "0001")
    assert current_revision(sqlite_url) == "0001"
    command.downgrade(alembic_config(sqlite_url), "base")
    assert current_revision(sqlite_url) is None
    assert upgrade(sqlite_url) == head_revision()


def test_a_database_newer_than_this_calib_is_refused(sqlite_url):
    upgrade(sqlite_url)
    engine = create_engine(sqlite_url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    engine.dispose()
    with pytest.raises(StoreError, match="0099, newer than this calib") as err:
        TrialStore(sqlite_url)
    assert not isinstance(err.value, SchemaOutdated)


def test_empty_database_without_create_names_the_upgrade_command(sqlite_url, tmp_path):
    (tmp_path / "store.db").touch()
    with pytest.raises(SchemaOutdated, match="calib db upgrade"):
        TrialStore(sqlite_url, create=False)


def test_unknown_revision_is_a_store_error(sqlite_url):
    with pytest.raises(StoreError, match="cannot upgrade"):
        upgrade(sqlite_url, "0042")


# --------------------------------------------------------------------------- where the migrations live

ROOT = Path(__file__).resolve().parents[2]


def test_the_top_level_alembic_folder_does_not_shadow_the_alembic_library():
    """alembic/ has no __init__.py: a regular package anywhere on the path wins over a namespace folder."""
    assert not (ROOT / "alembic" / "__init__.py").exists()
    code = "import sys; sys.path.insert(0, sys.argv[1]); import alembic, alembic.command; print(alembic.__file__)"
    out = subprocess.run([sys.executable, "-c", code, str(ROOT)], cwd=ROOT, capture_output=True, text=True, check=True)
    found = Path(out.stdout.strip()).resolve()
    assert found.name == "__init__.py" and ROOT / "alembic" not in found.parents


def test_a_checkout_migrates_from_the_top_level_folder():
    from calib.store.migrate import script_location

    assert script_location() == ROOT / "alembic"
    assert len(list((ROOT / "alembic" / "versions").glob("0*.py"))) == len(known_revisions())


def test_the_wheel_lists_every_package_of_the_tree():
    """pyproject.toml lists the packages by hand (the migrations folder is mapped in): none may be missing."""
    import tomllib

    from setuptools import find_packages

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = set(find_packages(str(ROOT), include=["calib", "calib.*"]))
    assert tree - listed == set(), "add these packages to [tool.setuptools] packages in pyproject.toml"
    assert {"calib.migrations", "calib.migrations.versions"} <= listed


@pytest.mark.slow
def test_an_installed_wheel_upgrades_a_new_database(tmp_path):
    """pip install of the wheel into a fresh venv, then `calib db upgrade --storage sqlite:///x.db` from elsewhere."""
    import shutil

    source = tmp_path / "source"  # built from a copy: setuptools leaves build/ and *.egg-info in the tree it builds
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", "*.db*",
                                                                "*_report", "benchmarks", "studies", "tests"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(source), "-w", str(wheels)], check=True,
                   capture_output=True, timeout=600)
    [wheel] = wheels.glob("calib-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    assert "calib/migrations/env.py" in names and "calib/migrations/script.py.mako" in names
    assert not any(n.startswith("alembic/") for n in names), "the wheel must not install a top-level alembic"
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    # --ignore-installed: with calib already in the system's site-packages (CI installs it there when no venv
    # is active) pip would call the requirement satisfied and install nothing into the venv
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--ignore-installed", "-q", str(wheel)], check=True,
                   capture_output=True, timeout=600)
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(py), "-c", "import calib.store.migrate as m; print(m.script_location())"], cwd=work,
                           capture_output=True, text=True, check=True)
    assert Path(where.stdout.strip()).is_relative_to(venv)
    up = subprocess.run([str(venv / "bin" / "calib"), "db", "upgrade", "--storage", "sqlite:///x.db"], cwd=work,
                        capture_output=True, text=True, timeout=120)
    assert up.returncode == 0, up.stderr
    assert current_revision(f"sqlite:///{work / 'x.db'}") == head_revision()
