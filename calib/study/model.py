"""The validated study: materials, box, lab data and every section, frozen.

Built by :func:`calib.study.load_study` or :func:`calib.study.study_from_dict`;
:meth:`Study.spec` is what identifies its results in the store.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

from calib import fidelity as fidelity_mod
from calib.errors import StudyError
from calib.lab import MoistureCase, same_moisture
from calib.shear import CONTACT_MODEL, BoxGeometry, Effects, Fidelity, Packing, ParticleMaterial, ShearTest, WallMaterial
from calib.study import physics, sections
from calib.study.specs import (
    SPEC_VERSION,
    BackendSpec,
    ExecutorSpec,
    OptimizerSpec,
    ParameterSpace,
    PeakSpec,
    ValidationSpec,
    YoungModulusMoisture,
)
from calib.study.toolkit import Ctx, hint, jsonable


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
    peak: PeakSpec = PeakSpec()
    validation: ValidationSpec = ValidationSpec()
    #: with backend.shared_samples_moisture_pct: the lab's case at that moisture (its material deposits every sample;
    #: it may be a moisture that lab.moisture_pct left out)
    shared_sample_case: MoistureCase | None = None

    # ------------------------------------------------------------------ lookups
    def moisture(self, moisture_pct: float) -> MoistureCase:
        """The case at ``moisture_pct``; StudyError if the study has none there."""
        for case in self.moistures:
            if same_moisture(case.moisture_pct, float(moisture_pct)):
                return case
        have = ", ".join(f"{c.moisture_pct:g}" for c in self.moistures)
        raise StudyError(f"study '{self.name}' has no moisture content {moisture_pct:g} %; it has {have}")

    def deposit_case(self, case: MoistureCase) -> MoistureCase:
        """The case whose material deposits ``case``'s samples: ``case`` itself, or with
        ``backend.shared_samples_moisture_pct`` that moisture's case (the same samples for every moisture)."""
        shared = self.backend.shared_samples_moisture_pct
        if shared is None:
            return case
        return self.shared_sample_case if self.shared_sample_case is not None else self.moisture(shared)

    def with_own_samples(self) -> "Study":
        """This study with each moisture depositing its own samples (``backend.shared_samples_moisture_pct`` unset):
        for a benchmark about one moisture's own sample."""
        return dataclasses.replace(self, backend=dataclasses.replace(self.backend, shared_samples_moisture_pct=None),
                                   shared_sample_case=None)

    @property
    def storage_path(self) -> Path | None:
        """The SQLite file of :attr:`storage_url` (None for another database)."""
        from sqlalchemy.engine import make_url

        url = make_url(self.storage_url)
        if url.get_backend_name() != "sqlite" or not url.database or url.database.startswith("file:"):
            return None
        return Path(url.database)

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
        *,
        replicate: int = 0,
        seed: int | None = None,
    ) -> ShearTest:
        """The exact backend input for one load of one moisture content and candidate.

        The sample is replicate ``replicate`` of the moisture content (its seed
        :meth:`BackendSpec.sample_seed`), or the one of ``seed`` if given
        (`calib validate`'s fresh samples).
        """
        return ShearTest(
            particle=self.particle_for(case, values),
            normal_stress_kpa=float(normal_stress_kpa),
            wall=self.wall,
            box=self.box,
            fidelity=self.fidelity,
            effects=self.effects,
            damping=self.damping,
            timestep_s=case.timestep_s if self.backend.timestep == "lab" else None,
            seed=self.backend.sample_seed(replicate) if seed is None else int(seed),
            threads=self.backend.threads,
            packing=packing,
        )

    def shear_tests(self, case: MoistureCase, values: Mapping[str, float]) -> list[ShearTest]:
        """One test per lab load of ``case``, in order of normal stress."""
        return [self.shear_test(case, p.normal_stress_kpa, values) for p in case.points]

    def refine_study(self) -> "Study":
        """This study at the refine fidelity (``optimizer.refine``), for the refine trials' tests and samples.

        The apparatus' shear speed and distance apply as they do to :attr:`fidelity`.

        Raises:
            StudyError: the study has no ``optimizer.refine``.
        """
        refine = self.optimizer.refine
        if refine is None:
            raise StudyError(f"study '{self.name}' has no optimizer.refine")
        return dataclasses.replace(self, backend=dataclasses.replace(self.backend, fidelity=refine.fidelity),
                                   optimizer=dataclasses.replace(self.optimizer, refine=None))

    # ------------------------------------------------------------------ identity
    def spec(self) -> dict[str, Any]:
        """Everything that changes results, as canonical JSON-able data.

        Lab data are inlined (no file paths). Left out because they may change
        between runs without changing any result: storage_url, executor,
        optimizer.budget, optimizer.refine.trials, backend.timeout_s,
        backend.threads, description, validation (it runs after the search and
        keeps its runs apart).
        """
        particle = {
            k: getattr(self.particle, k)
            for k in ("diameter_mm", "diameter_std_mm", "young_pa", "stiffness_ratio", "alpha_kr", "alpha_ktw")
        }
        optimizer = dataclasses.asdict(self.optimizer)
        optimizer.pop("budget")
        # the refine section only when present (a study without one keeps its spec hash), and of it only the
        # fidelity: like the budget, more refine trials continue the same sequence
        optimizer.pop("refine")
        if self.optimizer.surrogate == "objective":  # the default: a study from before it keeps its spec hash
            optimizer.pop("surrogate")
        if self.optimizer.refine is not None:
            optimizer["refine"] = {"fidelity": self.refine_study().fidelity.to_dict()}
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
                "fidelity": self.fidelity.to_dict(),
                "options": jsonable(self.backend.options),
                "seed": self.backend.seed,
                "timestep": self.backend.timestep,
                # only when set: a study from before replicates keeps its spec hash
                **({"replicates": self.backend.replicates} if self.backend.replicates != 1 else {}),
                # only when set; with the material that deposits the samples (it may be a moisture left out)
                **({"shared_samples": self._shared_material()} if self.backend.shared_samples_moisture_pct is not None
                   else {}),
            },
            **({"peak": dataclasses.asdict(self.peak)} if not self.peak.is_default() else {}),
            "effects": self.effects.key_dict(),  # effects added later only when set: older studies keep their hash
            "model": CONTACT_MODEL,
            "young_modulus_moisture": None
            if self.young_modulus_moisture is None
            else dataclasses.asdict(self.young_modulus_moisture),
        }

    def _shared_material(self) -> dict[str, Any]:
        c = self.deposit_case(self.moistures[0])
        return {"moisture_pct": c.moisture_pct, "density_kg_m3": c.density_kg_m3, "friction_deg": c.friction_deg,
                "timestep_s": c.timestep_s, "young_pa": c.young_pa}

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
                fid = fidelity_mod.resolve(value, where="--fidelity")
                physics.check_box(Ctx("override"), self.particle, self.box, fid, "--fidelity")
                physics.check_timestep_factor(Ctx("override"), fid, "--fidelity")
                backend["fidelity"] = fid
                refine = self.optimizer.refine
                if refine is not None and not refine.fidelity.box_scale > fid.box_scale:
                    raise StudyError(f"--fidelity {fid.name}: box_scale {fid.box_scale:g} is not below "
                                     f"optimizer.refine.fidelity's {refine.fidelity.box_scale:g}; the search must run "
                                     f"on the smaller box: pick a smaller fidelity or change optimizer.refine.fidelity")
                if self.peak.statistic == "smoothed" and not self.peak.window_mm < fid.shear_distance_mm:
                    raise StudyError(f"--fidelity {fid.name}: its shear distance {fid.shear_distance_mm:g} mm is not above "
                                     f"peak.window_mm ({self.peak.window_mm:g} mm); narrow the window or pick another fidelity")
            elif key in fields:
                top[key] = value
            else:
                choices = sorted(fields | set(self._OPTIMIZER_KEYS) | set(self._EXECUTOR_KEYS) | {"fidelity"})
                raise StudyError(f"unknown study override '{key}'{hint(key, choices)}")
        if opt:
            merged = {**dataclasses.asdict(self.optimizer), **opt}
            merged.pop("refine")  # already a parsed RefineSpec: kept as it is
            parsed = sections.parse_optimizer(Ctx("override"), merged, "optimizer")
            top["optimizer"] = dataclasses.replace(parsed, refine=self.optimizer.refine)
        if exe:
            merged = {**dataclasses.asdict(self.executor), **exe}
            top["executor"] = sections.parse_executor(Ctx("override"), merged, "executor")
        if backend:
            top["backend"] = dataclasses.replace(self.backend, **backend)
        if "storage_url" in top:
            top["storage_url"] = sections.resolve_storage(Ctx("override"), top["storage_url"], Path.cwd(), "storage")
        return dataclasses.replace(self, **top)
