"""The shard runner shared by `fimp data prepare` and `fimp data sim` (no SUMO needed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import runner_tasks as rt
from test_output_safety import _alive, _descendants, _env

from fimp.data.prepare.runner import run_shards

TESTS = Path(__file__).resolve().parent


def _default_sigint() -> None:
    """The child gets SIGINT's default action even when this run was started in the background
    (`cmd &` makes the shell ignore SIGINT, and an ignored signal is inherited)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)



@pytest.mark.parametrize("workers", [1, 2])

def test_results_reach_the_parent_and_done_tasks_are_skipped(workers):
    got: list[int] = []
    n = run_shards(rt.square, range(6), got.append, workers=workers, done=lambda t: t in (0, 5))
    assert n == 4 and sorted(got) == [1, 4, 9, 16]
    assert run_shards(rt.square, [], got.append, workers=workers) == 0


def test_worker_errors_and_deaths_stop_the_run_with_a_clear_error():
    with pytest.raises(ValueError, match="task three is broken"):
        run_shards(rt.fail_on_three, range(6), lambda r: None, workers=2)
    with pytest.raises(RuntimeError, match=r"a worker process died \(exit code 7\) while running task 2"):
        run_shards(rt.die_on_two, range(4), lambda r: None, workers=2)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process tree from /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_takes_down_workers_and_their_children(sig):
    code = (
        f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nimport runner_tasks as rt\n"
        "from fimp.data.prepare.runner import run_shards\n"
        "if __name__ == '__main__':\n"
        "    run_shards(rt.sleep_with_child, range(4), print, workers=2)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=_env(), stderr=subprocess.DEVNULL,
                            preexec_fn=_default_sigint)
    seen: dict = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            seen.update(_descendants(proc.pid))
            # both workers have started their long-running child
            if sum(pp in seen and pp != proc.pid for _, pp in seen.values()) >= 2:
                break
            time.sleep(0.05)
        assert sum(pp != proc.pid for _, pp in seen.values()) >= 2, seen
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(p) for p in seen):
        time.sleep(0.1)
    left = {p: n for p, n in seen.items() if _alive(p)}
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"left running after {sig.name}: {left}"
