"""Issue 18, a researcher's first hour: the plugin path, never-silent terminal starts, static factors in every
encoding, the one-step explanation, observations in the records, to_pymdp's names, and the three encodings."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

import problems
from torchact import ActPlanner, Factor, GenerativeModel, Modality, ModelError, SearchConfig, StepResult, Transition
from torchact import efe_terms, propagate, run_episode
from torchact.explain import explain, one_step_terms
from problems.pomdp import build_model as build_pomdp
from torchact.pomdp_file import load_pomdp, parse_pomdp
from torchact.pymdp_io import from_pymdp, to_pymdp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EX = os.path.join(ROOT, "examples")


def H(*p: float) -> float:
    return -sum(x * math.log(x) for x in p if x > 0)


@pytest.fixture
def hb():
    return problems.load_problem_module(os.path.join(EX, "hint_bandit.py"))


@pytest.fixture
def pomdp_models():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        twice = build_pomdp(load_pomdp(os.path.join(EX, "hint_bandit.pomdp")), reward_scale=2)
    once = build_pomdp(load_pomdp(os.path.join(EX, "hint_bandit_once.pomdp")), reward_scale=2)
    return twice, once


# --------------------------------------------------------------------------------------------------
# plugins
# --------------------------------------------------------------------------------------------------
def test_problem_module_loads_once_and_names_bad_files(tmp_path, hb):
    again = problems.load_problem_module(os.path.join(EX, "hint_bandit.py"))
    assert again is hb and "hint-bandit" in problems.names()
    assert os.path.realpath(os.path.join(EX, "hint_bandit.py")) in os.environ[problems.MODULES_ENV].split(os.pathsep)
    with pytest.raises(FileNotFoundError, match="no_such.py"):
        problems.load_problem_module(str(tmp_path / "no_such.py"))
    empty = tmp_path / "registers_nothing.py"
    empty.write_text("x = 1\n")
    with pytest.raises(ValueError, match="registers no problem"):
        problems.load_problem_module(str(empty))
    broken = tmp_path / "broken_plugin.py"
    broken.write_text("raise RuntimeError('oops')\n")
    with pytest.raises(ImportError, match="broken_plugin.py.*oops"):
        problems.load_problem_module(str(broken))


def test_a_user_file_runs_through_the_cli_with_help_out_workers_and_logdir(tmp_path):
    """A single-file problem outside the package, in a fresh interpreter: --help lists its options, and a run
    with --out, --workers 2 and --logdir writes every episode and the TensorBoard events."""
    src = open(os.path.join(EX, "problem_template.py")).read().replace('"my-problem"', '"user-lamp"')
    f = tmp_path / "user_lamp.py"
    f.write_text(src)
    env = {**os.environ, "PYTHONPATH": ROOT}
    env.pop(problems.MODULES_ENV, None)
    cmd = [sys.executable, "-m", "torchact.run", "user-lamp", "--problem-module", str(f)]
    h = subprocess.run([*cmd, "--help"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert h.returncode == 0, h.stderr
    assert "user-lamp options" in h.stdout and "--accuracy ACCURACY" in h.stdout
    out = tmp_path / "r.jsonl"
    r = subprocess.run([*cmd, "--episodes", "4", "--workers", "2", "--out", str(out), "--logdir",
                        str(tmp_path / "tb"), "--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["episode"] for x in recs] == [0, 1, 2, 3] and {x["problem"] for x in recs} == {"user-lamp"}
    assert all(len(x["observations"]) == x["steps"] + 1 and x["lamp"] in ("on", "off") for x in recs)
    runs = os.listdir(tmp_path / "tb")
    assert len(runs) == 1 and runs[0].startswith("user-lamp__")
    assert any(n.startswith("events.out.tfevents") for n in os.listdir(tmp_path / "tb" / runs[0]))
    bad = subprocess.run([sys.executable, "-m", "torchact.run", "x", "--problem-module", str(tmp_path / "nope.py")],
                         capture_output=True, text=True, env=env, cwd=tmp_path)
    assert bad.returncode == 2 and "--problem-module" in bad.stderr and "no such file" in bad.stderr
    assert "Traceback" not in bad.stderr


# --------------------------------------------------------------------------------------------------
# never silent; static factors in every encoding
# --------------------------------------------------------------------------------------------------
class _Env:
    discount = 1.0

    def __init__(self, obs):
        self.obs = obs

    def reset(self, seed):
        return list(self.obs)

    def step(self, action):
        return StepResult(list(self.obs), 0.0, False)

    def info(self):
        return {}


def test_a_terminal_first_belief_is_an_error_naming_factor_and_states():
    B = np.zeros((2, 3, 3))
    B[:, 2, :] = 1.0                                   # every action leads to "over"
    m = GenerativeModel(factors=[Factor("ctx", 2), Factor("phase", 3, ["a", "b", "over"])], actions=["x", "y"],
                        transitions=[Transition(0, np.eye(2)), Transition(1, B)],
                        modalities=[Modality("o", 2, np.full((2, 2, 3), 0.5), parents=(0, 1))],
                        D=[[0.5, 0.5], [0, 0, 1.0]])
    cfg = SearchConfig(simulations=4)
    with pytest.raises(ModelError, match=r"factor 'phase' lies on its absorbing states \['over'\].*absorbing="):
        run_episode(_Env([0]), m, ActPlanner(m, cfg), seed=0, max_steps=3)
    # declaring "over" not absorbing is the documented way out: the episode then plans
    m2 = GenerativeModel(factors=m.factors, actions=m.actions, transitions=[Transition(0, np.eye(2)), Transition(1, B)],
                         modalities=m.modalities, D=[[0.5, 0.5], [0, 0, 1.0]], absorbing=[None, [False] * 3])
    assert run_episode(_Env([0]), m2, ActPlanner(m2, cfg), seed=0, max_steps=3).steps == 3


STATIC_POMDP = """
discount: 0.9
values: reward
states: left right
actions: look wait
observations: hear-left hear-right
start: uniform
T: * identity
O: look
0.85 0.15
0.15 0.85
O: wait
uniform
R: look : * : * : * -1
"""


def test_static_factors_are_not_absorbing_in_any_encoding(hb):
    native = hb.build_model()
    assert native.absorbing[1] is None and native.absorbing[0].tolist() == [False, False, True, True]
    pomdp = build_pomdp(parse_pomdp(STATIC_POMDP))     # T the identity for every action: one static factor
    assert pomdp.absorbing == [None]
    rec = run_episode(_Env([0, None]), pomdp, ActPlanner(pomdp, SearchConfig(simulations=8)), seed=0, max_steps=3)
    assert rec.steps == 3
    eye = np.eye(2)[:, :, None]
    A = [np.array([[0.9, 0.1], [0.1, 0.9]])]
    unctrl = from_pymdp(A, [eye])                      # uncontrolled identity
    ctrl = from_pymdp(A, [np.repeat(eye, 3, axis=2)])  # controlled, the identity for each of 3 controls
    assert unctrl.absorbing == [None] and ctrl.absorbing == [None]
    for m in (unctrl, ctrl):
        assert run_episode(_Env([0]), m, ActPlanner(m, SearchConfig(simulations=8)), seed=1, max_steps=2).steps == 2


# --------------------------------------------------------------------------------------------------
# explain
# --------------------------------------------------------------------------------------------------
def _models(hb, pomdp_models):
    from problems.tmaze import build_model as tmaze
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        tiger = build_pomdp(load_pomdp(os.path.join(EX, "tiger.pomdp")))
    return [hb.build_model(), *pomdp_models, tmaze(), tiger, problems.make("rocksample", n=5, k=3, layout="random", model="factorised").model]


def test_per_modality_terms_sum_to_efe_terms(hb, pomdp_models):
    """The split of explain (pre-action and action-dependent modalities, several parents, sparse factors)
    adds up to efe_terms, for each action, at the prior and at a belief one step on."""
    for m in _models(hb, pomdp_models):
        b0 = m.initial_belief()
        for b in (b0, propagate(m, b0, torch.tensor([0]))):
            risk, amb = one_step_terms(m, b)
            for u in range(m.num_actions):
                ut = torch.tensor([u])
                r, a = efe_terms(m, b, ut, propagate(m, b, ut))
                assert float(risk[u].sum()) == pytest.approx(float(r), abs=1e-9), (m.name, u)
                assert float(amb[u].sum()) == pytest.approx(float(a), abs=1e-9), (m.name, u)


def test_explain_numbers_of_the_hint_bandit_in_closed_form(hb, pomdp_models):
    lnZ = math.log(1 + math.exp(2) + math.exp(-2))      # ln C = C - lnZ over (none, win, loss)
    ex = explain(hb.build_model())
    hint, left = ex.rows()[0], ex.rows()[1]
    assert hint["ambiguity[hint]"] == pytest.approx(H(0.9, 0.1), abs=1e-12)
    assert hint["risk[hint]"] == pytest.approx(math.log(3) - H(0.5, 0.5), abs=1e-12)
    assert hint["risk[reward]"] == pytest.approx(lnZ, abs=1e-12)
    assert left["risk[hint]"] == pytest.approx(math.log(3), abs=1e-12)
    assert left["ambiguity[reward]"] == pytest.approx(H(0.8, 0.2), abs=1e-12)
    assert left["risk[reward]"] == pytest.approx(-H(0.5, 0.5) - 0.5 * (2 - lnZ) - 0.5 * (-2 - lnZ), abs=1e-12)
    assert ex.q is None and "search_q" not in hint
    # the .pomdp file that reads the reward off the observation: the arm's ambiguity is counted in both
    # modalities, and the hint's lead shrinks by the arm outcome's information gain H(.5) - H(.8)
    twice, once = pomdp_models
    t = explain(twice).rows()
    assert t[1]["ambiguity[observation]"] == pytest.approx(H(0.8, 0.2), abs=1e-12)
    assert t[1]["ambiguity[reward]"] == pytest.approx(H(0.8, 0.2), abs=1e-12)
    lead_native = left["G"] - hint["G"]
    lead_twice = t[1]["G"] - t[0]["G"]
    assert lead_native - lead_twice == pytest.approx(H(0.5, 0.5) - H(0.8, 0.2), abs=1e-12)
    assert lead_native > 0 > lead_twice
    # counted once: the native one-step table exactly
    o = explain(once)
    assert torch.allclose(o.risk, ex.risk, atol=1e-12) and torch.allclose(o.ambiguity, ex.ambiguity, atol=1e-12)


def test_explain_search_columns_and_cli(hb, capsys):
    m = hb.build_model()
    ex = explain(m, config=SearchConfig(search="sophisticated", delta=0.9, epsilon=0.9, simulations=50))
    assert torch.allclose(ex.q, ex.G, atol=1e-12)     # depth 1: Q is the one-step G
    assert float(ex.policy.sum()) == pytest.approx(1.0) and int(ex.policy.argmax()) == 0
    deep = explain(m, config=SearchConfig(search="sophisticated", delta=0.9, epsilon=0.85, simulations=50))
    assert deep.settings["depth"] == 2 and bool((deep.q > ex.q).all())
    from torchact.explain import main
    assert main(["tmaze", "--context", "left", "--sims", "16"]) == 0
    out = capsys.readouterr().out
    assert "risk[outcome]" in out and "go-cue" in out and "search_q" in out
    with pytest.raises(SystemExit):
        main(["tmaze", "--utility", "nan-ish"])


# --------------------------------------------------------------------------------------------------
# observations in the records; resume reads files written without them
# --------------------------------------------------------------------------------------------------
def test_observations_in_records_and_resume_of_old_files(tmp_path, hb):
    m, env = hb.build_model(), hb.HintBanditEnv()
    rec = run_episode(env, m, ActPlanner(m, SearchConfig(search="sophisticated", epsilon=0.85, delta=0.9,
                                                          simulations=30, greedy=True)), seed=3, max_steps=4)
    assert rec.observations[0] == [0, 0] and len(rec.observations) == rec.steps + 1
    assert rec.to_dict()["observations"] == rec.observations
    from torchact.run import main
    out = tmp_path / "r.jsonl"
    assert main(["tmaze", "--sims", "16", "--episodes", "2", "--out", str(out), "--quiet"]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert all(len(x["observations"]) == x["steps"] + 1 for x in lines)
    old = [{k: v for k, v in x.items() if k != "observations"} for x in lines]   # as main wrote them before
    out.write_text("".join(json.dumps(x) + "\n" for x in old))
    assert main(["tmaze", "--sims", "16", "--episodes", "3", "--out", str(out), "--resume", "--quiet"]) == 0
    again = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["episode"] for x in again] == [0, 1, 2]
    assert "observations" not in again[0] and len(again[2]["observations"]) == again[2]["steps"] + 1


# --------------------------------------------------------------------------------------------------
# to_pymdp names; the encodings agree
# --------------------------------------------------------------------------------------------------
def test_to_pymdp_round_trips_action_names(hb):
    native = hb.build_model()
    back = from_pymdp(**to_pymdp(native))
    assert back.actions == native.actions and [f.name for f in back.factors] == ["location", "context"]
    assert [m.name for m in back.modalities] == ["hint", "reward"]
    rng = np.random.default_rng(0)

    def stoch(*shape):
        x = rng.random(shape)
        return x / x.sum(0, keepdims=True)

    two = from_pymdp([stoch(4, 2, 3)], [stoch(2, 2, 2), stoch(3, 3, 3)], factor_names=["a", "b"],
                     control_names=[["x", "y"], ["p", "q", "r"]])
    assert from_pymdp(**to_pymdp(two)).actions == two.actions
    del two.pymdp_control                              # read back from the joint names "a=x,b=p"
    d = to_pymdp(two, control_sizes=[2, 3])
    assert d["control_names"] == [["x", "y"], ["p", "q", "r"]] and from_pymdp(**d).actions == two.actions
    from problems.tmaze import build_model as tmaze
    assert from_pymdp(**to_pymdp(tmaze())).actions == ["go-centre", "go-left", "go-right", "go-cue"]


def test_native_and_pymdp_encodings_are_one_agent(hb):
    pm = problems.load_problem_module(os.path.join(EX, "hint_bandit_pymdp.py"))
    a, b = hb.build_model(), pm.build_model()
    assert b.actions == a.actions and b.absorbing[1] is None
    cfg = SearchConfig(search="sophisticated", delta=0.9, epsilon=0.85, simulations=50, greedy=True)
    for seed in range(20):
        ra = run_episode(hb.HintBanditEnv(), a, ActPlanner(a, cfg), seed=seed, max_steps=4)
        rb = run_episode(hb.HintBanditEnv(), b, ActPlanner(b, cfg), seed=seed, max_steps=4)
        assert (ra.actions, ra.observations, ra.rewards) == (rb.actions, rb.observations, rb.rewards)


def test_the_pomdp_encoding_never_hints_at_depth_one(hb, pomdp_models):
    """The tutorial's headline difference on 20 seeded episodes: at depth 1 (greedy) the native agent always
    takes the hint first, the .pomdp one that reads R off the observation never, the counted-once file always."""
    from problems.pomdp import PomdpEnv
    cfg = SearchConfig(search="sophisticated", delta=0.9, epsilon=0.9, simulations=50, greedy=True)
    twice, once = pomdp_models
    native = hb.build_model()
    first = {}
    for name, m, env in (("native", native, hb.HintBanditEnv()),
                         ("twice", twice, PomdpEnv(load_pomdp(os.path.join(EX, "hint_bandit.pomdp")))),
                         ("once", once, PomdpEnv(load_pomdp(os.path.join(EX, "hint_bandit_once.pomdp"))))):
        first[name] = [run_episode(env, m, ActPlanner(m, cfg), seed=s, max_steps=4).actions[0] for s in range(20)]
    assert first["native"] == ["go-hint"] * 20 and first["once"] == ["go-hint"] * 20
    assert "go-hint" not in first["twice"]


def test_the_pomdp_builder_warns_only_when_the_reward_reads_the_observation():
    with pytest.warns(UserWarning, match="R depends on the observation"):
        build_pomdp(load_pomdp(os.path.join(EX, "hint_bandit.pomdp")))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for f in ("tiger.pomdp", "cheese.pomdp", "hint_bandit_once.pomdp"):
            build_pomdp(load_pomdp(os.path.join(EX, f)))


def test_counted_once_differs_from_native_only_after_the_arm(hb, pomdp_models):
    """The tutorial's depth-2 explanation: the same Q for the hint, a costlier arm (its won/lost states pay
    nothing afterwards, where the native arm goes on producing wins and losses)."""
    cfg = SearchConfig(search="sophisticated", delta=0.9, epsilon=0.85, simulations=50)
    native, once = explain(hb.build_model(), config=cfg), explain(pomdp_models[1], config=cfg)
    assert float(once.q[0]) == pytest.approx(float(native.q[0]), abs=1e-9)
    assert float(native.q[1]) == pytest.approx(5.8524, abs=1e-4) and float(once.q[1]) == pytest.approx(5.9662, abs=1e-4)


def test_the_cli_refuses_a_terminal_start_in_one_line(tmp_path, capsys):
    from torchact.run import main
    f = tmp_path / "over.pomdp"
    f.write_text("discount: 0.9\nvalues: reward\nstates: play over\nactions: x y\nobservations: o1 o2\n"
                 "start: 0 1\nT: * : * : over 1.0\nO: * uniform\nR: * : * : * : * 0\n")
    with pytest.raises(SystemExit) as e:
        main(["--pomdp", str(f), "--episodes", "1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "already terminal" in err and "['over']" in err and "Traceback" not in err


def test_pomdp_absorbing_states_can_be_declared(tmp_path, capsys):
    """A .pomdp file's absorbing states: derived from T by default, declared with --absorbing-states."""
    from torchact.run import main
    f = tmp_path / "over.pomdp"
    f.write_text("discount: 0.9\nvalues: reward\nstates: play over\nactions: x y\nobservations: o1 o2\n"
                 "start: 0 1\nT: * : * : over 1.0\nO: * uniform\nR: * : * : * : * 0\n")
    assert problems.make("pomdp", file=str(f)).model.absorbing[0].tolist() == [False, True]
    assert problems.make("pomdp", file=str(f), absorbing_states="none").model.absorbing[0] is None
    assert problems.make("pomdp", file=str(f), absorbing_states="play").model.absorbing[0].tolist() == [True, False]
    with pytest.raises(ValueError, match="absorbing state 'gone' is not a state"):
        problems.make("pomdp", file=str(f), absorbing_states="gone")
    main(["--pomdp", str(f), "--absorbing-states", "none", "--episodes", "1", "--max-steps", "3", "--quiet"])
    assert "steps 3.00" in capsys.readouterr().out  # the refused terminal start now plans
