"""Training throughput and peak memory against context length: S4DM against the stock Decision Transformer.

    python benchmarks/train_throughput.py [--K 20 100 1000] [--batch 16] [--steps 5] [--threads 2]

One optimizer step = forward, masked action MSE, backward, AdamW step, on random batches with Hopper's sizes
(K steps = 3K tokens). Models at hidden 128, 3 layers (DT: 1 head); a `-matched` S4DM (e.g. s4dm-diag-matched)
is widened (3 layers) to the hidden size whose parameter count is nearest DT's (an S4 block has ~2H² weights
against GPT-2's ~12H²), so the comparison holds at equal parameters too. Each (model, K) runs in a fresh subprocess so that its memory is
its own: "peak MB" is the process's peak resident set (ru_maxrss, CPU; or peak CUDA memory), and "train MB"
is that peak minus the resident set just before the model was built, i.e. without the ~450 MB that Python and
torch hold in every process. The parent prints samples/s, tokens/s, memory and the S4DM / DT ratios.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

STATE_DIM, ACT_DIM = 11, 3


def _rss_mb() -> float:
    """The current resident set (Linux /proc), in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _dt(K: int):
    from transformers import DecisionTransformerModel

    from hf_s4dm.models.dt import dt_config

    return DecisionTransformerModel(
        dt_config(max_length=K, dropout=0.1, state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3,
                  n_head=1, max_ep_len=max(4096, K))
    )  # fmt: skip


def _s4dm(mode: str, K: int, hidden: int):
    from hf_s4dm import S4DecisionConfig, S4DecisionModel

    return S4DecisionModel(
        S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=hidden, n_layer=3, mode=mode,
                         max_length=K, max_ep_len=max(4096, K))
    )  # fmt: skip


def _n_params(model) -> int:
    return sum(p.numel() for p in model.parameters())


def matched_hidden(mode: str, K: int) -> int:
    """The S4DM width (3 layers, a multiple of 8) whose parameter count is nearest the 3-layer DT's."""
    target = _n_params(_dt(K))
    return min(range(128, 385, 8), key=lambda h: abs(_n_params(_s4dm(mode, K, h)) - target))


def run_one(model_type: str, K: int, batch: int, steps: int, threads: int, device: str) -> dict:
    """Runs in the child process: times `steps` optimizer steps after one warm-up step."""
    import gc
    import resource

    import torch

    from hf_s4dm.training import action_loss

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = torch.device(device)
    hidden = 128
    if model_type.endswith("-matched"):
        hidden = matched_hidden(model_type.split("-")[1], K)  # built and dropped before the baseline below
    gc.collect()
    baseline_mb = _rss_mb()
    if model_type == "dt":
        model = _dt(K)
    else:
        model = _s4dm(model_type.split("-")[1], K, hidden)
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
    train_mb = peak_mb if dev.type == "cuda" else peak_mb - baseline_mb
    return {"model": model_type, "K": K, "hidden": hidden if model_type != "dt" else 128, "params": _n_params(model), "s_per_step": seconds,
            "samples_s": batch / seconds, "tokens_s": batch * 3 * K / seconds, "peak_mb": peak_mb,
            "train_mb": train_mb}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--K", type=int, nargs="+", default=[20, 100, 1000])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--models",
        nargs="+",
        default=["dt", "s4dm-dplr", "s4dm-diag", "s4dm-dplr-matched", "s4dm-diag-matched"],
    )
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
    print(f"device: {name}; batch {args.batch}; 3 layers; mean of {args.steps} steps after a warm-up")
    print(f"{'model':<19}{'hidden':>7}{'params':>10}{'K':>6}{'tokens':>8}{'s/step':>9}{'samples/s':>11}"
          f"{'tokens/s':>11}{'peak MB':>9}{'train MB':>10}{'speed vs DT':>13}{'peak vs DT':>12}"
          f"{'train MB vs DT':>16}")  # fmt: skip
    for K in args.K:
        rows = {}
        for model_type in args.models:
            cmd = [sys.executable, __file__, "--child", f"{model_type},{K},{device}", "--batch", str(args.batch),
                   "--steps", str(args.steps), "--threads", str(args.threads)]  # fmt: skip
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{model_type:<19}{K:>6}  failed: {proc.stderr.strip().splitlines()[-1]}")
                continue
            rows[model_type] = json.loads(proc.stdout.strip().splitlines()[-1])
        dt = rows.get("dt")
        for model_type, r in rows.items():
            speed = f"{r['samples_s'] / dt['samples_s']:.2f}x" if dt else "n/a"
            memory = f"{r['peak_mb'] / dt['peak_mb']:.2f}x" if dt else "n/a"
            own = f"{r['train_mb'] / dt['train_mb']:.2f}x" if dt and dt["train_mb"] > 0 else "n/a"
            print(f"{model_type:<19}{r['hidden']:>7}{r['params']:>10,}{K:>6}{3 * K:>8}{r['s_per_step']:>9.3f}"
                  f"{r['samples_s']:>11.1f}{r['tokens_s']:>11.0f}{r['peak_mb']:>9.0f}{r['train_mb']:>10.0f}"
                  f"{speed:>13}{memory:>12}{own:>16}")  # fmt: skip


if __name__ == "__main__":
    main()
