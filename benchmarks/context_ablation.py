"""Why S4DM acted below its data on hopper-medium: the same checkpoint, recurrent over the whole episode vs over
the K-step window it was trained on.

    python benchmarks/context_ablation.py RUN [RUN ...] [--episodes 10] [--out results/quality/context.md]

Each RUN is a finished examples/train.py folder of S4DM trained on K-step segments. Both contexts play the same
seeded episodes (seed 10000 + i) at the checkpoint's high target, in this fresh process.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", type=Path, default=Path("results/quality/context.md"))
    args = p.parse_args(argv)
    from transformers import AutoModel

    import hf_s4dm  # noqa: F401
    from hf_s4dm.evaluation import evaluate

    lines = [
        "| run | trained context K | recurrent: return | length | K-step window: return | length |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for run in args.runs:
        model = AutoModel.from_pretrained(run)
        K = getattr(model.config, "context_length", None) or 20
        cells = []
        for context in ("recurrent", K):
            r = evaluate(model, n_episodes=args.episodes, target_return=model.config.target_returns[0],
                         seed=10_000, context=context, progress=False)  # fmt: skip
            ret = [e.episode_return for e in r.episodes]
            cells += [f"{np.mean(ret):.1f} ± {np.std(ret, ddof=1) / np.sqrt(len(ret)):.1f}",
                      f"{np.mean([e.length for e in r.episodes]):.0f}"]  # fmt: skip
        lines.append(f"| {run.name} | {K} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        "Same checkpoints, same seeded episodes, high target (`python benchmarks/context_ablation.py "
        + " ".join(str(r) for r in args.runs) + "`):\n\n" + "\n".join(lines) + "\n", encoding="utf-8"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
