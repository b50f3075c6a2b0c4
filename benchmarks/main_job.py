"""The main job as a new user runs it, measured end to end: `accelerate launch examples/train.py`, no flags.

    python benchmarks/main_job.py [--bc] [--seed S] [--out results/main_job]

Runs the command in a fresh Minari folder (so the embedded hopper-medium default is collected, as on a fresh
machine), times it as a whole, then evaluates the saved checkpoint again in a fresh process with the same
episode seeds. With `--bc` it also trains BC on the same data, steps, batch and learning rate (the moonshot:
S4DM above BC). Appends one JSON row per invocation to `OUT/results.jsonl` and prints the table row.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_FRESH = """
import json, sys
import hf_s4dm
from transformers import AutoModel
from hf_s4dm.evaluation import evaluate
model = AutoModel.from_pretrained(sys.argv[1])
r = evaluate(model, n_episodes=10, target_return=model.config.target_returns[0], seed=10_000, progress=False)
print(json.dumps([e.episode_return for e in r.episodes]))
"""


def run(cmd: list[str], env: dict, log: Path) -> float:
    start = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed (exit {proc.returncode}); see {log}")
    return time.perf_counter() - start


def fresh_returns(run_dir: Path, env: dict) -> list[float]:
    out = subprocess.run([sys.executable, "-c", _FRESH, str(run_dir)], capture_output=True, text=True, env=env,
                         cwd=ROOT, check=True)  # fmt: skip
    return json.loads(out.stdout.splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bc", action="store_true", help="also train BC on the same data and budget")
    p.add_argument("--seed", type=int, help="--seed for examples/train.py (default: its own, 42)")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "main_job")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, MINARI_DATASETS_PATH=str(Path(tmp) / "minari"), HF_HUB_OFFLINE="1")
        seed = ["--seed", str(args.seed)] if args.seed is not None else []
        s4dm_dir = Path(tmp) / "s4dm"
        cmd = ["accelerate", "launch", "examples/train.py", "--output_dir", str(s4dm_dir), *seed]
        wall = run(cmd, env, args.out / "s4dm.log")
        final = json.loads((s4dm_dir / "final_results.json").read_text())
        row = {
            "command": " ".join(cmd[:3] + seed), "wall_s": round(wall, 1), "machine": f"{platform.node()}",
            "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
            "s4dm_return": final.get("eval_return_mean"), "s4dm_return_sem": final.get("eval_return_sem"),
            "s4dm_normalized": final.get("eval_normalized_score"),
            "s4dm_fresh_return": float(np.mean(fresh_returns(s4dm_dir, env))),
        }  # fmt: skip
        log = (args.out / "s4dm.log").read_text()
        row["data_line"] = next((ln.strip() for ln in log.splitlines() if "the data it learned from" in ln), None)
        if args.bc:
            bc_dir = Path(tmp) / "bc"
            run([sys.executable, "examples/train.py", "--model_type", "bc", "--output_dir", str(bc_dir), *seed],
                env, args.out / "bc.log")  # fmt: skip
            row["bc_return"] = float(np.mean(fresh_returns(bc_dir, env)))
    with open(args.out / "results.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
