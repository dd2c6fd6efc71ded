"""Any POMDP in Cassandra's ``.pomdp`` format (pomdp-solve's file spec; see docs/pomdp.md).

States, actions and observations are the file's; the environment samples ``s ~ start``,
``s' ~ T(.|s,a)``, ``o ~ O(.|s',a)`` and pays ``R(s,a,s',o)`` (costs negated) with a numpy Generator
seeded in ``reset(seed)``. The format has no terminal states, so episodes end after ``max_steps``
(default 20; ``--max-steps``). The agent's model (:func:`torchact.pomdp_file.build_model`): B from T,
an action-dependent observation modality from O, and a pre-action ``reward`` modality whose outcomes are
the file's distinct reward values with utilities ``C = reward_scale * value``. The search discount
``delta`` defaults to the file's discount when it lies in (0, 1) (else the library's default).

Default file: ``examples/tiger.pomdp`` (Kaelbling, Littman & Cassandra 1998).
"""
from __future__ import annotations

import os
from typing import Optional

from torchact.pomdp_file import PomdpEnv, build_model, load_pomdp

from . import Option, Problem, register

#: The bundled Tiger file, used when no ``--file`` is given.
DEFAULT_FILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "tiger.pomdp")
#: Episode length cap (the format has no terminal states).
MAX_STEPS = 20


@register("pomdp", options=(
    Option("file", str, None, "a .pomdp file (Cassandra's format); default examples/tiger.pomdp"),
    Option("reward_scale", float, 1.0, "C = reward_scale * reward over the reward modality's outcomes"),
))
def make_pomdp(file: Optional[str] = None, reward_scale: float = 1.0) -> Problem:
    """Any POMDP from a Cassandra .pomdp file (--file FILE, or --pomdp FILE as a shorthand)."""
    path = file or DEFAULT_FILE
    spec = load_pomdp(path)
    model = build_model(spec, reward_scale=reward_scale)
    defaults = {"simulations": 100, "search": "sophisticated"}  # Tiger: 2.72 vs -47.27 (benchmarks/tiger.py)
    if 0 < spec.discount < 1:
        defaults["delta"] = spec.discount
    return Problem(name="pomdp", env=PomdpEnv(spec, info={"file": path, "reward_scale": reward_scale}), model=model, defaults=defaults, max_steps=MAX_STEPS,
                   params={"file": path, "discount": spec.discount})
