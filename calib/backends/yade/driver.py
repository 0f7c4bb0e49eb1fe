"""Run ``script.py`` inside Yade as a child process and read its result.

Yade 2023.02a (Debian's ``yade`` package) brings its own Python 3.11; calib
never imports it. One call = one child process in a private working
directory that holds everything needed to rerun it by hand::

    test.json            the ShearTest (ShearTest.to_dict())
    script.py            the simulation, run inside Yade
    calib_yade_quiet.py  preloaded with -L: no TCP prompt, no XML-RPC port
    calib_procedure.py   calib/shear/procedure.py: the procedure's numbers, as the in-house engine's
    yade.log             Yade's stdout and stderr
    result.json          written by the script (ShearResult.to_dict())

    PYTHONPATH=. yade -n -x -L calib_yade_quiet script.py test.json result.json

Failures become :class:`~calib.errors.BackendError` subclasses that carry the
tail of ``yade.log``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calib.errors import BackendCrashed, BackendTimeout, BackendUnavailable

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "script.py"
PRELOAD = HERE / "calib_yade_quiet.py"
#: the procedure's arithmetic, shared with the in-house engine; the script imports it by this name
PROCEDURE = HERE.parent.parent / "shear" / "procedure.py"
PROCEDURE_MODULE = "calib_procedure"
ENV_EXECUTABLE = "CALIB_YADE"
DEFAULT_EXECUTABLE = "yade"
INSTALL_HINT = "install it with `apt-get install yade` (Debian's package, Yade 2023.02a)"
LOG_TAIL_LINES = 25

_versions: dict[str, str] = {}  # resolved executable path -> version string


@dataclass(frozen=True)
class YadeRun:
    """What one finished child left behind."""

    result: dict[str, Any]
    log_path: Path
    returncode: int


def resolve_executable(name: str | None = None) -> str:
    """The absolute path of the Yade launcher to use.

    Precedence: the environment variable ``CALIB_YADE``, then ``name``, then
    ``yade`` on ``PATH``.

    Raises:
        BackendUnavailable: no such executable here.
    """
    wanted = os.environ.get(ENV_EXECUTABLE) or name or DEFAULT_EXECUTABLE
    path = shutil.which(wanted)
    if path is None:
        raise BackendUnavailable(
            f"Yade executable '{wanted}' not found; {INSTALL_HINT}, "
            f"or point {ENV_EXECUTABLE} / the yade_executable option at it"
        )
    return path


def yade_version(executable: str, timeout_s: float = 60.0) -> str:
    """``yade --version`` of ``executable`` (cached per path), e.g. ``2023.02a``.

    Raises:
        BackendUnavailable: the program does not answer like Yade.
    """
    if executable in _versions:
        return _versions[executable]
    try:
        proc = subprocess.run(
            [executable, "--version"],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise BackendUnavailable(f"'{executable} --version' failed ({exc}); {INSTALL_HINT}") from exc
    match = re.search(r"Yade version:\s*(\S+)", proc.stdout + proc.stderr)
    if proc.returncode != 0 or match is None:
        raise BackendUnavailable(
            f"'{executable}' does not look like Yade (--version printed {proc.stdout.strip()[:80]!r}); {INSTALL_HINT}"
        )
    _versions[executable] = match.group(1)
    return _versions[executable]


def log_tail(log_path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last ``lines`` lines of a log, or a note that there is none."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return "(no log was written)"
    tail = text.strip().splitlines()[-lines:]
    return "\n".join(tail) if tail else "(the log is empty)"


def run_yade(
    config: dict[str, Any],
    workdir: Path,
    executable: str,
    timeout_s: float | None,
    threads: int = 1,
) -> YadeRun:
    """Run the script on ``config`` inside Yade, in ``workdir``.

    Args:
        config: the JSON document the script reads (a ShearTest dict plus a
            ``job`` entry saying what to do).
        workdir: an existing private directory; the log stays there.
        executable: the resolved Yade launcher.
        timeout_s: wall-clock limit; None for none.
        threads: OpenMP threads for Yade (``-j``).
    Returns:
        The parsed result and where the log is.
    Raises:
        BackendTimeout: the run took longer than ``timeout_s`` (it is killed).
        BackendCrashed: non-zero exit, a signal, or a missing or malformed result.
    """
    workdir = Path(workdir)
    config_path = workdir / "test.json"
    result_path = workdir / "result.json"
    log_path = workdir / "yade.log"
    config_path.write_text(json.dumps(config))
    shutil.copy(SCRIPT, workdir / SCRIPT.name)
    shutil.copy(PRELOAD, workdir / PRELOAD.name)
    shutil.copy(PROCEDURE, workdir / f"{PROCEDURE_MODULE}.py")
    argv = [
        executable, "-n", "-x", "-j", str(max(1, int(threads))),
        "-L", PRELOAD.stem, SCRIPT.name, config_path.name, result_path.name,
    ]  # fmt: skip
    env = dict(os.environ)
    env["PYTHONPATH"] = str(workdir)  # only the preload module; Yade adds its own paths
    env.pop("DISPLAY", None)
    env["OMP_NUM_THREADS"] = str(max(1, int(threads)))
    # Output goes to a file, not a pipe: a grandchild holding a pipe open can
    # never block us. The child leads its own process group so that a timeout
    # kills everything it started.
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            argv, cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        try:
            returncode = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            raise BackendTimeout(
                f"Yade ran past its time limit of {timeout_s:g} s and was killed; raise timeout_s "
                f"or lower the fidelity. Last lines of its log:\n{log_tail(log_path)}"
            ) from None
        except BaseException:
            _kill_group(proc)
            raise
    if returncode != 0:
        how = f"was killed by signal {-returncode}" if returncode < 0 else f"exited with status {returncode}"
        raise BackendCrashed(f"Yade {how}. Last lines of its log:\n{log_tail(log_path)}")
    if not result_path.exists():
        raise BackendCrashed(f"Yade exited normally but wrote no {result_path.name}. Last lines of its log:\n{log_tail(log_path)}")
    try:
        result = json.loads(result_path.read_text())
    except (OSError, ValueError) as exc:
        raise BackendCrashed(
            f"Yade wrote a malformed {result_path.name} ({exc}). Last lines of its log:\n{log_tail(log_path)}"
        ) from exc
    if not isinstance(result, dict):
        raise BackendCrashed(
            f"Yade wrote a {type(result).__name__} to {result_path.name}, expected an object. "
            f"Last lines of its log:\n{log_tail(log_path)}"
        )
    if "error" in result:
        raise BackendCrashed(f"the Yade script failed: {result['error']}. Last lines of its log:\n{log_tail(log_path)}")
    return YadeRun(result=result, log_path=log_path, returncode=returncode)


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()
