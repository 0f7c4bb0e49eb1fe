"""The study file's JSON Schema: valid draft 2020-12, the shipped studies pass it, and it follows the validator's tables."""

from __future__ import annotations

import copy
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml

from calib.shear import BoxGeometry, Effects, Fidelity, ParticleMaterial, WallMaterial
from calib.study import OptimizerSpec, json_schema
from calib.study import lab_section, sections

ROOT = Path(__file__).resolve().parents[1]
STUDIES = sorted((ROOT / "studies").glob("*.yaml"))


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("path", STUDIES, ids=[p.name for p in STUDIES])
def test_shipped_studies_pass_the_schema(validator, path: Path) -> None:
    errors = [e.message for e in validator.iter_errors(yaml.safe_load(path.read_text()))]
    assert errors == []


def test_the_cli_prints_the_same_schema(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "calib", "schema"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    jsonschema.Draft202012Validator.check_schema(printed)
    # the same schema, up to the backends registered in each process (tests may register doubles)
    here = json_schema()
    for schema in (printed, here):
        schema["properties"].pop("backend")
    assert printed == here
    for path in STUDIES:
        assert list(jsonschema.Draft202012Validator(json.loads(proc.stdout)).iter_errors(yaml.safe_load(path.read_text()))) == []
    assert list(tmp_path.iterdir()) == []


def _quick() -> dict:
    return yaml.safe_load((ROOT / "studies" / "quick.yaml").read_text())


@pytest.mark.parametrize(
    "mutate, path",
    [
        (lambda d: d.update(objectve="mean"), []),
        (lambda d: d["material"].update(diameter_mm=-1), ["material", "diameter_mm"]),
        (lambda d: d["material"].pop("young_pa"), ["material"]),
        (lambda d: d["optimizer"].update(acquisition="ei"), ["optimizer", "acquisition"]),
        (lambda d: d["optimizer"].update(budget=0), ["optimizer", "budget"]),
        (lambda d: d["apparatus"].update(damping=1.0), ["apparatus", "damping"]),
        (lambda d: d["backend"].update(fidelity="fast"), ["backend", "fidelity"]),
        (lambda d: d["backend"].update(fidelity={"preset": "quick", "box_scal": 0.4}), ["backend", "fidelity"]),
        (lambda d: d["backend"].update(options={"cache_dr": "x"}), ["backend", "options"]),
        (lambda d: d["executor"].update(kind="slurm"), ["executor", "kind"]),
        (lambda d: d["parameters"].update(eta={"low": 0, "high": 0.3, "scal": "log"}), ["parameters", "eta"]),
        (lambda d: d.update(lab={"moistures": [{"moisture_pct": 18.7, "particle_density_kg_m3": 1393,
                                                "particle_friction_angle_deg": 41.6,
                                                "points": [{"normal_stress_kpa": 11.96, "tau_kpa": 12.58}]}]}),
         ["lab", "moistures", 0, "points"]),
    ],
)
def test_the_schema_refuses_what_the_validator_refuses(validator, mutate, path: list) -> None:
    doc = copy.deepcopy(_quick())
    mutate(doc)
    errors = list(validator.iter_errors(doc))
    assert errors, "the schema accepted a study the validator refuses"
    assert any(list(e.absolute_path)[: len(path)] == path for e in errors), [(list(e.absolute_path), e.message) for e in errors]


def test_numbers_without_a_dot_pass_as_pyyaml_reads_them(validator) -> None:
    doc = _quick()
    doc["parameters"]["cohesion_pa"] = yaml.safe_load("{low: 1e3, high: 1e6, scale: log}")
    assert doc["parameters"]["cohesion_pa"]["low"] == "1e3"  # PyYAML: a string
    assert list(validator.iter_errors(doc)) == []


def test_the_tables_cover_the_model() -> None:
    """The field tables the validator and the schema share name every field of the model they build."""
    fields = lambda cls: {f.name for f in dataclasses.fields(cls)}  # noqa: E731
    assert {f.name for f in sections.EFFECTS_FIELDS} == fields(Effects)
    assert {f.name for f in sections.WALL_FIELDS} == fields(WallMaterial)
    assert {f.name for f in sections.OPTIMIZER_FIELDS} | set(sections.OPTIMIZER_OWN) == fields(OptimizerSpec)
    assert {f.name for f in sections.MATERIAL_FIELDS} <= fields(ParticleMaterial)
    assert fields(BoxGeometry) <= {f.name for f in sections.APPARATUS_FIELDS}
    schema = json_schema()
    props = schema["properties"]
    assert set(props) == set(sections.TOP_KEYS)
    assert set(props["effects"]["properties"]) == fields(Effects) | set(sections.EFFECTS_OWN)
    fid = props["backend"]["properties"]["fidelity"]["anyOf"][1]["properties"]
    assert set(fid) == (fields(Fidelity) - {"name"}) | {"preset"}
    moisture = props["lab"]["properties"]["moistures"]["items"]
    assert set(moisture["properties"]) == {f.name for f in lab_section.MOISTURE_FIELDS} | {"points"}
