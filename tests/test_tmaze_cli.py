"""T-maze behaviour read from the CLI's JSONL, the CLI's errors, and a smoke test through main(argv)."""
import json

import pytest

import problems
from torchact.run import main


def run_jsonl(tmp_path, name, *args):
    out = tmp_path / f"{name}.jsonl"
    assert main(["tmaze", *args, "--quiet", "--out", str(out)]) == 0
    return [json.loads(line) for line in out.read_text().splitlines()]


def cue_then_reward(r):
    return len(r["actions"]) >= 2 and r["actions"][0] == "go-cue" and r["actions"][1] == f"go-{r['context']}"


def test_tmaze_greedy_behaviour(tmp_path, capsys):
    recs = (run_jsonl(tmp_path, "r", "--context", "right", "--episodes", "50", "--greedy", "--seed", "0")
            + run_jsonl(tmp_path, "l", "--context", "left", "--episodes", "50", "--greedy", "--seed", "50"))
    assert len(recs) == 100 and {r["context"] for r in recs} == {"left", "right"}
    greedy_rate = sum(map(cue_then_reward, recs)) / 100
    assert greedy_rate >= 0.95
    sampled = (run_jsonl(tmp_path, "sr", "--context", "right", "--episodes", "50", "--seed", "0")
               + run_jsonl(tmp_path, "sl", "--context", "left", "--episodes", "50", "--seed", "50"))
    sampled_rate = sum(map(cue_then_reward, sampled)) / 100
    print(f"T-maze cue-then-reward rate: greedy {greedy_rate:.2f}, sampled at gamma=1 {sampled_rate:.2f}")
    assert sampled_rate < greedy_rate  # the G gaps are small: sampling at gamma = 1 is far noisier


def test_jsonl_keys(tmp_path):
    # --no-share-depths: shared across depths the T-maze's belief graph is solved before the 16-edge budget
    recs = run_jsonl(tmp_path, "k", "--episodes", "3", "--seed", "4", "--no-share-depths")
    want = {"problem", "episode", "seed", "steps", "return", "discounted_return", "simulations", "seconds",
            "actions", "context"}
    assert all(want <= set(r) for r in recs)
    assert [r["episode"] for r in recs] == [0, 1, 2] and [r["seed"] for r in recs] == [4, 5, 6]
    assert all(r["problem"] == "tmaze" and r["simulations"] == 16 * r["steps"] for r in recs)


def test_seeded_cli_is_repeatable(tmp_path):
    a = run_jsonl(tmp_path, "a", "--episodes", "5", "--batch", "4")
    b = run_jsonl(tmp_path, "b", "--episodes", "5", "--batch", "4")
    strip = lambda rs: [{k: v for k, v in r.items() if "seconds" not in k} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)


def test_demo_runs_with_no_arguments(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "demo: T-maze" in out and sum(l.startswith("episode ") for l in out.splitlines()) == 4 and "summary: 4 episodes" in out
    assert "go-cue" in out


@pytest.mark.parametrize("argv, msg", [
    (["tmaze", "--sims", "-1"], "--sims must be a positive integer, got -1"),
    (["nosuchproblem"], "unknown problem 'nosuchproblem'; known problems: "),
    (["tmaze", "--delta", "1.5"], r"--delta must be in (0, 1), got 1.5"),
    (["tmaze", "--planner", "magic"], "unknown planner 'magic'"),
    (["tmaze", "--evaluator", "magic"], "unknown evaluator 'magic'"),
    (["tmaze", "--context", "up"], "invalid choice: 'up'"),
])
def test_cli_errors(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert msg in capsys.readouterr().err


def test_problem_registry_errors():
    with pytest.raises(KeyError, match="unknown problem 'x'"):
        problems.make("x")
    with pytest.raises(TypeError, match="has no option"):
        problems.make("tmaze", colour="red")
