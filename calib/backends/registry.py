"""Backend names -> Backend classes, found through entry points.

Every backend, the built-in ones too, is registered under the
``calib.backends`` entry-point group (``pyproject.toml``) and loaded lazily,
only when a study or a command names it: the contract in
:mod:`calib.backends.base` knows no implementation, and importing the
registry imports no engine. When calib runs from a source tree that was
never installed (no entry points), the built-in names fall back to the same
``module:attribute`` strings as in ``pyproject.toml``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from calib.backends.base import Backend
from calib.errors import BackendError

ENTRY_POINT_GROUP = "calib.backends"

#: The built-in backends, as in pyproject.toml's entry points (the fallback for an uninstalled tree).
BUILTIN: dict[str, str] = {"dem": "calib.backends.dem:DemBackend", "yade": "calib.backends.yade:YadeBackend"}

_REGISTERED: dict[str, Callable[[], Any]] = {}


def _load_target(target: str) -> Callable[[], Any]:
    module, _, attr = target.partition(":")
    return lambda: getattr(importlib.import_module(module), attr)


def register(name: str, loader: Callable[[], type[Backend]]) -> Callable[[], None]:
    """Register a backend in this process (tests, benchmarks); returns the function that removes it."""
    _REGISTERED[name] = loader

    def unregister() -> None:
        _REGISTERED.pop(name, None)

    return unregister


def available_backends() -> dict[str, Callable[[], Any]]:
    """Name -> loader of every backend: entry points, then the built-in fallback, then in-process ones."""
    found: dict[str, Callable[[], Any]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.load)
    for name, target in BUILTIN.items():
        found[name] = _load_target(target)  # built-in names cannot be shadowed by a plugin
    for name, loader in _REGISTERED.items():
        found.setdefault(name, loader)
    return found


def backend_class(name: str) -> type[Backend]:
    """The Backend subclass registered as ``name``."""
    registry = available_backends()
    try:
        loader = registry[name]
    except KeyError:
        raise BackendError(f"unknown backend '{name}'; expected one of {', '.join(sorted(registry))}") from None
    cls = loader()
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise BackendError(f"backend '{name}' does not resolve to a Backend subclass (got {cls!r})")
    return cls


def get_backend(name: str, **options: Any) -> Backend:
    """Instantiate the backend registered as ``name``."""
    return backend_class(name)(**options)
