"""Measured shear curves (``lab.curves``): CSV -> checked curves -> tau_max (Eq. 2) and shape features.

A curve file holds one or more shear tests, one row per sample::

    moisture_pct,normal_stress_kpa,shear_displacement_mm,shear_force_n[,vertical_displacement_mm]

* ``shear_displacement`` in ``mm`` or ``m``; the shear of the lower box;
* ``shear_force`` in ``N`` or ``kN``, or instead ``shear_stress`` in ``kPa``
  or ``Pa`` (one of the two, not both); a force is turned into a stress with
  the shear cross-section of the study's box, A = length x width (Eq. 2);
* ``vertical_displacement`` (optional) in ``mm`` or ``m``: the rise of the
  lid, positive upwards (dilation), negative when the sample compacts;
* ``moisture_pct`` and ``normal_stress`` (``kPa`` or ``Pa``) name the test;
  either may be left out of a file when the study entry gives it for the
  whole file;
* ``replicate`` (optional, no unit; ``repeat`` is read the same): a label
  of the repeated test (``1``, ``2``, ``A``) where a lab sheared several
  samples at one moisture and load. Each repeat is a curve of its own; the
  test's tau_max is the mean of its repeats' peaks (Eq. 2 on each), and a
  diagnosis describes the shape of each repeat, not of a mean curve (the
  shape of a mean curve is not the mean of the shapes: averaging curves
  whose peaks lie at different displacements flattens the peak). A file of
  one repeat may leave the column out where the study entry gives
  ``replicate``.

The unit is part of the header, either as a suffix (``shear_force_kn``) or in
brackets (``shear force [kN]``, ``normal stress (Pa)``); case, spaces and
hyphens do not matter. Other columns (time, say) are ignored. The CSV dialects
of :mod:`calib.lab` apply: a BOM, blank lines before the header, semicolons
between columns with decimal commas.

Rows are grouped into tests by the canonical keys of moisture and load
(:mod:`calib.shear.keys`) and the repeat's label; within a test the rows are
in shear order. Each
test must hold at least :data:`MIN_POINTS` samples, its displacement must
never go backwards, and its values must be plausible for the box and the
load, which catches a unit off by 1000 under the header (metres written under
``mm``, kN under ``N``). Every problem is one :class:`~calib.errors.StudyError`
line naming the file, the row (line) and the column.

The shape features (:func:`curve_shape`) are pure functions of sampled
arrays, so that a measured curve and a simulated one
(:class:`~calib.shear.ShearResult`) are described the same way.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from calib.errors import StudyError
from calib.lab import (
    LabPoint,
    _fmt,
    near_duplicate,
    parse_number,
    read_table,
    same_load,
    same_moisture,
    tau_max_from_curve,
)
from calib.shear.keys import load_key, moisture_key
from calib.shear.model import BoxGeometry

#: a curve needs this many samples at least
MIN_POINTS = 10
#: where the table gives tau_max too, the curve's Eq. 2 value may differ from it by this much (relative)
TAU_TOLERANCE = 0.01
#: the shear displacement spans at least this share of the box length (else: metres under "mm"?)
MIN_SPAN_OF_BOX = 0.01
#: tau_max / sigma outside [LOW, HIGH] is a unit off by 1000, not a granular material
STRESS_RATIO_LOW = 0.01
STRESS_RATIO_HIGH = 100.0

#: header cells (lower case, spaces and hyphens as "_") that name the repeat of a test
REPLICATE_HEADERS = ("replicate", "repeat")

#: quantity -> {unit in a header (lower case): factor to the unit used here}
UNITS: dict[str, dict[str, float]] = {
    "moisture": {"pct": 1.0},
    "normal_stress": {"kpa": 1.0, "pa": 1e-3},
    "shear_displacement": {"mm": 1.0, "m": 1e3},
    "shear_force": {"n": 1.0, "kn": 1e3},
    "shear_stress": {"kpa": 1.0, "pa": 1e-3},
    "vertical_displacement": {"mm": 1.0, "m": 1e3},
}
#: the unit each quantity is kept in, as written in messages
BASE_UNIT = {"moisture": "pct", "normal_stress": "kPa", "shear_displacement": "mm", "shear_force": "N",
             "shear_stress": "kPa", "vertical_displacement": "mm"}  # fmt: skip
#: how a unit is written in messages
_SHOWN = {"pct": "%", "kpa": "kPa", "pa": "Pa", "mm": "mm", "m": "m", "n": "N", "kn": "kN"}
#: the unit 1000 times larger / smaller than a header's, for the "off by 1000" hint
_LARGER = {"mm": "m", "n": "kN", "pa": "kPa", "kpa": "MPa"}
_SMALLER = {"m": "mm", "kn": "N", "kpa": "Pa", "n": "mN"}

_BRACKETED = re.compile(r"^(?P<q>.+?)\s*[\[(]\s*(?P<u>[^\])]*?)\s*[\])]$")


@dataclass(frozen=True)
class Column:
    """A curve column found in a header: its quantity, its header text and its unit."""

    quantity: str
    name: str  # as written in the header
    unit: str | None  # lower case, '%' as 'pct'; None: no unit given

    def factor(self) -> float:
        return UNITS[self.quantity][self.unit]  # type: ignore[index]


def _underscored(text: str) -> str:
    """A header's words joined by "_" (spaces and hyphens, runs of them too), for matching column names."""
    return re.sub(r"[\s\-]+", "_", text.strip())


def parse_header(name: str) -> Column | None:
    """The curve column a header cell names (``shear_force_kn``, ``Shear force [kN]``), or None for another column."""
    text = name.strip().lower()
    m = _BRACKETED.match(text)
    q, unit = (m.group("q"), m.group("u")) if m else (text, None)
    q = _underscored(q)
    if unit is not None:
        return Column(q, name, unit.replace("%", "pct").strip()) if q in UNITS else None
    for quantity in UNITS:
        if q == quantity:
            return Column(quantity, name, None)
        if q.startswith(quantity + "_"):
            return Column(quantity, name, q[len(quantity) + 1 :].replace("%", "pct"))
    return None


def describe_test(moisture_pct: float, normal_stress_kpa: float, replicate: str | None = None) -> str:
    """A test as messages name it: ``moisture_pct 18.7, normal_stress_kpa 11.96[, replicate 2]``."""
    rep = "" if replicate is None else f", replicate {replicate}"
    return f"moisture_pct {_fmt(moisture_pct)}, normal_stress_kpa {_fmt(normal_stress_kpa)}{rep}"


def _g(x: float) -> str:
    """A measured value in a message: six significant digits (what a lab file holds, without float noise)."""
    return f"{x:.6g}"


def _spelled(quantity: str) -> str:
    """The header forms of a quantity, for messages: ``shear_force_n (or _kn)``."""
    units = list(UNITS[quantity])
    rest = "".join(f" or _{u}" for u in units[1:])
    return f"{quantity}_{units[0]}" + (f" (or {rest[4:]})" if rest else "")


# --------------------------------------------------------------------------- the curve


@dataclass(frozen=True, eq=False)
class LabCurve:
    """One measured shear test: shear stress (and lid rise) against shear displacement.

    Arrays are in mm and kPa, read-only, in shear order. ``source`` names the
    file and its lines (``lab.curves[0] (a.csv) lines 2-41``), for messages.
    """

    moisture_pct: float
    normal_stress_kpa: float
    displacement_mm: np.ndarray
    shear_stress_kpa: np.ndarray
    vertical_mm: np.ndarray | None  # lid rise, + up; None when the file has no such column
    tau_max_kpa: float  # Eq. 2: F_max / A, or the peak of a given stress
    source: str
    replicate: str | None = None  # the repeat's label (a ``replicate`` column); None: the test's only curve

    @property
    def key(self) -> tuple[float, float]:
        """``(moisture_key, load_key)`` of this test (shared by its repeats)."""
        return moisture_key(self.moisture_pct), load_key(self.normal_stress_kpa)

    @property
    def name(self) -> str:
        """The test as messages name it (:func:`describe_test`)."""
        return describe_test(self.moisture_pct, self.normal_stress_kpa, self.replicate)

    def shape(self) -> CurveShape:
        return curve_shape(self.displacement_mm, self.shear_stress_kpa, self.vertical_mm)


# --------------------------------------------------------------------------- shape features


@dataclass(frozen=True)
class CurveShape:
    """The shape of a shear curve beyond its peak value (see the functions of the same names)."""

    displacement_at_peak_mm: float
    post_peak_drop: float  # fraction of tau_max
    initial_stiffness_kpa_per_mm: float
    dilation_mm: float | None  # None without a lid-rise curve


def _arrays(h: Sequence[float] | np.ndarray, tau: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.asarray(h, dtype=float)
    tau = np.asarray(tau, dtype=float)
    if h.ndim != 1 or h.shape != tau.shape or h.size < 2:
        raise ValueError(f"a curve needs two 1-D arrays of one length >= 2, got {h.shape} and {tau.shape}")
    if not (np.isfinite(h).all() and np.isfinite(tau).all()):
        raise ValueError("the curve holds non-finite values")
    if np.any(np.diff(h) < 0):
        raise ValueError("the displacement goes backwards")
    return h, tau


def peak_index(tau: Sequence[float] | np.ndarray) -> int:
    """Index of the peak shear stress: the first sample of the maximum (as Eq. 2 and ShearResult.peak take it)."""
    return int(np.argmax(np.asarray(tau, dtype=float)))


def displacement_at_peak_mm(h: Sequence[float] | np.ndarray, tau: Sequence[float] | np.ndarray) -> float:
    """Shear displacement at the peak shear stress [mm]."""
    h, tau = _arrays(h, tau)
    return float(h[peak_index(tau)])


def post_peak_drop(h: Sequence[float] | np.ndarray, tau: Sequence[float] | np.ndarray, tail: float = 0.1) -> float:
    """How far the stress falls after the peak, as a fraction of tau_max: 1 - tau_residual / tau_max.

    tau_residual is the displacement-weighted mean (trapezoids, linear between
    samples) of the stress over the last ``tail`` share of the displacement
    range, cut to the part after the peak. A curve still rising at its end,
    or flat after its peak, has a drop of 0; a brittle one close to 1.
    """
    if not 0 < tail <= 1:
        raise ValueError(f"tail must be in (0, 1], got {tail}")
    h, tau = _arrays(h, tau)
    i = peak_index(tau)
    top = tau[i]
    if not top > 0:
        raise ValueError("the curve has no positive peak")
    lo = max(h[i], h[-1] - tail * (h[-1] - h[0]))
    if not h[-1] > lo:
        return 0.0
    inside = h > lo
    x = np.concatenate([[lo], h[inside]])
    y = np.concatenate([[np.interp(lo, h, tau)], tau[inside]])
    residual = float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2 / (x[-1] - x[0]))
    return float(1.0 - residual / top)


def initial_stiffness_kpa_per_mm(
    h: Sequence[float] | np.ndarray, tau: Sequence[float] | np.ndarray, level: float = 0.5
) -> float:
    """Secant stiffness of the rise to the peak [kPa/mm], from the first sample to ``level`` of the rise.

    The stress rises from tau_0 (the first sample) to tau_max; the secant runs
    to the first displacement where it reaches tau_0 + level (tau_max - tau_0),
    found by linear interpolation between samples. On a straight first branch
    that holds the level it is that branch's slope.
    """
    if not 0 < level <= 1:
        raise ValueError(f"level must be in (0, 1], got {level}")
    h, tau = _arrays(h, tau)
    i = peak_index(tau)
    target = tau[0] + level * (tau[i] - tau[0])
    if not tau[i] > tau[0]:
        raise ValueError("the stress never rises above its first sample")
    j = int(np.argmax(tau[: i + 1] >= target))  # first sample at or above the target (j >= 1)
    t0, t1 = tau[j - 1], tau[j]
    x = h[j - 1] + (target - t0) / (t1 - t0) * (h[j] - h[j - 1])
    if not x > h[0]:
        raise ValueError("the stress reaches the level at the first displacement (no rise to measure)")
    return float((target - tau[0]) / (x - h[0]))


def dilation_mm(
    h: Sequence[float] | np.ndarray, tau: Sequence[float] | np.ndarray, vertical_mm: Sequence[float] | np.ndarray
) -> float:
    """Rise of the lid from the first sample to the peak shear stress [mm]; negative: the sample compacted."""
    h, tau = _arrays(h, tau)
    v = np.asarray(vertical_mm, dtype=float)
    if v.shape != h.shape or not np.isfinite(v).all():
        raise ValueError(f"vertical_mm must be finite and of the curve's length {h.size}, got shape {v.shape}")
    return float(v[peak_index(tau)] - v[0])


def curve_shape(
    h: Sequence[float] | np.ndarray,
    tau: Sequence[float] | np.ndarray,
    vertical_mm: Sequence[float] | np.ndarray | None = None,
) -> CurveShape:
    """The four shape features of a curve; dilation None without a lid-rise curve."""
    return CurveShape(
        displacement_at_peak_mm=displacement_at_peak_mm(h, tau),
        post_peak_drop=post_peak_drop(h, tau),
        initial_stiffness_kpa_per_mm=initial_stiffness_kpa_per_mm(h, tau),
        dilation_mm=None if vertical_mm is None else dilation_mm(h, tau, vertical_mm),
    )


# --------------------------------------------------------------------------- reading


def _columns(header: list[str], at: str) -> dict[str, Column]:
    """The curve columns of a header by quantity; a unit that is missing or unknown is an error."""
    found: dict[str, Column] = {}
    for name in header:
        col = parse_header(name)
        if col is None:
            continue
        units = UNITS[col.quantity]
        if col.unit is None:
            raise StudyError(f"{at}: column '{name}' has no unit; write it in the header: {_spelled(col.quantity)}")
        if col.unit not in units:
            shown = " or ".join(_SHOWN[u] for u in units)
            raise StudyError(f"{at}: column '{name}' gives {col.quantity} in '{col.unit}'; give it in {shown}")
        if col.quantity in found:
            raise StudyError(
                f"{at}: columns '{found[col.quantity].name}' and '{name}' both give {col.quantity}; keep one"
            )
        found[col.quantity] = col
    if "shear_force" in found and "shear_stress" in found:
        raise StudyError(
            f"{at}: columns '{found['shear_force'].name}' and '{found['shear_stress'].name}' give both shear force "
            f"and shear stress; keep one (a force is divided by the box area, Eq. 2)"
        )
    return found


def _needed(moisture_given: bool, load_given: bool) -> list[str]:
    need = []
    if not moisture_given:
        need.append("moisture")
    if not load_given:
        need.append("normal_stress")
    return need + ["shear_displacement"]


def _describe(quantity: str) -> str:
    if quantity == "shear":
        return f"{_spelled('shear_force')} or {_spelled('shear_stress')}"
    return _spelled(quantity)


def _lacking(need: list[str]):
    def lacking(header: list[str]) -> list[str]:
        have = {c.quantity for c in (parse_header(h) for h in header) if c is not None}
        out = [_describe(q) for q in need if q not in have]
        if not have & {"shear_force", "shear_stress"}:
            out.append(_describe("shear"))
        return out

    return lacking


def _off_by_1000(col: Column, too_small: bool) -> str:
    other = (_LARGER if too_small else _SMALLER).get(col.unit or "")
    if other is None:
        return "a unit off by 1000?"
    return f"a unit off by 1000 (values in {other} under a '{_SHOWN[col.unit]}' header?)"  # type: ignore[index]


def read_curves(
    path: str | Path,
    where: str,
    box: BoxGeometry,
    moisture_pct: float | None = None,
    normal_stress_kpa: float | None = None,
    source: str | None = None,
    replicate: str | None = None,
) -> list[LabCurve]:
    """The shear tests of one curve file, in order of first appearance, each checked.

    Args:
        path: the CSV file.
        where: the file as messages name it (``study.yaml: lab.curves[0] (a.csv)``).
        box: the study's shear box: its area turns forces into stresses (Eq. 2),
            its length and height bound plausible displacements.
        moisture_pct, normal_stress_kpa: given by the study for the whole file;
            where the file has the column too, every row must agree.
        source: the file as the curves name it (:attr:`LabCurve.source`,
            without the study file's label); default ``where``.
        replicate: the repeat's label for the whole file; where the file
            has a ``replicate`` column too, every row must agree.
    Raises:
        StudyError: one line naming the file, the line and the column.
    """
    path = Path(path)
    need = _needed(moisture_pct is not None, normal_stress_kpa is not None)
    required = [_describe(q) for q in need] + [_describe("shear")]
    table = read_table(path, required, where, missing=_lacking(need))
    cols = _columns(table.header, f"{where} line {table.header_line}")
    shear = cols.get("shear_force") or cols["shear_stress"]
    given = {"moisture": moisture_pct, "normal_stress": normal_stress_kpa}
    checks = {"moisture": {"nonnegative": True}, "normal_stress": {"positive": True}}

    rep_col = _replicate_column(table.header, f"{where} line {table.header_line}")

    tests: dict[tuple[float, float, str | None], dict] = {}
    for line, row in table.rows:
        label = replicate
        if rep_col is not None:
            cell = str(row.get(rep_col) or "").strip()
            if not cell:
                raise StudyError(f"{where} line {line}: {rep_col} is empty; give every row the label of its repeat")
            if replicate is not None and cell != replicate:
                raise StudyError(
                    f"{where} line {line}: {rep_col} is {cell!r} but the study gives replicate {replicate!r} for this "
                    f"file; make them agree or leave the column out"
                )
            label = cell
        values: dict[str, float] = {}
        for q, col in cols.items():
            x = parse_number(row.get(col.name), f"{where} line {line}: {col.name}", **checks.get(q, {}))
            values[q] = x * col.factor()  # type: ignore[operator]
        for q, g in given.items():
            if g is None:
                continue
            if q in values and values[q] != g:
                what = "moisture_pct" if q == "moisture" else "normal_stress_kpa"
                raise StudyError(
                    f"{where} line {line}: {cols[q].name} is {_fmt(values[q])} {BASE_UNIT[q]} but the study gives "
                    f"{what} {_fmt(g)} for this file; make them agree or leave the column out"
                )
            values[q] = g
        m, s = values["moisture"], values["normal_stress"]
        key = (moisture_key(m), load_key(s), label)
        test = tests.get(key)
        if test is None:
            tests[key] = {"m": m, "s": s, "rep": label, "lines": [line], "rows": [values]}
            continue
        for q, first, same in (("moisture", test["m"], same_moisture), ("normal_stress", test["s"], same_load)):
            if values[q] != first:
                kind = "moisture_pct" if q == "moisture" else "normal_stress_kpa"
                pair = near_duplicate(kind, first, f"line {test['lines'][0]}", values[q], f"line {line}")
                raise StudyError(
                    f"{where} line {line}: column {cols[q].name} gives {pair}; write one test's value the same way on every row"
                )
        test["lines"].append(line)
        test["rows"].append(values)
    return [_curve(t, cols, shear, where, source or where, box) for t in tests.values()]


def _replicate_column(header: list[str], at: str) -> str | None:
    """The header cell naming the repeat of a test (``replicate``, ``Repeat``), or None."""
    found = [h for h in header if _underscored(h.lower()) in REPLICATE_HEADERS]
    if len(found) > 1:
        raise StudyError(f"{at}: columns '{found[0]}' and '{found[1]}' both name the repeat of a test; keep one")
    return found[0] if found else None


def _curve(test: dict, cols: dict[str, Column], shear: Column, where: str, source: str, box: BoxGeometry) -> LabCurve:
    m, s, lines, rows = test["m"], test["s"], test["lines"], test["rows"]
    disp = cols["shear_displacement"]
    name = describe_test(m, s, test["rep"])
    span_lines = f"lines {lines[0]}-{lines[-1]}" if len(lines) > 1 else f"line {lines[0]}"
    if len(rows) < MIN_POINTS:
        raise StudyError(
            f"{where} {span_lines}: {disp.name}: the test at {name} has {len(rows)} sample(s); "
            f"a curve needs at least {MIN_POINTS}"
        )
    h = np.array([r["shear_displacement"] for r in rows])
    for k in range(1, len(h)):
        if h[k] < h[k - 1]:
            raise StudyError(
                f"{where} line {lines[k]}: {disp.name} goes backwards ({_g(h[k] / disp.factor())} after "
                f"{_g(h[k - 1] / disp.factor())} on line {lines[k - 1]}) in the test at {name}; rows of a test are "
                f"in shear order, one test per moisture and load"
                + ("" if test["rep"] is not None else " (repeated tests: label each in a replicate column)")
            )
    span = float(h[-1] - h[0])
    k_end = lines[-1]
    if span > box.length_mm:
        raise StudyError(
            f"{where} line {k_end}: {disp.name} spans {_g(span)} mm, more than the box is long "
            f"({_fmt(box.length_mm)} mm): {_off_by_1000(disp, too_small=False)}"
        )
    if span < MIN_SPAN_OF_BOX * box.length_mm:
        raise StudyError(
            f"{where} line {k_end}: {disp.name} spans only {_g(span)} mm, under {MIN_SPAN_OF_BOX:.0%} of the box "
            f"length ({_fmt(box.length_mm)} mm): {_off_by_1000(disp, too_small=True)}"
        )
    raw = np.array([r[shear.quantity] for r in rows])
    area = box.area_mm2
    if shear.quantity == "shear_force":
        tau_max, _ = tau_max_from_curve(h, raw, area)
        stress = raw / area * 1000.0  # N / mm^2 = 1000 kPa
    else:
        stress = raw
        tau_max = float(np.max(raw))
    i = int(np.argmax(stress))
    if not tau_max > 0:
        raise StudyError(f"{where} {span_lines}: {shear.name} never rises above 0 in the test at {name}")
    ratio = tau_max / s
    if not STRESS_RATIO_LOW <= ratio <= STRESS_RATIO_HIGH:
        if shear.quantity == "shear_force":
            normal_n = s * area / 1000.0
            what = (f"the peak shear force {_g(raw[i] / shear.factor())} {_SHOWN[shear.unit]} is "  # type: ignore[index]
                    f"{ratio:.3g} times the normal force ({_fmt(s)} kPa x {_fmt(area)} mm^2 = {normal_n:.4g} N)")
        else:
            what = (f"the peak shear stress {_g(raw[i] / shear.factor())} {_SHOWN[shear.unit]} is "  # type: ignore[index]
                    f"{ratio:.3g} times the normal stress {_fmt(s)} kPa")
        raise StudyError(
            f"{where} line {lines[i]}: {shear.name}: {what}, outside {_fmt(STRESS_RATIO_LOW)}-{_fmt(STRESS_RATIO_HIGH)} "
            f"for a granular material: {_off_by_1000(shear, too_small=ratio < STRESS_RATIO_LOW)}"
        )
    vertical = None
    if "vertical_displacement" in cols:
        vcol = cols["vertical_displacement"]
        vertical = np.array([r["vertical_displacement"] for r in rows])
        v_span = float(vertical.max() - vertical.min())
        if v_span > box.height_mm:
            k = int(np.argmax(np.abs(vertical - vertical[0])))
            raise StudyError(
                f"{where} line {lines[k]}: {vcol.name} spans {_g(v_span)} mm, more than the box is high "
                f"({_fmt(box.height_mm)} mm): {_off_by_1000(vcol, too_small=False)}"
            )
        vertical.setflags(write=False)
    h.setflags(write=False)
    stress.setflags(write=False)
    return LabCurve(
        moisture_pct=m,
        normal_stress_kpa=s,
        displacement_mm=h,
        shear_stress_kpa=stress,
        vertical_mm=vertical,
        tau_max_kpa=float(tau_max),
        source=f"{source} {span_lines}",
        replicate=test["rep"],
    )


# --------------------------------------------------------------------------- curves and the strength table


def attach_curves(
    points: Sequence[LabPoint],
    labels: Sequence[str],
    curves: Sequence[LabCurve],
    label: str,
) -> tuple[tuple[LabPoint, ...], list[str]]:
    """The points of one moisture content with their curves attached, and where each point comes from.

    The curves at the load of a table point (one, or its repeats) lend it
    their curves; the table's tau_max stays (the mean of the curves' Eq. 2
    values must lie within :data:`TAU_TOLERANCE` of it). Curves at a load the
    table lacks add a point whose tau_max is the mean of the curves' (Eq. 2);
    its label is the curves' source.

    Args:
        points, labels: the table's points and where each comes from
            (``lab.shear_strength (s.csv) line 4``).
        curves: the curves of this moisture content.
        label: the study file's label that every message starts with.
    Raises:
        StudyError: two curves of one test (an unlabelled repeat, or a label
            given twice), a load written two ways, or tau_max from the table
            and the curves more than 1 % apart.
    """
    out = list(points)
    out_labels = list(labels)
    by_load: dict[float, list[LabCurve]] = {}
    for c in curves:
        group = by_load.setdefault(load_key(c.normal_stress_kpa), [])
        for other in group:
            if c.replicate is None or other.replicate is None:
                raise StudyError(
                    f"{label}: {c.source}: the test at {c.name} has a curve in {other.source} already; give one curve "
                    f"per test, or label repeated tests (a replicate column, or replicate: in the lab.curves entry)"
                )
            if c.replicate == other.replicate:
                raise StudyError(
                    f"{label}: {c.source}: the test at {c.name} has a curve in {other.source} already; give each "
                    f"repeat its own replicate label"
                )
            if c.normal_stress_kpa != other.normal_stress_kpa:
                pair = near_duplicate("normal_stress_kpa", other.normal_stress_kpa, other.source, c.normal_stress_kpa,
                                      c.source)
                raise StudyError(f"{label}: {c.source} gives {pair}; write the load the same way in every curve")
        group.append(c)
    for group in by_load.values():
        c = group[0]
        tau = float(np.mean([k.tau_max_kpa for k in group]))
        source = ", ".join(k.source for k in group)
        j = next((n for n, p in enumerate(out) if same_load(p.normal_stress_kpa, c.normal_stress_kpa)), None)
        if j is None:
            out.append(LabPoint(c.normal_stress_kpa, tau, curves=tuple(group)))
            out_labels.append(source)
            continue
        p = out[j]
        if p.normal_stress_kpa != c.normal_stress_kpa:
            pair = near_duplicate("normal_stress_kpa", p.normal_stress_kpa, out_labels[j], c.normal_stress_kpa, c.source)
            raise StudyError(f"{label}: {c.source} gives {pair}; write the load the same way in the table and the curve")
        gap = abs(tau - p.tau_kpa) / p.tau_kpa
        if gap > TAU_TOLERANCE:
            test = describe_test(c.moisture_pct, c.normal_stress_kpa)
            whence = (f"from its curve ({c.source}, Eq. 2)" if len(group) == 1 else
                      f"as the mean of its {len(group)} repeats' peaks ({source}, Eq. 2)")
            raise StudyError(
                f"{label}: {out_labels[j]}: the test at {test} has tau_max {_fmt(p.tau_kpa)} kPa in the table but "
                f"{tau:.4g} kPa {whence}, {gap:.1%} apart (more than "
                f"{TAU_TOLERANCE:.0%}); correct one, or leave the table's value out to take the curve's"
            )
        out[j] = LabPoint(p.normal_stress_kpa, p.tau_kpa, curves=tuple(group))
    order = sorted(range(len(out)), key=lambda n: (load_key(out[n].normal_stress_kpa), out[n].normal_stress_kpa))
    return tuple(out[n] for n in order), [out_labels[n] for n in order]


def curves_by_key(cases) -> dict[tuple[float, float], tuple[LabCurve, ...]]:
    """The measured curves of ``cases`` (MoistureCase) by ``(moisture_key, load_key)``: one per repeat."""
    return {
        (moisture_key(c.moisture_pct), load_key(p.normal_stress_kpa)): p.curves
        for c in cases
        for p in c.points
        if p.curves
    }
