"""Measured data: the CSV formats and Eq. 2 on raw curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib.shear.keys import LOAD_DECIMALS

from calib.errors import StudyError
from calib.lab import (
    LabPoint,
    envelope_problem,
    group_points,
    group_rows,
    load_materials_csv,
    load_shear_strength_csv,
    make_points,
    tau_max_from_curve,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "calib" / "data"


def test_packaged_and_study_data_are_the_same_files() -> None:
    for name in ("hulled_millet_materials.csv", "hulled_millet_shear_strength.csv"):
        assert (DATA / name).read_bytes() == (ROOT / "studies" / "data" / name).read_bytes()


def test_materials_csv_holds_table1() -> None:
    rows = load_materials_csv(DATA / "hulled_millet_materials.csv")
    assert [(r["moisture_pct"], r["particle_density_kg_m3"], r["particle_friction_angle_deg"], r["timestep_us"]) for r in rows] == [
        (11.2, 1379.0, 42.2, 4.7),
        (16.1, 1388.0, 42.1, 4.8),
        (18.7, 1393.0, 41.6, 4.8),
        (23.6, 1402.0, 40.5, 4.9),
        (24.1, 1403.0, 38.7, 4.9),
        (28.2, 1410.0, 37.5, 5.0),
    ]


def test_shear_strength_csv_ignores_extra_columns_and_groups_by_moisture() -> None:
    rows = load_shear_strength_csv(DATA / "hulled_millet_shear_strength.csv")
    assert len(rows) == 18 and set(rows[0]) == {"moisture_pct", "normal_stress_kpa", "tau_kpa"}
    groups = dict((m, pts) for m, pts in group_points(rows, "x"))
    assert sorted(groups) == [11.2, 16.1, 18.7, 23.6, 24.1, 28.2]
    assert groups[18.7] == [(11.96, 12.58), (19.61, 17.78), (29.42, 25.06)]


def test_make_points_sorts_and_refuses_two_points_at_one_load() -> None:
    pts = make_points([(29.42, 25.0), (11.96, 12.0)], "here")
    assert pts == (LabPoint(11.96, 12.0), LabPoint(29.42, 25.0))
    with pytest.raises(StudyError, match="here has two points at normal_stress_kpa 11.96"):
        make_points([(11.96, 12.0), (11.96, 13.0)], "here")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("moisture_pct,density\n11.2,1379\n", "lacks column(s) particle_density_kg_m3, particle_friction_angle_deg"),
        ("moisture_pct,particle_density_kg_m3,particle_friction_angle_deg\n", "no data rows"),
        ("moisture_pct,particle_density_kg_m3,particle_friction_angle_deg\n11.2,heavy,42\n",
         "line 2: particle_density_kg_m3 must be a number, got 'heavy'"),
        ("moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us\n11.2,1379,42,-1\n",
         "line 2: timestep_us must be > 0, got -1"),
    ],
)
def test_materials_csv_errors(tmp_path: Path, text: str, fragment: str) -> None:
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(StudyError) as err:
        load_materials_csv(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and fragment in msg, msg


def test_missing_csv_names_the_path(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="not found") as err:
        load_shear_strength_csv(tmp_path / "absent.csv")
    assert str(tmp_path / "absent.csv") in str(err.value)


def test_a_folder_given_as_a_csv_is_refused_as_a_folder(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="is a folder; give the CSV file inside it") as err:
        load_shear_strength_csv(tmp_path)
    assert str(tmp_path) in str(err.value) and "\n" not in str(err.value)


def test_tau_max_from_curve_eq2() -> None:
    # Table 2: 14.42 kPa on the 60 x 60 mm box is a peak force of 14.42e3 Pa * 3.6e-3 m^2 = 51.912 N
    h = np.linspace(0.0, 6.0, 61)
    f = 51.912 * np.minimum(h / 2.5, 1.0) - 2.0 * np.clip(h - 2.5, 0.0, None)  # rise, peak at 2.5 mm, soften
    tau, at = tau_max_from_curve(h, f, area_mm2=3600.0)
    assert tau == pytest.approx(14.42, rel=1e-12)
    assert at == pytest.approx(2.5)


def test_tau_max_first_peak_when_repeated() -> None:
    tau, at = tau_max_from_curve([0.0, 1.0, 2.0, 3.0], [0.0, 36.0, 10.0, 36.0], 3600.0)
    assert (tau, at) == (pytest.approx(10.0), 1.0)


@pytest.mark.parametrize(
    "h, f, area, fragment",
    [
        ([0.0, 1.0], [1.0], 3600.0, "one length"),
        ([], [], 3600.0, "no samples"),
        ([0.0, 1.0], [1.0, float("inf")], 3600.0, "non-finite"),
        ([0.0, 1.0], [1.0, 2.0], 0.0, "area_mm2 must be > 0"),
    ],
)
def test_tau_max_bad_input(h: list, f: list, area: float, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        tau_max_from_curve(h, f, area)


# --------------------------------------------------------------------------- canonical keys and CSV dialects (issue 12)


def test_make_points_refuses_loads_that_share_a_key_naming_both() -> None:
    with pytest.raises(StudyError) as err:
        make_points([(29.42, 25.0), (11.96001, 12.0), (11.96, 12.1)], "here", ["line 2", "line 3", "line 4"])
    assert str(err.value) == (
        "here has two points at normal_stress_kpa 11.96001 (line 3) and 11.96 (line 4), which are one load to "
        f"{LOAD_DECIMALS} decimals; give one (averaged) peak stress per load"
    )
    # six decimals that do not share a key with another load are kept as given
    assert make_points([(11.961234, 1.0), (11.97, 2.0)], "here")[0].normal_stress_kpa == 11.961234


def test_group_rows_refuses_one_moisture_written_two_ways() -> None:
    rows = [{"moisture_pct": m, "normal_stress_kpa": s, "tau_kpa": 1.0} for m, s in ((18.7, 11.96), (18.7004, 19.61))]
    with pytest.raises(StudyError, match=r"f gives moisture_pct 18\.7 \(a\) and 18\.7004 \(b\), which are one value to 3 decimals"):
        group_rows(rows, "f", ["a", "b"])


def test_envelope_needs_two_loads() -> None:
    assert envelope_problem(make_points([(11.96, 1.0), (19.61, 2.0)], "x")) is None
    assert "has 1 normal load (11.96 kPa)" in envelope_problem(make_points([(11.96, 1.0)], "x"))


@pytest.mark.parametrize(
    "text",
    [
        "\n\nmoisture_pct,normal_stress_kpa,tau_measured_kpa\n18.7,11.96,12.58\n\n18.7,19.61,17.78\n",
        "moisture_pct;normal_stress_kpa;tau_measured_kpa\n18,7;11,96;12,58\n18,7;19,61;17,78\n",
        "moisture_pct;normal_stress_kpa;tau_measured_kpa\n18.7;11.96;12.58\n18.7;19.61;17.78\n",
    ],
    ids=["blank-lines", "semicolon-decimal-comma", "semicolon-decimal-point"],
)
def test_csv_dialects_read_the_same(tmp_path: Path, text: str) -> None:
    path = tmp_path / "s.csv"
    path.write_text(text)
    assert load_shear_strength_csv(path) == [
        {"moisture_pct": 18.7, "normal_stress_kpa": 11.96, "tau_kpa": 12.58},
        {"moisture_pct": 18.7, "normal_stress_kpa": 19.61, "tau_kpa": 17.78},
    ]


def test_csv_duplicated_column_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    path.write_text("moisture_pct,normal_stress_kpa,tau_measured_kpa,tau_measured_kpa\n18.7,11.96,12.58,99\n")
    with pytest.raises(StudyError, match=r"has column tau_measured_kpa twice \(columns 3 and 4\); keep one"):
        load_shear_strength_csv(path)


def test_csv_mixed_decimal_separators_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    path.write_text("moisture_pct;normal_stress_kpa;tau_measured_kpa\n18,7;1.196,5;12,58\n")
    with pytest.raises(StudyError, match=r"line 2: normal_stress_kpa must be a number, got '1.196,5'"):
        load_shear_strength_csv(path)
