"""Closed-form checks of the CohFrictMat law on one or two spheres."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.backends.dem import contact as C
from calib.backends.dem.engine import Simulation

from dem_helpers import E, NU, PHI, R, RHO, make_params, mass, two_spheres


def kn_of(r1: float, r2: float, e: float = E) -> float:
    return 2.0 * e * r1 * e * r2 / (e * r1 + e * r2)


@pytest.mark.parametrize("r1,r2", [(R, R), (0.8e-3, 1.0e-3)])
def test_normal_force_is_kn_times_overlap(r1, r2):
    overlap = 2e-6
    sim = two_spheres(make_params(), overlap, r1, r2)
    sim.step(1)
    kn = kn_of(r1, r2)
    # force on sphere 0 pushes it to -x with kn * overlap (Eq. 5)
    assert sim.fpair[0, 0] == pytest.approx(-kn * overlap, rel=1e-12)
    assert abs(sim.fpair[0, 1]) < 1e-15 and abs(sim.fpair[0, 2]) < 1e-15


def test_kn_follows_young_modulus():
    overlap = 2e-6
    a = two_spheres(make_params(e=E), overlap)
    b = two_spheres(make_params(e=3 * E), overlap)
    a.step(1)
    b.step(1)
    assert b.fpair[0, 0] == pytest.approx(3.0 * a.fpair[0, 0], rel=1e-12)


def test_collision_lasts_half_a_period_and_is_elastic():
    P = make_params()
    sim = two_spheres(P, overlap=-1e-9, kinematic=False)
    v0 = 0.01
    sim.vel[0, 0] = v0
    sim.vel[1, 0] = -v0
    in_contact = 0
    for _ in range(3000):
        sim.step(1)
        in_contact += int(sim.active[0]) if sim.active.size else 0
    m_eff = mass() / 2.0
    half_period = math.pi * math.sqrt(m_eff / kn_of(R, R))
    assert in_contact * P[C.P_DT] == pytest.approx(half_period, rel=0.02)
    # no damping: the spheres leave with the speed they came with
    assert sim.vel[0, 0] == pytest.approx(-v0, rel=1e-3)
    assert sim.vel[1, 0] == pytest.approx(v0, rel=1e-3)


def test_tangential_spring_then_coulomb_sliding():
    P = make_params()
    overlap = 5e-6
    sim = two_spheres(P, overlap)
    kn = kn_of(R, R)
    ks = NU * kn
    fn = kn * overlap
    dt = P[C.P_DT]
    v = 1e-4  # sphere 1 slides along +y
    sim.vel[1, 1] = v
    alpha = 2 * R / (2 * R - overlap)  # Yade's ratcheting correction on the relative velocity
    k_elastic = int(0.5 * fn * math.tan(math.radians(PHI)) / (ks * alpha * v * dt))
    sim.step(k_elastic)
    # elastic: F_s = ks * (relative tangential displacement), Eq. 6; it drags sphere 0 along +y
    expected = ks * alpha * v * dt * k_elastic
    assert np.linalg.norm(sim.fs[0]) == pytest.approx(expected, rel=1e-3)
    assert sim.fs[0, 1] < 0.0  # stored as -ks du: the force on sphere 0 is -F_s, along +y
    sim.step(3 * k_elastic)
    # sliding: |F_s| = Fn tan(phi) (Eqs. 7-8)
    d = sim.pos[1] - sim.pos[0]
    fn_now = kn * (2 * R - np.linalg.norm(d))
    assert np.linalg.norm(sim.fs[0]) == pytest.approx(fn_now * math.tan(math.radians(PHI)), rel=1e-5)  # fn_now is one step later


def bonded_pair(P: np.ndarray, overlap: float) -> Simulation:
    sim = two_spheres(P, overlap)
    sim.activate_touching()
    assert sim.bond_touching() == 1
    return sim


@pytest.mark.parametrize("factor,holds", [(0.999, True), (1.001, False)])
def test_bond_breaks_at_its_tensile_strength(factor, holds):
    sigma = 5e3
    P = make_params(scoh=sigma, tcoh=sigma)
    sim = bonded_pair(P, 1e-6)
    adhesion = sigma * R * R  # Eq. 10
    assert sim.adh[0, 0] == pytest.approx(adhesion)
    gap = factor * adhesion / kn_of(R, R)
    sim.pos[1, 0] = 2 * R + gap
    sim.step(1)
    if holds:
        assert sim.bonded[0] == 1 and sim.active[0] == 1
        assert sim.fpair[0, 0] == pytest.approx(factor * adhesion, rel=1e-9)  # tension pulls sphere 0 to +x
    else:
        assert sim.bonded[0] == 0 and sim.active[0] == 0
        assert np.all(sim.fpair[0] == 0.0)
        assert sim.bonds_formed() - sim.bonds_intact() == 1


@pytest.mark.parametrize("factor,holds", [(0.999, True), (1.001, False)])
def test_bond_breaks_at_its_shear_strength(factor, holds):
    tau = 4e3
    overlap = 2e-6
    P = make_params(scoh=1e5, tcoh=tau)
    sim = bonded_pair(P, overlap)
    fn = kn_of(R, R) * overlap
    tanphi = math.tan(math.radians(PHI))
    limit = tau * R * R + fn * tanphi  # Eq. 7 with the bond's shear adhesion (Eq. 11)
    sim.fs[0] = [0.0, factor * limit, 0.0]  # stored shear force, as if sheared to there
    sim.step(1)
    fs = math.hypot(sim.fpair[0, 1], sim.fpair[0, 2])
    if holds:
        assert sim.bonded[0] == 1
        assert fs == pytest.approx(factor * limit, rel=1e-9)
    else:
        assert sim.bonded[0] == 0 and sim.active[0] == 1  # broken, still in compression
        assert fs == pytest.approx(fn * tanphi, rel=1e-9)  # the limit drops in the same step


STRONG_PA = 1e9  # a bond strength that no moment test breaks


def rolling_pair(P: np.ndarray, overlap: float, axis: np.ndarray, omega: float, steps: int, bonded: bool = True) -> Simulation:
    """Sphere 1 spins about ``axis`` against sphere 0 (both held); bonded unless told otherwise.

    Moments act on bonded contacts only (Yade's always_use_moment_law=False), so
    the moment tests roll a bonded pair.
    """
    if bonded:
        P = P.copy()
        P[C.P_SCOH] = P[C.P_SCOH] or STRONG_PA
        P[C.P_TCOH] = P[C.P_TCOH] or STRONG_PA
        sim = bonded_pair(P, overlap)
    else:
        sim = two_spheres(P, overlap)
    sim.angvel[1] = omega * axis
    sim.step(steps)
    return sim


def applied_moment(sim: Simulation) -> np.ndarray:
    """The contact moment applied to sphere 1 (+M) and sphere 0 (-M): equal radii, so the
    force's torques R x F cancel in tpj - tpi."""
    return 0.5 * (sim.tpj[0] - sim.tpi[0])


def test_rolling_moment_is_kr_theta_until_its_limit():
    overlap = 5e-6
    eta = 0.3
    P = make_params(etar=eta)
    kn = kn_of(R, R)
    kr = R * R * NU * kn * 2.0  # Eq. 15
    dt = P[C.P_DT]
    omega = 1e-2
    sim = rolling_pair(P, overlap, np.array([0.0, 0.0, 1.0]), omega, 10)
    # Eq. 17: M_b = -kr * theta about the rolling axis, applied +M to sphere 1, -M to sphere 0
    assert sim.mb[0, 2] == pytest.approx(-kr * omega * dt * 10, rel=1e-9)
    limit = eta * R * kn * overlap  # Eq. 19
    k = int(3 * limit / (kr * omega * dt))
    sim.step(k)
    assert np.linalg.norm(sim.mb[0]) == pytest.approx(limit, rel=1e-3)  # Eq. 21 (normal force drifts slightly)


def test_rolling_stiffness_basis_kn():
    P = make_params(etar=10.0, roll_kn=1.0)
    kn = kn_of(R, R)
    dt = P[C.P_DT]
    sim = rolling_pair(P, 5e-6, np.array([0.0, 0.0, 1.0]), 1e-2, 10)
    assert sim.mb[0, 2] == pytest.approx(-R * R * kn * 2.0 * 1e-2 * dt * 10, rel=1e-9)


def test_twisting_moment_is_ktw_theta_until_its_limit():
    overlap = 5e-6
    eta = 0.2
    P = make_params(etatw=eta)
    kn = kn_of(R, R)
    ktw = R * R * NU * kn * 2.0  # Eq. 16
    dt = P[C.P_DT]
    omega = 1e-2
    sim = rolling_pair(P, overlap, np.array([1.0, 0.0, 0.0]), omega, 10)
    assert sim.mt[0, 0] == pytest.approx(-ktw * omega * dt * 10, rel=1e-6)  # Eq. 18
    limit = eta * R * kn * overlap  # Eq. 20
    sim.step(int(3 * limit / (ktw * omega * dt)))
    assert np.linalg.norm(sim.mt[0]) == pytest.approx(limit, rel=1e-9)  # Eq. 22
    # the moment acts on the spheres: +M on sphere 1 (about x), -M on sphere 0
    assert sim.tpj[0, 0] == pytest.approx(sim.mt[0, 0], rel=1e-9)
    assert sim.tpi[0, 0] == pytest.approx(-sim.mt[0, 0], rel=1e-9)


def test_twist_limit_basis_shear():
    overlap = 5e-6
    eta = 0.2
    P = make_params(etatw=eta, twist_shear=1.0, scoh=STRONG_PA, tcoh=STRONG_PA)
    sim = bonded_pair(P, overlap)  # moments act on bonded contacts
    sim.step(1)
    sim.fs[0] = [0.0, 0.0, 1e-3]  # a stored shear force below the limit
    sim.angvel[1] = [1e-2, 0.0, 0.0]
    sim.step(20000)
    fs = float(np.linalg.norm(sim.fs[0]))
    assert np.linalg.norm(sim.mt[0]) == pytest.approx(eta * R * fs, rel=1e-6)  # ref. [12]: eta_tw R |Fs|


def test_moments_vanish_with_eta_zero():
    sim = rolling_pair(make_params(etar=0.0), 5e-6, np.array([0.0, 0.0, 1.0]), 1e-2, 50)
    assert np.all(sim.mb[0] == 0.0)
    sim = rolling_pair(make_params(etar=0.1), 5e-6, np.array([0.0, 0.0, 1.0]), 1e-2, 50)
    assert np.linalg.norm(sim.mb[0]) > 0.0


@pytest.mark.parametrize("always", [0.0, 1.0])
def test_an_unbonded_contact_carries_a_moment_only_with_the_always_on_effect(always):
    # Yade's always_use_moment_law: False (the paper's model, the default) or True
    # (effect rolling_resistance_unbonded); the pair never had a bond
    sim = rolling_pair(make_params(etar=0.3, etatw=0.3, moment_always=always), 5e-6, np.array([1.0, 1.0, 0.0]), 1e-2, 50, bonded=False)
    assert sim.active[0] == 1 and sim.bonded[0] == 0
    if always:
        assert np.linalg.norm(sim.mb[0]) > 0.0 and np.linalg.norm(sim.mt[0]) > 0.0
        assert np.allclose(applied_moment(sim), sim.mb[0] + sim.mt[0], rtol=1e-9, atol=0.0)
    else:
        assert np.all(sim.mb[0] == 0.0) and np.all(sim.mt[0] == 0.0)
        assert np.all(applied_moment(sim) == 0.0)


def roll_past_the_limit(P: np.ndarray, overlap: float) -> tuple[Simulation, float]:
    """A bonded pair rolled until the bending moment sits on its limit; returns (sim, limit)."""
    sim = bonded_pair(P, overlap)
    kn = kn_of(R, R)
    kr = R * R * NU * kn * P[C.P_AKR]
    omega = 1e-2
    limit = P[C.P_ETAR] * R * kn * overlap  # Eq. 19: eta_r min(R) |Fn|
    sim.angvel[1] = [0.0, 0.0, omega]
    sim.step(int(3 * limit / (kr * omega * P[C.P_DT])))
    return sim, limit


@pytest.mark.parametrize("always", [0.0, 1.0])
def test_the_moment_stops_with_the_bond_unless_always_on(always):
    overlap = 5e-6
    tau = 4e3
    P = make_params(etar=0.3, scoh=1e5, tcoh=tau, moment_always=always)
    sim, limit = roll_past_the_limit(P, overlap)
    # bonded and rolled past its limit: the moment sits on eta_r min(R) |Fn| and acts (Eq. 21)
    assert sim.bonded[0] == 1
    fn = kn_of(R, R) * (2 * R - np.linalg.norm(sim.pos[1] - sim.pos[0]))
    assert np.linalg.norm(sim.mb[0]) == pytest.approx(0.3 * R * fn, rel=1e-6)
    assert np.allclose(applied_moment(sim), sim.mb[0] + sim.mt[0], rtol=1e-9, atol=0.0)
    frozen = sim.mb[0].copy()
    # break the bond in shear (a stored shear force past tau r^2 + Fn tan(phi)); the contact stays
    sim.fs[0] = [0.0, 2.0 * (tau * R * R + fn * math.tan(math.radians(PHI))), 0.0]
    sim.step(1)
    assert sim.bonded[0] == 0 and sim.active[0] == 1
    if always:  # the stored moment carries on, still limited by eta_r min(R) |Fn|
        assert np.linalg.norm(sim.mb[0]) == pytest.approx(limit, rel=1e-3)
        assert np.linalg.norm(applied_moment(sim)) == pytest.approx(np.linalg.norm(sim.mb[0] + sim.mt[0]), rel=1e-9)
    else:  # none from the breaking step on; Yade leaves the stored moment frozen, never applied again
        assert np.all(applied_moment(sim) == 0.0)
        sim.step(200)
        assert np.all(applied_moment(sim) == 0.0)
        assert np.array_equal(sim.mb[0], frozen)


def test_a_reformed_bond_starts_its_moment_from_zero():
    overlap = 5e-6
    sigma = 5e3
    P = make_params(etar=0.3, scoh=sigma, tcoh=1e5, reform=1.0)
    sim, limit = roll_past_the_limit(P, overlap)
    assert np.linalg.norm(sim.mb[0]) == pytest.approx(limit, rel=1e-3)
    # pulled apart past the tensile strength: the bond breaks and the contact is gone
    sim.pos[1, 0] = 2 * R + 2.0 * sigma * R * R / kn_of(R, R)
    sim.step(1)
    assert sim.active[0] == 0 and np.all(applied_moment(sim) == 0.0)
    # back into contact: setCohesionOnNewContacts bonds the new contact, whose moment starts at zero
    sim.pos[1, 0] = 2 * R - overlap
    sim.angvel[1] = 0.0
    sim.step(1)
    assert sim.active[0] == 1 and sim.bonded[0] == 1 and sim.nform[0] == 2
    assert np.all(sim.mb[0] == 0.0)
    kr = R * R * NU * kn_of(R, R) * P[C.P_AKR]
    sim.angvel[1] = [0.0, 0.0, 1e-2]
    sim.step(10)
    assert sim.mb[0, 2] == pytest.approx(-kr * 1e-2 * P[C.P_DT] * 10, rel=1e-9)  # Eq. 17 again, from zero
    assert np.allclose(applied_moment(sim), sim.mb[0] + sim.mt[0], rtol=1e-9, atol=0.0)


def test_unbonded_contact_is_removed_when_it_separates():
    sim = two_spheres(make_params(), 1e-6)
    sim.step(1)
    assert sim.active[0] == 1
    sim.pos[1, 0] = 2 * R + 1e-9
    sim.step(1)
    assert sim.active[0] == 0 and np.all(sim.fpair[0] == 0.0)


def test_bond_reformation_bonds_new_contacts_only_when_switched_on():
    for reform, expected in [(0.0, 0), (1.0, 1)]:
        P = make_params(scoh=1e4, tcoh=1e4, reform=reform)
        sim = two_spheres(P, overlap=-1e-7)
        sim.step(1)
        assert sim.active.size == 0 or sim.active[0] == 0
        sim.pos[1, 0] = 2 * R - 1e-6  # the spheres come into contact
        sim.step(1)
        assert sim.active[0] == 1
        assert sim.bonded[0] == expected


def test_consolidation_cohesion_does_not_act_at_bonding():
    # it strengthens bonds at the end of loading (test_dem_effects.py), not under gravity at bonding
    sigma, tau, c = 1e3, 2e3, 0.5
    overlap = 4e-6
    P = make_params(scoh=sigma, tcoh=tau, consol=c)
    sim = bonded_pair(P, overlap)
    assert sim.adh[0, 0] == pytest.approx(sigma * R * R)
    assert sim.adh[0, 1] == pytest.approx(tau * R * R)


def test_pair_stiffness_closed_form():
    P = make_params(akr=3.0, aktw=1.5)
    r1, r2 = 0.8e-3, 1.0e-3
    kn, ks, kr, ktw = C.pair_stiffness(r1, r2, P)
    assert kn == pytest.approx(2 * E * r1 * r2 / (r1 + r2))
    assert ks == pytest.approx(NU * kn)
    assert kr == pytest.approx(r1 * r2 * ks * 3.0)
    assert ktw == pytest.approx(r1 * r2 * ks * 1.5)


def test_simulation_density_sets_the_mass():
    sim = Simulation(np.zeros((1, 3)), np.array([R]), make_params(), None, RHO, mass_scale=10.0)
    assert 1.0 / sim.inv_m[0] == pytest.approx(10.0 * mass())
    assert sim.m_grav[0] == pytest.approx(mass())


def test_a_candidate_pair_without_a_contact_holds_zeros_in_every_slot():
    # the pair law skips a candidate that neither had a contact nor touches, and the force sum
    # skips every pair without a contact: both rely on such a pair's slots being zero
    rng = np.random.default_rng(7)
    n = 60
    pos = rng.uniform(0.0, 8 * R, (n, 3))
    sim = Simulation(pos, np.full(n, R), make_params(scoh=2e3, tcoh=2e3, etar=0.2, etatw=0.2, reform=1.0), None, RHO, skin_m=R)
    sim.vel[:] = rng.normal(0.0, 0.05, (n, 3))
    sim.angvel[:] = rng.normal(0.0, 50.0, (n, 3))
    lost = formed = 0
    for _ in range(40):
        before = sim.active.astype(bool)
        sim.step(25)
        after = sim.active.astype(bool)
        if before.shape == after.shape:
            lost += int((before & ~after).sum())
            formed += int((~before & after).sum())
        idle = ~after
        assert idle.sum() > 0
        for name in ("fs", "mb", "mt", "fpair", "tpi", "tpj"):
            assert np.all(getattr(sim, name)[idle] == 0.0), name
        assert np.all(sim.fmag[idle] == 0.0) and np.all(sim.bonded[idle] == 0)
    assert lost > 0 and formed > 0  # contacts came and went while it was checked
