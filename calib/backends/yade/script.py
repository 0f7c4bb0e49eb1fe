# Runs INSIDE Yade (2023.02a, its own Python 3.11); calib never imports it.
#
#   PYTHONPATH=. yade -n -x -L calib_yade_quiet script.py test.json result.json
#
# test.json: {"job": "shear" | "deposit", "test": ShearTest.to_dict()}
# result.json: ShearResult.to_dict() (job "shear") or {"packing": ...} (job
# "deposit"), plus "yade_version"; on failure {"error": "..."} and exit 1.
#
# The paper's five steps (section 2.4): 1 generate, 2 deposit under gravity,
# 3 bond touching spheres (setCohesionNow), 4 servo the load plate to the
# normal stress, 5 shear the lower box in +x and read the horizontal force on
# the upper box. Frame: origin at the lower box's inner bottom corner, x the
# shear direction, z up. Units: the JSON speaks mm/kPa, this script SI.
import json
import math
import random
import sys
import time
import traceback

import yade
from yade import utils
from yade.wrapper import (
    Bo1_Box_Aabb,
    Bo1_Sphere_Aabb,
    CohFrictMat,
    ForceResetter,
    FrictMat,
    Ig2_Box_Sphere_ScGeom6D,
    Ig2_Sphere_Sphere_ScGeom6D,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_CohFrictMat_CohFrictMat_CohFrictPhys,
    Ip2_FrictMat_FrictMat_FrictPhys,
    Law2_ScGeom6D_CohFrictPhys_CohesionMoment,
    Law2_ScGeom_FrictPhys_CundallStrack,
    NewtonIntegrator,
    PyRunner,
)

O = yade.wrapper.Omega()
MM = 1e-3  # m per mm

# Servo of the massless load plate: each step it moves by
# GAIN * (F_plate - F_target) / K_plate, where K_plate is the summed normal
# stiffness of its current contacts, never faster than SERVO_MAX_SPEED_M_S.
SERVO_GAIN = 0.3
SERVO_MAX_SPEED_M_S = 0.05
LOAD_TOLERANCE = 0.02  # |F - F_target| / F_target that ends step 4
LOAD_HOLD_STEPS = 200  # ... when held that long
LOAD_MAX_STEPS = 200_000
DEPOSIT_CHUNK_STEPS = 2_000


# --------------------------------------------------------------------------- helpers


def fail(result_path, message):
    with open(result_path, "w") as fh:
        json.dump({"error": message, "yade_version": yade.config.version}, fh)
    sys.exit(1)


def sphere_radii_m(particle, count, rng):
    """Normal distribution d = mean +- std (paper 2.4), truncated at 3 std."""
    mean, std = particle["diameter_mm"] * MM, particle["diameter_std_mm"] * MM
    radii = []
    while len(radii) < count:
        d = rng.gauss(mean, std) if std > 0 else mean
        if abs(d - mean) <= 3 * std:
            radii.append(0.5 * d)
    return radii


class Box:
    """Inner size of the scaled shear box [m] and where its walls are."""

    def __init__(self, test):
        scale = test["fidelity"]["box_scale"]
        b = test["box"]
        self.length = b["length_mm"] * scale * MM
        self.width = b["width_mm"] * scale * MM
        self.lower = b["lower_height_mm"] * scale * MM
        self.upper = b["upper_height_mm"] * scale * MM
        self.height = self.lower + self.upper
        self.area = self.length * self.width
        self.shear = test["fidelity"]["shear_distance_mm"] * MM
        self.thick = 2.0 * test["particle"]["diameter_mm"] * MM  # wall thickness


def build_walls(box, wall_mat, fill_height):
    """Box bodies of the lower box, the upper box (with the hopper above it).

    Lower box: bottom + 4 sides up to the shear plane, and a rim in -x at the
    shear plane that keeps covering the upper box's open bottom as the lower
    box moves away in +x. Upper box: 4 sides from the shear plane up to
    ``fill_height`` (the open-bottomed hopper of the paper's deposition is its
    continuation), and a rim in +x at the shear plane over the part of the
    lower box that slides out. Returns (lower ids, upper ids).
    """
    L, W, t, s = box.length, box.width, box.thick, box.shear
    zl, zu = box.lower, fill_height
    reach = s + t  # rims cover the whole shear distance

    def add(lo, hi):
        centre = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
        half = tuple(0.5 * (b - a) for a, b in zip(lo, hi))
        return O.bodies.append(utils.box(centre, half, fixed=True, material=wall_mat))

    lower = [
        add((-t - reach, -t, -t), (L + t, W + t, 0.0)),  # bottom
        add((-t, -t, 0.0), (0.0, W + t, zl)),  # x = 0 side
        add((L, -t, 0.0), (L + t, W + t, zl)),  # x = L side
        add((-t, -t, 0.0), (L + t, 0.0, zl)),  # y = 0 side
        add((-t, W, 0.0), (L + t, W + t, zl)),  # y = W side
        add((-t - reach, -t, zl - t), (-t, W + t, zl)),  # rim in -x at the shear plane
    ]
    upper = [
        add((-t, -t, zl), (0.0, W + t, zu)),
        add((L, -t, zl), (L + t, W + t, zu)),
        add((-t, -t, zl), (L + t + reach, 0.0, zu)),
        add((-t, W, zl), (L + t + reach, W + t, zu)),
        add((L + t, -t, zl), (L + t + reach, W + t, zl + t)),  # rim in +x at the shear plane
    ]
    return lower, upper


def loose_cloud(box, particle, seed):
    """Step 1: spheres on a jittered lattice over the box footprint.

    As many as fill the whole box (both halves) at a solid fraction of 0.6,
    stacked upwards from the bottom; returns (centres, radii) in m.
    """
    rng = random.Random(seed)
    d = particle["diameter_mm"] * MM
    mean_volume = math.pi / 6 * d**3
    count = max(1, int(round(0.6 * box.area * box.height / mean_volume)))
    radii = sphere_radii_m(particle, count, rng)
    pitch = 2.0 * max(radii) * 1.05
    nx = max(1, int(box.length // pitch))
    ny = max(1, int(box.width // pitch))
    gap_x = (box.length - nx * pitch) / 2 + pitch / 2
    gap_y = (box.width - ny * pitch) / 2 + pitch / 2
    jitter = 0.025 * pitch
    centres = []
    for i in range(count):
        layer, k = divmod(i, nx * ny)
        ix, iy = divmod(k, ny)
        centres.append(
            (
                gap_x + ix * pitch + rng.uniform(-jitter, jitter),
                gap_y + iy * pitch + rng.uniform(-jitter, jitter),
                pitch / 2 + layer * pitch + rng.uniform(-jitter, jitter),
            )
        )
    return centres, radii


def sphere_ids():
    return [b.id for b in O.bodies if isinstance(b.shape, yade.wrapper.Sphere)]


def count_contacts(spheres):
    sset = set(spheres)
    contacts = bonds = 0
    for i in O.interactions:
        if not i.isReal or i.id1 not in sset or i.id2 not in sset:
            continue
        contacts += 1
        phys = i.phys
        if isinstance(phys, yade.wrapper.CohFrictPhys) and not phys.cohesionBroken:
            # a bond of zero strength acts as a plain contact: not counted
            if phys.normalAdhesion > 0 or phys.shearAdhesion > 0:
                bonds += 1
    return contacts, bonds


def coordination(spheres):
    contacts, _ = count_contacts(spheres)
    return 2.0 * contacts / max(1, len(spheres))


# --------------------------------------------------------------------------- the test


class ShearBox:
    def __init__(self, test):
        self.test = test
        self.box = Box(test)
        self.particle = test["particle"]
        self.fid = test["fidelity"]
        self.mass_scale = float(self.fid["mass_scale"])
        self.steps = {}
        self.wall_s = {}
        self.diagnostics = {}
        self.bonds_created = 0
        self.samples = []
        self.plate = None
        self.target_force = test["normal_stress_kpa"] * 1e3 * self.box.area

    # ------------------------------------------------------------ scene
    def materials(self):
        p, w, eff = self.particle, self.test["wall"], self.test["effects"]
        self.sphere_mat = O.materials.append(
            CohFrictMat(
                young=p["young_pa"],
                poisson=p["stiffness_ratio"],  # ks / kn (Eq. 4)
                density=p["density_kg_m3"] * self.mass_scale,  # inertia only: gravity is divided back
                frictionAngle=math.radians(p["friction_deg"]),
                normalCohesion=p["cohesion_normal_pa"],  # Eq. 10
                shearCohesion=p["cohesion_shear_pa"],  # Eq. 11
                isCohesive=True,
                fragile=True,  # a bond breaks once its strength is exceeded
                momentRotationLaw=True,
                etaRoll=p["eta_roll"],  # Eq. 19
                etaTwist=p["eta_twist"],  # Eq. 20
                alphaKr=p["alpha_kr"],  # Eq. 15
                alphaKtw=p["alpha_ktw"],  # Eq. 16
                label="particles",
            )
        )
        wall_friction = w["friction_deg"] if eff.get("wall_friction_deg") is None else eff["wall_friction_deg"]
        self.wall_friction_deg = wall_friction
        # FrictMat walls: no cohesive Ip2 ever runs on a wall contact (a
        # CohFrictMat wall with setCohesionNow segfaults Yade 2023.02a).
        self.wall_mat = O.materials.append(
            FrictMat(
                young=w["young_pa"],
                poisson=w["stiffness_ratio"],
                density=w["density_kg_m3"],
                frictionAngle=math.radians(wall_friction),
                label="steel",
            )
        )

    def engines(self):
        g = self.test["gravity_m_s2"]
        O.engines = [
            ForceResetter(),
            InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()]),
            InteractionLoop(
                [Ig2_Sphere_Sphere_ScGeom6D(), Ig2_Box_Sphere_ScGeom6D()],
                [
                    Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(label="cohesive_ip"),
                    Ip2_FrictMat_FrictMat_FrictPhys(),  # walls: friction = min(sphere, wall)
                ],
                [
                    Law2_ScGeom6D_CohFrictPhys_CohesionMoment(
                        useIncrementalForm=True,  # Eqs. 17-18; the total form warns per contact per step
                        always_use_moment_law=True,  # moments survive a broken bond
                        label="cohesive_law",
                    ),
                    Law2_ScGeom_FrictPhys_CundallStrack(),
                ],
            ),
            PyRunner(command="shearbox.servo()", iterPeriod=1, dead=True, label="servo_runner"),
            PyRunner(command="shearbox.record()", iterPeriod=1, dead=True, label="record_runner"),
            # Eq. 24; gravity over mass_scale keeps the weight unscaled
            NewtonIntegrator(damping=self.test["damping"], gravity=(0, 0, -g / self.mass_scale), label="newton"),
        ]

    def timestep(self, radii):
        if self.test.get("timestep_s"):
            return float(self.test["timestep_s"])
        p = self.particle
        density = p["density_kg_m3"] * self.mass_scale
        return self.fid["timestep_factor"] * min(radii) * math.sqrt(density / p["young_pa"])  # Eq. 23

    def add_spheres(self, centres, radii):
        ids = []
        for c, r in zip(centres, radii):
            ids.append(O.bodies.append(utils.sphere(c, r, material=self.sphere_mat)))
        self.spheres = ids
        return ids

    # ------------------------------------------------------------ steps
    def setup(self, packing):
        O.reset()
        self.materials()
        if packing is None:
            centres, radii = loose_cloud(self.box, self.particle, self.test["seed"])
        else:
            centres = [tuple(c * MM for c in p) for p in packing["positions_mm"]]
            radii = [r * MM for r in packing["radii_mm"]]
        top = max(c[2] + r for c, r in zip(centres, radii))
        self.fill_height = max(top, self.box.height) + 2 * max(radii)
        self.lower_ids, self.upper_ids = build_walls(self.box, self.wall_mat, self.fill_height)
        self.add_spheres(centres, radii)
        self.engines()
        O.dt = self.timestep(radii)
        self.diagnostics["dt_s"] = O.dt

    def deposit(self):
        """Step 2: settle under gravity until the unbalanced force drops."""
        t0 = time.perf_counter()
        limit = int(self.fid["deposit_max_steps"])
        threshold = float(self.fid["deposit_unbalanced"])
        steps = 0
        unbalanced = float("inf")
        while steps < limit:
            n = min(DEPOSIT_CHUNK_STEPS, limit - steps)
            O.run(n, True)
            steps += n
            # Yade's unbalancedForce() counts gravity in the body forces.
            unbalanced = utils.unbalancedForce()
            if unbalanced < threshold:
                break
        self.steps["deposit"] = steps
        self.wall_s["deposit"] = time.perf_counter() - t0
        self.diagnostics["deposit_unbalanced"] = unbalanced
        self.diagnostics["deposit_converged"] = float(unbalanced < threshold)
        return unbalanced

    def bond(self):
        """Step 3: bond every touching pair of spheres (setCohesionNow)."""
        t0 = time.perf_counter()
        ip = O.engines[2].physDispatcher.functors[0]
        ip.setCohesionNow = True
        O.run(1, True)
        # the flag clears itself once the cohesive functor ran on a contact;
        # with no contact at all it would stay on and bond later contacts
        ip.setCohesionNow = False
        if self.test["effects"].get("bond_reformation"):
            ip.setCohesionOnNewContacts = True
        _, self.bonds_created = count_contacts(self.spheres)
        self.steps["bond"] = 1
        self.wall_s["bond"] = time.perf_counter() - t0

    def plate_force(self):
        # O.forces excludes gravity; the plate is massless anyway
        return O.forces.f(self.plate)[2]

    def servo(self):
        force = self.plate_force()  # > 0: the spheres push the plate up
        stiffness = 0.0
        for i in O.interactions.withBody(self.plate):
            if i.isReal:
                stiffness += i.phys.kn
        error = force - self.target_force
        if stiffness > 0:
            speed = SERVO_GAIN * error / stiffness / O.dt
        else:
            speed = -SERVO_MAX_SPEED_M_S
        speed = max(-SERVO_MAX_SPEED_M_S, min(SERVO_MAX_SPEED_M_S, speed))
        O.bodies[self.plate].state.vel = (0, 0, speed)

    def load(self):
        """Step 4: lower the plate onto the sample and hold the normal stress."""
        t0 = time.perf_counter()
        top = max(O.bodies[i].state.pos[2] + O.bodies[i].shape.radius for i in self.spheres)
        L, W, t, reach = self.box.length, self.box.width, self.box.thick, self.box.shear + self.box.thick
        lo = (-t - reach, -t - reach, top)
        hi = (L + t + reach, W + t + reach, top + t)
        centre = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
        half = tuple(0.5 * (b - a) for a, b in zip(lo, hi))
        self.plate = O.bodies.append(utils.box(centre, half, fixed=True, material=self.wall_mat))
        self.plate_half = half[2]
        runner = [e for e in O.engines if getattr(e, "label", "") == "servo_runner"][0]
        runner.dead = False
        steps = 0
        held = 0
        while steps < LOAD_MAX_STEPS and held < LOAD_HOLD_STEPS:
            O.run(LOAD_HOLD_STEPS, True)
            steps += LOAD_HOLD_STEPS
            rel = abs(self.plate_force() - self.target_force) / self.target_force
            held = held + LOAD_HOLD_STEPS if rel < LOAD_TOLERANCE else 0
        self.steps["load"] = steps
        self.wall_s["load"] = time.perf_counter() - t0
        self.diagnostics["load_force_error"] = (self.plate_force() - self.target_force) / self.target_force

    def upper_force_x(self):
        """Horizontal force the spheres exert on the upper box (+x)."""
        return sum(O.forces.f(i)[0] for i in self.upper_ids)

    def record(self):
        self.samples.append(
            (
                O.bodies[self.lower_ids[0]].state.pos[0] - self.lower_x0,
                self.upper_force_x(),
                O.bodies[self.plate].state.pos[2] - self.plate_half,
                self.plate_force(),
            )
        )

    def shear(self):
        """Step 5: move the lower box in +x; sample the upper box's force."""
        t0 = time.perf_counter()
        speed = self.fid["shear_speed_mm_s"] * MM
        for i in self.lower_ids:
            O.bodies[i].state.vel = (speed, 0, 0)
        interval = self.fid["sample_interval_mm"] * MM
        every = max(1, int(round(interval / (speed * O.dt))))
        total = int(math.ceil(self.box.shear / (speed * O.dt)))
        total = every * int(math.ceil(total / every))
        self.lower_x0 = O.bodies[self.lower_ids[0]].state.pos[0]
        self.record()
        runner = [e for e in O.engines if getattr(e, "label", "") == "record_runner"][0]
        runner.iterPeriod = every
        runner.dead = False
        runner.iterLast = O.iter  # first sample one interval from now
        O.run(total, True)
        self.steps["shear"] = total
        self.wall_s["shear"] = time.perf_counter() - t0

    # ------------------------------------------------------------ outputs
    def packing(self):
        pos, rad = [], []
        for i in self.spheres:
            b = O.bodies[i]
            pos.append([b.state.pos[k] / MM for k in range(3)])
            rad.append(b.shape.radius / MM)
        return {
            "positions_mm": pos,
            "radii_mm": rad,
            "meta": {
                "backend": "yade",
                "unbalanced_force": self.diagnostics.get("deposit_unbalanced", float("nan")),
                "coordination": coordination(self.spheres),
                "deposit_steps": self.steps.get("deposit", 0),
                "converged": bool(self.diagnostics.get("deposit_converged", 0.0)),
                "seed": self.test["seed"],
            },
        }

    def result(self, packing):
        disp = [s[0] / MM for s in self.samples]
        force = [s[1] for s in self.samples]
        stress = [f / self.box.area / 1e3 for f in force]  # Eq. 2
        plate = [s[2] / MM for s in self.samples]
        normal = [s[3] / self.box.area / 1e3 for s in self.samples]
        k = max(range(len(stress)), key=stress.__getitem__)
        contacts, intact = count_contacts(self.spheres)
        self.diagnostics["wall_friction_deg"] = self.wall_friction_deg
        self.diagnostics["mass_scale"] = self.mass_scale
        return {
            "displacement_mm": disp,
            "shear_force_n": force,
            "shear_stress_kpa": stress,
            "plate_z_mm": plate,
            "normal_stress_kpa": normal,
            "tau_max_kpa": stress[k],
            "displacement_at_peak_mm": disp[k],
            "counts": {
                "spheres": len(self.spheres),
                "contacts": contacts,
                "bonds_intact": intact,
                "bonds_broken": max(0, self.bonds_created - intact),
            },
            "steps": self.steps,
            "wall_s": self.wall_s,
            "backend": "yade",
            "backend_version": "Yade " + yade.config.version,
            "diagnostics": self.diagnostics,
            "packing": packing,
        }


shearbox = None  # the PyRunners call shearbox.servo() / shearbox.record()


def main(argv):
    global shearbox
    if len(argv) < 3:
        print("usage: yade -n -x script.py CONFIG.json RESULT.json", file=sys.stderr)
        sys.exit(2)
    config_path, result_path = argv[1], argv[2]
    try:
        with open(config_path) as fh:
            config = json.load(fh)
        job, test = config.get("job", "shear"), config["test"]
        shearbox = ShearBox(test)
        given = test.get("packing")
        shearbox.setup(given)
        own_packing = None
        if given is None:
            shearbox.deposit()
            own_packing = shearbox.packing()
        if job == "deposit":
            out = {"packing": own_packing, "yade_version": "Yade " + yade.config.version}
        else:
            shearbox.bond()
            shearbox.load()
            shearbox.shear()
            out = shearbox.result(own_packing)
        out["yade_version"] = "Yade " + yade.config.version
        with open(result_path, "w") as fh:
            json.dump(out, fh)
    except SystemExit:
        raise
    except BaseException:
        traceback.print_exc()
        fail(result_path, traceback.format_exc().strip().splitlines()[-1])


main(sys.argv)
