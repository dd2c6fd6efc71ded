import time, torch, sys
torch.set_num_threads(1)
import problems
from torchact.agent import run_episode
from torchact.config import SearchOptions
from torchact.planners import make_planner
from torchact.evaluators import ExactEFE
tot = plan = steps = 0.0
for seed in (7, 8):
    p = problems.make("rocksample", n=15, k=15, heuristic=True, preferences="task", layout="random", layout_seed=seed)
    cfg = SearchOptions(search="sophisticated", seconds=0.05).resolve({**p.defaults})
    pl = make_planner("act", p, cfg, ExactEFE())
    t0 = time.perf_counter()
    rec = run_episode(p.env, p.model, pl, seed=seed, max_steps=p.max_steps).to_dict()
    tot += time.perf_counter() - t0; plan += rec["seconds"]; steps += rec["steps"]
print(f"wall {tot:.2f} s, planning {plan:.2f} s, {steps:.0f} steps: wall / planning {tot / plan:.2f}")
