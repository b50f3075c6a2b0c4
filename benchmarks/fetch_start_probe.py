"""Where a Fetch run succeeds, by how far its episodes start from the goal, at one or more constant targets.

    python benchmarks/fetch_start_probe.py fetchpush-expert-s4dm-s0 fetchpush-expert-dt-s0 --targets -3 -6

First the data: the correlation between each training episode's first goal distance and its return, and the
mean and the lowest return per start-distance bin. Then each finished quality-sweep run
(`results/quality/runs/NAME`) plays 100 fresh trials (seeds 20000+, those of `quality_recheck.py`) at each target,
and its success within the episode's 50 steps is split by the same bins. Prints a table; writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.quality import OUT  # noqa: E402

BINS = ((0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, float("inf")))


def _bin_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f"> {lo:g} m"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished Fetch runs of one dataset (folders under --out/runs)")
    p.add_argument("--targets", nargs="+", type=float, required=True)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=20000)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    identities = []
    for name in args.runs:
        path = args.out / "runs" / name / "run.json"
        if not path.is_file():
            p.error(
                f"{name}: no {path}; name a finished run (python benchmarks/quality.py rebuilds a missing one)"
            )
        identities.append(json.loads(path.read_text())["dataset"])
    if len({d["id"] for d in identities}) != 1:
        p.error("the runs were trained on different datasets; name runs of one dataset")

    import torch

    from hf_s4dm.data.load import load_episodes
    from hf_s4dm.envs.fetch import goal_distance
    from hf_s4dm.envs.make import make_env
    from hf_s4dm.evaluation import evaluate, load_checkpoint

    torch.set_num_threads(1)
    data = identities[0]
    episodes = load_episodes(data["id"], reward_type=data.get("reward_type"), progress=False)
    d0, r0 = [], []
    for ep in episodes.select_columns(["achieved_goal", "desired_goal", "rewards"]).with_format("numpy"):
        d0.append(float(goal_distance(ep["achieved_goal"][0], ep["desired_goal"][0])))
        r0.append(float(np.sum(ep["rewards"])))
    d0, r0 = np.array(d0), np.array(r0)
    print(
        f"{data['id']}: {len(d0)} episodes, correlation(first goal distance, return) = {np.corrcoef(d0, r0)[0, 1]:.2f}"
    )
    for lo, hi in BINS:
        m = (d0 >= lo) & (d0 < hi)
        if m.any():
            print(
                f"  start {_bin_label(lo, hi)}: {m.sum()} episodes, return mean {r0[m].mean():.2f}, lowest {r0[m].min():.2f}"
            )

    env_id = json.loads((args.out / "runs" / args.runs[0] / "config.json").read_text())["env_id"]
    env = make_env(env_id, flatten=False)
    starts = []
    for i in range(args.episodes):
        o, _ = env.reset(seed=args.seed + i)
        starts.append(float(goal_distance(o["achieved_goal"], o["desired_goal"])))
    env.close()
    starts = np.array(starts)
    counts = [int(((starts >= lo) & (starts < hi)).sum()) for lo, hi in BINS]
    print(
        "\n| run | target | success | "
        + " | ".join(f"start {_bin_label(*b)} ({n})" for b, n in zip(BINS, counts))
        + " |"
    )
    print("|---|---:|---:|" + "---:|" * len(BINS))
    for name in args.runs:
        model = load_checkpoint(str(args.out / "runs" / name))
        for target in args.targets:
            result = evaluate(
                model, n_episodes=args.episodes, seed=args.seed, target_return=target, progress=False
            )
            s = np.array([e.first_success_step is not None for e in result.episodes])
            cells = [
                f"{100 * s[(starts >= lo) & (starts < hi)].mean():.0f} %" if n else "—"
                for (lo, hi), n in zip(BINS, counts)
            ]
            print(f"| {name} | {target:g} | {100 * s.mean():.0f} % | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
