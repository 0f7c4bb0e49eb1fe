"""The Yade backend: the paper's procedure run by real Yade 2023.02a.

Yade runs in its own process with its own Python (Debian's ``yade`` package,
``apt-get install -y yade``); :mod:`calib.backends.yade.driver` starts it on
:mod:`script.py <calib.backends.yade.script>` with the test as JSON and reads
the result back. Nothing here imports Yade.

Usage::

    from calib.backends.yade import YadeBackend
    result = YadeBackend(timeout_s=600).run(test)      # a ShearResult
    packing = YadeBackend().deposit(test)              # steps 1-2 only

Options: ``yade_executable`` (default ``"yade"``; the environment variable
``CALIB_YADE`` overrides it), ``timeout_s`` (wall-clock limit of one Yade
process, default 6 h; None for none), ``deposit_with`` (``"dem"``, the
default, or ``"yade"``: who deposits when a test brings no packing). By
default the in-house engine deposits, so that switching a study's backend
changes the engine that shears and nothing else: both backends start from
the very same sample (the same generator, the same deposition, the same
packing cache). ``deposit_with: yade`` asks for Yade's own gravity deposition.

How the script maps the model (the same procedure as the in-house engine,
``calib/backends/dem/shearbox.py``; keep the two in step):

* spheres: ``CohFrictMat`` (young, poisson = ks/kn, density x mass_scale,
  frictionAngle, normal/shearCohesion, etaRoll/etaTwist, alphaKr/alphaKtw,
  fragile, momentRotationLaw) with ``Ip2_CohFrictMat_CohFrictMat_CohFrictPhys``
  and ``Law2_ScGeom6D_CohFrictPhys_CohesionMoment(useIncrementalForm=True,
  always_use_moment_law=False)`` (Yade's default: moments on bonded contacts
  only; True for the effect ``rolling_resistance_unbonded``); gravity g / mass_scale so that the weight
  stays m g; ``NewtonIntegrator(damping)`` is Eq. 24.
* steel walls: ``FrictMat`` thin ``Box`` bodies whose inner faces are the
  in-house engine's wall rectangles (lower box with its rim, upper box with
  its rim, fill frame while depositing), ``Ip2_FrictMat_FrictMat_FrictPhys``
  + ``Law2_ScGeom_FrictPhys_CundallStrack`` (friction = the smaller angle).
* load plate: a massless wide box moved by a PyRunner each step,
  v = alpha (F - F0) / (max(sum kn, kn_ref) dt), capped; the same PyRunner
  sums the x force on the upper box and the plate force; samples are the
  means over each ``sample_interval_mm``.
* bonds: ``setCohesionNow`` for one step when the material has cohesion;
  ``setCohesionOnNewContacts`` for the bond_reformation effect.

Yade 2023.02a's bonds carry no rolling or twisting adhesion and break only in
tension or shear; the moment limits are eta R |Fn|; the moments act while a
contact holds a bond (see calib/backends/dem/README.md for the exact semantics,
read in Yade's source).

Deposition: with ``deposit_with: yade`` Yade deposits on its own: gravity
with plain Cundall damping, which creeps and stalls (0.03-0.3 at smoke), so it
stops at ``fidelity.deposit_max_steps`` whatever it reached
(``meta['converged']`` says whether the threshold was met). The default is the
in-house engine's deposition (``deposit_with: dem``), which reaches the
paper's 1e-3.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

from calib.backends.base import Backend
from calib.shear import Packing, ShearResult, ShearTest
from calib.backends.yade import driver
from calib.errors import BackendCrashed, BackendError
from calib.timeouts import Timeout

#: the limit of one Yade process when no study sets one (calib.jobs hands the study's backend.timeout_s)
DEFAULT_TIMEOUT_S = Timeout().run_s
#: who deposits a sample when a test brings none: the in-house engine (the default:
#: the same sample as the dem backend) or Yade itself (capped at fidelity.deposit_max_steps)
DEPOSIT_ENGINES = ("dem", "yade")


class YadeBackend(Backend):
    """Runs one ShearTest in a Yade child process (see the module docstring).

    Capabilities: bond re-formation (``setCohesionOnNewContacts``) and the
    wall friction angle are native to Yade; the rolling-stiffness and
    twist-limit bases are fixed by Yade's CohFrictMat law (Eqs. 15 and 20)
    and consolidation cohesion (bonds strengthened by their normal force at
    the end of loading) has no Yade counterpart, so tests that switch those on
    are refused by :meth:`Backend.validate`. The packing-density effect
    ``deposit_friction_deg`` acts on the deposition only: the in-house engine
    applies it when it deposits (the default ``deposit_with: dem``), the
    script sets the spheres' friction angle to it while Yade deposits
    (``deposit_with: yade``); a test that brings its packing is sheared as is.
    """

    name: ClassVar[str] = "yade"
    supported_effects: ClassVar[frozenset[str]] = frozenset(
        {"bond_reformation", "wall_friction_deg", "rolling_resistance_unbonded", "deposit_friction_deg"}
    )
    accepts_packing: ClassVar[bool] = True
    option_names: ClassVar[frozenset[str]] = Backend.option_names | {"yade_executable", "timeout_s", "deposit_with"}

    def __init__(
        self,
        keep_workdir: bool = False,
        workdir_root: str | Path | None = None,
        yade_executable: str | None = None,
        timeout_s: float | None = DEFAULT_TIMEOUT_S,
        deposit_with: str = "dem",
        **options: Any,
    ) -> None:
        super().__init__(keep_workdir=keep_workdir, workdir_root=workdir_root, **options)
        if timeout_s is not None and not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
            raise BackendError(f"yade option timeout_s must be a positive number of seconds or None, got {timeout_s!r}")
        if deposit_with not in DEPOSIT_ENGINES:
            raise BackendError(f"yade option deposit_with must be one of {', '.join(DEPOSIT_ENGINES)}, got {deposit_with!r}")
        self.deposit_with = deposit_with
        self.yade_executable = yade_executable
        self.timeout_s = None if timeout_s is None else float(timeout_s)

    # ------------------------------------------------------------------ helpers
    def executable(self) -> str:
        """The resolved Yade launcher (raises BackendUnavailable if absent)."""
        return driver.resolve_executable(self.yade_executable)

    def version(self) -> str:
        exe = self.executable()
        return "Yade " + driver.yade_version(exe)

    def validate(self, test: ShearTest) -> None:
        super().validate(test)
        if test.packing is not None and test.packing.count == 0:
            raise BackendError("packing has no spheres; deposit one first or leave packing unset")
        if test.fidelity.deposit_max_steps < 1 and test.packing is None:
            raise BackendError(
                f"fidelity.deposit_max_steps must be >= 1 to deposit in Yade, got {test.fidelity.deposit_max_steps}"
            )

    # ------------------------------------------------------------------ contract
    def _simulate(self, test: ShearTest, workdir: Path) -> ShearResult:
        self.executable()  # a missing Yade is said before anything is deposited
        deposited = None
        if test.packing is None and self.deposit_with == "dem":
            deposited = self.deposit(test)
            test = test.replace(packing=deposited)
        run = self._run_child("shear", test, workdir)
        try:
            result = ShearResult.from_dict(run.result)
        except (KeyError, TypeError, ValueError) as exc:
            raise BackendCrashed(
                f"Yade's result.json lacks or garbles field {exc}. Last lines of its log:\n{driver.log_tail(run.log_path)}"
            ) from exc
        result.backend = self.name
        result.backend_version = run.result.get("yade_version") or result.backend_version
        if deposited is not None:
            result.packing = deposited
        return result

    def deposit(self, test: ShearTest) -> Packing:
        """Steps 1-2 in Yade: generate and settle under gravity.

        Yade's gravity deposition stalls at an unbalanced force of 0.1-0.3, so
        it stops at ``fidelity.deposit_unbalanced`` or after
        ``fidelity.deposit_max_steps`` steps, whichever comes first;
        ``meta['converged']`` says which.

        With the option ``deposit_with="dem"`` the in-house engine deposits
        instead (the same sample both backends then start from).

        Raises:
            BackendError: Yade is missing, crashed, or timed out.
        """
        if self.deposit_with == "dem":
            from calib.backends.registry import get_backend

            return get_backend("dem").deposit(test.replace(packing=None))
        self.validate(test.replace(packing=None))
        with self.workdir("deposit") as workdir:
            run = self._run_child("deposit", test.replace(packing=None), workdir)
        data = run.result.get("packing")
        if not isinstance(data, dict):
            raise BackendCrashed("Yade's deposit result has no packing")
        packing = Packing.from_dict(data)
        if not math.isfinite(float(packing.meta.get("unbalanced_force", math.nan))):
            raise BackendCrashed("Yade's deposit reported a non-finite unbalanced force")
        return packing

    def _run_child(self, job: str, test: ShearTest, workdir: Path) -> driver.YadeRun:
        exe = self.executable()
        version = driver.yade_version(exe)
        config = {"job": job, "test": test.to_dict(), "calib_expects_yade": version}
        return driver.run_yade(config, Path(workdir), exe, self.timeout_s, threads=test.threads)
