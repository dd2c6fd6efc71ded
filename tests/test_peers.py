"""benchmarks/peers.py end to end with tiny settings: every planner it knows plays, records are written, and
the peers that are not installed are skipped with a line saying so."""
from __future__ import annotations

import json
import os

from benchmarks import peers


def test_peers_tiny(tmp_path, capsys):
    peers.main(["tiny", "--out-dir", str(tmp_path)])
    out = capsys.readouterr().out
    files = sorted(os.listdir(tmp_path))
    for arm in ("pomcp", "act-sophisticated"):
        recs = [json.loads(l) for l in open(tmp_path / f"peers_tiger_20sims_{arm}.jsonl")]
        assert [r["episode"] for r in recs] == [0, 1] and all(r["steps"] == 3 for r in recs)
        assert all(r["simulations"] == 60 for r in recs)                  # 20 per decision, 3 decisions
    for arm in ("act", "act-sophisticated", "fe", "pomcp"):
        recs = [json.loads(l) for l in open(tmp_path / f"peers_rs32_10sims_{arm}.jsonl")]
        assert len(recs) == 2 and all(1 <= r["steps"] <= 4 for r in recs), arm
    assert "| pomcp |" in out and "| act |" in out
    for arm in ("act", "pomcp"):
        recs = [json.loads(l) for l in open(tmp_path / f"peers_tmaze_4sims_{arm}.jsonl")]
        assert len(recs) == 2 and all(r["steps"] <= 4 for r in recs)
    if peers.have("pomdp_py"):
        recs = [json.loads(l) for l in open(tmp_path / "peers_tiger_20sims_pomdp-py-pomcp.jsonl")]
        assert len(recs) == 2 and all(r["simulations"] == 60 for r in recs)
        assert os.path.exists(tmp_path / "peers_rs32_10sims_pomdp-py-pomcp.jsonl")
        assert "our POMCP - pomdp-py's" in out
    else:
        assert "pomdp-py is not installed" in out
        assert not any("pomdp-py" in f for f in files)
    if peers.have("pymdp"):
        assert "| 1 |" in out and os.path.exists(tmp_path / "peers_pymdp_tmaze.json")
    else:
        assert "pymdp is not installed" in out


def test_skips_say_so(monkeypatch, tmp_path, capsys):
    """With pomdp-py and pymdp reported missing, the benchmark still runs and says what it skipped."""
    real = peers.have
    monkeypatch.setattr(peers, "have", lambda m: False if m in ("pomdp_py", "pymdp") else real(m))
    peers.main(["tiger", "--sims", "5", "--episodes", "1", "--max-steps", "2", "--out-dir", str(tmp_path)])
    peers.main(["pymdp", "--horizons", "1", "--out-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert "pomdp-py is not installed" in out and "pymdp is not installed" in out
    assert "| pomcp |" in out and "| 1 |" in out and "skipped" in out
