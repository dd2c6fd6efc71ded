"""Small C99 kernels built at first use and loaded with :mod:`ctypes` (issue 23): the build machinery shared by
the compiled RockSample rollout (:mod:`problems.rocksample_kernel`) and the gated-model node kernel
(:mod:`torchact.node_kernel`).

A kernel is built with the system C compiler (``$CC``, else ``cc``; ``-O2 -ffp-contract=off``, no fast-math)
into ``$TORCHACT_CACHE`` (else ``~/.cache/torchact``, else the temp dir), keyed by a hash of the source, the
flags and the compiler, written atomically (parallel workers may build it at once), and loaded with
:mod:`ctypes`: no torch headers and no build step at install. Without a compiler :func:`load_library`
gives ``None`` and says why; the caller keeps its numpy path.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from typing import Callable, Optional

import numpy as np

__all__ = ["FLAGS", "cache_dirs", "load_library", "load_once", "pointer"]

FLAGS = ("-O2", "-shared", "-fPIC", "-ffp-contract=off", "-std=c99")


def cache_dirs() -> list[str]:
    """Where built kernels are kept, in the order tried."""
    env = os.environ.get("TORCHACT_CACHE")
    dirs = [env] if env else []
    dirs.append(os.path.join(os.path.expanduser("~"), ".cache", "torchact"))
    dirs.append(os.path.join(tempfile.gettempdir(), "torchact-cache"))
    return dirs


def _build(source: str, cc: str, path: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, src = tempfile.mkstemp(suffix=".c", dir=os.path.dirname(path))
    tmp = src[:-2] + ".so"
    try:
        with os.fdopen(fd, "w") as f:
            f.write(source)
        r = subprocess.run([cc, *FLAGS, "-o", tmp, src, "-lm"], capture_output=True, text=True, timeout=120)
        if r.returncode:
            raise OSError(f"{cc} failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
        os.replace(tmp, path)                          # atomic: a parallel build of the same key is harmless
    finally:
        for f in (src, tmp):
            if os.path.exists(f):
                os.remove(f)


def load_library(name: str, source: str, setup: Callable[[ctypes.CDLL], None]
                 ) -> tuple[Optional[ctypes.CDLL], str]:
    """``(library, "")`` for ``source`` built (or found in a cache dir) as ``NAME_KEY.so`` and loaded, ``setup(lib)``
    having declared its functions' argument types; ``(None, why)`` when no cache dir gives one (the compiler
    failed or is missing, a symbol is missing: ``why`` names each dir's error, for a one-line message)."""
    cc = os.environ.get("CC", "cc")
    key = hashlib.sha1((source + " ".join(FLAGS) + cc).encode()).hexdigest()[:16]
    errors = []
    for d in cache_dirs():
        path = os.path.join(d, f"{name}_{key}.so")
        try:
            if not os.path.exists(path):
                _build(source, cc, path)
            lib = ctypes.CDLL(path)
            setup(lib)
            return lib, ""
        except (OSError, subprocess.SubprocessError, AttributeError) as e:
            errors.append(f"{d}: {e}")
    return None, "; ".join(errors)


def load_once(state: dict, name: str, source: str, setup: Callable[[ctypes.CDLL], None], what: str
              ) -> Optional[ctypes.CDLL]:
    """:func:`load_library` once per process for a kernel module whose ``state`` (its ``globals()``) holds
    ``_TRIED``, ``_LIB`` and ``REASON`` (a test resets them to try again): the library, or ``None`` with
    ``REASON`` one line saying that ``what`` is not available and why."""
    if state["_TRIED"]:
        return state["_LIB"]
    state["_TRIED"] = True
    lib, why = load_library(name, source, setup)
    state["_LIB"], state["REASON"] = lib, ("" if lib is not None else f"{what} is not available ({why}); using numpy")
    return lib


def pointer(a: np.ndarray) -> int:
    """The address of a contiguous array's data, for a ``c_void_p`` argument."""
    return a.ctypes.data
