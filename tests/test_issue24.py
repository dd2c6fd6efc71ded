"""Issue 24: nothing lost when two runs meet, memory bounded by what is used, no traceback left.

Each test names the defect of the issue it holds (docs/running.md has the probe table).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import problems
from torchact import SearchConfig, search
from torchact.config import sidecar_path
from torchact.efe import kept_by_mass, outcome_branches, propagate
from torchact.results import lock_file
from torchact.run import main
from torchact.search_base import MEMORY_STOP, search_memory_budget
from torchact.sophisticated import exhaustive_q, horizon_weights
from torchact.tree import INITIAL_NODES

from test_reliability import FAST, usage_error  # noqa: E402  (the probes' one-error-line check)



def _tensors_bytes(tree) -> int:
    """What a tree's tensors hold, counted tensor by tensor."""
    out = 0
    for v in vars(tree).values():
        for t in (v if isinstance(v, list) else [v]):
            if isinstance(t, torch.Tensor):
                out += t.numel() * t.element_size()
    return out


# ---------------------------------------------------------------------------------------------------
# 1. one writer per results file
# ---------------------------------------------------------------------------------------------------
def test_a_second_writer_is_refused_naming_the_holder_and_touches_nothing(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    assert main([*FAST, "--episodes", "2", "--out", str(out)]) == 0
    side = Path(sidecar_path(str(out)))
    before, side_before = out.read_bytes(), side.read_bytes()
    fd = lock_file(str(out))  # another run holds the file (a flock of another open file: what a process holds)
    try:
        for extra in (["--episodes", "4", "--resume"], ["--episodes", "2", "--overwrite", "--seed", "7"]):
            msg = usage_error([*FAST, "--out", str(out), *extra], capsys)
            assert f"is being written by process {os.getpid()}" in msg, msg
        assert out.read_bytes() == before and side.read_bytes() == side_before
    finally:
        os.close(fd)
    assert main([*FAST, "--episodes", "4", "--out", str(out), "--resume"]) == 0  # the lock is gone with its holder
    assert [json.loads(x)["episode"] for x in out.read_text().splitlines()] == [0, 1, 2, 3]


def test_an_unrelated_sidecar_is_not_replaced(tmp_path, capsys):
    out = tmp_path / "new.jsonl"
    side = Path(sidecar_path(str(out)))
    side.write_text('{"mine": true}\n')
    msg = usage_error([*FAST, "--episodes", "1", "--out", str(out)], capsys)
    assert "exists (a resolved config without its results file" in msg
    assert side.read_text() == '{"mine": true}\n' and not out.exists()
    assert main([*FAST, "--episodes", "1", "--out", str(out), "--overwrite"]) == 0
    assert json.loads(side.read_text())["problem"] == "tmaze"


def test_reproduce_does_not_replace_a_tracked_result_without_out_or_overwrite(tmp_path, monkeypatch, capsys):
    from torchact.reproduce import open_output, run
    from torchact.results import ResultsError

    monkeypatch.chdir(tmp_path)
    target = tmp_path / "fig.json"
    target.write_text("50 seeds\n")
    import torchact.reproduce as rep

    monkeypatch.setitem(rep._REPLACE, "ok", False)
    with pytest.raises(ResultsError, match="exists \\(a tracked result\\); give --out DIR"):
        open_output(str(target))
    assert target.read_text() == "50 seeds\n"
    # a bad option of an experiment: one error line, status 2
    assert run("rocksample", ["--sizes", "abc"]) == 2
    assert run("rocksample", ["--sizes", "30x14"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 2 and "14745600 joint states" in err


# ---------------------------------------------------------------------------------------------------
# 2. trees that grow with use, bounded by the real bytes
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_the_tree_starts_small_and_counts_its_real_bytes(kind):
    m = problems.make("tmaze").model
    cfg = SearchConfig(search=kind, simulations=10 ** 9, seconds=0.2, batch=16)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    t = res.tree
    assert res.stats["tree_bytes"] == t.nbytes == _tensors_bytes(t)
    n = t.num_nodes
    cap = t.capacity if kind == "paper" else t.node_capacity
    assert cap <= 2 * (n + 1 + 16 * m.num_actions) + 4 * INITIAL_NODES + 16  # geometric, never by the 10^9 cap
    assert "stopped" not in res.stats


@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_a_tree_at_its_memory_budget_stops_the_search_and_says_so(kind, monkeypatch):
    # the sophisticated search's whole T-maze tree (equal beliefs shared, issue 22) fits in 300 KiB: it is solved
    # before the budget, so its budget here is one the whole tree does not fit in; shared across depths too
    # (share_depths) the T-maze's belief graph closes at 20 edges, so the tree that grows is the unshared one
    kib = 300 if kind == "paper" else 100
    monkeypatch.setenv("TORCHACT_SEARCH_MEMORY", f"{kib}K")
    assert search_memory_budget() == kib * 1024
    m = problems.make("tmaze").model
    cfg = SearchConfig(search=kind, simulations=10 ** 9, batch=16, share_depths=False)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.stats["stopped"] == MEMORY_STOP
    assert res.tree.nbytes <= kib * 1024 and res.stats["simulations"] > 50
    assert abs(float(res.policy.sum()) - 1) < 1e-9


def test_a_sparse_belief_is_counted_at_its_width():
    p = problems.make("rocksample", n=5, k=8, layout="random", layout_seed=0)  # 25 x 256 = 6400 joint states: stored sparse
    m = p.model
    assert not m.dense[0]
    res = search(m, m.initial_belief(), config=SearchConfig(simulations=40, batch=8),
                 generator=torch.Generator().manual_seed(0))
    t = res.tree
    width = t.belief_val[0].shape[1]
    assert width == 256  # the rocks' 2^8 configurations
    assert t.row_bytes() >= width * 16 and t.nbytes == _tensors_bytes(t)


def test_the_cli_reports_memory_stops_in_the_record_and_the_summary(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCHACT_SEARCH_MEMORY", "60K")  # the whole sophisticated T-maze tree fits in 100K
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--sims", str(10 ** 9), "--episodes", "1", "--max-steps", "1", "--no-share-depths",
                 "--out", str(out)]) == 0  # shared across depths, the T-maze's graph closes at 20 edges
    rec = json.loads(out.read_text())
    assert rec["memory_stops"] == 1
    assert "1 decisions stopped at the memory budget" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------
# 3. outcome spaces checked before enumeration
# ---------------------------------------------------------------------------------------------------
def test_a_huge_outcome_space_is_one_error_line(tmp_path, capsys):
    f = tmp_path / "big.pomdp"
    f.write_text("discount: 0.9\nvalues: reward\nstates: 20000\nactions: 2\nobservations: 20000\n"
                 "T: * identity\nO: * identity\nR: * : * : * : * 1\n")
    msg = usage_error(["--pomdp", str(f), "--episodes", "1", "--quiet"], capsys)
    assert "20000 outcomes x 20000 belief entries per edge" in msg and "--search paper" in msg, msg


# ---------------------------------------------------------------------------------------------------
# 4. a mass threshold
# ---------------------------------------------------------------------------------------------------
def test_the_threshold_keeps_the_most_probable_outcomes_up_to_the_mass():
    P = torch.tensor([0.5, 0.3, 0.2, 0.0005, 0.9995, 0.0008, 0.0008, 0.0008, 0.9976], dtype=torch.float64)
    row = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    assert kept_by_mass(P, row, 3, 1e-3).tolist() == [True, True, True, False, True, True, True, False, True]
    # a near-uniform modality of 1,500 outcomes: the per-outcome threshold kept 1 and dropped 99.9 % of the mass
    P = torch.full((1500,), 1 / 1500, dtype=torch.float64)
    keep = kept_by_mass(P, torch.zeros(1500, dtype=torch.long), 1, 1e-3)
    assert 1 - float(P[keep].sum()) <= 1e-3 and int(keep.sum()) == 1499


def test_dropped_mass_is_at_most_the_threshold_and_q_is_near_the_unthresholded_recursion():
    m = problems.make("tmaze").model
    b = m.initial_belief()
    U = m.num_actions
    x = propagate(m, b.select(torch.zeros(U, dtype=torch.long)), torch.arange(U))
    ob = outcome_branches(m, x, torch.arange(U), 0.2)
    assert (ob.dropped <= 0.2 + 1e-12).all()
    base = dict(search="sophisticated", delta=0.9, epsilon=0.9 ** 2 + 1e-12)
    q_thr = exhaustive_q(m, b, SearchConfig(**base, outcome_threshold=0.05))
    q_all = exhaustive_q(m, b, SearchConfig(**base, outcome_threshold=1e-15))
    # with every P(o) of the T-maze above 0.05 of its edge's mass there is nothing to drop below 5 %
    assert torch.allclose(q_thr, q_all, atol=1e-12)
    q_big = exhaustive_q(m, b, SearchConfig(**base, outcome_threshold=0.3))
    assert torch.isfinite(q_big).all()


def test_the_run_reports_the_dropped_mass(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--search", "sophisticated", "--sims", "20", "--episodes", "1", "--out", str(out),
                 "--outcome-threshold", "0.3"]) == 0
    rec = json.loads(out.read_text())
    assert 0 < rec["dropped_mass"] <= 0.3
    assert "outcome mass dropped <=" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------
# 5. horizon weights in closed form
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delta, dmax", [(0.95, 18), (0.9, 5), (1.0, 4), (0.5, 1), (0.99999, 91629)])
def test_horizon_weights_closed_form(delta, dmax):
    h = horizon_weights(delta, dmax)
    d = np.arange(dmax + 1)
    ref = (dmax - d).astype(float) if delta == 1 else (1 - delta ** (dmax - d)) / (1 - delta)
    assert h[-1] == 0 and np.allclose(h, ref, rtol=1e-9, atol=0)
    if dmax < 100:  # the former O(d_max^2) sums, to the bit
        assert (h == np.array([sum(delta ** j for j in range(dmax - k)) for k in range(dmax + 1)])).all()


# ---------------------------------------------------------------------------------------------------
# 6. tracebacks become one error line
# ---------------------------------------------------------------------------------------------------
def test_a_float32_root_belief_is_a_clear_error():
    from torchact import Belief, ModelError

    m = problems.make("tmaze").model
    b = m.initial_belief()
    b32 = Belief([v.to(torch.float32) for v in b.val], b.idx)
    with pytest.raises(ModelError, match="dtype torch.float32, the model's is torch.float64"):
        search(m, b32, config=SearchConfig(simulations=8), generator=torch.Generator().manual_seed(0))


def test_an_episode_that_fails_mid_run_is_one_error_line_and_keeps_the_episodes_before(tmp_path, capsys,
                                                                                       monkeypatch):
    import torchact.run as run_mod

    real = run_mod.run_one

    def flaky(config, built, episode, **kw):
        if episode == 2:
            raise ValueError("evaluator returned a non-finite G\nsecond line")
        return real(config, built, episode, **kw)

    monkeypatch.setattr(run_mod, "run_one", flaky)
    out = tmp_path / "r.jsonl"
    capsys.readouterr()
    assert main([*FAST, "--episodes", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 1
    assert "the 2 before it are kept: ValueError: evaluator returned a non-finite G" in err
    assert len(out.read_text().splitlines()) == 2


def test_a_summary_of_no_episodes_prints_no_nan():
    from torchact.run import format_summary, summarise

    assert format_summary(summarise([])) == "summary: 0 episodes"


def test_pomcp_particles_falls_back_to_the_exact_belief_when_its_particles_run_out():
    from torchact.pomcp import POMCPConfig, POMCPPlanner

    p = problems.make("tmaze")
    planner = POMCPPlanner(p, POMCPConfig(simulations=16, root="particles", particles=20))
    hows = {}
    for o in range(p.model.modalities[0].size):  # after go-left, most outcomes are impossible for every particle
        planner.reset(0)
        hows[o] = planner.observe(1, [o])
    starved = [o for o, h in hows.items() if h == "exact"]
    assert starved and any(h != "exact" for h in hows.values()), hows
    planner.reset(0)
    assert planner.observe(1, [starved[0]]) == "exact" and planner.exact_since == 1 and planner.particles is None
    res = planner.plan(p.model.initial_belief(), generator=torch.Generator().manual_seed(0))  # the exact belief
    assert 0 <= res.action < p.model.num_actions and res.stats["simulations"] == 16
    assert planner.observe(0, [0]) == "exact"  # stays on the exact belief for the episode
    planner.reset(1)
    assert planner.exact_since is None and len(planner.particles) == 20


def test_a_toml_with_a_5000_digit_integer_is_one_error_line(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("sims = " + "9" * 5000 + "\n")
    msg = usage_error([*FAST, "--config", str(cfg)], capsys)
    assert "holds a value that cannot be read: Exceeds the limit (4300 digits)" in msg, msg


@pytest.mark.parametrize("argv, message", [
    (["--problem-module", "DIR"], "is a directory; give the Python file (FILE.py)"),
    (["--evaluator", "amortised:DIR"], "is a directory; give the checkpoint file"),
])
def test_a_directory_is_not_reported_as_missing(tmp_path, capsys, argv, message):
    argv = [str(tmp_path) if a == "DIR" else a.replace("DIR", str(tmp_path)) for a in argv]
    msg = usage_error([*FAST, *argv], capsys)
    assert message in msg and "does not exist" not in msg, msg
