"""Training data for amortised evaluators: nodes of exact AcT trees and the value path integration gave them.

:func:`generate` plays seeded episodes with the exact evaluator (the agent acts on its own plans, so the
beliefs are those a deployed agent meets; ``explore`` mixes in random root actions for coverage) and,
after every decision, keeps each tree node ``v`` (root excluded) with ``N(v) >= n_min`` as one example:

    features(parent belief, action, belief, depth)  ->  y(v) = (G_sum(v) / N(v)) / delta^tau(v)

together with the exact ``G(v)`` of the node (eq. 8; the ``hybrid`` target is ``y - G``), ``N(v)`` and
the episode index (the held-out split is by episode, so nodes of one tree never straddle it).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from torchact.agent import run_episode
from torchact.amortised import FeatureLayout, features
from torchact.evaluators import ExactEFE
from torchact.model import Belief
from torchact.search import ActPlanner
from torchact.search_base import SearchConfig, SearchResult
from torchact.tree import Tree

__all__ = ["NodeData", "generate", "tree_examples", "LeafData", "label_value", "generate_leaves"]


@dataclass
class NodeData:
    """A dataset of ``n`` nodes. dense ``[n, D]`` float32; sparse: list of ``(index [n, K], value [n, K])``;
    y ``[n]`` subtree target; g_exact ``[n]`` the node's own exact G; visits ``[n]``; episode ``[n]`` int64."""

    layout: FeatureLayout
    dense: torch.Tensor
    sparse: list[tuple[torch.Tensor, torch.Tensor]]
    y: torch.Tensor
    g_exact: torch.Tensor
    visits: torch.Tensor
    episode: torch.Tensor

    def __len__(self) -> int:
        return self.dense.shape[0]

    def subset(self, rows: torch.Tensor) -> "NodeData":
        return NodeData(self.layout, self.dense[rows], [(i[rows], v[rows]) for i, v in self.sparse], self.y[rows],
                        self.g_exact[rows], self.visits[rows], self.episode[rows])

    def target(self, kind: str, own_weight: float = 1.0) -> torch.Tensor:
        """The regression target: ``y`` (``subtree``) or ``y - own_weight * G_exact`` (``hybrid``, what lies
        below the node; ``own_weight = 1 / h`` for a horizon ``h``)."""
        return self.y if kind == "subtree" else self.y - own_weight * self.g_exact

    def to_dict(self) -> dict:
        return {"layout": self.layout.to_dict(), "dense": self.dense, "sparse_idx": [i for i, _ in self.sparse],
                "sparse_val": [v for _, v in self.sparse], "y": self.y, "g_exact": self.g_exact,
                "visits": self.visits, "episode": self.episode}

    @classmethod
    def from_dict(cls, d: dict) -> "NodeData":
        return cls(FeatureLayout.from_dict(d["layout"]), d["dense"], list(zip(d["sparse_idx"], d["sparse_val"])),
                   d["y"], d["g_exact"], d["visits"], d["episode"])

    @staticmethod
    def concat(parts: list["NodeData"]) -> "NodeData":
        if not parts:
            raise ValueError("no examples: the trees had no node with enough visits (lower n_min or raise sims)")
        lay = parts[0].layout
        sparse = []
        for j in range(len(parts[0].sparse)):
            K = max(p.sparse[j][0].shape[1] for p in parts)
            pad = lambda t: torch.nn.functional.pad(t, (0, K - t.shape[1]))  # noqa: E731 value 0 = padding
            sparse.append((torch.cat([pad(p.sparse[j][0]) for p in parts]), torch.cat([pad(p.sparse[j][1]) for p in parts])))
        cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
        return NodeData(lay, cat("dense"), sparse, cat("y"), cat("g_exact"), cat("visits"), cat("episode"))


def horizon_values(tree: Tree, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum, count)`` ``[n]``: per node, the sum of the first ``horizon`` ``G_Delta`` backed up through it.

    Every new node is backed up once through all its ancestors when it is created, and node ids are in
    creation order, so the first ``h`` backups through ``v`` are ``v`` itself and the next ``h - 1`` nodes
    created below it. (Revisits of terminal nodes are not recorded in the tree; they are left out.)
    """
    n = tree.num_nodes
    par = tree.parent[:n].tolist()
    gd = tree.G_delta[:n].tolist()
    cnt = [0] * n
    tot = [0.0] * n
    for u in range(n):
        a = u
        while a >= 0 and cnt[a] < horizon:  # an ancestor's subtree holds its child's: once full, all above are
            cnt[a] += 1
            tot[a] += gd[u]
            a = par[a]
    return torch.tensor(tot, dtype=torch.float64), torch.tensor(cnt, dtype=torch.float64)


def tree_examples(tree: Tree, layout: FeatureLayout, delta: float, n_min: int, episode: int,
                  horizon: Optional[int] = None) -> Optional[NodeData]:
    """The examples of one search tree (root excluded).

    ``horizon=h``: ``y(v)`` is the mean of the first ``h`` backups through ``v`` over ``delta^tau`` (nodes whose
    subtree reached ``h`` nodes, and terminal nodes, whose every backup is their own ``G``): one evaluation
    then stands for ``h`` exact simulations. ``horizon=None``: ``y(v) = (G_sum / N) / delta^tau``, the final
    running mean, for nodes with ``N(v) >= n_min``.
    """
    n = tree.num_nodes
    v = torch.arange(1, n)
    if horizon is None:
        keep = tree.visits[1:n] >= n_min
        mean = tree.G_sum[:n] / tree.visits[:n].clamp_min(1)
    else:
        tot, cnt = horizon_values(tree, horizon)
        term = tree.terminal[:n]
        mean = torch.where(term, tree.G_delta[:n], tot / cnt.clamp_min(1))
        keep = (cnt[1:] >= horizon) | term[1:]
    v = v[keep]
    if not v.numel():
        return None
    par = tree.parent[v]
    depth = tree.depth[v]
    dense, sparse = features(layout, tree.read_beliefs(par), tree.action[v], tree.read_beliefs(v), depth)
    disc = torch.exp(depth.to(torch.float64) * math.log(delta))
    y = mean[v] / disc                                          # y(v) = G(v) / delta^tau
    return NodeData(layout, dense, sparse, y.to(torch.float32), tree.G_node[v].to(torch.float32),
                    tree.visits[v].to(torch.float32), torch.full((v.numel(),), episode, dtype=torch.long))


class _Exploring:
    """A planner wrapper: with probability ``explore`` act with a random expanded root action instead."""

    def __init__(self, inner: ActPlanner, explore: float, on_tree: Callable[[SearchResult], None]):
        self.inner, self.explore, self.on_tree = inner, explore, on_tree

    def plan(self, belief, *, generator: torch.Generator, **kw) -> SearchResult:
        res = self.inner.plan(belief, generator=generator, **kw)
        self.on_tree(res)
        if self.explore > 0 and float(torch.rand((), generator=generator)) < self.explore:
            ok = (res.policy > 0).nonzero().flatten()
            res.action = int(ok[torch.randint(ok.numel(), (), generator=generator)])
        return res


def _play_episodes(episodes: int, desc: str, progress: bool, episode: Callable[[int], tuple]) -> None:
    """For each ``ep``, ``episode(ep)`` returns ``(problem, planner, keep, seed, explore, max_steps)`` and one
    episode is played with ``planner`` wrapped by :class:`_Exploring` (``keep`` sees every decision's
    result); a tqdm bar whose postfix ``keep`` may set through ``_play_episodes.note``."""
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=episodes, desc=desc, unit="episode")
    _play_episodes.note = (lambda **kw: bar.set_postfix(**kw)) if bar is not None else (lambda **kw: None)
    for ep in range(episodes):
        problem, planner, keep, seed, explore, max_steps = episode(ep)
        run_episode(problem.env, problem.model, _Exploring(planner, explore, keep), seed=seed,
                    max_steps=max_steps or problem.max_steps)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()


def generate(problem, config: SearchConfig, *, episodes: int, seed: int = 0, horizon: Optional[int] = 4,
             n_min: int = 4, explore: float = 0.0, max_steps: Optional[int] = None, progress: bool = True) -> NodeData:
    """Examples from ``episodes`` exact-AcT episodes (episode ``i`` uses seed ``seed + i``), with tqdm."""
    if config.backup != "mean":
        raise ValueError("the amortised target is defined for backup='mean' (path integration of Algorithm 1)")
    layout = FeatureLayout.for_model(problem.model, config.max_depth)
    planner = ActPlanner(problem.model, config, evaluator=ExactEFE(), prior=problem.prior)
    parts: list[NodeData] = []

    def episode(ep: int) -> tuple:
        def keep(res: SearchResult) -> None:
            d = tree_examples(res.tree, layout, config.delta, n_min, ep, horizon)
            if d is not None:
                parts.append(d)
            _play_episodes.note(nodes=sum(len(p) for p in parts))
        return problem, planner, keep, seed + ep, explore, max_steps

    _play_episodes(episodes, f"data {problem.name}", progress, episode)
    return NodeData.concat(parts)


# ==================================================================================================
# Leaf values of the sophisticated search (issue 17)
# ==================================================================================================
@dataclass
class LeafData:
    """Beliefs at the leaves of sophisticated-search trees and the value ``V`` of the remaining steps.

    ``glob [N, G]`` / ``rock [N, k, 5]`` (RockSample) are the features (:mod:`torchact.amortised`),
    ``remaining [N]`` the steps to the horizon, ``V [N]`` the label, ``y = V / h(r)`` the per-step target,
    ``group [N]`` the unit of the held-out split (an episode, or a distinct belief); ``sib [N]`` (self-play
    rows, issue 27) the sibling set of a row (the children of one root, labelled by one search), -1 for none.
    """

    glob: torch.Tensor
    rock: Optional[torch.Tensor]
    remaining: torch.Tensor
    V: torch.Tensor
    y: torch.Tensor
    group: torch.Tensor
    #: the residual form (issue 27): the rollout leaf's value of each row, ``y = (V - base) / h(r)``
    base: Optional[torch.Tensor] = None
    sib: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return int(self.V.numel())

    def subset(self, rows: torch.Tensor) -> "LeafData":
        pick = lambda x: None if x is None else x[rows]  # noqa: E731
        return LeafData(self.glob[rows], pick(self.rock), self.remaining[rows], self.V[rows], self.y[rows],
                        self.group[rows], pick(self.base), pick(self.sib))

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("glob", "rock", "remaining", "V", "y", "group", "base", "sib")}

    @classmethod
    def from_dict(cls, d: dict) -> "LeafData":
        return cls(**d)

    @staticmethod
    def concat(parts: list["LeafData"]) -> "LeafData":
        if not parts:
            raise ValueError("no leaf examples were collected (every leaf was terminal?)")
        rock = None if parts[0].rock is None else torch.cat([p.rock for p in parts])
        base = None if parts[0].base is None else torch.cat([p.base for p in parts])
        sib = None if parts[0].sib is None else torch.cat([p.sib for p in parts])
        return LeafData(torch.cat([p.glob for p in parts]), rock, torch.cat([p.remaining for p in parts]),
                        torch.cat([p.V for p in parts]), torch.cat([p.y for p in parts]),
                        torch.cat([p.group for p in parts]), base, sib)


#: label methods of :func:`label_value`
LABELS = ("search", "exhaustive", "solve")
#: the simulation cap of a ``solve`` label (the search stops as soon as its root is solved)
SOLVE_SIMULATIONS = 200_000


def label_value(problem, belief, remaining: int, config: SearchConfig, *, exhaustive: bool = False,
                generator: torch.Generator, method: Optional[str] = None) -> float:
    """``V`` of ``belief`` with ``remaining`` steps to go, with ``d_max = remaining`` (and the same delta, value
    rule, ...): ``method="exhaustive"`` (or ``exhaustive=True``) the exhaustive recursion
    (:func:`torchact.sophisticated.exhaustive_q`); ``"search"`` the backed-up root ``V`` of a sophisticated
    search of ``config.simulations``; ``"solve"`` the same recursion's value from the sophisticated search
    with the ``zero`` leaf under deepening (its depth-``r`` tree is the exact ``r``-step problem, equal beliefs
    shared), run until its root is solved (at most :data:`SOLVE_SIMULATIONS`; refused if it is not): the
    exhaustive value at a fraction of its cost where beliefs recur (Tiger at ``r = 6``: 33 edges, 0.02 s
    against 40 s; equal to ``exhaustive`` to 1e-9, tested)."""
    from torchact.search import search
    from torchact.sophisticated import exhaustive_q

    method = method or ("exhaustive" if exhaustive else "search")
    if method not in LABELS:
        raise ValueError(f"label method must be one of {LABELS}, got {method!r}")
    cfg = dataclasses.replace(config, epsilon=config.delta ** remaining, search="sophisticated", seconds=None)
    if cfg.max_depth != remaining:
        raise ValueError(f"cannot set d_max = {remaining} from delta {config.delta} (got {cfg.max_depth})")
    if method == "exhaustive":
        q = exhaustive_q(problem.model, belief, cfg, prior=problem.prior)
        q = q[~torch.isnan(q)]
        if cfg.value == "min":
            return float(q.min())
        return float((torch.softmax(-cfg.gamma * q, 0) * q).sum())
    if method == "solve":
        cfg = dataclasses.replace(cfg, leaf="zero", anytime="deepening", simulations=SOLVE_SIMULATIONS, reuse=False)
    res = search(problem.model, belief, config=cfg, generator=generator, prior=problem.prior)
    if method == "solve" and not res.stats.solved:
        raise ValueError(f"--labels solve: the search did not solve the root within {SOLVE_SIMULATIONS} "
                         f"simulations at r = {remaining} (use --labels exhaustive or search)")
    return float(res.stats["root_G"])


def generate_leaves(make_problem: Callable[[int], object], config: SearchConfig, label_config: SearchConfig, *,
                    episodes: int, seed: int, per_decision: int = 2, mix: int = 0, exhaustive: bool = False, explore: float = 0.1,
                    max_steps: Optional[int] = None, split: str = "episode", progress: bool = True,
                    method: Optional[str] = None, every_depth: bool = False) -> LeafData:
    """Leaf examples from ``episodes`` episodes of the sophisticated search (episode ``i``: problem
    ``make_problem(i)``, seed ``seed + i``; the agent acts on its own plans at ``config``, with ``explore``
    random root actions). After every decision ``per_decision`` leaves of its tree (not expanded, not
    terminal, drawn uniformly) are labelled by :func:`label_value` at ``label_config``; ``mix`` more per leaf
    are convex mixtures ``w b + (1 - w) b'`` (``w ~ U(0, 1)``) of it with an earlier leaf belief ``b'``
    (dense beliefs only), at the leaf's remaining steps. ``every_depth``: every such belief is labelled at
    every ``r = 1 .. d_max`` instead of its own leaf's ``r`` only (the search meets a belief at other depths than
    the acting trees' leaves put it; issue 27's Tiger diagnosis). ``method``: :func:`label_value`'s.
    ``split="belief"``: the held-out unit is the distinct belief (for problems whose episodes all meet the
    same few beliefs, e.g. the T-maze), else the episode."""
    from torchact.amortised import leaf_features_for
    from torchact.sophisticated import horizon_weights

    if split not in ("episode", "belief"):
        raise ValueError(f"split must be 'episode' or 'belief', got {split!r}")
    dmax = config.max_depth
    h = torch.from_numpy(horizon_weights(config.delta, dmax))
    parts: list[LeafData] = []
    pool: list = []  # earlier leaf beliefs (for mix)
    cache: dict = {}  # (episode's problem, belief, r) -> V: the T-maze meets the same few beliefs again and again

    def episode(ep: int) -> tuple:
        problem = make_problem(ep)
        feats = leaf_features_for(problem, dmax)
        gen = torch.Generator().manual_seed(seed + ep)
        planner = ActPlanner(problem.model, config, evaluator=ExactEFE(), prior=problem.prior)

        def keep(res: SearchResult) -> None:
            t = res.tree
            n = t.num_nodes
            ok = (~t.terminal[:n]) & (t.n_edges[:n] == 0) & (t.depth[:n] > 0)
            cand = ok.nonzero().flatten()
            if not cand.numel():
                return
            pick = cand[torch.randperm(cand.numel(), generator=gen)[:per_decision]]
            b = t.read_beliefs(pick)
            r = dmax - t.depth[pick].long()
            if mix:
                if any(i is not None for i in b.idx):
                    raise ValueError("mix needs dense beliefs (this model stores a factor sparse)")
                pool.append(b)
                allb = Belief([torch.cat([q.val[f] for q in pool]) for f in range(len(b.val))], [None] * len(b.val))
                other = torch.randint(allb.batch, (pick.numel() * mix,), generator=gen)
                w = torch.rand(pick.numel() * mix, 1, generator=gen, dtype=torch.float64)
                base = torch.arange(pick.numel()).repeat_interleave(mix)
                mixed = Belief([w.to(v.dtype) * v[base] + (1 - w.to(v.dtype)) * o[other]
                                for v, o in zip(b.val, allb.val)], [None] * len(b.val))
                b = Belief([torch.cat([v, m]) for v, m in zip(b.val, mixed.val)], [None] * len(b.val))
                r = torch.cat([r, r[base]])
                pick = torch.arange(b.batch)
            if every_depth:  # each belief at every remaining horizon 1 .. d_max
                nb = b.batch
                rep = torch.arange(nb).repeat(dmax)
                b = b.select(rep)
                r = torch.arange(1, dmax + 1).repeat_interleave(nb)
                pick = torch.arange(b.batch)
            glob, rock = feats(b, r)
            V = []
            for j in range(pick.numel()):
                key = (id(problem), int(r[j]), glob[j].numpy().round(9).tobytes(),
                       None if rock is None else rock[j].numpy().round(9).tobytes())
                if key not in cache:
                    cache[key] = label_value(problem, b.select(torch.tensor([j])), int(r[j]), label_config,
                                             exhaustive=exhaustive, generator=gen, method=method)
                V.append(cache[key])
            V = torch.tensor(V, dtype=torch.float64)
            parts.append(LeafData(glob, rock, r, V, (V / h[dmax - r]).to(torch.float32),
                                  torch.full((pick.numel(),), ep, dtype=torch.int64)))
            _play_episodes.note(leaves=sum(len(p) for p in parts))

        return problem, planner, keep, seed + ep, explore, max_steps

    _play_episodes(episodes, "leaf data", progress, episode)
    data = LeafData.concat(parts)
    if split == "belief":  # one group per distinct (features) row: held-out beliefs are never seen in training
        key = data.glob if data.rock is None else torch.cat([data.glob, data.rock.flatten(1)], 1)
        _, data.group = torch.unique(key.round(decimals=5), dim=0, return_inverse=True)
    return data


def selfplay_beliefs(problem, rows: list) -> Belief:
    """The factorised RockSample beliefs of self-play rows (the rover's cell is known, as moves are
    deterministic: ``ex, ey`` or the exit; each rock's ``P(good)``), to run the rollout leaf on them."""
    n = problem.params["layout_cells"]["n"]
    S = problem.model.sizes[0]
    pos = torch.zeros(len(rows), S, dtype=torch.float64)
    for j, r in enumerate(rows):
        if r["pexit"] > 0.5:
            pos[j, S - 1] = 1.0
        else:
            pos[j, int(round(r["ey"])) * n + int(round(r["ex"]))] = 1.0
    good = torch.tensor([r["good"] for r in rows], dtype=torch.float64)
    return Belief([pos] + [torch.stack([1 - good[:, i], good[:, i]], 1) for i in range(good.shape[1])],
                  [None] * (1 + good.shape[1]))


def label_scale(row: dict) -> float:
    """The task preferences' scale ``c`` a self-play row was made at: recorded since the ninth landing, whose
    default is 3; every row written before it was made at the then default, 1."""
    return float(row.get("c", 1.0))


def task_problem(n: int, k: int, layout_seed: int, c: Optional[float] = None):
    """The self-play agent's RockSample(n, k): the task preferences with the heuristic, on the random layout
    ``layout_seed`` (``c`` None: the problem's default scale)."""
    import problems as problem_registry

    return problem_registry.make("rocksample", n=n, k=k, heuristic=True, preferences="task", layout="random",
                                 layout_seed=layout_seed, c=c)


def rollout_base(rows: list, config, seed: int = 0) -> torch.Tensor:
    """The rollout leaf's value (the task rows' default leaf, :func:`torchact.leaf.rollout_values`) of each
    self-play row, on its episode's layout: the base of the residual target."""
    from torchact.evaluators import ExactEFE
    from torchact.leaf import rollout_values

    out = torch.zeros(len(rows), dtype=torch.float64)
    by_seed: dict = {}
    for j, r in enumerate(rows):
        by_seed.setdefault((r["seed"], r["n"], r["k"]), []).append(j)
    for (s, n, k), js in by_seed.items():
        problem = task_problem(n, k, s, label_scale(rows[js[0]]))
        b = selfplay_beliefs(problem, [rows[j] for j in js])
        depth = torch.tensor([config.max_depth - rows[j]["r"] for j in js], dtype=torch.long)
        v, _ = rollout_values(problem.model, ExactEFE(), problem.prior, b, depth, dmax=config.max_depth,
                              delta=config.delta, rollout_depth=config.rollout_depth, rollout=config.rollout,
                              generator=torch.Generator().manual_seed(seed + s), threshold=config.outcome_threshold)
        out[torch.tensor(js)] = v
    return out


def selfplay_leaves(path, *, max_depth: int, delta: float, kinds: tuple = ("root", "node", "child"), min_visits: float = 0.0,
                    residual_config=None, c: Optional[float] = None) -> LeafData:
    """The labels of ``python -m train.selfplay`` (JSONL) as :class:`LeafData` on the size-free RockSample
    features (:func:`torchact.amortised.rock_step_features`); the held-out unit is the episode (its seed).
    Rows of another horizon than ``max_depth`` are refused (the label is the value of the remaining steps at
    the search's delta and horizon). ``residual_config`` (a search config): the residual form, ``base`` = the
    rollout leaf's value of each row at that config (:func:`rollout_base`) and ``y = (V - base) / h(r)``.
    ``sib``: the non-root rows of one decision with one ``parent`` node share a sibling set (rows written
    before ``parent`` was: those one step below the root, ``r = d_max - 1``); the roots have -1 (a set of one
    row is no set: :func:`train.amortised.fit_leaf` skips it)."""
    import json

    from torchact.amortised import rock_step_features
    from torchact.sophisticated import horizon_weights

    rows = []
    with open(path) as f:
        for line in f:
            if line.strip():
                r = json.loads(line)
                if r["kind"] in kinds and r["visits"] >= min_visits:
                    rows.append(r)
    if not rows:
        raise ValueError(f"{path}: no self-play rows of kinds {kinds} with at least {min_visits} visits")
    bad = {r["dmax"] for r in rows} - {max_depth}
    if bad:
        raise ValueError(f"{path}: rows with d_max {sorted(bad)}, the search has {max_depth} (another delta or epsilon)")
    scales = {label_scale(r) for r in rows}
    if c is not None and scales != {float(c)}:  # a label is a value under one preference scale (C = c * r)
        raise ValueError(f"{path}: rows made at the preference scale c = {sorted(scales)}, the problem has c = {c} "
                         f"(pass --c {sorted(scales)[0]:g}, or label at this scale)")
    h = torch.from_numpy(horizon_weights(delta, max_depth))
    sets: dict = {}
    for r in rows:  # the children of one node: one sibling set per (episode, decision, parent)
        if r["kind"] in ("root", "mc"):  # a realised value-to-go (mc) is one belief at one r: no sibling set
            r["_sib"] = -1
        elif "parent" in r:  # rows since issue 27's ninth session: sets at every depth
            r["_sib"] = sets.setdefault((r["seed"], r["t"], r["parent"]), len(sets))
        else:  # earlier rows: the root's children only
            r["_sib"] = sets.setdefault((r["seed"], r["t"], 0), len(sets)) if r["r"] == max_depth - 1 else -1
    size: dict = {}
    for r in rows:
        size[r["_sib"]] = size.get(r["_sib"], 0) + 1
    for r in rows:  # a set of one row is no set
        if size[r["_sib"]] < 2:
            r["_sib"] = -1
    parts = []
    by_size: dict = {}
    for r in rows:
        by_size.setdefault((r["n"], r["k"]), []).append(r)
    for (n, k), rs in by_size.items():  # one batch per size (the per-rock tensors have k rows)
        t = lambda key: torch.tensor([r[key] for r in rs], dtype=torch.float64)  # noqa: E731
        rocks = torch.tensor([r["rocks"] for r in rs], dtype=torch.float32)      # [M, k, 2]
        remaining = torch.tensor([r["r"] for r in rs], dtype=torch.long)
        # the rocks differ per layout: per-row rock cells [M, k] broadcast like one layout's [k]
        glob, rock = rock_step_features(t("ex"), t("ey"), t("pexit"), torch.tensor([r["good"] for r in rs]),
                                        rocks[:, :, 0], rocks[:, :, 1], n, remaining, max_depth)
        V = t("V")
        base = None if residual_config is None else rollout_base(rs, residual_config)
        parts.append(LeafData(glob, rock, remaining, V,
                              ((V - (0 if base is None else base)) / h[max_depth - remaining]).to(torch.float32),
                              torch.tensor([r["seed"] for r in rs], dtype=torch.int64), base,
                              torch.tensor([r["_sib"] for r in rs], dtype=torch.int64)))
    kmax = max(p.rock.shape[1] for p in parts)
    for p in parts:  # several sizes: pad to the most rocks with absent rocks (P(good) = -1; LeafNet skips them)
        if p.rock.shape[1] < kmax:
            pad = torch.zeros(p.rock.shape[0], kmax - p.rock.shape[1], p.rock.shape[2])
            pad[..., 0] = -1.0
            p.rock = torch.cat([p.rock, pad], 1)
    return LeafData.concat(parts)
