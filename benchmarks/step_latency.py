"""Per-step action latency inside a rollout: S4DM `step` against the stock Decision Transformer.

    python benchmarks/step_latency.py [--batch 1 16] [--t 10 100 1000] [--threads 1] [--device cpu]
        [--modes dplr diag] [--dplr-form tokens|closed]

Both models at hidden 128, 3 layers (DT: 1 head). For each episode position t it times one action: S4DM's
recurrent `step` with its cache already advanced to t, DT over its last K = 20 steps, and DT over the whole
history (t + 1 steps). Everything runs in one process, and S4DM and DT K = 20 are timed in alternating calls,
so the printed ratios hold even where absolute times drift on a shared machine.

`step` compiles its graph on the first call of a rollout for each batch size (see hf_s4dm/ssm/ssm_compile.py);
that call is timed on its own, after the layers' discretisation (paid once per set of weights). Inductor keeps
what it compiled on disk, so a second run of this script compiles faster; `TORCHINDUCTOR_CACHE_DIR=$(mktemp -d)`
gives the cold cost. HF_S4DM_COMPILE=0 times the eager step. `--dplr-form closed` times dplr's step with one closed
form for the step's 3 tokens instead of token by token (`TOKEN_BY_TOKEN_MODES` in hf_s4dm/models/s4dm/modeling_s4dm.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from transformers import DecisionTransformerModel

from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.models.dt import dt_config
from hf_s4dm.models.s4dm import modeling_s4dm

STATE_DIM, ACT_DIM, K = 11, 3, 20


def timed(fn, repeats: int, device: torch.device) -> float:
    """Median seconds of `fn()` over `repeats` calls, after two warm-up calls."""
    return timed_interleaved([fn], repeats, device)[0]


def timed_interleaved(fns: list, repeats: int, device: torch.device) -> list[float]:
    """Median seconds of each of `fns` over `repeats` rounds that call every fn once in turn (after two warm-up
    rounds): the load of a shared machine drifts over seconds, and interleaving puts both sides of a ratio
    under the same load."""
    samples = [[] for _ in fns]
    for round_ in range(repeats + 2):
        for fn, out in zip(fns, samples):
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            if round_ >= 2:
                out.append(time.perf_counter() - start)
    return [sorted(x)[len(x) // 2] for x in samples]


def dt_call(model: DecisionTransformerModel, B: int, L: int, device: torch.device):
    batch = {
        "states": torch.randn(B, L, STATE_DIM, device=device),
        "actions": torch.randn(B, L, ACT_DIM, device=device),
        "rewards": torch.zeros(B, L, 1, device=device),
        "returns_to_go": torch.randn(B, L, 1, device=device),
        "timesteps": torch.arange(L, device=device).repeat(B, 1),
        "attention_mask": torch.ones(B, L, dtype=torch.long, device=device),
    }
    return lambda: model(**batch)


def first_call(model: S4DecisionModel, B: int, device: torch.device) -> tuple[float, float]:
    """Seconds to discretise every S4 layer for `step` (once per set of weights; dplr's C̃ -> C is the slow
    part) and then of a rollout's first `step` call, which compiles the step for this batch size."""
    start = time.perf_counter()
    for block in model.blocks:
        block.setup_step()
    discretise = time.perf_counter() - start
    s, r = torch.randn(B, STATE_DIM, device=device), torch.randn(B, 1, device=device)
    start = time.perf_counter()
    model.step(s, r, torch.zeros(B, dtype=torch.long, device=device))
    if device.type == "cuda":
        torch.cuda.synchronize()
    return discretise, time.perf_counter() - start


def s4_call(model: S4DecisionModel, B: int, t: int, device: torch.device):
    """A `step` call at position t: the cache is advanced through t steps first (not timed)."""
    s, r = torch.randn(B, STATE_DIM, device=device), torch.randn(B, 1, device=device)
    action, cache = None, None
    for i in range(t):
        action, cache = model.step(s, r, torch.full((B,), i, device=device), prev_actions=action, cache=cache)
    steps = torch.full((B,), t, device=device)

    def call():
        # the same position every call: the work per step does not depend on the cache's contents
        model.step(s, r, steps, prev_actions=action, cache=_copy(cache))

    return call


def _copy(cache):
    """The cache at step t again (`step` advances the one it is given)."""
    return None if cache is None else dataclasses.replace(cache)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--t", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--modes", nargs="+", default=["dplr", "diag"], choices=["dplr", "diag"])
    parser.add_argument(
        "--dplr-form", default="tokens", choices=["tokens", "closed"],
        help="dplr's step token by token (the default) or in one closed form for the step's tokens",
    )  # fmt: skip
    args = parser.parse_args()
    if args.dplr_form == "closed":
        modeling_s4dm.TOKEN_BY_TOKEN_MODES = ()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    max_len = max(args.t) + 1
    dt = DecisionTransformerModel(
        dt_config(
            max_length=max_len, dropout=0.1, state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3,
            n_head=1, max_ep_len=max(4096, max_len),
        )
    ).to(device).eval()  # fmt: skip
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} thread(s)"
    print(
        f"device: {name}; hidden 128, 3 layers; K = {K}; median of {args.repeats} interleaved calls; ms per action; "
        f"dplr step: {args.dplr_form}"
    )
    header = f"{'model':<10}{'B':>4}{'t':>6}{'S4DM step':>11}{'DT K=20':>10}{'DT whole':>10}{'K=20/S4':>9}{'whole/S4':>10}"
    for mode in args.modes:
        s4 = S4DecisionModel(
            S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, mode=mode,
                             max_ep_len=max(4096, max_len))
        ).to(device).eval()  # fmt: skip
        print(header)
        with torch.inference_mode():
            for B in args.batch:
                discretise, first = first_call(s4, B, device)
                print(f"{'S4DM ' + mode:<10}{B:>4}  discretise {discretise:.1f} s, then first step() (compiles): {first:.1f} s")
                for t in args.t:
                    t_s4, t_k = timed_interleaved(
                        [s4_call(s4, B, t, device), dt_call(dt, B, min(K, t + 1), device)],
                        args.repeats,
                        device,
                    )
                    t_all = timed(dt_call(dt, B, t + 1, device), max(5, args.repeats // 3), device)
                    print(
                        f"{'S4DM ' + mode:<10}{B:>4}{t:>6}{1e3 * t_s4:>11.3f}{1e3 * t_k:>10.3f}{1e3 * t_all:>10.3f}"
                        f"{t_k / t_s4:>9.2f}{t_all / t_s4:>10.2f}"
                    )


if __name__ == "__main__":
    main()
