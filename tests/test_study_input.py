"""Study input (issue 12): canonical keys, lab data, CSV dialects, storage URLs, fidelity, executor, physics.

Each case loads a real study file and checks the one-line message against
what the spec asks for; every refusal leaves the folder as it was.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest

from calib.shear.keys import LOAD_DECIMALS
import yaml
from sqlalchemy.engine import make_url

from calib.addresses import dask_address_problem, executor_address_problem
from calib.errors import ExecutorError, StudyError
from calib.executors import make_executor
from calib.shear import load_key, moisture_key
from calib.study import load_study
from tests.files import tree

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "studies"
LOADS = (11.96, 19.61, 29.42)


def moisture(x: float, loads=LOADS, taus=(12.58, 17.78, 25.06), dt_us: float | None = 4.8, friction: float = 41.6) -> dict:
    m = {"moisture_pct": x, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": friction,
         "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in zip(loads, taus)]}
    if dt_us is not None:
        m["timestep_us"] = dt_us
    return m


@pytest.fixture
def doc() -> dict[str, Any]:
    """The quick study with inline lab data at two moistures."""
    d = yaml.safe_load((STUDIES / "quick.yaml").read_text())
    d["lab"] = {"moistures": [moisture(11.2, taus=(14.42, 17.42, 25.47)), moisture(18.7)]}
    d["backend"].pop("shared_samples_moisture_pct", None)  # the main job's 23.6 % is not in these lab data
    return d


def write(folder: Path, data: Any, name: str = "study.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def refused(folder: Path, data: Any) -> str:
    """The one-line message of loading ``data`` as a study in ``folder``; asserts nothing was written."""
    path = write(folder, data)
    before = tree(folder)
    with pytest.raises(StudyError) as err:
        load_study(path)
    assert tree(folder) == before
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg


# --------------------------------------------------------------------------- canonical keys


def test_two_moistures_with_one_key_are_refused_naming_both(tmp_path: Path, doc: dict) -> None:
    assert moisture_key(18.7) == moisture_key(18.7004)
    doc["lab"]["moistures"].append(moisture(18.7004))
    msg = refused(tmp_path, doc)
    assert "lab.moistures gives moisture_pct 18.7 ([1]) and 18.7004 ([2])" in msg, msg
    assert "one value to 3 decimals" in msg


@pytest.mark.parametrize("a, b", [(11.96, 11.96001), (100.0001, 100.0002), (29.42, 29.42)])
def test_two_loads_with_one_key_are_refused_naming_both(tmp_path: Path, doc: dict, a: float, b: float) -> None:
    doc["lab"]["moistures"][1] = moisture(18.7, loads=(a, b, 150.0), taus=(10.0, 11.0, 90.0))
    if load_key(a) != load_key(b):  # two loads by the canonical key: both kept, each its own
        case = load_study(write(tmp_path, doc)).moisture(18.7)
        assert case.normal_stresses_kpa == [a, b, 150.0]
        return
    msg = refused(tmp_path, doc)
    assert f"lab.moistures[1].points has two points at normal_stress_kpa {a!r} ([0]) and {b!r} ([1])" in msg, msg
    assert "give one (averaged) peak stress per load" in msg


def test_a_load_with_six_decimals_is_accepted_as_given(tmp_path: Path, doc: dict) -> None:
    doc["lab"]["moistures"][1] = moisture(18.7, loads=(11.961234, 19.61, 29.42))
    study = load_study(write(tmp_path, doc))
    case = study.moisture(18.7)
    assert case.normal_stresses_kpa == [11.961234, 19.61, 29.42]
    assert abs(load_key(case.points[0].normal_stress_kpa) - 11.961234) <= 0.5 * 10.0**-LOAD_DECIMALS
    # the lookup goes by the key too: 18.7004 is moisture 18.7
    assert study.moisture(18.7004) is case


def _csv_study(folder: Path, doc: dict, materials: str | bytes, shear: str | bytes) -> dict:
    (folder / "data").mkdir(parents=True, exist_ok=True)
    for name, content in (("m.csv", materials), ("s.csv", shear)):
        path = folder / "data" / name
        path.write_bytes(content) if isinstance(content, bytes) else path.write_text(content)
    d = copy.deepcopy(doc)
    d["lab"] = {"materials": "data/m.csv", "shear_strength": "data/s.csv"}
    return d


MATERIALS = "moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us\n11.2,1379,42.2,4.7\n18.7,1393,41.6,4.8\n"
SHEAR = ("moisture_pct,normal_stress_kpa,tau_measured_kpa\n11.2,11.96,14.42\n11.2,19.61,17.42\n11.2,29.42,25.47\n"
         "18.7,11.96,12.58\n18.7,19.61,17.78\n18.7,29.42,25.06\n")


def test_csv_rows_of_one_moisture_written_two_ways_are_refused(tmp_path: Path, doc: dict) -> None:
    shear = SHEAR.replace("18.7,29.42", "18.7004,29.42")
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "lab.shear_strength (data/s.csv) gives moisture_pct 18.7 (line 5) and 18.7004 (line 7)" in msg, msg


def test_csv_moisture_differing_between_the_two_files_is_refused(tmp_path: Path, doc: dict) -> None:
    shear = SHEAR.replace("18.7,", "18.7004,")
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "moisture_pct 18.7 (lab.materials line 3) and 18.7004 (lab.shear_strength line 5)" in msg, msg


def test_csv_loads_with_one_key_name_both_lines(tmp_path: Path, doc: dict) -> None:
    shear = SHEAR.replace("18.7,19.61,17.78", "18.7,11.96001,17.78")
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "has two points at normal_stress_kpa 11.96 (line 5) and 11.96001 (line 6)" in msg, msg


# --------------------------------------------------------------------------- the envelope needs two loads


def test_a_moisture_with_one_load_is_refused_inline(tmp_path: Path, doc: dict) -> None:
    doc["lab"]["moistures"][1] = moisture(18.7, loads=(11.96,), taus=(12.58,))
    msg = refused(tmp_path, doc)
    assert "lab.moistures[1].points has 1 normal load (11.96 kPa)" in msg, msg
    assert "at least 2 distinct normal loads" in msg


def test_a_moisture_with_one_csv_row_is_refused_naming_the_row(tmp_path: Path, doc: dict) -> None:
    shear = "".join(line + "\n" for line in SHEAR.splitlines() if not line.startswith(("18.7,19.61", "18.7,29.42")))
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "lab.shear_strength (data/s.csv): moisture_pct 18.7 (line 5) has 1 normal load (11.96 kPa)" in msg, msg
    # leaving that moisture out is fine
    d = _csv_study(tmp_path, doc, MATERIALS, shear)
    d["lab"]["moisture_pct"] = [11.2]
    assert [c.moisture_pct for c in load_study(write(tmp_path, d)).moistures] == [11.2]


# --------------------------------------------------------------------------- CSV dialects


def test_duplicated_csv_column_is_refused(tmp_path: Path, doc: dict) -> None:
    shear = SHEAR.replace("tau_measured_kpa\n", "tau_measured_kpa,tau_measured_kpa\n", 1)
    shear = "\n".join(line + (",99" if i else "") for i, line in enumerate(shear.splitlines())) + "\n"
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "has column tau_measured_kpa twice (columns 3 and 4); keep one" in msg, msg


def test_blank_lines_before_the_header_are_skipped(tmp_path: Path, doc: dict) -> None:
    study = load_study(write(tmp_path, _csv_study(tmp_path, doc, "\n\n" + MATERIALS, "\n \n" + SHEAR)))
    assert [c.moisture_pct for c in study.moistures] == [11.2, 18.7]
    assert study.moisture(18.7).taus_kpa == [12.58, 17.78, 25.06]
    # line numbers stay those of the file
    bad = SHEAR.replace("18.7,19.61,17.78", "18.7,19.61,-1")
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, "\n\n" + bad))
    assert "line 8: tau_measured_kpa must be > 0, got -1" in msg, msg


def test_semicolon_csv_with_decimal_commas_reads_the_same(tmp_path: Path, doc: dict) -> None:
    plain = load_study(write(tmp_path, _csv_study(tmp_path, doc, MATERIALS, SHEAR)))
    semi = _csv_study(tmp_path / "semi", doc, MATERIALS.replace(",", ";").replace(".", ","), SHEAR.replace(",", ";").replace(".", ","))
    study = load_study(write(tmp_path / "semi", semi))
    assert study.moistures == plain.moistures
    assert study.spec_hash() == plain.spec_hash()


def _bytes_study(folder: Path, doc: dict, materials: bytes, shear: bytes) -> Path:
    return write(folder, _csv_study(folder, doc, materials, shear))


# an extra column whose header is not ASCII: ignored, but it must decode
SHEAR_NOTE = SHEAR.replace("tau_measured_kpa\n", "tau_measured_kpa,Bemerkung µ/°\n", 1)


@pytest.mark.parametrize("encoding, delimiter, decimal", [
    ("utf-8-sig", ",", "."),   # Excel's "CSV UTF-8": a byte-order mark
    ("cp1252", ",", "."),      # Excel's plain "CSV" on Windows
    ("cp1252", ";", ","),      # the same in a German locale
    ("utf-16", "\t", "."),     # Excel's "Unicode text": UTF-16 with its mark, tab-separated
    ("utf-8", "\t", ","),      # tab-separated with decimal commas
], ids=["utf8-bom", "cp1252", "cp1252-semicolon", "utf16-tab", "tab-decimal-comma"])
def test_csv_as_spreadsheets_save_it_reads_the_same(tmp_path: Path, doc: dict, encoding: str, delimiter: str,
                                                    decimal: str) -> None:
    plain = load_study(write(tmp_path, _csv_study(tmp_path, doc, MATERIALS, SHEAR_NOTE)))

    def saved(text: str) -> bytes:  # as the spreadsheet writes it: its delimiter, decimal mark, CRLF, encoding
        rows = [[cell.replace(".", decimal) if i else cell for cell in line.split(",")] for i, line in enumerate(text.splitlines())]
        return "".join(delimiter.join(row) + "\r\n" for row in rows).encode(encoding)

    study = load_study(_bytes_study(tmp_path / "saved", doc, saved(MATERIALS), saved(SHEAR_NOTE)))
    assert study.moistures == plain.moistures
    assert study.spec_hash() == plain.spec_hash()


def test_a_study_file_saved_as_utf16_or_cp1252_loads(tmp_path: Path, doc: dict) -> None:
    d = dict(doc, description="Hirse, Feuchte 18,7 % (µ, °)")
    text = yaml.safe_dump(d, sort_keys=False, allow_unicode=True)
    plain = load_study(write(tmp_path, d))
    for encoding in ("utf-16", "cp1252", "utf-8-sig"):
        path = tmp_path / f"{encoding}.yaml"
        path.write_bytes(text.encode(encoding))
        study = load_study(path)
        assert study.description == d["description"]
        assert study.spec_hash() == plain.spec_hash()


def test_a_binary_file_given_as_csv_is_refused_in_one_line(tmp_path: Path, doc: dict) -> None:
    path = _bytes_study(tmp_path, doc, b"PK\x03\x04\x00\x00 not a csv", SHEAR.encode())
    before = tree(tmp_path)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert "\n" not in msg and "is not a text file (it holds NUL bytes); save it as CSV or text" in msg, msg
    assert "m.csv" in msg and tree(tmp_path) == before


@pytest.mark.parametrize("name", ["Hirse – Feuchte 11 %", "小米 (hulled millet)", "a.b_c-d e"])
def test_a_name_in_any_script_with_spaces_is_accepted(tmp_path: Path, doc: dict, name: str) -> None:
    assert load_study(write(tmp_path, dict(doc, name=name))).name == name


@pytest.mark.parametrize("name, needle", [
    ("a/b", "must not hold control characters, '/' or '\\'"),
    ("a\\b", "must not hold control characters, '/' or '\\'"),
    ("tab\there", "must not hold control characters"),
    ("x" * 256, "must be at most 255 characters long, got 256"),
])
def test_a_name_that_cannot_key_the_study_is_refused(tmp_path: Path, doc: dict, name: str, needle: str) -> None:
    msg = refused(tmp_path, dict(doc, name=name))
    assert "name must" in msg and needle in msg, msg


def test_decimal_commas_in_a_comma_csv_are_refused_in_one_line(tmp_path: Path, doc: dict) -> None:
    shear = "moisture_pct,normal_stress_kpa,tau_measured_kpa\n18,7,11,96,12,58\n"
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS, shear))
    assert "line 2 has 6 values but the header has 3 columns; decimal commas need ';' or tabs between columns" in msg, msg


# --------------------------------------------------------------------------- storage


@pytest.mark.parametrize("folder", ["p_what?", "pct%41", "a b#c@d"])
def test_default_database_path_survives_any_folder_name(tmp_path: Path, doc: dict, folder: str) -> None:
    path = write(tmp_path / folder, doc, "s.yaml")
    study = load_study(path)
    assert make_url(study.storage_url).database == str((tmp_path / folder / "s.db").resolve())
    assert study.storage_path == (tmp_path / folder / "s.db").resolve()


def test_relative_sqlite_storage_in_an_odd_folder(tmp_path: Path, doc: dict) -> None:
    doc["storage"] = "sqlite:///runs/x.db"
    study = load_study(write(tmp_path / "pct%41", doc))
    assert study.storage_path == (tmp_path / "pct%41" / "runs" / "x.db").resolve()


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///:memory:", "sqlite:///file:x?mode=memory&uri=true"])
def test_in_memory_sqlite_is_refused(tmp_path: Path, doc: dict, url: str) -> None:
    doc["storage"] = url
    msg = refused(tmp_path, doc)
    assert f"storage is '{url}', an in-memory SQLite database: every result would vanish" in msg, msg


def test_malformed_storage_url_is_one_line(tmp_path: Path, doc: dict) -> None:
    doc["storage"] = "postgresql://[::1"
    msg = refused(tmp_path, doc)
    assert "storage must be an SQLAlchemy URL such as sqlite:///calib.db, got 'postgresql://[::1'" in msg, msg


# --------------------------------------------------------------------------- fidelity


@pytest.mark.parametrize(
    "fidelity, fragment",
    [
        ({"preset": ["smoke"]}, "backend.fidelity.preset must be a preset name (smoke, quick, medium, full, paper), got a list ['smoke']"),
        ({"preset": "smoke", 1: 0.3}, "backend.fidelity has a key 1 that is not a name; keys are preset, box_scale"),
        ({"preset": "smoke", "box_scale": "big"}, "backend.fidelity.box_scale must be a number, got str 'big'"),
        ({"preset": "smoke", "mass_scale": [1]}, "backend.fidelity.mass_scale must be a number, got a list [1]"),
        ({"preset": "smoke", "deposit_max_steps": 2.5}, "backend.fidelity.deposit_max_steps must be an integer >= 1, got 2.5"),
        ({"preset": "smok"}, "did you mean 'smoke'?"),
    ],
)
def test_malformed_fidelity_is_one_line(tmp_path: Path, doc: dict, fidelity: dict, fragment: str) -> None:
    doc["backend"]["fidelity"] = fidelity
    msg = refused(tmp_path, doc)
    assert fragment in msg, msg


def test_fidelity_override_is_checked(tmp_path: Path, doc: dict) -> None:
    study = load_study(write(tmp_path, doc))
    with pytest.raises(StudyError, match=r"--fidelity.preset must be a preset name"):
        study.with_overrides(fidelity={"preset": 3})


# --------------------------------------------------------------------------- executor address


@pytest.mark.parametrize("address", ["not-an-address", "tcp://host", "tcp://host:port", "http://h:8786", "tcp://[::1:8786",
                                     "tcp://h:8786/path", "tcp://bad_host!:8786", "tcp://h:0"])
def test_malformed_dask_address_is_refused_at_validation(tmp_path: Path, doc: dict, address: str) -> None:
    doc["executor"] = {"kind": "dask", "address": address}
    msg = refused(tmp_path, doc)
    assert msg.startswith(f"{tmp_path / 'study.yaml'}: executor.address ") and f"got {address!r}" in msg, msg
    # the executor refuses it the same way, without trying to connect
    with pytest.raises(ExecutorError) as err:
        make_executor("dask", address=address)
    assert str(err.value) == executor_address_problem("dask", address)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "127.0.0.1:8786", "tls://sched.example.org:8786", "tcp://[::1]:8786",
                                     "tcp://scheduler:1"])
def test_well_formed_dask_addresses_pass(address: str) -> None:
    assert dask_address_problem(address) is None


def test_address_with_workers_is_refused_at_validation(tmp_path: Path, doc: dict) -> None:
    doc["executor"] = {"kind": "dask", "address": "tcp://127.0.0.1:8786", "workers": 2}
    assert "executor.workers applies to a LocalCluster only" in refused(tmp_path, doc)


# --------------------------------------------------------------------------- optimiser


def test_initial_points_beyond_the_budget_are_refused(tmp_path: Path, doc: dict) -> None:
    doc["optimizer"].update(initial_points=1_000_000, budget=10)
    msg = refused(tmp_path, doc)
    assert "optimizer.initial_points must be <= the budget (10), got 1000000" in msg, msg


def test_a_short_first_budget_of_a_planned_design_is_allowed(tmp_path: Path, doc: dict) -> None:
    doc["optimizer"].update(initial_points=8, budget=3)
    study = load_study(write(tmp_path, doc))
    assert (study.optimizer.initial_points, study.optimizer.budget) == (8, 3)
    assert study.with_overrides(budget=1).optimizer.budget == 1
    with pytest.raises(StudyError, match=r"optimizer\.initial_points must be <= the budget \(10\), got 500"):
        study.with_overrides(initial_points=500, budget=10)


# --------------------------------------------------------------------------- values that cannot deposit


def test_frictionless_particles_are_refused(tmp_path: Path, doc: dict) -> None:
    doc["lab"]["moistures"][0]["particle_friction_angle_deg"] = 0
    msg = refused(tmp_path, doc)
    assert "lab.moistures[0].particle_friction_angle_deg must be > 0, got 0: a frictionless heap never comes to rest" in msg, msg


def test_frictionless_particles_in_a_csv_are_refused(tmp_path: Path, doc: dict) -> None:
    msg = refused(tmp_path, _csv_study(tmp_path, doc, MATERIALS.replace("1393,41.6", "1393,0"), SHEAR))
    assert "lab.materials (data/m.csv) line 3: particle_friction_angle_deg must be > 0, got 0" in msg, msg


@pytest.mark.parametrize("alpha, eta_key", [("alpha_kr", "eta"), ("alpha_ktw", "eta")])
def test_zero_resistance_stiffness_needs_eta_fixed_at_zero(tmp_path: Path, doc: dict, alpha: str, eta_key: str) -> None:
    doc["material"][alpha] = 0
    msg = refused(tmp_path, doc)
    assert f"material.{alpha} is 0, so contacts have no" in msg and f"parameters.{eta_key}" in msg, msg
    assert "has no effect and cannot be calibrated" in msg
    doc["parameters"]["eta"] = 0
    study = load_study(write(tmp_path, doc))
    assert getattr(study.particle, alpha) == 0.0


def test_zero_twisting_stiffness_with_untied_eta(tmp_path: Path, doc: dict) -> None:
    doc["material"]["alpha_ktw"] = 0
    doc["parameters"] = {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "tie_eta": False,
                         "eta_roll": {"low": 0.0, "high": 0.3}, "eta_twist": 0.05}
    assert "parameters.eta_twist" in refused(tmp_path, doc)
    doc["parameters"]["eta_twist"] = 0
    assert load_study(write(tmp_path, doc)).particle.alpha_ktw == 0.0


def test_a_particle_too_large_for_the_scaled_box_is_refused(tmp_path: Path, doc: dict) -> None:
    doc["material"].update(diameter_mm=50, diameter_std_mm=0)
    doc["backend"]["fidelity"] = "smoke"  # 60 mm x 0.25 = 15 mm
    msg = refused(tmp_path, doc)
    assert "material.diameter_mm is 50 mm, but the box at backend.fidelity (box_scale 0.25) is 15 mm long" in msg, msg
    assert "at least 5 diameters" in msg


def test_a_box_too_low_for_the_particle_is_refused(tmp_path: Path, doc: dict) -> None:
    doc["backend"]["fidelity"] = {"preset": "smoke", "box_scale": 0.1}  # 6 x 6 x (1.5 + 1.5) mm, d = 1.8 mm
    msg = refused(tmp_path, doc)
    assert "is 6 mm long" in msg, msg
    doc["apparatus"].update(length_mm=200, width_mm=200)
    assert "is 1.5 mm high in its lower half" in refused(tmp_path, doc)


def test_the_shipped_tiny_box_still_loads() -> None:
    study = load_study(STUDIES / "tiny_yade.yaml")
    assert study.fidelity.box_scale == 0.17


def test_timestep_above_the_critical_step_is_refused(tmp_path: Path, doc: dict) -> None:
    # Eq. 23 with the smallest radius the generator makes: (1.8 - 3 x 0.1) / 2 = 0.75 mm
    crit_us = 0.75e-3 * math.sqrt(1393 / 20e6) * 1e6
    assert 6.2 < crit_us < 6.3
    doc["lab"]["moistures"][1]["timestep_us"] = 6.3
    doc["backend"]["timestep"] = "lab"
    msg = refused(tmp_path, doc)
    assert "lab.moistures[1]: timestep_us is 6.3 us, above the critical time step of Eq. 23" in msg, msg
    assert f"= {crit_us:.3g} us" in msg
    doc["lab"]["moistures"][1]["timestep_us"] = 6.2
    load_study(write(tmp_path, doc))
    # with the fidelity's own step the lab step is not used
    doc["lab"]["moistures"][1]["timestep_us"] = 50
    doc["backend"]["timestep"] = "fidelity"
    load_study(write(tmp_path, doc))


def test_timestep_factor_above_one_is_refused(tmp_path: Path, doc: dict) -> None:
    doc["backend"]["fidelity"] = {"preset": "quick", "timestep_factor": 1.5}
    assert "backend.fidelity.timestep_factor must be <= 1, got 1.5" in refused(tmp_path, doc)


# --------------------------------------------------------------------------- backend options


def test_unknown_backend_option_gets_did_you_mean(tmp_path: Path, doc: dict) -> None:
    doc["backend"]["options"] = {"cache_dr": "x"}
    msg = refused(tmp_path, doc)
    assert "unknown key backend.options.cache_dr: backend 'dem' takes cache_dir, keep_workdir, workdir_root; did you mean 'cache_dir'?" in msg, msg
    doc["backend"].update(name="yade", options={"deposit": "dem"})
    assert "did you mean 'deposit_with'?" in refused(tmp_path, doc)
    doc["backend"]["options"] = {"deposit_with": "dem", "timeout_s": 100}
    assert load_study(write(tmp_path, doc)).backend.options == {"deposit_with": "dem", "timeout_s": 100}


def test_option_names_match_what_the_backends_accept() -> None:
    import inspect

    from calib.backends.registry import backend_class

    for name in ("dem", "yade"):
        cls = backend_class(name)
        accepted = set()
        for klass in (k for k in cls.__mro__ if k is not object):
            if "__init__" in vars(klass):
                accepted |= {p for p, v in inspect.signature(klass.__init__).parameters.items()
                             if p != "self" and v.kind not in (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)}
        assert cls.option_names == frozenset(accepted), name


def test_deposit_timestep_factor_above_one_is_refused(tmp_path: Path, doc: dict) -> None:
    doc["backend"]["fidelity"] = {"preset": "quick", "timestep_factor": 0.8, "deposit_timestep_factor": 1.2}
    assert "backend.fidelity.deposit_timestep_factor must be <= 1, got 1.2" in refused(tmp_path, doc)
