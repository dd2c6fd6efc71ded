"""torchact: Active Inference Tree Search (AcT; Maisto, Gregoretti, Friston & Pezzulo) in PyTorch.

Layers (data flows one way): ``problems`` (environments and model builders) → :mod:`torchact.model`
(the generative model) → :mod:`torchact.efe` (expected free energy, perception) → :mod:`torchact.tree` /
:mod:`torchact.search` (AcT) → :mod:`torchact.agent` (perceive-plan-act) → the run layer:
:mod:`torchact.config` (:class:`RunConfig`), :mod:`torchact.flags`, :mod:`torchact.workers`,
:mod:`torchact.results`, :mod:`torchact.run` (CLI). docs/architecture.md has the map.
"""
import signal as _signal
import sys as _sys
import threading as _threading


def _interrupted_while_starting(signum, frame):
    """Ctrl-C while ``python -m torchact.*`` is still importing torch (2-5 s): one line and exit 130, not a
    traceback from inside torch (issue 24); nothing is open or written yet. Installed only for ``-m`` runs whose SIGINT is Python's default."""
    import os
    _sys.stderr.write("interrupted while starting: nothing was run\n")
    _sys.stderr.flush()
    os._exit(130)  # not SystemExit: code inside torch/numpy's imports swallows it and goes on half-imported


_STARTING = (_sys.argv[:1] == ["-m"] and _threading.current_thread() is _threading.main_thread()
             and _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler)
if _STARTING:
    _signal.signal(_signal.SIGINT, _interrupted_while_starting)

from .agent import EpisodeRecord, run_episode  # noqa: E402  (the handler above first)
from .config import RunConfig, SearchOptions
from .efe import efe as expected_free_energy  # the function; ``torchact.efe`` stays the module
from .efe import efe_terms, is_terminal, perceive, propagate
from .evaluators import ExactEFE, make_evaluator, register_evaluator
from .model import Belief, Factor, GenerativeModel, Modality, ModelError, Transition
from .pymdp_io import from_pymdp, to_pymdp
from .search import ActPlanner, SearchConfig, SearchResult, max_depth, search
from .tree import Tree
from .types import Environment, Evaluator, HeuristicPrior, Planner, StepResult

from .version import __version__

__all__ = [
    "ActPlanner", "Belief", "Environment", "EpisodeRecord", "Evaluator", "ExactEFE", "Factor", "GenerativeModel",
    "HeuristicPrior", "Modality", "ModelError", "Planner", "RunConfig", "SearchConfig", "SearchOptions",
    "SearchResult", "StepResult", "Transition", "Tree", "efe_terms", "expected_free_energy", "from_pymdp", "to_pymdp", "is_terminal",
    "make_evaluator", "max_depth", "perceive", "propagate", "register_evaluator", "run_episode", "search",
    "__version__",
]

if _STARTING and _signal.getsignal(_signal.SIGINT) is _interrupted_while_starting:
    _signal.signal(_signal.SIGINT, _signal.default_int_handler)  # the CLI's own Ctrl-C handling from here on
