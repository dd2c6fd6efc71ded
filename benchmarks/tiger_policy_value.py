"""Tiger (``examples/tiger.pomdp``): the exact expected discounted return of the agent's policy, free of the
episodes' sampling noise. Tiger's belief is fixed by the net count ``n`` of agreeing listens since the last
open, and the agent replans from its belief with the same horizon at every step, so its policy is a
stationary ``pi(a | n)``: the search's root policy (``argmin q``, the .pomdp default, or ``softmax(-gamma q)`` with
``--no-greedy``)
from the belief after ``n`` net listens, one search per ``n`` in ``-H .. H``. The return is then the policy's
value by backward induction over ``(t, n)`` for the episode's ``H`` steps, from ``n = 0``.

    python -m benchmarks.tiger_policy_value                      # the .pomdp defaults (greedy)
    python -m benchmarks.tiger_policy_value --no-greedy          # sampled at gamma = 1 (the default before)
    python -m benchmarks.tiger_policy_value --no-share-depths
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

import problems
from benchmarks.tiger import DEFAULT_FILE, dense_tables, optimal_value
from torchact.config import SearchOptions
from torchact.search import search


def policy_table(flags: dict, horizon: int) -> np.ndarray:
    """``pi[n + H, a]`` for ``n = -H .. H``: the root policy at the belief after ``n`` net listens left."""
    p = problems.make("pomdp")
    greedy = flags.pop("greedy", p.defaults.get("greedy", False))
    cfg = SearchOptions(**flags).resolve(p.defaults)
    pi = np.zeros((2 * horizon + 1, p.model.num_actions))
    for i, n in enumerate(range(-horizon, horizon + 1)):
        pl = 0.85 ** n / (0.85 ** n + 0.15 ** n)
        b = p.model.belief_from_dense([torch.tensor([[pl, 1 - pl]], dtype=torch.float64)])
        r = search(p.model, b, config=cfg, generator=torch.Generator().manual_seed(0))
        if greedy:
            q = r.q.numpy()
            best = np.flatnonzero(q <= np.nanmin(q) + 1e-12)
            pi[i, best] = 1.0 / best.size                     # ties (open-left / open-right at n = 0) split
        else:
            pi[i] = r.policy.numpy() / float(r.policy.sum())
    return pi


def policy_value(pi: np.ndarray, horizon: int, path: str = DEFAULT_FILE) -> float:
    """The expected discounted return of ``pi`` over ``horizon`` steps from the uniform belief (``n = 0``)."""
    T, O, R, _, delta = dense_tables(path)
    H = horizon
    ns = np.arange(-H, H + 1)
    pl = 0.85 ** ns / (0.85 ** ns + 0.15 ** ns)
    b = np.stack([pl, 1 - pl], 1)                               # [2H+1, 2]
    V = np.zeros(2 * H + 3)                                      # index n + H + 1, padded at both ends
    for _ in range(H):
        new = np.zeros_like(V)
        hear_left = b @ np.array([O[0, 0, 0], O[0, 1, 0]])       # P(o = tiger-left | b, listen)
        listen = b @ R[0] + delta * (hear_left * V[ns + H + 2] + (1 - hear_left) * V[ns + H])
        opens = [b @ R[a] + delta * V[H + 1] for a in (1, 2)]   # an open resets to n = 0
        new[1:-1] = pi[:, 0] * listen + pi[:, 1] * opens[0] + pi[:, 2] * opens[1]
        V = new
    return float(V[H + 1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--greedy", action=argparse.BooleanOptionalAction, default=None,
                    help="the root's argmin (default: the .pomdp problem's, greedy) or --no-greedy: softmax(-gamma q)")
    ap.add_argument("--no-share-depths", action="store_true")
    ap.add_argument("--sims", type=int, default=None)
    ap.add_argument("--leaf", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    flags = {"share_depths": not a.no_share_depths}
    if a.greedy is not None:
        flags["greedy"] = a.greedy
    if a.sims:
        flags["simulations"] = a.sims
    if a.leaf:
        flags["leaf"] = a.leaf
    pi = policy_table(dict(flags), a.horizon)
    H = a.horizon
    opens = [n for n in range(0, H + 1) if pi[n + H, 0] < 0.5]
    print(f"{flags}: P(listen | n) for n = 0..4: {np.round(pi[H:H + 5, 0], 3).tolist()}; first n where the "
          f"policy opens more often than not: {opens[0] if opens else None}")
    print(f"expected discounted return over {H} steps: {policy_value(pi, H):.3f} "
          f"(optimal {optimal_value(DEFAULT_FILE, H):.3f})")


if __name__ == "__main__":
    main()
