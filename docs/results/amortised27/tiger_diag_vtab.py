import dataclasses, torch, json
import problems
from torchact.config import SearchOptions
from torchact.search import search
torch.set_num_threads(1)
p = problems.make("pomdp")
cfg = SearchOptions(search="sophisticated", epsilon=0.7351, greedy=True).resolve({**p.defaults, "seconds": None})
out = {}
for n in range(-20, 21):
    pl = 0.85 ** n / (0.85 ** n + 0.15 ** n)
    b = p.model.belief_from_dense([torch.tensor([[pl, 1 - pl]], dtype=torch.float64)])
    for r in range(1, cfg.max_depth + 1):
        c = dataclasses.replace(cfg, epsilon=cfg.delta ** r, leaf="zero", simulations=100000)
        out[f"{n},{r}"] = search(p.model, b, config=c, generator=torch.Generator().manual_seed(0), prior=p.prior).stats["root_G"]
json.dump(out, open("/tmp/s827/vtab.json", "w"))
