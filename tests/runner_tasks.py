"""Top-level work functions for tests/test_runner.py (spawned workers import them by name)."""

from __future__ import annotations

import os
import subprocess
import sys
import time


def square(x: int) -> int:
    return x * x


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("task three is broken")
    return x


def die_on_two(x: int) -> int:
    if x == 2:
        os._exit(7)
    time.sleep(0.2)
    return x


def sleep_with_child(x: int) -> int:
    """A worker that starts a long-running subprocess, like a SUMO run."""
    subprocess.run([sys.executable, "-c", "import time; time.sleep(120)"], check=False)
    return x
