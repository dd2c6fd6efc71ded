"""The runner (torchact.run): TensorBoard events, workers, resume, Ctrl-C, config files, flag errors."""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from torchact.flags import config_from_argv
from torchact.run import main, read_records

ROOT = Path(__file__).resolve().parents[1]
FAST = ["tmaze", "--sims", "16"]
EPISODE_KEYS = {"problem", "episode", "seed", "steps", "return", "discounted_return", "simulations", "evaluations",
                "seconds", "seconds_per_decision", "max_decision_seconds", "actions", "rewards", "observations", "done",
                "context"}


def _lines(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def _untimed(recs: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if "seconds" not in k} for r in recs]


# ---------------------------------------------------------------------------------------------------
# TensorBoard
# ---------------------------------------------------------------------------------------------------
def test_logdir_events_hold_every_tag_with_finite_values(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, logdir = tmp_path / "r.jsonl", tmp_path / "tb"
    # the paper search: its tree is the one the pictures draw (the sophisticated search's tags are in
    # tests/test_sophisticated.py)
    assert main([*FAST, "--search", "paper", "--episodes", "3", "--out", str(out), "--logdir", str(logdir),
                 "--log-images", "2", "--quiet"]) == 0
    recs = _lines(out)
    decisions = sum(r["steps"] for r in recs)
    runs = os.listdir(logdir)
    assert len(runs) == 1 and re.fullmatch(r"tmaze__act__0__\d+", runs[0]), runs
    ea = EventAccumulator(str(logdir / runs[0]), size_guidance={"scalars": 0, "histograms": 0, "images": 0,
                                                               "tensors": 0})
    ea.Reload()
    tags = ea.Tags()
    per_decision = ["search/root_G", "search/tree_nodes", "search/max_depth", "search/policy_entropy",
                    "search/simulations", "perf/simulations_per_s", "perf/evaluations_per_s"]
    per_episode = ["episode/discounted_return", "episode/return", "episode/steps", "episode/simulations"]
    for tag in per_decision:
        ev = ea.Scalars(tag)
        assert [e.step for e in ev] == list(range(1, decisions + 1)), tag  # one step axis: decisions
        assert all(math.isfinite(e.value) for e in ev), tag
    for tag in per_episode:
        ev = ea.Scalars(tag)
        assert len(ev) == 3 and all(math.isfinite(e.value) for e in ev), tag
    assert [e.value for e in ea.Scalars("episode/discounted_return")] == pytest.approx(
        [r["discounted_return"] for r in recs])
    assert [e.step for e in ea.Scalars("episode/steps")] == [sum(r["steps"] for r in recs[:i + 1]) for i in range(3)]
    assert [e.value for e in ea.Scalars("search/simulations")] == [16.0] * decisions
    hist = ea.Histograms("search/root_visits")
    assert len(hist) == decisions
    assert all(sum(h.histogram_value.bucket) == 16 and len(h.histogram_value.bucket) == 4 for h in hist)
    n_img = recs[0]["steps"] + recs[2]["steps"]  # --log-images 2: episodes 0 and 2
    assert len(ea.Images("images/root_belief")) == n_img and len(ea.Images("images/tree")) == n_img
    assert "hyperparameters/text_summary" in tags["tensors"]
    assert "_hparams_/experiment" in ea.PluginTagToContent("hparams")
    assert ea.Scalars("summary/discounted_return_mean")[0].value == pytest.approx(
        sum(r["discounted_return"] for r in recs) / 3)


# ---------------------------------------------------------------------------------------------------
# JSONL, sidecar, workers, resume
# ---------------------------------------------------------------------------------------------------
def test_out_records_and_sidecar_config(tmp_path):
    out = tmp_path / "r.jsonl"
    assert main([*FAST, "--episodes", "2", "--kappa", "3", "--out", str(out), "--quiet"]) == 0
    recs = _lines(out)
    assert [r["episode"] for r in recs] == [0, 1] and all(set(r) == EPISODE_KEYS | {"dropped_mass"} for r in recs)
    cfg = json.loads((tmp_path / "r.jsonl.config.json").read_text())
    import torchact
    assert cfg["versions"]["torchact_version"] == torchact.__version__
    assert cfg["search"]["simulations"] == 16 and cfg["search"]["kappa"] == 3.0 and cfg["search"]["delta"] == 0.9
    assert cfg["problem"] == "tmaze" and cfg["problem_options"]["reward_prob"] == 0.9
    assert cfg["seed"] == 0 and cfg["episodes"] == 2 and cfg["max_steps"] > 0


def _scalars(logdir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = os.listdir(logdir)
    ea = EventAccumulator(str(Path(logdir) / run), size_guidance={"scalars": 0, "histograms": 0})
    ea.Reload()
    out = {t: [(e.step, e.value) for e in ea.Scalars(t)] for t in ea.Tags()["scalars"] if not t.startswith("perf/")}
    out["visits"] = [(h.step, list(h.histogram_value.bucket)) for h in ea.Histograms("search/root_visits")]
    return out


def test_workers_2_give_the_same_records_as_workers_1(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main([*FAST, "--episodes", "6", "--out", str(a), "--quiet", "--logdir", str(tmp_path / "ta")]) == 0
    assert main([*FAST, "--episodes", "6", "--out", str(b), "--quiet", "--workers", "2", "--threads", "1",
                 "--logdir", str(tmp_path / "tb")]) == 0
    ra, rb = _lines(a), _lines(b)
    assert [r["episode"] for r in rb] == list(range(6))
    assert _untimed(ra) == _untimed(rb)
    assert len({tuple(r["actions"]) for r in ra}) > 1  # the episodes differ: each has its own seed
    # the workers send their decisions back; the main process logs them on the same step axis
    assert _scalars(tmp_path / "ta") == _scalars(tmp_path / "tb")


def test_sigint_leaves_a_valid_file_and_resume_completes_it(tmp_path):
    """No sleep and no timeout: the run's own episode lines on stdout are the readiness signal."""
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, "-m", "torchact.run", *FAST, "--episodes", "5000", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # a shell that starts us in the background may have SIGINT ignored; the run needs the default
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        seen = 0
        for line in proc.stdout:  # one line per episode, printed after its record is in the file
            seen += line.startswith("episode ")
            if seen >= 3:
                break
        assert seen >= 3, proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        rest, stderr = proc.communicate()
        stdout = line + rest
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "summary:" in stdout and "interrupted" in stderr
    recs = _lines(out)  # every line is a complete JSON record
    n = len(recs)
    assert 3 <= n < 5000 and [r["episode"] for r in recs] == list(range(n))
    assert f"summary: {n} episodes" in stdout
    total = n + 3
    assert main([*FAST, "--episodes", str(total), "--out", str(out), "--resume", "--quiet"]) == 0
    ref = tmp_path / "ref.jsonl"
    assert main([*FAST, "--episodes", str(total), "--out", str(ref), "--quiet"]) == 0
    assert _untimed(_lines(out)) == _untimed(_lines(ref))


def test_resume_drops_a_half_written_last_line(tmp_path, capsys):
    out, ref = tmp_path / "r.jsonl", tmp_path / "ref.jsonl"
    assert main([*FAST, "--episodes", "3", "--out", str(out), "--quiet"]) == 0
    text = out.read_text()
    out.write_text(text[: len(text) - 25])  # a crash in the middle of the last record
    assert len(read_records(str(out))) == 2
    assert main([*FAST, "--episodes", "4", "--out", str(out), "--resume"]) == 0
    assert "resume: 2 episodes already" in capsys.readouterr().out
    assert main([*FAST, "--episodes", "4", "--out", str(ref), "--quiet"]) == 0
    assert _untimed(_lines(out)) == _untimed(_lines(ref))


def test_resume_refuses_other_settings(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    assert main([*FAST, "--episodes", "1", "--out", str(out), "--quiet"]) == 0
    with pytest.raises(SystemExit):
        main(["tmaze", "--sims", "17", "--episodes", "2", "--out", str(out), "--resume"])
    assert "search.simulations: 16 -> 17" in capsys.readouterr().err
    assert len(_lines(out)) == 1  # untouched


# ---------------------------------------------------------------------------------------------------
# config files and flag errors
# ---------------------------------------------------------------------------------------------------
def test_config_file_sets_flags_and_the_command_line_overrides_it(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('problem = "tmaze"\nsims = 12\nepisodes = 2\n\n[search]\nroot-action = "visits"\n'
                   'kappa = 2\n\n[tmaze]\nreward_prob = 0.8\n')
    out = tmp_path / "r.jsonl"
    assert main(["--config", str(cfg), "--episodes", "3", "--kappa", "4", "--out", str(out), "--quiet"]) == 0
    side = json.loads((tmp_path / "r.jsonl.config.json").read_text())
    assert side["search"]["simulations"] == 12 and side["search"]["root_action"] == "visits"
    assert side["search"]["kappa"] == 4.0  # the command line wins
    assert side["episodes"] == 3 and len(_lines(out)) == 3
    assert side["problem_options"]["reward_prob"] == 0.8 and side["config_file"] == str(cfg)


@pytest.mark.parametrize("text, message", [
    ("simss = 10\n", "unknown key 'simss' (did you mean sims?)"),
    ("sims = 0\n", "sims = 0: --sims must be a positive integer"),
    ("expand = \"two\"\n", "expand = 'two': must be one of one, all"),
    ("greedy = 1\n", "greedy = 1: must be true or false"),
    ("sims = [1, 2]\n", "must be a single value"),
    ("sims = \n", "is not valid TOML"),
    ('problem = "no-such"\n', "problem = 'no-such': unknown problem; known problems:"),
    ('problem = 3\n', "problem = 3: must be a problem name"),
    ('problem-module = "nowhere.py"\n', "problem-module: problem module 'nowhere.py': no such file"),
])
def test_bad_config_files_give_clear_errors(tmp_path, capsys, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    with pytest.raises(SystemExit) as e:
        main(["--config", str(cfg), "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and str(cfg) in err


def test_flag_errors(tmp_path, capsys):
    for argv, message in [(["--config", str(tmp_path / "none.toml")], "does not exist"),
                          ([*FAST, "--resume"], "--resume needs --out"),
                          ([*FAST, "--log-images", "2"], "--log-images needs --logdir"),
                          ([*FAST, "--workers", "0"], "--workers must be a positive integer")]:
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--planner", "pomcp", "--no-reuse"],
     "--planner pomcp does not read --reuse; it reads --sims, --seconds, --kappa, --delta, --epsilon"),
    (["--planner", "pomcp-particles", "--leaf", "rollout", "--batch", "4"], "does not read --batch, --leaf;"),
    (["--planner", "uct", "--seconds", "1"], "--planner uct does not read --seconds; it reads --sims, --kappa"),
    (["--planner", "fe", "--kappa", "2"], "--planner fe does not read --kappa;"),
    (["--search", "paper", "--widen", "1", "--reuse"], "--search paper does not read --widen, --reuse (add --search "
                                                       "sophisticated)"),
    (["--search", "sophisticated", "--backup", "sum"], "--search sophisticated does not read --backup (it is the "
                                                       "paper search's"),
])
def test_a_flag_the_planner_would_ignore_is_refused(argv, message, capsys):
    # before, each of these ran as if the flag had not been given
    with pytest.raises(SystemExit):
        main([*FAST, *argv])
    assert message in capsys.readouterr().err


def test_the_flags_a_planner_reads_still_build_it():
    from torchact.planners import planner_reads
    from torchact.workers import build

    def built(*flags):
        return build(config_from_argv([*FAST, *flags]))

    pomcp = built("--planner", "pomcp", "--kappa", "0.5", "--delta", "0.9", "--epsilon", "0.3",
                  "--seconds", "0.5").planner
    assert (pomcp.config.kappa, pomcp.config.discount, pomcp.config.seconds) == (0.5, 0.9, 0.5)
    assert built("--search", "sophisticated", "--widen", "1", "--anytime", "best-first").config.widen == 1
    assert built("--planner", "fe", "--batch", "4").planner.config.kappa == 0.0
    assert planner_reads("act") is None and "kappa" not in planner_reads("fe")


def test_demo_without_arguments_still_works(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("demo: T-maze") and "summary: 4 episodes" in out
    assert out.count("go-cue -> go-") >= 3  # the epistemic detour, as before


def test_names_do_not_shadow_modules():
    """``torchact.efe`` is the module (the function is ``torchact.expected_free_energy``), and no torchact
    module is named after one of the standard library's (``logging`` was; it is ``torchact.monitor``)."""
    import importlib.util
    import types

    import torchact
    import torchact.efe

    assert isinstance(torchact.efe, types.ModuleType)
    assert torchact.expected_free_energy is torchact.efe.efe
    assert importlib.util.find_spec("torchact.logging") is None
    import torchact.monitor  # noqa: F401


# ---------------------------------------------------------------------------------------------------
# the typed run configuration
# ---------------------------------------------------------------------------------------------------
def test_run_config_from_flags_and_from_toml_agree(tmp_path):
    import dataclasses

    from torchact.config import RunConfig, SearchOptions

    cfg = tmp_path / "run.toml"
    cfg.write_text('problem = "tmaze"\nsims = 12\nepisodes = 2\ngreedy = false\n[tmaze]\nreward_prob = 0.8\n')
    a = config_from_argv(["tmaze", "--sims", "12", "--episodes", "2", "--no-greedy", "--reward-prob", "0.8"])
    b = RunConfig.from_toml(str(cfg))
    assert dataclasses.replace(b, config=None) == a
    assert a.search == SearchOptions(simulations=12, greedy=False)
    assert a.problem_options["reward_prob"] == 0.8 and a.problem_options["context"] == "random"
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.seed = 3  # type: ignore[misc]
    assert a.with_values(sims=5, reward_prob=0.7, seed=3).search.simulations == 5
    assert RunConfig().threads == config_from_argv(["tmaze"]).threads == 1  # one default, CLI and API


def test_unknown_problem_options_and_defaults_are_errors():
    import problems
    from torchact.config import RunConfig

    with pytest.raises(ValueError, match=r"problem 'tmaze' has no option\(s\) \['reward_prb'\]"):
        RunConfig(problem="tmaze", problem_options={"reward_prb": 0.8}).check()
    with pytest.raises(TypeError, match=r"defaults \['simulation'\] are not search settings"):
        problems.Problem(name="x", env=None, model=None, defaults={"simulation": 10})
    with pytest.raises(ValueError):
        problems.Problem(name="x", env=None, model=None, defaults={"search": "nonsense"})


def test_switches_come_in_pairs(tmp_path):
    from torchact.config import RunConfig

    assert config_from_argv(["rocksample", "--no-greedy"]).search.greedy is False
    assert config_from_argv(["rocksample", "--greedy"]).search.greedy is True
    assert config_from_argv(["rocksample"]).search.greedy is None  # the problem's default (greedy)
    assert config_from_argv(["tmaze", "--quiet", "--no-quiet"]).quiet is False


def test_progress_is_declared_not_inspected():
    from torchact.planners import reports_progress

    class Declared:
        reports_progress = False

        def plan(self, belief, *, generator=None, progress=None):
            raise AssertionError

    assert reports_progress("act") and reports_progress("uct")
    assert not reports_progress("act", Declared())  # the planner's own declaration wins
    assert not reports_progress("no-such-planner")


def test_python_api_runs_a_config(tmp_path, capsys):
    from torchact.config import RunConfig
    from torchact.run import run

    out = tmp_path / "r.jsonl"
    cfg = config_from_argv([*FAST, "--episodes", "2", "--quiet"]).with_values(out=str(out))
    assert run(cfg) == 0
    assert main([*FAST, "--episodes", "2", "--quiet", "--out", str(tmp_path / "m.jsonl")]) == 0
    strip = lambda rs: [{k: v for k, v in r.items() if "second" not in k} for r in rs]  # noqa: E731
    assert strip(_lines(out)) == strip(_lines(tmp_path / "m.jsonl"))


def test_other_tools_reuse_the_flag_declarations():
    """train/ and benchmarks/ add the runner's own search and problem flags to their parsers."""
    import argparse

    import problems
    from torchact.flags import add_problem_flags, add_search_flags, problem_options, search_config

    p = argparse.ArgumentParser()
    add_search_flags(p, ("sims", "delta", "root_action"))
    add_problem_flags(p, "tmaze")
    args = p.parse_args(["--sims", "7", "--reward-prob", "0.8"])
    prob = problems.make("tmaze", **problem_options(args))
    cfg = search_config(args, prob.defaults)
    assert cfg.simulations == 7 and cfg.delta == 0.9 and cfg.search == "sophisticated"  # flag, then the problem's
    assert prob.params["reward_prob"] == 0.8
    with pytest.raises(SystemExit):
        p.parse_args(["--sims", "0"])
    with pytest.raises(ValueError, match="not search flags"):
        add_search_flags(argparse.ArgumentParser(), ("simz",))


def test_problem_options_are_typed():
    import problems

    with pytest.raises(TypeError, match="option reward_prob must be of type float, got '0.8'"):
        problems.make("tmaze", reward_prob="0.8")
    with pytest.raises(TypeError, match="option n must be of type int, got 7.5"):
        problems.make("rocksample", n=7.5)
    assert problems.make("tmaze", utility=3).params["utility"] == 3  # an int where a float is declared
