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
import sys
import time
import traceback

import calib_procedure as proc  # calib/shear/procedure.py, copied beside this script by the driver
import numpy
import yade
from yade import utils
from yade.wrapper import (
    Bo1_Box_Aabb,
    Bo1_Sphere_Aabb,
    CohFrictMat,
    CohFrictPhys,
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

# The numbers of the procedure (servo, loading end, sampling grid, walls, time
# step) come from calib_procedure, the module the in-house engine uses too.
# Walls are thin boxes (this many mean radii): the in-house walls are
# zero-thickness rectangles, so a sphere near a wall's end meets its edge,
# not a face as wide as a thick box (spheres never get near a box's inside).
WALL_THICKNESS = 0.05


def fail(result_path, message):
    with open(result_path, "w") as fh:
        json.dump({"error": message, "yade_version": "Yade " + yade.config.version}, fh)
    sys.exit(1)


# --------------------------------------------------------------------------- geometry


def geometry_m(test):
    """Scaled box (length, width, lower height, upper height) [m]."""
    b = test["box"]
    return proc.box_m(b["length_mm"], b["width_mm"], b["lower_height_mm"], b["upper_height_mm"], test["fidelity"]["box_scale"])


def add_box(lo, hi, material):
    centre = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
    half = tuple(0.5 * (b - a) for a, b in zip(lo, hi))
    return O.bodies.append(utils.box(centre, half, fixed=True, material=material))


def build_walls(L, W, hl, hu, rim, extra, frame_top, material, thick):
    """Steel walls as Box bodies, returned as {"lower": ids, "upper": ids, "frame": ids}.

    Each box's inner face is one wall of the in-house engine's layout (zero-
    thickness rectangles there); the box extends ``thick`` outward from it, so
    that ends and edges sit where the in-house engine has them.
    Lower box (moves in +x): floor, four sides up to the shear plane z = hl,
    and a rim in the shear plane reaching ``rim`` back from its left wall
    (under the gap the motion opens). Upper box (fixed, the shear force is
    read on it): four sides from z = hl to hl + hu + extra, and a rim in the
    shear plane reaching ``rim`` forward from its right wall (over the part of
    the lower box that slides out). Frame: the sides continued up to
    ``frame_top`` while depositing (the paper's open-bottomed box).
    """
    t = thick
    top = hl + hu + extra
    lower = [
        add_box((0.0, 0.0, -t), (L, W, 0.0), material),  # floor
        add_box((-t, 0.0, 0.0), (0.0, W, hl), material),  # left, x = 0
        add_box((L, 0.0, 0.0), (L + t, W, hl), material),  # right, x = L
        add_box((0.0, -t, 0.0), (L, 0.0, hl), material),  # front, y = 0
        add_box((0.0, W, 0.0), (L, W + t, hl), material),  # back, y = W
        add_box((-rim, 0.0, hl - t), (0.0, W, hl), material),  # rim, top face in the shear plane
    ]
    upper = [
        add_box((-t, 0.0, hl), (0.0, W, top), material),
        add_box((L, 0.0, hl), (L + t, W, top), material),
        add_box((0.0, -t, hl), (L, 0.0, top), material),
        add_box((0.0, W, hl), (L, W + t, top), material),
        add_box((L, 0.0, hl), (L + rim, W, hl + t), material),  # rim, bottom face in the shear plane
    ]
    frame = []
    if frame_top is not None and frame_top > top:
        frame = [
            add_box((-t, 0.0, top), (0.0, W, frame_top), material),
            add_box((L, 0.0, top), (L + t, W, frame_top), material),
            add_box((0.0, -t, top), (L, 0.0, frame_top), material),
            add_box((0.0, W, top), (L, W + t, frame_top), material),
        ]
    return {"lower": lower, "upper": upper, "frame": frame}


def generate(test):
    """Step 1: normal diameters (clipped at 3 sd) on a jittered lattice.

    Returns centres [m], radii [m] and the top of the cloud [m].
    """
    L, W, hl, hu = geometry_m(test)
    p = test["particle"]
    mu, sd = p["diameter_mm"], p["diameter_std_mm"]
    n = proc.sphere_count(L / MM, W / MM, (hl + hu) / MM, mu, sd)
    rng = numpy.random.default_rng(test["seed"])
    mu, sd = mu * MM, sd * MM
    d = rng.normal(mu, sd, n) if sd > 0 else numpy.full(n, mu)
    d = numpy.clip(d, *proc.diameter_bounds(mu, sd))
    s = 1.02 * float(d.max())
    nx, ny = max(1, int(L // s)), max(1, int(W // s))
    layers = int(math.ceil(n / (nx * ny)))
    ix, iy, iz = numpy.meshgrid(numpy.arange(nx), numpy.arange(ny), numpy.arange(layers), indexing="ij")
    sites = numpy.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)
    sites = sites[numpy.lexsort((sites[:, 0], sites[:, 1], sites[:, 2]))][:n]  # lowest layers first
    pos = numpy.empty((n, 3))
    pos[:, 0] = 0.5 * (L - nx * s) + 0.5 * s + sites[:, 0] * s
    pos[:, 1] = 0.5 * (W - ny * s) + 0.5 * s + sites[:, 1] * s
    pos[:, 2] = 0.5 * s + sites[:, 2] * s
    d = d[rng.permutation(n)]
    room = 0.45 * (s - d)
    pos += rng.uniform(-1.0, 1.0, (n, 3)) * room[:, None]
    return pos, 0.5 * d, float(pos[:, 2].max() + s)


def timestep(test, radii, deposit=False):
    """dt = (timestep_s or factor * Eq. 23) * sqrt(mass_scale) (calib_procedure.timestep).

    ``deposit``: the deposition's factor (fidelity deposit_timestep_factor, when given).
    """
    p = test["particle"]
    fid = test["fidelity"]
    factor = fid["timestep_factor"]
    if deposit and fid.get("deposit_timestep_factor") is not None:
        factor = fid["deposit_timestep_factor"]
    return proc.timestep(test.get("timestep_s"), factor, float(min(radii)), p["density_kg_m3"], p["young_pa"],
                         fid["mass_scale"])


# --------------------------------------------------------------------------- the test


class ShearBox:
    """One Yade scene: the spheres, the steel walls, the engines and the phases.

    The PyRunner ``tick`` runs every step between the force computation and
    Newton's integration: it sums the forces on the upper box and on the
    plate, drives the servo, and ends each phase with O.pause() (so that each
    phase is one O.run call: a call costs about 40 ms in Yade 2023.02a).
    """

    def __init__(self, test):
        self.test = test
        self.fid = test["fidelity"]
        self.mass_scale = float(self.fid["mass_scale"])
        self.L, self.W, self.hl, self.hu = geometry_m(test)
        self.area = self.L * self.W
        self.steps = {}
        self.wall_s = {}
        self.diagnostics = {}
        self.bonds_made = 0
        self.phase = "idle"
        self.plate = None
        self.target = test["normal_stress_kpa"] * 1e3 * self.area
        p = test["particle"]
        self.cohesive = p["cohesion_normal_pa"] > 0 or p["cohesion_shear_pa"] > 0

    # ------------------------------------------------------------ scene
    def materials(self):
        p, w, eff = self.test["particle"], self.test["wall"], self.test["effects"]
        # effect deposit_friction_deg (packing density): the spheres settle with that friction angle
        phi = p["friction_deg"]
        if self.phase == "deposit" and eff.get("deposit_friction_deg") is not None:
            phi = float(eff["deposit_friction_deg"])
        self.sphere_mat = O.materials.append(
            CohFrictMat(
                young=p["young_pa"],  # Eq. 3
                poisson=p["stiffness_ratio"],  # ks / kn (Eq. 4)
                density=p["density_kg_m3"] * self.mass_scale,  # inertia only: gravity is divided back
                frictionAngle=math.radians(phi),  # Eq. 7
                normalCohesion=p["cohesion_normal_pa"],  # Eq. 10
                shearCohesion=p["cohesion_shear_pa"],  # Eq. 11
                isCohesive=True,
                fragile=True,  # a bond breaks once its strength is exceeded, for good
                momentRotationLaw=True,
                etaRoll=p["eta_roll"],  # Eq. 19
                etaTwist=p["eta_twist"],  # Eq. 20
                alphaKr=p["alpha_kr"],  # Eq. 15
                alphaKtw=p["alpha_ktw"],  # Eq. 16
                label="particles",
            )
        )
        # FrictMat walls: no cohesive Ip2 ever runs on a wall contact (a
        # CohFrictMat utils.wall with setCohesionNow segfaults Yade 2023.02a).
        # Yade takes the smaller friction angle of sphere and wall.
        phi_w = w["friction_deg"] if eff.get("wall_friction_deg") is None else eff["wall_friction_deg"]
        self.diagnostics["wall_friction_deg"] = min(phi_w, phi)
        self.wall_mat = O.materials.append(
            FrictMat(
                young=w["young_pa"],
                poisson=w["stiffness_ratio"],
                density=w["density_kg_m3"],
                frictionAngle=math.radians(phi_w),
                label="steel",
            )
        )

    def engines(self, damping):
        g = self.test["gravity_m_s2"]
        self.cohesive_ip = Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(label="cohesive_ip")
        self.ticker = PyRunner(command="shearbox.tick()", iterPeriod=1, dead=True, label="ticker")
        self.depo_check = PyRunner(command="shearbox.deposit_check()", iterPeriod=proc.DEPOSIT_CHECK_STEPS, dead=True)
        O.engines = [
            ForceResetter(),
            InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()]),
            InteractionLoop(
                [Ig2_Sphere_Sphere_ScGeom6D(), Ig2_Box_Sphere_ScGeom6D()],
                [self.cohesive_ip, Ip2_FrictMat_FrictMat_FrictPhys()],
                [
                    Law2_ScGeom6D_CohFrictPhys_CohesionMoment(
                        useIncrementalForm=True,  # Eqs. 17-18; the total form warns per contact per step
                        # Yade's default False: moments on bonded contacts only (the paper's model);
                        # True for the effect rolling_resistance_unbonded
                        always_use_moment_law=bool(self.test["effects"].get("rolling_resistance_unbonded", False)),
                        label="cohesive_law",
                    ),
                    Law2_ScGeom_FrictPhys_CundallStrack(),  # sphere-wall: Eqs. 5-8, no bond, no moment
                ],
            ),
            self.ticker,
            self.depo_check,
            # Eq. 24; gravity over mass_scale keeps the weight m g unscaled
            NewtonIntegrator(damping=damping, gravity=(0, 0, -g / self.mass_scale), label="newton"),
        ]

    def add_spheres(self, centres, radii):
        self.spheres = [
            O.bodies.append(utils.sphere(tuple(float(x) for x in c), float(r), material=self.sphere_mat))
            for c, r in zip(centres, radii)
        ]

    def scene(self, centres, radii, rim, frame_top, damping):
        O.reset()
        self.materials()
        r_mean = float(numpy.mean(radii))
        self.walls = build_walls(
            self.L, self.W, self.hl, self.hu, rim=rim, extra=proc.top_extra_m(r_mean), frame_top=frame_top,
            material=self.wall_mat, thick=WALL_THICKNESS * r_mean,
        )  # fmt: skip
        self.add_spheres(centres, radii)
        self.engines(damping)
        O.dt = timestep(self.test, radii, deposit=self.phase == "deposit")
        self.diagnostics["dt_s"] = O.dt

    # ------------------------------------------------------------ step 2
    def deposit_check(self):
        unb = utils.unbalancedForce()  # includes gravity, as the in-house ratio
        self.unbalanced = unb
        if unb < self.fid["deposit_unbalanced"]:
            O.pause()

    def deposit(self):
        """Steps 1-2: generate, settle under gravity, strike off, return the packing (capped)."""
        t0 = time.perf_counter()
        centres, radii, top = generate(self.test)
        r_mean = float(numpy.mean(radii))
        self.phase = "deposit"  # materials() takes the effect deposit_friction_deg
        self.scene(centres, radii, rim=proc.deposit_rim_m(r_mean), frame_top=proc.frame_top_m(top, float(numpy.max(radii))),
                   damping=self.test["damping"])  # fmt: skip
        self.phase = "idle"
        limit = int(self.fid["deposit_max_steps"])
        self.unbalanced = float("inf")
        self.depo_check.dead = False
        start = O.iter
        O.run(limit, True)  # deposit_check pauses it once settled
        # strike off, as the in-house engine: the spheres whose centres lie
        # above the box top are removed (the fill frame held them), the frame
        # goes, and the rest settles again within what is left of the cap
        above = [i for i in self.spheres if O.bodies[i].state.pos[2] > self.hl + self.hu]
        for i in above + self.walls["frame"]:
            O.bodies.erase(i)
        self.spheres = [i for i in self.spheres if i not in set(above)]
        self.walls["frame"] = []
        left = limit - (O.iter - start)
        if above and left > 0:
            O.run(left, True)
        steps = O.iter - start
        self.unbalanced = utils.unbalancedForce()
        converged = self.unbalanced < self.fid["deposit_unbalanced"]
        pos = numpy.array([list(O.bodies[i].state.pos) for i in self.spheres])
        rad = numpy.array([O.bodies[i].shape.radius for i in self.spheres])
        top_m = float((pos[:, 2] + rad).max())
        contacts_pp, _, contacts_w = self.contact_counts()
        meta = {
            "backend": "yade",
            "engine": "Yade " + yade.config.version,
            "unbalanced_force": float(self.unbalanced),
            "converged": bool(converged),
            "coordination": (2.0 * contacts_pp + contacts_w) / len(self.spheres),
            "coordination_particles": 2.0 * contacts_pp / len(self.spheres),
            "steps": int(steps),
            "removed_above_box": len(above),
            "spheres": len(self.spheres),
            "seed": int(self.test["seed"]),
            "top_mm": top_m / MM,
            "solid_fraction": float((4.0 / 3.0 * math.pi * rad**3).sum() / (self.area * top_m)),
            "dt_s": O.dt,
            "box_mm": [self.L / MM, self.W / MM, self.hl / MM, self.hu / MM],
            "wall_s": time.perf_counter() - t0,
        }
        if self.test["effects"].get("deposit_friction_deg") is not None:
            meta["deposit_friction_deg"] = float(self.test["effects"]["deposit_friction_deg"])
        self.steps["deposit"] = int(steps)
        self.wall_s["deposit"] = time.perf_counter() - t0
        self.diagnostics["deposit_unbalanced"] = float(self.unbalanced)
        self.diagnostics["deposit_converged"] = float(converged)
        return {"positions_mm": (pos / MM).tolist(), "radii_mm": (rad / MM).tolist(), "meta": meta}

    # ------------------------------------------------------------ steps 3-5
    def contact_counts(self):
        """(sphere-sphere contacts, intact bonds with strength, sphere-wall contacts)."""
        sset = set(self.spheres)
        pp = bonds = walls = 0
        for i in O.interactions:
            if not i.isReal:
                continue
            if i.id1 in sset and i.id2 in sset:
                pp += 1
                phys = i.phys
                if isinstance(phys, CohFrictPhys) and not phys.cohesionBroken:
                    if phys.normalAdhesion > 0 or phys.shearAdhesion > 0:
                        bonds += 1
            else:
                walls += 1
        return pp, bonds, walls

    def tick(self):
        f = O.forces.f
        fp = f(self.plate)[2]  # the spheres push the plate up: > 0
        self.acc_upper += sum(f(i)[0] for i in self.walls["upper"])
        self.acc_plate += fp
        self.acc_steps += 1
        # massless servo plate: velocity proportional to the force error, capped
        k = 0.0
        for i in O.interactions.withBody(self.plate):
            if i.isReal:
                k += i.phys.kn
        v = proc.servo_velocity(fp, self.target, k, self.kref, O.dt, self.vmax)
        O.bodies[self.plate].state.vel = (0.0, 0.0, v)
        self.phase_steps += 1
        if self.phase == "load":
            if self.acc_steps >= self.chunk:
                f_mean = self.acc_plate / self.acc_steps
                ok = proc.loading_chunk_ok(f_mean, self.target, utils.unbalancedForce())
                self.good = self.good + 1 if ok else 0
                self.last_chunk = (self.acc_upper / self.acc_steps, f_mean)
                self.reset_acc()
                if self.good >= proc.LOAD_GOOD_CHUNKS or self.phase_steps >= self.load_max:
                    O.pause()
            elif self.phase_steps >= self.load_max:
                O.pause()
        elif self.phase == "shear" and self.acc_steps >= self.per_sample:
            self.samples.append(
                (
                    O.bodies[self.walls["lower"][0]].state.pos[0] - self.lower_x0,
                    self.acc_upper / self.acc_steps,
                    self.acc_plate / self.acc_steps,
                    self.plate_z(),
                )
            )
            self.reset_acc()
            if len(self.samples) > self.n_samples:
                O.pause()

    def reset_acc(self):
        self.acc_upper = 0.0
        self.acc_plate = 0.0
        self.acc_steps = 0

    def plate_z(self):
        return O.bodies[self.plate].state.pos[2] - self.plate_half

    def shear_test(self, packing):
        """Steps 3-5 on a deposited packing (positions and radii in mm)."""
        t_start = time.perf_counter()
        centres = numpy.asarray(packing["positions_mm"], dtype=float).reshape(-1, 3) * MM
        radii = numpy.asarray(packing["radii_mm"], dtype=float) * MM
        fid = self.fid
        rim = proc.shear_rim_m(fid["shear_distance_mm"], float(radii.max()), float(radii.mean()))
        self.scene(centres, radii, rim=rim, frame_top=None, damping=self.test["damping"])

        # Step 3: bonds between touching spheres (setCohesionNow)
        t0 = time.perf_counter()
        self.steps["bond"] = 0
        if self.cohesive:
            self.cohesive_ip.setCohesionNow = True
            O.run(1, True)
            # the flag clears itself once the cohesive functor ran on a
            # contact; with no contact it would stay on and bond later ones
            self.cohesive_ip.setCohesionNow = False
            _, self.bonds_made, _ = self.contact_counts()
            self.steps["bond"] = 1
            if self.test["effects"].get("bond_reformation"):
                self.cohesive_ip.setCohesionOnNewContacts = True
        self.wall_s["bond"] = time.perf_counter() - t0

        # Step 4: the load plate, servo-controlled to sigma_load
        t0 = time.perf_counter()
        top = max(O.bodies[i].state.pos[2] + O.bodies[i].shape.radius for i in self.spheres)
        big = 10.0 * (self.L + self.W + self.hl + self.hu)
        thick = proc.PLATE_THICKNESS_RADII * float(radii.mean())
        self.plate = add_box((-big, -big, top), (big, big, top + thick), self.wall_mat)
        self.plate_half = 0.5 * thick
        v_shear = fid["shear_speed_mm_s"] * MM
        self.kref = proc.wall_kn(float(radii.mean()), self.test["particle"]["young_pa"], self.test["wall"]["young_pa"])
        self.vmax = proc.load_speed_cap(v_shear)
        self.chunk = proc.load_chunk_steps(fid["sample_interval_mm"], v_shear, O.dt)
        self.load_max = proc.load_max_steps(self.chunk, fid["deposit_max_steps"])
        self.good = 0
        self.last_chunk = (0.0, 0.0)
        self.reset_acc()
        self.phase, self.phase_steps = "load", 0
        self.ticker.dead = False
        O.run(self.load_max + 1, True)
        self.steps["load"] = self.phase_steps
        self.wall_s["load"] = time.perf_counter() - t0
        self.diagnostics["load_converged"] = float(self.good >= proc.LOAD_GOOD_CHUNKS)
        self.diagnostics["unbalanced_after_load"] = utils.unbalancedForce()
        self.diagnostics["plate_z_after_load_mm"] = self.plate_z() / MM

        # Step 5: shear the lower box
        t0 = time.perf_counter()
        self.vmax = proc.shear_speed_cap(v_shear)
        self.n_samples = proc.sample_count(fid["shear_distance_mm"], fid["sample_interval_mm"])
        self.per_sample = proc.steps_per_sample(fid["sample_interval_mm"], v_shear, O.dt)
        v_grid = proc.grid_speed(fid["sample_interval_mm"], self.per_sample, O.dt)
        for i in self.walls["lower"]:
            O.bodies[i].state.vel = (v_grid, 0.0, 0.0)
        self.lower_x0 = O.bodies[self.walls["lower"][0]].state.pos[0]
        # sample 0: the last loading chunk
        self.samples = [(0.0, self.last_chunk[0], self.last_chunk[1], self.plate_z())]
        self.reset_acc()
        self.phase, self.phase_steps = "shear", 0
        O.run(self.n_samples * self.per_sample + 1, True)
        self.steps["shear"] = self.phase_steps
        self.wall_s["shear"] = time.perf_counter() - t0
        self.ticker.dead = True
        self.diagnostics["run_s"] = time.perf_counter() - t_start

    # ------------------------------------------------------------ outputs
    def result(self, packing):
        disp = [s[0] / MM for s in self.samples]
        force = [s[1] for s in self.samples]
        stress = [f / self.area / 1e3 for f in force]  # Eq. 2
        normal = [s[2] / self.area / 1e3 for s in self.samples]
        plate = [s[3] / MM for s in self.samples]
        k = max(range(len(stress)), key=stress.__getitem__)
        pp, intact, walls = self.contact_counts()
        self.diagnostics["mass_scale"] = self.mass_scale
        self.diagnostics["bonds_at_setcohesion"] = float(self.bonds_made)
        self.diagnostics["unbalanced_end"] = utils.unbalancedForce()
        self.diagnostics["coordination_end"] = (2.0 * pp + walls) / len(self.spheres)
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
                "contacts": pp + walls,
                "bonds_intact": intact,
                # fragile bonds erased in tension leave no trace: count by difference
                "bonds_broken": max(0, self.bonds_made - intact),
            },
            "steps": self.steps,
            "wall_s": self.wall_s,
            "backend": "yade",
            "backend_version": "Yade " + yade.config.version,
            "diagnostics": self.diagnostics,
            "packing": packing,
        }


shearbox = None  # the PyRunners call shearbox.tick() and shearbox.deposit_check()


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
        own = None
        if given is None:  # steps 1-2 here, then the same path as a given sample
            own = shearbox.deposit()
        if job == "deposit":
            out = {"packing": own}
        else:
            shearbox.shear_test(given if given is not None else own)
            out = shearbox.result(own)
        out["yade_version"] = "Yade " + yade.config.version
        with open(result_path, "w") as fh:
            json.dump(out, fh)
    except SystemExit:
        raise
    except BaseException:
        traceback.print_exc()
        fail(result_path, traceback.format_exc().strip().splitlines()[-1])


main(sys.argv)
