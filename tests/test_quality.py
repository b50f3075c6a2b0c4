"""benchmarks/quality.py on a tiny real sweep: every table cell is recomputed from results.jsonl, the runs'
in-training evaluations agree with a fresh process, and a second invocation resumes instead of re-training."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_quality_sweep_tables_come_from_its_rows(tmp_path, monkeypatch, capsys):
    # The sweep runs in this process (its trainings and fresh-process checks are subprocesses, as for a user):
    # each extra interpreter costs ~10 s of imports here, and main(argv) is the command line's own entry point.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    from benchmarks import quality

    out = tmp_path / "quality"
    argv = [
        "--suite", "mujoco", "--datasets", "hopper-medium",
        "--models", "s4dm", "--seeds", "0", "1", "--max-steps", "4", "--eval-every", "2",
        "--eval-episodes", "2", "--size", "3", "--jobs", "2", "--out", str(out),
        "--train-args", "--hidden_size 16 --n_layer 1 --d_state 8 --learning_rate 1e-2 --warmup_steps 0",
    ]  # fmt: skip
    stop = quality.stop_file(out / "results.jsonl")  # a STOP file: no run starts, and the sweep says so
    stop.parent.mkdir(parents=True)
    stop.touch()
    quality.main(argv)
    assert "exists: no new run starts (2 left); delete it to go on" in capsys.readouterr().out
    assert not (out / "results.jsonl").exists() and not (out / "runs").exists()
    stop.unlink()
    assert quality.main(argv) == 0
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["name"] for r in rows) == sorted(
        f"hopper-medium-s4dm-s{s}" for s in (0, 1)
    )
    for r in rows:  # evaluations after steps 2 and 4 at both targets, and the fresh process agrees
        assert sorted((e["step"], e["target_index"]) for e in r["evaluations"]) == [(2, 0), (2, 1), (4, 0), (4, 1)]
        assert r["fresh_check"]["equal"] and len(r["fresh_check"]["returns"]) == 2
        assert r["data"]["episodes"] == 3
    # the "last" cell: the mean over seeds of each seed's mean return at step 4, high target
    table = (out / "README.md").read_text()
    per_seed = [
        np.mean([ep["episode_return"] for ep in e["episodes"]])
        for r in rows
        for e in r["evaluations"] if e["step"] == 4 and e["target_index"] == 0
    ]  # fmt: skip
    se = np.std(per_seed, ddof=1) / np.sqrt(2)
    assert f"{np.mean(per_seed):.1f} ± {se:.1f}" in table, table
    assert (out / "returns_hopper-medium.png").stat().st_size > 1000
    assert "2 of 2 runs agree" in table
    # the goals: S4DM's last-iteration mean against its data's mean (the other medium sets are not measured), and
    # S4DM >= DT >= BC counted over the cells that have all three models
    data_mean, s4dm = rows[0]["data"]["return_mean"], float(np.mean(per_seed))
    verdict = "not yet measured" if s4dm >= data_mean else "no"
    assert f"| hopper-medium {round(s4dm)} against {round(data_mean)} | {verdict} |" in table
    assert "| fetchreach-expert: S4DM success within 50 steps ≥ 100 % | — | not yet measured |" in table

    def as_model(model: str, shift: float) -> list[dict]:
        return [{**r, "model": model, "evaluations": [
            {**e, "episodes": [{**ep, "episode_return": ep["episode_return"] + shift} for ep in e["episodes"]]}
            for e in r["evaluations"]]} for r in rows]  # fmt: skip

    for dt, bc, held, why in ((-1, -2, 1, ""), (1, -2, 0, " (S4DM < DT)"), (-2, -1, 0, " (DT < BC)")):
        goals = "\n".join(quality.goals_section(rows + as_model("dt", dt) + as_model("bc", bc)))
        cell = f"hopper-medium {round(s4dm)} / {round(s4dm + dt)} / {round(s4dm + bc)}{why}"
        assert f"holds in {held} of 1: {cell} | not yet measured |" in goals, goals
    capsys.readouterr()
    quality.main(argv)
    assert "0 runs to go" in capsys.readouterr().out
    assert len((out / "results.jsonl").read_text().splitlines()) == 2
    (out / "README.md").unlink()
    quality.main(["--report-only", "--out", str(out)])
    assert (out / "README.md").read_text() == table

    # the re-evaluation on fresh episodes: one row, its table recounted from the row, and a rerun skips it
    from benchmarks import quality_recheck

    quality_recheck.main(["hopper-medium-s4dm-s0", "--episodes", "3", "--out", str(out)])
    (row,) = [json.loads(x) for x in (out / "recheck.jsonl").read_text().splitlines()]
    assert row["run"] == "hopper-medium-s4dm-s0" and len(row["returns"]) == len(row["lengths"]) == 3
    x = np.asarray(row["returns"])
    assert f"| 3 | {x.mean():.0f} ± {x.std(ddof=1) / np.sqrt(3):.0f} |" in (out / "RECHECK.md").read_text()
    quality_recheck.main(["hopper-medium-s4dm-s0", "--episodes", "3", "--out", str(out)])
    assert len((out / "recheck.jsonl").read_text().splitlines()) == 1
    # another return target is another row (same episode seeds), not a skip of the first
    quality_recheck.main(["hopper-medium-s4dm-s0", "--episodes", "3", "--target", "100", "--out", str(out)])
    rows = [json.loads(x) for x in (out / "recheck.jsonl").read_text().splitlines()]
    assert [r["target"] for r in rows] == [row["target"], 100.0] and row["target"] != 100.0
    assert rows[1]["returns"] != rows[0]["returns"]  # the model is conditioned on the target it is given
    with pytest.raises(SystemExit):
        quality_recheck.main(["hopper-medium-dt-s0", "--out", str(out)])  # no such run
    for bad in ("nope", "start"):  # not a return; a per-start target on a task without goals
        with pytest.raises(SystemExit):
            quality_recheck.main(["hopper-medium-s4dm-s0", "--target", bad, "--out", str(out)])
    assert len((out / "recheck.jsonl").read_text().splitlines()) == 2  # nothing was added


def test_a_variant_runs_under_its_own_name(tmp_path, capsys):
    """`--variant TAG` runs get names of their own, so a suite run of the same cell is not taken as done."""
    sys_argv = ["--suite", "lr", "--models", "s4dm", "--learning-rates", "3e-3", "--variant", "whole-episode",
                "--train-args", "--context_length 0", "--out", str(tmp_path), "--dry-run"]  # fmt: skip
    from benchmarks import quality

    quality.main(sys_argv)
    stdout = capsys.readouterr().out
    assert "hopper-medium-s4dm-lr0.003-s0-whole-episode" in stdout
    assert "hopper-medium-s4dm-lr0.003-s0 " not in stdout


def test_a_run_is_taken_by_one_sweep_only(tmp_path):
    """A sweep takes a run only if no row for it has landed (a second sweep may have finished it since the first
    planned) and no live process holds it; taking it writes this process's claim."""
    from benchmarks.quality import _claim

    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps({"name": "done-run"}) + "\n")
    assert "row has landed" in _claim({"name": "done-run"}, results, tmp_path / "runs" / "done-run")
    held = tmp_path / "runs" / "held-run"
    held.mkdir(parents=True)
    (held / "sweep.pid").write_text(str(os.getppid()))  # a live process that is not this one
    assert "another sweep" in _claim({"name": "held-run"}, results, held)
    free = tmp_path / "runs" / "free-run"
    assert _claim({"name": "free-run"}, results, free) is None
    assert (free / "sweep.pid").read_text() == str(os.getpid())


def test_a_run_with_two_rows_counts_once(tmp_path, capsys):
    """Two sweeps that both finished a run (before runs were claimed) left two rows: the second is left out."""
    from benchmarks.quality import read_rows

    path = tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps({"name": n, "k": i}) + "\n" for i, n in enumerate(["a", "b", "a"])))
    assert [(r["name"], r["k"]) for r in read_rows(path)] == [("a", 0), ("b", 1)]
    assert "line 3: a second row for run a (first: line 1)" in capsys.readouterr().err



def test_a_dataset_another_sweep_is_building_is_taken_last(tmp_path, monkeypatch):
    """Two sweeps started together build two datasets at once: a run whose dataset's build lock another process
    holds waits for a later run (not for the lock), and so does one whose dataset another job of the same sweep
    is about to build; once only such runs are left, the first is taken and its build waited on."""
    import threading

    from filelock import FileLock
    from minari.storage import get_dataset_path

    from benchmarks.quality import take_next
    from hf_s4dm.data.reference import reference_dataset_busy, reference_dataset_id

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    held, free, other = ("hopper-medium", 2), ("hopper-medium", 3), ("hopper-medium", 4)
    held_path = get_dataset_path(reference_dataset_id(*held))
    held_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(held_path.parent / f".{held_path.name}.lock"))  # the lock build_reference_dataset takes
    taken, release = threading.Event(), threading.Event()

    def other_sweep():  # holds the build lock of `held` until released
        with lock:
            taken.set()
            release.wait(timeout=30)

    thread = threading.Thread(target=other_sweep)
    thread.start()
    taken.wait(timeout=10)
    try:
        assert reference_dataset_busy(*held) and not reference_dataset_busy(*free)
        runs = [{"name": f"r{i}", "dataset": d, "size": n} for i, (d, n) in enumerate((held, held, other, free))]
        assert take_next(runs, {other})["name"] == "r3"  # r0, r1: built elsewhere; r2: by this sweep's other job
        assert take_next(runs, set())["name"] == "r2"
        assert take_next(runs, set())["name"] == "r0"  # only runs of the held dataset left: the first
    finally:
        release.set()
        thread.join()
    assert not reference_dataset_busy(*held)


def test_the_per_start_table_pairs_each_runs_two_rechecks(tmp_path):
    """The report's per-start section pairs a run's constant-target recheck with its per-start one (same episodes)
    and recounts success and returns from the rows; a per-start row without its constant twin is left out."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.quality import start_target_section

    rng = np.random.default_rng(0)
    rows = []
    for run, target in (("fetchpush-expert-s4dm-s0", -3.0), ("fetchpush-expert-dt-s0", None)):
        const = {"name": f"{run}-e20-s20000", "run": run, "target": target, "success": list(rng.random(20) < 0.7),
                 "returns": list(rng.normal(-4, 1, 20))}  # fmt: skip
        start = {"name": f"{run}-e20-s20000-tstart-q0.9", "run": run, "target": "start q0.9 of 50 nearest",
                 "success": list(rng.random(20) < 0.9), "returns": list(rng.normal(-3, 1, 20)),
                 "episode_targets": list(rng.normal(-2.7, 0.5, 20))}  # fmt: skip
        rows += [start] if target is None else [const, start]
    rows = [{k: (bool(x) if isinstance(x, np.bool_) else x) for k, x in r.items()} for r in rows]
    (tmp_path / "recheck.jsonl").write_text("".join(json.dumps(r, default=float) + "\n" for r in rows))
    lines = start_target_section(tmp_path)
    body = [line for line in lines if line.startswith("| push |")]
    assert len(body) == 1  # DT's per-start row has no constant twin
    const, start = rows[0], rows[1]
    assert body[0] == (
        f"| push | expert | S4DM | {100 * np.mean(const['success']):.0f} % (-3) | {100 * np.mean(start['success']):.0f} % | "
        f"{np.mean(start['episode_targets']):.2f} | {np.mean(const['returns']):.2f} / {np.mean(start['returns']):.2f} |"
    )
    assert start_target_section(tmp_path / "nothing") == []


def _fetch_row(suite: str, model: str, lr: float, success: int, dataset: str = "fetchpickandplace-expert", seed: int = 0,
               protocol: tuple[str, ...] = ()):
    """A row as the sweep writes it, whose last evaluation succeeds in `success` of 10 trials (first at step 7)."""
    from benchmarks.quality import run_name

    episodes = [{"episode_return": -1.0 - i, "first_success_step": 7 if i < success else None} for i in range(10)]
    evaluations = [{"step": step, "target_index": t, "episodes": episodes if step == 2000 else episodes[::-1][:1]}
                   for step in (1000, 2000) for t in (0, 1)]  # fmt: skip
    return {"name": run_name(suite, dataset, model, seed, lr, protocol), "suite": suite, "dataset": dataset,
            "model": model, "seed": seed, "learning_rate": lr, "max_steps": 2000, "evaluations": evaluations,
            "wall_s": 1.0, "extra": [], "protocol": list(protocol), "fresh_check": {"equal": True}}  # fmt: skip


def test_fetch_runs_take_the_fetch_searchs_rate_once_it_is_complete(tmp_path, capsys, monkeypatch):
    """The Fetch search (suite fetch-lr) sets each model's Fetch rate by last-evaluation success, only once every
    rate of its grid has a row; the fetch suite's own seed-0 run of the search dataset is one of those rows and
    is not trained again; the tables show the chosen rate's runs and list the former rate's with the variants.
    (Without Fetch protocol arguments: those are the next test's.)"""
    from benchmarks import quality as q

    monkeypatch.setattr(q, "FETCH_PROTOCOL", {})

    former = q.FORMER_FETCH_LR["s4dm"]
    rows = [_fetch_row("lr", "s4dm", former, 0, "hopper-medium")]  # the lr suite chose `former` for every suite
    rows += [_fetch_row("fetch", "s4dm", former, 7), _fetch_row("fetch", "s4dm", former, 5, "fetchpush-expert")]
    rows += [_fetch_row("fetch-lr", "s4dm", lr, s) for lr, s in ((3e-4, 6), (1e-3, 9))]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))

    def dry(*argv):
        q.main(["--out", str(tmp_path), "--models", "s4dm", "--seeds", "0", "--dry-run", *argv])
        return capsys.readouterr().out

    # 3 of 4 rates (the fetch suite's run at 3e-3 is one): the search lists only 1e-2, Fetch waits for it
    assert q.learning_rates(rows, "fetch")["s4dm"] is None
    search = dry("--suite", "fetch-lr")
    assert "1 runs to go" in search and "fetchpickandplace-expert-s4dm-lr0.01-s0 " in search
    waiting = dry("--suite", "fetch", "--datasets", "fetchpush-expert")
    assert "0 runs to go" in waiting and "search is unfinished for them" in waiting
    assert {r["learning_rate"] for r in q.suite_rows(rows, "fetch")} == {former}  # shown until the search ends

    rows.append(_fetch_row("fetch-lr", "s4dm", 1e-2, 8))
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert q.learning_rates(rows, "fetch")["s4dm"] == 1e-3  # 9 of 10, before 8, 7 and 6
    assert q.learning_rates(rows)["s4dm"] == former  # MuJoCo's rate does not move
    todo = dry("--suite", "fetch", "--datasets", "fetchpush-expert", "fetchpickandplace-expert")
    # the push cell runs again at 1e-3 under a name of its own; the search's run is the pickandplace cell's
    assert "1 runs to go" in todo and "fetchpush-expert-s4dm-lr0.001-s0 lr 0.001" in todo
    shown = q.suite_rows(rows, "fetch")
    assert [(r["dataset"], r["learning_rate"], r["suite"]) for r in shown] == [
        ("fetchpickandplace-expert", 1e-3, "fetch")
    ]
    section = "\n".join(q.fetch_lr_section(rows))
    assert "| s4dm | 60 % (-5.50) | 90 % (-5.50) | 70 % (-5.50) | 80 % (-5.50) | 0.001 |" in section
    variants = "\n".join(q.variants_section(rows))
    assert variants.count("former Fetch lr (now 0.001)") == 2


def test_fetch_protocol_arguments_make_runs_of_their_own(tmp_path, capsys, monkeypatch):
    """A model's Fetch protocol arguments (`FETCH_PROTOCOL`) reach train.py, name the run and key it: a fetch row
    without them is a former run (listed with the variants, trained again), a row with them fills the cell, and the
    learning-rate search keeps its own protocol (its rows stand in for DT, not for S4DM)."""
    from benchmarks import quality as q

    monkeypatch.setattr(q, "FETCH_PROTOCOL", {"s4dm": ("--dropout", "0.1")})
    rows = [_fetch_row("fetch-lr", m, lr, s) for m in ("s4dm", "dt") for lr, s in zip(q.FETCH_LR_GRID, (6, 9, 7, 8))]
    rows.append(_fetch_row("fetch", "s4dm", 1e-3, 5, "fetchpush-expert"))  # at the chosen rate, without --dropout
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert q.learning_rates(rows, "fetch") == {"s4dm": 1e-3, "dt": 1e-3, "bc": q.DEFAULT_LR["bc"]}

    q.main(["--out", str(tmp_path), "--suite", "fetch", "--models", "s4dm", "dt", "--seeds", "0", "--datasets",
            "fetchpush-expert", "fetchpickandplace-expert", "--dry-run"])  # fmt: skip
    todo = capsys.readouterr().out
    # S4DM runs both cells again with --dropout 0.1 (the search's PnP run has no --dropout); DT only Push
    assert "3 runs to go" in todo, todo
    for name in ("fetchpush-expert-s4dm-lr0.001-s0-dropout0.1", "fetchpickandplace-expert-s4dm-lr0.001-s0-dropout0.1",
                 "fetchpush-expert-dt-lr0.001-s0 "):  # fmt: skip
        assert name in todo
    args = argparse.Namespace(suite="fetch", datasets=["fetchpush-expert"], seeds=[0], max_steps=None,
                              eval_every=None, eval_episodes=None, models=["s4dm", "dt"], learning_rates=None,
                              variant=None, size=None, batch_size=64, train_args="--eval_episodes 3")  # fmt: skip
    s4dm, dt = q.plan(args, rows)
    argv = q.train_argv(s4dm, "ds", tmp_path)
    assert argv[argv.index("--dropout") + 1] == "0.1" and argv[-2:] == ["--eval_episodes", "3"]  # train-args last
    assert "--dropout" not in q.train_argv(dt, "ds", tmp_path)

    assert [r["model"] for r in q.suite_rows(rows, "fetch")] == ["dt"]  # the stand-in; S4DM's cells wait
    assert "former Fetch arguments (none; now --dropout 0.1)" in "\n".join(q.variants_section(rows))
    rows.append(_fetch_row("fetch", "s4dm", 1e-3, 10, "fetchpush-expert", protocol=("--dropout", "0.1")))
    assert [(r["model"], r["dataset"]) for r in q.suite_rows(rows, "fetch")] == [("s4dm", "fetchpush-expert"),
                                                                                ("dt", "fetchpickandplace-expert")]
    assert q.run_key(rows[-1]) in q.done_keys(rows) and q.learning_rates(rows, "fetch")["s4dm"] == 1e-3


def test_the_failure_probe_replays_the_sweeps_fetch_trials(tmp_path, monkeypatch):
    """benchmarks/fetch_failure_probe.py plays the sweep's own evaluation trials: on a tiny real FetchReach expert run,
    its success count equals the sweep's success within 50 steps at the last evaluation, and every trial falls in
    exactly one outcome class."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    sys.path.insert(0, str(ROOT))
    from benchmarks import fetch_failure_probe, quality
    from benchmarks.quality import last_success

    out = tmp_path / "quality"
    argv = [
        "--suite", "fetch", "--datasets", "fetchreach-expert",
        "--models", "bc", "--seeds", "0", "--max-steps", "150", "--eval-every", "150", "--eval-episodes", "6",
        "--size", "20", "--jobs", "1", "--out", str(out), "--train-args", "--learning_rate 3e-3 --warmup_steps 0",
    ]  # fmt: skip
    assert quality.main(argv) == 0
    (row,) = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    result = fetch_failure_probe.probe(out / "runs" / row["name"], "FetchReach-v4", None, 6, 10000)
    assert sum(result["counts"].values()) == 6
    assert result["counts"]["success"] == round(6 * last_success(row)[0])
    assert result["target"] == pytest.approx(row["targets"][0])
    assert 0 < result["counts"]["success"] < 6, result  # some won and some lost: the count can tell them apart
    fitted = fetch_failure_probe.teacher_forced(out / "runs" / row["name"], episodes=5)
    assert 0 < fitted["middle"] < 2 and -1 <= fitted["saturated"] <= 1, fitted  # measured on real windows
    # the Reach expert holds a saturated move for its first steps, so steady steps exist; a NaN fails here
    assert -1 <= fitted["steady"] <= 1 and (np.isnan(fitted["switch"]) or -1 <= fitted["switch"] <= 1), fitted
    with pytest.raises(SystemExit):
        fetch_failure_probe.main(["no-such-run", "--out", str(out)])


def test_the_failure_probe_says_where_a_pushed_object_ended():
    """On the real FetchPush, the probe's geometry of a trial: the scripted expert pushes the block to the goal
    (about the whole way along its start -> goal line, little off it), and a gripper that does nothing leaves it
    where it was (no way along the line at all)."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.fetch_failure_probe import play
    from hf_s4dm.envs.experts import get_expert
    from hf_s4dm.envs.make import make_env

    class Still:
        target_return = None

        def reset(self):
            pass

        def act(self, obs, reward):
            return np.zeros(4)

    class Scripted(Still):
        def __init__(self, expert):
            self.expert = expert

        def act(self, obs, reward):
            return self.expert(obs)

    expert, env = get_expert("FetchPush-v4"), make_env("FetchPush-v4", flatten=False)
    try:
        done = play(Scripted(expert), expert, env, seed=10000)
        still = play(Still(), expert, env, seed=10000)
    finally:
        env.close()
    assert done["outcome"] == "success" and 0.6 < done["way"] < 1.4 and done["off"] < 0.05, done
    assert still["outcome"] == "never moved the object" and abs(still["way"]) < 0.05 and still["off"] < 0.01, still
    assert np.isnan(done["launch"]), "the launch speed is a Slide measure: a pushed block does not slide freely"


def test_the_failure_probe_measures_a_slide_launch_against_what_the_goal_needs():
    """On the real FetchSlide, the probe's launch ratio: the scripted expert, whose own table model defines the
    speed the goal needs, launches the puck at about that speed and wins; a gripper that does nothing launches it at
    none, and a half-strength expert (its position actions halved) launches it short."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.fetch_failure_probe import play
    from hf_s4dm.envs.experts import get_expert
    from hf_s4dm.envs.make import make_env

    class Scripted:
        target_return = None

        def __init__(self, expert, gain=1.0):
            self.expert, self.gain = expert, gain

        def reset(self):
            pass

        def act(self, obs, reward):
            action = self.expert(obs).copy()
            action[:3] *= self.gain
            return action

    expert, env = get_expert("FetchSlide-v4"), make_env("FetchSlide-v4", flatten=False)
    try:
        done = play(Scripted(expert), expert, env, seed=10001)
        still = play(Scripted(expert, 0.0), expert, env, seed=10001)
        weak = play(Scripted(expert, 0.5), expert, env, seed=10001)
    finally:
        env.close()
    assert done["outcome"] == "success" and 0.85 < done["launch"] < 1.2, done
    assert still["outcome"] == "never moved the object" and still["launch"] < 0.01, still
    assert weak["launch"] < 0.85 * done["launch"], (weak, done)


def test_a_longer_budget_is_shown_beside_the_suites_runs(tmp_path):
    """A variant run with more optimiser steps than its suite's runs of the same dataset and model gets a table row
    and a PNG beside them; a variant at the suite's own budget (another argument) and other datasets do not."""
    from benchmarks import quality as q

    rows = [_fetch_row("fetch", "s4dm", 1e-3, s, "fetchpush-expert", seed=seed, protocol=q.protocol_of("fetch", "s4dm"))
            for seed, s in ((0, 6), (1, 8))]  # fmt: skip
    longer = _fetch_row("fetch", "s4dm", 1e-3, 9, "fetchpush-expert", protocol=q.protocol_of("fetch", "s4dm"))
    longer["evaluations"] = [{**e, "step": 3 * e["step"]} for e in longer["evaluations"]]
    rows.append({**longer, "suite": "fetch-steps6000", "name": longer["name"] + "-steps6000", "max_steps": 6000})
    same = _fetch_row("fetch", "s4dm", 1e-3, 2, "fetchpush-expert", protocol=q.protocol_of("fetch", "s4dm"))
    rows.append({**same, "suite": "fetch-notanh", "name": same["name"] + "-notanh"})
    rows.append(_fetch_row("fetch", "dt", 1e-3, 5, "fetchslide-expert"))
    text = "\n".join(q.budget_section(rows, tmp_path))
    # the suite's two seeds: 6 and 8 of 10 at step 2000, none at 1000 (one failed episode each); the longer run 9
    assert "| fetchpush-expert | S4DM | 2000, 2 | 1000: 0 %, 2000: 70 % | 70 % |" in text, text
    assert "| fetchpush-expert | S4DM | 6000, 1 | 3000: 0 %, 6000: 90 % | 90 % |" in text, text
    assert "fetchslide" not in text and text.count("| fetchpush-expert |") == 2  # the notanh run is no budget
    assert (tmp_path / "budget_fetchpush-expert.png").stat().st_size > 1000
    assert q.budget_section(rows[:2], tmp_path) == []


def test_the_long_fetch_suite_repeats_the_expert_sets_at_three_times_the_steps(tmp_path, capsys):
    """Suite fetch-long: the four expert sets, every model, 6000 steps evaluated every 1000, the Fetch rates and
    protocol; each run named as its fetch cell with `-steps6000`; its rows get their own table, its goals their own
    lines, and the budget section sets them beside the fetch suite's runs of the same cell."""
    from benchmarks import quality as q

    rows = [_fetch_row("fetch-lr", m, lr, s) for m in q.MODELS for lr, s in zip(q.FETCH_LR_GRID, (6, 9, 7, 8))]
    rows.append(_fetch_row("fetch", "s4dm", 1e-3, 7, "fetchpush-expert", protocol=q.protocol_of("fetch", "s4dm")))
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    q.main(["--out", str(tmp_path), "--suite", "fetch-long", "--dry-run"])
    todo = capsys.readouterr().out
    assert "36 runs to go" in todo, todo
    assert "fetchpush-expert-s4dm-lr0.001-s0-dropout0.1-steps6000 lr 0.001, 6000 steps" in todo
    assert "fetchreach-expert-bc-lr0.001-s2-steps6000 lr 0.001, 6000 steps" in todo
    assert "fetchreach-random" not in todo and "fetchpush-90-10" not in todo
    args = argparse.Namespace(suite="fetch-long", datasets=["fetchslide-expert"], seeds=[0], max_steps=None,
                              eval_every=None, eval_episodes=None, models=["s4dm"], learning_rates=None,
                              variant=None, size=None, batch_size=64, train_args=None)  # fmt: skip
    (run,) = q.plan(args, rows)
    argv = q.train_argv(run, "ds", tmp_path)
    for flag, value in (("--max_steps", "6000"), ("--eval_steps", "1000"), ("--dropout", "0.1"),
                        ("--learning_rate", "0.001"), ("--eval_episodes", "100")):  # fmt: skip
        assert argv[argv.index(flag) + 1] == value, flag

    long = _fetch_row("fetch-long", "s4dm", 1e-3, 9, "fetchpush-expert", protocol=q.protocol_of("fetch", "s4dm"))
    long["evaluations"] = [{**e, "step": 3 * e["step"]} for e in long["evaluations"]]
    rows.append({**long, "max_steps": 6000, "data": {"return_mean": -2.85}})
    assert long["name"] == "fetchpush-expert-s4dm-lr0.001-s0-dropout0.1-steps6000"
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    q.main(["--out", str(tmp_path), "--suite", "fetch-long", "--dry-run"])
    assert "35 runs to go" in capsys.readouterr().out
    assert [r["name"] for r in q.suite_rows(rows, "fetch-long")] == [long["name"]]
    assert long["name"] not in [r["name"] for r in q.suite_rows(rows, "fetch")]
    goals = "\n".join(q.goals_section(rows))
    assert "| fetchpush-expert: S4DM success within 50 steps ≥ 90 % | 70 % (1 seed) | no |" in goals, goals
    assert "| fetchpush-expert, 6000 steps: S4DM success within 50 steps ≥ 90 % | 90 % (1 seed) | yes |" in goals
    table = "\n".join(q.fetch_section(rows, tmp_path, "fetch-long"))
    assert "## Fetch expert data at 6000 optimiser steps" in table and "| push | expert | S4DM | 1 |" in table
    assert (tmp_path / "success_fetchpush-expert_steps6000.png").is_file()
    budget = "\n".join(q.budget_section(rows, tmp_path))
    assert "| fetchpush-expert | S4DM | 6000, 1 | 3000: 0 %, 6000: 90 % | 90 % |" in budget, budget
    assert "| fetchpush-expert | S4DM | 2000, 1 | 1000: 0 %, 2000: 70 % | 70 % |" in budget


def test_a_variant_is_set_beside_its_suite_at_the_same_seeds(tmp_path):
    """A variant with 2 or more seeds gets one row with its own max and last beside the suite's runs of the same
    dataset, model, budget and seeds; a one-seed variant, or one whose seeds the suite lacks, gets none."""
    from benchmarks import quality as q

    proto = q.protocol_of("fetch", "s4dm")
    suite = [_fetch_row("fetch", "s4dm", 1e-3, s, "fetchpush-expert", seed=seed, protocol=proto)
             for seed, s in ((0, 6), (1, 8), (2, 1))]  # fmt: skip
    wide = [{**r, "suite": "fetch-wide", "name": r["name"] + "-wide", "extra": ["--d_state", "256"],
             "learning_rate": 9e-4} for r in (_fetch_row("fetch", "s4dm", 1e-3, s, "fetchpush-expert", seed=seed,
                                                         protocol=proto) for seed, s in ((0, 9), (1, 7)))]  # fmt: skip
    lone = {**suite[0], "suite": "fetch-deep", "name": suite[0]["name"] + "-deep"}
    unmatched = [{**r, "seed": r["seed"] + 5, "suite": "fetch-far", "name": r["name"] + "-far"} for r in wide]
    text = "\n".join(q.variant_means(suite + wide + [lone] + unmatched))
    # variant 9 and 7 of 10 at step 2000: 80 ± 10 %; the suite at the same seeds (0, 1; not seed 2): 70 ± 10 %
    row = ("| fetch-wide | fetchpush-expert | S4DM | --d_state 256 | 0.0009 / 0.001 | 0, 1 | 80 ± 10 (2000) | 80 ± 10 | "
           "70 ± 10 (2000) | 70 ± 10 |")  # fmt: skip
    assert row in text, text
    assert "fetch-deep" not in text and "fetch-far" not in text
    assert q.variant_means(suite) == []
