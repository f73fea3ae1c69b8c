"""Output folders: one writer at a time, no silent replacement of another cache, no orphaned workers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_prepare import av1_root, opts  # noqa: F401  (fixture)

from fimp.cli import main
from fimp.data.cache import CacheWriter, SceneCache
from fimp.data.errors import OutputLockedError, PrepareError
from fimp.data.prepare import prepare
from fimp.data.prepare.runner import LOCK_FILE, OutputLock

SRC = Path(__file__).resolve().parents[1] / "src"


def _default_sigint() -> None:
    """The child gets SIGINT's default action even when this run was started in the background
    (`cmd &` makes the shell ignore SIGINT, and an ignored signal is inherited)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)




def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    return env


def _hold_lock(folder: Path) -> subprocess.Popen:
    """Another process holding the lock of ``folder`` (as a running prepare would)."""
    code = (
        "import sys, time\nfrom fimp.data.prepare.runner import OutputLock\n"
        f"OutputLock({str(folder)!r}, command='fimp data prepare --limit 400').acquire()\n"
        "print('locked', flush=True)\ntime.sleep(120)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env())
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_writer_is_refused_naming_the_holder_and_a_dead_holder_is_taken_over(av1_root, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "cache"
    holder = _hold_lock(out)
    try:
        with pytest.raises(OutputLockedError, match=rf"being written by another fimp process \(pid {holder.pid}, "
                                                    r"`fimp data prepare --limit 400`"):
            prepare(opts(av1_root, out, limit=2))
        assert not list(out.glob("shard-*.npz")) and not (out / "manifest.json").exists()
        rc = main(["data", "prepare", "--dataset", "av1", "--root", str(av1_root), "--split", "train", "--out", str(out),
                   "--workers", "1", "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and f"pid {holder.pid}" in err[0]
    finally:
        holder.kill()
        holder.wait()
    # the holder died without releasing: its lock is taken over
    logs: list[str] = []
    s = prepare(opts(av1_root, out), log=logs.append)
    assert s["num_scenes"] == 4 and any(f"lock of pid {holder.pid}" in m for m in logs)
    assert json.loads((out / LOCK_FILE).read_text() or "{}") == {}  # released at the end
    # within one process too: a held lock refuses a second writer
    with OutputLock(out):
        with pytest.raises(OutputLockedError, match=f"pid {os.getpid()}"):
            prepare(opts(av1_root, out))


def test_lock_without_flock_falls_back_to_the_recorded_pid(tmp_path, monkeypatch):
    import errno
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    out = tmp_path / "out"
    holder = _hold_lock(out)  # a process that holds the real lock and records itself
    try:
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid}"):
            OutputLock(out).acquire()
    finally:
        holder.kill()
        holder.wait()
    with OutputLock(out) as lock:  # its pid is dead now: taken over
        assert lock.took_over["pid"] == holder.pid


def test_lock_file_symlink_is_not_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_FILE).symlink_to(victim)
    with pytest.raises(PrepareError, match="cannot create the lock file"):
        OutputLock(out).acquire()
    assert victim.read_text() == "precious"


def test_prepare_refuses_a_cache_of_another_source_unless_overwrite(av1_root, tmp_path):  # noqa: F811
    from fimp.data.synthetic import make_synthetic_scene

    split = tmp_path / "sim" / "train"
    w = CacheWriter(split, source="sumo", num_history=20, num_future=30)
    sc = make_synthetic_scene(num_agents=4, num_lanes=10, seed=0, scene_id="sumo-0", with_heading=True)
    sc.source = "sumo"
    w.write("train-0000", [sc])
    w.finalize(extra={"generator": "fimp.data.simtraffic"})
    with pytest.raises(PrepareError, match=r"holds a cache of source 'sumo', not 'av1'.*--overwrite"):
        prepare(opts(av1_root, split))
    assert (split / "shard-train-0000.npz").exists() and SceneCache(split).source == "sumo"
    # the dataset folder of `fimp data sim` itself is refused too
    (tmp_path / "sim" / "sim-config.json").write_text("{}")
    with pytest.raises(PrepareError, match="is a `fimp data sim` dataset folder"):
        prepare(opts(av1_root, tmp_path / "sim", overwrite=True))
    # --overwrite replaces it
    s = prepare(opts(av1_root, split, overwrite=True))
    assert s["num_scenes"] == 4 and not (split / "shard-train-0000.npz").exists()
    assert SceneCache(split).source == "av1" and len(SceneCache(split)) == 4
    # a cache that prepare did not write (no resume record) is refused as well
    other = tmp_path / "foreign"
    CacheWriter(other, source="av1", num_history=20, num_future=30).finalize()
    with pytest.raises(PrepareError, match="did not write"):
        prepare(opts(av1_root, other))


def _descendants(pid: int) -> dict[int, tuple[str, int]]:
    """pid -> (command name, parent pid) of every live descendant of ``pid`` (one /proc snapshot)."""
    parent: dict[int, int] = {}
    name: dict[int, str] = {}
    for e in os.scandir("/proc"):
        if not e.name.isdigit():
            continue
        try:
            with open(f"/proc/{e.name}/stat") as f:
                head, rest = f.read().rsplit(")", 1)
        except OSError:
            continue
        fields = rest.split()
        if fields[0] == "Z":
            continue
        parent[int(e.name)] = int(fields[1])
        name[int(e.name)] = head.split("(", 1)[1]
    out, frontier = {}, [pid]
    while frontier:
        p = frontier.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out[c] = (name[c], pp)
                frontier.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process tree from /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_data_sim_takes_down_workers_and_sumo(tmp_path, sig):
    pytest.importorskip("sumo", reason="eclipse-sumo is not installed")
    out = tmp_path / "sim"
    cmd = [sys.executable, "-m", "fimp", "data", "sim", "--out", str(out), "--scenes", "60", "--workers", "2",
           "--no-progress"]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    seen: dict[int, tuple[str, int]] = {}
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            # one snapshot per round, recorded before the check: a sumo that appears between two
            # snapshots must be in `seen` when the loop stops (it once was not: "no simulation ran")
            kids = _descendants(proc.pid)
            seen.update(kids)
            # a simulation inside a worker (not the parent's own `sumo --version` check)
            if any(n == "sumo" and pp in kids for n, pp in kids.values()):  # sumo under a worker
                break
            time.sleep(0.05)
        assert proc.poll() is None and any(n == "sumo" and pp in seen for n, pp in seen.values()), "no simulation ran"
        seen.update(_descendants(proc.pid))
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(p) for p in seen):
        time.sleep(0.1)
    left = {p: n for p, n in seen.items() if _alive(p)}
    for p in left:  # do not leave them to the next test
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes left running after {sig.name}: {left}"
    assert not (out / ".sim-work").exists()
    assert json.loads((out / LOCK_FILE).read_text() or "{}") == {}
