"""Cassandra .pomdp files: the grammar, the tensors, errors, a fuzz test, the environment and the CLI."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchact.efe import efe, propagate
from torchact.model import ModelError
from problems.pomdp import PomdpEnv, build_model, reward_distribution
from torchact.pomdp_file import PomdpError, PomdpParseError, load_pomdp, parse_pomdp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIGER = os.path.join(ROOT, "examples", "tiger.pomdp")
CHEESE = os.path.join(ROOT, "examples", "cheese.pomdp")

HEAD = "discount: 0.9\nvalues: reward\nstates: a b c\nactions: x y\nobservations: o p\n"


def T_ok(extra: str = "") -> str:
    """A complete small file (T identity, O uniform) with ``extra`` entries appended."""
    return HEAD + "T: * identity\nO: * uniform\n" + extra


# --------------------------------------------------------------------------------------------------
# The classic problems
# --------------------------------------------------------------------------------------------------
def test_tiger_tensors():
    s = load_pomdp(TIGER)
    assert s.discount == 0.95 and s.values == "reward"
    assert s.states == ["tiger-left", "tiger-right"]
    assert s.actions == ["listen", "open-left", "open-right"]
    assert s.observations == ["tiger-left", "tiger-right"]
    np.testing.assert_allclose(s.start, [0.5, 0.5])
    T = s.T_dense()
    np.testing.assert_allclose(T[0], np.eye(2))
    np.testing.assert_allclose(T[1], 0.5)
    np.testing.assert_allclose(T[2], 0.5)
    O = s.O_dense()
    np.testing.assert_allclose(O[0], [[0.85, 0.15], [0.15, 0.85]])
    np.testing.assert_allclose(O[1:], 0.5)
    R = s.R_dense()
    np.testing.assert_allclose(R[0], -1)
    np.testing.assert_allclose(R[1, 0], -100)
    np.testing.assert_allclose(R[1, 1], 10)
    np.testing.assert_allclose(R[2, 0], 10)
    np.testing.assert_allclose(R[2, 1], -100)


def test_tiger_model():
    m = build_model(load_pomdp(TIGER), reward_scale=0.5)
    assert [x.name for x in m.modalities] == ["observation", "reward"]
    assert m.modalities[1].pre_action and m.modalities[1].labels == ["-100", "-1", "10"]
    # B[u][s', s] = T(s' | s, u)
    np.testing.assert_allclose(m.B[0].table.to_dense().numpy(), load_pomdp(TIGER).T_dense().transpose(0, 2, 1))
    # A_obs[u][o, s'] = O(o | s', u), action-dependent
    assert m.A[0].table.action_dependent
    np.testing.assert_allclose(m.A[0].table.to_dense().numpy()[0], [[0.85, 0.15], [0.15, 0.85]])
    # reward: R(s, a) deterministic -> an index map [U, S] over the distinct values
    assert m.A[1].table.index.shape == (3, 2, 1)
    assert m.A[1].table.index[..., 0].tolist() == [[1, 1], [0, 2], [2, 0]]
    # ln C = log_softmax(scale * reward)
    torch.testing.assert_close(m.lnC[1], torch.log_softmax(0.5 * torch.tensor([-100.0, -1.0, 10.0],
                                                                              dtype=torch.float64), 0))
    torch.testing.assert_close(m.lnC[0], torch.full((2,), -math.log(2), dtype=torch.float64))


def test_tiger_one_step_efe_closed_form():
    """G(u) at the uniform belief: reward risk + observation risk + ambiguity (eq. 8), by hand."""
    scale = 1.0
    m = build_model(load_pomdp(TIGER), reward_scale=scale)
    lnC = torch.log_softmax(scale * torch.tensor([-100.0, -1.0, 10.0], dtype=torch.float64), 0)
    h85 = -(0.85 * math.log(0.85) + 0.15 * math.log(0.15))
    listen = -float(lnC[1]) + 0.0 + h85                          # reward sure -1; obs uniform; amb H(.85)
    open_ = (0.5 * math.log(0.5) * 2 - 0.5 * float(lnC[0] + lnC[2])) + 0.0 + math.log(2)
    b = m.initial_belief().select(torch.zeros(3, dtype=torch.long))
    u = torch.arange(3)
    g = efe(m, b, u, propagate(m, b, u))
    assert g.tolist() == pytest.approx([listen, open_, open_], abs=1e-9)


def test_cheese_maze_tensors():
    s = load_pomdp(CHEESE)
    assert len(s.states) == 11 and s.actions == ["north", "south", "east", "west"] and len(s.observations) == 7
    idx = {n: k for k, n in enumerate(s.states)}
    start = np.full(11, 0.1)
    start[idx["cheese"]] = 0
    np.testing.assert_allclose(s.start, start)                      # start exclude: cheese
    T = s.T_dense()
    assert T.sum(2) == pytest.approx(np.ones((4, 11)))
    south, east, west, north = 1, 2, 3, 0
    assert T[south, idx["mid2"], idx["cheese"]] == 1
    assert T[east, idx["top0"], idx["top1"]] == 1 and T[east, idx["top0"], idx["top0"]] == 0
    assert T[west, idx["top0"], idx["top0"]] == 1                   # a wall: stay
    assert T[north, idx["top2"], idx["top2"]] == 1
    np.testing.assert_allclose(T[:, idx["cheese"]], np.broadcast_to(start, (4, 11)))  # restart
    O = s.O_dense()
    assert (O.max(2) == 1).all()
    obs = [s.observations[k] for k in O[0].argmax(1)]
    assert obs == ["nw", "ns", "n", "ns", "ne", "ew", "ew", "ew", "esw", "cheese", "esw"]
    m = build_model(s)
    assert not m.A[0].table.action_dependent                        # O is the same for every action
    assert m.modalities[1].labels == ["0", "1"]
    # the reward depends on s' only: P(reward 1 | s, a) = T(cheese | s, a)
    R = m.A[1].table.to_dense().numpy()                             # [U, 2, S]
    np.testing.assert_allclose(R[:, 1, :], T[:, :, idx["cheese"]])


# --------------------------------------------------------------------------------------------------
# Grammar forms
# --------------------------------------------------------------------------------------------------
def test_counts_names_and_numeric_references():
    s = parse_pomdp("discount: 0.5 values: cost states: 3 actions: 2 observations: 2\n"
                    "T: 0 identity T: 1 : 0 : 2 1.0 T: 1 : 0 : 0 0 T: 1 : 1 uniform T: 1 : 2 0 0 1\n"
                    "O: * : * : 0 1.0\nR: 1 : 2 : 0 : 1 4.5")
    assert s.states == ["0", "1", "2"] and s.actions == ["0", "1"]
    T = s.T_dense()
    np.testing.assert_allclose(T[1], [[0, 0, 1], [1 / 3] * 3, [0, 0, 1]])
    assert s.reward(1, 2, 0, 1) == -4.5                             # values: cost -> reward = -cost
    assert s.reward(0, 2, 0, 1) == 0


def test_names_and_indices_mix():
    s = parse_pomdp(T_ok("T: y : 2 : a 1.0\nT: y : c : c 0.0\nR: 1 : b : * : p 2"))
    assert s.T_dense()[1, 2].tolist() == [1, 0, 0]
    assert s.reward(1, 1, 0, 1) == 2 and s.reward(1, 1, 0, 0) == 0


@pytest.mark.parametrize("start,expected", [
    ("start: 0.2 0.3 0.5", [0.2, 0.3, 0.5]),
    ("start: uniform", [1 / 3] * 3),
    ("start: b", [0, 1, 0]),
    ("start include: a c", [0.5, 0, 0.5]),
    ("start exclude: a", [0, 0.5, 0.5]),
    ("start include: 1", [0, 1, 0]),
    ("", [1 / 3] * 3),                                            # omitted: uniform
])
def test_start_forms(start, expected):
    s = parse_pomdp(HEAD + start + "\nT: * identity O: * uniform")
    np.testing.assert_allclose(s.start, expected)


def test_T_forms_and_overrides():
    text = HEAD + """
T: x                       # matrix
0.5 0.5 0.0
0.0 1.0 0.0
0.0 0.0 1.0
T: y uniform               # matrix uniform
T: y : a                   # row
0.1 0.2 0.7
T: y : b uniform           # row uniform (it was already: overrides with the same)
T: y : c : a 0.0           # point entries, later entries win cell by cell
T: y : c : b 0.0
T: y : c : c 1.0
T: * : * : * 0.0           # wildcard everything to 0 ...
T: * identity              # ... then identity: everything is back to a valid T
T: x : a : a 0.25          # identity then point overrides
T: x : a : b 0.75
O: * uniform
"""
    T = parse_pomdp(text).T_dense()
    np.testing.assert_allclose(T[0], [[0.25, 0.75, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(T[1], np.eye(3))
    text2 = HEAD + "T: x identity T: y uniform T: y : a 0.1 0.2 0.7 T: y : c : a 0 T: y : c : b 0 T: y : c : c 1\n" \
                   "T: * : b 0 1 0 O: * uniform"
    T2 = parse_pomdp(text2).T_dense()
    np.testing.assert_allclose(T2[1], [[0.1, 0.2, 0.7], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(T2[0], np.eye(3))


def test_O_forms():
    text = HEAD + """T: * identity
O: x                 # matrix S x O
1.0 0.0
0.5 0.5
0.0 1.0
O: y uniform
O: y : b 0.9 0.1     # row
O: y : c uniform     # row uniform
O: y : a : o 0.3     # points
O: y : a : p 0.7
O: * : * : p 0.0     # wildcards ...
O: * : * : o 1.0     # ... everything o
O: x : c : o 0.25
O: x : c : p 0.75
"""
    O = parse_pomdp(text).O_dense()
    np.testing.assert_allclose(O[0], [[1, 0], [1, 0], [0.25, 0.75]])
    np.testing.assert_allclose(O[1], [[1, 0], [1, 0], [1, 0]])
    O2 = parse_pomdp(HEAD + "T: * identity O: x 1 0 .5 .5 0 1 O: y uniform O: y : b 0.9 0.1").O_dense()
    np.testing.assert_allclose(O2[1], [[0.5, 0.5], [0.9, 0.1], [0.5, 0.5]])
    np.testing.assert_allclose(O2[0], [[1, 0], [0.5, 0.5], [0, 1]])


def test_R_forms_and_overrides():
    text = T_ok("""
R: * : * : * : * -1       # everything
R: x : a                  # matrix S' x O
1 2
3 4
5 6
R: y : b : c              # row over O
7 8
R: y : b : c : p 9        # point overrides the row's cell
R: x : a : b : * 0        # wildcard over o overrides the matrix's row
""")
    R = parse_pomdp(text).R_dense()
    np.testing.assert_allclose(R[0, 0], [[1, 2], [0, 0], [5, 6]])
    np.testing.assert_allclose(R[1, 1, 2], [7, 9])
    assert R[1, 0, 0, 0] == -1 and R[0, 2, 1, 1] == -1


def test_comments_and_whitespace():
    text = "# head\ndiscount:0.9 values :reward\nstates:\n a\n b # two\nactions: x observations: o#c\n" \
           "T:x\n1.0 0.0\n0.0\n1.0\nO : x : * : o 1.0 # end"
    s = parse_pomdp(text)
    assert s.states == ["a", "b"] and s.observations == ["o"]
    np.testing.assert_allclose(s.T_dense()[0], np.eye(2))


def test_reward_on_next_state_and_observation_is_exact():
    """R(s, a, s', o) depending on s' and o: P(v | s, a) = sum T O [R = v], checked by brute force."""
    text = HEAD + """
T: x 0.2 0.8 0.0  0.0 0.5 0.5  1.0 0.0 0.0
T: y uniform
O: x 0.6 0.4  0.1 0.9  0.5 0.5
O: y : * 0.3 0.7
R: * : * : * : * 1
R: x : * : b : p 5
R: y : a : c : * -2
R: y : c : * : o 3
"""
    s = parse_pomdp(text)
    values, (a, k, si, p) = reward_distribution(s)
    T, O, R = s.T_dense(), s.O_dense(), s.R_dense()
    brute = np.zeros((2, len(values), 3))
    for u in range(2):
        for s0 in range(3):
            for s2 in range(3):
                for o in range(2):
                    brute[u, list(values).index(R[u, s0, s2, o]), s0] += T[u, s0, s2] * O[u, s2, o]
    got = np.zeros_like(brute)
    got[a, k, si] = p
    np.testing.assert_allclose(got, brute, atol=1e-12)
    m = build_model(s, reward_scale=2.0)
    np.testing.assert_allclose(m.A[1].table.to_dense().numpy(), brute, atol=1e-12)
    # expected reward under the modality = E over T and O of R
    er = (brute * values[None, :, None]).sum(1)
    np.testing.assert_allclose(er, np.einsum("uij,ujo,uijo->ui", T, O, R), atol=1e-12)


def test_large_file_is_sparse():
    """A 6,000-state chain written entry by entry parses without dense S x S arrays and is held sparse
    (beliefs of factors above DENSE_FACTOR_LIMIT = 4096 states are sparse)."""
    S = 6_000
    lines = [f"discount: 0.95\nvalues: reward\nstates: {S}\nactions: fwd stay\nobservations: end mid\n"
             f"start include: 0\n"]
    lines.append("T: stay identity")
    lines += [f"T: fwd : {i} : {min(i + 1, S - 1)} 1.0" for i in range(S)]
    lines.append("O: * : * : mid 1.0")
    lines.append(f"O: * : {S - 1} : mid 0.0")
    lines.append(f"O: * : {S - 1} : end 1.0")
    lines.append(f"R: fwd : {S - 2} : * : * 10")
    s = parse_pomdp("\n".join(lines))
    m = build_model(s)
    assert len(s.T[0]) == 2 * S
    assert m.dense == [False]                                         # beliefs held sparse
    assert m.B[0].table.index.shape == (2, S, 1)                      # one entry per column
    b = m.initial_belief()
    assert b.idx[0] is not None and b.val[0].shape[1] == 1


# --------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------
def test_parse_error_names_file_line_column_and_expected():
    with pytest.raises(PomdpParseError) as e:
        parse_pomdp(HEAD + "T: x : a : b\nO: * uniform", "bad.pomdp")
    err = e.value
    assert (err.filename, err.line, err.col) == ("bad.pomdp", 7, 1)
    assert "expected a probability" in str(err) and str(err).startswith("bad.pomdp:7:1:")
    with pytest.raises(PomdpParseError, match=r"f:2:9: expected ':' after 'values'"):
        parse_pomdp("discount: 0.9\nvalues  reward", "f")
    with pytest.raises(PomdpParseError, match="expected 'reward' or 'cost'"):
        parse_pomdp("values: gain")
    with pytest.raises(PomdpParseError, match=r"preamble line\(s\) observations:"):
        parse_pomdp("discount: 0.9 values: reward states: 2 actions: 2 T: * identity")
    with pytest.raises(PomdpParseError, match=r"'@'"):
        parse_pomdp(HEAD + "T: x @")
    with pytest.raises(PomdpParseError, match=r"expected .*number 3 of 3.*found end of file"):
        parse_pomdp(HEAD + "T: x : a 0.5 0.5")
    with pytest.raises(PomdpParseError, match="'identity' needs as many observations as states"):
        parse_pomdp(HEAD + "T: * identity O: x identity")
    with pytest.raises(PomdpParseError, match="discount factor in"):
        parse_pomdp("discount: 1.5")
    with pytest.raises(PomdpParseError, match="a count of states of at most"):
        parse_pomdp("discount: 0.9 values: reward states: 99999999999 actions: 2 observations: 2")
    with pytest.raises(PomdpError, match="cover 32000000 cells in all"):  # refused before any allocation
        parse_pomdp("discount: 0.9 values: reward states: 4000 actions: 2 observations: 2 T: * uniform")


def test_unknown_names_and_indices():
    with pytest.raises(PomdpError, match=r"<string>:8:4: unknown action 'z'; the actions are x, y"):
        parse_pomdp(T_ok("T: z identity"))
    with pytest.raises(PomdpError, match="unknown state 'q'"):
        parse_pomdp(T_ok("R: x : q : * : * 1"))
    with pytest.raises(PomdpError, match="unknown observation 'w'"):
        parse_pomdp(T_ok("O: x : a : w 1.0"))
    with pytest.raises(PomdpError, match="state index 3 out of range"):
        parse_pomdp(T_ok("T: x : 3 : 0 1.0"))
    with pytest.raises(PomdpError, match="listed twice"):
        parse_pomdp("states: a b a")
    with pytest.raises(PomdpError, match="given twice"):
        parse_pomdp("discount: 0.9 discount: 0.8")
    with pytest.raises(PomdpError, match="'discount' is given twice"):
        parse_pomdp(T_ok("discount: 0.5"))
    with pytest.raises(PomdpError, match="'start' is given twice"):
        parse_pomdp(HEAD + "start: uniform start: a T: * identity")
    with pytest.raises(PomdpError, match="'start' must come before every T, O and R entry"):
        parse_pomdp(T_ok("start: uniform"))


def test_probabilities_that_do_not_sum_to_one_name_the_entry():
    with pytest.raises(PomdpError, match=r"T for action 'x', state 'a' sums to 1.1, expected 1 .*entries at line\(s\) 6, 8$"):
        parse_pomdp(T_ok("T: x : a : b 0.1\n"))
    with pytest.raises(PomdpError, match=r"O for action 'y', next state 'c' sums to 0.9"):
        parse_pomdp(T_ok("O: y : c 0.5 0.4"))
    with pytest.raises(PomdpError, match=r"T for action 'x', state 'a' sums to 0, .*no entry defines it"):
        parse_pomdp(HEAD + "T: y identity O: * uniform")
    with pytest.raises(PomdpError, match="start: probabilities sum to 0.9"):
        parse_pomdp(HEAD + "start: 0.3 0.3 0.3")
    with pytest.raises(PomdpError, match="negative probability"):
        parse_pomdp(T_ok("T: x : a 1.5 -0.5 0"))
    # within the tolerance: accepted and renormalised
    s = parse_pomdp(T_ok("T: x : a 0.33333 0.33333 0.33333"))
    assert s.T_dense()[0, 0].sum() == pytest.approx(1, abs=1e-15)


def test_reward_scale_is_validated():
    with pytest.raises(ValueError, match="reward_scale"):
        build_model(load_pomdp(TIGER), reward_scale=-1)


def test_missing_file():
    with pytest.raises(PomdpError, match="cannot read"):
        load_pomdp(os.path.join(ROOT, "examples", "nope.pomdp"))


# --------------------------------------------------------------------------------------------------
# Fuzz: a mutated file gives a model or the parser's own error, never another exception or a hang
# --------------------------------------------------------------------------------------------------
with open(TIGER) as _fh:
    _TIGER_TEXT = _fh.read()
with open(CHEESE) as _fh:
    _CHEESE_TEXT = _fh.read()
_PIECES = [":", "*", " ", "\n", "#", "-", "0", "1", "0.5", "1e9", "99999999", "uniform", "identity", "T:", "O:",
           "R:", "start:", "states:", "include:", "exclude:", "listen", "tiger-left", "x", "-100", ".", "é", "\t"]


@st.composite
def _mutants(draw):
    text = draw(st.sampled_from([_TIGER_TEXT, _CHEESE_TEXT]))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 12)))
        op = draw(st.sampled_from(["delete", "insert", "replace"]))
        piece = draw(st.sampled_from(_PIECES))
        if op == "delete":
            text = text[:i] + text[j:]
        elif op == "insert":
            text = text[:i] + piece + text[i:]
        else:
            text = text[:i] + piece + text[j:]
    return text


@settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(_mutants())
def test_fuzz_mutated_files(text):
    try:
        spec = parse_pomdp(text, "fuzz.pomdp")
    except PomdpError:
        return
    try:
        model = build_model(spec)  # a file the parser accepts builds a valid model ...
    except ModelError as e:  # ... or is refused with the fault named (rewards too large for finite C)
        assert "C[reward]" in str(e)
        return
    assert model.num_states == spec.num_states
    env = PomdpEnv(spec)
    env.reset(0)
    env.step(0)


# --------------------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------------------
def test_env_samples_the_file():
    spec = load_pomdp(TIGER)
    env = PomdpEnv(spec)
    assert env.discount == 0.95
    assert env.reset(5) == [None, None]
    first = env.state
    hits = 0
    for _ in range(2000):
        r = env.step(0)                                             # listen
        assert r.reward == -1 and not r.done and r.observation[1] is None
        hits += r.observation[0] == first
    assert env.state == first                                       # listening never moves the tiger
    assert abs(hits / 2000 - 0.85) < 0.03
    r = env.step(1 if first == 0 else 2)                            # open the tiger's door
    assert r.reward == -100
    # the same seed gives the same episode
    runs = []
    for _ in range(2):
        env.reset(11)
        runs.append([(env.step(u).observation[0], env.state) for u in (0, 0, 1, 0, 2, 0)])
    assert runs[0] == runs[1]


def test_cheese_env_rewards_arrival():
    spec = load_pomdp(CHEESE)
    env = PomdpEnv(spec)
    env.reset(0)
    idx = {n: k for k, n in enumerate(spec.states)}
    env.state = idx["mid2"]
    r = env.step(1)  # south, into the cheese
    assert r.reward == 1 and env.state == idx["cheese"] and spec.observations[r.observation[0]] == "cheese"
    r = env.step(0)  # any action restarts elsewhere, with no reward
    assert r.reward == 0 and env.state != idx["cheese"]


# --------------------------------------------------------------------------------------------------
# CLI and the Tiger agent
# --------------------------------------------------------------------------------------------------
def test_cli_pomdp_shorthand(tmp_path, capsys):
    from torchact.run import main
    out = tmp_path / "tiger.jsonl"
    rc = main(["--pomdp", TIGER, "--episodes", "2", "--sims", "6", "--max-steps", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(rows) == 2 and all(r["problem"] == "pomdp" and r["steps"] == 3 for r in rows)
    assert rows[0]["file"] == TIGER and rows[0]["reward_scale"] == 1.0 and "start_state" in rows[0]
    assert all(a in ("listen", "open-left", "open-right") for r in rows for a in r["actions"])
    assert "summary: 2 episodes" in capsys.readouterr().out
    rc = main([f"--pomdp={CHEESE}", "--episodes", "1", "--sims", "4", "--max-steps", "2", "--reward-scale", "2",
               "--quiet"])
    assert rc == 0


def test_cli_reports_a_bad_file(tmp_path, capsys):
    from torchact.run import main
    bad = tmp_path / "bad.pomdp"
    bad.write_text(HEAD + "T: x : a : b\n")
    with pytest.raises(SystemExit) as e:
        main(["--pomdp", str(bad), "--episodes", "1"])
    assert e.value.code == 2
    assert f"{bad}:7:1: expected a probability" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--pomdp"])


def _tiger_episodes(n: int, **config):
    """``n`` seeded Tiger episodes (seeds 0..n-1, 20 steps); returns discounted returns and listen-first flags."""
    from problems import make
    from torchact.agent import run_episode
    from torchact.search import ActPlanner, SearchConfig
    p = make("pomdp", file=TIGER)
    planner = ActPlanner(p.model, SearchConfig(**{**p.defaults, **config}))
    rets, listened = [], []
    for seed in range(n):
        rec = run_episode(p.env, p.model, planner, seed=seed, max_steps=20)
        first_open = next((i for i, a in enumerate(rec.actions) if a != "listen"), len(rec.actions))
        rets.append(rec.discounted_return)
        listened.append(first_open > 0)
    return np.array(rets), np.array(listened)


#: The Tiger agent's search: AcT at depth 1 (``epsilon = delta`` gives ``d_max = 1``), see docs/pomdp.md:
#: with the core defaults (``d_max = 18``, running-mean backup) the agent opens after a single listen.
TIGER_DEPTH1 = {"epsilon": 0.95}


def test_tiger_depth1_decision_rule():
    """One-step AcT on Tiger listens at q = 0.5 and 0.85 and opens the safe door at q = 0.97 (2 net listens)."""
    from torchact.search import SearchConfig, search
    m = build_model(load_pomdp(TIGER))
    cfg = SearchConfig(simulations=100, delta=0.95, greedy=True, **TIGER_DEPTH1)
    assert cfg.max_depth == 1
    acts = []
    for q in (0.5, 0.85, 0.97, 0.03):
        b = m.belief_from_dense([torch.tensor([[q, 1 - q]])])
        acts.append(m.actions[search(m, b, config=cfg, generator=torch.Generator().manual_seed(0)).action])
    assert acts == ["listen", "listen", "open-right", "open-left"]


def test_tiger_listens_before_opening():
    rets, listened = _tiger_episodes(8, **TIGER_DEPTH1)
    assert listened.all()


@pytest.mark.slow
def test_tiger_100_episodes_positive_return():
    """Measured: discounted return 8.36 +- 3.06 (s.e.), 100/100 episodes listen first (docs/pomdp.md)."""
    rets, listened = _tiger_episodes(100, **TIGER_DEPTH1)
    assert listened.mean() > 0.9
    assert rets.mean() > 0
