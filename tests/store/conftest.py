"""Fixtures of the trial-store tests: fresh SQLite files and shear results with a known peak."""

from __future__ import annotations

import numpy as np
import pytest

from calib.shear import Packing, ShearResult
from calib.store import TrialStore

BOX_AREA_MM2 = 3600.0


def peaked_result(peak_kpa: float = 12.0, peak_at_mm: float = 2.0, normal_kpa: float = 9.8) -> ShearResult:
    """A curve tau(x) = (peak/x0) * x * exp(1 - x/x0): its maximum is ``peak_kpa`` at x = x0."""
    x = np.round(np.arange(0.0, 6.0 + 1e-9, 0.1), 10)
    tau = (peak_kpa / peak_at_mm) * x * np.exp(1.0 - x / peak_at_mm)
    tau_max, x_peak = ShearResult.peak(x, tau)
    return ShearResult(
        displacement_mm=x,
        shear_force_n=tau * BOX_AREA_MM2 * 1e-3,  # kPa * mm^2 = 1e-3 N
        shear_stress_kpa=tau,
        plate_z_mm=30.0 - 0.01 * x,
        normal_stress_kpa=np.full_like(x, normal_kpa),
        tau_max_kpa=tau_max,
        displacement_at_peak_mm=x_peak,
        counts={"spheres": 500, "contacts": 1800, "bonds_intact": 900, "bonds_broken": 12},
        steps={"deposit": 1000, "shear": 6000},
        wall_s={"deposit": 0.5, "shear": 1.25, "total": 1.75},
        backend="dem",
        backend_version="test",
        diagnostics={"unbalanced": 1e-4, "missing": float("nan")},
        packing=Packing(np.zeros((2, 3)), np.ones(2)),
    )


@pytest.fixture
def make_result():
    return peaked_result


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'store.db'}"


@pytest.fixture
def store(sqlite_url):
    s = TrialStore(sqlite_url)
    yield s
    s.close()


@pytest.fixture
def study_id(store) -> int:
    return store.get_or_create_study("millet", {"name": "millet", "optimizer": {"budget": 10}}, "hash-1")
