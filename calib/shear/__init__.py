"""The model of a direct shear test, apart from who runs it.

``calib.shear`` is the ground floor of the project and imports nothing else
of ``calib``: the materials, the box, the fidelity, the effect switches, the
packing, :class:`ShearTest` and :class:`ShearResult` (:mod:`calib.shear.model`),
the canonical keys of loads and moistures (:mod:`calib.shear.keys`) and the
arithmetic of the paper's procedure that every engine shares
(:mod:`calib.shear.procedure`).
"""

from calib.shear.keys import load_key, load_label, moisture_key
from calib.shear.model import (
    CONTACT_MODEL,
    BoxGeometry,
    Effects,
    Fidelity,
    IncompleteResult,
    Packing,
    ParticleMaterial,
    ShearResult,
    ShearTest,
    WallMaterial,
)

__all__ = [
    "CONTACT_MODEL",
    "BoxGeometry",
    "Effects",
    "Fidelity",
    "IncompleteResult",
    "Packing",
    "ParticleMaterial",
    "ShearResult",
    "ShearTest",
    "WallMaterial",
    "load_key",
    "load_label",
    "moisture_key",
]
