"""Effects of the library that act through the test's procedure: consolidation
cohesion (bonds strengthened by the applied normal load) and packing density
(the friction the sample is deposited with).

Envelope checks use common random numbers: every run of a comparison shears
the very same deposited sample, so that the difference is the effect's and
not the sample's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dem_helpers import E, R, make_params, two_spheres
from calib.shear import Effects, ParticleMaterial, ShearTest
from calib.backends.dem import DemBackend
from calib.backends.dem import contact as C
from calib.backends.dem.sample import deposit_key
from calib.errors import BackendError
from calib.fidelity import PRESETS

SMOKE = PRESETS["smoke"]
LOW, HIGH = 9.81, 29.42  # kPa: the paper's lowest and highest normal stress
# the top of the quick study's cohesion range: bonds strong enough that most of them
# outlast the peak, so that what consolidation adds to them shows in tau_max
COHESIVE = ParticleMaterial(cohesion_normal_pa=2e5, cohesion_shear_pa=2e5)
CONSOLIDATION = 3.0  # c [-]


def smoke_test(**kw) -> ShearTest:
    base = dict(particle=COHESIVE, normal_stress_kpa=LOW, fidelity=SMOKE, seed=3)
    base.update(kw)
    return ShearTest(**base)


def friction_angle_deg(tau_low: float, tau_high: float) -> float:
    """Slope of the two-point Mohr-Coulomb envelope through (LOW, tau_low), (HIGH, tau_high)."""
    return math.degrees(math.atan((tau_high - tau_low) / (HIGH - LOW)))


# --------------------------------------------------------------------------- the bond-strength rule


def test_consolidated_adhesions_closed_form():
    an, as_ = C.consolidated(3.0e-3, 5.0e-3, 0.2, 0.5)
    assert an == pytest.approx(3.0e-3 + 0.5 * 0.2)
    assert as_ == pytest.approx(5.0e-3 + 0.5 * 0.2)
    # a bond in tension gains nothing; c = 0 changes nothing, bit for bit
    assert C.consolidated(3.0e-3, 5.0e-3, -0.2, 0.5) == (3.0e-3, 5.0e-3)
    assert C.consolidated(3.0e-3, 5.0e-3, 0.2, 0.0) == (3.0e-3, 5.0e-3)


def test_bonds_take_only_the_material_strength_at_bonding():
    sigma, tau, c, overlap = 1e3, 2e3, 0.5, 4e-6
    sim = two_spheres(make_params(scoh=sigma, tcoh=tau, consol=c), overlap)
    sim.activate_touching()
    assert sim.bond_touching() == 1
    assert sim.adh[0, 0] == pytest.approx(sigma * R * R)  # Eq. 10, whatever c
    assert sim.adh[0, 1] == pytest.approx(tau * R * R)  # Eq. 11


@pytest.mark.parametrize("overlap", [4e-6, 1e-5])
def test_consolidate_adds_c_times_the_present_normal_force(overlap):
    sigma, tau, c = 1e3, 2e3, 0.5
    sim = two_spheres(make_params(scoh=sigma, tcoh=tau, consol=c), 1e-6)
    sim.activate_touching()
    assert sim.bond_touching() == 1
    sim.pos[1, 0] = 2 * R - overlap  # the load presses the pair together after bonding
    n = C.consolidate(sim.pi.shape[0], sim.pi, sim.pj, sim.pos, sim.rad, sim.P, sim.active, sim.bonded, sim.adh)
    assert n == 1
    fn = 2.0 * E * R * R / (R + R) * overlap  # Eq. 3 times the overlap
    assert sim.adh[0, 0] == pytest.approx(sigma * R * R + c * fn)
    assert sim.adh[0, 1] == pytest.approx(tau * R * R + c * fn)


def test_consolidate_bonds_nothing_new():
    sim = two_spheres(make_params(scoh=0.0, tcoh=0.0, consol=0.5), 4e-6)
    sim.activate_touching()
    assert sim.bond_touching() == 0
    assert C.consolidate(sim.pi.shape[0], sim.pi, sim.pj, sim.pos, sim.rad, sim.P, sim.active, sim.bonded, sim.adh) == 0
    assert sim.bonded[0] == 0 and sim.adh[0, 0] == 0.0 and sim.adh[0, 1] == 0.0


# --------------------------------------------------------------------------- consolidation in the shear box


@pytest.fixture(scope="module")
def packing():
    return DemBackend().deposit(smoke_test())


def _tau(packing, stress: float, **kw) -> float:
    r = DemBackend().run(smoke_test(packing=packing, normal_stress_kpa=stress, **kw))
    return r.tau_max_kpa, r


@pytest.mark.slow  # the deposit of the sample (~100 s on this machine)
def test_consolidation_cohesion_steepens_the_envelope(packing):
    eff = Effects(consolidation_cohesion=CONSOLIDATION)
    base_low, _ = _tau(packing, LOW)
    base_high, _ = _tau(packing, HIGH)
    con_low, r_low = _tau(packing, LOW, effects=eff)
    con_high, r_high = _tau(packing, HIGH, effects=eff)
    assert r_low.diagnostics["bonds_consolidated"] > 0
    gain_low, gain_high = con_low - base_low, con_high - base_high
    print(f"tau_max base {base_low:.3f} / {base_high:.3f} kPa, c={CONSOLIDATION:g} {con_low:.3f} / {con_high:.3f} kPa; "
          f"phi {friction_angle_deg(base_low, base_high):.2f} -> {friction_angle_deg(con_low, con_high):.2f} deg")
    assert gain_high > 0.0
    assert gain_high > gain_low  # the gain follows the applied load ...
    assert friction_angle_deg(con_low, con_high) > friction_angle_deg(base_low, base_high)  # ... so phi grows


@pytest.mark.slow  # the deposit of the sample (~100 s on this machine)
def test_consolidation_off_or_without_bonds_is_the_base_model(packing):
    plain = ParticleMaterial()
    base = DemBackend().run(smoke_test(packing=packing, particle=plain))
    # no bond exists without cohesion: consolidation has nothing to strengthen
    con = DemBackend().run(smoke_test(packing=packing, particle=plain, effects=Effects(consolidation_cohesion=0.5)))
    np.testing.assert_array_equal(con.shear_stress_kpa, base.shear_stress_kpa)
    np.testing.assert_array_equal(con.plate_z_mm, base.plate_z_mm)
    # c = 0 written out is the default, bit for bit, with bonds
    a = DemBackend().run(smoke_test(packing=packing))
    b = DemBackend().run(smoke_test(packing=packing, effects=Effects(consolidation_cohesion=0.0)))
    np.testing.assert_array_equal(a.shear_stress_kpa, b.shear_stress_kpa)
    assert "bonds_consolidated" not in a.diagnostics


# --------------------------------------------------------------------------- packing density


def test_deposit_friction_enters_the_deposition_key_only_when_it_changes_the_deposit():
    base = smoke_test()
    assert deposit_key(base.replace(effects=Effects(deposit_friction_deg=10.0))) != deposit_key(base)
    # the default (None) and the particle's own angle written out are the same deposit
    assert deposit_key(base.replace(effects=Effects(deposit_friction_deg=base.particle.friction_deg))) == deposit_key(base)
    # effects of the shear do not enter it
    assert deposit_key(base.replace(effects=Effects(consolidation_cohesion=0.5, wall_friction_deg=5.0))) == deposit_key(base)


@pytest.mark.parametrize("bad", [-1.0, 90.0])
def test_bad_deposit_friction_is_refused_with_the_field_name(bad):
    with pytest.raises(BackendError, match="deposit_friction_deg"):
        DemBackend().run(smoke_test(effects=Effects(deposit_friction_deg=bad)))


def test_later_effect_fields_leave_the_run_key_of_older_tests():
    import dataclasses
    import hashlib
    import json

    t = smoke_test()
    d = t.to_dict()
    d.pop("threads")
    d["effects"].pop("deposit_friction_deg")  # the key as it was before the field existed
    d["packing"] = None
    older = hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":"), default=float).encode()).hexdigest()[:32]
    assert t.key() == older
    assert t.replace(effects=Effects(deposit_friction_deg=10.0)).key() != older
    assert "deposit_friction_deg" in dataclasses.asdict(Effects())


DEPOSIT_FRICTIONS = (41.6, 10.0, 0.0)  # deg: the particle's own (the paper's), lower, frictionless
DENSITY_SEEDS = (3, 4)


@pytest.fixture(scope="module")
def density_runs():
    """Per seed and deposition friction: solid fraction, tau_max at LOW and HIGH (shear with the particle's 41.6 deg)."""
    backend = DemBackend()
    out = {}
    for seed in DENSITY_SEEDS:
        for phi in DEPOSIT_FRICTIONS:
            eff = Effects(deposit_friction_deg=None if phi == 41.6 else phi)
            t = smoke_test(particle=ParticleMaterial(), seed=seed, effects=eff)
            pack = backend.deposit(t)
            taus = [backend.run(t.replace(packing=pack, normal_stress_kpa=s)).tau_max_kpa for s in (LOW, HIGH)]
            out[seed, phi] = (pack.meta["solid_fraction"], taus[0], taus[1])
    for (seed, phi), (sf, lo, hi) in sorted(out.items()):
        print(f"seed {seed} deposit friction {phi:5.1f} deg: solid fraction {sf:.4f}, tau_max {lo:.3f} / {hi:.3f} kPa, "
              f"phi {friction_angle_deg(lo, hi):.2f} deg")
    return out


# Measured (smoke, seeds 3 / 4; tau at 9.81 / 29.42 kPa, shear with 41.6 deg, no cohesion):
#   deposit 41.6 deg: solid fraction 0.430 / 0.417, tau 12.7, 27.8 / 12.0, 34.7 kPa, phi 37.5 / 49.2 deg
#   deposit 10 deg:   solid fraction 0.473 / 0.478, tau 13.9, 41.9 / 12.8, 40.3 kPa, phi 55.0 / 54.5 deg
#   deposit  0 deg:   solid fraction 0.511 / 0.509, tau 25.0, 48.9 / 16.8, 42.4 kPa, phi 50.6 / 52.6 deg
# The solid fraction steps (>= 0.030) exceed its seed scatter (<= 0.013) at each seed; tau_max's seed mean
# rises by 8.5 / 14.4 kPa from 41.6 to 0 deg, against seed spreads of <= 8.2 / 6.9 kPa. The slope's seed
# mean rises from 43.4 (41.6 deg) to 53.2 deg (10 and 0 deg), but the loose packing's two seeds differ by
# 11.7 deg: not beyond the scatter of two seeds, so it is printed, not asserted.


def _mean(values) -> float:
    return float(np.mean(list(values)))


@pytest.mark.slow
def test_lower_deposition_friction_gives_a_denser_packing(density_runs):
    for seed in DENSITY_SEEDS:
        sf = [density_runs[seed, phi][0] for phi in DEPOSIT_FRICTIONS]
        assert sf[0] < sf[1] < sf[2], f"seed {seed}: solid fractions {sf}"


@pytest.mark.slow
def test_a_denser_packing_is_stronger(density_runs):
    loose, dense = DEPOSIT_FRICTIONS[0], DEPOSIT_FRICTIONS[-1]
    for k, stress in ((1, LOW), (2, HIGH)):
        t_loose = _mean(density_runs[seed, loose][k] for seed in DENSITY_SEEDS)
        t_dense = _mean(density_runs[seed, dense][k] for seed in DENSITY_SEEDS)
        assert t_dense > t_loose, f"tau_max at {stress} kPa: {t_loose:.3f} (deposited at {loose} deg) vs {t_dense:.3f} ({dense} deg)"
    slopes = {phi: _mean(friction_angle_deg(density_runs[seed, phi][1], density_runs[seed, phi][2]) for seed in DENSITY_SEEDS)
              for phi in DEPOSIT_FRICTIONS}
    print("seed-mean friction angle by deposition friction:", {k: round(v, 2) for k, v in slopes.items()})
