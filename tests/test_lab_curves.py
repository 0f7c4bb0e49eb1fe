"""Measured shear curves (issue 10, "Lab curves"): `lab.curves` read, checked, turned into tau_max (Eq. 2).

Curves are built here from piecewise-linear shapes whose peak, post-peak
drop, initial slope and lid rise are known in closed form; every refusal is
one line naming the file, the line and the column, and leaves the folder as
it was (checked through the real `calib run` command at the end).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from calib.errors import StudyError
from calib.lab_curves import (
    MIN_POINTS,
    Column,
    curve_shape,
    curves_by_key,
    dilation_mm,
    displacement_at_peak_mm,
    initial_stiffness_kpa_per_mm,
    parse_header,
    post_peak_drop,
    read_curves,
)
from calib.shear import BoxGeometry, load_key, moisture_key
from calib.study import load_study
from tests.cli_driver import calib
from tests.files import tree

LOADS = (11.96, 19.61, 29.42)
TAUS = (12.58, 17.78, 25.06)  # the paper's Table 2 at 18.7 %
AREA_MM2 = 3600.0  # 60 x 60 mm, the paper's box (Eq. 2)
HEADER = "moisture_pct,normal_stress_kpa,shear_displacement_mm,shear_force_n,vertical_displacement_mm"


# --------------------------------------------------------------------------- synthetic curves


def peaked(tau_max: float, n: int = 41, h_peak: float = 2.0, h_end: float = 8.0, residual: float = 0.75):
    """Displacement [mm], stress [kPa], lid rise [mm] of a piecewise-linear test.

    The stress rises linearly from 0 to tau_max at h_peak, falls linearly to
    residual * tau_max at h_peak + 2 mm, then stays there. The lid sinks by
    0.02 mm per mm up to 1 mm, then rises 0.05 mm per mm.
    """
    h = np.linspace(0.0, h_end, n)
    h_res = h_peak + 2.0
    tau = np.interp(h, [0.0, h_peak, h_res, h_end], [0.0, tau_max, residual * tau_max, residual * tau_max])
    v = np.where(h < 1.0, -0.02 * h, -0.02 + 0.05 * (h - 1.0))
    return h, tau, v


def csv_text(header: str, rows: list[list[float | str]], sep: str = ",", decimal_comma: bool = False) -> str:
    def cell(x) -> str:
        text = x if isinstance(x, str) else repr(float(x))
        return text.replace(".", ",") if decimal_comma else text

    return "\n".join([header.replace(",", sep)] + [sep.join(cell(x) for x in r) for r in rows]) + "\n"


def long_rows(moisture: float = 18.7, loads=LOADS, taus=TAUS, force_factor: float = AREA_MM2 / 1000.0) -> list[list[float]]:
    """Rows of a long curve CSV: one test per load, force in N (stress x A)."""
    rows = []
    for s, t in zip(loads, taus):
        h, tau, v = peaked(t)
        rows += [[moisture, s, x, y * force_factor, z] for x, y, z in zip(h, tau, v)]
    return rows


def materials_csv() -> str:
    return "moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us\n18.7,1393,41.6,4.8\n11.2,1379,42.2,4.7\n"


def shear_csv(rows=((18.7, 11.96, 12.58), (18.7, 19.61, 17.78))) -> str:
    return "moisture_pct,normal_stress_kpa,tau_measured_kpa\n" + "".join(f"{m},{s},{t}\n" for m, s, t in rows)


def study_doc(lab: dict) -> dict:
    return {
        "name": "curves",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": lab,
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"initial_points": 2, "budget": 2, "seed": 3, "batch_size": 1},
        "backend": {"name": "dem", "fidelity": "smoke"},
        "executor": {"kind": "local", "workers": 1},
    }


def write(folder: Path, doc: dict, files: dict[str, str], encoding: str = "utf-8") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text, encoding=encoding)
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False, allow_unicode=True), encoding="utf-8")
    return path


def refused(path: Path) -> str:
    before = tree(path.parent)
    with pytest.raises(StudyError) as info:
        load_study(path)
    assert tree(path.parent) == before
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------- shape features, closed form


def test_shape_features_of_a_piecewise_linear_curve() -> None:
    h, tau, v = peaked(12.0)  # samples every 0.2 mm
    assert displacement_at_peak_mm(h, tau) == 2.0
    # the last 10 % of 0..8 mm (7.2..8) is on the plateau at 0.75 tau_max
    assert post_peak_drop(h, tau) == pytest.approx(0.25, abs=1e-12)
    # straight first branch: 12 kPa over 2 mm
    assert initial_stiffness_kpa_per_mm(h, tau) == pytest.approx(6.0, rel=1e-12)
    # lid: -0.02 at 1 mm, then +0.05 mm/mm -> +0.03 mm at the peak (2 mm)
    assert dilation_mm(h, tau, v) == pytest.approx(0.03, abs=1e-12)
    shape = curve_shape(h, tau, v)
    assert (shape.displacement_at_peak_mm, shape.dilation_mm) == (2.0, pytest.approx(0.03, abs=1e-12))
    assert curve_shape(h, tau).dilation_mm is None


def test_stiffness_is_the_secant_to_half_the_rise_between_samples() -> None:
    # bilinear rise: 10 kPa/mm to 0.5 mm (5 kPa), then 2 kPa/mm to the peak, 12 kPa at 4 mm;
    # half the rise (6 kPa) is reached at 1.0 mm: secant 6 kPa/mm; the samples (every 0.3 mm) miss 0.5 and 1.0
    h = np.arange(0.0, 6.01, 0.3)
    tau = np.interp(h, [0.0, 0.5, 4.0, 6.0], [0.0, 5.0, 12.0, 12.0])
    assert initial_stiffness_kpa_per_mm(h, tau) == pytest.approx(6.0, rel=1e-12)
    # a first sample above zero (seating load): the secant starts there; 2 + 0.5 (14 - 2) = 8 kPa at 1.5 mm
    h2 = np.linspace(0.0, 6.0, 13)
    tau2 = np.interp(h2, [0.0, 3.0, 6.0], [2.0, 14.0, 13.0])
    assert initial_stiffness_kpa_per_mm(h2, tau2) == pytest.approx(4.0, rel=1e-12)


def test_drop_weights_the_tail_by_displacement_and_ignores_a_rising_curve() -> None:
    # after the peak (12 at 2 mm) the stress falls linearly to 8 at 10 mm; the last 10 % (9..10 mm)
    # averages 8.25, sampled unevenly so that the window starts between samples
    h = np.array([0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 8.7, 9.6, 10.0])
    tau = np.interp(h, [0.0, 2.0, 10.0], [0.0, 12.0, 8.0])
    assert post_peak_drop(h, tau) == pytest.approx(1 - 8.25 / 12.0, rel=1e-12)
    rising = np.linspace(0.0, 10.0, 11)
    assert post_peak_drop(rising, np.sqrt(rising)) == 0.0
    assert displacement_at_peak_mm(rising, np.sqrt(rising)) == 10.0


def test_the_first_of_a_repeated_peak_is_the_peak() -> None:
    h = np.linspace(0, 9, 10)
    tau = np.array([0, 5, 10, 10, 9, 10, 8, 8, 8, 8], dtype=float)
    assert displacement_at_peak_mm(h, tau) == 2.0


# --------------------------------------------------------------------------- headers and units


@pytest.mark.parametrize(
    "name, quantity, unit",
    [
        ("shear_force_n", "shear_force", "n"),
        ("Shear Force [kN]", "shear_force", "kn"),
        ("shear-stress (Pa)", "shear_stress", "pa"),
        ("shear_displacement_m", "shear_displacement", "m"),
        ("vertical displacement [mm]", "vertical_displacement", "mm"),
        ("moisture [%]", "moisture", "pct"),
        ("normal_stress_kpa", "normal_stress", "kpa"),
        ("shear_force", "shear_force", None),
    ],
)
def test_headers_carry_their_unit(name: str, quantity: str, unit: str | None) -> None:
    assert parse_header(name) == Column(quantity, name, unit)


def test_other_columns_are_not_curve_columns() -> None:
    assert parse_header("time_s") is None
    assert parse_header("tau_measured_kpa") is None


@pytest.mark.parametrize(
    "header, factor",
    [
        ("shear_force_n", AREA_MM2 / 1000.0),  # N = kPa x mm^2 / 1000
        ("shear force [kN]", AREA_MM2 / 1e6),
        ("shear_stress_kpa", 1.0),
        ("shear_stress_pa", 1000.0),
    ],
)
def test_every_shear_unit_gives_the_same_tau_max_by_eq2(tmp_path: Path, header: str, factor: float) -> None:
    path = tmp_path / "c.csv"
    path.write_text(csv_text(HEADER.replace("shear_force_n", header), long_rows(force_factor=factor)))
    curves = read_curves(path, "c.csv", BoxGeometry())
    assert [c.key for c in curves] == [(18.7, load_key(s)) for s in LOADS]
    for c, t in zip(curves, TAUS):
        assert c.tau_max_kpa == pytest.approx(t, rel=1e-12)
        assert c.displacement_mm[int(np.argmax(c.shear_stress_kpa))] == 2.0
        assert c.vertical_mm is not None and c.vertical_mm[0] == 0.0


def test_displacement_and_load_in_si_units(tmp_path: Path) -> None:
    rows = [[m, s * 1000.0, x / 1000.0, f, z / 1000.0] for m, s, x, f, z in long_rows()]
    path = tmp_path / "c.csv"
    path.write_text(csv_text("moisture_pct,normal_stress_pa,shear_displacement_m,shear_force_n,vertical_displacement_m", rows))
    curves = read_curves(path, "c.csv", BoxGeometry())
    assert [c.normal_stress_kpa for c in curves] == list(LOADS)
    h, _, v = peaked(12.58)
    np.testing.assert_allclose(curves[0].displacement_mm, h, rtol=1e-12)
    np.testing.assert_allclose(curves[0].vertical_mm, v, rtol=1e-12, atol=1e-15)


def test_the_force_is_divided_by_the_apparatus_area(tmp_path: Path) -> None:
    """A 100 x 50 mm box (5000 mm^2): the same forces give stresses 3600 / 5000 as large."""
    doc = study_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7})
    doc["apparatus"] = {"length_mm": 100, "width_mm": 50}
    path = write(tmp_path, doc, {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, long_rows())})
    study = load_study(path)
    case = study.moisture(18.7)
    assert [p.tau_kpa for p in case.points] == pytest.approx([t * AREA_MM2 / 5000.0 for t in TAUS], rel=1e-12)


# --------------------------------------------------------------------------- the study's lab.curves


def test_long_csv_lends_curves_to_the_table_and_adds_the_tests_it_lacks(tmp_path: Path) -> None:
    # the table has 11.96 and 19.61; the curves have all three loads: 29.42 is added with tau_max from Eq. 2
    path = write(tmp_path, study_doc({"materials": "m.csv", "shear_strength": "s.csv", "curves": "c.csv",
                                      "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "s.csv": shear_csv(), "c.csv": csv_text(HEADER, long_rows())})
    study = load_study(path)
    (case,) = study.moistures
    assert case.normal_stresses_kpa == list(LOADS)
    assert case.taus_kpa == pytest.approx(list(TAUS), rel=1e-12)
    assert all(len(p.curves) == 1 for p in case.points)
    assert set(case.curves) == {load_key(s) for s in LOADS}
    assert case.curves[load_key(29.42)][0].source == "lab.curves (c.csv) lines 84-124"
    by_key = curves_by_key(study.moistures)
    assert set(by_key) == {(moisture_key(18.7), load_key(s)) for s in LOADS}
    assert by_key[(18.7, 19.61)][0].shape().initial_stiffness_kpa_per_mm == pytest.approx(17.78 / 2.0, rel=1e-12)
    # the added load enters the study's identity; the curve's samples do not
    assert [p["normal_stress_kpa"] for p in study.spec()["moistures"][0]["points"]] == list(LOADS)


def test_a_table_value_within_one_percent_of_the_curve_is_kept(tmp_path: Path) -> None:
    rows = ((18.7, 11.96, 12.58 * 1.009), (18.7, 19.61, 17.78 / 1.009))
    path = write(tmp_path, study_doc({"materials": "m.csv", "shear_strength": "s.csv", "curves": "c.csv",
                                      "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "s.csv": shear_csv(rows), "c.csv": csv_text(HEADER, long_rows())})
    case = load_study(path).moisture(18.7)
    assert case.taus_kpa[:2] == [12.58 * 1.009, 17.78 / 1.009]  # the table's, not the curve's
    assert case.taus_kpa[2] == pytest.approx(25.06, rel=1e-12)


def test_table_and_curve_more_than_one_percent_apart_are_refused(tmp_path: Path) -> None:
    rows = ((18.7, 11.96, 12.58), (18.7, 19.61, 17.78 * 1.011))
    path = write(tmp_path, study_doc({"materials": "m.csv", "shear_strength": "s.csv", "curves": "c.csv",
                                      "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "s.csv": shear_csv(rows), "c.csv": csv_text(HEADER, long_rows())})
    msg = refused(path)
    assert msg.startswith(f"{path}: lab.shear_strength (s.csv) line 3: the test at moisture_pct 18.7, "
                          f"normal_stress_kpa 19.61 has tau_max {17.78 * 1.011!r} kPa in the table but 17.78 kPa "
                          f"from its curve (lab.curves (c.csv) lines 43-83, Eq. 2), 1.1% apart"), msg


def test_per_test_files_semicolons_decimal_commas_bom_and_unicode_names(tmp_path: Path) -> None:
    """One file per test, named in the study with its moisture and load; the files are German-style CSV."""
    header = "Scherweg_mm;shear displacement [mm];shear force [kN];vertical displacement [mm]"
    files = {"m.csv": materials_csv()}
    entries = []
    for s, t in zip(LOADS, TAUS):
        h, tau, v = peaked(t)
        name = f"Versuche/feuchte_18,7_σ={s}kPa_ü.csv"
        rows = [[f"{x:.3f}", x, y * AREA_MM2 / 1e6, z] for x, y, z in zip(h, tau, v)]
        files[name] = "\ufeff\n" + csv_text(header, rows, sep=";", decimal_comma=True)
        entries.append({"file": name, "moisture_pct": 18.7, "normal_stress_kpa": s})
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": entries, "moisture_pct": 18.7}), files)
    case = load_study(path).moisture(18.7)
    assert case.taus_kpa == pytest.approx(list(TAUS), rel=1e-12)
    assert case.curves[load_key(11.96)][0].source == "lab.curves[0] (Versuche/feuchte_18,7_σ=11.96kPa_ü.csv) lines 3-43"


def test_inline_moistures_take_their_points_from_the_curves(tmp_path: Path) -> None:
    moisture = {"moisture_pct": 18.7, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6}
    rows = [r[:4] for r in long_rows()]  # no lid column
    path = write(tmp_path, study_doc({"moistures": [moisture], "curves": ["c.csv"]}),
                 {"c.csv": csv_text(HEADER.rsplit(",", 1)[0], rows)})
    case = load_study(path).moisture(18.7)
    assert case.taus_kpa == pytest.approx(list(TAUS), rel=1e-12)
    assert all(p.curves[0].vertical_mm is None for p in case.points)
    assert case.points[0].curves[0].shape().dilation_mm is None


def test_a_curve_at_a_moisture_without_materials_is_refused_unless_a_subset_is_picked(tmp_path: Path) -> None:
    rows = long_rows() + long_rows(moisture=16.1)
    doc = study_doc({"materials": "m.csv", "curves": "c.csv"})
    path = write(tmp_path, doc, {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, rows)})
    msg = refused(path)
    assert msg == (f"{path}: lab.curves (c.csv) lines 125-165: moisture_pct 16.1 has a curve but no entry in lab.materials "
                   f"(m.csv); add its density, friction angle and time step there, or pick the moistures to calibrate "
                   f"with lab.moisture_pct")
    doc["lab"]["moisture_pct"] = 18.7
    path.write_text(yaml.safe_dump(doc))
    assert [c.moisture_pct for c in load_study(path).moistures] == [18.7]


def test_a_moisture_without_table_rows_or_curves_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "c.csv"}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, long_rows())})  # no curve at 11.2 %
    assert "moisture_pct 11.2 has no shear-strength rows and no curves" in refused(path)


def test_two_curves_of_one_test_are_refused(tmp_path: Path) -> None:
    text = csv_text(HEADER, long_rows())
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": ["a.csv", "b.csv"], "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "a.csv": text, "b.csv": text})
    assert refused(path) == (f"{path}: lab.curves[1] (b.csv) lines 2-42: the test at moisture_pct 18.7, normal_stress_kpa "
                             f"11.96 has a curve in lab.curves[0] (a.csv) lines 2-42 already; give one curve per test, or "
                             f"label repeated tests (a replicate column, or replicate: in the lab.curves entry)")


REPEATS = {"1": 1.0, "2": 1.1, "B": 0.85}  # repeat label -> its peak as a share of the test's TAUS value


def repeat_rows(moisture: float = 18.7, repeats=REPEATS) -> list[list]:
    """Rows of a long curve CSV with a replicate column: three repeats per load, peaks at 2, 2.4 and 3 mm (samples)."""
    rows = []
    for s, t in zip(LOADS, TAUS):
        for k, (label, f) in enumerate(repeats.items()):
            h, tau, v = peaked(t * f, h_peak=(2.0, 2.4, 3.0)[k])
            rows += [[moisture, s, label, x, y * AREA_MM2 / 1000.0, z] for x, y, z in zip(h, tau, v)]
    return rows


REPEAT_HEADER = "moisture_pct,normal_stress_kpa,Replicate,shear_displacement_mm,shear_force_n,vertical_displacement_mm"


def test_repeated_tests_are_kept_one_by_one_and_tau_max_is_the_mean_of_their_peaks(tmp_path: Path) -> None:
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(REPEAT_HEADER, repeat_rows())})
    case = load_study(path).moisture(18.7)
    mean_share = sum(REPEATS.values()) / len(REPEATS)
    # Eq. 2 per repeat, then the mean: not the peak of the mean curve (lower: the repeats peak at different places)
    assert case.taus_kpa == pytest.approx([t * mean_share for t in TAUS], rel=1e-12)
    for p, t in zip(case.points, TAUS):
        assert [c.replicate for c in p.curves] == list(REPEATS)
        assert [c.tau_max_kpa for c in p.curves] == pytest.approx([t * f for f in REPEATS.values()], rel=1e-12)
        assert [c.shape().displacement_at_peak_mm for c in p.curves] == pytest.approx([2.0, 2.4, 3.0], abs=1e-12)
        mean_curve = np.mean([c.shear_stress_kpa for c in p.curves], axis=0)
        assert mean_curve.max() < p.tau_kpa * (1 - 1e-3)
    assert case.points[0].curves[2].source == "lab.curves (c.csv) lines 84-124"


def test_one_file_per_repeat_named_in_the_study(tmp_path: Path) -> None:
    files = {"m.csv": materials_csv()}
    entries = []
    for k, (label, f) in enumerate(REPEATS.items()):
        rows = [r[:2] + r[3:] for r in repeat_rows() if r[2] == label]
        files[f"r{k}.csv"] = csv_text(HEADER, rows)
        entries.append({"file": f"r{k}.csv", "replicate": 7 if label == "1" else label})  # a number is a label too
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": entries, "moisture_pct": 18.7}), files)
    case = load_study(path).moisture(18.7)
    assert [c.replicate for c in case.points[0].curves] == ["7", "2", "B"]
    assert case.taus_kpa == pytest.approx([t * sum(REPEATS.values()) / 3 for t in TAUS], rel=1e-12)


def test_a_table_value_is_checked_against_the_mean_of_the_repeats(tmp_path: Path) -> None:
    share = sum(REPEATS.values()) / len(REPEATS)
    rows = ((18.7, 11.96, 12.58 * share * 1.02),)
    path = write(tmp_path, study_doc({"materials": "m.csv", "shear_strength": "s.csv", "curves": "c.csv",
                                      "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "s.csv": shear_csv(rows), "c.csv": csv_text(REPEAT_HEADER, repeat_rows())})
    msg = refused(path)
    assert "kPa as the mean of its 3 repeats' peaks (lab.curves (c.csv) lines 2-42, lab.curves (c.csv) lines 43-83, " in msg
    assert msg.endswith("2.0% apart (more than 1%); correct one, or leave the table's value out to take the curve's"), msg


def test_repeats_that_cannot_be_told_apart_are_refused(tmp_path: Path) -> None:
    # the same label twice (two files)
    rows = [r for r in repeat_rows() if r[2] == "1"]
    files = {"m.csv": materials_csv(), "a.csv": csv_text(REPEAT_HEADER, rows), "b.csv": csv_text(REPEAT_HEADER, rows)}
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": ["a.csv", "b.csv"], "moisture_pct": 18.7}), files)
    assert refused(path).endswith("lines 2-42: the test at moisture_pct 18.7, normal_stress_kpa 11.96, replicate 1 has a "
                                  "curve in lab.curves[0] (a.csv) lines 2-42 already; give each repeat its own replicate label")
    # a labelled repeat beside an unlabelled curve of the same test
    files["b.csv"] = csv_text(HEADER, [r[:2] + r[3:] for r in rows])
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": ["a.csv", "b.csv"], "moisture_pct": 18.7}), files)
    assert "give one curve per test, or label repeated tests" in refused(path)
    # an empty label, and a file label that contradicts the study's
    bad = repeat_rows()
    bad[50][2] = " "
    files["c.csv"] = csv_text(REPEAT_HEADER, bad)
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7}), files)
    assert refused(path) == f"{path}: lab.curves (c.csv) line 52: Replicate is empty; give every row the label of its repeat"
    path = write(tmp_path, study_doc({"materials": "m.csv", "moisture_pct": 18.7,
                                      "curves": [{"file": "a.csv", "replicate": "2"}]}), files)
    assert refused(path) == (f"{path}: lab.curves[0] (a.csv) line 2: Replicate is '1' but the study gives replicate '2' "
                             f"for this file; make them agree or leave the column out")
    # without labels, rows of two repeats read as one test going backwards; the message says how to label them
    files["d.csv"] = csv_text(HEADER, [r[:2] + r[3:] for r in repeat_rows()])
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "d.csv", "moisture_pct": 18.7}), files)
    assert refused(path).endswith("one test per moisture and load (repeated tests: label each in a replicate column)")


def test_a_file_column_that_contradicts_the_study_entry_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, study_doc({"materials": "m.csv", "moisture_pct": 18.7,
                                      "curves": [{"file": "c.csv", "normal_stress_kpa": 11.96}]}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, long_rows())})
    assert refused(path).endswith("lab.curves[0] (c.csv) line 43: normal_stress_kpa is 19.61 kPa but the study gives "
                                  "normal_stress_kpa 11.96 for this file; make them agree or leave the column out")


def test_inline_points_and_curves_more_than_one_percent_apart_name_the_point(tmp_path: Path) -> None:
    moisture = {"moisture_pct": 18.7, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6,
                "points": [{"normal_stress_kpa": 29.42, "tau_kpa": 24.0}, {"normal_stress_kpa": 11.96, "tau_kpa": 12.58}]}
    path = write(tmp_path, study_doc({"moistures": [moisture], "curves": "c.csv"}), {"c.csv": csv_text(HEADER, long_rows())})
    assert refused(path).startswith(
        f"{path}: lab.moistures[0].points[0]: the test at moisture_pct 18.7, normal_stress_kpa 29.42 has tau_max 24 kPa "
        f"in the table but 25.06 kPa from its curve (lab.curves (c.csv) lines 84-124, Eq. 2), 4.4% apart")


def test_a_moisture_or_load_written_two_ways_in_table_and_curve_is_refused(tmp_path: Path) -> None:
    files = {"m.csv": materials_csv(), "s.csv": shear_csv()}
    rows = long_rows(moisture=18.7004)
    path = write(tmp_path, study_doc({"materials": "m.csv", "shear_strength": "s.csv", "curves": "c.csv",
                                      "moisture_pct": 18.7}), {**files, "c.csv": csv_text(HEADER, rows)})
    assert refused(path) == (f"{path}: lab.materials (m.csv) and lab.curves give moisture_pct 18.7 (lab.materials "
                             f"(m.csv) line 2) and 18.7004 (lab.curves (c.csv) lines 2-42), which are one value to 3 "
                             f"decimals; write the moisture content the same way in both")
    rows = long_rows(loads=(11.96001, 19.61, 29.42))
    (tmp_path / "c.csv").write_text(csv_text(HEADER, rows))
    assert "gives normal_stress_kpa 11.96 (lab.shear_strength (s.csv) line 2) and 11.96001 (lab.curves (c.csv) " \
           "lines 2-42), which are one value to 3 decimals" in refused(path)


def test_a_load_written_two_ways_within_one_curve_file_is_refused(tmp_path: Path) -> None:
    rows = long_rows()
    rows[7][1] = 11.96001
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, rows)})
    assert refused(path) == (f"{path}: lab.curves (c.csv) line 9: column normal_stress_kpa gives normal_stress_kpa 11.96 "
                             f"(line 2) and 11.96001 (line 9), which are one value to 3 decimals; write one test's value "
                             f"the same way on every row")


def test_the_schema_takes_the_curve_forms_the_validator_takes(tmp_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    from calib.study import json_schema

    validator = jsonschema.Draft202012Validator(json_schema())
    moisture = {"moisture_pct": 18.7, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6}
    good = [
        {"materials": "m.csv", "curves": "c.csv"},
        {"materials": "m.csv", "shear_strength": "s.csv", "curves": ["a.csv", {"file": "b.csv", "moisture_pct": 18.7,
                                                                              "normal_stress_kpa": 11.96}]},
        {"moistures": [moisture], "curves": ["c.csv"]},
    ]
    for lab in good:
        assert [e.message for e in validator.iter_errors(study_doc(lab))] == [], lab
    bad = [
        {"moistures": [moisture]},  # no points and no curves
        {"materials": "m.csv"},  # no table and no curves
        {"materials": "m.csv", "curves": [{"file": "b.csv", "normal_stress": 11.96}]},
        {"materials": "m.csv", "curves": []},
    ]
    for lab in bad:
        assert list(validator.iter_errors(study_doc(lab))), lab


# --------------------------------------------------------------------------- bad curves


def _rows_with(change) -> list[list]:
    rows = long_rows()
    change(rows)
    return rows


def _setcell(i: int, j: int, value):
    def change(rows):
        rows[i][j] = value

    return change


def _scale_column(j: int, factor: float, test: int = 0):
    def change(rows):
        for r in rows[41 * test : 41 * (test + 1)]:
            r[j] = r[j] * factor

    return change


BAD = [
    # (id, header, change to the rows, the line's expected start after 'lab.curves (c.csv) ', expected fragment)
    ("backwards", HEADER, _setcell(5, 2, 0.5),
     "line 7: shear_displacement_mm goes backwards (0.5 after 0.8 on line 6) in the test at moisture_pct 18.7, "
     "normal_stress_kpa 11.96"),
    ("nan", HEADER, _setcell(9, 3, "nan"), "line 11: shear_force_n must be a finite number, got 'nan'"),
    ("empty", HEADER, _setcell(12, 2, ""), "line 14: shear_displacement_mm must be a number, got nothing"),
    ("short-row", HEADER, lambda rows: rows.__setitem__(3, rows[3][:3]), "line 5: shear_force_n must be a number, got nothing"),
    ("few-points", HEADER, lambda rows: rows.__delitem__(slice(41 + MIN_POINTS - 1, 82)),
     f"lines 43-{43 + MIN_POINTS - 2}: shear_displacement_mm: the test at moisture_pct 18.7, normal_stress_kpa 19.61 "
     f"has {MIN_POINTS - 1} sample(s); a curve needs at least {MIN_POINTS}"),
    ("metres-under-mm", HEADER, _scale_column(2, 1e-3),
     "line 42: shear_displacement_mm spans only 0.008 mm, under 1% of the box length (60 mm): a unit off by 1000 "
     "(values in m under a 'mm' header?)"),
    ("mm-under-metres", HEADER.replace("shear_displacement_mm", "shear_displacement_m"), lambda rows: None,
     "line 42: shear_displacement_m spans 8000 mm, more than the box is long (60 mm): a unit off by 1000 "
     "(values in mm under a 'm' header?)"),
    ("kn-under-n", HEADER, _scale_column(3, 1e-3, test=1),
     "line 53: shear_force_n: the peak shear force 0.064008 N is 0.000907 times the normal force (19.61 kPa x "
     "3600 mm^2 = 70.6 N), outside 0.01-100 for a granular material: a unit off by 1000 (values in kN under a 'N' header?)"),
    ("pa-under-kpa", HEADER.replace("shear_force_n", "shear_stress_kpa"), _scale_column(3, 1000 / 3.6, test=2),
     "line 94: shear_stress_kpa: the peak shear stress 25060 kPa is 852 times the normal stress 29.42 kPa, outside "
     "0.01-100 for a granular material: a unit off by 1000 (values in Pa under a 'kPa' header?)"),
    ("lid-mm-under-m", HEADER.replace("vertical_displacement_mm", "vertical_displacement_m"), lambda rows: None,
     "line 42: vertical_displacement_m spans 350 mm, more than the box is high (30 mm): a unit off by 1000 "
     "(values in mm under a 'm' header?)"),
    ("no-shear-column", HEADER.replace("shear_force_n", "force"), lambda rows: None,
     "lacks column(s) shear_force_n (or _kn) or shear_stress_kpa (or _pa) (header, line 1); expected columns "
     "moisture_pct, normal_stress_kpa (or _pa), shear_displacement_mm (or _m), shear_force_n (or _kn) or "
     "shear_stress_kpa (or _pa), found moisture_pct, normal_stress_kpa, shear_displacement_mm, force, "
     "vertical_displacement_mm"),
    ("no-unit", HEADER.replace("shear_force_n", "shear_force"), lambda rows: None,
     "line 1: column 'shear_force' has no unit; write it in the header: shear_force_n (or _kn)"),
    ("odd-unit", HEADER.replace("shear_force_n", "shear force [lbf]"), lambda rows: None,
     "line 1: column 'shear force [lbf]' gives shear_force in 'lbf'; give it in N or kN"),
    ("force-and-stress", HEADER + ",shear_stress_kpa", lambda rows: [r.append(1.0) for r in rows],
     "line 1: columns 'shear_force_n' and 'shear_stress_kpa' give both shear force and shear stress; keep one"),
    ("never-positive", HEADER, _scale_column(3, -1.0),
     "lines 2-42: shear_force_n never rises above 0 in the test at moisture_pct 18.7, normal_stress_kpa 11.96"),
]


@pytest.mark.parametrize("header, change, expected", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_bad_curve_is_one_line_naming_file_line_and_column(tmp_path: Path, header: str, change, expected: str) -> None:
    path = write(tmp_path, study_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(header, _rows_with(change))})
    msg = refused(path)
    start = f"{path}: lab.curves (c.csv) "
    if expected.startswith("lacks"):
        assert msg == f"{start.rstrip()}: CSV file {tmp_path / 'c.csv'} {expected}", msg
    else:
        assert msg.startswith(start + expected), msg


# --------------------------------------------------------------------------- through the real command


def cli_doc(lab: dict) -> dict:
    doc = study_doc(lab)
    doc["backend"] = {"name": "analytic", "fidelity": "smoke"}
    return doc


@pytest.mark.parametrize(
    "name, change, needle",
    [
        ("backwards.csv", _setcell(5, 2, 0.5), "line 7: shear_displacement_mm goes backwards (0.5 after 0.8 on line 6)"),
        ("Kurve_σ_ü.csv", _scale_column(3, 1e-3, test=1), "line 53: shear_force_n: the peak shear force"),
        ("nan.csv", _setcell(9, 4, "NaN"), "line 11: vertical_displacement_mm must be a finite number, got 'NaN'"),
    ],
    ids=["backwards", "unicode-kn-under-n", "nan"],
)
def test_calib_run_refuses_a_bad_curve_in_one_line_and_writes_no_database(tmp_path: Path, name: str, change, needle: str) -> None:
    folder = tmp_path / "study"
    path = write(folder, cli_doc({"materials": "m.csv", "curves": name, "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), name: csv_text(HEADER, _rows_with(change))})
    before = tree(folder)
    proc = calib("run", str(path), "-q", cwd=folder)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"calib: error: {path}: lab.curves ({name}) {needle}"), lines[0]
    assert tree(folder) == before
    assert not list(tmp_path.rglob("*.db")), "a refused study must not create its store"
    assert proc.stdout == ""


def test_calib_run_calibrates_against_points_taken_from_curves(tmp_path: Path) -> None:
    folder = tmp_path / "study"
    path = write(folder, cli_doc({"materials": "m.csv", "curves": "c.csv", "moisture_pct": 18.7}),
                 {"m.csv": materials_csv(), "c.csv": csv_text(HEADER, long_rows())})
    proc = calib("run", str(path), "-q", cwd=folder)
    assert proc.returncode == 0, proc.stderr
    assert (folder / "study.db").is_file()
    assert "x =  18.7 %  trials 2 done / 0 failed / 2 budget" in proc.stdout, proc.stdout
