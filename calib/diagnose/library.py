"""The library of candidate effects `calib diagnose` screens: what each changes, and at what strength.

Every candidate is one physical effect the paper's model leaves out, with one
strength shared by every moisture content (none is per moisture by nature):

- a *switch* (bond re-formation, kr from kn, twist limit from the shear force,
  moments on unbonded contacts) has strength 1 when on; screening reads a
  fitted strength as the fraction of the switch's signature the data ask for,
  and the refit runs it on (strength 1);
- a *strength* effect has a continuous strength in the unit named below:
  a change of the wall friction angle [deg], the consolidation cohesion c [-]
  (:class:`calib.shear.Effects`), a relative change of Young's modulus per
  10 % of moisture [-], and a change of the interparticle friction angle used
  while depositing [deg] (negative: a denser sample).

Screening runs each at its probe strength on the diagnosis samples; only the
packing-density effect changes the deposited sample (its samples are deposited
again at the probe's friction), every other one shears the very same samples
as the base model (common random numbers).
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any

from calib.errors import StudyError
from calib.shear import Effects, ShearTest


@dataclass(frozen=True)
class Candidate:
    """One effect of the library."""

    name: str
    kind: str  # "switch" | "strength"
    field: str  # the Effects field it sets ("young_pa": the particle's modulus)
    unit: str
    probe: float  # strength of the screening runs
    low: float  # the physically meaningful range of the strength
    high: float
    description: str

    @property
    def changes_deposit(self) -> bool:
        return self.field == "deposit_friction_deg"

    def effects_at(self, base: Effects, strength: float, *, wall_friction_deg: float, particle_friction_deg: float) -> Effects:
        """``base`` with this effect at ``strength`` (strength 0 returns ``base``)."""
        if strength == 0 or self.field == "young_pa":
            return base
        if self.kind == "switch":
            value: Any = {"bond_reformation": True, "rolling_resistance_unbonded": True,
                          "rolling_stiffness_basis": "kn", "twist_limit_basis": "shear"}[self.field]
        elif self.field == "wall_friction_deg":
            value = min(max(wall_friction_deg + strength, 0.0), 89.0)
        elif self.field == "deposit_friction_deg":
            value = min(max(particle_friction_deg + strength, 0.0), 89.0)
        else:  # consolidation_cohesion
            value = max(strength, 0.0)
        return dataclasses.replace(base, **{self.field: value})

    def apply(self, test: ShearTest, strength: float, moisture_pct: float, moisture_mean_pct: float) -> ShearTest:
        """``test`` (built on the base model) with this effect at ``strength``."""
        if strength == 0:
            return test
        if self.field == "young_pa":
            factor = 1.0 + strength * (moisture_pct - moisture_mean_pct) / 10.0
            if not factor > 0.05:
                factor = 0.05
            return test.replace(particle=dataclasses.replace(test.particle, young_pa=test.particle.young_pa * factor))
        wall = test.effects.wall_friction_deg if test.effects.wall_friction_deg is not None else test.wall.friction_deg
        eff = self.effects_at(test.effects, strength, wall_friction_deg=wall, particle_friction_deg=test.particle.friction_deg)
        return test.replace(effects=eff)

    def active_in(self, effects: Effects) -> bool:
        """Whether the study's own model has this effect on already."""
        if self.field == "young_pa":
            return False
        return self.field in effects.active()


LIBRARY: tuple[Candidate, ...] = (
    Candidate("bond_reformation", "switch", "bond_reformation", "on", 1.0, 0.0, 2.0,
              "bonds form on new contacts too (Yade setCohesionOnNewContacts)"),
    Candidate("rolling_stiffness_kn", "switch", "rolling_stiffness_basis", "on", 1.0, 0.0, 2.0,
              "rolling stiffness from kn instead of ks (ref. [12])"),
    Candidate("twist_limit_shear", "switch", "twist_limit_basis", "on", 1.0, 0.0, 2.0,
              "twisting moment capped by the shear force instead of the normal force (ref. [12])"),
    Candidate("rolling_resistance_unbonded", "switch", "rolling_resistance_unbonded", "on", 1.0, 0.0, 2.0,
              "rolling and twisting resistance on unbonded contacts too (Yade always_use_moment_law)"),
    Candidate("wall_friction", "strength", "wall_friction_deg", "deg", -15.0, -40.0, 30.0,
              "the sphere-wall friction angle changed by the strength [deg] from the steel's"),
    Candidate("consolidation_cohesion", "strength", "consolidation_cohesion", "-", 1.0, 0.0, 3.0,
              "bonds strengthened by c x the contact force once the normal load is on"),
    Candidate("young_modulus_moisture", "strength", "young_pa", "per 10 %", 0.5, -1.0, 1.0,
              "Young's modulus x (1 + strength (x - mean x) / 10 %) at moisture x"),
    Candidate("packing_density", "strength", "deposit_friction_deg", "deg", -20.0, -40.0, 20.0,
              "the sample deposited with the particle friction changed by the strength [deg] (negative: denser)"),
)

BY_NAME = {c.name: c for c in LIBRARY}


def candidate(name: str) -> Candidate:
    """The library's effect ``name``; StudyError (with a "did you mean") otherwise."""
    if name in BY_NAME:
        return BY_NAME[name]
    close = difflib.get_close_matches(name, list(BY_NAME), n=1)
    hint = f"; did you mean '{close[0]}'?" if close else f"; the library has {', '.join(BY_NAME)}"
    raise StudyError(f"--effects: unknown effect '{name}'{hint}")


def supported(c: Candidate, backend_effects: frozenset[str]) -> bool:
    """Whether a backend that models ``backend_effects`` (Backend.supported_effects) can run ``c``."""
    return c.field == "young_pa" or c.field in backend_effects


__all__ = ["BY_NAME", "Candidate", "LIBRARY", "candidate", "supported"]
