"""Bad study input through the real `calib` command (issue 12): one line, non-zero exit, no traceback, nothing written.

Runs use the closed-form backend double (tests/fakes.py) through the
`calib.backends` entry point of tests/plugin, as tests/test_cli.py does.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Callable

import pytest
import yaml
from sqlalchemy.engine import make_url

from tests.cli_driver import calib
from tests.files import tree
LOADS = (11.96, 19.61, 29.42)


def moisture(x: float, taus=(12.58, 17.78, 25.06), loads=LOADS) -> dict:
    return {"moisture_pct": x, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6, "timestep_us": 4.8,
            "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in zip(loads, taus)]}


def study_doc() -> dict:
    return {
        "name": "input",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [moisture(11.2, (14.42, 17.42, 25.47)), moisture(18.7)]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"initial_points": 2, "budget": 2, "seed": 3, "batch_size": 1},
        "backend": {"name": "analytic", "fidelity": "smoke"},
        "executor": {"kind": "local", "workers": 1},
    }


def _set(path: str, value) -> Callable[[dict], None]:
    def apply(d: dict) -> None:
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = d
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return apply


def _append_moisture(x: float) -> Callable[[dict], None]:
    return lambda d: d["lab"]["moistures"].append(moisture(x))


SHEAR_DUP_COLUMN = ("moisture_pct,normal_stress_kpa,tau_measured_kpa,tau_measured_kpa\n"
                    "18.7,11.96,12.58,99\n18.7,19.61,17.78,99\n18.7,29.42,25.06,99\n")
MATERIALS = "moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us\n18.7,1393,41.6,4.8\n"


def _csv_lab(shear: str) -> Callable[[dict], None]:
    def apply(d: dict) -> None:
        d["lab"] = {"materials": "m.csv", "shear_strength": "s.csv"}
        d["_files"] = {"m.csv": MATERIALS, "s.csv": shear}

    return apply


BAD = [
    ("moisture-key", _append_moisture(18.7004), "lab.moistures gives moisture_pct 18.7 ([1]) and 18.7004 ([2])"),
    ("load-key", _set("lab.moistures.1.points.1.normal_stress_kpa", 11.96001),
     "has two points at normal_stress_kpa 11.96 ([0]) and 11.96001 ([1])"),
    ("one-load", _set("lab.moistures.1.points", [{"normal_stress_kpa": 11.96, "tau_kpa": 12.58}]),
     "lab.moistures[1].points has 1 normal load (11.96 kPa)"),
    ("csv-duplicate-column", _csv_lab(SHEAR_DUP_COLUMN), "has column tau_measured_kpa twice"),
    ("sqlite-memory", _set("storage", "sqlite://"), "an in-memory SQLite database"),
    ("postgres-bracket", _set("storage", "postgresql://[::1"), "storage must be an SQLAlchemy URL"),
    ("fidelity-preset-list", _set("backend.fidelity", {"preset": ["smoke"]}), "backend.fidelity.preset must be a preset name"),
    ("fidelity-int-key", _set("backend.fidelity", {"preset": "smoke", 3: 1.0}), "backend.fidelity has a key 3 that is not a name"),
    ("fidelity-text-value", _set("backend.fidelity", {"preset": "smoke", "mass_scale": "heavy"}),
     "backend.fidelity.mass_scale must be a number, got str 'heavy'"),
    ("dask-address", lambda d: d.update(executor={"kind": "dask", "address": "not-an-address"}),
     "executor.address lacks the port"),
    ("initial-points", _set("optimizer.initial_points", 1_000_000), "optimizer.initial_points must be <= the budget (2)"),
    ("friction-zero", _set("lab.moistures.0.particle_friction_angle_deg", 0), "a frictionless heap never comes to rest"),
    ("alpha-kr-zero", _set("material.alpha_kr", 0), "material.alpha_kr is 0, so contacts have no rolling stiffness"),
    ("diameter-50mm", lambda d: d["material"].update(diameter_mm=50, diameter_std_mm=0),
     "material.diameter_mm is 50 mm, but the box at backend.fidelity (box_scale 0.25) is 15 mm long"),
    ("timestep-above-critical", lambda d: (d["backend"].update(timestep="lab"), d["lab"]["moistures"][0].update(timestep_us=20)),
     "above the critical time step of Eq. 23"),
    ("unknown-option", _set("backend.options", {"sleep": 0.1}), "unknown key backend.options.sleep: backend 'analytic' takes"),
]


@pytest.mark.parametrize("mutate, needle", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, mutate, needle: str) -> None:
    folder = tmp_path / "bad"
    folder.mkdir()
    doc = copy.deepcopy(study_doc())
    mutate(doc)
    for name, text in doc.pop("_files", {}).items():
        (folder / name).write_text(text)
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    before = tree(folder)
    proc = calib("run", str(path), "-q", cwd=folder)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"calib: error: {path}: ") and needle in lines[0], lines[0]
    assert tree(folder) == before, "bad input must not write anything"
    assert proc.stdout == ""


@pytest.mark.parametrize("name", ["p_what?", "pct%41"])
def test_study_in_an_odd_folder_keeps_its_database_beside_it(tmp_path: Path, name: str) -> None:
    folder = tmp_path / name
    folder.mkdir()
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(study_doc()))
    proc = calib("run", str(path), "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    db = folder / "study.db"
    assert db.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # nothing beside the folder (no "p_what" file)
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith("study.db-")) == ["study.db", "study.yaml"]
    # the printed store is that file
    first = proc.stdout.splitlines()[0]
    assert first.startswith("study 'input' (") and first.endswith("):"), proc.stdout
    assert Path(make_url(first[len("study 'input' ("):-2]).database) == db.resolve()
    status = calib("status", str(path), cwd=tmp_path)
    assert status.returncode == 0, status.stderr
    assert "2 done / 0 failed / 2 budget" in status.stdout


def test_a_load_with_six_decimals_runs_to_the_end(tmp_path: Path) -> None:
    doc = study_doc()
    doc["lab"]["moistures"][1] = moisture(18.7, loads=(11.961234, 19.61, 29.42))
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(doc))
    proc = calib("run", str(path), "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    status = calib("status", str(path), cwd=tmp_path)
    assert status.returncode == 0, status.stderr
    assert status.stdout.count("2 done / 0 failed / 2 budget") == 2, status.stdout


def test_semicolon_csv_with_blank_lines_runs(tmp_path: Path) -> None:
    doc = study_doc()
    doc["lab"] = {"materials": "m.csv", "shear_strength": "s.csv"}
    (tmp_path / "m.csv").write_text("\n\n" + MATERIALS.replace(",", ";").replace(".", ","))
    (tmp_path / "s.csv").write_text("\n" + "moisture_pct;normal_stress_kpa;tau_measured_kpa\n"
                                    "18,7;11,96;12,58\n18,7;19,61;17,78\n18,7;29,42;25,06\n")
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(doc))
    proc = calib("run", str(path), "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "x =  18.7 %  trials 2 done / 0 failed / 2 budget" in proc.stdout, proc.stdout


def test_a_study_named_in_any_script_runs_reports_and_exports(tmp_path: Path) -> None:
    name = "Hirse – Feuchte µ 小米"
    doc = dict(study_doc(), name=name)
    folder = tmp_path / "Ünïcode folder"
    folder.mkdir()
    path = folder / "Hirse.yaml"
    path.write_text(yaml.safe_dump(doc, allow_unicode=True), encoding="utf-8")
    run = calib("run", str(path), "-q", cwd=tmp_path)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    assert run.stdout.splitlines()[0].startswith(f"study '{name}' ("), run.stdout
    status = calib("status", str(path), cwd=tmp_path)
    assert status.returncode == 0 and status.stdout.count("2 done / 0 failed / 2 budget") == 2, status.stdout + status.stderr
    export = calib("export", str(path), "--format", "json", cwd=tmp_path)
    assert export.returncode == 0, export.stderr
    assert json.loads(export.stdout)["study"] == name
    report = calib("report", str(path), "-o", str(folder / "rep"), cwd=tmp_path)
    assert report.returncode == 0, report.stderr
    page = (folder / "rep" / "index.html").read_text(encoding="utf-8")
    assert f"<title>Calibration report: {name}</title>" in page


@pytest.mark.parametrize("args", [
    ("run", "{study}", "-q", "--storage", "sqlite:///{long}/a.db"),
    ("export", "{study}", "-o", "{long}.csv"),
    ("db", "upgrade", "--storage", "sqlite:///{long}.db"),
])
def test_a_path_the_system_refuses_is_one_line(tmp_path: Path, args) -> None:
    # a file name over 255 bytes: os.stat raises ENAMETOOLONG wherever the path is first looked at
    folder = tmp_path / "s"
    folder.mkdir()
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(study_doc()))
    before = tree(folder)
    proc = calib(*(a.format(study=path, long="n" * 300) for a in args), cwd=folder)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("calib: error: ") and "File name too long" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and tree(folder) == before
