"""The ``lab`` section of a study: inline moistures or the CSV files, the measured curves, then the subset.

Reading the CSV files and turning rows into points is :mod:`calib.lab`'s
job (:mod:`calib.lab_curves` for the curves); this module maps the YAML
structure onto it, names every problem by its field path or file line, and
returns where each moisture content came from so that later checks
(:mod:`calib.study.physics`) can name it too.

``lab.curves`` (optional) is one curve CSV or a list of them; an item is a
path, or ``{file, moisture_pct, normal_stress_kpa, replicate}`` where the
study gives the test's moisture, load and repeat label for the whole file.
A curve (or the curves of a test's repeats) lends its test's point the
curves; a test the table lacks becomes a point with tau_max from its curve
(Eq. 2; with repeats, the mean of their peaks). With curves, ``lab.shear_strength`` and an inline moisture's
``points`` may be left out.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from calib.errors import StudyError
from calib.lab import (
    LabPoint,
    MoistureCase,
    envelope_problem,
    group_rows,
    make_points,
    near_duplicate,
    read_materials,
    read_shear_strength,
    same_moisture,
)
from calib.lab_curves import LabCurve, attach_curves, read_curves
from calib.shear import BoxGeometry, load_key, moisture_key
from calib.study.toolkit import Ctx, Field, listing, mapping, num, read_fields, string

LAB_KEYS = ("materials", "shear_strength", "moisture_pct", "moistures", "curves")
#: a frictionless heap never comes to rest in the paper's gravity deposition (step 2):
#: the particle friction angle must be above this [deg]
MIN_FRICTION_DEG = 0.0
MOISTURE_FIELDS = (
    Field("moisture_pct", "number", "moisture content [%] (wet basis), below 100", required=True, nonnegative=True,
          below=100.0, why="a moisture content in %"),
    Field("particle_density_kg_m3", "number", "particle density at this moisture [kg/m^3] (Table 1)", required=True,
          positive=True),
    Field("particle_friction_angle_deg", "angle", "interparticle friction angle phi' [deg] (Table 1), > 0", required=True),
    Field("timestep_us", "number", "time step [us] (Table 1); leave out to let the fidelity set it (Eq. 23)",
          positive=True),
)  # fmt: skip
POINT_FIELDS = (
    Field("normal_stress_kpa", "number", "normal load sigma [kPa]", required=True, positive=True),
    Field("tau_kpa", "number", "measured peak shear stress tau_max [kPa] (Eq. 2)", required=True, positive=True),
)
CURVE_FIELDS = (
    Field("file", "string", "curve CSV, relative to the study file", required=True),
    Field("moisture_pct", "number", "moisture content [%] of every test in the file (else a moisture_pct column)",
          nonnegative=True, below=100.0, why="a moisture content in %"),
    Field("normal_stress_kpa", "number", "normal load [kPa] of every test in the file (else a normal_stress column)",
          positive=True),
    Field("replicate", "label", "label of the repeat every test in the file is (else a replicate column, or no "
          "repeats)"),
)  # fmt: skip

#: moisture key -> where its material values come from ("lab.moistures[2]", "lab.materials (m.csv) line 4")
Where = dict[float, str]


def parse_lab(
    ctx: Ctx, node: Any, base_dir: Path, box: BoxGeometry | None = None
) -> tuple[tuple[MoistureCase, ...], Where, tuple[MoistureCase, ...]]:
    """The moisture cases (sorted by moisture), where each comes from, and every moisture case of the lab data
    before ``lab.moisture_pct`` picks from them (the materials ``backend.shared_samples_moisture_pct`` may name).

    Args:
        box: the study's shear box (default: the paper's); its area turns
            measured shear forces into stresses (Eq. 2).
    """
    p = "lab"
    box = box or BoxGeometry()
    lab = mapping(ctx, node, p, LAB_KEYS)
    inline = lab.get("moistures") is not None
    has_curves = lab.get("curves") is not None
    files = [k for k in ("materials", "shear_strength") if lab.get(k) is not None]
    if inline and files:
        raise ctx.fail(p, f"gives both inline moistures and CSV file(s) ({', '.join(files)}); use one or the other")
    if not inline and not files:
        raise ctx.fail(p, "needs the lab data: either materials + shear_strength (CSV paths) or an inline moistures list")
    where: Where = {}
    subset = lab.get("moisture_pct") is not None
    if inline:
        cases, points_at, labels = _parse_inline(ctx, lab["moistures"], f"{p}.moistures", where, has_curves)
    else:
        for k in ("materials",) if has_curves else ("materials", "shear_strength"):
            if lab.get(k) is None:
                raise StudyError(f"{ctx.label}: {p}.{k} is required but missing (a CSV path relative to the study file)")
        cases, points_at, labels = _parse_csvs(ctx, lab, base_dir, where, subset=subset)
    if has_curves:
        cases = _with_curves(ctx, lab, base_dir, box, cases, where, points_at, labels, subset, inline)
    pool = tuple(sorted(cases, key=lambda c: c.moisture_pct))  # every moisture the lab data give a material for
    if lab.get("moisture_pct") is not None:
        cases = _select(ctx, cases, lab["moisture_pct"], f"{p}.moisture_pct")
    else:
        shear_where = (ctx.at(f"{p}.shear_strength ({lab.get('shear_strength')})") if lab.get("shear_strength") is not None
                       else ctx.at(f"{p}.moistures" if inline else f"{p}.materials ({lab.get('materials')})"))
        for c in cases:
            if not c.points:
                rows = "no shear-strength rows and no curves" if has_curves else "no shear-strength rows"
                raise StudyError(
                    f"{shear_where}: moisture_pct "
                    f"{c.moisture_pct:g} has {rows} (a moisture without lab data); "
                    f"add its rows or leave it out with lab.moisture_pct"
                )
    for c in cases:
        problem = envelope_problem(c.points)
        if problem is not None:
            raise StudyError(f"{points_at[moisture_key(c.moisture_pct)]} {problem}; add a load or leave this moisture out")
    return tuple(sorted(cases, key=lambda c: c.moisture_pct)), where, pool


def _case(ctx: Ctx, path: str, row: Mapping[str, Any], points: tuple[LabPoint, ...], sep: str = ".") -> MoistureCase:
    def at(key: str) -> str:
        return f"{path}{sep}{key}"

    values = {}
    for f in MOISTURE_FIELDS:
        v = row.get(f.name)
        values[f.name] = None if v is None else f.read(ctx, v, at(f.name))
    friction = values["particle_friction_angle_deg"]
    if not friction > MIN_FRICTION_DEG:
        raise ctx.fail(
            at("particle_friction_angle_deg"),
            f"must be > 0, got {friction:g}: a frictionless heap never comes to rest in the paper's gravity deposition",
        )
    ts = values["timestep_us"]
    return MoistureCase(
        moisture_pct=values["moisture_pct"],
        density_kg_m3=values["particle_density_kg_m3"],
        friction_deg=friction,
        timestep_s=None if ts is None else ts / 1e6,
        points=points,
    )


def _check_duplicates(ctx: Ctx, cases: list[MoistureCase], path: str, labels: list[str]) -> None:
    for i, a in enumerate(cases):
        for j in range(i):
            b = cases[j]
            if same_moisture(a.moisture_pct, b.moisture_pct):
                pair = near_duplicate("moisture_pct", b.moisture_pct, labels[j], a.moisture_pct, labels[i])
                raise ctx.fail(path, f"gives {pair}; each moisture content once")


#: moisture key -> where each of its points comes from, in the points' order ("lab.moistures[0].points[1]")
Labels = dict[float, list[str]]


def _point_labels(pairs: list[tuple[float, float]], labels: list[str]) -> list[str]:
    """``labels`` in the order :func:`make_points` sorts ``pairs`` into."""
    order = sorted(range(len(pairs)), key=lambda n: (load_key(pairs[n][0]), pairs[n][0]))
    return [labels[n] for n in order]


def _parse_inline(
    ctx: Ctx, node: Any, path: str, where: Where, has_curves: bool = False
) -> tuple[list[MoistureCase], Where, Labels]:
    items = listing(ctx, node, path)
    if not items:
        raise ctx.fail(path, "must hold at least one moisture content, got an empty list")
    cases = []
    points_at: Where = {}
    point_labels: Labels = {}
    for i, item in enumerate(items):
        ip = f"{path}[{i}]"
        m = mapping(ctx, item, ip, [f.name for f in MOISTURE_FIELDS] + ["points"],
                    [f.name for f in MOISTURE_FIELDS if f.required] + ([] if has_curves else ["points"]))
        pts_node = [] if m.get("points") is None else listing(ctx, m["points"], f"{ip}.points")
        if not pts_node and not has_curves:
            raise ctx.fail(f"{ip}.points", "must hold at least one measured point, got an empty list (a moisture without lab data)")
        pairs = []
        for k, pt in enumerate(pts_node):
            pm = read_fields(ctx, pt, f"{ip}.points[{k}]", POINT_FIELDS)
            pairs.append((pm["normal_stress_kpa"], pm["tau_kpa"]))
        labels = [f"[{k}]" for k in range(len(pairs))]
        points = make_points(pairs, ctx.at(f"{ip}.points"), labels) if pairs else ()
        case = _case(ctx, ip, m, points)
        cases.append(case)
        where.setdefault(moisture_key(case.moisture_pct), ctx.at(ip))
        points_at.setdefault(moisture_key(case.moisture_pct), ctx.at(f"{ip}.points"))
        point_labels.setdefault(moisture_key(case.moisture_pct), _point_labels(pairs, [f"{ip}.points{lb}" for lb in labels]))
    _check_duplicates(ctx, cases, path, [f"[{i}]" for i in range(len(cases))])
    return cases, points_at, point_labels


def _csv_path(ctx: Ctx, value: Any, path: str, base_dir: Path) -> Path:
    p = Path(string(ctx, value, path)).expanduser()
    return p if p.is_absolute() else base_dir / p


def _parse_csvs(
    ctx: Ctx, lab: Mapping[str, Any], base_dir: Path, where: Where, subset: bool
) -> tuple[list[MoistureCase], Where, Labels]:
    """Cases from the CSV files (the shear-strength file may be absent when curves are given).

    Shear-strength rows of a moisture absent from the materials file are an
    error unless ``lab.moisture_pct`` picks a subset (then only the picked
    moistures must be complete).
    """
    mat_path = _csv_path(ctx, lab["materials"], "lab.materials", base_dir)
    mat_where = ctx.at(f"lab.materials ({lab['materials']})")
    materials = read_materials(mat_path, mat_where)
    if lab.get("shear_strength") is not None:
        shear_path = _csv_path(ctx, lab["shear_strength"], "lab.shear_strength", base_dir)
        shear_where = ctx.at(f"lab.shear_strength ({lab['shear_strength']})")
        shear = read_shear_strength(shear_path, shear_where)
        groups = group_rows([r for _, r in shear], shear_where, [f"line {n}" for n, _ in shear])
    else:
        shear_where, groups = ctx.at("lab.shear_strength (none)"), []

    cases: list[MoistureCase] = []
    labels: list[str] = []
    points_at: Where = {}
    point_labels: Labels = {}
    for line, row in materials:
        x = row["moisture_pct"]
        group = next((g for g in groups if same_moisture(g[0], x)), None)
        points: tuple[LabPoint, ...] = ()
        if group is not None:
            m, pairs, lines = group
            if m != x:
                pair = near_duplicate("moisture_pct", x, f"lab.materials line {line}", m, f"lab.shear_strength {lines[0]}")
                raise StudyError(f"{mat_where} and {shear_where} give {pair}; write the moisture content the same way in both files")
            points = make_points(pairs, f"{shear_where}: moisture_pct {x:g}", lines)
            points_at[moisture_key(x)] = f"{shear_where}: moisture_pct {x:g} ({', '.join(lines)})"
            point_labels[moisture_key(x)] = _point_labels(pairs, [f"lab.shear_strength ({lab['shear_strength']}) {lb}" for lb in lines])
        cases.append(_case(ctx, f"lab.materials ({lab['materials']}) line {line}:", row, points, sep=" "))
        labels.append(f"line {line}")
        where.setdefault(moisture_key(x), f"{mat_where} line {line}")
    _check_duplicates(ctx, cases, f"lab.materials ({lab['materials']})", labels)
    orphans = [m for m, _, _ in groups if not any(same_moisture(m, c.moisture_pct) for c in cases)]
    if orphans and not subset:
        raise StudyError(
            f"{shear_where}: moisture_pct {', '.join(f'{m:g}' for m in orphans)} has shear-strength rows but no row "
            f"in lab.materials ({lab['materials']}); add its density, friction angle and time step there"
        )
    return cases, points_at, point_labels


def _curve_entries(ctx: Ctx, node: Any, base_dir: Path) -> list[tuple[Path, str, float | None, float | None, str | None]]:
    """``(path, name in messages, moisture_pct, normal_stress_kpa, replicate)`` of each curve file of ``lab.curves``."""
    p = "lab.curves"
    if isinstance(node, str):
        return [(_csv_path(ctx, node, p, base_dir), f"{p} ({node.strip()})", None, None, None)]
    items = listing(ctx, node, p)
    if not items:
        raise ctx.fail(p, "must name at least one curve CSV, got an empty list")
    out = []
    for i, item in enumerate(items):
        ip = f"{p}[{i}]"
        if isinstance(item, str):
            out.append((_csv_path(ctx, item, ip, base_dir), f"{ip} ({item.strip()})", None, None, None))
            continue
        if not isinstance(item, dict):
            raise ctx.fail(ip, "must be a CSV path or a mapping {file, moisture_pct, normal_stress_kpa, replicate}")
        e = read_fields(ctx, item, ip, CURVE_FIELDS)
        out.append((_csv_path(ctx, e["file"], f"{ip}.file", base_dir), f"{ip} ({e['file']})",
                    e.get("moisture_pct"), e.get("normal_stress_kpa"), e.get("replicate")))
    return out


def _with_curves(
    ctx: Ctx,
    lab: Mapping[str, Any],
    base_dir: Path,
    box: BoxGeometry,
    cases: list[MoistureCase],
    where: Where,
    points_at: Where,
    labels: Labels,
    subset: bool,
    inline: bool,
) -> list[MoistureCase]:
    """``cases`` with the curves of ``lab.curves`` attached (and the tests the table lacks added as points)."""
    curves: list[LabCurve] = []
    for path, source, m, s, rep in _curve_entries(ctx, lab["curves"], base_dir):
        curves.extend(read_curves(path, ctx.at(source), box, moisture_pct=m, normal_stress_kpa=s, source=source,
                                  replicate=rep))
    declared = "lab.moistures" if inline else f"lab.materials ({lab.get('materials')})"
    out = []
    for c in cases:
        mine = [k for k in curves if same_moisture(k.moisture_pct, c.moisture_pct)]
        for k in mine:
            if k.moisture_pct != c.moisture_pct:
                at = where.get(moisture_key(c.moisture_pct), declared).removeprefix(f"{ctx.label}: ")
                pair = near_duplicate("moisture_pct", c.moisture_pct, at, k.moisture_pct, k.source)
                raise StudyError(f"{ctx.label}: {declared} and lab.curves give {pair}; write the moisture content the same way in both")
        if not mine:
            out.append(c)
            continue
        key = moisture_key(c.moisture_pct)
        points, point_labels = attach_curves(c.points, labels.get(key, []), mine, ctx.label)
        out.append(dataclasses.replace(c, points=points))
        added = [lb for lb in point_labels if lb not in labels.get(key, [])]
        if added:
            points_at[key] = f"{points_at[key]} and {', '.join(added)}" if key in points_at else ctx.at(", ".join(added))
    orphans = [k for k in curves if not any(same_moisture(k.moisture_pct, c.moisture_pct) for c in cases)]
    if orphans and not subset:
        k = orphans[0]
        raise StudyError(
            f"{ctx.at(k.source)}: moisture_pct {k.moisture_pct:g} has a curve but no entry in {declared}; add its "
            f"density, friction angle and time step there, or pick the moistures to calibrate with lab.moisture_pct"
        )
    return out


def _select(ctx: Ctx, cases: list[MoistureCase], node: Any, path: str) -> list[MoistureCase]:
    wanted = node if isinstance(node, list) else [node]
    if not wanted:
        raise ctx.fail(path, "must list at least one moisture content, got an empty list")
    have = ", ".join(f"{c.moisture_pct:g}" for c in sorted(cases, key=lambda c: c.moisture_pct))
    chosen: list[MoistureCase] = []
    for i, v in enumerate(wanted):
        ip = f"{path}[{i}]" if isinstance(node, list) else path
        x = num(ctx, v, ip, nonnegative=True)
        match = next((c for c in cases if same_moisture(c.moisture_pct, x)), None)
        if match is None:
            raise ctx.fail(ip, f"is {x:g} but the lab data have no such moisture content; they have {have}")
        if match in chosen:
            raise ctx.fail(ip, f"names moisture {x:g} twice; list each once")
        chosen.append(match)
    for c in chosen:
        if not c.points:
            raise ctx.fail(path, f"selects moisture_pct {c.moisture_pct:g}, which has no shear-strength rows (a moisture without lab data)")
    return chosen
