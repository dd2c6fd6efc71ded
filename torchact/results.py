"""Results files: one JSONL record per episode plus the resolved-config sidecar, shared by
:mod:`torchact.run` and :mod:`torchact.sweep` (one sink, so both refuse and repair the same things).

Rules (docs/running.md, "Results files"):

- ``--out FILE`` onto an existing non-empty file refuses unless ``--resume`` (continue it) or
  ``--overwrite`` (replace it and its sidecar); ``FILE`` must be a regular file (not a directory or a
  device such as ``/dev/full``); a missing parent directory is created.
- Resuming reads every line back and refuses, naming the line: a line that is not a JSON object with an
  integer ``episode``, a record of another problem or seed, and an episode given twice. The one thing it
  repairs is a *truly partial* last line: no newline after it and a prefix of what the writer writes
  (``{"problem": "NAME", ...``) -- the trace of a run killed in the middle of a write. Anything else
  (a complete junk line, binary data) is left in place and reported.
- Records are written whole (Ctrl-C is held during a write) and in episode order: :meth:`ResultsSink.put`
  keeps a record that arrives early (from a pool or Ray) until the episodes before it are written.
- One writer per file: :meth:`ResultsSink.open` takes an advisory ``fcntl.flock`` on the results file
  before it reads, cuts or writes anything, and holds it for the run; a second run on the same file (to
  resume it, replace it or start it) gets one line naming the holder's pid, and neither file nor sidecar
  is touched. (Two runs meeting on one file used to both exit 0 with a file of mixed, repeated and half
  records, issue 24.)
- Every failure is a :class:`ResultsError` (a ``ValueError``) whose message names the file and the fault;
  the runner turns it into one ``error:`` line and exit status 2.
"""
from __future__ import annotations

import fcntl
import json
import multiprocessing
import os
import signal
from contextlib import contextmanager
from typing import Any, Iterator, Optional

from .config import (ConfigError, ResultsError, check_out_path, now_iso, read_sidecar, resume_mismatch, sidecar_path,
                     write_sidecar)

__all__ = ["ResultsError", "ResultsSink", "read_records", "check_out_path", "write_record", "lock_file",
           "lock_holder", "check_output", "check_output_flags", "output_file"]


#: what the summary reads from every record (a line without them cannot be resumed)
RECORD_NUMBERS = ("steps", "return", "discounted_return", "simulations", "seconds")


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------
def _record_prefix(problem: Optional[str]) -> Optional[bytes]:
    """The bytes every record of ``problem`` starts with (``json.dumps`` of a dict whose first key is it)."""
    if problem is None:
        return None
    return ('{"problem": ' + json.dumps(problem)).encode()


def _is_partial(line: bytes, prefix: Optional[bytes]) -> bool:
    """Whether an unterminated last line is what a killed writer leaves: printable ASCII (``json.dumps``
    escapes everything else) that agrees with the start of a record of this problem."""
    if not line or any(b < 0x20 or b > 0x7e for b in line):
        return False
    if prefix is None:
        return line.startswith(b"{")
    n = min(len(line), len(prefix))
    return line[:n] == prefix[:n]


def read_records(path: str, *, repair: bool = False, problem: Optional[str] = None,
                 seed: Optional[int] = None) -> list[dict]:
    """The episode records of a JSONL results file, checked line by line.

    Raises :class:`ResultsError` naming the line for anything but a truly partial last line (see the
    module docstring), which is dropped, and with ``repair`` cut from the file. ``problem`` / ``seed``:
    every record must belong to this problem and to base seed ``seed`` (``record.seed = seed + episode``).
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ResultsError(f"{path}: cannot read the results file ({e.strerror or e})") from None
    prefix = _record_prefix(problem)
    lines = data.split(b"\n")
    records: list[dict] = []
    first_line: dict[int, int] = {}
    good_end = pos = 0
    for i, line in enumerate(lines):
        end = pos + len(line) + 1
        last = i == len(lines) - 1  # no newline after it (empty when the file ends in one)
        if last and line:
            if _is_partial(line, prefix):
                break  # a write cut short: drop it (and with repair, cut it)
            raise ResultsError(f"{path}: line {i + 1} is not a JSON episode record and has no newline, but it is "
                               f"not the start of a record either ({_show(line)}); refusing to cut it")
        if not line.strip():
            if not last:
                raise ResultsError(f"{path}: line {i + 1} is empty; a results file holds one record per line")
            pos = end
            continue
        try:
            rec = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            raise ResultsError(f"{path}: line {i + 1} is not a JSON episode record ({_show(line)})") from None
        ep = rec.get("episode") if isinstance(rec, dict) else None
        if not isinstance(ep, int) or isinstance(ep, bool) or ep < 0:
            raise ResultsError(f"{path}: line {i + 1} is not an episode record (a JSON object with an integer "
                               f"'episode' >= 0): {_show(line)}")
        missing = [k for k in RECORD_NUMBERS if not isinstance(rec.get(k), (int, float)) or isinstance(rec.get(k), bool)]
        if missing:
            raise ResultsError(f"{path}: line {i + 1} (episode {ep}) is not a complete episode record: no number "
                               f"for {', '.join(missing)}")
        if problem is not None and rec.get("problem") != problem:
            raise ResultsError(f"{path}: line {i + 1} is a record of problem {rec.get('problem')!r}, this run is "
                               f"{problem!r}")
        if seed is not None and "seed" in rec and rec["seed"] != seed + ep:
            raise ResultsError(f"{path}: line {i + 1} (episode {ep}) has seed {rec['seed']!r}, this run gives "
                               f"episode {ep} seed {seed + ep}")
        if ep in first_line:
            raise ResultsError(f"{path}: line {i + 1} repeats episode {ep} (first at line {first_line[ep]})")
        first_line[ep] = i + 1
        records.append(rec)
        good_end = min(end, len(data))
        pos = end
    if repair and good_end < len(data):
        try:
            with open(path, "r+b") as f:
                f.truncate(good_end)
        except OSError as e:
            raise ResultsError(f"{path}: cannot cut its partial last line ({e.strerror or e})") from None
    return records


def _show(line: bytes, n: int = 60) -> str:
    s = line[:n].decode("ascii", "backslashreplace")
    return repr(s) + ("..." if len(line) > n else "")


# ---------------------------------------------------------------------------------------------------
# one writer per file
# ---------------------------------------------------------------------------------------------------
def lock_holder(path: str) -> Optional[int]:
    """The pid holding an ``flock`` on ``path`` (from ``/proc/locks``, Linux), or None if it cannot be told."""
    try:
        st = os.stat(path)
        with open("/proc/locks") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    for line in lines:  # "1: FLOCK  ADVISORY  WRITE 12345 08:01:1234567 0 EOF"
        parts = line.split()
        if len(parts) >= 6 and parts[1] == "FLOCK":
            try:
                ino = int(parts[5].split(":")[-1])
            except ValueError:
                continue
            if ino == st.st_ino:
                try:
                    return int(parts[4])
                except ValueError:
                    return None
    return None


def lock_file(path: str, what: str = "--out") -> int:
    """Open ``path`` (created empty if missing, never truncated) and take an exclusive, non-blocking ``flock``
    on it; returns the descriptor, which holds the lock until it is closed (children forked after this share
    it). A file another process holds is a :class:`ResultsError` naming the holder's pid."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise ResultsError(f"{what} {path}: cannot open ({e.strerror or e})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        pid = lock_holder(path)
        who = f"process {pid}" if pid is not None else "another process"
        raise ResultsError(f"{what} {path} is being written by {who} (it holds the file's lock); wait for it to "
                           f"finish or give another file") from None
    return fd


def check_output(path: str, *, overwrite: bool = False, append: bool = False, what: str = "--out") -> None:
    """:func:`output_file`'s refusals, for a writer to make before its work (an hour's benchmark must not be
    refused only when it writes): a directory, a device, an existing non-empty file without ``overwrite``
    (or ``append``)."""
    if os.path.isdir(path):
        raise ResultsError(f"{what} {path} is a directory; give a file name")
    if os.path.exists(path) and not os.path.isfile(path):
        raise ResultsError(f"{what} {path} is not a regular file")
    if not (overwrite or append) and os.path.exists(path) and os.path.getsize(path) > 0:
        raise ResultsError(f"{what} {path} exists; give --overwrite to replace it (or another file)")


def check_output_flags(outputs: dict, *, overwrite: bool, error) -> None:
    """:func:`check_output` for each ``{flag: path}`` given (None: not given), before a writer's work;
    the first refusal goes to ``error`` (a parser's ``error``: one line, exit status 2)."""
    try:
        for flag, path in outputs.items():
            if path:
                check_output(path, overwrite=overwrite, what=flag)
    except ResultsError as e:
        error(str(e))


@contextmanager
def output_file(path: str, *, overwrite: bool = False, append: bool = False, what: str = "--out"):
    """A results file of a writer other than the run's JSONL (benchmarks, ``train``), under the sink's rules:
    an existing non-empty file is replaced only with ``overwrite`` (``append``: added to, as a log of runs),
    never a directory or a device, the parent created, and the file's ``flock`` held while it is open (a
    second writer is refused naming the holder). Yields the text file; a write that fails is a
    :class:`ResultsError` (e.g. ``/dev/full``)."""
    check_output(path, overwrite=overwrite, append=append, what=what)
    parent = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as e:
        raise ResultsError(f"{what} {path}: cannot create its folder ({e.strerror or e})") from None
    fd = lock_file(path, what)  # the lock first: then the file is cut, never before another writer lets go
    try:
        if not append:
            os.ftruncate(fd, 0)
        else:
            os.lseek(fd, 0, os.SEEK_END)
        with os.fdopen(os.dup(fd), "w") as f:
            try:
                yield f
                f.flush()
            except OSError as e:
                raise ResultsError(f"{what} {path}: cannot write ({e.strerror or e})") from None
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------------
@contextmanager
def no_sigint():
    """Hold Ctrl-C (in the main thread of the main process) for the duration; it is delivered after."""
    import threading

    can = (hasattr(signal, "pthread_sigmask") and multiprocessing.current_process().name == "MainProcess"
           and threading.current_thread() is threading.main_thread())
    if can:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if can:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def write_record(f, rec: dict) -> None:
    """One record and its newline, flushed, with Ctrl-C held so the file never ends in half a line."""
    with no_sigint():
        f.write(json.dumps(rec) + "\n")
        f.flush()


class ResultsSink:
    """The results file of one run: checks, resume, sidecar, ordered writes.

    ``episodes``: episodes of the run (``0 .. episodes - 1``); ``resolved``: the resolved config (the
    sidecar; on resume its ``created`` / ``resumed`` / ``run_name`` are carried over). After
    :meth:`open`: ``done`` (records already in the file, episode < ``episodes``), :meth:`todo` (a lazy
    iterator of the episodes to run, in order) and :attr:`remaining` (their number). With ``path=None``
    nothing is written, but the episode bookkeeping is the same (a run without ``--out``).
    """

    def __init__(self, path: Optional[str], resolved: dict, *, episodes: int, resume: bool = False, overwrite: bool = False,
                 problem: Optional[str] = None, seed: Optional[int] = None, logdir: Any = None):
        self.path, self.resolved, self.episodes = path, resolved, int(episodes)
        self.resume, self.overwrite, self.problem, self.seed, self.logdir = resume, overwrite, problem, seed, logdir
        self.done: list[dict] = []
        self._have: set[int] = set()
        self._next = 0          # the next episode to write
        self._pending: dict[int, dict] = {}
        self._file = None
        self._lock: Optional[int] = None

    # -- opening ----------------------------------------------------------------------------------
    def open(self) -> "ResultsSink":
        if self.path is None:
            return self
        check_out_path(self.path, resume=self.resume, overwrite=self.overwrite)
        side = sidecar_path(self.path)
        parent = os.path.dirname(self.path)
        if parent:
            try:
                os.makedirs(parent, exist_ok=True)
            except OSError as e:
                raise ResultsError(f"--out {self.path}: cannot write ({e.strerror or e}: cannot create {parent})") from None
        self._lock = lock_file(self.path)  # before anything is read, cut or written: one writer per file
        try:
            self._open_locked(side)
        except BaseException:
            self.close()
            raise
        return self

    def _open_locked(self, side: str) -> None:
        if self.resume and os.path.exists(self.path) and os.path.getsize(self.path) > 0:
            try:
                old = read_sidecar(side)
            except ConfigError as e:
                raise ResultsError(f"--resume: {e}") from None
            if old is None:
                raise ResultsError(f"--resume: {self.path} has no resolved config {side}; cannot check it is the "
                                   f"same run")
            diffs = resume_mismatch(old, self.resolved)
            if diffs:
                raise ResultsError(f"--resume: {self.path} was written with other settings:\n  " + "\n  ".join(diffs))
            recs = read_records(self.path, repair=True, problem=self.problem, seed=self.seed)
            self.done = [r for r in recs if r["episode"] < self.episodes]
            self.resolved["created"] = old.get("created", self.resolved.get("created"))
            self.resolved["resumed"] = list(old.get("resumed", [])) + [now_iso()]
            if old.get("run_name") and old.get("logdir") == self.logdir:
                self.resolved["run_name"] = old["run_name"]
        self._have = {r["episode"] for r in self.done}
        self._advance()
        try:
            self.write_sidecar()
            self._file = open(self.path, "a" if self.resume else "w")
        except OSError as e:
            raise ResultsError(f"--out {self.path}: cannot write ({e.strerror or e})") from None

    def write_sidecar(self) -> None:
        """(Re)write the resolved config (e.g. once the TensorBoard run name is known)."""
        if self.path is None:
            return
        try:
            write_sidecar(sidecar_path(self.path), self.resolved)
        except OSError as e:
            raise ResultsError(f"--out {self.path}: cannot write its sidecar {sidecar_path(self.path)} "
                               f"({e.strerror or e})") from None

    # -- episodes ---------------------------------------------------------------------------------
    @property
    def remaining(self) -> int:
        return self.episodes - len(self._have)

    def todo(self) -> Iterator[int]:
        """The episodes still to run, in order, generated lazily (``--episodes 10**9`` builds no list)."""
        return (ep for ep in range(self.episodes) if ep not in self._have)

    def _advance(self) -> None:
        while self._next in self._have:
            self._next += 1

    # -- writing ----------------------------------------------------------------------------------
    def put(self, rec: dict) -> list[dict]:
        """Hand over a finished episode; returns the records written now (in episode order)."""
        ep = rec["episode"]
        if ep in self._have or ep in self._pending or not 0 <= ep < self.episodes:
            raise ResultsError(f"{self.path}: episode {ep} was delivered twice or is not part of this run")
        self._pending[ep] = rec
        out = []
        while self._next in self._pending:
            with no_sigint():  # the line and the bookkeeping together: done is what the file holds
                r = self._pending.pop(self._next)
                try:
                    if self._file is not None:
                        write_record(self._file, r)
                except OSError as e:
                    raise ResultsError(f"--out {self.path}: cannot write episode {r['episode']} "
                                       f"({e.strerror or e}); the episodes before it are in the file") from None
                self.done.append(r)
                self._have.add(self._next)
                self._advance()
                out.append(r)
        return out

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass  # the failed write was already reported
            self._file = None
        if self._lock is not None:
            os.close(self._lock)  # releases the flock
            self._lock = None
