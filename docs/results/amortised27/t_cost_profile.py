import time, torch, numpy as np
import problems
from torchact.amortised import RockStepFeatures, leaf_net_for
from torchact.config import SearchOptions
from torchact.search import search
torch.set_num_threads(1)
p = problems.make("rocksample", n=7, k=8, heuristic=True, preferences="task", layout="random", layout_seed=3)
cfg = SearchOptions(search="sophisticated", simulations=600).resolve({**p.defaults, "seconds": None})
t = search(p.model, p.model.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0), prior=p.prior).tree
m = t.num_nodes
ids = ((~t.terminal[:m]) & (t.n_edges[:m] == 0)).nonzero().flatten()[:121]
b = t.read_beliefs(ids); r = (cfg.max_depth - t.depth[ids].long()).clamp_min(0)
feats = RockStepFeatures.for_problem(p, cfg.max_depth)
for hidden in [(64, 64), (32, 32), (16,)]:
    net = leaf_net_for(feats, hidden).eval()
    tf = tn = 0
    for i in range(200):
        t0 = time.perf_counter()
        with torch.inference_mode():
            g, q = feats(b, r)
            t1 = time.perf_counter()
            y = net(g, q)
        t2 = time.perf_counter(); tf += t1 - t0; tn += t2 - t1
    print(hidden, ids.numel(), f"features {1e6*tf/200:.0f} us, net {1e6*tn/200:.0f} us per call")
import os; print(os.getloadavg())

def np_forward(net, g, q):
    W = [(l.weight.detach().numpy().T.copy(), l.bias.detach().numpy().copy()) for l in net.phi if isinstance(l, torch.nn.Linear)]
    R = [(l.weight.detach().numpy().T.copy(), l.bias.detach().numpy().copy()) for l in net.rho if isinstance(l, torch.nn.Linear)]
    def run(g, q):
        M, k, F = q.shape
        x = np.concatenate([q, np.broadcast_to(g[:, None, :], (M, k, g.shape[1]))], 2).reshape(M * k, -1)
        for w, bb in W:
            x = x @ w + bb; x = x / (1 + np.exp(-x))
        z = x.reshape(M, k, -1)
        present = (q[..., :1] >= 0).astype(np.float32)
        tot = (z * present).sum(1)
        pooled = np.concatenate([tot / np.maximum(present.sum(1), 1), tot / 10.0, g], 1)
        x = pooled
        for i, (w, bb) in enumerate(R):
            x = x @ w + bb
            if i < len(R) - 1: x = x / (1 + np.exp(-x))
        return x[:, 0] * float(net.y_std) + float(net.y_mean)
    return run
net = leaf_net_for(feats, (32, 32)).eval()
run = np_forward(net, None, None)
with torch.inference_mode():
    g, q = feats(b, r); ref = net(g, q).numpy()
gn, qn = g.numpy(), q.numpy()
print("max diff", np.abs(run(gn, qn) - ref).max())
tn = 0
for i in range(200):
    t0 = time.perf_counter(); run(gn, qn); tn += time.perf_counter() - t0
print(f"numpy net (32,32): {1e6*tn/200:.0f} us per call", os.getloadavg())
