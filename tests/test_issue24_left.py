"""Issue 24, what the fourth landing left: each probe of /work/notes/closing.md's list, as a hostile user
would run it. Every test here failed on main (f9324b2) unless its docstring says it holds a behaviour
that was already right (docs/reliability.md has the table)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import problems
from torchact import SearchConfig, search
from torchact.results import ResultsError, check_output, lock_file, output_file
from torchact.run import main

from test_reliability import FAST, ROOT, usage_error  # noqa: E402  (the probes' one-error-line check)


def _one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


# ---------------------------------------------------------------------------------------------------
# tracebacks -> one line (or fixed)
# ---------------------------------------------------------------------------------------------------
def test_explain_with_the_pomcp_planner_prints_its_settings(capsys):
    from torchact.explain import main as explain

    assert explain(["tmaze", "--planner", "pomcp", "--sims", "8"]) == 0  # was: AttributeError 'search'
    out = capsys.readouterr().out
    assert "search: planner=pomcp, depth=" in out and "simulations=8" in out and "search_q" in out


@pytest.fixture
def scratch_registry(monkeypatch):
    """A plugin registered by a test stays in this test: the registry and the workers' module list are
    restored after it (``test_pomcp`` plans on every registered problem)."""
    problems.names()  # the built-in and entry-point problems loaded first: they stay
    saved = dict(problems._REGISTRY)
    monkeypatch.setenv(problems.MODULES_ENV, os.environ.get(problems.MODULES_ENV, ""))
    yield
    problems._REGISTRY.clear()
    problems._REGISTRY.update(saved)


def _plugin(tmp_path, text: str, name: str) -> str:
    path = tmp_path / f"{name}.py"
    path.write_text(textwrap.dedent(text))
    return str(path)


def test_a_plugin_factory_returning_none_is_one_error_line(tmp_path, capsys, scratch_registry):
    path = _plugin(tmp_path, """
        from problems import register

        @register("forgets-to-return")
        def make():
            pass
        """, "none_plugin")
    msg = usage_error(["forgets-to-return", "--problem-module", path, "--episodes", "1", "--quiet"], capsys)
    assert "its factory (--problem-module" in msg and "returned NoneType, not a problems.Problem" in msg, msg


def test_a_plugin_failing_only_in_workers_is_one_error_line(tmp_path, capsys, scratch_registry):
    """Held already (the worker's ImportError reaches the runner's episode-failure line); kept as a probe."""
    template = (ROOT / "examples" / "problem_template.py").read_text()
    head, rest = template.split("from __future__ import annotations\n", 1)
    text = (head + "from __future__ import annotations\nimport multiprocessing\n"
            "if multiprocessing.parent_process() is not None:\n"
            "    raise ImportError('no module named gpu_only (only in workers)')\n"
            + rest.replace('"my-problem"', '"only-in-workers"'))
    path = tmp_path / "workers_fail.py"
    path.write_text(text)
    out = tmp_path / "r.jsonl"
    argv = ["only-in-workers", "--problem-module", str(path), "--episodes", "4", "--workers", "2", "--threads", "1",
            "--quiet", "--out", str(out)]
    assert main(argv) == 2
    msg = _one_error_line(capsys.readouterr().err)
    assert "an episode failed, the 0 before it are kept" in msg and "only in workers" in msg, msg
    assert out.read_text() == ""


def test_fig5_closed_loop_with_checkpoint_0_is_one_error_line(tmp_path, capsys):
    """Held already; kept as a probe."""
    from torchact.reproduce import run

    assert run("fig5", ["--closed-loop", "--checkpoints", "0", "--out", str(tmp_path)]) == 2
    assert "checkpoints must lie in [1, sims=5000], got [0]" in _one_error_line(capsys.readouterr().err)
    assert os.listdir(tmp_path) == []


def test_duplicate_keys_with_dash_and_underscore_are_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("reward_prob = 0.9\nreward-prob = 0.8\n")
    msg = usage_error([*FAST, "--config", str(cfg), "--episodes", "1"], capsys)
    assert "key 'reward-prob' is given twice (as reward_prob and reward-prob)" in msg, msg
    cfg.write_text("[tmaze]\nreward_prob = 0.9\n[run]\nreward-prob = 0.8\n")  # across tables too
    assert "is given twice" in usage_error([*FAST, "--config", str(cfg), "--episodes", "1"], capsys)


@pytest.mark.parametrize("argv", [["--widen", "1e308"], ["--widen", "1e7"]])
def test_a_huge_widen_is_one_error_line(argv, capsys):
    msg = usage_error([*FAST, "--anytime", "best-first", *argv, "--episodes", "1"], capsys)
    assert "--widen must be in [0, 1000000.0]" in msg, msg  # was: a RuntimeWarning (overflow) every selection


def test_widen_bound_is_one_number_for_flags_and_the_api():
    from torchact import config, search_base

    assert config.MAX_WIDEN == search_base.MAX_WIDEN
    SearchConfig(search="sophisticated", anytime="best-first", widen=search_base.MAX_WIDEN)
    with pytest.raises(ValueError, match="widen must be a number in"):
        SearchConfig(search="sophisticated", anytime="best-first", widen=1e308)


def test_ray_cpus_is_capped_as_local_workers_are(tmp_path, capsys):
    from torchact.config import MAX_PARALLEL
    from torchact.sweep import main as sweep

    with pytest.raises(SystemExit) as e:
        sweep(["tmaze", "--grid", "kappa=1,2", "--backend", "ray", "--ray-cpus", str(MAX_PARALLEL + 1),
               "--out-dir", str(tmp_path / "s")])
    assert e.value.code == 2
    assert f"--ray-cpus {MAX_PARALLEL + 1}: at most {MAX_PARALLEL}" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "s").exists()  # refused before Ray starts or any file is touched


# ---------------------------------------------------------------------------------------------------
# SIGINT while torch is still importing
# ---------------------------------------------------------------------------------------------------
def test_sigint_while_importing_torch_is_one_line_and_exit_130(tmp_path):
    """The signal is sent by the child itself the moment torch's import begins (a meta-path hook in a
    sitecustomize on its PYTHONPATH): no sleep, no timeout, the same instant on any load."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(textwrap.dedent("""
        import os, signal, sys

        class _InterruptAtTorch:
            def find_spec(self, name, path=None, target=None):
                if name == "torch":
                    sys.meta_path.remove(self)
                    os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, 2-5 s after start on a loaded machine
                return None

        sys.meta_path.insert(0, _InterruptAtTorch())
        """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "r.jsonl"
    proc = subprocess.run([sys.executable, "-m", "torchact.run", *FAST, "--out", str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.returncode == 130, proc.stderr  # was: a KeyboardInterrupt traceback from inside torch's import
    assert proc.stderr.strip() == "interrupted while starting: nothing was run", proc.stderr
    assert not out.exists()


def test_sigint_while_building_is_exit_130_without_a_traceback(monkeypatch, capsys):
    import torchact.run as run

    def interrupted(config):
        raise KeyboardInterrupt
    monkeypatch.setattr(run, "build", interrupted)
    assert main([*FAST, "--episodes", "2"]) == 130
    err = capsys.readouterr().err
    assert "interrupted before the first episode" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------------
# writers other than the run: the results sink's rules
# ---------------------------------------------------------------------------------------------------
def test_output_file_refuses_replaces_appends_and_locks(tmp_path):
    path = tmp_path / "bench.json"
    with output_file(str(path)) as f:
        f.write("first\n")
    with pytest.raises(ResultsError, match="exists; give --overwrite"):
        with output_file(str(path)) as f:
            f.write("lost\n")
    assert path.read_text() == "first\n"
    with output_file(str(path), append=True) as f:
        f.write("more\n")
    assert path.read_text() == "first\nmore\n"
    fd = lock_file(str(path))  # another writer holds it
    try:
        with pytest.raises(ResultsError, match=f"is being written by process {os.getpid()}"):
            with output_file(str(path), overwrite=True) as f:
                f.write("mixed\n")
    finally:
        os.close(fd)
    assert path.read_text() == "first\nmore\n"  # not cut before the lock was had
    with output_file(str(path), overwrite=True) as f:
        f.write("new\n")
    assert path.read_text() == "new\n"
    for bad, message in ((str(tmp_path), "is a directory"), ("/dev/full", "is not a regular file")):
        with pytest.raises(ResultsError, match=message):
            check_output(bad, overwrite=True)


def test_a_benchmark_refuses_an_existing_out_before_its_work(tmp_path, monkeypatch, capsys):
    from benchmarks import tmaze_exact

    out = tmp_path / "rows.json"
    out.write_text("[] measured an hour ago\n")
    monkeypatch.setattr(tmaze_exact, "exact_config", lambda *a: pytest.fail("ran before refusing"))
    with pytest.raises(SystemExit) as e:
        tmaze_exact.main(["--horizons", "1", "--out", str(out)])
    assert e.value.code == 2 and "exists; give --overwrite" in _one_error_line(capsys.readouterr().err)
    assert out.read_text() == "[] measured an hour ago\n"


def test_task_rows_no_longer_overwrite_tracked_rows_silently(tmp_path, monkeypatch, capsys):
    from benchmarks import task_rows

    name = next(iter(task_rows.ROWS))
    kept = tmp_path / f"{name}_s4.jsonl"
    kept.write_text('{"episode": 0}\n')
    monkeypatch.setattr(task_rows.subprocess, "run", lambda *a, **k: pytest.fail("ran before refusing"))
    with pytest.raises(SystemExit) as e:
        task_rows.main(["rows", "--rows", name, "--sims", "4", "--out-dir", str(tmp_path)])
    assert e.value.code == 2 and "exists; give --overwrite" in _one_error_line(capsys.readouterr().err)
    assert kept.read_text() == '{"episode": 0}\n'


def test_reproduce_checks_every_output_before_it_runs(tmp_path, monkeypatch, capsys):
    import torchact.reproduce.fig5 as fig5
    import torchact.reproduce.fig6 as fig6
    from torchact.reproduce import run

    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs" / "results").mkdir(parents=True)
    monkeypatch.setattr(fig5, "run_fig5", lambda **k: pytest.fail("ran before refusing"))
    png = tmp_path / "docs" / "results" / "fig5.png"  # only the PNG exists: it is a tracked output too
    png.write_bytes(b"\x89PNG tracked")
    assert run("fig5", ["--executions", "1"]) == 2
    assert "docs/results/fig5.png exists (a tracked result)" in _one_error_line(capsys.readouterr().err)
    assert png.read_bytes() == b"\x89PNG tracked"
    data = tmp_path / "fig6.json"
    data.write_text(json.dumps({"x": 1}))
    (tmp_path / "docs" / "results" / "fig6_g.png").write_bytes(b"tracked")
    monkeypatch.setattr(fig6, "plot", lambda *a: pytest.fail("drew before refusing"))
    assert run("fig6", ["--plot-only", str(data)]) == 2
    assert "fig6_g.png exists (a tracked result)" in _one_error_line(capsys.readouterr().err)


def test_sweep_points_whose_names_collide_get_one_file_each(tmp_path):
    """Two --plot-tree paths differing only in '/' vs '_' have one readable name: the second point's file
    name carries a hash of the point, and each file holds its own point's records."""
    from torchact.sweep import main as sweep

    (tmp_path / "x").mkdir()
    a, b = str(tmp_path / "x" / "t.png"), str(tmp_path / "x_t.png")
    out = tmp_path / "s"
    assert sweep(["tmaze", "--grid", f"plot_tree={a},{b}", "--sims", "4", "--episodes", "1", "--out-dir", str(out),
                  "--quiet", "--no-plot"]) == 0
    files = sorted(p.name for p in out.glob("*.jsonl"))
    assert len(files) == 2 and len([f for f in files if len(f.split("__")) == 3]) == 1, files
    points = []
    for f in files:
        assert len((out / f).read_text().splitlines()) == 1
        side = json.loads(Path(str(out / f) + ".config.json").read_text())
        assert side["flags"]["plot_tree"] == side["sweep"]["point"]["plot_tree"]
        points.append(side["sweep"]["point"]["plot_tree"])
    assert sorted(points) == sorted([a, b])
    assert os.path.exists(a) and os.path.exists(b)  # and each point drew its own picture


# ---------------------------------------------------------------------------------------------------
# the tree's first allocation under a tiny memory budget
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["paper", "sophisticated"])
def test_the_first_tree_fits_a_small_budget(kind, monkeypatch):
    """The first tree of either search is ~65 KiB on the T-maze; at a 40 KiB budget it was allocated whole
    (68 KB at 40 KB). It is now cut to the budget, and the search stops there and decides."""
    monkeypatch.setenv("TORCHACT_SEARCH_MEMORY", "40K")
    m = problems.make("tmaze").model
    # beliefs shared across depths solve the whole T-maze graph in 20 edges (no stop): a tree that grows
    cfg = SearchConfig(search=kind, simulations=10 ** 9, batch=16, share_depths=False)
    res = search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    assert res.tree.nbytes <= 40 * 1024 and res.stats["stopped"] == "memory"
    assert res.stats["simulations"] > 0 and abs(float(res.policy.sum()) - 1) < 1e-9


@pytest.mark.parametrize("kind, budget, batch", [("paper", "512", 1), ("sophisticated", "2K", 16)])
def test_a_budget_below_the_root_and_its_children_is_a_clear_error(kind, budget, batch, monkeypatch, capsys):
    from torchact.tree import MemoryBudgetTooSmall

    monkeypatch.setenv("TORCHACT_SEARCH_MEMORY", budget)
    m = problems.make("tmaze").model
    cfg = SearchConfig(search=kind, simulations=1000, batch=batch)
    # the paper search's own check of its first iteration comes first there; the sophisticated one had none
    err = ValueError if kind == "paper" else MemoryBudgetTooSmall
    with pytest.raises(err, match="TORCHACT_SEARCH_MEMORY"):
        search(m, m.initial_belief(), config=cfg, generator=torch.Generator().manual_seed(0))
    # the command line: this error, or the run's own budget check before it (the paper search's first
    # iteration), one line either way
    argv = ["tmaze", "--sims", "1000", "--quiet", "--search", kind, "--batch", str(batch), "--episodes", "1"]
    assert "TORCHACT_SEARCH_MEMORY" in usage_error(argv, capsys)
