"""Study files: YAML -> a validated, immutable :class:`Study`.

A study declares the particle and wall materials, the apparatus, the lab data
per moisture content (inline or as CSV files beside the study), the parameter
space, the objective, the optimiser, the backend with its fidelity, the
executor and the storage URL. See ``studies/hulled_millet.yaml`` for a full
example.

Every problem is reported as one :class:`~calib.errors.StudyError` line naming
the file, the field path, what was expected and what was found, e.g.::

    studies/x.yaml: lab.moistures[2].points[0].normal_stress_kpa must be > 0, got -3

Loading reads files only; it never writes anything.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from calib import fidelity as fidelity_mod
from calib.backends.registry import available_backends
from calib.shear import CONTACT_MODEL, BoxGeometry, Effects, Fidelity, Packing, ParticleMaterial, ShearTest, WallMaterial
from calib.envelope import OBJECTIVES
from calib.errors import StudyError
from calib.lab import (
    LabPoint,
    MoistureCase,
    group_points,
    load_materials_csv,
    load_shear_strength_csv,
    make_points,
    parse_number,
    same_moisture,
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
    "load_study",
    "study_from_dict",
]

ACQUISITIONS = ("gp_hedge", "EI", "LCB", "PI")
#: skopt initial point generators that continue their sequence when an
#: optimiser is rebuilt from stored trials ("random" does not, so it is refused)
INITIAL_POINT_GENERATORS = ("lhs", "sobol", "halton", "hammersly", "grid")
EXECUTORS = ("local", "dask")
SCALES = ("log", "linear")
TIMESTEP_SOURCES = ("lab", "fidelity")
SPEC_VERSION = 1

COHESION_TIED = ("cohesion_pa",)
COHESION_UNTIED = ("cohesion_normal_pa", "cohesion_shear_pa")
ETA_TIED = ("eta",)
ETA_UNTIED = ("eta_roll", "eta_twist")


# --------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class Dimension:
    """One searched parameter: a range and the scale it is searched on."""

    name: str  # "cohesion_pa", "eta" (tied) or "cohesion_normal_pa", "cohesion_shear_pa", "eta_roll", "eta_twist"
    low: float
    high: float
    scale: str  # "log" | "linear"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "low": self.low, "high": self.high, "scale": self.scale}


@dataclass(frozen=True)
class ParameterSpace:
    """The searched parameters; sigma_coh = tau_coh and eta_r = eta_tw by default.

    ``fixed`` holds parameters given as a single number in the study (for
    instance ``eta: 0.05``, the paper's finding): they enter every candidate
    but are not searched.
    """

    dimensions: tuple[Dimension, ...]
    tie_cohesion: bool = True  # sigma_coh = tau_coh
    tie_eta: bool = True  # eta_r = eta_tw
    fixed: tuple[tuple[str, float], ...] = ()

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.dimensions]

    def dimension(self, name: str) -> Dimension:
        for d in self.dimensions:
            if d.name == name:
                return d
        raise StudyError(f"parameter '{name}' is not searched; searched: {', '.join(self.names)}")

    def material_overrides(self, values: Mapping[str, float]) -> dict[str, float]:
        """-> {'cohesion_normal_pa', 'cohesion_shear_pa', 'eta_roll', 'eta_twist'} for ParticleMaterial.

        Args:
            values: a candidate, one value per name in :attr:`names`.
        Raises:
            StudyError: a searched name is missing or an unknown name is given.
        """
        missing = [n for n in self.names if n not in values]
        if missing:
            raise StudyError(f"candidate lacks parameter(s) {', '.join(missing)}; expected {', '.join(self.names)}")
        unknown = [n for n in values if n not in self.names]
        if unknown:
            raise StudyError(f"candidate has unknown parameter(s) {', '.join(unknown)}; expected {', '.join(self.names)}")
        merged = dict(self.fixed)
        merged.update({k: float(v) for k, v in values.items()})
        out: dict[str, float] = {}
        if self.tie_cohesion:
            out["cohesion_normal_pa"] = out["cohesion_shear_pa"] = merged["cohesion_pa"]
        else:
            out["cohesion_normal_pa"] = merged["cohesion_normal_pa"]
            out["cohesion_shear_pa"] = merged["cohesion_shear_pa"]
        if self.tie_eta:
            out["eta_roll"] = out["eta_twist"] = merged["eta"]
        else:
            out["eta_roll"] = merged["eta_roll"]
            out["eta_twist"] = merged["eta_twist"]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "dimensions": [d.to_dict() for d in self.dimensions],
            "tie_cohesion": self.tie_cohesion,
            "tie_eta": self.tie_eta,
            "fixed": {k: v for k, v in self.fixed},
        }


@dataclass(frozen=True)
class OptimizerSpec:
    """How candidates are proposed for each moisture content.

    If ``budget < initial_points`` the optimiser only ever uses ``budget``
    initial (space-filling) points and never fits its surrogate.
    """

    initial_points: int = 8
    budget: int = 30  # trials per moisture content
    acquisition: str = "gp_hedge"  # gp_hedge | EI | LCB | PI
    seed: int = 0
    batch_size: int = 1
    initial_point_generator: str = "lhs"


def _default_fidelity() -> Fidelity:
    return fidelity_mod.PRESETS["paper"]


@dataclass(frozen=True)
class BackendSpec:
    """Which backend runs the shear tests, at which fidelity.

    timestep: ``"lab"`` runs each moisture content at its Table 1 time step;
    ``"fidelity"`` leaves ``timestep_s`` unset so that the fidelity's factor
    of Eq. 23 sets it (with mass scaling, a larger stable step).
    """

    name: str = "dem"  # a name in calib.backends.registry
    fidelity: Fidelity = field(default_factory=_default_fidelity)
    options: dict = field(default_factory=dict)  # passed to the backend constructor (e.g. cache_dir)
    timeout_s: float = 3600.0
    seed: int = 0  # sample seed (common random numbers: one sample per moisture)
    threads: int = 1
    timestep: str = "lab"  # "lab" | "fidelity"


@dataclass(frozen=True)
class ExecutorSpec:
    kind: str = "local"  # local | dask
    workers: int | None = None  # None: number of cores
    address: str | None = None  # dask scheduler address; None -> LocalCluster


@dataclass(frozen=True)
class YoungModulusMoisture:
    """Optional effect: young_pa(x) = material.young_pa + slope * (x - reference)."""

    reference_pct: float
    slope_pa_per_pct: float

    def young_pa(self, base_pa: float, moisture_pct: float) -> float:
        return base_pa + self.slope_pa_per_pct * (moisture_pct - self.reference_pct)


# --------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class Study:
    """A validated study. Build it with :func:`load_study` or :func:`study_from_dict`."""

    name: str
    path: Path | None  # the study file (None if built from a dict)
    particle: ParticleMaterial  # base material; density/friction/cohesion/eta overridden per moisture/candidate
    wall: WallMaterial
    box: BoxGeometry
    shear_speed_mm_s: float | None  # None: fidelity's
    shear_distance_mm: float | None  # None: fidelity's
    damping: float
    moistures: tuple[MoistureCase, ...]  # sorted by moisture
    parameters: ParameterSpace
    objective: str  # mean | max | rms
    optimizer: OptimizerSpec
    backend: BackendSpec
    executor: ExecutorSpec
    storage_url: str
    effects: Effects
    description: str = ""
    young_modulus_moisture: YoungModulusMoisture | None = None

    # ------------------------------------------------------------------ lookups
    def moisture(self, moisture_pct: float) -> MoistureCase:
        """The case at ``moisture_pct``; StudyError if the study has none there."""
        for case in self.moistures:
            if same_moisture(case.moisture_pct, float(moisture_pct)):
                return case
        have = ", ".join(f"{c.moisture_pct:g}" for c in self.moistures)
        raise StudyError(f"study '{self.name}' has no moisture content {moisture_pct:g} %; it has {have}")

    @property
    def fidelity(self) -> Fidelity:
        """The backend's fidelity with the apparatus' shear speed and distance applied."""
        fid = self.backend.fidelity
        changes: dict[str, float] = {}
        if self.shear_speed_mm_s is not None:
            changes["shear_speed_mm_s"] = self.shear_speed_mm_s
        if self.shear_distance_mm is not None:
            changes["shear_distance_mm"] = self.shear_distance_mm
        changed = {k: v for k, v in changes.items() if getattr(fid, k) != v}
        if not changed:
            return fid
        return dataclasses.replace(fid, name=fid.name if fid.name.endswith("+custom") else f"{fid.name}+custom", **changed)

    # ------------------------------------------------------------------ building tests
    def particle_for(self, case: MoistureCase, values: Mapping[str, float]) -> ParticleMaterial:
        """The particle material of ``case`` with the candidate ``values`` applied."""
        return dataclasses.replace(
            self.particle,
            density_kg_m3=case.density_kg_m3,
            friction_deg=case.friction_deg,
            young_pa=case.young_pa if case.young_pa is not None else self.particle.young_pa,
            **self.parameters.material_overrides(values),
        )

    def shear_test(
        self,
        case: MoistureCase,
        normal_stress_kpa: float,
        values: Mapping[str, float],
        packing: Packing | None = None,
    ) -> ShearTest:
        """The exact backend input for one load of one moisture content and candidate."""
        return ShearTest(
            particle=self.particle_for(case, values),
            normal_stress_kpa=float(normal_stress_kpa),
            wall=self.wall,
            box=self.box,
            fidelity=self.fidelity,
            effects=self.effects,
            damping=self.damping,
            timestep_s=case.timestep_s if self.backend.timestep == "lab" else None,
            seed=self.backend.seed,
            threads=self.backend.threads,
            packing=packing,
        )

    def shear_tests(self, case: MoistureCase, values: Mapping[str, float]) -> list[ShearTest]:
        """One test per lab load of ``case``, in order of normal stress."""
        return [self.shear_test(case, p.normal_stress_kpa, values) for p in case.points]

    # ------------------------------------------------------------------ identity
    def spec(self) -> dict[str, Any]:
        """Everything that changes results, as canonical JSON-able data.

        Lab data are inlined (no file paths). Left out because they may change
        between runs without changing any result: storage_url, executor,
        optimizer.budget, backend.timeout_s, backend.threads, description.
        """
        particle = {
            k: getattr(self.particle, k)
            for k in ("diameter_mm", "diameter_std_mm", "young_pa", "stiffness_ratio", "alpha_kr", "alpha_ktw")
        }
        optimizer = dataclasses.asdict(self.optimizer)
        optimizer.pop("budget")
        return {
            "spec_version": SPEC_VERSION,
            "name": self.name,
            "material": particle,
            "wall": dataclasses.asdict(self.wall),
            "apparatus": {
                **dataclasses.asdict(self.box),
                "shear_speed_mm_s": self.shear_speed_mm_s,
                "shear_distance_mm": self.shear_distance_mm,
                "damping": self.damping,
            },
            "moistures": [c.to_dict() for c in self.moistures],
            "parameters": self.parameters.to_dict(),
            "objective": self.objective,
            "optimizer": optimizer,
            "backend": {
                "name": self.backend.name,
                "fidelity": dataclasses.asdict(self.fidelity),
                "options": _jsonable(self.backend.options),
                "seed": self.backend.seed,
                "timestep": self.backend.timestep,
            },
            "effects": dataclasses.asdict(self.effects),
            "model": CONTACT_MODEL,
            "young_modulus_moisture": None
            if self.young_modulus_moisture is None
            else dataclasses.asdict(self.young_modulus_moisture),
        }

    def spec_json(self) -> str:
        return json.dumps(self.spec(), sort_keys=True, separators=(",", ":"))

    def spec_hash(self) -> str:
        return hashlib.sha256(self.spec_json().encode()).hexdigest()[:32]

    # ------------------------------------------------------------------ variants
    _OPTIMIZER_KEYS = ("initial_points", "budget", "acquisition", "batch_size")
    _EXECUTOR_KEYS = ("workers", "address")

    def with_overrides(self, **kw: Any) -> "Study":
        """A copy with fields replaced; ``None`` values are ignored.

        Accepts Study fields (``storage_url=...``, ``executor=...``) and the
        shortcuts ``budget``, ``initial_points``, ``acquisition``,
        ``batch_size`` (optimizer), ``workers``, ``address`` (executor),
        ``fidelity`` (a preset name, a mapping or a Fidelity).
        """
        kw = {k: v for k, v in kw.items() if v is not None}
        top: dict[str, Any] = {}
        opt: dict[str, Any] = {}
        exe: dict[str, Any] = {}
        backend: dict[str, Any] = {}
        fields = {f.name for f in dataclasses.fields(Study)}
        for key, value in kw.items():
            if key in self._OPTIMIZER_KEYS:
                opt[key] = value
            elif key in self._EXECUTOR_KEYS:
                exe[key] = value
            elif key == "fidelity":
                backend["fidelity"] = _check_fidelity(fidelity_mod.resolve(value, where="--fidelity"), "--fidelity")
            elif key in fields:
                top[key] = value
            else:
                choices = sorted(fields | set(self._OPTIMIZER_KEYS) | set(self._EXECUTOR_KEYS) | {"fidelity"})
                raise StudyError(f"unknown study override '{key}'{_hint(key, choices)}")
        if opt:
            merged = {**dataclasses.asdict(self.optimizer), **opt}
            top["optimizer"] = _parse_optimizer(_Ctx("override"), merged, "optimizer")
        if exe:
            merged = {**dataclasses.asdict(self.executor), **exe}
            top["executor"] = _parse_executor(_Ctx("override"), merged, "executor")
        if backend:
            top["backend"] = dataclasses.replace(self.backend, **backend)
        if "storage_url" in top:
            top["storage_url"] = _resolve_storage(_Ctx("override"), top["storage_url"], Path.cwd(), "storage")
        return dataclasses.replace(self, **top)


# --------------------------------------------------------------------------- loading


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
    if not p.is_file():
        raise StudyError(f"{label}: study file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyError(f"{label}: cannot read the study file: {exc}") from exc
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


# --------------------------------------------------------------------------- validation helpers


class _Ctx:
    """The file label every message starts with."""

    def __init__(self, label: str) -> None:
        self.label = label

    def at(self, path: str) -> str:
        return f"{self.label}: {path}" if path else self.label

    def fail(self, path: str, msg: str) -> StudyError:
        return StudyError(f"{self.at(path)} {msg}")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _hint(word: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    if close:
        return f"; did you mean '{close[0]}'?"
    return f"; expected one of {', '.join(choices)}"


def _type_name(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"{type(value).__name__} {value!r}"


def _mapping(
    ctx: _Ctx,
    node: Any,
    path: str,
    allowed: Iterable[str],
    required: Iterable[str] = (),
    hints: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    allowed = list(allowed)
    if not isinstance(node, dict):
        what = f"a mapping with keys {', '.join(allowed)}"
        raise StudyError(f"{ctx.at(path) if path else ctx.label + ': the top level'} must be {what}, got {_type_name(node)}")
    for key in node:
        if not isinstance(key, str):
            raise ctx.fail(path, f"has a key {key!r} that is not a name; keys are {', '.join(allowed)}")
        if key not in allowed:
            if hints and key in hints:
                raise StudyError(f"{ctx.label}: {_join(path, key)} is not allowed here; {hints[key]}")
            raise StudyError(f"{ctx.label}: unknown key {_join(path, key)}{_hint(key, allowed)}")
    for key in required:
        if key not in node or node[key] is None:
            raise StudyError(f"{ctx.label}: {_join(path, key)} is required but missing")
    return node


def _num(ctx: _Ctx, value: Any, path: str, **kw: Any) -> float:
    return parse_number(value, ctx.at(path), **kw)  # type: ignore[return-value]


def _opt_num(ctx: _Ctx, node: Mapping[str, Any], key: str, path: str, default: Any, **kw: Any) -> Any:
    if key not in node or node[key] is None:
        return default
    return parse_number(node[key], ctx.at(_join(path, key)), **kw)


def _int(ctx: _Ctx, value: Any, path: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
        isinstance(value, float) and not (math.isfinite(value) and value.is_integer())
    ):
        raise ctx.fail(path, f"must be an integer, got {_type_name(value)}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise ctx.fail(path, f"must be >= {minimum}, got {v}")
    return v


def _bool(ctx: _Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.fail(path, f"must be true or false, got {_type_name(value)}")
    return value


def _str(ctx: _Ctx, value: Any, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.fail(path, f"must be a non-empty string, got {_type_name(value)}")
    return value.strip()


def _choice(ctx: _Ctx, value: Any, path: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    if not isinstance(value, str):
        raise ctx.fail(path, f"must be one of {', '.join(choices)}, got {_type_name(value)}")
    if value not in choices:
        same_case = [c for c in choices if c.lower() == value.lower()]
        close = same_case or difflib.get_close_matches(value, choices, n=1, cutoff=0.6)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ctx.fail(path, f"must be one of {', '.join(choices)}, got '{value}'{hint}")
    return value


def _list(ctx: _Ctx, value: Any, path: str) -> list:
    if not isinstance(value, list):
        raise ctx.fail(path, f"must be a list, got {_type_name(value)}")
    return value


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True))


# --------------------------------------------------------------------------- sections

TOP_KEYS = (
    "name", "description", "material", "wall", "apparatus", "lab", "parameters",
    "objective", "optimizer", "backend", "executor", "storage", "effects",
)  # fmt: skip
TOP_REQUIRED = ("name", "material", "lab", "parameters", "backend")
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

MATERIAL_KEYS = ("diameter_mm", "diameter_std_mm", "young_pa", "stiffness_ratio", "alpha_kr", "alpha_ktw")
MATERIAL_HINTS = {
    "density_kg_m3": "the particle density is set per moisture content in the lab data (particle_density_kg_m3)",
    "friction_deg": "the particle friction angle is set per moisture content in the lab data (particle_friction_angle_deg)",
    **{k: "bond strengths are calibrated: give their range under parameters" for k in ("cohesion_normal_pa", "cohesion_shear_pa", "cohesion_pa")},
    **{k: "resistance coefficients are calibrated: give their range under parameters" for k in ("eta_roll", "eta_twist", "eta")},
}  # fmt: skip
WALL_KEYS = ("density_kg_m3", "young_pa", "stiffness_ratio", "friction_deg")
APPARATUS_KEYS = (
    "length_mm", "width_mm", "lower_height_mm", "upper_height_mm",
    "shear_speed_mm_s", "shear_distance_mm", "damping",
)  # fmt: skip
LAB_KEYS = ("materials", "shear_strength", "moisture_pct", "moistures")
INLINE_KEYS = ("moisture_pct", "particle_density_kg_m3", "particle_friction_angle_deg", "timestep_us", "points")
POINT_KEYS = ("normal_stress_kpa", "tau_kpa")
PARAMETER_KEYS = COHESION_TIED + COHESION_UNTIED + ETA_TIED + ETA_UNTIED + ("tie_cohesion", "tie_eta")
DIMENSION_KEYS = ("low", "high", "scale")
OPTIMIZER_KEYS = tuple(f.name for f in dataclasses.fields(OptimizerSpec))
BACKEND_KEYS = ("name", "fidelity", "options", "timeout_s", "seed", "threads", "timestep")
EXECUTOR_KEYS = ("kind", "workers", "address")
EFFECTS_KEYS = tuple(f.name for f in dataclasses.fields(Effects)) + ("young_modulus_moisture",)
YOUNG_KEYS = ("reference_pct", "slope_pa_per_pct")


def _build(data: Any, *, base_dir: Path, label: str, path: Path | None) -> Study:
    ctx = _Ctx(label)
    if data is None:
        raise StudyError(f"{label}: the file is empty; expected a mapping with keys {', '.join(TOP_REQUIRED)}, ...")
    top = _mapping(ctx, data, "", TOP_KEYS, TOP_REQUIRED)

    name = _str(ctx, top["name"], "name")
    if not NAME_RE.match(name):
        raise ctx.fail("name", f"must hold only letters, digits, '.', '_' and '-', got '{name}'")
    description = "" if top.get("description") is None else str(top["description"])

    particle = _parse_material(ctx, top["material"])
    wall = _parse_wall(ctx, top.get("wall"))
    box, speed, distance, damping = _parse_apparatus(ctx, top.get("apparatus"))
    effects, young = _parse_effects(ctx, top.get("effects"))
    cases = _parse_lab(ctx, top["lab"], base_dir)
    if young is not None:
        cases = _apply_young(ctx, cases, young, particle.young_pa)
    parameters = _parse_parameters(ctx, top["parameters"])
    objective = _choice(ctx, top.get("objective", "mean"), "objective", OBJECTIVES)
    optimizer = _parse_optimizer(ctx, top.get("optimizer"), "optimizer")
    backend = _parse_backend(ctx, top["backend"])
    executor = _parse_executor(ctx, top.get("executor"), "executor")
    if top.get("storage") is None:
        stem = path.stem if path is not None else name
        storage_url = f"sqlite:///{(base_dir / f'{stem}.db').resolve()}"
    else:
        storage_url = _resolve_storage(ctx, top["storage"], base_dir, "storage")

    return Study(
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
    )


def _parse_material(ctx: _Ctx, node: Any) -> ParticleMaterial:
    p = "material"
    m = _mapping(ctx, node, p, MATERIAL_KEYS, ("diameter_mm", "young_pa", "stiffness_ratio"), MATERIAL_HINTS)
    d = _num(ctx, m["diameter_mm"], f"{p}.diameter_mm", positive=True)
    std = _opt_num(ctx, m, "diameter_std_mm", p, 0.0, nonnegative=True)
    if not std < d / 2:
        raise ctx.fail(f"{p}.diameter_std_mm", f"must be < diameter_mm / 2 = {d / 2:g}, got {std:g}")
    defaults = ParticleMaterial()
    return ParticleMaterial(
        diameter_mm=d,
        diameter_std_mm=std,
        young_pa=_num(ctx, m["young_pa"], f"{p}.young_pa", positive=True),
        stiffness_ratio=_num(ctx, m["stiffness_ratio"], f"{p}.stiffness_ratio", positive=True),
        alpha_kr=_opt_num(ctx, m, "alpha_kr", p, defaults.alpha_kr, nonnegative=True),
        alpha_ktw=_opt_num(ctx, m, "alpha_ktw", p, defaults.alpha_ktw, nonnegative=True),
        cohesion_normal_pa=0.0,
        cohesion_shear_pa=0.0,
        eta_roll=0.0,
        eta_twist=0.0,
    )


def _angle(ctx: _Ctx, value: Any, path: str) -> float:
    a = _num(ctx, value, path, nonnegative=True)
    if not a < 90:
        raise ctx.fail(path, f"must be an angle in degrees below 90, got {a:g}")
    return a


def _parse_wall(ctx: _Ctx, node: Any) -> WallMaterial:
    p = "wall"
    if node is None:
        return WallMaterial()
    w = _mapping(ctx, node, p, WALL_KEYS)
    d = WallMaterial()
    return WallMaterial(
        density_kg_m3=_opt_num(ctx, w, "density_kg_m3", p, d.density_kg_m3, positive=True),
        young_pa=_opt_num(ctx, w, "young_pa", p, d.young_pa, positive=True),
        stiffness_ratio=_opt_num(ctx, w, "stiffness_ratio", p, d.stiffness_ratio, positive=True),
        friction_deg=d.friction_deg if w.get("friction_deg") is None else _angle(ctx, w["friction_deg"], f"{p}.friction_deg"),
    )


def _parse_apparatus(ctx: _Ctx, node: Any) -> tuple[BoxGeometry, float | None, float | None, float]:
    p = "apparatus"
    if node is None:
        return BoxGeometry(), None, None, 0.5
    a = _mapping(ctx, node, p, APPARATUS_KEYS)
    d = BoxGeometry()
    box = BoxGeometry(
        length_mm=_opt_num(ctx, a, "length_mm", p, d.length_mm, positive=True),
        width_mm=_opt_num(ctx, a, "width_mm", p, d.width_mm, positive=True),
        lower_height_mm=_opt_num(ctx, a, "lower_height_mm", p, d.lower_height_mm, positive=True),
        upper_height_mm=_opt_num(ctx, a, "upper_height_mm", p, d.upper_height_mm, positive=True),
    )
    speed = _opt_num(ctx, a, "shear_speed_mm_s", p, None, positive=True)
    distance = _opt_num(ctx, a, "shear_distance_mm", p, None, positive=True)
    damping = _opt_num(ctx, a, "damping", p, 0.5, nonnegative=True)
    if not damping < 1:
        raise ctx.fail(f"{p}.damping", f"must be in [0, 1) (Cundall's lambda_d, Eq. 24), got {damping:g}")
    return box, speed, distance, damping


def _parse_effects(ctx: _Ctx, node: Any) -> tuple[Effects, YoungModulusMoisture | None]:
    p = "effects"
    if node is None:
        return Effects(), None
    e = _mapping(ctx, node, p, EFFECTS_KEYS)
    d = Effects()
    kw: dict[str, Any] = {}
    if e.get("bond_reformation") is not None:
        kw["bond_reformation"] = _bool(ctx, e["bond_reformation"], f"{p}.bond_reformation")
    if e.get("rolling_resistance_unbonded") is not None:
        kw["rolling_resistance_unbonded"] = _bool(ctx, e["rolling_resistance_unbonded"], f"{p}.rolling_resistance_unbonded")
    if e.get("rolling_stiffness_basis") is not None:
        kw["rolling_stiffness_basis"] = _choice(ctx, e["rolling_stiffness_basis"], f"{p}.rolling_stiffness_basis", ("ks", "kn"))
    if e.get("twist_limit_basis") is not None:
        kw["twist_limit_basis"] = _choice(ctx, e["twist_limit_basis"], f"{p}.twist_limit_basis", ("normal", "shear"))
    if e.get("wall_friction_deg") is not None:
        kw["wall_friction_deg"] = _angle(ctx, e["wall_friction_deg"], f"{p}.wall_friction_deg")
    kw["consolidation_cohesion"] = _opt_num(ctx, e, "consolidation_cohesion", p, d.consolidation_cohesion, nonnegative=True)
    young = None
    if e.get("young_modulus_moisture") is not None:
        yp = f"{p}.young_modulus_moisture"
        y = _mapping(ctx, e["young_modulus_moisture"], yp, YOUNG_KEYS, YOUNG_KEYS)
        young = YoungModulusMoisture(
            reference_pct=_num(ctx, y["reference_pct"], f"{yp}.reference_pct", nonnegative=True),
            slope_pa_per_pct=_num(ctx, y["slope_pa_per_pct"], f"{yp}.slope_pa_per_pct"),
        )
    return Effects(**kw), young


def _apply_young(
    ctx: _Ctx, cases: tuple[MoistureCase, ...], young: YoungModulusMoisture, base_pa: float
) -> tuple[MoistureCase, ...]:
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


# ------------------------------------------------------------------ lab data


def _moisture_value(ctx: _Ctx, value: Any, path: str) -> float:
    x = _num(ctx, value, path, nonnegative=True)
    if not x < 100:
        raise ctx.fail(path, f"must be a moisture content in % below 100, got {x:g}")
    return x


def _friction(ctx: _Ctx, value: Any, path: str) -> float:
    return _angle(ctx, value, path)


def _parse_lab(ctx: _Ctx, node: Any, base_dir: Path) -> tuple[MoistureCase, ...]:
    p = "lab"
    lab = _mapping(ctx, node, p, LAB_KEYS)
    inline = lab.get("moistures") is not None
    files = [k for k in ("materials", "shear_strength") if lab.get(k) is not None]
    if inline and files:
        raise ctx.fail(p, f"gives both inline moistures and CSV file(s) ({', '.join(files)}); use one or the other")
    if not inline and not files:
        raise ctx.fail(p, "needs the lab data: either materials + shear_strength (CSV paths) or an inline moistures list")
    if inline:
        cases = _parse_inline(ctx, lab["moistures"], f"{p}.moistures")
    else:
        for k in ("materials", "shear_strength"):
            if lab.get(k) is None:
                raise StudyError(f"{ctx.label}: {p}.{k} is required but missing (a CSV path relative to the study file)")
        cases = _parse_csvs(ctx, lab, base_dir, subset=lab.get("moisture_pct") is not None)
    if lab.get("moisture_pct") is not None:
        cases = _select(ctx, cases, lab["moisture_pct"], f"{p}.moisture_pct")
    else:
        _require_points(ctx, cases, ctx.at(f"{p}.shear_strength ({lab.get('shear_strength')})"))
    return tuple(sorted(cases, key=lambda c: c.moisture_pct))


def _case(ctx: _Ctx, path: str, row: Mapping[str, Any], points: tuple[LabPoint, ...], sep: str = ".") -> MoistureCase:
    ts = row.get("timestep_us")
    timestep_s = None if ts is None else _num(ctx, ts, f"{path}{sep}timestep_us", positive=True) / 1e6
    return MoistureCase(
        moisture_pct=_moisture_value(ctx, row["moisture_pct"], f"{path}{sep}moisture_pct"),
        density_kg_m3=_num(ctx, row["particle_density_kg_m3"], f"{path}{sep}particle_density_kg_m3", positive=True),
        friction_deg=_friction(ctx, row["particle_friction_angle_deg"], f"{path}{sep}particle_friction_angle_deg"),
        timestep_s=timestep_s,
        points=points,
    )


def _check_duplicates(ctx: _Ctx, cases: list[MoistureCase], path: str, labels: list[str]) -> None:
    for i, a in enumerate(cases):
        for j in range(i):
            if same_moisture(a.moisture_pct, cases[j].moisture_pct):
                raise ctx.fail(
                    path,
                    f"gives moisture_pct {a.moisture_pct:g} twice ({labels[j]} and {labels[i]}); each moisture content once",
                )


def _parse_inline(ctx: _Ctx, node: Any, path: str) -> list[MoistureCase]:
    items = _list(ctx, node, path)
    if not items:
        raise ctx.fail(path, "must hold at least one moisture content, got an empty list")
    cases = []
    for i, item in enumerate(items):
        ip = f"{path}[{i}]"
        m = _mapping(ctx, item, ip, INLINE_KEYS, ("moisture_pct", "particle_density_kg_m3", "particle_friction_angle_deg", "points"))
        pts_node = _list(ctx, m["points"], f"{ip}.points")
        if not pts_node:
            raise ctx.fail(f"{ip}.points", "must hold at least one measured point, got an empty list (a moisture without lab data)")
        pairs = []
        for k, pt in enumerate(pts_node):
            pp = f"{ip}.points[{k}]"
            pm = _mapping(ctx, pt, pp, POINT_KEYS, POINT_KEYS)
            pairs.append(
                (
                    _num(ctx, pm["normal_stress_kpa"], f"{pp}.normal_stress_kpa", positive=True),
                    _num(ctx, pm["tau_kpa"], f"{pp}.tau_kpa", positive=True),
                )
            )
        cases.append(_case(ctx, ip, m, make_points(pairs, ctx.at(f"{ip}.points"))))
    _check_duplicates(ctx, cases, path, [f"[{i}]" for i in range(len(cases))])
    return cases


def _csv_path(ctx: _Ctx, value: Any, path: str, base_dir: Path) -> Path:
    text = _str(ctx, value, path)
    p = Path(text).expanduser()
    return p if p.is_absolute() else base_dir / p


def _parse_csvs(ctx: _Ctx, lab: Mapping[str, Any], base_dir: Path, subset: bool) -> list[MoistureCase]:
    """Cases from the two CSV files.

    Shear-strength rows of a moisture absent from the materials file are an
    error unless ``lab.moisture_pct`` picks a subset (then only the picked
    moistures must be complete).
    """
    mat_path = _csv_path(ctx, lab["materials"], "lab.materials", base_dir)
    shear_path = _csv_path(ctx, lab["shear_strength"], "lab.shear_strength", base_dir)
    mat_where = ctx.at(f"lab.materials ({lab['materials']})")
    shear_where = ctx.at(f"lab.shear_strength ({lab['shear_strength']})")
    materials = load_materials_csv(mat_path, mat_where)
    groups = group_points(load_shear_strength_csv(shear_path, shear_where), shear_where)

    cases: list[MoistureCase] = []
    labels: list[str] = []
    for row in materials:
        x = row["moisture_pct"]
        pairs = next((pts for m, pts in groups if same_moisture(m, x)), None)
        points = () if pairs is None else make_points(pairs, f"{shear_where}: moisture_pct {x:g}")
        cases.append(_case(ctx, f"lab.materials ({lab['materials']}) row of moisture {x:g}:", row, points, sep=" "))
        labels.append(f"moisture {x:g}")
    _check_duplicates(ctx, cases, f"lab.materials ({lab['materials']})", labels)
    orphans = [m for m, _ in groups if not any(same_moisture(m, c.moisture_pct) for c in cases)]
    if orphans and not subset:
        raise StudyError(
            f"{shear_where}: moisture_pct {', '.join(f'{m:g}' for m in orphans)} has shear-strength rows but no row "
            f"in lab.materials ({lab['materials']}); add its density, friction angle and time step there"
        )
    return cases


def _select(ctx: _Ctx, cases: list[MoistureCase], node: Any, path: str) -> list[MoistureCase]:
    wanted = node if isinstance(node, list) else [node]
    if not wanted:
        raise ctx.fail(path, "must list at least one moisture content, got an empty list")
    have = ", ".join(f"{c.moisture_pct:g}" for c in sorted(cases, key=lambda c: c.moisture_pct))
    chosen: list[MoistureCase] = []
    for i, v in enumerate(wanted):
        ip = f"{path}[{i}]" if isinstance(node, list) else path
        x = _num(ctx, v, ip, nonnegative=True)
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


def _require_points(ctx: _Ctx, cases: Iterable[MoistureCase], where: str) -> None:
    for c in cases:
        if not c.points:
            raise StudyError(
                f"{where}: moisture_pct {c.moisture_pct:g} has no shear-strength rows (a moisture without lab data); "
                f"add its rows or leave it out with lab.moisture_pct"
            )


# ------------------------------------------------------------------ parameters, optimiser, backend


def _parse_dimension(ctx: _Ctx, name: str, node: Any, path: str) -> Dimension | float:
    if not isinstance(node, dict):
        if isinstance(node, (int, float, str)) and not isinstance(node, bool):
            return _num(ctx, node, path, nonnegative=True)
        raise ctx.fail(path, f"must be a range {{low: ..., high: ..., scale: log|linear}} or a fixed number, got {_type_name(node)}")
    d = _mapping(ctx, node, path, DIMENSION_KEYS, ("low", "high"))
    low = _num(ctx, d["low"], f"{path}.low", nonnegative=True)
    high = _num(ctx, d["high"], f"{path}.high", nonnegative=True)
    scale = _choice(ctx, d.get("scale", "linear"), f"{path}.scale", SCALES)
    if not low < high:
        raise ctx.fail(path, f"needs low < high, got low {low:g} >= high {high:g}")
    if scale == "log" and not low > 0:
        raise ctx.fail(f"{path}.low", f"must be > 0 on a log scale, got {low:g}; raise it or use scale: linear")
    return Dimension(name, low, high, scale)


def _parse_parameters(ctx: _Ctx, node: Any) -> ParameterSpace:
    p = "parameters"
    m = _mapping(ctx, node, p, PARAMETER_KEYS)
    tie_c = True if m.get("tie_cohesion") is None else _bool(ctx, m["tie_cohesion"], f"{p}.tie_cohesion")
    tie_e = True if m.get("tie_eta") is None else _bool(ctx, m["tie_eta"], f"{p}.tie_eta")
    dims: list[Dimension] = []
    fixed: list[tuple[str, float]] = []
    for tied, tied_names, untied_names, flag in (
        (tie_c, COHESION_TIED, COHESION_UNTIED, "tie_cohesion"),
        (tie_e, ETA_TIED, ETA_UNTIED, "tie_eta"),
    ):
        use, other = (tied_names, untied_names) if tied else (untied_names, tied_names)
        for name in other:
            if name in m:
                raise ctx.fail(
                    _join(p, name),
                    f"is only used with {flag}: {'false' if tied else 'true'}; "
                    f"with {flag}: {'true' if tied else 'false'} give {' and '.join(use)}",
                )
        for name in use:
            if m.get(name) is None:
                raise StudyError(
                    f"{ctx.label}: {p}.{name} is required but missing "
                    f"(a range {{low: ..., high: ..., scale: log|linear}} or a fixed number)"
                )
            v = _parse_dimension(ctx, name, m[name], f"{p}.{name}")
            if isinstance(v, Dimension):
                dims.append(v)
            else:
                fixed.append((name, v))
    if not dims:
        raise ctx.fail(p, "fixes every parameter; give at least one a range {low: ..., high: ...} to calibrate")
    return ParameterSpace(tuple(dims), tie_cohesion=tie_c, tie_eta=tie_e, fixed=tuple(fixed))


def _parse_optimizer(ctx: _Ctx, node: Any, p: str) -> OptimizerSpec:
    if node is None:
        return OptimizerSpec()
    o = _mapping(ctx, node, p, OPTIMIZER_KEYS)
    d = OptimizerSpec()
    kw: dict[str, Any] = {}
    for key, minimum in (("initial_points", 1), ("budget", 1), ("seed", 0), ("batch_size", 1)):
        if o.get(key) is not None:
            kw[key] = _int(ctx, o[key], f"{p}.{key}", minimum)
    if o.get("acquisition") is not None:
        kw["acquisition"] = _choice(ctx, o["acquisition"], f"{p}.acquisition", ACQUISITIONS)
    if o.get("initial_point_generator") is not None:
        if o["initial_point_generator"] == "random":
            raise ctx.fail(
                f"{p}.initial_point_generator",
                "is 'random', which does not continue its sequence on resume; use lhs (the default), sobol, halton, hammersly or grid",
            )
        kw["initial_point_generator"] = _choice(
            ctx, o["initial_point_generator"], f"{p}.initial_point_generator", INITIAL_POINT_GENERATORS
        )
    return dataclasses.replace(d, **kw)


def _check_fidelity(fid: Fidelity, where: str) -> Fidelity:
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(Fidelity):
        if f.name == "name":
            continue
        v = getattr(fid, f.name)
        fw = f"{where}.{f.name}"
        if f.name == "deposit_max_steps":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or v < 1:
                raise StudyError(f"{fw} must be an integer >= 1, got {v!r}")
            changes[f.name] = int(v)
        else:
            changes[f.name] = parse_number(v, fw, positive=True)
    return dataclasses.replace(fid, **changes)


def _parse_backend(ctx: _Ctx, node: Any) -> BackendSpec:
    p = "backend"
    b = _mapping(ctx, node, p, BACKEND_KEYS, ("fidelity",))
    name = _choice(ctx, b.get("name", "dem"), f"{p}.name", sorted(available_backends()))
    fid = _check_fidelity(fidelity_mod.resolve(b["fidelity"], where=ctx.at(f"{p}.fidelity")), ctx.at(f"{p}.fidelity"))
    options = {} if b.get("options") is None else b["options"]
    if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
        raise ctx.fail(f"{p}.options", f"must be a mapping of option names to values, got {_type_name(options)}")
    try:
        options = _jsonable(options)
    except (TypeError, ValueError) as exc:
        raise ctx.fail(f"{p}.options", f"must hold plain values (numbers, strings, lists, mappings): {exc}") from exc
    d = BackendSpec()
    return BackendSpec(
        name=name,
        fidelity=fid,
        options=options,
        timeout_s=_opt_num(ctx, b, "timeout_s", p, d.timeout_s, positive=True),
        seed=d.seed if b.get("seed") is None else _int(ctx, b["seed"], f"{p}.seed", 0),
        threads=d.threads if b.get("threads") is None else _int(ctx, b["threads"], f"{p}.threads", 1),
        timestep=_choice(ctx, b.get("timestep", d.timestep), f"{p}.timestep", TIMESTEP_SOURCES),
    )


def _parse_executor(ctx: _Ctx, node: Any, p: str) -> ExecutorSpec:
    if node is None:
        return ExecutorSpec()
    e = _mapping(ctx, node, p, EXECUTOR_KEYS)
    kind = _choice(ctx, e.get("kind", "local"), f"{p}.kind", EXECUTORS)
    workers = None if e.get("workers") is None else _int(ctx, e["workers"], f"{p}.workers", 1)
    address = None if e.get("address") is None else _str(ctx, e["address"], f"{p}.address")
    if address is not None and kind != "dask":
        raise ctx.fail(f"{p}.address", "is only used with kind: dask; remove it or set kind: dask")
    return ExecutorSpec(kind=kind, workers=workers, address=address)


def _resolve_storage(ctx: _Ctx, value: Any, base_dir: Path, path: str) -> str:
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    text = _str(ctx, value, path)
    try:
        url = make_url(text)
    except ArgumentError:
        raise ctx.fail(path, f"must be an SQLAlchemy URL such as sqlite:///calib.db, got '{text}'") from None
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:" and not url.database.startswith("file:"):
        db = Path(url.database).expanduser()
        if not db.is_absolute():
            db = (base_dir / db).resolve()
            url = url.set(database=str(db))
            return url.render_as_string(hide_password=False)
    return text
