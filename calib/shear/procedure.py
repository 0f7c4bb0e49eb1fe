"""The arithmetic of the paper's shear-box procedure, shared by every engine.

Section 2.4 of the paper: 1 generate the spheres, 2 deposit them under
gravity, 3 bond touching spheres (setCohesionNow), 4 servo the load plate to
the normal stress, 5 shear the lower box and read the horizontal force on the
upper box. The numbers of that procedure — how many spheres, the time step,
the servo's gain and caps, when loading ends, the sampling grid, where the
walls end — live here once. The in-house engine imports this module; the Yade
backend's driver copies it beside the script that runs inside Yade (as
``calib_procedure.py``), so that the two engines cannot drift apart by hand.

Pure Python (``math`` only): it must import inside Yade's own interpreter.
Lengths in metres, times in seconds, forces in newtons unless a name says
otherwise.
"""

from __future__ import annotations

import math

# --------------------------------------------------------------------------- step 1: generation

#: 21 000 spheres of 1.8 +- 0.1 mm in 60 x 60 x 30 mm (the paper): the solid
#: fraction of the generated spheres over the whole box
PACKING_FRACTION = 0.5993
#: diameters are normal, clipped at this many standard deviations (and at
#: DIAMETER_FLOOR x the mean, so that none is tiny)
DIAMETER_CLIP_SD = 3.0
DIAMETER_FLOOR = 0.2


def sphere_count(length_mm: float, width_mm: float, height_mm: float, diameter_mm: float, diameter_std_mm: float) -> int:
    """Spheres that fill a box at the paper's solid fraction (mean volume of a normal diameter)."""
    mean_volume = math.pi / 6.0 * (diameter_mm**3 + 3.0 * diameter_mm * diameter_std_mm**2)
    return max(2, int(round(PACKING_FRACTION * length_mm * width_mm * height_mm / mean_volume)))


def diameter_bounds(mean: float, sd: float) -> tuple[float, float]:
    """(smallest, largest) diameter that generation keeps."""
    return max(mean - DIAMETER_CLIP_SD * sd, DIAMETER_FLOOR * mean), mean + DIAMETER_CLIP_SD * sd


def box_m(length_mm: float, width_mm: float, lower_height_mm: float, upper_height_mm: float, scale: float) -> tuple[float, float, float, float]:
    """The box scaled by the fidelity's box_scale: (length, width, lower height, upper height) [m]."""
    return tuple(v * scale * 1e-3 for v in (length_mm, width_mm, lower_height_mm, upper_height_mm))  # type: ignore[return-value]


# --------------------------------------------------------------------------- time step


def critical_timestep(r_min_m: float, density_kg_m3: float, young_pa: float) -> float:
    """Eq. 23: min_i R_i sqrt(rho_i / E_i)."""
    return r_min_m * math.sqrt(density_kg_m3 / young_pa)


def timestep(timestep_s: float | None, factor: float, r_min_m: float, density_kg_m3: float, young_pa: float, mass_scale: float) -> float:
    """dt = (timestep_s or factor x Eq. 23) x sqrt(mass_scale).

    Mass scaling multiplies every inertia by mass_scale, so the critical step
    grows by its square root; an explicit ``timestep_s`` (Table 1) is the step
    of the unscaled system.
    """
    base = timestep_s if timestep_s is not None else factor * critical_timestep(r_min_m, density_kg_m3, young_pa)
    return float(base) * math.sqrt(mass_scale)


# --------------------------------------------------------------------------- walls

#: the upper box's sides rise this many mean radii above the box top, so that the
#: dilating top layer cannot spill (the load plate stays inside them)
TOP_EXTRA_RADII = 4.0
#: the fill frame above the box reaches this many largest radii above the cloud
FRAME_EXTRA_RADII = 4.0
#: the rims (the paper's "square shapes") reach this many mean radii while depositing
DEPOSIT_RIM_RADII = 2.0
#: the load plate's thickness where an engine needs one (Yade's box), in mean radii
PLATE_THICKNESS_RADII = 4.0


def top_extra_m(r_mean_m: float) -> float:
    return TOP_EXTRA_RADII * r_mean_m


def frame_top_m(cloud_top_m: float, r_max_m: float) -> float:
    return cloud_top_m + FRAME_EXTRA_RADII * r_max_m


def deposit_rim_m(r_mean_m: float) -> float:
    return DEPOSIT_RIM_RADII * r_mean_m


def shear_rim_m(shear_distance_mm: float, r_max_m: float, r_mean_m: float) -> float:
    """While shearing, each rim reaches past the shear distance by a diameter, so no gap opens."""
    return max(shear_distance_mm * 1e-3 + 2.0 * r_max_m, DEPOSIT_RIM_RADII * r_mean_m)


def wall_kn(radius_m: float, young_sphere_pa: float, young_wall_pa: float) -> float:
    """kn of a sphere-wall contact (the wall's "radius" is the sphere's, Eq. 3)."""
    a = young_wall_pa * radius_m
    b = young_sphere_pa * radius_m
    return 2.0 * a * b / (a + b)


# --------------------------------------------------------------------------- step 2: deposition

#: the unbalanced force is checked this often while depositing (steps)
DEPOSIT_CHECK_STEPS = 200


# --------------------------------------------------------------------------- step 4: the load plate

#: fraction of the force error closed per step by the plate's contact stiffness
SERVO_ALPHA = 0.3
#: loading ends when |mean plate force - target| / target < LOAD_TOLERANCE ...
LOAD_TOLERANCE = 0.02
#: ... and the unbalanced force < LOAD_UNBALANCED, LOAD_GOOD_CHUNKS chunks in a row
LOAD_UNBALANCED = 0.02
LOAD_GOOD_CHUNKS = 3
#: the plate's speed cap while loading: max(LOAD_SPEED_FACTOR v_shear, LOAD_SPEED_MIN_M_S)
LOAD_SPEED_FACTOR = 10.0
LOAD_SPEED_MIN_M_S = 5e-3
#: the plate's speed cap while shearing, in shear speeds
SHEAR_SPEED_CAP = 5.0
#: a loading chunk covers this fraction of one sample interval of shear travel, within bounds
CHUNK_FRACTION = 0.02
CHUNK_MIN_STEPS = 50
CHUNK_MAX_STEPS = 500
#: loading gives up after max(LOAD_MAX_CHUNKS chunks, LOAD_MAX_DEPOSIT_SHARE x deposit_max_steps)
LOAD_MAX_CHUNKS = 20
LOAD_MAX_DEPOSIT_SHARE = 0.5


def load_speed_cap(v_shear_m_s: float) -> float:
    return max(LOAD_SPEED_FACTOR * v_shear_m_s, LOAD_SPEED_MIN_M_S)


def shear_speed_cap(v_shear_m_s: float) -> float:
    return SHEAR_SPEED_CAP * v_shear_m_s


def load_chunk_steps(sample_interval_mm: float, v_shear_m_s: float, dt: float) -> int:
    """Steps per loading chunk (the plate force is averaged over a chunk)."""
    if v_shear_m_s <= 0.0:
        return 200
    chunk = int(round(CHUNK_FRACTION * sample_interval_mm * 1e-3 / (v_shear_m_s * dt)))
    return min(max(CHUNK_MIN_STEPS, chunk), CHUNK_MAX_STEPS)


def load_max_steps(chunk_steps: int, deposit_max_steps: int) -> int:
    return max(LOAD_MAX_CHUNKS * chunk_steps, int(LOAD_MAX_DEPOSIT_SHARE * deposit_max_steps))


def servo_velocity(plate_force_n: float, target_n: float, plate_kn: float, kn_ref: float, dt: float, cap: float) -> float:
    """The massless plate's velocity: alpha (F - F0) / (max(sum kn, kn_ref) dt), within +-cap (> 0: up)."""
    v = SERVO_ALPHA * (plate_force_n - target_n) / (max(plate_kn, kn_ref) * dt)
    return min(max(v, -cap), cap)


def loading_chunk_ok(mean_plate_force_n: float, target_n: float, unbalanced: float) -> bool:
    """Whether one loading chunk meets the end-of-loading criterion."""
    return abs(mean_plate_force_n - target_n) / target_n < LOAD_TOLERANCE and unbalanced < LOAD_UNBALANCED


# --------------------------------------------------------------------------- step 5: shearing


def sample_count(shear_distance_mm: float, sample_interval_mm: float) -> int:
    """Samples after the first (which is the state at the end of loading)."""
    return max(1, int(round(shear_distance_mm / sample_interval_mm)))


def steps_per_sample(sample_interval_mm: float, v_shear_m_s: float, dt: float) -> int:
    return max(1, int(round(sample_interval_mm * 1e-3 / (v_shear_m_s * dt))))


def grid_speed(sample_interval_mm: float, per_sample: int, dt: float) -> float:
    """The lower box's speed trimmed (by < 1 / (2 per_sample)) so that samples fall on the interval grid."""
    return sample_interval_mm * 1e-3 / (per_sample * dt)
