"""Issue 25: a problem of one's own works the first time: a config file's ``problem`` / ``problem-module``
keys, POMCP on a plugin through its reward hook (and on any pre-action modality), and the small items
(--log-images without matplotlib, where a twice-registered problem came from, POMCP's own config printed,
typed sweep values and a problem's info() metric in the sweep summary)."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import problems
from torchact import Factor, GenerativeModel, Modality, Transition
from torchact.pomcp import POMCPConfig, POMCPPlanner, reward_model
from torchact.run import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEY_DOOR = os.path.join(ROOT, "examples", "key_door.py")
HINT_BANDIT = os.path.join(ROOT, "examples", "hint_bandit.py")


def _lines(p) -> list[dict]:
    return [json.loads(x) for x in open(p).read().splitlines()]


# ---------------------------------------------------------------------------------------------------
# 1. a config file's problem and problem-module keys
# ---------------------------------------------------------------------------------------------------
def test_config_file_problem_and_its_options(tmp_path):
    """``problem = "rocksample"`` with a ``[rocksample]`` table runs RockSample with those options (was: the
    default problem's keys, "unknown key 'n'")."""
    cfg = tmp_path / "rs.toml"
    cfg.write_text('problem = "rocksample"\nepisodes = 1\nmax-steps = 2\nsims = 5\n\n'
                   '[rocksample]\nn = 3\nk = 2\nlayout = "random"\n')
    out = tmp_path / "r.jsonl"
    assert main(["--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    side = json.loads((tmp_path / "r.jsonl.config.json").read_text())
    assert side["problem"] == "rocksample"
    assert side["problem_options"]["n"] == 3 and side["problem_options"]["k"] == 2
    assert len(_lines(out)) == 1


def test_config_file_names_a_plugin_and_its_module(tmp_path):
    """A plugin named in the file, its module given by the file's ``problem-module`` key (relative to the
    current directory, as the flag's path), its options in its table: the run is the plugin's."""
    cfg = tmp_path / "kd.toml"
    cfg.write_text(f'problem = "key-door"\nproblem-module = "{os.path.relpath(KEY_DOOR)}"\nplanner = "pomcp"\n'
                   f'sims = 50\nepisodes = 2\nmax-steps = 3\n\n[key-door]\nutility = 2.5\n')
    out = tmp_path / "r.jsonl"
    assert main(["--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    side = json.loads((tmp_path / "r.jsonl.config.json").read_text())
    assert side["problem"] == "key-door" and side["planner"] == "pomcp"
    assert side["problem_options"] == {"utility": 2.5}
    recs = _lines(out)
    assert len(recs) == 2 and all(r["key"] in ("at-1", "at-3") for r in recs)   # the plugin's info()


def test_config_file_problem_is_overridden_by_the_command_line(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('problem = "key-door"\nsims = 5\nepisodes = 1\n')
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--config", str(cfg), "--out", str(out), "--quiet", "--problem-module", KEY_DOOR]) == 0
    assert json.loads((tmp_path / "r.jsonl.config.json").read_text())["problem"] == "tmaze"


def test_from_toml_loads_the_files_plugin(tmp_path):
    from torchact.config import RunConfig

    cfg = tmp_path / "kd.toml"
    cfg.write_text(f'problem = "key-door"\nproblem-module = "{KEY_DOOR}"\n[key-door]\nutility = 1.5\n')
    c = RunConfig.from_toml(str(cfg))
    assert c.problem == "key-door" and c.problem_options == {"utility": 1.5} and c.problem_module == KEY_DOOR


# ---------------------------------------------------------------------------------------------------
# 2. POMCP on every problem: a plugin's reward hook; ln C of any pre-action modality
# ---------------------------------------------------------------------------------------------------
def test_pomcp_runs_a_plugin_through_its_reward_hook():
    """The key-and-door plugin (three factors, one whose transition reads the other two): POMCP plans for its
    +1 through the door (its reward hook, not ln C), and at 1,000 simulations gets out in every seeded
    episode, within 12 steps (the shortest plans take 6 and 8). On the runner's belief, the exact joint one
    (``choose_belief``): on the mean-field belief a failed pick-up leaves the key's marginal where it was, so
    retrying it is what that belief recommends (docs/tutorial.md, docs/peers.md section 3b)."""
    import dataclasses

    from torchact.joint import choose_belief, joint_model
    problems.load_problem_module(KEY_DOOR)
    prob = problems.make("key-door")
    assert choose_belief(prob.model, None, prefer=prob.belief) == "joint"
    prob = dataclasses.replace(prob, model=joint_model(prob.model))
    r = reward_model(prob)
    assert r.source.startswith("key-door") and r.obs == [[0.0] * 5 + [1.0], None]
    from torchact.agent import run_episode
    planner = POMCPPlanner(prob, POMCPConfig(simulations=1000, discount=0.9, max_depth=9))
    for seed in range(4):
        rec = run_episode(prob.env, prob.model, planner, seed=seed, max_steps=30)
        assert rec.rewards[-1] == 1.0 and rec.info["out"] and len(rec.actions) <= 12, (seed, rec.actions)
        assert rec.actions[-1] == "open" and "pick-up" in rec.actions


def test_preference_reward_of_a_pre_action_modality_on_any_parents():
    """The ln C fallback has no condition on the modalities: a pre-action modality on the factors (1, 0),
    neither all of them in order nor one alone, gives ``E[ln C | s, a]`` read on each joint state's parents."""
    rng = np.random.default_rng(0)
    A = rng.dirichlet(np.ones(3), size=(2, 4, 2)).transpose(0, 3, 1, 2)       # [U, O, S_1, S_0]
    model = GenerativeModel(
        factors=[Factor("x", 2), Factor("y", 4), Factor("z", 3)], actions=["a", "b"],
        transitions=[Transition(0, np.stack([np.eye(2)] * 2)), Transition(1, np.eye(4)), Transition(2, np.eye(3))],
        modalities=[Modality("see", 2, np.eye(2), parents=(0,)),
                    Modality("outcome", 3, A, parents=(1, 0), C=[0.0, 1.0, -2.0], pre_action=True)],
        D=[[0.5, 0.5], np.ones(4) / 4, np.ones(3) / 3])
    prob = problems.Problem("t", env=None, model=model)
    r = reward_model(prob)
    lnc = model.lnC[1].numpy()
    for a in range(2):
        for j in range(model.num_states):
            x, y = j // 12, (j // 3) % 4                                        # C order over (x, y, z)
            assert r.sa[a][j] == pytest.approx(float(A[a, :, y, x] @ lnc), abs=1e-6)
    assert r.obs[0] == model.lnC[0].tolist() and r.obs[1] is None
    res = POMCPPlanner(prob, POMCPConfig(simulations=30, max_depth=3)).plan(
        model.initial_belief(), generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 30


# ---------------------------------------------------------------------------------------------------
# 6. the small items
# ---------------------------------------------------------------------------------------------------
def test_log_images_without_matplotlib_is_a_one_line_error_before_the_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)                      # import matplotlib fails
    out = tmp_path / "r.jsonl"
    with pytest.raises(SystemExit) as e:
        main(["tmaze", "--sims", "5", "--logdir", str(tmp_path / "tb"), "--log-images", "1", "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("error: --log-images needs matplotlib: pip install 'torchact[plots]'")
    assert not out.exists() and not (tmp_path / "r.jsonl.config.json").exists()


def test_pomcp_runs_print_pomcps_own_config(tmp_path, capsys):
    assert main(["--pomdp", os.path.join(ROOT, "examples", "tiger.pomdp"), "--planner", "pomcp", "--sims", "20",
                 "--max-steps", "2"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("planner pomcp"))
    assert "POMCPConfig(simulations=20" in line and "SearchConfig" not in line and "evaluator" not in line
    assert main(["tmaze", "--sims", "5", "--max-steps", "1"]) == 0
    assert "evaluator exact, SearchConfig(" in capsys.readouterr().out                # AcT: as before


def test_a_problem_registered_twice_says_where_each_came_from(tmp_path):
    """An installed entry point and a --problem-module file that register the same name: the error names
    the entry point (and its distribution) and the file."""
    pkg = tmp_path / "site"
    pkg.mkdir()
    (pkg / "lamp_plugin.py").write_text(open(os.path.join(ROOT, "examples", "problem_template.py")).read())
    dist = pkg / "lamp_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: lamp-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[torchact.problems]\nmy-problem = lamp_plugin\n")
    copy = tmp_path / "my_copy.py"
    copy.write_text(open(os.path.join(ROOT, "examples", "problem_template.py")).read())
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(pkg), ROOT])}
    env.pop("TORCHACT_PROBLEM_MODULES", None)
    p = subprocess.run([sys.executable, "-m", "torchact.run", "my-problem", "--problem-module", str(copy),
                        "--quiet"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()[-1]
    assert "problem 'my-problem' is registered twice" in err
    assert "entry point 'my-problem' = 'lamp_plugin' of distribution 'lamp-plugin'" in err
    assert f"--problem-module {copy.resolve()}" in err and "Traceback" not in p.stderr


def test_sweep_values_are_typed_and_the_summary_shows_an_info_metric(tmp_path):
    from torchact.sweep import main as sweep

    d = tmp_path / "s"
    assert sweep(["key-door", "--problem-module", KEY_DOOR, "--episodes", "2",
                  "--max-steps", "12", "--grid", "sims=20,300", "utility=3", "greedy=true", "--metric", "out",
                  "--out-dir", str(d), "--quiet", "--no-plot"]) == 0
    summary = json.loads((d / "summary.json").read_text())
    rows = summary["rows"]
    assert [(r["sims"], r["utility"], r["greedy"]) for r in rows] == [(20, 3.0, True), (300, 3.0, True)]
    for r in rows:
        recs = _lines(d / r["file"])
        assert r["out_mean"] == pytest.approx(sum(x["out"] for x in recs) / len(recs))
        side = json.loads((d / (r["file"] + ".config.json")).read_text())
        assert side["sweep"]["point"] == {"sims": r["sims"], "utility": 3.0, "greedy": True}
    assert "out_mean" in next(csv.reader((d / "summary.csv").open()))
    assert sorted(os.listdir(d))[0] == "key-door__sims=20__utility=3__greedy=true.jsonl"  # names as written


def test_sweep_metric_must_be_an_info_key(tmp_path, capsys):
    from torchact.sweep import main as sweep

    with pytest.raises(SystemExit) as e:
        sweep(["tmaze", "--episodes", "1", "--grid", "sims=5", "--metric", "nope", "--out-dir", str(tmp_path / "s")])
    assert e.value.code == 2
    assert "--metric nope: not a key of tmaze's info(); its keys:" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
