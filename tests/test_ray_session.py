"""A sweep's local Ray instance does not outlive its driver, and no other Ray session is touched (issue 24,
torchact/ray_session.py). The fast tests drive the watchdog with a stand-in for ``ray`` that starts processes
the way Ray does (a child holding a log file under the temp dir, a child known by the inherited token only, an
orphaned grandchild, one that ignores SIGTERM); the slow one SIGKILLs a real sweep's driver beside a second
Ray session started here. Nothing here waits a fixed time: each waits for the watchdog to exit (its own
clean-up is bounded: SIGTERM, a grace, SIGKILL), then reads the process table."""
from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = os.path.join(ROOT, "torchact", "ray_session.py")
_spec = importlib.util.spec_from_file_location("ray_session_under_test", MODULE)
rs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rs)  # stdlib only: no torch import for these tests

# a stand-in driver: start_local with a fake ``ray`` whose init starts processes as Ray's would
FAKE_DRIVER = textwrap.dedent(r"""
    import importlib.util, os, signal, subprocess, sys
    spec = importlib.util.spec_from_file_location("rs", sys.argv[1]); rs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rs)
    SLEEP = "import time; print('ready', flush=True); time.sleep(10**6)"

    def start(code, env=None, **kw):
        p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env, **kw)
        assert p.stdout.readline() == b"ready\n"
        return p.pid

    class FakeRay:
        def init(self, _temp_dir, **kw):
            clean = {k: v for k, v in os.environ.items() if k != rs.TOKEN}
            # a log file under the temp dir (named nowhere in its command line or environment); when killed,
            # one that ignores SIGTERM (the watchdog's SIGKILL after its grace)
            deaf = "signal.signal(signal.SIGTERM, signal.SIG_IGN); " if sys.argv[2] == "kill" else ""
            self.pids = [start("import os, signal; " + deaf +
                               "f = open(os.path.join(os.environ['LOGDIR'], 'agent.log'), 'w'); " + SLEEP,
                               env={**clean, "LOGDIR": _temp_dir})]
            self.pids.append(start(SLEEP))  # the token only (inherited, as the raylet's workers inherit it)
            # an orphan, as the raylet's agents become: its parent exits, it is reparented away from us
            code = ("import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', %r], start_new_session=True, "
                    "stdout=subprocess.PIPE); l = p.stdout.readline(); print(p.pid)" % SLEEP)
            out = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, check=True).stdout
            self.pids.append(int(out))
            self.kw = kw

        def shutdown(self):
            pass

    ray = FakeRay()
    s = rs.start_local(ray, num_cpus=1)
    assert rs.TOKEN not in os.environ  # set for init only
    print(s.temp_dir, s.watchdog.pid, *ray.pids, flush=True)
    if sys.argv[2] == "clean":
        s.shutdown()
        print("shut down", s.watchdog.returncode, flush=True)
    else:
        sys.stdin.read()  # until killed
""")


def _alive(pid: int, start: int) -> bool:
    return rs._start_time(pid) == start


def _wait_gone(pid: int, start: int, limit: float = 120.0) -> None:
    """Until the process ``pid`` (not our child) has exited; ``limit`` only guards against a hang (the
    watchdog's own work is bounded by two graces of GRACE_S): the result is read from the process table after."""
    deadline = time.monotonic() + limit
    while _alive(pid, start) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid, start), f"the watchdog {pid} did not finish in {limit} s"


@pytest.fixture
def bystander():
    """Another session's process: a file under its own temp dir and its own token; must survive."""
    other = tempfile.mkdtemp(prefix="torchact-other-")
    p = subprocess.Popen([sys.executable, "-c", "import os, sys, time; f = open(os.path.join(sys.argv[1], 'x.log'), "
                          "'w'); print('ready', flush=True); time.sleep(10**6)", other], stdout=subprocess.PIPE,
                         env={**os.environ, rs.TOKEN: other})
    assert p.stdout.readline() == b"ready\n"
    yield p, other
    p.kill()
    p.wait()
    shutil.rmtree(other, ignore_errors=True)


def _start_fake(mode: str):
    drv = subprocess.Popen([sys.executable, "-c", FAKE_DRIVER, MODULE, mode], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE)
    temp_dir, *pids = drv.stdout.readline().split()
    temp_dir = temp_dir.decode()
    watchdog, *pids = (int(p) for p in pids)
    return drv, temp_dir, watchdog, {p: rs._start_time(p) for p in pids}


def _kill_left(starts: dict) -> None:
    """Clean-up after a failure: SIGKILL what is still the same process (a reused pid is left alone)."""
    for p, s in starts.items():
        if s is not None and _alive(p, s):
            os.kill(p, signal.SIGKILL)


def test_the_watchdog_ends_the_instance_after_kill_9_of_the_driver_and_nothing_else(bystander):
    by, other = bystander
    by_start = rs._start_time(by.pid)
    drv, temp_dir, watchdog, starts = _start_fake("kill")
    pids = list(starts)
    try:
        wd_start = rs._start_time(watchdog)
        assert all(starts.values()) and wd_start is not None
        assert set(rs.session_processes(temp_dir, exclude={drv.pid, watchdog})) == set(pids)  # each criterion matches
        assert rs.session_processes(other) == {by.pid: by_start}
        drv.kill()  # SIGKILL: no handler, no finally, no atexit in the driver
        drv.wait()
        _wait_gone(watchdog, wd_start)
        assert [p for p in pids if _alive(p, starts[p])] == []  # the SIGTERM-ignoring one too (SIGKILL after the grace)
        assert rs.session_processes(temp_dir) == {}
        assert not os.path.exists(temp_dir)
        assert _alive(by.pid, by_start) and os.path.isdir(other)  # the other session is untouched
    finally:
        _kill_left(starts)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_a_clean_shutdown_leaves_nothing_and_waits_for_the_watchdog(bystander):
    by, other = bystander
    drv, temp_dir, watchdog, starts = _start_fake("clean")
    try:
        assert drv.stdout.readline() == b"shut down 0\n"  # shutdown() returned after the watchdog's exit, status 0
        assert drv.wait() == 0
        assert [p for p, s in starts.items() if _alive(p, s)] == []
        assert rs.session_processes(temp_dir) == {} and not os.path.exists(temp_dir)
        assert by.poll() is None and os.path.isdir(other)
    finally:
        _kill_left(starts)


def test_a_failing_init_ends_the_watchdog_and_removes_the_temp_dir():
    class Broken:
        def init(self, _temp_dir, **kw):
            self.temp_dir = _temp_dir
            raise RuntimeError("no raylet")

        def shutdown(self):
            self.shut = True

    ray = Broken()
    with pytest.raises(RuntimeError, match="no raylet"):
        rs.start_local(ray)
    assert ray.shut and not os.path.exists(ray.temp_dir) and rs.TOKEN not in os.environ


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_kill_9_of_a_ray_sweep_leaves_no_process_of_its_session_and_spares_another_session(tmp_path):
    """Two Ray start-ups (~40 s on 2 loaded cores): a second session of our own (plain ``ray.init`` under
    its own temp dir, as another user's would be), then a sweep on a local instance; the sweep's driver is
    SIGKILLed while an episode runs in a Ray worker."""
    other = tempfile.mkdtemp(prefix="t24-other-")  # short: Ray's socket paths must stay under 107 bytes
    second = subprocess.Popen([sys.executable, "-c", "import sys, ray; ray.init(num_cpus=1, include_dashboard=False, "
                               "_temp_dir=sys.argv[1]); print('ready', flush=True); sys.stdin.read(); ray.shutdown()",
                               other], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    drv = None
    try:
        assert second.stdout.readline() == b"ready\n"
        theirs = rs.session_processes(other, exclude={second.pid})
        assert len(theirs) >= 3  # the GCS, the raylet, the agents at least
        drv = subprocess.Popen([sys.executable, "-m", "torchact.sweep", "tmaze", "--grid", "kappa=1,5", "--episodes",
                                "200", "--sims", "200", "--backend", "ray", "--ray-cpus", "1", "--out-dir",
                                str(tmp_path / "s"), "--no-plot"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL)
        for line in drv.stdout:  # readiness: an episode came back from a Ray worker
            if b"discounted return" in line:
                break
        wd = [int(p) for p in os.listdir("/proc") if p.isdigit() and _cmdline(int(p))[2:5:2] == [MODULE, str(drv.pid)]]
        assert len(wd) == 1, wd
        temp_dir = _cmdline(wd[0])[5]
        ours = rs.session_processes(temp_dir, exclude={drv.pid, wd[0]})
        names = " ".join(" ".join(_cmdline(p)) for p in ours)
        assert "raylet" in names and "gcs_server" in names and "DashboardAgent" in names, names
        wd_start = rs._start_time(wd[0])
        drv.kill()
        drv.wait()
        _wait_gone(wd[0], wd_start)
        assert [p for p, s in ours.items() if _alive(p, s)] == []
        assert rs.session_processes(temp_dir) == {} and not os.path.exists(temp_dir)
        assert [p for p, s in theirs.items() if not _alive(p, s)] == []  # the other session is whole
    finally:
        if drv is not None and drv.poll() is None:
            drv.kill()
            drv.wait()
        second.stdin.close()
        second.wait()
        rs.end_processes(other)  # whatever its own shutdown left
        shutil.rmtree(other, ignore_errors=True)


def _cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0")[:-1]]
    except OSError:
        return []
