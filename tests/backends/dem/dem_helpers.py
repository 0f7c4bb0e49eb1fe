"""Helpers for the DEM engine's closed-form tests: one or two spheres, set up by hand."""

from __future__ import annotations

import math

import numpy as np

from calib.backends.dem import contact as C
from calib.backends.dem.engine import Simulation

E = 20e6
NU = 0.2
RHO = 1393.0
PHI = 41.6
R = 0.9e-3


def make_params(**kw: float) -> np.ndarray:
    """Paper material, steel walls, no damping, no gravity, a small dt."""
    P = C.new_params()
    P[C.P_E] = E
    P[C.P_NU] = NU
    P[C.P_TANPHI] = math.tan(math.radians(PHI))
    P[C.P_AKR] = 2.0
    P[C.P_AKTW] = 2.0
    P[C.P_EW] = 200e9
    P[C.P_NUW] = 0.3
    P[C.P_TANPHIW] = math.tan(math.radians(40.1))
    m = RHO * 4.0 / 3.0 * math.pi * R**3
    P[C.P_DT] = 0.02 * math.sqrt(m / (E * R))
    for name, value in kw.items():
        P[getattr(C, "P_" + name.upper())] = value
    return P


def two_spheres(P: np.ndarray, overlap: float, r1: float = R, r2: float = R, kinematic: bool = True) -> Simulation:
    """Sphere 0 at the origin, sphere 1 on +x with the given overlap [m]."""
    pos = np.array([[0.0, 0.0, 0.0], [r1 + r2 - overlap, 0.0, 0.0]])
    sim = Simulation(pos, np.array([r1, r2]), P, None, RHO, skin_m=0.5 * R)
    if kinematic:
        sim.inv_m[:] = 0.0
        sim.inv_i[:] = 0.0
    return sim


def mass(r: float = R) -> float:
    return RHO * 4.0 / 3.0 * math.pi * r**3


