"""What a direct shear test is: materials, box, fidelity, effects, packing,
the test itself and its result (the paper's sections 2.3-2.4).

Plain, JSON-serialisable, hashable data at the boundary between the
calibration service and the simulation backends. Units are in the field
names (mm, kPa, Pa, N, s); every backend converts to SI inside.

This module is the ground floor of the project: it imports nothing of
``calib``. Backends, the store, the coordinator, the CLI and the reports
build on it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


#: The contact model every backend implements by default. Part of a study's stored spec, so
#: that trials computed under another model are never mixed with new ones. History:
#: (none) moments on every contact (always_use_moment_law=True), before this identifier existed;
#: "cohfrict-2023.02a-bonded-moments": Yade 2023.02a's defaults, moments on bonded contacts only.
CONTACT_MODEL = "cohfrict-2023.02a-bonded-moments"


class IncompleteResult(ValueError):
    """A ShearResult that is not finite or not complete (see ShearResult.check)."""


# --------------------------------------------------------------------------- materials


@dataclass(frozen=True)
class ParticleMaterial:
    """CohFrictMat parameters of the spheres (paper section 2.3, Table 1)."""

    diameter_mm: float = 1.8
    diameter_std_mm: float = 0.1
    young_pa: float = 20e6
    stiffness_ratio: float = 0.2  # ks / kn (the paper's nu)
    density_kg_m3: float = 1393.0
    friction_deg: float = 41.6  # interparticle friction angle phi'
    cohesion_normal_pa: float = 0.0  # sigma_coh
    cohesion_shear_pa: float = 0.0  # tau_coh
    eta_roll: float = 0.0  # eta_r
    eta_twist: float = 0.0  # eta_tw
    alpha_kr: float = 2.0  # Eq. 15
    alpha_ktw: float = 2.0  # Eq. 16


@dataclass(frozen=True)
class WallMaterial:
    """The box walls: the paper's steel (section 2.4)."""

    density_kg_m3: float = 7750.0
    young_pa: float = 200e9
    stiffness_ratio: float = 0.3
    friction_deg: float = 40.1


@dataclass(frozen=True)
class BoxGeometry:
    """Inner size of the shear box; the shear plane is at ``lower_height_mm``."""

    length_mm: float = 60.0  # along the shear direction x
    width_mm: float = 60.0
    lower_height_mm: float = 15.0
    upper_height_mm: float = 15.0

    @property
    def height_mm(self) -> float:
        return self.lower_height_mm + self.upper_height_mm

    @property
    def area_mm2(self) -> float:
        return self.length_mm * self.width_mm

    def scaled(self, factor: float) -> "BoxGeometry":
        return BoxGeometry(
            self.length_mm * factor,
            self.width_mm * factor,
            self.lower_height_mm * factor,
            self.upper_height_mm * factor,
        )


def _less_later_defaults(obj: Any) -> dict[str, Any]:
    """``asdict(obj)`` without the fields of ``obj.LATER_FIELDS`` that hold their default value."""
    d = dataclasses.asdict(obj)
    default = type(obj)()
    for name in obj.LATER_FIELDS:
        if getattr(obj, name) == getattr(default, name):
            d.pop(name)
    return d


@dataclass(frozen=True)
class Fidelity:
    """How much physics is paid for. Presets live with the in-house engine.

    box_scale: linear scale of the box (particle count goes with its cube).
    timestep_factor: dt = factor * min R sqrt(rho/E) (Eq. 23) when the test
        gives no explicit ``timestep_s``.
    deposit_timestep_factor: the factor of the deposition (steps 1-2) if it
        differs; None: ``timestep_factor``. Lets the shear take a larger step
        while the samples stay those deposited at the smaller one.
    mass_scale: density multiplier for inertia only (gravity force unscaled).
    deposit_unbalanced: unbalanced-force ratio that ends deposition.
    """

    #: fields added after runs, samples and studies were first stored: left out of their keys
    #: while at their default, so that those keep their hashes
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("deposit_timestep_factor",)

    name: str = "custom"
    box_scale: float = 1.0
    shear_speed_mm_s: float = 1.0
    shear_distance_mm: float = 6.0
    timestep_factor: float = 0.6
    mass_scale: float = 1.0
    deposit_unbalanced: float = 1e-3
    deposit_max_steps: int = 2_000_000
    sample_interval_mm: float = 0.1
    deposit_timestep_factor: float | None = None

    @property
    def deposit_factor(self) -> float:
        """The time step factor of the deposition."""
        return self.timestep_factor if self.deposit_timestep_factor is None else self.deposit_timestep_factor

    def to_dict(self) -> dict[str, Any]:
        """asdict(self) less the LATER_FIELDS at their default: what tests, keys and study specs carry."""
        return _less_later_defaults(self)


@dataclass(frozen=True)
class Effects:
    """Physical effects beyond the paper's model; all off by default."""

    bond_reformation: bool = False  # Yade setCohesionOnNewContacts
    rolling_stiffness_basis: str = "ks"  # "ks" (Eq. 15) or "kn" (ref. [12])
    twist_limit_basis: str = "normal"  # "normal" (Eq. 20) or "shear" (ref. [12])
    wall_friction_deg: float | None = None  # None: the steel's friction angle
    # consolidation cohesion c [-]: once the normal load is on (end of loading, before shearing)
    # each intact bond's normal and shear adhesions [N] grow by c x max(Fn, 0), Fn [N] the
    # contact's normal force at that moment; per bond area r^2: strengths + c x contact pressure
    consolidation_cohesion: float = 0.0
    # Yade always_use_moment_law=True: rolling/twisting resistance on unbonded contacts too
    # (grain shape resists rolling whether or not a liquid bridge holds); the paper's model
    # and Yade's default keep the moments on bonded contacts only
    rolling_resistance_unbonded: bool = False
    # packing density: the interparticle friction angle [deg] used while depositing only (steps 1-2;
    # the sphere-wall angle is the smaller of it and the wall's); None: the particle's own. A lower
    # angle gives a denser sample; shearing uses the particle's friction_deg
    deposit_friction_deg: float | None = None

    #: fields added after stores began keying runs and studies by asdict(effects): left out of
    #: those keys while at their default, so that older runs and studies keep their keys
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("deposit_friction_deg",)

    def active(self) -> list[str]:
        """Names of the effects that differ from the paper's model."""
        default = Effects()
        return [f.name for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(default, f.name)]

    def key_dict(self) -> dict[str, Any]:
        """asdict(self) less the LATER_FIELDS at their default (plus a mark of the consolidation rule
        when it is on): what the keys of runs and studies hash."""
        d = _less_later_defaults(self)
        if self.consolidation_cohesion != 0.0:
            # consolidation cohesion acted at bonding (under gravity) before it acted at the end of
            # loading: runs and studies with it on under the old rule are not reused
            d["consolidation_at"] = "end_of_loading"
        return d


# --------------------------------------------------------------------------- packing


@dataclass(frozen=True, eq=False)
class Packing:
    """A deposited sample: sphere centres and radii in mm, box frame.

    The origin is the lower box's inner bottom corner; x is the shear
    direction, z points up. Exchanged between backends so that both can start
    from the very same sample.
    """

    positions_mm: np.ndarray  # (n, 3)
    radii_mm: np.ndarray  # (n,)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        pos = np.ascontiguousarray(self.positions_mm, dtype=np.float64)
        rad = np.ascontiguousarray(self.radii_mm, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or rad.shape != (pos.shape[0],):
            raise ValueError(f"packing needs (n,3) positions and (n,) radii, got {pos.shape} and {rad.shape}")
        object.__setattr__(self, "positions_mm", pos)
        object.__setattr__(self, "radii_mm", rad)

    @property
    def count(self) -> int:
        return int(self.radii_mm.shape[0])

    def digest(self) -> str:
        h = hashlib.sha256()
        h.update(self.positions_mm.tobytes())
        h.update(self.radii_mm.tobytes())
        return h.hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        return {"positions_mm": self.positions_mm.tolist(), "radii_mm": self.radii_mm.tolist(), "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Packing":
        return cls(np.asarray(d["positions_mm"], float).reshape(-1, 3), np.asarray(d["radii_mm"], float), dict(d.get("meta", {})))


# --------------------------------------------------------------------------- test and result


@dataclass(frozen=True)
class ShearTest:
    """Everything a backend needs for one shear-box run at one normal load."""

    particle: ParticleMaterial
    normal_stress_kpa: float
    wall: WallMaterial = WallMaterial()
    box: BoxGeometry = BoxGeometry()
    fidelity: Fidelity = Fidelity()
    effects: Effects = Effects()
    damping: float = 0.5  # Cundall lambda_d (Eq. 24)
    timestep_s: float | None = None  # explicit dt (Table 1); None: fidelity factor x Eq. 23
    gravity_m_s2: float = 9.81
    seed: int = 0
    threads: int = 1
    packing: Packing | None = None  # start from this deposited sample if given

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        d = {
            "particle": dataclasses.asdict(self.particle),
            "normal_stress_kpa": self.normal_stress_kpa,
            "wall": dataclasses.asdict(self.wall),
            "box": dataclasses.asdict(self.box),
            "fidelity": self.fidelity.to_dict(),
            "effects": dataclasses.asdict(self.effects),
            "damping": self.damping,
            "timestep_s": self.timestep_s,
            "gravity_m_s2": self.gravity_m_s2,
            "seed": self.seed,
            "threads": self.threads,
            "packing": None if self.packing is None else self.packing.to_dict(),
        }
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ShearTest":
        return cls(
            particle=ParticleMaterial(**d["particle"]),
            normal_stress_kpa=float(d["normal_stress_kpa"]),
            wall=WallMaterial(**d.get("wall", {})),
            box=BoxGeometry(**d.get("box", {})),
            fidelity=Fidelity(**d.get("fidelity", {})),
            effects=Effects(**d.get("effects", {})),
            damping=float(d.get("damping", 0.5)),
            timestep_s=d.get("timestep_s"),
            gravity_m_s2=float(d.get("gravity_m_s2", 9.81)),
            seed=int(d.get("seed", 0)),
            threads=int(d.get("threads", 1)),
            packing=None if d.get("packing") is None else Packing.from_dict(d["packing"]),
        )

    def key(self) -> str:
        """Stable hash of the exact test; the store keys finished runs by it.

        ``threads`` is excluded: results must not depend on it. The packing
        enters through its digest.
        """
        d = self.to_dict()
        d.pop("threads")
        d["effects"] = self.effects.key_dict()
        d["packing"] = None if self.packing is None else self.packing.digest()
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"), default=float)
        return hashlib.sha256(blob.encode()).hexdigest()[:32]

    def replace(self, **changes: Any) -> "ShearTest":
        return dataclasses.replace(self, **changes)


@dataclass
class ShearResult:
    """The outcome of one shear test.

    Curves are sampled along the shear displacement. ``tau_max_kpa`` is the
    peak of ``shear_stress_kpa`` (Eq. 2) and ``displacement_at_peak_mm`` where
    it occurs. ``counts`` holds spheres, contacts, bonds_intact, bonds_broken;
    ``steps`` and ``wall_s`` are per phase (deposit, bond, load, shear).
    """

    displacement_mm: np.ndarray
    shear_force_n: np.ndarray
    shear_stress_kpa: np.ndarray
    plate_z_mm: np.ndarray
    normal_stress_kpa: np.ndarray
    tau_max_kpa: float
    displacement_at_peak_mm: float
    counts: dict[str, int] = field(default_factory=dict)
    steps: dict[str, int] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    backend: str = ""
    backend_version: str = ""
    diagnostics: dict[str, float] = field(default_factory=dict)
    packing: Packing | None = None  # the sample this run deposited (if it deposited one)

    ARRAYS: ClassVar[tuple[str, ...]] = (
        "displacement_mm",
        "shear_force_n",
        "shear_stress_kpa",
        "plate_z_mm",
        "normal_stress_kpa",
    )

    @staticmethod
    def peak(displacement_mm: np.ndarray, stress_kpa: np.ndarray) -> tuple[float, float]:
        """(tau_max, displacement at the peak) of a sampled curve (Eq. 2)."""
        i = int(np.argmax(stress_kpa))
        return float(stress_kpa[i]), float(displacement_mm[i])

    def check(self) -> None:
        """Raise IncompleteResult unless the result is finite and complete."""
        n = len(self.displacement_mm)
        if n < 2:
            raise IncompleteResult(f"{self.backend}: the shear curve has {n} samples; it needs at least 2")
        for name in self.ARRAYS:
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != (n,):
                raise IncompleteResult(f"{self.backend}: {name} has shape {a.shape}, expected ({n},)")
            bad = ~np.isfinite(a)
            if bad.any():
                i = int(np.argmax(bad))
                raise IncompleteResult(
                    f"{self.backend}: {name} is not finite at sample {i} "
                    f"(displacement {self.displacement_mm[i]:.3f} mm)"
                )
        if not (math.isfinite(self.tau_max_kpa) and math.isfinite(self.displacement_at_peak_mm)):
            raise IncompleteResult(f"{self.backend}: tau_max is not finite ({self.tau_max_kpa})")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {name: np.asarray(getattr(self, name), float).tolist() for name in self.ARRAYS}
        d.update(
            tau_max_kpa=self.tau_max_kpa,
            displacement_at_peak_mm=self.displacement_at_peak_mm,
            counts=dict(self.counts),
            steps=dict(self.steps),
            wall_s=dict(self.wall_s),
            backend=self.backend,
            backend_version=self.backend_version,
            diagnostics=dict(self.diagnostics),
            packing=None if self.packing is None else self.packing.to_dict(),
        )
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ShearResult":
        arrays = {name: np.asarray(d[name], dtype=float) for name in cls.ARRAYS}
        return cls(
            **arrays,
            tau_max_kpa=float(d["tau_max_kpa"]),
            displacement_at_peak_mm=float(d["displacement_at_peak_mm"]),
            counts={k: int(v) for k, v in d.get("counts", {}).items()},
            steps={k: int(v) for k, v in d.get("steps", {}).items()},
            wall_s={k: float(v) for k, v in d.get("wall_s", {}).items()},
            backend=d.get("backend", ""),
            backend_version=d.get("backend_version", ""),
            diagnostics={k: float(v) for k, v in d.get("diagnostics", {}).items()},
            packing=None if d.get("packing") is None else Packing.from_dict(d["packing"]),
        )
