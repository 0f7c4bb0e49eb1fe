"""The spec dataclasses of a study's sections (parameters, optimiser, backend, executor, effects).

Plain frozen data; :mod:`calib.study.sections` builds them from a study file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from calib import fidelity as fidelity_mod
from calib.errors import StudyError
from calib.shear import Fidelity

ACQUISITIONS = ("gp_hedge", "EI", "LCB", "PI")
#: skopt initial point generators that continue their sequence when an
#: optimiser is rebuilt from stored trials ("random" does not, so it is refused)
INITIAL_POINT_GENERATORS = ("lhs", "sobol", "halton", "hammersly", "grid")
#: what the optimiser's Gaussian process models after the initial design (see calib.optimizer)
SURROGATES = ("objective", "tau")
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
class RefineSpec:
    """``optimizer.refine``: after a moisture's search budget, ``trials`` more trials at a larger box.

    The search runs at the study's (cheap) fidelity; the refine trials run at
    ``fidelity``, whose box_scale must be larger, and correct the cheap result
    by output space mapping (see :mod:`calib.refine`).
    """

    fidelity: Fidelity
    trials: int = 3


@dataclass(frozen=True)
class OptimizerSpec:
    """How candidates are proposed for each moisture content.

    If ``budget < initial_points`` the optimiser only ever uses ``budget``
    initial (space-filling) points and never fits its surrogate; a later,
    larger ``--budget`` continues the same design. Validation bounds
    ``initial_points`` by the budget (or by
    :data:`~calib.study.sections.INITIAL_POINTS_PLANNED_MAX` for a design
    planned beyond a short first budget), since the whole design is built
    up front.
    """

    initial_points: int = 8
    budget: int = 30  # trials per moisture content
    acquisition: str = "gp_hedge"  # gp_hedge | EI | LCB | PI
    seed: int = 0
    batch_size: int = 1
    initial_point_generator: str = "lhs"
    share_moistures: bool = False  # one surrogate over moisture x parameters (see calib.optimizer)
    surrogate: str = "objective"  # objective: a GP of the objective; tau: a GP of tau per load (calib.tau_surrogate)
    refine: RefineSpec | None = None  # multi-fidelity refine after the budget (see calib.refine)


def _default_fidelity() -> Fidelity:
    return fidelity_mod.PRESETS["paper"]


#: ``backend.threads: auto`` as a ShearTest carries it (threads < 1: chosen by the job)
THREADS_AUTO = 0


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
    threads: int = 1  # >= 1, or THREADS_AUTO ("auto"): the cores the executor leaves each job (calib.jobs.job_threads)
    timestep: str = "lab"  # "lab" | "fidelity"
    replicates: int = 1  # samples per moisture content (seeds seed .. seed + replicates - 1)
    #: None: each moisture deposits its own samples with its own material (the paper's); a moisture of the
    #: study: every moisture runs on the samples deposited with that moisture's material
    shared_samples_moisture_pct: float | None = None

    def sample_seed(self, replicate: int) -> int:
        """The seed of replicate sample ``replicate`` (0-based) of every moisture content."""
        return self.seed + int(replicate)

    def validation_seed(self, index: int) -> int:
        """The seed of fresh sample ``index`` of `calib validate`: never one the search uses."""
        return self.seed + VALIDATION_SEED_OFFSET + int(index)


#: validation samples use seeds from here on (relative to backend.seed); replicates stay below
VALIDATION_SEED_OFFSET = 1_000_000

PEAK_STATISTICS = ("max", "smoothed")


@dataclass(frozen=True)
class PeakSpec:
    """How tau_max is read from a shear curve.

    ``max``: Eq. 2, the largest sampled shear stress (the paper's, the default).
    ``smoothed``: the largest value of the curve averaged over a sliding
    displacement window of ``window_mm`` (less sensitive to one force spike).
    """

    statistic: str = "max"
    window_mm: float = 0.5

    def is_default(self) -> bool:
        return self.statistic == "max"


@dataclass(frozen=True)
class ValidationSpec:
    """`calib validate`: the calibrated parameters run on ``samples`` fresh samples per moisture."""

    samples: int = 3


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
