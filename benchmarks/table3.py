"""Seed 000's Table 3: S4DM's learning rate x d_state {128, 256} x layers {4, 8, 16} on walker2d-medium-replay,
through `Trainer.hyperparameter_search` (optuna grid sampler, resumable), at the budget this machine allows.

    python benchmarks/table3.py [--trials N]      # N more grid points (default: all that are left), then the table
    python benchmarks/table3.py --report-only     # the table from the studies as they stand

Every point trains through the real `examples/train.py --hp_search true` (one optuna study in
`results/table3/grid/hp_search.db`; a rerun runs only the points not completed, and one killed mid-run, or pruned by the study as it was before session 24, is queued again and runs first; no point is pruned)
on the rebuilt walker2d-medium-replay (400 episodes, the quality sweep's), K = 20, batch 64, `STEPS` optimiser
steps with warm-up and linear decay, evaluated every `EVAL_EVERY` steps (the iterations of the Max column; the
last is the Last iteration) on 10 episodes at the high target 5000 and the low 2500, seeds 10000+, 1 torch thread.
The project's own S4DM default (hidden 128, 3 layers, N = 64, lr 3e-3) runs as one more point at the same budget
(`results/table3/default`), so the grid's best is held against it. `results/table3/README.md` holds the plan and
the tables: raw returns at the high target (Max over iterations, Last) beside seed 000's, and the D4RL-normalised
objective the search maximised.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.quality import EPISODES, ensure_dataset  # noqa: E402
from hf_s4dm.training.hp_search import SEED000_BEST, SEED000_GRID, STUDY_FILE  # noqa: E402

OUT = ROOT / "results" / "table3"
DATASET = "walker2d-medium-replay"
STEPS, EVAL_EVERY, BATCH = 1000, 500, 64
GRID_POINTS = math.prod(len(v) for v in SEED000_GRID.values())  # 4 x 2 x 3
DEFAULT_POINT = {
    "learning_rate": [3e-3],
    "d_state": [64],
    "n_layer": [3],
}  # examples/train.py's S4DM defaults
# Seed 000, Table 3 (Walker2d medium-replay, raw returns): (lr, kernel dim, layers) -> (Max, Last iteration)
SEED000_TABLE3 = {
    (6.1e-4, 256, 4): (3067.4, 1819.8), (6.1e-4, 256, 8): (3191.2, 2191.5), (6.1e-4, 256, 16): (3489.2, 3259.5),
    (6.1e-4, 128, 4): (3231.6, 2123.2), (6.1e-4, 128, 8): (3218.0, 3218.0), (6.1e-4, 128, 16): (3225.9, 1697.5),
    (9.1e-4, 128, 4): (3000.0, 3000.0),
    (1e-5, 256, 4): (564.3, 541.9), (1e-5, 256, 8): (967.9, 247.5), (1e-5, 256, 16): (733.9, 214.2),
    (1e-5, 128, 4): (598.8, 563.1), (1e-5, 128, 8): (580.9, 522.0), (1e-5, 128, 16): (463.1, 420.4),
    (3.1e-4, 256, 4): (3654.7, 2346.2), (3.1e-4, 256, 8): (3250.9, 2795.0), (3.1e-4, 256, 16): (2935.1, 1895.4),
    (3.1e-4, 128, 4): (2554.8, 1419.6), (3.1e-4, 128, 8): (3206.0, 3083.8), (3.1e-4, 128, 16): (3522.7, 1526.3),
}  # fmt: skip
PLAN = f"""## Plan (kept current)

Budget per point: {STEPS} optimiser steps (the quality sweep: 2000; seed 000: 100k DT-style steps), batch {BATCH},
K = 20, evaluated every {EVAL_EVERY} steps (10 episodes, high and low target), the rebuilt walker2d-medium-replay
({EPISODES[DATASET]} episodes), 1 torch thread, beside one quality-sweep job on this 2-core machine. 24 grid points
(4 learning rates x 2 x 3) + 1 default point. A 16-layer point costs about 4x a 4-layer one; the minutes column
below is each point's measured wall time. The grid runs across sessions: each session runs
`python benchmarks/table3.py --trials N` with the N points that fit in its time, and the study resumes.
"""


def study_table(folder: Path) -> list[dict]:
    """One dict per finished trial of the study in `folder`: its parameters, the objective's Max and Last, and the
    raw high-target returns per evaluation read from the run's rollouts.jsonl."""
    import optuna

    db = folder / STUDY_FILE
    if not db.is_file():
        return []
    study = optuna.load_study(study_name="hf_s4dm-grid", storage=f"sqlite:///{db}")
    records = []
    path = folder / "rollouts.jsonl"
    if path.is_file():
        records = [r for r in map(json.loads, path.read_text().splitlines()) if r.get("trial") is not None]
    high = {}  # each trial's high target: the larger of its two (MuJoCo returns are positive)
    for rec in records:
        high[rec["trial"]] = max(high.get(rec["trial"], rec["target_return"]), rec["target_return"])
    rollouts: dict[int, dict[int, float]] = {}
    for rec in records:
        if rec["target_return"] == high[rec["trial"]]:
            returns = [e["episode_return"] for e in rec["episodes"] if e.get("fault") is None]
            rollouts.setdefault(rec["trial"], {})[rec["step"]] = sum(returns) / len(returns)
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state != optuna.trial.TrialState.COMPLETE:
            continue
        raw = rollouts.get(t.number, {})
        steps = sorted(raw)
        rows.append({
            "trial": t.number, **t.params, "max": max(t.intermediate_values.values(), default=t.value),
            "last": t.value, "raw_max": max(raw.values()) if raw else None,
            "raw_max_step": max(raw, key=raw.get) if raw else None, "raw_last": raw[steps[-1]] if raw else None,
            "minutes": round((t.datetime_complete - t.datetime_start).total_seconds() / 60, 1),
        })  # fmt: skip
    return sorted(rows, key=lambda r: (r.get("learning_rate", 0), -r.get("d_state", 0), r.get("n_layer", 0)))


def report(out: Path = OUT) -> Path:
    grid, default = study_table(out / "grid"), study_table(out / "default")
    lines = ["# Seed 000 Table 3: S4DM hyperparameters on walker2d-medium-replay", "", PLAN]
    lines += [f"{len(grid)} of {GRID_POINTS} grid points and {len(default)} of 1 default point done "
              f"(`python benchmarks/table3.py --report-only` rebuilds this from the studies).", ""]  # fmt: skip
    lines += [
        "Return at the high target (5000), 10 episodes an evaluation: Max over the evaluations (its step) and the Last;",
        "the D4RL-normalised Last is the objective the search maximised. Seed 000: its Table 3 (D4RL v2 data, its",
        "own budget), raw returns.",
        "",
        "| lr | d_state | layers | Max (step) | Last iteration | normalised Last | minutes | seed 000 Max | seed 000 Last |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in default + grid:
        key = (r["learning_rate"], r["d_state"], r["n_layer"])
        seed = SEED000_TABLE3.get(key)
        mark = " (seed 000's best)" if key == tuple(SEED000_BEST.values()) else ""
        mark += " (our default)" if r in default else ""
        raw_max = "—" if r["raw_max"] is None else f"{r['raw_max']:.0f} ({r['raw_max_step']})"
        raw_last = "—" if r["raw_last"] is None else f"{r['raw_last']:.0f}"
        lines.append(
            f"| {r['learning_rate']:g}{mark} | {r['d_state']} | {r['n_layer']} | {raw_max} | {raw_last} | "
            f"{r['last']:.1f} | {r['minutes']} | {'—' if seed is None else f'{seed[0]:.0f}'} | "
            f"{'—' if seed is None else f'{seed[1]:.0f}'} |"
        )
    if grid:
        best = max(grid, key=lambda r: r["last"])
        so_far = "" if len(grid) == GRID_POINTS else " so far"
        lines += ["", f"Best grid point by Last iteration{so_far}: lr {best['learning_rate']:g}, d_state {best['d_state']}, "
                  f"{best['n_layer']} layers, normalised {best['last']:.1f}."]  # fmt: skip
        if default:
            d = default[0]
            verdict = "beats" if best["last"] > d["last"] else "does not beat"
            lines.append(f"It {verdict} the project's default at the same budget ({d['last']:.1f}), one seed. The "
                         "default changes only where a point also wins over 3 seeds at the quality sweep's 2000 steps "
                         "(`results/quality/README.md`, \"Variants\").")
    path = out / "README.md"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def run_study(folder: Path, dataset_id: str, space: dict, trials: int) -> int:
    argv = [
        sys.executable, str(ROOT / "examples" / "train.py"), "--dataset", dataset_id, "--model_type", "s4dm",
        "--output_dir", str(folder), "--max_steps", str(STEPS), "--eval_steps", str(EVAL_EVERY),
        "--per_device_train_batch_size", str(BATCH), "--eval_episodes", "10", "--save_strategy", "no",
        "--logging_steps", "50", "--disable_tqdm", "true", "--report_to", "none", "--seed", "0",
        "--hp_search", "true", "--hp_space", json.dumps(space), "--hp_trials", str(trials),
    ]  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    with open(folder / "train.log", "a") as log:
        return subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT).returncode


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=0, help="grid points to run now (0: all that are left)")
    p.add_argument("--skip-default", action="store_true", help="do not run the default point first")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    if args.trials < 0:
        p.error("--trials must be >= 0")
    if not args.report_only:
        dataset_id, _ = ensure_dataset(DATASET, EPISODES[DATASET])
        if not args.skip_default and not study_table(args.out / "default"):
            code = run_study(args.out / "default", dataset_id, DEFAULT_POINT, 1)
            if code:
                p.error(f"the default point failed (exit {code}); see {args.out / 'default' / 'train.log'}")
            print(report(args.out).read_text(), flush=True)
        code = run_study(
            args.out / "grid", dataset_id, {k: list(v) for k, v in SEED000_GRID.items()}, args.trials
        )
        if code:
            print(f"the grid stopped (exit {code}); see {args.out / 'grid' / 'train.log'}", file=sys.stderr)
    print(report(args.out).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
