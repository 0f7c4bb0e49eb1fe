"""The study file's JSON Schema (draft 2020-12), built from the validator's own tables.

``calib schema`` prints it so that editors can check and complete study
files (for instance with a ``# yaml-language-server: $schema=...`` line).
The plain-valued sections come from the :class:`~calib.study.toolkit.Field`
tables that :mod:`calib.study.sections` and :mod:`calib.study.lab_section`
read with, the fidelity fields from :class:`~calib.shear.Fidelity` and the
presets, the backend names and their options from the backend registry: a
key added to a table is in the schema at once.

The schema checks shape, types and bounds; the validator also checks what a
schema cannot say well (ties between parameters, the sample fitting the box,
CSV contents) and remains the authority.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable

from calib import fidelity as fidelity_mod
from calib.envelope import OBJECTIVES
from calib.shear import Fidelity
from calib.study import lab_section, sections
from calib.study.toolkit import Field

DRAFT = "https://json-schema.org/draft/2020-12/schema"
#: strings that read as numbers (PyYAML reads ``1e6`` without a dot as a string; the validator takes it)
NUMBER_PATTERN = r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*$"


def field_schema(f: Field, nullable: bool | None = None) -> dict[str, Any]:
    """The JSON Schema of one field; optional fields also take null (read as absent)."""
    nullable = (not f.required) if nullable is None else nullable
    s: dict[str, Any]
    if f.kind in ("number", "angle"):
        s = {"type": ["number", "string"], "pattern": NUMBER_PATTERN}
        if f.positive:
            s["exclusiveMinimum"] = 0
        elif f.nonnegative or f.kind == "angle":
            s["minimum"] = 0
        below = 90 if f.kind == "angle" else f.below
        if below is not None:
            s["exclusiveMaximum"] = below
    elif f.kind == "integer":
        s = {"type": ["integer"]}
        if f.minimum is not None:
            s["minimum"] = f.minimum
        if f.choices:  # or one of these words
            s["type"] = ["integer", "string"]
            s["pattern"] = "^(" + "|".join(f.choices) + ")$"
    elif f.kind == "boolean":
        s = {"type": ["boolean"]}
    elif f.kind == "string":
        s = {"type": ["string"], "minLength": 1}
    elif f.kind == "label":
        s = {"type": ["string", "integer"], "minLength": 1}
    elif f.kind == "choice":
        s = {"enum": list(f.choices)}
    else:  # pragma: no cover - a table of ours is wrong
        raise AssertionError(f"unknown field kind {f.kind!r}")
    if nullable:
        if "enum" in s:
            s["enum"] = [*s["enum"], None]
        else:
            s["type"] = [*s["type"], "null"]
    s["description"] = f.doc
    return s


def section_schema(
    fields: Iterable[Field], extra: dict[str, Any] | None = None, description: str = "", nullable: bool = False
) -> dict[str, Any]:
    """An object of ``fields`` (plus ``extra`` properties); ``nullable``: an optional section may be left empty."""
    fields = list(fields)
    props = {f.name: field_schema(f) for f in fields}
    props.update(extra or {})
    s: dict[str, Any] = {"type": ["object", "null"] if nullable else "object", "additionalProperties": False, "properties": props}
    required = [f.name for f in fields if f.required]
    if required:
        s["required"] = required
    if description:
        s["description"] = description
    return s


def _number(description: str, **bounds: Any) -> dict[str, Any]:
    return {"type": ["number", "string"], "pattern": NUMBER_PATTERN, **bounds, "description": description}


def _fidelity_schema() -> dict[str, Any]:
    props: dict[str, Any] = {"preset": {"enum": list(fidelity_mod.PRESETS), "description": "the preset the overrides start from (default paper)"}}
    for f in dataclasses.fields(Fidelity):
        if f.name == "name":
            continue
        if f.name == "deposit_max_steps":
            props[f.name] = {"type": "integer", "minimum": 1, "description": "most deposition steps"}
        else:
            props[f.name] = _number(f"overrides the preset's {f.name}", exclusiveMinimum=0)
    return {
        "description": "a preset name, or a preset with overrides",
        "anyOf": [
            {"enum": list(fidelity_mod.PRESETS)},
            {"type": "object", "additionalProperties": False, "properties": props},
        ],
    }


def _backend_options() -> tuple[list[str], list[dict[str, Any]]]:
    """Registered backend names, and one if/then per backend that declares its options."""
    from calib.backends.registry import available_backends

    names = sorted(available_backends())
    rules: list[dict[str, Any]] = []
    for name in names:
        known = sections.option_names(name)
        if known is None:
            continue
        then = {"properties": {"options": {"propertyNames": {"enum": sorted(known)}}}}
        cond: dict[str, Any] = {"properties": {"name": {"const": name}}, "required": ["name"]}
        if name == "dem":  # the default backend
            cond = {"anyOf": [cond, {"not": {"required": ["name"]}}]}
        rules.append({"if": cond, "then": then})
    return names, rules


def _parameter_schema(name: str) -> dict[str, Any]:
    return {
        "description": sections.PARAMETER_DOCS[name] + "; a range to search or a fixed number",
        "anyOf": [
            _number("a fixed value, not searched", minimum=0),
            section_schema(sections.DIMENSION_FIELDS, description="the searched range"),
        ],
    }


def json_schema() -> dict[str, Any]:
    """The JSON Schema of a study file."""
    backend_names, option_rules = _backend_options()
    point = section_schema(lab_section.POINT_FIELDS, description="one measured point of the failure envelope")
    moisture = section_schema(
        lab_section.MOISTURE_FIELDS,
        {"points": {"type": "array", "items": point,
                    "description": "at least two distinct normal loads, with those of lab.curves; may be left out "
                                   "where lab.curves gives this moisture's tests"}},
        "one moisture content (Table 1) with its measured points (Table 2)",
    )
    curve_file = {"type": "string", "minLength": 1,
                  "description": "curve CSV relative to the study file; each row names its test (moisture_pct, normal_stress_kpa)"}
    curve_entry = section_schema(lab_section.CURVE_FIELDS, description="a curve CSV, with the moisture and load of every test in it")
    curves = {
        "description": (
            "measured shear curves, one row per sample: moisture_pct, normal_stress_kpa (or _pa), shear_displacement_mm "
            "(or _m), shear_force_n (or _kn) or shear_stress_kpa (or _pa), optionally vertical_displacement_mm (or _m, "
            "the lid's rise); the unit is part of the header (shear_force_kn, 'shear force [kN]'). tau_max of a test "
            "is F_max / (length_mm x width_mm) (Eq. 2); a test absent from the table adds a point, one in it must "
            "agree with it within 1 %"
        ),
        "anyOf": [curve_file, {"type": "array", "minItems": 1, "items": {"anyOf": [curve_file, curve_entry]}}],
    }
    # without curves, every inline moisture holds its points (two loads at least), and the shear-strength table is needed
    no_curves = {
        "if": {"not": {"required": ["curves"]}},
        "then": {
            "properties": {"moistures": {"items": {"required": ["points"], "properties": {"points": {"minItems": 2}}}}},
            "anyOf": [{"required": ["moistures"]}, {"required": ["materials", "shear_strength"]}],
        },
    }
    lab = {
        "type": "object",
        "additionalProperties": False,
        "description": "the lab data: CSV files beside the study, or inline moistures; measured curves optionally",
        "properties": {
            "materials": {"type": "string", "minLength": 1, "description": "CSV of Table 1, relative to the study file"},
            "shear_strength": {"type": "string", "minLength": 1, "description": "CSV of Table 2, relative to the study file"},
            "moisture_pct": {
                "description": "calibrate only these moisture contents",
                "anyOf": [_number("one moisture content [%]", minimum=0),
                          {"type": "array", "minItems": 1, "items": _number("a moisture content [%]", minimum=0)}],
            },
            "moistures": {"type": "array", "minItems": 1, "items": moisture},
            "curves": curves,
        },
        "anyOf": [{"required": ["moistures"]}, {"required": ["materials"]}],
        **no_curves,
    }
    parameters = section_schema(
        sections.PARAMETER_FLAGS,
        {name: _parameter_schema(name) for name in sections.PARAMETER_NAMES},
        "the calibrated parameters",
    )
    backend = section_schema(
        sections.BACKEND_FIELDS,
        {
            "name": {"enum": backend_names, "description": "the engine (default dem)"},
            "fidelity": _fidelity_schema(),
            "options": {"type": ["object", "null"], "description": "constructor options of the backend"},
        },
        "which engine runs the shear tests, at which fidelity",
    )
    backend["required"] = ["fidelity"]
    if option_rules:
        backend["allOf"] = option_rules
    effects = section_schema(
        sections.EFFECTS_FIELDS,
        {"young_modulus_moisture": {**section_schema(sections.YOUNG_FIELDS), "description": "young_pa(x) = young_pa + slope (x - reference)"}},
        "physical effects beyond the paper's model; all off by default",
        nullable=True,
    )
    return {
        "$schema": DRAFT,
        "title": "calib study file",
        "description": "A calibration study of DEM micromechanical parameters against direct shear box tests.",
        "type": "object",
        "additionalProperties": False,
        "required": list(sections.TOP_REQUIRED),
        "properties": {
            "name": {"type": "string", "pattern": sections.NAME_RE.pattern, "maxLength": sections.NAME_MAX,
                     "description": "the study's name: any text (unicode, spaces) without control characters, '/' or '\\'"},
            "description": {"type": ["string", "null"]},
            "material": section_schema(sections.MATERIAL_FIELDS, description="the particles"),
            "wall": section_schema(sections.WALL_FIELDS, description="the box walls (default: the paper's steel)", nullable=True),
            "apparatus": section_schema(sections.APPARATUS_FIELDS, description="the shear box (default: the paper's 60 x 60 x 30 mm)", nullable=True),
            "lab": lab,
            "parameters": parameters,
            "objective": {"enum": [*OBJECTIVES, None], "description": "how the relative errors of Eq. 25 over the loads combine"},
            "optimizer": section_schema(sections.OPTIMIZER_FIELDS, {"refine": {
                **section_schema(sections.REFINE_FIELDS, {"fidelity": _fidelity_schema()}),
                "required": ["fidelity", "trials"],
                "description": "after each moisture's budget, `trials` more trials on the larger box of `fidelity` "
                               "(box_scale above backend.fidelity's), correcting the cheap result by output space mapping"}},
                description="the Bayesian optimiser", nullable=True),
            "backend": backend,
            "executor": section_schema(sections.EXECUTOR_FIELDS, description="where the simulations run", nullable=True),
            "storage": {"type": "string", "minLength": 1, "description": "SQLAlchemy URL of the trial store (default sqlite:///<study>.db beside the file)"},
            "effects": effects,
            "peak": section_schema(sections.PEAK_FIELDS, description="how tau_max is read from a shear curve (default: Eq. 2's maximum)", nullable=True),
            "validation": section_schema(sections.VALIDATION_FIELDS, description="`calib validate`: fresh samples per moisture", nullable=True),
        },
    }
