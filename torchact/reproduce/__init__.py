"""Reproductions of the paper's experiments: ``python -m torchact.reproduce NAME [options]``.

Each experiment is a module ``torchact/reproduce/NAME.py`` defining ``main(argv) -> int`` (with its own
``--help``) and a one-line module docstring; it writes JSON and PNG under ``docs/results/`` by default.

Those default outputs are tracked files: an experiment replaces one only when ``--out DIR`` was given or
with ``--overwrite``, and each experiment checks all its outputs before it runs (:func:`check_outputs`); a bad option is one ``error:`` line and exit status 2.
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import sys

__all__ = ["experiments", "run", "check_outputs", "open_output", "save_figure"]

#: set by :func:`run`: whether this run may replace an existing output file (``--out`` given or ``--overwrite``)
_REPLACE = {"ok": True}


def check_outputs(*paths: str) -> None:
    """Refuse, before any work, to replace an existing output (JSON, table, PNG) unless :func:`run` allows it
    (the default ``docs/results/`` files are tracked: a run of one seed must not replace a 50-seed file, and
    an hour's experiment must not be refused only when it writes). Raises ``ResultsError`` naming the file."""
    from ..results import ResultsError

    if _REPLACE["ok"]:
        return
    for path in paths:
        if os.path.exists(path):
            raise ResultsError(f"{path} exists (a tracked result); give --out DIR for new results, or --overwrite "
                               f"to replace it")


def open_output(path: str, mode: str = "w"):
    """Open an experiment's output file for writing, under :func:`check_outputs`' rule (checked again here:
    the file may have appeared while the experiment ran)."""
    from ..results import ResultsError

    check_outputs(path)
    try:
        return open(path, mode)
    except OSError as e:
        raise ResultsError(f"{path}: cannot write ({e.strerror or e})") from None


def save_figure(fig, path: str, **kw) -> None:
    """``fig.savefig(path)`` under :func:`check_outputs`' rule; a file that cannot be written is one line."""
    from ..results import ResultsError

    check_outputs(path)
    try:
        fig.savefig(path, **kw)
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
