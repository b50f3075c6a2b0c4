"""Where S4DM's per-step time goes at batch 1: each route of `step` (ssm/ssm_compile.py) alone and alternated with
DT, and the compiled graph called without the step's own Python.

    python benchmarks/step_call_path.py [--mode diag] [--repeats 200]

Rows: `S4DecisionModel.step` through its default route on the CPU (an AOTInductor package, called through the
loader's C++ `run`) under `no_grad` and `inference_mode`; that loader called directly; `step` through the
torch.compile route (HF_S4DM_AOTI=0: Dynamo's frame evaluation and guards, AOTAutograd's wrappers, Inductor's C++
wrapper) and that graph called directly. "alone" times back-to-back calls; "interleaved" alternates every call
with DT over K = 20 (as benchmarks/step_latency.py does), whose call evicts what the step's path touches. Median ms
per call, 1 torch thread, hidden 128, 3 layers. A cold process compiles each route first (up to a minute each).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import torch
from transformers import DecisionTransformerModel

import hf_s4dm.models.s4dm.modeling_s4dm as modeling
from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.models.dt import dt_config
from hf_s4dm.models.s4dm.ssm.ssm_compile import AOTI_ENV_VAR

STATE_DIM, ACT_DIM, K = 11, 3, 20


def median_ms(xs: list[float]) -> float:
    return 1e3 * sorted(xs)[len(xs) // 2]


def alone_and_interleaved(fn, other, repeats: int) -> tuple[float, float]:
    for _ in range(10):
        fn()
        other()
    alone, inter = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        alone.append(time.perf_counter() - start)
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        inter.append(time.perf_counter() - start)
        other()
    return median_ms(alone), median_ms(inter)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", default="diag", choices=("dplr", "diag"))
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args()
    torch.set_num_threads(1)
    dt = DecisionTransformerModel(
        dt_config(max_length=1024, dropout=0.1, state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3,
                  n_head=1, max_ep_len=4096)
    ).eval()  # fmt: skip
    batch = {
        "states": torch.randn(1, K, STATE_DIM), "actions": torch.randn(1, K, ACT_DIM), "rewards": torch.zeros(1, K, 1),
        "returns_to_go": torch.randn(1, K, 1), "timesteps": torch.arange(K)[None],
        "attention_mask": torch.ones(1, K, dtype=torch.long),
    }  # fmt: skip
    model = S4DecisionModel(
        S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, mode=args.mode,
                         max_ep_len=4096)
    ).eval()  # fmt: skip
    s, r, t = torch.randn(1, STATE_DIM), torch.randn(1, 1), torch.full((1,), 5)
    other = lambda: dt(**batch)  # noqa: E731
    rows = []
    for route, flag in (("AOTInductor", "1"), ("torch.compile", "0")):
        os.environ[AOTI_ENV_VAR] = flag  # read when a signature's step is first built
        modeling._STEP._by_signature.clear()  # so that this route builds its own
        contexts = (("no_grad", torch.no_grad), ("inference_mode", torch.inference_mode))
        for ctx_name, ctx in contexts if flag == "1" else contexts[:1]:
            with ctx():
                a, cache = model.step(s, r, torch.zeros(1, dtype=torch.long))

                def call(a=a, cache=cache):
                    model.step(s, r, t, prev_actions=a, cache=dataclasses.replace(cache))

                rows.append((f"step(), {route}, {ctx_name}", *alone_and_interleaved(call, other, args.repeats)))
        with torch.no_grad():
            a, cache = model.step(s, r, torch.zeros(1, dtype=torch.long))
            step_args = (a.contiguous(), r, s, t, cache.prev_time, cache.keep[1], *cache.layer_states, cache.weights)
            if flag == "1" and cache.run.ahead is not None:
                cache.run(*step_args)  # the package takes this rollout's weights
                loader, tensors = cache.run.ahead.loader, [*step_args[:-1], *cache.run.ahead._tail_tensors]
                rows.append(("  its loader.run(tensors)",
                             *alone_and_interleaved(lambda f=loader.run, x=tensors: f(x), other, args.repeats)))
            elif flag == "0":
                rows.append(("  its graph (cache.run)",
                             *alone_and_interleaved(lambda f=cache.run, x=step_args: f(*x), other, args.repeats)))
    os.environ.pop(AOTI_ENV_VAR)
    print(f"S4DM {args.mode}, batch 1, hidden 128, 3 layers, 1 thread; median ms per call of {args.repeats}")
    print(f"{'call':<34}{'alone':>8}{'interleaved with DT':>22}")
    for name, alone, inter in rows:
        print(f"{name:<34}{alone:>8.3f}{inter:>22.3f}")


if __name__ == "__main__":
    main()
