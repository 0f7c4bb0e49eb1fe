"""The Yade backend against the real Yade 2023.02a (marked ``yade``).

Locally these tests skip when Yade is absent; with ``CALIB_REQUIRE_YADE=1``
(CI, which installs it with ``apt-get install -y yade``) a missing Yade
fails them. The failure-path tests use fake executables written into the
test's tmp dir (test doubles live in tests/ only) and need no Yade.
"""

from __future__ import annotations

import math
import os
import shutil
import stat
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from calib.backends.registry import get_backend
from calib.shear import Effects, Packing, ParticleMaterial, ShearTest, WallMaterial
from calib.backends.yade import YadeBackend, driver
from calib.errors import BackendCrashed, BackendError, BackendTimeout, BackendUnavailable
from calib.fidelity import resolve

YADE = shutil.which(os.environ.get("CALIB_YADE") or "yade")
REQUIRED = os.environ.get("CALIB_REQUIRE_YADE") == "1"


@pytest.fixture(scope="module")
def yade_exe() -> str:
    if YADE is None:
        if REQUIRED:
            pytest.fail("CALIB_REQUIRE_YADE=1 but no Yade executable found (apt-get install -y yade)")
        pytest.skip("Yade is not installed here (apt-get install -y yade); set CALIB_REQUIRE_YADE=1 to fail instead")
    return YADE


# The smoke box (0.25: 15 x 15 x 7.5 mm, about 260 spheres once trimmed),
# 1 mm of shear.
SMALL = resolve({"preset": "smoke", "shear_distance_mm": 1.0, "deposit_max_steps": 30000})
MATERIAL = ParticleMaterial(eta_roll=0.05, eta_twist=0.05)
COHESIVE = ParticleMaterial(cohesion_normal_pa=20e3, cohesion_shear_pa=20e3, eta_roll=0.05, eta_twist=0.05)


#: one sphere: the failure-path tests hand it over, so that nothing is deposited before the fake Yade runs
ONE_SPHERE = Packing(np.array([[7.5, 7.5, 0.9]]), np.array([0.9]))


def small_test(normal_stress_kpa: float = 19.61, **changes) -> ShearTest:
    return ShearTest(MATERIAL, normal_stress_kpa, fidelity=SMALL, seed=3).replace(**changes)


@pytest.fixture(scope="module")
def yade_deposit(yade_exe) -> Packing:
    """A sample Yade deposited on its own (frictionless, 10 g: it settles in 30 000 steps)."""
    test = small_test().replace(
        particle=ParticleMaterial(friction_deg=0.0), wall=WallMaterial(friction_deg=0.0), gravity_m_s2=98.1
    )
    return YadeBackend(yade_executable=yade_exe, timeout_s=300, deposit_with="yade").deposit(test)


@pytest.fixture(scope="module")
def packing(yade_deposit) -> Packing:
    """The deposit trimmed to the box height: the sample the shear tests start from."""
    height = small_test().box.scaled(SMALL.box_scale).height_mm
    keep = yade_deposit.positions_mm[:, 2] + yade_deposit.radii_mm <= height
    return Packing(yade_deposit.positions_mm[keep], yade_deposit.radii_mm[keep], dict(yade_deposit.meta))


def fake_yade(tmp_path: Path, body: str) -> str:
    """An executable that answers --version like Yade and then runs ``body``."""
    path = tmp_path / "fake-yade"
    path.write_text(
        f"#!{sys.executable}\n"
        + textwrap.dedent(
            """
            import sys, time, json
            if "--version" in sys.argv:
                print("Yade version: 2023.02a-fake")
                sys.exit(0)
            args = [a for a in sys.argv[1:] if a.endswith(".json")]
            config, result = args[0], args[1]
            print("fake yade started on", config)
            """
        )
        + textwrap.dedent(body)
    )
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return str(path)


# ----------------------------------------------------------------------------- no Yade needed


@pytest.mark.yade
def test_missing_executable_is_unavailable_with_install_hint(monkeypatch):
    monkeypatch.delenv("CALIB_YADE", raising=False)
    backend = YadeBackend(yade_executable="yade-that-does-not-exist-here")
    with pytest.raises(BackendUnavailable) as info:
        backend.run(small_test(packing=ONE_SPHERE))
    message = str(info.value)
    assert "\n" not in message
    assert "apt-get install yade" in message
    assert "yade-that-does-not-exist-here" in message


@pytest.mark.yade
def test_env_variable_overrides_the_option(monkeypatch, tmp_path):
    exe = fake_yade(tmp_path, "")
    monkeypatch.setenv("CALIB_YADE", exe)
    assert YadeBackend(yade_executable="yade-that-does-not-exist-here").executable() == exe
    assert YadeBackend().version() == "Yade 2023.02a-fake"


@pytest.mark.yade
def test_unsupported_effects_are_refused_by_name():
    backend = YadeBackend(yade_executable="yade-that-does-not-exist-here")
    for effects, name in [
        (Effects(rolling_stiffness_basis="kn"), "rolling_stiffness_basis"),
        (Effects(twist_limit_basis="shear"), "twist_limit_basis"),
        (Effects(consolidation_cohesion=0.1), "consolidation_cohesion"),
    ]:
        with pytest.raises(BackendError, match=name):
            backend.validate(small_test(effects=effects))
    # the native effects pass validation
    backend.validate(small_test(effects=Effects(bond_reformation=True, wall_friction_deg=20.0, rolling_resistance_unbonded=True)))


@pytest.mark.yade
def test_malformed_result_is_a_crash_with_the_log_tail(monkeypatch, tmp_path):
    monkeypatch.delenv("CALIB_YADE", raising=False)
    exe = fake_yade(tmp_path, 'print("MARKER-before-garbage")\nopen(result, "w").write("{not json")\n')
    with pytest.raises(BackendCrashed) as info:
        YadeBackend(yade_executable=exe, timeout_s=60).run(small_test(packing=ONE_SPHERE))
    assert "malformed" in str(info.value)
    assert "MARKER-before-garbage" in str(info.value)


@pytest.mark.yade
def test_missing_fields_and_nonzero_exit_are_crashes(monkeypatch, tmp_path):
    monkeypatch.delenv("CALIB_YADE", raising=False)
    exe = fake_yade(tmp_path, 'json.dump({"tau_max_kpa": 1.0}, open(result, "w"))\n')
    with pytest.raises(BackendCrashed, match="lacks or garbles field"):
        YadeBackend(yade_executable=exe, timeout_s=60).run(small_test(packing=ONE_SPHERE))
    (tmp_path / "sub").mkdir()
    exe = fake_yade(tmp_path / "sub", 'print("MARKER-dying")\nsys.exit(3)\n')
    with pytest.raises(BackendCrashed, match="status 3") as info:
        YadeBackend(yade_executable=exe, timeout_s=60).run(small_test(packing=ONE_SPHERE))
    assert "MARKER-dying" in str(info.value)


@pytest.mark.yade
def test_timeout_kills_the_child_and_keeps_the_log(monkeypatch, tmp_path):
    monkeypatch.delenv("CALIB_YADE", raising=False)
    exe = fake_yade(tmp_path, 'print("MARKER-sleeping", flush=True)\ntime.sleep(60)\n')
    with pytest.raises(BackendTimeout) as info:
        YadeBackend(yade_executable=exe, timeout_s=1.5).run(small_test(packing=ONE_SPHERE))
    assert "MARKER-sleeping" in str(info.value)


@pytest.mark.yade
def test_options_are_checked():
    with pytest.raises(BackendError, match="timeout_s"):
        YadeBackend(timeout_s=-1)
    with pytest.raises(BackendError, match="deposit_with must be one of dem, yade"):
        YadeBackend(deposit_with="lammps")


@pytest.mark.yade
def test_registry_builds_the_yade_backend():
    backend = get_backend("yade", yade_executable="x", timeout_s=5)
    assert isinstance(backend, YadeBackend) and backend.timeout_s == 5


# ----------------------------------------------------------------------------- real Yade


@pytest.mark.yade
def test_real_timeout_on_real_yade(yade_exe):
    with pytest.raises(BackendTimeout, match="time limit"):
        YadeBackend(yade_executable=yade_exe, timeout_s=0.5, deposit_with="yade").run(small_test())


@pytest.mark.yade
def test_deposit_returns_a_settled_packing_inside_the_box(yade_deposit):
    box = small_test().box.scaled(SMALL.box_scale)
    p = yade_deposit
    # the in-house engine's count: 0.5993 of the box volume in spheres of mean d^3 + 3 d sd^2
    generated = round(0.5993 * box.length_mm * box.width_mm * box.height_mm / (math.pi / 6 * (1.8**3 + 3 * 1.8 * 0.1**2)))
    assert p.count + p.meta["removed_above_box"] == generated
    r = p.radii_mm
    x, y, z = p.positions_mm.T
    # struck off at the box top (centres above it removed), then settled again
    assert p.meta["removed_above_box"] > 0 and np.all(z <= box.height_mm + 0.05)
    # inside the box frame (walls at 0 and L, W; floor at 0), give or take the overlaps
    slack = 0.05 * r
    assert np.all(x - r >= -slack) and np.all(x + r <= box.length_mm + slack)
    assert np.all(y - r >= -slack) and np.all(y + r <= box.width_mm + slack)
    assert np.all(z - r >= -slack)
    # settled: filling the lower box and more
    assert box.lower_height_mm < p.meta["top_mm"] < box.height_mm + 2 * r.max()
    assert p.meta["steps"] <= SMALL.deposit_max_steps
    assert p.meta["converged"] == (p.meta["unbalanced_force"] < SMALL.deposit_unbalanced)
    assert p.meta["coordination"] > 3.0  # walls included
    # radii follow d = 1.8 +- 0.1 mm clipped at 3 std
    assert np.all(np.abs(2 * r - 1.8) <= 0.3 + 1e-12)


@pytest.mark.yade
def test_shear_curve_is_finite_and_strength_grows_with_load(yade_exe, packing):
    backend = YadeBackend(yade_executable=yade_exe, timeout_s=300)
    results = {}
    for load in (11.96, 29.42):
        res = backend.run(small_test(load, packing=packing))
        results[load] = res
        assert res.backend == "yade" and res.backend_version.startswith("Yade 2023")
        assert len(res.displacement_mm) >= 10
        assert np.all(np.isfinite(res.shear_stress_kpa))
        assert np.all(np.diff(res.displacement_mm) > 0)
        assert len(res.displacement_mm) == round(SMALL.shear_distance_mm / SMALL.sample_interval_mm) + 1
        assert res.displacement_mm[-1] == pytest.approx(SMALL.shear_distance_mm, rel=0.02)
        # Eq. 2: stress is the upper box's force over the box area
        area_m2 = (60 * SMALL.box_scale * 1e-3) ** 2
        assert np.allclose(res.shear_stress_kpa, res.shear_force_n / area_m2 / 1e3)
        assert res.tau_max_kpa == pytest.approx(res.shear_stress_kpa.max())
        # loading ends with the plate's mean force within 2 % of sigma_load (the
        # servo then lags a dilating sample by err = rate k dt / alpha)
        assert res.normal_stress_kpa[0] == pytest.approx(load, rel=0.02)
        assert res.diagnostics["load_converged"] == 1.0
        assert res.counts["spheres"] == packing.count
        assert res.packing is None  # it started from the given sample
    assert results[29.42].tau_max_kpa > results[11.96].tau_max_kpa
    # a frictional sample: the mobilised friction exceeds tan 15 deg
    assert results[29.42].tau_max_kpa / 29.42 > math.tan(math.radians(15))


@pytest.mark.yade
def test_same_test_same_curve(yade_exe, packing):
    backend = YadeBackend(yade_executable=yade_exe, timeout_s=300)
    test = small_test(19.61, packing=packing)
    a, b = backend.run(test), backend.run(test)
    assert np.array_equal(a.shear_force_n, b.shear_force_n)


@pytest.mark.yade
def test_parallel_runs_do_not_collide(yade_exe, packing, tmp_path):
    backend = YadeBackend(yade_executable=yade_exe, timeout_s=300, keep_workdir=True, workdir_root=tmp_path)
    tests = [small_test(19.61, packing=packing), small_test(29.42, packing=packing)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(backend.run, tests))
    assert results[1].tau_max_kpa != results[0].tau_max_kpa
    logs = sorted(tmp_path.glob("calib-yade-*/yade.log"))
    assert len(logs) == 2
    for log in logs:
        text = log.read_text()
        # no TCP prompt, no XML-RPC server: nothing to collide on
        assert "TCP python prompt" not in text and "XMLRPC info provider" not in text


@pytest.mark.yade
def test_native_effects_are_honoured(yade_exe, packing):
    backend = YadeBackend(yade_executable=yade_exe, timeout_s=300)
    plain = backend.run(small_test(19.61, particle=COHESIVE, packing=packing))
    # bond_reformation (setCohesionOnNewContacts): contacts made while shearing bond too
    reform = backend.run(small_test(19.61, particle=COHESIVE, packing=packing, effects=Effects(bond_reformation=True)))
    assert plain.diagnostics["bonds_at_setcohesion"] == reform.diagnostics["bonds_at_setcohesion"] > 0
    assert reform.counts["bonds_intact"] > plain.counts["bonds_intact"]
    # wall_friction_deg: frictionless steel; Yade takes the smaller of the two angles
    slick = backend.run(small_test(19.61, particle=COHESIVE, packing=packing, effects=Effects(wall_friction_deg=0.0)))
    assert plain.diagnostics["wall_friction_deg"] == pytest.approx(40.1)
    assert slick.diagnostics["wall_friction_deg"] == 0.0
    # the side walls no longer drag the upper half along: less force on the upper box
    assert slick.tau_max_kpa < plain.tau_max_kpa


@pytest.mark.yade
def test_an_error_inside_the_yade_script_is_a_crash_with_its_traceback(yade_exe, tmp_path):
    with pytest.raises(BackendCrashed) as info:
        driver.run_yade({"job": "shear", "test": {"fidelity": {}}}, tmp_path, yade_exe, timeout_s=120)
    message = str(info.value)
    assert "status 1" in message and "KeyError" in message
    assert (tmp_path / "yade.log").exists() and (tmp_path / "result.json").exists()


@pytest.mark.yade
def test_one_sphere_under_the_plate_matches_the_closed_form(yade_exe):
    """A sphere between floor and plate: each contact compresses by F / kn (Eq. 3, wall radius = R)."""
    radius_mm = 0.9
    fid = resolve({"preset": "smoke", "shear_distance_mm": 0.1, "sample_interval_mm": 0.05})
    box = small_test().box.scaled(fid.box_scale)
    one = Packing(np.array([[box.length_mm / 2, box.width_mm / 2, radius_mm]]), np.array([radius_mm]))
    test = ShearTest(ParticleMaterial(diameter_std_mm=0.0), 11.96, fidelity=fid, packing=one)
    res = YadeBackend(yade_executable=yade_exe, timeout_s=120).run(test)
    force_n = 11.96e3 * box.area_mm2 * 1e-6
    r = radius_mm * 1e-3
    e_s, e_w = test.particle.young_pa, test.wall.young_pa
    kn = 2 * e_w * r * e_s * r / (e_w * r + e_s * r)
    weight_n = test.particle.density_kg_m3 * 4 / 3 * math.pi * r**3 * test.gravity_m_s2
    expected_mm = (2 * r - force_n / kn - (force_n + weight_n) / kn) * 1e3
    assert res.normal_stress_kpa[0] == pytest.approx(11.96, rel=0.02)
    assert res.plate_z_mm[0] == pytest.approx(expected_mm, abs=0.02 * (2 * force_n / kn) * 1e3)


def test_by_default_the_yade_backend_starts_from_the_in_house_sample():
    # switching a study's backend changes the engine that shears and nothing else:
    # the same generator, the same deposition, the very same packing
    fid = resolve({"preset": "smoke", "box_scale": 0.17, "deposit_max_steps": 1_000_000})
    test = ShearTest(MATERIAL, 19.61, fidelity=fid, seed=5)
    assert YadeBackend().deposit_with == "dem"
    from calib.backends.dem import DemBackend

    ours = YadeBackend(yade_executable="yade-that-does-not-exist-here").deposit(test)
    theirs = DemBackend().deposit(test)
    assert ours.digest() == theirs.digest()
    assert ours.meta["unbalanced_force"] < fid.deposit_unbalanced
