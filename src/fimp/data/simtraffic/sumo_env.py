"""Locating and calling the SUMO binaries that ship inside the ``eclipse-sumo`` wheel.

No ``SUMO_HOME`` environment variable is needed: the wheel's ``sumo.SUMO_HOME`` is used and
passed to every subprocess. ``FIMP_SUMO_HOME`` overrides it (a system SUMO, or tests that
simulate a broken installation).
"""

from __future__ import annotations

import math
import os
import resource
import signal
import subprocess
import sys
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

__all__ = ["SimError", "GridlockError", "NoScenarioError", "sumo_home", "binary", "tool", "run", "sumo_version"]


class SimError(RuntimeError):
    """A simulation step failed; the message names the shard / file and the problem."""


class GridlockError(SimError):
    """The simulation jammed (too many teleports or vehicles that could not be inserted)."""


class NoScenarioError(SimError):
    """A network produced no valid scenario (no focal agent with interaction, or every window dropped)."""


def sumo_home() -> Path:
    """The SUMO installation folder (``FIMP_SUMO_HOME`` or the eclipse-sumo wheel)."""
    env = os.environ.get("FIMP_SUMO_HOME")
    if env:
        return Path(env)
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        raise SimError("SUMO is not installed: run `pip install eclipse-sumo sumolib` (or set FIMP_SUMO_HOME)") from None
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> Path:
    """Path of the SUMO executable ``name`` (sumo, netgenerate, netconvert, duarouter)."""
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise SimError(
            f"SUMO binary {path} not found: install eclipse-sumo (`pip install eclipse-sumo`) or point FIMP_SUMO_HOME "
            "at a SUMO installation"
        )
    return path


def tool(name: str) -> Path:
    """Path of a SUMO python tool, e.g. ``randomTrips.py``."""
    path = sumo_home() / "tools" / name
    if not path.is_file():
        raise SimError(f"SUMO tool {path} not found: the SUMO installation under {sumo_home()} is incomplete")
    return path


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    # one thread per subprocess: the workers already run in parallel
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _linux_prctl():
    # looked up once here, so that the child-side hook below runs no import between fork and exec
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _linux_prctl()


def _die_with_parent() -> None:
    """Runs in the SUMO child before exec: SIGKILL it when the process that started it dies, so a
    killed worker (or a ``kill -9`` of ``fimp data sim``) never leaves a simulation running."""
    if _PRCTL is not None:
        _PRCTL(1, 9)  # PR_SET_PDEATHSIG, SIGKILL


#: wall-clock backstop of :func:`run` for a child that hangs without using CPU (a busy shared
#: machine can stretch a few CPU minutes into an hour of wall time, so this is far above the CPU limit)
WALL_BACKSTOP_S = 6 * 3600.0


def _child_limits(cpu_s: float) -> Callable[[], None]:
    def setup() -> None:
        _die_with_parent()
        # SIGXCPU at cpu_s CPU seconds, SIGKILL 5 s later: a runaway simulation is stopped by the work
        # it did, not by the wall time, which under a niced job on a loaded machine says nothing
        limit = max(1, int(math.ceil(cpu_s)))
        resource.setrlimit(resource.RLIMIT_CPU, (limit, limit + 5))

    return setup


def run(args: list[str | Path], what: str, cwd: Path | None = None, timeout: float = 900) -> str:
    """Run a SUMO program; on failure raise :class:`SimError` with its last output lines.

    ``timeout`` is in CPU seconds of the child (``RLIMIT_CPU``), not wall seconds, so a niced run on
    a busy machine is not killed for waiting; :data:`WALL_BACKSTOP_S` catches a child that hangs idle.
    """
    cmd = [str(a) for a in args]
    try:
        proc = subprocess.run(
            cmd, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            timeout=max(WALL_BACKSTOP_S, timeout), preexec_fn=_child_limits(timeout),
        )
    except FileNotFoundError:
        raise SimError(f"{what}: cannot execute {cmd[0]} (missing SUMO binary?)") from None
    except PermissionError:
        raise SimError(f"{what}: {cmd[0]} is not executable (broken SUMO installation?)") from None
    except OSError as e:
        raise SimError(f"{what}: cannot execute {cmd[0]} ({e}); the SUMO installation looks broken") from None
    except subprocess.TimeoutExpired:
        raise SimError(f"{what}: {Path(cmd[0]).name} did not finish within {max(WALL_BACKSTOP_S, timeout):.0f} s "
                       "of wall time (hung?)") from None
    if proc.returncode == -signal.SIGXCPU:
        raise SimError(f"{what}: {Path(cmd[0]).name} used more than {timeout:.0f} CPU seconds and was stopped")
    if proc.returncode != 0:
        tail = "; ".join(line.strip() for line in proc.stdout.strip().splitlines()[-4:])
        raise SimError(f"{what}: {Path(cmd[0]).name} failed with exit code {proc.returncode}: {tail or 'no output'}")
    return proc.stdout


def python_tool(name: str, args: list[str | Path], what: str, cwd: Path | None = None) -> str:
    """Run a SUMO python tool with this interpreter."""
    return run([sys.executable, tool(name), *args], what, cwd=cwd)


@lru_cache(maxsize=4)
def _version(home: str) -> str:
    out = run([binary("sumo"), "--version"], "checking the SUMO installation", timeout=60)
    first = out.strip().splitlines()[0] if out.strip() else ""
    if "SUMO" not in first:
        raise SimError(f"{binary('sumo')} --version printed {first!r}: not a working SUMO binary")
    return first.split("Version")[-1].strip() if "Version" in first else first


def sumo_version() -> str:
    """The SUMO version string; raises :class:`SimError` for a missing or broken installation."""
    return _version(str(sumo_home()))
