import hashlib, time, torch
torch.set_num_threads(1)
import problems
from torchact.efe import perceive
h = hashlib.sha256(); tt = 0.0
for n, k, seed in ((15, 15, 7), (11, 11, 3), (7, 8, 1)):
    p = problems.make("rocksample", n=n, k=k, heuristic=True, preferences="task", layout="random", layout_seed=seed)
    env, model = p.env, p.model
    g = torch.Generator().manual_seed(seed)
    obs = env.reset(seed=seed)
    b = model.initial_belief()
    t0 = time.perf_counter(); b = perceive(model, b, None, obs); tt += time.perf_counter() - t0
    for t in range(40):
        u = int(torch.randint(model.num_actions, (), generator=g))
        st = env.step(u)
        t0 = time.perf_counter(); b = perceive(model, b, u, st.observation); tt += time.perf_counter() - t0
        for v in b.val: h.update(v.numpy().tobytes())
        if st.done: break
print(h.hexdigest(), f"{tt:.3f} s")
