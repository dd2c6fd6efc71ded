"""Simulated neuronal responses of AcT (section 4.4, Fig. 9), after Friston et al. (2017), "Active inference:
a process theory", Neural Computation 29(1).

The encoding (written out in ``docs/fig9.md``): at every epoch ``t`` of an episode of ``T`` epochs the agent
holds one belief about the hidden state at *each* epoch ``tau = 1..T``, carried by its own population of
``S`` units (one unit per state): ``T * S`` units in all, unit ``(tau - 1) * S + s`` for state ``s`` at epoch
``tau`` (state order: the model's). The rate of a unit is the probability its population's belief gives to
its state, so every population's rates lie in [0, 1] and sum to 1:

* ``tau < t`` (**postdictive**): the smoothed belief ``P(s_tau | o_1..o_t, u_1..u_{t-1})`` (a backward pass
  over the beliefs the agent had, :func:`smooth`); constant within an epoch.
* ``tau = t`` (**present**): the current posterior ``x_t`` (eq. 5, first line), the root of the search;
  constant within an epoch.
* ``tau > t`` (**predictive**): read from the search tree after each simulation: the mixture, over the
  nodes at depth ``tau - t``, of their beliefs, weighted by the probability of reaching each node when
  every branch is chosen with the probability of :func:`branch_probabilities` (``softmax(-gamma G)`` over
  a node's expanded children by default, the root rule of the search). Where a path ends before that depth
  (a leaf), its belief is carried on under a flat prior over actions (``x' = mean_u B(u) x``).

So the present and postdictive rows change from epoch to epoch, and the predictive rows change from
simulation to simulation as the tree grows: one raster column per simulation (:func:`record_episode`).
The search runs once per epoch with ``K = 1``, and its per-iteration hook (``on_iteration``) records the
rates after each simulation of the one search that chose the action, in time linear in the budget.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Literal, Optional, Sequence

import torch

from .efe import is_terminal, perceive, propagate
from .model import Belief, GenerativeModel
from .search import search
from .search_base import SearchConfig, SearchResult
from .tree import Tree

__all__ = ["branch_probabilities", "reach_probabilities", "predictive_belief", "smooth", "transition_matrices",
           "unit_rates", "EpisodeRaster", "record_episode", "without_absorbing"]

Rule = Literal["efe", "visits", "selection"]


def _check_single_dense(model: GenerativeModel) -> int:
    if len(model.sizes) != 1 or not model.dense[0]:
        raise ValueError("the neuronal encoding needs a model with one dense hidden-state factor, got factors "
                         f"{[f.name for f in model.factors]} (dense {list(model.dense)})")
    return model.sizes[0]


def branch_probabilities(tree: Tree, rule: Rule = "efe", gamma: float = 1.0, kappa: float = 1.0) -> torch.Tensor:
    """:meth:`Tree.branch_probabilities` (kept here, where Fig. 9 first used it)."""
    return tree.branch_probabilities(rule, gamma, kappa)


def reach_probabilities(tree: Tree, branch: torch.Tensor) -> torch.Tensor:
    """:meth:`Tree.reach_probabilities` (kept here, where Fig. 9 first used it)."""
    return tree.reach_probabilities(branch)


def transition_matrices(model: GenerativeModel) -> torch.Tensor:
    """Dense ``B[u, s', s] = P(s' | s, u)`` ``[U, S, S]`` of a one-factor model (built with ``propagate``)."""
    S = _check_single_dense(model)
    U = model.num_actions
    eye = torch.eye(S, dtype=model.dtype)
    out = torch.empty(U, S, S, dtype=model.dtype)
    for u in range(U):
        nxt = propagate(model, Belief([eye], [None]), torch.full((S,), u, dtype=torch.long)).val[0]  # [S, S']
        out[u] = nxt.T
    return out


def _flat_step(model: GenerativeModel, x: torch.Tensor) -> torch.Tensor:
    """``mean_u B(u) x`` for a dense belief ``x [S]``: a prediction under a flat prior over actions."""
    U = model.num_actions
    nxt = propagate(model, Belief([x.expand(U, -1)], [None]), torch.arange(U)).val[0]  # [U, S]
    return nxt.mean(0)


def predictive_belief(model: GenerativeModel, tree: Tree, depth: int, branch: torch.Tensor) -> torch.Tensor:
    """Belief about the state ``depth`` epochs ahead, read from the tree: ``[S]``.

    The mixture of the beliefs of the nodes at ``depth`` weighted by their reach probability; a path that
    ends at a leaf above ``depth`` (unexpanded or terminal) carries the leaf's belief on with
    ``mean_u B(u)`` (flat prior over actions). ``depth = 0`` is the root's belief.
    """
    S = _check_single_dense(model)
    if depth < 0:
        raise ValueError(f"depth must be >= 0, got {depth}")
    n = tree.num_nodes
    reach = reach_probabilities(tree, branch)
    bel = tree.belief_val[0][:n]                                                # [n, S]
    d = tree.depth[:n]
    out = torch.zeros(S, dtype=torch.float64)
    at = (d == depth).nonzero().flatten()
    out += (reach[at].unsqueeze(1) * bel[at].to(torch.float64)).sum(0)
    leaves = ((d < depth) & (tree.n_children[:n] == 0)).nonzero().flatten()
    for v in leaves.tolist():
        x = bel[v]
        for _ in range(depth - int(d[v])):
            x = _flat_step(model, x)
        out += float(reach[v]) * x.to(torch.float64)
    return out


def smooth(model: GenerativeModel, filtered: Sequence[torch.Tensor], actions: Sequence[int]) -> list[torch.Tensor]:
    """Smoothed beliefs ``P(s_tau | o_1..o_t)`` from the filtered beliefs ``x_1..x_t`` (each ``[S]``).

    ``actions[tau]`` is the action taken between epochs ``tau`` and ``tau + 1`` (``len(filtered) - 1`` of
    them). Backward (Rauch-Tung-Striebel) pass: ``q_t = x_t`` and
    ``q_tau(s) = x_tau(s) * sum_s' B(s' | s, u_tau) q_{tau+1}(s') / (B(u_tau) x_tau)(s')``.
    """
    if len(actions) != len(filtered) - 1:
        raise ValueError(f"smooth: {len(filtered)} beliefs need {len(filtered) - 1} actions, got {len(actions)}")
    B = transition_matrices(model).to(torch.float64)
    q = [None] * len(filtered)
    q[-1] = filtered[-1].to(torch.float64)
    for tau in range(len(filtered) - 2, -1, -1):
        x = filtered[tau].to(torch.float64)
        Bu = B[int(actions[tau])]                                          # [S', S]
        pred = Bu @ x
        ratio = torch.where(pred > 0, q[tau + 1] / pred.clamp_min(1e-300), torch.zeros_like(pred))
        s = x * (Bu.T @ ratio)
        q[tau] = s / s.sum() if s.sum() > 0 else x
    return q


def unit_rates(model: GenerativeModel, tree: Optional[Tree], t: int, filtered: Sequence[torch.Tensor],
               actions: Sequence[int], epochs: int, branch: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Rates of the ``epochs * S`` units at epoch ``t`` (0-based) given the tree, ``[epochs * S]``.

    ``filtered``: the agent's posteriors ``x_0..x_t`` (``t + 1`` of them); ``actions``: the ``t`` actions
    taken between them; ``tree``/``branch``: the current search tree and its branch probabilities (needed
    only when ``t < epochs - 1``). See the module docstring for the encoding.
    """
    S = _check_single_dense(model)
    if not 0 <= t < epochs:
        raise ValueError(f"epoch t={t} outside [0, {epochs})")
    if len(filtered) != t + 1:
        raise ValueError(f"unit_rates at epoch {t} needs {t + 1} beliefs, got {len(filtered)}")
    past = smooth(model, filtered, actions)                                # postdictive + present
    rows = [past[tau] for tau in range(t + 1)]
    for tau in range(t + 1, epochs):                                       # predictive
        if tree is None or branch is None:
            raise ValueError("unit_rates: predictive rows need the tree and its branch probabilities")
        rows.append(predictive_belief(model, tree, tau - t, branch))
    return torch.cat(rows).reshape(epochs * S)


def without_absorbing(model: GenerativeModel) -> GenerativeModel:
    """A shallow copy of ``model`` with no absorbing states (so a search can start on one, e.g. in an arm)."""
    m = copy.copy(model)
    m.absorbing = [None] * len(model.sizes)
    return m


@dataclass
class EpisodeRaster:
    """What :func:`record_episode` returns (``E`` epochs, ``S`` states, ``n`` simulations per epoch).

    beliefs: ``[E, S]`` the present belief at each epoch (panel 1); true_states: ``[E]``;
    actions: action index chosen at each epoch; observations: outcome lists received at each epoch;
    results: the :class:`SearchResult` of each epoch (the tree after all its simulations);
    raster: ``[E * S, E * n]`` unit rates, one column per simulation, epochs side by side (panel 3);
    epoch_of_column: ``[E * n]``; rewards / done: the environment's reward and end flag after each action
    taken in it (the last epoch's action is planned but not taken; after ``done`` the actions are planned
    in an absorbing state and move nothing).
    """

    beliefs: torch.Tensor
    true_states: list[int]
    actions: list[int]
    observations: list[list]
    results: list[SearchResult]
    raster: torch.Tensor
    epoch_of_column: torch.Tensor
    rewards: list[float] = field(default_factory=list)
    done: list[bool] = field(default_factory=list)


def record_episode(env, model: GenerativeModel, config: SearchConfig, *, seed: int, epochs: int = 3,
                   true_state=None, rule: Optional[Rule] = None, final_model: Optional[GenerativeModel] = None
                   ) -> EpisodeRaster:
    """Run ``epochs`` decisions of AcT in ``env`` and record the unit rates after every simulation.

    ``config.batch`` must be 1 (Algorithm 1; one column per simulation) and ``config.simulations`` set.
    ``true_state()`` returns the environment's hidden state index (for panel 1). When the belief reaches
    absorbing states before the last epoch, the remaining epochs plan with ``final_model`` (default:
    :func:`without_absorbing` of the model), so that each epoch has a tree, as in Fig. 9. ``rule``: branch
    probabilities (default: ``config.root_action``).
    """
    S = _check_single_dense(model)
    if config.batch != 1 or config.simulations is None:
        raise ValueError("record_episode needs batch=1 and a simulation budget (one raster column per simulation)")
    rule = rule or config.root_action
    gen = torch.Generator().manual_seed(int(seed))
    obs = env.reset(int(seed))
    belief = perceive(model, model.initial_belief(), None, obs)
    filtered, actions, observations, results, states, rewards, dones = [], [], [obs], [], [], [], []
    cols, col_epoch = [], []
    for t in range(epochs):
        filtered.append(belief.dense(model.sizes)[0][0].to(torch.float64))
        if true_state is not None:
            states.append(int(true_state()))
        m = model
        if bool(is_terminal(model, belief)[0]):
            m = final_model if final_model is not None else without_absorbing(model)
        def record(tree: Tree, t: int = t) -> None:  # after each simulation (K = 1: one per iteration)
            br = branch_probabilities(tree, rule, config.gamma, config.kappa) if t < epochs - 1 else None
            cols.append(unit_rates(model, tree, t, filtered, actions, epochs, br))
            col_epoch.append(t)

        res = search(m, belief, config=config, generator=gen, on_iteration=record)
        results.append(res)
        actions.append(res.action)
        if t == epochs - 1:
            break
        step = env.step(res.action)
        rewards.append(float(step.reward))
        dones.append(bool(step.done) or (bool(dones[-1]) if dones else False))
        observations.append(step.observation)
        belief = perceive(model, belief, res.action, step.observation)
    raster = torch.stack(cols, 1)                                          # [E * S, E * n]
    return EpisodeRaster(beliefs=torch.stack(filtered), true_states=states, actions=actions,
                         observations=observations, results=results, raster=raster,
                         epoch_of_column=torch.tensor(col_epoch), rewards=rewards, done=dones)
