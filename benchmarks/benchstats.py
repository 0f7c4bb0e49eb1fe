"""Small statistics the benchmark scripts share (import it from a script in this folder)."""

from __future__ import annotations

import math

import numpy as np


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error of the mean (nan with one value)."""
    x = np.asarray(x, float)
    return float(x.mean()), (float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan)
