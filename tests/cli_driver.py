"""Drive the real ``calib`` command in a subprocess, as a user would.

The subprocess finds the closed-form test backend through the entry point in
``tests/plugin`` (see ``tests/fakes.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "tests" / "plugin"


def env() -> dict[str, str]:
    """The environment of a calib subprocess: this tree and the test plugin first on the path."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(PLUGIN), e.get("PYTHONPATH", "")])
    return e


def calib(*args: str, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    """Run ``python -m calib ARGS`` in ``cwd``; the completed process, output captured as text."""
    return subprocess.run([sys.executable, "-m", "calib", *args], cwd=cwd, env=env(), capture_output=True, text=True,
                          timeout=timeout)
