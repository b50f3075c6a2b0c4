"""Parameter counts: seed 000's S4DM preset and a DT-sized S4DM beside the stock DecisionTransformerModel.

python benchmarks/param_counts.py [--state-dim 17 --act-dim 6]
"""

from __future__ import annotations

import argparse

from transformers import DecisionTransformerModel

from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.models.dt import dt_config


def count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--state-dim", type=int, default=17)
    parser.add_argument("--act-dim", type=int, default=6)
    args = parser.parse_args(argv)
    dims = {"state_dim": args.state_dim, "act_dim": args.act_dim}
    rows = [
        (
            "DecisionTransformerModel (hidden 128, 3 layers, 1 head)",
            DecisionTransformerModel(dt_config(max_length=20, dropout=0.1, **dims, hidden_size=128, n_layer=3, n_head=1)),
        ),
        (
            "S4DM, DT-sized (hidden 128, 3 layers, d_state 64, dplr)",
            S4DecisionModel(S4DecisionConfig(**dims, hidden_size=128, n_layer=3)),
        ),
        (
            "S4DM, DT-sized (hidden 128, 3 layers, d_state 64, diag)",
            S4DecisionModel(S4DecisionConfig(**dims, hidden_size=128, n_layer=3, mode="diag", init="legs")),
        ),
        (
            "S4DM, seed preset (hidden 128, 16 layers, d_state 256, dplr)",
            S4DecisionModel(S4DecisionConfig.seed_preset(**dims)),
        ),
    ]
    dt_params = count(rows[0][1])
    print(f"state_dim={args.state_dim} act_dim={args.act_dim}")
    print(f"{'model':<64}{'parameters':>14}{'x DT':>8}")
    for name, model in rows:
        n = count(model)
        print(f"{name:<64}{n:>14,}{n / dt_params:>8.2f}")


if __name__ == "__main__":
    main()
