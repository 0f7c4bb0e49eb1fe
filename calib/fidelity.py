"""Fidelity presets shared by every backend.

Each preset trades accuracy for time knowingly; `benchmarks/fidelity.py`
measures tau_max at each preset against the full case, with the inertial
number and the seed-to-seed spread. The numbers here are tuned there.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from calib.shear import Fidelity
from calib.errors import StudyError

PRESETS: dict[str, Fidelity] = {
    # ~250 spheres (15 x 15 x 7.5 mm box), about 1 s per run after deposition:
    # tests and smoke runs; inertial number ~3e-3 (not quite quasi-static)
    "smoke": Fidelity("smoke", box_scale=0.25, shear_speed_mm_s=10.0, shear_distance_mm=2.0,
                      timestep_factor=0.5, mass_scale=100.0, deposit_unbalanced=1e-2,
                      deposit_max_steps=300_000, sample_interval_mm=0.05),
    # the README's quick study: ~700 spheres (21 x 21 x 10.5 mm), ~5-8 s per run, I ~ 1e-3
    "quick": Fidelity("quick", box_scale=0.35, shear_speed_mm_s=2.5, shear_distance_mm=2.5,
                      timestep_factor=0.5, mass_scale=100.0, deposit_unbalanced=1e-2,
                      deposit_max_steps=400_000, sample_interval_mm=0.05),
    # ~2 000 spheres (30 x 30 x 15 mm), a few minutes per run, I ~ 2e-4
    "medium": Fidelity("medium", box_scale=0.5, shear_speed_mm_s=2.0, shear_distance_mm=4.0,
                       timestep_factor=0.5, mass_scale=10.0, deposit_unbalanced=5e-3,
                       deposit_max_steps=1_000_000, sample_interval_mm=0.1),
    # the paper: 60 x 60 x 30 mm, ~21 000 spheres, 1 mm/s, real inertia (hours per run)
    "paper": Fidelity("paper", box_scale=1.0, shear_speed_mm_s=1.0, shear_distance_mm=6.0,
                      timestep_factor=0.6, mass_scale=1.0, deposit_unbalanced=1e-3,
                      deposit_max_steps=5_000_000, sample_interval_mm=0.1),
}


def resolve(spec: str | dict[str, Any] | Fidelity, where: str = "fidelity") -> Fidelity:
    """A Fidelity from a preset name, a dict ``{preset: NAME, **overrides}``, or itself."""
    if isinstance(spec, Fidelity):
        return spec
    if isinstance(spec, str):
        spec = {"preset": spec}
    if not isinstance(spec, dict):
        raise StudyError(f"{where} must be a preset name or a mapping, got {type(spec).__name__}")
    spec = dict(spec)
    name = spec.pop("preset", "paper")
    if name not in PRESETS:
        raise StudyError(f"{where}: unknown preset '{name}'; expected one of {', '.join(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(Fidelity)} - {"name"}
    for key in spec:
        if key not in fields:
            import difflib

            close = difflib.get_close_matches(key, sorted(fields), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; expected one of {', '.join(sorted(fields))}"
            raise StudyError(f"{where}.{key}: unknown fidelity field{hint}")
    base = PRESETS[name]
    label = name if not spec else f"{name}+custom"
    return dataclasses.replace(base, name=label, **spec)
