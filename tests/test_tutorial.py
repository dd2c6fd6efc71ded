"""docs/tutorial.md runs: its Python blocks (in order, one namespace), its `python -m torchact.…` lines and its
pyproject entry point; its excerpts are verbatim parts of the example files (which the blocks load)."""
from __future__ import annotations

import json
import os
import re
import shlex
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TUTORIAL = os.path.join(ROOT, "docs", "tutorial.md")


def blocks() -> list[tuple[str, str, str]]:
    """``(language, source file of an excerpt or "", code)`` for every fenced block of the tutorial."""
    text = open(TUTORIAL).read()
    out = []
    for m in re.finditer(r"(?:<!-- from (\S+) -->\n)?```(\w*)\n(.*?)```", text, re.S):
        out.append((m.group(2), m.group(1) or "", m.group(3)))
    return out


@pytest.fixture
def tutorial_dir(tmp_path, monkeypatch):
    """A working folder where examples/ and docs/ are the repository's and runs/ is new."""
    for d in ("examples", "docs"):
        os.symlink(os.path.join(ROOT, d), tmp_path / d)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TORCHACT_PROBLEM_MODULES", raising=False)
    return tmp_path


def test_excerpts_are_verbatim_parts_of_their_files():
    excerpts = [(src, code) for lang, src, code in blocks() if src]
    assert len(excerpts) >= 5
    for src, code in excerpts:
        assert code in open(os.path.join(ROOT, src)).read(), f"the tutorial's excerpt of {src} is not in that file"


def test_python_blocks_run(tutorial_dir, capsys):
    code = [c for lang, src, c in blocks() if lang == "python" and not src]
    assert len(code) >= 5
    ns: dict = {"__name__": "tutorial"}
    for k, c in enumerate(code):
        exec(compile(c, f"<docs/tutorial.md, python block {k + 1}>", "exec"), ns)
    out = capsys.readouterr().out
    assert "['go-hint', 'go-right'] [[0, 0], [2, 0], [0, 1]] [0.0, 1.0] {'context': 'right-better'}" in out
    assert "go-hint   2.8735      0.4055           0.3251        2.1429             0.0000    2.8735" in out
    assert "factor 'phase' lies on its absorbing states ['over']" in out
    assert "P(key at 1) after the failed pick-up: mean-field 0.500, joint 0.000" in out  # section 10
    assert os.path.getsize("runs/tree.png") > 0 and os.path.getsize("runs/hint_first.png") > 0
    assert any(f.startswith("events.out.tfevents") for f in os.listdir("runs/tb/hint-bandit__custom"))


def test_text_blocks_show_what_explain_prints(tutorial_dir, capsys):
    """The tables quoted in the tutorial are what the commands print (row by row, to the 4th decimal)."""
    from torchact.explain import main
    shown = "\n".join(c for lang, src, c in blocks() if lang == "text" and not src)
    for argv in (["hint-bandit", "--problem-module", "examples/hint_bandit.py", "--epsilon", "0.9"],
                 ["--pomdp", "examples/hint_bandit.pomdp", "--reward-scale", "2", "--epsilon", "0.9"]):
        with pytest.warns(UserWarning) if "--pomdp" in argv else _nothing():
            main(argv)
        rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("go-hint") or r.startswith("go-left")]
        for r in rows:
            cut = " ".join(r.split()[:6])
            assert cut in " ".join(" ".join(line.split()[:6]) for line in shown.splitlines()), r


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _run_line(line: str) -> None:
    from torchact.explain import main as explain_main
    from torchact.run import main as run_main
    argv = shlex.split(line)
    assert argv[:2] == ["python", "-m"], line
    main = {"torchact.run": run_main, "torchact.explain": explain_main}[argv[2]]
    try:
        rc = main(argv[3:])
    except SystemExit as e:  # --help
        rc = e.code
    assert rc in (0, None), line


def test_shell_blocks_run(tutorial_dir, capsys):
    import warnings
    lines = [ln for lang, src, c in blocks() if lang == "bash" for ln in c.splitlines() if ln.strip()]
    assert len(lines) >= 7 and all(ln.startswith("python -m torchact.") for ln in lines)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the .pomdp builder's warning, shown in the tutorial
        for ln in lines:
            _run_line(ln)
    out = capsys.readouterr().out
    assert "--hint-accuracy HINT_ACCURACY" in out  # the plugin's option in NAME --help
    assert "belief mean-field (one marginal per factor" in out and "principal variation (" in out  # section 10
    assert "decision 1 of seed 0" in out
    recs = [json.loads(x) for x in open("runs/hb.jsonl")]
    assert [r["episode"] for r in recs] == [0, 1, 2, 3]          # --workers 2 ran all four
    assert all(len(r["observations"]) == r["steps"] + 1 for r in recs)
    assert any(f.startswith("hint-bandit__") for f in os.listdir("runs/tb"))


def test_the_entry_point_of_the_tutorial_registers_the_template(tmp_path, monkeypatch):
    """The tutorial's pyproject entry point, installed as a real distribution's metadata on sys.path, is found
    by importlib.metadata and registers the template's problem; a broken one is an error naming it."""
    import problems
    toml = [c for lang, src, c in blocks() if lang == "toml"]
    assert len(toml) == 1
    group = re.search(r'entry-points\."([^"]+)"', toml[0]).group(1)
    name, module = re.search(r'^(\S+) = "(\S+)"', toml[0], re.M).groups()
    assert group == problems.ENTRY_POINT_GROUP
    dist = tmp_path / "mybandits-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mybandits\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{group}]\n{name} = {module}\n")
    (tmp_path / f"{module}.py").write_text(open(os.path.join(ROOT, "examples", "problem_template.py")).read())
    problems.names()  # the built-ins first; then forget a "my-problem" an earlier test loaded from examples/
    monkeypatch.delitem(problems._REGISTRY, name, raising=False)
    monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    found = problems.load_entry_points()
    assert name in found and name in problems.names()
    assert problems.spec(name).factory.__module__ == module  # registered by the distribution's module
    assert problems.make(name).model.actions == ["look", "wait"]
    # a fresh interpreter finds it with no flag: NAME --help lists its options as for a built-in problem
    import subprocess
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), ROOT])}
    env.pop(problems.MODULES_ENV, None)
    h = subprocess.run([sys.executable, "-m", "torchact.run", name, "--help"], capture_output=True, text=True,
                       env=env, cwd=tmp_path)
    assert h.returncode == 0, h.stderr
    assert f"{name} options" in h.stdout and "--accuracy ACCURACY" in h.stdout
    # a broken plugin: the error names the entry point and its distribution
    (dist / "entry_points.txt").write_text(f"[{group}]\nbroken = no_such_module_xyz\n")
    with pytest.raises(ImportError, match=r"'broken'.*mybandits"):
        problems.load_entry_points()


def test_the_comparison_reproduces_its_committed_records(tmp_path, monkeypatch, capsys):
    """examples/compare_encodings.py, rerun for 20 episodes of two settings, writes the first 20 records of
    docs/results/tutorial again (every field but the wall times)."""
    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(os.path.join(ROOT, "examples"))
    import warnings
    import compare_encodings
    settings = ["sophisticated-d1-greedy", "paper-d2"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert compare_encodings.main([str(tmp_path), "--episodes", "20", "--settings", *settings]) == 0
    untimed = lambda r: {k: v for k, v in r.items() if "second" not in k}  # noqa: E731
    for enc in compare_encodings.ENCODINGS:
        for s in settings:
            new = [untimed(json.loads(x)) for x in open(tmp_path / f"{enc}__{s}.jsonl")]
            old = [untimed(json.loads(x)) for x in open(os.path.join(ROOT, "docs", "results", "tutorial",
                                                                      f"{enc}__{s}.jsonl"))][:20]
            # a key added to the records since (e.g. dropped_mass, issue 24) does not count, as in benchmarks.records
            assert len(new) == len(old) and [{k: n[k] for k in o} for n, o in zip(new, old)] == old, (enc, s)
    assert "hint first" in capsys.readouterr().out
