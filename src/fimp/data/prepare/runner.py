"""The resumable shard runner shared by ``fimp data prepare`` and ``fimp data sim``.

* :class:`OutputLock`: one writer per output folder. ``OUT/.fimp-lock`` is held with ``flock``
  while a command writes ``OUT`` and records the holder (pid, command, start time); a second
  writer gets :class:`~fimp.data.errors.OutputLockedError` naming the holder. The kernel drops
  the lock when its process dies, so the lock of a killed run is taken over by the next one.
* :func:`check_writable`: the write probe, through a fresh temporary name (``O_EXCL``, so a
  planted symlink is never followed).
* :func:`run_shards`: run ``work(task)`` for every task not yet ``done``, in this process or a
  pool of spawned worker processes, and hand each result to ``on_result`` in the parent (which
  writes it, so that only finished shards ever get their final name: a rerun resumes).
  SIGTERM and SIGINT stop the pool *and its children*: each worker leads its own process group
  (so subprocesses such as ``sumo`` go down with it) and, on Linux, dies with its parent even
  after a ``kill -9`` of the parent (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from fimp.data.errors import OutputLockedError, PrepareError

__all__ = [
    "LOCK_FILE",
    "Interrupted",
    "OutputLock",
    "check_writable",
    "run_shards",
    "sigterm_as_interrupt",
    "die_with_parent",
    "current_command",
]

LOCK_FILE = ".fimp-lock"


def current_command() -> str:
    """This process's command line, short (for the lock record)."""
    argv = [Path(sys.argv[0]).name if sys.argv else "python", *sys.argv[1:]]
    text = " ".join(argv)
    return text if len(text) <= 200 else text[:200] + "..."


def check_writable(folder: Path, error: type[Exception] = PrepareError) -> None:
    """Create ``folder`` if needed and check that files can be created in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".fimp-write-test-", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise error(f"cannot write to output folder {folder}: {e.strerror or e}") from None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class OutputLock:
    """Exclusive write lock of one output folder (a context manager; see the module docstring)."""

    def __init__(self, folder: str | Path, command: str | None = None):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.command = command or current_command()
        self._fd: int | None = None
        #: the record of a dead holder whose lock this one took over (None if it was free)
        self.took_over: dict | None = None

    def _read(self) -> dict:
        try:
            return json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}

    def _refuse(self, holder: dict) -> None:
        since = holder.get("started")
        since_s = time.strftime(" since %Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, int | float) else ""
        raise OutputLockedError(
            f"{self.folder} is being written by another fimp process (pid {holder.get('pid', '?')}, "
            f"`{holder.get('command', '?')}`{since_s}); wait for it to finish or stop it, or use another folder"
        )

    @staticmethod
    def _lock(fd: int, holder: dict) -> bool:
        """Take the flock of ``fd``; False when another process holds it. Where the file system has
        no flock (some network mounts), a recorded holder that is alive on this host holds it."""
        try:
            import fcntl
        except ImportError:
            fcntl = None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                return False
            except OSError as e:
                if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    raise
        pid = holder.get("pid")
        return not (isinstance(pid, int) and pid != os.getpid() and holder.get("host") == socket.gethostname()
                    and _pid_alive(pid))

    def acquire(self) -> OutputLock:
        check_writable(self.folder)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as e:
            raise PrepareError(f"cannot create the lock file {self.path}: {e.strerror or e}") from None
        holder = self._read()
        if not self._lock(fd, holder):
            os.close(fd)
            self._refuse(self._read() or holder)
        if holder.get("pid") not in (None, os.getpid()):
            self.took_over = holder
        record = {"pid": os.getpid(), "command": self.command, "started": time.time(), "host": socket.gethostname()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)  # free: no holder recorded
        except OSError:
            pass
        os.close(self._fd)  # drops the flock
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# ------------------------------------------------------------------------------ worker pool


def die_with_parent() -> None:
    """Linux: deliver SIGKILL to this process when its parent dies (no orphans after kill -9)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_init() -> None:
    # own process group: Ctrl-C in the terminal reaches only the parent (which stops the pool), and
    # the parent can take a worker down together with the subprocesses it started
    try:
        os.setpgid(0, 0)
    except OSError:
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent()


def _ignore(signum, frame) -> None:
    pass


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT arrived while shards were running (the CLI reports "interrupted")."""


def _stop_workers(procs: list) -> None:
    """Take every worker down with the process group it leads (its subprocesses): SIGTERM, a
    grace period, then SIGKILL for whatever is left."""
    procs = [p for p in procs if p.pid]
    groups = [p.pid for p in procs]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for g in groups:
            for kill in (os.killpg, os.kill):  # os.kill: a worker that has not made its group yet
                try:
                    kill(g, sig)
                except (ProcessLookupError, PermissionError):
                    pass
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(_group_alive(g) or p.is_alive() for g, p in zip(groups, procs, strict=True)):
            time.sleep(0.05)
    for p in procs:
        p.join(timeout=1.0)


def _worker_main(conn, work: Callable[[Any], Any]) -> None:
    """A worker: receive ``(index, task)``, send back ``("ok", index, result)`` or
    ``("err", index, exception)``, until ``None`` or the parent goes away."""
    _worker_init()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        idx, task = msg
        try:
            out = ("ok", idx, work(task))
        except Exception as e:
            out = ("err", idx, e)
        try:
            conn.send(out)
        except Exception as e:  # an unpicklable result or exception
            conn.send(("err", idx, RuntimeError(f"{type(e).__name__}: {e}")))


def _group_alive(pgid: int) -> bool:
    """True while a live (non-zombie) process of group ``pgid`` exists."""
    if not os.path.isdir("/proc"):
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def run_shards(
    work: Callable[[Any], Any],
    tasks: Iterable[Any],
    on_result: Callable[[Any], None],
    workers: int = 1,
    done: Callable[[Any], bool] | None = None,
) -> int:
    """Run ``work`` over the tasks that are not ``done`` yet; returns how many ran.

    ``work`` must be a picklable top-level function (workers are spawned, never forked: the
    parent may hold threads or torch). ``on_result`` runs in the parent, in completion order.
    SIGTERM is turned into :class:`Interrupted` while the pool runs, so the cleanup below always
    happens; an exception from ``on_result`` or a worker also stops the pool.
    """
    todo = [t for t in tasks if done is None or not done(t)]
    if not todo:
        return 0
    main = threading.current_thread() is threading.main_thread()
    with sigterm_as_interrupt():
        _run(work, todo, on_result, workers, main)
    return len(todo)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While active (main thread only), SIGTERM raises :class:`Interrupted`, as Ctrl-C raises
    KeyboardInterrupt, so ``finally`` blocks (pool teardown, lock release) run on ``kill PID``."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum, frame):
        raise Interrupted(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _run(work: Callable[[Any], Any], todo: list, on_result: Callable[[Any], None], workers: int, main: bool) -> None:
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            on_result(work(t))
        return
    import multiprocessing as mp
    from multiprocessing.connection import wait

    # a pipe per worker and one task at a time: no lock is shared with the workers, so killing one
    # can never deadlock the parent (as it can with multiprocessing.Pool's shared queues)
    ctx = mp.get_context("spawn")
    procs, conns = [], []
    try:
        for _ in range(min(workers, len(todo))):
            parent_end, child_end = ctx.Pipe()
            p = ctx.Process(target=_worker_main, args=(child_end, work), daemon=True)
            p.start()
            child_end.close()
            procs.append(p)
            conns.append(parent_end)
        pending = iter(enumerate(todo))
        busy: dict[int, int] = {}  # worker -> task index
        for w in range(len(procs)):
            nxt = next(pending, None)
            if nxt is not None:
                conns[w].send(nxt)
                busy[w] = nxt[0]
        while busy:
            ready = wait([conns[w] for w in busy] + [procs[w].sentinel for w in busy])
            for w in list(busy):
                if conns[w] in ready:
                    try:
                        status, _, value = conns[w].recv()
                    except (EOFError, OSError):
                        status, value = "died", None
                elif procs[w].sentinel in ready and not conns[w].poll():
                    status, value = "died", None
                else:
                    continue
                if status == "died":
                    procs[w].join(timeout=1.0)
                    raise RuntimeError(f"a worker process died (exit code {procs[w].exitcode}) while running task "
                                       f"{busy[w]}")
                if status == "err":
                    raise value
                del busy[w]
                on_result(value)
                nxt = next(pending, None)
                if nxt is not None:
                    conns[w].send(nxt)
                    busy[w] = nxt[0]
        for c in conns:
            c.send(None)
        for p in procs:
            p.join(timeout=10.0)
    except BaseException:
        if main:  # a second signal must not interrupt the teardown; a Python no-op handler, not
            # SIG_IGN, which a process spawned meanwhile would inherit
            old_term = signal.signal(signal.SIGTERM, _ignore)
            old_int = signal.signal(signal.SIGINT, _ignore)
        try:
            _stop_workers(procs)
        finally:
            if main:
                signal.signal(signal.SIGTERM, old_term)
                signal.signal(signal.SIGINT, old_int)
        raise
    finally:
        for c in conns:
            c.close()
