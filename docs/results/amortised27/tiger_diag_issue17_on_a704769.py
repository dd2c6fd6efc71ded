import dataclasses, torch, numpy as np, json, sys, math
import problems
from torchact.search import SearchConfig
from torchact.search import search
from torchact.evaluators import ExactEFE
from torchact.amortised import load_leaf_checkpoint
from benchmarks.tiger import DEFAULT_FILE, dense_tables
torch.set_num_threads(1)
vt = json.load(open("/tmp/s827/vtab.json"))
p = problems.make("pomdp")
cfg = SearchConfig(search="sophisticated", epsilon=0.7351, greedy=True, simulations=100, delta=p.defaults.get("delta", 0.95))
print(cfg)
leaf = load_leaf_checkpoint(sys.argv[1], p, config=cfg)
dmax = cfg.max_depth
H = 20
ns = list(range(-H, H + 1))
pls = [0.85 ** n / (0.85 ** n + 0.15 ** n) for n in ns]
def bel(pl): return p.model.belief_from_dense([torch.tensor([[pl, 1 - pl]], dtype=torch.float64)])
def policy_value(pi, H, path=DEFAULT_FILE):
    T, O, R, _, delta = dense_tables(path)
    ns_ = np.arange(-H, H + 1); pl = 0.85 ** ns_ / (0.85 ** ns_ + 0.15 ** ns_); b = np.stack([pl, 1 - pl], 1)
    V = np.zeros(2 * H + 3)
    for _ in range(H):
        new = np.zeros_like(V)
        hl = b @ np.array([O[0, 0, 0], O[0, 1, 0]])
        listen = b @ R[0] + delta * (hl * V[ns_ + H + 2] + (1 - hl) * V[ns_ + H])
        opens = [b @ R[a] + delta * V[H + 1] for a in (1, 2)]
        new[1:-1] = pi[:, 0] * listen + pi[:, 1] * opens[0] + pi[:, 2] * opens[1]
        V = new
    return float(V[H + 1])
print("net - exact at lattice beliefs, r = 1..6")
for n in range(-5, 6):
    b = bel(pls[n + H])
    print(f"n={n:+d}", " ".join(f"{float(leaf.leaf_value(p.model, b, torch.tensor([dmax - r]))[0]) - vt[f'{n},{r}']:+6.2f}" for r in range(1, dmax + 1)))
for name, ev in (("exact-leaf", ExactEFE()), ("learned", leaf)):
    pi = np.zeros((len(ns), 3)); qs = {}
    for i, pl in enumerate(pls):
        r = search(p.model, bel(pl), config=cfg, generator=torch.Generator().manual_seed(0), prior=p.prior, evaluator=ev)
        q = r.q.numpy(); best = np.flatnonzero(q <= np.nanmin(q) + 1e-12); pi[i, best] = 1.0 / best.size; qs[ns[i]] = q
    acts = "".join("LOR"[int(np.argmax(pi[i]))] if pi[i].max() == 1 else "?" for i in range(H - 6, H + 7))
    print(f"{name:12s} value {policy_value(pi, H):7.3f} actions n=-6..6: {acts}")
    for n in range(-3, 4): print("   ", n, np.round(qs[n], 2))
