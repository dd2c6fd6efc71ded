"""Peers side by side in one run: AcT, FE, our POMCP and pomdp-py's POMCP on Tiger and RockSample, and the
time of pymdp's planners on the T-maze next to ours.

Every planner plays the *same* environments (torchact's, seeded ``seed + episode``) and the episodes are
interleaved planner by planner inside one process, so machine load hits all of them alike. torchact's
planners run through the runner (``torchact.run.build`` / ``run_one``: the same JSONL records as
``python -m torchact.run``); pomdp-py's POMCP plans on pomdp-py's own model of the problem, its actions are
played in torchact's environment and the observations handed back to it (``planner.update``). One JSONL
file per (problem, budget, planner) under ``--out-dir``; the table is printed (mean discounted return ±
s.e., steps, simulations per decision, seconds per decision, N).

    python -m benchmarks.peers tiger --sims 500 --episodes 100
    python -m benchmarks.peers rocksample --seconds 0.25 --episodes 20
    python -m benchmarks.peers tmaze --seconds 0.05 --episodes 100
    python -m benchmarks.peers pymdp --horizons 4,5,6,7,8 --limit 120
    python -m benchmarks.peers plot                      # docs/results/peers_rocksample.png from the JSONL
    python -m benchmarks.peers tiny                      # everything end to end with tiny settings

pomdp-py (1.3.5.1) and pymdp (inferactively-pymdp 1.0.4) are the ``[peers]`` extra; a planner whose
package is missing is skipped with a line saying so. Where pomdp-py's problems differ from torchact's
(the benchmark makes them the same where it can) is said in docs/peers.md and printed by ``describe``.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import random
import subprocess
import sys
import time
from typing import Callable, Optional

import numpy as np

from torchact.pomcp import exploration_constant
from torchact.results import ResultsError, check_output, output_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIGER = os.path.join(ROOT, "examples", "tiger.pomdp")

#: fixed references (the issue's figures): (planner, RS(n,k)) -> (mean, s.e. or None, where from)
REFERENCES = {
    ("DESPOT", (7, 8)): (20.11, 1.32, "published, 0.25 s CPU per step"),
    ("SARSOP", (7, 8)): (21.47, None, "published (offline)"),
    ("DESPOT", (11, 11)): (20.18, 1.09, "published, 0.25 s CPU per step"),
    ("SARSOP", (11, 11)): (21.56, None, "published (offline)"),
}


def have(module: str) -> bool:
    try:
        __import__(module)
        return True
    except ImportError:
        return False


# --------------------------------------------------------------------------------------------------
# torchact's planners through the runner
# --------------------------------------------------------------------------------------------------
class TorchactArm:
    """One torchact planner as ``python -m torchact.run ARGV`` would run it, one episode at a time."""

    def __init__(self, name: str, argv: list[str]):
        from torchact.run import build, parse_args
        self.name, self.argv = name, argv
        _, self.args = parse_args(argv + ["--quiet"], raise_errors=True)
        self.built = build(self.args)

    def episode(self, ep: int) -> dict:
        from torchact.run import run_one
        return run_one(self.args, self.built, ep)


# --------------------------------------------------------------------------------------------------
# pomdp-py's POMCP in torchact's environments
# --------------------------------------------------------------------------------------------------
class PomdpPyArm:
    """pomdp-py's POMCP on pomdp-py's model of the problem, acting in torchact's environment.

    ``adapter`` maps between the two: ``agent(seed)`` -> a fresh pomdp-py agent, ``action(a_py)`` -> our
    action index, ``observation(obs)`` -> pomdp-py's observation of our environment's outcome.
    With ``reuse`` (as our POMCP's ``POMCPConfig.reuse``, the default) each decision continues the subtree of
    the real ``(action, observation)`` (pomdp-py's ``POMCP.update``, Silver & Veness), else it plans on a fresh
    tree; the belief is pomdp-py's: the particles of the tree's ``(action, observation)`` child, reinvigorated.
    """

    def __init__(self, name: str, problem, adapter, *, sims: Optional[int], seconds: Optional[float],
                 max_depth: int, discount: float, c: float, max_steps: int, seed0: int, reuse: bool):
        import pomdp_py
        self.pomdp_py, self.name, self.problem, self.adapter = pomdp_py, name, problem, adapter
        self.sims, self.seconds, self.max_depth, self.discount, self.c = sims, seconds, max_depth, discount, c
        self.max_steps, self.seed0, self.reuse = max_steps, seed0, reuse

    def episode(self, ep: int) -> dict:
        from torchact.agent import EpisodeRecord
        seed = self.seed0 + ep
        random.seed(seed)                                            # pomdp-py draws from `random`
        env = self.problem.env
        env.reset(seed)
        agent = self.adapter.agent(seed)
        planner = self.pomdp_py.POMCP(max_depth=self.max_depth, discount_factor=self.discount,
                                      num_sims=self.sims if self.sims else -1,
                                      planning_time=self.seconds if self.seconds else -1.0,
                                      exploration_const=self.c, rollout_policy=agent.policy_model)
        rec = EpisodeRecord(seed=seed, discount=float(env.discount))
        deprived = 0
        for _ in range(self.max_steps):
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):          # "Particle reinvigoration for ..." lines
                a_py = planner.plan(agent)
            dt = time.perf_counter() - t0
            a = self.adapter.action(a_py)
            step = env.step(a)
            rec.actions.append(self.problem.model.actions[a])
            rec.rewards.append(float(step.reward))
            rec.simulations.append(int(planner.last_num_sims))
            rec.evaluations.append(0)
            rec.seconds.append(dt)
            if step.done:
                rec.done = True
                break
            o_py = self.adapter.observation(step.observation)
            agent.update_history(a_py, o_py)
            with contextlib.redirect_stdout(io.StringIO()):
                try:
                    planner.update(agent, a_py, o_py)
                except ValueError as e:                               # "Particle deprivation."
                    if "deprivation" not in str(e):
                        raise
                    deprived += 1
                    agent.set_belief(self.refill(agent, a_py, o_py))
                    agent.tree = None                                # no child of the tree holds the reading
            if not self.reuse:
                agent.tree = None                                    # a fresh tree every decision
        rec.info = dict(env.info(), particle_deprivations=deprived)
        return {"problem": self.problem.name, "episode": ep, **rec.to_dict(), "planner": "pomdp-py-pomcp"}

    def refill(self, agent, a_py, o_py, tries: int = 20):
        """pomdp-py's POMCP raises on particle deprivation (the real observation's node is missing or empty):
        the belief is then refilled by rejection sampling from the agent's models (importance resampling on
        ``O.probability`` when rejection starves), as :func:`torchact.pomcp.update_particles` does."""
        old = agent.belief.particles
        T, O = agent.transition_model, agent.observation_model
        n, out = len(agent.init_belief.particles), []
        for _ in range(tries * n):
            s2 = T.sample(random.choice(old), a_py)
            if O.sample(s2, a_py) == o_py:
                out.append(s2)
                if len(out) == n:
                    break
        if len(out) < n:
            prop = [T.sample(s, a_py) for s in old]
            w = np.array([O.probability(o_py, s2, a_py) for s2 in prop])
            if not w.sum() > 0:  # no proposal explains the reading (tiny particle sets): keep them all alike
                w = np.ones(len(prop))
            idx = np.random.default_rng(len(out)).choice(len(prop), n - len(out), p=w / w.sum())
            out += [prop[i] for i in idx]
        return self.pomdp_py.Particles(out)


class TigerAdapter:
    """pomdp-py's Tiger (pomdp_py.problems.tiger): the same problem as examples/tiger.pomdp (listen -1,
    right door +10, tiger -100, hearing right with p = 0.85, opening resets, uninformative observation after
    an open); its initial belief as ``particles`` particles drawn from the 50/50 prior."""

    def __init__(self, problem, particles: int):
        from pomdp_py.problems.tiger.tiger_problem import TigerAction, TigerObservation
        self.problem, self.particles = problem, particles
        self.TigerObservation = TigerObservation
        self.names = problem.model.actions
        self.obs_names = problem.env.spec.observations

    def agent(self, seed: int):
        import pomdp_py
        from pomdp_py.problems.tiger.tiger_problem import TigerProblem, TigerState
        init = pomdp_py.Particles([TigerState(random.choice(["tiger-left", "tiger-right"]))
                                   for _ in range(self.particles)])
        prob = TigerProblem(0.15, TigerState("tiger-left"), init)   # its env is not used
        prob.agent.set_belief(init, prior=True)
        return prob.agent

    def action(self, a_py) -> int:
        return self.names.index(a_py.name)

    def observation(self, obs) -> object:
        return self.TigerObservation(self.obs_names[obs[0]])


class RockSampleAdapter:
    """pomdp-py's RockSample (pomdp_py.problems.rocksample) on torchact's layout.

    Differences from the standard problem and what is done about them: pomdp-py draws a random layout and
    start (``generate_instance``): the benchmark passes torchact's (the standard) layout and start instead.
    pomdp-py's ``y`` grows southward (``MoveNorth = (0, -1)``): cells are mirrored (``y -> n - 1 - y``) so
    that its north is ours. Its sensor is the standard one (correct with ``(1 + 2^(-d/20)) / 2``), moves off
    the grid keep the rover in place with reward 0 and exiting east pays +10, as ours; its rollout policy
    (uniform) and tree leave out the moves off the grid (``RSPolicyModel.get_all_actions``) where ours keeps
    all actions. Its ``init_particles_belief`` makes 200 particles whatever it is asked; the benchmark builds
    ``particles`` particles itself.
    """

    def __init__(self, problem, particles: int):
        from pomdp_py.problems.rocksample import rocksample_problem as rs
        self.rs, self.problem, self.particles = rs, problem, particles
        self.lay = problem.env.layout
        n = self.lay.n
        self.mirror = lambda xy: (xy[0], n - 1 - xy[1])                # noqa: E731
        from problems.rocksample import EAST, NORTH, SAMPLE, SOUTH, WEST
        self.moves = {"move-EAST": EAST, "move-WEST": WEST, "move-NORTH": NORTH, "move-SOUTH": SOUTH}
        self.SAMPLE = SAMPLE

    def agent(self, seed: int):
        import pomdp_py
        rs, lay = self.rs, self.lay
        rock_locs = {self.mirror(r): i for i, r in enumerate(lay.rocks)}
        start = self.mirror(lay.start)
        truth = tuple(rs.RockType.GOOD if g else rs.RockType.BAD for g in self.problem.env.good)
        parts = [rs.State(start, tuple(rs.RockType.random() for _ in range(lay.k)), False)
                 for _ in range(self.particles)]
        init = pomdp_py.Particles(parts)
        prob = rs.RockSampleProblem(lay.n, lay.k, rs.State(start, truth, False), rock_locs, init)
        prob.agent.set_belief(init, prior=True)
        return prob.agent

    def action(self, a_py) -> int:
        if a_py.name in self.moves:
            return self.moves[a_py.name]
        if a_py.name == "sample":
            return self.SAMPLE
        return 5 + int(a_py.rock_id)

    def observation(self, obs) -> object:
        from problems.rocksample import BAD, GOOD
        q = {GOOD: self.rs.RockType.GOOD, BAD: self.rs.RockType.BAD}.get(obs[1])
        return self.rs.Observation(q)


# --------------------------------------------------------------------------------------------------
# the interleaved loop, the table
# --------------------------------------------------------------------------------------------------
def summary(recs: list[dict]) -> dict:
    r = np.array([x["discounted_return"] for x in recs], dtype=float)
    steps = sum(x["steps"] for x in recs)
    return {"N": len(r), "mean": float(r.mean()) if len(r) else math.nan,
            "se": float(r.std(ddof=1) / math.sqrt(len(r))) if len(r) > 1 else math.nan,
            "steps": steps / max(1, len(r)), "sims_per_decision": sum(x["simulations"] for x in recs) / max(1, steps),
            "seconds_per_decision": sum(x["seconds"] for x in recs) / max(1, steps)}


def run_interleaved(arms: list, episodes: int, out_for: Callable[[str], str]) -> dict[str, list[dict]]:
    """Episode ``e`` of every arm, then ``e + 1``: one JSONL per arm (resumed: episodes already there are kept)."""
    recs: dict[str, list[dict]] = {}
    files = {}
    stack = contextlib.ExitStack()
    for arm in arms:
        path = out_for(arm.name)
        old = []
        if os.path.exists(path):
            with open(path) as f:
                old = [json.loads(l) for l in f if l.strip()]
        if len(old) > episodes:  # rewriting it with fewer would drop measured episodes without a word
            stack.close()
            raise ResultsError(f"{path} holds {len(old)} episodes, more than --episodes {episodes}: give at "
                               f"least {len(old)}, or another --out-dir")
        recs[arm.name] = old
        # the file's lock held for the run (one writer at a time), then its kept records written back
        files[arm.name] = stack.enter_context(output_file(path, overwrite=True, what=f"arm {arm.name}"))
        for r in recs[arm.name]:
            files[arm.name].write(json.dumps(r) + "\n")
    try:
        for ep in range(episodes):
            for arm in arms:
                if ep < len(recs[arm.name]):
                    continue
                rec = arm.episode(ep)
                rec["arm"] = arm.name
                recs[arm.name].append(rec)
                files[arm.name].write(json.dumps(rec) + "\n")
                files[arm.name].flush()
            print(f"  episode {ep + 1}/{episodes}: " + ", ".join(
                f"{a.name} {summary(recs[a.name])['mean']:.2f}" for a in arms), flush=True)
    finally:
        stack.close()
    return recs


def print_table(title: str, recs: dict[str, list[dict]], refs: list[tuple] = ()) -> None:
    print(f"\n{title}")
    print("| planner | discounted return ± s.e. | N | steps | simulations / decision | s / decision |")
    print("|---|---|---|---|---|---|")
    for name, rs in recs.items():
        s = summary(rs)
        print(f"| {name} | {s['mean']:.2f} ± {s['se']:.2f} | {s['N']} | {s['steps']:.1f} | "
              f"{s['sims_per_decision']:,.0f} | {s['seconds_per_decision']:.3f} |")
    for name, (m, se, where) in refs:
        print(f"| {name} ({where}) | {m:.2f}{f' ± {se:.2f}' if se else ''} | — | — | — | — |")


def _slug(x) -> str:
    return str(x).replace(".", "p").replace(" ", "")


# --------------------------------------------------------------------------------------------------
# problems
# --------------------------------------------------------------------------------------------------
def tiger(a) -> dict:
    """Our POMCP and pomdp-py's on Tiger at equal simulations per decision (and AcT for reference); pomdp-py's
    is left out where ``--planners`` does not name ``pomdp-py-pomcp``."""
    import problems
    budget = ["--sims", str(a.sims)]
    common = ["--pomdp", a.file, "--seed", str(a.seed), "--max-steps", str(a.max_steps), "--threads", "1"]
    arms = [TorchactArm("pomcp", common + ["--planner", "pomcp", *budget])]
    if a.with_act:
        arms.append(TorchactArm("act-sophisticated", common + ["--search", "sophisticated", *budget]))
    depth = arms[0].built.config.max_depth
    if "pomdp-py-pomcp" in a.planners.split(",") and have("pomdp_py"):
        prob = problems.make("pomdp", file=a.file)
        pl = arms[0].built.planner
        # pomdp-py's leaf is one sampled rollout: the c our rule gives a rollout leaf (exploration "bound")
        c = exploration_constant(pl.sim, dataclasses.replace(pl.config, exploration="bound"))
        arms.append(PomdpPyArm("pomdp-py-pomcp", prob, TigerAdapter(prob, a.particles), sims=a.sims, seconds=None,
                               max_depth=depth, discount=prob.env.discount, c=c, max_steps=a.max_steps,
                               seed0=a.seed, reuse=pl.config.reuse))
    elif "pomdp-py-pomcp" in a.planners.split(","):
        print("pomdp-py is not installed (pip install 'torchact[peers]'): skipping pomdp-py's POMCP")
    print(f"Tiger ({a.file}), {a.sims} simulations per decision, depth {depth}, {a.max_steps} steps, "
          f"{a.episodes} episodes, interleaved")
    recs = run_interleaved(arms, a.episodes, lambda n: os.path.join(a.out_dir, f"peers_tiger_{a.sims}sims_{n}.jsonl"))
    print_table(f"Tiger, {a.sims} simulations per decision", recs)
    if "pomdp-py-pomcp" in recs:
        s1, s2 = summary(recs["pomcp"]), summary(recs["pomdp-py-pomcp"])
        z = (s1["mean"] - s2["mean"]) / math.sqrt(s1["se"] ** 2 + s2["se"] ** 2) if s1["N"] > 1 else math.nan
        print(f"our POMCP - pomdp-py's: {s1['mean'] - s2['mean']:+.2f} ({z:+.2f} s.e. of the difference)")
    return recs


ACT_ARMS = {"act": ["--search", "paper"], "act-sophisticated": ["--search", "sophisticated"],
            "fe": ["--planner", "fe", "--search", "paper"], "pomcp": ["--planner", "pomcp"]}
#: RockSample's arms: the above and the sophisticated search on the task's own reward (issue 22's figure rows,
#: every other setting at its default; docs/rocksample.md)
RS_ARMS = {**ACT_ARMS, "act-sophisticated-task": ["--search", "sophisticated", "--preferences", "task"]}


def tmaze(a) -> dict:
    """AcT (paper), AcT (sophisticated), FE and our POMCP on the T-maze (pomdp-py has no T-maze model)."""
    budget = ["--seconds", str(a.seconds)] if a.seconds else ["--sims", str(a.sims)]
    common = ["tmaze", "--seed", str(a.seed), "--threads", "1", *budget]
    want = [n for n in a.planners.split(",") if n in ACT_ARMS]
    arms = [TorchactArm(n, common + ACT_ARMS[n]) for n in want]
    print("pomdp-py has no T-maze model: its POMCP is not run here")
    b = f"{a.seconds}s" if a.seconds else f"{a.sims}sims"
    recs = run_interleaved(arms, a.episodes, lambda n: os.path.join(a.out_dir, f"peers_tmaze_{_slug(b)}_{n}.jsonl"))
    print_table(f"T-maze, {b} per decision", recs)
    return recs


def rocksample(a) -> dict:
    """AcT (paper), AcT (sophisticated), FE, our POMCP and pomdp-py's POMCP on RS(n,k) at equal wall time."""
    import problems
    lay = ["--n", str(a.n), "--k", str(a.k)] + (["--layout", "random", "--layout-seed", str(a.layout_seed)]
                                                if a.layout == "random" else [])
    budget = ["--seconds", str(a.seconds)] if a.seconds else ["--sims", str(a.sims)]
    common = ["rocksample", *lay, "--heuristic", "--seed", str(a.seed), "--threads", "1", *budget]
    if a.max_steps:
        common += ["--max-steps", str(a.max_steps)]
    want = a.planners.split(",")
    arms = [TorchactArm(n, common + RS_ARMS[n]) for n in want if n in RS_ARMS]
    if "pomdp-py-pomcp" in want:
        if have("pomdp_py"):
            prob = problems.make("rocksample", n=a.n, k=a.k, layout=a.layout, layout_seed=a.layout_seed)
            ref = arms[0].built if arms else None
            depth = ref.config.max_depth if ref else 18
            steps = ref.max_steps if ref else prob.max_steps
            from torchact.pomcp import POMCPConfig, Simulator, reward_model
            cfg = POMCPConfig(discount=prob.env.discount, max_depth=depth, exploration="bound")
            c = exploration_constant(Simulator(prob.model, reward_model(prob)), cfg)   # our c over a rollout leaf
            arms.append(PomdpPyArm("pomdp-py-pomcp", prob, RockSampleAdapter(prob, a.particles),
                                   sims=None if a.seconds else a.sims, seconds=a.seconds, max_depth=depth,
                                   discount=prob.env.discount, c=c, max_steps=steps, seed0=a.seed,
                                   reuse=cfg.reuse))
        else:
            print("pomdp-py is not installed (pip install 'torchact[peers]'): skipping pomdp-py's POMCP")
    b = f"{a.seconds}s" if a.seconds else f"{a.sims}sims"
    print(f"RockSample({a.n},{a.k}) {a.layout} layout, {b} per decision, {a.episodes} episodes, interleaved: "
          + ", ".join(x.name for x in arms))
    recs = run_interleaved(arms, a.episodes,
                           lambda n: os.path.join(a.out_dir, f"peers_rs{a.n}{a.k}_{_slug(b)}_{n}.jsonl"))
    refs = [(p, REFERENCES[(p, (a.n, a.k))]) for p in ("DESPOT", "SARSOP") if (p, (a.n, a.k)) in REFERENCES]
    print_table(f"RockSample({a.n},{a.k}), {b} per decision", recs, refs)
    return recs


# --------------------------------------------------------------------------------------------------
# pymdp timing on the T-maze
# --------------------------------------------------------------------------------------------------
_PYMDP_CHILD = r"""
import sys, time, json
import numpy as np
from pymdp.legacy import utils
from pymdp.legacy.agent import Agent
import problems
H, kind = int(sys.argv[1]), sys.argv[2]
m = problems.make("tmaze").model
from torchact.pymdp_io import to_pymdp
d = to_pymdp(m)
A = utils.obj_array_from_list([np.asarray(x) for x in d["A"]])
B = utils.obj_array_from_list([np.asarray(x) for x in d["B"]])
C = utils.obj_array_from_list([np.asarray(x) for x in d["C"]])
D = utils.obj_array_from_list([np.asarray(x) for x in d["D"]])
kw = dict(policy_len=H) if kind == "exhaustive" else dict(policy_len=1, sophisticated=True, si_horizon=H)
agent = Agent(A=A, B=B, C=C, D=D, gamma=1.0, **kw)
agent.infer_states([0])
t0 = time.perf_counter()
agent.infer_policies()
print(json.dumps({"seconds": time.perf_counter() - t0}))
"""


def pymdp_timing(a) -> list[dict]:
    if a.out_dir:  # before the timings, not after them
        check_output(os.path.join(a.out_dir, "peers_pymdp_tmaze.json"), overwrite=getattr(a, "overwrite", False))
    """pymdp's exhaustive policy evaluation and sophisticated-inference search on the T-maze at horizons H,
    each call in a child process with a time limit, next to our exact sophisticated search (tmaze_exact)."""
    from benchmarks.tmaze_exact import exact_time
    rows = []
    ok = have("pymdp")
    if not ok:
        print("pymdp is not installed (pip install 'torchact[peers]'): skipping pymdp's timings")
    print("| H | ours: exact sophisticated search (s) | pymdp exhaustive (s) | ratio | pymdp SI tree search (s) | ratio |")
    print("|---|---|---|---|---|---|")
    for H in [int(x) for x in a.horizons.split(",")]:
        ours = exact_time(H, repeats=1)
        row = {"H": H, "ours": ours}
        cells = []
        for kind in ("exhaustive", "sophisticated"):
            v = None
            if ok:
                env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
                try:
                    p = subprocess.run([sys.executable, "-c", _PYMDP_CHILD, str(H), kind], capture_output=True,
                                       text=True, timeout=a.limit, env=env)
                    if p.returncode == 0:
                        v = json.loads(p.stdout.strip().splitlines()[-1])["seconds"]
                    else:
                        v = "error: " + (p.stderr.strip().splitlines() or ["?"])[-1][:80]
                except subprocess.TimeoutExpired:
                    v = f"> {a.limit:g}"
            row[kind] = v
            if isinstance(v, float):
                cells += [f"{v:.3f}", f"{v / ours:,.1f}x"]
            elif isinstance(v, str) and v.startswith(">"):
                cells += [v, f"> {a.limit / ours:,.0f}x"]
            else:
                cells += [str(v or "skipped"), "—"]
        print(f"| {H} | {ours:.3f} | " + " | ".join(cells) + " |", flush=True)
        rows.append(row)
    if a.out_dir:
        with output_file(os.path.join(a.out_dir, "peers_pymdp_tmaze.json"), overwrite=True) as f:  # checked above
            json.dump({"limit_s": a.limit, "rows": rows}, f, indent=1)
    return rows


# --------------------------------------------------------------------------------------------------
# the figure
# --------------------------------------------------------------------------------------------------
def plot(a) -> Optional[str]:
    """Return against time per decision on RS(n,k), one line per planner (error bars: s.e.), from the JSONL."""
    import glob
    import re

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    pts: dict[str, list] = {}
    for path in sorted(glob.glob(os.path.join(a.out_dir, f"peers_rs{a.n}{a.k}_*s_*.jsonl"))):
        m = re.match(rf"peers_rs{a.n}{a.k}_([0-9p]+)s_(.+)\.jsonl$", os.path.basename(path))
        if not m:
            continue
        t = float(m.group(1).replace("p", "."))
        with open(path) as f:
            recs = [json.loads(l) for l in f if l.strip()]
        if len(recs) > 1:
            s = summary(recs)
            pts.setdefault(m.group(2), []).append((t, s["mean"], s["se"], s["N"]))
    if not pts:
        print("no RockSample JSONL to plot")
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ax.set_xscale("log")
    for name, p in sorted(pts.items()):
        p.sort()
        ax.errorbar([x[0] for x in p], [x[1] for x in p], yerr=[x[2] for x in p], marker="o", capsize=3,
                    label=f"{name} (N = {', '.join(str(x[3]) for x in p)})")
    for (name, nk), (m, se, _) in REFERENCES.items():
        if nk == (a.n, a.k):
            ax.axhline(m, ls="--", lw=0.8, color="grey")
            ax.text(0.01, m, f"{name} {m} (published)", va="bottom", fontsize=7, color="grey",
                    transform=ax.get_yaxis_transform())
    ax.set_xlabel("seconds per decision")
    ax.set_ylabel("mean discounted return ± s.e.")
    ax.set_title(f"RockSample({a.n},{a.k})")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = os.path.join(a.out_dir, f"peers_rocksample_{a.n}{a.k}.png")
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    return out


def tiny(a) -> None:
    """Every part end to end with tiny settings (the fast test)."""
    base = dict(out_dir=a.out_dir, seed=0, particles=100)
    tiger(argparse.Namespace(**base, file=TIGER, sims=20, episodes=2, max_steps=3, with_act=True,
                           planners="pomcp,pomdp-py-pomcp"))
    tmaze(argparse.Namespace(**base, seconds=None, sims=4, episodes=2, planners="act,pomcp"))
    rocksample(argparse.Namespace(**base, n=3, k=2, layout="random", layout_seed=0, seconds=None, sims=10,
                                  episodes=2, max_steps=4, planners="act,act-sophisticated,act-sophisticated-task,fe,pomcp,pomdp-py-pomcp"))
    pymdp_timing(argparse.Namespace(out_dir=a.out_dir, horizons="1", limit=60))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("tiger", "tmaze", "rocksample", "pymdp", "plot", "tiny"))
    ap.add_argument("--out-dir", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--overwrite", action="store_true", help="pymdp: replace an existing peers_pymdp_tmaze.json")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sims", type=int, default=500, help="simulations per decision (tiger; rocksample without --seconds)")
    ap.add_argument("--seconds", type=float, default=None, help="rocksample: wall time per decision")
    ap.add_argument("--particles", type=int, default=1000, help="pomdp-py's particles")
    ap.add_argument("--file", default=TIGER)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--with-act", action="store_true", help="tiger: AcT (sophisticated) beside the POMCPs")
    ap.add_argument("--n", type=int, default=7)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--layout", default="standard", choices=("standard", "random"))
    ap.add_argument("--layout-seed", type=int, default=0)
    ap.add_argument("--planners", default="act,act-sophisticated,act-sophisticated-task,fe,pomcp,pomdp-py-pomcp")
    ap.add_argument("--horizons", default="4,5,6,7,8")
    ap.add_argument("--limit", type=float, default=120.0, help="pymdp: seconds per call before it is stopped")
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)  # as the runner's --threads 1: on a loaded 2-core machine 2 threads are far slower
    os.makedirs(a.out_dir, exist_ok=True)
    if a.what == "tiger":
        a.max_steps = a.max_steps or 20
        tiger(a)
    elif a.what == "rocksample":
        rocksample(a)
    elif a.what == "tmaze":
        tmaze(a)
    elif a.what == "pymdp":
        pymdp_timing(a)
    elif a.what == "plot":
        plot(a)
    else:
        tiny(a)


if __name__ == "__main__":
    main()
