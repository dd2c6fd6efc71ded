"""Reproductions of the paper's experiments: ``python -m torchact.reproduce NAME [options]``.

Each experiment is a module ``torchact/reproduce/NAME.py`` defining ``main(argv) -> int`` (with its own
``--help``) and a one-line module docstring; it writes JSON and PNG under ``docs/results/`` by default.

Those default outputs are tracked files: an experiment replaces one only when ``--out DIR`` was given or
with ``--overwrite`` (:func:`open_output`); a bad option is one ``error:`` line and exit status 2.
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import sys

__all__ = ["experiments", "run", "open_output"]

#: set by :func:`run`: whether this run may replace an existing output file (``--out`` given or ``--overwrite``)
_REPLACE = {"ok": True}


def open_output(path: str, mode: str = "w"):
    """Open an experiment's output file for writing; an existing one only where :func:`run` allows it (the
    default ``docs/results/`` files are tracked: a run of one seed must not replace a 50-seed file)."""
    from ..results import ResultsError

    if os.path.exists(path) and not _REPLACE["ok"]:
        raise ResultsError(f"{path} exists (a tracked result); give --out DIR for new results, or --overwrite "
                           f"to replace it")
    try:
        return open(path, mode)
    except OSError as e:
        raise ResultsError(f"{path}: cannot write ({e.strerror or e})") from None


def experiments() -> dict[str, str]:
    """Experiment name -> one-line description."""
    out = {}
    for mod in pkgutil.iter_modules(__path__):
        if mod.name.startswith("_"):
            continue
        m = importlib.import_module(f"{__name__}.{mod.name}")
        out[mod.name] = ((m.__doc__ or "").strip().splitlines() or [""])[0]
    return out


def run(name: str, argv: list[str]) -> int:
    exps = experiments()
    if name not in exps:
        raise SystemExit(f"unknown experiment {name!r}; known: {', '.join(sorted(exps)) or '(none)'}")
    argv = list(argv)
    overwrite = "--overwrite" in argv
    argv = [a for a in argv if a != "--overwrite"]
    _REPLACE["ok"] = overwrite or any(a == "--out" or a.startswith("--out=") for a in argv)
    try:
        return int(importlib.import_module(f"{__name__}.{name}").main(argv) or 0)
    except (ValueError, TypeError, OSError) as e:  # a bad option or an output refused: one line, status 2
        print(f"error: {(str(e).strip().splitlines() or [type(e).__name__])[0]}", file=sys.stderr)
        return 2
