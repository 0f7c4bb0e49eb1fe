"""Render a study's report page in headless Chromium and save a screenshot.

    python3 benchmarks/report_screenshot.py STUDY.yaml OUT.png [--width 1400]

Writes the report (``calib report``) into a temporary directory, opens its
``index.html`` from a file:// URL in Debian's ``chromium`` through the
DevTools protocol (the ``websocket-client`` package, in the ``test`` extra),
and saves a PNG of the whole page. It also prints what the page check found:
console errors, images that did not decode, requests that left the file
(none is expected: the page is self-contained).

:func:`open_page` is the harness the report tests use too.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",  # runs as root in CI
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    "--mute-audio",
)

#: JavaScript run in the loaded page: what the checks need, as JSON
PAGE_PROBE = r"""
(() => {
  const images = Array.from(document.images).map(img => ({
    alt: img.alt, complete: img.complete, width: img.naturalWidth, height: img.naturalHeight,
    scheme: (img.currentSrc || img.src).split(':')[0]}));
  const table = document.querySelector('table#calibration');
  const rows = table ? Array.from(table.tBodies[0].rows).map(tr => Array.from(tr.cells).map(td => ({
    columns: (td.dataset.columns || '').split(' ').filter(Boolean),
    value: td.dataset.value === undefined ? null : td.dataset.value,
    text: td.textContent.trim()}))) : null;
  const fits = Array.from(document.querySelectorAll('[data-fit]')).map(e => ({
    column: e.dataset.fit, value: e.dataset.value}));
  const status = document.querySelector('#status');
  return JSON.stringify({title: document.title, images, rows, fits,
    state: status ? status.dataset.state : null, status: status ? status.textContent.trim() : null,
    sections: Array.from(document.querySelectorAll('section[data-moisture]')).map(s => s.dataset.moisture),
    height: Math.ceil(document.documentElement.scrollHeight)});
})()
"""


def find_chromium() -> str | None:
    """The Chromium executable (CALIB_CHROMIUM, else ``chromium`` or ``chromium-browser`` on PATH)."""
    explicit = os.environ.get("CALIB_CHROMIUM")
    if explicit:
        return explicit if Path(explicit).exists() else None
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass
class PageCheck:
    """What the browser saw while it loaded one page."""

    url: str
    probe: dict[str, Any]
    console_errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)  # every URL the page asked for
    screenshot: Path | None = None
    pdf: Path | None = None
    pdf_pages: int | None = None  # pages of the printed PDF (A4 landscape by the page's print styles)

    @property
    def network_requests(self) -> list[str]:
        """Requests that left the file: anything but file: and data: URLs."""
        return [u for u in self.requests if not u.startswith(("file:", "data:"))]

    @property
    def broken_images(self) -> list[dict[str, Any]]:
        return [i for i in self.probe.get("images", []) if not (i["complete"] and i["width"] > 0 and i["height"] > 0)]


class _DevTools:
    """A minimal DevTools protocol client over one page's websocket."""

    def __init__(self, ws_url: str, timeout_s: float) -> None:
        import websocket  # websocket-client

        self.ws = websocket.create_connection(ws_url, timeout=timeout_s, suppress_origin=True)
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        mine = self.next_id
        self.ws.send(json.dumps({"id": mine, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == mine:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)

    def wait_for(self, method: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(e["method"] == method for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {method} within {timeout_s:g} s")
            msg = json.loads(self.ws.recv())
            if "method" in msg:
                self.events.append(msg)

    def close(self) -> None:
        self.ws.close()


def _console_errors(events: list[dict[str, Any]]) -> list[str]:
    errors = []
    for e in events:
        p = e.get("params", {})
        if e["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            errors.append("console." + p["type"] + ": " + " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        elif e["method"] == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            errors.append("exception: " + str(d.get("exception", {}).get("description") or d.get("text")))
        elif e["method"] == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            entry = p["entry"]
            errors.append(f"log ({entry.get('source')}): {entry.get('text')} {entry.get('url', '')}".strip())
    return errors


def open_page(html: Path, screenshot: Path | None = None, *, width: int = 1400, timeout_s: float = 60.0,
              chromium: str | None = None, pdf: Path | None = None) -> PageCheck:
    """Load ``html`` from its file:// URL in headless Chromium and check it.

    Args:
        html: the page.
        screenshot: where to save a PNG of the whole page (None: no screenshot).
        pdf: where to save the page as printed (None: not printed).
        width: viewport width in CSS pixels.
        timeout_s: limit for the browser to start and the page to load.
        chromium: the executable (default: :func:`find_chromium`).
    Returns:
        the probe's findings, every console error and every request the page made.
    Raises:
        FileNotFoundError: no Chromium; RuntimeError/TimeoutError: the browser misbehaved.
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("chromium is not installed (apt-get install chromium, or set CALIB_CHROMIUM)")
    url = Path(html).resolve().as_uri()
    # Chromium's helper processes may still be writing the profile as the browser goes: the whole
    # process group is ended below, and a profile folder left behind is no error
    with tempfile.TemporaryDirectory(prefix="calib-chromium-", ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-address=127.0.0.1",
             "--remote-debugging-port=0", f"--window-size={width},900", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        try:
            port_file = Path(profile) / "DevToolsActivePort"
            deadline = time.monotonic() + timeout_s
            while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
                if proc.poll() is not None:
                    raise RuntimeError(f"{exe} exited with status {proc.returncode} before it opened DevTools")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{exe} did not open DevTools within {timeout_s:g} s")
                time.sleep(0.05)
            port = int(port_file.read_text().split("\n")[0])
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=timeout_s) as resp:
                targets = json.load(resp)
            page = next(t for t in targets if t.get("type") == "page")
            dt = _DevTools(page["webSocketDebuggerUrl"], timeout_s)
            try:
                for domain in ("Page", "Runtime", "Log", "Network"):
                    dt.call(f"{domain}.enable")
                dt.call("Emulation.setDeviceMetricsOverride", width=width, height=900, deviceScaleFactor=1, mobile=False)
                dt.events.clear()  # only what the report page does counts
                dt.call("Page.navigate", url=url)
                dt.wait_for("Page.loadEventFired", timeout_s)
                probe = json.loads(dt.call("Runtime.evaluate", expression=PAGE_PROBE, returnByValue=True)["result"]["value"])
                check = PageCheck(url, probe)
                if screenshot is not None:
                    height = max(int(probe["height"]), 100)
                    dt.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
                    shot = dt.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
                    Path(screenshot).write_bytes(base64.b64decode(shot["data"]))
                    check.screenshot = Path(screenshot)
                if pdf is not None:
                    printed = base64.b64decode(dt.call("Page.printToPDF", preferCSSPageSize=True,
                                                       printBackground=True)["data"])
                    Path(pdf).write_bytes(printed)
                    check.pdf = Path(pdf)
                    check.pdf_pages = len(re.findall(rb"/Type\s*/Page[^s]", printed))
                dt.call("Runtime.evaluate", expression="1")  # drain events that arrived meanwhile
                check.console_errors = _console_errors(dt.events)
                check.requests = [e["params"]["request"]["url"] for e in dt.events if e["method"] == "Network.requestWillBeSent"]
            finally:
                dt.close()
        finally:
            _end_group(proc)
    return check


def _end_group(proc: subprocess.Popen) -> None:
    """End Chromium and its helpers (it runs in a session of its own) and wait for the browser."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
            break
        except subprocess.TimeoutExpired:
            continue
    deadline = time.monotonic() + 5  # the helpers of the group, after the browser
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def main(argv: list[str] | None = None) -> int:
    import argparse

    from calib.errors import CalibError
    from calib.report import write_report
    from calib.study import load_study

    p = argparse.ArgumentParser(description="screenshot of a study's report page (headless Chromium)")
    p.add_argument("study", help="the study file (YAML); its store must hold trials")
    p.add_argument("png", help="the screenshot to write")
    p.add_argument("--width", type=int, default=1400, help="viewport width in CSS pixels")
    args = p.parse_args(argv)
    try:
        study = load_study(args.study)
        with tempfile.TemporaryDirectory(prefix="calib-report-") as out:
            write_report(study, out)
            check = open_page(Path(out) / "index.html", Path(args.png), width=args.width)
    except (CalibError, FileNotFoundError) as exc:
        print(f"report_screenshot: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.png} ({check.probe['height']} px high, {len(check.probe['images'])} images, "
          f"{len(check.broken_images)} broken, {len(check.console_errors)} console errors, "
          f"{len(check.network_requests)} network requests)")
    for line in check.console_errors + check.network_requests:
        print(f"  {line}")
    return 0 if not (check.console_errors or check.network_requests or check.broken_images) else 2


if __name__ == "__main__":
    raise SystemExit(main())
