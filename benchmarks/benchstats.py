"""Small statistics the benchmark scripts share (import it from a script in this folder)."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error of the mean (nan with one value)."""
    x = np.asarray(x, float)
    return float(x.mean()), (float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan)


def run_meta(note: str = "") -> dict:
    """A benchmark run's meta at its start: when (local time), the load average now, a note for the footer."""
    return {"when": time.strftime("%Y-%m-%dT%H:%M"), "load_start": f"{os.getloadavg()[0]:.2f}", "note": note}


def end_meta(meta: dict) -> dict:
    """``meta`` with the load average (1/5/15 min) at the end of the run."""
    load = os.getloadavg()
    meta["load_end"] = f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    return meta


def write_results(stem: Path, text: str, rows: list[dict], summary: dict) -> None:
    """STEM.txt (the report) and STEM.json (the rows without their packings, and the summary)."""
    stem.with_name(stem.name + ".txt").write_text(text + "\n")
    slim = [{k: v for k, v in r.items() if k != "packing"} for r in rows]
    stem.with_name(stem.name + ".json").write_text(json.dumps({"rows": slim, "summary": summary}, indent=0))


def footer(meta: dict, jobs: int) -> str:
    """The last line of a benchmark's report: when, the machine's load at the start and the end, the job count, a note."""
    return (f"# {meta.get('when', '?')}: load average at the start {meta.get('load_start', '?')}, at the end "
            f"{meta.get('load_end', '?')} on {os.cpu_count()} cores; {jobs} jobs; {meta.get('note', '')}")
