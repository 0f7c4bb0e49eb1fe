"""Simulation backends behind one contract (see :mod:`calib.backends.base`)."""

from calib.backends.base import (
    BACKENDS,
    Backend,
    BoxGeometry,
    Effects,
    Fidelity,
    Packing,
    ParticleMaterial,
    ShearResult,
    ShearTest,
    WallMaterial,
    get_backend,
)

__all__ = [
    "BACKENDS",
    "Backend",
    "BoxGeometry",
    "Effects",
    "Fidelity",
    "Packing",
    "ParticleMaterial",
    "ShearResult",
    "ShearTest",
    "WallMaterial",
    "get_backend",
]
