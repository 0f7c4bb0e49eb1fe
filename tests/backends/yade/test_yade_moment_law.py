"""The moment law of real Yade 2023.02a on one bonded pair, against closed forms.

The same checks as tests/backends/dem/test_dem_contact.py makes on the
in-house engine: Law2_ScGeom6D_CohFrictPhys_CohesionMoment with its default
``always_use_moment_law=False`` (the paper's model, calib's default) applies
the bending moment only while the contact holds a bond; a rolled bonded pair
sits on eta_r min(R) |Fn|; a bond broken in shear carries none from then on
(its stored moment frozen); a bond re-formed on a new contact
(setCohesionOnNewContacts) starts its moment from zero; with
``always_use_moment_law=True`` (calib's effect rolling_resistance_unbonded)
the moment carries on after the break and acts on a contact that never had a
bond. A small script runs inside Yade and reports what it read.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import textwrap

import pytest

YADE = shutil.which(os.environ.get("CALIB_YADE") or "yade")
REQUIRED = os.environ.get("CALIB_REQUIRE_YADE") == "1"

R = 0.9e-3
E = 20e6
NU = 0.2
OVERLAP = 5e-6
ETA = 0.3
ALPHA_KR = 2.0
KN = 2.0 * E * R * E * R / (E * R + E * R)  # Eq. 3
KR = R * R * NU * KN * ALPHA_KR  # Eq. 15
LIMIT = ETA * R * KN * OVERLAP  # Eq. 19: eta_r min(R) |Fn|
OMEGA = 10.0  # rad/s: sphere 1's spin about z, so that the limit is reached in a few thousand steps
SIGMA_PA = 5e3

SCRIPT = textwrap.dedent(
    r'''
    import json, math, sys
    from yade import utils, Vector3
    from yade.wrapper import *
    O = Omega()
    cfg = json.load(open(sys.argv[1]))
    R, E, ov, omega = cfg["R"], cfg["E"], cfg["overlap"], cfg["omega"]
    out = {}

    def scene(always, reform, normal_pa, shear_pa):
        O.reset()
        mat = O.materials.append(CohFrictMat(young=E, poisson=cfg["nu"], density=1393.0, frictionAngle=math.radians(41.6),
                                             normalCohesion=normal_pa, shearCohesion=shear_pa, isCohesive=True, fragile=True,
                                             momentRotationLaw=True, etaRoll=cfg["eta"], etaTwist=cfg["eta"],
                                             alphaKr=cfg["alpha_kr"], alphaKtw=cfg["alpha_kr"]))
        a = O.bodies.append(utils.sphere((0, 0, 0), R, material=mat))
        b = O.bodies.append(utils.sphere((2 * R - ov, 0, 0), R, material=mat))
        for i in (a, b):
            O.bodies[i].state.blockedDOFs = "xyzXYZ"
        ip = Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(setCohesionNow=normal_pa > 0, setCohesionOnNewContacts=reform)
        law = Law2_ScGeom6D_CohFrictPhys_CohesionMoment(useIncrementalForm=True, always_use_moment_law=always)
        O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb()]),
                     InteractionLoop([Ig2_Sphere_Sphere_ScGeom6D()], [ip], [law]),
                     NewtonIntegrator(damping=0.0, gravity=(0, 0, 0))]
        O.dt = cfg["dt"]
        O.step()
        return a, b

    def state(a, b):
        if not O.interactions.has(a, b) or not O.interactions[a, b].isReal:
            return {"real": False}
        i = O.interactions[a, b]
        t_a, t_b = O.forces.t(a), O.forces.t(b)
        applied = [0.5 * (t_b[k] - t_a[k]) for k in range(3)]  # equal radii: the force's torques cancel
        return {"real": True, "bonded": not i.phys.cohesionBroken, "moment": list(i.phys.moment_bending),
                "applied": applied, "fn": i.phys.normalForce.norm()}

    def roll(a, b, steps):
        O.bodies[b].state.angVel = Vector3(0, 0, omega)
        O.run(steps, True)

    steps = cfg["steps"]
    for always in (False, True):
        a, b = scene(always, False, 1e5, 1e6)
        case = {"bonded_at_start": state(a, b)["bonded"]}
        roll(a, b, steps)
        case["rolled"] = state(a, b)
        i = O.interactions[a, b]
        fn = i.phys.normalForce.norm()
        i.phys.shearForce = Vector3(0, 10.0 * (1e6 * R * R + fn), 0)  # past the bond's shear strength
        O.run(1, True)
        case["after_break"] = state(a, b)
        O.run(200, True)
        case["later"] = state(a, b)
        out["shear_break_always" if always else "shear_break"] = case
    for always in (False, True):  # a pair that never had a bond
        a, b = scene(always, False, 0.0, 0.0)
        roll(a, b, 200)
        out["unbonded_always" if always else "unbonded"] = state(a, b)
    # re-formation: broken in tension (the contact goes), then a new contact bonds again
    a, b = scene(False, True, cfg["sigma"], 1e6)
    roll(a, b, steps)
    out["reform_rolled"] = state(a, b)
    O.bodies[b].state.angVel = Vector3(0, 0, 0)
    O.bodies[b].state.pos = Vector3(2 * R + 2.0 * cfg["sigma"] * R * R / cfg["kn"], 0, 0)
    O.run(1, True)
    out["reform_apart"] = state(a, b)
    O.bodies[b].state.pos = Vector3(2 * R - ov, 0, 0)
    O.run(1, True)
    out["reform_new"] = state(a, b)
    roll(a, b, 10)
    out["reform_rolled_again"] = state(a, b)
    json.dump(out, open(sys.argv[2], "w"))
    '''
)


@pytest.fixture(scope="module")
def readings(tmp_path_factory) -> dict:
    if YADE is None:
        if REQUIRED:
            pytest.fail("CALIB_REQUIRE_YADE=1 but no Yade executable found (apt-get install -y yade)")
        pytest.skip("Yade is not installed here (apt-get install -y yade); set CALIB_REQUIRE_YADE=1 to fail instead")
    work = tmp_path_factory.mktemp("yade-moment")
    mass = 1393.0 * 4.0 / 3.0 * math.pi * R**3
    dt = 0.02 * math.sqrt(mass / KN)
    steps = int(3.0 * LIMIT / (KR * OMEGA * dt))
    cfg = {"R": R, "E": E, "nu": NU, "overlap": OVERLAP, "eta": ETA, "alpha_kr": ALPHA_KR, "omega": OMEGA,
           "dt": dt, "steps": steps, "sigma": SIGMA_PA, "kn": KN}
    (work / "cfg.json").write_text(json.dumps(cfg))
    (work / "law.py").write_text(SCRIPT)
    proc = subprocess.run([YADE, "-n", "-x", "law.py", "cfg.json", "out.json"], cwd=work, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    data = json.loads((work / "out.json").read_text())
    data["dt"] = dt
    return data


def norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


@pytest.mark.yade
def test_a_bonded_pair_rolled_past_its_limit_holds_eta_r_fn(readings):
    for case in ("shear_break", "shear_break_always"):
        rolled = readings[case]["rolled"]
        assert readings[case]["bonded_at_start"] and rolled["bonded"]
        assert norm(rolled["moment"]) == pytest.approx(ETA * R * rolled["fn"], rel=1e-6)  # Eq. 21
        assert rolled["applied"] == pytest.approx(rolled["moment"], rel=1e-6, abs=1e-15)


@pytest.mark.yade
def test_yade_default_the_moment_stops_with_the_bond_and_stays_frozen(readings):
    case = readings["shear_break"]
    for when in ("after_break", "later"):
        s = case[when]
        assert s["real"] and not s["bonded"]
        assert norm(s["applied"]) == 0.0
        assert s["moment"] == case["rolled"]["moment"]  # not updated, not applied


@pytest.mark.yade
def test_always_use_moment_law_keeps_the_moment_after_the_break(readings):
    case = readings["shear_break_always"]
    s = case["later"]
    assert s["real"] and not s["bonded"]
    assert norm(s["moment"]) == pytest.approx(ETA * R * s["fn"], rel=1e-6)
    assert s["applied"] == pytest.approx(s["moment"], rel=1e-6, abs=1e-15)


@pytest.mark.yade
def test_an_unbonded_contact_has_a_moment_only_with_always_use_moment_law(readings):
    assert readings["unbonded"]["real"] and not readings["unbonded"]["bonded"]
    assert norm(readings["unbonded"]["moment"]) == 0.0 and norm(readings["unbonded"]["applied"]) == 0.0
    assert norm(readings["unbonded_always"]["moment"]) > 0.0
    assert readings["unbonded_always"]["applied"] == pytest.approx(readings["unbonded_always"]["moment"], rel=1e-6)


@pytest.mark.yade
def test_a_reformed_bond_starts_its_moment_from_zero(readings):
    assert norm(readings["reform_rolled"]["moment"]) == pytest.approx(LIMIT, rel=1e-3)
    assert not readings["reform_apart"]["real"]  # broken in tension: the interaction is gone
    new = readings["reform_new"]
    assert new["real"] and new["bonded"] and norm(new["moment"]) == 0.0
    again = readings["reform_rolled_again"]
    # Eq. 17 from zero: M_b = -kr omega dt k about z
    assert again["moment"][2] == pytest.approx(-KR * OMEGA * readings["dt"] * 10, rel=1e-6)
