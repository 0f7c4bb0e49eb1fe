"""Closed-form checks of the integrator, the time step and the sphere-wall law."""

from __future__ import annotations

import math

import numpy as np
import pytest
from dem_helpers import E, R, RHO, make_params, mass

from calib.shear import Fidelity, ParticleMaterial, ShearTest
from calib.backends.dem import contact as C
from calib.backends.dem.engine import Simulation
from calib.backends.dem.integrate import critical_timestep, cundall_damp
from calib.backends.dem.shearbox import timestep
from calib.backends.dem.walls import WallSet

G = 9.81


def floor() -> WallSet:
    w = WallSet.empty()
    w.add("floor", 2, 0.0, -1.0, 1.0, -1.0, 1.0, 0)
    return w


def kn_wall(r: float = R) -> float:
    ew = 200e9
    return 2.0 * ew * r * E * r / (ew * r + E * r)


@pytest.mark.parametrize("v0,sign", [(0.0, 1.0), (1.0, -1.0)])
def test_cundall_damping_on_a_falling_sphere(v0, sign):
    lam = 0.3
    P = make_params(damp=lam, gz=-G)
    sim = Simulation(np.array([[0.0, 0.0, 0.1]]), np.array([R]), P, None, RHO)
    sim.vel[0, 2] = v0
    sim.step(1)
    dt = P[C.P_DT]
    # Eq. 24: a <- a (1 - lambda sgn(a (v + a dt / 2))); accelerating: (1 - lambda), braking: (1 + lambda)
    assert sim.vel[0, 2] == pytest.approx(v0 - G * (1.0 - sign * lam) * dt, rel=1e-12)


def test_cundall_damp_formula():
    assert cundall_damp(2.0, 1.0, 0.1, 0.5) == pytest.approx(1.0)
    assert cundall_damp(2.0, -1.0, 0.1, 0.5) == pytest.approx(3.0)
    assert cundall_damp(2.0, -0.1, 0.1, 0.5) == pytest.approx(2.0)  # v + a dt / 2 = 0: sign 0
    assert cundall_damp(-2.0, 0.0, 0.1, 0.5) == pytest.approx(-1.0)


def test_mass_scaling_slows_the_fall_but_not_the_weight():
    P = make_params(gz=-G)
    sim = Simulation(np.array([[0.0, 0.0, 0.1]]), np.array([R]), P, None, RHO, mass_scale=100.0)
    sim.step(1)
    assert sim.vel[0, 2] == pytest.approx(-G / 100.0 * P[C.P_DT], rel=1e-12)


def test_critical_timestep_and_fidelity_factor():
    rad = np.array([0.85e-3, 0.9e-3, 1.0e-3])
    crit = 0.85e-3 * math.sqrt(RHO / E)  # Eq. 23
    assert critical_timestep(rad, RHO, E) == pytest.approx(crit)
    t = ShearTest(ParticleMaterial(young_pa=E, density_kg_m3=RHO), 10.0, fidelity=Fidelity(timestep_factor=0.5, mass_scale=16.0))
    assert timestep(t, rad) == pytest.approx(0.5 * crit * 4.0)  # dt grows with sqrt(mass_scale)
    t2 = t.replace(timestep_s=4.8e-6)
    assert timestep(t2, rad) == pytest.approx(4.8e-6 * 4.0)


def test_sphere_comes_to_rest_on_a_wall():
    m = mass()
    kw = kn_wall()
    P = make_params(damp=0.7, gz=-G)
    P[C.P_DT] = 0.2 * math.sqrt(m / kw)
    sim = Simulation(np.array([[0.0, 0.0, R + 2e-6]]), np.array([R]), P, floor(), RHO)
    sim.step(20000)
    assert np.abs(sim.vel).max() < 1e-9
    # contact force = m g, overlap = m g / kn (kn of Ip2_FrictMat with the wall's radius = R)
    assert sim.gforce[0, 2] == pytest.approx(-m * G, rel=1e-6)  # the sphere pushes the wall down
    assert R - sim.pos[0, 2] == pytest.approx(m * G / kw, rel=1e-4)
    assert sim.unbalanced() < 1e-6


def block_on_incline(angle_deg: float, wall_phi_deg: float, steps: int, damping: float = 0.0, settle: int = 0) -> float:
    """A triangle of three bonded spheres on a plane under tilted gravity; returns its slide [m].

    A triangle, not a square: in Yade 2023.02a (and here) a bond has no bending
    strength beyond eta R |Fn|, so a bonded square is a mechanism that can shear
    into a rhombus, while a triangle of bonds is rigid through its normal and
    shear springs alone.
    """
    a = math.radians(angle_deg)
    P = make_params(damp=damping, gz=-G * math.cos(a), gx=G * math.sin(a), scoh=1e6, tcoh=1e6, etar=0.1, etatw=0.1)
    P[C.P_TANPHIW] = math.tan(math.radians(wall_phi_deg))
    P[C.P_DT] = 0.3 * R * math.sqrt(RHO / E)
    s = 2 * R - 1e-10  # barely touching: no elastic energy stored at the start
    z = R - mass() * G * math.cos(a) / kn_wall()  # resting overlap on the plane
    pos = np.array([[0.0, 0.0, z], [s, 0.0, z], [0.5 * s, 0.5 * math.sqrt(3.0) * s, z]])
    sim = Simulation(pos, np.full(3, R), P, floor(), RHO)
    sim.activate_touching()
    assert sim.bond_touching() == 3
    sim.step(settle)
    x0 = sim.pos[:, 0].mean()
    sim.step(steps)
    assert sim.bonds_intact() == 3
    return float(sim.pos[:, 0].mean() - x0)


def test_bonded_block_holds_below_and_slides_above_its_friction_angle():
    steps = int(0.05 / (0.3 * R * math.sqrt(RHO / E)))
    # held: once the block has settled (damped), it does not move any more. Undamped, or
    # lightly damped, it walks down slowly: without bending strength the bonds leave the
    # spheres a free counter-rotation mode, and vibration plus friction ratchets it.
    hold = block_on_incline(25.0, 30.0, 2 * steps, damping=0.7, settle=2 * steps)
    slide = block_on_incline(35.0, 30.0, steps)
    assert abs(hold) < 1e-2 * R
    assert slide > 0.5 * R
    # Coulomb: on a plane the block accelerates at g (sin a - cos a tan phi) (no damping here:
    # Cundall's per-component damping of the block's internal vibration would also brake the drift)
    t = steps * 0.3 * R * math.sqrt(RHO / E)
    accel = G * (math.sin(math.radians(35.0)) - math.cos(math.radians(35.0)) * math.tan(math.radians(30.0)))
    # undamped, the sliding block's counter-rotation mode makes it hop a little (less
    # contact time, less friction), so it slides up to ~15 % further than the rigid block
    coulomb = 0.5 * accel * t * t
    assert 0.98 * coulomb < slide < 1.2 * coulomb
