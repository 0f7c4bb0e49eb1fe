"""One canonical key per physical quantity that the project indexes by.

A normal load or a moisture content is rounded once, here, and every table,
dict, query and export column uses that key. Two values that share a key are
the same point; a study that names two of them is refused at validation
(with both values named), never merged silently.
"""

from __future__ import annotations

LOAD_DECIMALS = 3  # kPa: 11.96 and 11.96001 are one load, so are 100.0001 and 100.0002; 11.961 another
MOISTURE_DECIMALS = 3  # %: 18.700 and 18.7004 are one moisture content; 18.701 another


def load_key(normal_stress_kpa: float) -> float:
    """The canonical value of a normal load in kPa."""
    return round(float(normal_stress_kpa), LOAD_DECIMALS) + 0.0


def moisture_key(moisture_pct: float) -> float:
    """The canonical value of a moisture content in %."""
    return round(float(moisture_pct), MOISTURE_DECIMALS) + 0.0


def load_label(normal_stress_kpa: float) -> str:
    """The load as written in column names (``rel_error_11.96kpa_pct``): the key, trailing zeros dropped."""
    return f"{load_key(normal_stress_kpa):.{LOAD_DECIMALS}f}".rstrip("0").rstrip(".")
