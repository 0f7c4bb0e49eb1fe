"""The in-house DEM engine (Numba): CohFrictMat spheres in a direct shear box.

Usage::

    from calib.backends.dem import DemBackend
    from calib.fidelity import PRESETS
    backend = DemBackend(cache_dir=".calib-cache/packings")   # cache optional
    packing = backend.deposit(test)                 # steps 1-2, once per moisture
    result = backend.run(test.replace(packing=packing))   # steps 3-5

A test without a packing deposits one first (and returns it in
``result.packing``); ``run(test)`` and ``run(test.replace(packing=deposit(test)))``
give the same curve. Modules: ``contact`` (the CohFrictMat law),
``walls`` (sphere-wall law and geometry), ``neighbours`` (cell list +
Verlet list), ``integrate`` (Cundall damping, leapfrog), ``engine`` (state
and step loop), ``sample`` (generation, deposition, packing cache),
``shearbox`` (the paper's steps 3-5).
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar, Iterator

import numba

from calib.backends.base import Backend
from calib.shear import Packing, ShearResult, ShearTest
from calib.errors import BackendError

__all__ = ["DemBackend"]


class DemBackend(Backend):
    """The in-house engine behind the Backend contract.

    Options:
        cache_dir: folder for deposited packings keyed by content (default:
            no disk cache). Safe to share between processes (atomic writes).
    """

    name: ClassVar[str] = "dem"
    supported_effects: ClassVar[frozenset[str]] = frozenset(
        {"bond_reformation", "rolling_stiffness_basis", "twist_limit_basis", "wall_friction_deg", "consolidation_cohesion",
         "rolling_resistance_unbonded", "deposit_friction_deg"}
    )
    accepts_packing: ClassVar[bool] = True
    option_names: ClassVar[frozenset[str]] = Backend.option_names | {"cache_dir"}

    def __init__(self, keep_workdir: bool = False, workdir_root: str | Path | None = None, cache_dir: str | Path | None = None, **options: Any) -> None:
        super().__init__(keep_workdir=keep_workdir, workdir_root=workdir_root, **options)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)

    def version(self) -> str:
        from calib.backends.dem.shearbox import ENGINE_VERSION

        return f"{ENGINE_VERSION} (numba {numba.__version__})"

    def validate(self, test: ShearTest) -> None:
        super().validate(test)
        e = test.effects
        if e.rolling_stiffness_basis not in ("ks", "kn"):
            raise BackendError(f"effects.rolling_stiffness_basis must be 'ks' or 'kn', got {e.rolling_stiffness_basis!r}")
        if e.twist_limit_basis not in ("normal", "shear"):
            raise BackendError(f"effects.twist_limit_basis must be 'normal' or 'shear', got {e.twist_limit_basis!r}")
        if e.consolidation_cohesion < 0:
            raise BackendError(f"effects.consolidation_cohesion must be >= 0, got {e.consolidation_cohesion}")
        if e.deposit_friction_deg is not None and not 0.0 <= e.deposit_friction_deg < 90.0:
            raise BackendError(f"effects.deposit_friction_deg must be an angle in [0, 90) degrees, got {e.deposit_friction_deg}")
        p = test.particle
        checks = [
            ("particle.young_pa", p.young_pa > 0), ("particle.density_kg_m3", p.density_kg_m3 > 0),
            ("particle.diameter_mm", p.diameter_mm > 0), ("particle.diameter_std_mm", p.diameter_std_mm >= 0),
            ("particle.stiffness_ratio", p.stiffness_ratio >= 0), ("particle.cohesion_normal_pa", p.cohesion_normal_pa >= 0),
            ("particle.cohesion_shear_pa", p.cohesion_shear_pa >= 0), ("particle.eta_roll", p.eta_roll >= 0),
            ("particle.eta_twist", p.eta_twist >= 0), ("damping", 0 <= test.damping < 1),
            ("fidelity.box_scale", test.fidelity.box_scale > 0), ("fidelity.shear_speed_mm_s", test.fidelity.shear_speed_mm_s > 0),
            ("fidelity.mass_scale", test.fidelity.mass_scale > 0), ("fidelity.sample_interval_mm", test.fidelity.sample_interval_mm > 0),
            ("fidelity.shear_distance_mm", test.fidelity.shear_distance_mm > 0),
            ("timestep_s", test.timestep_s is None or test.timestep_s > 0),
        ]
        for name, ok in checks:
            if not ok:
                raise BackendError(f"{name} is out of range ({_value(test, name)!r}); see calib/backends/base.py for its meaning")

    def deposit(self, test: ShearTest) -> Packing:
        """Steps 1-2 (generation and gravity deposition), cached by content."""
        from calib.backends.dem.sample import deposit

        self.validate(test) if test.normal_stress_kpa > 0 else None
        with _threads(test.threads):
            return deposit(test, self.cache_dir)

    def _simulate(self, test: ShearTest, workdir: Path) -> ShearResult:
        with _threads(test.threads):
            return self._simulate_threaded(test)

    def _simulate_threaded(self, test: ShearTest) -> ShearResult:
        from calib.backends.dem.sample import deposit
        from calib.backends.dem.shearbox import run_shear

        made = None
        packing = test.packing
        if packing is None:
            made = packing = deposit(test, self.cache_dir)
        result = run_shear(test, packing)
        result.backend = self.name
        result.backend_version = self.version()
        result.packing = made
        if made is not None:
            result.wall_s["deposit"] = float(made.meta.get("wall_s", 0.0))
            result.steps["deposit"] = int(made.meta.get("steps", 0))
        return result


@contextmanager
def _threads(threads: int) -> Iterator[int]:
    """Run the engine on ``threads`` threads (< 1: every core of this process), then as before."""
    from calib.backends.dem import engine
    from calib.backends.dem.shearbox import set_threads

    before = engine.get_threads()
    try:
        yield set_threads(threads)
    finally:
        engine.set_threads(before)


def _value(test: ShearTest, dotted: str) -> Any:
    obj: Any = test
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj
