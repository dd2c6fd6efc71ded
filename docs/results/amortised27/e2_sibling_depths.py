"""Issue 27 (ninth session): held-out error by depth of the self-play rows, for each checkpoint and for the
rollout leaf itself (the search's own leaf), on the episodes the checkpoints held out: level RMSE and the
sibling-difference RMSE (errors centred within each sibling set). Writes JSON to stdout.
python docs/results/amortised27/e2_sibling_depths.py DATA.jsonl CKPT [CKPT ...]"""
import json
import sys
import tempfile

import torch

import problems
from torchact.amortised import load_leaf_checkpoint
from torchact.sophisticated import horizon_weights
from train.data import selfplay_leaves
from torchact.config import SearchOptions

torch.set_num_threads(1)


def _centred(x, sib):
    """x minus the mean of its sibling set"""
    _, inv, cnt = torch.unique(sib, return_inverse=True, return_counts=True)
    return x - (torch.zeros(cnt.numel(), dtype=x.dtype).index_add(0, inv, x) / cnt.to(x.dtype))[inv]


data, ckpts = sys.argv[1], sys.argv[2:]
p0 = problems.make("rocksample", n=7, k=8, heuristic=True, preferences="task", layout="random", layout_seed=0)
cfg = SearchOptions(search="sophisticated", simulations=2000).resolve({**p0.defaults, "seconds": None})  # the labels' search
leaves = [load_leaf_checkpoint(c, p0, config=cfg) for c in ckpts]
held = set(leaves[0].meta["training"]["heldout_group_ids"])
assert all(set(lf.meta["training"]["heldout_group_ids"]) == held for lf in leaves), "checkpoints held out different episodes"
with open(data) as f, tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False) as tmp:
    for line in f:
        if line.strip() and json.loads(line)["seed"] in held:
            tmp.write(line)
d = selfplay_leaves(tmp.name, max_depth=cfg.max_depth, delta=cfg.delta, residual_config=cfg)  # base: the rollout
h = torch.from_numpy(horizon_weights(cfg.delta, cfg.max_depth))
depth = cfg.max_depth - d.remaining
preds = {"rollout": d.base}
with torch.inference_mode():
    for c, lf in zip(ckpts, leaves):
        preds[c] = lf.net(d.glob, d.rock).double() * h[depth]
out = {"data": data, "heldout_episodes": sorted(held), "rows": int(d.V.numel()), "by_depth": {}}
for dep in sorted(set(depth.tolist())):
    at = depth == dep
    sets = at & (d.sib >= 0)
    _, cnt = torch.unique(d.sib[sets], return_counts=True)
    row = {"rows": int(at.sum()), "set_rows": int(sets.sum()), "sets": int((cnt >= 2).sum()),
           "label_sd": float(d.V[at].std()) if int(at.sum()) > 1 else None,
           "set_label_centred_sd": float(_centred(d.V[sets], d.sib[sets]).pow(2).mean().sqrt()) if bool(sets.any()) else None}
    for name, pr in preds.items():
        e = pr - d.V
        row[f"rmse[{name}]"] = float(e[at].pow(2).mean().sqrt())
        if bool(sets.any()):
            row[f"sibling_rmse[{name}]"] = float(_centred(e[sets], d.sib[sets]).pow(2).mean().sqrt())
    out["by_depth"][int(dep)] = row
allsets = d.sib >= 0
out["all"] = {f"sibling_rmse[{n}]": float(_centred((pr - d.V)[allsets], d.sib[allsets]).pow(2).mean().sqrt())
              for n, pr in preds.items()}
out["all"].update({f"rmse[{n}]": float((pr - d.V).pow(2).mean().sqrt()) for n, pr in preds.items()})
out["all"]["set_label_centred_sd"] = float(_centred(d.V[allsets], d.sib[allsets]).pow(2).mean().sqrt())
print(json.dumps(out, indent=1))
