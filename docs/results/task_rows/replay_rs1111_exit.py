"""The replayed RS(11,11) decision of docs/rocksample.md §8 (sixth landing): the rover on rock 10's cell (9,9), rocks 1, 2, 5, 7 known bad, the rest undecided; the task defaults, seed 0, at 100 / 1,200 / 5,000 simulations; prints the best root q and the top of the tree. Run: PYTHONPATH=. python docs/results/task_rows/replay_rs1111_exit.py"""
import torch, sys
import problems
from torchact.search import SearchConfig, search
from torchact.model import Belief
torch.set_num_threads(1)
p = problems.make("rocksample", n=11, k=11, heuristic=True, preferences="task")
m = p.model
b0 = m.initial_belief()
vals = [v.clone() for v in b0.val]; idx = [None if i is None else i.clone() for i in b0.idx]
# position (9,9)
cell = 9 * 11 + 9
vals[0] = torch.ones(1, 1, dtype=torch.float64); idx[0] = torch.tensor([[cell]])
for r in (1, 2, 5, 7):
    vals[1 + r] = torch.tensor([[1.0, 0.0]], dtype=torch.float64)   # [bad, good]? check order
b = Belief(vals, idx)
print([ (i, v.tolist()) for i, v in enumerate(b.val)][:4])
base = {kk: v for kk, v in p.defaults.items() if kk != "simulations"}
for sims in (100, 1200, 5000):
    cfg = SearchConfig(**{**base, "search": "sophisticated", "simulations": sims, "reuse": False})
    res = search(m, b, config=cfg, generator=torch.Generator().manual_seed(0), prior=p.prior)
    q = res.q
    names = m.action_names if hasattr(m, "action_names") else None
    order = torch.argsort(torch.nan_to_num(q, nan=1e9))[:5]
    print(sims, "action", res.action, [(int(a), round(float(q[a]), 3)) for a in order])
t = res.tree
from torchact.evaluators import ExactEFE
def show(node, depth=0, maxd=3):
    if depth > maxd: return
    for a in range(m.num_actions):
        e = int(t.edge[node, a])
        if e < 0: continue
        if depth > 0 and a not in best_of(node): continue
        s, c = int(t.child_start[e]), int(t.n_child[e])
        kids = [(int(s+i), round(float(t.prob[s+i]),3), round(float(t.V[s+i]),3), bool(t.terminal[s+i]), None if torch.isnan(t.rate[s+i]) else round(float(t.rate[s+i]),3)) for i in range(c)]
        print("  "*depth, f"a={a} G1={float(t.G1[e]):.3f} Q={float(t.Q[e]):.3f}", kids)
        if depth < maxd:
            for k in kids: show(k[0], depth+1, maxd)
def best_of(node):
    qs=[(float(t.Q[int(t.edge[node,a])]),a) for a in range(m.num_actions) if int(t.edge[node,a])>=0]
    return [a for _,a in sorted(qs)[:1]]
show(0, 0, 3)
