"""Re-evaluate finished quality-sweep runs on many fresh episodes: is a gap between two models in the sweep's
last-iteration cell (10 episodes a seed) larger than its evaluation noise?

    python benchmarks/quality_recheck.py walker2d-medium-s4dm-s1 walker2d-medium-dt-s1 [--episodes 100]
    python benchmarks/quality_recheck.py fetchpush-expert-s4dm-s0 --target -6   # another return target
    python benchmarks/quality_recheck.py fetchpush-expert-s4dm-s0 --target start  # a target for each start

Each run's final checkpoint (`results/quality/runs/NAME`) plays `--episodes` episodes at the run's high target
(or `--target`) with its training context, for the env's own time limit (Fetch: 50 steps, so a Fetch row's
success is seed 001's success within 50 steps), seeded from `--seed` on (default 20000: apart from the sweep's 10000+, so these are
new episodes). The rollouts go in batches of 50 copies. One JSON row per run and episode count is appended to
`results/quality/recheck.jsonl`, and a second invocation skips the rows that are there. The table, mean ± s.e.
over the episodes beside the sweep's own 10-episode last evaluation, is printed and written to
`results/quality/RECHECK.md`. Run folders are not committed; `python benchmarks/quality.py` rebuilds a missing
one (same seed, same data).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.quality import OUT, _code_version, last_return, read_rows  # noqa: E402
from hf_s4dm.envs.specs import get_spec  # noqa: E402

BATCH = 50


def recheck(run_dir: Path, target, episodes: int, seed: int) -> dict:
    """Returns, lengths and (Fetch) successes of `episodes` fresh episodes of the checkpoint in `run_dir` at
    `target` (a return, or a `StartTargets`: then also each episode's own target)."""
    import torch

    from hf_s4dm.evaluation import evaluate, load_checkpoint

    torch.set_num_threads(1)
    model = load_checkpoint(str(run_dir))
    returns, lengths, success, targets = [], [], [], []
    for start in range(seed, seed + episodes, BATCH):
        n = min(BATCH, seed + episodes - start)
        result = evaluate(model, n_episodes=n, seed=start, target_return=target, progress=False)
        returns += [e.episode_return for e in result.episodes]
        lengths += [e.length for e in result.episodes]
        targets += [e.target_return for e in result.episodes]
        # Fetch: success = within 0.05 of the goal at some step of the episode (seed 001's; the sweep's success at
        # 50 steps), not at its last step (`EpisodeRecord.success`): a pushed object can pass the goal and move on
        success += [None if e.success is None else e.first_success_step is not None for e in result.episodes]
    got = {"returns": returns, "lengths": lengths}
    if any(s is not None for s in success):
        got["success"] = [bool(s) for s in success]
    if callable(target):
        got["episode_targets"] = targets
    return got


def target_label(row: dict) -> str:
    """The row's target for the table: a return, or the per-start rule with the mean it asked for."""
    t = row.get("target")
    if isinstance(t, str):
        return f"{t} (mean {np.mean(row['episode_targets']):.2f})"
    return "—" if t is None else f"{t:g}"


def table(rows: list[dict], sweep: dict[str, dict]) -> str:
    lines = [
        "# Re-evaluation of finished sweep runs on fresh episodes",
        "",
        "`python benchmarks/quality_recheck.py NAME... [--target T]`: each run's final checkpoint at its high target "
        "(or the row's `--target`), with its training context, on new episode seeds (20000+), for the env's own time "
        "limit. Mean ± s.e. over the episodes; the sweep's own last evaluation (10 episodes, seeds 10000+) beside it "
        "(MuJoCo). Fetch success: within 0.05 of the goal at some step of the 50.",
        "",
        "| run | episodes | return (mean ± s.e.) | target | fell before step 1000 | success (Fetch) | "
        "sweep's last (10 ep) | code |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        x = np.asarray(r["returns"])
        se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
        fetch = "success" in r
        falls = "—" if fetch else sum(n < 1000 for n in r["lengths"])
        success = f"{100 * np.mean(r['success']):.0f} %" if fetch else "—"
        decimals = 2 if fetch else 0  # Fetch returns are a few units
        swept = f"{last_return(sweep[r['run']]):.{decimals}f}" if r["run"] in sweep and not fetch else "—"
        lines.append(
            f"| {r['run']} | {len(x)} | {x.mean():.{decimals}f} ± {se:.{decimals}f} | {target_label(r)} | "
            f"{falls} | {success} | {swept} | {r['code']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="*", help="run names of results.jsonl (folders under --out/runs)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=20000)
    p.add_argument(
        "--target", default=None,
        help="return target (default: each run's high target), or 'start': each episode asks for the --quantile of "
        "the returns its run's data earned from the 50 nearest starts (StartTargets; Fetch)",
    )  # fmt: skip
    p.add_argument("--quantile", type=float, default=0.9, help="with --target start (default 0.9)")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    if args.target is not None and args.target != "start":
        try:
            args.target = float(args.target)
        except ValueError:
            p.error(f"--target {args.target!r}: give a return (a number) or 'start'")
    if args.episodes < 2:
        p.error("--episodes must be >= 2 (a standard error needs two)")
    sweep = {r["name"]: r for r in read_rows(args.out / "results.jsonl")}
    for name in args.runs:
        if name not in sweep:
            p.error(f"{name}: no row in {args.out / 'results.jsonl'}; name a finished run")
        if args.target == "start" and get_spec(sweep[name]["env_id"]).family != "fetch":
            p.error(f"{name}: --target start is for goal tasks (Fetch); {sweep[name]['env_id']} has no goal distance")
        if not (args.out / "runs" / name / "model.safetensors").is_file():
            p.error(f"{name}: no checkpoint in {args.out / 'runs' / name}; rerun it with benchmarks/quality.py")
    path = args.out / "recheck.jsonl"
    done = {r["name"] for r in read_rows(path)}
    for name in args.runs:
        key = f"{name}-e{args.episodes}-s{args.seed}"  # a row per run, episode count, first seed (and target)
        if args.target == "start":
            key += f"-tstart-q{args.quantile:g}"
        elif args.target is not None:
            key += f"-t{args.target:g}"
        if key in done:
            continue
        run = sweep[name]
        target = run["targets"][0] if args.target is None else args.target
        if target == "start":
            from hf_s4dm.evaluation import StartTargets

            trained_on = json.loads((args.out / "runs" / name / "run.json").read_text())["dataset"]  # its reward too
            target = StartTargets.from_dataset(trained_on["id"], args.quantile, reward_type=trained_on["reward_type"])
        got = recheck(args.out / "runs" / name, target, args.episodes, args.seed)
        label = target.describe() if callable(target) else target
        row = {"name": key, "run": name, "episodes": args.episodes, "seed": args.seed, "target": label,
               "code": _code_version(), **got}  # fmt: skip
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        tail = f", success {100 * np.mean(got['success']):.0f} %" if "success" in got else ""
        print(f"{name} at {target_label(row)}: return {np.mean(got['returns']):.2f} over {args.episodes} episodes{tail}", flush=True)
    text = table(read_rows(path), sweep)
    (args.out / "RECHECK.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
