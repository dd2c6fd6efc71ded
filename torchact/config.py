"""Run configuration: ``--config run.toml`` files and the resolved config recorded next to the results.

A config file is a flat TOML table whose keys are the runner's flags (``sims = 200``, ``root-action =
"visits"``, ``reward_prob = 0.8``; dashes or underscores; ``problem = "tmaze"`` for the positional). Every
value is checked with the flag's own parser, so a config file accepts exactly what the command line does,
and flags given on the command line override it. One level of tables is allowed for grouping
(``[search]`` / ``[episodes]``); the table names are ignored.

The *resolved* config (every parameter of a run after the command line, the config file, the problem's
defaults and the library's defaults are merged, plus the library and torch versions) is written as a
sidecar JSON ``FILE.jsonl.config.json`` next to ``--out FILE.jsonl``, so the JSONL itself holds episode
records only. ``--resume`` reads the sidecar back and refuses to continue a run with other settings.
"""
from __future__ import annotations

import argparse
import difflib
import json
import os
import platform
import sys
import time
from typing import Any, Optional

__all__ = ["ConfigError", "load_config_file", "config_defaults", "sidecar_path", "write_sidecar",
           "read_sidecar", "resume_mismatch", "RESUME_KEYS", "search_memory", "check_search_budget",
           "SEARCH_MEMORY_BUDGET", "MAX_CONFIG_BYTES"]

#: flags that cannot be set from a config file
_NOT_IN_FILE = {"help", "config"}
#: resolved-config entries that must agree for ``--resume`` to continue a file (same seeds, same results)
RESUME_KEYS = ("problem", "problem_options", "planner", "evaluator", "search", "seed", "max_steps")


#: a config file larger than this is not a config file (read no further)
MAX_CONFIG_BYTES = 1 << 20


class ConfigError(ValueError):
    """A config file that cannot be used: unreadable, unknown keys or bad values (the message says which)."""


def load_config_file(path: str) -> dict[str, Any]:
    """Read a TOML config file into a flat ``{key: value}`` dict (one level of tables is flattened)."""
    import tomllib

    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file {path!r} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {path!r} is a directory") from None
    except OSError as e:
        raise ConfigError(f"config file {path!r} cannot be read ({e.strerror or e})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path!r} is larger than {MAX_CONFIG_BYTES} bytes: not a config file")
    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path!r} is not UTF-8 text (byte {e.start}): is it a binary file?") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path!r} is not valid TOML: {e}") from None
    flat: dict[str, Any] = {}
    for k, v in raw.items():
        items = v.items() if isinstance(v, dict) else [(k, v)]
        for kk, vv in items:
            if isinstance(vv, dict):
                raise ConfigError(f"{path}: table [{k}.{kk}] is nested too deeply (one level of tables at most)")
            if kk in flat:
                raise ConfigError(f"{path}: key {kk!r} is given twice")
            flat[kk] = vv
    return flat


def _flag_actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Config key (flag name with underscores) -> the parser action that owns it."""
    out: dict[str, argparse.Action] = {}
    for a in parser._actions:
        if a.dest in _NOT_IN_FILE:
            continue
        if not a.option_strings:  # a positional: its dest is the key
            out[a.dest] = a
            continue
        for s in a.option_strings:
            if s.startswith("--") and not (isinstance(a, argparse.BooleanOptionalAction) and s.startswith("--no-")):
                out[s[2:].replace("-", "_")] = a
    return out


def config_defaults(parser: argparse.ArgumentParser, cfg: dict[str, Any], source: str) -> dict[str, Any]:
    """Check ``cfg`` against ``parser`` and return ``{dest: value}`` to pass to ``parser.set_defaults``.

    Raises :class:`ConfigError` naming the file, the key and the fault (unknown keys get suggestions).
    """
    actions = _flag_actions(parser)
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        k = key.replace("-", "_")
        if k not in actions:
            close = difflib.get_close_matches(k, list(actions), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint}; known keys: {', '.join(sorted(actions))}")
        a = actions[k]
        if a.nargs == 0:  # a switch: store_true / BooleanOptionalAction
            if not isinstance(value, bool):
                raise ConfigError(f"{source}: {key} = {value!r}: must be true or false")
            out[a.dest] = value
            continue
        if isinstance(value, (list, dict)):
            raise ConfigError(f"{source}: {key} = {value!r}: must be a single value")
        if isinstance(value, bool) and a.type is not None:
            raise ConfigError(f"{source}: {key} = {value!r}: must not be a boolean")
        v = value
        if a.type is not None:
            try:
                v = a.type(str(value))
            except (argparse.ArgumentTypeError, ValueError, TypeError) as e:
                raise ConfigError(f"{source}: {key} = {value!r}: {e}") from None
        elif not isinstance(value, str):
            v = str(value)
        if a.choices is not None and v not in a.choices:
            raise ConfigError(f"{source}: {key} = {value!r}: must be one of {', '.join(map(str, a.choices))}")
        out[a.dest] = v
    return out


def sidecar_path(out: str) -> str:
    """Where the resolved config of ``--out FILE`` lives: ``FILE.config.json``."""
    return out + ".config.json"


def environment_info() -> dict[str, Any]:
    """Versions and host facts recorded with every run."""
    import torch

    from . import __version__

    return {"torchact_version": __version__, "torch_version": torch.__version__,
            "python": platform.python_version(), "host": platform.node(), "platform": sys.platform}


def write_sidecar(path: str, resolved: dict[str, Any]) -> None:
    """Write the resolved config atomically (a crash never leaves half a file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(resolved, f, indent=2, sort_keys=True, default=str)
        f.write("\n")
    os.replace(tmp, path)


def read_sidecar(path: str) -> Optional[dict[str, Any]]:
    """The resolved config at ``path`` (None if there is none); :class:`ConfigError` if it is unusable."""
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES * 16 + 1)
        if len(data) > MAX_CONFIG_BYTES * 16:
            raise ConfigError(f"resolved config {path!r} is larger than {MAX_CONFIG_BYTES * 16} bytes")
        out = json.loads(data.decode("utf-8"))
    except OSError as e:
        raise ConfigError(f"resolved config {path!r} cannot be read ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"resolved config {path!r} is not valid JSON: {e}") from None
    if not isinstance(out, dict):
        raise ConfigError(f"resolved config {path!r} holds a JSON {type(out).__name__}, not an object")
    return out


def _canon(x: Any) -> Any:
    return json.loads(json.dumps(x, sort_keys=True, default=str))


#: search settings added after results files were first written, with the value that reproduces what a
#: file without them ran (the paper search, exactly): a missing key equal to this is not a difference
ADDED_SEARCH_KEYS = {"search": "paper", "outcome_threshold": 1e-3, "value": "min", "leaf": "horizon", "widen": 0.0}


def resume_mismatch(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The :data:`RESUME_KEYS` on which two resolved configs differ, as ``key: old -> new`` lines.

    A search setting that the old file predates (:data:`ADDED_SEARCH_KEYS`) counts as its old behaviour."""
    diffs = []
    for k in RESUME_KEYS:
        a, b = _canon(old.get(k)), _canon(new.get(k))
        if isinstance(a, dict) and isinstance(b, dict):
            if k == "search":
                a = {**{kk: v for kk, v in ADDED_SEARCH_KEYS.items() if kk in b}, **a}
            for kk in sorted(set(a) | set(b)):
                if a.get(kk) != b.get(kk):
                    diffs.append(f"{k}.{kk}: {a.get(kk)!r} -> {b.get(kk)!r}")
        elif a != b:
            diffs.append(f"{k}: {a!r} -> {b!r}")
    return diffs


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# ---------------------------------------------------------------------------------------------------
# memory budget of one search (checked before anything is allocated)
# ---------------------------------------------------------------------------------------------------
def _budget_from_env(default: int) -> int:
    raw = os.environ.get("TORCHACT_SEARCH_MEMORY", "").strip()
    if not raw:
        return default
    mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(raw[-1].upper(), 1)
    try:
        v = float(raw[:-1] if mult > 1 else raw) * mult
    except ValueError:
        raise ConfigError(f"TORCHACT_SEARCH_MEMORY={raw!r}: expected bytes, e.g. 8G or 500M") from None
    if not v > 0 or v != v or v == float("inf"):
        raise ConfigError(f"TORCHACT_SEARCH_MEMORY={raw!r}: must be a positive size")
    return int(v)


#: Default memory budget of one search (tree + per-iteration buffers); ``TORCHACT_SEARCH_MEMORY=8G`` raises it.
SEARCH_MEMORY_BUDGET = 2 * 2**30


def search_memory(model: Any, config: Any) -> dict[str, int]:
    """An estimate, in bytes, of what one AcT search allocates before it can grow (torchact.search):

    ``noise``: the per-iteration Gumbel draws ``[d_max + 2, K, U]`` float64 at their peak, three arrays of
    that size (the uniform draw and the temporaries of ``-log(-log u)``; measured on the T-maze at
    delta = 0.999999: +1.49 GB of peak memory for a 0.47 GB array, 3.2x); ``tree``: the preallocated
    tree, ``(simulations or 4096) + 1 + K U`` nodes, each with 9 int64/float64 fields, a bool, the
    ``[U]`` children and prior rows and its belief (``S_f`` numbers per dense factor, a pair per sparse one).
    Also returns the sizes it used (``depth``, ``batch``, ``nodes``).
    """
    U = int(model.num_actions)
    K = int(config.batch)
    depth = int(config.max_depth)
    nodes = int(config.simulations if config.simulations is not None else 4096) + 1 + K * U
    item = torch_itemsize(model.dtype)
    belief = sum(int(S) * item if dense else 16 for S, dense in zip(model.sizes, model.dense))
    per_node = 9 * 8 + 1 + 16 * U + belief
    array = (depth + 2) * K * U * 8
    return {"noise": 3 * array, "noise_array": array, "tree": nodes * per_node, "depth": depth, "batch": K,
            "nodes": nodes, "per_node": per_node}


def torch_itemsize(dtype: Any) -> int:
    import torch

    return torch.empty((), dtype=dtype).element_size()


def check_search_budget(model: Any, config: Any, budget: Optional[int] = None) -> dict[str, int]:
    """Raise ``ValueError`` naming the sizes when :func:`search_memory` exceeds ``budget`` bytes
    (default :data:`SEARCH_MEMORY_BUDGET`, or ``TORCHACT_SEARCH_MEMORY``); returns the estimate.

    The depth ``d_max = ceil(ln eps / ln delta)`` grows without bound as delta -> 1 (delta = 0.999999999 gives
    d_max ~ 9e8), the batch K and the simulation budget scale the tree: each is checked here, before the
    search allocates, so a bad flag is an error message instead of a MemoryError minutes later.
    """
    budget = _budget_from_env(SEARCH_MEMORY_BUDGET) if budget is None else int(budget)
    try:
        est = search_memory(model, config)
    except OverflowError:  # d_max beyond an int
        raise ValueError(f"delta={config.delta}, epsilon={config.epsilon}: the depth limit ceil(ln eps / ln delta) "
                         f"is too large to represent; lower --delta or raise --epsilon") from None
    gib = lambda b: f"{b / 2**30:.3g} GiB"  # noqa: E731
    if est["noise"] > budget:
        raise ValueError(f"the search would draw {gib(est['noise_array'])} of selection noise per iteration "
                         f"([d_max + 2, K, U] float64 with depth limit d_max={est['depth']} from delta={config.delta}, "
                         f"epsilon={config.epsilon}; batch K={est['batch']}; U={model.num_actions} actions), "
                         f"{gib(est['noise'])} at its peak, more than the budget of {gib(budget)}; lower --delta, raise "
                         f"--epsilon or lower --batch (or raise the budget with TORCHACT_SEARCH_MEMORY=8G)")
    if est["tree"] + est["noise"] > budget:
        raise ValueError(f"the search tree would hold {est['nodes']} nodes of {est['per_node']} bytes "
                         f"({gib(est['tree'])}; simulations + 1 + batch K={est['batch']} x U={model.num_actions}), more "
                         f"than the budget of {gib(budget)}; lower --sims or --batch (or raise the budget with "
                         f"TORCHACT_SEARCH_MEMORY=8G)")
    return est
