"""Issue 14: nothing lost, nothing silently wrong. Every probe of the issue is a test here.

CLI probes call ``torchact.run.main(argv)`` in-process and check exit status 2 with exactly one ``error:``
line on stderr and no traceback (docs/running.md has the table of probes and results).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tracemalloc
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

import problems
from torchact import Belief, Factor, GenerativeModel, Modality, ModelError, SearchConfig, Transition, search
from torchact.results import ResultsError, ResultsSink, read_records
from torchact.run import main

ROOT = Path(__file__).resolve().parents[1]
FAST = ["tmaze", "--sims", "8", "--quiet"]


def _lines(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def _untimed(recs):
    return [{k: v for k, v in r.items() if "seconds" not in k} for r in recs]


@contextmanager
def peak_bytes():
    """The peak of Python's and numpy's allocations (tracemalloc) inside the block: ``box["peak"]``. A
    load-free stand-in for a wall-clock bound ("refused before any large allocation", "lazily")."""
    box: dict = {}
    tracemalloc.start()
    try:
        yield box
    finally:
        box["peak"] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()


def usage_error(argv, capsys) -> str:
    """Run main(argv), expect exit 2 and one 'error:' line (no traceback); return that line."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        code = main(argv)
        raise SystemExit(code)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert "Traceback" not in err
    errors = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(errors) == 1, err
    return errors[0]


# ---------------------------------------------------------------------------------------------------
# results files
# ---------------------------------------------------------------------------------------------------
@pytest.fixture
def run3(tmp_path):
    out = tmp_path / "r.jsonl"
    assert main([*FAST, "--episodes", "3", "--out", str(out)]) == 0
    return out


def test_out_onto_an_existing_file_refuses_without_resume_or_overwrite(run3, capsys):
    before = run3.read_bytes()
    msg = usage_error([*FAST, "--episodes", "1", "--out", str(run3)], capsys)
    assert "already exists" in msg and "--resume" in msg and "--overwrite" in msg
    assert run3.read_bytes() == before
    assert "contradict" in usage_error([*FAST, "--out", str(run3), "--resume", "--overwrite"], capsys)
    assert main([*FAST, "--episodes", "1", "--out", str(run3), "--overwrite"]) == 0
    assert [r["episode"] for r in _lines(run3)] == [0]


def test_out_onto_a_pomdp_file_refuses(tmp_path, capsys):
    f = tmp_path / "model.pomdp"
    f.write_text("discount: 0.9\n")
    assert "already exists" in usage_error([*FAST, "--out", str(f)], capsys)
    assert f.read_text() == "discount: 0.9\n"


@pytest.mark.parametrize("edit, message", [
    (lambda t: t + t.splitlines(keepends=True)[0], "repeats episode 0 (first at line 1)"),
    (lambda t: t + "not json at all\n", "line 4 is not a JSON episode record"),
    (lambda t: t + "[1, 2]\n", "line 4 is not an episode record"),
    (lambda t: t + "\n" + t.splitlines(keepends=True)[0], "line 4 is empty"),
    (lambda t: t.replace('"problem": "tmaze"', '"problem": "rocksample"', 1), "line 1 is a record of problem 'rocksample'"),
    (lambda t: t + "garbage without newline", "has no newline, but it is not the start of a record"),
    (lambda t: t + '{"problem": "tmaze", "episode": 3, "seed": 3}\n', "line 4 (episode 3) is not a complete episode"),
])
def test_resume_refuses_naming_the_line(run3, capsys, edit, message):
    run3.write_text(edit(run3.read_text()))
    before = run3.read_bytes()
    assert message in usage_error([*FAST, "--episodes", "5", "--out", str(run3), "--resume"], capsys)
    assert run3.read_bytes() == before  # nothing cut, nothing added


def test_resume_refuses_a_binary_file_and_keeps_it(run3, capsys):
    blob = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    run3.write_bytes(blob)
    usage_error([*FAST, "--episodes", "5", "--out", str(run3), "--resume"], capsys)
    assert run3.read_bytes() == blob  # not truncated to 0 bytes


@pytest.mark.parametrize("cut", [5, 25, 60])
def test_resume_repairs_a_truly_partial_last_line(run3, tmp_path, cut):
    text = run3.read_text()
    last = text.splitlines(keepends=True)[-1]
    run3.write_text(text[: len(text) - len(last) + cut])  # the first `cut` bytes of the last record
    assert len(read_records(str(run3), problem="tmaze")) == 2
    assert main([*FAST, "--episodes", "4", "--out", str(run3), "--resume"]) == 0
    ref = tmp_path / "ref.jsonl"
    assert main([*FAST, "--episodes", "4", "--out", str(ref)]) == 0
    assert _untimed(_lines(run3)) == _untimed(_lines(ref))


@pytest.mark.parametrize("text, message", [("{not json", "is not valid JSON"), ("[1, 2]", "not an object"),
                                           ("\x00\xff", "is not valid JSON")])
def test_bad_sidecar_is_an_error_line(run3, capsys, text, message):
    Path(str(run3) + ".config.json").write_text(text, encoding="latin-1")
    assert message in usage_error([*FAST, "--episodes", "5", "--out", str(run3), "--resume"], capsys)


def test_out_in_a_new_directory_is_created(tmp_path):
    out = tmp_path / "new" / "deeper" / "x.jsonl"
    assert main([*FAST, "--out", str(out)]) == 0
    assert len(_lines(out)) == 1 and (tmp_path / "new" / "deeper" / "x.jsonl.config.json").exists()


def _read_only_dir(tmp_path) -> str:
    if os.geteuid() == 0:  # root writes anywhere it may chmod; sysfs refuses new files even to root
        return "/sys/torchact_probe"
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    return str(d)


@pytest.mark.parametrize("target, message", [
    ("readonly", "cannot write"),
    ("/dev/full", "not a regular file"),
    ("dir", "is a directory"),
])
def test_out_that_cannot_be_written(tmp_path, capsys, target, message):
    out = {"readonly": lambda: os.path.join(_read_only_dir(tmp_path), "x.jsonl"), "/dev/full": lambda: "/dev/full",
           "dir": lambda: str(tmp_path)}[target]()
    assert message in usage_error([*FAST, "--out", out], capsys)


def test_disk_full_in_the_middle_of_a_run_keeps_whole_records(tmp_path, capsys, monkeypatch):
    import torchact.results as results

    out = tmp_path / "r.jsonl"
    real, calls = results.write_record, []

    def flaky(f, rec):
        calls.append(rec["episode"])
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real(f, rec)
    monkeypatch.setattr(results, "write_record", flaky)
    capsys.readouterr()
    assert main([*FAST, "--episodes", "5", "--out", str(out)]) == 2
    err = capsys.readouterr()
    assert "error: --out" in err.err and "No space left on device" in err.err and "Traceback" not in err.err
    assert "summary: 2 episodes" in err.out
    assert [r["episode"] for r in _lines(out)] == [0, 1]


def test_sink_writes_in_episode_order_and_generates_episodes_lazily(tmp_path):
    sink = ResultsSink(str(tmp_path / "s.jsonl"), {"problem": "p"}, episodes=10**12, problem="p").open()
    todo = sink.todo()
    assert iter(todo) is todo and sink.remaining == 10**12  # a generator, not a list of 10^12 episodes
    assert [next(todo) for _ in range(3)] == [0, 1, 2]
    rec = lambda e: {"problem": "p", "episode": e}  # noqa: E731
    assert sink.put(rec(1)) == [] and sink.put(rec(2)) == []
    assert [r["episode"] for r in sink.put(rec(0))] == [0, 1, 2]
    with pytest.raises(ResultsError, match="delivered twice"):
        sink.put(rec(1))
    sink.close()
    assert [r["episode"] for r in _lines(tmp_path / "s.jsonl")] == [0, 1, 2]


def test_a_billion_episodes_start_at_once_and_stop_cleanly(tmp_path, capsys, monkeypatch):
    import torchact.run as run

    real, n = run.run_one, []

    def counted(*a, **k):
        n.append(1)
        if len(n) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)
    monkeypatch.setattr(run, "run_one", counted)
    with peak_bytes() as mem:
        assert main([*FAST, "--episodes", str(10**9), "--out", str(tmp_path / "r.jsonl")]) == 130
    assert mem["peak"] < 64 * 2**20, mem  # a list of 10^9 episodes would be gigabytes: generated lazily
    out = capsys.readouterr()
    assert "summary: 2 episodes" in out.out and "interrupted: 2 of 1000000000" in out.err


def test_sweep_refuses_existing_results_without_resume(tmp_path, capsys):
    from torchact.sweep import main as sweep_main

    d = tmp_path / "s"
    base = ["tmaze", "--episodes", "1", "--sims", "4", "--grid", "kappa=1", "--out-dir", str(d), "--quiet"]
    assert sweep_main(base) == 0
    assert "already exists" in usage_error_sweep(sweep_main, base, capsys)
    assert sweep_main(base + ["--overwrite"]) == 0


def usage_error_sweep(fn, argv, capsys) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        fn(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_workers_under_sigint_print_the_summary_and_keep_whole_episodes(tmp_path, capsys):
    """Ctrl-C with workers, and a second run on the file while the first holds it (issue 24). No sleep and no
    timeout: the run's own episode lines on stdout are the readiness signal (issue 24 item 7)."""
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, "-m", "torchact.run", "tmaze", "--sims", "8", "--episodes", "5000", "--workers", "2",
           "--threads", "1", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # its own process group: Ctrl-C reaches every worker too; and SIGINT at its default (a suite started in
    # the background by a shell has it ignored, and the run then finished its 5000 episodes with exit 0)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        seen = 0
        for line in proc.stdout:  # one line per episode written: ready once two are in the file
            seen += line.startswith("episode ")
            if seen >= 2:
                break
        assert seen >= 2, proc.stderr.read()
        # a second writer while the first holds the file: one line naming the holder, the file untouched
        msg = usage_error([*FAST, "--episodes", "5000", "--out", str(out), "--resume"], capsys)
        assert f"is being written by process {proc.pid}" in msg, msg
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        rest, stderr = proc.communicate()
        stdout = line + rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
    recs = _lines(out)
    assert f"summary: {len(recs)} episodes" in stdout
    assert [r["episode"] for r in recs] == list(range(len(recs)))
    # resume with workers: no episode lost or duplicated, the same records as one uninterrupted run
    total = len(recs) + 4
    assert main([*FAST, "--episodes", str(total), "--workers", "2", "--threads", "1", "--out", str(out),
                 "--resume"]) == 0
    ref = tmp_path / "ref.jsonl"
    assert main([*FAST, "--episodes", str(total), "--out", str(ref)]) == 0
    assert _untimed(_lines(out)) == _untimed(_lines(ref))


# ---------------------------------------------------------------------------------------------------
# flags, config files, checkpoints: one error line each
# ---------------------------------------------------------------------------------------------------
def _tiger_static(tmp_path) -> str:
    p = tmp_path / "tiger_static.pomdp"
    text = (ROOT / "examples" / "tiger.pomdp").read_text()
    text = text.replace("T: open-left\nuniform", "T: open-left\nidentity").replace("T: open-right\nuniform",
                                                                                   "T: open-right\nidentity")
    assert text.count("identity") == 3
    p.write_text(text)
    return str(p)


def _pomdp(tmp_path, text) -> str:
    p = tmp_path / "x.pomdp"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("argv, message", [
    (["--seed", str(2**64)], "the largest torch takes"),
    (["--seed", str(2**64 - 1), "--episodes", "2"], "the largest torch takes"),
    (["--gamma", "1e308"], "--gamma must be in [0, 1000000.0]"),
    (["--kappa", "1e308"], "--kappa must be in [0, 1000000.0]"),
    (["pomdp", "--reward-scale", "1e308"], "C[reward]: non-finite value"),
    (["pomdp", "--reward-scale", "1e5"], "C[reward]: value -1e+07 at index 0 exceeds"),
    (["--delta", "0.999999999"], "d_max=916290758"),
    (["--delta", "0.9999999"], "selection noise per iteration"),
    (["--batch", "100000000", "--sims", "100000000"], "batch K=100000000"),
    (["rocksample", "--n", "30", "--k", "14", "--layout", "random"], "14745600 joint states"),
    (["rocksample", "--n", "100", "--k", "14", "--layout", "random"], "163840000 joint states"),
    (["rocksample", "--n", "3", "--k", "100000", "--layout", "random", "--model", "factorised"],
     "RockSample(3,100000): the factored model"),
    (["--pomdp", "/dev/zero"], "/dev/zero: not a text file"),
    (["--pomdp", "DIR"], "cannot read the file"),
    (["--pomdp", "STATES9M"], "a count of states of at most 2000000"),
    (["--pomdp", "STATESxACTIONS"], "1500000 states x 10 actions = 15000000 rows"),
    (["--config", "BINARY"], "is not UTF-8 text"),
    (["--config", "DIR"], "is a directory"),
    (["--logdir", "/dev/full"], "--logdir /dev/full: cannot write TensorBoard events"),
    (["--plot-tree", "/dev/full/x.png"], "--plot-tree /dev/full/x.png: cannot write it"),
    (["--threads", "100000"], "--threads 100000: at most"),
    (["--workers", "100000", "--episodes", "2"], "--workers 100000: at most"),
])
def test_probe_is_one_error_line(tmp_path, capsys, argv, message):
    subst = {"DIR": str(tmp_path), "BINARY": str(tmp_path / "b.toml")}
    (tmp_path / "b.toml").write_bytes(bytes(range(256)))
    head = "discount: 0.9\nvalues: reward\n"
    files = {"STATES9M": head + "states: 9000000\nactions: 1\nobservations: 1\nT: * identity\nO: * uniform\n",
             "STATESxACTIONS": head + "states: 1500000\nactions: 10\nobservations: 1\nT: * identity\n"}
    argv = [_pomdp(tmp_path, files[a]) if a in files else subst.get(a, a) for a in argv]
    with peak_bytes() as mem:
        msg = usage_error(argv + ["--quiet"], capsys)
    assert message in msg, msg
    # refused before any large allocation (a .pomdp's read holds its 256 MiB bound of bytes for a moment)
    assert mem["peak"] < 512 * 2**20, mem


def test_static_tiger_from_a_pomdp_file_runs(tmp_path):
    """Tiger written with identity T for every action: the tiger's side is a static context, not absorbing."""
    out = tmp_path / "t.jsonl"
    assert main(["--pomdp", _tiger_static(tmp_path), "--sims", "16", "--max-steps", "3", "--quiet",
                 "--out", str(out)]) == 0
    assert _lines(out)[0]["steps"] == 3


# -- checkpoints --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from torchact.amortised import FeatureLayout, ValueNet, save_checkpoint

    tm = problems.make("tmaze")
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    layout = FeatureLayout.for_model(tm.model, 4)
    save_checkpoint(path, ValueNet(layout, hidden=(4,), embed=4), target="subtree", problem=tm,
                    search={"delta": 0.9, "backup": "mean"})
    return path


def test_checkpoint_at_another_delta_is_refused(tiny_ckpt, capsys):
    assert main([*FAST, "--evaluator", f"amortised:{tiny_ckpt}"]) == 0  # tmaze's delta is 0.9: it fits
    msg = usage_error([*FAST, "--evaluator", f"amortised:{tiny_ckpt}", "--delta", "0.5"], capsys)
    assert "targets were generated with delta=0.9, the search uses delta=0.5" in msg


def test_checkpoint_without_metadata_keys(tiny_ckpt, tmp_path, capsys):
    blob = torch.load(tiny_ckpt, weights_only=True)
    meta = json.loads(blob["meta_json"])
    del meta["problem"], meta["features"]["max_depth"]
    bad = tmp_path / "nometa.pt"
    torch.save({"state_dict": blob["state_dict"], "meta_json": json.dumps(meta)}, bad)
    msg = usage_error([*FAST, "--evaluator", f"amortised:{bad}"], capsys)
    assert "lacks problem, features.max_depth" in msg


def test_garbage_checkpoint_message_gives_no_unsafe_advice(tmp_path, capsys):
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 300, dtype=np.uint8)))
    msg = usage_error([*FAST, "--evaluator", f"amortised:{bad}"], capsys)
    assert "not a loadable torchact checkpoint" in msg and "weights_only" not in msg


# ---------------------------------------------------------------------------------------------------
# the model: beliefs, C, static factors
# ---------------------------------------------------------------------------------------------------
def _model(C=(1.0, 0.0), B=None):
    A = np.array([[0.9, 0.2], [0.1, 0.8]])
    B = np.stack([np.eye(2), np.eye(2)[::-1]]) if B is None else B
    return GenerativeModel.from_dense(A=[A], B=B, C=[C], D=np.array([0.5, 0.5]))


@pytest.mark.parametrize("C", [(np.inf, 0.0), (-np.inf, 0.0), (1e308, 0.0), (2e6, 0.0)])
def test_C_must_be_finite_and_bounded(C):
    with pytest.raises(ModelError, match=r"C\[o0\]: (non-finite value|value .* exceeds)"):
        _model(C=C)


def test_check_belief_accepts_batches_and_names_each_fault():
    m = _model()
    m.check_belief(m.initial_belief())
    m.check_belief(m.belief_from_dense([torch.tensor([[0.2, 0.8], [1.0, 0.0], [0.5, 0.5]])]))  # a batch of 3
    bad = [
        (m.belief_from_dense([torch.tensor([[0.2, 0.3, 0.5]], dtype=torch.float64)]), "size 3, the factor has 2"),
        (m.belief_from_dense([torch.tensor([[0.2, 0.3]])]), "row 0 sums to 0.5"),
        (m.belief_from_dense([torch.tensor([[1.5, -0.5]])]), "negative probability -0.5"),
        (m.belief_from_dense([torch.tensor([[float("nan"), 1.0]])]), "non-finite value nan"),
        (Belief([torch.tensor([[0.5, 0.5]])] * 2, [None, None]), "has 2 factor marginals, the model has 1"),
    ]
    for b, msg in bad:
        with pytest.raises(ModelError, match=r"root belief, factor 'state': " + msg.replace("(", r"\(")
                           if "marginals" not in msg else "root belief: " + msg):
            m.check_belief(b)
    with pytest.raises(ModelError, match="expected a torchact Belief"):
        m.check_belief(torch.tensor([0.5, 0.5]))


def test_check_belief_on_a_sparse_factor():
    m = GenerativeModel.from_dense(A=[np.full((2, 6), 0.5)], B=np.stack([np.eye(6)[np.r_[1:6, 0]]]),
                                   D=np.full(6, 1 / 6), dense_limit=4)
    assert not m.dense[0]
    m.check_belief(m.initial_belief())
    b = m.initial_belief()
    with pytest.raises(ModelError, match=r"state index 9 \(row 0\) is outside \[0, 6\)"):
        m.check_belief(type(b)([b.val[0]], [torch.full_like(b.idx[0], 9)]))
    with pytest.raises(ModelError, match="given dense, but this model stores factor 'state'"):
        m.check_belief(type(b)([torch.full((1, 6), 1 / 6, dtype=torch.float64)], [None]))
    with pytest.raises(ModelError, match="row 0 sums to 2"):
        m.check_belief(type(b)([b.val[0] * 2], [b.idx[0]]), what="root belief")


def test_static_factor_is_not_absorbing_but_declared_masks_stay():
    static = np.stack([np.eye(2), np.eye(2)])  # every action keeps the state: a static context
    m = _model(B=static)
    assert m.absorbing == [None] and m.is_static(0)
    res = search(m, m.initial_belief(), config=SearchConfig(simulations=8, batch=2, delta=0.9),
                 generator=torch.Generator().manual_seed(0))
    assert res.stats["simulations"] == 8
    m2 = GenerativeModel.from_dense(A=[np.eye(2)], B=static, D=np.array([0.5, 0.5]), absorbing=[[True, False]])
    assert m2.absorbing[0].tolist() == [True, False]  # what a problem declares is kept
    # a factorised model: a static context beside a moving location with one absorbing state
    loc_B = np.stack([np.array([[0, 0, 0], [1, 0, 0], [0, 1, 1]], dtype=float)])  # 0 -> 1 -> 2, 2 stays
    m3 = GenerativeModel(factors=[Factor("loc", 3), Factor("ctx", 2)], actions=["go"],
                         transitions=[Transition(0, loc_B), Transition(1, np.eye(2))],
                         modalities=[Modality("o", 3, np.eye(3), parents=(0,))], D=[[1, 0, 0], [0.5, 0.5]])
    assert m3.absorbing[0].tolist() == [False, False, True] and m3.absorbing[1] is None


# ---------------------------------------------------------------------------------------------------
# .pomdp sizes
# ---------------------------------------------------------------------------------------------------
def test_pomdp_identity_is_counted_against_max_cells(monkeypatch):
    import torchact.pomdp_file as pf

    monkeypatch.setattr(pf, "MAX_CELLS", 150)
    head = "discount: 0.9 values: reward states: 100 actions: 1 observations: 1 "
    pf.parse_pomdp(head + "T: * identity O: * uniform")
    with pytest.raises(pf.PomdpError, match="cover 200 cells in all.*'identity' counting its diagonal"):
        pf.parse_pomdp(head + "T: * identity T: 0 identity O: * uniform")


def test_pomdp_identity_is_one_op_and_exact():
    import torchact.pomdp_file as pf

    with peak_bytes() as mem:
        spec = pf.parse_pomdp("discount: 0.9 values: reward states: 200000 actions: 2 observations: 1 "
                              "T: * identity T: 1 : 5 : 7 1.0 T: 1 : 5 : 5 0.0 O: * uniform")
    assert mem["peak"] < 128 * 2**20, mem  # the diagonal, never the 200000^2 cells
    a, s, s2, p = spec.T
    assert len(a) == 400000 and np.all(p == 1)
    assert np.all((s == s2) | ((a == 1) & (s == 5) & (s2 == 7)))  # the later entries override the diagonal


def test_pomdp_file_read_is_bounded(tmp_path, monkeypatch):
    import torchact.pomdp_file as pf

    monkeypatch.setattr(pf, "MAX_FILE_BYTES", 1000)
    f = tmp_path / "big.pomdp"
    f.write_text("# " + "x" * 2000 + "\n")
    with pytest.raises(pf.PomdpError, match="larger than 1000 bytes"):
        pf.load_pomdp(str(f))


@pytest.mark.parametrize("extra, message", [
    (["--epochs", "0"], "--epochs must be a positive integer"),
    (["--delta", "0.999999999"], "selection noise per iteration"),
    (["--hidden", "0"], "give positive widths"),
    (["--data", "GARBAGE"], "is not a torchact dataset (UnpicklingError"),
    (["--out", "DIR"], "is a directory"),
    (["--out", "POMDP"], "model.pomdp already exists (9 bytes); add --overwrite"),  # issue 24: it replaced it
    (["--out", "/dev/full"], "/dev/full is not a regular file"),
])
def test_train_cli_errors_are_one_line(tmp_path, capsys, extra, message):
    from train.amortised import main as train_main

    garbage = tmp_path / "g.pt"
    garbage.write_bytes(bytes(np.random.default_rng(2).integers(0, 256, 300, dtype=np.uint8)))
    (tmp_path / "model.pomdp").write_text("states: 2")
    extra = [{"GARBAGE": str(garbage), "DIR": str(tmp_path), "POMDP": str(tmp_path / "model.pomdp")}.get(a, a)
             for a in extra]
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        train_main(["--out", str(tmp_path / "ck.pt"), "--episodes", "1", "--sims", "4", "--epochs", "1", "--quiet",
                    *extra])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and "Traceback" not in err and "weights_only" not in err
