"""Small statistics the benchmark scripts share (import it from a script in this folder)."""

from __future__ import annotations

import math
import os

import numpy as np


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error of the mean (nan with one value)."""
    x = np.asarray(x, float)
    return float(x.mean()), (float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan)


def footer(meta: dict, jobs: int) -> str:
    """The last line of a benchmark's report: when, the machine's load at the start and the end, the job count, a note."""
    return (f"# {meta.get('when', '?')}: load average at the start {meta.get('load_start', '?')}, at the end "
            f"{meta.get('load_end', '?')} on {os.cpu_count()} cores; {jobs} jobs; {meta.get('note', '')}")
