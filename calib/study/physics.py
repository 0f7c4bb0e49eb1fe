"""Checks across sections: can the paper's procedure deposit and shear this sample at all?

Each value here passes its own section's check, yet some combinations
cannot produce a sample: a particle too large for the scaled box, a time
step above the critical one, rolling resistance without rolling stiffness.
They are refused when the study is read, with the reason, rather than found
when the first deposition fails on a worker. (Frictionless particles are
refused in :mod:`calib.study.lab_section`, where the friction angle is read.)
"""

from __future__ import annotations

from typing import Mapping, Sequence

from calib.errors import StudyError
from calib.lab import MoistureCase
from calib.shear import BoxGeometry, Fidelity, ParticleMaterial, moisture_key, procedure
from calib.study.specs import ParameterSpace
from calib.study.toolkit import Ctx

#: The scaled box must be this many mean diameters long and wide. Fewer, and
#: the side walls rather than the grains carry the shear band (the paper's
#: box is 33 diameters wide, the smoke preset's 8).
MIN_BOX_DIAMETERS = 5.0
#: Each half of the scaled box must be this many mean diameters high, so that
#: the shear plane cuts through grains in both halves instead of sliding
#: between one grain layer and a lid. studies/tiny_yade.yaml, the smallest box
#: the project runs, has 1.4 diameters per half.
MIN_HALF_DIAMETERS = 1.25
def smallest_radius_m(particle: ParticleMaterial) -> float:
    """The smallest radius the generator can make (calib.shear.procedure.diameter_bounds): the one in Eq. 23."""
    return procedure.diameter_bounds(particle.diameter_mm, particle.diameter_std_mm)[0] / 2 * 1e-3


def critical_timestep_s(particle: ParticleMaterial, density_kg_m3: float, young_pa: float) -> float:
    """Eq. 23: min_i R_i sqrt(rho / E) over the radii the generator can make."""
    return procedure.critical_timestep(smallest_radius_m(particle), density_kg_m3, young_pa)


def check_box(ctx: Ctx, particle: ParticleMaterial, box: BoxGeometry, fidelity: Fidelity, where: str) -> None:
    """The particle fits the box at ``fidelity``'s scale (``where`` names the fidelity's field)."""
    scaled = box.scaled(fidelity.box_scale)
    d = particle.diameter_mm
    for label, size, need in (
        ("long", scaled.length_mm, MIN_BOX_DIAMETERS),
        ("wide", scaled.width_mm, MIN_BOX_DIAMETERS),
        ("high in its lower half", scaled.lower_height_mm, MIN_HALF_DIAMETERS),
        ("high in its upper half", scaled.upper_height_mm, MIN_HALF_DIAMETERS),
    ):
        if size < need * d:
            raise ctx.fail(
                "material.diameter_mm",
                f"is {d:g} mm, but the box at {where} (box_scale {fidelity.box_scale:g}) is {size:g} mm {label}, "
                f"{size / d:.2g} diameters; it must be at least {need:g} diameters for a sample to form there: "
                f"use a larger box_scale or a smaller particle",
            )


def check_timestep_factor(ctx: Ctx, fidelity: Fidelity, where: str) -> None:
    for name in ("timestep_factor", "deposit_timestep_factor"):
        value = getattr(fidelity, name)
        if value is not None and value > 1:
            raise ctx.fail(
                f"{where}.{name}",
                f"must be <= 1, got {value:g}: dt = factor x the critical step of Eq. 23, and a step "
                f"above it makes the explicit integration blow up",
            )


def check_lab_timesteps(
    ctx: Ctx, particle: ParticleMaterial, cases: Sequence[MoistureCase], where: Mapping[float, str]
) -> None:
    """Each lab time step (used with ``backend.timestep: lab``) is below Eq. 23's critical step."""
    for c in cases:
        if c.timestep_s is None:
            continue
        young = c.young_pa if c.young_pa is not None else particle.young_pa
        crit = critical_timestep_s(particle, c.density_kg_m3, young)
        if c.timestep_s > crit:
            at = where.get(moisture_key(c.moisture_pct), f"{ctx.label}: moisture_pct {c.moisture_pct:g}")
            raise StudyError(
                f"{at}: timestep_us is {c.timestep_s * 1e6:g} us, above the critical time step of Eq. 23, "
                f"R_min sqrt(rho/E) = {crit * 1e6:.3g} us (R_min {smallest_radius_m(particle) * 1e3:.3g} mm, "
                f"rho {c.density_kg_m3:g} kg/m^3, E {young:g} Pa): lower it, or use backend.timestep: fidelity"
            )


def check_resistance_stiffness(ctx: Ctx, particle: ParticleMaterial, parameters: ParameterSpace) -> None:
    """alpha_kr = 0 (alpha_ktw = 0) only with eta_roll (eta_twist) fixed at 0."""
    fixed = dict(parameters.fixed)
    for alpha, value, eta, stiff_eq, moment_eq, cap_eq, what in (
        ("alpha_kr", particle.alpha_kr, "eta" if parameters.tie_eta else "eta_roll", 15, 17, 19, "rolling"),
        ("alpha_ktw", particle.alpha_ktw, "eta" if parameters.tie_eta else "eta_twist", 16, 18, 20, "twisting"),
    ):
        if value > 0 or fixed.get(eta) == 0.0:
            continue
        raise ctx.fail(
            f"material.{alpha}",
            f"is 0, so contacts have no {what} stiffness (Eq. {stiff_eq}) and no {what} moment ever builds up "
            f"(Eq. {moment_eq}); parameters.{eta}, the cap on that moment (Eq. {cap_eq}), then has no effect and "
            f"cannot be calibrated: give {alpha} > 0 (the paper: 2) or fix parameters.{eta}: 0",
        )


def check_depositable(
    ctx: Ctx,
    particle: ParticleMaterial,
    box: BoxGeometry,
    fidelity: Fidelity,
    fidelity_where: str,
    cases: Sequence[MoistureCase],
    where: Mapping[float, str],
    parameters: ParameterSpace,
    timestep_source: str,
) -> None:
    """Every cross-section check; raises StudyError with the first problem."""
    check_resistance_stiffness(ctx, particle, parameters)
    check_box(ctx, particle, box, fidelity, fidelity_where)
    check_timestep_factor(ctx, fidelity, fidelity_where)
    if timestep_source == "lab":
        check_lab_timesteps(ctx, particle, cases, where)

