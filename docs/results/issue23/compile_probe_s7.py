"""torch.compile of the gated EFE kernel (the former torch form of gated_outcome + risk) on CPU: compile time,
recompiles over batch sizes (dynamic=True), bits against eager, and per-call time against the numpy path."""
import os, statistics, sys, time
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, ROOT); sys.path.insert(0, os.path.join(ROOT, 'tests'))
import torch, numpy as np
torch.set_num_threads(1)
import torch._dynamo
from test_efe_numpy import _paper_tree, _torch_gated_outcome
from torchact.efe import gated_outcome, _risk
from torchact.model import safe_log
p, beliefs, _ = _paper_tree("factorised", sims=200)
m = p.model
cond = m.A[2]  # reward (product context)
lnC = m.lnC[2]
def eager(gv, gi, X, u, sel_t, local, prod_t, allow, H):
    # one tensor-only function: the contexts, o = A x, risk and x . H
    ctx = u.unsqueeze(1) * 50 + gi
    sel = sel_t.view(-1)[ctx].clamp_min(0)
    xs = X.gather(1, sel.unsqueeze(-1).expand(-1, -1, 2))
    B, Kg = ctx.shape
    L = local.view(-1, 2, 2).index_select(0, ctx.reshape(-1)).view(B, Kg, 2, 2)
    oc = (L * xs.unsqueeze(2)).sum(-1)
    pm = prod_t.view(-1)[ctx]
    al = allow.view(-1, 2).index_select(0, ctx.reshape(-1)).view(B, Kg, 1, 2)
    hit = (X.unsqueeze(1) * al).sum(-1).prod(-1)
    po = torch.stack([hit, 1 - hit], -1) if cond.gated.hit == 0 else torch.stack([1 - hit, hit], -1)
    oc = torch.where(pm.unsqueeze(-1), po, oc)
    o = (gv.unsqueeze(-1) * oc).sum(1)
    risk = (o * (torch.log(o.clamp_min(1e-16)) - lnC)).sum(1)
    Hs = H.view(-1, 2).index_select(0, ctx.reshape(-1)).view(B, Kg, 2)
    return risk, (gv * (Hs * xs).sum(-1)).sum(1)
g = cond.gated
def args(B):
    idx = torch.arange(B) % beliefs.batch
    x = beliefs.select(idx)
    u = torch.arange(B) % m.num_actions
    X = torch.stack([x.val[f] for f in cond.parents[1:]], 1)
    return (x.val[0], x.idx[0], X, u, g.select, g.local, g.product, g.allow, g.H), x, u
t0 = time.perf_counter()
comp = torch.compile(eager, dynamic=True)
a16, x16, u16 = args(16)
r = comp(*a16)
print(f"first compile (B=16): {time.perf_counter() - t0:.1f} s")
counts = {}
for B in (16, 17, 48, 64, 203, 1024):
    a, _, _ = args(B)
    t0 = time.perf_counter(); rc = comp(*a); dt = time.perf_counter() - t0
    re = eager(*a)
    print(f"B={B}: call {dt*1e3:.1f} ms, equal to eager: risk {torch.equal(rc[0], re[0])} amb {torch.equal(rc[1], re[1])}, max |diff| {float((rc[0]-re[0]).abs().max()):.2e}")
from torch._dynamo.utils import counters
print("dynamo frames compiled:", dict(counters["stats"]))
# per-call time, interleaved: compiled vs eager vs numpy path (gated_outcome + risk)
def np_path(x, u):
    o, amb = gated_outcome(cond, x, u)
    return _risk(o.numpy(), lnC), amb
ts = {"compiled": [], "eager": [], "numpy": []}
for rep in range(7):
    for name in (ts if rep % 2 == 0 else list(ts)[::-1]):
        t0 = time.perf_counter()
        for _ in range(200):
            if name == "compiled": comp(*a16)
            elif name == "eager": eager(*a16)
            else: np_path(x16, u16)
        ts[name].append((time.perf_counter() - t0) / 200 * 1e6)
print({k: round(statistics.median(v), 1) for k, v in ts.items()}, "us per call at B=16; load", open('/proc/loadavg').read().split()[:3])
