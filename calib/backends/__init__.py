"""Simulation backends behind one contract.

:mod:`calib.backends.base` is the contract (:class:`Backend`),
:mod:`calib.backends.registry` finds implementations by name; the model of a
shear test they exchange lives in :mod:`calib.shear`.
"""

from calib.backends.base import Backend
from calib.backends.registry import available_backends, get_backend

__all__ = ["Backend", "available_backends", "get_backend"]