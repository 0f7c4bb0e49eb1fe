"""Measured data: the lab's envelope points per moisture content, raw curves -> tau_max.

Two CSV formats (see ``calib/data/``):

* materials (Table 1 of the paper), one row per moisture content::

      moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us

  ``timestep_us`` may be left out (or left blank): the fidelity's time-step
  factor then sets dt (Eq. 23).
* shear strength (Table 2), one row per moisture content and normal load::

      moisture_pct,normal_stress_kpa,tau_measured_kpa[,other columns]

  Other columns (the paper's simulated values, say) are ignored.

Every error is a one-line :class:`~calib.errors.StudyError` that names the
file, the row and the column.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from calib.errors import StudyError

MATERIALS_COLUMNS = ("moisture_pct", "particle_density_kg_m3", "particle_friction_angle_deg")
MATERIALS_OPTIONAL = ("timestep_us",)
SHEAR_COLUMNS = ("moisture_pct", "normal_stress_kpa", "tau_measured_kpa")

#: moistures closer than this [%] are the same moisture content
MOISTURE_TOL_PCT = 1e-6


@dataclass(frozen=True)
class LabPoint:
    """One measured point of the failure envelope."""

    normal_stress_kpa: float
    tau_kpa: float  # measured peak shear stress (Eq. 2)


@dataclass(frozen=True)
class MoistureCase:
    """Everything measured at one moisture content (Tables 1 and 2)."""

    moisture_pct: float
    density_kg_m3: float
    friction_deg: float  # particle friction angle phi'
    timestep_s: float | None  # Table 1 (given in us in files)
    points: tuple[LabPoint, ...]  # sorted by normal stress
    young_pa: float | None = None  # set when the young-vs-moisture effect is on

    @property
    def normal_stresses_kpa(self) -> list[float]:
        return [p.normal_stress_kpa for p in self.points]

    @property
    def taus_kpa(self) -> list[float]:
        return [p.tau_kpa for p in self.points]

    def to_dict(self) -> dict:
        return {
            "moisture_pct": self.moisture_pct,
            "density_kg_m3": self.density_kg_m3,
            "friction_deg": self.friction_deg,
            "timestep_s": self.timestep_s,
            "young_pa": self.young_pa,
            "points": [{"normal_stress_kpa": p.normal_stress_kpa, "tau_kpa": p.tau_kpa} for p in self.points],
        }


# --------------------------------------------------------------------------- value checks


def parse_number(
    value: object,
    where: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    allow_none: bool = False,
) -> float | None:
    """A finite float from ``value`` or a one-line StudyError naming ``where``.

    Strings that read as numbers are accepted: PyYAML reads ``1e6`` (no dot)
    as a string, and CSV cells are strings.
    """
    if value is None or (isinstance(value, str) and value.strip() == ""):
        if allow_none:
            return None
        raise StudyError(f"{where} must be a number, got nothing")
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise StudyError(f"{where} must be a number, got {type(value).__name__} {value!r}")
    try:
        x = float(value)
    except ValueError:
        raise StudyError(f"{where} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise StudyError(f"{where} must be a finite number, got {value!r}")
    if positive and not x > 0:
        raise StudyError(f"{where} must be > 0, got {_fmt(x)}")
    if nonnegative and not x >= 0:
        raise StudyError(f"{where} must be >= 0, got {_fmt(x)}")
    return x


def _fmt(x: float) -> str:
    return f"{x:g}"


def same_moisture(a: float, b: float) -> bool:
    return abs(a - b) <= MOISTURE_TOL_PCT


# --------------------------------------------------------------------------- CSV files


def _read_csv(path: Path, required: Sequence[str], where: str) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    """Header and (line number, row) pairs of a CSV file, columns checked."""
    if not path.is_file():
        raise StudyError(f"{where}: CSV file {path} not found")
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            reader.fieldnames = header
            rows = [(reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise StudyError(f"{where}: cannot read CSV file {path}: {exc}") from exc
    missing = [c for c in required if c not in header]
    if missing:
        raise StudyError(
            f"{where}: CSV file {path} lacks column(s) {', '.join(missing)}; "
            f"expected columns {', '.join(required)}, found {', '.join(header) or 'none'}"
        )
    rows = [(n, r) for n, r in rows if any((v or "").strip() for v in r.values() if isinstance(v, str))]
    if not rows:
        raise StudyError(f"{where}: CSV file {path} has a header but no data rows")
    return header, rows


def load_materials_csv(path: str | Path, where: str | None = None) -> list[dict[str, float | None]]:
    """Rows of a materials CSV as dicts with the inline-schema keys.

    Returns:
        ``[{moisture_pct, particle_density_kg_m3, particle_friction_angle_deg, timestep_us}]``
        in file order (``timestep_us`` None when absent or blank).
    Raises:
        StudyError: missing file or column, a value that is not a positive number.
    """
    path = Path(path)
    where = where or str(path)
    header, rows = _read_csv(path, MATERIALS_COLUMNS, where)
    out = []
    for line, row in rows:
        loc = f"{where} line {line}"
        out.append(
            {
                "moisture_pct": parse_number(row["moisture_pct"], f"{loc}: moisture_pct", nonnegative=True),
                "particle_density_kg_m3": parse_number(
                    row["particle_density_kg_m3"], f"{loc}: particle_density_kg_m3", positive=True
                ),
                "particle_friction_angle_deg": parse_number(
                    row["particle_friction_angle_deg"], f"{loc}: particle_friction_angle_deg", nonnegative=True
                ),
                "timestep_us": parse_number(row.get("timestep_us"), f"{loc}: timestep_us", positive=True, allow_none=True),
            }
        )
    return out


def load_shear_strength_csv(path: str | Path, where: str | None = None) -> list[dict[str, float]]:
    """Rows of a shear-strength CSV: ``[{moisture_pct, normal_stress_kpa, tau_kpa}]`` in file order.

    Raises:
        StudyError: missing file or column, a load or tau that is not > 0.
    """
    path = Path(path)
    where = where or str(path)
    header, rows = _read_csv(path, SHEAR_COLUMNS, where)
    out = []
    for line, row in rows:
        loc = f"{where} line {line}"
        out.append(
            {
                "moisture_pct": parse_number(row["moisture_pct"], f"{loc}: moisture_pct", nonnegative=True),
                "normal_stress_kpa": parse_number(row["normal_stress_kpa"], f"{loc}: normal_stress_kpa", positive=True),
                "tau_kpa": parse_number(row["tau_measured_kpa"], f"{loc}: tau_measured_kpa", positive=True),
            }
        )
    return out


def group_points(
    rows: Iterable[Mapping[str, float]], where: str
) -> list[tuple[float, list[tuple[float, float]]]]:
    """Shear-strength rows grouped by moisture: ``[(moisture, [(sigma, tau), ...])]``, file order."""
    groups: list[tuple[float, list[tuple[float, float]]]] = []
    for r in rows:
        for m, pts in groups:
            if same_moisture(m, r["moisture_pct"]):
                pts.append((r["normal_stress_kpa"], r["tau_kpa"]))
                break
        else:
            groups.append((r["moisture_pct"], [(r["normal_stress_kpa"], r["tau_kpa"])]))
    return groups


def make_points(pairs: Iterable[tuple[float, float]], where: str) -> tuple[LabPoint, ...]:
    """LabPoints sorted by normal stress; two points at one load are an error."""
    pts = sorted((LabPoint(float(s), float(t)) for s, t in pairs), key=lambda p: p.normal_stress_kpa)
    if not pts:
        raise StudyError(f"{where} must hold at least one measured point, got none")
    for a, b in zip(pts, pts[1:]):
        if abs(a.normal_stress_kpa - b.normal_stress_kpa) <= 1e-9:
            raise StudyError(
                f"{where} has two points at normal_stress_kpa {_fmt(a.normal_stress_kpa)}; "
                f"give one (averaged) peak stress per load"
            )
    return tuple(pts)


# --------------------------------------------------------------------------- raw curves


def tau_max_from_curve(
    displacement_mm: Sequence[float] | np.ndarray,
    shear_force_n: Sequence[float] | np.ndarray,
    area_mm2: float,
) -> tuple[float, float]:
    """Peak shear stress of a raw lab curve (Eq. 2): tau_max = F_max / A.

    Args:
        displacement_mm: shear displacement samples.
        shear_force_n: measured shear force at each sample.
        area_mm2: shear cross-section (60 x 60 = 3600 mm^2 in the paper).
    Returns:
        ``(tau_max_kpa, displacement_at_peak_mm)``; the first sample of the
        maximum force if it is reached more than once.
    Raises:
        ValueError: empty or mismatched arrays, non-finite values, area <= 0.
    """
    h = np.asarray(displacement_mm, dtype=float)
    f = np.asarray(shear_force_n, dtype=float)
    if h.ndim != 1 or f.ndim != 1 or h.shape != f.shape:
        raise ValueError(f"displacement_mm and shear_force_n must be 1-D of one length, got {h.shape} and {f.shape}")
    if h.size == 0:
        raise ValueError("the curve has no samples")
    if not (np.isfinite(h).all() and np.isfinite(f).all()):
        raise ValueError("the curve holds non-finite values")
    if not (math.isfinite(area_mm2) and area_mm2 > 0):
        raise ValueError(f"area_mm2 must be > 0, got {area_mm2}")
    i = int(np.argmax(f))
    # N / mm^2 = MPa = 1000 kPa
    return float(f[i] / area_mm2 * 1000.0), float(h[i])
