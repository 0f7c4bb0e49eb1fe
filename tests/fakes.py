"""Test doubles (tests only): a closed-form backend and an inline executor.

`AnalyticBackend` stands in for a shear-box simulation where a test needs the
calibration loop, not the physics: its peak shear stress follows a
Mohr–Coulomb line whose intercept grows with bond strength and whose slope
grows with rolling resistance, like the paper's Fig. 6 observations. It can
be told to fail (raise, return NaN) at given cohesions to exercise the failure
paths. `InlineExecutor` runs jobs synchronously in this process, so a test can
register doubles in the backend registry. Subprocess tests reach the double
through the plugin entry point in tests/plugin (PYTHONPATH), the same way a
third-party backend would be installed.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from calib.backends import registry
from calib.backends.base import Backend
from calib.shear import ShearResult, ShearTest
from calib.errors import BackendError

CALLS: list[str] = []


def analytic_tau_kpa(normal_stress_kpa: float, cohesion_pa: float, eta: float, moments_unbonded: bool = False) -> float:
    """tau = c(cohesion) + sigma * tan(phi(eta)): intercept from bonds, slope from rolling resistance.

    ``moments_unbonded``: rolling resistance on every contact, so the slope answers eta twice as strongly
    (phi = 22 + 120 eta deg) and the envelope bends up by 0.01 kPa x (sigma - 20)^2 / 1 kPa."""
    c_kpa = 4.0 * math.log10(max(cohesion_pa, 1.0)) - 8.0
    phi = math.radians(22.0 + (120.0 if moments_unbonded else 60.0) * eta)
    bend = 0.01 * (normal_stress_kpa - 20.0) ** 2 if moments_unbonded else 0.0
    return c_kpa + normal_stress_kpa * math.tan(phi) + bend


def sample_offset(seed: int, normal_stress_kpa: float) -> float:
    """A standard-normal offset of the sample ``seed`` at one load (common to every candidate on that sample)."""
    return float(np.random.default_rng([seed, int(round(normal_stress_kpa * 1000))]).standard_normal())


def box_factor(box_bias: float, box_scale: float) -> float:
    """tau at ``box_scale`` over tau on the full box: 1 + box_bias at the smoke box (0.25), 1 at scale 1,
    linear in 1 / box_scale between (option ``box_bias``)."""
    return 1.0 + box_bias * (1.0 / box_scale - 1.0) / 3.0


def wall_friction_shift_kpa(normal_stress_kpa: float, delta_deg: float) -> float:
    """The double's wall-friction effect: a curvature of the envelope, 0.02 kPa per degree x ((sigma - 20) / 3.16)^2."""
    return 0.02 * delta_deg * (normal_stress_kpa - 20.0) ** 2 / 10.0


class AnalyticBackend(Backend):
    """Also models three effects in closed form: ``wall_friction_deg`` bends the envelope
    (:func:`wall_friction_shift_kpa`, a shape that re-tuning cohesion and eta cannot give),
    ``bond_reformation`` adds 1 kPa at every load (a shift that re-tuning absorbs), and
    ``rolling_resistance_unbonded`` doubles the slope's answer to eta and bends the envelope the other way
    (:func:`analytic_tau_kpa`)."""

    name = "analytic"
    supported_effects = frozenset({"wall_friction_deg", "bond_reformation", "rolling_resistance_unbonded"})
    option_names = Backend.option_names | {"sleep_s", "fail_above_pa", "nan_above_pa", "fail_deposit", "seed_noise_kpa",
                                                "box_bias"}

    def _simulate(self, test: ShearTest, workdir: Path) -> ShearResult:
        p = test.particle
        CALLS.append(test.key())
        fail_above = self.options.get("fail_above_pa")
        if fail_above is not None and p.cohesion_normal_pa > fail_above:
            raise BackendError(f"bond strength {p.cohesion_normal_pa:.3g} Pa blew the packing apart (test double)")
        nan_above = self.options.get("nan_above_pa")
        tau = analytic_tau_kpa(test.normal_stress_kpa, p.cohesion_normal_pa, p.eta_roll,
                               bool(test.effects.rolling_resistance_unbonded))
        if test.effects.wall_friction_deg is not None:
            tau += wall_friction_shift_kpa(test.normal_stress_kpa, test.effects.wall_friction_deg - test.wall.friction_deg)
        if test.effects.bond_reformation:
            tau += 1.0
        if self.options.get("seed_noise_kpa"):  # a sample's own offset: the same for every candidate on it
            tau += float(self.options["seed_noise_kpa"]) * sample_offset(test.seed, test.normal_stress_kpa)
        if self.options.get("box_bias"):  # a small box overstates tau, like the real engine's 11-38 %
            tau *= box_factor(float(self.options["box_bias"]), test.fidelity.box_scale)
        if self.options.get("sleep_s"):
            time.sleep(float(self.options["sleep_s"]))
        x = np.linspace(0.0, 3.0, 31)
        curve = tau * np.sin(np.clip(x / 2.0, 0, 1) * math.pi / 2)
        if nan_above is not None and p.cohesion_normal_pa > nan_above:
            curve[5] = math.nan
        tau_max, at = ShearResult.peak(x, np.nan_to_num(curve))
        return ShearResult(
            displacement_mm=x,
            shear_force_n=curve * 3.6,
            shear_stress_kpa=curve,
            plate_z_mm=np.full_like(x, 30.0),
            normal_stress_kpa=np.full_like(x, test.normal_stress_kpa),
            tau_max_kpa=tau_max,
            displacement_at_peak_mm=at,
            counts={"spheres": 0},
        )

    def deposit(self, test: ShearTest):
        from calib.shear import Packing

        if self.options.get("fail_deposit"):
            raise BackendError("the sample would not settle (test double, option fail_deposit)")
        rng = np.random.default_rng(test.seed)
        return Packing(rng.uniform(0, 10, (4, 3)), np.full(4, 0.9), {"unbalanced_force": 0.0, "coordination": 0.0})


class _InlineJob:
    def __init__(self, key: str, value: Any = None, error: BaseException | None = None) -> None:
        self.key, self.value, self.error, self.attempts = key, value, error, 1


class InlineExecutor:
    """Runs each job at submit time in this process (slots: how many the calibrator may keep in flight)."""

    def __init__(self, slots: int = 1) -> None:
        self.slots = slots
        self.submitted: list[str] = []

    def submit(self, key, fn, /, *args, **kwargs):
        self.submitted.append(key)
        try:
            return _InlineJob(key, fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - re-raised by result()
            return _InlineJob(key, error=exc)

    def wait(self, jobs, timeout=None):
        return list(jobs), []

    def result(self, job):
        if job.error is not None:
            raise job.error
        return job.value

    def close(self) -> None:
        pass


def register_analytic():
    """Put AnalyticBackend in the registry; returns an undo callable."""
    return registry.register("analytic", lambda: AnalyticBackend)
