"""How much of S4DM's `step` is waiting for memory: its time after other work has evicted N MB of cache.

    python benchmarks/step_flush.py [--modes dplr diag] [--dplr-forms tokens closed] [--batch 16]
        [--mb 0 1 4 8 16 32 64] [--repeats 150]

Between two timed steps it writes N MB of unrelated memory, so that the step finds its state, its weights and its
code that far out of the caches (a DT call between steps, as in step_latency.py, evicts some 8-32 MB). A step
whose time rises with N is bound by memory traffic; one that stays flat is bound by its own compute. Hidden 128,
3 layers, 1 thread, t = 100, as step_latency.py; median ms per action. `--dplr-forms` gives dplr a row for each
form of its step (token by token, the default, and one closed form for the step's 3 tokens; `TOKEN_BY_TOKEN_MODES`
in hf_s4dm/models/s4dm/modeling_s4dm.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.models.s4dm import modeling_s4dm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.step_latency import ACT_DIM, STATE_DIM, s4_call  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=["dplr", "diag"], choices=["dplr", "diag"])
    p.add_argument("--dplr-forms", nargs="+", default=["tokens"], choices=["tokens", "closed"])
    p.add_argument("--batch", type=int, nargs="+", default=[16])
    p.add_argument("--mb", type=float, nargs="+", default=[0, 1, 4, 8, 16, 32, 64])
    p.add_argument("--repeats", type=int, default=150)
    args = p.parse_args(argv)
    if min(args.batch) < 1 or args.repeats < 1 or min(args.mb) < 0:
        p.error("every --batch and --repeats must be at least 1, and every --mb at least 0")
    torch.set_num_threads(1)
    cpu = torch.device("cpu")
    print(f"S4DM step after N MB of other writes; hidden 128, 3 layers, 1 thread, t = 100; median ms of {args.repeats}")
    print(f"{'mode, form':<13}{'B':>4}" + "".join(f"{f'{mb:g} MB':>9}" for mb in args.mb))
    runs = [(m, f) for m in args.modes for f in (args.dplr_forms if m == "dplr" else ["closed"])]
    for mode, form in runs:
        modeling_s4dm.TOKEN_BY_TOKEN_MODES = ("dplr",) if form == "tokens" else ()
        label = f"{mode} {form}"
        model = S4DecisionModel(
            S4DecisionConfig(state_dim=STATE_DIM, act_dim=ACT_DIM, hidden_size=128, n_layer=3, mode=mode)
        ).eval()
        for B in args.batch:
            with torch.inference_mode():
                call = s4_call(model, B, 100, cpu)
                for _ in range(20):
                    call()
                row = []
                for mb in args.mb:
                    junk = torch.zeros(int(mb * 2**18) + 1)  # float32: 2**18 values a MB
                    times = []
                    for _ in range(args.repeats):
                        junk.add_(1.0)
                        start = time.perf_counter()
                        call()
                        times.append(time.perf_counter() - start)
                    row.append(sorted(times)[len(times) // 2])
            print(f"{label:<13}{B:>4}" + "".join(f"{1e3 * t:>9.3f}" for t in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
