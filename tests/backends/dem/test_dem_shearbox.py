"""The smoke-fidelity shear box end to end: contract, determinism, trends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.shear import Effects, ParticleMaterial, ShearTest
from calib.backends.dem import DemBackend
from calib.backends.dem import contact as C
from calib.backends.dem.shearbox import make_params
from calib.errors import BackendError
from calib.fidelity import PRESETS

SMOKE = PRESETS["smoke"]


def smoke_test(**kw) -> ShearTest:
    base = dict(particle=ParticleMaterial(), normal_stress_kpa=19.61, fidelity=SMOKE, seed=3)
    base.update(kw)
    return ShearTest(**base)


@pytest.fixture(scope="module")
def packing():
    return DemBackend().deposit(smoke_test())


def test_deposit_reaches_a_static_packing(packing):
    meta = packing.meta
    assert meta["unbalanced_force"] < SMOKE.deposit_unbalanced
    assert meta["coordination"] > 2.0
    assert packing.count > 100
    # the packing fills the box to its top (strike-off) and lies inside it
    box = smoke_test().box.scaled(SMOKE.box_scale)
    assert packing.positions_mm[:, 2].max() <= box.height_mm
    assert packing.positions_mm[:, 0].min() > 0 and packing.positions_mm[:, 0].max() < box.length_mm
    assert (packing.positions_mm[:, 2] - packing.radii_mm).min() > -1e-3


def test_relaxation_damping_changes_the_path_to_rest_not_the_criterion(packing):
    """Another relaxation damping than the default shares the fall, so it keeps the same
    spheres; it ends at rest too, at another packing, under its own key."""
    from calib.backends.dem import sample

    assert packing.meta["deposit_damping"] == sample.DEPOSIT_DAMPING == 0.1
    damped = sample.deposit(smoke_test(), relax_damping=0.0)
    assert damped.meta["deposit_damping"] == 0.0
    assert damped.meta["key"] != packing.meta["key"]
    assert damped.meta["unbalanced_force"] < SMOKE.deposit_unbalanced
    assert damped.meta["steps_fall"] == packing.meta["steps_fall"]
    assert damped.count == packing.count
    assert not np.array_equal(damped.positions_mm, packing.positions_mm)


def test_run_returns_a_complete_result_and_reuses_the_packing(packing):
    backend = DemBackend()
    test = smoke_test()
    first = backend.run(test)  # deposits (the same sample: content-keyed) and returns it
    assert first.packing is not None and first.packing.digest() == packing.digest()
    again = backend.run(test.replace(packing=packing))
    assert again.packing is None
    np.testing.assert_array_equal(first.shear_stress_kpa, again.shear_stress_kpa)
    r = again
    n = len(r.displacement_mm)
    assert n == round(SMOKE.shear_distance_mm / SMOKE.sample_interval_mm) + 1
    assert r.displacement_mm[-1] == pytest.approx(SMOKE.shear_distance_mm, rel=1e-3)
    assert r.tau_max_kpa == pytest.approx(r.shear_stress_kpa.max())
    area = (test.box.length_mm * SMOKE.box_scale) * (test.box.width_mm * SMOKE.box_scale) * 1e-6
    np.testing.assert_allclose(r.shear_stress_kpa, r.shear_force_n / area * 1e-3)
    # the servo holds the normal stress during shear
    assert np.median(r.normal_stress_kpa) == pytest.approx(test.normal_stress_kpa, rel=0.05)
    assert r.counts["spheres"] == packing.count and r.counts["contacts"] > packing.count
    assert set(r.steps) >= {"load", "shear"} and r.steps["shear"] > 0
    assert r.backend == "dem" and r.backend_version.startswith("calib-dem")
    assert r.diagnostics["inertial_number"] > 0


def test_identical_curves_across_thread_counts(packing):
    backend = DemBackend()
    a = backend.run(smoke_test(packing=packing, threads=1))
    b = backend.run(smoke_test(packing=packing, threads=2))
    np.testing.assert_array_equal(a.shear_force_n, b.shear_force_n)
    np.testing.assert_array_equal(a.plate_z_mm, b.plate_z_mm)


def test_tau_max_rises_with_normal_stress(packing):
    backend = DemBackend()
    low = backend.run(smoke_test(packing=packing, normal_stress_kpa=11.96))
    high = backend.run(smoke_test(packing=packing, normal_stress_kpa=29.42))
    assert high.tau_max_kpa > low.tau_max_kpa * 1.3


def test_tau_max_rises_with_cohesion_and_bonds_break(packing):
    backend = DemBackend()
    dry = backend.run(smoke_test(packing=packing))
    wet = backend.run(smoke_test(packing=packing, particle=ParticleMaterial(cohesion_normal_pa=1e6, cohesion_shear_pa=1e6)))
    assert dry.counts["bonds_intact"] == 0 and dry.counts["bonds_broken"] == 0
    assert wet.tau_max_kpa > dry.tau_max_kpa * 1.5
    assert wet.counts["bonds_broken"] > 0 and wet.counts["bonds_intact"] > 0


def test_wall_friction_effect_changes_the_run(packing):
    backend = DemBackend()
    base = backend.run(smoke_test(packing=packing))
    slick = backend.run(smoke_test(packing=packing, effects=Effects(wall_friction_deg=0.0)))
    assert slick.tau_max_kpa != base.tau_max_kpa


def test_effect_switches_reach_the_kernel_parameters():
    t = smoke_test(effects=Effects(bond_reformation=True, rolling_stiffness_basis="kn", twist_limit_basis="shear",
                                   wall_friction_deg=20.0, consolidation_cohesion=0.3, rolling_resistance_unbonded=True),
                   particle=ParticleMaterial(cohesion_normal_pa=1e3, cohesion_shear_pa=1e3))
    P = make_params(t, 1e-6)
    assert P[C.P_REFORM] == 1.0 and P[C.P_ROLL_KN] == 1.0 and P[C.P_TWIST_SHEAR] == 1.0 and P[C.P_MOMENT_ALWAYS] == 1.0
    assert make_params(smoke_test(), 1e-6)[C.P_MOMENT_ALWAYS] == 0.0  # the paper's model: bonded contacts only
    assert P[C.P_CONSOL] == 0.3
    assert P[C.P_TANPHIW] == pytest.approx(math.tan(math.radians(20.0)))
    # without the override the wall friction is min(steel 40.1, particle 41.6), as in Yade
    assert make_params(smoke_test(), 1e-6)[C.P_TANPHIW] == pytest.approx(math.tan(math.radians(40.1)))
    assert set(DemBackend.supported_effects) == {"bond_reformation", "rolling_stiffness_basis", "twist_limit_basis",
                                                 "wall_friction_deg", "consolidation_cohesion", "rolling_resistance_unbonded",
                                                 "deposit_friction_deg"}


@pytest.mark.parametrize("bad", [Effects(rolling_stiffness_basis="kr"), Effects(twist_limit_basis="x"), Effects(consolidation_cohesion=-1.0)])
def test_bad_effects_are_refused_with_the_field_name(bad):
    with pytest.raises(BackendError, match="effects"):
        DemBackend().run(smoke_test(effects=bad))


def test_disk_cache_returns_the_same_packing(tmp_path, packing):
    a = DemBackend(cache_dir=tmp_path).deposit(smoke_test())
    assert a.digest() == packing.digest()
    from calib.backends.dem import sample

    sample._MEMORY.clear()
    assert list(tmp_path.glob("packing-*.json"))
    b = DemBackend(cache_dir=tmp_path).deposit(smoke_test())
    assert b.digest() == packing.digest()


def test_deposit_timestep_factor_keeps_the_sample_and_steps_the_shear_at_its_own_factor(packing):
    import dataclasses

    from calib.backends.dem.sample import deposit_key
    from calib.backends.dem.shearbox import timestep

    base = smoke_test(packing=packing)
    fid = dataclasses.replace(SMOKE, timestep_factor=0.8, deposit_timestep_factor=SMOKE.timestep_factor)
    test = base.replace(fidelity=fid)
    rad = packing.radii_mm * 1e-3
    # the deposition is the one at the smaller factor: same step, same key, so the same sample
    assert timestep(test, rad, mass_scale=1.0, deposit=True) == timestep(base, rad, mass_scale=1.0, deposit=True)
    assert deposit_key(test.replace(packing=None)) == deposit_key(base.replace(packing=None))
    assert deposit_key(base.replace(packing=None, fidelity=dataclasses.replace(SMOKE, timestep_factor=0.8))) != deposit_key(base)
    # the shear takes the larger step: 0.8 / 0.5 of it, and as many times fewer steps over the same distance
    a, b = DemBackend().run(base), DemBackend().run(test)
    assert b.diagnostics["dt_s"] == pytest.approx(a.diagnostics["dt_s"] * 0.8 / SMOKE.timestep_factor, rel=1e-12)
    assert b.steps["shear"] == pytest.approx(a.steps["shear"] * SMOKE.timestep_factor / 0.8, rel=0.01)
    assert np.isfinite(b.shear_stress_kpa).all() and b.tau_max_kpa > 0


def test_fidelity_fields_added_later_leave_the_keys_of_older_tests():
    import dataclasses
    import hashlib
    import json

    t = smoke_test()
    d = t.to_dict()
    assert "deposit_timestep_factor" not in d["fidelity"]  # at its default (None) it is not written
    d.pop("threads")
    d["effects"] = t.effects.key_dict()
    d["packing"] = None
    older = hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":"), default=float).encode()).hexdigest()[:32]
    assert t.key() == older
    set_ = t.replace(fidelity=dataclasses.replace(SMOKE, deposit_timestep_factor=0.3))
    assert set_.key() != older
    assert ShearTest.from_dict(set_.to_dict()).fidelity == set_.fidelity  # written when set, read back
    assert ShearTest.from_dict(t.to_dict()).fidelity == t.fidelity
