"""The direct shear box, steps 3-5 of the paper (section 2.4, Fig. 4).

Frame: origin at the lower box's inner bottom corner, x the shear
direction, z up. Walls (steel, see ``walls``):

* lower box (open top), moves in +x during shear: floor, four sides up to the
  shear plane z = h_low, and a rim (the paper's "square shape") in the shear
  plane that reaches back from its left wall under the gap it opens;
* upper box (open top and bottom), fixed, where the shear force is read:
  four sides from the shear plane up, and a rim in the shear plane reaching
  forward from its right wall over the lower box's protruding part. Its
  sides rise ``extra`` above the box top so that the dilating top layer
  cannot spill (the load plate stays inside it);
* fill frame above the upper box during deposition only;
* load plate: an infinite horizontal plane, massless, servo-controlled.

Steps: 3. bond touching pairs (setCohesionNow); 4. servo the plate down to
sigma_load until the force holds and the sample is at rest (then, under the
effect consolidation_cohesion, every intact bond gains c times its normal
force); 5. move the lower
box at the shear speed, sampling the mean force on the upper box over each
``sample_interval_mm``.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from calib.shear import Packing, ShearResult, ShearTest
from calib.shear import procedure as proc
from calib.backends.dem import contact as C
from calib.backends.dem import engine
from calib.backends.dem.engine import A_PLATE_Z, A_STEPS, A_UPPER_X, G_FRAME, G_LOWER, G_PLATE, G_UPPER, S_ALPHA, S_KREF, S_ON, S_TARGET, S_VMAX, Simulation
from calib.backends.dem.walls import WallSet
from calib.errors import BackendError

ENGINE_VERSION = "calib-dem 0.2"  # 0.2: moments on bonded contacts only (Yade 2023.02a's default)
SHEAR_BAND_DIAMETERS = 10.0  # shear-band thickness used in the inertial number


def geometry_m(test: ShearTest) -> tuple[float, float, float, float]:
    """Scaled box (length, width, lower height, upper height) in metres."""
    b = test.box
    return proc.box_m(b.length_mm, b.width_mm, b.lower_height_mm, b.upper_height_mm, test.fidelity.box_scale)


def timestep(test: ShearTest, rad_m: np.ndarray, mass_scale: float | None = None, deposit: bool = False) -> float:
    """dt = (test.timestep_s or factor * Eq. 23) * sqrt(mass_scale) (procedure.timestep).

    ``deposit``: the deposition's factor (``Fidelity.deposit_factor``) instead of the shear's.
    """
    p = test.particle
    factor = test.fidelity.deposit_factor if deposit else test.fidelity.timestep_factor
    return proc.timestep(test.timestep_s, factor, float(rad_m.min()), p.density_kg_m3, p.young_pa,
                         test.fidelity.mass_scale if mass_scale is None else mass_scale)


def make_params(test: ShearTest, dt: float, *, eta_r: float | None = None, eta_tw: float | None = None,
                cohesion: bool = True, effects: bool = True, damping: float | None = None,
                friction_deg: float | None = None) -> np.ndarray:
    """The kernel parameter vector for ``test``.

    ``friction_deg`` replaces the particle friction angle (deposition under the
    effect ``deposit_friction_deg``); the sphere-wall angle is then the smaller
    of it and the wall's, as Yade takes it.
    """
    p = test.particle
    e = test.effects
    P = C.new_params()
    P[C.P_E] = p.young_pa
    P[C.P_NU] = p.stiffness_ratio
    phi = p.friction_deg if friction_deg is None else friction_deg
    P[C.P_TANPHI] = math.tan(math.radians(phi))
    P[C.P_ETAR] = p.eta_roll if eta_r is None else eta_r
    P[C.P_ETATW] = p.eta_twist if eta_tw is None else eta_tw
    P[C.P_AKR] = p.alpha_kr
    P[C.P_AKTW] = p.alpha_ktw
    P[C.P_DT] = dt
    P[C.P_SCOH] = p.cohesion_normal_pa if cohesion else 0.0
    P[C.P_TCOH] = p.cohesion_shear_pa if cohesion else 0.0
    P[C.P_EW] = test.wall.young_pa
    P[C.P_NUW] = test.wall.stiffness_ratio
    wall_phi = test.wall.friction_deg
    if effects:
        P[C.P_ROLL_KN] = 1.0 if e.rolling_stiffness_basis == "kn" else 0.0
        P[C.P_TWIST_SHEAR] = 1.0 if e.twist_limit_basis == "shear" else 0.0
        P[C.P_REFORM] = 1.0 if (e.bond_reformation and cohesion) else 0.0
        P[C.P_CONSOL] = e.consolidation_cohesion if cohesion else 0.0
        P[C.P_MOMENT_ALWAYS] = 1.0 if e.rolling_resistance_unbonded else 0.0
        if e.wall_friction_deg is not None:
            wall_phi = e.wall_friction_deg
    P[C.P_TANPHIW] = math.tan(math.radians(min(wall_phi, phi)))  # Yade: min of both angles
    P[C.P_DAMP] = test.damping if damping is None else damping
    P[C.P_GZ] = -test.gravity_m_s2
    return P


def build_walls(L: float, W: float, hl: float, hu: float, rim: float, frame_top: float | None, extra: float) -> WallSet:
    """All walls of the shear box (see the module docstring)."""
    w = WallSet.empty()
    H = hl + hu
    top = H + extra
    # lower box (group moves in x)
    w.add("lower.floor", 2, 0.0, 0.0, L, 0.0, W, G_LOWER)
    w.add("lower.left", 0, 0.0, 0.0, W, 0.0, hl, G_LOWER)
    w.add("lower.right", 0, L, 0.0, W, 0.0, hl, G_LOWER)
    w.add("lower.front", 1, 0.0, 0.0, hl, 0.0, L, G_LOWER)
    w.add("lower.back", 1, W, 0.0, hl, 0.0, L, G_LOWER)
    w.add("lower.rim", 2, hl, -rim, 0.0, 0.0, W, G_LOWER)
    # upper box (fixed)
    w.add("upper.left", 0, 0.0, 0.0, W, hl, top, G_UPPER)
    w.add("upper.right", 0, L, 0.0, W, hl, top, G_UPPER)
    w.add("upper.front", 1, 0.0, hl, top, 0.0, L, G_UPPER)
    w.add("upper.back", 1, W, hl, top, 0.0, L, G_UPPER)
    w.add("upper.rim", 2, hl, L, L + rim, 0.0, W, G_UPPER)
    # load plate: an infinite plane at z = offset of its group
    big = 10.0 * (L + W + H)
    w.add("plate", 2, 0.0, -big, big, -big, big, G_PLATE)
    if frame_top is not None and frame_top > top:
        w.add("frame.left", 0, 0.0, 0.0, W, top, frame_top, G_FRAME)
        w.add("frame.right", 0, L, 0.0, W, top, frame_top, G_FRAME)
        w.add("frame.front", 1, 0.0, top, frame_top, 0.0, L, G_FRAME)
        w.add("frame.back", 1, W, top, frame_top, 0.0, L, G_FRAME)
    return w


def inertial_number(test: ShearTest, mean_d_m: float) -> float:
    """I = gamma_dot d sqrt(rho' / p), gamma_dot = v / (SHEAR_BAND_DIAMETERS d), rho' mass-scaled."""
    f = test.fidelity
    v = f.shear_speed_mm_s * 1e-3
    gamma = v / (SHEAR_BAND_DIAMETERS * mean_d_m)
    rho = test.particle.density_kg_m3 * f.mass_scale
    return gamma * mean_d_m * math.sqrt(rho / (test.normal_stress_kpa * 1e3))


def set_threads(threads: int) -> int:
    """The engine's thread count for the next runs (see ``engine.set_threads``); returns it.

    ``threads`` < 1 ("auto"; a job of an executor resolves it before, see
    ``calib.jobs.job_threads``) takes Numba's whole pool (by default every core).
    """
    if int(threads) < 1:
        threads = numba.config.NUMBA_NUM_THREADS
    return engine.set_threads(int(threads))


def run_shear(test: ShearTest, packing: Packing) -> ShearResult:
    """Steps 3-5 on a deposited packing."""
    t_start = time.perf_counter()
    fid = test.fidelity
    L, W, hl, hu = geometry_m(test)
    pos = packing.positions_mm * 1e-3
    rad = packing.radii_mm * 1e-3
    if pos.shape[0] == 0:
        raise BackendError("dem: the packing has no spheres")
    dt = timestep(test, rad)
    P = make_params(test, dt)
    walls = build_walls(L, W, hl, hu, rim=proc.shear_rim_m(fid.shear_distance_mm, float(rad.max()), float(rad.mean())),
                        frame_top=None, extra=proc.top_extra_m(float(rad.mean())))
    sim = Simulation(pos, rad, P, walls, test.particle.density_kg_m3, fid.mass_scale)
    area = L * W
    wall_s: dict[str, float] = {}
    steps: dict[str, int] = {}

    # Step 3: bonds between touching particles (setCohesionNow)
    t0 = time.perf_counter()
    sim.activate_touching()
    bonds_made = sim.bond_touching() if (test.particle.cohesion_normal_pa > 0 or test.particle.cohesion_shear_pa > 0) else 0
    wall_s["bond"] = time.perf_counter() - t0
    steps["bond"] = 0

    # Step 4: the load plate, servo-controlled to sigma_load
    t0 = time.perf_counter()
    target = test.normal_stress_kpa * 1e3 * area
    kn_wall = proc.wall_kn(float(rad.mean()), test.particle.young_pa, test.wall.young_pa)
    v_shear = fid.shear_speed_mm_s * 1e-3
    sim.goff[G_PLATE, 2] = float((sim.pos[:, 2] + sim.rad).max())
    sim.servo[S_ON] = 1.0
    sim.servo[S_TARGET] = target
    sim.servo[S_ALPHA] = proc.SERVO_ALPHA
    sim.servo[S_VMAX] = proc.load_speed_cap(v_shear)
    sim.servo[S_KREF] = kn_wall
    sim.rebuild()
    chunk = proc.load_chunk_steps(fid.sample_interval_mm, v_shear, dt)
    load_max = proc.load_max_steps(chunk, fid.deposit_max_steps)
    good = 0
    f_mean = 0.0
    while sim.steps < load_max:
        sim.acc[:] = 0.0
        sim.step(chunk)
        f_mean = sim.acc[A_PLATE_Z] / max(sim.acc[A_STEPS], 1.0)
        good = good + 1 if proc.loading_chunk_ok(f_mean, target, sim.unbalanced()) else 0
        if good >= proc.LOAD_GOOD_CHUNKS:
            break
    load_converged = good >= proc.LOAD_GOOD_CHUNKS
    steps["load"] = sim.steps
    wall_s["load"] = time.perf_counter() - t0
    unb_load = sim.unbalanced()
    z_plate0 = float(sim.goff[G_PLATE, 2])
    # effect consolidation_cohesion: the load is on, each intact bond gains c x its normal force now
    consolidated = -1
    if P[C.P_CONSOL] > 0.0:
        consolidated = int(C.consolidate(sim.pi.shape[0], sim.pi, sim.pj, sim.pos, sim.rad, sim.P, sim.active, sim.bonded, sim.adh))

    # Step 5: shear the lower box
    t0 = time.perf_counter()
    s_load = sim.steps
    sim.servo[S_VMAX] = proc.shear_speed_cap(v_shear)
    n_samples = proc.sample_count(fid.shear_distance_mm, fid.sample_interval_mm)
    per_sample = proc.steps_per_sample(fid.sample_interval_mm, v_shear, dt)
    sim.gvel[G_LOWER, 0] = proc.grid_speed(fid.sample_interval_mm, per_sample, dt)
    disp = [0.0]
    force = [sim.acc[A_UPPER_X] / max(sim.acc[A_STEPS], 1.0)]
    normal = [f_mean / area]
    plate = [z_plate0]
    for _ in range(n_samples):
        sim.acc[:] = 0.0
        sim.step(per_sample)
        k = max(sim.acc[A_STEPS], 1.0)
        disp.append(float(sim.goff[G_LOWER, 0]))
        force.append(float(sim.acc[A_UPPER_X] / k))
        normal.append(float(sim.acc[A_PLATE_Z] / k / area))
        plate.append(float(sim.goff[G_PLATE, 2]))
        if not math.isfinite(force[-1]) or not np.isfinite(sim.pos).all():
            raise BackendError(f"dem: the simulation became unstable (non-finite state) at shear displacement {disp[-1] * 1e3:.3f} mm; "
                               f"lower fidelity.timestep_factor")
    steps["shear"] = sim.steps - s_load
    wall_s["shear"] = time.perf_counter() - t0

    d_mm = np.asarray(disp) * 1e3
    f_n = np.asarray(force)
    tau = f_n / area * 1e-3
    tau_max, d_peak = ShearResult.peak(d_mm, tau)
    contacts = sim.contacts_pp() + int(sim.wsum[1])
    intact = sim.bonds_intact()
    formed = sim.bonds_formed()
    z_top = float(sim.goff[G_PLATE, 2])
    outside = (sim.pos[:, 2] < -1e-4) | (sim.pos[:, 2] > z_top + 1e-4) | (sim.pos[:, 1] < -1e-4) | (sim.pos[:, 1] > W + 1e-4)
    diag = {
        "escaped_spheres": float(outside.sum()),
        "dt_s": dt,
        "mass_scale": float(fid.mass_scale),
        "inertial_number": inertial_number(test, 2.0 * float(rad.mean())),
        "unbalanced_after_load": unb_load,
        "load_converged": float(load_converged),
        "plate_z_after_load_mm": z_plate0 * 1e3,
        "bonds_at_setcohesion": float(bonds_made),
        "rebuilds": float(sim.rebuilds),
        "unbalanced_end": sim.unbalanced(),
        "coordination_end": sim.coordination(),
        "packing_unbalanced_force": float(packing.meta.get("unbalanced_force", float("nan"))),
        "run_s": time.perf_counter() - t_start,
        "threads": float(engine.get_threads()),
    }
    if consolidated >= 0:
        diag["bonds_consolidated"] = float(consolidated)
    return ShearResult(
        displacement_mm=d_mm,
        shear_force_n=f_n,
        shear_stress_kpa=tau,
        plate_z_mm=np.asarray(plate) * 1e3,
        normal_stress_kpa=np.asarray(normal) * 1e-3,
        tau_max_kpa=tau_max,
        displacement_at_peak_mm=d_peak,
        counts={"spheres": int(sim.n), "contacts": int(contacts), "bonds_intact": int(intact), "bonds_broken": int(formed - intact)},
        steps=steps,
        wall_s=wall_s,
        diagnostics=diag,
    )
