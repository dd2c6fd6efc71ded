"""benchmarks.records: what counts as the same seeded record."""
from __future__ import annotations

from benchmarks.records import RUNS, _stable, compare


def test_same_records_ignore_wall_time_paths_and_new_keys():
    a = [_stable({"seed": 0, "return": 1.0, "seconds": 0.3, "seconds_per_decision": 0.1,
                  "file": "/tree/a/examples/tiger.pomdp"}, "/tree/a")]
    b = [_stable({"seed": 0, "return": 1.0, "seconds": 0.9, "seconds_per_decision": 0.2,
                  "file": "/tree/b/examples/tiger.pomdp", "observations": [[0]]}, "/tree/b")]
    same, only = compare(a, b)
    assert same and only == {"observations"}
    assert not compare(a, [dict(b[0], **{"return": 0.5})])[0]   # a different return is a difference
    assert not compare(a, a + a)[0]                             # so is a different number of episodes
    assert {"tmaze_soph", "rs78_paper", "tiger_paper"} <= set(RUNS)
