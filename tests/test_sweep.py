"""Sweeps (torchact.sweep): grid syntax, one file per point, the same records on every backend, errors."""
from __future__ import annotations

import csv
import importlib.util
import json
import os
from pathlib import Path

import pytest

from torchact.sweep import GridError, main, parse_grid

BASE = ["tmaze", "--episodes", "2"]
GRID = ["--grid", "sims=8,24", "root_action=efe,visits"]


def _untimed_files(d: Path) -> dict[str, list[dict]]:
    out = {}
    for f in sorted(d.glob("*.jsonl")):
        out[f.name] = [{k: v for k, v in json.loads(line).items() if "seconds" not in k}
                       for line in f.read_text().splitlines()]
    return out


def test_parse_grid():
    assert parse_grid(["epsilon=0.4,0.5,0.6", "kappa=1,5,10"]) == [("epsilon", ["0.4", "0.5", "0.6"]),
                                                                    ("kappa", ["1", "5", "10"])]
    assert parse_grid(["root-action=efe"]) == [("root_action", ["efe"])]
    for bad, msg in [(["kappa"], "must look like KEY=V1,V2"), (["kappa="], "empty value"),
                     (["kappa=1,,2"], "empty value"), (["=1"], "must look like"),
                     (["kappa=1", "kappa=2"], "given twice"), (["kappa=1,1"], "repeats a value")]:
        with pytest.raises(GridError, match=msg):
            parse_grid(bad)


@pytest.mark.parametrize("grid, message", [
    (["kappa"], "must look like KEY=V1,V2"),
    (["kapa=1,2"], "grid key 'kapa' is not a flag of the runner"),
    (["out=a,b"], "set by the sweep itself"),
    (["epsilon=0.5,2"], "grid point epsilon=2: argument --epsilon: --epsilon must be in (0, 1)"),
    (["greedy=yes"], "is a switch: its values must be true or false"),
    (["kappa=1,1.0"], "grid points kappa=1 and kappa=1.0 are the same point"),  # issue 24: ran one point twice
])
def test_bad_grids_give_clear_errors(tmp_path, capsys, grid, message):
    with pytest.raises(SystemExit) as e:
        main([*BASE, "--grid", *grid, "--out-dir", str(tmp_path / "s")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()  # nothing written


def test_base_flags_the_sweep_owns_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*BASE, "--out", "x.jsonl", *GRID, "--out-dir", str(tmp_path / "s")])
    assert "--out is not a base flag of a sweep" in capsys.readouterr().err


def test_local_sweep_writes_one_file_per_point_and_a_summary(tmp_path):
    d1 = tmp_path / "one"
    assert main([*BASE, *GRID, "--out-dir", str(d1), "--quiet"]) == 0
    files = _untimed_files(d1)
    assert sorted(files) == sorted(f"tmaze__sims={s}__root_action={r}.jsonl" for s in (8, 24)
                                   for r in ("efe", "visits"))
    for name, recs in files.items():
        assert [r["episode"] for r in recs] == [0, 1]
        side = json.loads((d1 / (name + ".config.json")).read_text())
        sims, root = name[len("tmaze__sims="):-len(".jsonl")].split("__root_action=")
        assert side["search"]["simulations"] == int(sims) and side["search"]["root_action"] == root
        assert side["sweep"]["point"] == {"sims": int(sims), "root_action": root}  # typed as the flags type them
    rows = list(csv.DictReader((d1 / "summary.csv").open()))
    assert len(rows) == 4 and {r["sims"] for r in rows} == {"8", "24"}
    for r in rows:
        recs = files[r["file"]]
        assert float(r["discounted_return_mean"]) == pytest.approx(sum(x["discounted_return"] for x in recs) / 2)
    assert (d1 / "summary.png").exists() and (d1 / "summary.json").exists()


def test_local_sweep_in_2_processes_gives_the_same_files(tmp_path):
    d1, d2 = tmp_path / "one", tmp_path / "two"
    grid = ["--grid", "sims=8,24"]
    assert main([*BASE, *grid, "--out-dir", str(d1), "--quiet"]) == 0
    assert main([*BASE, *grid, "--out-dir", str(d2), "--quiet", "--workers", "2", "--threads", "1"]) == 0
    assert _untimed_files(d2) == _untimed_files(d1)


def test_sweep_resume_continues_every_point(tmp_path):
    d, ref = tmp_path / "s", tmp_path / "ref"
    grid = ["--grid", "kappa=1,5"]
    assert main(["tmaze", "--episodes", "1", "--sims", "8", *grid, "--out-dir", str(d), "--quiet"]) == 0
    assert main(["tmaze", "--episodes", "3", "--sims", "8", *grid, "--out-dir", str(d), "--quiet", "--resume"]) == 0
    assert main(["tmaze", "--episodes", "3", "--sims", "8", *grid, "--out-dir", str(ref), "--quiet"]) == 0
    assert _untimed_files(d) == _untimed_files(ref)


def test_unreachable_ray_address_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import torchact.sweep as sweep

    # fails fast: refused by the address check, before Ray is imported or asked to connect (which retries)
    monkeypatch.setattr(sweep, "_import_ray", lambda: pytest.fail("Ray was started before the address was checked"))
    with pytest.raises(SystemExit) as e:
        main([*BASE, *GRID, "--out-dir", str(tmp_path / "s"), "--backend", "ray", "--ray-address", "127.0.0.1:1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "cannot reach a Ray cluster at 127.0.0.1:1" in err
    assert not (tmp_path / "s").exists()
    with pytest.raises(SystemExit):
        main([*BASE, *GRID, "--ray-address", "127.0.0.1:1"])
    assert "--ray-address needs --backend ray" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason="ray is not installed (pip install 'torchact[ray]')")
def test_ray_sweep_gives_the_same_records_as_the_local_backend(tmp_path, monkeypatch):
    import torchact.ray_session as ray_session
    import torchact.sweep as sweep

    sessions, start_local = [], ray_session.start_local

    def recorded(*a, **k):
        sessions.append(start_local(*a, **k))
        return sessions[-1]
    monkeypatch.setattr(sweep.ray_session, "start_local", recorded)
    local, ray_dir = tmp_path / "local", tmp_path / "ray"
    grid = ["--grid", "sims=8,24"]
    assert main([*BASE, *grid, "--out-dir", str(local), "--quiet", "--threads", "1"]) == 0
    assert main([*BASE, *grid, "--out-dir", str(ray_dir), "--quiet", "--backend", "ray", "--ray-cpus", "2"]) == 0
    assert _untimed_files(ray_dir) == _untimed_files(local)
    assert (ray_dir / "summary.csv").read_text().count("\n") == 3
    import ray
    assert not ray.is_initialized()  # the local instance was shut down
    # under its own temp dir, with a watchdog that was waited for: nothing of the instance is left
    (s,) = sessions
    assert s.watchdog.returncode == 0 and not os.path.exists(s.temp_dir)
    assert ray_session.session_processes(s.temp_dir) == {}


def test_sweep_logdir_gives_one_tensorboard_run_per_point(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logdir = tmp_path / "tb"
    assert main(["tmaze", "--episodes", "2", "--sims", "8", "--grid", "kappa=1,5", "--out-dir", str(tmp_path / "s"),
                 "--logdir", str(logdir), "--quiet", "--no-plot"]) == 0
    runs = sorted(p.name for p in logdir.iterdir())
    assert [r.split("__")[:3] for r in runs] == [["tmaze", "kappa=1", "0"], ["tmaze", "kappa=5", "0"]]
    for r in runs:
        recs = [json.loads(x) for x in (tmp_path / "s" / f"{'__'.join(r.split('__')[:2])}.jsonl").read_text().splitlines()]
        ea = EventAccumulator(str(logdir / r), size_guidance={"scalars": 0})
        ea.Reload()
        assert len(ea.Scalars("search/root_G")) == sum(x["steps"] for x in recs)
        assert [e.value for e in ea.Scalars("episode/discounted_return")] == pytest.approx(
            [x["discounted_return"] for x in recs])
    assert not (tmp_path / "s" / "summary.png").exists()


def test_grid_values_are_set_on_the_config_switches_both_ways(tmp_path):
    """A grid value goes through its flag's declaration onto the base run's RunConfig: ``greedy=false`` on
    a problem whose default is greedy samples (``--no-greedy``), and problem options are typed."""
    d = tmp_path / "g"
    assert main(["binary_tree", "--depth", "3", "--sims", "8", "--episodes", "1", "--grid", "greedy=true,false",
                 "scale=1,2", "--out-dir", str(d), "--quiet", "--no-plot"]) == 0
    sides = {p.name: json.loads(p.read_text()) for p in d.glob("*.config.json")}
    assert len(sides) == 4
    for name, side in sides.items():
        assert side["search"]["greedy"] is ("greedy=true" in name)
        assert side["problem_options"]["scale"] == (1.0 if "scale=1" in name else 2.0)
        assert side["search"]["simulations"] == 8 and side["problem_options"]["depth"] == 3
