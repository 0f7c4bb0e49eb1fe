"""The ``lab`` section of a study: inline moistures or the two CSV files, then the subset.

Reading the CSV files and turning rows into points is :mod:`calib.lab`'s
job; this module maps the YAML structure onto it, names every problem by
its field path or file line, and returns where each moisture content came
from so that later checks (:mod:`calib.study.physics`) can name it too.
"""

from __future__ import annotations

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
from calib.shear import moisture_key
from calib.study.toolkit import Ctx, Field, listing, mapping, num, read_fields, string

LAB_KEYS = ("materials", "shear_strength", "moisture_pct", "moistures")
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

#: moisture key -> where its material values come from ("lab.moistures[2]", "lab.materials (m.csv) line 4")
Where = dict[float, str]


def parse_lab(ctx: Ctx, node: Any, base_dir: Path) -> tuple[tuple[MoistureCase, ...], Where]:
    """The moisture cases (sorted by moisture) and where each comes from."""
    p = "lab"
    lab = mapping(ctx, node, p, LAB_KEYS)
    inline = lab.get("moistures") is not None
    files = [k for k in ("materials", "shear_strength") if lab.get(k) is not None]
    if inline and files:
        raise ctx.fail(p, f"gives both inline moistures and CSV file(s) ({', '.join(files)}); use one or the other")
    if not inline and not files:
        raise ctx.fail(p, "needs the lab data: either materials + shear_strength (CSV paths) or an inline moistures list")
    where: Where = {}
    if inline:
        cases, points_at = _parse_inline(ctx, lab["moistures"], f"{p}.moistures", where)
    else:
        for k in ("materials", "shear_strength"):
            if lab.get(k) is None:
                raise StudyError(f"{ctx.label}: {p}.{k} is required but missing (a CSV path relative to the study file)")
        cases, points_at = _parse_csvs(ctx, lab, base_dir, where, subset=lab.get("moisture_pct") is not None)
    if lab.get("moisture_pct") is not None:
        cases = _select(ctx, cases, lab["moisture_pct"], f"{p}.moisture_pct")
    else:
        shear_where = ctx.at(f"{p}.shear_strength ({lab.get('shear_strength')})")
        for c in cases:
            if not c.points:
                raise StudyError(
                    f"{shear_where}: moisture_pct "
                    f"{c.moisture_pct:g} has no shear-strength rows (a moisture without lab data); "
                    f"add its rows or leave it out with lab.moisture_pct"
                )
    for c in cases:
        problem = envelope_problem(c.points)
        if problem is not None:
            raise StudyError(f"{points_at[moisture_key(c.moisture_pct)]} {problem}; add a load or leave this moisture out")
    return tuple(sorted(cases, key=lambda c: c.moisture_pct)), where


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


def _parse_inline(ctx: Ctx, node: Any, path: str, where: Where) -> tuple[list[MoistureCase], Where]:
    items = listing(ctx, node, path)
    if not items:
        raise ctx.fail(path, "must hold at least one moisture content, got an empty list")
    cases = []
    points_at: Where = {}
    for i, item in enumerate(items):
        ip = f"{path}[{i}]"
        m = mapping(ctx, item, ip, [f.name for f in MOISTURE_FIELDS] + ["points"],
                    [f.name for f in MOISTURE_FIELDS if f.required] + ["points"])
        pts_node = listing(ctx, m["points"], f"{ip}.points")
        if not pts_node:
            raise ctx.fail(f"{ip}.points", "must hold at least one measured point, got an empty list (a moisture without lab data)")
        pairs = []
        for k, pt in enumerate(pts_node):
            pm = read_fields(ctx, pt, f"{ip}.points[{k}]", POINT_FIELDS)
            pairs.append((pm["normal_stress_kpa"], pm["tau_kpa"]))
        points = make_points(pairs, ctx.at(f"{ip}.points"), [f"[{k}]" for k in range(len(pairs))])
        case = _case(ctx, ip, m, points)
        cases.append(case)
        where.setdefault(moisture_key(case.moisture_pct), ctx.at(ip))
        points_at.setdefault(moisture_key(case.moisture_pct), ctx.at(f"{ip}.points"))
    _check_duplicates(ctx, cases, path, [f"[{i}]" for i in range(len(cases))])
    return cases, points_at


def _csv_path(ctx: Ctx, value: Any, path: str, base_dir: Path) -> Path:
    p = Path(string(ctx, value, path)).expanduser()
    return p if p.is_absolute() else base_dir / p


def _parse_csvs(
    ctx: Ctx, lab: Mapping[str, Any], base_dir: Path, where: Where, subset: bool
) -> tuple[list[MoistureCase], Where]:
    """Cases from the two CSV files.

    Shear-strength rows of a moisture absent from the materials file are an
    error unless ``lab.moisture_pct`` picks a subset (then only the picked
    moistures must be complete).
    """
    mat_path = _csv_path(ctx, lab["materials"], "lab.materials", base_dir)
    shear_path = _csv_path(ctx, lab["shear_strength"], "lab.shear_strength", base_dir)
    mat_where = ctx.at(f"lab.materials ({lab['materials']})")
    shear_where = ctx.at(f"lab.shear_strength ({lab['shear_strength']})")
    materials = read_materials(mat_path, mat_where)
    shear = read_shear_strength(shear_path, shear_where)
    groups = group_rows([r for _, r in shear], shear_where, [f"line {n}" for n, _ in shear])

    cases: list[MoistureCase] = []
    labels: list[str] = []
    points_at: Where = {}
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
    return cases, points_at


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
