"""`calib report`: the page's table against `calib export`, its state while a study runs, --watch, bad input.

Studies are calibrated in this process against the closed-form backend double
(tests/fakes.py) with the inline executor; the `calib` command then runs in a
subprocess and reaches the same double through the entry point of tests/plugin.
The page is read with the standard library's HTML parser; tests/test_report_browser.py
loads it in a real browser.
"""

from __future__ import annotations

import html.parser
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from calib.report_html import calibration_table, format_value, render_diagnosis
from calib.store import TrialStore
from calib.store.store import make_lock_owner
from tests import fakes

from tests.cli_driver import ROOT, calib, env
MOISTURES = (11.2, 18.7, 28.2)


# --------------------------------------------------------------------------- helpers (also used by test_report_browser)




def study_doc(budget: int = 6, options: dict | None = None, sleep_s: float = 0.0) -> dict:
    cases = {
        11.2: (1379, 42.2, 4.7, [14.42, 17.42, 25.47]),
        18.7: (1393, 41.6, 4.8, [12.58, 17.78, 25.06]),
        28.2: (1410, 37.5, 5.0, [10.31, 15.19, 21.97]),
    }
    return {
        "name": "report",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [
            {"moisture_pct": m, "particle_density_kg_m3": rho, "particle_friction_angle_deg": phi, "timestep_us": dt,
             "points": [{"normal_stress_kpa": s, "tau_kpa": t} for s, t in zip((11.96, 19.61, 29.42), taus)]}
            for m, (rho, phi, dt, taus) in cases.items()]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"initial_points": 3, "budget": budget, "seed": 5, "batch_size": 2},
        "backend": {"name": "analytic", "fidelity": "smoke", "options": {"sleep_s": sleep_s, **(options or {})}},
        "executor": {"kind": "local", "workers": 2},
        "storage": "sqlite:///report.db",
    }


def write_study(folder: Path, doc: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def calibrate(folder: Path, budget: int = 6, options: dict | None = None) -> Path:
    """A finished study (in this process, inline executor): returns the study file."""
    from calib.calibrator import run_study
    from calib.study import load_study

    path = write_study(folder, study_doc(budget, options))
    undo = fakes.register_analytic()
    try:
        run_study(load_study(path), executor=fakes.InlineExecutor(slots=2))
    finally:
        undo()
    return path


def make_running(path: Path, live: bool = True) -> None:
    """Make the stored study look like one that a coordinator is running: one RUNNING trial, a fresh lease."""
    with TrialStore(f"sqlite:///{path.parent / 'report.db'}", create=False) as store:
        sid = store.find_study("report").id
        n = len(store.trials(sid, MOISTURES[1]))
        store.create_trial(sid, MOISTURES[1], {"cohesion_pa": 2.0e4, "eta": 0.1}, number=n)
        if live:
            store.acquire_lock(sid, "*", make_lock_owner())


class PageParser(html.parser.HTMLParser):
    """The parts of the page the tests read: table cells, fits, status, sections, images, failed-trial rows."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[dict]] = []
        self.fits: dict[str, object] = {}
        self.status: dict[str, str] = {}
        self.sections: list[float] = []
        self.images: list[str] = []
        self.refresh: str | None = None
        self.text: list[str] = []
        self._in_table = self._in_body = False
        self._cell: dict | None = None
        self._status_open = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id") == "calibration":
            self._in_table = True
        elif tag == "tbody" and self._in_table:
            self._in_body = True
        elif tag == "tr" and self._in_body:
            self.rows.append([])
        elif tag == "td" and self._in_body:
            self._cell = {"columns": a["data-columns"].split(), "value": json.loads(a["data-value"]), "text": ""}
        elif tag == "li" and "data-fit" in a:
            self.fits[a["data-fit"]] = json.loads(a["data-value"])
        elif tag == "p" and a.get("id") == "status":
            self.status = {"state": a["data-state"], "text": ""}
            self._status_open = True
        elif tag == "section" and "data-moisture" in a:
            self.sections.append(json.loads(a["data-moisture"]))
        elif tag == "img":
            self.images.append(a.get("src", ""))
        elif tag == "meta" and a.get("http-equiv") == "refresh":
            self.refresh = a.get("content")

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self.rows[-1].append(self._cell)
            self._cell = None
        elif tag == "tbody":
            self._in_body = False
        elif tag == "table":
            self._in_table = False
        elif tag == "p":
            self._status_open = False

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell["text"] += data
        if self._status_open:
            self.status["text"] += data


def parse_page(path: Path) -> PageParser:
    p = PageParser()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def export_json(path: Path) -> dict:
    proc = calib("export", str(path), "--format", "json", cwd=path.parent)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def assert_table_matches_export(rows: list[list[dict]], doc: dict) -> None:
    """One row per moisture, and every export column of that row in a cell holding the exported value."""
    assert len(rows) == len(doc["table"]) == len(MOISTURES)
    for cells, record in zip(rows, doc["table"]):
        by_column = {c: cell for cell in cells for c in cell["columns"]}
        assert set(by_column) == set(record), "every export column has a cell, and only those"
        for column, value in record.items():
            cell = by_column[column]
            assert cell["value"] == value, (column, cell["value"], value)
            shown = cell["text"].strip()
            if value is None:
                assert shown == "–"
            elif isinstance(value, str):  # a name (the fidelity of the row's trial)
                assert shown == value, (column, shown, value)
            else:  # the text is the value rounded for reading (4 significant digits), not another number
                assert float(shown.replace(",", "")) == pytest.approx(value, rel=5e-4, abs=1e-12), (column, shown, value)


# --------------------------------------------------------------------------- the page against the export


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    # bonds above 2e5 Pa "blow the packing apart" in the double: some trials fail, with a reason
    return calibrate(tmp_path_factory.mktemp("finished"), budget=6, options={"fail_above_pa": 2.0e5})


@pytest.fixture(scope="module")
def finished_report(finished) -> Path:
    """`calib report -o rep` of the finished study: the directory."""
    out = finished.parent / "rep"
    proc = calib("report", str(finished), "-o", str(out), cwd=finished.parent)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"wrote {out / 'index.html'} (and the PNGs beside it)"
    return out


def test_page_table_and_fits_are_the_export(finished, finished_report):
    out = finished_report
    page = parse_page(out / "index.html")
    doc = export_json(finished)
    assert_table_matches_export(page.rows, doc)
    assert page.fits == doc["fits"] and set(doc["fits"]) >= {"cohesion_normal_pa", "eta_roll"}
    assert page.sections == list(MOISTURES)
    assert page.status["state"] == "finished" and page.refresh is None
    # self-contained: every image is inline; nothing on the page points outside it
    text = (out / "index.html").read_text()
    assert page.images and all(src.startswith("data:image/svg+xml;base64,") for src in page.images)
    assert "http://" not in text and "https://" not in text and "<script" not in text
    # the PNGs are kept beside the page, and the CSV is the export's
    for name in ("table.csv", "table.fits.csv", "fits.png", "convergence.png", "envelopes.png", "curves_11.2.png", "curves_28.2.png"):
        assert (out / name).is_file(), name
    assert (out / "curves_18.7.png").read_bytes()[:4] == b"\x89PNG"
    exported = finished.parent / "exported.csv"
    assert calib("export", str(finished), "-o", str(exported), cwd=finished.parent).returncode == 0
    assert (out / "table.csv").read_text() == exported.read_text()
    assert (out / "table.fits.csv").read_text() == (finished.parent / "exported.fits.csv").read_text()


def test_failed_trials_are_listed_with_their_reasons(finished, finished_report):
    page_text = "".join(parse_page(finished_report / "index.html").text)
    with TrialStore(f"sqlite:///{finished.parent / 'report.db'}", create=False) as store:
        failed = [t for t in store.trials(store.find_study("report").id) if t.state == "FAILED"]
    assert failed, "the study is set up so that some trials fail"
    for t in failed:
        assert t.error and t.error in page_text
        assert "blew the packing apart" in t.error


def test_a_study_whose_every_trial_failed_still_has_its_page(tmp_path):
    path = calibrate(tmp_path / "s", budget=2, options={"fail_above_pa": 500.0})  # below the range: all fail
    out = tmp_path / "rep"
    proc = calib("report", str(path), "-o", str(out), cwd=path.parent)
    assert proc.returncode == 0, proc.stderr
    page = parse_page(out / "index.html")
    assert_table_matches_export(page.rows, export_json(path))
    assert all(cell["text"] == "–" for row in page.rows for cell in row if "cohesion_normal_pa" in cell["columns"])
    assert not page.fits and len(page.images) == 2 * len(MOISTURES)  # envelope and search per moisture, no fits, no curves
    text = "".join(page.text)
    assert text.count("No complete trial yet: 2 finished (2 failed)") == len(MOISTURES)
    assert text.count("blew the packing apart") == 2 * len(MOISTURES) * 3  # every load of every trial, with its reason


def test_git_describe_or_version_on_the_page(finished_report):
    """From a git work tree the page names the commit (`git describe`), else the package version."""
    import re

    import calib as pkg

    shown = re.search(r"<dt>calib</dt><dd>([^<]+)</dd>", (finished_report / "index.html").read_text()).group(1)
    from_tree = Path(pkg.__file__).resolve().parent == ROOT / "calib"
    if not (from_tree and subprocess.run(["git", "-C", str(ROOT), "rev-parse"], capture_output=True).returncode == 0):
        assert shown == pkg.__version__
        return
    m = re.fullmatch(re.escape(pkg.__version__) + r" \(git (?:.+-g)?([0-9a-f]{7,40})(?:-dirty)?\)", shown)
    assert m, shown
    # a commit of this repository (compared by hash, not by string: others may commit meanwhile)
    assert subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", m.group(1) + "^{commit}"]).returncode == 0


# --------------------------------------------------------------------------- a running study


@pytest.mark.parametrize("live", [True, False], ids=["running", "stopped"])
def test_page_of_an_unfinished_study_says_how_far_it_is(tmp_path, live):
    path = calibrate(tmp_path / "s", budget=3)
    make_running(path, live=live)
    out = tmp_path / "rep"
    proc = calib("report", str(path), "-o", str(out), "--budget", "5", cwd=path.parent)
    assert proc.returncode == 0, proc.stderr
    page = parse_page(out / "index.html")
    status = " ".join(page.status["text"].split())
    assert page.status["state"] == ("running" if live else "stopped")
    assert "11.2 %: 3/5" in status and "18.7 %: 3/5 (1 running)" in status and "28.2 %: 3/5" in status
    assert "Written 20" in status and "UTC" in status
    if not live:
        assert "calib resume study.yaml" in status
    assert_table_matches_export(page.rows, export_json(path))


def test_watch_rewrites_until_the_study_finishes(tmp_path):
    """In process: a pause lets the study go on, a pass that cannot read the store is skipped, the pass
    after the last trial ends the watch."""
    from calib.calibrator import run_study
    from calib.report import watch_report
    from calib.study import load_study

    path = calibrate(tmp_path / "s", budget=3)
    undo = fakes.register_analytic()
    try:
        study = load_study(path).with_overrides(budget=4)
        db, away = path.parent / "report.db", path.parent / "away.db"
        seen, pauses = [], []

        def on_write(out, prog):
            page = parse_page(out / "index.html")
            seen.append((prog.state, sum(prog.done.values()), page.status["state"], page.refresh))

        def sleep(seconds):
            pauses.append(seconds)
            if len(pauses) == 1:  # the store is unreadable for one pass: that pass writes nothing
                db.rename(away)
            else:
                away.rename(db)
                run_study(study, executor=fakes.InlineExecutor(slots=2), budget=4)

        out = watch_report(study, tmp_path / "rep", every_s=7, on_write=on_write, sleep=sleep)
    finally:
        undo()
    assert out == tmp_path / "rep" and pauses == [7, 7]
    assert seen == [("stopped", 9, "stopped", "7"), ("finished", 12, "finished", None)]


@pytest.mark.slow
def test_watch_command_follows_a_real_run_and_stops_by_itself(tmp_path):
    path = write_study(tmp_path, study_doc(budget=4, sleep_s=0.5))
    run = subprocess.Popen([sys.executable, "-m", "calib", "run", str(path), "-q"], cwd=tmp_path, env=env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        db = tmp_path / "report.db"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the watch starts once the study has its first trial
            time.sleep(0.2)
            try:
                with TrialStore(f"sqlite:///{db}", create=False) as store:
                    if store.find_study("report") and store.trials(store.find_study("report").id):
                        break
            except Exception:  # not created yet
                continue
        watch = calib("report", str(path), "--watch", "--every", "0.5", "-o", str(tmp_path / "rep"), cwd=tmp_path,
                      timeout=300)
        assert run.wait(timeout=300) == 0, run.stderr.read()
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        run.stdout.close()
        run.stderr.close()
    assert watch.returncode == 0, watch.stderr
    lines = watch.stdout.strip().splitlines()
    assert len(lines) >= 2 and "index.html: running" in lines[0] and lines[-1].endswith("index.html: finished, 12/12 trials")
    page = parse_page(tmp_path / "rep" / "index.html")
    assert page.status["state"] == "finished" and page.refresh is None
    assert_table_matches_export(page.rows, export_json(path))


# --------------------------------------------------------------------------- bad input: one line, nothing written


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("calib: error: ")
    return lines[0]


def test_a_study_without_trials_is_refused(tmp_path):
    from calib.study import load_study

    path = write_study(tmp_path, study_doc())
    line = _one_line_error(calib("report", str(path), "-o", str(tmp_path / "rep"), cwd=tmp_path))
    assert "calib run" in line and not (tmp_path / "report.db").exists()  # no store: nothing created
    undo = fakes.register_analytic()
    try:
        study = load_study(path)
    finally:
        undo()
    with TrialStore(study.storage_url) as store:  # the study is stored, but no trial has been run yet
        store.get_or_create_study(study.name, study.spec(), study.spec_hash())
    line = _one_line_error(calib("report", str(path), "-o", str(tmp_path / "rep"), cwd=tmp_path))
    assert "has no trials yet" in line and "calib run" in line
    assert not (tmp_path / "rep").exists() and not (tmp_path / "study_report").exists()


def test_an_output_directory_that_cannot_be_written_is_refused(finished, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for target, needle in ((blocker, "is a file"), (blocker / "rep", "is a file"), (blocker / "x" / "rep", "is a file")):
        line = _one_line_error(calib("report", str(finished), "-o", str(target), cwd=finished.parent))
        assert needle in line and str(target) in line and "-o" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"] and blocker.read_text() == "not a directory"


def test_a_changed_spec_is_refused_as_calib_run_refuses_it(tmp_path):
    path = calibrate(tmp_path / "s", budget=2)
    doc = yaml.safe_load(path.read_text())
    doc["lab"]["moistures"][0]["points"][0]["tau_kpa"] = 15.0  # the lab value edited after the study ran
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    before = sorted(p.name for p in path.parent.iterdir())
    report_line = _one_line_error(calib("report", str(path), "-o", str(path.parent / "rep"), cwd=path.parent))
    run_line = _one_line_error(calib("run", str(path), "-q", cwd=path.parent))
    assert report_line == run_line and "different spec" in report_line and "moistures" in report_line
    assert sorted(p.name for p in path.parent.iterdir()) == before


@pytest.mark.parametrize("args, needle", [(("--every", "5"), "--every needs --watch"),
                                          (("--watch", "--every", "0"), "--every must be a positive")])
def test_bad_watch_options(finished, tmp_path, args, needle):
    line = _one_line_error(calib("report", str(finished), "-o", str(tmp_path / "rep"), *args, cwd=finished.parent))
    assert needle in line and not (tmp_path / "rep").exists()


# --------------------------------------------------------------------------- rendering pieces


def _doc(records):
    return {"study": "s", "objective": "mean", "table": records, "fits": {}}


def _cells(table_html: str) -> list[dict]:
    p = PageParser()
    p.feed(table_html)
    return p.rows[0]


def test_tied_parameters_share_a_cell_and_untied_ones_do_not():
    tied = _cells(calibration_table(_doc([{"moisture_pct": 11.2, "cohesion_normal_pa": 5e3, "cohesion_shear_pa": 5e3,
                                            "eta_roll": 0.1, "eta_twist": 0.1}])))
    assert [c["columns"] for c in tied] == [["moisture_pct"], ["cohesion_normal_pa", "cohesion_shear_pa"], ["eta_roll", "eta_twist"]]
    untied = _cells(calibration_table(_doc([{"moisture_pct": 11.2, "cohesion_normal_pa": 5e3, "cohesion_shear_pa": 4e3,
                                              "eta_roll": 0.1, "eta_twist": 0.1}])))
    assert [c["columns"] for c in untied] == [["moisture_pct"], ["cohesion_normal_pa"], ["cohesion_shear_pa"],
                                              ["eta_roll", "eta_twist"]]


def test_columns_the_table_does_not_know_are_shown_under_their_export_names():
    html_ = calibration_table(_doc([{"moisture_pct": 11.2, "mean_error_pct": 3.0,
                                     "cohesion_pa_interval_low": 1.5e3, "gap_kpa": 4.25}]))
    cells = _cells(html_)
    assert [c["columns"] for c in cells] == [["moisture_pct"], ["mean_error_pct"], ["cohesion_pa_interval_low"],
                                             ["gap_kpa"]]
    assert [c["value"] for c in cells] == [11.2, 3.0, 1.5e3, 4.25]
    assert ">cohesion_pa_interval_low<" in html_ and ">gap_kpa<" in html_


def test_standard_errors_out_of_sample_errors_and_intervals_have_their_groups():
    html_ = calibration_table(_doc([{"moisture_pct": 11.2, "objective": 3.0, "objective_se": 0.5,
                                     "oos_error_pct": 4.25, "oos_error_se_pct": 0.75, "oos_samples": 3,
                                     "interval_low_eta": 0.02, "interval_high_eta": 0.09}]))
    cells = _cells(html_)
    assert [c["columns"] for c in cells] == [["moisture_pct"], ["objective"], ["objective_se"], ["oos_error_pct"],
                                             ["oos_error_se_pct"], ["oos_samples"], ["interval_low_eta"],
                                             ["interval_high_eta"]]
    assert ">out of sample<" in html_ and ">interval of eta<" in html_


def test_format_value():
    assert format_value(None) == "–" and format_value(float("nan")) == "–"
    assert format_value(16635.2) == "16,635" and format_value(0.087541) == "0.08754" and format_value(12.1749) == "12.17"
    assert format_value(6.0, "trials_used") == "6" and format_value(0) == "0" and format_value(1.25e-5) == "1.250e-05"


def test_diagnosis_renders_a_result_dict_in_rank_order_escaped():
    out = render_diagnosis({
        "verdict": "a gap beyond noise at <low> loads",
        "effects": [{"name": "wall_friction", "explained_pct": 61.0, "p_value": 0.01, "strength": 0.3,
                     "strength_interval": [0.2, 0.4]},
                    {"name": "bond_reformation", "explained_pct": 12.0, "p_value": 0.4}],
        "residuals": [{"moisture_pct": 11.2, "normal_stress_kpa": 11.96, "residual_kpa": -1.5, "scatter_kpa": 0.5},
                      {"moisture_pct": 11.2, "normal_stress_kpa": 29.42, "residual_kpa": 0.2, "scatter_kpa": 0.5}],
        "envelopes": [{"moisture_pct": 11.2, "effect": "wall_friction",
                       "before": {"friction_angle_deg": 30.0, "cohesion_kpa": 4.0},
                       "after": {"friction_angle_deg": 32.5, "cohesion_kpa": 5.5}}],
    })
    assert "a gap beyond noise at &lt;low&gt; loads" in out and "<low>" not in out
    assert out.index("wall_friction") < out.index("bond_reformation")
    assert "<td>1</td><td>wall_friction</td>" in out and "<td>2</td><td>bond_reformation</td>" in out
    residual_rows = out.split("residuals")[1].split("</table>")[0].split("<tr>")[2:]
    assert "<td>yes</td>" in residual_rows[0] and "<td>no (noise)</td>" in residual_rows[1]
    envelope_row = out.split("envelopes")[1].split("<tr>")[2]
    assert envelope_row.index(">30<") < envelope_row.index(">32.5<") < envelope_row.index(">4<") < envelope_row.index(">5.5<")


def test_without_diagnosis_results_the_page_says_how_to_run_it(finished_report):
    text = (finished_report / "index.html").read_text()
    section = text.split('<section id="diagnosis">')[1].split("</section>")[0]
    assert "calib diagnose study.yaml" in section and section.count("<p") == 1
