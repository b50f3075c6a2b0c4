"""Segments per second of DecisionTrajectoryCollator: K = 20, batch 64, on a 1M-step episode dataset.

    python benchmarks/collator_throughput.py                       # 1000 episodes x 1000 steps, Hopper-sized
    python benchmarks/collator_throughput.py --minari-id ID        # a real Minari dataset instead

The default dataset has Hopper-v5's sizes (state 11, action 3, 1000-step episodes, as D4RL) filled with
random numbers: the collator's work (validation, flattening, gathers) depends on the sizes, not the values, and
a 1M-step real rollout would take minutes on a shared CPU. Prints the set-up times and the throughput of
direct calls and of a DataLoader as the Trainer builds it (workers 0).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hf_s4dm.data import DecisionTrajectoryCollator, episodes_to_dataset, from_minari


def synthetic_episodes(n_episodes: int, length: int, state_dim: int, act_dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        yield {
            "observations": rng.normal(size=(length, state_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(length, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=length).astype(np.float32),
            "terminations": np.zeros(length, dtype=bool),
            "truncations": np.eye(1, length, length - 1, dtype=bool)[0],
        }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minari-id", default=None, help="benchmark on this local Minari dataset")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--length", type=int, default=1000)
    parser.add_argument("--context-length", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--batches", type=int, default=500)
    args = parser.parse_args()
    torch.set_num_threads(1)

    t0 = time.perf_counter()
    if args.minari_id:
        episodes = from_minari(args.minari_id)
    else:
        episodes = episodes_to_dataset(
            synthetic_episodes(args.episodes, args.length, 11, 3), env_id="Hopper-v5", source="synthetic"
        )
    t1 = time.perf_counter()
    collator = DecisionTrajectoryCollator(episodes, context_length=args.context_length)
    t2 = time.perf_counter()
    segments = collator.segments(args.batches * args.batch_size, seed=0)
    t3 = time.perf_counter()
    steps = int(collator.lengths.sum())
    print(f"dataset: {len(episodes)} episodes, {steps} steps ({t1 - t0:.2f} s to build and validate)")
    print(f"collator set-up {t2 - t1:.2f} s, {len(segments)} segment draws {t3 - t2:.3f} s")

    n = args.batches * args.batch_size
    rows = [segments[i] for i in range(n)]
    start = time.perf_counter()
    for b in range(args.batches):
        collator(rows[b * args.batch_size : (b + 1) * args.batch_size])
    direct = n / (time.perf_counter() - start)

    loader = torch.utils.data.DataLoader(
        segments, batch_size=args.batch_size, shuffle=True, collate_fn=collator
    )
    start = time.perf_counter()
    for _ in loader:
        pass
    loaded = n / (time.perf_counter() - start)
    print(
        f"K={args.context_length}, batch {args.batch_size}: {direct:,.0f} segments/s direct calls, "
        f"{loaded:,.0f} segments/s through a DataLoader (workers 0), "
        f"{loaded / args.batch_size:,.0f} batches/s"
    )


if __name__ == "__main__":
    main()
