"""A local Ray instance that does not outlive its driver (issue 24), without touching anyone else's Ray.

``ray.init()`` starts the GCS, the raylet, the log monitor and the dashboard as children of the driver with
``PR_SET_PDEATHSIG`` (they die with it), but the raylet's own children, the dashboard agent and the
runtime-env agent, are reparented to init when the raylet dies and stay: measured after ``kill -9`` of a
sweep's driver (Ray 2.61), both were still alive 60 s later (docs/reliability.md). ``ray stop --force`` would
end every Ray session of the machine, other users' included.

:func:`start_local` gives the instance a temp dir of its own (``mkdtemp``; Ray puts its session, logs and
sockets under it) and starts a **watchdog**: this file run as a script (``python -I``, stdlib only, 14 MB
resident), in a session of its own (a Ctrl-C or a hang-up of the terminal does not reach it), blocked on a
pipe whose write end only the driver holds. The pipe reaches end-of-file when the driver closes it
(:meth:`LocalRay.shutdown`, after ``ray.shutdown()``) or when the driver dies, by any signal, ``SIGKILL``
included: no polling while the run lives. The watchdog then ends **the processes of this instance only**:
those whose command line names the temp dir, that hold a file or their working directory under it, or whose
environment carries this instance's token (``TORCHACT_RAY_SESSION=<temp dir>``, set while ``ray.init`` starts
the GCS and the raylet, so inherited by everything they start). ``SIGTERM`` first, then ``SIGKILL`` after a
bounded grace; each pid is checked against its start time before it is signalled (a pid reused in between is
left alone). Then it removes the temp dir. A Ray session with another temp dir is never matched.

Where there is no ``/proc`` (macOS), :func:`start_local` is a plain ``ray.init`` (Ray's own fate-sharing).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import Any, Iterable, Optional

__all__ = ["TOKEN", "LocalRay", "start_local", "session_processes", "end_processes"]

#: environment variable naming the temp dir of the instance a process belongs to
TOKEN = "TORCHACT_RAY_SESSION"
#: seconds the watchdog waits after SIGTERM (then after SIGKILL) for the processes to go
GRACE_S = 5.0


def _start_time(pid: int) -> Optional[int]:
    """Field 22 of ``/proc/PID/stat`` (start time in clock ticks), None when the process is gone or a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rfind(b")") + 2:].split()
    return None if fields[0] in (b"Z", b"X") else int(fields[19])


def _belongs(pid: int, temp_dir: str) -> bool:
    """Whether process ``pid`` is part of the instance under ``temp_dir`` (see the module docstring)."""
    d = os.fsencode(temp_dir)
    under = lambda p: p == d or p.startswith(d + b"/")  # noqa: E731
    base = f"/proc/{pid}"
    try:
        with open(base + "/cmdline", "rb") as f:
            cmd = f.read()
            if d + b"/" in cmd or d + b"\0" in cmd:  # the dir itself or a path under it, not a longer name
                return True
        with open(base + "/environ", "rb") as f:
            if os.fsencode(TOKEN) + b"=" + d in f.read().split(b"\0"):
                return True
        if under(os.readlink(os.fsencode(base + "/cwd"))):
            return True
        for fd in os.listdir(base + "/fd"):
            try:
                if under(os.readlink(os.fsencode(f"{base}/fd/{fd}"))):
                    return True
            except OSError:  # closed meanwhile
                continue
    except OSError:  # gone, or not ours to read
        return False
    return False


def session_processes(temp_dir: str, exclude: Iterable[int] = ()) -> dict[int, int]:
    """``{pid: start time}`` of this user's live processes that belong to the instance under ``temp_dir``."""
    skip = set(exclude) | {os.getpid()}
    uid = os.getuid()
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) in skip:
            continue
        pid = int(name)
        try:
            if os.stat(f"/proc/{pid}").st_uid != uid:
                continue
        except OSError:
            continue
        start = _start_time(pid)
        if start is not None and _belongs(pid, temp_dir):
            out[pid] = start
    return out


def end_processes(temp_dir: str, exclude: Iterable[int] = (), grace: float = GRACE_S, rounds: int = 3) -> list[int]:
    """End every process of the instance under ``temp_dir``: SIGTERM, then SIGKILL for what is left after
    ``grace`` seconds; rescanned each round (a process started meanwhile is caught). Returns the pids still
    alive at the end (empty when all went)."""
    exclude = set(exclude)
    left: dict[int, int] = {}
    for i in range(rounds + 1):
        left = session_processes(temp_dir, exclude)
        if not left or i == rounds:
            break
        sig = signal.SIGTERM if i == 0 else signal.SIGKILL
        for pid, start in left.items():
            if _start_time(pid) == start:  # still the same process
                try:
                    os.kill(pid, sig)
                except OSError:
                    pass
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(_start_time(p) == s for p, s in left.items()):
            time.sleep(0.05)
    return sorted(left)


class LocalRay:
    """A started local instance: ``ray`` (the module) and :meth:`shutdown`, which also ends the watchdog
    (and waits for its clean-up, so that nothing of the instance is left when it returns). Without a
    watchdog (a joined cluster, or no ``/proc``) :meth:`shutdown` is ``ray.shutdown()`` only."""

    def __init__(self, ray: Any, temp_dir: Optional[str] = None, watchdog: Optional[subprocess.Popen] = None,
                 write_fd: Optional[int] = None):
        self.ray, self.temp_dir, self.watchdog, self._write_fd = ray, temp_dir, watchdog, write_fd

    def shutdown(self, timeout: float = 4 * GRACE_S) -> None:
        try:
            self.ray.shutdown()
        finally:
            if self._write_fd is not None:
                os.close(self._write_fd)  # end-of-file: the watchdog ends what is left and removes the temp dir
                self._write_fd = None
                try:
                    self.watchdog.wait(timeout)
                except subprocess.TimeoutExpired:  # it goes on by itself; the driver need not wait longer
                    pass


def start_local(ray: Any, **init_kwargs: Any) -> LocalRay:
    """``ray.init(**init_kwargs)`` for a local instance under its own temp dir, with the watchdog started
    first (so a driver killed while Ray starts leaves nothing either)."""
    if not os.path.isdir("/proc/self/fd"):
        ray.init(**init_kwargs)
        return LocalRay(ray)
    temp_dir = tempfile.mkdtemp(prefix="torchact-ray-", dir=os.environ.get("RAY_TMPDIR"))  # where Ray would put it
    read_fd, write_fd = os.pipe()  # both close-on-exec: no other child of the driver holds the write end
    try:
        watchdog = subprocess.Popen([sys.executable, "-I", os.path.abspath(__file__), str(read_fd), str(os.getpid()),
                                     temp_dir], pass_fds=(read_fd,), stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL, start_new_session=True)
    except BaseException:
        os.close(write_fd)
        shutil.rmtree(temp_dir, ignore_errors=True)
        raise
    finally:
        os.close(read_fd)
    session = LocalRay(ray, temp_dir, watchdog, write_fd)
    old = os.environ.get(TOKEN)
    os.environ[TOKEN] = temp_dir  # inherited by the GCS and the raylet, so by the workers and agents they start
    try:
        ray.init(_temp_dir=temp_dir, **init_kwargs)
    except BaseException:
        session.shutdown()
        raise
    finally:
        if old is None:
            os.environ.pop(TOKEN, None)
        else:
            os.environ[TOKEN] = old
    return session


def _watch(read_fd: int, driver: int, temp_dir: str) -> int:
    """The watchdog: wait for end-of-file on ``read_fd``, then end the instance and remove its temp dir."""
    for s in (signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    while os.read(read_fd, 1):  # the driver never writes: only end-of-file returns b""
        pass
    left = end_processes(temp_dir, exclude={driver})
    shutil.rmtree(temp_dir, ignore_errors=True)
    if left:
        print(f"torchact ray watchdog: processes of {temp_dir} still alive: {left}", file=sys.stderr)
    return 1 if left else 0


if __name__ == "__main__":  # python -I ray_session.py READ_FD DRIVER_PID TEMP_DIR (started by start_local)
    sys.exit(_watch(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]))
