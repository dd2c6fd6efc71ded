"""Fuzz tests (hypothesis, derandomized, fixed example budgets): the CLI's flags and .pomdp files.

Every example must end in success or in one ``error:`` line with exit status 2: no traceback, no hang
(every successful run has a small simulation budget), no allocation beyond the guards' budgets.
"""
from __future__ import annotations

import atexit
import contextlib
import io
import os
import shutil
import tempfile
import tracemalloc

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torchact.model import ModelError  # noqa: E402
from problems.pomdp import build_model  # noqa: E402
from torchact.pomdp_file import PomdpError, parse_pomdp  # noqa: E402
from torchact.run import main  # noqa: E402

def fuzz(n: int):
    """A fixed budget of ``n`` examples, the same ones on every run (derandomized, no example database)."""
    return settings(max_examples=n, derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))

NUM = ["0", "1", "-1", "0.5", "nan", "inf", "-inf", "1e308", "1e-300", "x", "", "2", "1e6", "1e7",
       str(2**64), str(2**64 - 1), "0.999999999", "1.5"]
#: flag -> values (valid, edge and invalid ones)
FLAGS = {
    "--episodes": ["1", "2", "0", "-3", "x", "1e9"],
    "--seed": ["0", "7", "-1", str(2**64 - 1), str(2**64), "x", "1.5"],
    "--max-steps": ["1", "2", "0", "x"],
    "--seconds": ["0.01", "0", "-1", "nan", "1e308", "x"],
    "--batch": ["1", "3", "16", "0", "-2", str(10**8), "a"],
    "--expand": ["one", "all", "some"],
    "--kappa": NUM,
    "--gamma": NUM,
    "--delta": ["0.5", "0.9", "0", "1", "nan", "-0.1", "0.999999999", "0.9999999", "1e-300", "x"],
    "--epsilon": ["0.4", "0.1", "1e-300", "0", "1", "nan", "x"],
    "--root-action": ["efe", "visits", "best"],
    "--backup": ["mean", "sum", "max"],
    "--absorbing": ["terminal", "continue", "maybe"],
    "--planner": ["act", "fe", "uct", "nope"],
    "--evaluator": ["exact", "nope", "amortised", "amortised:/nonexistent.pt"],
    "--threads": ["1", "0", "x"],
    "--reward-prob": ["0.9", "1.5", "0.5", "nan", "x"],
    "--utility": NUM,
    "--context": ["left", "right", "random", "up"],
}
SIMS = ["1", "2", "4", "0", "-1", str(10**9), "x", "1e3"]
#: results paths: new, existing results, another file, a device, a directory, a missing directory
_TMP = tempfile.mkdtemp(prefix="torchact_fuzz_")
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)
with open(os.path.join(_TMP, "model.pomdp"), "w") as _f:
    _f.write("discount: 0.9\n")
OUTS = [os.path.join(_TMP, "r.jsonl"), os.path.join(_TMP, "model.pomdp"), "/dev/full", _TMP,
        os.path.join(_TMP, "new", "r.jsonl"), os.path.join(_TMP, "r.jsonl.config.json")]


@st.composite
def argvs(draw):
    argv = [draw(st.sampled_from(["tmaze", "tmaze", "nosuch", "binary_tree"]))]
    for flag in draw(st.lists(st.sampled_from(sorted(FLAGS)), max_size=6, unique=True)):
        argv += [flag, draw(st.sampled_from(FLAGS[flag]))]
    if draw(st.integers(0, 2)) == 0:  # results files, resumed or replaced
        argv += ["--out", draw(st.sampled_from(OUTS))]
        argv += draw(st.sampled_from([[], [], ["--resume"], ["--overwrite"], ["--resume", "--overwrite"]]))
    argv += ["--sims", draw(st.sampled_from(SIMS)), "--quiet"]  # a finite simulation budget, always
    if draw(st.booleans()):
        argv += ["--greedy"]
    return argv


def _run(argv) -> tuple[int, str]:
    """``main(argv)`` under a 256 KiB tree budget: since issue 24 the tree grows with use and ``--sims 10**9``
    runs until the tree reaches its memory budget (then it decides), so a small budget keeps it short."""
    err, out = io.StringIO(), io.StringIO()
    old = os.environ.get("TORCHACT_SEARCH_MEMORY")
    os.environ["TORCHACT_SEARCH_MEMORY"] = "256K"
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                code = main(argv)
            except SystemExit as e:
                code = e.code
    finally:
        if old is None:
            del os.environ["TORCHACT_SEARCH_MEMORY"]
        else:
            os.environ["TORCHACT_SEARCH_MEMORY"] = old
    return code, err.getvalue()


@fuzz(60)
@given(argvs())
def test_cli_flags_fuzz(argv):
    # the work is bounded by construction (a finite --sims, the 256 KiB tree budget of _run), not by a
    # wall-clock assertion (it flaked under load; issue 24)
    code, err = _run(argv)
    assert "Traceback" not in err, (argv, err)
    assert code in (0, 2), (argv, code, err)
    if code == 2:
        assert len([ln for ln in err.splitlines() if "error:" in ln]) == 1, (argv, err)


# ---------------------------------------------------------------------------------------------------
# .pomdp files
# ---------------------------------------------------------------------------------------------------
COUNTS = ["0", "-1", "9000000", str(10**12), "a b", "x y z", "2.5"]
VALUES = ["0", "1", "0.5", "0.25", "-0.5", "1.5", "nan", "1e308", "-1e308", "uniform", "identity", "10", "-100"]


def _row(draw, n: int) -> str:
    """n probabilities summing to 1 (mostly), or n values from the edge list."""
    if draw(st.integers(0, 5)) != 3:
        w = [draw(st.integers(0, 4)) for _ in range(n)]
        if not sum(w):
            w[0] = 1
        return " ".join(f"{x / sum(w):.6g}" for x in w)
    return " ".join(draw(st.sampled_from(VALUES)) for _ in range(n))


@st.composite
def pomdp_texts(draw):
    """Mostly well-formed files over 1-3 states (so that models get built), some mutated by one token."""
    S, A, O = draw(st.integers(1, 3)), draw(st.integers(1, 2)), draw(st.integers(1, 3))

    def pick(good, bad):  # the good value, or about one time in twenty an odd one
        return draw(st.sampled_from(bad)) if draw(st.integers(0, 19)) == 10 else good
    parts = [f"discount: {pick('0.95', ['1', '0', '1.5', 'x'])}", f"values: {pick('reward', ['cost', 'gain'])}",
             f"states: {pick(str(S), COUNTS)}", f"actions: {pick(str(A), COUNTS)}",
             f"observations: {pick(str(O), COUNTS)}"]
    if draw(st.booleans()):
        parts.append("start: " + draw(st.sampled_from(["uniform", _row(draw, S), "0", "include: 0", "exclude: 0"])))
    if draw(st.integers(0, 3)):
        parts += ["T: * uniform", "O: * uniform"]
    ref = lambda n: draw(st.sampled_from(["*"] + [str(i) for i in range(n)] + ["7"]))  # noqa: E731
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(["T", "O", "R"]))
        form = draw(st.integers(0, 3))
        if kind == "T":
            parts.append([f"T: {ref(A)} identity", f"T: {ref(A)} uniform", f"T: {ref(A)} : {ref(S)} {_row(draw, S)}",
                          f"T: {ref(A)} : {ref(S)} : {ref(S)} {draw(st.sampled_from(VALUES))}"][form])
        elif kind == "O":
            parts.append([f"O: {ref(A)} uniform", f"O: {ref(A)} : {ref(S)} {_row(draw, O)}",
                          f"O: {ref(A)} : {ref(S)} : {ref(O)} {draw(st.sampled_from(VALUES))}",
                          f"O: {ref(A)} identity"][form])
        else:
            v = draw(st.sampled_from(VALUES))
            parts.append([f"R: {ref(A)} : {ref(S)} : {ref(S)} : {ref(O)} {v}", f"R: {ref(A)} : * : * : * {v}",
                          f"R: {ref(A)} : {ref(S)} : {ref(S)} {_row(draw, O)}", f"R: {ref(A)} : {ref(S)} {v}"][form])
    toks = " \n".join(parts).split(" ")
    if toks and draw(st.integers(0, 5)) == 3:  # one token replaced by something odd
        toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(
            ["@", "#", ":", "*", "T", "\x00", "é", "9000000", str(10**12), "-1", "nan", "identity", ""]))
    return " ".join(toks) + "\n"


@fuzz(200)
@given(pomdp_texts())
def test_pomdp_file_fuzz(text):
    tracemalloc.start()  # a load-free bound on the work: no text makes the parser hold more than its caps
    try:
        try:
            spec = parse_pomdp(text, "fuzz.pomdp")
            build_model(spec)
        except (PomdpError, ModelError):
            pass
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 512 * 2**20, text
