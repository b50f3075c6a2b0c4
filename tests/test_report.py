"""`hf-s4dm evaluate` and `hf-s4dm report` on real (tiny) examples/train.py runs: the tables hold the numbers
recomputed here from rollouts.jsonl, the PNGs are images, and bad inputs say what is wrong."""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from hf_s4dm import BehaviorCloningConfig, BehaviorCloningModel
from hf_s4dm.evaluation import evaluate_checkpoints, find_checkpoints, resolve_targets
from hf_s4dm.evaluation.cli import add_commands
from hf_s4dm.evaluation.report import write_report
from hf_s4dm.training.train import main

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
HOPPER_D4RL_RANDOM, HOPPER_D4RL_EXPERT = -20.272305, 3234.3


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Three 10-step runs on 10 random-policy Hopper-v5 episodes: S4DM seeds 0 and 1, DT seed 0; each evaluated
    at steps 5 and 10 with 2 episodes of at most 30 steps per target (high, low)."""
    tmp = tmp_path_factory.mktemp("report")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(tmp / "minari"))
    from hf_s4dm.data import collect

    collect("Hopper-v5", "random", n_episodes=10, dataset_id="t/hopper/random-v0", progress=False, seed=0)
    out = {}
    for name, model_args in (
        ("s4dm-seed0", ["--model_type", "s4dm", "--seed", "0", "--mode", "diag", "--init", "lin", "--d_state", "8"]),
        ("s4dm-seed1", ["--model_type", "s4dm", "--seed", "1", "--mode", "diag", "--init", "lin", "--d_state", "8"]),
        ("dt-seed0", ["--model_type", "dt", "--seed", "0"]),
    ):  # fmt: skip
        out[name] = tmp / name
        main(
            [
                *model_args, "--dataset", "t/hopper/random-v0", "--output_dir", str(out[name]),
                "--overwrite_output_dir", "--hidden_size", "32", "--n_layer", "1", "--context_length", "10",
                "--validation_episodes", "0.2", "--max_steps", "10", "--eval_steps", "5", "--save_steps", "5",
                "--logging_steps", "2", "--eval_episodes", "2", "--eval_max_episode_steps", "30",
                "--per_device_train_batch_size", "4",
            ]
        )  # fmt: skip
    yield out
    mp.undo()


def recompute(run_dirs: list[Path]) -> dict[tuple[str, float], dict[int, np.ndarray]]:
    """(model_type, target_return) -> step -> pooled episode returns over the runs, from rollouts.jsonl (the
    last record per run, step and target)."""
    last: dict[tuple, list[float]] = {}
    for run in run_dirs:
        for line in (run / "rollouts.jsonl").read_text().splitlines():
            rec = json.loads(line)
            key = (str(run), rec["model_type"], rec["target_return"], rec["step"])
            last[key] = [e["episode_return"] for e in rec["episodes"]]
    pooled: dict[tuple, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (_, kind, target, step), returns in last.items():
        pooled[(kind, target)][step] += returns
    return {k: {s: np.array(v) for s, v in by_step.items()} for k, by_step in pooled.items()}


def table_rows(markdown: str, heading: str) -> list[list[str]]:
    """The body rows of the first markdown table under `heading`, as lists of cell strings."""
    lines = markdown.split(heading, 1)[1].splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[first:]:
        if not line.startswith("|"):
            break
        table.append([c.strip() for c in line.strip().strip("|").split("|")])
    return table[2:]  # header and separator


def pm(x: float, se: float, digits: int = 1) -> str:
    return f"{x:.{digits}f} ± {se:.{digits}f}"


def test_report_tables_hold_the_numbers_of_rollouts(runs, tmp_path):
    report = write_report(list(runs.values()), tmp_path / "rep")
    md = report.read_text()
    expected = recompute(list(runs.values()))
    config = json.loads((runs["s4dm-seed0"] / "config.json").read_text())
    high, low = config["target_returns"]
    t1 = table_rows(md, "### Returns (seed 000, Table 1)")
    t2 = table_rows(md, "### Normalised scores (seed 000, Table 2)")
    assert len(t1) == len(t2) == len(expected) == 4  # S4DM high/low, DT high/low
    names = {"s4dm": "S4DM", "dt": "DT"}
    for (kind, target), by_step in expected.items():
        label = f"{'high' if target == high else 'low'} ({target:g})"
        row = next(r for r in t1 if r[1] == names[kind] and r[2] == label)
        stats = {s: (r.mean(), r.std(ddof=1) / math.sqrt(len(r))) for s, r in by_step.items()}
        best = max(stats, key=lambda s: stats[s][0])
        last = max(stats)
        assert row[0] == "Hopper-v5" and row[3] == ("2" if kind == "s4dm" else "1")
        assert row[4:] == [pm(*stats[best]), str(best), pm(*stats[last]), str(last)]
        if kind == "s4dm":
            assert len(by_step[last]) == 4  # two seeds x two episodes pooled
        scale = 100 / (HOPPER_D4RL_EXPERT - HOPPER_D4RL_RANDOM)
        row2 = next(r for r in t2 if r[1] == names[kind] and r[2] == label)
        mean, se = stats[best]
        assert row2[3] == pm((mean - HOPPER_D4RL_RANDOM) * scale, se * scale)
    assert "off-distribution" in md  # the v5 vs v2 caveat
    pngs = sorted(p.name for p in report.parent.glob("*.png"))
    assert pngs == ["loss_hopper.png", "returns_hopper.png"]
    for name in pngs:
        assert f"({name})" in md
        png = report.parent / name
        assert png.read_bytes()[:8] == PNG_SIGNATURE
        image = matplotlib.image.imread(png)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0


def test_evaluate_command_saves_records_per_checkpoint_and_target(runs, tmp_path, capsys):
    run = runs["dt-seed0"]
    assert [p.name for p in find_checkpoints([run])] == ["checkpoint-5", "checkpoint-10"]
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "results.json"
    args = parser.parse_args(
        ["evaluate", str(run), "--episodes", "2", "--targets", "high,900", "--max-episode-steps", "30",
         "--seed", "5", "--out", str(out), "--no-progress"]
    )  # fmt: skip
    assert args.func(args) == 0
    assert "checkpoint-10" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    results = doc["results"]
    assert [(r["step"], r["target"]) for r in results] == [(5, "high"), (5, "900"), (10, "high"), (10, "900")]
    high = json.loads((run / "config.json").read_text())["target_returns"][0]
    assert [r["target_return"] for r in results] == [high, 900.0, high, 900.0]
    for r in results:
        assert [e["seed"] for e in r["episodes"]] == [5, 6] and r["model_type"] == "dt"
        returns = [e["episode_return"] for e in r["episodes"]]
        assert r["aggregates"]["return_mean"] == pytest.approx(np.mean(returns))
        assert all(1 <= e["length"] <= 30 for e in r["episodes"])
    # the report reads the evaluate JSON too
    md = write_report([out], tmp_path / "rep").read_text()
    rows = table_rows(md, "### Returns (seed 000, Table 1)")
    assert {(r[1], r[2]) for r in rows} == {("DT", f"high ({high:g})"), ("DT", "900 (900)")}


def test_fetch_report_gives_success_at_50_and_100(tmp_path):
    model_dir = tmp_path / "bc-fetchreach"
    BehaviorCloningModel(
        BehaviorCloningConfig(state_dim=16, act_dim=4, hidden_size=16, n_layer=1, env_id="FetchReach-v4",
                              state_mean=[0.0] * 16, state_std=[1.0] * 16)  # fmt: skip
    ).save_pretrained(model_dir)
    doc = evaluate_checkpoints(
        [model_dir],
        n_episodes=3,
        targets="high",
        max_episode_steps=100,
        out=tmp_path / "f.json",
        progress=False,
    )
    (result,) = doc["results"]
    first = [e["first_success_step"] for e in result["episodes"]]
    s50 = np.mean([f is not None and f < 50 for f in first])
    s100 = np.mean([f is not None and f < 100 for f in first])
    assert result["aggregates"]["success_rate_50"] == pytest.approx(s50)
    assert result["aggregates"]["success_rate_100"] == pytest.approx(s100) and s50 <= s100
    md = write_report([tmp_path / "f.json"], tmp_path / "rep").read_text()
    (row,) = table_rows(md, "### Success rate (seed 001, Table 2)")
    assert row[:3] == ["FetchReach-v4", "BC", "high (-0.25)"]
    assert row[3:5] == [f"{100 * s50:.0f}%", f"{100 * s100:.0f}%"]
    (row1,) = table_rows(md, "### Average return (seed 001, Table 1)")
    returns = np.array([e["episode_return"] for e in result["episodes"]])
    assert row1[5] == row1[7] == pm(returns.mean(), returns.std(ddof=1) / math.sqrt(3), 2)
    assert (tmp_path / "rep" / "returns_fetchreach.png").read_bytes()[:8] == PNG_SIGNATURE


def test_bad_inputs_say_what_is_wrong(runs, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        write_report([tmp_path / "missing"], tmp_path / "rep")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no rollouts.jsonl"):
        write_report([empty], tmp_path / "rep")
    with pytest.raises(FileNotFoundError, match="neither a model folder"):
        find_checkpoints([empty])
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    lines = (runs["dt-seed0"] / "rollouts.jsonl").read_text().splitlines()
    (corrupt / "rollouts.jsonl").write_text("\n".join([lines[0], lines[1][: len(lines[1]) // 2]]) + "\n")
    with pytest.raises(ValueError, match=re.escape("rollouts.jsonl, line 2: not valid JSON")):
        write_report([corrupt], tmp_path / "rep")
    rec = json.loads(lines[0])
    rec["episodes"][1]["episode_return"] = float("nan")
    (corrupt / "rollouts.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(ValueError, match="line 1: episode 1 has episode_return nan"):
        write_report([corrupt], tmp_path / "rep")
    assert not (tmp_path / "rep").exists()  # nothing written before the inputs are checked
    not_eval = tmp_path / "x.json"
    not_eval.write_text("{}")
    with pytest.raises(ValueError, match="not a file written by `hf-s4dm evaluate`"):
        write_report([not_eval], tmp_path / "rep")
    config = json.loads((runs["dt-seed0"] / "config.json").read_text())
    with pytest.raises(ValueError, match="'medium' is neither high, low, start nor a number"):
        resolve_targets("high,medium", argparse.Namespace(**config), "Hopper-v5")
    with pytest.raises(ValueError, match="--episodes"):
        evaluate_checkpoints([runs["dt-seed0"]], n_episodes=0)


def test_mujoco_protocol_script_evaluates_every_checkpoint_and_reports(runs, tmp_path):
    """examples/evaluate_mujoco.py: both targets, every checkpoint of each run, results.json and the report."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate_mujoco", ROOT / "examples" / "evaluate_mujoco.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "protocol"
    report = module.main(
        [str(runs["s4dm-seed0"]), str(runs["dt-seed0"]), "--episodes", "2", "--max-episode-steps", "20",
         "--out", str(out)]
    )  # fmt: skip
    results = json.loads((out / "results.json").read_text())
    text = json.dumps(results)
    for run in ("s4dm-seed0", "dt-seed0"):
        for step in (5, 10):
            assert f"{run}/checkpoint-{step}" in text
    assert report.exists() and "Table 1" in report.read_text()


def test_importing_and_plotting_leave_the_matplotlib_backend_alone(tmp_path):
    """A notebook's backend stays: neither importing the report / plots / hub modules nor drawing a plot
    switches matplotlib to Agg."""
    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps({"step": s, "loss": 1.0 / s}) for s in (1, 2, 3)) + "\n")
    code = (
        "import sys, matplotlib; matplotlib.use('svg')\n"
        "import hf_s4dm.evaluation.report, hf_s4dm.evaluation.plots, hf_s4dm.hub\n"
        "hf_s4dm.evaluation.plots.plot_training_curves(sys.argv[1], sys.argv[2])\n"
        "print(matplotlib.get_backend())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(log), str(tmp_path / "c.png")], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[-1] == "svg"
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
