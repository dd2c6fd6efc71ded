"""``benchmarks.throughput --anytime``: the sophisticated rows run the rule named on both sides, the paper rows
ignore it, and ``--compare`` with a revision that cannot run the rule is refused in one line (issue 23)."""
import subprocess

import pytest

from benchmarks import throughput
from benchmarks.throughput import ANYTIME, Bench, main


def test_anytime_reaches_the_sophisticated_config_and_not_the_paper_one():
    b = Bench()
    default = b.config("rs78f", "sophisticated", None, 30).anytime
    assert default == "best-first"                     # RockSample's own default, as before the flag
    for a in ANYTIME:
        assert b.config("rs78f", "sophisticated", None, 30, a).anytime == a
        assert b.config("rs78f", "paper", None, 30, a) == b.config("rs78f", "paper", None, 30)
    assert b.anytimes() == list(ANYTIME)               # this tree runs all three


@pytest.mark.parametrize("anytime", ["deepening", "bounds"])
def test_a_decision_runs_at_the_rule_named(anytime):
    r = Bench().decision("tmaze", "sophisticated", 1, 12, 1, anytime=anytime)
    assert r["anytime"] == anytime and r["simulations"] == 12 and r["sims_per_s"] > 0
    assert Bench().decision("tmaze", "paper", 1, 12, 1, anytime=anytime)["anytime"] is None


def test_a_tree_without_the_option_runs_best_first_alone(monkeypatch):
    import dataclasses

    @dataclasses.dataclass
    class OldConfig:  # a SearchConfig of a revision from before ``anytime`` (9d697b6)
        simulations: int = 200
        search: str = "paper"
        expand: str = "one"
        batch: int = 16
    monkeypatch.setattr(Bench, "search_config", staticmethod(lambda: OldConfig))
    b = Bench()
    assert b.anytimes() == ["best-first"]
    assert not hasattr(b.config("tmaze", "sophisticated", None, 20, "best-first"), "anytime")
    with pytest.raises(ValueError, match="no anytime 'deepening'"):
        b.config("tmaze", "sophisticated", None, 20, "deepening")


def test_an_unknown_rule_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--problems", "tmaze", "--anytime", "sideways"])
    assert e.value.code == 2 and "invalid choice: 'sideways'" in capsys.readouterr().err


def test_compare_with_a_revision_that_cannot_run_the_rule_is_refused_in_one_line(capsys):
    if subprocess.run(["git", "-C", throughput.HERE, "cat-file", "-e", "9d697b6^{commit}"],
                      capture_output=True).returncode:
        pytest.skip("revision 9d697b6 is not in this clone's history")
    rc = main(["--problems", "tmaze", "--searches", "sophisticated", "--anytime", "deepening", "--compare", "9d697b6",
               "--threads", "1", "--batch", "1", "--sims", "10", "--repeat", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0] == ("error: --compare 9d697b6 cannot run --anytime deepening (that revision's sophisticated "
                      "search runs best-first)")


def test_the_issue_figures_are_printed_against_their_revision_alone():
    from benchmarks.throughput import FIGURES_REV, _commit, _figures
    if _commit(FIGURES_REV) is None:
        pytest.skip(f"revision {FIGURES_REV} is not in this clone's history")
    rows = [{"problem": "rs78f", "search": "sophisticated", "compare": {"1": 6.0}, "simulations": 10, "seconds": 1.0}]
    assert _figures(rows, "HEAD", 1) == []                      # another revision: no target to reach
    (f,) = _figures(rows, FIGURES_REV, 1)
    assert f["value"] == 6.0 and f["target"] == 5.0 and f["reached"]
