"""Fidelity presets shared by every backend.

Each preset trades accuracy for time knowingly; `benchmarks/fidelity.py`
measures tau_max at each preset against the full case, with the inertial
number and the seed-to-seed spread. The numbers here are tuned there.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any

from calib.shear import Fidelity
from calib.errors import StudyError

PRESETS: dict[str, Fidelity] = {
    # ~250 spheres (15 x 15 x 7.5 mm box), about 1 s per run after deposition:
    # tests and smoke runs; inertial number ~3e-3 (not quite quasi-static)
    "smoke": Fidelity("smoke", box_scale=0.25, shear_speed_mm_s=10.0, shear_distance_mm=3.0,
                      timestep_factor=0.5, mass_scale=100.0, deposit_unbalanced=1e-3,
                      deposit_max_steps=3_000_000, sample_interval_mm=0.05),
    # the README's quick study: ~700 spheres (21 x 21 x 10.5 mm), ~5-8 s per run, I ~ 1e-3
    "quick": Fidelity("quick", box_scale=0.35, shear_speed_mm_s=2.5, shear_distance_mm=2.5,
                      timestep_factor=0.5, mass_scale=100.0, deposit_unbalanced=1e-3,
                      deposit_max_steps=3_000_000, sample_interval_mm=0.05),
    # ~2 000 spheres (30 x 30 x 15 mm), a few minutes per run, I ~ 2e-4
    "medium": Fidelity("medium", box_scale=0.5, shear_speed_mm_s=2.0, shear_distance_mm=4.0,
                       timestep_factor=0.5, mass_scale=10.0, deposit_unbalanced=1e-3,
                       deposit_max_steps=6_000_000, sample_interval_mm=0.1),
    # the paper's full 60 x 60 x 30 mm box (~21 000 spheres generated) at the quick physics:
    # the quick preset's mass scaling (x100), shear speed (2.5 mm/s) and timestep factor, which
    # benchmarks/fidelity.txt measures at -2.5 % in tau_max against the paper's physics on the quick
    # box; the paper's shear distance (6 mm) and sampling, and deposition like medium/paper (to 1e-3).
    # Minutes per run (benchmarks/dem_speed.txt), where the paper preset takes hours.
    "full": Fidelity("full", box_scale=1.0, shear_speed_mm_s=2.5, shear_distance_mm=6.0,
                     timestep_factor=0.5, mass_scale=100.0, deposit_unbalanced=1e-3,
                     deposit_max_steps=10_000_000, sample_interval_mm=0.1),
    # the paper: 60 x 60 x 30 mm, ~21 000 spheres, 1 mm/s, real inertia (hours per run)
    "paper": Fidelity("paper", box_scale=1.0, shear_speed_mm_s=1.0, shear_distance_mm=6.0,
                      timestep_factor=0.6, mass_scale=1.0, deposit_unbalanced=1e-3,
                      deposit_max_steps=10_000_000, sample_interval_mm=0.1),
}


def _checked(value: Any, where: str, integer: bool) -> float | int:
    """A finite positive number (an integer >= 1 if ``integer``); PyYAML's ``1e6`` string is read as the number."""
    x: float | None = None
    if isinstance(value, str):
        try:
            x = float(value)
        except ValueError:
            x = None
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        x = float(value)
    if x is None:
        raise StudyError(f"{where} must be {'an integer' if integer else 'a number'}, got {_shown(value)}")
    if not math.isfinite(x):
        raise StudyError(f"{where} must be a finite number, got {value!r}")
    if integer and not (x.is_integer() and x >= 1):
        raise StudyError(f"{where} must be an integer >= 1, got {value!r}")
    if not x > 0:
        raise StudyError(f"{where} must be > 0, got {x:g}")
    return int(x) if integer else x


def resolve(spec: str | dict[str, Any] | Fidelity, where: str = "fidelity") -> Fidelity:
    """A checked Fidelity from a preset name, a mapping ``{preset: NAME, **overrides}``, or itself.

    Raises:
        StudyError: one line naming ``where`` and the field: an unknown preset
            or field ("did you mean"), a key that is not a name, an override
            that is not a positive number (``deposit_max_steps``: an integer >= 1).
    """
    fields = [f.name for f in dataclasses.fields(Fidelity) if f.name != "name"]
    if isinstance(spec, Fidelity):
        base, overrides, label = spec, {f: getattr(spec, f) for f in fields if getattr(spec, f) is not None}, spec.name
    else:
        if isinstance(spec, str):
            spec = {"preset": spec}
        if not isinstance(spec, dict):
            raise StudyError(f"{where} must be a preset name ({', '.join(PRESETS)}) or a mapping, got {_shown(spec)}")
        spec = dict(spec)
        for key in spec:
            if not isinstance(key, str):
                raise StudyError(f"{where} has a key {key!r} that is not a name; keys are preset, {', '.join(fields)}")
        name = spec.pop("preset", "paper")
        if not isinstance(name, str):
            raise StudyError(f"{where}.preset must be a preset name ({', '.join(PRESETS)}), got {_shown(name)}")
        if name not in PRESETS:
            close = difflib.get_close_matches(name, list(PRESETS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise StudyError(f"{where}: unknown preset '{name}'; expected one of {', '.join(PRESETS)}{hint}")
        for key in spec:
            if key not in fields:
                close = difflib.get_close_matches(key, sorted(fields), n=1)
                hint = f"; did you mean '{close[0]}'?" if close else f"; expected one of {', '.join(sorted(fields))}"
                raise StudyError(f"{where}.{key}: unknown fidelity field{hint}")
        base, overrides = PRESETS[name], spec
        label = name if not spec else f"{name}+custom"
    checked = {k: _checked(v, f"{where}.{k}", integer=k == "deposit_max_steps") for k, v in overrides.items()}
    return dataclasses.replace(base, name=label, **checked)


def _shown(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, list):
        return f"a list {value!r}"
    if isinstance(value, dict):
        return "a mapping"
    return f"{type(value).__name__} {value!r}"
