"""Training throughput and peak memory against context length: S4DM against the stock Decision Transformer.

    python benchmarks/train_throughput.py [--K 20 100 1000] [--batch 16] [--steps 5] [--threads 2]

One optimizer step = forward, masked action MSE, backward, AdamW step, on random batches with Hopper's sizes
(K steps = 3K tokens). Models at hidden 128, 3 layers (DT: 1 head). Each (model, K) runs in a fresh
subprocess so that its peak resident memory (ru_maxrss, CPU) or peak CUDA memory is its own; the parent prints
samples/s, tokens/s, peak memory and the S4DM / DT ratios side by side.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

STATE_DIM, ACT_DIM = 11, 3


def run_one(model_type: str, K: int, batch: int, steps: int, threads: int, device: str) -> dict:
    """Runs in the child process: times `steps` optimizer steps after one warm-up step."""
    import resource

    import torch
    from transformers import DecisionTransformerConfig, DecisionTransformerModel

    from hf_s4dm import S4DecisionConfig, S4DecisionModel
    from hf_s4dm.training import action_loss

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = torch.device(device)
    if model_type == "dt":
        model = DecisionTransformerModel(
            DecisionTransformerConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, n_head=1,
                                      n_positions=max(1024, 3 * K), max_ep_len=max(4096, K))
        )  # fmt: skip
    else:
        mode = model_type.split("-")[1]
        model = S4DecisionModel(
            S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, mode=mode,
                             max_length=K, max_ep_len=max(4096, K))
        )  # fmt: skip
    model.to(dev).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch_t = {
        "states": torch.randn(batch, K, STATE_DIM, device=dev),
        "actions": torch.rand(batch, K, ACT_DIM, device=dev) * 2 - 1,
        "rewards": torch.zeros(batch, K, 1, device=dev),
        "returns_to_go": torch.randn(batch, K, 1, device=dev),
        "timesteps": torch.arange(K, device=dev).repeat(batch, 1),
        "attention_mask": torch.ones(batch, K, dtype=torch.long, device=dev),
    }

    def one_step() -> None:
        out = model(**batch_t)
        loss = action_loss(out.action_preds, batch_t["actions"], batch_t["attention_mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    one_step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    for _ in range(steps):
        one_step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    seconds = (time.perf_counter() - start) / steps
    peak_mb = (
        torch.cuda.max_memory_allocated() / 2**20
        if dev.type == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    return {"model": model_type, "K": K, "s_per_step": seconds, "samples_s": batch / seconds,
            "tokens_s": batch * 3 * K / seconds, "peak_mb": peak_mb}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--K", type=int, nargs="+", default=[20, 100, 1000])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", nargs="+", default=["dt", "s4dm-dplr", "s4dm-diag"])
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        model_type, K, device = args.child.split(",")
        print(json.dumps(run_one(model_type, int(K), args.batch, args.steps, args.threads, device)))
        return
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    name = torch.cuda.get_device_name(0) if device == "cuda" else f"CPU, {args.threads} threads"
    print(f"device: {name}; batch {args.batch}; hidden 128, 3 layers; mean of {args.steps} steps after a warm-up")
    print(f"{'model':<11}{'K':>6}{'tokens':>8}{'s/step':>9}{'samples/s':>11}{'tokens/s':>11}{'peak MB':>9}"
          f"{'speed vs DT':>13}{'memory vs DT':>14}")  # fmt: skip
    for K in args.K:
        rows = {}
        for model_type in args.models:
            cmd = [sys.executable, __file__, "--child", f"{model_type},{K},{device}", "--batch", str(args.batch),
                   "--steps", str(args.steps), "--threads", str(args.threads)]  # fmt: skip
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{model_type:<11}{K:>6}  failed: {proc.stderr.strip().splitlines()[-1]}")
                continue
            rows[model_type] = json.loads(proc.stdout.strip().splitlines()[-1])
        dt = rows.get("dt")
        for model_type, r in rows.items():
            speed = f"{r['samples_s'] / dt['samples_s']:.2f}x" if dt else "n/a"
            memory = f"{r['peak_mb'] / dt['peak_mb']:.2f}x" if dt else "n/a"
            print(f"{model_type:<11}{K:>6}{3 * K:>8}{r['s_per_step']:>9.3f}{r['samples_s']:>11.1f}"
                  f"{r['tokens_s']:>11.0f}{r['peak_mb']:>9.0f}{speed:>13}{memory:>14}")  # fmt: skip


if __name__ == "__main__":
    main()
