"""Study files: YAML -> a validated, immutable :class:`Study`.

A study declares the particle and wall materials, the apparatus, the lab data
per moisture content (inline or as CSV files beside the study), the parameter
space, the objective, the optimiser, the backend with its fidelity, the
executor and the storage URL. See ``studies/hulled_millet.yaml`` for a full
example, and ``calib schema`` for the JSON Schema of the file.

Every problem is reported as one :class:`~calib.errors.StudyError` line naming
the file, the field path, what was expected and what was found, e.g.::

    studies/x.yaml: lab.moistures[2].points[0].normal_stress_kpa must be > 0, got -3

Loading reads files only; it never writes anything.

Modules, by responsibility:

* :mod:`~calib.study.specs` — the section dataclasses (parameters, optimiser, backend, executor);
* :mod:`~calib.study.model` — :class:`Study` itself (lookups, shear tests, spec and hash, overrides);
* :mod:`~calib.study.toolkit` — the validation helpers and the :class:`~calib.study.toolkit.Field` tables' reader;
* :mod:`~calib.study.sections` — the section parsers and their field tables;
* :mod:`~calib.study.lab_section` — the ``lab`` section (inline or CSV, subset);
* :mod:`~calib.study.physics` — checks across sections (does the sample fit the box, is dt stable);
* :mod:`~calib.study.loading` — YAML reading and assembly;
* :mod:`~calib.study.schema` — the study file's JSON Schema, from the same tables.
"""

from calib.envelope import OBJECTIVES
from calib.lab import LabPoint, MoistureCase
from calib.study.loading import load_study, study_from_dict
from calib.study.model import Study
from calib.study.schema import json_schema
from calib.study.specs import (
    ACQUISITIONS,
    EXECUTORS,
    INITIAL_POINT_GENERATORS,
    BackendSpec,
    Dimension,
    ExecutorSpec,
    OptimizerSpec,
    ParameterSpace,
    YoungModulusMoisture,
)

__all__ = [
    "ACQUISITIONS",
    "BackendSpec",
    "Dimension",
    "EXECUTORS",
    "ExecutorSpec",
    "INITIAL_POINT_GENERATORS",
    "LabPoint",
    "MoistureCase",
    "OBJECTIVES",
    "OptimizerSpec",
    "ParameterSpace",
    "Study",
    "YoungModulusMoisture",
    "json_schema",
    "load_study",
    "study_from_dict",
]
