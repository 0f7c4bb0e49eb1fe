"""The report page in a real browser: headless Chromium over the DevTools protocol.

For the page of a finished study and of a running one: no console error, every
image decoded with a non-zero size, one table row per moisture holding the
values of `calib export --format json`, nothing fetched from the network, a
full-page screenshot, and a print to PDF (A4 landscape, a page per moisture).
The harness itself (benchmarks/report_screenshot.py) is first shown to catch
each of those faults on a page made to have them.

CALIB_REPORT_SHOTS=DIR keeps the screenshots there (to look at them).
Skips when Chromium or the websocket-client package is missing, unless
CALIB_REQUIRE_CHROMIUM=1 (CI sets it), where that is a failure.
"""

from __future__ import annotations

import importlib.util
import os
import re
import struct
from pathlib import Path

import pytest

from benchmarks.report_screenshot import find_chromium, open_page
from tests.test_report import MOISTURES, assert_table_matches_export, calib, calibrate, export_json, make_running

REQUIRED = os.environ.get("CALIB_REQUIRE_CHROMIUM") == "1"


def _missing() -> str | None:
    if find_chromium() is None:
        return "chromium is not installed (Debian: apt-get install chromium)"
    if importlib.util.find_spec("websocket") is None:
        return "the websocket-client package is not installed (pip install .[test])"
    return None


@pytest.fixture(autouse=True)
def browser():
    why = _missing()
    if why is not None:
        if REQUIRED:
            pytest.fail(f"CALIB_REQUIRE_CHROMIUM=1 but {why}")
        pytest.skip(why)


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def _rows(probe: dict) -> list[list[dict]]:
    import json

    return [[{"columns": c["columns"], "value": json.loads(c["value"]), "text": c["text"]} for c in row]
            for row in probe["rows"]]


def test_the_harness_sees_console_errors_broken_images_and_network_requests(tmp_path):
    page = tmp_path / "faulty.html"
    page.write_text(
        "<!DOCTYPE html><html><head><title>faulty</title></head><body>"
        '<img alt="remote" src="http://calib-test.invalid/x.png">'
        '<img alt="inline" src="data:image/gif;base64,R0lGODlhAQABAIAAAP///wAAACH5BAEAAAAALAAAAAABAAEAAAICRAEAOw==">'
        "<script>console.error('on purpose'); no_such_function();</script></body></html>"
    )
    check = open_page(page)
    assert check.network_requests == ["http://calib-test.invalid/x.png"]
    assert [i["alt"] for i in check.broken_images] == ["remote"]
    assert any("on purpose" in e for e in check.console_errors)
    assert any("no_such_function" in e for e in check.console_errors)


def _check(html: Path, shot: Path, export_doc: dict, state: str) -> dict:
    check = open_page(html, shot, width=1400, pdf=shot.with_suffix(".pdf"))
    assert check.console_errors == []
    assert check.network_requests == [] and check.requests[0] == html.resolve().as_uri()
    images = check.probe["images"]
    assert check.broken_images == [] and len(images) >= 1 + 2 * len(MOISTURES)
    assert all(i["scheme"] == "data" and i["width"] > 100 and i["height"] > 100 for i in images)
    assert check.probe["state"] == state
    assert [float(m) for m in check.probe["sections"]] == list(MOISTURES)
    assert_table_matches_export(_rows(check.probe), export_doc)
    width, height = _png_size(shot)
    assert width == 1400 and height == check.probe["height"] > 900  # the whole page, not one screen
    # printed: A4 landscape, the top on its own page(s) and each moisture starting a page
    printed = check.pdf.read_bytes()
    assert re.search(rb"/MediaBox \[0 0 841\.9\d* 594\.9\d*\]", printed)
    assert check.pdf_pages >= 1 + len(MOISTURES)
    return check.probe


@pytest.mark.slow  # about 35 s: two studies, two reports, two exports, two browser runs
def test_finished_and_running_study_pages_in_chromium(tmp_path):
    done = calibrate(tmp_path / "done", budget=5, options={"fail_above_pa": 2.0e5})
    running = calibrate(tmp_path / "running", budget=3)
    make_running(running, live=True)
    for path, budget, state in ((done, None, "finished"), (running, "5", "running")):
        out = path.parent / "rep"
        extra = ("--budget", budget) if budget else ()
        proc = calib("report", str(path), "-o", str(out), *extra, cwd=path.parent)
        assert proc.returncode == 0, proc.stderr
        shot = Path(os.environ.get("CALIB_REPORT_SHOTS", tmp_path)) / f"report-{state}.png"
        probe = _check(out / "index.html", shot, export_json(path), state)
        if state == "running":
            assert "3/5" in probe["status"] and "1 running" in probe["status"]
