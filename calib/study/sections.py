"""The section parsers of a study file, and the tables they read.

Each plain-valued section is a table of :class:`~calib.study.toolkit.Field`
rows (``MATERIAL_FIELDS``, ``WALL_FIELDS``, ...): the parser reads it with
:func:`~calib.study.toolkit.read_fields` and :mod:`calib.study.schema` turns
it into the published JSON Schema. The lab section lives in
:mod:`calib.study.lab_section`, the checks that need several sections at
once (can this sample be deposited?) in :mod:`calib.study.physics`.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from pathlib import Path
from typing import Any

from calib import fidelity as fidelity_mod
from calib.addresses import executor_address_problem
from calib.envelope import OBJECTIVES
from calib.errors import BackendError, StudyError
from calib.lab import MoistureCase, same_moisture
from calib.shear import BoxGeometry, Effects, ParticleMaterial, WallMaterial
from calib.study.specs import (
    ACQUISITIONS,
    COHESION_TIED,
    COHESION_UNTIED,
    ETA_TIED,
    ETA_UNTIED,
    EXECUTORS,
    INITIAL_POINT_GENERATORS,
    PEAK_STATISTICS,
    SCALES,
    SURROGATES,
    THREADS_AUTO,
    VALIDATION_SEED_OFFSET,
    TIMESTEP_SOURCES,
    BackendSpec,
    Dimension,
    ExecutorSpec,
    OptimizerSpec,
    ParameterSpace,
    PeakSpec,
    RefineSpec,
    ValidationSpec,
    YoungModulusMoisture,
)
from calib.study.toolkit import (
    Ctx,
    Field,
    choice,
    join,
    jsonable,
    num,
    read_fields,
    string,
    type_name,
)

# --------------------------------------------------------------------------- tables

TOP_KEYS = (
    "name", "description", "material", "wall", "apparatus", "lab", "parameters",
    "objective", "optimizer", "backend", "executor", "storage", "effects", "peak", "validation",
)  # fmt: skip
TOP_REQUIRED = ("name", "material", "lab", "parameters", "backend")
#: a study's name: any text of 1-255 characters (unicode, spaces, punctuation) without control
#: characters or path separators (surrounding spaces are stripped, as in every string field); it keys the
#: study in the store and may name a folder
NAME_MAX = 255
NAME_RE = re.compile(r"^[^\x00-\x1f\x7f-\x9f/\\\u2028\u2029]+$")

MATERIAL_FIELDS = (
    Field("diameter_mm", "number", "mean particle diameter d [mm] (sieve analysis)", required=True, positive=True),
    Field("diameter_std_mm", "number", "standard deviation of the normal diameter distribution [mm], < diameter_mm / 2",
          nonnegative=True),
    Field("young_pa", "number", "particle Young's modulus E [Pa] (contact stiffness, Eq. 23)", required=True, positive=True),
    Field("stiffness_ratio", "number", "ks / kn, the paper's nu", required=True, positive=True),
    Field("alpha_kr", "number", "rolling stiffness coefficient (Eq. 15); 0 only with eta_roll fixed at 0", nonnegative=True),
    Field("alpha_ktw", "number", "twisting stiffness coefficient (Eq. 16); 0 only with eta_twist fixed at 0", nonnegative=True),
)  # fmt: skip
MATERIAL_HINTS = {
    "density_kg_m3": "the particle density is set per moisture content in the lab data (particle_density_kg_m3)",
    "friction_deg": "the particle friction angle is set per moisture content in the lab data (particle_friction_angle_deg)",
    **{k: "bond strengths are calibrated: give their range under parameters" for k in ("cohesion_normal_pa", "cohesion_shear_pa", "cohesion_pa")},
    **{k: "resistance coefficients are calibrated: give their range under parameters" for k in ("eta_roll", "eta_twist", "eta")},
}  # fmt: skip
WALL_FIELDS = (
    Field("density_kg_m3", "number", "wall density [kg/m^3] (steel: 7750)", positive=True),
    Field("young_pa", "number", "wall Young's modulus [Pa] (steel: 200e9)", positive=True),
    Field("stiffness_ratio", "number", "wall ks / kn", positive=True),
    Field("friction_deg", "angle", "particle-wall friction angle [deg]"),
)
APPARATUS_FIELDS = (
    Field("length_mm", "number", "inner box length along the shear direction [mm]", positive=True),
    Field("width_mm", "number", "inner box width [mm]", positive=True),
    Field("lower_height_mm", "number", "height of the lower half; the shear plane is at its top [mm]", positive=True),
    Field("upper_height_mm", "number", "height of the upper half [mm]", positive=True),
    Field("shear_speed_mm_s", "number", "shear speed [mm/s] (default: the fidelity's)", positive=True),
    Field("shear_distance_mm", "number", "shear displacement [mm] (default: the fidelity's)", positive=True),
    Field("damping", "number", "Cundall's numerical damping lambda_d (Eq. 24), default 0.5", nonnegative=True,
          below=1.0, why="Cundall's lambda_d, Eq. 24"),
)
OPTIMIZER_FIELDS = (
    Field("initial_points", "integer", "space-filling candidates before the surrogate is fitted (<= budget)", minimum=1),
    Field("budget", "integer", "trials per moisture content", minimum=1),
    Field("acquisition", "choice", "acquisition function of the Gaussian-process optimiser", choices=ACQUISITIONS),
    Field("seed", "integer", "optimiser seed", minimum=0),
    Field("batch_size", "integer", "candidates proposed at a time per moisture content", minimum=1),
    Field("initial_point_generator", "choice", "space-filling design that continues on resume",
          choices=INITIAL_POINT_GENERATORS),
    Field("share_moistures", "boolean", "after its initial design, each moisture content's proposals come from one "
          "surrogate over moisture x parameters fitted on every moisture's settled trials (the parameters move "
          "smoothly with moisture); proposal k waits until every moisture has settled trials 0 .. k - batch_size"),
    Field("surrogate", "choice", "what the Gaussian process models after the initial design: objective (the "
          "objective itself, skopt's acquisition) or tau (tau at each load, the objective's expected improvement "
          "computed through it; with share_moistures over every moisture's trials)", choices=SURROGATES),
)
OPTIMIZER_OWN = ("refine",)  # read by _parse_refine
REFINE_FIELDS = (
    Field("trials", "integer", "trials per moisture content at the refine fidelity, after the search budget", minimum=1,
          required=True),
)
REFINE_OWN = ("fidelity",)  # a preset name or a mapping, read by calib.fidelity.resolve
BACKEND_FIELDS = (
    Field("timeout_s", "number", "time limit of one simulation [s]", positive=True),
    Field("seed", "integer", "sample seed (one sample per moisture content)", minimum=0),
    Field("threads", "integer", "engine threads per simulation (default 1), or auto: the cores the executor leaves each "
          "job (its machine's cores over its workers: one thread per job when the workers fill the cores)", minimum=1,
          choices=("auto",)),
    Field("replicates", "integer", "replicate samples per moisture content, each deposited once and shared by every "
          "candidate (seeds seed .. seed + replicates - 1); a trial is scored on the mean tau per load", minimum=1),
    Field("timestep", "choice", "lab: Table 1's time step per moisture; fidelity: the fidelity's factor of Eq. 23",
          choices=TIMESTEP_SOURCES),
    Field("shared_samples_moisture_pct", "number", "a moisture content of the study: every moisture runs on the samples "
          "deposited with this moisture's material (density, friction angle, time step), one deposition per seed for the "
          "whole study instead of one per moisture; each run still shears with its own moisture's material. Default: "
          "each moisture deposits its own (the paper's)"),
)
BACKEND_OWN = ("name", "fidelity", "options")  # read by _parse_backend itself
EXECUTOR_FIELDS = (
    Field("kind", "choice", "where the simulations run", choices=EXECUTORS),
    Field("workers", "integer", "worker processes (default: the number of cores)", minimum=1),
    Field("address", "string", "Dask scheduler address scheme://host:port of an existing cluster (kind: dask)"),
)
EFFECTS_FIELDS = (
    Field("bond_reformation", "boolean", "bonds form again on new contacts (Yade setCohesionOnNewContacts)"),
    Field("rolling_stiffness_basis", "choice", "ks (Eq. 15) or kn (ref. [12])", choices=("ks", "kn")),
    Field("twist_limit_basis", "choice", "normal (Eq. 20) or shear (ref. [12])", choices=("normal", "shear")),
    Field("wall_friction_deg", "angle", "particle-wall friction angle replacing the wall's [deg]"),
    Field("consolidation_cohesion", "number", "c [-]: at the end of loading each intact bond's normal and shear strengths [N] "
          "grow by c x its normal force [N] then (per bond area: c x the contact pressure under the applied load)",
          nonnegative=True),
    Field("rolling_resistance_unbonded", "boolean", "rolling/twisting resistance on unbonded contacts too (Yade always_use_moment_law)"),
    Field("deposit_friction_deg", "angle", "interparticle friction angle while depositing only [deg] (packing density: "
          "lower gives a denser sample); default the particle's"),
)  # fmt: skip
EFFECTS_OWN = ("young_modulus_moisture",)
YOUNG_FIELDS = (
    Field("reference_pct", "number", "moisture content at which young_pa applies [%]", required=True, nonnegative=True),
    Field("slope_pa_per_pct", "number", "change of young_pa per % of moisture [Pa/%]", required=True),
)
PARAMETER_FLAGS = (
    Field("tie_cohesion", "boolean", "sigma_coh = tau_coh (one parameter cohesion_pa), as in the paper"),
    Field("tie_eta", "boolean", "eta_r = eta_tw (one parameter eta), as in the paper"),
)
PARAMETER_NAMES = COHESION_TIED + COHESION_UNTIED + ETA_TIED + ETA_UNTIED
PARAMETER_DOCS = {
    "cohesion_pa": "bond strength sigma_coh = tau_coh [Pa] (Eqs. 10-11), with tie_cohesion: true",
    "cohesion_normal_pa": "normal bond strength sigma_coh [Pa], with tie_cohesion: false",
    "cohesion_shear_pa": "shear bond strength tau_coh [Pa], with tie_cohesion: false",
    "eta": "rolling and twisting resistance eta_r = eta_tw (Eqs. 19-20), with tie_eta: true",
    "eta_roll": "rolling resistance eta_r (Eq. 19), with tie_eta: false",
    "eta_twist": "twisting resistance eta_tw (Eq. 20), with tie_eta: false",
}
DIMENSION_FIELDS = (
    Field("low", "number", "lower bound of the searched range", required=True, nonnegative=True),
    Field("high", "number", "upper bound of the searched range", required=True, nonnegative=True),
    Field("scale", "choice", "search scale (default linear)", choices=SCALES),
)

#: the bound on optimizer.initial_points beyond the budget. The optimiser uses at
#: most `budget` initial points, but a study may plan a longer design than its
#: first budget (a later --budget continues the same design). skopt builds the
#: whole design up front, its maximin LHS comparing every pair of points, so a
#: design of 1e6 points exhausts memory: beyond this many, initial_points must
#: not exceed the budget.
INITIAL_POINTS_PLANNED_MAX = 100


# --------------------------------------------------------------------------- materials, box, effects


def parse_material(ctx: Ctx, node: Any) -> ParticleMaterial:
    p = "material"
    m = read_fields(ctx, node, p, MATERIAL_FIELDS, hints=MATERIAL_HINTS)
    d = m["diameter_mm"]
    std = m.get("diameter_std_mm", 0.0)
    if not std < d / 2:
        raise ctx.fail(f"{p}.diameter_std_mm", f"must be < diameter_mm / 2 = {d / 2:g}, got {std:g}")
    defaults = ParticleMaterial()
    return ParticleMaterial(
        diameter_mm=d,
        diameter_std_mm=std,
        young_pa=m["young_pa"],
        stiffness_ratio=m["stiffness_ratio"],
        alpha_kr=m.get("alpha_kr", defaults.alpha_kr),
        alpha_ktw=m.get("alpha_ktw", defaults.alpha_ktw),
        cohesion_normal_pa=0.0,
        cohesion_shear_pa=0.0,
        eta_roll=0.0,
        eta_twist=0.0,
    )


def parse_wall(ctx: Ctx, node: Any) -> WallMaterial:
    if node is None:
        return WallMaterial()
    return dataclasses.replace(WallMaterial(), **read_fields(ctx, node, "wall", WALL_FIELDS))


def parse_apparatus(ctx: Ctx, node: Any) -> tuple[BoxGeometry, float | None, float | None, float]:
    if node is None:
        return BoxGeometry(), None, None, 0.5
    a = read_fields(ctx, node, "apparatus", APPARATUS_FIELDS)
    box = dataclasses.replace(BoxGeometry(), **{k: a[k] for k in ("length_mm", "width_mm", "lower_height_mm", "upper_height_mm") if k in a})
    return box, a.get("shear_speed_mm_s"), a.get("shear_distance_mm"), a.get("damping", 0.5)


def parse_effects(ctx: Ctx, node: Any) -> tuple[Effects, YoungModulusMoisture | None]:
    p = "effects"
    if node is None:
        return Effects(), None
    e = read_fields(ctx, node, p, EFFECTS_FIELDS, extra=EFFECTS_OWN)
    young = None
    if e.get("young_modulus_moisture") is not None:
        y = read_fields(ctx, e.pop("young_modulus_moisture"), f"{p}.young_modulus_moisture", YOUNG_FIELDS)
        young = YoungModulusMoisture(**y)
    return Effects(**e), young


# --------------------------------------------------------------------------- parameters, optimiser


def _parse_dimension(ctx: Ctx, name: str, node: Any, path: str) -> Dimension | float:
    if not isinstance(node, dict):
        if isinstance(node, (int, float, str)) and not isinstance(node, bool):
            return num(ctx, node, path, nonnegative=True)
        raise ctx.fail(path, f"must be a range {{low: ..., high: ..., scale: log|linear}} or a fixed number, got {type_name(node)}")
    d = read_fields(ctx, node, path, DIMENSION_FIELDS)
    low, high, scale = d["low"], d["high"], d.get("scale", "linear")
    if not low < high:
        raise ctx.fail(path, f"needs low < high, got low {low:g} >= high {high:g}")
    if scale == "log" and not low > 0:
        raise ctx.fail(f"{path}.low", f"must be > 0 on a log scale, got {low:g}; raise it or use scale: linear")
    return Dimension(name, low, high, scale)


def parse_parameters(ctx: Ctx, node: Any) -> ParameterSpace:
    p = "parameters"
    m = read_fields(ctx, node, p, PARAMETER_FLAGS, extra=PARAMETER_NAMES)
    tie_c = m.get("tie_cohesion", True)
    tie_e = m.get("tie_eta", True)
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
                    join(p, name),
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


def parse_optimizer(ctx: Ctx, node: Any, p: str) -> OptimizerSpec:
    if node is None:
        return OptimizerSpec()
    if isinstance(node, dict) and node.get("initial_point_generator") == "random":
        raise ctx.fail(
            f"{p}.initial_point_generator",
            "is 'random', which does not continue its sequence on resume; use lhs (the default), sobol, halton, hammersly or grid",
        )
    values = read_fields(ctx, node, p, OPTIMIZER_FIELDS, extra=OPTIMIZER_OWN)
    if "refine" in values:
        values["refine"] = _parse_refine(ctx, values["refine"], f"{p}.refine")
    spec = dataclasses.replace(OptimizerSpec(), **values)
    check_initial_points(ctx, spec, p)
    return spec


def _parse_refine(ctx: Ctx, node: Any, p: str) -> RefineSpec:
    """``optimizer.refine: {fidelity: NAME_OR_MAPPING, trials: N}`` (both required)."""
    r = read_fields(ctx, node, p, REFINE_FIELDS, extra=REFINE_OWN)
    if r.get("fidelity") is None:
        raise StudyError(f"{ctx.label}: {p}.fidelity is required but missing (a fidelity preset with a larger "
                         f"box_scale than backend.fidelity's, or a mapping)")
    return RefineSpec(fidelity_mod.resolve(r["fidelity"], where=ctx.at(f"{p}.fidelity")), r["trials"])


def check_refine(ctx: Ctx, study: Any, where: Any, p: str = "optimizer.refine") -> None:
    """The refine fidelity is a larger box than the search's, and a sample forms and shears there.

    ``study``: the :class:`~calib.study.model.Study` being built; ``where``:
    the lab section's places of each moisture (for the time-step messages).
    """
    from calib.study import physics

    refine = study.optimizer.refine
    if refine is None:
        return
    search, large = study.fidelity, refine.fidelity
    if not large.box_scale > search.box_scale:
        raise ctx.fail(f"{p}.fidelity", f"has box_scale {large.box_scale:g}, not larger than backend.fidelity's "
                       f"{search.box_scale:g} ({search.name}); the refine trials correct the search on a larger box: "
                       f"give a preset or box_scale above {search.box_scale:g}")
    physics.check_depositable(ctx, study.particle, study.box, large, f"{p}.fidelity", study.moistures, where,
                              study.parameters, study.backend.timestep)
    distance = study.refine_study().fidelity.shear_distance_mm
    if study.peak.statistic == "smoothed" and not study.peak.window_mm < distance:
        raise ctx.fail(f"{p}.fidelity", f"shears {distance:g} mm, not more than peak.window_mm "
                       f"({study.peak.window_mm:g} mm); narrow the window or pick another refine fidelity")


def check_initial_points(ctx: Ctx, spec: OptimizerSpec, p: str = "optimizer") -> None:
    """initial_points <= budget, or at most INITIAL_POINTS_PLANNED_MAX (a design planned beyond a short budget)."""
    if spec.initial_points > max(spec.budget, INITIAL_POINTS_PLANNED_MAX):
        raise ctx.fail(
            f"{p}.initial_points",
            f"must be <= the budget ({spec.budget}), got {spec.initial_points}: only `budget` initial points are ever "
            f"used, and the optimiser builds the whole space-filling design up front",
        )


# --------------------------------------------------------------------------- backend, executor, storage


def option_names(backend: str) -> frozenset[str] | None:
    """The constructor options that backend ``backend`` takes (its class's ``option_names``), or None if unknown."""
    from calib.backends.registry import backend_class

    try:
        cls = backend_class(backend)
    except (BackendError, ImportError):
        return None
    declared = getattr(cls, "option_names", None)
    return frozenset(declared) if declared is not None else None


def parse_backend(ctx: Ctx, node: Any) -> BackendSpec:
    from calib.backends.registry import available_backends

    p = "backend"
    b = read_fields(ctx, node, p, BACKEND_FIELDS, extra=BACKEND_OWN)
    if b.get("fidelity") is None:
        raise StudyError(f"{ctx.label}: {p}.fidelity is required but missing")
    name = choice(ctx, b.get("name", "dem"), f"{p}.name", sorted(available_backends()))
    fid = fidelity_mod.resolve(b["fidelity"], where=ctx.at(f"{p}.fidelity"))
    options = b.get("options") or {}
    if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
        raise ctx.fail(f"{p}.options", f"must be a mapping of option names to values, got {type_name(options)}")
    try:
        options = jsonable(options)
    except (TypeError, ValueError) as exc:
        raise ctx.fail(f"{p}.options", f"must hold plain values (numbers, strings, lists, mappings): {exc}") from exc
    known = option_names(name) if options else None
    if known is not None:
        for key in options:
            if key not in known:
                close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
                tip = f"; did you mean '{close[0]}'?" if close else ""
                have = ", ".join(sorted(known)) or "none"
                raise StudyError(f"{ctx.label}: unknown key {p}.options.{key}: backend '{name}' takes {have}{tip}")
    d = BackendSpec()
    return BackendSpec(
        name=name,
        fidelity=fid,
        options=options,
        timeout_s=b.get("timeout_s", d.timeout_s),
        seed=b.get("seed", d.seed),
        threads=THREADS_AUTO if b.get("threads") == "auto" else b.get("threads", d.threads),
        timestep=b.get("timestep", d.timestep),
        replicates=_replicates(ctx, b.get("replicates", d.replicates), f"{p}.replicates"),
        shared_samples_moisture_pct=b.get("shared_samples_moisture_pct"),
    )


def check_shared_samples(ctx: Ctx, backend: BackendSpec, pool) -> tuple[BackendSpec, MoistureCase | None]:
    """``backend.shared_samples_moisture_pct`` must name a moisture content of the lab data ``pool`` (every case
    before ``lab.moisture_pct`` picks the study's, so it may be one left out); returns the spec with that case's own
    value (so that 18.70 and 18.7 are one study) and the case, or (backend, None) when unset."""
    want = backend.shared_samples_moisture_pct
    if want is None:
        return backend, None
    for c in pool:
        if same_moisture(c.moisture_pct, float(want)):
            return dataclasses.replace(backend, shared_samples_moisture_pct=c.moisture_pct), c
    have = ", ".join(f"{c.moisture_pct:g}" for c in pool)
    raise ctx.fail("backend.shared_samples_moisture_pct", f"is {want:g}, not a moisture content of the lab data; give one "
                   f"of {have} (or leave it out: each moisture deposits its own samples)")


def _replicates(ctx: Ctx, k: int, path: str) -> int:
    if k >= VALIDATION_SEED_OFFSET:
        raise ctx.fail(path, f"must be below {VALIDATION_SEED_OFFSET} (validation seeds start there), got {k}")
    return k


PEAK_FIELDS = (
    Field("statistic", "choice", "max: Eq. 2's largest sampled shear stress (default); smoothed: the largest value of "
          "the curve averaged over window_mm of shear displacement", choices=PEAK_STATISTICS),
    Field("window_mm", "number", "width of the smoothing window [mm] (statistic: smoothed), below the shear distance",
          positive=True),
)
VALIDATION_FIELDS = (
    Field("samples", "integer", "fresh samples per moisture content that `calib validate` runs the calibrated "
          "parameters on (seeds never used by the search)", minimum=1),
)


def parse_peak(ctx: Ctx, node: Any, shear_distance_mm: float) -> PeakSpec:
    """The ``peak:`` section; the window must fit in the shear distance."""
    if node is None:
        return PeakSpec()
    v = read_fields(ctx, node, "peak", PEAK_FIELDS)
    spec = dataclasses.replace(PeakSpec(), **v)
    if "window_mm" in v and spec.statistic != "smoothed":
        raise ctx.fail("peak.window_mm", "applies to statistic: smoothed only; add statistic: smoothed or remove it")
    if spec.statistic == "smoothed" and not spec.window_mm < shear_distance_mm:
        raise ctx.fail("peak.window_mm", f"is {spec.window_mm:g} mm, not below the shear distance of "
                       f"{shear_distance_mm:g} mm; give a narrower window")
    return spec


def parse_validation(ctx: Ctx, node: Any) -> ValidationSpec:
    if node is None:
        return ValidationSpec()
    return dataclasses.replace(ValidationSpec(), **read_fields(ctx, node, "validation", VALIDATION_FIELDS))


def parse_executor(ctx: Ctx, node: Any, p: str) -> ExecutorSpec:
    if node is None:
        return ExecutorSpec()
    e = read_fields(ctx, node, p, EXECUTOR_FIELDS)
    spec = dataclasses.replace(ExecutorSpec(), **e)
    problem = executor_address_problem(spec.kind, spec.address, spec.workers)
    if problem is not None:
        raise StudyError(f"{ctx.label}: {problem}")
    return spec


def default_storage(base_dir: Path, stem: str) -> str:
    """``sqlite:///<base_dir>/<stem>.db``, built from the path (any character in a folder name survives)."""
    from sqlalchemy.engine import URL

    return URL.create("sqlite", database=str((base_dir / f"{stem}.db").resolve())).render_as_string(hide_password=False)


def resolve_storage(ctx: Ctx, value: Any, base_dir: Path, path: str) -> str:
    """A storage URL checked and, for a relative SQLite file, made absolute against ``base_dir``.

    In-memory SQLite (``sqlite://``, ``:memory:``) is refused: the trial store
    would vanish when the command exits, taking every result with it.
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    text = string(ctx, value, path)
    try:
        url = make_url(text)
        backend = url.get_backend_name()
        url.port  # noqa: B018 - a malformed port only shows when read
    except (ArgumentError, ValueError) as exc:
        detail = f" ({exc})" if isinstance(exc, ValueError) else ""
        raise ctx.fail(path, f"must be an SQLAlchemy URL such as sqlite:///calib.db, got '{text}'{detail}") from None
    if backend != "sqlite":
        return text
    db = url.database or ""
    memory = db in ("", ":memory:") or (db.startswith("file:") and "mode=memory" in db) or url.query.get("mode") == "memory"
    if memory:
        raise ctx.fail(
            path,
            f"is '{text}', an in-memory SQLite database: every result would vanish when calib exits; "
            f"name a file, e.g. sqlite:///calib.db",
        )
    if db.startswith("file:"):
        return text
    file = Path(db).expanduser()
    if not file.is_absolute():
        file = (base_dir / file).resolve()
    elif file == Path(db):
        return text
    return url.set(database=str(file)).render_as_string(hide_password=False)


def parse_name(ctx: Ctx, node: Any) -> str:
    name = string(ctx, node, "name")
    if not NAME_RE.match(name):
        raise ctx.fail("name", f"must not hold control characters, '/' or '\\' (it may name a folder), got {name!r}")
    if len(name) > NAME_MAX:
        raise ctx.fail("name", f"must be at most {NAME_MAX} characters long, got {len(name)}")
    return name


def parse_objective(ctx: Ctx, node: Any) -> str:
    return choice(ctx, "mean" if node is None else node, "objective", OBJECTIVES)

