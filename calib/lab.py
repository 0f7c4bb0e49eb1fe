"""Measured data: the lab's envelope points per moisture content, raw curves -> tau_max.

Two CSV formats (see ``calib/data/``):

* materials (Table 1 of the paper), one row per moisture content::

      moisture_pct,particle_density_kg_m3,particle_friction_angle_deg,timestep_us

  ``timestep_us`` may be left out (or left blank): the fidelity's time-step
  factor then sets dt (Eq. 23).
* shear strength (Table 2), one row per moisture content and normal load::

      moisture_pct,normal_stress_kpa,tau_measured_kpa[,other columns]

  Other columns (the paper's simulated values, say) are ignored.

Blank lines before the header are skipped. Columns are separated by commas
or, where the header is written with semicolons (or tabs), by semicolons (or
tabs); only then may numbers carry a decimal comma (``11,96``), which a
comma-separated file cannot hold without ambiguity. A column named twice is
refused. The file may be UTF-8 (with or without a byte-order mark), UTF-16
or Windows-1252, as spreadsheets save it (:mod:`calib.textfile`).

Moistures and loads are compared by their canonical keys
(:mod:`calib.shear.keys`): two rows whose values share a key but differ are
refused with both values named, never merged.

Every error is a one-line :class:`~calib.errors.StudyError` that names the
file, the row and the column.

Measured shear curves (``lab.curves``) are read by :mod:`calib.lab_curves`
with the same CSV reader (:func:`read_table`); a point measured with its
curve keeps it (or its repeats' curves) in :attr:`LabPoint.curves`.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Mapping, Sequence

import numpy as np

from calib.errors import StudyError
from calib.shear.keys import LOAD_DECIMALS, MOISTURE_DECIMALS, load_key, moisture_key
from calib.textfile import is_dir, is_file, read_text

if TYPE_CHECKING:
    from calib.lab_curves import LabCurve

MATERIALS_COLUMNS = ("moisture_pct", "particle_density_kg_m3", "particle_friction_angle_deg")
MATERIALS_OPTIONAL = ("timestep_us",)
SHEAR_COLUMNS = ("moisture_pct", "normal_stress_kpa", "tau_measured_kpa")

#: a decimal comma, accepted in semicolon-separated files only ("11,96", "-0,5", "1,5e3")
_DECIMAL_COMMA = re.compile(r"^\s*[-+]?\d*,\d+(?:[eE][-+]?\d+)?\s*$")


@dataclass(frozen=True)
class LabPoint:
    """One measured point of the failure envelope, with its measured curve where the study gives one."""

    normal_stress_kpa: float
    tau_kpa: float  # measured peak shear stress (Eq. 2; with repeats, the mean of their peaks)
    #: the shear stress-displacement curves of this test (``lab.curves``), one per repeat; not part of the
    #: point's identity
    curves: tuple[LabCurve, ...] = field(default=(), compare=False, repr=False)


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

    @property
    def curves(self) -> dict[float, tuple[LabCurve, ...]]:
        """The measured curves of this moisture content by load key (:func:`calib.shear.keys.load_key`), one per
        repeat of the test."""
        return {load_key(p.normal_stress_kpa): p.curves for p in self.points if p.curves}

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
    """Short (``%g``) unless that would hide a digit: 11.96001 stays 11.96001."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def same_moisture(a: float, b: float) -> bool:
    """Whether two moisture contents are one (their canonical keys are equal)."""
    return moisture_key(a) == moisture_key(b)


def same_load(a: float, b: float) -> bool:
    """Whether two normal loads are one (their canonical keys are equal)."""
    return load_key(a) == load_key(b)


def _at(labels: Sequence[str] | None, i: int) -> str:
    return f" ({labels[i]})" if labels is not None else ""


def near_duplicate(kind: str, a: float, la: str, b: float, lb: str) -> str:
    """The phrase naming two values of one moisture (``kind='moisture_pct'``) or one load that share a key."""
    if a == b:
        return f"{kind} {_fmt(a)} twice ({la} and {lb})"
    decimals = MOISTURE_DECIMALS if kind == "moisture_pct" else LOAD_DECIMALS
    return f"{kind} {_fmt(a)} ({la}) and {_fmt(b)} ({lb}), which are one value to {decimals} decimals"


# --------------------------------------------------------------------------- CSV files


@dataclass(frozen=True)
class CsvTable:
    """A CSV file as read: the header, its line number, and (line number, row by column) pairs."""

    header: list[str]
    header_line: int
    rows: list[tuple[int, dict[str, str | None]]]


def _read_csv(path: Path, required: Sequence[str], where: str) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    table = read_table(path, required, where)
    return table.header, table.rows


def read_table(
    path: Path,
    required: Sequence[str],
    where: str,
    missing: Callable[[list[str]], list[str]] | None = None,
) -> CsvTable:
    """A CSV file's header and (line number, row) pairs, columns checked.

    Leading blank lines are skipped; the delimiter is ``;`` (or a tab) where
    the header holds the required columns when split at semicolons (or tabs;
    then decimal commas are turned into points), else ``,``.

    Args:
        required: the columns the file must hold, as named in messages.
        missing: which of them a header lacks (default: the names of
            ``required`` absent from it); a reader whose columns carry their
            unit in the header (:mod:`calib.lab_curves`) passes its own.
    """
    if missing is None:
        missing = lambda header: [c for c in required if c not in header]
    if is_dir(path):
        raise StudyError(f"{where}: {path} is a folder; give the CSV file inside it")
    if not is_file(path):
        raise StudyError(f"{where}: CSV file {path} not found")
    lines = read_text(path, "CSV file", where).splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip()), len(lines))
    head = lines[start] if start < len(lines) else ""
    delimiter = ","
    for other in (";", "\t"):
        if other in head and not missing([h.strip() for h in head.split(other)]):
            delimiter = other
            break
    try:
        reader = csv.reader(lines[start:], delimiter=delimiter)
        records = [(start + reader.line_num, cells) for cells in reader]
    except csv.Error as exc:
        raise StudyError(f"{where}: cannot read CSV file {path}: {exc}") from exc
    header = [h.strip() for h in records[0][1]] if records else []
    seen: dict[str, int] = {}
    for i, name in enumerate(header):
        if name and name in seen:
            raise StudyError(
                f"{where}: CSV file {path} has column {name} twice (columns {seen[name] + 1} and {i + 1}); keep one"
            )
        seen[name] = i
    lacking = missing(header)
    if lacking:
        hint = "; columns are separated by ',' (or all by ';', or all by tabs)" if ";" in head or "\t" in head else ""
        raise StudyError(
            f"{where}: CSV file {path} lacks column(s) {', '.join(lacking)} (header, line {start + 1}); "
            f"expected columns {', '.join(required)}, found {', '.join(h for h in header if h) or 'none'}{hint}"
        )
    rows: list[tuple[int, dict[str, str]]] = []
    for offset, cells in records[1:]:
        if not any(c.strip() for c in cells):
            continue
        if len(cells) > len(header):
            raise StudyError(
                f"{where}: CSV file {path} line {offset} has {len(cells)} values but the header has {len(header)} "
                f"columns; decimal commas need ';' or tabs between columns"
            )
        if delimiter != ",":
            cells = [c.replace(",", ".") if _DECIMAL_COMMA.match(c) else c for c in cells]
        rows.append((offset, {h: (cells[i] if i < len(cells) else None) for i, h in enumerate(header)}))
    if not rows:
        raise StudyError(f"{where}: CSV file {path} has a header but no data rows")
    return CsvTable(header, start + 1, rows)


#: (key in the returned row, CSV column, parse_number checks) of each file
_MATERIALS_READ = (
    ("moisture_pct", "moisture_pct", {"nonnegative": True}),
    ("particle_density_kg_m3", "particle_density_kg_m3", {"positive": True}),
    ("particle_friction_angle_deg", "particle_friction_angle_deg", {"nonnegative": True}),
    ("timestep_us", "timestep_us", {"positive": True, "allow_none": True}),
)
_SHEAR_READ = (
    ("moisture_pct", "moisture_pct", {"nonnegative": True}),
    ("normal_stress_kpa", "normal_stress_kpa", {"positive": True}),
    ("tau_kpa", "tau_measured_kpa", {"positive": True}),
)


def _read_rows(path: str | Path, where: str | None, required: Sequence[str], spec) -> list[tuple[int, dict]]:
    path = Path(path)
    where = where or str(path)
    _, rows = _read_csv(path, required, where)
    return [
        (line, {key: parse_number(row.get(col), f"{where} line {line}: {col}", **kw) for key, col, kw in spec})
        for line, row in rows
    ]


def read_materials(path: str | Path, where: str | None = None) -> list[tuple[int, dict[str, float | None]]]:
    """``(line number, row)`` of each row of a materials CSV; see :func:`load_materials_csv`."""
    return _read_rows(path, where, MATERIALS_COLUMNS, _MATERIALS_READ)


def load_materials_csv(path: str | Path, where: str | None = None) -> list[dict[str, float | None]]:
    """Rows of a materials CSV as dicts with the inline-schema keys.

    Returns:
        ``[{moisture_pct, particle_density_kg_m3, particle_friction_angle_deg, timestep_us}]``
        in file order (``timestep_us`` None when absent or blank).
    Raises:
        StudyError: missing file or column, a value that is not a positive number.
    """
    return [row for _, row in read_materials(path, where)]


def read_shear_strength(path: str | Path, where: str | None = None) -> list[tuple[int, dict[str, float]]]:
    """``(line number, row)`` of each row of a shear-strength CSV; see :func:`load_shear_strength_csv`."""
    return _read_rows(path, where, SHEAR_COLUMNS, _SHEAR_READ)


def load_shear_strength_csv(path: str | Path, where: str | None = None) -> list[dict[str, float]]:
    """Rows of a shear-strength CSV: ``[{moisture_pct, normal_stress_kpa, tau_kpa}]`` in file order.

    Raises:
        StudyError: missing file or column, a load or tau that is not > 0.
    """
    return [row for _, row in read_shear_strength(path, where)]


#: one moisture's rows: (moisture, [(sigma, tau)], [label of each row])
Group = tuple[float, list[tuple[float, float]], list[str]]


def group_rows(rows: Sequence[Mapping[str, float]], where: str, labels: Sequence[str] | None = None) -> list[Group]:
    """Shear-strength rows grouped by moisture key, file order, with each row's label.

    Raises:
        StudyError: two rows give moistures that differ but share a key
            (18.7 and 18.7004): one of them is a typo, and merging them would
            calibrate one moisture against the other's data.
    """
    labels = list(labels) if labels is not None else [f"row {i + 1}" for i in range(len(rows))]
    groups: list[Group] = []
    first: dict[float, str] = {}
    for r, label in zip(rows, labels):
        m = r["moisture_pct"]
        for g_m, pts, lbls in groups:
            if same_moisture(g_m, m):
                if g_m != m:
                    raise StudyError(
                        f"{where} gives {near_duplicate('moisture_pct', g_m, first[moisture_key(g_m)], m, label)}; "
                        f"write one moisture content the same way on every row"
                    )
                pts.append((r["normal_stress_kpa"], r["tau_kpa"]))
                lbls.append(label)
                break
        else:
            groups.append((m, [(r["normal_stress_kpa"], r["tau_kpa"])], [label]))
            first[moisture_key(m)] = label
    return groups


def group_points(
    rows: Iterable[Mapping[str, float]], where: str
) -> list[tuple[float, list[tuple[float, float]]]]:
    """Shear-strength rows grouped by moisture: ``[(moisture, [(sigma, tau), ...])]``, file order."""
    return [(m, pts) for m, pts, _ in group_rows(list(rows), where)]


def make_points(
    pairs: Iterable[tuple[float, float]], where: str, labels: Sequence[str] | None = None
) -> tuple[LabPoint, ...]:
    """LabPoints sorted by normal stress; two points at one load (one load key) are an error.

    Args:
        pairs: ``(normal_stress_kpa, tau_kpa)`` in input order.
        where: the file and field, for messages.
        labels: where each pair comes from (``"[2]"``, ``"line 7"``), for messages.
    """
    items = [(LabPoint(float(s), float(t)), i) for i, (s, t) in enumerate(pairs)]
    if not items:
        raise StudyError(f"{where} must hold at least one measured point, got none")
    items.sort(key=lambda item: (load_key(item[0].normal_stress_kpa), item[0].normal_stress_kpa))
    for (a, i), (b, j) in zip(items, items[1:]):
        if same_load(a.normal_stress_kpa, b.normal_stress_kpa):
            la = labels[i] if labels is not None else f"point {i + 1}"
            lb = labels[j] if labels is not None else f"point {j + 1}"
            if j < i:
                (a, la), (b, lb) = (b, lb), (a, la)
            x, y = a.normal_stress_kpa, b.normal_stress_kpa
            same = "" if x == y else f", which are one load to {LOAD_DECIMALS} decimals"
            raise StudyError(
                f"{where} has two points at normal_stress_kpa {_fmt(x)} ({la}) and {_fmt(y)} ({lb}){same}; "
                f"give one (averaged) peak stress per load"
            )
    return tuple(p for p, _ in items)


#: the failure envelope (Eq. 1) is a line through the (sigma, tau_max) points: two loads at least
MIN_LOADS = 2


def envelope_problem(points: Sequence[LabPoint]) -> str | None:
    """Why ``points`` cannot give a failure envelope (fewer than MIN_LOADS distinct loads), or None."""
    if len(points) >= MIN_LOADS:
        return None
    loads = ", ".join(f"{_fmt(p.normal_stress_kpa)} kPa" for p in points) or "none"
    return (
        f"has {len(points)} normal load ({loads}); the failure envelope (Eq. 1) is fitted through at least "
        f"{MIN_LOADS} distinct normal loads per moisture content"
    )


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
