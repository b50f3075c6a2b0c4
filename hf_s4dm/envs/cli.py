"""Sub-commands of this layer for `hf-s4dm` (see hf_s4dm/cli.py): `envs` (the spec table), `experts`,
`behavior` (the shipped MuJoCo behaviour policies' returns)."""

from __future__ import annotations

import argparse

from .specs import all_specs, get_spec


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:g}"


def specs_table() -> str:
    """The env specs as a plain-text table, one row per environment."""
    header = (
        "env_id",
        "family",
        "state",
        "act",
        "steps",
        "scale",
        "target hi/lo",
        "D4RL random",
        "D4RL expert",
        "seed-000 expert",
        "reward",
    )
    rows = [
        (
            s.env_id,
            s.family,
            str(s.state_dim),
            str(s.act_dim),
            str(s.max_episode_steps),
            _fmt(s.return_scale),
            f"{s.target_returns[0]:g}/{s.target_returns[1]:g}",
            _fmt(s.ref_random_score),
            _fmt(s.ref_expert_score),
            _fmt(s.seed_expert_return),
            s.reward_type or "-",
        )
        for s in all_specs()
    ]
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in (header, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _envs(args: argparse.Namespace) -> int:
    print(specs_table())
    return 0


def _experts(args: argparse.Namespace) -> int:
    from .experts import expert_env_ids, rollout_expert

    env_ids = [get_spec(e).env_id for e in args.env] if args.env else expert_env_ids()
    missing = [e for e in env_ids if e not in expert_env_ids()]
    if missing:
        raise ValueError(f"no scripted expert for {missing}; choose from {expert_env_ids()}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    # One progress bar per env (over its episodes); the table follows once all are done.
    results = [rollout_expert(e, args.episodes, first_seed=args.first_seed, progress=True) for e in env_ids]
    last = args.first_seed + args.episodes - 1
    print(f"scripted experts, {args.episodes} episodes each (seeds {args.first_seed}..{last}), 50 steps")
    print(f"{'env_id':<22}{'success':>9}{'dense return':>15}{'sparse return':>15}")
    for r in results:
        print(f"{r.env_id:<22}{r.success_rate:>9.1%}{r.mean_return:>15.3f}{r.sparse_returns.mean():>15.2f}")
    return 0


def _behavior(args: argparse.Namespace) -> int:
    import torch

    from .behavior import WEIGHTS_DIR, evaluate_behavior_policy

    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    env_ids = [get_spec(e).env_id for e in args.env] if args.env else None
    if env_ids is None:
        env_ids = [s.env_id for s in all_specs() if s.family == "mujoco"]
    torch.set_num_threads(1)  # one tiny MLP call per step: threads only add synchronisation
    print(f"shipped behaviour policies (deterministic actions), {args.episodes} episodes each, seeds "
          f"{args.seed}..{args.seed + args.episodes - 1}")  # fmt: skip
    print(f"{'env_id':<16}{'level':>8}{'step':>8}{'return':>20}{'D4RL band':>14}")
    for env_id in env_ids:
        spec = get_spec(env_id)
        band = {"hopper": "1400-1800", "halfcheetah": "4500-5000", "walker2d": "2800-3300"}.get(
            spec.short_name
        )
        if not (WEIGHTS_DIR / f"{env_id}-medium.safetensors").is_file():
            print(f"{env_id:<16}{'medium':>8}{'-':>8}{'not trained':>20}{band or '-':>14}")
            continue
        r = evaluate_behavior_policy(env_id, episodes=args.episodes, seed=args.seed)
        ret = f"{r['return_mean']:.1f} ± {r['return_std']:.1f}"
        print(f"{env_id:<16}{'medium':>8}{r['step']:>8}{ret:>20}{band or '-':>14}")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register this layer's sub-commands: `envs`, `experts` and `behavior`."""
    p = subparsers.add_parser("envs", help="list the environment specs (sizes, horizons, reference scores)")
    p.set_defaults(func=_envs)

    p = subparsers.add_parser("experts", help="success rate and return of the scripted Fetch experts")
    p.add_argument(
        "--env",
        nargs="+",
        metavar="ENV",
        help="Fetch env ids or short names (default: all four Fetch tasks)",
    )
    p.add_argument(
        "--episodes", type=int, default=100, help="seeded episodes per env (episode i uses seed i)"
    )
    p.add_argument("--first-seed", type=int, default=0, help="seed of the first episode")
    p.set_defaults(func=_experts)

    p = subparsers.add_parser("behavior", help="mean return of the shipped MuJoCo behaviour policies")
    p.add_argument(
        "--env", nargs="+", metavar="ENV", help="MuJoCo env ids or short names (default: all three)"
    )
    p.add_argument(
        "--episodes", type=int, default=10, help="seeded episodes per env (episode i uses seed + i)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.set_defaults(func=_behavior)
