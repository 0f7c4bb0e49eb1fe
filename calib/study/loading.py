"""Reading a study: YAML (refusing duplicate keys) -> sections -> a :class:`Study`.

Loading reads files only; it never writes anything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import yaml

from calib.errors import StudyError
from calib.study import physics, sections
from calib.study.lab_section import parse_lab
from calib.study.model import Study
from calib.study.toolkit import Ctx, mapping
from calib.textfile import is_dir, is_file, read_text


def load_study(
    path: str | Path, *, storage_url: str | None = None, budget: int | None = None, **overrides: Any
) -> Study:
    """Read and validate a study file.

    Args:
        path: the YAML file; CSV paths and relative SQLite paths in it resolve
            against its folder.
        storage_url: replaces the file's ``storage`` (relative SQLite paths
            resolve against the current directory).
        budget: replaces ``optimizer.budget``.
        overrides: further :meth:`Study.with_overrides` arguments.
    Raises:
        StudyError: one line naming the file, the field, expected and found.
    """
    label = str(path)
    p = Path(path)
    if is_dir(p):
        raise StudyError(f"{label}: is a folder; give the study file (YAML) inside it")
    if not is_file(p):
        raise StudyError(f"{label}: study file not found")
    text = read_text(p, "study file", label)
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise StudyError(f"{label}: not valid YAML: {_yaml_problem(exc)}") from exc
    study = _build(data, base_dir=p.resolve().parent, label=label, path=p.resolve())
    return study.with_overrides(storage_url=storage_url, budget=budget, **overrides)


def study_from_dict(data: dict, *, base_dir: Path, source: str = "<dict>") -> Study:
    """Validate an already parsed study; CSV and SQLite paths resolve against ``base_dir``."""
    return _build(data, base_dir=Path(base_dir).resolve(), label=source, path=None)


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML keeps the last silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:
                continue  # unhashable key: the base class reports it
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key '{key}' is given twice in one mapping", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return " ".join(f"{problem}{where}".split())


def _apply_young(ctx: Ctx, cases, young, base_pa: float):
    out = []
    for c in cases:
        e = young.young_pa(base_pa, c.moisture_pct)
        if not e > 0:
            raise ctx.fail(
                "effects.young_modulus_moisture",
                f"gives young_pa {e:g} at moisture_pct {c.moisture_pct:g}; it must stay > 0 (reduce |slope_pa_per_pct|)",
            )
        out.append(dataclasses.replace(c, young_pa=e))
    return tuple(out)


def _build(data: Any, *, base_dir: Path, label: str, path: Path | None) -> Study:
    ctx = Ctx(label)
    if data is None:
        raise StudyError(f"{label}: the file is empty; expected a mapping with keys {', '.join(sections.TOP_REQUIRED)}, ...")
    top = mapping(ctx, data, "", sections.TOP_KEYS, sections.TOP_REQUIRED)

    name = sections.parse_name(ctx, top["name"])
    description = "" if top.get("description") is None else str(top["description"])
    particle = sections.parse_material(ctx, top["material"])
    wall = sections.parse_wall(ctx, top.get("wall"))
    box, speed, distance, damping = sections.parse_apparatus(ctx, top.get("apparatus"))
    effects, young = sections.parse_effects(ctx, top.get("effects"))
    cases, where, pool = parse_lab(ctx, top["lab"], base_dir, box=box)
    if young is not None:
        cases = _apply_young(ctx, cases, young, particle.young_pa)
    parameters = sections.parse_parameters(ctx, top["parameters"])
    objective = sections.parse_objective(ctx, top.get("objective"))
    optimizer = sections.parse_optimizer(ctx, top.get("optimizer"), "optimizer")
    backend, shared_case = sections.check_shared_samples(ctx, sections.parse_backend(ctx, top["backend"]), pool)
    if shared_case is not None and young is not None:
        shared_case = _apply_young(ctx, (shared_case,), young, particle.young_pa)[0]
    executor = sections.parse_executor(ctx, top.get("executor"), "executor")
    validation = sections.parse_validation(ctx, top.get("validation"))
    if top.get("storage") is None:
        storage_url = sections.default_storage(base_dir, path.stem if path is not None else name)
    else:
        storage_url = sections.resolve_storage(ctx, top["storage"], base_dir, "storage")

    study = Study(
        name=name,
        path=path,
        particle=particle,
        wall=wall,
        box=box,
        shear_speed_mm_s=speed,
        shear_distance_mm=distance,
        damping=damping,
        moistures=cases,
        parameters=parameters,
        objective=objective,
        optimizer=optimizer,
        backend=backend,
        executor=executor,
        storage_url=storage_url,
        effects=effects,
        description=description,
        young_modulus_moisture=young,
        validation=validation,
        shared_sample_case=shared_case,
    )
    study = dataclasses.replace(study, peak=sections.parse_peak(ctx, top.get("peak"), study.fidelity.shear_distance_mm))
    physics.check_depositable(
        ctx, particle, box, study.fidelity, "backend.fidelity", cases, where, parameters, backend.timestep
    )
    sections.check_refine(ctx, study, where)
    return study
