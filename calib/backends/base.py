"""Backend contract: one direct shear box test in, one result out.

A backend turns a :class:`~calib.shear.ShearTest` (plain, JSON-serialisable,
hashable data) into a :class:`~calib.shear.ShearResult`. Units are in the
field names at this boundary (mm, kPa, Pa, N, s); every backend converts to
SI inside. This module is the contract only: implementations live in
``calib.backends.dem`` and ``calib.backends.yade`` (and in plugins) and are
found by name through :mod:`calib.backends.registry`.

Contract of :meth:`Backend.run` (template method):

* It validates the test, creates a private working directory (owned and removed
  by ``run`` unless ``keep_workdir``), times the call, and checks that the
  result is finite and complete. Backends implement only :meth:`_simulate`.
* Determinism: the same test (including ``seed`` and ``threads``) gives the
  same curve, bit for bit, on the same machine.
* Thread/process safety: ``run`` may be called from many processes at once; a
  backend keeps no state between calls other than caches keyed by content.
* Failure: a backend raises :class:`~calib.errors.BackendError` (or a
  subclass) with a message a user can act on; it never returns junk.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

from calib.errors import BackendError
from calib.shear import IncompleteResult, Packing, ShearResult, ShearTest

# --------------------------------------------------------------------------- backend


class Backend:
    """Base of every backend. Subclasses implement :meth:`_simulate` only.

    Class attributes (capabilities):
        name: registry name ("dem", "yade").
        supported_effects: names of :class:`Effects` fields this backend models;
            a test that activates another one is refused in :meth:`validate`.
        accepts_packing: whether a test may carry an initial packing.
    """

    name: ClassVar[str] = "base"
    supported_effects: ClassVar[frozenset[str]] = frozenset()
    accepts_packing: ClassVar[bool] = True
    #: constructor options a study may give under backend.options (checked when the study is read)
    option_names: ClassVar[frozenset[str]] = frozenset({"keep_workdir", "workdir_root"})

    def __init__(self, keep_workdir: bool = False, workdir_root: str | Path | None = None, **options: Any) -> None:
        self.keep_workdir = keep_workdir
        self.workdir_root = None if workdir_root is None else Path(workdir_root)
        self.options = options

    # ------------------------------------------------------------------ public API
    def validate(self, test: ShearTest) -> None:
        """Raise BackendError if this backend cannot run ``test`` faithfully.

        Raises:
            BackendError: an effect it does not model is active, or a value is
                out of its physical range.
        """
        unsupported = [e for e in test.effects.active() if e not in self.supported_effects]
        if unsupported:
            raise BackendError(
                f"backend '{self.name}' does not model effect(s) {', '.join(unsupported)}; "
                f"switch them off or use a backend that has them"
            )
        if test.packing is not None and not self.accepts_packing:
            raise BackendError(f"backend '{self.name}' cannot start from a given packing")
        if not test.normal_stress_kpa > 0:
            raise BackendError(f"normal_stress_kpa must be > 0, got {test.normal_stress_kpa}")

    def run(self, test: ShearTest) -> ShearResult:
        """Run one shear test.

        Args:
            test: the complete description of the run.
        Returns:
            A checked, finite ShearResult with ``backend`` and ``wall_s['total']`` set.
        Raises:
            BackendError: the test cannot be run here, or the simulation failed.
        """
        self.validate(test)
        t0 = time.perf_counter()
        with self.workdir() as workdir:
            try:
                result = self._simulate(test, workdir)
            except BackendError:
                raise
            except Exception as exc:  # map anything unexpected at the boundary
                raise BackendError(f"backend '{self.name}' failed: {type(exc).__name__}: {exc}") from exc
        result.backend = result.backend or self.name
        result.wall_s = dict(result.wall_s)
        result.wall_s["total"] = time.perf_counter() - t0
        try:
            result.check()
        except IncompleteResult as exc:
            raise BackendError(str(exc)) from None
        return result

    @contextmanager
    def workdir(self, purpose: str = "") -> Iterator[Path]:
        """A fresh private directory under ``workdir_root`` (default: the system's temp), removed afterwards
        unless ``keep_workdir``; ``purpose`` goes into its name (``calib-yade-deposit-...``)."""
        root = None if self.workdir_root is None else str(self.workdir_root)
        if root is not None:
            Path(root).mkdir(parents=True, exist_ok=True)
        path = Path(tempfile.mkdtemp(prefix=f"calib-{self.name}-{purpose + '-' if purpose else ''}", dir=root))
        try:
            yield path
        finally:
            if not self.keep_workdir:
                shutil.rmtree(path, ignore_errors=True)

    def deposit(self, test: ShearTest) -> Packing:
        """Generate and deposit a sample for ``test`` (steps 1-2 of the paper).

        Returns:
            The settled packing, with ``meta`` reporting at least
            ``unbalanced_force`` and ``coordination`` reached.
        Raises:
            BackendError: deposition failed or this backend cannot deposit.
        """
        raise BackendError(f"backend '{self.name}' cannot deposit a sample on its own")

    def version(self) -> str:
        """The engine's version string, reported in each result."""
        return ""

    # ------------------------------------------------------------------ to implement
    def _simulate(self, test: ShearTest, workdir: Path) -> ShearResult:
        """Run the five steps of the paper for ``test`` inside ``workdir``.

        Args:
            test: validated test.
            workdir: an empty private directory for scratch files.
        Returns:
            The result (``run`` checks it).
        Raises:
            BackendError: with a message a user can act on.
        """
        raise NotImplementedError
